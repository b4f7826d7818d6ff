"""α-MDF on the pendulum against a classical EKF/UKF with a 20% wrong length; its docs section.

The data are those of ``benchmarks/learned_filters.py``'s pendulum task (seed 0: 256 training and
25 validation sequences of 100 steps, 64 test sequences of 200 steps, true length 1.0 m); the
wrong-model filters use length 1.2 m. The latent filters are trained for a step budget under the
library's protocol (:func:`filterkit.protocol.train_latent_filters`) and, like every row here,
scored on the test steps N.. (the latent filters start from the auxiliary model on the first N
true states).

    python benchmarks/amdf_pendulum.py --write-docs
"""

from __future__ import annotations

import argparse
import platform
import time
from pathlib import Path

import torch
from amdf_learning_curves import recorded_histories, scores
from results_page import replace_section

from filterkit.atomic import write_json_atomic
from filterkit.compare import latent_config_for
from filterkit.protocol import ProtocolConfig, run_latent_filter, train_latent_filters
from filterkit.registry import make_filter
from filterkit.tasks import get_task

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results" / "amdf_pendulum.json"
SEED = 0  # learned_filters.py's seed


def main() -> None:
    """Train, score and write the JSON (and the docs section with ``--write-docs``)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--filters", default="amdf,latent-enkf")
    parser.add_argument("--steps", type=int, default=1000, help="optimiser steps per filter")
    parser.add_argument("--max-seconds", type=float, default=900.0, help="wall-clock cap per run")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--write-docs", action="store_true")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    task, wrong = get_task("pendulum"), get_task("pendulum", length=1.2)
    train = task.sample(256, 100, seed=10_000 + SEED)
    val = task.sample(25, 100, seed=10_001 + SEED)
    test = task.sample(64, 200, seed=SEED)
    config = latent_config_for(task)
    window = config.window
    truth = test.window(window, test.steps)
    rows = []
    for name, model_task in (("ekf", task), ("ekf-wrong", wrong), ("ukf-wrong", wrong)):
        flt = make_filter(name.removesuffix("-wrong"), model_task)
        with torch.no_grad():
            out = flt(test.observations, initial=task.initial, actions=test.actions)
        means, covs = out.means[:, window:], out.covariances[:, window:]
        rows.append({"filter": name, "kind": "classical", **scores(means, covs, truth.states, 1.0)})
    cfg = ProtocolConfig(
        train_steps=args.steps,
        train_seconds=args.max_seconds,
        batch_size=16,
        window=10,
        seed=SEED,
    )
    for name in args.filters.split(","):
        with recorded_histories() as histories:
            start = time.perf_counter()
            model = train_latent_filters([name], config, train, val, cfg)[name]
            seconds = time.perf_counter() - start
        with torch.no_grad():
            out, _ = run_latent_filter(model, test, generator=torch.Generator().manual_seed(SEED))
        history = histories[-1]
        rows.append(
            {
                "filter": name,
                "kind": "latent",
                "steps": history.step[-1] if history.step else 0,
                "seconds": seconds,
                "best_step": history.best_step,
                **scores(out.means, out.covariances, truth.states, 1.0),
            }
        )
    best_wrong = min(r["rmse"] for r in rows if r["filter"].endswith("-wrong"))
    lines = [
        "## α-MDF on the pendulum with a wrong classical model",
        "",
        f"Command: `python benchmarks/amdf_pendulum.py --write-docs` (the pendulum data of "
        f"`benchmarks/learned_filters.py`, seed {SEED}: 64 test sequences of 200 steps scored on "
        f"steps {window}..; `ekf-wrong` / `ukf-wrong` use length 1.2 m against data from 1.0 m; the "
        f"latent filters trained for {args.steps} optimiser steps each (cap {args.max_seconds:.0f} "
        f"s), batch 16, windows of 10 steps, `AlphaMDFConfig.cpu` defaults; "
        f"{torch.get_num_threads()} thread, {platform.machine()}).",
        "",
        "| filter | kind | steps | s | RMSE | NEES mean | NEES median |",
        "|---|---|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        mark = (
            " (beats the wrong model)" if r["kind"] == "latent" and r["rmse"] < best_wrong else ""
        )
        lines.append(
            f"| {r['filter']}{mark} | {r['kind']} | {r.get('steps', '-')} | "
            f"{r.get('seconds', 0):.0f} | {r['rmse']:.4f} | {r['nees_mean']:.2f} | "
            f"{r['nees_median']:.2f} |"
        )
    beaten = [r["filter"] for r in rows if r["kind"] == "latent" and r["rmse"] < best_wrong]
    lines += [
        "",
        f"Claim (α-MDF beats the wrong-length classical filter in RMSE): "
        f"**{'met' if 'amdf' in beaten else 'not met'}** (best wrong-model RMSE {best_wrong:.4f}; "
        f"latent filters that beat it: {', '.join(beaten) or 'none'}).",
    ]
    text = "\n".join(lines)
    payload = {"seed": SEED, "steps": args.steps, "config": config.to_dict(), "rows": rows}
    write_json_atomic(RESULTS, payload)
    print(text)
    if args.write_docs:
        replace_section(ROOT / "docs" / "results.md", "amdf-pendulum", text)


if __name__ == "__main__":
    main()
