"""Property tests: random lengths, dtypes, NaN placements and masks give a correct round trip or a clear error."""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from filterkit.data import SequenceRecord, load_dataset, save_dataset


@settings(max_examples=25, deadline=None)
@given(
    steps=st.integers(1, 30),
    width=st.integers(1, 4),
    dtype=st.sampled_from([np.float32, np.float64]),
    seed=st.integers(0, 2**16),
    nan_share=st.floats(0.0, 0.5),
    nan_in_present=st.booleans(),
)
def test_dataset_round_trip_or_clear_error(steps, width, dtype, seed, nan_share, nan_in_present):
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(steps, width)).astype(dtype)
    mask = rng.random(steps) >= nan_share
    obs[~mask] = np.nan  # placeholders at masked steps are allowed
    present = np.flatnonzero(mask)
    if nan_in_present and present.size:
        obs[present[0], rng.integers(width)] = np.nan
    record = SequenceRecord(
        state=rng.normal(size=(steps, 2)), action=None, obs={"y": obs}, mask={"y": mask}
    )
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "d.h5"
        try:
            save_dataset(path, [record], rate_hz=5.0, state_names=["a", "b"])
        except ValueError as error:
            # The only invalid case generated: NaN where the modality is present.
            assert nan_in_present and present.size
            assert (
                f"obs/y: expected finite values where present, got nan at index [{present[0]},"
                in str(error)
            )
            assert not path.exists()
            return
        assert not (nan_in_present and present.size)
        loaded = load_dataset(path).records[0]
    np.testing.assert_array_equal(loaded.mask["y"], mask)
    assert loaded.obs["y"].dtype == dtype
    np.testing.assert_array_equal(loaded.obs["y"][mask], obs[mask])
    np.testing.assert_array_equal(loaded.state, record.state)
