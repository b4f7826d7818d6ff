"""The contract between a learned filter and :class:`~filterkit.training.Trainer`."""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import torch
from torch import Tensor

from ..sequences import Sequences


@runtime_checkable
class Trainable(Protocol):
    """What the trainer needs from a model; the model itself must also be a ``torch.nn.Module``.

    The trainer owns the loop (windows, optimiser, schedule, checkpoints); everything about *what*
    is optimised stays in the model, so classical filters with learnable parts and fully learned
    filters are trained by the same code.

    ``training_loss(batch, *, generator, **options)``
        ``batch`` is a :class:`~filterkit.sequences.Sequences` window: states [B, W, D],
        observations {m: [B, W, ...]}, actions [B, W, Da] or None, masks {m: [B, W] bool}, on the
        model's device. Returns a scalar tensor connected to the trainable parameters. The model
        chooses the loss (MSE, Gaussian NLL, mixture NLL, ...) and builds its own initial belief,
        typically from ``batch.states[:, 0]``, the first true state of the window. Any sampling
        (particles, ensembles, noise) must draw from ``generator`` so that a seed reproduces a run
        and a resumed run continues exactly. ``options`` are the ``loss_options`` of the current
        curriculum stage (empty outside a curriculum), e.g. ``{"sensors_only": True}``.
    ``config()``
        The JSON-serialisable constructor options; ``build(config())`` must rebuild an
        equivalent (untrained) model, which is how :func:`~filterkit.training.load_checkpoint`
        restores one from ``config.json``.
    """

    def training_loss(
        self, batch: Sequences, *, generator: torch.Generator | None, **options: Any
    ) -> Tensor:
        """A scalar loss of one ``batch`` window [B, W, ...], connected to the trainable parameters."""
        ...

    def config(self) -> dict[str, Any]:
        """The JSON-serialisable constructor options that rebuild an equivalent untrained model."""
        ...
