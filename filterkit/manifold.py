"""Filtering on a manifold (error-state filtering): a nominal state and a Gaussian over local coordinates.

A unit quaternion, a pose or any state with constraints lives on a manifold whose tangent space has
fewer dimensions (d) than the state's coordinates (D). The belief is a nominal state ``x`` [B, D]
and a Gaussian ``N(0, P)`` over the local error ``δ`` [B, d], with ``x ⊞ δ`` (retraction) and
``y ⊟ x`` (local coordinates) given by the process model. Any Gaussian prediction and update rule
then acts on the error state, and the wrappers here do the bookkeeping of the error-state
(multiplicative) filter::

    flt = Filter(process, sensors, update=ErrorStateUpdate(KalmanUpdate()))   # the MEKF
    flt = Filter(process, sensors, update=ErrorStateUpdate(UnscentedUpdate(points)),
                 prediction=ErrorStatePrediction(UnscentedPrediction(points)))  # error-state UKF

* prediction: ``x' = f(x, a)``, the inner rule predicts ``N(0, P)`` through
  ``f_err(δ) = f(x ⊞ δ, a) ⊟ f(x, a)``; a non-zero predicted error mean (sigma points) is injected.
* update, per modality: the inner rule updates ``N(0, P)`` with ``h_err(δ) = h(x ⊞ Π δ)``; the
  error mean is injected, ``x <- x ⊞ δ``, and the covariance reset ``P <- G P G^T`` with the
  model's ``error_reset(δ)`` when it has one.

The process model provides the manifold: ``error_dim``, ``retract(x, δ)``, ``local(x, y)``,
``error_noise_covariance(x, a)``, and optionally ``error_linearize(x, a)`` (an analytic error
Jacobian at δ = 0) and ``error_reset(δ)``. Sensors may provide ``error_linearize``,
``error_projection`` (which error directions they see) and ``observation_noise(x, z, adaptive)``
(an observation-dependent R).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from .beliefs import Gaussian, _batched_where, symmetrize
from .models.base import MeasurementModel, ProcessModel, autodiff_linearize
from .prediction import LinearizedPrediction, PredictionRule
from .rowwise import per_row
from .updates.base import UpdateOutput, UpdateRule


@dataclass(frozen=True)
class ManifoldGaussian:
    """Nominal state ``mean`` [B, D] and ``covariance`` [B, d, d] of the error ``δ`` around it.

    ``manifold`` is the process model that defines ``x ⊞ δ`` and ``y ⊟ x`` (and, optionally,
    the covariance reset after an injection).
    """

    mean: Tensor
    covariance: Tensor
    manifold: ProcessModel

    @property
    def batch_size(self) -> int:
        """B."""
        return self.mean.shape[0]

    @property
    def dim(self) -> int:
        """D, the coordinates of the nominal state."""
        return self.mean.shape[-1]

    @property
    def error_dim(self) -> int:
        """d, the dimension of the local error."""
        return self.covariance.shape[-1]

    def error_belief(self) -> Gaussian:
        """The Gaussian ``N(0, P)`` over the error that the inner rules act on."""
        zeros = self.covariance.new_zeros(self.batch_size, self.error_dim)
        return Gaussian(zeros, self.covariance)

    def where(self, mask: Tensor, other: ManifoldGaussian) -> ManifoldGaussian:
        """Per batch element: this belief where ``mask`` [B] is true, ``other`` where false."""
        return ManifoldGaussian(
            _batched_where(mask, self.mean, other.mean),
            _batched_where(mask, self.covariance, other.covariance),
            self.manifold,
        )

    def after_update(self, posterior: ManifoldGaussian) -> ManifoldGaussian:
        """``posterior`` itself (the belief carries no history)."""
        return posterior


class ErrorStateProcess(ProcessModel):
    """The process over the error state δ around a nominal state ``x`` and its prediction ``f(x, a)``.

    ``f_err(δ, a) = f(x ⊞ δ, a) ⊟ f(x, a)``; ``linearize`` uses the model's analytic
    ``error_linearize`` at δ = 0 when it has one, autodiff otherwise.
    """

    def __init__(self, process: ProcessModel, nominal: Tensor, predicted: Tensor) -> None:
        super().__init__(process.error_dim, process.action_dim)
        object.__setattr__(self, "_process", process)  # not a submodule: no duplicate parameters
        self.nominal, self.predicted = nominal, predicted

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
        if (
            hasattr(self._process, "error_linearize")
            and delta.shape[0] == self.nominal.shape[0]
            and not bool(delta.any())
        ):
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

    Π is the sensor's ``error_projection`` (e.g. a heading-only magnetometer) or the identity.
    """

    def __init__(self, sensor: MeasurementModel, manifold: ProcessModel, nominal: Tensor) -> None:
        super().__init__(manifold.error_dim, sensor.obs_dim)
        object.__setattr__(self, "_sensor", sensor)
        object.__setattr__(self, "_manifold", manifold)
        self.nominal = nominal
        project = getattr(sensor, "error_projection", None)
        self.projection = project(nominal, self.state_dim) if project is not None else None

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


