"""Controlled comparisons: the same task, data and models; only the update rule changes."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace

import torch

from .amdf import LATENT_FILTERS, AlphaMDFConfig
from .differentiable import LEARNED_FILTERS, LearnedSetup
from .metrics import chi2_bounds, mae, nees_summary, rmse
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

    def to_dict(self) -> dict:
        """A JSON-serialisable dict of every field, the rows as dicts."""
        return {
            "task": self.task,
            "batch_size": self.batch_size,
            "steps": self.steps,
            "seed": self.seed,
            "folds": self.folds,
            "training": self.training,
            "results": [asdict(r) for r in self.results],
        }

    def to_markdown(self) -> str:
        """A markdown table; NEES is marked when its mean is outside its 95% consistency interval.

        The NEES column shows the mean and the median over all steps; ``collapsed`` counts the
        steps whose belief collapsed.
        """
        folds = f", mean ± s.e. over {self.folds} folds" if self.folds > 1 else ""
        lines = [
            f"Task `{self.task}`: {self.batch_size} test sequences x {self.steps} steps, seed {self.seed}{folds}",
            "",
            "| filter | RMSE | MAE | NEES mean (95% bounds) | NEES median | collapsed "
            "| log-lik / step | ms / step |",
            "|---|---:|---:|---:|---:|---:|---:|---:|",
        ]
        for r in self.results:
            flag = "" if r.nees_low <= r.nees <= r.nees_high else " (!)"
            ll = "-" if r.log_likelihood is None else f"{r.log_likelihood:.3f}"
            median = "-" if r.nees_median is None else _pm(r.nees_median, r.nees_median_se, 2)
            lines.append(
                f"| {r.filter} | {_pm(r.rmse, r.rmse_se, 4)} | {_pm(r.mae, r.mae_se, 4)} "
                f"| {_pm(r.nees, r.nees_se, 2)} [{r.nees_low:.2f}, {r.nees_high:.2f}]{flag} "
                f"| {median} | {r.nees_collapsed} | {ll} | {_pm(r.step_ms, r.step_ms_se, 3)} |"
            )
        return "\n".join(lines)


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


def score(name: str, result: FilterResult, data: Sequences) -> ComparisonRow:
    """Score one filter's ``result`` against the true states of ``data``.

    RMSE and MAE are in the state's units over all sequences, steps and components; NEES is the
    mean over B*T steps against its 95% chi-square bounds (``inf`` when a covariance is singular),
    with its median and the count of collapsed steps (:func:`~filterkit.metrics.nees_summary`);
    the log-likelihood is per step (None if not finite); ``step_ms`` is the result's time per step.
    """
    low, high = chi2_bounds(data.states.shape[-1], data.batch_size * data.steps)
    consistency = nees_summary(data.states, result.means, result.covariances)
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
    """α-MDF's CPU preset for a built-in task: its state, its (vector) sensors and actions."""
    return AlphaMDFConfig.cpu(
        task.state_dim, {name: s.obs_dim for name, s in task.sensors.items()}, task.action_dim
    )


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
) -> tuple[Comparison, Sequences, dict[str, FilterResult]]:
    """Simulate test sequences of ``task`` and run every filter on the same data.

    Learned filters (:data:`~filterkit.differentiable.LEARNED_FILTERS`) are first trained under
    ``protocol`` on ``train_sequences`` simulated sequences of ``train_steps`` steps (validation:
    a tenth of that). With ``folds`` > 1 each fold is an independent draw of training and test
    data (seeds ``seed + fold``), and scores are mean ± standard error over folds. Returns the
    table, and the test data and outputs of the last fold (for plots).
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
    for fold in range(folds):
        fold_seed = seed + fold
        data = task.sample(batch_size, steps, seed=fold_seed)
        models: dict = {}
        latent_models: dict = {}
        if learned or latent:
            train = task.sample(train_sequences, train_steps, seed=10_000 + 2 * fold_seed)
            val = task.sample(
                max(train_sequences // 10, 2), train_steps, seed=10_001 + 2 * fold_seed
            )
            fold_protocol = replace(protocol, seed=protocol.seed + fold)
        if learned:
            trained = train_learned_filters(
                learned, learned_setup_for(task), train, val, fold_protocol
            )
            models = {
                name: evaluation_view(model, fold_protocol) for name, model in trained.items()
            }
        if latent:
            latent_models = train_latent_filters(
                latent, latent_config_for(task), train, val, fold_protocol
            )
        outputs = {}
        for name in filters:
            if name in latent_models:
                with torch.no_grad():
                    outputs[name], truth = run_latent_filter(
                        latent_models[name], data, generator=torch.Generator().manual_seed(seed)
                    )
                per_filter[name].append(score(name, outputs[name], truth))
                continue
            flt = (
                models[name]
                if name in models
                else make_filter(name, task, replace(options, seed=options.seed + fold))
            )
            outputs[name] = _run(flt, name, task.initial, data, options.seed + fold)
            per_filter[name].append(score(name, outputs[name], data))
    rows = [aggregate(per_filter[name]) for name in filters]
    training = protocol_summary(protocol, learned_setup_for(task)) if learned or latent else None
    return (
        Comparison(task.name, batch_size, steps, seed, rows, folds=folds, training=training),
        data,
        outputs,
    )


def observation_statistics(dataset, indices: list[int], modalities: list[str]) -> dict:
    """The observation statistics of the training sequences ``indices`` (JSON, for a LearnedSetup)."""
    from .data import NormalizationStats

    stats = NormalizationStats.compute(dataset, indices).to_dict()
    keep = {f"obs/{m}" for m in modalities}
    return {**stats, "stats": {key: value for key, value in stats["stats"].items() if key in keep}}


def dataset_sequences(
    path: str, *, modalities: list[str] | None = None, dtype: torch.dtype = torch.float32
) -> Sequences:
    """A dataset file (docs/data-format.md) as one batch, cropped to its shortest sequence."""
    from .data import load_dataset

    dataset = load_dataset(path)
    if modalities:
        missing = [m for m in modalities if m not in dataset.modalities]
        if missing:
            raise ValueError(
                f"modalities: expected names among {list(dataset.modalities)}, got {missing}"
            )
    return dataset.to_sequences(modalities=modalities, dtype=dtype, crop_to_shortest=True)


def compare_dataset(
    path: str,
    filters: list[str],
    *,
    modalities: list[str] | None = None,
    folds: int = 5,
    seed: int = 0,
    protocol: ProtocolConfig | None = None,
) -> Comparison:
    """k-fold comparison of learned filters on a dataset file, split by sequence.

    Each fold trains every filter under ``protocol`` on the other folds (a tenth held out for
    validation) and scores it on its own sequences, started from their first true state.
    """
    from .data import kfold_splits, load_dataset, train_val_split

    not_learned = [f for f in filters if f not in LEARNED_FILTERS]
    if not_learned:
        raise ValueError(
            f"filters: on a dataset only learned filters can run (their models are learned), "
            f"expected names among {', '.join(LEARNED_FILTERS)}, got {not_learned}"
        )
    data = dataset_sequences(path, modalities=modalities)
    vector = {m: obs.shape[-1] for m, obs in data.observations.items() if obs.dim() == 3}
    if len(vector) != len(data.observations):
        images = sorted(set(data.observations) - set(vector))
        raise ValueError(
            f"modalities: these learned filters take vector modalities, got images {images}; select others"
        )
    if folds < 2 or folds > data.batch_size:
        raise ValueError(
            f"folds: expected 2 <= folds <= {data.batch_size} (the number of sequences), got {folds}"
        )
    setup = LearnedSetup(
        state_dim=data.states.shape[-1],
        modalities=vector,
        action_dim=0 if data.actions is None else data.actions.shape[-1],
    )
    protocol = protocol or ProtocolConfig(seed=seed)
    protocol = replace(
        protocol, window=min(protocol.window, data.steps)
    )  # short recordings: whole sequences
    per_filter: dict[str, list[ComparisonRow]] = {name: [] for name in filters}
    dataset = load_dataset(path)
    for fold, (train_idx, test_idx) in enumerate(kfold_splits(data.batch_size, folds, seed=seed)):
        fit_idx, val_idx = train_val_split(train_idx, 0.1, seed=seed + fold)
        index = lambda ids: torch.as_tensor(ids, dtype=torch.long)  # noqa: E731
        fold_protocol = replace(protocol, seed=protocol.seed + fold)
        fold_setup = replace(
            setup, normalization=observation_statistics(dataset, fit_idx, list(vector))
        )
        trained = train_learned_filters(
            filters,
            fold_setup,
            data.select(index(fit_idx)),
            data.select(index(val_idx)),
            fold_protocol,
        )
        test = data.select(index(test_idx))
        for name, model in trained.items():
            with torch.no_grad():
                result, _ = evaluation_view(model, fold_protocol).run_window(test)
            per_filter[name].append(score(name, result, test.window(1, test.steps)))
    rows = [aggregate(per_filter[name]) for name in filters]
    return Comparison(
        str(path),
        len(test_idx),
        data.steps - 1,
        seed,
        rows,
        folds=folds,
        training=protocol_summary(protocol, setup),
    )
