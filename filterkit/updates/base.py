"""The update-rule interface shared by every gain: Kalman, unscented, ensemble, particle, learned.

One call signature for all of them::

    rule(prior, observations, masks, sensors, generator=None, measurement_noise=None,
         rule_inputs=None) -> UpdateOutput

* ``prior``: the predicted belief.
* ``observations``: {modality: [B, Dz]} for this time step.
* ``masks``: {modality: [B] bool}; where false the modality is absent and has no influence at all.
* ``sensors``: {modality: MeasurementModel}.
* ``measurement_noise`` (optional): {modality: [B, Dz, Dz]}, a full R for this step replacing the
  sensor's own (learned sensor encoders predict it from the raw observation).
* ``rule_inputs`` (optional): the rule's own per-step inputs, those it declares in
  :attr:`UpdateRule.input_specs` (e.g. the error-state rules' ``noise_scale``); a rule given one
  it does not read raises.

Modalities are fused one after the other in the order of ``sensors``.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType

import torch
from torch import Tensor, nn

from .._checks import check_positive_int
from ..beliefs import Belief, Ensemble, Gaussian
from ..linalg import spd_inverse_logdet
from ..models.base import MeasurementModel, ProcessModel
from ..prediction import PredictionRule, SamplePrediction
from ..rowwise import batched_noise
from .densities import gain_and_log_density

RuleInputs = Mapping[str, Tensor | Mapping[str, Tensor]]
"""A rule's own inputs at one step: {name: [B, ...] shared by the modalities, or {modality: [B, ...]}}."""


@dataclass(frozen=True)
class InputSpec:
    """One per-step input an update rule reads besides the observations and R.

    ``shape`` is its shape at one step, batch first (sizes or names: ``("B",)``, ``("B", 12)``);
    ``per_modality`` True for {modality: tensor} (a value per sensor), False for one tensor that
    all modalities share. The :class:`~filterkit.Filter` takes it over a sequence with a time axis
    after the batch ([B, T, ...]) and checks it against this shape before the run.
    """

    shape: tuple[int | str, ...]
    per_modality: bool = False


def modality_inputs(rule_inputs: RuleInputs, modality: str) -> dict[str, Tensor]:
    """The rule inputs of one modality, as :meth:`UpdateRule.update_one` takes them: per-modality
    ones as that modality's tensor (left out where it has none), shared ones whole."""
    return {
        name: value[modality] if isinstance(value, Mapping) else value
        for name, value in rule_inputs.items()
        if not isinstance(value, Mapping) or modality in value
    }


@dataclass
class UpdateOutput:
    """Posterior belief, the step's log-likelihood [B] (None where a rule has none) and diagnostics.

    ``diagnostics`` maps names such as ``"innovation/<modality>"`` to per-batch tensors [B, ...].
    """

    belief: Belief
    log_likelihood: Tensor | None = None
    diagnostics: dict[str, Tensor] = field(default_factory=dict)


@dataclass(frozen=True)
class MeasurementPrediction:
    """A Gaussian rule's prediction of one sensor's observation before it is seen.

    ``mean`` z_hat [B, Dz] (the data's dtype); ``covariance`` S [B, Dz, Dz], the innovation
    covariance (R included); ``cross_covariance`` P_xz [B, D, Dz] between state and observation;
    ``noise`` R [B, Dz, Dz]; ``jacobian`` H [B, Dz, D] where the rule linearises (the Kalman
    rule's Joseph form reads it), else None. S, P_xz, R and H are in the rule's covariance
    precision. Nothing here depends on the observation: the shared-covariance path runs the
    prediction and the correction without one.
    """

    mean: Tensor
    covariance: Tensor
    cross_covariance: Tensor
    noise: Tensor
    jacobian: Tensor | None = None


def masked_observation(observation: Tensor, mask: Tensor) -> Tensor:
    """``observation`` [B, ..., Dz] with zeros where ``mask`` [B, ...] is false. A masked
    observation may hold NaN; kept out of the arithmetic, neither the values nor the gradients of
    the discarded branch can turn into NaN."""
    return torch.where(mask.unsqueeze(-1), observation, torch.zeros_like(observation))


