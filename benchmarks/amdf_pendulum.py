"""α-MDF on the pendulum against a classical EKF/UKF with a 20% wrong length; its docs section.

The data are those of ``benchmarks/learned_filters.py``'s pendulum task (seed 0: 256 training and
25 validation sequences of 100 steps, 64 test sequences of 200 steps, true length 1.0 m); the
wrong-model filters use length 1.2 m. The latent filters are trained for a step budget under the
library's protocol (:func:`filterkit.protocol.train_latent_filters`) and, like every row here,
scored on the test steps N.. (the latent filters start from the auxiliary model on the first N
true states). The latent filters know what the learned filters of ``learned_filters.py`` know:
the state's angle (``state_angles``, the task's ``angles``) and that the sensor measures it
(``observation_angles``); they read both as (sin, cos) and return the unwrapped angle
(:mod:`filterkit.circular`). Scores are plain RMSE on the unwrapped state, for every row.

    python benchmarks/amdf_pendulum.py --write-docs
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import torch
from amdf_learning_curves import recorded_histories, scores
from results_page import replace_section

from filterkit.atomic import write_json_atomic
from filterkit.comparison import latent_config_for
from filterkit.protocol import ProtocolConfig, run_latent_filter, train_latent_filters
from filterkit.registry import make_filter
from filterkit.tasks import get_task

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results" / "amdf_pendulum.json"
SEED = 0  # learned_filters.py's seed


def details(means, truth):
    """Angle and velocity RMSE and the worst sequence's RMSE."""
    squared = (means - truth).square()
    return {
        "angle_rmse": float(squared[..., 0].mean().sqrt()),
        "velocity_rmse": float(squared[..., 1].mean().sqrt()),
        "worst_sequence_rmse": float(squared.mean(dim=(1, 2)).sqrt().max()),
        "median_sequence_rmse": float(squared.mean(dim=(1, 2)).sqrt().median()),
    }


def render(payload) -> str:
    """The docs/results.md section from the saved payload."""
    window, steps = payload["config"]["window"], payload["steps"]
    rows = [r for r in payload["rows"] if r.get("train_seed", SEED) == SEED]
    others = [r for r in payload["rows"] if r.get("train_seed", SEED) != SEED]
    best_wrong = min(r["rmse"] for r in rows if r["filter"].endswith("-wrong"))
    top = payload["near_top"]
    lines = [
        "## α-MDF on the pendulum with a wrong classical model",
        "",
        f"Command: `python benchmarks/amdf_pendulum.py --write-docs` (the pendulum data of "
        f"`benchmarks/learned_filters.py`, seed {SEED}: 64 test sequences of 200 steps scored on "
        f"steps {window}..; `ekf-wrong` / `ukf-wrong` use length 1.2 m against data from 1.0 m; the "
        f"latent filters trained for {steps} optimiser steps each (cap "
        f"{payload['max_seconds']:.0f} s), batch {payload['batch_size']}, windows of "
        f"{payload['window']} steps, training seed {SEED}, `AlphaMDFConfig.cpu` defaults with the "
        f"angle declared (`state_angles=(0,)`, `observation_angles={{'angle': (0,)}}`: read as "
        f"(sin, cos), returned unwrapped); {payload['threads']} thread, {payload['machine']}). "
        f"{top['test_sequences']} of the 64 test pendulums pass near the inverted position "
        f"(cos(angle) < -0.9), which {top['train_steps']} of the {top['train_total']:,} "
        f"training steps visit.",
        "",
        "| filter | kind | steps | s | RMSE | angle RMSE | velocity RMSE | sequence RMSE median "
        "| worst sequence RMSE | NEES mean | NEES median |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        mark = (
            " (beats the wrong model)" if r["kind"] == "latent" and r["rmse"] < best_wrong else ""
        )
        lines.append(
            f"| {r['filter']}{mark} | {r['kind']} | {r.get('steps', '-')} | "
            f"{r.get('seconds', 0):.0f} | {r['rmse']:.4f} | {r['angle_rmse']:.4f} | "
            f"{r['velocity_rmse']:.4f} | {r['median_sequence_rmse']:.3f} | "
            f"{r['worst_sequence_rmse']:.3f} | {r['nees_mean']:.2f} | {r['nees_median']:.2f} |"
        )
    beaten = [r["filter"] for r in rows if r["kind"] == "latent" and r["rmse"] < best_wrong]
    lines += [
        "",
        f"Claim (α-MDF beats the wrong-length classical filter in RMSE): "
        f"**{'met' if 'amdf' in beaten else 'not met'}** (best wrong-model RMSE {best_wrong:.4f}; "
        f"latent filters that beat it: {', '.join(beaten) or 'none'}).",
    ]
    if others:
        lines += [
            "",
            "Other training seeds (same data; `--train-seed S`):",
            "",
            "| filter | training seed | RMSE | sequence RMSE median | worst sequence RMSE "
            "| NEES mean | beats the wrong model |",
            "|---|---:|---:|---:|---:|---:|---|",
        ]
        for r in sorted(others, key=lambda r: (r["filter"], r["train_seed"])):
            lines.append(
                f"| {r['filter']} | {r['train_seed']} | {r['rmse']:.4f} | "
                f"{r['median_sequence_rmse']:.3f} | {r['worst_sequence_rmse']:.3f} | "
                f"{r['nees_mean']:.2f} | {'yes' if r['rmse'] < best_wrong else 'no'} |"
            )
    learned = ROOT / "benchmarks" / "results" / "learned_filters.json"
    if learned.exists():
        named = [
            f"{r['filter']} {r['rmse']:.3f}"
            for r in json.loads(learned.read_text()).get("pendulum", {}).get("rows", [])
            if r.get("kind") == "learned"
        ]
        if named:
            lines += [
                "",
                "For context, the state-space learned filters of `benchmarks/learned_filters.py` on "
                f"the same data (RMSE over all 200 steps): {', '.join(named)}.",
            ]
    return "\n".join(lines)


