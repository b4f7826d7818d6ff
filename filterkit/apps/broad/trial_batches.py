"""Stacking BROAD trials into one batch of :class:`BroadSequences` (cropped, cut or padded)."""

from __future__ import annotations

from collections.abc import Sequence as SequenceType

import numpy as np
import torch

from .broad_records import BroadSequences, BroadTrial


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
