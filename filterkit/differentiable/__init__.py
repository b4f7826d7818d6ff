"""Differentiable filters over one shared learned process model: dEKF, DPF, dPF-M-lrn, dEnKF.

Each named filter is a :class:`~filterkit.Filter` whose process model is the *same object* for
all of them (or an exact copy, under the end-to-end protocol), with learned sensor encoders and
one update rule that differs:

* ``dekf``  -- Kalman gain, autodiff Jacobians of the learned model, learned Q and R, Joseph form.
* ``denkf`` -- ensemble Kalman gain, learned R from the encoder, reparameterised perturbations.
* ``dpf``   -- particle reweighting by a learned likelihood l(z, x), soft resampling when the
  effective sample size is low, its own learned constant process noise (Jonschkowski et al.).
* ``dpf-m-lrn`` -- the DPF (its own learned constant process noise) trained with the
  mixture NLL of the true state under the particle set ("M", Kloss et al. 2021) and reweighting
  by a learned likelihood l(z, x) ("lrn", their alternative to the sensor's analytic
  ``N(z; h(x), R)``); its covariance is the mixture's (particle spread plus kernel).

Every filter runs the shared mean dynamics; its process noise Q is the shared model's or, where
the preset says so, its own, learned with the filter (the one-step Q of the pre-training is the
noise of one step from the *true* state, which a filter that carries its own error needs more of).
* ``dattn`` -- α-MDF's attention gain in the real state space (d_x = state dimension), over an
  ensemble: a learned, per-dimension, context-dependent gain in place of the Kalman gain.
* ``kalmannet`` -- KalmanNet's recurrent learned gain (architecture #2,
  :class:`~filterkit.updates.KalmanNetUpdate`) over the same model, trained with the MSE as in
  its paper; its covariance is the Joseph-form propagation with the learned gain (NEES checks it).

:class:`DifferentiableFilter` adds what training needs (the initial belief from the first true
state of a window, the loss) and implements the trainer's ``Trainable`` contract.

One module each: ``learned_setup`` (:class:`LearnedSetup`, the sizes), ``differentiable_filter``
(:class:`DifferentiableFilter` and its losses), ``process_noise`` (:class:`WithProcessNoise`, a
filter's own Q) and ``learned_presets`` (the presets and :func:`build_learned_filter`).
"""

from .differentiable_filter import LOSSES, MIXTURE_LOSSES, DifferentiableFilter
from .learned_presets import (
    KALMANNET_GAIN_WIDTH,
    KALMANNET_WARMUP_STEPS,
    LEARNED_FILTERS,
    LEARNED_PRESETS,
    LIKELIHOODS,
    OWN_NOISE_MIN_STD,
    PROCESS_NOISES,
    LearnedPreset,
    build_learned_filter,
    check_ensemble_loss,
    kalmannet_multiplier,
    make_shared_parts,
    preset_ensemble_size,
    preset_update,
)
from .learned_setup import LearnedSetup
from .process_noise import WithProcessNoise

# A checkpoint records the trained model's class by its path (config.json's "model_class"): the
# public one, where the class was defined before the package was split into modules.
DifferentiableFilter.__module__ = __name__

__all__ = [
    "LOSSES",
    "MIXTURE_LOSSES",
    "LEARNED_FILTERS",
    "LIKELIHOODS",
    "PROCESS_NOISES",
    "LearnedSetup",
    "WithProcessNoise",
    "DifferentiableFilter",
    "make_shared_parts",
    "LearnedPreset",
    "KALMANNET_WARMUP_STEPS",
    "LEARNED_PRESETS",
    "check_ensemble_loss",
    "preset_ensemble_size",
    "KALMANNET_GAIN_WIDTH",
    "kalmannet_multiplier",
    "preset_update",
    "OWN_NOISE_MIN_STD",
    "build_learned_filter",
]
