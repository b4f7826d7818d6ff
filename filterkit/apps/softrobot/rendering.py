"""Offscreen rendering of the arm: OpenGL backend choice, RGB + depth frames, the back wall's image.

MuJoCo fixes its OpenGL backend when it is first imported, from the environment variable
``MUJOCO_GL`` (``egl``: headless EGL, GPU or Mesa's CPU renderer; ``osmesa``: Mesa's software
renderer; ``glfw``: needs a display). :func:`select_gl_backend` runs before anything in
:mod:`filterkit.apps.softrobot` imports mujoco:

* ``MUJOCO_GL`` already set: it is used as it is (``source='environment'``);
* otherwise ``egl`` then ``osmesa`` are tried, each in a short-lived subprocess that creates a
  context and renders one frame (about half a second); the first that works is written to
  ``os.environ['MUJOCO_GL']`` (so that worker processes inherit it without probing again);
* none works: ``MUJOCO_GL=disable``, so that physics still runs, and any attempt to render raises
  :class:`RenderBackendError` naming the variable and the Debian packages to install.

:func:`gl_backend_info` reports what was chosen and why. This module imports mujoco only inside
functions, so importing it does not fix the backend.
"""

from __future__ import annotations

import atexit
import os
import subprocess
import sys
import weakref
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # pragma: no cover
    import mujoco

CANDIDATE_BACKENDS = ("egl", "osmesa")
INSTALL_HINT = (
    "install an offscreen OpenGL library and select it before mujoco is imported: "
    "EGL (Mesa, CPU or GPU): `apt-get install -y libegl1 libegl-mesa0 libgl1 libgl1-mesa-dri` and MUJOCO_GL=egl; "
    "or OSMesa (software): `apt-get install -y libosmesa6` and MUJOCO_GL=osmesa"
)

# Creates a context and renders one frame of a trivial scene; exit status 0 means the backend works.
_PROBE = """
import mujoco
model = mujoco.MjModel.from_xml_string(
    '<mujoco><visual><global offwidth="8" offheight="8"/></visual>'
    '<worldbody><geom type="sphere" size="1"/></worldbody></mujoco>')
data = mujoco.MjData(model)
mujoco.mj_forward(model, data)
context = mujoco.GLContext(8, 8)
context.make_current()
render = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_100)
mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, render)
scene = mujoco.MjvScene(model, maxgeom=10)
camera = mujoco.MjvCamera()
mujoco.mjv_updateScene(model, data, mujoco.MjvOption(), None, camera, mujoco.mjtCatBit.mjCAT_ALL, scene)
mujoco.mjr_render(mujoco.MjrRect(0, 0, 8, 8), scene, render)
render.free()
context.free()
"""


class RenderBackendError(RuntimeError):
    """No working offscreen OpenGL backend for MuJoCo (see :data:`INSTALL_HINT`)."""


@dataclass(frozen=True)
class GLBackendInfo:
    """What :func:`select_gl_backend` chose: ``backend`` (a MUJOCO_GL value or None), why, and tries."""

    backend: str | None
    source: str
    """'environment' (MUJOCO_GL was set), 'probe' (found by trying), 'already-imported' (mujoco
    was imported first, with its default) or 'none' (nothing worked)."""
    tried: tuple[tuple[str, str], ...] = ()
    """(backend, outcome) for every probed backend."""

    @property
    def available(self) -> bool:
        """Whether a usable backend was chosen (not None and not a 'disabled' value)."""
        return self.backend not in (None, "", "disable", "disabled", "off", "false", "0")

    def describe(self) -> str:
        """A one-paragraph account of the choice, with what to install or set when nothing works."""
        tries = "; ".join(f"{name}: {outcome}" for name, outcome in self.tried)
        if self.available:
            text = f"MuJoCo OpenGL backend: MUJOCO_GL={self.backend} ({self.source})"
        elif self.source == "environment":
            text = (
                f"MuJoCo rendering is off: MUJOCO_GL={self.backend!r} in the environment; unset it to let "
                f"filterkit.apps.softrobot probe, or set it to egl or osmesa. If neither works: {INSTALL_HINT}"
            )
        elif self.source == "already-imported":
            text = (
                "no MuJoCo OpenGL backend: mujoco was imported before filterkit.apps.softrobot with MUJOCO_GL "
                "unset, so it took GLFW, which needs a display; import filterkit.apps.softrobot first or set "
                "MUJOCO_GL=egl (or osmesa) before importing mujoco"
            )
        else:
            text = f"no MuJoCo OpenGL backend ({self.source}); {INSTALL_HINT}"
        return text + (f" [probed: {tries}]" if tries else "")


