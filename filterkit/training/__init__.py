"""Training learned filters: one :class:`Trainer` for every :class:`Trainable` model.

* :class:`Trainable` -- the protocol a model implements: ``training_loss(batch, *, generator)``
  and ``config()``.
* :class:`TrainConfig`, :class:`CurriculumStage` -- optimiser, schedule, budget, windows,
  early stopping, curriculum.
* :class:`Trainer` -- ``fit(train, val)`` with checkpoints, exact resume and torchrun/DDP support;
  :class:`TrainHistory` is what it returns.
* :func:`load_checkpoint` -- rebuild a trained model from a checkpoint directory.
* :func:`mse_loss`, :func:`gaussian_nll_loss` -- losses for ``training_loss``.
* :func:`lr_factor`, :func:`sample_windows` -- the schedule and the window draw, for inspection.
"""

from .checkpoint import load_checkpoint
from .history import TrainHistory
from .losses import gaussian_nll_loss, mse_loss
from .schedules import lr_factor
from .train_config import CurriculumStage, TrainConfig
from .trainable import Trainable
from .trainer import Trainer
from .window_sampling import sample_windows

__all__ = [
    "CurriculumStage",
    "TrainConfig",
    "TrainHistory",
    "Trainable",
    "Trainer",
    "gaussian_nll_loss",
    "load_checkpoint",
    "lr_factor",
    "mse_loss",
    "sample_windows",
]
