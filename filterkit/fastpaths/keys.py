"""Content keys for the fast paths' caches: what cached work is computed from, by value.

A key made of tensor identities and in-place versions goes stale when a tensor's data is
replaced (``.data =``, ``vector_to_parameters``) or a Python attribute changes; these keys hold
the values themselves, so equal keys mean equal inputs and hence equal cached work.
"""

from __future__ import annotations

from torch import Tensor


def tensor_content(tensor: Tensor | None) -> tuple | None:
    """A tensor's value as a hashable key: dtype, shape and bytes (None stays None)."""
    if tensor is None:
        return None
    value = tensor.detach()
    return (value.dtype, tuple(value.shape), value.to("cpu").contiguous().numpy().tobytes())


def rules_key(filt) -> tuple:
    """The options of a filter's prediction and update rules that the Kalman and unscented
    arithmetic reads: their types, covariance precision and sigma-point parameters."""
    key = []
    for rule in (filt.update, filt.prediction):
        points = getattr(rule, "sigma_points", None)
        params = None if points is None else (points.dim, points.alpha, points.beta, points.kappa)
        key.append((type(rule), getattr(rule, "covariance_dtype", None), params))
    return tuple(key)
