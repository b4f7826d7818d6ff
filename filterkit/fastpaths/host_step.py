"""The EKF and UKF step as one casadi expression of the models' symbolic forms: the prediction and
each sensor's update with the arithmetic of the torch rules (the Joseph form and the sigma-point
transform written out), a 0/1 flag per sensor for the masks. :mod:`.host_compiled` folds it over
chunks of steps, maps it over the batch and runs it."""

from __future__ import annotations

import math

import torch

from ..sigma_points import MerweScaledSigmaPoints
from .symbolic_models import SymbolicModels


def _symmetrize(m):
    return 0.5 * (m + m.T)


def _cholesky(m):
    """Lower Cholesky factor of a symbolic SPD matrix (the textbook column order, as LAPACK's)."""
    import casadi as ca

    n = m.shape[0]
    factor = ca.SX.zeros(n, n)
    for j in range(n):
        diagonal = m[j, j] - sum(factor[j, k] ** 2 for k in range(j))
        factor[j, j] = ca.sqrt(diagonal)
        for i in range(j + 1, n):
            factor[i, j] = (m[i, j] - sum(factor[i, k] * factor[j, k] for k in range(j))) / factor[
                j, j
            ]
    return factor


def _spd_inverse_logdet(s):
    """Inverse and log-determinant of a symbolic SPD matrix, as :func:`filterkit.linalg.spd_inverse_logdet`."""
    import casadi as ca

    n = s.shape[0]
    if n <= 3:  # the adjugate over the determinant, as the torch closed forms
        det = ca.det(s)
        inverse = ca.adj(s) / det
        log_det = ca.log(det)
    else:
        factor = _cholesky(s)
        factor_inverse = ca.solve(factor, ca.SX.eye(n))
        inverse = factor_inverse.T @ factor_inverse
        log_det = 2.0 * ca.sum1(ca.log(ca.diag(factor)))
    return _symmetrize(inverse), log_det


class _SigmaPoints:
    """Merwe's points and weights of a :class:`~filterkit.sigma_points.MerweScaledSigmaPoints`."""

    def __init__(self, points: MerweScaledSigmaPoints) -> None:
        self.scale = points.dim + points.lambda_
        wm, wc = points.weights(torch.zeros((), dtype=torch.float64))
        self.wm, self.wc = wm.tolist(), wc.tolist()

    def points(self, mean, cov) -> list:
        offsets = _cholesky(self.scale * cov)  # columns of L, in the torch rule's order
        columns = [offsets[:, k] for k in range(offsets.shape[1])]
        return [mean, *(mean + c for c in columns), *(mean - c for c in columns)]

    def transform(self, propagated: list, noise):
        mean = sum(w * p for w, p in zip(self.wm, propagated))
        deviations = [p - mean for p in propagated]
        cov = sum(w * (d @ d.T) for w, d in zip(self.wc, deviations)) + noise
        return mean, cov, deviations


def _linearize(fn, point):
    """``fn(point)`` and its Jacobian at ``point``, an expression (casadi differentiates with
    respect to symbols only: a fresh one, substituted afterwards)."""
    import casadi as ca

    symbol = ca.SX.sym("at", point.shape[0])
    value = fn(symbol)
    value, jac = ca.substitute([value, ca.jacobian(value, symbol)], [symbol], [point])
    return value, jac


def _predict(kind, transition, prediction, mean, cov, noise):
    """Predicted mean and covariance (``transition``: x -> f(x, a) on casadi expressions)."""
    if kind == "ekf":
        value, jac = _linearize(transition, mean)
        return value, _symmetrize(jac @ cov @ jac.T + noise)
    points = _SigmaPoints(prediction.sigma_points)
    propagated = [transition(p) for p in points.points(mean, cov)]
    value, predicted_cov, _ = points.transform(propagated, noise)
    return value, _symmetrize(predicted_cov)


