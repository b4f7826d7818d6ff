"""Bring your own recording: what a roboticist does with a real log, through the public API and CLI.

The recording: one long 30 Hz log of a tip position in millimetres and an x, y, z, w quaternion,
integer actuator pressures and a 6-value IMU, cut into trials from the command line. Scores are
checked against numpy computations on the raw file; budgets are tiny (--train-steps).
"""

from __future__ import annotations

import json
import os
import signal
from pathlib import Path

import numpy as np
import pytest
import torch

from filterkit.amdf import LATENT_FILTERS
from filterkit.cli import main
from filterkit.comparison import compare_dataset, dataset_sequences
from filterkit.data import (
    AngleEmbedding,
    Dataset,
    NormalizationStats,
    SequenceRecord,
    StateLayout,
    cut_trials,
    layout_errors,
    load_dataset,
    padded_sequences,
    save_dataset,
)
from filterkit.data.format import DatasetMetadata
from filterkit.differentiable import LEARNED_FILTERS
from filterkit.protocol import ProtocolConfig
from filterkit.training import Trainer

STATE_NAMES = ["x", "y", "z", "qx", "qy", "qz", "qw"]
TINY = ["--train-steps", "2", "--seed", "0"]


def _robot_log(steps: int = 600, *, scale: float = 1.0, seed: int = 0) -> SequenceRecord:
    """A tip moving under integer pressures: position in mm (times ``scale``), quaternion xyzw."""
    rng = np.random.default_rng(seed)
    t = np.arange(steps) / 30.0
    pressure = np.round(480 + 360 * np.sin(np.outer(t, [0.31, 0.53, 0.71, 0.97]))).astype(np.int16)
    drive = (pressure.astype(np.float64) - 480) / 360
    position = 200 + np.cumsum(drive[:, :3], axis=0) * 0.8
    angle = 0.5 * np.sin(0.4 * t)
    half = angle / 2
    axis = np.array([0.48, 0.36, 0.8])
    quaternion = np.concatenate([np.sin(half)[:, None] * axis, np.cos(half)[:, None]], axis=1)
    imu = np.concatenate([drive[:, :3], np.gradient(angle)[:, None] * axis], axis=1)
    imu += 0.01 * rng.normal(size=imu.shape)
    state = np.concatenate([position * scale, quaternion], axis=1)
    return SequenceRecord(state=state, action=pressure, obs={"imu": imu})


def _save(path: Path, records: list[SequenceRecord], *, unit: str = "mm") -> Path:
    return save_dataset(
        path,
        records,
        rate_hz=30.0,
        state_names=STATE_NAMES,
        state_units=[unit] * 3 + ["1"] * 4,
        action_names=["p0", "p1", "p2", "p3"],
        state_position=["x", "y", "z"],
        state_quaternion=["qx", "qy", "qz", "qw"],
        state_quaternion_order="xyzw",
        overwrite=True,
    )


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> Path:
    """One 300-step log (10 s at 30 Hz)."""
    return _save(tmp_path_factory.mktemp("log") / "robot.h5", [_robot_log(300)])


