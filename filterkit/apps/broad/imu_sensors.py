"""The IMU's sensor models: :class:`GravityModel` (accelerometer) and :class:`MagneticFieldModel`
(magnetometer), each with its optional adaptive R and its error-state Jacobian."""

from __future__ import annotations

import torch
from torch import Tensor

from ... import quaternion as quat
from ...models.base import MeasurementModel, autodiff_linearize
from ...rowwise import per_row
from .imu_parameters import NoiseParameters
from .imu_tensors import _log_param, _rotation_block, _scalar_cov

GRAVITY = 9.81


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
