"""Offscreen camera images for the robosuite backend: GL backend choice, contexts, rendering.

GL backend. MuJoCo and robosuite pick their OpenGL context class from ``MUJOCO_GL`` when they
are imported, and PyOpenGL fixes its platform (``PYOPENGL_PLATFORM``) at its first import, so the
choice must be made before robosuite is imported; it cannot change later in the process.
``configure_gl_backend`` (called when ``crest_train.envs.robosuite_env`` is imported, before any
robosuite import) respects a ``MUJOCO_GL`` the user set; otherwise it chooses ``egl`` when a GPU
render device exists (``/dev/nvidia<N>`` or ``/dev/dri/renderD*``), else ``osmesa`` (software
rendering, needs ``libOSMesa``: ``apt-get install libosmesa6``) when that library is installed,
else leaves the variable unset. Note that robosuite 1.4 itself (its ``MUJOCO_GPU_RENDERING``
macro) replaces any value other than ``osmesa`` / ``glx``, unset included, with ``egl``. On a
GPU-less box Mesa's EGL can render through its software device too, but contexts alive at exit
then print ``EGLError`` tracebacks (handled here, see ``_track``); OSMesa is the same llvmpipe
rasterizer without the device layer. Without cameras nothing GL is ever created.

Images. The GL context is created lazily per ``MjSim`` (robosuite replaces the sim on every hard
reset and on an XML rebuild, and frees the context with it), so robosuite itself runs with
``has_offscreen_renderer=False`` and its physics path is the state-only one. OpenGL reads pixels
bottom row first (robosuite 1.4's default ``IMAGE_CONVENTION = "opengl"`` keeps them that way, so
its images are upside down); ``render_rgb`` flips them to top row first, the usual image
convention (LeRobot's, robosuite's ``"opencv"``). Images are HWC ``uint8`` RGB. They depend on
the GL backend and driver: compare images only within one backend on one machine.

Renderer settings (``render_settings``): robosuite's look is MuJoCo's default scene, with
reflections (the mirror-like floor and table), shadows and the skybox on. Each can be switched
off per env; ``render_rgb`` writes them into the context's scene flags
(``MjvScene.flags[mjRND_REFLECTION / mjRND_SHADOW / mjRND_SKYBOX]``) before every render, so a
context shared across rebuilds or envs never carries another env's settings. On CPU software
rendering the reflections cost about half of a render (each reflective surface redraws the
scene mirrored); the images change, the physics does not.
"""

from __future__ import annotations

import atexit
import contextlib
import ctypes.util
import glob
import os
import sys
import weakref
from functools import cache

import numpy as np

IMAGE_KEY_PREFIX = "observation.images."
"""LeRobot's image feature prefix: ``observation.images.<camera>``."""

CAMERA_ALIASES = {"agentview": "agentview", "wrist": "robot0_eye_in_hand"}
"""Our camera names -> robosuite camera names; any other name is a robosuite camera name."""

RENDER_DEFAULTS: dict[str, bool] = {"reflections": True, "shadows": True, "skybox": True}
"""Renderer settings and robosuite's look (MuJoCo's default scene flags): all on."""

_RENDER_FLAGS = {
    "reflections": "mjRND_REFLECTION",
    "shadows": "mjRND_SHADOW",
    "skybox": "mjRND_SKYBOX",
}
"""Setting -> ``mujoco.mjtRndFlag`` member it switches."""

_MIN_CONTEXT_SIZE = (480, 640)
"""robosuite's default offscreen buffer (H, W)."""

_live_contexts: weakref.WeakSet = weakref.WeakSet()
_exit_hook_registered = False


def image_key(camera: str) -> str:
    """The observation key of ``camera``: ``observation.images.<camera>``."""
    return IMAGE_KEY_PREFIX + camera


def robosuite_camera(camera: str) -> str:
    """The robosuite camera name of ``camera`` (``wrist`` -> ``robot0_eye_in_hand``)."""
    return CAMERA_ALIASES.get(camera, camera)


