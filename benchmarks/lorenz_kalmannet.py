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

import argparse
import json
import math
import platform
import time
from dataclasses import dataclass
from pathlib import Path

import torch
from results_page import replace_section
from torch import Tensor, nn

from filterkit import AttentionUpdate, Filter, KalmanNetUpdate, KalmanUpdate
from filterkit.amdf import AlphaMDFConfig, make_latent_filter
from filterkit.atomic import write_json_atomic
from filterkit.differentiable import (
    LEARNED_PRESETS,
    DifferentiableFilter,
    LearnedSetup,
    WithProcessNoise,
)
from filterkit.learned import NoiseModel
from filterkit.metrics import nees
from filterkit.protocol import (
    ProtocolConfig,
    mean_and_standard_error,
    run_latent_filter,
    train_latent_filters,
    training_record,
)
from filterkit.registry import FilterOptions, make_filter
from filterkit.sequences import Sequences
from filterkit.tasks import Task, lorenz, lorenz_splits, mse_db, noise_variances
from filterkit.training import TrainConfig, Trainer

ROOT = Path(__file__).resolve().parents[1]
RESULTS_DIR = ROOT / "benchmarks" / "results"
PAGE = ROOT / "docs" / "learned-gains.md"
AMDF_BATCH = 8
DIVERGED_MSE = 1e4
"""A test sequence whose MSE passes this has diverged: the attractor lies within |x| < 50, so
an estimate this far off has left it (the mismatched model's Taylor series then grows without
bound)."""
"""α-MDF's batch (the latent protocol's CPU batch of ``amdf_pendulum.py``): one optimiser step
at batch 30 of full sequences took 1.8 s on this machine, 300 of them 9 minutes a level."""


@dataclass(frozen=True)
class Variant:
    """One observation variant: the data's model and the filters' mismatched model (options of
    :func:`~filterkit.tasks.lorenz`), the classical rows {row: (filter, its model's options,
    label)}, the learned rows and their labels, where the results and the docs section go."""

    name: str
    truth: dict
    wrong: dict
    classical: dict
    learned: dict
    results: Path
    section: str
    title: str
    data: str