_INFO: GLBackendInfo | None = None


def _probe(backend: str, timeout: float = 60.0) -> str:
    """'ok' if ``backend`` renders in a fresh interpreter, else a one-line reason."""
    env = dict(os.environ, MUJOCO_GL=backend)
    env.pop("PYOPENGL_PLATFORM", None)
    try:
        result = subprocess.run(
            [sys.executable, "-c", _PROBE],
            check=False,
            env=env,
            capture_output=True,
            text=True,
            timeout=timeout,
        )
    except subprocess.TimeoutExpired:
        return f"timed out after {timeout:.0f} s"
    except OSError as error:  # pragma: no cover - no interpreter to run
        return f"could not start a probe: {error}"
    if result.returncode == 0:
        return "ok"
    lines = [line.strip() for line in (result.stderr or result.stdout).splitlines() if line.strip()]
    return lines[-1][:200] if lines else f"exit status {result.returncode}"


def select_gl_backend() -> GLBackendInfo:
    """Choose MuJoCo's OpenGL backend once per process (see the module docstring) and return it."""
    global _INFO
    if _INFO is not None:
        return _INFO
    chosen = os.environ.get("MUJOCO_GL", "").strip().lower()
    if chosen:
        _INFO = GLBackendInfo(chosen, "environment")
    elif "mujoco" in sys.modules:
        # Too late to choose: mujoco already took its default, GLFW, which needs a display.
        display = (
            os.environ.get("DISPLAY")
            or os.environ.get("WAYLAND_DISPLAY")
            or sys.platform == "darwin"
        )
        _INFO = GLBackendInfo("glfw" if display else None, "already-imported")
    else:
        tried = []
        for backend in CANDIDATE_BACKENDS:
            outcome = _probe(backend)
            tried.append((backend, outcome))
            if outcome == "ok":
                os.environ["MUJOCO_GL"] = backend
                _INFO = GLBackendInfo(backend, "probe", tuple(tried))
                break
        else:
            os.environ["MUJOCO_GL"] = "disable"
            _INFO = GLBackendInfo(None, "none", tuple(tried))
    return _INFO


def gl_backend_info() -> GLBackendInfo:
    """The backend in use (chosen on first call if :mod:`filterkit.apps.softrobot` has not done so)."""
    return select_gl_backend()


def rendering_available() -> bool:
    """True when a backend was found (it may still fail for other reasons when a context is made)."""
    return gl_backend_info().available


def _require_backend() -> None:
    info = gl_backend_info()
    if not info.available:
        raise RenderBackendError(info.describe())


# ----------------------------------------------------------------------------- background images


def wall_image(size: int = 256) -> np.ndarray:
    """The default back-wall picture [size, size, 3] uint8: light panels, grid lines and a shade."""
    u = np.linspace(0.0, 1.0, size, endpoint=False)
    yy, xx = np.meshgrid(u, u, indexing="ij")
    base = 0.78 - 0.12 * yy[..., None] + np.array([0.0, 0.01, 0.03])
    panels = ((np.floor(xx * 4) + np.floor(yy * 4)) % 2)[..., None] * np.array([0.05, 0.04, 0.02])
    grid = ((np.abs((xx * 8) % 1.0 - 0.5) > 0.47) | (np.abs((yy * 8) % 1.0 - 0.5) > 0.47))[
        ..., None
    ]
    image = base + panels - 0.25 * grid
    return (np.clip(image, 0.0, 1.0) * 255).round().astype(np.uint8)


