"""The attention gain as a drop-in update rule: sized by its Filter, dtype/device like any part,
and its posterior the per-index convex combination of the prior and the lifted observations."""

from __future__ import annotations

import pytest
import torch

import filterkit as fk
from filterkit import AttentionGain, AttentionUpdate, Ensemble, Filter, Gaussian

TASK_OPTIONS = {"linear": {"state_dim": 3, "obs_dim": 2}, "constant_velocity": {}, "pendulum": {}}


@pytest.mark.parametrize("name", sorted(fk.TASKS))
def test_runs_on_every_built_in_task_with_only_the_update_changed(name):
    task = fk.get_task(name, **TASK_OPTIONS.get(name, {}))
    data = task.sample(3, 12, seed=0)
    rule = AttentionUpdate(ensemble_size=8, lift="pinv")
    assert not rule.is_prepared
    flt = Filter(task.process_model, task.sensors, update=rule)
    assert rule.is_prepared and rule.attention.dim == task.state_dim
    assert rule.block_names == ("state", *flt.sensors)
    out = flt(
        data.observations,
        initial=task.initial,
        actions=data.actions,
        generator=torch.Generator().manual_seed(0),
    )
    assert out.means.shape == data.states.shape and bool(torch.isfinite(out.means).all())
    weights = out.diagnostics["attention"]  # [B, T, D, M+1], a softmax over the blocks
    torch.testing.assert_close(weights.sum(-1), torch.ones_like(weights.sum(-1)))


def test_posterior_is_the_per_index_convex_combination_of_prior_and_lifted_observation():
    # A linear sensor observing indices 0 and 2 of a 3-d state; 'pinv' lifts z to m + H^+ (z - H m).
    H = torch.tensor([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    sensor = fk.LinearMeasurementModel(H, noise_covariance=0.1 * torch.eye(2, dtype=torch.float64))
    process = fk.LinearProcessModel(
        torch.eye(3, dtype=torch.float64), noise_covariance=torch.eye(3, dtype=torch.float64)
    )
    rule = AttentionUpdate(ensemble_size=5, lift="pinv", perturb=False, observed={"y": [0, 2]})
    flt = Filter(process, sensor, update=rule)
    g = torch.Generator().manual_seed(1)
    prior = Ensemble(torch.randn(4, 5, 3, generator=g, dtype=torch.float64))
    z = torch.randn(4, 2, generator=g, dtype=torch.float64)
    mask = torch.tensor([True, True, False, True])
    out = rule(prior, {"y": z}, {"y": mask}, dict(flt.sensors))
    mean = prior.mean
    lifted = mean + (z - mean @ H.T) @ torch.linalg.pinv(H).T  # [B, D], the same for every member
    w = out.diagnostics["attention"]  # [B, D, 2]
    x = prior.members
    expected = w[:, None, :, 0] * x + w[:, None, :, 1] * lifted[:, None, :]
    torch.testing.assert_close(out.belief.members, expected)
    assert bool((w[:, 1, 1] == 0).all())  # index 1 is not observed by the sensor
    assert bool((w[2, :, 1] == 0).all())  # a masked step leaves the prior unchanged
    torch.testing.assert_close(out.belief.members[2], x[2])


def test_parameters_follow_the_filters_dtype_and_are_covered_by_its_check():
    task = fk.get_task("pendulum")
    data = task.sample(2, 5, seed=0)
    process32 = task.process_model.float()
    sensors32 = {k: s.float() for k, s in task.sensors.items()}
    flt = Filter(process32, sensors32, update=AttentionUpdate(ensemble_size=4))
    assert flt.update.attention.query.dtype == torch.float32
    assert flt.update.lifts["angle"].weight.dtype == torch.float32
    flt.double()  # the rule is a submodule: it converts with the filter
    assert flt.update.attention.query.dtype == torch.float64
    out = flt(data.observations, initial=task.initial, actions=data.actions)
    assert out.means.dtype == torch.float64
    flt.update.float()
    with pytest.raises(ValueError, match=r"update: expected dtype torch.float64"):
        flt(data.observations, initial=task.initial, actions=data.actions)


def test_errors_name_the_argument():
    task = fk.get_task("pendulum")
    with pytest.raises(TypeError, match="attention options"):
        AttentionUpdate(ensemble_size=4, nosuch=1)
    with pytest.raises(ValueError, match="ensemble_size"):
        AttentionUpdate(ensemble_size=1)
    with pytest.raises(RuntimeError, match="not sized yet"):
        prior = Ensemble(torch.zeros(1, 4, 2, dtype=torch.float64))
        AttentionUpdate(ensemble_size=4)(prior, {}, {}, {})
    rule = AttentionUpdate(ensemble_size=4)
    Filter(task.process_model, task.sensors, update=rule)
    other = fk.get_task("linear", state_dim=3, obs_dim=2)
    with pytest.raises(ValueError, match="one rule per filter"):
        Filter(other.process_model, other.sensors, update=rule)
    # The latent gain fuses ensembles of its own dimension; in a filter over other sizes it says so.
    with pytest.raises(ValueError, match="use AttentionUpdate"):
        Filter(task.process_model, task.sensors, update=AttentionGain(2, 32, ["angle"]))
    gain = AttentionGain(2, 4, ["angle"]).double()
    members = Ensemble(torch.zeros(3, 4, 2, dtype=torch.float64))
    with pytest.raises(ValueError, match=r"got \[3, 1\]"):
        gain(members, {"angle": torch.zeros(3, 1, dtype=torch.float64)})


def test_gradients_reach_the_attention_and_the_lifts():
    task = fk.get_task("linear", state_dim=2, obs_dim=1)
    data = task.sample(2, 6, seed=3)
    flt = Filter(task.process_model, task.sensors, update=AttentionUpdate(ensemble_size=6))
    initial = Gaussian(task.initial.mean, task.initial.covariance)
    out = flt(data.observations, initial=initial, generator=torch.Generator().manual_seed(0))
    (out.means - data.states).square().mean().backward()
    for name, parameter in flt.update.named_parameters():
        assert parameter.grad is not None and bool(torch.isfinite(parameter.grad).all()), name


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_sorted_keys_are_torch_sort_with_and_without_a_gradient(dtype):
    from filterkit.updates.attention import sorted_last_axis

    gen = torch.Generator().manual_seed(0)
    values = torch.randn(3, 2, 16, 5, generator=gen, dtype=dtype).transpose(-1, -2)  # strided
    values[0, 0, 0, 3] = values[0, 0, 0, 7]  # a tie
    with torch.no_grad():
        assert torch.equal(sorted_last_axis(values), values.sort(dim=-1).values)
    asking = values.clone().requires_grad_(True)
    weights = torch.randn(values.shape, generator=gen, dtype=dtype)
    (sorted_last_axis(asking) * weights).sum().backward()
    reference = values.clone().requires_grad_(True)
    (reference.sort(dim=-1).values * weights).sum().backward()
    assert torch.equal(asking.grad, reference.grad)
