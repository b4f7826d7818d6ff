"""VQF (Laidig and Seel 2023, PyPI ``vqf``) on BROAD trials, scored with the same metric.

VQF is the classical reference for this benchmark: "VQF: Highly Accurate IMU Orientation Estimation
with Bias Estimation and Magnetic Disturbance Rejection", Information Fusion 91, 2023,
doi:10.1016/j.inffus.2022.10.014. Install with ``pip install 'filterkit[broad]'`` (tested with vqf 2.1.2 and
numpy 2). This module runs its offline (acausal, whole-trial) variant ``vqf.offlineVQF`` with the
default parameters on the same resampled signals the torch filters see, so the rate is the same.
The online variant (``vqf.VQF``, causal like the torch filters) is available with ``offline=False``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from ..._optional import require
from .metric import BroadErrors, broad_errors
from .reader import BroadTrial

__all__ = ["vqf_available", "vqf_version", "run_vqf", "vqf_errors"]


def vqf_available() -> bool:
    """Whether the ``vqf`` package can be imported."""
    try:
        _require()
    except ImportError:
        return False
    return True


def vqf_version() -> str | None:
    """The installed ``vqf`` package version (e.g. ``"2.1.2"``), or None when it is not installed."""
    try:
        from importlib.metadata import version

        return version("vqf")
    except Exception:  # pragma: no cover - metadata missing
        return None


def _require():
    return require("vqf", extra="broad", purpose="the VQF peer (filterkit.apps.broad.vqf_peer)")


def run_vqf(
    trial: BroadTrial,
    *,
    use_mag: bool = True,
    offline: bool = True,
    params: Mapping[str, float] | None = None,
) -> np.ndarray:
    """Orientation estimates [T, 4] (w, x, y, z, sensor to VQF's ENU earth frame) for one trial.

    ``use_mag=False`` gives VQF's 6D (magnetometer-free) quaternion; ``params`` are VQF parameters
    (e.g. ``{"tauAcc": 3.0}``; defaults otherwise).
    """
    vqf = _require()
    dt = 1.0 / trial.rate_hz
    gyr = np.ascontiguousarray(trial.gyr, dtype=np.float64)
    acc = np.ascontiguousarray(trial.acc, dtype=np.float64)
    mag = np.ascontiguousarray(trial.mag, dtype=np.float64) if use_mag else None
    key = "quat9D" if use_mag else "quat6D"
    if offline:
        out = vqf.offlineVQF(gyr, acc, mag, dt, dict(params) if params else None)
    else:
        filt = vqf.VQF(dt, **dict(params or {}))
        out = filt.updateBatch(gyr, acc, mag)
    return np.asarray(out[key], dtype=np.float64)


def vqf_errors(
    trials: Sequence[BroadTrial],
    *,
    use_mag: bool = True,
    offline: bool = True,
    params: Mapping[str, float] | None = None,
) -> list[BroadErrors]:
    """:class:`BroadErrors` of VQF on every trial (its own length each, no padding)."""
    results = []
    for trial in trials:
        estimate = run_vqf(trial, use_mag=use_mag, offline=offline, params=params)
        results.append(broad_errors(estimate, trial.quat, trial.movement, trial.valid))
    return results
