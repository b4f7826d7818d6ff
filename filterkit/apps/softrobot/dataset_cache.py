"""The cached default soft-arm dataset: generated on first use, kept under a key of its
generation parameters (:func:`default_dataset`, :func:`default_cache_dir`, :func:`dataset_key`)."""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import mujoco

from .arm_model import ArmConfig
from .generation import DEFAULT_TRIALS, GENERATOR_VERSION, generate
from .simulator import NoiseConfig


def default_cache_dir() -> Path:
    """``$FILTERKIT_CACHE/softrobot`` if the variable is set, else ``~/.cache/filterkit/softrobot``."""
    root = os.environ.get("FILTERKIT_CACHE")
    return (Path(root) if root else Path.home() / ".cache" / "filterkit") / "softrobot"


def dataset_key(**parameters: object) -> str:
    """The cache key: a hash of the generation parameters, the generator version, mujoco's version."""
    text = json.dumps(
        {"generator": GENERATOR_VERSION, "mujoco": mujoco.__version__, **parameters},
        sort_keys=True,
        default=lambda value: value.to_dict() if hasattr(value, "to_dict") else repr(value),
    )
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def default_dataset(
    cache_dir: str | os.PathLike[str] | None = None,
    *,
    trials: int = DEFAULT_TRIALS,
    size: int = 64,
    seed: int = 0,
    steps_per_trial: int = 90,
    background_blend: float = 0.0,
    background_seed: int = 1,
    workers: int = 1,
    progress: bool = True,
) -> Path:
    """The path of a small soft-arm dataset, generated on first use and cached by its parameters.

    The file is ``<cache_dir>/softrobot-<key>.h5`` (``cache_dir`` defaults to
    :func:`default_cache_dir`); a file already there under the same key is returned as it is.
    ``workers`` (see :func:`generate`) does not change the data.
    """
    parameters = dict(
        trials=trials,
        size=size,
        seed=seed,
        steps_per_trial=steps_per_trial,
        background_blend=background_blend,
        background_seed=background_seed,
        trials_per_chain=10,
        noise=NoiseConfig(),
        config=ArmConfig(),
    )
    folder = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    path = folder / f"softrobot-{dataset_key(**parameters)}.h5"
    if path.exists():
        return path
    folder.mkdir(parents=True, exist_ok=True)
    return generate(
        trials,
        size,
        seed,
        path,
        steps_per_trial=steps_per_trial,
        background_blend=background_blend,
        background_seed=background_seed,
        workers=workers,
        progress=progress,
        overwrite=True,
    )
