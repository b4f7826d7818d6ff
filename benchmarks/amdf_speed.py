#!/usr/bin/env python
"""Inference time per step of α-MDF (CPU preset) against the dEKF, DPF and dEnKF, in one run.

The question this answers: on the soft robot's interfaces (7-d tip pose, 30-d IMU vector, 40-d
pneumatic actions), how much slower per time step is α-MDF at ``AlphaMDFConfig.cpu`` than a dEKF
over a learned process model of comparable size, and how much does going from one modality to
three cost? The paper (Liu et al.) reports dEKF 0.047 s, DPF 0.060 s, α-MDF 0.063 s with one
modality and 0.091 s with two or more, so the targets are the paper's ratios:

* α-MDF / dEKF            <= 0.063 / 0.047 = 1.34   (one modality, the IMU)
* α-MDF 3 mod. / 1 mod.   <= 0.091 / 0.063 = 1.44

Method: untrained weights (timing only), float32, ``eval()``, ``torch.no_grad()``, batch 1
(T = 16 steps per call) and batch 32 (T = 8). A sample is one whole sequence call (encoders,
filtering, decoding: what a user pays) divided by T. All filters of a batch size are timed
round-robin, interleaved (the order reversed every other round), so that the numerator and the
denominator of every ratio see the same machine load; a ratio is best / best (median / median
and the median of per-round ratios are recorded too). The three-modality α-MDF runs twice: with
two extra *vector* modalities (256-d, the CPU preset's image-feature width) standing in for RGB
and depth features -- the configuration the target is judged on -- and with 64x64 RGB and depth
images through the preset's small CNN encoder, for context.

Two passes: ``torch.set_num_threads(2)`` (the stated setting, judged) and one thread (run first, a
cross-check: on a machine whose cores are shared with other processes, every parallel region of a
two-thread run can wait milliseconds for a descheduled worker thread, at random, so two-thread
ratios swing from run to run; one thread has no such waits).

Where a target is missed the script profiles (torch.profiler top operators and a per-module
breakdown from forward hooks, one thread) and times what-ifs against the dEKF: config options that
need no library change (``stochastic='dropout'`` or ``None``).

    python benchmarks/amdf_speed.py            # benchmarks/results/amdf_speed.json + docs/performance-amdf.md
    python benchmarks/amdf_speed.py --quick    # 2 rounds, one pass, no profile or what-ifs (smoke test)
    python benchmarks/amdf_speed.py --docs-only  # docs/performance-amdf.md from the saved JSON

A deadline (``--budget-s``, 130 s by default) cuts rounds and optional phases short on a slow or
busy machine, so the whole run stays under 3 minutes.

Where torch sees a GPU (and without ``--no-cuda``), every batch size is timed again on it and
shown in a table of its own (context; the targets are judged on the CPU).

Where the parts are: ``_timing.py`` (the harness), ``speed/amdf_models.py`` (the filters and
inputs), ``speed/amdf_phases.py`` (timed phases), ``speed/amdf_profile.py`` (profiles),
``speed/amdf_report.py`` and ``speed/templates/performance-amdf.md`` (the page).
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import sys
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from _timing import Deadline, logger, softmax_probe_us, write_atomic, write_json  # noqa: E402
from speed.amdf_models import (  # noqa: E402
    BATCHES,
    DEKF_HIDDEN,
    LABELS,
    MAIN,
    PAPER_S,
    STATED_THREADS,
    TARGETS,
    build_models,
    make_call,
    make_inputs,
)
from speed.amdf_phases import run_batch, run_cuda, run_what_ifs  # noqa: E402
from speed.amdf_profile import module_breakdown, profile_ops  # noqa: E402
from speed.amdf_report import COMMAND, render_docs, summarise  # noqa: E402
from speed.machine import amdf_machine_info  # noqa: E402

SCHEMA = 2  # 2: the "cuda" pass (absent in schema-1 results, which had no schema number)
DEFAULT_JSON = ROOT / "benchmarks" / "results" / "amdf_speed.json"
DEFAULT_DOCS = ROOT / "docs" / "performance-amdf.md"

log = logger("amdf-speed", clock=False)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument(
        "--budget-s", type=float, default=130.0, help="wall-clock budget of the whole run (s)"
    )
    parser.add_argument(
        "--rounds", type=int, default=7, help="interleaved rounds per batch size (at most)"
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--quick",
        action="store_true",
        help="2 rounds, the 2-thread pass only, no profile or what-ifs",
    )
    parser.add_argument("--json", type=Path, default=DEFAULT_JSON)
    parser.add_argument("--docs", type=Path, default=DEFAULT_DOCS)
    parser.add_argument("--no-docs", action="store_true")
    parser.add_argument(
        "--docs-only",
        action="store_true",
        help="render --docs from the saved --json, timing nothing",
    )
    parser.add_argument("--no-cuda", action="store_true", help="do not time the filters on CUDA")
    args = parser.parse_args(argv)
    if args.docs_only:
        write_atomic(args.docs, render_docs(json.loads(args.json.read_text())))
        log(f"wrote {args.docs} from {args.json}")
        return 0
    deadline = Deadline(args.budget_s)
    torch.set_num_threads(STATED_THREADS)
    results: dict = {
        "schema": SCHEMA,
        "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "command": COMMAND,
        "machine": amdf_machine_info(),
        "dtype": "float32",
        "paper_s_per_step": PAPER_S,
        "targets": {
            k: {"label": t["label"], "paper_ratio": t["paper_ratio"]} for k, t in TARGETS.items()
        },
        "dekf_hidden": list(DEKF_HIDDEN),
        "passes": {},
        "skipped": [],
    }
    models = build_models(args.seed, variants=not args.quick)
    results["parameters"] = {name: models[name]["params"] for name in MAIN}
    rounds = 2 if args.quick else args.rounds
    # The one-thread cross-check first: it is quick and robust; the stated two-thread pass then gets
    # what is left of the budget less a reserve for the profile and the what-ifs.
    thread_passes = (STATED_THREADS,) if args.quick else (1, STATED_THREADS)
    reserve = 0.0 if args.quick else 0.2 * args.budget_s
    for threads in thread_passes:
        torch.set_num_threads(threads)
        log(f"pass: torch.set_num_threads({threads})")
        pass_start = deadline.elapsed()
        pass_budget = (
            (0.2 * args.budget_s) if threads == 1 and not args.quick else deadline.left() - reserve
        )
        batches = {}
        for batch, steps in BATCHES:
            spent = deadline.elapsed() - pass_start
            budget = max(0.0, pass_budget * (0.3 if batch == 1 else 1.0) - spent)
            batches[f"B{batch}"] = run_batch(
                models,
                batch,
                steps,
                seed=args.seed,
                max_rounds=rounds,
                budget_s=budget,
                min_rounds=min(rounds, 3 if batch == 1 else 2),
                count_ops=(threads == 1 and batch == 1 and not args.quick),
                # The first pass warmed every model up; only the new thread pool needs it, at B = 1.
                warmup=(threads == thread_passes[0] or batch == 1),
                log=log,
            )
        results["passes"][str(threads)] = {
            "threads": threads,
            "batches": batches,
            "wall_s": deadline.elapsed() - pass_start,
        }
    results["passes"] = dict(
        sorted(results["passes"].items(), key=lambda kv: int(kv[0]) != STATED_THREADS)
    )

    missed = sorted(
        {
            (p["threads"], s["batch"])
            for p in results["passes"].values()
            for s in p["batches"].values()
            for t in s["targets"].values()
            if not t["met"]
        },
        key=lambda tb: (-tb[1], tb[0]),  # batch 32 first, one thread first
    )
    if missed and not args.quick:
        torch.set_num_threads(1)
        results["profile_threads"], results["profile"] = 1, {}
        # One batch size: 32 if a target is missed there (single-call profiles at B = 1 are too short
        # to rise above scheduler noise on a shared machine; its story is the operator count).
        for batch in [max(b for _, b in missed)]:
            steps = dict(BATCHES)[batch]
            inputs = make_inputs(batch, steps, args.seed + batch)
            for name in ("amdf-imu", "amdf-3vec", "dekf", "amdf-imu[none]"):
                if deadline.left() < 0.1 * args.budget_s:
                    results["skipped"].append(f"profile of {name} at B = {batch}")
                    continue
                call = make_call(models[name], inputs)
                call()
                results["profile"][f"{name}@B{batch}"] = {
                    "label": f"{LABELS[name]}, B = {batch}, T = {steps}",
                    "batch": batch,
                    "ops": profile_ops(call),
                    "modules": module_breakdown(models[name], call),
                }
                log(f"  profiled {name} at B={batch}")
        results["what_if"] = []
        for threads, batch in missed:
            need = 0.1 * args.budget_s if threads == 1 else 0.25 * args.budget_s
            if deadline.left() < need:
                results["skipped"].append(f"what-ifs at {threads} thread(s), B = {batch}")
                continue
            torch.set_num_threads(threads)
            budget = min(deadline.left() - 5, 0.12 * args.budget_s)
            section = run_what_ifs(
                models, batch, dict(BATCHES)[batch], seed=args.seed, budget_s=budget, log=log
            )
            results["what_if"].append({"threads": threads, **section})
        torch.set_num_threads(STATED_THREADS)
    if args.no_cuda:
        results["cuda"] = {"status": "not run", "reason": "--no-cuda"}
    else:
        budget = max(deadline.left(), 0.1 * args.budget_s)
        results["cuda"] = run_cuda(models, seed=args.seed, rounds=rounds, budget_s=budget, log=log)
        log(f"CUDA: {results['cuda']['status']}")
    results["findings"] = summarise(results)
    results["machine"]["load_average_end"] = list(os.getloadavg())
    results["machine"]["contention_probe_us_end"] = softmax_probe_us()
    probe = max(
        results["machine"]["contention_probe_us_start"],
        results["machine"]["contention_probe_us_end"],
    )
    results["machine"]["contended"] = bool(
        probe > 200.0 or results["machine"]["load_average_start"][0] > (os.cpu_count() or 1)
    )
    results["wall_s"] = deadline.elapsed()
    write_json(args.json, results, newline=False)
    log(f"wrote {args.json}")
    if not args.no_docs:
        write_atomic(args.docs, render_docs(results))
        log(f"wrote {args.docs}")
    for threads, passed in results["passes"].items():
        for section in passed["batches"].values():
            for target in section["targets"].values():
                log(
                    f"{threads} thread(s), B={section['batch']}: {target['label']} = {target['ratio']:.2f} "
                    f"(paper {target['paper_ratio']:.2f}) -> {'met' if target['met'] else 'NOT met'}"
                )
    for finding in results["findings"]:
        log(finding)
    log(f"done in {results['wall_s']:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