def _quaternion_angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Geodesic angle between quaternions (any order, same in both): 2 acos |<a, b>| of unit ones."""
    a = a / np.linalg.norm(a, axis=-1, keepdims=True)
    b = b / np.linalg.norm(b, axis=-1, keepdims=True)
    return np.degrees(2 * np.arccos(np.clip(np.abs((a * b).sum(-1)), 0.0, 1.0)))


def test_the_state_layout_is_declared_in_the_file_and_scores_follow_it(recording: Path) -> None:
    dataset = load_dataset(recording)
    layout = StateLayout.from_metadata(dataset.metadata)
    assert layout.position == (0, 1, 2) and layout.position_unit == "mm"
    assert layout.quaternion == (6, 3, 4, 5)  # w first, from the file's x, y, z, w
    truth = torch.from_numpy(dataset[0].state[None])
    rng = np.random.default_rng(1)
    estimate = truth + torch.from_numpy(
        rng.normal(scale=[3, 3, 3, 0.05, 0.05, 0.05, 0.05], size=truth.shape)
    )
    valid = torch.ones(truth.shape[:2], dtype=torch.bool)
    valid[0, 250:] = False
    scores = layout_errors(estimate, truth, valid, layout)
    e, x = estimate[0, :250].numpy(), truth[0, :250].numpy()
    distance = np.linalg.norm(e[:, :3] - x[:, :3], axis=1).mean()
    assert scores["position_error"] == pytest.approx(distance, rel=1e-9)
    assert scores["position_error_cm"] == pytest.approx(distance / 10, rel=1e-9)
    angle = _quaternion_angle_deg(e[:, 3:], x[:, 3:]).mean()
    assert scores["orientation_error_deg"] == pytest.approx(angle, rel=1e-6)
    assert "rmse" not in scores  # every column has a role


@pytest.mark.parametrize(
    ("layout", "message"),
    [
        ({"state_position": ["x", "nope"]}, "state_position: expected names among state_names"),
        ({"state_quaternion": ["qx", "qy", "qz"], "state_quaternion_order": "xyzw"}, "4 entries"),
        ({"state_quaternion": ["qx", "qy", "qz", "qw"]}, "state_quaternion_order: expected it"),
        (
            {"state_quaternion": ["qx", "qy", "qz", "qw"], "state_quaternion_order": "zyxw"},
            "expected one of",
        ),
        ({"state_position": ["x"], "state_angles": ["x"]}, "already declared in state_position"),
    ],
)
def test_a_wrong_layout_is_refused_by_name(tmp_path: Path, layout: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        save_dataset(
            tmp_path / "bad.h5",
            [_robot_log(10)],
            rate_hz=30.0,
            state_names=STATE_NAMES,
            **layout,
        )


def test_integer_actions_are_stored_as_recorded_and_converted_to_float(recording: Path) -> None:
    dataset = load_dataset(recording)
    assert dataset[0].action.dtype == np.int16
    batch = dataset.to_sequences(dtype=torch.float64)
    assert batch.actions.dtype == torch.float64
    assert torch.equal(batch.actions[0], torch.from_numpy(dataset[0].action.astype(np.float64)))
    bad = _robot_log(10)
    bad.action = bad.action > 480
    with pytest.raises(ValueError, match="action: expected a float or integer array"):
        _save(recording.parent / "bool.h5", [bad])


def test_a_long_recording_is_cut_into_trials_and_the_tail_is_kept(tmp_path: Path) -> None:
    dataset = load_dataset(_save(tmp_path / "long.h5", [_robot_log(600)]))
    trials = cut_trials(dataset, 90)
    assert trials.lengths == [90] * 6 + [60]  # 600 steps: nothing dropped
    assert np.array_equal(trials[6].state, dataset[0].state[540:])
    assert np.array_equal(trials[2].action, dataset[0].action[180:270])
    overlapping = cut_trials(dataset, 200, stride=150)
    assert overlapping.lengths == [200, 200, 200, 150]
    assert np.array_equal(overlapping[3].obs["imu"], dataset[0].obs["imu"][450:])


def test_unequal_lengths_are_padded_with_their_lengths_never_cropped(tmp_path: Path) -> None:
    path = _save(tmp_path / "uneven.h5", [_robot_log(3), _robot_log(40, seed=1)])
    with pytest.raises(ValueError, match="expected sequences of equal length"):
        dataset_sequences(str(path))
    padded = padded_sequences(load_dataset(path))
    assert padded.lengths == [3, 40] and padded.data.steps == 40
    assert padded.valid.sum(1).tolist() == [3, 40]
    assert not padded.data.masks["imu"][0, 3:].any() and padded.data.masks["imu"][0, :3].all()


def _payload(path: Path) -> dict:
    return json.loads(path.read_text())


def test_compare_data_runs_every_learned_and_latent_filter_through_the_cli(
    recording: Path, tmp_path: Path, capsys
) -> None:
    """The user's command with every filter that learns from data, tiny step budgets."""
    out = tmp_path / "all.json"
    filters = ",".join((*LEARNED_FILTERS, *LATENT_FILTERS))
    args = ["compare", "--data", str(recording), "--filters", filters, "--modalities", "imu"]
    args += ["--trial-window", "15", "--folds", "2", "--ensemble-size", "12", "--particles", "40"]
    assert main([*args, *TINY, "--json", str(out)]) == 0
    table = capsys.readouterr().out
    assert "20 sequences of 15-15 steps" in table and "2 folds of 10/10 test sequences" in table
    payload = _payload(out)
    details = payload["details"]
    rows = {r["filter"]: r for r in payload["results"]}
    assert list(rows)[:2] == ["hold-start", "mean-train-state"]
    assert set(rows) == {"hold-start", "mean-train-state", *filters.split(",")}
    for fold in details["training_per_fold"]:
        assert {name: fold[name]["steps"] for name in filters.split(",")} == dict.fromkeys(
            filters.split(","), 2
        )
        assert all(fold[name]["seconds"] > 0 for name in filters.split(","))
    assert payload["training"]["setup"]["ensemble_size"] == 12
    assert payload["training"]["latent_config"]["ensemble_size"] == 12
    assert payload["training"]["protocol"]["eval_particles"] == 40
    # The hold-start reference, scored from step N = 3 on each test trial, from the raw file.
    trials = cut_trials(load_dataset(recording), 15)
    start = details["scored_from_step"]
    assert start == 3
    errors = []
    for split in details["splits"]:
        per_fold = [
            np.linalg.norm(trials[i].state[start:, :3] - trials[i].state[0, :3], axis=1)
            for i in split["test"]
        ]
        errors.append(np.concatenate(per_fold).mean())
    hold = rows["hold-start"]["scores"]
    assert hold["position_error"] == pytest.approx(np.mean(errors), rel=1e-5)
    assert hold["position_error_cm"] == pytest.approx(np.mean(errors) / 10, rel=1e-5)
    # Two gradient steps do not beat both references: the table says so.
    flagged = [name for name, r in rows.items() if r["beats_references"] is False]
    assert flagged and all(f"{name} (!)" in table for name in flagged)


