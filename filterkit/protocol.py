"""The controlled-comparison protocol for learned filters: same process model, data and budget.

Two ways, chosen by one option (``ProtocolConfig.protocol``):

* ``'frozen-process'`` -- train the shared process model once (one-step Gaussian NLL of
  ``x_t`` given ``x_{t-1}, a_t``, which learns f and Q), freeze it, then train each filter's
  sensor side (encoders, R, likelihoods) with the process model as the very same object.
* ``'end-to-end'`` -- train every filter end to end, each from an exact copy of the same
  initialised process model and sensors, with the same seed, data splits and step budget.
"""

from __future__ import annotations

import copy
import math
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import torch
from torch import Tensor, nn

from ._checks import (
    check_choice,
    check_non_negative_int,
    check_positive_float,
    check_positive_int,
)
from .data.fingerprints import sequences_fingerprint
from .data.normalization import NormalizationStats
from .differentiable import (
    LEARNED_FILTERS,
    LEARNED_PRESETS,
    LOSSES,
    DifferentiableFilter,
    LearnedSetup,
    build_learned_filter,
    check_ensemble_loss,
    make_shared_parts,
    preset_ensemble_size,
)
from .models.base import ProcessModel
from .sequences import Sequences
from .training import TrainConfig, Trainer
from .training.checkpoint import replace_best_model
from .training.losses import gaussian_nll_loss

PROTOCOLS = ("frozen-process", "end-to-end")
DEFAULT_TRAIN_SECONDS = 150.0
"""Each filter's wall-clock budget where :class:`ProtocolConfig` is given no step budget."""
DEFAULT_PRETRAIN_SECONDS = 30.0
"""The process-model pre-training's wall-clock budget where no step budget is given."""
UNBOUNDED_STEPS = 100_000
"""The optimiser-step bound of a wall-clock budget (no ``train_steps``)."""


@dataclass(frozen=True)
class ProtocolConfig:
    """Budget and options shared by every learned filter of one comparison.

    ``train_steps`` and ``train_seconds`` bound each filter's training (whichever ends first).
    A step budget alone (``train_steps=N``, ``train_seconds=None``) has no wall-clock cap, so a
    seeded CPU run repeats bitwise on any machine load; with neither given, training stops after
    :data:`DEFAULT_TRAIN_SECONDS`. ``pretrain_steps`` bounds the process-model pre-training (None:
    ``train_steps``, as for the filters) and ``pretrain_seconds`` caps it, by default only where
    neither step budget is given (then :data:`DEFAULT_PRETRAIN_SECONDS`);
    ``eval_particles`` is the particle count at evaluation (training uses the setup's, smaller).
    ``checkpoint_every`` writes a checkpoint every that many steps as well as at every
    validation (when a checkpoint folder is given), so an interrupted run loses little.
    ``loss``, ``learned_process_noise`` and ``warmup_steps`` (the learning-rate warm-up in
    optimiser steps; the latent filters have none unless it is given) override every filter's
    preset (None keeps each preset's):
    ``loss='mse', learned_process_noise=False, warmup_steps=0`` holds the loss, the process model
    and the schedule fixed, so that the filters of a comparison differ in the update rule only.
    """

    protocol: str = "frozen-process"
    train_seconds: float | None = None
    train_steps: int | None = None
    pretrain_seconds: float | None = None
    batch_size: int = 32
    window: int = 20
    lr: float = 3e-3
    seed: int = 0
    eval_particles: int = 1000
    progress: bool = False
    loss: str | None = None
    learned_process_noise: bool | None = None
    checkpoint_every: int | None = None
    pretrain_steps: int | None = None
    warmup_steps: int | None = None

    @property
    def step_budget(self) -> int:
        """Each filter's optimiser-step bound: ``train_steps``, or :data:`UNBOUNDED_STEPS`."""
        return UNBOUNDED_STEPS if self.train_steps is None else self.train_steps

    @property
    def seconds_cap(self) -> float | None:
        """Each filter's wall-clock cap (None: none): ``train_seconds``, else
        :data:`DEFAULT_TRAIN_SECONDS` where no step budget is given."""
        if self.train_seconds is not None or self.train_steps is not None:
            return self.train_seconds
        return DEFAULT_TRAIN_SECONDS

    @property
    def pretrain_seconds_cap(self) -> float | None:
        """The pre-training's wall-clock cap (None: none): ``pretrain_seconds``, else
        :data:`DEFAULT_PRETRAIN_SECONDS` where neither step budget is given."""
        if self.pretrain_seconds is not None or self.train_steps or self.pretrain_steps:
            return self.pretrain_seconds
        return DEFAULT_PRETRAIN_SECONDS

    def __post_init__(self) -> None:
        check_choice("protocol", self.protocol, PROTOCOLS)
        for name in ("train_steps", "pretrain_steps"):
            if getattr(self, name) is not None:
                check_positive_int(name, getattr(self, name))
        for name in ("train_seconds", "pretrain_seconds"):
            if getattr(self, name) is not None:
                check_positive_float(name, getattr(self, name))
        if self.warmup_steps is not None:
            check_non_negative_int("warmup_steps", self.warmup_steps)
        if self.loss is not None:
            check_choice("loss", self.loss, LOSSES)


