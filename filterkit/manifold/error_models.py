"""The models in local coordinates: the process and sensor views of an error state, and the
noise of a sensor on it (see :mod:`filterkit.manifold`)."""

from __future__ import annotations

import torch
from torch import Tensor

from ..models.base import MeasurementModel, ProcessModel, autodiff_linearize
from ..rowwise import per_row


def error_state_noise(
    sensor: MeasurementModel,
    nominal: Tensor,
    observation: Tensor,
    noise: Tensor | None,
    scale: Tensor | None,
    *,
    adaptive: bool,
) -> Tensor | None:
    """This step's R [B, Dz, Dz] for an error-state rule, or None for the sensor's own.

    The R in use is ``noise`` [B, Dz, Dz] (the filter's ``measurement_noise``) when given, else
    the sensor's observation-dependent ``observation_noise(nominal, observation, adaptive)`` when
    it has one; ``scale`` [B] (the rule input ``noise_scale``) multiplies it (a learned
    heteroscedastic factor: 1 leaves the classical filter unchanged).
    """
    if noise is not None:
        base = noise
    elif hasattr(sensor, "observation_noise"):
        base = sensor.observation_noise(nominal, observation, adaptive)
    elif scale is not None:
        base = sensor.noise_covariance(nominal)
    else:
        return None
    return base if scale is None else base * scale[:, None, None]


class ErrorStateProcess(ProcessModel):
    """The process over the error state δ around a nominal state ``x`` and its prediction ``f(x, a)``.

    ``f_err(δ, a) = f(x ⊞ δ, a) ⊟ f(x, a)``; ``linearize`` at δ = 0 returns ``jacobian`` when
    the caller computed it with the prediction (:class:`ErrorStatePrediction`), else the model's
    analytic ``error_linearize`` when it has one, else autodiff.
    """

    def __init__(
        self,
        process: ProcessModel,
        nominal: Tensor,
        predicted: Tensor,
        jacobian: Tensor | None = None,
    ) -> None:
        super().__init__(process.error_dim, process.action_dim)
        object.__setattr__(self, "_process", process)  # not a submodule: no duplicate parameters
        self.nominal, self.predicted, self.jacobian = nominal, predicted, jacobian

    def _f(
        self, delta: Tensor, action: Tensor | None, nominal: Tensor, predicted: Tensor
    ) -> Tensor:
        return self._process.local(
            predicted, self._process(self._process.retract(nominal, delta), action)
        )

    def forward(self, delta: Tensor, action: Tensor | None = None) -> Tensor:
        """Predicted error [N, d] for ``delta`` [N, d] and ``action`` [N, Da]."""
        rows = delta.shape[0]
        return self._f(delta, action, per_row(self.nominal, rows), per_row(self.predicted, rows))

    def linearize(self, delta: Tensor, action: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """``(f_err(δ) [N, d], F [N, d, d])``: analytic at δ = 0 when available, autodiff otherwise."""
        analytic = self.jacobian is not None or hasattr(self._process, "error_linearize")
        if analytic and delta.shape[0] == self.nominal.shape[0] and not bool(delta.any()):
            jac = self.jacobian
            if jac is None:
                _, jac = self._process.error_linearize(self.nominal, action)
            return torch.zeros_like(delta), jac
        rows = delta.shape[0]
        # Nominal rows go in as row inputs: autodiff tiles the rows, which per_row cannot know.
        return autodiff_linearize(
            self._f, delta, action, per_row(self.nominal, rows), per_row(self.predicted, rows)
        )

    def noise_covariance(self, delta: Tensor, action: Tensor | None = None) -> Tensor:
        """Error-state process noise Q [N | 1, d, d] at the nominal state."""
        return self._process.error_noise_covariance(per_row(self.nominal, delta.shape[0]), action)


class ErrorStateSensor(MeasurementModel):
    """A measurement model over δ: ``h_err(δ) = h(x ⊞ Π δ)`` around the nominal state ``x``.

    Π is the sensor's ``error_projection`` (e.g. a heading-only magnetometer) or the identity; a
    sensor's analytic ``error_linearize`` includes it.
    """

    def __init__(self, sensor: MeasurementModel, manifold: ProcessModel, nominal: Tensor) -> None:
        super().__init__(manifold.error_dim, sensor.obs_dim)
        self.wrapped_observations = sensor.wrapped_observations  # it observes what sensor does
        object.__setattr__(self, "_sensor", sensor)
        object.__setattr__(self, "_manifold", manifold)
        self.nominal = nominal
        # Computed on first use: the EKF's analytic linearisation never needs it.
        object.__setattr__(self, "_projection", None)
        object.__setattr__(self, "_projected", False)

    @property
    def projection(self) -> Tensor | None:
        """Π [B, d, d] at the nominal state, or None for the identity."""
        if not self._projected:
            project = getattr(self._sensor, "error_projection", None)
            value = project(self.nominal, self.state_dim) if project is not None else None
            object.__setattr__(self, "_projection", value)
            object.__setattr__(self, "_projected", True)
        return self._projection

    def _h(self, delta: Tensor, nominal: Tensor, projection: Tensor | None = None) -> Tensor:
        if projection is not None:
            delta = (projection @ delta.unsqueeze(-1)).squeeze(-1)
        return self._sensor(self._manifold.retract(nominal, delta))

    def forward(self, delta: Tensor) -> Tensor:
        """Predicted observation [N, Dz]: ``h(x ⊞ Π δ)`` for ``delta`` [N, d]."""
        rows = delta.shape[0]
        projection = None if self.projection is None else per_row(self.projection, rows)
        return self._h(delta, per_row(self.nominal, rows), projection)

    def linearize(self, delta: Tensor) -> tuple[Tensor, Tensor]:
        """``(h_err(δ) [N, Dz], dh_err/dδ [N, Dz, d])``: the sensor's ``error_linearize`` at δ = 0, else autodiff."""
        analytic = getattr(self._sensor, "error_linearize", None)
        if (
            analytic is not None
            and delta.shape[0] == self.nominal.shape[0]
            and not bool(delta.any())
        ):
            return analytic(self.nominal, self.state_dim)
        rows = delta.shape[0]
        inputs = (per_row(self.nominal, rows),) + (
            () if self.projection is None else (per_row(self.projection, rows),)
        )
        return autodiff_linearize(self._h, delta, *inputs)

    def noise_covariance(self, delta: Tensor) -> Tensor:
        """The wrapped sensor's R [N | 1, Dz, Dz] at the nominal state."""
        return self._sensor.noise_covariance(per_row(self.nominal, delta.shape[0]))
