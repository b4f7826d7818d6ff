"""What the state columns of a dataset are, and the scores that follow from it.

A file declares its state layout in root attributes (docs/data-format.md): ``state_position``
(the columns of a position), ``state_quaternion`` with ``state_quaternion_order`` ('xyzw' or
'wxyz'), ``state_angles`` (angles in radians), and units in ``state_units``. :class:`StateLayout`
holds the column indices; :func:`layout_errors` turns estimates and truths into the errors a
roboticist reads: position error in the file's unit (and in cm when that unit is a length),
geodesic orientation error in degrees, wrapped angle errors, and RMSE/MAE per other component.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from ..circular import wrap_angle
from ..quaternion import angle_between
from .format import DatasetMetadata

LENGTH_UNITS_CM = {"m": 100.0, "cm": 1.0, "mm": 0.1, "um": 1e-4, "km": 1e5, "in": 2.54, "ft": 30.48}
"""Length units a position may be declared in, with their size in centimetres."""


@dataclass(frozen=True)
class StateLayout:
    """State column indices by role; every column is in at most one role.

    ``position`` [P] indices and ``position_unit`` (None when undeclared or mixed);
    ``quaternion`` four indices in the order w, x, y, z (converted from the file's order);
    ``angles`` indices of angles in radians; ``names`` and ``units`` of every column.
    """

    names: tuple[str, ...]
    units: tuple[str, ...] | None = None
    position: tuple[int, ...] = ()
    position_unit: str | None = None
    quaternion: tuple[int, ...] = ()
    angles: tuple[int, ...] = ()

    @classmethod
    def from_metadata(cls, metadata: DatasetMetadata) -> StateLayout:
        """The layout a file's metadata declares (no roles when it declares none)."""
        names = tuple(metadata.state_names)
        index = {name: i for i, name in enumerate(names)}
        position = tuple(index[n] for n in metadata.state_position or ())
        unit = None
        if position and metadata.state_units is not None:
            found = {metadata.state_units[i] for i in position}
            unit = found.pop() if len(found) == 1 else None
        quaternion: tuple[int, ...] = ()
        if metadata.state_quaternion:
            columns = [index[n] for n in metadata.state_quaternion]
            # Stored w first, whatever the file's order, as filterkit.quaternion expects.
            quaternion = tuple(
                columns if metadata.state_quaternion_order == "wxyz" else columns[3:] + columns[:3]
            )
        angles = tuple(index[n] for n in metadata.state_angles or ())
        units = None if metadata.state_units is None else tuple(metadata.state_units)
        return cls(names, units, position, unit, quaternion, angles)

    @property
    def others(self) -> tuple[int, ...]:
        """Columns in no role: scored per component."""
        used = set(self.position) | set(self.quaternion) | set(self.angles)
        return tuple(i for i in range(len(self.names)) if i not in used)

    def to_dict(self) -> dict:
        """A JSON record (what a comparison's results say about how it scored)."""
        return {
            "position": [self.names[i] for i in self.position],
            "position_unit": self.position_unit,
            "quaternion_wxyz": [self.names[i] for i in self.quaternion],
            "angles": [self.names[i] for i in self.angles],
        }


def state_error(estimate: Tensor, truth: Tensor, layout: StateLayout) -> Tensor:
    """``estimate - truth`` [..., D] with the angle columns wrapped to [-pi, pi): the error an
    angle's period allows (an estimate of -3.1 for a truth of 3.1 is 0.083 rad off, not 6.2)."""
    error = estimate - truth
    if layout.angles:
        index = list(layout.angles)
        error = error.clone()
        error[..., index] = wrap_angle(error[..., index])
    return error


def _mean(values: Tensor, valid: Tensor) -> float:
    return float(values[valid].mean())


def layout_errors(
    estimate: Tensor, truth: Tensor, valid: Tensor, layout: StateLayout
) -> dict[str, float]:
    """Errors of ``estimate`` against ``truth`` [B, T, D] over the steps where ``valid`` [B, T].

    Keys: ``position_error`` (mean Euclidean distance, the file's unit) and
    ``position_error_cm`` (when that unit is a length); ``orientation_error_deg`` (mean
    geodesic angle; the estimated quaternion is normalised first, the sign does not matter);
    ``angle_rmse/<name>`` (wrapped to [-pi, pi]); ``rmse/<name>`` and ``mae/<name>`` for every
    other column; ``rmse`` and ``mae`` over all those other columns and the angles together
    (None-free: a key is present only when its columns exist).
    """
    if estimate.shape != truth.shape or estimate.dim() != 3:
        raise ValueError(
            f"estimate: expected [B, T, D] of the truth's shape {list(truth.shape)}, "
            f"got {list(estimate.shape)}"
        )
    if valid.shape != truth.shape[:2]:
        raise ValueError(
            f"valid: expected [B, T] = {list(truth.shape[:2])}, got {list(valid.shape)}"
        )
    out: dict[str, float] = {}
    if layout.position:
        index = list(layout.position)
        distance = (estimate[..., index] - truth[..., index]).norm(dim=-1)
        out["position_error"] = _mean(distance, valid)
        scale = LENGTH_UNITS_CM.get(layout.position_unit or "")
        if scale is not None:
            out["position_error_cm"] = out["position_error"] * scale
    if layout.quaternion:
        index = list(layout.quaternion)
        angle = torch.rad2deg(angle_between(estimate[..., index], truth[..., index]))
        out["orientation_error_deg"] = _mean(angle, valid)
    errors = []
    wrapped = state_error(estimate, truth, layout)
    for i in layout.angles:
        errors.append(wrapped[..., i])
        out[f"angle_rmse/{layout.names[i]}"] = math.sqrt(_mean(wrapped[..., i].square(), valid))
    for i in layout.others:
        error = wrapped[..., i]  # unchanged: not an angle
        errors.append(error)
        out[f"rmse/{layout.names[i]}"] = math.sqrt(_mean(error.square(), valid))
        out[f"mae/{layout.names[i]}"] = _mean(error.abs(), valid)
    if errors:
        stacked = torch.stack(errors, dim=-1)[valid]
        out["rmse"] = float(stacked.square().mean().sqrt())
        out["mae"] = float(stacked.abs().mean())
    return out
