"""Gaussian filters when the whole batch shares one linear model: one covariance recursion for all.

With linear models, constant noise, one initial covariance and the same mask pattern for every
sequence, the covariances and gains do not depend on the data. So:

1. the covariance recursion runs once for the batch and stops recomputing once it has reached
   its steady state (the posterior covariance no longer changes beyond round-off). Where nothing
   needs a gradient through it, it is the Kalman filter's arithmetic evaluated by casadi on the
   host, a chunk of steps per call (:mod:`filterkit.riccati`); otherwise the filter's own
   prediction and update rules run on a batch of one, differentiably;
2. each step's posterior mean is an affine map of the previous one,
   ``m_t = T_t m_{t-1} + sum_m G_t^m y_t^m + L_t B a_t``, whose data terms are computed for all
   steps in one batched product; the recursion itself is a prefix scan (small batches) or one
   product per step up to the steady state and closed-form chunks after it (large batches);
3. innovations and the log-likelihood are evaluated for all steps at once afterwards.

Time leads inside ([T, B, ...]), so each step's block is contiguous. The numbers are those of the
general path (to round-off). Both the Kalman rule and the unscented rule qualify: the unscented
transform is exact for linear models, so both rules' covariances are the Kalman filter's.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping

import numpy as np
import torch
from torch import Tensor

from . import riccati
from .beliefs import Gaussian
from .linalg import covariance_work_dtype, spd_inverse_logdet
from .prediction import LinearizedPrediction, UnscentedPrediction
from .result import FilterResult
from .updates.base import masked_observation
from .updates.kalman import KalmanUpdate
from .updates.unscented import UnscentedUpdate

# Relative change of the posterior covariance below which the recursion counts as converged:
# a few units in the last place, so reusing the steady-state gain changes nothing measurable.
_STEADY_RTOL = 16.0
# Convergence is tested every few steps only: each test reads a value back to the host.
_STEADY_CHECK_EVERY = 8
# Batch x state size up to which the mean recursion runs as a prefix scan rather than a loop.
_SCAN_MAX_WIDTH = 256
# Steps per closed-form chunk of a constant mean map (a [K D, K D] Toeplitz product each).
_CHUNK_STEPS = 16


SHARED_RULES = ((KalmanUpdate, LinearizedPrediction), (UnscentedUpdate, UnscentedPrediction))


def can_share_covariance(filt, belief, masks: Mapping[str, Tensor]) -> bool:
    """True when the fast path gives the general path's numbers (checked once, at the boundary).

    That needs a Gaussian rule whose covariance recursion cannot depend on the data: the Kalman
    rule or the unscented rule (whose transform is exact for linear models) over linear models,
    one initial covariance and the same mask pattern for the whole batch.
    """
    if (type(filt.update), type(filt.prediction)) not in SHARED_RULES:
        return False
    if not isinstance(belief, Gaussian) or not filt.process_model.is_linear:
        return False
    if not all(sensor.is_linear for sensor in filt.sensors.values()):
        return False
    cov = belief.covariance
    if not (cov.stride(0) == 0 or bool((cov == cov[:1]).all())):
        return False
    return all(bool((mask == mask[:1]).all()) for mask in masks.values())


class _SharedRecursion:
    """The data-independent half: covariances, gains and the affine mean maps of every step.

    It runs the filter's own prediction and update rules on a batch of one, about a zero mean
    (with linear models the covariance does not depend on the mean), and reads the gains back.
    """

    def __init__(
        self, filt, reference: Tensor, obs_names: list[str], action: Tensor | None
    ) -> None:
        process = filt.process_model
        self.dim = process.state_dim
        self.filt, self.action = filt, action
        self.zero = torch.zeros(1, self.dim, dtype=reference.dtype, device=reference.device)
        self.transition = process.jacobian(self.zero, action)[0]
        self.control = process.B if getattr(process, "B", None) is not None else None
        self.sensors = {name: filt.sensors[name] for name in obs_names}
        self.obs_matrix = {name: s.jacobian(self.zero)[0] for name, s in self.sensors.items()}
        self.eye = torch.eye(self.dim, dtype=reference.dtype, device=reference.device)

    def step(self, cov: Tensor, present: tuple[bool, ...]) -> dict:
        """One step from the posterior covariance [1, D, D]; ``present`` says which sensors update."""
        filt = self.filt
        cov = filt.prediction(Gaussian(self.zero, cov), filt.process_model, self.action).covariance
        A = self.transition
        mean_map, control_map = A, self.eye
        obs_maps: dict[str, Tensor] = {}
        gains: dict[str, Tensor] = {}
        innovation_covs: dict[str, Tensor] = {}
        for (name, H), here in zip(self.obs_matrix.items(), present):
            if not here:
                continue
            posterior, gain, innovation_cov = filt.update.covariance_update(
                Gaussian(self.zero, cov), self.sensors[name], modality=name
            )
            cov = posterior.covariance
            gain = gain[0]
            contraction = self.eye - gain @ H
            mean_map, control_map = contraction @ mean_map, contraction @ control_map
            obs_maps = {k: contraction @ v for k, v in obs_maps.items()}
            obs_maps[name] = gain
            gains[name], innovation_covs[name] = gain, innovation_cov[0]
        return {
            "cov": cov,
            "mean_map": mean_map,
            "control_map": control_map,
            "obs_maps": obs_maps,
            "gains": gains,
            "innovation_covs": innovation_covs,
        }


def _stack_per_sensor(
    records: list[dict], key: str, name: str, shape: tuple[int, int], fill: float
) -> Tensor:
    """[T, *shape]: the per-step matrices of ``name`` under ``key``, ``fill`` where it was absent."""
    like = records[0]["cov"]
    blank = torch.full(shape, fill, dtype=like.dtype, device=like.device)
    return torch.stack([r[key].get(name, blank) for r in records])


def _torch_recursion(
    recursion: _SharedRecursion,
    initial_covariance: Tensor,
    pattern: list[tuple[bool, ...]],
    steady_tolerance: float,
) -> dict:
    """The recursion as the rules' own torch operators on a batch of one (differentiable).

    Returns {"covariances", "mean_maps", "control_maps": [T, D, D]; "gains", "innovation_covs",
    "obs_maps": {sensor: [T, ...]}}, in the rules' covariance precision, and "constant_from", the
    first step from which every record is the same (T if none).
    """
    records: list[dict] = []
    cov = initial_covariance
    steady: dict | None = None
    constant_from = len(pattern)
    for t in range(len(pattern)):
        if steady is not None and pattern[t] == pattern[t - 1]:
            constant_from = min(constant_from, t - 1)
            records.append(steady)
            continue
        constant_from = len(pattern)
        record = recursion.step(cov, pattern[t])
        if t % _STEADY_CHECK_EVERY == 0 and t > 0 and pattern[t] == pattern[t - 1]:
            change = (record["cov"] - cov).abs().max()
            steady = (
                record if bool(change <= steady_tolerance * record["cov"].abs().max()) else None
            )
        else:
            steady = None
        cov = record["cov"]
        records.append(record)
    out = {
        "covariances": torch.stack([r["cov"][0] for r in records]),
        "mean_maps": torch.stack([r["mean_map"] for r in records]),
        "control_maps": torch.stack([r["control_map"] for r in records]),
        "gains": {},
        "innovation_covs": {},
        "obs_maps": {},
        "constant_from": constant_from,
    }
    dim = recursion.dim
    for name, sensor in recursion.sensors.items():
        z = sensor.obs_dim
        out["gains"][name] = _stack_per_sensor(records, "gains", name, (dim, z), 0.0)
        out["innovation_covs"][name] = _stack_per_sensor(
            records, "innovation_covs", name, (z, z), float("nan")
        )
        out["obs_maps"][name] = _stack_per_sensor(records, "obs_maps", name, (dim, z), 0.0)
    return out


def _host_matrices(recursion: _SharedRecursion) -> list[Tensor]:
    """A, Q and, per sensor, H and R of the shared linear models (2-d tensors)."""
    process, zero, dim = recursion.filt.process_model, recursion.zero, recursion.dim
    matrices = [
        recursion.transition,
        process.noise_covariance(zero, recursion.action).reshape(-1, dim, dim)[0],
    ]
    matrices += list(recursion.obs_matrix.values())
    for sensor in recursion.sensors.values():
        z = sensor.obs_dim
        matrices.append(sensor.noise_covariance(zero).reshape(-1, z, z)[0])
    return matrices


def _host_recursion_possible(
    filt, recursion: _SharedRecursion, matrices: list[Tensor], initial_covariance: Tensor
) -> bool:
    """The casadi recursion gives the torch one's numbers when it runs in the rules' precision
    (float64), is small enough to be worth it and nothing asks for a gradient through it."""
    work = {
        covariance_work_dtype(rule.covariance_dtype, recursion.zero)
        for rule in (filt.update, filt.prediction)
    }
    if work != {torch.float64}:
        return False
    if not riccati.supports(recursion.dim, tuple(s.obs_dim for s in recursion.sensors.values())):
        return False
    if torch.is_grad_enabled() and any(m.requires_grad for m in (*matrices, initial_covariance)):
        return False
    return True


def _host_recursion(
    recursion: _SharedRecursion,
    matrices: list[Tensor],
    initial_covariance: Tensor,
    pattern: list[tuple[bool, ...]],
    steady_tolerance: float,
) -> dict:
    """The recursion evaluated by casadi on the host (see :mod:`filterkit.riccati`); same keys
    as :func:`_torch_recursion`, float64 tensors on the data's device."""
    k = len(recursion.sensors)
    arrays = [m.detach().to("cpu", torch.float64).numpy() for m in matrices]
    system = riccati.LinearGaussianMatrices(
        arrays[0], arrays[1], tuple(arrays[2 : 2 + k]), tuple(arrays[2 + k :])
    )
    initial = initial_covariance[0].detach().to("cpu", torch.float64).numpy()
    result = riccati.kalman_covariance_recursion(
        system, initial, pattern, steady_tolerance=steady_tolerance
    )
    device = recursion.zero.device

    def tensor(array):
        return torch.from_numpy(np.ascontiguousarray(array)).to(device)

    names = list(recursion.sensors)
    return {
        "covariances": tensor(result.covariances),
        "mean_maps": tensor(result.mean_maps),
        "control_maps": tensor(result.control_maps),
        "gains": {n: tensor(a) for n, a in zip(names, result.gains)},
        "innovation_covs": {n: tensor(a) for n, a in zip(names, result.innovation_covs)},
        "obs_maps": {n: tensor(a) for n, a in zip(names, result.obs_maps)},
        "constant_from": result.constant_from,
    }


