"""Where an α-MDF or dEKF call spends its time: torch.profiler top operators and a per-part
breakdown from forward hooks (used where a target is missed)."""

from __future__ import annotations

import time
from collections.abc import Callable
from contextlib import contextmanager

import torch


def profile_ops(call: Callable[[], object], top: int = 10) -> dict:
    """torch.profiler of one call (the quieter of two): the top aten operators by self CPU time."""
    from torch.profiler import ProfilerActivity, profile

    best = None
    for _ in range(2):  # the quieter of two calls
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            call()
        averages = prof.key_averages()
        total = sum(e.self_cpu_time_total for e in averages)
        if best is None or total < best[1]:
            best = (averages, total)
    averages, total = best
    events = sorted(
        (e for e in averages if e.key.startswith("aten::")),
        key=lambda e: e.self_cpu_time_total,
        reverse=True,
    )
    return {
        "total_self_cpu_ms": total / 1e3,
        "top": [
            {
                "op": e.key,
                "self_cpu_ms": e.self_cpu_time_total / 1e3,
                "share": e.self_cpu_time_total / total,
                "calls": e.count,
            }
            for e in events[:top]
        ],
    }


def module_groups(entry: dict) -> dict[str, list[torch.nn.Module]]:
    """The parts of a filter to time, by role (disjoint: no module is inside another)."""
    model = entry["model"]
    if entry["kind"] == "amdf":
        process = model.process_model
        # The last layer runs through its parts (only the last token is computed): hook those.
        last = list(process.layers[-1].children())
        parts = [process.state_embed, *process.layers[:-1], *last, process.final_norm, process.head]
        if process.action_embed is not None:
            parts.append(process.action_embed)
        return {
            "encoders": list(model.encoders.values()),
            "process model": parts,
            "attention gain": [model.gain],
            "decoder": [model.decoder],
            "auxiliary": [model.auxiliary],
        }
    flt = model.filter
    # LearnedSensor.encode calls its parts directly (not through __call__): hook the parts.
    encoder_parts = [
        part
        for sensor in flt.encoders.values()
        for part in (*sensor.encoder.children(), sensor.noise)
    ]
    return {
        "encoders": encoder_parts,
        "prediction (process model + Jacobian)": [flt.prediction],
        "update (Kalman gain, h + Jacobian)": [flt.update],
    }


@contextmanager
def timed_groups(groups: dict[str, list[torch.nn.Module]], totals: dict[str, float]):
    """Forward hooks adding each group's wall time (outermost hooked calls only) into ``totals``."""
    handles, depth, starts = [], [0], {}

    def pre(module, _args):
        depth[0] += 1
        if depth[0] == 1:
            starts[id(module)] = time.perf_counter()

    def post_for(group):
        def post(module, _args, _out):
            if depth[0] == 1:
                totals[group] += time.perf_counter() - starts.pop(id(module))
            depth[0] -= 1

        return post

    for group, modules in groups.items():
        totals.setdefault(group, 0.0)
        for module in modules:
            handles.append(module.register_forward_pre_hook(pre))
            handles.append(module.register_forward_hook(post_for(group)))
    try:
        yield totals
    finally:
        for handle in handles:
            handle.remove()


def module_breakdown(entry: dict, call: Callable[[], object], repeats: int = 2) -> dict:
    """Shares of one call's wall time by part (best of ``repeats`` calls); the rest is 'other'."""
    best = None
    for _ in range(repeats):
        totals: dict[str, float] = {}
        with timed_groups(module_groups(entry), totals):
            start = time.perf_counter()
            call()
            wall = time.perf_counter() - start
        if best is None or wall < best[0]:
            best = (wall, totals)
    wall, totals = best
    shares = {k: v / wall for k, v in totals.items()}
    shares["other (loop, window, checks, belief maths)"] = max(0.0, 1.0 - sum(shares.values()))
    return {"wall_s": wall, "shares": shares}
