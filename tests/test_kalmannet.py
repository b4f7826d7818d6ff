"""KalmanNet's learned gain as an update rule: values with the gain forced to the Kalman gain,
masks and hidden state, gradients, a short training run and checkpoints."""

from __future__ import annotations

import json

import numpy as np
import pytest
import scipy.linalg
import torch

from filterkit import (
    Filter,
    Gaussian,
    KalmanNetUpdate,
    KalmanUpdate,
    LinearMeasurementModel,
    LinearProcessModel,
    RecurrentGaussian,
)
from filterkit.differentiable import (
    LEARNED_FILTERS,
    DifferentiableFilter,
    LearnedSetup,
    build_learned_filter,
)
from filterkit.protocol import ProtocolConfig, train_learned_filters
from filterkit.tasks import get_task
from filterkit.training import TrainConfig, Trainer, load_checkpoint


def _steady_state(task):
    """The Kalman filter's steady-state gain K [D, Dz] and posterior covariance P+ [D, D]."""
    process, sensor = task.process_model, task.sensors["y"]
    zero = torch.zeros(1, task.state_dim, dtype=torch.float64)
    a = process.jacobian(zero)[0].numpy()
    h = sensor.jacobian(zero)[0].numpy()
    q = process.noise_covariance(zero).reshape(task.state_dim, task.state_dim).numpy()
    r = sensor.noise_covariance(zero).reshape(h.shape[0], h.shape[0]).numpy()
    prior = scipy.linalg.solve_discrete_are(a.T, h.T, q, r)
    gain = prior @ h.T @ np.linalg.inv(h @ prior @ h.T + r)
    posterior = (np.eye(len(a)) - gain @ h) @ prior
    return torch.from_numpy(gain), torch.from_numpy(0.5 * (posterior + posterior.T))


def _small(**options) -> KalmanNetUpdate:
    return KalmanNetUpdate(input_multiplier=2, output_multiplier=4, **options)


def test_gain_forced_to_the_kalman_gain_gives_the_kalman_filter() -> None:
    # From the steady-state posterior covariance the Kalman gain is constant; with FC2's output
    # layer set to give exactly that gain, every GRU still runs but KalmanNet is the Kalman filter.
    task = get_task("linear")
    gain, posterior = _steady_state(task)
    torch.manual_seed(0)
    rule = KalmanNetUpdate()
    flt = Filter(task.process_model, task.sensors, update=rule)
    with torch.no_grad():
        layer = rule.cells["y"].gain_layer
        layer.weight.zero_()
        layer.bias.copy_(gain.reshape(-1))
    data = task.sample(5, 30, seed=1)
    initial = Gaussian(
        torch.randn(5, task.state_dim, dtype=torch.float64), posterior.expand(5, -1, -1)
    )
    out = flt(data.observations, initial=initial)
    kf = Filter(task.process_model, task.sensors, update=KalmanUpdate())(
        data.observations, initial=initial
    )
    assert out.means.dtype == torch.float64
    assert (out.means - kf.means).abs().max() < 1e-12
    assert (out.covariances - kf.covariances).abs().max() < 1e-12
    assert (out.diagnostics["gain/y"] - gain).abs().max() < 1e-12
    assert out.log_likelihood is None


def _two_sensor_filter(dtype=torch.float64):
    transition = torch.tensor([[1.0, 0.1], [0.0, 0.95]], dtype=dtype)
    process = LinearProcessModel(transition, noise_covariance=0.01 * torch.eye(2, dtype=dtype))
    sensors = {
        "a": LinearMeasurementModel(
            torch.tensor([[1.0, 0.0]], dtype=dtype),
            noise_covariance=0.1 * torch.eye(1, dtype=dtype),
        ),
        "b": LinearMeasurementModel(
            torch.eye(2, dtype=dtype), noise_covariance=0.2 * torch.eye(2, dtype=dtype)
        ),
    }
    torch.manual_seed(3)
    return Filter(process, sensors, update=_small())


