"""Controlled comparisons: the same task, data and models; only the update rule changes."""

from __future__ import annotations

import copy
import math
import time
from dataclasses import asdict, dataclass, replace

import torch
from torch import Tensor

from .amdf import LATENT_FILTERS, AlphaMDFConfig
from .differentiable import LEARNED_FILTERS, LearnedSetup
from .filter import Filter
from .metrics import chi2_bounds, mae, nees_summary, rmse
from .prediction import LinearizedPrediction, UnscentedPrediction
from .protocol import (
    ProtocolConfig,
    evaluation_view,
    mean_and_standard_error,
    protocol_summary,
    run_latent_filter,
    train_latent_filters,
    train_learned_filters,
)
from .registry import FILTERS, FilterOptions, make_filter
from .result import FilterResult
from .sequences import Sequences
from .smoothing import smooth as smooth_trajectory
from .tasks import get_task
from .tasks.base import Task

ALL_FILTER_NAMES = (*FILTERS, *LEARNED_FILTERS, *LATENT_FILTERS)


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
        skipped = sorted({i for fold in d["skipped_short_sequences"] for i in fold})
        if skipped:
            lines += [
                "",
                f"Sequences {skipped} are shorter than the training window of "
                f"{d['train_window']} steps: they are tested where they fall in a test fold but "
                "train nothing.",
            ]
        return "\n".join(lines)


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


def run_filter(name: str, task: Task, data: Sequences, options: FilterOptions) -> FilterResult:
    """Run the named classical filter on ``data``; sampling filters get a generator seeded by ``options.seed``."""
    return _run(make_filter(name, task, options), name, task.initial, data, options.seed)


def _run(flt, name: str, initial, data: Sequences, seed: int) -> FilterResult:
    generator = torch.Generator(device=data.states.device).manual_seed(seed)
    with torch.no_grad():
        return flt(
            data.observations,
            initial=initial,
            actions=data.actions,
            masks=data.masks,
            generator=generator,
        )


def _has_gaussian_smoother(flt) -> bool:
    """Whether ``flt`` is a torch filter with a linearised or unscented prediction (an RTS form)."""
    return isinstance(flt, Filter) and isinstance(
        flt.prediction, (LinearizedPrediction, UnscentedPrediction)
    )


def _smoothed(flt: Filter, result: FilterResult, data: Sequences) -> FilterResult:
    """``result`` smoothed by the filter's RTS form; its time per step adds the smoothing."""
    start = time.perf_counter()
    with torch.no_grad():
        smoothed = smooth_trajectory(flt, result, actions=data.actions)
    extra = (time.perf_counter() - start) / max(data.steps, 1)
    return FilterResult(
        means=smoothed.means,
        covariances=smoothed.covariances,
        step_time_s=result.step_time_s + extra,
        masks=result.masks,
    )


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


NONLINEAR_INITIAL_ERROR_STD = 0.5
"""Std of the offset of a training window's initial mean from the truth on nonlinear tasks."""


def learned_setup_for(task: Task, **overrides) -> LearnedSetup:
    """The learned filters' setup for a built-in task: the learner knows the state, the sensors
    and the model class (affine for linear tasks, a residual MLP otherwise), not the parameters.

    On nonlinear tasks the process model also knows which state components are angles (its
    networks read their sine and cosine, so a pendulum that swings over the top stays in what
    was learned), and training windows start ``NONLINEAR_INITIAL_ERROR_STD`` off the truth, so
    that the sensor side learns to pull a wrong estimate back as it must from the prior at test time.
    """
    linear = task.is_linear
    options = dict(
        state_dim=task.state_dim,
        modalities={name: s.obs_dim for name, s in task.sensors.items()},
        action_dim=task.action_dim,
        architecture="linear" if linear else "residual",
        encoder_hidden=() if linear else (64,),
        measurement_hidden=() if linear else (64,),
        angles=() if linear else task.angles,
        initial_error_std=0.0 if linear else NONLINEAR_INITIAL_ERROR_STD,
    )
    options.update(overrides)
    return LearnedSetup(**options)


