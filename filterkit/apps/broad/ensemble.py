"""Ensemble filters on unit quaternions: the dEnKF and the attention gain, with learned R.

Belief: a nominal orientation ``q̄`` [B, 4] and E members ``q_e = q̄ * exp(δ_e)`` with their own
gyroscope biases ``b_e`` [B, E, 3]; the deviations ``δ_e`` [B, E, 3] are in the sensor (local) frame
and kept centred (``q̄`` absorbs their mean after every change, so ``q̄`` is the ensemble's mean
orientation to first order). Per step:

1. **Prediction** (the known process model, per member): ``q_e <- q_e * exp((ω - b_e) dt + σ_g √dt ε)``,
   ``b_e <- b_e + σ_b √dt ε'`` with ``ε, ε' ~ N(0, I)`` from the filter's generator; σ_g, σ_b are the
   base EKF's (tuned) densities.
2. **Update** with the accelerometer and the magnetometer, R = the classical R times the learned
   factor of :class:`~filterkit.apps.broad.learned.NoiseScaleNet` (isotropic, from the disturbance
   features); the magnetometer sees only the heading part ``Π δ = k (k · δ)`` of a member's
   deviation (k the vertical in the sensor frame), as the EKF's ``heading_only`` magnetometer.

   * :class:`LearnedNoiseEnKF`: the ensemble Kalman update with perturbed observations, over the
     error state ``x_e = [δ_e, b_e]``: ``A = x - mean(x)``, ``HA = h(x) - mean(h(x))``,
     ``K = A^T HA (HA^T HA / (E-1) + R)^-1 / (E-1)``, ``x_e <- x_e + K (z + L ε_e - h(x_e))``, one modality
     after the other.
   * :class:`AttentionGainFilter`: the attention gain (see its docstring), both modalities at once.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping, Sequence
from typing import NamedTuple

import torch
from torch import Tensor, nn

from ... import quaternion as quat
from ..._checks import check_positive_int
from ...beliefs import Gaussian
from ...learned.layers import mlp
from ...result import FilterResult
from ...updates.ensemble import ensemble_kalman_correction
from .features import FEATURE_COUNT
from .learned import LearnedOrientationFilter

__all__ = [
    "EnsembleOrientationFilter",
    "LearnedNoiseEnKF",
    "AttentionGainFilter",
    "tilt_heading_basis",
]


def tilt_heading_basis(up: Tensor) -> Tensor:
    """Orthonormal columns ``[t1, t2, k]`` [B, 3, 3] with ``k = up`` [B, 3] (unit): two tilt axes and the vertical."""
    helper = torch.zeros_like(up)
    # The helper axis is the sensor axis least aligned with k, so t1 is never degenerate.
    helper.scatter_(-1, up.abs().argmin(-1, keepdim=True), 1.0)
    t1 = torch.linalg.cross(up, helper, dim=-1)
    t1 = t1 / t1.norm(dim=-1, keepdim=True)
    t2 = torch.linalg.cross(up, t1, dim=-1)
    return torch.stack([t1, t2, up], dim=-1)


def _centre(q_bar: Tensor, delta: Tensor) -> tuple[Tensor, Tensor]:
    """Move the deviations' mean into the nominal: ``q̄ <- q̄ * exp(mean δ)``, ``δ <- δ - mean δ``."""
    mean = delta.mean(1)
    return quat.normalize(quat.multiply(q_bar, quat.exp(mean))), delta - mean.unsqueeze(1)


class EnsembleStep(NamedTuple):
    """What an ensemble update needs of one time step besides the belief."""

    z: dict[str, Tensor]  # {modality: [B, 3]} readings (masked ones replaced by a harmless value)
    masks: dict[str, Tensor]  # {modality: [B] bool}
    variances: dict[str, Tensor]  # {modality: [B]} this step's isotropic R, learned factor included
    features: Tensor  # [B, F] disturbance features
    reference: Tensor  # [B, 3] earth-frame magnetic field
    generator: torch.Generator | None  # random source of the perturbed observations


