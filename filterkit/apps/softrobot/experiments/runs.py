"""The six soft-robot experiments, one function each; every one returns a JSON-serialisable dict.

Each takes an :class:`~filterkit.apps.softrobot.experiments.ExperimentSession` (which trains the models
a fold needs on first use, so experiments run in one process share them) and returns
``{'rows': ...}`` plus what else its table needs; :func:`run_experiment` adds the session's
record (options, seed, folds, training seconds).
"""

from __future__ import annotations

import itertools
from collections.abc import Callable, Sequence
from typing import Any

import torch
from tqdm.auto import tqdm

from ....data import load_dataset
from ....differentiable import DifferentiableFilter
from ....protocol import run_latent_filter
from ....sequences import Sequences
from .evaluate import over_folds, score_on_fold
from .experiment_config import MODALITIES
from .session import GROUPS, IMU, ExperimentSession, only_modalities

IMU_FILTERS = (*GROUPS["imu-learned"], "amdf")
FUSION_FILTERS = ("feature-fusion", "unimodal-fusion", "crossmodal-fusion", "amdf")


def subsets(modalities: Sequence[str]) -> tuple[tuple[str, ...], ...]:
    """The non-empty subsets of ``modalities``, smallest first, each in the given order."""
    return tuple(
        subset
        for size in range(1, len(modalities) + 1)
        for subset in itertools.combinations(modalities, size)
    )


SUBSETS = subsets(MODALITIES)
"""The soft robot's 7 non-empty modality subsets, smallest first."""

Timer = Callable[[dict[str, Callable[[], Any]], int], dict[str, dict]]


def _folds(session: ExperimentSession, label: str):
    return tqdm(range(session.config.folds), desc=label, unit="fold", disable=not session.progress)


def _score_filters(
    session: ExperimentSession,
    label: str,
    groups: tuple[str, ...],
    names: tuple[str, ...],
    modalities: Sequence[str],
) -> dict:
    """``{'rows'}``: the models ``names`` of ``groups``, each fold's, tested with ``modalities``."""
    per_fold: dict[str, list] = {name: [] for name in names}
    for fold in _folds(session, label):
        models = {
            name: model for group in groups for name, model in session.models(group, fold).items()
        }
        for name in names:
            per_fold[name].append(score_on_fold(session, models[name], fold, modalities=modalities))
    return {"rows": [{"filter": name, **over_folds(per_fold[name])} for name in names]}


REFERENCES = ("hold the start pose", "mean training pose")


def references(session: ExperimentSession) -> dict:
    """Scores without any filter, for scale: the true pose at step N - 1 (the last one a filter is
    given) held for the rest of the trial, and the mean pose of the fold's training trials (the
    circular mean for a declared angle: the mean of its (sin, cos) pair, restored)."""
    window = session.latent_window
    per_fold: dict[str, list] = {name: [] for name in REFERENCES}
    for fold in range(session.config.folds):
        states = session.sequences(fold, "test", normalized=False).states  # [B, T, D + k]
        truth = session.states(states[:, window:])
        held = session.states(states[:, window - 1 : window]).expand_as(truth)
        fit = session.sequences(fold, "fit", normalized=False).states
        mean = session.states(fit.mean(dim=(0, 1))).expand_as(truth)
        per_fold[REFERENCES[0]].append(session.scores(held, truth))
        per_fold[REFERENCES[1]].append(session.scores(mean, truth))
    return {"rows": [{"filter": name, **over_folds(per_fold[name])} for name in REFERENCES]}


def table1_imu(session: ExperimentSession) -> dict:
    """Table 1, IMU only: dEKF, DPF, dPF-M-lrn, dEnKF and α-MDF, each trained and tested on the IMU alone."""
    return _score_filters(session, "table1-imu", ("imu-learned", "imu-latent"), IMU_FILTERS, (IMU,))


def table1_all(session: ExperimentSession) -> dict:
    """Table 1, all modalities (RGB + depth + IMU on the arm): feature, unimodal and crossmodal
    fusion, and α-MDF."""
    return _score_filters(
        session, "table1-all", ("all-latent",), FUSION_FILTERS, session.modalities
    )


def table2_subsets(session: ExperimentSession) -> dict:
    """Table 2: the all-modality α-MDF (trained with modality dropout) tested with each non-empty
    subset of the session's modalities (7 on the arm)."""
    chosen = subsets(session.modalities)
    per_fold: dict[tuple[str, ...], list] = {subset: [] for subset in chosen}
    dropout = None
    for fold in _folds(session, "table2-subsets"):
        model = session.models("all-latent", fold)["amdf"]
        dropout = model.cfg.modality_dropout
        for subset in chosen:
            hidden = [m for m in session.modalities if m not in subset]
            per_fold[subset].append(
                score_on_fold(session, model, fold, modalities=session.modalities, hidden=hidden)
            )
    rows = [{"modalities": list(subset), **over_folds(per_fold[subset])} for subset in chosen]
    return {"rows": rows, "modality_dropout": dropout}


def mask_ablation(session: ExperimentSession) -> dict:
    """α-MDF with and without the diagonal attention mask M~, all modalities, same initialisation and budget."""
    return _score_filters(
        session, "mask-ablation", ("all-latent",), ("amdf", "amdf-nomask"), session.modalities
    )


