"""Disturbance features of IMU samples: what a person would look at to distrust a sensor.

All features are causal (sample t uses samples up to t only) and computed from the raw readings
and the per-trial reference field, never from a filter's estimate, so that a whole sequence's
features are one vectorised call before filtering. Per sample ``t`` (``FEATURE_NAMES``):

* ``acc_norm`` -- ``| |a| - g |`` (m/s²): linear acceleration, tapping;
* ``acc_norm_avg`` -- the RMS of ``|a| - g`` over the last ``window_s`` seconds (vibration);
* ``gyro_norm`` -- ``|ω|`` (rad/s): fast motion, when gravity is hardest to separate;
* ``mag_norm`` -- ``| |m| - |m_E| |`` (µT): a magnet changes the field's strength;
* ``mag_norm_avg`` -- its running mean over ``window_s``;
* ``dip`` -- ``|dip - dip_E|`` (deg), the measured dip ``asin(-(m · a) / (|m| |a|))`` taking the
  accelerometer's direction as up: a magnet also turns the field;
* ``dip_avg`` -- its running mean over ``window_s``.

Every raw value ``v`` enters as ``log1p(v / unit)`` with the units in ``FEATURE_UNITS``: inputs of
order one for a small network, and the tails (a tap of 30 m/s², a magnet of 100 µT) compressed.
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
from torch import Tensor

from ..._checks import check_tensor
from .imu_models import GRAVITY

FEATURE_NAMES = (
    "acc_norm",
    "acc_norm_avg",
    "gyro_norm",
    "mag_norm",
    "mag_norm_avg",
    "dip",
    "dip_avg",
)
FEATURE_UNITS = (1.0, 1.0, 1.0, 5.0, 5.0, 5.0, 5.0)  # m/s², m/s², rad/s, µT, µT, deg, deg
FEATURE_COUNT = len(FEATURE_NAMES)

__all__ = [
    "FEATURE_NAMES",
    "FEATURE_UNITS",
    "FEATURE_COUNT",
    "running_mean",
    "disturbance_features",
    "reference_norm_and_dip",
]


def running_mean(x: Tensor, window: int) -> Tensor:
    """Causal mean of ``x`` [B, T, ...] over the last ``window`` samples (fewer at the start)."""
    if window < 1:
        raise ValueError(f"window: expected at least 1 sample, got {window}")
    total = torch.cumsum(x, dim=1)
    shifted = torch.cat([torch.zeros_like(total[:, :window]), total[:, :-window]], dim=1)[
        :, : x.shape[1]
    ]
    count = torch.arange(1, x.shape[1] + 1, dtype=x.dtype, device=x.device).clamp(max=window)
    return (total - shifted) / count.reshape(1, -1, *([1] * (x.dim() - 2)))


def reference_norm_and_dip(reference: Tensor) -> tuple[Tensor, Tensor]:
    """``(|m_E| [B], dip [B] rad)`` of the earth-frame reference field ``m_E`` [B, 3] (ENU, z up)."""
    norm = reference.norm(dim=-1)
    dip = torch.asin((-reference[:, 2] / norm.clamp_min(1e-9)).clamp(-1.0, 1.0))
    return norm, dip


def disturbance_features(
    observations: Mapping[str, Tensor],
    actions: Tensor,
    reference: Tensor,
    *,
    rate_hz: float,
    window_s: float = 0.5,
) -> Tensor:
    """The features ``FEATURE_NAMES`` [B, T, 7] of a batch of IMU sequences.

    Args:
        observations: {"acc": [B, T, 3] (m/s²), "mag": [B, T, 3] (µT)}.
        actions: gyroscope [B, T, 3] (rad/s).
        reference: the earth-frame magnetic field [B, 3] (µT) of each sequence, e.g. from
            :func:`~filterkit.apps.broad.imu_models.initial_orientation`.
        rate_hz: sampling rate (for the running windows).
        window_s: length of the running windows in seconds.
    """
    for name in ("acc", "mag"):
        if name not in observations:
            raise ValueError(
                f"observations: expected the modalities 'acc' and 'mag', got {sorted(observations)}"
            )
    sizes: dict[str, int] = {}
    acc = check_tensor("observations['acc']", observations["acc"], ("B", "T", 3), sizes=sizes)
    mag = check_tensor("observations['mag']", observations["mag"], ("B", "T", 3), sizes=sizes)
    gyr = check_tensor("actions", actions, ("B", "T", 3), sizes=sizes)
    reference = check_tensor("reference", reference, ("B", 3), sizes=sizes)
    if not rate_hz > 0:
        raise ValueError(f"rate_hz: expected a positive rate, got {rate_hz!r}")
    window = max(1, int(round(window_s * rate_hz)))
    acc_norm = acc.norm(dim=-1).clamp_min(1e-9)
    mag_norm = mag.norm(dim=-1).clamp_min(1e-9)
    ref_norm, ref_dip = reference_norm_and_dip(reference)
    acc_excess = acc_norm - GRAVITY
    mag_excess = (mag_norm - ref_norm[:, None]).abs()
    dip = torch.asin((-(mag * acc).sum(-1) / (mag_norm * acc_norm)).clamp(-1.0, 1.0))
    dip_dev = torch.rad2deg((dip - ref_dip[:, None]).abs())
    raw = torch.stack(
        [
            acc_excess.abs(),
            running_mean(acc_excess.square(), window).clamp_min(0.0).sqrt(),
            gyr.norm(dim=-1),
            mag_excess,
            running_mean(mag_excess, window),
            dip_dev,
            running_mean(dip_dev, window),
        ],
        dim=-1,
    )
    units = torch.tensor(FEATURE_UNITS, dtype=raw.dtype, device=raw.device)
    return torch.log1p(raw / units)
