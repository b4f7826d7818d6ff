"""A damped, torque-driven pendulum whose angle is measured: the basic nonlinear filtering task."""

from __future__ import annotations

import math
from collections.abc import Callable
from functools import partial
from typing import TypeVar

import numpy as np
import torch
from torch import Tensor

from ..beliefs import Gaussian
from ..models.base import FunctionMeasurementModel, FunctionProcessModel
from .base import Task, check_float_dtype, check_positive_float

# Prior on x_{-1}: an angle spread of one radian reaches well into the region where sin(angle)
# departs from angle, so linearising filters are actually tested.
_INITIAL_ANGLE_STD = 1.0
_INITIAL_VELOCITY_STD = 0.5

Scalars = TypeVar("Scalars", Tensor, np.ndarray, float)  # the same physics serves torch and numpy


def _acceleration(
    angle: Scalars,
    velocity: Scalars,
    torque: Scalars,
    *,
    length: float,
    gravity: float,
    damping: float,
    sin: Callable[[Scalars], Scalars],
) -> Scalars:
    """Angular acceleration of a unit point mass on a massless rod: -(g/l) sin q - c dq + u / l^2."""
    return -(gravity / length) * sin(angle) - damping * velocity + torque / length**2


def _step(
    state: Tensor,
    action: Tensor | None,
    *,
    dt: float,
    length: float,
    gravity: float,
    damping: float,
) -> Tensor:
    """One semi-implicit Euler step on rows: ``state`` [N, 2], ``action`` [N, 1] or None -> [N, 2].

    Velocity first, then the angle with the new velocity: this symplectic scheme keeps the energy of
    the undamped pendulum bounded, where explicit Euler would make it grow every step.
    """
    angle, velocity = state[:, 0], state[:, 1]
    torque = torch.zeros_like(angle) if action is None else action[:, 0]
    accel = _acceleration(
        angle, velocity, torque, length=length, gravity=gravity, damping=damping, sin=torch.sin
    )
    velocity = velocity + dt * accel
    return torch.stack([angle + dt * velocity, velocity], dim=-1)


def _step_linearized(
    state: Tensor,
    action: Tensor | None,
    *,
    dt: float,
    length: float,
    gravity: float,
    damping: float,
) -> tuple[Tensor, Tensor]:
    """:func:`_step` and its Jacobian [N, 2, 2] in closed form.

    With ``v' = v + dt a(q, v)`` and ``q' = q + dt v'``: ``dv'/dq = -dt (g/l) cos q``,
    ``dv'/dv = 1 - dt c``, and the angle row is ``e_q + dt`` times the velocity row.
    """
    angle = state[:, 0]
    dv_dq = (-dt * gravity / length) * torch.cos(angle)
    dv_dv = torch.full_like(angle, 1.0 - dt * damping)
    velocity_row = torch.stack([dv_dq, dv_dv], dim=-1)
    angle_row = velocity_row * dt + torch.tensor([1.0, 0.0], dtype=state.dtype, device=state.device)
    value = _step(state, action, dt=dt, length=length, gravity=gravity, damping=damping)
    return value, torch.stack([angle_row, velocity_row], dim=-2)


def _step_numpy(
    x: np.ndarray,
    a: np.ndarray | None = None,
    *,
    dt: float,
    length: float,
    gravity: float,
    damping: float,
) -> np.ndarray:
    """:func:`_step` on one numpy state [2] and action [1] or None."""
    torque = 0.0 if a is None else float(np.asarray(a).reshape(-1)[0])
    accel = _acceleration(
        x[0], x[1], torque, length=length, gravity=gravity, damping=damping, sin=np.sin
    )
    velocity = x[1] + dt * accel
    return np.array([x[0] + dt * velocity, velocity])


def _step_symbolic(x, a=None, *, dt: float, length: float, gravity: float, damping: float):
    """:func:`_step` on casadi symbols ``x`` [2] and ``a`` [1] or None (the same physics)."""
    import casadi as ca

    torque = 0.0 if a is None else a[0]
    accel = _acceleration(
        x[0], x[1], torque, length=length, gravity=gravity, damping=damping, sin=ca.sin
    )
    velocity = x[1] + dt * accel
    return ca.vertcat(x[0] + dt * velocity, velocity)


def _angle_symbolic(x):
    return x[:1]


def _angle(state: Tensor) -> Tensor:
    return state[:, :1]


def _angle_linearized(state: Tensor) -> tuple[Tensor, Tensor]:
    """The measured angle and its (constant) Jacobian [[1, 0]] expanded to [N, 1, 2]."""
    jac = torch.tensor([[1.0, 0.0]], dtype=state.dtype, device=state.device)
    return state[:, :1], jac.expand(state.shape[0], 1, 2)


