"""The Kalman filter when the whole batch shares one linear model: one covariance recursion for all.

With linear models, constant noise, one initial covariance and the same mask pattern for every
sequence, the covariances and gains do not depend on the data. They are computed once (batch of
one) and only the means are propagated for the whole batch: the same numbers as the general path,
with a fraction of the kernels per step.
"""

from __future__ import annotations

import time
from collections.abc import Mapping

import torch
from torch import Tensor

from .beliefs import Gaussian
from .prediction import LinearizedPrediction
from .result import FilterResult
from .rowwise import batched_noise
from .updates.base import gaussian_log_density
from .updates.kalman import KalmanUpdate, joseph_update


def can_share_covariance(filt, belief, masks: Mapping[str, Tensor]) -> bool:
    """True when the fast path gives exactly the general path's numbers (checked once, at the boundary)."""
    if type(filt.update) is not KalmanUpdate or type(filt.prediction) is not LinearizedPrediction:
        return False
    if not isinstance(belief, Gaussian) or not filt.process_model.is_linear:
        return False
    if not all(sensor.is_linear for sensor in filt.sensors.values()):
        return False
    cov = belief.covariance
    if not (cov.stride(0) == 0 or bool((cov == cov[:1]).all())):
        return False
    return all(bool((mask == mask[:1]).all()) for mask in masks.values())


def shared_covariance_filter(
    filt, belief: Gaussian, observations: Mapping[str, Tensor], actions: Tensor | None, masks: Mapping[str, Tensor]
) -> FilterResult:
    """Run the Kalman filter with one covariance recursion shared by the batch (see module docs)."""
    process = filt.process_model
    sensors = {name: sensor for name, sensor in filt.sensors.items() if name in observations}
    steps = next(iter(observations.values())).shape[1]
    present = {name: masks[name][0].tolist() for name in sensors}  # one host sync, before the loop
    # Masked observations may hold NaN: zero them so no NaN reaches values or gradients.
    observations = {name: torch.where(masks[name].unsqueeze(-1), observations[name], 0.0) for name in sensors}
    zero = belief.mean[:1]
    start = time.perf_counter()
    cov = belief.covariance[:1]
    mean = belief.mean
    means, covs = [], []
    gains: dict[str, list[Tensor]] = {name: [] for name in sensors}
    innovation_covs: dict[str, list[Tensor]] = {name: [] for name in sensors}
    innovations: dict[str, list[Tensor]] = {name: [] for name in sensors}
    for t in range(steps):
        jac = process.jacobian(zero, None if actions is None else actions[:1, t])
        cov = jac @ cov @ jac.mT + process.noise_covariance(zero)
        cov = 0.5 * (cov + cov.mT)
        mean = process(mean, None if actions is None else actions[:, t])
        for name, sensor in sensors.items():
            residual = observations[name][:, t] - sensor(mean)
            if present[name][t]:
                jac_h = sensor.jacobian(zero)
                noise = batched_noise(sensor.noise_covariance(zero), 1)
                shared, gain, innovation_cov = joseph_update(Gaussian(zero, cov), residual[:1], jac_h, noise)
                cov = shared.covariance
                mean = mean + residual @ gain[0].mT
            else:
                gain = torch.zeros(1, process.state_dim, sensor.obs_dim, dtype=cov.dtype, device=cov.device)
                innovation_cov = torch.full((1, sensor.obs_dim, sensor.obs_dim), float("nan"), dtype=cov.dtype, device=cov.device)
            gains[name].append(gain[0])
            innovation_covs[name].append(innovation_cov[0])
            innovations[name].append(residual)
        means.append(mean)
        covs.append(cov[0])
    elapsed = time.perf_counter() - start
    batch = mean.shape[0]
    diagnostics: dict[str, Tensor] = {}
    log_lik = torch.zeros(batch, dtype=mean.dtype, device=mean.device)
    for name in sensors:
        innovation = torch.stack(innovations[name], dim=1)  # [B, T, Dz]
        s = torch.stack(innovation_covs[name])  # [T, Dz, Dz]
        mask = masks[name]
        # Masked steps hold NaN innovation covariances; give the density a harmless identity there.
        eye = torch.eye(s.shape[-1], dtype=s.dtype, device=s.device)
        s_safe = torch.where(mask[0].reshape(-1, 1, 1), s, eye)
        step_ll = gaussian_log_density(innovation, s_safe.unsqueeze(0))
        log_lik = log_lik + torch.where(mask, step_ll, torch.zeros_like(step_ll)).sum(dim=1)
        diagnostics[f"innovation/{name}"] = innovation
        diagnostics[f"innovation_covariance/{name}"] = s.unsqueeze(0).expand(batch, -1, -1, -1)
        diagnostics[f"gain/{name}"] = torch.stack(gains[name]).unsqueeze(0).expand(batch, -1, -1, -1)
    return FilterResult(
        means=torch.stack(means, dim=1),
        covariances=torch.stack(covs).unsqueeze(0).expand(batch, -1, -1, -1),
        step_time_s=elapsed / max(steps, 1),
        log_likelihood=log_lik,
        diagnostics=diagnostics,
        masks=dict(masks),
    )
