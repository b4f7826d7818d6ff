"""α-MDF (Liu, Zhou, Ikemoto, Ben Amor): a latent ensemble filter whose gain is an attention.

Per modality m an encoder s^m gives a latent observation ensemble Y^m [E, d_x] (E draws of its
stochastic layers); the transformer process model predicts the latent ensemble from the window
of the N last ones and the action; the attention gain fuses all modalities at once; the decoder D
maps members to the real state; the auxiliary model A lifts true states into the latent space to
start the filter. ``update=LatentEnKFGain(...)`` (or ``config.gain='enkf'``) swaps the attention
for the latent ensemble Kalman gain (with a learned diagonal R per modality) and changes nothing
else: the controlled comparison.

    model = AlphaMDF(AlphaMDFConfig.cpu(state_dim=7, modalities={"imu": 30}, action_dim=40))
    result = model({"imu": y}, actions=a, initial_states=x[:, :3])   # y [B, T, 30], x [B, T, 7]
    loss = model.training_loss(Sequences(x, {"imu": y}, a), generator=g)
"""

from __future__ import annotations

from collections.abc import Mapping

from torch import Tensor, nn

from ..updates.attention import AttentionGain
from ..updates.base import UpdateRule
from .config import AlphaMDFConfig
from .encoders import LatentEnsembleEncoder
from .enkf import LatentEnKFGain
from .latent import Encoded, LatentEnsembleFilter
from .transformer import TransformerProcessModel


def make_latent_encoders(config: AlphaMDFConfig) -> dict[str, LatentEnsembleEncoder]:
    """One latent ensemble encoder per modality: vectors (with a cosine per declared angle
    column, ``config.encoder_input``) through ``encoder_hidden``, images through the
    ``image_encoder`` trunk and ``image_head_hidden``."""
    encoders = {}
    for name, spec in config.modalities.items():
        if isinstance(spec, tuple):
            encoders[name] = LatentEnsembleEncoder.for_images(
                spec,
                config.latent_dim,
                kind=config.image_encoder,
                features=config.image_features,
                hidden=config.image_head_hidden,
                stochastic=config.stochastic,
            )
        else:
            encoders[name] = LatentEnsembleEncoder.for_vectors(
                config.encoder_input(name),
                config.latent_dim,
                hidden=config.encoder_hidden,
                stochastic=config.stochastic,
            )
    return encoders


class AlphaMDF(LatentEnsembleFilter):
    """α-MDF, or with the latent ensemble Kalman gain the latent EnKF over the same pipeline.

    Args:
        config: :class:`~filterkit.amdf.config.AlphaMDFConfig` (``.paper(...)`` or ``.cpu(...)``).
        update: the update rule on latent ensembles [B, E, d_x]; None builds the config's
            (``config.gain``: the :class:`~filterkit.AttentionGain` with ``config.attention``, or
            the :class:`LatentEnKFGain` with ``config.enkf``). Any rule taking latent observation
            ensembles {m: [B, E, d_x]} fits: the swap is this one argument.
        encoders: {modality: module} replacing the built encoders; a module maps raw
            observations [N, ...] and a size E to a latent ensemble [N, E, d_x] (see
            :class:`~filterkit.amdf.encoders.LatentEnsembleEncoder`). Shared as given.
        process_model: a shared process model (the same object), e.g. from another AlphaMDF,
            so that two filters differ in the gain only.
        decoder: a shared decoder (the same object), as for ``process_model``.
        auxiliary: a shared auxiliary encoder (the same object), as for ``process_model``.
        name: the registry name recorded by :meth:`config`.

    Forward and training: see :class:`~filterkit.amdf.latent.LatentEnsembleFilter`.
    """

    def __init__(
        self,
        config: AlphaMDFConfig,
        *,
        update: UpdateRule | None = None,
        encoders: Mapping[str, nn.Module] | None = None,
        process_model: TransformerProcessModel | None = None,
        decoder: nn.Module | None = None,
        auxiliary: nn.Module | None = None,
        name: str | None = None,
    ) -> None:
        if update is not None and not isinstance(update, UpdateRule):
            raise TypeError(f"update: expected an UpdateRule, got {type(update).__name__}")
        super().__init__(
            config,
            update=update if update is not None else config_update(config),
            observation_keys=tuple(config.modalities),
            process_model=process_model,
            decoder=decoder,
            auxiliary=auxiliary,
        )
        built = (
            make_latent_encoders(config)
            if encoders is None or set(encoders) != set(config.modalities)
            else {}
        )
        given = dict(encoders or {})
        for key in given:
            if key not in config.modalities:
                raise ValueError(
                    f"encoders: expected modalities among {list(config.modalities)}, got {key!r}"
                )
        self.encoders = nn.ModuleDict({m: given.get(m, built.get(m)) for m in self.modalities})
        self.custom_encoders = sorted(given)
        self.custom_update = update is not None
        self.name = name or default_name(config)

    def encode(
        self, observations: Mapping[str, Tensor], masks: Mapping[str, Tensor], *, generator=None
    ) -> Encoded:
        """Latent observation ensembles {m: [B, T, E, d_x]}: each encoder sampled E times per step."""
        latents = {}
        for name in self.modalities:
            if name not in observations:
                continue
            raw = observations[name]
            batch, steps = raw.shape[:2]
            out = self.encoders[name](
                raw.reshape(batch * steps, *raw.shape[2:]), self.ensemble_size
            )
            latents[name] = out.reshape(batch, steps, self.ensemble_size, -1)
        masks = {m: masks[m] for m in latents}
        return Encoded(observations=latents, masks=masks, latents=latents, latent_masks=masks)

    def config(self) -> dict:
        """``{"name", "config", "custom_encoders", "update"}``; :func:`filterkit.amdf.build`
        rebuilds from it (custom encoders and a custom update rule must be passed again)."""
        return {
            "name": self.name,
            "config": self.cfg.to_dict(),
            "custom_encoders": list(self.custom_encoders),
            "update": {**self.gain.describe(), "custom": self.custom_update},
        }


def config_update(config: AlphaMDFConfig) -> UpdateRule:
    """The update rule ``config`` describes: the attention gain (``gain='attention'``, options
    ``config.attention``) or the latent ensemble Kalman gain (``'enkf'``, options ``config.enkf``)."""
    if config.gain == "attention":
        return AttentionGain(
            config.latent_dim, config.ensemble_size, tuple(config.modalities), **config.attention
        )
    return LatentEnKFGain(config.latent_dim, tuple(config.modalities), **config.enkf)


def default_name(config: AlphaMDFConfig) -> str:
    """The registry name a configuration corresponds to: amdf, amdf-nomask or latent-enkf."""
    if config.gain == "enkf":
        return "latent-enkf"
    return "amdf" if config.attention["diagonal_mask"] else "amdf-nomask"
