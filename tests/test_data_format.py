"""The HDF5 sequence format: round trips, atomic writes, validation, normalisation, windows, splits."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from filterkit.data import (
    ModalityInfo,
    NormalizationStats,
    SequenceRecord,
    WindowDataset,
    collate_windows,
    fingerprint,
    kfold_splits,
    load_dataset,
    save_dataset,
    train_val_split,
    windows_to_sequences,
)
from filterkit.sequences import Sequences

META = dict(
    rate_hz=20.0,
    state_names=["x", "y", "heading"],
    state_units=["m", "m", "rad"],
    action_names=["v", "omega"],
    modality_info={"imu": ModalityInfo("vector", names=["ax", "ay"], units=["m/s^2", "m/s^2"])},
)


def make_records(lengths=(12, 9, 15), *, seed=0) -> list[SequenceRecord]:
    """Records with every kind of array: float64 state, float32 action and vector, uint8 RGB and float gray images."""
    rng = np.random.default_rng(seed)
    records = []
    for steps in lengths:
        records.append(
            SequenceRecord(
                state=rng.normal(size=(steps, 3)),
                action=rng.normal(size=(steps, 2)).astype(np.float32),
                obs={
                    "imu": rng.normal(size=(steps, 2)).astype(np.float32),
                    "rgb": rng.integers(0, 256, size=(steps, 4, 5, 3), dtype=np.uint8),
                    "depth": rng.random(size=(steps, 4, 5)).astype(np.float32),
                },
                mask={"rgb": rng.random(steps) > 0.3},
            )
        )
    return records


def assert_records_equal(a: SequenceRecord, b: SequenceRecord) -> None:
    assert a.state.dtype == b.state.dtype and np.array_equal(a.state, b.state)
    assert (a.action is None) == (b.action is None)
    if a.action is not None:
        assert a.action.dtype == b.action.dtype and np.array_equal(a.action, b.action)
    assert sorted(a.obs) == sorted(b.obs) and sorted(a.mask) == sorted(b.mask)
    for m in a.obs:
        assert a.obs[m].dtype == b.obs[m].dtype and np.array_equal(a.obs[m], b.obs[m])
    for m in a.mask:
        assert b.mask[m].dtype == np.bool_ and np.array_equal(a.mask[m], b.mask[m])


# --- round trip ---------------------------------------------------------------------------------


def test_round_trip_keeps_values_dtypes_lengths_and_metadata(tmp_path: Path) -> None:
    records = make_records()
    path = save_dataset(tmp_path / "data.h5", records, **META)
    dataset = load_dataset(path)

    assert len(dataset) == 3 and dataset.lengths == [12, 9, 15]
    for original, loaded in zip(records, dataset.records):
        assert_records_equal(original, loaded)
    assert dataset.records[0].obs["rgb"].dtype == np.uint8
    meta = dataset.metadata
    assert meta.rate_hz == 20.0
    assert meta.state_names == ("x", "y", "heading") and meta.state_units == ("m", "m", "rad")
    assert meta.action_names == ("v", "omega")
    assert meta.modalities["imu"] == ModalityInfo("vector", ("ax", "ay"), ("m/s^2", "m/s^2"))
    assert meta.modalities["rgb"].kind == "image" and meta.modalities["depth"].kind == "image"
    assert dataset.modalities == ("depth", "imu", "rgb")


def test_minimal_file_without_actions_masks_or_units(tmp_path: Path) -> None:
    records = [
        SequenceRecord(state=np.zeros((4, 1), np.float32), obs={"z": np.ones((4, 2), np.float64)})
    ]
    dataset = load_dataset(save_dataset(tmp_path / "d.h5", records, rate_hz=1, state_names=["p"]))
    assert dataset.metadata.state_units is None and dataset.metadata.action_names is None
    assert dataset.records[0].action is None and dataset.records[0].mask == {}
    batch = dataset.to_sequences()
    assert batch.actions is None and bool(batch.masks["z"].all())


def test_sequences_round_trip_with_channels_first_images(tmp_path: Path) -> None:
    g = torch.Generator().manual_seed(0)
    batch = Sequences(
        states=torch.randn(2, 6, 3, generator=g),
        observations={
            "imu": torch.randn(2, 6, 2, generator=g),
            "rgb": torch.rand(2, 6, 3, 4, 5, generator=g),
        },
        actions=torch.randn(2, 6, 2, generator=g),
        masks={"imu": torch.rand(2, 6, generator=g) > 0.5},
    )
    dataset = load_dataset(save_dataset(tmp_path / "s.h5", batch, **META))
    # Files hold images channels last, tensors channels first.
    assert dataset.records[0].obs["rgb"].shape == (6, 4, 5, 3)
    assert "rgb" not in dataset.records[0].mask  # all-true masks are not stored
    again = dataset.to_sequences()
    assert torch.equal(again.states, batch.states) and torch.equal(again.actions, batch.actions)
    for m in batch.observations:
        assert torch.equal(again.observations[m], batch.observations[m])
        assert torch.equal(again.masks[m], batch.masks[m])


def test_to_sequences_shapes_selection_and_cropping(tmp_path: Path) -> None:
    dataset = load_dataset(save_dataset(tmp_path / "d.h5", make_records(), **META))
    with pytest.raises(
        ValueError, match=r"equal length, got lengths \[9, 12, 15\].*crop_to_shortest"
    ):
        dataset.to_sequences()
    batch = dataset.to_sequences(crop_to_shortest=True, dtype=torch.float64)
    assert batch.states.shape == (3, 9, 3) and batch.actions.shape == (3, 9, 2)
    assert batch.observations["rgb"].shape == (3, 9, 3, 4, 5) and batch.observations[
        "depth"
    ].shape == (3, 9, 1, 4, 5)
    assert batch.observations["rgb"].dtype == torch.float64
    record = dataset.records[2]
    assert torch.equal(
        batch.observations["rgb"][2, :, 1],
        torch.from_numpy(record.obs["rgb"][:9, :, :, 1]).double(),
    )
    assert torch.equal(batch.masks["rgb"][2], torch.from_numpy(record.mask["rgb"][:9]))
    one = dataset.to_sequences([1], modalities=["imu"])
    assert list(one.observations) == ["imu"] and one.states.shape == (1, 9, 3)
    with pytest.raises(ValueError, match="modalities: expected names among .* got 'lidar'"):
        dataset.to_sequences([1], modalities=["lidar"])


# --- atomic writes and overwrite ------------------------------------------------------------------


class FailingAfterFirst(list):
    """A list of records whose iteration fails after the first record, i.e. in the middle of a write."""

    def __iter__(self):
        yield self[0]
        raise RuntimeError("recording source went away")


def test_failed_write_leaves_no_file_and_no_temporary(tmp_path: Path) -> None:
    target = tmp_path / "new.h5"
    with pytest.raises(RuntimeError, match="went away"):
        save_dataset(target, FailingAfterFirst(make_records()), **META)
    assert list(tmp_path.iterdir()) == []


def test_failed_overwrite_keeps_the_old_file_intact(tmp_path: Path) -> None:
    target = save_dataset(tmp_path / "data.h5", make_records(seed=1), **META)
    before = fingerprint(target)
    with pytest.raises(RuntimeError):
        save_dataset(target, FailingAfterFirst(make_records(seed=2)), **META, overwrite=True)
    # A record that fails validation part-way through is a failure mid-write as well.
    bad = make_records(seed=2)
    bad[2].state[3, 0] = np.nan
    with pytest.raises(
        ValueError,
        match=r"sequences\[2\]: state: expected finite values, got nan at index \[3, 0\]",
    ):
        save_dataset(target, bad, **META, overwrite=True)
    assert list(tmp_path.iterdir()) == [target]
    assert fingerprint(target) == before


def test_refuses_to_overwrite_unless_asked(tmp_path: Path) -> None:
    target = save_dataset(tmp_path / "data.h5", make_records(seed=1), **META)
    with pytest.raises(FileExistsError, match="exists; pass overwrite=True"):
        save_dataset(target, make_records(seed=2), **META)
    assert_records_equal(load_dataset(target).records[0], make_records(seed=1)[0])
    save_dataset(target, make_records(seed=2), **META, overwrite=True)
    assert_records_equal(load_dataset(target).records[0], make_records(seed=2)[0])
    assert list(tmp_path.iterdir()) == [target]


def test_save_validates_arguments(tmp_path: Path) -> None:
    records = make_records()
    with pytest.raises(ValueError, match=r"sequences\[0\]: state: expected 2 columns"):
        save_dataset(
            tmp_path / "a.h5", records, **{**META, "state_names": ["x", "y"], "state_units": None}
        )
    with pytest.raises(ValueError, match="state_units: expected 3 entries"):
        save_dataset(tmp_path / "a.h5", records, **{**META, "state_units": ["m"]})
    with pytest.raises(ValueError, match="rate_hz: expected a positive finite float"):
        save_dataset(tmp_path / "a.h5", records, **{**META, "rate_hz": 0.0})
    with pytest.raises(ValueError, match="modality_info: expected keys among .* got 'lidar'"):
        save_dataset(
            tmp_path / "a.h5",
            records,
            **{**META, "modality_info": {"lidar": ModalityInfo("vector")}},
        )
    with pytest.raises(ValueError, match="sequences: expected at least one sequence"):
        save_dataset(tmp_path / "a.h5", [], **META)
    assert list(tmp_path.iterdir()) == []


# --- malformed files, crafted with h5py -----------------------------------------------------------


def write_by_hand(path: Path) -> None:
    """A valid two-sequence file written with h5py alone, as a user's own tool would."""
    rng = np.random.default_rng(3)
    with h5py.File(path, "w") as f:
        f.attrs["filterkit_format"] = 1
        f.attrs["rate_hz"] = 10.0
        f.attrs["state_names"] = ["x", "v"]
        f.attrs["action_names"] = ["force"]
        f.create_group("modalities/imu").attrs["kind"] = "vector"
        for index, steps in enumerate((6, 5)):
            seq = f.create_group(f"sequences/seq_{index:05d}")
            seq["state"] = rng.normal(size=(steps, 2))
            seq["action"] = rng.normal(size=(steps, 1))
            seq["obs/imu"] = rng.normal(size=(steps, 3))
            seq["mask/imu"] = np.ones(steps, dtype=bool)


