"""Command line: ``filterkit demo | compare | train | generate`` (or ``python -m filterkit ...``)."""

from __future__ import annotations

import argparse
import json
import shutil
import signal
import sys
import tempfile
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path

from .amdf import LATENT_FILTERS, AlphaMDFConfig
from .atomic import check_writable, write_json_atomic
from .comparison import (
    ALL_FILTER_NAMES,
    DATASET_FILTERS,
    compare,
    compare_dataset,
    compare_over_wrong_model,
    learned_setup_for,
)
from .comparison.folds import CALIBRATIONS, VALIDATION_WINDOW_FACTOR
from .data import load_dataset
from .differentiable import LEARNED_FILTERS, LearnedSetup
from .plotting import plot_trajectories
from .protocol import PROTOCOLS, ProtocolConfig, train_latent_filters, train_learned_filters
from .registry import FilterOptions
from .tasks import TASKS, get_task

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
    parser.add_argument(
        "--ensemble-size",
        type=_positive,
        help="ensemble members (tasks: the EnKF, default 200; data: dEnKF, dattn and the latent "
        "filters, default their setup's)",
    )
    parser.add_argument(
        "--particles",
        type=_positive,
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
        type=_positive,
        help="optimiser-step budget per learned filter (and for the process-model pre-training); "
        "without --train-seconds it is the only budget, and a seeded CPU run repeats bitwise",
    )
    parser.add_argument(
        "--pretrain-steps",
        type=_positive,
        help="optimiser-step budget of the process-model pre-training (default: --train-steps); "
        "one of its steps costs a fraction of a filter's",
    )
    parser.add_argument(
        "--train-seconds",
        type=float,
        help="wall-clock budget per learned filter (default 150 without --train-steps)",
    )
    parser.add_argument(
        "--pretrain-seconds",
        type=float,
        help="process-model pre-training budget (default 30 without --train-steps)",
    )
    parser.add_argument(
        "--batch-size",
        type=_positive,
        default=ProtocolConfig.batch_size,
        help="training windows per optimiser step (default %(default)s)",
    )
    parser.add_argument(
        "--window",
        type=_positive,
        default=ProtocolConfig.window,
        help="steps per training window (default %(default)s; the latent filters filter all but "
        "their first N, so longer windows train them on the spread they reach on long sequences)",
    )
    parser.add_argument(
        "--train-sequences", type=_positive, default=256, help="simulated training sequences"
    )
    parser.add_argument(
        "--progress",
        action="store_true",
        help="show training progress bars (a line per filter and fold is shown on a terminal anyway)",
    )


def _add_trial_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--trial-window",
        type=_positive,
        metavar="STEPS",
        help="with --data: cut every recording into trials of this many steps",
    )
    parser.add_argument(
        "--trial-stride",
        type=_positive,
        metavar="STEPS",
        help="with --trial-window: steps between trial starts (default: the window)",
    )


def _protocol(args: argparse.Namespace) -> ProtocolConfig:
    """The training budget: step budgets alone when only --train-steps (and --pretrain-steps)
    are given; a wall-clock default only where no step budget is."""
    steps = args.train_steps
    seconds = args.train_seconds if args.train_seconds is not None or steps else 150.0
    pretrain_budget = steps or args.pretrain_steps
    pretrain = (
        args.pretrain_seconds if args.pretrain_seconds is not None or pretrain_budget else 30.0
    )
    return ProtocolConfig(
        protocol=args.protocol,
        train_seconds=seconds,
        train_steps=steps or ProtocolConfig.train_steps,
        pretrain_seconds=pretrain,
        pretrain_steps=args.pretrain_steps,
        batch_size=args.batch_size,
        window=args.window,
        seed=args.seed,
        progress=args.progress,
    )


