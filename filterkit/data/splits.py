"""Splits by whole sequence, so that steps of one recording never sit on both sides of a split."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from .._checks import check_positive_int


def kfold_splits(num_sequences: int, k: int, *, seed: int = 0) -> list[tuple[list[int], list[int]]]:
    """``k`` pairs ``(train_indices, test_indices)`` over sequences ``0 .. num_sequences - 1``.

    Sequences are shuffled with ``seed`` and dealt into k test folds whose sizes differ by at most
    one; every sequence is in exactly one test fold, and the train side of a pair is every other
    sequence. Indices are sorted plain ints (JSON-serialisable), and the same arguments always give
    the same folds.
    """
    check_positive_int("num_sequences", num_sequences)
    if isinstance(k, bool) or not isinstance(k, int) or not 2 <= k <= num_sequences:
        raise ValueError(f"k: expected an integer in [2, num_sequences={num_sequences}], got {k!r}")
    order = np.random.default_rng(seed).permutation(num_sequences)
    folds = [sorted(int(i) for i in fold) for fold in np.array_split(order, k)]
    everything = set(range(num_sequences))
    return [(sorted(everything - set(fold)), fold) for fold in folds]


def train_val_split(
    indices: Sequence[int], val_fraction: float, *, seed: int
) -> tuple[list[int], list[int]]:
    """Split ``indices`` (e.g. the train side of a fold) into ``(train, validation)``.

    ``round(val_fraction * len(indices))`` of them, at least one, go to validation, chosen with
    ``seed``; at least one stays in train. Both lists keep the order of ``indices``.
    """
    items = [int(i) for i in indices]
    if not 0.0 < val_fraction < 1.0:
        raise ValueError(f"val_fraction: expected a float in (0, 1), got {val_fraction!r}")
    if len(items) < 2:
        raise ValueError(f"indices: expected at least 2 sequences to split, got {len(items)}")
    count = min(max(1, round(val_fraction * len(items))), len(items) - 1)
    chosen = set(np.random.default_rng(seed).choice(len(items), size=count, replace=False).tolist())
    train = [i for position, i in enumerate(items) if position not in chosen]
    val = [i for position, i in enumerate(items) if position in chosen]
    return train, val
