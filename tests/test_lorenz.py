"""The Lorenz task of KalmanNet's benchmark: transition, Jacobians, rotation, data and score."""

from __future__ import annotations

import importlib
import json
import math
import re
from pathlib import Path

import numpy as np
import pytest
import scipy.linalg
import torch
from scipy.integrate import solve_ivp
from scipy.spatial.transform import Rotation

from filterkit.registry import make_filter
from filterkit.tasks import TASKS, get_task
from filterkit.tasks.lorenz_task import (
    BETA,
    RHO,
    SIGMA,
    cartesian_to_spherical,
    lorenz,
    lorenz_matrix,
    lorenz_splits,
    mse_db,
    noise_variances,
    rotation_matrix,
    spherical_jacobian,
    taylor_transition,
)

DT = 0.02
STATES = torch.tensor(
    [[1.0, 1.0, 1.0], [-8.0, 7.5, 27.0], [15.0, -3.0, 40.0], [0.3, -12.0, 5.0]],
    dtype=torch.float64,
)


def _lorenz_rhs(_t, x):
    return [SIGMA * (x[1] - x[0]), x[0] * (RHO - x[2]) - x[1], x[0] * x[1] - BETA * x[2]]


def test_matrix_form_is_the_lorenz_system() -> None:
    derivative = (lorenz_matrix(STATES) @ STATES.unsqueeze(-1)).squeeze(-1)
    expected = torch.tensor([_lorenz_rhs(0.0, x.tolist()) for x in STATES], dtype=torch.float64)
    assert torch.allclose(derivative, expected, rtol=0, atol=1e-12)


def test_taylor_transition_against_the_frozen_exponential_and_the_flow() -> None:
    step = get_task("lorenz").process_model(STATES)
    for x, moved in zip(STATES, step):
        a = lorenz_matrix(x[None])[0].numpy() * DT
        # The frozen-A system x' = A(x0) x over dt, integrated by scipy: F(x) is its 5th-order
        # Taylor polynomial, so they differ by at most the series' remainder.
        frozen = solve_ivp(
            lambda _t, y: (a / DT) @ y, (0.0, DT), x.numpy(), rtol=1e-13, atol=1e-13
        ).y[:, -1]
        norm = np.linalg.norm(a, 2)
        remainder = math.exp(norm) - sum(norm**j / math.factorial(j) for j in range(6))
        error = np.linalg.norm(moved.numpy() - frozen)
        assert error <= remainder * np.linalg.norm(x.numpy()) + 1e-10
        assert np.allclose(scipy.linalg.expm(a) @ x.numpy(), frozen, rtol=1e-10, atol=1e-10)
        # With many terms the series is the exponential itself.
        long = taylor_transition(x[None], dt=DT, order=20)[0].numpy()
        assert np.abs(long - scipy.linalg.expm(a)).max() < 1e-13
        # The true nonlinear flow: freezing A(x) over the step errs at second order,
        # dt^2 / 2 |dA/dt x| to leading order.
        flow = solve_ivp(_lorenz_rhs, (0.0, DT), x.numpy(), rtol=1e-13, atol=1e-13).y[:, -1]
        rate = np.array(_lorenz_rhs(0.0, x.numpy()))
        a_dot_x = np.array([0.0, -rate[0] * x[2], rate[0] * x[1]])  # dA/dt x: A depends on x1 only
        leading = 0.5 * DT**2 * np.linalg.norm(a_dot_x)
        gap = np.linalg.norm(moved.numpy() - flow)
        if leading > 1e-3:  # at (1, 1, 1) dx1/dt = 0: the leading term vanishes
            assert 0.5 * leading <= gap <= 1.5 * leading


def test_jacobians() -> None:
    exact = lorenz().process_model
    value, jac = exact.linearize(STATES.clone())
    assert torch.allclose(value, exact(STATES), rtol=0, atol=1e-13)
    eps = 1e-6
    for i in range(3):
        shift = torch.zeros(3, dtype=torch.float64)
        shift[i] = eps
        column = (exact(STATES + shift) - exact(STATES - shift)) / (2 * eps)
        assert torch.allclose(jac[:, :, i], column, rtol=0, atol=1e-8)
    transition = lorenz(linearization="transition").process_model
    value_t, jac_t = transition.linearize(STATES)
    assert torch.equal(value_t, value)
    assert torch.allclose(jac_t, taylor_transition(STATES, dt=DT, order=5), rtol=0, atol=0)
    assert (jac_t - jac).abs().max() > 1e-3  # F(x) is not the Jacobian of F(x) x


