"""Folds of a dataset comparison: the test split by sequence and the training and validation
windows of each fold (held-out sequences, or an inner split by windows when they are too few)."""

from __future__ import annotations

from dataclasses import dataclass

import torch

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

CALIBRATIONS = ("windows", "held-out", "refit")
"""Where :func:`~filterkit.comparison.compare_dataset` fits each learned and latent filter's
covariance scale: on the validation windows ('windows', the default), or on sequences held out whole from
training ('held-out'); or 'refit': the scale a 'held-out' run of the fold fitted, carried to the
filter of a 'windows' run, which trains on every training sequence (two trainings per filter and
fold: the 'windows' run's estimates with a scale measured on sequences its twin never saw)."""

VALIDATION_FRACTION = 0.1
"""The fraction of each fold's training side (at least one sequence) held out for validation
under ``calibration='windows'`` (merged back into the inner split by windows when too few)."""

CALIBRATION_FRACTION = 0.2
"""The fraction of each fold's training side (at least one sequence) held out whole under
``calibration='held-out'``: no filter trains on it; the covariance scale is fitted on it, run
as the test runs (whole sequences from their first true state), because windows of the training
sequences show a smaller error than new sequences (0.53 against 1.1 normalised units on a
simulated-arm fold; docs/results.md, issue 23); model selection uses it when it gives
:data:`MIN_VALIDATION_WINDOWS` windows. The price: fewer training sequences."""

HOLDOUT_FOLDS = 5
"""``folds=1`` is a train/test split: the first fold of a 5-fold split (a fifth of the sequences
for testing)."""


@dataclass
class DatasetSplit:
    """The sequences of one fold: training (fit), validation and test indices into the dataset."""

    fit: list[int]
    val: list[int]
    test: list[int]


def dataset_splits(
    num_sequences: int, folds: int, *, seed: int, held_out_fraction: float = VALIDATION_FRACTION
) -> list[DatasetSplit]:
    """Folds by whole sequence: ``folds`` >= 2 gives k-fold cross-validation (every sequence is
    tested once), ``folds=1`` one train/test split (:data:`HOLDOUT_FOLDS`);
    ``held_out_fraction`` of each training side (at least one sequence) is held out (``val``;
    :data:`VALIDATION_FRACTION`, or :data:`CALIBRATION_FRACTION` for a held-out calibration)."""
    from ..data import kfold_splits, train_val_split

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
        fit, val = train_val_split(train_idx, held_out_fraction, seed=seed + fold)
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
    keep_held_out: bool = False,
) -> tuple:
    """Training and validation windows of one fold, and a record of how they were made.

    Validation windows are ``val_window = min(VALIDATION_WINDOW_FACTOR * window, longest
    sequence)`` steps long. With at least :data:`MIN_VALIDATION_WINDOWS` non-overlapping ones in
    the held-out sequences (``split.val``), validation is every such window of those sequences
    a quarter of it apart (also with fewer when the sequences the inner split would use give
    fewer than two blocks of ``val_window`` steps); otherwise the training sequences are split
    by windows (:func:`~filterkit.data.window_split`, :data:`VALIDATION_WINDOW_FRACTION` of the
    blocks), so that one or two held-out trials cannot decide which step is kept: the fit and
    held-out sequences together, or with ``keep_held_out`` the fit sequences alone, the
    held-out ones staying whole and untrained for the calibration (``record['calibration']``;
    None without ``keep_held_out``). Training windows start every ``window // 4`` steps either
    way. Returns ``(fit, val, record)`` with ``record`` = ``kind`` ('held-out sequences' or
    'windows of the training sequences'), ``windows`` (validation windows), ``val_window``,
    ``fit_windows``, ``sequences`` (those the validation windows come from) and
    ``calibration``.
    """
    from ..data import window_batch, window_split

    stride = max(1, window // TRAIN_WINDOW_STRIDE_DIVISOR)
    val_window = max(window, min(VALIDATION_WINDOW_FACTOR * window, max(dataset.lengths)))
    blocks = sum(dataset.records[i].steps // val_window for i in split.val)
    sources = sorted(split.fit if keep_held_out else split.fit + split.val)
    inner_blocks = sum(dataset.records[i].steps // val_window for i in sources)
    # Sequences too short to split by windows (two blocks at least) leave the held-out
    # windows, however few, as the only validation there is.
    if blocks >= MIN_VALIDATION_WINDOWS or (blocks and inner_blocks < 2):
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
        "calibration": list(split.val) if keep_held_out else None,
    }
    return fit, val, record
