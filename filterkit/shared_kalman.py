"""Gaussian filters when the whole batch shares one linear model: one covariance recursion for all.

With linear models, constant noise, one initial covariance and the same mask pattern for every
sequence, the covariances and gains do not depend on the data. So:

1. the covariance recursion runs once, on a batch of one, and stops recomputing once it has
   reached its steady state (the posterior covariance no longer changes beyond round-off);
2. each step's posterior mean is an affine map of the previous one,
   ``m_t = T_t m_{t-1} + sum_m G_t^m y_t^m + L_t B a_t``, whose data terms are computed for all
   steps in one batched product, leaving one matrix product per step in the recursion;
3. innovations and the log-likelihood are evaluated for all steps at once afterwards.

The numbers are those of the general path (to round-off), from a small fraction of the kernels.
Both the Kalman rule and the unscented rule qualify: the recursion runs the filter's own rules.
"""

from __future__ import annotations

import time
from collections.abc import Mapping

import torch
from torch import Tensor

from .beliefs import Gaussian
from .prediction import LinearizedPrediction, UnscentedPrediction
from .result import FilterResult
from .updates.base import gaussian_log_density
from .updates.kalman import KalmanUpdate
from .updates.unscented import UnscentedUpdate

# Relative change of the posterior covariance below which the recursion counts as converged:
# a few units in the last place, so reusing the steady-state gain changes nothing measurable.
_STEADY_RTOL = 16.0
# Convergence is tested every few steps only: each test reads a value back to the host.
_STEADY_CHECK_EVERY = 8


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
    records: list[dict], key: str, name: str, shape: tuple[int, int], like: Tensor, fill: float
) -> Tensor:
    """[T, *shape]: the per-step matrices of ``name`` under ``key``, ``fill`` where it was absent."""
    blank = torch.full(shape, fill, dtype=records[0]["cov"].dtype, device=like.device)
    return torch.stack([r[key].get(name, blank) for r in records]).to(like.dtype)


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
    # Masked observations may hold NaN: zero them so no NaN reaches values or gradients.
    obs = {
        name: observations[name]
        if all(p[i] for p in pattern)
        else torch.where(masks[name].unsqueeze(-1), observations[name], 0.0)
        for i, name in enumerate(names)
    }
    start = time.perf_counter()
    dtype = belief.mean.dtype
    recursion = _SharedRecursion(
        filt, belief.mean, names, None if actions is None else actions[:1, 0]
    )
    records: list[dict] = []
    cov = belief.covariance[:1]
    steady: dict | None = None
    for t in range(steps):
        if steady is not None and pattern[t] == pattern[t - 1]:
            records.append(steady)
            continue
        record = recursion.step(cov, pattern[t])
        if t % _STEADY_CHECK_EVERY == 0 and t > 0 and pattern[t] == pattern[t - 1]:
            change = (record["cov"] - cov).abs().max()
            # Converged at the data's precision: results and gains come back in its dtype.
            scale = record["cov"].abs().max() * torch.finfo(dtype).eps * _STEADY_RTOL
            steady = record if bool(change <= scale) else None
        else:
            steady = None
        cov = record["cov"]
        records.append(record)

    # The data terms of every step's affine mean map, in one batched product each.
    dim = recursion.dim
    like = belief.mean
    offsets = torch.zeros(belief.mean.shape[0], steps, dim, dtype=dtype, device=cov.device)
    for name in names:
        sensor = recursion.sensors[name]
        maps = _stack_per_sensor(records, "obs_maps", name, (dim, sensor.obs_dim), like, 0.0)
        offsets = offsets + torch.einsum("tdz,btz->btd", maps, obs[name])
    if actions is not None and recursion.control is not None:
        control = (
            torch.stack([r["control_map"] for r in records]).to(dtype) @ recursion.control
        )  # [T, D, Da]
        offsets = offsets + torch.einsum("tdk,btk->btd", control, actions)
    mean_maps = torch.stack([r["mean_map"] for r in records]).to(dtype)  # [T, D, D]
    mean = belief.mean
    means = [mean]
    for t in range(steps):
        mean = torch.addmm(offsets[:, t], mean, mean_maps[t].T)
        means.append(mean)
    with_initial = torch.stack(means, dim=1)  # [B, T + 1, D]: one copy serves means and priors
    means_t = with_initial[:, 1:]

    # Innovations of every sensor at every step, from the priors (vectorised over time).
    batch = means_t.shape[0]
    previous = with_initial[:, :-1].reshape(batch * steps, dim)
    step_actions = None if actions is None else actions.reshape(batch * steps, -1)
    running = filt.process_model(previous, step_actions).reshape(batch, steps, dim)
    diagnostics: dict[str, Tensor] = {}
    log_lik = torch.zeros(batch, dtype=dtype, device=cov.device)
    for name in names:
        sensor = recursion.sensors[name]
        innovation = obs[name] - sensor(running.reshape(batch * steps, dim)).reshape(
            batch, steps, -1
        )
        gains = _stack_per_sensor(records, "gains", name, (dim, sensor.obs_dim), like, 0.0)
        s = _stack_per_sensor(
            records, "innovation_covs", name, (sensor.obs_dim, sensor.obs_dim), like, float("nan")
        )
        running = running + torch.einsum("tdz,btz->btd", gains, innovation)
        # Masked steps hold NaN innovation covariances; give the density a harmless identity there.
        here = torch.tensor([p[names.index(name)] for p in pattern], device=cov.device)
        eye = torch.eye(sensor.obs_dim, dtype=dtype, device=cov.device)
        step_ll = gaussian_log_density(
            innovation, torch.where(here.reshape(-1, 1, 1), s, eye).unsqueeze(0)
        )
        log_lik = log_lik + torch.where(here, step_ll, torch.zeros_like(step_ll)).sum(dim=1)
        diagnostics[f"innovation/{name}"] = innovation
        diagnostics[f"innovation_covariance/{name}"] = s.unsqueeze(0).expand(batch, -1, -1, -1)
        diagnostics[f"gain/{name}"] = gains.unsqueeze(0).expand(batch, -1, -1, -1)
    # The recursion may run in more precision than the data (the rules' covariance_dtype): the
    # results come back in the data's dtype, as on the general path.
    covariances = torch.stack([r["cov"][0] for r in records]).to(dtype)
    elapsed = time.perf_counter() - start
    return FilterResult(
        means=means_t,
        covariances=covariances.unsqueeze(0).expand(batch, -1, -1, -1),
        step_time_s=elapsed / max(steps, 1),
        log_likelihood=log_lik,
        diagnostics=diagnostics,
        masks=dict(masks),
    )
