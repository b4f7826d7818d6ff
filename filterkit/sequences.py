"""Batched sequences of states, actions and per-modality observations (the data a filter runs on)."""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import Tensor

from ._checks import check_tensor


@dataclass
class Sequences:
    """A batch of trajectories, batch first.

    * ``states`` [B, T, D] -- ground truth (may be absent at inference: then pass an empty tensor).
    * ``observations`` {modality: [B, T, ...]} -- vectors [B, T, Dz] or images [B, T, C, H, W].
    * ``actions`` [B, T, Da] or None -- ``actions[:, t]`` drives the transition into step t.
    * ``masks`` {modality: [B, T] bool} -- false where a modality is missing; all true if omitted.
    """

    states: Tensor
    observations: dict[str, Tensor]
    actions: Tensor | None = None
    masks: dict[str, Tensor] = field(default_factory=dict)

    def __post_init__(self) -> None:
        sizes: dict[str, int] = {}
        check_tensor("states", self.states, ("B", "T", None), sizes=sizes)
        if self.actions is not None:
            check_tensor("actions", self.actions, ("B", "T", None), sizes=sizes)
        for name, obs in self.observations.items():
            if obs.dim() < 3:
                raise ValueError(
                    f"observations[{name!r}]: expected [B, T, ...], got shape {list(obs.shape)}"
                )
            check_tensor(
                f"observations[{name!r}]", obs, ("B", "T") + (None,) * (obs.dim() - 2), sizes=sizes
            )
        for name in self.masks:
            if name not in self.observations:
                raise ValueError(
                    f"masks: expected keys among {sorted(self.observations)}, got {name!r}"
                )
            check_tensor(
                f"masks[{name!r}]", self.masks[name], ("B", "T"), dtype=torch.bool, sizes=sizes
            )
        for name, obs in self.observations.items():
            if name not in self.masks:
                self.masks[name] = torch.ones(obs.shape[:2], dtype=torch.bool, device=obs.device)

    @property
    def batch_size(self) -> int:
        """B, the number of sequences."""
        return self.states.shape[0]

    @property
    def steps(self) -> int:
        """T, the number of time steps."""
        return self.states.shape[1]

    def select(self, index: Tensor | slice) -> Sequences:
        """The sub-batch ``index`` (a slice or index tensor over the batch axis)."""
        return Sequences(
            states=self.states[index],
            observations={k: v[index] for k, v in self.observations.items()},
            actions=None if self.actions is None else self.actions[index],
            masks={k: v[index] for k, v in self.masks.items()},
        )

    def window(self, start: int, stop: int) -> Sequences:
        """Time steps ``start:stop`` of every sequence."""
        return Sequences(
            states=self.states[:, start:stop],
            observations={k: v[:, start:stop] for k, v in self.observations.items()},
            actions=None if self.actions is None else self.actions[:, start:stop],
            masks={k: v[:, start:stop] for k, v in self.masks.items()},
        )
