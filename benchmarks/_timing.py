"""What the benchmark scripts share: the CPU's name, operator counts, interleaved timing."""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable
from pathlib import Path


def cpu_model() -> str:
    """The CPU's model name from /proc/cpuinfo ('unknown' where there is none)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return "unknown"


def count_ops_per_step(fn: Callable[[], object], steps: int) -> float:
    """Aten operators dispatched per time step by ``fn()`` (kernel launches, roughly)."""
    from torch.utils._python_dispatch import TorchDispatchMode

    class Counter(TorchDispatchMode):
        count = 0

        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            Counter.count += 1
            return func(*args, **(kwargs or {}))

    with Counter():
        fn()
    return Counter.count / steps


def interleaved(
    calls: dict[str, Callable[[], object]],
    steps: int,
    *,
    max_rounds: int,
    min_rounds: int,
    budget_s: float,
    warmup: bool = True,
) -> dict[str, dict]:
    """Per-step times (s) of every call, round-robin, the order reversed every other round.

    One warm-up call each (unless ``warmup`` is false); then rounds until ``max_rounds``, or until the next round (predicted
    from the last one) would end past ``budget_s`` once ``min_rounds`` are done.
    """
    names = list(calls)
    for name in names if warmup else ():
        calls[name]()
    samples: dict[str, list[float]] = {name: [] for name in names}
    library: dict[str, list[float]] = {name: [] for name in names}
    start = time.perf_counter()
    last = 0.0
    for r in range(max_rounds):
        if r >= min_rounds and time.perf_counter() - start + last > budget_s:
            break
        begin = time.perf_counter()
        for name in names if r % 2 == 0 else names[::-1]:
            t0 = time.perf_counter()
            result = calls[name]()
            samples[name].append((time.perf_counter() - t0) / steps)
            library[name].append(float(result.step_time_s))
        last = time.perf_counter() - begin
    return {
        name: {
            "best_s": min(samples[name]),
            "median_s": statistics.median(samples[name]),
            "runs_s": samples[name],
            "library_step_time_s_best": min(library[name]),
        }
        for name in names
    }
