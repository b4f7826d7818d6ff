"""Markdown sections (for ``docs/results.md``) and the concept-drift plot, beside the paper's numbers.

The paper's numbers (Liu et al., tensegrity arm, EE MAE in cm, 10-fold cross-validation) are
quoted as reported; they come from a different robot, so only the *ordering* of the filters is
comparable, not the values.

The section writers are in :mod:`.report_sections`, the lines every section opens with in
:mod:`.report_setup`, the paper's numbers, the labels and the score tables in :mod:`.report_cells`.
"""

from __future__ import annotations

from pathlib import Path

from ....plotting import new_figure, save_figure
from .report_cells import LABELS as LABELS
from .report_cells import PAPER_EE_CM as PAPER_EE_CM
from .report_cells import PAPER_STEP_S as PAPER_STEP_S
from .report_cells import _label, _unit
from .report_cells import score_keys as score_keys
from .report_sections import _WRITERS, _Section
from .report_sections import SCALE as SCALE
from .report_setup import _setup_line, _steps_line

EXPERIMENT_NAMES = (
    "references",
    "table1-imu",
    "table1-all",
    "table2-subsets",
    "mask-ablation",
    "concept-drift",
    "wallclock",
)
SECTIONS = {name: f"softrobot-{name}" for name in EXPERIMENT_NAMES}
"""The docs/results.md section of each experiment."""


_STEP_GROUPS = {"references": (), "table1-imu": ("imu-learned", "imu-latent")}
"""The training groups whose optimiser steps a section reports (every other: ``("all-latent",)``)."""


def markdown(name: str, payload: dict, *, command: str, plot: str | None = None) -> str:
    """The docs/results.md section of experiment ``name`` from its payload (see :mod:`.runs`).

    ``command`` is the command line that reproduces it; ``plot`` the concept-drift figure's path
    relative to the docs folder.
    """
    rows = payload["rows"]
    unit = _unit(payload)
    steps = _steps_line(payload, _STEP_GROUPS.get(name, ("all-latent",)))
    head = [_setup_line(payload, command), "", *([steps, ""] if steps else [])]
    writer = _WRITERS.get(name)
    if writer is None:
        raise ValueError(f"name: expected one of {', '.join(SECTIONS)}, got {name!r}")
    return "\n".join(writer(_Section(name, payload, rows, unit, head, command, plot)))


def plot_concept_drift(payload: dict, path: str | Path) -> Path:
    """EE MAE (cm, ± standard error over folds) against the background blend, one line per filter; saved atomically."""
    fig, axes = new_figure(1, 1, figsize=(7, 4))
    ax = axes[0, 0]
    for label in dict.fromkeys(row["filter"] for row in payload["rows"]):
        rows = sorted(
            (row for row in payload["rows"] if row["filter"] == label), key=lambda row: row["blend"]
        )
        ax.errorbar(
            [r["blend"] for r in rows],
            [r["ee_mae_cm"] for r in rows],
            yerr=[r["ee_mae_cm_se"] for r in rows],
            marker="o",
            capsize=3,
            label=_label(label),
        )
    ax.set_xlabel("background blend (0: training wall, 1: other picture)")
    ax.set_ylabel("end-effector MAE [cm]")
    ax.set_ylim(bottom=0)
    ax.grid(alpha=0.3)
    ax.legend(fontsize="small")
    fig.tight_layout()
    return save_figure(fig, path)
