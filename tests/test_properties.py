"""Property tests over random small linear-Gaussian systems (hypothesis, derandomised).

* the torch KF equals filterpy's KalmanFilter (through the adapter), shared and general path;
* EKF == UKF == KF on linear systems, for any admissible alpha, beta, kappa;
* every update shrinks the covariance: posterior <= prior in the Loewner order.

Systems: 1..4 states, one or two sensors of 1..3 outputs, 0..2 actions, 1..3 sequences of 1..8
steps, optional random masks (batch-wide or per sequence). Every matrix is drawn from a seed,
so a failing example is reproducible from hypothesis' report.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from _kalman_reference import assert_rel_close, random_linear_system, simulate
from hypothesis import given, settings
from hypothesis import strategies as st

from filterkit import (
    Filter,
    FilterpyKalmanFilter,
    Gaussian,
    KalmanUpdate,
    LinearMeasurementModel,
    LinearProcessModel,
    MerweScaledSigmaPoints,
    UnscentedUpdate,
)
from filterkit.registry import as_nonlinear

SETTINGS = settings(derandomize=True, max_examples=25, deadline=None)


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@st.composite
def problems(draw):
    dim = draw(st.integers(1, 4))
    obs_dims = tuple(draw(st.lists(st.integers(1, 3), min_size=1, max_size=2)))
    action_dim = draw(st.integers(0, 2))
    seed = draw(st.integers(0, 2**31 - 1))
    batch = draw(st.integers(1, 3))
    steps = draw(st.integers(1, 8))
    mask_kind = draw(st.sampled_from(["none", "batch-wide", "per-sequence"]))
    system = random_linear_system(seed, dim, obs_dims, action_dim)
    obs, actions = simulate(system, batch, steps, seed=seed + 1)
    masks = None
    if mask_kind != "none":
        rng = np.random.default_rng(seed + 2)
        rows = 1 if mask_kind == "batch-wide" else batch
        masks = {
            k: torch.as_tensor(
                np.broadcast_to(rng.random((rows, steps)) < 0.7, (batch, steps)).copy()
            )
            for k in obs
        }
    t = lambda x: torch.as_tensor(x, dtype=torch.float64)  # noqa: E731
    process = LinearProcessModel(
        t(system.A),
        noise_covariance=t(system.Q),
        control_matrix=None if system.B is None else t(system.B),
    )
    sensors = {
        k: LinearMeasurementModel(t(H), noise_covariance=t(R))
        for k, (H, R) in system.sensors.items()
    }
    initial = Gaussian(t(system.m0).expand(batch, -1), t(system.P0).expand(batch, -1, -1))
    return dict(
        process=process,
        sensors=sensors,
        observations={k: t(v) for k, v in obs.items()},
        actions=None if actions is None else t(actions),
        masks=masks,
        initial=initial,
    )


def run(filt, p):
    return filt(p["observations"], initial=p["initial"], actions=p["actions"], masks=p["masks"])


def assert_results_close(a, b, rtol, what):
    assert_rel_close(a.means, b.means, rtol, f"{what} means")
    assert_rel_close(a.covariances, b.covariances, rtol, f"{what} covariances")
    assert_rel_close(a.log_likelihood, b.log_likelihood, rtol, f"{what} log-likelihood")


@SETTINGS
@given(problems())
def test_torch_kf_equals_filterpy_kf(p):
    ours = run(Filter(p["process"], p["sensors"], update=KalmanUpdate()), p)
    general = run(
        Filter(
            as_nonlinear(p["process"]),
            {k: as_nonlinear(s) for k, s in p["sensors"].items()},
            update=KalmanUpdate(),
        ),
        p,
    )
    reference = run(FilterpyKalmanFilter(p["process"], p["sensors"]), p)
    assert_results_close(ours, reference, 1e-9, "shared/auto path vs filterpy")
    assert_results_close(general, reference, 1e-9, "general path vs filterpy")


@SETTINGS
@given(problems(), st.floats(0.05, 2.0), st.floats(0.0, 3.0), st.floats(-0.9, 3.0))
def test_ekf_equals_ukf_equals_kf_on_linear_systems(p, alpha, beta, kappa_offset):
    dim = p["process"].state_dim
    kappa = kappa_offset - dim + 1.0 if kappa_offset < 0 else kappa_offset  # dim + kappa > 0 always
    kf = run(Filter(p["process"], p["sensors"], update=KalmanUpdate()), p)
    ekf = run(
        Filter(
            as_nonlinear(p["process"]),
            {k: as_nonlinear(s) for k, s in p["sensors"].items()},
            update=KalmanUpdate(),
        ),
        p,
    )
    points = MerweScaledSigmaPoints(dim, alpha=alpha, beta=beta, kappa=kappa)
    ukf = run(Filter(p["process"], p["sensors"], update=UnscentedUpdate(points)), p)
    assert_results_close(ekf, kf, 1e-10, "ekf vs kf")
    assert_results_close(ukf, kf, 1e-9, f"ukf(alpha={alpha}, beta={beta}, kappa={kappa}) vs kf")


@SETTINGS
@given(problems(), st.sampled_from(["kf", "ekf", "ukf"]))
def test_posterior_covariance_is_below_the_prior(p, rule):
    """P_prior - P_posterior is positive semi-definite at every step (sequential fusion included).

    The tolerance, 1e-11 of the prior's largest entry (~5e4 float64 ulps), bounds the round-off
    of the Joseph form; the difference is K S K^T, so a violation beyond it is a real increase.
    """
    process, sensors = p["process"], p["sensors"]
    if rule == "ekf":
        process, sensors = as_nonlinear(process), {k: as_nonlinear(s) for k, s in sensors.items()}
    update = (
        UnscentedUpdate(MerweScaledSigmaPoints(process.state_dim, alpha=0.5, kappa=1.0))
        if rule == "ukf"
        else KalmanUpdate()
    )
    filt = Filter(process, sensors, update=update)
    belief = p["initial"]
    steps = next(iter(p["observations"].values())).shape[1]
    for t in range(steps):
        masks = None if p["masks"] is None else {k: v[:, t] for k, v in p["masks"].items()}
        prior, out = filt.step(
            belief,
            observations={k: v[:, t] for k, v in p["observations"].items()},
            masks=masks,
            action=None if p["actions"] is None else p["actions"][:, t],
        )
        posterior = out.belief
        difference = prior.covariance - posterior.covariance
        eig = torch.linalg.eigvalsh(difference)
        scale = prior.covariance.abs().amax(dim=(-1, -2))
        assert (eig.min(dim=-1).values >= -1e-11 * scale).all(), (
            f"step {t}: min eigenvalue {eig.min().item():.3e}"
        )
        # A present modality must actually reduce the uncertainty (trace strictly smaller).
        if masks is None:
            updated = torch.ones(difference.shape[0], dtype=torch.bool)
        else:
            updated = torch.stack([m for m in masks.values()]).any(dim=0)
        trace_drop = difference.diagonal(dim1=-2, dim2=-1).sum(-1)
        assert (trace_drop[updated] > 0).all()
        assert (trace_drop[~updated].abs() <= 1e-12 * scale[~updated]).all()
        belief = posterior
