"""Learned filters against oracles and wrong models; writes its section of docs/results.md.

1. Linear-Gaussian task, model unknown to the learner: every learned filter's RMSE against the
   exact Kalman filter's (the oracle gap), after ``--pretrain-steps`` optimiser steps of the
   shared process model and ``--train-steps`` of each filter (wall clock only a cap), so that a
   seeded run repeats on a CPU.
2. Pendulum: the learned filters against a classical EKF/UKF whose model has a 20% wrong length.

    python benchmarks/learned_filters.py --write-docs
    python benchmarks/learned_filters.py --write-docs --tasks pendulum   # rerun one task, keep the other's saved rows
    python benchmarks/learned_filters.py --write-docs --previous old.json  # and compare with an earlier run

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
from filterkit.comparison import learned_setup_for, score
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
    records = {}
    trained = train_learned_filters(filters, setup, train, val, cfg, records=records)
    total = time.perf_counter() - start
    for name, model in trained.items():
        row = _evaluate(evaluation_view(model, cfg), task, test, cfg.seed)
        run = records[name]
        rows.append(
            {
                "filter": name,
                "kind": "learned",
                "train_steps": run["steps"],
                "train_s": run["seconds"],
                "best_step": run["best_step"],
                **_fields(*row),
            }
        )
    return {
        "task": task_name,
        "train_sequences": train_sequences,
        "test_sequences": test_sequences,
        "steps": steps,
        "training_seconds_all_filters": total,
        "training": protocol_summary(cfg, setup),
        "training_runs": records,
        "rows": rows,
    }


def _fields(row, per_sequence, per_component):
    # The RMSE's standard error over the independent test sequences: that of the mean of their
    # mean squared errors, through d sqrt(m) = dm / (2 sqrt(m)).
    squared = per_sequence.square()
    mse_se = float(squared.std() / squared.numel() ** 0.5)
    return {
        "rmse": row.rmse,
        "rmse_se": mse_se / (2.0 * row.rmse),
        "mae": row.mae,
        "nees": row.nees,
        "step_ms": row.step_ms,
        "component_rmse": per_component.tolist(),
        "sequence_rmse_median": float(per_sequence.median()),
        "sequence_rmse_max": float(per_sequence.max()),
    }


def _budget(task: dict) -> str:
    """The saved protocol's budgets: optimiser steps, with the wall-clock caps beside them."""
    protocol = task["training"]["protocol"]
    pretrain = protocol.get("pretrain_steps") or protocol["train_steps"]
    return (
        f"process model pre-trained for {pretrain} optimiser steps, then each filter's sensor side "
        f"for {protocol['train_steps']} (caps {protocol['pretrain_seconds']:g} s and "
        f"{protocol['train_seconds']:g} s, not reached unless a row's steps say so)"
    )


def _rmse(row: dict) -> str:
    return f"{row['rmse']:.4f} ± {row['rmse_se']:.4f}" if "rmse_se" in row else f"{row['rmse']:.4f}"


def _steps(row: dict) -> str:
    return "-" if row["kind"] != "learned" else f"{row['train_steps']} (best {row['best_step']})"


def _nees(row: dict) -> str:
    """The row's mean NEES, or '-' for a filter that reports no covariance (KalmanNet's preset)."""
    value = row.get("nees")
    return "-" if value is None or value != value else f"{value:.2f}"


