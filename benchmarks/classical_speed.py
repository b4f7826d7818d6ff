#!/usr/bin/env python
"""Speed of filterkit's batched torch filters against filterpy looped over the batch, in one run.

The question this answers: how much faster is filtering B independent systems at once in torch
than the textbook numpy code (filterpy) called once per system, with the same numbers out?

* Linear case: B constant-velocity systems (4-d state, 2-d position measurement), T steps, float64.
  filterkit's KF, EKF and UKF (``make_filter``), the EKF over ``as_nonlinear`` models (autodiff
  Jacobians, one covariance per sequence) and the UKF with ``compile=True``, against filterpy's
  KalmanFilter / ExtendedKalmanFilter / UnscentedKalmanFilter driven directly in numpy. pykalman
  (``KalmanFilter.filter`` per sequence) and dynamax (JAX ``lgssm_filter``, jit + vmap, run in its
  own virtual environment) are timed in the same run as peers.
* Nonlinear case: B pendulums (2-d state, torque input, angle measured): EKF and UKF, where no
  covariance recursion can be shared.
* B = 1: microseconds per step of one system.

The peers are looped in Python, so they are timed on a subset of the batch and scaled linearly to
B (the scaling is checked on two subset sizes). Every filterkit variant must agree with filterpy
to 1e-9 relative (max |difference| / max |filterpy value|, for means and covariances); the script
exits with status 1 otherwise. Speed-ups are ratios against filterpy measured in the same run.

    python benchmarks/classical_speed.py                 # table + benchmarks/results/classical_speed.json
    python benchmarks/classical_speed.py --write-docs    # ... and docs/performance.md
    python benchmarks/classical_speed.py --docs-only     # docs/performance.md from the saved JSON

dynamax is optional and never a dependency of the project: install it in a separate environment,
``python3 -m venv /tmp/dynvenv && /tmp/dynvenv/bin/pip install dynamax``, and point
``--dynamax-python`` at its interpreter (the default is that path).
"""

from __future__ import annotations

import argparse
import atexit
import cProfile
import datetime
import io
import json
import math
import os
import platform
import pstats
import shutil
import statistics
import subprocess
import sys
import tempfile
import textwrap
import time
from collections.abc import Callable
from pathlib import Path

# A fresh inductor cache, so the reported compile time is a cold compile (set before torch loads).
if "TORCHINDUCTOR_CACHE_DIR" not in os.environ:
    _INDUCTOR_CACHE = tempfile.mkdtemp(prefix="filterkit-bench-inductor-")
    os.environ["TORCHINDUCTOR_CACHE_DIR"] = _INDUCTOR_CACHE
    atexit.register(shutil.rmtree, _INDUCTOR_CACHE, ignore_errors=True)

import numpy as np  # noqa: E402
import torch  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import filterpy  # noqa: E402
from _timing import count_ops_per_step, cpu_model  # noqa: E402
from filterpy.kalman import (  # noqa: E402
    ExtendedKalmanFilter,
    KalmanFilter,
    MerweScaledSigmaPoints,
    UnscentedKalmanFilter,  # noqa: E402
)

from filterkit.filter import Filter  # noqa: E402
from filterkit.registry import FilterOptions, as_nonlinear, make_filter  # noqa: E402
from filterkit.tasks import get_task  # noqa: E402
from filterkit.updates import KalmanUpdate  # noqa: E402

DEFAULT_JSON = ROOT / "benchmarks" / "results" / "classical_speed.json"
DEFAULT_DOCS = ROOT / "docs" / "performance.md"
DEFAULT_DYNAMAX_PYTHON = "/tmp/dynvenv/bin/python"
COMMAND = "python benchmarks/classical_speed.py --write-docs"

SPEEDUP_BAR = 100.0  # required speed-up over filterpy, linear case, B = 1024, T = 200
AGREEMENT_TOL = 1e-9  # max relative difference to filterpy before the script fails
# The filterkit variants the speed-up bar applies to (the others are reported for context).
BAR_VARIANTS = ("kf", "ekf", "ukf")

# Pendulum parameters, passed to the task and used by the hand-written numpy model below.
PENDULUM = {"dt": 0.05, "length": 1.0, "gravity": 9.81, "damping": 0.1}
OPTIONS = FilterOptions()  # sigma-point parameters (alpha, beta, kappa) shared with filterpy


_START = time.perf_counter()


def log(message: str) -> None:
    print(f"[bench {time.perf_counter() - _START:5.0f} s] {message}", file=sys.stderr, flush=True)


# --------------------------------------------------------------------------------------------
# Timing
# --------------------------------------------------------------------------------------------


def time_best(
    fn: Callable[[], object],
    repeats: int,
    *,
    warmup: int = 1,
    budget_s: float = math.inf,
    min_total_s: float = 0.0,
    max_repeats: int | None = None,
) -> tuple[dict, object]:
    """Best and median wall time of ``fn()`` over ``repeats`` calls after ``warmup`` calls.

    Stops early (after at least two timed calls) once the timed calls have taken ``budget_s``,
    so a slow variant on a busy machine cannot stretch the run. A fast one keeps going (up to
    ``max_repeats`` calls) until the timed calls add up to ``min_total_s``: more chances to catch
    the machine quiet, at little cost. Returns the timing and the last call's result.
    """
    max_repeats = max(repeats, max_repeats or repeats)
    result = None
    for _ in range(warmup):
        result = fn()
    runs: list[float] = []
    cpu: list[
        float
    ] = []  # process CPU time, all threads: a diagnostic of how much waiting was in a run
    for _ in range(max_repeats):
        start, start_cpu = time.perf_counter(), time.process_time()
        result = fn()
        runs.append(time.perf_counter() - start)
        cpu.append(time.process_time() - start_cpu)
        if len(runs) >= 2 and sum(runs) > budget_s:
            break
        if len(runs) >= repeats and sum(runs) >= min_total_s:
            break
    return {
        "best_s": min(runs),
        "median_s": statistics.median(runs),
        "runs_s": runs,
        "cpu_s": cpu,
    }, result


def rel_diff(value: np.ndarray, reference: np.ndarray) -> float:
    """max |value - reference| / max |reference| (normwise: entries near zero do not blow it up)."""
    value, reference = np.asarray(value, dtype=float), np.asarray(reference, dtype=float)
    if value.shape != reference.shape:
        raise ValueError(f"shape mismatch: {value.shape} vs {reference.shape}")
    return float(np.abs(value - reference).max() / np.abs(reference).max())


def machine_info(threads: int) -> dict:
    versions = {
        "python": platform.python_version(),
        "torch": torch.__version__,
        "numpy": np.__version__,
    }
    versions["filterpy"] = getattr(filterpy, "__version__", "unknown")
    try:
        import pykalman

        versions["pykalman"] = pykalman.__version__
    except ImportError:  # pragma: no cover - pykalman is in the bench extras
        versions["pykalman"] = None
    import scipy

    versions["scipy"] = scipy.__version__
    return {
        "cpu_model": cpu_model(),
        "logical_cpus": os.cpu_count(),
        "platform": platform.platform(),
        "torch_threads": threads,
        "torch_interop_threads": torch.get_num_interop_threads(),
        "load_average_start": list(os.getloadavg()),
        "cholesky_probe_us_start": contention_probe_us(),
        "versions": versions,
    }


def contention_probe_us() -> float:
    """Best time of one 4x4 Cholesky factorisation (µs): a few µs on an idle machine.

    With several torch threads and another process holding a core, every parallel region (a LAPACK
    call among them) can wait milliseconds for a descheduled worker thread; this shows it.
    """
    matrix = torch.eye(4, dtype=torch.float64).unsqueeze(0)
    torch.linalg.cholesky(matrix)
    runs = []
    for _ in range(20):
        start = time.perf_counter()
        torch.linalg.cholesky(matrix)
        runs.append(time.perf_counter() - start)
    return 1e6 * min(runs)


CONTENTION_WARN_US = 200.0


