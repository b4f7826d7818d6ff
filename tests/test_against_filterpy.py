"""The torch KF, EKF, UKF and EnKF against filterpy on the same problems, step by step.

Deterministic (seeded), float64. The references are filterpy itself: through filterkit's adapters
(``FilterpyKalmanFilter`` & co.) and, for one case of each filter, raw filterpy objects driven by
hand here with analytic Jacobians and hand-written dynamics, so that the adapters are checked too.
Means, covariances and log-likelihoods must agree to 1e-9 relative to their scale.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from _kalman_reference import assert_rel_close, to_numpy
from _problems import DAMPING, DT, GRAVITY, LENGTH, bob_numpy, data
from filterpy.kalman import ExtendedKalmanFilter, KalmanFilter, UnscentedKalmanFilter
from filterpy.kalman import MerweScaledSigmaPoints as FilterpyPoints

from filterkit import (
    EnsembleKalmanUpdate,
    Filter,
    FilterpyEnsembleKalmanFilter,
    FilterpyExtendedKalmanFilter,
    FilterpyKalmanFilter,
    FilterpyUnscentedKalmanFilter,
    KalmanUpdate,
    MerweScaledSigmaPoints,
    UnscentedUpdate,
)
from filterkit.registry import as_nonlinear
from filterkit.tasks import get_task

RTOL = 1e-9


def assert_same_result(actual, expected, rtol: float = RTOL, what: str = "") -> None:
    assert_rel_close(actual.means, expected.means, rtol, f"{what} means")
    assert_rel_close(actual.covariances, expected.covariances, rtol, f"{what} covariances")
    assert actual.log_likelihood is not None and expected.log_likelihood is not None
    assert_rel_close(actual.log_likelihood, expected.log_likelihood, rtol, f"{what} log-likelihood")


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    """Tiny matrices: one thread is faster, and OpenMP's two threads crawl on a shared 2-core box."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture
def general_path_calls(monkeypatch):
    """Counts calls of the general (per-element covariance) recursion, ``Filter._run_sequence``."""
    calls = []
    original = Filter._run_sequence

    def spy(self, *args, **kwargs):
        calls.append(self)
        return original(self, *args, **kwargs)

    monkeypatch.setattr(Filter, "_run_sequence", spy)
    return calls


# --------------------------------------------------------------------------------------------
# Kalman filter: shared and general path against filterpy's KalmanFilter.
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("problem", ["linear", "cv"])
@pytest.mark.parametrize(
    "shared_masks", [True, False], ids=["batch-wide-masks", "per-sequence-masks"]
)
def test_kf_matches_filterpy_adapter(
    problem, shared_masks, filter_path, general_path_calls, host_path_calls
):
    task, seq, masks, initial = data(problem, shared_masks=shared_masks)
    kf = Filter(task.process_model, task.sensors, update=KalmanUpdate())
    ours = kf(seq.observations, initial=initial, actions=seq.actions, masks=masks)
    # Identical masks over the batch take the shared recursion; per-sequence masks the compiled
    # host path, or without it the torch rules.
    host = filter_path == "host" and not shared_masks
    assert len(host_path_calls) == int(host)
    assert len(general_path_calls) == int(not shared_masks and not host)
    reference = FilterpyKalmanFilter(task.process_model, task.sensors)(
        seq.observations, initial=initial, actions=seq.actions, masks=masks
    )
    assert_same_result(ours, reference, what=f"kf/{problem}")


@pytest.mark.parametrize("problem", ["linear", "cv"])
def test_kf_general_path_equals_shared_path(problem, general_path_calls):
    task, seq, masks, initial = data(problem, shared_masks=True)
    shared = Filter(task.process_model, task.sensors, update=KalmanUpdate())
    general = Filter(
        as_nonlinear(task.process_model),
        {k: as_nonlinear(s) for k, s in task.sensors.items()},
        update=KalmanUpdate(),
    )
    a = shared(seq.observations, initial=initial, actions=seq.actions, masks=masks)
    assert len(general_path_calls) == 0
    b = general(seq.observations, initial=initial, actions=seq.actions, masks=masks)
    assert len(general_path_calls) == 1
    # Same arithmetic up to the order of a few operations: far below the filterpy tolerance.
    assert_same_result(b, a, rtol=1e-12, what=f"general vs shared/{problem}")
    for key in ("innovation", "gain", "innovation_covariance"):
        for name in task.sensors:
            present = masks[name][0]
            assert_rel_close(
                b.diagnostics[f"{key}/{name}"][:, present],
                a.diagnostics[f"{key}/{name}"][:, present],
                1e-12,
                key,
            )


