"""The lines a section of the experiments opens with: where the data came from, the training
budgets, the setup of the run and the optimiser steps its models took."""

from __future__ import annotations

from .report_cells import _label


def _source_text(payload: dict) -> str:
    """Where the data came from: the simulated arm with its sizes, or the file with its attributes.

    Results written before the harness took files have no ``source``: they are the simulated arm.
    """
    cfg, source = payload["config"], payload.get("source", {"kind": "simulated"})
    if source["kind"] == "simulated":
        return (
            f"Simulated soft arm (`docs/softrobot.md`): {payload['trials']} trials x "
            f"{cfg['steps_per_trial']} frames, {cfg['size']}x{cfg['size']} images, seed {payload['seed']}"
        )
    units = source["state_units"] or ["-"] * len(source["state_names"])
    columns = ", ".join(f"{n} ({u})" for n, u in zip(source["state_names"], units))
    modalities = ", ".join(
        f"{m} [{'x'.join(map(str, shape))}]" for m, shape in source["modalities"].items()
    )
    layout = source["layout"]
    roles = [
        f"position {', '.join(layout['position'])} ({layout['position_unit']})"
        if layout["position"]
        else "",
        f"quaternion {', '.join(layout['quaternion_wxyz'])} (w first)"
        if layout["quaternion_wxyz"]
        else "",
        f"angles {', '.join(layout['angles'])} (filtered as sin, cos)" if layout["angles"] else "",
    ]
    declared = "; ".join(r for r in roles if r) or "no roles: RMSE per column"
    cut = ""
    if source.get("trial_window"):
        stride = source.get("trial_stride") or source["trial_window"]
        cut = (
            f" (its recordings cut into trials of {source['trial_window']} steps, stride "
            f"{stride}; {source['left_out_steps']} recorded steps in shorter tails left out)"
        )
    return (
        f"Dataset file `{source['path']}`{cut}: {source['sequences']} trials x {source['steps']} steps at "
        f"{source['rate_hz']:g} Hz, modalities {modalities}; state {columns}; declared layout: "
        f"{declared}; seed {payload['seed']}"
    )


def _budget_text(cfg: dict) -> str:
    """The training budgets per model and fold: optimiser steps with optional wall-clock caps, or
    (results written before step budgets) the wall-clock seconds they had."""
    if "learned_steps" not in cfg:
        return (
            f"differentiable filters {cfg['pretrain_seconds']:.0f} s shared process-model pre-training + "
            f"{cfg['learned_seconds']:.0f} s each; α-MDF (IMU) {cfg['latent_imu_seconds']:.0f} s; "
            f"all-modality latent filters {cfg['latent_seconds']:.0f} s each"
        )
    caps = [
        f"{what} {cfg[key]:g} s"
        for what, key in (
            ("pre-training", "pretrain_seconds"),
            ("differentiable filters", "learned_seconds"),
            ("α-MDF (IMU)", "latent_imu_seconds"),
            ("all-modality latent filters", "latent_seconds"),
        )
        if cfg[key] is not None
    ]
    return (
        f"optimiser steps: differentiable filters {cfg['pretrain_steps']} shared process-model "
        f"pre-training + {cfg['learned_steps']} each; α-MDF (IMU) {cfg['latent_imu_steps']}; "
        f"all-modality latent filters {cfg['latent_steps']} each; "
        + (f"wall-clock caps {', '.join(caps)}" if caps else "no wall-clock cap")
    )


def _setup_line(payload: dict, command: str) -> str:
    cfg = payload["config"]
    train_s = sum(payload["training_seconds"].values())
    simulated = payload.get("source", {"kind": "simulated"})["kind"] == "simulated"
    scores = (
        "EE = tip position error (cm), orientation = geodesic angle (degrees)"
        if simulated
        else "scores by the file's declared layout, in its units"
    )
    return (
        f"Command: `{command}`. {_source_text(payload)}; "
        f"{cfg['folds']}-fold cross-validation by trial (a tenth of each training side for validation), "
        f"mean ± standard error over folds. Budgets per model and fold in {_budget_text(cfg)} "
        f"(batch {cfg['batch_size']}, AdamW lr {cfg['lr']}, one CPU thread; {train_s:.0f} s of training behind this run). "
        f"Scored from step 3 of every test trial. {scores[0].upper()}{scores[1:]}."
    )


def _steps_line(payload: dict, groups: tuple[str, ...]) -> str:
    """Mean optimiser steps per model over folds, from the session's training runs (if recorded)."""
    steps: dict[str, list[int]] = {}
    for key, run in payload.get("training_runs", {}).items():
        group, _, name = key.split("/")
        if group in groups:
            steps.setdefault(name, []).append(run["steps"])
    if not steps:
        return ""
    parts = [f"{_label(name)} {sum(values) / len(values):.0f}" for name, values in steps.items()]
    return (
        "Optimiser steps per model within its budget (mean over folds): " + ", ".join(parts) + "."
    )
