"""The data-independent half of a shared-path run, its *plan*, and the cache of plans.

From the covariance recursion (:mod:`filterkit.fastpaths.shared_recursion`) and every step's
affine maps of the posterior mean and the innovations it builds those maps lifted to chunks of
steps (:mod:`filterkit.fastpaths.lifted`) and the log-likelihood's data-independent terms.
Without gradients the recursion runs on the host (:mod:`filterkit.fastpaths.riccati`, which
for small models also computes the step maps in the same evaluation) and the rest of the plan
in numpy; with them everything is torch, by the same code (:mod:`filterkit.fastpaths.arrays`).
"""

from __future__ import annotations

import math
import threading
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from .._checks import records_gradient
from . import lifted
from .arrays import Array, as_tensor, eye, namespace, zeros
from .keys import rules_key, tensor_content
from .shared_recursion import (
    STEADY_RTOL,
    SharedRecursion,
    host_matrices,
    host_recursion,
    host_recursion_possible,
    torch_recursion,
)


@dataclass
class _LinearMaps:
    """A [D, D], B [D, U] (None without actions) and each sensor's H [Dz, D], in the library
    (torch or numpy) of the recursion's records (:mod:`filterkit.fastpaths.arrays`)."""

    transition: Array
    control: Array | None
    observation: dict[str, Array]


def _linear_maps(recursion: SharedRecursion, arrays: list[np.ndarray] | None) -> _LinearMaps:
    """The recursion's matrices as tensors, or (given the host's ``arrays``) as numpy arrays."""
    control = recursion.control
    if arrays is None:
        return _LinearMaps(recursion.transition, control, dict(recursion.obs_matrix))
    names = list(recursion.sensors)
    return _LinearMaps(
        arrays[0],
        None if control is None else control.detach().to("cpu", torch.float64).numpy(),
        dict(zip(names, arrays[2 : 2 + len(names)])),
    )


def _step_maps(
    maps: _LinearMaps, rec: dict, obs_dims: dict[str, int]
) -> tuple[Array, Array, Array, Array, Array, dict[str, Array]]:
    """Every step's affine maps for :mod:`filterkit.fastpaths.lifted`, with input u_t = [y_t^1; ...; a_t].

    Returns the mean map [T, D, D] and input map [T, D, W] of m_t = A_t m_{t-1} + G_t u_t, the
    readout maps [T, Z, D] and [T, Z, W] of the innovations e_t = [e_t^1; ...] (every sensor's,
    stacked), the log-determinants [T, k] of the innovation covariances (zero where absent) and
    each sensor's precision S^-1 [T, Z, Z] (zero where absent), in the library and precision of
    the records ``rec`` (sensors in the order of ``obs_dims``).

    The state after the prediction is A m_{t-1} + B a_t; each sensor's innovation is its
    observation minus H times the state so far, and its update adds K times that innovation, so
    every quantity is a matrix on [m_{t-1}; u_t] (the gain is zero where a sensor is absent).
    """
    like = rec["covariances"]
    xp = namespace(like)
    steps, dim = like.shape[:2]
    control = maps.control
    total_obs = sum(obs_dims.values())
    width = total_obs + (0 if control is None else control.shape[1])
    coefficients = zeros(like, (dim, dim + width))
    coefficients[:, :dim] = maps.transition
    if control is not None:
        coefficients[:, dim + total_obs :] = control
    state = xp.broadcast_to(coefficients, (steps, dim, dim + width))
    innovations, log_dets, precisions = [], [], {}
    column = dim
    for name, z in obs_dims.items():
        select = zeros(like, (z, dim + width))
        select[:, column : column + z] = eye(like, z)
        innovation = select - maps.observation[name] @ state  # [T, Z, D + W]
        s = rec["innovation_covs"][name]
        here = ~xp.isnan(s[:, 0, 0])  # absent steps hold NaN innovation covariances
        factor = xp.linalg.cholesky(xp.where(here[:, None, None], s, eye(like, z)))
        inverse = xp.linalg.inv(factor)  # S^-1 = L^-T L^-1
        precisions[name] = (inverse.mT @ inverse) * here[:, None, None]
        log_dets.append(2.0 * xp.log(xp.linalg.diagonal(factor)).sum(-1) * here)
        innovations.append(innovation)
        state = state + rec["gains"][name] @ innovation
        column += z
    readout = xp.concat(innovations, 1)
    return (
        state[..., :dim],
        state[..., dim:],
        readout[..., :dim],
        readout[..., dim:],
        xp.stack(log_dets, 1),
        precisions,
    )


