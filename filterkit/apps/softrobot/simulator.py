"""Stepping the soft arm at 30 Hz: pressures in, tip pose, IMU readings and camera images out.

A *trial* goes from one equilibrium posture to the next: the arm starts at rest under the previous
pressures, new desired pressures are commanded, and ``steps`` frames are recorded at 30 Hz.
Frame 0 is the rest posture itself, so ``action[0]`` holds the previous pressures (the ones that
hold the arm there) and ``action[1:]`` the new ones, as the dataset format asks (``action[t]``
drives the transition into step ``t``). After the recorded frames the simulator keeps stepping,
unrecorded, until the arm is at rest again, so that the next trial starts from an equilibrium.

Randomness comes only from the ``numpy.random.Generator`` passed in, in a fixed order per trial:
desired pressures (40 draws), IMU biases (30), IMU white noise (steps x 30), then image noise when
it is switched on. The physics itself is deterministic, so a seed fixes every array.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import mujoco
import numpy as np

from ...data import SequenceRecord
from .arm_model import (
    CAMERA_NAME,
    FRAME_RATE_HZ,
    IMU_AXES,
    TIP_SITE,
    WALL_TEXTURE,
    ArmConfig,
    build_mjcf,
)
from .rendering import (
    ArmRenderer,
    blend_images,
    check_blend,
    procedural_image,
    set_wall_texture,
    wall_image,
)

REST_SPEED = 2e-4
"""A posture counts as at rest when every joint speed is below this (rad/s, m/s) ..."""
REST_ACCELERATION = 2e-3
"""... every joint acceleration below this (rad/s^2, m/s^2), and the chamber pressures have
reached the commanded ones (within 1e-4 bar)."""
MAX_SETTLE_SECONDS = 10.0


@dataclass(frozen=True)
class NoiseConfig:
    """Sensor noise, standard deviations per axis. Biases are drawn once per trial and held."""

    accel_noise_std: float = 0.02
    """Accelerometer white noise per 30 Hz sample, m/s^2."""
    accel_bias_std: float = 0.05
    """Accelerometer bias, constant over a trial, m/s^2."""
    gyro_noise_std: float = 0.005
    """Gyroscope white noise per sample, rad/s (about 0.3 deg/s)."""
    gyro_bias_std: float = 0.01
    """Gyroscope bias, constant over a trial, rad/s."""
    rgb_noise_std: float = 0.0
    """Gaussian pixel noise on RGB, in 0-255 levels (rounded, clipped); off by default."""
    depth_noise_std: float = 0.0
    """Gaussian noise on depth, m; off by default (the paper's depth maps are synthetic)."""

    def __post_init__(self) -> None:
        for key, value in asdict(self).items():
            if not (
                isinstance(value, (int, float))
                and not isinstance(value, bool)
                and np.isfinite(value)
                and value >= 0
            ):
                raise ValueError(f"{key}: expected a finite non-negative number, got {value!r}")

    def imu_std(self, segments: int) -> tuple[np.ndarray, np.ndarray]:
        """(bias std [30], white-noise std [30]) in the IMU column order."""
        bias = np.array([self.accel_bias_std] * 3 + [self.gyro_bias_std] * 3)
        noise = np.array([self.accel_noise_std] * 3 + [self.gyro_noise_std] * 3)
        return np.tile(bias, segments), np.tile(noise, segments)

    @classmethod
    def none(cls) -> NoiseConfig:
        """No noise and no bias anywhere."""
        return cls(0.0, 0.0, 0.0, 0.0, 0.0, 0.0)

    def to_dict(self) -> dict[str, Any]:
        """A JSON-serialisable dict of every field."""
        return asdict(self)


@dataclass
class Trial:
    """One recorded trial, in dataset layout. Images are None when rendering is off."""

    state: np.ndarray
    """[T, 7] float64: tip x, y, z (m), qx, qy, qz, qw (unit, qw >= 0), world frame."""
    action: np.ndarray
    """[T, 40] float64: commanded pressures, bar."""
    imu: np.ndarray
    """[T, 30] float32: per link accelerometer x, y, z (m/s^2), gyroscope x, y, z (rad/s), noisy."""
    rgb: np.ndarray | None
    """[T, H, W, 3] uint8."""
    depth: np.ndarray | None
    """[T, H, W] float32, m."""
    imu_bias: np.ndarray
    """[30]: the bias added throughout this trial."""
    final_joint_speed: float
    """max |qvel| at the last recorded frame (rad/s or m/s)."""
    final_tip_speed: float
    """Linear speed of the tip at the last recorded frame, m/s."""

    def to_record(self) -> SequenceRecord:
        """The trial as a dataset :class:`~filterkit.data.SequenceRecord` (obs ``imu``, and ``rgb``, ``depth`` when rendered)."""
        obs = {"imu": self.imu}
        if self.rgb is not None:
            obs["rgb"] = self.rgb
            obs["depth"] = self.depth
        return SequenceRecord(state=self.state, action=self.action, obs=obs)


def quaternion_xyzw(rotation: np.ndarray) -> np.ndarray:
    """Unit quaternion [x, y, z, w] with w >= 0 of a rotation matrix (9 values, row major)."""
    wxyz = np.empty(4)
    mujoco.mju_mat2Quat(wxyz, np.asarray(rotation, dtype=np.float64).reshape(9))
    wxyz /= np.linalg.norm(wxyz)
    if wxyz[0] < 0:  # q and -q are the same rotation; keep the half with w >= 0
        wxyz = -wxyz
    return np.array([wxyz[1], wxyz[2], wxyz[3], wxyz[0]])


class SoftArmSimulator:
    """The MuJoCo arm with its sensors; one instance runs trials one after the other.

    ``image_size`` is the side of the square RGB and depth images; ``render=False`` skips the
    camera (no OpenGL needed). ``background_blend`` in [0, 1] mixes the back wall's default
    picture with :func:`~filterkit.apps.softrobot.rendering.procedural_image` of ``background_seed``.
    """

    def __init__(
        self,
        config: ArmConfig = ArmConfig(),
        *,
        image_size: int = 64,
        render: bool = True,
        noise: NoiseConfig = NoiseConfig(),
        background_blend: float = 0.0,
        background_seed: int = 1,
    ) -> None:
        if (
            isinstance(image_size, bool)
            or not isinstance(image_size, (int, np.integer))
            or not 8 <= image_size <= 1024
        ):
            raise ValueError(f"image_size: expected an int in [8, 1024], got {image_size!r}")
        self.config = config
        self.noise = noise
        self.image_size = int(image_size)
        self.model = mujoco.MjModel.from_xml_string(
            build_mjcf(config, width=self.image_size, height=self.image_size)
        )
        self.data = mujoco.MjData(self.model)
        self._tip = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_SITE, TIP_SITE)
        self._sensor_slices = self._imu_layout()
        self.background_blend = check_blend(background_blend)
        self.background_seed = int(background_seed)
        set_wall_texture(self.model, self._wall(), WALL_TEXTURE)
        self.renderer = (
            ArmRenderer(self.model, self.image_size, self.image_size, CAMERA_NAME)
            if render
            else None
        )
        self.pressures = np.zeros(self.model.nu)
        """The pressures currently commanded (bar)."""

    # -- set-up -------------------------------------------------------------------------------

    def _imu_layout(self) -> np.ndarray:
        """Indices into sensordata giving, per link, accelerometer x, y, z then gyroscope x, y, z."""
        index = []
        for s in range(self.config.segments):
            for kind in ("acc", "gyro"):
                sensor = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_SENSOR, f"{kind}{s}")
                start = int(self.model.sensor_adr[sensor])
                index += range(start, start + 3)
        assert len(index) == len(IMU_AXES) * self.config.segments
        return np.array(index)

    def _wall(self) -> np.ndarray:
        texture = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_TEXTURE, WALL_TEXTURE)
        size = int(self.model.tex_width[texture])
        return blend_images(
            wall_image(size), procedural_image(self.background_seed, size), self.background_blend
        )

    def set_background(self, blend: float, seed: int | None = None) -> None:
        """Change the back wall's mix (and, optionally, the second picture's seed)."""
        self.background_blend = check_blend(blend)
        if seed is not None:
            self.background_seed = int(seed)
        set_wall_texture(self.model, self._wall(), WALL_TEXTURE)
        if self.renderer is not None:
            self.renderer.upload_textures()

    @property
    def frame_dt(self) -> float:
        """Seconds per recorded frame (1/30)."""
        return 1.0 / FRAME_RATE_HZ

    # -- physics ------------------------------------------------------------------------------

    def sample_pressures(self, rng: np.random.Generator) -> np.ndarray:
        """Desired pressures [40], independent and uniform over [0, max_pressure] bar."""
        return rng.uniform(0.0, self.config.max_pressure, self.model.nu)

    def _check_pressures(self, pressures: np.ndarray) -> np.ndarray:
        pressures = np.asarray(pressures, dtype=np.float64)
        if pressures.shape != (self.model.nu,) or not np.all(np.isfinite(pressures)):
            raise ValueError(
                f"pressures: expected {self.model.nu} finite values, got shape {list(pressures.shape)}"
            )
        if pressures.min() < 0 or pressures.max() > self.config.max_pressure:
            raise ValueError(f"pressures: expected values in [0, {self.config.max_pressure}] bar")
        return pressures

    def command(self, pressures: np.ndarray) -> None:
        """Command new desired pressures (the chambers follow with the configured time constant)."""
        self.pressures = self._check_pressures(pressures).copy()
        self.data.ctrl[:] = self.pressures

    def step_frame(self) -> None:
        """Advance one 1/30 s frame (``config.substeps`` physics steps), then update kinematics
        and sensors so that everything read afterwards belongs to the new instant."""
        for _ in range(self.config.substeps):
            mujoco.mj_step(self.model, self.data)
        mujoco.mj_forward(self.model, self.data)

    def joint_speed(self) -> float:
        """The largest joint speed |qvel| now (rad/s for hinges, m/s for slides)."""
        return float(np.abs(self.data.qvel).max())

    def is_at_rest(self, tolerance: float = REST_SPEED) -> bool:
        """Joint speeds below ``tolerance``, accelerations below ``REST_ACCELERATION`` and the
        chambers at their commanded pressures (needs kinematics current, as after a frame)."""
        pressure_error = np.abs(self.data.act - self.data.ctrl).max() if self.model.na else 0.0
        still = (
            self.joint_speed() < tolerance
            and float(np.abs(self.data.qacc).max()) < REST_ACCELERATION
        )
        return still and pressure_error < 1e-4

    def settle(
        self, max_seconds: float = MAX_SETTLE_SECONDS, tolerance: float = REST_SPEED
    ) -> float:
        """Step whole frames until at rest (or ``max_seconds``); returns the seconds simulated."""
        frames = 0
        limit = int(round(max_seconds * FRAME_RATE_HZ))
        while frames < limit and not self.is_at_rest(tolerance):
            self.step_frame()
            frames += 1
        return frames / FRAME_RATE_HZ

    def reset(self, pressures: np.ndarray | None = None) -> float:
        """Straight arm, chambers already at ``pressures`` (zeros if None), then settle there."""
        pressures = (
            np.zeros(self.model.nu) if pressures is None else self._check_pressures(pressures)
        )
        mujoco.mj_resetData(self.model, self.data)
        self.command(pressures)
        self.data.act[:] = self.pressures
        mujoco.mj_forward(self.model, self.data)
        return self.settle()

    # -- sensors ------------------------------------------------------------------------------

    def tip_pose(self) -> np.ndarray:
        """[x, y, z, qx, qy, qz, qw] of the hand tip in the world frame (qw >= 0)."""
        return np.concatenate(
            [self.data.site_xpos[self._tip], quaternion_xyzw(self.data.site_xmat[self._tip])]
        )

    def tip_speed(self) -> float:
        """Linear speed of the hand tip in the world frame now, m/s."""
        velocity = np.zeros(6)
        mujoco.mj_objectVelocity(
            self.model, self.data, mujoco.mjtObj.mjOBJ_SITE, self._tip, velocity, 0
        )
        return float(np.linalg.norm(velocity[3:]))

    def imu_clean(self) -> np.ndarray:
        """[30] noise-free IMU readings: specific force (m/s^2) and angular velocity (rad/s) in
        each IMU's frame; at rest the accelerometer reads +9.81 m/s^2 against gravity."""
        return self.data.sensordata[self._sensor_slices].copy()

    def render(self) -> tuple[np.ndarray, np.ndarray]:
        """(rgb [H, W, 3] uint8, depth [H, W] float32 m) of the current state, noise-free."""
        if self.renderer is None:
            raise RuntimeError("render: this simulator was created with render=False")
        return self.renderer.render(self.data)

    # -- trials -------------------------------------------------------------------------------

    def run_trial(
        self, rng: np.random.Generator, steps: int, desired: np.ndarray | None = None
    ) -> Trial:
        """Record one equilibrium-to-equilibrium trial of ``steps`` frames (see the module doc).

        ``desired`` pressures are drawn from ``rng`` when None. When they are given, the 40 numbers
        are still drawn (and discarded), so the rest of the random stream is the same either way.
        The simulator is left at rest under the new pressures.
        """
        if isinstance(steps, bool) or not isinstance(steps, (int, np.integer)) or steps < 2:
            raise ValueError(f"steps: expected an int >= 2, got {steps!r}")
        drawn = self.sample_pressures(rng)
        desired = drawn if desired is None else self._check_pressures(desired)
        bias_std, noise_std = self.noise.imu_std(self.config.segments)
        bias = rng.standard_normal(bias_std.shape) * bias_std
        white = rng.standard_normal((steps, bias.size)) * noise_std
        size = self.image_size
        render = self.renderer is not None
        state = np.empty((steps, 7))
        action = np.empty((steps, self.model.nu))
        imu = np.empty((steps, bias.size))
        rgb = np.empty((steps, size, size, 3), np.uint8) if render else None
        depth = np.empty((steps, size, size), np.float32) if render else None
        previous = self.pressures.copy()
        for t in range(steps):
            if t == 1:
                self.command(desired)
            if t >= 1:
                self.step_frame()
            state[t] = self.tip_pose()
            action[t] = previous if t == 0 else desired
            imu[t] = self.imu_clean()
            if render:
                rgb[t], depth[t] = self.renderer.render(self.data)
        final_joint_speed, final_tip_speed = self.joint_speed(), self.tip_speed()
        imu += bias + white
        if render:
            if self.noise.rgb_noise_std > 0:
                noisy = rgb + rng.standard_normal(rgb.shape) * self.noise.rgb_noise_std
                rgb = np.clip(np.round(noisy), 0, 255).astype(np.uint8)
            if self.noise.depth_noise_std > 0:
                depth = (
                    depth + rng.standard_normal(depth.shape) * self.noise.depth_noise_std
                ).astype(np.float32)
        self.settle()
        return Trial(
            state=state,
            action=action,
            imu=imu.astype(np.float32),
            rgb=rgb,
            depth=depth,
            imu_bias=bias,
            final_joint_speed=final_joint_speed,
            final_tip_speed=final_tip_speed,
        )

    # -- resources ----------------------------------------------------------------------------

    def close(self) -> None:
        """Close the renderer, if any; safe to call twice."""
        if self.renderer is not None:
            self.renderer.close()
            self.renderer = None

    def __enter__(self) -> SoftArmSimulator:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
