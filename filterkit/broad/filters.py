"""Classical quaternion filters for IMU orientation: error-state (multiplicative) EKF and UKF.

Parts, reusable on their own:

* :class:`QuaternionProcessModel` -- ``x = [q (4), b (3, optional)]``, action = gyroscope rate
  [3]; ``q_t = q_{t-1} * exp((gyr_t - b) dt)``, ``b_t = b_{t-1}``. It is a filterkit
  :class:`~filterkit.ProcessModel` (full-state rows, the quaternion renormalised on the way in), and
  it also gives the *error-state* pieces: ``retract`` (x ⊞ δ), ``local`` (y ⊟ x), the error
  transition Jacobian and the error-state process noise.
* :class:`GravityModel` (``"acc"``) -- ``h(x) = g R(q)^T e_z``: the specific force at rest in the
  sensor frame (ENU earth frame, z up, so the accelerometer reads +g along the sensor-frame
  vertical). Optional adaptive R grows with ``(|a| - g)^2`` (linear accelerations, tapping).
* :class:`MagneticFieldModel` (``"mag"``) -- ``h(x) = R(q)^T m_E`` with a reference field
  ``m_E = (0, |B| cos dip, -|B| sin dip)`` (north = the horizontal field direction), estimated per
  trial from the first second(s). ``heading_only=True`` lets the magnetometer correct only the
  heading: the error-state Jacobian is projected onto the earth-vertical rotation axis, so a
  disturbed field cannot tilt the estimate. Adaptive R grows with the deviation of the measured
  field's norm and dip from the reference (magnets nearby).

All three are filterkit models: ``Filter(process, {"acc": ..., "mag": ...}, update=KalmanUpdate())``
runs (an additive EKF on the 4-d quaternion, renormalised at every prediction). The *error-state*
filters below are the proper formulation and the ones benchmarked.

Why a separate filter class: filterkit's :class:`~filterkit.Filter` adds the update ``K r`` to the
mean and keeps a covariance in the same coordinates as the state. A unit quaternion lives on a
3-d manifold: the belief is a nominal quaternion plus a Gaussian over a 3-d rotation error (+ 3
bias), the update must be *injected* multiplicatively (``q <- q * exp(δθ)``) and the error reset to
zero after each update. :class:`ErrorStateFilter` does that bookkeeping and, at every step, hands
filterkit's own rules a Gaussian over the error state ``N(0, P)`` with the models wrapped as
error-state models (:class:`ErrorStateProcess`, :class:`ErrorStateSensor`). Any Gaussian
prediction/update rule plugs in -- :class:`~filterkit.KalmanUpdate` gives the multiplicative EKF
(MEKF), :class:`~filterkit.UnscentedUpdate` the error-state UKF (sigma points on the error, mapped
through ``x ⊞ δ``, in the spirit of USQUE), and a learned Gaussian update rule (attention gain,
heteroscedastic R through ``noises``) can reuse the same parts. The call is the filter's:
``(observations, *, initial, actions, masks, noises) -> FilterResult``, with ``means`` the full
state [B, T, D] (unit quaternions) and ``covariances`` the *error-state* covariance [B, T, d, d].

Noise parameters (:class:`NoiseParameters`) -- tuned on training trials by :func:`tune_noise`:
``gyro_noise`` σ_g (rad/s/√Hz: Q_θ = σ_g² dt I), ``bias_noise`` σ_b (rad/s/√s: Q_b = σ_b² dt I),
``acc_noise`` σ_a (m/s², R_acc = σ_a² I), ``mag_noise`` σ_m (µT, R_mag = σ_m² I), ``acc_adapt`` κ_a
(R_acc × (1 + κ_a (|a| - g)²)) and ``mag_adapt`` κ_m (R_mag × (1 + κ_m ((|m| - |B|)² + (|B| Δdip)²))).
Every parameter may be a float or a tensor [B] (one value per sequence, used by the batched tuner).
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, fields

import torch
from torch import Tensor, nn

from ..beliefs import Gaussian, symmetrize
from ..models.base import MeasurementModel, ProcessModel, autodiff_linearize
from ..prediction import LinearizedPrediction, PredictionRule, UnscentedPrediction
from ..result import FilterResult
from ..sigma_points import MerweScaledSigmaPoints
from ..updates.base import UpdateRule
from ..updates.kalman import KalmanUpdate
from ..updates.unscented import UnscentedUpdate
from . import quaternion as quat

GRAVITY = 9.81

__all__ = [
    "NoiseParameters",
    "QuaternionProcessModel",
    "GravityModel",
    "MagneticFieldModel",
    "ErrorStateProcess",
    "ErrorStateSensor",
    "ErrorStateFilter",
    "QuaternionEKF",
    "QuaternionUKF",
    "initial_orientation",
    "integrate_gyroscope",
    "tune_noise",
    "make_quaternion_filter",
    "TUNED_50HZ",
]


# --------------------------------------------------------------------------------------------
# Helpers


def per_row(value: Tensor, rows: int) -> Tensor:
    """A per-sequence tensor [B, ...] (or a scalar) broadcast to ``rows`` batch-major rows.

    filterkit flattens sets of points (sigma points, ensemble members) batch-major, ``[B, K] ->
    [B*K]``, so row ``n`` belongs to sequence ``n // K``.
    """
    if value.dim() == 0 or value.shape[0] == rows:
        return value
    if rows % value.shape[0]:
        raise ValueError(f"per-sequence value of batch {value.shape[0]} cannot serve {rows} rows")
    return value.repeat_interleave(rows // value.shape[0], dim=0)


def _eye(n: int, like: Tensor) -> Tensor:
    return torch.eye(n, dtype=like.dtype, device=like.device)


def _scalar_cov(var: Tensor, n: int, like: Tensor) -> Tensor:
    """``var`` ([] or [N]) times the identity: [1, n, n] or [N, n, n]."""
    eye = _eye(n, like)
    if var.dim() == 0:
        return (var * eye).unsqueeze(0)
    return var[:, None, None] * eye


def _log_param(module: nn.Module, name: str, value, learnable: bool, like: torch.dtype = torch.float64) -> None:
    tensor = torch.as_tensor(value, dtype=like).clone()
    if (tensor <= 0).any():
        raise ValueError(f"{name}: expected positive values, got {value!r}")
    log = tensor.log()
    if learnable:
        module.register_parameter(f"log_{name}", nn.Parameter(log))
    else:
        module.register_buffer(f"log_{name}", log)


@dataclass
class NoiseParameters:
    """Noise densities and adaptation gains of the quaternion filters (see the module docstring).

    The defaults come from a first run of :func:`tune_noise` (EKF, 50 Hz, the default training
    trials of :mod:`filterkit.broad.benchmark`, started from σ_g = 0.01, σ_b = 1e-4, σ_a = 0.5,
    σ_m = 2, κ_a = 1, κ_m = 0.02 with log-steps 1, 0.5, 0.25 and moves ±1, ±2 -- a mean training
    total RMSE of 15.6 deg before and 3.13 deg after); the benchmark refines them further.
    """

    gyro_noise: float | Tensor = 0.003679
    bias_noise: float | Tensor = 3.679e-05
    acc_noise: float | Tensor = 2.241
    mag_noise: float | Tensor = 14.78
    acc_adapt: float | Tensor = 20.09
    mag_adapt: float | Tensor = 0.4017

    def as_dict(self) -> dict[str, float]:
        """``{name: value}`` of every parameter: a float, or a list for a per-sequence tensor [B]."""
        return {k: float(v) if not isinstance(v, Tensor) or v.dim() == 0 else v.tolist() for k, v in asdict(self).items()}

    @classmethod
    def names(cls) -> tuple[str, ...]:
        """The parameter names in field order (``gyro_noise``, ``bias_noise``, ``acc_noise``, ...)."""
        return tuple(f.name for f in fields(cls))


TUNED_50HZ = NoiseParameters(
    gyro_noise=0.002865,
    bias_noise=4.724e-05,
    acc_noise=2.241,
    mag_noise=11.51,
    acc_adapt=102.0,
    mag_adapt=0.4017,
)
"""EKF noise parameters from ``python -m filterkit.broad.benchmark --rate 50`` (:func:`tune_noise`
at 50 Hz on the default training trials ``DEFAULT_TRAIN``, starting from the defaults): mean
training total RMSE 2.99 deg. A good start for the UKF, other rates and learned filters."""


# --------------------------------------------------------------------------------------------
# Models


class QuaternionProcessModel(ProcessModel):
    """Gyroscope strapdown integration, ``x = [q, b]`` (``with_bias``) or ``x = q``.

    ``forward`` (full state, rows [N, D], action [N, 3]): ``q' = normalize(q) * exp((a - b) dt)``.
    Error state ``δ = [δθ, δb]`` (d = 6, or 3 without bias): ``x ⊞ δ = [q * exp(δθ), b + δb]``,
    with δθ in the sensor (local) frame.
    """

    def __init__(
        self,
        dt: float,
        *,
        with_bias: bool = True,
        gyro_noise: float | Tensor = NoiseParameters.gyro_noise,
        bias_noise: float | Tensor = NoiseParameters.bias_noise,
        learnable: bool = False,
        jitter: float = 1e-12,
    ) -> None:
        super().__init__(7 if with_bias else 4, 3)
        if not dt > 0:
            raise ValueError(f"dt: expected a positive time step, got {dt!r}")
        self.dt = float(dt)
        self.with_bias = bool(with_bias)
        self.error_dim = 6 if with_bias else 3
        self.jitter = float(jitter)
        _log_param(self, "gyro_noise", gyro_noise, learnable)
        _log_param(self, "bias_noise", bias_noise, learnable)

    @property
    def gyro_noise(self) -> Tensor:
        """Gyroscope noise density σ_g (rad/s/√Hz), [] or [B]; stored as its log."""
        return self.log_gyro_noise.exp()

    @property
    def bias_noise(self) -> Tensor:
        """Gyroscope bias random walk σ_b (rad/s/√s), [] or [B]; stored as its log."""
        return self.log_bias_noise.exp()

    def _rate(self, state: Tensor, action: Tensor) -> Tensor:
        return action - state[:, 4:7] if self.with_bias else action

    def forward(self, state: Tensor, action: Tensor | None = None) -> Tensor:
        """Next full state [N, D] from ``state`` [N, D] and the gyroscope ``action`` [N, 3] (rad/s).

        ``q' = normalize(q) * exp((a - b) dt)`` (``b = 0`` without bias); the bias is carried over.
        """
        q = quat.normalize(state[:, :4])
        moved = quat.multiply(q, quat.exp(self._rate(state, action) * self.dt))
        return torch.cat([moved, state[:, 4:]], dim=-1)

    # Error-state geometry -------------------------------------------------------------------

    def retract(self, state: Tensor, delta: Tensor) -> Tensor:
        """``x ⊞ δ`` for rows ``state`` [N, D], ``delta`` [N, d]."""
        q = quat.normalize(quat.multiply(state[:, :4], quat.exp(delta[:, :3])))
        if not self.with_bias:
            return q
        return torch.cat([q, state[:, 4:7] + delta[:, 3:6]], dim=-1)

    def local(self, state: Tensor, other: Tensor) -> Tensor:
        """``other ⊟ state``: the error δ [N, d] with ``state ⊞ δ = other``."""
        dtheta = quat.log(quat.multiply(quat.conjugate(state[:, :4]), other[:, :4]))
        if not self.with_bias:
            return dtheta
        return torch.cat([dtheta, other[:, 4:7] - state[:, 4:7]], dim=-1)

    def error_linearize(self, state: Tensor, action: Tensor) -> tuple[Tensor, Tensor]:
        """``(f(state, action) [N, D], F [N, d, d])``: the error transition ``δ' = F δ``.

        ``δθ' = exp(-ω dt) δθ - dt δb`` (first order), ``δb' = δb``, with ``ω = a - b``.
        """
        step = self._rate(state, action) * self.dt
        rot_t = quat.to_rotation_matrix(quat.exp(step)).mT  # [N, 3, 3] rotation by -ω dt
        moved = self.forward(state, action)
        if not self.with_bias:
            return moved, rot_t
        rows = state.shape[0]
        jac = torch.zeros(rows, 6, 6, dtype=state.dtype, device=state.device)
        jac[:, :3, :3] = rot_t
        jac[:, :3, 3:] = -self.dt * _eye(3, state)
        jac[:, 3:, 3:] = _eye(3, state)
        return moved, jac

    def error_noise_covariance(self, state: Tensor, action: Tensor | None = None) -> Tensor:
        """Q over the error state [N | 1, d, d]: ``diag(σ_g² dt I, σ_b² dt I)``."""
        rows = state.shape[0]
        gyro = per_row(self.gyro_noise, rows) ** 2 * self.dt
        theta = _scalar_cov(gyro, 3, state)
        if not self.with_bias:
            return theta
        bias = _scalar_cov(per_row(self.bias_noise, rows) ** 2 * self.dt, 3, state)
        zeros = torch.zeros(max(theta.shape[0], bias.shape[0]), 3, 3, dtype=state.dtype, device=state.device)
        theta, bias = theta.expand_as(zeros), bias.expand_as(zeros)
        return torch.cat([torch.cat([theta, zeros], -1), torch.cat([zeros, bias], -1)], -2)

    def retract_jacobian(self, state: Tensor) -> Tensor:
        """``d (x ⊞ δ) / d δ`` at δ = 0: [N, D, d] (``q * (0, δθ/2)`` for the quaternion block)."""
        q = quat.normalize(state[:, :4])
        basis = torch.cat([torch.zeros(3, 1, dtype=q.dtype, device=q.device), 0.5 * _eye(3, q)], dim=-1)  # [3, 4]
        xi = quat.multiply(q[:, None, :], basis[None]).mT  # [N, 4, 3]
        if not self.with_bias:
            return xi
        rows = state.shape[0]
        out = torch.zeros(rows, 7, 6, dtype=state.dtype, device=state.device)
        out[:, :4, :3] = xi
        out[:, 4:, 3:] = _eye(3, state)
        return out

    def noise_covariance(self, state: Tensor, action: Tensor | None = None) -> Tensor:
        """Q in full-state coordinates [N, D, D]: ``G Q_err G^T`` plus a tiny jitter (keeps it PD)."""
        g = self.retract_jacobian(state)
        q_err = self.error_noise_covariance(state, action)
        return symmetrize(g @ q_err @ g.mT) + self.jitter * _eye(self.state_dim, state)


class GravityModel(MeasurementModel):
    """Accelerometer: ``h(x) = g R(q)^T e_z`` (m/s²), R = σ_a² I (times the adaptive factor)."""

    def __init__(
        self,
        state_dim: int = 7,
        *,
        noise: float | Tensor = NoiseParameters.acc_noise,
        adapt: float | Tensor = NoiseParameters.acc_adapt,
        gravity: float = GRAVITY,
        learnable: bool = False,
    ) -> None:
        super().__init__(state_dim, 3)
        self.gravity = float(gravity)
        _log_param(self, "noise", noise, learnable)
        _log_param(self, "adapt", adapt, learnable)

    @property
    def noise(self) -> Tensor:
        """Accelerometer noise σ_a (m/s²), [] or [B]; stored as its log."""
        return self.log_noise.exp()

    @property
    def adapt(self) -> Tensor:
        """Adaptation gain κ_a (1/(m/s²)²) of R_acc × (1 + κ_a (|a| - g)²), [] or [B]."""
        return self.log_adapt.exp()

    def forward(self, state: Tensor) -> Tensor:
        """Predicted accelerometer reading at rest [N, 3] (m/s²): ``g R(q)^T e_z`` for ``state`` [N, D]."""
        up = torch.zeros(3, dtype=state.dtype, device=state.device)
        up[2] = self.gravity
        return quat.rotate_inverse(quat.normalize(state[:, :4]), up.expand(state.shape[0], 3))

    def noise_covariance(self, state: Tensor) -> Tensor:
        """Constant R = σ_a² I, [1, 3, 3] (or [N, 3, 3] per sequence); adaptive R: ``observation_noise``."""
        return _scalar_cov(per_row(self.noise, state.shape[0]) ** 2, 3, state)

    def error_linearize(self, state: Tensor, error_dim: int) -> tuple[Tensor, Tensor]:
        """``(h [N, 3], dh/dδ [N, 3, d])`` at ``state`` (δ = 0): ``dh/dδθ = skew(h)``."""
        h = self.forward(state)
        jac = torch.zeros(state.shape[0], 3, error_dim, dtype=state.dtype, device=state.device)
        jac[:, :, :3] = quat.skew(h)
        return h, jac

    def observation_noise(self, state: Tensor, observation: Tensor, adaptive: bool = True) -> Tensor:
        """R for this step [N, 3, 3]: σ_a² (1 + κ_a (|a| - g)²) I."""
        var = per_row(self.noise, state.shape[0]) ** 2
        if adaptive:
            excess = observation.norm(dim=-1) - self.gravity
            var = var * (1.0 + per_row(self.adapt, state.shape[0]) * excess * excess)
        return _scalar_cov(var.expand(state.shape[0]) if var.dim() == 0 else var, 3, state)


class MagneticFieldModel(MeasurementModel):
    """Magnetometer: ``h(x) = R(q)^T m_E`` (µT) for the earth-frame reference field ``m_E``.

    ``reference`` is [3] or per sequence [B, 3]; None means "estimate it at the start of every
    run" (:class:`ErrorStateFilter` does, from the first seconds; see :func:`initial_orientation`).
    With ``heading_only`` the error-state filters use only the heading information.
    """

    def __init__(
        self,
        state_dim: int = 7,
        *,
        reference: Tensor | None = None,
        noise: float | Tensor = NoiseParameters.mag_noise,
        adapt: float | Tensor = NoiseParameters.mag_adapt,
        heading_only: bool = True,
        learnable: bool = False,
    ) -> None:
        super().__init__(state_dim, 3)
        self.heading_only = bool(heading_only)
        self.reference = reference
        _log_param(self, "noise", noise, learnable)
        _log_param(self, "adapt", adapt, learnable)

    @property
    def noise(self) -> Tensor:
        """Magnetometer noise σ_m (µT), [] or [B]; stored as its log."""
        return self.log_noise.exp()

    @property
    def adapt(self) -> Tensor:
        """Adaptation gain κ_m (1/µT²) of R_mag × (1 + κ_m ((|m| - |B|)² + (|B| Δdip)²)), [] or [B]."""
        return self.log_adapt.exp()

    def with_reference(self, reference: Tensor) -> "MagneticFieldModel":
        """A shallow copy with another reference field (shares the noise parameters)."""
        clone = object.__new__(type(self))
        clone.__dict__ = dict(self.__dict__)
        clone._parameters = self._parameters
        clone._buffers = self._buffers
        clone._modules = self._modules
        clone.reference = reference
        return clone

    def _reference_rows(self, state: Tensor) -> Tensor:
        if self.reference is None:
            raise ValueError("MagneticFieldModel: no reference field; pass reference= or use ErrorStateFilter")
        ref = self.reference.to(state)
        if ref.dim() == 1:
            return ref.expand(state.shape[0], 3)
        return per_row(ref, state.shape[0])

    @staticmethod
    def _h(state: Tensor, reference: Tensor) -> Tensor:
        return quat.rotate_inverse(quat.normalize(state[:, :4]), reference)

    def forward(self, state: Tensor) -> Tensor:
        """Predicted magnetometer reading [N, 3] (µT): ``R(q)^T m_E`` with the reference field ``m_E``.

        Raises ValueError when no ``reference`` is set.
        """
        return self._h(state, self._reference_rows(state))

    def linearize(self, state: Tensor) -> tuple[Tensor, Tensor]:
        """``(h(state) [N, 3], dh/dx [N, 3, D])`` over the full state, by autodiff."""
        # The per-row reference goes in as a row input so that autodiff's row copies keep it aligned.
        return autodiff_linearize(self._h, state, self._reference_rows(state))

    def noise_covariance(self, state: Tensor) -> Tensor:
        """Constant R = σ_m² I, [1, 3, 3] (or [N, 3, 3] per sequence); adaptive R: ``observation_noise``."""
        return _scalar_cov(per_row(self.noise, state.shape[0]) ** 2, 3, state)

    def vertical(self, state: Tensor) -> Tensor:
        """The earth's up direction in the sensor frame, ``R(q)^T e_z`` [N, 3]."""
        up = torch.zeros(3, dtype=state.dtype, device=state.device)
        up[2] = 1.0
        return quat.rotate_inverse(quat.normalize(state[:, :4]), up.expand(state.shape[0], 3))

    def error_projection(self, state: Tensor, error_dim: int) -> Tensor | None:
        """Π [N, d, d] keeping only the rotation error about the earth vertical (heading_only), else None."""
        if not self.heading_only:
            return None
        k = self.vertical(state)
        proj = torch.zeros(state.shape[0], error_dim, error_dim, dtype=state.dtype, device=state.device)
        proj[:, :3, :3] = k.unsqueeze(-1) * k.unsqueeze(-2)
        return proj

    def error_linearize(self, state: Tensor, error_dim: int) -> tuple[Tensor, Tensor]:
        """``(h [N, 3], dh/dδ [N, 3, d])`` at δ = 0, projected on the heading with ``heading_only``."""
        h = self.forward(state)
        jac = torch.zeros(state.shape[0], 3, error_dim, dtype=state.dtype, device=state.device)
        jac[:, :, :3] = quat.skew(h)
        proj = self.error_projection(state, error_dim)
        return h, (jac if proj is None else jac @ proj)

    def observation_noise(self, state: Tensor, observation: Tensor, adaptive: bool = True) -> Tensor:
        """R for this step [N, 3, 3]: σ_m² (1 + κ_m ((|m| - |B|)² + (|B| Δdip)²)) I."""
        rows = state.shape[0]
        var = per_row(self.noise, rows) ** 2
        if adaptive:
            ref = self._reference_rows(state)
            ref_norm = ref.norm(dim=-1)
            norm = observation.norm(dim=-1).clamp_min(1e-9)
            up = self.vertical(state)
            dip = torch.asin((-(observation * up).sum(-1) / norm).clamp(-1.0, 1.0))
            ref_dip = torch.asin((-ref[:, 2] / ref_norm.clamp_min(1e-9)).clamp(-1.0, 1.0))
            deviation = (norm - ref_norm) ** 2 + (ref_norm * (dip - ref_dip)) ** 2
            var = var * (1.0 + per_row(self.adapt, rows) * deviation)
        return _scalar_cov(var.expand(rows) if var.dim() == 0 else var, 3, state)