def quadratic_weights(
    precisions: dict[str, Array], obs_dims: dict[str, int], steps: int
) -> list[tuple[int, Array]]:
    """The Mahalanobis terms' weights: sum_t e_t^T S_t^-1 e_t over a run of ``steps`` steps is
    sum over offsets d of the products e_t,i e_t,i+d of the stacked innovations, weighted by the
    d-th diagonal of the block-diagonal precision (twice for d > 0, S^-1 being symmetric).

    Returns (d, weights [T (Z - d)]) for each offset with a nonzero weight (none across sensors),
    from the per-step precisions [T_used, Z_s, Z_s]; steps past T_used repeat its last step.
    """
    blocks = list(precisions.values())
    like = blocks[0]
    xp = namespace(like)
    used, total = like.shape[0], sum(obs_dims.values())
    if len(blocks) == 1:
        joint = like
    else:
        joint = zeros(like, (used, total, total))
        column = 0
        for name, z in obs_dims.items():
            joint[:, column : column + z, column : column + z] = precisions[name]
            column += z
    weights = []
    for offset in range(max(obs_dims.values())):
        diagonal = xp.linalg.diagonal(joint, offset=offset)  # [T_used, Z - d]
        if offset and not bool((diagonal != 0).any()):
            continue
        if used < steps:
            tail = xp.broadcast_to(diagonal[-1:], (steps - used, diagonal.shape[1]))
            diagonal = xp.concat([diagonal, tail], 0)
        weights.append((offset, diagonal.reshape(-1) * (2.0 if offset else 1.0)))
    return weights


@dataclass
class Plan:
    """The data-independent half of a run, in the data's dtype: every step's covariance [T, D, D]
    (and in the recursion's precision where that is higher),
    gain and innovation covariance per sensor [T, ...], the lifted chunk matrices of the means
    and innovations (``maps``), whether the actions are an input of the lifted system, and the
    log-likelihood's data-independent term and the weights of its Mahalanobis terms
    (:func:`quadratic_weights`)."""

    covariances: Tensor
    precise_covariances: Tensor | None
    gains: dict[str, Tensor]
    innovation_covs: dict[str, Tensor]
    maps: list[Tensor]
    with_actions: bool
    varying: int
    constant: Tensor
    quadratic_weights: list[tuple[int, Tensor]]


# The last plans by content key, most recent last (see get_plan). Shared by all filters: a key
# says everything a plan is computed from, so filters with equal models share one. Bounded, so
# a sweep over many filters kept alive holds a few plans, not one each (a plan is about 0.2 MB
# for a 4-d state; memory that stays in use is memory each new plan must be given afresh).
PLANS_KEPT = 8
_plans: OrderedDict = OrderedDict()
_plans_lock = threading.Lock()


