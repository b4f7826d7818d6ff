"""The writers of the experiments' sections: one per experiment, each the Markdown lines of its
section from a :class:`_Section` (what every writer reads), and :data:`_WRITERS`, the writer of each."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from .report_cells import (
    PAPER_EE_CM,
    PAPER_STEP_S,
    _claim,
    _header,
    _label,
    _pm,
    _score_table,
    score_keys,
)

SCALE = "For scale, the section *scores without a filter* gives the errors of holding the start pose and of the mean pose."


@dataclass(frozen=True)
class _Section:
    """What every section's writer reads: the experiment ``name``, its ``payload`` and ``rows``,
    the file's position ``unit`` (None for the simulated arm), the ``head`` lines the section
    opens with, the reproducing ``command`` and the concept-drift ``plot`` (or None)."""

    name: str
    payload: dict
    rows: list[dict]
    unit: str | None
    head: list[str]
    command: str
    plot: str | None


_TABLE1 = {
    "table1-imu": ("IMU only", "α-MDF beats every differentiable filter with IMUs only"),
    "table1-all": ("RGB + depth + IMU", "α-MDF beats every fusion baseline with all modalities"),
}
"""The title and the paper's claim of each Table 1 section."""


def _references_lines(section: _Section) -> list[str]:
    """The scores without a filter: the held start pose and the mean training pose."""
    return [
        "## Soft robot: scores without a filter (for scale)",
        "",
        *section.head,
        "The true pose at step 2 (the last one the filters are given) held to the end of the trial, and "
        "the mean pose of the fold's training trials. A filter that learned anything beats both.",
        "",
        *_score_table(section.rows, {}, section.unit),
    ]


def _table1_lines(section: _Section) -> list[str]:
    """A Table 1 section: the scores beside the paper's and a verdict on the paper's claim."""
    title, claim = _TABLE1[section.name]
    rows, unit = section.rows, section.unit
    return [
        f"## Soft robot, Table 1: {title}",
        "",
        *section.head,
        *_score_table(rows, PAPER_EE_CM[section.name], unit),
        "",
        _claim(rows, "amdf", claim, unit),
        "",
        SCALE,
    ]


def _mask_ablation_lines(section: _Section) -> list[str]:
    """α-MDF with and without the attention mask, and the ratio of their primary scores."""
    rows, unit = section.rows, section.unit
    by_name = {row["filter"]: row for row in rows}
    key = score_keys(rows[0])[0]
    ratio = by_name["amdf-nomask"][key] / by_name["amdf"][key]
    return [
        "## Soft robot: the attention mask ablation (all modalities)",
        "",
        *section.head,
        *_score_table(rows, PAPER_EE_CM[section.name], unit),
        "",
        f"Without the mask the {_header(key, unit)} is {ratio:.2f}x that with it "
        "(paper, EE error: 5.23 / 1.67 = 3.13x).",
    ]


def _subsets_lines(section: _Section) -> list[str]:
    """Table 2: one α-MDF tested with each subset of the modalities, a row per subset."""
    keys = score_keys(section.rows[0])
    lines = [
        "## Soft robot, Table 2: α-MDF with each modality subset",
        "",
        *section.head,
        f"One α-MDF per fold, trained on all modalities with modality dropout {section.payload['modality_dropout']}, "
        "tested with the other modalities masked out.",
        "",
        "| modalities | " + " | ".join(_header(k, section.unit) for k in keys) + " |",
        "|---|" + "---:|" * len(keys),
    ]
    for row in section.rows:
        lines.append(
            f"| {' + '.join(row['modalities'])} | " + " | ".join(_pm(row, k) for k in keys) + " |"
        )
    return lines


def _concept_drift_lines(section: _Section) -> list[str]:
    """EE MAE per filter (rows) and background blend (columns), and the figure when given."""
    rows = section.rows
    blends = sorted({row["blend"] for row in rows})
    filters = list(dict.fromkeys(row["filter"] for row in rows))
    cell = {(row["filter"], row["blend"]): row for row in rows}
    lines = [
        "## Soft robot: concept drift (background blend)",
        "",
        *section.head,
        "Models trained on the default wall (blend 0), tested on the same test trials re-rendered with "
        f"the wall blended towards picture {section.payload['background_seed']} (`docs/softrobot.md`). EE MAE (cm):",
        "",
        "| filter | " + " | ".join(f"blend {b:g}" for b in blends) + " |",
        "|---|" + "---:|" * len(blends),
    ]
    for label in filters:
        lines.append(
            f"| {_label(label)} | "
            + " | ".join(_pm(cell[label, b], "ee_mae_cm") for b in blends)
            + " |"
        )
    if section.plot:
        lines += ["", f"![EE error against the background blend]({section.plot})"]
    return lines


def _wallclock_lines(section: _Section) -> list[str]:
    """Milliseconds per step of every trained model, and their ratios to the dEKF's beside the
    paper's; it has its own setup line (timing, not training), so it leaves out the head."""
    payload = section.payload
    lines = [
        "## Soft robot: wall-clock per step",
        "",
        f"Command: `{section.command}`. The trained models of fold 0, batch 1, {payload['steps']} steps per call "
        f"(encoders, filtering and decoding), {payload['threads']} thread(s), all filters timed in interleaved "
        "rounds (order reversed every other round, `benchmarks/_timing.py`'s `interleaved`); ratios against the dEKF "
        "of the same run. The paper's times are on its own hardware (GPU); compare the ratios.",
        "",
        "| filter (modalities) | best ms / step | median ms / step | vs dEKF (best) | paper s / step | paper vs dEKF |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for row in section.rows:
        paper = PAPER_STEP_S.get(row["filter"])
        ref = (
            "- | -" if paper is None else f"{paper:.3f} | {paper / PAPER_STEP_S['dekf (imu)']:.2f}"
        )
        lines.append(
            f"| {_label(row['filter'])} | {1e3 * row['best_s']:.2f} | {1e3 * row['median_s']:.2f} | "
            f"{row['vs_dekf_best']:.2f} | {ref} |"
        )
    return lines


_WRITERS: dict[str, Callable[[_Section], list[str]]] = {
    "references": _references_lines,
    "table1-imu": _table1_lines,
    "table1-all": _table1_lines,
    "table2-subsets": _subsets_lines,
    "mask-ablation": _mask_ablation_lines,
    "concept-drift": _concept_drift_lines,
    "wallclock": _wallclock_lines,
}
"""The writer of each experiment's section: its lines from a :class:`_Section`."""
