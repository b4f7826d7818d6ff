#!/usr/bin/env python
"""filterkit against dynamax at B = 1024, call by call: paired, interleaved timings, warm and cold.

The question this answers: is filterkit's batched filter at least as fast as dynamax's
``jit(vmap(...))``, warm (the same model every call) and cold (new parameter values every call,
passed to dynamax as jit arguments), on a shared machine whose speed drifts over seconds?

``classical_speed.py`` times each implementation for a second or more, then the next one, and
keeps each row's best of three rounds; a slow stretch of the machine can still fall on one side
of a ratio (docs/performance.md, "How much the cold ratios move between runs"). Here the two
libraries are timed one call each, alternately (filterkit first in even pairs, dynamax first in
odd ones), dynamax in its own environment as a server (``speed/dynamax_worker.py --serve``)
that waits idle on a pipe while filterkit runs. Each pair's two calls are a second apart at
most, so they see the same machine, and the ratio of a pair is free of the drift. The verdict
is read from the median of the pairs' ratios and its distribution-free 95% confidence interval
(order statistics of the binomial): "met" if the interval lies at or below 1, "not met" if it
lies above, "undecided" if it straddles 1.

Where the processes run matters as much: on this project's 2-CPU virtual machine one CPU is at
times a third slower than the other (``cpu_speeds_us``, measured at the start and end of every
run), and a process the scheduler keeps on it is slower for as long as it stays there, so
unpinned runs minutes apart can disagree although each pair is fair within itself.
``--cpus 0`` (or ``1``) pins both processes to one CPU: with ``--threads 1`` that compares the
two libraries on the same core, call by call.

Each call's minor page faults are recorded beside its time (``getrusage``; the server reports
its own). With glibc's default malloc a process that frees a call's results can hand the memory
back to the system (the heap's top trimmed, large blocks unmapped), and the next call then
faults its fresh pages in again, which on a virtual machine costs microseconds per 4 KiB page;
how much a process pays depends on where its blocks happen to lie, so it changes from process
to process, for either library (docs/performance.md: in two of ten runs every dynamax call
faulted its 26 MB of covariances in). glibc's malloc settings in the environment
(``MALLOC_TOP_PAD_``, ``GLIBC_TUNABLES``, ...) change that; both processes inherit them, and
the JSON records which a run had (the documented runs had none).

Cases (the classical benchmark's systems and cold rows, B = 1024, T = 200, float64): the KF and
the EKF on the constant-velocity task (dynamax ``lgssm_filter`` and ``extended_kalman_filter``),
the EKF and UKF on the pendulum. Cold filters are built before their timed call (process noise
std 1 + 0.01 i, pendulum damping 0.1 + 0.001 i, as ``classical_speed.py``), so each call is a
new model; the first ``--warmup`` pairs (what a new structure builds once per process) are
timed but left out. That these filters give filterpy's numbers is ``classical_speed.py``'s check.

    python benchmarks/paired_speed.py --label L [--pairs 200] [--cpus 0 --threads 1] [--create-dynamax-env]
    python benchmarks/paired_speed.py --table      # every saved run's rows, nothing timed

writes ``benchmarks/results/paired_speed.json`` (every pair's seconds, the statistics, the
machine; a run with an existing label replaces it) and prints the table.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

for _variable in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_variable, "1")

import torch  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from _timing import shown_path, write_json  # noqa: E402
from speed import dynamax_peer  # noqa: E402
from speed.classical_sections import (  # noqa: E402
    _cold_linear,
    _cold_pendulum,
    linear_task,
    pendulum_task,
)
from speed.dynamax_env import (  # noqa: E402
    DynamaxServer,
    add_dynamax_arguments,
    create_dynamax_env,
    has_dynamax,
)
from speed.filterkit_rows import on_device, run_filterkit  # noqa: E402
from speed.machine import classical_machine_info  # noqa: E402
from speed.paired_report import (  # noqa: E402
    summarise,
    table,
)
from speed.systems import OPTIONS, LinearSystem, PendulumSystem  # noqa: E402

from filterkit import __version__  # noqa: E402
from filterkit.registry import make_filter  # noqa: E402

DEFAULT_OUT = ROOT / "benchmarks" / "results" / "paired_speed.json"
# glibc's malloc settings read from the environment at start (both processes inherit them):
# they decide whether memory freed after a call goes back to the system (see the module docs).
ALLOCATOR_VARIABLES = (
    "MALLOC_TOP_PAD_",
    "MALLOC_TRIM_THRESHOLD_",
    "MALLOC_MMAP_THRESHOLD_",
    "GLIBC_TUNABLES",
    "LD_PRELOAD",
)
# case: (system, filterkit kind, dynamax job)
CASES = {
    "kf": ("linear", "kf", "lgssm"),
    "ekf": ("linear", "ekf", "ekf"),
    "pendulum-ekf": ("pendulum", "ekf", "ekf"),
    "pendulum-ukf": ("pendulum", "ukf", "ukf"),
}


def git(arguments: list[str]) -> str:
    """The output of ``git arguments`` in this checkout ('' where git is not available)."""
    try:
        done = subprocess.run(["git", *arguments], cwd=ROOT, capture_output=True, text=True)
    except OSError:
        return ""
    return done.stdout.strip() if done.returncode == 0 else ""


def cpu_speeds_us() -> dict[str, float]:
    """The median time (µs) of a 256 x 256 float64 matrix product on one thread, pinned to each
    CPU in turn: on a virtual machine the CPUs need not be equally fast, and a process held on
    a slower one is slower for as long as it stays there."""
    allowed = os.sched_getaffinity(0)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    a = torch.eye(256, dtype=torch.float64) + 1e-3
    speeds = {}
    try:
        for cpu in sorted(allowed):
            os.sched_setaffinity(0, {cpu})
            a @ a
            runs = [timed(lambda: a @ a)[0] for _ in range(100)]
            speeds[str(cpu)] = 1e6 * statistics.median(runs)
    finally:
        os.sched_setaffinity(0, allowed)
        torch.set_num_threads(threads)
    return speeds


def timed(call: Callable[[], object]) -> tuple[float, int]:
    """(seconds, minor page faults of this process) of one call."""
    faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    start = time.perf_counter()
    call()
    seconds = time.perf_counter() - start
    return seconds, resource.getrusage(resource.RUSAGE_SELF).ru_minflt - faults


def run_case(case: str, system, server: DynamaxServer, args, log) -> dict:
    """Warm and cold pairs of one case: every pair's seconds and the statistics."""
    _, kind, job = CASES[case]
    observations, initial, actions = on_device(system, args.batch, torch.device("cpu"))
    task = system.task
    factory = (_cold_linear if CASES[case][0] == "linear" else _cold_pendulum)(kind)
    warm_filter = make_filter(kind, task, OPTIONS)
    total = args.warmup + args.pairs
    cold_filters = [factory(i + 1) for i in range(total)]  # built before any timed call
    out: dict = {}
    for mode in ("warm", "cold"):
        filterkit_s, dynamax_s, filterkit_faults, dynamax_faults = [], [], [], []
        for k in range(total):
            filt = warm_filter if mode == "warm" else cold_filters[k]

            def ours(filt=filt):
                return timed(lambda: run_filterkit(filt, observations, initial, actions))

            def theirs(k=k):
                return server.call(job, None if mode == "warm" else k + 1)

            if k % 2 == 0:
                a = ours()
                b = theirs()
            else:
                b = theirs()
                a = ours()
            filterkit_s.append(a[0])
            dynamax_s.append(b[0])
            filterkit_faults.append(a[1])
            dynamax_faults.append(b[1])
        kept = slice(args.warmup, None)
        out[mode] = {
            **summarise(filterkit_s[kept], dynamax_s[kept]),
            "filterkit_faults_median": statistics.median(filterkit_faults[kept]),
            "dynamax_faults_median": statistics.median(dynamax_faults[kept]),
            "filterkit_s": filterkit_s,
            "dynamax_s": dynamax_s,
            "filterkit_faults": filterkit_faults,
            "dynamax_faults": dynamax_faults,
            "warmup_pairs": args.warmup,
        }
        s = out[mode]
        log(
            f"{case} {mode}: median ratio {s['median_ratio']:.3f} "
            f"[{s['median_ratio_95'][0]:.3f}, {s['median_ratio_95'][1]:.3f}], "
            f"filterkit faster in {100 * s['filterkit_faster_share']:.0f}% of pairs: {s['verdict']}; "
            f"page faults per call {s['filterkit_faults_median']:.0f} / {s['dynamax_faults_median']:.0f}"
        )
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--label", help="the run's name in the JSON (required to run)")
    parser.add_argument(
        "--table",
        action="store_true",
        help="print the table of every run saved in --out, and run nothing",
    )
    parser.add_argument("--pairs", type=int, default=200)
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--batch", type=int, default=1024)
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument(
        "--cpus",
        default=None,
        help="CPUs both processes are pinned to, e.g. '0' or '0,1' (default: not pinned)",
    )
    parser.add_argument("--cases", default=",".join(CASES))
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT)
    add_dynamax_arguments(parser)
    args = parser.parse_args()
    if args.table:
        if not args.out.exists():
            parser.error(f"--table: no results at {shown_path(args.out, ROOT)}")
        print(table(json.loads(args.out.read_text())["runs"]))
        return
    if not args.label:
        parser.error("--label: required to run (or pass --table)")
    cases = args.cases.split(",")
    unknown = sorted(set(cases) - set(CASES))
    if unknown:
        parser.error(f"--cases: unknown {unknown}; expected some of {list(CASES)}")
    if args.pairs < 10 or args.warmup < 2:
        parser.error(
            f"--pairs: at least 10 and --warmup at least 2, got {args.pairs}, {args.warmup}"
        )
    cpus = None
    if args.cpus is not None:
        try:
            cpus = {int(c) for c in args.cpus.split(",")}
        except ValueError as error:
            parser.error(f"--cpus: expected CPUs such as '0' or '0,1', got {args.cpus!r} ({error})")
        if not cpus <= os.sched_getaffinity(0):
            parser.error(
                f"--cpus: expected some of this process's CPUs "
                f"{sorted(os.sched_getaffinity(0))}, got {sorted(cpus)}"
            )
    try:
        args.out.parent.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        parser.error(f"--out: cannot create the folder {args.out.parent} ({error})")
    if not os.access(args.out.parent, os.W_OK):
        parser.error(f"--out: folder {args.out.parent} is not writable")
    if args.create_dynamax_env:
        create_dynamax_env(args.dynamax_python)
    if not has_dynamax(args.dynamax_python):
        parser.error(
            f"--dynamax-python: no dynamax at {shown_path(args.dynamax_python, ROOT)} "
            "(pass --create-dynamax-env)"
        )
    speeds = cpu_speeds_us()
    if cpus is not None:
        os.sched_setaffinity(0, cpus)  # before torch starts its threads, which inherit it
    torch.set_num_threads(args.threads)

    def log(message: str) -> None:
        print(message, file=sys.stderr, flush=True)

    started = time.perf_counter()
    allocator = {k: os.environ[k] for k in ALLOCATOR_VARIABLES if k in os.environ}
    systems = {
        "linear": LinearSystem(linear_task(), args.batch, args.steps, seed=0),
        "pendulum": PendulumSystem(pendulum_task(), args.batch, args.steps, seed=0),
    }
    run: dict = {
        "label": args.label,
        "date": datetime.datetime.now().isoformat(timespec="seconds"),
        "filterkit": __version__,
        # The library measured is this checkout's, so its commit (and whether it was edited).
        "commit": git(["rev-parse", "HEAD"]),
        "library_edited": bool(git(["status", "--porcelain", "--", "filterkit"])),
        "allocator": allocator,
        "command": " ".join(
            [
                *(f"{k}={v}" for k, v in allocator.items()),
                "python benchmarks/paired_speed.py",
                *(
                    f"--{k.replace('_', '-')} {v}"
                    for k, v in vars(args).items()
                    if k
                    in ("label", "pairs", "warmup", "batch", "steps", "threads", "cpus", "cases")
                    and v is not None
                ),
            ]
        ),
        "machine": {**classical_machine_info(args.threads), "cpu_speeds_us_start": speeds},
        "cases": {},
    }
    with tempfile.TemporaryDirectory(prefix="filterkit-paired-") as tmp:
        servers = {}
        for name, system in systems.items():
            if not any(CASES[c][0] == name for c in cases):
                continue
            jobs = (dynamax_peer.linear_jobs if name == "linear" else dynamax_peer.pendulum_jobs)(
                system, batched=True, subset=1
            )
            spec = {
                **jobs[0],
                "ukf": {"alpha": OPTIONS.alpha, "beta": OPTIONS.beta, "kappa": OPTIONS.kappa},
            }
            log(f"{name}: starting the dynamax server (compiles its jobs)")
            servers[name] = DynamaxServer(args.dynamax_python, spec, jobs[1], Path(tmp), cpus=cpus)
        try:
            for case in cases:
                system_name = CASES[case][0]
                run["cases"][case] = run_case(
                    case, systems[system_name], servers[system_name], args, log
                )
        finally:
            for server in servers.values():
                server.close()
    run["seconds"] = time.perf_counter() - started
    run["machine"]["load_average_end"] = list(os.getloadavg())
    run["machine"]["cpu_speeds_us_end"] = cpu_speeds_us()
    results = json.loads(args.out.read_text()) if args.out.exists() else {"runs": []}
    results["runs"] = [r for r in results["runs"] if r["label"] != args.label] + [run]
    write_json(args.out, results)
    print(table([run]))
    print(f"wrote {shown_path(args.out, ROOT)} ({run['seconds']:.0f} s)")


if __name__ == "__main__":
    main()
