"""The folds of a dataset comparison run: each fold's data, its reference rows, and its learned
and latent filters trained on the fold's windows and scored on its test sequences."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace

import torch
from torch import Tensor

from ..amdf import AlphaMDFConfig
from ..differentiable import LearnedSetup
from ..protocol import (
    ProtocolConfig,
    evaluation_view,
    run_latent_filter,
    train_latent_filters,
    train_learned_filters,
)
from .folds import DatasetSplit, validation_windows
from .scoring import _score_dataset_row, _summary
from .table import ComparisonRow

REFERENCES = ("hold-start", "mean-train-state")
"""The reference rows of every dataset comparison: the first true state held for the whole
sequence, and the mean state of the training split."""


@dataclass
class _DatasetRun:
    """What every fold of one :func:`compare_dataset` call shares: the embedded dataset, its
    layout and angle embedding, the modalities, the learned setup and latent configuration, the
    protocol with its training window, the first scored step, the filters by kind and where the
    covariance scale is fitted (:data:`~filterkit.comparison.folds.CALIBRATIONS`)."""

    dataset: object
    layout: object
    embedding: object
    modalities: list[str]
    setup: LearnedSetup
    latent_config: AlphaMDFConfig | None
    protocol: ProtocolConfig
    window: int
    scored_from: int
    learned: list[str]
    latent: list[str]
    calibration: str
    seed: int
    dtype: torch.dtype
    say: Callable[[str], None]


@dataclass
class _Fold:
    """One fold's data: its training statistics (raw and with the angle fix), training and
    validation windows, the held-out sequences the covariance scale is fitted on (padded, whole;
    None where it is fitted on the validation windows), the padded test sequences, their true
    states and valid steps from the first scored step, and its protocol and label."""

    computed: object
    stats: object
    fit: object
    val: object
    calibration: object
    test: object
    truth: Tensor
    valid: Tensor
    protocol: ProtocolConfig
    label: str
    index: int
    fit_sequences: int


def _make_fold(
    run: _DatasetRun, fold: int, split: DatasetSplit, count: int, *, held_out: bool
) -> tuple[_Fold, dict]:
    """A fold's data and the record of how its validation windows were made; ``held_out``
    keeps the split's held-out sequences whole and untrained, to fit the covariance scale on."""
    from ..data import NormalizationStats, padded_sequences

    keys = ["state", "action", *(f"obs/{m}" for m in run.modalities)]
    computed = NormalizationStats.compute(run.dataset, split.fit).subset(keys)
    fit, val, how = validation_windows(
        run.dataset,
        split,
        run.window,
        seed=run.seed + fold,
        modalities=run.modalities,
        dtype=run.dtype,
        keep_held_out=held_out,
    )
    test = padded_sequences(run.dataset, split.test, modalities=run.modalities, dtype=run.dtype)
    calibration = (
        padded_sequences(run.dataset, split.val, modalities=run.modalities, dtype=run.dtype)
        if held_out
        else None
    )
    truth = run.embedding.restore(test.data.states[:, run.scored_from :])
    valid = test.valid[:, run.scored_from :]
    if not valid.any():
        raise ValueError(
            f"fold {fold}: its test sequences (lengths {test.lengths}) have no step after "
            f"step {run.scored_from - 1} to score"
        )
    data = _Fold(
        computed=computed,
        stats=run.embedding.fix_stats(computed),
        fit=fit,
        val=val,
        calibration=calibration,
        test=test,
        truth=truth,
        valid=valid,
        protocol=replace(run.protocol, seed=run.protocol.seed + fold),
        label=f"fold {fold + 1}/{count}",
        index=fold,
        fit_sequences=len(split.fit),
    )
    return data, how


def _reference_rows(run: _DatasetRun, fold: _Fold) -> list[ComparisonRow]:
    """Holding each test sequence's first true state, and the training split's mean state."""
    start = run.embedding.restore(fold.test.data.states[:, :1]).expand_as(fold.truth)
    # The mean of the (sin, cos) columns restores to the circular mean of an angle.
    mean_state = run.embedding.restore(
        torch.as_tensor(fold.computed.stats["state"].mean, dtype=fold.truth.dtype)
    )
    rows = []
    for name, estimate in (
        ("hold-start", start),
        ("mean-train-state", mean_state.expand_as(fold.truth)),
    ):
        row = _score_dataset_row(name, estimate, None, fold.truth, fold.valid, run.layout, 0.0)
        row.reference = True
        rows.append(row)
    return rows


def _scored(run: _DatasetRun, fold: _Fold, name: str, means, covariances, step_s: float):
    """A filter's row from its means (and covariances) on the scored steps, in filtered units."""
    restored = None if covariances is None else run.embedding.restore_covariance(means, covariances)
    return _score_dataset_row(
        name,
        run.embedding.restore(means),
        restored,
        fold.truth,
        fold.valid,
        run.layout,
        1e3 * step_s,
    )