class EnsembleOrientationFilter(LearnedOrientationFilter):
    """Shared recursion of the ensemble filters (prediction, models, noise); subclasses implement :meth:`update`.

    Args:
        rate_hz: sampling rate.
        ensemble_size: E, members per sequence.
        **options: see :class:`~filterkit.apps.broad.learned.LearnedOrientationFilter`.
    """

    def __init__(self, rate_hz: float, *, ensemble_size: int = 32, **options) -> None:
        super().__init__(rate_hz, **options)
        self.ensemble_size = check_positive_int("ensemble_size", ensemble_size)
        if ensemble_size < 2:
            raise ValueError(f"ensemble_size: expected at least 2 members, got {ensemble_size}")

    def config(self) -> dict:
        """The constructor options, ``ensemble_size`` included."""
        return {**super().config(), "ensemble_size": self.ensemble_size}

    def variances(self, z: Tensor, q_bar: Tensor, reference: Tensor) -> dict[str, Tensor]:
        """The classical (adaptive) measurement variances [B] of ``z`` {"acc", "mag": [B, 3]} at ``q̄``."""
        state = (
            q_bar
            if not self.base.process.with_bias
            else torch.cat([q_bar, torch.zeros_like(q_bar[:, :3])], -1)
        )
        out = {}
        for name in ("acc", "mag"):
            sensor = self.base.sensors[name]
            if name == "mag":
                sensor = sensor.with_reference(reference)
            out[name] = sensor.observation_noise(state, z[name], self.base.adaptive)[:, 0, 0]
        return out

    def predicted(self, name: str, q_bar: Tensor, delta: Tensor, reference: Tensor) -> Tensor:
        """Members' predicted readings [B, E, 3]: ``g R(q_e)^T e_z`` or ``R(q̄ exp(Π δ_e))^T m_E``."""
        if name == "acc":
            members = quat.multiply(q_bar.unsqueeze(1), quat.exp(delta))
            up = torch.zeros_like(delta)
            up[..., 2] = self.base.sensors["acc"].gravity
            return quat.rotate_inverse(members, up)
        k = self._vertical(q_bar).unsqueeze(1)
        heading = k * (delta * k).sum(-1, keepdim=True)
        members = quat.multiply(q_bar.unsqueeze(1), quat.exp(heading))
        return quat.rotate_inverse(members, reference.unsqueeze(1).expand_as(delta))

    @staticmethod
    def _vertical(q_bar: Tensor) -> Tensor:
        up = torch.zeros_like(q_bar[:, :3])
        up[:, 2] = 1.0
        return quat.rotate_inverse(q_bar, up)

    def update(
        self, q_bar: Tensor, delta: Tensor, bias: Tensor, step: EnsembleStep
    ) -> tuple[Tensor, Tensor, Tensor, dict[str, Tensor]]:
        """One step's correction of ``q_bar`` [B, 4], ``delta`` and ``bias`` [B, E, 3]; returns
        ``(q̄, δ, b, diagnostics)``."""
        raise NotImplementedError

    def run(
        self,
        observations: Mapping[str, Tensor],
        actions: Tensor,
        masks: Mapping[str, Tensor],
        initial: Gaussian,
        reference: Tensor,
        generator: torch.Generator | None,
    ) -> FilterResult:
        """Sample the initial ensemble from ``initial`` and run the recursion (module docstring)."""
        batch, steps = actions.shape[:2]
        count, dt = self.ensemble_size, self.base.process.dt
        with_bias = self.base.process.with_bias
        like = actions
        features = self.features(observations, actions, reference)
        scales = self.noise_net(features)
        # Initial members: the error covariance's Cholesky factor applied to standard normals.
        d = self.error_dim
        chol = torch.linalg.cholesky(initial.covariance.expand(batch, d, d).to(like.dtype))
        draws = (
            torch.randn(batch, count, d, dtype=like.dtype, device=like.device, generator=generator)
            @ chol.mT
        )
        q_bar = quat.normalize(initial.mean[:, :4].to(like.dtype))
        bias = draws[..., 3:] + (initial.mean[:, None, 4:7].to(like.dtype) if with_bias else 0.0)
        q_bar, delta = _centre(q_bar, draws[..., :3])
        gyro_std = self.base.process.gyro_noise * math.sqrt(dt)
        bias_std = self.base.process.bias_noise * math.sqrt(dt)
        means, kept = [], {}
        start = time.perf_counter()
        for t in range(steps):
            rate = actions[:, t].unsqueeze(1) - (bias if with_bias else 0.0)
            noise = torch.randn(
                batch, count, 3, dtype=like.dtype, device=like.device, generator=generator
            )
            members = quat.multiply(
                quat.multiply(q_bar.unsqueeze(1), quat.exp(delta)),
                quat.exp(rate * dt + gyro_std * noise),
            )
            mean_rate = rate.mean(1)
            reference_q = quat.normalize(quat.multiply(q_bar, quat.exp(mean_rate * dt)))
            delta = quat.log(quat.multiply(quat.conjugate(reference_q).unsqueeze(1), members))
            q_bar, delta = _centre(reference_q, delta)
            if with_bias:
                bias = bias + bias_std * torch.randn(
                    batch, count, 3, dtype=like.dtype, device=like.device, generator=generator
                )
            z = {name: observations[name][:, t] for name in ("acc", "mag")}
            step_masks = {name: masks[name][:, t] for name in ("acc", "mag")}
            z = {
                name: torch.where(step_masks[name].unsqueeze(-1), z[name], torch.ones_like(z[name]))
                for name in z
            }
            variances = self.variances(z, q_bar, reference)
            variances = {name: variances[name] * scales[name][:, t] for name in variances}
            step = EnsembleStep(z, step_masks, variances, features[:, t], reference, generator)
            q_bar, delta, bias, diagnostics = self.update(q_bar, delta, bias, step)
            for key, value in diagnostics.items():
                kept.setdefault(key, []).append(value)
            means.append(torch.cat([q_bar, bias.mean(1)], -1) if with_bias else q_bar)
        elapsed = time.perf_counter() - start
        deviations = (
            torch.cat([delta, bias - bias.mean(1, keepdim=True)], -1) if with_bias else delta
        )
        covariance = deviations.mT @ deviations / (count - 1)
        return FilterResult(
            means=torch.stack(means, dim=1),
            covariances=covariance.unsqueeze(1),
            step_time_s=elapsed / max(steps, 1),
            diagnostics={k: torch.stack(v, dim=1) for k, v in kept.items()},
            masks=dict(masks),
        )

    @property
    def error_dim(self) -> int:
        """Dimension d of the error state (6 with the bias, 3 without)."""
        return self.base.error_dim

    def _perturbed(
        self, z: Tensor, variance: Tensor, shape: torch.Size, generator: torch.Generator | None
    ) -> Tensor:
        eps = torch.randn(shape, dtype=z.dtype, device=z.device, generator=generator)
        return z.unsqueeze(1) + variance.sqrt()[:, None, None] * eps