def _tracked(*tensors: Tensor) -> bool:
    """Whether autograd records operations on any of ``tensors``."""
    return torch.is_grad_enabled() and any(t.requires_grad for t in tensors)


def per_step_product(maps: Tensor, values: Tensor, constant_from: int) -> Tensor:
    """``maps[t] @ values[t, b]`` for every step and sequence: [T, D, K] x [T, B, K] -> [T, B, D].

    From ``constant_from`` on all maps are the same, so those steps are one matrix product; the
    steps before are one batched product over time. Time leads, so both write whole blocks.
    """
    steps, batch, _ = values.shape
    head = constant_from
    if _tracked(values, maps):  # out= has no autograd: the same products, concatenated
        parts = [torch.bmm(values[:head], maps[:head].mT)] if head > 0 else []
        if head < steps:
            parts.append(values[head:] @ maps[head].mT)
        return torch.cat(parts)
    out = values.new_empty(steps, batch, maps.shape[1])
    if head > 0:
        torch.bmm(values[:head], maps[:head].mT, out=out[:head])
    if head < steps:
        torch.matmul(values[head:], maps[head].mT, out=out[head:])
    return out


def affine_recursion(initial: Tensor, maps: Tensor, offsets: Tensor, constant_from: int) -> Tensor:
    """All of ``m_t = maps[t] m_{t-1} + offsets[t]`` from ``initial`` [B, D]: [T, B, D].

    ``maps`` [T, D, D] are shared by the batch, and all equal from step ``constant_from`` on;
    ``offsets`` [T, B, D] (time leads, so every step reads and writes one contiguous block).
    A small batch runs the whole recursion as a prefix scan over the affine maps (log2 T rounds
    of batched products over all steps), where a step-by-step loop would spend its time
    dispatching T tiny products. A large batch loops over the steps before ``constant_from``
    (the fewest flops) and evaluates the constant stretch in closed form, a chunk of steps per
    matrix product (:func:`_constant_map_chunks`).
    """
    steps, batch, dim = offsets.shape
    if batch * dim <= _SCAN_MAX_WIDTH:
        return _prefix_scan(initial, maps, offsets)
    if _tracked(initial, maps, offsets):  # out= has no autograd: stack the steps instead
        mean, steps_out = initial, []
        for t in range(constant_from):
            mean = torch.addmm(offsets[t], mean, maps[t].mT)
            steps_out.append(mean.unsqueeze(0))
        if constant_from < steps:
            steps_out.append(
                _constant_map_chunks(mean, maps[constant_from], offsets[constant_from:], out=None)
            )
        return torch.cat(steps_out)
    means = torch.empty_like(offsets)
    mean = initial
    for t in range(constant_from):
        mean = torch.addmm(offsets[t], mean, maps[t].mT, out=means[t])
    if constant_from < steps:
        _constant_map_chunks(
            mean, maps[constant_from], offsets[constant_from:], out=means[constant_from:]
        )
    return means


