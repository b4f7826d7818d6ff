"""``filterkit train``: one learned filter trained on a task or a dataset file and saved for reuse."""

from __future__ import annotations

import argparse
import json
import shutil
import signal
import sys
import tempfile
from dataclasses import replace
from pathlib import Path

from ..amdf import LATENT_FILTERS, AlphaMDFConfig
from ..atomic import check_writable, write_json_atomic
from ..comparison import (
    learned_setup_for,
)
from ..comparison.folds import VALIDATION_WINDOW_FACTOR
from ..data import load_dataset
from ..differentiable import LearnedSetup
from ..protocol import train_latent_filters, train_learned_filters
from ..tasks import get_task
from .options import protocol_config

VALIDATION_FRACTION = 0.1
"""The share of a dataset's sequences that ``train --data`` validates on."""


def _dataset_training(args: argparse.Namespace):
    """Training and validation windows of a dataset file and the setup with its statistics.

    Validation holds a tenth of the sequences (at least one), drawn with ``--seed``
    (:func:`~filterkit.data.train_val_split`: a recording's order often follows a session, so
    its first tenth would not be like the rest); states, actions and observations are
    normalised with the statistics of the others, declared angles are filtered as (sin, cos)
    pairs. The statistics, the validation sequences and the angle map are saved in the setup
    (``normalization`` and ``extra``).
    """
    from ..data import (
        AngleEmbedding,
        NormalizationStats,
        StateLayout,
        cut_trials,
        train_val_split,
        window_batch,
    )
    from ..data.layout import select_modalities

    dataset = load_dataset(args.data)
    if args.trial_window is not None:
        dataset = cut_trials(dataset, args.trial_window, stride=args.trial_stride)
    if len(dataset) < 2:
        raise ValueError(
            f"--data: expected at least 2 sequences (training and validation), got {len(dataset)}; "
            "cut a long recording with --trial-window"
        )
    embedding = AngleEmbedding.from_layout(StateLayout.from_metadata(dataset.metadata))
    dataset = embedding.embed_dataset(dataset)
    names = select_modalities(dataset.modalities, args.modalities)
    fit_idx, val_idx = train_val_split(range(len(dataset)), VALIDATION_FRACTION, seed=args.seed)
    protocol = protocol_config(args)
    window = min(protocol.window, max(dataset.lengths))  # short recordings: whole sequences
    protocol = replace(protocol, window=window)
    train = window_batch(dataset, fit_idx, window, stride=max(1, window // 4), modalities=names)
    # As compare --data validates: windows twice the training window (the spread the covariance
    # scale is fitted to settles only after the first steps from the true start).
    longest = max(dataset.records[i].steps for i in val_idx)
    val_window = max(window, min(VALIDATION_WINDOW_FACTOR * window, longest))
    val = window_batch(dataset, val_idx, val_window, stride=val_window, modalities=names)
    first = dataset.records[0]
    keys = ["state", "action", *(f"obs/{m}" for m in names)]
    stats = embedding.fix_stats(NormalizationStats.compute(dataset, fit_idx).subset(keys))
    setup = LearnedSetup(
        state_dim=first.state.shape[1],
        modalities={m: first.obs[m].shape[1] for m in names},
        action_dim=0 if first.action is None else first.action.shape[1],
        normalization=stats.to_dict(),
        extra={
            "validation": {
                "sequences": val_idx,
                "seed": args.seed,
                "fraction": VALIDATION_FRACTION,
                "window": val_window,
            },
            "state_columns": list(dataset.metadata.state_names),
            "angle_embedding": embedding.to_dict(),
        },
        **({} if args.ensemble_size is None else {"ensemble_size": args.ensemble_size}),
    )
    for batch, length, role in ((train, window, "train"), (val, val_window, "validate")):
        if batch.skipped:
            print(
                f"note: sequences {sorted(batch.skipped)} are shorter than the {length}-step "
                f"windows they would {role} on and {role} nothing",
                file=sys.stderr,
            )
    return train.data, val.data, setup, protocol


_COMPLETE = ("checkpoint.pt", "config.json", "history.json")


class _Interrupted(Exception):
    """SIGINT or SIGTERM arrived during training."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


def _raise_interrupted(signum: int, frame) -> None:
    raise _Interrupted(signum)


def run_train(args: argparse.Namespace) -> int:
    """``filterkit train``: train ``--filter`` on a task or a ``--data`` file into ``--out``
    (config, checkpoint, history), staged and moved into place complete, so that ``--out``
    holds a complete checkpoint or nothing, also after SIGINT or SIGTERM."""
    source = Path(args.data).stem if args.data else args.task
    out = Path(args.out or f"models/{args.filter}-{source}-seed{args.seed}")
    check_writable("--out", out / "checkpoint.pt")  # before any data is read or step trained
    if args.data:
        train, val, setup, protocol = _dataset_training(args)
    else:
        if args.trial_window or args.trial_stride:
            raise ValueError("--trial-window/--trial-stride: expected them with --data, not --task")
        task = get_task(args.task)
        train = task.sample(args.train_sequences, args.steps, seed=10_000 + args.seed)
        val = task.sample(max(args.train_sequences // 10, 2), args.steps, seed=10_001 + args.seed)
        setup = learned_setup_for(task)
        protocol = protocol_config(args)
    protocol = replace(protocol, checkpoint_every=args.checkpoint_every)
    has_checkpoint = (out / "checkpoint.pt").is_file()
    if args.resume and not has_checkpoint:
        raise ValueError(f"--resume: expected a checkpoint in {str(out)!r} to continue, found none")
    if has_checkpoint and not args.resume:
        raise ValueError(
            f"--out: {str(out)!r} holds a checkpoint; pass --resume to continue it or choose "
            "another folder"
        )
    out.parent.mkdir(parents=True, exist_ok=True)
    # Train into a staging folder and move a complete checkpoint into place at the end or on
    # SIGINT/SIGTERM (the last one the trainer wrote, at a validation), so ``out`` holds either
    # a complete checkpoint or nothing, and no staging folder outlives the run.
    staging = Path(tempfile.mkdtemp(dir=out.parent, prefix=f".{out.name}-staging-"))
    handlers = {
        sig: signal.signal(sig, _raise_interrupted) for sig in (signal.SIGINT, signal.SIGTERM)
    }
    interrupted: _Interrupted | None = None
    try:
        if args.resume:
            shutil.copytree(out, staging / args.filter)
        try:
            model, val = _train_one(args, setup, train, val, protocol, staging, task_name=source)
        except _Interrupted as error:
            interrupted = error
        # No second signal may cut the move short.
        for sig in handlers:
            signal.signal(sig, signal.SIG_IGN)
        written = staging / args.filter
        if all((written / name).is_file() for name in _COMPLETE):
            out.mkdir(exist_ok=True)
            for item in written.iterdir():
                item.replace(out / item.name)
    finally:
        for sig, handler in handlers.items():
            signal.signal(sig, handler)
        shutil.rmtree(staging, ignore_errors=True)
    if interrupted is not None:
        if (out / "checkpoint.pt").is_file():
            step = json.loads((out / "history.json").read_text()).get("step", [0])
            print(
                f"interrupted by {interrupted}; checkpoint of step {step[-1] if step else 0} in "
                f"{out}; continue with --resume",
                file=sys.stderr,
            )
        else:
            print(
                f"interrupted by {interrupted} before the first checkpoint; nothing written",
                file=sys.stderr,
            )
        return 128 + interrupted.signum
    with_val = model.training_loss(val).item()
    held_out = setup.extra.get("validation")
    which = ""
    if held_out:
        count = len(held_out["sequences"])
        which = (
            f" on {count} sequence{'' if count == 1 else 's'} drawn with seed "
            f"{held_out['seed']} (listed in config.json)"
        )
    calibration = json.loads((out / "config.json").read_text()).get("after_training")
    scale = (
        ""
        if calibration is None
        else f"; covariance scale {calibration['covariance_scale']:.4g} (fitted on "
        f"{calibration['windows']} validation windows of {calibration['window_steps']} steps)"
    )
    if calibration is not None and calibration.get("innovation_reference") is not None:
        scale += (
            f", matched to the innovations (reference NIS per dimension "
            f"{calibration['innovation_reference']:.4g})"
        )
    print(
        f"trained {args.filter} on {source}; validation loss {with_val:.4f}{which}{scale}; "
        f"checkpoint in {out}"
    )
    return 0


NORMALIZATION_FILE = "normalization.json"
"""Beside a latent filter's checkpoint trained on a dataset: the statistics its data was
normalised with (the model's config holds none), to normalise inputs and denormalise results."""


def _train_one(args, setup: LearnedSetup, train, val, protocol, staging: Path, *, task_name: str):
    """Train ``args.filter`` into ``staging/<filter>``: a learned filter with its preset, or a
    latent one (α-MDF, its ablations, the fusion baselines) with the task's or the data's
    α-MDF CPU preset, on normalised data when the setup has statistics (saved beside it).
    Returns the model and the validation windows as it sees them."""
    if args.filter not in LATENT_FILTERS:
        model = train_learned_filters(
            [args.filter],
            setup,
            train,
            val,
            protocol,
            checkpoint_root=staging,
            resume=args.resume,
        )[args.filter]
        return model, val
    from ..comparison import latent_config_for
    from ..data import NormalizationStats

    if args.data:
        ensemble = {} if args.ensemble_size is None else {"ensemble_size": args.ensemble_size}
        config = AlphaMDFConfig.cpu(setup.state_dim, setup.modalities, setup.action_dim, **ensemble)
    else:
        config = latent_config_for(get_task(task_name))
        if args.ensemble_size is not None:
            config = config.with_options(ensemble_size=args.ensemble_size)
    if setup.normalization:
        stats = NormalizationStats.from_dict(setup.normalization)
        train, val = stats.normalize_sequences(train), stats.normalize_sequences(val)
        (staging / args.filter).mkdir(parents=True, exist_ok=True)
        write_json_atomic(staging / args.filter / NORMALIZATION_FILE, setup.normalization)
    model = train_latent_filters(
        [args.filter],
        config,
        train,
        val,
        protocol,
        checkpoint_root=staging,
        resume=args.resume,
        calibration=val,  # the validation windows, as the learned filters' scale
    )[args.filter]
    return model, val