# --------------------------------------------------------------------------------------------
# Error-state wrappers: filterkit models over δ at the current nominal state


class ErrorStateProcess(ProcessModel):
    """The process over the error state δ around a nominal state (set per step by the filter).

    ``f_err(δ, a) = f(x ⊞ δ, a) ⊟ f(x, a)``; ``linearize`` uses the model's analytic
    ``error_linearize`` when it has one, autodiff otherwise.
    """

    def __init__(self, process: QuaternionProcessModel) -> None:
        super().__init__(process.error_dim, process.action_dim)
        object.__setattr__(self, "_process", process)  # not a submodule: no duplicate parameters
        self.nominal: Tensor | None = None
        self.predicted: Tensor | None = None

    def set(self, nominal: Tensor, predicted: Tensor) -> None:
        """Set this step's nominal state ``x`` [B, D] and its prediction ``f(x, a)`` [B, D]."""
        self.nominal, self.predicted = nominal, predicted

    def _f(self, delta: Tensor, action: Tensor | None, nominal: Tensor, predicted: Tensor) -> Tensor:
        return self._process.local(predicted, self._process(self._process.retract(nominal, delta), action))

    def forward(self, delta: Tensor, action: Tensor | None = None) -> Tensor:
        """Predicted error [N, d]: ``f(x ⊞ δ, a) ⊟ f(x, a)`` for ``delta`` [N, d], gyroscope ``action`` [N, 3]."""
        rows = delta.shape[0]
        return self._f(delta, action, per_row(self.nominal, rows), per_row(self.predicted, rows))

    def linearize(self, delta: Tensor, action: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """``(f_err(δ) [N, d], F [N, d, d])``: analytic at δ = 0 (``error_linearize``), autodiff otherwise."""
        # The analytic Jacobian holds at δ = 0, where the error-state filters linearise.
        if hasattr(self._process, "error_linearize") and delta.shape[0] == self.nominal.shape[0] and not bool(delta.any()):
            _, jac = self._process.error_linearize(self.nominal, action)
            return torch.zeros_like(delta), jac
        rows = delta.shape[0]
        # Nominal rows go in as row inputs: autodiff tiles the rows, which per_row cannot know.
        return autodiff_linearize(self._f, delta, action, per_row(self.nominal, rows), per_row(self.predicted, rows))

    def noise_covariance(self, delta: Tensor, action: Tensor | None = None) -> Tensor:
        """Error-state process noise Q [N | 1, d, d] at the nominal state (``error_noise_covariance``)."""
        return self._process.error_noise_covariance(per_row(self.nominal, delta.shape[0]), action)


class ErrorStateSensor(MeasurementModel):
    """A measurement model over δ: ``h_err(δ) = h(x ⊞ Π δ)`` around the nominal state ``x``.

    Π is the sensor's ``error_projection`` (heading-only magnetometer) or the identity.
    """

    def __init__(self, sensor: MeasurementModel, process: QuaternionProcessModel) -> None:
        super().__init__(process.error_dim, sensor.obs_dim)
        object.__setattr__(self, "_sensor", sensor)
        object.__setattr__(self, "_process", process)
        self.nominal: Tensor | None = None
        self.projection: Tensor | None = None

    def set(self, sensor: MeasurementModel, nominal: Tensor) -> None:
        """Set the wrapped ``sensor`` and the nominal state ``x`` [B, D]; computes the projection Π."""
        object.__setattr__(self, "_sensor", sensor)
        self.nominal = nominal
        project = getattr(sensor, "error_projection", None)
        self.projection = project(nominal, self.state_dim) if project is not None else None

    def _h(self, delta: Tensor, nominal: Tensor, projection: Tensor | None = None) -> Tensor:
        if projection is not None:
            delta = (projection @ delta.unsqueeze(-1)).squeeze(-1)
        return self._sensor(self._process.retract(nominal, delta))

    def forward(self, delta: Tensor) -> Tensor:
        """Predicted observation [N, Dz]: ``h(x ⊞ Π δ)`` for ``delta`` [N, d]."""
        rows = delta.shape[0]
        projection = None if self.projection is None else per_row(self.projection, rows)
        return self._h(delta, per_row(self.nominal, rows), projection)

    def linearize(self, delta: Tensor) -> tuple[Tensor, Tensor]:
        """``(h_err(δ) [N, Dz], dh_err/dδ [N, Dz, d])``: the sensor's ``error_linearize`` at δ = 0, else autodiff."""
        analytic = getattr(self._sensor, "error_linearize", None)
        # The analytic Jacobian holds at δ = 0, where the error-state filters linearise.
        if analytic is not None and delta.shape[0] == self.nominal.shape[0] and not bool(delta.any()):
            return analytic(self.nominal, self.state_dim)
        rows = delta.shape[0]
        inputs = (per_row(self.nominal, rows),) + (() if self.projection is None else (per_row(self.projection, rows),))
        return autodiff_linearize(self._h, delta, *inputs)

    def noise_covariance(self, delta: Tensor) -> Tensor:
        """The wrapped sensor's R [N | 1, Dz, Dz] at the nominal state."""
        return self._sensor.noise_covariance(per_row(self.nominal, delta.shape[0]))


# --------------------------------------------------------------------------------------------
# Initialisation and the gyro-only baseline


def initial_orientation(
    acc: Tensor, mag: Tensor, *, mask: Tensor | None = None, steps: int = 50
) -> tuple[Tensor, Tensor]:
    """Orientation [B, 4] and earth-frame reference field [B, 3] from the first ``steps`` samples.

    TRIAD on the mean accelerometer (up) and magnetometer readings: earth z = measured up, x =
    east = mag × up, y = north. The reference field is the mean magnetometer reading rotated into
    that earth frame, ``(0, |B| cos dip, -|B| sin dip)``. Assumes the sensor is (nearly) at rest
    at the start, as in every BROAD trial.
    """
    a, m = acc[:, :steps], mag[:, :steps]
    if mask is not None:
        w = mask[:, :steps].to(acc.dtype).unsqueeze(-1)
        a_mean = (a * w).sum(1) / w.sum(1).clamp_min(1)
        m_mean = (m * w).sum(1) / w.sum(1).clamp_min(1)
    else:
        a_mean, m_mean = a.mean(1), m.mean(1)
    up = a_mean / a_mean.norm(dim=-1, keepdim=True)
    east = torch.linalg.cross(m_mean, up, dim=-1)
    east = east / east.norm(dim=-1, keepdim=True)
    north = torch.linalg.cross(up, east, dim=-1)
    r_es = torch.stack([east, north, up], dim=-2)  # rows: earth axes in sensor coordinates
    q0 = quat.from_rotation_matrix(r_es.mT)  # sensor -> earth is the transpose of earth -> sensor
    reference = (r_es @ m_mean.unsqueeze(-1)).squeeze(-1)
    reference = torch.stack([torch.zeros_like(reference[:, 0]), reference[:, 1], reference[:, 2]], dim=-1)
    return q0, reference


def integrate_gyroscope(gyr: Tensor, dt: float, initial: Tensor, bias: Tensor | None = None) -> Tensor:
    """Gyroscope-only strapdown integration: [B, T, 4] from ``initial`` [B, 4] (the baseline)."""
    q = quat.normalize(initial)
    steps = quat.exp((gyr if bias is None else gyr - bias.unsqueeze(1)) * dt)
    out = []
    for t in range(gyr.shape[1]):
        q = quat.normalize(quat.multiply(q, steps[:, t]))
        out.append(q)
    return torch.stack(out, dim=1)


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
                raise ValueError(f"sensors[{name!r}]: expected state_dim {process.state_dim}, got {sensor.state_dim}")
        self.update = update
        self.prediction = prediction if prediction is not None else update.default_prediction()
        self.adaptive = bool(adaptive)
        self.reset = bool(reset)
        self.init_seconds = float(init_seconds)
        self.initial_std = tuple(float(s) for s in initial_std)
        object.__setattr__(self, "_error_process", ErrorStateProcess(process))
        object.__setattr__(self, "_error_sensor", ErrorStateSensor(next(iter(self.sensors.values())), process))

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
        mean = q0 if not self.process.with_bias else torch.cat([q0, torch.zeros(batch, 3, dtype=q0.dtype, device=q0.device)], -1)
        return Gaussian(mean, self.initial_covariance(q0)), (reference if mag is not None else None)

    def initial_covariance(self, q0: Tensor) -> Tensor:
        """Error covariance [B, d, d] at orientation ``q0`` [B, 4] from ``initial_std``: tilt, heading
        (about the earth vertical, seen in the sensor frame) and bias standard deviations."""
        batch = q0.shape[0]
        tilt, heading, bias = self.initial_std
        k = quat.rotate_inverse(q0, torch.tensor([0.0, 0.0, 1.0], dtype=q0.dtype, device=q0.device).expand(batch, 3))
        kk = k.unsqueeze(-1) * k.unsqueeze(-2)
        p_theta = tilt**2 * (_eye(3, q0) - kk) + heading**2 * kk
        cov = torch.zeros(batch, self.error_dim, self.error_dim, dtype=q0.dtype, device=q0.device)
        cov[:, :3, :3] = p_theta
        if self.process.with_bias:
            cov[:, 3:, 3:] = bias**2 * _eye(3, q0)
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
                raise ValueError(f"observations: expected modalities among {list(self.sensors)}, got {name!r}")
        first = next(iter(observations.values()))
        batch, steps = first.shape[:2]
        if actions is None or actions.shape != (batch, steps, 3):
            got = None if actions is None else list(actions.shape)
            raise ValueError(f"actions: expected the gyroscope [B, T, 3] = [{batch}, {steps}, 3], got {got}")
        masks = {
            name: (masks[name] if masks is not None and name in masks else torch.ones(batch, steps, dtype=torch.bool, device=first.device))
            for name in observations
        }
        noises = dict(noises or {})
        scales = dict(noise_scales or {})
        for name, scale in scales.items():
            if name not in observations or scale.shape != (batch, steps):
                raise ValueError(f"noise_scales[{name!r}]: expected an observed modality's [B, T] = [{batch}, {steps}], got {list(scale.shape)}")
        sensors = dict(self.sensors)
        uses_mag = "mag" in observations and "mag" in sensors
        needs_reference = uses_mag and mag_reference is None and getattr(sensors["mag"], "reference", 0) is None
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
                return self._fast_kalman(observations, actions, masks, noises, scales, nominal, cov, sensors)
            return self._generic(observations, actions, masks, noises, scales, nominal, cov, sensors, diagnostics)
        finally:
            torch.set_num_threads(threads)

    def _generic(self, observations, actions, masks, noises, scales, nominal, cov, sensors, diagnostics) -> FilterResult:
        """The step loop with filterkit's prediction and update rules on the error state."""
        batch, steps = actions.shape[:2]
        zeros = torch.zeros(batch, self.error_dim, dtype=nominal.dtype, device=nominal.device)
        process, error_process, error_sensor = self.process, self._error_process, self._error_sensor
        means, covs, log_lik = [], [], torch.zeros(batch, dtype=nominal.dtype, device=nominal.device)
        kept: dict[str, list[Tensor]] = {}
        start = time.perf_counter()
        for t in range(steps):
            action = actions[:, t]
            predicted = process(nominal, action)
            error_process.set(nominal, predicted)
            prior = self.prediction(Gaussian(zeros, cov), error_process, action)
            nominal = process.retract(predicted, prior.mean) if self._moves(prior) else predicted
            cov = prior.covariance
            for name, sensor in sensors.items():
                if name not in observations:
                    continue
                z = observations[name][:, t]
                mask = masks[name][:, t]
                z = torch.where(mask.unsqueeze(-1), z, torch.zeros_like(z))
                if name in noises:
                    noise = noises[name][:, t]
                elif hasattr(sensor, "observation_noise"):
                    noise = sensor.observation_noise(nominal, z, self.adaptive)
                else:
                    noise = None
                if name in scales:
                    base = noise if noise is not None else sensor.noise_covariance(nominal)
                    noise = base * scales[name][:, t, None, None]
                error_sensor.set(sensor, nominal)
                out = self.update(
                    Gaussian(zeros, cov),
                    {name: z},
                    {name: mask},
                    {name: error_sensor},
                    noises=None if noise is None else {name: noise},
                )
                delta = out.belief.mean
                nominal = process.retract(nominal, delta)
                cov = out.belief.covariance
                if self.reset:
                    g = _eye(self.error_dim, cov).expand(batch, -1, -1).clone()
                    g[:, :3, :3] = g[:, :3, :3] - 0.5 * quat.skew(delta[:, :3])
                    cov = symmetrize(g @ cov @ g.mT)
                if out.log_likelihood is not None:
                    log_lik = log_lik + out.log_likelihood
                if diagnostics:
                    for key, value in out.diagnostics.items():
                        kept.setdefault(key, []).append(value)
            means.append(nominal)
            if self._keep_covariances or t == steps - 1:
                covs.append(cov)
        elapsed = time.perf_counter() - start
        return FilterResult(
            means=torch.stack(means, dim=1),
            covariances=torch.stack(covs, dim=1),
            step_time_s=elapsed / max(steps, 1),
            log_likelihood=log_lik,
            diagnostics={k: torch.stack(v, dim=1) for k, v in kept.items()},
            masks=masks,
        )

    def _fast_applies(self, sensors: Mapping[str, MeasurementModel]) -> bool:
        return (
            type(self.update) is KalmanUpdate
            and type(self.prediction) is LinearizedPrediction
            and type(self.process) is QuaternionProcessModel
            and all(type(m) in (GravityModel, MagneticFieldModel) for m in sensors.values())
        )

    def _fast_kalman(self, observations, actions, masks, noises, scales, nominal, cov, sensors) -> FilterResult:
        """Fused multiplicative EKF: the generic recursion with the models' Jacobians written out.

        Per step: ``q <- q * exp((gyr - b) dt)``, ``P <- F P F^T + Q``; per modality (in order):
        ``H = [skew(h) (Π), 0]``, Joseph update of P, injection ``q <- q * exp(δθ)``, ``b <- b + δb``
        and the reset ``P <- G P G^T``. Same operations as the generic path, fewer tensor calls.
        """
        from ..linalg import spd_inverse_logdet
        from ..updates.base import log_density_from_inverse

        process = self.process
        batch, steps = actions.shape[:2]
        d, dt, bias_on = self.error_dim, process.dt, process.with_bias
        like = nominal
        eye_d = _eye(d, like)
        eye3 = _eye(3, like)
        q = quat.normalize(nominal[:, :4])
        b = nominal[:, 4:7] if bias_on else None
        p = cov.clone()
        q_noise = process.error_noise_covariance(nominal).expand(batch, d, d)
        if bias_on:
            f_low = torch.cat([torch.zeros(3, 3, dtype=like.dtype, device=like.device), eye3], -1).expand(batch, 3, 6)
            f_bias = (-dt * eye3).expand(batch, 3, 3)
        ez = torch.zeros(batch, 3, dtype=like.dtype, device=like.device)
        ez[:, 2] = 1.0
        plan = []
        for name, sensor in sensors.items():
            if name not in observations:
                continue
            entry = {"name": name, "z": observations[name], "mask": masks[name], "noise": noises.get(name), "scale": scales.get(name)}
            entry["var"] = (per_row(sensor.noise, batch) ** 2).expand(batch)
            entry["adapt"] = (per_row(sensor.adapt, batch)).expand(batch) if self.adaptive else None
            if isinstance(sensor, GravityModel):
                entry["kind"], entry["g"] = "acc", sensor.gravity
            else:
                ref = sensor._reference_rows(like)
                entry["kind"], entry["ref"] = "mag", ref
                entry["ref_norm"] = ref.norm(dim=-1)
                entry["ref_dip"] = torch.asin((-ref[:, 2] / entry["ref_norm"].clamp_min(1e-9)).clamp(-1.0, 1.0))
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
                        dev = (norm - entry["ref_norm"]) ** 2 + (entry["ref_norm"] * (dip - entry["ref_dip"])) ** 2
                        var = entry["var"] * (1.0 + entry["adapt"] * dev)
                    else:
                        var = entry["var"]
                noise = entry["noise"][:, t] if entry["noise"] is not None else var[:, None, None] * eye3
                if entry["scale"] is not None:
                    noise = noise * entry["scale"][:, t, None, None]
                residual = z - h
                p_ht = p[:, :, :3] @ jac.mT  # [B, d, 3]
                s_mat = symmetrize(jac @ p_ht[:, :3, :] + noise)
                s_inv, log_det = spd_inverse_logdet(s_mat)
                gain = p_ht @ s_inv
                delta = (gain @ residual.unsqueeze(-1)).squeeze(-1)
                i_kh = eye_d - torch.cat([gain @ jac, torch.zeros(batch, d, d - 3, dtype=like.dtype, device=like.device)], -1) if d > 3 else eye_d - gain @ jac
                p_new = i_kh @ p @ i_kh.mT + gain @ noise @ gain.mT
                if self.reset:
                    g = eye_d - torch.nn.functional.pad(0.5 * quat.skew(delta[:, :3]), (0, d - 3, 0, d - 3))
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

    def _moves(self, prior: Gaussian) -> bool:
        """Whether the prediction rule shifts the error mean (sigma-point rules do, linearised do not)."""
        return not isinstance(self.prediction, LinearizedPrediction)


def _models(rate_hz: float, params: NoiseParameters, *, with_bias: bool, heading_only: bool, learnable: bool):
    dim = 7 if with_bias else 4
    process = QuaternionProcessModel(
        1.0 / rate_hz, with_bias=with_bias, gyro_noise=params.gyro_noise, bias_noise=params.bias_noise, learnable=learnable
    )
    sensors = {
        "acc": GravityModel(dim, noise=params.acc_noise, adapt=params.acc_adapt, learnable=learnable),
        "mag": MagneticFieldModel(dim, noise=params.mag_noise, adapt=params.mag_adapt, heading_only=heading_only, learnable=learnable),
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
        process, sensors = _models(rate_hz, params, with_bias=with_bias, heading_only=heading_only, learnable=learnable)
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
        process, sensors = _models(rate_hz, params, with_bias=with_bias, heading_only=heading_only, learnable=learnable)
        points = MerweScaledSigmaPoints(process.error_dim, alpha=alpha, beta=beta, kappa=kappa)
        super().__init__(process, sensors, update=UnscentedUpdate(points), prediction=UnscentedPrediction(points), **options)
        self.params = params


def make_quaternion_filter(kind: str, rate_hz: float, params: NoiseParameters | None = None, **options) -> ErrorStateFilter:
    """``"ekf"`` -> :class:`QuaternionEKF`, ``"ukf"`` -> :class:`QuaternionUKF`."""
    kinds = {"ekf": QuaternionEKF, "ukf": QuaternionUKF}
    if kind.lower() not in kinds:
        raise ValueError(f"kind: expected one of {sorted(kinds)}, got {kind!r}")
    return kinds[kind.lower()](rate_hz, params=params, **options)


# --------------------------------------------------------------------------------------------
# Tuning


def _repeat_params(candidates: list[dict[str, float]], trials: int, like: Tensor) -> NoiseParameters:
    """Candidate-major per-row parameters: row ``c * trials + j`` is candidate c on trial j."""
    values = {}
    for name in NoiseParameters.names():
        column = torch.tensor([c[name] for c in candidates], dtype=like.dtype, device=like.device)
        values[name] = column.repeat_interleave(trials)
    return NoiseParameters(**values)


def evaluate_candidates(
    kind: str,
    sequences,
    candidates: list[dict[str, float]],
    *,
    with_bias: bool = True,
    heading_only: bool = True,
) -> Tensor:
    """Total RMSE (deg) [C, B] of every candidate parameter set on every sequence, in one batched run."""
    from .metric import broad_errors

    batch = sequences.batch_size
    reps = len(candidates)
    params = _repeat_params(candidates, batch, sequences.actions)
    filt = make_quaternion_filter(kind, sequences.rate_hz, params, with_bias=with_bias, heading_only=heading_only)

    def tile(x: Tensor) -> Tensor:
        return x.repeat(reps, *([1] * (x.dim() - 1)))

    with torch.no_grad():
        result = filt(
            {k: tile(v) for k, v in sequences.observations.items()},
            actions=tile(sequences.actions),
            masks={k: tile(v) for k, v in sequences.masks.items()},
            keep_covariances=False,
        )
        errors = broad_errors(result.means, tile(sequences.states), tile(sequences.movement), tile(sequences.valid))
    return errors.total.reshape(reps, batch)


def tune_noise(
    kind: str,
    sequences,
    *,
    start: NoiseParameters | None = None,
    steps: Sequence[float] = (1.0, 0.5, 0.25),
    rounds_per_step: int = 2,
    moves: Sequence[int] = (-1, 1),
    tune: Sequence[str] | None = None,
    with_bias: bool = True,
    heading_only: bool = True,
    verbose: bool = False,
) -> tuple[NoiseParameters, list[dict]]:
    """Batched coordinate (pattern) search over the log noise parameters on *training* sequences.

    Procedure: objective = mean over the training trials of the BROAD total RMSE (deg). Each round
    evaluates, in one batched filter run, the current point, every tuned parameter moved alone by
    ``moves x s`` in natural-log space (default ``±s``), and the point that combines the improving single moves
    of the previous round. The best point evaluated so far becomes the next current point. The step
    ``s`` runs through ``steps``, ``rounds_per_step`` rounds each. Returns the best parameters and
    the history (one entry per round).
    """
    names = tuple(tune) if tune is not None else tuple(n for n in NoiseParameters.names() if with_bias or n != "bias_noise")
    current = {k: float(v) for k, v in asdict(start or NoiseParameters()).items()}
    history: list[dict] = []
    best_score, best_point = math.inf, dict(current)
    combined: dict[str, float] | None = None
    for s in steps:
        for _ in range(rounds_per_step):
            candidates = [dict(current)]
            for name in names:
                for move in moves:
                    c = dict(current)
                    c[name] = current[name] * math.exp(move * s)
                    candidates.append(c)
            if combined is not None and combined != current:
                candidates.append(combined)
            scores = evaluate_candidates(kind, sequences, candidates, with_bias=with_bias, heading_only=heading_only)
            mean = torch.nan_to_num(scores.mean(dim=1), nan=math.inf)
            centre = float(mean[0])
            index = int(mean.argmin())
            if float(mean[index]) < best_score:
                best_score, best_point = float(mean[index]), dict(candidates[index])
            combined = dict(current)
            for i, name in enumerate(names):
                width = len(moves)
                block = mean[1 + width * i : 1 + width * (i + 1)]
                j = int(block.argmin())
                if float(block[j]) < centre:
                    combined[name] = candidates[1 + width * i + j][name]
            history.append({"step": s, "centre": centre, "best": best_score, "point": dict(best_point), "evaluated": len(candidates)})
            if verbose:
                shown = {k: round(v, 5) for k, v in best_point.items()}
                print(f"[tune {kind}] step {s:.2f}: centre {centre:.3f} deg, best {best_score:.3f} deg {shown}", flush=True)
            current = dict(best_point)
    return NoiseParameters(**best_point), history
