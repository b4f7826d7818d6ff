"""The unscented update: sigma points of the prior through the measurement model (UKF)."""

from __future__ import annotations

import torch
from torch import Tensor

from ..beliefs import Gaussian, symmetrize
from ..linalg import covariance_work_dtype
from ..models.base import MeasurementModel
from ..prediction import UnscentedPrediction
from ..rowwise import apply_rowwise
from ..sigma_points import MerweScaledSigmaPoints
from .base import GaussianRule, MeasurementPrediction, step_noise


class UnscentedUpdate(GaussianRule):
    """UKF gain ``K = P_xz S^-1`` from sigma points redrawn from the current belief.

    ``sigma_points`` defaults to Merwe's scaled points (alpha=1, beta=2, kappa=0) on the state dimension
    the first time the rule sees a belief; pass your own for other parameters.
    ``covariance_dtype`` is the precision of the covariance arithmetic, here and in the default
    prediction, as in :class:`~filterkit.KalmanUpdate` (default: float64 for float32 data; the
    sensor still runs in the data's dtype; means, gains and log-likelihoods come back in it).
    """

    def __init__(
        self,
        sigma_points: MerweScaledSigmaPoints | None = None,
        *,
        covariance_dtype: torch.dtype | None = None,
    ) -> None:
        super().__init__()
        self.sigma_points = sigma_points
        self.covariance_dtype = covariance_dtype

    def _points(self, dim: int) -> MerweScaledSigmaPoints:
        if self.sigma_points is None:
            self.sigma_points = MerweScaledSigmaPoints(dim)
        if self.sigma_points.dim != dim:
            raise ValueError(
                f"sigma_points: expected points for state dimension {dim}, got {self.sigma_points.dim}"
            )
        return self.sigma_points

    def prepare(self, state_dim: int, **unused) -> None:
        """Build the default sigma points for ``state_dim`` (D) if none were given; check given
        ones match (the sensors, dtype and device the Filter also passes change nothing here)."""
        self._points(state_dim)

    def default_prediction(self) -> UnscentedPrediction:
        """The matching :class:`~filterkit.UnscentedPrediction` with the same sigma points."""
        if self.sigma_points is None:
            raise ValueError(
                "sigma_points: UnscentedUpdate needs sigma points to build its prediction; pass them"
            )
        return UnscentedPrediction(self.sigma_points, covariance_dtype=self.covariance_dtype)

    def predict_measurement(
        self, prior: Gaussian, sensor: MeasurementModel, *, noise: Tensor | None = None
    ) -> MeasurementPrediction:
        """Sigma points of the prior through the sensor: z_hat, S and P_xz from their weighted
        moments (the sensor runs in the data's dtype, the moments in the covariance precision)."""
        dtype = prior.mean.dtype
        work = covariance_work_dtype(self.covariance_dtype, prior.mean)
        points = self._points(prior.dim)
        mean_work = prior.mean.to(work)
        sigmas = points.points(mean_work, prior.covariance.to(work))
        projected = apply_rowwise(sensor, sigmas.to(dtype), with_action=False).to(work)
        if sensor.wrapped_observations:
            # Angles known modulo 2 pi: every point's value within pi of the central point's
            # (points straddling the cut at pi would otherwise average to the far side).
            centre = projected[:, :1]
            projected = centre + sensor.innovation(projected, centre.expand_as(projected))
        noise = step_noise(sensor, prior.mean, noise).to(work)
        predicted, innovation_cov, dz = points.transform(projected, noise=noise)
        _, wc = points.weights(projected)
        # Deviations of the unrounded points: their weighted outer products are exactly P, so
        # P - K S K^T is the Schur complement of a positive semi-definite joint covariance.
        dx = sigmas - mean_work.unsqueeze(1)
        cross = (dx * wc[:, None]).mT @ dz
        return MeasurementPrediction(predicted.to(dtype), symmetrize(innovation_cov), cross, noise)

    def posterior_covariance(
        self, covariance: Tensor, gain: Tensor, prediction: MeasurementPrediction
    ) -> Tensor:
        """``P - K S K^T`` (the Schur complement of the sigma points' joint covariance)."""
        return symmetrize(covariance - gain @ prediction.covariance @ gain.mT)
