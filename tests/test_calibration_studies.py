"""The issue-23 study scripts' arithmetic on runs whose results are known by construction: the
calibration studies (benchmarks/innovation_scale_study.py, latent_shrinkage_study.py) and the
model-selection study (benchmarks/selection_study.py)."""

from __future__ import annotations

import importlib
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from scipy.stats import chi2

BENCHMARKS = Path(__file__).resolve().parent.parent / "benchmarks"


@pytest.fixture(scope="module")
def benchmark_import():
    """``importlib.import_module`` with the benchmark scripts on sys.path (restored afterwards)."""
    with pytest.MonkeyPatch.context() as patch:
        patch.syspath_prepend(str(BENCHMARKS))
        yield importlib.import_module


@pytest.fixture(scope="module")
def study(benchmark_import):
    return benchmark_import("innovation_scale_study")


@pytest.fixture(scope="module")
def shrinkage(benchmark_import):
    return benchmark_import("latent_shrinkage_study")


class _Run:
    """A filter's normalised run: errors along the axes of diagonal covariances, so NEES and
    NIS are sums of squared ratios known in advance."""

    def __init__(self, errors, variances, innovations, innovation_variances):
        self.truth = torch.zeros_like(errors)
        self.result = SimpleNamespace(
            means=-errors,
            covariances=torch.diag_embed(variances),
            diagnostics={
                "innovation/imu": innovations,
                "innovation_covariance/imu": torch.diag_embed(innovation_variances),
            },
        )

    def eval(self):
        return self

    def _run_window_normalized(self, data, *, generator):
        return self.result, self.truth


def test_steps_gives_nees_nis_and_an_online_running_mean(study):
    gen = torch.Generator().manual_seed(0)
    errors = torch.randn(2, 4, 3, generator=gen, dtype=torch.float64)
    variances = torch.rand(2, 4, 3, generator=gen, dtype=torch.float64) + 0.5
    innovations = torch.randn(2, 4, 2, generator=gen, dtype=torch.float64)
    innovation_variances = torch.rand(2, 4, 2, generator=gen, dtype=torch.float64) + 0.5
    run = _Run(errors, variances, innovations, innovation_variances)
    # The second trial ends after two steps: its padded steps are not its own.
    valid = torch.tensor([[True] * 4, [True, True, False, False]])
    out = study._steps(run, None, valid, seed=0)
    nees = (errors.square() / variances).sum(-1)
    nis = (innovations.square() / innovation_variances).sum(-1)
    np.testing.assert_allclose(out["nees"], nees[valid].numpy(), rtol=1e-12)
    np.testing.assert_allclose(out["nis"], nis[valid].numpy(), rtol=1e-12)
    running = [nis[0, : t + 1].mean() for t in range(4)] + [nis[1, :1].mean(), nis[1, :2].mean()]
    np.testing.assert_allclose(out["running_nis"], torch.stack(running).numpy(), rtol=1e-12)
    np.testing.assert_array_equal(out["trial"], [0, 0, 0, 0, 1, 1])
    np.testing.assert_array_equal(out["step"], [0, 1, 2, 3, 0, 1])
    # The sliding-window means: the last w steps up to t, fewer at a trial's start.
    window_5 = running  # 4 steps at most: the window has not filled
    np.testing.assert_allclose(out["window_nis_5"], torch.stack(window_5).numpy(), rtol=1e-12)
    np.testing.assert_allclose(out["window_nis_1"], nis[valid].numpy(), rtol=1e-12)


def test_the_trailing_mean_reads_the_last_steps_only(study):
    values = torch.tensor([[1.0, 2.0, 3.0, 4.0, 5.0]], dtype=torch.float64)
    out = study.trailing_mean(values, 2)
    torch.testing.assert_close(out, torch.tensor([[1.0, 1.5, 2.5, 3.5, 4.5]], dtype=torch.float64))
    torch.testing.assert_close(
        study.trailing_mean(values, 10),
        torch.cumsum(values, 1) / torch.arange(1.0, 6.0, dtype=torch.float64),
    )


def test_a_run_without_innovations_is_refused(study):
    run = _Run(torch.ones(1, 2, 3), torch.ones(1, 2, 3), torch.ones(1, 2, 2), torch.ones(1, 2, 2))
    run.result.diagnostics = {}
    with pytest.raises(RuntimeError, match="expected one sensor's innovations, got none"):
        study._steps(run, None, torch.ones(1, 2, dtype=torch.bool), seed=0)


def test_the_matched_scale_only_inflates(study):
    running = np.array([0.5, 1.0, 2.0, 8.0])
    np.testing.assert_allclose(study.matched_scale(3.0, running, 2.0), [3.0, 3.0, 3.0, 12.0])