class ErrorStatePrediction(PredictionRule):
    """A Gaussian prediction rule (linearised or unscented) applied to the error state.

    ``x' = f(x, a)``; the inner rule predicts ``N(0, P)`` through the error process; a non-zero
    predicted error mean (sigma points) is injected, ``x' <- x' ⊞ μ``, so the nominal state stays
    the mean.
    """

    belief_type = ManifoldGaussian

    def __init__(self, inner: PredictionRule) -> None:
        super().__init__()
        if not isinstance(inner, PredictionRule):
            raise TypeError(f"inner: expected a PredictionRule, got {type(inner).__name__}")
        self.inner = inner

    def forward(
        self,
        belief: ManifoldGaussian,
        model: ProcessModel,
        action: Tensor | None,
        *,
        generator: torch.Generator | None = None,
    ) -> ManifoldGaussian:
        """The predicted nominal state [B, D] and error covariance [B, d, d]."""
        predicted = model(belief.mean, action)
        error_process = ErrorStateProcess(model, belief.mean, predicted)
        prior = self.inner(belief.error_belief(), error_process, action, generator=generator)
        # Linearisation predicts a zero error mean; sigma points move it and it is injected.
        nominal = (
            predicted
            if isinstance(self.inner, LinearizedPrediction)
            else model.retract(predicted, prior.mean)
        )
        return ManifoldGaussian(nominal, prior.covariance, belief.manifold)


class ErrorStateUpdate(UpdateRule):
    """A Gaussian update rule (Kalman, unscented, learned) applied to the error state.

    Args:
        inner: the rule on the error state (:class:`~filterkit.KalmanUpdate` gives the
            multiplicative EKF, :class:`~filterkit.UnscentedUpdate` the error-state UKF).
        reset: after injecting ``δ``, apply the manifold's covariance reset ``P <- G P G^T``
            (``error_reset(δ)``; skipped for a manifold without one).
        adaptive: passed to sensors with an observation-dependent R (``observation_noise``).

    Per step, ``noise`` (the filter's ``noises``) of shape [B, Dz, Dz] replaces a sensor's R and
    one of shape [B] scales it (the sensor's own, adaptive or not): a learned heteroscedastic
    correction that leaves the classical filter unchanged where it is 1.
    """

    belief_type = ManifoldGaussian

    def __init__(self, inner: UpdateRule, *, reset: bool = True, adaptive: bool = True) -> None:
        super().__init__()
        if not isinstance(inner, UpdateRule) or inner.belief_type is not Gaussian:
            raise TypeError(
                f"inner: expected a Gaussian UpdateRule (Kalman, unscented), got {type(inner).__name__}"
            )
        self.inner = inner
        self.reset = bool(reset)
        self.adaptive = bool(adaptive)

    def default_prediction(self) -> ErrorStatePrediction:
        """The inner rule's prediction on the error state."""
        return ErrorStatePrediction(self.inner.default_prediction())

    def initial_belief(self, initial, *, generator: torch.Generator | None = None):
        """Not available from a plain Gaussian: give a :class:`ManifoldGaussian`."""
        raise TypeError(
            "initial: an error-state filter starts from a ManifoldGaussian (nominal state and "
            f"error covariance), got {type(initial).__name__}"
        )

    def _noise(
        self, sensor: MeasurementModel, nominal: Tensor, z: Tensor, noise: Tensor | None
    ) -> Tensor | None:
        if noise is not None and noise.dim() == 3:
            return noise
        if hasattr(sensor, "observation_noise"):
            base = sensor.observation_noise(nominal, z, self.adaptive)
        elif noise is not None:
            base = sensor.noise_covariance(nominal)
        else:
            return None
        return base if noise is None else base * noise[:, None, None]

    def update_one(
        self,
        prior: ManifoldGaussian,
        observation: Tensor,
        sensor: MeasurementModel,
        *,
        generator: torch.Generator | None = None,
        noise: Tensor | None = None,
        modality: str = "",
    ) -> UpdateOutput:
        """Update the error state with ``observation`` [B, Dz], inject it, reset the covariance."""
        manifold, nominal = prior.manifold, prior.mean
        error_sensor = ErrorStateSensor(sensor, manifold, nominal)
        out = self.inner.update_one(
            prior.error_belief(),
            observation,
            error_sensor,
            generator=generator,
            noise=self._noise(sensor, nominal, observation, noise),
            modality=modality,
        )
        delta, cov = out.belief.mean, out.belief.covariance
        if self.reset and hasattr(manifold, "error_reset"):
            g = manifold.error_reset(delta)
            cov = symmetrize(g @ cov @ g.mT)
        posterior = ManifoldGaussian(manifold.retract(nominal, delta), cov, manifold)
        return UpdateOutput(posterior, out.log_likelihood, out.diagnostics)
