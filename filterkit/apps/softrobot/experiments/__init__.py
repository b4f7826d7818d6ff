"""The paper's soft-robot experiments on the simulated arm (``docs/softrobot.md``, "Experiments").

* :class:`ExperimentConfig` -- data (the simulated arm or a dataset file), folds and step budgets
  (CPU defaults; ``.paper()`` for the full protocol).
* :class:`ExperimentSession` -- the dataset, k folds by trial, and the models each fold trains on first use.
* :data:`EXPERIMENTS`, :func:`run_experiment` -- Table 1 (IMU; all modalities), Table 2 (modality
  subsets), the mask ablation, concept drift, wall-clock per step.
* :func:`end_effector_error_cm`, :func:`orientation_error_deg`, :func:`pose_scores`,
  :func:`layout_scores` -- the scores (the arm's pose; any file's declared layout).
* :func:`markdown`, :func:`plot_concept_drift`, :data:`SECTIONS` -- the docs/results.md sections
  (:mod:`.report`; its parts :mod:`.report_sections`, :mod:`.report_setup`, :mod:`.report_cells`).
"""

from .evaluate import over_folds, run_filter, score_on_fold
from .experiment_config import MODALITIES, ExperimentConfig
from .report import SECTIONS, markdown, plot_concept_drift
from .runs import EXPERIMENTS, SUBSETS, run_experiment
from .scores import (
    end_effector_error_cm,
    layout_scores,
    orientation_error_deg,
    pose_scores,
)
from .session import GROUPS, ExperimentSession

__all__ = [
    "EXPERIMENTS",
    "GROUPS",
    "MODALITIES",
    "SECTIONS",
    "SUBSETS",
    "ExperimentConfig",
    "ExperimentSession",
    "end_effector_error_cm",
    "layout_scores",
    "markdown",
    "orientation_error_deg",
    "over_folds",
    "plot_concept_drift",
    "pose_scores",
    "run_experiment",
    "run_filter",
    "score_on_fold",
]
