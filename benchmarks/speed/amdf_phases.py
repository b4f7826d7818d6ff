"""The timed phases of the α-MDF speed benchmark: a batch size's interleaved rounds, the
what-ifs against the dEKF, and the CUDA pass (where torch sees a GPU)."""

from __future__ import annotations

import statistics
from collections.abc import Callable

import torch
from _timing import count_ops_per_step, cuda_device, interleaved, synchronized

from .amdf_models import (
    BATCHES,
    CONTEXT_RATIOS,
    LABELS,
    MAIN,
    TARGETS,
    inputs_on,
    make_call,
    make_inputs,
)


def ratio(timings: dict, numerator: str, denominator: str) -> dict | None:
    if numerator not in timings or denominator not in timings:
        return None
    num, den = timings[numerator], timings[denominator]
    paired = [a / b for a, b in zip(num["runs_s"], den["runs_s"])]
    return {
        "best_over_best": num["best_s"] / den["best_s"],
        "median_over_median": num["median_s"] / den["median_s"],
        "median_of_round_ratios": statistics.median(paired),
    }


def run_batch(
    models: dict,
    batch: int,
    steps: int,
    *,
    seed: int,
    max_rounds: int,
    min_rounds: int,
    budget_s: float,
    count_ops: bool,
    log: Callable[[str], None],
    warmup: bool = True,
    device: torch.device | None = None,
) -> dict:
    """One batch size: every filter of ``MAIN`` round-robin, the targets' and context ratios."""
    inputs = make_inputs(batch, steps, seed + batch)
    if device is not None:
        inputs = inputs_on(inputs, device)
    calls = {name: synchronized(make_call(models[name], inputs), device or "cpu") for name in MAIN}
    timings = interleaved(
        calls, steps, max_rounds=max_rounds, min_rounds=min_rounds, budget_s=budget_s, warmup=warmup
    )
    section: dict = {
        "batch": batch,
        "steps": steps,
        "rounds": len(timings["dekf"]["runs_s"]),
        "timings": timings,
        "targets": {},
        "context": {},
    }
    for key, t in TARGETS.items():
        r = ratio(timings, t["numerator"], t["denominator"])
        section["targets"][key] = {
            **t,
            "ratios": r,
            "ratio": r["best_over_best"],
            "met": r["best_over_best"] <= t["paper_ratio"],
        }
    for key, (num, den, paper, label) in CONTEXT_RATIOS.items():
        section["context"][key] = {
            "numerator": num,
            "denominator": den,
            "paper_ratio": paper,
            "label": label,
            "ratios": ratio(timings, num, den),
        }
    if count_ops:
        section["ops_per_step"] = {name: count_ops_per_step(calls[name], steps) for name in MAIN}
    for name in MAIN:
        t = timings[name]
        log(
            f"  B={batch:<3d} {name:<10s} best {t['best_s'] * 1e3:8.2f} ms/step  median {t['median_s'] * 1e3:8.2f}  ({section['rounds']} rounds)"
        )
    return section


def run_what_ifs(
    models: dict,
    batch: int,
    steps: int,
    *,
    seed: int,
    budget_s: float,
    log: Callable[[str], None],
) -> dict:
    """The config what-ifs (``stochastic='dropout'`` or ``None``) interleaved with the dEKF."""
    inputs = make_inputs(batch, steps, seed + batch)
    names = ["dekf", "amdf-imu", "amdf-imu[dropout]", "amdf-imu[none]", "amdf-3vec"]
    calls = {name: make_call(models[name], inputs) for name in names}
    timings = interleaved(calls, steps, max_rounds=5, min_rounds=2, budget_s=budget_s)
    dekf = timings["dekf"]["best_s"]
    rows = []
    for name in names[1:]:
        t = timings[name]
        row = {
            "name": name,
            "label": LABELS[name],
            "best_s": t["best_s"],
            "median_s": t["median_s"],
            "ratio_to_dekf": t["best_s"] / dekf,
        }
        if name == "amdf-3vec":
            row["ratio_to_one_modality"] = t["best_s"] / timings["amdf-imu"]["best_s"]
        rows.append(row)
        log(
            f"  what-if B={batch} {name:<22s} {t['best_s'] * 1e3:8.2f} ms/step  {t['best_s'] / dekf:.2f}x dEKF"
        )
    return {
        "batch": batch,
        "steps": steps,
        "rounds": len(timings["dekf"]["runs_s"]),
        "dekf_best_s": dekf,
        "rows": rows,
    }


def run_cuda(
    models: dict, *, seed: int, rounds: int, budget_s: float, log: Callable[[str], None]
) -> dict:
    """Every batch size again on CUDA device 0 (context: the targets are judged on the CPU)."""
    name = cuda_device()
    if name is None:
        return {"status": "not available", "reason": "torch sees no CUDA device"}
    device = torch.device("cuda", 0)
    out: dict = {"status": "ok", "device": name, "torch_cuda": torch.version.cuda, "batches": {}}
    try:
        for entry in models.values():
            entry["model"].to(device)
        for batch, steps in BATCHES:
            log(f"pass: CUDA ({name}), B={batch}")
            out["batches"][f"B{batch}"] = run_batch(
                models,
                batch,
                steps,
                seed=seed,
                max_rounds=rounds,
                min_rounds=min(rounds, 2),
                budget_s=budget_s / len(BATCHES),
                count_ops=False,
                log=log,
                device=device,
            )
    except Exception as error:  # a model that does not run on CUDA must not hide the CPU results
        return {"status": "failed", "device": name, "reason": f"{type(error).__name__}: {error}"}
    finally:
        for entry in models.values():
            entry["model"].to("cpu")
    return out
