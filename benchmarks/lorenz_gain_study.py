#!/usr/bin/env python
"""Where KalmanNet's extra error on the rotated Lorenz benchmark comes from: its gain's
systematic part or its step-to-step noise (issue 24, the -10 dB target).

For each seed: KalmanNet is trained as in ``lorenz_kalmannet.py`` (the same data, splits,
initialisation, protocol and budget) and run on the test sequences beside the mismatched EKF
(H = I, exact Jacobian, the benchmark's ``ekf`` row). Both filters' gains K_t [B, T, 3, 3] are
kept, and each filter is replayed over the same mismatched model with a gain sequence given in
advance, ``x_t = f(x_{t-1}) + K_t (y_t - h(f(x_{t-1})))``:

* ``own``: its own gains (a check: the filter's own estimates, to round-off);
* ``test mean``: at every step the mean of its gains over the test sequences (what is common to
  all sequences at that step; the rest is what the gain does with each sequence's data);
* ``moving average 5``: each sequence's gains averaged over its last 5 steps (causal).

A gain whose extra error is noise loses it when averaged; one whose systematic part is wrong
keeps it. The EKF's replays are the control: how much averaging costs a gain that tracks the
state. Also reported: the gains' step-to-step change ``||K_t - K_{t-1}|| / ||K_t||`` (Frobenius,
steps 10.., median over sequences and steps) and the distance of KalmanNet's test-mean gain from
the EKF's. MSE in dB over the test sequences; every difference is paired over them (± its
standard error, ``lorenz_tables.paired_se_db``). Averaging over the test sequences reads the
test set: it is a decomposition of the error, not a filter.

    python benchmarks/lorenz_gain_study.py --level -10 --seeds 0,1 --train-steps 1000 \\
        --out benchmarks/results/lorenz_gain_study.json
    python benchmarks/lorenz_gain_study.py --table benchmarks/results/lorenz_gain_study.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch
from lorenz_arguments import TRAIN_BATCH
from lorenz_kalmannet import _config, learned_filter
from lorenz_scores import scores
from lorenz_tables import paired_se_db
from lorenz_variants import LINEAR
from torch import Tensor

from filterkit.atomic import write_json_atomic
from filterkit.differentiable import LEARNED_PRESETS
from filterkit.protocol import training_record
from filterkit.registry import make_filter
from filterkit.tasks import lorenz, lorenz_splits
from filterkit.training import Trainer

SENSOR = "y"
SETTLED = 10
"""First step of the gain statistics: the filters' start-up transient left out."""
AVERAGE_STEPS = 5


def replay(process, sensor, observations: Tensor, gains: Tensor, start: Tensor) -> Tensor:
    """Means [B, T, 3] of the filter that applies ``gains`` [B or 1, T, 3, 3] over ``process``
    and ``sensor`` from the known start ``start`` [3] (predicted before the first update)."""
    batch, steps, _ = observations.shape
    state = start.expand(batch, -1)
    means = []
    for t in range(steps):
        prior = process(state)
        innovation = sensor.innovation(observations[:, t], sensor(prior))
        state = prior + (gains[:, t] @ innovation.unsqueeze(-1)).squeeze(-1)
        means.append(state)
    return torch.stack(means, 1)


def moving_average(gains: Tensor, steps: int) -> Tensor:
    """Each sequence's gains [B, T, ...] averaged over its last ``steps`` steps (fewer at the
    start): causal, what a filter could have used."""
    total = torch.cumsum(gains, 1)
    shifted = torch.nn.functional.pad(total, (0, 0, 0, 0, steps, 0))[:, : gains.shape[1]]
    count = torch.arange(1, gains.shape[1] + 1, dtype=gains.dtype).clamp_max(steps)
    return (total - shifted) / count[:, None, None]


def step_change(gains: Tensor) -> float:
    """Median over sequences and steps SETTLED.. of ``||K_t - K_{t-1}|| / ||K_t||``."""
    later = gains[:, SETTLED:]
    change = (later - gains[:, SETTLED - 1 : -1]).flatten(2).norm(dim=-1)
    return float((change / later.flatten(2).norm(dim=-1)).median())


def _filter_run(flt, test, initial) -> tuple[Tensor, Tensor]:
    with torch.no_grad():
        out = flt(test.observations, initial=initial, generator=torch.Generator().manual_seed(0))
    return out.means, out.diagnostics[f"gain/{SENSOR}"]


