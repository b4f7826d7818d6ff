"""The learned filters over one shared process model: sharing, protocols, gradients, training."""

from __future__ import annotations

import copy

import pytest
import torch

from filterkit.comparison import learned_setup_for
from filterkit.differentiable import (
    LEARNED_FILTERS,
    WithProcessNoise,
    build_learned_filter,
    make_shared_parts,
)
from filterkit.metrics import rmse
from filterkit.protocol import OneStepObjective, ProtocolConfig, train_learned_filters
from filterkit.tasks import get_task
from filterkit.training import TrainConfig, Trainer


@pytest.fixture(scope="module")
def linear_data():
    task = get_task("linear", state_dim=2, obs_dim=1)
    return task, task.sample(24, 20, seed=1), task.sample(4, 20, seed=2)


def _base(process):
    return process.base if isinstance(process, WithProcessNoise) else process


def test_frozen_protocol_shares_one_process_model_object_and_leaves_it_unchanged(linear_data):
    task, train, val = linear_data
    setup = learned_setup_for(task, hidden=(8,))
    cfg = ProtocolConfig(
        protocol="frozen-process",
        train_seconds=60,
        train_steps=3,
        pretrain_seconds=60,
        batch_size=4,
        window=6,
    )
    trained = train_learned_filters(list(LEARNED_FILTERS), setup, train, val, cfg)
    processes = [_base(model.process_model) for model in trained.values()]
    assert all(p is processes[0] for p in processes)
    assert not any(p.requires_grad for p in processes[0].parameters())
    # Training one more filter on the same object leaves every shared parameter bit for bit.
    before = copy.deepcopy(processes[0].state_dict())
    extra = build_learned_filter("dekf", setup, process_model=processes[0]).to(train.states.dtype)
    Trainer(extra, TrainConfig(max_steps=3, batch_size=4, window=6, progress=False)).fit(train)
    after = processes[0].state_dict()
    assert before.keys() == after.keys() and all(torch.equal(before[k], after[k]) for k in before)


def test_end_to_end_protocol_starts_every_filter_from_the_same_initialisation(linear_data):
    task, train, val = linear_data
    setup = learned_setup_for(task, hidden=(8,))
    torch.manual_seed(0)
    reference, _ = make_shared_parts(setup)
    reference = reference.to(train.states.dtype)
    cfg = ProtocolConfig(
        protocol="end-to-end", train_seconds=60, train_steps=2, batch_size=4, window=6
    )
    trained = train_learned_filters(["dekf", "dpf"], setup, train, val, cfg)
    first, second = (_base(m.process_model) for m in trained.values())
    assert first is not second
    # Both trained from `reference` (same seed): their parameters moved, and differently.
    moved = [
        any(
            not torch.equal(a, b)
            for a, b in zip(p.state_dict().values(), reference.state_dict().values())
        )
        for p in (first, second)
    ]
    assert all(moved)


def test_swapping_the_update_rule_keeps_the_same_process_model(linear_data):
    task, _, _ = linear_data
    setup = learned_setup_for(task)
    process, sensors = make_shared_parts(setup)
    filters = [
        build_learned_filter(name, setup, process_model=process, sensors=sensors)
        for name in LEARNED_FILTERS
    ]
    assert all(_base(f.process_model) is process for f in filters)
    assert (
        len({type(f.filter.update).__name__ for f in filters}) == len(filters) - 1
    )  # dpf and dpf-m-lrn share a rule type


def test_one_step_pretraining_recovers_a_linear_transition():
    task = get_task("linear", state_dim=2, obs_dim=1)
    data = task.sample(64, 40, seed=3)
    setup = learned_setup_for(task)
    torch.manual_seed(0)
    process, _ = make_shared_parts(setup)
    process = process.double()
    Trainer(
        OneStepObjective(process),
        TrainConfig(lr=0.05, max_steps=300, batch_size=16, window=10, progress=False),
    ).fit(data)
    weight = process.net.weight[:, :2]
    assert torch.allclose(weight, task.process_model.A, atol=0.05), (weight, task.process_model.A)
    q_learned = process.noise_covariance(torch.zeros(1, 2, dtype=torch.float64))[0].diagonal()
    assert torch.allclose(q_learned, task.process_model.Q.diagonal(), rtol=0.3)


class _TrainingLoss(torch.nn.Module):
    """``forward`` is the model's training loss, so ``functional_call`` can swap its parameters."""

    def __init__(self, model: torch.nn.Module) -> None:
        super().__init__()
        self.model = model

    def forward(self, batch, generator):
        return self.model.training_loss(batch, generator=generator)


@pytest.mark.parametrize("name", ["dekf", "denkf", "dpf", "dattn"])
def test_gradcheck_of_the_training_loss_in_float64(name, linear_data):
    task, train, _ = linear_data
    setup = learned_setup_for(task, hidden=(4,), ensemble_size=6, num_particles=5)
    torch.manual_seed(0)
    model = build_learned_filter(name, setup).double()
    batch = train.select(slice(0, 2)).window(0, 4)
    params = dict(model.named_parameters())
    picked = [n for n in params if n.endswith("log_std") or n.endswith("weight")][:2]
    assert picked

    wrapper = _TrainingLoss(model)

    def loss(*values):
        state = {f"model.{n}": v for n, v in zip(picked, values)}
        torch.manual_seed(0)  # stochastic parts (ensemble draws) repeat exactly at every evaluation
        return torch.func.functional_call(
            wrapper, state, (batch, torch.Generator().manual_seed(0)), strict=False
        )

    inputs = tuple(params[n].detach().clone().requires_grad_(True) for n in picked)
    assert torch.autograd.gradcheck(loss, inputs, eps=1e-6, atol=1e-5, rtol=1e-4)


