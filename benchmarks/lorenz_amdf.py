"""α-MDF on the Lorenz benchmark: given neither F nor h, it learns its latent process model,
encoder and decoder from the training sequences (standardised), under the library's latent
protocol, and is started from the first N true states of each test sequence."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from lorenz_scores import scores
from torch import Tensor

from filterkit.amdf import AlphaMDFConfig
from filterkit.protocol import ProtocolConfig, run_latent_filter, train_latent_filters
from filterkit.sequences import Sequences
from filterkit.tasks import Task

AMDF_BATCH = 8
"""α-MDF's batch (the latent protocol's CPU batch of ``amdf_pendulum.py``): one optimiser step
at batch 30 of full sequences took 1.8 s on this machine, 300 of them 9 minutes a level."""


@dataclass(frozen=True)
class Standardiser:
    """Per-component mean and std [3] of the training states and observations: α-MDF's
    networks see standardised values (the library's dataset path does the same for every
    learned filter); the observations' angle columns stay in radians, read as (sin, cos)."""

    state_mean: Tensor
    state_std: Tensor
    obs_mean: Tensor
    obs_std: Tensor

    @classmethod
    def fit(cls, train: Sequences, angles: tuple[int, ...]) -> Standardiser:
        states, obs = train.states.reshape(-1, 3), train.observations["y"].reshape(-1, 3)
        obs_mean, obs_std = obs.mean(dim=0), obs.std(dim=0)
        obs_mean[list(angles)], obs_std[list(angles)] = 0.0, 1.0
        return cls(states.mean(dim=0), states.std(dim=0), obs_mean, obs_std)

    def apply(self, data: Sequences) -> Sequences:
        """``data`` [B, T, 3] standardised."""
        return Sequences(
            (data.states - self.state_mean) / self.state_std,
            {"y": (data.observations["y"] - self.obs_mean) / self.obs_std},
        )

    def restore(self, means: Tensor, covariances: Tensor) -> tuple[Tensor, Tensor]:
        """Means [B, T, 3] and covariances [B, T, 3, 3] back in state units."""
        scale = self.state_std.outer(self.state_std)
        return means * self.state_std + self.state_mean, covariances * scale


def amdf_config(task: Task) -> AlphaMDFConfig:
    """α-MDF's CPU preset for the Lorenz task, the azimuth (spherical variant) declared."""
    return AlphaMDFConfig.cpu(3, {"y": 3}).with_options(observation_angles=task.observation_angles)


def amdf_protocol(steps: int, seed: int) -> ProtocolConfig:
    """The latent protocol at this benchmark's budget: ``steps`` optimiser steps (no wall-clock
    cap), full 100-step sequences, lr 1e-3 as the other rows, batch :data:`AMDF_BATCH`."""
    return ProtocolConfig(
        train_seconds=None,
        pretrain_seconds=None,
        train_steps=steps,
        batch_size=AMDF_BATCH,
        window=100,
        lr=1e-3,
        seed=seed,
    )


def run_amdf(task: Task, splits, *, steps: int, seed: int) -> dict:
    """α-MDF trained on the standardised training split, scored on the test steps N..."""
    config = amdf_config(task)
    scaler = Standardiser.fit(splits.train, config.observation_angles.get("y", ()))
    records: dict = {}
    model = train_latent_filters(
        ["amdf"],
        config,
        scaler.apply(splits.train),
        scaler.apply(splits.validation),
        amdf_protocol(steps, seed),
        records=records,
    )["amdf"].eval()
    with torch.no_grad():
        out, rest = run_latent_filter(
            model, scaler.apply(splits.test), generator=torch.Generator().manual_seed(seed)
        )
    means, covariances = scaler.restore(out.means, out.covariances)
    return {
        "training": {**records["amdf"], "warmup_steps": 0, "batch_size": AMDF_BATCH},
        "config": config.to_dict(),
        **scores(means, covariances, splits.test.states[:, config.window :], "_from"),
        "step_ms": out.step_time_s * 1e3,
    }
