"""Metrics against independent references: hand values, numpy inverses, scipy densities and tables."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy import stats

from filterkit.metrics import chi2_bounds, consistency, gaussian_nll, mae, nees, nis, rmse


def _random_gaussians(
    batch: int, steps: int, dim: int, seed: int
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Truth, mean [B, T, D] and well-conditioned covariance [B, T, D, D], float64."""
    generator = torch.Generator().manual_seed(seed)
    truth = torch.randn(batch, steps, dim, generator=generator, dtype=torch.float64)
    mean = torch.randn(batch, steps, dim, generator=generator, dtype=torch.float64)
    factor = torch.randn(batch, steps, dim, dim, generator=generator, dtype=torch.float64)
    covariance = factor @ factor.mT + 0.5 * torch.eye(dim, dtype=torch.float64)
    return truth, mean, covariance


# Errors (3, 4) at the first step and (0, 0) at the second, worked out by hand.
_TRUTH = torch.tensor([[[3.0, 4.0], [0.0, 0.0]]])
_ESTIMATE = torch.zeros(1, 2, 2)


def test_rmse_by_hand() -> None:
    torch.testing.assert_close(rmse(_ESTIMATE, _TRUTH), torch.tensor(2.5))  # sqrt(25 / 4)
    torch.testing.assert_close(
        rmse(_ESTIMATE, _TRUTH, per_dimension=True), torch.tensor([4.5, 8.0]).sqrt()
    )
    torch.testing.assert_close(rmse(_ESTIMATE, _TRUTH, dims=[1]), torch.tensor(8.0).sqrt())
    reordered = rmse(_ESTIMATE, _TRUTH, dims=[-1, 0], per_dimension=True)
    torch.testing.assert_close(reordered, torch.tensor([8.0, 4.5]).sqrt())


def test_mae_by_hand() -> None:
    torch.testing.assert_close(mae(_ESTIMATE, _TRUTH), torch.tensor(1.75))  # 7 / 4
    torch.testing.assert_close(mae(_ESTIMATE, _TRUTH, per_dimension=True), torch.tensor([1.5, 2.0]))
    torch.testing.assert_close(mae(_ESTIMATE, _TRUTH, dims=[0]), torch.tensor(1.5))


def test_nees_matches_an_explicit_inverse() -> None:
    truth, mean, covariance = _random_gaussians(3, 4, 3, seed=0)
    error = (truth - mean).numpy()
    expected = np.einsum("bti,btij,btj->bt", error, np.linalg.inv(covariance.numpy()), error)
    values = nees(truth, mean, covariance)
    assert values.shape == (3, 4)
    np.testing.assert_allclose(values.numpy(), expected, rtol=1e-10)


def test_nis_matches_an_explicit_inverse() -> None:
    _, innovation, covariance = _random_gaussians(2, 5, 2, seed=1)
    v = innovation.numpy()
    expected = np.einsum("bti,btij,btj->bt", v, np.linalg.inv(covariance.numpy()), v)
    np.testing.assert_allclose(nis(innovation, covariance).numpy(), expected, rtol=1e-10)


def test_gaussian_nll_matches_scipy() -> None:
    truth, mean, covariance = _random_gaussians(2, 3, 4, seed=2)
    x, mu, cov = truth.numpy(), mean.numpy(), covariance.numpy()
    expected = np.array(
        [
            [-stats.multivariate_normal.logpdf(x[b, t], mu[b, t], cov[b, t]) for t in range(3)]
            for b in range(2)
        ]
    )
    np.testing.assert_allclose(gaussian_nll(truth, mean, covariance).numpy(), expected, rtol=1e-10)


def test_gaussian_nll_in_float32_is_differentiable() -> None:
    truth, mean, covariance = (x.float() for x in _random_gaussians(2, 3, 2, seed=3))
    mean.requires_grad_(True)
    gaussian_nll(truth, mean, covariance).sum().backward()
    # d/dmu of 0.5 (x - mu)^T S^-1 (x - mu) is -S^-1 (x - mu).
    expected = -torch.linalg.solve(covariance, (truth - mean.detach()).unsqueeze(-1)).squeeze(-1)
    torch.testing.assert_close(mean.grad, expected, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize(
    ("dof", "count", "confidence", "low", "high"),
    [
        (2, 1, 0.95, 0.0506, 7.378),  # chi-square table, 2 degrees of freedom
        (1, 1, 0.95, 0.000982, 5.024),
        (3, 1, 0.99, 0.0717, 12.838),
        (2, 50, 0.95, 74.222 / 50, 129.561 / 50),  # 100 degrees of freedom over 50 runs
    ],
)
def test_chi2_bounds_match_table_values(
    dof: int, count: int, confidence: float, low: float, high: float
) -> None:
    got_low, got_high = chi2_bounds(dof, count, confidence=confidence)
    assert got_low == pytest.approx(low, rel=1e-3)
    assert got_high == pytest.approx(high, rel=1e-3)


def _sampled_nees(scale: float, *, batch: int = 200, steps: int = 10, dim: int = 3) -> torch.Tensor:
    """NEES [B, T] of truths drawn exactly from N(mean, P), scored with the covariance ``scale * P``."""
    _, mean, covariance = _random_gaussians(batch, steps, dim, seed=4)
    noise = torch.randn(
        batch, steps, dim, 1, generator=torch.Generator().manual_seed(5), dtype=torch.float64
    )
    truth = mean + (torch.linalg.cholesky(covariance) @ noise).squeeze(-1)
    return nees(truth, mean, scale * covariance)


def test_nees_of_exact_samples_is_consistent() -> None:
    values = _sampled_nees(1.0)
    assert float(values.mean()) == pytest.approx(3.0, abs=0.15)
    result = consistency(values, 3)
    assert bool(result["consistent"])
    assert (result["low"], result["high"]) == chi2_bounds(3, values.numel())
    per_step = consistency(values, 3, per_step=True, confidence=0.999)
    assert per_step["mean"].shape == (10,)
    assert bool(per_step["consistent"].all())


def test_overconfident_covariance_is_flagged() -> None:
    result = consistency(_sampled_nees(0.5), 3)  # NEES doubles: mean near 6
    assert float(result["mean"]) > result["high"]
    assert not bool(result["consistent"])


def test_shape_and_value_errors_name_the_argument() -> None:
    truth, mean, covariance = _random_gaussians(2, 3, 2, seed=6)
    with pytest.raises(ValueError, match=r"truth: expected size T=3 on axis 1"):
        rmse(mean, truth[:, :2])
    with pytest.raises(
        ValueError, match=r"dims: expected a non-empty sequence of state indices in \[-2, 2\), got"
    ):
        rmse(mean, truth, dims=[2])
    with pytest.raises(
        ValueError, match=r"covariance: expected shape \[2, 3, 2, 2\], got \[2, 3, 3, 3\]"
    ):
        nees(truth, mean, torch.eye(3, dtype=torch.float64).expand(2, 3, 3, 3))
    with pytest.raises(ValueError, match="covariance: expected a positive-definite matrix"):
        gaussian_nll(truth, mean, -covariance)
    with pytest.raises(ValueError, match="innovation_covariance: expected dtype torch.float64"):
        nis(mean, covariance.float())
    with pytest.raises(
        ValueError, match=r"confidence: expected a probability in \(0, 1\), got 1.5"
    ):
        chi2_bounds(2, 1, confidence=1.5)
    with pytest.raises(ValueError, match="count: expected a positive integer, got 0"):
        chi2_bounds(2, 0)
    with pytest.raises(ValueError, match=r"values: expected 2 dimensions \[B, T\]"):
        consistency(torch.ones(3), 2)
