"""Batched resampling of particle ancestor indices, batch first.

Every ``*_indices`` function maps weights [B, P] (non-negative and finite, each row with a positive
sum; rows need not be normalised) to ancestor indices [B, P] (int64, each in ``[0, P)``). The
random numbers come from ``generator`` or, when given, from ``uniforms`` (values in ``[0, 1)``, the
dtype and device of the weights), which lets a caller reproduce another implementation's draws:

=============  ==============  ===========================================================
method         uniforms        how they are used
=============  ==============  ===========================================================
multinomial    [B, P]          one independent position per output slot
systematic     [B, 1]          one offset per row, shared by its ``P`` evenly spaced strata
stratified     [B, P]          one position inside each of the ``P`` strata
residual       [B, P]          row ``b`` uses its first ``P - k_b`` entries, in order, for the
                               multinomial draws of the remainder, where ``k_b = sum floor(P w)``
                               slots are filled deterministically; the other entries are ignored
=============  ==============  ===========================================================

A position ``u`` selects the first particle whose cumulative weight strictly exceeds ``u``, so a
particle of zero weight is never chosen.

:func:`resample` and :func:`soft_resample` act on :class:`~filterkit.beliefs.Particles` inside the
filtering loop, so they trust the belief (validated where it was built) and do not synchronise
with the host to check it.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from numbers import Real

import torch
from torch import Tensor

from .._checks import (
    check_choice,
    check_finite,
    check_floating,
    check_same_dtype_device,
    check_tensor,
)
from ..beliefs import Particles


def _search(cumulative: Tensor, positions: Tensor) -> Tensor:
    # right=True: the first index whose cumulative weight is strictly above the position, which
    # skips the flat steps that zero-weight particles leave in the cumulative sum.
    return torch.searchsorted(cumulative, positions, right=True)


def _cumulative(weights: Tensor) -> Tensor:
    """Cumulative sums [B, P] of normalised weights, guarded against round-off.

    The total can fall just short of 1 while a position rounds up to it; making every entry that
    reaches the total infinite sends such positions to the last particle of positive weight
    instead of past the end (index ``P``).
    """
    cumulative = weights.cumsum(dim=-1)
    return cumulative.masked_fill(cumulative >= cumulative[..., -1:], math.inf)


def _multinomial(weights: Tensor, uniforms: Tensor) -> Tensor:
    return _search(_cumulative(weights), uniforms)


def _stratified(weights: Tensor, uniforms: Tensor) -> Tensor:
    """Positions ``(k + u_k) / P`` for ``k = 0..P-1``; a [B, 1] ``uniforms`` shares one offset (systematic)."""
    count = weights.shape[-1]
    offsets = torch.arange(count, dtype=uniforms.dtype, device=uniforms.device)
    return _search(_cumulative(weights), (uniforms + offsets) / count)


def _residual(weights: Tensor, uniforms: Tensor) -> Tensor:
    batch, count = weights.shape
    scaled = weights * count
    copies = scaled.floor()
    slots = torch.arange(count, device=weights.device).repeat(batch, 1)
    # Deterministic part: slot j holds the particle whose running copy count first exceeds j,
    # which lays out floor(P w_i) copies of each particle in index order.
    copy_ends = copies.long().cumsum(dim=-1)
    fixed = _search(copy_ends, slots)
    taken = copy_ends[:, -1:]
    # Random part: multinomial draws from the fractional remainders fill the other slots. A row
    # with nothing left over has all-zero remainders; the clamp keeps it finite and unused.
    remainder = scaled - copies
    remainder = remainder / remainder.sum(dim=-1, keepdim=True).clamp_min(
        torch.finfo(weights.dtype).tiny
    )
    drawn = _search(_cumulative(remainder), uniforms)
    tail = drawn.gather(-1, (slots - taken).clamp_min(0))
    return torch.where(slots < taken, fixed, tail)


_KERNELS: dict[str, Callable[[Tensor, Tensor], Tensor]] = {
    "multinomial": _multinomial,
    "systematic": _stratified,  # the same strata with one shared offset: uniforms [B, 1]
    "stratified": _stratified,
    "residual": _residual,
}


def _check_weights(weights: object) -> Tensor:
    weights = check_tensor("weights", weights, ("B", "P"))
    check_floating("weights", weights)
    check_finite("weights", weights)
    if bool((weights < 0).any()):
        raise ValueError(
            f"weights: expected non-negative values, got minimum {weights.min().item():.3g}"
        )
    empty = weights.sum(dim=-1) <= 0
    if bool(empty.any()):
        row = int(empty.nonzero()[0, 0])
        raise ValueError(
            f"weights: expected every row to have a positive sum, got an all-zero row at batch index {row}"
        )
    return weights


def _check_uniforms(uniforms: object, shape: tuple[int, int], weights: Tensor) -> Tensor:
    uniforms = check_tensor("uniforms", uniforms, shape)
    check_same_dtype_device("uniforms", uniforms, weights, "weights")
    outside = (uniforms < 0) | (uniforms >= 1) | uniforms.isnan()
    if bool(outside.any()):
        index = tuple(int(i) for i in outside.nonzero()[0])
        raise ValueError(
            f"uniforms: expected values in [0, 1), got {uniforms[index].item()!r} at index {index}"
        )
    return uniforms


def _indices(
    method: str,
    weights: Tensor,
    generator: torch.Generator | None,
    uniforms: Tensor | None,
    *,
    checked: bool,
) -> Tensor:
    """Normalise the weights, draw or check the uniforms, run the method's kernel."""
    batch, count = weights.shape[0], weights.shape[-1]
    shape = (batch, 1) if method == "systematic" else (batch, count)
    if uniforms is None:
        uniforms = torch.rand(
            shape, generator=generator, dtype=weights.dtype, device=weights.device
        )
    elif checked:
        uniforms = _check_uniforms(uniforms, shape, weights)
    indices = _KERNELS[method](weights / weights.sum(dim=-1, keepdim=True), uniforms)
    # NaN or inf weights (a non-finite likelihood inside a filter) would send positions past the
    # end (index P) and fail in the gather with an index error; the clamp keeps the gather in
    # bounds and the sequence call reports the non-finite weights by step, sequence and modality.
    return indices if checked else indices.clamp_max(count - 1)


