"""Learned gains on BROAD: dEKF with learned R, dEnKF, learned per-axis weighting, features, training, CLI.

Synthetic sequences where the data are not needed; the data tests use short excerpts of trials
07 (undisturbed, fast rotation) and 30 (disturbed, stationary magnet) at 50 Hz and skip when
BROAD is absent ($FILTERKIT_BROAD, else ../shared/data/broad beside the repository; see
tests/test_broad.py).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from _orientation_reference import reference_ensemble, reference_mekf
from test_broad import DATA, NO_DATA, needs_data

from filterkit import EnsembleKalmanUpdate, Filter
from filterkit import quaternion as Q
from filterkit.apps.broad import (
    TUNED_50HZ,
    NoiseParameters,
    QuaternionEKF,
    QuaternionUKF,
    integrate_gyroscope,
    load_broad,
    to_sequences,
)
from filterkit.apps.broad.imu_disturbances import FEATURE_NAMES, disturbance_features, running_mean
from filterkit.apps.broad.learned import (
    LearnedNoiseEKF,
    NoiseScaleNet,
    orientation_loss,
    training_view,
)
from filterkit.apps.broad.orientation_ensembles import (
    AxisWeightingFilter,
    LearnedNoiseEnKF,
    tilt_heading_basis,
)
from filterkit.apps.broad.training import build_learned, train_learned_filter
from filterkit.manifold import (
    ErrorStateEnsembleUpdate,
    ErrorStateSamplePrediction,
    ManifoldGaussian,
)
from filterkit.training import TrainConfig

REFERENCE = torch.tensor([[0.0, 16.0, -41.0]], dtype=torch.float64)  # µT, ENU, like BROAD's lab


def synthetic(
    steps: int = 40, batch: int = 1, seed: int = 0
) -> tuple[dict, torch.Tensor, torch.Tensor]:
    """Readings of a sensor turning at a constant rate in a clean field: (observations, gyro, truth)."""
    gen = torch.Generator().manual_seed(seed)
    rate = 0.5 * torch.randn(batch, 1, 3, dtype=torch.float64, generator=gen).expand(
        batch, steps, 3
    )
    truth = integrate_gyroscope(rate, 0.02, Q.identity(batch))
    up = torch.tensor([0.0, 0.0, 9.81], dtype=torch.float64).expand(batch, steps, 3)
    acc = Q.rotate_inverse(truth, up) + 0.05 * torch.randn(
        batch, steps, 3, dtype=torch.float64, generator=gen
    )
    mag = Q.rotate_inverse(truth, REFERENCE.expand(batch, 3)[:, None].expand(batch, steps, 3))
    return {"acc": acc, "mag": mag}, rate.contiguous(), truth


@pytest.fixture(scope="module")
def excerpt():
    if DATA is None:
        pytest.skip(NO_DATA)
    records = load_broad(DATA, trials=[7, 30], rate_hz=50, with_bias=True)
    return to_sequences(records, crop=(20.0, 30.0))


# ---------------------------------------------------------------------------------------- features


def test_features_are_zero_at_rest_and_flag_taps_and_magnets() -> None:
    steps = 50
    acc = torch.tensor([0.0, 0.0, 9.81], dtype=torch.float64).expand(1, steps, 3).clone()
    mag = REFERENCE[:, None].expand(1, steps, 3).clone()
    gyr = torch.zeros(1, steps, 3, dtype=torch.float64)
    clean = disturbance_features({"acc": acc, "mag": mag}, gyr, REFERENCE, rate_hz=50)
    assert clean.shape == (1, steps, len(FEATURE_NAMES))
    torch.testing.assert_close(clean, torch.zeros_like(clean), atol=1e-6, rtol=0)
    acc[0, 30, 2] += 5.0  # a tap: |a| - g = 5 m/s² for one sample
    mag[0, 40:] += torch.tensor(
        [0.0, 0.0, -10.0], dtype=torch.float64
    )  # a magnet from sample 40 on
    out = disturbance_features({"acc": acc, "mag": mag}, gyr, REFERENCE, rate_hz=50)
    names = {n: i for i, n in enumerate(FEATURE_NAMES)}
    assert float(out[0, 30, names["acc_norm"]]) == pytest.approx(math.log1p(5.0))
    assert float(out[0, 29, names["acc_norm"]]) == pytest.approx(0.0, abs=1e-9)
    # Causal: nothing before the disturbance changes; the magnet shows in norm and dip.
    torch.testing.assert_close(out[:, :30], clean[:, :30])
    field = (REFERENCE + torch.tensor([0.0, 0.0, -10.0], dtype=torch.float64)).norm()
    assert float(out[0, 45, names["mag_norm"]]) == pytest.approx(
        math.log1p(float(field - REFERENCE.norm()) / 5.0)
    )
    assert float(out[0, 45, names["dip"]]) > 0.5 and float(
        out[0, 39, names["dip"]]
    ) == pytest.approx(0.0, abs=1e-6)
    # The running RMS over 0.5 s (25 samples) holding the one tap is sqrt(5² / 25) = 1 m/s².
    assert float(out[0, 45, names["acc_norm_avg"]]) == pytest.approx(math.log1p(1.0))


def test_running_mean_is_causal_with_short_starts() -> None:
    x = torch.arange(1.0, 7.0, dtype=torch.float64).reshape(1, 6, 1)
    torch.testing.assert_close(
        running_mean(x, 3)[0, :, 0],
        torch.tensor([1.0, 1.5, 2.0, 3.0, 4.0, 5.0], dtype=torch.float64),
    )


# ---------------------------------------------------------------------------------------- dEKF


def test_untrained_dekf_is_the_tuned_ekf_and_a_constant_factor_is_a_scaled_r() -> None:
    obs, gyr, _ = synthetic(steps=60, batch=2)
    model = LearnedNoiseEKF(50, params=TUNED_50HZ)
    with torch.no_grad():
        learned = model(obs, actions=gyr)
        classical = QuaternionEKF(50, params=TUNED_50HZ)(obs, actions=gyr)
    torch.testing.assert_close(learned.means, classical.means, atol=0, rtol=0)
    # Output log 4 for the accelerometer: R_acc x 4, which is the EKF with twice the σ_a.
    bound = model.noise_net.max_log_scale
    with torch.no_grad():
        model.noise_net.net[-1].bias[0] = bound * math.atanh(math.log(4.0) / bound)
        scaled = model(obs, actions=gyr)
        doubled = QuaternionEKF(
            50,
            params=NoiseParameters(
                **{**TUNED_50HZ.as_dict(), "acc_noise": 2 * TUNED_50HZ.acc_noise}
            ),
        )(obs, actions=gyr)
    torch.testing.assert_close(scaled.means, doubled.means, atol=1e-12, rtol=0)
    assert float(Q.angle_between(scaled.means[..., :4], classical.means[..., :4]).max()) > 1e-6


def test_noise_scale_multiplies_the_adaptive_r_as_in_an_independent_mekf() -> None:
    obs, gyr, _ = synthetic(steps=30, batch=2)
    gen = torch.Generator().manual_seed(4)
    scales = {
        k: torch.exp(2.0 * torch.randn(2, 30, dtype=torch.float64, generator=gen)) for k in obs
    }
    masks = {k: torch.ones(2, 30, dtype=torch.bool) for k in obs}
    masks["acc"][0, 10:14] = False
    ekf = QuaternionEKF(50, params=TUNED_50HZ)
    with torch.no_grad():
        got = ekf(obs, actions=gyr, masks=masks, noise_scale=scales)
    initial, reference = ekf.estimate_initial_orientation(obs, masks)
    for i in range(2):
        means, covs, log_lik = reference_mekf(
            obs["acc"][i].numpy(),
            obs["mag"][i].numpy(),
            gyr[i].numpy(),
            {k: v[i].numpy() for k, v in masks.items()},
            {k: v[i].numpy() for k, v in scales.items()},
            initial.mean[i].numpy(),
            initial.covariance[i].numpy(),
            reference[i].numpy(),
            TUNED_50HZ.as_dict(),
            0.02,
        )
        np.testing.assert_allclose(got.means[i].numpy(), means, atol=1e-10, rtol=0)
        np.testing.assert_allclose(got.covariances[i].numpy(), covs, atol=1e-12, rtol=1e-8)
        np.testing.assert_allclose(float(got.log_likelihood[i]), log_lik, rtol=1e-10)


def _denkf(ekf: QuaternionEKF, obs, gyr, masks, **channels):
    """The error-state EnKF over the EKF's models (the dEnKF's rule), 8 members, seeded."""
    sensors = {"acc": ekf.sensors["acc"], "mag": ekf.sensors["mag"].with_reference(REFERENCE)}
    rule = ErrorStateEnsembleUpdate(EnsembleKalmanUpdate(ensemble_size=8), adaptive=False)
    flt = Filter(ekf.process, sensors, update=rule, prediction=ErrorStateSamplePrediction())
    initial, _ = ekf.estimate_initial_orientation(obs, masks)
    start = ManifoldGaussian(initial.mean, initial.covariance, ekf.process).to_ensemble(
        8, generator=torch.Generator().manual_seed(0)
    )
    return flt(
        obs,
        initial=start,
        actions=gyr,
        masks=masks,
        generator=torch.Generator().manual_seed(1),
        **channels,
    )


@pytest.mark.parametrize("kind", ["ekf", "ukf", "enkf"])
def test_noise_scale_gives_exactly_the_numbers_of_the_scaled_r(kind) -> None:
    """The rule input ``noise_scale`` is the sensor's R times the factor, to the last bit: the
    same run with that product passed as ``measurement_noise`` (the classical R, not the
    adaptive one, so that it can be formed before the run)."""
    obs, gyr, _ = synthetic(steps=40, batch=3, seed=1)
    gen = torch.Generator().manual_seed(6)
    scales = {k: torch.exp(torch.randn(3, 40, dtype=torch.float64, generator=gen)) for k in obs}
    masks = {k: torch.ones(3, 40, dtype=torch.bool) for k in obs}
    masks["mag"][1, 10:25] = False
    make = QuaternionUKF if kind == "ukf" else QuaternionEKF
    ekf = make(50, params=TUNED_50HZ, adaptive=False)
    rows = torch.zeros(3 * 40, ekf.state_dim, dtype=torch.float64)
    scaled_r = {
        k: ekf.sensors[k].observation_noise(rows, obs[k].reshape(-1, 3), False).reshape(3, 40, 3, 3)
        * scales[k][..., None, None]
        for k in obs
    }
    with torch.no_grad():
        if kind == "enkf":
            got = _denkf(ekf, obs, gyr, masks, rule_inputs={"noise_scale": scales})
            expected = _denkf(ekf, obs, gyr, masks, measurement_noise=scaled_r)
            unscaled = _denkf(ekf, obs, gyr, masks)
        else:
            run = dict(actions=gyr, masks=masks, mag_reference=REFERENCE)
            got = ekf(obs, noise_scale=scales, **run)
            expected = ekf(obs, measurement_noise=scaled_r, **run)
            unscaled = ekf(obs, **run)
    for field in ("means", "covariances", "log_likelihood", "members"):
        if getattr(expected, field) is not None:
            assert torch.equal(getattr(got, field), getattr(expected, field)), field
    assert not torch.equal(got.means, unscaled.means)


def test_learned_r_path_passes_gradcheck() -> None:
    obs, gyr, truth = synthetic(steps=6)
    ekf = QuaternionEKF(50, params=TUNED_50HZ)
    obs = {k: v + 0.3 for k, v in obs.items()}  # innovations away from zero

    def loss(log_scales: torch.Tensor) -> torch.Tensor:
        scales = {"acc": log_scales[..., 0].exp(), "mag": log_scales[..., 1].exp()}
        out = ekf(obs, actions=gyr, noise_scale=scales, keep_covariances=False)
        return orientation_loss(out.means, truth)

    start = torch.zeros(1, 6, 2, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(loss, (start,), eps=1e-6, atol=1e-7)


def test_training_loss_reaches_the_network_and_masks_skip_updates() -> None:
    obs, gyr, truth = synthetic(steps=30)
    model = LearnedNoiseEKF(50, params=TUNED_50HZ)
    ref = torch.cat(
        [truth, torch.zeros(1, 30, 3, dtype=torch.float64), REFERENCE[:, None].expand(1, 30, 3)], -1
    )
    from filterkit.sequences import Sequences

    batch = Sequences(states=ref, observations={k: v + 0.5 for k, v in obs.items()}, actions=gyr)
    model.training_loss(batch).backward()
    assert float(model.noise_net.net[-1].weight.grad.abs().sum()) > 0
    masks = {k: torch.zeros(1, 30, dtype=torch.bool) for k in obs}
    with torch.no_grad():
        out = model(
            obs,
            actions=gyr,
            masks=masks,
            initial=model.window_start(batch)[0],
            mag_reference=REFERENCE,
        )
    torch.testing.assert_close(
        out.means[..., :4], integrate_gyroscope(gyr, 0.02, truth[:, 0]), atol=1e-12, rtol=0
    )


def test_training_windows_can_start_off_the_truth_with_a_calibrated_belief() -> None:
    from filterkit.sequences import Sequences

    batch_size = 4000
    truth = Q.normalize(
        torch.randn(
            batch_size, 1, 4, dtype=torch.float64, generator=torch.Generator().manual_seed(0)
        )
    )
    view = torch.cat(
        [
            truth,
            torch.zeros(batch_size, 1, 3, dtype=torch.float64),
            REFERENCE[:, None].expand(batch_size, 1, 3),
        ],
        -1,
    )
    gyr = torch.zeros(batch_size, 1, 3, dtype=torch.float64)
    batch = Sequences(
        states=view, observations={"acc": gyr.clone(), "mag": gyr.clone()}, actions=gyr
    )
    on_truth = LearnedNoiseEKF(50, params=TUNED_50HZ)
    exact, _ = on_truth.window_start(batch, generator=torch.Generator().manual_seed(1))
    torch.testing.assert_close(exact.mean[:, :4], truth[:, 0], rtol=0, atol=0)
    off = LearnedNoiseEKF(50, params=TUNED_50HZ, start_error=3.0)
    assert off.config()["start_error"] == 3.0
    start, _ = off.window_start(batch, generator=torch.Generator().manual_seed(1))
    torch.testing.assert_close(start.covariance, 10.0 * exact.covariance)  # 1 + 3^2
    # The start is the truth rotated by an error drawn from 9 x the initial covariance: the mean
    # squared error angle is 9 trace(P_theta) (tilt 2 deg on two axes, heading 5 deg).
    angle = Q.angle_between(start.mean[:, :4], truth[:, 0])
    tilt, heading, _ = off.base.initial_std
    torch.testing.assert_close(
        angle.square().mean(),
        torch.tensor(9.0 * (2 * tilt**2 + heading**2), dtype=torch.float64),
        rtol=0.06,
        atol=0,
    )
    bias_error = start.mean[:, 4:]
    torch.testing.assert_close(
        bias_error.std(0),
        torch.full((3,), 3.0 * off.base.initial_std[2], dtype=torch.float64),
        rtol=0.05,
        atol=0,
    )
    with pytest.raises(ValueError, match="start_error: expected a number >= 0"):
        LearnedNoiseEKF(50, start_error=-1.0)


def test_noise_scale_net_is_bounded() -> None:
    net = NoiseScaleNet(hidden=(4,), max_log_scale=3.0).double()
    with torch.no_grad():
        net.net[-1].bias.fill_(1e6)
    scales = net(torch.zeros(1, 2, len(FEATURE_NAMES), dtype=torch.float64))
    torch.testing.assert_close(
        scales["acc"], torch.full((1, 2), math.exp(3.0), dtype=torch.float64)
    )


# ---------------------------------------------------------------------------------------- ensembles


@needs_data
def test_large_ensemble_denkf_approaches_the_ekf(excerpt) -> None:
    seqs = excerpt.select(torch.tensor([0])).window(0, 250)
    with torch.no_grad():
        ekf = QuaternionEKF(50, params=TUNED_50HZ)(seqs.observations, actions=seqs.actions)
        gaps = {}
        for size in (16, 1024):
            enkf = LearnedNoiseEnKF(50, params=TUNED_50HZ, ensemble_size=size)
            out = enkf(
                seqs.observations, actions=seqs.actions, generator=torch.Generator().manual_seed(0)
            )
            gaps[size] = math.degrees(
                float(Q.angle_between(out.means[..., :4], ekf.means[..., :4])[:, 50:].mean())
            )
    # Measured: 1.66 deg (16 members) and 0.17 deg (1024) mean gap after the first second.
    assert gaps[1024] < 0.3 and gaps[1024] < 0.25 * gaps[16], gaps


def test_tilt_heading_basis_is_orthonormal_with_the_vertical_last() -> None:
    up = torch.nn.functional.normalize(
        torch.randn(5, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(1)), dim=-1
    )
    basis = tilt_heading_basis(up)
    torch.testing.assert_close(basis.mT @ basis, torch.eye(3, dtype=torch.float64).expand(5, 3, 3))
    torch.testing.assert_close(basis[..., 2], up)


def test_axis_weights_are_convex_precision_weights_and_masks_zero_them() -> None:
    obs, gyr, _ = synthetic(steps=40, batch=2)
    model = AxisWeightingFilter(50, params=TUNED_50HZ, ensemble_size=8)
    prior = torch.tensor([[1e-4, 4e-4, 1e-2]], dtype=torch.float64)
    noise = torch.tensor([[3e-4, 4e-4, 1e-4]], dtype=torch.float64)
    alpha = model.weighting.weights(
        prior,
        noise,
        torch.zeros(1, 3, dtype=torch.float64),
        torch.zeros(1, len(FEATURE_NAMES), dtype=torch.float64),
    )
    torch.testing.assert_close(
        alpha, prior / (prior + noise)
    )  # untrained: a scalar Kalman gain per index
    masks = {"acc": torch.ones(2, 40, dtype=torch.bool), "mag": torch.ones(2, 40, dtype=torch.bool)}
    masks["mag"][:, 10:20] = False
    with torch.no_grad():
        model.weighting.scores["acc"][-1].bias.fill_(
            5.0
        )  # trust the accelerometer far more than precision says
        out = model(obs, actions=gyr, masks=masks, generator=torch.Generator().manual_seed(0))
    weights = out.diagnostics["weights"]
    assert weights.shape == (2, 40, 3) and bool(((weights >= 0) & (weights <= 1)).all())
    assert bool((weights[:, 10:20, 2] == 0).all()) and bool((weights[:, 20:, 2] > 0).all())
    assert float(weights[..., :2].min()) > 0.5


@pytest.mark.parametrize(
    ("drop", "missing"),
    [
        ("features", "rule_inputs['features']"),
        ("mag", "rule_inputs['noise_scale']['mag']"),
    ],
)
def test_axis_weighting_names_a_missing_rule_input(drop, missing) -> None:
    obs, gyr, _ = synthetic(steps=5, batch=1)
    model = AxisWeightingFilter(50, params=TUNED_50HZ, ensemble_size=4)
    full = model.rule_inputs

    def without(scales, features):
        inputs = full(scales, features)
        if drop == "features":
            del inputs["features"]
        else:
            del inputs["noise_scale"][drop]
        return inputs

    model.rule_inputs = without
    with pytest.raises(ValueError, match="AxisWeightingUpdate fuses") as error:
        model(obs, actions=gyr, generator=torch.Generator().manual_seed(0))
    assert str(error.value).endswith(f"missing [{missing!r}]")


def _randomized(model: torch.nn.Module, seed: int) -> torch.nn.Module:
    """Every learned weight drawn at random (the built models start at the classical filter)."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for parameter in model.parameters():
            if parameter.requires_grad:
                parameter.copy_(
                    0.3 * torch.randn(parameter.shape, dtype=parameter.dtype, generator=gen)
                )
    return model


