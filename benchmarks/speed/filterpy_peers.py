"""The looped peers: filterpy driven directly in numpy (textbook use) and pykalman, per system.

Each function filters ``z`` ([count, T, obs]) one system after the other and returns the posterior
means [count, T, D] and covariances [count, T, D, D]; the filterpy results are the reference every
other implementation is compared with.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from filterpy.kalman import (
    ExtendedKalmanFilter,
    KalmanFilter,
    MerweScaledSigmaPoints,
    UnscentedKalmanFilter,
)

from .systems import OPTIONS, LinearSystem, PendulumSystem

Moments = tuple[np.ndarray, np.ndarray]


def _empty(count: int, steps: int, dim: int) -> Moments:
    return np.empty((count, steps, dim)), np.empty((count, steps, dim, dim))


def _points(dim: int) -> MerweScaledSigmaPoints:
    return MerweScaledSigmaPoints(dim, alpha=OPTIONS.alpha, beta=OPTIONS.beta, kappa=OPTIONS.kappa)


def filterpy_kf(system: LinearSystem, z: np.ndarray) -> Moments:
    """filterpy's KalmanFilter, one system after the other."""
    count, steps, obs_dim = z.shape
    dim = system.m0.size
    means, covs = _empty(count, steps, dim)
    for b in range(count):
        kf = KalmanFilter(dim_x=dim, dim_z=obs_dim)
        kf.x, kf.P = system.m0.copy(), system.P0.copy()
        kf.F, kf.Q, kf.H, kf.R = system.F, system.Q, system.H, system.R
        for t in range(steps):
            kf.predict()
            kf.update(z[b, t])
            means[b, t], covs[b, t] = kf.x, kf.P
    return means, covs


def filterpy_ekf_linear(system: LinearSystem, z: np.ndarray) -> Moments:
    """filterpy's ExtendedKalmanFilter on the linear model: F for the prediction, H as Jacobian."""
    count, steps, obs_dim = z.shape
    dim = system.m0.size
    H = system.H

    def h_jacobian(x):
        return H

    def hx(x):
        return H @ x

    means, covs = _empty(count, steps, dim)
    for b in range(count):
        ekf = ExtendedKalmanFilter(dim_x=dim, dim_z=obs_dim)
        ekf.x, ekf.P = system.m0.copy(), system.P0.copy()
        ekf.F, ekf.Q, ekf.R = system.F, system.Q, system.R
        for t in range(steps):
            ekf.predict()
            ekf.update(z[b, t], HJacobian=h_jacobian, Hx=hx)
            means[b, t], covs[b, t] = ekf.x, ekf.P
    return means, covs


def filterpy_ukf_linear(system: LinearSystem, z: np.ndarray) -> Moments:
    """filterpy's UnscentedKalmanFilter with Merwe's scaled points, fx = F x, hx = H x."""
    count, steps, obs_dim = z.shape
    dim = system.m0.size
    F, H = system.F, system.H

    def fx(x, dt):
        return F @ x

    def hx(x):
        return H @ x

    means, covs = _empty(count, steps, dim)
    for b in range(count):
        ukf = UnscentedKalmanFilter(
            dim_x=dim, dim_z=obs_dim, dt=system.task.dt, hx=hx, fx=fx, points=_points(dim)
        )
        ukf.x, ukf.P = system.m0.copy(), system.P0.copy()
        ukf.Q, ukf.R = system.Q, system.R
        for t in range(steps):
            ukf.predict()
            ukf.update(z[b, t])
            means[b, t], covs[b, t] = ukf.x, ukf.P
    return means, covs


def pykalman_kf(system: LinearSystem, z: np.ndarray) -> Moments:
    """pykalman's KalmanFilter.filter per sequence.

    pykalman's initial state is x_0 before its first update (no prediction into step 0), so it gets
    the prediction of filterkit's x_{-1} prior: F m0 and F P0 F^T + Q.
    """
    from pykalman import KalmanFilter as PyKalmanFilter

    first_mean, first_cov = system.first_prediction()
    count, steps, _ = z.shape
    means, covs = _empty(count, steps, system.m0.size)
    for b in range(count):
        kf = PyKalmanFilter(
            transition_matrices=system.F,
            observation_matrices=system.H,
            transition_covariance=system.Q,
            observation_covariance=system.R,
            initial_state_mean=first_mean,
            initial_state_covariance=first_cov,
        )
        means[b], covs[b] = kf.filter(z[b])
    return means, covs


class _PendulumEKF(ExtendedKalmanFilter):
    """filterpy's EKF predicts ``F x + B u``; for a nonlinear model override predict_x (textbook)."""

    def __init__(self, fx: Callable, **kwargs) -> None:
        super().__init__(**kwargs)
        self._fx = fx

    def predict_x(self, u=0):
        self.x = self._fx(self.x, u)


def filterpy_ekf_pendulum(system: PendulumSystem, z: np.ndarray, u: np.ndarray) -> Moments:
    count, steps, obs_dim = z.shape
    dim = system.m0.size
    means, covs = _empty(count, steps, dim)
    for b in range(count):
        ekf = _PendulumEKF(system.fx, dim_x=dim, dim_z=obs_dim)
        ekf.x, ekf.P, ekf.Q, ekf.R = system.m0.copy(), system.P0.copy(), system.Q, system.R
        for t in range(steps):
            ekf.F = system.jacobian(ekf.x, u[b, t])  # linearise at the posterior mean, then predict
            ekf.predict(u=u[b, t])
            ekf.update(z[b, t], HJacobian=system.h_jacobian, Hx=system.hx)
            means[b, t], covs[b, t] = ekf.x, ekf.P
    return means, covs


def filterpy_ukf_pendulum(system: PendulumSystem, z: np.ndarray, u: np.ndarray) -> Moments:
    count, steps, obs_dim = z.shape
    dim = system.m0.size

    def fx(x, dt, u):
        return system.fx(x, u)

    means, covs = _empty(count, steps, dim)
    for b in range(count):
        ukf = UnscentedKalmanFilter(
            dim_x=dim, dim_z=obs_dim, dt=system.dt, hx=system.hx, fx=fx, points=_points(dim)
        )
        ukf.x, ukf.P, ukf.Q, ukf.R = system.m0.copy(), system.P0.copy(), system.Q, system.R
        for t in range(steps):
            ukf.predict(u=u[b, t])
            ukf.update(z[b, t])
            means[b, t], covs[b, t] = ukf.x, ukf.P
    return means, covs


# kind -> (filterpy class name, looped function), per system
LINEAR_PEERS = {
    "kf": ("KalmanFilter", filterpy_kf),
    "ekf": ("ExtendedKalmanFilter", filterpy_ekf_linear),
    "ukf": ("UnscentedKalmanFilter", filterpy_ukf_linear),
}
PENDULUM_PEERS = {
    "ekf": ("ExtendedKalmanFilter", filterpy_ekf_pendulum),
    "ukf": ("UnscentedKalmanFilter", filterpy_ukf_pendulum),
}