def test_rotation_matrix() -> None:
    rotation = rotation_matrix(1.0)
    expected = Rotation.from_euler("xyz", [1.0, 1.0, 1.0], degrees=True).as_matrix()
    assert np.abs(rotation.numpy() - expected).max() < 1e-15
    assert torch.allclose(rotation @ rotation.T, torch.eye(3, dtype=torch.float64), atol=1e-15)
    assert abs(float(torch.linalg.det(rotation)) - 1.0) < 1e-15
    assert torch.equal(rotation_matrix(0.0), torch.eye(3, dtype=torch.float64))
    assert torch.equal(lorenz().sensors["y"].H, rotation)
    assert torch.equal(lorenz(rotation_deg=0.0).sensors["y"].H, torch.eye(3, dtype=torch.float64))


def test_noise_levels_and_seeded_data() -> None:
    q2, r2 = noise_variances(10.0)
    assert math.isclose(r2, 0.1) and math.isclose(q2, 0.001)
    assert "lorenz" in TASKS
    task = get_task("lorenz", inverse_r2_db=0.0)
    sizes = {"train": 20, "validation": 5, "test": 200}
    first = lorenz_splits(task, sizes=sizes, seed=3)
    second = lorenz_splits(task, sizes=sizes, seed=3)
    assert first.seeds == {"train": 3, "validation": 4, "test": 5}
    for name in ("train", "validation", "test"):
        a, b = getattr(first, name), getattr(second, name)
        assert torch.equal(a.states, b.states)
        assert torch.equal(a.observations["y"], b.observations["y"])
    assert first.test.states.shape == (200, 100, 3)
    assert not torch.equal(first.train.states[:5], first.validation.states)
    residual = first.test.observations["y"] - first.test.states @ rotation_matrix(1.0).T
    assert abs(float(residual.var()) - 1.0) < 0.03  # r^2 = 1 at 0 dB
    # Every sequence starts at the known x_{-1} = (1, 1, 1).
    start = task.process_model(torch.ones(1, 3, dtype=torch.float64))
    q = math.sqrt(noise_variances(0.0)[0])
    deviation = (first.test.states[:, 0] - start) / q  # one step of process noise, std q
    assert abs(float(deviation.std()) - 1.0) < 0.1 and abs(float(deviation.mean())) < 0.15


def test_mse_db() -> None:
    states = torch.zeros(4, 10, 3, dtype=torch.float64)
    estimates = torch.ones(4, 10, 3, dtype=torch.float64) * torch.tensor(
        [1.0, 2.0, 3.0, 4.0]
    ).reshape(4, 1, 1)
    mean, spread, per_sequence = mse_db(estimates, states)
    assert torch.allclose(per_sequence, torch.tensor([1.0, 4.0, 9.0, 16.0], dtype=torch.float64))
    assert math.isclose(mean, 10 * math.log10(7.5))
    std = float(torch.tensor([1.0, 4.0, 9.0, 16.0]).std())
    assert math.isclose(spread, 10 * math.log10(7.5 + std) - 10 * math.log10(7.5), rel_tol=1e-6)
    with pytest.raises(ValueError, match="estimates"):
        mse_db(estimates[:, :5], states)


def test_bad_options() -> None:
    with pytest.raises(ValueError, match="linearization"):
        lorenz(linearization="jacobian")
    with pytest.raises(ValueError, match="taylor_order"):
        lorenz(taylor_order=0)
    with pytest.raises(ValueError, match="inverse_r2_db"):
        lorenz(inverse_r2_db=float("nan"))
    with pytest.raises(ValueError, match="sizes"):
        lorenz_splits(lorenz(), sizes={"testing": 3})


