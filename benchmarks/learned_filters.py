"""Learned filters against oracles and wrong models; writes its section of docs/results.md.

1. Linear-Gaussian task, model unknown to the learner: every learned filter's RMSE against the
   exact Kalman filter's (the oracle gap), after at most ``--pretrain-seconds + --train-seconds``
   of training each on this machine.
2. Pendulum: the learned filters against a classical EKF/UKF whose model has a 20% wrong length.

    python benchmarks/learned_filters.py --write-docs

Seeds, budgets and the protocol are saved with the results (benchmarks/results/learned_filters.json).
"""

from __future__ import annotations

import argparse
import platform
from dataclasses import replace
import time
from pathlib import Path

import torch

from filterkit.atomic import write_json_atomic
from filterkit.compare import learned_setup_for, score
from filterkit.differentiable import LEARNED_FILTERS
from filterkit.protocol import ProtocolConfig, evaluation_view, protocol_summary, train_learned_filters
from filterkit.registry import make_filter
from filterkit.tasks import get_task
from results_page import replace_section

ROOT = Path(__file__).resolve().parents[1]
BARS = {"dekf": 1.10, "denkf": 1.10, "dattn": 1.15, "dpf": 1.25, "dpf-m-lrn": 1.25}


def _evaluate(flt, task, data, seed):
    with torch.no_grad():
        out = flt(data.observations, initial=task.initial, actions=data.actions, generator=torch.Generator().manual_seed(seed))
    return score("", out, data)


def run_task(task_name, filters, cfg, *, classical, wrong=None, train_sequences=256, test_sequences=64, steps=200):
    task = get_task(task_name)
    train = task.sample(train_sequences, 100, seed=10_000 + cfg.seed)
    val = task.sample(train_sequences // 10, 100, seed=10_001 + cfg.seed)
    test = task.sample(test_sequences, steps, seed=cfg.seed)
    setup = learned_setup_for(task)
    rows = []
    for name in classical:
        model_task = wrong if (wrong is not None and name.endswith("-wrong")) else task
        row = _evaluate(make_filter(name.removesuffix("-wrong"), model_task), task, test, cfg.seed)
        rows.append({"filter": name, "kind": "classical", "train_s": 0.0, **_fields(row)})
    start = time.perf_counter()
    trained = train_learned_filters(filters, setup, train, val, cfg)
    total = time.perf_counter() - start
    for name, model in trained.items():
        row = _evaluate(evaluation_view(model, cfg), task, test, cfg.seed)
        rows.append({"filter": name, "kind": "learned", **_fields(row)})
    return {
        "task": task_name,
        "train_sequences": train_sequences,
        "test_sequences": test_sequences,
        "steps": steps,
        "training_seconds_all_filters": total,
        "training": protocol_summary(cfg, setup),
        "rows": rows,
    }


def _fields(row):
    return {"rmse": row.rmse, "mae": row.mae, "nees": row.nees, "step_ms": row.step_ms}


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
        verdict = "-" if bar is None else (f"<= {bar:.2f} met" if gap <= bar else f"<= {bar:.2f} MISSED")
        lines.append(f"| {r['filter']} | {r['rmse']:.4f} | {gap:.3f} | {verdict} | {r['nees']:.2f} | {r['step_ms']:.2f} |")
    lines += [
        "",
        f"### Pendulum: learned filters vs a classical model with a 20% wrong length ({pendulum['test_sequences']} x {pendulum['steps']})",
        "",
        "`ekf-wrong` / `ukf-wrong` use the pendulum model with length 1.2 m against data from 1.0 m; "
        "`ekf` uses the true model (reference). The learned filters use a residual MLP process model, "
        f"pre-trained for at most {pendulum_cfg.pretrain_seconds:.0f} s, then {pendulum_cfg.train_seconds:.0f} s per filter.",
        "",
        "| filter | RMSE | MAE | NEES | ms / step |",
        "|---|---:|---:|---:|---:|",
    ]
    wrong = min(r["rmse"] for r in pendulum["rows"] if r["filter"].endswith("-wrong"))
    for r in pendulum["rows"]:
        mark = " (beats the wrong model)" if r["kind"] == "learned" and r["rmse"] < wrong else ""
        lines.append(f"| {r['filter']}{mark} | {r['rmse']:.4f} | {r['mae']:.4f} | {r['nees']:.2f} | {r['step_ms']:.2f} |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--filters", default=",".join(LEARNED_FILTERS))
    parser.add_argument("--train-seconds", type=float, default=120.0, help="linear task, per filter")
    parser.add_argument("--pretrain-seconds", type=float, default=30.0, help="linear task")
    parser.add_argument("--pendulum-train-seconds", type=float, default=100.0)
    parser.add_argument("--pendulum-pretrain-seconds", type=float, default=90.0)
    parser.add_argument("--threads", type=int, default=1, help="torch threads (tiny kernels: one is fastest)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--write-docs", action="store_true")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    cfg = ProtocolConfig(train_seconds=args.train_seconds, pretrain_seconds=args.pretrain_seconds, seed=args.seed, batch_size=16, window=10)
    pendulum_cfg = replace(cfg, train_seconds=args.pendulum_train_seconds, pretrain_seconds=args.pendulum_pretrain_seconds)
    filters = args.filters.split(",")
    linear = run_task("linear", filters, cfg, classical=["kf"])
    pendulum = run_task(
        "pendulum", filters, pendulum_cfg, classical=["ekf", "ekf-wrong", "ukf-wrong"], wrong=get_task("pendulum", length=1.2)
    )
    payload = {"linear": linear, "pendulum": pendulum, "torch": torch.__version__, "threads": torch.get_num_threads()}
    write_json_atomic(ROOT / "benchmarks" / "results" / "learned_filters.json", payload)
    text = markdown(linear, pendulum, cfg, pendulum_cfg)
    print(text)
    if args.write_docs:
        replace_section(ROOT / "docs" / "results.md", "learned-filters", text)


if __name__ == "__main__":
    main()
