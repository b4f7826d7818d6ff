"""The BROAD benchmark's trials and rows: the trials of a run loaded and split into training and
test trials, and one scored row per (filter, trial)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from torch import Tensor

from .metric import broad_errors
from .reader import BroadSequences, BroadTrial, load_broad, to_sequences


def _number(name: str) -> int:
    return int(name.split("_", 1)[0])


def _split(trials: Sequence[BroadTrial], train, test) -> tuple[list[BroadTrial], list[BroadTrial]]:
    def matches(trial: BroadTrial, selection) -> bool:
        for item in selection:
            if isinstance(item, (int, np.integer)) and _number(trial.name) == int(item):
                return True
            if isinstance(item, str) and (trial.name == item or trial.name.startswith(item + "_")):
                return True
        return False

    train_set = [t for t in trials if matches(t, train)]
    if test is None:
        test_set = [t for t in trials if not matches(t, train)]
    else:
        test_set = [t for t in trials if matches(t, test)]
    overlap = {t.name for t in train_set} & {t.name for t in test_set}
    if overlap:
        raise ValueError(f"test_trials: overlap with the training trials: {sorted(overlap)}")
    return train_set, test_set


def _row(
    filter_name: str,
    trial: BroadTrial,
    split: str,
    errors,
    index: int,
    rate_hz: float,
    seconds: float,
    raw=None,
) -> dict:
    values = errors.as_dict(index)
    extra = {}
    if raw is not None:
        extra = {
            f"{k}_no_offset_removal": v
            for k, v in raw.as_dict(index).items()
            if k != "heading_offset"
        }
    return {
        "filter": filter_name,
        "trial": trial.name,
        "groups": list(trial.groups),
        "split": split,
        "rate_hz": rate_hz,
        "total": values["total"],
        "heading": values["heading"],
        "inclination": values["inclination"],
        "heading_offset": values["heading_offset"],
        "scored_samples": int(errors.count[index]),
        "seconds": seconds,
        **extra,
    }


@dataclass
class _Trials:
    """The trials of one run, loaded and split.

    * ``train``: the training trials; ``everything``: the training then the test trials, the
      order of every filter's rows; ``split_of``: {trial name: ``"train"`` or ``"test"``}.
    * ``sequences``: every trial as one padded batch (``states`` [B, T, 4], ``actions``
      [B, T, 3], B = ``len(everything)``); ``train_sequences``: the training trials alone,
      padded likewise (None without any).
    """

    train: list[BroadTrial]
    everything: list[BroadTrial]
    split_of: dict[str, str]
    sequences: BroadSequences
    train_sequences: BroadSequences | None


def _load_trials(
    path,
    rate_hz: float,
    train_trials: Sequence[int | str],
    test_trials: Sequence[int | str] | None,
    *,
    needs_training: bool,
) -> _Trials:
    """The BROAD trials at ``path`` resampled to ``rate_hz``, split into training and test trials;
    ``needs_training``: refuse a split without training trials."""
    trials = load_broad(path, rate_hz=rate_hz, with_bias=True)
    train, test = _split(trials, train_trials, test_trials)
    if not train and needs_training:
        raise ValueError("train_trials: none of them is present in the data")
    everything = train + test
    return _Trials(
        train=train,
        everything=everything,
        split_of={t.name: "train" for t in train} | {t.name: "test" for t in test},
        sequences=to_sequences(everything, pad=True, with_bias=False),
        train_sequences=to_sequences(train, pad=True, with_bias=False) if train else None,
    )


def _score_rows(name: str, estimate: Tensor, data: _Trials, seconds: float) -> list[dict]:
    """One row per trial of the batched ``estimate`` [B, T, 4+] of the filter ``name`` over
    ``data.sequences``; ``seconds``, the filter's run time, is shared out evenly."""
    sequences, trials = data.sequences, data.everything
    errors = broad_errors(estimate, sequences.states, sequences.movement, sequences.valid)
    raw = broad_errors(
        estimate, sequences.states, sequences.movement, sequences.valid, remove_offset=False
    )
    share = seconds / len(trials)
    return [
        _row(name, trial, data.split_of[trial.name], errors, i, sequences.rate_hz, share, raw)
        for i, trial in enumerate(trials)
    ]
