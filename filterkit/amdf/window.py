"""The belief of a windowed latent filter: the N last latent ensembles, oldest first."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from .._checks import check_positive_int
from ..beliefs import Ensemble


@dataclass(frozen=True)
class WindowedEnsemble:
    """``window`` [B, N, E, D]: the ensembles of the N last steps, ``window[:, -1]`` the newest.

    α-MDF's transformer predicts from the whole window; the update only touches the newest
    ensemble, which :meth:`push` then appends (dropping the oldest).
    """

    window: Tensor

    @classmethod
    def repeat(cls, members: Tensor, length: int) -> WindowedEnsemble:
        """A window of ``length`` copies of ``members`` [B, E, D] (a start without history)."""
        check_positive_int("length", length)
        return cls(members.unsqueeze(1).expand(-1, length, -1, -1).contiguous())

    @property
    def batch_size(self) -> int:
        """B."""
        return self.window.shape[0]

    @property
    def length(self) -> int:
        """N, the number of steps in the window."""
        return self.window.shape[1]

    @property
    def size(self) -> int:
        """E, the members of each ensemble."""
        return self.window.shape[2]

    @property
    def dim(self) -> int:
        """D (or d), the state dimension."""
        return self.window.shape[3]

    @property
    def members(self) -> Tensor:
        """The newest ensemble [B, E, D]."""
        return self.window[:, -1]

    @property
    def mean(self) -> Tensor:
        """Sample mean [B, D] of the newest ensemble."""
        return self.members.mean(dim=1)

    @property
    def covariance(self) -> Tensor:
        """Sample covariance [B, D, D] of the newest ensemble."""
        return self.latest().covariance

    def latest(self) -> Ensemble:
        """The newest ensemble as an :class:`~filterkit.Ensemble` [B, E, D]."""
        return Ensemble(self.members)

    def push(self, members: Tensor) -> WindowedEnsemble:
        """The window shifted by one step, ending with ``members`` [B, E, D]."""
        return WindowedEnsemble(torch.cat([self.window[:, 1:], members.unsqueeze(1)], dim=1))

    def where(self, mask: Tensor, other: WindowedEnsemble) -> WindowedEnsemble:
        """Per batch element: ``self`` where ``mask`` [B] is true, else ``other``."""
        return WindowedEnsemble(torch.where(mask.reshape(-1, 1, 1, 1), self.window, other.window))
