"""Random training windows (truncated back-propagation through time) and device moves of batches."""

from __future__ import annotations

import torch

from .._checks import check_positive_int
from ..sequences import Sequences


def sample_windows(
    data: Sequences,
    *,
    batch_size: int,
    window: int | None,
    generator: torch.Generator,
) -> Sequences:
    """``batch_size`` windows of ``window`` consecutive steps cut from random sequences of ``data``.

    ``data`` holds states [B, T, D] etc.; the result holds [batch_size, W, ...] with W = ``window``
    (T if None). Sequences are drawn without replacement when ``batch_size <= B`` (with
    replacement otherwise) and each window starts uniformly in ``0 .. T - W``, independently per
    window. All randomness comes from ``generator`` (a CPU generator), so a seed fixes the draws.
    """
    check_positive_int("batch_size", batch_size)
    steps = data.steps
    length = steps if window is None else check_positive_int("window", window)
    if length > steps:
        raise ValueError(f"window: expected at most the sequence length T={steps}, got {length}")
    if batch_size <= data.batch_size:
        rows = torch.randperm(data.batch_size, generator=generator)[:batch_size]
    else:
        rows = torch.randint(data.batch_size, (batch_size,), generator=generator)
    starts = torch.randint(steps - length + 1, (batch_size,), generator=generator)
    device = data.states.device
    # Advanced indexing with [b, 1] rows and [b, W] times gathers every window in one copy.
    rows = rows.to(device).unsqueeze(1)
    times = (starts.unsqueeze(1) + torch.arange(length)).to(device)
    return Sequences(
        states=data.states[rows, times],
        observations={m: obs[rows, times] for m, obs in data.observations.items()},
        actions=None if data.actions is None else data.actions[rows, times],
        masks={m: mask[rows, times] for m, mask in data.masks.items()},
    )


def to_device(batch: Sequences, device: torch.device) -> Sequences:
    """``batch`` with every tensor on ``device`` (tensors already there are not copied)."""
    return Sequences(
        states=batch.states.to(device),
        observations={m: obs.to(device) for m, obs in batch.observations.items()},
        actions=None if batch.actions is None else batch.actions.to(device),
        masks={m: mask.to(device) for m, mask in batch.masks.items()},
    )
