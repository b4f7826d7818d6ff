"""The one result type every filter returns, the torch ones and the filterpy adapters alike."""

from __future__ import annotations

import functools
from dataclasses import dataclass, field

import torch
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
    * ``precise_covariances`` [B, T, D, D] -- the covariances in the precision the filter
      carried them when that is higher than the data's (float64 for float32 data, the Gaussian
      rules' default), else None; :attr:`scale_tril` is factored from them.

    float32 covariances: a positive definite float64 covariance of condition number beyond
    about 1e7 (float32's 1/eps is 8.4e6) can round to an indefinite or singular float32 matrix,
    which ``torch.linalg.cholesky`` then rejects. Use :attr:`scale_tril` (factored in float64,
    then rounded: a lower-triangular factor with a positive diagonal is a valid covariance
    factor in any precision), or ``precise_covariances``, rather than factoring
    ``covariances`` yourself.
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
    precise_covariances: Tensor | None = field(default=None, repr=False)

    @functools.cached_property
    def scale_tril(self) -> Tensor | None:
        """Lower Cholesky factors L [B, T, D, D] of the posterior covariances (L L^T = P), in
        the data's dtype, factored in float64 from the most precise covariances the run kept;
        None where the run kept no covariances. Computed on first access.

        Raises ValueError naming the first sequence and step whose covariance is not positive
        definite (an ensemble of E <= D members has a singular sample covariance).
        """
        source = (
            self.precise_covariances if self.precise_covariances is not None else self.covariances
        )
        if source is None:
            return None
        dtype = self.covariances.dtype
        # A covariance shared by the batch (the shared path's broadcast view) is factored once.
        shared = source.shape[0] > 1 and source.stride(0) == 0
        work = (source[:1] if shared else source).to(torch.float64)
        factor, info = torch.linalg.cholesky_ex(work)
        if bool((info != 0).any()):
            sequence, step = (int(i) for i in (info != 0).nonzero()[0])
            raise ValueError(
                f"scale_tril: expected positive definite covariances, got one that is not at "
                f"sequence {sequence}, step {step}"
            )
        factor = factor.to(dtype)
        return factor.expand_as(source) if shared else factor

    @property
    def batch_size(self) -> int:
        """B."""
        return self.means.shape[0]

    @property
    def steps(self) -> int:
        """T."""
        return self.means.shape[1]
