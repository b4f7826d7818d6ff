"""The ensemble Kalman update with perturbed observations (EnKF)."""

from __future__ import annotations

import torch
from torch import Tensor

from .._checks import check_positive_int
from ..beliefs import Ensemble, Gaussian, symmetrize
from ..models.base import MeasurementModel
from ..prediction import SamplePrediction
from ..rowwise import apply_rowwise
from .base import UpdateOutput, UpdateRule, gain_and_log_density, measurement_noise


class EnsembleKalmanUpdate(UpdateRule):
    """EnKF gain from sample covariances; each member is updated towards its own perturbed observation.

    ``K = P_xz (P_zz + R)^-1`` with ``P_xz = A (HA)^T / (E-1)``, ``P_zz = HA (HA)^T / (E-1)``, and
    member i moves by ``K (y + e_i - h(x_i))``, ``e_i ~ N(0, R)``.
    """

    belief_type = Ensemble

    def __init__(self, *, ensemble_size: int = 100) -> None:
        super().__init__()
        self.ensemble_size = check_positive_int("ensemble_size", ensemble_size)
        if ensemble_size < 2:
            raise ValueError(f"ensemble_size: expected at least 2 members, got {ensemble_size}")

    def default_prediction(self) -> SamplePrediction:
        """Ensembles are predicted member by member: :class:`~filterkit.SamplePrediction`."""
        return SamplePrediction()

    def initial_belief(self, initial: Gaussian, *, generator=None) -> Ensemble:
        """An ensemble of ``ensemble_size`` draws [B, E, D] from ``initial``."""
        return initial.to_ensemble(self.ensemble_size, generator=generator)

    def update_one(
        self,
        prior: Ensemble,
        observation: Tensor,
        sensor: MeasurementModel,
        *,
        generator=None,
        noise: Tensor | None = None,
        modality: str = "",
    ) -> UpdateOutput:
        """Perturbed-observation EnKF update of every member [B, E, D] with ``observation`` [B, Dz].

        The gain comes from the ensemble's cross-covariances; the log-likelihood [B] is that of the
        innovation under the ensemble's innovation covariance; diagnostics ``innovation`` [B, Dz],
        ``innovation_covariance`` [B, Dz, Dz] and ``gain`` [B, D, Dz].
        """
        members = prior.members
        count = prior.size
        projected = apply_rowwise(sensor, members, with_action=False)  # [B, E, Dz]
        noise = measurement_noise(sensor, prior.mean, noise)
        dx = members - members.mean(1, keepdim=True)
        predicted = projected.mean(1)
        dz = projected - predicted.unsqueeze(1)
        innovation_cov = symmetrize(dz.mT @ dz / (count - 1) + noise)
        residual = observation - predicted
        gain, log_density = gain_and_log_density(dx.mT @ dz / (count - 1), innovation_cov, residual)
        chol = torch.linalg.cholesky(noise)
        perturbation = torch.randn(
            projected.shape, dtype=members.dtype, device=members.device, generator=generator
        )
        perturbed = observation.unsqueeze(1) + perturbation @ chol.mT
        updated = members + (perturbed - projected) @ gain.mT
        return UpdateOutput(
            Ensemble(updated),
            log_density,
            {"innovation": residual, "innovation_covariance": innovation_cov, "gain": gain},
        )