def test_kf_matches_raw_filterpy_driven_by_hand(filter_path):
    """filterpy's KalmanFilter with the system matrices, one predict and one update per present sensor."""
    task, seq, masks, initial = data("linear", batch=3, steps=30, shared_masks=False, seed=3)
    A, Q, B = (
        to_numpy(m) for m in (task.process_model.A, task.process_model.Q, task.process_model.B)
    )
    sensors = {name: (to_numpy(s.H), to_numpy(s.R)) for name, s in task.sensors.items()}
    obs = {k: to_numpy(v) for k, v in seq.observations.items()}
    acts = to_numpy(seq.actions)
    ours = Filter(task.process_model, task.sensors, update=KalmanUpdate())(
        seq.observations, initial=initial, actions=seq.actions, masks=masks
    )
    for b in range(3):
        kf = KalmanFilter(dim_x=4, dim_z=2, dim_u=2)
        kf.x, kf.P, kf.F, kf.Q, kf.B = (
            to_numpy(initial.mean[b]),
            to_numpy(initial.covariance[b]),
            A,
            Q,
            B,
        )
        log_lik = 0.0
        for t in range(30):
            kf.predict(u=acts[b, t])
            for name, (H, R) in sensors.items():
                if masks[name][b, t]:
                    kf.update(obs[name][b, t], R=R, H=H)
                    log_lik += kf.log_likelihood
            assert_rel_close(ours.means[b, t], kf.x, RTOL, f"mean b={b} t={t}")
            assert_rel_close(ours.covariances[b, t], kf.P, RTOL, f"covariance b={b} t={t}")
        assert_rel_close(ours.log_likelihood[b], log_lik, RTOL, f"log-likelihood b={b}")


# --------------------------------------------------------------------------------------------
# EKF against filterpy's ExtendedKalmanFilter.
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("problem", ["linear", "cv", "pendulum"])
def test_ekf_matches_filterpy_adapter(problem, filter_path, general_path_calls, host_path_calls):
    task, seq, masks, initial = data(problem, shared_masks=False)
    sensors = {k: as_nonlinear(s) for k, s in task.sensors.items()}
    ekf = Filter(as_nonlinear(task.process_model), sensors, update=KalmanUpdate())
    ours = ekf(seq.observations, initial=initial, actions=seq.actions, masks=masks)
    # as_nonlinear hides the linear models behind torch functions (no symbolic form); the
    # pendulum's models have one, so it runs compiled on the host unless that is switched off.
    host = problem == "pendulum" and filter_path == "host"
    assert (len(host_path_calls), len(general_path_calls)) == (int(host), int(not host))
    reference = FilterpyExtendedKalmanFilter(task.process_model, task.sensors)(
        seq.observations, initial=initial, actions=seq.actions, masks=masks
    )
    assert_same_result(ours, reference, what=f"ekf/{problem}")


def pendulum_step_numpy(x, u):
    velocity = x[1] + DT * (
        -(GRAVITY / LENGTH) * math.sin(x[0]) - DAMPING * x[1] + u[0] / LENGTH**2
    )
    return np.array([x[0] + DT * velocity, velocity])


def pendulum_jacobian(x):
    """d f / d x of the semi-implicit Euler step, by hand."""
    dv_dq = -DT * (GRAVITY / LENGTH) * math.cos(x[0])
    dv_dv = 1.0 - DT * DAMPING
    return np.array([[1.0 + DT * dv_dq, DT * dv_dv], [dv_dq, dv_dv]])


