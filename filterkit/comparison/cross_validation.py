"""Cross-validated comparisons of learned and latent filters on a dataset file, by sequence."""

from __future__ import annotations

import math
from dataclasses import asdict, replace

import torch

from ..amdf import LATENT_FILTERS, AlphaMDFConfig
from ..differentiable import LEARNED_FILTERS, LearnedSetup
from ..protocol import (
    ProtocolConfig,
    protocol_summary,
)
from ..registry import FILTERS
from ..sequences import Sequences
from .fold_runs import REFERENCES, _DatasetRun, _run_folds
from .folds import (
    CALIBRATION_FRACTION,
    CALIBRATIONS,
    DATASET_INITIAL_STD,
    VALIDATION_FRACTION,
    dataset_splits,
)
from .scoring import _flag_references, _primary, aggregate_dataset
from .table import Comparison


def dataset_sequences(
    path: str, *, modalities: list[str] | None = None, dtype: torch.dtype = torch.float32
) -> Sequences:
    """A dataset file (docs/data-format.md) of equal-length sequences as one batch.

    Sequences of unequal length are refused (nothing is cropped): use
    :func:`~filterkit.data.padded_sequences` or :func:`~filterkit.data.window_batch`, or
    :func:`compare_dataset`, which handles them.
    """
    from ..data import load_dataset

    return load_dataset(path).to_sequences(modalities=modalities, dtype=dtype)


DATASET_FILTERS = (*LEARNED_FILTERS, *LATENT_FILTERS)
"""The filters that run on a dataset file: their models are learned from it."""


def _check_dataset_filters(filters: list[str]) -> None:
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


def _load_for_comparison(path, modalities, trial_window, trial_stride) -> tuple:
    """``(dataset with its angles embedded, recording lengths, layout, embedding, modalities)``."""
    from ..data import AngleEmbedding, Dataset, StateLayout, cut_trials, load_dataset
    from ..data.layout import select_modalities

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
    return dataset, recordings, layout, embedding, names


def _dataset_run(dataset, layout, embedding, names, filters, *, options: dict) -> _DatasetRun:
    """The learned setup, the latent configuration and the protocol of one comparison."""
    ensemble_size, particles = options["ensemble_size"], options["particles"]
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
    latent_config = None
    if latent:
        latent_config = AlphaMDFConfig.cpu(
            setup.state_dim,
            setup.modalities,
            setup.action_dim,
            **({} if ensemble_size is None else {"ensemble_size": ensemble_size}),
        )
    protocol = options["protocol"] or ProtocolConfig(seed=options["seed"])
    if particles is not None:
        protocol = replace(protocol, eval_particles=particles)
    # Short recordings train on whole sequences; the latent unroll needs N + 2 steps.
    window = min(protocol.window, max(dataset.lengths))
    if latent_config is not None:
        window = max(window, latent_config.window + 2)
    return _DatasetRun(
        dataset=dataset,
        layout=layout,
        embedding=embedding,
        modalities=names,
        setup=setup,
        latent_config=latent_config,
        protocol=replace(protocol, window=window),
        window=window,
        scored_from=latent_config.window if latent_config is not None else 1,
        learned=learned,
        latent=latent,
        calibration=options["calibration"],
        seed=options["seed"],
        dtype=options["dtype"],
        say=options["progress"] or (lambda line: None),
    )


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
    calibration: str = "windows",
    progress=None,
    dtype: torch.dtype = torch.float32,
) -> Comparison:
    """Cross-validated comparison of learned and latent filters on a dataset file, by sequence.

    ``path`` is a file in filterkit's format (or a loaded :class:`~filterkit.data.Dataset`);
    ``trial_window`` / ``trial_stride`` first cut every recording into trials
    (:func:`~filterkit.data.cut_trials`). Folds: see :func:`dataset_splits`. In each fold,
    states, actions and observations are normalised with the training split's statistics (saved
    in each learned filter's setup; the latent filters see normalised data too), every declared
    angle is filtered as its (sin, cos) pair (:class:`~filterkit.data.AngleEmbedding`; the
    columns in ``details['filtered_state']``), every filter is trained under ``protocol`` on
    windows of the training sequences (a sequence shorter than the window trains nothing, and
    ``details`` says so) and run on the whole test sequences, padded to the longest and scored
    on their own steps, from their first true state. A tenth of each fold's training sequences
    is held out; model selection uses validation windows two training windows long, from those
    sequences or, when they are too few, an inner split by windows of the training sequences
    (:func:`validation_windows`; ``details['validation_per_fold']`` says which,
    ``details['kept_step_per_fold']`` the step each fold kept, ``details['scores_per_fold']``
    every row's scores). ``calibration`` says where each learned and latent filter's
    covariance scale is fitted (:data:`~filterkit.comparison.folds.CALIBRATIONS`): 'held-out'
    holds a fifth out whole and runs it as the test runs; 'refit' trains each filter twice per
    fold (``details['calibration_runs']``: the held-out run's scales, training records,
    validation and test scores). Scores are in the file's units, by its declared state layout
    (:func:`~filterkit.data.layout_errors`), from step 1 (step N of the latent window when a
    latent filter takes part, for every row alike). Two reference rows (:data:`REFERENCES`)
    come first; a filter that does not beat both on the primary score (position error, else
    orientation error, else RMSE) is flagged. ``ensemble_size`` sets the ensemble of dEnKF,
    dattn and the latent filters, ``particles`` the particle filters' count at evaluation,
    ``progress`` is called with one line per filter and fold (e.g. ``print``).
    """
    from ..data import Dataset

    _check_dataset_filters(filters)
    if calibration not in CALIBRATIONS:
        raise ValueError(f"calibration: expected one of {CALIBRATIONS}, got {calibration!r}")
    dataset, recordings, layout, embedding, names = _load_for_comparison(
        path, modalities, trial_window, trial_stride
    )
    options = dict(ensemble_size=ensemble_size, particles=particles, protocol=protocol)
    options.update(seed=seed, dtype=dtype, progress=progress, calibration=calibration)
    run = _dataset_run(dataset, layout, embedding, names, filters, options=options)
    splits, scale_splits = _fold_splits(len(run.dataset), folds, seed, calibration)
    per_row, training, skipped, validation, scale_runs = _run_folds(
        run, splits, filters, scale_splits=scale_splits
    )
    rows = [aggregate_dataset(per_row[name]) for name in (*REFERENCES, *filters)]
    _flag_references(rows)
    details = _dataset_details(run, splits, rows, training, skipped, validation)
    stride = trial_stride if trial_window is None else (trial_stride or trial_window)
    details.update(**_per_fold_details(per_row, filters), recordings=recordings)
    details.update(trial_window=trial_window, trial_stride=stride, calibration=calibration)
    if scale_splits is not None:
        details["calibration_runs"] = scale_runs
    return Comparison(
        str(path) if not isinstance(path, Dataset) else "dataset",
        sum(len(split.test) for split in splits),
        max(run.dataset.lengths) - run.scored_from,
        seed,
        rows,
        folds=folds,
        training=_training_summary(run),
        details=details,
    )