def study(level: float, seed: int, steps: int) -> dict:
    """One seed: both filters' replays, their scores and the gain statistics."""
    task = lorenz(inverse_r2_db=level, **LINEAR.truth)
    splits = lorenz_splits(task, seed=seed)
    test = splits.test
    kind, options, _ = LINEAR.classical["ekf"]
    wrong = lorenz(inverse_r2_db=level, **options)
    model = learned_filter("kalmannet", level, seed)
    warmup = LEARNED_PRESETS["kalmannet"].warmup_steps
    trainer = Trainer(model, _config(steps, seed, warmup_steps=warmup))
    trainer.fit(splits.train, splits.validation)
    model.eval()
    runs = {
        "kalmannet": _filter_run(model, test, task.initial),
        "ekf": _filter_run(make_filter(kind, wrong), test, task.initial),
    }
    process, sensor = wrong.process_model, wrong.sensors[SENSOR]
    origin = task.initial.mean[0]
    observations = test.observations[SENSOR]
    rows: dict[str, dict] = {}
    for name, (means, gains) in runs.items():
        variants = {
            "own": gains,
            "test mean": gains.mean(0, keepdim=True),
            f"moving average {AVERAGE_STEPS}": moving_average(gains, AVERAGE_STEPS),
        }
        with torch.no_grad():
            replays = {
                label: replay(process, sensor, observations, k, origin)
                for label, k in variants.items()
            }
        own_error = float((replays["own"] - means).abs().max())
        scored = {label: scores(m, None, test.states, "") for label, m in replays.items()}
        rows[name] = {
            "filter": scores(means, None, test.states, ""),
            "replay_own_max_abs_difference": own_error,
            "replays": scored,
            "step_change_median": step_change(gains),
        }
    ekf_mean = runs["ekf"][1].mean(0)[SETTLED:]
    net_mean = runs["kalmannet"][1].mean(0)[SETTLED:]
    return {
        "level_db": level,
        "seed": seed,
        "train_steps": steps,
        "batch_size": TRAIN_BATCH,
        "training": {**training_record(trainer), "warmup_steps": warmup},
        "rows": rows,
        "test_mean_gain_distance": float(
            (net_mean - ekf_mean).flatten(1).norm(dim=-1).mean()
            / ekf_mean.flatten(1).norm(dim=-1).mean()
        ),
        "paired_db": _paired(rows),
    }


def _paired(rows: dict) -> dict:
    """Differences in dB (± paired s.e.): every run against the mismatched EKF's own, and each
    KalmanNet replay against the EKF's replay of the same kind."""
    reference = rows["ekf"]["filter"]
    out = {}
    for name, row in rows.items():
        for label, scored in {"filter": row["filter"], **row["replays"]}.items():
            if name == "ekf" and label == "filter":
                continue
            out[f"{name} {label} - ekf"] = _difference(scored, reference)
    for label, scored in rows["kalmannet"]["replays"].items():
        out[f"kalmannet {label} - ekf {label}"] = _difference(scored, rows["ekf"]["replays"][label])
    return out


def _difference(first: dict, second: dict) -> dict:
    return {
        "difference": first["mse_db"] - second["mse_db"],
        "se": paired_se_db(first, second),
    }


def report(record: dict) -> None:
    """Print every seed's paired differences and gain statistics."""
    for seed, result in record["runs"].items():
        for key, value in _paired(result["rows"]).items():
            se = "" if value["se"] is None else f" ± {value['se']:.2f}"
            print(f"seed {seed}: {key}: {value['difference']:+.2f}{se} dB")
        print(
            f"seed {seed}: step-to-step change of the gain, KalmanNet "
            f"{result['rows']['kalmannet']['step_change_median']:.3f}, EKF "
            f"{result['rows']['ekf']['step_change_median']:.3f}; KalmanNet's test-mean gain "
            f"{result['test_mean_gain_distance']:.1%} from the EKF's",
            flush=True,
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--level", type=float, default=-10.0, help="1/r^2 in dB")
    parser.add_argument("--seeds", default="0")
    parser.add_argument("--train-steps", type=int, default=1000)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--out", type=Path)
    parser.add_argument(
        "--table", type=Path, help="print a saved results file's figures, run nothing"
    )
    args = parser.parse_args()
    if args.table is not None:
        report(json.loads(args.table.read_text()))
        return
    if args.out is None:
        parser.error("--out: expected for a run (or --table FILE)")
    if not args.out.parent.is_dir():
        parser.error(f"--out: folder {str(args.out.parent)!r} does not exist")
    if args.train_steps < 1:
        parser.error(f"--train-steps: expected at least 1, got {args.train_steps}")
    torch.set_num_threads(args.threads)
    seeds = [int(s) for s in args.seeds.split(",") if s]
    record = {
        "issue": 24,
        "command": "python benchmarks/lorenz_gain_study.py "
        f"--level {args.level:g} --seeds {args.seeds} --train-steps {args.train_steps} "
        f"--out {args.out.name}",
        "runs": {},
    }
    for seed in seeds:
        record["runs"][str(seed)] = study(args.level, seed, args.train_steps)
        write_json_atomic(args.out, record)  # every finished seed is kept
    report(record)


if __name__ == "__main__":
    main()
