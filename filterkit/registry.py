"""Filters by name, built over a task's models: the names the CLI and comparisons use.

Every name builds the same interface (``f(observations, initial=..., actions=..., masks=...)``
returning a :class:`~filterkit.FilterResult`), so a comparison changes only the update rule.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from .classical import (
    FilterpyEnsembleKalmanFilter,
    FilterpyExtendedKalmanFilter,
    FilterpyKalmanFilter,
    FilterpyUnscentedKalmanFilter,
)
from .filter import Filter
from .models.base import (
    FunctionMeasurementModel,
    FunctionProcessModel,
    MeasurementModel,
    ProcessModel,
)
from .sigma_points import MerweScaledSigmaPoints
from .tasks.base import Task
from .updates import EnsembleKalmanUpdate, KalmanUpdate, ParticleUpdate, UnscentedUpdate


@dataclass(frozen=True)
class FilterOptions:
    """Knobs shared by the named filters (sampling sizes, sigma-point parameters)."""

    ensemble_size: int = 200
    num_particles: int = 2000
    alpha: float = 1.0
    beta: float = 2.0
    kappa: float = 0.0
    seed: int = 0


def as_nonlinear(model: ProcessModel | MeasurementModel) -> ProcessModel | MeasurementModel:
    """The same model behind the generic interface, so filters linearise it by autodiff.

    A Kalman filter over a linear model shares one covariance recursion across the batch; an EKF
    must not assume that, so its named builder hides linearity.
    """
    if not model.is_linear:
        return model
    if isinstance(model, ProcessModel):
        return FunctionProcessModel(
            model.forward,
            state_dim=model.state_dim,
            action_dim=model.action_dim,
            noise_covariance=model.noise_covariance(None),
            numpy_fn=model.numpy_function(),
        )
    return FunctionMeasurementModel(
        model.forward,
        state_dim=model.state_dim,
        obs_dim=model.obs_dim,
        noise_covariance=model.noise_covariance(None),
        numpy_fn=model.numpy_function(),
    )


def _kf(task: Task, opts: FilterOptions) -> Filter:
    if not task.is_linear:
        raise ValueError(f"filter 'kf': needs a linear task, got {task.name!r} (use ekf or ukf)")
    return Filter(task.process_model, task.sensors, update=KalmanUpdate())


def _ekf(task: Task, opts: FilterOptions) -> Filter:
    # Linearises each model with its own ``linearize``: analytic for linear models (where the EKF
    # is the KF and shares its covariance recursion), autodiff otherwise.
    return Filter(task.process_model, task.sensors, update=KalmanUpdate())


def _points(task: Task, opts: FilterOptions) -> MerweScaledSigmaPoints:
    return MerweScaledSigmaPoints(
        task.state_dim, alpha=opts.alpha, beta=opts.beta, kappa=opts.kappa
    )


def _ukf(task: Task, opts: FilterOptions) -> Filter:
    return Filter(task.process_model, task.sensors, update=UnscentedUpdate(_points(task, opts)))


def _enkf(task: Task, opts: FilterOptions) -> Filter:
    return Filter(
        task.process_model,
        task.sensors,
        update=EnsembleKalmanUpdate(ensemble_size=opts.ensemble_size),
    )


def _pf(task: Task, opts: FilterOptions) -> Filter:
    return Filter(
        task.process_model, task.sensors, update=ParticleUpdate(num_particles=opts.num_particles)
    )


FILTERS: dict[str, Callable[[Task, FilterOptions], object]] = {
    "kf": _kf,
    "ekf": _ekf,
    "ukf": _ukf,
    "enkf": _enkf,
    "pf": _pf,
    "filterpy-kf": lambda task, opts: FilterpyKalmanFilter(task.process_model, task.sensors),
    "filterpy-ekf": lambda task, opts: FilterpyExtendedKalmanFilter(
        task.process_model, task.sensors
    ),
    "filterpy-ukf": lambda task, opts: FilterpyUnscentedKalmanFilter(
        task.process_model, task.sensors, alpha=opts.alpha, beta=opts.beta, kappa=opts.kappa
    ),
    "filterpy-enkf": lambda task, opts: FilterpyEnsembleKalmanFilter(
        task.process_model, task.sensors, ensemble_size=opts.ensemble_size, seed=opts.seed
    ),
}

SAMPLING_FILTERS = frozenset({"enkf", "pf"})


def make_filter(name: str, task: Task, options: FilterOptions | None = None):
    """Build the filter called ``name`` over ``task``'s models (see :data:`FILTERS`)."""
    if name not in FILTERS:
        raise ValueError(f"filter: expected one of {', '.join(FILTERS)}, got {name!r}")
    return FILTERS[name](task, options or FilterOptions())
