"""Running the trainer under ``torchrun``: process-group set-up, the DDP adapter, reductions.

Nothing here changes a single-process run: :func:`setup` returns a one-process context when
``WORLD_SIZE`` is unset or 1 and no process group exists, and the reductions are then identities.
"""

from __future__ import annotations

import atexit
import os
from dataclasses import dataclass
from typing import Any

import torch
import torch.distributed as dist
from torch import Tensor, nn

from ..sequences import Sequences


@dataclass(frozen=True)
class Context:
    """This process's place in the run: ``rank`` of ``world_size`` and the ``device`` it trains on."""

    rank: int
    world_size: int
    device: torch.device

    @property
    def distributed(self) -> bool:
        """Whether more than one process trains (``world_size > 1``)."""
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        """Rank 0: the process that writes checkpoints and shows progress."""
        return self.rank == 0


def _destroy() -> None:
    if dist.is_initialized():
        dist.destroy_process_group()


def setup(model_device: torch.device) -> Context:
    """Join the process group that ``torchrun`` describes in the environment, if any.

    With ``WORLD_SIZE > 1`` and no group yet, initialises one (env:// rendezvous): NCCL on
    ``cuda:LOCAL_RANK`` when CUDA is available, gloo on the CPU otherwise; it is destroyed at
    exit. A group the caller initialised is used as it is. A single process keeps
    ``model_device``.
    """
    if not dist.is_available():
        return Context(0, 1, model_device)
    if not dist.is_initialized():
        if int(os.environ.get("WORLD_SIZE", "1")) <= 1:
            return Context(0, 1, model_device)
        backend = "nccl" if torch.cuda.is_available() else "gloo"
        if backend == "nccl":
            torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", "0")))
        dist.init_process_group(backend)
        atexit.register(_destroy)
    world_size = dist.get_world_size()
    if world_size <= 1:
        return Context(0, 1, model_device)
    if dist.get_backend() == "nccl":
        device = torch.device("cuda", torch.cuda.current_device())
    else:
        device = torch.device("cpu")
    return Context(dist.get_rank(), world_size, device)


class LossModule(nn.Module):
    """An ``nn.Module`` whose forward is ``model.training_loss``.

    DistributedDataParallel all-reduces gradients only for computations that go through its own
    ``forward``; wrapping this adapter (not the model) lets the trainer call ``training_loss``
    through DDP without the model having to route its loss through ``forward``.
    """

    def __init__(self, model: nn.Module) -> None:
        super().__init__()
        self.model = model

    def forward(
        self, batch: Sequences, generator: torch.Generator | None, options: dict[str, Any]
    ) -> Tensor:
        """``model.training_loss(batch, generator=generator, **options)``: a scalar."""
        return self.model.training_loss(batch, generator=generator, **options)


def wrap(adapter: LossModule, context: Context) -> nn.Module:
    """``adapter`` in DDP when distributed, else itself.

    Built anew whenever the set of parameters that require gradients changes (curriculum stages),
    because DDP fixes that set when it is constructed.
    """
    if not context.distributed:
        return adapter
    device_ids = [context.device.index] if context.device.type == "cuda" else None
    return nn.parallel.DistributedDataParallel(adapter, device_ids=device_ids)


def all_reduce_sum(values: Tensor, context: Context) -> Tensor:
    """The element-wise sum of ``values`` over processes (``values`` itself for one process)."""
    if not context.distributed:
        return values
    total = values.to(context.device, copy=True)
    dist.all_reduce(total, op=dist.ReduceOp.SUM)
    return total.to(values.device)


def all_gather(obj: Any, context: Context) -> list[Any]:
    """``obj`` of every process, indexed by rank (``[obj]`` for one process)."""
    if not context.distributed:
        return [obj]
    gathered: list[Any] = [None] * context.world_size
    dist.all_gather_object(gathered, obj)
    return gathered


def barrier(context: Context) -> None:
    """Wait until every process gets here (nothing for one process)."""
    if context.distributed:
        dist.barrier()
