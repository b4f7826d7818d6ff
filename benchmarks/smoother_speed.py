"""The batched RTS smoother against filterpy's and pykalman's looped smoothers, in one run.

Usage: ``python benchmarks/smoother_speed.py [--batch 1024] [--steps 200] [--subset 32] [--repeats 3]``

The data are ``get_task('cv')`` sequences (4-d nearly-constant velocity, position measured), float64.
Rows:

* filterkit ``smooth`` after the shared-covariance Kalman filter (the batch-of-one covariance
  recursion), and over per-sequence covariances (the same numbers, every sequence's covariance
  smoothed on its own: what a nonlinear or per-sequence-masked filter gives);
* filterpy ``rts_smoother`` on the same filtered moments, one sequence after the other;
* pykalman ``KalmanFilter.smooth`` (filter and smoother together, it has no smoother-only call)
  against filterkit's filter plus smoother;
* dynamax ``lgssm_smoother`` (JAX, jit + vmap over the batch; filter and smoother together) in its
  own virtual environment: ``--dynamax-python`` names its interpreter (default
  ``build/dynvenv/bin/python``), ``--create-dynamax-env`` creates that environment first
  (``pip install dynamax==1.0.3``; dynamax is never a dependency of filterkit). Both options are
  shared with ``classical_speed.py`` (``speed/dynamax_env.py``).

Looped peers run on ``--subset`` sequences and are scaled linearly to the batch. Prints a markdown
table and writes ``benchmarks/results/smoother_speed.json``.
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

import numpy as np
import torch
from filterpy.kalman import rts_smoother
from pykalman import KalmanFilter as PyKalmanFilter

sys.path.insert(0, str(Path(__file__).resolve().parent))
from speed.dynamax_env import (  # noqa: E402
    DEFAULT_DYNAMAX_PYTHON,
    add_dynamax_arguments,
    create_dynamax_env,
)

from filterkit import Filter, KalmanUpdate
from filterkit.result import FilterResult
from filterkit.smoothing import smooth
from filterkit.tasks import get_task

ROOT = Path(__file__).resolve().parents[1]
RESULTS = Path(__file__).parent / "results" / "smoother_speed.json"
DYNAMAX_PYTHON = DEFAULT_DYNAMAX_PYTHON  # build/dynvenv/bin/python (build/ is git-ignored)

# dynamax's smoother, run in its own environment (numpy + jax only), fed through an .npz.
_DYNAMAX_WORKER = textwrap.dedent(
    """
    import json, sys, time
    import numpy as np

    def main(data_path, out_json, out_npz):
        import jax
        jax.config.update("jax_enable_x64", True)
        import jax.numpy as jnp
        import dynamax
        from dynamax.linear_gaussian_ssm import (
            ParamsLGSSM, ParamsLGSSMDynamics, ParamsLGSSMEmissions, ParamsLGSSMInitial, lgssm_smoother)

        d = np.load(data_path)
        params = ParamsLGSSM(
            initial=ParamsLGSSMInitial(mean=jnp.asarray(d["m1"]), cov=jnp.asarray(d["P1"])),
            dynamics=ParamsLGSSMDynamics(weights=jnp.asarray(d["F"]), bias=None, input_weights=None,
                                         cov=jnp.asarray(d["Q"])),
            emissions=ParamsLGSSMEmissions(weights=jnp.asarray(d["H"]), bias=None, input_weights=None,
                                           cov=jnp.asarray(d["R"])),
        )
        z = jnp.asarray(d["z"])
        batched = jax.jit(jax.vmap(lgssm_smoother, in_axes=(None, 0)))

        def timed():
            start = time.perf_counter()
            post = batched(params, z)
            post.smoothed_means.block_until_ready()
            post.smoothed_covariances.block_until_ready()
            return time.perf_counter() - start, post

        first_s, post = timed()
        runs = [timed()[0] for _ in range(int(d["repeats"]))]
        np.savez(out_npz, means=np.asarray(post.smoothed_means[: int(d["subset"])]))
        json.dump({"first_call_s": first_s, "runs_s": runs, "best_s": min(runs),
                   "versions": {"jax": jax.__version__, "dynamax": getattr(dynamax, "__version__", None)}},
                  open(out_json, "w"))

    main(*sys.argv[1:4])
    """
)


def run_dynamax(python: Path, arrays: dict, repeats: int, subset: int) -> dict:
    """dynamax's ``lgssm_smoother`` over the batch (jit + vmap) in a subprocess of its environment."""
    if not python.exists():
        return {
            "status": "not run",
            "reason": f"no dynamax environment at {python.relative_to(ROOT) if python.is_relative_to(ROOT) else python.name} "
            "(pass --create-dynamax-env)",
        }
    with tempfile.TemporaryDirectory(prefix="filterkit-bench-dynamax-") as tmp:
        data, out_json, out_npz, worker = (
            Path(tmp) / n for n in ("data.npz", "out.json", "out.npz", "worker.py")
        )
        np.savez(data, repeats=repeats, subset=subset, **arrays)
        worker.write_text(_DYNAMAX_WORKER)
        proc = subprocess.run(
            [str(python), str(worker), str(data), str(out_json), str(out_npz)],
            capture_output=True,
            text=True,
        )
        if proc.returncode != 0:
            return {"status": "failed", "reason": (proc.stderr or proc.stdout).strip()[-500:]}
        result = json.loads(out_json.read_text())
        result["means"] = np.load(out_npz)["means"]
    result["status"] = "ok"
    return result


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
    add_dynamax_arguments(parser)
    args = parser.parse_args()
    if args.create_dynamax_env:
        create_dynamax_env(args.dynamax_python)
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
    dynamax = run_dynamax(
        args.dynamax_python,
        {"F": A, "Q": Q, "H": H, "R": R, "z": obs, "m1": m_prior, "P1": P_prior},
        args.repeats,
        subset,
    )
    reference = np.stack(filterpy_loop())
    pk_means = np.stack(pykalman_loop())
    diffs = {
        "filterkit smooth (shared covariance)": ours_shared.means[:subset].numpy(),
        "filterkit smooth (per-sequence covariances)": ours_general.means[:subset].numpy(),
        "pykalman smooth (filter + smoother), looped": pk_means,
    }
    if dynamax["status"] == "ok":
        name = "dynamax lgssm_smoother (filter + smoother), jit + vmap"
        rows[name] = dynamax["best_s"]
        diffs[name] = dynamax.pop("means")
    else:
        print(f"dynamax: {dynamax['status']} ({dynamax['reason']})")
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
                "dynamax": dynamax,
            },
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
