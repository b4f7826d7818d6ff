"""The bootstrap particle update: reweight by the measurement likelihood, resample on low ESS."""

from __future__ import annotations

from collections.abc import Mapping

import torch
from torch import Tensor, nn

from .._checks import check_choice, check_positive_int
from ..beliefs import Gaussian, Particles
from ..models.base import MeasurementModel
from ..prediction import SamplePrediction
from ..rowwise import apply_rowwise
from .base import UpdateOutput, UpdateRule, gaussian_log_density, measurement_noise
from .resampling import RESAMPLING_METHODS, resample, soft_resample


class ParticleUpdate(UpdateRule):
    """Particle reweighting ``w_i ∝ w_i l(y | x_i)``, then resampling on low effective sample size.

    The likelihood is the sensor's Gaussian ``N(y; h(x_i), R)`` (the bootstrap filter) unless
    ``likelihoods`` gives a learned one for that modality: a module with
    ``log_likelihood(observation [B, Dz], states [B, P, D]) -> [B, P]`` (the DPF's). After all
    modalities are fused, batch elements whose effective sample size fell below
    ``ess_threshold * num_particles`` are resampled with ``resampling``: 'multinomial',
    'systematic', 'stratified', 'residual', or 'soft' (Karkus et al.: ancestors drawn from
    ``soft_alpha * w + (1 - soft_alpha) / P``, importance weights kept, so gradients reach the
    weights). ``ess_threshold=1`` resamples every step, 0 never. The step's log-likelihood is the
    log of the weighted mean likelihood (the particle filter's marginal estimate).
    """

    belief_type = Particles

    def __init__(
        self,
        *,
        num_particles: int = 1000,
        resampling: str = "systematic",
        ess_threshold: float = 0.5,
        soft_alpha: float = 0.05,
        likelihoods: Mapping[str, nn.Module] | None = None,
    ) -> None:
        super().__init__()
        self.num_particles = check_positive_int("num_particles", num_particles)
        self.resampling = check_choice("resampling", resampling, (*RESAMPLING_METHODS, "soft"))
        if not 0.0 <= ess_threshold <= 1.0:
            raise ValueError(f"ess_threshold: expected a fraction in [0, 1], got {ess_threshold!r}")
        if not 0.0 < soft_alpha <= 1.0:
            raise ValueError(f"soft_alpha: expected a number in (0, 1], got {soft_alpha!r}")
        self.ess_threshold = float(ess_threshold)
        self.soft_alpha = float(soft_alpha)
        self.likelihoods = nn.ModuleDict(dict(likelihoods or {}))

    def default_prediction(self) -> SamplePrediction:
        """Particles are propagated one by one: :class:`~filterkit.SamplePrediction`."""
        return SamplePrediction()

    def initial_belief(self, initial: Gaussian, *, generator=None) -> Particles:
        """``num_particles`` uniformly weighted draws [B, P, D] from ``initial``."""
        return initial.to_particles(self.num_particles, generator=generator)

    def update_one(
        self,
        prior: Particles,
        observation: Tensor,
        sensor: MeasurementModel,
        *,
        generator=None,
        noise: Tensor | None = None,
        modality: str = "",
    ) -> UpdateOutput:
        """Reweight the particles [B, P, D] by the likelihood of ``observation`` [B, Dz].

        The likelihood is the modality's learned one if the rule has it, else the sensor's Gaussian.
        Returns the renormalised particles and log p(z), the log of the weighted mean likelihood [B].
        """
        learned = self.likelihoods[modality] if modality in self.likelihoods else None
        if learned is not None:
            log_lik = learned.log_likelihood(observation, prior.states)  # [B, P]
        else:
            projected = apply_rowwise(sensor, prior.states, with_action=False)  # [B, P, Dz]
            noise = measurement_noise(sensor, prior.mean, noise)
            # One factorisation per batch element, broadcast over its particles.
            log_lik = gaussian_log_density(
                observation.unsqueeze(1) - projected, noise.unsqueeze(1)
            )  # [B, P]
        joint = prior.log_weights + log_lik
        evidence = torch.logsumexp(joint, dim=1)
        return UpdateOutput(Particles(prior.states, joint - evidence.unsqueeze(1)), evidence)

    def finish(
        self, posterior: Particles, *, generator=None
    ) -> tuple[Particles, dict[str, Tensor]]:
        """Resample where the effective sample size is below ``ess_threshold * P``; diagnostics ``ess`` [B], ``resampled`` [B] bool."""
        ess = posterior.effective_sample_size
        needed = ess < self.ess_threshold * posterior.size
        if self.resampling == "soft":
            resampled = soft_resample(posterior, self.soft_alpha, generator=generator)
        else:
            resampled = resample(posterior, self.resampling, generator=generator)
        return resampled.where(needed, posterior), {"ess": ess, "resampled": needed}
