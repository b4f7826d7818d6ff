"""Every expected command-line failure is one line naming the path and the cause, exit status 2."""

from __future__ import annotations

import errno
import importlib
import os
from pathlib import Path

import numpy as np
import pytest

from filterkit.cli import main
from filterkit.data import SequenceRecord, save_dataset

QUICK = ["--batch", "1", "--steps", "3"]


def _error_line(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert "Traceback" not in err
    lines = err.splitlines()
    assert len(lines) == 1, err
    return lines[0]


def _dataset(tmp_path: Path) -> Path:
    rng = np.random.default_rng(0)
    records = [
        SequenceRecord(
            state=rng.normal(size=(20, 2)), action=None, obs={"y": rng.normal(size=(20, 1))}
        )
        for _ in range(4)
    ]
    return save_dataset(tmp_path / "data.h5", records, rate_hz=10.0, state_names=["p", "v"])


@pytest.mark.parametrize("kind", ["missing", "truncated", "text"])
def test_unreadable_input_is_one_line_naming_the_path(tmp_path: Path, capsys, kind: str) -> None:
    path = tmp_path / f"{kind}.h5"
    if kind == "truncated":
        whole = _dataset(tmp_path).read_bytes()
        path.write_bytes(whole[: len(whole) // 3])
    elif kind == "text":
        path.write_text("not hdf5\n")
    assert main(["compare", "--data", str(path), "--filters", "dekf", "--folds", "2"]) == 2
    line = _error_line(capsys)
    assert line.startswith("error: ") and str(path) in line
    cause = "no such file" if kind == "missing" else "not a readable HDF5 file"
    assert cause in line


def test_unwritable_output_is_refused_before_the_run(tmp_path: Path, capsys, monkeypatch) -> None:
    calls = []
    monkeypatch.setattr("filterkit.cli.compare_command.compare", lambda *a, **k: calls.append(1))
    folder = tmp_path / "out"
    folder.mkdir()
    args = ["compare", "--task", "linear", "--filters", "kf", *QUICK]
    assert main([*args, "--json", str(folder)]) == 2
    assert f"--json: cannot write {str(folder)!r}: it is a directory" in _error_line(capsys)
    blocker = tmp_path / "file"
    blocker.write_text("")
    assert main([*args, "--plot", str(blocker / "plot.png")]) == 2
    assert f"{str(blocker)!r} is not a directory" in _error_line(capsys)
    if os.geteuid() != 0:  # root may write anywhere
        folder.chmod(0o500)
        try:
            assert main([*args, "--json", str(folder / "r.json")]) == 2
            assert "Permission denied" in _error_line(capsys)
        finally:
            folder.chmod(0o700)
    assert calls == []  # refused before any filtering


@pytest.mark.skipif(not os.path.isdir("/proc/self"), reason="needs a /proc file system")
@pytest.mark.parametrize("command", ["compare-data", "train", "generate", "broad"])
def test_an_output_folder_that_cannot_be_made_is_refused_before_any_work(
    tmp_path: Path, capsys, monkeypatch, command: str
) -> None:
    """/proc takes no new folder, even for root (whom every permission check lets through)."""
    calls = []

    def no_work(*args, **kwargs):
        calls.append(1)
        raise AssertionError("the work started")

    for module, name in (
        ("filterkit.cli.compare_command", "compare_dataset"),
        ("filterkit.cli.train_command", "_dataset_training"),
        ("filterkit.apps.softrobot.generation", "save_dataset"),
        ("filterkit.apps.broad.benchmark", "run_broad_benchmark"),
    ):
        # import_module: the package's function of the same name shadows the module
        monkeypatch.setattr(importlib.import_module(module), name, no_work)
    out = "/proc/nope/x.json"
    data = str(_dataset(tmp_path))
    argv = {
        "compare-data": ["compare", "--data", data, "--filters", "dekf", "--json", out],
        "train": ["train", "--data", data, "--filter", "dekf", "--out", "/proc/nope/model"],
        "generate": ["generate", "softrobot", "--trials", "1", "--no-images", "--out", out],
        "broad": ["compare", "--task", "broad", "--data", str(tmp_path), "--json", out],
    }[command]
    assert main(argv) == 2
    line = _error_line(capsys)
    assert "cannot write" in line and "/proc/nope" in line
    assert calls == []
    assert not Path("/proc/nope").exists()


def test_the_write_check_leaves_no_folder_or_file_behind(tmp_path: Path) -> None:
    from filterkit.atomic import check_writable

    check_writable("--json", tmp_path / "a" / "b" / "r.json")
    assert list(tmp_path.iterdir()) == []


def test_a_full_disk_is_one_line_and_leaves_nothing_behind(
    tmp_path: Path, capsys, monkeypatch
) -> None:
    """ENOSPC while writing the JSON (and EROFS from the clean-up) reports the real error."""

    def full(self, *args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device", str(self))

    monkeypatch.setattr(Path, "write_text", full)
    real_unlink = Path.unlink

    def read_only_unlink(self, missing_ok=False):
        real_unlink(self, missing_ok=missing_ok)
        raise OSError(errno.EROFS, "Read-only file system", str(self))

    monkeypatch.setattr(Path, "unlink", read_only_unlink)
    out = tmp_path / "r.json"
    status = main(["compare", "--task", "linear", "--filters", "kf", *QUICK, "--json", str(out)])
    assert status == 2
    line = _error_line(capsys)
    assert "No space left on device" in line and "r.json" in line
    assert list(tmp_path.iterdir()) == []