def test_hand_written_file_loads(tmp_path: Path) -> None:
    write_by_hand(tmp_path / "hand.h5")
    dataset = load_dataset(tmp_path / "hand.h5")
    assert dataset.lengths == [6, 5] and dataset.metadata.state_names == ("x", "v")
    assert dataset.metadata.modalities == {"imu": ModalityInfo("vector")}


def _replace(f: h5py.File, key: str, value: np.ndarray) -> None:
    del f[key]
    f[key] = value


MALFORMED = {
    "no version": (
        lambda f: f.attrs.__delitem__("filterkit_format"),
        "missing root attribute 'filterkit_format'",
    ),
    "future version": (
        lambda f: f.attrs.__setitem__("filterkit_format", 2),
        "unknown format version 2",
    ),
    "no rate": (lambda f: f.attrs.__delitem__("rate_hz"), "missing attribute 'rate_hz'"),
    "no modalities group": (lambda f: f.__delitem__("modalities"), "missing key 'modalities'"),
    "no kind": (
        lambda f: f["modalities/imu"].attrs.__delitem__("kind"),
        "modalities/imu: missing attribute 'kind'",
    ),
    "no sequences": (lambda f: f.__delitem__("sequences"), "missing key 'sequences'"),
    "bad sequence name": (
        lambda f: f.move("sequences/seq_00001", "sequences/run1"),
        "expected a name like 'seq_00000'",
    ),
    "no state": (
        lambda f: f.__delitem__("sequences/seq_00001/state"),
        "sequence 'seq_00001': missing key 'state'",
    ),
    "no obs": (
        lambda f: f.__delitem__("sequences/seq_00000/obs/imu"),
        "sequence 'seq_00000': missing key 'obs/imu'",
    ),
    "no action": (
        lambda f: f.__delitem__("sequences/seq_00001/action"),
        "sequence 'seq_00001': missing key 'action'",
    ),
    "misspelt key": (
        lambda f: f.move("sequences/seq_00000/action", "sequences/seq_00000/actions"),
        "sequence 'seq_00000': unexpected key 'actions'",
    ),
    "short action": (
        lambda f: _replace(f, "sequences/seq_00001/action", np.zeros((4, 1))),
        r"sequence 'seq_00001': action: expected length T=5 \(that of state\), got 4",
    ),
    "long obs": (
        lambda f: _replace(f, "sequences/seq_00000/obs/imu", np.zeros((7, 3))),
        r"sequence 'seq_00000': obs/imu: expected length T=6 \(that of state\), got 7",
    ),
    "obs width differs": (
        lambda f: _replace(f, "sequences/seq_00001/obs/imu", np.zeros((5, 4))),
        r"sequence 'seq_00001': obs/imu: expected shape \[T, 3\], got \[5, 4\]",
    ),
    "state columns": (
        lambda f: _replace(f, "sequences/seq_00000/state", np.zeros((6, 3))),
        "sequence 'seq_00000': state: expected 2 columns",
    ),
    "nan state": (
        lambda f: f["sequences/seq_00001/state"].__setitem__((2, 1), np.nan),
        r"sequence 'seq_00001': state: expected finite values, got nan at index \[2, 1\]",
    ),
    "inf state": (
        lambda f: f["sequences/seq_00000/state"].__setitem__((0, 0), np.inf),
        "sequence 'seq_00000': state: expected finite values, got inf",
    ),
    "integer state": (
        lambda f: _replace(f, "sequences/seq_00000/state", np.zeros((6, 2), dtype=np.int64)),
        "sequence 'seq_00000': state: expected a float array",
    ),
    "mask dtype": (
        lambda f: _replace(f, "sequences/seq_00000/mask/imu", np.ones(6, dtype=np.uint8)),
        "sequence 'seq_00000': mask/imu: expected dtype bool, got uint8",
    ),
    "mask length": (
        lambda f: _replace(f, "sequences/seq_00001/mask/imu", np.ones(4, dtype=bool)),
        r"sequence 'seq_00001': mask/imu: expected shape \[T=5\]",
    ),
    "nan where present": (
        lambda f: f["sequences/seq_00000/obs/imu"].__setitem__((1, 0), np.nan),
        "sequence 'seq_00000': obs/imu: expected finite values where present",
    ),
}


