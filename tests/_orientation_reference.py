"""Independent float64 numpy references of the BROAD orientation filters (no filterkit code on the reference side).

Quaternions are (w, x, y, z) arrays; every recursion runs one sequence at a time in plain loops.

* :func:`reference_mekf` -- the textbook multiplicative EKF: gyroscope strapdown prediction of the
  nominal quaternion and bias, error covariance ``F P F^T + Q``; accelerometer and (heading-only)
  magnetometer updates with the adaptive R, Joseph form, injection and the reset
  ``P <- G P G^T``, ``G = I - skew(δθ / 2)``.
* :func:`reference_ensemble` -- the ensemble filters on member errors around a nominal quaternion:
  the perturbed-observation EnKF (``"denkf"``) and the per-axis weighting (``"weighting"``). The
  random numbers are torch's, drawn from the same generator in the order the filter documents
  (initial errors; per step the gyroscope noise, the bias noise, then each modality's
  perturbations), so that the values can be compared, not only their statistics.
"""

from __future__ import annotations

import numpy as np
import torch

GRAVITY = 9.81


# ---------------------------------------------------------------------------------------- quaternions


def qmul(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Hamilton product of [..., 4] arrays."""
    pw, pv, qw, qv = p[..., :1], p[..., 1:], q[..., :1], q[..., 1:]
    w = pw * qw - (pv * qv).sum(-1, keepdims=True)
    return np.concatenate([w, pw * qv + qw * pv + np.cross(pv, qv)], -1)


def qexp(v: np.ndarray) -> np.ndarray:
    """Unit quaternion of rotation vectors [..., 3]."""
    angle = np.linalg.norm(v, axis=-1, keepdims=True)
    safe = np.where(angle > 0, angle, 1.0)
    ratio = np.where(angle > 1e-8, np.sin(0.5 * safe) / safe, 0.5 - angle**2 / 48.0)
    return np.concatenate([np.cos(0.5 * angle), ratio * v], -1)


def qlog(q: np.ndarray) -> np.ndarray:
    """Rotation vectors [..., 3] of unit quaternions (w >= 0 representative)."""
    q = np.where(q[..., :1] < 0, -q, q)
    u = q[..., 1:]
    norm = np.linalg.norm(u, axis=-1, keepdims=True)
    safe = np.where(norm > 0, norm, 1.0)
    scale = np.where(norm > 1e-8, 2.0 * np.arctan2(safe, q[..., :1]) / safe, 2.0 / q[..., :1])
    return scale * u


def qnormalize(q: np.ndarray) -> np.ndarray:
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrix [3, 3] of one unit quaternion (sensor to earth)."""
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def in_sensor_frame(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """An earth-frame vector ``v`` [..., 3] in the sensor frame of ``q`` [..., 4]: ``R(q)^T v``."""
    return np.einsum("...ji,...j->...i", np.vectorize(matrix, signature="(4)->(3,3)")(q), v)


def skew(v: np.ndarray) -> np.ndarray:
    x, y, z = v
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


# ---------------------------------------------------------------------------------------- noise


def acc_variance(z: np.ndarray, noise: float, adapt: float) -> float:
    """σ_a² (1 + κ_a (|a| - g)²)."""
    return noise**2 * (1.0 + adapt * (np.linalg.norm(z) - GRAVITY) ** 2)


def mag_variance(
    z: np.ndarray, up: np.ndarray, ref: np.ndarray, noise: float, adapt: float
) -> float:
    """σ_m² (1 + κ_m ((|m| - |B|)² + (|B| Δdip)²)) with the dip of ``z`` against the vertical ``up``."""
    ref_norm = np.linalg.norm(ref)
    norm = max(np.linalg.norm(z), 1e-9)
    dip = np.arcsin(np.clip(-(z @ up) / norm, -1.0, 1.0))
    ref_dip = np.arcsin(np.clip(-ref[2] / ref_norm, -1.0, 1.0))
    return noise**2 * (1.0 + adapt * ((norm - ref_norm) ** 2 + (ref_norm * (dip - ref_dip)) ** 2))


# ---------------------------------------------------------------------------------------- MEKF


def reference_mekf(
    acc: np.ndarray,
    mag: np.ndarray,
    gyr: np.ndarray,
    masks: dict[str, np.ndarray],
    scales: dict[str, np.ndarray],
    mean: np.ndarray,
    cov: np.ndarray,
    ref: np.ndarray,
    params: dict[str, float],
    dt: float,
) -> tuple[np.ndarray, np.ndarray, float]:
    """One sequence [T, 3] of the MEKF with bias (d = 6): means [T, 7], covariances [T, 6, 6] and
    the summed log-likelihood of the innovations. ``scales`` {m: [T]} multiply the adaptive R."""
    q, b, p = mean[:4].copy(), mean[4:].copy(), cov.copy()
    eye3, eye6 = np.eye(3), np.eye(6)
    q_noise = np.diag([params["gyro_noise"] ** 2 * dt] * 3 + [params["bias_noise"] ** 2 * dt] * 3)
    means, covs, log_lik = [], [], 0.0
    for t in range(gyr.shape[0]):
        dq = qexp((gyr[t] - b) * dt)
        q = qmul(q, dq)
        f = np.zeros((6, 6))
        f[:3, :3], f[:3, 3:], f[3:, 3:] = matrix(dq).T, -dt * eye3, eye3
        p = f @ p @ f.T + q_noise
        for name, z in (("acc", acc[t]), ("mag", mag[t])):
            if not masks[name][t]:
                continue
            up = in_sensor_frame(q, np.array([0.0, 0.0, 1.0]))
            if name == "acc":
                h = GRAVITY * up
                jac = skew(h)
                var = acc_variance(z, params["acc_noise"], params["acc_adapt"])
            else:
                h = in_sensor_frame(q, ref)
                jac = skew(h) @ np.outer(up, up)  # heading only
                var = mag_variance(z, up, ref, params["mag_noise"], params["mag_adapt"])
            noise = var * scales[name][t] * eye3
            big_h = np.concatenate([jac, np.zeros((3, 3))], 1)
            s = big_h @ p @ big_h.T + noise
            gain = p @ big_h.T @ np.linalg.inv(s)
            residual = z - h
            delta = gain @ residual
            i_kh = eye6 - gain @ big_h
            p = i_kh @ p @ i_kh.T + gain @ noise @ gain.T
            g = eye6.copy()
            g[:3, :3] -= skew(0.5 * delta[:3])
            p = g @ p @ g.T
            q = qnormalize(qmul(q, qexp(delta[:3])))
            b = b + delta[3:]
            log_lik += -0.5 * (
                residual @ np.linalg.solve(s, residual)
                + np.log(np.linalg.det(s))
                + 3 * np.log(2 * np.pi)
            )
        means.append(np.concatenate([q, b]))
        covs.append(p.copy())
    return np.array(means), np.array(covs), log_lik


# ---------------------------------------------------------------------------------------- ensembles


def _tilt_heading_basis(up: np.ndarray) -> np.ndarray:
    helper = np.zeros(3)
    helper[np.argmin(np.abs(up))] = 1.0
    t1 = np.cross(up, helper)
    t1 /= np.linalg.norm(t1)
    return np.stack([t1, np.cross(up, t1), up], -1)


def reference_ensemble(
    kind: str,
    acc: np.ndarray,
    mag: np.ndarray,
    gyr: np.ndarray,
    masks: dict[str, np.ndarray],
    scales: dict[str, np.ndarray],
    mean: np.ndarray,
    cov: np.ndarray,
    ref: np.ndarray,
    params: dict[str, float],
    dt: float,
    size: int,
    generator: torch.Generator,
    correction=None,
) -> np.ndarray:
    """Means [B, T, 7] of the ensemble filter ``kind`` ("denkf" or "weighting") on B sequences.

    Members are ``q̄ exp(δ_e)`` with biases ``b_e``; the deviations are re-centred after every
    change (``q̄ <- q̄ exp(mean δ)``, ``δ <- δ - mean δ``). ``correction(name, context [B, F + 3])
    -> [B]`` is the weighting's learned score correction (its network; the features go first in
    the context: ``features`` is ``scales["features"]`` [B, T, F]).
    """

    def randn(*shape: int) -> np.ndarray:
        return torch.randn(*shape, dtype=torch.float64, generator=generator).numpy()

    batch, steps = gyr.shape[:2]
    draws = randn(batch, size, 6) @ np.linalg.cholesky(cov).transpose(0, 2, 1)
    q_bar = qnormalize(mean[:, :4])
    bias = draws[..., 3:] + mean[:, None, 4:]
    delta = draws[..., :3]

    def centre(q_bar: np.ndarray, delta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        shift = delta.mean(1)
        return qnormalize(qmul(q_bar, qexp(shift))), delta - shift[:, None]

    q_bar, delta = centre(q_bar, delta)
    gyro_std = params["gyro_noise"] * np.sqrt(dt)
    bias_std = params["bias_noise"] * np.sqrt(dt)
    e_z = np.array([0.0, 0.0, 1.0])
    means = np.zeros((batch, steps, 7))
    for t in range(steps):
        rate = gyr[:, t, None, :] - bias
        members = qmul(
            qmul(q_bar[:, None], qexp(delta)), qexp(rate * dt + gyro_std * randn(batch, size, 3))
        )
        nominal = qmul(q_bar, qexp(rate.mean(1) * dt))  # the mean bias before its random walk
        bias = bias + bias_std * randn(batch, size, 3)
        delta = qlog(qmul(nominal[:, None] * np.array([1.0, -1.0, -1.0, -1.0]), members))
        q_bar, delta = centre(nominal, delta)
        z = {"acc": acc[:, t], "mag": mag[:, t]}

        def variance(name: str, q_bar: np.ndarray) -> np.ndarray:
            out = np.zeros(batch)
            for i in range(batch):
                if name == "acc":
                    out[i] = acc_variance(z["acc"][i], params["acc_noise"], params["acc_adapt"])
                else:
                    up = in_sensor_frame(q_bar[i], e_z)
                    out[i] = mag_variance(
                        z["mag"][i], up, ref[i], params["mag_noise"], params["mag_adapt"]
                    )
            return out * scales[name][:, t]

        def readings(name: str, q_bar: np.ndarray, delta: np.ndarray) -> np.ndarray:
            if name == "acc":
                return in_sensor_frame(qmul(q_bar[:, None], qexp(delta)), GRAVITY * e_z)
            k = in_sensor_frame(q_bar, e_z)[:, None]
            heading = k * (delta * k).sum(-1, keepdims=True)
            return in_sensor_frame(qmul(q_bar[:, None], qexp(heading)), ref[:, None])

        if kind == "denkf":
            for name in ("acc", "mag"):
                var = variance(name, q_bar)  # at the current nominal: the updates are sequential
                predicted = readings(name, q_bar, delta)
                perturbed = z[name][:, None] + np.sqrt(var)[:, None, None] * randn(batch, size, 3)
                state = np.concatenate([delta, bias], -1)
                a = (state - state.mean(1, keepdims=True)) / np.sqrt(size - 1)
                ha = (predicted - predicted.mean(1, keepdims=True)) / np.sqrt(size - 1)
                for i in range(batch):
                    if not masks[name][i, t]:
                        continue
                    gain = a[i].T @ ha[i] @ np.linalg.inv(ha[i].T @ ha[i] + var[i] * np.eye(3))
                    change = (perturbed[i] - predicted[i]) @ gain.T
                    delta[i] += change[:, :3]
                    bias[i] += change[:, 3:]
                q_bar, delta = centre(q_bar, delta)
        else:
            k = in_sensor_frame(q_bar, e_z)
            basis = np.stack([_tilt_heading_basis(k[i]) for i in range(batch)])
            var = {name: variance(name, q_bar) for name in ("acc", "mag")}
            lifts = {}
            for name in ("acc", "mag"):
                predicted = readings(name, q_bar, delta)
                target = z[name][:, None] + np.sqrt(var[name])[:, None, None] * randn(
                    batch, size, 3
                )
                if name == "mag":
                    kk = k[:, None]
                    predicted = predicted - kk * (predicted * kk).sum(-1, keepdims=True)
                    target = target - kk * (target * kk).sum(-1, keepdims=True)
                    sine = (np.cross(target, predicted) * kk).sum(-1, keepdims=True)
                    lift = np.arctan2(sine, (target * predicted).sum(-1, keepdims=True)) * kk
                else:
                    axis = np.cross(target, predicted)
                    sine = np.linalg.norm(axis, axis=-1, keepdims=True)
                    angle = np.arctan2(sine, (target * predicted).sum(-1, keepdims=True))
                    lift = axis * angle / np.maximum(sine, 1e-12)
                lifts[name] = lift @ basis
            horizontal = np.linalg.norm(ref[:, :2], axis=-1)
            obs_var = np.stack(
                [var["acc"] / GRAVITY**2, var["acc"] / GRAVITY**2, var["mag"] / horizontal**2], -1
            )
            prior_var = (delta @ basis).var(axis=1, ddof=1) + 1e-12
            lift = np.stack([lifts["acc"][..., 0], lifts["acc"][..., 1], lifts["mag"][..., 2]], -1)
            alpha = np.zeros((batch, 3))
            for index, name in ((0, "acc"), (1, "acc"), (2, "mag")):
                log_p, log_o = np.log(prior_var[:, index]), np.log(obs_var[:, index])
                context = np.concatenate(
                    [
                        scales["features"][:, t],
                        log_p[:, None],
                        log_o[:, None],
                        100 * np.abs(lift.mean(1)[:, index : index + 1]),
                    ],
                    -1,
                )
                score = log_p - log_o + (0.0 if correction is None else correction(name, context))
                alpha[:, index] = 1.0 / (1.0 + np.exp(-score))
            alpha *= np.stack([masks["acc"][:, t], masks["acc"][:, t], masks["mag"][:, t]], -1)
            change = (alpha[:, None] * lift) @ basis.transpose(0, 2, 1)
            for i in range(batch):
                c = delta[i] - delta[i].mean(0)
                d_b = bias[i] - bias[i].mean(0)
                regression = (d_b.T @ c) @ np.linalg.inv(c.T @ c + 1e-12 * (size - 1) * np.eye(3))
                bias[i] += change[i] @ regression.T
            q_bar, delta = centre(q_bar, delta + change)
        means[:, t] = np.concatenate([q_bar, bias.mean(1)], -1)
    return means
