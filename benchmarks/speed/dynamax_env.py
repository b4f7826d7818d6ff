"""dynamax's own virtual environment, created on request, and the subprocess that runs in it
(once per set of jobs, ``run_worker``, or as a server of single timed calls, ``DynamaxServer``).

dynamax (JAX) is never a dependency of filterkit: the benchmarks run it in a separate virtual
environment, by default ``build/dynvenv`` in the repository (``build/`` is ignored by git), fed
and read back through files. Create it with

    python benchmarks/speed/dynamax_env.py          # or: --create-dynamax-env on
                                                    # classical_speed.py / smoother_speed.py

which is ``python3 -m venv build/dynvenv && build/dynvenv/bin/pip install dynamax==1.0.3``.
``--dynamax-python`` points the benchmarks at another interpreter with dynamax installed.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
DYNAMAX_VERSION = "1.0.3"
# In the repository's ignored build area, so no machine path is written into the repository.
DEFAULT_DYNAMAX_PYTHON = ROOT / "build" / "dynvenv" / "bin" / "python"
# The documented set-up: the flag on classical_speed.py / smoother_speed.py, or this file alone.
DYNAMAX_SETUP = "--create-dynamax-env"
DYNAMAX_SETUP_ALONE = "python benchmarks/speed/dynamax_env.py"
DYNAMAX_SETUP_BY_HAND = (
    f"python3 -m venv build/dynvenv && build/dynvenv/bin/pip install dynamax=={DYNAMAX_VERSION}"
)
WORKER = Path(__file__).resolve().parent / "dynamax_worker.py"


def _shown(path: Path) -> str:
    """``path`` relative to the repository (symlinks not followed), else its name only."""
    try:
        return str(Path(path).absolute().relative_to(ROOT))
    except ValueError:
        return Path(path).name


def add_dynamax_arguments(parser: argparse.ArgumentParser) -> None:
    """``--dynamax-python`` and ``--create-dynamax-env``, the same in every benchmark."""
    parser.add_argument(
        "--dynamax-python",
        default=DEFAULT_DYNAMAX_PYTHON,
        type=Path,
        help=f"interpreter of an environment with dynamax (default "
        f"{DEFAULT_DYNAMAX_PYTHON.relative_to(ROOT)}; make it with --create-dynamax-env)",
    )
    parser.add_argument(
        "--create-dynamax-env",
        action="store_true",
        help=f"first create the --dynamax-python environment if it has no dynamax "
        f"({DYNAMAX_SETUP_BY_HAND})",
    )


def has_dynamax(python: Path) -> bool:
    """Whether ``python`` exists and imports dynamax."""
    if not Path(python).exists():
        return False
    probe = subprocess.run([str(python), "-c", "import dynamax"], capture_output=True)
    return probe.returncode == 0


def create_dynamax_env(python: Path = DEFAULT_DYNAMAX_PYTHON) -> None:
    """A virtual environment with dynamax at ``python``'s location (nothing if it has it already)."""
    python = Path(python)
    if has_dynamax(python):
        return
    env = python.parent.parent
    if not python.exists():
        print(f"creating {_shown(env)} (python -m venv)", file=sys.stderr, flush=True)
        subprocess.run([sys.executable, "-m", "venv", str(env)], check=True)
    print(f"installing dynamax=={DYNAMAX_VERSION} into {_shown(env)}", file=sys.stderr, flush=True)
    subprocess.run(
        [str(python), "-m", "pip", "install", "--quiet", f"dynamax=={DYNAMAX_VERSION}"], check=True
    )


def run_worker(
    python: Path, spec: dict, arrays: dict[str, np.ndarray], timeout: float, worker: Path = WORKER
) -> dict:
    """Run ``worker`` (default: dynamax_worker.py) under ``python`` on ``spec`` and ``arrays``.

    Returns the worker's JSON with ``status`` 'ok' and its output arrays under ``arrays``, or
    ``status`` 'not run' / 'failed' with a ``reason``.
    """
    if not Path(python).exists():
        return {
            "status": "not run",
            "reason": f"no dynamax environment at {_shown(python)} (pass {DYNAMAX_SETUP}, or "
            f"run {DYNAMAX_SETUP_ALONE}, or point --dynamax-python at one)",
        }
    with tempfile.TemporaryDirectory(prefix="filterkit-bench-dynamax-") as tmp:
        paths = [Path(tmp) / n for n in ("spec.json", "data.npz", "out.json", "out.npz")]
        paths[0].write_text(json.dumps(spec))
        np.savez(paths[1], **arrays)
        try:
            proc = subprocess.run(
                [str(python), str(worker), *map(str, paths)],
                capture_output=True,
                text=True,
                timeout=timeout,
            )
        except subprocess.TimeoutExpired:
            return {"status": "failed", "reason": f"timed out after {timeout:.0f} s"}
        if proc.returncode != 0:
            tail = (proc.stderr or proc.stdout).strip().splitlines()[-5:]
            return {
                "status": "failed",
                "reason": " | ".join(tail) or f"exit status {proc.returncode}",
            }
        result = json.loads(paths[2].read_text())
        with np.load(paths[3]) as out:
            result["arrays"] = {key: out[key] for key in out.files}
    result["status"] = "ok"
    return result


class DynamaxServer:
    """dynamax_worker.py --serve in dynamax's environment: one timed call per request."""

    def __init__(
        self,
        python: Path,
        spec: dict,
        arrays: dict,
        tmp: Path,
        *,
        worker: Path = WORKER,
        cpus: set[int] | None = None,
    ) -> None:
        spec_path, data_path = tmp / f"{id(self)}.json", tmp / f"{id(self)}.npz"
        spec_path.write_text(json.dumps(spec))
        np.savez(data_path, **arrays)
        self.proc = subprocess.Popen(
            [str(python), str(worker), "--serve", str(spec_path), str(data_path)],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
            preexec_fn=None if cpus is None else lambda: os.sched_setaffinity(0, cpus),
        )
        ready = self.proc.stdout.readline().strip()
        if ready != "ready":
            self.proc.kill()
            raise RuntimeError(f"dynamax server did not start (said {ready!r})")

    def call(self, job: str, cold_index: int | None) -> tuple[float, int]:
        """(seconds, minor page faults) of one call of ``job``, warm or with new parameters."""
        mode = "warm" if cold_index is None else f"cold {cold_index}"
        self.proc.stdin.write(f"{job} {mode}\n")
        self.proc.stdin.flush()
        seconds, faults = self.proc.stdout.readline().split()
        return float(seconds), int(faults)

    def close(self) -> None:
        self.proc.stdin.close()
        self.proc.wait(timeout=30)


def main() -> None:
    parser = argparse.ArgumentParser(
        description="Create the dynamax environment of the benchmarks."
    )
    parser.add_argument("--dynamax-python", default=DEFAULT_DYNAMAX_PYTHON, type=Path)
    args = parser.parse_args()
    create_dynamax_env(args.dynamax_python)
    version = subprocess.run(
        [
            str(args.dynamax_python),
            "-c",
            "import dynamax, jax; print(dynamax.__version__, jax.__version__)",
        ],
        capture_output=True,
        text=True,
        check=True,
    ).stdout.split()
    print(f"{_shown(args.dynamax_python)}: dynamax {version[0]}, jax {version[1]}")


if __name__ == "__main__":
    main()