def test_folds_are_by_sequence_and_say_their_true_sizes(recording: Path) -> None:
    protocol = ProtocolConfig(train_steps=1)
    table = compare_dataset(recording, ["dekf"], folds=3, trial_window=15, protocol=protocol)
    details = table.details
    assert details["test_sequences"] == [7, 7, 6]
    assert sorted(i for split in details["splits"] for i in split["test"]) == list(range(20))
    for split in details["splits"]:
        assert not set(split["test"]) & set(split["fit"] + split["val"])
    assert "3 folds of 7/7/6 test sequences" in table.to_markdown()
    trials = cut_trials(load_dataset(recording), 15)
    errors = []
    for split in details["splits"]:  # the mean state of each fold's training split
        mean = np.concatenate([trials[i].state for i in split["fit"]]).mean(axis=0)
        tested = np.concatenate([trials[i].state[1:] for i in split["test"]])
        errors.append(np.linalg.norm(tested[:, :3] - mean[:3], axis=1).mean())
    reference = table.results[1]
    assert reference.filter == "mean-train-state"
    assert reference.scores["position_error"] == pytest.approx(np.mean(errors), rel=1e-5)
    # Each fold's scores are kept beside their mean: the reference's are the errors above.
    per_fold = [fold["position_error"] for fold in details["scores_per_fold"]["mean-train-state"]]
    assert per_fold == pytest.approx(errors, rel=1e-5)
    for row in table.results:
        folds = details["scores_per_fold"][row.filter]
        assert len(folds) == 3
        assert np.mean([f["position_error"] for f in folds]) == pytest.approx(
            row.scores["position_error"], rel=1e-12
        )


def test_classical_filters_are_refused_on_a_dataset_with_the_reason(
    recording: Path, capsys
) -> None:
    assert main(["compare", "--data", str(recording), "--filters", "ekf,dekf"]) == 2
    assert "['ekf'] need the analytic model of a built-in task" in capsys.readouterr().err


def test_one_fold_is_a_train_test_split_and_short_trials_are_reported(tmp_path: Path) -> None:
    records = [_robot_log(40, seed=s) for s in range(9)] + [_robot_log(3, seed=9)]
    path = _save(tmp_path / "short.h5", records)
    protocol = ProtocolConfig(train_steps=2)
    table = compare_dataset(path, ["dekf"], folds=1, protocol=protocol)
    details = table.details
    assert table.folds == 1 and details["test_sequences"] == [2]
    split = details["splits"][0]
    assert sorted(split["fit"] + split["val"] + split["test"]) == list(range(10))
    assert details["lengths"] == [40] * 9 + [3]
    if 9 in split["fit"] + split["val"]:
        assert details["skipped_short_sequences"] == [[9]]
    assert "one train/test split, 2 test sequences" in table.to_markdown()


