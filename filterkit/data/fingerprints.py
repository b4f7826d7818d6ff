"""A content hash of a dataset, to record in a checkpoint which data trained a model."""

from __future__ import annotations

import hashlib
import json
import os

import numpy as np

from ..sequences import Sequences
from .dataset import Dataset
from .loader import load_dataset


def _update_array(digest: hashlib._Hash, key: str, array: np.ndarray) -> None:
    # Name, dtype (little-endian) and shape go in with the bytes, so that a reshaped or retyped
    # array with the same bytes hashes differently.
    array = np.ascontiguousarray(array, dtype=array.dtype.newbyteorder("<"))
    header = json.dumps([key, array.dtype.str, list(array.shape)])
    digest.update(header.encode())
    digest.update(array.tobytes())


def fingerprint(path_or_dataset: str | os.PathLike[str] | Dataset) -> str:
    """Hex sha256 over the metadata and every array of every sequence, in sequence order.

    Depends only on content, not on the file's path, timestamps or HDF5 layout, so the same data
    gives the same string on every run and machine, and any changed value, name or unit changes it.
    """
    dataset = (
        path_or_dataset if isinstance(path_or_dataset, Dataset) else load_dataset(path_or_dataset)
    )
    digest = hashlib.sha256()
    digest.update(json.dumps(dataset.metadata.to_dict(), sort_keys=True).encode())
    for index, record in enumerate(dataset.records):
        digest.update(f"sequence {index}".encode())
        _update_array(digest, "state", record.state)
        if record.action is not None:
            _update_array(digest, "action", record.action)
        for name in sorted(record.obs):
            _update_array(digest, f"obs/{name}", record.obs[name])
        for name in sorted(record.mask):
            _update_array(digest, f"mask/{name}", record.mask[name])
    return digest.hexdigest()


def sequences_fingerprint(batch: Sequences) -> str:
    """Hex sha256 of an in-memory batch (states, actions, observations, masks), for checkpoints of
    models trained on data that never was a file (simulated tasks)."""
    digest = hashlib.sha256()
    _update_array(digest, "state", batch.states.detach().cpu().numpy())
    if batch.actions is not None:
        _update_array(digest, "action", batch.actions.detach().cpu().numpy())
    for name in sorted(batch.observations):
        _update_array(digest, f"obs/{name}", batch.observations[name].detach().cpu().numpy())
        _update_array(digest, f"mask/{name}", batch.masks[name].detach().cpu().numpy())
    return digest.hexdigest()
