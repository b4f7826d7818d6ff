"""Matplotlib figures for filtered trajectories (imported lazily: plotting is optional at run time)."""

from __future__ import annotations

from pathlib import Path

from .atomic import atomic_path
from .result import FilterResult
from .sequences import Sequences


def plot_trajectories(
    data: Sequences,
    results: dict[str, FilterResult],
    path: str | Path,
    *,
    sequence: int = 0,
    state_names: tuple[str, ...] | None = None,
    dt: float = 1.0,
) -> Path:
    """One panel per state dimension: truth, each filter's mean and its ±2σ band; saved to ``path``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import torch

    dim = data.states.shape[-1]
    time = torch.arange(data.steps) * dt
    fig, axes = plt.subplots(dim, 1, figsize=(8, 2.2 * dim), sharex=True, squeeze=False)
    for d in range(dim):
        ax = axes[d, 0]
        ax.plot(time, data.states[sequence, :, d].cpu(), color="black", lw=1.5, label="truth")
        for name, res in results.items():
            mean = res.means[sequence, :, d].detach().cpu()
            std = res.covariances[sequence, :, d, d].detach().clamp_min(0).sqrt().cpu()
            (line,) = ax.plot(time, mean, lw=1, label=name)
            ax.fill_between(time, mean - 2 * std, mean + 2 * std, color=line.get_color(), alpha=0.12)
        ax.set_ylabel(state_names[d] if state_names else f"x[{d}]")
    axes[-1, 0].set_xlabel("time [s]" if dt != 1.0 else "step")
    axes[0, 0].legend(loc="upper right", fontsize="small", ncol=3)
    fig.tight_layout()
    try:
        with atomic_path(path) as temporary:
            fig.savefig(temporary, dpi=110)
    finally:
        plt.close(fig)
    return Path(path)
