"""The bootstrap particle update: reweight by the measurement likelihood, resample on low ESS."""

from __future__ import annotations

import torch
from torch import Tensor

from .._checks import check_choice, check_positive_int
from ..beliefs import Gaussian, Particles
from ..models.base import MeasurementModel
from ..prediction import SamplePrediction
from ..rowwise import apply_rowwise, batched_noise
from .base import UpdateOutput, UpdateRule, gaussian_log_density
from .resampling import RESAMPLING_METHODS, resample


class ParticleUpdate(UpdateRule):
    """Bootstrap reweighting ``w_i ∝ w_i N(y; h(x_i), R)``.

    After all modalities are fused, batch elements whose effective sample size fell below
    ``ess_threshold * num_particles`` are resampled with ``resampling`` ('multinomial',
    'systematic', 'stratified' or 'residual'); ``ess_threshold=1`` resamples every step.
    The step's log-likelihood is the log of the weighted mean likelihood (the PF's marginal estimate).
    """

    belief_type = Particles

    def __init__(self, *, num_particles: int = 1000, resampling: str = "systematic", ess_threshold: float = 0.5) -> None:
        super().__init__()
        self.num_particles = check_positive_int("num_particles", num_particles)
        self.resampling = check_choice("resampling", resampling, tuple(RESAMPLING_METHODS))
        if not 0.0 <= ess_threshold <= 1.0:
            raise ValueError(f"ess_threshold: expected a fraction in [0, 1], got {ess_threshold!r}")
        self.ess_threshold = float(ess_threshold)

    def default_prediction(self) -> SamplePrediction:
        return SamplePrediction()

    def initial_belief(self, initial: Gaussian, *, generator=None) -> Particles:
        return initial.to_particles(self.num_particles, generator=generator)

    def update_one(self, prior: Particles, observation: Tensor, sensor: MeasurementModel, *, generator=None) -> UpdateOutput:
        projected = apply_rowwise(sensor, prior.states, with_action=False)  # [B, P, Dz]
        noise = batched_noise(sensor.noise_covariance(prior.mean), prior.batch_size)
        # One Cholesky factor per batch element, broadcast over its particles.
        log_lik = gaussian_log_density(observation.unsqueeze(1) - projected, noise.unsqueeze(1))  # [B, P]
        joint = prior.log_weights + log_lik
        evidence = torch.logsumexp(joint, dim=1)
        return UpdateOutput(Particles(prior.states, joint - evidence.unsqueeze(1)), evidence)

    def finish(self, posterior: Particles, *, generator=None) -> tuple[Particles, dict[str, Tensor]]:
        ess = posterior.effective_sample_size
        needed = ess < self.ess_threshold * posterior.size
        resampled = resample(posterior, self.resampling, generator=generator)
        return resampled.where(needed, posterior), {"ess": ess, "resampled": needed}
