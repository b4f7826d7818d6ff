"""Adapters that run filterpy's textbook filters behind filterkit's sequence call and result type.

filterpy works on one system at a time in numpy; these adapters loop over the batch and the steps,
calling ``predict`` and then ``update`` once per present modality, and return a
:class:`~filterkit.FilterResult`. They are the reference the torch filters are tested against, and
the choice of users who want the textbook code. Where filterpy needs help to fit the interface it
is said where it happens (sigma points redrawn between the updates of several modalities, the
EnKF's observation dimension switched per modality, the global numpy seed of the EnKF).

filterpy (and the scipy.stats it pulls in, about a second) is imported when an adapter first builds
a filter, not with ``import filterkit``.
"""

from __future__ import annotations

import copy
import functools
import time
from collections.abc import Callable, Mapping
from typing import TYPE_CHECKING

import numpy as np
import torch
from torch import Tensor

from ._checks import check_positive_int
from .beliefs import Gaussian
from .filter import Filter, as_sensor_dict
from .models.base import MeasurementModel, ProcessModel
from .result import FilterResult
from .run_inputs import first_observation
from .sigma_points import MerweScaledSigmaPoints as _CheckedSigmaPoints
from .updates.kalman import KalmanUpdate

if TYPE_CHECKING:
    from filterpy.kalman import EnsembleKalmanFilter, KalmanFilter, UnscentedKalmanFilter

Array = np.ndarray

__all__ = [
    "FilterpyFilter",
    "FilterpyKalmanFilter",
    "FilterpyExtendedKalmanFilter",
    "FilterpyUnscentedKalmanFilter",
    "FilterpyEnsembleKalmanFilter",
]


def _numpy_jacobian(
    model: ProcessModel | MeasurementModel, takes_action: bool
) -> Callable[..., Array]:
    """The model's Jacobian on numpy arrays: a constant matrix for linear models, else torch's."""
    if model.is_linear:
        probe = torch.zeros(1, model.state_dim, dtype=torch.float64)
        if takes_action:
            action = (
                torch.zeros(1, model.action_dim, dtype=torch.float64) if model.action_dim else None
            )
            matrix = model.jacobian(probe, action)[0].numpy()
        else:
            matrix = model.jacobian(probe)[0].numpy()
        return lambda x, *a: matrix

    def jac(x: Array, a: Array | None = None) -> Array:
        xt = torch.as_tensor(np.asarray(x, dtype=float)).reshape(1, -1)
        with torch.no_grad():
            if takes_action:
                at = (
                    None
                    if a is None
                    else torch.as_tensor(np.asarray(a, dtype=float)).reshape(1, -1)
                )
                return model.jacobian(xt, at)[0].numpy()
            return model.jacobian(xt)[0].numpy()

    return jac


def _logpdf(residual: Array, covariance: Array) -> float:
    """filterpy's Gaussian log-density of the innovation, the log-likelihood its filters report."""
    from filterpy.stats import logpdf

    return float(logpdf(x=residual, cov=covariance))


def _constant_noise(model: ProcessModel | MeasurementModel) -> Array:
    probe = torch.zeros(1, model.state_dim, dtype=torch.float64)
    noise = (
        model.noise_covariance(probe, None)
        if isinstance(model, ProcessModel)
        else model.noise_covariance(probe)
    )
    return noise.reshape(noise.shape[-2:]).numpy()


