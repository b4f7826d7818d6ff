"""The in-memory dataset: metadata plus one record per sequence, and its conversion to a batch."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch

from ..sequences import Sequences
from .format import DatasetMetadata, SequenceRecord
from .layout import record_tensors, select_modalities, stack_tensors, tensors_to_sequences
from .validation import RecordSpec, check_record


@dataclass
class Dataset:
    """Sequences read by :func:`~filterkit.data.load_dataset` (already validated).

    ``metadata`` holds rate, column names and modality kinds; ``records[i]`` is sequence i in file
    layout (numpy, images channels last). Sequences may differ in length: see :attr:`lengths`.
    """

    metadata: DatasetMetadata
    records: list[SequenceRecord]

    def __len__(self) -> int:
        return len(self.records)

    def __getitem__(self, index: int) -> SequenceRecord:
        return self.records[index]

    @property
    def modalities(self) -> tuple[str, ...]:
        """Observation modality names, in file order."""
        return tuple(self.metadata.modalities)

    @property
    def lengths(self) -> list[int]:
        """T of each sequence."""
        return [record.steps for record in self.records]

    def subset(self, indices: Sequence[int]) -> Dataset:
        """The sequences ``indices`` (e.g. one fold of :func:`~filterkit.data.kfold_splits`), same metadata."""
        return Dataset(self.metadata, [self.records[i] for i in indices])

    def to_sequences(
        self,
        indices: Sequence[int] | None = None,
        *,
        modalities: Sequence[str] | None = None,
        dtype: torch.dtype = torch.float32,
        crop_to_shortest: bool = False,
    ) -> Sequences:
        """Sequences ``indices`` (all if None) as one batch, batch first.

        Returns states [B, T, Ds], actions [B, T, Da] (None if the file has none), observations
        {m: [B, T, Dz] or [B, T, C, H, W]} cast to ``dtype`` (uint8 images keep their 0..255
        values) and masks {m: [B, T] bool}. The sequences must have equal length T unless
        ``crop_to_shortest``, which keeps the first min(T) steps of each; for batches of
        fixed-length pieces of unequal sequences use :class:`~filterkit.data.WindowDataset`.
        """
        chosen = [self.records[i] for i in (range(len(self)) if indices is None else indices)]
        if not chosen:
            raise ValueError("indices: expected at least one sequence, got none")
        names = select_modalities(self.modalities, modalities)
        lengths = sorted({record.steps for record in chosen})
        if len(lengths) > 1 and not crop_to_shortest:
            raise ValueError(
                f"indices: expected sequences of equal length, got lengths {lengths}; "
                "use padded_sequences (whole sequences, with their lengths), WindowDataset or "
                "window_batch, or crop_to_shortest=True"
            )
        parts = [record_tensors(r, modalities=names, dtype=dtype, stop=lengths[0]) for r in chosen]
        return tensors_to_sequences(stack_tensors(parts))


def resolve_records(
    source: Dataset | Sequence[SequenceRecord],
) -> tuple[list[SequenceRecord], tuple[str, ...]]:
    """The records and modality names of a :class:`Dataset` or of a list of records.

    A list of records has not been through :func:`~filterkit.data.load_dataset`, so it is
    validated here (consistent shapes across records, finite states, masks ``bool [T]``).
    """
    if isinstance(source, Dataset):
        return source.records, source.modalities
    records = list(source)
    if not records:
        raise ValueError("records: expected at least one SequenceRecord, got none")
    for index, record in enumerate(records):
        if not isinstance(record, SequenceRecord):
            raise TypeError(
                f"records[{index}]: expected a SequenceRecord, got {type(record).__name__}"
            )
    spec = RecordSpec.from_modalities(list(records[0].obs))
    for index, record in enumerate(records):
        check_record(record, spec, where=f"records[{index}]: ")
    return records, tuple(records[0].obs)
