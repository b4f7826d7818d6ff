"""The classical benchmark's two test systems, as numpy models beside the filterkit tasks.

``LinearSystem`` is ``get_task('cv')`` (4-d constant velocity, position measured) as matrices;
``PendulumSystem`` is ``get_task('pendulum')`` written by hand in numpy (f, its Jacobian, h),
checked against the task's own model and autodiff Jacobian. Both hold the sampled data.
"""

from __future__ import annotations

import numpy as np
import torch
from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter

from filterkit.registry import FilterOptions

# Pendulum parameters, passed to the task and used by the hand-written numpy model below (and by
# the dynamax worker's jax model).
PENDULUM = {"dt": 0.05, "length": 1.0, "gravity": 9.81, "damping": 0.1}
OPTIONS = FilterOptions()  # sigma-point parameters (alpha, beta, kappa) shared with the peers


class LinearSystem:
    """The constant-velocity task as numpy matrices, plus its data."""

    def __init__(self, task, batch: int, steps: int, seed: int) -> None:
        self.task = task
        process, sensor = task.process_model, task.sensors["position"]
        self.F = process.A.detach().double().numpy().copy()
        self.Q = process.Q.detach().double().numpy().copy()
        self.H = sensor.H.detach().double().numpy().copy()
        self.R = sensor.R.detach().double().numpy().copy()
        self.m0 = task.initial.mean[0].double().numpy().copy()
        self.P0 = task.initial.covariance[0].double().numpy().copy()
        self.sequences = task.sample(batch, steps, seed=seed)
        self.observations = self.sequences.observations  # {"position": [B, T, 2]} torch
        self.actions = None
        self.z = self.observations["position"].numpy()

    def first_prediction(self) -> tuple[np.ndarray, np.ndarray]:
        """The prior on x_{-1} predicted to x_0 (exact for the KF, EKF and UKF of a linear model)."""
        return self.F @ self.m0, self.F @ self.P0 @ self.F.T + self.Q


class PendulumSystem:
    """The pendulum written by hand in numpy (f, its Jacobian, h), plus the task and its data."""

    def __init__(self, task, batch: int, steps: int, seed: int) -> None:
        self.task = task
        self.dt, self.length = PENDULUM["dt"], PENDULUM["length"]
        self.gravity, self.damping = PENDULUM["gravity"], PENDULUM["damping"]
        self.Q = task.process_model.noise_covariance(None).detach().double().numpy().copy()
        self.R = task.sensors["angle"].noise_covariance(None).detach().double().numpy().copy()
        self.H = np.array([[1.0, 0.0]])
        self.m0 = task.initial.mean[0].double().numpy().copy()
        self.P0 = task.initial.covariance[0].double().numpy().copy()
        self.sequences = task.sample(batch, steps, seed=seed)
        self.observations = self.sequences.observations  # {"angle": [B, T, 1]}
        self.actions = self.sequences.actions  # [B, T, 1]
        self.z = self.observations["angle"].numpy()
        self.u = self.actions.numpy()
        self._check_against_task()

    def fx(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Semi-implicit Euler: velocity first, then the angle with the new velocity."""
        accel = (
            -(self.gravity / self.length) * np.sin(x[0])
            - self.damping * x[1]
            + u[0] / self.length**2
        )
        velocity = x[1] + self.dt * accel
        return np.array([x[0] + self.dt * velocity, velocity])

    def jacobian(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        dv_dq = -self.dt * (self.gravity / self.length) * np.cos(x[0])
        dv_dv = 1.0 - self.dt * self.damping
        return np.array([[1.0 + self.dt * dv_dq, self.dt * dv_dv], [dv_dq, dv_dv]])

    def hx(self, x: np.ndarray) -> np.ndarray:
        return x[:1]

    def h_jacobian(self, x: np.ndarray) -> np.ndarray:
        return self.H

    def ekf_first_prediction(self) -> tuple[np.ndarray, np.ndarray]:
        """The EKF's prediction of the prior on x_{-1} to x_0, per system ([B, 2], [B, 2, 2])."""
        jac = self.jacobian(self.m0, self.u[0, 0])  # depends on the angle only, not the input
        means = np.stack([self.fx(self.m0, u0) for u0 in self.u[:, 0]])
        cov = jac @ self.P0 @ jac.T + self.Q
        return means, np.broadcast_to(cov, (len(means), *cov.shape)).copy()

    def ukf_first_prediction(self) -> tuple[np.ndarray, np.ndarray]:
        """The UKF's (filterpy's) prediction of the prior on x_{-1} to x_0, per system."""
        points = MerweScaledSigmaPoints(
            2, alpha=OPTIONS.alpha, beta=OPTIONS.beta, kappa=OPTIONS.kappa
        )
        ukf = UnscentedKalmanFilter(
            dim_x=2,
            dim_z=1,
            dt=self.dt,
            hx=self.hx,
            fx=lambda x, dt, u: self.fx(x, u),
            points=points,
        )
        ukf.Q = self.Q
        means, covs = [], []
        for u0 in self.u[:, 0]:
            ukf.x, ukf.P = self.m0.copy(), self.P0.copy()
            ukf.predict(u=u0)
            means.append(ukf.x.copy())
            covs.append(ukf.P.copy())
        return np.stack(means), np.stack(covs)

    def _check_against_task(self) -> None:
        """The hand-written model must be the task's model (values and autodiff Jacobians)."""
        rng = np.random.default_rng(0)
        x, u = rng.standard_normal((16, 2)), rng.standard_normal((16, 1))
        value, jac = self.task.process_model.linearize(torch.as_tensor(x), torch.as_tensor(u))
        for i in range(len(x)):
            if not np.allclose(
                self.fx(x[i], u[i]), value[i].detach().numpy(), rtol=1e-13, atol=1e-14
            ):
                raise AssertionError("the numpy pendulum model differs from the task's")
            if not np.allclose(
                self.jacobian(x[i], u[i]), jac[i].detach().numpy(), rtol=1e-13, atol=1e-14
            ):
                raise AssertionError(
                    "the numpy pendulum Jacobian differs from the task's autodiff Jacobian"
                )
