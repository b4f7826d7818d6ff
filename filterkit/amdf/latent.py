"""The latent ensemble filter pipeline shared by α-MDF, its latent-EnKF swap and the fusion baselines.

    initial window (A(true states) or the encoders) -> one :class:`~filterkit.Filter` over the
    latent space: for every step t
        prior_t     = f(window, a_t)                     transformer process model, [B, E, d]
                                                         (:class:`~filterkit.WindowedPrediction`)
        posterior_t = update(prior_t, encoder outputs)   the update rule passed in: attention or
                                                         the latent ensemble Kalman gain
    estimates = D(posterior members)                      decoder, [B, T, E, D_s]

The filtering loop is the library's one :class:`~filterkit.Filter` (its sensors are the identity
on the latent space: observations are latent ensembles). Subclasses decide what the sensors
produce (:meth:`LatentEnsembleFilter.encode`); the decoding and the start live here and the
training loss (the paper's loss with modality dropout, unrolled over the whole window or, as in
the paper, over two steps) in its base class :class:`~filterkit.amdf.latent_training.LatentTraining`,
so every variant is trained and evaluated the same way; the covariance scale fitted after
training in :class:`~filterkit.amdf.latent_calibration.LatentCalibration`. What the sensors give the gain
(:class:`~filterkit.amdf.Encoded`) and the identity sensors are in :mod:`.latent_sensors`; the
loss's parts that need no filter (the unrolled stretch of each window,
:func:`~filterkit.amdf.latent_losses.ensemble_nll`) in :mod:`.latent_losses`.

Declared angles (``AlphaMDFConfig.state_angles`` and ``observation_angles``) are read as their
(sin, cos) pairs (:mod:`filterkit.circular`): read raw, a network sees every turn of a pendulum
that swings over the top as new ground, and latent dynamics learned on one turn do not carry to
the next. The auxiliary model lifts the embedded true state, the encoders read embedded
observations and the decoder predicts the embedded state, so the mean-square loss on a pair is
the chordal distance ``4 sin^2(d / 2)`` of the wrapped difference d. Out, each member's angle is
``atan2(s, c)`` on the branch nearest the members' circular mean, and the mean is unwrapped
along the sequence from the winding of the last true initial state (or the principal branch),
so that estimates are unwrapped angles like the truth.
"""

from __future__ import annotations

import time
from collections.abc import Mapping

import torch
from torch import Tensor, nn

from .._checks import check_choice, check_finite
from ..beliefs import WindowedEnsemble, sample_covariance
from ..circular import (
    embed_angles,
    members_about_circular_mean,
    unwrap_over_time,
)
from ..draws import draw
from ..filter import Filter
from ..learned.decoder import AuxiliaryEncoder, Decoder
from ..learned.layers import sampling_generator
from ..prediction import WindowedPrediction
from ..result import FilterResult
from ..updates.base import UpdateRule
from .config import INITS, AlphaMDFConfig
from .latent_calibration import LatentCalibration
from .latent_sensors import Encoded, LatentIdentitySensor
from .latent_training import LatentTraining
from .transformer import TransformerProcessModel


