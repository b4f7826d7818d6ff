"""The attention gain in the real state space: a drop-in replacement of the Kalman gain in a Filter.

In :class:`~filterkit.Filter` the update receives per-step observations z [B, Dz] (from learned
sensor encoders, with their R [B, Dz, Dz]) and the measurement models h. The attention gain needs
observation *ensembles in the state space*, so each modality is

1. perturbed: ``z_e = z + L eps_e`` with ``L L^T = R`` (the step's R, else the sensor's own) and
   ``eps_e ~ N(0, I)`` drawn from the filter's generator (as the EnKF's perturbed observations),
2. lifted into the state space by a per-modality map: ``'learned'`` (an affine map Dz -> D,
   started at the pseudo-inverse of h's Jacobian when h is linear) or ``'pinv'`` (h linearised at
   the prior mean every step: ``y_e = m + H^+ (z_e - h(m))``),

and the :class:`~filterkit.amdf.attention.AttentionGain` fuses the lifted ensembles with the
prior ensemble, index by index. A state dimension that a modality does not observe (its
``observed`` indices; read from a selecting sensor's ``indices`` when present) is removed from
that modality's block, so it is never pulled towards a lift's arbitrary value there.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
from torch import Tensor, nn

from .._checks import check_choice, check_positive_int
from ..beliefs import Ensemble
from ..draws import draw
from ..filter import Filter
from ..models.base import MeasurementModel, ProcessModel
from ..updates.base import UpdateOutput, measurement_noise
from .attention import AttentionGain

LIFTS = ("learned", "pinv")


def _observed_indices(sensor: MeasurementModel | None) -> list[int] | None:
    indices = getattr(sensor, "indices", None) if sensor is not None else None
    return None if indices is None else [int(i) for i in indices]


def _floating_dtype(module: nn.Module) -> torch.dtype:
    for tensor in (*module.parameters(), *module.buffers()):
        if tensor.is_floating_point():
            return tensor.dtype
    return torch.get_default_dtype()


class StateSpaceAttentionGain(AttentionGain):
    """Attention gain on state ensembles [B, E, D] for :class:`~filterkit.Filter`.

    Args:
        state_dim: D (the process model's state dimension).
        ensemble_size: E.
        observation_dims: {modality: Dz}, in fusion order.
        lift: 'learned' or 'pinv' (see the module docstring).
        sensors: {modality: MeasurementModel}: initialises learned lifts (pseudo-inverse of a
            linear h's Jacobian at 0) and gives the observed indices of selecting sensors.
        observed: {modality: state indices it informs}; overrides what ``sensors`` say.
        perturb: draw the perturbed observation ensemble (False: every member sees z itself).
        **attention (Any): options of :class:`AttentionGain` (heads, scale, keys, ...).
    """

    def __init__(
        self,
        state_dim: int,
        ensemble_size: int,
        observation_dims: Mapping[str, int],
        *,
        lift: str = "learned",
        sensors: Mapping[str, MeasurementModel] | None = None,
        observed: Mapping[str, Sequence[int]] | None = None,
        perturb: bool = True,
        **attention,
    ) -> None:
        super().__init__(state_dim, ensemble_size, tuple(observation_dims), **attention)
        if ensemble_size < 2:
            raise ValueError(f"ensemble_size: expected at least 2 members, got {ensemble_size}")
        self.lift = check_choice("lift", lift, LIFTS)
        self.perturb = bool(perturb)
        self.observation_dims = {
            k: check_positive_int(f"observation_dims[{k!r}]", v)
            for k, v in observation_dims.items()
        }
        sensors = dict(sensors or {})
        observed = dict(observed or {})
        index_available = torch.ones(len(self.modalities) + 1, state_dim, dtype=torch.bool)
        for row, name in enumerate(self.modalities, start=1):
            indices = observed.get(name, _observed_indices(sensors.get(name)))
            if indices is not None:
                if not indices or any(not 0 <= i < state_dim for i in indices):
                    raise ValueError(
                        f"observed[{name!r}]: expected state indices in [0, {state_dim}), got {list(indices)}"
                    )
                index_available[row] = False
                index_available[row, list(indices)] = True
        self.register_buffer("index_available", index_available, persistent=False)
        self.lifts = nn.ModuleDict()
        if lift == "learned":
            for name, obs_dim in self.observation_dims.items():
                layer = nn.Linear(obs_dim, state_dim)
                sensor = sensors.get(name)
                if sensor is not None and sensor.is_linear:
                    zero = torch.zeros(1, state_dim, dtype=_floating_dtype(sensor))
                    jac = sensor.jacobian(zero)[0].detach().to(layer.weight.dtype)
                    with torch.no_grad():
                        layer.weight.copy_(torch.linalg.pinv(jac))
                        layer.bias.zero_()
                self.lifts[name] = layer

    def lifted_ensembles(
        self,
        prior: Ensemble,
        observations: Mapping[str, Tensor],
        masks: Mapping[str, Tensor],
        sensors: Mapping[str, MeasurementModel] | None,
        *,
        generator: torch.Generator | None,
        noises: Mapping[str, Tensor],
    ) -> dict[str, Tensor]:
        """{modality: [B, E, D]}: each observation perturbed by its R and lifted into the state space."""
        members = prior.members
        batch, count, _ = members.shape
        out: dict[str, Tensor] = {}
        for name in self.modalities:
            if name not in observations:
                continue
            z = observations[name]
            mask = (
                masks[name]
                if name in masks
                else torch.ones(batch, dtype=torch.bool, device=z.device)
            )
            z = torch.where(mask.unsqueeze(-1), z, torch.zeros_like(z))
            samples = z.unsqueeze(1).expand(batch, count, z.shape[-1])
            sensor = sensors[name] if sensors is not None and name in sensors else None
            if self.perturb:
                if noises.get(name) is None and sensor is None:
                    raise ValueError(
                        f"noises[{name!r}]: perturbing needs this step's R or a sensor, got neither"
                    )
                noise = (
                    measurement_noise(sensor, prior.mean, noises.get(name))
                    if sensor is not None
                    else noises[name]
                )
                eye = torch.eye(noise.shape[-1], dtype=noise.dtype, device=noise.device)
                noise = torch.where(mask.reshape(-1, 1, 1), noise, eye)
                eps = draw("normal", tuple(samples.shape), z, generator)
                samples = samples + eps @ torch.linalg.cholesky(noise).mT
            if self.lift == "learned":
                out[name] = self.lifts[name](samples)
            else:
                if sensor is None:
                    raise ValueError(f"sensors[{name!r}]: lift='pinv' linearises h, got no sensor")
                predicted, jac = sensor.linearize(prior.mean)
                pinv = torch.linalg.pinv(jac)  # [B, D, Dz]
                out[name] = prior.mean.unsqueeze(1) + (samples - predicted.unsqueeze(1)) @ pinv.mT
        return out

    def forward(
        self,
        prior: Ensemble,
        observations: Mapping[str, Tensor],
        masks: Mapping[str, Tensor] | None = None,
        sensors: Mapping[str, MeasurementModel] | None = None,
        *,
        generator: torch.Generator | None = None,
        noises: Mapping[str, Tensor] | None = None,
    ) -> UpdateOutput:
        """Lift every modality's observation to a state ensemble, then fuse them into ``prior``
        [B, E, D] in one attention. ``observations`` {m: [B, Dz]}, ``masks`` {m: [B] bool},
        ``sensors`` {m: MeasurementModel}; returns the posterior [B, E, D] and the attention
        diagnostics (no log-likelihood).
        """
        masks = dict(masks or {})
        lifted = self.lifted_ensembles(
            prior, observations, masks, sensors, generator=generator, noises=dict(noises or {})
        )
        posterior, diagnostics = self.fuse(
            prior.members, lifted, masks, index_available=self.index_available
        )
        return UpdateOutput(Ensemble(posterior), None, diagnostics)


def state_space_attention_filter(
    process_model: ProcessModel,
    sensors: Mapping[str, nn.Module],
    *,
    ensemble_size: int = 32,
    lift: str = "learned",
    **attention,
) -> Filter:
    """A :class:`~filterkit.Filter` over ``process_model`` whose gain is the state-space attention.

    ``sensors`` are learned sensors (:class:`filterkit.learned.LearnedSensor`: ``encode(raw) ->
    (z, R)`` and ``.measurement``), used as they are (not copied): pass copies to keep them
    separate from another filter's. The process model is shared as given, so this filter and
    the dEKF / dEnKF / DPF built over the same object differ in the gain only.
    """
    measurement = {name: sensor.measurement for name, sensor in sensors.items()}
    gain = StateSpaceAttentionGain(
        process_model.state_dim,
        ensemble_size,
        {name: model.obs_dim for name, model in measurement.items()},
        lift=lift,
        sensors=measurement,
        **attention,
    )
    return Filter(process_model, measurement, update=gain, encoders=dict(sensors))
