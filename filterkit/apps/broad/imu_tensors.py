"""Small tensor helpers the IMU models share: identities, scalar covariances, the padded
rotation block of a Jacobian and noise parameters held by their logarithm."""

from __future__ import annotations

import torch
from torch import Tensor, nn


def eye_like(n: int, like: Tensor) -> Tensor:
    """The n x n identity in ``like``'s dtype and device."""
    return torch.eye(n, dtype=like.dtype, device=like.device)


def _row_column(value: Tensor) -> Tensor:
    """A scalar [] as is, per-row values [N] as a column [N, 1] (to scale rows [N, k])."""
    return value if value.dim() == 0 else value.unsqueeze(-1)


def _scalar_cov(var: Tensor, n: int, like: Tensor) -> Tensor:
    """``var`` ([] or [N]) times the identity: [1, n, n] or [N, n, n]."""
    eye = eye_like(n, like)
    if var.dim() == 0:
        return (var * eye).unsqueeze(0)
    return var[:, None, None] * eye


def _rotation_block(jac: Tensor, error_dim: int) -> Tensor:
    """An observation's Jacobian [N, 3, 3] on the rotation error, padded with the zero bias block: [N, 3, d]."""
    return torch.nn.functional.pad(jac, (0, error_dim - 3))


def _log_param(
    module: nn.Module, name: str, value, learnable: bool, like: torch.dtype = torch.float64
) -> None:
    tensor = torch.as_tensor(value, dtype=like).clone()
    if (tensor <= 0).any():
        raise ValueError(f"{name}: expected positive values, got {value!r}")
    log = tensor.log()
    if learnable:
        module.register_parameter(f"log_{name}", nn.Parameter(log))
    else:
        module.register_buffer(f"log_{name}", log)
