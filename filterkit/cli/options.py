"""The command line's parser: its commands, their options and the training budget they give."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from ..amdf import LATENT_FILTERS
from ..comparison import (
    ALL_FILTER_NAMES,
    DATASET_FILTERS,
)
from ..comparison.folds import CALIBRATIONS
from ..differentiable import LEARNED_FILTERS
from ..protocol import PROTOCOLS, ProtocolConfig
from ..tasks import TASKS

DEMO_FILTERS = ("ekf", "ukf", "enkf", "pf", "filterpy-ekf", "filterpy-ukf")
TRAINABLE_FILTERS = (*LEARNED_FILTERS, *LATENT_FILTERS)
"""Every filter ``train --filter`` trains: those ``compare`` trains (learned and latent)."""
DEMO_GAINS = ("dekf", "denkf", "dattn", "kalmannet")
"""The learned gains of the demo's second table, over one shared 20%-wrong pendulum model."""
DEMO_WRONG_LENGTH = 1.2
"""The pendulum length (m) of the demo's wrong model; the data's is 1.0."""
ALL_FILTERS = ALL_FILTER_NAMES

# The help text is plain text (argparse prints it as written): no reStructuredText markup.
DESCRIPTION = "Classical and learned Bayesian filters as interchangeable parts."
EPILOG = """\
examples:
  filterkit demo
  filterkit compare --task pendulum --filters ekf,ukf,pf
  filterkit generate softrobot --help

Run 'filterkit COMMAND --help' for the options of a command."""


def parse_names(text: str, valid: Sequence[str]) -> list[str]:
    """The comma-separated names of ``text``, each among ``valid`` (argparse's error otherwise)."""
    names = [n.strip() for n in text.split(",") if n.strip()]
    unknown = [n for n in names if n not in valid]
    if not names or unknown:
        raise argparse.ArgumentTypeError(f"expected names among {', '.join(valid)}, got {text!r}")
    return names


def parse_positive(text: str) -> int:
    """``text`` as an integer > 0 (argparse's error otherwise)."""
    value = int(text)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return value


def _add_run_options(parser: argparse.ArgumentParser, *, batch: int, steps: int) -> None:
    parser.add_argument(
        "--seed", type=int, default=0, help="seed for the data and the sampling filters"
    )
    parser.add_argument(
        "--batch", type=parse_positive, default=batch, help="number of simulated test sequences"
    )
    parser.add_argument(
        "--steps", type=parse_positive, default=steps, help="time steps per sequence"
    )
    parser.add_argument(
        "--ensemble-size",
        type=parse_positive,
        help="ensemble members (tasks: the EnKF, default 200; data: dEnKF, dattn and the latent "
        "filters, default their setup's)",
    )
    parser.add_argument(
        "--particles",
        type=parse_positive,
        help="particles (tasks: the PF, default 2000; data: the learned particle filters at "
        "evaluation, default 1000)",
    )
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
        "--train-steps",
        type=parse_positive,
        help="optimiser-step budget per learned filter (and for the process-model pre-training); "
        "without --train-seconds it is the only budget, and a seeded CPU run repeats bitwise",
    )
    parser.add_argument(
        "--pretrain-steps",
        type=parse_positive,
        help="optimiser-step budget of the process-model pre-training (default: --train-steps); "
        "one of its steps costs a fraction of a filter's",
    )
    parser.add_argument(
        "--train-seconds",
        type=float,
        help="wall-clock budget per learned filter (default 150 s where no step budget is given)",
    )
    parser.add_argument(
        "--pretrain-seconds",
        type=float,
        help="process-model pre-training budget (default 30 s where no step budget is given)",
    )
    parser.add_argument(
        "--batch-size",
        type=parse_positive,
        default=ProtocolConfig.batch_size,
        help="training windows per optimiser step (default %(default)s)",
    )
    parser.add_argument(
        "--window",
        type=parse_positive,
        default=ProtocolConfig.window,
        help="steps per training window (default %(default)s; the latent filters filter all but "
        "their first N, so longer windows train them on the spread they reach on long sequences)",
    )
    parser.add_argument(
        "--train-sequences", type=parse_positive, default=256, help="simulated training sequences"
    )
    parser.add_argument(
        "--progress",
        action="store_true",
        help="show training progress bars (a line per filter and fold is shown on a terminal anyway)",
    )
    parser.add_argument(
        "--match-innovations",
        action="store_true",
        help="after training, also match each calibrated learned filter's covariances to its "
        "innovations: inflated where its mean NIS so far exceeds the held-out windows' "
        "(Kalman-form rules and Gaussian-likelihood particle filters; the others keep the scale)",
    )


def _add_trial_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--trial-window",
        type=parse_positive,
        metavar="STEPS",
        help="with --data: cut every recording into trials of this many steps",
    )
    parser.add_argument(
        "--trial-stride",
        type=parse_positive,
        metavar="STEPS",
        help="with --trial-window: steps between trial starts (default: the window)",
    )


