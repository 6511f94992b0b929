"""Headless OpenGL contexts (EGL or OSMesa) through pyrender's platforms.

PyOpenGL binds to one platform per process, when ``OpenGL`` is first imported,
from the ``PYOPENGL_PLATFORM`` environment variable.  `select_platform` decides
it (an explicit argument, else ``PYOPENGL_PLATFORM``, else EGL when libEGL can
open a display, else OSMesa) and sets the variable before anything imports
PyOpenGL; asking for another platform later in the same process is an error
that says so.

Run ``python -m drrreg.render --check`` to see what this machine supports.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import sys

__all__ = ["PLATFORMS", "GLUnavailableError", "ContextLostError", "select_platform", "create_context", "Context"]

PLATFORMS = ("egl", "osmesa")

_INSTALL_HINT = (
    "drrreg renders offscreen with Mesa: install Debian's libegl1 and libgl1-mesa-dri (EGL) "
    "or libosmesa6 (OSMesa), e.g. `bash scripts/setup.sh`, and PyOpenGL >= 3.1.7"
)


class GLUnavailableError(RuntimeError):
    """No headless OpenGL context can be created; the message says what to install."""


class ContextLostError(GLUnavailableError):
    """A context that worked can no longer be used (destroyed, or lost by the driver)."""


def _egl_can_open_display() -> bool:
    """Probe libEGL with ctypes, without importing PyOpenGL (which would fix the platform).

    Opens the first EGL device's display (EGL_EXT_platform_device), as
    pyrender's EGL platform does: it needs no X server or window system.
    """
    name = ctypes.util.find_library("EGL") or "libEGL.so.1"
    try:
        egl = ctypes.CDLL(name)
    except OSError:
        return False
    c_void_p, c_int = ctypes.c_void_p, ctypes.c_int
    egl.eglGetProcAddress.restype = c_void_p
    egl.eglGetProcAddress.argtypes = [ctypes.c_char_p]
    query = egl.eglGetProcAddress(b"eglQueryDevicesEXT")
    get_display = egl.eglGetProcAddress(b"eglGetPlatformDisplayEXT")
    if not query or not get_display:
        return False
    query = ctypes.CFUNCTYPE(c_int, c_int, ctypes.POINTER(c_void_p), ctypes.POINTER(c_int))(query)
    get_display = ctypes.CFUNCTYPE(c_void_p, c_int, c_void_p, c_void_p)(get_display)
    devices, count = (c_void_p * 4)(), c_int()
    if not query(4, devices, ctypes.byref(count)) or count.value < 1:
        return False
    egl_platform_device_ext = 0x313F
    display = get_display(egl_platform_device_ext, devices[0], None)
    if not display:
        return False
    egl.eglInitialize.argtypes = [c_void_p, c_void_p, c_void_p]
    major, minor = c_int(), c_int()
    # No eglTerminate: other users of this display in the process would lose it.
    return bool(egl.eglInitialize(display, ctypes.byref(major), ctypes.byref(minor)))


def _osmesa_library_present() -> bool:
    return ctypes.util.find_library("OSMesa") is not None


def _platform_in_use() -> str | None:
    """The platform PyOpenGL is already bound to in this process, if any."""
    if "OpenGL" not in sys.modules:
        return None
    return os.environ.get("PYOPENGL_PLATFORM", "").lower() or "glx"


def select_platform(platform: str | None = None) -> str:
    """Choose the headless GL platform for this process and return its name.

    Parameters
    ----------
    platform : {"egl", "osmesa"}, optional
        Explicit choice; otherwise ``PYOPENGL_PLATFORM`` if set, otherwise EGL
        when it can open a display, otherwise OSMesa.

    Raises
    ------
    GLUnavailableError
        If the requested platform is unknown or unavailable, or PyOpenGL was
        already imported for another platform in this process.
    """
    requested = (platform or os.environ.get("PYOPENGL_PLATFORM") or "").lower() or None
    if requested is not None and requested not in PLATFORMS:
        raise GLUnavailableError(f"unknown GL platform {requested!r}: use one of {', '.join(PLATFORMS)}")
    in_use = _platform_in_use()
    if in_use is not None:
        if requested is not None and requested != in_use:
            raise GLUnavailableError(
                f"PyOpenGL is already bound to {in_use!r} in this process, so {requested!r} cannot be "
                "used; start a new process with PYOPENGL_PLATFORM set (or pass the platform before "
                "anything imports OpenGL, pyrender or drrreg.render)"
            )
        if in_use not in PLATFORMS:
            raise GLUnavailableError(
                f"PyOpenGL was imported for {in_use!r}, which has no offscreen context; set "
                "PYOPENGL_PLATFORM=egl or osmesa before importing OpenGL or pyrender"
            )
        return in_use
    if requested is None:
        if _egl_can_open_display():
            requested = "egl"
        elif _osmesa_library_present():
            requested = "osmesa"
        else:
            raise GLUnavailableError(f"neither EGL nor OSMesa is available. {_INSTALL_HINT}")
    os.environ["PYOPENGL_PLATFORM"] = requested
    return requested


class Context:
    """An offscreen GL context of pyrender's platforms, switched to only when needed."""

    _current = None  # the Context current in this process (GL is single-threaded here)

    def __init__(self, platform: str, handle):
        self.platform = platform
        self._handle = handle

    def make_current(self) -> None:
        """Make this context current.

        Raises
        ------
        ContextLostError
            If the context was released, or the platform refuses to make it
            current (pyrender asserts on eglMakeCurrent/OSMesaMakeCurrent).
        """
        if Context._current is self:
            return
        if self._handle is None:
            raise ContextLostError(f"the {self.platform} GL context was released")
        from OpenGL.error import GLError

        try:
            self._handle.make_current()
        except (AssertionError, GLError) as exc:
            raise ContextLostError(f"the {self.platform} GL context cannot be made current") from exc
        Context._current = self

    def release(self) -> None:
        """Destroy the context (idempotent).

        For EGL only the context is destroyed: pyrender's ``delete_context``
        also terminates the display, which every other EGL context of the
        process shares.
        """
        if self._handle is None:
            return
        if self.platform == "egl":
            from OpenGL.EGL import eglDestroyContext

            eglDestroyContext(self._handle._egl_display, self._handle._egl_context)
        else:
            self._handle.delete_context()
        self._handle = None
        if Context._current is self:
            Context._current = None


