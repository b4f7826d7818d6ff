"""The latent filters' covariance scale after training: the maximum-likelihood factor on held-out
windows (checked against metrics.nees on the filter's own unscaled run), what it changes (the
covariances only), the protocol's three ways to set it, and checkpoints with and without it."""

from __future__ import annotations

import json

import pytest
import torch
from test_amdf_learning import WINDOW
from test_amdf_learning import config as small_config

from filterkit.amdf import AlphaMDFConfig, make_latent_filter
from filterkit.metrics import nees, nees_or_inf
from filterkit.protocol import ProtocolConfig, train_latent_filters
from filterkit.sequences import Sequences
from filterkit.training.checkpoint import read_checkpoint


def config() -> AlphaMDFConfig:
    # The lift's noise spreads the members: no stochastic layer does.
    return small_config(ensemble_size=8, init_noise_std=1.0)


def data(batch: int, steps: int, seed: int) -> Sequences:
    g = torch.Generator().manual_seed(seed)
    states = torch.randn(batch, steps, 2, generator=g, dtype=torch.float64).cumsum(1)
    obs = {"y": torch.randn(batch, steps, 3, generator=g, dtype=torch.float64)}
    actions = torch.randn(batch, steps, 1, generator=g, dtype=torch.float64)
    return Sequences(states, obs, actions)


def seeded() -> torch.Generator:
    return torch.Generator().manual_seed(9)


def model(name: str = "amdf"):
    torch.manual_seed(3)
    return make_latent_filter(name, config()).to(torch.float64).eval()


@pytest.mark.parametrize("name", ["amdf", "latent-enkf"])
def test_the_scale_is_the_mean_nees_over_the_held_out_steps_per_state_dimension(name):
    """The factor is mean NEES / D of the unscaled run (every step from N on); after it the same windows' mean NEES is D and the means are bitwise unchanged."""
    filt, windows = model(name), data(4, 9, seed=1)
    with torch.no_grad():
        before, rest = filt.run_from_states(windows, generator=seeded())
    expected = float(nees(rest.states, before.means, before.covariances).mean()) / 2
    # One chunk, so that the seeded draws are those of the run above.
    assert filt.calibrate(windows, generator=seeded()) == pytest.approx(expected, rel=1e-12)
    assert float(filt.covariance_scale) == pytest.approx(expected, rel=1e-12)
    with torch.no_grad():
        after, _ = filt.run_from_states(windows, generator=seeded())
    assert torch.equal(after.means, before.means) and torch.equal(after.members, before.members)
    torch.testing.assert_close(after.covariances, expected * before.covariances, rtol=1e-12, atol=0)
    assert float(nees(rest.states, after.means, after.covariances).mean()) == pytest.approx(2.0)
    # A second fit starts from scale 1: the same factor.
    assert filt.calibrate(windows, generator=seeded()) == pytest.approx(expected, rel=1e-12)


def test_padded_steps_do_not_count_and_bad_windows_change_nothing():
    filt, windows = model(), data(3, 10, seed=2)
    valid = torch.ones(3, 10, dtype=torch.bool)
    valid[1, 6:] = False
    with torch.no_grad():
        before, rest = filt.run_from_states(windows, generator=seeded())
    values = nees_or_inf(rest.states, before.means, before.covariances)[valid[:, WINDOW:]]
    # Steps whose covariance is not positive definite (this untrained filter has some) are out.
    expected = float(values[values.isfinite()].mean()) / 2
    scale = filt.calibrate(windows, valid=valid, generator=seeded())
    assert scale == pytest.approx(expected, rel=1e-12)
    for bad, message in (
        (dict(windows=data(2, WINDOW, seed=3)), "expected more than N = 2 steps"),
        (dict(windows=windows, valid=valid[:, :5]), r"valid: expected a bool \[N, W\]"),
        (dict(windows=windows.select(slice(0, 0))), "at least one held-out window"),
    ):
        with pytest.raises(ValueError, match=message):
            filt.calibrate(**bad)
        assert float(filt.covariance_scale) == scale


def test_a_checkpoint_written_before_the_scale_existed_loads_with_scale_one():
    filt = model()
    state = filt.state_dict()
    del state["covariance_scale"]
    filt.covariance_scale.fill_(5.0)
    filt.load_state_dict(state)
    assert float(filt.covariance_scale) == 1.0


def _cfg() -> ProtocolConfig:
    return ProtocolConfig(train_steps=2, train_seconds=None, batch_size=4, window=6, seed=4)


def test_the_latent_protocol_fits_the_scale_on_the_calibration_sequences_only_when_given(tmp_path):
    """Given calibration sequences, each latent filter's scale is fitted on them (its record and
    its checkpoint's kept model say so); without, it stays 1 (the loss's own calibration)."""
    train, val, held_out = data(8, 8, seed=5), data(3, 8, seed=6), data(2, 12, seed=7)
    names = ["amdf", "latent-enkf"]
    records: dict = {}
    fitted = train_latent_filters(
        names,
        config(),
        train,
        val,
        _cfg(),
        records=records,
        checkpoint_root=tmp_path,
        calibration=held_out,
    )
    plain_records: dict = {}
    plain = train_latent_filters(names, config(), train, val, _cfg(), records=plain_records)
    for name in names:
        scale = records[name]["covariance_scale"]
        assert records[name]["calibrated_on"]["windows"] == 2
        assert records[name]["calibrated_on"]["window_steps"] == 12
        assert float(fitted[name].covariance_scale) == scale
        saved = json.loads((tmp_path / name / "config.json").read_text())["after_training"]
        assert saved["covariance_scale"] == scale
        state, _ = read_checkpoint(tmp_path / name)
        assert float(state["best_model"]["covariance_scale"]) == scale
        # Trained alike: the same filter, refitted from scale 1 on the same sequences, with the
        # protocol's seed for the calibration's draws (the lift's noise).
        again = plain[name].calibrate(
            held_out, batch_size=4, generator=torch.Generator().manual_seed(4 + 2000)
        )
        assert again == pytest.approx(scale, rel=1e-10)
        assert plain_records[name]["covariance_scale"] is None
        assert plain_records[name]["calibrated_on"] is None


def test_the_latent_protocol_sets_a_given_scale_and_refuses_both_before_training(monkeypatch):
    train, val = data(8, 8, seed=5), data(3, 8, seed=6)
    records: dict = {}
    given = train_latent_filters(
        ["amdf"], config(), train, val, _cfg(), records=records, covariance_scales={"amdf": 3.5}
    )
    assert float(given["amdf"].covariance_scale) == 3.5
    assert records["amdf"]["covariance_scale"] == 3.5
    assert records["amdf"]["calibrated_on"] == {"given": True}
    monkeypatch.setattr(
        "filterkit.protocol.latent_protocol.Trainer",
        lambda *a, **k: pytest.fail("trained before the check"),
    )
    for options, message in (
        ({"covariance_scales": {"amdf": 2.0}, "calibration": val}, "either given or fitted"),
        ({"covariance_scales": {}}, r"expected a scale for \['amdf'\]"),
    ):
        with pytest.raises(ValueError, match=message):
            train_latent_filters(["amdf"], config(), train, val, _cfg(), **options)
