"""A filter: one process model, one set of sensors, one prediction rule and one update rule.

Swapping the update rule is one argument::

    ekf = Filter(process, sensors, update=KalmanUpdate())
    ukf = Filter(process, sensors, update=UnscentedUpdate(MerweScaledSigmaPoints(4)))
    enkf = Filter(process, sensors, update=EnsembleKalmanUpdate(ensemble_size=200))
    pf = Filter(process, sensors, update=ParticleUpdate(num_particles=1000))

The prediction rule defaults to the one that matches the update's belief.
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
from torch import Tensor, nn

from . import fastpaths, step_inputs
from ._checks import check_choice, floating_dtype_device
from .beliefs import Belief, Ensemble, Gaussian
from .filter_recursion import SequenceRecursion
from .models.base import MeasurementModel, ProcessModel
from .prediction import PredictionRule
from .result import FilterResult
from .run_inputs import (
    check_model_tensors,
    check_sequence_inputs,
    encode_sequences,
    first_observation,
    reference_tensor,
)
from .updates.base import RuleInputs, UpdateOutput, UpdateRule

DEFAULT_MODALITY = "y"


def as_sensor_dict(
    sensors: MeasurementModel | Mapping[str, MeasurementModel],
) -> dict[str, MeasurementModel]:
    """One sensor becomes ``{"y": sensor}``; a mapping is kept in its order (the fusion order)."""
    if isinstance(sensors, MeasurementModel):
        return {DEFAULT_MODALITY: sensors}
    if not isinstance(sensors, Mapping) or not sensors:
        raise TypeError(
            f"sensors: expected a MeasurementModel or a non-empty mapping of them, got {type(sensors).__name__}"
        )
    for name, sensor in sensors.items():
        if not isinstance(sensor, MeasurementModel):
            raise TypeError(
                f"sensors[{name!r}]: expected a MeasurementModel, got {type(sensor).__name__}"
            )
    return dict(sensors)


class Filter(SequenceRecursion, nn.Module):
    """Recursive Bayesian filter over batched sequences.

    Args:
        process_model: the transition f(x, a) with its process noise.
        sensors: one measurement model or {modality: model}.
        update: the gain (:class:`~filterkit.KalmanUpdate`, :class:`~filterkit.UnscentedUpdate`, ...).
        prediction: overrides the update rule's default prediction.
        encoders: {modality: module} for learned sensors: each maps raw observations [N, ...]
            (vectors or images) to ``(z [N, Dz], R [N, Dz, Dz])``, the observation the update
            fuses through ``sensors[modality]`` and its heteroscedastic noise for that step.
        compile: run each step through ``torch.compile`` (the first call pays the compilation;
            it pays off for sigma-point filters over large batches, see docs/performance.md, and
            not for autodiff linearisation, whose backward pass breaks the compiled graph).
        path: which implementation runs a sequence call. ``"auto"`` (the default) takes a fast
            path where it gives the rules' numbers and is expected to be faster; ``"torch"``
            always runs the rules' per-step loop (the reference); ``"shared"`` (one covariance
            recursion for the batch: Kalman or unscented rule, linear models, one initial
            covariance and mask pattern) and ``"host"`` (the EKF/UKF step compiled on the host:
            models with a symbolic form and constant noise, float64 on the CPU, no gradient)
            insist on that path and raise where a call cannot take it. :meth:`path` says which
            one a call takes; every path returns the rules' numbers to round-off.
    """

    def __init__(
        self,
        process_model: ProcessModel,
        sensors: MeasurementModel | Mapping[str, MeasurementModel],
        *,
        update: UpdateRule,
        prediction: PredictionRule | None = None,
        encoders: Mapping[str, nn.Module] | None = None,
        compile: bool = False,
        path: str = "auto",
    ) -> None:
        super().__init__()
        if not isinstance(process_model, ProcessModel):
            raise TypeError(
                f"process_model: expected a ProcessModel, got {type(process_model).__name__}"
            )
        if not isinstance(update, UpdateRule):
            raise TypeError(f"update: expected an UpdateRule, got {type(update).__name__}")
        self.process_model = process_model
        self.sensors = nn.ModuleDict(as_sensor_dict(sensors))
        for name, sensor in self.sensors.items():
            if sensor.state_dim != process_model.state_dim:
                raise ValueError(
                    f"sensors[{name!r}]: expected state_dim {process_model.state_dim} (the process model's), "
                    f"got {sensor.state_dim}"
                )
        for name, sensor in self.sensors.items():
            if sensor.wrapped_observations and not update.wraps_innovations:
                raise ValueError(
                    f"sensors[{name!r}]: declares observation columns "
                    f"{tuple(sensor.wrapped_observations)} known modulo 2 pi "
                    f"(wrapped_observations), which {type(update).__name__} does not wrap; "
                    "expected a rule that does (KalmanUpdate, UnscentedUpdate, ParticleUpdate, "
                    "KalmanNetUpdate)"
                )
        self.update = update
        dtype, device = floating_dtype_device(process_model)
        update.prepare(
            process_model.state_dim,
            sensors=dict(self.sensors),
            dtype=dtype,
            device=device,
            process_model=process_model,
        )
        if prediction is None:
            prediction = update.default_prediction()
        self.prediction = prediction
        for owner, rule in (("update", self.update), ("prediction", self.prediction)):
            points = getattr(rule, "sigma_points", None)
            if (
                points is not None
                and getattr(points, "dim", process_model.state_dim) != process_model.state_dim
            ):
                raise ValueError(
                    f"{owner}.sigma_points: expected points for state dimension {process_model.state_dim} "
                    f"(the process model's), got {points.dim}"
                )
        self.encoders = nn.ModuleDict(dict(encoders or {}))
        for name in self.encoders:
            if name not in self.sensors:
                raise ValueError(
                    f"encoders: expected modalities among {list(self.sensors)}, got {name!r}"
                )
        self.compile = bool(compile)
        self.requested_path = check_choice("path", path, fastpaths.PATHS)
        self._compiled_step = None

    def _stepper(self):
        """``self.step``, compiled on first use when ``compile=True``."""
        if not self.compile:
            return self.step
        if self._compiled_step is None:
            self._compiled_step = torch.compile(self.step, dynamic=False)
        return self._compiled_step

    @property
    def state_dim(self) -> int:
        """D, the process model's state dimension."""
        return self.process_model.state_dim

    def start_belief(
        self,
        initial: Belief,
        *,
        batch_size: int | None = None,
        generator: torch.Generator | None = None,
    ) -> Belief:
        """Validate ``initial`` and convert a Gaussian into the update rule's belief type."""
        if isinstance(initial, Gaussian):
            gaussian = Gaussian.create(
                initial.mean, initial.covariance, batch_size=batch_size, name="initial"
            )
            if gaussian.dim != self.state_dim:
                raise ValueError(
                    f"initial: expected state dimension {self.state_dim}, got {gaussian.dim}"
                )
            return self.update.start_belief(gaussian, generator=generator)
        if not isinstance(initial, self.update.belief_type):
            kinds = (
                "a Gaussian"
                if self.update.belief_type is Gaussian
                else f"a Gaussian or a {self.update.belief_type.__name__}"
            )
            raise TypeError(f"initial: expected {kinds}, got {type(initial).__name__}")
        if batch_size is not None and initial.batch_size != batch_size:
            raise ValueError(f"initial: expected batch size {batch_size}, got {initial.batch_size}")
        return initial

    def step(
        self,
        belief: Belief,
        *,
        observations: Mapping[str, Tensor],
        masks: Mapping[str, Tensor] | None = None,
        action: Tensor | None = None,
        generator: torch.Generator | None = None,
        measurement_noise: Mapping[str, Tensor] | None = None,
        rule_inputs: RuleInputs | None = None,
    ) -> tuple[Belief, UpdateOutput]:
        """One time step: predict with ``action`` [B, Da], then fuse ``observations`` {m: [B, Dz]}.

        Returns ``(prior, update output)``; the posterior is ``output.belief``. Masks {m: [B] bool}
        default to all true; ``measurement_noise`` {m: [B, Dz, Dz]} replaces the sensors' R for
        this step; ``rule_inputs`` are this step's inputs of the update rule (its
        ``input_specs``, without the time axis). Observations here are already encoded (see
        :meth:`encode`). The per-step call does no validation (it is the hot path); the sequence
        call validates once.
        """
        prior = self.prediction(belief, self.process_model, action, generator=generator)
        if masks is None:
            masks = {
                name: torch.ones(obs.shape[0], dtype=torch.bool, device=obs.device)
                for name, obs in observations.items()
            }
        out = self.update(
            prior,
            observations,
            masks,
            self.sensors,
            generator=generator,
            measurement_noise=measurement_noise,
            rule_inputs=rule_inputs,
        )
        out.belief = prior.after_update(out.belief)  # a windowed belief keeps its history
        return prior, out

    def encode(
        self, observations: Mapping[str, Tensor], masks: Mapping[str, Tensor] | None = None
    ) -> tuple[dict[str, Tensor], dict[str, Tensor]]:
        """The learned encoders over whole sequences (:func:`~filterkit.run_inputs.encode_sequences`):
        ``({m: [B, T, Dz]}, {m: [B, T, Dz, Dz]})`` from raw ``observations`` {m: [B, T, ...]}."""
        return encode_sequences(self.encoders, observations, masks)

    def validate_inputs(
        self,
        observations: Mapping[str, Tensor],
        actions: Tensor | None,
        masks: Mapping[str, Tensor] | None,
        reference: Tensor,
    ) -> dict[str, Tensor]:
        """Check the sequence inputs once; return the masks {m: [B, T] bool}, defaults filled in
        (:func:`~filterkit.run_inputs.check_sequence_inputs`)."""
        return check_sequence_inputs(
            observations,
            actions,
            masks,
            reference,
            sensors=self.sensors,
            action_dim=self.process_model.action_dim,
            observation_ensembles=issubclass(self.update.belief_type, Ensemble),
        )

    def forward(
        self,
        observations: Mapping[str, Tensor],
        *,
        initial: Belief,
        actions: Tensor | None = None,
        masks: Mapping[str, Tensor] | None = None,
        generator: torch.Generator | None = None,
        keep_samples: bool = False,
        keep_priors: bool = False,
        measurement_noise: Mapping[str, Tensor] | None = None,
        rule_inputs: RuleInputs | None = None,
        covariances: bool = True,
    ) -> FilterResult:
        """Filter whole sequences.

        Args:
            observations: {modality: [B, T, Dz]}; a subset of the sensors (absent ones never update).
                Ensemble rules also take observation ensembles {modality: [B, T, E, Dz]} (the
                latent observation ensembles of α-MDF's encoders).
            initial: belief about the state before step 0 (Gaussian mean [B, D] or [1, D]).
            actions: [B, T, Da]; ``actions[:, t]`` drives the prediction into step t.
            masks: {modality: [B, T] bool}; false skips that modality's update at that step.
            generator: randomness for sampling filters (seed it for reproducible runs).
            keep_samples: also return ensemble members / particles at every step.
            keep_priors: also return the predicted ensemble members of every step
                (``result.prior_members``; what the ensemble RTS smoother needs).
            measurement_noise: {modality: [B, T, Dz, Dz]} a full R per step, replacing that
                sensor's R in any rule (what learned encoders predict; their own outputs take
                precedence). Nothing else goes here: a factor on R or diagonal variances are
                rule inputs.
            rule_inputs: per-step inputs that only some update rules read, each declared with
                its shape in the rule's ``input_specs`` and given here with a time axis after
                the batch: {name: [B, T, ...]} or, per modality, {name: {modality: [B, T, ...]}}
                (e.g. ``{"noise_scale": {"acc": [B, T]}}`` for the error-state rules of
                :mod:`filterkit.manifold`). An input the rule does not read raises.
            covariances: stack the posterior covariance of every step (False leaves
                ``result.covariances`` None: a latent filter that decodes its members needs none,
                and at d = 256 they would be the largest tensor of the run). A rule that
                reports no covariance (``update.reports_covariance`` False) returns none.
        """
        belief, observations, full_masks, measurement_noise, rule_inputs = self._prepare_run(
            observations, initial, actions, masks, generator, measurement_noise, rule_inputs
        )
        fast = fastpaths.choose(self, belief, observations, actions, full_masks, measurement_noise)
        if fast is not None:
            result = fast(self, belief, observations, actions, full_masks)
            self._check_finite(result)
            return result
        return self._run_sequence(
            belief,
            observations,
            actions,
            full_masks,
            measurement_noise=measurement_noise,
            rule_inputs=rule_inputs,
            generator=generator,
            keep_samples=keep_samples,
            keep_priors=keep_priors,
            keep_covariances=covariances and self.update.reports_covariance,
        )

    def path(
        self,
        observations: Mapping[str, Tensor],
        *,
        initial: Belief,
        actions: Tensor | None = None,
        masks: Mapping[str, Tensor] | None = None,
        measurement_noise: Mapping[str, Tensor] | None = None,
        rule_inputs: RuleInputs | None = None,
    ) -> str:
        """Which implementation a call with these arguments runs (the numbers are the same to
        round-off): ``'shared'``, one covariance recursion for the whole batch
        (:mod:`filterkit.fastpaths.shared_covariance`); ``'host'``, the step compiled on the
        host (:mod:`filterkit.fastpaths.host_compiled`); or ``'torch'``, the rules' per-step
        loop. ``Filter(path=...)`` chooses or insists on one. The arguments are those of
        :meth:`forward` (checked the same way)."""
        belief, observations, full_masks, measurement_noise, _ = self._prepare_run(
            observations, initial, actions, masks, None, measurement_noise, rule_inputs
        )
        fast = fastpaths.choose(self, belief, observations, actions, full_masks, measurement_noise)
        return "torch" if fast is None else fast.path

    def _prepare_run(
        self, observations, initial, actions, masks, generator, measurement_noise, rule_inputs
    ):
        """The validated belief, encoded observations, full masks, measurement noise (the
        encoders' merged in) and rule inputs of a call."""
        first_name, first = first_observation(observations)
        if isinstance(initial, Gaussian):
            # Before the covariance check, which cannot look at values on another device (e.g. 'meta').
            for part in ("mean", "covariance"):
                value = getattr(initial, part)
                if isinstance(value, Tensor) and value.device != first.device:
                    raise ValueError(
                        f"initial.{part}: expected device {first.device} (that of observations[{first_name!r}]), "
                        f"got {value.device}"
                    )
        belief = self.start_belief(initial, batch_size=first.shape[0], generator=generator)
        reference = reference_tensor(belief)
        observations, encoded_noise = self.encode(observations, masks)
        full_masks = self.validate_inputs(observations, actions, masks, reference)
        measurement_noise = step_inputs.check_measurement_noise(
            measurement_noise, self.sensors, observations, device=reference.device
        )
        rule_inputs = step_inputs.check_rule_inputs(
            self.update, rule_inputs, observations, device=reference.device
        )
        # The update and prediction rules are parts like the models: a learned gain's parameters
        # must follow the data's dtype and device too.
        check_model_tensors(
            [
                ("process_model", self.process_model),
                *((f"sensors[{k!r}]", s) for k, s in self.sensors.items()),
                ("update", self.update),
                ("prediction", self.prediction),
            ],
            reference,
        )
        return belief, observations, full_masks, {**measurement_noise, **encoded_noise}, rule_inputs

    def _parts(self, names: list[str]) -> tuple[nn.Module, ...]:
        """The process model, the sensors ``names``, the update and the prediction rule."""
        return (self.process_model, *(self.sensors[n] for n in names), self.update, self.prediction)
