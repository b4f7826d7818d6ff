"""The two scores of the soft-robot experiments, defined once.

The state is the hand tip's pose ``[x, y, z, qx, qy, qz, qw]`` (metres, unit quaternion with the
scalar last, as :data:`filterkit.softrobot.STATE_NAMES`).

* **End-effector error** (cm): the Euclidean distance between the estimated and the true tip
  position, ``100 * ||p_hat - p||``; its mean over steps and sequences is the *EE MAE* of the
  paper's tables.
* **Orientation error** (degrees): the geodesic angle of the rotation between the estimated and
  the true tip orientation, ``2 atan2(|v|, |w|)`` for ``(w, v) = q_hat * conj(q)``, after the
  estimate is normalised to unit length (learned filters do not keep it unit). It lies in
  [0, 180] and does not depend on the sign of either quaternion.
"""

from __future__ import annotations

import torch
from torch import Tensor

from ...quaternion import angle_between

POSE_DIM = 7
_XYZW_TO_WXYZ = [3, 0, 1, 2]


def _check_poses(estimate: Tensor, truth: Tensor) -> None:
    for name, value in (("estimate", estimate), ("truth", truth)):
        if not isinstance(value, Tensor) or value.dim() < 1 or value.shape[-1] != POSE_DIM:
            got = list(value.shape) if isinstance(value, Tensor) else type(value).__name__
            raise ValueError(
                f"{name}: expected poses [..., {POSE_DIM}] (x, y, z, qx, qy, qz, qw), got {got}"
            )
    if estimate.shape != truth.shape:
        raise ValueError(
            f"estimate: expected the shape of truth {list(truth.shape)}, got {list(estimate.shape)}"
        )


def end_effector_error_cm(estimate: Tensor, truth: Tensor) -> Tensor:
    """Tip position error in cm, ``[...]``, of poses ``estimate`` and ``truth`` ``[..., 7]`` (metres)."""
    _check_poses(estimate, truth)
    return 100.0 * (estimate[..., :3] - truth[..., :3]).norm(dim=-1)


def orientation_error_deg(estimate: Tensor, truth: Tensor) -> Tensor:
    """Geodesic angle in degrees, ``[...]``, between the orientations of poses ``[..., 7]``.

    The estimated quaternion is normalised first; the true one is assumed unit (it is normalised
    too, which changes nothing for unit quaternions).
    """
    _check_poses(estimate, truth)
    angle = angle_between(estimate[..., 3:][..., _XYZW_TO_WXYZ], truth[..., 3:][..., _XYZW_TO_WXYZ])
    return torch.rad2deg(angle)


def pose_scores(estimate: Tensor, truth: Tensor) -> dict[str, float]:
    """``{'ee_mae_cm', 'orientation_deg'}``: both errors averaged over every sequence and step.

    ``estimate`` and ``truth`` are ``[B, T, 7]`` (or any ``[..., 7]``), in metres.
    """
    return {
        "ee_mae_cm": float(end_effector_error_cm(estimate, truth).mean()),
        "orientation_deg": float(orientation_error_deg(estimate, truth).mean()),
    }
