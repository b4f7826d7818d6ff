"""The BROAD benchmark's runs: each kind of filter (learned, classical, gyroscope only, VQF) run
over the trials of a run and scored, and the loop that runs the chosen filters in their order."""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass

import torch

from .benchmark_rows import _row, _score_rows, _Trials
from .imu_models import NoiseParameters, initial_orientation, integrate_gyroscope
from .metric import broad_errors
from .orientation_filters import make_quaternion_filter
from .reader import to_sequences
from .training import DEFAULT_TRAINING, ENSEMBLE_TRAINING, LEARNED, train_learned_filter
from .tuning import tune_noise
from .vqf_peer import run_vqf, vqf_available, vqf_version


@dataclass(frozen=True)
class _LearnedOptions:
    """How the learned filters train and run: :func:`run_broad_benchmark`'s arguments of the same
    names, ``train_steps`` completed from :data:`~filterkit.apps.broad.training.TRAIN_STEPS`."""

    train_steps: Mapping[str, int]
    train_seconds: float
    ensemble_size: int
    train_ensemble_size: int
    seed: int
    checkpoint_root: str | os.PathLike[str] | None
    verbose: bool
    start_error: float


def _learned_rows(
    name: str,
    data: _Trials,
    trained: dict,
    params: NoiseParameters | None,
    options: _LearnedOptions,
) -> list[dict]:
    """Train the learned filter ``name`` on ``data.train`` from the classical ``params`` (into
    ``trained``, where the ensemble filters find the dEKF to start from), score it on every trial."""
    config = DEFAULT_TRAINING if name == "dekf" else ENSEMBLE_TRAINING
    config = type(config).from_dict(
        {
            **config.to_dict(),
            "max_steps": int(options.train_steps[name]),
            "max_seconds": float(options.train_seconds),
            "progress": options.verbose,
        }
    )
    seed, root = options.seed, options.checkpoint_root
    folder = None if root is None else f"{root}/{name}-seed{seed}"
    constructor = {"start_error": options.start_error} | (
        {} if name == "dekf" else {"ensemble_size": options.train_ensemble_size}
    )
    # Cut to the shortest training trial: windows must not fall into padding.
    model, record = train_learned_filter(
        name,
        to_sequences(data.train),
        params=params,
        config=config,
        seed=seed,
        checkpoint_dir=folder,
        options=constructor,
        start_from=trained.get("dekf") if name != "dekf" else None,
    )
    trained[name] = model
    if name != "dekf":
        # The learned parts do not depend on the ensemble size: evaluate with more members.
        model.ensemble_size = record["evaluation_ensemble_size"] = options.ensemble_size
    sequences = data.sequences
    started = time.perf_counter()
    with torch.no_grad():
        result = model(
            sequences.observations,
            actions=sequences.actions,
            masks=sequences.masks,
            generator=torch.Generator().manual_seed(seed),
        )
    record["evaluation_seconds"] = time.perf_counter() - started
    rows = _score_rows(name, result.means, data, record["evaluation_seconds"])
    rows[0]["training"] = record
    return rows


def _classical_rows(
    name: str,
    data: _Trials,
    chosen: dict[str, NoiseParameters],
    schedules: Mapping[str, Sequence[float]],
    *,
    tune: bool,
    rate_hz: float,
    verbose: bool,
) -> list[dict]:
    """The EKF or the UKF (``name``) with the parameters in ``chosen``, tuned on the training
    trials first (into ``chosen``) when ``tune`` and none are there; its run time includes the
    tuning, and its first row carries the parameters and the search history."""
    started = time.perf_counter()
    history = None
    if name not in chosen and tune:
        start = chosen.get("ekf") if name == "ukf" else None
        rounds = 2 if name == "ekf" else 1
        chosen[name], history = tune_noise(
            name,
            data.train_sequences,
            start=start,
            steps=schedules[name],
            rounds_per_step=rounds,
            verbose=verbose,
        )
    filt = make_quaternion_filter(name, rate_hz, chosen.get(name))
    sequences = data.sequences
    with torch.no_grad():
        result = filt(sequences.observations, actions=sequences.actions, masks=sequences.masks)
    rows = _score_rows(name, result.means, data, time.perf_counter() - started)
    first = rows[0]
    first["params"] = asdict(chosen.get(name) or NoiseParameters())
    first["params"] = {k: float(v) for k, v in first["params"].items()}
    if history is not None:
        first["tuning"] = history
    return rows


def _gyro_rows(data: _Trials, rate_hz: float) -> list[dict]:
    """The gyroscope integrated from the orientation of the first second's accelerometer and
    magnetometer readings, scored on every trial."""
    started = time.perf_counter()
    sequences = data.sequences
    q0, _ = initial_orientation(
        sequences.observations["acc"], sequences.observations["mag"], steps=int(rate_hz)
    )
    estimate = integrate_gyroscope(sequences.actions, 1.0 / rate_hz, q0)
    return _score_rows("gyro", estimate, data, time.perf_counter() - started)


def _vqf_rows(name: str, data: _Trials, rate_hz: float) -> list[dict]:
    """VQF, online or offline (``name``), run and scored trial by trial at its native length."""
    rows = []
    for trial in data.everything:
        started = time.perf_counter()
        estimate = run_vqf(trial, offline=(name == "vqf_offline"))
        errors = broad_errors(estimate, trial.quat, trial.movement, trial.valid)
        raw = broad_errors(estimate, trial.quat, trial.movement, trial.valid, remove_offset=False)
        row = _row(
            name,
            trial,
            data.split_of[trial.name],
            errors,
            0,
            rate_hz,
            time.perf_counter() - started,
            raw,
        )
        row["vqf_version"] = vqf_version()
        rows.append(row)
    return rows


def _run_filters(
    filters: Sequence[str],
    data: _Trials,
    chosen: dict[str, NoiseParameters],
    schedules: Mapping[str, Sequence[float]],
    options: _LearnedOptions,
    *,
    tune: bool,
    rate_hz: float,
    verbose: bool,
) -> list[dict]:
    """Run and score ``filters`` in their order, one row per (filter, trial) of ``data``; the
    parameters the classical filters are tuned to go into ``chosen``, where later filters find
    them (the UKF's search and the learned filters start from the EKF's)."""
    trained: dict = {}
    rows: list[dict] = []
    for name in filters:
        if name in ("vqf", "vqf_offline") and not vqf_available():
            if verbose:
                print(
                    f"[broad] skipping {name}: the 'vqf' package is not installed (pip install 'filterkit[broad]')",
                    file=sys.stderr,
                )
            continue
        started = time.perf_counter()
        if name in LEARNED:
            rows += _learned_rows(name, data, trained, chosen.get("ekf"), options)
        elif name in ("ekf", "ukf"):
            rows += _classical_rows(
                name, data, chosen, schedules, tune=tune, rate_hz=rate_hz, verbose=verbose
            )
        elif name == "gyro":
            rows += _gyro_rows(data, rate_hz)
        else:
            rows += _vqf_rows(name, data, rate_hz)
        if verbose:
            print(
                f"[broad] {name}: {time.perf_counter() - started:.1f} s",
                file=sys.stderr,
                flush=True,
            )
    return rows