def image_size(size: int | tuple[int, int]) -> tuple[int, int]:
    """Normalize a camera size: an int is square, a pair is (height, width), in pixels."""
    hw = (size, size) if isinstance(size, int | np.integer) else tuple(size)
    if len(hw) != 2 or not all(int(v) == v and v > 0 for v in hw):
        raise ValueError(f"camera_size must be a positive int or (height, width), got {size!r}")
    return int(hw[0]), int(hw[1])


def render_settings(render: dict | None) -> dict[str, bool]:
    """Complete, checked renderer settings: ``render`` over :data:`RENDER_DEFAULTS`.

    Args:
        render: ``{"reflections", "shadows", "skybox"}`` -> bool, any subset; None or a missing
            key keeps robosuite's look (on).

    Returns:
        all three keys, bools, in :data:`RENDER_DEFAULTS` order.

    Raises:
        ValueError: an unknown key (named, with the known ones) or a value that is not a bool.
    """
    render = dict(render or {})
    unknown = [k for k in render if k not in RENDER_DEFAULTS]
    if unknown:
        raise ValueError(
            f"unknown render setting(s) {unknown}; known: {', '.join(RENDER_DEFAULTS)}"
        )
    out = dict(RENDER_DEFAULTS)
    for key, value in render.items():
        if not isinstance(value, bool | np.bool_):
            raise ValueError(f"render setting {key!r} must be a bool, got {value!r}")
        out[key] = bool(value)
    return out


def _has_gpu_device() -> bool:
    return bool(glob.glob("/dev/nvidia[0-9]*") or glob.glob("/dev/dri/renderD*"))


def _has_osmesa() -> bool:
    return ctypes.util.find_library("OSMesa") is not None


def configure_gl_backend() -> str | None:
    """Set ``MUJOCO_GL`` when the user has not, before robosuite or PyOpenGL is imported.

    Rules (see the module docstring): a set ``MUJOCO_GL`` is kept; with ``PYOPENGL_PLATFORM``
    set to ``egl`` / ``osmesa`` that one is used; otherwise ``egl`` with a GPU render device,
    else ``osmesa`` when libOSMesa is installed, else nothing. Nothing is changed once robosuite
    or PyOpenGL has been imported (their choice is final).

    Returns:
        the ``MUJOCO_GL`` in effect, or ``None`` when unset.
    """
    current = os.environ.get("MUJOCO_GL")
    if current:
        return current
    if "robosuite.utils.binding_utils" in sys.modules or "OpenGL" in sys.modules:
        return None
    platform = os.environ.get("PYOPENGL_PLATFORM", "").lower()
    if platform in ("egl", "osmesa"):
        backend = platform
    elif _has_gpu_device():
        backend = "egl"
    elif _has_osmesa():
        backend = "osmesa"
    else:
        return None
    os.environ["MUJOCO_GL"] = backend
    os.environ.setdefault("PYOPENGL_PLATFORM", backend)
    return backend


def _describe(err: BaseException) -> str:
    try:
        text = str(err).strip().splitlines()[0] if str(err).strip() else ""
    except Exception:  # PyOpenGL's EGLError can fail to format itself
        text = ""
    return f"{type(err).__name__}: {text}" if text else type(err).__name__


def _gl_failure(err: BaseException) -> str:
    backend = os.environ.get("MUJOCO_GL") or "unset"
    return (
        f"offscreen rendering failed with MUJOCO_GL={backend} ({_describe(err)}); set "
        "MUJOCO_GL=egl (GPU) or MUJOCO_GL=osmesa (apt-get install libosmesa6) before starting "
        "Python, or use no cameras"
    )


@cache
def offscreen_gl_error() -> str | None:
    """Why no offscreen GL context can be made in this process, or ``None`` when one can.

    Creates and frees one small context of the class robosuite selected (imports robosuite).
    """
    configure_gl_backend()
    try:
        from robosuite.utils.binding_utils import GLContext

        context = GLContext(max_width=64, max_height=64, device_id=-1)
        context.make_current()
        context.free()
    except Exception as err:  # ImportError, GLError, EGLError, RuntimeError, ...
        return _gl_failure(err)
    return None