def test_scores_count_collapsed_steps_beyond_the_quantile(study):
    threshold = chi2.isf(1e-6, 7)
    nees = np.array([1.0, threshold * 2.0 - 1e-9, threshold * 2.0 + 1e-6, 10.0])
    scores = study._scores(nees, 2.0, 7)
    assert scores == {"mean_nees": pytest.approx(nees.mean() / 2.0), "collapsed": 1, "steps": 4}
    per_step = study._scores(nees, np.array([1.0, 2.0, 4.0, 1.0]), 7)
    assert per_step["collapsed"] == 0


def test_refit_runs_pair_each_scored_filter_with_its_held_out_twin(study):
    def fold(index, held_out):
        return SimpleNamespace(index=index, calibration=object() if held_out else None)

    twin0, run0, twin1, run1 = fold(0, True), fold(0, False), fold(1, True), fold(1, False)
    captured = [
        (twin0, {"dekf": "twin dekf 0", "denkf": "twin denkf 0"}),
        (run0, {"dekf": "dekf 0", "denkf": "denkf 0"}),
        (twin1, {"dekf": "twin dekf 1", "denkf": "twin denkf 1"}),
        (run1, {"dekf": "dekf 1", "denkf": "denkf 1"}),
    ]
    pairs = study.scored_filters(captured, refit=True)
    assert [(f.index, name, model) for f, name, model, _ in pairs] == [
        (0, "dekf", "dekf 0"),
        (0, "denkf", "denkf 0"),
        (1, "dekf", "dekf 1"),
        (1, "denkf", "denkf 1"),
    ]
    assert [twin for *_, twin in pairs] == [
        ("twin dekf 0", twin0),
        ("twin denkf 0", twin0),
        ("twin dekf 1", twin1),
        ("twin denkf 1", twin1),
    ]
    windows = study.scored_filters([(run0, {"dekf": "dekf 0"})], refit=False)
    assert windows == [(run0, "dekf", "dekf 0", None)]


def test_shrinkage_moves_the_covariance_towards_its_target(shrinkage):
    covariance = torch.tensor([[[4.0, 1.0], [1.0, 2.0]]], dtype=torch.float64)
    half = shrinkage.shrunk(covariance, 0.5, "identity")
    torch.testing.assert_close(half, torch.tensor([[[3.5, 0.5], [0.5, 2.5]]], dtype=torch.float64))
    diagonal = shrinkage.shrunk(covariance, 0.25, "diagonal")
    torch.testing.assert_close(
        diagonal, torch.tensor([[[4.0, 0.75], [0.75, 2.0]]], dtype=torch.float64)
    )
    with pytest.raises(ValueError, match="target: expected one of"):
        shrinkage.shrunk(covariance, 0.5, "full")


def test_shrinkage_scores_fit_the_scale_on_validation_and_count_collapsed_test_steps(shrinkage):
    """Errors drawn from N(0, 4 I) against a covariance of I: the fitted scale is the mean NEES
    over D (about 4), rho changes nothing for a multiple of the identity, and one test error far
    outside its covariance is the one collapsed step."""
    gen = torch.Generator().manual_seed(3)
    eye = torch.eye(3, dtype=torch.float64)
    val_error = 2.0 * torch.randn(4000, 3, generator=gen, dtype=torch.float64)
    test_error = 2.0 * torch.randn(500, 3, generator=gen, dtype=torch.float64)
    test_error[7] = 100.0
    val = (val_error, eye.expand(4000, 3, 3))
    test = (test_error, eye.expand(500, 3, 3))
    out = shrinkage.evaluate(val, test)
    variants = out["variants"]
    scale = float(val_error.square().sum(-1).mean()) / 3
    for row in variants.values():
        assert row["scale"] == pytest.approx(scale, rel=1e-12)
        expected = test_error.square().sum(-1) / scale
        assert row["test_mean_nees"] == pytest.approx(float(expected.mean()), rel=1e-12)
        assert row["test_collapsed"] == 1
    assert scale == pytest.approx(4.0, rel=0.05)
    assert out["chosen_by_validation_likelihood"] in variants


@pytest.fixture(scope="module")
def selection(benchmark_import):
    return benchmark_import("selection_study")


def test_the_smoothed_selection_keeps_the_least_moving_mean(selection):
    # The single least loss (index 1) sits among large ones; the moving mean of three is least
    # at index 4, in the middle of a low stretch (the ends average two).
    losses = [5.0, 1.0, 5.0, 2.0, 2.0, 2.0, 6.0]
    assert selection._smoothed_choice(losses) == 4
    assert selection._smoothed_choice([3.0, 1.0]) == 0  # a tie of the two-point means: the first


