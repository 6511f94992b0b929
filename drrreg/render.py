"""Offscreen OpenGL rendering of posed meshes through virtual fluoroscopes.

`Renderer` draws with drrreg's own GLSL shaders (``shaders/``) into
framebuffer objects on a headless EGL or OSMesa context created through
pyrender's platforms (see `drrreg.gl`).  Kinds of image:

``"silhouette"``
    bool, True where the pixel centre sees a mesh.
``"coverage"``
    float32 in [0, 1], the fraction of each pixel covered (multisampled), an
    anti-aliased silhouette for sub-pixel outlines.
``"depth"``
    float32 mm along the ray to the nearest surface (from the source, or from
    the detector frame's z = 0 plane when orthographic); NaN where empty.
``"path_length"``
    float32, sum over meshes of ``attenuation * length inside the mesh`` (mm
    with the default attenuation 1): the DRR-like line integral.  Closed
    (watertight) meshes are required for it to be right.

The projection is exact: a vertex that `fluoroscope.project` puts at pixel
``(u, v)`` is rasterised at that pixel centre, for perspective and
orthographic fluoroscopes alike.  Many poses (and views of the same image
size) are drawn in one call as tiles of one framebuffer and read back at once.

Examples
--------
>>> import trimesh
>>> from drrreg.fluoroscope import PerspectiveFluoroscope
>>> from drrreg.pose import world_from_mesh
>>> renderer = Renderer()                                       # doctest: +SKIP
>>> fluoro = PerspectiveFluoroscope(1000.0, 0.5, (256, 256))
>>> sphere = trimesh.creation.icosphere(4, radius=20.0)
>>> pose = world_from_mesh([0, 0, 0], [0, 0, 700.0])
>>> renderer.render(fluoro, sphere, pose, "path_length").max()  # doctest: +SKIP
39.9...
"""

from __future__ import annotations

import contextlib
import logging
import weakref
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .gl import ContextLostError, GLUnavailableError, create_context

__all__ = ["KINDS", "Renderer", "beer_lambert", "shader_dir"]

KINDS = ("silhouette", "coverage", "depth", "path_length")

_log = logging.getLogger(__name__)

#: Multisamples per pixel for "coverage" (capped by the driver's GL_MAX_SAMPLES).
COVERAGE_SAMPLES = 16


def shader_dir() -> Path:
    """Folder of the GLSL shaders (the repository's ``shaders/``)."""
    return Path(__file__).resolve().parent.parent / "shaders"


def beer_lambert(path_length, mu_per_mm: float = 0.05, polarity: str = "dark") -> np.ndarray:
    """X-ray intensity from a path-length (or line-integral) image.

    Parameters
    ----------
    path_length : ndarray
        Path length in mm (or an attenuation-weighted line integral with
        ``mu_per_mm = 1``).
    mu_per_mm : float
        Linear attenuation coefficient, 1/mm (cortical-bone-like 0.05 by default).
    polarity : {"dark", "bright"}
        ``"dark"``: transmitted intensity ``exp(-mu L)``, bone dark as in
        fluoroscopy; ``"bright"``: ``1 - exp(-mu L)``, bone bright as in a
        radiograph's film convention.

    Returns
    -------
    intensity : ndarray, float32 in [0, 1]
    """
    if polarity not in ("dark", "bright"):
        raise ValueError(f"polarity must be 'dark' or 'bright', got {polarity!r}")
    transmitted = np.exp(-mu_per_mm * np.asarray(path_length, dtype=np.float32))
    return (transmitted if polarity == "dark" else 1.0 - transmitted).astype(np.float32)


@dataclass(frozen=True)
class _GPUMesh:
    vao: int
    buffers: tuple[int, int]
    index_count: int
    centre_mm: np.ndarray  # bounding-sphere centre, mesh frame
    radius_mm: float
    vertices: np.ndarray  # float64 (N, 3), for the exact near-plane check


@dataclass(frozen=True)
class _Target:
    fbo: int
    resolve_fbo: int | None
    renderbuffers: tuple[int, ...]
    width: int
    height: int