class FilterpyFilter:
    """Base adapter: subclasses build one filterpy filter per sequence and say how to step it."""

    def __init__(
        self,
        process_model: ProcessModel,
        sensors: MeasurementModel | Mapping[str, MeasurementModel],
    ) -> None:
        # Reuse the torch filter's argument checks, so both backends reject the same inputs.
        self._checker = Filter(process_model, sensors, update=KalmanUpdate())
        for name, sensor in self._checker.sensors.items():
            if sensor.wrapped_observations:  # filterpy's residual is a plain difference
                raise ValueError(
                    f"sensors[{name!r}]: declares observation columns "
                    f"{tuple(sensor.wrapped_observations)} known modulo 2 pi, which the filterpy "
                    "adapters do not wrap; expected sensors without wrapped_observations (use "
                    "the torch Filter's Kalman, unscented or particle rules)"
                )
        # filterpy computes in float64: work on float64 copies, never on the caller's modules.
        self.process_model = copy.deepcopy(process_model).double()
        self.sensors = {
            name: copy.deepcopy(s).double() for name, s in as_sensor_dict(sensors).items()
        }
        self.fx = self.process_model.numpy_function()
        self.hx = {name: s.numpy_function() for name, s in self.sensors.items()}
        self.Q = _constant_noise(self.process_model)
        self.R = {name: _constant_noise(s) for name, s in self.sensors.items()}

    def _make(self, mean: Array, cov: Array):  # pragma: no cover - abstract
        raise NotImplementedError

    def _predict(self, flt, action: Array | None) -> None:  # pragma: no cover - abstract
        raise NotImplementedError

    def _update(self, flt, name: str, z: Array) -> float | None:  # pragma: no cover - abstract
        raise NotImplementedError

    def _moments(self, flt) -> tuple[Array, Array]:
        return np.asarray(flt.x, dtype=float).reshape(-1), np.asarray(flt.P, dtype=float)

    def __call__(
        self,
        observations: Mapping[str, Tensor],
        *,
        initial: Gaussian,
        actions: Tensor | None = None,
        masks: Mapping[str, Tensor] | None = None,
        generator: torch.Generator | None = None,
        keep_samples: bool = False,
    ) -> FilterResult:
        """Same arguments and result as :meth:`filterkit.Filter.forward` (float64 numpy inside).

        ``generator`` and ``keep_samples`` are accepted so that code can call any filter the same
        way; filterpy draws from numpy's global generator instead (see the EnKF adapter's ``seed``)
        and keeps no samples.
        """
        _, first = first_observation(observations)
        batch = first.shape[0]
        init = self._checker.start_belief(initial, batch_size=batch)
        full_masks = self._checker.validate_inputs(observations, actions, masks, init.mean)
        steps = first.shape[1]
        obs = {k: v.detach().double().cpu().numpy() for k, v in observations.items()}
        present = {k: v.cpu().numpy() for k, v in full_masks.items()}
        acts = None if actions is None else actions.detach().double().cpu().numpy()
        m0 = init.mean.detach().double().cpu().numpy()
        p0 = init.covariance.detach().double().cpu().numpy()
        dim = self.process_model.state_dim
        means = np.zeros((batch, steps, dim))
        covs = np.zeros((batch, steps, dim, dim))
        log_lik = np.zeros(batch)
        has_log_lik = True
        start = time.perf_counter()
        for b in range(batch):
            flt = self._make(m0[b].copy(), p0[b].copy())
            for t in range(steps):
                self._predict(flt, None if acts is None else acts[b, t])
                for name in self.sensors:
                    if name in obs and present[name][b, t]:
                        ll = self._update(flt, name, obs[name][b, t])
                        if ll is None:
                            has_log_lik = False
                        else:
                            log_lik[b] += ll
                means[b, t], covs[b, t] = self._moments(flt)
        elapsed = time.perf_counter() - start
        like = init.mean
        return FilterResult(
            means=torch.as_tensor(means).to(like),
            covariances=torch.as_tensor(covs).to(like),
            step_time_s=elapsed / max(steps, 1),
            log_likelihood=torch.as_tensor(log_lik).to(like) if has_log_lik else None,
            masks=full_masks,
        )


