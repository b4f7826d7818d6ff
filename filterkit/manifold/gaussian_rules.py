"""The Gaussian error-state rules: prediction and update of ``N(0, P)`` around the nominal by any
Gaussian rule (see :mod:`filterkit.manifold`)."""

from __future__ import annotations

from collections.abc import Mapping

import torch
from torch import Tensor

from ..beliefs import Gaussian, symmetrize
from ..models.base import MeasurementModel, ProcessModel
from ..prediction import LinearizedPrediction, PredictionRule
from ..updates.base import InputSpec, UpdateOutput, UpdateRule
from .error_beliefs import ManifoldGaussian
from .error_models import ErrorStateProcess, ErrorStateSensor, error_state_noise


class ErrorStateRule(UpdateRule):
    """Base of the error-state wrappers: an ``inner`` rule run on the error state δ, sized as
    the filter it runs in would size it if that filter's state were the error. Both read the
    rule input ``noise_scale`` {m: [B]}, a factor on m's R (see :func:`error_state_noise`)."""

    inner: UpdateRule
    input_specs = {"noise_scale": InputSpec(("B",), per_modality=True)}

    @property
    def wraps_innovations(self) -> bool:
        """The inner rule's (it forms the residuals, on :class:`ErrorStateSensor`)."""
        return self.inner.wraps_innovations

    def prepare(
        self,
        state_dim: int,
        *,
        sensors: Mapping[str, MeasurementModel] | None = None,
        dtype: torch.dtype | None = None,
        device: torch.device | str | None = None,
        process_model: ProcessModel | None = None,
    ) -> None:
        """Size the inner rule for d = the manifold's ``error_dim`` and every sensor as its
        function of δ (:class:`ErrorStateSensor`, whose nominal is given per step), so that
        rules built from the filter's sizes (the attention update) run on the manifold."""
        if process_model is None or not hasattr(process_model, "error_dim"):
            self.inner.prepare(state_dim, sensors=sensors, dtype=dtype, device=device)
            return
        error_sensors = (
            None
            if sensors is None
            else {m: ErrorStateSensor(s, process_model, None) for m, s in sensors.items()}
        )
        self.inner.prepare(
            process_model.error_dim,
            sensors=error_sensors,
            dtype=dtype,
            device=device,
            process_model=ErrorStateProcess(process_model, None, None),
        )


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
        jacobian = None
        if isinstance(self.inner, LinearizedPrediction) and hasattr(model, "error_linearize"):
            # The analytic Jacobian comes with the prediction: one model evaluation per step.
            predicted, jacobian = model.error_linearize(belief.mean, action)
        else:
            predicted = model(belief.mean, action)
        error_process = ErrorStateProcess(model, belief.mean, predicted, jacobian)
        prior = self.inner(belief.error_belief(), error_process, action, generator=generator)
        # Linearisation predicts a zero error mean; sigma points move it and it is injected.
        nominal = (
            predicted
            if isinstance(self.inner, LinearizedPrediction)
            else model.retract(predicted, prior.mean)
        )
        return ManifoldGaussian(nominal, prior.covariance, belief.manifold)


class ErrorStateUpdate(ErrorStateRule):
    """A Gaussian update rule (Kalman, unscented, learned) applied to the error state.

    Args:
        inner: the rule on the error state (:class:`~filterkit.KalmanUpdate` gives the
            multiplicative EKF, :class:`~filterkit.UnscentedUpdate` the error-state UKF).
        reset: after injecting ``δ``, apply the manifold's covariance reset ``P <- G P G^T``
            (``error_reset(δ)``; skipped for a manifold without one).
        adaptive: passed to sensors with an observation-dependent R (``observation_noise``).
        diagnostics: return the inner rule's diagnostics (innovations, their covariances, gains);
            False returns none, for long runs that need only the estimates.

    Per step, ``noise`` [B, Dz, Dz] (the filter's ``measurement_noise``) replaces a sensor's R and
    the rule input ``noise_scale`` [B] multiplies the R in use (the sensor's own, adaptive or
    not, or the given one): a learned heteroscedastic correction that leaves the classical filter
    unchanged where it is 1.
    """

    belief_type = ManifoldGaussian

    def __init__(
        self,
        inner: UpdateRule,
        *,
        reset: bool = True,
        adaptive: bool = True,
        diagnostics: bool = True,
    ) -> None:
        super().__init__()
        if not isinstance(inner, UpdateRule) or inner.belief_type is not Gaussian:
            raise TypeError(
                f"inner: expected a Gaussian UpdateRule (Kalman, unscented), got {type(inner).__name__}"
            )
        self.inner = inner
        self.reset = bool(reset)
        self.adaptive = bool(adaptive)
        self.diagnostics = bool(diagnostics)

    def default_prediction(self) -> ErrorStatePrediction:
        """The inner rule's prediction on the error state."""
        return ErrorStatePrediction(self.inner.default_prediction())

    def start_belief(self, initial, *, generator: torch.Generator | None = None):
        """Not available from a plain Gaussian: give a :class:`ManifoldGaussian`."""
        raise TypeError(
            "initial: an error-state filter starts from a ManifoldGaussian (nominal state and "
            f"error covariance), got {type(initial).__name__}"
        )

    def update_one(
        self,
        prior: ManifoldGaussian,
        observation: Tensor,
        sensor: MeasurementModel,
        *,
        generator: torch.Generator | None = None,
        noise: Tensor | None = None,
        modality: str = "",
        noise_scale: Tensor | None = None,
    ) -> UpdateOutput:
        """Update the error state with ``observation`` [B, Dz], inject it, reset the covariance
        (``noise`` and ``noise_scale`` [B]: see :func:`error_state_noise`)."""
        manifold, nominal = prior.manifold, prior.mean
        error_sensor = ErrorStateSensor(sensor, manifold, nominal)
        out = self.inner.update_one(
            prior.error_belief(),
            observation,
            error_sensor,
            generator=generator,
            noise=error_state_noise(
                sensor, nominal, observation, noise, noise_scale, adaptive=self.adaptive
            ),
            modality=modality,
        )
        delta, cov = out.belief.mean, out.belief.covariance
        if self.reset and hasattr(manifold, "error_reset"):
            g = manifold.error_reset(delta)
            cov = symmetrize(g @ cov @ g.mT)
        posterior = ManifoldGaussian(manifold.retract(nominal, delta), cov, manifold)
        return UpdateOutput(
            posterior, out.log_likelihood, out.diagnostics if self.diagnostics else {}
        )
