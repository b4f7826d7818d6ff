"""``filterkit compare --task broad``: the BROAD benchmark's tables from its data folder."""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path

from ..atomic import check_writable, write_json_atomic
from .options import parse_names, parse_positive


def is_broad(argv: Sequence[str]) -> bool:
    """Whether ``argv`` is ``compare --task broad ...`` (the BROAD benchmark has its own options)."""
    if not argv or argv[0] != "compare":
        return False
    rest = list(argv[1:])
    return "--task=broad" in rest or any(
        a == "--task" and b == "broad" for a, b in zip(rest, rest[1:])
    )


def run_broad(argv: Sequence[str]) -> int:
    """``compare --task broad``: tune/train on BROAD's training trials, print the tables per group."""
    from ..apps.broad.benchmark import FILTERS as BROAD_FILTERS
    from ..apps.broad.benchmark import markdown_tables, run_broad_benchmark, summarize

    parser = argparse.ArgumentParser(
        prog="filterkit compare --task broad",
        description="Orientation filters on the BROAD IMU data.",
    )
    parser.add_argument("--task", choices=["broad"], required=True)
    parser.add_argument(
        "--data",
        required=True,
        metavar="PATH",
        help="the BROAD data folder (the *.hdf5 trials and trials.json)",
    )
    parser.add_argument(
        "--filters",
        default="ekf,ukf,dekf,vqf,gyro",
        type=lambda t: parse_names(t, BROAD_FILTERS),
        help=f"comma-separated, among: {', '.join(BROAD_FILTERS)}",
    )
    parser.add_argument(
        "--rate", type=float, default=50.0, help="resampling rate in Hz (default: %(default)s)"
    )
    parser.add_argument(
        "--train-seconds", type=float, default=120.0, help="training budget per learned filter"
    )
    parser.add_argument("--ensemble-size", type=parse_positive, default=32)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--json", metavar="PATH", help="also write the rows and group summaries as JSON"
    )
    args = parser.parse_args(argv[1:])
    check_writable("--json", args.json)
    if not Path(args.data).expanduser().is_dir():
        raise ValueError(
            f"--data: expected the BROAD data folder, got {args.data!r}, which is not a directory"
        )
    rows = run_broad_benchmark(
        args.data,
        rate_hz=args.rate,
        filters=args.filters,
        train_seconds=args.train_seconds,
        ensemble_size=args.ensemble_size,
        seed=args.seed,
    )
    print(markdown_tables(rows, split="test"))
    if args.json:
        write_json_atomic(
            args.json,
            {"rate_hz": args.rate, "seed": args.seed, "summary": summarize(rows), "rows": rows},
        )
        print(f"\nwrote {args.json}")
    return 0