def _make_plan(filt, belief, names, pattern, actions, steps, recursion, matrices) -> Plan:
    dtype, device = belief.mean.dtype, belief.mean.device
    # Converged at the data's precision: results and gains come back in its dtype.
    steady_tolerance = STEADY_RTOL * torch.finfo(dtype).eps
    initial_cov = belief.covariance[:1]
    arrays = None
    if host_recursion_possible(filt, recursion, matrices, initial_cov):
        # The whole plan in numpy (float64): cheaper operators, no gradient asked for.
        arrays = [m.detach().to("cpu", torch.float64).numpy() for m in matrices]
        rec = host_recursion(recursion, arrays, initial_cov, pattern, steady_tolerance)
    else:
        rec = torch_recursion(recursion, initial_cov, pattern, steady_tolerance)
    obs_dims = {name: filt.sensors[name].obs_dim for name in names}
    chunk = lifted.chunk_steps(belief.mean.shape[0])
    varying = -(-rec["constant_from"] // chunk)
    count = varying + int(varying * chunk < steps)
    # The maps of the steps the lifted chunks read; every later step's record is the last one's.
    used = min(steps, count * chunk)
    head = {
        "covariances": rec["covariances"][:used],
        **{key: {n: a[:used] for n, a in rec[key].items()} for key in ("gains", "innovation_covs")},
    }
    if "step_maps" in rec:  # computed with the host recursion (small models; see riccati)
        mean_maps, input_maps, readout_state, readout_input, log_dets, precisions = (
            *(a[:used] for a in rec["step_maps"][:5]),
            {n: a[:used] for n, a in rec["step_maps"][5].items()},
        )
    else:
        mean_maps, input_maps, readout_state, readout_input, log_dets, precisions = _step_maps(
            _linear_maps(recursion, arrays), head, obs_dims
        )
    chunks = lifted.lift_chunks(
        *(
            lifted.chunked_maps(m, chunk, count)
            for m in (mean_maps, input_maps, readout_state, readout_input)
        )
    )
    # log det S + Z log 2 pi summed over the steps where each sensor updated.
    updates = sum(z * sum(flags) for z, flags in zip(obs_dims.values(), zip(*pattern)))
    constant = log_dets.sum() + (steps - used) * log_dets[-1].sum()
    constant = constant + updates * math.log(2.0 * math.pi)
    weights = quadratic_weights(precisions, obs_dims, steps)

    # The recursion may run in more precision than the data (the rules' covariance_dtype): the
    # results come back in the data's dtype, as on the general path.
    def tensor(array: Array) -> Tensor:
        return as_tensor(array, dtype=dtype, device=device)

    covariances = rec["covariances"]
    precise = torch.finfo(torch.float64 if arrays is not None else covariances.dtype)
    return Plan(
        covariances=tensor(covariances),
        precise_covariances=(
            as_tensor(covariances, dtype=torch.float64, device=device)
            if precise.eps < torch.finfo(dtype).eps
            else None
        ),
        gains={n: tensor(rec["gains"][n]) for n in names},
        innovation_covs={n: tensor(rec["innovation_covs"][n]) for n in names},
        maps=[tensor(chunks.states), tensor(chunks.readouts)],
        with_actions=actions is not None and recursion.control is not None,
        varying=varying,
        constant=tensor(constant),
        quadratic_weights=[(offset, tensor(w)) for offset, w in weights],
    )


def get_plan(filt, belief, names, pattern, actions, steps) -> Plan:
    """The cached plan of this run's configuration, or a new one (never cached under autograd).

    The key is the content of everything the plan is computed from: the matrices A, B, Q and
    each sensor's H and R as the rules read them, the initial covariance, the rules' options,
    the mask pattern, the length, dtype and device. Nothing about tensor identity, so no edit of
    a model (``.data =``, ``copy_``, ``vector_to_parameters``, a changed attribute) can reuse a
    plan built for other values.
    """
    recursion = SharedRecursion(
        filt, belief.mean, names, None if actions is None else actions[:1, 0]
    )
    matrices = host_matrices(recursion)
    initial_cov = belief.covariance[:1]
    control = () if recursion.control is None else (recursion.control,)
    if records_gradient(initial_cov, *matrices, *control):
        return _make_plan(filt, belief, names, pattern, actions, steps, recursion, matrices)
    key = (
        tuple(names),
        tuple(tensor_content(m) for m in (*matrices, recursion.control, initial_cov[0])),
        rules_key(filt),
        tuple(pattern),
        steps,
        lifted.chunk_steps(belief.mean.shape[0]),
        belief.mean.dtype,
        belief.mean.device,
        actions is None,
    )
    with _plans_lock:
        plan = _plans.get(key)
        if plan is not None:
            _plans.move_to_end(key)
            return plan
    plan = _make_plan(filt, belief, names, pattern, actions, steps, recursion, matrices)
    with _plans_lock:
        _plans[key] = plan
        while len(_plans) > PLANS_KEPT:
            _plans.popitem(last=False)
    return plan