class LatentEnsembleFilter(LatentTraining, LatentCalibration, nn.Module):
    """Base of the latent ensemble filters (see the module docstring).

    Args:
        config: the sizes and options.
        update: the update rule on latent ensembles [B, E, d] (an
            :class:`~filterkit.AttentionGain`, a :class:`~filterkit.amdf.LatentEnKFGain`, ...).
        observation_keys: the names of the update's inputs (the modalities, or ``('fused',)``).
        process_model: share this process model with another filter (the same object);
            built fresh from ``config`` when None.
        decoder: share this decoder, likewise (None: a new one).
        auxiliary: share this auxiliary encoder, likewise (None: a new one).

    The filtering runs through ``self.filter``, a :class:`~filterkit.Filter` over the latent
    space with a :class:`~filterkit.WindowedPrediction`; subclasses implement :meth:`encode` and
    :meth:`config`.
    """

    def __init__(
        self,
        config: AlphaMDFConfig,
        *,
        update: UpdateRule,
        observation_keys: tuple[str, ...],
        process_model: TransformerProcessModel | None = None,
        decoder: nn.Module | None = None,
        auxiliary: nn.Module | None = None,
    ) -> None:
        super().__init__()
        if not isinstance(config, AlphaMDFConfig):
            raise TypeError(f"config: expected an AlphaMDFConfig, got {type(config).__name__}")
        self.cfg = config
        self.modalities = tuple(config.modalities)
        d, stochastic = config.latent_dim, config.stochastic
        if process_model is None:
            process_model = TransformerProcessModel(
                d, config.action_dim, window=config.window, stochastic=stochastic, **config.process
            )
        if process_model.state_dim != d or process_model.action_dim != config.action_dim:
            raise ValueError(
                f"process_model: expected latent_dim {d} and action_dim {config.action_dim}, "
                f"got {process_model.state_dim} and {process_model.action_dim}"
            )
        if getattr(process_model, "window", config.window) < config.window:
            raise ValueError(
                f"process_model: expected a window of at least {config.window}, got {process_model.window}"
            )
        # Observations are latent ensembles: the sensors are the identity on the latent space
        # (the update rules that run here use their own R, so the identity's R is never read).
        sensors = {key: LatentIdentitySensor(d) for key in observation_keys}
        self.filter = Filter(process_model, sensors, update=update, prediction=WindowedPrediction())
        self.decoder = decoder or Decoder(
            d,
            config.embedded_state_dim,
            hidden=config.decoder_hidden,
            stem=config.decoder_stem,
            stochastic=stochastic,
        )
        self.auxiliary = auxiliary or AuxiliaryEncoder(
            config.embedded_state_dim, d, hidden=config.auxiliary_hidden, stochastic=stochastic
        )
        # Multiplies every reported covariance (not the members); 1 until :meth:`calibrate`
        # fits it on held-out windows. Training never reads it: the loss runs its own unroll.
        self.register_buffer("covariance_scale", torch.ones(()))

    @property
    def process_model(self) -> TransformerProcessModel:
        """The transformer process model (the filter's; shared across a comparison)."""
        return self.filter.process_model

    @property
    def gain(self) -> UpdateRule:
        """The update rule on latent ensembles (the filter's)."""
        return self.filter.update

    # -- to be provided by subclasses ------------------------------------------------------------

    def encode(  # pragma: no cover - abstract
        self,
        observations: Mapping[str, Tensor],
        masks: Mapping[str, Tensor],
        *,
        generator: torch.Generator | None,
    ) -> Encoded:
        """Sensor outputs for every step; ``observations`` {m: [B, T, ...]}, masked steps already zeroed."""
        raise NotImplementedError

    def config(self) -> dict:  # pragma: no cover
        """The JSON-serialisable constructor record (``Trainable.config``); subclasses implement it."""
        raise NotImplementedError

    # -- shared pipeline ---------------------------------------------------------------------------

    @property
    def ensemble_size(self) -> int:
        """E, the members of every latent ensemble."""
        return self.cfg.ensemble_size

    encoder_prefixes: tuple[str, ...] = ("encoders",)
    """Parameter-name prefixes of the sensor side (for a curriculum stage that pre-trains the
    encoders: ``trainable=(*model.encoder_prefixes, "decoder")``, ``loss_options={"encoders_only": True}``)."""

    def prepare(
        self,
        observations: Mapping[str, Tensor],
        masks: Mapping[str, Tensor] | None,
        actions: Tensor | None,
    ) -> tuple[dict[str, Tensor], dict[str, Tensor], int, int]:
        """Check the inputs once; zero masked steps; declared observation angles become their
        (sin, cos) pairs (what the encoders read). Returns (observations, full masks, B, T)."""
        if not isinstance(observations, Mapping) or not observations:
            raise ValueError("observations: expected a non-empty {modality: [B, T, ...]} mapping")
        masks = dict(masks or {})
        shape = None
        clean, full = {}, {}
        for name, raw in observations.items():
            if name not in self.modalities:
                raise ValueError(
                    f"observations: expected modalities among {list(self.modalities)}, got {name!r}"
                )
            spec = self.cfg.modalities[name]
            expected = (spec,) if isinstance(spec, int) else tuple(spec)
            if (
                not isinstance(raw, Tensor)
                or raw.dim() != 2 + len(expected)
                or tuple(raw.shape[2:]) != expected
            ):
                got = list(raw.shape) if isinstance(raw, Tensor) else type(raw).__name__
                raise ValueError(
                    f"observations[{name!r}]: expected [B, T, {', '.join(map(str, expected))}], got {got}"
                )
            if shape is None:
                shape = tuple(raw.shape[:2])
            elif tuple(raw.shape[:2]) != shape:
                raise ValueError(
                    f"observations[{name!r}]: expected batch and steps {list(shape)}, got {list(raw.shape[:2])}"
                )
            mask = masks.get(name)
            if mask is None:
                mask = torch.ones(shape, dtype=torch.bool, device=raw.device)
            elif mask.dtype != torch.bool or tuple(mask.shape) != shape:
                raise ValueError(
                    f"masks[{name!r}]: expected a bool tensor {list(shape)}, got {mask.dtype} {list(mask.shape)}"
                )
            check_finite(f"observations[{name!r}]", raw, mask)
            keep = mask.reshape(shape + (1,) * (raw.dim() - 2))
            clean[name] = embed_angles(
                torch.where(keep, raw, torch.zeros((), dtype=raw.dtype, device=raw.device)),
                self.cfg.observation_angles.get(name, ()),
            )
            full[name] = mask
        for name in masks:
            if name not in observations:
                raise ValueError(
                    f"masks: expected modalities among {list(observations)}, got {name!r}"
                )
        if self.cfg.action_dim:
            if actions is None or tuple(actions.shape) != shape + (self.cfg.action_dim,):
                got = None if actions is None else list(actions.shape)
                raise ValueError(
                    f"actions: expected [B, T, {self.cfg.action_dim}] = {list(shape) + [self.cfg.action_dim]}, got {got}"
                )
        elif actions is not None:
            raise ValueError(
                f"actions: this filter takes no action, expected None, got shape {list(actions.shape)}"
            )
        return clean, full, shape[0], shape[1]

    def lift_states(self, states: Tensor, *, generator: torch.Generator | None) -> WindowedEnsemble:
        """The auxiliary model on true states [B, n, D_s] (plus ``init_noise_std`` noise; angles
        as their (sin, cos)): a window [B, n, E, d]."""
        batch, length, dim = states.shape
        states = states.unsqueeze(2).expand(batch, length, self.ensemble_size, dim)
        if self.cfg.init_noise_std > 0:
            states = states + self.cfg.init_noise_std * draw(
                "normal", tuple(states.shape), states, generator
            )
        return WindowedEnsemble.from_window(
            self.auxiliary(embed_angles(states, self.cfg.state_angles))
        )

    def embedded_states(self, states: Tensor) -> Tensor:
        """True states [..., D_s] as the decoder predicts them (angles as (sin, cos))."""
        return embed_angles(states, self.cfg.state_angles)

    def decoded_members(self, latent: Tensor) -> tuple[Tensor, Tensor]:
        """Latent members [..., E, d] -> decoded members [..., E, D_s] (each angle within pi
        of its circular mean) and those circular means [..., k] (k = 0 without angles)."""
        return members_about_circular_mean(
            self.decoder(latent), self.cfg.state_angles, self.cfg.state_dim
        )

    def encoder_window(self, encoded: Encoded) -> WindowedEnsemble:
        """A window of N copies of the average of the gain's available inputs at step 0."""
        total, count = None, None
        for name, obs in encoded.observations.items():
            mask = encoded.masks[name][:, 0].to(obs.dtype).reshape(-1, 1, 1)
            total = obs[:, 0] * mask if total is None else total + obs[:, 0] * mask
            count = mask if count is None else count + mask
        if bool((count == 0).any()):
            raise ValueError(
                "init='encoders': every sequence needs an observation at step 0; some have none"
            )
        return WindowedEnsemble.repeat(total / count, self.cfg.window)

    def step(
        self,
        window: WindowedEnsemble,
        action: Tensor | None,
        inputs: tuple[dict, dict, dict],
        *,
        generator: torch.Generator | None,
    ) -> tuple[Tensor, WindowedEnsemble, dict[str, Tensor]]:
        """One step of the filter (:meth:`filterkit.Filter.step`): the prior members
        [B, E, d], the posterior window and the update's diagnostics."""
        observations, masks, rule_inputs = inputs
        prior, out = self.filter.step(
            window,
            observations=observations,
            masks=masks,
            action=action,
            generator=generator,
            rule_inputs=rule_inputs,
        )
        return prior.members, out.belief, out.diagnostics

    def forward(
        self,
        observations: Mapping[str, Tensor],
        *,
        actions: Tensor | None = None,
        masks: Mapping[str, Tensor] | None = None,
        initial_states: Tensor | None = None,
        init: str = "auxiliary",
        generator: torch.Generator | None = None,
        keep_latent: bool = False,
    ) -> FilterResult:
        """Filter sequences; returns decoded estimates as a :class:`~filterkit.FilterResult`.

        Args:
            observations: {modality: [B, T, ...]} (vectors or images); absent modalities are missing.
            actions: [B, T, Da]; ``actions[:, t]`` drives the prediction into step t.
            masks: {modality: [B, T] bool}; false hides the observation (NaN placeholders are fine).
            initial_states: [B, n, D_s], 1 <= n <= N: the true states of the n steps *before*
                step 0, lifted by the auxiliary model (``init='auxiliary'``).
            init: 'auxiliary' or 'encoders' (N copies of the average latent observation ensemble
                of step 0; no true state needed).
            keep_latent: also return the posterior latent members as ``diagnostics['latent']``.

        The result: ``means`` [B, T, D_s] (mean of the decoded members), ``covariances`` (their
        sample covariance times :attr:`covariance_scale`), ``members`` [B, T, E, D_s] (decoded
        members as filtered, not rescaled; declared state angles
        unwrapped along the sequence from the last initial state's winding, see
        :mod:`filterkit.circular`), ``diagnostics`` (the gain's, stacked over time: ``attention`` [B, T, d, M+1] and ``attention_accumulated``
        [B, T, M+1] for the attention gain), ``step_time_s`` (encoding, filtering and decoding,
        per step), ``masks``.
        """
        with sampling_generator(self, generator):
            check_choice("init", init, INITS)
            clean, full, batch, steps = self.prepare(observations, masks, actions)
            if init == "auxiliary":
                if initial_states is None:
                    raise ValueError(
                        "initial_states: init='auxiliary' lifts true states, expected [B, n, D_s], got None"
                    )
                shape = tuple(initial_states.shape)
                if (
                    len(shape) != 3
                    or shape[0] != batch
                    or shape[-1] != self.cfg.state_dim
                    or not 1 <= shape[1] <= self.cfg.window
                ):
                    raise ValueError(
                        f"initial_states: expected [B, n, {self.cfg.state_dim}] with B={batch}, 1 <= n <= {self.cfg.window}, "
                        f"got {list(initial_states.shape)}"
                    )
            start = time.perf_counter()
            encoded = self.encode(clean, full, generator=generator)
            window = (
                self.lift_states(initial_states, generator=generator)
                if init == "auxiliary"
                else self.encoder_window(encoded)
            )
            filtered = self.filter(
                encoded.observations,
                initial=window,
                actions=actions,
                masks=encoded.masks,
                rule_inputs=encoded.rule_inputs,
                generator=generator,
                keep_samples=True,
                covariances=False,
            )
            latent = filtered.members  # [B, T, E, d]
            members, circular = self.decoded_members(latent)
            angles = list(self.cfg.state_angles)
            if angles:
                start_angles = (
                    initial_states[:, -1, angles].to(members.dtype) if init == "auxiliary" else None
                )
                members = members.clone()
                members[..., angles] += unwrap_over_time(circular, start_angles).unsqueeze(2)
            elapsed = time.perf_counter() - start
            means = members.mean(dim=2)
            covariances = sample_covariance(members) * self.covariance_scale.to(members.dtype)
            diagnostics = dict(filtered.diagnostics)
            if keep_latent:
                diagnostics["latent"] = latent
            return FilterResult(
                means=means,
                covariances=covariances,
                step_time_s=elapsed / steps,
                members=members,
                diagnostics=diagnostics,
                masks=full,
            )
