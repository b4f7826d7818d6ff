"""Writing sequences to a format-1 HDF5 file, atomically (see :mod:`filterkit.data.format`)."""

from __future__ import annotations

import itertools
import os
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..atomic import atomic_path
from ..sequences import Sequences
from .format import (
    FORMAT_VERSION,
    MODALITIES_GROUP,
    SEQUENCES_GROUP,
    VERSION_ATTR,
    DatasetMetadata,
    ModalityInfo,
    SequenceRecord,
    kind_of,
    sequence_name,
)
from .layout import sequences_to_records
from .validation import RecordSpec, check_metadata, check_modality_name, check_record

if TYPE_CHECKING:
    import h5py


def save_dataset(
    path: str | os.PathLike[str],
    sequences: Iterable[SequenceRecord] | Sequences,
    *,
    rate_hz: float,
    state_names: Sequence[str],
    state_units: Sequence[str] | None = None,
    action_names: Sequence[str] | None = None,
    modality_info: Mapping[str, ModalityInfo] | None = None,
    state_position: Sequence[str] | None = None,
    state_quaternion: Sequence[str] | None = None,
    state_quaternion_order: str | None = None,
    state_angles: Sequence[str] | None = None,
    overwrite: bool = False,
) -> Path:
    """Write ``sequences`` to ``path`` as a format-1 HDF5 file and return the path.

    ``sequences`` is a list of :class:`SequenceRecord` (file layout, lengths may differ) or a
    batch :class:`~filterkit.sequences.Sequences` ``[B, T, ...]`` (images ``[B, T, C, H, W]`` are
    stored channels last). ``modality_info`` gives kind and vector names/units per modality; a
    modality without an entry gets its kind from its rank. Every record is validated as it is
    written, with the same checks as :func:`load_dataset`. ``state_position``,
    ``state_quaternion`` (four names, in ``state_quaternion_order`` 'xyzw' or 'wxyz') and
    ``state_angles`` declare the state layout by column name (docs/data-format.md).

    The file is written under a temporary name in the same folder and renamed over ``path`` only
    once complete, so an error or interruption leaves either no file or the previous one intact.
    Raises ``FileExistsError`` if ``path`` exists and ``overwrite`` is false.
    """
    path = Path(path)
    if path.exists() and not overwrite:
        raise FileExistsError(f"path: {str(path)!r} exists; pass overwrite=True to replace it")
    records = iter(
        sequences_to_records(sequences) if isinstance(sequences, Sequences) else sequences
    )
    first = next(records, None)
    if first is None:
        raise ValueError("sequences: expected at least one sequence, got none")
    metadata = check_metadata(
        rate_hz=rate_hz,
        state_names=state_names,
        state_units=state_units,
        action_names=action_names,
        modalities=_modalities(_as_record(first, 0), modality_info),
        state_position=state_position,
        state_quaternion=state_quaternion,
        state_quaternion_order=state_quaternion_order,
        state_angles=state_angles,
    )
    spec = RecordSpec.from_metadata(metadata)
    import h5py  # imported on use, not with `import filterkit`

    with atomic_path(path) as temporary:
        with h5py.File(temporary, "x") as file:
            _write_metadata(file, metadata)
            group = file.create_group(SEQUENCES_GROUP)
            for index, record in enumerate(itertools.chain([first], records)):
                record = _as_record(record, index)
                check_record(record, spec, where=f"sequences[{index}]: ")
                _write_record(group.create_group(sequence_name(index)), record)
    return path


def _as_record(record: object, index: int) -> SequenceRecord:
    if not isinstance(record, SequenceRecord):
        raise TypeError(
            f"sequences[{index}]: expected a SequenceRecord, got {type(record).__name__}"
        )
    return record


def _modalities(
    first: SequenceRecord, info: Mapping[str, ModalityInfo] | None
) -> dict[str, ModalityInfo]:
    """Per-modality metadata, sorted by name as HDF5 lists groups; kinds not given come from ranks."""
    info = dict(info or {})
    for name, value in info.items():
        if name not in first.obs:
            raise ValueError(
                f"modality_info: expected keys among the modalities {list(first.obs)}, got {name!r}"
            )
        if not isinstance(value, ModalityInfo):
            raise TypeError(
                f"modality_info[{name!r}]: expected a ModalityInfo, got {type(value).__name__}"
            )
    modalities = {}
    for name, obs in sorted(first.obs.items()):
        check_modality_name(name)
        kind = kind_of(obs)
        if name not in info and kind is None:
            expected = "[T, Dz], [T, H, W] or [T, H, W, C]"
            raise ValueError(
                f"sequences[0]: obs/{name}: expected {expected}, got {list(obs.shape)}"
            )
        modalities[name] = info.get(name, ModalityInfo(kind or "vector"))
    return modalities


def _string_array(values: Sequence[str]) -> np.ndarray:
    import h5py

    return np.array(list(values), dtype=h5py.string_dtype())


def _write_metadata(file: h5py.File, metadata: DatasetMetadata) -> None:
    file.attrs[VERSION_ATTR] = FORMAT_VERSION
    file.attrs["rate_hz"] = metadata.rate_hz
    file.attrs["state_names"] = _string_array(metadata.state_names)
    if metadata.state_units is not None:
        file.attrs["state_units"] = _string_array(metadata.state_units)
    if metadata.action_names is not None:
        file.attrs["action_names"] = _string_array(metadata.action_names)
    for key in ("state_position", "state_quaternion", "state_angles"):
        if getattr(metadata, key) is not None:
            file.attrs[key] = _string_array(getattr(metadata, key))
    if metadata.state_quaternion_order is not None:
        file.attrs["state_quaternion_order"] = metadata.state_quaternion_order
    group = file.create_group(MODALITIES_GROUP)
    for name, info in metadata.modalities.items():
        entry = group.create_group(name)
        entry.attrs["kind"] = info.kind
        if info.names is not None:
            entry.attrs["names"] = _string_array(info.names)
        if info.units is not None:
            entry.attrs["units"] = _string_array(info.units)


def _write_record(group: h5py.Group, record: SequenceRecord) -> None:
    _write_array(group, "state", record.state)
    if record.action is not None:
        _write_array(group, "action", record.action)
    obs = group.create_group("obs")
    for name, value in record.obs.items():
        _write_array(obs, name, value)
    if record.mask:
        masks = group.create_group("mask")
        for name, value in record.mask.items():
            _write_array(masks, name, value)


def _write_array(group: h5py.Group, key: str, value: np.ndarray) -> None:
    """One array with a Fletcher-32 checksum per chunk, so that a corrupted file fails on read.

    HDF5 filters need a chunked layout, which an empty array cannot have: those are stored plain.
    """
    if value.size == 0:
        group.create_dataset(key, data=value)
    else:
        group.create_dataset(key, data=value, fletcher32=True)
