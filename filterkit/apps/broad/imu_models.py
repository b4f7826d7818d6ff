"""The quaternion models of IMU orientation: gyroscope process, gravity and magnetic-field sensors.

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
filters of :mod:`filterkit.apps.broad.orientation_filters` are the proper formulation and the ones benchmarked.

Noise parameters (:class:`NoiseParameters`) -- tuned on training trials by :func:`tune_noise`:
``gyro_noise`` σ_g (rad/s/√Hz: Q_θ = σ_g² dt I), ``bias_noise`` σ_b (rad/s/√s: Q_b = σ_b² dt I),
``acc_noise`` σ_a (m/s², R_acc = σ_a² I), ``mag_noise`` σ_m (µT, R_mag = σ_m² I), ``acc_adapt`` κ_a
(R_acc × (1 + κ_a (|a| - g)²)) and ``mag_adapt`` κ_m (R_mag × (1 + κ_m ((|m| - |B|)² + (|B| Δdip)²))).
Every parameter may be a float or a tensor [B] (one value per sequence, used by the batched tuner).

Also here: :func:`initial_orientation` (TRIAD at rest) and :func:`integrate_gyroscope` (the
gyro-only baseline).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields

import torch
from torch import Tensor, nn

from ... import quaternion as quat
from ...beliefs import symmetrize
from ...draws import draw
from ...models.base import MeasurementModel, ProcessModel, autodiff_linearize
from ...rowwise import per_row

GRAVITY = 9.81

__all__ = [
    "GRAVITY",
    "NoiseParameters",
    "TUNED_50HZ",
    "QuaternionProcessModel",
    "GravityModel",
    "MagneticFieldModel",
    "initial_orientation",
    "integrate_gyroscope",
    "eye_like",
]


# --------------------------------------------------------------------------------------------
# Helpers


def eye_like(n: int, like: Tensor) -> Tensor:
    """The n x n identity in ``like``'s dtype and device."""
    return torch.eye(n, dtype=like.dtype, device=like.device)


def _row_column(value: Tensor) -> Tensor:
    """A scalar [] as is, per-row values [N] as a column [N, 1] (to scale rows [N, k])."""
    return value if value.dim() == 0 else value.unsqueeze(-1)


def _scalar_cov(var: Tensor, n: int, like: Tensor) -> Tensor:
    """``var`` ([] or [N]) times the identity: [1, n, n] or [N, n, n]."""
    eye = eye_like(n, like)
    if var.dim() == 0:
        return (var * eye).unsqueeze(0)
    return var[:, None, None] * eye


def _rotation_block(jac: Tensor, error_dim: int) -> Tensor:
    """An observation's Jacobian [N, 3, 3] on the rotation error, padded with the zero bias block: [N, 3, d]."""
    return torch.nn.functional.pad(jac, (0, error_dim - 3))


