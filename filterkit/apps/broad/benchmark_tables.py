"""The BROAD benchmark's tables: the per-group means of the rows and their Markdown tables."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from .reader import ATTRIBUTION

LABELS = {
    "ekf": "EKF (multiplicative)",
    "ukf": "UKF (error-state)",
    "dekf": "dEKF, learned R",
    "denkf": "dEnKF, learned R",
    "weighting": "per-axis weighting, learned R",
    "vqf": "VQF (online)",
    "vqf_offline": "VQF (offline)",
    "gyro": "gyro only",
}
GROUPS = ("undisturbed", "disturbed")


def summarize(
    rows: Sequence[dict], *, split: str = "test", groups: Sequence[str] = GROUPS + ("all",)
) -> list[dict]:
    """Mean of the per-trial RMSE values per (filter, group) over the trials of ``split``."""
    out = []
    names = list(dict.fromkeys(r["filter"] for r in rows))
    for name in names:
        for group in groups:
            picked = [
                r
                for r in rows
                if r["filter"] == name
                and r["split"] == split
                and (group == "all" or group in r["groups"])
            ]
            if not picked:
                continue
            out.append(
                {
                    "filter": name,
                    "group": group,
                    "trials": len(picked),
                    **{
                        k: float(np.mean([r[k] for r in picked]))
                        for k in ("total", "heading", "inclination")
                    },
                    # Standard error of the mean over the trials (0 for a single trial).
                    "total_se": float(
                        np.std([r["total"] for r in picked], ddof=1) / np.sqrt(len(picked))
                    )
                    if len(picked) > 1
                    else 0.0,
                    **{
                        k: float(np.mean([r[k] for r in picked]))
                        for k in ("total_no_offset_removal", "heading_no_offset_removal")
                        if all(k in r for r in picked)
                    },
                }
            )
    return out


def markdown_tables(rows: Sequence[dict], *, split: str = "test") -> str:
    """The group table and the per-trial table (total / heading / inclination RMSE, degrees)."""
    if not rows:
        return "(no results)\n" + ATTRIBUTION
    rate = rows[0]["rate_hz"]
    lines = [
        f"BROAD orientation error, RMSE in degrees over the movement phases ({split} trials, {rate:g} Hz, "
        "mean of per-trial RMSE with its standard error over the trials; heading offset between the earth "
        "frames removed).",
        "",
        "| filter | group | trials | total (± s.e.) | heading | inclination | total, no offset removal |",
        "|---|---|---:|---:|---:|---:|---:|",
    ]
    for s in summarize(rows, split=split):
        raw = s.get("total_no_offset_removal")
        lines.append(
            f"| {LABELS.get(s['filter'], s['filter'])} | {s['group']} | {s['trials']} | "
            f"{s['total']:.2f} ± {s['total_se']:.2f} | {s['heading']:.2f} | {s['inclination']:.2f} | "
            f"{'-' if raw is None else f'{raw:.2f}'} |"
        )
    names = list(dict.fromkeys(r["filter"] for r in rows))
    trials = list(dict.fromkeys(r["trial"] for r in rows if r["split"] == split))
    lines += ["", "Per trial, total RMSE (heading / inclination) in degrees:", ""]
    lines.append("| trial | " + " | ".join(LABELS.get(n, n) for n in names) + " |")
    lines.append("|---|" + "---:|" * len(names))
    for trial in trials:
        cells = []
        for n in names:
            hit = [r for r in rows if r["filter"] == n and r["trial"] == trial]
            cells.append(
                f"{hit[0]['total']:.2f} ({hit[0]['heading']:.2f} / {hit[0]['inclination']:.2f})"
                if hit
                else "-"
            )
        lines.append(f"| {trial} | " + " | ".join(cells) + " |")
    lines += ["", ATTRIBUTION]
    return "\n".join(lines)