def test_spherical_values_by_hand() -> None:
    points = torch.tensor(
        [
            [0.0, 0.0, 2.0],
            [3.0, 0.0, 0.0],
            [0.0, -4.0, 0.0],
            [1.0, 1.0, math.sqrt(2.0)],
            [-1.0, 0.0, -1.0],
        ],
        dtype=torch.float64,
    )
    expected = torch.tensor(
        [
            [2.0, 0.0, 0.0],  # on the +x3 axis: polar angle 0 (atan2(0, 0) = 0 for the azimuth)
            [3.0, math.pi / 2, 0.0],
            [4.0, math.pi / 2, -math.pi / 2],
            [2.0, math.pi / 4, math.pi / 4],
            [math.sqrt(2.0), 3 * math.pi / 4, math.pi],  # atan2(+0, -1) = pi: the cut
        ],
        dtype=torch.float64,
    )
    assert torch.allclose(cartesian_to_spherical(points), expected, atol=1e-15, rtol=0)
    # Back to Cartesian: the transform is the usual (r, polar, azimuth) one.
    r, polar, azimuth = cartesian_to_spherical(STATES).unbind(-1)
    back = torch.stack(
        [
            r * torch.sin(polar) * torch.cos(azimuth),
            r * torch.sin(polar) * torch.sin(azimuth),
            r * torch.cos(polar),
        ],
        dim=-1,
    )
    assert torch.allclose(back, STATES, atol=1e-13, rtol=0)


def test_spherical_jacobian_against_autograd_and_differences() -> None:
    autograd = torch.stack(
        [
            torch.autograd.functional.jacobian(lambda p: cartesian_to_spherical(p[None])[0], x)
            for x in STATES
        ]
    )
    closed = spherical_jacobian(STATES)
    assert torch.allclose(closed, autograd, atol=1e-14, rtol=1e-12)
    step = 1e-6
    for j in range(3):
        shift = torch.zeros(3, dtype=torch.float64)
        shift[j] = step
        central = cartesian_to_spherical(STATES + shift) - cartesian_to_spherical(STATES - shift)
        assert torch.allclose(closed[:, :, j], central / (2 * step), atol=1e-8, rtol=0)


def test_spherical_sensor_rotates_and_linearizes() -> None:
    sensor = lorenz(observation="spherical").sensors["y"]
    rotation = rotation_matrix(1.0)
    predicted, jacobian = sensor.linearize(STATES)
    assert torch.allclose(predicted, cartesian_to_spherical(STATES @ rotation.T), atol=1e-15)
    assert torch.allclose(sensor(STATES), predicted, atol=0, rtol=0)
    autograd = torch.stack(
        [torch.autograd.functional.jacobian(lambda x: sensor(x[None])[0], x) for x in STATES]
    )
    assert torch.allclose(jacobian, autograd, atol=1e-14, rtol=1e-12)
    assert sensor.wrapped_observations == (2,) and sensor.observation_angles == (2,)
    assert lorenz(observation="spherical").observation_angles == {"y": (2,)}
    # The linear default is untouched: no wrapped columns, H the rotation.
    assert lorenz().sensors["y"].wrapped_observations == ()


def test_spherical_innovation_wraps_the_azimuth() -> None:
    sensor = lorenz(observation="spherical", rotation_deg=0.0).sensors["y"]
    observed = torch.tensor([[10.0, 1.0, -math.pi + 0.01]], dtype=torch.float64)
    predicted = torch.tensor([[9.5, 1.2, math.pi - 0.01]], dtype=torch.float64)
    innovation = sensor.innovation(observed, predicted)
    assert torch.allclose(
        innovation, torch.tensor([[0.5, -0.2, 0.02]], dtype=torch.float64), atol=1e-12, rtol=0
    )
    # An EKF step across the cut moves the estimate by the 0.02, not by 2 pi - 0.02.
    from filterkit import Gaussian, KalmanUpdate

    state = torch.tensor([[-5.0, -1e-3, 20.0]], dtype=torch.float64)  # azimuth just below -pi..pi
    prior = Gaussian(state, 0.01 * torch.eye(3, dtype=torch.float64).expand(1, 3, 3))
    z = cartesian_to_spherical(torch.tensor([[-5.0, 1e-3, 20.0]], dtype=torch.float64))
    assert float(z[0, 2] - sensor(state)[0, 2]) > 6.0  # the raw difference is nearly 2 pi
    out = KalmanUpdate().update_one(prior, z, sensor)
    assert float((out.belief.mean - state).abs().max()) < 0.01
    assert abs(float(out.diagnostics["innovation"][0, 2]) + 4e-4) < 1e-6


