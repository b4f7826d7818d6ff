"""Conversion between file layout (numpy, images channels last) and tensor layout (channels first).

A record's ``obs`` image ``[T, H, W]`` or ``[T, H, W, C]`` becomes a tensor ``[T, C, H, W]``, the
layout of :class:`filterkit.sequences.Sequences`; vectors ``[T, Dz]`` keep their shape.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from torch import Tensor

from ..sequences import Sequences
from .format import SequenceRecord

TensorDict = dict[str, Any]  # "state", "action", "obs", "mask" (and window indices)


def obs_to_tensor(array: np.ndarray, *, dtype: torch.dtype) -> Tensor:
    """An observation [T, Dz] | [T, H, W] | [T, H, W, C] as a tensor [T, Dz] | [T, C, H, W]."""
    tensor = torch.from_numpy(np.ascontiguousarray(array)).to(dtype)
    if tensor.dim() == 3:
        return tensor.unsqueeze(1)
    if tensor.dim() == 4:
        return tensor.permute(0, 3, 1, 2).contiguous()
    return tensor


def obs_from_tensor(name: str, tensor: Tensor) -> np.ndarray:
    """The inverse of :func:`obs_to_tensor`: [T, Dz] | [T, C, H, W] to [T, Dz] | [T, H, W, C]."""
    array = tensor.detach().cpu().numpy()
    if array.ndim == 4:
        return np.ascontiguousarray(array.transpose(0, 2, 3, 1))
    if array.ndim != 2:
        raise ValueError(
            f"observations[{name!r}]: expected [B, T, Dz] or [B, T, C, H, W], "
            f"got [B, {', '.join(map(str, tensor.shape))}]"
        )
    return array


def record_tensors(
    record: SequenceRecord,
    *,
    modalities: Sequence[str],
    dtype: torch.dtype,
    start: int = 0,
    stop: int | None = None,
) -> TensorDict:
    """Steps ``start:stop`` of ``record`` as tensors.

    Returns ``{"state": [W, Ds], "action": [W, Da] (only if the record has actions),
    "obs": {m: [W, ...]}, "mask": {m: [W] bool}}``; a missing mask becomes all true.
    """
    steps = slice(start, stop)
    out: TensorDict = {
        "state": torch.from_numpy(np.ascontiguousarray(record.state[steps])).to(dtype)
    }
    if record.action is not None:
        out["action"] = torch.from_numpy(np.ascontiguousarray(record.action[steps])).to(dtype)
    out["obs"] = {m: obs_to_tensor(record.obs[m][steps], dtype=dtype) for m in modalities}
    length = out["state"].shape[0]
    out["mask"] = {
        m: torch.from_numpy(record.mask[m][steps].copy())
        if m in record.mask
        else torch.ones(length, dtype=torch.bool)
        for m in modalities
    }
    return out


def sequences_to_records(batch: Sequences) -> list[SequenceRecord]:
    """Split a batch ``[B, T, ...]`` into B records in file layout.

    Masks that are all true are left out, since a missing mask already means "present at every step".
    """
    if batch.states.dim() != 3 or batch.states.shape[-1] == 0:
        raise ValueError(
            f"sequences.states: expected [B, T, Ds] with Ds >= 1, got shape {list(batch.states.shape)}"
        )
    records = []
    for b in range(batch.batch_size):
        masks = {m: batch.masks[m][b].detach().cpu().numpy() for m in batch.observations}
        records.append(
            SequenceRecord(
                state=batch.states[b].detach().cpu().numpy(),
                action=None if batch.actions is None else batch.actions[b].detach().cpu().numpy(),
                obs={m: obs_from_tensor(m, obs[b]) for m, obs in batch.observations.items()},
                mask={m: mask for m, mask in masks.items() if not mask.all()},
            )
        )
    return records


def select_modalities(available: Sequence[str], requested: Sequence[str] | None) -> tuple[str, ...]:
    """``requested`` checked against ``available`` (all of them if None), in the order asked for."""
    if requested is None:
        return tuple(available)
    if isinstance(requested, str):
        raise ValueError(f"modalities: expected a list of names, got the string {requested!r}")
    for name in requested:
        if name not in available:
            raise ValueError(f"modalities: expected names among {list(available)}, got {name!r}")
    return tuple(requested)


def stack_tensors(items: Sequence[TensorDict]) -> TensorDict:
    """Stack per-sequence outputs of :func:`record_tensors` (equal lengths) into batch-first tensors."""
    first = items[0]
    out: TensorDict = {"state": torch.stack([item["state"] for item in items])}
    if "action" in first:
        out["action"] = torch.stack([item["action"] for item in items])
    out["obs"] = {m: torch.stack([item["obs"][m] for item in items]) for m in first["obs"]}
    out["mask"] = {m: torch.stack([item["mask"][m] for item in items]) for m in first["mask"]}
    return out


def tensors_to_sequences(batch: TensorDict) -> Sequences:
    """A stacked batch (see :func:`stack_tensors`) as :class:`~filterkit.sequences.Sequences`."""
    return Sequences(
        states=batch["state"],
        observations=dict(batch["obs"]),
        actions=batch.get("action"),
        masks=dict(batch["mask"]),
    )
