"""The report of benchmarks/amdf_learning_curves.py: its figure and its section of docs/results.md,
rendered from the saved results (the study's constants live here, shared with the script)."""

from __future__ import annotations

import json
import math
from pathlib import Path

from results_page import replace_section

ROOT = Path(__file__).resolve().parents[1]
FIGURE = ROOT / "docs" / "img" / "amdf_learning_curves.png"
# The study's protocol through the command line (saved by hand from `compare --json`, one run
# per latent filter): the check that a user's `compare` reproduces the study's numbers.
COMPARE_CHECK = ROOT / "benchmarks" / "results" / "amdf_linear_compare.json"
LATENT = ("amdf", "amdf-nomask", "latent-enkf")
STATE_SPACE = ("dattn",)
GAP_TARGET = 1.15
SEED = 7  # the seed of `compare --task linear --seed 7`, whose data this study uses


def figure(records, oracle, path):
    """Oracle gap, NEES and spread / error against the step budget, one line per filter."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    for name in (*LATENT, *STATE_SPACE):
        rows = sorted((r for r in records if r["filter"] == name), key=lambda r: r["budget"])
        if not rows:
            continue
        budgets = [r["budget"] for r in rows]
        axes[0].plot(budgets, [r["oracle_gap"] for r in rows], "o-", label=name)
        axes[1].plot(budgets, [r["nees_mean"] for r in rows], "o-", label=f"{name} mean")
        axes[1].plot(
            budgets, [r["nees_median"] for r in rows], "x:", color=axes[1].lines[-1].get_color()
        )
        axes[2].plot(budgets, [r["spread_over_error"] for r in rows], "o-", label=name)
    low, high = records[0]["nees_bounds"]
    axes[0].axhline(GAP_TARGET, color="k", ls="--", lw=0.8, label=f"target {GAP_TARGET}")
    axes[0].axhline(1.0, color="grey", lw=0.8)
    axes[1].axhspan(low, high, color="green", alpha=0.3, label="95% interval")
    axes[2].axhline(1.0, color="grey", lw=0.8)
    axes[0].set(xscale="log", yscale="log", xlabel="optimiser steps", ylabel="RMSE / KF RMSE")
    axes[1].set(
        xscale="log", yscale="log", xlabel="optimiser steps", ylabel="NEES (o mean, x median)"
    )
    axes[2].set(
        xscale="log", yscale="log", xlabel="optimiser steps", ylabel="RMS spread / RMS error"
    )
    axes[0].set_title(f"oracle gap (KF RMSE {oracle:.3f})")
    axes[1].set_title("NEES, D = 4")
    axes[2].set_title("ensemble spread / error")
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _fmt(value, digits):
    return "-" if value is None or not math.isfinite(value) else f"{value:.{digits}f}"


def ideal_nees(dim: int, members: int) -> float:
    """Mean NEES of ``members`` draws from the true Gaussian posterior, read with their own
    sample mean and covariance: ``D (E-1)/(E-D-2) (1 + 1/E)`` (E[S^-1] of a Wishart)."""
    return dim * (members - 1) / (members - dim - 2) * (1 + 1 / members)


def markdown(payload) -> str:
    """The docs/results.md section."""
    cfg = payload["protocol"]
    everything = payload["records"]
    records = [r for r in everything if r.get("seed", SEED) == SEED]
    others = [r for r in everything if r.get("seed", SEED) != SEED]
    oracle = payload["oracle"]["rmse_from_window"]
    low, high = records[0]["nees_bounds"]
    latent = payload["latent_config"]
    members = latent["ensemble_size"]
    lines = [
        "## α-MDF learning curves on the linear task",
        "",
        f"Command: `python benchmarks/amdf_learning_curves.py --write-docs` (the data of "
        f"`python -m filterkit compare --task linear --seed {SEED}`: 256 training and 25 validation "
        f"sequences of 100 steps, 32 test sequences of 200 steps; every filter from the same "
        f"initialisation, seed {SEED}; batch {cfg['batch_size']}, windows of {cfg['window']} steps, "
        f"AdamW lr {cfg['lr']} (constant), validation at steps 10, 30, 100, 300 and every 50, the "
        f"best validated model kept; wall-clock cap {cfg['train_seconds']:.0f} s per run; "
        f"{payload['threads']} thread, {payload['machine']}, shared with other jobs). Budgets are "
        f"optimiser steps. A latent filter is trained once, for its largest budget, and scored at "
        f"budget b with the best model validated up to step b: the model a run of b steps keeps "
        f"(same seed, same batches, constant rate; `--separate` retrains each budget to check). "
        f"dattn's shared process model is pre-trained for the same number of steps as the budget, "
        f"so it is retrained per budget. 'steps run' and 's' are the optimiser steps and training "
        f"seconds up to the budget. Every filter is scored on steps {latent['window']}.. of the "
        f"test sequences (the latent filters start from the auxiliary model on the first "
        f"{latent['window']} true states); the exact KF's RMSE on those steps is {oracle:.4f}. "
        f"NEES 95% interval [{low:.2f}, {high:.2f}] (D = 4); the target reads 'within twice its "
        f"interval' as a mean NEES in [{low / 2:.2f}, {2 * high:.2f}]. For reference, {members} "
        f"members drawn from the exact posterior and read with their own sample mean and "
        f"covariance give a mean NEES of {ideal_nees(4, members):.2f} (the inverse of a "
        f"{members}-member sample covariance is biased by (E-1)/(E-D-2)): a calibrated ensemble "
        f"of this size has to be wider than the posterior.",
        "",
        f"Latent configuration: `AlphaMDFConfig.cpu` (d_x {latent['latent_dim']}, E {members}, "
        f"N {latent['window']}), unroll {latent['unroll'] or 'the whole window'}, calibration "
        f"weight {latent['calibration_weight']} with a covariance floor of "
        f"{latent.get('calibration_floor', 1e-2)} of each component's squared error, latent EnKF "
        f"localisation '{latent['enkf'].get('localization', 'none')}'.",
        "",
        "What the study found and the library changed (issue 17): the calibration term's "
        "covariance floor was 1e-2 in squared state units, of the order of the posterior's "
        "smallest variances, so it calibrated S + 0.01 I while the NEES reads the sample "
        "covariance S, whose small eigenvalues carry the finite-ensemble bias above; the floor is "
        "now a thousandth of each component's squared error (`calibration_floor`). And windows of "
        "10 steps trained 7 filtered steps against 197 at test: the latent EnKF's gain reads the "
        "ensemble spread, which then grew along the test sequences, and its error with it; the "
        "study trains on windows of 30.",
        "",
        "![α-MDF learning curves](img/amdf_learning_curves.png)",
        "",
        "| filter | budget (steps) | steps run | s | best step | train loss | val loss (best) "
        "| oracle gap | NEES mean | NEES median | spread / error |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for name in (*LATENT, *STATE_SPACE):
        for r in sorted((r for r in records if r["filter"] == name), key=lambda r: r["budget"]):
            lines.append(
                f"| {name} | {r['budget']} | {r['steps']} | {r['seconds']:.0f} | {r['best_step']} "
                f"| {_fmt(r['train_loss'], 3)} | {_fmt(r['val_loss_best'], 3)} "
                f"| {r['oracle_gap']:.3f} | {_fmt(r['nees_mean'], 2)} | {_fmt(r['nees_median'], 2)} "
                f"| {r['spread_over_error']:.2f} |"
            )
    lines += ["", *verdicts(records, low, high)]
    if others:
        lines += [
            "",
            "Other seeds (other training, validation and test draws of the same system; "
            "`--seed S`; each seed's oracle gap is against the KF on its own test data):",
            "",
            "| filter | seed | budget (steps) | s | best step | oracle gap | NEES mean | NEES median "
            "| spread / error |",
            "|---|---:|---:|---:|---:|---:|---:|---:|---:|",
        ]
        for r in sorted(others, key=lambda r: (r["filter"], r["seed"], r["budget"])):
            lines.append(
                f"| {r['filter']} | {r['seed']} | {r['budget']} | {r['seconds']:.0f} "
                f"| {r['best_step']} | {r['oracle_gap']:.3f} | {_fmt(r['nees_mean'], 2)} "
                f"| {_fmt(r['nees_median'], 2)} | {r['spread_over_error']:.2f} |"
            )
    return "\n".join(lines)


def verdicts(records, low, high) -> list[str]:
    """The issue's targets, each met or not, from the recorded numbers."""
    out = []
    by = {}
    for r in records:
        by.setdefault(r["filter"], []).append(r)
    for name in (*LATENT, *STATE_SPACE):
        rows = sorted(by.get(name, []), key=lambda r: r["budget"])
        if not rows:
            continue
        best = min(rows, key=lambda r: r["oracle_gap"])
        gaps = [r["oracle_gap"] for r in rows]
        monotone = all(b <= a for a, b in zip(gaps, gaps[1:]))
        calibrated = [r["budget"] for r in rows if low / 2 <= r["nees_mean"] <= 2 * high]
        met = [r["budget"] for r in rows if r["oracle_gap"] <= GAP_TARGET]
        out.append(
            f"* **{name}**: smallest gap {best['oracle_gap']:.3f} at {best['budget']} steps; gap <= "
            f"{GAP_TARGET} at budgets {met or 'none'}; test error non-increasing with the budget: "
            f"{'yes' if monotone else 'no'}; mean NEES in [{low / 2:.2f}, {2 * high:.2f}] "
            f"at budgets {calibrated or 'none'} (median NEES at the largest budget "
            f"{_fmt(rows[-1]['nees_median'], 2)})."
        )
    amdf = {r["budget"]: r["oracle_gap"] for r in by.get("amdf", [])}
    swap = {r["budget"]: r["oracle_gap"] for r in by.get("latent-enkf", [])}
    common = sorted(set(amdf) & set(swap))
    if common:
        pairs = ", ".join(f"{b}: {swap[b]:.3f} vs {amdf[b]:.3f}" for b in common)
        level = [b for b in common if swap[b] <= amdf[b]]
        out.append(
            f"* **latent EnKF swap against amdf** (gap by budget, latent-enkf vs amdf): {pairs}; "
            f"as good or better at budgets {level or 'none'}."
        )
    return out


