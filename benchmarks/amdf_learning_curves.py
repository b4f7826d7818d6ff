"""Learning curves of the latent α-MDF filter on the linear task; writes its section of docs/results.md.

For every step budget (optimiser steps; wall-clock only as a cap) each filter is trained from the
same initialisation under the library's protocol (:func:`filterkit.protocol.train_latent_filters`
for amdf, amdf-nomask and latent-enkf; :func:`filterkit.protocol.train_learned_filters` for dattn,
the attention gain in state space) and scored on the test data of
``python -m filterkit compare --task linear --seed 7``: oracle gap (RMSE / exact KF RMSE over the
same steps), NEES (mean and median against the 95% interval), training and validation loss of the
kept model, and the ensemble spread against the error.

A latent filter is trained once, for the largest budget, and the model scored at budget b is the
best validated one among the validations up to step b. Under the protocol that is exactly the
model a run with budget b keeps: the learning rate is constant, batches and draws follow the
seed step by step, and every budget is a validation step (``--separate`` trains every budget
from scratch instead, to check this). dattn's process model is pre-trained for the budget, so it
is trained once per budget.

    python benchmarks/amdf_learning_curves.py --write-docs
    python benchmarks/amdf_learning_curves.py --filters amdf --budgets 3000 --write-docs  # add runs
    python benchmarks/amdf_learning_curves.py --seed 8 --filters amdf --budgets 1000  # another draw

Runs are merged into benchmarks/results/amdf_learning_curves.json by (filter, budget, seed), so
the study can be run one filter at a time (each about 15 minutes on one loaded thread) and a
long budget added later:

    for f in amdf amdf-nomask latent-enkf dattn; do
        python benchmarks/amdf_learning_curves.py --filters $f --write-docs; done

Training windows are 30 steps (27 filtered after the N = 3 lifted ones), batch 8: trained on
7-step windows, the latent EnKF's ensemble spread and error grew along the 197 test steps (its
gain reads the spread), and the long windows cost about what 16 windows of 10 steps did.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from contextlib import contextmanager
from dataclasses import asdict, replace

import torch
from amdf_learning_report import LATENT, ROOT, SEED, STATE_SPACE, write_docs

import filterkit.protocol.latent_protocol as latent_protocol
import filterkit.protocol.learned_protocol as learned_protocol
from filterkit.atomic import write_json_atomic
from filterkit.comparison import latent_config_for, learned_setup_for
from filterkit.metrics import chi2_bounds, nees_summary, rmse
from filterkit.protocol import (
    ProtocolConfig,
    evaluation_view,
    run_latent_filter,
    train_latent_filters,
    train_learned_filters,
)
from filterkit.registry import FilterOptions, make_filter
from filterkit.tasks import get_task

RESULTS = ROOT / "benchmarks" / "results" / "amdf_learning_curves.json"


class RecordingTrainer(learned_protocol.Trainer):
    """The protocol's trainer, unchanged, keeping each run's history and its best-so-far
    weights at every new best validation (``snapshots``: [(step, state_dict)]) for the study."""

    histories: list = []
    snapshots: list = []

    def fit(self, *args, **kwargs):
        """Train as :class:`~filterkit.training.Trainer` does and record the history."""
        RecordingTrainer.snapshots.append([])
        history = super().fit(*args, **kwargs)
        RecordingTrainer.histories.append(history)
        return history

    def _validate(self, shard):
        value = super()._validate(shard)
        if self.history.best_step == self.step:
            RecordingTrainer.snapshots[-1].append((self.step, self._best_state))
        return value


@contextmanager
def recorded_histories():
    """Within the block the protocol trains with :class:`RecordingTrainer`; yields its histories."""
    modules = (learned_protocol, latent_protocol)  # the protocol's modules that train
    originals = [module.Trainer for module in modules]
    RecordingTrainer.histories = []
    RecordingTrainer.snapshots = []
    for module in modules:
        module.Trainer = RecordingTrainer
    try:
        yield RecordingTrainer.histories
    finally:
        for module, original in zip(modules, originals):
            module.Trainer = original


def datasets(task, seed=SEED):
    """Training, validation and test sequences exactly as ``compare`` draws them for ``seed``."""
    test = task.sample(32, 200, seed=seed)
    train = task.sample(256, 100, seed=10_000 + 2 * seed)
    val = task.sample(25, 100, seed=10_001 + 2 * seed)
    return train, val, test


def scores(means, covariances, truth, oracle_rmse):
    """Gap, NEES (mean, median, collapsed, bounds) and spread / error of one filter's output."""
    error = (means - truth).square().sum(-1)  # [B, T]
    spread = covariances.diagonal(dim1=-2, dim2=-1).sum(-1)  # trace of the covariance
    low, high = chi2_bounds(truth.shape[-1], truth.shape[0] * truth.shape[1])
    nees = nees_summary(truth, means, covariances)
    value = float(rmse(means, truth))
    return {
        "rmse": value,
        "oracle_gap": value / oracle_rmse,
        "nees_mean": nees["mean"],
        "nees_median": nees["median"],
        "nees_collapsed": nees["collapsed"],
        "nees_bounds": [float(low), float(high)],
        "rms_error": float(error.mean().sqrt()),
        "rms_spread": float(spread.mean().sqrt()),
        "spread_over_error": float(spread.mean().sqrt() / error.mean().sqrt()),
    }