class UpdateRule(nn.Module):
    """Base class of the gains. Subclasses set ``belief_type`` and implement :meth:`update_one`."""

    belief_type: type = Gaussian
    fuses_jointly: bool = False
    """True for a rule that fuses all modalities at once in :meth:`forward` (the attention
    update) rather than one :meth:`update_one` per modality; wrappers call it whole."""
    input_specs: Mapping[str, InputSpec] = MappingProxyType({})
    wraps_innovations: bool = False
    """Whether the rule forms every residual with ``sensor.innovation``, so that a sensor's
    ``wrapped_observations`` (angles known modulo 2 pi) are honoured; a Filter refuses a sensor
    that declares them with a rule that does not."""
    """The rule inputs this rule reads, by name (none for the classical gains). A rule that fuses
    modality by modality gets them in :meth:`update_one` as keyword arguments of the same name."""

    def check_rule_inputs(self, rule_inputs: RuleInputs | None) -> RuleInputs:
        """``rule_inputs`` ({} for None); raise ValueError naming those this rule does not read
        (a rule never ignores an input it is given)."""
        if not rule_inputs:
            return {}
        unread = [name for name in rule_inputs if name not in self.input_specs]
        if unread:
            reads = sorted(self.input_specs) or "none"
            raise ValueError(
                f"rule_inputs: {type(self).__name__} reads {reads}, got {unread} it does not read"
            )
        return rule_inputs

    @property
    def reports_covariance(self) -> bool:
        """Whether the belief's covariance is this rule's estimate of its error covariance (False:
        a placeholder the rule carries but does not claim; a run's result then holds no
        covariances, and NEES is not reported)."""
        return True

    def prepare(
        self,
        state_dim: int,
        *,
        sensors: Mapping[str, MeasurementModel] | None = None,
        dtype: torch.dtype | None = None,
        device: torch.device | str | None = None,
        process_model: ProcessModel | None = None,
    ) -> None:
        """Called by the :class:`~filterkit.Filter` it is given to, before
        :meth:`default_prediction`, with the state dimension, the sensors {m: h}, the process
        model's dtype and device and the process model itself, so that a rule can build what
        depends on them (the unscented rule's sigma points; the attention rule's learned
        parameters; an error-state wrapper's inner rule, sized for the manifold's error
        dimension)."""

    def default_prediction(self) -> PredictionRule:  # pragma: no cover - abstract
        """The prediction rule that matches this update's belief."""
        raise NotImplementedError

    def start_belief(
        self, initial: Gaussian, *, generator: torch.Generator | None = None
    ) -> Belief:
        """Turn a Gaussian initial belief into this rule's belief type."""
        return initial

    def update_one(
        self,
        prior: Belief,
        observation: Tensor,
        sensor: MeasurementModel,
        *,
        generator: torch.Generator | None,
        noise: Tensor | None = None,
        modality: str = "",
    ) -> UpdateOutput:  # pragma: no cover - abstract
        """Fuse one modality's observation [B, Dz] into ``prior``, for every batch element.

        ``noise`` [B, Dz, Dz], when given, replaces the sensor's own R for this step (a learned,
        heteroscedastic R predicted from the raw observation by a sensor encoder). ``modality`` is
        the sensor's name, for rules that own per-modality parts (learned likelihoods). A rule
        with :attr:`input_specs` also takes its rule inputs of this modality by name.
        """
        raise NotImplementedError

    def describe(self) -> dict:
        """A JSON record of this rule for results and checkpoints: its class and the options
        ``repr`` shows."""
        return {"type": type(self).__name__, "options": self.extra_repr()}

    def finish(
        self, posterior: Belief, *, generator: torch.Generator | None
    ) -> tuple[Belief, dict[str, Tensor]]:
        """Hook after all modalities are fused (particle resampling); default: nothing."""
        return posterior, {}

    def forward(
        self,
        prior: Belief,
        observations: Mapping[str, Tensor],
        masks: Mapping[str, Tensor],
        sensors: Mapping[str, MeasurementModel],
        *,
        generator: torch.Generator | None = None,
        measurement_noise: Mapping[str, Tensor] | None = None,
        rule_inputs: RuleInputs | None = None,
    ) -> UpdateOutput:
        """Fuse this step's observations into ``prior``, modality by modality in the order of ``sensors``.

        ``observations`` {m: [B, Dz]}, ``masks`` {m: [B] bool}: where a mask is false the modality is
        skipped for that batch element (the belief stays the prior's). ``measurement_noise``
        {m: [B, Dz, Dz]} replaces the sensors' R; ``rule_inputs`` reach :meth:`update_one` per
        modality (:func:`modality_inputs`). Returns the posterior, the step's log-likelihood [B]
        summed over modalities (None if the rule has none) and the diagnostics keyed
        ``<name>/<modality>``, plus those of :meth:`finish`.
        """
        noise = measurement_noise or {}
        inputs = self.check_rule_inputs(rule_inputs)
        belief = prior
        log_lik = None
        diagnostics: dict[str, Tensor] = {}
        for name, sensor in sensors.items():
            if name not in observations:
                continue
            mask = masks[name]
            observation = masked_observation(observations[name], mask)
            out = self.update_one(
                belief,
                observation,
                sensor,
                generator=generator,
                noise=noise.get(name),
                modality=name,
                **modality_inputs(inputs, name),
            )
            belief = out.belief.where(mask, belief)
            if out.log_likelihood is not None:
                step = torch.where(mask, out.log_likelihood, torch.zeros_like(out.log_likelihood))
                log_lik = step if log_lik is None else log_lik + step
            for key, value in out.diagnostics.items():
                diagnostics[f"{key}/{name}"] = value
        belief, extra = self.finish(belief, generator=generator)
        diagnostics.update(extra)
        return UpdateOutput(belief, log_lik, diagnostics)


