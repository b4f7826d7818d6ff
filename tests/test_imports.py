"""First run: a light ``import filterkit``, optional dependencies that name their extra, the CLI's name.

Heavy third-party modules load on first use, not with ``import filterkit``; that is checked in a
fresh interpreter, since this test session has imported them all already.
"""

from __future__ import annotations

import importlib
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from filterkit import _optional
from filterkit.cli import build_parser

ROOT = Path(__file__).resolve().parents[1]
HEAVY = ("filterpy", "casadi", "control", "h5py", "matplotlib", "mujoco", "vqf", "scipy")


def _python(code: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120
    )


def test_import_is_light_and_backends_load_on_first_use() -> None:
    # One fresh interpreter: `import filterkit` loads none of HEAVY; then the filterpy adapter and
    # a casadi model import their backend when used and compute what they did before (a filterpy
    # KF step equals the closed-form KF step; casadi's Jacobian of x0 * x1 is [x1, x0]).
    code = f"""
import sys, torch, filterkit
print(",".join(m for m in {HEAVY!r} if m in sys.modules))
print("torch" in sys.modules and "numpy" in sys.modules)
from filterkit import FilterpyKalmanFilter, Gaussian, LinearMeasurementModel, LinearProcessModel
A = torch.tensor([[1.0, 1.0], [0.0, 1.0]], dtype=torch.float64)
H = torch.tensor([[1.0, 0.0]], dtype=torch.float64)
Q, R = 0.1 * torch.eye(2, dtype=torch.float64), torch.tensor([[0.5]], dtype=torch.float64)
kf = FilterpyKalmanFilter(
    LinearProcessModel(A, noise_covariance=Q), LinearMeasurementModel(H, noise_covariance=R)
)
y = torch.tensor([[[2.0]]], dtype=torch.float64)
initial = Gaussian(torch.zeros(1, 2, dtype=torch.float64), torch.eye(2, dtype=torch.float64)[None])
out = kf({{"y": y}}, initial=initial)
print("filterpy" in sys.modules)
P = A @ A.T + Q
K = P @ H.T / (H @ P @ H.T + R)
torch.testing.assert_close(out.means[0, 0], (K @ y[0, 0]).reshape(2), rtol=1e-12, atol=1e-12)
import casadi
from filterkit import CasadiMeasurementModel
x = casadi.SX.sym("x", 2)
h = CasadiMeasurementModel(x, casadi.vertcat(x[0] * x[1]), noise_covariance=torch.eye(1))
state = torch.tensor([[2.0, 3.0]], dtype=torch.float64)
torch.testing.assert_close(h.jacobian(state), torch.tensor([[[3.0, 2.0]]], dtype=torch.float64))
print("ok")
"""
    run = _python(code)
    assert run.returncode == 0, run.stderr
    loaded, core, filterpy_loaded, done = run.stdout.split("\n")[:4]
    assert loaded == "", f"import filterkit loaded {loaded}"
    assert core == "True"
    assert filterpy_loaded == "True" and done == "ok"


def test_require_names_the_extra(monkeypatch) -> None:
    monkeypatch.setitem(sys.modules, "mujoco", None)  # import of mujoco now fails, as if absent
    with pytest.raises(ModuleNotFoundError) as info:
        _optional.require("mujoco", extra="softrobot", purpose="the soft robot")
    message = str(info.value)
    assert "pip install 'filterkit[softrobot]'" in message
    assert "the soft robot needs" in message and "'mujoco'" in message
    assert info.value.name == "mujoco"
    with pytest.raises(ImportError, match=r"filterkit\[softrobot\]"):
        _optional.check_installed("mujoco", extra="softrobot")


def test_require_returns_an_installed_module() -> None:
    assert _optional.require("numpy", extra="unused") is np
    _optional.check_installed("torch", extra="unused")  # installed: nothing raised
    assert importlib.import_module("torch") is torch


def test_require_passes_through_a_broken_dependency(tmp_path, monkeypatch) -> None:
    # An installed package failing on one of *its* imports is not "install the extra": that error
    # is shown as it is, naming the module really missing.
    package = tmp_path / "filterkit_test_broken_pkg"
    package.mkdir()
    (package / "__init__.py").write_text("import filterkit_test_absent_dependency\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    with pytest.raises(ModuleNotFoundError) as info:
        _optional.require("filterkit_test_broken_pkg", extra="x")
    assert info.value.name == "filterkit_test_absent_dependency"
    assert "filterkit[x]" not in str(info.value)
    monkeypatch.delitem(sys.modules, "filterkit_test_broken_pkg", raising=False)


def test_vqf_peer_names_the_broad_extra(monkeypatch) -> None:
    from filterkit.apps.broad import vqf_peer

    monkeypatch.setitem(sys.modules, "vqf", None)
    assert not vqf_peer.vqf_available()
    with pytest.raises(ModuleNotFoundError, match=r"pip install 'filterkit\[broad\]'"):
        vqf_peer._require()


def test_generate_softrobot_without_mujoco_names_the_extra() -> None:
    code = (
        "import sys\n"
        "sys.modules['mujoco'] = None\n"
        "from filterkit.cli import main\n"
        "sys.exit(main(['generate', 'softrobot', '--help']))\n"
    )
    run = _python(code)
    # One line naming the extra, exit status 2 (tests/test_cli_optional.py checks main() itself).
    assert run.returncode == 2
    assert "pip install 'filterkit[softrobot]'" in run.stderr
    assert "Traceback" not in run.stderr


@pytest.mark.parametrize("argv", [[], ["compare"], ["generate"]])
def test_cli_help_reads_filterkit_in_plain_text(argv, capsys) -> None:
    with pytest.raises(SystemExit) as info:
        build_parser().parse_args([*argv, "--help"])
    assert info.value.code == 0
    text = capsys.readouterr().out
    assert text.startswith(f"usage: {' '.join(['filterkit', *argv])} ")
    assert "python -m" not in text
    for markup in ("``", ":class:", ":func:", ":mod:", ".. "):
        assert markup not in text, f"rST markup {markup!r} in the help"
