"""Reading BROAD trials (Laidig et al. 2021) and turning them into filterkit :class:`Sequences`.

BROAD -- the Berlin Robust Orientation Estimation Assessment Dataset: D. Laidig, M. Caruso,
A. Cereatti and T. Seel, "BROAD - A Benchmark for Robust Inertial Orientation Estimation",
Data 6(7), 2021, doi:10.3390/data6070072, github.com/dlaidig/broad, licensed CC BY 4.0.
The data are read from a path given by the caller; nothing of them is stored in this package.

Each trial file ``NN_name.hdf5`` holds ``imu_gyr`` [T, 3] (rad/s), ``imu_acc`` [T, 3] (m/s^2),
``imu_mag`` [T, 3] (uT), ``opt_quat`` [T, 4] (w, x, y, z, sensor-to-ENU; NaN where the markers were
lost), ``opt_pos`` [T, 3] (m) and ``movement`` [T] (bool), recorded at the rate in the file
attribute ``sampling_rate`` (285.71 Hz). ``trials.json`` next to the files gives the groups.

Resampling (``rate_hz``) puts every signal on the grid ``t_k = k / rate_hz`` (``t_0`` = first sample):

* gyroscope: the *mean rate over each new interval* ``(t_{k-1}, t_k]``, from the exact integral of
  the original samples (each held constant over the interval that ends at it). This is a box
  anti-aliasing filter that conserves the integrated rotation angle, and it matches the process
  model's timing (``actions[:, k]`` drives the state from ``t_{k-1}`` to ``t_k``).
* accelerometer, magnetometer: a zero-phase low-pass (4th-order Butterworth, forward-backward, cut
  at 0.4 x the new rate) when downsampling, then linear interpolation at ``t_k``.
* ground-truth quaternions: normalised linear interpolation between the two neighbouring samples
  (after making the sequence's signs continuous); ``valid`` only where both neighbours are valid.
* ``movement``: the value of the nearest original sample.
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Sequence as SequenceType
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from ...sequences import Sequences

ATTRIBUTION = (
    "Data: BROAD (Laidig, Caruso, Cereatti, Seel, Data 6(7) 2021, doi:10.3390/data6070072, "
    "github.com/dlaidig/broad), CC BY 4.0."
)
DOWNLOAD_HINT = (
    "download BROAD from github.com/dlaidig/broad (the data_hdf5 folder and trials.json)"
)
DATASETS = ("imu_gyr", "imu_acc", "imu_mag", "opt_quat", "opt_pos", "movement")
GROUP_AXES = {
    "disturbance_class": ("undisturbed", "disturbed"),
    "motion": ("rotation", "translation", "combined"),
    "speed": ("slow", "fast"),
    "disturbance": (
        "tapping",
        "vibration",
        "stationary_magnet",
        "attached_magnet",
        "office_environment",
        "mixed",
    ),
}

__all__ = [
    "BroadTrial",
    "BroadSequences",
    "load_broad",
    "to_sequences",
    "list_trials",
    "ATTRIBUTION",
    "resample_trial",
]


@dataclass
class BroadTrial:
    """One BROAD trial as numpy arrays, all on one time grid of ``T`` samples.

    ``groups`` are the trial's labels from ``trials.json`` (e.g. ``("undisturbed", "rotation",
    "slow", "no_breaks")``, ``("disturbed", "tapping")``); the properties give them by axis.
    ``valid`` is true where the ground truth has no NaN. ``gyr_bias`` (with ``with_bias=True``) is
    a reference gyroscope bias: the mean gyroscope reading over the rest phases (movement == 0),
    where the true angular rate is zero.
    """

    name: str
    description: str
    groups: tuple[str, ...]
    rate_hz: float
    time: np.ndarray  # [T] s, starting at 0
    gyr: np.ndarray  # [T, 3] rad/s
    acc: np.ndarray  # [T, 3] m/s^2
    mag: np.ndarray  # [T, 3] uT
    quat: np.ndarray  # [T, 4] w, x, y, z (sensor to ENU); NaN where not valid
    pos: np.ndarray  # [T, 3] m; NaN where not valid
    movement: np.ndarray  # [T] bool
    valid: np.ndarray  # [T] bool
    source_rate_hz: float
    path: str
    gyr_bias: np.ndarray | None = None  # [3] rad/s, with with_bias=True

    @property
    def steps(self) -> int:
        """Number of samples ``T`` on the trial's time grid."""
        return int(self.time.shape[0])

    @property
    def duration_s(self) -> float:
        """Length of the trial in seconds, ``steps / rate_hz``."""
        return self.steps / self.rate_hz

    @property
    def disturbed(self) -> bool:
        """Whether the trial is labelled ``"disturbed"`` in ``groups``."""
        return "disturbed" in self.groups

    @property
    def disturbance_class(self) -> str:
        """``"disturbed"`` or ``"undisturbed"``."""
        return "disturbed" if self.disturbed else "undisturbed"

    def _axis(self, axis: str) -> str | None:
        hits = [g for g in self.groups if g in GROUP_AXES[axis]]
        return hits[0] if hits else None

    @property
    def motion(self) -> str | None:
        """``rotation`` / ``translation`` / ``combined`` (undisturbed trials), else None."""
        return self._axis("motion")

    @property
    def speed(self) -> str | None:
        """``slow`` / ``fast`` (undisturbed trials), else None."""
        return self._axis("speed")

    @property
    def disturbance(self) -> str | None:
        """``tapping`` / ``vibration`` / ``stationary_magnet`` / ``attached_magnet`` / ... or None."""
        return self._axis("disturbance")