@pytest.mark.parametrize("case", sorted(MALFORMED))
def test_malformed_file_errors_name_the_problem(tmp_path: Path, case: str) -> None:
    path = tmp_path / "bad.h5"
    write_by_hand(path)
    corrupt, message = MALFORMED[case]
    with h5py.File(path, "r+") as f:
        corrupt(f)
    with pytest.raises(ValueError, match=message) as error:
        load_dataset(path)
    assert str(path) in str(error.value)


def test_nan_in_a_masked_step_is_allowed(tmp_path: Path) -> None:
    path = tmp_path / "gaps.h5"
    write_by_hand(path)
    with h5py.File(path, "r+") as f:
        f["sequences/seq_00000/obs/imu"][1] = np.nan
        f["sequences/seq_00000/mask/imu"][1] = False
    assert np.isnan(load_dataset(path).records[0].obs["imu"][1]).all()


# --- normalisation ------------------------------------------------------------------------------


def test_stats_use_only_the_training_sequences(tmp_path: Path) -> None:
    records = make_records(lengths=(10, 8, 12, 9))
    # The held-out sequence is far from the rest, so any leakage would show in the statistics.
    records[3].state += 100.0
    dataset = load_dataset(save_dataset(tmp_path / "d.h5", records, **META))
    train = [0, 1, 2]
    stats = NormalizationStats.compute(dataset, train)

    state = np.concatenate([records[i].state for i in train])
    np.testing.assert_allclose(stats.stats["state"].mean, state.mean(0), rtol=1e-12)
    np.testing.assert_allclose(stats.stats["state"].std, state.std(0), rtol=1e-12)
    action = np.concatenate([records[i].action for i in train]).astype(np.float64)
    np.testing.assert_allclose(stats.stats["action"].mean, action.mean(0), rtol=1e-6)
    # Images: per channel, over present steps only.
    rgb = np.concatenate([records[i].obs["rgb"][records[i].mask["rgb"]] for i in train]).reshape(
        -1, 3
    )
    np.testing.assert_allclose(stats.stats["obs/rgb"].mean, rgb.mean(0), rtol=1e-12)
    np.testing.assert_allclose(stats.stats["obs/rgb"].std, rgb.std(0), rtol=1e-12)
    assert stats.stats["obs/depth"].mean.shape == (1,)

    everything = NormalizationStats.compute(dataset)
    assert not np.allclose(everything.stats["state"].mean, stats.stats["state"].mean)

    scalar = NormalizationStats.compute(dataset, train, images="scalar")
    np.testing.assert_allclose(scalar.stats["obs/rgb"].mean, [rgb.mean()], rtol=1e-12)


