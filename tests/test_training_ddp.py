"""The trainer under torchrun: two gloo processes on the CPU train one toy model with DDP."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from datetime import timedelta
from pathlib import Path

import pytest
import torch
import torch.distributed as dist

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "tests" / "ddp_script.py"


def _environment() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(ROOT), env.get("PYTHONPATH")]))
    env["OMP_NUM_THREADS"] = "1"  # two processes on two cores; also silences torchrun's notice
    return env


def _gloo_problem() -> str | None:
    """Why a gloo process group cannot start here, or None if it can.

    Probed in this process with a one-process group on the loopback interface, which costs no
    extra interpreter start; the group is destroyed before the real run.
    """
    if not dist.is_available() or not dist.is_gloo_available():
        return "this torch build has no torch.distributed gloo backend"
    if dist.is_initialized():
        return "a process group already exists in the test process"
    with socket.socket() as probe_socket:
        probe_socket.bind(("127.0.0.1", 0))
        port = probe_socket.getsockname()[1]
    try:
        dist.init_process_group(
            "gloo",
            init_method=f"tcp://127.0.0.1:{port}",
            rank=0,
            world_size=1,
            timeout=timedelta(seconds=30),
        )
        value = torch.ones(1)
        dist.all_reduce(value)
    except Exception as error:  # any failure to start means "cannot run here", whatever its type
        return f"the gloo backend cannot start here: {type(error).__name__}: {error}"
    finally:
        if dist.is_initialized():
            dist.destroy_process_group()
    return None


def test_two_processes_train_one_model(tmp_path: Path) -> None:
    problem = _gloo_problem()
    if problem is not None:
        pytest.skip(problem)

    command = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--nproc_per_node=2",
        "--standalone",
        str(SCRIPT),
        str(tmp_path),
    ]
    run = subprocess.run(
        command, cwd=ROOT, env=_environment(), capture_output=True, text=True, timeout=240
    )
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]

    ranks = [torch.load(tmp_path / f"rank{r}.pt", weights_only=True) for r in (0, 1)]
    # Different initial weights per rank, yet DDP starts both from rank 0's and keeps them equal.
    assert not torch.equal(
        ranks[0]["initial"]["readout.weight"], ranks[1]["initial"]["readout.weight"]
    )
    for name in ("readout.weight", "readout.bias"):
        assert torch.equal(ranks[0]["parameters"][name], ranks[1]["parameters"][name]), name
        assert torch.equal(ranks[0]["after_stage"][name], ranks[1]["after_stage"][name]), name
        # Paused, written to disk and resumed by a fresh trainer, the run ends exactly the same.
        for rank in ranks:
            assert torch.equal(rank["resumed"][name], rank["parameters"][name]), name
    # The curriculum stage trained the weight only: the bias is still rank 0's initial bias.
    assert torch.equal(ranks[1]["after_stage"]["readout.bias"], ranks[0]["initial"]["readout.bias"])
    assert not torch.equal(
        ranks[1]["after_stage"]["readout.weight"], ranks[0]["initial"]["readout.weight"]
    )
    assert not torch.equal(
        ranks[1]["parameters"]["readout.bias"], ranks[0]["initial"]["readout.bias"]
    )
    # Each rank drew its own windows (seed + rank).
    assert not torch.equal(ranks[0]["first_batch"], ranks[1]["first_batch"])

    history = ranks[0]["history"]
    assert history["stopped"] == "max_steps" and len(history["loss"]) == 40
    assert sum(history["loss"][-5:]) / 5 < 0.1 * sum(history["loss"][:5]) / 5
    # Losses and validation losses are averaged over ranks, so both ranks record the same values.
    assert history["loss"] == ranks[1]["history"]["loss"]
    assert history["val_loss"] == ranks[1]["history"]["val_loss"] and len(history["val_loss"]) == 4
    assert history["val_loss"][-1] < history["val_loss"][0]

    directory = tmp_path / "models" / "linear"
    assert sorted(p.name for p in directory.iterdir()) == [
        "checkpoint.pt",
        "config.json",
        "history.json",
    ]
    config = json.loads((directory / "config.json").read_text())
    assert config["world_size"] == 2 and config["data_fingerprint"] == "toy"
    state = torch.load(directory / "checkpoint.pt", weights_only=True)
    assert len(state["rng"]["windows"]) == 2 and state["step"] == 40
    assert json.loads((directory / "history.json").read_text()) == history
