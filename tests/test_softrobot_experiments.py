"""The soft-robot experiments: the scores on hand-made poses, the folds, a tiny end-to-end run,
atomic outputs and clear errors. A tiny dataset (6 trials x 12 frames, 16x16) and budgets of two
optimiser steps keep every test to a few seconds; the numbers are not meant to be good."""

from __future__ import annotations

import importlib.util
import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

if importlib.util.find_spec("mujoco") is None:
    pytest.skip("mujoco is not installed (pip install mujoco==3.14.0)", allow_module_level=True)

from filterkit.apps.softrobot import gl_backend_info, rendering_available  # noqa: E402  (picks MUJOCO_GL first)
from filterkit.apps.softrobot.experiments import (  # noqa: E402
    EXPERIMENTS,
    SECTIONS,
    SUBSETS,
    ExperimentConfig,
    ExperimentSession,
    end_effector_error_cm,
    orientation_error_deg,
    pose_scores,
    run_experiment,
    score_on_fold,
)
from filterkit.data import SequenceRecord, load_dataset, save_dataset  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
import softrobot_experiments as script  # noqa: E402

needs_rendering = pytest.mark.skipif(
    not rendering_available(),
    reason=f"no offscreen OpenGL for MuJoCo: {gl_backend_info().describe()}",
)
TINY = dict(
    trials=6,
    size=16,
    steps_per_trial=12,
    folds=2,
    pretrain_steps=2,
    learned_steps=2,
    latent_imu_steps=2,
    latent_steps=2,
    timing_steps=4,
    timing_seconds=0.5,
    blends=(0.0, 1.0),
)
TINY_FLAGS = [
    "--trials",
    "6",
    "--size",
    "16",
    "--steps",
    "12",
    "--folds",
    "2",
    "--pretrain-steps",
    "2",
    "--learned-steps",
    "2",
    "--latent-imu-steps",
    "2",
    "--latent-steps",
    "2",
    "--quiet",
]


def pose(position=(0.0, 0.0, 0.0), quaternion=(0.0, 0.0, 0.0, 1.0)) -> torch.Tensor:
    return torch.tensor([*position, *quaternion], dtype=torch.float64)


# ----------------------------------------------------------------------------- the scores


def test_end_effector_error_is_the_euclidean_distance_in_cm():
    estimate = torch.stack([pose((0.03, 0.04, 0.0)), pose((0.0, 0.0, -0.01))])
    truth = torch.stack([pose(), pose()])
    assert end_effector_error_cm(estimate, truth).tolist() == pytest.approx([5.0, 1.0])


def test_orientation_error_is_the_geodesic_angle_in_degrees():
    half = math.sqrt(0.5)
    about_z_90 = pose(quaternion=(0.0, 0.0, half, half))
    about_x_180 = pose(quaternion=(1.0, 0.0, 0.0, 0.0))
    identity = pose()
    estimate = torch.stack([identity, about_z_90, about_x_180, -about_z_90, 3.0 * about_z_90])
    truth = torch.stack([identity, identity, identity, about_z_90, about_z_90])
    # same; 90 deg; 180 deg; the sign of a quaternion does not matter; nor does its length
    assert orientation_error_deg(estimate, truth).tolist() == pytest.approx(
        [0.0, 90.0, 180.0, 0.0, 0.0], abs=1e-6
    )


def test_pose_scores_average_over_sequences_and_steps():
    truth = torch.zeros(2, 3, 7, dtype=torch.float64)
    truth[..., 6] = 1.0
    estimate = truth.clone()
    estimate[0, :, 0] = 0.02  # 2 cm off in one of two sequences: mean 1 cm
    scores = pose_scores(estimate, truth)
    assert scores == pytest.approx({"ee_mae_cm": 1.0, "orientation_deg": 0.0}, abs=1e-6)


def test_scores_name_the_bad_argument():
    with pytest.raises(ValueError, match="estimate: expected poses"):
        end_effector_error_cm(torch.zeros(3, 6), torch.zeros(3, 7))
    with pytest.raises(ValueError, match="estimate: expected the shape of truth"):
        orientation_error_deg(torch.zeros(2, 7), torch.zeros(3, 7))


