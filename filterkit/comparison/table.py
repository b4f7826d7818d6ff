"""The comparison table: one row per filter, rendered as markdown and JSON."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass


@dataclass
class ComparisonRow:
    """One filter's scores: errors in the state's units, mean NEES against its 95% bounds.

    ``nees_median`` is the median NEES over all steps and ``nees_collapsed`` the number of steps
    whose belief collapsed (see :func:`~filterkit.metrics.nees_summary`): one degenerate step can
    dominate the mean, not the median. With several folds every score is the mean over folds
    (the collapsed steps are summed) and ``*_se`` its standard error.

    On a dataset, ``scores`` holds the errors by the file's state layout
    (:func:`~filterkit.data.layout_errors`, with ``scores_se``), ``reference`` marks the
    reference rows and ``beats_references`` says whether a filter beats both of them (NEES is
    NaN for rows without covariances).
    """

    filter: str
    rmse: float
    mae: float
    nees: float
    nees_low: float
    nees_high: float
    log_likelihood: float | None
    step_ms: float
    rmse_se: float | None = None
    mae_se: float | None = None
    nees_se: float | None = None
    step_ms_se: float | None = None
    nees_median: float | None = None
    nees_collapsed: int = 0
    nees_median_se: float | None = None
    scores: dict[str, float] | None = None
    scores_se: dict[str, float] | None = None
    reference: bool = False
    beats_references: bool | None = None


@dataclass
class Comparison:
    """A whole comparison: the task or dataset, its sizes (B sequences of T ``steps``), the seed and one
    :class:`ComparisonRow` per filter; ``training`` records the learned filters' budgets, if any.
    ``to_dict()`` is what ``--json`` writes.
    """

    task: str
    batch_size: int
    steps: int
    seed: int
    results: list[ComparisonRow]
    folds: int = 1
    training: dict | None = None
    details: dict | None = None
    process_models: dict[str, str] | None = None
    """{filter: the process model it runs over}, shown as a column when given."""

    def to_dict(self) -> dict:
        """A JSON-serialisable dict of every field, the rows as dicts (NaN becomes None)."""
        out = {
            "task": self.task,
            "batch_size": self.batch_size,
            "steps": self.steps,
            "seed": self.seed,
            "folds": self.folds,
            "training": self.training,
            "results": [_finite_or_none(asdict(r)) for r in self.results],
        }
        if self.details is not None:
            out["details"] = self.details
        if self.process_models is not None:
            out["process_models"] = self.process_models
        return out

    def to_markdown(self) -> str:
        """A markdown table; NEES is marked when its mean is outside its 95% consistency interval.

        The NEES column shows the mean and the median over all steps; ``collapsed`` counts the
        steps whose belief collapsed.
        """
        if self.details is not None:
            return self._dataset_markdown()
        folds = f", mean ± s.e. over {self.folds} folds" if self.folds > 1 else ""
        models = self.process_models or {}
        column = ("| process model " if models else "", "|---" if models else "")
        lines = [
            f"Task `{self.task}`: {self.batch_size} test sequences x {self.steps} steps, seed {self.seed}{folds}",
            "",
            f"| filter {column[0]}| RMSE | MAE | NEES mean (95% bounds) | NEES median | collapsed "
            "| log-lik / step | ms / step |",
            f"|---{column[1]}|---:|---:|---:|---:|---:|---:|---:|",
        ]
        for r in self.results:
            flag = "" if r.nees_low <= r.nees <= r.nees_high else " (!)"
            nees = (
                "no covariance"
                if math.isnan(r.nees)
                else f"{_pm(r.nees, r.nees_se, 2)} [{r.nees_low:.2f}, {r.nees_high:.2f}]{flag}"
            )
            ll = "-" if r.log_likelihood is None else f"{r.log_likelihood:.3f}"
            median = "-" if r.nees_median is None else _pm(r.nees_median, r.nees_median_se, 2)
            model = f" | {models.get(r.filter, '-')}" if models else ""
            lines.append(
                f"| {r.filter}{model} | {_pm(r.rmse, r.rmse_se, 4)} | {_pm(r.mae, r.mae_se, 4)} "
                f"| {nees} | {median} | {r.nees_collapsed} | {ll} "
                f"| {_pm(r.step_ms, r.step_ms_se, 3)} |"
            )
        return "\n".join(lines)

    def _dataset_markdown(self) -> str:
        """The dataset table: scores by the state layout, references first, flags."""
        d = self.details or {}
        lengths = d["lengths"]
        folds = (
            f"{self.folds} folds of {'/'.join(map(str, d['test_sequences']))} test sequences, "
            "mean ± s.e. over folds"
            if self.folds > 1
            else f"one train/test split, {d['test_sequences'][0]} test sequences"
        )
        trials = (
            f" (cut from {len(d['recordings'])} recording(s) into trials of "
            f"{d['trial_window']} steps, stride {d['trial_stride']})"
            if d.get("trial_window")
            else ""
        )
        unit = (d["layout"] or {}).get("position_unit")
        keys = [k for k in (self.results[0].scores or {})]
        headers = [_score_header(k, unit) for k in keys]
        lines = [
            f"Dataset `{self.task}`: {d['sequences']} sequences of {min(lengths)}-{max(lengths)} "
            f"steps{trials}; {folds}; scored from step {d['scored_from_step']} in the file's units",
            "",
            "| filter | " + " | ".join(headers) + " | NEES mean (95% bounds) | ms / step |",
            "|---|" + "---:|" * (len(keys) + 2),
        ]
        for r in self.results:
            se = r.scores_se or {}
            cells = [_pm(r.scores[k], se.get(k), 4) for k in keys]  # type: ignore[index]
            nees = (
                "-"
                if math.isnan(r.nees)
                else f"{_pm(r.nees, r.nees_se, 2)} [{r.nees_low:.2f}, {r.nees_high:.2f}]"
            )
            name = f"*{r.filter}* (reference)" if r.reference else r.filter
            if r.beats_references is False:
                name += " (!)"
            ms = "-" if r.reference else _pm(r.step_ms, r.step_ms_se, 3)
            lines.append(f"| {name} | " + " | ".join(cells) + f" | {nees} | {ms} |")
        if any(r.beats_references is False for r in self.results):
            lines += [
                "",
                f"(!) does not beat both references on {_score_header(d['primary_score'], unit)}.",
            ]
        kept = d.get("kept_step_per_fold") or []
        names = [n for n in (kept[0] if kept else {}) if n != "process_model"]
        if names:
            how = d["validation_per_fold"]
            lines += [
                "",
                "Kept (best validated) optimiser step per fold: "
                + "; ".join(f"{n} {'/'.join(str(k.get(n)) for k in kept)}" for n in names)
                + f". Validation: {how[0]['kind']}, "
                + "/".join(str(v["windows"]) for v in how)
                + f" windows of {how[0]['val_window']} steps per fold.",
            ]
            if d.get("calibration") == "refit":
                lines[-1] += (
                    " Covariance scale of each learned filter: the one a second run of it "
                    "fitted on held-out whole sequences (a fifth of the fold's training "
                    "sequences, never trained on), carried to this run, trained on all of them."
                )
            if how[0].get("calibration") is not None:
                lines[-1] += (
                    " Covariance scale fitted on held-out whole sequences (never trained on), "
                    + "/".join(str(len(v["calibration"])) for v in how)
                    + " per fold."
                )
            matched = _innovation_references(d.get("training_per_fold") or [], names)
            if matched:
                lines[-1] += (
                    " Covariances matched to the innovations (reference NIS per observed "
                    "dimension, per fold): " + "; ".join(matched) + "."
                )
        skipped = sorted({i for fold in d["skipped_short_sequences"] for i in fold})
        if skipped:
            lines += [
                "",
                f"Sequences {skipped} are shorter than the training window of "
                f"{d['train_window']} steps: they are tested where they fall in a test fold but "
                "train nothing.",
            ]
        return "\n".join(lines)


def _innovation_references(training: list[dict], names: list[str]) -> list[str]:
    """``'<name> r1/r2/...'`` for each filter of ``names`` whose covariances some fold
    matched to the innovations (its records' ``innovation_reference``)."""
    out = []
    for name in names:
        references = [fold.get(name, {}).get("innovation_reference") for fold in training]
        if any(r is not None for r in references):
            out.append(f"{name} " + "/".join("-" if r is None else f"{r:.3g}" for r in references))
    return out


def _score_header(key: str, unit: str | None) -> str:
    if key == "position_error":
        return f"position error ({unit or 'file units'})"
    if key == "position_error_cm":
        return "position error (cm)"
    if key == "orientation_error_deg":
        return "orientation error (deg)"
    if key in ("rmse", "mae"):
        return f"{key.upper()} (angles and other columns)"
    kind, _, column = key.partition("/")
    return f"{'RMSE' if kind != 'mae' else 'MAE'} {column}" + (
        " (wrapped)" if kind == "angle_rmse" else ""
    )


def _finite_or_none(value):
    """``value`` with NaN floats (in nested dicts and lists) as None: JSON has no NaN."""
    if isinstance(value, float) and math.isnan(value):
        return None
    if isinstance(value, dict):
        return {k: _finite_or_none(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_finite_or_none(v) for v in value]
    return value


def _pm(value: float, error: float | None, digits: int) -> str:
    # An infinite mean over folds has no meaningful standard error (inf - inf is NaN).
    if error is None or not math.isfinite(value):
        return f"{value:.{digits}f}"
    return f"{value:.{digits}f} ± {error:.{digits}f}"
