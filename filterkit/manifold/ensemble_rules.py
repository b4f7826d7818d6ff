"""The ensemble error-state rules: members propagated on the manifold and corrected in local
coordinates by any ensemble rule (see :mod:`filterkit.manifold`)."""

from __future__ import annotations

from collections.abc import Mapping

import torch
from torch import Tensor

from ..beliefs import Ensemble
from ..draws import draw
from ..models.base import MeasurementModel, ProcessModel
from ..prediction import PredictionRule
from ..rowwise import flatten_rows, per_row
from ..updates.base import RuleInputs, UpdateOutput, UpdateRule, masked_observation
from .error_beliefs import ManifoldEnsemble
from .error_models import ErrorStateSensor, error_state_noise
from .gaussian_rules import ErrorStateRule


class ErrorStateSamplePrediction(PredictionRule):
    """Ensemble prediction on the manifold: every member through one draw of the stochastic transition.

    Member e moves to ``x'_e = model.sample_transition(x ⊞ δ_e, a)`` when the model has one (its
    noise enters where it physically does), else to ``f(x ⊞ δ_e, a) ⊞ L ε_e`` (``L L^T`` the
    error-state Q at the nominal, ``ε_e`` standard normal); the nominal moves to ``f(x, a)``, the
    errors are the members' local coordinates ``x'_e ⊟ f(x, a)``, and the ensemble is re-centred.
    Draws come from the filter's generator.
    """

    belief_type = ManifoldEnsemble

    def forward(
        self,
        belief: ManifoldEnsemble,
        model: ProcessModel,
        action: Tensor | None,
        *,
        generator: torch.Generator | None = None,
    ) -> ManifoldEnsemble:
        """The predicted nominal state [B, D] and member errors [B, E, d]."""
        if not isinstance(belief, ManifoldEnsemble):
            raise TypeError(
                f"belief: ErrorStateSamplePrediction predicts a ManifoldEnsemble, got {type(belief).__name__}"
            )
        batch, count, dim = belief.errors.shape
        members, actions = flatten_rows(belief.members, action)
        sample = getattr(model, "sample_transition", None)
        if sample is not None:
            moved = sample(members, actions, generator=generator)
        else:
            chol = torch.linalg.cholesky(
                model.error_noise_covariance(belief.nominal, action).expand(batch, dim, dim)
            )
            noise = draw("normal", (batch, count, dim), belief.errors, generator) @ chol.mT
            moved = model.retract(model(members, actions), noise.reshape(batch * count, dim))
        nominal = model(belief.nominal, action)
        errors = model.local(per_row(nominal, batch * count), moved)
        return ManifoldEnsemble(
            nominal, errors.reshape(batch, count, dim), belief.manifold
        ).centred()


