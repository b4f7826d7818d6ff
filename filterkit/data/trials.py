"""Recordings of any length as training and test batches, without silent cropping.

* :func:`cut_trials` -- a long recording cut into trials (window length, stride), the tail kept.
* :func:`padded_sequences` -- whole sequences of unequal length as one batch, padded to the
  longest, with the per-sequence lengths (pad steps have every modality masked out, so a filter
  only predicts there, and scores must use :func:`valid_steps`).
* :func:`window_batch` -- every window of a fixed length (a stride apart) of the sequences long
  enough to hold one, as one batch of equal-length pieces for the trainer.
* :func:`window_split` -- an inner training/validation split by windows of the same sequences
  (for model selection when there are too few sequences to hold whole ones out).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from .._checks import check_positive_int
from ..sequences import Sequences
from .dataset import Dataset
from .format import SequenceRecord
from .layout import record_tensors, select_modalities, stack_tensors, tensors_to_sequences

MIN_TRIAL_STEPS = 2
"""A trial needs a start and at least one filtered step."""


def _slice(record: SequenceRecord, start: int, stop: int) -> SequenceRecord:
    return SequenceRecord(
        state=record.state[start:stop],
        action=None if record.action is None else record.action[start:stop],
        obs={m: value[start:stop] for m, value in record.obs.items()},
        mask={m: value[start:stop] for m, value in record.mask.items()},
    )


def cut_trials(dataset: Dataset, window: int, *, stride: int | None = None) -> Dataset:
    """Every recording of ``dataset`` cut into trials of ``window`` steps starting ``stride`` apart.

    ``stride`` defaults to ``window`` (back-to-back trials, every step used once). Trials start at
    0, stride, 2 stride, ...; the last one ends at the recording's end and is shorter than
    ``window`` when the recording does not divide evenly (it is dropped only when it would hold
    fewer than :data:`MIN_TRIAL_STEPS` steps, or lie inside the trial before it). Overlapping
    trials (``stride < window``) share steps, so folds over them are not independent.
    """
    check_positive_int("window", window)
    stride = window if stride is None else check_positive_int("stride", stride)
    if window < MIN_TRIAL_STEPS:
        raise ValueError(f"window: expected at least {MIN_TRIAL_STEPS} steps, got {window}")
    records = []
    for record in dataset.records:
        steps = record.steps
        for start in range(0, steps, stride):
            stop = min(start + window, steps)
            if stop - start >= MIN_TRIAL_STEPS:
                records.append(_slice(record, start, stop))
            if stop == steps:
                break
    if not records:
        raise ValueError(
            f"window: no trial of at least {MIN_TRIAL_STEPS} steps fits recordings of lengths "
            f"{dataset.lengths}"
        )
    return Dataset(dataset.metadata, records)


def valid_steps(lengths: Sequence[int] | Tensor, steps: int) -> Tensor:
    """``[B, T]`` bool: true at steps ``t < lengths[b]`` (the recorded ones of a padded batch)."""
    lengths = torch.as_tensor(lengths, dtype=torch.long)
    return torch.arange(steps).unsqueeze(0) < lengths.unsqueeze(1)


@dataclass
class PaddedSequences:
    """A batch padded to its longest sequence: ``data`` [B, T_max, ...] and ``lengths`` [B].

    Pad steps repeat the last recorded state and action, hold zeros as observations and have
    every mask false; only steps where :attr:`valid` is true are real.
    """

    data: Sequences
    lengths: list[int]

    @property
    def valid(self) -> Tensor:
        """``[B, T_max]`` bool, see :func:`valid_steps`."""
        return valid_steps(self.lengths, self.data.steps)


def padded_sequences(
    dataset: Dataset,
    indices: Sequence[int] | None = None,
    *,
    modalities: Sequence[str] | None = None,
    dtype: torch.dtype = torch.float32,
) -> PaddedSequences:
    """Sequences ``indices`` (all if None) of ``dataset`` as one batch padded to the longest."""
    chosen = list(range(len(dataset)) if indices is None else indices)
    if not chosen:
        raise ValueError("indices: expected at least one sequence, got none")
    names = select_modalities(dataset.modalities, modalities)
    lengths = [dataset.records[i].steps for i in chosen]
    longest = max(lengths)
    parts = []
    for i, length in zip(chosen, lengths):
        part = record_tensors(dataset.records[i], modalities=names, dtype=dtype)
        pad = longest - length
        if pad:
            part["state"] = torch.cat([part["state"], part["state"][-1:].expand(pad, -1)])
            if "action" in part:
                part["action"] = torch.cat([part["action"], part["action"][-1:].expand(pad, -1)])
            part["obs"] = {
                m: torch.cat([obs, obs.new_zeros((pad, *obs.shape[1:]))])
                for m, obs in part["obs"].items()
            }
            part["mask"] = {
                m: torch.cat([mask, torch.zeros(pad, dtype=torch.bool)])
                for m, mask in part["mask"].items()
            }
        parts.append(part)
    return PaddedSequences(tensors_to_sequences(stack_tensors(parts)), lengths)


@dataclass
class WindowBatch:
    """Equal-length windows for training: ``data`` [N, W, ...], and the sequences too short for one."""

    data: Sequences
    skipped: list[int]


def window_batch(
    dataset: Dataset,
    indices: Sequence[int],
    window: int,
    *,
    stride: int,
    modalities: Sequence[str] | None = None,
    dtype: torch.dtype = torch.float32,
) -> WindowBatch:
    """Every window of ``window`` steps, ``stride`` apart, of the sequences ``indices``.

    A sequence shorter than ``window`` gives none and is listed in ``skipped`` (by index), so a
    caller can say so; if no sequence is long enough, ``ValueError`` names the lengths.
    """
    check_positive_int("window", window)
    check_positive_int("stride", stride)
    names = select_modalities(dataset.modalities, modalities)
    parts, skipped = [], []
    for i in indices:
        record = dataset.records[i]
        if record.steps < window:
            skipped.append(int(i))
            continue
        tensors = record_tensors(record, modalities=names, dtype=dtype)
        starts = np.arange(0, record.steps - window + 1, stride)
        for start in starts:
            parts.append(_window(tensors, int(start), window))
    if not parts:
        lengths = sorted({dataset.records[i].steps for i in indices})
        raise ValueError(
            f"window: expected sequences of at least {window} steps, got lengths {lengths}"
        )
    return WindowBatch(tensors_to_sequences(stack_tensors(parts)), skipped)


def window_split(
    dataset: Dataset,
    indices: Sequence[int],
    window: int,
    *,
    stride: int,
    val_fraction: float,
    seed: int,
    val_window: int | None = None,
    modalities: Sequence[str] | None = None,
    dtype: torch.dtype = torch.float32,
) -> tuple[WindowBatch, WindowBatch]:
    """Training and validation windows from the same sequences, disjoint in time.

    Every sequence of ``indices`` is cut into non-overlapping blocks of ``val_window`` steps
    (default ``window``; from step 0, a tail shorter than a block is none);
    ``round(val_fraction * blocks)`` of all blocks (at least one, at most all but one), chosen
    with ``seed``, are the validation windows. The training windows are the windows of
    ``window`` steps ``stride`` apart (as :func:`window_batch`) that share no step with a
    validation block of their sequence, so no validation step is ever trained on. Returns
    ``(fit, val)``; a sequence shorter than ``window`` is in both ``skipped`` lists.
    """
    check_positive_int("window", window)
    check_positive_int("stride", stride)
    block = window if val_window is None else check_positive_int("val_window", val_window)
    if not 0.0 < val_fraction < 1.0:
        raise ValueError(f"val_fraction: expected a float in (0, 1), got {val_fraction!r}")
    names = select_modalities(dataset.modalities, modalities)
    skipped = [int(i) for i in indices if dataset.records[i].steps < window]
    blocks = [
        (int(i), start)
        for i in indices
        for start in range(0, dataset.records[i].steps - block + 1, block)
    ]
    if len(blocks) < 2:
        raise ValueError(
            f"window: expected at least 2 blocks of {block} steps to split, got {len(blocks)} "
            f"(lengths {sorted({dataset.records[i].steps for i in indices})})"
        )
    count = min(max(1, round(val_fraction * len(blocks))), len(blocks) - 1)
    chosen = np.random.default_rng(seed).choice(len(blocks), size=count, replace=False)
    held = sorted(blocks[k] for k in chosen.tolist())
    fit_parts, val_parts = [], []
    for i in dict.fromkeys(int(i) for i in indices):
        record = dataset.records[i]
        if record.steps < window:
            continue
        tensors = record_tensors(record, modalities=names, dtype=dtype)
        own = [start for j, start in held if j == i]
        val_parts += [_window(tensors, start, block) for start in own]
        for start in range(0, record.steps - window + 1, stride):
            # [start, start + window) and [b, b + block) overlap iff both start before the other ends.
            if all(start >= b + block or b >= start + window for b in own):
                fit_parts.append(_window(tensors, start, window))
    if not fit_parts:
        raise ValueError(
            f"val_fraction: {val_fraction} leaves no training window of {window} steps clear of "
            "the validation blocks"
        )
    return (
        WindowBatch(tensors_to_sequences(stack_tensors(fit_parts)), skipped),
        WindowBatch(tensors_to_sequences(stack_tensors(val_parts)), skipped),
    )


def _window(tensors: dict, start: int, length: int) -> dict:
    steps = slice(start, start + length)
    out = {"state": tensors["state"][steps]}
    if "action" in tensors:
        out["action"] = tensors["action"][steps]
    out["obs"] = {m: obs[steps] for m, obs in tensors["obs"].items()}
    out["mask"] = {m: mask[steps] for m, mask in tensors["mask"].items()}
    return out
