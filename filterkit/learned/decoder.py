"""Maps between a latent filter's state space and the real state (α-MDF's D and A).

Both act on the last axis, so ensembles ``[B, E, d_x]`` and sequences ``[B, T, D]`` pass whole;
with stochastic layers every member gets its own sample.
"""

from __future__ import annotations

from collections.abc import Sequence

from torch import Tensor, nn

from .._checks import check_positive_int
from .layers import mlp


def _check_last_axis(name: str, value: Tensor, size: int) -> None:
    if not isinstance(value, Tensor) or value.dim() < 1 or value.shape[-1] != size:
        got = list(value.shape) if isinstance(value, Tensor) else type(value).__name__
        raise ValueError(f"{name}: expected a tensor [..., {size}], got {got}")


class Decoder(nn.Module):
    """Latent states ``[..., latent_dim]`` -> real states ``[..., state_dim]``.

    α-MDF's decoder: a fully connected ``stem`` (256), then ``hidden`` (128, 32) and the output
    layer, which are stochastic when ``stochastic`` is 'flipout' or 'dropout'.
    """

    def __init__(
        self,
        latent_dim: int,
        state_dim: int,
        *,
        hidden: Sequence[int] = (128, 32),
        stem: Sequence[int] = (256,),
        stochastic: str | None = None,
        activation: str = "relu",
    ) -> None:
        super().__init__()
        self.latent_dim = check_positive_int("latent_dim", latent_dim)
        self.state_dim = check_positive_int("state_dim", state_dim)
        stem = tuple(stem)
        self.stem = (
            mlp((latent_dim, *stem), activation=activation, final_activation=True)
            if stem
            else nn.Identity()
        )
        width = stem[-1] if stem else latent_dim
        self.net = mlp((width, *hidden, state_dim), activation=activation, stochastic=stochastic)

    def forward(self, latent: Tensor) -> Tensor:
        """State estimate [N, D] from latent states ``latent`` [N, d]."""
        _check_last_axis("latent", latent, self.latent_dim)
        return self.net(self.stem(latent))


class AuxiliaryEncoder(nn.Module):
    """True states ``[..., state_dim]`` -> latent states ``[..., latent_dim]``, to start a latent filter."""

    def __init__(
        self,
        state_dim: int,
        latent_dim: int,
        *,
        hidden: Sequence[int] = (32, 128, 256),
        stochastic: str | None = None,
        activation: str = "relu",
    ) -> None:
        super().__init__()
        self.state_dim = check_positive_int("state_dim", state_dim)
        self.latent_dim = check_positive_int("latent_dim", latent_dim)
        self.net = mlp(
            (state_dim, *hidden, latent_dim), activation=activation, stochastic=stochastic
        )

    def forward(self, state: Tensor) -> Tensor:
        """Latent state [N, d] from true states ``state`` [N, D]."""
        _check_last_axis("state", state, self.state_dim)
        return self.net(state)
