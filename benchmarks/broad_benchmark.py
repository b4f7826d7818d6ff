"""Orientation filters on the real BROAD IMU data; writes the "broad" section of docs/results.md.

Tunes the EKF and the UKF (Q, R) on the training trials, trains the learned gains (dEKF with
learned R, dEnKF, learned per-axis weighting) on windows of the same trials, each for its budget of
optimiser steps (``TRAIN_STEPS``; wall clock only caps it), runs VQF and the gyroscope-only
integration, and scores every filter on the held-out trials with BROAD's RMSE (heading offset
removed), one table per trial group (undisturbed, disturbed):

    python benchmarks/broad_benchmark.py --write-docs

``--data`` defaults to :func:`filterkit.apps.broad.location.broad_data_dir`: the folder named by the
``FILTERKIT_BROAD`` environment variable if set, else ``../shared/data/broad`` beside the
repository (the tests and the notebook look in the same place).

A second seed, reusing the tuned parameters, and the section re-rendered with it:

    python benchmarks/broad_benchmark.py --params benchmarks/results/broad.json --seed 1 \
        --filters ekf,dekf,denkf,weighting,vqf --json benchmarks/results/broad_seed1.json
    python benchmarks/broad_benchmark.py --render benchmarks/results/broad.json \
        --also benchmarks/results/broad_seed1.json --write-docs

Tuning the EKF and the UKF takes most of the time (about 9 of 18 minutes here);
``--params benchmarks/results/broad.json`` reuses the parameters tuned by an earlier run. The JSON (seeds, configurations, tuned parameters, training records and times, every per-trial
row) goes to benchmarks/results/broad.json. Results on BROAD carry its attribution (CC BY 4.0).
"""

from __future__ import annotations

import argparse
import json
import platform
import shlex
import sys
import time
from pathlib import Path

import torch
from results_page import replace_section

from filterkit.apps.broad import ATTRIBUTION, NoiseParameters
from filterkit.apps.broad.benchmark import (
    DEFAULT_TRAIN,
    FILTERS,
    markdown_tables,
    run_broad_benchmark,
    summarize,
)
from filterkit.apps.broad.benchmark_tables import LABELS
from filterkit.apps.broad.location import broad_data_dir
from filterkit.apps.broad.training import LEARNED, TRAIN_STEPS
from filterkit.atomic import write_json_atomic

ROOT = Path(__file__).resolve().parents[1]


def reading(rows: list[dict]) -> str:
    """One line per learned filter: its test-group means against the EKF's and VQF's, from the numbers."""
    means = {(s["filter"], s["group"]): s["total"] for s in summarize(rows, split="test")}
    lines = []
    for name in (f for f in LEARNED if (f, "disturbed") in means):
        parts = []
        for peer in (p for p in ("ekf", "vqf") if (p, "disturbed") in means):
            cells = []
            for group in ("undisturbed", "disturbed"):
                ours, theirs = means[(name, group)], means[(peer, group)]
                cells.append(
                    f"{group} {ours:.2f} vs {theirs:.2f} deg ({'better' if ours < theirs else 'worse'})"
                )
            parts.append(f"against {LABELS[peer]}: " + ", ".join(cells))
        lines.append(f"* **{LABELS[name]}** " + "; ".join(parts) + ".")
    return "\n".join(lines)


def seed_table(runs: list[dict]) -> str:
    """Test-group total RMSE (deg) of every filter in each run (a saved broad.json), one column per seed."""
    means = [{(s["filter"], s["group"]): s["total"] for s in run["summary"]} for run in runs]
    names = [n for n in dict.fromkeys(f for m in means for f, _ in m) if n in LABELS]
    lines = [
        "Other seeds (same split and tuned parameters, `--params`; test total RMSE in degrees, undisturbed / disturbed):",
        "",
        "| filter | " + " | ".join(f"seed {run['seed']}" for run in runs) + " |",
        "|---|" + "---:|" * len(runs),
    ]
    for name in names:
        cells = [
            f"{m[(name, 'undisturbed')]:.2f} / {m[(name, 'disturbed')]:.2f}"
            if (name, "disturbed") in m
            else "-"
            for m in means
        ]
        lines.append(f"| {LABELS[name]} | " + " | ".join(cells) + " |")
    steps = [
        {r["filter"]: r["training"]["steps"] for r in run["rows"] if "training" in r}
        for run in runs
    ]
    counts = [
        "seed {}: {}".format(run["seed"], ", ".join(f"{k} {v}" for k, v in s.items()))
        for run, s in zip(runs, steps)
    ]
    lines += ["", "Optimiser steps in the budget: " + "; ".join(counts) + "."]
    return "\n".join(lines)