def _prefix_scan(initial: Tensor, maps: Tensor, offsets: Tensor) -> Tensor:
    """Hillis-Steele scan: after round r every step holds the composition of the 2^r maps
    ending there, applied to the offsets they act on; the start folds into the first offset.
    Each round is two batched products over the steps."""
    steps = offsets.shape[0]
    first = offsets[:1] + (initial @ maps[0].mT).unsqueeze(0)
    values = torch.cat([first, offsets[1:]])
    spans, shift = maps, 1
    while shift < steps:
        reached = torch.bmm(values[:-shift], spans[shift:].mT)
        values = torch.cat([values[:shift], values[shift:] + reached])
        spans = torch.cat([spans[:shift], torch.bmm(spans[shift:], spans[:-shift])])
        shift *= 2
    return values


def _constant_map_chunks(
    start: Tensor, transition: Tensor, offsets: Tensor, *, out: Tensor
) -> None:
    """``m_t = M m_{t-1} + o_t`` for a constant M [D, D] from ``start`` [B, D] into ``out``
    [T, B, D], with ``offsets`` [T, B, D].

    Within a chunk of K steps ``m_{s+k} = M^(k+1) m_{s-1} + sum_{j<=k} M^(k-j) o_{s+j}``: one
    product with the block lower-triangular Toeplitz matrix of the powers of M, one with the
    stacked powers, per chunk instead of K.
    """
    steps, batch, dim = offsets.shape
    chunk = min(_CHUNK_STEPS, steps)
    # Powers M^0 .. M^chunk by doubling.
    powers = torch.eye(dim, dtype=transition.dtype, device=transition.device).unsqueeze(0)
    while powers.shape[0] <= chunk:
        powers = torch.cat(
            [powers, powers @ torch.linalg.matrix_power(transition, powers.shape[0])]
        )
    index = torch.arange(chunk, device=transition.device)
    lag = index.unsqueeze(1) - index.unsqueeze(0)  # [K, K], i - j
    blocks = powers[lag.clamp(min=0)] * (lag >= 0).to(transition.dtype)[..., None, None]
    toeplitz = blocks.permute(0, 2, 1, 3).reshape(chunk * dim, chunk * dim)
    carry = powers[1 : chunk + 1].reshape(chunk * dim, dim)  # [M; M^2; ...; M^K]
    mean, blocks_out = start, []
    for begin in range(0, steps, chunk):
        k = min(chunk, steps - begin)
        flat = offsets[begin : begin + k].transpose(0, 1).reshape(batch, k * dim)
        block = torch.addmm(mean @ carry[: k * dim].T, flat, toeplitz[: k * dim, : k * dim].T)
        block = block.reshape(batch, k, dim).transpose(0, 1)
        if out is None:
            blocks_out.append(block)
        else:
            out[begin : begin + k] = block
        mean = block[-1]
    return torch.cat(blocks_out) if out is None else out


