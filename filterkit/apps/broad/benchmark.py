"""The BROAD benchmark: tune/train on training trials, score classical, learned and VQF on test trials.

    python -m filterkit.apps.broad.benchmark --data ../shared/data/broad --rate 50 --out broad_results.json

Protocol: all trials are resampled to ``rate_hz``. The noise parameters of the EKF and the UKF are
tuned by :func:`filterkit.apps.broad.tuning.tune_noise` on the training trials only (mean total RMSE
as objective; the UKF search starts from the EKF's optimum with smaller steps); VQF runs with its
default parameters. The learned filters (``dekf``, ``denkf``, ``weighting``, see
:mod:`filterkit.apps.broad.learned` and :mod:`filterkit.apps.broad.orientation_ensembles`) start from the EKF's tuned
parameters and are trained by :func:`filterkit.apps.broad.training.train_learned_filter` on windows of
the same training trials, each for its budget of optimiser steps
(:data:`~filterkit.apps.broad.training.TRAIN_STEPS`; ``train_seconds`` of wall clock is a cap). Every filter is then run on every trial and scored with
:func:`filterkit.apps.broad.metric.broad_errors` (RMSE over the movement phase, after removing the
heading offset between the IMU's and the motion capture's earth frames). The tables average the
per-trial RMSE values over the *test* trials of each group. The last column scores without removing
the heading offset, as BROAD's own evaluation code does (the published ground truth is already
aligned with magnetic north, so a 9D filter's heading is comparable as is).

Results on BROAD must carry the attribution :data:`ATTRIBUTION` (CC BY 4.0).

This module holds the entry points (:func:`run_broad_benchmark`, :func:`main`); the trials and
rows are in :mod:`.benchmark_rows`, the run of each kind of filter in :mod:`.benchmark_runs`, the
tables (:func:`summarize`, :func:`markdown_tables`) in :mod:`.benchmark_tables`.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Mapping, Sequence

import torch

from ...atomic import atomic_path, check_writable
from .benchmark_rows import _load_trials
from .benchmark_runs import _LearnedOptions, _run_filters
from .benchmark_tables import markdown_tables, summarize
from .imu_models import NoiseParameters
from .reader import ATTRIBUTION
from .training import LEARNED, TRAIN_STEPS
from .tuning import tune_noise
from .vqf_peer import vqf_version

DEFAULT_TRAIN = (3, 9, 11, 16, 25, 31, 34)
"""Training trials (BROAD numbers): one per kind of motion or disturbance present in the data."""
FILTERS = ("ekf", "ukf", *LEARNED, "vqf", "vqf_offline", "gyro")

__all__ = [
    "run_broad_benchmark",
    "summarize",
    "markdown_tables",
    "main",
    "DEFAULT_TRAIN",
    "ATTRIBUTION",
]


def _check_names(filters: Sequence[str], train_steps: Mapping[str, int] | None) -> None:
    """``filters`` must be among :data:`FILTERS` and the keys of ``train_steps`` among the learned."""
    unknown = [f for f in filters if f not in FILTERS]
    if unknown:
        raise ValueError(f"filters: expected names among {FILTERS}, got {unknown}")
    strange = sorted(set(train_steps or {}) - set(LEARNED))
    if strange:
        raise ValueError(f"train_steps: expected names among {LEARNED}, got {strange}")


def run_broad_benchmark(
    path,
    *,
    rate_hz: float = 50.0,
    train_trials: Sequence[int | str] = DEFAULT_TRAIN,
    test_trials: Sequence[int | str] | None = None,
    filters: Sequence[str] = FILTERS,
    params: Mapping[str, NoiseParameters] | None = None,
    tune: bool = True,
    tune_steps: Mapping[str, Sequence[float]] | None = None,
    train_steps: Mapping[str, int] | None = None,
    train_seconds: float = 1800.0,
    ensemble_size: int = 32,
    train_ensemble_size: int = 16,
    seed: int = 0,
    checkpoint_root: str | os.PathLike[str] | None = None,
    verbose: bool = False,
    start_error: float = 3.0,
) -> list[dict]:
    """Tune on ``train_trials``, run ``filters`` on every trial, return one row per (filter, trial).

    Args:
        path: the BROAD data directory.
        rate_hz: the rate every trial is resampled to.
        train_trials / test_trials: BROAD numbers or names; test defaults to every other trial.
        filters: among ``"ekf"``, ``"ukf"``, ``"dekf"``, ``"denkf"``, ``"weighting"``, ``"vqf"``
            (online), ``"vqf_offline"``, ``"gyro"``.
        params: given noise parameters per filter (skips tuning that filter); the learned
            filters start from ``params["ekf"]`` (tuned first when the EKF is not listed).
        tune: tune the EKF/UKF (else defaults or ``params``).
        tune_steps: log-step schedules per filter for :func:`tune_noise`.
        train_steps: optimiser steps of each learned filter, {name: steps} (default and missing
            names: :data:`~filterkit.apps.broad.training.TRAIN_STEPS`).
        train_seconds: wall-clock cap of each learned filter's training (the record says when it
            stopped a run before its steps).
        ensemble_size: members of the dEnKF and the per-axis weighting filter at evaluation.
        train_ensemble_size: their members while training (a step's cost grows with it). The
            ensemble filters start from the trained dEKF's learned R when the dEKF runs first.
        seed: seed of the learned filters' initialisation, training windows and ensemble noise.
        checkpoint_root: a folder (e.g. ``models/broad``) for the learned filters' checkpoints,
            one sub-folder per filter; None writes none.
        start_error: the learned filters' ``start_error`` (training windows start off the truth by
            that many initial standard deviations; see :class:`~filterkit.apps.broad.learned.LearnedOrientationFilter`).

    Rows: ``filter, trial, groups, split ("train"/"test"), rate_hz, total, heading, inclination``
    (RMSE, degrees), ``heading_offset`` (deg), ``scored_samples``, ``seconds`` (run time) and, in
    the first row of each tuned filter, ``params`` and ``tuning`` (the search history), of
    each learned filter ``training`` (seed, configuration, seconds, losses).
    """
    _check_names(filters, train_steps)
    learned = [f for f in filters if f in LEARNED]
    tuned_classical = tune and any(f in ("ekf", "ukf") for f in filters)
    data = _load_trials(
        path, rate_hz, train_trials, test_trials, needs_training=bool(tuned_classical or learned)
    )
    chosen: dict[str, NoiseParameters] = dict(params or {})
    schedules = {"ekf": (0.5, 0.25, 0.125), "ukf": (0.25, 0.125)}
    schedules.update({k: tuple(v) for k, v in (tune_steps or {}).items()})
    if learned and "ekf" not in chosen and tune and "ekf" not in filters:
        chosen["ekf"], _ = tune_noise(
            "ekf", data.train_sequences, steps=schedules["ekf"], rounds_per_step=2, verbose=verbose
        )
    options = _LearnedOptions(
        train_steps={**TRAIN_STEPS, **dict(train_steps or {})},
        train_seconds=train_seconds,
        ensemble_size=ensemble_size,
        train_ensemble_size=train_ensemble_size,
        seed=seed,
        checkpoint_root=checkpoint_root,
        verbose=verbose,
        start_error=start_error,
    )
    return _run_filters(
        filters, data, chosen, schedules, options, tune=tune, rate_hz=rate_hz, verbose=verbose
    )


def main(argv: Sequence[str] | None = None) -> int:
    """Command line: tune, run and score the filters, print the tables, write the JSON results.

    Args:
        argv: command-line arguments (default: ``sys.argv[1:]``); see ``--help`` for ``--data``,
            ``--rate``, ``--train``, ``--test``, ``--filters``, ``--params``, ``--no-tune``,
            ``--out`` and ``--quiet``.

    Returns:
        The exit status, 0.
    """
    parser = argparse.ArgumentParser(
        description="Classical filters and VQF on the BROAD benchmark."
    )
    parser.add_argument(
        "--data", default="../shared/data/broad", help="BROAD data directory (default: %(default)s)"
    )
    parser.add_argument(
        "--rate", type=float, default=50.0, help="resampling rate in Hz (default: %(default)s)"
    )
    parser.add_argument(
        "--train",
        default=",".join(map(str, DEFAULT_TRAIN)),
        help="training trial numbers, comma separated",
    )
    parser.add_argument("--test", default=None, help="test trial numbers (default: all others)")
    parser.add_argument(
        "--filters", default=",".join(FILTERS), help="filters to run (default: %(default)s)"
    )
    parser.add_argument(
        "--params", default=None, help="JSON file from an earlier run: reuse its tuned parameters"
    )
    parser.add_argument("--no-tune", action="store_true", help="use default noise parameters")
    parser.add_argument(
        "--out", default="broad_results.json", help="JSON output (default: %(default)s)"
    )
    parser.add_argument("--quiet", action="store_true")
    args = parser.parse_args(argv)

    def numbers(text):
        return (
            None
            if text is None
            else [
                int(x) if x.strip().isdigit() else x.strip() for x in text.split(",") if x.strip()
            ]
        )

    check_writable("--out", args.out)  # before the trials are read and filtered
    params = None
    if args.params:
        with open(args.params) as handle:
            saved = json.load(handle)
        params = {k: NoiseParameters(**v) for k, v in saved.get("params", {}).items()}
    started = time.perf_counter()
    rows = run_broad_benchmark(
        args.data,
        rate_hz=args.rate,
        train_trials=numbers(args.train),
        test_trials=numbers(args.test),
        filters=[f.strip() for f in args.filters.split(",") if f.strip()],
        params=params,
        tune=not args.no_tune,
        verbose=not args.quiet,
    )
    tables = markdown_tables(rows, split="test")
    print(tables)
    if any(r["split"] == "train" for r in rows):
        print("\n(training trials, for reference)\n")
        print(markdown_tables(rows, split="train").split("\n\nPer trial")[0])
    tuned = {r["filter"]: r["params"] for r in rows if "params" in r}
    payload = {
        "attribution": ATTRIBUTION,
        "rate_hz": args.rate,
        "train_trials": numbers(args.train),
        "vqf_version": vqf_version(),
        "torch_version": torch.__version__,
        "seconds": time.perf_counter() - started,
        "params": tuned,
        "summary": summarize(rows, split="test"),
        "summary_train": summarize(rows, split="train"),
        "rows": rows,
    }
    with atomic_path(args.out) as temporary, open(temporary, "w") as handle:
        json.dump(
            payload,
            handle,
            indent=1,
            default=lambda x: x.tolist() if hasattr(x, "tolist") else str(x),
        )
    if not args.quiet:
        print(f"\nwrote {args.out} ({payload['seconds']:.0f} s)", file=sys.stderr)
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