def test_spherical_bad_inputs() -> None:
    with pytest.raises(ValueError, match="points"):
        cartesian_to_spherical(torch.zeros(4, 2, dtype=torch.float64))
    with pytest.raises(ValueError, match="points"):
        spherical_jacobian(torch.zeros(3, dtype=torch.float64))
    with pytest.raises(ValueError, match=r"points: expected points off the p3 axis .* rows \[1\]"):
        spherical_jacobian(torch.tensor([[1.0, 0.0, 0.0], [0.0, 0.0, 3.0]], dtype=torch.float64))
    with pytest.raises(ValueError, match="observation: expected one of linear, spherical"):
        lorenz(observation="polar")


@pytest.mark.parametrize("observation", ["linear", "spherical"])
def test_benchmark_docs_render_from_the_saved_json(
    observation: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    root = Path(__file__).resolve().parents[1]
    monkeypatch.syspath_prepend(str(root / "benchmarks"))
    tables = importlib.import_module("lorenz_tables")
    variant = importlib.import_module("lorenz_variants").VARIANTS[observation]
    saved = tables.load(variant.results)
    page = (root / "docs" / "learned-gains.md").read_text()
    begin, end = f"<!-- BEGIN {variant.section} -->\n", f"\n<!-- END {variant.section} -->"
    assert page.split(begin, 1)[1].split(end, 1)[0] == tables.markdown(saved, variant).strip()
    for level in saved["levels"].values():
        for seed, run in level["seeds"].items():
            assert run["seed"] == int(seed) and run["train_steps"] == 300
            assert {"oracle-ekf", "ekf", "kalmannet"} <= {r["filter"] for r in run["rows"]}


def test_benchmark_reads_results_saved_before_the_seeds_option(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parents[1] / "benchmarks"))
    tables = importlib.import_module("lorenz_tables")
    path = tmp_path / "old.json"
    path.write_text(json.dumps({"levels": {"10": {"seed": 2, "rows": []}}, "torch": "x"}))
    assert tables.load(path) == {
        "levels": {"10": {"seeds": {"2": {"seed": 2, "rows": []}}}},
        "torch": "x",
    }
    assert tables.load(tmp_path / "absent.json") == {"levels": {}}
    rows = [
        {"filter": "oracle-ekf", "mse_db": -20.0},
        {"filter": "ekf", "mse_db": -16.0},
        {"filter": "kalmannet", "mse_db": -19.0},
    ]
    assert tables.gap_closed({"rows": rows}) == 0.75


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--results", "RESULTS", "--write-docs"], "drop --write-docs"),
        (["--results", "/nonexistent-folder/x.json"], "does not exist"),
        (["--schedule", "cosine"], "--schedule: a study of another schedule needs its own"),
        (["--schedule", "linear", "--results", "RESULTS"], "invalid choice: 'linear'"),
        (["--batch-size", "120"], "--batch-size: a study of another batch needs its own"),
        (["--batch-size", "0", "--results", "RESULTS"], "expected 1 to 1000"),
        (["--train-sequences", "4000"], "--train-sequences: a study of another training split"),
        (["--train-sequences", "0", "--results", "RESULTS"], "expected at least 1, got 0"),
        (["--test-sequences", "2000"], "--test-sequences: a study of another test split"),
        (["--test-sequences", "1", "--results", "RESULTS"], "expected at least 2, got 1"),
        (
            ["--train-sequences", "20", "--batch-size", "30", "--results", "RESULTS"],
            "expected 1 to 20 (the training sequences), got 30",
        ),
    ],
)
def test_benchmark_refuses_a_study_file_it_cannot_keep_apart(
    argv, message, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys
) -> None:
    """--results keeps a study out of the docs' table, and its folder is checked before training."""
    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parents[1] / "benchmarks"))
    script = importlib.import_module("lorenz_kalmannet")
    argv = [str(tmp_path / "study.json") if a == "RESULTS" else a for a in argv]
    monkeypatch.setattr("sys.argv", ["lorenz_kalmannet.py", *argv])
    monkeypatch.setattr(
        script, "run_level", lambda *a, **k: pytest.fail("trained before the check")
    )
    with pytest.raises(SystemExit):
        script.main()
    assert message in capsys.readouterr().err


