"""Trains a toy linear regression under torchrun; run by tests/test_training_ddp.py.

Usage: ``python -m torch.distributed.run --nproc_per_node=2 --standalone tests/ddp_script.py OUT``.
Every rank writes ``OUT/rank<r>.pt``: its initial parameters, those after the curriculum stage
(10 steps training only ``readout.weight``) and at the end, the first training batch it saw and
its history, and the final parameters of the same run paused after 20 steps and resumed by a
fresh trainer; rank 0 alone writes the checkpoints to ``OUT/models/linear`` and ``.../resumed``.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import torch
from torch import nn

from filterkit.sequences import Sequences
from filterkit.training import TrainConfig, Trainer, mse_loss


class LinearRegression(nn.Module):
    """Predicts the state [B, W, 2] from the observation [B, W, 3] with one affine map."""

    def __init__(self, *, observation_dim: int = 3, state_dim: int = 2) -> None:
        super().__init__()
        self.observation_dim, self.state_dim = observation_dim, state_dim
        self.readout = nn.Linear(observation_dim, state_dim)
        self.first_batch: torch.Tensor | None = None

    def training_loss(
        self, batch: Sequences, *, generator: torch.Generator | None = None, **options: object
    ) -> torch.Tensor:
        if self.training and self.first_batch is None:
            self.first_batch = batch.states.detach().clone()
        return mse_loss(self.readout(batch.observations["z"]), batch.states)

    def config(self) -> dict:
        return {"observation_dim": self.observation_dim, "state_dim": self.state_dim}


def synthetic(batch: int, steps: int, *, seed: int) -> Sequences:
    generator = torch.Generator().manual_seed(seed)
    states = torch.randn(batch, steps, 2, generator=generator)
    mixing = torch.tensor([[1.0, 0.0], [0.5, -1.0], [0.0, 2.0]])
    observations = states @ mixing.T + 0.05 * torch.randn(batch, steps, 3, generator=generator)
    return Sequences(states=states, observations={"z": observations})


def main(out: Path) -> None:
    rank = int(os.environ["RANK"])
    # A different initialisation on each rank: DDP must start every rank from rank 0's weights.
    torch.manual_seed(rank)
    model = LinearRegression()
    config = TrainConfig(
        lr=0.05,
        max_steps=40,
        batch_size=4,
        window=8,
        val_every=10,
        progress=False,
        curriculum=[{"steps": 10, "trainable": ["readout.weight"]}],
    )
    trainer = Trainer(
        model, config, checkpoint_dir=out / "models" / "linear", data_fingerprint="toy"
    )
    assert trainer.context.world_size == 2 and trainer.context.rank == rank
    initial = {k: v.detach().clone() for k, v in model.state_dict().items()}
    train, val = synthetic(32, 30, seed=0), synthetic(5, 30, seed=1)
    # Pause at the end of the curriculum stage to look at what it froze, then go on.
    trainer.fit(train, val, stop_after=10)
    after_stage = {k: v.detach().clone() for k, v in model.state_dict().items()}
    history = trainer.fit(train, val)

    # The same run again, interrupted after 20 steps and resumed from disk by a fresh trainer.
    resumed_dir = out / "models" / "resumed"
    torch.manual_seed(rank)
    Trainer(LinearRegression(), config, checkpoint_dir=resumed_dir).fit(train, val, stop_after=20)
    resumed = LinearRegression()
    Trainer(resumed, config, checkpoint_dir=resumed_dir).fit(train, val, resume=True)
    torch.save(
        {
            "initial": initial,
            "after_stage": after_stage,
            "parameters": {k: v.detach() for k, v in model.state_dict().items()},
            "resumed": {k: v.detach() for k, v in resumed.state_dict().items()},
            "first_batch": model.first_batch,
            "history": history.to_dict(),
        },
        out / f"rank{rank}.pt",
    )


if __name__ == "__main__":
    main(Path(sys.argv[1]))
