"""The scores of the soft-robot experiments, defined once.

The state is the hand tip's pose ``[x, y, z, qx, qy, qz, qw]`` (metres, unit quaternion with the
scalar last, as :data:`filterkit.apps.softrobot.STATE_NAMES`), the layout generated files declare in
their attributes (:data:`POSE_LAYOUT`; any file's own declaration can be passed instead).

* **End-effector error** (cm): the Euclidean distance between the estimated and the true tip
  position, ``100 * ||p_hat - p||``; its mean over steps and sequences is the *EE MAE* of the
  paper's tables.
* **Orientation error** (degrees): the geodesic angle of the rotation between the estimated and
  the true tip orientation, ``2 atan2(|v|, |w|)`` for ``(w, v) = q_hat * conj(q)``, after the
  estimate is normalised to unit length (learned filters do not keep it unit). It lies in
  [0, 180] and does not depend on the sign of either quaternion.

On a dataset file the scores follow the layout the file declares (:func:`layout_scores`): the
two above when it has a position in a length unit and a quaternion, the position error in the
file's unit when that unit is not a length, a wrapped RMSE per angle and an RMSE over the
other columns.
"""

from __future__ import annotations

import torch
from torch import Tensor

from ....data import LENGTH_UNITS_CM, StateLayout, layout_errors
from ....quaternion import angle_between
from ..arm_model import STATE_NAMES, STATE_UNITS

POSE_DIM = 7
POSE_LAYOUT = StateLayout(
    names=STATE_NAMES,
    units=STATE_UNITS,
    position=(0, 1, 2),
    position_unit="m",
    quaternion=(6, 3, 4, 5),
)
"""The tip pose's layout as generated files declare it (position in m, quaternion x, y, z, w);
both scores read the state through it, as :func:`filterkit.data.layout_errors` does."""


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
    index = list(POSE_LAYOUT.position)
    return 100.0 * (estimate[..., index] - truth[..., index]).norm(dim=-1)


def orientation_error_deg(estimate: Tensor, truth: Tensor) -> Tensor:
    """Geodesic angle in degrees, ``[...]``, between the orientations of poses ``[..., 7]``.

    The estimated quaternion is normalised first; the true one is assumed unit (it is normalised
    too, which changes nothing for unit quaternions).
    """
    _check_poses(estimate, truth)
    index = list(POSE_LAYOUT.quaternion)
    return torch.rad2deg(angle_between(estimate[..., index], truth[..., index]))


def layout_scores(estimate: Tensor, truth: Tensor, *, layout: StateLayout) -> dict[str, float]:
    """The experiments' scores of states ``[..., D]`` laid out as ``layout`` (file units),
    averaged over every sequence and step.

    ``ee_mae_cm`` (position in a length unit) or ``position_error`` (the file's unit);
    ``orientation_deg`` (a quaternion); ``angle_rmse/<name>`` per angle (radians, wrapped);
    ``rmse`` over the angles and the columns in no role, when there are other columns. The
    first key is what a table ranks by.
    """
    if estimate.shape != truth.shape or estimate.shape[-1:] != (len(layout.names),):
        raise ValueError(
            f"estimate: expected states [..., {len(layout.names)}] of the truth's shape "
            f"{list(truth.shape)}, got {list(estimate.shape)}"
        )
    flat = estimate.reshape(1, -1, estimate.shape[-1]), truth.reshape(1, -1, truth.shape[-1])
    valid = torch.ones(flat[1].shape[:2], dtype=torch.bool, device=truth.device)
    errors = layout_errors(*flat, valid, layout)
    out: dict[str, float] = {}
    if "position_error_cm" in errors:
        out["ee_mae_cm"] = errors["position_error_cm"]
    elif "position_error" in errors:
        out["position_error"] = errors["position_error"]
    if "orientation_error_deg" in errors:
        out["orientation_deg"] = errors["orientation_error_deg"]
    out.update({key: value for key, value in errors.items() if key.startswith("angle_rmse/")})
    if layout.others:
        out["rmse"] = errors["rmse"]
    return out


def pose_scores(
    estimate: Tensor, truth: Tensor, *, layout: StateLayout | None = None
) -> dict[str, float]:
    """``{'ee_mae_cm', 'orientation_deg'}``: both errors averaged over every sequence and step.

    ``estimate`` and ``truth`` are ``[B, T, 7]`` (or any ``[..., 7]``), in metres, laid out as
    :data:`POSE_LAYOUT` unless ``layout`` (e.g. :meth:`StateLayout.from_metadata` of a file)
    says otherwise; the scores are :func:`filterkit.data.layout_errors`' position error in cm and
    orientation error.
    """
    _check_poses(estimate, truth)
    layout = layout or POSE_LAYOUT
    if not layout.position or not layout.quaternion or layout.position_unit not in LENGTH_UNITS_CM:
        raise ValueError(
            "layout: expected a position with a length unit and a quaternion, got "
            f"{layout.to_dict()}"
        )
    scores = layout_scores(estimate, truth, layout=layout)
    return {key: scores[key] for key in ("ee_mae_cm", "orientation_deg")}
