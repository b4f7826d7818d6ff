"""Figures for α-MDF runs: where the attention goes, and the decoded trajectory with its spread.

Matplotlib is imported lazily (plotting is optional at run time); figures are written atomically.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from torch import Tensor

from ..plotting import new_figure, save_figure
from ..result import FilterResult


def plot_attention(
    result: FilterResult,
    path: str | Path,
    *,
    blocks: Sequence[str],
    sequence: int = 0,
    dt: float = 1.0,
    masks: dict[str, Tensor] | None = None,
) -> Path:
    """Stacked areas of the accumulated attention per block (state and each modality) over time.

    ``result.diagnostics['attention_accumulated']`` [B, T, M+1] is the share of the weights on
    each block, averaged over the latent indices (the rows sum to 1); ``blocks`` names them
    (``gain.block_names``). Steps where a modality was hidden are shaded below the areas when
    ``masks`` (default ``result.masks``) say so.
    """
    if "attention_accumulated" not in result.diagnostics:
        raise ValueError(
            "result: expected diagnostics['attention_accumulated'] (a run with the attention gain)"
        )
    shares = (
        result.diagnostics["attention_accumulated"][sequence].detach().cpu().float()
    )  # [T, M+1]
    if shares.shape[-1] != len(blocks):
        raise ValueError(f"blocks: expected {shares.shape[-1]} names, got {list(blocks)}")
    steps = shares.shape[0]
    time = [t * dt for t in range(steps)]
    fig, axes = new_figure(1, 1, figsize=(8, 3))
    ax = axes[0, 0]
    ax.stackplot(time, shares.T.numpy(), labels=list(blocks), alpha=0.85)
    masks = result.masks if masks is None else masks
    for row, name in enumerate(blocks[1:]):
        if name in masks:
            hidden = (~masks[name][sequence]).cpu()
            for t in hidden.nonzero().flatten().tolist():
                ax.axvspan(
                    t * dt - 0.5 * dt,
                    t * dt + 0.5 * dt,
                    ymin=0,
                    ymax=0.03,
                    color=f"C{row + 1}",
                    alpha=0.6,
                    lw=0,
                )
    ax.set_ylim(0, 1)
    ax.set_xlim(time[0], time[-1] if steps > 1 else time[0] + dt)
    ax.set_ylabel("accumulated attention")
    ax.set_xlabel("time [s]" if dt != 1.0 else "step")
    ax.legend(loc="upper right", fontsize="small", ncol=len(blocks))
    fig.tight_layout()
    return save_figure(fig, path)


def plot_decoded(
    result: FilterResult,
    path: str | Path,
    *,
    truth: Tensor | None = None,
    sequence: int = 0,
    state_names: Sequence[str] | None = None,
    dt: float = 1.0,
) -> Path:
    """One panel per state dimension: the decoded mean, the members' 5-95 % band and ±2σ, and the truth.

    ``result.members`` [B, T, E, D] are the decoded ensemble members (as :class:`AlphaMDF` returns);
    ``truth`` [B, T, D] is optional.
    """
    import torch

    mean = result.means[sequence].detach().cpu().float()
    dim = mean.shape[-1]
    time = torch.arange(mean.shape[0]) * dt
    fig, axes = new_figure(dim, 1, sharex=True)
    members = None if result.members is None else result.members[sequence].detach().cpu().float()
    std = (
        result.covariances[sequence]
        .detach()
        .cpu()
        .float()
        .diagonal(dim1=-2, dim2=-1)
        .clamp_min(0)
        .sqrt()
    )
    for d in range(dim):
        ax = axes[d, 0]
        if truth is not None:
            ax.plot(
                time, truth[sequence, :, d].detach().cpu(), color="black", lw=1.5, label="truth"
            )
        (line,) = ax.plot(time, mean[:, d], lw=1.2, label="decoded mean")
        if members is not None:
            low = members[:, :, d].quantile(0.05, dim=1)
            high = members[:, :, d].quantile(0.95, dim=1)
            ax.fill_between(
                time, low, high, color=line.get_color(), alpha=0.25, lw=0, label="members 5-95 %"
            )
        ax.fill_between(
            time,
            mean[:, d] - 2 * std[:, d],
            mean[:, d] + 2 * std[:, d],
            color=line.get_color(),
            alpha=0.1,
            lw=0,
            label="±2σ",
        )
        ax.set_ylabel(state_names[d] if state_names else f"x[{d}]")
    axes[-1, 0].set_xlabel("time [s]" if dt != 1.0 else "step")
    axes[0, 0].legend(loc="upper right", fontsize="small", ncol=4)
    fig.tight_layout()
    return save_figure(fig, path)
