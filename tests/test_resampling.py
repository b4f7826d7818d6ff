"""Resampling: exact agreement with filterpy's draws, statistical properties, soft resampling."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from filterpy import monte_carlo
from scipy import stats

from filterkit.beliefs import Particles
from filterkit.updates.resampling import (
    RESAMPLING_METHODS,
    multinomial_indices,
    resample,
    residual_indices,
    soft_resample,
    stratified_indices,
    systematic_indices,
)

METHODS = tuple(RESAMPLING_METHODS)


def _seeded(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _random_weights(rng: np.random.Generator, batch: int, count: int) -> np.ndarray:
    """Rows of varied spread, one with zero-weight particles, each normalised."""
    raw = rng.gamma(shape=rng.uniform(0.2, 3.0, size=(batch, 1)), size=(batch, count))
    raw[0, ::3] = 0.0
    return raw / raw.sum(axis=1, keepdims=True)


# What each filterpy routine draws from np.random after seeding (see filterpy/monte_carlo/resampling.py):
# multinomial and stratified call random(N), systematic calls random() once, residual calls random(N - k).
def _filterpy_draws(method: str, weights: np.ndarray, seed: int) -> np.ndarray:
    count = len(weights)
    np.random.seed(seed)
    if method == "systematic":
        return np.array([np.random.random()])
    if method == "residual":
        taken = int(np.floor(count * weights).sum())
        return np.concatenate(
            [np.random.random(count - taken), np.full(taken, 0.5)]
        )  # padding is unused
    return np.random.random(count)


def _filterpy_indices(method: str, weights: np.ndarray, seed: int) -> np.ndarray:
    np.random.seed(seed)
    return getattr(monte_carlo, f"{method}_resample")(weights.copy())


def _residual_reference(weights: np.ndarray, seed: int) -> np.ndarray:
    """Residual resampling written out in numpy, drawing exactly what filterpy draws.

    filterpy 2.0.0 takes the remainders as ``w - floor(N w)`` instead of ``N w - floor(N w)``, so
    its random part samples the wrong distribution (it never picks a particle that got no copy);
    only its deterministic copies can be compared directly.
    """
    count = len(weights)
    copies = np.floor(count * weights).astype(int)
    fixed = np.repeat(np.arange(count), copies)
    remainder = count * weights - copies
    cumulative = np.cumsum(remainder / remainder.sum())
    cumulative[-1] = 1.0
    np.random.seed(seed)
    return np.concatenate(
        [fixed, np.searchsorted(cumulative, np.random.random(count - len(fixed)), side="right")]
    )


@pytest.mark.parametrize("count", [5, 17, 100])
@pytest.mark.parametrize("method", ["multinomial", "systematic", "stratified"])
def test_matches_filterpy_given_its_draws(method: str, count: int) -> None:
    weights = _random_weights(np.random.default_rng(count), 6, count)
    seeds = [1000 * count + b for b in range(len(weights))]
    uniforms = np.stack([_filterpy_draws(method, w, s) for w, s in zip(weights, seeds)])
    ours = RESAMPLING_METHODS[method](
        torch.from_numpy(weights), uniforms=torch.from_numpy(uniforms)
    )
    expected = np.stack([_filterpy_indices(method, w, s) for w, s in zip(weights, seeds)])
    np.testing.assert_array_equal(ours.numpy(), expected)


@pytest.mark.parametrize("count", [5, 17, 100])
def test_residual_matches_filterpy_copies_and_reference_draws(count: int) -> None:
    weights = _random_weights(np.random.default_rng(count), 6, count)
    seeds = [2000 * count + b for b in range(len(weights))]
    uniforms = np.stack([_filterpy_draws("residual", w, s) for w, s in zip(weights, seeds)])
    ours = residual_indices(torch.from_numpy(weights), uniforms=torch.from_numpy(uniforms)).numpy()
    for row, w, seed in zip(ours, weights, seeds):
        taken = int(np.floor(count * w).sum())
        np.testing.assert_array_equal(row[:taken], _filterpy_indices("residual", w, seed)[:taken])
        np.testing.assert_array_equal(row, _residual_reference(w, seed))


@pytest.mark.parametrize("method", METHODS)
def test_indices_stay_in_range_at_the_top_of_the_unit_interval(method: str) -> None:
    # The weights sum a little under 1 in float32 and the last two particles weigh nothing.
    weights = torch.tensor([[0.1] * 8 + [0.0, 0.0]], dtype=torch.float32)
    below_one = float(np.nextafter(np.float32(1.0), np.float32(0.0)))
    columns = 1 if method == "systematic" else 10
    indices = RESAMPLING_METHODS[method](weights, uniforms=torch.full((1, columns), below_one))
    assert indices.dtype == torch.int64
    assert int(indices.max()) == 7


@pytest.mark.parametrize("method", METHODS)
def test_generator_draws_are_reproducible_and_skip_zero_weights(method: str) -> None:
    weights = torch.tensor(
        [[0.0, 0.5, 0.0, 0.5], [0.25, 0.25, 0.25, 0.25], [0.0, 0.0, 0.0, 3.0]], dtype=torch.float64
    )
    first = RESAMPLING_METHODS[method](weights, generator=_seeded(3))
    second = RESAMPLING_METHODS[method](weights, generator=_seeded(3))
    assert first.shape == (3, 4)
    assert torch.equal(first, second)
    assert bool((weights.gather(1, first) > 0).all())


def _counts(method: str, weights: torch.Tensor, repeats: int, seed: int) -> torch.Tensor:
    """Copy counts [repeats, P]: the same weight row resampled ``repeats`` times in one batch."""
    indices = RESAMPLING_METHODS[method](weights.expand(repeats, -1), generator=_seeded(seed))
    return torch.nn.functional.one_hot(indices, weights.shape[-1]).sum(dim=1)


@pytest.mark.parametrize("method", METHODS)
def test_mean_counts_approach_p_times_w(method: str) -> None:
    count, repeats = 12, 4000
    weights = torch.from_numpy(_random_weights(np.random.default_rng(7), 2, count)[1:])
    pooled = _counts(method, weights, repeats, seed=11).sum(dim=0).double()
    expected = repeats * count * weights[0]
    # Pooled multinomial counts give a chi-square statistic with P - 1 degrees of freedom; the
    # other schemes have less variance, so the same bound is conservative for them.
    statistic = float(((pooled - expected) ** 2 / expected).sum())
    assert statistic < stats.chi2.ppf(0.999, count - 1)


def test_systematic_counts_are_floor_or_ceil() -> None:
    weights = torch.from_numpy(_random_weights(np.random.default_rng(8), 3, 20))
    for row in weights:
        counts = _counts("systematic", row[None], 500, seed=12).double()
        assert bool((counts >= torch.floor(20 * row)).all()) and bool(
            (counts <= torch.ceil(20 * row)).all()
        )


def test_residual_counts_are_at_least_floor() -> None:
    weights = torch.from_numpy(_random_weights(np.random.default_rng(9), 3, 20))
    for row in weights:
        counts = _counts("residual", row[None], 500, seed=13).double()
        assert bool((counts >= torch.floor(20 * row)).all())


def test_stratified_counts_are_within_two_of_p_times_w() -> None:
    weights = torch.from_numpy(_random_weights(np.random.default_rng(10), 3, 20))
    for row in weights:
        counts = _counts("stratified", row[None], 500, seed=14).double()
        assert bool(((counts - 20 * row).abs() < 2).all())


def _log_weights(batch: int, count: int, seed: int, *, scale: float = 1.0) -> torch.Tensor:
    """Normalised float64 log-weights [B, P]; a larger ``scale`` makes them more uneven."""
    return torch.log_softmax(
        scale * torch.randn(batch, count, generator=_seeded(seed), dtype=torch.float64), dim=1
    )


def _particles(log_weights: torch.Tensor, dim: int = 2) -> Particles:
    states = torch.randn(log_weights.shape + (dim,), generator=_seeded(0), dtype=log_weights.dtype)
    return Particles(states, log_weights)


@pytest.mark.parametrize("method", METHODS)
def test_resample_gathers_states_and_resets_weights(method: str) -> None:
    log_weights = _log_weights(3, 9, seed=1)
    particles = _particles(log_weights)
    out = resample(particles, method, generator=_seeded(5))
    indices = RESAMPLING_METHODS[method](particles.weights, generator=_seeded(5))
    assert torch.equal(out.states, particles.states[torch.arange(3)[:, None], indices])
    torch.testing.assert_close(
        out.log_weights, torch.full((3, 9), -math.log(9), dtype=torch.float64)
    )


def test_soft_resample_with_alpha_one_gives_uniform_weights() -> None:
    log_weights = _log_weights(4, 7, seed=2)
    out = soft_resample(_particles(log_weights), 1.0, generator=_seeded(0))
    torch.testing.assert_close(
        out.log_weights, torch.full((4, 7), -math.log(7), dtype=torch.float64)
    )


@pytest.mark.parametrize("alpha", [0.3, 0.8, 1.0])
def test_soft_resample_weights_are_w_over_q_of_the_ancestors(alpha: float) -> None:
    count = 6
    log_weights = _log_weights(5, count, seed=3)
    # States hold their own index, so the output states reveal the ancestors.
    states = torch.arange(count, dtype=torch.float64).expand(5, count)[..., None]
    out = soft_resample(Particles(states, log_weights), alpha, generator=_seeded(4))
    ancestors = out.states[..., 0].long()
    weights = log_weights.exp()
    ratio = (weights / (alpha * weights + (1 - alpha) / count)).gather(1, ancestors)
    torch.testing.assert_close(out.weights, ratio / ratio.sum(dim=1, keepdim=True))


def test_soft_resample_gradient_of_the_weighted_mean() -> None:
    states = torch.randn(2, 5, 3, generator=_seeded(6), dtype=torch.float64)
    logits = torch.randn(2, 5, generator=_seeded(7), dtype=torch.float64, requires_grad=True)

    def weighted_mean(logits: torch.Tensor) -> torch.Tensor:
        # A fresh generator per call draws the same ancestors for every perturbation.
        particles = Particles(states, torch.log_softmax(logits, dim=1))
        return soft_resample(particles, 0.5, generator=_seeded(8)).mean

    assert torch.autograd.gradcheck(weighted_mean, (logits,))


def _soft_resampled_values(
    count: int, repeats: int, alpha: float, scale: float
) -> tuple[float, torch.Tensor, torch.Tensor, torch.Tensor]:
    """One weight row soft-resampled ``repeats`` times: (true mean, q-ratios, weights, values) per draw."""
    log_weights = _log_weights(1, count, seed=9, scale=scale)
    values = torch.linspace(-2.0, 5.0, count, dtype=torch.float64)
    weights = log_weights.exp()[0]
    # States hold their own index, so the output states reveal the ancestors.
    states = torch.arange(count, dtype=torch.float64).expand(repeats, count)[..., None]
    out = soft_resample(
        Particles(states, log_weights.expand(repeats, -1)), alpha, generator=_seeded(10)
    )
    ancestors = out.states[..., 0].long()
    ratio = (weights / (alpha * weights + (1 - alpha) / count))[ancestors]
    return float((weights * values).sum()), ratio, out.weights, values[ancestors]


def _within_standard_errors(estimates: torch.Tensor, truth: float, *, sigmas: float = 4.0) -> bool:
    return abs(float(estimates.mean()) - truth) < sigmas * float(estimates.std()) / math.sqrt(
        len(estimates)
    )


def test_soft_resample_draws_ancestors_from_q() -> None:
    # With the unnormalised ratios w/q the estimate is exactly unbiased, however few particles,
    # provided the ancestors really are drawn from q.
    truth, ratio, _, values = _soft_resampled_values(count=8, repeats=20000, alpha=0.4, scale=3.0)
    assert _within_standard_errors((ratio * values).mean(dim=1), truth)


def test_soft_resampled_weighted_mean_is_unbiased_in_expectation() -> None:
    # Renormalising the weights leaves an O(1/P) bias, negligible here against the sampling error.
    truth, _, weights, values = _soft_resampled_values(
        count=400, repeats=2000, alpha=0.4, scale=1.0
    )
    assert _within_standard_errors((weights * values).sum(dim=1), truth)


@pytest.mark.parametrize(
    ("weights", "message"),
    [
        (torch.ones(4), "weights: expected 2 dimensions"),
        (torch.tensor([[0.5, -0.1, 0.6]]), "weights: expected non-negative values"),
        (torch.tensor([[0.5, float("nan"), 0.5]]), "weights: expected finite values"),
        (
            torch.tensor([[0.5, 0.5], [0.0, 0.0]]),
            "weights: expected every row to have a positive sum",
        ),
        (torch.tensor([[1, 2]]), "weights: expected a floating-point tensor"),
    ],
)
@pytest.mark.parametrize("method", METHODS)
def test_bad_weights_are_rejected(method: str, weights: torch.Tensor, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        RESAMPLING_METHODS[method](weights)


def test_bad_uniforms_are_rejected() -> None:
    weights = torch.full((2, 4), 0.25)
    with pytest.raises(ValueError, match=r"uniforms: expected shape \[2, 1\]"):
        systematic_indices(weights, uniforms=torch.rand(2, 4))
    with pytest.raises(ValueError, match=r"uniforms: expected values in \[0, 1\), got 1.0"):
        stratified_indices(weights, uniforms=torch.ones(2, 4))
    with pytest.raises(ValueError, match="uniforms: expected dtype torch.float32"):
        multinomial_indices(weights, uniforms=torch.rand(2, 4, dtype=torch.float64))


def test_bad_method_and_alpha_are_rejected() -> None:
    particles = _particles(torch.full((1, 4), -math.log(4)))
    with pytest.raises(ValueError, match="method: expected one of 'multinomial'.*got 'gumbel'"):
        resample(particles, "gumbel")
    for alpha in (0.0, 1.5, float("nan"), True):
        with pytest.raises(ValueError, match=r"alpha: expected a number in \(0, 1\]"):
            soft_resample(particles, alpha)
