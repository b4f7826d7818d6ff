"""Matplotlib figures for filtered trajectories (imported lazily: plotting is optional at run time).

Figures are built with ``matplotlib.figure.Figure`` rather than pyplot, so saving a plot never
switches the session's backend (notebooks keep showing figures inline) and needs no display.
"""

from __future__ import annotations

from pathlib import Path

from .atomic import atomic_path
from .result import FilterResult
from .sequences import Sequences


def new_figure(rows: int, cols: int = 1, **subplots):
    """``(figure, axes [rows, cols])`` without pyplot; ``subplots`` go to ``Figure.subplots``."""
    from matplotlib.figure import Figure

    figsize = subplots.pop("figsize", (8, 2.2 * rows))
    fig = Figure(figsize=figsize)
    return fig, fig.subplots(rows, cols, squeeze=False, **subplots)


def save_figure(fig, path: str | Path, *, dpi: int = 110) -> Path:
    """Save ``fig`` to ``path`` atomically (no half-written image on failure)."""
    with atomic_path(path) as temporary:
        fig.savefig(temporary, dpi=dpi)
    return Path(path)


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
    import torch

    dim = data.states.shape[-1]
    time = torch.arange(data.steps) * dt
    fig, axes = new_figure(dim, 1, sharex=True)
    for d in range(dim):
        ax = axes[d, 0]
        ax.plot(time, data.states[sequence, :, d].cpu(), color="black", lw=1.5, label="truth")
        for name, res in results.items():
            mean = res.means[sequence, :, d].detach().cpu()
            (line,) = ax.plot(time, mean, lw=1, label=name)
            if res.covariances is None:  # a filter that reports no covariance: no band
                continue
            std = res.covariances[sequence, :, d, d].detach().clamp_min(0).sqrt().cpu()
            ax.fill_between(
                time, mean - 2 * std, mean + 2 * std, color=line.get_color(), alpha=0.12
            )
        ax.set_ylabel(state_names[d] if state_names else f"x[{d}]")
    axes[-1, 0].set_xlabel("time [s]" if dt != 1.0 else "step")
    axes[0, 0].legend(loc="upper right", fontsize="small", ncol=3)
    fig.tight_layout()
    return save_figure(fig, path)