def test_normalize_inverts_and_serialises(tmp_path: Path) -> None:
    records = make_records()
    for record in records:
        record.obs["imu"][:, 1] = 0.5  # a constant column keeps std 1 instead of dividing by 0
    dataset = load_dataset(save_dataset(tmp_path / "d.h5", records, **META))
    stats = NormalizationStats.compute(dataset, [0, 1])
    assert stats.stats["obs/imu"].std[1] == 1.0

    batch = dataset.to_sequences([0, 1], crop_to_shortest=True, dtype=torch.float64)
    normed = stats.normalize_sequences(batch)
    assert normed.observations["rgb"].dtype == torch.float64
    for key, value, back in [
        ("state", batch.states, normed.states),
        ("action", batch.actions, normed.actions),
        ("obs/rgb", batch.observations["rgb"], normed.observations["rgb"]),
        ("obs/imu", batch.observations["imu"], normed.observations["imu"]),
    ]:
        torch.testing.assert_close(stats.denormalize(key, back), value)
    full = torch.from_numpy(np.concatenate([records[0].state, records[1].state]))
    torch.testing.assert_close(
        stats.normalize("state", full).mean(0), torch.zeros(3, dtype=torch.float64)
    )
    torch.testing.assert_close(
        stats.normalize("state", full).std(0, correction=0), torch.ones(3, dtype=torch.float64)
    )
    uint8 = torch.from_numpy(records[0].obs["rgb"]).permute(0, 3, 1, 2)
    assert stats.normalize("obs/rgb", uint8).dtype == torch.float32

    restored = NormalizationStats.from_dict(json.loads(json.dumps(stats.to_dict())))
    assert restored.to_dict() == stats.to_dict()
    torch.testing.assert_close(
        restored.normalize("state", full), stats.normalize("state", full), rtol=0, atol=0
    )
    with pytest.raises(KeyError, match="got 'obs/lidar'"):
        stats.normalize("obs/lidar", full)