def test_scores_are_in_the_files_units_whatever_they_are(tmp_path: Path) -> None:
    """Normalisation from the training split: the same log in metres and in millimetres trains
    the same filter and scores the same centimetres."""
    trials = lambda scale: [_robot_log(60, scale=scale, seed=s) for s in range(6)]  # noqa: E731
    in_mm = _save(tmp_path / "mm.h5", trials(1.0))
    in_m = _save(tmp_path / "m.h5", trials(1e-3), unit="m")
    protocol = ProtocolConfig(train_steps=3, window=10)
    runs = [
        compare_dataset(p, ["dekf"], folds=2, protocol=protocol, dtype=torch.float64)
        for p in (in_mm, in_m)
    ]
    mm, m = ({r.filter: r.scores for r in run.results} for run in runs)
    for name in ("hold-start", "mean-train-state", "dekf"):
        assert mm[name]["position_error_cm"] == pytest.approx(
            m[name]["position_error_cm"], rel=1e-6
        )
        assert mm[name]["orientation_error_deg"] == pytest.approx(
            m[name]["orientation_error_deg"], rel=1e-6
        )
    assert mm["dekf"]["position_error"] == pytest.approx(
        1e3 * m["dekf"]["position_error"], rel=1e-6
    )


def test_a_seeded_step_budget_repeats_bitwise(recording: Path, tmp_path: Path) -> None:
    outputs = [tmp_path / "a.json", tmp_path / "b.json"]
    for out in outputs:
        args = ["compare", "--data", str(recording), "--filters", "dekf,dpf,amdf"]
        args += [
            "--trial-window",
            "60",
            "--folds",
            "2",
            "--ensemble-size",
            "4",
            "--particles",
            "30",
        ]
        assert main([*args, "--train-steps", "3", "--json", str(out)]) == 0
    first, second = (_payload(p) for p in outputs)
    strip = {"step_ms", "step_ms_se"}
    rows = [
        [{k: v for k, v in r.items() if k not in strip} for r in p["results"]]
        for p in (first, second)
    ]
    assert rows[0] == rows[1]
    steps = [
        [{n: f[n]["steps"] for n in f} for f in p["details"]["training_per_fold"]]
        for p in (first, second)
    ]
    assert steps[0] == steps[1] == [{"process_model": 3, "dekf": 3, "dpf": 3, "amdf": 3}] * 2


def _train_args(data: Path, out: Path) -> list[str]:
    return [
        "train", "--data", str(data), "--filter", "dekf", "--trial-window", "30",
        "--train-steps", "8", "--checkpoint-every", "2", "--out", str(out),
    ]  # fmt: skip


def _interrupt_at(monkeypatch, step: int, signum: int) -> None:
    """Deliver ``signum`` to this process when the trainer reaches optimiser step ``step``."""
    original = Trainer._train_step

    def train_step(self, train):
        if self.step == step and self.checkpoint_dir is not None:
            os.kill(os.getpid(), signum)
        return original(self, train)

    monkeypatch.setattr(Trainer, "_train_step", train_step)


def test_train_resume_continues_an_interrupted_run_exactly(
    recording: Path, tmp_path: Path, monkeypatch, capsys
) -> None:
    whole, parts = tmp_path / "whole", tmp_path / "parts"
    assert main(_train_args(recording, whole)) == 0
    with monkeypatch.context() as patch:
        _interrupt_at(patch, 5, signal.SIGINT)
        assert main(_train_args(recording, parts)) == 128 + signal.SIGINT
    assert "interrupted by SIGINT; checkpoint of step 4" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["parts", "whole"]  # no staging left
    assert main(_train_args(recording, parts)) == 2  # a checkpoint is there: --resume or not
    assert "pass --resume to continue it" in capsys.readouterr().err
    assert main([*_train_args(recording, parts), "--resume"]) == 0
    a = torch.load(whole / "checkpoint.pt", weights_only=True)
    b = torch.load(parts / "checkpoint.pt", weights_only=True)
    assert a["step"] == b["step"] == 8
    for key, value in a["model"].items():
        assert torch.equal(value, b["model"][key]), key
    assert a["history"]["loss"] == b["history"]["loss"]


def test_sigterm_before_the_first_checkpoint_leaves_nothing(
    recording: Path, tmp_path: Path, monkeypatch, capsys
) -> None:
    _interrupt_at(monkeypatch, 1, signal.SIGTERM)
    assert main(_train_args(recording, tmp_path / "m")) == 128 + signal.SIGTERM
    assert "before the first checkpoint; nothing written" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


