"""A simulated stand-in for the paper's soft robot: a five-segment arm in MuJoCo.

40 pneumatic-like tendon actuators (commanded pressure -> chamber pressure with a first-order lag,
tendon pull proportional to it), 5 IMUs (accelerometer + gyroscope: 30 values), a camera in front
(RGB and depth, 64x64 or 224x224), and the hand tip's pose [x, y, z, qx, qy, qz, qw] as ground
truth, at 30 Hz, in trials from one equilibrium posture to the next. See ``docs/softrobot.md``.

* :func:`generate` / :func:`main_generate` -- write a dataset in the filterkit HDF5 format
  (:mod:`.generation`, its chains simulated by :mod:`.chain_simulation`; the command line
  :mod:`.softrobot_cli`).
* :func:`default_dataset` -- a small dataset, generated once and cached by its parameters
  (:mod:`.dataset_cache`).
* :class:`SoftArmSimulator` -- the arm itself, trial by trial; :class:`ArmConfig`,
  :class:`NoiseConfig` -- its constants and sensor noise.
* :func:`gl_backend_info` -- which offscreen OpenGL backend MuJoCo uses, and why.

Importing this package chooses MuJoCo's OpenGL backend (``MUJOCO_GL``) before mujoco is imported:
see :mod:`filterkit.apps.softrobot.rendering`. Import it before anything else imports mujoco.
Without mujoco, importing it raises ``ModuleNotFoundError`` naming the extra to install
(``pip install 'filterkit[softrobot]'``).
"""

from ..._optional import check_installed as _check_installed
from .rendering import select_gl_backend as _select_gl_backend

# Checked without importing mujoco, which must wait for the backend choice below.
_check_installed(
    "mujoco", extra="softrobot", purpose="filterkit.apps.softrobot (the simulated soft robot)"
)
_select_gl_backend()  # must run before the imports below bring in mujoco

from .arm_model import (  # noqa: E402
    FRAME_RATE_HZ,
    STATE_NAMES,
    STATE_UNITS,
    ArmConfig,
    CameraConfig,
    action_names,
    build_mjcf,
    imu_names,
    imu_units,
)
from .dataset_cache import default_cache_dir, default_dataset  # noqa: E402
from .generation import PRESETS, dataset_metadata, generate  # noqa: E402
from .rendering import (  # noqa: E402
    ArmRenderer,
    GLBackendInfo,
    RenderBackendError,
    gl_backend_info,
    procedural_image,
    rendering_available,
    wall_image,
)
from .simulator import NoiseConfig, SoftArmSimulator, Trial, quaternion_xyzw  # noqa: E402
from .softrobot_cli import main_generate  # noqa: E402

__all__ = [
    "FRAME_RATE_HZ",
    "PRESETS",
    "STATE_NAMES",
    "STATE_UNITS",
    "ArmConfig",
    "ArmRenderer",
    "CameraConfig",
    "GLBackendInfo",
    "NoiseConfig",
    "RenderBackendError",
    "SoftArmSimulator",
    "Trial",
    "action_names",
    "build_mjcf",
    "dataset_metadata",
    "default_cache_dir",
    "default_dataset",
    "generate",
    "gl_backend_info",
    "imu_names",
    "imu_units",
    "main_generate",
    "procedural_image",
    "quaternion_xyzw",
    "rendering_available",
    "wall_image",
]
