"""The Gaussian rules' measurement prediction (z_hat, S, P_xz) against closed forms and filterpy."""

from __future__ import annotations

import numpy as np
import torch
from filterpy.kalman import MerweScaledSigmaPoints as FilterpyPoints
from filterpy.kalman import unscented_transform

from filterkit import (
    FunctionMeasurementModel,
    Gaussian,
    KalmanUpdate,
    LinearMeasurementModel,
    MerweScaledSigmaPoints,
    UnscentedUpdate,
)

DT = torch.float64


def _prior(seed: int, batch: int = 3, dim: int = 3) -> Gaussian:
    gen = torch.Generator().manual_seed(seed)
    m = torch.randn(batch, dim, dim, generator=gen, dtype=DT)
    return Gaussian(
        torch.randn(batch, dim, generator=gen, dtype=DT), m @ m.mT + torch.eye(dim, dtype=DT)
    )


def test_linear_sensor_predictions_are_the_closed_forms_for_both_rules():
    prior = _prior(0)
    gen = torch.Generator().manual_seed(1)
    H = torch.randn(2, 3, generator=gen, dtype=DT)
    R = torch.tensor([[0.5, 0.1], [0.1, 0.3]], dtype=DT)
    sensor = LinearMeasurementModel(H, noise_covariance=R)
    for rule in (KalmanUpdate(), UnscentedUpdate(MerweScaledSigmaPoints(3))):
        p = rule.predict_measurement(prior, sensor)
        torch.testing.assert_close(p.mean, prior.mean @ H.T, rtol=0, atol=1e-12)
        torch.testing.assert_close(p.covariance, H @ prior.covariance @ H.T + R, rtol=0, atol=1e-12)
        torch.testing.assert_close(p.cross_covariance, prior.covariance @ H.T, rtol=0, atol=1e-12)
        # The correction without an observation: the Kalman gain and covariance.
        posterior, gain, log_density = rule.correct(prior, p, None)
        expected_gain = prior.covariance @ H.T @ torch.linalg.inv(p.covariance)
        torch.testing.assert_close(gain, expected_gain, rtol=0, atol=1e-12)
        expected_cov = prior.covariance - expected_gain @ H @ prior.covariance
        torch.testing.assert_close(posterior.covariance, expected_cov, rtol=0, atol=1e-11)
        assert log_density is None and torch.equal(posterior.mean, prior.mean)


def test_unscented_prediction_of_a_nonlinear_sensor_is_filterpys_transform():
    prior = _prior(2, batch=1)
    R = torch.tensor([[0.2, 0.0], [0.0, 0.4]], dtype=DT)

    def h_np(x):
        return np.array([np.sin(x[0]) + x[1] ** 2, x[0] * x[2]])

    sensor = FunctionMeasurementModel(
        lambda x: torch.stack([torch.sin(x[:, 0]) + x[:, 1] ** 2, x[:, 0] * x[:, 2]], dim=-1),
        state_dim=3,
        obs_dim=2,
        noise_covariance=R,
    )
    rule = UnscentedUpdate(MerweScaledSigmaPoints(3, alpha=0.5, beta=2.0, kappa=0.0))
    p = rule.predict_measurement(prior, sensor)
    points = FilterpyPoints(3, alpha=0.5, beta=2.0, kappa=0.0)
    mean, cov = prior.mean[0].numpy(), prior.covariance[0].numpy()
    sigmas = points.sigma_points(mean, cov)
    projected = np.stack([h_np(s) for s in sigmas])
    z, S = unscented_transform(projected, points.Wm, points.Wc, R.numpy())
    cross = sum(w * np.outer(s - mean, zz - z) for w, s, zz in zip(points.Wc, sigmas, projected))
    np.testing.assert_allclose(p.mean[0].numpy(), z, rtol=0, atol=1e-12)
    np.testing.assert_allclose(p.covariance[0].numpy(), S, rtol=0, atol=1e-12)
    np.testing.assert_allclose(p.cross_covariance[0].numpy(), cross, rtol=0, atol=1e-12)
