"""Dataset files carry HDF5 Fletcher-32 checksums; corrupted, truncated or foreign files fail clearly."""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np
import pytest

from filterkit.data import SequenceRecord, load_dataset, save_dataset

META = dict(rate_hz=10.0, state_names=["p", "v"])


def _records() -> list[SequenceRecord]:
    rng = np.random.default_rng(3)
    return [
        SequenceRecord(
            state=rng.normal(size=(40, 2)),
            action=None,
            obs={"y": rng.normal(size=(40, 1)).astype(np.float32)},
            mask={"y": rng.random(40) > 0.2},
        )
        for _ in range(2)
    ]


def _saved(tmp_path: Path) -> Path:
    return save_dataset(tmp_path / "data.h5", _records(), **META)


def test_every_array_is_written_with_a_checksum(tmp_path: Path) -> None:
    path = _saved(tmp_path)
    with h5py.File(path, "r") as file:
        arrays = []
        file.visititems(
            lambda name, node: arrays.append(node) if isinstance(node, h5py.Dataset) else None
        )
        assert len(arrays) == 2 * 3  # state, obs/y, mask/y per sequence
        assert all(node.fletcher32 for node in arrays)
    loaded = load_dataset(path)
    np.testing.assert_array_equal(loaded.records[1].state, _records()[1].state)


def _flip_bit_in(path: Path, dataset: str, *, byte: int = 5, bit: int = 3) -> None:
    """Flip one bit inside the first stored chunk of ``dataset``."""
    with h5py.File(path, "r") as file:
        offset = file[dataset].id.get_chunk_info(0).byte_offset
    with open(path, "r+b") as handle:
        handle.seek(offset + byte)
        value = handle.read(1)[0]
        handle.seek(offset + byte)
        handle.write(bytes([value ^ (1 << bit)]))


@pytest.mark.parametrize("dataset", ["sequences/seq_00001/state", "sequences/seq_00000/obs/y"])
def test_one_flipped_bit_is_detected_on_read(tmp_path: Path, dataset: str) -> None:
    path = _saved(tmp_path)
    _flip_bit_in(path, dataset)
    key = dataset.rsplit("/", 1)[-1] if "obs" not in dataset else "obs/y"
    with pytest.raises(ValueError, match=rf"{key}: cannot read the array, the file is corrupted"):
        load_dataset(path)


def test_truncated_and_foreign_files_fail_with_the_path(tmp_path: Path) -> None:
    path = _saved(tmp_path)
    truncated = tmp_path / "truncated.h5"
    truncated.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(ValueError, match=r"truncated\.h5: not a readable HDF5 file"):
        load_dataset(truncated)
    text = tmp_path / "notes.h5"
    text.write_text("state,action\n1,2\n")
    with pytest.raises(ValueError, match=r"notes\.h5: not a readable HDF5 file"):
        load_dataset(text)
    with pytest.raises(
        FileNotFoundError, match=r"missing\.h5: expected a filterkit dataset file, got no such file"
    ):
        load_dataset(tmp_path / "missing.h5")
    with pytest.raises(FileNotFoundError, match="got a directory"):
        load_dataset(tmp_path)