class OneStepObjective(nn.Module):
    """Pre-training of a process model: Gaussian NLL of ``x_t`` under ``N(f(x_{t-1}, a_t), Q)``."""

    def __init__(self, process_model: ProcessModel) -> None:
        super().__init__()
        self.process_model = process_model

    def training_loss(
        self, batch: Sequences, *, generator: torch.Generator | None = None
    ) -> Tensor:
        """Mean Gaussian NLL of ``x_t`` under ``N(f(x_{t-1}, a_t), Q)`` over the window's B*(W-1) transitions (a scalar)."""
        dim = batch.states.shape[-1]
        previous = batch.states[:, :-1].reshape(-1, dim)
        target = batch.states[:, 1:].reshape(-1, dim)
        action = (
            None if batch.actions is None else batch.actions[:, 1:].reshape(previous.shape[0], -1)
        )
        mean = self.process_model(previous, action)
        cov = self.process_model.noise_covariance(previous, action).expand(mean.shape[0], dim, dim)
        return gaussian_nll_loss(mean, cov, target)

    def config(self) -> dict:
        """The constructor record for checkpoints: ``{'kind': 'one-step-process'}``."""
        return {"kind": "one-step-process"}


def _train_config(
    cfg: ProtocolConfig,
    *,
    seconds: float | None,
    seed_offset: int,
    steps: int | None = None,
    warmup_steps: int = 0,
) -> TrainConfig:
    return TrainConfig(
        lr=cfg.lr,
        warmup_steps=warmup_steps,
        max_steps=cfg.step_budget if steps is None else steps,
        max_seconds=seconds,
        batch_size=cfg.batch_size,
        window=cfg.window,
        grad_clip=10.0,
        val_every=50,
        # Also at log-spaced steps, so that a longer budget can keep a model at least as good (on
        # validation) as a shorter one: the same seed trains the same first steps.
        val_at=(10, 30, 100, 300),
        patience=20,
        seed=cfg.seed + seed_offset,
        progress=cfg.progress,
        checkpoint_every=cfg.checkpoint_every,
    )


def own_parts_seed(cfg: ProtocolConfig) -> int:
    """The seed every filter's own parts (likelihoods, noise models, gain networks, the fusion
    baselines' feature extractors) are drawn with: the same for every filter, so that a filter's
    result does not depend on which filters are trained beside it or in what order (common
    random numbers, as in a controlled comparison). It was ``seed + 1 + index`` in the filter
    list before 2026-12-24, which made a filter alone and the same filter listed third two
    different draws."""
    return cfg.seed + 1


def learned_train_config(name: str, cfg: ProtocolConfig) -> TrainConfig:
    """The :class:`~filterkit.training.TrainConfig` the learned filter ``name`` trains with: the
    protocol's budget and options, with its preset's learning-rate warm-up unless
    ``cfg.warmup_steps`` overrides it."""
    warmup = cfg.warmup_steps
    if warmup is None:
        warmup = LEARNED_PRESETS[check_choice("name", name, LEARNED_FILTERS)].warmup_steps
    return _train_config(cfg, seconds=cfg.seconds_cap, seed_offset=0, warmup_steps=warmup)