@pytest.mark.slow
def test_every_learned_filter_beats_both_references_on_a_pendulum_saved_as_a_file(
    tmp_path: Path,
) -> None:
    """A built-in task saved as a file goes the user's path; 200 steps are enough (about 5 min)."""
    from filterkit.tasks import get_task

    task = get_task("pendulum")
    path = save_dataset(
        tmp_path / "pendulum.h5",
        task.sample(24, 100, seed=0),
        rate_hz=1 / task.dt,
        state_names=list(task.state_names),
        state_angles=[task.state_names[i] for i in task.angles],
    )
    protocol = ProtocolConfig(train_steps=200)
    table = compare_dataset(path, list(LEARNED_FILTERS), folds=2, protocol=protocol, particles=200)
    assert table.details["primary_score"] == "rmse"
    assert all(row.beats_references for row in table.results if not row.reference)


def _train_split(data: Path, out: Path, seed: int) -> dict:
    args = ["train", "--data", str(data), "--filter", "dekf", "--trial-window", "15"]
    args += ["--train-steps", "1", "--seed", str(seed), "--out", str(out)]
    assert main(args) == 0
    return json.loads((out / "config.json").read_text())["model"]["setup"]


def test_train_validates_on_a_seeded_shuffled_tenth_recorded_in_the_checkpoint(
    recording: Path, tmp_path: Path, capsys
) -> None:
    """Not the first tenth (a log's order follows its session): a tenth drawn with --seed,
    listed in config.json, and the normalisation comes from the other sequences only."""
    setups = {seed: _train_split(recording, tmp_path / f"s{seed}", seed) for seed in (0, 1, 2)}
    assert "on 2 sequences drawn with seed 2 (listed in config.json)" in capsys.readouterr().out
    held = {seed: setup["extra"]["validation"] for seed, setup in setups.items()}
    assert all(h["seed"] == seed and len(h["sequences"]) == 2 for seed, h in held.items())
    # 20 trials of 15 steps: two of them validate; the seeds draw different pairs.
    assert len({tuple(h["sequences"]) for h in held.values()}) == 3
    assert any(h["sequences"] != [0, 1] for h in held.values())
    again = _train_split(recording, tmp_path / "again", 1)
    assert again["extra"]["validation"] == held[1]
    trials = cut_trials(load_dataset(recording), 15)
    for setup in setups.values():
        fit = [i for i in range(20) if i not in setup["extra"]["validation"]["sequences"]]
        mean = np.concatenate([trials[i].state for i in fit]).mean(axis=0)
        state = setup["normalization"]["stats"]["state"]
        assert state["mean"] == pytest.approx(mean.tolist(), rel=1e-9)


# ----------------------------------------------------------------------------- angles


def test_an_angle_is_filtered_as_sin_cos_so_the_loss_wraps() -> None:
    """By hand: 0.1 rad either side of +-pi is 0.2 rad apart; the squared error of the pair the
    filters see is the chordal distance 2 - 2 cos(0.2), not (2 pi - 0.2)^2."""
    embedding = AngleEmbedding(3, (1,))
    states = np.array(
        [[5.0, np.pi - 0.1, 2.0], [5.0, -np.pi + 0.1, 2.0], [5.0, 5 * np.pi + 0.1, 2.0]]
    )
    embedded = embedding.embed(states)
    assert embedded.shape == (3, 4)
    assert embedded[0].tolist() == pytest.approx([5.0, np.sin(0.1), 2.0, -np.cos(0.1)])
    assert np.allclose(embedded[1], embedded[2])  # -pi + 0.1 and 5 pi + 0.1: the same angle
    squared = ((embedded[0] - embedded[1]) ** 2).sum()
    assert squared == pytest.approx(2 - 2 * np.cos(0.2), rel=1e-12)  # 0.0399, not 36.9
    # The pair keeps its unit-circle values through the normalisation (the other columns do not).
    records = [SequenceRecord(state=np.stack([states[i % 3] + [i, 0, i] for i in range(6)]))]
    dataset = Dataset(
        DatasetMetadata(rate_hz=1.0, state_names=("x", "yaw", "v"), state_angles=("yaw",)),
        records,
    )
    stats = embedding.fix_stats(NormalizationStats.compute(embedding.embed_dataset(dataset)))
    normalized = stats.normalize("state", torch.from_numpy(embedded))
    assert torch.equal(normalized[:, [1, 3]], torch.from_numpy(embedded[:, [1, 3]]))
    assert normalized[:, 0].abs().max() > 0 and not torch.equal(
        normalized[:, 0], torch.full((3,), 5.0, dtype=torch.float64)
    )
    # Back to one angle in [-pi, pi], and the variance of the pair to that of the angle.
    restored = embedding.restore(torch.from_numpy(embedded))
    assert restored[:, 1].tolist() == pytest.approx([np.pi - 0.1, -np.pi + 0.1, -np.pi + 0.1])
    at = torch.tensor([[0.0, 0.0, 0.0, 1.0], [0.0, 1.0, 0.0, 0.0]], dtype=torch.float64)
    covariance = torch.diag(torch.tensor([4.0, 0.25, 9.0, 0.16], dtype=torch.float64)).expand(
        2, 4, 4
    )
    restored_cov = embedding.restore_covariance(at, covariance)
    assert restored_cov[0].diagonal().tolist() == pytest.approx(
        [4.0, 0.25, 9.0]
    )  # at 0: d theta = d sin
    assert restored_cov[1].diagonal().tolist() == pytest.approx(
        [4.0, 0.16, 9.0]
    )  # at pi/2: = -d cos