class GaussianRule(UpdateRule):
    """Base of the rules on Gaussian beliefs that update in two parts: a measurement prediction
    (:meth:`predict_measurement`: z_hat, S and P_xz of a sensor) and a correction with it
    (:meth:`correct`: the gain K = P_xz S^-1, the mean and :meth:`posterior_covariance`)."""

    wraps_innovations = True

    def predict_measurement(
        self, prior: Gaussian, sensor: MeasurementModel, *, noise: Tensor | None = None
    ) -> MeasurementPrediction:  # pragma: no cover - abstract
        """What ``sensor`` is expected to observe from ``prior`` (``noise`` [B, Dz, Dz], when
        given, replaces the sensor's R)."""
        raise NotImplementedError

    def posterior_covariance(
        self, covariance: Tensor, gain: Tensor, prediction: MeasurementPrediction
    ) -> Tensor:  # pragma: no cover - abstract
        """The posterior covariance [B, D, D] after the gain ``K`` [B, D, Dz], from the prior
        ``covariance`` in the work precision (the rule's form: Joseph, or ``P - K S K^T``)."""
        raise NotImplementedError

    def correct(
        self, prior: Gaussian, prediction: MeasurementPrediction, residual: Tensor | None
    ) -> tuple[Gaussian, Tensor, Tensor | None]:
        """The posterior, the gain ``K = P_xz S^-1`` [B, D, Dz] and log N(residual; 0, S) [B]
        for the innovation ``residual`` [B, Dz] = y - z_hat. With ``residual=None`` only the
        covariance and the gain are formed (the mean stays the prior's, no log-density). The
        mean, gain and log-density come back in the mean's dtype, the covariance in the work
        precision."""
        dtype = prior.mean.dtype
        s, cross = prediction.covariance, prediction.cross_covariance
        if residual is None:
            gain, log_density = cross @ spd_inverse_logdet(s)[0], None
        else:
            gain, log_density = gain_and_log_density(cross, s, residual.to(s.dtype))
        cov = self.posterior_covariance(prior.covariance.to(s.dtype), gain, prediction)
        gain = gain.to(dtype)
        if residual is None:
            return Gaussian(prior.mean, cov), gain, None
        mean = prior.mean + (gain @ residual.unsqueeze(-1)).squeeze(-1)
        return Gaussian(mean, cov), gain, log_density.to(dtype)

    def update_one(
        self,
        prior: Gaussian,
        observation: Tensor,
        sensor: MeasurementModel,
        *,
        generator: torch.Generator | None = None,
        noise: Tensor | None = None,
        modality: str = "",
    ) -> UpdateOutput:
        """The measurement prediction, then the correction with ``observation`` [B, Dz].

        Returns the posterior Gaussian, log N(innovation; 0, S) [B] and the diagnostics
        ``innovation`` [B, Dz], ``innovation_covariance`` [B, Dz, Dz] and ``gain`` [B, D, Dz].
        """
        prediction = self.predict_measurement(prior, sensor, noise=noise)
        residual = sensor.innovation(observation, prediction.mean)
        posterior, gain, log_density = self.correct(prior, prediction, residual)
        return UpdateOutput(
            posterior,
            log_density,
            {
                "innovation": residual,
                "innovation_covariance": prediction.covariance.to(prior.mean.dtype),
                "gain": gain,
            },
        )


