"""Fixed-length windows cut from sequences of any length, for minibatch training with a DataLoader."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch.utils.data import Dataset as TorchDataset

from .._checks import check_positive_int
from ..sequences import Sequences
from .dataset import Dataset, resolve_records
from .format import SequenceRecord
from .layout import (
    TensorDict,
    record_tensors,
    select_modalities,
    stack_tensors,
    tensors_to_sequences,
)
from .normalization import NormalizationStats


class WindowDataset(TorchDataset):
    """Every window of ``window`` steps, starting every ``stride`` steps, of every sequence.

    A sequence of T steps gives ``(T - window) // stride + 1`` windows (none if T < window). Item i
    is a dict ``{"state": [W, Ds], "action": [W, Da] (if the data has actions), "obs": {m: [W, ...]},
    "mask": {m: [W] bool}, "sequence": int, "start": int}`` with images channels first
    ``[W, C, H, W']``, cast to ``dtype`` and normalised with ``stats`` if given. Batch items with
    :func:`collate_windows` (pass it as the DataLoader's ``collate_fn``).
    """

    def __init__(
        self,
        dataset_or_records: Dataset | Sequence[SequenceRecord],
        window: int,
        *,
        stride: int = 1,
        modalities: Sequence[str] | None = None,
        stats: NormalizationStats | None = None,
        dtype: torch.dtype = torch.float32,
    ) -> None:
        self.window = check_positive_int("window", window)
        self.stride = check_positive_int("stride", stride)
        self.records, available = resolve_records(dataset_or_records)
        self.modalities = select_modalities(available, modalities)
        self.stats = stats
        self.dtype = dtype
        # (sequence, start) of every window, so that item lookup is O(1).
        self.index = [
            (s, start)
            for s, record in enumerate(self.records)
            for start in range(0, record.steps - self.window + 1, self.stride)
        ]

    def __len__(self) -> int:
        return len(self.index)

    def __getitem__(self, item: int) -> TensorDict:
        sequence, start = self.index[item]
        out = record_tensors(
            self.records[sequence],
            modalities=self.modalities,
            dtype=self.dtype,
            start=start,
            stop=start + self.window,
        )
        if self.stats is not None:
            out["state"] = self.stats.normalize("state", out["state"])
            if "action" in out:
                out["action"] = self.stats.normalize("action", out["action"])
            out["obs"] = {m: self.stats.normalize(f"obs/{m}", obs) for m, obs in out["obs"].items()}
        out["sequence"], out["start"] = sequence, start
        return out


def collate_windows(items: Sequence[TensorDict]) -> TensorDict:
    """Stack window items into batch-first tensors.

    Returns ``{"state": [B, W, Ds], "action": [B, W, Da], "obs": {m: [B, W, ...]},
    "mask": {m: [B, W]}, "sequence": [B] long, "start": [B] long}``.
    """
    if not items:
        raise ValueError("items: expected at least one window, got none")
    batch = stack_tensors(items)
    batch["sequence"] = torch.tensor([item["sequence"] for item in items], dtype=torch.long)
    batch["start"] = torch.tensor([item["start"] for item in items], dtype=torch.long)
    return batch


def windows_to_sequences(batch: TensorDict) -> Sequences:
    """A collated batch of windows as :class:`~filterkit.sequences.Sequences` [B, W, ...]."""
    return tensors_to_sequences(batch)
