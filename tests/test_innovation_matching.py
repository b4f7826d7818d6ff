"""Covariances matched to the innovations (filterkit.innovation_matching, issue 23), checked by
value: the NIS statistics against metrics.nis, the running factor against a hand computation,
the fitted reference and scale against their definitions, the particle rule's measurement
prediction against its closed form, and the option through the protocol and checkpoints."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from filterkit import Filter
from filterkit.beliefs import Gaussian, Particles
from filterkit.differentiable import LearnedSetup, build_learned_filter, preset_update
from filterkit.innovation_matching import innovation_statistics, matched_factors
from filterkit.metrics import nees_or_inf, nis
from filterkit.models import LinearMeasurementModel, LinearProcessModel
from filterkit.protocol import ProtocolConfig, train_learned_filters
from filterkit.result import FilterResult
from filterkit.sequences import Sequences
from filterkit.updates import KalmanUpdate, ParticleUpdate

STATE_DIM = 2


def _setup(**overrides) -> LearnedSetup:
    options = dict(
        state_dim=STATE_DIM, modalities={"a": 3, "b": 2}, hidden=(8,), encoder_hidden=(8,)
    )
    options.update(overrides)
    return LearnedSetup(**options)


def _windows(batch: int, steps: int, seed: int, *, masked: bool = True) -> Sequences:
    """Random walks seen by two sensors; sensor 'b' missing on a fixed pattern of steps."""
    gen = torch.Generator().manual_seed(seed)
    states = torch.randn(batch, steps, STATE_DIM, generator=gen, dtype=torch.float64).cumsum(1)
    a = states @ torch.tensor([[1.0, 0.5, 0.0], [0.0, 1.0, -1.0]], dtype=torch.float64)
    b = states @ torch.tensor([[0.0, 2.0], [1.0, 0.0]], dtype=torch.float64)
    noise = lambda x: x + 0.3 * torch.randn(x.shape, generator=gen, dtype=torch.float64)  # noqa: E731
    masks = {}
    if masked:
        masks["b"] = torch.arange(steps).expand(batch, steps) % 3 != 1
    return Sequences(states=states, observations={"a": noise(a), "b": noise(b)}, masks=masks)


def _model(name: str, **setup):
    """A fresh learned filter; 'dpf-gaussian': dPF-M-lrn reweighting by the virtual sensor's
    own Gaussian instead of a learned likelihood."""
    torch.manual_seed(0)
    if name == "dpf-gaussian":
        update = preset_update("particle", _setup(**setup), likelihood="gaussian")
        model = build_learned_filter("dpf-m-lrn", _setup(**setup), update=update).double()
    else:
        model = build_learned_filter(name, _setup(**setup)).double()
    update = model.filter.update
    if hasattr(update, "num_particles"):
        update.num_particles = 64
    return model


def _run(model, windows: Sequences, seed: int = 5) -> tuple[FilterResult, torch.Tensor]:
    model.eval()
    with torch.no_grad():
        return model._run_window_normalized(windows, generator=torch.Generator().manual_seed(seed))


def test_the_statistics_are_the_observed_sensors_nis_and_dimensions():
    """Per step: NIS summed over the sensors observed there (metrics.nis, sensor by sensor),
    and their dimensions; a masked step of 'b' counts for neither."""
    model = _model("dekf")
    windows = _windows(4, 9, seed=1)
    result, _ = _run(model, windows)
    total, dims = innovation_statistics(result)
    observed_b = windows.masks["b"][:, 1:]
    expected, expected_dims = torch.zeros(4, 8, dtype=torch.float64), torch.zeros(4, 8)
    for name, mask in (("a", torch.ones_like(observed_b)), ("b", observed_b)):
        value = nis(
            result.diagnostics[f"innovation/{name}"].double(),
            result.diagnostics[f"innovation_covariance/{name}"].double(),
        )
        expected += torch.where(mask, value, torch.zeros_like(value))
        expected_dims += mask * {"a": 3, "b": 2}[name]
    torch.testing.assert_close(total, expected, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(dims, expected_dims.double(), rtol=0, atol=0)
    assert set(dims.unique().tolist()) == {3.0, 5.0}


def test_the_factor_is_the_running_nis_per_dimension_over_the_reference_never_below_one():
    total = torch.tensor([[0.0, 2.0, 0.0, 6.0, 0.5]], dtype=torch.float64)
    dims = torch.tensor([[0.0, 1.0, 0.0, 2.0, 1.0]], dtype=torch.float64)
    # Running means: none seen yet, 2/1, 2/1 (nothing new), 8/3, 8.5/4.
    running = np.array([np.nan, 2.0, 2.0, 8 / 3, 8.5 / 4])
    for reference in (1.0, 2.5, 10.0):
        factors = matched_factors((total, dims), torch.tensor(reference, dtype=torch.float64))
        expected = np.where(np.isnan(running), 1.0, np.maximum(1.0, running / reference))
        np.testing.assert_allclose(factors[0].numpy(), expected, rtol=1e-15)


def test_a_rule_without_innovation_covariances_has_no_statistics():
    result, _ = _run(_model("dpf"), _windows(2, 6, seed=2))
    assert innovation_statistics(result) is None


@pytest.mark.parametrize("name", ["dekf", "denkf", "dpf-gaussian"])
def test_matched_calibration_keeps_the_scale_and_widens_by_the_running_nis(name):
    """calibrate(match_innovations=True): the scale is the unmatched fit's (mean NEES = D on the
    windows without matching), the reference is the windows' NIS per observed dimension (from
    a run with matching off, the same draws), every reported covariance is
    s * max(1, m_t / reference) * P_t with m_t from the same run's innovations, never below
    the unmatched one, and the estimates are those of the unmatched filter, bitwise."""
    model = _model(name)
    windows = _windows(6, 10, seed=3)
    generator = lambda: torch.Generator().manual_seed(11)  # noqa: E731
    plain_scale = model.calibrate(windows, generator=generator())
    assert float(model.innovation_reference) == 0.0
    plain, truth = _run(model, windows, seed=11)
    values = nees_or_inf(truth, plain.means, plain.covariances)
    assert float(values.mean()) == pytest.approx(STATE_DIM, rel=1e-10)
    model.covariance_scale.fill_(1.0)
    unscaled, _ = _run(model, windows, seed=11)
    total, dims = innovation_statistics(unscaled)
    reference = float(total.sum() / dims.sum())

    scale = model.calibrate(windows, generator=generator(), match_innovations=True)
    assert scale == pytest.approx(plain_scale, rel=1e-12)
    assert float(model.innovation_reference) == pytest.approx(reference, rel=1e-12)
    matched, _ = _run(model, windows, seed=11)
    assert torch.equal(matched.means, plain.means)
    running = (total.cumsum(1) / dims.cumsum(1).clamp_min(1)).numpy()
    factor = np.where(dims.cumsum(1).numpy() > 0, np.maximum(1.0, running / reference), 1.0)
    ratio = matched.covariances / unscaled.covariances
    np.testing.assert_allclose(
        ratio.numpy(), np.broadcast_to((scale * factor)[..., None, None], ratio.shape), rtol=1e-10
    )
    assert (factor > 1).any() and (factor == 1).any()  # both sides of the max are exercised
    # Calibrating without matching turns it off again.
    assert model.calibrate(windows, generator=generator()) == pytest.approx(plain_scale, rel=1e-12)
    assert float(model.innovation_reference) == 0.0


def test_a_rule_without_innovations_keeps_the_scale_alone():
    model = _model("dpf")
    windows = _windows(4, 8, seed=4)
    plain = model.calibrate(windows, generator=torch.Generator().manual_seed(2))
    matched = model.calibrate(
        windows, generator=torch.Generator().manual_seed(2), match_innovations=True
    )
    assert matched == pytest.approx(plain, rel=1e-12)
    assert float(model.innovation_reference) == 0.0


def test_a_failed_matched_calibration_leaves_the_filter_as_it_was():
    model = _model("dekf")
    model.covariance_scale.fill_(3.0)
    model.innovation_reference.fill_(2.0)
    empty = _windows(1, 6, seed=0).select(slice(0, 0))
    with pytest.raises(ValueError, match="windows: expected at least one"):
        model.calibrate(empty, match_innovations=True)
    with pytest.raises(ValueError, match="match_innovations: expected True or False, got 'yes'"):
        model.calibrate(_windows(2, 6, seed=0), match_innovations="yes")
    assert (float(model.covariance_scale), float(model.innovation_reference)) == (3.0, 2.0)


def test_the_particle_measurement_prediction_is_the_weighted_moments_of_h_plus_r():
    """With the sensor's Gaussian, the particle rule reports the innovation against the
    weighted mean of h(x_i) and the covariance sum_i w_i (h_i - h)(h_i - h)^T + R."""
    setup = _setup(modalities={"y": 3})
    update = preset_update("particle", setup, likelihood="gaussian")
    model = build_learned_filter("dpf-m-lrn", setup, update=update).double()
    sensor = model.filter.sensors["y"]
    gen = torch.Generator().manual_seed(8)
    states = torch.randn(2, 7, STATE_DIM, generator=gen, dtype=torch.float64)
    log_weights = torch.log_softmax(torch.randn(2, 7, generator=gen, dtype=torch.float64), 1)
    z = torch.randn(2, 3, generator=gen, dtype=torch.float64)
    noise = 0.4 * torch.eye(3, dtype=torch.float64).expand(2, 3, 3)
    out = model.filter.update.update_one(
        Particles(states, log_weights), z, sensor, noise=noise, modality="y"
    )
    with torch.no_grad():
        projected = sensor(states.reshape(14, STATE_DIM)).reshape(2, 7, 3)
    w = log_weights.exp()
    mean = (w[..., None] * projected).sum(1)
    centred = projected - mean[:, None]
    covariance = torch.einsum("bp,bpi,bpj->bij", w, centred, centred) + noise
    torch.testing.assert_close(out.diagnostics["innovation"], z - mean, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(
        out.diagnostics["innovation_covariance"], covariance, rtol=1e-12, atol=1e-12
    )
    assert isinstance(model.filter.update, ParticleUpdate)


def test_the_protocol_matches_saves_and_reloads_the_reference(tmp_path):
    """ProtocolConfig(match_innovations=True): the record and the checkpoint's kept model carry
    the reference; a filter rebuilt from the checkpoint reports the same covariances; a state
    dict written before the reference existed loads with matching off."""
    setup = _setup()
    budget = dict(train_steps=2, pretrain_steps=2, train_seconds=None, pretrain_seconds=None)
    cfg = ProtocolConfig(**budget, batch_size=4, window=5, match_innovations=True)
    train, val = _windows(8, 12, seed=1), _windows(4, 10, seed=2)
    records: dict = {}
    model = train_learned_filters(
        ["dekf"], setup, train, val, cfg, records=records, checkpoint_root=tmp_path
    )["dekf"]
    reference = records["dekf"]["innovation_reference"]
    assert reference == float(model.innovation_reference) > 0
    assert records["dekf"]["calibrated_on"]["match_innovations"] is True
    kept = torch.load(tmp_path / "dekf" / "checkpoint.pt", weights_only=True)["best_model"]
    rebuilt = build_learned_filter("dekf", model.setup).double()
    rebuilt.load_state_dict(kept)
    assert float(rebuilt.innovation_reference) == reference
    test = _windows(3, 15, seed=9)
    first, _ = _run(model, test)
    again, _ = _run(rebuilt, test)
    torch.testing.assert_close(again.covariances, first.covariances, rtol=0, atol=0)
    older = {k: v for k, v in kept.items() if k != "innovation_reference"}
    rebuilt.load_state_dict(older)
    assert float(rebuilt.innovation_reference) == 0.0
    with pytest.raises(ValueError, match="match_innovations: expected True or False"):
        ProtocolConfig(match_innovations="yes")


def test_the_exact_kalman_filter_has_a_reference_of_one():
    """The reference has the unit of a NIS per dimension: 1 for a consistent filter. A
    Kalman filter on its own model's data (the exact filter) gives about 1."""
    gen = torch.Generator().manual_seed(3)
    eye = torch.eye(2, dtype=torch.float64)
    A = torch.tensor([[1.0, 0.1], [0.0, 1.0]], dtype=torch.float64)
    batch, steps, q_std, r_std = 200, 50, 0.1, 0.5
    x = torch.zeros(batch, 2, dtype=torch.float64)
    ys = []
    for _ in range(steps):
        x = x @ A.T + q_std * torch.randn(batch, 2, generator=gen, dtype=torch.float64)
        ys.append(x + r_std * torch.randn(batch, 2, generator=gen, dtype=torch.float64))
    flt = Filter(
        LinearProcessModel(A, noise_covariance=q_std**2 * eye),
        {"y": LinearMeasurementModel(eye, noise_covariance=r_std**2 * eye)},
        update=KalmanUpdate(),
    )
    initial = Gaussian(torch.zeros(batch, 2, dtype=torch.float64), 1e-9 * eye.expand(batch, 2, 2))
    result = flt({"y": torch.stack(ys, 1)}, initial=initial)
    total, dims = innovation_statistics(result)
    # 20,000 chi-square(1) draws' mean: standard error 0.01.
    assert float(total.sum() / dims.sum()) == pytest.approx(1.0, abs=0.03)


