"""What results files and tables say about the protocol: a training run's record, the
options and budgets the filters were trained with, and the mean and standard error over folds."""

from __future__ import annotations

import math
from dataclasses import asdict

from ..differentiable import LearnedSetup
from ..training import Trainer
from .protocol_config import ProtocolConfig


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
