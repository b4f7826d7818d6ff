"""The data, folds and trained models that the soft-robot experiments share.

An :class:`ExperimentSession` loads (or simulates, once, into the cache) the dataset, splits it
into k folds by whole trial, and trains each *group* of models on a fold the first time an
experiment asks for it, so that running several experiments in one process trains every model
once. Inputs and states are normalised with the statistics of the fold's training trials
(:class:`~filterkit.data.NormalizationStats`: per feature, per image channel); estimates are
mapped back to metres before they are scored.
"""

from __future__ import annotations

import json
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import nn

from ....amdf import AlphaMDFConfig
from ....compare import NONLINEAR_INITIAL_ERROR_STD
from ....data import NormalizationStats, kfold_splits, load_dataset, train_val_split
from ....differentiable import LearnedSetup
from ....protocol import (
    ProtocolConfig,
    evaluation_view,
    train_latent_filters,
    train_learned_filters,
)
from ....sequences import Sequences
from ..generate import default_dataset
from .experiment_config import MODALITIES, ExperimentConfig

GROUPS: dict[str, tuple[str, ...]] = {
    "imu-learned": ("dekf", "dpf", "dpf-m-lrn", "denkf"),
    "imu-latent": ("amdf",),
    "all-latent": ("feature-fusion", "unimodal-fusion", "crossmodal-fusion", "amdf", "amdf-nomask"),
}
"""Models trained together on a fold: the differentiable filters over one shared process model
(IMU), α-MDF on the IMU, and the all-modality latent filters from one initialisation."""

GROUP_MODALITIES = {"imu-learned": ("imu",), "imu-latent": ("imu",), "all-latent": MODALITIES}


@dataclass(frozen=True)
class Fold:
    """One fold: trial indices to fit, to validate on and to test on, and the fit trials' statistics."""

    index: int
    fit: list[int]
    val: list[int]
    test: list[int]
    stats: NormalizationStats


def _index(ids: Sequence[int]) -> torch.Tensor:
    return torch.as_tensor(list(ids), dtype=torch.long)


def only_modalities(data: Sequences, modalities: Sequence[str]) -> Sequences:
    """``data`` with the observations (and masks) of ``modalities`` only."""
    return Sequences(
        states=data.states,
        observations={m: data.observations[m] for m in modalities},
        actions=data.actions,
        masks={m: data.masks[m] for m in modalities},
    )


