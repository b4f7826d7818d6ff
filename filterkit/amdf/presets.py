"""The latent filters by name (the names the CLI uses) and their rebuild from ``config()``.

================== ===============================================================
``amdf``           α-MDF: attention gain with the diagonal mask
``amdf-nomask``    the no-mask ablation (every index attends to every index)
``latent-enkf``    the same latent pipeline with the latent ensemble Kalman gain
``feature-fusion`` dEnKF, concatenated features, one Gaussian head
``unimodal-fusion`` dEnKF, product of the per-modality Gaussians
``crossmodal-fusion`` dEnKF, learned β weights over modalities
================== ===============================================================
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from torch import nn

from .._checks import check_choice
from .alpha_mdf import AlphaMDF
from .config import AlphaMDFConfig
from .fusion import FusionEnKF
from .latent import LatentEnsembleFilter
from .transformer import TransformerProcessModel

LATENT_FILTERS = (
    "amdf",
    "amdf-nomask",
    "latent-enkf",
    "feature-fusion",
    "unimodal-fusion",
    "crossmodal-fusion",
)


def make_latent_filter(
    name: str,
    config: AlphaMDFConfig,
    *,
    process_model: TransformerProcessModel | None = None,
    decoder: nn.Module | None = None,
    auxiliary: nn.Module | None = None,
    encoders: Mapping[str, nn.Module] | None = None,
) -> LatentEnsembleFilter:
    """Build the latent filter ``name`` (one of :data:`LATENT_FILTERS`) from ``config``.

    ``name`` sets what distinguishes the variants (``gain``, ``attention['diagonal_mask']``, the
    fusion) on top of ``config``; the shared parts are used as given (not copied).
    """
    check_choice("name", name, LATENT_FILTERS)
    shared = {"process_model": process_model, "decoder": decoder, "auxiliary": auxiliary}
    if name.endswith("-fusion"):
        if encoders:
            raise ValueError(
                "encoders: the fusion baselines build their own feature extractors, expected None"
            )
        return FusionEnKF(config, name[: -len("-fusion")], **shared)
    if name == "latent-enkf":
        config = config.with_options(gain="enkf")
    else:
        config = config.with_options(gain="attention", attention={"diagonal_mask": name == "amdf"})
    return AlphaMDF(config, encoders=encoders, name=name, **shared)


def build(
    data: Mapping[str, Any], *, encoders: Mapping[str, nn.Module] | None = None
) -> LatentEnsembleFilter:
    """Rebuild an (untrained) latent filter from its ``config()``; pass custom encoders again."""
    missing = set(data.get("custom_encoders", [])) - set(encoders or {})
    if missing:
        raise ValueError(
            f"encoders: this model was built with custom encoders for {sorted(missing)}; pass them"
        )
    return make_latent_filter(
        data["name"], AlphaMDFConfig.from_dict(data["config"]), encoders=encoders
    )
