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
from .base import UpdateOutput, UpdateRule, step_noise
from .densities import shared_log_density
from .regularization import optimal_bandwidth, regularize, unique_ancestors
from .resampling import (
    RESAMPLING_METHODS,
    resample_with_ancestors,
    soft_resample_with_ancestors,
)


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

    ``regularize`` (the regularised particle filter, see :mod:`filterkit.updates.regularization`)
    jitters every resampled particle with a Gaussian kernel shaped by the weighted covariance
    before resampling, so that a degenerate step (a few ancestors left) does not leave a cloud of
    coincident copies with a singular covariance. It defaults to on for the hard resampling
    methods and off for 'soft', whose importance weights already keep the set's spread.
    ``bandwidth`` is the kernel's ``h``; None uses the optimal rule
    ``(4 / (D + 2))^(1 / (D + 4)) * P^(-1 / (D + 4))``.
    """

    # The sensor's Gaussian likelihood wraps each residual; a learned likelihood reads the raw
    # observation and learns what an angle means.
    wraps_innovations = True

    belief_type = Particles

    def __init__(
        self,
        *,
        num_particles: int = 1000,
        resampling: str = "systematic",
        ess_threshold: float = 0.5,
        soft_alpha: float = 0.05,
        likelihoods: Mapping[str, nn.Module] | None = None,
        regularize: bool | None = None,
        bandwidth: float | None = None,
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
        if regularize is not None and not isinstance(regularize, bool):
            raise ValueError(f"regularize: expected True, False or None, got {regularize!r}")
        self.regularize = self.resampling != "soft" if regularize is None else regularize
        if bandwidth is not None and (
            isinstance(bandwidth, bool)
            or not isinstance(bandwidth, (int, float))
            or not 0.0 <= bandwidth < float("inf")
        ):
            raise ValueError(f"bandwidth: expected a finite number >= 0 or None, got {bandwidth!r}")
        self.bandwidth = None if bandwidth is None else float(bandwidth)

    def default_prediction(self) -> SamplePrediction:
        """Particles are propagated one by one: :class:`~filterkit.SamplePrediction`."""
        return SamplePrediction()

    def start_belief(self, initial: Gaussian, *, generator=None) -> Particles:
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
        With the sensor's Gaussian the diagnostics also hold the measurement prediction of the
        weighted prior particles: ``innovation`` [B, Dz], the observation's residual from
        their mean h(x), and ``innovation_covariance`` [B, Dz, Dz], their weighted covariance of
        h(x) plus R.
        """
        learned = self.likelihoods[modality] if modality in self.likelihoods else None
        measurement: dict[str, Tensor] = {}
        if learned is not None:
            log_lik = learned.log_likelihood(observation, prior.states)  # [B, P]
        else:
            projected = apply_rowwise(sensor, prior.states, with_action=False)  # [B, P, Dz]
            noise = step_noise(sensor, prior.mean, noise)
            # One factorisation per batch element, shared by its particles.
            residual = sensor.innovation(observation.unsqueeze(1).expand_as(projected), projected)
            log_lik = shared_log_density(residual, noise)  # [B, P]
            # The measurement prediction of the weighted prior particles, as a Gaussian rule's:
            # what the innovations of covariance matching are measured against.
            predicted = Particles(projected, prior.log_weights)
            measurement["innovation"] = sensor.innovation(observation, predicted.mean)
            measurement["innovation_covariance"] = predicted.covariance + noise
        joint = prior.log_weights + log_lik
        evidence = torch.logsumexp(joint, dim=1)
        # Per modality, so that a non-finite likelihood can be traced to its sensor after the
        # run (named first: where the particles' h(x) is not finite, so are both).
        return UpdateOutput(
            Particles(prior.states, joint - evidence.unsqueeze(1)),
            evidence,
            {"log_likelihood": evidence, **measurement},
        )

    def finish(
        self, posterior: Particles, *, generator=None
    ) -> tuple[Particles, dict[str, Tensor]]:
        """Resample where the effective sample size is below ``ess_threshold * P``, then regularise.

        Diagnostics [B]: ``ess`` (before resampling), ``resampled`` (bool) and
        ``unique_particles``, the number of distinct ancestors the resampling kept (``P`` where
        it did not resample; counted before the regularising jitter, which makes every particle
        distinct).
        """
        ess = posterior.effective_sample_size
        needed = ess < self.ess_threshold * posterior.size
        if self.resampling == "soft":
            resampled, ancestors = soft_resample_with_ancestors(
                posterior, self.soft_alpha, generator=generator
            )
        else:
            resampled, ancestors = resample_with_ancestors(
                posterior, self.resampling, generator=generator
            )
        if self.regularize:
            bandwidth = self.bandwidth
            if bandwidth is None:
                bandwidth = optimal_bandwidth(posterior.size, posterior.dim)
            resampled = regularize(posterior, resampled, bandwidth=bandwidth, generator=generator)
        unique = torch.where(
            needed, unique_ancestors(ancestors), torch.full_like(ancestors[:, 0], posterior.size)
        )
        return resampled.where(needed, posterior), {
            "ess": ess,
            "resampled": needed,
            "unique_particles": unique,
        }
