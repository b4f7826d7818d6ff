"""Classical quaternion filters for IMU orientation: error-state (multiplicative) EKF and UKF.

The models are in :mod:`filterkit.apps.broad.imu_models`, the noise tuning in :mod:`filterkit.apps.broad.tuning`.

A unit quaternion lives on a 3-d manifold: the belief is a nominal quaternion plus a Gaussian over a
3-d rotation error (+ 3 bias), the update is *injected* multiplicatively (``q <- q * exp(δθ)``) and
the error reset after each update. That bookkeeping is the library's (:mod:`filterkit.manifold`):
:class:`ErrorStateFilter` runs one :class:`~filterkit.Filter` with a
:class:`~filterkit.manifold.ErrorStateUpdate` around any Gaussian update rule --
:class:`~filterkit.KalmanUpdate` gives the multiplicative EKF (MEKF),
:class:`~filterkit.UnscentedUpdate` the error-state UKF (sigma points on the error, mapped through
``x ⊞ δ``, in the spirit of USQUE) -- and adds what the IMU application needs: the start from the
first seconds of data, the magnetometer's reference field, the observation-dependent R and a fused
implementation of the same MEKF recursion for speed (``fast=True``, tested equal to the Filter's).
The call is the filter's: ``(observations, *, initial, actions, masks, noises) -> FilterResult``,
with ``means`` the full state [B, T, D] (unit quaternions) and ``covariances`` the *error-state*
covariance [B, T, d, d].
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping

import torch
from torch import Tensor, nn

from ... import quaternion as quat
from ...beliefs import Gaussian, symmetrize
from ...filter import Filter
from ...manifold import ErrorStatePrediction, ErrorStateUpdate, ManifoldGaussian
from ...models.base import MeasurementModel
from ...prediction import LinearizedPrediction, PredictionRule, UnscentedPrediction
from ...result import FilterResult
from ...rowwise import per_row
from ...sigma_points import MerweScaledSigmaPoints
from ...updates.base import UpdateRule
from ...updates.kalman import KalmanUpdate
from ...updates.unscented import UnscentedUpdate
from .imu_models import (
    GravityModel,
    MagneticFieldModel,
    NoiseParameters,
    QuaternionProcessModel,
    eye_like,
    initial_orientation,
)

__all__ = [
    "ErrorStateFilter",
    "QuaternionEKF",
    "QuaternionUKF",
    "make_quaternion_filter",
]


# --------------------------------------------------------------------------------------------
# The error-state filter


class ErrorStateFilter(nn.Module):
    """Error-state (multiplicative) filter over unit quaternions with any Gaussian filterkit rule.

    Args:
        process: a :class:`QuaternionProcessModel` (or any model with ``retract``/``local``,
            ``error_dim`` and ``error_noise_covariance``).
        sensors: {modality: model}, fused in this order (acc, then mag); models may define
            ``error_linearize``, ``error_projection`` and ``observation_noise`` (adaptive R).
        update: a Gaussian :class:`~filterkit.UpdateRule` acting on the error state.
        prediction: defaults to the update's (linearised for Kalman, unscented for UKF).
        adaptive: use the sensors' observation-dependent R (``observation_noise``).
        reset: apply the covariance reset ``P <- G P G^T``, ``G = I - skew(δθ/2)``, after injection.
        init_seconds: seconds of data for the initial orientation and the reference field.
        initial_std: ``(tilt, heading, bias)`` standard deviations of the initial error (rad, rad/s).
        fast: with :class:`~filterkit.KalmanUpdate`, the library's process and sensor models and
            no diagnostics, run a fused implementation of the same recursion (several times
            fewer tensor operations per step; equal to the generic path to round-off, see the tests).
        num_threads: torch CPU threads while filtering (restored afterwards). Tiny batched LAPACK
            calls (Cholesky of [B, 6, 6]) can be 100x slower with several threads on a busy CPU.
    """

    def __init__(
        self,
        process: QuaternionProcessModel,
        sensors: Mapping[str, MeasurementModel],
        *,
        update: UpdateRule,
        prediction: PredictionRule | None = None,
        adaptive: bool = True,
        reset: bool = True,
        init_seconds: float = 1.0,
        initial_std: tuple[float, float, float] = (math.radians(2.0), math.radians(5.0), 0.01),
        fast: bool = True,
        num_threads: int | None = 1,
    ) -> None:
        super().__init__()
        self.fast = bool(fast)
        self.num_threads = num_threads
        self.process = process
        self.sensors = nn.ModuleDict(dict(sensors))
        for name, sensor in self.sensors.items():
            if sensor.state_dim != process.state_dim:
                raise ValueError(
                    f"sensors[{name!r}]: expected state_dim {process.state_dim}, got {sensor.state_dim}"
                )
        self.update = update
        self.prediction = prediction if prediction is not None else update.default_prediction()
        self.adaptive = bool(adaptive)
        self.reset = bool(reset)
        self.init_seconds = float(init_seconds)
        self.initial_std = tuple(float(s) for s in initial_std)

    @property
    def state_dim(self) -> int:
        """Dimension D of the full state: 7 (quaternion + gyroscope bias) or 4."""
        return self.process.state_dim

    @property
    def error_dim(self) -> int:
        """Dimension d of the error state: 6 (rotation error + bias error) or 3."""
        return self.process.error_dim

    def initial_belief(
        self, observations: Mapping[str, Tensor], masks: Mapping[str, Tensor] | None = None
    ) -> tuple[Gaussian, Tensor | None]:
        """Nominal state [B, D] with error covariance [B, d, d] from the first seconds of data,
        and the magnetometer reference field [B, 3] (None without a magnetometer)."""
        acc, mag = observations.get("acc"), observations.get("mag")
        if acc is None:
            raise ValueError("initial: without an 'acc' observation give initial= explicitly")
        steps = max(1, int(round(self.init_seconds / self.process.dt)))
        mask = None if masks is None else masks.get("acc")
        if mag is None:
            # No magnetometer: heading 0 (any heading is as good; the metric removes it).
            fake = torch.zeros_like(acc)
            fake[..., 1] = 1.0
            mag_in = fake
        else:
            mag_in = mag
        q0, reference = initial_orientation(acc, mag_in, mask=mask, steps=steps)
        batch = q0.shape[0]
        mean = (
            q0
            if not self.process.with_bias
            else torch.cat([q0, torch.zeros(batch, 3, dtype=q0.dtype, device=q0.device)], -1)
        )
        return Gaussian(mean, self.initial_covariance(q0)), (reference if mag is not None else None)

    def initial_covariance(self, q0: Tensor) -> Tensor:
        """Error covariance [B, d, d] at orientation ``q0`` [B, 4] from ``initial_std``: tilt, heading
        (about the earth vertical, seen in the sensor frame) and bias standard deviations."""
        batch = q0.shape[0]
        tilt, heading, bias = self.initial_std
        k = quat.rotate_inverse(
            q0, torch.tensor([0.0, 0.0, 1.0], dtype=q0.dtype, device=q0.device).expand(batch, 3)
        )
        kk = k.unsqueeze(-1) * k.unsqueeze(-2)
        p_theta = tilt**2 * (eye_like(3, q0) - kk) + heading**2 * kk
        cov = torch.zeros(batch, self.error_dim, self.error_dim, dtype=q0.dtype, device=q0.device)
        cov[:, :3, :3] = p_theta
        if self.process.with_bias:
            cov[:, 3:, 3:] = bias**2 * eye_like(3, q0)
        return cov

    def forward(
        self,
        observations: Mapping[str, Tensor],
        *,
        initial: Gaussian | None = None,
        actions: Tensor,
        masks: Mapping[str, Tensor] | None = None,
        noises: Mapping[str, Tensor] | None = None,
        noise_scales: Mapping[str, Tensor] | None = None,
        mag_reference: Tensor | None = None,
        diagnostics: bool = False,
        keep_covariances: bool = True,
    ) -> FilterResult:
        """Filter whole sequences.

        Args:
            observations: {"acc": [B, T, 3], "mag": [B, T, 3]} (either may be left out).
            initial: Gaussian with the nominal full state ``mean`` [B, D] (x_{-1}) and the
                *error-state* covariance [B, d, d]; None: from the first ``init_seconds`` of data.
            actions: gyroscope [B, T, 3]; ``actions[:, t]`` drives the step into t.
            masks: {modality: [B, T] bool}; false skips that update.
            noises: {modality: [B, T, 3, 3]} measurement noise replacing R (learned, heteroscedastic).
            noise_scales: {modality: [B, T]} positive factors multiplying that modality's R (the
                sensor's, adaptive or not, or ``noises``): a learned heteroscedastic correction
                that leaves the classical filter unchanged where it is 1.
            mag_reference: the earth-frame field [B, 3]; default: the sensor's or estimated.
            diagnostics: keep per-step innovations, their covariances and gains.
            keep_covariances: False keeps only the last step's covariance ([B, 1, d, d]; saves
                memory in large tuning batches).

        Returns:
            :class:`~filterkit.FilterResult` with ``means`` [B, T, D] (unit quaternion first),
            ``covariances`` [B, T, d, d] over the error state, ``log_likelihood`` [B].
        """
        if not observations:
            raise ValueError("observations: expected at least one of 'acc', 'mag'")
        for name in observations:
            if name not in self.sensors:
                raise ValueError(
                    f"observations: expected modalities among {list(self.sensors)}, got {name!r}"
                )
        first = next(iter(observations.values()))
        batch, steps = first.shape[:2]
        if actions is None or actions.shape != (batch, steps, 3):
            got = None if actions is None else list(actions.shape)
            raise ValueError(
                f"actions: expected the gyroscope [B, T, 3] = [{batch}, {steps}, 3], got {got}"
            )
        masks = {
            name: (
                masks[name]
                if masks is not None and name in masks
                else torch.ones(batch, steps, dtype=torch.bool, device=first.device)
            )
            for name in observations
        }
        noises = dict(noises or {})
        scales = dict(noise_scales or {})
        for name, scale in scales.items():
            if name not in observations or scale.shape != (batch, steps):
                raise ValueError(
                    f"noise_scales[{name!r}]: expected an observed modality's [B, T] = [{batch}, {steps}], got {list(scale.shape)}"
                )
        sensors = dict(self.sensors)
        uses_mag = "mag" in observations and "mag" in sensors
        needs_reference = (
            uses_mag and mag_reference is None and getattr(sensors["mag"], "reference", 0) is None
        )
        if initial is None or needs_reference:
            estimated, reference = self.initial_belief(observations, masks)
            initial = estimated if initial is None else initial
            if needs_reference:
                mag_reference = reference
        if uses_mag and mag_reference is not None:
            sensors["mag"] = sensors["mag"].with_reference(mag_reference)

        nominal = initial.mean.expand(batch, self.state_dim)
        cov = initial.covariance.expand(batch, self.error_dim, self.error_dim)
        threads = torch.get_num_threads()
        if self.num_threads is not None and first.device.type == "cpu":
            torch.set_num_threads(self.num_threads)
        self._keep_covariances = bool(keep_covariances)
        try:
            if self.fast and not diagnostics and self._fast_applies(sensors):
                return self._fast_kalman(
                    observations, actions, masks, noises, scales, nominal, cov, sensors
                )
            return self._generic(
                observations, actions, masks, noises, scales, nominal, cov, sensors, diagnostics
            )
        finally:
            torch.set_num_threads(threads)

    def _generic(
        self, observations, actions, masks, noises, scales, nominal, cov, sensors, diagnostics
    ) -> FilterResult:
        """The library's :class:`~filterkit.Filter` with the error-state rules around this
        filter's prediction and update (the sensors carry this call's magnetometer reference)."""
        flt = Filter(
            self.process,
            sensors,
            update=ErrorStateUpdate(self.update, reset=self.reset, adaptive=self.adaptive),
            prediction=ErrorStatePrediction(self.prediction),
        )
        # A [B, T] scale reaches the error-state update as a per-step [B] factor on R; with a
        # given R as well, the two multiply into that R.
        per_step = dict(noises)
        for name, scale in scales.items():
            per_step[name] = noises[name] * scale[..., None, None] if name in noises else scale
        result = flt(
            observations,
            initial=ManifoldGaussian(nominal, cov, self.process),
            actions=actions,
            masks=masks,
            noises=per_step,
        )
        if not self._keep_covariances:
            result.covariances = result.covariances[:, -1:]
        if not diagnostics:
            result.diagnostics = {}
        return result

    def _fast_applies(self, sensors: Mapping[str, MeasurementModel]) -> bool:
        return (
            type(self.update) is KalmanUpdate
            and type(self.prediction) is LinearizedPrediction
            and type(self.process) is QuaternionProcessModel
            and all(type(m) in (GravityModel, MagneticFieldModel) for m in sensors.values())
        )

    def _fast_kalman(
        self, observations, actions, masks, noises, scales, nominal, cov, sensors
    ) -> FilterResult:
        """Fused multiplicative EKF: the generic recursion with the models' Jacobians written out.

        Per step: ``q <- q * exp((gyr - b) dt)``, ``P <- F P F^T + Q``; per modality (in order):
        ``H = [skew(h) (Π), 0]``, Joseph update of P, injection ``q <- q * exp(δθ)``, ``b <- b + δb``
        and the reset ``P <- G P G^T``. Same operations as the generic path, fewer tensor calls.
        """
        from ...linalg import spd_inverse_logdet
        from ...updates.base import log_density_from_inverse

        process = self.process
        batch, steps = actions.shape[:2]
        d, dt, bias_on = self.error_dim, process.dt, process.with_bias
        like = nominal
        eye_d = eye_like(d, like)
        eye3 = eye_like(3, like)
        q = quat.normalize(nominal[:, :4])
        b = nominal[:, 4:7] if bias_on else None
        p = cov.clone()
        q_noise = process.error_noise_covariance(nominal).expand(batch, d, d)
        if bias_on:
            f_low = torch.cat(
                [torch.zeros(3, 3, dtype=like.dtype, device=like.device), eye3], -1
            ).expand(batch, 3, 6)
            f_bias = (-dt * eye3).expand(batch, 3, 3)
        ez = torch.zeros(batch, 3, dtype=like.dtype, device=like.device)
        ez[:, 2] = 1.0
        plan = []
        for name, sensor in sensors.items():
            if name not in observations:
                continue
            entry = {
                "name": name,
                "z": observations[name],
                "mask": masks[name],
                "noise": noises.get(name),
                "scale": scales.get(name),
            }
            entry["var"] = (per_row(sensor.noise, batch) ** 2).expand(batch)
            entry["adapt"] = (per_row(sensor.adapt, batch)).expand(batch) if self.adaptive else None
            if isinstance(sensor, GravityModel):
                entry["kind"], entry["g"] = "acc", sensor.gravity
            else:
                ref = sensor._reference_rows(like)
                entry["kind"], entry["ref"] = "mag", ref
                entry["ref_norm"] = ref.norm(dim=-1)
                entry["ref_dip"] = torch.asin(
                    (-ref[:, 2] / entry["ref_norm"].clamp_min(1e-9)).clamp(-1.0, 1.0)
                )
                entry["heading_only"] = sensor.heading_only
            plan.append(entry)
        means, covs = [], []
        log_lik = torch.zeros(batch, dtype=like.dtype, device=like.device)
        start = time.perf_counter()
        for t in range(steps):
            rate = actions[:, t] if b is None else actions[:, t] - b
            dq = quat.exp(rate * dt)
            q = quat.normalize(quat.multiply(q, dq))
            rot_t = quat.to_rotation_matrix(dq).mT
            if bias_on:
                f = torch.cat([torch.cat([rot_t, f_bias], -1), f_low], -2)
            else:
                f = rot_t
            p = f @ p @ f.mT + q_noise
            for entry in plan:
                z = entry["z"][:, t]
                mask = entry["mask"][:, t]
                z = torch.where(mask.unsqueeze(-1), z, torch.zeros_like(z))
                up = quat.rotate_inverse(q, ez)
                if entry["kind"] == "acc":
                    h = entry["g"] * up
                    jac = quat.skew(h)
                    if entry["adapt"] is not None:
                        excess = z.norm(dim=-1) - entry["g"]
                        var = entry["var"] * (1.0 + entry["adapt"] * excess * excess)
                    else:
                        var = entry["var"]
                else:
                    h = quat.rotate_inverse(q, entry["ref"])
                    jac = quat.skew(h)
                    if entry["heading_only"]:
                        jac = jac @ (up.unsqueeze(-1) * up.unsqueeze(-2))
                    if entry["adapt"] is not None:
                        norm = z.norm(dim=-1).clamp_min(1e-9)
                        dip = torch.asin((-(z * up).sum(-1) / norm).clamp(-1.0, 1.0))
                        dev = (norm - entry["ref_norm"]) ** 2 + (
                            entry["ref_norm"] * (dip - entry["ref_dip"])
                        ) ** 2
                        var = entry["var"] * (1.0 + entry["adapt"] * dev)
                    else:
                        var = entry["var"]
                noise = (
                    entry["noise"][:, t]
                    if entry["noise"] is not None
                    else var[:, None, None] * eye3
                )
                if entry["scale"] is not None:
                    noise = noise * entry["scale"][:, t, None, None]
                residual = z - h
                p_ht = p[:, :, :3] @ jac.mT  # [B, d, 3]
                s_mat = symmetrize(jac @ p_ht[:, :3, :] + noise)
                s_inv, log_det = spd_inverse_logdet(s_mat)
                gain = p_ht @ s_inv
                delta = (gain @ residual.unsqueeze(-1)).squeeze(-1)
                i_kh = (
                    eye_d
                    - torch.cat(
                        [
                            gain @ jac,
                            torch.zeros(batch, d, d - 3, dtype=like.dtype, device=like.device),
                        ],
                        -1,
                    )
                    if d > 3
                    else eye_d - gain @ jac
                )
                p_new = i_kh @ p @ i_kh.mT + gain @ noise @ gain.mT
                if self.reset:
                    g = eye_d - torch.nn.functional.pad(
                        0.5 * quat.skew(delta[:, :3]), (0, d - 3, 0, d - 3)
                    )
                    p_new = g @ p_new @ g.mT
                p_new = symmetrize(p_new)
                q_new = quat.normalize(quat.multiply(q, quat.exp(delta[:, :3])))
                keep = mask.unsqueeze(-1)
                q = torch.where(keep, q_new, q)
                if bias_on:
                    b = torch.where(keep, b + delta[:, 3:6], b)
                p = torch.where(keep.unsqueeze(-1), p_new, p)
                ll = log_density_from_inverse(residual, s_inv, log_det)
                log_lik = log_lik + torch.where(mask, ll, torch.zeros_like(ll))
            means.append(q if b is None else torch.cat([q, b], -1))
            if self._keep_covariances or t == steps - 1:
                covs.append(p)
        elapsed = time.perf_counter() - start
        return FilterResult(
            means=torch.stack(means, dim=1),
            covariances=torch.stack(covs, dim=1),
            step_time_s=elapsed / max(steps, 1),
            log_likelihood=log_lik,
            masks=masks,
        )


def _models(
    rate_hz: float, params: NoiseParameters, *, with_bias: bool, heading_only: bool, learnable: bool
):
    dim = 7 if with_bias else 4
    process = QuaternionProcessModel(
        1.0 / rate_hz,
        with_bias=with_bias,
        gyro_noise=params.gyro_noise,
        bias_noise=params.bias_noise,
        learnable=learnable,
    )
    sensors = {
        "acc": GravityModel(
            dim, noise=params.acc_noise, adapt=params.acc_adapt, learnable=learnable
        ),
        "mag": MagneticFieldModel(
            dim,
            noise=params.mag_noise,
            adapt=params.mag_adapt,
            heading_only=heading_only,
            learnable=learnable,
        ),
    }
    return process, sensors


class QuaternionEKF(ErrorStateFilter):
    """Multiplicative (error-state) EKF: gyroscope prediction, accelerometer and magnetometer updates.

    ``QuaternionEKF(rate_hz, params=NoiseParameters(...))``; call it like any filterkit filter
    (``observations, *, actions, initial=None, masks=None``); see :class:`ErrorStateFilter`.
    """

    def __init__(
        self,
        rate_hz: float,
        *,
        params: NoiseParameters | None = None,
        with_bias: bool = True,
        heading_only: bool = True,
        learnable: bool = False,
        **options,
    ) -> None:
        params = params or NoiseParameters()
        process, sensors = _models(
            rate_hz, params, with_bias=with_bias, heading_only=heading_only, learnable=learnable
        )
        super().__init__(process, sensors, update=KalmanUpdate(), **options)
        self.params = params


class QuaternionUKF(ErrorStateFilter):
    """Error-state UKF: Merwe sigma points on the error state (d = 6 with bias), mapped by ``x ⊞ δ``.

    The predicted error mean (non-zero for sigma points) is injected into the nominal state, so
    the nominal quaternion stays the mean orientation and unit at every step.
    """

    def __init__(
        self,
        rate_hz: float,
        *,
        params: NoiseParameters | None = None,
        with_bias: bool = True,
        heading_only: bool = True,
        learnable: bool = False,
        alpha: float = 1.0,
        beta: float = 2.0,
        kappa: float = 0.0,
        **options,
    ) -> None:
        params = params or NoiseParameters()
        process, sensors = _models(
            rate_hz, params, with_bias=with_bias, heading_only=heading_only, learnable=learnable
        )
        points = MerweScaledSigmaPoints(process.error_dim, alpha=alpha, beta=beta, kappa=kappa)
        super().__init__(
            process,
            sensors,
            update=UnscentedUpdate(points),
            prediction=UnscentedPrediction(points),
            **options,
        )
        self.params = params


def make_quaternion_filter(
    kind: str, rate_hz: float, params: NoiseParameters | None = None, **options
) -> ErrorStateFilter:
    """``"ekf"`` -> :class:`QuaternionEKF`, ``"ukf"`` -> :class:`QuaternionUKF`."""
    kinds = {"ekf": QuaternionEKF, "ukf": QuaternionUKF}
    if kind.lower() not in kinds:
        raise ValueError(f"kind: expected one of {sorted(kinds)}, got {kind!r}")
    return kinds[kind.lower()](rate_hz, params=params, **options)
