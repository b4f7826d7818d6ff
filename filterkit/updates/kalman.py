"""The Kalman update in Joseph form, linearising the measurement at the prior mean (KF and EKF)."""

from __future__ import annotations

import torch
from torch import Tensor

from ..beliefs import Gaussian, symmetrize
from ..linalg import covariance_work_dtype, spd_inverse_logdet
from ..models.base import MeasurementModel
from ..prediction import LinearizedPrediction
from .base import UpdateOutput, UpdateRule, gain_and_log_density, measurement_noise


def joseph_update(
    prior: Gaussian,
    residual: Tensor | None,
    jac: Tensor,
    noise: Tensor,
    *,
    work_dtype: torch.dtype | None = None,
) -> tuple[Gaussian, Tensor, Tensor, Tensor | None]:
    """One Joseph-form update given residual [B, Dz], H [B, Dz, D] and R [B, Dz, Dz].

    Returns the posterior, the gain K [B, D, Dz], the innovation covariance S [B, Dz, Dz] and the
    log-density of the residual under S [B]. With ``residual=None`` only the covariance and gain
    are updated (the mean is returned unchanged, the log-density is None). The Joseph form
    ``(I - K H) P (I - K H)^T + K R K^T`` stays positive definite under round-off, unlike
    ``P - K S K^T``. ``work_dtype`` (default: the prior covariance's) runs the covariance
    arithmetic in another precision and keeps the posterior covariance in it; the mean, gain, S
    and log-density come back in the mean's dtype.
    """
    dtype = prior.mean.dtype
    work = work_dtype or prior.covariance.dtype
    cov, jac, noise = prior.covariance.to(work), jac.to(work), noise.to(work)
    p_ht = cov @ jac.mT
    innovation_cov = symmetrize(jac @ p_ht + noise)
    if residual is None:
        gain, log_density = p_ht @ spd_inverse_logdet(innovation_cov)[0], None
    else:
        gain, log_density = gain_and_log_density(p_ht, innovation_cov, residual.to(work))
    cov = joseph_covariance(cov, gain, jac, noise)
    gain, innovation_cov = gain.to(dtype), innovation_cov.to(dtype)
    if residual is None:
        return Gaussian(prior.mean, cov), gain, innovation_cov, None
    mean = prior.mean + (gain @ residual.unsqueeze(-1)).squeeze(-1)
    return Gaussian(mean, cov), gain, innovation_cov, log_density.to(dtype)


def joseph_covariance(covariance: Tensor, gain: Tensor, jac: Tensor, noise: Tensor) -> Tensor:
    """``(I - K H) P (I - K H)^T + K R K^T`` [B, D, D] for a gain ``K`` [B, D, Dz], ``P``
    [B, D, D], ``H`` [B, Dz, D] and ``R`` [B, Dz, Dz], computed in ``P``'s dtype (the
    covariance may be kept more precise than the mean). The error covariance after an update with
    any gain K, not only the optimal one (a learned gain's, too)."""
    work = covariance.dtype
    gain, jac, noise = gain.to(work), jac.to(work), noise.to(work)
    eye = torch.eye(covariance.shape[-1], dtype=work, device=covariance.device)
    i_kh = eye - gain @ jac
    return symmetrize(i_kh @ covariance @ i_kh.mT + gain @ noise @ gain.mT)


class KalmanUpdate(UpdateRule):
    """Analytic Kalman gain; with nonlinear sensors, the EKF update (Jacobian at the prior mean).

    ``covariance_dtype`` is the precision of the covariance arithmetic, in this update and in the
    default prediction, while means, gains and log-likelihoods stay in the data's dtype. The
    default (None) is float64 for float32 (or coarser) data, which keeps covariances positive
    definite up to condition numbers ~1e15 where float32 loses them beyond ~1e7; the
    :class:`~filterkit.Filter` carries the covariance in that precision from step to step and
    returns it in the data's dtype. ``torch.float32`` asks for plain float32 arithmetic (faster
    on GPUs with slow float64). See :func:`~filterkit.linalg.covariance_work_dtype`.
    """

    def __init__(self, *, covariance_dtype: torch.dtype | None = None) -> None:
        super().__init__()
        self.covariance_dtype = covariance_dtype

    def default_prediction(self) -> LinearizedPrediction:
        """The matching EKF prediction (:class:`~filterkit.LinearizedPrediction`, same covariance dtype)."""
        return LinearizedPrediction(covariance_dtype=self.covariance_dtype)

    def update_one(
        self,
        prior: Gaussian,
        observation: Tensor,
        sensor: MeasurementModel,
        *,
        generator=None,
        noise: Tensor | None = None,
        modality: str = "",
    ) -> UpdateOutput:
        """(Extended) Kalman update with ``observation`` [B, Dz], Joseph-form covariance.

        Linearises the sensor at the prior mean. Returns the posterior Gaussian, log N(innovation; 0, S)
        [B] and the diagnostics ``innovation`` [B, Dz], ``innovation_covariance`` [B, Dz, Dz] and
        ``gain`` [B, D, Dz].
        """
        predicted, jac = sensor.linearize(prior.mean)
        noise = measurement_noise(sensor, prior.mean, noise)
        residual = observation - predicted
        posterior, gain, innovation_cov, log_density = joseph_update(
            prior,
            residual,
            jac,
            noise,
            work_dtype=covariance_work_dtype(self.covariance_dtype, prior.mean),
        )
        return UpdateOutput(
            posterior,
            log_density,
            {"innovation": residual, "innovation_covariance": innovation_cov, "gain": gain},
        )