def training_record(trainer: Trainer) -> dict:
    """What a results file says about one training run: optimiser steps, seconds (training and
    validation, summed over resumed sessions), why it stopped and the best validation step."""
    history = trainer.history
    return {
        "steps": trainer.step,
        "seconds": round(history.time[-1], 3) if history.time else 0.0,
        "stopped": history.stopped,
        "best_step": history.best_step,
        "best_val_loss": history.best_val_loss,
    }


def pretrain_process_model(
    process: ProcessModel, train: Sequences, val: Sequences, cfg: ProtocolConfig
) -> dict:
    """Fit the process model (f and Q) by one-step prediction, in place; returns its
    :func:`training_record`."""
    trainer = Trainer(
        OneStepObjective(process),
        _train_config(
            cfg, seconds=cfg.pretrain_seconds_cap, seed_offset=1000, steps=cfg.pretrain_steps
        ),
    )
    trainer.fit(train, val)
    return training_record(trainer)


def train_learned_filters(
    names: list[str],
    setup: LearnedSetup,
    train: Sequences,
    val: Sequences,
    cfg: ProtocolConfig,
    *,
    checkpoint_root: str | Path | None = None,
    dtype: torch.dtype | None = None,
    records: dict | None = None,
    resume: bool = False,
    process_model: ProcessModel | None = None,
    calibration: Sequences | None = None,
    calibration_valid: Tensor | None = None,
    covariance_scales: dict[str, float | None] | None = None,
) -> dict[str, DifferentiableFilter]:
    """Train every learned filter in ``names`` under the protocol; returns them by name.

    After training, each filter's covariance scale is fitted (:func:`calibrate_on`) on
    ``calibration`` [N, T, ...] when given, sequences no filter was trained or validated on, run
    whole from their first true state as a test runs them (``calibration_valid`` [N, T] marks
    their steps when they are padded to the longest); else on the validation windows ``val``.
    Windows of the training sequences measure a smaller error than new sequences show (a
    learned sensor fits its own trials): on a simulated-arm file, 0.53 against 1.1 normalised
    units, a scale four times too small (docs/results.md, issue 23). ``covariance_scales``, when
    given, sets each filter's scale to its entry instead of fitting one (a scale another run of
    the same filter fitted on sequences held out from it; ``compare_dataset``'s
    ``calibration='refit'``); it excludes ``calibration``.

    ``process_model``, when given, is the shared model instead of the learned one: a known or
    deliberately wrong analytic model, used as is (not pre-trained; frozen under
    'frozen-process', copied per filter under 'end-to-end'), so that the filters differ only in
    their gain and sensor side.

    Under 'frozen-process' all filters hold the same process-model object (frozen); under
    'end-to-end' each holds an exact copy of one initialisation. Checkpoints go to
    ``checkpoint_root/<name>`` when given; ``resume`` continues each from its checkpoint there
    (the process-model pre-training is deterministic, so it is repeated). ``records``, when
    given, receives a :func:`training_record` per name (and ``'process_model'`` for the
    pre-training).
    """
    _check_learned_request(names, setup, cfg, calibration, covariance_scales)
    dtype = dtype or train.states.dtype
    process, sensors = _shared_parts(setup, train, val, cfg, dtype, process_model, records)
    trained: dict[str, DifferentiableFilter] = {}
    for name in names:
        torch.manual_seed(own_parts_seed(cfg))
        shared = process if cfg.protocol == "frozen-process" else copy.deepcopy(process)
        model = build_learned_filter(
            name,
            setup,
            process_model=shared,
            sensors=sensors,
            loss=cfg.loss,
            learned_process_noise=cfg.learned_process_noise,
        ).to(dtype)
        directory = None if checkpoint_root is None else Path(checkpoint_root) / name
        trainer = Trainer(
            model,
            learned_train_config(name, cfg),
            checkpoint_dir=directory,
            data_fingerprint=sequences_fingerprint(train),
        )
        trainer.fit(train, val, resume=resume and directory is not None)
        if covariance_scales is None:
            held_out = val if calibration is None else calibration
            valid = None if calibration is None else calibration_valid
            scale = calibrate_on(model, held_out, cfg, valid=valid)
            fitted_on = calibration_record(held_out, cfg)
        else:
            scale, fitted_on = covariance_scales[name], {"given": True}
            if scale is not None:
                model.covariance_scale.fill_(scale)
        if directory is not None and scale is not None and trainer.context.is_main:
            # The trainer's last checkpoint predates the fit: without this, a loaded filter
            # would report its covariances unscaled.
            replace_best_model(
                directory,
                model.state_dict(),
                record={"covariance_scale": scale, **fitted_on},
            )
        if records is not None:
            records[name] = {
                **training_record(trainer),
                "covariance_scale": scale,
                "calibrated_on": fitted_on,
            }
        trained[name] = model
    return trained


