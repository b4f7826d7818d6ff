#!/usr/bin/env python
"""Inference time per step of α-MDF (CPU preset) against the dEKF, DPF and dEnKF, in one run.

The question this answers: on the soft robot's interfaces (7-d tip pose, 30-d IMU vector, 40-d
pneumatic actions), how much slower per time step is α-MDF at ``AlphaMDFConfig.cpu`` than a dEKF
over a learned process model of comparable size, and how much does going from one modality to
three cost? The paper (Liu et al.) reports dEKF 0.047 s, DPF 0.060 s, α-MDF 0.063 s with one
modality and 0.091 s with two or more, so the targets are the paper's ratios:

* α-MDF / dEKF            <= 0.063 / 0.047 = 1.34   (one modality, the IMU)
* α-MDF 3 mod. / 1 mod.   <= 0.091 / 0.063 = 1.44

Method: untrained weights (timing only), float32, ``eval()``, ``torch.no_grad()``, batch 1
(T = 16 steps per call) and batch 32 (T = 8). A sample is one whole sequence call (encoders,
filtering, decoding: what a user pays) divided by T. All filters of a batch size are timed
round-robin, interleaved (the order reversed every other round), so that the numerator and the
denominator of every ratio see the same machine load; a ratio is best / best (median / median
and the median of per-round ratios are recorded too). The three-modality α-MDF runs twice: with
two extra *vector* modalities (256-d, the CPU preset's image-feature width) standing in for RGB
and depth features -- the configuration the target is judged on -- and with 64x64 RGB and depth
images through the preset's small CNN encoder, for context.

Two passes: ``torch.set_num_threads(2)`` (the stated setting, judged) and one thread (run first, a
cross-check: on a machine whose cores are shared with other processes, every parallel region of a
two-thread run can wait milliseconds for a descheduled worker thread, at random, so two-thread
ratios swing from run to run; one thread has no such waits).

Where a target is missed the script profiles (torch.profiler top operators and a per-module
breakdown from forward hooks, one thread) and times what-ifs against the dEKF: config options that
need no library change (``stochastic='dropout'`` or ``None``).

    python benchmarks/amdf_speed.py            # benchmarks/results/amdf_speed.json + docs/performance-amdf.md
    python benchmarks/amdf_speed.py --quick    # 2 rounds, one pass, no profile or what-ifs (smoke test)
    python benchmarks/amdf_speed.py --docs-only  # docs/performance-amdf.md from the saved JSON

A deadline (``--budget-s``, 130 s by default) cuts rounds and optional phases short on a slow or
busy machine, so the whole run stays under 3 minutes.
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import statistics
import sys
import time
from collections.abc import Callable
from contextlib import contextmanager
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from _timing import count_ops_per_step, cpu_model, interleaved  # noqa: E402

from filterkit.amdf import AlphaMDFConfig, make_latent_filter  # noqa: E402
from filterkit.atomic import atomic_path, write_json_atomic  # noqa: E402
from filterkit.beliefs import Gaussian  # noqa: E402
from filterkit.differentiable import LearnedSetup, build_learned_filter  # noqa: E402

DEFAULT_JSON = ROOT / "benchmarks" / "results" / "amdf_speed.json"
DEFAULT_DOCS = ROOT / "docs" / "performance-amdf.md"
COMMAND = "python benchmarks/amdf_speed.py"

# The soft robot's interfaces (design.md, docs/softrobot.md).
STATE_DIM, IMU_DIM, ACTION_DIM = 7, 30, 40
FEATURE_DIM = 256  # stand-in RGB / depth feature vectors: the CPU preset's image_features width
IMAGE_SIZE = 64
DEKF_HIDDEN = (96, 96)  # learned residual MLP [x, a] (47) -> 96 -> 96 -> 7: ~14.6k weights
BATCHES = ((1, 16), (32, 8))  # (batch size, steps per call)
STATED_THREADS = 2

PAPER_S = {"dekf": 0.047, "dpf": 0.060, "amdf-imu": 0.063, "amdf-3": 0.091}
TARGETS = {
    "amdf_vs_dekf": {
        "numerator": "amdf-imu",
        "denominator": "dekf",
        "paper_ratio": PAPER_S["amdf-imu"] / PAPER_S["dekf"],
        "label": "α-MDF (IMU) / dEKF (IMU)",
    },
    "three_vs_one": {
        "numerator": "amdf-3vec",
        "denominator": "amdf-imu",
        "paper_ratio": PAPER_S["amdf-3"] / PAPER_S["amdf-imu"],
        "label": "α-MDF 3 modalities (vectors) / 1 modality",
    },
}
CONTEXT_RATIOS = {  # reported beside the targets, not judged
    "dpf_vs_dekf": ("dpf", "dekf", PAPER_S["dpf"] / PAPER_S["dekf"], "DPF / dEKF"),
    "denkf_vs_dekf": ("denkf", "dekf", None, "dEnKF / dEKF"),
    "three_images_vs_one": (
        "amdf-3img",
        "amdf-imu",
        PAPER_S["amdf-3"] / PAPER_S["amdf-imu"],
        "α-MDF 3 modalities (64x64 images) / 1 modality",
    ),
}
PAPER_ROW = {
    "dekf": "dekf",
    "dpf": "dpf",
    "amdf-imu": "amdf-imu",
    "amdf-3vec": "amdf-3",
    "amdf-3img": "amdf-3",
}

MAIN = ("dekf", "dpf", "denkf", "amdf-imu", "amdf-3vec", "amdf-3img")
MODALITY_SETS = {
    "amdf-imu": {"imu": IMU_DIM},
    "amdf-3vec": {"imu": IMU_DIM, "rgb": FEATURE_DIM, "depth": FEATURE_DIM},
    "amdf-3img": {
        "imu": IMU_DIM,
        "rgb": [3, IMAGE_SIZE, IMAGE_SIZE],
        "depth": [1, IMAGE_SIZE, IMAGE_SIZE],
    },
}
LABELS = {
    "dekf": "dEKF (IMU)",
    "dpf": "DPF, 100 particles (IMU)",
    "denkf": "dEnKF, 32 members (IMU)",
    "amdf-imu": "α-MDF, CPU preset (IMU)",
    "amdf-3vec": "α-MDF, CPU preset (IMU + 2x 256-d vectors)",
    "amdf-3img": "α-MDF, CPU preset (IMU + 64x64 RGB + depth, small CNN)",
    "amdf-imu[dropout]": "α-MDF (IMU), `stochastic='dropout'` (config)",
    "amdf-imu[none]": "α-MDF (IMU), `stochastic=None` (config; no sampling: the floor)",
}


def log(message: str) -> None:
    print(f"[amdf-speed] {message}", file=sys.stderr, flush=True)


class Deadline:
    """Wall-clock budget of the whole run, shared out between the phases."""

    def __init__(self, total_s: float) -> None:
        self.start = time.perf_counter()
        self.total_s = total_s

    def elapsed(self) -> float:
        return time.perf_counter() - self.start

    def left(self) -> float:
        return self.total_s - self.elapsed()


# --------------------------------------------------------------------------------------------
# The filters under test
# --------------------------------------------------------------------------------------------


def count_parameters(module: torch.nn.Module) -> dict:
    """All parameters, and the mean weights only (Flipout's ``*_rho`` scales left out)."""
    total = sum(p.numel() for p in module.parameters())
    means = sum(p.numel() for n, p in module.named_parameters() if not n.endswith("_rho"))
    return {"total": total, "mean_weights": means}


def build_models(seed: int, variants: bool) -> dict[str, dict]:
    """{name: {"model", "kind", "modalities", "params"}} with untrained weights from ``seed``."""
    torch.manual_seed(seed)
    models: dict[str, dict] = {}
    setup = LearnedSetup(STATE_DIM, {"imu": IMU_DIM}, ACTION_DIM, hidden=DEKF_HIDDEN)
    for name in ("dekf", "dpf", "denkf"):
        flt = build_learned_filter(name, setup).eval()
        models[name] = {"model": flt, "kind": "learned", "modalities": {"imu": IMU_DIM}}
    for name, modalities in MODALITY_SETS.items():
        model = make_latent_filter(
            "amdf", AlphaMDFConfig.cpu(STATE_DIM, modalities, ACTION_DIM)
        ).eval()
        models[name] = {"model": model, "kind": "amdf", "modalities": modalities}
    for entry in models.values():
        entry["params"] = {
            "whole": count_parameters(entry["model"]),
            "process_model": count_parameters(entry["model"].process_model),
        }
    if variants:
        for key, stochastic in (("amdf-imu[dropout]", "dropout"), ("amdf-imu[none]", None)):
            config = AlphaMDFConfig.cpu(
                STATE_DIM, MODALITY_SETS["amdf-imu"], ACTION_DIM, stochastic=stochastic
            )
            models[key] = {
                "model": make_latent_filter("amdf", config).eval(),
                "kind": "amdf",
                "modalities": MODALITY_SETS["amdf-imu"],
            }
    return models


def make_inputs(batch: int, steps: int, seed: int) -> dict:
    g = torch.Generator().manual_seed(seed)
    return {
        "imu": torch.randn(batch, steps, IMU_DIM, generator=g),
        "rgb_vec": torch.randn(batch, steps, FEATURE_DIM, generator=g),
        "depth_vec": torch.randn(batch, steps, FEATURE_DIM, generator=g),
        "rgb_img": torch.rand(batch, steps, 3, IMAGE_SIZE, IMAGE_SIZE, generator=g),
        "depth_img": torch.rand(batch, steps, 1, IMAGE_SIZE, IMAGE_SIZE, generator=g),
        "actions": torch.randn(batch, steps, ACTION_DIM, generator=g),
        "initial_states": 0.1 * torch.randn(batch, 3, STATE_DIM, generator=g),
    }


def make_call(entry: dict, inputs: dict) -> Callable[[], object]:
    """A no-argument call that filters the whole batch of sequences once (under no_grad)."""
    model, actions = entry["model"], inputs["actions"]
    if entry["kind"] == "learned":
        batch = actions.shape[0]
        eye = torch.eye(STATE_DIM).expand(batch, STATE_DIM, STATE_DIM)
        initial = Gaussian(inputs["initial_states"][:, -1], 0.01 * eye)
        observations = {"imu": inputs["imu"]}

        def call():
            with torch.no_grad():
                return model(observations, initial=initial, actions=actions)

        return call
    observations = {}
    for name, spec in entry["modalities"].items():
        observations[name] = inputs[
            name if name == "imu" else f"{name}_{'img' if isinstance(spec, list) else 'vec'}"
        ]
    initial_states = inputs["initial_states"]

    def call():
        with torch.no_grad():
            return model(observations, actions=actions, initial_states=initial_states)

    return call


# --------------------------------------------------------------------------------------------
# Timing
# --------------------------------------------------------------------------------------------


def contention_probe_us() -> float:
    """Best time (µs) of a softmax over a 64x256 tensor: tens of µs on an idle machine.

    With several torch threads and other processes on the cores, a parallel region can wait
    milliseconds for a descheduled worker thread; a large value flags a contended run.
    """
    x = torch.randn(64, 256)
    runs = []
    for _ in range(30):
        start = time.perf_counter()
        x.softmax(-1)
        runs.append(time.perf_counter() - start)
    return 1e6 * min(runs)


def ratio(timings: dict, numerator: str, denominator: str) -> dict | None:
    if numerator not in timings or denominator not in timings:
        return None
    num, den = timings[numerator], timings[denominator]
    paired = [a / b for a, b in zip(num["runs_s"], den["runs_s"])]
    return {
        "best_over_best": num["best_s"] / den["best_s"],
        "median_over_median": num["median_s"] / den["median_s"],
        "median_of_round_ratios": statistics.median(paired),
    }


# --------------------------------------------------------------------------------------------
# Profiling
# --------------------------------------------------------------------------------------------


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


# --------------------------------------------------------------------------------------------
# Phases
# --------------------------------------------------------------------------------------------


def run_batch(
    models: dict,
    batch: int,
    steps: int,
    *,
    seed: int,
    max_rounds: int,
    min_rounds: int,
    budget_s: float,
    count_ops: bool,
    warmup: bool = True,
) -> dict:
    inputs = make_inputs(batch, steps, seed + batch)
    calls = {name: make_call(models[name], inputs) for name in MAIN}
    timings = interleaved(
        calls, steps, max_rounds=max_rounds, min_rounds=min_rounds, budget_s=budget_s, warmup=warmup
    )
    section: dict = {
        "batch": batch,
        "steps": steps,
        "rounds": len(timings["dekf"]["runs_s"]),
        "timings": timings,
        "targets": {},
        "context": {},
    }
    for key, t in TARGETS.items():
        r = ratio(timings, t["numerator"], t["denominator"])
        section["targets"][key] = {
            **t,
            "ratios": r,
            "ratio": r["best_over_best"],
            "met": r["best_over_best"] <= t["paper_ratio"],
        }
    for key, (num, den, paper, label) in CONTEXT_RATIOS.items():
        section["context"][key] = {
            "numerator": num,
            "denominator": den,
            "paper_ratio": paper,
            "label": label,
            "ratios": ratio(timings, num, den),
        }
    if count_ops:
        section["ops_per_step"] = {name: count_ops_per_step(calls[name], steps) for name in MAIN}
    for name in MAIN:
        t = timings[name]
        log(
            f"  B={batch:<3d} {name:<10s} best {t['best_s'] * 1e3:8.2f} ms/step  median {t['median_s'] * 1e3:8.2f}  ({section['rounds']} rounds)"
        )
    return section


def run_what_ifs(models: dict, batch: int, steps: int, *, seed: int, budget_s: float) -> dict:
    inputs = make_inputs(batch, steps, seed + batch)
    names = ["dekf", "amdf-imu", "amdf-imu[dropout]", "amdf-imu[none]", "amdf-3vec"]
    calls = {name: make_call(models[name], inputs) for name in names}
    timings = interleaved(calls, steps, max_rounds=5, min_rounds=2, budget_s=budget_s)
    dekf = timings["dekf"]["best_s"]
    rows = []
    for name in names[1:]:
        t = timings[name]
        row = {
            "name": name,
            "label": LABELS[name],
            "best_s": t["best_s"],
            "median_s": t["median_s"],
            "ratio_to_dekf": t["best_s"] / dekf,
        }
        if name == "amdf-3vec":
            row["ratio_to_one_modality"] = t["best_s"] / timings["amdf-imu"]["best_s"]
        rows.append(row)
        log(
            f"  what-if B={batch} {name:<22s} {t['best_s'] * 1e3:8.2f} ms/step  {t['best_s'] / dekf:.2f}x dEKF"
        )
    return {
        "batch": batch,
        "steps": steps,
        "rounds": len(timings["dekf"]["runs_s"]),
        "dekf_best_s": dekf,
        "rows": rows,
    }


def machine_info() -> dict:
    return {
        "cpu_model": cpu_model(),
        "logical_cpus": os.cpu_count(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "load_average_start": list(os.getloadavg()),
        "contention_probe_us_start": contention_probe_us(),
    }


def summarise(results: dict) -> list[str]:
    """Data-driven sentences about the profile and the what-ifs."""
    out = []
    profiles = results.get("profile", {})
    ops = results["passes"].get("1", {}).get("batches", {}).get("B1", {}).get("ops_per_step")
    if ops:
        b1 = results["passes"]["1"]["batches"]["B1"]["targets"]["amdf_vs_dekf"]["ratio"]
        out.append(
            f"At B = 1 both are bound by per-operator overhead, not arithmetic: α-MDF dispatches {ops['amdf-imu']:.0f} aten "
            f"operators per step, the dEKF {ops['dekf']:.0f}; the one-thread ratio there is {b1:.2f}. At B = 32 the "
            "work on the B·E rows dominates and the ratio grows."
        )
    for key in ("amdf-imu@B32", "amdf-imu[none]@B32"):
        p = profiles.get(key)
        if p:
            tops = ", ".join(f"`{op['op']}` {100 * op['share']:.0f}%" for op in p["ops"]["top"][:3])
            parts = sorted(p["modules"]["shares"].items(), key=lambda kv: -kv[1])[:2]
            out.append(
                f"{p['label']}: {parts[0][0]} {100 * parts[0][1]:.0f}% and {parts[1][0]} {100 * parts[1][1]:.0f}% of the wall "
                f"time; top operators {tops}."
            )
    for section in results.get("what_if", []):
        rows = {r["name"]: r for r in section["rows"]}
        parts = [f"as shipped {rows['amdf-imu']['ratio_to_dekf']:.2f}"]
        for name, text in (
            ("amdf-imu[dropout]", "with `stochastic='dropout'`"),
            ("amdf-imu[none]", "with deterministic layers"),
        ):
            parts.append(f"{text} {rows[name]['ratio_to_dekf']:.2f}")
        sentence = (
            f"What-ifs at {section['threads']} thread(s), B = {section['batch']}: α-MDF / dEKF "
            + ", ".join(parts)
            + f" (target {TARGETS['amdf_vs_dekf']['paper_ratio']:.2f})"
        )
        three = rows.get("amdf-3vec")
        if three:
            sentence += f"; 3 / 1 modalities {three['ratio_to_one_modality']:.2f} (target {TARGETS['three_vs_one']['paper_ratio']:.2f})"
        out.append(sentence + ".")
    return out


def suggested_fixes(results: dict) -> list[str]:
    """The changes the profile points at, with the what-if numbers where this run measured them."""
    profiles = results.get("profile", {})
    if not profiles:
        return []
    rows = {}
    for section in results.get("what_if", []):
        if section["threads"] == 1:
            rows.update({(r["name"], section["batch"]): r for r in section["rows"]})
    batch = max((b for _, b in rows), default=None)

    def measured(name: str, key: str = "ratio_to_dekf") -> str:
        row = rows.get((name, batch))
        if row is None or row.get(key) is None:
            return ""
        what = "α-MDF / dEKF" if key == "ratio_to_dekf" else "3 / 1 modalities"
        return f" ({what} {row[key]:.2f}, measured at 1 thread, B = {batch})"

    fixes = [
        "MC dropout instead of Flipout for the CPU preset (`AlphaMDFConfig.cpu(..., stochastic='dropout')`, a config "
        "choice the design allows)"
        + measured("amdf-imu[dropout]")
        + ": one random number per row and input "
        "instead of Flipout's signs for inputs and outputs plus a matrix product for the perturbation.",
    ]
    floor = rows.get(("amdf-imu[none]", batch), {}).get("ratio_to_dekf")
    verdict = (
        "below the target: what stands between is the sampling, Flipout's random draws and its second matrix product per layer"
        if floor is not None and floor <= TARGETS["amdf_vs_dekf"]["paper_ratio"]
        else "above the target even before sampling: the dEKF does its work on B rows (8 B inside its Jacobian), α-MDF on E B"
    )
    fixes.append(
        "The floor without any sampling (`stochastic=None`)"
        + measured("amdf-imu[none]")
        + f" is {verdict}. "
        "Left in the floor: the state tokens of the window are re-embedded every step (the N - 1 older embeddings "
        "could be cached if the embedding were deterministic), `copy_` from the window permute [B, N, E, d] -> "
        "[B·E, N, d] and the `torch.cat` of `WindowedEnsemble.push` (a member-major window would remove them), and "
        "the gain's key `sort` over the members (small rows are a slow CPU path)."
    )
    return fixes


# --------------------------------------------------------------------------------------------
# Report
# --------------------------------------------------------------------------------------------


def _ms(value: float | None) -> str:
    if value is None:
        return "-"
    ms = value * 1e3
    return f"{ms:.2f}" if ms < 10 else f"{ms:.1f}" if ms < 100 else f"{ms:.0f}"


def _x(value: float | None) -> str:
    return "-" if value is None else f"{value:.2f}"


def _verdict(met: bool) -> str:
    return "met" if met else "**not met**"


def render_docs(results: dict) -> str:
    m = results["machine"]
    t_one, t_three = TARGETS["amdf_vs_dekf"]["paper_ratio"], TARGETS["three_vs_one"]["paper_ratio"]
    lines = [
        "## α-MDF inference speed (CPU)",
        "",
        "<!-- Generated by benchmarks/amdf_speed.py; edit the generator, not this section. -->",
        "",
        "How much slower per time step is α-MDF at `AlphaMDFConfig.cpu` than a dEKF over a learned process "
        "model of comparable size, on the soft robot's interfaces, and what do three modalities cost against "
        "one? The paper reports dEKF 0.047 s, DPF 0.060 s, α-MDF 0.063 s with one modality and 0.091 s with "
        "two or more per step (on its own hardware, at its own model sizes), so the targets are its ratios: "
        f"α-MDF / dEKF <= {t_one:.2f} and three modalities / one <= {t_three:.2f}.",
        "",
        "### Targets",
        "",
    ]
    lines += [
        f"| target | B | {STATED_THREADS} threads (stated) | 1 thread (cross-check) | paper | verdict |",
        "|---|---|---|---|---|---|",
    ]
    for key, target in TARGETS.items():
        for batch, _ in BATCHES:
            cells, mets = [], []
            for threads in (STATED_THREADS, 1):
                passed = results["passes"].get(str(threads))
                if passed is None:
                    cells.append("-")
                    continue
                t = passed["batches"][f"B{batch}"]["targets"][key]
                cells.append(f"{t['ratio']:.2f} ({'met' if t['met'] else 'not met'})")
                mets.append(t["met"])
            if all(mets):
                verdict = "**met**"
            elif not any(mets):
                verdict = "**not met**"
            else:
                verdict = "**unclear**: the passes disagree (see the contention note)"
            lines.append(
                f"| {target['label']} | {batch} | {cells[0]} | {cells[1]} | <= {target['paper_ratio']:.2f} | {verdict} |"
            )
    lines += [
        "",
        "The paper does not give a batch size; filtering one robot online, as it does, is batch 1. Batch 32 "
        "(many sequences at once, as in evaluation or training) is measured too: α-MDF's work grows with the "
        "B·E rows of its ensemble (E = 16), the dEKF's with B (times 8 inside its autodiff Jacobian), so per-call "
        "overhead hides the difference at batch 1 and arithmetic and random draws show it at batch 32 (the "
        "what-ifs below say how much of it is sampling).",
    ]
    if m.get("contended"):
        lines += [
            "",
            f"This run was made on a contended machine (load average {m['load_average_start'][0]:.1f} on "
            f"{m['logical_cpus']} logical CPUs; see Method). Two-thread times then include waits for descheduled "
            "worker threads (milliseconds each), which land on whichever filter happens to be running, so two-thread "
            "ratios swing from run to run on such a machine; the one-thread pass has no such waits and is the one to "
            "trust here. Treat the two-thread verdicts as provisional and rerun the command on an idle machine.",
        ]
    lines += ["", "### Results", ""]
    for threads, passed in results["passes"].items():
        for section in passed["batches"].values():
            lines += [
                f"#### {threads} thread(s), batch {section['batch']} (T = {section['steps']} steps per call, "
                f"{section['rounds']} interleaved rounds)",
                "",
                "| filter | ms per step (best) | ms per step (median) | ratio to dEKF | paper s per step | paper ratio to dEKF | aten ops per step |",
                "|---|---|---|---|---|---|---|",
            ]
            timings = section["timings"]
            dekf = timings["dekf"]["best_s"]
            for name in MAIN:
                t = timings[name]
                paper = PAPER_S.get(PAPER_ROW.get(name, ""))
                ops = section.get("ops_per_step", {}).get(name)
                lines.append(
                    f"| {LABELS[name]} | {_ms(t['best_s'])} | {_ms(t['median_s'])} | {_x(t['best_s'] / dekf)} | "
                    f"{'-' if paper is None else f'{paper:.3f}'} | {_x(None if paper is None else paper / PAPER_S['dekf'])} | "
                    f"{'-' if ops is None else f'{ops:.0f}'} |"
                )
            lines += [
                "",
                "| ratio | best / best | median / median | paper | target |",
                "|---|---|---|---|---|",
            ]
            for target in section["targets"].values():
                r = target["ratios"]
                lines.append(
                    f"| {target['label']} | {r['best_over_best']:.2f} | {r['median_over_median']:.2f} | "
                    f"{target['paper_ratio']:.2f} | <= {target['paper_ratio']:.2f}: {_verdict(target['met'])} |"
                )
            for ctx in section["context"].values():
                r = ctx["ratios"]
                lines.append(
                    f"| {ctx['label']} | {r['best_over_best']:.2f} | {r['median_over_median']:.2f} | {_x(ctx['paper_ratio'])} | (context) |"
                )
            lines.append("")
    lines += [
        "Model sizes (parameters; a Flipout layer holds a mean and a scale per weight, 'mean weights' leaves the scales out):",
        "",
        "| model | whole filter | whole filter, mean weights | process model | process model, mean weights |",
        "|---|---|---|---|---|",
    ]
    for name, p in results["parameters"].items():
        lines.append(
            f"| {LABELS[name]} | {p['whole']['total']:,} | {p['whole']['mean_weights']:,} | "
            f"{p['process_model']['total']:,} | {p['process_model']['mean_weights']:,} |"
        )
    lines.append("")
    if results.get("profile"):
        lines += [
            "### Where the time goes",
            "",
            f"Profiled at {results['profile_threads']} thread (no waits on descheduled threads in the numbers).",
            "",
        ]
        for prof in results["profile"].values():
            shares = ", ".join(f"{k} {100 * v:.0f}%" for k, v in prof["modules"]["shares"].items())
            lines += [
                f"**{prof['label']}** (one call):",
                "",
                f"- by part (forward hooks, wall time): {shares}.",
                "- top aten operators by self CPU time (torch.profiler):",
                "",
                "| operator | share of self CPU time | calls |",
                "|---|---|---|",
            ]
            for op in prof["ops"]["top"][:6]:
                lines.append(f"| `{op['op']}` | {100 * op['share']:.0f}% | {op['calls']} |")
            lines.append("")
    if results.get("what_if"):
        lines += [
            "### Measured what-ifs",
            "",
            "Interleaved with the dEKF in one run. `stochastic` is an `AlphaMDFConfig` option (no library change; "
            "MC dropout is one of the two stochastic-layer choices the design allows, `None` removes test-time "
            "sampling and is only a floor.",
            "",
            "| variant | threads | B | ms per step (best) | ratio to dEKF (target <= 1.34) | 3 / 1 modalities (target <= 1.44) |",
            "|---|---|---|---|---|---|",
        ]
        for section in results["what_if"]:
            for row in section["rows"]:
                lines.append(
                    f"| {row['label']} | {section['threads']} | {section['batch']} | {_ms(row['best_s'])} | "
                    f"{row['ratio_to_dekf']:.2f} | {_x(row.get('ratio_to_one_modality'))} |"
                )
        lines.append("")
    if results.get("findings"):
        lines += ["### Findings", ""] + [f"- {f}" for f in results["findings"]] + [""]
    fixes = suggested_fixes(results)
    if fixes:
        lines += (
            ["### What would close the rest (not made here)", ""]
            + [f"{i}. {f}" for i, f in enumerate(fixes, 1)]
            + [""]
        )
    if results.get("skipped"):
        lines += ["Skipped for the time budget: " + "; ".join(results["skipped"]) + ".", ""]
    lines += [
        "### Method",
        "",
        f"- Command: `{COMMAND}` ({results['wall_s']:.0f} s for this run; `--quick` for a smoke test).",
        f"- Hardware: {m['cpu_model']} ({m['logical_cpus']} logical CPUs, shared with other jobs), {m['platform']}; "
        f"Python {m['python']}, torch {m['torch']}; `torch.set_num_threads(2)` for the judged pass and "
        "`torch.set_num_threads(1)` for the cross-check (run first; the profile and what-ifs also use one thread "
        "unless a two-thread what-if is listed).",
        f"- Load: load average {m['load_average_start'][0]:.1f} at the start, {m['load_average_end'][0]:.1f} at the end; "
        f"contention probe (best softmax of a 64x256 tensor, 2 threads) {m['contention_probe_us_start']:.0f} µs at the start, "
        f"{m['contention_probe_us_end']:.0f} µs at the end.",
        "- Dimensions: the soft robot's interfaces: 7-d state (tip position and quaternion), 30-d IMU vector, 40-d "
        "pneumatic actions; untrained weights (timing does not depend on them); random inputs; float32; `eval()`; "
        "`torch.no_grad()`.",
        "- α-MDF: `make_latent_filter('amdf', AlphaMDFConfig.cpu(7, modalities, 40))`: d_x 32, E 16, window N 3, "
        "one pre-norm self-attention layer of 2 heads, Flipout stochastic layers sampling at test time (as in the "
        "paper), started from the auxiliary model on 3 true states. Three modalities: the IMU plus two "
        f"{FEATURE_DIM}-d vectors standing in for RGB and depth features (judged), or the IMU plus "
        f"{IMAGE_SIZE}x{IMAGE_SIZE} RGB and depth images through the preset's small CNN (context).",
        f"- dEKF, DPF, dEnKF: `build_learned_filter(name, LearnedSetup(7, {{'imu': 30}}, 40, hidden={DEKF_HIDDEN}))`: "
        "one residual MLP process model [x, a] -> 96 -> 96 -> 7 (sized to α-MDF's transformer process model, see "
        "the size table), learned constant Q, a learned IMU encoder with heteroscedastic R, learned h; the dEKF "
        "linearises by autodiff; DPF 100 particles with soft resampling; dEnKF 32 members.",
        "- Timing: a sample is one whole sequence call (encoders, filtering, decoding) divided by its T steps; all "
        "filters of a batch size are timed round-robin, the order reversed every other round, after one warm-up "
        "call each; best and median over the rounds; a ratio is best / best from the same rounds (median / "
        "median beside it). The filters' own `step_time_s` is in the JSON but not used: α-MDF's includes encoding "
        "and decoding, `Filter`'s excludes encoding, so they do not compare.",
        "- Raw numbers: `benchmarks/results/amdf_speed.json`.",
        "",
    ]
    return "\n".join(lines)


def write_text_atomic(path: Path, text: str) -> None:
    with atomic_path(path) as temporary:
        temporary.write_text(text)


# --------------------------------------------------------------------------------------------
# Main
# --------------------------------------------------------------------------------------------


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument(
        "--budget-s", type=float, default=130.0, help="wall-clock budget of the whole run (s)"
    )
    parser.add_argument(
        "--rounds", type=int, default=7, help="interleaved rounds per batch size (at most)"
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--quick",
        action="store_true",
        help="2 rounds, the 2-thread pass only, no profile or what-ifs",
    )
    parser.add_argument("--json", type=Path, default=DEFAULT_JSON)
    parser.add_argument("--docs", type=Path, default=DEFAULT_DOCS)
    parser.add_argument("--no-docs", action="store_true")
    parser.add_argument(
        "--docs-only",
        action="store_true",
        help="render --docs from the saved --json, timing nothing",
    )
    args = parser.parse_args(argv)
    if args.docs_only:
        import json

        write_text_atomic(args.docs, render_docs(json.loads(args.json.read_text())))
        log(f"wrote {args.docs} from {args.json}")
        return 0
    deadline = Deadline(args.budget_s)
    torch.set_num_threads(STATED_THREADS)
    results: dict = {
        "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "command": COMMAND,
        "machine": machine_info(),
        "dtype": "float32",
        "paper_s_per_step": PAPER_S,
        "targets": {
            k: {"label": t["label"], "paper_ratio": t["paper_ratio"]} for k, t in TARGETS.items()
        },
        "dekf_hidden": list(DEKF_HIDDEN),
        "passes": {},
        "skipped": [],
    }
    models = build_models(args.seed, variants=not args.quick)
    results["parameters"] = {name: models[name]["params"] for name in MAIN}
    rounds = 2 if args.quick else args.rounds
    # The one-thread cross-check first: it is quick and robust; the stated two-thread pass then gets
    # what is left of the budget less a reserve for the profile and the what-ifs.
    thread_passes = (STATED_THREADS,) if args.quick else (1, STATED_THREADS)
    reserve = 0.0 if args.quick else 0.2 * args.budget_s
    for threads in thread_passes:
        torch.set_num_threads(threads)
        log(f"pass: torch.set_num_threads({threads})")
        pass_start = deadline.elapsed()
        pass_budget = (
            (0.2 * args.budget_s) if threads == 1 and not args.quick else deadline.left() - reserve
        )
        batches = {}
        for batch, steps in BATCHES:
            spent = deadline.elapsed() - pass_start
            budget = max(0.0, pass_budget * (0.3 if batch == 1 else 1.0) - spent)
            batches[f"B{batch}"] = run_batch(
                models,
                batch,
                steps,
                seed=args.seed,
                max_rounds=rounds,
                budget_s=budget,
                min_rounds=min(rounds, 3 if batch == 1 else 2),
                count_ops=(threads == 1 and batch == 1 and not args.quick),
                # The first pass warmed every model up; only the new thread pool needs it, at B = 1.
                warmup=(threads == thread_passes[0] or batch == 1),
            )
        results["passes"][str(threads)] = {
            "threads": threads,
            "batches": batches,
            "wall_s": deadline.elapsed() - pass_start,
        }
    results["passes"] = dict(
        sorted(results["passes"].items(), key=lambda kv: int(kv[0]) != STATED_THREADS)
    )

    missed = sorted(
        {
            (p["threads"], s["batch"])
            for p in results["passes"].values()
            for s in p["batches"].values()
            for t in s["targets"].values()
            if not t["met"]
        },
        key=lambda tb: (-tb[1], tb[0]),  # batch 32 first, one thread first
    )
    if missed and not args.quick:
        torch.set_num_threads(1)
        results["profile_threads"], results["profile"] = 1, {}
        # One batch size: 32 if a target is missed there (single-call profiles at B = 1 are too short
        # to rise above scheduler noise on a shared machine; its story is the operator count).
        for batch in [max(b for _, b in missed)]:
            steps = dict(BATCHES)[batch]
            inputs = make_inputs(batch, steps, args.seed + batch)
            for name in ("amdf-imu", "amdf-3vec", "dekf", "amdf-imu[none]"):
                if deadline.left() < 0.1 * args.budget_s:
                    results["skipped"].append(f"profile of {name} at B = {batch}")
                    continue
                call = make_call(models[name], inputs)
                call()
                results["profile"][f"{name}@B{batch}"] = {
                    "label": f"{LABELS[name]}, B = {batch}, T = {steps}",
                    "batch": batch,
                    "ops": profile_ops(call),
                    "modules": module_breakdown(models[name], call),
                }
                log(f"  profiled {name} at B={batch}")
        results["what_if"] = []
        for threads, batch in missed:
            need = 0.1 * args.budget_s if threads == 1 else 0.25 * args.budget_s
            if deadline.left() < need:
                results["skipped"].append(f"what-ifs at {threads} thread(s), B = {batch}")
                continue
            torch.set_num_threads(threads)
            budget = min(deadline.left() - 5, 0.12 * args.budget_s)
            section = run_what_ifs(
                models, batch, dict(BATCHES)[batch], seed=args.seed, budget_s=budget
            )
            results["what_if"].append({"threads": threads, **section})
        torch.set_num_threads(STATED_THREADS)
    results["findings"] = summarise(results)
    results["machine"]["load_average_end"] = list(os.getloadavg())
    results["machine"]["contention_probe_us_end"] = contention_probe_us()
    probe = max(
        results["machine"]["contention_probe_us_start"],
        results["machine"]["contention_probe_us_end"],
    )
    results["machine"]["contended"] = bool(
        probe > 200.0 or results["machine"]["load_average_start"][0] > (os.cpu_count() or 1)
    )
    results["wall_s"] = deadline.elapsed()
    write_json_atomic(args.json, results)
    log(f"wrote {args.json}")
    if not args.no_docs:
        write_text_atomic(args.docs, render_docs(results))
        log(f"wrote {args.docs}")
    for threads, passed in results["passes"].items():
        for section in passed["batches"].values():
            for target in section["targets"].values():
                log(
                    f"{threads} thread(s), B={section['batch']}: {target['label']} = {target['ratio']:.2f} "
                    f"(paper {target['paper_ratio']:.2f}) -> {'met' if target['met'] else 'NOT met'}"
                )
    for finding in results["findings"]:
        log(finding)
    log(f"done in {results['wall_s']:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
