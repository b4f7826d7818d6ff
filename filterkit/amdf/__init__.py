"""α-MDF (Liu, Zhou, Ikemoto, Ben Amor): attention-gain latent ensemble filtering, and its baselines.

* The attention that replaces the Kalman gain is a core update rule:
  :class:`~filterkit.AttentionGain` (over given latent ensembles) and
  :class:`~filterkit.AttentionUpdate` (in the real state space, in any :class:`~filterkit.Filter`).
* :class:`TransformerProcessModel` -- the windowed transformer transition (over a
  :class:`~filterkit.WindowedEnsemble`, predicted by :class:`~filterkit.WindowedPrediction`).
* :class:`AlphaMDF` -- the latent filter (its ``update``: the attention gain or the latent EnKF
  gain; a :class:`~filterkit.Filter` runs it); :class:`FusionEnKF`
  -- the feature / unimodal / crossmodal fusion baselines on the same pipeline.
* :class:`AlphaMDFConfig` (``.paper(...)``, ``.cpu(...)``), :func:`make_latent_filter`,
  :func:`build`, :data:`LATENT_FILTERS`.
"""

from .alpha_mdf import AlphaMDF
from .config import AUTHORS_CODE_ATTENTION, PAPER_ATTENTION, AlphaMDFConfig
from .encoders import GaussianEncoder, LatentEnsembleEncoder
from .enkf import LatentEnKFGain, enkf_update
from .fusion import FUSIONS, FusionEnKF
from .latent import Encoded, LatentEnsembleFilter
from .presets import LATENT_FILTERS, build, make_latent_filter
from .transformer import PROCESS_PRESETS, TransformerProcessModel

__all__ = [
    "LatentEnKFGain",
    "enkf_update",
    "TransformerProcessModel",
    "PROCESS_PRESETS",
    "LatentEnsembleEncoder",
    "GaussianEncoder",
    "LatentEnsembleFilter",
    "Encoded",
    "AlphaMDF",
    "FusionEnKF",
    "FUSIONS",
    "AlphaMDFConfig",
    "AUTHORS_CODE_ATTENTION",
    "PAPER_ATTENTION",
    "LATENT_FILTERS",
    "make_latent_filter",
    "build",
]
