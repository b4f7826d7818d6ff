"""``classical_speed.py --float32-covariance``: what float64 covariance arithmetic costs.

For float32 data the Gaussian rules keep the covariance arithmetic in float64 by default; this
times that against plain float32 arithmetic (``covariance_dtype=torch.float32``), per step, the
two alternated call by call so that both see the same machine load.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

import torch

from filterkit.filter import Filter
from filterkit.registry import as_nonlinear
from filterkit.sigma_points import MerweScaledSigmaPoints as SigmaPoints
from filterkit.tasks import get_task
from filterkit.updates import KalmanUpdate, UnscentedUpdate

from .filterkit_rows import run_filterkit
from .systems import OPTIONS, PENDULUM


def _float32_variants(task, linear: bool, covariance_dtype) -> dict[str, Filter]:
    """The float32 filters of the precision comparison, with the given ``covariance_dtype``."""
    process, sensors = task.process_model, dict(task.sensors)
    if linear:  # the per-sequence paths; the shared KF path is timed as "kf"
        nonlinear = {name: as_nonlinear(s) for name, s in sensors.items()}
        variants = {
            "kf": Filter(process, sensors, update=KalmanUpdate(covariance_dtype=covariance_dtype))
        }
        process, sensors = as_nonlinear(process), nonlinear
    else:
        variants = {}
    points = SigmaPoints(
        task.state_dim, alpha=OPTIONS.alpha, beta=OPTIONS.beta, kappa=OPTIONS.kappa
    )
    variants["ekf"] = Filter(
        process, sensors, update=KalmanUpdate(covariance_dtype=covariance_dtype)
    )
    variants["ukf"] = Filter(
        process, sensors, update=UnscentedUpdate(points, covariance_dtype=covariance_dtype)
    )
    return variants


def bench_float32_covariance(args, log: Callable[[str], None]) -> dict:
    """float32 data: the Gaussian rules' default (covariance arithmetic in float64, results in
    float32) against plain float32 arithmetic (``covariance_dtype=torch.float32``), per step."""
    rows = []
    for task_name, linear, options in (("cv", True, {}), ("pendulum", False, PENDULUM)):
        task = get_task(task_name, dtype=torch.float32, **options)
        data = task.sample(args.batch, args.steps, seed=2)
        initial = task.initial_belief(args.batch)
        plain = _float32_variants(task, linear, torch.float32)
        default = _float32_variants(task, linear, None)
        for name in plain:
            pair = {"float32": plain[name], "default": default[name]}
            best = dict.fromkeys(pair, math.inf)
            for label, filt in pair.items():  # warm-up, and both return float32 covariances
                result = run_filterkit(filt, data.observations, initial, data.actions)
                assert result.covariances.dtype == torch.float32
            log(
                f"float32 {task_name} {name}: float32 and default covariance arithmetic, alternated"
            )
            # Alternated call by call, best of each: on a shared machine both see the same load.
            for _ in range(max(args.repeats, 5)):
                for label, filt in pair.items():
                    start = time.perf_counter()
                    run_filterkit(filt, data.observations, initial, data.actions)
                    best[label] = min(best[label], time.perf_counter() - start)
            timings = {label: value / args.steps * 1e6 for label, value in best.items()}
            rows.append(
                {
                    "task": task_name,
                    "variant": name,
                    "float32_us_per_step": timings["float32"],
                    "default_us_per_step": timings["default"],
                    "ratio": timings["default"] / timings["float32"],
                }
            )
    return {"batch": args.batch, "steps": args.steps, "threads": args.threads, "rows": rows}


def table_float32_covariance(section: dict) -> str:
    """Markdown: µs per step of plain float32 covariance arithmetic against the default."""
    lines = [
        f"float32 data, B = {section['batch']}, T = {section['steps']}, "
        f"{section['threads']} threads: µs per step (whole batch)",
        "",
        "| task | filter | float32 arithmetic | default (float64 arithmetic) | ratio |",
        "|---|---|---:|---:|---:|",
    ]
    for row in section["rows"]:
        lines.append(
            f"| {row['task']} | {row['variant']} | {row['float32_us_per_step']:.0f} | "
            f"{row['default_us_per_step']:.0f} | {row['ratio']:.2f} |"
        )
    return "\n".join(lines)