class LearnedNoiseEnKF(EnsembleOrientationFilter):
    """dEnKF: the ensemble Kalman update over ``[δ, b]`` with the learned R (module docstring)."""

    kind = "denkf"

    def update(
        self, q_bar: Tensor, delta: Tensor, bias: Tensor, step: EnsembleStep
    ) -> tuple[Tensor, Tensor, Tensor, dict[str, Tensor]]:
        """Sequential perturbed-observation EnKF updates (acc, then mag); no diagnostics."""
        z, masks, variances, _, reference, generator = step
        with_bias = self.base.process.with_bias
        for name in ("acc", "mag"):
            predicted = self.predicted(name, q_bar, delta, reference)
            state = torch.cat([delta, bias], -1) if with_bias else delta
            perturbed = self._perturbed(z[name], variances[name], predicted.shape, generator)
            change, _, _ = ensemble_kalman_correction(
                state - state.mean(1, keepdim=True),
                predicted - predicted.mean(1, keepdim=True),
                perturbed - predicted,
                variances[name].unsqueeze(-1).expand(-1, 3),  # isotropic R as its diagonal
                gain="none",
            )
            change = torch.where(masks[name][:, None, None], change, torch.zeros_like(change))
            delta = delta + change[..., :3]
            if with_bias:
                bias = bias + change[..., 3:]
            q_bar, delta = _centre(q_bar, delta)
        return q_bar, delta, bias, {}