def latent_config_for(task: Task) -> AlphaMDFConfig:
    """α-MDF's CPU preset for a built-in task: its state, its (vector) sensors and actions, and
    which state and observation columns are angles (read as (sin, cos) pairs)."""
    return AlphaMDFConfig.cpu(
        task.state_dim, {name: s.obs_dim for name, s in task.sensors.items()}, task.action_dim
    ).with_options(state_angles=task.angles, observation_angles=task.observation_angles)


def compare(
    task: str | Task,
    filters: list[str],
    *,
    batch_size: int = 32,
    steps: int = 200,
    seed: int = 0,
    options: FilterOptions | None = None,
    folds: int = 1,
    protocol: ProtocolConfig | None = None,
    train_sequences: int = 256,
    train_steps: int = 100,
    progress=None,
    smooth: bool = False,
) -> tuple[Comparison, Sequences, dict[str, FilterResult]]:
    """Simulate test sequences of ``task`` and run every filter on the same data.

    ``smooth`` adds, after every torch Gaussian filter (kf, ekf, ukf), a row ``<name>-rts``: its
    trajectory smoothed by the matching RTS smoother (:func:`filterkit.smooth`; the offline
    estimate, scored on the same data, its time per step including the filtering).

    Learned filters (:data:`~filterkit.differentiable.LEARNED_FILTERS`) are first trained under
    ``protocol`` on ``train_sequences`` simulated sequences of ``train_steps`` steps (validation:
    a tenth of that). With ``folds`` > 1 each fold is an independent draw of training and test
    data (seeds ``seed + fold``), and scores are mean ± standard error over folds;
    ``training['per_fold']`` records the optimiser steps and seconds each filter trained;
    ``progress`` (e.g. ``print``) is called with a line per fold's training and per filter.
    Returns the table, and the test data and outputs of the last fold (for plots).
    """
    task = get_task(task) if isinstance(task, str) else task
    options = options or FilterOptions(seed=seed)
    unknown = [f for f in filters if f not in ALL_FILTER_NAMES]
    if unknown:
        raise ValueError(
            f"filters: expected names among {', '.join(ALL_FILTER_NAMES)}, got {unknown}"
        )
    learned = [f for f in filters if f in LEARNED_FILTERS]
    latent = [f for f in filters if f in LATENT_FILTERS]
    protocol = protocol or ProtocolConfig(seed=seed)
    per_filter: dict[str, list[ComparisonRow]] = {name: [] for name in filters}
    smoothed_names: dict[str, str] = {}
    records_per_fold: list[dict] = []
    for fold in range(folds):
        fold_seed = seed + fold
        records: dict[str, dict] = {}
        records_per_fold.append(records)
        data = task.sample(batch_size, steps, seed=fold_seed)
        models: dict = {}
        latent_models: dict = {}
        if learned or latent:
            train = task.sample(train_sequences, train_steps, seed=10_000 + 2 * fold_seed)
            val = task.sample(
                max(train_sequences // 10, 2), train_steps, seed=10_001 + 2 * fold_seed
            )
            fold_protocol = replace(protocol, seed=protocol.seed + fold)
        say = progress or (lambda line: None)
        label = f"fold {fold + 1}/{folds}"
        if learned or latent:
            say(f"{label}: training {', '.join(learned + latent)} on {train_sequences} sequences")
        if learned:
            trained = train_learned_filters(
                learned, learned_setup_for(task), train, val, fold_protocol, records=records
            )
            models = {
                name: evaluation_view(model, fold_protocol) for name, model in trained.items()
            }
        if latent:
            latent_models = train_latent_filters(
                latent, latent_config_for(task), train, val, fold_protocol, records=records
            )
        outputs = {}
        for name in filters:
            if name in latent_models:
                with torch.no_grad():
                    outputs[name], truth = run_latent_filter(
                        latent_models[name], data, generator=torch.Generator().manual_seed(seed)
                    )
                per_filter[name].append(score(name, outputs[name], truth))
                say(f"{label}: {name} rmse {per_filter[name][-1].rmse:.4g}")
                continue
            flt = (
                models[name]
                if name in models
                else make_filter(name, task, replace(options, seed=options.seed + fold))
            )
            outputs[name] = _run(flt, name, task.initial, data, options.seed + fold)
            per_filter[name].append(score(name, outputs[name], data))
            say(f"{label}: {name} rmse {per_filter[name][-1].rmse:.4g}")
            if smooth and _has_gaussian_smoother(flt):
                rts = smoothed_names.setdefault(name, f"{name}-rts")
                outputs[rts] = _smoothed(flt, outputs[name], data)
                per_filter.setdefault(rts, []).append(score(rts, outputs[rts], data))
    names = [n for name in filters for n in (name, smoothed_names.get(name)) if n is not None]
    rows = [aggregate(per_filter[name]) for name in names]
    training = None
    if learned or latent:
        # Steps and seconds each filter trained, per fold: what a step budget makes repeatable.
        training = {
            **protocol_summary(protocol, learned_setup_for(task)),
            "per_fold": records_per_fold,
        }
    return (
        Comparison(task.name, batch_size, steps, seed, rows, folds=folds, training=training),
        data,
        outputs,
    )


def compare_over_wrong_model(
    task: Task,
    wrong: Task,
    learned: list[str],
    *,
    protocol: ProtocolConfig,
    batch_size: int = 32,
    steps: int = 200,
    seed: int = 0,
    train_sequences: int = 256,
    train_steps: int = 100,
    true_label: str = "true",
    wrong_label: str = "wrong",
) -> tuple[Comparison, Sequences, dict[str, FilterResult]]:
    """The gain swap over one wrong model: data from ``task``; rows ``ekf`` (``task``'s own
    models: the reference), ``ekf-wrong`` (the EKF over ``wrong``'s process model and
    ``task``'s sensors) and every learned filter of ``learned``, trained under ``protocol``
    (:func:`~filterkit.protocol.train_learned_filters`) over ``wrong``'s process model, one
    object shared by all of them, so that only the gain and the learned sensor side differ.

    The table's process-model column says which model each row runs over (``true_label`` or
    ``wrong_label``). Returns the table, the test data and every row's output (for plots).
    """
    for name in learned:
        if name not in LEARNED_FILTERS:
            raise ValueError(
                f"learned: expected names among {', '.join(LEARNED_FILTERS)}, got {name!r}"
            )
    if wrong.state_dim != task.state_dim or wrong.action_dim != task.action_dim:
        raise ValueError(
            f"wrong: expected the state and action dimensions of task {task.name!r} "
            f"({task.state_dim}, {task.action_dim}), got ({wrong.state_dim}, {wrong.action_dim})"
        )
    data = task.sample(batch_size, steps, seed=seed)
    train = task.sample(train_sequences, train_steps, seed=10_000 + 2 * seed)
    val = task.sample(max(train_sequences // 10, 2), train_steps, seed=10_001 + 2 * seed)
    mixed = Task(
        name=task.name,
        process_model=wrong.process_model,
        sensors=task.sensors,
        initial=task.initial,
        dt=task.dt,
        state_names=task.state_names,
        angles=task.angles,
    )
    filters = {"ekf": make_filter("ekf", task), "ekf-wrong": make_filter("ekf", mixed)}
    models = {"ekf": true_label, "ekf-wrong": wrong_label}
    records: dict[str, dict] = {}
    if learned:
        trained = train_learned_filters(
            learned,
            learned_setup_for(task),
            train,
            val,
            protocol,
            records=records,
            process_model=copy.deepcopy(wrong.process_model),
        )
        for name, model in trained.items():
            filters[name] = evaluation_view(model, protocol)
            models[name] = wrong_label
    outputs = {name: _run(flt, name, task.initial, data, seed) for name, flt in filters.items()}
    rows = [score(name, out, data) for name, out in outputs.items()]
    training = (
        {**protocol_summary(protocol, learned_setup_for(task)), "per_fold": [records]}
        if learned
        else None
    )
    table = Comparison(
        task.name, batch_size, steps, seed, rows, training=training, process_models=models
    )
    return table, data, outputs


def dataset_sequences(
    path: str, *, modalities: list[str] | None = None, dtype: torch.dtype = torch.float32
) -> Sequences:
    """A dataset file (docs/data-format.md) of equal-length sequences as one batch.

    Sequences of unequal length are refused (nothing is cropped): use
    :func:`~filterkit.data.padded_sequences` or :func:`~filterkit.data.window_batch`, or
    :func:`compare_dataset`, which handles them.
    """
    from .data import load_dataset

    return load_dataset(path).to_sequences(modalities=modalities, dtype=dtype)


DATASET_FILTERS = (*LEARNED_FILTERS, *LATENT_FILTERS)
"""The filters that run on a dataset file: their models are learned from it."""

REFERENCES = ("hold-start", "mean-train-state")
"""The reference rows of every dataset comparison: the first true state held for the whole
sequence, and the mean state of the training split."""

TRAIN_WINDOW_STRIDE_DIVISOR = 4
"""Training windows start every ``window // 4`` steps (validation windows do not overlap)."""

MIN_VALIDATION_WINDOWS = 16
"""Model selection needs at least this many non-overlapping validation windows: with fewer held-out
sequences (a 20-trial file leaves one or two), validation is an inner split by windows of the
training sequences (:func:`~filterkit.data.window_split`) instead."""

VALIDATION_WINDOW_FRACTION = 0.2
"""The fraction of the training side's blocks held out by the inner split by windows."""

VALIDATION_WINDOW_FACTOR = 2
"""Validation windows are this many training windows long (at most the longest sequence): the
test runs whole sequences, and a filter's error and spread settle only after its first steps from
the true start, so the kept step and the covariance scale are chosen on the longer horizon."""

DATASET_INITIAL_STD = 0.3
"""Initial belief std on a dataset, in normalised state units (a third of each component's spread
in the training data): a particle set started at 0.1 stayed too narrow to hold the truth along a
90-step trial (dPF-M-lrn on a simulated-arm fold: 8.54 cm at 0.1, 5.92 cm at 0.3; docs/results.md)."""

HOLDOUT_FOLDS = 5
"""``folds=1`` is a train/test split: the first fold of a 5-fold split (a fifth of the sequences
for testing)."""


@dataclass
class DatasetSplit:
    """The sequences of one fold: training (fit), validation and test indices into the dataset."""

    fit: list[int]
    val: list[int]
    test: list[int]


def dataset_splits(num_sequences: int, folds: int, *, seed: int) -> list[DatasetSplit]:
    """Folds by whole sequence: ``folds`` >= 2 gives k-fold cross-validation (every sequence is
    tested once), ``folds=1`` one train/test split (:data:`HOLDOUT_FOLDS`); a tenth of each
    training side (at least one sequence) is held out for validation."""
    from .data import kfold_splits, train_val_split

    if isinstance(folds, bool) or not isinstance(folds, int) or folds < 1:
        raise ValueError(f"folds: expected a positive integer, got {folds!r}")
    if folds > num_sequences:
        raise ValueError(
            f"folds: expected at most the number of sequences ({num_sequences}), got {folds}"
        )
    if num_sequences < 3:
        raise ValueError(
            f"dataset: expected at least 3 sequences (training, validation and test), got "
            f"{num_sequences}; cut a long recording into trials (trial_window, --trial-window)"
        )
    pairs = (
        kfold_splits(num_sequences, min(HOLDOUT_FOLDS, num_sequences), seed=seed)[:1]
        if folds == 1
        else kfold_splits(num_sequences, folds, seed=seed)
    )
    out = []
    for fold, (train_idx, test_idx) in enumerate(pairs):
        fit, val = train_val_split(train_idx, 0.1, seed=seed + fold)
        out.append(DatasetSplit(fit, val, test_idx))
    return out


def validation_windows(
    dataset,
    split: DatasetSplit,
    window: int,
    *,
    seed: int,
    modalities: list[str],
    dtype: torch.dtype,
) -> tuple:
    """Training and validation windows of one fold, and a record of how they were made.

    Validation windows are ``val_window = min(VALIDATION_WINDOW_FACTOR * window, longest
    sequence)`` steps long. With at least :data:`MIN_VALIDATION_WINDOWS` non-overlapping ones in
    the held-out validation sequences (``split.val``), validation is every such window of those
    sequences a quarter of it apart; with fewer, the fit and validation sequences together are
    split by windows (:func:`~filterkit.data.window_split`, :data:`VALIDATION_WINDOW_FRACTION` of
    the blocks), so that one or two held-out trials cannot decide which step is kept. Training
    windows start every ``window // 4`` steps either way. Returns ``(fit, val, record)`` with
    ``record`` = ``kind`` ('held-out sequences' or 'windows of the training sequences'),
    ``windows`` (validation windows), ``val_window``, ``fit_windows`` and ``sequences`` (those
    the validation windows come from).
    """
    from .data import window_batch, window_split

    stride = max(1, window // TRAIN_WINDOW_STRIDE_DIVISOR)
    val_window = max(window, min(VALIDATION_WINDOW_FACTOR * window, max(dataset.lengths)))
    blocks = sum(dataset.records[i].steps // val_window for i in split.val)
    if blocks >= MIN_VALIDATION_WINDOWS:
        fit = window_batch(
            dataset, split.fit, window, stride=stride, modalities=modalities, dtype=dtype
        )
        val = window_batch(
            dataset,
            split.val,
            val_window,
            stride=max(1, val_window // TRAIN_WINDOW_STRIDE_DIVISOR),
            modalities=modalities,
            dtype=dtype,
        )
        kind, sources = "held-out sequences", list(split.val)
    else:
        sources = sorted(split.fit + split.val)
        fit, val = window_split(
            dataset,
            sources,
            window,
            stride=stride,
            val_fraction=VALIDATION_WINDOW_FRACTION,
            seed=seed,
            val_window=val_window,
            modalities=modalities,
            dtype=dtype,
        )
        kind = "windows of the training sequences"
    record = {
        "kind": kind,
        "windows": val.data.batch_size,
        "val_window": val_window,
        "fit_windows": fit.data.batch_size,
        "sequences": sources,
    }
    return fit, val, record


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
    from .data import layout_errors, state_error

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


def compare_dataset(
    path,
    filters: list[str],
    *,
    modalities: list[str] | None = None,
    folds: int = 5,
    seed: int = 0,
    protocol: ProtocolConfig | None = None,
    ensemble_size: int | None = None,
    particles: int | None = None,
    trial_window: int | None = None,
    trial_stride: int | None = None,
    progress=None,
    dtype: torch.dtype = torch.float32,
) -> Comparison:
    """Cross-validated comparison of learned and latent filters on a dataset file, by sequence.

    ``path`` is a file in filterkit's format (or a loaded :class:`~filterkit.data.Dataset`);
    ``trial_window`` / ``trial_stride`` first cut every recording into trials
    (:func:`~filterkit.data.cut_trials`). Folds: see :func:`dataset_splits`. In each fold,
    states, actions and observations are normalised with the training split's statistics (saved
    in each learned filter's setup; the latent filters see normalised data too), every declared
    angle is filtered as its (sin, cos) pair (:class:`~filterkit.data.AngleEmbedding`: the loss
    and the scores wrap it; ``details['filtered_state']`` names the columns), every filter
    is trained under ``protocol`` on windows of the training sequences (a sequence shorter than
    the window trains nothing and is reported in ``details``) and run on the whole test
    sequences, padded to the longest and scored on their own steps only, from their first true
    state. Model selection and the covariance scale of each learned filter use validation
    windows two training windows long, from held-out sequences or, when those are too few, an
    inner split by windows of the training sequences (:func:`validation_windows`;
    ``details['validation_per_fold']`` says which, ``details['kept_step_per_fold']`` the step
    each fold kept). Scores are in the file's units, by the state layout the file declares
    (:func:`~filterkit.data.layout_errors`), from step 1 (step N of the latent window when a
    latent filter takes part, for every row alike). Two reference rows (:data:`REFERENCES`) come
    first; a filter that does not beat both on the primary score (position error, else
    orientation error, else RMSE) is flagged. ``ensemble_size`` sets the ensemble of dEnKF,
    dattn and the latent filters, ``particles`` the particle filters' count at evaluation.
    ``progress`` is called with one line per filter and fold (e.g. ``print``).
    """
    from .data import (
        AngleEmbedding,
        Dataset,
        NormalizationStats,
        StateLayout,
        cut_trials,
        load_dataset,
        padded_sequences,
    )
    from .data.layout import select_modalities

    unknown = [f for f in filters if f not in DATASET_FILTERS]
    if unknown:
        classical = [f for f in unknown if f in FILTERS]
        why = (
            f"{classical} need the analytic model of a built-in task (use --task); "
            if classical
            else ""
        )
        raise ValueError(
            f"filters: on a dataset the filters' models are learned from it; {why}expected "
            f"names among {', '.join(DATASET_FILTERS)}, got {unknown}"
        )
    if not filters:
        raise ValueError("filters: expected at least one filter name, got none")
    say = progress or (lambda line: None)
    dataset = path if isinstance(path, Dataset) else load_dataset(path)
    recordings = dataset.lengths
    if trial_window is not None:
        dataset = cut_trials(dataset, trial_window, stride=trial_stride)
    elif trial_stride is not None:
        raise ValueError("trial_stride: expected it together with trial_window, got no window")
    layout = StateLayout.from_metadata(dataset.metadata)
    # The filters see every declared angle as (sin, cos); estimates come back as angles.
    embedding = AngleEmbedding.from_layout(layout)
    dataset = embedding.embed_dataset(dataset)
    names = select_modalities(dataset.modalities, modalities)
    images = [m for m in names if dataset.metadata.modalities[m].kind != "vector"]
    if images:
        raise ValueError(
            f"modalities: the filters that learn from a dataset take vector modalities, got "
            f"images {images}; select others with --modalities"
        )
    first = dataset.records[0]
    setup = LearnedSetup(
        state_dim=first.state.shape[1],
        modalities={m: first.obs[m].shape[1] for m in names},
        action_dim=0 if first.action is None else first.action.shape[1],
        initial_std=DATASET_INITIAL_STD,
        initial_error_std=0.0,
        **({} if ensemble_size is None else {"ensemble_size": ensemble_size}),
    )
    learned = [f for f in filters if f in LEARNED_FILTERS]
    latent = [f for f in filters if f in LATENT_FILTERS]
    if "denkf" in learned and setup.ensemble_size <= setup.state_dim:
        raise ValueError(
            f"ensemble_size: dEnKF's Gaussian NLL needs a non-singular sample covariance, so more "
            f"members than state columns ({setup.state_dim}), got {setup.ensemble_size}"
        )
    latent_config = (
        AlphaMDFConfig.cpu(
            setup.state_dim,
            setup.modalities,
            setup.action_dim,
            **({} if ensemble_size is None else {"ensemble_size": ensemble_size}),
        )
        if latent
        else None
    )
    protocol = protocol or ProtocolConfig(seed=seed)
    if particles is not None:
        protocol = replace(protocol, eval_particles=particles)
    # Short recordings train on whole sequences; the latent unroll needs N + 2 steps.
    window = min(protocol.window, max(dataset.lengths))
    if latent_config is not None:
        window = max(window, latent_config.window + 2)
    protocol = replace(protocol, window=window)
    scored_from = latent_config.window if latent_config is not None else 1
    splits = dataset_splits(len(dataset), folds, seed=seed)
    keys = ["state", "action", *(f"obs/{m}" for m in names)]
    per_row: dict[str, list[ComparisonRow]] = {name: [] for name in (*REFERENCES, *filters)}
    training: list[dict] = []
    skipped: list[list[int]] = []
    validation: list[dict] = []
    for fold, split in enumerate(splits):
        computed = NormalizationStats.compute(dataset, split.fit).subset(keys)
        stats = embedding.fix_stats(computed)
        fit, val, how = validation_windows(
            dataset, split, window, seed=seed + fold, modalities=names, dtype=dtype
        )
        validation.append(how)
        skipped.append(sorted(set(fit.skipped + val.skipped)))
        test = padded_sequences(dataset, split.test, modalities=names, dtype=dtype)
        truth = embedding.restore(test.data.states[:, scored_from:])
        valid = test.valid[:, scored_from:]
        if not valid.any():
            raise ValueError(
                f"fold {fold}: its test sequences (lengths {test.lengths}) have no step after "
                f"step {scored_from - 1} to score"
            )
        fold_protocol = replace(protocol, seed=protocol.seed + fold)
        label = f"fold {fold + 1}/{len(splits)}"
        start = embedding.restore(test.data.states[:, :1]).expand_as(truth)
        # The mean of the (sin, cos) columns restores to the circular mean of an angle.
        mean_state = embedding.restore(
            torch.as_tensor(computed.stats["state"].mean, dtype=truth.dtype)
        )
        for name, estimate in (
            ("hold-start", start),
            ("mean-train-state", mean_state.expand_as(truth)),
        ):
            row = _score_dataset_row(name, estimate, None, truth, valid, layout, 0.0)
            row.reference = True
            per_row[name].append(row)
        records: dict[str, dict] = {}
        if learned:
            say(
                f"{label}: training {', '.join(learned)} on {fit.data.batch_size} windows of "
                f"{window} steps ({len(split.fit)} sequences)"
            )
            fold_setup = replace(setup, normalization=stats.to_dict())
            trained = train_learned_filters(
                learned, fold_setup, fit.data, val.data, fold_protocol, records=records
            )
            for name, model in trained.items():
                with torch.no_grad():
                    result, _ = evaluation_view(model, fold_protocol).run_window(
                        test.data, generator=torch.Generator().manual_seed(seed + fold)
                    )
                offset = scored_from - 1
                means = result.means[:, offset:]
                covariances = (
                    None
                    if result.covariances is None
                    else embedding.restore_covariance(means, result.covariances[:, offset:])
                )
                row = _score_dataset_row(
                    name,
                    embedding.restore(means),
                    covariances,
                    truth,
                    valid,
                    layout,
                    1e3 * result.step_time_s,
                )
                per_row[name].append(row)
                say(f"{label}: {name} {_summary(row, records.get(name))}")
        if latent:
            assert latent_config is not None
            say(f"{label}: training {', '.join(latent)} on {fit.data.batch_size} windows")
            normalized = stats.normalize_sequences
            models = train_latent_filters(
                latent,
                latent_config,
                normalized(fit.data),
                normalized(val.data),
                fold_protocol,
                records=records,
            )
            for name, model in models.items():
                model.eval()
                with torch.no_grad():
                    result, _ = run_latent_filter(
                        model,
                        normalized(test.data),
                        generator=torch.Generator().manual_seed(seed + fold),
                    )
                result = stats.denormalize_result(result)
                covariances = (
                    None
                    if result.covariances is None
                    else embedding.restore_covariance(result.means, result.covariances)
                )
                row = _score_dataset_row(
                    name,
                    embedding.restore(result.means),
                    covariances,
                    truth,
                    valid,
                    layout,
                    1e3 * result.step_time_s,
                )
                per_row[name].append(row)
                say(f"{label}: {name} {_summary(row, records.get(name))}")
        training.append(records)
    rows = [aggregate_dataset(per_row[name]) for name in (*REFERENCES, *filters)]
    _flag_references(rows)
    details = {
        "sequences": len(dataset),
        "lengths": dataset.lengths,
        "recordings": recordings,
        "trial_window": trial_window,
        "trial_stride": trial_stride if trial_window is None else (trial_stride or trial_window),
        "modalities": list(names),
        "test_sequences": [len(split.test) for split in splits],
        "splits": [asdict(split) for split in splits],
        "train_window": window,
        "skipped_short_sequences": skipped,
        "scored_from_step": scored_from,
        "layout": layout.to_dict(),
        "filtered_state": list(dataset.metadata.state_names),
        "units": None if layout.units is None else list(layout.units),
        "state_names": list(layout.names),
        "primary_score": _primary(rows[0].scores or {}),
        "training_per_fold": training,
        "validation_per_fold": validation,
        "kept_step_per_fold": [
            {name: record["best_step"] for name, record in records.items()} for records in training
        ],
    }
    summary = protocol_summary(protocol, setup)
    if latent_config is not None:
        summary["latent_config"] = latent_config.to_dict()
    return Comparison(
        str(path) if not isinstance(path, Dataset) else "dataset",
        sum(len(split.test) for split in splits),
        max(dataset.lengths) - scored_from,
        seed,
        rows,
        folds=folds,
        training=summary,
        details=details,
    )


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