class ExperimentSession:
    """Dataset, folds and lazily trained models of one experiment run.

    Args:
        config: the shared options.
        cache_dir: where datasets are cached (default :func:`~filterkit.apps.softrobot.default_cache_dir`).
        progress: tqdm bars while simulating and training.
        log: called with one line per event (training started and finished); None is silent.
    """

    def __init__(
        self,
        config: ExperimentConfig,
        *,
        cache_dir: str | Path | None = None,
        progress: bool = True,
        log: Callable[[str], None] | None = None,
    ) -> None:
        if not isinstance(config, ExperimentConfig):
            raise TypeError(f"config: expected an ExperimentConfig, got {type(config).__name__}")
        self.config = config
        self.cache_dir = cache_dir
        self.progress = progress
        self.log = log or (lambda message: None)
        self.path = self.dataset_path(0.0)
        self.dataset = load_dataset(self.path)
        self.raw = self.dataset.to_sequences(
            modalities=MODALITIES
        )  # [B, T, ...] float32, images [C, H, W]
        self.splits = kfold_splits(len(self.dataset), config.folds, seed=config.seed)
        self.folds = []
        for k, (train, test) in enumerate(self.splits):
            fit, val = train_val_split(train, 0.1, seed=config.seed + k)
            self.folds.append(
                Fold(k, fit, val, test, NormalizationStats.compute(self.dataset, fit))
            )
        self.training_seconds: dict[str, float] = {}
        self.training_runs: dict[str, dict] = {}
        self._models: dict[tuple[str, int], dict[str, nn.Module]] = {}

    def dataset_path(self, blend: float) -> Path:
        """The cached dataset of this configuration with the background ``blend`` (same trials, same physics)."""
        cfg = self.config
        return default_dataset(
            self.cache_dir,
            trials=cfg.trials,
            size=cfg.size,
            seed=cfg.seed,
            steps_per_trial=cfg.steps_per_trial,
            background_blend=blend,
            background_seed=cfg.background_seed,
            progress=self.progress,
        )

    @property
    def latent_window(self) -> int:
        """N, the true states that start a latent filter; every filter is scored from step N on."""
        return self.latent_config(GROUP_MODALITIES["all-latent"]).window

    def latent_config(self, modalities: Sequence[str]) -> AlphaMDFConfig:
        """α-MDF's CPU preset on the soft robot's state (7), actions (40) and ``modalities``."""
        shapes = {
            "rgb": [3, self.config.size, self.config.size],
            "depth": [1, self.config.size, self.config.size],
            "imu": self.raw.observations["imu"].shape[-1],
        }
        spec = {m: shapes[m] for m in modalities}
        states, actions = self.raw.states.shape[-1], self.raw.actions.shape[-1]
        # The paper's two-step loss on the ensemble mean: the training the results in
        # docs/results.md were measured with (the library default trains on whole windows).
        return AlphaMDFConfig.cpu(
            states,
            spec,
            actions,
            image_encoder=self.config.image_encoder,
            unroll=2,
            calibration_weight=0.0,
        )

    def protocol(self, fold: int, *, train_seconds: float) -> ProtocolConfig:
        """The training protocol of ``fold`` (seed ``seed + fold``) with a per-model budget.

        Training windows are cut to the trial length when trials are shorter than ``window``.
        """
        cfg = self.config
        return ProtocolConfig(
            train_seconds=train_seconds,
            pretrain_seconds=cfg.pretrain_seconds,
            batch_size=cfg.batch_size,
            window=min(cfg.window, self.raw.steps),
            lr=cfg.lr,
            seed=cfg.seed + fold,
            eval_particles=cfg.eval_particles,
            progress=self.progress,
        )

    def sequences(
        self, fold: int, part: str, *, raw: Sequences | None = None, normalized: bool = True
    ) -> Sequences:
        """Trials of ``part`` ('fit', 'val' or 'test') of ``fold``, normalised with its statistics.

        ``raw`` replaces the session's data (a drifted copy of the same trials); ``normalized=False``
        returns them in their units.
        """
        if part not in ("fit", "val", "test"):
            raise ValueError(f"part: expected 'fit', 'val' or 'test', got {part!r}")
        chosen = (self.raw if raw is None else raw).select(_index(getattr(self.folds[fold], part)))
        return self.folds[fold].stats.normalize_sequences(chosen) if normalized else chosen

    def models(self, group: str, fold: int) -> dict[str, nn.Module]:
        """The trained models of ``group`` (a key of :data:`GROUPS`) on ``fold``, trained on first use."""
        if group not in GROUPS:
            raise ValueError(f"group: expected one of {', '.join(GROUPS)}, got {group!r}")
        key = (group, fold)
        if key not in self._models:
            self._models[key] = self._train(group, fold)
        return self._models[key]

    def _train(self, group: str, fold: int) -> dict[str, nn.Module]:
        cfg, modalities = self.config, GROUP_MODALITIES[group]
        fit = only_modalities(self.sequences(fold, "fit"), modalities)
        val = only_modalities(self.sequences(fold, "val"), modalities)
        names = list(GROUPS[group])
        self.log(f"fold {fold}: training {group} ({', '.join(names)}) on {fit.batch_size} trials")
        start = time.perf_counter()
        # The trainers' checkpoint histories, in a temporary folder, tell how many optimiser steps
        # each model got within its budget (the protocol functions return only the models).
        scratch = tempfile.TemporaryDirectory(prefix="filterkit-softrobot-")
        if group == "imu-learned":
            protocol = self.protocol(fold, train_seconds=cfg.learned_seconds)
            # As for the nonlinear built-in tasks: windows start off the truth (normalised units), so
            # the sensor side learns to correct a wrong start.
            setup = LearnedSetup(
                state_dim=fit.states.shape[-1],
                modalities={"imu": fit.observations["imu"].shape[-1]},
                action_dim=fit.actions.shape[-1],
                initial_error_std=NONLINEAR_INITIAL_ERROR_STD,
            )
            trained = train_learned_filters(
                names, setup, fit, val, protocol, checkpoint_root=scratch.name
            )
            models: dict[str, nn.Module] = {
                name: evaluation_view(model, protocol) for name, model in trained.items()
            }
        else:
            seconds = cfg.latent_imu_seconds if group == "imu-latent" else cfg.latent_seconds
            protocol = self.protocol(fold, train_seconds=seconds)
            config = self.latent_config(modalities)
            models = dict(
                train_latent_filters(
                    names, config, fit, val, protocol, checkpoint_root=scratch.name
                )
            )
        elapsed = time.perf_counter() - start
        with scratch:
            for name in names:
                history = json.loads((Path(scratch.name) / name / "history.json").read_text())
                self.training_runs[f"{group}/fold{fold}/{name}"] = {
                    "steps": history["step"][-1] if history["step"] else 0,
                    "seconds": history["time"][-1] if history["time"] else 0.0,
                    "best_step": history["best_step"],
                    "best_val_loss": history["best_val_loss"],
                    "stopped": history["stopped"],
                }
        self.training_seconds[f"{group}/fold{fold}"] = elapsed
        self.log(f"fold {fold}: {group} trained in {elapsed:.0f} s")
        for model in models.values():
            model.eval()
        return models

    def describe(self) -> dict:
        """What a results file records: the options, the dataset, the folds, the training times so far
        (per group and fold) and each model's run (optimiser steps, seconds, best validation step)."""
        return {
            "config": self.config.to_dict(),
            "seed": self.config.seed,
            "dataset": str(self.path),
            "trials": len(self.dataset),
            "folds": [{"fit": f.fit, "val": f.val, "test": f.test} for f in self.folds],
            "groups": {name: list(members) for name, members in GROUPS.items()},
            "training_seconds": dict(self.training_seconds),
            "training_runs": dict(self.training_runs),
        }
