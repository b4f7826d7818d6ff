"""KalmanNet's Lorenz benchmark over a mismatched model: learned gains side by side.

Two variants (``--observation``). ``linear`` (the default) is the rotated-observation mismatch:
data from the true model (H a rotation by 1 degree about each axis); every filter but the oracle
assumes H = I. ``spherical`` is the paper's nonlinear-observation variant: y = h(x) + v with h
the Cartesian-to-spherical transform (radius, polar angle, azimuth; the azimuth's innovation
wraps, see ``filterkit.tasks.lorenz``), with the paper's partial-information process mismatch:
the data's F is the 5th-order Taylor series, the filters' the 2nd-order one (h known).

Rows: the oracle EKF (the true model, exact Jacobian), classical EKF / UKF (and, linear only,
the EKFs with F(x) as their Jacobian, as KalmanNet's scripts, and a PF) over the mismatched model,
learned gains over the mismatched model (known F and h of that model), each trained with the
ordinary Trainer for the same number of optimiser steps on full 100-step training sequences
(batch 30, AdamW, each with its preset's learning-rate warm-up: KalmanNet's 20 steps, none for
the others): KalmanNet's gain (``KalmanNetUpdate``, MSE), the attention gain
(``AttentionUpdate``, 32 members, MSE; linear only, its state-space mapping of the observation
does not wrap the azimuth) and the dEKF with learned constant Q and R (``KalmanUpdate``,
MSE + NLL); and α-MDF (``amdf``), which learns its own latent process model, encoder and decoder
from the training sequences alone (no F, no h; ``AlphaMDFConfig.cpu``), trained for the same
number of optimiser steps under the library's latent protocol (``train_latent_filters``; batch
:data:`AMDF_BATCH` of full sequences, states and observations standardised by the training
split's statistics) and started, as its authors' code does, from its auxiliary model on the
first N true states of each test sequence: it is scored on steps N.. only, and so is every row
in the "steps N.." columns.

    python benchmarks/lorenz_kalmannet.py --write-docs                  # 1/r^2 = 10 dB
    python benchmarks/lorenz_kalmannet.py --levels=-10,0,10,20,30 --write-docs
    python benchmarks/lorenz_kalmannet.py --levels=0 --seeds=0,1,2,3 --write-docs
    python benchmarks/lorenz_kalmannet.py --observation spherical --levels=0,10 --write-docs
    python benchmarks/lorenz_kalmannet.py --docs-only --write-docs      # re-render the saved JSON

Writes benchmarks/results/lorenz_kalmannet.json (``spherical``: lorenz_kalmannet_spherical.json;
levels and seeds run before are kept, under ``levels[level]["seeds"][seed]``) and its section
of docs/learned-gains.md.
"""

from __future__ import annotations

import fcntl
import math
import platform
import time
from pathlib import Path

import torch
from lorenz_amdf import AMDF_BATCH, amdf_config, run_amdf
from lorenz_arguments import TRAIN_BATCH, arguments, names
from lorenz_scores import evaluate
from lorenz_tables import load, markdown
from lorenz_variants import LINEAR, ROOT, VARIANTS, Variant
from results_page import replace_section
from torch import Tensor, nn

from filterkit import AttentionUpdate, Filter, KalmanNetUpdate, KalmanUpdate
from filterkit.amdf import make_latent_filter
from filterkit.atomic import write_json_atomic
from filterkit.differentiable import (
    LEARNED_PRESETS,
    DifferentiableFilter,
    LearnedSetup,
    WithProcessNoise,
)
from filterkit.learned import NoiseModel
from filterkit.protocol import (
    run_latent_filter,
    training_record,
)
from filterkit.registry import FilterOptions, make_filter
from filterkit.tasks import lorenz, lorenz_splits, noise_variances
from filterkit.tasks.lorenz_task import SPLITS
from filterkit.training import TrainConfig, Trainer

PAGE = ROOT / "docs" / "learned-gains.md"


class PassThroughEncoder(nn.Module):
    """The observation itself as z [N, 3], with a learned constant R [N, 3, 3] (the dEKF's R)."""

    def __init__(self, dim: int, init_std: float) -> None:
        super().__init__()
        self.noise = NoiseModel(dim, kind="constant", structure="diagonal", init_std=init_std)

    def encode(self, raw: Tensor) -> tuple[Tensor, Tensor]:
        """``(raw, R)`` for observations ``raw`` [N, Dz]."""
        return raw, self.noise(None).expand(raw.shape[0], -1, -1)


