"""Apply row-wise models to batched sets of states (ensembles, particles, sigma points); broadcast noise."""

from __future__ import annotations

from collections.abc import Callable

from torch import Tensor


def flatten_rows(states: Tensor, action: Tensor | None) -> tuple[Tensor, Tensor | None]:
    """``states`` [B, K, D] and ``action`` [B, Da] -> rows [B*K, D] and [B*K, Da]."""
    batch, count, dim = states.shape
    rows = states.reshape(batch * count, dim)
    if action is None:
        return rows, None
    return rows, action.repeat_interleave(count, dim=0)


def apply_rowwise(
    fn: Callable[..., Tensor], states: Tensor, action: Tensor | None = None, *, with_action: bool
) -> Tensor:
    """``fn`` on every state of ``states`` [B, K, D] (with the batch element's action): [B, K, Do]."""
    batch, count, _ = states.shape
    rows, actions = flatten_rows(states, action)
    out = fn(rows, actions) if with_action else fn(rows)
    return out.reshape(batch, count, out.shape[-1])


def batched_noise(noise: Tensor, batch: int) -> Tensor:
    """Broadcast a noise covariance ([D, D] or [B, D, D]) to [B, D, D]."""
    return noise.expand(batch, *noise.shape[-2:])


def per_row(value: Tensor, rows: int) -> Tensor:
    """A per-sequence tensor [B, ...] (or a scalar) broadcast to ``rows`` batch-major rows.

    filterkit flattens sets of points (sigma points, ensemble members) batch-major, ``[B, K] ->
    [B*K]``, so row ``n`` belongs to sequence ``n // K``.
    """
    if value.dim() == 0 or value.shape[0] == rows:
        return value
    if rows % value.shape[0]:
        raise ValueError(f"per-sequence value of batch {value.shape[0]} cannot serve {rows} rows")
    return value.repeat_interleave(rows // value.shape[0], dim=0)