@dataclass
class BroadSequences(Sequences):
    """:class:`~filterkit.Sequences` of BROAD trials plus what the error metric needs.

    * ``states`` [B, T, 4] (or [B, T, 7] with the reference gyroscope bias appended): ground-truth
      orientation (NaN where not valid -- check ``valid`` before using it in a loss).
    * ``actions`` [B, T, 3]: gyroscope (rad/s); ``observations`` {"acc": [B, T, 3], "mag": [B, T, 3]}.
    * ``valid`` [B, T]: ground truth present; ``movement`` [B, T]: movement phase (what BROAD scores);
      ``lengths`` [B]: real samples per trial (the rest is padding, masked out everywhere).
    """

    valid: Tensor | None = None
    movement: Tensor | None = None
    lengths: Tensor | None = None
    names: tuple[str, ...] = ()
    groups: tuple[tuple[str, ...], ...] = ()
    rate_hz: float = 0.0

    @property
    def dt(self) -> float:
        """Time step in seconds, ``1 / rate_hz``."""
        return 1.0 / self.rate_hz

    @property
    def score_mask(self) -> Tensor:
        """[B, T] samples that enter BROAD's RMSE: movement phase with valid ground truth."""
        return self.valid & self.movement

    def select(self, index: Tensor | slice) -> BroadSequences:
        """The sub-batch ``index`` (a slice or index tensor over the batch axis).

        Keeps ``valid``, ``movement``, ``lengths``, ``names`` and ``groups`` of the selected trials
        and the ``rate_hz``.
        """
        base = super().select(index)
        positions = np.arange(self.batch_size)[
            index.cpu().numpy() if isinstance(index, Tensor) else index
        ]
        positions = np.atleast_1d(positions)
        return BroadSequences(
            states=base.states,
            observations=base.observations,
            actions=base.actions,
            masks=base.masks,
            valid=self.valid[index],
            movement=self.movement[index],
            lengths=self.lengths[index],
            names=tuple(self.names[i] for i in positions),
            groups=tuple(self.groups[i] for i in positions),
            rate_hz=self.rate_hz,
        )

    def window(self, start: int, stop: int) -> BroadSequences:
        """Time steps ``start:stop`` of every trial, ``valid`` and ``movement`` included.

        ``lengths`` become the real samples inside the window, ``lengths - start`` clamped to
        ``[0, window length]``.
        """
        base = super().window(start, stop)
        return BroadSequences(
            states=base.states,
            observations=base.observations,
            actions=base.actions,
            masks=base.masks,
            valid=self.valid[:, start:stop],
            movement=self.movement[:, start:stop],
            lengths=(self.lengths - start).clamp(0, base.states.shape[1]),
            names=self.names,
            groups=self.groups,
            rate_hz=self.rate_hz,
        )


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


