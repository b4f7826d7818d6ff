"""The batched RTS smoother against filterpy's and pykalman's looped smoothers, in one run.

Usage: ``python benchmarks/smoother_speed.py [--batch 1024] [--steps 200] [--subset 32] [--repeats 3]``

The data are ``get_task('cv')`` sequences (4-d nearly-constant velocity, position measured), float64.
Rows:

* filterkit ``smooth`` after the shared-covariance Kalman filter (the batch-of-one covariance
  recursion), and over per-sequence covariances (the same numbers, every sequence's covariance
  smoothed on its own: what a nonlinear or per-sequence-masked filter gives);
* filterpy ``rts_smoother`` on the same filtered moments, one sequence after the other;
* pykalman ``KalmanFilter.smooth`` (filter and smoother together, it has no smoother-only call)
  against filterkit's filter plus smoother.

Looped peers run on ``--subset`` sequences and are scaled linearly to the batch. Prints a markdown
table and writes ``benchmarks/results/smoother_speed.json``.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import numpy as np
import torch
from filterpy.kalman import rts_smoother
from pykalman import KalmanFilter as PyKalmanFilter

from filterkit import Filter, KalmanUpdate
from filterkit.result import FilterResult
from filterkit.smoothing import smooth
from filterkit.tasks import get_task

RESULTS = Path(__file__).parent / "results" / "smoother_speed.json"


def best_of(fn, repeats: int) -> float:
    """Best wall-clock seconds of ``repeats`` calls (after one warm-up call)."""
    fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return min(times)


def main() -> None:
    """Run the comparison and print/write the table."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=1024)
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--subset", type=int, default=32)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    task = get_task("cv")
    data = task.sample(args.batch, args.steps, seed=0)
    kf = Filter(task.process_model, task.sensors, update=KalmanUpdate())
    with torch.no_grad():
        result = kf(data.observations, initial=task.initial)
        per_sequence = FilterResult(
            result.means, result.covariances.contiguous(), result.step_time_s
        )
        ours_shared = smooth(kf, result)
        ours_general = smooth(kf, per_sequence)

    def run_filter_and_smoother():
        with torch.no_grad():
            return smooth(kf, kf(data.observations, initial=task.initial))

    A, Q = task.process_model.A.numpy(), task.process_model.Q.numpy()
    sensor = task.sensors["position"]
    H, R = sensor.H.numpy(), sensor.R.numpy()
    means, covs = result.means.numpy(), result.covariances.contiguous().numpy()
    Fs, Qs = np.array([A] * args.steps), np.array([Q] * args.steps)
    subset = min(args.subset, args.batch)

    def filterpy_loop():
        return [rts_smoother(means[b], covs[b], Fs, Qs)[0] for b in range(subset)]

    # pykalman's initial state is x_0: the prediction of filterkit's prior on x_{-1}.
    m_prior = A @ task.initial.mean.reshape(-1).numpy()
    P_prior = A @ task.initial.covariance.reshape(4, 4).numpy() @ A.T + Q
    pk = PyKalmanFilter(
        transition_matrices=A,
        observation_matrices=H,
        transition_covariance=Q,
        observation_covariance=R,
        initial_state_mean=m_prior,
        initial_state_covariance=P_prior,
    )
    obs = next(iter(data.observations.values())).numpy()

    def pykalman_loop():
        return [pk.smooth(obs[b])[0] for b in range(subset)]

    scale = args.batch / subset
    rows = {
        "filterkit smooth (shared covariance)": best_of(lambda: smooth(kf, result), args.repeats),
        "filterkit smooth (per-sequence covariances)": best_of(
            lambda: smooth(kf, per_sequence), args.repeats
        ),
        "filterpy rts_smoother, looped": best_of(filterpy_loop, args.repeats) * scale,
        "filterkit filter + smooth (shared covariance)": best_of(
            run_filter_and_smoother, args.repeats
        ),
        "pykalman smooth (filter + smoother), looped": best_of(pykalman_loop, args.repeats) * scale,
    }
    reference = np.stack(filterpy_loop())
    pk_means = np.stack(pykalman_loop())
    diffs = {
        "filterkit smooth (shared covariance)": ours_shared.means[:subset].numpy(),
        "filterkit smooth (per-sequence covariances)": ours_general.means[:subset].numpy(),
        "pykalman smooth (filter + smoother), looped": pk_means,
    }
    scale_ref = np.abs(reference).max()
    print(
        f"B = {args.batch}, T = {args.steps}, float64, {args.threads} thread(s); "
        f"looped peers timed on {subset} sequences and scaled to B"
    )
    print("| smoother | whole batch (ms) | µs per step | max rel. diff. of means vs filterpy |")
    print("|---|---|---|---|")
    out = {}
    for name, seconds in rows.items():
        diff = float(np.abs(diffs[name] - reference).max() / scale_ref) if name in diffs else None
        shown = (
            "reference" if name.startswith("filterpy") else ("" if diff is None else f"{diff:.0e}")
        )
        print(f"| {name} | {seconds * 1e3:.1f} | {seconds / args.steps * 1e6:.0f} | {shown} |")
        out[name] = {"seconds": seconds, "max_rel_diff_means": diff}
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(
        json.dumps(
            {
                "batch": args.batch,
                "steps": args.steps,
                "subset": subset,
                "threads": args.threads,
                "python": platform.python_version(),
                "torch": torch.__version__,
                "rows": out,
            },
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
