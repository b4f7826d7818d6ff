"""Options of the soft-robot experiments: data, folds and training budgets, in one record.

The defaults are sized for one CPU core (the whole suite in about 45 minutes);
:meth:`ExperimentConfig.paper` gives the paper's protocol (10 folds, 224x224 images, longer
budgets) for a machine that can afford it.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

from ...._checks import check_positive_int
from ..rendering import check_blend

MODALITIES = ("rgb", "depth", "imu")
"""The soft robot's modalities, in the order every table lists them."""


def _check_seconds(name: str, value: object) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0 < value < math.inf:
        raise ValueError(f"{name}: expected a positive number of seconds, got {value!r}")
    return float(value)


@dataclass(frozen=True)
class ExperimentConfig:
    """What every soft-robot experiment shares.

    Data
        ``trials`` trials of ``steps_per_trial`` frames at ``size`` x ``size`` pixels, simulated
        with ``seed`` (:func:`~filterkit.apps.softrobot.default_dataset`, cached);
        ``image_encoder`` 'small_cnn' or 'resnet18' for α-MDF and the fusion baselines.
    Folds
        ``folds`` (k) splits by whole trial (:func:`~filterkit.data.kfold_splits` with ``seed``);
        each fold trains on the other folds, a tenth of them held out for validation.
    Budgets (seconds per model and fold, wall-clock, validation included)
        ``pretrain_seconds`` (the differentiable filters' shared process model),
        ``learned_seconds`` (each of dEKF, DPF, dPF-M-lrn, dEnKF), ``latent_imu_seconds``
        (α-MDF with the IMU alone), ``latent_seconds`` (each all-modality model: the three
        fusion baselines, α-MDF, α-MDF without the mask). ``batch_size``, ``window`` and ``lr``
        are the training windows and AdamW's rate; ``eval_particles`` the particle count at test.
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
    image_encoder: str = "small_cnn"
    pretrain_seconds: float = 20.0
    learned_seconds: float = 35.0
    latent_imu_seconds: float = 45.0
    latent_seconds: float = 80.0
    batch_size: int = 16
    window: int = 20
    lr: float = 3e-3
    eval_particles: int = 100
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
        ):
            check_positive_int(name, getattr(self, name))
        if self.folds < 2:
            raise ValueError(f"folds: expected at least 2 folds, got {self.folds}")
        if self.trials < 2 * self.folds:
            raise ValueError(
                f"trials: expected at least 2 * folds = {2 * self.folds} trials, got {self.trials}"
            )
        if self.steps_per_trial < 8:
            raise ValueError(
                f"steps_per_trial: expected at least 8 frames (window N + 5), got {self.steps_per_trial}"
            )
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"seed: expected an integer >= 0, got {self.seed!r}")
        if self.image_encoder not in ("small_cnn", "resnet18"):
            raise ValueError(
                f"image_encoder: expected 'small_cnn' or 'resnet18', got {self.image_encoder!r}"
            )
        for name in (
            "pretrain_seconds",
            "learned_seconds",
            "latent_imu_seconds",
            "latent_seconds",
            "timing_seconds",
            "lr",
        ):
            _check_seconds(name, getattr(self, name))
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
        """The paper's protocol: 10 folds, 224x224 images through ResNet-18, ten times the budgets.

        200 trials (the paper recorded 12,000): the session holds the whole dataset in memory as
        float32, about 15 GB at this size, and simulating it takes about 5 minutes.
        """
        options: dict[str, Any] = dict(
            folds=10,
            trials=200,
            size=224,
            image_encoder="resnet18",
            pretrain_seconds=200.0,
            learned_seconds=350.0,
            latent_imu_seconds=450.0,
            latent_seconds=800.0,
            batch_size=64,
        )
        options.update(overrides)
        return cls(**options)

    def to_dict(self) -> dict[str, Any]:
        """A JSON-serialisable dict of every option."""
        data = asdict(self)
        data["blends"] = list(self.blends)
        return data
