"""BROAD: IMU orientation estimation on real recordings with motion-capture ground truth.

Data: the Berlin Robust Orientation Estimation Assessment Dataset by D. Laidig, M. Caruso,
A. Cereatti and T. Seel, "BROAD - A Benchmark for Robust Inertial Orientation Estimation",
Data 6(7), 2021, doi:10.3390/data6070072, github.com/dlaidig/broad (CC BY 4.0). The data are
not part of filterkit; every function takes the path of a local copy.

* :mod:`.reader` -- :func:`load_broad`, :func:`to_sequences` (state = quaternion, action = gyroscope,
  observations ``acc`` and ``mag``); its parts :mod:`.broad_records` (:class:`BroadTrial`,
  :class:`BroadSequences`), :mod:`.trial_resampling` (:func:`resample_trial`) and
  :mod:`.trial_batches` (:func:`to_sequences`).
* :mod:`.location` -- :func:`broad_data_dir`: ``$FILTERKIT_BROAD``, else ``../shared/data/broad``
  beside the repository, where the tests, notebooks and benchmarks look for the data.
* :mod:`filterkit.quaternion` -- the small torch quaternion toolbox (w, x, y, z) it uses.
* :mod:`.metric` -- :func:`broad_errors`: total / heading / inclination RMSE (degrees).
* :mod:`.imu_models` -- the quaternion process model, the accelerometer and magnetometer models,
  :class:`NoiseParameters`, :func:`initial_orientation` and :func:`integrate_gyroscope`; its parts
  :mod:`.imu_process` (the process model), :mod:`.imu_sensors` (the sensor models),
  :mod:`.imu_parameters` (:class:`NoiseParameters`) and :mod:`.imu_tensors` (their helpers).
* :mod:`.orientation_filters` -- :class:`QuaternionEKF` and :class:`QuaternionUKF` (error-state filters).
* :mod:`.tuning` -- :func:`tune_noise`: the noise parameters from training trials.
* :mod:`.features` -- :func:`disturbance_features`: causal per-sample cues of disturbances.
* :mod:`.learned` -- :class:`LearnedNoiseEKF` (dEKF with a learned heteroscedastic R) and the
  parts every learned BROAD filter shares (:class:`NoiseScaleNet`, :func:`training_view`).
* :mod:`.ensemble` -- :class:`LearnedNoiseEnKF` (dEnKF) and :class:`AxisWeightingFilter` (a learned
  per-axis weighting), both one :class:`~filterkit.Filter` over a manifold ensemble.
* :mod:`.training` -- :func:`train_learned_filter` and :func:`build_learned`.
* :mod:`.vqf_peer` -- VQF (PyPI ``vqf``) on the same trials.
* :mod:`.benchmark` -- :func:`run_broad_benchmark` and the command line; its parts
  :mod:`.benchmark_rows` (the trials of a run, the scored rows), :mod:`.benchmark_runs` (each
  kind of filter run and scored) and :mod:`.benchmark_tables` (the summary and its tables).
"""

from .imu_disturbances import disturbance_features
from .imu_models import (
    TUNED_50HZ,
    GravityModel,
    MagneticFieldModel,
    NoiseParameters,
    QuaternionProcessModel,
    initial_orientation,
    integrate_gyroscope,
)
from .learned import (
    LearnedNoiseEKF,
    LearnedOrientationFilter,
    NoiseScaleNet,
    orientation_loss,
    training_view,
)
from .location import BROAD_ENV, broad_data_dir, has_broad_data, missing_broad
from .metric import BroadErrors, broad_errors
from .orientation_ensembles import AxisWeightingFilter, AxisWeightingUpdate, LearnedNoiseEnKF
from .orientation_filters import (
    ErrorStateFilter,
    QuaternionEKF,
    QuaternionUKF,
    make_quaternion_filter,
)
from .reader import ATTRIBUTION, BroadSequences, BroadTrial, list_trials, load_broad, to_sequences
from .training import LEARNED, build_learned, train_learned_filter
from .tuning import tune_noise

__all__ = [
    "ATTRIBUTION",
    "BroadTrial",
    "BroadSequences",
    "load_broad",
    "list_trials",
    "to_sequences",
    "BROAD_ENV",
    "broad_data_dir",
    "has_broad_data",
    "missing_broad",
    "BroadErrors",
    "broad_errors",
    "NoiseParameters",
    "TUNED_50HZ",
    "QuaternionProcessModel",
    "GravityModel",
    "MagneticFieldModel",
    "ErrorStateFilter",
    "QuaternionEKF",
    "QuaternionUKF",
    "initial_orientation",
    "integrate_gyroscope",
    "make_quaternion_filter",
    "tune_noise",
    "disturbance_features",
    "NoiseScaleNet",
    "LearnedOrientationFilter",
    "LearnedNoiseEKF",
    "LearnedNoiseEnKF",
    "AxisWeightingFilter",
    "AxisWeightingUpdate",
    "training_view",
    "orientation_loss",
    "LEARNED",
    "build_learned",
    "train_learned_filter",
]
