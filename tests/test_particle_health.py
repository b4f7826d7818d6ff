"""The regularised particle filter: bandwidth rule, kernel, diagnostics, and a collapse it prevents."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from filterkit import Filter, ParticleUpdate
from filterkit.beliefs import Particles
from filterkit.metrics import nees_or_inf, nees_summary
from filterkit.tasks import get_task
from filterkit.updates.regularization import (
    kernel_factor,
    optimal_bandwidth,
    regularize,
    unique_ancestors,
)


def test_optimal_bandwidth_is_the_gaussian_kernel_rule() -> None:
    for particles, dim in ((2000, 2), (100, 1), (500, 6)):
        a = (4.0 / (dim + 2)) ** (1.0 / (dim + 4))
        assert optimal_bandwidth(particles, dim) == pytest.approx(
            a * particles ** (-1.0 / (dim + 4)), rel=1e-15
        )
    assert optimal_bandwidth(2000, 2) == pytest.approx(2000 ** (-1 / 6), rel=1e-15)  # A(2) = 1


def _weighted_set(seed: int = 0, count: int = 400) -> Particles:
    gen = torch.Generator().manual_seed(seed)
    states = torch.randn(2, count, 3, generator=gen, dtype=torch.float64) * torch.tensor(
        [1.0, 0.3, 2.0], dtype=torch.float64
    )
    log_w = torch.randn(2, count, generator=gen, dtype=torch.float64) * 1.5
    return Particles(states, log_w - torch.logsumexp(log_w, dim=1, keepdim=True))


def test_kernel_covariance_is_the_ess_shrunk_weighted_covariance() -> None:
    particles = _weighted_set()
    factor = kernel_factor(particles)
    for b in range(2):
        x, w = particles.states[b].numpy(), particles.weights[b].numpy()
        mean = w @ x
        weighted = ((x - mean) * w[:, None]).T @ (x - mean)
        unweighted = np.cov(x.T, bias=True)
        share = 1.0 / (1.0 / np.sum(w**2))
        expected = (1 - share) * weighted + share * unweighted
        ridge = math.sqrt(np.finfo(np.float64).eps) * np.trace(expected) / 3
        got = (factor[b] @ factor[b].mT).numpy()
        np.testing.assert_allclose(got, expected + ridge * np.eye(3), rtol=1e-12, atol=1e-14)


def test_regularize_adds_kernel_noise_of_the_right_covariance() -> None:
    """Jittering P copies of one point gives a cloud whose covariance is h^2 L L^T."""
    before = _weighted_set(count=400)
    count = 40_000
    copies = Particles(
        torch.zeros(2, count, 3, dtype=torch.float64),
        torch.full((2, count), -math.log(count), dtype=torch.float64),
    )
    # The kernel comes from ``before``; only its covariance matters, so reuse it for P copies.
    out = regularize(before, copies, bandwidth=0.5, generator=torch.Generator().manual_seed(3))
    factor = kernel_factor(before)
    for b in range(2):
        expected = 0.25 * (factor[b] @ factor[b].mT)
        empirical = torch.cov(out.states[b].T, correction=0)
        # Sample covariance of 40,000 draws: relative error ~ sqrt(2 / 40000) = 0.7% per entry.
        scale = expected.diagonal().sqrt()
        corr_err = (empirical - expected) / (scale[:, None] * scale[None, :])
        assert float(corr_err.abs().max()) < 0.03
    assert torch.equal(out.log_weights, copies.log_weights)


def test_unique_ancestors_counts_distinct_indices() -> None:
    gen = torch.Generator().manual_seed(5)
    indices = torch.randint(0, 50, (6, 50), generator=gen)
    indices[0] = 7  # one ancestor only
    expected = [len(np.unique(row)) for row in indices.numpy()]
    assert unique_ancestors(indices).tolist() == expected
    assert unique_ancestors(indices)[0] == 1


def test_defaults_and_option_errors() -> None:
    assert ParticleUpdate().regularize is True
    assert ParticleUpdate(resampling="soft").regularize is False
    assert ParticleUpdate(regularize=False).regularize is False
    with pytest.raises(
        ValueError, match=r"bandwidth: expected a finite number >= 0 or None, got -1"
    ):
        ParticleUpdate(bandwidth=-1)
    with pytest.raises(ValueError, match=r"regularize: expected True, False or None, got 'yes'"):
        ParticleUpdate(regularize="yes")


def _degenerate_run(regularize: bool):
    """The demo's situation, small: a broad prior, a precise angle sensor, tiny process noise."""
    task = get_task("pendulum")
    data = task.sample(32, 40, seed=0)
    flt = Filter(
        task.process_model,
        task.sensors,
        update=ParticleUpdate(num_particles=100, regularize=regularize),
    )
    with torch.no_grad():
        result = flt(
            data.observations,
            initial=task.initial,
            actions=data.actions,
            masks=data.masks,
            generator=torch.Generator().manual_seed(0),
        )
    return data, result