def require_offscreen_gl() -> None:
    """Raise ``RuntimeError`` (one line naming ``MUJOCO_GL``) when offscreen GL is unavailable."""
    error = offscreen_gl_error()
    if error is not None:
        raise RuntimeError(error)


@cache
def _context_class() -> type:
    """The offscreen render context of robosuite, made safe with several contexts per process.

    robosuite frees a context (on every hard reset, rebuild and close) with whatever GL context
    is current: ``MjrContext.free`` then deletes *that* context's textures and framebuffer (GL
    object ids are per context and coincide), and the other env then reads back stale pixels in
    well under a millisecond. Here the context is made current before it is freed.
    """
    from robosuite.utils.binding_utils import MjRenderContextOffscreen

    class OffscreenContext(MjRenderContextOffscreen):
        def __del__(self):
            with contextlib.suppress(Exception):
                self.gl_ctx.make_current()
            super().__del__()

    return OffscreenContext


def _offscreen_context(sim, height: int, width: int):
    """The sim's robosuite offscreen render context, created on first use (per ``MjSim``)."""
    context = sim._render_context_offscreen
    if context is not None:
        return context
    vis = sim.model.vis.global_
    vis.offwidth, vis.offheight = max(vis.offwidth, width), max(vis.offheight, height)
    try:
        context = _context_class()(  # registers itself as sim._render_context_offscreen
            sim,
            device_id=-1,
            max_width=max(width, _MIN_CONTEXT_SIZE[1]),
            max_height=max(height, _MIN_CONTEXT_SIZE[0]),
        )
    except Exception as err:
        raise RuntimeError(_gl_failure(err)) from err
    # what robosuite sets for its own renderer: visual meshes, not collision meshes
    context.vopt.geomgroup[0] = 0
    context.vopt.geomgroup[1] = 1
    _track(context)
    return context


def _track(context) -> None:
    """Free EGL contexts at exit, before robosuite's ``eglTerminate`` hook runs.

    robosuite registers ``eglTerminate`` at its first EGL context; contexts still alive at
    interpreter shutdown are then destroyed on a terminated display and print ``EGLError``
    tracebacks. Hooks run last-registered first, so this one (registered after the first
    context exists) frees them while the display is still up.
    """
    global _exit_hook_registered
    if type(context.gl_ctx).__name__ != "EGLGLContext":
        return
    _live_contexts.add(context)
    if not _exit_hook_registered:
        _exit_hook_registered = True
        atexit.register(_free_live_contexts)


def _free_live_contexts() -> None:
    for context in list(_live_contexts):
        with contextlib.suppress(Exception):
            context.gl_ctx.make_current()
            context.con.free()
            context.gl_ctx.free()  # idempotent: robosuite's __del__ later finds no context


def _apply_settings(context, settings: dict[str, bool] | None) -> None:
    """Write the renderer settings into the context's scene flags (None: robosuite's look)."""
    import mujoco

    flags = context.scn.flags
    for key, value in (settings or RENDER_DEFAULTS).items():
        flags[getattr(mujoco.mjtRndFlag, _RENDER_FLAGS[key])] = int(value)


def render_rgb(
    sim, camera_id: int, height: int, width: int, settings: dict[str, bool] | None = None
) -> np.ndarray:
    """Render one fixed camera of ``sim`` as it stands (no ``mj_forward`` here).

    Args:
        sim: robosuite ``MjSim`` with up-to-date derived quantities (after ``mj_forward``).
        camera_id: MuJoCo camera id.
        height: image height in pixels.
        width: image width in pixels.
        settings: renderer settings (:func:`render_settings`'s dict); None: robosuite's look.

    Returns:
        RGB image, top row first, uint8 (height, width, 3).
    """
    from robosuite.utils.binding_utils import _MjSim_render_lock

    context = _offscreen_context(sim, height, width)
    _apply_settings(context, settings)
    with _MjSim_render_lock:
        # robosuite never re-binds a context: with several envs, the last one created is current
        context.gl_ctx.make_current()
        context.render(width=width, height=height, camera_id=camera_id)
        image = context.read_pixels(width, height)
    return np.ascontiguousarray(image[::-1])
