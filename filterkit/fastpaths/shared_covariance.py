"""Gaussian filters when the whole batch shares one linear model: one covariance recursion for all.

With linear models, constant noise, one initial covariance and the same mask pattern for every
sequence, the covariances and gains do not depend on the data. So:

1. the covariance recursion runs once for the batch and stops recomputing once it has reached
   its steady state (the posterior covariance no longer changes beyond round-off). Where nothing
   needs a gradient through it, it is the Kalman filter's arithmetic evaluated by casadi on the
   host, a chunk of steps per call (:mod:`filterkit.fastpaths.riccati`); otherwise the filter's own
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
import threading
import time
from collections.abc import Mapping

import torch
from torch import Tensor

from .._checks import records_gradient
from ..beliefs import Gaussian
from ..prediction import LinearizedPrediction, UnscentedPrediction
from ..result import FilterResult
from ..updates.base import masked_observation
from ..updates.kalman import KalmanUpdate
from ..updates.unscented import UnscentedUpdate
from . import lifted
from .shared_plan import get_plan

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
    if any(sensor.wrapped_observations for sensor in filt.sensors.values()):
        return False  # its lifted innovations are plain differences
    cov = belief.covariance
    if not (cov.stride(0) == 0 or bool((cov == cov[:1]).all())):
        return False
    return all(bool((mask == mask[:1]).all()) for mask in masks.values())


# Each thread's scratch memory for the products of _mahalanobis, reused from call to call up to
# this many bytes: a large batch's products are megabytes, and memory freed and taken afresh at
# every call is what glibc may hand back to the system and fault in again (page faults cost more
# than the arithmetic here). Per thread, because torch releases the GIL inside its operators.
SCRATCH_BYTES = 16 * 2**20
_scratch = threading.local()


def _products(like: Tensor, shape: tuple[int, ...]) -> Tensor | None:
    """A tensor of ``shape`` in this thread's scratch memory (``like``'s dtype and device), or
    None when it would exceed :data:`SCRATCH_BYTES`."""
    numel = math.prod(shape)
    if numel * like.element_size() > SCRATCH_BYTES:
        return None
    buffers = _scratch.__dict__.setdefault("buffers", {})
    key = (like.dtype, like.device)
    buffer = buffers.get(key)
    if buffer is None or buffer.numel() < numel:
        buffer = buffers[key] = like.new_empty(numel)
    return buffer[:numel].view(shape)


def _mahalanobis(innovations: Tensor, weights: list[tuple[int, Tensor]]) -> Tensor:
    """sum_t e_t^T S_t^-1 e_t [B] of the stacked innovations [B, T, Z]: for each offset d, the
    products e_t,i e_t,i+d of every step against their weights (the plan's, from
    :func:`filterkit.fastpaths.shared_plan.quadratic_weights`), one product and one
    matrix-vector product each. Cheaper than whitening every step, and the same sum to
    round-off. Without autograd the products go to scratch memory (:func:`_products`)."""
    batch, steps, total = innovations.shape
    tracked = records_gradient(innovations, *(w for _, w in weights))
    squares = None
    for offset, weight in weights:
        left, right = innovations[..., : total - offset], innovations[..., offset:]
        out = None if tracked else _products(innovations, (batch, steps, total - offset))
        products = left * right if out is None else torch.mul(left, right, out=out)
        term = products.reshape(batch, -1) @ weight
        squares = term if squares is None else squares + term
    return squares


def run_shared(
    filt,
    belief: Gaussian,
    observations: Mapping[str, Tensor],
    actions: Tensor | None,
    masks: Mapping[str, Tensor],
) -> FilterResult:
    """Run the Kalman filter with one covariance recursion shared by the batch (see module docs)."""
    names = [name for name in filt.sensors if name in observations]
    steps = observations[names[0]].shape[1]
    presence = [masks[name][0].tolist() for name in names]  # one host read per sensor
    pattern = list(zip(*presence))
    obs = {
        name: observations[name]
        if all(here)
        else masked_observation(observations[name], masks[name])
        for name, here in zip(names, presence)
    }
    start = time.perf_counter()
    plan = get_plan(filt, belief, names, pattern, actions, steps)

    # The means and innovations of every step are the states and readouts of one linear system
    # driven by u_t = [y_t^1; ...; a_t], evaluated a chunk of steps per matrix product
    # (filterkit.fastpaths.lifted).
    batch = belief.mean.shape[0]
    parts = [obs[name] for name in names]
    if plan.with_actions:
        parts.append(actions)
    inputs = parts[0] if len(parts) == 1 else torch.cat(parts, dim=-1)
    obs_dims = [filt.sensors[name].obs_dim for name in names]
    means, innovations = lifted.run_lifted(
        belief.mean, inputs, plan.maps, varying_chunks=plan.varying
    )
    log_lik = -0.5 * (_mahalanobis(innovations, plan.quadratic_weights) + plan.constant)
    diagnostics: dict[str, Tensor] = {}
    column = 0
    for name, z in zip(names, obs_dims):
        diagnostics[f"innovation/{name}"] = (
            innovations if len(names) == 1 else innovations[..., column : column + z]
        )
        # Copies (small, [T, ...]): a caller's in-place edit must not reach the cached plan.
        diagnostics[f"innovation_covariance/{name}"] = (
            plan.innovation_covs[name].clone().expand(batch, -1, -1, -1)
        )
        diagnostics[f"gain/{name}"] = plan.gains[name].clone().expand(batch, -1, -1, -1)
        column += z
    elapsed = time.perf_counter() - start
    return FilterResult(
        means=means,
        covariances=plan.covariances.clone().expand(batch, -1, -1, -1),
        precise_covariances=(
            None
            if plan.precise_covariances is None
            else plan.precise_covariances.clone().expand(batch, -1, -1, -1)
        ),
        step_time_s=elapsed / max(steps, 1),
        log_likelihood=log_lik,
        diagnostics=diagnostics,
        masks=dict(masks),
    )
