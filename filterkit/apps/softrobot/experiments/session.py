"""The data, folds and trained models that the soft-robot experiments share.

An :class:`ExperimentSession` loads (or simulates, once, into the cache) the dataset, or reads
the dataset file its config names, splits it into k folds by whole trial, and trains each
*group* of models on a fold the first time an experiment asks for it, so that running several
experiments in one process trains every model once. Inputs and states are normalised with the
statistics of the fold's training trials (:class:`~filterkit.data.NormalizationStats`: per
feature, per image channel), declared angles are filtered as (sin, cos) pairs
(:class:`~filterkit.data.AngleEmbedding`); estimates are mapped back to the file's units before
they are scored by its declared state layout.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import Tensor, nn

from ....amdf import AlphaMDFConfig
from ....data import (
    AngleEmbedding,
    Dataset,
    NormalizationStats,
    StateLayout,
    cut_trials,
    kfold_splits,
    load_dataset,
    train_val_split,
)
from ....differentiable import LearnedSetup
from ....protocol import (
    ProtocolConfig,
    evaluation_view,
    train_latent_filters,
    train_learned_filters,
)
from ....sequences import Sequences
from ..dataset_cache import default_dataset
from .experiment_config import MIN_TRIAL_STEPS, MODALITIES, ExperimentConfig
from .scores import POSE_LAYOUT, layout_scores


def home_relative(path: Path) -> str:
    """``path`` as written in a results file: ``~/...`` under the home folder (the simulated
    arm's cache), so that results kept in a repository name no one's machine."""
    try:
        return "~/" + Path(path).resolve().relative_to(Path.home().resolve()).as_posix()
    except ValueError:
        return str(path)


GROUPS: dict[str, tuple[str, ...]] = {
    "imu-learned": ("dekf", "dpf", "dpf-m-lrn", "denkf"),
    "imu-latent": ("amdf",),
    "all-latent": ("feature-fusion", "unimodal-fusion", "crossmodal-fusion", "amdf", "amdf-nomask"),
}
"""Models trained together on a fold: the differentiable filters over one shared process model
(IMU), α-MDF on the IMU, and the all-modality latent filters from one initialisation."""

IMU = "imu"
"""The modality of the IMU-only groups (Table 1, IMU only)."""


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


def full_length_trials(dataset: Dataset, window: int, stride: int | None) -> tuple[Dataset, int]:
    """``dataset``'s recordings cut into trials of ``window`` steps ``stride`` apart
    (:func:`~filterkit.data.cut_trials`), the full-length ones only (the harness stacks trials
    of one length), and the number of recorded steps that no kept trial holds."""
    trials = cut_trials(dataset, window, stride=stride)
    kept = [record for record in trials.records if record.steps == window]
    if not kept:
        raise ValueError(
            f"trial_window: no recording holds {window} steps, got lengths {dataset.lengths}"
        )
    stride = window if stride is None else stride
    covered = 0
    for record in dataset.records:
        starts = range(0, record.steps - window + 1, stride)
        covered += (len(starts) - 1) * min(stride, window) + window if starts else 0
    left_out = sum(dataset.lengths) - covered
    return Dataset(trials.metadata, kept), left_out


class ExperimentSession:
    """Dataset, folds and lazily trained models of one experiment run.

    Args:
        config: the shared options; ``config.data`` names a dataset file to use instead of the
            simulated arm.
        cache_dir: where simulated datasets are cached (default
            :func:`~filterkit.apps.softrobot.default_cache_dir`).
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
        self.path = self.dataset_path(0.0) if config.data is None else Path(config.data)
        recorded = load_dataset(self.path)
        self.left_out_steps = 0
        if config.trial_window is not None:
            recorded, self.left_out_steps = full_length_trials(
                recorded, config.trial_window, config.trial_stride
            )
        # How the state columns are scored: as the file declares them; the simulated arm's
        # state is its tip pose even in a cached file written before generated files declared it.
        declared = StateLayout.from_metadata(recorded.metadata)
        simulated_undeclared = config.data is None and not declared.position
        self.layout = POSE_LAYOUT if simulated_undeclared else declared
        self.embedding = AngleEmbedding.from_layout(self.layout)
        self.dataset = self.embedding.embed_dataset(recorded)
        self.modalities = self._choose_modalities(recorded)
        lengths = sorted(set(recorded.lengths))
        if len(lengths) > 1:
            raise ValueError(
                f"data: expected trials of equal length in {self.path}, got lengths {lengths}; "
                "cut the recordings into trials (trial_window, --trial-window; "
                "filterkit.data.cut_trials)"
            )
        if lengths[0] < MIN_TRIAL_STEPS:
            raise ValueError(
                f"data: expected trials of at least {MIN_TRIAL_STEPS} steps (window N + 5) in "
                f"{self.path}, got {lengths[0]}"
            )
        if len(recorded) < 2 * config.folds:
            raise ValueError(
                f"data: expected at least 2 * folds = {2 * config.folds} trials in {self.path}, "
                f"got {len(recorded)}"
            )
        # [B, T, ...] float32, images [C, H, W]
        self.raw = self.dataset.to_sequences(modalities=self.modalities)
        self.splits = kfold_splits(len(self.dataset), config.folds, seed=config.seed)
        self.folds = []
        for k, (train, test) in enumerate(self.splits):
            fit, val = train_val_split(train, 0.1, seed=config.seed + k)
            stats = self.embedding.fix_stats(NormalizationStats.compute(self.dataset, fit))
            self.folds.append(Fold(k, fit, val, test, stats))
        self.training_seconds: dict[str, float] = {}
        self.training_runs: dict[str, dict] = {}
        self._models: dict[tuple[str, int], dict[str, nn.Module]] = {}

    def _choose_modalities(self, dataset: Dataset) -> tuple[str, ...]:
        """``config.modalities`` (checked against the data) or every modality of the data; the
        soft robot's own come first, in the order every table lists them."""
        present = dataset.modalities
        wanted = self.config.modalities or present
        missing = [m for m in wanted if m not in present]
        if missing:
            raise ValueError(
                f"modalities: expected names among {list(present)} (the modalities of "
                f"{self.path}), got {missing}"
            )
        known = [m for m in MODALITIES if m in wanted]
        return (*known, *(m for m in wanted if m not in known))

    @property
    def is_simulated(self) -> bool:
        """Whether the data is the simulated arm (not a file named in the config)."""
        return self.config.data is None

    def dataset_path(self, blend: float) -> Path:
        """The cached dataset of this configuration with the background ``blend`` (same trials, same physics)."""
        cfg = self.config
        if cfg.data is not None:
            raise ValueError(
                f"blend: re-rendered backgrounds exist for the simulated arm only, not for the "
                f"file {cfg.data}"
            )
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

    def group_modalities(self, group: str) -> tuple[str, ...]:
        """The modalities ``group`` trains and is tested on: the IMU for the IMU groups, every
        modality of the session for 'all-latent'."""
        if group not in GROUPS:
            raise ValueError(f"group: expected one of {', '.join(GROUPS)}, got {group!r}")
        if group == "all-latent":
            return self.modalities
        if IMU not in self.modalities:
            raise ValueError(
                f"modalities: {group} trains on the {IMU!r} modality, expected it among the "
                f"session's, got {list(self.modalities)}"
            )
        return (IMU,)

    @property
    def latent_window(self) -> int:
        """N, the true states that start a latent filter; every filter is scored from step N on."""
        return self.latent_config(self.modalities).window

    def latent_config(self, modalities: Sequence[str]) -> AlphaMDFConfig:
        """α-MDF's CPU preset on the state, the actions and ``modalities`` of the data (vectors
        by their width, images by their [C, H, W]); the paper's two-step loss unless the config
        turns it off (``paper_latent_loss``)."""
        spec = {
            m: list(obs.shape[2:]) if obs.dim() == 5 else obs.shape[-1]
            for m, obs in self.raw.observations.items()
            if m in modalities
        }
        states = self.raw.states.shape[-1]
        actions = 0 if self.raw.actions is None else self.raw.actions.shape[-1]
        # The paper's two-step loss on the ensemble mean: the training the results in
        # docs/results.md were measured with (the library default trains on whole windows).
        loss = dict(unroll=2, calibration_weight=0.0) if self.config.paper_latent_loss else {}
        return AlphaMDFConfig.cpu(
            states, spec, actions, image_encoder=self.config.image_encoder, **loss
        )

    def protocol(self, fold: int, *, steps: int, seconds: float | None) -> ProtocolConfig:
        """The training protocol of ``fold`` (seed ``seed + fold``): ``steps`` optimiser steps per
        model, capped at ``seconds`` of wall clock when not None.

        Training windows are cut to the trial length when trials are shorter than ``window``.
        """
        cfg = self.config
        return ProtocolConfig(
            train_seconds=seconds,
            train_steps=steps,
            pretrain_seconds=cfg.pretrain_seconds,
            pretrain_steps=cfg.pretrain_steps,
            batch_size=cfg.batch_size,
            window=min(cfg.window, self.raw.steps),
            lr=cfg.lr,
            seed=cfg.seed + fold,
            eval_particles=cfg.eval_particles,
            progress=self.progress,
            match_innovations=cfg.match_innovations,
        )

    def sequences(
        self, fold: int, part: str, *, raw: Sequences | None = None, normalized: bool = True
    ) -> Sequences:
        """Trials of ``part`` ('fit', 'val' or 'test') of ``fold``, normalised with its statistics.

        ``raw`` replaces the session's data (a drifted copy of the same trials); ``normalized=False``
        returns them in their units (angles as their (sin, cos) pairs; see :meth:`states`).
        """
        if part not in ("fit", "val", "test"):
            raise ValueError(f"part: expected 'fit', 'val' or 'test', got {part!r}")
        chosen = (self.raw if raw is None else raw).select(_index(getattr(self.folds[fold], part)))
        return self.folds[fold].stats.normalize_sequences(chosen) if normalized else chosen

    def states(self, filtered: Tensor, *, fold: int | None = None) -> Tensor:
        """States [..., D] in the file's columns and units from ``filtered`` [..., D + k] as the
        filters see them: denormalised with ``fold``'s statistics when a fold is given, each
        angle restored from its (sin, cos) pair."""
        if fold is not None:
            filtered = self.folds[fold].stats.denormalize("state", filtered)
        return self.embedding.restore(filtered)

    def scores(self, estimate: Tensor, truth: Tensor) -> dict[str, float]:
        """The experiments' scores of ``estimate`` against ``truth`` [..., D] (file columns and
        units) by the data's declared layout (:func:`~.metrics.layout_scores`)."""
        return layout_scores(estimate, truth, layout=self.layout)

    def models(self, group: str, fold: int) -> dict[str, nn.Module]:
        """The trained models of ``group`` (a key of :data:`GROUPS`) on ``fold``, trained on first use."""
        modalities = self.group_modalities(group)
        key = (group, fold)
        if key not in self._models:
            self._models[key] = self._train(group, fold, modalities)
        return self._models[key]

    def _train(self, group: str, fold: int, modalities: tuple[str, ...]) -> dict[str, nn.Module]:
        cfg = self.config
        fit = only_modalities(self.sequences(fold, "fit"), modalities)
        val = only_modalities(self.sequences(fold, "val"), modalities)
        names = list(GROUPS[group])
        self.log(f"fold {fold}: training {group} ({', '.join(names)}) on {fit.batch_size} trials")
        start = time.perf_counter()
        records: dict[str, dict] = {}  # optimiser steps and seconds of every training run
        if group == "imu-learned":
            protocol = self.protocol(fold, steps=cfg.learned_steps, seconds=cfg.learned_seconds)
            # Windows start off the truth (normalised units), so that the sensor side learns to
            # correct a wrong start, as for the nonlinear built-in tasks.
            setup = LearnedSetup(
                state_dim=fit.states.shape[-1],
                modalities={m: fit.observations[m].shape[-1] for m in modalities},
                action_dim=0 if fit.actions is None else fit.actions.shape[-1],
                initial_error_std=cfg.initial_error_std,
            )
            trained = train_learned_filters(names, setup, fit, val, protocol, records=records)
            models: dict[str, nn.Module] = {
                name: evaluation_view(model, protocol) for name, model in trained.items()
            }
        else:
            imu_only = group == "imu-latent"
            protocol = self.protocol(
                fold,
                steps=cfg.latent_imu_steps if imu_only else cfg.latent_steps,
                seconds=cfg.latent_imu_seconds if imu_only else cfg.latent_seconds,
            )
            config = self.latent_config(modalities)
            # The covariance scale is fitted on the validation trials, as the learned filters'.
            trained = train_latent_filters(
                names, config, fit, val, protocol, records=records, calibration=val
            )
            models = dict(trained)
        elapsed = time.perf_counter() - start
        for name, record in records.items():
            self.training_runs[f"{group}/fold{fold}/{name}"] = record
        self.training_seconds[f"{group}/fold{fold}"] = elapsed
        self.log(f"fold {fold}: {group} trained in {elapsed:.0f} s")
        for model in models.values():
            model.eval()
        return models

    def source(self) -> dict:
        """What the data is: a simulated arm (its options) or a file (path, rate, sequences and
        their length, modalities, state columns and units, the declared layout)."""
        meta = self.dataset.metadata
        shapes = {
            m: list(obs.shape[2:]) if obs.dim() == 5 else [obs.shape[-1]]
            for m, obs in self.raw.observations.items()
        }
        return {
            "kind": "simulated" if self.is_simulated else "file",
            "path": home_relative(self.path),
            "rate_hz": meta.rate_hz,
            "sequences": len(self.dataset),
            "steps": self.raw.steps,
            "modalities": shapes,
            "state_names": list(self.layout.names),
            "state_units": None if self.layout.units is None else list(self.layout.units),
            "layout": self.layout.to_dict(),
            "filtered_state": list(meta.state_names),
            "trial_window": self.config.trial_window,
            "trial_stride": self.config.trial_stride,
            "left_out_steps": self.left_out_steps,
        }

    def describe(self) -> dict:
        """What a results file records: the options, the data source, the folds, the training
        times so far (per group and fold) and each model's run (optimiser steps, seconds, best
        validation step and loss; ``<group>/fold<k>/process_model`` for the pre-training)."""
        return {
            "config": self.config.to_dict(),
            "seed": self.config.seed,
            "dataset": home_relative(self.path),
            "source": self.source(),
            "trials": len(self.dataset),
            "folds": [{"fit": f.fit, "val": f.val, "test": f.test} for f in self.folds],
            "groups": {name: list(members) for name, members in GROUPS.items()},
            "training_seconds": dict(self.training_seconds),
            "training_runs": dict(self.training_runs),
        }
