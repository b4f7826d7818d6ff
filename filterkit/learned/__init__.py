"""Learned parts of filters: stochastic layers, learned noise, process models, sensors, likelihoods.

Everything is an ``nn.Module`` acting on rows (batch first) and plugs into the classical
interfaces: :class:`LearnedProcessModel` is a :class:`~filterkit.models.base.ProcessModel`,
``LearnedSensor.measurement`` a :class:`~filterkit.models.base.MeasurementModel`, and
:class:`LearnedSensor` itself an encoder for :class:`filterkit.Filter`.
"""

from .angle_features import AngleFeatures
from .decoder import AuxiliaryEncoder, Decoder
from .layers import (
    ACTIVATIONS,
    LAYER_KINDS,
    StochasticLinear,
    deterministic,
    mlp,
    sampling_generator,
    stochastic_layers,
)
from .likelihood import GaussianLikelihood, LearnedLikelihood, MixtureBandwidth, mixture_nll
from .noise import NoiseModel
from .process import LearnedProcessModel
from .sensors import (
    Encoder,
    LearnedMeasurementModel,
    LearnedSensor,
    MLPEncoder,
    ResNet18Backbone,
    ResNet18Encoder,
    SmallCNNEncoder,
)

__all__ = [
    "AngleFeatures",
    "StochasticLinear",
    "mlp",
    "deterministic",
    "stochastic_layers",
    "sampling_generator",
    "ACTIVATIONS",
    "LAYER_KINDS",
    "NoiseModel",
    "LearnedProcessModel",
    "Encoder",
    "MLPEncoder",
    "SmallCNNEncoder",
    "ResNet18Backbone",
    "ResNet18Encoder",
    "LearnedMeasurementModel",
    "LearnedSensor",
    "LearnedLikelihood",
    "GaussianLikelihood",
    "mixture_nll",
    "MixtureBandwidth",
    "Decoder",
    "AuxiliaryEncoder",
]