def create_context(platform: str | None = None) -> Context:
    """Create, and make current, an offscreen OpenGL 3.3+ core context.

    Rendering goes to framebuffer objects, so the context's own surface is a
    token 1x1 pixel.
    """
    name = select_platform(platform)
    import OpenGL
    from OpenGL.error import Error as PyOpenGLError  # EGLError, GLError, NullFunctionError: driver failures

    try:
        if name == "egl":
            from pyrender.platforms.egl import EGLPlatform as Platform
        else:
            from pyrender.platforms.osmesa import OSMesaPlatform as Platform
        # Per-call error checks cost more than a small draw; drrreg checks glGetError
        # itself where it matters.  (Set after the EGL bindings load: they need it on.)
        OpenGL.ERROR_CHECKING = False
        handle = Platform(1, 1)
        handle.init_context()
        context = Context(name, handle)
        context.make_current()
        from OpenGL import GL

        version = GL.glGetString(GL.GL_VERSION)
    except (ImportError, AssertionError, RuntimeError, OSError, AttributeError, IndexError, TypeError,
            PyOpenGLError) as exc:
        text = " ".join(str(exc).split())  # PyOpenGL's errors span several lines
        detail = f"{type(exc).__name__}: {text}" if text else type(exc).__name__
        other = next(p for p in PLATFORMS if p != name)
        raise GLUnavailableError(
            f"the {name.upper()} platform failed: cannot create an OpenGL context ({detail}). Try the other platform "
            f"(PYOPENGL_PLATFORM={other} or --platform {other}). {_INSTALL_HINT}") from exc
    if not version:
        raise GLUnavailableError(f"the {name.upper()} context gives no OpenGL version. {_INSTALL_HINT}")
    major, minor = (int(x) for x in version.split()[0].split(b".")[:2])
    if (major, minor) < (3, 3):
        raise GLUnavailableError(f"OpenGL {major}.{minor} found, drrreg needs 3.3 or newer. {_INSTALL_HINT}")
    return context
