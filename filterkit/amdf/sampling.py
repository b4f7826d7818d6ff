"""Random draws from a caller's generator, wherever the tensors live."""

from __future__ import annotations

import torch
from torch import Tensor


def draw(kind: str, shape: tuple[int, ...], like: Tensor, generator: torch.Generator | None) -> Tensor:
    """Standard normal (``kind='normal'``) or uniform [0, 1) draws of ``shape`` like ``like``.

    The numbers come from ``generator`` on the generator's own device and are then moved to
    ``like``'s device and dtype, so a CPU generator (what the trainer seeds) also drives a model
    on a GPU. Without a generator the global one of ``like``'s device is used.
    """
    device = generator.device if generator is not None else like.device
    fn = torch.randn if kind == "normal" else torch.rand
    return fn(shape, generator=generator, device=device, dtype=like.dtype).to(like.device)
