"""The filterkit side of the classical benchmark: the variants, their timing and their rows."""

from __future__ import annotations

import copy
import time
from collections.abc import Callable

import torch
from _timing import count_ops_per_step, synchronized, time_best

from filterkit.beliefs import Gaussian
from filterkit.filter import Filter
from filterkit.registry import as_nonlinear, make_filter
from filterkit.updates import KalmanUpdate

from .dynamax_peer import COLD
from .rows import BAR_VARIANTS, agreement, error_row, make_row, result_arrays
from .systems import OPTIONS


def without_symbolic(model):
    """The same model without its symbolic form (a shallow copy: the same tensors), so that a
    filter over it runs the torch rules instead of the step compiled on the host."""
    clone = copy.copy(model)
    clone.symbolic_fn = None
    return clone


def filterkit_variants(
    task, *, linear: bool, compile_ukf: bool, compile_ekf: bool = False
) -> dict[str, tuple[Filter, str]]:
    """name -> (filter, which filterpy filter it is compared with).

    Linear task: ``make_filter('kf' | 'ekf' | 'ukf')``, the EKF over ``as_nonlinear`` models
    (autodiff Jacobians, one covariance per sequence), the UKF's sigma-point path over them, and
    that with ``compile=True``. Pendulum: the EKF and UKF (compiled on the host, the pendulum's
    models having a symbolic form), the same on the torch rules, and those with ``compile=True``.
    """
    variants: dict[str, tuple[Filter, str]] = {}
    if linear:
        variants["kf"] = (make_filter("kf", task, OPTIONS), "kf")
    ekf = make_filter("ekf", task, OPTIONS)
    variants["ekf"] = (ekf, "ekf")
    if linear:
        nonlinear_sensors = {name: as_nonlinear(s) for name, s in task.sensors.items()}
        variants["ekf (as_nonlinear, autodiff)"] = (
            Filter(as_nonlinear(task.process_model), nonlinear_sensors, update=KalmanUpdate()),
            "ekf",
        )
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
    if not linear:
        process = without_symbolic(task.process_model)
        plain = {name: without_symbolic(sensor) for name, sensor in task.sensors.items()}
        variants["ekf (torch rules)"] = (Filter(process, plain, update=KalmanUpdate()), "ekf")
        variants["ukf (torch rules)"] = (
            Filter(process, plain, update=ukf.update, prediction=ukf.prediction),
            "ukf",
        )
    if compile_ekf and not linear:
        variants["ekf (compile=True)"] = (
            Filter(
                ekf.process_model,
                dict(ekf.sensors),
                update=ekf.update,
                prediction=ekf.prediction,
                compile=True,
            ),
            "ekf",
        )
    if compile_ukf:
        compiled = Filter(
            process, sensors, update=ukf.update, prediction=ukf.prediction, compile=True
        )
        variants[f"ukf{suffix} (compile=True)"] = (compiled, "ukf")
    return variants


def runs_on_host(filt: Filter, observations, initial, actions) -> bool:
    """Whether ``filt`` takes the compiled host path on these inputs (its first call compiles)."""
    with torch.no_grad():
        return filt.path(observations, initial=initial, actions=actions) == "host"


def run_filterkit(filt: Filter, observations, initial, actions=None):
    with torch.no_grad():
        return filt(observations, initial=initial, actions=actions)


def first_calls_s(call: Callable[[], object]) -> float:
    """The slower of two first calls of ``call`` (s): what they compile or build, timed apart."""
    firsts = []
    for _ in range(2):
        start = time.perf_counter()
        call()
        firsts.append(time.perf_counter() - start)
    return max(firsts)


def time_filterkit(
    filt: Filter,
    observations,
    initial,
    actions,
    repeats: int,
    budget_s: float,
    device: torch.device | None = None,
) -> tuple[dict, object]:
    """Timings of one filterkit variant over the whole batch (compile time apart when compiled)."""
    call = synchronized(lambda: run_filterkit(filt, observations, initial, actions), device)
    record: dict = {}
    compiled = filt.compile or runs_on_host(filt, observations, initial, actions)
    # The first calls compile (torch.compile; the host path's JIT, at the first call of a large
    # run or else the second) or make what a filter keeps for later calls of the same
    # configuration (the shared path's plan): the first two are timed apart.
    record["first_call_s"] = first_calls_s(call)
    # One warm-up call (for the compiled filter: a second call, in case of late recompiles).
    timing, result = time_best(
        call, repeats, warmup=1, budget_s=budget_s, min_total_s=1.0, max_repeats=4 * repeats
    )
    record.update(timing)
    if compiled:
        record["compile_s"] = max(record["first_call_s"] - record["best_s"], 0.0)
    return record, result


