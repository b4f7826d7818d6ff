"""α-MDF's process model: a transformer over the window of the last latent ensembles and the action.

For every ensemble member separately, the input is a short token sequence: the member's latent
states of the N last steps (oldest first) and the action of the transition, each embedded to
``width`` by stochastic layers; sinusoidal embeddings over time (positions 0..N-1 for the
states, N for the action) and a type embedding (0 state, 1 action) are added; pre-norm
self-attention layers follow, and the output at the last token goes through stochastic layers to
the next latent state (added to the newest one when ``residual``). Members run as independent
rows, so every member draws its own sample of the stochastic layers.

The window is carried by the filter as a :class:`~filterkit.WindowedEnsemble`
[B, N, E, d]; :meth:`TransformerProcessModel.predict` takes it (or the tensor) and returns the
predicted ensemble [B, E, d]. The row interface of :class:`~filterkit.models.base.ProcessModel`
(``forward(state [R, d] or [R, N, d], action [R, Da])``) treats a single state as a window of one.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn

from .._checks import check_positive_int
from ..beliefs import WindowedEnsemble
from ..learned.layers import mlp
from ..models.base import ProcessModel
from ..positional import sinusoidal_table

PROCESS_PRESETS: dict[str, dict] = {
    # The paper's table: 3x stochastic(256, ReLU), positions, 3x self-attention(256, 8 heads),
    # 2x stochastic(256), stochastic(d_x).
    "paper": {
        "embed_hidden": (256, 256, 256),
        "heads": 8,
        "layers": 3,
        "head_hidden": (256, 256),
        "feedforward": 1024,
    },
    "cpu": {
        "embed_hidden": (32,),
        "heads": 2,
        "layers": 1,
        "head_hidden": (32,),
        "feedforward": 64,
    },
}


def last_token_output(layer: nn.TransformerEncoderLayer, tokens: Tensor) -> Tensor:
    """The pre-norm ``layer``'s output at the last token only: ``tokens`` [R, n, w] -> [R, w].

    The prediction reads nothing but the last token of the last layer, so its other tokens'
    queries and feed-forward blocks would be wasted work (three quarters of the layer at N = 3);
    the result equals ``layer(tokens)[:, -1]``.
    """
    normed = layer.norm1(tokens)
    attended = layer.self_attn(normed[:, -1:], normed, normed, need_weights=False)[0][:, 0]
    last = tokens[:, -1] + layer.dropout1(attended)
    hidden = layer.dropout(layer.activation(layer.linear1(layer.norm2(last))))
    return last + layer.dropout2(layer.linear2(hidden))


class TransformerProcessModel(ProcessModel):
    """Latent transition from a window of states: ``predict(window [B, N, E, d], action [B, Da]) -> [B, E, d]``.

    Args:
        latent_dim: d.
        action_dim: Da (0: no action token).
        window: N, the longest window (sets the size of the time-position table).
        embed_hidden: widths of the token embedding layers; the last is the transformer width.
        heads: attention heads of each self-attention layer (they must divide the width).
        layers: number of self-attention layers.
        feedforward: width of each layer's feed-forward block.
        head_hidden: hidden widths of the output layers.
        stochastic: 'flipout', 'dropout' or None (plain layers) for the embedding and output layers.
        residual: predict the change of the newest latent state rather than the state itself.
        noise_std: the constant process noise of the row interface (unused by :meth:`predict`,
            where the stochastic layers give the spread).
    """

    def __init__(
        self,
        latent_dim: int,
        action_dim: int = 0,
        *,
        window: int = 3,
        embed_hidden: Sequence[int] = (32,),
        heads: int = 2,
        layers: int = 1,
        feedforward: int = 64,
        head_hidden: Sequence[int] = (32,),
        stochastic: str | None = "flipout",
        residual: bool = True,
        activation: str = "relu",
        noise_std: float = 1e-3,
    ) -> None:
        super().__init__(latent_dim, action_dim)
        self.window = check_positive_int("window", window)
        embed_hidden = tuple(embed_hidden)
        if not embed_hidden:
            raise ValueError(
                "embed_hidden: expected at least one width (the last is the transformer width), got ()"
            )
        self.width = width = embed_hidden[-1]
        check_positive_int("heads", heads)
        if width % heads:
            raise ValueError(f"heads: expected a divisor of the width {width}, got {heads}")
        if not noise_std > 0:
            raise ValueError(f"noise_std: expected a positive number, got {noise_std!r}")
        self.residual = bool(residual)
        self.state_embed = mlp(
            (latent_dim, *embed_hidden),
            activation=activation,
            stochastic=stochastic,
            final_activation=True,
        )
        self.action_embed = (
            mlp(
                (action_dim, *embed_hidden),
                activation=activation,
                stochastic=stochastic,
                final_activation=True,
            )
            if action_dim
            else None
        )
        self.register_buffer("time_position", sinusoidal_table(window + 1, width), persistent=False)
        self.type_embedding = nn.Parameter(0.02 * torch.randn(2, width))
        self.layers = nn.ModuleList(
            nn.TransformerEncoderLayer(
                width,
                heads,
                check_positive_int("feedforward", feedforward),
                dropout=0.0,
                activation=activation,
                batch_first=True,
                norm_first=True,
            )
            for _ in range(check_positive_int("layers", layers))
        )
        self.final_norm = nn.LayerNorm(width)
        self.head = mlp(
            (width, *head_hidden, latent_dim), activation=activation, stochastic=stochastic
        )
        self.register_buffer("noise_std", torch.tensor(float(noise_std)), persistent=False)

    @classmethod
    def preset(
        cls, name: str, latent_dim: int, action_dim: int = 0, *, window: int = 3, **overrides
    ) -> TransformerProcessModel:
        """The 'paper' or 'cpu' sizes (see ``PROCESS_PRESETS``), with ``overrides`` on top."""
        if name not in PROCESS_PRESETS:
            raise ValueError(f"name: expected one of {sorted(PROCESS_PRESETS)}, got {name!r}")
        return cls(latent_dim, action_dim, window=window, **{**PROCESS_PRESETS[name], **overrides})

    def sequence_forward(self, states: Tensor, action: Tensor | None) -> Tensor:
        """Rows of windows ``states`` [R, n, d] (oldest first), ``action`` [R, Da] -> next state [R, d]."""
        rows, length, dim = states.shape
        if dim != self.state_dim or not 1 <= length <= self.window:
            raise ValueError(
                f"states: expected [R, n, {self.state_dim}] with 1 <= n <= {self.window}, got {list(states.shape)}"
            )
        tokens = (
            self.state_embed(states)
            + self.time_position[:length].to(states.dtype)
            + self.type_embedding[0]
        )
        if self.action_embed is not None:
            if action is None or action.shape != (rows, self.action_dim):
                got = None if action is None else list(action.shape)
                raise ValueError(f"action: expected [{rows}, {self.action_dim}], got {got}")
            act = (
                self.action_embed(action)
                + self.time_position[length].to(states.dtype)
                + self.type_embedding[1]
            )
            tokens = torch.cat([tokens, act.unsqueeze(1)], dim=1)
        elif action is not None:
            raise ValueError(
                f"action: this model takes no action, expected None, got shape {list(action.shape)}"
            )
        for layer in self.layers[:-1]:
            tokens = layer(tokens)
        out = self.head(self.final_norm(last_token_output(self.layers[-1], tokens)))
        return states[:, -1] + out if self.residual else out

    def predict(self, window: Tensor | WindowedEnsemble, action: Tensor | None = None) -> Tensor:
        """Predicted ensemble [B, E, d] from ``window`` [B, N, E, d] and ``action`` [B, Da]."""
        if isinstance(window, WindowedEnsemble):
            window = window.window
        batch, length, count, dim = window.shape
        rows = window.permute(0, 2, 1, 3).reshape(batch * count, length, dim)
        actions = None if action is None else action.repeat_interleave(count, dim=0)
        return self.sequence_forward(rows, actions).reshape(batch, count, dim)

    def forward(self, state: Tensor, action: Tensor | None = None) -> Tensor:
        """Row interface: ``state`` [R, d] (a window of one) or [R, n, d] -> [R, d]."""
        return self.sequence_forward(state.unsqueeze(1) if state.dim() == 2 else state, action)

    def noise_covariance(self, state: Tensor, action: Tensor | None = None) -> Tensor:
        """The constant process noise ``noise_std^2 I`` [1, d, d] of the row interface."""
        eye = torch.eye(self.state_dim, dtype=state.dtype, device=state.device)
        return (self.noise_std.to(state.dtype) ** 2 * eye).unsqueeze(0)