def _lowpass(signal: np.ndarray, source_rate: float, target_rate: float) -> np.ndarray:
    from scipy.signal import butter, sosfiltfilt

    cutoff = 0.4 * target_rate
    if cutoff >= 0.5 * source_rate * 0.98:
        return signal
    sos = butter(4, cutoff, btype="low", fs=source_rate, output="sos")
    return sosfiltfilt(sos, signal, axis=0)


def resample_trial(trial: BroadTrial, rate_hz: float) -> BroadTrial:
    """``trial`` on the grid ``t_k = k / rate_hz`` (see the module docstring for each signal's rule)."""
    rate_hz = float(rate_hz)
    if not rate_hz > 0:
        raise ValueError(f"rate_hz: expected a positive rate, got {rate_hz!r}")
    src = trial.rate_hz
    t_old = trial.time
    t_new = np.arange(0.0, t_old[-1] + 1e-9, 1.0 / rate_hz)
    # Gyroscope: differences of the exact integral, sample i held over (t_{i-1}, t_i].
    integral = np.concatenate([np.zeros((1, 3)), np.cumsum(trial.gyr[1:] / src, axis=0)], axis=0)
    at_new = np.stack([np.interp(t_new, t_old, integral[:, k]) for k in range(3)], axis=1)
    gyr = np.empty_like(at_new)
    gyr[0] = trial.gyr[0]
    gyr[1:] = np.diff(at_new, axis=0) * rate_hz
    downsampling = rate_hz < src

    def smooth_interp(x: np.ndarray) -> np.ndarray:
        y = _lowpass(x, src, rate_hz) if downsampling else x
        return np.stack([np.interp(t_new, t_old, y[:, k]) for k in range(y.shape[1])], axis=1)

    acc, mag = smooth_interp(trial.acc), smooth_interp(trial.mag)
    # Ground truth: nlerp between neighbours i0 = floor, i1 = i0 + 1.
    position = t_new * src
    i0 = np.clip(np.floor(position + 1e-9).astype(int), 0, len(t_old) - 1)
    i1 = np.clip(i0 + 1, 0, len(t_old) - 1)
    frac = np.clip(position - i0, 0.0, 1.0)
    quat_old = _continuous_signs(trial.quat)
    q0, q1 = quat_old[i0], quat_old[i1]
    q1 = np.where(np.sum(q0 * q1, axis=1, keepdims=True) < 0, -q1, q1)
    quat = (1 - frac)[:, None] * q0 + frac[:, None] * q1
    quat /= np.linalg.norm(quat, axis=1, keepdims=True)
    valid = trial.valid[i0] & (trial.valid[i1] | (frac < 1e-9))
    quat[~valid] = np.nan
    pos = (1 - frac)[:, None] * trial.pos[i0] + frac[:, None] * trial.pos[i1]
    pos[~valid] = np.nan
    nearest = np.clip(np.rint(position).astype(int), 0, len(t_old) - 1)
    return replace(
        trial,
        rate_hz=rate_hz,
        time=t_new,
        gyr=gyr,
        acc=acc,
        mag=mag,
        quat=quat,
        pos=pos,
        movement=trial.movement[nearest].copy(),
        valid=valid,
    )


def _continuous_signs(quat: np.ndarray) -> np.ndarray:
    """Flip signs so that consecutive valid quaternions have positive dot products (NaN rows kept)."""
    out = quat.copy()
    ok = ~np.isnan(quat).any(axis=1)
    idx = np.flatnonzero(ok)
    if len(idx) < 2:
        return out
    good = quat[idx]
    dots = np.sum(good[1:] * good[:-1], axis=1)
    sign = np.concatenate([[1.0], np.cumprod(np.where(dots < 0, -1.0, 1.0))])
    out[idx] = good * sign[:, None]
    return out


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


