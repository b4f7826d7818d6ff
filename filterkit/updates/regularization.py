"""Regularisation of a resampled particle set (the regularised particle filter).

Resampling copies the heavy particles and drops the others; when the weights are degenerate
(few ancestors carry the mass) the copies coincide, the cloud has a handful of distinct points,
its covariance is singular and a small process noise re-inflates it only slowly. The regularised
particle filter (Musso, Oudjane and Le Gland, 2001) moves every resampled particle by a draw from
a Gaussian kernel, ``x_i <- x_i + h L eps_i`` with ``eps_i ~ N(0, I)``, where ``L L^T`` is the
weighted empirical covariance of the particles before resampling and ``h`` the bandwidth that is
optimal (mean integrated squared error) for a Gaussian density::

    h = A(D) * P^(-1 / (D + 4)),    A(D) = (4 / (D + 2))^(1 / (D + 4)).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from ..beliefs import Particles


def optimal_bandwidth(num_particles: int, dim: int) -> float:
    """The Gaussian-kernel bandwidth ``h = A(D) P^(-1/(D+4))`` for ``P`` particles in ``D`` dimensions."""
    if num_particles < 1 or dim < 1:
        raise ValueError(
            f"num_particles, dim: expected positive integers, got {num_particles!r}, {dim!r}"
        )
    exponent = 1.0 / (dim + 4)
    return (4.0 / (dim + 2)) ** exponent * num_particles ** (-exponent)


def kernel_factor(particles: Particles) -> Tensor:
    """A Cholesky factor L [B, D, D] of the kernel covariance of ``particles`` [B, P, D].

    The kernel covariance is the weighted covariance ``C_w``, shrunk towards the unweighted one
    ``C_u`` by ``1 / ESS``: ``(1 - 1/ESS) C_w + (1/ESS) C_u``. With ``ESS`` effective samples the
    weighted estimate rests on about that many points; at ``ESS`` near 1 it is singular (the
    weight sits on one or two particles) and a kernel shaped by it alone would leave the copies
    coincident, while the unweighted spread of the set (the predicted cloud) is a scale that
    cannot have collapsed. A ridge of ``sqrt(eps) * trace / D`` keeps the factorisation defined.
    """
    weighted = particles.covariance
    centred = particles.states - particles.states.mean(dim=1, keepdim=True)
    unweighted = centred.mT @ centred / particles.size
    share = (1.0 / particles.effective_sample_size).clamp(max=1.0)[:, None, None]
    cov = (1.0 - share) * weighted + share * unweighted
    dim = particles.dim
    scale = cov.diagonal(dim1=-2, dim2=-1).sum(-1).clamp_min(0.0) / dim  # [B]
    ridge = math.sqrt(torch.finfo(cov.dtype).eps) * scale
    eye = torch.eye(dim, dtype=cov.dtype, device=cov.device)
    factor, _ = torch.linalg.cholesky_ex(cov + ridge[:, None, None] * eye)
    # A row whose factorisation failed (NaN weights, reported after the run by the sequence call,
    # or a set with no spread at all) gets no jitter rather than NaN states.
    return torch.nan_to_num(factor, nan=0.0, posinf=0.0, neginf=0.0)


def regularize(
    before: Particles,
    resampled: Particles,
    *,
    bandwidth: float,
    generator: torch.Generator | None = None,
) -> Particles:
    """Jitter the ``resampled`` states [B, P, D] with the Gaussian kernel ``h L eps``.

    ``L`` comes from :func:`kernel_factor` of ``before`` (the weighted set that was resampled),
    ``h`` is ``bandwidth``; the log-weights of ``resampled`` are kept.
    """
    factor = kernel_factor(before)
    noise = torch.randn(
        resampled.states.shape,
        generator=generator,
        dtype=resampled.states.dtype,
        device=resampled.states.device,
    )
    return Particles(resampled.states + bandwidth * noise @ factor.mT, resampled.log_weights)


def unique_ancestors(indices: Tensor) -> Tensor:
    """The number of distinct entries [B] (int64) of ancestor ``indices`` [B, P] (values in [0, P)).

    One scatter per batch, no sort and no host synchronisation.
    """
    hits = torch.zeros(indices.shape, dtype=torch.bool, device=indices.device)
    return hits.scatter_(1, indices, True).sum(dim=1)
