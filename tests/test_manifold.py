"""Error-state filtering on a manifold in the one Filter: on a Euclidean "manifold" (x ⊞ δ = x + δ)
the error-state EKF, UKF and EnKF are the plain EKF, UKF and EnKF, to float64 precision."""

from __future__ import annotations

import pytest
import torch

import filterkit as fk
from filterkit.manifold import (
    ErrorStateEnsembleUpdate,
    ErrorStatePrediction,
    ErrorStateSamplePrediction,
    ErrorStateUpdate,
    ManifoldEnsemble,
    ManifoldGaussian,
)


class Euclidean(fk.ProcessModel):
    """A process model with the trivial manifold structure: retract adds, local subtracts."""

    def __init__(self, base: fk.ProcessModel) -> None:
        super().__init__(base.state_dim, base.action_dim)
        self.base = base
        self.error_dim = base.state_dim

    def forward(self, state, action=None):
        return self.base(state, action)

    def noise_covariance(self, state, action=None):
        return self.base.noise_covariance(state, action)

    def retract(self, state, delta):
        return state + delta

    def local(self, state, other):
        return other - state

    def error_noise_covariance(self, state, action=None):
        return self.base.noise_covariance(state, action)


@pytest.mark.parametrize("kind", ["ekf", "ukf"])
def test_error_state_filter_on_a_euclidean_manifold_is_the_plain_filter(kind):
    task = fk.get_task("pendulum")
    data = task.sample(3, 40, seed=2)
    masks = {"angle": torch.rand(3, 40, generator=torch.Generator().manual_seed(0)) > 0.2}
    points = fk.MerweScaledSigmaPoints(2, alpha=1.0, beta=2.0, kappa=0.0)
    inner = fk.KalmanUpdate() if kind == "ekf" else fk.UnscentedUpdate(points)
    plain = fk.Filter(task.process_model, task.sensors, update=inner)
    manifold = Euclidean(task.process_model)
    error_state = fk.Filter(
        manifold,
        task.sensors,
        update=ErrorStateUpdate(inner),
        prediction=ErrorStatePrediction(plain.prediction),
    )
    initial = fk.Gaussian.create(task.initial.mean, task.initial.covariance, batch_size=3)
    expected = plain(data.observations, initial=initial, actions=data.actions, masks=masks)
    got = error_state(
        data.observations,
        initial=ManifoldGaussian(initial.mean, initial.covariance, manifold),
        actions=data.actions,
        masks=masks,
    )
    torch.testing.assert_close(got.means, expected.means, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(got.covariances, expected.covariances, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(got.log_likelihood, expected.log_likelihood, rtol=1e-10, atol=1e-10)


def test_default_prediction_and_errors():
    rule = ErrorStateUpdate(fk.KalmanUpdate())
    assert isinstance(rule.default_prediction(), ErrorStatePrediction)
    with pytest.raises(TypeError, match="Gaussian UpdateRule"):
        ErrorStateUpdate(fk.EnsembleKalmanUpdate(ensemble_size=4))
    task = fk.get_task("pendulum")
    flt = fk.Filter(Euclidean(task.process_model), task.sensors, update=rule)
    data = task.sample(1, 3, seed=0)
    with pytest.raises(TypeError, match="ManifoldGaussian"):
        flt(data.observations, initial=task.initial, actions=data.actions)


def test_error_state_enkf_on_a_euclidean_manifold_is_the_plain_enkf():
    """Members propagated on the manifold and corrected in local coordinates around the nominal
    are the plain EnKF's members when ⊞ adds: same random numbers, same estimates."""
    task = fk.get_task("pendulum")
    data = task.sample(3, 40, seed=2)
    masks = {"angle": torch.rand(3, 40, generator=torch.Generator().manual_seed(0)) > 0.2}
    plain = fk.Filter(
        task.process_model, task.sensors, update=fk.EnsembleKalmanUpdate(ensemble_size=16)
    )
    manifold = Euclidean(task.process_model)
    error_state = fk.Filter(
        manifold,
        task.sensors,
        update=ErrorStateEnsembleUpdate(fk.EnsembleKalmanUpdate(ensemble_size=16)),
    )
    assert isinstance(error_state.prediction, ErrorStateSamplePrediction)
    initial = fk.Gaussian.create(task.initial.mean, task.initial.covariance, batch_size=3)
    expected = plain(
        data.observations,
        initial=initial,
        actions=data.actions,
        masks=masks,
        generator=torch.Generator().manual_seed(5),
    )
    generator = torch.Generator().manual_seed(5)  # the initial draws, then the filter's
    start = ManifoldGaussian(initial.mean, initial.covariance, manifold).to_ensemble(
        16, generator=generator
    )
    got = error_state(
        data.observations, initial=start, actions=data.actions, masks=masks, generator=generator
    )
    torch.testing.assert_close(got.means, expected.means, rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(got.covariances, expected.covariances, rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(got.log_likelihood, expected.log_likelihood, rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(
        got.diagnostics["gain/angle"], expected.diagnostics["gain/angle"], rtol=1e-10, atol=1e-10
    )


def test_manifold_ensemble_is_centred_and_checks_its_inputs():
    manifold = Euclidean(fk.get_task("pendulum").process_model)
    errors = torch.randn(2, 5, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    nominal = torch.zeros(2, 2, dtype=torch.float64)
    belief = ManifoldEnsemble.create(nominal, errors, manifold)
    torch.testing.assert_close(belief.errors.mean(1), torch.zeros(2, 2, dtype=torch.float64))
    torch.testing.assert_close(belief.members, nominal.unsqueeze(1) + errors)  # members unchanged
    torch.testing.assert_close(belief.mean, errors.mean(1))
    torch.testing.assert_close(belief.covariance, fk.Ensemble(errors).covariance)
    with pytest.raises(ValueError, match="errors"):
        ManifoldEnsemble.create(nominal, errors[:, :, :1], manifold)
    with pytest.raises(ValueError, match="at least 2 members"):
        ManifoldEnsemble.create(nominal, errors[:, :1], manifold)
    with pytest.raises(TypeError, match="manifold"):
        ManifoldEnsemble.create(nominal, errors, object())
    with pytest.raises(TypeError, match="ensemble UpdateRule"):
        ErrorStateEnsembleUpdate(fk.KalmanUpdate())
    task = fk.get_task("pendulum")
    flt = fk.Filter(
        manifold, task.sensors, update=ErrorStateEnsembleUpdate(fk.EnsembleKalmanUpdate())
    )
    data = task.sample(1, 3, seed=0)
    with pytest.raises(TypeError, match="ManifoldEnsemble"):
        flt(data.observations, initial=task.initial, actions=data.actions)


def test_error_state_attention_is_the_attention_update_on_the_member_errors():
    """Wrapped for the error state, the attention update is sized for the manifold's error
    dimension and fuses the members' errors, with each sensor read as ``δ -> h(x + δ)`` around
    the nominal x (built here independently, where ⊞ adds): the same weights and posterior."""
    task = fk.get_task("pendulum")
    manifold = Euclidean(task.process_model)
    inner = fk.AttentionUpdate(ensemble_size=8, lift="pinv", perturb=False)
    flt = fk.Filter(manifold, task.sensors, update=ErrorStateEnsembleUpdate(inner))
    assert inner.is_prepared and inner.attention.dim == manifold.error_dim
    assert flt.update.inner is inner
    g = torch.Generator().manual_seed(4)
    nominal = torch.randn(3, 2, generator=g, dtype=torch.float64)
    errors = 0.3 * torch.randn(3, 8, 2, generator=g, dtype=torch.float64)
    prior = ManifoldEnsemble.create(nominal, errors, manifold)
    z = {"angle": torch.randn(3, 1, generator=g, dtype=torch.float64)}
    masks = {"angle": torch.tensor([True, False, True])}
    got = flt.update(prior, z, masks, dict(flt.sensors))
    nominal = prior.nominal  # the members' mean: create() re-centres the errors
    sensor = task.sensors["angle"]
    shifted = {
        "angle": fk.FunctionMeasurementModel(
            lambda d: sensor(d + nominal.repeat_interleave(d.shape[0] // 3, dim=0)),
            state_dim=2,
            obs_dim=1,
            noise_covariance=sensor.noise_covariance(nominal[:1]).reshape(1, 1),
        )
    }
    expected = inner(prior.error_ensemble(), z, masks, shifted)
    members = nominal.unsqueeze(1) + expected.belief.members
    torch.testing.assert_close(got.belief.members, members, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(
        got.diagnostics["attention"], expected.diagnostics["attention"], rtol=1e-12, atol=1e-12
    )
    torch.testing.assert_close(got.belief.members[1], prior.members[1])  # masked: the prior


def test_attention_update_runs_on_the_rotation_manifold():
    """On unit quaternions (D = 4, error dimension 3) the attention update is sized for the
    3-d error state, and the filter keeps unit quaternions and trains by gradient."""
    from filterkit.apps.broad.imu_models import GravityModel, QuaternionProcessModel

    process = QuaternionProcessModel(0.01, with_bias=False).double()
    sensors = {"acc": GravityModel(4).double()}
    rule = ErrorStateEnsembleUpdate(fk.AttentionUpdate(ensemble_size=6, lift="learned"))
    flt = fk.Filter(process, sensors, update=rule)
    assert rule.inner.attention.dim == 3 and rule.inner.observation_dims == {"acc": 3}
    g = torch.Generator().manual_seed(0)
    steps = 20
    rates = 0.5 * torch.randn(2, steps, 3, generator=g, dtype=torch.float64)
    acc = torch.tensor([0.0, 0.0, 9.81], dtype=torch.float64).expand(2, steps, 3)
    acc = acc + 0.05 * torch.randn(2, steps, 3, generator=g, dtype=torch.float64)
    identity = torch.tensor([[1.0, 0.0, 0.0, 0.0]], dtype=torch.float64).expand(2, 4)
    start = ManifoldGaussian(
        identity, 0.01 * torch.eye(3, dtype=torch.float64).expand(2, 3, 3), process
    ).to_ensemble(6, generator=torch.Generator().manual_seed(1))
    out = flt(
        {"acc": acc}, initial=start, actions=rates, generator=torch.Generator().manual_seed(2)
    )
    assert out.means.shape == (2, steps, 4)
    torch.testing.assert_close(
        out.means.norm(dim=-1), torch.ones(2, steps, dtype=torch.float64), rtol=1e-9, atol=1e-9
    )
    out.means[..., 1:].square().mean().backward()
    grads = [p.grad for p in rule.inner.parameters() if p.grad is not None]
    assert grads and any(bool(g.abs().sum() > 0) for g in grads)
