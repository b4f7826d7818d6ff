"""Unit quaternions in torch, scalar first ``(w, x, y, z)``, batched over leading axes.

Convention used throughout :mod:`filterkit.apps.broad`: a quaternion ``q`` maps coordinates from the
sensor frame S to the earth frame E, ``v_E = q * v_S * conj(q)`` (the convention of the BROAD
ground truth and of VQF). Composition is the Hamilton product; ``q_AC = q_AB * q_BC``.

A rotation vector ``r`` (axis times angle, rad) corresponds to ``exp(r) = (cos |r|/2, sin(|r|/2) r/|r|)``
and :func:`log` is its inverse, choosing the representative with ``w >= 0`` (angle in [0, pi]).
Small angles use Taylor series so that values and gradients stay finite at zero rotation.
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = [
    "normalize",
    "multiply",
    "conjugate",
    "rotate",
    "rotate_inverse",
    "exp",
    "log",
    "from_rotation_vector",
    "to_rotation_vector",
    "to_rotation_matrix",
    "from_rotation_matrix",
    "from_axis_angle",
    "angle_between",
    "rotation_angle",
    "canonical",
    "align_signs",
    "nlerp",
    "slerp",
    "skew",
    "identity",
]

_SMALL = 1e-6  # below this angle (rad), Taylor series replace sin(x)/x-type ratios


def identity(
    *batch: int, dtype: torch.dtype = torch.float64, device: torch.device | str | None = None
) -> Tensor:
    """The identity rotation ``(1, 0, 0, 0)`` with shape ``[*batch, 4]``."""
    q = torch.zeros(*batch, 4, dtype=dtype, device=device)
    q[..., 0] = 1.0
    return q


def normalize(q: Tensor, eps: float = 1e-12) -> Tensor:
    """``q / |q|`` over the last axis (an all-zero quaternion stays finite, it is divided by ``eps``)."""
    return q / q.norm(dim=-1, keepdim=True).clamp_min(eps)


def multiply(p: Tensor, q: Tensor) -> Tensor:
    """Hamilton product ``p * q`` of ``[..., 4]`` tensors (leading axes broadcast)."""
    p, q = torch.broadcast_tensors(p, q)
    pw, pv = p[..., :1], p[..., 1:]
    qw, qv = q[..., :1], q[..., 1:]
    w = pw * qw - (pv * qv).sum(-1, keepdim=True)
    v = pw * qv + qw * pv + torch.linalg.cross(pv, qv, dim=-1)
    return torch.cat([w, v], dim=-1)


def conjugate(q: Tensor) -> Tensor:
    """``(w, -x, -y, -z)``: the inverse rotation for a unit quaternion."""
    return q * q.new_tensor([1.0, -1.0, -1.0, -1.0])


def rotate(q: Tensor, v: Tensor) -> Tensor:
    """``q * v * conj(q)`` for unit ``q`` [..., 4] and vectors ``v`` [..., 3] (sensor -> earth)."""
    u, v = torch.broadcast_tensors(q[..., 1:], v)
    w = q[..., :1]
    t = 2.0 * torch.linalg.cross(u, v, dim=-1)
    return v + w * t + torch.linalg.cross(u, t, dim=-1)


def rotate_inverse(q: Tensor, v: Tensor) -> Tensor:
    """``conj(q) * v * q``: an earth-frame vector expressed in the sensor frame."""
    return rotate(conjugate(q), v)


def exp(rotation_vector: Tensor) -> Tensor:
    """Unit quaternion [..., 4] of a rotation vector [..., 3] (rad)."""
    sq = (rotation_vector * rotation_vector).sum(-1, keepdim=True)
    small = sq < _SMALL * _SMALL
    # sqrt has an infinite derivative at 0: small angles take the series on a safe value instead.
    angle = torch.sqrt(torch.where(small, torch.ones_like(sq), sq))
    ratio = torch.where(small, 0.5 - sq / 48.0, torch.sin(0.5 * angle) / angle)
    cos_half = torch.where(small, 1.0 - sq / 8.0, torch.cos(0.5 * angle))
    return torch.cat([cos_half, ratio * rotation_vector], dim=-1)


def log(q: Tensor) -> Tensor:
    """Rotation vector [..., 3] of a unit quaternion [..., 4], angle in [0, pi] (``w >= 0`` representative)."""
    q = canonical(q)
    w = q[..., :1]
    u = q[..., 1:]
    sq = (u * u).sum(-1, keepdim=True)
    norm = torch.sqrt(torch.where(sq > 0, sq, torch.ones_like(sq))) * (sq > 0)
    small = norm < _SMALL
    safe_norm = torch.where(small, torch.ones_like(norm), norm)
    # angle / |u| = 2 atan2(|u|, w) / |u|; near zero it tends to 2 / w.
    scale = torch.where(
        small, 2.0 / w.clamp_min(_SMALL), 2.0 * torch.atan2(safe_norm, w) / safe_norm
    )
    return scale * u


from_rotation_vector = exp
to_rotation_vector = log


def from_axis_angle(axis: Tensor, angle: Tensor | float) -> Tensor:
    """Quaternion of a rotation by ``angle`` (rad) about ``axis`` [..., 3] (normalised here)."""
    axis = axis / axis.norm(dim=-1, keepdim=True)
    angle = torch.as_tensor(angle, dtype=axis.dtype, device=axis.device)
    angle = angle.unsqueeze(-1)
    axis, angle = torch.broadcast_tensors(axis, angle)
    return torch.cat([torch.cos(0.5 * angle[..., :1]), torch.sin(0.5 * angle) * axis], dim=-1)


def to_rotation_matrix(q: Tensor) -> Tensor:
    """Rotation matrix [..., 3, 3] of ``q`` [..., 4] (normalised first): ``R v_S = v_E``."""
    w, x, y, z = normalize(q).unbind(-1)
    return torch.stack(
        [
            torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            torch.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            torch.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        dim=-2,
    )


def canonical(q: Tensor) -> Tensor:
    """The representative with ``w >= 0`` (``q`` and ``-q`` are the same rotation)."""
    return torch.where(q[..., :1] < 0, -q, q)


def rotation_angle(q: Tensor) -> Tensor:
    """Angle (rad, in [0, pi]) of the rotation ``q`` [..., 4]: ``2 atan2(|xyz|, |w|)``."""
    return 2.0 * torch.atan2(q[..., 1:].norm(dim=-1), q[..., 0].abs())


def angle_between(p: Tensor, q: Tensor) -> Tensor:
    """Angle (rad, in [0, pi]) of the rotation taking ``q`` to ``p``, i.e. of ``p * conj(q)``.

    Symmetric in its arguments and blind to the sign of either quaternion.
    """
    return rotation_angle(multiply(normalize(p), conjugate(normalize(q))))


def align_signs(q: Tensor, dim: int = -2) -> Tensor:
    """Flip signs along the sequence axis ``dim`` so consecutive quaternions have a positive dot product.

    Sign changes are propagated cumulatively, so a whole sequence [..., T, 4] becomes continuous
    (a NaN sample keeps the sign of the one before it). Needed before interpolating or averaging.
    """
    q = q.movedim(dim, -2)
    dots = (q[..., 1:, :] * q[..., :-1, :]).sum(-1)
    flips = torch.nan_to_num(dots, nan=1.0) < 0
    sign = torch.cumprod(torch.where(flips, -1.0, 1.0).to(q.dtype), dim=-1)
    sign = torch.cat([torch.ones_like(sign[..., :1]), sign], dim=-1)
    return (q * sign.unsqueeze(-1)).movedim(-2, dim)


def nlerp(p: Tensor, q: Tensor, weight: Tensor | float) -> Tensor:
    """Normalised linear interpolation from ``p`` (weight 0) to ``q`` (weight 1) along the short arc."""
    weight = torch.as_tensor(weight, dtype=p.dtype, device=p.device)
    if weight.dim() > 0:
        weight = weight.unsqueeze(-1)
    sign = torch.where((p * q).sum(-1, keepdim=True) < 0, -1.0, 1.0).to(p.dtype)
    return normalize((1.0 - weight) * p + weight * sign * q)


def slerp(p: Tensor, q: Tensor, weight: Tensor | float) -> Tensor:
    """Spherical linear interpolation from ``p`` (weight 0) to ``q`` (weight 1) along the short arc."""
    weight = torch.as_tensor(weight, dtype=p.dtype, device=p.device)
    if weight.dim() > 0:
        weight = weight.unsqueeze(-1)
    sign = torch.where((p * q).sum(-1, keepdim=True) < 0, -1.0, 1.0).to(p.dtype)
    delta = log(multiply(conjugate(p), sign * q))
    return normalize(multiply(p, exp(weight * delta)))


def skew(v: Tensor) -> Tensor:
    """Cross-product matrix [..., 3, 3] of ``v`` [..., 3]: ``skew(a) @ b == cross(a, b)``."""
    x, y, z = v.unbind(-1)
    zero = torch.zeros_like(x)
    return torch.stack(
        [
            torch.stack([zero, -z, y], -1),
            torch.stack([z, zero, -x], -1),
            torch.stack([-y, x, zero], -1),
        ],
        dim=-2,
    )


def from_rotation_matrix(matrix: Tensor) -> Tensor:
    """Unit quaternion [..., 4] (``w >= 0``) of a rotation matrix [..., 3, 3] (``R v_S = v_E``).

    Uses the largest of the four candidate divisors per matrix, so it is accurate for every angle.
    """
    m = matrix
    m00, m11, m22 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    trace = m00 + m11 + m22
    candidates = torch.stack(
        [
            torch.stack(
                [
                    1 + trace,
                    m[..., 2, 1] - m[..., 1, 2],
                    m[..., 0, 2] - m[..., 2, 0],
                    m[..., 1, 0] - m[..., 0, 1],
                ],
                -1,
            ),
            torch.stack(
                [
                    m[..., 2, 1] - m[..., 1, 2],
                    1 + m00 - m11 - m22,
                    m[..., 0, 1] + m[..., 1, 0],
                    m[..., 0, 2] + m[..., 2, 0],
                ],
                -1,
            ),
            torch.stack(
                [
                    m[..., 0, 2] - m[..., 2, 0],
                    m[..., 0, 1] + m[..., 1, 0],
                    1 - m00 + m11 - m22,
                    m[..., 1, 2] + m[..., 2, 1],
                ],
                -1,
            ),
            torch.stack(
                [
                    m[..., 1, 0] - m[..., 0, 1],
                    m[..., 0, 2] + m[..., 2, 0],
                    m[..., 1, 2] + m[..., 2, 1],
                    1 - m00 - m11 + m22,
                ],
                -1,
            ),
        ],
        dim=-2,
    )  # row k is 4 q_k q (up to scale), best conditioned where its k-th entry is largest
    diag = torch.stack(
        [1 + trace, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], -1
    )
    best = diag.argmax(-1, keepdim=True)
    picked = torch.gather(
        candidates, -2, best.unsqueeze(-1).expand(*best.shape[:-1], 1, 4)
    ).squeeze(-2)
    return canonical(normalize(picked))
