"""Reading BROAD trials (Laidig et al. 2021) and turning them into filterkit :class:`Sequences`.

BROAD -- the Berlin Robust Orientation Estimation Assessment Dataset: D. Laidig, M. Caruso,
A. Cereatti and T. Seel, "BROAD - A Benchmark for Robust Inertial Orientation Estimation",
Data 6(7), 2021, doi:10.3390/data6070072, github.com/dlaidig/broad, licensed CC BY 4.0.
The data are read from a path given by the caller; nothing of them is stored in this package.

Each trial file ``NN_name.hdf5`` holds ``imu_gyr`` [T, 3] (rad/s), ``imu_acc`` [T, 3] (m/s^2),
``imu_mag`` [T, 3] (uT), ``opt_quat`` [T, 4] (w, x, y, z, sensor-to-ENU; NaN where the markers were
lost), ``opt_pos`` [T, 3] (m) and ``movement`` [T] (bool), recorded at the rate in the file
attribute ``sampling_rate`` (285.71 Hz). ``trials.json`` next to the files gives the groups.

Resampling (``rate_hz``) is :func:`resample_trial` (:mod:`.trial_resampling`, whose docstring gives
each signal's rule); the record types are in :mod:`.broad_records`, :func:`to_sequences` in
:mod:`.trial_batches`.
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Sequence as SequenceType
from pathlib import Path

import numpy as np

from .broad_records import GROUP_AXES, BroadSequences, BroadTrial
from .trial_batches import to_sequences
from .trial_resampling import resample_trial

ATTRIBUTION = (
    "Data: BROAD (Laidig, Caruso, Cereatti, Seel, Data 6(7) 2021, doi:10.3390/data6070072, "
    "github.com/dlaidig/broad), CC BY 4.0."
)
DOWNLOAD_HINT = (
    "download BROAD from github.com/dlaidig/broad (the data_hdf5 folder and trials.json)"
)
DATASETS = ("imu_gyr", "imu_acc", "imu_mag", "opt_quat", "opt_pos", "movement")

__all__ = [
    "BroadTrial",
    "BroadSequences",
    "load_broad",
    "to_sequences",
    "list_trials",
    "ATTRIBUTION",
    "resample_trial",
]


def _data_dir(path: str | os.PathLike[str]) -> Path:
    root = Path(path).expanduser()
    if not root.exists():
        raise FileNotFoundError(f"BROAD data: no such directory {str(root)!r}; {DOWNLOAD_HINT}")
    if root.is_file():
        raise NotADirectoryError(
            f"BROAD data: expected the directory holding the trial files, got the file {str(root)!r}"
        )
    if not any(root.glob("*.hdf5")):
        sub = root / "data_hdf5"
        if sub.is_dir() and any(sub.glob("*.hdf5")):
            return sub
        raise FileNotFoundError(
            f"BROAD data: no *.hdf5 trial files in {str(root)!r}; {DOWNLOAD_HINT}"
        )
    return root


def _trial_index(root: Path) -> dict[str, dict]:
    for candidate in (root / "trials.json", root.parent / "trials.json"):
        if candidate.is_file():
            with open(candidate) as handle:
                return json.load(handle).get("trials", {})
    return {}


def list_trials(path: str | os.PathLike[str]) -> list[str]:
    """Names (file stems, e.g. ``"02_undisturbed_slow_rotation_B"``) of the trials present, sorted."""
    return sorted(p.stem for p in _data_dir(path).glob("*.hdf5"))


def _resolve(names: list[str], selection) -> list[str]:
    if selection is None:
        return names
    if isinstance(selection, (str, int)):
        selection = [selection]
    out = []
    for item in selection:
        if isinstance(item, (int, np.integer)) and not isinstance(item, bool):
            # The BROAD trial number (the file's two-digit prefix), e.g. 2 -> 02_undisturbed_...
            hits = [n for n in names if re.match(rf"0*{int(item)}_", n)]
        elif isinstance(item, str):
            hits = [n for n in names if n == item or n == Path(item).stem] or [
                n for n in names if n.startswith(item + "_")
            ]
        else:
            raise TypeError(f"trials: expected names or trial numbers, got {item!r}")
        if not hits:
            raise KeyError(f"trials: no trial {item!r} in the data; present: {', '.join(names)}")
        out.extend(h for h in hits if h not in out)
    return out


def _read_file(file: Path) -> tuple[float, dict[str, np.ndarray]]:
    import h5py  # imported on use, not with `import filterkit`

    try:
        handle = h5py.File(file, "r")
    except OSError as error:
        raise OSError(
            f"BROAD data: cannot read {str(file)!r} as HDF5 ({error}); {DOWNLOAD_HINT}"
        ) from error
    with handle:
        missing = [k for k in DATASETS if k not in handle]
        if missing:
            raise KeyError(
                f"BROAD data: {file.name} lacks the dataset(s) {', '.join(missing)} "
                f"(expected {', '.join(DATASETS)}); is this a BROAD trial file? {DOWNLOAD_HINT}"
            )
        if "sampling_rate" not in handle.attrs:
            raise KeyError(f"BROAD data: {file.name} lacks the attribute 'sampling_rate'")
        rate = float(handle.attrs["sampling_rate"])
        data = {k: np.asarray(handle[k][()]) for k in DATASETS}
    steps = data["imu_gyr"].shape[0]
    for key, width in (
        ("imu_gyr", 3),
        ("imu_acc", 3),
        ("imu_mag", 3),
        ("opt_quat", 4),
        ("opt_pos", 3),
    ):
        if data[key].shape != (steps, width):
            raise ValueError(
                f"BROAD data: {file.name}: expected {key} of shape [{steps}, {width}], got {list(data[key].shape)}"
            )
    if data["movement"].shape != (steps,):
        raise ValueError(
            f"BROAD data: {file.name}: expected movement of shape [{steps}], got {list(data['movement'].shape)}"
        )
    return rate, data


def load_broad(
    path: str | os.PathLike[str],
    *,
    trials: SequenceType[str | int] | str | int | None = None,
    rate_hz: float | None = None,
    with_bias: bool = False,
) -> list[BroadTrial]:
    """Read BROAD trials from the directory ``path`` (the ``*.hdf5`` files and ``trials.json``).

    Args:
        path: the data directory (or its parent holding ``data_hdf5/``).
        trials: names (``"02_undisturbed_slow_rotation_B"``, or the prefix ``"02"``), BROAD trial
            numbers (``2``) or None for all present trials, in file order.
        rate_hz: resample to this rate (e.g. 50 or 100 Hz); None keeps the recorded 285.71 Hz.
        with_bias: also give each trial a reference gyroscope bias ``gyr_bias`` [3] (mean gyroscope
            reading over the rest phases, at the original rate).

    Returns:
        a list of :class:`BroadTrial`, time starting at 0.
    """
    root = _data_dir(path)
    names = sorted(p.stem for p in root.glob("*.hdf5"))
    index = _trial_index(root)
    records = []
    for name in _resolve(names, trials):
        file = root / f"{name}.hdf5"
        rate, data = _read_file(file)
        quat = np.asarray(data["opt_quat"], dtype=np.float64)
        valid = ~np.isnan(quat).any(axis=1)
        norms = np.linalg.norm(quat[valid], axis=1)
        quat = quat.copy()
        quat[valid] /= norms[:, None]
        pos = np.asarray(data["opt_pos"], dtype=np.float64).copy()
        pos[~valid] = np.nan
        entry = index.get(name, {})
        groups = tuple(g for g in entry.get("groups", _groups_from_name(name)) if g != "all_trials")
        steps = data["imu_gyr"].shape[0]
        record = BroadTrial(
            name=name,
            description=str(entry.get("description", "")),
            groups=groups,
            rate_hz=rate,
            time=np.arange(steps) / rate,
            gyr=np.asarray(data["imu_gyr"], dtype=np.float64),
            acc=np.asarray(data["imu_acc"], dtype=np.float64),
            mag=np.asarray(data["imu_mag"], dtype=np.float64),
            quat=quat,
            pos=pos,
            movement=np.asarray(data["movement"]).astype(bool),
            valid=valid,
            source_rate_hz=rate,
            path=str(file),
        )
        if with_bias:
            rest = ~record.movement
            record.gyr_bias = record.gyr[rest].mean(axis=0) if rest.any() else np.zeros(3)
        if rate_hz is not None and abs(float(rate_hz) - rate) > 1e-9:
            record = resample_trial(record, rate_hz)
        records.append(record)
    return records


def _groups_from_name(name: str) -> list[str]:
    """Fallback labels from the file name when ``trials.json`` is absent."""
    words = name.split("_")[1:]
    groups = []
    for axis_values in GROUP_AXES.values():
        for value in axis_values:
            parts = value.split("_")
            if any(words[i : i + len(parts)] == parts for i in range(len(words))):
                groups.append(value)
    if "vibration" in words and "vibration" not in groups:
        groups.append("vibration")
    if "magnet" in words and "attached" in words:
        groups.append("attached_magnet")
    if "magnet" in words and "stationary" in words:
        groups.append("stationary_magnet")
    return list(dict.fromkeys(groups))
