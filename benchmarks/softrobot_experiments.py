#!/usr/bin/env python
"""The paper's soft-robot experiments on the simulated arm, one subcommand each (or ``all``).

    python benchmarks/softrobot_experiments.py all             # CPU defaults: about 45 min on one core
    python benchmarks/softrobot_experiments.py table1-imu      # one experiment (trains what it needs)
    python benchmarks/softrobot_experiments.py all --preset paper   # 10 folds, 224x224, ResNet-18, 10x budgets
    python benchmarks/softrobot_experiments.py all --docs-only      # re-render docs/results.md from the JSON
    python benchmarks/softrobot_experiments.py table1-imu --data my_arm.h5 --results-dir out --no-docs

Experiments: ``references`` (errors without a filter, for scale), ``table1-imu`` (dEKF, DPF, dPF-M-lrn, dEnKF, α-MDF on the IMU), ``table1-all``
(feature / unimodal / crossmodal fusion and α-MDF on RGB + depth + IMU), ``table2-subsets``
(α-MDF tested on each of the 7 modality subsets), ``mask-ablation`` (α-MDF without M~),
``concept-drift`` (EE error against the background blend; docs/img/softrobot_concept_drift.png)
and ``wallclock`` (time per step of every trained filter). Each writes
``benchmarks/results/softrobot_<name>.json`` (seed, options, fold splits, training seconds) and
its section of ``docs/results.md``. Experiments run in one process share the trained models.

Budgets are optimiser steps per model and fold (``--learned-steps`` ...), so that a seeded run
repeats; ``--*-seconds`` add wall-clock caps. ``--data FILE`` runs the experiments on a dataset
file in filterkit's format (``docs/data-format.md``) instead of the simulated arm, with the
modalities it holds (or ``--modalities``) and scores by the state layout it declares;
``concept-drift`` needs the simulated arm.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from _timing import interleaved  # noqa: E402
from results_page import replace_section  # noqa: E402

from filterkit.apps.softrobot.experiments import (  # noqa: E402
    EXPERIMENTS,
    SECTIONS,
    ExperimentConfig,
    ExperimentSession,
    markdown,
    plot_concept_drift,
    run_experiment,
)
from filterkit.atomic import write_json_atomic  # noqa: E402

COMMAND = "python benchmarks/softrobot_experiments.py"
OPTIONS = {  # flag -> (ExperimentConfig field, type)
    "--folds": ("folds", int),
    "--seed": ("seed", int),
    "--trials": ("trials", int),
    "--size": ("size", int),
    "--steps": ("steps_per_trial", int),
    "--data": ("data", str),
    "--trial-window": ("trial_window", int),
    "--trial-stride": ("trial_stride", int),
    "--pretrain-steps": ("pretrain_steps", int),
    "--learned-steps": ("learned_steps", int),
    "--latent-imu-steps": ("latent_imu_steps", int),
    "--latent-steps": ("latent_steps", int),
    "--pretrain-seconds": ("pretrain_seconds", float),
    "--learned-seconds": ("learned_seconds", float),
    "--latent-imu-seconds": ("latent_imu_seconds", float),
    "--latent-seconds": ("latent_seconds", float),
    "--batch-size": ("batch_size", int),
    "--timing-steps": ("timing_steps", int),
    "--timing-seconds": ("timing_seconds", float),
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog=COMMAND, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("experiment", choices=[*EXPERIMENTS, "all"])
    for flag, (name, kind) in OPTIONS.items():
        parser.add_argument(
            flag, dest=name, type=kind, default=None, help=f"ExperimentConfig.{name}"
        )
    parser.add_argument(
        "--modalities",
        default=None,
        help="comma-separated modalities to use (default: all in the data), e.g. imu",
    )
    parser.add_argument(
        "--blends", default=None, help="comma-separated background blends, e.g. 0,0.5,1"
    )
    parser.add_argument(
        "--preset",
        choices=("cpu", "paper"),
        default="cpu",
        help="'paper': ExperimentConfig.paper()",
    )
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    parser.add_argument(
        "--cache-dir", default=None, help="dataset cache (default ~/.cache/filterkit/softrobot)"
    )
    parser.add_argument("--results-dir", type=Path, default=ROOT / "benchmarks" / "results")
    parser.add_argument(
        "--docs",
        type=Path,
        default=ROOT / "docs" / "results.md",
        help="the page the sections go to",
    )
    parser.add_argument("--no-docs", action="store_true", help="write the JSON only")
    parser.add_argument(
        "--docs-only",
        action="store_true",
        help="re-render the sections from the saved JSON, run nothing",
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bars")
    parser.add_argument(
        "--match-innovations",
        action="store_true",
        help="ExperimentConfig.match_innovations: the differentiable filters' covariances also "
        "matched to their innovations",
    )
    return parser


def config_from(args: argparse.Namespace) -> ExperimentConfig:
    """The ExperimentConfig of the preset with the given flags on top (checked by ExperimentConfig)."""
    changes = {
        name: getattr(args, name) for name, _ in OPTIONS.values() if getattr(args, name) is not None
    }
    if args.match_innovations:
        changes["match_innovations"] = True
    if args.modalities is not None:
        changes["modalities"] = tuple(m for m in args.modalities.split(",") if m)
    if args.blends is not None:
        try:
            changes["blends"] = tuple(float(b) for b in args.blends.split(","))
        except ValueError:
            raise ValueError(
                f"--blends: expected comma-separated numbers in [0, 1], got {args.blends!r}"
            ) from None
    return (
        ExperimentConfig.paper(**changes) if args.preset == "paper" else ExperimentConfig(**changes)
    )


def write_section(name: str, payload: dict, docs: Path) -> str:
    """Render experiment ``name``'s section (and the concept-drift plot beside ``docs``) and put it into ``docs``."""
    plot = None
    if name == "concept-drift":
        image = docs.parent / "img" / "softrobot_concept_drift.png"
        plot_concept_drift(payload, image)
        plot = os.path.relpath(image, docs.parent)
    text = markdown(name, payload, command=payload["command"], plot=plot)
    replace_section(docs, SECTIONS[name], text)
    return text


