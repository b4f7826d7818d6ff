"""Filtering on a manifold (error-state filtering): a nominal state and local coordinates around it.

A unit quaternion, a pose or any state with constraints lives on a manifold whose tangent space has
fewer dimensions (d) than the state's coordinates (D). The belief is a nominal state ``x`` [B, D]
and a distribution over the local error ``δ`` [B, d], with ``x ⊞ δ`` (retraction) and ``y ⊟ x``
(local coordinates) given by the process model: a Gaussian ``N(0, P)`` (:class:`ManifoldGaussian`)
or an ensemble of errors ``δ_e`` [B, E, d], member e being ``x ⊞ δ_e`` (:class:`ManifoldEnsemble`).
Any Gaussian or ensemble rule then acts on the error state, and the wrappers here do the
bookkeeping of the error-state (multiplicative) filter::

    flt = Filter(process, sensors, update=ErrorStateUpdate(KalmanUpdate()))   # the MEKF
    flt = Filter(process, sensors, update=ErrorStateUpdate(UnscentedUpdate(points)),
                 prediction=ErrorStatePrediction(UnscentedPrediction(points)))  # error-state UKF
    flt = Filter(process, sensors,
                 update=ErrorStateEnsembleUpdate(EnsembleKalmanUpdate(ensemble_size=32)))  # EnKF

Gaussian (:class:`ErrorStatePrediction`, :class:`ErrorStateUpdate`):

* prediction: ``x' = f(x, a)``, the inner rule predicts ``N(0, P)`` through
  ``f_err(δ) = f(x ⊞ δ, a) ⊟ f(x, a)``; a non-zero predicted error mean (sigma points) is injected.
* update, per modality: the inner rule updates ``N(0, P)`` with ``h_err(δ) = h(x ⊞ Π δ)``; the
  error mean is injected, ``x <- x ⊞ δ``, and the covariance reset ``P <- G P G^T`` with the
  model's ``error_reset(δ)`` when it has one.

Ensemble (:class:`ErrorStateSamplePrediction`, :class:`ErrorStateEnsembleUpdate`):

* prediction: every member ``x ⊞ δ_e`` through one draw of the stochastic transition, the nominal
  through ``f``, and the members' local coordinates ``x'_e ⊟ f(x, a)`` around it;
* update, per modality: the inner ensemble rule corrects the errors ``δ_e`` with
  ``h_err(δ) = h(x ⊞ Π δ)`` (the members' readings), in local coordinates around the nominal;
* after either, the ensemble is re-centred: the errors' mean moves into the nominal,
  ``x <- x ⊞ mean(δ)``, ``δ_e <- δ_e - mean(δ)`` (first order in the spread), so the nominal
  stays the members' mean and the errors stay small, where local coordinates are accurate.

The process model provides the manifold: ``error_dim``, ``retract(x, δ)``, ``local(x, y)``,
``error_noise_covariance(x, a)``, and optionally ``error_linearize(x, a)`` (an analytic error
Jacobian at δ = 0), ``error_reset(δ)`` and ``sample_transition(x, a, *, generator)`` (one draw
of the stochastic transition, for a model whose noise does not simply add in local coordinates,
e.g. gyroscope noise entering the rotation rate). Sensors may provide ``error_linearize``
(including their projection), ``error_projection`` (which error directions they see) and
``observation_noise(x, z, adaptive)`` (an observation-dependent R).

Both update wrappers take the filter's ``measurement_noise`` {m: [B, T, Dz, Dz]} (a full R
replacing the sensor's) and read one rule input, ``noise_scale`` {m: [B, T]}: a positive factor on
the R in use (the sensor's, adaptive or not, or the given one), a learned heteroscedastic
correction that leaves the classical filter unchanged where it is 1::

    flt(observations, initial=start, actions=gyro, rule_inputs={"noise_scale": {"acc": scale}})
"""

from __future__ import annotations

from .ensemble_rules import ErrorStateEnsembleUpdate, ErrorStateSamplePrediction
from .error_beliefs import ManifoldEnsemble, ManifoldGaussian
from .error_models import ErrorStateProcess, ErrorStateSensor, error_state_noise
from .gaussian_rules import ErrorStatePrediction, ErrorStateUpdate

__all__ = [
    "ManifoldGaussian",
    "ManifoldEnsemble",
    "ErrorStateProcess",
    "ErrorStateSensor",
    "ErrorStatePrediction",
    "ErrorStateUpdate",
    "ErrorStateSamplePrediction",
    "ErrorStateEnsembleUpdate",
    "error_state_noise",
]