def to_sequences(
    records: SequenceType[BroadTrial],
    *,
    crop: tuple[float, float] | None = None,
    pad: bool = False,
    with_bias: bool | None = None,
    dtype: torch.dtype = torch.float64,
    device: torch.device | str | None = None,
) -> BroadSequences:
    """Stack trials into one batch of :class:`BroadSequences`.

    Args:
        records: trials from :func:`load_broad`, all at the same rate.
        crop: ``(start_s, stop_s)``: keep the samples with ``start_s <= t < stop_s`` of every trial
            (None keeps all).
        pad: trials of different lengths are padded to the longest (gyroscope 0, observation masks
            false, ``valid`` and ``movement`` false); without it they are cut to the shortest.
        with_bias: append the reference gyroscope bias (``with_bias=True`` in :func:`load_broad`)
            to the state, giving [B, T, 7]; default: when every record has one.

    State: orientation quaternion (w, x, y, z) [B, T, 4]; action: gyroscope [B, T, 3];
    observations ``{"acc": [B, T, 3], "mag": [B, T, 3]}``.
    """
    records = list(records)
    if not records:
        raise ValueError("records: expected at least one BROAD trial, got none")
    rates = {round(r.rate_hz, 6) for r in records}
    if len(rates) != 1:
        raise ValueError(
            f"records: expected one sampling rate, got {sorted(rates)}; pass rate_hz to load_broad"
        )
    rate = records[0].rate_hz
    if with_bias is None:
        with_bias = all(r.gyr_bias is not None for r in records)
    if with_bias and any(r.gyr_bias is None for r in records):
        raise ValueError(
            "with_bias: the records carry no gyr_bias; load them with load_broad(..., with_bias=True)"
        )
    pieces = []
    for r in records:
        keep = slice(None)
        if crop is not None:
            start, stop = crop
            lo = int(np.searchsorted(r.time, start - 1e-9))
            hi = int(np.searchsorted(r.time, stop - 1e-9))
            keep = slice(lo, hi)
        pieces.append(
            {k: getattr(r, k)[keep] for k in ("gyr", "acc", "mag", "quat", "movement", "valid")}
        )
    lengths = [len(p["gyr"]) for p in pieces]
    if min(lengths) == 0:
        raise ValueError(f"crop: {crop} leaves no samples of some trial")
    steps = max(lengths) if pad else min(lengths)

    def stack(key: str, fill) -> np.ndarray:
        rows = []
        for p in pieces:
            x = p[key][:steps]
            if len(x) < steps:
                extra = np.full((steps - len(x),) + x.shape[1:], fill, dtype=x.dtype)
                x = np.concatenate([x, extra], axis=0)
            rows.append(x)
        return np.stack(rows)

    options = {"dtype": dtype, "device": device}
    present = torch.as_tensor(
        np.arange(steps)[None, :] < np.minimum(lengths, steps)[:, None], device=device
    )
    states = torch.as_tensor(stack("quat", np.nan), **options)
    if with_bias:
        bias = torch.as_tensor(np.stack([r.gyr_bias for r in records]), **options)
        states = torch.cat([states, bias[:, None, :].expand(-1, steps, -1)], dim=-1)
    acc = torch.as_tensor(stack("acc", 0.0), **options)
    mag = torch.as_tensor(stack("mag", 0.0), **options)
    return BroadSequences(
        states=states,
        observations={"acc": acc, "mag": mag},
        actions=torch.as_tensor(stack("gyr", 0.0), **options),
        masks={"acc": present.clone(), "mag": present.clone()},
        valid=torch.as_tensor(stack("valid", False), device=device) & present,
        movement=torch.as_tensor(stack("movement", False), device=device) & present,
        lengths=torch.as_tensor(np.minimum(lengths, steps), device=device),
        names=tuple(r.name for r in records),
        groups=tuple(r.groups for r in records),
        rate_hz=float(rate),
    )