LINEAR = Variant(
    name="linear",
    truth={"rotation_deg": 1.0},
    wrong={"rotation_deg": 0.0},
    classical={
        "oracle-ekf": ("ekf", {"rotation_deg": 1.0}, "true H, exact Jacobian"),
        "oracle-ekf-F": (
            "ekf",
            {"rotation_deg": 1.0, "linearization": "transition"},
            "true H, F(x) as Jacobian",
        ),
        "ekf": ("ekf", {"rotation_deg": 0.0}, "H = I, exact Jacobian"),
        "ekf-F": (
            "ekf",
            {"rotation_deg": 0.0, "linearization": "transition"},
            "H = I, F(x) as Jacobian",
        ),
        "ukf": ("ukf", {"rotation_deg": 0.0}, "H = I"),
        "enkf": ("enkf", {"rotation_deg": 0.0}, "H = I, 200 members"),
        "pf": ("pf", {"rotation_deg": 0.0}, "H = I"),
    },
    learned={
        "kalmannet": "H = I, known F (its exact Jacobian only in the covariance)",
        "dattn": "H = I, known F (members sampled)",
        "dekf": "H = I, known F, exact Jacobian, learned Q and R",
        "amdf": "none: learned latent model, encoder and decoder; started from the first 3 true "
        "states",
    },
    results=RESULTS_DIR / "lorenz_kalmannet.json",
    section="lorenz-kalmannet",
    title="Lorenz attractor, rotated observations (KalmanNet's benchmark)",
    data="observed through a rotation by 1 degree about each axis; q^2 = r^2 / 100. Every row "
    "but the oracles assumes H = I",
)
SPHERICAL = Variant(
    name="spherical",
    truth={"observation": "spherical", "rotation_deg": 0.0},
    wrong={"observation": "spherical", "rotation_deg": 0.0, "taylor_order": 2},
    classical={
        "oracle-ekf": (
            "ekf",
            {"observation": "spherical", "rotation_deg": 0.0},
            "true F (J = 5), exact Jacobian",
        ),
        "ekf": (
            "ekf",
            {"observation": "spherical", "rotation_deg": 0.0, "taylor_order": 2},
            "F with J = 2, exact Jacobian",
        ),
        "ukf": (
            "ukf",
            {"observation": "spherical", "rotation_deg": 0.0, "taylor_order": 2},
            "F with J = 2 (sigma-point azimuths taken within pi of the centre's)",
        ),
        "enkf": (
            "enkf",
            {"observation": "spherical", "rotation_deg": 0.0, "taylor_order": 2},
            "F with J = 2, 200 members (their azimuths taken within pi of their circular mean)",
        ),
        "pf": (
            "pf",
            {"observation": "spherical", "rotation_deg": 0.0, "taylor_order": 2},
            "F with J = 2 (wrapped azimuth residuals)",
        ),
    },
    learned={
        "kalmannet": "F with J = 2 (its exact Jacobian only in the covariance)",
        "dekf": "F with J = 2, exact Jacobian, learned Q and R",
        "amdf": "none: learned latent model, encoder (azimuth read as sin, cos) and decoder; "
        "started from the first 3 true states",
    },
    results=RESULTS_DIR / "lorenz_kalmannet_spherical.json",
    section="lorenz-kalmannet-spherical",
    title="Lorenz attractor, spherical observations (KalmanNet's nonlinear-observation variant)",
    data="observed as spherical coordinates (radius, polar angle from the x3 axis, azimuth; the "
    "filters' innovations wrap the azimuth to [-pi, pi)) with noise r^2 on each; q^2 = r^2 / "
    "100. The data's F is the Taylor series of order J = 5; every row but the oracle assumes "
    "J = 2 (the paper's partial-information process mismatch), h known",
)
VARIANTS = {v.name: v for v in (LINEAR, SPHERICAL)}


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
    steps: int, seed: int, *, validate: bool = True, warmup_steps: int = 0, batch_size: int = 30
) -> TrainConfig:
    return TrainConfig(
        lr=1e-3,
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


def _scores(means: Tensor, covariances: Tensor | None, states: Tensor, suffix: str) -> dict:
    """MSE in dB of ``means`` [B, T, 3] against ``states`` (mean over the test sequences, the
    paper's spread, the standard error of the mean in dB) and the NEES mean where there is a
    covariance [B, T, 3, 3]; every key ends in ``suffix``. Sequences that diverged
    (:data:`DIVERGED_MSE`) are counted (``diverged``) and left out of every score: one of them
    would make the mean infinite and say nothing about the others."""
    error = (means - states).square().mean(dim=(1, 2))
    kept = torch.isfinite(error) & (error <= DIVERGED_MSE)
    diverged = int((~kept).sum())
    if diverged:
        if diverged == len(kept):
            return {f"diverged{suffix}": diverged}
        means, states = means[kept], states[kept]
        covariances = None if covariances is None else covariances[kept]
    mean_db, spread_db, per_sequence = mse_db(means, states)
    _, se = mean_and_standard_error(per_sequence.tolist())
    row = {
        f"mse_db{suffix}": mean_db,
        f"spread_db{suffix}": spread_db,
        f"se_db{suffix}": 10.0 / math.log(10.0) * se / float(per_sequence.mean()),
    }
    if covariances is not None:
        row[f"nees{suffix}"] = float(nees(states, means, covariances).mean())
    if diverged:
        row[f"diverged{suffix}"] = diverged
    return row


def evaluate(flt, task, test, seed: int, *, start: int) -> dict:
    """The scores (:func:`_scores`) over all steps and over steps ``start``.. (keys ``*_from``:
    the steps the latent filters are scored on), and ms per step."""
    with torch.no_grad():
        out = flt(
            test.observations, initial=task.initial, generator=torch.Generator().manual_seed(seed)
        )
    covariances = out.covariances
    return {
        **_scores(out.means, covariances, test.states, ""),
        **_scores(
            out.means[:, start:],
            None if covariances is None else covariances[:, start:],
            test.states[:, start:],
            "_from",
        ),
        "step_ms": out.step_time_s * 1e3,
    }


@dataclass(frozen=True)
class Standardiser:
    """Per-component mean and std [3] of the training states and observations: α-MDF's
    networks see standardised values (the library's dataset path does the same for every
    learned filter); the observations' angle columns stay in radians, read as (sin, cos)."""

    state_mean: Tensor
    state_std: Tensor
    obs_mean: Tensor
    obs_std: Tensor

    @classmethod
    def fit(cls, train: Sequences, angles: tuple[int, ...]) -> Standardiser:
        states, obs = train.states.reshape(-1, 3), train.observations["y"].reshape(-1, 3)
        obs_mean, obs_std = obs.mean(dim=0), obs.std(dim=0)
        obs_mean[list(angles)], obs_std[list(angles)] = 0.0, 1.0
        return cls(states.mean(dim=0), states.std(dim=0), obs_mean, obs_std)

    def apply(self, data: Sequences) -> Sequences:
        """``data`` [B, T, 3] standardised."""
        return Sequences(
            (data.states - self.state_mean) / self.state_std,
            {"y": (data.observations["y"] - self.obs_mean) / self.obs_std},
        )

    def restore(self, means: Tensor, covariances: Tensor) -> tuple[Tensor, Tensor]:
        """Means [B, T, 3] and covariances [B, T, 3, 3] back in state units."""
        scale = self.state_std.outer(self.state_std)
        return means * self.state_std + self.state_mean, covariances * scale


def amdf_config(task: Task) -> AlphaMDFConfig:
    """α-MDF's CPU preset for the Lorenz task, the azimuth (spherical variant) declared."""
    return AlphaMDFConfig.cpu(3, {"y": 3}).with_options(observation_angles=task.observation_angles)


def amdf_protocol(steps: int, seed: int) -> ProtocolConfig:
    """The latent protocol at this benchmark's budget: ``steps`` optimiser steps (no wall-clock
    cap), full 100-step sequences, lr 1e-3 as the other rows, batch :data:`AMDF_BATCH`."""
    return ProtocolConfig(
        train_seconds=None,
        pretrain_seconds=None,
        train_steps=steps,
        batch_size=AMDF_BATCH,
        window=100,
        lr=1e-3,
        seed=seed,
    )


def run_amdf(task: Task, splits, *, steps: int, seed: int) -> dict:
    """α-MDF trained on the standardised training split, scored on the test steps N..."""
    config = amdf_config(task)
    scaler = Standardiser.fit(splits.train, config.observation_angles.get("y", ()))
    records: dict = {}
    model = train_latent_filters(
        ["amdf"],
        config,
        scaler.apply(splits.train),
        scaler.apply(splits.validation),
        amdf_protocol(steps, seed),
        records=records,
    )["amdf"].eval()
    with torch.no_grad():
        out, rest = run_latent_filter(
            model, scaler.apply(splits.test), generator=torch.Generator().manual_seed(seed)
        )
    means, covariances = scaler.restore(out.means, out.covariances)
    return {
        "training": {**records["amdf"], "warmup_steps": 0, "batch_size": AMDF_BATCH},
        "config": config.to_dict(),
        **_scores(means, covariances, splits.test.states[:, config.window :], "_from"),
        "step_ms": out.step_time_s * 1e3,
    }


def speed(name: str, level: float, seed: int, train, task, *, variant: Variant) -> dict:
    """Optimiser steps/s (20 steps, no validation; batch 30 of full sequences, α-MDF at its
    :data:`AMDF_BATCH`) and inference ms per step at B = 1 and B = 1024 (100 steps, untrained
    weights: the same arithmetic; α-MDF on steps N.. from the first N true states)."""
    if name == "amdf":
        torch.manual_seed(seed)
        model = make_latent_filter("amdf", amdf_config(task)).double()
        batch_size = AMDF_BATCH
    else:
        model, batch_size = learned_filter(name, level, seed, variant=variant), 30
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
) -> list[dict]:
    """The classical rows ``names`` (default: all of the variant's, in its order) at
    ``1/r^2 = level`` dB on the test split of ``seed``."""
    task = lorenz(inverse_r2_db=level, **variant.truth)
    test = lorenz_splits(task, seed=seed).test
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
    given the seed, so a row computed again is its saved self but for ms / step)."""
    order = list(variant.classical)
    for level in saved["levels"].values():
        for run in level["seeds"].values():
            new = classical_rows(
                run["inverse_r2_db"],
                variant=variant,
                seed=run["seed"],
                particles=run["particles"],
                names=names,
            )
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
) -> dict:
    """Every classical row and the ``learned`` rows at ``1/r^2 = level`` dB on the splits of
    ``seed`` (training seed ``seed``); speed runs for the names in ``timing``."""
    task = lorenz(inverse_r2_db=level, **variant.truth)
    splits = lorenz_splits(task, seed=seed)
    start = amdf_config(task).window  # the latent filters' first scored step
    rows = classical_rows(level, variant=variant, seed=seed, particles=particles)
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
            trainer = Trainer(model, _config(steps, seed, warmup_steps=warmup))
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
        "splits": {"train": 1000, "validation": 100, "test": 200, "steps": 100},
        "split_seeds": splits.seeds,
        "train_steps": steps,
        "particles": particles,
        "scored_from": start,
        "rows": rows,
        "speed": speeds,
    }


def gap_closed(result: dict, *, key: str = "mse_db") -> float:
    """The fraction of the gap between the mismatched and the oracle EKF that KalmanNet closes
    (in dB of ``key``: all steps, or ``'mse_db_from'``, steps N..)."""
    rows = {r["filter"]: r for r in result["rows"]}
    oracle, wrong, net = (rows[n][key] for n in ("oracle-ekf", "ekf", "kalmannet"))
    return (wrong - net) / (wrong - oracle) if wrong != oracle else float("nan")


def _targets(result: dict) -> tuple[str, str]:
    rows = {r["filter"]: r for r in result["rows"]}
    oracle, wrong = rows["oracle-ekf"]["mse_db"], rows["ekf"]["mse_db"]
    net = rows["kalmannet"]["mse_db"]
    closed = gap_closed(result)
    half = (
        f"the gap is {wrong - oracle:.2f} dB, KalmanNet closes {closed:.0%} of it "
        f"({'met' if closed >= 0.5 else 'MISSED'})"
    )
    noise = 2.0 * math.hypot(rows["oracle-ekf"]["se_db"], rows["ekf"]["se_db"])
    if wrong - oracle < noise:
        half += (
            f"; the gap is within two standard errors of the difference ({noise:.2f} dB): at "
            "this noise level the mismatch is lost in the observation noise"
        )
    within = net - oracle
    one = (
        f"{within:+.2f} dB from the oracle ({'met' if within <= 1.0 else 'MISSED'})"
        if result["inverse_r2_db"] == 10
        else "-"
    )
    return half, one


def _cell(row: dict, key: str) -> str:
    """``mse ± se`` of ``key`` ('' for all steps, '_from' for steps N..), '-' where not scored."""
    diverged = row.get(f"diverged{key}", 0)
    if f"mse_db{key}" not in row:
        return f"every sequence diverged ({diverged})" if diverged else "-"
    plural = "s" if diverged > 1 else ""
    note = f" ({diverged} sequence{plural} diverged, left out)" if diverged else ""
    return f"{row[f'mse_db{key}']:.2f} ± {row[f'se_db{key}']:.2f}{note}"


def _seed_summary(level: dict) -> list[str]:
    """The target over the seeds of one level: per seed and the mean with its standard error."""
    runs = [level["seeds"][k] for k in sorted(level["seeds"], key=int)]
    runs = [
        r for r in runs if {"oracle-ekf", "ekf", "kalmannet"} <= {x["filter"] for x in r["rows"]}
    ]
    if len(runs) < 2:
        return []
    fractions = [gap_closed(r) for r in runs]
    mean, se = mean_and_standard_error(fractions)
    # A mean this near the threshold is a verdict the seeds cannot settle: say so.
    close = ", within two standard errors of 50%" if abs(mean - 0.5) < 2 * se else ""
    per_seed = ", ".join(f"seed {r['seed']}: {f:.0%}" for r, f in zip(runs, fractions))
    rows = {
        name: [next(x for x in r["rows"] if x["filter"] == name)["mse_db"] for r in runs]
        for name in ("oracle-ekf", "ekf", "kalmannet")
    }
    dbs = "; ".join(
        f"{name} {mean_and_standard_error(v)[0]:.2f} ± {mean_and_standard_error(v)[1]:.2f} dB"
        for name, v in rows.items()
    )
    shown = [r["filter"] for r in runs[0]["rows"]]
    ran = {x["filter"] for r in runs[1:] for x in r["rows"]}
    others = [name for name in shown if name in ran]
    rerun = "" if others == shown else f"; the other seeds ran {', '.join(others)} only"
    return [
        "",
        f"Over seeds {', '.join(str(r['seed']) for r in runs)} (each its own data splits and "
        f"initialisation{rerun}): KalmanNet closes {mean:.0%} ± {se:.0%} of the gap (mean of the "
        f"per-seed fractions ± its standard error; {per_seed}; "
        f"{'met' if mean >= 0.5 else 'MISSED'} on the mean{close}). Mean MSE over the seeds ± its "
        f"standard error: {dbs}.",
    ]


def markdown(saved: dict, variant: Variant = LINEAR) -> str:
    levels = sorted(saved["levels"].values(), key=lambda level: _primary(level)["inverse_r2_db"])
    first = _primary(levels[0])
    names = ", ".join(f"{_primary(level)['inverse_r2_db']:g}" for level in levels)
    seeds = sorted({int(k) for level in levels for k in level["seeds"]})
    flag = "" if variant is LINEAR else " --observation spherical"
    latent = any(r["filter"] == "amdf" for level in levels for r in _primary(level)["rows"])
    lines = [
        f"## {variant.title}",
        "",
        f"Command: `python benchmarks/lorenz_kalmannet.py{flag} --levels=LEVELS [--seeds=SEEDS] "
        "--write-docs` (each level and seed is saved when it finishes; the speed runs are made "
        "for the filters of `--timing` (default: every learned one) where `--no-timing` is not "
        f"given; levels {names} dB; seeds {', '.join(map(str, seeds))}, the tables below for "
        f"seed {first['seed']}; {saved['threads']} thread(s), {saved['machine']}, torch "
        f"{saved['torch']}). Data: 1000 training, 100 validation and 200 test sequences of 100 "
        f"steps from x = (1, 1, 1), {variant.data}. The learned gains run over that mismatched "
        f"model and train for {first['train_steps']} optimiser steps each (batch 30, full "
        "sequences, AdamW lr 1e-3, KalmanNet's warmed up linearly over its first 20 steps as in "
        "the protocol, the best validation MSE kept). MSE in dB over the test "
        "sequences: mean ± its standard error, and the spread as the KalmanNet paper reports it "
        "(10 log10(mean + std) - 10 log10(mean)). NEES: its mean (3 is consistent); KalmanNet's "
        "covariance is the Joseph-form propagation with its learned gain.",
    ]
    if latent:
        config = next(
            r["config"] for lv in levels for r in _primary(lv)["rows"] if r["filter"] == "amdf"
        )
        n = config["window"]
        lines += [
            "",
            f"α-MDF (`amdf`) is given neither F nor h: it learns a latent process model, encoder "
            f"and decoder from the same training sequences (states and observations), "
            f"`AlphaMDFConfig.cpu` defaults (d_x {config['latent_dim']}, E "
            f"{config['ensemble_size']}, window N = {n}), for the same "
            f"{first['train_steps']} optimiser steps under the library's latent protocol "
            f"(`train_latent_filters`: AdamW lr 1e-3, batch {AMDF_BATCH} of full sequences, the "
            "best validation MSE kept; states and observations standardised by the training "
            "split's mean and std, its estimates mapped back). At test time it is given the "
            f"first {n} true states of each sequence (lifted by its auxiliary model, as its "
            f"authors' code starts it) and filters from step {n}: it is scored on steps {n}..99 "
            f'only, and so is every row in the column "MSE steps {n}.." (the same steps for '
            "all rows: compare α-MDF with that column). Its NEES (steps "
            f"{n}..) uses the sample covariance of its {config['ensemble_size']} decoded members.",
        ]
        best = {
            f"{_primary(lv)['inverse_r2_db']:g} dB": r["training"]["best_step"]
            for lv in levels
            for r in _primary(lv)["rows"]
            if r["filter"] == "amdf"
        }
        if set(best.values()) == {first["train_steps"]}:
            lines[-1] += (
                f" Its best validation MSE came at its last step ({first['train_steps']}) at "
                "every level: it was still improving when the budget ended."
            )
        else:
            lines[-1] += (
                " Its best validation step: "
                + ", ".join(f"{k}: {v}" for k, v in best.items())
                + "."
            )
    for level in levels:
        result = _primary(level)
        half, one = _targets(result)
        n = result.get("scored_from", 0)
        lines += [
            "",
            f"### 1/r^2 = {result['inverse_r2_db']:g} dB",
            "",
            f"| filter | process / observation model | steps (s) | MSE [dB] | spread [dB] "
            f"| NEES | MSE steps {n}.. [dB] | NEES steps {n}.. | ms / step (B = 200) |",
            "|---|---|---:|---:|---:|---:|---:|---:|---:|",
        ]
        for r in result["rows"]:
            run = r.get("training")
            steps = "-" if run is None else f"{run['steps']} ({run['seconds']:.0f})"
            nees_cell = f"{r['nees']:.2f}" if "nees" in r else "-"
            nees_from = f"{r['nees_from']:.2f}" if "nees_from" in r else "-"
            spread = f"{r['spread_db']:.2f}" if "spread_db" in r else "-"
            lines.append(
                f"| {r['filter']} | {r['model']} | {steps} | {_cell(r, '')} | {spread} "
                f"| {nees_cell} | {_cell(r, '_from')} | {nees_from} | {r['step_ms']:.2f} |"
            )
        at_ten = "" if one == "-" else f"; within 1 dB of the oracle at 10 dB: {one}"
        # The issue set its targets on the rotated case; elsewhere they are a yardstick only.
        title = "Targets" if variant is LINEAR else "The rotated case's targets, applied here"
        lines += [
            "",
            f"{title}: KalmanNet closes at least half of the gap between the mismatched EKF and "
            f"the oracle EKF: {half}{at_ten}.",
        ]
        lines += _seed_summary(level)
        if result["speed"]:
            lines += [
                "",
                "| learned gain | optimiser steps / s (batch, 100 steps) | ms / step, B = 1 "
                "| ms / step, B = 1024 |",
                "|---|---:|---:|---:|",
            ]
            for name, sp in result["speed"].items():
                lines.append(
                    f"| {name} | {sp['train_steps_per_s']:.2f} ({sp.get('batch_size', 30)}) "
                    f"| {sp['inference_ms_b1']:.2f} | {sp['inference_ms_b1024']:.2f} |"
                )
            rates = {k: v["train_steps_per_s"] for k, v in result["speed"].items()}
            if "kalmannet" in rates and "dekf" in rates:
                ratio = rates["dekf"] / rates["kalmannet"]
                lines += [
                    "",
                    f"KalmanNet's training step takes {ratio:.2f}x the dEKF's at batch 30 "
                    f"(target under 2x: {'met' if ratio < 2 else 'MISSED'}); one run of 20 "
                    "steps each, on a shared machine.",
                ]
    return "\n".join(lines)


def _primary(level: dict) -> dict:
    """The run a level's tables show: its lowest seed."""
    return level["seeds"][min(level["seeds"], key=int)]


