"""A process noise of one learned filter's own over the shared mean dynamics:
:class:`WithProcessNoise`."""

from __future__ import annotations

import torch
from torch import Tensor

from ..learned import LearnedProcessModel, NoiseModel
from ..models.base import ProcessModel


class WithProcessNoise(ProcessModel):
    """A shared process model's mean dynamics with a process noise of one filter's own.

    ``forward`` and ``linearize`` delegate to ``base`` (the shared object, so its parameters stay
    shared); ``noise_covariance`` comes from ``noise``, fed with the base's network inputs
    (``[features(x), a]``) when heteroscedastic.
    """

    def __init__(self, base: ProcessModel, noise: NoiseModel) -> None:
        super().__init__(base.state_dim, base.action_dim)
        self.base = base
        self.noise = noise

    def forward(self, state: Tensor, action: Tensor | None = None) -> Tensor:
        """The shared mean dynamics: ``state`` [N, D], ``action`` [N, Da] or None -> [N, D]."""
        return self.base(state, action)

    def linearize(self, state: Tensor, action: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """``(f [N, D], d f / d x [N, D, D])`` of the shared base model."""
        return self.base.linearize(state, action)

    def _noise_inputs(self, state: Tensor, action: Tensor | None) -> Tensor | None:
        if self.noise.kind != "heteroscedastic":
            return None
        if isinstance(self.base, LearnedProcessModel):
            return self.base.network_inputs(state, action)
        return state if action is None else torch.cat([state, action], dim=-1)

    def noise_covariance(self, state: Tensor, action: Tensor | None = None) -> Tensor:
        """This filter's own Q [N, D, D] (or broadcastable), from the base's network inputs."""
        covariance = self.noise(self._noise_inputs(state, action))
        return covariance.expand(state.shape[0], -1, -1)

    def noise_sample(self, state: Tensor, action: Tensor | None, standard: Tensor) -> Tensor:
        """``L standard`` [N, D] from this filter's noise model (no factorisation for a diagonal
        Q: its standard deviations times ``standard``)."""
        return self.noise.sample(self._noise_inputs(state, action), standard)