# --- windows ------------------------------------------------------------------------------------


@pytest.mark.parametrize(("window", "stride"), [(1, 1), (4, 1), (4, 3), (9, 2), (13, 5), (16, 1)])
def test_window_count(window: int, stride: int) -> None:
    lengths = (12, 9, 15)
    expected = sum((t - window) // stride + 1 for t in lengths if t >= window)
    assert len(WindowDataset(make_records(lengths), window, stride=stride)) == expected


def test_window_contents_collate_and_sequences(tmp_path: Path) -> None:
    records = make_records()
    dataset = load_dataset(save_dataset(tmp_path / "d.h5", records, **META))
    windows = WindowDataset(dataset, 4, stride=3, modalities=["imu", "rgb"])
    item = windows[4]  # sequence 0 (T=12) gives the 3 windows starting at 0, 3 and 6
    assert (item["sequence"], item["start"]) == (1, 3)
    record = records[1]
    assert torch.equal(item["state"], torch.from_numpy(record.state[3:7]).float())
    assert torch.equal(item["action"], torch.from_numpy(record.action[3:7]))
    assert sorted(item["obs"]) == ["imu", "rgb"]
    assert torch.equal(
        item["obs"]["rgb"], torch.from_numpy(record.obs["rgb"][3:7]).permute(0, 3, 1, 2).float()
    )
    assert torch.equal(item["mask"]["rgb"], torch.from_numpy(record.mask["rgb"][3:7]))
    assert bool(item["mask"]["imu"].all()) and item["mask"]["imu"].shape == (4,)

    loader = DataLoader(windows, batch_size=3, shuffle=False, collate_fn=collate_windows)
    batch = next(iter(loader))
    assert batch["state"].shape == (3, 4, 3) and batch["action"].shape == (3, 4, 2)
    assert batch["obs"]["rgb"].shape == (3, 4, 3, 4, 5) and batch["mask"]["rgb"].shape == (3, 4)
    assert batch["start"].tolist() == [0, 3, 6] and batch["sequence"].tolist() == [0, 0, 0]
    sequences = windows_to_sequences(batch)
    assert isinstance(sequences, Sequences) and sequences.batch_size == 3 and sequences.steps == 4
    assert torch.equal(sequences.states[1], torch.from_numpy(records[0].state[3:7]).float())


def test_windows_apply_stats_and_validate_records() -> None:
    records = make_records()
    stats = NormalizationStats.compute(records, [0])
    item = WindowDataset(records, 5, stats=stats)[0]
    torch.testing.assert_close(
        item["state"], stats.normalize("state", torch.from_numpy(records[0].state[:5]).float())
    )
    bad = make_records()
    bad[1].state = bad[1].state[:, :2]
    with pytest.raises(ValueError, match=r"records\[1\]: state: expected 3 columns"):
        WindowDataset(bad, 5)
    with pytest.raises(ValueError, match="window: expected a positive integer"):
        WindowDataset(records, 0)


# --- splits -------------------------------------------------------------------------------------


@pytest.mark.parametrize(("n", "k"), [(10, 3), (7, 7), (5, 2), (23, 4)])
def test_kfold_properties(n: int, k: int) -> None:
    folds = kfold_splits(n, k, seed=4)
    assert len(folds) == k
    tests = [test for _, test in folds]
    assert sorted(i for test in tests for i in test) == list(range(n))
    assert max(map(len, tests)) - min(map(len, tests)) <= 1
    for train, test in folds:
        assert sorted(train + test) == list(range(n)) and not set(train) & set(test)
        assert all(isinstance(i, int) for i in train + test)
    assert kfold_splits(n, k, seed=4) == folds


def test_kfold_seed_and_errors() -> None:
    assert kfold_splits(20, 4, seed=0) != kfold_splits(20, 4, seed=1)
    with pytest.raises(
        ValueError, match=r"k: expected an integer in \[2, num_sequences=3\], got 4"
    ):
        kfold_splits(3, 4)
    with pytest.raises(ValueError, match="got 1"):
        kfold_splits(3, 1)


def test_train_val_split() -> None:
    indices = [3, 8, 1, 9, 4, 6, 0, 7]
    train, val = train_val_split(indices, 0.25, seed=2)
    assert len(val) == 2 and len(train) == 6 and sorted(train + val) == sorted(indices)
    assert train_val_split(indices, 0.25, seed=2) == (train, val)
    assert len(train_val_split(indices[:2], 0.01, seed=0)[1]) == 1  # at least one each side
    with pytest.raises(ValueError, match=r"val_fraction: expected a float in \(0, 1\)"):
        train_val_split(indices, 1.0, seed=0)


# --- fingerprint --------------------------------------------------------------------------------


def tiny_records() -> list[SequenceRecord]:
    return [
        SequenceRecord(
            state=np.arange(6, dtype=np.float64).reshape(3, 2),
            obs={"cam": np.arange(12, dtype=np.uint8).reshape(3, 2, 2)},
            mask={"cam": np.array([True, False, True])},
        ),
        SequenceRecord(state=np.ones((2, 2)), obs={"cam": np.zeros((2, 2, 2), np.uint8)}),
    ]


def test_fingerprint_is_stable(tmp_path: Path) -> None:
    a = save_dataset(tmp_path / "a.h5", tiny_records(), rate_hz=5.0, state_names=["p", "q"])
    b = save_dataset(tmp_path / "b.h5", tiny_records(), rate_hz=5.0, state_names=["p", "q"])
    assert fingerprint(a) == fingerprint(b) == fingerprint(load_dataset(a))
    # A fixed value: the hash must not depend on the run (dict order, hash seeds, file timestamps).
    assert fingerprint(a) == "b75fc621358e5bffc2ed749b611db73a85af7ee65eefad341d0e6cca0e19325a"


@pytest.mark.parametrize("change", ["value", "dtype", "mask", "name", "rate", "order"])
def test_fingerprint_changes_with_the_data(tmp_path: Path, change: str) -> None:
    base = fingerprint(
        save_dataset(tmp_path / "a.h5", tiny_records(), rate_hz=5.0, state_names=["p", "q"])
    )
    records, meta = tiny_records(), dict(rate_hz=5.0, state_names=["p", "q"])
    if change == "value":
        records[0].state[2, 1] += 1e-9
    elif change == "dtype":
        records[0].state = records[0].state.astype(np.float32)
    elif change == "mask":
        records[0].mask["cam"][1] = True
    elif change == "name":
        meta["state_names"] = ["p", "r"]
    elif change == "rate":
        meta["rate_hz"] = 5.5
    elif change == "order":
        records = records[::-1]
    assert fingerprint(save_dataset(tmp_path / "b.h5", records, **meta)) != base
