"""BROAD: IMU orientation estimation on real recordings with motion-capture ground truth.

Data: the Berlin Robust Orientation Estimation Assessment Dataset by D. Laidig, M. Caruso,
A. Cereatti and T. Seel, "BROAD - A Benchmark for Robust Inertial Orientation Estimation",
Data 6(7), 2021, doi:10.3390/data6070072, github.com/dlaidig/broad (CC BY 4.0). The data are
not part of filterkit; every function takes the path of a local copy.

* :mod:`.loader` -- :func:`load_broad`, :func:`to_sequences` (state = quaternion, action = gyroscope,
  observations ``acc`` and ``mag``).
* :mod:`.quaternion` -- small torch quaternion toolbox (w, x, y, z).
* :mod:`.metric` -- :func:`broad_errors`: total / heading / inclination RMSE (degrees).
* :mod:`.filters` -- the quaternion process model, the accelerometer and magnetometer models,
  :class:`QuaternionEKF` and :class:`QuaternionUKF` (error-state filters) and :func:`tune_noise`.
* :mod:`.vqf_peer` -- VQF (PyPI ``vqf``) on the same trials.
* :mod:`.benchmark` -- :func:`run_broad_benchmark` and the command line.
"""

from .filters import (
    TUNED_50HZ,
    ErrorStateFilter,
    GravityModel,
    MagneticFieldModel,
    NoiseParameters,
    QuaternionEKF,
    QuaternionProcessModel,
    QuaternionUKF,
    initial_orientation,
    integrate_gyroscope,
    make_quaternion_filter,
    tune_noise,
)
from .loader import ATTRIBUTION, BroadSequences, BroadTrial, list_trials, load_broad, to_sequences
from .metric import BroadErrors, broad_errors

__all__ = [
    "ATTRIBUTION",
    "BroadTrial",
    "BroadSequences",
    "load_broad",
    "list_trials",
    "to_sequences",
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
]
