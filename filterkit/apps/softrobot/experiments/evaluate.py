"""Running a trained filter on a fold's test trials and scoring it in the data's units.

Every filter is scored on the same steps: from step N (the latent filters' window) to the end of
each trial. The latent filters start from the first N true states (lifted by their auxiliary
model); the differentiable filters start from the first true state and filter steps 1..; their
first N - 1 estimates are left out of the score.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn

from ....differentiable import DifferentiableFilter
from ....metrics import nees_summary
from ....protocol import mean_and_standard_error, run_latent_filter
from ....result import FilterResult
from ....sequences import Sequences
from .session import ExperimentSession, only_modalities


def run_filter(
    model: nn.Module, data: Sequences, *, window: int, seed: int
) -> tuple[Tensor, FilterResult]:
    """``(estimate [B, T - N, D], result)``: the filter's mean at steps N.. of ``data`` [B, T, ...].

    ``window`` is N. The stochastic layers and the particle resampling draw from torch's global
    generator and from one seeded with ``seed``, both seeded here, so a run is repeatable.
    """
    torch.manual_seed(seed)
    generator = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        if isinstance(model, DifferentiableFilter):
            result, _ = model.run_window(data, generator=generator)
            return result.means[:, window - 1 :], result
        result, _ = run_latent_filter(model, data, generator=generator)
        return result.means, result


def hide(data: Sequences, hidden: Sequence[str]) -> Sequences:
    """``data`` with the modalities ``hidden`` masked out at every step (their values stay, unused)."""
    masks = {m: torch.zeros_like(mask) if m in hidden else mask for m, mask in data.masks.items()}
    return Sequences(
        states=data.states, observations=data.observations, actions=data.actions, masks=masks
    )


def score_on_fold(
    session: ExperimentSession,
    model: nn.Module,
    fold: int,
    *,
    modalities: Sequence[str],
    hidden: Sequence[str] = (),
    raw: Sequences | None = None,
) -> dict[str, float]:
    """The scores of ``model`` on the test trials of ``fold`` (:meth:`ExperimentSession.scores`:
    EE MAE in cm and orientation error in degrees for the arm's pose).

    The model sees ``modalities`` with ``hidden`` ones masked out; ``raw`` replaces the session's
    data (the same trials re-rendered, for concept drift). Seeded with ``seed + fold``.
    """
    window = session.latent_window
    data = hide(only_modalities(session.sequences(fold, "test", raw=raw), modalities), hidden)
    estimate, result = run_filter(model, data, window=window, seed=session.config.seed + fold)
    truth = session.sequences(fold, "test", raw=raw, normalized=False).states[:, window:]
    scores = session.scores(session.states(estimate, fold=fold), session.states(truth))
    return {**scores, **consistency(result, data.states[:, window:])}


def consistency(result: FilterResult, truth: Tensor) -> dict[str, float]:
    """``nees`` (mean) and ``nees_collapsed`` (steps) of ``result``'s last T covariances against
    ``truth`` [B, T, D], both in the filter's own state space (normalised, angles as (sin, cos)):
    the NEES does not change under the affine map to the file's units, and the (sin, cos) pairs
    are what the covariance describes. Empty for a filter that reports no covariances."""
    if result.covariances is None:
        return {}
    steps = truth.shape[1]
    summary = nees_summary(truth, result.means[:, -steps:], result.covariances[:, -steps:])
    return {"nees": summary["mean"], "nees_collapsed": float(summary["collapsed"])}


def over_folds(per_fold: Sequence[dict[str, float]]) -> dict:
    """Mean and standard error over folds of every score: ``{score, score_se, ..., 'per_fold'}``."""
    summary: dict = {}
    for key in per_fold[0]:
        summary[key], summary[f"{key}_se"] = mean_and_standard_error(
            [fold[key] for fold in per_fold]
        )
    summary["per_fold"] = list(per_fold)
    return summary
