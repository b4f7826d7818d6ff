"""A missing optional dependency ends the command line in one line naming the extra, exit status 2."""

from __future__ import annotations

import importlib.util
import sys

import pytest

from filterkit.cli import main


def test_generate_softrobot_without_mujoco_is_one_line(monkeypatch, capsys) -> None:
    real = importlib.util.find_spec
    # Simulate an installation without mujoco: filterkit.apps.softrobot checks for it on import.
    monkeypatch.setattr(
        importlib.util, "find_spec", lambda name, *a: None if name == "mujoco" else real(name, *a)
    )
    for name in [m for m in sys.modules if m.startswith("filterkit.apps.softrobot")]:
        monkeypatch.delitem(sys.modules, name)
    status = main(["generate", "softrobot", "--trials", "1", "--out", "unused.h5"])
    err = capsys.readouterr().err.strip()
    assert status == 2
    assert "Traceback" not in err and len(err.splitlines()) == 1, err
    assert err.startswith("error: ") and "'mujoco'" in err
    assert "pip install 'filterkit[softrobot]'" in err


def test_other_import_errors_keep_their_traceback(monkeypatch) -> None:
    import filterkit.apps.softrobot

    def broken(argv):
        raise ImportError("cannot import name 'x' from 'y'")

    monkeypatch.setattr(filterkit.apps.softrobot, "main_generate", broken)
    with pytest.raises(ImportError, match="cannot import name 'x'"):
        main(["generate", "softrobot", "--trials", "1", "--out", "unused.h5"])
