"""Reading and validating a format-1 HDF5 file (see :mod:`filterkit.data.format`)."""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from .dataset import Dataset
from .format import (
    FORMAT_VERSION,
    MODALITIES_GROUP,
    SEQUENCE_PREFIX,
    SEQUENCES_GROUP,
    VERSION_ATTR,
    DatasetMetadata,
    ModalityInfo,
    SequenceRecord,
)
from .validation import RecordSpec, check_metadata, check_record

if TYPE_CHECKING:
    import h5py

_SEQUENCE_KEYS = ("state", "action", "obs", "mask")


def load_dataset(path: str | os.PathLike[str]) -> Dataset:
    """Read every sequence of the file at ``path`` into memory and validate it.

    Raises ``ValueError`` naming the file, sequence and key for a malformed file: an unknown format
    version, a missing attribute, group or array, an array whose length differs from that of
    ``state``, NaN or inf in states or actions, a mask that is not ``bool [T]``, and the other rules
    listed in :mod:`filterkit.data.format`.
    """
    import h5py  # imported on use, not with `import filterkit`

    path = Path(path)
    where = f"{path}: "
    if not path.is_file():
        raise FileNotFoundError(
            f"{path}: expected a filterkit dataset file, got "
            + ("a directory" if path.is_dir() else "no such file")
        )
    try:
        handle = h5py.File(path, "r")
    except OSError as error:
        raise ValueError(
            f"{where}not a readable HDF5 file (truncated, corrupted or another format): {error}"
        ) from error
    with handle as file:
        metadata = _read_metadata(file, where)
        spec = RecordSpec.from_metadata(metadata)
        sequences = _group(file, SEQUENCES_GROUP, where)
        records = []
        for name in _sequence_names(sequences, where):
            label = f"{where}sequence {name!r}: "
            record = _read_record(sequences[name], label)
            check_record(record, spec, where=label)
            records.append(record)
    return Dataset(metadata, records)


def _group(parent: h5py.Group, key: str, where: str) -> h5py.Group:
    import h5py

    node = parent.get(key)
    if node is None:
        raise ValueError(f"{where}missing key {key!r}")
    if not isinstance(node, h5py.Group):
        raise ValueError(f"{where}{key}: expected a group, got a dataset")
    return node


def _array(parent: h5py.Group, key: str, where: str, prefix: str = "") -> np.ndarray:
    import h5py

    node = parent[key]
    if not isinstance(node, h5py.Dataset):
        raise ValueError(f"{where}{prefix}{key}: expected an array, got a group")
    try:
        array = node[()]
    except OSError as error:
        # HDF5 verifies the Fletcher-32 checksum written with every array on read; a mismatch
        # (a flipped bit) or a truncated file surfaces here as a failed read.
        raise ValueError(
            f"{where}{prefix}{key}: cannot read the array, the file is corrupted or truncated "
            f"(checksum mismatch or missing data): {error}"
        ) from error
    if not isinstance(array, np.ndarray):
        raise ValueError(f"{where}{prefix}{key}: expected an array, got a scalar {array!r}")
    # torch.from_numpy needs native byte order; a file written on another machine may differ.
    return array if array.dtype.isnative else array.astype(array.dtype.newbyteorder("="))


def _strings(value: object, key: str, where: str) -> list[str]:
    if not isinstance(value, np.ndarray) or value.ndim != 1:
        raise ValueError(f"{where}attribute {key!r}: expected a list of str, got {value!r}")
    return [v.decode() if isinstance(v, bytes) else str(v) for v in value]


def _attr(attrs: h5py.AttributeManager, key: str, where: str, *, required: bool = True) -> object:
    if key not in attrs:
        if required:
            raise ValueError(f"{where}missing attribute {key!r}")
        return None
    return attrs[key]


def _read_metadata(file: h5py.File, where: str) -> DatasetMetadata:
    if VERSION_ATTR not in file.attrs:
        raise ValueError(f"{where}not a filterkit dataset: missing root attribute {VERSION_ATTR!r}")
    version = file.attrs[VERSION_ATTR]
    version = version.item() if isinstance(version, np.generic) else version
    if isinstance(version, bool) or not isinstance(version, int) or version != FORMAT_VERSION:
        raise ValueError(
            f"{where}unknown format version {version!r}: expected {VERSION_ATTR} = {FORMAT_VERSION}"
        )
    rate_hz = _attr(file.attrs, "rate_hz", where)
    state_names = _strings(_attr(file.attrs, "state_names", where), "state_names", where)
    optional: dict[str, object] = {}
    for key in (
        "state_units",
        "action_names",
        "state_position",
        "state_quaternion",
        "state_angles",
    ):
        value = _attr(file.attrs, key, where, required=False)
        optional[key] = None if value is None else _strings(value, key, where)
    order = _attr(file.attrs, "state_quaternion_order", where, required=False)
    optional["state_quaternion_order"] = order.decode() if isinstance(order, bytes) else order
    modalities = {}
    for name, node in _group(file, MODALITIES_GROUP, where).items():
        label = f"{where}{MODALITIES_GROUP}/{name}: "
        kind = _attr(node.attrs, "kind", label)
        fields = {}
        for key in ("names", "units"):
            value = _attr(node.attrs, key, label, required=False)
            fields[key] = None if value is None else tuple(_strings(value, key, label))
        modalities[name] = ModalityInfo(
            kind.decode() if isinstance(kind, bytes) else str(kind), **fields
        )
    return check_metadata(
        rate_hz=rate_hz.item() if isinstance(rate_hz, np.generic) else rate_hz,
        state_names=state_names,
        modalities=modalities,
        where=where,
        **optional,
    )


def _sequence_names(group: h5py.Group, where: str) -> list[str]:
    """Group names under ``/sequences`` ordered by number (text order breaks past seq_99999)."""
    pattern = re.compile(rf"{SEQUENCE_PREFIX}(\d+)")
    numbered = []
    for name in group:
        match = pattern.fullmatch(name)
        if match is None:
            raise ValueError(
                f"{where}{SEQUENCES_GROUP}/{name}: expected a name like 'seq_00000', got {name!r}"
            )
        numbered.append((int(match.group(1)), name))
    if not numbered:
        raise ValueError(f"{where}{SEQUENCES_GROUP}: expected at least one sequence, got none")
    return [name for _, name in sorted(numbered)]


def _read_record(group: h5py.Group, where: str) -> SequenceRecord:
    for key in group:
        if key not in _SEQUENCE_KEYS:
            raise ValueError(
                f"{where}unexpected key {key!r}: expected keys among {list(_SEQUENCE_KEYS)}"
            )
    if "state" not in group:
        raise ValueError(f"{where}missing key 'state'")
    obs = _group(group, "obs", where) if "obs" in group else {}
    masks = _group(group, "mask", where) if "mask" in group else {}
    return SequenceRecord(
        state=_array(group, "state", where),
        action=_array(group, "action", where) if "action" in group else None,
        obs={name: _array(obs, name, where, "obs/") for name in obs},
        mask={name: _array(masks, name, where, "mask/") for name in masks},
    )
