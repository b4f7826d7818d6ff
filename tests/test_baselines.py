"""What makes the differentiable baselines strong and calibrated (issue 23), checked by value.

The particle rules' Gaussian likelihood from the shared virtual sensor against its closed form,
resampling only where the effective sample size is low, the mixture filter's covariance, the
held-out covariance scale, each preset's own process noise, and the inner validation split by
windows that model selection uses when there are few sequences.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from filterkit.beliefs import Particles
from filterkit.comparison.folds import (
    MIN_VALIDATION_WINDOWS,
    DatasetSplit,
    validation_windows,
)
from filterkit.data import Dataset, DatasetMetadata, ModalityInfo, SequenceRecord, window_split
from filterkit.differentiable import (
    LEARNED_PRESETS,
    DifferentiableFilter,
    LearnedSetup,
    WithProcessNoise,
    build_learned_filter,
    preset_update,
)
from filterkit.metrics import nees_or_inf
from filterkit.protocol import ProtocolConfig, train_learned_filters
from filterkit.sequences import Sequences
from filterkit.training import load_checkpoint
from filterkit.updates import ParticleUpdate
from filterkit.updates.densities import gaussian_log_density, shared_log_density


def _setup(**overrides) -> LearnedSetup:
    options = dict(state_dim=2, modalities={"y": 3}, hidden=(8,), encoder_hidden=(8,))
    options.update(overrides)
    return LearnedSetup(**options)


def _windows(batch: int = 5, steps: int = 6, seed: int = 0) -> Sequences:
    gen = torch.Generator().manual_seed(seed)
    states = torch.randn(batch, steps, 2, generator=gen, dtype=torch.float64).cumsum(1)
    obs = states @ torch.tensor([[1.0, 0.5, 0.0], [0.0, 1.0, -1.0]], dtype=torch.float64)
    obs = obs + 0.1 * torch.randn(obs.shape, generator=gen, dtype=torch.float64)
    return Sequences(states=states, observations={"y": obs})


@pytest.mark.parametrize("obs_dim", [3, 6])  # closed-form inverse; whitened by a solve
def test_the_gaussian_particle_likelihood_reweights_by_the_virtual_sensor_in_closed_form(obs_dim):
    """``preset_update('particle', likelihood='gaussian')``: the sensor's own N(z; h(x), R), the
    analytic alternative to a learned l(z, x) (Kloss et al. 2021)."""
    torch.manual_seed(0)
    setup = _setup(modalities={"y": obs_dim})
    update = preset_update("particle", setup, likelihood="gaussian")
    model = build_learned_filter("dpf-m-lrn", setup, update=update).double()
    update = model.filter.update
    assert isinstance(update, ParticleUpdate) and len(update.likelihoods) == 0
    sensor = model.filter.sensors["y"]
    states = torch.randn(2, 7, 2, dtype=torch.float64)
    prior = Particles(states, torch.full((2, 7), -math.log(7.0), dtype=torch.float64))
    z = torch.randn(2, obs_dim, dtype=torch.float64)
    factor = torch.randn(2, obs_dim, obs_dim, dtype=torch.float64)
    noise = factor @ factor.mT + 0.5 * torch.eye(obs_dim, dtype=torch.float64)
    out = update.update_one(prior, z, sensor, noise=noise, modality="y")
    predicted = sensor(states.reshape(14, 2)).reshape(2, 7, obs_dim)
    density = torch.distributions.MultivariateNormal(predicted, noise.unsqueeze(1))
    log_lik = density.log_prob(z.unsqueeze(1))  # [2, 7]
    expected = torch.log_softmax(log_lik, dim=1)
    torch.testing.assert_close(out.belief.log_weights, expected, rtol=1e-10, atol=1e-10)
    evidence = torch.logsumexp(log_lik - math.log(7.0), dim=1)
    torch.testing.assert_close(out.log_likelihood, evidence, rtol=1e-10, atol=1e-10)
    # The DPF and dPF-M-lrn ("lrn": learned) reweight by a learned likelihood l(z, x).
    for name in ("dpf", "dpf-m-lrn"):
        assert set(build_learned_filter(name, _setup()).filter.update.likelihoods) == {"y"}


def test_the_shared_density_is_the_inverse_one_in_value_and_gradient():
    """Whitening K residuals by one solve per covariance (what the particle rule runs beyond 3x3)
    gives log N(r; 0, S) and its gradients as the inverse and its contraction do, to round-off."""
    gen = torch.Generator().manual_seed(6)
    factor = torch.randn(3, 6, 6, generator=gen, dtype=torch.float64)
    covariance = (factor @ factor.mT + 0.3 * torch.eye(6, dtype=torch.float64)).requires_grad_()
    residuals = torch.randn(3, 50, 6, generator=gen, dtype=torch.float64, requires_grad=True)
    weights = torch.randn(3, 50, generator=gen, dtype=torch.float64)
    results = []
    for density in (shared_log_density, lambda r, s: gaussian_log_density(r, s.unsqueeze(1))):
        value = density(residuals, covariance)
        results.append(
            (value, *torch.autograd.grad((value * weights).sum(), [residuals, covariance]))
        )
    for shared, inverse in zip(*results):
        torch.testing.assert_close(shared, inverse, rtol=1e-12, atol=1e-12)


def test_process_models_draw_their_noise_as_the_cholesky_factor_of_q_would():
    """The learned models draw ``L e`` from their noise model's standard deviations (no
    factorisation per row) exactly as the Cholesky factor of their Q does."""
    setup = _setup(action_dim=1)
    state, action = torch.randn(40, 2), torch.randn(40, 1)
    standard = torch.randn(40, 2)
    for name in ("dpf", "dpf-m-lrn"):
        process = build_learned_filter(name, setup, learned_process_noise=None).filter.process_model
        for model in (process, process.base):
            with torch.no_grad():
                for parameter in model.parameters():
                    parameter.normal_(0.0, 0.5)  # away from the initialisation
            factor = torch.linalg.cholesky(model.noise_covariance(state, action))
            expected = (factor @ standard.unsqueeze(-1)).squeeze(-1)
            got = model.noise_sample(state, action, standard)
            torch.testing.assert_close(got, expected, rtol=0, atol=0)


def test_soft_resampling_fires_only_where_the_effective_sample_size_is_low():
    update = ParticleUpdate(num_particles=4, resampling="soft", soft_alpha=0.5, ess_threshold=0.5)
    even = torch.zeros(4, dtype=torch.float64)  # ESS 4
    peaked = torch.tensor([0.0, -8.0, -8.0, -8.0], dtype=torch.float64)  # ESS ~1.001
    log_w = torch.stack([even, peaked]).log_softmax(dim=1)
    states = torch.arange(8, dtype=torch.float64).reshape(2, 4, 1)
    posterior = Particles(states, log_w)
    out, info = update.finish(posterior, generator=torch.Generator().manual_seed(0))
    assert info["resampled"].tolist() == [False, True]
    expected_ess = 1.0 / log_w.exp().square().sum(dim=1)
    torch.testing.assert_close(info["ess"], expected_ess)
    torch.testing.assert_close(out.states[0], states[0])  # untouched: ESS 4 >= 0.5 * 4
    torch.testing.assert_close(out.log_weights[0], log_w[0])
    # The resampled row keeps w / q of its ancestors, q = 0.5 w + 0.5 / 4 (soft resampling).
    ancestors = out.states[1, :, 0].long() - 4
    q = 0.5 * log_w[1].exp() + 0.125
    ratio = (log_w[1].exp() / q)[ancestors]
    torch.testing.assert_close(out.log_weights[1], (ratio / ratio.sum()).log())


def test_presets_run_the_shared_mean_dynamics_with_a_process_noise_of_their_own():
    setup = _setup()
    for name in ("dekf", "denkf", "dpf", "dpf-m-lrn"):
        process = build_learned_filter(name, setup).filter.process_model
        expected = LEARNED_PRESETS[name].process_noise
        assert isinstance(process, WithProcessNoise) and process.noise.kind == expected
        # Its floor: no step claims the next state to better than 1% of the data's spread.
        assert process.noise.min_std == pytest.approx(1e-2)
    shared = build_learned_filter("dekf", setup, learned_process_noise=False)
    assert type(shared.filter.process_model).__name__ == "LearnedProcessModel"
    constant = build_learned_filter("dekf", setup).filter.process_model
    q = constant.noise_covariance(torch.zeros(5, 2))
    assert q.shape == (5, 2, 2)
    with pytest.raises(ValueError, match="learned_process_noise"):
        build_learned_filter("dekf", setup, learned_process_noise="full")


def test_the_mixture_filters_covariance_is_the_particles_plus_the_kernel():
    torch.manual_seed(1)
    model = build_learned_filter("dpf-m-lrn", _setup(num_particles=16)).double()
    with torch.no_grad():
        model.bandwidth.log_std.copy_(torch.tensor([0.3, -0.7], dtype=torch.float64))
    data = _windows(3, 5)
    initial = model.initial_from_state(data.states[:, 0])
    generator = torch.Generator().manual_seed(2)
    got = model(data.observations, initial=initial, generator=generator, keep_samples=True)
    weights = got.log_weights.exp()
    centred = got.particles - got.means.unsqueeze(-2)
    spread = torch.einsum("btp,btpi,btpj->btij", weights, centred, centred)
    kernel = torch.diag(model.bandwidth().square())
    torch.testing.assert_close(got.covariances, spread + kernel, rtol=1e-8, atol=1e-10)


@pytest.mark.parametrize("name", ["dekf", "dpf"])
def test_calibration_makes_the_held_out_mean_nees_the_state_dimension(name):
    torch.manual_seed(3)
    model = build_learned_filter(name, _setup(num_particles=32)).double()
    windows = _windows(6, 7, seed=4)
    generator = lambda: torch.Generator().manual_seed(5)  # noqa: E731
    with torch.no_grad():
        before, truth = model._run_window_normalized(windows, generator=generator())
    # One chunk, so that a particle filter draws what the run above drew.
    scale = model.calibrate(windows, batch_size=8, generator=generator())
    values = nees_or_inf(truth, before.means, before.covariances)
    assert scale == pytest.approx(float(values.mean()) / 2, rel=1e-10)
    with torch.no_grad():
        after, _ = model._run_window_normalized(windows, generator=generator())
    torch.testing.assert_close(after.means, before.means, rtol=0, atol=0)
    torch.testing.assert_close(after.covariances, scale * before.covariances)
    calibrated = nees_or_inf(truth, after.means, after.covariances).mean()
    assert float(calibrated) == pytest.approx(2.0, rel=1e-8)
    assert float(model.state_dict()["covariance_scale"]) == pytest.approx(scale)
    # Recalibrating starts from scale 1, in chunks too.
    assert math.isfinite(model.calibrate(windows, batch_size=4, generator=generator()))
    with pytest.raises(ValueError, match="windows: expected at least one"):
        model.calibrate(windows.select(slice(0, 0)))


@pytest.mark.parametrize("name", ["dekf", "dpf"])
def test_calibration_on_padded_sequences_counts_their_own_steps_only(name):
    """Whole held-out sequences padded to the longest: the scale is the mean NEES / D over the
    valid steps after the start, whatever the filter reports on the padding."""
    torch.manual_seed(3)
    model = build_learned_filter(name, _setup(num_particles=32)).double()
    windows = _windows(6, 7, seed=4)
    valid = torch.ones(6, 7, dtype=torch.bool)
    valid[1, 4:] = valid[3, 2:] = False  # two sequences of 4 and 2 steps
    generator = lambda: torch.Generator().manual_seed(5)  # noqa: E731
    with torch.no_grad():
        before, truth = model._run_window_normalized(windows, generator=generator())
    values = nees_or_inf(truth, before.means, before.covariances)
    scale = model.calibrate(windows, valid=valid, batch_size=8, generator=generator())
    assert scale == pytest.approx(float(values[valid[:, 1:]].mean()) / 2, rel=1e-10)
    assert valid[:, 1:].sum() == 6 * 6 - 3 - 5 and scale != pytest.approx(float(values.mean()) / 2)
    with torch.no_grad():
        after, _ = model._run_window_normalized(windows, generator=generator())
    torch.testing.assert_close(after.means, before.means, rtol=0, atol=0)
    torch.testing.assert_close(after.covariances, scale * before.covariances)
    # In chunks, the mask follows its rows (the Kalman rule draws nothing: the same scale).
    if name == "dekf":
        chunked = model.calibrate(windows, valid=valid, batch_size=4, generator=generator())
        assert chunked == pytest.approx(scale, rel=1e-12)
    everything = model.calibrate(
        windows, valid=torch.ones(6, 7, dtype=torch.bool), batch_size=8, generator=generator()
    )
    assert everything == pytest.approx(float(values.mean()) / 2, rel=1e-10)
    for bad in (valid[:, 1:], valid.float()):
        with pytest.raises(ValueError, match="valid: expected a bool"):
            model.calibrate(windows, valid=bad)


def test_the_protocol_calibrates_on_the_held_out_sequences_when_given(tmp_path):
    """train_learned_filters fits the scale on ``calibration`` (whole sequences, their valid
    steps), not on the validation windows, and says so in the record and the checkpoint."""
    setup = _setup(num_particles=16)
    budget = dict(train_steps=2, pretrain_steps=2, train_seconds=None, pretrain_seconds=None)
    cfg = ProtocolConfig(**budget, batch_size=4, window=5, eval_particles=16)
    train, val = _windows(8, 12, seed=1), _windows(3, 10, seed=2)
    held_out = _windows(2, 14, seed=6)
    valid = torch.ones(2, 14, dtype=torch.bool)
    valid[0, 9:] = False
    records: dict = {}
    model = train_learned_filters(
        ["dekf"],
        setup,
        train,
        val,
        cfg,
        records=records,
        checkpoint_root=tmp_path,
        calibration=held_out,
        calibration_valid=valid,
    )["dekf"]
    scale = records["dekf"]["covariance_scale"]
    on = {"windows": 2, "window_steps": 14, "eval_particles": 16, "match_innovations": False}
    assert records["dekf"]["calibrated_on"] == on
    assert records["dekf"]["innovation_reference"] is None
    saved = json.loads((tmp_path / "dekf" / "config.json").read_text())["after_training"]
    assert saved == {"covariance_scale": scale, "innovation_reference": None, **on}
    # The same fit again, from scale 1: the held-out sequences' masked steps gave it.
    assert model.calibrate(held_out, valid=valid) == pytest.approx(scale, rel=1e-12)
    assert model.calibrate(val) != pytest.approx(scale, rel=1e-3)


def test_the_protocol_sets_a_given_scale_and_saves_it_with_the_checkpoint(tmp_path, monkeypatch):
    """``covariance_scales`` (compare_dataset's 'refit'): the given scale, not a fitted one, in
    the model, its record and its checkpoint; refused with a calibration or with a name missing,
    before any training."""
    setup = _setup(num_particles=16)
    budget = dict(train_steps=2, pretrain_steps=2, train_seconds=None, pretrain_seconds=None)
    cfg = ProtocolConfig(**budget, batch_size=4, window=5, eval_particles=16)
    train, val = _windows(8, 12, seed=1), _windows(3, 10, seed=2)
    records: dict = {}
    model = train_learned_filters(
        ["dekf"],
        setup,
        train,
        val,
        cfg,
        records=records,
        checkpoint_root=tmp_path,
        covariance_scales={"dekf": 7.25},
        innovation_references={"dekf": 1.5},
    )["dekf"]
    assert float(model.covariance_scale) == 7.25
    assert float(model.innovation_reference) == 1.5
    assert records["dekf"]["covariance_scale"] == 7.25
    assert records["dekf"]["innovation_reference"] == 1.5
    assert records["dekf"]["calibrated_on"] == {"given": True}
    saved = json.loads((tmp_path / "dekf" / "config.json").read_text())["after_training"]
    assert saved == {"covariance_scale": 7.25, "innovation_reference": 1.5, "given": True}
    kept = torch.load(tmp_path / "dekf" / "checkpoint.pt", weights_only=True)["best_model"]
    assert float(kept["innovation_reference"]) == 1.5
    monkeypatch.setattr(
        "filterkit.protocol.learned_protocol._shared_parts",
        lambda *a: pytest.fail("pre-trained before the check"),
    )
    for options, message in (
        ({"covariance_scales": {"dekf": 2.0}, "calibration": val}, "either given or fitted"),
        ({"covariance_scales": {"dpf": 2.0}}, r"expected a scale for \['dekf'\]"),
        ({"innovation_references": {"dekf": 2.0}}, "expected covariance_scales too"),
    ):
        with pytest.raises(ValueError, match=message):
            train_learned_filters(["dekf"], setup, train, val, cfg, records=None, **options)


def _rebuild(options: dict) -> DifferentiableFilter:
    """An untrained filter of a checkpoint's kind, from config.json's "model" entry."""
    saved = {k: tuple(v) if isinstance(v, list) else v for k, v in options["setup"].items()}
    return build_learned_filter(options["name"], LearnedSetup(**saved), loss=options["loss"])


@pytest.mark.parametrize("name", ["dekf", "dpf"])
def test_the_covariance_scale_is_saved_with_the_checkpoint_and_restored(name, tmp_path):
    """train_learned_filters fits the scale after the trainer's last write; the checkpoint's kept
    weights carry it (and config.json records it), so the loaded filter reports the same
    covariances; the latest weights, from which a resume continues, keep the trainer's scale 1."""
    setup = _setup(num_particles=16)
    budget = dict(train_steps=2, pretrain_steps=2, train_seconds=None, pretrain_seconds=None)
    cfg = ProtocolConfig(**budget, batch_size=4, window=5, eval_particles=16)
    train, val = _windows(8, 12, seed=1), _windows(3, 10, seed=2)
    records: dict = {}
    model = train_learned_filters(
        [name], setup, train, val, cfg, records=records, checkpoint_root=tmp_path
    )[name]
    scale = records[name]["covariance_scale"]
    assert scale != pytest.approx(1.0, abs=1e-3)
    saved = json.loads((tmp_path / name / "config.json").read_text())["after_training"]
    assert saved == {
        "covariance_scale": scale,
        "innovation_reference": None,
        "windows": 3,
        "window_steps": 10,
        "eval_particles": 16,
        "match_innovations": False,
    }
    state = torch.load(tmp_path / name / "checkpoint.pt", weights_only=True)
    assert float(state["model"]["covariance_scale"]) == 1.0
    loaded = load_checkpoint(tmp_path / name, lambda options: _rebuild(options).double())
    assert float(loaded.covariance_scale) == scale
    test = _windows(4, 9, seed=3)
    with torch.no_grad():
        first, _ = model.eval().run_window(test, generator=torch.Generator().manual_seed(4))
        second, _ = loaded.run_window(test, generator=torch.Generator().manual_seed(4))
    torch.testing.assert_close(second.covariances, first.covariances, rtol=0, atol=0)
    torch.testing.assert_close(second.means, first.means, rtol=0, atol=0)


def _dataset(lengths: list[int]) -> Dataset:
    records = [
        SequenceRecord(
            state=np.stack([np.arange(n, dtype=float) + 1000 * i] * 2, axis=1),
            obs={"y": np.full((n, 1), float(i))},
        )
        for i, n in enumerate(lengths)
    ]
    metadata = DatasetMetadata(
        rate_hz=10.0, state_names=("a", "b"), modalities={"y": ModalityInfo(kind="vector")}
    )
    return Dataset(metadata, records)


def test_the_inner_split_by_windows_never_trains_on_a_validation_step():
    dataset = _dataset([90, 90, 90, 15])
    fit, val = window_split(dataset, [0, 1, 2, 3], 20, stride=5, val_fraction=0.25, seed=0)
    assert fit.skipped == val.skipped == [3]
    assert val.data.batch_size == 3  # a quarter of 3 x 4 blocks
    # States encode (sequence, step) as 1000 * sequence + step.
    held = {(int(s) // 1000, int(s) % 1000) for s in val.data.states[:, :, 0].flatten()}
    trained = {(int(s) // 1000, int(s) % 1000) for s in fit.data.states[:, :, 0].flatten()}
    assert not held & trained
    starts = val.data.states[:, 0, 0].long() % 1000
    assert all(int(s) % 20 == 0 for s in starts)  # blocks from step 0, a window apart
    # Every stride-5 window clear of the held-out blocks is kept for training.
    clear = sum(
        all(abs(start - (int(s) % 1000)) >= 20 for s in val.data.states[:, 0, 0] if s // 1000 == i)
        for i in range(3)
        for start in range(0, 71, 5)
    )
    assert fit.data.batch_size == clear


def test_validation_holds_out_sequences_only_when_they_give_enough_windows():
    # Validation windows are two training windows long (40 steps of 90-step sequences).
    few = _dataset([90] * 8)
    split = DatasetSplit(fit=[0, 1, 2, 3, 4, 5], val=[6], test=[7])
    fit, val, how = validation_windows(
        few, split, 20, seed=0, modalities=["y"], dtype=torch.float32
    )
    assert how["kind"] == "windows of the training sequences" and how["sequences"] == list(range(7))
    assert how["calibration"] is None
    assert how["val_window"] == val.data.steps == 40
    assert how["windows"] == val.data.batch_size == round(0.2 * 7 * 2)
    # Kept for a held-out calibration: the sequence stays whole, no window of it is trained on.
    fit, val, how = validation_windows(
        few, split, 20, seed=0, modalities=["y"], dtype=torch.float32, keep_held_out=True
    )
    assert how["sequences"] == list(range(6)) and how["calibration"] == [6]
    assert 6 not in {int(s) // 1000 for s in fit.data.states[:, :, 0].flatten()}
    assert how["windows"] == val.data.batch_size == round(0.2 * 6 * 2)
    assert fit.data.steps == 20
    sequences = MIN_VALIDATION_WINDOWS // 2
    many = _dataset([90] * (sequences + 8))
    split = DatasetSplit(
        fit=list(range(7)), val=list(range(7, 7 + sequences)), test=[7 + sequences]
    )
    fit, val, how = validation_windows(
        many, split, 20, seed=0, modalities=["y"], dtype=torch.float32
    )
    assert how["kind"] == "held-out sequences" and how["sequences"] == split.val
    assert how["windows"] == val.data.batch_size == sequences * 6  # 40 steps, 10 apart
    assert how["fit_windows"] == fit.data.batch_size == 7 * 15
    # One fit sequence of one 40-step block cannot be split: the held-out windows validate.
    short = _dataset([60, 60, 60])
    split = DatasetSplit(fit=[0], val=[1], test=[2])
    fit, val, how = validation_windows(
        short, split, 20, seed=0, modalities=["y"], dtype=torch.float32, keep_held_out=True
    )
    assert how["kind"] == "held-out sequences" and how["calibration"] == [1]
    assert how["windows"] == val.data.batch_size == 3  # 40 steps, 10 apart, in 60
    assert how["fit_windows"] == fit.data.batch_size == 9


def test_validation_blocks_may_be_longer_than_the_training_windows():
    dataset = _dataset([90, 90, 90])
    fit, val = window_split(
        dataset, [0, 1, 2], 20, stride=5, val_fraction=0.34, seed=1, val_window=40
    )
    assert val.data.steps == 40 and val.data.batch_size == 2  # a third of 3 x 2 blocks
    held = {(int(s) // 1000, int(s) % 1000) for s in val.data.states[:, :, 0].flatten()}
    trained = {(int(s) // 1000, int(s) % 1000) for s in fit.data.states[:, :, 0].flatten()}
    assert not held & trained
    with pytest.raises(ValueError, match="val_fraction"):
        window_split(dataset, [0], 20, stride=5, val_fraction=1.5, seed=0)
