"""The one result type every filter returns, the torch ones and the filterpy adapters alike."""

from __future__ import annotations

from dataclasses import dataclass, field

from torch import Tensor


@dataclass
class FilterResult:
    """A filtered trajectory, batch first.

    * ``means`` [B, T, D] and ``covariances`` [B, T, D, D] -- posterior moments at every step (sample
      moments for ensembles, weighted moments for particles); ``covariances`` is None when the
      run was asked not to keep them (``Filter(...)(..., covariances=False)``).
    * ``members`` [B, T, E, D] (ensembles) or ``particles`` [B, T, P, D] with ``log_weights`` [B, T, P],
      when the filter was asked to keep samples; ``prior_members`` [B, T, E, D], the predicted
      members of every step, when it was asked to keep priors.
    * ``log_likelihood`` [B] -- sum over steps of log p(y_t | y_<t) (exact for the Kalman filter,
      the Gaussian approximation for EKF/UKF/EnKF, the marginal estimate for particle filters).
    * ``step_time_s`` -- wall-clock seconds per time step for the whole batch.
    * ``diagnostics`` -- per-step tensors [B, T, ...], e.g. ``innovation/<modality>``, ``gain/<modality>``,
      ``ess``; with ``masks`` [B, T] per modality saying which steps were updated.
    """

    means: Tensor
    covariances: Tensor | None
    step_time_s: float
    log_likelihood: Tensor | None = None
    members: Tensor | None = None
    particles: Tensor | None = None
    log_weights: Tensor | None = None
    prior_members: Tensor | None = None
    diagnostics: dict[str, Tensor] = field(default_factory=dict)
    masks: dict[str, Tensor] = field(default_factory=dict)

    @property
    def batch_size(self) -> int:
        """B."""
        return self.means.shape[0]

    @property
    def steps(self) -> int:
        """T."""
        return self.means.shape[1]
