"""The sizes and options of a learned filter family: :class:`LearnedSetup`."""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass
class LearnedSetup:
    """Dimensions and sizes of a learned filter family (JSON-serialisable: saved with checkpoints).

    ``modalities`` maps each vector modality to its observation dimension; ``latent_obs_dim`` is
    the size of each encoder's output z (default: the modality's own dimension).
    ``architecture`` is the process model's ('mlp', 'residual', 'linear'); ``encoder_hidden`` and
    ``measurement_hidden`` are the widths of the sensor encoder and of h(x) (``()``: affine).
    Training windows start from ``N(x_0 + e, (initial_std^2 + initial_error_std^2) I)`` with
    ``e ~ N(0, initial_error_std^2 I)``: a start off the truth, as at test time when a filter starts
    from a prior, makes the sensor side learn to pull a wrong estimate back (with starts on the
    truth and a good process model, ignoring the sensors costs little in a short window).
    ``angles`` are the state indices that are angles (radians): the process model's networks (f
    and a heteroscedastic Q) read their (sin, cos) (:class:`~filterkit.learned.AngleFeatures`);
    the sensor side reads the raw state, since a sensor may measure the unwrapped angle.
    Particle filters resample (soft, ``soft_alpha``) where the effective sample size falls below
    ``ess_threshold * num_particles``.
    ``normalization`` holds the training data's statistics
    (:meth:`filterkit.data.NormalizationStats.to_dict`, keys ``obs/<m>``, ``action``, ``state``),
    saved with every checkpoint as part of the setup: observations and actions with statistics
    are normalised before the networks; with ``state`` statistics the filter runs on normalised
    states inside (so the loss weighs every component alike whatever its unit) and takes and
    returns beliefs in the data's own units (see :class:`DifferentiableFilter`).
    """

    state_dim: int
    modalities: dict[str, int]
    action_dim: int = 0
    hidden: tuple[int, ...] = (64, 64)
    architecture: str = "residual"
    encoder_hidden: tuple[int, ...] = (64,)
    measurement_hidden: tuple[int, ...] = (64,)
    latent_obs_dim: int | None = None
    ensemble_size: int = 32
    num_particles: int = 100
    soft_alpha: float = 0.5
    ess_threshold: float = 0.5
    initial_std: float = 0.1
    initial_error_std: float = 0.0
    normalization: dict | None = None
    angles: tuple[int, ...] = ()
    extra: dict = field(default_factory=dict)

    def obs_dim(self, modality: str) -> int:
        """Dz of the encoder output for ``modality``: ``latent_obs_dim`` if set, else the modality's own."""
        return self.latent_obs_dim or self.modalities[modality]
