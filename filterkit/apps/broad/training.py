"""Training the learned BROAD filters with filterkit's :class:`~filterkit.training.Trainer`.

:func:`train_learned_filter` builds a filter by name (:data:`LEARNED`), starts it at the tuned
classical noise parameters and trains it on random windows of the training trials (truncated
back-propagation through time, AdamW, a budget of optimiser steps with a wall-clock cap); :func:`build_learned` rebuilds one
from its ``config()`` (what a checkpoint's ``config.json`` stores under ``"model"``).
"""

from __future__ import annotations

import os
import time

import torch

from ...training import TrainConfig, Trainer
from .imu_models import NoiseParameters
from .learned import LearnedNoiseEKF, LearnedOrientationFilter, training_view
from .reader import BroadSequences

__all__ = [
    "LEARNED",
    "TRAIN_STEPS",
    "build_learned",
    "train_learned_filter",
    "DEFAULT_TRAINING",
    "ENSEMBLE_TRAINING",
]


def _registry() -> dict[str, type[LearnedOrientationFilter]]:
    # Imported here: the ensemble module imports learned, which must not import it back.
    from .orientation_ensembles import AxisWeightingFilter, LearnedNoiseEnKF

    return {"dekf": LearnedNoiseEKF, "denkf": LearnedNoiseEnKF, "weighting": AxisWeightingFilter}


LEARNED = ("dekf", "denkf", "weighting")
"""Names of the learned filters: dEKF with learned R, dEnKF with learned R, learned per-axis weighting."""

TRAIN_STEPS = {"dekf": 31, "denkf": 64, "weighting": 53}
"""Optimiser steps of each learned filter in the benchmark: what the earlier budget of 120 s of
wall clock gave on the default split (seed 0; ``benchmarks/results/broad.json`` before the
ensemble filters ran through the Filter). Fixed in steps, a result no longer depends on the
machine's load; wall clock (``max_seconds``) is only a cap."""

DEFAULT_TRAINING = TrainConfig(
    lr=1e-2,
    max_steps=TRAIN_STEPS["dekf"],
    max_seconds=1800.0,
    batch_size=64,
    window=500,
    grad_clip=1.0,
    progress=False,
)
"""The dEKF's training options: 64 windows of 10 s (at 50 Hz) per step, 31 steps (a 30 min cap).
Measured on the default split (50 Hz, 150 s of training, lr 1e-2): 10 s windows gave a test
total RMSE of 2.24 / 2.58 deg (undisturbed / disturbed), 20 s windows 2.21 / 3.00 (fewer steps in
the budget), 5 s windows with lr 3e-2 5.13 / 5.34 (short windows from the truth reward ignoring
the sensors; the benchmark's ``start_error=3`` starts them off the truth instead: 1.50 / 2.27
with 10 s windows)."""

ENSEMBLE_TRAINING = TrainConfig(
    lr=1e-2,
    max_steps=TRAIN_STEPS["denkf"],
    max_seconds=1800.0,
    batch_size=16,
    window=250,
    grad_clip=1.0,
    progress=False,
)
"""The ensemble filters' options: a step costs ~10x the dEKF's (E members per window, more
operations per time step), so fewer and shorter windows (16 of 5 s) per step; the benchmark
sets each filter's steps from :data:`TRAIN_STEPS`."""


def build_learned(config: dict) -> LearnedOrientationFilter:
    """A fresh (untrained) learned filter from its ``config()`` dict (``kind`` names the class)."""
    options = dict(config)
    kind = options.pop("kind", None)
    classes = _registry()
    if kind not in classes:
        raise ValueError(f"config['kind']: expected one of {sorted(classes)}, got {kind!r}")
    params = NoiseParameters(**options.pop("params")) if "params" in options else None
    rate = options.pop("rate_hz")
    return classes[kind](rate, params=params, **options)


def train_learned_filter(
    kind: str,
    train: BroadSequences,
    *,
    params: NoiseParameters | None = None,
    config: TrainConfig = DEFAULT_TRAINING,
    seed: int = 0,
    checkpoint_dir: str | os.PathLike[str] | None = None,
    options: dict | None = None,
    start_from: LearnedOrientationFilter | None = None,
) -> tuple[LearnedOrientationFilter, dict]:
    """Train the learned filter ``kind`` on the BROAD sequences ``train``; returns it and a record.

    Args:
        kind: one of :data:`LEARNED`.
        train: :class:`~filterkit.apps.broad.BroadSequences` of the training trials (cut to one length,
            ideally loaded ``with_bias=True`` so windows start with the reference bias).
        params: the tuned classical parameters the filter starts from.
        config: the :class:`~filterkit.training.TrainConfig`; its ``seed`` is replaced by ``seed``.
        seed: seeds the network's initialisation, the windows and the ensemble noise.
        checkpoint_dir: where the Trainer writes its checkpoint (e.g. under ``models/``); None: none.
        options: further constructor options of the filter (``ensemble_size``, ``hidden``, ...).
        start_from: a trained learned filter whose noise network (the learned R) this one starts
            from, e.g. the dEKF's for the ensemble filters; it must have the same ``hidden``.

    The record holds ``kind``, ``seed``, ``seconds``, ``steps``, the final losses, the filter's
    ``config()`` and the training options.
    """
    classes = _registry()
    if kind not in classes:
        raise ValueError(f"kind: expected one of {sorted(classes)}, got {kind!r}")
    torch.manual_seed(seed)
    model = classes[kind](train.rate_hz, params=params, **dict(options or {}))
    model.to(train.actions.dtype)
    if start_from is not None:
        model.noise_net.load_state_dict(start_from.noise_net.state_dict())
    run_config = TrainConfig.from_dict({**config.to_dict(), "seed": seed})
    trainer = Trainer(model, run_config, checkpoint_dir=checkpoint_dir)
    started = time.perf_counter()
    history = trainer.fit(training_view(train))
    record = {
        "kind": kind,
        "seed": seed,
        "started_from": None if start_from is None else start_from.kind,
        "seconds": time.perf_counter() - started,
        "steps": trainer.step,
        "stopped": history.stopped,
        "first_loss": history.loss[0] if history.loss else None,
        "last_losses": history.loss[-10:],
        "model": model.config(),
        "train": run_config.to_dict(),
    }
    model.eval()
    return model, record
