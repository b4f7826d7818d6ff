"""The command line: demo, compare (classical, learned, folds, datasets), train, and its errors."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from filterkit.cli import main
from filterkit.data import save_dataset
from filterkit.tasks import get_task


def test_demo_prints_a_table_and_writes_plot_and_json(tmp_path: Path, capsys) -> None:
    plot, table = tmp_path / "demo.png", tmp_path / "demo.json"
    assert (
        main(
            [
                "demo",
                "--classical",
                "--batch",
                "2",
                "--steps",
                "15",
                "--particles",
                "200",
                "--plot",
                str(plot),
                "--json",
                str(table),
            ]
        )
        == 0
    )
    out = capsys.readouterr().out
    assert "| ekf |" in out and "| filterpy-ukf |" in out
    assert plot.stat().st_size > 1000
    payload = json.loads(table.read_text())
    assert payload["task"] == "pendulum" and {r["filter"] for r in payload["results"]} >= {
        "ekf",
        "ukf",
        "pf",
    }


def test_demo_shows_the_gain_swap_over_one_wrong_model(tmp_path: Path, capsys) -> None:
    plot, table = tmp_path / "demo.png", tmp_path / "demo.json"
    args = ["demo", "--batch", "2", "--steps", "12", "--particles", "100", "--train-steps", "2"]
    args += ["--train-sequences", "8", "--plot", str(plot), "--json", str(table)]
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "| filterpy-ukf |" in out  # the classical table first
    assert "| ekf | true (l = 1.0 m) |" in out and "| ekf-wrong | wrong (l = 1.2 m) |" in out
    for name in ("dekf", "denkf", "dattn", "kalmannet"):
        assert f"| {name} | wrong (l = 1.2 m) |" in out
    payload = json.loads(table.read_text())
    swap = payload["swap"]
    assert [r["filter"] for r in swap["results"]] == [
        "ekf",
        "ekf-wrong",
        "dekf",
        "denkf",
        "dattn",
        "kalmannet",
    ]
    assert swap["process_models"]["kalmannet"] == "wrong (l = 1.2 m)"
    runs = swap["training"]["per_fold"][0]
    assert all(runs[name]["steps"] == 2 for name in ("dekf", "denkf", "dattn", "kalmannet"))
    assert "process_model" not in runs  # the shared wrong model is not pre-trained
    assert payload["results"][0]["filter"] == "ekf" and plot.stat().st_size > 1000


def test_compare_json_has_the_documented_fields(tmp_path: Path) -> None:
    out = tmp_path / "c.json"
    assert (
        main(
            [
                "compare",
                "--task",
                "linear",
                "--filters",
                "kf,filterpy-kf",
                "--batch",
                "3",
                "--steps",
                "20",
                "--json",
                str(out),
            ]
        )
        == 0
    )
    payload = json.loads(out.read_text())
    rows = {r["filter"]: r for r in payload["results"]}
    assert set(rows) == {"kf", "filterpy-kf"}
    for row in rows.values():
        assert {"rmse", "nees", "step_ms"} <= set(row)
    assert rows["kf"]["rmse"] == pytest.approx(rows["filterpy-kf"]["rmse"], rel=1e-9)


def test_compare_with_folds_reports_standard_errors(tmp_path: Path) -> None:
    out = tmp_path / "f.json"
    assert (
        main(
            [
                "compare",
                "--task",
                "cv",
                "--filters",
                "kf,ukf",
                "--batch",
                "2",
                "--steps",
                "10",
                "--folds",
                "3",
                "--json",
                str(out),
            ]
        )
        == 0
    )
    payload = json.loads(out.read_text())
    assert payload["folds"] == 3
    assert all(r["rmse_se"] is not None and r["rmse_se"] >= 0 for r in payload["results"])


def test_compare_trains_learned_filters(tmp_path: Path) -> None:
    out = tmp_path / "l.json"
    args = [
        "compare",
        "--task",
        "linear",
        "--filters",
        "kf,dekf",
        "--batch",
        "2",
        "--steps",
        "10",
        "--train-seconds",
        "2",
        "--pretrain-seconds",
        "1",
        "--train-sequences",
        "8",
        "--json",
        str(out),
    ]
    assert main(args) == 0
    payload = json.loads(out.read_text())
    assert payload["training"]["protocol"]["protocol"] == "frozen-process"
    assert [r["filter"] for r in payload["results"]] == ["kf", "dekf"]


def test_train_writes_a_checkpoint_and_leaves_no_staging(tmp_path: Path) -> None:
    target = tmp_path / "models" / "dekf"
    args = [
        "train",
        "--task",
        "linear",
        "--filter",
        "dekf",
        "--train-seconds",
        "2",
        "--pretrain-seconds",
        "1",
        "--train-sequences",
        "8",
        "--steps",
        "20",
        "--out",
        str(target),
    ]
    assert main(args) == 0
    assert sorted(p.name for p in target.iterdir()) == [
        "checkpoint.pt",
        "config.json",
        "history.json",
    ]
    config = json.loads((target / "config.json").read_text())
    assert config["model"]["name"] == "dekf"
    assert len(config["data_fingerprint"]) == 64 and config["seed"] == 0
    assert sorted(p.name for p in target.parent.iterdir()) == ["dekf"]


def test_train_accepts_every_filter_compare_trains(tmp_path: Path) -> None:
    from filterkit.amdf import LATENT_FILTERS
    from filterkit.cli import TRAINABLE_FILTERS, build_parser
    from filterkit.comparison import DATASET_FILTERS

    assert set(TRAINABLE_FILTERS) == set(DATASET_FILTERS) >= set(LATENT_FILTERS) | {"kalmannet"}
    choices = next(
        a.choices
        for a in build_parser()._subparsers._group_actions[0].choices["train"]._actions
        if a.dest == "filter"
    )
    assert tuple(choices) == TRAINABLE_FILTERS
    task = get_task("linear", state_dim=2, obs_dim=1)
    data = tmp_path / "data.h5"
    save_dataset(data, task.sample(6, 12, seed=0), rate_hz=10.0, state_names=["a", "b"])
    for name, source in (
        ("amdf", ["--task", "linear"]),
        ("crossmodal-fusion", ["--data", str(data)]),
    ):
        target = tmp_path / name
        args = ["train", *source, "--filter", name, "--train-steps", "2", "--train-sequences", "4"]
        args += ["--steps", "12", "--window", "8", "--out", str(target)]
        assert main(args) == 0
        files = sorted(p.name for p in target.iterdir())
        expected = ["checkpoint.pt", "config.json", "history.json"]
        if source[0] == "--data":  # trained on normalised data: its statistics beside it
            expected = sorted([*expected, "normalization.json"])
        assert files == expected
        config = json.loads((target / "config.json").read_text())
        assert (
            config["model"]["name"] == name
            and json.loads((target / "history.json").read_text())["step"][-1] == 2
        )
        # The covariance scale fitted on the validation windows, as for the learned filters.
        after = config["after_training"]
        assert after["covariance_scale"] > 0 and after["windows"] >= 1


def test_compare_on_a_dataset_file_with_folds(tmp_path: Path) -> None:
    task = get_task("linear", state_dim=2, obs_dim=1)
    path = tmp_path / "data.h5"
    save_dataset(path, task.sample(6, 12, seed=0), rate_hz=10.0, state_names=["a", "b"])
    out = tmp_path / "d.json"
    args = [
        "compare",
        "--data",
        str(path),
        "--filters",
        "dekf",
        "--folds",
        "2",
        "--train-seconds",
        "1",
        "--pretrain-seconds",
        "1",
        "--json",
        str(out),
    ]
    assert main(args) == 0
    assert json.loads(out.read_text())["folds"] == 2


def test_errors_name_what_was_wrong(tmp_path: Path, capsys) -> None:
    with pytest.raises(SystemExit):
        main(["compare", "--task", "linear", "--filters", "kf,nosuch"])
    assert "nosuch" in capsys.readouterr().err
    assert (
        main(["compare", "--task", "pendulum", "--filters", "kf", "--batch", "1", "--steps", "3"])
        == 2
    )
    assert "needs a linear task" in capsys.readouterr().err
    task = get_task("linear", state_dim=2, obs_dim=1)
    path = tmp_path / "data.h5"
    save_dataset(path, task.sample(4, 5, seed=0), rate_hz=10.0, state_names=["a", "b"])
    assert main(["compare", "--data", str(path), "--filters", "kf", "--folds", "2"]) == 2
    assert "need the analytic model of a built-in task" in capsys.readouterr().err


def test_training_on_a_dataset_saves_its_normalisation_with_the_checkpoint(tmp_path: Path) -> None:
    task = get_task("linear", state_dim=2, obs_dim=1)
    path = tmp_path / "data.h5"
    data = task.sample(10, 12, seed=0)
    data.observations["y"] = 100.0 + 5.0 * data.observations["y"]  # far from zero mean, unit std
    save_dataset(path, data, rate_hz=10.0, state_names=["a", "b"])
    target = tmp_path / "m"
    args = [
        "train",
        "--data",
        str(path),
        "--filter",
        "dekf",
        "--train-seconds",
        "1",
        "--pretrain-seconds",
        "1",
        "--out",
        str(target),
    ]
    assert main(args) == 0
    setup = json.loads((target / "config.json").read_text())["model"]["setup"]
    stats = setup["normalization"]["stats"]["obs/y"]
    held_out = setup["extra"]["validation"]["sequences"]
    assert len(held_out) == 1  # a tenth of 10 sequences
    fit = [i for i in range(10) if i not in held_out]
    train_obs = data.observations["y"][fit].reshape(-1)
    assert stats["mean"][0] == pytest.approx(float(train_obs.mean()), rel=1e-6)
    assert stats["std"][0] == pytest.approx(float(train_obs.std(unbiased=False)), rel=1e-3)


def test_train_saves_the_covariance_scale_fitted_on_windows_twice_the_training_window(
    tmp_path: Path, capsys
) -> None:
    import torch

    task = get_task("linear", state_dim=2, obs_dim=1)
    data = tmp_path / "data.h5"
    save_dataset(data, task.sample(6, 30, seed=0), rate_hz=10.0, state_names=["a", "b"])
    target = tmp_path / "dpf"
    args = ["train", "--data", str(data), "--filter", "dpf", "--train-steps", "2"]
    assert main([*args, "--window", "8", "--out", str(target)]) == 0
    config = json.loads((target / "config.json").read_text())
    assert config["model"]["setup"]["extra"]["validation"]["window"] == 16
    calibration = config["after_training"]
    assert calibration["window_steps"] == 16 and calibration["windows"] == 1
    scale = calibration["covariance_scale"]
    assert scale != 1.0
    assert f"covariance scale {scale:.4g} (fitted on 1 validation windows of 16 steps)" in (
        capsys.readouterr().out
    )
    state = torch.load(target / "checkpoint.pt", weights_only=True)
    kept = state["best_model"]["covariance_scale"]  # float32, as the file's data
    assert kept.dtype == torch.float32 and float(kept) == float(torch.tensor(scale).float())


def test_train_matches_the_covariances_to_the_innovations_when_asked(tmp_path: Path, capsys):
    """``--match-innovations``: the reference NIS is fitted with the scale, saved in
    config.json and the kept weights, and printed."""
    import torch

    task = get_task("linear", state_dim=2, obs_dim=1)
    data = tmp_path / "data.h5"
    save_dataset(data, task.sample(6, 30, seed=0), rate_hz=10.0, state_names=["a", "b"])
    target = tmp_path / "dekf"
    args = ["train", "--data", str(data), "--filter", "dekf", "--train-steps", "2"]
    assert main([*args, "--window", "8", "--match-innovations", "--out", str(target)]) == 0
    calibration = json.loads((target / "config.json").read_text())["after_training"]
    reference = calibration["innovation_reference"]
    assert reference > 0 and calibration["match_innovations"] is True
    assert f"reference NIS per dimension {reference:.4g}" in capsys.readouterr().out
    kept = torch.load(target / "checkpoint.pt", weights_only=True)["best_model"]
    assert float(kept["innovation_reference"]) == pytest.approx(reference, rel=1e-6)