def _progress_printer(args: argparse.Namespace):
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
        type=_positive,
        default=200,
        help="optimiser steps per learned gain of the swap table (default %(default)s)",
    )
    demo.add_argument(
        "--train-sequences",
        type=_positive,
        default=128,
        help="simulated training sequences of the swap table (default %(default)s)",
    )
    demo.set_defaults(plot="results/demo.png", json="results/demo.json")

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
        "closer to the test's error, fewer sequences to train on)",
    )

    train = sub.add_parser("train", help="train one learned filter and save its checkpoint")
    source = train.add_mutually_exclusive_group(required=True)
    source.add_argument("--task", choices=sorted(TASKS))
    source.add_argument("--data", metavar="PATH")
    train.add_argument("--filter", required=True, choices=TRAINABLE_FILTERS)
    train.add_argument("--modalities", type=lambda t: [m for m in t.split(",") if m])
    train.add_argument("--seed", type=int, default=0)
    train.add_argument(
        "--steps", type=_positive, default=100, help="steps per simulated training sequence"
    )
    train.add_argument(
        "--out", metavar="DIR", help="checkpoint folder (default models/<filter>-<task>-seed<S>)"
    )
    train.add_argument(
        "--ensemble-size", type=_positive, help="ensemble members of denkf and dattn"
    )
    train.add_argument(
        "--checkpoint-every",
        type=_positive,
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
    check_writable("--json", args.json)
    check_writable("--plot", args.plot)
    if getattr(args, "data", None):
        if args.plot:
            raise ValueError("--plot: plots are for built-in tasks; with --data use --json")
        if args.smooth:
            raise ValueError(
                "--smooth: smoothed rows need a built-in task's classical filters, not --data"
            )
        table = compare_dataset(
            args.data,
            args.filters,
            modalities=args.modalities,
            folds=args.folds,
            seed=args.seed,
            protocol=_protocol(args),
            ensemble_size=args.ensemble_size,
            particles=args.particles,
            trial_window=args.trial_window,
            trial_stride=args.trial_stride,
            calibration=args.calibration,
            progress=_progress_printer(args),
        )
        print(table.to_markdown())
        if args.json:
            write_json_atomic(args.json, table.to_dict())
            print(f"\nwrote {args.json}")
        return 0
    if getattr(args, "trial_window", None) or getattr(args, "trial_stride", None):
        raise ValueError("--trial-window/--trial-stride: expected them with --data, not --task")
    task_name = "pendulum" if args.command == "demo" else args.task
    filters = list(DEMO_FILTERS) if args.command == "demo" else args.filters
    task = get_task(task_name)
    options = FilterOptions(
        ensemble_size=args.ensemble_size or 200,
        num_particles=args.particles or 2000,
        seed=args.seed,
    )
    protocol = _protocol(args) if args.command == "compare" else None
    extra = (
        {
            "folds": args.folds,
            "protocol": protocol,
            "train_sequences": args.train_sequences,
            "progress": _progress_printer(args),
            "smooth": args.smooth,
        }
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
    payload = table.to_dict()
    if args.command == "demo" and not args.classical:
        swap, _, swapped = _demo_swap(args, task)
        payload["swap"] = swap.to_dict()
        # The true-model EKF is already a row of the first table.
        extra = {f"{k} ({swap.process_models[k]})": v for k, v in swapped.items() if k != "ekf"}
        outputs = {**outputs, **extra}
    if args.json:
        write_json_atomic(args.json, payload)
        print(f"\nwrote {args.json}")
    if args.plot:
        path = plot_trajectories(data, outputs, args.plot, state_names=task.state_names, dt=task.dt)
        print(f"wrote {path}")
    return 0


def _demo_swap(args: argparse.Namespace, task):
    """The demo's second table: the same test data seen through a 20%-wrong pendulum; the
    learned gains over that one shared model against the EKF with the true and the wrong model."""
    wrong = get_task("pendulum", length=DEMO_WRONG_LENGTH)
    protocol = ProtocolConfig(
        train_steps=args.train_steps,
        train_seconds=None,
        pretrain_seconds=None,
        batch_size=16,
        window=20,
        seed=args.seed,
    )
    table, data, outputs = compare_over_wrong_model(
        task,
        wrong,
        list(DEMO_GAINS),
        protocol=protocol,
        batch_size=args.batch,
        steps=args.steps,
        seed=args.seed,
        train_sequences=args.train_sequences,
        true_label="true (l = 1.0 m)",
        wrong_label=f"wrong (l = {DEMO_WRONG_LENGTH} m)",
    )
    print(
        f"\nThe gain swap: the same pendulum through a model with a "
        f"{DEMO_WRONG_LENGTH - 1:.0%} wrong length; every learned gain runs over that one shared "
        f"model (frozen) with a learned sensor side, {args.train_steps} optimiser steps each on "
        f"{args.train_sequences} simulated sequences.\n"
    )
    print(table.to_markdown())
    return table, data, outputs


VALIDATION_FRACTION = 0.1
"""The share of a dataset's sequences that ``train --data`` validates on."""


def _dataset_training(args: argparse.Namespace):
    """Training and validation windows of a dataset file and the setup with its statistics.

    Validation holds a tenth of the sequences (at least one), drawn with ``--seed``
    (:func:`~filterkit.data.train_val_split`: a recording's order often follows a session, so
    its first tenth would not be like the rest); states, actions and observations are
    normalised with the statistics of the others, declared angles are filtered as (sin, cos)
    pairs. The statistics, the validation sequences and the angle map are saved in the setup
    (``normalization`` and ``extra``).
    """
    from .data import (
        AngleEmbedding,
        NormalizationStats,
        StateLayout,
        cut_trials,
        train_val_split,
        window_batch,
    )
    from .data.layout import select_modalities

    dataset = load_dataset(args.data)
    if args.trial_window is not None:
        dataset = cut_trials(dataset, args.trial_window, stride=args.trial_stride)
    if len(dataset) < 2:
        raise ValueError(
            f"--data: expected at least 2 sequences (training and validation), got {len(dataset)}; "
            "cut a long recording with --trial-window"
        )
    embedding = AngleEmbedding.from_layout(StateLayout.from_metadata(dataset.metadata))
    dataset = embedding.embed_dataset(dataset)
    names = select_modalities(dataset.modalities, args.modalities)
    fit_idx, val_idx = train_val_split(range(len(dataset)), VALIDATION_FRACTION, seed=args.seed)
    protocol = _protocol(args)
    window = min(protocol.window, max(dataset.lengths))  # short recordings: whole sequences
    protocol = replace(protocol, window=window)
    train = window_batch(dataset, fit_idx, window, stride=max(1, window // 4), modalities=names)
    # As compare --data validates: windows twice the training window (the spread the covariance
    # scale is fitted to settles only after the first steps from the true start).
    longest = max(dataset.records[i].steps for i in val_idx)
    val_window = max(window, min(VALIDATION_WINDOW_FACTOR * window, longest))
    val = window_batch(dataset, val_idx, val_window, stride=val_window, modalities=names)
    first = dataset.records[0]
    keys = ["state", "action", *(f"obs/{m}" for m in names)]
    stats = embedding.fix_stats(NormalizationStats.compute(dataset, fit_idx).subset(keys))
    setup = LearnedSetup(
        state_dim=first.state.shape[1],
        modalities={m: first.obs[m].shape[1] for m in names},
        action_dim=0 if first.action is None else first.action.shape[1],
        normalization=stats.to_dict(),
        extra={
            "validation": {
                "sequences": val_idx,
                "seed": args.seed,
                "fraction": VALIDATION_FRACTION,
                "window": val_window,
            },
            "state_columns": list(dataset.metadata.state_names),
            "angle_embedding": embedding.to_dict(),
        },
        **({} if args.ensemble_size is None else {"ensemble_size": args.ensemble_size}),
    )
    for batch, length, role in ((train, window, "train"), (val, val_window, "validate")):
        if batch.skipped:
            print(
                f"note: sequences {sorted(batch.skipped)} are shorter than the {length}-step "
                f"windows they would {role} on and {role} nothing",
                file=sys.stderr,
            )
    return train.data, val.data, setup, protocol


_COMPLETE = ("checkpoint.pt", "config.json", "history.json")


class _Interrupted(Exception):
    """SIGINT or SIGTERM arrived during training."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


def _raise_interrupted(signum: int, frame) -> None:
    raise _Interrupted(signum)


def _run_train(args: argparse.Namespace) -> int:
    source = Path(args.data).stem if args.data else args.task
    out = Path(args.out or f"models/{args.filter}-{source}-seed{args.seed}")
    check_writable("--out", out / "checkpoint.pt")  # before any data is read or step trained
    if args.data:
        train, val, setup, protocol = _dataset_training(args)
    else:
        if args.trial_window or args.trial_stride:
            raise ValueError("--trial-window/--trial-stride: expected them with --data, not --task")
        task = get_task(args.task)
        train = task.sample(args.train_sequences, args.steps, seed=10_000 + args.seed)
        val = task.sample(max(args.train_sequences // 10, 2), args.steps, seed=10_001 + args.seed)
        setup = learned_setup_for(task)
        protocol = _protocol(args)
    protocol = replace(protocol, checkpoint_every=args.checkpoint_every)
    has_checkpoint = (out / "checkpoint.pt").is_file()
    if args.resume and not has_checkpoint:
        raise ValueError(f"--resume: expected a checkpoint in {str(out)!r} to continue, found none")
    if has_checkpoint and not args.resume:
        raise ValueError(
            f"--out: {str(out)!r} holds a checkpoint; pass --resume to continue it or choose "
            "another folder"
        )
    out.parent.mkdir(parents=True, exist_ok=True)
    # Train into a staging folder and move a complete checkpoint into place at the end or on
    # SIGINT/SIGTERM (the last one the trainer wrote, at a validation), so ``out`` holds either
    # a complete checkpoint or nothing, and no staging folder outlives the run.
    staging = Path(tempfile.mkdtemp(dir=out.parent, prefix=f".{out.name}-staging-"))
    handlers = {
        sig: signal.signal(sig, _raise_interrupted) for sig in (signal.SIGINT, signal.SIGTERM)
    }
    interrupted: _Interrupted | None = None
    try:
        if args.resume:
            shutil.copytree(out, staging / args.filter)
        try:
            model, val = _train_one(args, setup, train, val, protocol, staging, task_name=source)
        except _Interrupted as error:
            interrupted = error
        # No second signal may cut the move short.
        for sig in handlers:
            signal.signal(sig, signal.SIG_IGN)
        written = staging / args.filter
        if all((written / name).is_file() for name in _COMPLETE):
            out.mkdir(exist_ok=True)
            for item in written.iterdir():
                item.replace(out / item.name)
    finally:
        for sig, handler in handlers.items():
            signal.signal(sig, handler)
        shutil.rmtree(staging, ignore_errors=True)
    if interrupted is not None:
        if (out / "checkpoint.pt").is_file():
            step = json.loads((out / "history.json").read_text()).get("step", [0])
            print(
                f"interrupted by {interrupted}; checkpoint of step {step[-1] if step else 0} in "
                f"{out}; continue with --resume",
                file=sys.stderr,
            )
        else:
            print(
                f"interrupted by {interrupted} before the first checkpoint; nothing written",
                file=sys.stderr,
            )
        return 128 + interrupted.signum
    with_val = model.training_loss(val).item()
    held_out = setup.extra.get("validation")
    which = ""
    if held_out:
        count = len(held_out["sequences"])
        which = (
            f" on {count} sequence{'' if count == 1 else 's'} drawn with seed "
            f"{held_out['seed']} (listed in config.json)"
        )
    calibration = json.loads((out / "config.json").read_text()).get("after_training")
    scale = (
        ""
        if calibration is None
        else f"; covariance scale {calibration['covariance_scale']:.4g} (fitted on "
        f"{calibration['windows']} validation windows of {calibration['window_steps']} steps)"
    )
    print(
        f"trained {args.filter} on {source}; validation loss {with_val:.4f}{which}{scale}; "
        f"checkpoint in {out}"
    )
    return 0


NORMALIZATION_FILE = "normalization.json"
"""Beside a latent filter's checkpoint trained on a dataset: the statistics its data was
normalised with (the model's config holds none), to normalise inputs and denormalise results."""


def _train_one(args, setup: LearnedSetup, train, val, protocol, staging: Path, *, task_name: str):
    """Train ``args.filter`` into ``staging/<filter>``: a learned filter with its preset, or a
    latent one (α-MDF, its ablations, the fusion baselines) with the task's or the data's
    α-MDF CPU preset, on normalised data when the setup has statistics (saved beside it).
    Returns the model and the validation windows as it sees them."""
    if args.filter not in LATENT_FILTERS:
        model = train_learned_filters(
            [args.filter],
            setup,
            train,
            val,
            protocol,
            checkpoint_root=staging,
            resume=args.resume,
        )[args.filter]
        return model, val
    from .comparison import latent_config_for
    from .data import NormalizationStats

    if args.data:
        ensemble = {} if args.ensemble_size is None else {"ensemble_size": args.ensemble_size}
        config = AlphaMDFConfig.cpu(setup.state_dim, setup.modalities, setup.action_dim, **ensemble)
    else:
        config = latent_config_for(get_task(task_name))
        if args.ensemble_size is not None:
            config = config.with_options(ensemble_size=args.ensemble_size)
    if setup.normalization:
        stats = NormalizationStats.from_dict(setup.normalization)
        train, val = stats.normalize_sequences(train), stats.normalize_sequences(val)
        (staging / args.filter).mkdir(parents=True, exist_ok=True)
        write_json_atomic(staging / args.filter / NORMALIZATION_FILE, setup.normalization)
    model = train_latent_filters(
        [args.filter], config, train, val, protocol, checkpoint_root=staging, resume=args.resume
    )[args.filter]
    return model, val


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
    from .apps.broad.benchmark import FILTERS as BROAD_FILTERS
    from .apps.broad.benchmark import markdown_tables, run_broad_benchmark, summarize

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


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line with ``argv`` (default ``sys.argv[1:]``); returns the exit status (2 on bad input)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if _is_broad(argv):
        try:
            return _run_broad(argv)
        except (ValueError, OSError) as error:
            print(f"error: {_one_line(error)}", file=sys.stderr)
            return 2
        except ImportError as error:
            return _missing_extra(error)
    args = build_parser().parse_args(argv)
    try:
        if args.command == "generate":
            from .apps.softrobot import main_generate  # lazy: mujoco only when asked for

            return main_generate(args.rest)
        if args.command == "train":
            return _run_train(args)
        return _run_compare(args)
    except (ValueError, OSError) as error:
        # Expected failures (bad input, unreadable data, unwritable output, a full disk) end in
        # one line naming the path and the cause; an OSError's str() carries both.
        print(f"error: {_one_line(error)}", file=sys.stderr)
        return 2
    except ImportError as error:
        return _missing_extra(error)


def _missing_extra(error: ImportError) -> int:
    """Exit status 2 with one line for a missing optional dependency; re-raise any other
    ImportError (a broken installation or a bug, where the traceback is what helps)."""
    # filterkit._optional's message names the extra that installs the package.
    if not (isinstance(error, ModuleNotFoundError) and "pip install 'filterkit[" in str(error)):
        raise error
    print(f"error: {_one_line(error)}", file=sys.stderr)
    return 2


def _one_line(error: Exception) -> str:
    """The error's message on one line (an HDF5 or OS message may span several)."""
    return " ".join(str(error).split())