def multinomial_indices(
    weights: Tensor, *, generator: torch.Generator | None = None, uniforms: Tensor | None = None
) -> Tensor:
    """Independent draws from the weights: ancestor indices [B, P] from weights [B, P].

    Consumes ``uniforms`` [B, P], one per output slot. Has the largest resampling variance.
    """
    return _indices("multinomial", _check_weights(weights), generator, uniforms, checked=True)


def systematic_indices(
    weights: Tensor, *, generator: torch.Generator | None = None, uniforms: Tensor | None = None
) -> Tensor:
    """Systematic resampling: ancestor indices [B, P] from weights [B, P].

    Consumes ``uniforms`` [B, 1]: a single offset per row places the positions ``(k + u) / P``,
    so particle ``i`` is copied ``floor(P w_i)`` or ``ceil(P w_i)`` times.
    """
    return _indices("systematic", _check_weights(weights), generator, uniforms, checked=True)


def stratified_indices(
    weights: Tensor, *, generator: torch.Generator | None = None, uniforms: Tensor | None = None
) -> Tensor:
    """Stratified resampling: ancestor indices [B, P] from weights [B, P].

    Consumes ``uniforms`` [B, P]: position ``(k + u_k) / P`` is drawn independently inside the
    ``k``-th of ``P`` equal strata, so copy counts differ from ``P w_i`` by less than 2.
    """
    return _indices("stratified", _check_weights(weights), generator, uniforms, checked=True)