def time_cold(
    factory: Callable[[int], Filter],
    observations,
    initial,
    actions,
    repeats: int,
    budget_s: float,
    device: torch.device | None = None,
) -> tuple[dict, object]:
    """Timings of cold calls: each on a new filter, ``factory(i)`` with i = 1, 2, ... (new
    parameter values), built before the timed call. The first two calls (what a new structure
    builds once per process) are timed apart; the result is that of an untimed last call on a new
    filter with the run's own parameters (``factory(0)``), for the agreement."""
    # As many calls as a warm variant may get (time_filterkit), so best-of-N is the same N.
    count = 4 * repeats
    filters = iter([factory(i + 1).to(device or "cpu") for i in range(count + 2)])

    def call():
        filt = next(filters)  # built already: only the call is timed
        return synchronized(lambda: run_filterkit(filt, observations, initial, actions), device)()

    first_s = first_calls_s(call)
    timing, _ = time_best(
        call, repeats, warmup=0, budget_s=budget_s, min_total_s=1.0, max_repeats=count
    )
    timing["first_call_s"] = first_s
    last = factory(0).to(device or "cpu")
    return timing, run_filterkit(last, observations, initial, actions)


def on_device(system, batch: int, device: torch.device):
    """(observations, initial belief, actions) of ``system`` on ``device``."""
    initial = system.task.initial_belief(batch)
    initial = Gaussian(initial.mean.to(device), initial.covariance.to(device))
    observations = {k: v.to(device) for k, v in system.observations.items()}
    actions = None if system.actions is None else system.actions.to(device)
    return observations, initial, actions


def filterkit_rows(
    variants: dict[str, tuple[Filter, str]],
    system,
    reference: dict,
    *,
    batch: int,
    steps: int,
    subset: int,
    repeats: int,
    budget_s: float,
    log: Callable[[str], None],
    label: str,
    measured_on: str | None = "full batch",
    count_ops: bool = False,
    device: torch.device | None = None,
    keep: str | None = None,
    cold: dict[str, Callable[[int], Filter]] | None = None,
) -> tuple[list[dict], object]:
    """Time every variant on ``system``'s data (on ``device``, default CPU) and make its rows.

    ``cold`` maps a variant to a factory of new filters (new parameter values each): that variant
    also gets a row of cold calls, named with ' (cold)'. Returns the rows and the result of the
    variant named ``keep`` (None if not run).
    """
    device = torch.device("cpu") if device is None else device
    observations, initial, actions = on_device(system, batch, device)
    rows, kept = [], None
    for name, (filt, kind) in variants.items():
        log(f"{label}: filterkit {name}")
        optional = "(compile=True)" in name
        try:
            filt = filt.to(device)
            timing, result = time_filterkit(
                filt, observations, initial, actions, repeats, budget_s, device
            )
        except Exception as error:  # a failed compile must not hide the other numbers
            extra = {"optional": True} if optional else {}
            rows.append(error_row(f"filterkit {name}", kind, error, variant=name, **extra))
            log(f"  failed: {error}")
            continue
        means, covs = result_arrays(result, subset)
        extra: dict = {} if measured_on is None else {"measured_on": measured_on}
        extra["agreement"] = agreement(means, covs, reference[kind])
        if label == "linear":
            extra["bar_required"] = name in BAR_VARIANTS
        extra["first_call_s"] = timing["first_call_s"]
        if "compile_s" in timing:
            extra["compile_s"] = timing["compile_s"]
        if count_ops and not filt.compile:
            extra["aten_ops_per_step"] = count_ops_per_step(
                lambda: run_filterkit(filt, observations, initial, actions), steps
            )
        row = make_row(
            f"filterkit {name}", "filterkit", kind, timing, batch, steps, variant=name, **extra
        )
        if optional:
            row["optional"] = True
        rows.append(row)
        if name == keep:
            kept = result
        if name in (cold or {}):
            log(f"{label}: filterkit {name}, cold (a new filter each call)")
            timing, result = time_cold(
                cold[name], observations, initial, actions, repeats, budget_s, device
            )
            means, covs = result_arrays(result, subset)
            cold_extra = {} if measured_on is None else {"measured_on": measured_on}
            rows.append(
                make_row(
                    f"filterkit {name}{COLD}",
                    "filterkit",
                    kind,
                    timing,
                    batch,
                    steps,
                    variant=name,
                    cold=True,
                    agreement=agreement(means, covs, reference[kind]),
                    first_call_s=timing["first_call_s"],
                    **cold_extra,
                )
            )
    return rows, kept
