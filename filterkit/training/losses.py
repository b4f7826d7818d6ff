"""Losses that learned filters compose in their ``training_loss``."""

from __future__ import annotations

import math

import torch
from torch import Tensor

__all__ = ["gaussian_nll_loss", "mse_loss"]


def _check_pair(mean: Tensor, truth: Tensor) -> None:
    if mean.shape != truth.shape:
        raise ValueError(
            f"truth: expected the shape of mean {list(mean.shape)}, got {list(truth.shape)}"
        )
    if mean.dim() < 1:
        raise ValueError("mean: expected [..., D], got a scalar")


def mse_loss(mean: Tensor, truth: Tensor) -> Tensor:
    """Mean squared error over every element of ``mean`` [..., D] against ``truth`` [..., D]."""
    _check_pair(mean, truth)
    return (mean - truth).square().mean()


def gaussian_nll_loss(mean: Tensor, covariance: Tensor, truth: Tensor) -> Tensor:
    """Negative log density of ``truth`` under N(mean, covariance), averaged over the leading axes.

    ``mean`` [..., D], ``covariance`` [..., D, D] (full, symmetric positive definite), ``truth``
    [..., D]. Returns ``mean(0.5 * (r^T S^-1 r + log det S + D log 2 pi))`` with ``r = truth - mean``.
    The Cholesky factor gives both terms without forming an inverse, which stays accurate and
    differentiable for the ill-conditioned covariances a filter produces early in training.
    """
    _check_pair(mean, truth)
    dim = mean.shape[-1]
    if covariance.shape != mean.shape + (dim,):
        raise ValueError(
            f"covariance: expected shape {list(mean.shape) + [dim]} (mean's [..., D] plus D), "
            f"got {list(covariance.shape)}"
        )
    factor, info = torch.linalg.cholesky_ex(covariance)
    if bool((info != 0).any()):
        bad = int((info != 0).sum())
        raise ValueError(f"covariance: expected positive-definite matrices, got {bad} that are not")
    residual = (truth - mean).unsqueeze(-1)
    whitened = torch.linalg.solve_triangular(factor, residual, upper=False).squeeze(-1)
    mahalanobis = whitened.square().sum(-1)
    log_det = 2.0 * torch.diagonal(factor, dim1=-2, dim2=-1).log().sum(-1)
    return 0.5 * (mahalanobis + log_det + dim * math.log(2.0 * math.pi)).mean()
