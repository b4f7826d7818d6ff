#!/usr/bin/env python
"""Soft-robot Table 1 (IMU only) on a dataset file: ``compare --data`` beside the experiment harness.

    python benchmarks/softrobot_table1_data.py                      # 60 trials x 90 frames, 3 folds, 60 steps (about 20 min)
    python benchmarks/softrobot_table1_data.py --train-steps 300 --threads 4
    python benchmarks/softrobot_table1_data.py --data my_arm.h5 --no-docs

A soft-arm file with the IMU alone is simulated (``generate(..., images=False)``: no OpenGL
needed) unless ``--data`` names one. The same file then goes through both entry points with the
same filters (dEKF, DPF, dPF-M-lrn, dEnKF, α-MDF), folds, seed, optimiser-step budget, batch and
particle count: ``filterkit compare --data FILE --modalities imu`` (run through the CLI) and
``ExperimentSession(ExperimentConfig(data=FILE))`` with the training options ``compare --data``
uses (windows on the truth, ``initial_error_std=0``; α-MDF's default loss,
``paper_latent_loss=False``). A filter's two results *agree* when their means differ by no more
than the sum of their standard errors over folds. Writes
``benchmarks/results/softrobot_table1_data.json`` (settings, the file, the folds, both tables,
optimiser steps and seconds of every training run) and the section ``softrobot-table1-data`` of
``docs/results.md``.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from results_page import replace_section  # noqa: E402

from filterkit.atomic import write_json_atomic  # noqa: E402
from filterkit.cli import main as filterkit_main  # noqa: E402
from filterkit.data import fingerprint  # noqa: E402

COMMAND = "python benchmarks/softrobot_table1_data.py"
SECTION = "softrobot-table1-data"
FILTERS = ("dekf", "dpf", "dpf-m-lrn", "denkf", "amdf")
GROUP = {"amdf": "imu-latent"}  # the harness's group of each filter (the rest: imu-learned)
LABELS = {"dekf": "dEKF", "dpf": "DPF", "dpf-m-lrn": "dPF-M-lrn", "denkf": "dEnKF", "amdf": "α-MDF"}
SCORES = {  # our name: (compare --data's score, the harness's score, unit)
    "ee": ("position_error_cm", "ee_mae_cm", "cm"),
    "orientation": ("orientation_error_deg", "orientation_deg", "deg"),
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog=COMMAND, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--data", type=Path, help="a soft-arm dataset file (default: simulate one)")
    parser.add_argument("--trials", type=int, default=60, help="simulated trials (default 60)")
    parser.add_argument("--steps-per-trial", type=int, default=90, help="frames per trial (90)")
    parser.add_argument("--seed", type=int, default=0, help="data, folds and training seed (0)")
    parser.add_argument("--folds", type=int, default=3, help="k folds by trial (default 3)")
    parser.add_argument(
        "--train-steps",
        type=int,
        default=60,
        help="optimiser steps per model and fold, the pre-training included (default 60)",
    )
    parser.add_argument("--batch-size", type=int, default=16, help="windows per step (16)")
    parser.add_argument("--particles", type=int, default=100, help="DPF particles at test (100)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    parser.add_argument("--results-dir", type=Path, default=ROOT / "benchmarks" / "results")
    parser.add_argument("--docs", type=Path, default=ROOT / "docs" / "results.md")
    parser.add_argument("--no-docs", action="store_true", help="write the JSON only")
    parser.add_argument(
        "--docs-only", action="store_true", help="re-render the section from the saved JSON"
    )
    parser.add_argument("--quiet", action="store_true", help="no progress lines")
    return parser


def check_args(args: argparse.Namespace) -> None:
    """Raise ValueError naming the first option out of range."""
    for name in ("trials", "steps_per_trial", "folds", "train_steps", "batch_size", "particles"):
        value = getattr(args, name)
        if value < 1:
            flag = "--" + name.replace("_", "-")
            raise ValueError(f"{flag}: expected a positive integer, got {value}")
    if args.threads < 1:
        raise ValueError(f"--threads: expected a positive integer, got {args.threads}")
    if args.folds < 2:
        raise ValueError(
            f"--folds: expected at least 2 (a standard error needs 2), got {args.folds}"
        )
    if args.data is not None and not args.data.is_file():
        raise ValueError(f"--data: expected a dataset file, got {str(args.data)!r}")


def log(message: str) -> None:
    print(f"[table1-data] {time.strftime('%H:%M:%S')} {message}", file=sys.stderr, flush=True)


def simulate(args: argparse.Namespace, folder: Path) -> Path:
    """The IMU-only soft-arm file of ``args`` in ``folder``."""
    from filterkit.apps.softrobot import generate

    return generate(
        args.trials,
        16,  # the image size: unused, no image is rendered (images=False)
        args.seed,
        folder / "softrobot_imu.h5",
        steps_per_trial=args.steps_per_trial,
        images=False,
        progress=not args.quiet,
    )


def run_compare(args: argparse.Namespace, path: Path, folder: Path) -> tuple[dict, list[str]]:
    """``filterkit compare --data`` through the CLI; its JSON and the command line."""
    out = folder / "compare.json"
    argv = ["compare", "--data", str(path), "--filters", ",".join(FILTERS), "--modalities", "imu"]
    argv += ["--folds", str(args.folds), "--seed", str(args.seed)]
    argv += ["--train-steps", str(args.train_steps), "--batch-size", str(args.batch_size)]
    argv += ["--particles", str(args.particles), "--json", str(out)]
    status = filterkit_main(argv)
    if status != 0:
        raise RuntimeError(f"filterkit {' '.join(argv)} exited with status {status}")
    return json.loads(out.read_text()), argv


def run_harness(args: argparse.Namespace, path: Path):
    """The experiment harness's Table 1 (IMU only) on ``path``: its payload and its session."""
    from filterkit.apps.softrobot.experiments import (
        ExperimentConfig,
        ExperimentSession,
        run_experiment,
    )

    n = args.train_steps
    config = ExperimentConfig(
        data=str(path),
        folds=args.folds,
        seed=args.seed,
        pretrain_steps=n,
        learned_steps=n,
        latent_imu_steps=n,
        latent_steps=n,
        batch_size=args.batch_size,
        eval_particles=args.particles,
        # compare --data's training: windows on the truth and alpha-MDF's default loss.
        initial_error_std=0.0,
        paper_latent_loss=False,
    )
    session = ExperimentSession(config, progress=False, log=None if args.quiet else log)
    return run_experiment("table1-imu", session), session