def bob_jacobian(x):
    return np.array([[LENGTH * math.cos(x[0]), 0.0], [LENGTH * math.sin(x[0]), 0.0]])


def test_ekf_matches_raw_filterpy_driven_by_hand(filter_path):
    """Pendulum with angle and bob-position sensors; filterpy's EKF with analytic Jacobians."""
    task, seq, masks, initial = data("pendulum", batch=3, steps=40, shared_masks=False, seed=4)
    Q = to_numpy(task.process_model.Q)
    R = {name: to_numpy(s.R) for name, s in task.sensors.items()}
    h = {"angle": lambda x: x[:1], "bob": bob_numpy}
    jac_h = {"angle": lambda x: np.array([[1.0, 0.0]]), "bob": bob_jacobian}
    obs = {k: to_numpy(v) for k, v in seq.observations.items()}
    acts = to_numpy(seq.actions)
    ours = Filter(task.process_model, task.sensors, update=KalmanUpdate())(
        seq.observations, initial=initial, actions=seq.actions, masks=masks
    )
    for b in range(3):
        ekf = ExtendedKalmanFilter(dim_x=2, dim_z=1)
        ekf.x, ekf.P, ekf.Q = to_numpy(initial.mean[b]), to_numpy(initial.covariance[b]), Q
        log_lik = 0.0
        for t in range(40):
            ekf.F = pendulum_jacobian(ekf.x)
            moved = pendulum_step_numpy(ekf.x, acts[b, t])
            ekf.predict()  # P = F P F^T + Q (filterpy's x = F x is replaced by the nonlinear step)
            ekf.x = moved
            for name in ("angle", "bob"):
                if masks[name][b, t]:
                    ekf.update(obs[name][b, t], HJacobian=jac_h[name], Hx=h[name], R=R[name])
                    log_lik += ekf.log_likelihood
            assert_rel_close(ours.means[b, t], ekf.x, RTOL, f"mean b={b} t={t}")
            assert_rel_close(ours.covariances[b, t], ekf.P, RTOL, f"covariance b={b} t={t}")
        assert_rel_close(ours.log_likelihood[b], log_lik, RTOL, f"log-likelihood b={b}")


# --------------------------------------------------------------------------------------------
# UKF against filterpy's UnscentedKalmanFilter (non-default alpha, beta, kappa too).
# --------------------------------------------------------------------------------------------

SIGMA_PARAMS = [(1.0, 2.0, 0.0), (0.3, 1.5, 0.5), (0.8, 0.0, -1.0)]


@pytest.mark.parametrize("problem", ["linear", "cv", "pendulum"])
@pytest.mark.parametrize("alpha,beta,kappa", SIGMA_PARAMS)
def test_ukf_matches_filterpy_adapter(problem, alpha, beta, kappa, filter_path):
    task, seq, masks, initial = data(problem, shared_masks=False)
    points = MerweScaledSigmaPoints(task.state_dim, alpha=alpha, beta=beta, kappa=kappa)
    ours = Filter(task.process_model, task.sensors, update=UnscentedUpdate(points))(
        seq.observations, initial=initial, actions=seq.actions, masks=masks
    )
    reference = FilterpyUnscentedKalmanFilter(
        task.process_model, task.sensors, alpha=alpha, beta=beta, kappa=kappa
    )(seq.observations, initial=initial, actions=seq.actions, masks=masks)
    assert_same_result(ours, reference, what=f"ukf/{problem}")