def markdown(linear, pendulum, threads, previous=None) -> str:
    cfg = linear["training"]["protocol"]
    oracle = next(r["rmse"] for r in linear["rows"] if r["filter"] == "kf")
    lines = [
        "## Learned filters (differentiable filters over one shared process model)",
        "",
        f"Command: `python benchmarks/learned_filters.py --write-docs` (seed {cfg['seed']}, protocol "
        f"`{cfg['protocol']}`; linear task: {_budget(linear)}; pendulum: {_budget(pendulum)}; batch "
        f"{cfg['batch_size']}, windows of {cfg['window']} steps, AdamW lr {cfg['lr']}; particle "
        f"filters evaluated with {cfg['eval_particles']} particles; {threads} threads, "
        f"{platform.processor() or platform.machine()}). RMSE ± its standard error over the test "
        "sequences; 'steps' are the optimiser steps trained and the step of the kept model.",
        "",
        f"### Linear-Gaussian task, model unknown to the learner ({linear['test_sequences']} test sequences x {linear['steps']} steps)",
        "",
        "The learner knows the model class (affine dynamics, affine sensor encoder and h), not its parameters.",
        "",
        "| filter | steps | RMSE | oracle gap (RMSE / KF RMSE) | bar | NEES | ms / step |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for r in linear["rows"]:
        gap = r["rmse"] / oracle
        bar = BARS.get(r["filter"])
        verdict = (
            "-" if bar is None else (f"<= {bar:.2f} met" if gap <= bar else f"<= {bar:.2f} MISSED")
        )
        lines.append(
            f"| {r['filter']} | {_steps(r)} | {_rmse(r)} | {gap:.3f} | {verdict} | {_nees(r)} "
            f"| {r['step_ms']:.2f} |"
        )
    lines += [
        "",
        f"### Pendulum: learned filters vs a classical model with a 20% wrong length ({pendulum['test_sequences']} x {pendulum['steps']})",
        "",
        "`ekf-wrong` / `ukf-wrong` use the pendulum model with length 1.2 m against data from 1.0 m; "
        "`ekf` uses the true model (reference). The learned filters use a residual MLP process model that reads "
        "the angle as (sin, cos) (the task declares it an angle; some test pendulums swing over the top, to "
        "angles no training window reached), trained on windows whose initial belief starts "
        f"{pendulum['training']['setup']['initial_error_std']} off the truth per component (so the sensor side "
        "learns to correct a wrong start, as it must from the prior at test time). Sequence RMSE: the RMSE of "
        "each test sequence; its median and worst show whether a few sequences dominate.",
        "",
        "| filter | steps | RMSE | angle RMSE | velocity RMSE | MAE | sequence RMSE median | worst sequence RMSE | NEES | ms / step |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    wrong = min(r["rmse"] for r in pendulum["rows"] if r["filter"].endswith("-wrong"))
    learned = [r for r in pendulum["rows"] if r["filter"] in CLAIM_FILTERS]
    for r in pendulum["rows"]:
        mark = " (beats the wrong model)" if r["kind"] == "learned" and r["rmse"] < wrong else ""
        lines.append(
            f"| {r['filter']}{mark} | {_steps(r)} | {_rmse(r)} | {r['component_rmse'][0]:.4f} | {r['component_rmse'][1]:.4f} | "
            f"{r['mae']:.4f} | {r['sequence_rmse_median']:.4f} | "
            f"{r['sequence_rmse_max']:.4f} | {_nees(r)} | {r['step_ms']:.2f} |"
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
    if previous is not None:
        lines += ["", *comparison(previous, {"linear": linear, "pendulum": pendulum})]
    return "\n".join(lines)


def comparison(previous: dict, current: dict) -> list[str]:
    """Lines comparing every learned filter's RMSE with an earlier run's (``--previous``): the
    difference against the two runs' standard errors combined (this run's for both when the
    earlier one has none)."""
    lines = [
        f"Against the earlier run `{previous['source']}` ({previous.get('note', '')}): RMSE "
        "difference (now - then) and whether it lies within the standard errors of the two "
        "(sqrt(se_now^2 + se_then^2); an earlier run without them takes this run's).",
        "",
        "| task | filter | RMSE then | RMSE now | difference | within |",
        "|---|---|---:|---:|---:|---|",
    ]
    for task in ("linear", "pendulum"):
        then = {r["filter"]: r for r in previous["payload"][task]["rows"]}
        for row in current[task]["rows"]:
            old = then.get(row["filter"])
            if row["kind"] != "learned" or old is None:
                continue
            se_now = row["rmse_se"]
            se = (se_now**2 + old.get("rmse_se", se_now) ** 2) ** 0.5
            diff = row["rmse"] - old["rmse"]
            lines.append(
                f"| {task} | {row['filter']} | {old['rmse']:.4f} | {row['rmse']:.4f} | "
                f"{diff:+.4f} | {'yes' if abs(diff) <= se else 'no'} ({se:.4f}) |"
            )
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--filters", default=",".join(LEARNED_FILTERS))
    parser.add_argument("--train-steps", type=int, default=2000, help="linear task, per filter")
    parser.add_argument("--pretrain-steps", type=int, default=1000, help="linear task")
    parser.add_argument("--pendulum-train-steps", type=int, default=1500)
    parser.add_argument("--pendulum-pretrain-steps", type=int, default=2000)
    parser.add_argument(
        "--max-seconds", type=float, default=1800.0, help="wall-clock cap of every training run"
    )
    parser.add_argument(
        "--threads", type=int, default=1, help="torch threads (tiny kernels: one is fastest)"
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--write-docs", action="store_true")
    parser.add_argument(
        "--docs-only", action="store_true", help="render the docs from the saved JSON"
    )
    parser.add_argument(
        "--previous",
        type=Path,
        help="an earlier run's JSON (or a git blob: REV:benchmarks/results/learned_filters.json "
        "saved to a file) to compare the RMSEs with",
    )
    parser.add_argument(
        "--tasks",
        default="linear,pendulum",
        help="tasks to run; the others are read from the saved JSON (same code, seeds)",
    )
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    if args.previous is not None and not args.previous.exists():
        parser.error(f"--previous: no such file {args.previous}")
    saved = json.loads(RESULTS.read_text()) if RESULTS.exists() else {}
    previous = None
    if args.previous is not None:
        previous = json.loads(args.previous.read_text())
        if "payload" not in previous:  # a bare results JSON
            previous = {"source": str(args.previous), "payload": previous}
        previous = {  # what the comparison reads, saved with the results
            **{k: v for k, v in previous.items() if k != "payload"},
            "payload": {
                task: {
                    "rows": [
                        {k: r[k] for k in ("filter", "kind", "rmse", "rmse_se") if k in r}
                        for r in previous["payload"][task]["rows"]
                    ]
                }
                for task in ("linear", "pendulum")
            },
        }
    else:
        previous = saved.get("previous")
    if args.docs_only:
        text = markdown(saved["linear"], saved["pendulum"], saved["threads"], previous)
        print(text)
        if args.write_docs:
            replace_section(ROOT / "docs" / "results.md", "learned-filters", text)
        return
    cfg = ProtocolConfig(
        train_steps=args.train_steps,
        pretrain_steps=args.pretrain_steps,
        train_seconds=args.max_seconds,
        pretrain_seconds=args.max_seconds,
        seed=args.seed,
        batch_size=16,
        window=10,
    )
    pendulum_cfg = replace(
        cfg, train_steps=args.pendulum_train_steps, pretrain_steps=args.pendulum_pretrain_steps
    )
    filters = args.filters.split(",")
    tasks = args.tasks.split(",")
    unknown = set(tasks) - {"linear", "pendulum"}
    if unknown:
        parser.error(f"--tasks: expected some of linear,pendulum, got {sorted(unknown)}")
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
    if previous is not None:
        payload["previous"] = previous
    write_json_atomic(RESULTS, payload)
    text = markdown(linear, pendulum, payload["threads"], previous)
    print(text)
    if args.write_docs:
        replace_section(ROOT / "docs" / "results.md", "learned-filters", text)


if __name__ == "__main__":
    main()
