"""The paired benchmark's statistics and table (``benchmarks/paired_speed.py``): the pairs'
ratios, the median's distribution-free interval, the verdict, and the markdown rows."""

from __future__ import annotations

import math
import statistics

NAMES = {
    "kf": "KF, constant velocity",
    "ekf": "EKF, constant velocity",
    "pendulum-ekf": "EKF, pendulum",
    "pendulum-ukf": "UKF, pendulum",
}


def median_interval(values: list[float], level: float = 0.95) -> tuple[float, float]:
    """The distribution-free confidence interval of the median of ``values``: the order
    statistics (j, n + 1 - j) with the largest j whose binomial(n, 1/2) coverage is >= ``level``."""
    ordered = sorted(values)
    n = len(ordered)
    below = 0.0  # P(Binomial(n, 1/2) < j)
    j = 0
    for k in range(n // 2 + 1):
        tail = below + math.comb(n, k) / 2.0**n  # P(Bin <= k)
        if 1.0 - 2.0 * tail < level:
            break
        below, j = tail, k + 1
    if j == 0:
        return ordered[0], ordered[-1]
    return ordered[j - 1], ordered[n - j]


def verdict(interval: tuple[float, float]) -> str:
    """'met' (filterkit at least as fast, 95%), 'not met' or 'undecided', from the ratio's interval."""
    low, high = interval
    if high <= 1.0:
        return "met"
    if low > 1.0:
        return "not met"
    return "undecided"


def summarise(filterkit_s: list[float], dynamax_s: list[float]) -> dict:
    """The pairs' ratios (filterkit / dynamax), their median and its 95% interval, the share of
    pairs filterkit won and each side's median (ms)."""
    ratios = [a / b for a, b in zip(filterkit_s, dynamax_s)]
    interval = median_interval(ratios)
    return {
        "pairs": len(ratios),
        "median_ratio": statistics.median(ratios),
        "median_ratio_95": list(interval),
        "filterkit_faster_share": sum(r < 1.0 for r in ratios) / len(ratios),
        "filterkit_median_ms": 1e3 * statistics.median(filterkit_s),
        "dynamax_median_ms": 1e3 * statistics.median(dynamax_s),
        "filterkit_best_ms": 1e3 * min(filterkit_s),
        "dynamax_best_ms": 1e3 * min(dynamax_s),
        "verdict": verdict(interval),
    }


def table(runs: list[dict]) -> str:
    """The runs' rows as one markdown table (the run's label first)."""
    lines = [
        "| run | case (B = 1024, T = 200) | call | filterkit median (ms) | dynamax median (ms) | "
        "median of pair ratios [95%] | filterkit faster | page faults per call | verdict (<= 1) |",
        "|---|---|---|---:|---:|---:|---:|---:|---|",
    ]
    for run in runs:
        lines += [f"| {run['label']} {row}" for row in _rows(run)]
    return "\n".join(lines)


def _rows(run: dict) -> list[str]:
    lines = []
    for case, result in run["cases"].items():
        for mode in ("warm", "cold"):
            s = result[mode]
            low, high = s["median_ratio_95"]
            lines.append(
                f"| {NAMES[case]} | {mode} | {s['filterkit_median_ms']:.2f} | "
                f"{s['dynamax_median_ms']:.2f} | {s['median_ratio']:.2f} [{low:.2f}, {high:.2f}] | "
                f"{100 * s['filterkit_faster_share']:.0f}% of {s['pairs']} | "
                f"{s['filterkit_faults_median']:.0f} / {s['dynamax_faults_median']:.0f} | "
                f"{s['verdict']} |"
            )
    return lines
