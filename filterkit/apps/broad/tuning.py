"""Tuning the quaternion filters' noise parameters on training trials: a batched pattern search."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict

import torch
from torch import Tensor

from .imu_models import NoiseParameters
from .orientation_filters import make_quaternion_filter

__all__ = ["evaluate_candidates", "tune_noise"]


# --------------------------------------------------------------------------------------------
# Tuning


def _repeat_params(
    candidates: list[dict[str, float]], trials: int, like: Tensor
) -> NoiseParameters:
    """Candidate-major per-row parameters: row ``c * trials + j`` is candidate c on trial j."""
    values = {}
    for name in NoiseParameters.names():
        column = torch.tensor([c[name] for c in candidates], dtype=like.dtype, device=like.device)
        values[name] = column.repeat_interleave(trials)
    return NoiseParameters(**values)


def evaluate_candidates(
    kind: str,
    sequences,
    candidates: list[dict[str, float]],
    *,
    with_bias: bool = True,
    heading_only: bool = True,
) -> Tensor:
    """Total RMSE (deg) [C, B] of every candidate parameter set on every sequence, in one batched run."""
    from .metric import broad_errors

    batch = sequences.batch_size
    reps = len(candidates)
    params = _repeat_params(candidates, batch, sequences.actions)
    filt = make_quaternion_filter(
        kind, sequences.rate_hz, params, with_bias=with_bias, heading_only=heading_only
    )

    def tile(x: Tensor) -> Tensor:
        return x.repeat(reps, *([1] * (x.dim() - 1)))

    with torch.no_grad():
        result = filt(
            {k: tile(v) for k, v in sequences.observations.items()},
            actions=tile(sequences.actions),
            masks={k: tile(v) for k, v in sequences.masks.items()},
            keep_covariances=False,
        )
        errors = broad_errors(
            result.means, tile(sequences.states), tile(sequences.movement), tile(sequences.valid)
        )
    return errors.total.reshape(reps, batch)


def tune_noise(
    kind: str,
    sequences,
    *,
    start: NoiseParameters | None = None,
    steps: Sequence[float] = (1.0, 0.5, 0.25),
    rounds_per_step: int = 2,
    moves: Sequence[int] = (-1, 1),
    tune: Sequence[str] | None = None,
    with_bias: bool = True,
    heading_only: bool = True,
    verbose: bool = False,
) -> tuple[NoiseParameters, list[dict]]:
    """Batched coordinate (pattern) search over the log noise parameters on *training* sequences.

    Procedure: objective = mean over the training trials of the BROAD total RMSE (deg). Each round
    evaluates, in one batched filter run, the current point, every tuned parameter moved alone by
    ``moves x s`` in natural-log space (default ``±s``), and the point that combines the improving single moves
    of the previous round. The best point evaluated so far becomes the next current point. The step
    ``s`` runs through ``steps``, ``rounds_per_step`` rounds each. Returns the best parameters and
    the history (one entry per round).
    """
    names = (
        tuple(tune)
        if tune is not None
        else tuple(n for n in NoiseParameters.names() if with_bias or n != "bias_noise")
    )
    current = {k: float(v) for k, v in asdict(start or NoiseParameters()).items()}
    history: list[dict] = []
    best_score, best_point = math.inf, dict(current)
    combined: dict[str, float] | None = None
    for s in steps:
        for _ in range(rounds_per_step):
            candidates = [dict(current)]
            for name in names:
                for move in moves:
                    c = dict(current)
                    c[name] = current[name] * math.exp(move * s)
                    candidates.append(c)
            if combined is not None and combined != current:
                candidates.append(combined)
            scores = evaluate_candidates(
                kind, sequences, candidates, with_bias=with_bias, heading_only=heading_only
            )
            mean = torch.nan_to_num(scores.mean(dim=1), nan=math.inf)
            centre = float(mean[0])
            index = int(mean.argmin())
            if float(mean[index]) < best_score:
                best_score, best_point = float(mean[index]), dict(candidates[index])
            combined = dict(current)
            for i, name in enumerate(names):
                width = len(moves)
                block = mean[1 + width * i : 1 + width * (i + 1)]
                j = int(block.argmin())
                if float(block[j]) < centre:
                    combined[name] = candidates[1 + width * i + j][name]
            history.append(
                {
                    "step": s,
                    "centre": centre,
                    "best": best_score,
                    "point": dict(best_point),
                    "evaluated": len(candidates),
                }
            )
            if verbose:
                shown = {k: round(v, 5) for k, v in best_point.items()}
                print(
                    f"[tune {kind}] step {s:.2f}: centre {centre:.3f} deg, best {best_score:.3f} deg {shown}",
                    flush=True,
                )
            current = dict(best_point)
    return NoiseParameters(**best_point), history
