"""Process and measurement models: torch functions, linear systems (python-control), casadi."""

from .base import (
    FunctionMeasurementModel,
    FunctionProcessModel,
    MeasurementModel,
    ProcessModel,
    autodiff_jacobian,
    autodiff_linearize,
)
from .linear import LinearMeasurementModel, LinearProcessModel

__all__ = [
    "ProcessModel",
    "MeasurementModel",
    "FunctionProcessModel",
    "FunctionMeasurementModel",
    "LinearProcessModel",
    "LinearMeasurementModel",
    "autodiff_jacobian",
    "autodiff_linearize",
]