def _log_param(
    module: nn.Module, name: str, value, learnable: bool, like: torch.dtype = torch.float64
) -> None:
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
    trials of :mod:`filterkit.apps.broad.benchmark`, started from σ_g = 0.01, σ_b = 1e-4, σ_a = 0.5,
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
        return {
            k: float(v) if not isinstance(v, Tensor) or v.dim() == 0 else v.tolist()
            for k, v in asdict(self).items()
        }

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
"""EKF noise parameters from ``python -m filterkit.apps.broad.benchmark --rate 50`` (:func:`tune_noise`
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

    def sample_transition(
        self, state: Tensor, action: Tensor, *, generator: torch.Generator | None = None
    ) -> Tensor:
        """One draw of the stochastic transition [N, D] of ``state`` [N, D] with the gyroscope ``action`` [N, 3].

        The gyroscope's white noise enters the rate, ``q' = q * exp((a - b) dt + σ_g √dt ε)``,
        and the bias walks, ``b' = b + σ_b √dt ε'``, with ``ε`` then ``ε'`` [N, 3] standard
        normal from ``generator`` (the error-state Q of :meth:`error_noise_covariance`, entering
        where the sensor's noise does rather than after the rotation).
        """
        rows = state.shape[0]
        scale = math.sqrt(self.dt)
        gyro = _row_column(per_row(self.gyro_noise, rows)) * scale
        turn = self._rate(state, action) * self.dt + gyro * draw(
            "normal", (rows, 3), state, generator
        )
        q = quat.multiply(quat.normalize(state[:, :4]), quat.exp(turn))
        if not self.with_bias:
            return q
        bias = _row_column(per_row(self.bias_noise, rows)) * scale
        walked = state[:, 4:7] + bias * draw("normal", (rows, 3), state, generator)
        return torch.cat([q, walked], dim=-1)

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
        # One exp serves the prediction and its Jacobian (the error-state EKF's hot path).
        dq = quat.exp(self._rate(state, action) * self.dt)
        moved = torch.cat([quat.multiply(quat.normalize(state[:, :4]), dq), state[:, 4:]], dim=-1)
        rot_t = quat.to_rotation_matrix(dq).mT  # [N, 3, 3] rotation by -ω dt
        if not self.with_bias:
            return moved, rot_t
        rows = state.shape[0]
        eye = eye_like(3, state)
        top = torch.cat([rot_t, (-self.dt * eye).expand(rows, 3, 3)], dim=-1)
        bottom = torch.cat([torch.zeros_like(eye), eye], dim=-1).expand(rows, 3, 6)
        return moved, torch.cat([top, bottom], dim=-2)

    def error_noise_covariance(self, state: Tensor, action: Tensor | None = None) -> Tensor:
        """Q over the error state [N | 1, d, d]: ``diag(σ_g² dt I, σ_b² dt I)``."""
        rows = state.shape[0]
        gyro = per_row(self.gyro_noise, rows) ** 2 * self.dt
        if not self.with_bias:
            return _scalar_cov(gyro, 3, state)
        bias = per_row(self.bias_noise, rows) ** 2 * self.dt
        gyro, bias = torch.broadcast_tensors(gyro.to(state.dtype), bias.to(state.dtype))
        cov = torch.diag_embed(torch.stack([gyro, gyro, gyro, bias, bias, bias], dim=-1))
        return cov if cov.dim() == 3 else cov.unsqueeze(0)

    def error_reset(self, delta: Tensor) -> Tensor:
        """The covariance reset ``G`` [B, d, d] after injecting ``delta`` [B, d]: ``I - skew(δθ/2)``
        on the rotation block (the error is re-expressed about the corrected nominal quaternion)."""
        pad = self.error_dim - 3
        return eye_like(self.error_dim, delta) - torch.nn.functional.pad(
            quat.skew(0.5 * delta[:, :3]), (0, pad, 0, pad)
        )

    def retract_jacobian(self, state: Tensor) -> Tensor:
        """``d (x ⊞ δ) / d δ`` at δ = 0: [N, D, d] (``q * (0, δθ/2)`` for the quaternion block)."""
        q = quat.normalize(state[:, :4])
        basis = torch.cat(
            [torch.zeros(3, 1, dtype=q.dtype, device=q.device), 0.5 * eye_like(3, q)], dim=-1
        )  # [3, 4]
        xi = quat.multiply(q[:, None, :], basis[None]).mT  # [N, 4, 3]
        if not self.with_bias:
            return xi
        rows = state.shape[0]
        out = torch.zeros(rows, 7, 6, dtype=state.dtype, device=state.device)
        out[:, :4, :3] = xi
        out[:, 4:, 3:] = eye_like(3, state)
        return out

    def noise_covariance(self, state: Tensor, action: Tensor | None = None) -> Tensor:
        """Q in full-state coordinates [N, D, D]: ``G Q_err G^T`` plus a tiny jitter (keeps it PD)."""
        g = self.retract_jacobian(state)
        q_err = self.error_noise_covariance(state, action)
        return symmetrize(g @ q_err @ g.mT) + self.jitter * eye_like(self.state_dim, state)


def _field_norm_dip(reference: Tensor) -> tuple[Tensor, Tensor]:
    """Norm |B| and dip angle of an earth-frame field ``reference`` [3] or [B, 3]: ``[]`` or ``[B]`` each.

    Constant over a run, so a model with a reference computes them once, not at every step.
    """
    norm = reference.norm(dim=-1)
    dip = torch.asin((-reference[..., 2] / norm.clamp_min(1e-9)).clamp(-1.0, 1.0))
    return norm, dip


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
        return h, _rotation_block(quat.skew(h), error_dim)

    def observation_noise(
        self, state: Tensor, observation: Tensor, adaptive: bool = True
    ) -> Tensor:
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
        self._field = None if reference is None else _field_norm_dip(reference)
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

    def with_reference(self, reference: Tensor) -> MagneticFieldModel:
        """A shallow copy with another reference field (shares the noise parameters)."""
        clone = object.__new__(type(self))
        clone.__dict__ = dict(self.__dict__)
        clone._parameters = self._parameters
        clone._buffers = self._buffers
        clone._modules = self._modules
        clone.reference = reference
        clone._field = _field_norm_dip(reference)
        return clone

    def reference_rows(self, state: Tensor) -> Tensor:
        """The earth-frame reference field per row of ``state`` [N, D]: [N, 3] (a ValueError without one)."""
        if self.reference is None:
            raise ValueError(
                "MagneticFieldModel: no reference field; pass reference= or use ErrorStateFilter"
            )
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
        return self._h(state, self.reference_rows(state))

    def linearize(self, state: Tensor) -> tuple[Tensor, Tensor]:
        """``(h(state) [N, 3], dh/dx [N, 3, D])`` over the full state, by autodiff."""
        # The per-row reference goes in as a row input so that autodiff's row copies keep it aligned.
        return autodiff_linearize(self._h, state, self.reference_rows(state))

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
        proj = torch.zeros(
            state.shape[0], error_dim, error_dim, dtype=state.dtype, device=state.device
        )
        proj[:, :3, :3] = k.unsqueeze(-1) * k.unsqueeze(-2)
        return proj

    def error_linearize(self, state: Tensor, error_dim: int) -> tuple[Tensor, Tensor]:
        """``(h [N, 3], dh/dδ [N, 3, d])`` at δ = 0, projected on the heading with ``heading_only``."""
        h = self.forward(state)
        jac = quat.skew(h)
        if self.heading_only:
            k = self.vertical(state)
            jac = jac @ (k.unsqueeze(-1) * k.unsqueeze(-2))  # the heading block of the projection
        return h, _rotation_block(jac, error_dim)

    def observation_noise(
        self, state: Tensor, observation: Tensor, adaptive: bool = True
    ) -> Tensor:
        """R for this step [N, 3, 3]: σ_m² (1 + κ_m ((|m| - |B|)² + (|B| Δdip)²)) I."""
        rows = state.shape[0]
        var = per_row(self.noise, rows) ** 2
        if adaptive:
            if self._field is None:
                self.reference_rows(state)  # raises: no reference field
            ref_norm, ref_dip = (per_row(v.to(state), rows) for v in self._field)
            norm = observation.norm(dim=-1).clamp_min(1e-9)
            up = self.vertical(state)
            dip = torch.asin((-(observation * up).sum(-1) / norm).clamp(-1.0, 1.0))
            deviation = (norm - ref_norm) ** 2 + (ref_norm * (dip - ref_dip)) ** 2
            var = var * (1.0 + per_row(self.adapt, rows) * deviation)
        return _scalar_cov(var.expand(rows) if var.dim() == 0 else var, 3, state)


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
    reference = torch.stack(
        [torch.zeros_like(reference[:, 0]), reference[:, 1], reference[:, 2]], dim=-1
    )
    return q0, reference


def integrate_gyroscope(
    gyr: Tensor, dt: float, initial: Tensor, bias: Tensor | None = None
) -> Tensor:
    """Gyroscope-only strapdown integration: [B, T, 4] from ``initial`` [B, 4] (the baseline)."""
    q = quat.normalize(initial)
    steps = quat.exp((gyr if bias is None else gyr - bias.unsqueeze(1)) * dt)
    out = []
    for t in range(gyr.shape[1]):
        q = quat.normalize(quat.multiply(q, steps[:, t]))
        out.append(q)
    return torch.stack(out, dim=1)
