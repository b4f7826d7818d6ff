"""Training the latent filters (α-MDF, its ablations, the fusion baselines) under the protocol
from one initialisation, and running one from its first true states."""

from __future__ import annotations

import copy
from dataclasses import replace
from pathlib import Path

import torch
from torch import Tensor, nn

from .._checks import check_choice
from ..data.fingerprints import sequences_fingerprint
from ..sequences import Sequences
from ..training import Trainer
from .calibration import check_scale_request, settle_scale
from .protocol_config import ProtocolConfig, _train_config, own_parts_seed
from .summaries import training_record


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
    calibration: Sequences | None = None,
    calibration_valid: Tensor | None = None,
    covariance_scales: dict[str, float | None] | None = None,
) -> dict[str, nn.Module]:
    """Train latent filters (α-MDF, its ablations and the fusion baselines) from one initialisation.

    ``resume`` continues each from its checkpoint in ``checkpoint_root/<name>``.

    ``config`` is an :class:`~filterkit.amdf.AlphaMDFConfig`. Every filter starts from exact
    copies of the same transformer process model, decoder, auxiliary model and (except the
    fusion baselines, which have their own feature extractors) encoders: the controlled
    comparison, where only the gain or the fusion differs, with the same seed, data and budget. The
    latent pipeline is trained end to end with α-MDF's loss under either protocol (it has no
    state-space process model to pre-train). ``records``, when given, receives a
    :func:`training_record` per name, with the covariance scale.

    After training, each filter's covariance scale is fitted on ``calibration`` [N, T, ...]
    when given (:meth:`~filterkit.amdf.LatentEnsembleFilter.calibrate`; ``calibration_valid``
    [N, T] marks the steps of padded sequences), or set to its entry of ``covariance_scales``
    (which excludes ``calibration``); with neither it stays 1. Unlike the learned filters'
    (:func:`~filterkit.protocol.train_learned_filters`, which fit on the validation windows by
    default), the latent filters' loss has a calibration term of its own, which on a built-in
    task, where validation and test come from the training distribution, calibrates them
    (docs/results.md, "α-MDF learning curves"); on a recording the encoders' error on new
    sequences is larger, and the data comparisons pass what they fit the learned filters' scale
    on.
    """
    from ..amdf import LATENT_FILTERS, make_latent_filter

    for name in names:
        check_choice("filters", name, LATENT_FILTERS)
    check_scale_request(names, calibration, covariance_scales)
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
        scaled = settle_scale(
            name,
            model,
            trainer,
            cfg,
            held_out=calibration,
            valid=calibration_valid,
            covariance_scales=covariance_scales,
            directory=directory,
        )
        if records is not None:
            records[name] = {**training_record(trainer), **scaled}
        trained[name] = model
    return trained


def run_latent_filter(
    model: nn.Module, data: Sequences, *, generator: torch.Generator | None = None
):
    """Filter ``data`` started from its first N true states (lifted by the auxiliary model, as the
    authors' code does); returns the result for steps N.. and the matching truth window
    (:meth:`~filterkit.amdf.LatentEnsembleFilter.run_from_states`)."""
    return model.run_from_states(data, generator=generator)
