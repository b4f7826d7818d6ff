"""The named learned filters (:data:`LEARNED_FILTERS`): their presets and
:func:`build_learned_filter`, which builds one from the shared parts (:func:`make_shared_parts`).
"""

from __future__ import annotations

import copy
from collections.abc import Mapping
from dataclasses import dataclass

from .._checks import check_choice
from ..filter import Filter
from ..learned import (
    LearnedLikelihood,
    LearnedProcessModel,
    LearnedSensor,
    MixtureBandwidth,
    MLPEncoder,
    NoiseModel,
)
from ..models.base import ProcessModel
from ..updates import (
    AttentionUpdate,
    EnsembleKalmanUpdate,
    KalmanNetUpdate,
    KalmanUpdate,
    ParticleUpdate,
    UpdateRule,
)
from .differentiable_filter import LOSSES, MIXTURE_LOSSES, DifferentiableFilter
from .learned_setup import LearnedSetup
from .process_noise import WithProcessNoise

LEARNED_FILTERS = ("dekf", "denkf", "dpf", "dpf-m-lrn", "dattn", "kalmannet")
LIKELIHOODS = ("learned", "gaussian")
PROCESS_NOISES = ("constant", "heteroscedastic")


def make_shared_parts(setup: LearnedSetup) -> tuple[LearnedProcessModel, dict[str, LearnedSensor]]:
    """The process model and the sensor encoders every learned filter of a comparison starts from."""
    noise = NoiseModel(setup.state_dim, kind="constant", structure="diagonal")
    process = LearnedProcessModel(
        setup.state_dim,
        setup.action_dim,
        architecture=setup.architecture,
        hidden=setup.hidden,
        noise=noise,
        angles=setup.angles,
    )
    sensors = {
        name: LearnedSensor(
            MLPEncoder(dim, setup.obs_dim(name), hidden=setup.encoder_hidden),
            setup.state_dim,
            measurement_hidden=setup.measurement_hidden,
        )
        for name, dim in setup.modalities.items()
    }
    return process, sensors


@dataclass(frozen=True)
class LearnedPreset:
    """What a learned filter's name fills in: its update rule, its loss and whether it adds a
    learned process noise of its own to the shared process model's mean dynamics
    (``process_noise``: 'constant' or 'heteroscedastic' diagonal Q, None for the shared model's
    Q), and, for particle filters, the reweighting ``likelihood`` ('learned' l(z, x) or
    'gaussian', the sensor's ``N(z; h(x), R)``). Each part can be overridden in
    :func:`build_learned_filter`, so a comparison can vary the update rule alone.
    ``warmup_steps`` is the linear learning-rate warm-up the protocol trains the filter with
    (:class:`~filterkit.training.TrainConfig`; ``ProtocolConfig.warmup_steps`` overrides it).
    ``likelihood_contrast`` weighs the learned likelihoods' contrastive term in the loss
    (:func:`~filterkit.learned.likelihood.contrastive_likelihood_loss`; 0: none)."""

    update: str
    loss: str
    process_noise: str | None = None
    likelihood: str = "learned"
    warmup_steps: int = 0
    likelihood_contrast: float = 0.0

    @property
    def learned_process_noise(self) -> bool:
        """Whether the preset adds a process noise of its own."""
        return self.process_noise is not None


KALMANNET_WARMUP_STEPS = 20
"""KalmanNet's learning-rate warm-up in optimiser steps. AdamW's first steps move every parameter
by about the learning rate whatever the gradient's size (m / sqrt(v) is +-1 at the first step), so
clipping the gradient norm does not bound them, and architecture #2 grows as n^4 with the
observation dimension n: at the 30-d IMU it has 6.9 million parameters (5.7 million in the S-GRU
alone), nearly all of them upstream of the gain. On a generated soft-arm file one step at lr 3e-3
took the gain's entries from 0.02 to 0.18 (rms) and the 30-step closed loop
x+ = f(x) + K (z - h(x)) diverged: all 8 initialisations tried reached a loss of 7e7 to 2e15 (3 of
them inf) in their first 30 steps. With a 10-step warm-up the loss still rose to 1.3-5.2 times its
first value; with 20 steps 16 of 17 initialisations never rose above it (the other to 1.8 times)."""

