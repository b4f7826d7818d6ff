"""Options of the soft-robot experiments: data, folds and training budgets, in one record.

The defaults are sized for one CPU core (the whole suite in about 45 minutes);
:meth:`ExperimentConfig.paper` gives the paper's protocol (10 folds, 224x224 images, longer
budgets) for a machine that can afford it. Budgets are optimiser steps, so that a seeded run
repeats on a CPU whatever the machine's load; wall-clock seconds are only optional caps.
"""

from __future__ import annotations

import math
import os
from dataclasses import asdict, dataclass
from typing import Any

from ...._checks import check_positive_int
from ..rendering import check_blend

MODALITIES = ("rgb", "depth", "imu")
"""The soft robot's modalities, in the order every table lists them."""


def _check_positive(name: str, value: object, what: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0 < value < math.inf:
        raise ValueError(f"{name}: expected a positive {what}, got {value!r}")
    return float(value)


MIN_TRIAL_STEPS = 8
"""The shortest trial the experiments take: the latent window N = 3 and five steps to score."""

STEP_BUDGETS = ("pretrain_steps", "learned_steps", "latent_imu_steps", "latent_steps")
"""The optimiser-step budget of each kind of model, in the order of :data:`SECONDS_CAPS`."""
SECONDS_CAPS = ("pretrain_seconds", "learned_seconds", "latent_imu_seconds", "latent_seconds")
"""The optional wall-clock cap beside each step budget."""


@dataclass(frozen=True)
class ExperimentConfig:
    """What every soft-robot experiment shares.

    Data
        ``data`` None: ``trials`` trials of ``steps_per_trial`` frames at ``size`` x ``size``
        pixels, simulated with ``seed`` (:func:`~filterkit.apps.softrobot.default_dataset`,
        cached). ``data`` a path: that file in filterkit's format (``docs/data-format.md``),
        equal-length sequences, scored by the state layout it declares (``trials``, ``size`` and
        ``steps_per_trial`` are then unused); ``trial_window`` (and ``trial_stride``, default the
        window) first cut its recordings, of any lengths, into trials of that many steps
        (:func:`~filterkit.data.cut_trials`), keeping the full-length ones (the report counts
        the steps of the shorter tails left out). ``modalities``: the ones to use (None: all in
        the data). ``image_encoder`` 'small_cnn' or 'resnet18' for α-MDF and the fusion baselines.
    Folds
        ``folds`` (k) splits by whole trial (:func:`~filterkit.data.kfold_splits` with ``seed``);
        each fold trains on the other folds, a tenth of them held out for validation.
    Budgets (optimiser steps per model and fold)
        ``pretrain_steps`` (the differentiable filters' shared process model),
        ``learned_steps`` (each of dEKF, DPF, dPF-M-lrn, dEnKF), ``latent_imu_steps`` (α-MDF
        with the IMU alone), ``latent_steps`` (each all-modality model: the three fusion
        baselines, α-MDF, α-MDF without the mask). Each ``*_seconds`` beside them is an optional
        wall-clock cap (None: none; a cap that ends a run early makes it depend on the machine).
        ``batch_size``, ``window`` and ``lr`` are the training windows and AdamW's rate;
        ``eval_particles`` the particle count at test.
    Training details
        ``initial_error_std``: the differentiable filters' training windows (and test runs)
        start this far off the true state, in normalised units
        (:class:`~filterkit.differentiable.LearnedSetup`); ``paper_latent_loss``: α-MDF and the
        fusion baselines train with the paper's two-step loss on the ensemble mean (the
        documented results), False for :meth:`AlphaMDFConfig.cpu <filterkit.amdf.AlphaMDFConfig.cpu>`'s
        default (whole windows, spread calibration), as ``compare --data`` trains them;
        ``match_innovations``: the differentiable filters' covariances, scaled on the
        validation trials, also matched to their innovations
        (:class:`~filterkit.protocol.ProtocolConfig`; off for the documented results).
    Concept drift
        ``blends``: background blends of the re-rendered test trials (picture ``background_seed``).
    Wall-clock
        ``timing_steps`` steps per timed call (batch 1) and ``timing_seconds`` for all rounds.
    """

    folds: int = 3
    seed: int = 0
    trials: int = 60
    size: int = 64
    steps_per_trial: int = 90
    data: str | os.PathLike[str] | None = None
    trial_window: int | None = None
    trial_stride: int | None = None
    modalities: tuple[str, ...] | None = None
    image_encoder: str = "small_cnn"
    pretrain_steps: int = 500
    learned_steps: int = 450
    latent_imu_steps: int = 2000
    latent_steps: int = 600
    pretrain_seconds: float | None = None
    learned_seconds: float | None = None
    latent_imu_seconds: float | None = None
    latent_seconds: float | None = None
    batch_size: int = 16
    window: int = 20
    lr: float = 3e-3
    eval_particles: int = 100
    initial_error_std: float = 0.5
    paper_latent_loss: bool = True
    match_innovations: bool = False
    blends: tuple[float, ...] = (0.0, 0.25, 0.5, 0.75, 1.0)
    background_seed: int = 1
    timing_steps: int = 30
    timing_seconds: float = 60.0

    def __post_init__(self) -> None:
        for name in (
            "folds",
            "trials",
            "size",
            "steps_per_trial",
            "batch_size",
            "window",
            "eval_particles",
            "timing_steps",
            *STEP_BUDGETS,
        ):
            check_positive_int(name, getattr(self, name))
        if not isinstance(self.match_innovations, bool):
            raise ValueError(
                f"match_innovations: expected True or False, got {self.match_innovations!r}"
            )
        if self.folds < 2:
            raise ValueError(f"folds: expected at least 2 folds, got {self.folds}")
        if self.trials < 2 * self.folds:
            raise ValueError(
                f"trials: expected at least 2 * folds = {2 * self.folds} trials, got {self.trials}"
            )
        if self.steps_per_trial < MIN_TRIAL_STEPS:
            raise ValueError(
                f"steps_per_trial: expected at least {MIN_TRIAL_STEPS} frames (window N + 5), "
                f"got {self.steps_per_trial}"
            )
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"seed: expected an integer >= 0, got {self.seed!r}")
        if self.image_encoder not in ("small_cnn", "resnet18"):
            raise ValueError(
                f"image_encoder: expected 'small_cnn' or 'resnet18', got {self.image_encoder!r}"
            )
        for name in SECONDS_CAPS:
            if getattr(self, name) is not None:
                _check_positive(name, getattr(self, name), "number of seconds or None")
        _check_positive("timing_seconds", self.timing_seconds, "number of seconds")
        _check_positive("lr", self.lr, "learning rate")
        if (
            isinstance(self.initial_error_std, bool)
            or not isinstance(self.initial_error_std, (int, float))
            or not 0 <= self.initial_error_std < math.inf
        ):
            raise ValueError(
                f"initial_error_std: expected a finite number >= 0, got {self.initial_error_std!r}"
            )
        if not isinstance(self.paper_latent_loss, bool):
            raise ValueError(
                f"paper_latent_loss: expected True or False, got {self.paper_latent_loss!r}"
            )
        for name in ("trial_window", "trial_stride"):
            if getattr(self, name) is not None:
                check_positive_int(name, getattr(self, name))
        if self.trial_window is not None and self.trial_window < MIN_TRIAL_STEPS:
            raise ValueError(
                f"trial_window: expected at least {MIN_TRIAL_STEPS} steps (window N + 5), got "
                f"{self.trial_window}"
            )
        if self.trial_stride is not None and self.trial_window is None:
            raise ValueError("trial_stride: expected it with a trial_window, got no trial_window")
        if self.trial_window is not None and self.data is None:
            raise ValueError(
                "trial_window: expected it with a data file (the simulated arm's trials are "
                "already of equal length), got data=None"
            )
        if self.data is not None:
            if not isinstance(self.data, (str, os.PathLike)):
                raise ValueError(f"data: expected a file path or None, got {self.data!r}")
            object.__setattr__(self, "data", os.fspath(self.data))  # JSON-serialisable
        if self.modalities is not None:
            if isinstance(self.modalities, str) or not all(
                isinstance(m, str) for m in self.modalities
            ):
                raise ValueError(
                    f"modalities: expected a tuple of modality names or None, got {self.modalities!r}"
                )
            if not self.modalities:
                raise ValueError("modalities: expected at least one modality name, got none")
            object.__setattr__(self, "modalities", tuple(self.modalities))
        try:
            blends = tuple(check_blend(b) for b in self.blends)
        except (TypeError, ValueError):
            blends = ()
        if not blends or 0.0 not in blends:
            raise ValueError(
                f"blends: expected a list of blends in [0, 1] including 0 (the training background), got {self.blends!r}"
            )
        object.__setattr__(self, "blends", tuple(sorted(set(blends))))

    @classmethod
    def paper(cls, **overrides: Any) -> ExperimentConfig:
        """The paper's protocol: 10 folds, 224x224 images through ResNet-18, ten times the step budgets.

        200 trials (the paper recorded 12,000): the session holds the whole dataset in memory as
        float32, about 15 GB at this size, and simulating it takes about 5 minutes.
        """
        options: dict[str, Any] = dict(
            folds=10,
            trials=200,
            size=224,
            image_encoder="resnet18",
            **{name: 10 * getattr(cls, name) for name in STEP_BUDGETS},
            batch_size=64,
        )
        options.update(overrides)
        return cls(**options)

    def to_dict(self) -> dict[str, Any]:
        """A JSON-serialisable dict of every option."""
        data = asdict(self)
        data["blends"] = list(self.blends)
        data["modalities"] = None if self.modalities is None else list(self.modalities)
        return data
