"""Generating soft-arm datasets in the filterkit HDF5 format.

Trials are grouped in *chains* of ``trials_per_chain``: a chain starts from the equilibrium of
random pressures and runs its trials one after the other, each starting where the previous one
came to rest. Each chain draws from its own generator, ``SeedSequence(seed, spawn_key=(chain,))``,
so chains can run in parallel processes (``workers``) and the file is the same whatever the
number of workers; the first ``n`` trials are also the same whatever the total number of trials.

This module holds :func:`generate` and the sizes it checks; the chains are simulated by
:mod:`.chain_simulation`, the cached default dataset is :mod:`.dataset_cache`, the command line
:mod:`.softrobot_cli`.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from ...atomic import check_writable
from ...data import ModalityInfo, save_dataset
from .arm_model import (
    FRAME_RATE_HZ,
    STATE_NAMES,
    STATE_UNITS,
    ArmConfig,
    action_names,
    imu_names,
    imu_units,
)
from .chain_simulation import _ChainJob, _parallel_records, _serial_records
from .rendering import check_blend, gl_backend_info
from .simulator import NoiseConfig

GENERATOR_VERSION = 1
"""Bumped whenever a change alters generated data (it is part of the cache key)."""


@dataclass(frozen=True)
class Preset:
    """Default sizes of a generated dataset: ``image_size`` (pixels per side) and ``steps_per_trial`` (frames at 30 Hz)."""

    image_size: int
    steps_per_trial: int


PRESETS = {
    "cpu": Preset(image_size=64, steps_per_trial=90),
    "paper": Preset(image_size=224, steps_per_trial=90),
}
"""'cpu': 64x64 images, small enough to train on a CPU; 'paper': 224x224, as the paper's camera."""

DEFAULT_TRIALS = 40
"""Trials in :func:`default_dataset` (40 x 90 frames at 64x64: about 100 MB, well under a minute)."""


def dataset_metadata(config: ArmConfig = ArmConfig(), *, images: bool = True) -> dict[str, object]:
    """Keyword arguments of :func:`filterkit.data.save_dataset` describing a soft-arm file."""
    modalities = {
        "imu": ModalityInfo(
            "vector", names=imu_names(config.segments), units=imu_units(config.segments)
        )
    }
    if images:
        modalities.update(rgb=ModalityInfo("image"), depth=ModalityInfo("image"))
    return dict(
        rate_hz=FRAME_RATE_HZ,
        state_names=STATE_NAMES,
        state_units=STATE_UNITS,
        action_names=action_names(config.segments),
        modality_info=modalities,
        # The state layout the comparison and the experiments score by (docs/data-format.md).
        state_position=STATE_NAMES[:3],
        state_quaternion=STATE_NAMES[3:],
        state_quaternion_order="xyzw",
    )


def _positive_int(name: str, value: object, minimum: int = 1) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise ValueError(f"{name}: expected an int >= {minimum}, got {value!r}")
    return int(value)


@dataclass(frozen=True)
class _Sizes:
    """The checked sizes of a generation run: ``trials``, the images' ``size`` (pixels per
    side), ``steps`` per trial, ``per_chain`` trials per chain and ``workers`` processes."""

    trials: int
    size: int
    steps: int
    per_chain: int
    workers: int


def _checked_sizes(
    trials: int,
    size: int | None,
    steps_per_trial: int | None,
    preset: str,
    trials_per_chain: int,
    workers: int,
) -> _Sizes:
    """:func:`generate`'s sizes checked, None taking the ``preset``'s image size and steps."""
    trials = _positive_int("trials", trials)
    if preset not in PRESETS:
        raise ValueError(f"preset: expected one of {sorted(PRESETS)}, got {preset!r}")
    chosen = PRESETS[preset]
    size = chosen.image_size if size is None else _positive_int("size", size, 8)
    steps = (
        chosen.steps_per_trial
        if steps_per_trial is None
        else _positive_int("steps_per_trial", steps_per_trial, 2)
    )
    per_chain = _positive_int("trials_per_chain", trials_per_chain)
    return _Sizes(trials, size, steps, per_chain, _positive_int("workers", workers))


def _chain_jobs(
    sizes: _Sizes,
    seed: int,
    images: bool,
    blend: float,
    background_seed: int,
    noise: NoiseConfig,
    config: ArmConfig,
) -> list[_ChainJob]:
    """One job per chain of ``sizes.per_chain`` trials, the last chain taking what is left."""
    trials, per_chain = sizes.trials, sizes.per_chain
    return [
        _ChainJob(
            int(seed),
            c,
            min(per_chain, trials - c * per_chain),
            sizes.steps,
            sizes.size,
            bool(images),
            blend,
            int(background_seed),
            noise,
            config,
        )
        for c in range((trials + per_chain - 1) // per_chain)
    ]


def generate(
    trials: int,
    size: int | None = None,
    seed: int = 0,
    out: str | os.PathLike[str] = "softrobot.h5",
    *,
    steps_per_trial: int | None = None,
    preset: str = "cpu",
    background_blend: float = 0.0,
    background_seed: int = 1,
    images: bool = True,
    noise: NoiseConfig | None = None,
    config: ArmConfig | None = None,
    trials_per_chain: int = 10,
    workers: int = 1,
    progress: bool = True,
    overwrite: bool = False,
) -> Path:
    """Simulate ``trials`` trials and write them to ``out`` (one sequence per trial); returns the path.

    * ``size``: side of the square images; None takes the preset's (64 for 'cpu', 224 for 'paper').
    * ``steps_per_trial``: frames per trial at 30 Hz; None takes the preset's (90, i.e. 3 s).
    * ``background_blend`` in [0, 1]: how much of the procedural picture of ``background_seed``
      replaces the back wall's default one (0: default wall; 1: the other picture only).
    * ``images=False`` leaves out ``obs/rgb`` and ``obs/depth`` (no OpenGL needed).
    * ``noise`` and ``config``: sensor noise and arm constants (defaults: :class:`NoiseConfig`,
      :class:`ArmConfig`).
    * ``workers`` > 1 simulates chains in that many processes; the file does not depend on it.

    Arrays per sequence: state [T, 7] float64 (x, y, z m; qx, qy, qz, qw), action [T, 40] float64
    (commanded pressures, bar), obs/imu [T, 30] float32, obs/rgb [T, H, W, 3] uint8, obs/depth
    [T, H, W] float32 m. The write is atomic (see :func:`filterkit.data.save_dataset`).
    """
    sizes = _checked_sizes(trials, size, steps_per_trial, preset, trials_per_chain, workers)
    blend = check_blend(background_blend)
    noise = NoiseConfig() if noise is None else noise
    config = ArmConfig() if config is None else config
    check_writable("out", out)  # before any trial is simulated
    if images and not gl_backend_info().available:
        from .rendering import RenderBackendError

        raise RenderBackendError(gl_backend_info().describe() + "; or pass images=False")
    jobs = _chain_jobs(sizes, seed, images, blend, background_seed, noise, config)
    bar = tqdm(
        total=sizes.trials * sizes.steps,
        unit="frame",
        desc=f"softrobot {sizes.size}x{sizes.size}",
        disable=not progress,
        smoothing=0.1,
    )
    if sizes.workers == 1 or len(jobs) == 1:
        records = _serial_records(jobs, bar)
    else:
        records = _parallel_records(jobs, sizes.workers, bar)
    try:
        path = save_dataset(
            out, records, overwrite=overwrite, **dataset_metadata(config, images=bool(images))
        )
    finally:
        bar.close()
    return path
