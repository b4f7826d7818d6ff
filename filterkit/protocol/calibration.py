"""A trained filter's covariance scale, fitted on held-out sequences (or given), and the filter
as evaluated (the evaluation's particle count)."""

from __future__ import annotations

from pathlib import Path

import torch
from torch import Tensor, nn

from ..differentiable import DifferentiableFilter
from ..sequences import Sequences
from ..training import Trainer
from ..training.checkpoint import replace_best_model
from .protocol_config import ProtocolConfig


def calibrate_on(
    model: nn.Module,
    held_out: Sequences,
    cfg: ProtocolConfig,
    *,
    valid: Tensor | None = None,
) -> float | None:
    """Fit the kept model's covariance scale on ``held_out`` windows or sequences [N, T, ...]
    (their ``valid`` [N, T] steps; with the evaluation's particle count; seeded by ``cfg.seed``)
    and return it (``model.calibrate``: :meth:`DifferentiableFilter.calibrate` or a latent
    filter's :meth:`~filterkit.amdf.LatentEnsembleFilter.calibrate`; None for a rule without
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


def check_scale_request(
    names: list[str], calibration: Sequences | None, covariance_scales: dict | None
) -> None:
    """Refuse a scale both given (``covariance_scales``) and to be fitted on ``calibration``
    sequences, or given for some of ``names`` only: before any training."""
    if covariance_scales is None:
        return
    if calibration is not None:
        raise ValueError(
            "covariance_scales: a scale is either given or fitted on calibration sequences, "
            "got both"
        )
    missing = [name for name in names if name not in covariance_scales]
    if missing:
        raise ValueError(f"covariance_scales: expected a scale for {missing}, got none")


def settle_scale(
    name: str,
    model: nn.Module,
    trainer: Trainer,
    cfg: ProtocolConfig,
    *,
    held_out: Sequences | None,
    valid: Tensor | None,
    covariance_scales: dict[str, float | None] | None,
    directory: Path | None,
) -> dict:
    """Give the trained ``model`` its covariance scale: ``covariance_scales[name]`` when that
    is given, else fitted on ``held_out`` (:func:`calibrate_on`); with neither it stays 1.
    A scale is written into the checkpoint's kept model in ``directory`` (the trainer's last
    write predates it: without this a loaded filter would report its covariances unscaled).
    Returns the training record's ``covariance_scale`` and ``calibrated_on`` (None, None when
    nothing was done)."""
    if covariance_scales is not None:
        scale, fitted_on = covariance_scales[name], {"given": True}
        if scale is not None:
            model.covariance_scale.fill_(scale)
    elif held_out is not None:
        scale = calibrate_on(model, held_out, cfg, valid=valid)
        fitted_on = calibration_record(held_out, cfg)
    else:
        return {"covariance_scale": None, "calibrated_on": None}
    if directory is not None and scale is not None and trainer.context.is_main:
        replace_best_model(
            directory, model.state_dict(), record={"covariance_scale": scale, **fitted_on}
        )
    return {"covariance_scale": scale, "calibrated_on": fitted_on}
