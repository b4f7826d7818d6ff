"""Sinusoidal position tables (Vaswani et al. 2017), used over time steps and over latent indices."""

from __future__ import annotations

import math

import torch
from torch import Tensor

from ._checks import check_positive_int


def sinusoidal_table(
    positions: int, dim: int, *, dtype: torch.dtype | None = None, device=None
) -> Tensor:
    """Table [positions, dim]: even columns ``sin(p / 10000^(2k/dim))``, odd columns the cosines.

    An odd ``dim`` keeps the sine of the last frequency only.
    """
    check_positive_int("positions", positions)
    check_positive_int("dim", dim)
    pos = torch.arange(positions, dtype=torch.float64).unsqueeze(1)
    pairs = (dim + 1) // 2
    freq = torch.exp(-math.log(10000.0) * torch.arange(pairs, dtype=torch.float64) * 2.0 / dim)
    angles = pos * freq
    table = torch.stack([angles.sin(), angles.cos()], dim=-1).reshape(positions, 2 * pairs)[:, :dim]
    return table.to(dtype=dtype or torch.get_default_dtype(), device=device)