def test_a_short_training_run_approaches_the_kalman_filter():
    task = get_task("linear")
    train, val, test = (
        task.sample(128, 40, seed=4),
        task.sample(8, 40, seed=5),
        task.sample(32, 100, seed=6),
    )
    setup = learned_setup_for(task)
    cfg = ProtocolConfig(
        train_seconds=60, train_steps=600, pretrain_seconds=60, batch_size=16, window=10
    )
    model = train_learned_filters(["dekf"], setup, train, val, cfg)["dekf"]
    with torch.no_grad():
        learned = model(test.observations, initial=task.initial)
        oracle = __import__("filterkit").make_filter("kf", task)(
            test.observations, initial=task.initial
        )
    ratio = float(rmse(learned.means, test.states) / rmse(oracle.means, test.states))
    assert ratio < 1.25, ratio


def test_training_windows_can_start_off_the_truth_with_a_calibrated_belief():
    task = get_task("pendulum")
    setup = learned_setup_for(task)
    assert setup.angles == (0,) and setup.initial_error_std == 0.5
    assert learned_setup_for(get_task("linear")).initial_error_std == 0.0
    flt = build_learned_filter("dekf", setup)
    state = torch.zeros(20000, 2)
    belief = flt.initial_from_state(state, generator=torch.Generator().manual_seed(0))
    # The mean is the truth plus N(0, 0.5^2) per component; the covariance covers that offset.
    torch.testing.assert_close(belief.mean.std(0), torch.full((2,), 0.5), rtol=0.03, atol=0)
    torch.testing.assert_close(belief.mean.mean(0), torch.zeros(2), rtol=0, atol=0.02)
    expected = (setup.initial_std**2 + 0.25) * torch.eye(2)
    torch.testing.assert_close(belief.covariance[0], expected)
    again = flt.initial_from_state(state, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(again.mean, belief.mean, rtol=0, atol=0)
    on_truth = build_learned_filter("dekf", learned_setup_for(get_task("linear")))
    exact = on_truth.initial_from_state(
        torch.ones(3, 2), generator=torch.Generator().manual_seed(0)
    )
    assert torch.equal(exact.mean, torch.ones(3, 2))


def test_a_heteroscedastic_own_noise_reads_the_angle_features():
    task = get_task("pendulum")
    setup = learned_setup_for(task)
    flt = build_learned_filter("dpf-m-lrn", setup, learned_process_noise="heteroscedastic")
    process = flt.process_model
    assert (
        isinstance(process, WithProcessNoise) and process.noise.input_dim == 4
    )  # (omega, sin, cos, torque)
    state, action = torch.randn(5, 2), torch.randn(5, 1)
    turned = state + torch.tensor([2 * torch.pi, 0.0])
    torch.testing.assert_close(
        process.noise_covariance(turned, action),
        process.noise_covariance(state, action),
        rtol=1e-5,
        atol=1e-6,
    )
    data = task.sample(2, 6, seed=1)
    flt = flt.double()
    out = flt(
        data.observations, initial=flt.initial_from_state(data.states[:, 0]), actions=data.actions
    )
    assert torch.isfinite(out.means).all()


def test_an_nll_loss_on_too_few_ensemble_members_is_refused_before_training(
    linear_data, monkeypatch
):
    # The sample covariance of E members has rank at most E - 1: for a 2-d state the dEnKF's
    # 'mse+nll' needs more than 3 members, and the refusal comes before any pre-training step.
    task, train, val = linear_data
    setup = learned_setup_for(task, hidden=(4,), ensemble_size=3)
    with pytest.raises(
        ValueError, match=r"ensemble_size: .* expected more than 3 members .* got 3"
    ):
        build_learned_filter("denkf", setup)
    build_learned_filter("denkf", setup, loss="mse")  # the mean alone needs no covariance
    build_learned_filter("dattn", setup)  # its preset loss is 'mse'
    cfg = ProtocolConfig(train_steps=1, pretrain_steps=1, batch_size=2, window=4)

    def no_pretraining(*args, **kwargs):
        raise AssertionError("pre-training started before the filters were checked")

    monkeypatch.setattr(
        "filterkit.protocol.learned_protocol.pretrain_process_model", no_pretraining
    )
    with pytest.raises(ValueError, match="ensemble_size"):
        train_learned_filters(["dekf", "denkf"], setup, train, val, cfg)


@pytest.mark.parametrize("name", ["dekf", "dpf-m-lrn"])
def test_validation_compares_the_filtered_means_whatever_the_training_loss(name, linear_data):
    # The trainer keeps the model with the best validation: the error of the estimates, not a
    # likelihood that can be lowest early, while the spread is still being fitted.
    task, train, _ = linear_data
    setup = learned_setup_for(task, hidden=(4,), num_particles=8)
    torch.manual_seed(0)
    model = build_learned_filter(name, setup).double()
    batch = train.select(slice(0, 3)).window(0, 6)
    got = model.validation_loss(batch, generator=torch.Generator().manual_seed(4))
    result, truth = model._run_window_normalized(batch, generator=torch.Generator().manual_seed(4))
    torch.testing.assert_close(got, (result.means - truth).square().mean(), rtol=1e-12, atol=0)
    loss = model.training_loss(batch, generator=torch.Generator().manual_seed(4))
    assert not torch.isclose(got, loss)
