"""benchmarks/robot_shaped_file.py: the IMU corruption by its statistics, the recording's layout
and units, and the refusals that come before any simulation."""

from __future__ import annotations

import importlib
from pathlib import Path

import numpy as np
import pytest

from filterkit.data import SequenceRecord

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


@pytest.fixture(scope="module")
def builder():
    with pytest.MonkeyPatch.context() as patch:
        patch.syspath_prepend(str(BENCHMARKS))
        yield importlib.import_module("robot_shaped_file")


def test_the_imu_gets_an_offset_a_random_walk_bias_and_white_noise(builder):
    steps, channels = 4000, 400
    clean = np.zeros((steps, channels), dtype=np.float32)
    corrupted = builder.corrupt_imu(clean, rng=np.random.default_rng(0))
    assert corrupted.dtype == np.float32
    noisy = corrupted.astype(np.float64)
    # First frame: offset + white noise; frame to frame: a bias step + two white draws.
    first = np.hypot(builder.OFFSET_STD, builder.WHITE_STD)
    assert noisy[0].std() == pytest.approx(first, rel=0.1)
    step = np.sqrt(builder.BIAS_STEP_STD**2 + 2 * builder.WHITE_STD**2)
    assert np.diff(noisy, axis=0).std() == pytest.approx(step, rel=0.01)
    # The bias wanders: after t frames its spread is BIAS_STEP_STD sqrt(t) on top of the rest.
    late = np.sqrt(first**2 + builder.BIAS_STEP_STD**2 * (steps - 1))
    assert noisy[-1].std() == pytest.approx(late, rel=0.1)
    again = builder.corrupt_imu(clean, rng=np.random.default_rng(0))
    np.testing.assert_array_equal(again, corrupted)


def test_the_recording_is_the_trials_end_to_end_with_position_in_mm(builder):
    rng = np.random.default_rng(1)
    trials = [
        SequenceRecord(
            state=rng.normal(size=(5, 7)),
            action=rng.normal(size=(5, 40)),
            obs={"imu": rng.normal(size=(5, 30)).astype(np.float32)},
        )
        for _ in range(3)
    ]
    record = builder.robot_shaped_record(trials, noise_seed=4)
    state = np.concatenate([t.state for t in trials])
    assert record.steps == 15
    np.testing.assert_array_equal(record.state[:, :3], 1000.0 * state[:, :3])
    np.testing.assert_array_equal(record.state[:, 3:], state[:, 3:])
    np.testing.assert_array_equal(record.action, np.concatenate([t.action for t in trials]))
    assert trials[0].state[0, 0] == state[0, 0]  # the trials themselves are left as they were
    imu = np.concatenate([t.obs["imu"] for t in trials])
    expected = builder.corrupt_imu(imu, rng=np.random.default_rng(4))
    np.testing.assert_array_equal(record.obs["imu"], expected)


def test_an_existing_file_is_kept_unless_overwrite_and_checked_before_simulating(builder, tmp_path):
    out = tmp_path / "robot.h5"
    out.write_bytes(b"kept")
    assert builder.main(["--out", str(out)]) == 2
    assert out.read_bytes() == b"kept"
    blocker = tmp_path / "file"
    blocker.write_text("")
    with pytest.raises(ValueError, match="--out: cannot write"):
        builder.write_robot_shaped_file(blocker / "robot.h5", noise_seed=0, overwrite=False)
