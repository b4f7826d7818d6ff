"""Resampling a BROAD trial onto a new time grid.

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

from dataclasses import replace

import numpy as np

from .broad_records import BroadTrial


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
