"""Covariances stay exactly symmetric and positive definite over 10^4 steps of an ill-conditioned system.

The system: ``A = 0.5 I``, ``H = I``, ``R = I`` and a process noise ``Q`` (also the initial
covariance) with eigenvalues 1.14 and 1.31e-8 -- condition number 8.7e7 -- in a basis rotated by
about 19 degrees. ``Q = L L^T`` with ``L = [[1, 0], [0.375, 2^-13]]``: every entry of ``Q`` is
exactly representable in float32 and float32's Cholesky factorisation of it is exact, so both
dtypes filter the very same system (a rotated ``U diag(1, 1e-8) U^T`` rounded to float32 is not
even positive definite). The stored posteriors then have condition numbers 3e7..4e7.

Checked at every one of the 10^4 steps: finite, exactly symmetric (``P == P^T`` bit for bit),
eigenvalues (``eigvalsh`` in float64 of the stored covariances) positive, and the values equal an
independent float64 numpy recursion (so a filter returning, say, identity matrices cannot pass).
The KF runs through the shared path (linear models) and the general path (the same models behind
``as_nonlinear``); the EKF on a nonlinear model whose Jacobians share Q's eigenbasis (so the
ill-conditioning persists). The sequence is filtered in chunks of 250 steps, each restarted from
the previous posterior (the filter is Markov, so the values are those of one long run), which
lets a broken run stop at its first bad chunk.

In plain float32 arithmetic this system loses positive definiteness within the first 10 steps
(KF: smallest eigenvalue -8.2e-10 where float64 has 1.6e-8; EKF: -3.3e-8): the condition number
is beyond float32's 1/eps = 8.4e6, so neither the float32 arithmetic nor float32 storage of the
covariance can keep it positive definite. ``KalmanUpdate(covariance_dtype=torch.float64)`` keeps
the covariance in float64 while the means stay float32, and passes; the plain float32 cases are
kept as ``xfail(strict=True)`` on a dedicated exception to show why the option exists (they fail
the suite if they start passing, and any other assertion still fails them).
"""

from __future__ import annotations

import functools

import numpy as np
import pytest
import torch
from _kalman_reference import assert_rel_close

from filterkit import (
    Filter,
    FunctionMeasurementModel,
    FunctionProcessModel,
    Gaussian,
    KalmanUpdate,
    LinearMeasurementModel,
    LinearProcessModel,
)
from filterkit.registry import as_nonlinear

STEPS, CHUNK, BATCH = 10_000, 250, 2
L_FACTOR = np.array([[1.0, 0.0], [0.375, 2.0**-13]])
Q_ILL = L_FACTOR @ L_FACTOR.T
_EIGVALS, _EIGVECS = np.linalg.eigh(Q_ILL)
U_BIG = _EIGVECS[:, 1]  # the well-determined direction
R_EYE = np.eye(2)