def _learned_rows(
    run: _DatasetRun,
    fold: _Fold,
    records: dict,
    *,
    covariance_scales: dict | None = None,
    innovation_references: dict | None = None,
) -> dict[str, ComparisonRow]:
    """Train the learned filters on the fold's windows and score them on its test sequences
    (with the given ``covariance_scales`` and ``innovation_references`` by name instead of
    fitted ones)."""
    run.say(
        f"{fold.label}: training {', '.join(run.learned)} on {fold.fit.data.batch_size} "
        f"windows of {run.window} steps ({fold.fit_sequences} sequences)"
    )
    fold_setup = replace(run.setup, normalization=fold.stats.to_dict())
    trained = train_learned_filters(
        run.learned,
        fold_setup,
        fold.fit.data,
        fold.val.data,
        fold.protocol,
        records=records,
        calibration=None if fold.calibration is None else fold.calibration.data,
        calibration_valid=None if fold.calibration is None else fold.calibration.valid,
        covariance_scales=covariance_scales,
        innovation_references=innovation_references,
    )
    rows = {}
    offset = run.scored_from - 1
    for name, model in trained.items():
        with torch.no_grad():
            result, _ = evaluation_view(model, fold.protocol).run_window(
                fold.test.data, generator=torch.Generator().manual_seed(run.seed + fold.index)
            )
        covariances = None if result.covariances is None else result.covariances[:, offset:]
        rows[name] = _scored(
            run, fold, name, result.means[:, offset:], covariances, result.step_time_s
        )
        run.say(f"{fold.label}: {name} {_summary(rows[name], records.get(name))}")
    return rows


def _latent_rows(
    run: _DatasetRun, fold: _Fold, records: dict, *, covariance_scales: dict | None = None
) -> dict[str, ComparisonRow]:
    """Train the latent filters on the fold's normalised windows and score them; each one's
    covariance scale fitted where the learned filters' is (the validation windows, or the
    held-out sequences) unless ``covariance_scales`` gives it."""
    run.say(f"{fold.label}: training {', '.join(run.latent)} on {fold.fit.data.batch_size} windows")
    normalized = fold.stats.normalize_sequences
    val = normalized(fold.val.data)
    calibration, valid = val, None
    if covariance_scales is not None:
        calibration = None
    elif fold.calibration is not None:
        calibration, valid = normalized(fold.calibration.data), fold.calibration.valid
    models = train_latent_filters(
        run.latent,
        run.latent_config,
        normalized(fold.fit.data),
        val,
        fold.protocol,
        records=records,
        calibration=calibration,
        calibration_valid=valid,
        covariance_scales=covariance_scales,
    )
    rows = {}
    for name, model in models.items():
        model.eval()
        with torch.no_grad():
            result, _ = run_latent_filter(
                model,
                normalized(fold.test.data),
                generator=torch.Generator().manual_seed(run.seed + fold.index),
            )
        result = fold.stats.denormalize_result(result)
        rows[name] = _scored(run, fold, name, result.means, result.covariances, result.step_time_s)
        run.say(f"{fold.label}: {name} {_summary(rows[name], records.get(name))}")
    return rows


def _held_out_scales(run: _DatasetRun, index: int, split: DatasetSplit, count: int) -> dict:
    """The 'held-out' run of one fold under ``calibration='refit'``: its learned and latent
    filters trained without the split's held-out sequences, their scales fitted on those, and
    its record (validation, training records and test scores, for the JSON)."""
    fold, how = _make_fold(run, index, split, count, held_out=True)
    fold.label += " (held-out run, for the covariance scales)"
    records: dict[str, dict] = {}
    rows = {
        **(_learned_rows(run, fold, records) if run.learned else {}),
        **(_latent_rows(run, fold, records) if run.latent else {}),
    }
    return {
        "scales": {name: records[name]["covariance_scale"] for name in rows},
        "innovation_references": {name: records[name]["innovation_reference"] for name in rows},
        "validation": how,
        "training": records,
        "scores": {name: row.scores for name, row in rows.items()},
    }


def _run_folds(
    run: _DatasetRun,
    splits: list[DatasetSplit],
    filters: list[str],
    *,
    scale_splits: list[DatasetSplit] | None = None,
) -> tuple:
    """Every fold's rows by filter (references first), and per fold its training records, the
    sequences too short to train on, how its validation windows were made and (with
    ``scale_splits``, the folds' splits of a held-out calibration: ``calibration='refit'``)
    the held-out run that fitted the learned filters' covariance scales."""
    per_row: dict[str, list[ComparisonRow]] = {name: [] for name in (*REFERENCES, *filters)}
    training: list[dict] = []
    skipped: list[list[int]] = []
    validation: list[dict] = []
    scale_runs: list[dict] = []
    for index, split in enumerate(splits):
        scales = references = None
        if scale_splits is not None and (run.learned or run.latent):
            scale_runs.append(_held_out_scales(run, index, scale_splits[index], len(splits)))
            scales = scale_runs[-1]["scales"]
            references = scale_runs[-1]["innovation_references"]
        fold, how = _make_fold(
            run, index, split, len(splits), held_out=run.calibration == "held-out"
        )
        validation.append(how)
        skipped.append(sorted(set(fold.fit.skipped + fold.val.skipped)))
        for row in _reference_rows(run, fold):
            per_row[row.filter].append(row)
        records: dict[str, dict] = {}
        scored = {
            **(
                _learned_rows(
                    run,
                    fold,
                    records,
                    covariance_scales=_of(scales, run.learned),
                    innovation_references=_of(references, run.learned),
                )
                if run.learned
                else {}
            ),
            **(
                _latent_rows(run, fold, records, covariance_scales=_of(scales, run.latent))
                if run.latent
                else {}
            ),
        }
        for name, row in scored.items():
            per_row[name].append(row)
        training.append(records)
    return per_row, training, skipped, validation, scale_runs


def _of(given: dict | None, names: list[str]) -> dict | None:
    """The given scales (or references) of ``names`` (None: none given)."""
    return None if given is None else {name: given[name] for name in names}
