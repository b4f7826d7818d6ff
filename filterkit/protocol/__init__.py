"""The controlled-comparison protocol for learned filters: same process model, data and budget.

Two ways, chosen by one option (``ProtocolConfig.protocol``):

* ``'frozen-process'`` -- train the shared process model once (one-step Gaussian NLL of
  ``x_t`` given ``x_{t-1}, a_t``, which learns f and Q), freeze it, then train each filter's
  sensor side (encoders, R, likelihoods) with the process model as the very same object.
* ``'end-to-end'`` -- train every filter end to end, each from an exact copy of the same
  initialised process model and sensors, with the same seed, data splits and step budget.

One module each: ``protocol_config`` (:class:`ProtocolConfig`, the budgets and seeds it resolves to),
``learned_protocol`` (the process model's pre-training and :func:`train_learned_filters`),
``calibration`` (the covariance scale, the filter as evaluated), ``summaries`` (what results
files say) and ``latent_protocol`` (:func:`train_latent_filters`, :func:`run_latent_filter`).
"""

from .calibration import calibrate_on, calibration_record, evaluation_view
from .latent_protocol import run_latent_filter, train_latent_filters
from .learned_protocol import OneStepObjective, pretrain_process_model, train_learned_filters
from .protocol_config import (
    DEFAULT_PRETRAIN_SECONDS,
    DEFAULT_TRAIN_SECONDS,
    PROTOCOLS,
    UNBOUNDED_STEPS,
    ProtocolConfig,
    learned_train_config,
    own_parts_seed,
)
from .summaries import mean_and_standard_error, protocol_summary, training_record

__all__ = [
    "PROTOCOLS",
    "DEFAULT_TRAIN_SECONDS",
    "DEFAULT_PRETRAIN_SECONDS",
    "UNBOUNDED_STEPS",
    "ProtocolConfig",
    "OneStepObjective",
    "own_parts_seed",
    "learned_train_config",
    "training_record",
    "pretrain_process_model",
    "train_learned_filters",
    "calibrate_on",
    "calibration_record",
    "evaluation_view",
    "protocol_summary",
    "mean_and_standard_error",
    "train_latent_filters",
    "run_latent_filter",
]
