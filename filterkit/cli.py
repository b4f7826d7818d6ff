"""Command line: ``filterkit demo | compare | train | generate`` (or ``python -m filterkit ...``)."""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path

from .atomic import write_json_atomic
from .compare import (
    ALL_FILTER_NAMES,
    compare,
    compare_dataset,
    dataset_sequences,
    learned_setup_for,
    observation_statistics,
)
from .data import load_dataset
from .differentiable import LEARNED_FILTERS, LearnedSetup
from .plotting import plot_trajectories
from .protocol import PROTOCOLS, ProtocolConfig, train_learned_filters
from .registry import FilterOptions
from .tasks import TASKS, get_task

DEMO_FILTERS = ("ekf", "ukf", "enkf", "pf", "filterpy-ekf", "filterpy-ukf")
ALL_FILTERS = ALL_FILTER_NAMES

# The help text is plain text (argparse prints it as written): no reStructuredText markup.
DESCRIPTION = "Classical and learned Bayesian filters as interchangeable parts."
EPILOG = """\
examples:
  filterkit demo
  filterkit compare --task pendulum --filters ekf,ukf,pf
  filterkit generate softrobot --help

Run 'filterkit COMMAND --help' for the options of a command."""


def _names(text: str, valid: Sequence[str]) -> list[str]:
    names = [n.strip() for n in text.split(",") if n.strip()]
    unknown = [n for n in names if n not in valid]
    if not names or unknown:
        raise argparse.ArgumentTypeError(f"expected names among {', '.join(valid)}, got {text!r}")
    return names


def _positive(text: str) -> int:
    value = int(text)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return value


def _add_run_options(parser: argparse.ArgumentParser, *, batch: int, steps: int) -> None:
    parser.add_argument(
        "--seed", type=int, default=0, help="seed for the data and the sampling filters"
    )
    parser.add_argument(
        "--batch", type=_positive, default=batch, help="number of simulated test sequences"
    )
    parser.add_argument("--steps", type=_positive, default=steps, help="time steps per sequence")
    parser.add_argument("--ensemble-size", type=_positive, default=200)
    parser.add_argument("--particles", type=_positive, default=2000)
    parser.add_argument("--json", metavar="PATH", help="also write the results as JSON")
    parser.add_argument("--plot", metavar="PATH", help="write a plot of one sequence (PNG)")


def _add_training_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--protocol",
        choices=PROTOCOLS,
        default="frozen-process",
        help="how learned filters are trained",
    )
    parser.add_argument(
        "--train-seconds", type=float, default=150.0, help="training budget per learned filter"
    )
    parser.add_argument(
        "--pretrain-seconds", type=float, default=30.0, help="process-model pre-training budget"
    )
    parser.add_argument(
        "--train-sequences", type=_positive, default=256, help="simulated training sequences"
    )
    parser.add_argument("--progress", action="store_true", help="show training progress bars")