class NotPositiveDefinite(AssertionError):
    """A stored covariance had a non-positive eigenvalue (or the filter's own check rejected it)."""


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    """Tiny matrices: one thread is faster, and OpenMP's two threads crawl on a shared 2-core box."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def test_the_system_is_ill_conditioned_and_exact_in_float32():
    assert _EIGVALS[1] / _EIGVALS[0] > 8e7
    assert 15 < np.degrees(np.arctan2(abs(U_BIG[1]), abs(U_BIG[0]))) < 25  # a rotated basis
    q32 = torch.as_tensor(Q_ILL, dtype=torch.float32)
    assert np.array_equal(q32.double().numpy(), Q_ILL)
    _, info = torch.linalg.cholesky_ex(q32)
    assert info.item() == 0


def observations() -> np.ndarray:
    return np.random.default_rng(0).standard_normal((BATCH, STEPS, 2))


def _nonlinear(x, u):
    return 0.1 * torch.sin(x @ u).unsqueeze(-1) * u


def build(kind: str, dtype: torch.dtype, covariance_dtype: torch.dtype | None = None) -> Filter:
    update = KalmanUpdate(covariance_dtype=covariance_dtype)
    Q, R = torch.as_tensor(Q_ILL, dtype=dtype), torch.as_tensor(R_EYE, dtype=dtype)
    eye = torch.eye(2, dtype=dtype)
    if kind == "ekf":
        u = torch.as_tensor(U_BIG, dtype=dtype)
        process = FunctionProcessModel(
            lambda x, a=None: 0.5 * x + _nonlinear(x, u), state_dim=2, noise_covariance=Q
        )
        sensor = FunctionMeasurementModel(
            lambda x: x + _nonlinear(x, u), state_dim=2, obs_dim=2, noise_covariance=R
        )
        return Filter(process, {"y": sensor}, update=update)
    process = LinearProcessModel(0.5 * eye, noise_covariance=Q)
    sensor = LinearMeasurementModel(eye, noise_covariance=R)
    if kind == "kf-general":
        process, sensor = as_nonlinear(process), as_nonlinear(sensor)
    return Filter(process, {"y": sensor}, update=update)


@functools.cache
def reference(kind: str) -> tuple[np.ndarray, np.ndarray]:
    """float64 numpy: means [B, T, 2] and covariances [B, T, 2, 2] (analytic Jacobians for the EKF)."""
    ys = observations()
    means = np.zeros((BATCH, STEPS, 2))
    covs = np.zeros((BATCH, STEPS, 2, 2))
    uu = np.outer(U_BIG, U_BIG)
    for b in range(BATCH):
        m, P = np.zeros(2), Q_ILL.copy()
        for t in range(STEPS):
            if kind == "ekf":
                s = np.sin(U_BIG @ m)
                F = 0.5 * np.eye(2) + 0.1 * np.cos(U_BIG @ m) * uu
                m = 0.5 * m + 0.1 * s * U_BIG
            else:
                F = 0.5 * np.eye(2)
                m = F @ m
            P = F @ P @ F.T + Q_ILL
            if kind == "ekf":
                H = np.eye(2) + 0.1 * np.cos(U_BIG @ m) * uu
                predicted = m + 0.1 * np.sin(U_BIG @ m) * U_BIG
            else:
                H, predicted = np.eye(2), m
            S = H @ P @ H.T + R_EYE
            K = P @ H.T @ np.linalg.inv(S)
            m = m + K @ (ys[b, t] - predicted)
            I_KH = np.eye(2) - K @ H
            P = I_KH @ P @ I_KH.T + K @ R_EYE @ K.T
            means[b, t], covs[b, t] = m, P
    return means, covs


FLOAT32_REASON = (
    "float32 arithmetic loses positive definiteness at condition number ~1e8, beyond 1/eps = 8e6 "
    "(KF: min eigenvalue -8.2e-10 vs 1.6e-8 in float64, from step 7 on; EKF: -3.3e-8 from step 2)"
)


@pytest.mark.parametrize("kind", ["kf-shared", "kf-general", "ekf"])
@pytest.mark.parametrize(
    "dtype, covariance_dtype",
    [
        (torch.float64, None),
        # float32 data, covariance arithmetic in float64 (KalmanUpdate(covariance_dtype=...)),
        # covariances stored in float32: the supported way to filter this system in float32.
        (torch.float32, torch.float64),
        # Plain float32 arithmetic cannot: kept to show why the option exists.
        pytest.param(
            torch.float32,
            None,
            marks=pytest.mark.xfail(raises=NotPositiveDefinite, strict=True, reason=FLOAT32_REASON),
        ),
    ],
    ids=["float64", "float32-with-float64-covariance-arithmetic", "float32-plain"],
)
def test_covariances_stay_symmetric_positive_definite(kind, dtype, covariance_dtype):
    filt = build(kind, dtype, covariance_dtype)
    ys = torch.as_tensor(observations(), dtype=dtype)
    ref_means, ref_covs = reference(kind)
    # Accuracy against float64 numpy, relative to the scale of the compared values: float64 keeps
    # round-off at the 1e-15 level (the recursion is contractive); float32 at its eps, 6e-8.
    rtol = 1e-10 if dtype == torch.float64 else 1e-5
    belief = Gaussian(
        torch.zeros(BATCH, 2, dtype=dtype),
        torch.as_tensor(Q_ILL, dtype=dtype).expand(BATCH, -1, -1),
    )
    smallest = np.inf
    with torch.no_grad():
        for start in range(0, STEPS, CHUNK):
            try:
                result = filt({"y": ys[:, start : start + CHUNK]}, initial=belief)
            except ValueError as err:  # the filter's own check rejected the restart covariance
                raise NotPositiveDefinite(f"step {start}: {err}") from err
            covs = result.covariances
            assert covs.dtype == (covariance_dtype or dtype) and result.means.dtype == dtype
            assert torch.isfinite(covs).all() and torch.isfinite(result.means).all()
            assert torch.equal(covs, covs.mT), (
                f"asymmetric covariance in steps {start}..{start + CHUNK}"
            )
            window = slice(start, start + CHUNK)
            assert_rel_close(covs, ref_covs[:, window], rtol, f"covariances, steps {start}..")
            assert_rel_close(result.means, ref_means[:, window], rtol, f"means, steps {start}..")
            eig = torch.linalg.eigvalsh(covs.double())
            smallest = min(smallest, eig[..., 0].min().item())
            if not bool((eig[..., 0] > 0).all()):
                bad = (eig[..., 0] <= 0).any(dim=0).nonzero()[:, 0]
                raise NotPositiveDefinite(
                    f"{kind} {dtype}: {bad.numel()} steps of {start}..{start + CHUNK} not positive definite, first at "
                    f"step {start + int(bad[0])}, smallest eigenvalue {eig[..., 0].min().item():.3e}"
                )
            belief = Gaussian(result.means[:, -1], covs[:, -1])
    # Still ill-conditioned at the end (the test exercised what it claims to).
    final = torch.linalg.eigvalsh(belief.covariance.double())
    assert (final[:, 1] / final[:, 0]).min() > 1e7
    assert smallest > 0
