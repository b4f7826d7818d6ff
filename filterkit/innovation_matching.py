"""Covariances matched to the innovations, as classical adaptive Kalman filters match theirs
(covariance matching, Mehra 1970): where a filter's innovations come out larger than on the
held-out data its covariance scale was fitted on, the covariance it reports grows by as much.

At step t of a run the factor is ``max(1, m_t / m_ref)``: ``m_t`` the run's normalised
innovation squared (NIS, ``v^T S^-1 v`` of every observed sensor) per observed dimension over
its steps up to t (what the filter has seen by then, nothing later), ``m_ref`` the same mean on
the held-out windows (:func:`fit_innovation_reference`). A learned sensor is most often wrong on
recordings it was not trained on, and its innovations are where that shows; the factor never
shrinks a covariance, and the estimates do not change.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from .covariance_scaling import WindowRun, held_out_runs
from .result import FilterResult
from .sequences import Sequences

INNOVATION = "innovation/"
INNOVATION_COVARIANCE = "innovation_covariance/"


def innovation_statistics(result: FilterResult) -> tuple[Tensor, Tensor] | None:
    """Per step of ``result``, the NIS summed over the sensors observed there and their
    observation dimensions summed: two float64 tensors [B, T]. A sensor's masked steps
    (``result.masks``) and steps whose innovation covariance cannot be solved count for
    neither. None when the rule reports no innovation covariances (particle filters with
    learned likelihoods, the attention and KalmanNet gains)."""
    sensors = [
        key[len(INNOVATION_COVARIANCE) :]
        for key in result.diagnostics
        if key.startswith(INNOVATION_COVARIANCE)
    ]
    if not sensors:
        return None
    total = torch.zeros(result.means.shape[:2], dtype=torch.float64, device=result.means.device)
    dims = torch.zeros_like(total)
    for name in sensors:
        innovation = result.diagnostics[f"{INNOVATION}{name}"].double()
        covariance = result.diagnostics[f"{INNOVATION_COVARIANCE}{name}"].double()
        solved, info = torch.linalg.solve_ex(covariance, innovation.unsqueeze(-1))
        value = (innovation.unsqueeze(-2) @ solved).squeeze(-1).squeeze(-1)
        counted = (info == 0) & torch.isfinite(value)
        mask = result.masks.get(name)
        if mask is not None:
            counted = counted & mask.to(counted.device)
        total = total + torch.where(counted, value, torch.zeros_like(value))
        dims = dims + counted.double() * innovation.shape[-1]
    return total, dims


def matched_factors(statistics: tuple[Tensor, Tensor], reference: Tensor) -> Tensor:
    """The covariance factor [B, T] of every step, ``max(1, m_t / reference)``, from
    :func:`innovation_statistics` (``m_t`` the NIS per observed dimension over the steps up to
    t; 1 until the first observed step)."""
    total, dims = statistics
    seen = dims.cumsum(1)
    running = total.cumsum(1) / seen.clamp_min(1.0)
    ratio = running / reference.to(running.dtype)
    return torch.where(seen > 0, ratio.clamp_min(1.0), torch.ones_like(ratio))


def fit_innovation_reference(
    model: nn.Module,
    windows: Sequences,
    run: WindowRun,
    *,
    reference: Tensor,
    first_step: int,
    valid: Tensor | None = None,
    batch_size: int = 32,
) -> float | None:
    """Fit ``reference``, the 0-d buffer :func:`matched_factors` divides by, on held-out
    ``windows`` [N, W, ...] and return it: the mean NIS per observed dimension over their
    filtered steps (``valid`` [N, W] marks those that count; None: all), with matching off
    while they run. Returns None, ``reference`` left at 0 (matching off), when the rule reports
    no innovation covariances or none was observed. ``run``, ``first_step`` and
    ``batch_size`` as :func:`~filterkit.covariance_scaling.fit_covariance_scale`."""
    total, count = 0.0, 0.0
    previous = reference.clone()
    runs = held_out_runs(model, windows, run, first_step, valid, batch_size)
    reference.zero_()
    try:
        for result, _, counted in runs:
            statistics = innovation_statistics(result)
            if statistics is None:
                return None
            values, dims = statistics
            if counted is not None:
                values, dims = values[counted], dims[counted]
            total, count = total + float(values.sum()), count + float(dims.sum())
    except BaseException:
        reference.copy_(previous)  # an interrupted fit leaves the filter as it was
        raise
    finally:
        runs.close()
    if count == 0 or total <= 0:
        return None
    reference.fill_(total / count)
    return total / count
