"""Learning curves of the latent α-MDF filter on the linear task; writes its section of docs/results.md.

For every step budget (optimiser steps; wall-clock only as a cap) each filter is trained from the
same initialisation under the library's protocol (:func:`filterkit.protocol.train_latent_filters`
for amdf, amdf-nomask and latent-enkf; :func:`filterkit.protocol.train_learned_filters` for dattn,
the attention gain in state space) and scored on the test data of
``python -m filterkit compare --task linear --seed 7``: oracle gap (RMSE / exact KF RMSE over the
same steps), NEES (mean and median against the 95% interval), training and validation loss of the
kept model, and the ensemble spread against the error.

    python benchmarks/amdf_learning_curves.py --write-docs
    python benchmarks/amdf_learning_curves.py --filters amdf --budgets 3000 --write-docs  # add runs

Runs are merged into benchmarks/results/amdf_learning_curves.json by (filter, budget), so a
long budget can be added in a later run (each run should stay under ~15 minutes on one thread).
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import time
from contextlib import contextmanager
from dataclasses import asdict
from pathlib import Path

import torch
from results_page import replace_section

import filterkit.protocol as protocol_module
from filterkit.atomic import write_json_atomic
from filterkit.compare import latent_config_for, learned_setup_for
from filterkit.metrics import chi2_bounds, nees_summary, rmse
from filterkit.protocol import (
    ProtocolConfig,
    evaluation_view,
    run_latent_filter,
    train_latent_filters,
    train_learned_filters,
)
from filterkit.registry import FilterOptions, make_filter
from filterkit.tasks import get_task

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results" / "amdf_learning_curves.json"
FIGURE = ROOT / "docs" / "img" / "amdf_learning_curves.png"
LATENT = ("amdf", "amdf-nomask", "latent-enkf")
STATE_SPACE = ("dattn",)
GAP_TARGET = 1.15
SEED = 7  # the seed of `compare --task linear --seed 7`, whose data this study uses


class RecordingTrainer(protocol_module.Trainer):
    """The protocol's trainer, unchanged, keeping each run's history for the study."""

    histories: list = []

    def fit(self, *args, **kwargs):
        """Train as :class:`~filterkit.training.Trainer` does and record the history."""
        history = super().fit(*args, **kwargs)
        RecordingTrainer.histories.append(history)
        return history


@contextmanager
def recorded_histories():
    """Within the block the protocol trains with :class:`RecordingTrainer`; yields its histories."""
    original = protocol_module.Trainer
    RecordingTrainer.histories = []
    protocol_module.Trainer = RecordingTrainer
    try:
        yield RecordingTrainer.histories
    finally:
        protocol_module.Trainer = original


def datasets(task):
    """Training, validation and test sequences exactly as ``compare`` draws them for ``SEED``."""
    test = task.sample(32, 200, seed=SEED)
    train = task.sample(256, 100, seed=10_000 + 2 * SEED)
    val = task.sample(25, 100, seed=10_001 + 2 * SEED)
    return train, val, test


def scores(means, covariances, truth, oracle_rmse):
    """Gap, NEES (mean, median, collapsed, bounds) and spread / error of one filter's output."""
    error = (means - truth).square().sum(-1)  # [B, T]
    spread = covariances.diagonal(dim1=-2, dim2=-1).sum(-1)  # trace of the covariance
    low, high = chi2_bounds(truth.shape[-1], truth.shape[0] * truth.shape[1])
    nees = nees_summary(truth, means, covariances)
    value = float(rmse(means, truth))
    return {
        "rmse": value,
        "oracle_gap": value / oracle_rmse,
        "nees_mean": nees["mean"],
        "nees_median": nees["median"],
        "nees_collapsed": nees["collapsed"],
        "nees_bounds": [float(low), float(high)],
        "rms_error": float(error.mean().sqrt()),
        "rms_spread": float(spread.mean().sqrt()),
        "spread_over_error": float(spread.mean().sqrt() / error.mean().sqrt()),
    }