def _check_learned_request(
    names: list[str],
    setup: LearnedSetup,
    cfg: ProtocolConfig,
    calibration: Sequences | None,
    covariance_scales: dict[str, float | None] | None,
) -> None:
    """Refuse, before any pre-training, what :func:`train_learned_filters` could not finish: a
    filter that cannot be built, or a scale both given and to be fitted, or missing."""
    for name in names:
        check_choice("filters", name, LEARNED_FILTERS)
        # Before the pre-training: a filter that cannot be built should not cost its minutes.
        check_ensemble_loss(
            name,
            cfg.loss or LEARNED_PRESETS[name].loss,
            preset_ensemble_size(name, setup),
            setup.state_dim,
        )
    if covariance_scales is not None:
        if calibration is not None:
            raise ValueError(
                "covariance_scales: a scale is either given or fitted on calibration "
                "sequences, got both"
            )
        missing = [name for name in names if name not in covariance_scales]
        if missing:
            raise ValueError(f"covariance_scales: expected a scale for {missing}, got none")


def _shared_parts(
    setup: LearnedSetup,
    train: Sequences,
    val: Sequences,
    cfg: ProtocolConfig,
    dtype: torch.dtype,
    process_model: ProcessModel | None,
    records: dict | None,
) -> tuple[ProcessModel, dict]:
    """The process model and sensors every filter of :func:`train_learned_filters` shares, in
    ``dtype``: the given ``process_model`` (frozen under 'frozen-process') or the learned one,
    pre-trained by one-step prediction and frozen under 'frozen-process' (its record in
    ``records['process_model']``). Seeded by ``cfg.seed`` before anything is drawn."""
    torch.manual_seed(cfg.seed)
    process, sensors = make_shared_parts(setup)
    if process_model is not None:
        if not isinstance(process_model, ProcessModel):
            raise TypeError(
                f"process_model: expected a ProcessModel, got {type(process_model).__name__}"
            )
        process = process_model
    process.to(dtype)
    for sensor in sensors.values():
        sensor.to(dtype)
    if cfg.protocol == "frozen-process" and process_model is not None:
        process.requires_grad_(False)
    elif cfg.protocol == "frozen-process":
        # The filters run their process model on normalised states when the setup has state
        # statistics (DifferentiableFilter), so it is fitted on the same normalised data.
        stats = NormalizationStats.from_dict(setup.normalization) if setup.normalization else None
        normalized = (lambda b: b) if stats is None else stats.normalize_sequences
        record = pretrain_process_model(process, normalized(train), normalized(val), cfg)
        if records is not None:
            records["process_model"] = record
        process.requires_grad_(False)
        process.zero_grad(set_to_none=True)  # no stale gradient from the pre-training
    return process, sensors


def calibrate_on(
    model: DifferentiableFilter,
    held_out: Sequences,
    cfg: ProtocolConfig,
    *,
    valid: Tensor | None = None,
) -> float | None:
    """Fit the kept model's covariance scale on ``held_out`` windows or sequences [N, T, ...]
    (their ``valid`` [N, T] steps; with the evaluation's particle count; seeded by ``cfg.seed``)
    and return it (:meth:`DifferentiableFilter.calibrate`; None for a rule without
    covariances)."""
    update = model.filter.update
    count = getattr(update, "num_particles", None)
    if count is not None:
        update.num_particles = cfg.eval_particles
    try:
        generator = torch.Generator().manual_seed(cfg.seed + 2000)
        return model.calibrate(
            held_out, valid=valid, batch_size=cfg.batch_size, generator=generator
        )
    finally:
        if count is not None:
            update.num_particles = count


def calibration_record(held_out: Sequences, cfg: ProtocolConfig) -> dict:
    """What :func:`calibrate_on` fitted the scale on: the held-out windows (or sequences), their
    length and the particle count (the evaluation's; it applies to particle filters only)."""
    return {
        "windows": held_out.batch_size,
        "window_steps": held_out.steps,
        "eval_particles": cfg.eval_particles,
    }


