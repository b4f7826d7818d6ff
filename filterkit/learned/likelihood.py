"""Likelihoods for particle reweighting, and the Gaussian-mixture loss of particle filters.

* :class:`LearnedLikelihood`: an MLP scores (observation, particle) pairs with an unnormalised
  log-likelihood, as the observation model of the differentiable particle filter (Jonschkowski
  et al. 2018).
* :class:`GaussianLikelihood`: ``log N(z; h(x), R)`` of a measurement model, the classical
  counterpart with the same call.
* :func:`mixture_nll`: the negative log density, at the true state, of the Gaussian mixture placed
  on the weighted particles (the training loss of dPF-M-lrn), with a learnable bandwidth
  :class:`MixtureBandwidth`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor, nn

from .._checks import check_positive_int, check_tensor
from ..models.base import MeasurementModel
from ..updates.densities import gaussian_log_density
from .layers import mlp


class LearnedLikelihood(nn.Module):
    """Unnormalised ``log l(z | x)`` from an MLP on the pair ``[z, x]``.

    ``log_likelihood(z [B, Dz], states [B, P, D]) -> [B, P]``; the particle filter normalises the
    weights, so only differences between particles of one batch element matter.
    """

    def __init__(
        self,
        obs_dim: int,
        state_dim: int,
        *,
        hidden: Sequence[int] = (64, 64),
        activation: str = "relu",
    ) -> None:
        super().__init__()
        self.obs_dim = check_positive_int("obs_dim", obs_dim)
        self.state_dim = check_positive_int("state_dim", state_dim)
        self.net = mlp((obs_dim + state_dim, *hidden, 1), activation=activation)

    def log_likelihood(self, z: Tensor, states: Tensor) -> Tensor:
        """Unnormalised log-likelihood [B, P] of ``z`` [B, Dz] for each particle of ``states`` [B, P, D]."""
        sizes: dict[str, int] = {}
        check_tensor("z", z, ("B", self.obs_dim), sizes=sizes)
        check_tensor("states", states, ("B", None, self.state_dim), sizes=sizes)
        pairs = torch.cat([z.unsqueeze(1).expand(-1, states.shape[1], -1), states], dim=-1)
        return self.net(pairs).squeeze(-1)

    forward = log_likelihood


class GaussianLikelihood(nn.Module):
    """``log N(z; h(x), R)`` for every particle, from a :class:`~filterkit.models.base.MeasurementModel`.

    ``log_likelihood(z [B, Dz], states [B, P, D], noise=None) -> [B, P]``; ``noise`` [B, Dz, Dz]
    (e.g. a learned sensor's R for this step) replaces the model's own R.
    """

    def __init__(self, measurement: MeasurementModel) -> None:
        super().__init__()
        if not isinstance(measurement, MeasurementModel):
            raise TypeError(
                f"measurement: expected a MeasurementModel, got {type(measurement).__name__}"
            )
        self.measurement = measurement

    def log_likelihood(self, z: Tensor, states: Tensor, noise: Tensor | None = None) -> Tensor:
        """``log N(z; h(x_p), R)`` [B, P] of ``z`` [B, Dz] for every particle of ``states`` [B, P, D].

        ``noise`` [B, Dz, Dz], when given, replaces the measurement model's R (one per batch element).
        """
        obs_dim = self.measurement.obs_dim
        sizes: dict[str, int] = {}
        check_tensor("z", z, ("B", obs_dim), sizes=sizes)
        check_tensor("states", states, ("B", None, self.measurement.state_dim), sizes=sizes)
        batch, count, dim = states.shape
        rows = states.reshape(batch * count, dim)
        predicted = self.measurement(rows).reshape(batch, count, obs_dim)
        if noise is None:
            noise = self.measurement.noise_covariance(rows)
            if noise.dim() == 3 and noise.shape[0] != 1:  # one R per particle
                noise = noise.reshape(batch, count, obs_dim, obs_dim)
        else:
            check_tensor("noise", noise, ("B", obs_dim, obs_dim), sizes=sizes)
            noise = noise.unsqueeze(1)  # one R per batch element, shared by its particles
        return gaussian_log_density(z.unsqueeze(1) - predicted, noise)

    forward = log_likelihood


def mixture_nll(
    truth: Tensor, states: Tensor, log_weights: Tensor, bandwidth: Tensor | float
) -> Tensor:
    """``-log sum_i w_i N(truth; x_i, S)``: the mixture density over the particles at the truth.

    Args:
        truth: true states ``[..., D]`` (e.g. [B, D] or [B, T, D]).
        states: particles ``[..., P, D]`` with the same leading axes.
        log_weights: ``[..., P]``, normalised here (log-softmax), so unnormalised ones are fine.
        bandwidth: the kernel's scale: a scalar standard deviation (isotropic), per-dimension
            standard deviations [D], or a lower-triangular factor [D, D] with ``S = L L^T``.
            Signs do not matter (only ``|std|`` and ``|diag L|`` enter the log-determinant).

    Returns the negative log-likelihood ``[...]``; computed with logsumexp, so it stays finite when
    every particle is far from the truth.
    """
    if not isinstance(states, Tensor) or states.dim() < 2:
        got = list(states.shape) if isinstance(states, Tensor) else type(states).__name__
        raise ValueError(f"states: expected particles [..., P, D], got {got}")
    lead, (count, dim) = tuple(states.shape[:-2]), states.shape[-2:]
    check_tensor("truth", truth, (*lead, dim))
    check_tensor("log_weights", log_weights, (*lead, count))
    scale = torch.as_tensor(bandwidth, dtype=states.dtype, device=states.device)
    diff = truth.unsqueeze(-2) - states  # [..., P, D]
    if scale.dim() == 2:
        check_tensor("bandwidth", scale, (dim, dim))
        whitened = torch.linalg.solve_triangular(scale, diff.unsqueeze(-1), upper=False).squeeze(-1)
        half_log_det = torch.diagonal(scale).abs().log().sum()
    elif scale.dim() <= 1:
        if scale.dim() == 1:
            check_tensor("bandwidth", scale, (dim,))
        whitened = diff / scale
        half_log_det = scale.abs().log().expand(dim).sum()
    else:
        raise ValueError(
            f"bandwidth: expected a scalar, [{dim}] or [{dim}, {dim}], got shape {list(scale.shape)}"
        )
    log_kernel = (
        -0.5 * whitened.square().sum(-1) - half_log_det - 0.5 * dim * math.log(2.0 * math.pi)
    )
    return -torch.logsumexp(torch.log_softmax(log_weights, dim=-1) + log_kernel, dim=-1)


class MixtureBandwidth(nn.Module):
    """Learnable per-dimension kernel standard deviations for :func:`mixture_nll`: ``forward() -> [dim]``.

    ``std = min_std + exp(log_std)``; the floor keeps the loss from rewarding a collapsing kernel.
    """

    def __init__(self, dim: int, *, init_std: float = 1.0, min_std: float = 1e-3) -> None:
        super().__init__()
        self.dim = check_positive_int("dim", dim)
        if not min_std > 0:
            raise ValueError(f"min_std: expected a positive number, got {min_std!r}")
        if not init_std > min_std:
            raise ValueError(
                f"init_std: expected a number greater than min_std={min_std}, got {init_std!r}"
            )
        self.min_std = float(min_std)
        self.log_std = nn.Parameter(torch.full((dim,), math.log(init_std - min_std)))

    def forward(self) -> Tensor:
        """The kernel standard deviations [dim], in the state's units."""
        return self.min_std + self.log_std.exp()


def contrastive_likelihood_loss(
    likelihood: LearnedLikelihood, z: Tensor, states: Tensor, valid: Tensor | None = None
) -> Tensor:
    """The individual training objective of a learned likelihood (Jonschkowski et al. 2018,
    "Differentiable particle filters", Sec. 4): each observation must score its own true state
    above the true states of the other sequences of the batch at the same step.

    Args:
        likelihood: the learned ``l(z, x)``.
        z: the observations it reads, [B, W, Dz] (a learned sensor's encoded values).
        states: the true states, [B, W, D].
        valid: [B, W] bool, the steps whose observation is present (None: all).

    Returns the mean cross-entropy over the valid (sequence, step) pairs of the softmax over the
    B candidate states, the true one as the target. The paper's form is a binary one on
    ``l`` in (0, 1); the filter uses ``l`` only through weights normalised over the particles,
    so the softmax over candidates trains what it uses: differences of ``log l`` between
    states. Trained end to end alone, ``l`` only meets particles near the truth, and a cloud
    that drifts off together sees it flat (on a robot-shaped IMU file the effective sample size
    stayed at ~700 of 1000 particles while the error grew to 29 normalised units).
    """
    sizes: dict[str, int] = {}
    batch, steps, obs_dim = check_tensor("z", z, ("B", "W", likelihood.obs_dim), sizes=sizes).shape
    check_tensor("states", states, ("B", "W", likelihood.state_dim), sizes=sizes)
    if batch < 2:
        raise ValueError(f"z: a contrast needs at least 2 sequences in the batch, got {batch}")
    rows = z.transpose(0, 1).reshape(steps * batch, obs_dim)  # [W B, Dz], step-major
    candidates = states.transpose(0, 1).unsqueeze(1).expand(steps, batch, batch, -1)
    logits = likelihood.log_likelihood(rows, candidates.reshape(steps * batch, batch, -1))
    target = torch.arange(batch, device=z.device).repeat(steps)
    losses = torch.nn.functional.cross_entropy(logits, target, reduction="none")
    if valid is None:
        return losses.mean()
    check_tensor("valid", valid, ("B", "W"), dtype=torch.bool, sizes=sizes)
    keep = valid.transpose(0, 1).reshape(-1)
    return losses[keep].mean() if bool(keep.any()) else losses.sum() * 0.0
