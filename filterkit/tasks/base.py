"""Simulation tasks: a ground-truth system that generates :class:`Sequences` for filters to run on.

Time convention shared by every filter: ``initial`` describes ``x_{-1}``; for ``t = 0 .. T-1``

* ``x_t = f(x_{t-1}, a_t) + w_t``, ``w_t ~ N(0, Q)``
* ``y_t^m = h_m(x_t) + v_t^m``, ``v_t^m ~ N(0, R_m)`` for every sensor ``m``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor

from .._checks import check_indices, check_positive_float, check_positive_int, check_tensor
from ..beliefs import Gaussian
from ..models.base import MeasurementModel, ProcessModel
from ..sequences import Sequences

ActionSampler = Callable[[int, int, torch.Generator | None], Tensor]
"""``sampler(batch_size, steps, generator) -> actions [B, T, Da]``, drawing only from ``generator``
(torch's global generator when it is None), so that a seed fixes the actions too."""


def check_float_dtype(name: str, value: object) -> torch.dtype:
    """``value`` if it is a floating-point ``torch.dtype``, else ValueError."""
    if not isinstance(value, torch.dtype) or not value.is_floating_point:
        raise ValueError(f"{name}: expected a floating-point torch dtype, got {value!r}")
    return value


def _add_noise(mean: Tensor, covariance: Tensor, standard_normal: Tensor) -> Tensor:
    """``mean`` [N, D] plus ``chol(covariance) @ standard_normal`` ([N, D] noise, covariance [N|1, D, D])."""
    chol = torch.linalg.cholesky(covariance)
    return mean + (chol @ standard_normal.unsqueeze(-1)).squeeze(-1)


@dataclass
class Task:
    """A simulated system: the true process and sensors, the prior on ``x_{-1}`` and action sampling.

    ``initial`` has batch 1 (mean [1, D], covariance [1, D, D]). ``action_sampler`` draws random
    actions when :meth:`sample` is not given any; a task whose process takes an action but has no
    sampler must be given actions explicitly. ``angles`` lists the state indices that are angles
    in radians (unwrapped: they may run over several turns), for learners that want to know;
    each sensor's ``observation_angles`` likewise for its observations
    (:attr:`observation_angles` collects them).
    """

    name: str
    process_model: ProcessModel
    sensors: dict[str, MeasurementModel]
    initial: Gaussian
    dt: float
    state_names: tuple[str, ...]
    description: str = ""
    action_sampler: ActionSampler | None = None
    angles: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        dim = self.process_model.state_dim
        self.angles = check_indices("angles", self.angles, dim)
        if not self.sensors:
            raise ValueError("sensors: expected at least one measurement model, got none")
        for name, sensor in self.sensors.items():
            check_indices(
                f"sensors[{name!r}].observation_angles", sensor.observation_angles, sensor.obs_dim
            )
        for modality, sensor in self.sensors.items():
            if sensor.state_dim != dim:
                raise ValueError(
                    f"sensors[{modality!r}]: expected state_dim {dim} (that of the process model), got {sensor.state_dim}"
                )
        check_tensor("initial.mean", self.initial.mean, (1, dim))
        check_tensor(
            "initial.covariance",
            self.initial.covariance,
            (1, dim, dim),
            dtype=self.initial.mean.dtype,
        )
        self.dt = check_positive_float("dt", self.dt)
        if len(self.state_names) != dim:
            raise ValueError(f"state_names: expected {dim} names, got {len(self.state_names)}")

    @property
    def state_dim(self) -> int:
        """D, the process model's state dimension."""
        return self.process_model.state_dim

    @property
    def action_dim(self) -> int:
        """Da, the process model's action dimension (0: no actions)."""
        return self.process_model.action_dim

    @property
    def observation_angles(self) -> dict[str, tuple[int, ...]]:
        """{sensor: its observation columns that are angles}, for the sensors that have any."""
        return {
            name: tuple(sensor.observation_angles)
            for name, sensor in self.sensors.items()
            if sensor.observation_angles
        }

    @property
    def is_linear(self) -> bool:
        """True when the process and every sensor are linear-Gaussian (the Kalman filter is exact)."""
        return self.process_model.is_linear and all(s.is_linear for s in self.sensors.values())

    def initial_belief(self, batch_size: int) -> Gaussian:
        """The prior on ``x_{-1}`` for ``batch_size`` sequences: mean [B, D], covariance [B, D, D]."""
        check_positive_int("batch_size", batch_size)
        mean = self.initial.mean.expand(batch_size, -1).clone()
        return Gaussian(mean, self.initial.covariance.expand(batch_size, -1, -1).clone())

    def sample(
        self,
        batch_size: int,
        steps: int,
        *,
        seed: int | None = None,
        generator: torch.Generator | None = None,
        actions: Tensor | None = None,
    ) -> Sequences:
        """Simulate ``batch_size`` ground-truth trajectories of ``steps`` steps.

        Returns states [B, T, D], observations {modality: [B, T, Dz]} and actions [B, T, Da] (None
        for tasks without actions). ``seed`` (or an explicit ``generator``, not both) makes the draw
        reproducible; with neither, torch's global generator is used. Random numbers are drawn in a
        fixed order (x_{-1}, actions, process noise, then sensor noise in ``sensors`` order), so the
        states for a seed do not depend on which sensors are attached.
        """
        check_positive_int("batch_size", batch_size)
        check_positive_int("steps", steps)
        if seed is not None and generator is not None:
            raise ValueError("seed: give either a seed or a generator, not both")
        mean = self.initial.mean
        if seed is not None:
            if isinstance(seed, bool) or not isinstance(seed, int):
                raise ValueError(f"seed: expected an integer, got {seed!r}")
            generator = torch.Generator(device=mean.device).manual_seed(seed)
        options = {"dtype": mean.dtype, "device": mean.device, "generator": generator}

        with (
            torch.no_grad()
        ):  # ground truth is data: no graph through the (possibly learnable) models
            state = self.initial_belief(batch_size).sample(1, generator=generator)[:, 0]
            actions = self._actions(batch_size, steps, actions, generator)
            process_noise = torch.randn(batch_size, steps, self.state_dim, **options)
            sensor_noise = {
                m: torch.randn(batch_size, steps, s.obs_dim, **options)
                for m, s in self.sensors.items()
            }
            states, observations = [], {m: [] for m in self.sensors}
            for t in range(steps):
                action = None if actions is None else actions[:, t]
                mean_t = self.process_model(state, action)
                state = _add_noise(
                    mean_t, self.process_model.noise_covariance(state, action), process_noise[:, t]
                )
                states.append(state)
                for modality, sensor in self.sensors.items():
                    y = _add_noise(
                        sensor(state), sensor.noise_covariance(state), sensor_noise[modality][:, t]
                    )
                    observations[modality].append(y)
        return Sequences(
            states=torch.stack(states, dim=1),
            observations={m: torch.stack(ys, dim=1) for m, ys in observations.items()},
            actions=actions,
        )

    def _actions(
        self, batch_size: int, steps: int, actions: Tensor | None, generator: torch.Generator | None
    ) -> Tensor | None:
        """Validate given actions, or draw them from the task's sampler: [B, T, Da] or None."""
        mean = self.initial.mean
        if self.action_dim == 0:
            if actions is not None:
                raise ValueError(f"actions: task {self.name!r} takes no actions, got a tensor")
            return None
        if actions is None:
            if self.action_sampler is None:
                raise ValueError(
                    f"actions: task {self.name!r} has no action sampler, so actions must be given"
                )
            actions = self.action_sampler(batch_size, steps, generator)
        check_tensor(
            "actions",
            actions,
            (batch_size, steps, self.action_dim),
            dtype=mean.dtype,
            device=mean.device,
        )
        return actions