def test_masked_modality_keeps_its_correction_and_hidden_state() -> None:
    flt = _two_sensor_filter()
    initial = flt.update.start_belief(
        Gaussian(
            torch.zeros(3, 2, dtype=torch.float64),
            torch.eye(2, dtype=torch.float64).expand(3, 2, 2),
        )
    )
    generator = torch.Generator().manual_seed(0)
    belief = initial
    for _ in range(2):  # a history, so every feature is non-zero
        obs = {
            "a": torch.randn(3, 1, generator=generator, dtype=torch.float64),
            "b": torch.randn(3, 2, generator=generator, dtype=torch.float64),
        }
        _, out = flt.step(belief, observations=obs)
        belief = out.belief
    obs = {
        "a": torch.randn(3, 1, generator=generator, dtype=torch.float64),
        "b": torch.randn(3, 2, generator=generator, dtype=torch.float64),
    }
    masks = {"a": torch.tensor([True, False, False]), "b": torch.tensor([True, True, False])}
    prior, out = flt.step(belief, observations=obs, masks=masks)
    after = out.belief
    assert isinstance(after, RecurrentGaussian)
    for key in ("hidden_q/a", "hidden_sigma/a", "hidden_s/a", "observation/a", "seen/a"):
        assert torch.equal(after.recurrent[key][1:], belief.recurrent[key][1:]), key
        assert (
            not torch.equal(after.recurrent[key][:1], belief.recurrent[key][:1]) or key == "seen/a"
        )
    for key in ("hidden_q/b", "hidden_sigma/b", "hidden_s/b", "observation/b"):
        assert torch.equal(after.recurrent[key][2:], belief.recurrent[key][2:]), key
        assert not torch.equal(after.recurrent[key][1:2], belief.recurrent[key][1:2]), key
    # Element 2 had no modality: its posterior is the prior, and the history moved on.
    assert torch.equal(after.mean[2], prior.mean[2])
    assert torch.equal(after.covariance[2], prior.covariance[2])
    assert torch.equal(after.recurrent["prior"], prior.mean)
    assert torch.equal(after.recurrent["posterior_before"], belief.recurrent["posterior"])
    # What a masked observation holds (NaN here) changes nothing, bit for bit.
    garbage = {k: v.clone() for k, v in obs.items()}
    garbage["a"][1:] = float("nan")
    garbage["b"][2:] = float("nan")
    _, again = flt.step(belief, observations=garbage, masks=masks)
    assert torch.equal(again.belief.mean, after.mean)
    for key, value in after.recurrent.items():
        assert torch.equal(again.belief.recurrent[key], value), key


def test_sequence_masks_and_float32() -> None:
    task = get_task("linear", dtype=torch.float32)
    torch.manual_seed(1)
    flt = Filter(task.process_model, task.sensors, update=_small())
    data = task.sample(4, 12, seed=2)
    masks = {"y": torch.rand(4, 12, generator=torch.Generator().manual_seed(0)) > 0.3}
    out = flt(data.observations, initial=task.initial, masks=masks)
    poisoned = data.observations["y"].masked_fill(~masks["y"].unsqueeze(-1), float("nan"))
    again = flt({"y": poisoned}, initial=task.initial, masks=masks)
    assert out.means.dtype == torch.float32 and out.covariances.dtype == torch.float32
    assert torch.equal(out.means, again.means)
    # A masked step's posterior mean is its prediction by the model: A x_{t-1}.
    a = task.process_model.jacobian(out.means[:, 0])[0]
    for t in range(1, 12):
        skipped = ~masks["y"][:, t]
        expected = out.means[:, t - 1] @ a.T
        assert torch.allclose(out.means[skipped, t], expected[skipped], atol=1e-6)


def test_gradcheck_float64() -> None:
    flt = _two_sensor_filter()
    flt.update.double()
    generator = torch.Generator().manual_seed(5)
    obs_a = torch.randn(2, 3, 1, generator=generator, dtype=torch.float64, requires_grad=True)
    obs_b = torch.randn(2, 3, 2, generator=generator, dtype=torch.float64, requires_grad=True)
    mean = torch.randn(2, 2, generator=generator, dtype=torch.float64, requires_grad=True)
    cov = torch.eye(2, dtype=torch.float64).expand(2, 2, 2)

    def run(a, b, m):
        out = flt({"a": a, "b": b}, initial=Gaussian(m, cov))
        return out.means, out.covariances

    assert torch.autograd.gradcheck(run, (obs_a, obs_b, mean), eps=1e-6, atol=1e-7)
    # And the network's parameters receive gradients through the loop.
    means, _ = run(obs_a, obs_b, mean)
    means.square().sum().backward()
    grads = [p.grad for p in flt.update.parameters()]
    assert all(g is not None for g in grads)
    assert sum(float(g.abs().sum()) for g in grads) > 0