def _prior_prediction(initial: Tensor, means: Tensor, matrix: Tensor) -> Tensor:
    """``matrix @ m_{t-1}`` for every step [T, B, Z], from ``initial`` [B, D] and the posterior
    means [T, B, D] (written block by block, no shifted copy of the means)."""
    if _tracked(initial, means, matrix):
        return torch.cat([(initial @ matrix.mT).unsqueeze(0), means[:-1] @ matrix.mT])
    out = means.new_empty(means.shape[0], means.shape[1], matrix.shape[0])
    torch.matmul(initial, matrix.mT, out=out[0])
    torch.matmul(means[:-1], matrix.mT, out=out[1:])
    return out


def shared_covariance_filter(
    filt,
    belief: Gaussian,
    observations: Mapping[str, Tensor],
    actions: Tensor | None,
    masks: Mapping[str, Tensor],
) -> FilterResult:
    """Run the Kalman filter with one covariance recursion shared by the batch (see module docs)."""
    names = [name for name in filt.sensors if name in observations]
    steps = observations[names[0]].shape[1]
    pattern = [tuple(p) for p in zip(*(masks[name][0].tolist() for name in names))]  # one host read
    obs = {
        name: observations[name]
        if all(p[i] for p in pattern)
        else masked_observation(observations[name], masks[name])
        for i, name in enumerate(names)
    }
    start = time.perf_counter()
    dtype = belief.mean.dtype
    device = belief.mean.device
    recursion = _SharedRecursion(
        filt, belief.mean, names, None if actions is None else actions[:1, 0]
    )
    # Converged at the data's precision: results and gains come back in its dtype.
    steady_tolerance = _STEADY_RTOL * torch.finfo(dtype).eps
    initial_cov = belief.covariance[:1]
    matrices = _host_matrices(recursion)
    if _host_recursion_possible(filt, recursion, matrices, initial_cov):
        rec = _host_recursion(recursion, matrices, initial_cov, pattern, steady_tolerance)
    else:
        rec = _torch_recursion(recursion, initial_cov, pattern, steady_tolerance)

    # The data terms of every step's affine mean map, in one batched product each. Time leads
    # ([T, B, ...]) from here on: every step is then one contiguous block.
    batch = belief.mean.shape[0]
    constant_from = rec["constant_from"]
    obs_t = {name: value.transpose(0, 1) for name, value in obs.items()}
    offsets = None
    for name in names:
        term = per_step_product(rec["obs_maps"][name].to(dtype), obs_t[name], constant_from)
        offsets = term if offsets is None else offsets.add_(term)
    if actions is not None and recursion.control is not None:
        control = rec["control_maps"].to(dtype) @ recursion.control  # [T, D, Da]
        offsets.add_(per_step_product(control, actions.transpose(0, 1), constant_from))
    means = affine_recursion(belief.mean, rec["mean_maps"].to(dtype), offsets, constant_from)

    # Innovations of every sensor at every step, from the priors (vectorised over time): with
    # p_t = A m_{t-1} + B a_t, sensor i predicts H_i p_t plus the earlier sensors' corrections
    # H_i K_j e_j, so each prediction is one product with H_i A, never a pass over [T, B, D].
    transition = recursion.transition.to(dtype)
    diagnostics: dict[str, Tensor] = {}
    log_lik = torch.zeros(batch, dtype=dtype, device=device)
    innovations: dict[str, Tensor] = {}
    for i, name in enumerate(names):
        sensor = recursion.sensors[name]
        H = recursion.obs_matrix[name].to(dtype)
        predicted = _prior_prediction(belief.mean, means, H @ transition)
        if actions is not None and recursion.control is not None:
            predicted.add_(actions.transpose(0, 1) @ (H @ recursion.control).mT)
        for earlier, innovation in innovations.items():
            coupling = H @ rec["gains"][earlier].to(dtype)  # [T, Z_i, Z_j]
            predicted.add_(per_step_product(coupling, innovation, constant_from))
        innovation = obs_t[name] - predicted
        innovations[name] = innovation
        gains = rec["gains"][name].to(dtype)
        s = rec["innovation_covs"][name].to(dtype)
        # Masked steps hold NaN innovation covariances; give the density a harmless identity there.
        here = torch.tensor([p[i] for p in pattern], device=device)
        eye = torch.eye(sensor.obs_dim, dtype=dtype, device=device)
        inverse, log_det = spd_inverse_logdet(torch.where(here.reshape(-1, 1, 1), s, eye))
        whitened = per_step_product(inverse, innovation, constant_from)
        maha = (whitened * innovation).sum(-1)  # [T, B]
        step_ll = -0.5 * (maha + log_det.unsqueeze(1) + sensor.obs_dim * math.log(2.0 * math.pi))
        log_lik = log_lik + torch.where(here.unsqueeze(1), step_ll, 0.0).sum(dim=0)
        diagnostics[f"innovation/{name}"] = innovation.transpose(0, 1)
        diagnostics[f"innovation_covariance/{name}"] = s.unsqueeze(0).expand(batch, -1, -1, -1)
        diagnostics[f"gain/{name}"] = gains.unsqueeze(0).expand(batch, -1, -1, -1)
    # The recursion may run in more precision than the data (the rules' covariance_dtype): the
    # results come back in the data's dtype, as on the general path.
    covariances = rec["covariances"].to(dtype)
    elapsed = time.perf_counter() - start
    return FilterResult(
        means=means.transpose(0, 1),  # [B, T, D], a view of the time-major recursion
        covariances=covariances.unsqueeze(0).expand(batch, -1, -1, -1),
        step_time_s=elapsed / max(steps, 1),
        log_likelihood=log_lik,
        diagnostics=diagnostics,
        masks=dict(masks),
    )