def evaluation_view(model: DifferentiableFilter, cfg: ProtocolConfig) -> DifferentiableFilter:
    """The filter as evaluated: particle filters run ``eval_particles`` particles (the learned
    likelihood does not depend on the count), everything else as trained."""
    update = model.filter.update
    if hasattr(update, "num_particles"):
        update.num_particles = cfg.eval_particles
    return model


def protocol_summary(cfg: ProtocolConfig, setup: LearnedSetup) -> dict:
    """What a results table must say about how the learned filters were trained: the options as
    given and the budgets they resolve to (``budget``: steps and wall-clock caps, None for none)."""
    budget = {
        "steps": cfg.step_budget,
        "seconds_cap": cfg.seconds_cap,
        "pretrain_seconds_cap": cfg.pretrain_seconds_cap,
    }
    return {"protocol": asdict(cfg), "budget": budget, "setup": asdict(setup)}


def mean_and_standard_error(values: list[float]) -> tuple[float, float]:
    """Mean and standard error (sample std / sqrt(k)) over folds; 0 error for a single fold."""
    k = len(values)
    mean = sum(values) / k
    if k < 2:
        return mean, 0.0
    var = sum((v - mean) ** 2 for v in values) / (k - 1)
    return mean, math.sqrt(var / k)


def train_latent_filters(
    names: list[str],
    config,
    train: Sequences,
    val: Sequences,
    cfg: ProtocolConfig,
    *,
    checkpoint_root: str | Path | None = None,
    records: dict | None = None,
    resume: bool = False,
) -> dict[str, nn.Module]:
    """Train latent filters (α-MDF, its ablations and the fusion baselines) from one initialisation.

    ``resume`` continues each from its checkpoint in ``checkpoint_root/<name>``.

    ``config`` is an :class:`~filterkit.amdf.AlphaMDFConfig`. Every filter starts from exact
    copies of the same transformer process model, decoder, auxiliary model and (except the
    fusion baselines, which have their own feature extractors) encoders: the controlled
    comparison, where only the gain or the fusion differs, with the same seed, data and budget. The
    latent pipeline is trained end to end with α-MDF's loss under either protocol (it has no
    state-space process model to pre-train). ``records``, when given, receives a
    :func:`training_record` per name.
    """
    from .amdf import LATENT_FILTERS, make_latent_filter

    for name in names:
        check_choice("filters", name, LATENT_FILTERS)
    torch.manual_seed(cfg.seed)
    reference = make_latent_filter("amdf", config).to(train.states.dtype)
    window = max(cfg.window, config.window + 2)  # the two-step unroll needs N + 2 steps
    trained: dict[str, nn.Module] = {}
    for name in names:
        torch.manual_seed(own_parts_seed(cfg))
        shared = {
            part: copy.deepcopy(getattr(reference, part))
            for part in ("process_model", "decoder", "auxiliary")
        }
        if not name.endswith("-fusion"):  # the fusion baselines build their own feature extractors
            shared["encoders"] = copy.deepcopy(dict(reference.encoders))
        model = make_latent_filter(name, config, **shared).to(train.states.dtype)
        directory = None if checkpoint_root is None else Path(checkpoint_root) / name
        train_cfg = _train_config(
            cfg, seconds=cfg.seconds_cap, seed_offset=0, warmup_steps=cfg.warmup_steps or 0
        )
        trainer = Trainer(
            model,
            replace(train_cfg, window=window),
            checkpoint_dir=directory,
            data_fingerprint=sequences_fingerprint(train),
        )
        trainer.fit(train, val, resume=resume and directory is not None)
        if records is not None:
            records[name] = training_record(trainer)
        trained[name] = model
    return trained


def run_latent_filter(
    model: nn.Module, data: Sequences, *, generator: torch.Generator | None = None
):
    """Filter ``data`` started from its first N true states (lifted by the auxiliary model, as the
    authors' code does); returns the result for steps N.. and the matching truth window."""
    n = model.cfg.window
    rest = data.window(n, data.steps)
    result = model(
        rest.observations,
        actions=rest.actions,
        masks=rest.masks,
        initial_states=data.states[:, :n],
        generator=generator,
    )
    return result, rest
