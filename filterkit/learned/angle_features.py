"""Input features of the networks that read a state: angles enter as (sin, cos).

A network fed a raw angle only knows the range it was trained on: a pendulum that swings over
the top reaches angles of several turns, where an MLP extrapolates arbitrarily and a filter over
it diverges. Feeding ``(sin q, cos q)`` instead makes every state-reading network periodic in
the angle, so that what was learned on one turn holds on every turn.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn

from .._checks import check_indices, check_positive_int


class AngleFeatures(nn.Module):
    """``state`` [..., D] -> features [..., D + len(angles)]: each listed index becomes (sin, cos).

    The other components keep their order and come first; then the sines, then the cosines of
    the ``angles`` (state indices, radians) in the given order. With no angles it is the identity.
    """

    def __init__(self, state_dim: int, angles: Sequence[int] = ()) -> None:
        super().__init__()
        self.state_dim = check_positive_int("state_dim", state_dim)
        self.angles = angles = check_indices("angles", angles, state_dim)
        self.register_buffer(
            "_angle_index", torch.tensor(angles, dtype=torch.long), persistent=False
        )
        others = [i for i in range(state_dim) if i not in angles]
        self.register_buffer(
            "_other_index", torch.tensor(others, dtype=torch.long), persistent=False
        )

    @property
    def out_dim(self) -> int:
        """Width of the features: D plus one per angle."""
        return self.state_dim + len(self.angles)

    def forward(self, state: Tensor) -> Tensor:
        """Features [..., out_dim] of ``state`` [..., D]."""
        if not self.angles:
            return state
        angle = state.index_select(-1, self._angle_index)
        return torch.cat(
            [state.index_select(-1, self._other_index), angle.sin(), angle.cos()], dim=-1
        )

    def extra_repr(self) -> str:
        """The state size and the angle indices shown by ``repr``."""
        return f"state_dim={self.state_dim}, angles={list(self.angles)}"