def _clip_from_camera(fluoroscope, near: float, far: float) -> np.ndarray:
    """GL clip coordinates from camera (source or detector) coordinates.

    Pixel centre ``(u, v)`` lands on window position ``(u + 0.5, v + 0.5)`` of
    its tile: rows are not flipped, so framebuffer row 0 holds image row 0 and
    the image's triangles wind the other way round (glFrontFace(GL_CW)).
    """
    w, h = fluoroscope.image_size_px
    cx, cy = fluoroscope.principal_point_px
    ox, oy = 2.0 * (cx + 0.5) / w - 1.0, 2.0 * (cy + 0.5) / h - 1.0
    if fluoroscope.projection == "perspective":
        K = fluoroscope.pixel_from_camera
        return np.array([
            [2 * K[0, 0] / w, 2 * K[0, 1] / w, ox, 0.0],
            [0.0, 2 * K[1, 1] / h, oy, 0.0],
            [0.0, 0.0, (far + near) / (far - near), -2.0 * far * near / (far - near)],
            [0.0, 0.0, 1.0, 0.0],
        ])
    su, sv = fluoroscope.pixel_spacing_mm
    return np.array([
        [2.0 / (w * su), 0.0, 0.0, ox],
        [0.0, 2.0 / (h * sv), 0.0, oy],
        [0.0, 0.0, 2.0 / (far - near), -(far + near) / (far - near)],
        [0.0, 0.0, 0.0, 1.0],
    ])


