"""Input validation with errors that say which argument, what was expected and what came.

Checks run at API boundaries (constructors, the sequence call), never inside the per-step hot
path, so that filtering does not synchronise with the host every step.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Sequence

import torch
from torch import Tensor, nn


def _shape_str(shape: Sequence[int | str | None]) -> str:
    return "[" + ", ".join("*" if s is None else str(s) for s in shape) + "]"


def check_tensor(
    name: str,
    value: object,
    shape: Sequence[int | str | None],
    *,
    dtype: torch.dtype | None = None,
    device: torch.device | None = None,
    sizes: dict[str, int] | None = None,
) -> Tensor:
    """Check that ``value`` is a tensor of the given symbolic shape.

    ``shape`` entries are ints (exact), ``None`` (any) or names such as ``"B"``; a name is bound in
    ``sizes`` on first sight and must agree afterwards, which catches a wrong batch size across
    arguments instead of broadcasting it silently.
    """
    if not isinstance(value, Tensor):
        raise TypeError(
            f"{name}: expected a torch.Tensor of shape {_shape_str(shape)}, got {type(value).__name__}"
        )
    if value.dim() != len(shape):
        raise ValueError(
            f"{name}: expected {len(shape)} dimensions {_shape_str(shape)}, got shape {list(value.shape)}"
        )
    if sizes is None:
        sizes = {}
    for axis, (want, got) in enumerate(zip(shape, value.shape)):
        if want is None:
            continue
        if isinstance(want, str):
            bound = sizes.setdefault(want, got)
            if bound != got:
                raise ValueError(
                    f"{name}: expected size {want}={bound} on axis {axis} of {_shape_str(shape)}, "
                    f"got shape {list(value.shape)}"
                )
        elif want != got:
            raise ValueError(f"{name}: expected shape {_shape_str(shape)}, got {list(value.shape)}")
    if dtype is not None and value.dtype != dtype:
        raise ValueError(f"{name}: expected dtype {dtype}, got {value.dtype}")
    if device is not None and value.device != device:
        raise ValueError(f"{name}: expected device {device}, got {value.device}")
    return value


def check_floating(name: str, value: Tensor) -> None:
    """Raise ValueError unless ``value`` is a floating-point tensor (float32 or float64)."""
    if not value.is_floating_point():
        raise ValueError(
            f"{name}: expected a floating-point tensor (float32 or float64), got {value.dtype}"
        )


def records_gradient(*tensors: Tensor) -> bool:
    """Whether autograd records operations on any of ``tensors`` (the fast paths keep no state
    and use no ``out=`` then)."""
    return torch.is_grad_enabled() and any(t.requires_grad for t in tensors)


def all_finite(value: Tensor) -> bool:
    """Whether every entry of ``value`` is finite, in one reduction.

    A NaN or inf makes the sum non-finite, so a finite sum proves them absent; the sum of finite
    values can overflow, so a non-finite sum is confirmed entry by entry. The sum reads the
    tensor once, where ``isfinite(...).all()`` first writes a boolean tensor (about 18x slower
    on [1024, 200, 4] float64).
    """
    # Summing the leading axis first keeps the reduction fast on strided views (a strided
    # innermost axis makes a plain sum 20x slower).
    total = value.sum(dim=0).sum() if value.dim() > 1 else value.sum()
    if bool(torch.isfinite(total)):
        return True
    return bool(torch.isfinite(value).all())


def check_finite(name: str, value: Tensor, mask: Tensor | None = None) -> None:
    """Raise if ``value`` holds NaN or inf where ``mask`` (broadcast over trailing axes) is true."""
    if all_finite(value):  # the common case, one pass: no mask arithmetic needed
        return
    finite = torch.isfinite(value)
    bad = ~finite
    if mask is not None:
        bad = bad & mask.reshape(mask.shape + (1,) * (value.dim() - mask.dim()))
    if bool(bad.any()):
        index = tuple(int(i) for i in bad.nonzero()[0])
        where = " where the mask is true" if mask is not None else ""
        raise ValueError(
            f"{name}: expected finite values{where}, got {value[index].item()} at index {index}"
        )


def check_covariance(name: str, value: Tensor, *, atol_scale: float = 1e3) -> None:
    """Raise unless ``value`` [..., D, D] is symmetric and positive definite."""
    if value.dim() < 2 or value.shape[-1] != value.shape[-2]:
        raise ValueError(
            f"{name}: expected square matrices [..., D, D], got shape {list(value.shape)}"
        )
    value = _unbroadcast(value)  # one matrix expanded over the batch is checked once
    if value.dim() > 2 and value.shape[0] > 1 and bool((value == value[:1]).all()):
        # A shared prior copied over the batch is checked once too: one comparison costs less
        # than factorising every copy (a tenth of a cold call at B = 1024, D = 4).
        value = value[:1]
    check_finite(name, value)
    eps = torch.finfo(value.dtype).eps
    scale = value.abs().amax(dim=(-1, -2), keepdim=True).clamp_min(eps)
    asym = ((value - value.mT).abs() / scale).amax()
    if asym > atol_scale * eps:
        raise ValueError(
            f"{name}: expected a symmetric matrix, got relative asymmetry {asym.item():.3g}"
        )
    # Factorise in float64 where the device has it: float32's Cholesky rejects positive-definite
    # matrices beyond condition number ~1e7, e.g. a filter's own float32 results (restarts).
    precise = value if value.device.type in ("mps", "meta") else value.to(torch.float64)
    _, info = torch.linalg.cholesky_ex(precise)
    if bool((info != 0).any()):
        eigmin = torch.linalg.eigvalsh(0.5 * (precise + precise.mT)).amin().item()
        raise ValueError(
            f"{name}: expected a positive-definite matrix, got smallest eigenvalue {eigmin:.3g}"
        )


def check_same_dtype_device(
    name: str, value: Tensor, reference: Tensor, reference_name: str
) -> None:
    """Raise ValueError unless ``value`` has the dtype and device of ``reference``."""
    if value.dtype != reference.dtype:
        raise ValueError(
            f"{name}: expected dtype {reference.dtype} (that of {reference_name}), got {value.dtype}"
        )
    if value.device != reference.device:
        raise ValueError(
            f"{name}: expected device {reference.device} (that of {reference_name}), got {value.device}"
        )


def check_positive_int(name: str, value: object) -> int:
    """``value`` if it is an int > 0 (not a bool), else ValueError naming ``name``."""
    if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
        raise ValueError(f"{name}: expected a positive integer, got {value!r}")
    return value


def check_positive_float(name: str, value: object, *, allow_zero: bool = False) -> float:
    """Return ``value`` as a float, raising unless it is a finite positive (or zero) number."""
    ok = isinstance(value, numbers.Real) and not isinstance(value, bool) and math.isfinite(value)
    if not ok or value < 0 or (value == 0 and not allow_zero):
        bound = "non-negative" if allow_zero else "positive"
        raise ValueError(f"{name}: expected a finite {bound} number, got {value!r}")
    return float(value)


def check_non_negative_int(name: str, value: object) -> int:
    """``value`` if it is an int >= 0 (not a bool), else ValueError naming ``name``."""
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise ValueError(f"{name}: expected an integer >= 0, got {value!r}")
    return value


def check_indices(name: str, values: Sequence[int], size: int) -> tuple[int, ...]:
    """``values`` as a tuple of distinct ints in ``[0, size)``, else ValueError naming ``name``."""
    indices = tuple(int(i) for i in values)
    if len(set(indices)) != len(indices) or any(not 0 <= i < size for i in indices):
        raise ValueError(f"{name}: expected distinct indices in [0, {size}), got {list(indices)}")
    return indices


def check_choice(name: str, value: object, choices: Sequence[str]) -> str:
    """``value`` if it is one of ``choices``, else ValueError listing them."""
    if value not in choices:
        raise ValueError(f"{name}: expected one of {', '.join(map(repr, choices))}, got {value!r}")
    return value  # type: ignore[return-value]


class FilterNumericalError(ValueError):
    """A filter produced NaN or inf (or lost a positive-definite covariance) during a run.

    ``filter`` names the filter, ``step`` and ``sequence`` are the first (time, batch) index where
    it happened (None where unknown), ``modality`` the sensor whose update produced it (None for
    the prediction or the posterior as a whole), ``quantity`` what was non-finite.
    """

    def __init__(
        self,
        message: str,
        *,
        filter: str,
        step: int | None,
        sequence: int | None,
        modality: str | None,
        quantity: str,
    ) -> None:
        super().__init__(message)
        self.filter, self.step, self.sequence = filter, step, sequence
        self.modality, self.quantity = modality, quantity


def _first_bad(value: Tensor, mask: Tensor | None) -> tuple[int, int] | None:
    """The first (step, sequence) where ``value`` [B, T, ...] is not finite and ``mask`` [B, T] is true."""
    bad = ~torch.isfinite(value.reshape(value.shape[0], value.shape[1], -1)).all(dim=-1)
    if mask is not None:
        bad = bad & mask
    if not bool(bad.any()):
        return None
    # Earliest step first, then lowest sequence index.
    step, sequence = (int(i) for i in bad.mT.nonzero()[0])
    return step, sequence


def _unbroadcast(value: Tensor) -> Tensor:
    """``value`` without the axes it was expanded along (stride 0): the same values, checked once
    (the shared-covariance path returns one covariance per step expanded over the batch)."""
    index = tuple(
        slice(0, 1) if stride == 0 and size > 1 else slice(None)
        for size, stride in zip(value.shape, value.stride())
    )
    return value[index]


def check_run_finite(
    filter: str,
    *,
    means: Tensor,
    covariances: Tensor | None,
    diagnostics: dict[str, Tensor],
    masks: dict[str, Tensor],
    log_likelihood: Tensor | None = None,
) -> None:
    """Raise :class:`FilterNumericalError` at the first non-finite value of a filtered run.

    ``means`` [B, T, D], ``covariances`` [B, T, D, D], ``diagnostics`` {name: [B, T, ...]} (keys
    ``<quantity>/<modality>`` are checked only where ``masks[modality]`` [B, T] is true: a masked
    step's value is discarded) and ``log_likelihood`` [B]. The check costs one reduction per tensor
    and one host synchronisation for the whole run; only a failing run pays for locating the
    first bad entry. Per step the modalities' values come before the posterior, so the message
    names the sensor whose update went wrong first.
    """
    # covariances is None for a run that kept none (a latent filter that decodes its members).
    moments = [means] if covariances is None else [means, covariances]
    tensors = [*moments, *(v for v in diagnostics.values() if v.is_floating_point())]
    if log_likelihood is not None:
        tensors.append(log_likelihood)
    sums = torch.stack(  # one host read for the run; the leading axis first, as in all_finite
        [t.sum(dim=0).sum() if t.dim() > 1 else t.sum() for t in map(_unbroadcast, tensors)]
    )
    if bool(torch.isfinite(sums).all()) or all(all_finite(_unbroadcast(t)) for t in tensors):
        return
    found: list[tuple[int, int, int, str, str | None, Tensor]] = []
    for key, value in diagnostics.items():
        if not value.is_floating_point():
            continue
        quantity, _, modality = key.partition("/")
        where = _first_bad(value, masks.get(modality) if modality else None)
        if where is not None:
            # Modality values first (rank 0), then per-step values without a modality (rank 1).
            found.append(
                (where[0], 0 if modality else 1, where[1], quantity, modality or None, value)
            )
    for quantity, value in zip(("posterior mean", "posterior covariance"), moments):
        where = _first_bad(value, None)
        if where is not None:
            found.append((where[0], 2, where[1], quantity, None, value))
    if not found:
        if log_likelihood is None or bool(torch.isfinite(log_likelihood).all()):
            return  # only masked-out (discarded) values were non-finite
        sequence = int((~torch.isfinite(log_likelihood)).nonzero()[0, 0])
        raise FilterNumericalError(
            f"{filter}: non-finite log-likelihood {log_likelihood[sequence].item()} for sequence "
            f"{sequence}",
            filter=filter,
            step=None,
            sequence=sequence,
            modality=None,
            quantity="log_likelihood",
        )
    step, _, sequence, quantity, modality, value = min(found, key=lambda f: f[:3])
    entry = value[sequence, step]
    shown = entry[~torch.isfinite(entry)].flatten()[0].item() if entry.dim() else entry.item()
    source = f"in the update of modality {modality!r}" if modality else "after the update"
    raise FilterNumericalError(
        f"{filter}: non-finite {quantity} ({shown}) at step {step}, sequence {sequence}, {source}; "
        "a measurement or process model that returns NaN or inf for some states, or a covariance "
        "that lost positive definiteness, are the usual causes",
        filter=filter,
        step=step,
        sequence=sequence,
        modality=modality,
        quantity=quantity,
    )


def floating_dtype_device(module: nn.Module) -> tuple[torch.dtype, torch.device]:
    """The dtype and device of ``module``'s first floating-point parameter or buffer (the default
    dtype on the CPU when it has none): what a lazily sized part is built in."""
    for tensor in (*module.parameters(), *module.buffers()):
        if tensor.is_floating_point():
            return tensor.dtype, tensor.device
    return torch.get_default_dtype(), torch.device("cpu")


def raise_failed_step(
    filter: str,
    error: Exception,
    step: int,
    covariance: Tensor,
    means: list[Tensor],
    covariances: list[Tensor],
    diagnostics: dict[str, list[Tensor]],
    masks: dict[str, Tensor],
) -> None:
    """Turn a factorisation ``error`` at ``step`` into a :class:`FilterNumericalError`: at the
    first non-finite value of the steps before (``means``, ``covariances`` (empty where the run
    keeps none), ``diagnostics``: one [B, ...] per step), or else at the first sequence whose
    ``covariance`` [B, D, D] entering the step is not positive definite."""
    if means:
        done = {k: v[:, :step] for k, v in masks.items()}
        try:
            check_run_finite(
                filter,
                means=torch.stack(means, dim=1),
                covariances=torch.stack(covariances, dim=1) if covariances else None,
                diagnostics={k: torch.stack(v, dim=1) for k, v in diagnostics.items()},
                masks=done,
            )
        except FilterNumericalError as located:
            raise located from error
    _, info = torch.linalg.cholesky_ex(covariance)
    failed = (info != 0).nonzero()
    sequence = int(failed[0, 0]) if len(failed) else None
    raise FilterNumericalError(
        f"{filter}: a covariance lost positive definiteness at step {step}"
        + ("" if sequence is None else f", sequence {sequence}")
        + f" (the belief entering the step); {error}",
        filter=filter,
        step=step,
        sequence=sequence,
        modality=None,
        quantity="covariance",
    ) from error
