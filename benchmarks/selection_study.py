"""How much of the dEKF's fold-to-fold spread is model selection? (issue 23, item 3)

Runs the issue's comparison (``compare_dataset``: dEKF, IMU, 3 folds, the default calibration)
twice on one file and seed: validated on each fold's held-out trials (the selection before
issue 23's change: one or two trials; :data:`filterkit.comparison.folds.MIN_VALIDATION_WINDOWS`
set to 0 for that run) and on the inner split by windows of the training trials (the library's
selection). Every validation keeps a copy of the parameters; after training, each copy is
scored on the fold's test trials, which gives the test tip error at every validated step.
From those curves, per fold: the error at the kept step (the scheme's own selection, checked
against the comparison's row), at the last step (no selection), at the step a moving mean of
three validations would keep, and at the step best on the test trials (a bound on what any
selection could do, not a method). The standard error over folds of each, and of each minus
hold-start (the fold's difficulty taken out), says how much of the spread a selection can
remove.

    python benchmarks/selection_study.py --data arm.h5 --seed 0 --out arm_s0.json
    python benchmarks/selection_study.py --data robot.h5 --trial-window 90 --seed 0 --out ...
    python benchmarks/selection_study.py --table FILE [FILE ...]     # the saved runs' tables
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from contextlib import contextmanager
from pathlib import Path

import torch

from filterkit.atomic import write_json_atomic
from filterkit.comparison import compare_dataset, fold_runs, folds
from filterkit.data import fingerprint
from filterkit.protocol import ProtocolConfig, evaluation_view
from filterkit.training import Trainer

SCHEMES = {
    "held-out trials": (0, folds.VALIDATION_WINDOW_FRACTION),
    "windows": (folds.MIN_VALIDATION_WINDOWS, folds.VALIDATION_WINDOW_FRACTION),
    "windows 2/5": (folds.MIN_VALIDATION_WINDOWS, 0.4),
}
"""Each validation scheme and the MIN_VALIDATION_WINDOWS and VALIDATION_WINDOW_FRACTION that
give it: the held-out trials, the library's inner split (a fifth of the blocks) and one with
twice the validation windows (two fifths of the blocks, fewer training windows)."""

DEFAULT_SCHEMES = ("held-out trials", "windows")

SELECTIONS = ("kept", "validation tip error", "last", "smoothed", "best on test")
"""``kept``: the least validation loss (the MSE of all normalised state columns, what the
trainer keeps); ``validation tip error``: the least tip error on the same validation windows
(the comparison's score); ``last``: the last step; ``smoothed``: the least moving mean of three
validation losses; ``best on test``: the least test error (a bound, not a method)."""


@contextmanager
def _snapshots():
    """While open, the trainer's every validation copies the model's parameters:
    ``{id(model): [(step, val_loss, state)]}``, filled as training runs."""
    kept: dict[int, list] = {}
    validate = Trainer._validate

    def validate_and_copy(self, shard):
        value = validate(self, shard)
        state = {k: v.detach().clone() for k, v in self.model.state_dict().items()}
        kept.setdefault(id(self.model), []).append((self.step, value, state))
        return value

    Trainer._validate = validate_and_copy
    try:
        yield kept
    finally:
        Trainer._validate = validate


@contextmanager
def _captured_folds():
    """While open, the fold runner keeps ``[(run, fold, {name: model})]`` for every fold's
    learned filters."""
    captured, current = [], {}
    rows, train = fold_runs._learned_rows, fold_runs.train_learned_filters

    def learned_rows(run, fold, records, **options):
        current.update(run=run, fold=fold)
        return rows(run, fold, records, **options)

    def train_and_keep(*args, **options):
        models = train(*args, **options)
        captured.append((current["run"], current["fold"], models))
        return models

    fold_runs._learned_rows, fold_runs.train_learned_filters = learned_rows, train_and_keep
    try:
        yield captured
    finally:
        fold_runs._learned_rows, fold_runs.train_learned_filters = rows, train


def _tip_error(run, fold, name: str, means) -> float:
    row = fold_runs._scored(run, fold, name, means, None, 0.0)
    return float(row.scores["position_error_cm"])


def _test_error(run, fold, name: str, model) -> float:
    """The tip error (cm) of ``model`` on the fold's test trials, as the comparison scores it."""
    with torch.no_grad():
        result, _ = evaluation_view(model, fold.protocol).run_window(
            fold.test.data, generator=torch.Generator().manual_seed(run.seed + fold.index)
        )
    return _tip_error(run, fold, name, result.means[:, run.scored_from - 1 :])


def _validation_tip_error(run, fold, name: str, model) -> float:
    """The tip error (cm) of ``model`` on the fold's validation windows (every filtered step)."""
    from filterkit.data import layout_errors

    data = fold.val.data
    with torch.no_grad():
        result, _ = evaluation_view(model, fold.protocol).run_window(
            data, generator=torch.Generator().manual_seed(fold.protocol.seed)
        )
    truth = run.embedding.restore(data.states[:, 1:])
    valid = torch.ones(truth.shape[:2], dtype=torch.bool)
    return float(
        layout_errors(run.embedding.restore(result.means), truth, valid, run.layout)[
            "position_error_cm"
        ]
    )


def _smoothed_choice(losses: list[float]) -> int:
    """Index of the least moving mean of three validation losses (two at the ends)."""
    means = [
        sum(losses[max(0, i - 1) : i + 2]) / len(losses[max(0, i - 1) : i + 2])
        for i in range(len(losses))
    ]
    return min(range(len(means)), key=means.__getitem__)


def _fold_record(run, fold, name: str, model, snapshots: list, scores: dict) -> dict:
    """One fold's test-error curve over the validated steps and each selection's step and error
    (``scores``: the comparison's per-fold scores of the filter and of hold-start)."""
    final = {k: v.detach().clone() for k, v in model.state_dict().items()}
    curve = []
    for step, loss, state in snapshots:
        model.load_state_dict(state)
        curve.append(
            {
                "step": step,
                "val_loss": loss,
                "val_cm": _validation_tip_error(run, fold, name, model),
                "test_cm": _test_error(run, fold, name, model),
            }
        )
    model.load_state_dict(final)
    losses = [c["val_loss"] for c in curve]
    finite = [i for i, v in enumerate(losses) if math.isfinite(v)]
    chosen = {
        "kept": min(finite, key=losses.__getitem__),
        "validation tip error": min(range(len(curve)), key=lambda i: curve[i]["val_cm"]),
        "last": len(curve) - 1,
        "smoothed": _smoothed_choice(losses),
        "best on test": min(range(len(curve)), key=lambda i: curve[i]["test_cm"]),
    }
    kept_error = curve[chosen["kept"]]["test_cm"]
    row_error = scores[name]
    if not math.isclose(kept_error, row_error, rel_tol=1e-6, abs_tol=1e-6):
        raise RuntimeError(
            f"fold {fold.index}: the kept step's test error {kept_error} is not the comparison's "
            f"{row_error}: the snapshots do not replay the run"
        )
    return {
        "fold": fold.index,
        "hold_start_cm": scores["hold-start"],
        "curve": curve,
        "steps": {k: curve[i]["step"] for k, i in chosen.items()},
        "errors_cm": {k: curve[i]["test_cm"] for k, i in chosen.items()},
    }


def _run_scheme(args, scheme: str) -> dict:
    library = folds.MIN_VALIDATION_WINDOWS, folds.VALIDATION_WINDOW_FRACTION
    folds.MIN_VALIDATION_WINDOWS, folds.VALIDATION_WINDOW_FRACTION = SCHEMES[scheme]
    start = time.perf_counter()
    try:
        with _snapshots() as kept, _captured_folds() as captured:
            comparison = compare_dataset(
                args.data,
                ["dekf"],
                modalities=["imu"],
                folds=3,
                seed=args.seed,
                protocol=ProtocolConfig(train_steps=args.train_steps, seed=args.seed),
                trial_window=args.trial_window,
            )
    finally:
        folds.MIN_VALIDATION_WINDOWS, folds.VALIDATION_WINDOW_FRACTION = library
    details = comparison.details
    per_fold = details["scores_per_fold"]
    records = []
    for index, (run, fold, models) in enumerate(captured):
        scores = {n: float(per_fold[n][index]["position_error_cm"]) for n in ("dekf", "hold-start")}
        model = models["dekf"]
        records.append(_fold_record(run, fold, "dekf", model, kept[id(model)], scores))
    row = next(r for r in comparison.results if r.filter == "dekf")
    return {
        "scheme": scheme,
        # The kept steps' calibrated covariances, as the comparison reports them.
        "nees": {
            "mean": row.nees,
            "collapsed": row.nees_collapsed,
            "bounds": [row.nees_low, row.nees_high],
        },
        "nees_per_fold": details["nees_per_fold"]["dekf"],
        "validation_per_fold": details["validation_per_fold"],
        "kept_step_per_fold": details["kept_step_per_fold"],
        "training_per_fold": [
            {k: r["dekf"][k] for k in ("steps", "seconds")} for r in details["training_per_fold"]
        ],
        "wall_seconds": round(time.perf_counter() - start, 1),
        "folds": records,
    }


def _mean_se(values: list[float]) -> tuple[float, float]:
    n = len(values)
    mean = sum(values) / n
    var = sum((v - mean) ** 2 for v in values) / (n - 1) if n > 1 else math.nan
    return mean, math.sqrt(var / n)


def summary(record: dict) -> str:
    """A markdown table of one saved run: each scheme and selection, tip error mean ± s.e. over
    folds, the same minus hold-start and minus the best step on the test trials (what the
    selection cost), and the steps per fold."""
    lines = [
        f"{record['data']}, seed {record['seed']} ({record['train_steps']} optimiser steps)",
        "",
        "| validation | selection | tip error (cm) | minus hold-start (cm) "
        "| minus best on test (cm) | step per fold |",
        "|---|---|---:|---:|---:|---|",
    ]
    for run in record["schemes"]:
        for selection in SELECTIONS:
            errors = [f["errors_cm"][selection] for f in run["folds"]]
            cells = [
                _mean_se(errors),
                _mean_se([e - f["hold_start_cm"] for e, f in zip(errors, run["folds"])]),
                _mean_se(
                    [e - f["errors_cm"]["best on test"] for e, f in zip(errors, run["folds"])]
                ),
            ]
            steps = "/".join(str(f["steps"][selection]) for f in run["folds"])
            lines.append(
                f"| {run['scheme']} | {selection} | {cells[0][0]:.2f} ± {cells[0][1]:.2f} | "
                f"{cells[1][0]:+.2f} ± {cells[1][1]:.2f} | {cells[2][0]:+.2f} ± {cells[2][1]:.2f} "
                f"| {steps} |"
            )
    return "\n".join(lines)


def pooled(records: list[dict]) -> str:
    """A markdown table over the folds of several saved runs: per scheme and selection, the
    mean ± s.e. over all folds of what the selection cost (its error minus the best step's on
    the test trials), and each run's fold-to-fold standard error of the tip error."""
    names = ", ".join(f"{r['data']} seed {r['seed']}" for r in records)
    lines = [
        f"All folds of {len(records)} runs ({names})",
        "",
        "| validation | selection | minus best on test (cm), all folds "
        "| fold-to-fold s.e. of the tip error per run (cm) |",
        "|---|---|---:|---|",
    ]
    for scheme in [s["scheme"] for s in records[0]["schemes"]]:
        runs = [s for r in records for s in r["schemes"] if s["scheme"] == scheme]
        for selection in SELECTIONS:
            cost = [
                f["errors_cm"][selection] - f["errors_cm"]["best on test"]
                for run in runs
                for f in run["folds"]
            ]
            spreads = [
                _mean_se([f["errors_cm"][selection] for f in run["folds"]])[1] for run in runs
            ]
            mean, se = _mean_se(cost)
            lines.append(
                f"| {scheme} | {selection} | {mean:+.2f} ± {se:.2f} | "
                f"{' / '.join(f'{v:.2f}' for v in spreads)} |"
            )
    return "\n".join(lines)


def _shown(path: Path) -> str:
    """A path as the saved command shows it: as given when relative, else its name only (no
    machine path in a committed result)."""
    return path.name if path.is_absolute() else str(path)


def main() -> None:
    if sys.argv[1:2] == ["--table"]:
        records = [json.loads(Path(path).read_text()) for path in sys.argv[2:]]
        for record in records:
            print(summary(record), end="\n\n")
        if len(records) > 1:
            print(pooled(records))
        return
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", required=True, type=Path)
    parser.add_argument("--trial-window", type=int, default=None)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--train-steps", type=int, default=300)
    parser.add_argument("--out", required=True, type=Path)
    parser.add_argument(
        "--schemes",
        default=",".join(DEFAULT_SCHEMES),
        help=f"validation schemes, comma-separated, of: {'; '.join(SCHEMES)}",
    )
    args = parser.parse_args()
    args.schemes = args.schemes.split(",")
    unknown = [s for s in args.schemes if s not in SCHEMES]
    if unknown:
        parser.error(f"--schemes: expected names among {list(SCHEMES)}, got {unknown}")
    if not args.out.parent.is_dir():
        parser.error(f"--out: folder {args.out.parent} does not exist")
    if not args.data.is_file():
        parser.error(f"--data: no file {args.data}")
    torch.set_num_threads(1)
    options = f" --trial-window {args.trial_window}" if args.trial_window else ""
    if args.schemes != list(DEFAULT_SCHEMES):
        options += f" --schemes '{','.join(args.schemes)}'"
    record = {
        "command": f"python benchmarks/selection_study.py --data {_shown(args.data)}{options} "
        f"--seed {args.seed} --train-steps {args.train_steps} --out {_shown(args.out)}",
        "data": args.data.name,
        "data_fingerprint": fingerprint(args.data),
        "seed": args.seed,
        "train_steps": args.train_steps,
        "schemes": [_run_scheme(args, scheme) for scheme in args.schemes],
    }
    write_json_atomic(args.out, record)
    print(summary(record))


if __name__ == "__main__":
    main()