def train_one(name, budget, task, train, val, cfg, latent_config):
    """Train ``name`` for ``budget`` steps; returns the model, the histories of its runs, the
    snapshots of the last run and the seconds."""
    with recorded_histories() as histories:
        start = time.perf_counter()
        if name in LATENT:
            model = train_latent_filters([name], latent_config, train, val, cfg)[name]
        else:
            model = train_learned_filters([name], learned_setup_for(task), train, val, cfg)[name]
            model = evaluation_view(model, cfg)
        seconds = time.perf_counter() - start
    return model, list(histories), list(RecordingTrainer.snapshots[-1]), seconds


def evaluate(name, model, task, test, window, oracle, seed):
    """Scores of ``model`` on the test data."""
    generator = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        if name in LATENT:
            out, truth = run_latent_filter(model, test, generator=generator)
            means, covariances = out.means, out.covariances
        else:
            out = model(
                test.observations, initial=task.initial, actions=test.actions, generator=generator
            )
            means, covariances = out.means[:, window:], out.covariances[:, window:]
            truth = test.window(window, test.steps)
    return scores(means, covariances, truth.states, oracle)


def budget_record(name, budget, history, seconds):
    """What the history of a run says at step ``budget``: the kept model's step, the losses."""
    steps = [s for s in history.step if s <= budget]
    upto = len(steps)
    vals = [(s, v) for s, v in zip(history.val_step, history.val_loss) if s <= budget]
    best = min(vals, key=lambda sv: sv[1]) if vals else (None, None)
    recent = history.loss[max(0, upto - 10) : upto]
    return {
        "filter": name,
        "budget": budget,
        "steps": steps[-1] if steps else 0,
        "seconds": seconds,
        "stopped": history.stopped if upto == len(history.step) else "budget",
        "best_step": best[0],
        "train_loss": sum(recent) / len(recent) if recent else None,
        "val_loss_best": best[1],
        "val_loss_last": vals[-1][1] if vals else None,
    }


def run_budgets(name, budgets, task, data, cfg, latent_config, oracle, seed, separate):
    """Records of ``name`` at every budget: one run at the largest budget scored at each budget's
    best validated model (latent filters), or one run per budget (dattn, or ``separate``)."""
    train, val, test = data
    window = latent_config.window
    records = []
    if name in LATENT and not separate:
        largest = max(budgets)
        model, histories, snapshots, seconds = train_one(
            name, largest, task, train, val, replace(cfg, train_steps=largest), latent_config
        )
        history = histories[-1]
        for budget in budgets:
            kept = [state for step, state in snapshots if step <= budget]
            if kept:
                model.load_state_dict(kept[-1])
            index = max(i for i, s in enumerate(history.step) if s <= budget)
            record = budget_record(name, budget, history, history.time[index])
            record["trained_once_for"] = largest
            records.append({**record, **evaluate(name, model, task, test, window, oracle, seed)})
        return records
    for budget in budgets:
        model, histories, _, seconds = train_one(
            name, budget, task, train, val, replace(cfg, train_steps=budget), latent_config
        )
        record = budget_record(name, budget, histories[-1], seconds)
        if len(histories) > 1:
            record["pretrain_steps"] = histories[0].step[-1] if histories[0].step else 0
        records.append({**record, **evaluate(name, model, task, test, window, oracle, seed)})
    return records