def same_folds(compared: dict, harness: dict) -> bool:
    """Whether both ran the same fit, validation and test trials in every fold."""
    splits = compared["details"]["splits"]
    return [(s["fit"], s["val"], s["test"]) for s in splits] == [
        (f["fit"], f["val"], f["test"]) for f in harness["folds"]
    ]


def agreement(compared: dict, harness: dict, folds: int) -> list[dict]:
    """Per filter: both scores with their standard errors, the difference, whether they agree,
    and each path's optimiser steps and training seconds per fold."""
    ours = {row["filter"]: row for row in compared["results"]}
    theirs = {row["filter"]: row for row in harness["rows"]}
    runs = harness["training_runs"]
    rows = []
    for name in FILTERS:
        row: dict = {"filter": name}
        for score, (key_c, key_h, _) in SCORES.items():
            a, a_se = ours[name]["scores"][key_c], ours[name]["scores_se"][key_c]
            b, b_se = theirs[name][key_h], theirs[name][f"{key_h}_se"]
            row[score] = {
                "compare": a,
                "compare_se": a_se,
                "harness": b,
                "harness_se": b_se,
                "difference": a - b,
                "agree": abs(a - b) <= a_se + b_se,
            }
        group = GROUP.get(name, "imu-learned")
        row["training"] = {
            "compare": [fold[name] for fold in compared["details"]["training_per_fold"]],
            "harness": [runs[f"{group}/fold{k}/{name}"] for k in range(folds)],
        }
        rows.append(row)
    return rows


def _under_trained(payload: dict, references: dict) -> str:
    """A clause naming the filters (``compare --data``'s rows) that do not beat the mean pose."""
    mean = references["mean-train-state"]["position_error_cm"]
    behind = [
        LABELS[row["filter"]]
        for row in payload["compare"]["results"]
        if row["filter"] in LABELS and row["scores"]["position_error_cm"] >= mean
    ]
    if not behind:
        return ""
    return (
        f"; with {payload['settings']['train_steps']} steps {', '.join(behind)} do not beat the "
        "mean pose: the table tests that the two entry points agree, not how good the filters get"
    )