class EnsembleRule(UpdateRule):
    """Base of the rules on ensembles [B, E, D]: predicted member by member
    (:class:`~filterkit.SamplePrediction`) and started from ``ensemble_size`` draws of a
    Gaussian initial belief.

    ``ensemble_size`` None is for a rule that works inside a filter which starts its own
    ensembles (the latent filters): it has no initial belief of its own.
    """

    belief_type = Ensemble

    def __init__(self, ensemble_size: int | None) -> None:
        super().__init__()
        if ensemble_size is not None:
            check_positive_int("ensemble_size", ensemble_size)
            if ensemble_size < 2:
                raise ValueError(f"ensemble_size: expected at least 2 members, got {ensemble_size}")
        self.ensemble_size = ensemble_size

    def default_prediction(self) -> SamplePrediction:
        """Ensembles are predicted member by member: :class:`~filterkit.SamplePrediction`."""
        return SamplePrediction()

    def start_belief(
        self, initial: Gaussian, *, generator: torch.Generator | None = None
    ) -> Ensemble:
        """An ensemble of ``ensemble_size`` draws [B, E, D] from the Gaussian ``initial``."""
        if self.ensemble_size is None:
            raise NotImplementedError(
                f"{type(self).__name__} works inside a latent filter, which starts its own ensembles"
            )
        return initial.to_ensemble(self.ensemble_size, generator=generator)


def lazy_sizes(
    rule: str,
    state_dim: int,
    sensors: Mapping[str, MeasurementModel] | None,
    *,
    sized_for: tuple[int, dict[str, int]] | None,
) -> dict[str, int] | None:
    """The sensors' observation sizes {m: Dz} for a rule that a :class:`~filterkit.Filter`
    sizes in ``prepare``; None when it is already sized for exactly ``state_dim`` and these
    (``sized_for``: its (D, {m: Dz}), None while unsized). Raises ValueError when no sensors
    are given or the rule was sized for others (one rule per filter: its parameters must not
    change silently)."""
    if not sensors:
        raise ValueError(f"sensors: {rule} is sized from the filter's sensors, got none")
    dims = {name: int(sensor.obs_dim) for name, sensor in sensors.items()}
    if sized_for is None:
        return dims
    if sized_for != (state_dim, dims):
        raise ValueError(
            f"update: this {rule} is sized for state_dim {sized_for[0]} and observations "
            f"{sized_for[1]}, got state_dim {state_dim} and {dims} (use one rule per filter)"
        )
    return None


def step_noise(sensor: MeasurementModel, prior_mean: Tensor, noise: Tensor | None) -> Tensor:
    """This step's R as [B, Dz, Dz]: the given ``noise`` if any, else the sensor's own at the prior mean."""
    value = sensor.noise_covariance(prior_mean) if noise is None else noise
    return batched_noise(value, prior_mean.shape[0])
