"""cProfile of the linear filterkit variants that miss the speed-up bar (kept in the JSON/docs)."""

from __future__ import annotations

from collections.abc import Callable

from _timing import profile_top

from .filterkit_rows import filterkit_variants, run_filterkit
from .rows import SPEEDUP_BAR
from .systems import LinearSystem


def profile_slow_paths(system: LinearSystem, results: dict, log: Callable[[str], None]) -> None:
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
