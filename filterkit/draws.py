"""Random draws from a caller's generator, wherever the tensors live."""

from __future__ import annotations

import torch
from torch import Tensor


def draw(
    kind: str, shape: tuple[int, ...], like: Tensor, generator: torch.Generator | None
) -> Tensor:
    """Standard normal (``kind='normal'``), uniform [0, 1) (``'uniform'``) or uniformly random int32
    bit patterns (``'bits'``, dtype int32 whatever ``like``'s) of ``shape`` on ``like``'s device.

    The numbers come from ``generator`` on the generator's own device and are then moved to
    ``like``'s device and dtype, so a CPU generator (what the trainer seeds) also drives a model
    on a GPU. Without a generator the global one of ``like``'s device is used.
    """
    device = generator.device if generator is not None else like.device
    if kind == "bits":
        words = torch.randint(
            -(2**31), 2**31, shape, generator=generator, device=device, dtype=torch.int32
        )
        return words.to(like.device)
    fn = torch.randn if kind == "normal" else torch.rand
    return fn(shape, generator=generator, device=device, dtype=like.dtype).to(like.device)
