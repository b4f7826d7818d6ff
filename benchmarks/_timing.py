"""The shared timing harness of the benchmark scripts.

Everything here is independent of what is timed: the machine's description, contention probes
(how busy the shared CPUs were), operator counts, best-of-N and interleaved timing, CUDA
synchronisation, profiles and atomic writes. The peers live in ``speed/*_peers.py`` and
``speed/dynamax_*.py``, the report text in ``speed/*_report.py`` and ``speed/templates/``.
"""

from __future__ import annotations

import cProfile
import io
import json
import math
import os
import platform
import pstats
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

# A probe above this many µs means a descheduled worker thread held up a parallel region.
CONTENTION_WARN_US = 200.0


# --------------------------------------------------------------------------------------------
# Logging and the run's deadline
# --------------------------------------------------------------------------------------------


def logger(tag: str, *, clock: bool) -> Callable[[str], None]:
    """``log(message)`` to stderr as ``[tag] message`` (with the seconds since now if ``clock``)."""
    start = time.perf_counter()

    def log(message: str) -> None:
        prefix = f"[{tag} {time.perf_counter() - start:5.0f} s]" if clock else f"[{tag}]"
        print(f"{prefix} {message}", file=sys.stderr, flush=True)

    return log


class Deadline:
    """Wall-clock budget of a whole run, shared out between its phases."""

    def __init__(self, total_s: float) -> None:
        self.start = time.perf_counter()
        self.total_s = total_s

    def elapsed(self) -> float:
        return time.perf_counter() - self.start

    def left(self) -> float:
        return self.total_s - self.elapsed()


# --------------------------------------------------------------------------------------------
# The machine
# --------------------------------------------------------------------------------------------


def cpu_model() -> str:
    """The CPU's model name from /proc/cpuinfo ('unknown' where there is none)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return "unknown"


def machine_basics() -> dict:
    """CPU model, logical CPUs and platform string (the part every benchmark records)."""
    return {
        "cpu_model": cpu_model(),
        "logical_cpus": os.cpu_count(),
        "platform": platform.platform(),
    }


def cholesky_probe_us() -> float:
    """Best time of one 4x4 Cholesky factorisation (µs): a few µs on an idle machine.

    With several torch threads and another process holding a core, every parallel region (a LAPACK
    call among them) can wait milliseconds for a descheduled worker thread; this shows it.
    """
    import torch

    matrix = torch.eye(4, dtype=torch.float64).unsqueeze(0)
    torch.linalg.cholesky(matrix)
    runs = []
    for _ in range(20):
        start = time.perf_counter()
        torch.linalg.cholesky(matrix)
        runs.append(time.perf_counter() - start)
    return 1e6 * min(runs)


def softmax_probe_us() -> float:
    """Best time (µs) of a softmax over a 64x256 tensor: tens of µs on an idle machine.

    With several torch threads and other processes on the cores, a parallel region can wait
    milliseconds for a descheduled worker thread; a large value flags a contended run.
    """
    import torch

    x = torch.randn(64, 256)
    runs = []
    for _ in range(30):
        start = time.perf_counter()
        x.softmax(-1)
        runs.append(time.perf_counter() - start)
    return 1e6 * min(runs)


def wait_until_idle(
    limit_s: float, log: Callable[[str], None], *, checks: int = 3, every_s: float = 5.0
) -> float:
    """Wait (at most ``limit_s``) for ``checks`` consecutive uncontended probes; returns seconds waited."""
    start = time.perf_counter()
    good = 0
    while time.perf_counter() - start < limit_s:
        good = good + 1 if cholesky_probe_us() < CONTENTION_WARN_US else 0
        if good >= checks:
            break
        time.sleep(every_s)
    waited = time.perf_counter() - start
    state = "idle" if good >= checks else "gave up, still busy"
    log(f"waited {waited:.0f} s for an idle machine ({state})")
    return waited


# --------------------------------------------------------------------------------------------
# CUDA
# --------------------------------------------------------------------------------------------


def cuda_device() -> str | None:
    """The name of CUDA device 0, or None where torch sees no CUDA device."""
    import torch

    if not torch.cuda.is_available():
        return None
    return torch.cuda.get_device_name(0)


def synchronized(fn: Callable[[], object], device) -> Callable[[], object]:
    """``fn`` followed by a synchronisation of ``device`` (CUDA kernels run asynchronously)."""
    import torch

    if getattr(device, "type", str(device)).split(":")[0] != "cuda":
        return fn

    def call():
        result = fn()
        torch.cuda.synchronize(device)
        return result

    return call


# --------------------------------------------------------------------------------------------
# Counting and timing
# --------------------------------------------------------------------------------------------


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
    cpu: list[float] = []  # process CPU time, all threads: how much waiting was in a run
    for _ in range(max_repeats):
        start, start_cpu = time.perf_counter(), time.process_time()
        result = fn()
        runs.append(time.perf_counter() - start)
        cpu.append(time.process_time() - start_cpu)
        if len(runs) >= 2 and sum(runs) > budget_s:
            break
        if len(runs) >= repeats and sum(runs) >= min_total_s:
            break
    timing = {"best_s": min(runs), "median_s": statistics.median(runs), "runs_s": runs}
    timing["cpu_s"] = cpu
    return timing, result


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

    One warm-up call each (unless ``warmup`` is false); then rounds until ``max_rounds``, or until
    the next round (predicted from the last one) would end past ``budget_s`` once ``min_rounds``
    are done. Each call returns a result with a ``step_time_s`` (the library's own timing).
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


def rel_diff(value, reference) -> float:
    """max |value - reference| / max |reference| (normwise: entries near zero do not blow it up)."""
    import numpy as np

    value, reference = np.asarray(value, dtype=float), np.asarray(reference, dtype=float)
    if value.shape != reference.shape:
        raise ValueError(f"shape mismatch: {value.shape} vs {reference.shape}")
    return float(np.abs(value - reference).max() / np.abs(reference).max())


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
# Files
# --------------------------------------------------------------------------------------------


def write_atomic(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file beside it and a rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as handle:
            handle.write(text)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_json(path: Path, payload: object, *, newline: bool = True) -> None:
    """``payload`` as indented JSON, atomically (with a final newline unless told otherwise)."""
    write_atomic(path, json.dumps(payload, indent=2) + ("\n" if newline else ""))


def shown_path(path: str | Path, root: Path) -> str:
    """``path`` relative to ``root`` when inside it: no machine path in results or docs."""
    try:
        return str(Path(path).resolve().relative_to(root))
    except ValueError:
        return str(path)
