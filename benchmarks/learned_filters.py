"""Learned filters against oracles and wrong models; writes its section of docs/results.md.

1. Linear-Gaussian task, model unknown to the learner: every learned filter's RMSE against the
   exact Kalman filter's (the oracle gap), after at most ``--pretrain-seconds + --train-seconds``
   of training each on this machine.
2. Pendulum: the learned filters against a classical EKF/UKF whose model has a 20% wrong length.

    python benchmarks/learned_filters.py --write-docs
    python benchmarks/learned_filters.py --write-docs --tasks pendulum   # rerun one task, keep the other's saved rows

Seeds, budgets and the protocol are saved with the results (benchmarks/results/learned_filters.json).
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from dataclasses import replace
from pathlib import Path

import torch
from results_page import replace_section

from filterkit.atomic import write_json_atomic
from filterkit.compare import learned_setup_for, score
from filterkit.differentiable import LEARNED_FILTERS
from filterkit.protocol import (
    ProtocolConfig,
    evaluation_view,
    protocol_summary,
    train_learned_filters,
)
from filterkit.registry import make_filter
from filterkit.tasks import get_task

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results" / "learned_filters.json"
CLAIM_FILTERS = (
    "dekf",
    "denkf",
    "dpf",
    "dpf-m-lrn",
)  # the differentiable filters of the pendulum claim
BARS = {"dekf": 1.10, "denkf": 1.10, "dattn": 1.15, "dpf": 1.25, "dpf-m-lrn": 1.25}


def _evaluate(flt, task, data, seed):
    """The score row, the RMSE of each sequence [B] (over its steps and components) and of each
    state component [D] (over sequences and steps)."""
    with torch.no_grad():
        out = flt(
            data.observations,
            initial=task.initial,
            actions=data.actions,
            generator=torch.Generator().manual_seed(seed),
        )
    squared = (out.means - data.states).square()
    per_sequence = squared.mean(dim=(1, 2)).sqrt()
    per_component = squared.mean(dim=(0, 1)).sqrt()
    return score("", out, data), per_sequence, per_component


def run_task(
    task_name,
    filters,
    cfg,
    *,
    classical,
    wrong=None,
    train_sequences=256,
    test_sequences=64,
    steps=200,
):
    task = get_task(task_name)
    train = task.sample(train_sequences, 100, seed=10_000 + cfg.seed)
    val = task.sample(train_sequences // 10, 100, seed=10_001 + cfg.seed)
    test = task.sample(test_sequences, steps, seed=cfg.seed)
    setup = learned_setup_for(task)
    rows = []
    for name in classical:
        model_task = wrong if (wrong is not None and name.endswith("-wrong")) else task
        row = _evaluate(make_filter(name.removesuffix("-wrong"), model_task), task, test, cfg.seed)
        rows.append({"filter": name, "kind": "classical", "train_s": 0.0, **_fields(*row)})
    start = time.perf_counter()
    trained = train_learned_filters(filters, setup, train, val, cfg)
    total = time.perf_counter() - start
    for name, model in trained.items():
        row = _evaluate(evaluation_view(model, cfg), task, test, cfg.seed)
        rows.append({"filter": name, "kind": "learned", **_fields(*row)})
    return {
        "task": task_name,
        "train_sequences": train_sequences,
        "test_sequences": test_sequences,
        "steps": steps,
        "training_seconds_all_filters": total,
        "training": protocol_summary(cfg, setup),
        "rows": rows,
    }


def _fields(row, per_sequence, per_component):
    return {
        "rmse": row.rmse,
        "mae": row.mae,
        "nees": row.nees,
        "step_ms": row.step_ms,
        "component_rmse": per_component.tolist(),
        "sequence_rmse_median": float(per_sequence.median()),
        "sequence_rmse_max": float(per_sequence.max()),
    }


def markdown(linear, pendulum, cfg, pendulum_cfg) -> str:
    oracle = next(r["rmse"] for r in linear["rows"] if r["filter"] == "kf")
    lines = [
        "## Learned filters (differentiable filters over one shared process model)",
        "",
        f"Command: `python benchmarks/learned_filters.py --write-docs` (seed {cfg.seed}, protocol "
        f"`{cfg.protocol}`: process model pre-trained for at most {cfg.pretrain_seconds:.0f} s, then each filter's "
        f"sensor side for at most {cfg.train_seconds:.0f} s; batch {cfg.batch_size}, windows of {cfg.window} steps, "
        f"AdamW lr {cfg.lr}; particle filters evaluated with {cfg.eval_particles} particles; "
        f"{torch.get_num_threads()} threads, {platform.processor() or platform.machine()}).",
        "",
        f"### Linear-Gaussian task, model unknown to the learner ({linear['test_sequences']} test sequences x {linear['steps']} steps)",
        "",
        "The learner knows the model class (affine dynamics, affine sensor encoder and h), not its parameters.",
        "",
        "| filter | RMSE | oracle gap (RMSE / KF RMSE) | bar | NEES | ms / step |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for r in linear["rows"]:
        gap = r["rmse"] / oracle
        bar = BARS.get(r["filter"])
        verdict = (
            "-" if bar is None else (f"<= {bar:.2f} met" if gap <= bar else f"<= {bar:.2f} MISSED")
        )
        lines.append(
            f"| {r['filter']} | {r['rmse']:.4f} | {gap:.3f} | {verdict} | {r['nees']:.2f} | {r['step_ms']:.2f} |"
        )
    lines += [
        "",
        f"### Pendulum: learned filters vs a classical model with a 20% wrong length ({pendulum['test_sequences']} x {pendulum['steps']})",
        "",
        "`ekf-wrong` / `ukf-wrong` use the pendulum model with length 1.2 m against data from 1.0 m; "
        "`ekf` uses the true model (reference). The learned filters use a residual MLP process model that reads "
        "the angle as (sin, cos) (the task declares it an angle; some test pendulums swing over the top, to "
        f"angles no training window reached), pre-trained for at most {pendulum_cfg.pretrain_seconds:.0f} s, then "
        f"{pendulum_cfg.train_seconds:.0f} s per filter, on windows whose initial belief starts "
        f"{pendulum['training']['setup']['initial_error_std']} off the truth per component (so the sensor side "
        "learns to correct a wrong start, as it must from the prior at test time). Sequence RMSE: the RMSE of "
        "each test sequence; its median and worst show whether a few sequences dominate.",
        "",
        "| filter | RMSE | angle RMSE | velocity RMSE | MAE | sequence RMSE median | worst sequence RMSE | NEES | ms / step |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    wrong = min(r["rmse"] for r in pendulum["rows"] if r["filter"].endswith("-wrong"))
    learned = [r for r in pendulum["rows"] if r["filter"] in CLAIM_FILTERS]
    for r in pendulum["rows"]:
        mark = " (beats the wrong model)" if r["kind"] == "learned" and r["rmse"] < wrong else ""
        lines.append(
            f"| {r['filter']}{mark} | {r['rmse']:.4f} | {r['component_rmse'][0]:.4f} | {r['component_rmse'][1]:.4f} | "
            f"{r['mae']:.4f} | {r['sequence_rmse_median']:.4f} | "
            f"{r['sequence_rmse_max']:.4f} | {r['nees']:.2f} | {r['step_ms']:.2f} |"
        )
    beaten = [r["filter"] for r in learned if r["rmse"] < wrong]
    verdict = "met" if len(beaten) == len(learned) else "NOT met"
    lines += [
        "",
        f"Claim (each differentiable filter, {', '.join(CLAIM_FILTERS)}, beats the wrong-length classical filter "
        f"in RMSE): **{verdict}** ({len(beaten)} of {len(learned)}; best wrong-model RMSE {wrong:.4f}).",
    ]
    attention = next((r for r in pendulum["rows"] if r["filter"] == "dattn"), None)
    if attention is not None:
        lines += [
            "",
            f"`dattn` (the attention gain in state space, for the α-MDF comparison) is context, not part of the "
            f"claim: its gain is per state index (the diagonal mask), so the angle reading can correct the angle "
            f"but never the unobserved velocity, which only the process model carries (velocity RMSE "
            f"{attention['component_rmse'][1]:.3f} against the dEKF's "
            f"{next(r['component_rmse'][1] for r in pendulum['rows'] if r['filter'] == 'dekf'):.3f}).",
        ]
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--filters", default=",".join(LEARNED_FILTERS))
    parser.add_argument(
        "--train-seconds", type=float, default=120.0, help="linear task, per filter"
    )
    parser.add_argument("--pretrain-seconds", type=float, default=30.0, help="linear task")
    parser.add_argument("--pendulum-train-seconds", type=float, default=100.0)
    parser.add_argument("--pendulum-pretrain-seconds", type=float, default=90.0)
    parser.add_argument(
        "--threads", type=int, default=1, help="torch threads (tiny kernels: one is fastest)"
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--write-docs", action="store_true")
    parser.add_argument(
        "--tasks",
        default="linear,pendulum",
        help="tasks to run; the others are read from the saved JSON (same code, seeds)",
    )
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    cfg = ProtocolConfig(
        train_seconds=args.train_seconds,
        pretrain_seconds=args.pretrain_seconds,
        seed=args.seed,
        batch_size=16,
        window=10,
    )
    pendulum_cfg = replace(
        cfg,
        train_seconds=args.pendulum_train_seconds,
        pretrain_seconds=args.pendulum_pretrain_seconds,
    )
    filters = args.filters.split(",")
    tasks = args.tasks.split(",")
    unknown = set(tasks) - {"linear", "pendulum"}
    if unknown:
        parser.error(f"--tasks: expected some of linear,pendulum, got {sorted(unknown)}")
    saved = json.loads(RESULTS.read_text()) if RESULTS.exists() else {}
    missing = [t for t in ("linear", "pendulum") if t not in tasks and t not in saved]
    if missing:
        parser.error(f"--tasks: {missing} not run and not in {RESULTS}; run them too")
    linear = (
        run_task("linear", filters, cfg, classical=["kf"]) if "linear" in tasks else saved["linear"]
    )
    pendulum = (
        run_task(
            "pendulum",
            filters,
            pendulum_cfg,
            classical=["ekf", "ekf-wrong", "ukf-wrong"],
            wrong=get_task("pendulum", length=1.2),
        )
        if "pendulum" in tasks
        else saved["pendulum"]
    )
    payload = {
        "linear": linear,
        "pendulum": pendulum,
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
    }
    write_json_atomic(RESULTS, payload)
    text = markdown(linear, pendulum, cfg, pendulum_cfg)
    print(text)
    if args.write_docs:
        replace_section(ROOT / "docs" / "results.md", "learned-filters", text)


if __name__ == "__main__":
    main()