class _Weighted(torch.nn.Module):
    def __init__(self):
        super().__init__()
        self.register_buffer("w", torch.tensor(0.0))


def test_a_fold_record_replays_each_validated_step_and_restores_the_model(selection, monkeypatch):
    # The test error of a copy is its weight and its validation tip error the weight's
    # distance from 6, so every selection's error is known in advance.
    monkeypatch.setattr(selection, "_test_error", lambda run, fold, name, model: float(model.w))
    monkeypatch.setattr(
        selection, "_validation_tip_error", lambda run, fold, name, model: abs(float(model.w) - 6)
    )
    model = _Weighted()
    model.w.fill_(9.0)
    losses = [4.0, 3.0, 3.5, 1.0, 2.5, 2.0]
    weights = [8.0, 6.0, 5.0, 7.0, 4.0, 6.5]
    snapshots = [
        (10 * (i + 1), loss, {"w": torch.tensor(w)})
        for i, (loss, w) in enumerate(zip(losses, weights))
    ]
    fold = SimpleNamespace(index=2)
    record = selection._fold_record(
        None, fold, "dekf", model, snapshots, {"dekf": 7.0, "hold-start": 10.0}
    )
    assert [c["test_cm"] for c in record["curve"]] == weights
    steps = {"kept": 40, "validation tip error": 20, "last": 60, "smoothed": 50, "best on test": 50}
    assert record["steps"] == steps
    errors = {"kept": 7.0, "validation tip error": 6.0, "last": 6.5, "smoothed": 4.0}
    assert record["errors_cm"] == {**errors, "best on test": 4.0}
    assert record["hold_start_cm"] == 10.0 and record["fold"] == 2
    assert float(model.w) == 9.0  # the trained model is left as it was
    with pytest.raises(RuntimeError, match="do not replay the run"):
        selection._fold_record(
            None, fold, "dekf", model, snapshots, {"dekf": 7.5, "hold-start": 1.0}
        )


def test_the_summary_gives_mean_and_standard_error_over_folds(selection):
    def fold(kept, best, hold):
        errors = dict.fromkeys(selection.SELECTIONS, kept)
        errors["best on test"] = best
        return {
            "errors_cm": errors,
            "hold_start_cm": hold,
            "steps": dict.fromkeys(selection.SELECTIONS, 30),
        }

    folds = [fold(5.0, 4.0, 9.0), fold(7.0, 7.0, 10.0), fold(9.0, 7.0, 14.0)]
    record = {
        "data": "f.h5",
        "seed": 0,
        "train_steps": 300,
        "schemes": [{"scheme": "windows", "folds": folds}],
    }
    table = selection.summary(record)
    # errors 5, 7, 9: mean 7, s.e. 2 / sqrt(3) = 1.15; minus hold-start -4, -3, -5: -4 +- 0.58;
    # minus the best on test 1, 0, 2: +1 +- 0.58
    assert "| windows | kept | 7.00 ± 1.15 | -4.00 ± 0.58 | +1.00 ± 0.58 | 30/30/30 |" in table
    assert "| windows | best on test | 6.00 ± 1.00 | -5.00 ± 1.15 | +0.00 ± 0.00 |" in table
    assert table.count("| windows |") == len(selection.SELECTIONS)


def test_the_pooled_table_averages_the_selection_cost_over_every_fold(selection):
    def run(scheme, costs):
        folds = []
        for cost in costs:
            errors = dict.fromkeys(selection.SELECTIONS, 5.0 + cost)
            errors["best on test"] = 5.0
            folds.append({"errors_cm": errors})
        return {"scheme": scheme, "folds": folds}

    # The schemes are matched by name, whatever their order in each run.
    records = [
        {
            "data": "a.h5",
            "seed": 0,
            "schemes": [run("held-out trials", [1.0, 2.0]), run("windows", [0.0, 0.0])],
        },
        {
            "data": "b.h5",
            "seed": 0,
            "schemes": [run("windows", [0.0, 0.0]), run("held-out trials", [3.0, 6.0])],
        },
    ]
    table = selection.pooled(records)
    # costs 1, 2, 3, 6 over four folds: mean 3, s.d. sqrt(14 / 3), s.e. 1.08; the kept error's
    # fold-to-fold s.e. is 0.50 in the first run and 1.50 in the second
    assert "| held-out trials | kept | +3.00 ± 1.08 | 0.50 / 1.50 |" in table
    assert "| windows | kept | +0.00 ± 0.00 | 0.00 / 0.00 |" in table
    assert "a.h5 seed 0, b.h5 seed 0" in table