def load(path: Path) -> dict:
    """The saved results, each level as ``{"seeds": {seed: run}}`` (files written before the
    seeds option held one run per level, which becomes its seed's entry)."""
    if not path.exists():
        return {"levels": {}}
    saved = json.loads(path.read_text())
    saved["levels"] = {
        key: level if "seeds" in level else {"seeds": {str(level["seed"]): level}}
        for key, level in saved["levels"].items()
    }
    return saved


def _names(text: str, *, allowed: tuple[str, ...], option: str) -> tuple[str, ...]:
    names = tuple(n for n in text.split(",") if n)
    unknown = [n for n in names if n not in allowed]
    if unknown:
        raise SystemExit(f"{option}: expected names among {', '.join(allowed)}, got {unknown}")
    return names


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--observation", choices=sorted(VARIANTS), default="linear")
    parser.add_argument("--levels", default="10", help="1/r^2 in dB, comma-separated")
    parser.add_argument("--seeds", default="0", help="data and training seeds, comma-separated")
    parser.add_argument("--train-steps", type=int, default=300, help="per learned filter")
    parser.add_argument("--particles", type=int, default=1000)
    parser.add_argument("--learned", default=None, help="learned rows (default: all)")
    parser.add_argument("--timing", default=None, help="learned rows to time (default: --learned)")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--no-timing", action="store_true", help="skip the speed runs")
    parser.add_argument("--write-docs", action="store_true")
    parser.add_argument("--docs-only", action="store_true")
    parser.add_argument(
        "--add-rows",
        default=None,
        help="classical rows to compute for every saved level and seed and add to the saved "
        "results (nothing is trained)",
    )
    parser.add_argument(
        "--results",
        type=Path,
        default=None,
        help="results JSON to add the runs to (default: the variant's, benchmarks/results/)",
    )
    args = parser.parse_args()
    variant = VARIANTS[args.observation]
    allowed = tuple(variant.learned)
    learned = _names(args.learned or ",".join(allowed), allowed=allowed, option="--learned")
    timing = (
        ()
        if args.no_timing
        else _names(args.timing or ",".join(learned), allowed=learned, option="--timing")
    )
    torch.set_num_threads(args.threads)
    if args.results is not None and args.write_docs:
        parser.error("--results: a study's own file is not the docs' table; drop --write-docs")
    if args.results is not None and not args.results.parent.is_dir():
        parser.error(f"--results: folder {str(args.results.parent)!r} does not exist")
    results = args.results or variant.results
    saved = load(results)
    if args.add_rows is not None:
        added = _names(args.add_rows, allowed=tuple(variant.classical), option="--add-rows")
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
                )
                runs = saved["levels"].setdefault(f"{level:g}", {"seeds": {}})["seeds"]
                # Speed runs not repeated now keep their earlier numbers.
                result["speed"] = {**runs.get(str(seed), {}).get("speed", {}), **result["speed"]}
                runs[str(seed)] = result
                saved.update(
                    torch=torch.__version__,
                    threads=torch.get_num_threads(),
                    machine=platform.processor() or platform.machine(),
                )
                write_json_atomic(results, saved)  # a long sweep keeps its runs
    text = markdown(saved, variant)
    print(text)
    if args.write_docs:
        replace_section(PAGE, variant.section, text)


if __name__ == "__main__":
    main()
