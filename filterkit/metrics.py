"""Accuracy and consistency metrics for filter outputs, batch first.

Trajectories are [B, T, D] (batch, time, state dimension); covariances are [B, T, D, D].
Quadratic forms go through a Cholesky factor and a triangular solve, never an explicit inverse.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor

from ._checks import (
    check_covariance,
    check_finite,
    check_floating,
    check_positive_int,
    check_same_dtype_device,
    check_tensor,
)


def _check_trajectories(**named: Tensor) -> int:
    """Check that every argument is a [B, T, D] tensor with the same sizes, dtype and device; return D."""
    sizes: dict[str, int] = {}
    for name, value in named.items():
        check_tensor(name, value, ("B", "T", "D"), sizes=sizes)
    (first_name, first), *rest = named.items()
    check_floating(first_name, first)
    for name, value in rest:
        check_same_dtype_device(name, value, first, first_name)
    return sizes["D"]


def _errors(estimate: Tensor, truth: Tensor, dims: Sequence[int] | None) -> Tensor:
    """``estimate - truth`` [B, T, D'] over the selected state components ``dims`` (all if None)."""
    width = _check_trajectories(estimate=estimate, truth=truth)
    if dims is None:
        return estimate - truth
    dims = list(dims)
    if not dims or any(
        isinstance(d, bool) or not isinstance(d, int) or not -width <= d < width for d in dims
    ):
        raise ValueError(
            f"dims: expected a non-empty sequence of state indices in [{-width}, {width}), got {dims!r}"
        )
    return (estimate - truth)[..., dims]


def _reduce(values: Tensor, per_dimension: bool) -> Tensor:
    return values.mean(dim=(0, 1)) if per_dimension else values.mean()


def rmse(
    estimate: Tensor,
    truth: Tensor,
    *,
    dims: Sequence[int] | None = None,
    per_dimension: bool = False,
) -> Tensor:
    """Root-mean-square error of ``estimate`` [B, T, D] against ``truth`` [B, T, D].

    The mean runs over batch, time and the state components ``dims`` (all if None, e.g. ``[0, 1]``
    for positions only), giving a scalar; ``per_dimension=True`` keeps one RMSE per selected
    component, [len(dims)] (or [D]).
    """
    return _reduce(_errors(estimate, truth, dims).square(), per_dimension).sqrt()


def mae(
    estimate: Tensor,
    truth: Tensor,
    *,
    dims: Sequence[int] | None = None,
    per_dimension: bool = False,
) -> Tensor:
    """Mean absolute error of ``estimate`` [B, T, D] against ``truth`` [B, T, D]; options as :func:`rmse`."""
    return _reduce(_errors(estimate, truth, dims).abs(), per_dimension)


def _whiten(
    residual: Tensor, name: str, covariance: Tensor, reference: str
) -> tuple[Tensor, Tensor]:
    """``L^-1 r`` [B, T, D] and ``L`` [B, T, D, D] for ``covariance = L L^T``.

    ``residual`` [B, T, D] is already checked; ``covariance`` (called ``name``) must match it, the
    tensor called ``reference``, in sizes, dtype and device, and be symmetric positive definite.
    """
    check_tensor(name, covariance, tuple(residual.shape) + (residual.shape[-1],))
    check_same_dtype_device(name, covariance, residual, reference)
    check_covariance(name, covariance)
    factor = torch.linalg.cholesky(covariance)
    return torch.linalg.solve_triangular(factor, residual.unsqueeze(-1), upper=False).squeeze(
        -1
    ), factor


def nees(truth: Tensor, mean: Tensor, covariance: Tensor) -> Tensor:
    """Normalised estimation error squared ``e^T P^-1 e`` [B, T], with ``e = truth - mean``.

    ``truth``, ``mean`` [B, T, D]; ``covariance`` [B, T, D, D]. For a consistent filter each value
    is chi-square with D degrees of freedom (mean D).
    """
    _check_trajectories(mean=mean, truth=truth)
    whitened, _ = _whiten(truth - mean, "covariance", covariance, "mean")
    return whitened.square().sum(dim=-1)


def nis(innovation: Tensor, innovation_covariance: Tensor) -> Tensor:
    """Normalised innovation squared ``v^T S^-1 v`` [B, T].

    ``innovation`` [B, T, Dz]; ``innovation_covariance`` [B, T, Dz, Dz]. Chi-square with Dz degrees
    of freedom when the filter is consistent.
    """
    _check_trajectories(innovation=innovation)
    whitened, _ = _whiten(innovation, "innovation_covariance", innovation_covariance, "innovation")
    return whitened.square().sum(dim=-1)


def gaussian_nll(truth: Tensor, mean: Tensor, covariance: Tensor) -> Tensor:
    """Negative log density [B, T] of ``truth`` under ``N(mean, covariance)``.

    ``truth``, ``mean`` [B, T, D]; ``covariance`` [B, T, D, D] (full). Includes the constant
    ``D/2 log(2 pi)`` so values compare with other densities.
    """
    _check_trajectories(mean=mean, truth=truth)
    whitened, factor = _whiten(truth - mean, "covariance", covariance, "mean")
    half_log_det = factor.diagonal(dim1=-2, dim2=-1).log().sum(dim=-1)
    return (
        0.5 * whitened.square().sum(dim=-1)
        + half_log_det
        + 0.5 * truth.shape[-1] * math.log(2.0 * math.pi)
    )


def _check_confidence(confidence: float) -> float:
    if (
        isinstance(confidence, bool)
        or not isinstance(confidence, (int, float))
        or not 0.0 < confidence < 1.0
    ):
        raise ValueError(f"confidence: expected a probability in (0, 1), got {confidence!r}")
    return float(confidence)


def chi2_bounds(dof: int, count: int, *, confidence: float = 0.95) -> tuple[float, float]:
    """Two-sided acceptance interval for the average of ``count`` independent NEES/NIS values.

    Each value is chi-square with ``dof`` degrees of freedom, so their sum is chi-square with
    ``dof * count``; the interval holds that sum's central ``confidence`` mass, divided by
    ``count`` (Bar-Shalom's consistency test). E.g. ``chi2_bounds(2, 1) == (0.0506, 7.378)``.
    """
    check_positive_int("dof", dof)
    check_positive_int("count", count)
    tail = 0.5 * (1.0 - _check_confidence(confidence))
    from scipy.stats import chi2  # imported on use: scipy.stats takes about a second to load

    low, high = chi2.ppf([tail, 1.0 - tail], dof * count) / count
    return float(low), float(high)


def consistency(
    values: Tensor, dof: int, *, confidence: float = 0.95, per_step: bool = False
) -> dict[str, Tensor | float]:
    """Chi-square consistency test of NEES or NIS ``values`` [B, T] with ``dof`` degrees of freedom.

    By default all ``B * T`` values are averaged and treated as independent (exact for the white
    innovations behind NIS, an approximation for NEES along one trajectory). ``per_step=True``
    averages over the batch of independent runs at each step instead, giving [T] results.

    Returns ``mean`` (scalar or [T]), the bounds ``low`` and ``high`` of :func:`chi2_bounds`, and
    ``consistent`` (bool tensor, scalar or [T]) -- whether the mean lies within them.
    """
    check_tensor("values", values, ("B", "T"))
    check_floating("values", values)
    mean = values.mean(dim=0) if per_step else values.mean()
    count = values.shape[0] if per_step else values.numel()
    low, high = chi2_bounds(dof, count, confidence=confidence)
    return {"mean": mean, "low": low, "high": high, "consistent": (mean >= low) & (mean <= high)}


COLLAPSE_PROBABILITY = 1e-6
"""Tail probability beyond which one step's NEES counts as a collapsed belief (see :func:`nees_summary`)."""


def nees_or_inf(truth: Tensor, mean: Tensor, covariance: Tensor) -> Tensor:
    """NEES [B, T] as :func:`nees`, with ``inf`` at the steps whose covariance is not positive definite.

    ``truth``, ``mean`` [B, T, D]; ``covariance`` [B, T, D, D] (finite, any definiteness). A
    singular covariance claims a certainty the filter does not have: infinitely inconsistent at
    that step, without hiding the others behind an error.
    """
    _check_trajectories(mean=mean, truth=truth)
    check_tensor("covariance", covariance, tuple(mean.shape) + (mean.shape[-1],))
    check_same_dtype_device("covariance", covariance, mean, "mean")
    check_finite("covariance", covariance)
    factor, info = torch.linalg.cholesky_ex(covariance)
    singular = info != 0
    # A failed row's factor is partial; the identity keeps its solve finite, the value is replaced.
    eye = torch.eye(mean.shape[-1], dtype=mean.dtype, device=mean.device)
    factor = torch.where(singular[..., None, None], eye, factor)
    whitened = torch.linalg.solve_triangular(
        factor, (truth - mean).unsqueeze(-1), upper=False
    ).squeeze(-1)
    values = whitened.square().sum(dim=-1)
    return values.masked_fill(singular, math.inf)


def nees_summary(
    truth: Tensor,
    mean: Tensor,
    covariance: Tensor,
    *,
    collapse_probability: float = COLLAPSE_PROBABILITY,
) -> dict[str, float | int]:
    """Mean and median NEES over all B*T steps and the number of collapsed steps.

    A step is collapsed where its covariance is not positive definite or its NEES exceeds the
    chi-square (D degrees of freedom) quantile ``1 - collapse_probability`` (27.6 for D = 2 at the
    default 1e-6): a value a consistent filter shows about once in a million steps. The median (the
    lower middle value for an even count) is robust to such steps; the mean is not, which is why
    both are reported. Returns ``mean``,
    ``median``, ``collapsed`` (int), ``steps`` (B*T) and ``threshold``.
    """
    if (
        isinstance(collapse_probability, bool)
        or not isinstance(collapse_probability, (int, float))
        or not 0.0 < collapse_probability < 1.0
    ):
        raise ValueError(
            f"collapse_probability: expected a probability in (0, 1), got {collapse_probability!r}"
        )
    from scipy.stats import chi2  # imported on use: scipy.stats takes about a second to load

    values = nees_or_inf(truth, mean, covariance)
    threshold = float(chi2.isf(collapse_probability, truth.shape[-1]))
    return {
        "mean": float(values.mean()),
        "median": float(values.flatten().median()),
        "collapsed": int((values > threshold).sum()),
        "steps": values.numel(),
        "threshold": threshold,
    }
