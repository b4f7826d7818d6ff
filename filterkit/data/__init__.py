"""Sequence datasets on disk (HDF5, format 1) and their use for training.

* :func:`save_dataset` / :func:`load_dataset` -- write (atomically) and read-and-validate a file;
  the format is described in :mod:`filterkit.data.format` and ``docs/data-format.md``.
* :class:`Dataset` -- metadata and per-sequence :class:`SequenceRecord` s; ``to_sequences`` makes a
  batch :class:`~filterkit.sequences.Sequences`.
* :class:`NormalizationStats` -- per-feature mean/std from training sequences, JSON round trip.
* :class:`WindowDataset`, :func:`collate_windows`, :func:`windows_to_sequences` -- fixed-length
  windows for a ``torch.utils.data.DataLoader``.
* :func:`kfold_splits`, :func:`train_val_split` -- splits by whole sequence.
* :func:`fingerprint`, :func:`sequences_fingerprint` -- content hashes to store with a checkpoint.
* :class:`StateLayout`, :func:`layout_errors`, :func:`state_error` -- what the state columns are,
  and the scores by them.
* :class:`AngleEmbedding` -- declared angles as (sin, cos) pairs for the filters that learn.
* :func:`cut_trials`, :func:`padded_sequences`, :func:`window_batch`, :func:`window_split`, :func:`valid_steps` --
  recordings of any length as trials, padded test batches and training windows.
"""

from .angles import AngleEmbedding
from .dataset import Dataset
from .fingerprints import fingerprint, sequences_fingerprint
from .format import FORMAT_VERSION, DatasetMetadata, ModalityInfo, SequenceRecord
from .loader import load_dataset
from .normalization import FeatureStats, NormalizationStats
from .splits import kfold_splits, train_val_split
from .state_layout import LENGTH_UNITS_CM, StateLayout, layout_errors, state_error
from .trials import (
    PaddedSequences,
    WindowBatch,
    cut_trials,
    padded_sequences,
    valid_steps,
    window_batch,
    window_split,
)
from .windows import WindowDataset, collate_windows, windows_to_sequences
from .writer import save_dataset

__all__ = [
    "AngleEmbedding",
    "FORMAT_VERSION",
    "Dataset",
    "DatasetMetadata",
    "FeatureStats",
    "LENGTH_UNITS_CM",
    "PaddedSequences",
    "StateLayout",
    "WindowBatch",
    "cut_trials",
    "layout_errors",
    "state_error",
    "padded_sequences",
    "valid_steps",
    "window_batch",
    "window_split",
    "ModalityInfo",
    "NormalizationStats",
    "SequenceRecord",
    "WindowDataset",
    "collate_windows",
    "fingerprint",
    "sequences_fingerprint",
    "kfold_splits",
    "load_dataset",
    "save_dataset",
    "train_val_split",
    "windows_to_sequences",
]
