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
The KF and the UKF run through the shared-covariance path (linear models) and the general path
(the KF: the same models behind ``as_nonlinear``; the UKF: a nonlinear model); the EKF and the
UKF on a nonlinear model whose Jacobians share Q's eigenbasis (so the ill-conditioning persists).
The sequence is filtered in chunks of 250 steps, each restarted from the previous posterior (the
filter is Markov, so the values are those of one long run, up to the rounding of the restart to
the data's dtype), which lets a broken run stop at its first bad chunk.

In plain float32 arithmetic this system loses positive definiteness within the first 10 steps
(KF: smallest eigenvalue -8.2e-10 where float64 has 1.6e-8; EKF: -3.3e-8): the condition number
is beyond float32's 1/eps = 8.4e6. So the Gaussian rules' default for float32 data is float64
covariance arithmetic (``covariance_dtype=None``): the filter carries the covariance in float64
from step to step and returns it, like the means, in float32. The plain float32 cases
(``covariance_dtype=torch.float32``) are kept as ``xfail(strict=True)`` on a dedicated exception
to show why the default is what it is (they fail the suite if they start passing, and any other
assertion still fails them).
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
    MerweScaledSigmaPoints,
    UnscentedUpdate,
)
from filterkit.fastpaths.shared_covariance import can_share_covariance
from filterkit.registry import as_nonlinear
from filterkit.result import FilterResult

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
    """``kind``: ``{kf,ukf}-shared`` (linear models), ``kf-general`` (the same behind
    ``as_nonlinear``), ``ekf`` or ``ukf`` (the nonlinear models)."""
    if kind.startswith("ukf"):
        update = UnscentedUpdate(MerweScaledSigmaPoints(2), covariance_dtype=covariance_dtype)
    else:
        update = KalmanUpdate(covariance_dtype=covariance_dtype)
    Q, R = torch.as_tensor(Q_ILL, dtype=dtype), torch.as_tensor(R_EYE, dtype=dtype)
    eye = torch.eye(2, dtype=dtype)
    if kind in ("ekf", "ukf"):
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


def _f(x: np.ndarray) -> np.ndarray:
    """The nonlinear transition on rows [..., 2]."""
    return 0.5 * x + 0.1 * np.sin(x @ U_BIG)[..., None] * U_BIG


def _h(x: np.ndarray) -> np.ndarray:
    """The nonlinear measurement on rows [..., 2]."""
    return x + 0.1 * np.sin(x @ U_BIG)[..., None] * U_BIG


def _ukf_reference() -> tuple[np.ndarray, np.ndarray]:
    """float64 numpy UKF (Merwe alpha=1, beta=2, kappa=0 on n=2: lambda=0, weights 0 | 2 for the
    centre, 1/4 for the others), vectorised over the batch."""
    ys = observations()
    wm = np.array([0.0, 0.25, 0.25, 0.25, 0.25])
    wc = np.array([2.0, 0.25, 0.25, 0.25, 0.25])
    means, covs = np.zeros((BATCH, STEPS, 2)), np.zeros((BATCH, STEPS, 2, 2))

    def sigma(m, P):
        L = np.linalg.cholesky(2.0 * P)  # (n + lambda) P, columns are the offsets
        cols = np.swapaxes(L, -1, -2)
        return np.concatenate([m[:, None], m[:, None] + cols, m[:, None] - cols], axis=1)

    def moments(points):
        mean = np.einsum("s,bsd->bd", wm, points)
        dev = points - mean[:, None]
        return mean, np.einsum("s,bsi,bsj->bij", wc, dev, dev), dev

    m, P = np.zeros((BATCH, 2)), np.broadcast_to(Q_ILL, (BATCH, 2, 2)).copy()
    for t in range(STEPS):
        m, P, _ = moments(_f(sigma(m, P)))
        P = P + Q_ILL
        points = sigma(m, P)
        zhat, S, dz = moments(_h(points))
        S = S + R_EYE
        cross = np.einsum("s,bsi,bsj->bij", wc, points - m[:, None], dz)
        K = cross @ np.linalg.inv(S)
        m = m + np.einsum("bij,bj->bi", K, ys[:, t] - zhat)
        P = P - K @ S @ np.swapaxes(K, -1, -2)
        means[:, t], covs[:, t] = m, P
    return means, covs


