"""Gaussian log densities of residuals (innovations, particles' residuals) and the Kalman gain
that shares one inverse of the innovation covariance with its log density."""

from __future__ import annotations

import math

import torch
from torch import Tensor

from ..linalg import spd_inverse_logdet


def log_density_from_inverse(residual: Tensor, inverse: Tensor, log_det: Tensor) -> Tensor:
    """log N(residual; 0, S) given ``S^-1`` [..., Dz, Dz] and ``log det S`` [...]; batch axes broadcast."""
    # einsum contracts without materialising the broadcast (many residuals per inverse: particles,
    # or every step of a batch against one shared S), several times faster than batched matmuls.
    maha = torch.einsum("...i,...ij,...j->...", residual, inverse, residual)
    return -0.5 * (maha + log_det + residual.shape[-1] * math.log(2.0 * math.pi))


def gaussian_log_density(residual: Tensor, covariance: Tensor) -> Tensor:
    """log N(residual; 0, covariance) for ``residual`` [..., Dz] and ``covariance`` [..., Dz, Dz].

    Batch axes broadcast (one covariance can serve many residuals, e.g. particles); returns [...].
    """
    inverse, log_det = spd_inverse_logdet(covariance)
    return log_density_from_inverse(residual, inverse, log_det)


def shared_log_density(residuals: Tensor, covariance: Tensor) -> Tensor:
    """log N(r_k; 0, S) [B, K] for K residuals [B, K, Dz] per covariance S [B, Dz, Dz] (particles).

    Beyond 3x3 the residuals are whitened by one triangular solve per batch element against the
    Cholesky factor of S, K right-hand sides at once, instead of forming S^-1 and contracting it
    with every residual: with their backward passes, that inverse and contraction were the
    costliest part of a particle filter's reweighting by a 30-d Gaussian in training. Up to 3x3,
    the closed forms of :func:`gaussian_log_density`.
    """
    if covariance.shape[-1] <= 3:
        return gaussian_log_density(residuals, covariance.unsqueeze(1))
    factor = torch.linalg.cholesky(covariance)
    whitened = torch.linalg.solve_triangular(factor, residuals.mT, upper=False)  # [B, Dz, K]
    log_det = 2.0 * torch.log(torch.diagonal(factor, dim1=-2, dim2=-1)).sum(-1)
    maha = whitened.square().sum(-2)
    return -0.5 * (maha + log_det.unsqueeze(-1) + residuals.shape[-1] * math.log(2.0 * math.pi))


def gain_and_log_density(
    cross: Tensor, innovation_cov: Tensor, residual: Tensor
) -> tuple[Tensor, Tensor]:
    """Gain ``K = P_xz S^-1`` [B, D, Dz] and log N(residual; 0, S) [B], from one inverse of S."""
    inverse, log_det = spd_inverse_logdet(innovation_cov)
    return cross @ inverse, log_density_from_inverse(residual, inverse, log_det)