class Renderer:
    """Headless renderer of meshes through fluoroscopes; one GL context, reused.

    Parameters
    ----------
    platform : {"egl", "osmesa"}, optional
        GL platform; see `drrreg.gl.select_platform` for the default.
    max_framebuffer_px : int
        Largest framebuffer side used for tiling batches.

    Notes
    -----
    Meshes are uploaded to the GPU on first use and cached for as long as the
    ``trimesh.Trimesh`` object lives; call `forget` after changing a mesh's
    vertices in place.  Use the renderer as a context manager, or call
    `close`, to release the GL context.  A renderer belongs to the thread
    that made it; give each process of a pool its own.

    If the GL context is lost during a render (it cannot be made current, a
    GL or EGL call raises, or ``glGetError`` reports ``GL_CONTEXT_LOST``), the
    renderer drops the GPU objects that died with it, creates a fresh context
    on the same platform, logs one WARNING on the ``drrreg.render`` logger and
    renders again: the result is the same image, and cached meshes re-upload
    on their next use.  If that retry fails too, `render` raises
    `drrreg.gl.GLUnavailableError` (chained to the first failure) and the
    renderer is closed; it never retries more than once.
    """

    def __init__(self, platform: str | None = None, max_framebuffer_px: int = 4096):
        self._meshes: dict[int, tuple[weakref.ref, _GPUMesh]] = {}
        self._targets: dict[tuple, _Target] = {}
        self._buffers: dict[tuple, np.ndarray] = {}
        self._max_framebuffer_px = int(max_framebuffer_px)
        self._closed = True  # until a context exists, close() has nothing to release
        self._open(platform)

    # --- resources --------------------------------------------------------
    def _open(self, platform: str | None) -> None:
        """Create the GL context with its programs and settings; meshes and framebuffers follow lazily."""
        self._context = create_context(platform)
        self.platform = self._context.platform
        from OpenGL import GL
        from OpenGL.error import GLError  # EGLError is one too

        self._gl = GL
        self._lost_errors = (ContextLostError, GLError)
        self._max_fb = int(min(self._max_framebuffer_px, GL.glGetIntegerv(GL.GL_MAX_RENDERBUFFER_SIZE)))
        self.coverage_samples = int(min(COVERAGE_SAMPLES, GL.glGetIntegerv(GL.GL_MAX_SAMPLES)))
        self._programs = {kind: self._program("mesh.vert", f"{'silhouette' if kind == 'coverage' else kind}.frag")
                          for kind in KINDS}
        self._uniforms = {
            kind: {name: GL.glGetUniformLocation(prog, name) for name in
                   ("camera_from_mesh", "clip_from_camera", "perspective", "attenuation", "reference_mm")}
            for kind, prog in self._programs.items()
        }
        GL.glPixelStorei(GL.GL_PACK_ALIGNMENT, 1)
        GL.glFrontFace(GL.GL_CW)
        self._closed = False

    def _reset_context(self, recreate: bool = True) -> None:
        """Drop the GL objects of a lost context, destroy it and, if `recreate`, open a fresh one.

        The programs, mesh buffers and framebuffers died with the context, so
        they are forgotten without a GL call (on a dead context one may
        crash); meshes re-upload on their next use.
        """
        self._meshes.clear()
        self._targets.clear()
        self._programs.clear()
        self._closed = True  # until a new context works, close() must not touch the dead one
        with contextlib.suppress(*self._lost_errors):  # a lost context may refuse to be destroyed: leak it
            self._context.release()
        if recreate:
            self._open(self.platform)

    def _program(self, vert: str, frag: str) -> int:
        GL = self._gl
        program = GL.glCreateProgram()
        shaders = []
        for name, stage in ((vert, GL.GL_VERTEX_SHADER), (frag, GL.GL_FRAGMENT_SHADER)):
            path = shader_dir() / name
            try:
                source = path.read_text()
            except OSError as exc:
                raise RuntimeError(f"cannot read shader {path}: {exc}; drrreg needs its shaders/ folder") from exc
            shader = GL.glCreateShader(stage)
            GL.glShaderSource(shader, source)
            GL.glCompileShader(shader)
            if not GL.glGetShaderiv(shader, GL.GL_COMPILE_STATUS):
                raise RuntimeError(f"shader {path} does not compile: {GL.glGetShaderInfoLog(shader).decode()}")
            GL.glAttachShader(program, shader)
            shaders.append(shader)
        GL.glLinkProgram(program)
        if not GL.glGetProgramiv(program, GL.GL_LINK_STATUS):
            raise RuntimeError(f"shaders {vert} + {frag} do not link: {GL.glGetProgramInfoLog(program).decode()}")
        for shader in shaders:
            GL.glDeleteShader(shader)
        return program

    def _gpu_mesh(self, mesh) -> _GPUMesh:
        key = id(mesh)
        cached = self._meshes.get(key)
        if cached is not None and cached[0]() is mesh:
            return cached[1]
        vertices = np.asarray(getattr(mesh, "vertices", None), dtype=np.float64)
        faces = np.asarray(getattr(mesh, "faces", None))
        if vertices.ndim != 2 or vertices.shape[1:] != (3,) or faces.ndim != 2 or faces.shape[1:] != (3,) or len(faces) == 0:
            raise ValueError("mesh must be a triangle mesh (trimesh.Trimesh) with vertices (N, 3) and faces (M, 3)")
        if not np.all(np.isfinite(vertices)):
            raise ValueError("mesh vertices contain NaN or infinite values")
        if faces.min() < 0 or faces.max() >= len(vertices):
            raise ValueError("mesh faces index vertices that do not exist")
        GL = self._gl
        vao = GL.glGenVertexArrays(1)
        vbo, ebo = GL.glGenBuffers(2)
        GL.glBindVertexArray(vao)
        GL.glBindBuffer(GL.GL_ARRAY_BUFFER, vbo)
        GL.glBufferData(GL.GL_ARRAY_BUFFER, vertices.astype(np.float32), GL.GL_STATIC_DRAW)
        GL.glEnableVertexAttribArray(0)
        GL.glVertexAttribPointer(0, 3, GL.GL_FLOAT, GL.GL_FALSE, 0, None)
        GL.glBindBuffer(GL.GL_ELEMENT_ARRAY_BUFFER, ebo)
        GL.glBufferData(GL.GL_ELEMENT_ARRAY_BUFFER, faces.astype(np.uint32), GL.GL_STATIC_DRAW)
        GL.glBindVertexArray(0)
        lo, hi = vertices.min(axis=0), vertices.max(axis=0)
        centre = (lo + hi) / 2.0
        radius = float(np.sqrt(((vertices - centre) ** 2).sum(axis=1).max()))
        gpu = _GPUMesh(int(vao), (int(vbo), int(ebo)), int(faces.size), centre, radius, vertices)
        self._forget_key(key)
        self._meshes[key] = (weakref.ref(mesh, lambda _, k=key: self._forget_key(k)), gpu)
        return gpu

    def _forget_key(self, key) -> None:
        entry = self._meshes.pop(key, None)
        if entry is None or self._closed:
            return
        gpu = entry[1]
        self._context.make_current()
        self._gl.glDeleteVertexArrays(1, [gpu.vao])
        self._gl.glDeleteBuffers(2, list(gpu.buffers))

    def forget(self, mesh) -> None:
        """Drop the GPU copy of `mesh` (after its vertices changed)."""
        self._forget_key(id(mesh))

    def _target(self, kind: str, width: int, height: int) -> _Target:
        key = (kind, width, height)
        if key in self._targets:
            return self._targets[key]
        GL = self._gl
        color_format = GL.GL_R8 if kind in ("silhouette", "coverage") else GL.GL_R32F
        samples = self.coverage_samples if kind == "coverage" else 0
        fbo = GL.glGenFramebuffers(1)
        GL.glBindFramebuffer(GL.GL_FRAMEBUFFER, fbo)
        color, depth = GL.glGenRenderbuffers(2)
        GL.glBindRenderbuffer(GL.GL_RENDERBUFFER, color)
        GL.glRenderbufferStorageMultisample(GL.GL_RENDERBUFFER, samples, color_format, width, height)
        GL.glFramebufferRenderbuffer(GL.GL_FRAMEBUFFER, GL.GL_COLOR_ATTACHMENT0, GL.GL_RENDERBUFFER, color)
        GL.glBindRenderbuffer(GL.GL_RENDERBUFFER, depth)
        GL.glRenderbufferStorageMultisample(GL.GL_RENDERBUFFER, samples, GL.GL_DEPTH_COMPONENT24, width, height)
        GL.glFramebufferRenderbuffer(GL.GL_FRAMEBUFFER, GL.GL_DEPTH_ATTACHMENT, GL.GL_RENDERBUFFER, depth)
        self._check_framebuffer(kind, width, height)
        renderbuffers = [int(color), int(depth)]
        resolve = None
        if samples:
            # Resolving averages the samples: the covered fraction, in steps of
            # 1/samples, which 8 bits hold exactly enough.
            resolve = GL.glGenFramebuffers(1)
            GL.glBindFramebuffer(GL.GL_FRAMEBUFFER, resolve)
            resolved = GL.glGenRenderbuffers(1)
            GL.glBindRenderbuffer(GL.GL_RENDERBUFFER, resolved)
            GL.glRenderbufferStorage(GL.GL_RENDERBUFFER, GL.GL_R8, width, height)
            GL.glFramebufferRenderbuffer(GL.GL_FRAMEBUFFER, GL.GL_COLOR_ATTACHMENT0, GL.GL_RENDERBUFFER, resolved)
            self._check_framebuffer(kind, width, height)
            renderbuffers.append(int(resolved))
            resolve = int(resolve)
        target = _Target(int(fbo), resolve, tuple(renderbuffers), width, height)
        self._targets[key] = target
        return target

    def _check_framebuffer(self, kind, width, height) -> None:
        GL = self._gl
        status = GL.glCheckFramebufferStatus(GL.GL_FRAMEBUFFER)
        if status != GL.GL_FRAMEBUFFER_COMPLETE:
            raise RuntimeError(f"{self.platform}: cannot create a {width}x{height} framebuffer for {kind!r} "
                               f"(status 0x{int(status):x})")

    # --- rendering --------------------------------------------------------
    def render(self, fluoroscope, meshes, world_from_mesh, kind: str = "silhouette", attenuation=None) -> np.ndarray:
        """Render posed meshes through one or several fluoroscopes.

        Parameters
        ----------
        fluoroscope : fluoroscope, sequence of fluoroscopes, or dict name -> fluoroscope
            Several views must share one image size (render separately otherwise).
            A dict (a rig, as `drrreg.fluoroscope.biplane` makes) gives a dict of images.
        meshes : trimesh.Trimesh or sequence of M meshes
        world_from_mesh : ndarray
            ``(4, 4)`` or a batch ``(B, 4, 4)`` for one mesh; ``(M, 4, 4)`` or
            ``(B, M, 4, 4)`` for M meshes.
        kind : {"silhouette", "coverage", "depth", "path_length"}
        attenuation : float or sequence of M floats, optional
            Linear attenuation per mesh for "path_length" (default 1).

        Returns
        -------
        images : ndarray or dict
            Shape ``[B,] [V,] height, width``: the batch axis when a batch of
            poses was given, the view axis when a sequence of fluoroscopes was;
            for a dict of views, a dict of ``[B,] height, width`` arrays.
        """
        if isinstance(fluoroscope, dict):
            images = self.render(list(fluoroscope.values()), meshes, world_from_mesh, kind, attenuation)
            return {name: images[..., i, :, :] for i, name in enumerate(fluoroscope)}
        if self._closed:
            raise RuntimeError("this Renderer is closed")
        if kind not in KINDS:
            raise ValueError(f"unknown render kind {kind!r}: use one of {', '.join(KINDS)}")
        single_view = hasattr(fluoroscope, "image_size_px")
        views = [fluoroscope] if single_view else list(fluoroscope)
        if not views or not all(hasattr(v, "image_size_px") and hasattr(v, "camera_from_world") for v in views):
            raise ValueError("fluoroscope must be a PerspectiveFluoroscope/OrthographicFluoroscope or a sequence of them")
        size = views[0].image_size_px
        if any(v.image_size_px != size for v in views):
            raise ValueError("views rendered together must share one image size; render them separately")
        mesh_list = [meshes] if hasattr(meshes, "vertices") else list(meshes)
        if not mesh_list:
            raise ValueError("no mesh to render")
        poses, batched = _pose_batch(world_from_mesh, len(mesh_list))
        weights = _attenuations(attenuation, len(mesh_list))

        tiles = [(b, v) for b in range(len(poses)) for v in range(len(views))]
        try:
            images = self._upload_and_draw(views, mesh_list, poses, weights, tiles, kind, size)
        except self._lost_errors as lost:
            # Retry once on a fresh context, never in a loop: a context that dies
            # twice running points at the driver or the machine, not at this call.
            try:
                self._reset_context()
                images = self._upload_and_draw(views, mesh_list, poses, weights, tiles, kind, size)
            except (GLUnavailableError, *self._lost_errors) as again:
                self._reset_context(recreate=False)
                raise GLUnavailableError(
                    f"the {self.platform} GL context died twice running (first {_describe(lost)}, then "
                    f"{_describe(again)}); this Renderer is closed. Check the GL driver "
                    "(`python -m drrreg.gl --check`) and that the machine has free (GPU) memory") from lost
            _log.warning("drrreg: the GL context (%s) was lost (%s); recreated it, re-uploaded %d mesh(es) and "
                         "rendered again: results are unaffected", self.platform, _describe(lost), len(self._meshes))
        images = images.reshape((len(poses), len(views)) + images.shape[1:])
        if single_view:
            images = images[:, 0]
        return images if batched else images[0]

    def _upload_and_draw(self, views, mesh_list, poses, weights, tiles, kind, size) -> np.ndarray:
        self._context.make_current()
        gpu = [self._gpu_mesh(m) for m in mesh_list]
        return self._draw_tiles(views, gpu, poses, weights, tiles, kind, size)

    def _draw_tiles(self, views, gpu, poses, weights, tiles, kind, size) -> np.ndarray:
        GL = self._gl
        w, h = size
        cols = max(1, min(len(tiles), self._max_fb // w))
        rows = max(1, min(-(-len(tiles) // cols), self._max_fb // h))
        per_pass = cols * rows
        target = self._target(kind, cols * w, rows * h)
        dtype = np.uint8 if kind == "silhouette" else np.float32
        out = np.empty((len(tiles), h, w), dtype=dtype)
        program, loc = self._programs[kind], self._uniforms[kind]
        GL.glUseProgram(program)
        GL.glBindFramebuffer(GL.GL_FRAMEBUFFER, target.fbo)
        blend = kind == "path_length"
        (GL.glEnable if blend else GL.glDisable)(GL.GL_BLEND)
        (GL.glEnable if kind == "depth" else GL.glDisable)(GL.GL_DEPTH_TEST)
        # A closed mesh's outline and nearest surface are made of front faces
        # only; the path length needs the back faces too.
        (GL.glDisable if blend else GL.glEnable)(GL.GL_CULL_FACE)
        GL.glCullFace(GL.GL_BACK)
        if blend:
            GL.glBlendFunc(GL.GL_ONE, GL.GL_ONE)
        if kind == "coverage":
            GL.glEnable(GL.GL_MULTISAMPLE)
        GL.glDepthFunc(GL.GL_LESS)
        for start in range(0, len(tiles), per_pass):
            chunk = tiles[start:start + per_pass]
            GL.glBindFramebuffer(GL.GL_FRAMEBUFFER, target.fbo)
            GL.glViewport(0, 0, target.width, target.height)
            GL.glClearColor(np.nan if kind == "depth" else 0.0, 0.0, 0.0, 0.0)
            GL.glClearDepth(1.0)
            GL.glClear(GL.GL_COLOR_BUFFER_BIT | GL.GL_DEPTH_BUFFER_BIT)
            for i, (b, v) in enumerate(chunk):
                view = views[v]
                GL.glViewport((i % cols) * w, (i // cols) * h, w, h)
                camera_from_meshes = [view.camera_from_world @ pose for pose in poses[b]]
                near, far = _depth_range(view, gpu, camera_from_meshes)
                perspective = view.projection == "perspective"
                GL.glUniformMatrix4fv(loc["clip_from_camera"], 1, GL.GL_TRUE,
                                      _clip_from_camera(view, near, far).astype(np.float32))
                GL.glUniform1i(loc["perspective"], int(perspective))
                for mesh, camera_from_mesh, weight in zip(gpu, camera_from_meshes, weights):
                    GL.glUniformMatrix4fv(loc["camera_from_mesh"], 1, GL.GL_TRUE, camera_from_mesh.astype(np.float32))
                    if blend:
                        centre = camera_from_mesh[:3, :3] @ mesh.centre_mm + camera_from_mesh[:3, 3]
                        GL.glUniform1f(loc["attenuation"], weight)
                        GL.glUniform1f(loc["reference_mm"], np.linalg.norm(centre) if perspective else centre[2])
                    GL.glBindVertexArray(mesh.vao)
                    GL.glDrawElements(GL.GL_TRIANGLES, mesh.index_count, GL.GL_UNSIGNED_INT, None)
            out[start:start + len(chunk)] = self._read_tiles(target, kind, len(chunk), cols, w, h)
        GL.glBindVertexArray(0)
        err = GL.glGetError()
        if err == GL.GL_CONTEXT_LOST:
            raise ContextLostError(f"{self.platform}: glGetError reports GL_CONTEXT_LOST while rendering {kind!r}")
        if err != GL.GL_NO_ERROR:
            raise RuntimeError(f"{self.platform}: OpenGL error 0x{int(err):x} while rendering {kind!r}")
        return out.view(bool) if kind == "silhouette" else out

    def _read_tiles(self, target: _Target, kind: str, count: int, cols: int, w: int, h: int) -> np.ndarray:
        GL = self._gl
        rows_used = -(-count // cols)
        width = target.width if rows_used > 1 else min(count, cols) * w
        height = rows_used * h
        if target.resolve_fbo is not None:
            GL.glBindFramebuffer(GL.GL_READ_FRAMEBUFFER, target.fbo)
            GL.glBindFramebuffer(GL.GL_DRAW_FRAMEBUFFER, target.resolve_fbo)
            GL.glBlitFramebuffer(0, 0, width, height, 0, 0, width, height, GL.GL_COLOR_BUFFER_BIT, GL.GL_NEAREST)
            GL.glBindFramebuffer(GL.GL_READ_FRAMEBUFFER, target.resolve_fbo)
        dtype, gl_type = (np.uint8, GL.GL_UNSIGNED_BYTE) if kind in ("silhouette", "coverage") else (np.float32, GL.GL_FLOAT)
        key = (dtype, height, width)
        buffer = self._buffers.get(key)
        if buffer is None:
            buffer = self._buffers[key] = np.empty((height, width), dtype=dtype)
        GL.glReadPixels(0, 0, width, height, GL.GL_RED, gl_type, buffer)
        tiles = buffer.reshape(rows_used, h, width // w, w).transpose(0, 2, 1, 3).reshape(-1, h, w)
        if kind == "silhouette":
            # R8 stores 1.0 as 255; the silhouette is binary, so map it to 0/1.
            return np.minimum(tiles[:count], 1)
        if kind == "coverage":
            return tiles[:count] * np.float32(1 / 255)
        return tiles[:count]

    # --- lifetime ---------------------------------------------------------
    def close(self) -> None:
        """Release GPU resources and the GL context (idempotent)."""
        if self._closed:
            return
        self._context.make_current()
        GL = self._gl
        for key in list(self._meshes):
            self._forget_key(key)
        for target in self._targets.values():
            GL.glDeleteFramebuffers(1, [target.fbo] + ([target.resolve_fbo] if target.resolve_fbo else []))
            GL.glDeleteRenderbuffers(len(target.renderbuffers), list(target.renderbuffers))
        for program in self._programs.values():
            GL.glDeleteProgram(program)
        self._targets.clear()
        self._closed = True
        self._context.release()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __del__(self):
        try:
            self.close()
        except Exception:  # interpreter shutdown: GL may already be gone
            pass


def _describe(exc: BaseException) -> str:
    """An exception on one line (PyOpenGL's errors print over several)."""
    name, text = type(exc).__name__, " ".join(str(exc).split())
    return text if text.startswith(name) else f"{name}: {text}" if text else name


def _pose_batch(world_from_mesh, mesh_count: int) -> tuple[np.ndarray, bool]:
    """Poses as (B, M, 4, 4) and whether a batch axis was given."""
    poses = np.asarray(world_from_mesh, dtype=np.float64)
    expected = "(4, 4) or (B, 4, 4)" if mesh_count == 1 else f"({mesh_count}, 4, 4) or (B, {mesh_count}, 4, 4)"
    if poses.shape[-2:] != (4, 4):
        raise ValueError(f"world_from_mesh must have shape {expected}, got {poses.shape}")
    if mesh_count == 1 and poses.ndim in (2, 3):
        batched = poses.ndim == 3
        poses = poses.reshape(-1, 1, 4, 4)
    elif mesh_count > 1 and poses.ndim in (3, 4) and poses.shape[-3] == mesh_count:
        batched = poses.ndim == 4
        poses = poses.reshape(-1, mesh_count, 4, 4)
    else:
        raise ValueError(f"world_from_mesh must have shape {expected}, got {poses.shape}")
    if not np.all(np.isfinite(poses)):
        raise ValueError("world_from_mesh contains NaN or infinite values")
    return poses, batched


def _attenuations(attenuation, mesh_count: int) -> np.ndarray:
    weights = np.ones(mesh_count) if attenuation is None else np.broadcast_to(np.asarray(attenuation, dtype=float), (mesh_count,))
    if not np.all(np.isfinite(weights)) or np.any(weights < 0):
        raise ValueError(f"attenuation must be finite and non-negative, got {attenuation!r}")
    return weights


def _depth_range(view, gpu, camera_from_meshes) -> tuple[float, float]:
    """Near and far clip distances (camera z, mm) enclosing every mesh."""
    near, far = np.inf, -np.inf
    for mesh, T in zip(gpu, camera_from_meshes):
        z = T[2, :3] @ mesh.centre_mm + T[2, 3]
        near, far = min(near, z - mesh.radius_mm), max(far, z + mesh.radius_mm)
    margin = 1.0 + 1e-3 * max(abs(near), abs(far))
    near, far = near - margin, far + margin
    if view.projection == "perspective" and near <= 1e-3 * far:
        # The bounding sphere reaches the source plane: look at the vertices themselves.
        z_min = min(float((m.vertices @ T[2, :3] + T[2, 3]).min()) for m, T in zip(gpu, camera_from_meshes))
        if z_min <= 0:
            raise ValueError("a mesh reaches behind the X-ray source (source-frame z <= 0): "
                             "check world_from_mesh and world_from_source")
        near = 0.5 * z_min
    return near, far
