"""Filtering problems shared by the tests: every task with a second sensor, seeded masks and initials."""

from __future__ import annotations

import math

import numpy as np
import torch

from filterkit import FunctionMeasurementModel, Gaussian, LinearMeasurementModel
from filterkit.tasks import get_task
from filterkit.tasks.base import Task

DT, LENGTH, GRAVITY, DAMPING = 0.05, 1.3, 9.81, 0.2


def _with_sensors(task: Task, extra: dict) -> Task:
    return Task(
        name=task.name,
        process_model=task.process_model,
        sensors={**task.sensors, **extra},
        initial=task.initial,
        dt=task.dt,
        state_names=task.state_names,
        action_sampler=task.action_sampler,
    )


def linear_task() -> Task:
    base = get_task("linear", state_dim=4, obs_dim=2, action_dim=2, seed=5)
    rng = np.random.default_rng(11)
    h2 = torch.as_tensor(rng.standard_normal((3, 4)) / 2.0)
    m = rng.standard_normal((3, 3))
    r2 = torch.as_tensor(0.2 * (m @ m.T / 3 + 0.5 * np.eye(3)))
    return _with_sensors(base, {"z": LinearMeasurementModel(h2, noise_covariance=r2)})


def cv_task() -> Task:
    base = get_task("cv", dims=2, dt=0.1)
    h = torch.tensor([[0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]], dtype=torch.float64)
    return _with_sensors(
        base,
        {
            "velocity": LinearMeasurementModel(
                h, noise_covariance=0.3**2 * torch.eye(2, dtype=torch.float64)
            )
        },
    )


def _bob(state: torch.Tensor) -> torch.Tensor:
    q = state[:, 0]
    return torch.stack([LENGTH * torch.sin(q), -LENGTH * torch.cos(q)], dim=-1)


def bob_numpy(x: np.ndarray) -> np.ndarray:
    return np.array([LENGTH * math.sin(x[0]), -LENGTH * math.cos(x[0])])


def bob_symbolic(x):
    """The bob position on casadi symbols, so that the pendulum problem runs compiled on the host."""
    import casadi as ca

    return ca.vertcat(LENGTH * ca.sin(x[0]), -LENGTH * ca.cos(x[0]))


def pendulum_task() -> Task:
    base = get_task("pendulum", dt=DT, length=LENGTH, gravity=GRAVITY, damping=DAMPING)
    bob = FunctionMeasurementModel(
        _bob,
        state_dim=2,
        obs_dim=2,
        noise_covariance=0.15**2 * torch.eye(2, dtype=torch.float64),
        numpy_fn=bob_numpy,
        symbolic_fn=bob_symbolic,
    )
    return _with_sensors(base, {"bob": bob})


PROBLEMS = {"linear": linear_task, "cv": cv_task, "pendulum": pendulum_task}


def random_masks(
    task: Task, batch: int, steps: int, *, seed: int, shared: bool
) -> dict[str, torch.Tensor]:
    """Each modality present with probability 0.6 (the first always at step 0); ``shared``: one
    pattern for the whole batch, else an independent pattern per sequence."""
    gen = torch.Generator().manual_seed(seed)
    masks = {}
    for k, name in enumerate(task.sensors):
        rows = 1 if shared else batch
        mask = torch.rand(rows, steps, generator=gen) < 0.6
        if k == 0:
            mask[:, 0] = True
        masks[name] = mask.expand(batch, steps).clone()
    return masks


def random_initial(task: Task, batch: int, *, seed: int) -> Gaussian:
    """Different means per sequence, one covariance (what the shared path accepts)."""
    gen = torch.Generator().manual_seed(seed)
    mean = task.initial.mean + 0.3 * torch.randn(
        batch, task.state_dim, generator=gen, dtype=torch.float64
    )
    return Gaussian(mean, task.initial.covariance.expand(batch, -1, -1))


def data(name: str, batch: int = 3, steps: int = 25, *, shared_masks: bool = False, seed: int = 0):
    task = PROBLEMS[name]()
    seq = task.sample(batch, steps, seed=seed)
    masks = random_masks(task, batch, steps, seed=seed + 100, shared=shared_masks)
    return task, seq, masks, random_initial(task, batch, seed=seed + 200)
