"""The protocol's options (:class:`ProtocolConfig`) and the training configuration each
filter gets from them: the budget, the seeds and the learned filters' warm-up."""

from __future__ import annotations

from dataclasses import dataclass

from .._checks import (
    check_choice,
    check_non_negative_int,
    check_positive_float,
    check_positive_int,
)
from ..differentiable import LEARNED_FILTERS, LEARNED_PRESETS, LOSSES
from ..training import TrainConfig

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
    ``match_innovations`` matches every calibrated learned filter's covariances to its
    innovations (:meth:`~filterkit.DifferentiableFilter.calibrate`); rules without innovation
    covariances (learned likelihoods, the attention and KalmanNet gains) and the latent filters
    keep the scale alone.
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
    match_innovations: bool = False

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
        if not isinstance(self.match_innovations, bool):
            raise ValueError(
                f"match_innovations: expected True or False, got {self.match_innovations!r}"
            )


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
