"""The pieces the experiments' sections are built of: the paper's numbers, the filters' labels,
the score cells and headers, the score table and the sentence on the paper's claim."""

from __future__ import annotations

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
