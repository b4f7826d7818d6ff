"""Would a covariance floor remove the collapsed steps a fitted scale leaves? (issue 23, item 2)

Runs ``compare_dataset`` (dEKF, DPF, dPF-M-lrn, dEnKF; IMU; 3 folds; the default 'windows'
calibration) and re-runs every trained filter, in normalised units, on its fold's validation
windows and test trials with its scale set to 1. On the validation windows it fits, by maximum
likelihood, both ``s`` and ``lam`` of ``s P + lam I`` (``P`` the filter's covariance, ``I`` in
normalised units; Nelder-Mead on their logarithms from three starting floors) and reports the
test trials' mean NEES and collapsed steps (NEES beyond the chi-square quantile 1 - 1e-6) with
the fitted scale alone (the library's) and with the fitted scale and floor. NEES is invariant
under the per-column normalisation, so the scale-only counts are the comparison's own.

    python benchmarks/calibration_floor_study.py --data arm.h5 --seed 0 --out arm_s0.json
    python benchmarks/calibration_floor_study.py --data robot.h5 --trial-window 90 --seed 0 ...

The trained filters are read by wrapping the comparison's training function (this study needs
the models, which ``compare_dataset`` does not return).
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import numpy as np
import torch
from scipy.optimize import minimize
from scipy.stats import chi2

from filterkit.atomic import write_json_atomic
from filterkit.comparison import compare_dataset, fold_runs
from filterkit.protocol import ProtocolConfig, evaluation_view

FILTERS = ["dekf", "dpf", "dpf-m-lrn", "denkf"]


def captured_training(kind: str = "learned") -> list:
    """Wrap the fold runner so that every fold's trained filters of ``kind`` ('learned' or
    'latent') are kept with the fold: ``[(fold, {name: model})]``, filled as the folds run."""
    captured, current = [], {}
    rows_name, train_name = f"_{kind}_rows", f"train_{kind}_filters"
    rows, train = getattr(fold_runs, rows_name), getattr(fold_runs, train_name)

    def fold_rows(run, fold, records, **options):
        current["fold"] = fold
        return rows(run, fold, records, **options)

    def train_and_keep(*args, **options):
        models = train(*args, **options)
        captured.append((current["fold"], models))
        return models

    setattr(fold_runs, rows_name, fold_rows)
    setattr(fold_runs, train_name, train_and_keep)
    return captured


def trained_folds(
    args,
    filters: list[str],
    *,
    particles: int | None = None,
    calibration: str = "windows",
    kind: str = "learned",
):
    """The issue's comparison (IMU, 3 folds, ``calibration``) of ``filters`` on ``args.data``
    with ``args.seed`` and ``args.train_steps``, on one thread: the comparison and every
    training's filters of ``kind`` ('learned' or 'latent') with its fold,
    ``[(fold, {name: model})]`` (two per fold under 'refit': the held-out twin's, then the
    scored run's)."""
    torch.set_num_threads(1)
    captured = captured_training(kind)
    comparison = compare_dataset(
        args.data,
        filters,
        modalities=["imu"],
        folds=3,
        seed=args.seed,
        protocol=ProtocolConfig(train_steps=args.train_steps, seed=args.seed),
        particles=particles,
        trial_window=args.trial_window,
        calibration=calibration,
    )
    return comparison, captured


def run_record(script: str, args, filters: list[str], comparison, start: float, records) -> dict:
    """A study run as saved: its command, seed, budget (optimiser steps and training seconds per
    fold and filter), wall seconds and the per-fold ``records``."""
    training = comparison.details["training_per_fold"]
    options = " ".join(
        f"--{k.replace('_', '-')} {v}" for k, v in vars(args).items() if v is not None
    )
    return {
        "command": f"python benchmarks/{script} {options}",
        "seed": args.seed,
        "train_steps": args.train_steps,
        "optimiser_steps_per_fold": [{n: r[n]["steps"] for n in filters} for r in training],
        "training_seconds_per_fold": [{n: r[n]["seconds"] for n in filters} for r in training],
        "wall_seconds": round(time.perf_counter() - start, 1),
        "records": records,
    }


def _eigen_parts(model, data, valid, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """The covariances' eigenvalues [N, D] and the squared errors along their eigenvectors on the
    ``valid`` [B, T - 1] filtered steps of ``data`` (normalised units, scale 1)."""
    model.eval()
    with torch.no_grad():
        result, truth = model._run_window_normalized(
            data, generator=torch.Generator().manual_seed(seed)
        )
    error = (truth - result.means).double()[valid]
    values, vectors = torch.linalg.eigh(result.covariances.double()[valid])
    along = (vectors.transpose(-1, -2) @ error.unsqueeze(-1)).squeeze(-1).square()
    return values.clamp_min(0.0).numpy(), along.numpy()


def _fit_scale_and_floor(values: np.ndarray, along: np.ndarray) -> tuple[float, float]:
    def nll(x):
        variance = math.exp(x[0]) * values + math.exp(x[1])
        return float((np.log(variance) + along / variance).sum())

    scale = float((along / np.maximum(values, 1e-300)).sum(-1).mean() / values.shape[-1])
    options = dict(xatol=1e-6, fatol=1e-8, maxiter=4000)
    best = min(
        (
            minimize(nll, [math.log(scale), math.log(floor)], method="Nelder-Mead", options=options)
            for floor in (1e-6, 1e-4, 1e-2)
        ),
        key=lambda fit: fit.fun,
    )
    return math.exp(best.x[0]), math.exp(best.x[1])


def _nees(values, along, scale: float, floor: float) -> dict:
    nees = (along / (scale * values + floor)).sum(-1)
    threshold = chi2.isf(1e-6, values.shape[-1])
    return {
        "mean": float(nees.mean()),
        "collapsed": int((nees > threshold).sum()),
        "steps": nees.size,
    }


def study_arguments(description: str, *, particles: bool = True) -> argparse.Namespace:
    """The study scripts' command line: ``--data``, ``--trial-window``, ``--seed``,
    ``--train-steps``, ``--particles`` (where the study has particle filters) and ``--out``,
    whose folder is checked before any training."""
    parser = argparse.ArgumentParser(description=description)
    parser.add_argument("--data", required=True)
    parser.add_argument("--trial-window", type=int, default=None)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--train-steps", type=int, default=300)
    if particles:
        parser.add_argument("--particles", type=int, default=1000)
    parser.add_argument("--out", required=True, type=Path)
    args = parser.parse_args()
    if not args.out.parent.is_dir():
        parser.error(f"--out: folder {args.out.parent} does not exist")
    return args


def main() -> None:
    args = study_arguments(__doc__.splitlines()[0])
    start = time.perf_counter()
    table, captured = trained_folds(args, FILTERS, particles=args.particles)
    records = []
    for fold, models in captured:
        for name, model in models.items():
            model = evaluation_view(model, fold.protocol)
            scale = float(model.covariance_scale)
            model.covariance_scale.fill_(1.0)
            # The validation windows as the calibration saw them (every step) and the padded
            # test trials' own steps.
            every = torch.ones(fold.val.data.batch_size, fold.val.data.steps - 1, dtype=torch.bool)
            val = _eigen_parts(model, fold.val.data, every, fold.protocol.seed + 2000)
            test = _eigen_parts(
                model, fold.test.data, fold.test.valid[:, 1:], args.seed + fold.index
            )
            fitted_scale, floor = _fit_scale_and_floor(*val)
            model.covariance_scale.fill_(scale)
            records.append(
                {
                    "fold": fold.index,
                    "filter": name,
                    "scale": scale,
                    "scale_with_floor": fitted_scale,
                    "floor": floor,
                    "validation": {
                        "scale": _nees(*val, scale, 0.0),
                        "scale_and_floor": _nees(*val, fitted_scale, floor),
                    },
                    "test": {
                        "scale": _nees(*test, scale, 0.0),
                        "scale_and_floor": _nees(*test, fitted_scale, floor),
                    },
                }
            )
            print(json.dumps(records[-1]), flush=True)
    write_json_atomic(
        args.out, run_record("calibration_floor_study.py", args, FILTERS, table, start, records)
    )


if __name__ == "__main__":
    main()