def train_one(name, budget, task, train, val, cfg, latent_config):
    """Train ``name`` for ``budget`` steps; returns the model and the histories of its runs."""
    with recorded_histories() as histories:
        start = time.perf_counter()
        if name in LATENT:
            model = train_latent_filters([name], latent_config, train, val, cfg)[name]
        else:
            model = train_learned_filters([name], learned_setup_for(task), train, val, cfg)[name]
            model = evaluation_view(model, cfg)
        seconds = time.perf_counter() - start
    return model, list(histories), seconds


def run(name, budget, task, data, cfg, latent_config, oracle):
    """One (filter, budget) record."""
    train, val, test = data
    model, histories, seconds = train_one(name, budget, task, train, val, cfg, latent_config)
    window = latent_config.window
    generator = torch.Generator().manual_seed(SEED)
    with torch.no_grad():
        if name in LATENT:
            out, truth = run_latent_filter(model, test, generator=generator)
            means, covariances = out.means, out.covariances
        else:
            out = model(
                test.observations, initial=task.initial, actions=test.actions, generator=generator
            )
            means, covariances = out.means[:, window:], out.covariances[:, window:]
            truth = test.window(window, test.steps)
    history = histories[-1]  # the filter's own run (dattn's first is the process pre-training)
    recent = history.loss[-10:]
    record = {
        "filter": name,
        "budget": budget,
        "steps": history.step[-1] if history.step else 0,
        "seconds": seconds,
        "stopped": history.stopped,
        "best_step": history.best_step,
        "train_loss": sum(recent) / len(recent),
        "val_loss_best": history.best_val_loss,
        "val_loss_last": history.val_loss[-1] if history.val_loss else None,
        **scores(means, covariances, truth.states, oracle),
    }
    if len(histories) > 1:
        record["pretrain_steps"] = histories[0].step[-1] if histories[0].step else 0
    return record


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


