"""Rows of the classical benchmark's results: one dictionary per implementation and section.

A row holds the best and median time of the whole call (``total_ms``), per step and per step and
system, the implementation and filter kind (``kf``, ``ekf``, ``ukf``: what it is compared with),
its agreement with filterpy (max relative difference of means and covariances) and, after
``add_speedups``, its speed-up over filterpy's filter of the same kind. These are the JSON's rows
(schema 2; schema 1 had the same fields) that the report renders.
"""

from __future__ import annotations

import numpy as np
from _timing import rel_diff

AGREEMENT_TOL = 1e-9  # max relative difference to filterpy before the script fails
SPEEDUP_BAR = 100.0  # required speed-up over filterpy, linear case, B = 1024, T = 200
# The filterkit variants the speed-up bar applies to (the others are reported for context).
BAR_VARIANTS = ("kf", "ekf", "ukf")
# The sections of a run, in the order they are rendered and checked (CUDA ones are under "cuda").
SECTIONS = ("linear", "nonlinear", "single", "single_pendulum")


def make_row(
    name: str, implementation: str, kind: str, timing: dict, batch: int, steps: int, **extra
) -> dict:
    """A row from a timing (``best_s``, ``median_s``, ``runs_s``, ``cpu_s``) of the whole batch."""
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


def peer_row(name, implementation, kind, timing, subset, batch, steps, **extra) -> dict:
    """A peer timed on ``subset`` systems, scaled linearly to ``batch``."""
    scale = batch / subset
    scaled = {key: timing[key] * scale for key in ("best_s", "median_s")}
    scaled["runs_s"] = [r * scale for r in timing["runs_s"]]
    scaled["cpu_s"] = [r * scale for r in timing["cpu_s"]]
    return make_row(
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


def error_row(name: str, kind: str, error: BaseException, **extra) -> dict:
    """A filterkit variant that raised instead of returning (a failed compile, say)."""
    row = {"name": name, "implementation": "filterkit", "kind": kind}
    row["error"] = f"{type(error).__name__}: {error}"
    row.update(extra)
    return row


def agreement(means, covs, reference: tuple[np.ndarray, np.ndarray]) -> dict:
    """Max relative difference of ``means`` and ``covs`` to filterpy's (``reference``)."""
    return {"mean": rel_diff(means, reference[0]), "cov": rel_diff(covs, reference[1])}


def result_arrays(result, subset: int) -> tuple[np.ndarray, np.ndarray]:
    """The first ``subset`` systems' posterior means and covariances as float64 numpy (on CPU)."""
    means = result.means[:subset].detach().double().cpu().numpy()
    return means, result.covariances[:subset].detach().double().cpu().numpy()


def steady_state_step(result) -> int | None:
    """First step from which the (shared) posterior covariance stays bit-for-bit the same."""
    covs = result.covariances[0]
    same = (covs[1:] == covs[:-1]).flatten(1).all(dim=1).tolist()
    for t in range(len(same) - 1, -1, -1):
        if not same[t]:
            return t + 1 if t + 1 < len(same) else None
    return 0


def find(section: dict | None, name: str) -> dict | None:
    """The timed row called ``name`` in ``section`` (None if absent or failed)."""
    rows = (section or {}).get("rows", [])
    return next((r for r in rows if r["name"] == name and "total_ms" in r), None)


def add_speedups(section: dict, references: dict | None = None) -> None:
    """Speed-up of every row against filterpy's filter of the same kind, measured in this run.

    ``references`` (a section's rows) supplies the filterpy rows where ``section`` has none (the
    CUDA sections are compared with the CPU section's filterpy rows).
    """
    rows = section["rows"]
    refs = {r["kind"]: r for r in (references or rows) if r.get("reference")}
    for row in rows:
        ref = refs.get(row.get("kind"))
        if ref is None or "total_ms" not in row:
            continue
        row["speedup_vs_filterpy"] = ref["total_ms"] / row["total_ms"]
        row["speedup_reference"] = ref["name"]
        if row.get("bar_required"):
            row["bar_met"] = row["speedup_vs_filterpy"] >= SPEEDUP_BAR


def all_sections(results: dict):
    """(label, section) for every section of a run, the CUDA ones last."""
    for key in SECTIONS:
        if key in results:
            yield key, results[key]
    for key, section in (results.get("cuda", {}).get("sections") or {}).items():
        yield f"cuda {key}", section


def check_agreement(results: dict) -> list[str]:
    """Every filterkit row that differs from filterpy by more than AGREEMENT_TOL (and failed rows).

    A failed row marked ``optional`` (a variant a newer filterkit may not support yet) is reported
    in the tables but does not fail the run.
    """
    bad = []
    for label, section in all_sections(results):
        for row in section.get("rows", []):
            if row.get("implementation") != "filterkit":
                continue
            if "error" in row:
                if not row.get("optional"):
                    bad.append(f"{label}: {row['name']}: {row['error']}")
                continue
            agree = row["agreement"]
            if not max(agree["mean"], agree["cov"]) <= AGREEMENT_TOL:  # also catches NaN
                bad.append(
                    f"{label}: {row['name']}: mean {agree['mean']:.1e}, cov {agree['cov']:.1e}"
                )
    return bad


def worst_agreement(results: dict, *, cuda: bool = False) -> float:
    """The largest relative difference to filterpy of any filterkit row (CPU sections only
    unless ``cuda``); NaN if there is none."""
    sections = [s for label, s in all_sections(results) if cuda or not label.startswith("cuda")]
    return max(
        (
            max(r["agreement"]["mean"], r["agreement"]["cov"])
            for section in sections
            for r in section["rows"]
            if r.get("implementation") == "filterkit" and "agreement" in r
        ),
        default=float("nan"),
    )
