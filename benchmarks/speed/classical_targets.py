"""The speed targets of the classical filters, judged on a run's rows (no timing of their own).

(1) At B = 1024, T = 200: filterkit's KF, EKF and UKF on the linear task and EKF and UKF on the
    pendulum at least as fast as dynamax's ``jit(vmap(...))`` filters (time ratio <= 1).
(2) One system: the KF faster than filterpy per step (< 1) and within 2x of dynamax's ``jit``
    (<= 2); the pendulum EKF and UKF faster than filterpy's (< 1).
(4) Every filterkit row agrees with filterpy to 1e-9 relative.
Cold calls (a new filter with new parameter values at every call, built outside the timed call):
(1) at B = 1024 the KF and EKF on the linear task and the EKF and UKF on the pendulum at least as
    fast as dynamax's ``jit(vmap(...))`` with the new parameters passed as jit arguments;
(2) one system: the KF and the pendulum EKF and UKF faster than filterpy (a new filterpy filter
    per system is its textbook loop, so its warm row is its cold one).
(Target 3, α-MDF against the dEKF, is amdf_speed.py's.)

The verdict is taken from the default filters (``make_filter``); the compiled pendulum filters
(``compile=True``) are judged the same way but stated apart.
"""

from __future__ import annotations

from .dynamax_peer import COLD
from .report_format import fmt_fraction, fmt_ms, fmt_us, markdown_table, text
from .rows import AGREEMENT_TOL, find, worst_agreement

_DYNAMAX_BATCH = {
    "kf": "dynamax lgssm_filter (jit + vmap)",
    "ekf": "dynamax extended_kalman_filter (jit + vmap)",
    "ukf": "dynamax unscented_kalman_filter (jit + vmap)",
}
_DYNAMAX_ONE = {"kf": "dynamax lgssm_filter (jit)"}
_FILTERPY = {
    "kf": "filterpy KalmanFilter",
    "ekf": "filterpy ExtendedKalmanFilter",
    "ukf": "filterpy UnscentedKalmanFilter",
}
_LABEL = {"kf": "KF", "ekf": "EKF", "ukf": "UKF"}
_PEER_SHOWN = {
    "dynamax lgssm_filter (jit + vmap)": "dynamax `jit(vmap(lgssm_filter))`",
    "dynamax extended_kalman_filter (jit + vmap)": "dynamax `jit(vmap(extended_kalman_filter))`",
    "dynamax unscented_kalman_filter (jit + vmap)": "dynamax `jit(vmap(unscented_kalman_filter))`",
    "dynamax lgssm_filter (jit)": "dynamax `jit(lgssm_filter)`",
}


def _specs(batch: int, *, compiled: bool) -> list[dict]:
    """(number, label, section, filterkit row, peer row, bar, strict) of every target."""
    suffix = " (compile=True)" if compiled else ""
    specs = []
    if not compiled:
        for kind in ("kf", "ekf", "ukf"):
            specs.append(
                (
                    "1",
                    f"{_LABEL[kind]}, constant velocity, B = {batch}",
                    "linear",
                    kind,
                    _DYNAMAX_BATCH[kind],
                    1.0,
                    False,
                )
            )
    for kind in ("ekf", "ukf"):
        specs.append(
            (
                "1",
                f"{_LABEL[kind]}, pendulum, B = {batch}",
                "nonlinear",
                kind + suffix,
                _DYNAMAX_BATCH[kind],
                1.0,
                False,
            )
        )
    if not compiled:
        specs.append(("2", "KF, one system", "single", "kf", _FILTERPY["kf"], 1.0, True))
        specs.append(("2", "KF, one system", "single", "kf", _DYNAMAX_ONE["kf"], 2.0, False))
    for kind in ("ekf", "ukf"):
        specs.append(
            (
                "2",
                f"{_LABEL[kind]}, pendulum, one system",
                "single_pendulum",
                kind + suffix,
                _FILTERPY[kind],
                1.0,
                True,
            )
        )
    keys = ("number", "label", "section", "variant", "peer", "bar", "strict")
    return [dict(zip(keys, spec)) for spec in specs]


