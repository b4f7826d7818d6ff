"""The soft-robot experiments: the scores on hand-made poses, the folds, a tiny end-to-end run,
atomic outputs and clear errors. A tiny dataset (6 trials x 12 frames, 16x16) and sub-second
training budgets keep every test to a few seconds; the numbers are not meant to be good."""

from __future__ import annotations

import importlib.util
import json
import math
import sys
from pathlib import Path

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
)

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
    pretrain_seconds=0.2,
    learned_seconds=0.2,
    latent_imu_seconds=0.2,
    latent_seconds=0.2,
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
    "--pretrain-seconds",
    "0.2",
    "--learned-seconds",
    "0.2",
    "--latent-imu-seconds",
    "0.2",
    "--latent-seconds",
    "0.2",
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
        ({"blends": (0.5, 1.0)}, "blends"),
        ({"blends": (0.0, 2.0)}, "blends"),
        ({"image_encoder": "vgg"}, "image_encoder"),
        ({"steps_per_trial": 4}, "steps_per_trial"),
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


def _finite_rows(rows):
    for row in rows:
        for key in ("ee_mae_cm", "ee_mae_cm_se", "orientation_deg", "orientation_deg_se"):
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
    assert len(payload["folds"]) == 2 and payload["config"]["latent_seconds"] == 0.2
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