def _training_summary(run: _DatasetRun) -> dict:
    """The protocol and learned setup of the comparison, and the latent configuration when a
    latent filter takes part."""
    summary = protocol_summary(run.protocol, run.setup)
    if run.latent_config is not None:
        summary["latent_config"] = run.latent_config.to_dict()
    return summary


def _fold_splits(count: int, folds: int, seed: int, calibration: str) -> tuple:
    """``(splits, scale_splits)``: the folds of the comparison, and under 'refit' those of its
    held-out runs (None otherwise): the same test sequences per fold either way, the held-out
    fraction splitting the rest."""
    fraction = CALIBRATION_FRACTION if calibration == "held-out" else VALIDATION_FRACTION
    splits = dataset_splits(count, folds, seed=seed, held_out_fraction=fraction)
    if calibration != "refit":
        return splits, None
    return splits, dataset_splits(count, folds, seed=seed, held_out_fraction=CALIBRATION_FRACTION)


def _per_fold_details(per_row: dict, filters: list[str]) -> dict:
    """Each fold's scores (every row) and mean NEES (the filters; None without a covariance)
    beside the means and standard errors: one fold far off, or a scale fitted per fold that
    misses, shows here."""
    return {
        "scores_per_fold": {
            name: [row.scores for row in per_row[name]] for name in (*REFERENCES, *filters)
        },
        "nees_per_fold": {
            name: [None if math.isnan(row.nees) else row.nees for row in per_row[name]]
            for name in filters
        },
    }


def _dataset_details(run: _DatasetRun, splits, rows, training, skipped, validation) -> dict:
    """The JSON details of a dataset comparison: the data, its splits and layout, the training
    and validation of every fold, and the step each fold kept."""
    dataset, layout = run.dataset, run.layout
    return {
        "sequences": len(dataset),
        "lengths": dataset.lengths,
        "modalities": list(run.modalities),
        "test_sequences": [len(split.test) for split in splits],
        "splits": [asdict(split) for split in splits],
        "train_window": run.window,
        "skipped_short_sequences": skipped,
        "scored_from_step": run.scored_from,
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