def _update(kind, update, sensor, mean, cov, observation, noise):
    """Posterior mean and covariance, log-density, innovation, S and K of one sensor's update
    (``sensor``: x -> h(x) on casadi expressions)."""
    import casadi as ca

    dim, obs_dim = mean.shape[0], observation.shape[0]
    if kind == "ekf":
        predicted, jac = _linearize(sensor, mean)
        residual = observation - predicted
        p_ht = cov @ jac.T
        innovation_cov = _symmetrize(jac @ p_ht + noise)
        inverse, log_det = _spd_inverse_logdet(innovation_cov)
        gain = p_ht @ inverse
        i_kh = ca.SX.eye(dim) - gain @ jac
        posterior_cov = _symmetrize(i_kh @ cov @ i_kh.T + gain @ noise @ gain.T)
    else:
        points = _SigmaPoints(update.sigma_points)
        sigmas = points.points(mean, cov)
        projected = [sensor(p) for p in sigmas]
        predicted, innovation_cov, dz = points.transform(projected, noise)
        innovation_cov = _symmetrize(innovation_cov)
        cross = sum(w * ((s - mean) @ d.T) for w, s, d in zip(points.wc, sigmas, dz))
        residual = observation - predicted
        inverse, log_det = _spd_inverse_logdet(innovation_cov)
        gain = cross @ inverse
        posterior_cov = _symmetrize(cov - gain @ innovation_cov @ gain.T)
    maha = residual.T @ inverse @ residual
    log_density = -0.5 * (maha + log_det + obs_dim * math.log(2.0 * math.pi))
    return mean + gain @ residual, posterior_cov, log_density, residual, innovation_cov, gain


def step_function(filt, kind: str, models: SymbolicModels):
    """The casadi step ``(state [D + D^2], inputs [n], parameters [p]) -> (state', extras)``.

    ``inputs`` = [y^1; ...; y^k; flag^1; ...; flag^k; a]; ``parameters`` = the models' constants,
    vec(Q), vec(R^1), ... (:attr:`SymbolicModels.parameters`); ``extras`` = [log-likelihood; then
    per sensor its innovation, vec(S) and vec(K)] (column-major vec, as casadi's).
    """
    import casadi as ca

    dim = filt.state_dim
    obs_dims = [h.size1_out(0) for h in models.sensors]
    state = ca.SX.sym("state", dim + dim * dim)
    inputs = ca.SX.sym("inputs", sum(obs_dims) + len(obs_dims) + models.action_dim)
    parameters = ca.SX.sym("parameters", models.parameters.shape[0])
    constants = parameters[: models.constants.numel()]
    covariances, offset = [], models.constants.numel()
    for n in models.covariances:
        covariances.append(ca.reshape(parameters[offset : offset + n.size], *n.shape))
        offset += n.size
    mean, cov = state[:dim], ca.reshape(state[dim:], dim, dim)
    action = inputs[sum(obs_dims) + len(obs_dims) :] if models.action_dim else None
    q, *rs = covariances
    mean, cov = _predict(
        kind,
        lambda x: models.transition(x, action, constants),
        filt.prediction,
        mean,
        cov,
        q,
    )
    log_lik, extras, column = 0.0, [], 0
    for i, (sensor, z, r) in enumerate(zip(models.sensors, obs_dims, rs)):
        observation = inputs[column : column + z]
        flag = inputs[sum(obs_dims) + i]
        new_mean, new_cov, log_density, residual, s, gain = _update(
            kind, filt.update, lambda x, h=sensor: h(x, constants), mean, cov, observation, r
        )
        # A masked sensor leaves the belief as it was (its diagnostics are discarded).
        mean = ca.if_else(flag, new_mean, mean)
        cov = ca.if_else(flag, new_cov, cov)
        log_lik = log_lik + ca.if_else(flag, log_density, 0.0)
        extras += [residual, ca.vec(s), ca.vec(gain)]
        column += z
    out_state = ca.vertcat(mean, ca.vec(cov))
    outputs = [out_state, ca.vertcat(log_lik, *extras)]
    return ca.Function("step", [state, inputs, parameters], outputs)