def learned_filter(
    name: str, level: float, seed: int, *, variant: Variant = LINEAR
) -> DifferentiableFilter:
    """``name`` over ``variant``'s mismatched model at ``1/r^2 = level`` dB."""
    torch.manual_seed(seed)
    model = lorenz(inverse_r2_db=level, **variant.wrong)
    process, sensors, encoders, loss = model.process_model, model.sensors, None, "mse"
    if name == "kalmannet":
        update = KalmanNetUpdate()
    elif name == "dattn":
        update = AttentionUpdate(ensemble_size=32)
    else:  # dEKF with learned Q and R, started at the true ones
        q2, r2 = noise_variances(level)
        init = NoiseModel(3, kind="constant", structure="diagonal", init_std=math.sqrt(q2))
        process = WithProcessNoise(process, init)
        encoders = {"y": PassThroughEncoder(3, math.sqrt(r2))}
        update, loss = KalmanUpdate(), "mse+nll"
    flt = Filter(process, sensors, update=update, encoders=encoders)
    setup = LearnedSetup(state_dim=3, modalities={"y": 3}, initial_std=1e-5)
    return DifferentiableFilter(flt, name=name, setup=setup, loss=loss).double()


def _config(
    steps: int,
    seed: int,
    *,
    validate: bool = True,
    warmup_steps: int = 0,
    batch_size: int = TRAIN_BATCH,
    schedule: str = "constant",
) -> TrainConfig:
    return TrainConfig(
        lr=1e-3,
        schedule=schedule,
        warmup_steps=warmup_steps,
        max_steps=steps,
        batch_size=batch_size,
        window=100,
        grad_clip=10.0,
        val_every=50 if validate else 10**9,
        patience=None,
        seed=seed,
        progress=False,
    )


def speed(name: str, level: float, seed: int, train, task, *, variant: Variant) -> dict:
    """Optimiser steps/s (20 steps, no validation; batch 30 of full sequences, α-MDF at its
    :data:`AMDF_BATCH`) and inference ms per step at B = 1 and B = 1024 (100 steps, untrained
    weights: the same arithmetic; α-MDF on steps N.. from the first N true states)."""
    if name == "amdf":
        torch.manual_seed(seed)
        model = make_latent_filter("amdf", amdf_config(task)).double()
        batch_size = AMDF_BATCH
    else:
        model, batch_size = learned_filter(name, level, seed, variant=variant), TRAIN_BATCH
    trainer = Trainer(model, _config(20, seed, validate=False, batch_size=batch_size))
    start = time.perf_counter()
    trainer.fit(train)
    out = {"train_steps_per_s": 20 / (time.perf_counter() - start), "batch_size": batch_size}
    for batch in (1, 1024):
        data = task.sample(batch, 100, seed=seed + batch)
        generator = torch.Generator().manual_seed(0)
        with torch.no_grad():
            if name == "amdf":
                result, _ = run_latent_filter(model, data, generator=generator)
            else:
                result = model(data.observations, initial=task.initial, generator=generator)
        out[f"inference_ms_b{batch}"] = result.step_time_s * 1e3
    return out


def classical_rows(
    level: float,
    *,
    variant: Variant,
    seed: int,
    particles: int,
    names: tuple[str, ...] | None = None,
    test_sequences: int = SPLITS["test"],
) -> list[dict]:
    """The classical rows ``names`` (default: all of the variant's, in its order) at
    ``1/r^2 = level`` dB on the test split of ``seed`` (of ``test_sequences`` sequences)."""
    task = lorenz(inverse_r2_db=level, **variant.truth)
    test = lorenz_splits(task, seed=seed, sizes={"test": test_sequences}).test
    start = amdf_config(task).window
    rows = []
    for row, (kind, options, label) in variant.classical.items():
        if names is not None and row not in names:
            continue
        model = lorenz(inverse_r2_db=level, **options)
        flt = make_filter(kind, model, FilterOptions(num_particles=particles, seed=seed))
        rows.append(
            {
                "filter": row,
                "kind": "classical",
                "model": label,
                **evaluate(flt, task, test, seed, start=start),
            }
        )
    return rows


def add_classical_rows(saved: dict, names: tuple[str, ...], *, variant: Variant) -> None:
    """Compute the classical rows ``names`` for every saved level and seed (with the particle
    count each run used) and put them in place, in the variant's order: a reference row added
    to the tables without training the learned rows again (the classical rows are deterministic
    given the seed, so a row computed again is its saved self but for ms / step). A row whose
    saved scores it reproduces keeps its saved ms / step, measured in the same run as the rest
    of its table; it gains what the saved one lacks (per-sequence errors of runs saved before
    they were kept)."""
    order = list(variant.classical)
    for level in saved["levels"].values():
        for run in level["seeds"].values():
            new = classical_rows(
                run["inverse_r2_db"],
                variant=variant,
                seed=run["seed"],
                particles=run["particles"],
                names=names,
                test_sequences=run["splits"]["test"],
            )
            saved_rows = {r["filter"]: r for r in run["rows"]}
            for row in new:
                before = saved_rows.get(row["filter"], {})
                same = {k for k in before if k != "step_ms"}
                if "step_ms" in before and all(before[k] == row.get(k) for k in same):
                    row["step_ms"] = before["step_ms"]
            kept = [r for r in run["rows"] if r["filter"] not in names]
            classical = sorted(
                [r for r in kept if r["kind"] == "classical"] + new,
                key=lambda r: order.index(r["filter"]),
            )
            run["rows"] = classical + [r for r in kept if r["kind"] != "classical"]


