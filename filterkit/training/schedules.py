"""Learning-rate schedules as closed-form factors of the optimiser step."""

from __future__ import annotations

import functools
import math

import torch

from .train_config import TrainConfig


def lr_factor(
    step: int,
    *,
    schedule: str,
    total_steps: int,
    warmup_steps: int = 0,
    min_factor: float = 0.0,
    power: float = 1.0,
) -> float:
    """The multiplier of the base learning rate at optimiser step ``step`` (0-based).

    During warm-up (``step < warmup_steps``) it is ``(step + 1) / warmup_steps``, so the last
    warm-up step reaches the full rate. Afterwards, with progress ``p = (step - warmup_steps) /
    (total_steps - warmup_steps)`` in [0, 1), it is 1 ('constant'),
    ``m + (1 - m) (1 + cos(pi p)) / 2`` ('cosine') or ``m + (1 - m) (1 - p)^power``
    ('polynomial'), with ``m = min_factor``.
    """
    if step < warmup_steps:
        return (step + 1) / warmup_steps
    if schedule == "constant":
        return 1.0
    progress = min(1.0, (step - warmup_steps) / max(1, total_steps - warmup_steps))
    if schedule == "cosine":
        decay = 0.5 * (1.0 + math.cos(math.pi * progress))
    elif schedule == "polynomial":
        decay = (1.0 - progress) ** power
    else:
        raise ValueError(
            f"schedule: expected 'constant', 'cosine' or 'polynomial', got {schedule!r}"
        )
    return min_factor + (1.0 - min_factor) * decay


def make_scheduler(
    optimizer: torch.optim.Optimizer, config: TrainConfig
) -> torch.optim.lr_scheduler.LambdaLR:
    """A ``LambdaLR`` applying :func:`lr_factor` with the options of ``config``.

    A ``functools.partial`` rather than a lambda keeps the scheduler's ``state_dict`` free of
    the schedule's options, so on resume the options come from the current config alone.
    """
    factor = functools.partial(
        lr_factor,
        schedule=config.schedule,
        total_steps=config.max_steps,
        warmup_steps=config.warmup_steps,
        min_factor=config.min_lr_factor,
        power=config.power,
    )
    return torch.optim.lr_scheduler.LambdaLR(optimizer, factor)
