"""Scores of one filter's run (RMSE, MAE, NEES and its consistency, the layout's errors) and their aggregates over folds."""

from __future__ import annotations

import math
from dataclasses import replace

from torch import Tensor

from ..metrics import chi2_bounds, mae, nees_summary, rmse
from ..protocol import (
    mean_and_standard_error,
)
from ..result import FilterResult
from ..sequences import Sequences
from .table import ComparisonRow


def score(name: str, result: FilterResult, data: Sequences) -> ComparisonRow:
    """Score one filter's ``result`` against the true states of ``data``.

    RMSE and MAE are in the state's units over all sequences, steps and components; NEES is the
    mean over B*T steps against its 95% chi-square bounds (``inf`` when a covariance is singular),
    with its median and the count of collapsed steps (:func:`~filterkit.metrics.nees_summary`);
    the log-likelihood is per step (None if not finite); ``step_ms`` is the result's time per step.
    """
    low, high = chi2_bounds(data.states.shape[-1], data.batch_size * data.steps)
    consistency = (
        {"mean": math.nan, "median": None, "collapsed": 0}
        if result.covariances is None  # a rule that reports no covariance: no NEES
        else nees_summary(data.states, result.means, result.covariances)
    )
    ll = None
    if result.log_likelihood is not None:
        ll = float(result.log_likelihood.mean()) / data.steps
    return ComparisonRow(
        filter=name,
        rmse=float(rmse(result.means, data.states)),
        mae=float(mae(result.means, data.states)),
        nees=consistency["mean"],
        nees_low=float(low),
        nees_high=float(high),
        nees_median=consistency["median"],
        nees_collapsed=consistency["collapsed"],
        log_likelihood=ll if ll is None or math.isfinite(ll) else None,
        step_ms=1e3 * result.step_time_s,
    )


def aggregate(rows: list[ComparisonRow]) -> ComparisonRow:
    """One row from the same filter's rows over folds: means and standard errors."""
    if len(rows) == 1:
        return rows[0]

    def stat(field: str) -> tuple[float, float]:
        return mean_and_standard_error([getattr(r, field) for r in rows])

    (r_mean, r_se), (m_mean, m_se), (n_mean, n_se), (t_mean, t_se) = map(
        stat, ("rmse", "mae", "nees", "step_ms")
    )
    medians = [r.nees_median for r in rows]
    median, median_se = (None, None) if None in medians else mean_and_standard_error(medians)
    lls = [r.log_likelihood for r in rows]
    return ComparisonRow(
        filter=rows[0].filter,
        rmse=r_mean,
        mae=m_mean,
        nees=n_mean,
        nees_low=rows[0].nees_low,
        nees_high=rows[0].nees_high,
        log_likelihood=None if any(v is None for v in lls) else sum(lls) / len(lls),
        step_ms=t_mean,
        rmse_se=r_se,
        mae_se=m_se,
        nees_se=n_se,
        step_ms_se=t_se,
        nees_median=median,
        nees_collapsed=sum(r.nees_collapsed for r in rows),
        nees_median_se=median_se,
    )


def _primary(scores: dict) -> str:
    for key in ("position_error", "orientation_error_deg", "rmse"):
        if key in scores:
            return key
    raise ValueError("scores: expected a position, orientation or component score, got none")


def _score_dataset_row(
    name: str,
    means: Tensor,
    covariances: Tensor | None,
    truth: Tensor,
    valid: Tensor,
    layout,
    step_ms: float,
) -> ComparisonRow:
    """A row from estimates [B, T, D] (file units) against ``truth`` over the ``valid`` steps;
    angle errors are wrapped in every score, NEES included."""
    from ..data import layout_errors, state_error

    scores = layout_errors(means, truth, valid, layout)
    error = state_error(means, truth, layout)
    count = int(valid.sum())
    dim = truth.shape[-1]
    low, high = chi2_bounds(dim, count)
    nees = median = math.nan
    collapsed = 0
    if covariances is not None:
        # NEES reads truth - mean: the truth nearest the mean modulo 2 pi in angle columns.
        near = means - error if layout.angles else truth
        consistency = nees_summary(
            near[valid].unsqueeze(0), means[valid].unsqueeze(0), covariances[valid].unsqueeze(0)
        )
        nees, median, collapsed = (
            consistency["mean"],
            consistency["median"],
            consistency["collapsed"],
        )
    flat_error = error[valid]
    return ComparisonRow(
        filter=name,
        rmse=float(flat_error.square().mean().sqrt()),
        mae=float(flat_error.abs().mean()),
        nees=nees,
        nees_low=float(low),
        nees_high=float(high),
        log_likelihood=None,
        step_ms=step_ms,
        nees_median=median,
        nees_collapsed=collapsed,
        scores=scores,
    )


def _flag_references(rows: list[ComparisonRow]) -> None:
    """Mark every filter row that does not beat both reference rows on the primary score."""
    references = [r for r in rows if r.reference]
    if not references:
        return
    key = _primary(references[0].scores or {})
    for row in rows:
        if not row.reference and row.scores is not None:
            row.beats_references = all(row.scores[key] < ref.scores[key] for ref in references)


def _summary(row: ComparisonRow, record: dict | None) -> str:
    key = _primary(row.scores or {})
    trained = "" if record is None else f" after {record['steps']} steps, {record['seconds']:.1f} s"
    return f"{key} {row.scores[key]:.4g}{trained}"


def aggregate_dataset(rows: list[ComparisonRow]) -> ComparisonRow:
    """:func:`aggregate` plus the layout scores (means and standard errors over folds)."""
    row = aggregate(rows)
    row = replace(row, reference=rows[0].reference)
    if rows[0].scores is not None:
        keys = rows[0].scores
        pairs = {k: mean_and_standard_error([r.scores[k] for r in rows]) for k in keys}
        row.scores = {k: v[0] for k, v in pairs.items()}
        row.scores_se = {k: v[1] for k, v in pairs.items()} if len(rows) > 1 else None
    return row
