"""Markdown sections (for ``docs/results.md``) and the concept-drift plot, beside the paper's numbers.

The paper's numbers (Liu et al., tensegrity arm, EE MAE in cm, 10-fold cross-validation) are
quoted as reported; they come from a different robot, so only the *ordering* of the filters is
comparable, not the values.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from ....plotting import new_figure, save_figure

PAPER_EE_CM = {
    "table1-imu": {"dekf": 16.38, "dpf": 13.68, "dpf-m-lrn": 12.66, "amdf": 8.99},
    "table1-all": {
        "feature-fusion": 8.35,
        "unimodal-fusion": 2.78,
        "crossmodal-fusion": 2.14,
        "amdf": 1.67,
    },
    "mask-ablation": {"amdf": 1.67, "amdf-nomask": 5.23},
}
PAPER_STEP_S = {"dekf (imu)": 0.047, "dpf (imu)": 0.060, "amdf (imu)": 0.063, "amdf (all)": 0.091}
LABELS = {
    "dekf": "dEKF",
    "dpf": "DPF",
    "dpf-m-lrn": "dPF-M-lrn",
    "denkf": "dEnKF",
    "amdf": "α-MDF",
    "amdf-nomask": "α-MDF without M~",
    "feature-fusion": "feature fusion",
    "unimodal-fusion": "unimodal fusion",
    "crossmodal-fusion": "crossmodal fusion",
    "process_model": "shared process model (pre-training)",
}
EXPERIMENT_NAMES = (
    "references",
    "table1-imu",
    "table1-all",
    "table2-subsets",
    "mask-ablation",
    "concept-drift",
    "wallclock",
)
SCALE = "For scale, the section *scores without a filter* gives the errors of holding the start pose and of the mean pose."
SECTIONS = {name: f"softrobot-{name}" for name in EXPERIMENT_NAMES}
"""The docs/results.md section of each experiment."""


def _label(name: str) -> str:
    base, _, rest = name.partition(" ")
    return LABELS.get(base, base) + (f" {rest}" if rest else "")


def _pm(row: dict, key: str) -> str:
    return f"{row[key]:.2f} ± {row[key + '_se']:.2f}"


def score_keys(row: dict) -> list[str]:
    """The scores of a result row, in its order (every key with a standard error beside it)."""
    return [key for key in row if not key.endswith("_se") and f"{key}_se" in row]


def _header(key: str, unit: str | None) -> str:
    if key == "ee_mae_cm":
        return "EE MAE (cm)"
    if key == "orientation_deg":
        return "orientation (deg)"
    if key == "position_error":
        return f"position error ({unit or 'file units'})"
    if key == "rmse":
        return "RMSE (other columns)"
    if key == "nees":
        return "NEES mean"
    if key == "nees_collapsed":
        return "collapsed steps per fold"
    return f"RMSE {key.partition('/')[2]} (rad, wrapped)"  # angle_rmse/<name>


def _source_text(payload: dict) -> str:
    """Where the data came from: the simulated arm with its sizes, or the file with its attributes.

    Results written before the harness took files have no ``source``: they are the simulated arm.
    """
    cfg, source = payload["config"], payload.get("source", {"kind": "simulated"})
    if source["kind"] == "simulated":
        return (
            f"Simulated soft arm (`docs/softrobot.md`): {payload['trials']} trials x "
            f"{cfg['steps_per_trial']} frames, {cfg['size']}x{cfg['size']} images, seed {payload['seed']}"
        )
    units = source["state_units"] or ["-"] * len(source["state_names"])
    columns = ", ".join(f"{n} ({u})" for n, u in zip(source["state_names"], units))
    modalities = ", ".join(
        f"{m} [{'x'.join(map(str, shape))}]" for m, shape in source["modalities"].items()
    )
    layout = source["layout"]
    roles = [
        f"position {', '.join(layout['position'])} ({layout['position_unit']})"
        if layout["position"]
        else "",
        f"quaternion {', '.join(layout['quaternion_wxyz'])} (w first)"
        if layout["quaternion_wxyz"]
        else "",
        f"angles {', '.join(layout['angles'])} (filtered as sin, cos)" if layout["angles"] else "",
    ]
    declared = "; ".join(r for r in roles if r) or "no roles: RMSE per column"
    cut = ""
    if source.get("trial_window"):
        stride = source.get("trial_stride") or source["trial_window"]
        cut = (
            f" (its recordings cut into trials of {source['trial_window']} steps, stride "
            f"{stride}; {source['left_out_steps']} recorded steps in shorter tails left out)"
        )
    return (
        f"Dataset file `{source['path']}`{cut}: {source['sequences']} trials x {source['steps']} steps at "
        f"{source['rate_hz']:g} Hz, modalities {modalities}; state {columns}; declared layout: "
        f"{declared}; seed {payload['seed']}"
    )


def _budget_text(cfg: dict) -> str:
    """The training budgets per model and fold: optimiser steps with optional wall-clock caps, or
    (results written before step budgets) the wall-clock seconds they had."""
    if "learned_steps" not in cfg:
        return (
            f"differentiable filters {cfg['pretrain_seconds']:.0f} s shared process-model pre-training + "
            f"{cfg['learned_seconds']:.0f} s each; α-MDF (IMU) {cfg['latent_imu_seconds']:.0f} s; "
            f"all-modality latent filters {cfg['latent_seconds']:.0f} s each"
        )
    caps = [
        f"{what} {cfg[key]:g} s"
        for what, key in (
            ("pre-training", "pretrain_seconds"),
            ("differentiable filters", "learned_seconds"),
            ("α-MDF (IMU)", "latent_imu_seconds"),
            ("all-modality latent filters", "latent_seconds"),
        )
        if cfg[key] is not None
    ]
    return (
        f"optimiser steps: differentiable filters {cfg['pretrain_steps']} shared process-model "
        f"pre-training + {cfg['learned_steps']} each; α-MDF (IMU) {cfg['latent_imu_steps']}; "
        f"all-modality latent filters {cfg['latent_steps']} each; "
        + (f"wall-clock caps {', '.join(caps)}" if caps else "no wall-clock cap")
    )


def _setup_line(payload: dict, command: str) -> str:
    cfg = payload["config"]
    train_s = sum(payload["training_seconds"].values())
    simulated = payload.get("source", {"kind": "simulated"})["kind"] == "simulated"
    scores = (
        "EE = tip position error (cm), orientation = geodesic angle (degrees)"
        if simulated
        else "scores by the file's declared layout, in its units"
    )
    return (
        f"Command: `{command}`. {_source_text(payload)}; "
        f"{cfg['folds']}-fold cross-validation by trial (a tenth of each training side for validation), "
        f"mean ± standard error over folds. Budgets per model and fold in {_budget_text(cfg)} "
        f"(batch {cfg['batch_size']}, AdamW lr {cfg['lr']}, one CPU thread; {train_s:.0f} s of training behind this run). "
        f"Scored from step 3 of every test trial. {scores[0].upper()}{scores[1:]}."
    )


def _steps_line(payload: dict, groups: tuple[str, ...]) -> str:
    """Mean optimiser steps per model over folds, from the session's training runs (if recorded)."""
    steps: dict[str, list[int]] = {}
    for key, run in payload.get("training_runs", {}).items():
        group, _, name = key.split("/")
        if group in groups:
            steps.setdefault(name, []).append(run["steps"])
    if not steps:
        return ""
    parts = [f"{_label(name)} {sum(values) / len(values):.0f}" for name, values in steps.items()]
    return (
        "Optimiser steps per model within its budget (mean over folds): " + ", ".join(parts) + "."
    )