def _pendulum_file(path: Path, *, unwrap: bool) -> Path:
    """Pendulum swings with the angle measured from the top (theta + pi), so that every swing
    through the bottom crosses +-pi; stored wrapped to [-pi, pi) or unwrapped (plus 2 pi b in
    sequence b)."""
    from filterkit.tasks import get_task

    task = get_task("pendulum")
    data = task.sample(8, 40, seed=3)
    records = []
    for b in range(data.batch_size):
        state = data.states[b].double().numpy().copy()
        wrapped = np.remainder(state[:, 0] + 2 * np.pi, 2 * np.pi) - np.pi  # theta + pi, wrapped
        state[:, 0] = np.unwrap(wrapped) + 2 * np.pi * b if unwrap else wrapped
        records.append(
            SequenceRecord(
                state=state,
                action=None if data.actions is None else data.actions[b].numpy(),
                obs={m: obs[b].numpy() for m, obs in data.observations.items()},
            )
        )
    return save_dataset(
        path,
        records,
        rate_hz=1 / task.dt,
        state_names=list(task.state_names),
        state_units=["rad", "rad/s"],
        state_angles=["angle"],
        overwrite=True,
    )


def test_an_angle_stored_wrapped_or_unwrapped_gives_the_same_training_and_scores(
    tmp_path: Path,
) -> None:
    """The filters learn from (sin, cos): the same swings stored wrapped at +-pi or unwrapped
    (with 2 pi k offsets per sequence) train the same filters and score the same, NEES included;
    the hold-start reference's wrapped angle RMSE matches numpy on the raw file."""
    wrapped = _pendulum_file(tmp_path / "wrapped.h5", unwrap=False)
    unwrapped = _pendulum_file(tmp_path / "unwrapped.h5", unwrap=True)
    protocol = ProtocolConfig(train_steps=3)
    tables = [
        compare_dataset(path, ["dekf"], folds=2, protocol=protocol, dtype=torch.float64)
        for path in (wrapped, unwrapped)
    ]
    assert tables[0].details["filtered_state"] == ["sin(angle)", "angular_velocity", "cos(angle)"]
    for a, b in zip(*(t.results for t in tables)):
        assert a.scores == pytest.approx(b.scores, rel=1e-9, abs=1e-12), a.filter
        assert a.nees == pytest.approx(b.nees, rel=1e-9, nan_ok=True)
    raw = load_dataset(wrapped)
    errors = []
    for split in tables[0].details["splits"]:
        error = np.concatenate([raw[i].state[1:, 0] - raw[i].state[0, 0] for i in split["test"]])
        error = np.remainder(error + np.pi, 2 * np.pi) - np.pi
        errors.append(np.sqrt(np.mean(error**2)))
    hold = tables[0].results[0]
    assert hold.filter == "hold-start"
    assert hold.scores["angle_rmse/angle"] == pytest.approx(np.mean(errors), rel=1e-9)
    jumps = [np.abs(np.diff(record.state[:, 0])).max() for record in raw.records]
    assert min(jumps) > np.pi  # every sequence of the file crosses +-pi


def test_too_few_ensemble_members_for_the_nll_are_refused_with_the_option_named(
    recording: Path, tmp_path: Path, capsys
) -> None:
    # 7 state columns (position and quaternion): the dEnKF's NLL needs more than 8 members.
    out = tmp_path / "few.json"
    args = ["compare", "--data", str(recording), "--filters", "dekf,denkf", "--trial-window", "30"]
    args += ["--train-steps", "2", "--ensemble-size", "8", "--json", str(out)]
    assert main(args) == 2
    message = capsys.readouterr().err
    assert "ensemble_size" in message and "more than 8 members" in message and "got 8" in message
    assert not out.exists()


