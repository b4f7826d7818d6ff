"""The Kalman update in Joseph form, linearising the measurement at the prior mean (KF and EKF)."""

from __future__ import annotations

import torch
from torch import Tensor

from ..beliefs import Gaussian, symmetrize
from ..models.base import MeasurementModel
from ..prediction import LinearizedPrediction
from .base import UpdateOutput, UpdateRule, gain_and_log_density, measurement_noise


def joseph_update(
    prior: Gaussian, residual: Tensor, jac: Tensor, noise: Tensor
) -> tuple[Gaussian, Tensor, Tensor, Tensor]:
    """One Joseph-form update given residual [B, Dz], H [B, Dz, D] and R [B, Dz, Dz].

    Returns the posterior, the gain K [B, D, Dz], the innovation covariance S [B, Dz, Dz] and the
    log-density of the residual under S [B]. The
    Joseph form ``(I - K H) P (I - K H)^T + K R K^T`` stays positive definite under round-off,
    unlike ``P - K S K^T``.
    """
    p_ht = prior.covariance @ jac.mT
    innovation_cov = symmetrize(jac @ p_ht + noise)
    gain, log_density = gain_and_log_density(p_ht, innovation_cov, residual)
    mean = prior.mean + (gain @ residual.unsqueeze(-1)).squeeze(-1)
    eye = torch.eye(prior.dim, dtype=jac.dtype, device=jac.device)
    i_kh = eye - gain @ jac
    cov = i_kh @ prior.covariance @ i_kh.mT + gain @ noise @ gain.mT
    return Gaussian(mean, symmetrize(cov)), gain, innovation_cov, log_density


class KalmanUpdate(UpdateRule):
    """Analytic Kalman gain; with nonlinear sensors, the EKF update (Jacobian at the prior mean)."""

    def default_prediction(self) -> LinearizedPrediction:
        return LinearizedPrediction()

    def update_one(
        self, prior: Gaussian, observation: Tensor, sensor: MeasurementModel, *, generator=None, noise: Tensor | None = None, modality: str = ""
    ) -> UpdateOutput:
        predicted, jac = sensor.linearize(prior.mean)
        noise = measurement_noise(sensor, prior.mean, noise)
        residual = observation - predicted
        posterior, gain, innovation_cov, log_density = joseph_update(prior, residual, jac, noise)
        return UpdateOutput(
            posterior,
            log_density,
            {"innovation": residual, "innovation_covariance": innovation_cov, "gain": gain},
        )