LEARNED_PRESETS: dict[str, LearnedPreset] = {
    "dekf": LearnedPreset("kalman", "mse+nll", process_noise="constant"),
    "denkf": LearnedPreset("ensemble", "mse+nll", process_noise="constant"),
    "dpf": LearnedPreset("particle", "mse+nll", process_noise="constant"),
    # A constant Q of its own, as DPF's: with a heteroscedastic one its cloud narrowed and drifted
    # off with the shared model on unseen trials (docs/results.md, issue 23, 2026-12-24).
    "dpf-m-lrn": LearnedPreset("particle", "mixture_nll", process_noise="constant"),
    "dattn": LearnedPreset("attention", "mse"),
    "kalmannet": LearnedPreset("kalmannet", "mse", warmup_steps=KALMANNET_WARMUP_STEPS),
}
"""The presets of :data:`LEARNED_FILTERS`, by name."""


def check_ensemble_loss(name: str, loss: str, members: int | None, state_dim: int) -> None:
    """Raise ValueError (naming ``ensemble_size``) when a Gaussian-NLL ``loss`` would read the
    sample covariance of too few ensemble ``members`` (None: not an ensemble) for a
    ``state_dim``-d state: its rank is at most E - 1, so with E <= D + 1 it is singular (or, on
    a constrained state such as a unit quaternion, nearly so)."""
    if loss in ("nll", "mse+nll") and members is not None and members <= state_dim + 1:
        raise ValueError(
            f"ensemble_size: the {loss!r} loss of {name} reads the ensemble's sample covariance, "
            f"expected more than {state_dim + 1} members for its {state_dim}-d state, got "
            f"{members} (or use loss='mse')"
        )


def preset_ensemble_size(name: str, setup: LearnedSetup) -> int | None:
    """The ensemble size the preset ``name`` runs with (None for a non-ensemble rule)."""
    kind = LEARNED_PRESETS[name].update
    return setup.ensemble_size if kind in ("ensemble", "attention") else None


KALMANNET_GAIN_WIDTH = 720
"""The widest hidden layer before KalmanNet's gain output in its paper: c_out (m^2 + n^2) with
c_out = 40 at m = n = 3."""


