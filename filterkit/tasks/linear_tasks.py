"""Linear-Gaussian tasks, on which the Kalman filter is the exact Bayesian filter (the oracle)."""

from __future__ import annotations

from functools import partial

import numpy as np
import torch
from torch import Tensor

from .._checks import check_positive_int
from ..beliefs import Gaussian
from ..models.linear import LinearMeasurementModel, LinearProcessModel
from .base import Task, check_float_dtype, check_positive_float

# Scales of the random noise covariances: with spectral radius 0.95 the stationary state variance is
# about 10 Q, i.e. of order one, and the measurements are informative but far from exact.
_PROCESS_NOISE_SCALE = 0.1
_MEASUREMENT_NOISE_SCALE = 0.1
_AXES = "xyz"


def _random_orthogonal(rng: np.random.Generator, dim: int) -> np.ndarray:
    """Haar-distributed orthogonal matrix: QR of a Gaussian matrix with the sign ambiguity removed."""
    q, r = np.linalg.qr(rng.standard_normal((dim, dim)))
    return q * np.sign(np.diag(r))


def _random_transition(rng: np.random.Generator, dim: int, spectral_radius: float) -> np.ndarray:
    """A = U S U^T, S block-diagonal with 2x2 scaled rotations (and one real eigenvalue if ``dim`` is odd).

    Eigenvalue moduli are drawn in [radius / 2, radius] and the first is set to ``radius``, so the
    spectral radius is exactly the one asked for while the modes decay at different rates.
    """
    radii = rng.uniform(0.5 * spectral_radius, spectral_radius, size=(dim + 1) // 2)
    radii[0] = spectral_radius
    blocks = []
    for i in range(dim // 2):
        angle = rng.uniform(0.0, np.pi)
        c, s = np.cos(angle), np.sin(angle)
        blocks.append(radii[i] * np.array([[c, -s], [s, c]]))
    if dim % 2:
        blocks.append(np.array([[radii[-1] * rng.choice([-1.0, 1.0])]]))
    import scipy.linalg  # imported on use: scipy is not loaded by `import filterkit`

    u = _random_orthogonal(rng, dim)
    return u @ scipy.linalg.block_diag(*blocks) @ u.T


def _random_spd(rng: np.random.Generator, dim: int, scale: float) -> np.ndarray:
    """``scale * (M M^T / dim + I / 2)``: eigenvalues bounded below by ``scale / 2`` (well conditioned)."""
    m = rng.standard_normal((dim, dim))
    return scale * (m @ m.T / dim + 0.5 * np.eye(dim))


def _gaussian_actions(
    batch_size: int,
    steps: int,
    generator: torch.Generator | None,
    *,
    action_dim: int,
    dtype: torch.dtype,
) -> Tensor:
    """i.i.d. standard-normal actions [B, T, Da]."""
    return torch.randn(batch_size, steps, action_dim, dtype=dtype, generator=generator)


def linear_gaussian(
    *,
    state_dim: int = 4,
    obs_dim: int = 2,
    action_dim: int = 0,
    seed: int = 0,
    spectral_radius: float = 0.95,
    dtype: torch.dtype = torch.float64,
) -> Task:
    """A random stable linear-Gaussian system ``x_t = A x_{t-1} + B a_t + w``, ``y_t = H x_t + v``.

    The system matrices are a deterministic function of ``seed``; ``spectral_radius`` (in (0, 1)) is
    the exact spectral radius of A. Random actions are i.i.d. N(0, I). The prior on ``x_{-1}`` is the
    stationary distribution of the unforced system (zero mean, covariance P = A P A^T + Q).
    Observations are in the modality ``'y'``; the system is discrete-time, so the task's ``dt`` is 1.
    """
    check_positive_int("state_dim", state_dim)
    check_positive_int("obs_dim", obs_dim)
    if isinstance(action_dim, bool) or not isinstance(action_dim, int) or action_dim < 0:
        raise ValueError(f"action_dim: expected a non-negative integer, got {action_dim!r}")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ValueError(f"seed: expected a non-negative integer, got {seed!r}")
    radius = check_positive_float("spectral_radius", spectral_radius)
    if radius >= 1.0:
        raise ValueError(
            f"spectral_radius: expected a value in (0, 1) for a stable system, got {spectral_radius!r}"
        )
    check_float_dtype("dtype", dtype)

    rng = np.random.default_rng(seed)
    A = _random_transition(rng, state_dim, radius)
    H = rng.standard_normal((obs_dim, state_dim)) / np.sqrt(state_dim)
    Q = _random_spd(rng, state_dim, _PROCESS_NOISE_SCALE)
    R = _random_spd(rng, obs_dim, _MEASUREMENT_NOISE_SCALE)
    # B is drawn last, so adding actions leaves A, H, Q and R of a seed unchanged.
    B = (
        0.3 * rng.standard_normal((state_dim, action_dim)) / np.sqrt(action_dim)
        if action_dim
        else None
    )
    import scipy.linalg

    P = scipy.linalg.solve_discrete_lyapunov(A, Q)

    def tensor(value: np.ndarray) -> Tensor:
        return torch.as_tensor(value, dtype=dtype)

    process = LinearProcessModel(
        tensor(A), noise_covariance=tensor(Q), control_matrix=None if B is None else tensor(B)
    )
    sensor = LinearMeasurementModel(tensor(H), noise_covariance=tensor(R))
    initial = Gaussian.create(torch.zeros(state_dim, dtype=dtype), tensor(0.5 * (P + P.T)))
    sampler = partial(_gaussian_actions, action_dim=action_dim, dtype=dtype) if action_dim else None
    return Task(
        name="linear",
        process_model=process,
        sensors={"y": sensor},
        initial=initial,
        dt=1.0,
        state_names=tuple(f"x{i}" for i in range(state_dim)),
        description=(
            f"random stable linear-Gaussian system (seed {seed}): {state_dim}-d state, {obs_dim}-d "
            f"observation, {action_dim}-d action, spectral radius {radius}"
        ),
        action_sampler=sampler,
    )


def white_noise_acceleration_covariance(*, dims: int, dt: float, intensity: float) -> np.ndarray:
    """Closed-form Q of the discretised continuous white-noise acceleration model, state [p, v].

    Per axis ``intensity * [[dt^3/3, dt^2/2], [dt^2/2, dt]]`` (``intensity`` is the acceleration's
    power spectral density); axes are laid out positions first, so Q = kron(block, I_dims).
    """
    block = np.array([[dt**3 / 3.0, dt**2 / 2.0], [dt**2 / 2.0, dt]])
    return intensity * np.kron(block, np.eye(dims))


def constant_velocity(
    *,
    dims: int = 2,
    dt: float = 0.1,
    process_std: float = 1.0,
    obs_std: float = 0.2,
    initial_std: float = 1.0,
    dtype: torch.dtype = torch.float64,
) -> Task:
    """Nearly-constant-velocity tracking in ``dims`` (1 to 3) axes: state [positions, velocities].

    The transition is the zero-order-hold discretisation (python-control ``c2d``) of the continuous
    double integrator; Q is the closed-form white-noise-acceleration covariance with intensity
    ``process_std**2`` (so ``process_std`` has units of acceleration / sqrt(Hz)). Positions are
    measured with i.i.d. noise of std ``obs_std`` in the modality ``'position'``. The prior on
    ``x_{-1}`` is zero-mean with std ``initial_std`` on every component. No actions.
    """
    if isinstance(dims, bool) or not isinstance(dims, int) or not 1 <= dims <= len(_AXES):
        raise ValueError(f"dims: expected 1, 2 or 3, got {dims!r}")
    dt = check_positive_float("dt", dt)
    process_std = check_positive_float("process_std", process_std)
    obs_std = check_positive_float("obs_std", obs_std)
    initial_std = check_positive_float("initial_std", initial_std)
    check_float_dtype("dtype", dtype)

    eye, zero = np.eye(dims), np.zeros((dims, dims))
    # d/dt [p, v] = [v, 0] (+ white acceleration noise), y = p. The single all-zero input column is
    # there because python-control 0.10 rejects a zero-input system with one output; from_control
    # drops an all-zero B, so the task has no action.
    import control  # imported on use: python-control loads matplotlib

    continuous = control.ss(
        np.block([[zero, eye], [zero, zero]]),
        np.zeros((2 * dims, 1)),
        np.hstack([eye, zero]),
        np.zeros((dims, 1)),
    )
    Q = white_noise_acceleration_covariance(dims=dims, dt=dt, intensity=process_std**2)
    process = LinearProcessModel.from_control(continuous, noise_covariance=Q, dt=dt, dtype=dtype)
    sensor = LinearMeasurementModel.from_control(
        continuous, noise_covariance=obs_std**2 * eye, dtype=dtype
    )
    state_dim = 2 * dims
    initial = Gaussian.create(
        torch.zeros(state_dim, dtype=dtype), initial_std**2 * torch.eye(state_dim, dtype=dtype)
    )
    axes = _AXES[:dims]
    return Task(
        name="cv",
        process_model=process,
        sensors={"position": sensor},
        initial=initial,
        dt=dt,
        state_names=tuple(f"p{a}" for a in axes) + tuple(f"v{a}" for a in axes),
        description=(
            f"nearly-constant-velocity tracking in {dims}-d, dt={dt}, white acceleration noise "
            f"std {process_std} per sqrt(s), position noise std {obs_std}"
        ),
    )