def _claim(rows: list[dict], challenger: str, label: str, unit: str | None) -> str:
    """One sentence: does ``challenger`` have the lowest mean primary score (EE error on the arm),
    and by more than the standard errors?"""
    key = score_keys(rows[0])[0]
    by_name = {row["filter"]: row for row in rows}
    mine = by_name[challenger]
    others = [row for row in rows if row["filter"] != challenger]
    best = min(others, key=lambda row: row[key])
    margin = best[key] - mine[key]
    separated = abs(margin) > mine[f"{key}_se"] + best[f"{key}_se"]
    if margin > 0:
        verdict = "holds here" + ("" if separated else ", but within the standard errors")
    else:
        verdict = "does not hold here" + (
            "" if separated else " (the gap is within the standard errors)"
        )
    pairs = list(zip(mine["per_fold"], best["per_fold"]))
    wins = sum(a[key] < b[key] for a, b in pairs)
    what = _header(key, unit)
    return (
        f"**Paper's claim ({label}): {verdict}.** α-MDF {_pm(mine, key)} ({what}) against the best other "
        f"filter, {_label(best['filter'])}, {_pm(best, key)}; α-MDF is lower in {wins} of {len(pairs)} folds."
    )


def _score_table(rows: list[dict], paper: dict[str, float], unit: str | None) -> list[str]:
    """Rows by filter with every score; the paper's EE MAE beside them when the scores have one."""
    keys = score_keys(rows[0])
    with_paper = "ee_mae_cm" in keys
    headers = [_header(k, unit) for k in keys] + (["paper EE MAE (cm)"] if with_paper else [])
    lines = ["| filter | " + " | ".join(headers) + " |", "|---|" + "---:|" * len(headers)]
    for row in rows:
        cells = [_pm(row, k) for k in keys]
        if with_paper:
            reference = paper.get(row["filter"])
            cells.append("-" if reference is None else f"{reference:.2f}")
        lines.append(f"| {_label(row['filter'])} | " + " | ".join(cells) + " |")
    if "nees" in keys:
        lines += [
            "",
            "NEES: the mean over each fold's scored test steps of the filter's covariance against "
            "its error, in the filter's own state space (normalised, angles as (sin, cos)); a "
            "consistent filter's mean is its number of state columns. Collapsed: steps whose NEES "
            "passes the chi-square quantile 1 - 1e-6, or whose covariance is not positive definite.",
        ]
    return lines


def _unit(payload: dict) -> str | None:
    """The unit of a file's position (None for the simulated arm, whose scores are in cm)."""
    return payload.get("source", {}).get("layout", {}).get("position_unit")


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


_STEP_GROUPS = {"references": (), "table1-imu": ("imu-learned", "imu-latent")}
"""The training groups whose optimiser steps a section reports (every other: ``("all-latent",)``)."""

_TABLE1 = {
    "table1-imu": ("IMU only", "α-MDF beats every differentiable filter with IMUs only"),
    "table1-all": ("RGB + depth + IMU", "α-MDF beats every fusion baseline with all modalities"),
}
"""The title and the paper's claim of each Table 1 section."""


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