@pytest.mark.parametrize("alpha,beta,kappa", SIGMA_PARAMS[1:])
def test_ukf_matches_raw_filterpy_driven_by_hand(alpha, beta, kappa, filter_path):
    """filterpy's UKF with the hand-written pendulum; sigma points redrawn before every update."""
    task, seq, masks, initial = data("pendulum", batch=3, steps=40, shared_masks=False, seed=5)
    Q = to_numpy(task.process_model.Q)
    R = {name: to_numpy(s.R) for name, s in task.sensors.items()}
    h = {"angle": lambda x: np.asarray(x)[:1], "bob": bob_numpy}
    obs = {k: to_numpy(v) for k, v in seq.observations.items()}
    acts = to_numpy(seq.actions)
    points = MerweScaledSigmaPoints(2, alpha=alpha, beta=beta, kappa=kappa)
    ours = Filter(task.process_model, task.sensors, update=UnscentedUpdate(points))(
        seq.observations, initial=initial, actions=seq.actions, masks=masks
    )
    for b in range(3):
        ukf = UnscentedKalmanFilter(
            dim_x=2,
            dim_z=1,
            dt=DT,
            hx=h["angle"],
            fx=lambda x, dt: x,
            points=FilterpyPoints(2, alpha=alpha, beta=beta, kappa=kappa),
        )
        ukf.x, ukf.P, ukf.Q = to_numpy(initial.mean[b]), to_numpy(initial.covariance[b]), Q
        log_lik = 0.0
        for t in range(40):
            ukf.predict(fx=lambda x, dt, u=acts[b, t]: pendulum_step_numpy(x, u))
            for name in ("angle", "bob"):
                if masks[name][b, t]:
                    # filterpy's update reuses sigmas_f; after another update they are stale.
                    ukf.sigmas_f = ukf.points_fn.sigma_points(ukf.x, ukf.P)
                    ukf.update(obs[name][b, t], R=R[name], hx=h[name])
                    log_lik += ukf.log_likelihood
            assert_rel_close(ours.means[b, t], ukf.x, RTOL, f"mean b={b} t={t}")
            assert_rel_close(ours.covariances[b, t], ukf.P, RTOL, f"covariance b={b} t={t}")
        assert_rel_close(ours.log_likelihood[b], log_lik, RTOL, f"log-likelihood b={b}")


# --------------------------------------------------------------------------------------------
# EnKF against filterpy's EnsembleKalmanFilter, in distribution.
# --------------------------------------------------------------------------------------------


def test_enkf_matches_filterpy_enkf_in_distribution():
    """Same algorithm (perturbed observations, sample gains), different random numbers.

    Per sequence b, e_b = mean over steps and components of (EnKF mean - KF mean)^2, and likewise
    c_b for the covariances (squared Frobenius error). The sequences are independent, so by the
    CLT the batch average of e_b (resp. c_b) is normal with standard error std(e)/sqrt(B) for each
    implementation; the two averages must agree within 4 combined standard errors (a 6e-5
    two-sided false-alarm rate under normality, and the draw is seeded). With 160 sequences of 20
    steps the standard error is about 6% of either average, so an error level that differs by
    more than about a quarter -- e.g. no observation perturbation (covariances shrink too fast),
    a biased gain, or the exact KF itself (zero error) -- fails.
    """
    batch, steps, members = 160, 20, 20
    task = get_task("linear", state_dim=3, obs_dim=2, seed=2)
    seq = task.sample(batch, steps, seed=7)
    initial = task.initial_belief(batch)
    kf = Filter(task.process_model, task.sensors, update=KalmanUpdate())(
        seq.observations, initial=initial
    )
    enkf = Filter(
        task.process_model, task.sensors, update=EnsembleKalmanUpdate(ensemble_size=members)
    )
    ours = enkf(seq.observations, initial=initial, generator=torch.Generator().manual_seed(1))
    theirs = FilterpyEnsembleKalmanFilter(
        task.process_model, task.sensors, ensemble_size=members, seed=1
    )(seq.observations, initial=initial)

    def per_sequence(result):
        mean_err = (result.means - kf.means).square().mean(dim=(1, 2))
        cov_err = (result.covariances - kf.covariances).square().sum(dim=(-1, -2)).mean(dim=1)
        return mean_err, cov_err

    for label, a, b in zip(("mean", "covariance"), per_sequence(ours), per_sequence(theirs)):
        se = math.sqrt(a.var().item() / batch + b.var().item() / batch)
        diff = abs(a.mean().item() - b.mean().item())
        assert diff <= 4.0 * se, (
            f"{label}: torch {a.mean():.4g} vs filterpy {b.mean():.4g}, {diff / se:.2f} standard errors"
        )
        assert a.mean() > 0 and b.mean() > 0
    # Both are near the KF (sampling error of ~20 members) and far from a trivial filter.
    posterior_var = kf.covariances.diagonal(dim1=-2, dim2=-1).mean().item()
    for result in (ours, theirs):
        rms = (result.means - kf.means).square().mean().sqrt().item()
        assert rms < 0.5 * math.sqrt(posterior_var)