@pytest.mark.parametrize("kind", ["denkf", "weighting"])
def test_ensemble_filters_equal_an_independent_recursion(kind) -> None:
    """The Filter-run ensemble filters against a numpy recursion on member deviations, with the
    same learned weights and the same random numbers (drawn in the documented order)."""
    obs, gyr, _ = synthetic(steps=30, batch=2, seed=1)
    masks = {k: torch.ones(2, 30, dtype=torch.bool) for k in obs}
    masks["mag"][:, 8:14] = False
    masks["acc"][1, 20:24] = False
    cls = LearnedNoiseEnKF if kind == "denkf" else AxisWeightingFilter
    model = _randomized(cls(50, params=TUNED_50HZ, ensemble_size=8), seed=2)
    with torch.no_grad():
        got = model(obs, actions=gyr, masks=masks, generator=torch.Generator().manual_seed(9))
        initial, reference = model.base.estimate_initial_orientation(obs, masks)
        features = model.features(obs, gyr, reference)
        scales = model.noise_net(features)

    def correction(name: str, context: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return model.weighting.scores[name](torch.from_numpy(context))[:, 0].numpy()

    expected = reference_ensemble(
        kind,
        obs["acc"].numpy(),
        obs["mag"].numpy(),
        gyr.numpy(),
        {k: v.numpy() for k, v in masks.items()},
        {**{k: v.numpy() for k, v in scales.items()}, "features": features.numpy()},
        initial.mean.numpy(),
        initial.covariance.numpy(),
        reference.numpy(),
        TUNED_50HZ.as_dict(),
        0.02,
        8,
        torch.Generator().manual_seed(9),
        correction if kind == "weighting" else None,
    )
    assert float(scales["acc"].log().abs().min()) > 0  # the learned R factors are not 1
    np.testing.assert_allclose(got.means.numpy(), expected, atol=1e-10, rtol=0)


# ---------------------------------------------------------------------------------------- training, errors


@needs_data
def test_training_runs_writes_a_checkpoint_and_rebuilds(excerpt, tmp_path) -> None:
    config = TrainConfig(lr=1e-2, max_steps=2, batch_size=2, window=40, progress=False)
    model, record = train_learned_filter(
        "dekf", excerpt, params=TUNED_50HZ, config=config, seed=3, checkpoint_dir=tmp_path / "dekf"
    )
    assert record["steps"] == 2 and record["seed"] == 3 and record["model"]["kind"] == "dekf"
    assert (tmp_path / "dekf" / "config.json").is_file()
    rebuilt = build_learned(record["model"])
    rebuilt.load_state_dict(model.state_dict())
    view = training_view(excerpt)
    assert view.states.shape == (2, excerpt.steps, 10)
    # The reference field is the earth's (about 44 µT in the lab) in the ground truth's frame.
    assert 35.0 < float(view.states[0, 0, 7:].norm()) < 55.0
    with torch.no_grad():
        a = model(excerpt.observations, actions=excerpt.actions)
        b = rebuilt(excerpt.observations, actions=excerpt.actions)
    torch.testing.assert_close(a.means, b.means)


def test_bad_inputs_name_the_argument(tmp_path, capsys) -> None:
    obs, gyr, _ = synthetic(steps=10)
    model = LearnedNoiseEKF(50)
    with pytest.raises(ValueError, match="observations"):
        model({"acc": obs["acc"]}, actions=gyr)
    with pytest.raises(ValueError, match="actions"):
        model(obs, actions=gyr[:, :5])
    with pytest.raises(ValueError, match="reference"):
        disturbance_features(obs, gyr, REFERENCE[0], rate_hz=50)
    with pytest.raises(ValueError, match="ensemble_size"):
        LearnedNoiseEnKF(50, ensemble_size=1)
    with pytest.raises(ValueError, match="kind"):
        build_learned({"kind": "nosuch", "rate_hz": 50})
    with pytest.raises(ValueError, match="noise_scale"):
        QuaternionEKF(50)(
            obs, actions=gyr, noise_scale={"acc": torch.ones(1, 3, dtype=torch.float64)}
        )
    from filterkit.cli import main

    assert main(["compare", "--task", "broad", "--data", str(tmp_path / "nowhere")]) == 2
    assert "--data" in capsys.readouterr().err


@needs_data
def test_cli_compare_task_broad_prints_group_tables(tmp_path, capsys) -> None:
    from filterkit.cli import main

    out = tmp_path / "broad.json"
    assert (
        main(
            [
                "compare",
                "--task",
                "broad",
                "--data",
                str(DATA),
                "--filters",
                "gyro",
                "--rate",
                "25",
                "--json",
                str(out),
            ]
        )
        == 0
    )
    printed = capsys.readouterr().out
    assert (
        "| gyro only | undisturbed |" in printed
        and "| gyro only | disturbed |" in printed
        and "CC BY 4.0" in printed
    )
    import json

    payload = json.loads(out.read_text())
    test_rows = [r for r in payload["rows"] if r["split"] == "test"]
    assert (
        payload["rate_hz"] == 25
        and len(test_rows) == 15
        and all(r["total"] > 1.0 for r in test_rows)
    )