# ----------------------------------------------------------------------------- options


@pytest.mark.parametrize(
    ("changes", "argument"),
    [
        ({"folds": 1}, "folds"),
        ({"trials": 3}, "trials"),
        ({"learned_seconds": -1.0}, "learned_seconds"),
        ({"learned_steps": 0}, "learned_steps"),
        ({"latent_steps": 2.5}, "latent_steps"),
        ({"initial_error_std": -0.1}, "initial_error_std"),
        ({"modalities": "imu"}, "modalities"),
        ({"data": 3}, "data"),
        ({"blends": (0.5, 1.0)}, "blends"),
        ({"blends": (0.0, 2.0)}, "blends"),
        ({"image_encoder": "vgg"}, "image_encoder"),
        ({"steps_per_trial": 4}, "steps_per_trial"),
        ({"match_innovations": "yes"}, "match_innovations"),
    ],
)
def test_bad_options_name_the_argument(changes, argument):
    with pytest.raises(ValueError, match=f"^{argument}: expected"):
        ExperimentConfig(**changes)


def test_paper_preset_and_json_round_trip():
    paper = ExperimentConfig.paper()
    assert (paper.folds, paper.size, paper.image_encoder) == (10, 224, "resnet18")
    assert ExperimentConfig(**ExperimentConfig().to_dict()) == ExperimentConfig()


def test_script_rejects_bad_flags(capsys):
    assert script.main(["table1-imu", "--folds", "1"]) == 2
    assert "folds: expected" in capsys.readouterr().err
    assert script.main(["table1-imu", "--blends", "0,x"]) == 2
    assert "--blends: expected" in capsys.readouterr().err


# ----------------------------------------------------------------------------- tiny runs


