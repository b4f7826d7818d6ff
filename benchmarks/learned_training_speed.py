#!/usr/bin/env python
"""Optimiser steps per second of dEKF, dEnKF, DPF and dPF-M-lrn, in one run, on compare --data's setting.

The question (issue 23): does each particle filter's training step stay within 2x of the dEKF's at
the same batch and window? The setting is the one ``filterkit compare --data FILE --modalities imu``
trains on: a simulated soft arm with the IMU alone (``generate(..., images=False)``: 30-d IMU,
40-d pneumatic actions, 7-d tip pose), the first fold of a 3-fold split, the training split's
normalisation, the protocol's defaults (:class:`~filterkit.protocol.ProtocolConfig`: batch 32,
windows of 20 steps, AdamW, gradient clipping at 10), 100 particles and 32 ensemble members
(the setup's training sizes), float32, and the shared process model frozen ('frozen-process').

Method: every filter is built over one shared process model (untrained weights: a step's
arithmetic does not depend on them; the particle filters compute both sides of every
resampling decision) and trained by the protocol's :class:`~filterkit.training.Trainer`. A
sample is ``--steps-per-sample`` consecutive optimiser steps (window sampling, forward, backward,
clipping, AdamW) through ``Trainer.fit(stop_after=...)``, divided by their number; after
``--warmup`` steps per filter (not timed), the filters are timed round-robin, the order reversed
every other round, so that every ratio's two sides see the same machine load. A ratio is best /
best against the dEKF of the same run (median / median recorded too).

    python benchmarks/learned_training_speed.py                # results JSON + docs/results.md section
    python benchmarks/learned_training_speed.py --profile      # and torch.profiler top operators per filter
    python benchmarks/learned_training_speed.py --previous old.json  # beside an earlier run (e.g. older code)
    python benchmarks/learned_training_speed.py --docs-only    # the section from the saved JSON
"""

from __future__ import annotations

import argparse
import datetime
import json
import statistics
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from _timing import logger, softmax_probe_us, write_json  # noqa: E402
from results_page import replace_section  # noqa: E402
from speed.amdf_profile import profile_ops  # noqa: E402
from speed.machine import training_machine_info  # noqa: E402
from speed.training_report import FILTERS, SECTION, render  # noqa: E402

from filterkit.differentiable import build_learned_filter, make_shared_parts  # noqa: E402
from filterkit.protocol import ProtocolConfig  # noqa: E402
from filterkit.training import Trainer  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results" / "learned_training_speed.json"
DOCS = ROOT / "docs" / "results.md"
SCHEMA = 1

log = logger("training-speed", clock=True)


def simulate(folder: Path, *, trials: int, seed: int) -> Path:
    """An IMU-only soft-arm file of ``trials`` trials of 90 frames in ``folder``."""
    from filterkit.apps.softrobot import generate

    return generate(
        trials, 16, seed, folder / "softrobot_imu.h5", images=False, progress=False
    )  # 16: the image size, unused without images


def compare_setting(path: Path, *, seed: int) -> tuple:
    """``(setup, protocol, training windows)`` of fold 1 of ``compare --data path --modalities
    imu --folds 3``: the very set-up :func:`~filterkit.comparison.compare_dataset` builds
    (its private steps, so that the timed filters are compare's, not a copy of them)."""
    from filterkit.comparison import dataset_splits
    from filterkit.comparison.cross_validation import _dataset_run, _load_for_comparison
    from filterkit.comparison.fold_runs import _make_fold

    dataset, _, layout, embedding, names = _load_for_comparison(path, ["imu"], None, None)
    options = dict(
        ensemble_size=None,
        particles=None,
        protocol=ProtocolConfig(seed=seed),
        seed=seed,
        dtype=torch.float32,
        progress=None,
    )
    run = _dataset_run(dataset, layout, embedding, names, list(FILTERS), options=options)
    splits = dataset_splits(len(run.dataset), 3, seed=seed)
    fold, _ = _make_fold(run, 0, splits[0], len(splits))
    setup = replace(run.setup, normalization=fold.stats.to_dict())
    return setup, fold.protocol, fold.fit.data


def make_trainers(setup, protocol: ProtocolConfig, *, seed: int) -> dict[str, Trainer]:
    """One trainer per filter, over one frozen shared process model, with the protocol's options."""
    from filterkit.protocol.protocol_config import _train_config, own_parts_seed

    torch.manual_seed(seed)
    process, sensors = make_shared_parts(setup)
    process.requires_grad_(False)
    trainers = {}
    for name in FILTERS:
        torch.manual_seed(own_parts_seed(replace(protocol, seed=seed)))
        model = build_learned_filter(name, setup, process_model=process, sensors=sensors)
        # An optimiser-step budget only, large enough never to end a timed call.
        config = replace(
            _train_config(protocol, seconds=None, seed_offset=0), max_steps=10**9, patience=None
        )
        trainers[name] = Trainer(model, config)
    return trainers