def wait_until_idle(limit_s: float, *, checks: int = 3, every_s: float = 5.0) -> float:
    """Wait (at most ``limit_s``) for ``checks`` consecutive uncontended probes; returns seconds waited."""
    start = time.perf_counter()
    good = 0
    while time.perf_counter() - start < limit_s:
        good = good + 1 if contention_probe_us() < CONTENTION_WARN_US else 0
        if good >= checks:
            break
        time.sleep(every_s)
    waited = time.perf_counter() - start
    log(
        f"waited {waited:.0f} s for an idle machine ({'idle' if good >= checks else 'gave up, still busy'})"
    )
    return waited


def profile_top(fn: Callable[[], object], lines: int = 18) -> str:
    """cProfile of one call of ``fn``: the top entries by internal time."""
    profiler = cProfile.Profile()
    profiler.enable()
    fn()
    profiler.disable()
    buffer = io.StringIO()
    pstats.Stats(profiler, stream=buffer).strip_dirs().sort_stats("tottime").print_stats(lines)
    text = buffer.getvalue()
    return text[text.find("   ncalls") :] if "   ncalls" in text else text


# --------------------------------------------------------------------------------------------
# Peers: filterpy driven directly (textbook use), pykalman, dynamax
# --------------------------------------------------------------------------------------------


class LinearSystem:
    """The constant-velocity task as numpy matrices, plus its data."""

    def __init__(self, task, batch: int, steps: int, seed: int) -> None:
        self.task = task
        process, sensor = task.process_model, task.sensors["position"]
        self.F = process.A.detach().double().numpy().copy()
        self.Q = process.Q.detach().double().numpy().copy()
        self.H = sensor.H.detach().double().numpy().copy()
        self.R = sensor.R.detach().double().numpy().copy()
        self.m0 = task.initial.mean[0].double().numpy().copy()
        self.P0 = task.initial.covariance[0].double().numpy().copy()
        self.sequences = task.sample(batch, steps, seed=seed)
        self.observations = self.sequences.observations  # {"position": [B, T, 2]} torch
        self.z = self.observations["position"].numpy()


