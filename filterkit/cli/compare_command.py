"""``filterkit demo`` and ``filterkit compare``: the comparison tables (and the demo's gain swap)."""

from __future__ import annotations

import argparse

from ..atomic import check_writable, write_json_atomic
from ..comparison import (
    compare,
    compare_dataset,
    compare_over_wrong_model,
)
from ..plotting import plot_trajectories
from ..protocol import ProtocolConfig
from ..registry import FilterOptions
from ..tasks import get_task
from .options import DEMO_FILTERS, DEMO_GAINS, DEMO_WRONG_LENGTH, progress_printer, protocol_config


def run_compare(args: argparse.Namespace) -> int:
    """``filterkit demo`` or ``compare``: the table of a task (the demo adds the gain swap) or of
    a dataset file's cross-validation, printed and optionally saved as JSON and a plot."""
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
            protocol=protocol_config(args),
            ensemble_size=args.ensemble_size,
            particles=args.particles,
            trial_window=args.trial_window,
            trial_stride=args.trial_stride,
            calibration=args.calibration,
            progress=progress_printer(args),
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
    protocol = protocol_config(args) if args.command == "compare" else None
    extra = (
        {
            "folds": args.folds,
            "protocol": protocol,
            "train_sequences": args.train_sequences,
            "progress": progress_printer(args),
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