class ErrorStateEnsembleUpdate(ErrorStateRule):
    """An ensemble update rule (the ensemble Kalman update) applied to the members' errors.

    Args:
        inner: the rule on the error ensemble [B, E, d], e.g.
            :class:`~filterkit.EnsembleKalmanUpdate` (perturbed observations; with it this is the
            EnKF on the manifold).
        adaptive: passed to sensors with an observation-dependent R (``observation_noise``).
        diagnostics: return the inner rule's diagnostics (False: none).

    Per modality the inner rule corrects the errors ``δ_e`` through ``h_err(δ) = h(x ⊞ Π δ)``
    around the nominal ``x`` (the members' predicted readings), in the local coordinates of the
    nominal, which is the members' mean; the corrected ensemble is re-centred. R as in
    :class:`ErrorStateUpdate`: ``measurement_noise`` [B, Dz, Dz] replaces it, the rule input
    ``noise_scale`` [B] scales it. Diagnostics and log-likelihood are the inner rule's.
    """

    belief_type = ManifoldEnsemble

    def __init__(
        self, inner: UpdateRule, *, adaptive: bool = True, diagnostics: bool = True
    ) -> None:
        super().__init__()
        if not isinstance(inner, UpdateRule) or inner.belief_type is not Ensemble:
            raise TypeError(
                f"inner: expected an ensemble UpdateRule (e.g. EnsembleKalmanUpdate), got {type(inner).__name__}"
            )
        self.inner = inner
        self.adaptive = bool(adaptive)
        self.diagnostics = bool(diagnostics)

    def default_prediction(self) -> ErrorStateSamplePrediction:
        """Members propagated on the manifold: :class:`ErrorStateSamplePrediction`."""
        return ErrorStateSamplePrediction()

    def start_belief(self, initial, *, generator: torch.Generator | None = None):
        """Not available from a plain Gaussian: give a :class:`ManifoldEnsemble`
        (e.g. :meth:`ManifoldGaussian.to_ensemble`)."""
        raise TypeError(
            "initial: an error-state ensemble filter starts from a ManifoldEnsemble (e.g. "
            f"ManifoldGaussian.to_ensemble), got {type(initial).__name__}"
        )

    def forward(
        self,
        prior: ManifoldEnsemble,
        observations: Mapping[str, Tensor],
        masks: Mapping[str, Tensor],
        sensors: Mapping[str, MeasurementModel],
        *,
        generator: torch.Generator | None = None,
        measurement_noise: Mapping[str, Tensor] | None = None,
        rule_inputs: RuleInputs | None = None,
    ) -> UpdateOutput:
        """Fuse this step's observations: modality by modality (:meth:`update_one`), or, for an
        inner rule that fuses jointly (the attention update), in one call of that rule on the
        error ensemble with every sensor as its function of δ around the nominal."""
        if not self.inner.fuses_jointly:
            return super().forward(
                prior,
                observations,
                masks,
                sensors,
                generator=generator,
                measurement_noise=measurement_noise,
                rule_inputs=rule_inputs,
            )
        noise = measurement_noise or {}
        scale = self.check_rule_inputs(rule_inputs).get("noise_scale", {})
        manifold, nominal = prior.manifold, prior.nominal
        present = [name for name in sensors if name in observations]
        clean = {name: masked_observation(observations[name], masks[name]) for name in present}
        error_noise = {}
        for name in present:
            step = error_state_noise(
                sensors[name],
                nominal,
                clean[name],
                noise.get(name),
                scale.get(name),
                adaptive=self.adaptive,
            )
            if step is not None:
                error_noise[name] = step
        out = self.inner(
            prior.error_ensemble(),
            clean,
            masks,
            {name: ErrorStateSensor(sensors[name], manifold, nominal) for name in present},
            generator=generator,
            measurement_noise=error_noise,
        )
        posterior = ManifoldEnsemble(nominal, out.belief.members, manifold).centred()
        return UpdateOutput(
            posterior, out.log_likelihood, out.diagnostics if self.diagnostics else {}
        )

    def update_one(
        self,
        prior: ManifoldEnsemble,
        observation: Tensor,
        sensor: MeasurementModel,
        *,
        generator: torch.Generator | None = None,
        noise: Tensor | None = None,
        modality: str = "",
        noise_scale: Tensor | None = None,
    ) -> UpdateOutput:
        """Correct the errors [B, E, d] with ``observation`` [B, Dz] by the inner rule, re-centre
        (``noise`` and ``noise_scale`` [B]: see :func:`error_state_noise`)."""
        manifold, nominal = prior.manifold, prior.nominal
        out = self.inner.update_one(
            prior.error_ensemble(),
            observation,
            ErrorStateSensor(sensor, manifold, nominal),
            generator=generator,
            noise=error_state_noise(
                sensor, nominal, observation, noise, noise_scale, adaptive=self.adaptive
            ),
            modality=modality,
        )
        posterior = ManifoldEnsemble(nominal, out.belief.members, manifold).centred()
        return UpdateOutput(
            posterior, out.log_likelihood, out.diagnostics if self.diagnostics else {}
        )
