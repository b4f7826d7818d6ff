"""The maximum-likelihood factor of a trained filter's covariances on held-out windows: the one
fit behind :meth:`~filterkit.DifferentiableFilter.calibrate` and the latent filters'
:meth:`~filterkit.amdf.LatentEnsembleFilter.calibrate`."""

from __future__ import annotations

from collections.abc import Callable, Generator

import torch
from torch import Tensor, nn

from ._checks import check_positive_int
from .metrics import nees_or_inf
from .result import FilterResult
from .sequences import Sequences

WindowRun = Callable[[Sequences], tuple[FilterResult, Tensor]]
"""Filters a chunk of windows [n, W, ...]: its result and the truth [n, W - first_step, D] of
the steps it filtered, both in the space the scale applies to."""


def fit_covariance_scale(
    model: nn.Module,
    windows: Sequences,
    run: WindowRun,
    *,
    scale: Tensor,
    first_step: int,
    valid: Tensor | None = None,
    batch_size: int = 32,
) -> float | None:
    """Fit ``scale``, the 0-d buffer by which ``model`` multiplies every covariance it reports,
    on held-out ``windows`` [N, W, ...] and return it: the factor ``s`` of ``N(truth; mean, s P)``
    that maximises their likelihood, the mean NEES over the filtered steps (with ``scale`` at 1)
    divided by the state dimension.

    ``run`` filters ``batch_size`` windows at a time (``model`` in eval mode, no gradient, its
    mode restored after) from step ``first_step`` on (the steps before it are the start the
    filter is given). ``valid`` [N, W] (bool) marks the steps that count, for whole sequences
    padded to the longest (:func:`~filterkit.data.padded_sequences`); None counts every step.
    Steps whose covariance is not positive definite are left out (all of them: 1.0). Returns
    None, the scale left at 1, when the filter reports no covariances. Raises ValueError for an
    empty ``windows`` or a ``valid`` of another shape, before anything changes.
    """
    runs = held_out_runs(model, windows, run, first_step, valid, batch_size)
    total, count, dim = 0.0, 0, 0
    previous = scale.clone()
    scale.fill_(1.0)
    try:
        for result, truth, counted in runs:
            if result.covariances is None:
                return None
            values = nees_or_inf(truth, result.means, result.covariances).double()
            if counted is not None:
                values = values[counted]
            finite = values[torch.isfinite(values)]
            total, count = total + float(finite.sum()), count + finite.numel()
            dim = truth.shape[-1]
    except BaseException:
        scale.copy_(previous)  # an interrupted fit leaves the filter as it was
        raise
    finally:
        runs.close()  # the model's mode restored, also where the loop stopped early
    fitted = total / (count * dim) if count else 1.0
    scale.fill_(fitted)
    return fitted


def held_out_runs(
    model: nn.Module,
    windows: Sequences,
    run: WindowRun,
    first_step: int,
    valid: Tensor | None,
    batch_size: int,
) -> Generator[tuple[FilterResult, Tensor, Tensor | None], None, None]:
    """``run`` over ``windows`` [N, W, ...], ``batch_size`` at a time, with ``model`` in eval
    mode and no gradient (its mode restored when the iterator is exhausted or closed): per
    chunk its result, its truth and the steps that count, ``valid`` [n, W - first_step] of the
    chunk (None: every step). Raises ValueError for an empty ``windows`` or a ``valid`` of
    another shape here, before any run."""
    if windows.batch_size == 0:
        raise ValueError("windows: expected at least one held-out window, got none")
    if valid is not None and (
        valid.dtype != torch.bool or tuple(valid.shape) != (windows.batch_size, windows.steps)
    ):
        raise ValueError(
            f"valid: expected a bool [N, W] = {[windows.batch_size, windows.steps]} mask of "
            f"the windows' steps, got {valid.dtype} of shape {list(valid.shape)}"
        )
    check_positive_int("batch_size", batch_size)

    @torch.no_grad()  # on a generator torch turns gradients off around each step, not the caller's
    def chunks() -> Generator[tuple[FilterResult, Tensor, Tensor | None], None, None]:
        was_training = model.training
        model.eval()
        try:
            for start in range(0, windows.batch_size, batch_size):
                result, truth = run(windows.select(slice(start, start + batch_size)))
                counted = None
                if valid is not None:
                    counted = valid[start : start + batch_size, first_step:].to(truth.device)
                yield result, truth, counted
        finally:
            model.train(was_training)

    return chunks()
