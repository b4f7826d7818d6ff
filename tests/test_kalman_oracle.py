"""The Kalman filter as the oracle: on linear-Gaussian systems it is the exact Bayesian filter.

Independent truths, float64, seeded:

* the textbook KF in numpy (``_kalman_reference.reference_kf``, standard form, explicit inverse);
* python-control's ``dlqe`` (the stationary gain and prior covariance of the Riccati equation);
* the dense joint Gaussian of the stacked observations (scipy's ``multivariate_normal``);
* filterpy's ``KalmanFilter`` with the masked updates skipped.
"""

from __future__ import annotations

import math

import control
import numpy as np
import pytest
import scipy.linalg
import torch
from _kalman_reference import (
    LinearSystem,
    assert_rel_close,
    joint_log_likelihood,
    random_linear_system,
    reference_kf,
    simulate,
    system_from_models,
    to_numpy,
)
from _problems import data
from filterpy.kalman import KalmanFilter

from filterkit import (
    EnsembleKalmanUpdate,
    Filter,
    FilterOptions,
    FunctionMeasurementModel,
    FunctionProcessModel,
    Gaussian,
    KalmanUpdate,
    LinearMeasurementModel,
    LinearProcessModel,
    ParticleUpdate,
    make_filter,
)
from filterkit.registry import as_nonlinear
from filterkit.tasks import get_task


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    """Tiny matrices: one thread is faster, and OpenMP's two threads crawl on a shared 2-core box."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def t64(x) -> torch.Tensor:
    return torch.as_tensor(np.asarray(x, dtype=float), dtype=torch.float64)


def models(system: LinearSystem) -> tuple[LinearProcessModel, dict[str, LinearMeasurementModel]]:
    process = LinearProcessModel(
        t64(system.A),
        noise_covariance=t64(system.Q),
        control_matrix=None if system.B is None else t64(system.B),
    )
    sensors = {
        name: LinearMeasurementModel(t64(H), noise_covariance=t64(R))
        for name, (H, R) in system.sensors.items()
    }
    return process, sensors


def general(process, sensors) -> Filter:
    """The KF through the general recursion: the same models with their linearity hidden."""
    return Filter(
        as_nonlinear(process),
        {k: as_nonlinear(s) for k, s in sensors.items()},
        update=KalmanUpdate(),
    )


def initial_of(system: LinearSystem, batch: int) -> Gaussian:
    return Gaussian(t64(system.m0).expand(batch, -1), t64(system.P0).expand(batch, -1, -1))


def assert_matches_reference(result, means, covs, lls, rtol, what=""):
    assert_rel_close(result.means, means, rtol, f"{what} means")
    assert_rel_close(result.covariances, covs, rtol, f"{what} covariances")
    assert_rel_close(result.log_likelihood, lls, rtol, f"{what} log-likelihood")


# --------------------------------------------------------------------------------------------
# (2) EKF and UKF are the exact KF on linear systems.
# --------------------------------------------------------------------------------------------


def _autodiff_ekf(task) -> Filter:
    """An EKF whose models are plain torch functions (Jacobians by autodiff, not matrices)."""
    proc = task.process_model
    A, B = proc.A, proc.B
    process = FunctionProcessModel(
        lambda x, u: x @ A.mT + (0.0 if B is None else u @ B.mT),
        state_dim=proc.state_dim,
        action_dim=proc.action_dim,
        noise_covariance=proc.Q,
    )
    sensors = {
        name: FunctionMeasurementModel(
            lambda x, H=s.H: x @ H.mT,
            state_dim=s.state_dim,
            obs_dim=s.obs_dim,
            noise_covariance=s.R,
        )
        for name, s in task.sensors.items()
    }
    return Filter(process, sensors, update=KalmanUpdate())


@pytest.mark.parametrize("problem", ["linear", "cv"])
def test_ekf_and_ukf_equal_exact_kf_on_linear_systems(problem):
    task, seq, masks, initial = data(problem, batch=3, steps=30, shared_masks=False, seed=21)
    system = system_from_models(task.process_model, task.sensors, initial.mean, initial.covariance)
    means, covs, _, lls = reference_kf(system, seq.observations, masks, seq.actions)
    filters = {
        "ekf (registry)": make_filter("ekf", task),
        "ekf (autodiff)": _autodiff_ekf(task),
        "ukf (default points)": make_filter("ukf", task),
        "ukf (alpha=0.1, beta=2, kappa=1)": make_filter(
            "ukf", task, FilterOptions(alpha=0.1, beta=2.0, kappa=1.0)
        ),
        "ukf (alpha=1.5, beta=0, kappa=-1)": make_filter(
            "ukf", task, FilterOptions(alpha=1.5, beta=0.0, kappa=-1.0)
        ),
    }
    for label, filt in filters.items():
        result = filt(seq.observations, initial=initial, actions=seq.actions, masks=masks)
        assert_matches_reference(result, means, covs, lls, 1e-10, f"{problem} {label}")


# --------------------------------------------------------------------------------------------
# (3) EnKF and particle filter converge to the KF at the Monte Carlo rate.
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "rule,size",
    [
        (lambda n: EnsembleKalmanUpdate(ensemble_size=n), 25),
        (lambda n: ParticleUpdate(num_particles=n), 100),
    ],
    ids=["enkf", "pf"],
)
def test_sampling_filters_approach_kf_at_monte_carlo_rate(rule, size):
    """RMS(mean - KF mean) at N and 16N: the CLT predicts a ratio of sqrt(16) = 4.

    The RMS runs over 64 sequences x 20 steps x 2 components (thousands of errors, correlated
    in time over a few steps), so each RMS is estimated to about 3% and their ratio to about 5%
    (1 sigma; across generator seeds it spreads over 3.7..4.4 for both). The O(1/N) bias of the
    EnKF's sample gain and the weight degeneracy of a small particle set only inflate the
    small-N error, so the window is wider above: 3.0..5.5 keeps > 4 sigma on either side and
    still rejects a filter whose error does not vanish (ratio ~1), vanishes like N^-1/4 (2) or
    like 1/N (16).
    """
    # No actions here: with this system's random torques the bootstrap PF is still pre-asymptotic at
    # 100..1600 particles (a few sequences wander into the tails; ratio ~3.3, the same for an
    # independent numpy bootstrap PF), so the rate would be tested on the wrong regime.
    task = get_task("linear", state_dim=2, obs_dim=1, seed=4)
    seq = task.sample(64, 20, seed=0)
    initial = task.initial_belief(64)
    system = system_from_models(task.process_model, task.sensors, initial.mean, initial.covariance)
    kf_means, _, _, _ = reference_kf(system, seq.observations, None, seq.actions)
    rms = []
    for n in (size, 16 * size):
        filt = Filter(task.process_model, task.sensors, update=rule(n))
        result = filt(
            seq.observations,
            initial=initial,
            actions=seq.actions,
            generator=torch.Generator().manual_seed(3),
        )
        rms.append(float(np.sqrt(np.mean((to_numpy(result.means) - kf_means) ** 2))))
    ratio = rms[0] / rms[1]
    assert 3.0 <= ratio <= 5.5, (
        f"RMS to KF {rms[0]:.4g} at N={size}, {rms[1]:.4g} at 16N: ratio {ratio:.2f}"
    )
    # And the large set is genuinely close (well inside the posterior spread, ~0.5 here).
    assert rms[1] < 0.05


# --------------------------------------------------------------------------------------------
# (4) The converged gain is python-control's dlqe.
# --------------------------------------------------------------------------------------------


def _converged(filt: Filter, process, sensors, batch_obs, actions=None):
    """Run long enough to converge; return (posterior covariance, gains {m: K}, prior covariance after it)."""
    dim = process.state_dim
    initial = Gaussian(
        torch.zeros(1, dim, dtype=torch.float64),
        torch.eye(dim, dtype=torch.float64).expand(1, -1, -1),
    )
    result = filt(batch_obs, initial=initial, actions=actions)
    cov = result.covariances[0]
    assert_rel_close(cov[-1], cov[-2], 1e-13, "Riccati recursion converged")
    posterior = Gaussian(result.means[:, -1], result.covariances[:, -1])
    step_obs = {k: v[:, -1] for k, v in batch_obs.items()}
    prior, _ = filt.step(
        posterior, observations=step_obs, action=None if actions is None else actions[:, -1]
    )
    gains = {k: result.diagnostics[f"gain/{k}"][0, -1] for k in sensors}
    return cov[-1], gains, prior.covariance[0]


@pytest.mark.parametrize("path", ["shared", "general"])
def test_converged_gain_equals_dlqe_single_sensor(path):
    task = get_task("linear", state_dim=4, obs_dim=2, seed=9)
    process, sensor = task.process_model, task.sensors["y"]
    A, Q, H, R = (to_numpy(m) for m in (process.A, process.Q, sensor.H, sensor.R))
    L, P, _ = control.dlqe(A, np.eye(4), H, Q, R)
    filt = (
        Filter(process, task.sensors, update=KalmanUpdate())
        if path == "shared"
        else general(process, task.sensors)
    )
    obs = {"y": torch.zeros(1, 300, 2, dtype=torch.float64)}
    _, gains, prior = _converged(filt, process, task.sensors, obs)
    assert_rel_close(A @ to_numpy(gains["y"]), L, 1e-8, "A K_inf vs dlqe L")
    assert_rel_close(prior, P, 1e-8, "prior covariance vs dlqe P")


@pytest.mark.parametrize("path", ["shared", "general"])
def test_converged_gain_equals_dlqe_noise_input_matrix_and_two_sensors(path):
    """x' = A x + G w, Q_model = G Qn G^T; two sensors fused in turn equal dlqe's stacked C, block-diagonal R.

    Sequential fusion gives no joint gain to compare, but the joint posterior satisfies
    K_joint = P+ C^T R^-1, so A P+ C^T R^-1 = L and the prior after it is dlqe's P.
    """
    rng = np.random.default_rng(13)
    A = rng.standard_normal((3, 3))
    A *= 0.9 / np.abs(np.linalg.eigvals(A)).max()
    G = rng.standard_normal((3, 3)) + 2.0 * np.eye(3)
    Qn = np.diag([0.3, 0.1, 0.05])
    C1, C2 = rng.standard_normal((1, 3)), rng.standard_normal((2, 3))
    R1, R2 = np.array([[0.2]]), np.array([[0.5, 0.1], [0.1, 0.3]])
    C, R = np.vstack([C1, C2]), scipy.linalg.block_diag(R1, R2)
    L, P, _ = control.dlqe(A, G, C, Qn, R)
    Qm = G @ Qn @ G.T
    process = LinearProcessModel(t64(A), noise_covariance=t64(0.5 * (Qm + Qm.T)))
    sensors = {
        "a": LinearMeasurementModel(t64(C1), noise_covariance=t64(R1)),
        "b": LinearMeasurementModel(t64(C2), noise_covariance=t64(R2)),
    }
    filt = (
        Filter(process, sensors, update=KalmanUpdate())
        if path == "shared"
        else general(process, sensors)
    )
    obs = {
        "a": torch.zeros(1, 300, 1, dtype=torch.float64),
        "b": torch.zeros(1, 300, 2, dtype=torch.float64),
    }
    posterior, _, prior = _converged(filt, process, sensors, obs)
    post = to_numpy(posterior)
    assert_rel_close(A @ post @ C.T @ np.linalg.inv(R), L, 1e-8, "A P+ C^T R^-1 vs dlqe L")
    assert_rel_close(prior, P, 1e-8, "prior covariance vs dlqe P")
    S = C @ P @ C.T + R
    assert_rel_close(
        post, P - P @ C.T @ np.linalg.solve(S, C @ P), 1e-8, "posterior vs joint update of dlqe P"
    )


# --------------------------------------------------------------------------------------------
# (5) The log-likelihood is the dense joint Gaussian likelihood of the observations.
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("steps", [5, 8])
@pytest.mark.parametrize("mask_kind", ["none", "batch-wide", "per-sequence"])
def test_log_likelihood_equals_dense_joint_gaussian(steps, mask_kind):
    system = random_linear_system(seed=100 + steps, dim=3, obs_dims=(2, 1), action_dim=2)
    batch = 4
    obs, actions = simulate(system, batch, steps, seed=steps)
    gen = np.random.default_rng(7 + steps)
    if mask_kind == "none":
        masks = None
    else:
        rows = 1 if mask_kind == "batch-wide" else batch
        masks = {
            name: np.broadcast_to(gen.random((rows, steps)) < 0.6, (batch, steps)).copy()
            for name in obs
        }
    process, sensors = models(system)
    observations = {k: t64(v) for k, v in obs.items()}
    torch_masks = None if masks is None else {k: torch.as_tensor(v) for k, v in masks.items()}
    truth = np.array([joint_log_likelihood(system, obs, masks, actions, b) for b in range(batch)])
    for filt in (Filter(process, sensors, update=KalmanUpdate()), general(process, sensors)):
        result = filt(
            observations, initial=initial_of(system, batch), actions=t64(actions), masks=torch_masks
        )
        assert_rel_close(result.log_likelihood, truth, 1e-10, f"log-likelihood ({mask_kind})")


def test_log_likelihood_with_an_absent_modality_is_the_marginal_of_the_others():
    """A sensor left out of ``observations`` never updates: the joint of the remaining sensor."""
    system = random_linear_system(seed=55, dim=2, obs_dims=(1, 2))
    obs, _ = simulate(system, 2, 6, seed=1)
    process, sensors = models(system)
    only_s1 = {"s1": obs["s1"]}
    truth = [joint_log_likelihood(system, only_s1, None, None, b) for b in range(2)]
    result = Filter(process, sensors, update=KalmanUpdate())(
        {"s1": t64(obs["s1"])}, initial=initial_of(system, 2)
    )
    assert_rel_close(result.log_likelihood, truth, 1e-10, "marginal log-likelihood")


# --------------------------------------------------------------------------------------------
# (8) Masks: exactly the KF that skips those updates; NaN under a mask changes nothing.
# --------------------------------------------------------------------------------------------


def _masked_problem(batch_wide: bool):
    system = random_linear_system(seed=77, dim=3, obs_dims=(2, 1), action_dim=1)
    obs, actions = simulate(system, 4, 30, seed=5)
    gen = np.random.default_rng(3)
    rows = 1 if batch_wide else 4
    masks = {name: np.broadcast_to(gen.random((rows, 30)) < 0.5, (4, 30)).copy() for name in obs}
    masks["s0"][:, 10:20] = False  # a long gap in one modality
    masks["s1"][:, 15:18] = False  # overlapping a gap in both
    return system, obs, actions, masks


@pytest.mark.parametrize("batch_wide", [True, False], ids=["shared-path", "general-path"])
def test_masked_updates_are_skipped_exactly(batch_wide, filter_path, monkeypatch):
    system, obs, actions, masks = _masked_problem(batch_wide)
    calls = []
    original = Filter._run_sequence
    monkeypatch.setattr(
        Filter, "_run_sequence", lambda self, *a, **k: calls.append(1) or original(self, *a, **k)
    )
    process, sensors = models(system)
    result = Filter(process, sensors, update=KalmanUpdate())(
        {k: t64(v) for k, v in obs.items()},
        initial=initial_of(system, 4),
        actions=t64(actions),
        masks={k: torch.as_tensor(v) for k, v in masks.items()},
    )
    torch_rules = not batch_wide and filter_path == "torch"
    assert len(calls) == int(torch_rules), (
        "expected the shared path for batch-wide masks, else the host path or the torch rules"
    )
    means, covs, _, lls = reference_kf(system, obs, masks, actions)
    assert_matches_reference(result, means, covs, lls, 1e-10, "vs hand loop")
    # filterpy's KalmanFilter, its update simply not called where the mask is false.
    for b in range(4):
        kf = KalmanFilter(dim_x=3, dim_z=2, dim_u=1)
        kf.x, kf.P, kf.F, kf.Q, kf.B = (
            system.m0.copy(),
            system.P0.copy(),
            system.A,
            system.Q,
            system.B,
        )
        ll = 0.0
        for t in range(30):
            kf.predict(u=actions[b, t])
            for name, (H, R) in system.sensors.items():
                if masks[name][b, t]:
                    kf.update(obs[name][b, t], R=R, H=H)
                    ll += kf.log_likelihood
            assert_rel_close(result.means[b, t], kf.x, 1e-9, f"filterpy mean b={b} t={t}")
            assert_rel_close(
                result.covariances[b, t], kf.P, 1e-9, f"filterpy covariance b={b} t={t}"
            )
        assert_rel_close(result.log_likelihood[b], ll, 1e-9, f"filterpy log-likelihood b={b}")
    # Where every modality is masked the posterior is just the prediction: nothing was fused.
    gap = (~masks["s0"]) & (~masks["s1"])
    assert gap.any()


@pytest.mark.parametrize("batch_wide", [True, False], ids=["shared-path", "general-path"])
@pytest.mark.parametrize("filler", [float("nan"), float("inf"), 1e6])
def test_values_under_a_mask_change_nothing(batch_wide, filler):
    """NaN, inf or garbage where masked: identical values and gradients, all finite."""
    system, obs, actions, masks = _masked_problem(batch_wide)
    torch_masks = {k: torch.as_tensor(v) for k, v in masks.items()}

    def run(fill):
        process, sensors = models(system)
        observations = {}
        for k, v in obs.items():
            y = t64(v).clone()
            y[~torch_masks[k]] = fill
            observations[k] = y.requires_grad_(True)
        m0 = t64(system.m0).expand(4, -1).clone().requires_grad_(True)
        initial = Gaussian(m0, t64(system.P0).expand(4, -1, -1))
        result = Filter(process, sensors, update=KalmanUpdate())(
            observations, initial=initial, actions=t64(actions), masks=torch_masks
        )
        loss = result.log_likelihood.sum() + result.means.square().sum() + result.covariances.sum()
        grads = torch.autograd.grad(loss, [m0, *observations.values()])
        return result, grads

    clean, clean_grads = run(0.0)
    dirty, dirty_grads = run(filler)
    for name in ("means", "covariances", "log_likelihood"):
        a, b = getattr(clean, name), getattr(dirty, name)
        assert torch.isfinite(b).all(), name
        assert torch.equal(a, b), name
    for a, b in zip(clean_grads, dirty_grads):
        assert torch.isfinite(b).all()
        assert torch.equal(a, b)
    # The masked entries get no gradient; the present ones do.
    for (k, _), g in zip(obs.items(), dirty_grads[1:]):
        assert (g[~torch_masks[k]] == 0).all()
        assert (g[torch_masks[k]] != 0).any()
    # And the values are those of the KF that skips the masked updates.
    means, covs, _, lls = reference_kf(system, obs, masks, actions)
    assert_matches_reference(dirty, means, covs, lls, 1e-10, "masked with filler")


def test_all_false_mask_equals_absent_modality():
    system, obs, actions, masks = _masked_problem(False)
    process, sensors = models(system)
    filt = Filter(process, sensors, update=KalmanUpdate())
    kwargs = dict(initial=initial_of(system, 4), actions=t64(actions))
    with_mask = filt(
        {k: t64(v) for k, v in obs.items()},
        masks={"s0": torch.as_tensor(masks["s0"]), "s1": torch.zeros(4, 30, dtype=torch.bool)},
        **kwargs,
    )
    absent = filt({"s0": t64(obs["s0"])}, masks={"s0": torch.as_tensor(masks["s0"])}, **kwargs)
    assert_rel_close(with_mask.means, absent.means, 1e-12, "means")
    assert_rel_close(with_mask.covariances, absent.covariances, 1e-12, "covariances")
    assert_rel_close(with_mask.log_likelihood, absent.log_likelihood, 1e-12, "log-likelihood")
    assert math.isfinite(float(with_mask.log_likelihood.sum()))
