"""Merwe's scaled sigma points, batched, parameterised exactly as filterpy's ``MerweScaledSigmaPoints``."""

from __future__ import annotations

import torch
from torch import Tensor

from ._checks import check_positive_int


class MerweScaledSigmaPoints:
    """2n+1 sigma points with parameters ``alpha``, ``beta``, ``kappa``.

    ``lambda = alpha^2 (n + kappa) - n``; points are ``x``, ``x + L[:, k]`` and ``x - L[:, k]`` for the
    columns of the lower Cholesky factor L of ``(n + lambda) P`` -- the same points, in the same order,
    as filterpy's (which takes the rows of the upper factor).
    """

    def __init__(
        self, dim: int, *, alpha: float = 1.0, beta: float = 2.0, kappa: float = 0.0
    ) -> None:
        self.dim = check_positive_int("dim", dim)
        if not alpha > 0:
            raise ValueError(f"alpha: expected a positive number, got {alpha!r}")
        if dim + kappa <= 0:
            raise ValueError(f"kappa: expected dim + kappa > 0, got dim={dim}, kappa={kappa}")
        self.alpha, self.beta, self.kappa = float(alpha), float(beta), float(kappa)
        self.lambda_ = self.alpha**2 * (dim + self.kappa) - dim
        c = 0.5 / (dim + self.lambda_)
        wm = torch.full((2 * dim + 1,), c, dtype=torch.float64)
        wc = wm.clone()
        wm[0] = self.lambda_ / (dim + self.lambda_)
        wc[0] = wm[0] + (1.0 - self.alpha**2 + self.beta)
        self._wm, self._wc = wm, wc

    @property
    def num_points(self) -> int:
        """2D + 1."""
        return 2 * self.dim + 1

    def weights(self, like: Tensor) -> tuple[Tensor, Tensor]:
        """Mean and covariance weights [2n+1] in the dtype and device of ``like``."""
        return self._wm.to(like), self._wc.to(like)

    def points(self, mean: Tensor, covariance: Tensor) -> Tensor:
        """Sigma points [B, 2n+1, D] of ``mean`` [B, D], ``covariance`` [B, D, D]."""
        if mean.shape[-1] != self.dim:
            raise ValueError(
                f"mean: expected state dimension {self.dim}, got shape {list(mean.shape)}"
            )
        offsets = torch.linalg.cholesky(
            (self.dim + self.lambda_) * covariance
        ).mT  # rows = columns of L
        centre = mean.unsqueeze(1)
        return torch.cat([centre, centre + offsets, centre - offsets], dim=1)

    def transform(
        self, points: Tensor, *, noise: Tensor | None = None
    ) -> tuple[Tensor, Tensor, Tensor]:
        """Unscented transform of propagated points [B, S, Do].

        Returns ``(mean [B, Do], covariance [B, Do, Do] (+ noise), deviations [B, S, Do])``.
        """
        wm, wc = self.weights(points)
        mean = wm @ points  # [S] @ [B, S, Do] -> [B, Do]
        deviations = points - mean.unsqueeze(1)
        covariance = (deviations * wc[:, None]).mT @ deviations
        if noise is not None:
            covariance = covariance + noise
        return mean, covariance, deviations