def kalmannet_multiplier(setup: LearnedSetup) -> int:
    """KalmanNet's ``output_multiplier`` for ``setup``: the paper's 40 unless that makes the
    layer before the gain output wider than :data:`KALMANNET_GAIN_WIDTH` for the widest
    modality. AdamW's first step moves every weight by about the learning rate, so the gain's
    change grows with that width: at the IMU's n = 30 (37,960 units at 40) one step took the
    gain from 0.06 to 6.6 on a generated soft-arm file and training diverged; at width 949
    (multiplier 1) it trained, to 4.31 cm against the hold-start's 8.61."""
    widest = max(setup.state_dim**2 + setup.obs_dim(m) ** 2 for m in setup.modalities)
    return max(1, min(40, KALMANNET_GAIN_WIDTH // widest))


def preset_update(kind: str, setup: LearnedSetup, *, likelihood: str = "learned") -> UpdateRule:
    """A fresh update rule of ``kind`` ('kalman', 'ensemble', 'particle' with soft resampling on
    low effective sample size, 'attention', 'kalmannet') sized by ``setup``; a particle rule
    reweights by learned likelihoods l(z, x) (``likelihood='learned'``) or by the sensors' own
    ``N(z; h(x), R)`` ('gaussian')."""
    if kind == "kalman":
        return KalmanUpdate()
    if kind == "kalmannet":
        # The estimate would be the learned model's, which the learned gain need not keep
        # bounded (KalmanNetUpdate's docstring): the preset reports no covariance.
        return KalmanNetUpdate(covariance="none", output_multiplier=kalmannet_multiplier(setup))
    if kind == "ensemble":
        return EnsembleKalmanUpdate(ensemble_size=setup.ensemble_size)
    if kind == "attention":
        return AttentionUpdate(ensemble_size=setup.ensemble_size)
    check_choice("likelihood", likelihood, LIKELIHOODS)
    likelihoods = {
        k: LearnedLikelihood(setup.obs_dim(k), setup.state_dim, hidden=setup.hidden)
        for k in setup.modalities
        if likelihood == "learned"
    }
    return ParticleUpdate(
        num_particles=setup.num_particles,
        resampling="soft",
        soft_alpha=setup.soft_alpha,
        ess_threshold=setup.ess_threshold,
        likelihoods=likelihoods,
    )


OWN_NOISE_MIN_STD = 1e-2
"""Floor of a filter's own process-noise standard deviations (normalised units when the setup
normalises states): no step may claim the next state to better than 1% of its spread in the data."""


def _own_noise_kind(preset: LearnedPreset, override: bool | str | None) -> str | None:
    """The filter's own process-noise kind: the preset's; ``override`` False for none (the shared
    model's Q), True for the preset's (heteroscedastic if it has none), or a kind by name."""
    if override is None:
        return preset.process_noise
    if override is True:
        return preset.process_noise or "heteroscedastic"
    if override is False:
        return None
    return check_choice("learned_process_noise", override, PROCESS_NOISES)


def build_learned_filter(
    name: str,
    setup: LearnedSetup,
    *,
    process_model: ProcessModel | None = None,
    sensors: Mapping[str, LearnedSensor] | None = None,
    update: UpdateRule | None = None,
    loss: str | None = None,
    learned_process_noise: bool | str | None = None,
    likelihood_contrast: float | None = None,
) -> DifferentiableFilter:
    """Build the learned filter ``name`` (one of :data:`LEARNED_FILTERS`) from its parts.

    The name is a preset (:data:`LEARNED_PRESETS`) that fills in the parts not given: the update
    rule, the loss, the particle likelihood and a learned process noise of the filter's own on
    top of the shared mean dynamics (``learned_process_noise``: False for the shared model's Q,
    True for the preset's kind, or 'constant' / 'heteroscedastic'). ``process_model`` is used as is (shared, not copied); missing parts are made
    fresh by :func:`make_shared_parts`. Sensor encoders are copied per filter, since each filter
    trains its own sensor side. Passing ``update``, ``loss`` and ``learned_process_noise=False``
    holds everything but the update rule fixed across a comparison. ``likelihood_contrast``
    (None: the preset's) weighs the contrastive term of learned particle likelihoods.
    """
    check_choice("name", name, LEARNED_FILTERS)
    preset = LEARNED_PRESETS[name]
    loss = check_choice("loss", loss or preset.loss, LOSSES)
    if update is not None and not isinstance(update, UpdateRule):
        raise TypeError(f"update: expected an UpdateRule, got {type(update).__name__}")
    # The fresh parts draw their initial weights before the update rule's (a fixed order).
    fresh_process, fresh_sensors = make_shared_parts(setup)
    update = (
        update
        if update is not None
        else preset_update(preset.update, setup, likelihood=preset.likelihood)
    )
    if loss in MIXTURE_LOSSES and not isinstance(update, ParticleUpdate):
        raise ValueError(
            f"loss: {loss!r} scores a particle set, expected a ParticleUpdate, got "
            f"{type(update).__name__}"
        )
    check_ensemble_loss(name, loss, getattr(update, "ensemble_size", None), setup.state_dim)
    process = process_model if process_model is not None else fresh_process
    encoders = {k: copy.deepcopy(v) for k, v in (sensors or fresh_sensors).items()}
    measurement = {k: enc.measurement for k, enc in encoders.items()}
    own_noise = _own_noise_kind(preset, learned_process_noise)
    if own_noise is not None:
        inputs = setup.state_dim + len(setup.angles) + setup.action_dim
        noise = NoiseModel(
            setup.state_dim,
            kind=own_noise,
            structure="diagonal",
            input_dim=inputs if own_noise == "heteroscedastic" else None,
            min_std=OWN_NOISE_MIN_STD,
        )
        process = WithProcessNoise(process, noise)
    # A particle set's belief is the kernel mixture over its particles: its covariance (which a
    # Gaussian NLL reads and the NEES scores) adds the kernel's, so it stays positive definite
    # when the weights degenerate onto fewer particles than state dimensions.
    kernel = isinstance(update, ParticleUpdate) and loss != "mse"
    bandwidth = MixtureBandwidth(setup.state_dim) if kernel else None
    flt = Filter(process, measurement, update=update, encoders=encoders)
    contrast = preset.likelihood_contrast if likelihood_contrast is None else likelihood_contrast
    if not isinstance(update, ParticleUpdate) or not update.likelihoods:
        contrast = (
            0.0 if likelihood_contrast is None else contrast
        )  # nothing of the preset's to train
    return DifferentiableFilter(
        flt,
        name=name,
        setup=setup,
        loss=loss,
        bandwidth=bandwidth,
        likelihood_contrast=contrast,
    )
