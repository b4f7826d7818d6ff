"""Controlled comparisons: the same task, data and models; only the update rule changes."""

from __future__ import annotations

import json
import math
import os
import tempfile
from dataclasses import asdict, dataclass
from pathlib import Path

import torch

from .metrics import chi2_bounds, mae, nees, rmse
from .registry import SAMPLING_FILTERS, FilterOptions, make_filter
from .result import FilterResult
from .sequences import Sequences
from .tasks import get_task
from .tasks.base import Task


@dataclass
class ComparisonRow:
    """One filter's scores: errors in the state's units, mean NEES against its 95% bounds."""

    filter: str
    rmse: float
    mae: float
    nees: float
    nees_low: float
    nees_high: float
    log_likelihood: float | None
    step_ms: float


@dataclass
class Comparison:
    task: str
    batch_size: int
    steps: int
    seed: int
    results: list[ComparisonRow]

    def to_dict(self) -> dict:
        return {
            "task": self.task,
            "batch_size": self.batch_size,
            "steps": self.steps,
            "seed": self.seed,
            "results": [asdict(r) for r in self.results],
        }

    def to_markdown(self) -> str:
        """A markdown table; NEES is marked when outside its 95% consistency interval."""
        lines = [
            f"Task `{self.task}`: {self.batch_size} sequences x {self.steps} steps, seed {self.seed}",
            "",
            "| filter | RMSE | MAE | NEES (95% bounds) | log-lik / step | ms / step |",
            "|---|---:|---:|---:|---:|---:|",
        ]
        for r in self.results:
            flag = "" if r.nees_low <= r.nees <= r.nees_high else " (!)"
            ll = "-" if r.log_likelihood is None else f"{r.log_likelihood:.3f}"
            lines.append(
                f"| {r.filter} | {r.rmse:.4f} | {r.mae:.4f} | {r.nees:.2f} [{r.nees_low:.2f}, {r.nees_high:.2f}]{flag} "
                f"| {ll} | {r.step_ms:.3f} |"
            )
        return "\n".join(lines)


def run_filter(name: str, task: Task, data: Sequences, options: FilterOptions) -> FilterResult:
    """Run the named filter on ``data``; sampling filters get a generator seeded by ``options.seed``."""
    flt = make_filter(name, task, options)
    kwargs = {}
    if name in SAMPLING_FILTERS:
        kwargs["generator"] = torch.Generator(device=data.states.device).manual_seed(options.seed)
    with torch.no_grad():
        return flt(data.observations, initial=task.initial, actions=data.actions, masks=data.masks, **kwargs)


def score(name: str, result: FilterResult, data: Sequences) -> ComparisonRow:
    low, high = chi2_bounds(data.states.shape[-1], data.batch_size * data.steps)
    try:
        mean_nees = float(nees(data.states, result.means, result.covariances).mean())
    except ValueError:
        # A collapsed (singular) posterior covariance, e.g. a degenerate particle set: the
        # filter claims certainty it does not have, which is infinitely inconsistent.
        mean_nees = math.inf
    ll = None
    if result.log_likelihood is not None:
        ll = float(result.log_likelihood.mean()) / data.steps
    return ComparisonRow(
        filter=name,
        rmse=float(rmse(result.means, data.states)),
        mae=float(mae(result.means, data.states)),
        nees=mean_nees,
        nees_low=float(low),
        nees_high=float(high),
        log_likelihood=ll if ll is None or math.isfinite(ll) else None,
        step_ms=1e3 * result.step_time_s,
    )


def compare(
    task: str | Task,
    filters: list[str],
    *,
    batch_size: int = 32,
    steps: int = 200,
    seed: int = 0,
    options: FilterOptions | None = None,
) -> tuple[Comparison, Sequences, dict[str, FilterResult]]:
    """Simulate ``batch_size`` sequences of ``task`` and run every filter on the same data."""
    task = get_task(task) if isinstance(task, str) else task
    options = options or FilterOptions(seed=seed)
    data = task.sample(batch_size, steps, seed=seed)
    outputs = {name: run_filter(name, task, data, options) for name in filters}
    rows = [score(name, out, data) for name, out in outputs.items()]
    return Comparison(task.name, batch_size, steps, seed, rows), data, outputs


def write_json_atomic(path: str | Path, payload: dict) -> None:
    """Write JSON through a temporary file and a rename, so a failure leaves no half-written file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as handle:
            json.dump(payload, handle, indent=2)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