def oracle_for(task, test, window):
    """The exact KF's RMSE on steps ``window``.. of ``test``, and its output."""
    kf = make_filter("kf", task, FilterOptions(seed=SEED))
    with torch.no_grad():
        kf_out = kf(test.observations, initial=task.initial, actions=test.actions)
    return float(rmse(kf_out.means[:, window:], test.states[:, window:])), kf_out


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--filters", default=",".join((*LATENT, *STATE_SPACE)))
    parser.add_argument("--budgets", default="10,30,100,300,1000")
    parser.add_argument(
        "--seed",
        type=int,
        default=SEED,
        help=f"data and training seed (the docs' table is seed {SEED}; others are listed beside it)",
    )
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument(
        "--window",
        type=int,
        default=30,
        help="training window (N lifted steps, then the filtered ones): long enough for the "
        "filter to reach the spread and error it runs at on the 200-step test sequences",
    )
    parser.add_argument("--max-seconds", type=float, default=1200.0, help="wall-clock cap per run")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument(
        "--separate", action="store_true", help="train every budget of a latent filter from scratch"
    )
    parser.add_argument("--fresh", action="store_true", help="drop the saved records first")
    parser.add_argument("--write-docs", action="store_true")
    parser.add_argument(
        "--docs-only", action="store_true", help="render the figure and docs from the saved JSON"
    )
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    if args.docs_only:
        write_docs(json.loads(RESULTS.read_text()), args.write_docs)
        return
    filters = args.filters.split(",")
    unknown = set(filters) - set(LATENT) - set(STATE_SPACE)
    if unknown:
        parser.error(
            f"--filters: expected some of {', '.join((*LATENT, *STATE_SPACE))}, got {sorted(unknown)}"
        )
    budgets = sorted(int(b) for b in args.budgets.split(","))
    task = get_task("linear")
    latent_config = latent_config_for(task)
    window = latent_config.window
    data = datasets(task, args.seed)
    oracle, _ = oracle_for(task, data[2], window)

    def key(record):
        return record["filter"], record["budget"], record.get("seed", SEED)

    saved = json.loads(RESULTS.read_text()) if RESULTS.exists() and not args.fresh else {}
    records = {key(r): r for r in saved.get("records", [])}
    mine = {}
    cfg = ProtocolConfig(
        seed=args.seed,
        train_seconds=args.max_seconds,
        pretrain_seconds=args.max_seconds,
        batch_size=args.batch_size,
        window=args.window,
    )
    for name in filters:
        rows = run_budgets(
            name, budgets, task, data, cfg, latent_config, oracle, args.seed, args.separate
        )
        for record in rows:
            record.update(seed=args.seed, oracle_rmse=oracle)
            records[key(record)] = mine[key(record)] = record
            print(
                f"{name:12s} seed {args.seed} {record['budget']:5d} steps {record['steps']:5d} "
                f"{record['seconds']:6.1f} s gap {record['oracle_gap']:.3f} NEES "
                f"{record['nees_mean']:.2f} (median {record['nees_median']:.2f}) "
                f"spread/error {record['spread_over_error']:.2f}",
                flush=True,
            )
    if RESULTS.exists() and not args.fresh:  # runs of other filters may have finished meanwhile
        records = {key(r): r for r in json.loads(RESULTS.read_text()).get("records", [])}
        records.update(mine)
    main_oracle, kf_out = oracle_for(task, datasets(task, SEED)[2], window)
    test = datasets(task, SEED)[2]
    payload = {
        "task": "linear",
        "seed": SEED,
        "oracle": {
            "filter": "kf",
            "rmse_from_window": main_oracle,
            "rmse_all_steps": float(rmse(kf_out.means, test.states)),
        },
        "protocol": asdict(cfg),
        "latent_config": latent_config.to_dict(),
        "learned_setup": asdict(learned_setup_for(task)),
        "threads": torch.get_num_threads(),
        "machine": platform.processor() or platform.machine(),
        "torch": torch.__version__,
        "records": sorted(
            records.values(), key=lambda r: (r.get("seed", SEED), r["filter"], r["budget"])
        ),
    }
    payload["protocol"]["train_steps"] = "the budget of each record"
    payload["protocol"]["seed"] = "the seed of each record"
    write_json_atomic(RESULTS, payload)
    write_docs(payload, args.write_docs)


if __name__ == "__main__":
    main()
