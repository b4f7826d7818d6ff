"""dynamax as a peer of the classical benchmark: its jobs for a section, and rows from its output.

The jobs run in dynamax's own environment (``dynamax_env.run_worker`` with ``dynamax_worker.py``):
``lgssm_filter`` on the linear task, ``extended_kalman_filter`` and ``unscented_kalman_filter``
(``dynamax.nonlinear_gaussian_ssm``) on the linear task as a nonlinear model (f(x) = F x,
h(x) = H x) and on the pendulum (f(x, u) with the torque input). ``jit(vmap(...))`` over a batch,
``jit(...)`` alone for one system; float64; compile time reported apart. dynamax starts from the
distribution of x_0 before its first update, so it gets the prediction of filterkit's prior on
x_{-1} by the same filter (computed in numpy, untimed).
"""

from __future__ import annotations

from pathlib import Path

from .dynamax_env import run_worker
from .rows import agreement, make_row
from .systems import OPTIONS, PENDULUM, LinearSystem, PendulumSystem

FUNCTIONS = {
    "lgssm": "lgssm_filter",
    "ekf": "extended_kalman_filter",
    "ukf": "unscented_kalman_filter",
}
KINDS = {"lgssm": "kf", "ekf": "ekf", "ukf": "ukf"}  # the filterpy filter each is compared with


COLD = " (cold)"  # the suffix of a cold row's name: new parameter values at every call


def row_name(filter_name: str, *, batched: bool, cold: bool = False) -> str:
    """'dynamax lgssm_filter (jit + vmap)', 'dynamax extended_kalman_filter (jit)', ..., with
    ' (cold)' for new parameters at every call (passed as jit arguments)."""
    name = f"dynamax {FUNCTIONS[filter_name]} ({'jit + vmap' if batched else 'jit'})"
    return name + (COLD if cold else "")


def linear_jobs(system: LinearSystem, *, batched: bool, subset: int) -> tuple[dict, dict]:
    """The KF, EKF and UKF jobs on the constant-velocity task: (spec, arrays)."""
    m1, P1 = system.first_prediction()  # exact for all three on a linear model
    arrays = {"F": system.F, "H": system.H, "Q": system.Q, "R": system.R, "z": system.z}
    for kind in FUNCTIONS:
        arrays[f"m1.{kind}"], arrays[f"P1.{kind}"] = m1, P1
    jobs = [
        {"name": kind, "filter": kind, "batched": batched, "subset": subset, "cold": batched}
        for kind in FUNCTIONS
    ]
    return {"model": {"kind": "linear"}, "jobs": jobs}, arrays


def pendulum_jobs(system: PendulumSystem, *, batched: bool, subset: int) -> tuple[dict, dict]:
    """The EKF and UKF jobs on the pendulum (with its torque inputs): (spec, arrays)."""
    arrays = {"Q": system.Q, "R": system.R, "z": system.z, "u": system.u}
    arrays["m1.ekf"], arrays["P1.ekf"] = system.ekf_first_prediction()
    arrays["m1.ukf"], arrays["P1.ukf"] = system.ukf_first_prediction()
    jobs = [
        {"name": kind, "filter": kind, "batched": batched, "subset": subset, "cold": batched}
        for kind in ("ekf", "ukf")
    ]
    return {"model": {"kind": "pendulum", **PENDULUM}, "jobs": jobs}, arrays


def run_dynamax(
    python: Path, spec: dict, arrays: dict, *, repeats: int, timeout: float, no_dynamax: bool
) -> dict:
    """Run the jobs of ``spec`` (timed like filterkit: ``repeats`` calls, more while under 1 s)."""
    if no_dynamax:
        return {"status": "not run", "reason": "--no-dynamax"}
    spec = {
        **spec,
        "repeats": repeats,
        "max_repeats": 4 * repeats,
        "min_total_s": 1.0,
        "ukf": {"alpha": OPTIONS.alpha, "beta": OPTIONS.beta, "kappa": OPTIONS.kappa},
    }
    return run_worker(python, spec, arrays, timeout)


def dynamax_rows(
    result: dict, reference: dict, *, batch: int, steps: int, note: str | None = None
) -> list[dict]:
    """Rows of a worker run's jobs (``batch`` 1 for the unbatched ones), with their agreement.

    Also records, per job, the untimed agreement without dynamax's 1e-9 I boost.
    """
    if result.get("status") != "ok":
        return []
    rows, arrays = [], result["arrays"]
    for name, job in result["jobs"].items():
        kind = KINDS[job["filter"]]
        exact = agreement(
            arrays[f"{name}.exact_means"], arrays[f"{name}.exact_covs"], reference[kind]
        )
        job["agreement_without_boost"] = exact
        extra = {"note": note} if note else {}

        def row(timing: dict, prefix: str, is_cold: bool, **more) -> dict:
            """The row of the warm (prefix '') or cold (prefix 'cold_') timing of this job."""
            return make_row(
                row_name(job["filter"], batched=job["batched"], cold=is_cold),
                "dynamax",
                kind,
                timing,
                batch if job["batched"] else 1,
                steps,
                measured_on="full batch" if job["batched"] else "one system",
                compile_s=max(timing["first_call_s"] - timing["best_s"], 0.0),
                agreement=agreement(
                    arrays[f"{name}.{prefix}means"], arrays[f"{name}.{prefix}covs"], reference[kind]
                ),
                dynamax_function=FUNCTIONS[job["filter"]],
                **more,
                **extra,
            )

        rows.append(row(job, "", False, agreement_without_boost=exact))
        if job.get("cold"):
            rows.append(row(job["cold"], "cold_", True, cold=True))
    return rows


def summary(result: dict) -> dict:
    """What the JSON keeps of a worker run (no arrays)."""
    return {k: v for k, v in result.items() if k != "arrays"}


def merge_summaries(sections: dict[str, dict]) -> dict:
    """results['dynamax']: status 'ok' if any section ran, versions, and every section's runs."""
    ok = [s for s in sections.values() if s.get("status") == "ok"]
    merged: dict = {"status": "ok" if ok else "not run", "sections": sections}
    if ok:
        merged["versions"], merged["devices"] = ok[0].get("versions"), ok[0].get("devices")
    else:
        reasons = {s.get("reason") for s in sections.values() if s.get("reason")}
        merged["reason"] = "; ".join(sorted(reasons)) or "not run"
    failed = {k: s.get("reason") for k, s in sections.items() if s.get("status") == "failed"}
    if failed:
        merged["failed"] = failed
    return merged
