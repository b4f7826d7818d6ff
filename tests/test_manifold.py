"""Error-state filtering on a manifold in the one Filter: on a Euclidean "manifold" (x ⊞ δ = x + δ)
the error-state EKF and UKF are the plain EKF and UKF, to float64 precision."""

from __future__ import annotations

import pytest
import torch

import filterkit as fk
from filterkit.manifold import ErrorStatePrediction, ErrorStateUpdate, ManifoldGaussian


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
