"""Do the innovations say when a learned filter's error on unseen trials outgrows its covariance?
(issue 23, item 2)

Runs ``compare_dataset`` (the Kalman-form filters, whose runs report innovations: dEKF and
dEnKF by default; IMU; 3 folds; the default 'windows' calibration, or with ``--calibration
refit`` the refit one, whose held-out twin gives both the scale and the reference NIS) and re-runs every trained
filter, in normalised units and with its scale set to 1, on its fold's validation windows and
test trials. Per filtered step it keeps the NEES of the state error and the NIS of the
innovation (e^T S^-1 e, S the filter's innovation covariance). On the test trials it reports

* the rank correlation of NEES and NIS, per step and per trial (trial means);
* mean NEES and collapsed steps (NEES beyond the chi-square quantile 1 - 1e-6) with the
  library's fitted scalar ``s`` alone, and with a covariance matched to the innovations as
  classical adaptive Kalman filters match theirs (Mehra 1970): at step t of a trial the
  covariance is ``s * max(1, m_t / m_val) * P_t``, where ``m_t`` is that trial's mean NIS over
  its steps up to t (what the filter has seen so far, nothing later) and ``m_val`` the mean NIS
  on the validation windows the scalar was fitted on. No parameter is fitted on the test
  trials, and the means (the errors) do not change: only the reported covariance does.

    python benchmarks/innovation_scale_study.py --data arm.h5 --seed 0 --out arm_s0.json
    python benchmarks/innovation_scale_study.py --data robot.h5 --trial-window 90 --seed 0 ...
    python benchmarks/innovation_scale_study.py --table benchmarks/results/innovation_scale_study.json

``--table`` prints the markdown table of a results file whose ``runs`` hold such runs by name
(benchmarks/results/innovation_scale_study.json: both files, both seeds).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch
from calibration_floor_study import run_record, trained_folds
from scipy.stats import chi2, spearmanr

from filterkit.atomic import write_json_atomic
from filterkit.protocol import evaluation_view

FILTERS = ["dekf", "denkf"]
WINDOWS = (1, 5, 10, 20)
"""Sliding windows (steps) of the matching variants that respond faster than the running mean."""


def _quadratic(error: torch.Tensor, covariance: torch.Tensor) -> torch.Tensor:
    """e^T C^-1 e over the last axes: [B, T, D], [B, T, D, D] -> [B, T]."""
    solved = torch.linalg.solve(covariance, error.unsqueeze(-1))
    return (error.unsqueeze(-2) @ solved).squeeze(-1).squeeze(-1)


def _steps(model, data, valid: torch.Tensor, seed: int) -> dict[str, np.ndarray]:
    """NEES [B, T-1] and NIS of every step (scale 1), with the running mean NIS per trial."""
    model.eval()
    with torch.no_grad():
        result, truth = model._run_window_normalized(
            data, generator=torch.Generator().manual_seed(seed)
        )
    innovations = [k for k in result.diagnostics if k.startswith("innovation/")]
    if len(innovations) != 1:
        raise RuntimeError(f"expected one sensor's innovations, got {innovations or 'none'}")
    sensor = innovations[0].split("/", 1)[1]
    nees = _quadratic((truth - result.means).double(), result.covariances.double())
    nis = _quadratic(
        result.diagnostics[innovations[0]].double(),
        result.diagnostics[f"innovation_covariance/{sensor}"].double(),
    )
    # Padded steps (past a trial's end) come after its own steps: they never enter its mean.
    running = torch.cumsum(nis, 1) / torch.arange(1, nis.shape[1] + 1, dtype=nis.dtype)
    trial = torch.arange(valid.shape[0])[:, None].expand_as(valid)
    step = torch.arange(valid.shape[1])[None, :].expand_as(valid)
    return {
        "nees": nees[valid].numpy(),
        "nis": nis[valid].numpy(),
        "running_nis": running[valid].numpy(),
        **{f"window_nis_{w}": trailing_mean(nis, w)[valid].numpy() for w in WINDOWS},
        "trial": trial[valid].numpy(),
        "step": step[valid].numpy(),
    }


def trailing_mean(values: torch.Tensor, window: int) -> torch.Tensor:
    """The mean of each row's last ``window`` values up to and including step t, [B, T] (fewer
    at the start): what a matching over a sliding window has seen at t."""
    total = torch.cumsum(values, 1)
    before = torch.nn.functional.pad(total, (window, 0))[:, : values.shape[1]]
    count = torch.arange(1, values.shape[1] + 1, dtype=values.dtype).clamp_max(window)
    return (total - before) / count


def matched_scale(scale: float, running_nis: np.ndarray, reference: float) -> np.ndarray:
    """The covariance scale of each step matched to the innovations: the fitted ``scale``, times
    the trial's mean NIS so far over the validation windows' mean NIS where that is above 1
    (the covariance is inflated where the innovations are larger than where it was fitted,
    never shrunk)."""
    return scale * np.maximum(1.0, running_nis / reference)


def _scores(nees: np.ndarray, scale: np.ndarray | float, dim: int) -> dict:
    scaled = nees / scale
    return {
        "mean_nees": float(scaled.mean()),
        "collapsed": int((scaled > chi2.isf(1e-6, dim)).sum()),
        "steps": int(scaled.size),
    }


def _unscaled(model, fold, data, valid, seed: int) -> dict[str, np.ndarray]:
    """:func:`_steps` of ``model`` as evaluated in ``fold``, with its covariance scale at 1."""
    model = evaluation_view(model, fold.protocol)
    scale = float(model.covariance_scale)
    model.covariance_scale.fill_(1.0)
    try:
        return _steps(model, data, valid, seed)
    finally:
        model.covariance_scale.fill_(scale)


def study(model, fold, seed: int, *, twin=None) -> dict:
    """One trained filter of one fold: correlations and both calibrations' test scores.

    The reference NIS is the mean on the validation windows (where the 'windows' scalar is
    fitted) or, given the refit calibration's held-out ``twin`` (its model and fold), the twin's
    mean on its held-out sequences, where the scale the model carries was fitted."""
    scale = float(model.covariance_scale)
    if twin is None:
        every = torch.ones(fold.val.data.batch_size, fold.val.data.steps - 1, dtype=torch.bool)
        val = _unscaled(model, fold, fold.val.data, every, fold.protocol.seed + 2000)
    else:
        twin_model, twin_fold = twin
        held_out = twin_fold.calibration
        val = _unscaled(twin_model, twin_fold, held_out.data, held_out.valid[:, 1:], seed)
    test = _unscaled(model, fold, fold.test.data, fold.test.valid[:, 1:], seed + fold.index)
    dim = fold.test.data.states.shape[-1]
    reference = float(val["nis"].mean())
    matched = matched_scale(scale, test["running_nis"], reference)
    trials = np.unique(test["trial"])
    per_trial = [
        (test["nees"][test["trial"] == k].mean(), test["nis"][test["trial"] == k].mean())
        for k in trials
    ]
    window_scores = {
        f"window_{w}": _scores(
            test["nees"], matched_scale(scale, test[f"window_nis_{w}"], reference), dim
        )
        for w in WINDOWS
    }
    # Both: the running mean's factor, raised where the last steps' innovations are larger still.
    both = np.maximum(matched, matched_scale(scale, test["window_nis_5"], reference))
    collapsed = test["nees"] / matched > chi2.isf(1e-6, dim)
    return {
        "fold": fold.index,
        "scale": scale,
        "reference_mean_nis": reference,
        "reference": "the validation windows" if twin is None else "the twin's held-out trials",
        "test_mean_nis": float(test["nis"].mean()),
        "rank_correlation_per_step": float(spearmanr(test["nees"], test["nis"]).correlation),
        "rank_correlation_per_trial": float(spearmanr(*zip(*per_trial)).correlation),
        "trials": len(trials),
        "scalar": _scores(test["nees"], scale, dim),
        "innovation_matched": _scores(test["nees"], matched, dim),
        **window_scores,
        "running_or_window_5": _scores(test["nees"], both, dim),
        # Where the matched filter's collapsed steps fall: their step in the trial and how their
        # NIS ranks among all test steps (a percentile near 100: the innovation flagged them).
        "matched_collapsed_steps": test["step"][collapsed].tolist(),
        "matched_collapsed_nis_percentile": [
            float((test["nis"] <= value).mean() * 100) for value in test["nis"][collapsed]
        ],
    }


def scored_filters(captured: list, *, refit: bool) -> list[tuple]:
    """``(fold, name, model, twin)`` for every scored filter of the captured trainings, ``twin``
    its held-out twin ``(model, fold)`` under the refit calibration (None otherwise).

    Under 'refit' each fold trains twice: first the held-out twin (its fold keeps the held-out
    sequences, its scales go to the second run), then the filters that are scored."""
    twins = {fold.index: (fold, models) for fold, models in captured if fold.calibration}
    out = []
    for fold, models in captured:
        if fold.calibration is not None:
            continue
        for name, model in models.items():
            twin = None
            if refit:
                twin_fold, twin_models = twins[fold.index]
                twin = (twin_models[name], twin_fold)
            out.append((fold, name, model, twin))
    return out


def table(runs: dict) -> str:
    """Markdown: per run and filter, the test trials' mean NEES (mean over folds) and collapsed
    steps (summed) with the scalar and matched (and, for runs that scored them, the sliding-window
    variants), and the per-step rank correlations by fold."""
    windows = all("window_5" in r for run in runs.values() for r in run["records"])
    kinds = ["scalar", "innovation_matched"]
    header = "| run | filter | scalar: NEES, collapsed | matched: NEES, collapsed "
    if windows:
        kinds += [f"window_{w}" for w in WINDOWS] + ["running_or_window_5"]
        header += "".join(f"| window {w} " for w in WINDOWS) + "| running or window 5 "
    lines = [
        header + "| rank correlation NEES-NIS per step (per trial), by fold |",
        "|---|---|" + "---:|" * len(kinds) + "---|",
    ]
    for run_name, run in runs.items():
        for name in dict.fromkeys(r["filter"] for r in run["records"]):
            folds = [r for r in run["records"] if r["filter"] == name]
            cells = []
            for kind in kinds:
                nees = np.mean([r[kind]["mean_nees"] for r in folds])
                cells.append(f"{nees:.1f}, {sum(r[kind]['collapsed'] for r in folds)}")
            correlations = " / ".join(
                f"{r['rank_correlation_per_step']:.2f} ({r['rank_correlation_per_trial']:.2f})"
                for r in folds
            )
            lines.append(f"| {run_name} | {name} | {' | '.join(cells)} | {correlations} |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--table", type=Path, help="print the table of a results file, run nothing")
    parser.add_argument("--data")
    parser.add_argument("--trial-window", type=int, default=None)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--train-steps", type=int, default=300)
    parser.add_argument("--filters", default=",".join(FILTERS))
    parser.add_argument("--calibration", choices=["windows", "refit"], default="windows")
    parser.add_argument("--out", type=Path)
    args = parser.parse_args()
    if args.table is not None:
        print(table(json.loads(args.table.read_text())["runs"]))
        return
    if args.data is None or args.out is None:
        parser.error("--data and --out: both expected for a run (or --table FILE)")
    if not args.out.parent.is_dir():
        parser.error(f"--out: folder {args.out.parent} does not exist")
    filters = args.filters.split(",")
    start = time.perf_counter()
    comparison, captured = trained_folds(args, filters, calibration=args.calibration)
    records = []
    for fold, name, model, twin in scored_filters(captured, refit=args.calibration == "refit"):
        records.append({"filter": name, **study(model, fold, args.seed, twin=twin)})
        r = records[-1]
        print(
            f"{name} fold {r['fold']}: rank correlation {r['rank_correlation_per_step']:.2f} "
            f"(per trial {r['rank_correlation_per_trial']:.2f}); NEES / collapsed "
            f"{r['scalar']['mean_nees']:.1f} / {r['scalar']['collapsed']} with the scalar, "
            f"{r['innovation_matched']['mean_nees']:.1f} / "
            f"{r['innovation_matched']['collapsed']} matched",
            flush=True,
        )
    record = run_record("innovation_scale_study.py", args, filters, comparison, start, records)
    write_json_atomic(args.out, record)


if __name__ == "__main__":
    main()