def test_benchmark_runs_of_two_seeds_in_parallel_keep_each_other(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Each run is merged into the results file as it is at the time of the save (read under a
    lock), not as it was when the run started: the seed saved meanwhile by another process
    stays, and a seed run again keeps its earlier speed runs where it timed nothing."""
    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parents[1] / "benchmarks"))
    script = importlib.import_module("lorenz_kalmannet")
    results = tmp_path / "study.json"
    first = {"seed": 0, "rows": [{"filter": "ekf", "mse_db": -1.0}], "speed": {"kalmannet": 2.0}}
    second = {"seed": 1, "rows": [{"filter": "ekf", "mse_db": -2.0}], "speed": {}}
    script.save_run(results, -10.0, 0, first)
    saved = script.save_run(results, -10.0, 1, second)
    assert json.loads(results.read_text()) == saved
    assert saved["levels"]["-10"]["seeds"]["0"]["rows"] == first["rows"]
    assert saved["levels"]["-10"]["seeds"]["1"]["rows"] == second["rows"]
    again = {"seed": 0, "rows": [{"filter": "ekf", "mse_db": -3.0}], "speed": {}}
    saved = script.save_run(results, -10.0, 0, again)
    assert saved["levels"]["-10"]["seeds"]["0"] == {**again, "speed": {"kalmannet": 2.0}}
    assert saved["levels"]["-10"]["seeds"]["1"]["rows"] == second["rows"]
    assert sorted(p.name for p in tmp_path.iterdir()) == [".study.json.lock", "study.json"]


def test_benchmark_scores_leave_diverged_sequences_out_and_count_them(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """One diverged sequence would make the mean MSE infinite (or overflow its standard error):
    it is counted and the scores are those of the other sequences, exactly."""
    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parents[1] / "benchmarks"))
    scoring = importlib.import_module("lorenz_scores")
    tables = importlib.import_module("lorenz_tables")
    gen = torch.Generator().manual_seed(0)
    states = torch.randn(5, 7, 3, generator=gen, dtype=torch.float64)
    means = states + 0.1 * torch.randn(5, 7, 3, generator=gen, dtype=torch.float64)
    covariances = 0.02 * torch.eye(3, dtype=torch.float64).expand(5, 7, 3, 3)
    clean = scoring.scores(means[[0, 1, 3]], covariances[[0, 1, 3]], states[[0, 1, 3]], "")
    broken = means.clone()
    broken[2] = 1e200  # overflows a squared deviation in float64
    broken[4, 3] = float("nan")
    scores = scoring.scores(broken, covariances, states, "")
    assert scores.pop("diverged") == 2
    # Every sequence's MSE in test order, None for the diverged ones, so rows pair up.
    kept = clean.pop("sequence_mse")
    sequences = scores.pop("sequence_mse")
    assert sequences[2] is None and sequences[4] is None
    assert [sequences[i] for i in (0, 1, 3)] == kept
    expected = (means - states).square().mean(dim=(1, 2))
    assert kept == pytest.approx(expected[[0, 1, 3]].tolist(), rel=5e-6)  # 6 digits kept
    assert scores == clean and "diverged" not in clean
    assert tables._cell({**clean, "diverged": 2}, "").endswith("(2 sequences diverged, left out)")
    assert tables._cell({**clean, "diverged": 1}, "").endswith("(1 sequence diverged, left out)")
    assert scoring.scores(broken[[2, 4]], covariances[:2], states[:2], "_from") == {
        "diverged_from": 2
    }
    assert scoring.scores(broken[[2, 4]], covariances[:2], states[:2], "") == {
        "diverged": 2,
        "sequence_mse": [None, None],
    }
    assert tables._cell({"diverged": 5}, "") == "every sequence diverged (5)"


def test_benchmark_adds_classical_rows_to_saved_runs_in_the_variants_order(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """--add-rows computes classical rows for every saved run and puts them in the variant's
    order before the learned rows; a row computed again is its saved self but for ms / step,
    and keeps its saved ms / step (measured with the rest of its table) where it reproduces the
    saved scores."""
    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parents[1] / "benchmarks"))
    script = importlib.import_module("lorenz_kalmannet")
    variants = importlib.import_module("lorenz_variants")
    tables = importlib.import_module("lorenz_tables")
    variant = variants.LINEAR
    rows = script.classical_rows(10.0, variant=variant, seed=0, particles=10, names=("ekf-F",))
    splits = {"train": 1000, "validation": 100, "test": 200, "steps": 100}
    run = {"inverse_r2_db": 10.0, "seed": 0, "particles": 10, "splits": splits}
    timed_then = {**rows[0], "step_ms": 123.0}
    run["rows"] = [timed_then, {"filter": "kalmannet", "kind": "learned", "mse_db": -19.0}]
    saved = {"levels": {"10": {"seeds": {"0": run}}}}
    script.add_classical_rows(saved, ("ekf-F", "ekf"), variant=variant)
    got = saved["levels"]["10"]["seeds"]["0"]["rows"]
    assert [r["filter"] for r in got] == ["ekf", "ekf-F", "kalmannet"]
    assert got[1] == timed_then  # reproduced: its saved time stays with it
    # A saved row the code no longer reproduces is replaced, time and all.
    run["rows"][1] = {**timed_then, "mse_db": timed_then["mse_db"] + 1.0}
    script.add_classical_rows(saved, ("ekf-F",), variant=variant)
    fresh = saved["levels"]["10"]["seeds"]["0"]["rows"][1]
    assert fresh["mse_db"] == rows[0]["mse_db"] and fresh["step_ms"] != 123.0
    # The added EKF row is the one the benchmark saved for that level and seed (per-sequence
    # errors are saved by runs from their introduction on: compared where the saved row has them).
    documented = tables.load(variant.results)["levels"]["10"]["seeds"]["0"]["rows"]
    ekf = next(r for r in documented if r["filter"] == "ekf")
    shared = {k for k in ekf if k != "step_ms"}
    assert {k: got[0][k] for k in shared} == {k: ekf[k] for k in shared}
    assert len(got[0]["sequence_mse"]) == 200
    # A study's run on another test split gets its rows on that split.
    study = {**run, "splits": {**splits, "test": 5}, "rows": []}
    script.add_classical_rows(
        {"levels": {"10": {"seeds": {"0": study}}}}, ("ekf",), variant=variant
    )
    assert len(study["rows"][0]["sequence_mse"]) == 5


def test_a_run_that_stops_on_a_numerical_error_scores_the_other_sequences_alone(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Where the batched run raises FilterNumericalError (one sequence's estimate left the
    attractor), each sequence runs alone: the one that raises counts as diverged, the others
    score as a clean run of them (a Kalman filter: the same estimates alone or batched)."""
    from filterkit import FilterNumericalError, get_task, make_filter
    from filterkit.sequences import Sequences

    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parents[1] / "benchmarks"))
    scoring = importlib.import_module("lorenz_scores")
    task = get_task("linear", state_dim=3, obs_dim=3)
    test = task.sample(4, 6, seed=1)
    kf = make_filter("kf", task)

    def flt(observations, **options):
        # Stands in for the EnKF stopping on sequence 2, marked by an observation of 1e6.
        if bool((observations["y"].abs() > 1e5).any()):
            raise FilterNumericalError(
                "non-finite innovation",
                filter="kf",
                step=3,
                sequence=2,
                modality="y",
                quantity="innovation",
            )
        return kf(observations, **options)

    marked = test.observations["y"].clone()
    marked[2, 3] = 1e6
    row = scoring.evaluate(flt, task, Sequences(test.states, {"y": marked}), 0, start=2)
    assert row["diverged"] == 1 and row["diverged_from"] == 1
    clean = scoring.evaluate(flt, task, test.select([0, 1, 3]), 0, start=2)
    for key in ("mse_db", "se_db", "nees", "mse_db_from", "nees_from"):
        assert row[key] == pytest.approx(clean[key], rel=1e-6), key


