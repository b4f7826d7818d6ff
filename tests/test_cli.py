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
