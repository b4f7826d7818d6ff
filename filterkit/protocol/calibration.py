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
    and return it (``model.calibrate``: :meth:`DifferentiableFilter.calibrate`, matched to the
    innovations with ``cfg.match_innovations``, or a latent filter's
    :meth:`~filterkit.amdf.LatentEnsembleFilter.calibrate`; None for a rule without
    covariances)."""
    update = model.filter.update
    count = getattr(update, "num_particles", None)
    if count is not None:
        update.num_particles = cfg.eval_particles
    try:
        generator = torch.Generator().manual_seed(cfg.seed + 2000)
        matching = {}
        if isinstance(model, DifferentiableFilter):
            matching["match_innovations"] = cfg.match_innovations
        return model.calibrate(
            held_out, valid=valid, batch_size=cfg.batch_size, generator=generator, **matching
        )
    finally:
        if count is not None:
            update.num_particles = count


def calibration_record(held_out: Sequences, cfg: ProtocolConfig) -> dict:
    """What :func:`calibrate_on` fitted the scale on: the held-out windows (or sequences), their
    length, the particle count (the evaluation's; it applies to particle filters only) and
    whether the covariances were to be matched to the innovations."""
    return {
        "windows": held_out.batch_size,
        "window_steps": held_out.steps,
        "eval_particles": cfg.eval_particles,
        "match_innovations": cfg.match_innovations,
    }


def evaluation_view(model: DifferentiableFilter, cfg: ProtocolConfig) -> DifferentiableFilter:
    """The filter as evaluated: particle filters run ``eval_particles`` particles (the learned
    likelihood does not depend on the count), everything else as trained."""
    update = model.filter.update
    if hasattr(update, "num_particles"):
        update.num_particles = cfg.eval_particles
    return model


def innovation_reference(model: nn.Module) -> float | None:
    """The model's fitted :attr:`~filterkit.DifferentiableFilter.innovation_reference` (None:
    its covariances are not matched to the innovations)."""
    reference = getattr(model, "innovation_reference", None)
    return None if reference is None or not reference > 0 else float(reference)


def check_scale_request(
    names: list[str],
    calibration: Sequences | None,
    covariance_scales: dict | None,
    innovation_references: dict | None = None,
) -> None:
    """Refuse a scale both given (``covariance_scales``) and to be fitted on ``calibration``
    sequences, or given for some of ``names`` only, or innovation references given without
    the scales they were fitted with: before any training."""
    if innovation_references is not None and covariance_scales is None:
        raise ValueError(
            "innovation_references: given with the scales they were fitted with, expected "
            "covariance_scales too, got None"
        )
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
    innovation_references: dict[str, float | None] | None = None,
) -> dict:
    """Give the trained ``model`` its covariance scale: ``covariance_scales[name]`` when that
    is given (and its innovation reference, ``innovation_references[name]``, when those are
    given), else fitted on ``held_out`` (:func:`calibrate_on`); with neither it stays 1.
    A scale is written into the checkpoint's kept model in ``directory`` (the trainer's last
    write predates it: without this a loaded filter would report its covariances unscaled).
    Returns the training record's ``covariance_scale``, ``innovation_reference`` (None: not
    matched) and ``calibrated_on`` (all None when nothing was done)."""
    if covariance_scales is not None:
        scale, fitted_on = covariance_scales[name], {"given": True}
        if scale is not None:
            model.covariance_scale.fill_(scale)
        reference = (innovation_references or {}).get(name)
        if reference is not None and hasattr(model, "innovation_reference"):
            model.innovation_reference.fill_(reference)
    elif held_out is not None:
        scale = calibrate_on(model, held_out, cfg, valid=valid)
        fitted_on = calibration_record(held_out, cfg)
    else:
        return {"covariance_scale": None, "innovation_reference": None, "calibrated_on": None}
    reference = innovation_reference(model)
    if directory is not None and scale is not None and trainer.context.is_main:
        replace_best_model(
            directory,
            model.state_dict(),
            record={"covariance_scale": scale, "innovation_reference": reference, **fitted_on},
        )
    return {
        "covariance_scale": scale,
        "innovation_reference": reference,
        "calibrated_on": fitted_on,
    }
