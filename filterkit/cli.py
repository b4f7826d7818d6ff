"""Command line: ``python -m filterkit demo`` and ``python -m filterkit compare ...``."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from .compare import compare, write_json_atomic
from .plotting import plot_trajectories
from .registry import FILTERS, FilterOptions
from .tasks import TASKS, get_task

DEMO_FILTERS = ("ekf", "ukf", "enkf", "pf", "filterpy-ekf", "filterpy-ukf")


def _filter_list(text: str) -> list[str]:
    names = [n.strip() for n in text.split(",") if n.strip()]
    unknown = [n for n in names if n not in FILTERS]
    if not names or unknown:
        raise argparse.ArgumentTypeError(f"expected names among {', '.join(FILTERS)}, got {text!r}")
    return names


def _positive(text: str) -> int:
    value = int(text)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return value


def _add_run_options(parser: argparse.ArgumentParser, *, batch: int, steps: int) -> None:
    parser.add_argument("--seed", type=int, default=0, help="seed for the data and the sampling filters")
    parser.add_argument("--batch", type=_positive, default=batch, help="number of simulated sequences")
    parser.add_argument("--steps", type=_positive, default=steps, help="time steps per sequence")
    parser.add_argument("--ensemble-size", type=_positive, default=200)
    parser.add_argument("--particles", type=_positive, default=2000)
    parser.add_argument("--json", metavar="PATH", help="also write the results as JSON")
    parser.add_argument("--plot", metavar="PATH", help="write a plot of one sequence (PNG)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m filterkit", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    demo = sub.add_parser("demo", help="compare filters on the nonlinear pendulum; print a table, write a plot")
    _add_run_options(demo, batch=32, steps=200)
    demo.set_defaults(plot="results/demo.png", json="results/demo.json")
    cmp = sub.add_parser("compare", help="compare named filters on a built-in task")
    cmp.add_argument("--task", required=True, choices=sorted(TASKS))
    cmp.add_argument("--filters", required=True, type=_filter_list, help=f"comma-separated, among: {', '.join(FILTERS)}")
    _add_run_options(cmp, batch=32, steps=200)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    task_name = "pendulum" if args.command == "demo" else args.task
    filters = list(DEMO_FILTERS) if args.command == "demo" else args.filters
    task = get_task(task_name)
    options = FilterOptions(ensemble_size=args.ensemble_size, num_particles=args.particles, seed=args.seed)
    try:
        table, data, outputs = compare(task, filters, batch_size=args.batch, steps=args.steps, seed=args.seed, options=options)
    except ValueError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    print(table.to_markdown())
    if args.json:
        write_json_atomic(args.json, table.to_dict())
        print(f"\nwrote {args.json}")
    if args.plot:
        path = plot_trajectories(data, outputs, args.plot, state_names=task.state_names, dt=task.dt)
        print(f"wrote {path}")
    return 0