class FilterpyKalmanFilter(FilterpyFilter):
    """filterpy's ``KalmanFilter`` (linear models only; its update is in Joseph form)."""

    def __init__(self, process_model: ProcessModel, sensors) -> None:
        super().__init__(process_model, sensors)
        models = [self.process_model, *self.sensors.values()]
        if not all(m.is_linear for m in models):
            raise ValueError(
                "process_model, sensors: filterpy's KalmanFilter needs linear models; use the EKF or UKF"
            )
        self.F = _numpy_jacobian(self.process_model, True)(np.zeros(process_model.state_dim))
        self.H = {
            name: _numpy_jacobian(s, False)(np.zeros(s.state_dim))
            for name, s in self.sensors.items()
        }
        self.B = None
        if process_model.action_dim:
            self.B = self.process_model.B.detach().cpu().numpy()

    def _make(self, mean: Array, cov: Array) -> KalmanFilter:
        from filterpy.kalman import KalmanFilter

        first = next(iter(self.sensors.values()))
        kf = KalmanFilter(dim_x=mean.size, dim_z=first.obs_dim, dim_u=self.process_model.action_dim)
        kf.x, kf.P, kf.F, kf.Q = mean, cov, self.F, self.Q
        if self.B is not None:
            kf.B = self.B
        return kf

    def _predict(self, flt: KalmanFilter, action: Array | None) -> None:
        flt.predict(u=action)

    def _update(self, flt: KalmanFilter, name: str, z: Array) -> float:
        flt.update(z, R=self.R[name], H=self.H[name])
        return float(flt.log_likelihood)


@functools.cache
def _nonlinear_ekf_class() -> type:
    """filterpy's EKF subclass that predicts with f; built on first use so filterpy loads lazily."""
    from filterpy.kalman import ExtendedKalmanFilter

    class _NonlinearEKF(ExtendedKalmanFilter):
        """filterpy's EKF predicts linearly (``F x + B u``); this one predicts with f and sets F = df/dx."""

        def __init__(self, dim_x: int, dim_z: int, fx: Callable, jac: Callable) -> None:
            super().__init__(dim_x=dim_x, dim_z=dim_z)
            self._fx, self._jac = fx, jac

        def predict(self, u=None) -> None:  # noqa: D102 - filterpy's semantics
            self.F = self._jac(self.x, u)
            super().predict(u)

        def predict_x(self, u=None) -> None:
            self.x = self._fx(self.x, u)

    return _NonlinearEKF


class FilterpyExtendedKalmanFilter(FilterpyFilter):
    """filterpy's ``ExtendedKalmanFilter`` with the process model's nonlinear prediction."""

    def __init__(self, process_model: ProcessModel, sensors) -> None:
        super().__init__(process_model, sensors)
        self.jac_f = _numpy_jacobian(self.process_model, True)
        self.jac_h = {name: _numpy_jacobian(s, False) for name, s in self.sensors.items()}

    def _make(self, mean: Array, cov: Array):
        first = next(iter(self.sensors.values()))
        ekf = _nonlinear_ekf_class()(mean.size, first.obs_dim, self.fx, self.jac_f)
        ekf.x, ekf.P, ekf.Q = mean, cov, self.Q
        return ekf

    def _predict(self, flt, action: Array | None) -> None:
        flt.predict(action)

    def _update(self, flt, name: str, z: Array) -> float:
        flt.update(z, HJacobian=self.jac_h[name], Hx=self.hx[name], R=self.R[name])
        return _logpdf(flt.y, flt.S)


