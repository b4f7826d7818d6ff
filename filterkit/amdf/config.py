"""Options of the latent ensemble filters (α-MDF, its latent-EnKF swap, the fusion baselines).

One JSON-serialisable dataclass; ``AlphaMDFConfig.paper(...)`` gives the paper's sizes and
``AlphaMDFConfig.cpu(...)`` a small configuration that trains on a laptop CPU in minutes.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, fields, replace
from typing import Any

from .._checks import check_choice, check_indices, check_positive_int
from ..updates.attention import KEY_MODES, POSITIONAL, SCALES

GAINS = ("attention", "enkf")
IMAGE_ENCODERS = ("small_cnn", "resnet18")
INITS = ("auxiliary", "encoders")

_ATTENTION_DEFAULTS = {
    "heads": 1,
    "scale": "paper",
    "layer_norm": False,
    "diagonal_mask": True,
    "project_qk": False,
    "keys": "sorted",
    "positional": "sinusoidal",
    "block_embedding": True,
}
PAPER_ATTENTION = {
    "heads": 1,
    "scale": "paper",
    "layer_norm": False,
    "diagonal_mask": True,
    "project_qk": False,
    "keys": "members",
    "positional": "concatenated",
    "block_embedding": False,
}
"""The paper's equation, exactly: ``softmax(Q (X' ⊕ Y')^T / sqrt(E) ∘ M~) (X ⊕ Y)`` with one head,
the learned query Q [d_x, E] dotted with the zero-centred keys in member order, sinusoidal
positional embeddings added to Q and to the keys over their positions in X ⊕ Y^1 ⊕ ..., and no
learned block embedding. :meth:`AlphaMDFConfig.paper` uses it; the library's default differs in
``keys='sorted'`` (member-order invariant weights), ``positional='sinusoidal'`` (positions within
a block) and ``block_embedding=True`` (see docs/softrobot.md)."""
AUTHORS_CODE_ATTENTION = {
    "heads": 4,
    "scale": "per_head",
    "layer_norm": True,
    "project_qk": True,
    "keys": "members",
    "positional": "sinusoidal",
}
"""Attention options matching the authors' public code (4 averaged heads, scale 1/sqrt(E/heads),
LayerNorm over the members, member-mixing query/key projections, keys in member order); pass
as ``attention=AUTHORS_CODE_ATTENTION``."""

_PROCESS_DEFAULTS = {
    "embed_hidden": (32,),
    "heads": 2,
    "layers": 1,
    "feedforward": 64,
    "head_hidden": (32,),
    "residual": True,
}
_ENKF_DEFAULTS = {
    "noise_hidden": 64,
    "min_std": 1e-3,
    "init_std": 0.1,
    # Covariance localisation with the identity: with fewer members than latent dimensions the
    # sample cross-covariances are mostly sampling noise, and the unlocalised gain moves every
    # index by every other index's innovation (docs/results.md, α-MDF learning curves).
    "localization": "diagonal",
}


def _tuples(value: Any) -> Any:
    """Lists (from JSON) back to tuples, recursively through dicts."""
    if isinstance(value, list):
        return tuple(_tuples(v) for v in value)
    if isinstance(value, dict):
        return {k: _tuples(v) for k, v in value.items()}
    return value


def _merged(name: str, given: Mapping[str, Any], defaults: Mapping[str, Any]) -> dict[str, Any]:
    unknown = set(given) - set(defaults)
    if unknown:
        raise ValueError(
            f"{name}: unknown options {sorted(unknown)}; expected some of {sorted(defaults)}"
        )
    return {**defaults, **_tuples(dict(given))}


@dataclass(frozen=True)
class AlphaMDFConfig:
    """Sizes and options of a latent ensemble filter.

    Data
        ``state_dim`` (the real state), ``modalities`` {name: Dz for a vector, or [C, H, W] for an
        image}, ``action_dim`` (0: none); ``state_angles`` (state columns that are angles in
        radians, wrapped or not) and ``observation_angles`` ({vector modality: its angle
        columns}): the filter reads each as its (sin, cos) pair and returns unwrapped angles
        (:mod:`filterkit.circular`).
    Latent filter
        ``latent_dim`` d_x, ``ensemble_size`` E, ``window`` N (latent states the process model
        sees), ``stochastic`` ('flipout', 'dropout' or None) for every stochastic layer.
    Parts
        ``encoder_hidden`` (vector encoders: stochastic MLP to d_x), ``image_encoder``
        ('small_cnn' or 'resnet18') with ``image_features`` (its deterministic output width) and
        ``image_head_hidden`` (stochastic layers to d_x); ``process`` (options of
        :class:`~filterkit.amdf.transformer.TransformerProcessModel`); ``decoder_stem`` and
        ``decoder_hidden`` (D: plain stem, stochastic layers); ``auxiliary_hidden`` (A).
    Gain
        ``gain`` 'attention' (options ``attention``, see
        :class:`~filterkit.AttentionGain`) or 'enkf' (``enkf``: the R models and the
        covariance ``localization``, 'diagonal' by default; 'none' is the authors' dEnKF, see
        :class:`~filterkit.amdf.LatentEnKFGain`).
    Training and start
        ``modality_dropout``: per-sample probability of hiding each modality in training (one
        modality is always kept); ``init_noise_std``: standard deviation of the noise added to
        the true states before the auxiliary model lifts them (training and ``init='auxiliary'``);
        ``unroll``: filtered steps per training window after the N lifted ones (None: the whole
        window; 2: the paper's two-step curriculum, see
        :meth:`~filterkit.amdf.latent.LatentEnsembleFilter.training_loss`);
        ``calibration_weight``: weight of the ensemble NLL term that trains the spread (0: the
        paper's loss, on the ensemble mean only); ``calibration_floor``: the covariance floor of
        that term, relative to each state component's mean squared error in the batch (it
        bounds the term for the collapsed ensembles of an untrained filter; it must stay well
        below the posterior's variances, or the term calibrates ``S + floor`` rather than the
        reported sample covariance ``S``).
    """

    state_dim: int
    modalities: dict[str, Any]
    action_dim: int = 0
    latent_dim: int = 32
    ensemble_size: int = 16
    window: int = 3
    stochastic: str | None = "flipout"
    encoder_hidden: tuple[int, ...] = (32, 64)
    image_encoder: str = "small_cnn"
    image_features: int = 256
    image_head_hidden: tuple[int, ...] = (64,)
    process: dict[str, Any] = field(default_factory=dict)
    decoder_stem: tuple[int, ...] = (32,)
    decoder_hidden: tuple[int, ...] = (32, 16)
    auxiliary_hidden: tuple[int, ...] = (32,)
    gain: str = "attention"
    attention: dict[str, Any] = field(default_factory=dict)
    enkf: dict[str, Any] = field(default_factory=dict)
    modality_dropout: float = 0.2
    init_noise_std: float = 0.0
    unroll: int | None = None
    calibration_weight: float = 1.0
    calibration_floor: float = 1e-3
    state_angles: tuple[int, ...] = ()
    observation_angles: dict[str, tuple[int, ...]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        check_positive_int("state_dim", self.state_dim)
        if (
            isinstance(self.action_dim, bool)
            or not isinstance(self.action_dim, int)
            or self.action_dim < 0
        ):
            raise ValueError(f"action_dim: expected an integer >= 0, got {self.action_dim!r}")
        if not isinstance(self.modalities, Mapping) or not self.modalities:
            raise ValueError(
                f"modalities: expected a non-empty {{name: dim or [C, H, W]}}, got {self.modalities!r}"
            )
        modalities: dict[str, Any] = {}
        for name, spec in self.modalities.items():
            if not isinstance(name, str) or not name or name == "state":
                raise ValueError(
                    f"modalities: expected non-empty names other than 'state', got {name!r}"
                )
            if isinstance(spec, int) and not isinstance(spec, bool):
                modalities[name] = check_positive_int(f"modalities[{name!r}]", spec)
            elif isinstance(spec, (list, tuple)) and len(spec) == 3:
                modalities[name] = tuple(
                    check_positive_int(f"modalities[{name!r}]", s) for s in spec
                )
            else:
                raise ValueError(
                    f"modalities[{name!r}]: expected a vector size or [C, H, W], got {spec!r}"
                )
        object.__setattr__(self, "modalities", modalities)
        object.__setattr__(
            self, "state_angles", check_indices("state_angles", self.state_angles, self.state_dim)
        )
        if not isinstance(self.observation_angles, Mapping):
            raise ValueError(
                f"observation_angles: expected {{vector modality: column indices}}, got {self.observation_angles!r}"
            )
        observation_angles = {}
        for name, columns in self.observation_angles.items():
            spec = modalities.get(name)
            if not isinstance(spec, int):
                raise ValueError(
                    f"observation_angles: expected vector modalities among {list(modalities)}, got {name!r}"
                )
            observation_angles[name] = check_indices(f"observation_angles[{name!r}]", columns, spec)
        object.__setattr__(self, "observation_angles", observation_angles)
        for name in ("latent_dim", "window", "image_features"):
            check_positive_int(name, getattr(self, name))
        check_positive_int("ensemble_size", self.ensemble_size)
        if self.ensemble_size < 2:
            raise ValueError(
                f"ensemble_size: expected at least 2 members, got {self.ensemble_size}"
            )
        if self.stochastic is not None:
            check_choice("stochastic", self.stochastic, ("flipout", "dropout"))
        check_choice("image_encoder", self.image_encoder, IMAGE_ENCODERS)
        check_choice("gain", self.gain, GAINS)
        for name in (
            "encoder_hidden",
            "image_head_hidden",
            "decoder_stem",
            "decoder_hidden",
            "auxiliary_hidden",
        ):
            value = tuple(getattr(self, name))
            for size in value:
                check_positive_int(name, size)
            object.__setattr__(self, name, value)
        object.__setattr__(self, "process", _merged("process", self.process, _PROCESS_DEFAULTS))
        attention = _merged("attention", self.attention, _ATTENTION_DEFAULTS)
        check_choice("attention.scale", attention["scale"], SCALES)
        check_choice("attention.keys", attention["keys"], KEY_MODES)
        check_choice("attention.positional", attention["positional"], POSITIONAL)
        object.__setattr__(self, "attention", attention)
        object.__setattr__(self, "enkf", _merged("enkf", self.enkf, _ENKF_DEFAULTS))
        if not 0.0 <= self.modality_dropout < 1.0:
            raise ValueError(
                f"modality_dropout: expected a probability in [0, 1), got {self.modality_dropout!r}"
            )
        if not self.init_noise_std >= 0.0:
            raise ValueError(f"init_noise_std: expected a number >= 0, got {self.init_noise_std!r}")
        if self.unroll is not None and (
            isinstance(self.unroll, bool) or not isinstance(self.unroll, int) or self.unroll < 2
        ):
            raise ValueError(
                f"unroll: expected None (the whole window) or an integer >= 2, got {self.unroll!r}"
            )
        if not self.calibration_weight >= 0.0:
            raise ValueError(
                f"calibration_weight: expected a number >= 0, got {self.calibration_weight!r}"
            )
        if not self.calibration_floor > 0.0:
            raise ValueError(
                f"calibration_floor: expected a number > 0, got {self.calibration_floor!r}"
            )

    @property
    def embedded_state_dim(self) -> int:
        """What the auxiliary model reads and the decoder predicts: D_s plus one cosine per
        state angle."""
        return self.state_dim + len(self.state_angles)

    def encoder_input(self, name: str) -> Any:
        """What modality ``name``'s encoder reads: its image shape, or its size plus one cosine
        per declared angle column."""
        spec = self.modalities[name]
        return (
            spec if isinstance(spec, tuple) else spec + len(self.observation_angles.get(name, ()))
        )

    @property
    def image_modalities(self) -> tuple[str, ...]:
        """Names of the image modalities (those given as [C, H, W])."""
        return tuple(k for k, v in self.modalities.items() if isinstance(v, tuple))

    def with_options(self, **changes: Any) -> AlphaMDFConfig:
        """A copy with ``changes``; dict options (``attention``, ``process``, ``enkf``) are merged."""
        for key in ("attention", "process", "enkf"):
            if key in changes:
                changes[key] = {**getattr(self, key), **changes[key]}
        return replace(self, **changes)

    @classmethod
    def paper(
        cls, state_dim: int, modalities: Mapping[str, Any], action_dim: int = 0, **overrides: Any
    ) -> AlphaMDFConfig:
        """The paper's sizes (d_x 256, E 32, N 3, encoders 128-256-512-d_x, 3 attention layers of 8
        heads), its attention gain exactly (:data:`PAPER_ATTENTION`) and its training loss (the
        two-step unroll on the decoded ensemble mean, no spread term); ``overrides`` on top (an
        ``attention`` dict is merged into the paper's)."""
        overrides = dict(overrides)
        attention = {**PAPER_ATTENTION, **dict(overrides.pop("attention", {}))}
        options: dict[str, Any] = dict(
            attention=attention,
            unroll=2,
            calibration_weight=0.0,
            latent_dim=256,
            ensemble_size=32,
            window=3,
            encoder_hidden=(128, 256, 512),
            image_encoder="resnet18",
            image_features=2048,
            image_head_hidden=(512,),
            process={
                "embed_hidden": (256, 256, 256),
                "heads": 8,
                "layers": 3,
                "feedforward": 1024,
                "head_hidden": (256, 256),
            },
            decoder_stem=(256,),
            decoder_hidden=(128, 32),
            auxiliary_hidden=(32, 128, 256),
        )
        options.update(overrides)
        return cls(
            state_dim=state_dim, modalities=dict(modalities), action_dim=action_dim, **options
        )

    @classmethod
    def cpu(
        cls, state_dim: int, modalities: Mapping[str, Any], action_dim: int = 0, **overrides: Any
    ) -> AlphaMDFConfig:
        """A small configuration: d_x 32, E 16, N 3, one attention layer of 2 heads, and the
        library's default attention (sorted keys, block embedding; see :data:`PAPER_ATTENTION`)."""
        return cls(
            state_dim=state_dim, modalities=dict(modalities), action_dim=action_dim, **overrides
        )

    def to_dict(self) -> dict[str, Any]:
        """A JSON-serialisable dict of every option (image shapes as lists)."""
        data = asdict(self)
        data["modalities"] = {
            k: list(v) if isinstance(v, tuple) else v for k, v in self.modalities.items()
        }
        return data

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> AlphaMDFConfig:
        """The config from :meth:`to_dict`'s output; unknown keys raise ValueError."""
        known = {f.name for f in fields(cls)}
        unknown = set(data) - known
        if unknown:
            raise ValueError(
                f"AlphaMDFConfig: unknown options {sorted(unknown)}; expected some of {sorted(known)}"
            )
        return cls(**_tuples(dict(data)))