@pytest.fixture(scope="module")
def cache(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("softrobot-cache")


@pytest.fixture(scope="module")
def session(cache) -> ExperimentSession:
    if not rendering_available():
        pytest.skip(f"no offscreen OpenGL for MuJoCo: {gl_backend_info().describe()}")
    return ExperimentSession(ExperimentConfig(**TINY), cache_dir=cache, progress=False)


@needs_rendering
def test_folds_split_by_trial_disjoint_and_covering(session):
    trials = set(range(len(session.dataset)))
    tests = []
    for fold in session.folds:
        parts = [set(fold.fit), set(fold.val), set(fold.test)]
        assert all(parts) and sum(map(len, parts)) == len(trials) and set().union(*parts) == trials
        tests.append(set(fold.test))
    assert set().union(*tests) == trials and sum(map(len, tests)) == len(trials)
    normalized = session.sequences(0, "fit")
    assert normalized.states.mean().abs() < 1.0 and normalized.observations["rgb"].abs().max() < 50


@needs_rendering
def test_session_errors_name_the_argument(session):
    with pytest.raises(ValueError, match="^name: expected one of"):
        run_experiment("table3", session)
    with pytest.raises(ValueError, match="^timer: "):
        run_experiment("wallclock", session)
    with pytest.raises(ValueError, match="^group: expected one of"):
        session.models("everything", 0)
    with pytest.raises(ValueError, match="^part: expected"):
        session.sequences(0, "train")


def _finite_rows(rows, scores=("ee_mae_cm", "orientation_deg")):
    for row in rows:
        for key in (*scores, *(f"{score}_se" for score in scores)):
            assert math.isfinite(row[key]) and row[key] >= 0, (row, key)
        assert len(row["per_fold"]) == 2


@pytest.fixture(scope="module")
def table(session) -> dict:
    return run_experiment("table1-all", session)


@needs_rendering
def test_table1_all_trains_every_all_modality_model_once_per_fold(session, table):
    assert [row["filter"] for row in table["rows"]] == [
        "feature-fusion",
        "unimodal-fusion",
        "crossmodal-fusion",
        "amdf",
    ]
    _finite_rows(table["rows"])
    assert set(session.training_seconds) == {"all-latent/fold0", "all-latent/fold1"}
    runs = session.training_runs
    assert len(runs) == 10 and all(run["steps"] > 0 for run in runs.values())


@needs_rendering
def test_latent_experiments_share_the_trained_models(session, table):
    seconds = dict(session.training_seconds)
    subsets = run_experiment("table2-subsets", session)
    assert [tuple(row["modalities"]) for row in subsets["rows"]] == list(SUBSETS) and len(
        SUBSETS
    ) == 7
    _finite_rows(subsets["rows"])
    full = next(row for row in subsets["rows"] if len(row["modalities"]) == 3)
    amdf = next(row for row in table["rows"] if row["filter"] == "amdf")
    assert full["ee_mae_cm"] == pytest.approx(
        amdf["ee_mae_cm"]
    )  # same model, same seeds: repeatable
    ablation = run_experiment("mask-ablation", session)
    assert [row["filter"] for row in ablation["rows"]] == ["amdf", "amdf-nomask"]
    assert session.training_seconds == seconds  # nothing was trained again
    assert set(ablation) >= {
        "experiment",
        "seed",
        "config",
        "folds",
        "training_seconds",
        "dataset",
        "rows",
    }


@needs_rendering
def test_references_hold_the_start_pose_and_the_mean_pose(session):
    rows = {row["filter"]: row for row in run_experiment("references", session)["rows"]}
    assert set(rows) == {"hold the start pose", "mean training pose"}
    _finite_rows(rows.values())
    assert rows["hold the start pose"]["ee_mae_cm"] > 0


@needs_rendering
def test_wallclock_times_every_filter_against_the_dekf(session):
    seen = {}

    def timer(calls, steps):
        seen.update(calls=sorted(calls), steps=steps)
        return {
            name: {"best_s": 0.001 * (i + 1), "median_s": 0.002 * (i + 1), "runs_s": [0.0]}
            for i, name in enumerate(calls)
        }

    result = run_experiment("wallclock", session, timer=timer)
    assert seen["steps"] == 4 and "dekf (imu)" in seen["calls"] and "amdf (all)" in seen["calls"]
    assert len(seen["calls"]) == 10
    dekf = next(row for row in result["rows"] if row["filter"] == "dekf (imu)")
    assert dekf["vs_dekf_best"] == 1.0
    real = script.interleaved(
        {"x": lambda: type("R", (), {"step_time_s": 0.0})()},
        1,
        max_rounds=2,
        min_rounds=1,
        budget_s=1,
    )
    assert real["x"]["best_s"] >= 0


@needs_rendering
def test_script_writes_json_and_its_section(cache, tmp_path):
    docs = tmp_path / "docs" / "results.md"
    results = tmp_path / "results"
    flags = [
        *TINY_FLAGS,
        "--cache-dir",
        str(cache),
        "--results-dir",
        str(results),
        "--docs",
        str(docs),
    ]
    assert script.main(["mask-ablation", *flags]) == 0
    payload = json.loads((results / "softrobot_mask_ablation.json").read_text())
    assert payload["experiment"] == "mask-ablation" and payload["seed"] == 0
    assert len(payload["folds"]) == 2 and payload["config"]["latent_steps"] == 2
    assert set(payload["training_seconds"]) == {"all-latent/fold0", "all-latent/fold1"}
    _finite_rows(payload["rows"])
    text = docs.read_text()
    assert f"<!-- BEGIN {SECTIONS['mask-ablation']} -->" in text and "α-MDF without M~" in text
    assert sorted(p.name for p in results.iterdir()) == ["softrobot_mask_ablation.json"]
    docs.write_text("# Results\n")
    assert (
        script.main(["all", "--docs-only", "--results-dir", str(results), "--docs", str(docs)]) == 0
    )
    assert (
        f"<!-- BEGIN {SECTIONS['mask-ablation']} -->" in docs.read_text()
    )  # re-rendered from the JSON
    assert SECTIONS["table1-imu"] not in docs.read_text()  # no JSON, no section


@needs_rendering
def test_a_failure_leaves_nothing_half_written(cache, tmp_path, monkeypatch):
    docs = tmp_path / "results.md"
    docs.write_text("# Results\n")
    results = tmp_path / "results"

    def broken(name, session, *, timer=None):
        return {
            "experiment": name,
            "rows": [],
            "not json": object(),
        }  # fails while the JSON is written

    monkeypatch.setattr(script, "run_experiment", broken)
    flags = [
        *TINY_FLAGS,
        "--cache-dir",
        str(cache),
        "--results-dir",
        str(results),
        "--docs",
        str(docs),
    ]
    with pytest.raises(TypeError):
        script.main(["table1-all", *flags])
    assert list(results.iterdir()) == []  # no JSON, no temporary file beside it
    assert docs.read_text() == "# Results\n"  # the page is untouched
    assert sorted(p.name for p in tmp_path.iterdir()) == ["results", "results.md"]


def test_every_experiment_has_a_section():
    assert set(SECTIONS) == set(EXPERIMENTS)


# ----------------------------------------------------------------------------- a dataset file


STEPS_ONLY = dict(folds=2, pretrain_steps=2, learned_steps=2, latent_imu_steps=2, latent_steps=2)


@pytest.fixture(scope="module")
def imu_file(tmp_path_factory) -> Path:
    """A generated arm with the IMU alone (no rendering needed): 8 trials x 12 frames."""
    from filterkit.apps.softrobot import generate

    folder = tmp_path_factory.mktemp("imu-file")
    return generate(
        8, 16, 4, folder / "arm_imu.h5", steps_per_trial=12, images=False, progress=False
    )


def test_the_harness_runs_on_a_file_with_the_modalities_it_holds(imu_file, tmp_path):
    session = ExperimentSession(ExperimentConfig(data=str(imu_file), **STEPS_ONLY), progress=False)
    assert session.modalities == ("imu",) and session.raw.observations.keys() == {"imu"}
    table = run_experiment("table1-imu", session)
    assert [row["filter"] for row in table["rows"]] == ["dekf", "dpf", "dpf-m-lrn", "denkf", "amdf"]
    _finite_rows(table["rows"])
    # Every training run's optimiser steps and seconds, the pre-training included.
    runs = table["training_runs"]
    names = ["process_model", "dekf", "dpf", "dpf-m-lrn", "denkf"]
    expected = {f"imu-learned/fold{k}/{n}" for k in (0, 1) for n in names}
    expected |= {f"imu-latent/fold{k}/amdf" for k in (0, 1)}
    assert set(runs) == expected
    assert all(run["steps"] == 2 and run["seconds"] > 0 for run in runs.values())
    # The report names the file and its attributes, not the simulated arm.
    source = table["source"]
    assert source["kind"] == "file" and source["path"] == str(imu_file)
    assert source["modalities"] == {"imu": [30]} and source["rate_hz"] == 30.0
    text = script.markdown("table1-imu", table, command="cmd")
    assert f"Dataset file `{imu_file}`: 8 trials x 12 steps at 30 Hz, modalities imu [30]" in text
    assert "Simulated soft arm" not in text and "images" not in text
    assert "2 shared process-model pre-training + 2 each" in text
    # The harness scores the generated arm's pose as the file declares it: the same EE error by hand.
    references = {row["filter"]: row for row in run_experiment("references", session)["rows"]}
    errors = []
    for fold in session.folds:
        tested = [session.dataset[i].state for i in fold.test]
        held = [np.linalg.norm(s[3:, :3] - s[2, :3], axis=1) for s in tested]
        errors.append(100 * np.concatenate(held).mean())
    assert references["hold the start pose"]["ee_mae_cm"] == pytest.approx(
        np.mean(errors), rel=1e-5
    )
    with pytest.raises(ValueError, match="^concept-drift: expected the simulated arm"):
        run_experiment("concept-drift", session)
    with pytest.raises(ValueError, match=r"^modalities: expected names among \['imu'\]"):
        ExperimentSession(
            ExperimentConfig(data=str(imu_file), modalities=("rgb",), **STEPS_ONLY),
            progress=False,
        )


def test_a_seeded_step_budget_repeats_the_harness_bitwise(imu_file):
    """Two sessions with the same seed and step budgets train and score every IMU model of a
    fold identically (pre-training, particles and stochastic layers included)."""
    runs = []
    for _ in range(2):
        session = ExperimentSession(
            ExperimentConfig(data=str(imu_file), **STEPS_ONLY), progress=False
        )
        models = {**session.models("imu-learned", 1), **session.models("imu-latent", 1)}
        runs.append(
            {name: score_on_fold(session, m, 1, modalities=("imu",)) for name, m in models.items()}
        )
    assert runs[0] == runs[1] and len(runs[0]) == 5


def test_every_imu_model_is_scored_with_its_nees_in_its_own_state_space(imu_file):
    """score_on_fold adds the mean NEES and the collapsed steps of each filter's covariances on
    the scored steps (N..), against the normalised true states the covariances describe; the
    means it reads there are exactly the estimate the errors are scored on."""
    from filterkit.apps.softrobot.experiments import run_filter
    from filterkit.apps.softrobot.experiments.session import only_modalities
    from filterkit.metrics import nees

    session = ExperimentSession(ExperimentConfig(data=str(imu_file), **STEPS_ONLY), progress=False)
    models = {**session.models("imu-learned", 1), **session.models("imu-latent", 1)}
    window = session.latent_window
    data = only_modalities(session.sequences(1, "test"), ("imu",))
    truth = data.states[:, window:]
    for name, model in models.items():
        scores = score_on_fold(session, model, 1, modalities=("imu",))
        estimate, result = run_filter(model, data, window=window, seed=session.config.seed + 1)
        steps = truth.shape[1]
        assert torch.equal(result.means[:, -steps:], estimate), name
        values = nees(truth, estimate, result.covariances[:, -steps:])
        assert scores["nees"] == pytest.approx(float(values.mean()), rel=1e-9), name
        assert 0 <= scores["nees_collapsed"] <= values.numel() and scores["nees"] > 0


def test_the_harness_matches_the_learned_filters_covariances_when_asked(imu_file):
    """``match_innovations`` (``--match-innovations``): the protocol carries it, the Kalman-form
    filters get a reference and the particle filters none; the estimates are those of the
    unmatched harness, bitwise."""
    runs = {}
    for match in (False, True):
        session = ExperimentSession(
            ExperimentConfig(data=str(imu_file), match_innovations=match, **STEPS_ONLY),
            progress=False,
        )
        assert session.protocol(1, steps=2, seconds=None).match_innovations is match
        models = session.models("imu-learned", 1)
        runs[match] = {
            name: score_on_fold(session, model, 1, modalities=("imu",))
            for name, model in models.items()
        }
        references = {name: float(m.innovation_reference) for name, m in models.items()}
        if match:
            assert references["dekf"] > 0 and references["denkf"] > 0
            assert references["dpf"] == references["dpf-m-lrn"] == 0.0
    for name, scores in runs[True].items():
        for key, value in scores.items():
            if "nees" not in key:
                assert value == runs[False][name][key], (name, key)
    args = script.build_parser().parse_args(["table1-imu", "--match-innovations"])
    assert script.config_from(args).match_innovations is True


def _yaw_file(path: Path) -> Path:
    """A planar robot: position x (m), yaw (rad, wrapped, crossing +-pi), v; an 'imu' of 3 values."""
    rng = np.random.default_rng(0)
    records = []
    for _ in range(6):
        t = np.arange(15) / 10.0
        yaw = np.remainder(rng.uniform(-np.pi, np.pi) + 1.5 * t + np.pi, 2 * np.pi) - np.pi
        x = np.cumsum(np.cos(yaw)) * 0.1
        v = rng.normal(size=15)
        imu = np.stack([np.sin(yaw), np.cos(yaw), v], axis=1) + 0.05 * rng.normal(size=(15, 3))
        records.append(
            SequenceRecord(state=np.stack([x, yaw, v], axis=1), obs={"imu": imu.astype(np.float32)})
        )
    return save_dataset(
        path,
        records,
        rate_hz=10.0,
        state_names=["x", "yaw", "v"],
        state_units=["m", "rad", "m/s"],
        state_position=["x"],
        state_angles=["yaw"],
    )


def test_a_file_with_a_declared_angle_is_scored_by_its_layout(tmp_path):
    """No quaternion, no rgb or depth: the harness filters (sin yaw, cos yaw) and scores a wrapped
    yaw RMSE and the RMSE of the other column, checked by hand for the start held."""
    path = _yaw_file(tmp_path / "yaw.h5")
    session = ExperimentSession(ExperimentConfig(data=str(path), **STEPS_ONLY), progress=False)
    assert session.dataset.metadata.state_names == ("x", "sin(yaw)", "v", "cos(yaw)")
    rows = {row["filter"]: row for row in run_experiment("references", session)["rows"]}
    raw = load_dataset(path)
    yaw, other = [], []
    for fold in session.folds:
        error = np.concatenate([raw[i].state[3:] - raw[i].state[2] for i in fold.test])
        wrapped = np.remainder(error[:, 1] + np.pi, 2 * np.pi) - np.pi
        yaw.append(np.sqrt(np.mean(wrapped**2)))
        other.append(np.sqrt(np.mean(np.stack([wrapped, error[:, 2]]) ** 2)))
    held = rows["hold the start pose"]
    assert list(held)[1:5] == ["ee_mae_cm", "ee_mae_cm_se", "angle_rmse/yaw", "angle_rmse/yaw_se"]
    assert held["angle_rmse/yaw"] == pytest.approx(np.mean(yaw), rel=1e-5)
    assert held["rmse"] == pytest.approx(np.mean(other), rel=1e-5)
    table = run_experiment("table1-all", session)  # every latent model on the file's modalities
    _finite_rows(table["rows"], ("ee_mae_cm", "angle_rmse/yaw", "rmse"))
    text = script.markdown("table1-all", table, command="cmd")
    assert "RMSE yaw (rad, wrapped)" in text and "angles yaw (filtered as sin, cos)" in text


def test_script_takes_a_data_file(imu_file, tmp_path):
    results, docs = tmp_path / "results", tmp_path / "results.md"
    flags = ["--data", str(imu_file), "--folds", "2", "--quiet", "--results-dir", str(results)]
    flags += ["--docs", str(docs), "--pretrain-steps", "2", "--learned-steps", "2"]
    flags += ["--latent-imu-steps", "2"]
    assert script.main(["table1-imu", *flags]) == 0
    payload = json.loads((results / "softrobot_table1_imu.json").read_text())
    assert payload["config"]["data"] == str(imu_file) and payload["source"]["kind"] == "file"
    assert f"Dataset file `{imu_file}`" in docs.read_text()
    assert script.main(["table1-imu", *flags, "--modalities", "depth"]) == 2


def test_the_table1_data_benchmark_renders_its_saved_result(tmp_path):
    """The saved run of benchmarks/softrobot_table1_data.py: its section re-renders from the JSON,
    and every 'agree' is the stated rule applied to the recorded numbers."""
    import softrobot_table1_data as bench

    saved = ROOT / "benchmarks" / "results" / "softrobot_table1_data.json"
    payload = json.loads(saved.read_text())
    assert payload["same_folds"]
    for row in payload["rows"]:
        for score in ("ee", "orientation"):
            r = row[score]
            assert r["agree"] == (
                abs(r["compare"] - r["harness"]) <= r["compare_se"] + r["harness_se"]
            )
        steps = {run["steps"] for path in ("compare", "harness") for run in row["training"][path]}
        assert steps == {payload["settings"]["train_steps"]}
    docs = tmp_path / "results.md"
    args = ["--docs-only", "--results-dir", str(saved.parent), "--docs", str(docs)]
    assert bench.main(args) == 0
    text = docs.read_text()
    assert f"<!-- BEGIN {bench.SECTION} -->" in text and "| dEKF |" in text
    assert bench.main(["--folds", "1"]) == 2 and bench.main(["--train-steps", "0"]) == 2


@pytest.mark.parametrize(
    ("lengths", "message"),
    [
        ([12, 12, 12, 10], r"^data: expected trials of equal length in .* got lengths \[10, 12\]"),
        ([6, 6, 6, 6], r"^data: expected trials of at least 8 steps .* got 6"),
        ([12, 12, 12], r"^data: expected at least 2 \* folds = 4 trials in .* got 3"),
    ],
)
def test_a_file_the_harness_cannot_use_is_refused_by_name(tmp_path, lengths, message):
    records = [
        SequenceRecord(state=np.zeros((n, 2)), obs={"imu": np.zeros((n, 3))}) for n in lengths
    ]
    path = save_dataset(tmp_path / "bad.h5", records, rate_hz=10.0, state_names=["a", "b"])
    with pytest.raises(ValueError, match=message):
        ExperimentSession(ExperimentConfig(data=str(path), **STEPS_ONLY), progress=False)


def test_a_long_recording_of_any_length_is_cut_into_trials_for_the_harness(imu_file, tmp_path):
    """Two recordings of 50 and 37 steps (unequal, too long for one trial each) cut into trials
    of 12 steps, stride 10: the full-length trials are kept, every left-out step is counted in
    the report, and the harness trains and scores on them."""
    generated = load_dataset(imu_file)
    long = [
        SequenceRecord(
            state=np.concatenate([r.state for r in generated.records[i : i + 4]])[:n],
            action=np.concatenate([r.action for r in generated.records[i : i + 4]])[:n],
            obs={"imu": np.concatenate([r.obs["imu"] for r in generated.records[i : i + 4]])[:n]},
        )
        for i, n in ((0, 48), (4, 37))
    ]
    meta = generated.metadata
    path = save_dataset(
        tmp_path / "long.h5",
        long,
        rate_hz=meta.rate_hz,
        state_names=list(meta.state_names),
        state_units=list(meta.state_units),
        state_position=list(meta.state_position),
        state_quaternion=list(meta.state_quaternion),
        state_quaternion_order=meta.state_quaternion_order,
    )
    with pytest.raises(ValueError, match="equal length .*trial_window"):
        ExperimentSession(ExperimentConfig(data=str(path), **STEPS_ONLY), progress=False)
    config = ExperimentConfig(data=str(path), trial_window=12, trial_stride=10, **STEPS_ONLY)
    session = ExperimentSession(config, progress=False)
    # 48 steps: trials at 0, 10, 20, 30 (the one at 40 would be 8 steps); 37: at 0, 10, 20.
    assert len(session.dataset) == 7 and session.raw.steps == 12
    assert session.left_out_steps == (48 - 42) + (37 - 32)
    torch.testing.assert_close(
        session.raw.states[5, :, :3], torch.as_tensor(long[1].state[10:22, :3], dtype=torch.float32)
    )
    table = run_experiment("table1-imu", session)
    _finite_rows(table["rows"])
    text = script.markdown("table1-imu", table, command="cmd")
    assert (
        "cut into trials of 12 steps, stride 10; 11 recorded steps in shorter tails left out"
        in text
    )
    for bad, match in (
        (dict(trial_window=5), "trial_window: expected at least 8"),
        (dict(trial_stride=3), "trial_stride: expected it with a trial_window"),
        (dict(trial_window=0), "trial_window"),
    ):
        with pytest.raises(ValueError, match=match):
            ExperimentConfig(data=str(path), **bad, **STEPS_ONLY)
    with pytest.raises(ValueError, match="trial_window: expected it with a data file"):
        ExperimentConfig(trial_window=12, **STEPS_ONLY)


def test_results_name_the_cache_relative_to_home(tmp_path):
    from pathlib import Path

    from filterkit.apps.softrobot.experiments.session import home_relative

    assert home_relative(Path.home() / ".cache" / "x.h5") == "~/.cache/x.h5"
    outside = Path("/nonexistent-root-folder/arm.h5")
    assert home_relative(outside) == str(outside)