def markdown(payload) -> str:
    """The docs/results.md section."""
    cfg, records = payload["protocol"], payload["records"]
    oracle = payload["oracle"]["rmse_from_window"]
    low, high = records[0]["nees_bounds"]
    lines = [
        "## α-MDF learning curves on the linear task",
        "",
        f"Command: `python benchmarks/amdf_learning_curves.py --write-docs` (the data of "
        f"`python -m filterkit compare --task linear --seed {SEED}`: 256 training and 25 validation "
        f"sequences of 100 steps, 32 test sequences of 200 steps; one run per filter and budget from "
        f"the same initialisation, seed {cfg['seed']}; batch {cfg['batch_size']}, windows of "
        f"{cfg['window']} steps, AdamW lr {cfg['lr']}, validation every 50 steps and the best "
        f"validated model kept; wall-clock cap {cfg['train_seconds']:.0f} s per run; "
        f"{payload['threads']} thread, {payload['machine']}). Budgets are optimiser steps of each "
        f"filter (dattn's shared process model is pre-trained for the same number of steps). "
        f"Every filter is scored on steps {payload['latent_config']['window']}.. of the test "
        f"sequences (the latent filters start from the auxiliary model on the first "
        f"{payload['latent_config']['window']} true states); the exact KF's RMSE on those steps "
        f"is {oracle:.4f}. NEES 95% interval [{low:.2f}, {high:.2f}] (D = 4).",
        "",
        f"Latent configuration: `AlphaMDFConfig.cpu` (d_x {payload['latent_config']['latent_dim']}, "
        f"E {payload['latent_config']['ensemble_size']}, N {payload['latent_config']['window']}), "
        f"unroll {payload['latent_config']['unroll'] or 'the whole window'}, calibration weight "
        f"{payload['latent_config']['calibration_weight']}.",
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
    return "\n".join(lines)


def verdicts(records, low, high) -> list[str]:
    """The issue's targets, each met or not, from the recorded numbers."""
    out = []
    by = {}
    for r in records:
        by.setdefault(r["filter"], []).append(r)
    for name, rows in by.items():
        rows.sort(key=lambda r: r["budget"])
        best = min(rows, key=lambda r: r["oracle_gap"])
        gaps = [r["oracle_gap"] for r in rows]
        monotone = all(b <= a for a, b in zip(gaps, gaps[1:]))
        width = high - low
        calibrated = [
            r["budget"] for r in rows if low - width / 2 <= r["nees_mean"] <= high + width / 2
        ]
        met = [r["budget"] for r in rows if r["oracle_gap"] <= GAP_TARGET]
        out.append(
            f"* **{name}**: smallest gap {best['oracle_gap']:.3f} at {best['budget']} steps; gap <= "
            f"{GAP_TARGET} at budgets {met or 'none'}; test error non-increasing with the budget: "
            f"{'yes' if monotone else 'no'}; NEES mean within twice its interval "
            f"at budgets {calibrated or 'none'} (median NEES at the largest budget "
            f"{_fmt(rows[-1]['nees_median'], 2)})."
        )
    return out


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--filters", default=",".join((*LATENT, *STATE_SPACE)))
    parser.add_argument("--budgets", default="10,30,100,300,1000")
    parser.add_argument("--batch-size", type=int, default=16)
    parser.add_argument("--window", type=int, default=10)
    parser.add_argument("--max-seconds", type=float, default=600.0, help="wall-clock cap per run")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--fresh", action="store_true", help="drop the saved records first")
    parser.add_argument("--write-docs", action="store_true")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    filters = args.filters.split(",")
    unknown = set(filters) - set(LATENT) - set(STATE_SPACE)
    if unknown:
        parser.error(
            f"--filters: expected some of {', '.join((*LATENT, *STATE_SPACE))}, got {sorted(unknown)}"
        )
    budgets = [int(b) for b in args.budgets.split(",")]
    task = get_task("linear")
    data = train, val, test = datasets(task)
    latent_config = latent_config_for(task)
    window = latent_config.window
    kf = make_filter("kf", task, FilterOptions(seed=SEED))
    with torch.no_grad():
        kf_out = kf(test.observations, initial=task.initial, actions=test.actions)
    oracle = float(rmse(kf_out.means[:, window:], test.states[:, window:]))
    saved = json.loads(RESULTS.read_text()) if RESULTS.exists() and not args.fresh else {}
    records = {(r["filter"], r["budget"]): r for r in saved.get("records", [])}
    for name in filters:
        for budget in budgets:
            cfg = ProtocolConfig(
                seed=SEED,
                train_steps=budget,
                train_seconds=args.max_seconds,
                pretrain_seconds=args.max_seconds,
                batch_size=args.batch_size,
                window=args.window,
            )
            record = run(name, budget, task, data, cfg, latent_config, oracle)
            records[(name, budget)] = record
            print(
                f"{name:12s} {budget:5d} steps {record['steps']:5d} {record['seconds']:6.1f} s "
                f"gap {record['oracle_gap']:.3f} NEES {record['nees_mean']:.2f} "
                f"(median {record['nees_median']:.2f}) spread/error {record['spread_over_error']:.2f}",
                flush=True,
            )
    payload = {
        "task": "linear",
        "seed": SEED,
        "oracle": {
            "filter": "kf",
            "rmse_from_window": oracle,
            "rmse_all_steps": float(rmse(kf_out.means, test.states)),
        },
        "protocol": asdict(cfg),
        "latent_config": latent_config.to_dict(),
        "learned_setup": asdict(learned_setup_for(task)),
        "threads": torch.get_num_threads(),
        "machine": platform.processor() or platform.machine(),
        "torch": torch.__version__,
        "records": sorted(records.values(), key=lambda r: (r["filter"], r["budget"])),
    }
    payload["protocol"]["train_steps"] = "the budget of each record"
    write_json_atomic(RESULTS, payload)
    figure(payload["records"], oracle, FIGURE)
    text = markdown(payload)
    print(text)
    if args.write_docs:
        replace_section(ROOT / "docs" / "results.md", "amdf-learning-curves", text)


if __name__ == "__main__":
    main()