def test_the_statistics_are_the_same_on_every_execution_path():
    """torch rules, the host step and the shared-covariance path report the same innovations
    and innovation covariances, masked steps included, so matching does not depend on which
    path ran (1e-10)."""
    gen = torch.Generator().manual_seed(12)
    eye = torch.eye(2, dtype=torch.float64)
    process = LinearProcessModel(
        torch.tensor([[1.0, 0.1], [0.0, 0.95]], dtype=torch.float64),
        noise_covariance=0.02 * eye,
    )
    sensors = {
        "a": LinearMeasurementModel(eye[:1], noise_covariance=0.3 * eye[:1, :1]),
        "b": LinearMeasurementModel(
            torch.tensor([[0.5, 1.0]], dtype=torch.float64), noise_covariance=0.1 * eye[:1, :1]
        ),
    }
    batch, steps = 3, 40
    observations = {
        k: torch.randn(batch, steps, 1, generator=gen, dtype=torch.float64) for k in "ab"
    }
    masks = {"b": (torch.arange(steps) % 4 != 2).expand(batch, steps)}  # one pattern: shared path
    initial = Gaussian(torch.zeros(batch, 2, dtype=torch.float64), eye.expand(batch, 2, 2))
    results = {}
    for path in ("torch", "host", "shared"):
        flt = Filter(process, sensors, update=KalmanUpdate(), path=path)
        assert flt.path(observations, initial=initial, masks=masks) == path
        with torch.no_grad():
            results[path] = innovation_statistics(flt(observations, initial=initial, masks=masks))
    for path in ("host", "shared"):
        for got, expected in zip(results[path], results["torch"]):
            torch.testing.assert_close(got, expected, rtol=1e-10, atol=1e-12)
    assert set(results["torch"][1].unique().tolist()) == {1.0, 2.0}
