"""The command line of ``lorenz_kalmannet.py``: its options and their checks, made before any
training (a study option needs its own results file; names are the variant's)."""

from __future__ import annotations

import argparse
from pathlib import Path

from lorenz_variants import VARIANTS

from filterkit.tasks.lorenz_task import SPLITS
from filterkit.training.train_config import SCHEDULES

TRAIN_BATCH = 30
"""Sequences per optimiser step of the learned gains (the protocol's; ``--batch-size`` studies
another)."""


def names(text: str, *, allowed: tuple[str, ...], option: str) -> tuple[str, ...]:
    names = tuple(n for n in text.split(",") if n)
    unknown = [n for n in names if n not in allowed]
    if unknown:
        raise SystemExit(f"{option}: expected names among {', '.join(allowed)}, got {unknown}")
    return names


def arguments(description: str) -> argparse.Namespace:
    """The benchmark's options, checked before anything runs: the variant's learned rows
    (``args.learned_rows``) and the rows to time (``args.timing_rows``) resolved, a study
    option (schedule, batch, training split) only with its own ``--results`` file, whose
    folder must exist."""
    parser = argparse.ArgumentParser(
        description=description, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--observation", choices=sorted(VARIANTS), default="linear")
    parser.add_argument("--levels", default="10", help="1/r^2 in dB, comma-separated")
    parser.add_argument("--seeds", default="0", help="data and training seeds, comma-separated")
    parser.add_argument("--train-steps", type=int, default=300, help="per learned filter")
    parser.add_argument("--particles", type=int, default=1000)
    parser.add_argument("--learned", default=None, help="learned rows (default: all)")
    parser.add_argument("--timing", default=None, help="learned rows to time (default: --learned)")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument(
        "--schedule",
        choices=SCHEDULES,
        default="constant",
        help="learning-rate schedule of the learned gains (not alpha-MDF); default constant, "
        "the protocol's; another is a study and goes to its own --results file",
    )
    parser.add_argument(
        "--batch-size",
        type=int,
        default=TRAIN_BATCH,
        help=f"training batch of the learned gains (not alpha-MDF); default {TRAIN_BATCH}, the "
        "protocol's; another is a study and goes to its own --results file",
    )
    parser.add_argument(
        "--train-sequences",
        type=int,
        default=SPLITS["train"],
        help=f"training sequences (default {SPLITS['train']}, the benchmark's; another is a study "
        "and goes to its own --results file; validation and test stay the benchmark's)",
    )
    parser.add_argument(
        "--test-sequences",
        type=int,
        default=SPLITS["test"],
        help=f"test sequences (default {SPLITS['test']}, the benchmark's; more resolve smaller "
        "differences between rows: a study, to its own --results file)",
    )
    parser.add_argument("--no-timing", action="store_true", help="skip the speed runs")
    parser.add_argument("--write-docs", action="store_true")
    parser.add_argument("--docs-only", action="store_true")
    parser.add_argument(
        "--add-rows",
        default=None,
        help="classical rows to compute for every saved level and seed and add to the saved "
        "results (nothing is trained)",
    )
    parser.add_argument(
        "--results",
        type=Path,
        default=None,
        help="results JSON to add the runs to (default: the variant's, benchmarks/results/)",
    )
    args = parser.parse_args()
    allowed = tuple(VARIANTS[args.observation].learned)
    args.learned_rows = names(
        args.learned or ",".join(allowed), allowed=allowed, option="--learned"
    )
    args.timing_rows = (
        ()
        if args.no_timing
        else names(
            args.timing or ",".join(args.learned_rows), allowed=args.learned_rows, option="--timing"
        )
    )
    if args.schedule != "constant" and args.results is None:
        parser.error("--schedule: a study of another schedule needs its own --results file")
    if args.batch_size != TRAIN_BATCH and args.results is None:
        parser.error("--batch-size: a study of another batch needs its own --results file")
    if args.train_sequences != SPLITS["train"] and args.results is None:
        parser.error(
            "--train-sequences: a study of another training split needs its own --results file"
        )
    if args.test_sequences != SPLITS["test"] and args.results is None:
        parser.error("--test-sequences: a study of another test split needs its own --results file")
    if args.test_sequences < 2:
        parser.error(f"--test-sequences: expected at least 2, got {args.test_sequences}")
    if args.train_sequences < 1:
        parser.error(f"--train-sequences: expected at least 1, got {args.train_sequences}")
    if not 1 <= args.batch_size <= args.train_sequences:
        parser.error(
            f"--batch-size: expected 1 to {args.train_sequences} (the training sequences), got "
            f"{args.batch_size}"
        )
    if args.results is not None and args.write_docs:
        parser.error("--results: a study's own file is not the docs' table; drop --write-docs")
    if args.results is not None and not args.results.parent.is_dir():
        parser.error(f"--results: folder {str(args.results.parent)!r} does not exist")
    return args
