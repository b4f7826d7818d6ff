"""Small batched linear algebra for filters: inverses and log-determinants of SPD matrices.

Innovation covariances are tiny (often 1x1 to 3x3) but come in batches of thousands, where
LAPACK's per-matrix overhead dominates. Closed forms handle those sizes in a few elementwise
kernels; larger matrices go through a Cholesky factorisation.
"""

from __future__ import annotations

import torch
from torch import Tensor


def _closed_form(m: Tensor) -> tuple[Tensor, Tensor]:
    n = m.shape[-1]
    if n == 1:
        det = m[..., 0, 0]
        return (1.0 / m), torch.log(det)
    if n == 2:
        a, b, c, d = m[..., 0, 0], m[..., 0, 1], m[..., 1, 0], m[..., 1, 1]
        det = a * d - b * c
        adj = torch.stack([torch.stack([d, -b], -1), torch.stack([-c, a], -1)], -2)
        return adj / det[..., None, None], torch.log(det)
    # 3x3: the adjugate from cross products of the columns.
    c0, c1, c2 = m[..., :, 0], m[..., :, 1], m[..., :, 2]
    r0, r1, r2 = torch.linalg.cross(c1, c2), torch.linalg.cross(c2, c0), torch.linalg.cross(c0, c1)
    det = (c0 * r0).sum(-1)
    adj = torch.stack([r0, r1, r2], -2)
    return adj / det[..., None, None], torch.log(det)


def spd_inverse_logdet(matrix: Tensor) -> tuple[Tensor, Tensor]:
    """Inverse [..., n, n] and log-determinant [...] of symmetric positive-definite ``matrix``.

    Closed forms up to 3x3 (a non-positive determinant gives NaN, never a silent wrong value),
    Cholesky beyond. The inverse is symmetrised.
    """
    if matrix.shape[-1] <= 3:
        inverse, log_det = _closed_form(matrix)
    else:
        chol = torch.linalg.cholesky(matrix)
        eye = torch.eye(matrix.shape[-1], dtype=matrix.dtype, device=matrix.device)
        chol_inv = torch.linalg.solve_triangular(chol, eye, upper=False)
        inverse = chol_inv.mT @ chol_inv
        log_det = 2.0 * torch.log(torch.diagonal(chol, dim1=-2, dim2=-1)).sum(-1)
    return 0.5 * (inverse + inverse.mT), log_det


def covariance_work_dtype(requested: torch.dtype | None, like: Tensor) -> torch.dtype:
    """The precision a Gaussian rule keeps its covariance in, for data like ``like``.

    ``requested`` None (the rules' default) gives float64 for less precise floating-point data
    on devices with float64 arithmetic (not MPS), else the data's dtype: a float32 covariance
    with a condition number beyond 1/eps (8e6) loses positive definiteness to round-off, a
    float64 one only beyond ~1e15. A given dtype is used unless it is less precise than the data.
    """
    data = like.dtype
    if requested is None:
        if like.device.type == "mps":
            return data
        requested = torch.float64
    if torch.finfo(requested).eps > torch.finfo(data).eps:
        return data
    return requested