def procedural_image(seed: int, size: int = 256) -> np.ndarray:
    """A seeded random picture [size, size, 3] uint8 (coloured blobs over stripes), for drift tests."""
    rng = np.random.default_rng(np.random.SeedSequence([0x5EED, int(seed)]))
    u = np.linspace(0.0, 1.0, size, endpoint=False)
    yy, xx = np.meshgrid(u, u, indexing="ij")
    angle = rng.uniform(0, np.pi)
    frequency = rng.uniform(3, 9)
    stripes = 0.5 + 0.5 * np.sin(2 * np.pi * frequency * (np.cos(angle) * xx + np.sin(angle) * yy))
    image = rng.uniform(0.2, 0.8, 3) * (0.6 + 0.4 * stripes[..., None])
    for _ in range(int(rng.integers(6, 12))):
        centre = rng.uniform(0, 1, 2)
        radius = rng.uniform(0.05, 0.25)
        weight = np.exp(-((xx - centre[0]) ** 2 + (yy - centre[1]) ** 2) / (2 * radius**2))[
            ..., None
        ]
        image = (1 - weight) * image + weight * rng.uniform(0, 1, 3)
    return (np.clip(image, 0.0, 1.0) * 255).round().astype(np.uint8)


def blend_images(base: np.ndarray, other: np.ndarray, blend: float) -> np.ndarray:
    """``(1 - blend) * base + blend * other``, rounded to uint8; ``blend`` in [0, 1]."""
    blend = check_blend(blend)
    mixed = (1.0 - blend) * base.astype(np.float64) + blend * other.astype(np.float64)
    return np.clip(mixed.round(), 0, 255).astype(np.uint8)


def check_blend(blend: object) -> float:
    """``blend`` as a float if it is a number in [0, 1], else ValueError."""
    if isinstance(blend, bool) or not isinstance(blend, (int, float, np.floating, np.integer)):
        raise ValueError(f"background_blend: expected a number in [0, 1], got {blend!r}")
    value = float(blend)
    if not 0.0 <= value <= 1.0:
        raise ValueError(f"background_blend: expected a number in [0, 1], got {blend!r}")
    return value


def set_wall_texture(model: mujoco.MjModel, image: np.ndarray, name: str = "wall") -> None:
    """Write ``image`` [h, w, 3] uint8 (the texture's own size) into the model's texture ``name``."""
    import mujoco

    texture = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_TEXTURE, name)
    if texture < 0:
        raise ValueError(f"name: the model has no texture {name!r}")
    height, width, channels = (
        int(model.tex_height[texture]),
        int(model.tex_width[texture]),
        int(model.tex_nchannel[texture]),
    )
    image = np.asarray(image)
    if image.shape != (height, width, 3) or image.dtype != np.uint8 or channels != 3:
        raise ValueError(
            f"image: expected uint8 [{height}, {width}, 3], got {image.dtype} {list(image.shape)}"
        )
    start = int(model.tex_adr[texture])
    model.tex_data[start : start + height * width * 3] = image.reshape(-1)


# ----------------------------------------------------------------------------- the renderer

_OPEN: weakref.WeakSet[ArmRenderer] = weakref.WeakSet()
_EXIT_HOOKED = False


def _close_all() -> None:
    for renderer in list(_OPEN):
        renderer.close()


def _hook_exit() -> None:
    # Renderers still open at exit are closed by this hook. mujoco's EGL module registers its own
    # hook (terminating the EGL display) when it makes its first context; exit hooks run last in,
    # first out, so registering ours after that context exists runs it first, while freeing still
    # works (freed after the display is gone, contexts raise noisy errors at shutdown).
    global _EXIT_HOOKED
    if not _EXIT_HOOKED:
        atexit.register(_close_all)
        _EXIT_HOOKED = True