def time_rounds(trainers: dict[str, Trainer], train, *, rounds: int, steps: int, warmup: int):
    """Per-step seconds of every trainer, ``rounds`` samples of ``steps`` steps each, interleaved."""
    names = list(trainers)
    for name in names:
        trainers[name].fit(train, stop_after=warmup)
    samples: dict[str, list[float]] = {name: [] for name in names}
    for r in range(rounds):
        for name in names if r % 2 == 0 else names[::-1]:
            start = time.perf_counter()
            trainers[name].fit(train, stop_after=steps)
            samples[name].append((time.perf_counter() - start) / steps)
        log(
            f"round {r + 1}/{rounds}: "
            + ", ".join(f"{n} {1e3 * samples[n][-1]:.0f} ms" for n in names)
        )
    return samples


def summarise(samples: dict[str, list[float]]) -> dict:
    """Best and median per-step seconds, steps per second and the ratios to the dEKF's."""
    best = {name: min(runs) for name, runs in samples.items()}
    median = {name: statistics.median(runs) for name, runs in samples.items()}
    return {
        name: {
            "best_s": best[name],
            "median_s": median[name],
            "steps_per_s": 1.0 / best[name],
            "ratio_best": best[name] / best["dekf"],
            "ratio_median": median[name] / median["dekf"],
            "runs_s": runs,
        }
        for name, runs in samples.items()
    }


def profiles(trainers: dict[str, Trainer], train, *, steps: int) -> dict:
    """torch.profiler's top operators over ``steps`` optimiser steps of every filter."""
    return {
        name: profile_ops(lambda t=trainer: t.fit(train, stop_after=steps), top=8)
        for name, trainer in trainers.items()
    }


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--data", type=Path, help="a soft-arm file (default: simulate one)")
    parser.add_argument("--trials", type=int, default=12, help="simulated trials (default 12)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    parser.add_argument("--rounds", type=int, default=7, help="timed samples per filter (7)")
    parser.add_argument("--steps-per-sample", type=int, default=5, help="optimiser steps (5)")
    parser.add_argument("--warmup", type=int, default=3, help="untimed steps per filter (3)")
    parser.add_argument("--profile", action="store_true", help="record the top operators")
    parser.add_argument("--profile-steps", type=int, default=2, help="steps profiled (2)")
    parser.add_argument("--previous", type=Path, help="an earlier run's JSON to show beside")
    parser.add_argument("--label", default="this code", help="what this run timed (saved)")
    parser.add_argument("--json", type=Path, default=RESULTS)
    parser.add_argument("--docs", type=Path, default=DOCS)
    parser.add_argument("--no-docs", action="store_true", help="write the JSON only")
    parser.add_argument("--docs-only", action="store_true", help="the section from the saved JSON")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.docs_only:
        replace_section(args.docs, SECTION, render(json.loads(args.json.read_text())))
        log(f"wrote the {SECTION} section of {args.docs} from {args.json}")
        return 0
    torch.set_num_threads(args.threads)
    results: dict = {
        "schema": SCHEMA,
        "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "label": args.label,
        "machine": training_machine_info(),
    }
    with tempfile.TemporaryDirectory() as folder:
        path = args.data or simulate(Path(folder), trials=args.trials, seed=args.seed)
        setup, protocol, train = compare_setting(path, seed=args.seed)
    trainers = make_trainers(setup, protocol, seed=args.seed)
    results["config"] = {
        "data": "simulated" if args.data is None else args.data.name,
        "trials": None if args.data is not None else args.trials,
        "seed": args.seed,
        "dtype": "float32",
        "state_dim": setup.state_dim,
        "modalities": setup.modalities,
        "action_dim": setup.action_dim,
        "batch_size": protocol.batch_size,
        "window": protocol.window,
        "lr": protocol.lr,
        "particles": setup.num_particles,
        "ensemble_size": setup.ensemble_size,
        "training_windows": train.batch_size,
        "protocol": protocol.protocol,
        "rounds": args.rounds,
        "steps_per_sample": args.steps_per_sample,
        "warmup_steps": args.warmup,
    }
    samples = time_rounds(
        trainers, train, rounds=args.rounds, steps=args.steps_per_sample, warmup=args.warmup
    )
    results["filters"] = summarise(samples)
    if args.profile:
        results["profile_steps"] = args.profile_steps
        results["profile"] = profiles(trainers, train, steps=args.profile_steps)
    if args.previous is not None:
        previous = json.loads(args.previous.read_text())
        keep = ("label", "filters", "profile", "profile_steps")
        results["previous"] = {key: previous[key] for key in keep if key in previous}
    results["machine"]["contention_probe_us_end"] = softmax_probe_us()
    write_json(args.json, results)
    log(f"wrote {args.json}")
    if not args.no_docs:
        replace_section(args.docs, SECTION, render(results))
        log(f"wrote the {SECTION} section of {args.docs}")
    for name, row in results["filters"].items():
        log(f"{name}: {row['steps_per_s']:.2f} steps/s, {row['ratio_best']:.2f}x dEKF")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