DRIFT_MODELS = {
    **{name: (name, ()) for name in FUSION_FILTERS},
    "amdf (rgb hidden)": ("amdf", ("rgb",)),
}
"""Concept-drift rows: (trained model, modalities hidden at test)."""


def concept_drift(session: ExperimentSession) -> dict:
    """The all-modality models, trained at blend 0, on the same test trials re-rendered at each blend.

    Only the wall pixels of the RGB images change with the blend (depth, IMU and the arm do not),
    so the drifted data is the session's data with its RGB replaced. Simulated data only.
    """
    if not session.is_simulated or "rgb" not in session.modalities:
        raise ValueError(
            "concept-drift: expected the simulated arm with its rgb camera (the experiment "
            f"re-renders the test trials' background), got data {str(session.path)!r} with "
            f"modalities {list(session.modalities)}"
        )
    rows = []
    for blend in tqdm(
        session.config.blends, desc="concept-drift", unit="blend", disable=not session.progress
    ):
        raw = session.raw
        if blend != 0.0:
            drifted = load_dataset(session.dataset_path(blend)).to_sequences(modalities=["rgb"])
            observations = {**raw.observations, "rgb": drifted.observations["rgb"]}
            raw = Sequences(
                states=raw.states,
                observations=observations,
                actions=raw.actions,
                masks=dict(raw.masks),
            )
        per_fold: dict[str, list] = {name: [] for name in DRIFT_MODELS}
        for fold in range(session.config.folds):
            models = session.models("all-latent", fold)
            for label, (name, hidden) in DRIFT_MODELS.items():
                scores = score_on_fold(
                    session,
                    models[name],
                    fold,
                    modalities=session.modalities,
                    hidden=hidden,
                    raw=raw,
                )
                per_fold[label].append(scores)
        rows += [
            {"filter": label, "blend": blend, **over_folds(per_fold[label])}
            for label in DRIFT_MODELS
        ]
    return {"rows": rows, "background_seed": session.config.background_seed}


def _timed_call(model, data, window: int) -> Callable[[], Any]:
    """A no-argument call that filters ``data`` once (batch 1) under no_grad, returning the FilterResult."""
    generator = torch.Generator()
    learned = isinstance(model, DifferentiableFilter)
    if learned:  # from the true state at step N - 1, so that both kinds filter steps N..
        data = data.window(window - 1, data.steps)

    def call():
        with torch.no_grad():
            if learned:
                return model.run_window(data, generator=generator)[0]
            return run_latent_filter(model, data, generator=generator)[0]

    return call


def wallclock(session: ExperimentSession, *, timer: Timer) -> dict:
    """Time per filtered step of every trained filter of fold 0, batch 1, IMU only and all modalities.

    ``timer(calls, steps)`` times the no-argument ``calls`` {name: call} (each filters ``steps``
    steps of one test trial) and returns ``{name: {'best_s', 'median_s', ...}}`` per step; the
    benchmark script passes the interleaved round-robin of ``benchmarks/_timing.py``. Ratios are
    against the dEKF of the same run. Every call filters the same ``timing_steps`` steps (the
    differentiable filters start one step earlier, from a true state, as the latent ones do from N).
    """
    window, steps = session.latent_window, session.config.timing_steps
    trial = session.sequences(0, "test").select(slice(0, 1))
    if trial.steps < window + steps:
        raise ValueError(
            f"timing_steps: expected at most {trial.steps - window} (trial length - N), got {steps}"
        )
    trial = trial.window(0, window + steps)
    calls: dict[str, Callable[[], Any]] = {}
    for group, label in (("imu-learned", "imu"), ("imu-latent", "imu"), ("all-latent", "all")):
        data = only_modalities(trial, session.group_modalities(group))

        for name, model in session.models(group, 0).items():
            calls[f"{name} ({label})"] = _timed_call(model, data, window)
    timings = timer(calls, steps)
    reference = timings["dekf (imu)"]
    rows = [
        {
            "filter": name,
            "best_s": t["best_s"],
            "median_s": t["median_s"],
            "vs_dekf_best": t["best_s"] / reference["best_s"],
            "vs_dekf_median": t["median_s"] / reference["median_s"],
            "rounds": len(t.get("runs_s", ())),
        }
        for name, t in timings.items()
    ]
    return {"rows": rows, "batch": 1, "steps": steps, "threads": torch.get_num_threads()}


EXPERIMENTS: dict[str, Callable[..., dict]] = {
    "references": references,
    "table1-imu": table1_imu,
    "table1-all": table1_all,
    "table2-subsets": table2_subsets,
    "mask-ablation": mask_ablation,
    "concept-drift": concept_drift,
    "wallclock": wallclock,
}
"""Every experiment by its command-line name, in the order ``all`` runs them."""


def run_experiment(name: str, session: ExperimentSession, *, timer: Timer | None = None) -> dict:
    """Run experiment ``name`` (a key of :data:`EXPERIMENTS`); its result plus the session's record.

    ``timer`` is required by (and only passed to) 'wallclock'.
    """
    if name not in EXPERIMENTS:
        raise ValueError(f"name: expected one of {', '.join(EXPERIMENTS)}, got {name!r}")
    if name == "wallclock":
        if timer is None:
            raise ValueError(
                "timer: the 'wallclock' experiment needs a timer(calls, steps), got None"
            )
        result = wallclock(session, timer=timer)
    else:
        result = EXPERIMENTS[name](session)
    return {"experiment": name, **result, **session.describe()}
