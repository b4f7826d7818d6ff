"""BROAD's orientation error metric: total, heading and inclination RMSE in degrees.

Definitions (quaternions w, x, y, z, sensor-to-earth, see :mod:`filterkit.quaternion`):

1. **Earth-frame error.** For an estimate ``q_est(t)`` (in the IMU filter's earth frame, whose
   north comes from the magnetometer) and the ground truth ``q_ref(t)`` (in the motion-capture ENU
   frame), ``q_err(t) = q_ref(t) * conj(q_est(t))``. It maps the estimate's earth frame onto the
   reference's; for a perfect estimate it is a constant rotation about the vertical (the two earth
   frames share the vertical, defined by gravity, but not their heading).
2. **Heading / inclination split.** Write ``q_err = q_head * q_incl`` with ``q_head`` a rotation
   about the earth's vertical z and ``q_incl`` a rotation about a horizontal axis. With
   ``q_err = (w, x, y, z)``: heading angle ``psi = 2 atan2(z, w)`` and inclination angle
   ``2 arccos(sqrt(w^2 + z^2))``. The inclination error is the angle between the true and the
   estimated vertical direction (as seen in the sensor frame); it does not depend on heading.
3. **Heading offset.** ``delta`` is the circular mean of ``psi(t)`` over the scored samples,
   ``atan2(mean sin psi, mean cos psi)`` -- the offset that best aligns the two earth frames in
   heading (it minimises the sum of ``1 - cos(psi - delta)``). It is removed from the left,
   ``q_err' = q_z(-delta) * q_err``, which is the same as correcting the estimate by the constant
   earth-frame rotation ``q_z(delta)``; the heading angle becomes ``wrap(psi - delta)`` and the
   inclination part is unchanged.
4. **Errors per sample** (degrees): total ``e_tot = 2 arccos |w'|`` (the angle of ``q_err'``, in
   [0, 180]); heading ``e_head = |wrap(psi - delta)|``, in [0, 180]; inclination
   ``e_inc = 2 arccos sqrt(w'^2 + z'^2)``, in [0, 180].
5. **Scores.** The RMSE of each error over the scored samples: the movement phase
   (``movement == 1``) where the ground truth is valid (no NaN). The heading offset is estimated
   from the same samples. A trial's scores are reported per trial; groups average the per-trial
   RMSE values (as the BROAD paper does).

This follows the BROAD publication (Laidig et al., Data 6(7), 2021, doi:10.3390/data6070072). Two
notes on the relation to BROAD's own evaluation: (a) its error quaternion is the inverse of
``q_err`` here, which changes no angle; (b) the published ground truth is already expressed in a
frame aligned with magnetic north, and BROAD's scripts score 9D estimates *without* removing a
heading offset -- ``remove_offset=False`` gives exactly that score. With the offset removed (the
default here) a constant heading misalignment costs nothing, which also makes 6D estimates (no
magnetometer) and estimates in other earth frames comparable. The offset estimator (circular
mean) is this module's choice.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from ... import quaternion as quat
from ...circular import wrap_angle

__all__ = [
    "BroadErrors",
    "earth_frame_error",
    "heading_angle",
    "inclination_angle",
    "estimate_heading_offset",
    "remove_heading_offset",
    "error_angles",
    "broad_errors",
]


@dataclass
class BroadErrors:
    """Scores in degrees, one value per trial ([B]), and the per-sample error angles [B, T]."""

    total: Tensor
    heading: Tensor
    inclination: Tensor
    heading_offset: Tensor  # [B] degrees, the removed offset delta
    samples: dict[
        str, Tensor
    ]  # per-sample angles [B, T] in degrees (NaN outside the scored samples)
    count: Tensor  # [B] scored samples

    def as_dict(self, index: int | None = None) -> dict[str, float]:
        """``{"total", "heading", "inclination", "heading_offset"}`` of trial ``index`` (or the mean)."""
        pick = (lambda x: float(x[index])) if index is not None else (lambda x: float(x.mean()))
        return {
            "total": pick(self.total),
            "heading": pick(self.heading),
            "inclination": pick(self.inclination),
            "heading_offset": pick(self.heading_offset),
        }


def _as_tensor(x, dtype=torch.float64) -> Tensor:
    if isinstance(x, Tensor):
        return x.to(dtype)
    return torch.as_tensor(np.asarray(x), dtype=dtype)


def earth_frame_error(estimate: Tensor, reference: Tensor) -> Tensor:
    """``q_ref * conj(q_est)`` [..., 4] (step 1); NaN propagates from either input."""
    return quat.multiply(quat.normalize(reference), quat.conjugate(quat.normalize(estimate)))


def heading_angle(q_err: Tensor) -> Tensor:
    """Heading part of an earth-frame rotation, ``2 atan2(z, w)`` wrapped to (-pi, pi] (rad)."""
    return wrap_angle(2.0 * torch.atan2(q_err[..., 3], q_err[..., 0]))


def inclination_angle(q_err: Tensor) -> Tensor:
    """Inclination part of an earth-frame rotation, ``2 arccos sqrt(w^2 + z^2)`` (rad)."""
    wz = torch.sqrt(q_err[..., 0] ** 2 + q_err[..., 3] ** 2).clamp(max=1.0)
    return 2.0 * torch.acos(wz)


def estimate_heading_offset(q_err: Tensor, mask: Tensor | None = None) -> Tensor:
    """Circular mean of the heading angle of ``q_err`` [..., T, 4] over ``mask`` [..., T] (rad, [...])."""
    psi = heading_angle(q_err)
    if mask is None:
        mask = ~torch.isnan(psi)
    mask = mask & ~torch.isnan(psi)
    psi = torch.where(mask, psi, torch.zeros_like(psi))
    weight = mask.to(psi.dtype)
    s = (torch.sin(psi) * weight).sum(-1)
    c = (torch.cos(psi) * weight).sum(-1)
    return torch.atan2(s, c)


def remove_heading_offset(q_err: Tensor, offset: Tensor) -> Tensor:
    """``q_z(-offset) * q_err``: ``q_err`` [..., T, 4] with the heading offset [...] (rad) taken out."""
    half = -0.5 * offset
    zeros = torch.zeros_like(half)
    q_off = torch.stack([torch.cos(half), zeros, zeros, torch.sin(half)], dim=-1)
    return quat.multiply(q_off.unsqueeze(-2), q_err)


def error_angles(
    estimate: Tensor,
    reference: Tensor,
    mask: Tensor | None = None,
    *,
    remove_offset: bool = True,
) -> tuple[dict[str, Tensor], Tensor]:
    """Per-sample total, heading and inclination errors (rad) of ``estimate`` vs ``reference`` [..., T, 4].

    Returns ``({"total", "heading", "inclination"}: [..., T], heading offset [...] rad)``; the offset
    is estimated over ``mask`` [..., T] (default: every valid sample) and removed when ``remove_offset``.
    """
    q_err = earth_frame_error(estimate, reference)
    if remove_offset:
        offset = estimate_heading_offset(q_err, mask)
        q_err = remove_heading_offset(q_err, offset)
    else:
        offset = torch.zeros(q_err.shape[:-2], dtype=q_err.dtype, device=q_err.device)
    angles = {
        "total": quat.rotation_angle(q_err),
        "heading": heading_angle(q_err).abs(),
        "inclination": inclination_angle(q_err),
    }
    return angles, offset


def broad_errors(
    estimate,
    reference,
    movement=None,
    valid=None,
    *,
    remove_offset: bool = True,
) -> BroadErrors:
    """BROAD scores (degrees) of ``estimate`` vs ``reference``, [B, T, 4] or [T, 4] (numpy or torch).

    ``movement`` [B, T] / [T] selects the movement phase (default: all samples); ``valid`` defaults to
    "no NaN in either quaternion". Extra state columns (e.g. gyroscope bias, [..., 7]) are ignored.
    """
    est = _as_tensor(estimate)[..., :4]
    ref = _as_tensor(reference)[..., :4]
    single = est.dim() == 2
    if single:
        est, ref = est.unsqueeze(0), ref.unsqueeze(0)
    if est.shape != ref.shape:
        raise ValueError(
            f"estimate: expected the reference's shape {list(ref.shape)}, got {list(est.shape)}"
        )
    finite = ~(torch.isnan(est).any(-1) | torch.isnan(ref).any(-1))
    mask = finite
    if valid is not None:
        v = torch.as_tensor(np.asarray(valid) if not isinstance(valid, Tensor) else valid).to(
            torch.bool
        )
        mask = mask & (v.unsqueeze(0) if single else v).to(mask.device)
    if movement is not None:
        m = torch.as_tensor(
            np.asarray(movement) if not isinstance(movement, Tensor) else movement
        ).to(torch.bool)
        mask = mask & (m.unsqueeze(0) if single else m).to(mask.device)
    angles, offset = error_angles(est, ref, mask, remove_offset=remove_offset)
    count = mask.sum(-1)
    weight = mask.to(est.dtype)

    def rmse_deg(x: Tensor) -> Tensor:
        x = torch.where(mask, x, torch.zeros_like(x))
        return torch.rad2deg(torch.sqrt((x * x * weight).sum(-1) / count.clamp_min(1)))

    nan = torch.tensor(float("nan"), dtype=est.dtype)
    samples = {k: torch.where(mask, torch.rad2deg(v), nan) for k, v in angles.items()}
    return BroadErrors(
        total=rmse_deg(angles["total"]),
        heading=rmse_deg(angles["heading"]),
        inclination=rmse_deg(angles["inclination"]),
        heading_offset=torch.rad2deg(offset),
        samples=samples,
        count=count,
    )