def filterpy_kf(system: LinearSystem, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """filterpy's KalmanFilter, one system after the other."""
    count, steps, obs_dim = z.shape
    dim = system.m0.size
    means, covs = np.empty((count, steps, dim)), np.empty((count, steps, dim, dim))
    for b in range(count):
        kf = KalmanFilter(dim_x=dim, dim_z=obs_dim)
        kf.x, kf.P = system.m0.copy(), system.P0.copy()
        kf.F, kf.Q, kf.H, kf.R = system.F, system.Q, system.H, system.R
        for t in range(steps):
            kf.predict()
            kf.update(z[b, t])
            means[b, t], covs[b, t] = kf.x, kf.P
    return means, covs


def filterpy_ekf_linear(system: LinearSystem, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """filterpy's ExtendedKalmanFilter on the linear model: F for the prediction, H as Jacobian."""
    count, steps, obs_dim = z.shape
    dim = system.m0.size
    H = system.H

    def h_jacobian(x):
        return H

    def hx(x):
        return H @ x

    means, covs = np.empty((count, steps, dim)), np.empty((count, steps, dim, dim))
    for b in range(count):
        ekf = ExtendedKalmanFilter(dim_x=dim, dim_z=obs_dim)
        ekf.x, ekf.P = system.m0.copy(), system.P0.copy()
        ekf.F, ekf.Q, ekf.R = system.F, system.Q, system.R
        for t in range(steps):
            ekf.predict()
            ekf.update(z[b, t], HJacobian=h_jacobian, Hx=hx)
            means[b, t], covs[b, t] = ekf.x, ekf.P
    return means, covs


def filterpy_ukf_linear(system: LinearSystem, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """filterpy's UnscentedKalmanFilter with Merwe's scaled points, fx = F x, hx = H x."""
    count, steps, obs_dim = z.shape
    dim = system.m0.size
    F, H = system.F, system.H

    def fx(x, dt):
        return F @ x

    def hx(x):
        return H @ x

    means, covs = np.empty((count, steps, dim)), np.empty((count, steps, dim, dim))
    for b in range(count):
        points = MerweScaledSigmaPoints(
            dim, alpha=OPTIONS.alpha, beta=OPTIONS.beta, kappa=OPTIONS.kappa
        )
        ukf = UnscentedKalmanFilter(
            dim_x=dim, dim_z=obs_dim, dt=system.task.dt, hx=hx, fx=fx, points=points
        )
        ukf.x, ukf.P = system.m0.copy(), system.P0.copy()
        ukf.Q, ukf.R = system.Q, system.R
        for t in range(steps):
            ukf.predict()
            ukf.update(z[b, t])
            means[b, t], covs[b, t] = ukf.x, ukf.P
    return means, covs


def pykalman_kf(system: LinearSystem, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """pykalman's KalmanFilter.filter per sequence.

    pykalman's initial state is x_0 before its first update (no prediction into step 0), so it gets
    the prediction of filterkit's x_{-1} prior: F m0 and F P0 F^T + Q.
    """
    from pykalman import KalmanFilter as PyKalmanFilter

    F, Q = system.F, system.Q
    first_mean, first_cov = F @ system.m0, F @ system.P0 @ F.T + Q
    count, steps, _ = z.shape
    dim = system.m0.size
    means, covs = np.empty((count, steps, dim)), np.empty((count, steps, dim, dim))
    for b in range(count):
        kf = PyKalmanFilter(
            transition_matrices=F,
            observation_matrices=system.H,
            transition_covariance=Q,
            observation_covariance=system.R,
            initial_state_mean=first_mean,
            initial_state_covariance=first_cov,
        )
        means[b], covs[b] = kf.filter(z[b])
    return means, covs


class PendulumSystem:
    """The pendulum written by hand in numpy (f, its Jacobian, h), plus the task and its data."""

    def __init__(self, task, batch: int, steps: int, seed: int) -> None:
        self.task = task
        self.dt, self.length = PENDULUM["dt"], PENDULUM["length"]
        self.gravity, self.damping = PENDULUM["gravity"], PENDULUM["damping"]
        self.Q = task.process_model.noise_covariance(None).detach().double().numpy().copy()
        self.R = task.sensors["angle"].noise_covariance(None).detach().double().numpy().copy()
        self.H = np.array([[1.0, 0.0]])
        self.m0 = task.initial.mean[0].double().numpy().copy()
        self.P0 = task.initial.covariance[0].double().numpy().copy()
        self.sequences = task.sample(batch, steps, seed=seed)
        self.observations = self.sequences.observations  # {"angle": [B, T, 1]}
        self.actions = self.sequences.actions  # [B, T, 1]
        self.z = self.observations["angle"].numpy()
        self.u = self.actions.numpy()
        self._check_against_task()

    def fx(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Semi-implicit Euler: velocity first, then the angle with the new velocity."""
        accel = (
            -(self.gravity / self.length) * np.sin(x[0])
            - self.damping * x[1]
            + u[0] / self.length**2
        )
        velocity = x[1] + self.dt * accel
        return np.array([x[0] + self.dt * velocity, velocity])

    def jacobian(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        dv_dq = -self.dt * (self.gravity / self.length) * np.cos(x[0])
        dv_dv = 1.0 - self.dt * self.damping
        return np.array([[1.0 + self.dt * dv_dq, self.dt * dv_dv], [dv_dq, dv_dv]])

    def hx(self, x: np.ndarray) -> np.ndarray:
        return x[:1]

    def h_jacobian(self, x: np.ndarray) -> np.ndarray:
        return self.H

    def _check_against_task(self) -> None:
        """The hand-written model must be the task's model (values and autodiff Jacobians)."""
        rng = np.random.default_rng(0)
        x, u = rng.standard_normal((16, 2)), rng.standard_normal((16, 1))
        value, jac = self.task.process_model.linearize(torch.as_tensor(x), torch.as_tensor(u))
        for i in range(len(x)):
            if not np.allclose(
                self.fx(x[i], u[i]), value[i].detach().numpy(), rtol=1e-13, atol=1e-14
            ):
                raise AssertionError("the numpy pendulum model differs from the task's")
            if not np.allclose(
                self.jacobian(x[i], u[i]), jac[i].detach().numpy(), rtol=1e-13, atol=1e-14
            ):
                raise AssertionError(
                    "the numpy pendulum Jacobian differs from the task's autodiff Jacobian"
                )


class _PendulumEKF(ExtendedKalmanFilter):
    """filterpy's EKF predicts ``F x + B u``; for a nonlinear model override predict_x (textbook)."""

    def __init__(self, fx: Callable, **kwargs) -> None:
        super().__init__(**kwargs)
        self._fx = fx

    def predict_x(self, u=0):
        self.x = self._fx(self.x, u)


def filterpy_ekf_pendulum(
    system: PendulumSystem, z: np.ndarray, u: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    count, steps, obs_dim = z.shape
    dim = system.m0.size
    means, covs = np.empty((count, steps, dim)), np.empty((count, steps, dim, dim))
    for b in range(count):
        ekf = _PendulumEKF(system.fx, dim_x=dim, dim_z=obs_dim)
        ekf.x, ekf.P, ekf.Q, ekf.R = system.m0.copy(), system.P0.copy(), system.Q, system.R
        for t in range(steps):
            ekf.F = system.jacobian(ekf.x, u[b, t])  # linearise at the posterior mean, then predict
            ekf.predict(u=u[b, t])
            ekf.update(z[b, t], HJacobian=system.h_jacobian, Hx=system.hx)
            means[b, t], covs[b, t] = ekf.x, ekf.P
    return means, covs


def filterpy_ukf_pendulum(
    system: PendulumSystem, z: np.ndarray, u: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    count, steps, obs_dim = z.shape
    dim = system.m0.size

    def fx(x, dt, u):
        return system.fx(x, u)

    means, covs = np.empty((count, steps, dim)), np.empty((count, steps, dim, dim))
    for b in range(count):
        points = MerweScaledSigmaPoints(
            dim, alpha=OPTIONS.alpha, beta=OPTIONS.beta, kappa=OPTIONS.kappa
        )
        ukf = UnscentedKalmanFilter(
            dim_x=dim, dim_z=obs_dim, dt=system.dt, hx=system.hx, fx=fx, points=points
        )
        ukf.x, ukf.P, ukf.Q, ukf.R = system.m0.copy(), system.P0.copy(), system.Q, system.R
        for t in range(steps):
            ukf.predict(u=u[b, t])
            ukf.update(z[b, t])
            means[b, t], covs[b, t] = ukf.x, ukf.P
    return means, covs


# The dynamax worker runs in dynamax's own environment (numpy + jax only), fed through an .npz.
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
            ParamsLGSSM, ParamsLGSSMDynamics, ParamsLGSSMEmissions, ParamsLGSSMInitial, lgssm_filter)

        d = np.load(data_path)
        repeats, subset = int(d["repeats"]), int(d["subset"])
        params = ParamsLGSSM(
            initial=ParamsLGSSMInitial(mean=jnp.asarray(d["m1"]), cov=jnp.asarray(d["P1"])),
            dynamics=ParamsLGSSMDynamics(weights=jnp.asarray(d["F"]), bias=None, input_weights=None,
                                         cov=jnp.asarray(d["Q"])),
            emissions=ParamsLGSSMEmissions(weights=jnp.asarray(d["H"]), bias=None, input_weights=None,
                                           cov=jnp.asarray(d["R"])),
        )
        z = jnp.asarray(d["z"])

        def timed(fn, *args):
            start = time.perf_counter()
            post = fn(*args)
            post.filtered_means.block_until_ready()
            post.filtered_covariances.block_until_ready()
            return time.perf_counter() - start, post

        batched = jax.jit(jax.vmap(lgssm_filter, in_axes=(None, 0)))
        first_s, post = timed(batched, params, z)
        runs = [timed(batched, params, z)[0] for _ in range(repeats)]
        single = jax.jit(lgssm_filter)
        single_first_s, _ = timed(single, params, z[0])
        single_runs = [timed(single, params, z[0])[0] for _ in range(max(repeats, 5))]
        # dynamax regularises every innovation covariance (psd_solve adds 1e-9 I); an untimed rerun
        # without that boost shows whether it accounts for the difference to filterpy.
        import functools
        import dynamax.linear_gaussian_ssm.inference as inference
        boosted = inference.psd_solve
        inference.psd_solve = functools.partial(boosted, diagonal_boost=0.0)
        try:
            exact = jax.jit(jax.vmap(lgssm_filter, in_axes=(None, 0)))(params, z[:subset])
        finally:
            inference.psd_solve = boosted
        np.savez(out_npz, means=np.asarray(post.filtered_means[:subset]),
                 covs=np.asarray(post.filtered_covariances[:subset]),
                 exact_means=np.asarray(exact.filtered_means), exact_covs=np.asarray(exact.filtered_covariances))
        json.dump({
            "first_call_s": first_s, "runs_s": runs, "best_s": min(runs),
            "median_s": float(np.median(runs)),
            "single_first_call_s": single_first_s, "single_runs_s": single_runs,
            "single_best_s": min(single_runs),
            "versions": {"jax": jax.__version__, "jaxlib": getattr(__import__("jaxlib"), "__version__", None),
                         "dynamax": getattr(dynamax, "__version__", None), "numpy": np.__version__},
            "devices": [str(x) for x in jax.devices()],
        }, open(out_json, "w"))

    main(*sys.argv[1:4])
    """
)


def run_dynamax(
    system: LinearSystem, python: str, subset: int, repeats: int, timeout: float
) -> dict:
    """dynamax's lgssm_filter, jit + vmap over the batch, in a subprocess of its own environment."""
    if not Path(python).exists():
        return {
            "status": "not run",
            "reason": f"no dynamax environment at {python} (create it with: python3 -m venv /tmp/dynvenv && "
            "/tmp/dynvenv/bin/pip install dynamax)",
        }
    F, Q = system.F, system.Q
    with tempfile.TemporaryDirectory(prefix="filterkit-bench-dynamax-") as tmp:
        data, out_json, out_npz, worker = (
            Path(tmp) / n for n in ("data.npz", "out.json", "out.npz", "worker.py")
        )
        np.savez(
            data,
            F=F,
            Q=Q,
            H=system.H,
            R=system.R,
            z=system.z,
            subset=subset,
            repeats=repeats,
            # dynamax's initial distribution is that of the first state, before its first update.
            m1=F @ system.m0,
            P1=F @ system.P0 @ F.T + Q,
        )
        worker.write_text(_DYNAMAX_WORKER)
        try:
            proc = subprocess.run(
                [python, str(worker), str(data), str(out_json), str(out_npz)],
                capture_output=True,
                text=True,
                timeout=timeout,
            )
        except subprocess.TimeoutExpired:
            return {"status": "failed", "reason": f"timed out after {timeout:.0f} s"}
        if proc.returncode != 0:
            tail = (proc.stderr or proc.stdout).strip().splitlines()[-5:]
            return {
                "status": "failed",
                "reason": " | ".join(tail) or f"exit status {proc.returncode}",
            }
        result = json.loads(out_json.read_text())
        arrays = np.load(out_npz)
        for key in ("means", "covs", "exact_means", "exact_covs"):
            result[key] = arrays[key]
    result["status"] = "ok"
    return result


# --------------------------------------------------------------------------------------------
# filterkit variants
# --------------------------------------------------------------------------------------------


def filterkit_variants(task, *, linear: bool, compile_ukf: bool) -> dict[str, tuple[Filter, str]]:
    """name -> (filter, which filterpy filter it is compared with)."""
    variants: dict[str, tuple[Filter, str]] = {}
    if linear:
        variants["kf"] = (make_filter("kf", task, OPTIONS), "kf")
        variants["ekf"] = (make_filter("ekf", task, OPTIONS), "ekf")
        nonlinear_sensors = {name: as_nonlinear(s) for name, s in task.sensors.items()}
        variants["ekf (as_nonlinear, autodiff)"] = (
            Filter(as_nonlinear(task.process_model), nonlinear_sensors, update=KalmanUpdate()),
            "ekf",
        )
    else:
        variants["ekf"] = (make_filter("ekf", task, OPTIONS), "ekf")
    ukf = make_filter("ukf", task, OPTIONS)
    variants["ukf"] = (ukf, "ukf")
    # The sigma-point path proper: on a linear task the UKF shares its covariance recursion, so
    # hiding the linearity shows the per-sequence cost (and what compile=True does for it).
    process = as_nonlinear(ukf.process_model) if linear else ukf.process_model
    sensors = (
        {name: as_nonlinear(s) for name, s in ukf.sensors.items()} if linear else dict(ukf.sensors)
    )
    suffix = " (as_nonlinear, sigma points)" if linear else ""
    if linear:
        variants[f"ukf{suffix}"] = (
            Filter(process, sensors, update=ukf.update, prediction=ukf.prediction),
            "ukf",
        )
    if compile_ukf:
        compiled = Filter(
            process, sensors, update=ukf.update, prediction=ukf.prediction, compile=True
        )
        variants[f"ukf{suffix} (compile=True)"] = (compiled, "ukf")
    return variants


def run_filterkit(filt: Filter, observations, initial, actions=None):
    with torch.no_grad():
        return filt(observations, initial=initial, actions=actions)


def time_filterkit(
    filt: Filter, observations, initial, actions, repeats: int, budget_s: float
) -> tuple[dict, object]:
    """Timings of one filterkit variant over the whole batch (compile time apart when compiled)."""

    def call():
        return run_filterkit(filt, observations, initial, actions)

    record: dict = {}
    if filt.compile:
        start = time.perf_counter()
        call()  # compiles (and possibly recompiles for the first steps' input layouts)
        record["first_call_s"] = time.perf_counter() - start
    # One warm-up call (for the compiled filter: a second call, in case of late recompiles).
    timing, result = time_best(
        call, repeats, warmup=1, budget_s=budget_s, min_total_s=1.0, max_repeats=4 * repeats
    )
    record.update(timing)
    if filt.compile:
        record["compile_s"] = max(record["first_call_s"] - record["best_s"], 0.0)
    return record, result


# --------------------------------------------------------------------------------------------
# The benchmark
# --------------------------------------------------------------------------------------------


def _row(
    name: str, implementation: str, kind: str, timing: dict, batch: int, steps: int, **extra
) -> dict:
    total = timing["best_s"]
    row = {
        "name": name,
        "implementation": implementation,
        "kind": kind,
        "total_ms": 1e3 * total,
        "median_ms": 1e3 * timing.get("median_s", total),
        "per_step_us": 1e6 * total / steps,
        "per_step_per_system_us": 1e6 * total / (steps * batch),
    }
    if "runs_s" in timing:
        row["runs_ms"] = [1e3 * r for r in timing["runs_s"]]
    if "cpu_s" in timing:
        row["cpu_ms"] = [1e3 * r for r in timing["cpu_s"]]
    row.update(extra)
    return row


def _peer_row(name, implementation, kind, timing, subset, batch, steps, **extra) -> dict:
    """A peer timed on ``subset`` systems, scaled linearly to ``batch``."""
    scale = batch / subset
    scaled = {key: timing[key] * scale for key in ("best_s", "median_s")}
    scaled["runs_s"] = [r * scale for r in timing["runs_s"]]
    scaled["cpu_s"] = [r * scale for r in timing["cpu_s"]]
    return _row(
        name,
        implementation,
        kind,
        scaled,
        batch,
        steps,
        measured_on=f"{subset} systems, scaled x{scale:g}",
        subset_ms=1e3 * timing["best_s"],
        **extra,
    )


def _agreement(means, covs, reference: tuple[np.ndarray, np.ndarray]) -> dict:
    return {"mean": rel_diff(means, reference[0]), "cov": rel_diff(covs, reference[1])}


def _result_arrays(result, subset: int) -> tuple[np.ndarray, np.ndarray]:
    return result.means[:subset].double().numpy(), result.covariances[:subset].double().numpy()


def steady_state_step(result) -> int | None:
    """First step from which the (shared) posterior covariance stays bit-for-bit the same."""
    covs = result.covariances[0]
    same = (covs[1:] == covs[:-1]).flatten(1).all(dim=1).tolist()
    for t in range(len(same) - 1, -1, -1):
        if not same[t]:
            return t + 1 if t + 1 < len(same) else None
    return 0


def bench_linear(args, results: dict) -> LinearSystem:
    batch, steps, subset, half = args.batch, args.steps, args.subset, max(1, args.subset // 2)
    system = LinearSystem(get_task("cv", dtype=torch.float64), batch, steps, seed=0)
    initial = system.task.initial_belief(batch)
    rows, reference, scaling = [], {}, []

    peers = {
        "kf": ("KalmanFilter", filterpy_kf),
        "ekf": ("ExtendedKalmanFilter", filterpy_ekf_linear),
        "ukf": ("UnscentedKalmanFilter", filterpy_ukf_linear),
    }
    for kind, (cls, fn) in peers.items():
        log(f"linear: filterpy {cls} on {half} and {subset} systems")
        fn(
            system, system.z[:2]
        )  # warm-up: first-call costs (imports, caches) stay out of the timing
        small, _ = time_best(
            lambda: fn(system, system.z[:half]), args.peer_repeats, warmup=0, budget_s=args.budget
        )
        timing, reference[kind] = time_best(
            lambda: fn(system, system.z[:subset]), args.peer_repeats, warmup=0, budget_s=args.budget
        )
        ratio = (timing["best_s"] / subset) / (small["best_s"] / half)
        scaling.append(
            {
                "filter": f"filterpy {cls}",
                "sizes": [half, subset],
                "per_system_ms": [1e3 * small["best_s"] / half, 1e3 * timing["best_s"] / subset],
                "ratio": ratio,
            }
        )
        rows.append(
            _peer_row(
                f"filterpy {cls}", "filterpy", kind, timing, subset, batch, steps, reference=True
            )
        )

    log(f"linear: pykalman on {subset} systems")
    pykalman_kf(system, system.z[:2])
    timing, (means, covs) = time_best(
        lambda: pykalman_kf(system, system.z[:subset]),
        args.peer_repeats,
        warmup=0,
        budget_s=args.budget,
    )
    rows.append(
        _peer_row(
            "pykalman KalmanFilter.filter",
            "pykalman",
            "kf",
            timing,
            subset,
            batch,
            steps,
            agreement=_agreement(means, covs, reference["kf"]),
        )
    )

    if args.no_dynamax:
        dyn = {"status": "not run", "reason": "--no-dynamax"}
    else:
        log("linear: dynamax (subprocess)")
        dyn = run_dynamax(system, args.dynamax_python, subset, args.repeats, args.dynamax_timeout)
    if dyn["status"] == "ok":
        exact = _agreement(dyn.pop("exact_means"), dyn.pop("exact_covs"), reference["kf"])
        rows.append(
            _row(
                "dynamax lgssm_filter (jit + vmap)",
                "dynamax",
                "kf",
                dyn,
                batch,
                steps,
                measured_on="full batch",
                compile_s=max(dyn["first_call_s"] - dyn["best_s"], 0.0),
                agreement=_agreement(dyn.pop("means"), dyn.pop("covs"), reference["kf"]),
                agreement_without_boost=exact,
            )
        )
        dyn["agreement_without_boost"] = exact
    results["dynamax"] = {
        k: v for k, v in dyn.items() if k not in ("means", "covs", "exact_means", "exact_covs")
    }
    if dyn["status"] != "ok":
        log(f"dynamax: {dyn['status']}: {dyn['reason']}")

    variants = filterkit_variants(system.task, linear=True, compile_ukf=not args.skip_compile)
    kf_result = None
    for name, (filt, kind) in variants.items():
        log(f"linear: filterkit {name}")
        try:
            timing, result = time_filterkit(
                filt, system.observations, initial, None, args.repeats, args.budget
            )
        except Exception as error:  # a failed compile must not hide the other numbers
            rows.append(
                {
                    "name": f"filterkit {name}",
                    "implementation": "filterkit",
                    "kind": kind,
                    "error": f"{type(error).__name__}: {error}",
                }
            )
            log(f"  failed: {error}")
            continue
        means, covs = _result_arrays(result, subset)
        extra = {
            "measured_on": "full batch",
            "agreement": _agreement(means, covs, reference[kind]),
            "bar_required": name in BAR_VARIANTS,
        }
        if "compile_s" in timing:
            extra["compile_s"], extra["first_call_s"] = timing["compile_s"], timing["first_call_s"]
        rows.append(
            _row(
                f"filterkit {name}", "filterkit", kind, timing, batch, steps, variant=name, **extra
            )
        )
        if name == "kf":
            kf_result = result
    results["linear"] = {
        "task": "cv",
        "description": system.task.description,
        "state_dim": 4,
        "obs_dim": 2,
        "rows": rows,
        "scaling": scaling,
        "steady_state_step": None if kf_result is None else steady_state_step(kf_result),
    }
    return system


def bench_nonlinear(args, results: dict) -> None:
    batch, steps, subset = args.batch, args.steps, args.subset
    system = PendulumSystem(
        get_task("pendulum", dtype=torch.float64, **PENDULUM), batch, steps, seed=1
    )
    initial = system.task.initial_belief(batch)
    rows, reference = [], {}
    peers = {
        "ekf": ("ExtendedKalmanFilter", filterpy_ekf_pendulum),
        "ukf": ("UnscentedKalmanFilter", filterpy_ukf_pendulum),
    }
    for kind, (cls, fn) in peers.items():
        log(f"pendulum: filterpy {cls} on {subset} systems")
        z, u = system.z[:subset], system.u[:subset]
        fn(system, z[:2], u[:2])
        timing, reference[kind] = time_best(
            lambda: fn(system, z, u), args.peer_repeats, warmup=0, budget_s=args.budget
        )
        rows.append(
            _peer_row(
                f"filterpy {cls}", "filterpy", kind, timing, subset, batch, steps, reference=True
            )
        )
    for name, (filt, kind) in filterkit_variants(
        system.task, linear=False, compile_ukf=not args.skip_compile
    ).items():
        log(f"pendulum: filterkit {name}")
        try:
            timing, result = time_filterkit(
                filt, system.observations, initial, system.actions, args.repeats, args.budget
            )
        except Exception as error:
            rows.append(
                {
                    "name": f"filterkit {name}",
                    "implementation": "filterkit",
                    "kind": kind,
                    "error": f"{type(error).__name__}: {error}",
                }
            )
            log(f"  failed: {error}")
            continue
        means, covs = _result_arrays(result, subset)
        extra = {"measured_on": "full batch", "agreement": _agreement(means, covs, reference[kind])}
        if "compile_s" in timing:
            extra["compile_s"], extra["first_call_s"] = timing["compile_s"], timing["first_call_s"]
        rows.append(
            _row(
                f"filterkit {name}", "filterkit", kind, timing, batch, steps, variant=name, **extra
            )
        )
    results["nonlinear"] = {
        "task": "pendulum",
        "description": system.task.description,
        "state_dim": 2,
        "obs_dim": 1,
        "rows": rows,
    }


def bench_single(args, results: dict) -> None:
    """One system (B = 1): microseconds per step, filterkit eager against filterpy."""
    steps, repeats = args.steps, max(args.repeats, 5)
    system = LinearSystem(get_task("cv", dtype=torch.float64), 1, steps, seed=2)
    initial = system.task.initial_belief(1)
    rows, reference = [], {}
    for kind, (cls, fn) in {
        "kf": ("KalmanFilter", filterpy_kf),
        "ekf": ("ExtendedKalmanFilter", filterpy_ekf_linear),
        "ukf": ("UnscentedKalmanFilter", filterpy_ukf_linear),
    }.items():
        log(f"B=1: filterpy {cls}")
        timing, reference[kind] = time_best(
            lambda: fn(system, system.z), repeats, warmup=1, budget_s=args.budget
        )
        rows.append(_row(f"filterpy {cls}", "filterpy", kind, timing, 1, steps, reference=True))
    for name, (filt, kind) in filterkit_variants(
        system.task, linear=True, compile_ukf=False
    ).items():
        log(f"B=1: filterkit {name}")
        timing, result = time_filterkit(
            filt, system.observations, initial, None, repeats, args.budget
        )
        means, covs = _result_arrays(result, 1)
        ops = count_ops_per_step(lambda: run_filterkit(filt, system.observations, initial), steps)
        rows.append(
            _row(
                f"filterkit {name}",
                "filterkit",
                kind,
                timing,
                1,
                steps,
                variant=name,
                agreement=_agreement(means, covs, reference[kind]),
                aten_ops_per_step=ops,
            )
        )
    dyn = results.get("dynamax", {})
    if dyn.get("status") == "ok":
        rows.append(
            _row(
                "dynamax lgssm_filter (jit)",
                "dynamax",
                "kf",
                {
                    "best_s": dyn["single_best_s"],
                    "median_s": statistics.median(dyn["single_runs_s"]),
                },
                1,
                steps,
                note="different data (the first sequence of the batch)",
            )
        )
    results["single"] = {"task": "cv", "rows": rows}


def add_speedups(section: dict) -> None:
    """Speed-up of every row against filterpy's filter of the same kind, measured in this run."""
    rows = section["rows"]
    refs = {r["kind"]: r for r in rows if r.get("reference")}
    for row in rows:
        ref = refs.get(row.get("kind"))
        if ref is None or "total_ms" not in row:
            continue
        row["speedup_vs_filterpy"] = ref["total_ms"] / row["total_ms"]
        row["speedup_reference"] = ref["name"]
        if row.get("bar_required"):
            row["bar_met"] = row["speedup_vs_filterpy"] >= SPEEDUP_BAR


def profile_slow_paths(system: LinearSystem, results: dict) -> None:
    """cProfile of every required linear variant below the bar (one full-batch call each)."""
    slow = [r for r in results["linear"]["rows"] if r.get("bar_required") and not r.get("bar_met")]
    if not slow:
        return
    initial = system.task.initial_belief(system.z.shape[0])
    variants = filterkit_variants(system.task, linear=True, compile_ukf=False)
    profiles = {}
    for row in slow:
        filt = variants[row["variant"]][0]
        log(f"profiling filterkit {row['variant']} (below the {SPEEDUP_BAR:g}x bar)")
        run_filterkit(filt, system.observations, initial)
        profiles[row["variant"]] = profile_top(
            lambda: run_filterkit(filt, system.observations, initial)
        )
    results["profiles"] = profiles


def check_agreement(results: dict) -> list[str]:
    """Every filterkit row that differs from filterpy by more than AGREEMENT_TOL (and failed rows)."""
    bad = []
    for section in ("linear", "nonlinear", "single"):
        for row in results.get(section, {}).get("rows", []):
            if row.get("implementation") != "filterkit":
                continue
            if "error" in row:
                bad.append(f"{section}: {row['name']}: {row['error']}")
                continue
            agreement = row["agreement"]
            if not max(agreement["mean"], agreement["cov"]) <= AGREEMENT_TOL:  # also catches NaN
                bad.append(
                    f"{section}: {row['name']}: mean {agreement['mean']:.1e}, cov {agreement['cov']:.1e}"
                )
    return bad


# --------------------------------------------------------------------------------------------
# Reporting: markdown tables, JSON, docs/performance.md
# --------------------------------------------------------------------------------------------


def _fmt_ms(value: float) -> str:
    if value >= 1000:
        return f"{value:,.0f}"
    if value >= 100:
        return f"{value:.0f}"
    if value >= 10:
        return f"{value:.1f}"
    return f"{value:.2f}"


def _fmt_us(value: float) -> str:
    return _fmt_ms(value)


def _fmt_ratio(value: float | None) -> str:
    if value is None:
        return ""
    if value >= 10:
        return f"{value:,.0f}x"
    return f"{value:.2f}x" if value < 1 else f"{value:.1f}x"


def _fmt_diff(agreement: dict | None) -> tuple[str, str]:
    if not agreement:
        return "(reference)", "(reference)"
    return f"{agreement['mean']:.1e}", f"{agreement['cov']:.1e}"


def _bar_cell(row: dict) -> str:
    if not row.get("bar_required"):
        return ""
    return "met" if row.get("bar_met") else "**not met**"


def table_batch(section: dict, *, with_bar: bool) -> str:
    head = [
        "implementation",
        "whole batch (ms)",
        "µs per step (batch)",
        "speed-up vs filterpy",
        "max rel. diff. means",
        "max rel. diff. covariances",
        "timed on",
    ]
    if with_bar:
        head.append(f"{SPEEDUP_BAR:g}x bar")
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for row in section["rows"]:
        if "error" in row:
            cells = [row["name"], "failed", "", "", "", "", row["error"][:80]]
            cells += [""] if with_bar else []
            lines.append("| " + " | ".join(cells) + " |")
            continue
        name = row["name"]
        if "compile_s" in row:
            name += f" (+{row['compile_s']:.1f} s compile)"
        mean, cov = _fmt_diff(row.get("agreement"))
        speedup = (
            "1x (reference)" if row.get("reference") else _fmt_ratio(row.get("speedup_vs_filterpy"))
        )
        cells = [
            name,
            _fmt_ms(row["total_ms"]),
            _fmt_us(row["per_step_us"]),
            speedup,
            mean,
            cov,
            row.get("measured_on", ""),
        ]
        if with_bar:
            cells.append(_bar_cell(row))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def table_single(section: dict) -> str:
    head = [
        "implementation",
        "µs per step",
        "speed-up vs filterpy",
        "max rel. diff. (means / covs)",
        "aten ops per step",
    ]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for row in section["rows"]:
        agreement = row.get("agreement")
        diff = (
            f"{agreement['mean']:.1e} / {agreement['cov']:.1e}"
            if agreement
            else ("(reference)" if row.get("reference") else "")
        )
        speedup = (
            "1x (reference)" if row.get("reference") else _fmt_ratio(row.get("speedup_vs_filterpy"))
        )
        ops = f"{row['aten_ops_per_step']:.0f}" if "aten_ops_per_step" in row else ""
        lines.append(
            f"| {row['name']} | {_fmt_us(row['per_step_us'])} | {speedup} | {diff} | {ops} |"
        )
    return "\n".join(lines)


def table_scaling(scaling: list[dict]) -> str:
    lines = ["| peer | systems | ms per system | ratio (larger / smaller) |", "|---|---|---|---|"]
    for s in scaling:
        sizes = " and ".join(str(n) for n in s["sizes"])
        per = " and ".join(f"{v:.2f}" for v in s["per_system_ms"])
        lines.append(f"| {s['filter']} | {sizes} | {per} | {s['ratio']:.2f} |")
    return "\n".join(lines)


def render_tables(results: dict) -> str:
    cfg = results["config"]
    parts = [
        f"### Linear: constant velocity, B = {cfg['batch']}, T = {cfg['steps']}, 4-d state, float64",
        table_batch(results["linear"], with_bar=True),
        "",
        f"### Nonlinear: pendulum, B = {cfg['batch']}, T = {cfg['steps']}, 2-d state, float64",
        table_batch(results["nonlinear"], with_bar=False),
        "",
        f"### One system: B = 1, T = {cfg['steps']} (constant velocity)",
        table_single(results["single"]),
        "",
        "### Linear scaling of the looped peers (per-system time at two subset sizes)",
        table_scaling(results["linear"]["scaling"]),
    ]
    return "\n".join(parts)


def write_atomic(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as handle:
            handle.write(text)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _find(section: dict, name: str) -> dict | None:
    return next((r for r in section["rows"] if r["name"] == name and "total_ms" in r), None)


def _probes(machine: dict) -> list[float]:
    """The contention probes of a run, in order: start, after each section, end."""
    values = [
        machine.get("cholesky_probe_us_start"),
        *machine.get("cholesky_probe_us_sections", {}).values(),
        machine.get("cholesky_probe_us_end"),
    ]
    return [v for v in values if v is not None]


def _contended(machine: dict) -> bool:
    return any(p > CONTENTION_WARN_US for p in _probes(machine))


def _load_text(machine: dict) -> str:
    """How busy the machine was during the run (load averages, the Cholesky contention probe)."""
    cpus = machine.get("logical_cpus") or 1
    load, load_end = machine.get("load_average_start"), machine.get("load_average_end")
    probes = _probes(machine)
    if not load:
        return ""
    text = f" The 1-minute load average was {load[0]:.1f}"
    text += f" at the start and {load_end[0]:.1f} at the end of the run" if load_end else ""
    text += f" on {cpus} logical CPUs"
    if probes:
        text += "; one 4x4 Cholesky factorisation took " + " / ".join(f"{p:.0f}" for p in probes)
        text += " µs (probes at the start, between the sections and at the end)"
    text += "."
    busy = max(load[0], load_end[0] if load_end else 0.0) > 0.75 * cpus
    if _contended(machine):
        text += (
            " Those probes show thread contention: with other work holding a core, every parallel region "
            "of a multi-threaded torch (each LAPACK call among them) can wait milliseconds for a descheduled "
            "worker thread, so the torch rows are inflated far more than the single-threaded peers; on a "
            "shared machine `--threads 1` gives the fairer picture."
        )
    elif busy:
        text += " Other work shared the machine, so absolute times are noisy (best-of-N helps); the ratios are the result."
    return text


def render_docs(results: dict) -> str:
    """docs/performance.md from a results dictionary (the JSON this script writes)."""
    cfg, machine = results["config"], results["machine"]
    lin, nonlin, single = results["linear"], results["nonlinear"], results["single"]
    versions = machine["versions"]
    bars = results["bars"]
    steady = lin.get("steady_state_step")
    worst = max(
        (
            max(r["agreement"]["mean"], r["agreement"]["cov"])
            for sec in (lin, nonlin, single)
            for r in sec["rows"]
            if r.get("implementation") == "filterkit" and "agreement" in r
        ),
        default=float("nan"),
    )

    def speed(section, name):
        row = _find(section, name)
        return _fmt_ratio(row.get("speedup_vs_filterpy")) if row else "n/a"

    def total(section, name):
        row = _find(section, name)
        return f"{_fmt_ms(row['total_ms'])} ms" if row else "n/a"

    def per_sys(section, name):
        row = _find(section, name)
        return f"{row['per_step_per_system_us']:.1f} µs" if row else "n/a"

    bar_lines = []
    for name in BAR_VARIANTS:
        info = bars.get(name)
        if info is None:
            bar_lines.append(f"- `{name}`: not measured")
        else:
            state = "met" if info["met"] else "**not met**"
            bar_lines.append(
                f"- `make_filter('{name}')`: {_fmt_ratio(info['speedup'])} faster than filterpy: {state}"
            )
    per_sequence = _find(lin, "filterkit ukf (as_nonlinear, sigma points)")
    if per_sequence:
        bar_lines.append(
            f"- the UKF's per-sequence sigma-point path (`as_nonlinear` models, not required): "
            f"{_fmt_ratio(per_sequence['speedup_vs_filterpy'])}"
        )
    compiled = _find(lin, "filterkit ukf (as_nonlinear, sigma points) (compile=True)")
    if compiled:
        bar_lines.append(
            f"- the same with `compile=True` (not required): {_fmt_ratio(compiled['speedup_vs_filterpy'])} "
            f"(after a {compiled['compile_s']:.0f} s compile)"
        )
    dyn = results.get("dynamax", {})
    if dyn.get("status") == "ok":
        dyn_versions = dyn.get("versions", {})
        dyn_line = (
            f"dynamax {dyn_versions.get('dynamax')} (jax {dyn_versions.get('jax')}, float64, `jit(vmap(lgssm_filter))`) "
            f"ran in a separate virtual environment, in a subprocess reading the same observations from an .npz; "
            f"its compile ({dyn['first_call_s'] - dyn['best_s']:.1f} s) is not in the timing. It always computes the "
            "log-likelihood as well."
        )
        exact = dyn.get("agreement_without_boost")
        dyn_row = _find(lin, "dynamax lgssm_filter (jit + vmap)")
        if exact and dyn_row:
            dyn_line += (
                f" Its difference to filterpy ({dyn_row['agreement']['mean']:.0e} in the means, "
                f"{dyn_row['agreement']['cov']:.0e} in the covariances) comes from its `psd_solve`, which adds "
                f"1e-9 I to every innovation covariance: rerun (untimed) without that boost it agrees to "
                f"{max(exact['mean'], exact['cov']):.0e}."
            )
    else:
        dyn_line = f"dynamax was not timed: {dyn.get('reason', 'not run')}."
    load_text = _load_text(machine)
    # The per-sequence sigma-point UKF on the linear task (older results: make_filter('ukf') was it).
    sigma_name = "ukf (as_nonlinear, sigma points)"
    ukf_lin = _find(lin, f"filterkit {sigma_name}")
    if ukf_lin is None:
        sigma_name, ukf_lin = "ukf", _find(lin, "filterkit ukf")
    ukf_nl = _find(nonlin, "filterkit ukf")
    ukf_nl_c = _find(nonlin, "filterkit ukf (compile=True)")
    ekf_nl = _find(nonlin, "filterkit ekf")
    ops = {
        r.get("variant"): r.get("aten_ops_per_step")
        for r in single["rows"]
        if r.get("implementation") == "filterkit"
    }

    def ops_text(name):
        value = ops.get(name)
        return f"{value:.0f}" if value else "n/a"

    steady_text = (
        f"In this run the covariance reached its steady state at step {steady} of {cfg['steps']}; from there on "
        "the same gain and mean map are reused, so the remaining steps cost one small matrix product of the means each."
        if steady is not None
        else "In this run the covariance did not settle bit-for-bit within the run, so every step's gain was computed (once, for the batch)."
    )
    lines = [
        "# Performance",
        "",
        "<!-- Generated by benchmarks/classical_speed.py --write-docs; edit the generator, not this file. -->",
        "",
        f"filterkit filters a batch of B independent systems at once, in torch. This page compares that "
        f"with the textbook alternative, filterpy called once per system in a Python loop, on the same data "
        f"and with the same numbers out (every filterkit row below agrees with filterpy to {worst:.0e} "
        f"relative or better; the benchmark fails above {AGREEMENT_TOL:g}). Speed-ups are ratios against filterpy "
        f"measured in the same run, on the same machine.",
        "",
        f"Headline (B = {cfg['batch']}, T = {cfg['steps']}, 4-d constant-velocity state, float64): "
        f"the Kalman filter takes {total(lin, 'filterkit kf')} against filterpy's "
        f"{total(lin, 'filterpy KalmanFilter')} ({speed(lin, 'filterkit kf')}); the UKF "
        f"{total(lin, 'filterkit ukf')} against {total(lin, 'filterpy UnscentedKalmanFilter')} "
        f"({speed(lin, 'filterkit ukf')}).",
        "",
        f"Requirement: at least {SPEEDUP_BAR:g}x over filterpy for the KF, EKF and UKF in the linear case.",
        "",
        *bar_lines,
        *(
            [
                "",
                "The run was made on a contended machine (see Method): treat these verdicts as provisional "
                "and rerun the command on an idle one.",
            ]
            if _contended(machine)
            else []
        ),
        "",
        "## Results",
        "",
        render_tables(results),
        "",
        "Columns: *whole batch* is the time to filter all B sequences of T steps; *µs per step* is that "
        "divided by T (the whole batch advancing one step); *speed-up vs filterpy* divides filterpy's "
        "time for the same filter kind (KF, EKF or UKF; pykalman and dynamax against filterpy's KF) by "
        "the row's; *max rel. diff.* is max |value - filterpy| / max |filterpy| over all steps and "
        f"systems of the subset, for the posterior means and covariances. Looped peers were timed on "
        f"{cfg['subset']} systems and scaled linearly to B (see the scaling table: a ratio near 1 means "
        f"per-system time does not depend on how many systems are looped).",
        "",
        "## Why the linear Kalman filter (and the UKF on a linear model) is so fast",
        "",
        "When the whole batch shares one linear model (same F, H, Q, R, one initial covariance and the "
        "same mask pattern), the covariances and gains of the Kalman filter do not depend on the data, "
        "and neither do the UKF's: its unscented transform is exact for linear models. "
        "filterkit detects that at the boundary (`filterkit/shared_kalman.py`) and runs the covariance "
        "recursion once, on a batch of one, stopping when it reaches its steady state (the posterior "
        "covariance no longer changes beyond round-off). Each step's posterior mean is then an affine map "
        "of the previous one, m_t = T_t m_{t-1} + G_t y_t, whose data terms for all steps are one batched "
        "product; the recursion left over is one [B, D] x [D, D] product per step. "
        + steady_text
        + " "
        "`make_filter('ekf')` on a linear model is the same filter (its Jacobians are the constant "
        "matrices), so it takes the same path. `make_filter('ukf')` takes it too: the batch-of-one "
        "recursion runs the UKF's own sigma-point prediction and update (so its gains are the UKF's), and "
        "only the means are propagated for the whole batch. The sigma-point path proper, with one "
        "covariance per sequence, is measured in the pendulum rows.",
        "",
        "## The honest cost when nothing can be shared",
        "",
        "Hide the linearity (`as_nonlinear`: the EKF row with autodiff Jacobians, the UKF rows with sigma "
        "points) or filter a nonlinear system (the pendulum rows), and every sequence carries its own "
        "covariance: "
        "each step linearises B models by autodiff or pushes B x (2D + 1) sigma points through the model, "
        "factorises B covariances and forms B gains. The work is still batched, one kernel over all B "
        "systems per operation, but a step is a few hundred flops per system, so the number of operators "
        f"counts: filterkit dispatches about {ops_text('ekf (as_nonlinear, autodiff)')} aten operators per "
        f"step for the autodiff EKF and {ops_text(sigma_name)} for the sigma-point UKF (against "
        f"{ops_text('kf')} per step, on average over the run, for the shared KF, whose recursion stops at "
        "the steady state)"
        + (
            f"; at B = {cfg['batch']} a UKF step takes {_fmt_us(ukf_lin['per_step_us'])} µs, about "
            f"{ukf_lin['per_step_us'] / ops[sigma_name]:.0f} µs per operator. "
            if ukf_lin and ops.get(sigma_name)
            else ". "
        )
        + (
            f"On the pendulum that gives {per_sys(nonlin, 'filterkit ekf')} (EKF) and "
            f"{per_sys(nonlin, 'filterkit ukf')} (UKF) per step per system, "
            f"{speed(nonlin, 'filterkit ekf')} and {speed(nonlin, 'filterkit ukf')} filterpy's speed. "
            if ekf_nl and ukf_nl
            else ""
        )
        + (
            f"`compile=True` fuses the step's operators (pendulum UKF: {speed(nonlin, 'filterkit ukf (compile=True)')} "
            f"after a {ukf_nl_c['compile_s']:.0f} s compile); it pays off for long runs over large batches, "
            "not for a single short one, and it is not used for autodiff linearisation, whose backward pass "
            "breaks the compiled graph."
            if ukf_nl_c
            else ""
        ),
        "",
        "At B = 1 there is nothing to batch: a filterkit step is a fixed number of small torch operators, "
        "each costing microseconds of dispatch, against filterpy's few numpy calls; the table above shows "
        "where that leaves a single system.",
        "",
        "## Method",
        "",
        f"- Command: `{COMMAND}` (add `--batch`, `--steps`, `--subset`, `--repeats` to change the sizes; "
        "`--docs-only` rewrites this page from `benchmarks/results/classical_speed.json`).",
        f"- Hardware: {machine['cpu_model']}, {machine['logical_cpus']} logical CPUs; "
        f"`torch.set_num_threads({machine['torch_threads']})` set explicitly; {machine['platform']}.{load_text}",
        f"- Software: Python {versions['python']}, torch {versions['torch']} (CPU), numpy {versions['numpy']}, "
        f"filterpy {versions['filterpy']}, pykalman {versions.get('pykalman')}, scipy {versions['scipy']}.",
        "- Data: `get_task('cv')` (nearly-constant velocity in 2-d, position measured; dt = 0.1) and "
        "`get_task('pendulum')` (damped pendulum with smooth random torques, angle measured), sampled "
        "with fixed seeds; all filters start from the task's prior on x_{-1} and predict before each update.",
        f"- filterkit: `make_filter('kf' | 'ekf' | 'ukf', task)`, the EKF and UKF over `as_nonlinear` models "
        f"and the sigma-point UKF with `compile=True`; Merwe sigma points alpha = {OPTIONS.alpha:g}, beta = {OPTIONS.beta:g}, "
        f"kappa = {OPTIONS.kappa:g} for both libraries. Each is called on the whole batch under "
        f"`torch.no_grad()` (input validation included), once to warm up, then timed "
        f"{cfg['repeats']} times (a fast filter up to {4 * cfg['repeats']} times, until its calls add up to "
        f"1 s; a slow one stops, after at least two, once its calls pass {cfg.get('budget_s', 15):g} s); the table shows the best. The compiled "
        "UKF's first call (compile, with a "
        "cold inductor cache) is reported apart, as the difference between the first call and the best call.",
        "- filterpy: `KalmanFilter`, `ExtendedKalmanFilter` and `UnscentedKalmanFilter` driven directly in "
        "numpy as in the textbook (F and H matrices, numpy fx / hx, hand-written pendulum Jacobian; "
        "`predict()` then `update(z)` per step, the moments stored; no log-likelihood), one system after "
        f"the other, best of {cfg['peer_repeats']}. pykalman: `KalmanFilter(...).filter(z)` per sequence. "
        "Both looped peers start from the prediction of the same prior where their convention needs it.",
        f"- {dyn_line}",
        "- Numbers vary from run to run, by tens of percent on a shared machine; the ratios are measured "
        "within one run, so both sides see the same machine.",
        "",
    ]
    profiles = results.get("profiles")
    if profiles:
        lines += ["## Profiles of the paths below the bar", ""]
        for name, text in profiles.items():
            lines += [
                f"`{name}` (one full-batch call, cProfile, top entries by internal time):",
                "",
                "```text",
                text.rstrip(),
                "```",
                "",
            ]
    return "\n".join(lines)


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--batch", type=int, default=1024, help="independent systems B (default 1024)"
    )
    parser.add_argument("--steps", type=int, default=200, help="time steps T (default 200)")
    parser.add_argument(
        "--subset",
        type=int,
        default=64,
        help="systems the looped peers are timed on, scaled to B (default 64; half of it for the scaling check)",
    )
    parser.add_argument(
        "--repeats",
        type=int,
        default=5,
        help="timed repeats of each torch/JAX filter (best is reported)",
    )
    parser.add_argument(
        "--peer-repeats",
        type=int,
        default=3,
        help="timed repeats of each looped peer (best is reported)",
    )
    parser.add_argument(
        "--budget",
        type=float,
        default=15.0,
        help="seconds of timed calls per variant after which repeating stops (at least 2 calls; default 15)",
    )
    parser.add_argument("--threads", type=int, default=2, help="torch.set_num_threads (default 2)")
    parser.add_argument(
        "--wait-idle",
        type=float,
        default=0.0,
        metavar="SECONDS",
        help="on a shared machine: wait up to SECONDS for other work to stop before timing",
    )
    parser.add_argument(
        "--skip-compile", action="store_true", help="leave out the compile=True UKF"
    )
    parser.add_argument("--no-dynamax", action="store_true", help="do not try dynamax")
    parser.add_argument(
        "--dynamax-python",
        default=DEFAULT_DYNAMAX_PYTHON,
        help=f"interpreter of an environment with dynamax (default {DEFAULT_DYNAMAX_PYTHON})",
    )
    parser.add_argument(
        "--dynamax-timeout",
        type=float,
        default=240.0,
        help="seconds before the dynamax subprocess is abandoned",
    )
    parser.add_argument(
        "--output",
        type=Path,
        default=DEFAULT_JSON,
        help=f"results JSON (default {DEFAULT_JSON.relative_to(ROOT)})",
    )
    parser.add_argument(
        "--write-docs", action="store_true", help=f"also write {DEFAULT_DOCS.relative_to(ROOT)}"
    )
    parser.add_argument(
        "--docs-only", action="store_true", help="only regenerate the docs from --output, no timing"
    )
    parser.add_argument("--docs", type=Path, default=DEFAULT_DOCS, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    for name in ("batch", "steps", "subset", "repeats", "peer_repeats", "threads"):
        if getattr(args, name) < 1:
            parser.error(
                f"--{name.replace('_', '-')}: expected a positive integer, got {getattr(args, name)}"
            )
    args.subset = min(args.subset, args.batch)
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if args.docs_only:
        results = json.loads(args.output.read_text())
        write_atomic(args.docs, render_docs(results))
        log(f"wrote {args.docs}")
        return 0

    torch.set_num_threads(args.threads)
    if args.wait_idle > 0:
        wait_until_idle(args.wait_idle)
    started = time.perf_counter()
    results: dict = {
        "schema": 1,
        "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "command": " ".join(
            ["python", "benchmarks/classical_speed.py", *(sys.argv[1:] if argv is None else argv)]
        ),
        "machine": machine_info(args.threads),
        "config": {
            "batch": args.batch,
            "steps": args.steps,
            "subset": args.subset,
            "repeats": args.repeats,
            "peer_repeats": args.peer_repeats,
            "dtype": "float64",
            "threads": args.threads,
            "speedup_bar": SPEEDUP_BAR,
            "agreement_tol": AGREEMENT_TOL,
            "budget_s": args.budget,
        },
    }
    log(
        f"torch.set_num_threads({args.threads}); B={args.batch}, T={args.steps}, peers on {args.subset} systems"
    )
    probes = results["machine"]["cholesky_probe_us_sections"] = {}
    linear_system = bench_linear(args, results)
    probes["after linear"] = contention_probe_us()
    bench_nonlinear(args, results)
    probes["after nonlinear"] = contention_probe_us()
    bench_single(args, results)
    for section in ("linear", "nonlinear", "single"):
        add_speedups(results[section])
    results["bars"] = {
        r["variant"]: {"speedup": r["speedup_vs_filterpy"], "met": r["bar_met"]}
        for r in results["linear"]["rows"]
        if r.get("bar_required") and "bar_met" in r
    }
    profile_slow_paths(linear_system, results)
    bad = check_agreement(results)
    results["agreement_ok"] = not bad
    results["agreement_failures"] = bad
    results["machine"]["load_average_end"] = list(os.getloadavg())
    results["machine"]["cholesky_probe_us_end"] = contention_probe_us()
    results["wall_time_s"] = time.perf_counter() - started

    print(
        f"torch.set_num_threads({args.threads}); {results['machine']['cpu_model']}; "
        f"looped peers (filterpy, pykalman) timed on {args.subset} systems and scaled linearly to B={args.batch}.\n"
    )
    print(render_tables(results))
    print()
    for name, info in results["bars"].items():
        print(
            f"{SPEEDUP_BAR:g}x bar, filterkit {name}: {_fmt_ratio(info['speedup'])} -> {'met' if info['met'] else 'NOT MET'}"
        )
    for name, text in results.get("profiles", {}).items():
        print(f"\nprofile of filterkit {name} (below the bar):\n{text}")
    if _contended(results["machine"]):
        probes = " / ".join(f"{p:.0f}" for p in _probes(results["machine"]))
        print(
            f"WARNING: thread contention: a 4x4 Cholesky took {probes} µs (start / sections / end) with "
            f"{args.threads} torch threads (a few µs when idle); the machine is shared, torch timings are inflated"
        )
    dyn = results["dynamax"]
    if dyn["status"] != "ok":
        print(f"dynamax: {dyn['status']}: {dyn['reason']}")
    write_atomic(args.output, json.dumps(results, indent=2) + "\n")
    log(f"wrote {args.output} ({results['wall_time_s']:.0f} s)")
    if args.write_docs:
        write_atomic(args.docs, render_docs(results))
        log(f"wrote {args.docs}")
    if bad:
        print(
            f"\nAGREEMENT FAILURE (tolerance {AGREEMENT_TOL:g}):\n  " + "\n  ".join(bad),
            file=sys.stderr,
        )
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