def test_enkf_matches_filterpy_enkf_with_the_same_random_numbers(monkeypatch):
    """Exact, step by step: filterpy's EnsembleKalmanFilter fed the very draws the torch EnKF made.

    The torch filter's standard-normal draws are recorded (initial ensemble [B, E, D], then per
    step the process noise [B*E, D] and one observation perturbation [B, E, Dz] per sensor);
    filterpy's ``multivariate_normal`` is replaced by a function returning the same draws scaled
    by the Cholesky factor of its covariance. The members must then agree to round-off, which
    pins down the sample-covariance normalisation (N - 1), the perturbed-observation update and
    the sequential fusion of two sensors -- details a test in distribution cannot resolve.
    """
    import filterpy.kalman.ensemble_kalman_filter as fp_enkf
    from filterpy.kalman import EnsembleKalmanFilter

    batch, steps, members = 2, 6, 7
    task, seq, _, initial = data("linear", batch=batch, steps=steps, seed=8)
    enkf = Filter(
        task.process_model, task.sensors, update=EnsembleKalmanUpdate(ensemble_size=members)
    )
    draws = []
    real_randn = torch.randn

    def recording_randn(*args, **kwargs):
        out = real_randn(*args, **kwargs)
        draws.append(out.detach().clone())
        return out

    monkeypatch.setattr(torch, "randn", recording_randn)
    ours = enkf(
        seq.observations,
        initial=initial,
        actions=seq.actions,
        generator=torch.Generator().manual_seed(2),
        keep_samples=True,
    )
    monkeypatch.undo()
    names = list(task.sensors)
    assert len(draws) == 1 + steps * (1 + len(names))
    dim = task.state_dim
    assert draws[0].shape == (batch, members, dim)

    fx = task.process_model.numpy_function()
    hx = {k: s.numpy_function() for k, s in task.sensors.items()}
    R = {k: to_numpy(s.R) for k, s in task.sensors.items()}
    Q = to_numpy(task.process_model.Q)
    obs = {k: to_numpy(v) for k, v in seq.observations.items()}
    acts = to_numpy(seq.actions)
    for b in range(batch):
        queue = []

        def fake_multivariate_normal(mean, cov, size):
            z = queue.pop(0)
            assert z.shape == (size, len(mean))
            return np.asarray(mean) + z @ np.linalg.cholesky(cov).T

        monkeypatch.setattr(fp_enkf, "multivariate_normal", fake_multivariate_normal)
        m0, p0 = to_numpy(initial.mean[b]), to_numpy(initial.covariance[b])
        queue.append(to_numpy(draws[0][b]))
        flt = EnsembleKalmanFilter(
            x=m0, P=p0, dim_z=2, dt=1.0, N=members, hx=hx["y"], fx=lambda x, dt: x
        )
        flt.Q = Q
        k = 1
        for t in range(steps):
            queue.append(to_numpy(draws[k].reshape(batch, members, dim)[b]))
            k += 1
            flt.fx = lambda x, dt, u=acts[b, t]: fx(x, u)
            flt.predict()
            for name in names:
                queue.append(to_numpy(draws[k][b]))
                k += 1
                dim_z = task.sensors[name].obs_dim
                flt.hx, flt.dim_z, flt._mean_z = hx[name], dim_z, np.zeros(dim_z)
                flt.update(obs[name][b, t], R=R[name])
            assert_rel_close(ours.members[b, t], flt.sigmas, RTOL, f"members b={b} t={t}")
        assert not queue
        monkeypatch.undo()
