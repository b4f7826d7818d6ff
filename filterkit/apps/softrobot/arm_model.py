"""The MJCF description of the simulated five-segment soft arm, generated from :class:`ArmConfig`.

The arm hangs from a fixed base. Each of its ``segments`` links is a light rigid body -- a central
strut ending in a plate -- joined to the plate above it by a ball joint (bending and twist, with
a rotational spring and damper) and a slide joint along the strut (axial compression, stiff
spring). Eight actuated tendons span each joint, from the plate above to the link's own plate:
four run straight down at 0, 90, 180 and 270 degrees around the plate rim; four run diagonally
from 45, 135, 225 and 315 degrees, alternately a twist step forward and back, so that they can
also twist the link. A tendon only pulls: its force is ``force_per_bar * p`` along the tendon,
where ``p`` is the actual chamber pressure, a first-order lag of the commanded pressure
(MuJoCo's ``filterexact`` actuator dynamics, time constant ``pressure_time_constant``). The
equilibrium posture under constant pressures balances the tendon forces against the joint springs
and gravity.

Sensors: an IMU (accelerometer and gyroscope, in the frame of a site at the centre of each plate)
per link, a fixed camera in front of the arm looking at it, and the site ``tip`` at the hand whose
world pose is the ground-truth state. Contacts are disabled: the arm hangs in free space in front
of a textured back wall, whose texture :mod:`filterkit.apps.softrobot.rendering` fills in.

Nothing here imports mujoco: :class:`~filterkit.apps.softrobot.simulator.SoftArmSimulator` compiles the
text, after :mod:`filterkit.apps.softrobot` has chosen the OpenGL backend.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any

SEGMENTS = 5
TENDONS_PER_SEGMENT = 8
FRAME_RATE_HZ = 30.0

STATE_NAMES = ("x", "y", "z", "qx", "qy", "qz", "qw")
STATE_UNITS = ("m", "m", "m", "1", "1", "1", "1")
IMU_AXES = ("ax", "ay", "az", "gx", "gy", "gz")
IMU_AXIS_UNITS = ("m/s^2", "m/s^2", "m/s^2", "rad/s", "rad/s", "rad/s")
CAMERA_NAME = "front"
TIP_SITE = "tip"
WALL_TEXTURE = "wall"

_SEGMENT_COLOURS = (
    (0.90, 0.45, 0.15),
    (0.95, 0.75, 0.20),
    (0.30, 0.70, 0.35),
    (0.20, 0.55, 0.85),
    (0.60, 0.35, 0.80),
)


def action_names(segments: int = SEGMENTS) -> tuple[str, ...]:
    """``p{segment}_{tendon}``: commanded pressure of tendon ``tendon`` (0-7) of link ``segment``."""
    return tuple(f"p{s}_{j}" for s in range(segments) for j in range(TENDONS_PER_SEGMENT))


def imu_names(segments: int = SEGMENTS) -> tuple[str, ...]:
    """``imu{segment}_{axis}``, six per link: accelerometer x, y, z, then gyroscope x, y, z."""
    return tuple(f"imu{s}_{axis}" for s in range(segments) for axis in IMU_AXES)


def imu_units(segments: int = SEGMENTS) -> tuple[str, ...]:
    """Units of the IMU columns, six per link: m/s^2 (accelerometer x, y, z), then rad/s (gyroscope)."""
    return IMU_AXIS_UNITS * segments


@dataclass(frozen=True)
class CameraConfig:
    """The fixed camera in front of the arm (on the -y side, looking along +y at the arm's middle)."""

    distance: float = 1.0
    """Metres from the arm's vertical axis to the camera."""
    height: float = 0.58
    """Height of the camera (the arm hangs from ``ArmConfig.base_height`` down to about 0.2 m)."""
    fovy: float = 42.0
    """Vertical field of view, degrees."""
    near: float = 0.05
    """Near clipping plane, metres (depth values are at least this)."""
    far: float = 4.0
    """Far clipping plane, metres (the back wall is well inside it)."""


@dataclass(frozen=True)
class ArmConfig:
    """Dimensions and physical constants of the simulated arm (SI units, pressure in bar)."""

    segments: int = SEGMENTS
    segment_length: float = 0.12
    """Joint-to-plate distance of each link, m (the arm is about 0.65 m long with the hand)."""
    plate_radius: float = 0.06
    """Radius at which the tendons attach, m (their moment arm about the joint)."""
    plate_mass: float = 0.08
    strut_mass: float = 0.02
    bend_stiffness: float = 2.0
    """Ball-joint spring, N m / rad."""
    bend_damping: float = 0.5
    """Ball-joint damper, N m s / rad."""
    axial_stiffness: float = 4000.0
    """Slide-joint spring, N / m."""
    axial_damping: float = 60.0
    """Slide-joint damper, N s / m."""
    twist_step_deg: float = 30.0
    """Angular offset, degrees, between the upper and lower attachment of a diagonal tendon."""
    force_per_bar: float = 4.0
    """Tendon pull per bar of chamber pressure, N / bar (a cylinder of about 0.4 cm^2)."""
    max_pressure: float = 3.0
    """Upper end of the command range, bar (the lower end is 0)."""
    pressure_time_constant: float = 0.15
    """Commanded -> actual pressure lag, s."""
    base_height: float = 0.9
    """Height of the base plate the arm hangs from, m."""
    substeps: int = 20
    """Physics steps per 1/30 s frame (timestep = 1 / (30 * substeps) s)."""
    camera: CameraConfig = field(default_factory=CameraConfig)

    @property
    def timestep(self) -> float:
        """The physics time step in seconds: one frame (1/30 s) over ``substeps``."""
        return 1.0 / (FRAME_RATE_HZ * self.substeps)

    @property
    def action_dim(self) -> int:
        """Da: pressure-driven tendons, eight per segment."""
        return self.segments * TENDONS_PER_SEGMENT

    def to_dict(self) -> dict[str, Any]:
        """A JSON-serialisable dict of every field."""
        return asdict(self)


def _f(value: float) -> str:
    return f"{0.0 if abs(value) < 1e-12 else value:.6g}"  # no 6e-18 for a zero cosine


def _vec(*values: float) -> str:
    return " ".join(_f(v) for v in values)


def _rim(radius: float, degrees: float, z: float) -> str:
    angle = math.radians(degrees)
    return _vec(radius * math.cos(angle), radius * math.sin(angle), z)


def tendon_angles(config: ArmConfig) -> list[tuple[float, float]]:
    """(upper, lower) attachment angles in degrees of the eight tendons of a link, in actuator order."""
    angles = [(a, a) for a in (0.0, 90.0, 180.0, 270.0)]
    for k, a in enumerate((45.0, 135.0, 225.0, 315.0)):
        sign = 1.0 if k % 2 == 0 else -1.0
        angles.append((a, a + sign * config.twist_step_deg))
    return angles


def build_mjcf(config: ArmConfig = ArmConfig(), *, width: int = 64, height: int = 64) -> str:
    """The MJCF text of the arm; ``width`` x ``height`` sizes the offscreen framebuffer (pixels)."""
    c = config
    cam = c.camera
    length, radius = c.segment_length, c.plate_radius
    plate_half = 0.009
    arm_length = c.segments * length
    # extent = 1 makes znear / zfar (relative to the extent) the clipping distances in metres.
    lines = [
        '<mujoco model="filterkit_soft_arm">',
        f'  <option timestep="{_f(c.timestep)}" integrator="implicitfast" gravity="0 0 -9.81">',
        '    <flag contact="disable"/>',
        "  </option>",
        f'  <statistic extent="1" center="{_vec(0, 0, c.base_height - arm_length / 2)}"/>',
        "  <visual>",
        f'    <global offwidth="{int(width)}" offheight="{int(height)}" fovy="{_f(cam.fovy)}"/>',
        f'    <map znear="{_f(cam.near)}" zfar="{_f(cam.far)}"/>',
        # Coarse tessellation: fine enough for these sizes, four times faster on a CPU renderer.
        '    <quality shadowsize="0" offsamples="0" numslices="16" numstacks="8" numquads="4"/>',
        '    <headlight ambient="0.35 0.35 0.35" diffuse="0.45 0.45 0.45" specular="0.05 0.05 0.05"/>',
        "  </visual>",
        "  <asset>",
        f'    <texture name="{WALL_TEXTURE}" type="2d" builtin="flat" rgb1="0.8 0.8 0.8" width="256" height="256"/>',
        f'    <material name="wall" texture="{WALL_TEXTURE}" texrepeat="1 1" texuniform="false" specular="0" shininess="0"/>',
        '    <material name="metal" rgba="0.35 0.35 0.38 1" specular="0.3"/>',
        '    <material name="hand" rgba="0.85 0.1 0.15 1"/>',
        "  </asset>",
        "  <default>",
        '    <geom contype="0" conaffinity="0"/>',
        # Sites are in group 4, which the camera does not draw (drawing 90 small spheres is slow).
        '    <site group="4" size="0.004" rgba="0.1 0.1 0.1 1"/>',
        '    <tendon width="0.005" rgba="0.2 0.2 0.22 1"/>',
        "  </default>",
        "  <worldbody>",
        f'    <light name="key" pos="{_vec(0.6, -1.2, 1.8)}" dir="{_vec(-0.4, 0.8, -1.0)}" directional="true" castshadow="false" diffuse="0.5 0.5 0.5"/>',
        f'    <camera name="{CAMERA_NAME}" pos="{_vec(0, -cam.distance, cam.height)}" xyaxes="1 0 0 0 0 1" fovy="{_f(cam.fovy)}"/>',
        # The back wall: a plane facing the camera, large enough to fill the whole view.
        f'    <geom name="wall" type="plane" pos="{_vec(0, 0.6, 0.5)}" zaxis="0 -1 0" size="2 2 0.1" material="wall"/>',
        f'    <body name="base" pos="{_vec(0, 0, c.base_height)}">',
        f'      <geom name="mount" type="cylinder" fromto="{_vec(0, 0, 0.02)} {_vec(0, 0, 0.6)}" size="0.015" material="metal"/>',
        f'      <geom name="base_plate" type="cylinder" pos="{_vec(0, 0, 0.012)}" size="{_vec(radius * 1.25, 0.012)}" material="metal"/>',
    ]
    for j, (upper, _) in enumerate(tendon_angles(c)):
        lines.append(f'      <site name="u0_{j}" pos="{_rim(radius, upper, 0.0)}"/>')
    indent = "      "
    for s in range(c.segments):
        r, g, b = _SEGMENT_COLOURS[s % len(_SEGMENT_COLOURS)]
        pos = _vec(0, 0, 0) if s == 0 else _vec(0, 0, -length)
        lines += [
            f'{indent}<body name="seg{s}" pos="{pos}">',
            f'{indent}  <joint name="axial{s}" type="slide" axis="0 0 1" stiffness="{_f(c.axial_stiffness)}" damping="{_f(c.axial_damping)}" range="-0.05 0.05" limited="true" armature="0.001"/>',
            f'{indent}  <joint name="bend{s}" type="ball" stiffness="{_f(c.bend_stiffness)}" damping="{_f(c.bend_damping)}" armature="0.0002"/>',
            f'{indent}  <geom name="strut{s}" type="capsule" fromto="{_vec(0, 0, -0.01)} {_vec(0, 0, -length + plate_half)}" size="0.01" mass="{_f(c.strut_mass)}" rgba="0.25 0.25 0.25 1"/>',
            f'{indent}  <geom name="plate{s}" type="cylinder" pos="{_vec(0, 0, -length)}" size="{_vec(radius * 1.1, plate_half)}" mass="{_f(c.plate_mass)}" rgba="{_vec(r, g, b)} 1"/>',
            # A marker on the +x rim so that twist about the strut shows in the images.
            f'{indent}  <geom name="marker{s}" type="box" pos="{_vec(radius * 1.1, 0, -length)}" size="0.012 0.012 0.009" mass="0.001" rgba="0.1 0.1 0.1 1"/>',
            f'{indent}  <site name="imu{s}" pos="{_vec(0, 0, -length)}"/>',
        ]
        for j, (_, lower) in enumerate(tendon_angles(c)):
            lines.append(f'{indent}  <site name="l{s}_{j}" pos="{_rim(radius, lower, -length)}"/>')
        if s + 1 < c.segments:
            for j, (upper, _) in enumerate(tendon_angles(c)):
                lines.append(
                    f'{indent}  <site name="u{s + 1}_{j}" pos="{_rim(radius, upper, -length)}"/>'
                )
        else:
            lines += [
                f'{indent}  <geom name="palm" type="box" pos="{_vec(0, 0, -length - 0.03)}" size="0.035 0.012 0.024" mass="0.03" material="hand"/>',
                f'{indent}  <geom name="thumb" type="box" pos="{_vec(0.028, 0, -length - 0.062)}" size="0.007 0.01 0.012" mass="0.005" material="hand"/>',
                f'{indent}  <site name="{TIP_SITE}" pos="{_vec(0, 0, -length - 0.055)}" size="0.006" rgba="1 1 1 1"/>',
            ]
        indent += "  "
    for _ in range(c.segments):
        indent = indent[:-2]
        lines.append(f"{indent}</body>")
    lines += ["    </body>", "  </worldbody>", "  <tendon>"]
    for s in range(c.segments):
        for j in range(TENDONS_PER_SEGMENT):
            lines += [
                f'    <spatial name="t{s}_{j}">',
                f'      <site site="u{s}_{j}"/>',
                f'      <site site="l{s}_{j}"/>',
                "    </spatial>",
            ]
    lines += ["  </tendon>", "  <actuator>"]
    for s in range(c.segments):
        for j in range(TENDONS_PER_SEGMENT):
            lines.append(
                f'    <general name="p{s}_{j}" tendon="t{s}_{j}" dyntype="filterexact" '
                f'dynprm="{_f(c.pressure_time_constant)}" gaintype="fixed" gainprm="{_f(-c.force_per_bar)}" '
                f'biastype="none" ctrllimited="true" ctrlrange="0 {_f(c.max_pressure)}"/>'
            )
    lines += ["  </actuator>", "  <sensor>"]
    for s in range(c.segments):
        lines += [
            f'    <accelerometer name="acc{s}" site="imu{s}"/>',
            f'    <gyro name="gyro{s}" site="imu{s}"/>',
        ]
    lines += ["  </sensor>", "</mujoco>"]
    return "\n".join(lines) + "\n"
