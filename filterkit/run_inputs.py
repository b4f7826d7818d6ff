"""The inputs of one filter run, checked once at its entry: observations, masks, actions, the
models' tensors and the learned encoders' outputs.

Every check names the argument, what was expected and what came, so that a wrong shape or dtype
fails before any step runs (the per-step hot path checks nothing).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping

import torch
from torch import Tensor, nn

from ._checks import check_finite, check_tensor
from .beliefs import Belief, Ensemble, Particles
from .models.base import MeasurementModel


def first_observation(observations: object) -> tuple[str, Tensor]:
    """The first modality's name and tensor; raise unless ``observations`` is a non-empty mapping of
    tensors with at least one sequence and one time step."""
    if not isinstance(observations, Mapping) or not observations:
        got = (
            type(observations).__name__
            if not isinstance(observations, Mapping)
            else "an empty mapping"
        )
        raise TypeError(
            f"observations: expected a non-empty mapping {{modality: [B, T, Dz] tensor}}, got {got}"
        )
    name, first = next(iter(observations.items()))
    if not isinstance(first, Tensor):
        raise TypeError(
            f"observations[{name!r}]: expected a torch.Tensor [B, T, Dz], got {type(first).__name__}"
        )
    if first.dim() >= 1 and first.shape[0] == 0:
        raise ValueError(
            f"observations[{name!r}]: expected at least one sequence (B >= 1), got shape {list(first.shape)}"
        )
    if first.dim() >= 2 and first.shape[1] == 0:
        raise ValueError(
            f"observations[{name!r}]: expected at least one time step (T >= 1), got shape {list(first.shape)}"
        )
    if first.dim() < 1:
        raise ValueError(
            f"observations[{name!r}]: expected 3 dimensions [B, T, Dz], got shape {list(first.shape)}"
        )
    return name, first


def reference_tensor(belief: Belief) -> Tensor:
    """The belief's tensor whose dtype and device every input must share: the members of an
    ensemble, the states of particles, the mean of a Gaussian (manifold ones included)."""
    if isinstance(belief, Ensemble):
        return belief.members
    return belief.states if isinstance(belief, Particles) else belief.mean


def encode_sequences(
    encoders: Mapping[str, nn.Module],
    observations: Mapping[str, Tensor],
    masks: Mapping[str, Tensor] | None = None,
) -> tuple[dict[str, Tensor], dict[str, Tensor]]:
    """Run the learned ``encoders`` over whole sequences, all steps in one batched pass.

    ``observations`` {m: [B, T, ...]} -> ``({m: [B, T, Dz]}, {m: [B, T, Dz, Dz]})``, the
    encoded observations and their R (the run's ``measurement_noise``); modalities without an
    encoder pass through and get no R. Masked steps are zeroed first so that NaN placeholders
    reach neither the encoder's values nor its gradients.
    """
    encoded, covariances = dict(observations), {}
    for name, encoder in encoders.items():
        if name not in observations:
            continue
        raw = observations[name]
        if not isinstance(raw, Tensor) or raw.dim() < 3:
            got = list(raw.shape) if isinstance(raw, Tensor) else type(raw).__name__
            raise ValueError(
                f"observations[{name!r}]: expected raw observations [B, T, ...], got {got}"
            )
        if masks is not None and name in masks:
            keep = masks[name].reshape(masks[name].shape + (1,) * (raw.dim() - 2))
            raw = torch.where(keep, raw, torch.zeros((), dtype=raw.dtype, device=raw.device))
        batch, steps = raw.shape[:2]
        z, noise = encoder.encode(raw.reshape(batch * steps, *raw.shape[2:]))
        encoded[name] = z.reshape(batch, steps, z.shape[-1])
        covariances[name] = noise.reshape(batch, steps, *noise.shape[-2:])
    return encoded, covariances


def check_sequence_inputs(
    observations: Mapping[str, Tensor],
    actions: Tensor | None,
    masks: Mapping[str, Tensor] | None,
    reference: Tensor,
    *,
    sensors: Mapping[str, MeasurementModel],
    action_dim: int,
    observation_ensembles: bool,
) -> dict[str, Tensor]:
    """Check the sequence inputs once; return the masks {m: [B, T] bool}, defaults filled in.

    ``observations`` {m: [B, T, Dz]} (or [B, T, E, Dz] where ``observation_ensembles``: an
    ensemble rule's observation ensembles) for modalities among ``sensors``, ``masks`` {m: [B, T]
    bool} for observed ones, ``actions`` [B, T, ``action_dim``] (None where it is 0), all
    finite where they are used and of ``reference``'s dtype and device.
    """
    first_observation(observations)
    sizes: dict[str, int] = {}
    for name, obs in observations.items():
        if name not in sensors:
            raise ValueError(
                f"observations: expected modalities among {list(sensors)}, got {name!r}"
            )
        ensemble = obs.dim() == 4 and observation_ensembles
        check_tensor(
            f"observations[{name!r}]",
            obs,
            ("B", "T", *(("E",) if ensemble else ()), sensors[name].obs_dim),
            dtype=reference.dtype,
            device=reference.device,
            sizes=sizes,
        )
    full_masks: dict[str, Tensor] = {}
    masks = masks or {}
    for name in masks:
        if name not in observations:
            raise ValueError(f"masks: expected modalities among {list(observations)}, got {name!r}")
    for name, obs in observations.items():
        if name in masks:
            mask = check_tensor(
                f"masks[{name!r}]",
                masks[name],
                ("B", "T"),
                dtype=torch.bool,
                device=obs.device,
                sizes=sizes,
            )
        else:
            mask = torch.ones(obs.shape[:2], dtype=torch.bool, device=obs.device)
        check_finite(f"observations[{name!r}]", obs, mask)
        full_masks[name] = mask
    if action_dim > 0:
        if actions is None:
            raise ValueError(
                f"actions: the process model takes a {action_dim}-d action, expected [B, T, {action_dim}], got None"
            )
        check_tensor(
            "actions",
            actions,
            ("B", "T", action_dim),
            dtype=reference.dtype,
            device=reference.device,
            sizes=sizes,
        )
        check_finite("actions", actions)
    elif actions is not None:
        raise ValueError(
            f"actions: the process model takes no action, expected None, got shape {list(actions.shape)}"
        )
    return full_masks


def check_model_tensors(parts: Iterable[tuple[str, nn.Module]], reference: Tensor) -> None:
    """Raise unless the floating-point buffers and parameters of every ``(owner, module)`` of
    ``parts`` share ``reference``'s dtype and device."""
    for owner, model in parts:
        for kind, named in (
            ("buffer", model.named_buffers()),
            ("parameter", model.named_parameters()),
        ):
            for name, value in named:
                if value is None or not value.is_floating_point():
                    continue
                if value.dtype != reference.dtype:
                    raise ValueError(
                        f"{owner}: expected dtype {reference.dtype} (that of initial and observations), "
                        f"got {kind} {name!r} of dtype {value.dtype}"
                    )
                if value.device != reference.device:
                    raise ValueError(
                        f"{owner}: expected device {reference.device} (that of initial and observations), "
                        f"got {kind} {name!r} on {value.device}"
                    )