def _angle_numpy(x: np.ndarray) -> np.ndarray:
    return np.asarray(x)[:1]


def _smooth_torques(
    batch_size: int,
    steps: int,
    generator: torch.Generator | None,
    *,
    std: float,
    correlation: float,
    dtype: torch.dtype,
) -> Tensor:
    """Stationary AR(1) torques [B, T, 1]: ``u_t = c u_{t-1} + std sqrt(1 - c^2) e_t``, ``u_0 ~ N(0, std^2)``."""
    noise = torch.randn(batch_size, steps, dtype=dtype, generator=generator)
    torques = [std * noise[:, 0]]
    innovation = std * math.sqrt(1.0 - correlation**2)
    for t in range(1, steps):
        torques.append(correlation * torques[-1] + innovation * noise[:, t])
    return torch.stack(torques, dim=1).unsqueeze(-1)


def pendulum(
    *,
    dt: float = 0.05,
    length: float = 1.0,
    gravity: float = 9.81,
    damping: float = 0.1,
    process_std: float = 0.1,
    angle_std: float = 0.05,
    torque_std: float = 1.0,
    torque_timescale: float = 0.5,
    dtype: torch.dtype = torch.float64,
) -> Task:
    """Damped pendulum, state [angle (rad, unwrapped), angular velocity (rad/s)], action [torque].

    Dynamics of a unit point mass: ``angle'' = -(g/l) sin(angle) - damping * angle' + torque / l^2``,
    integrated with semi-implicit Euler at step ``dt``. Process noise is white angular acceleration
    of intensity ``process_std**2``, integrated over the step (Q = q [[dt^3/3, dt^2/2], [dt^2/2, dt]]).
    The angle is measured with noise std ``angle_std`` in the modality ``'angle'``. Random torques
    are a stationary AR(1) process with std ``torque_std`` and correlation time ``torque_timescale``
    seconds, so they vary smoothly over many steps.

    Model mismatch: the returned task's process model *is* its ground truth, so to filter with a
    wrong model build a second task with other parameters (e.g. ``pendulum(length=1.2)``) and use
    its ``process_model`` on data sampled from ``pendulum(length=1.0)``.
    """
    dt = check_positive_float("dt", dt)
    physics = {
        "length": check_positive_float("length", length),
        "gravity": check_positive_float("gravity", gravity),
        "damping": check_positive_float("damping", damping, allow_zero=True),
    }
    process_std = check_positive_float("process_std", process_std)
    angle_std = check_positive_float("angle_std", angle_std)
    torque_std = check_positive_float("torque_std", torque_std, allow_zero=True)
    torque_timescale = check_positive_float("torque_timescale", torque_timescale)
    check_float_dtype("dtype", dtype)

    Q = process_std**2 * torch.tensor([[dt**3 / 3.0, dt**2 / 2.0], [dt**2 / 2.0, dt]], dtype=dtype)
    process = FunctionProcessModel(
        partial(_step, dt=dt, **physics),
        state_dim=2,
        action_dim=1,
        noise_covariance=Q,
        numpy_fn=partial(_step_numpy, dt=dt, **physics),
        linearize_fn=partial(_step_linearized, dt=dt, **physics),
        symbolic_fn=partial(_step_symbolic, dt=dt, **physics),
    )
    sensor = FunctionMeasurementModel(
        _angle,
        state_dim=2,
        obs_dim=1,
        noise_covariance=torch.tensor([[angle_std**2]], dtype=dtype),
        numpy_fn=_angle_numpy,
        linearize_fn=_angle_linearized,
        symbolic_fn=_angle_symbolic,
    )
    sensor.observation_angles = (0,)  # it measures the (unwrapped) angle itself
    initial = Gaussian.create(
        torch.zeros(2, dtype=dtype),
        torch.diag(torch.tensor([_INITIAL_ANGLE_STD**2, _INITIAL_VELOCITY_STD**2], dtype=dtype)),
    )
    sampler = partial(
        _smooth_torques, std=torque_std, correlation=math.exp(-dt / torque_timescale), dtype=dtype
    )
    return Task(
        name="pendulum",
        process_model=process,
        sensors={"angle": sensor},
        initial=initial,
        dt=dt,
        state_names=("angle", "angular_velocity"),
        description=(
            f"damped pendulum (l={physics['length']}, g={physics['gravity']}, damping={physics['damping']}), "
            f"dt={dt}, torque-driven, angle measured with std {angle_std}"
        ),
        action_sampler=sampler,
        angles=(0,),
    )
