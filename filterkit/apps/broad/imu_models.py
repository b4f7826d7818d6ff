"""The quaternion models of IMU orientation: gyroscope process, gravity and magnetic-field sensors.

Parts, reusable on their own:

* :class:`QuaternionProcessModel` -- ``x = [q (4), b (3, optional)]``, action = gyroscope rate
  [3]; ``q_t = q_{t-1} * exp((gyr_t - b) dt)``, ``b_t = b_{t-1}``. It is a filterkit
  :class:`~filterkit.ProcessModel` (full-state rows, the quaternion renormalised on the way in), and
  it also gives the *error-state* pieces: ``retract`` (x ⊞ δ), ``local`` (y ⊟ x), the error
  transition Jacobian and the error-state process noise.
* :class:`GravityModel` (``"acc"``) -- ``h(x) = g R(q)^T e_z``: the specific force at rest in the
  sensor frame (ENU earth frame, z up, so the accelerometer reads +g along the sensor-frame
  vertical). Optional adaptive R grows with ``(|a| - g)^2`` (linear accelerations, tapping).
* :class:`MagneticFieldModel` (``"mag"``) -- ``h(x) = R(q)^T m_E`` with a reference field
  ``m_E = (0, |B| cos dip, -|B| sin dip)`` (north = the horizontal field direction), estimated per
  trial from the first second(s). ``heading_only=True`` lets the magnetometer correct only the
  heading: the error-state Jacobian is projected onto the earth-vertical rotation axis, so a
  disturbed field cannot tilt the estimate. Adaptive R grows with the deviation of the measured
  field's norm and dip from the reference (magnets nearby).

All three are filterkit models: ``Filter(process, {"acc": ..., "mag": ...}, update=KalmanUpdate())``
runs (an additive EKF on the 4-d quaternion, renormalised at every prediction). The *error-state*
filters of :mod:`filterkit.apps.broad.orientation_filters` are the proper formulation and the ones benchmarked.

Noise parameters (:class:`NoiseParameters`, :mod:`.imu_parameters`) -- tuned on training trials
by :func:`tune_noise`; see that module for each parameter's meaning and unit.

Also here: :func:`initial_orientation` (TRIAD at rest) and :func:`integrate_gyroscope` (the
gyro-only baseline). The process model is in :mod:`.imu_process`, the sensor models in
:mod:`.imu_sensors`, the tensor helpers they share in :mod:`.imu_tensors`.
"""

from __future__ import annotations

import torch
from torch import Tensor

from ... import quaternion as quat
from .imu_parameters import TUNED_50HZ, NoiseParameters
from .imu_process import QuaternionProcessModel
from .imu_sensors import GRAVITY, GravityModel, MagneticFieldModel
from .imu_tensors import eye_like

__all__ = [
    "GRAVITY",
    "NoiseParameters",
    "TUNED_50HZ",
    "QuaternionProcessModel",
    "GravityModel",
    "MagneticFieldModel",
    "initial_orientation",
    "integrate_gyroscope",
    "eye_like",
]


def initial_orientation(
    acc: Tensor, mag: Tensor, *, mask: Tensor | None = None, steps: int = 50
) -> tuple[Tensor, Tensor]:
    """Orientation [B, 4] and earth-frame reference field [B, 3] from the first ``steps`` samples.

    TRIAD on the mean accelerometer (up) and magnetometer readings: earth z = measured up, x =
    east = mag × up, y = north. The reference field is the mean magnetometer reading rotated into
    that earth frame, ``(0, |B| cos dip, -|B| sin dip)``. Assumes the sensor is (nearly) at rest
    at the start, as in every BROAD trial.
    """
    a, m = acc[:, :steps], mag[:, :steps]
    if mask is not None:
        w = mask[:, :steps].to(acc.dtype).unsqueeze(-1)
        a_mean = (a * w).sum(1) / w.sum(1).clamp_min(1)
        m_mean = (m * w).sum(1) / w.sum(1).clamp_min(1)
    else:
        a_mean, m_mean = a.mean(1), m.mean(1)
    up = a_mean / a_mean.norm(dim=-1, keepdim=True)
    east = torch.linalg.cross(m_mean, up, dim=-1)
    east = east / east.norm(dim=-1, keepdim=True)
    north = torch.linalg.cross(up, east, dim=-1)
    r_es = torch.stack([east, north, up], dim=-2)  # rows: earth axes in sensor coordinates
    q0 = quat.from_rotation_matrix(r_es.mT)  # sensor -> earth is the transpose of earth -> sensor
    reference = (r_es @ m_mean.unsqueeze(-1)).squeeze(-1)
    reference = torch.stack(
        [torch.zeros_like(reference[:, 0]), reference[:, 1], reference[:, 2]], dim=-1
    )
    return q0, reference


def integrate_gyroscope(
    gyr: Tensor, dt: float, initial: Tensor, bias: Tensor | None = None
) -> Tensor:
    """Gyroscope-only strapdown integration: [B, T, 4] from ``initial`` [B, 4] (the baseline)."""
    q = quat.normalize(initial)
    steps = quat.exp((gyr if bias is None else gyr - bias.unsqueeze(1)) * dt)
    out = []
    for t in range(gyr.shape[1]):
        q = quat.normalize(quat.multiply(q, steps[:, t]))
        out.append(q)
    return torch.stack(out, dim=1)