def _cold_specs(batch: int) -> list[dict]:
    """The cold targets: the rows' names with ' (cold)', against dynamax's cold rows (B = batch)
    and filterpy's (one system: it makes a new filter per system already)."""
    specs = [
        (
            "1",
            f"{_LABEL[kind]}, {where}, B = {batch}",
            section,
            kind + COLD,
            _DYNAMAX_BATCH[kind] + COLD,
            1.0,
            False,
        )
        for section, where, kinds in (
            ("linear", "constant velocity", ("kf", "ekf")),
            ("nonlinear", "pendulum", ("ekf", "ukf")),
        )
        for kind in kinds
    ]
    specs += [
        (
            "2",
            f"{_LABEL[kind]}, {where}, one system",
            section,
            kind + COLD,
            _FILTERPY[kind],
            1.0,
            True,
        )
        for section, where, kinds in (
            ("single", "constant velocity", ("kf",)),
            ("single_pendulum", "pendulum", ("ekf", "ukf")),
        )
        for kind in kinds
    ]
    keys = ("number", "label", "section", "variant", "peer", "bar", "strict")
    return [dict(zip(keys, spec)) for spec in specs]


def judge(results: dict, *, compiled: bool = False, cold: bool = False) -> list[dict]:
    """Every target with its measured times, ratio and verdict ('met', 'not met', 'not measured');
    ``cold``: the cold-call targets."""
    batch = results["config"]["batch"]
    out = []
    for spec in _cold_specs(batch) if cold else _specs(batch, compiled=compiled):
        section = results.get(spec["section"])
        name = f"filterkit {spec['variant']}"
        mine, peer = find(section, name), find(section, spec["peer"])
        present = any(r["name"] == name for r in (section or {}).get("rows", []))
        if (compiled or cold) and not present:
            continue  # a row the run did not have (an older run, --skip-compile)
        entry = {**spec, "filterkit": name, "one_system": spec["section"].startswith("single")}
        entry["filterkit_row"], entry["peer_row"] = mine, peer
        if mine is None or peer is None:
            entry["verdict"] = "failed" if present and mine is None else "not measured"
        else:
            ratio = mine["total_ms"] / peer["total_ms"]
            met = ratio < spec["bar"] if spec["strict"] else ratio <= spec["bar"]
            entry.update(ratio=ratio, verdict="met" if met else "not met")
        out.append(entry)
    return out


def for_json(entries: list[dict]) -> list[dict]:
    """``judge``'s entries with the two rows' times in place of the rows."""
    out = []
    for entry in entries:
        compact = {k: v for k, v in entry.items() if not k.endswith("_row")}
        for key in ("filterkit", "peer"):
            row = entry.get(f"{key}_row")
            if row is not None:
                compact[f"{key}_ms"], compact[f"{key}_us_per_step"] = (
                    row["total_ms"],
                    row["per_step_us"],
                )
        out.append(compact)
    return out


def judge_agreement(results: dict) -> dict:
    worst = worst_agreement(results, cuda=True)
    return {"worst": worst, "tol": AGREEMENT_TOL, "met": worst <= AGREEMENT_TOL}


def _time(entry: dict, key: str) -> str:
    row = entry.get(f"{key}_row")
    if row is None:
        return "failed" if key == "filterkit" and entry["verdict"] == "failed" else "not measured"
    if entry["one_system"]:
        shown = f"{fmt_us(row['per_step_us'])} µs per step"
    else:
        shown = f"{fmt_ms(row['total_ms'])} ms"
    # compile=True, or the host path's JIT (a configuration compiled earlier in the run: none)
    if key == "filterkit" and row.get("compile_s", 0.0) >= 0.05:
        shown += f" (+{row['compile_s']:.1f} s compile)"
    return shown