@functools.cache
def reference(kind: str) -> tuple[np.ndarray, np.ndarray]:
    """float64 numpy: means [B, T, 2] and covariances [B, T, 2, 2] (analytic Jacobians for the EKF).

    The UKF on linear models is exact, so ``ukf-shared`` has the KF's reference."""
    if kind == "ukf":
        return _ukf_reference()
    ys = observations()
    means, covs = np.zeros((BATCH, STEPS, 2)), np.zeros((BATCH, STEPS, 2, 2))
    uu, eye = np.outer(U_BIG, U_BIG), np.eye(2)
    m, P = np.zeros((BATCH, 2)), np.broadcast_to(Q_ILL, (BATCH, 2, 2)).copy()
    for t in range(STEPS):  # vectorised over the batch
        if kind == "ekf":
            F = 0.5 * eye + 0.1 * np.cos(m @ U_BIG)[:, None, None] * uu
            m = _f(m)
        else:
            F = np.broadcast_to(0.5 * eye, (BATCH, 2, 2))
            m = 0.5 * m
        P = F @ P @ np.swapaxes(F, -1, -2) + Q_ILL
        if kind == "ekf":
            H = eye + 0.1 * np.cos(m @ U_BIG)[:, None, None] * uu
            predicted = _h(m)
        else:
            H, predicted = np.broadcast_to(eye, (BATCH, 2, 2)), m
        Ht = np.swapaxes(H, -1, -2)
        K = P @ Ht @ np.linalg.inv(H @ P @ Ht + R_EYE)
        m = m + np.einsum("bij,bj->bi", K, ys[:, t] - predicted)
        I_KH = eye - K @ H
        P = I_KH @ P @ np.swapaxes(I_KH, -1, -2) + K @ R_EYE @ np.swapaxes(K, -1, -2)
        means[:, t], covs[:, t] = m, P
    return means, covs


FLOAT32_REASON = (
    "float32 arithmetic loses positive definiteness at condition number ~1e8, beyond 1/eps = 8e6 "
    "(KF: min eigenvalue -8.2e-10 vs 1.6e-8 in float64, from step 7 on; EKF: -3.3e-8 from step 2)"
)


def _cases() -> list:
    """(kind, dtype, covariance_dtype) for every kind: float64; float32 with the rules' default
    (covariance arithmetic in float64, results in float32); plain float32 arithmetic, which
    cannot keep this system positive definite (kept to show why the default is what it is)."""
    cases = []
    for kind in ("kf-shared", "ukf-shared", "kf-general", "ekf", "ukf"):
        # The general path is a Python loop of 10^4 steps (~1 ms each, several under load): its
        # float64 runs, which test nothing the float32 ones do not, go to the slow suite.
        slow = () if kind.endswith("-shared") else (pytest.mark.slow,)
        cases += [
            pytest.param(kind, torch.float64, None, marks=slow, id=f"float64-{kind}"),
            pytest.param(kind, torch.float32, None, id=f"float32-{kind}"),
            pytest.param(
                kind,
                torch.float32,
                torch.float32,
                marks=pytest.mark.xfail(
                    raises=NotPositiveDefinite, strict=True, reason=FLOAT32_REASON
                ),
                id=f"float32-plain-arithmetic-{kind}",
            ),
        ]
    return cases