def residual_indices(
    weights: Tensor, *, generator: torch.Generator | None = None, uniforms: Tensor | None = None
) -> Tensor:
    """Residual resampling: ancestor indices [B, P] from weights [B, P].

    The first ``k_b = sum_i floor(P w_i)`` slots of row ``b`` hold ``floor(P w_i)`` copies of each
    particle in index order; the remaining ``P - k_b`` are multinomial draws from the fractional
    parts ``P w_i - floor(P w_i)``. Consumes ``uniforms`` [B, P], of which row ``b`` uses its first
    ``P - k_b`` entries in order.
    """
    return _indices("residual", _check_weights(weights), generator, uniforms, checked=True)


RESAMPLING_METHODS: dict[str, Callable[..., Tensor]] = {
    "multinomial": multinomial_indices,
    "systematic": systematic_indices,
    "stratified": stratified_indices,
    "residual": residual_indices,
}


def _gather_states(states: Tensor, indices: Tensor) -> Tensor:
    """``states`` [B, P, D] picked by ``indices`` [B, P]; differentiable w.r.t. the states."""
    return states.gather(1, indices.unsqueeze(-1).expand(-1, -1, states.shape[-1]))


def resample(
    particles: Particles, method: str, *, generator: torch.Generator | None = None
) -> Particles:
    """Resample every batch element with ``method`` (a key of :data:`RESAMPLING_METHODS`).

    Returns particles with the selected states [B, P, D] and uniform log-weights ``-log P``.
    """
    check_choice("method", method, tuple(RESAMPLING_METHODS))
    return resample_with_ancestors(particles, method, generator=generator)[0]


def resample_with_ancestors(
    particles: Particles, method: str, *, generator: torch.Generator | None = None
) -> tuple[Particles, Tensor]:
    """:func:`resample`, also returning the ancestor indices [B, P] (``method`` is trusted)."""
    indices = _indices(method, particles.weights, generator, None, checked=False)
    log_weights = torch.full_like(particles.log_weights, -math.log(particles.size))
    return Particles(_gather_states(particles.states, indices), log_weights), indices


def soft_resample(
    particles: Particles,
    alpha: float,
    *,
    generator: torch.Generator | None = None,
    method: str = "multinomial",
) -> Particles:
    """Soft resampling (Karkus et al., 2018), differentiable w.r.t. the log-weights.

    Ancestors are drawn with ``method`` from the mixture ``q = alpha w + (1 - alpha) / P``; the
    new weight of a particle drawn from ``i`` is ``w_i / q_i``, renormalised per row, which keeps
    the weighted particle set an importance sample of the old belief. ``alpha = 1`` is ordinary
    resampling (uniform weights, no gradient to the weights); smaller ``alpha`` passes more
    gradient at the cost of less even weights. ``alpha`` must lie in (0, 1].
    """
    if isinstance(alpha, bool) or not isinstance(alpha, Real) or not 0.0 < alpha <= 1.0:
        raise ValueError(f"alpha: expected a number in (0, 1], got {alpha!r}")
    check_choice("method", method, tuple(RESAMPLING_METHODS))
    return soft_resample_with_ancestors(particles, alpha, generator=generator, method=method)[0]


def soft_resample_with_ancestors(
    particles: Particles,
    alpha: float,
    *,
    generator: torch.Generator | None = None,
    method: str = "multinomial",
) -> tuple[Particles, Tensor]:
    """:func:`soft_resample`, also returning the ancestor indices [B, P] (arguments are trusted)."""
    log_w = particles.log_weights
    if alpha == 1.0:
        log_q = log_w  # log(1 - alpha) would be -inf; the mixture is the weights themselves
    else:
        uniform_part = torch.full_like(log_w, math.log1p(-alpha) - math.log(particles.size))
        log_q = torch.logaddexp(log_w + math.log(alpha), uniform_part)
    # Which ancestors are drawn carries no gradient; the gradient flows through w_i / q_i.
    indices = _indices(method, log_q.detach().exp(), generator, None, checked=False)
    log_ratio = (log_w - log_q).gather(1, indices)
    log_ratio = log_ratio - torch.logsumexp(log_ratio, dim=1, keepdim=True)
    return Particles(_gather_states(particles.states, indices), log_ratio), indices