def test_short_training_approaches_the_kalman_filter() -> None:
    task = get_task("linear", state_dim=2, obs_dim=1, seed=1)
    train, val = task.sample(64, 40, seed=1), task.sample(16, 40, seed=2)
    test = task.sample(64, 40, seed=3)
    torch.manual_seed(0)
    flt = Filter(task.process_model, task.sensors, update=_small())
    setup = LearnedSetup(state_dim=2, modalities={"y": 1}, initial_std=1.0)
    model = DifferentiableFilter(flt, name="kalmannet", setup=setup, loss="mse")

    def mse(f) -> float:
        with torch.no_grad():
            means = f(test.observations, initial=task.initial).means
        return float((means - test.states).square().mean())

    kf = mse(Filter(task.process_model, task.sensors, update=KalmanUpdate()))
    untrained = mse(flt)
    config = TrainConfig(
        lr=3e-3,
        max_steps=150,
        batch_size=16,
        window=20,
        seed=0,
        val_every=1000,
        grad_clip=10.0,
        progress=False,
    )
    Trainer(model, config).fit(train, val)
    trained = mse(flt)
    assert untrained > 2.0 * kf  # the untrained gain is far off
    assert trained < 0.6 * untrained
    assert trained < 1.1 * kf  # within 10% of the exact Kalman filter's MSE


def _affine_setup() -> LearnedSetup:
    """A 2-d state observed in 1-d through an affine learned model and affine sensors."""
    return LearnedSetup(
        state_dim=2,
        modalities={"y": 1},
        architecture="linear",
        encoder_hidden=(),
        measurement_hidden=(),
    )


def _step_budget(**options) -> ProtocolConfig:
    """A protocol bounded by optimiser steps alone (repeatable), on windows of 8 steps."""
    return ProtocolConfig(batch_size=4, window=8, **options)


def test_preset_trains_over_the_shared_learned_model_and_reloads(tmp_path) -> None:
    assert "kalmannet" in LEARNED_FILTERS
    task = get_task("linear", state_dim=2, obs_dim=1, seed=1)
    train, val = task.sample(16, 20, seed=1), task.sample(4, 20, seed=2)
    setup = _affine_setup()
    cfg = _step_budget(train_steps=6, pretrain_steps=6)
    model = train_learned_filters(["kalmannet"], setup, train, val, cfg, checkpoint_root=tmp_path)[
        "kalmannet"
    ]
    assert isinstance(model.filter.update, KalmanNetUpdate)
    assert model.config()["update"]["type"] == "KalmanNetUpdate"

    def build(config):
        return build_learned_filter(
            config["name"], LearnedSetup(**config["setup"]), loss=config["loss"]
        ).double()

    loaded = load_checkpoint(tmp_path / "kalmannet", build, which="last")
    model.eval()
    test = task.sample(3, 15, seed=4)
    with torch.no_grad():
        first = model(test.observations, initial=task.initial)
        second = loaded(test.observations, initial=task.initial)
    assert torch.equal(first.means, second.means)
    # The preset reports no covariance (KalmanNetUpdate(covariance='none')).
    assert first.covariances is None and second.covariances is None


def test_bad_input() -> None:
    with pytest.raises(ValueError, match="input_multiplier"):
        KalmanNetUpdate(input_multiplier=0)
    with pytest.raises(RuntimeError, match="not sized yet"):
        KalmanNetUpdate().start_belief(Gaussian(torch.zeros(1, 2), torch.eye(2).expand(1, 2, 2)))
    flt = _two_sensor_filter()
    plain = Gaussian(
        torch.zeros(1, 2, dtype=torch.float64), torch.eye(2, dtype=torch.float64)[None]
    )
    with pytest.raises(TypeError, match="RecurrentGaussian"):
        flt.update(
            plain,
            {"a": torch.zeros(1, 1, dtype=torch.float64)},
            {"a": torch.ones(1, dtype=torch.bool)},
            dict(flt.sensors),
        )
    task = get_task("linear")
    with pytest.raises(ValueError, match="sized for state_dim 2"):
        Filter(task.process_model, task.sensors, update=flt.update)


def test_trains_over_a_given_wrong_process_model_shared_and_frozen() -> None:
    task, wrong = get_task("pendulum"), get_task("pendulum", length=1.2)
    train, val = task.sample(8, 15, seed=1), task.sample(2, 15, seed=2)
    setup = LearnedSetup(state_dim=2, modalities={"angle": 1}, action_dim=1, hidden=(8,))
    cfg = ProtocolConfig(train_steps=3, batch_size=4, window=6)
    before = {k: v.clone() for k, v in wrong.process_model.state_dict().items()}
    records: dict = {}
    trained = train_learned_filters(
        ["dekf", "kalmannet"],
        setup,
        train,
        val,
        cfg,
        records=records,
        process_model=wrong.process_model,
    )
    # The mean dynamics are the given object for every filter (dekf adds a Q of its own around it).
    assert all(
        getattr(m.process_model, "base", m.process_model) is wrong.process_model
        for m in trained.values()
    )
    assert "process_model" not in records and records["kalmannet"]["steps"] == 3
    after = wrong.process_model.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before)
    with pytest.raises(TypeError, match="process_model"):
        train_learned_filters(["kalmannet"], setup, train, val, cfg, process_model=object())