def log(message: str) -> None:
    print(f"[softrobot] {time.strftime('%H:%M:%S')} {message}", file=sys.stderr, flush=True)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    args = build_parser().parse_args(argv)
    if args.threads < 1:
        print(f"--threads: expected a positive integer, got {args.threads}", file=sys.stderr)
        return 2
    try:
        config = config_from(args)
    except ValueError as error:
        print(f"{COMMAND}: {error}", file=sys.stderr)
        return 2
    torch.set_num_threads(args.threads)
    names = list(EXPERIMENTS) if args.experiment == "all" else [args.experiment]
    if config.data is not None and args.experiment == "all":
        # The background blends re-render the simulated arm; a file has none.
        names.remove("concept-drift")
    if args.docs_only:
        for name in names:
            saved = args.results_dir / f"softrobot_{name.replace('-', '_')}.json"
            if saved.exists():
                write_section(name, json.loads(saved.read_text()), args.docs)
        return 0
    command = " ".join([COMMAND, *argv])
    start = time.perf_counter()
    try:
        session = ExperimentSession(
            config, cache_dir=args.cache_dir, progress=not args.quiet, log=log
        )
    except (ValueError, OSError) as error:  # a bad --data file or --modalities: one line
        print(f"{COMMAND}: {error}", file=sys.stderr)
        return 2

    log(f"dataset {session.path} ({len(session.dataset)} trials), {config.folds} folds")

    def timer(calls, steps):
        return interleaved(
            calls, steps, max_rounds=50, min_rounds=3, budget_s=config.timing_seconds
        )

    for name in names:
        begin = time.perf_counter()
        payload = run_experiment(name, session, timer=timer)
        payload["seconds"] = time.perf_counter() - begin
        payload["command"] = command
        payload["torch"] = torch.__version__
        write_json_atomic(args.results_dir / f"softrobot_{name.replace('-', '_')}.json", payload)
        if args.no_docs:
            print(json.dumps(payload["rows"], indent=1), flush=True)
        else:
            print(write_section(name, payload, args.docs), flush=True)
        log(
            f"{name} done in {payload['seconds']:.0f} s (total {time.perf_counter() - start:.0f} s)"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
