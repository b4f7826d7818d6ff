"""Independent float64 numpy references for the filter tests (no filterkit code on the reference side).

* :func:`reference_kf` -- the textbook Kalman filter (standard form ``P - K S K^T``, explicit
  inverse of ``S``), one sequence at a time, skipping the updates of masked observations.
* :func:`joint_log_likelihood` -- ``log p(y_0 .. y_{T-1})`` from the dense joint Gaussian of the
  stacked observations, built from the system matrices alone (no recursion).
* :func:`random_linear_system` -- a small random stable system from a seed.
* :func:`assert_rel_close` -- elementwise closeness relative to the size of the reference.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from scipy.stats import multivariate_normal


def to_numpy(value) -> np.ndarray:
    if isinstance(value, torch.Tensor):
        return value.detach().to("cpu", torch.float64).numpy()
    return np.asarray(value, dtype=float)


def assert_rel_close(actual, expected, rtol: float, what: str = "") -> None:
    """``|actual - expected| <= rtol * max|expected|`` elementwise (relative to the tensor's scale).

    A scale floor of 1 would hide errors in small covariances, so the floor is tiny; an all-zero
    reference then requires (near) exact zeros.
    """
    a, e = to_numpy(actual), to_numpy(expected)
    assert a.shape == e.shape, f"{what}: shape {a.shape} != {e.shape}"
    assert np.all(np.isfinite(a)), f"{what}: non-finite values"
    scale = max(float(np.abs(e).max()) if e.size else 0.0, 1e-300)
    err = float(np.abs(a - e).max()) if e.size else 0.0
    assert err <= rtol * scale, f"{what}: max abs error {err:.3e} > {rtol:.1e} * scale {scale:.3e}"


@dataclass
class LinearSystem:
    """x_t = A x_{t-1} + B u_t + w, y^m_t = H_m x_t + v^m; numpy float64 matrices."""

    A: np.ndarray
    Q: np.ndarray
    sensors: dict[str, tuple[np.ndarray, np.ndarray]]  # name -> (H, R), in fusion order
    m0: np.ndarray
    P0: np.ndarray
    B: np.ndarray | None = None

    @property
    def dim(self) -> int:
        return self.A.shape[0]


def random_spd(rng: np.random.Generator, dim: int, scale: float) -> np.ndarray:
    m = rng.standard_normal((dim, dim))
    s = scale * (m @ m.T / dim + 0.3 * np.eye(dim))
    return 0.5 * (s + s.T)


def random_linear_system(
    seed: int, dim: int, obs_dims: tuple[int, ...], action_dim: int = 0
) -> LinearSystem:
    """A random system whose A has spectral radius <= 0.97; sensors named s0, s1, ..."""
    rng = np.random.default_rng(seed)
    A = rng.standard_normal((dim, dim))
    A *= rng.uniform(0.3, 0.97) / max(np.abs(np.linalg.eigvals(A)).max(), 1e-12)
    Q = random_spd(rng, dim, rng.uniform(0.05, 0.5))
    sensors = {}
    for k, dz in enumerate(obs_dims):
        sensors[f"s{k}"] = (
            rng.standard_normal((dz, dim)),
            random_spd(rng, dz, rng.uniform(0.05, 1.0)),
        )
    m0 = rng.standard_normal(dim)
    P0 = random_spd(rng, dim, rng.uniform(0.2, 2.0))
    B = rng.standard_normal((dim, action_dim)) if action_dim else None
    return LinearSystem(A, Q, sensors, m0, P0, B)


def system_from_models(process, sensors: dict, m0, P0) -> LinearSystem:
    """The matrices of filterkit's linear models (read off their buffers, as plain numpy)."""
    return LinearSystem(
        A=to_numpy(process.A),
        Q=to_numpy(process.Q),
        sensors={name: (to_numpy(s.H), to_numpy(s.R)) for name, s in sensors.items()},
        m0=to_numpy(m0),
        P0=to_numpy(P0),
        B=None if getattr(process, "B", None) is None else to_numpy(process.B),
    )


def simulate(
    system: LinearSystem, batch: int, steps: int, seed: int, with_actions: bool | None = None
):
    """Ground truth from numpy's generator: (observations {m: [B, T, Dz]}, actions [B, T, Da] | None)."""
    rng = np.random.default_rng(seed)
    dim = system.dim
    use_actions = system.B is not None if with_actions is None else with_actions
    actions = rng.standard_normal((batch, steps, system.B.shape[1])) if use_actions else None
    x = system.m0 + rng.standard_normal((batch, dim)) @ np.linalg.cholesky(system.P0).T
    obs = {name: np.zeros((batch, steps, H.shape[0])) for name, (H, _) in system.sensors.items()}
    lq = np.linalg.cholesky(system.Q)
    for t in range(steps):
        x = x @ system.A.T + rng.standard_normal((batch, dim)) @ lq.T
        if actions is not None:
            x = x + actions[:, t] @ system.B.T
        for name, (H, R) in system.sensors.items():
            obs[name][:, t] = (
                x @ H.T + rng.standard_normal((batch, H.shape[0])) @ np.linalg.cholesky(R).T
            )
    return obs, actions


def kf_predict(m, P, A, Q, B=None, u=None):
    m = A @ m + (B @ u if B is not None else 0.0)
    return m, A @ P @ A.T + Q


def kf_update(m, P, y, H, R):
    """Standard-form update; returns (mean, covariance, log N(y; H m, S))."""
    S = H @ P @ H.T + R
    K = P @ H.T @ np.linalg.inv(S)
    r = y - H @ m
    ll = multivariate_normal(mean=np.zeros(len(y)), cov=S).logpdf(r)
    return m + K @ r, P - K @ S @ K.T, float(ll)


def reference_kf(system: LinearSystem, observations: dict, masks: dict | None = None, actions=None):
    """Posterior means [B, T, D], covariances [B, T, D, D], priors [B, T, D, D] and log-likelihoods [B].

    ``observations`` {m: [B, T, Dz]} (a subset of the sensors; absent sensors never update);
    ``masks`` {m: [B, T] bool} -- false skips that modality's update at that step.
    """
    obs = {k: to_numpy(v) for k, v in observations.items()}
    msk = {
        k: (
            np.ones(v.shape[:2], bool)
            if masks is None or k not in masks
            else to_numpy(masks[k]).astype(bool)
        )
        for k, v in obs.items()
    }
    acts = None if actions is None else to_numpy(actions)
    first = next(iter(obs.values()))
    batch, steps = first.shape[:2]
    dim = system.dim
    means = np.zeros((batch, steps, dim))
    covs = np.zeros((batch, steps, dim, dim))
    priors = np.zeros((batch, steps, dim, dim))
    lls = np.zeros(batch)
    for b in range(batch):
        m, P = system.m0.copy(), system.P0.copy()
        if m.ndim == 2:
            m = m[b]
        if P.ndim == 3:
            P = P[b]
        for t in range(steps):
            m, P = kf_predict(
                m, P, system.A, system.Q, system.B, None if acts is None else acts[b, t]
            )
            priors[b, t] = P
            for name, (H, R) in system.sensors.items():
                if name in obs and msk[name][b, t]:
                    m, P, ll = kf_update(m, P, obs[name][b, t], H, R)
                    lls[b] += ll
            means[b, t], covs[b, t] = m, P
    return means, covs, priors, lls


def joint_log_likelihood(
    system: LinearSystem, observations: dict, masks: dict | None = None, actions=None, b: int = 0
):
    """``log p(observed y's)`` of sequence ``b`` from the dense joint Gaussian (masked entries dropped).

    With ``X = [x_0 .. x_{T-1}]`` stacked, ``x_t = A^{t+1} x_{-1} + sum_{k<=t} A^{t-k} (B u_k + w_k)``,
    so ``X = M0 x_{-1} + Mw W + c`` with block matrices ``M0[t] = A^{t+1}``, ``Mw[t, k] = A^{t-k}``
    (k <= t). The stacked observations are ``Y = Hbig X + V``; their mean and covariance follow,
    and the masked entries are marginalised out by deleting their rows and columns.
    """
    obs = {k: to_numpy(v)[b] for k, v in observations.items()}
    steps = next(iter(obs.values())).shape[0]
    dim = system.dim
    A = system.A
    powers = [np.eye(dim)]
    for _ in range(steps):
        powers.append(A @ powers[-1])
    M0 = np.vstack([powers[t + 1] for t in range(steps)])
    Mw = np.zeros((steps * dim, steps * dim))
    for t in range(steps):
        for k in range(t + 1):
            Mw[t * dim : (t + 1) * dim, k * dim : (k + 1) * dim] = powers[t - k]
    drive = np.zeros(steps * dim)
    if actions is not None:
        u = to_numpy(actions)[b]
        drive = Mw @ np.concatenate([system.B @ u[k] for k in range(steps)])
    m0 = system.m0 if system.m0.ndim == 1 else system.m0[b]
    P0 = system.P0 if system.P0.ndim == 2 else system.P0[b]
    mean_x = M0 @ m0 + drive
    cov_x = M0 @ P0 @ M0.T + Mw @ np.kron(np.eye(steps), system.Q) @ Mw.T
    rows, noise_blocks, values, keep = [], [], [], []
    for t in range(steps):
        for name, (H, R) in system.sensors.items():
            if name not in obs:
                continue
            block = np.zeros((H.shape[0], steps * dim))
            block[:, t * dim : (t + 1) * dim] = H
            rows.append(block)
            noise_blocks.append(R)
            values.append(obs[name][t])
            present = (
                True if masks is None or name not in masks else bool(to_numpy(masks[name])[b, t])
            )
            keep.extend([present] * H.shape[0])
    Hbig = np.vstack(rows)
    Rbig = np.zeros((Hbig.shape[0], Hbig.shape[0]))
    i = 0
    for R in noise_blocks:
        Rbig[i : i + R.shape[0], i : i + R.shape[0]] = R
        i += R.shape[0]
    y = np.concatenate(values)
    mean_y = Hbig @ mean_x
    cov_y = Hbig @ cov_x @ Hbig.T + Rbig
    keep = np.array(keep)
    if not keep.any():
        return 0.0
    sub = cov_y[np.ix_(keep, keep)]
    return float(multivariate_normal(mean=mean_y[keep], cov=0.5 * (sub + sub.T)).logpdf(y[keep]))
