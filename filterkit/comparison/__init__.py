"""Controlled comparisons: the same task, data and models; only the update rule changes.

* :mod:`.simulated` -- :func:`compare` on a built-in task (classical filters with the task's
  models beside learned ones trained under one protocol) and :func:`compare_over_wrong_model`
  (the gain swap over one wrong model);
* :mod:`.cross_validation`, :mod:`.folds`, :mod:`.fold_runs` -- :func:`compare_dataset`, cross-validated by sequence on a dataset file;
* :mod:`.scoring` -- the scores of one run and their aggregates over folds;
* :mod:`.table` -- the resulting table (markdown and JSON).
"""

from .cross_validation import DATASET_FILTERS, compare_dataset, dataset_sequences
from .fold_runs import REFERENCES
from .folds import DatasetSplit, dataset_splits, validation_windows
from .scoring import aggregate, aggregate_dataset, score
from .simulated import (
    ALL_FILTER_NAMES,
    compare,
    compare_over_wrong_model,
    latent_config_for,
    learned_setup_for,
    run_filter,
)
from .table import Comparison, ComparisonRow

__all__ = [
    "compare",
    "compare_dataset",
    "compare_over_wrong_model",
    "Comparison",
    "ComparisonRow",
    "score",
    "aggregate",
    "aggregate_dataset",
    "learned_setup_for",
    "latent_config_for",
    "run_filter",
    "dataset_sequences",
    "dataset_splits",
    "validation_windows",
    "DatasetSplit",
    "ALL_FILTER_NAMES",
    "DATASET_FILTERS",
    "REFERENCES",
]