def compare_check_text() -> str:
    """The docs lines on the study's protocol run through ``compare`` (empty without the file)."""
    if not COMPARE_CHECK.exists():
        return ""
    check = json.loads(COMPARE_CHECK.read_text())
    parts = []
    for name, run in check["runs"].items():
        rows = {r["filter"]: r for r in run["results"]}
        steps = run["training"]["per_fold"][0][name]
        parts.append(
            f"{name} RMSE {rows[name]['rmse']:.4f} against the KF's {rows['kf']['rmse']:.4f} "
            f"(gap {rows[name]['rmse'] / rows['kf']['rmse']:.3f}, NEES mean {rows[name]['nees']:.2f}; "
            f"{steps['steps']} steps, best step {steps['best_step']}, {steps['seconds']:.0f} s)"
        )
    command = check["command"].replace("{filter}", "F")
    return (
        "\n\nThe same protocol through the command line, as a user runs it (`"
        + command
        + "`, F each latent filter; every step of the test sequences scored): "
        + "; ".join(parts)
        + "."
    )


def write_docs(payload, write: bool) -> None:
    """The figure, and the docs section (printed; written into docs/results.md when ``write``)."""
    main_records = [r for r in payload["records"] if r.get("seed", SEED) == SEED]
    if not main_records:
        return
    figure(main_records, payload["oracle"]["rmse_from_window"], FIGURE)
    text = markdown(payload) + compare_check_text()
    print(text)
    if write:
        replace_section(ROOT / "docs" / "results.md", "amdf-learning-curves", text)
