"""Training the state-space learned filters under the protocol: the shared process model's
one-step pre-training (:class:`OneStepObjective`), then every filter over the same parts
(:func:`train_learned_filters`)."""

from __future__ import annotations

import copy
from pathlib import Path

import torch
from torch import Tensor, nn

from .._checks import check_choice
from ..data.fingerprints import sequences_fingerprint
from ..data.normalization import NormalizationStats
from ..differentiable import (
    LEARNED_FILTERS,
    LEARNED_PRESETS,
    DifferentiableFilter,
    LearnedSetup,
    build_learned_filter,
    check_ensemble_loss,
    make_shared_parts,
    preset_ensemble_size,
)
from ..models.base import ProcessModel
from ..sequences import Sequences
from ..training import Trainer
from ..training.losses import gaussian_nll_loss
from .calibration import check_scale_request, settle_scale
from .protocol_config import ProtocolConfig, _train_config, learned_train_config, own_parts_seed
from .summaries import training_record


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
    innovation_references: dict[str, float | None] | None = None,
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
    ``calibration='refit'``); it excludes ``calibration``. ``innovation_references``, given
    with them, sets each filter's reference NIS of covariance matching to its entry (None: not
    matched; see ``cfg.match_innovations``).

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
    _check_learned_request(names, setup, cfg, calibration, covariance_scales, innovation_references)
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
        scaled = settle_scale(
            name,
            model,
            trainer,
            cfg,
            held_out=val if calibration is None else calibration,
            valid=None if calibration is None else calibration_valid,
            covariance_scales=covariance_scales,
            directory=directory,
            innovation_references=innovation_references,
        )
        if records is not None:
            records[name] = {**training_record(trainer), **scaled}
        trained[name] = model
    return trained


def _check_learned_request(
    names: list[str],
    setup: LearnedSetup,
    cfg: ProtocolConfig,
    calibration: Sequences | None,
    covariance_scales: dict[str, float | None] | None,
    innovation_references: dict[str, float | None] | None,
) -> None:
    """Refuse, before any pre-training, what :func:`train_learned_filters` could not finish: a
    filter that cannot be built, or a scale both given and to be fitted, or missing, or
    innovation references without scales."""
    for name in names:
        check_choice("filters", name, LEARNED_FILTERS)
        # Before the pre-training: a filter that cannot be built should not cost its minutes.
        check_ensemble_loss(
            name,
            cfg.loss or LEARNED_PRESETS[name].loss,
            preset_ensemble_size(name, setup),
            setup.state_dim,
        )
    check_scale_request(names, calibration, covariance_scales, innovation_references)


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