class AttentionGainFilter(EnsembleOrientationFilter):
    """The attention gain: per error dimension, a learned convex weight between prior and modality.

    α-MDF's gain with its diagonal mask is, index by index, ``x_i + Σ_m α_mi (y_mi - x_i)`` with
    ``α = softmax over the blocks [prior, modality 1, ...]`` shared by all members. Here the
    indices are the rotation error's coordinates in the basis ``[t1, t2, k]`` (two tilt axes and
    the vertical, :func:`tilt_heading_basis`): the accelerometer block is available on the tilt
    indices only, the magnetometer block on the heading index only (a block that does not inform
    an index is masked, as α-MDF masks a missing modality), so each index has the two blocks
    [prior, its modality] and one weight ``α_i ∈ [0, 1]`` (``1 - α_i`` stays with the prior).

    * The lifted observation of member e, ``y_e - x_e``, is the rotation that moves the member's
      predicted reading onto its perturbed reading ``z + √R ε_e``: for the accelerometer the
      shortest rotation between the two directions, for the magnetometer the rotation about k
      between their horizontal parts.
    * The block scores are ``-log var`` (the prior's ensemble variance on the index, the lifted
      observation's variance ``R / |h_⊥|²`` from the learned R) plus a learned correction
      ``MLP_m([features, log var_prior, log var_obs, |mean lift|])``, which starts at zero; so
      the untrained gain is the precision weighting ``α = P / (P + R')`` of a scalar Kalman
      update per index, and training learns when to deviate from it.
    * The bias, which neither modality observes directly, follows by the ensemble regression
      ``Δb_e = C_bδ C_δδ^-1 Δδ_e`` (what a Kalman gain does for an unobserved block).

    ``diagnostics["attention"]`` [B, T, 3] holds ``α`` per index (t1, t2, heading); a masked
    modality has α = 0 on its indices.
    """

    kind = "attention"

    def __init__(self, rate_hz: float, *, gain_hidden: Sequence[int] = (16,), **options) -> None:
        super().__init__(rate_hz, **options)
        self.gain_hidden = tuple(int(h) for h in gain_hidden)
        self.scores = nn.ModuleDict(
            {
                name: mlp((FEATURE_COUNT + 3, *self.gain_hidden, 1), activation="tanh")
                for name in ("acc", "mag")
            }
        ).double()
        with torch.no_grad():  # zero correction: the untrained gain is the precision weighting
            for net in self.scores.values():
                net[-1].weight.zero_()
                net[-1].bias.zero_()

    def config(self) -> dict:
        """The constructor options, ``gain_hidden`` included."""
        return {**super().config(), "gain_hidden": list(self.gain_hidden)}

    def lifted(
        self,
        name: str,
        q_bar: Tensor,
        delta: Tensor,
        z: Tensor,
        variance: Tensor,
        reference: Tensor,
        generator: torch.Generator | None,
    ) -> Tensor:
        """Per-member corrections ``y_e - x_e`` [B, E, 3] (sensor frame, rad) towards the perturbed reading."""
        predicted = self.predicted(name, q_bar, delta, reference)
        target = self._perturbed(z, variance, predicted.shape, generator)
        if name == "mag":
            k = self._vertical(q_bar).unsqueeze(1)
            predicted = predicted - k * (predicted * k).sum(-1, keepdim=True)
            target = target - k * (target * k).sum(-1, keepdim=True)
            sine = (torch.linalg.cross(target, predicted, dim=-1) * k).sum(-1, keepdim=True)
            return torch.atan2(sine, (target * predicted).sum(-1, keepdim=True)) * k
        axis = torch.linalg.cross(target, predicted, dim=-1)
        sine = axis.norm(dim=-1, keepdim=True)
        angle = torch.atan2(sine, (target * predicted).sum(-1, keepdim=True))
        return axis * (angle / sine.clamp_min(1e-12))

    def weights(self, prior_var: Tensor, obs_var: Tensor, lift: Tensor, features: Tensor) -> Tensor:
        """α [B, 3] from the prior and observation variances [B, 3], mean lifts [B, 3] and features [B, F]."""
        log_prior, log_obs = prior_var.clamp_min(1e-16).log(), obs_var.clamp_min(1e-16).log()
        alphas = []
        for index, name in ((0, "acc"), (1, "acc"), (2, "mag")):
            context = torch.cat(
                [
                    features,
                    log_prior[:, index : index + 1],
                    log_obs[:, index : index + 1],
                    lift[:, index : index + 1].abs() * 100.0,
                ],
                -1,
            )
            correction = self.scores[name](context)[:, 0]
            # softmax([s_prior, s_obs])[1] = sigmoid(s_obs - s_prior), with s = -log var + correction.
            alphas.append(torch.sigmoid(log_prior[:, index] - log_obs[:, index] + correction))
        return torch.stack(alphas, -1)

    def update(
        self, q_bar: Tensor, delta: Tensor, bias: Tensor, step: EnsembleStep
    ) -> tuple[Tensor, Tensor, Tensor, dict[str, Tensor]]:
        """Both modalities fused at once by the per-index weights; diagnostics ``attention`` [B, 3]."""
        z, masks, variances, features, reference, generator = step
        count = delta.shape[1]
        basis = tilt_heading_basis(self._vertical(q_bar))  # [B, 3, 3], columns t1, t2, k
        coords = delta @ basis  # [B, E, 3]
        lifts = {
            name: self.lifted(name, q_bar, delta, z[name], variances[name], reference, generator)
            @ basis
            for name in ("acc", "mag")
        }
        gravity = self.base.sensors["acc"].gravity
        horizontal = reference[:, :2].norm(dim=-1).clamp_min(1e-6)
        obs_var = torch.stack(
            [
                variances["acc"] / gravity**2,
                variances["acc"] / gravity**2,
                variances["mag"] / horizontal**2,
            ],
            -1,
        )
        prior_var = coords.var(dim=1) + 1e-12
        lift = torch.stack(
            [lifts["acc"][..., 0], lifts["acc"][..., 1], lifts["mag"][..., 2]], -1
        )  # [B, E, 3]
        alpha = self.weights(prior_var, obs_var, lift.mean(1), features)
        present = torch.stack([masks["acc"], masks["acc"], masks["mag"]], -1).to(alpha.dtype)
        alpha = alpha * present
        change = (alpha.unsqueeze(1) * lift) @ basis.mT  # back to the sensor frame, [B, E, 3]
        if self.base.process.with_bias:
            centred = delta - delta.mean(1, keepdim=True)
            bias_dev = bias - bias.mean(1, keepdim=True)
            c_dd = centred.mT @ centred / (count - 1) + 1e-12 * torch.eye(
                3, dtype=delta.dtype, device=delta.device
            )
            c_bd = bias_dev.mT @ centred / (count - 1)
            regression = torch.linalg.solve(c_dd, c_bd.mT).mT  # C_bδ C_δδ^-1 (C_δδ symmetric)
            bias = bias + change @ regression.mT
        q_bar, delta = _centre(q_bar, delta + change)
        return q_bar, delta, bias, {"attention": alpha}