def test_pretraining_steps_and_batch_size_are_honoured(recording: Path, tmp_path: Path) -> None:
    out = tmp_path / "budget.json"
    args = ["compare", "--data", str(recording), "--filters", "dekf", "--trial-window", "30"]
    args += ["--folds", "2", "--train-steps", "2", "--pretrain-steps", "5", "--batch-size", "4"]
    assert main([*args, "--json", str(out)]) == 0
    payload = _payload(out)
    assert [fold["process_model"]["steps"] for fold in payload["details"]["training_per_fold"]] == [
        5,
        5,
    ]
    assert [fold["dekf"]["steps"] for fold in payload["details"]["training_per_fold"]] == [2, 2]
    protocol = payload["training"]["protocol"]
    assert protocol["batch_size"] == 4 and protocol["pretrain_seconds"] is None


@pytest.mark.slow
def test_every_learned_filter_beats_holding_the_start_on_a_generated_soft_robot_file(
    tmp_path: Path,
) -> None:
    """The user's path on the simulated arm: an IMU-only file from the simulator (no rendering
    needed), ``compare --data`` through the CLI with every learned and latent filter; each must
    track the tip better than holding its start pose (about 15 min on a loaded 2-core machine).

    Training windows of 30 steps (``--window 30``): the latent filters filter all but their
    first N steps of a window, and on 20-step windows α-MDF without its attention mask
    (``amdf-nomask``) stayed at the hold-start's error (8.81 against 8.80 cm at 200 steps; 6.40 cm
    on 30-step windows), the effect the linear task's learning curves show (docs/results.md).
    """
    pytest.importorskip(
        "mujoco", reason="the soft-robot simulator needs mujoco (pip install mujoco)"
    )
    from filterkit.apps.softrobot import generate

    path = generate(
        40, 16, 1, tmp_path / "arm.h5", steps_per_trial=90, images=False, progress=False
    )
    out = tmp_path / "arm.json"
    filters = [*LEARNED_FILTERS, *LATENT_FILTERS]
    args = ["compare", "--data", str(path), "--filters", ",".join(filters), "--modalities", "imu"]
    args += ["--folds", "1", "--seed", "0", "--train-steps", "200", "--pretrain-steps", "200"]
    args += ["--window", "30"]
    args += ["--batch-size", "16", "--ensemble-size", "16", "--particles", "100"]
    assert main([*args, "--json", str(out)]) == 0
    rows = {row["filter"]: row["scores"] for row in _payload(out)["results"]}
    hold = rows["hold-start"]["position_error_cm"]
    tracked = {name: rows[name]["position_error_cm"] for name in filters}
    assert all(error < hold for error in tracked.values()), (hold, tracked)


def test_a_held_out_calibration_fits_the_scale_on_whole_untrained_sequences(
    tmp_path: Path,
) -> None:
    """``calibration='held-out'``: a fifth of each fold's training side stays whole, is never
    cut into training windows and is what the covariance scale is fitted on (every step of it)."""
    records = [_robot_log(60, seed=s) for s in range(10)]
    path = _save(tmp_path / "trials.h5", records)
    protocol = ProtocolConfig(train_steps=2, train_seconds=None, pretrain_seconds=None)
    table = compare_dataset(
        path, ["dekf", "amdf"], folds=2, protocol=protocol, calibration="held-out", ensemble_size=8
    )
    details = table.details
    assert details["calibration"] == "held-out"
    for split, how, records_ in zip(
        details["splits"], details["validation_per_fold"], details["training_per_fold"]
    ):
        assert len(split["val"]) == 1 and how["calibration"] == split["val"]  # round(0.2 * 5)
        assert how["sequences"] == sorted(split["fit"])
        for name in ("dekf", "amdf"):  # the latent filter's scale fitted where dEKF's is
            assert records_[name]["calibrated_on"]["windows"] == 1
            assert records_[name]["calibrated_on"]["window_steps"] == 60
            assert records_[name]["covariance_scale"] > 0
    assert "Covariance scale fitted on held-out whole sequences" in table.to_markdown()
    default = compare_dataset(path, ["dekf"], folds=2, protocol=protocol)
    assert default.details["calibration"] == "windows"
    assert all(h["calibration"] is None for h in default.details["validation_per_fold"])
    assert [len(s["val"]) for s in default.details["splits"]] == [1, 1]  # round(0.1 * 5), >= 1
    with pytest.raises(ValueError, match="calibration: expected one of"):
        compare_dataset(path, ["dekf"], folds=2, protocol=protocol, calibration="test")