class ArmRenderer:
    """RGB [H, W, 3] uint8 and depth [H, W] float32 (metres along the view axis) from one camera.

    One rasterisation gives both images. Depth is the distance from the camera plane, between the
    model's near and far clipping planes (``vis.map.znear`` / ``zfar`` times ``stat.extent``).
    Use as a context manager or call :meth:`close`; :meth:`upload_textures` pushes changed texture
    data (e.g. a new background) to the GL context.
    """

    def __init__(
        self, model: mujoco.MjModel, width: int, height: int, camera: str = "front"
    ) -> None:
        _require_backend()
        import mujoco

        self._model = model
        self.width, self.height = int(width), int(height)
        if self.width > model.vis.global_.offwidth or self.height > model.vis.global_.offheight:
            raise ValueError(
                f"width, height: {self.width}x{self.height} exceeds the model's offscreen buffer "
                f"{model.vis.global_.offwidth}x{model.vis.global_.offheight}"
            )
        self._camera = mujoco.MjvCamera()
        self._camera.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._camera.fixedcamid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
        if self._camera.fixedcamid < 0:
            raise ValueError(f"camera: the model has no camera {camera!r}")
        self._gl = None
        self._context = None
        try:
            if getattr(mujoco, "GLContext", None) is None:
                raise RenderBackendError(
                    f"mujoco has no GL context class (MUJOCO_GL={os.environ.get('MUJOCO_GL')!r}); {INSTALL_HINT}"
                )
            self._gl = mujoco.GLContext(self.width, self.height)
            self._gl.make_current()
            self._context = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_100)
        except RenderBackendError:
            self.close()
            raise
        except Exception as error:
            self.close()
            raise RenderBackendError(
                f"could not create an offscreen OpenGL context with MUJOCO_GL={os.environ.get('MUJOCO_GL')!r}: "
                f"{type(error).__name__}: {error}; {INSTALL_HINT}"
            ) from error
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._context)
        self._context.readDepthMap = mujoco.mjtDepthMap.mjDEPTH_ZEROFAR
        self._scene = mujoco.MjvScene(
            model, maxgeom=max(100, 2 * model.ngeom + 2 * model.ntendon + 50)
        )
        self._option = mujoco.MjvOption()
        self._rect = mujoco.MjrRect(0, 0, self.width, self.height)
        self._rgb = np.empty((self.height, self.width, 3), np.uint8)
        self._zbuffer = np.empty((self.height, self.width), np.float32)
        self.near = float(model.vis.map.znear * model.stat.extent)
        self.far = float(model.vis.map.zfar * model.stat.extent)
        _OPEN.add(self)
        _hook_exit()

    def upload_textures(self) -> None:
        """Send the model's textures to the GL context again (after a texture changed, e.g. the wall)."""
        import mujoco

        self._check_open()
        self._gl.make_current()
        for texture in range(self._model.ntex):
            mujoco.mjr_uploadTexture(self._model, self._context, texture)

    def render(self, data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray]:
        """(rgb [H, W, 3] uint8, depth [H, W] float32 m) of the state in ``data`` (kinematics current)."""
        import mujoco

        self._check_open()
        self._gl.make_current()
        mujoco.mjv_updateScene(
            self._model,
            data,
            self._option,
            None,
            self._camera,
            mujoco.mjtCatBit.mjCAT_ALL,
            self._scene,
        )
        mujoco.mjr_render(self._rect, self._scene, self._context)
        mujoco.mjr_readPixels(self._rgb, self._zbuffer, self._rect, self._context)
        # Reversed-Z depth buffer (1 at the near plane, 0 at the far plane) of a perspective
        # projection: z_buffer = near (far - z) / (z (far - near)), solved for the distance z.
        z = self._zbuffer.astype(np.float64)
        depth = self.near * self.far / (self.near + z * (self.far - self.near))
        # OpenGL reads rows bottom-up; images are stored top row first.
        return np.flipud(self._rgb).copy(), np.flipud(depth).astype(np.float32)

    def _check_open(self) -> None:
        if self._context is None:
            raise RuntimeError("the renderer is closed")

    def close(self) -> None:
        """Free the GL context and buffers; safe to call twice."""
        if self._context is not None:
            self._context.free()
            self._context = None
        if self._gl is not None:
            self._gl.free()
            self._gl = None
        _OPEN.discard(self)

    def __enter__(self) -> ArmRenderer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:  # pragma: no cover - depends on garbage collection
        try:
            self.close()
        except Exception:
            pass