class FilterpyUnscentedKalmanFilter(FilterpyFilter):
    """filterpy's ``UnscentedKalmanFilter`` with Merwe's scaled sigma points (alpha, beta, kappa)."""

    def __init__(
        self,
        process_model: ProcessModel,
        sensors,
        *,
        alpha: float = 1.0,
        beta: float = 2.0,
        kappa: float = 0.0,
    ) -> None:
        super().__init__(process_model, sensors)
        # filterpy does not check its parameters; filterkit's points raise on the same bad values.
        _CheckedSigmaPoints(process_model.state_dim, alpha=alpha, beta=beta, kappa=kappa)
        self.alpha, self.beta, self.kappa = alpha, beta, kappa

    def _make(self, mean: Array, cov: Array) -> UnscentedKalmanFilter:
        from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter

        first_name, first = next(iter(self.sensors.items()))
        points = MerweScaledSigmaPoints(
            mean.size, alpha=self.alpha, beta=self.beta, kappa=self.kappa
        )
        ukf = UnscentedKalmanFilter(
            dim_x=mean.size,
            dim_z=first.obs_dim,
            dt=1.0,
            hx=self.hx[first_name],
            fx=lambda x, dt: x,
            points=points,
        )
        ukf.x, ukf.P, ukf.Q = mean, cov, self.Q
        return ukf

    def _predict(self, flt: UnscentedKalmanFilter, action: Array | None) -> None:
        flt.predict(fx=lambda x, dt: self.fx(x, action))
        flt._fresh_prior = True

    def _update(self, flt: UnscentedKalmanFilter, name: str, z: Array) -> float:
        if not getattr(flt, "_fresh_prior", False):
            # filterpy reuses the predict step's sigma points; after a first modality's update they
            # no longer describe the belief, so redraw them (the torch UKF always draws them fresh).
            flt.sigmas_f = flt.points_fn.sigma_points(flt.x, flt.P)
        flt._fresh_prior = False
        flt.update(z, R=self.R[name], hx=self.hx[name])
        return _logpdf(flt.y, flt.S)


class FilterpyEnsembleKalmanFilter(FilterpyFilter):
    """filterpy's ``EnsembleKalmanFilter``; it draws from numpy's global generator, seeded by ``seed``."""

    def __init__(
        self,
        process_model: ProcessModel,
        sensors,
        *,
        ensemble_size: int = 100,
        seed: int | None = 0,
    ) -> None:
        super().__init__(process_model, sensors)
        check_positive_int("ensemble_size", ensemble_size)
        if ensemble_size < 2:
            raise ValueError(f"ensemble_size: expected at least 2 members, got {ensemble_size}")
        if seed is not None and (isinstance(seed, bool) or not isinstance(seed, int)):
            raise ValueError(f"seed: expected an integer or None, got {seed!r}")
        self.ensemble_size, self.seed = ensemble_size, seed

    def __call__(
        self, observations, *, initial, actions=None, masks=None, generator=None, keep_samples=False
    ) -> FilterResult:
        if self.seed is not None:
            np.random.seed(self.seed)
        return super().__call__(observations, initial=initial, actions=actions, masks=masks)

    def _make(self, mean: Array, cov: Array) -> EnsembleKalmanFilter:
        from filterpy.kalman import EnsembleKalmanFilter

        first_name, first = next(iter(self.sensors.items()))
        enkf = EnsembleKalmanFilter(
            x=mean,
            P=cov,
            dim_z=first.obs_dim,
            dt=1.0,
            N=self.ensemble_size,
            hx=self.hx[first_name],
            fx=lambda x, dt: x,
        )
        enkf.Q = self.Q
        return enkf

    def _predict(self, flt: EnsembleKalmanFilter, action: Array | None) -> None:
        flt.fx = lambda x, dt: self.fx(x, action)
        flt.predict()

    def _update(self, flt: EnsembleKalmanFilter, name: str, z: Array) -> None:
        # filterpy fixes the observation dimension at construction; switch it to this modality's.
        dim_z = self.sensors[name].obs_dim
        flt.hx, flt.dim_z, flt._mean_z = self.hx[name], dim_z, np.zeros(dim_z)
        flt.update(np.asarray(z, dtype=float), R=self.R[name])
        return None

    def _moments(self, flt: EnsembleKalmanFilter) -> tuple[Array, Array]:
        # The ensemble's own moments, as the torch EnKF reports them.
        members = flt.sigmas
        centred = members - members.mean(0)
        return members.mean(0), centred.T @ centred / (members.shape[0] - 1)