def _table(entries: list[dict]) -> str:
    rows = []
    for e in entries:
        bar = f"{'<' if e['strict'] else '<='} {e['bar']:g}"
        peer = _PEER_SHOWN.get(e["peer"], e["peer"])
        verdict = {"met": "met", "not met": "**not met**"}.get(e["verdict"], e["verdict"])
        ratio = fmt_fraction(e["ratio"]) if "ratio" in e else ""
        rows.append(
            [
                f"({e['number']}) {e['label']}",
                _time(e, "filterkit"),
                f"{peer}: {_time(e, 'peer')}",
                ratio,
                bar,
                verdict,
            ]
        )
    head = ["target", "filterkit", "peer", "filterkit / peer", "required", "verdict"]
    return markdown_table(head, rows, align="---|---:|---|---:|---|---|")


def _warm_of(results: dict, entry: dict, key: str) -> dict | None:
    """The warm row beside a cold target's row (the same name without ' (cold)')."""
    name = entry["filterkit"] if key == "filterkit" else entry["peer"]
    return find(results.get(entry["section"]), name.removesuffix(COLD))


def _cold_table(results: dict, entries: list[dict]) -> str:
    """Warm and cold side by side, each as filterkit's time over the peer's of the same run."""
    rows = []
    for e in entries:
        cells = [f"({e['number']}) {e['label']}"]
        ratios = []
        for key in ("filterkit", "peer"):
            warm, cold = _warm_of(results, e, key), e.get(f"{key}_row")
            cells.append(" / ".join(_shown_time(r, e["one_system"]) for r in (warm, cold)))
            ratios.append((warm, cold))
        (mine_warm, mine_cold), (peer_warm, peer_cold) = ratios
        for mine, peer in ((mine_warm, peer_warm), (mine_cold, peer_cold)):
            ratio = mine["total_ms"] / peer["total_ms"] if mine and peer else None
            cells.append("" if ratio is None else fmt_fraction(ratio))
        verdict = {"met": "met", "not met": "**not met**"}.get(e["verdict"], e["verdict"])
        cells += [f"{'<' if e['strict'] else '<='} {e['bar']:g}", verdict]
        rows.append(cells)
    head = [
        "target (cold)",
        "filterkit warm / cold",
        "peer warm / cold",
        "warm ratio",
        "cold ratio",
        "required (cold)",
        "verdict",
    ]
    return markdown_table(head, rows, align="---|---:|---:|---:|---:|---|---|")


def _shown_time(row: dict | None, one_system: bool) -> str:
    if row is None:
        return "n/a"
    return (
        f"{fmt_us(row['per_step_us'])} µs/step" if one_system else f"{fmt_ms(row['total_ms'])} ms"
    )


def render_targets(results: dict) -> str:
    """The targets section of docs/performance.md (ends with a blank line)."""
    cfg = results["config"]
    parts = [
        text(
            "performance.md",
            "targets",
            batch=cfg["batch"],
            steps=cfg["steps"],
            tol=f"{AGREEMENT_TOL:g}",
        ),
        _table(judge(results)),
    ]
    compiled = judge(results, compiled=True)
    if compiled:
        parts += [text("performance.md", "targets_compiled"), _table(compiled)]
    cold = judge(results, cold=True)
    if cold:
        parts += [text("performance.md", "targets_cold"), _cold_table(results, cold)]
    agreement = judge_agreement(results)
    cuda = (results.get("cuda") or {}).get("status") == "ok"
    parts.append(
        text(
            "performance.md",
            "agreement_line",
            agreement_scope=" (CPU and CUDA)" if cuda else "",
            worst=f"{agreement['worst']:.0e}",
            tol=f"{AGREEMENT_TOL:g}",
            verdict="met" if agreement["met"] else "**not met**",
        )
    )
    return "\n\n".join(parts) + "\n\n"
