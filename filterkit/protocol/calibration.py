"""A trained filter's covariance scale, fitted on held-out sequences, and the filter as
evaluated (the evaluation's particle count)."""

from __future__ import annotations

import torch
from torch import Tensor

from ..differentiable import DifferentiableFilter
from ..sequences import Sequences
from .protocol_config import ProtocolConfig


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
