"""The markdown tables of the classical benchmark (printed after a run and put in the docs)."""

from __future__ import annotations

from .report_format import fmt_diff, fmt_ms, fmt_ratio, fmt_us, markdown_table
from .rows import SPEEDUP_BAR, find


def _name(row: dict) -> str:
    """The row's name, with its compile time when it has one."""
    if row.get("compile_s", 0.0) >= 0.05:  # a configuration compiled earlier in the run: none
        return row["name"] + f" (+{row['compile_s']:.1f} s compile)"
    return row["name"]


def _speedup(row: dict) -> str:
    if row.get("reference"):
        return "1x (reference)"
    return fmt_ratio(row.get("speedup_vs_filterpy"))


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
    rows = []
    for row in section["rows"]:
        if "error" in row:
            cells = [row["name"], "failed", "", "", "", "", row["error"][:80]]
            rows.append(cells + ([""] if with_bar else []))
            continue
        mean, cov = fmt_diff(row.get("agreement"))
        cells = [
            _name(row),
            fmt_ms(row["total_ms"]),
            fmt_us(row["per_step_us"]),
            _speedup(row),
            mean,
            cov,
            row.get("measured_on", ""),
        ]
        rows.append(cells + ([_bar_cell(row)] if with_bar else []))
    return markdown_table(head, rows)


def table_single(section: dict) -> str:
    head = [
        "implementation",
        "µs per step",
        "speed-up vs filterpy",
        "max rel. diff. (means / covs)",
        "aten ops per step",
    ]
    rows = []
    for row in section["rows"]:
        if "error" in row:
            rows.append([row["name"], "failed", "", row["error"][:80], ""])
            continue
        agreement = row.get("agreement")
        diff = (
            f"{agreement['mean']:.1e} / {agreement['cov']:.1e}"
            if agreement
            else ("(reference)" if row.get("reference") else "")
        )
        ops = f"{row['aten_ops_per_step']:.0f}" if "aten_ops_per_step" in row else ""
        rows.append([_name(row), fmt_us(row["per_step_us"]), _speedup(row), diff, ops])
    return markdown_table(head, rows)


def table_scaling(scaling: list[dict]) -> str:
    rows = []
    for s in scaling:
        sizes = " and ".join(str(n) for n in s["sizes"])
        per = " and ".join(f"{v:.2f}" for v in s["per_system_ms"])
        rows.append([s["filter"], sizes, per, f"{s['ratio']:.2f}"])
    return markdown_table(["peer", "systems", "ms per system", "ratio (larger / smaller)"], rows)


def section_title(key: str, cfg: dict) -> str:
    batch, steps = cfg["batch"], cfg["steps"]
    return {
        "linear": f"Linear: constant velocity, B = {batch}, T = {steps}, 4-d state, float64",
        "nonlinear": f"Nonlinear: pendulum, B = {batch}, T = {steps}, 2-d state, float64",
        "single": f"One system: B = 1, T = {steps} (constant velocity)",
        "single_pendulum": f"One system: B = 1, T = {steps} (pendulum, torque input)",
    }[key]


def table_cuda(section: dict, cpu_section: dict | None, *, single: bool) -> str:
    """filterkit on CUDA: time, the same row's CPU time over it, and the agreement."""
    head = [
        "implementation",
        "µs per step" if single else "whole batch (ms)",
        "CPU time / CUDA time (same row)",
        "speed-up vs filterpy (CPU)",
        "max rel. diff. (means / covs)",
    ]
    rows = []
    for row in section["rows"]:
        if "error" in row:
            rows.append([row["name"], "failed", "", "", row["error"][:80]])
            continue
        cpu = find(cpu_section, row["name"])
        versus = fmt_ratio(cpu["total_ms"] / row["total_ms"]) if cpu else "n/a"
        agreement = row["agreement"]
        rows.append(
            [
                _name(row),
                fmt_us(row["per_step_us"]) if single else fmt_ms(row["total_ms"]),
                versus,
                fmt_ratio(row.get("speedup_vs_filterpy")),
                f"{agreement['mean']:.1e} / {agreement['cov']:.1e}",
            ]
        )
    return markdown_table(head, rows)


def render_cuda(results: dict) -> str:
    """The CUDA tables ('' where the run has none)."""
    cuda = results.get("cuda") or {}
    if cuda.get("status") != "ok":
        return ""
    cfg, parts = results["config"], []
    for key, section in cuda["sections"].items():
        single = key.startswith("single")
        parts += [
            f"### On CUDA ({cuda['device']}): {section_title(key, cfg)}",
            table_cuda(section, results.get(key), single=single),
            "",
        ]
    return "\n".join(parts).rstrip("\n")


def render_tables(results: dict) -> str:
    cfg = results["config"]
    parts = [
        f"### {section_title('linear', cfg)}",
        table_batch(results["linear"], with_bar=True),
        "",
        f"### {section_title('nonlinear', cfg)}",
        table_batch(results["nonlinear"], with_bar=False),
        "",
        f"### {section_title('single', cfg)}",
        table_single(results["single"]),
        "",
    ]
    if "single_pendulum" in results:
        parts += [
            f"### {section_title('single_pendulum', cfg)}",
            table_single(results["single_pendulum"]),
            "",
        ]
    parts += [
        "### Linear scaling of the looped peers (per-system time at two subset sizes)",
        table_scaling(results["linear"]["scaling"]),
    ]
    cuda = render_cuda(results)
    if cuda:
        parts += ["", cuda]
    return "\n".join(parts)