def _protocol(args: argparse.Namespace) -> ProtocolConfig:
    return ProtocolConfig(
        protocol=args.protocol,
        train_seconds=args.train_seconds,
        pretrain_seconds=args.pretrain_seconds,
        seed=args.seed,
        progress=args.progress,
    )


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``filterkit`` (subcommands demo, compare, train, generate).

    Its name is ``filterkit`` however it is started (console script or ``python -m filterkit``).
    """
    parser = argparse.ArgumentParser(
        prog="filterkit",
        description=DESCRIPTION,
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    demo = sub.add_parser(
        "demo", help="compare filters on the nonlinear pendulum; print a table, write a plot"
    )
    _add_run_options(demo, batch=32, steps=200)
    demo.set_defaults(plot="results/demo.png", json="results/demo.json")

    cmp = sub.add_parser(
        "compare",
        help="compare named filters on a built-in task or a dataset file",
        epilog="Real IMU data: 'compare --task broad --data PATH [--filters ...] [--rate 50]' (see 'compare --task broad --help').",
    )
    source = cmp.add_mutually_exclusive_group(required=True)
    source.add_argument("--task", choices=sorted(TASKS))
    source.add_argument(
        "--data", metavar="PATH", help="a dataset in filterkit's HDF5 format (learned filters only)"
    )
    cmp.add_argument(
        "--filters",
        required=True,
        type=lambda t: _names(t, ALL_FILTERS),
        help=f"comma-separated, among: {', '.join(ALL_FILTERS)}",
    )
    cmp.add_argument(
        "--modalities",
        type=lambda t: [m for m in t.split(",") if m],
        help="with --data: modalities to use",
    )
    cmp.add_argument(
        "--folds",
        type=_positive,
        default=1,
        help="k folds (dataset: split by sequence; task: independent draws)",
    )
    _add_run_options(cmp, batch=32, steps=200)
    _add_training_options(cmp)

    train = sub.add_parser("train", help="train one learned filter and save its checkpoint")
    source = train.add_mutually_exclusive_group(required=True)
    source.add_argument("--task", choices=sorted(TASKS))
    source.add_argument("--data", metavar="PATH")
    train.add_argument("--filter", required=True, choices=LEARNED_FILTERS)
    train.add_argument("--modalities", type=lambda t: [m for m in t.split(",") if m])
    train.add_argument("--seed", type=int, default=0)
    train.add_argument(
        "--steps", type=_positive, default=100, help="steps per simulated training sequence"
    )
    train.add_argument(
        "--out", metavar="DIR", help="checkpoint folder (default models/<filter>-<task>-seed<S>)"
    )
    _add_training_options(train)

    gen = sub.add_parser(
        "generate",
        help="generate a simulated dataset (softrobot; needs pip install 'filterkit[softrobot]')",
    )
    gen.add_argument("dataset", choices=["softrobot"])
    gen.add_argument(
        "rest",
        nargs=argparse.REMAINDER,
        help="options of the generator (see --help after the name)",
    )
    return parser


def _run_compare(args: argparse.Namespace) -> int:
    check_output_path("--json", args.json)
    check_output_path("--plot", args.plot)
    if getattr(args, "data", None):
        table = compare_dataset(
            args.data,
            args.filters,
            modalities=args.modalities,
            folds=max(args.folds, 2),
            seed=args.seed,
            protocol=_protocol(args),
        )
        print(table.to_markdown())
        if args.json:
            write_json_atomic(args.json, table.to_dict())
        return 0
    task_name = "pendulum" if args.command == "demo" else args.task
    filters = list(DEMO_FILTERS) if args.command == "demo" else args.filters
    task = get_task(task_name)
    options = FilterOptions(
        ensemble_size=args.ensemble_size, num_particles=args.particles, seed=args.seed
    )
    protocol = _protocol(args) if args.command == "compare" else None
    extra = (
        {"folds": args.folds, "protocol": protocol, "train_sequences": args.train_sequences}
        if protocol
        else {}
    )
    table, data, outputs = compare(
        task,
        filters,
        batch_size=args.batch,
        steps=args.steps,
        seed=args.seed,
        options=options,
        **extra,
    )
    print(table.to_markdown())
    if args.json:
        write_json_atomic(args.json, table.to_dict())
        print(f"\nwrote {args.json}")
    if args.plot:
        path = plot_trajectories(data, outputs, args.plot, state_names=task.state_names, dt=task.dt)
        print(f"wrote {path}")
    return 0


def _run_train(args: argparse.Namespace) -> int:
    if args.data:
        data = dataset_sequences(args.data, modalities=args.modalities)
        cut = max(1, data.batch_size // 10)
        train, val = data.select(slice(cut, None)), data.select(slice(0, cut))
        modalities = {m: o.shape[-1] for m, o in data.observations.items()}
        setup = LearnedSetup(
            state_dim=data.states.shape[-1],
            modalities=modalities,
            action_dim=0 if data.actions is None else data.actions.shape[-1],
            # Statistics of the training sequences only, saved with the checkpoint's setup.
            normalization=observation_statistics(
                load_dataset(args.data), list(range(cut, data.batch_size)), list(modalities)
            ),
        )
        source = Path(args.data).stem
        protocol = replace(
            _protocol(args), window=min(_protocol(args).window, data.steps)
        )  # short recordings
    else:
        task = get_task(args.task)
        train = task.sample(args.train_sequences, args.steps, seed=10_000 + args.seed)
        val = task.sample(max(args.train_sequences // 10, 2), args.steps, seed=10_001 + args.seed)
        setup, source = learned_setup_for(task), args.task
        protocol = _protocol(args)
    out = Path(args.out or f"models/{args.filter}-{source}-seed{args.seed}")
    out.parent.mkdir(parents=True, exist_ok=True)
    # Train into a staging folder and move the finished checkpoint into place only at the end,
    # so an interrupted or failed run leaves nothing half-written under ``out``.
    staging = Path(tempfile.mkdtemp(dir=out.parent, prefix=f".{out.name}-staging-"))
    try:
        model = train_learned_filters(
            [args.filter], setup, train, val, protocol, checkpoint_root=staging
        )[args.filter]
        out.mkdir(exist_ok=True)
        for item in (staging / args.filter).iterdir():
            item.replace(out / item.name)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    with_val = model.training_loss(val).item()
    print(f"trained {args.filter} on {source}; validation loss {with_val:.4f}; checkpoint in {out}")
    return 0


def _is_broad(argv: Sequence[str]) -> bool:
    """Whether ``argv`` is ``compare --task broad ...`` (the BROAD benchmark has its own options)."""
    if not argv or argv[0] != "compare":
        return False
    rest = list(argv[1:])
    return "--task=broad" in rest or any(
        a == "--task" and b == "broad" for a, b in zip(rest, rest[1:])
    )


def _run_broad(argv: Sequence[str]) -> int:
    """``compare --task broad``: tune/train on BROAD's training trials, print the tables per group."""
    from .broad.benchmark import FILTERS as BROAD_FILTERS
    from .broad.benchmark import markdown_tables, run_broad_benchmark, summarize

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
        type=lambda t: _names(t, BROAD_FILTERS),
        help=f"comma-separated, among: {', '.join(BROAD_FILTERS)}",
    )
    parser.add_argument(
        "--rate", type=float, default=50.0, help="resampling rate in Hz (default: %(default)s)"
    )
    parser.add_argument(
        "--train-seconds", type=float, default=120.0, help="training budget per learned filter"
    )
    parser.add_argument("--ensemble-size", type=_positive, default=32)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--json", metavar="PATH", help="also write the rows and group summaries as JSON"
    )
    args = parser.parse_args(argv[1:])
    check_output_path("--json", args.json)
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


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line with ``argv`` (default ``sys.argv[1:]``); returns the exit status (2 on bad input)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if _is_broad(argv):
        try:
            return _run_broad(argv)
        except (ValueError, OSError) as error:
            print(f"error: {_one_line(error)}", file=sys.stderr)
            return 2
    args = build_parser().parse_args(argv)
    try:
        if args.command == "generate":
            from .softrobot import main_generate  # lazy: mujoco only when asked for

            return main_generate(args.rest)
        if args.command == "train":
            return _run_train(args)
        return _run_compare(args)
    except (ValueError, OSError) as error:
        # Expected failures (bad input, unreadable data, unwritable output, a full disk) end in
        # one line naming the path and the cause; an OSError's str() carries both.
        print(f"error: {_one_line(error)}", file=sys.stderr)
        return 2


def _one_line(error: Exception) -> str:
    """The error's message on one line (an HDF5 or OS message may span several)."""
    return " ".join(str(error).split())


def check_output_path(option: str, path: str | None) -> None:
    """Raise ValueError unless the file ``path`` (given as ``option``) can be written.

    Checked before the long work starts: a run that ends in an unwritable output wastes it. The
    nearest existing folder above ``path`` must be a writable directory (missing folders below
    it are created at write time), and ``path`` itself must not be a directory.
    """
    if path is None:
        return
    target = Path(path).expanduser()
    if target.is_dir():
        raise ValueError(f"{option}: cannot write {str(target)!r}: it is a directory")
    folder = target.parent
    while not folder.exists() and folder != folder.parent:
        folder = folder.parent
    if not folder.is_dir():
        raise ValueError(
            f"{option}: cannot write {str(target)!r}: {str(folder)!r} is not a directory"
        )
    if not os.access(folder, os.W_OK | os.X_OK):
        raise ValueError(f"{option}: cannot write {str(target)!r}: {str(folder)!r} is not writable")
    if target.exists() and not os.access(target, os.W_OK):
        raise ValueError(f"{option}: cannot write {str(target)!r}: the file is not writable")
