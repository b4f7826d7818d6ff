"""Benchmark tasks: simulated systems that generate ground truth and observations for the filters.

``get_task("pendulum", length=1.2)`` builds a task by its registry name; see :data:`TASKS`.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable

from .._checks import check_choice
from .base import ActionSampler, Task
from .linear_tasks import constant_velocity, linear_gaussian, white_noise_acceleration_covariance
from .lorenz_task import LorenzSplits, lorenz, lorenz_splits, mse_db, noise_variances
from .pendulum_task import pendulum

TASKS: dict[str, Callable[..., Task]] = {
    "linear": linear_gaussian,
    "cv": constant_velocity,
    "pendulum": pendulum,
    "lorenz": lorenz,
}
"""Registry: task name -> factory taking keyword-only options."""


def get_task(name: str, **options: object) -> Task:
    """Build the task registered as ``name`` with the factory's keyword ``options``."""
    factory = TASKS[check_choice("name", name, sorted(TASKS))]
    valid = inspect.signature(factory).parameters
    unknown = sorted(set(options) - set(valid))
    if unknown:
        # A ValueError naming the bad and the valid options, rather than Python's bare TypeError.
        raise ValueError(
            f"options: task {name!r} takes {', '.join(sorted(valid))}, got unknown {', '.join(unknown)}"
        )
    return factory(**options)


__all__ = [
    "TASKS",
    "ActionSampler",
    "Task",
    "constant_velocity",
    "get_task",
    "linear_gaussian",
    "lorenz",
    "lorenz_splits",
    "LorenzSplits",
    "mse_db",
    "noise_variances",
    "pendulum",
    "white_noise_acceleration_covariance",
]