def test_a_run_without_kalmannet_renders_its_table_without_the_targets(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """``--learned amdf`` (a budget study of another row) has no KalmanNet row: its table is
    rendered and no target verdict is made up."""
    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parents[1] / "benchmarks"))
    tables = importlib.import_module("lorenz_tables")
    variants = importlib.import_module("lorenz_variants")

    def row(name, mse, **extra):
        return {"filter": name, "model": "m", "mse_db": mse, "se_db": 0.1, "step_ms": 1.0, **extra}

    run = {
        "inverse_r2_db": 10,
        "seed": 0,
        "scored_from": 3,
        "speed": {},
        "rows": [
            row("oracle-ekf", -20.0),
            row("ekf", -14.0),
            row("amdf", -12.0, training={"steps": 1000, "seconds": 437.0}),
        ],
    }
    lines = tables._level_lines({"seeds": {"0": run}}, variants.LINEAR)
    assert any(line.startswith("| amdf | m | 1000 (437) | -12.00 ± 0.10") for line in lines)
    assert not any("Targets" in line for line in lines)
    run["rows"].append(row("kalmannet", -19.0))
    lines = tables._level_lines({"seeds": {"0": run}}, variants.LINEAR)
    assert any("KalmanNet closes 83% of it (met)" in line for line in lines)