@pytest.mark.parametrize("kind, dtype, covariance_dtype", _cases())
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
    masks = {"y": torch.ones(BATCH, CHUNK, dtype=torch.bool)}
    assert can_share_covariance(filt, belief, masks) == kind.endswith("-shared")
    smallest = np.inf
    with torch.no_grad():
        for start in range(0, STEPS, CHUNK):
            try:
                result = filt({"y": ys[:, start : start + CHUNK]}, initial=belief)
            # The filter's own check rejected the restart covariance (ValueError), or a sigma-point
            # factorisation failed on an indefinite one (LinAlgError, on the shared path).
            except (ValueError, torch.linalg.LinAlgError) as err:
                raise NotPositiveDefinite(f"step {start}: {err}") from err
            covs = result.covariances
            assert covs.dtype == dtype and result.means.dtype == dtype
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


def _rotated_ill_conditioned(path: str) -> tuple[Filter, dict, Gaussian]:
    """float32 data; Q = [[1, 1], [1, 1 + 2^-23]] (exact in float32, eigenvalues 2 and 6e-8 in a
    basis at 45 degrees): the float64 posteriors (condition numbers up to 3.3e7) are positive
    definite, but some round to indefinite float32 matrices."""
    q = torch.tensor([[1.0, 1.0], [1.0, 1.0 + 2.0**-23]], dtype=torch.float32)
    eye = torch.eye(2)
    filt = Filter(
        LinearProcessModel(0.5 * eye, noise_covariance=q),
        {"y": LinearMeasurementModel(eye, noise_covariance=eye)},
        update=KalmanUpdate(),
        path=path,
    )
    gen = torch.Generator().manual_seed(0)
    ys = {"y": torch.randn(BATCH, STEPS, 2, generator=gen)}
    masks = {"y": torch.rand(1, STEPS, generator=gen).expand(BATCH, STEPS) < 0.9}
    return filt, dict(observations=ys, masks=masks), Gaussian(torch.zeros(BATCH, 2), q)


@pytest.mark.parametrize("path", ["shared", "torch"])
def test_float32_results_come_with_a_factor_a_user_can_use(path):
    """The returned float32 covariances of this run cannot all be factored; ``scale_tril`` (factored
    in float64, then rounded) can, at every one of the 10^4 steps, and it is the float64
    covariance's factor to float32 precision."""
    filt, run, initial = _rotated_ill_conditioned(path)
    with torch.no_grad():
        result = filt(run["observations"], initial=initial, masks=run["masks"])
    _, info = torch.linalg.cholesky_ex(result.covariances)
    assert (info != 0).sum() > 50  # the problem this solves is real here (0.7% of the steps)
    factor = result.scale_tril
    assert factor.dtype == torch.float32 and factor.shape == result.covariances.shape
    assert torch.equal(factor, factor.tril())
    assert bool((factor.diagonal(dim1=-2, dim2=-1) > 0).all())
    precise = result.precise_covariances
    assert precise.dtype == torch.float64
    rebuilt = factor.double() @ factor.double().mT
    scale = precise.abs().amax(dim=(-1, -2), keepdim=True)
    assert float(((rebuilt - precise).abs() / scale).max()) < 1e-6
    # What a user does with it: a float32 distribution whose samples have the right spread.
    torch.distributions.MultivariateNormal(result.means[:, -1], scale_tril=factor[:, -1])


def test_scale_tril_factors_float64_results_exactly_and_names_a_singular_step():
    filt = build("kf-general", torch.float64)
    ys = torch.as_tensor(observations()[:, :30], dtype=torch.float64)
    initial = Gaussian(torch.zeros(BATCH, 2, dtype=torch.float64), torch.as_tensor(Q_ILL))
    with torch.no_grad():
        result = filt({"y": ys}, initial=initial)
    assert result.precise_covariances is None  # float64 data: nothing more precise was kept
    assert torch.equal(result.scale_tril, torch.linalg.cholesky(result.covariances))
    singular = FilterResult(
        means=torch.zeros(1, 3, 2, dtype=torch.float64),
        covariances=torch.zeros(1, 3, 2, 2, dtype=torch.float64)
        + torch.eye(2) * torch.tensor([1.0, 1.0, 0.0], dtype=torch.float64).reshape(1, 3, 1, 1),
        step_time_s=0.0,
    )
    with pytest.raises(ValueError, match="not at sequence 0, step 2"):
        singular.scale_tril