def markdown(payload: dict) -> str:
    """The docs/results.md section."""
    s, rows = payload["settings"], payload["rows"]
    data = payload["data"]
    # The simulated file lived in a temporary folder: the command names it FILE.
    command = list(payload["compare_command"][:-2])  # without --json and its temporary path
    command[2] = data["path"] or "FILE"
    source = (
        f"`{data['path']}`"
        if data["kind"] == "file"
        else f"a simulated soft arm with the IMU alone (`generate(trials={data['trials']}, "
        f"seed={data['seed']}, steps_per_trial={data['steps_per_trial']}, images=False)`, "
        f"fingerprint `{data['fingerprint'][:16]}`)"
    )
    lines = [
        "## Soft robot, Table 1 (IMU only) on a dataset file: `compare --data` and the harness",
        "",
        f"Command: `{payload['command']}`. Data: {source}, {data['sequences']} trials x "
        f"{data['steps']} frames. Both paths: the same {s['folds']} folds by trial (checked: "
        f"{'identical' if payload['same_folds'] else 'NOT identical'}), seed {s['seed']}, "
        f"{s['train_steps']} optimiser steps per model and fold (the process-model pre-training "
        f"too; no wall-clock cap), batch {s['batch_size']}, {s['particles']} particles at test, "
        f"{s['threads']} torch thread(s); scored from step 3 of every test trial, mean ± standard "
        "error over folds. `compare --data` ran through the CLI "
        f"(`filterkit {' '.join(command)}`) in "
        f"{payload['seconds']['compare']:.0f} s; the harness (`ExperimentSession` on the file, "
        "`initial_error_std=0`, `paper_latent_loss=False`) in "
        f"{payload['seconds']['harness']:.0f} s.",
        "",
        "| filter | EE (cm): compare --data | EE (cm): harness | agree | orientation (deg): "
        "compare --data | orientation (deg): harness | agree |",
        "|---|---:|---:|:-:|---:|---:|:-:|",
    ]
    for row in rows:
        cells = []
        for score in SCORES:
            r = row[score]
            cells += [
                f"{r['compare']:.2f} ± {r['compare_se']:.2f}",
                f"{r['harness']:.2f} ± {r['harness_se']:.2f}",
                "yes" if r["agree"] else "**no**",
            ]
        lines.append(f"| {LABELS[row['filter']]} | " + " | ".join(cells) + " |")
    counts = {score: sum(row[score]["agree"] for row in rows) for score in SCORES}
    references = {row["filter"]: row["scores"] for row in payload["compare"]["results"]}
    lines += [
        "",
        "For scale (`compare --data`'s reference rows): holding the first pose of a trial gives "
        f"{references['hold-start']['position_error_cm']:.2f} cm and "
        f"{references['hold-start']['orientation_error_deg']:.2f} deg, the mean training pose "
        f"{references['mean-train-state']['position_error_cm']:.2f} cm and "
        f"{references['mean-train-state']['orientation_error_deg']:.2f} deg"
        + _under_trained(payload, references)
        + ".",
        "",
        f"**Agreement within the standard errors** (|difference| <= the sum of both standard "
        f"errors): EE error {counts['ee']} of {len(rows)} filters, orientation "
        f"{counts['orientation']} of {len(rows)}.",
        "",
        "What still differs between the two paths, by design: `compare --data` trains on windows "
        "cut from the training trials every 5 steps and validates on non-overlapping windows; the "
        "harness samples windows anywhere in whole trials and validates on whole trials. The "
        "differentiable filters normalise inside the filter (`compare --data`) or outside it (the "
        "harness), which is the same arithmetic. The hold-start references differ (step 0 "
        "held, against step 2 in the harness) and are not part of this table.",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    args = build_parser().parse_args(argv)
    try:
        check_args(args)
    except ValueError as error:
        print(f"{COMMAND}: {error}", file=sys.stderr)
        return 2
    saved = args.results_dir / "softrobot_table1_data.json"
    if args.docs_only:
        text = markdown(json.loads(saved.read_text()))
        replace_section(args.docs, SECTION, text)
        print(text, flush=True)
        return 0
    torch.set_num_threads(args.threads)
    start = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="filterkit-table1-data-") as scratch:
        folder = Path(scratch)
        path = args.data if args.data is not None else simulate(args, folder)
        log(f"data {path}")
        begin = time.perf_counter()
        compared, compare_argv = run_compare(args, path, folder)
        temporary = {str(folder / "compare.json"): "OUT.json"}
        if args.data is None:
            temporary[str(path)] = "FILE"
        compare_s = time.perf_counter() - begin
        log(f"compare --data done in {compare_s:.0f} s")
        begin = time.perf_counter()
        harness, session = run_harness(args, path)
        harness_s = time.perf_counter() - begin
        log(f"harness done in {harness_s:.0f} s")
        data = {
            "kind": "file" if args.data is not None else "simulated",
            "path": str(path) if args.data is not None else None,
            "trials": args.trials,
            "steps_per_trial": args.steps_per_trial,
            "seed": args.seed,
            "fingerprint": fingerprint(path),
            "sequences": len(session.dataset),
            "steps": session.raw.steps,
        }
    payload = {
        "command": " ".join([COMMAND, *argv]),
        # The temporary folder is gone after the run: the command names its files generically.
        "compare_command": [temporary.get(a, a) for a in compare_argv],
        "settings": {
            name: getattr(args, name)
            for name in ("folds", "seed", "train_steps", "batch_size", "particles", "threads")
        },
        "data": data,
        "same_folds": same_folds(compared, harness),
        "folds": harness["folds"],
        "rows": agreement(compared, harness, args.folds),
        "compare": compared,
        "harness": {key: harness[key] for key in ("rows", "config", "training_runs", "source")},
        "seconds": {
            "compare": compare_s,
            "harness": harness_s,
            "total": time.perf_counter() - start,
        },
        "torch": torch.__version__,
    }
    # The temporary file's path means nothing once it is gone: record the generation instead.
    payload["harness"]["config"] = {**payload["harness"]["config"], "data": data["path"]}
    payload["harness"]["source"] = {**payload["harness"]["source"], "path": data["path"]}
    payload["compare"] = {**compared, "task": data["path"] or "the simulated file"}
    write_json_atomic(saved, payload)
    text = markdown(payload)
    if not args.no_docs:
        replace_section(args.docs, SECTION, text)  # reads the page afresh, writes atomically
    print(text, flush=True)
    return 0 if payload["same_folds"] else 1


if __name__ == "__main__":
    sys.exit(main())