def test_a_refit_calibration_carries_the_held_out_innovation_reference(tmp_path: Path) -> None:
    """``match_innovations`` under 'refit': each scored filter gets its held-out twin's scale and
    reference NIS (recorded per fold); under 'windows' a reference is fitted on the validation
    windows; the estimates are those of the unmatched run, bitwise; a learned likelihood (DPF)
    keeps the scale alone."""
    records = [_robot_log(60, seed=s) for s in range(10)]
    path = _save(tmp_path / "trials.h5", records)
    budget = dict(train_steps=3, train_seconds=None, pretrain_seconds=None)
    runs = {
        (how, match): compare_dataset(
            path,
            ["dekf", "dpf"],
            folds=2,
            protocol=ProtocolConfig(**budget, match_innovations=match),
            calibration=how,
            particles=50,
        )
        for how, match in (("windows", False), ("windows", True), ("refit", True))
    }
    footnote = runs["windows", True].to_markdown().rsplit("Covariances matched", 1)
    assert len(footnote) == 2 and " dekf " in footnote[1] and "dpf" not in footnote[1]
    assert "Covariances matched" not in runs["windows", False].to_markdown()
    runs = {key: table.details for key, table in runs.items()}
    plain, windows, refit = runs["windows", False], runs["windows", True], runs["refit", True]
    assert windows["scores_per_fold"] == plain["scores_per_fold"] == refit["scores_per_fold"]
    assert windows["nees_per_fold"]["dpf"] == plain["nees_per_fold"]["dpf"]
    assert windows["nees_per_fold"]["dekf"] != plain["nees_per_fold"]["dekf"]
    for fold in range(2):
        assert windows["training_per_fold"][fold]["dekf"]["innovation_reference"] > 0
        assert windows["training_per_fold"][fold]["dpf"]["innovation_reference"] is None
        given = refit["calibration_runs"][fold]["innovation_references"]
        assert given["dekf"] > 0 and given["dpf"] is None
        assert refit["training_per_fold"][fold]["dekf"]["innovation_reference"] == given["dekf"]
        assert refit["training_per_fold"][fold]["dpf"]["innovation_reference"] is None


def test_a_refit_calibration_keeps_the_windows_estimates_with_the_held_out_scale(
    tmp_path: Path,
) -> None:
    """``calibration='refit'``: the rows are the 'windows' run's estimates exactly, each learned
    and latent filter's covariance scaled by what the 'held-out' run of the same fold fitted (so
    its NEES is the windows run's times the ratio of the two scales, fold by fold)."""
    records = [_robot_log(60, seed=s) for s in range(10)]
    path = _save(tmp_path / "trials.h5", records)
    protocol = ProtocolConfig(train_steps=3, train_seconds=None, pretrain_seconds=None)
    filters = ["dekf", "dpf", "amdf"]
    runs = {
        how: compare_dataset(
            path,
            filters,
            folds=2,
            protocol=protocol,
            calibration=how,
            particles=50,
            ensemble_size=8,
            # An untrained latent ensemble is nearly degenerate: its NEES in float32 is
            # rounding, not the ratio of the scales.
            dtype=torch.float64,
        ).details
        for how in ("windows", "held-out", "refit")
    }
    windows, held_out, refit = runs["windows"], runs["held-out"], runs["refit"]
    assert refit["calibration"] == "refit" and "calibration_runs" not in windows
    assert refit["scores_per_fold"] == windows["scores_per_fold"]
    assert refit["splits"] == windows["splits"]
    assert refit["validation_per_fold"] == windows["validation_per_fold"]
    for fold, scale_run in enumerate(refit["calibration_runs"]):
        assert scale_run["validation"] == held_out["validation_per_fold"][fold]
        assert scale_run["scores"] == {n: held_out["scores_per_fold"][n][fold] for n in filters}
        for name in filters:
            given = refit["training_per_fold"][fold][name]
            fitted = held_out["training_per_fold"][fold][name]["covariance_scale"]
            assert given["covariance_scale"] == scale_run["scales"][name] == fitted
            assert given["calibrated_on"] == {"given": True}
            own = windows["training_per_fold"][fold][name]["covariance_scale"]
            assert refit["nees_per_fold"][name][fold] == pytest.approx(
                windows["nees_per_fold"][name][fold] * own / fitted, rel=1e-5
            )