def test_paired_standard_error_of_two_rows_on_the_same_sequences(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The difference of two rows' MSE in dB, paired over the test sequences: zero where one
    row is the other scaled; against the spread of that difference over many independent draws
    of the test sequences (the quantity it estimates); diverged sequences left out of both;
    None without per-sequence errors."""
    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parents[1] / "benchmarks"))
    tables = importlib.import_module("lorenz_tables")
    rng = np.random.default_rng(0)
    a = rng.gamma(2.0, 1.0, size=200)
    scaled = {"sequence_mse": (1.3 * a).tolist()}
    assert tables.paired_se_db(scaled, {"sequence_mse": a.tolist()}) == pytest.approx(0, abs=1e-12)
    # Two filters whose errors move together: b = a exp(0.1 z), 200 sequences per draw.
    draws, n = 4000, 200
    first = rng.gamma(2.0, 1.0, size=(draws, n))
    second = first * np.exp(0.1 * rng.standard_normal((draws, n)))
    differences = 10.0 * np.log10(second.mean(1) / first.mean(1))
    truth = differences.std(ddof=1)
    estimates = [
        tables.paired_se_db(
            {"sequence_mse": second[k].tolist()}, {"sequence_mse": first[k].tolist()}
        )
        for k in range(100)
    ]
    assert np.mean(estimates) == pytest.approx(truth, rel=0.05)
    unpaired = (
        10.0
        / math.log(10.0)
        * math.hypot(*(x[0].std(ddof=1) / x[0].mean() / math.sqrt(n) for x in (first, second)))
    )
    assert unpaired > 5 * truth  # why the pairing matters
    # A diverged sequence (None) in either row leaves that pair out of both means.
    b = second[0]
    with_none = {"sequence_mse": [None, *b[1:].tolist()]}
    rest = tables.paired_se_db(
        {"sequence_mse": b[1:].tolist()}, {"sequence_mse": first[0, 1:].tolist()}
    )
    assert tables.paired_se_db(with_none, {"sequence_mse": first[0].tolist()}) == pytest.approx(
        rest
    )
    assert tables.paired_se_db({"mse_db": 1.0}, {"sequence_mse": a.tolist()}) is None
    assert tables.paired_se_db({"sequence_mse": [1.0]}, {"sequence_mse": [2.0]}) is None


def test_paired_script_compares_saved_rows_and_refuses_what_it_cannot_pair(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path, capsys
) -> None:
    """lorenz_paired.py: each row's MSE in dB over the sequences both kept (less those left out),
    the difference and its paired standard error, computed here by hand; clear refusals."""
    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parents[1] / "benchmarks"))
    script = importlib.import_module("lorenz_paired")
    tables = importlib.import_module("lorenz_tables")
    a = [1.0, 2.0, None, 4.0, 100.0]
    b = [1.5, 1.5, 3.0, 3.0, 90.0]
    rows = [
        {"filter": "x", "sequence_mse": a},
        {"filter": "y", "sequence_mse": b},
        {"filter": "old"},
    ]
    path = tmp_path / "r.json"
    path.write_text(json.dumps({"levels": {"-10": {"seeds": {"0": {"rows": rows}}}}}))
    got = script.compare(rows[0], rows[1], {4})
    kept_a, kept_b = [1.0, 2.0, 4.0], [1.5, 1.5, 3.0]
    assert got["sequences"] == 3
    assert got["first_db"] == pytest.approx(10 * math.log10(sum(kept_a) / 3))
    assert got["difference_db"] == pytest.approx(10 * math.log10(sum(kept_a) / sum(kept_b)))
    expected_se = tables.paired_se_db({"sequence_mse": kept_a}, {"sequence_mse": kept_b})
    assert got["se_db"] == pytest.approx(expected_se)
    script.main([f"{path}:x", f"{path}:y", "--level", "-10", "--seed", "0", "--leave-out", "4"])
    assert (
        f"difference {got['difference_db']:+.2f} ± {got['se_db']:.2f} dB" in capsys.readouterr().out
    )
    script.main([f"{path}:x", f"{path}:y", "--level", "-10", "--seed", "0", "--digits", "4"])
    full = script.compare(rows[0], rows[1], set())
    assert (
        f"difference {full['difference_db']:+.4f} ± {full['se_db']:.4f} dB"
        in capsys.readouterr().out
    )
    for argv, message in [
        ([f"{path}:x", f"{path}:z"], "expected one of ['old', 'x', 'y']"),
        ([f"{path}:x", f"{path}:old"], "has no per-sequence errors"),
        ([f"{path}:x", "nope"], "expected FILE:ROW"),
        ([f"{path}:x", f"{tmp_path}/absent.json:x"], "does not exist"),
    ]:
        with pytest.raises(SystemExit, match=re.escape(message)):
            script.main([*argv, "--level", "-10", "--seed", "0"])
    with pytest.raises(SystemExit, match="no run at level 0 dB, seed 0"):
        script.main([f"{path}:x", f"{path}:y", "--level", "0", "--seed", "0"])


def test_gain_study_replays_a_filter_from_its_gains(monkeypatch: pytest.MonkeyPatch) -> None:
    """The replay of a filter's own gains gives its estimates; the causal moving average and the
    step-to-step change are what they say, on hand-made gains."""
    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parents[1] / "benchmarks"))
    study = importlib.import_module("lorenz_gain_study")
    task = lorenz(inverse_r2_db=10.0, rotation_deg=0.0)
    data = task.sample(3, 12, seed=4)
    flt = make_filter("ekf", task)
    with torch.no_grad():
        out = flt(data.observations, initial=task.initial)
    gains = out.diagnostics["gain/y"]
    process, sensor = task.process_model, task.sensors["y"]
    with torch.no_grad():
        means = study.replay(process, sensor, data.observations["y"], gains, task.initial.mean[0])
    torch.testing.assert_close(means, out.means, rtol=1e-12, atol=1e-12)
    ramp = torch.arange(1.0, 7.0, dtype=torch.float64).reshape(1, 6, 1, 1).expand(2, 6, 2, 2)
    averaged = study.moving_average(ramp, 3)
    expected = torch.tensor([1.0, 1.5, 2.0, 3.0, 4.0, 5.0], dtype=torch.float64)
    torch.testing.assert_close(averaged[1, :, 0, 1], expected)
    # K_t = t I: ||K_t - K_{t-1}|| / ||K_t|| = 1 / t; the median over steps SETTLED..
    steps = study.SETTLED + 5
    grow = torch.arange(1.0, steps + 1, dtype=torch.float64)[None, :, None, None] * torch.eye(
        3, dtype=torch.float64
    )
    assert study.step_change(grow) == pytest.approx(1.0 / (study.SETTLED + 3))
