#!/usr/bin/env python
"""Inference time per step of α-MDF (CPU preset) against the dEKF, DPF and dEnKF, in one run.

The question this answers: on the soft robot's interfaces (7-d tip pose, 30-d IMU vector, 40-d
pneumatic actions), how much slower per time step is α-MDF at ``AlphaMDFConfig.cpu`` than a dEKF
over a learned process model of comparable size, and how much does going from one modality to
three cost? The paper (Liu et al.) reports dEKF 0.047 s, DPF 0.060 s, α-MDF 0.063 s with one
modality and 0.091 s with two or more, so the targets are the paper's ratios:

* α-MDF / dEKF            <= 0.063 / 0.047 = 1.34   (one modality, the IMU)
* α-MDF 3 mod. / 1 mod.   <= 0.091 / 0.063 = 1.44

Method: untrained weights (timing only), float32, ``eval()``, ``torch.no_grad()``,
``torch.set_num_threads(--threads)`` (2 by default), batch 1 and batch 32, T steps per call. A
sample is one whole sequence call (encoders, filtering, decoding: what a user pays) divided by
T. All variants of a batch size are timed round-robin, interleaved (the order reversed every
other round), so that the numerator and the denominator of every ratio see the same machine
load; a ratio is best / best (the median ratio is recorded too). The three-modality α-MDF is run
twice: with two extra *vector* modalities (256-d, the width of the CPU preset's image features)
standing in for RGB and depth features, which is the configuration the target is judged on, and
with 64x64 RGB and depth images through the preset's small CNN encoder, for context.

After the table the script profiles the configurations whose target is missed (torch.profiler top
operators, a per-module breakdown from forward hooks) and times what-if variants that need no
library change (``stochastic='dropout'`` or ``None`` in the config) and one that would (a faster
Rademacher draw in Flipout layers, monkeypatched here for the measurement only).

    python benchmarks/amdf_speed.py            # benchmarks/results/amdf_speed.json + docs/performance-amdf.md
    python benchmarks/amdf_speed.py --quick    # fewer repeats, no what-ifs (a smoke test)

Runs in well under 3 minutes on 2 cores (a time guard cuts the rounds short on a slow machine).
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

from filterkit.amdf import AlphaMDFConfig, make_latent_filter  # noqa: E402
from filterkit.atomic import atomic_path, write_json_atomic  # noqa: E402
from filterkit.beliefs import Gaussian  # noqa: E402
from filterkit.differentiable import LearnedSetup, build_learned_filter  # noqa: E402
from filterkit.learned import layers as flipout_layers  # noqa: E402

DEFAULT_JSON = ROOT / "benchmarks" / "results" / "amdf_speed.json"
DEFAULT_DOCS = ROOT / "docs" / "performance-amdf.md"
COMMAND = "python benchmarks/amdf_speed.py"

# The soft robot's interfaces (docs/softrobot.md, design.md).
STATE_DIM, IMU_DIM, ACTION_DIM = 7, 30, 40
FEATURE_DIM = 256  # stand-in RGB / depth feature vectors: the CPU preset's image_features width
IMAGE_SIZE = 64
DEKF_HIDDEN = (96, 96)  # learned residual MLP [x, a] (47) -> 96 -> 96 -> 7: ~14.6k weights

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
        "label": "α-MDF 3 modalities (vectors) / α-MDF 1 modality",
    },
}
# Reported beside the targets, not judged.
CONTEXT_RATIOS = {
    "dpf_vs_dekf": ("dpf", "dekf", PAPER_S["dpf"] / PAPER_S["dekf"], "DPF / dEKF"),
    "denkf_vs_dekf": ("denkf", "dekf", None, "dEnKF / dEKF"),
    "three_images_vs_one": ("amdf-3img", "amdf-imu", PAPER_S["amdf-3"] / PAPER_S["amdf-imu"], "α-MDF 3 modalities (64x64 images) / 1 modality"),
}


def log(message: str) -> None:
    print(f"[amdf-speed] {message}", file=sys.stderr, flush=True)


# --------------------------------------------------------------------------------------------
# The filters under test
# --------------------------------------------------------------------------------------------


def amdf_config(modalities: dict, **overrides) -> AlphaMDFConfig:
    return AlphaMDFConfig.cpu(STATE_DIM, modalities, ACTION_DIM, **overrides)


MODALITY_SETS = {
    "amdf-imu": {"imu": IMU_DIM},
    "amdf-3vec": {"imu": IMU_DIM, "rgb": FEATURE_DIM, "depth": FEATURE_DIM},
    "amdf-3img": {"imu": IMU_DIM, "rgb": [3, IMAGE_SIZE, IMAGE_SIZE], "depth": [1, IMAGE_SIZE, IMAGE_SIZE]},
}
LABELS = {
    "dekf": "dEKF (IMU)",
    "dpf": "DPF, 100 particles (IMU)",
    "denkf": "dEnKF, 32 members (IMU)",
    "amdf-imu": "α-MDF, CPU preset (IMU)",
    "amdf-3vec": "α-MDF, CPU preset (IMU + 2x 256-d vectors)",
    "amdf-3img": "α-MDF, CPU preset (IMU + 64x64 RGB + depth, small CNN)",
}


def count_parameters(module: torch.nn.Module) -> dict:
    """All parameters, and the mean weights only (Flipout's ``*_rho`` scales left out)."""
    total = sum(p.numel() for p in module.parameters())
    means = sum(p.numel() for n, p in module.named_parameters() if not n.endswith("_rho"))
    return {"total": total, "mean_weights": means}


def build_models(seed: int, stochastic_variants: bool) -> dict[str, dict]:
    """{name: {"model", "kind", "params"}} with untrained weights from ``seed``."""
    torch.manual_seed(seed)
    models: dict[str, dict] = {}
    setup = LearnedSetup(STATE_DIM, {"imu": IMU_DIM}, ACTION_DIM, hidden=DEKF_HIDDEN)
    for name in ("dekf", "dpf", "denkf"):
        flt = build_learned_filter(name, setup).eval()
        models[name] = {
            "model": flt,
            "kind": "learned",
            "params": {"whole": count_parameters(flt), "process_model": count_parameters(flt.process_model)},
        }
    variants = dict(MODALITY_SETS)
    for name, modalities in variants.items():
        model = make_latent_filter("amdf", amdf_config(modalities)).eval()
        models[name] = {
            "model": model,
            "kind": "amdf",
            "modalities": modalities,
            "params": {"whole": count_parameters(model), "process_model": count_parameters(model.process_model)},
        }
    if stochastic_variants:
        for stochastic in ("dropout", None):
            model = make_latent_filter("amdf", amdf_config(MODALITY_SETS["amdf-imu"], stochastic=stochastic)).eval()
            key = f"amdf-imu[stochastic={stochastic}]"
            models[key] = {"model": model, "kind": "amdf", "modalities": MODALITY_SETS["amdf-imu"], "params": {}}
            LABELS[key] = f"α-MDF (IMU), stochastic={stochastic!r}"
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
    model = entry["model"]
    actions = inputs["actions"]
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
        key = name if name == "imu" else f"{name}_{'img' if isinstance(spec, list) else 'vec'}"
        observations[name] = inputs[key]
    initial_states = inputs["initial_states"]

    def call():
        with torch.no_grad():
            return model(observations, actions=actions, initial_states=initial_states)

    return call


# --------------------------------------------------------------------------------------------
# Timing
# --------------------------------------------------------------------------------------------


def contention_probe_us() -> float:
    """Best time (µs) of a small parallel-capable op; a few µs on an idle machine.

    With several torch threads and other processes on the cores, every parallel region can wait
    for a descheduled worker thread; a large value here flags a contended run.
    """
    x = torch.randn(64, 256)
    runs = []
    for _ in range(30):
        start = time.perf_counter()
        x.softmax(-1)
        runs.append(time.perf_counter() - start)
    return 1e6 * min(runs)


def interleaved(calls: dict[str, Callable[[], object]], steps: int, *, rounds: int, min_rounds: int, budget_s: float, warmup: int = 2) -> dict[str, dict]:
    """Per-step times (s) of every call, round-robin, the order reversed every other round."""
    names = list(calls)
    library: dict[str, float] = {}
    for name in names:
        for _ in range(warmup):
            result = calls[name]()
        library[name] = float(result.step_time_s)
    samples: dict[str, list[float]] = {name: [] for name in names}
    lib_samples: dict[str, list[float]] = {name: [] for name in names}
    start = time.perf_counter()
    done = 0
    for r in range(rounds):
        for name in names if r % 2 == 0 else names[::-1]:
            t0 = time.perf_counter()
            result = calls[name]()
            samples[name].append((time.perf_counter() - t0) / steps)
            lib_samples[name].append(float(result.step_time_s))
        done += 1
        if done >= min_rounds and time.perf_counter() - start > budget_s:
            break
    return {
        name: {
            "best_s": min(samples[name]),
            "median_s": statistics.median(samples[name]),
            "runs_s": samples[name],
            "library_step_time_best_s": min(lib_samples[name]),
            "rounds": done,
        }
        for name in names
    }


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
    """torch.profiler of one call: the top aten operators by self CPU time."""
    from torch.profiler import ProfilerActivity, profile

    call()
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        call()
    events = [e for e in prof.key_averages() if e.key.startswith("aten::")]
    total = sum(e.self_cpu_time_total for e in prof.key_averages())
    events.sort(key=lambda e: e.self_cpu_time_total, reverse=True)
    return {
        "total_self_cpu_ms": total / 1e3,
        "top": [
            {"op": e.key, "self_cpu_ms": e.self_cpu_time_total / 1e3, "share": e.self_cpu_time_total / total, "calls": e.count}
            for e in events[:top]
        ],
    }


def module_groups(entry: dict) -> dict[str, list[torch.nn.Module]]:
    """The parts of a filter to time, grouped by role (disjoint: siblings, not parents of each other)."""
    model = entry["model"]
    if entry["kind"] == "amdf":
        process = model.process_model
        parts = [process.state_embed, *process.layers, process.final_norm, process.head]
        if process.action_embed is not None:
            parts.append(process.action_embed)
        return {
            "encoders (latent observation ensembles)": list(model.encoders.values()),
            "process model (transformer, Flipout layers)": parts,
            "attention gain": [model.gain],
            "decoder": [model.decoder],
            "auxiliary (initial window)": [model.auxiliary],
        }
    flt = model.filter
    return {
        "encoders (z, R)": list(flt.encoders.values()),
        "prediction (process model + Jacobian)": [flt.prediction],
        "update (gain, h, its Jacobian)": [flt.update],
    }


@contextmanager
def timed_groups(groups: dict[str, list[torch.nn.Module]], totals: dict[str, float]):
    """Forward hooks adding each group's wall time (outermost calls only) into ``totals``."""
    handles, depth = [], [0]
    starts: dict[int, float] = {}

    def pre(module, _args):
        depth[0] += 1
        if depth[0] == 1:
            starts[id(module)] = time.perf_counter()

    def post_for(group):
        def post(module, _args, _out):
            if depth[0] == 1:
                totals[group] = totals.get(group, 0.0) + time.perf_counter() - starts.pop(id(module))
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


def module_breakdown(entry: dict, call: Callable[[], object], repeats: int = 3) -> dict:
    """Shares of one call's wall time by part (best of ``repeats`` calls), the rest as 'glue'."""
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
    parts = {k: v / wall for k, v in totals.items()}
    parts["glue (loop, window, checks, belief maths)"] = max(0.0, 1.0 - sum(parts.values()))
    return {"wall_s": wall, "shares": parts}


def count_ops_per_step(call: Callable[[], object], steps: int) -> float:
    """Aten operators dispatched per time step (kernel launches, roughly)."""
    from torch.utils._python_dispatch import TorchDispatchMode

    class Counter(TorchDispatchMode):
        count = 0

        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            Counter.count += 1
            return func(*args, **(kwargs or {}))

    with Counter():
        call()
    return Counter.count / steps


def _fast_rademacher(shape: torch.Size, like: torch.Tensor) -> torch.Tensor:
    """±1 draws from the sign of standard normals (what-if only; P(0) is 0 in float32 practice)."""
    return torch.randn(shape, dtype=like.dtype, device=like.device).sign_()


@contextmanager
def patched_rademacher():
    original = flipout_layers._rademacher
    flipout_layers._rademacher = _fast_rademacher
    try:
        yield
    finally:
        flipout_layers._rademacher = original


def with_fast_rademacher(call: Callable[[], object]) -> Callable[[], object]:
    def patched():
        with patched_rademacher():
            return call()

    return patched


# --------------------------------------------------------------------------------------------
# Report
# --------------------------------------------------------------------------------------------


def machine_info(threads: int) -> dict:
    cpu = "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {
        "cpu_model": cpu,
        "logical_cpus": os.cpu_count(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "torch_threads": threads,
        "load_average_start": list(os.getloadavg()),
        "contention_probe_us_start": contention_probe_us(),
    }


def _ms(value: float | None) -> str:
    if value is None:
        return "-"
    return f"{value * 1e3:.2f}" if value * 1e3 < 100 else f"{value * 1e3:.0f}"


def _x(value: float | None) -> str:
    return "-" if value is None else f"{value:.2f}"


def render_docs(results: dict) -> str:
    m = results["machine"]
    steps = results["steps"]
    lines = [
        "## α-MDF inference speed (CPU)",
        "",
        "<!-- Generated by benchmarks/amdf_speed.py; edit the generator, not this section. -->",
        "",
        "How much slower per time step is α-MDF at `AlphaMDFConfig.cpu` than a dEKF over a learned "
        "process model of comparable size, and what do three modalities cost against one? The paper "
        "reports dEKF 0.047 s, DPF 0.060 s, α-MDF 0.063 s with one modality and 0.091 s with two or "
        "more per step (its own hardware and model sizes), so the targets are its ratios: "
        f"α-MDF / dEKF <= {TARGETS['amdf_vs_dekf']['paper_ratio']:.2f} and three modalities / one "
        f"<= {TARGETS['three_vs_one']['paper_ratio']:.2f}.",
        "",
        "### Targets",
        "",
    ]
    for batch_key, section in results["batches"].items():
        for key, target in section["targets"].items():
            verdict = "**met**" if target["met"] else "**not met**"
            lines.append(
                f"- B = {section['batch']}, {target['label']}: {target['ratio']:.2f} "
                f"(paper {target['paper_ratio']:.2f}): {verdict}"
            )
    if results["machine"].get("contended"):
        lines += [
            "",
            "The run was made on a contended machine (see Method): the absolute times carry the wait "
            "for descheduled worker threads; the ratios are from interleaved runs, but treat the "
            "verdicts as provisional and rerun the command on an idle machine.",
        ]
    lines += ["", "### Results", ""]
    for batch_key, section in results["batches"].items():
        lines += [
            f"#### Batch {section['batch']} (T = {steps} steps per call, {section['rounds']} interleaved rounds)",
            "",
            "| filter | ms per step (best) | ms per step (median) | ratio to dEKF | paper s per step | paper ratio to dEKF | aten ops per step |",
            "|---|---|---|---|---|---|---|",
        ]
        timings = section["timings"]
        dekf = timings["dekf"]["best_s"]
        paper_key = {"dekf": "dekf", "dpf": "dpf", "amdf-imu": "amdf-imu", "amdf-3vec": "amdf-3", "amdf-3img": "amdf-3"}
        for name in LABELS:
            if name not in timings or "[" in name:
                continue
            t = timings[name]
            paper = PAPER_S.get(paper_key.get(name, ""), None)
            paper_ratio = None if paper is None else paper / PAPER_S["dekf"]
            ops = section.get("ops_per_step", {}).get(name)
            lines.append(
                f"| {LABELS[name]} | {_ms(t['best_s'])} | {_ms(t['median_s'])} | {_x(t['best_s'] / dekf)} | "
                f"{'-' if paper is None else f'{paper:.3f}'} | {_x(paper_ratio)} | {'-' if ops is None else f'{ops:.0f}'} |"
            )
        lines += ["", "| ratio | measured (best / best) | median / median | paper | target |", "|---|---|---|---|---|"]
        for key, target in section["targets"].items():
            r = target["ratios"]
            lines.append(
                f"| {target['label']} | {r['best_over_best']:.2f} | {r['median_over_median']:.2f} | "
                f"{target['paper_ratio']:.2f} | <= {target['paper_ratio']:.2f}: {'met' if target['met'] else '**not met**'} |"
            )
        for key, ctx in section["context"].items():
            r = ctx["ratios"]
            lines.append(
                f"| {ctx['label']} | {r['best_over_best']:.2f} | {r['median_over_median']:.2f} | {_x(ctx['paper_ratio'])} | (context) |"
            )
        lines.append("")
    params = results["parameters"]
    lines += [
        "Model sizes (parameters; Flipout layers hold a mean and a scale per weight, so 'mean weights' "
        "leaves the scales out):",
        "",
        "| model | whole filter: total | whole filter: mean weights | process model: total | process model: mean weights |",
        "|---|---|---|---|---|",
    ]
    for name, p in params.items():
        if not p:
            continue
        lines.append(
            f"| {LABELS[name]} | {p['whole']['total']:,} | {p['whole']['mean_weights']:,} | "
            f"{p['process_model']['total']:,} | {p['process_model']['mean_weights']:,} |"
        )
    lines += [""]
    if results.get("profile"):
        lines += ["### Where the time goes", ""]
        for key, prof in results["profile"].items():
            lines += [f"**{prof['label']}** (one call, B = {prof['batch']}, T = {steps}):", ""]
            shares = ", ".join(f"{k} {100 * v:.0f}%" for k, v in prof["modules"]["shares"].items())
            lines += [f"- by part (forward hooks, wall time): {shares}.", "- top aten operators by self CPU time (torch.profiler):", ""]
            lines += ["| operator | share | calls |", "|---|---|---|"]
            for op in prof["ops"]["top"][:8]:
                lines.append(f"| `{op['op']}` | {100 * op['share']:.0f}% | {op['calls']} |")
            lines.append("")
    if results.get("what_if"):
        lines += [
            "### What would fix it (measured what-ifs)",
            "",
            "Interleaved with the dEKF in one run, same batch sizes. `stochastic` is a config option; the "
            "fast Rademacher draw replaces `filterkit.learned.layers._rademacher` "
            "(`empty().bernoulli_(0.5)` -> `randn().sign_()`) by a monkeypatch inside this benchmark "
            "only, to measure what the library change would give.",
            "",
            "| variant | B | ms per step (best) | ratio to dEKF | target <= 1.34 |",
            "|---|---|---|---|---|",
        ]
        for row in results["what_if"]:
            lines.append(
                f"| {row['label']} | {row['batch']} | {_ms(row['best_s'])} | {row['ratio_to_dekf']:.2f} | "
                f"{'met' if row['ratio_to_dekf'] <= TARGETS['amdf_vs_dekf']['paper_ratio'] else 'not met'} |"
            )
        lines.append("")
    if results.get("findings"):
        lines += ["### Findings", ""] + [f"- {f}" for f in results["findings"]] + [""]
    lines += [
        "### Method",
        "",
        f"- Command: `{COMMAND}` (about {results['wall_s']:.0f} s here; `--quick` for a smoke test).",
        f"- Hardware: {m['cpu_model']} ({m['logical_cpus']} logical CPUs), {m['platform']}; "
        f"Python {m['python']}, torch {m['torch']}, `torch.set_num_threads({m['torch_threads']})`.",
        f"- Load: load average {m['load_average_start'][0]:.1f} at the start and {m['load_average_end'][0]:.1f} at the end; "
        f"contention probe (best softmax of a 64x256 tensor) {m['contention_probe_us_start']:.0f} µs at the start, "
        f"{m['contention_probe_us_end']:.0f} µs at the end (tens of µs when idle).",
        "- Task dimensions: the soft robot's interfaces: 7-d state (tip position and quaternion), 30-d IMU "
        "vector, 40-d pneumatic actions; untrained weights (timing does not depend on them); random "
        "inputs; float32; `eval()`; `torch.no_grad()`.",
        "- α-MDF: `make_latent_filter('amdf', AlphaMDFConfig.cpu(7, modalities, 40))`: d_x 32, E 16, "
        "window N 3, one pre-norm self-attention layer of 2 heads, Flipout stochastic layers (sampling "
        "at test time, as in the paper), started from the auxiliary model on 3 states. Three modalities: "
        f"the IMU plus two {FEATURE_DIM}-d vectors standing in for RGB and depth features (the target "
        f"row), or the IMU plus {IMAGE_SIZE}x{IMAGE_SIZE} RGB and depth images through the preset's small "
        "CNN (context).",
        f"- dEKF, DPF, dEnKF: `build_learned_filter(name, LearnedSetup(7, {{'imu': 30}}, 40, hidden={DEKF_HIDDEN}))`: "
        "one residual MLP process model [x, a] -> 96 -> 96 -> 7 (comparable to α-MDF's transformer process "
        "model, see the size table), learned constant Q, learned IMU encoder with heteroscedastic R and "
        "learned h; the dEKF linearises with autodiff Jacobians; DPF 100 particles with soft resampling; "
        "dEnKF 32 members.",
        f"- Timing: a sample is one whole sequence call (encoders, filtering, decoding) over T = {steps} steps "
        "divided by T; every filter of a batch size is timed round-robin, the order reversed every other "
        "round, after two warm-up calls; best and median over the rounds; a ratio is best / best from the "
        "same run (median / median beside it). The filters' own `step_time_s` is recorded in the JSON but "
        "not used: the α-MDF one includes encoding and decoding, the `Filter` one excludes encoding, so "
        "they do not compare.",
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


def run_batch(models: dict, names: list[str], batch: int, args) -> dict:
    inputs = make_inputs(batch, args.steps, args.seed + batch)
    calls = {name: make_call(models[name], inputs) for name in names}
    budget = args.budget_s * (0.3 if batch == 1 else 0.7)
    timings = interleaved(calls, args.steps, rounds=args.rounds, min_rounds=3, budget_s=budget)
    section: dict = {"batch": batch, "rounds": min(t["rounds"] for t in timings.values()), "timings": timings, "targets": {}, "context": {}}
    for key, t in TARGETS.items():
        r = ratio(timings, t["numerator"], t["denominator"])
        section["targets"][key] = {**t, "ratios": r, "ratio": r["best_over_best"], "met": r["best_over_best"] <= t["paper_ratio"]}
    for key, (num, den, paper, label) in CONTEXT_RATIOS.items():
        r = ratio(timings, num, den)
        if r is not None:
            section["context"][key] = {"numerator": num, "denominator": den, "paper_ratio": paper, "label": label, "ratios": r}
    if batch == 1 and not args.quick:
        section["ops_per_step"] = {name: count_ops_per_step(calls[name], args.steps) for name in names}
    for name in names:
        log(f"B={batch:<3d} {name:<12s} best {timings[name]['best_s'] * 1e3:8.2f} ms/step  median {timings[name]['median_s'] * 1e3:8.2f}")
    return section


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--threads", type=int, default=2, help="torch.set_num_threads (default 2)")
    parser.add_argument("--steps", type=int, default=25, help="time steps per sequence call")
    parser.add_argument("--rounds", type=int, default=7, help="interleaved rounds per batch size (at most)")
    parser.add_argument("--budget-s", type=float, default=70.0, help="seconds of timed rounds over both batch sizes")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--quick", action="store_true", help="3 rounds, no profile or what-ifs")
    parser.add_argument("--json", type=Path, default=DEFAULT_JSON)
    parser.add_argument("--docs", type=Path, default=DEFAULT_DOCS)
    parser.add_argument("--no-docs", action="store_true")
    args = parser.parse_args(argv)
    if args.quick:
        args.rounds, args.budget_s = 3, 10.0
    torch.set_num_threads(args.threads)
    started = time.perf_counter()
    results: dict = {
        "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "command": COMMAND,
        "machine": machine_info(args.threads),
        "steps": args.steps,
        "dtype": "float32",
        "paper_s_per_step": PAPER_S,
        "dekf_hidden": list(DEKF_HIDDEN),
        "batches": {},
    }
    models = build_models(args.seed, stochastic_variants=not args.quick)
    results["parameters"] = {name: e["params"] for name, e in models.items() if e["params"]}
    names = ["dekf", "dpf", "denkf", "amdf-imu", "amdf-3vec", "amdf-3img"]
    for batch in (1, 32):
        results["batches"][f"B{batch}"] = run_batch(models, names, batch, args)

    missed = [(s["batch"], k) for s in results["batches"].values() for k, t in s["targets"].items() if not t["met"]]
    findings: list[str] = []
    if missed and not args.quick:
        results["profile"], results["what_if"] = {}, []
        for batch in sorted({b for b, _ in missed}):
            inputs = make_inputs(batch, args.steps, args.seed + batch)
            wanted = {"amdf-imu", "dekf"} | {TARGETS[k]["numerator"] for b, k in missed if b == batch}
            for name in [n for n in ("amdf-imu", "amdf-3vec", "dekf") if n in wanted]:
                call = make_call(models[name], inputs)
                results["profile"][f"{name}@B{batch}"] = {
                    "label": f"{LABELS[name]}, B = {batch}",
                    "batch": batch,
                    "ops": profile_ops(call),
                    "modules": module_breakdown(models[name], call),
                }
                log(f"profiled {name} at B={batch}")
        # What-ifs against the dEKF, interleaved: config options, and the Flipout sign draw.
        for batch in (1, 32):
            inputs = make_inputs(batch, args.steps, args.seed + batch)
            base = {n: make_call(models[n], inputs) for n in ("dekf", "amdf-imu", "amdf-imu[stochastic=dropout]", "amdf-imu[stochastic=None]")}
            base["amdf-imu[fast rademacher]"] = with_fast_rademacher(make_call(models["amdf-imu"], inputs))
            LABELS["amdf-imu[fast rademacher]"] = "α-MDF (IMU), Flipout with randn().sign_() signs (library change, monkeypatched)"
            timings = interleaved(base, args.steps, rounds=5, min_rounds=3, budget_s=8.0 if batch == 1 else 20.0)
            dekf = timings["dekf"]["best_s"]
            for name, t in timings.items():
                if name == "dekf":
                    continue
                results["what_if"].append({"name": name, "label": LABELS[name], "batch": batch, "best_s": t["best_s"], "median_s": t["median_s"], "ratio_to_dekf": t["best_s"] / dekf, "dekf_best_s": dekf})
                log(f"what-if B={batch} {name}: {t['best_s'] * 1e3:.2f} ms/step, {t['best_s'] / dekf:.2f}x dEKF")
        findings = summarise(results)
    results["findings"] = findings
    results["machine"]["load_average_end"] = list(os.getloadavg())
    results["machine"]["contention_probe_us_end"] = contention_probe_us()
    probe = max(results["machine"]["contention_probe_us_start"], results["machine"]["contention_probe_us_end"])
    results["machine"]["contended"] = bool(probe > 200.0 or results["machine"]["load_average_start"][0] > (os.cpu_count() or 1))
    results["wall_s"] = time.perf_counter() - started
    write_json_atomic(args.json, results)
    log(f"wrote {args.json}")
    if not args.no_docs:
        write_text_atomic(args.docs, render_docs(results))
        log(f"wrote {args.docs}")
    for section in results["batches"].values():
        for target in section["targets"].values():
            log(f"B={section['batch']}: {target['label']} = {target['ratio']:.2f} (paper {target['paper_ratio']:.2f}) -> {'met' if target['met'] else 'NOT met'}")
    log(f"done in {results['wall_s']:.0f} s")
    return 0


def summarise(results: dict) -> list[str]:
    """Data-driven sentences about the profile and the what-ifs."""
    out = []
    for key, prof in results.get("profile", {}).items():
        if not key.startswith("amdf"):
            continue
        top = prof["ops"]["top"][0]
        parts = sorted(prof["modules"]["shares"].items(), key=lambda kv: -kv[1])
        out.append(
            f"{prof['label']}: the largest part is {parts[0][0]} ({100 * parts[0][1]:.0f}% of the wall time); "
            f"the top operator is `{top['op']}` ({100 * top['share']:.0f}% of self CPU time, {top['calls']} calls)."
        )
        bern = next((op for op in prof["ops"]["top"] if op["op"] == "aten::bernoulli_"), None)
        if bern is not None:
            out.append(
                f"At B = {prof['batch']}, `aten::bernoulli_` takes {100 * bern['share']:.0f}% of α-MDF's CPU time: the Flipout "
                "layers (`filterkit/learned/layers.py`, `_rademacher`) draw two ±1 sign tensors per layer call with "
                "`torch.empty(...).bernoulli_(0.5)`, which is a slow scalar path on CPU; every encoder, process-model "
                "and decoder layer of α-MDF is Flipout and samples at test time, while the dEKF's layers are deterministic."
            )
    by = {(r["name"], r["batch"]): r for r in results.get("what_if", [])}
    for batch in (1, 32):
        base, fast = by.get(("amdf-imu", batch)), by.get(("amdf-imu[fast rademacher]", batch))
        drop, none = by.get(("amdf-imu[stochastic=dropout]", batch)), by.get(("amdf-imu[stochastic=None]", batch))
        if base and fast and drop and none:
            out.append(
                f"B = {batch}: α-MDF / dEKF is {base['ratio_to_dekf']:.2f} as shipped, {fast['ratio_to_dekf']:.2f} with "
                f"`randn().sign_()` Rademacher draws, {drop['ratio_to_dekf']:.2f} with `stochastic='dropout'` and "
                f"{none['ratio_to_dekf']:.2f} with deterministic layers (`stochastic=None`, the floor of the sampling cost)."
            )
    return out


if __name__ == "__main__":
    raise SystemExit(main())
