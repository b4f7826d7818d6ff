"""Comparisons on a built-in task: simulated data, the task's own models for the classical filters, learned ones trained under one protocol."""

from __future__ import annotations

import copy
import time
from dataclasses import replace

import torch

from ..amdf import LATENT_FILTERS, AlphaMDFConfig
from ..differentiable import LEARNED_FILTERS, LearnedSetup
from ..filter import Filter
from ..prediction import LinearizedPrediction, UnscentedPrediction
from ..protocol import (
    ProtocolConfig,
    evaluation_view,
    protocol_summary,
    run_latent_filter,
    train_latent_filters,
    train_learned_filters,
)
from ..registry import FILTERS, FilterOptions, make_filter
from ..result import FilterResult
from ..sequences import Sequences
from ..smoothing import smooth as smooth_trajectory
from ..tasks import get_task
from ..tasks.base import Task
from .scoring import aggregate, score
from .table import Comparison, ComparisonRow

ALL_FILTER_NAMES = (*FILTERS, *LEARNED_FILTERS, *LATENT_FILTERS)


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
    _check_filter_names(filters)
    learned = [f for f in filters if f in LEARNED_FILTERS]
    latent = [f for f in filters if f in LATENT_FILTERS]
    protocol = protocol or ProtocolConfig(seed=seed)
    say = progress or (lambda line: None)
    per_filter: dict[str, list[ComparisonRow]] = {name: [] for name in filters}
    smoothed_names: dict[str, str] = {}
    records_per_fold: list[dict] = []
    for fold in range(folds):
        records: dict[str, dict] = {}
        records_per_fold.append(records)
        label = f"fold {fold + 1}/{folds}"
        models = {}
        if learned or latent:
            say(f"{label}: training {', '.join(learned + latent)} on {train_sequences} sequences")
            models = _train_fold(
                task,
                learned,
                latent,
                replace(protocol, seed=protocol.seed + fold),
                records,
                seed=seed + fold,
                sizes=(train_sequences, train_steps),
            )
        data = task.sample(batch_size, steps, seed=seed + fold)
        outputs = {}
        for name in filters:
            fold_options = replace(options, seed=options.seed + fold)
            for key, (output, truth) in _run_one(
                task, name, models, data, fold_options, smooth=smooth, latent_seed=seed
            ).items():
                if key != name:
                    smoothed_names[name] = key
                outputs[key] = output
                per_filter.setdefault(key, []).append(score(key, output, truth))
            say(f"{label}: {name} rmse {per_filter[name][-1].rmse:.4g}")
    names = [n for name in filters for n in (name, smoothed_names.get(name)) if n is not None]
    rows = [aggregate(per_filter[name]) for name in names]
    # Steps and seconds each filter trained, per fold: what a step budget makes repeatable.
    training = (
        {**protocol_summary(protocol, learned_setup_for(task)), "per_fold": records_per_fold}
        if learned or latent
        else None
    )
    table = Comparison(task.name, batch_size, steps, seed, rows, folds=folds, training=training)
    return table, data, outputs


def _check_filter_names(filters: list[str]) -> None:
    unknown = [f for f in filters if f not in ALL_FILTER_NAMES]
    if unknown:
        raise ValueError(
            f"filters: expected names among {', '.join(ALL_FILTER_NAMES)}, got {unknown}"
        )


def _train_fold(task, learned, latent, protocol, records, *, seed: int, sizes) -> dict:
    """One fold's trained filters by name, on ``sizes`` = (sequences, steps) of fresh training
    data (validation: a tenth of them): the learned ones in their evaluation view."""
    train_sequences, train_steps = sizes
    train = task.sample(train_sequences, train_steps, seed=10_000 + 2 * seed)
    val = task.sample(max(train_sequences // 10, 2), train_steps, seed=10_001 + 2 * seed)
    models = {}
    if learned:
        trained = train_learned_filters(
            learned, learned_setup_for(task), train, val, protocol, records=records
        )
        models = {name: evaluation_view(model, protocol) for name, model in trained.items()}
    if latent:
        models.update(
            train_latent_filters(
                latent, latent_config_for(task), train, val, protocol, records=records
            )
        )
    return models


def _run_one(task, name, models, data, options, *, smooth: bool, latent_seed: int) -> dict:
    """``{row: (output, truth)}`` of one filter on ``data``: its own row, and ``<name>-rts``
    (its RTS-smoothed trajectory) where ``smooth`` asks for it and it has a Gaussian smoother.
    A latent filter draws its ensembles with ``latent_seed``, the others with ``options.seed``."""
    model = models.get(name)
    if name in LATENT_FILTERS:
        with torch.no_grad():
            output, truth = run_latent_filter(
                model, data, generator=torch.Generator().manual_seed(latent_seed)
            )
        return {name: (output, truth)}
    flt = model if model is not None else make_filter(name, task, options)
    out = {name: (_run(flt, name, task.initial, data, options.seed), data)}
    if smooth and _has_gaussian_smoother(flt):
        out[f"{name}-rts"] = (_smoothed(flt, out[name][0], data), data)
    return out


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
