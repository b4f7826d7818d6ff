"""The gyroscope process model of IMU orientation, :class:`QuaternionProcessModel`: strapdown
integration of the quaternion (and a constant bias), with the error-state pieces the
error-state filters use."""

from __future__ import annotations

import math

import torch
from torch import Tensor

from ... import quaternion as quat
from ...beliefs import symmetrize
from ...draws import draw
from ...models.base import ProcessModel
from ...rowwise import per_row
from .imu_parameters import NoiseParameters
from .imu_tensors import _log_param, _row_column, _scalar_cov, eye_like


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