def section(
    rows: list[dict], *, command: str, seconds: float, ensemble_size: int, others: list[dict] = ()
) -> str:
    """The markdown of the "broad" section: protocol, the reading, the group tables, the per-trial table
    and, given ``others`` (saved runs with other seeds), the seed table."""
    learned = {r["filter"]: r["training"] for r in rows if "training" in r}
    budget = "; ".join(
        f"{LABELS[k]}: {v['steps']} optimiser steps in {v['seconds']:.0f} s"
        for k, v in learned.items()
    )
    start_error = next((v["model"].get("start_error", 0.0) for v in learned.values()), 0.0)
    test = sorted({r["trial"] for r in rows if r["split"] == "test"})
    head = [
        "## Orientation estimation on real IMU data (BROAD)",
        "",
        f"`{command}` (total {seconds / 60:.1f} min on one CPU thread of this machine; wall-clock "
        "times depend on its load, the results do not: the training budgets are optimiser steps).",
        "",
        f"Training trials (tuning and training only): BROAD numbers {', '.join(map(str, DEFAULT_TRAIN))}; "
        f"{len(test)} held-out test trials. The EKF/UKF noise parameters are tuned by a batched pattern "
        "search on the training trials' mean total RMSE; the learned filters start from the tuned EKF "
        "and learn R per step and modality from disturbance features (dEKF, dEnKF) and, for the "
        "per-axis weighting, a learned trust weight per rotation axis (not α-MDF's attention gain; budgets "
        f"in optimiser steps, wall clock only a cap: {budget}; all three run through the library's Filter, the "
        f"ensemble ones over a manifold ensemble of quaternions, starting from the trained dEKF's learned R, "
        f"with 16 members in training and {ensemble_size} in the test; training windows of 10 s, 5 s for "
        f"the ensemble filters, start {start_error:g} initial standard deviations off the true orientation, "
        "so that the learned R must let the sensors pull a wrong start back). With `--params` the EKF/UKF "
        "parameters come from the tuning run (`benchmarks/results/broad_tuning.json`). VQF runs with its default "
        "parameters. Lower is better; every filter sees the same resampled data. The tables are one seed and "
        "one split; with so few training steps the learned filters move by a few tenths of a degree from "
        "seed to seed (see the seed table at the end when other seeds were run).",
        "",
        reading(rows),
        "",
        "",
    ]
    tables = markdown_tables(rows, split="test").replace(ATTRIBUTION, "").rstrip()
    if others:
        seed = next((r["training"]["seed"] for r in rows if "training" in r), 0)
        this = {"seed": seed, "summary": summarize(rows), "rows": rows}
        tables += "\n\n" + seed_table([this, *others])
    return "\n".join(head) + tables + "\n\n" + ATTRIBUTION + "\n"


def main() -> None:
    """Run the benchmark (see the module docstring); ``--write-docs`` updates docs/results.md."""
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--data",
        default=str(broad_data_dir(ROOT)),
        help="BROAD data folder (default: $FILTERKIT_BROAD, else ../shared/data/broad beside the repo)",
    )
    parser.add_argument("--rate", type=float, default=50.0)
    parser.add_argument("--filters", default=",".join(FILTERS))
    parser.add_argument(
        "--max-train-seconds",
        type=float,
        default=1800.0,
        help="wall-clock cap per learned filter (the budget is TRAIN_STEPS optimiser steps)",
    )
    parser.add_argument("--ensemble-size", type=int, default=32)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--start-error",
        type=float,
        default=3.0,
        help="learned filters: training windows start this many initial stds off the truth",
    )
    parser.add_argument(
        "--checkpoints",
        metavar="DIR",
        help="save the learned filters' checkpoints here (e.g. models/broad)",
    )
    parser.add_argument(
        "--params",
        metavar="JSON",
        help="reuse the tuned EKF/UKF parameters of an earlier run's broad.json",
    )
    parser.add_argument("--write-docs", action="store_true")
    parser.add_argument(
        "--json",
        default=str(ROOT / "benchmarks" / "results" / "broad.json"),
        help="where the JSON goes (default: %(default)s)",
    )
    parser.add_argument(
        "--render",
        metavar="JSON",
        help="only re-render the section from an earlier run's broad.json",
    )
    parser.add_argument(
        "--also",
        metavar="JSON",
        action="append",
        default=[],
        help="runs with other seeds to list in the section",
    )
    args = parser.parse_args()
    others = [json.loads(Path(p).read_text()) for p in args.also]
    if args.render:
        saved = json.loads(Path(args.render).read_text())
        text = section(
            saved["rows"],
            command=saved["command"],
            seconds=saved["seconds"],
            ensemble_size=saved["ensemble_size"],
            others=others,
        )
        print(text)
        if args.write_docs:
            replace_section(ROOT / "docs" / "results.md", "broad", text)
        return
    torch.set_num_threads(1)
    params = None
    if args.params:
        saved = json.loads(Path(args.params).read_text())
        tuned = saved.get("params") or {
            r["filter"]: r["params"] for r in saved["rows"] if "params" in r
        }
        params = {k: NoiseParameters(**v) for k, v in tuned.items()}
    started = time.perf_counter()
    rows = run_broad_benchmark(
        args.data,
        rate_hz=args.rate,
        filters=[f for f in args.filters.split(",") if f],
        train_seconds=args.max_train_seconds,
        ensemble_size=args.ensemble_size,
        seed=args.seed,
        checkpoint_root=args.checkpoints,
        params=params,
        verbose=True,
        start_error=args.start_error,
    )
    seconds = time.perf_counter() - started
    command = shlex.join(["python", "benchmarks/broad_benchmark.py", *sys.argv[1:]])
    payload = {
        "attribution": ATTRIBUTION,
        "command": command,
        "rate_hz": args.rate,
        "seed": args.seed,
        "train_trials": list(DEFAULT_TRAIN),
        "train_steps": TRAIN_STEPS,
        "max_train_seconds": args.max_train_seconds,
        "start_error": args.start_error,
        "ensemble_size": args.ensemble_size,
        "seconds": seconds,
        "params": {r["filter"]: r["params"] for r in rows if "params" in r},
        "torch": torch.__version__,
        "machine": platform.machine(),
        "summary": summarize(rows, split="test"),
        "summary_train": summarize(rows, split="train"),
        "rows": rows,
    }
    write_json_atomic(args.json, payload)
    text = section(
        rows, command=command, seconds=seconds, ensemble_size=args.ensemble_size, others=others
    )
    print(text)
    if args.write_docs:
        replace_section(ROOT / "docs" / "results.md", "broad", text)


if __name__ == "__main__":
    main()