def test_without_a_covariance_the_means_are_the_same_and_nothing_claims_one() -> None:
    """``covariance='none'``: the gain never reads the covariance, so the means equal those of the
    estimating rule with the same weights; the result holds no covariances and scores no NEES."""
    from filterkit.comparison import Comparison, score

    task = get_task("linear")
    data = task.sample(4, 30, seed=3)
    torch.manual_seed(0)
    estimating = _small()
    with_estimate = Filter(task.process_model, task.sensors, update=estimating)
    silent = _small(covariance="none")
    without = Filter(task.process_model, task.sensors, update=silent)
    silent.load_state_dict(estimating.state_dict())
    with torch.no_grad():
        a = with_estimate(data.observations, initial=task.initial)
        b = without(data.observations, initial=task.initial)
    assert torch.equal(a.means, b.means)
    assert a.covariances is not None and b.covariances is None
    row = score("kalmannet", b, data)
    assert np.isnan(row.nees) and row.nees_median is None
    table = Comparison(task="linear", batch_size=4, steps=30, seed=3, results=[row])
    assert "no covariance" in table.to_markdown()
    assert (
        build_learned_filter("kalmannet", LearnedSetup(2, {"y": 2})).filter.update.covariance
        == "none"
    )
    with pytest.raises(ValueError, match="covariance: expected one of 'estimate', 'none'"):
        KalmanNetUpdate(covariance="joseph")


def test_the_preset_keeps_the_gain_layer_at_most_the_papers_width() -> None:
    from filterkit.differentiable import KALMANNET_GAIN_WIDTH, kalmannet_multiplier

    small = LearnedSetup(state_dim=3, modalities={"y": 3})
    assert kalmannet_multiplier(small) == 40  # the paper's setting: 40 x 18 = 720
    imu = LearnedSetup(state_dim=7, modalities={"imu": 30, "y": 2})
    assert kalmannet_multiplier(imu) == 1  # 49 + 900 units already exceed 720
    mid = LearnedSetup(state_dim=4, modalities={"y": 4})
    assert kalmannet_multiplier(mid) == KALMANNET_GAIN_WIDTH // 32
    rule = build_learned_filter("kalmannet", imu).filter.update
    assert rule.output_multiplier == 1


def test_the_protocol_warms_kalmannets_learning_rate_up_over_its_presets_steps(tmp_path) -> None:
    """AdamW's first steps move every parameter by about the learning rate, which through the
    millions of parameters behind the gain of a 30-d observation made it diverge
    (KALMANNET_WARMUP_STEPS): the protocol trains KalmanNet with a linear warm-up, the other
    presets without one, and ``ProtocolConfig.warmup_steps`` overrides both."""
    from filterkit.differentiable import KALMANNET_WARMUP_STEPS, LEARNED_PRESETS
    from filterkit.protocol import learned_train_config

    assert KALMANNET_WARMUP_STEPS == 20
    assert {n: p.warmup_steps for n, p in LEARNED_PRESETS.items()} == {
        **{n: 0 for n in LEARNED_FILTERS},
        "kalmannet": KALMANNET_WARMUP_STEPS,
    }
    cfg = _step_budget(lr=2e-3, train_steps=3, pretrain_steps=1)
    assert learned_train_config("kalmannet", cfg).warmup_steps == KALMANNET_WARMUP_STEPS
    assert learned_train_config("dekf", cfg).warmup_steps == 0
    held = ProtocolConfig(warmup_steps=0)
    assert learned_train_config("kalmannet", held).warmup_steps == 0
    assert learned_train_config("dekf", ProtocolConfig(warmup_steps=5)).warmup_steps == 5
    with pytest.raises(ValueError, match="warmup_steps: expected an integer >= 0"):
        ProtocolConfig(warmup_steps=-1)

    task = get_task("linear", state_dim=2, obs_dim=1, seed=1)
    train, val = task.sample(8, 12, seed=1), task.sample(2, 12, seed=2)
    names = ["kalmannet", "dekf"]
    train_learned_filters(names, _affine_setup(), train, val, cfg, checkpoint_root=tmp_path)
    history = {n: json.loads((tmp_path / n / "history.json").read_text()) for n in names}
    ramp = [2e-3 * s / KALMANNET_WARMUP_STEPS for s in (1, 2, 3)]
    assert history["kalmannet"]["lr"] == pytest.approx(ramp, rel=1e-12)
    assert history["dekf"]["lr"] == pytest.approx([2e-3] * 3, rel=1e-12)