def test_regularisation_keeps_a_degenerate_particle_set_healthy() -> None:
    data, plain = _degenerate_run(False)
    _, kept = _degenerate_run(True)
    # Both start from the same degenerate first step (same draws up to the first resampling).
    torch.testing.assert_close(plain.diagnostics["ess"][:, 0], kept.diagnostics["ess"][:, 0])
    assert float(plain.diagnostics["ess"][:, 0].min()) < 10  # of 300: the set collapses
    assert int(plain.diagnostics["unique_particles"][:, 0].min()) < 10
    plain_summary = nees_summary(data.states, plain.means, plain.covariances)
    kept_summary = nees_summary(data.states, kept.means, kept.covariances)
    # Without regularisation copies of a few particles give singular or near-singular
    # covariances: more than a third of the steps collapse, some never recover, the mean is
    # infinite. With it a few steps collapse after the degenerate start, and all recover.
    assert plain_summary["collapsed"] > 400 and plain_summary["mean"] > 1e3
    assert kept_summary["collapsed"] < 60
    assert kept_summary["mean"] < 10.0
    assert 1.0 < kept_summary["median"] < 2.0  # chi-square(2) median 1.386
    late = nees_or_inf(data.states, kept.means, kept.covariances)[:, 25:]
    late_plain = nees_or_inf(data.states, plain.means, plain.covariances)[:, 25:]
    assert int((late > kept_summary["threshold"]).sum()) == 0
    assert int((late_plain > plain_summary["threshold"]).sum()) > 50
    _, info = torch.linalg.cholesky_ex(kept.covariances)
    assert bool((info == 0).all())


def test_nees_summary_counts_singular_and_extreme_steps() -> None:
    gen = torch.Generator().manual_seed(0)
    truth = torch.randn(3, 4, 2, generator=gen, dtype=torch.float64)
    mean = torch.zeros_like(truth)
    cov = torch.eye(2, dtype=torch.float64).repeat(3, 4, 1, 1)
    cov[1, 2] = torch.tensor([[1.0, 1.0], [1.0, 1.0]], dtype=torch.float64)  # singular
    truth[2, 3] = torch.tensor([10.0, 0.0], dtype=torch.float64)  # NEES 100 > 27.6
    values = nees_or_inf(truth, mean, cov)
    expected = truth.square().sum(-1)
    expected[1, 2] = math.inf
    torch.testing.assert_close(values, expected)
    summary = nees_summary(truth, mean, cov)
    assert summary["collapsed"] == 2 and summary["steps"] == 12
    assert summary["threshold"] == pytest.approx(-2 * math.log(1e-6), rel=1e-12)  # chi2(2) tail
    assert summary["mean"] == math.inf
    assert summary["median"] == float(np.sort(expected.flatten().numpy())[5])