def run_level(
    level: float,
    *,
    variant: Variant,
    steps: int,
    seed: int,
    particles: int,
    learned: tuple[str, ...],
    timing: tuple[str, ...],
    schedule: str = "constant",
    batch_size: int = TRAIN_BATCH,
    train_sequences: int = SPLITS["train"],
    test_sequences: int = SPLITS["test"],
) -> dict:
    """Every classical row and the ``learned`` rows at ``1/r^2 = level`` dB on the splits of
    ``seed`` (training seed ``seed``); speed runs for the names in ``timing``. ``schedule`` and
    ``batch_size`` are the learning-rate schedule and the batch of the rows trained with the
    Trainer (not α-MDF's protocol); ``train_sequences`` and ``test_sequences`` the sizes of
    the training and test splits (the validation split is the benchmark's whatever they are)."""
    task = lorenz(inverse_r2_db=level, **variant.truth)
    sizes = {"train": train_sequences, "test": test_sequences}
    splits = lorenz_splits(task, seed=seed, sizes=sizes)
    start = amdf_config(task).window  # the latent filters' first scored step
    rows = classical_rows(
        level, variant=variant, seed=seed, particles=particles, test_sequences=test_sequences
    )
    speeds = {}
    for name in learned:
        if name == "amdf":
            rows.append(
                {
                    "filter": name,
                    "kind": "latent",
                    "model": variant.learned[name],
                    **run_amdf(task, splits, steps=steps, seed=seed),
                }
            )
        else:
            model = learned_filter(name, level, seed, variant=variant)
            # The protocol's warm-up (KALMANNET_WARMUP_STEPS): without it KalmanNet diverged at
            # 0 dB from another initialisation (model seed 3 on these data: loss 344 at the
            # first step, 2919 at the second, NaN at the third; -9.82 dB with it).
            warmup = LEARNED_PRESETS[name].warmup_steps
            config = _config(
                steps, seed, warmup_steps=warmup, schedule=schedule, batch_size=batch_size
            )
            trainer = Trainer(model, config)
            trainer.fit(splits.train, splits.validation)
            rows.append(
                {
                    "filter": name,
                    "kind": "learned",
                    "model": variant.learned[name],
                    "training": {**training_record(trainer), "warmup_steps": warmup},
                    **evaluate(model.eval(), task, splits.test, seed, start=start),
                }
            )
        if name in timing:
            speeds[name] = speed(name, level, seed, splits.train, task, variant=variant)
    return {
        "inverse_r2_db": level,
        "seed": seed,
        "splits": {**SPLITS, **sizes, "steps": 100},
        "split_seeds": splits.seeds,
        "train_steps": steps,
        **({} if schedule == "constant" else {"schedule": schedule}),
        **({} if batch_size == TRAIN_BATCH else {"batch_size": batch_size}),
        "particles": particles,
        "scored_from": start,
        "rows": rows,
        "speed": speeds,
    }


def save_run(results: Path, level: float, seed: int, result: dict) -> dict:
    """Add one level and seed's run to the results file and return its whole content.

    The file is read again under an exclusive lock just before the write, so runs of other
    seeds started at the same time on the same file (one process per core) keep theirs."""
    with open(results.with_name(f".{results.name}.lock"), "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        saved = load(results)
        runs = saved["levels"].setdefault(f"{level:g}", {"seeds": {}})["seeds"]
        # Speed runs not repeated now keep their earlier numbers.
        result["speed"] = {**runs.get(str(seed), {}).get("speed", {}), **result["speed"]}
        runs[str(seed)] = result
        saved.update(
            torch=torch.__version__,
            threads=torch.get_num_threads(),
            machine=platform.processor() or platform.machine(),
        )
        write_json_atomic(results, saved)
    return saved


def main() -> None:
    args = arguments(__doc__)
    variant = VARIANTS[args.observation]
    learned, timing = args.learned_rows, args.timing_rows
    torch.set_num_threads(args.threads)
    results = args.results or variant.results
    saved = load(results)
    if args.add_rows is not None:
        added = names(args.add_rows, allowed=tuple(variant.classical), option="--add-rows")
        add_classical_rows(saved, added, variant=variant)
        write_json_atomic(results, saved)
    elif not args.docs_only:
        for level in (float(v) for v in args.levels.split(",")):
            for seed in (int(v) for v in args.seeds.split(",")):
                result = run_level(
                    level,
                    variant=variant,
                    steps=args.train_steps,
                    seed=seed,
                    particles=args.particles,
                    learned=learned,
                    timing=timing,
                    schedule=args.schedule,
                    batch_size=args.batch_size,
                    train_sequences=args.train_sequences,
                    test_sequences=args.test_sequences,
                )
                saved = save_run(results, level, seed, result)  # a long sweep keeps its runs
    text = markdown(saved, variant)
    print(text)
    if args.write_docs:
        replace_section(PAGE, variant.section, text)


if __name__ == "__main__":
    main()