def main() -> None:
    """Train, score and write the JSON (and the docs section with ``--write-docs``)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--filters", default="amdf,latent-enkf")
    parser.add_argument("--steps", type=int, default=1000, help="optimiser steps per filter")
    parser.add_argument("--max-seconds", type=float, default=1800.0, help="wall-clock cap per run")
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--window", type=int, default=30, help="training window (steps)")
    parser.add_argument(
        "--train-seed", type=int, default=SEED, help="protocol seed (initialisation, batches)"
    )
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--write-docs", action="store_true")
    parser.add_argument("--docs-only", action="store_true", help="render from the saved JSON")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    if args.docs_only:
        text = render(json.loads(RESULTS.read_text()))
        print(text)
        if args.write_docs:
            replace_section(ROOT / "docs" / "results.md", "amdf-pendulum", text)
        return
    task, wrong = get_task("pendulum"), get_task("pendulum", length=1.2)
    train = task.sample(256, 100, seed=10_000 + SEED)
    val = task.sample(25, 100, seed=10_001 + SEED)
    test = task.sample(64, 200, seed=SEED)
    config = latent_config_for(task)  # declares the angle: state column 0, the sensor's column 0
    window = config.window
    truth = test.window(window, test.steps)
    rows = []
    for name, model_task in (("ekf", task), ("ekf-wrong", wrong), ("ukf-wrong", wrong)):
        flt = make_filter(name.removesuffix("-wrong"), model_task)
        with torch.no_grad():
            out = flt(test.observations, initial=task.initial, actions=test.actions)
        means, covs = out.means[:, window:], out.covariances[:, window:]
        rows.append(
            {
                "filter": name,
                "kind": "classical",
                **scores(means, covs, truth.states, 1.0),
                **details(means, truth.states),
            }
        )
    cfg = ProtocolConfig(
        train_steps=args.steps,
        train_seconds=args.max_seconds,
        batch_size=args.batch_size,
        window=args.window,
        seed=args.train_seed,
    )
    saved = json.loads(RESULTS.read_text()) if RESULTS.exists() else {}
    latent = {
        (r["filter"], r.get("train_seed", SEED)): r
        for r in saved.get("rows", [])
        if r.get("kind") == "latent"
        and (saved.get("steps"), saved.get("window"), saved.get("batch_size"))
        == (args.steps, args.window, args.batch_size)
    }
    for name in args.filters.split(","):
        with recorded_histories() as histories:
            start = time.perf_counter()
            model = train_latent_filters([name], config, train, val, cfg)[name]
            seconds = time.perf_counter() - start
        with torch.no_grad():
            out, _ = run_latent_filter(model, test, generator=torch.Generator().manual_seed(SEED))
        history = histories[-1]
        latent[(name, args.train_seed)] = {
            "filter": name,
            "kind": "latent",
            "train_seed": args.train_seed,
            "steps": history.step[-1] if history.step else 0,
            "seconds": seconds,
            "best_step": history.best_step,
            **scores(out.means, out.covariances, truth.states, 1.0),
            **details(out.means, truth.states),
        }
        print(f"{name} seed {args.train_seed}: RMSE {latent[(name, args.train_seed)]['rmse']:.4f}")
    rows += sorted(latent.values(), key=lambda r: (r["train_seed"], r["filter"]))
    near = {
        name: torch.cos(d.states[..., 0]) < -0.9 for name, d in (("train", train), ("test", test))
    }
    payload = {
        "near_top": {
            "train_steps": int(near["train"].sum()),
            "train_total": near["train"].numel(),
            "test_sequences": int(near["test"].any(dim=1).sum()),
        },
        "seed": SEED,
        "steps": args.steps,
        "window": args.window,
        "batch_size": args.batch_size,
        "max_seconds": args.max_seconds,
        "threads": torch.get_num_threads(),
        "machine": platform.machine(),
        "config": config.to_dict(),
        "rows": rows,
    }
    write_json_atomic(RESULTS, payload)
    text = render(payload)
    print(text)
    if args.write_docs:
        replace_section(ROOT / "docs" / "results.md", "amdf-pendulum", text)


if __name__ == "__main__":
    main()
