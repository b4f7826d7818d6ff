"""The unscented update: sigma points of the prior through the measurement model (UKF)."""

from __future__ import annotations

from torch import Tensor

from ..beliefs import Gaussian, symmetrize
from ..models.base import MeasurementModel
from ..prediction import UnscentedPrediction
from ..rowwise import apply_rowwise
from ..sigma_points import MerweScaledSigmaPoints
from .base import UpdateOutput, UpdateRule, gain_and_log_density, measurement_noise


class UnscentedUpdate(UpdateRule):
    """UKF gain ``K = P_xz S^-1`` from sigma points redrawn from the current belief.

    ``sigma_points`` defaults to Merwe's scaled points (alpha=1, beta=2, kappa=0) on the state dimension
    the first time the rule sees a belief; pass your own for other parameters.
    """

    def __init__(self, sigma_points: MerweScaledSigmaPoints | None = None) -> None:
        super().__init__()
        self.sigma_points = sigma_points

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
        return UnscentedPrediction(self.sigma_points)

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
        """Unscented update with ``observation`` [B, Dz]: sigma points through the sensor, then the gain
        from their cross-covariance. Returns the posterior Gaussian, log N(innovation; 0, S) [B] and
        the diagnostics ``innovation`` [B, Dz], ``innovation_covariance`` [B, Dz, Dz], ``gain`` [B, D, Dz].
        """
        points = self._points(prior.dim)
        sigmas = points.points(prior.mean, prior.covariance)
        projected = apply_rowwise(sensor, sigmas, with_action=False)
        noise = measurement_noise(sensor, prior.mean, noise)
        predicted, innovation_cov, dz = points.transform(projected, noise=noise)
        innovation_cov = symmetrize(innovation_cov)
        _, wc = points.weights(sigmas)
        dx = sigmas - prior.mean.unsqueeze(1)
        cross = (dx * wc[:, None]).mT @ dz
        residual = observation - predicted
        gain, log_density = gain_and_log_density(cross, innovation_cov, residual)
        mean = prior.mean + (gain @ residual.unsqueeze(-1)).squeeze(-1)
        cov = symmetrize(prior.covariance - gain @ innovation_cov @ gain.mT)
        return UpdateOutput(
            Gaussian(mean, cov),
            log_density,
            {"innovation": residual, "innovation_covariance": innovation_cov, "gain": gain},
        )