def protocol_config(args: argparse.Namespace) -> ProtocolConfig:
    """The training budget: step budgets alone when only --train-steps (and --pretrain-steps)
    are given; a wall-clock default only where no step budget is (:class:`ProtocolConfig`)."""
    return ProtocolConfig(
        protocol=args.protocol,
        train_seconds=args.train_seconds,
        train_steps=args.train_steps,
        pretrain_seconds=args.pretrain_seconds,
        pretrain_steps=args.pretrain_steps,
        batch_size=args.batch_size,
        window=args.window,
        seed=args.seed,
        progress=args.progress,
        match_innovations=args.match_innovations,
    )


def progress_printer(args: argparse.Namespace):
    """A line printer to stderr when asked for (--progress) or when stderr is a terminal."""
    if not (args.progress or sys.stderr.isatty()):
        return None
    return lambda line: print(line, file=sys.stderr, flush=True)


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
    _add_demo_parser(sub)
    _add_compare_parser(sub)
    _add_train_parser(sub)
    _add_generate_parser(sub)
    return parser


def _add_demo_parser(sub) -> None:
    """``filterkit demo``: the classical table and the gain swap on the pendulum."""
    demo = sub.add_parser(
        "demo", help="compare filters on the nonlinear pendulum; print a table, write a plot"
    )
    _add_run_options(demo, batch=32, steps=200)
    demo.add_argument(
        "--classical",
        action="store_true",
        help="only the classical filters (the short version: no training)",
    )
    demo.add_argument(
        "--train-steps",
        type=parse_positive,
        default=200,
        help="optimiser steps per learned gain of the swap table (default %(default)s)",
    )
    demo.add_argument(
        "--train-sequences",
        type=parse_positive,
        default=128,
        help="simulated training sequences of the swap table (default %(default)s)",
    )
    demo.set_defaults(plot="results/demo.png", json="results/demo.json")


def _add_compare_parser(sub) -> None:
    """``filterkit compare``: named filters on a built-in task or a dataset file."""
    cmp = sub.add_parser(
        "compare",
        help="compare named filters on a built-in task or a dataset file",
        epilog="Real IMU data: 'compare --task broad --data PATH [--filters ...] [--rate 50]' (see 'compare --task broad --help').",
    )
    source = cmp.add_mutually_exclusive_group(required=True)
    source.add_argument("--task", choices=sorted(TASKS))
    source.add_argument(
        "--data",
        metavar="PATH",
        help="a dataset in filterkit's HDF5 format (docs/data-format.md); learned and latent "
        f"filters ({', '.join(DATASET_FILTERS)}) are trained on it fold by fold",
    )
    cmp.add_argument(
        "--filters",
        required=True,
        type=lambda t: parse_names(t, ALL_FILTERS),
        help=f"comma-separated, among: {', '.join(ALL_FILTERS)}",
    )
    cmp.add_argument(
        "--modalities",
        type=lambda t: [m for m in t.split(",") if m],
        help="with --data: modalities to use",
    )
    cmp.add_argument(
        "--folds",
        type=parse_positive,
        default=1,
        help="k folds (dataset: by sequence, 1 = one train/test split with a fifth for testing; "
        "task: independent draws)",
    )
    cmp.add_argument(
        "--smooth",
        action="store_true",
        help="with --task: also score each torch Gaussian filter (kf, ekf, ukf) smoothed by its "
        "RTS smoother, as a row '<name>-rts'",
    )
    _add_run_options(cmp, batch=32, steps=200)
    _add_training_options(cmp)
    _add_trial_options(cmp)
    cmp.add_argument(
        "--calibration",
        choices=CALIBRATIONS,
        default="windows",
        help="with --data: fit each learned filter's covariance scale on the validation windows "
        "(default) or on a fifth of each fold's training sequences held out whole (held-out: "
        "closer to the test's error, fewer sequences to train on); refit: the held-out run's "
        "scale carried to a filter trained on every sequence (two trainings per fold)",
    )


def _add_train_parser(sub) -> None:
    """``filterkit train``: one learned filter, saved for reuse."""
    train = sub.add_parser("train", help="train one learned filter and save its checkpoint")
    source = train.add_mutually_exclusive_group(required=True)
    source.add_argument("--task", choices=sorted(TASKS))
    source.add_argument("--data", metavar="PATH")
    train.add_argument("--filter", required=True, choices=TRAINABLE_FILTERS)
    train.add_argument("--modalities", type=lambda t: [m for m in t.split(",") if m])
    train.add_argument("--seed", type=int, default=0)
    train.add_argument(
        "--steps", type=parse_positive, default=100, help="steps per simulated training sequence"
    )
    train.add_argument(
        "--out", metavar="DIR", help="checkpoint folder (default models/<filter>-<task>-seed<S>)"
    )
    train.add_argument(
        "--ensemble-size", type=parse_positive, help="ensemble members of denkf and dattn"
    )
    train.add_argument(
        "--checkpoint-every",
        type=parse_positive,
        default=25,
        metavar="STEPS",
        help="also write a checkpoint every this many steps (default %(default)s)",
    )
    train.add_argument(
        "--resume",
        action="store_true",
        help="continue the interrupted run whose checkpoint is in --out (same data and options)",
    )
    _add_training_options(train)
    _add_trial_options(train)


def _add_generate_parser(sub) -> None:
    """``filterkit generate softrobot ...``: the generator's own options follow its name."""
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
