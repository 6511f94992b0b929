"""The GL resource half of drrreg's renderers: one context and the GPU objects on it.

`GLResources` owns an offscreen context (`drrreg.render.context`) and what is
made on it: compiled programs (the shader cache, sources from the package's
``shaders/``), mesh buffers and volume textures, framebuffers and read-back
buffers.  Meshes and volumes are cached by the hash of their *content*
(vertices and faces, voxel values), so equal geometry uploads once whatever
object holds it, and geometry edited in place uploads again; the least
recently used ones are released beyond a memory budget.  The drawing halves
(`drrreg.render.mesh_renderer`, `drrreg.render.volume_renderer`) ask for these
objects and run their draws through `GLResources.run`, which recovers from a
lost context once.
"""

from __future__ import annotations

import contextlib
import ctypes
import importlib.resources
import logging
import weakref
import zlib
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np
import scipy.ndimage
from trimesh.caching import TrackedArray

from .context import ContextLostError, GLUnavailableError, create_context

__all__ = ["GLResources", "DrawingHalf", "MeshBuffers", "VolumeTexture", "Framebuffer", "Program", "content_key", "occupied_boxes",
           "shader_source"]

_log = logging.getLogger(__name__)

#: Multisamples per pixel for anti-aliased coverage (capped by the driver's GL_MAX_SAMPLES).
COVERAGE_SAMPLES = 16


def shader_source(name: str) -> str:
    """Text of the GLSL shader `name`, shipped in the package's ``shaders/`` folder."""
    resource = importlib.resources.files(__package__).joinpath("shaders", name)
    try:
        return resource.read_text()
    except OSError as exc:
        raise RuntimeError(f"cannot read shader {resource}: {exc}; reinstall drrreg (its shaders/ are package data)") from exc


# Content hashes of read-only arrays, which cannot change: id -> (weakref, hash).
_frozen_hashes: dict[int, tuple[weakref.ref, int]] = {}


def _frozen(a: np.ndarray) -> bool:
    """True when neither `a` nor any array it views can be written."""
    while isinstance(a, np.ndarray):
        if a.flags.writeable:
            return False
        a = a.base
    return True


def _array_hash(a) -> int:
    if isinstance(a, TrackedArray):  # trimesh keeps its hash, renewed when the array is edited
        return hash(a)
    a = np.asarray(a)
    cached = _frozen_hashes.get(id(a))
    if cached is not None and cached[0]() is a:
        return cached[1]
    value = zlib.crc32(np.ascontiguousarray(a).view(np.uint8).ravel())
    if _frozen(a):
        key = id(a)
        _frozen_hashes[key] = (weakref.ref(a, lambda _, k=key: _frozen_hashes.pop(k, None)), value)
    return value


def content_key(*arrays) -> tuple:
    """Cache key of the contents of `arrays`: each one's dtype, shape and a hash of its values.

    The hash of a trimesh array is trimesh's own (kept until the array is
    edited) and that of a read-only array is computed once; other arrays are
    hashed on every call.
    """
    return tuple((np.asarray(a).dtype.str, np.shape(a), _array_hash(a)) for a in arrays)


@dataclass(frozen=True)
class MeshBuffers:
    """A mesh's vertex array on the GPU and the bounds that set the depth range."""

    vao: int
    buffers: tuple[int, int]
    index_count: int
    centre_mm: np.ndarray  # bounding-box centre, mesh frame
    radius_mm: float  # bounding-sphere radius about the centre
    vertices: np.ndarray  # float64 (N, 3), for the exact near-plane check
    nbytes: int


@dataclass(frozen=True)
class VolumeTexture:
    """A volume's voxel values as an R32F 3D texture (trilinear, clamped to the edge) and its occupied boxes."""

    texture: int
    shape: tuple[int, int, int]  # (nk, nj, ni)
    vao: int  # the unit cube, instanced once per occupied box
    buffers: tuple[int, int]
    box_count: int
    nbytes: int


def occupied_boxes(values: np.ndarray, brick_voxels: int) -> tuple[np.ndarray, np.ndarray]:
    """Boxes, in texture coordinates, outside which trilinear sampling of `values` gives exactly 0.

    The volume's box is cut into bricks of ``brick_voxels`` voxels a side
    (each with its voxels' half-voxel surroundings); a brick is needed when a
    voxel in it or next to it (which interpolation reads) is not 0.  Each row
    of bricks along ``i`` gives one box, from its first to its last needed
    brick, and neighbouring rows along ``j`` with the same span are one box:
    few boxes to draw, tight along ``j`` and ``k``.

    Returns
    -------
    lo, hi : (n, 3) ndarray
        Low and high corners ``(x, y, z)`` = voxel axes ``(i, j, k)``, in
        [0, 1] (voxel ``i`` centre at ``(i + 0.5) / ni``).
    """
    b = int(brick_voxels)
    shape = np.array(values.shape)
    needed = scipy.ndimage.binary_dilation(values != 0, structure=np.ones((3, 3, 3), bool))
    bricks = -(-shape // b)
    padded = np.zeros(bricks * b, bool)
    padded[:shape[0], :shape[1], :shape[2]] = needed
    kept = padded.reshape(bricks[0], b, bricks[1], b, bricks[2], b).any(axis=(1, 3, 5))  # [kb, jb, ib]
    kb, jb = np.nonzero(kept.any(axis=2))
    if not len(kb):
        return np.zeros((0, 3)), np.zeros((0, 3))
    first = kept[kb, jb].argmax(axis=1)
    last = kept.shape[2] - 1 - kept[kb, jb, ::-1].argmax(axis=1)
    # Neighbouring rows (along j) spanning the same bricks along i make one box.
    order = np.lexsort((jb, last, first, kb))
    kb, jb, first, last = kb[order], jb[order], first[order], last[order]
    starts = np.ones(len(kb), bool)
    starts[1:] = (kb[1:] != kb[:-1]) | (first[1:] != first[:-1]) | (last[1:] != last[:-1]) | (jb[1:] != jb[:-1] + 1)
    begin = np.flatnonzero(starts)
    end = np.append(begin[1:], len(kb)) - 1
    size = shape[::-1]
    lo = np.column_stack([first[begin], jb[begin], kb[begin]]) * b
    hi = np.minimum(np.column_stack([last[begin], jb[end], kb[begin]]) * b + b, size)
    return lo / size, hi / size


# The unit cube's 12 triangles, wound counter-clockwise seen from outside.
_CUBE_CORNERS = np.array([
    [corner for corner in face]
    for face in (
        [(0, 0, 0), (0, 1, 0), (1, 1, 0), (0, 0, 0), (1, 1, 0), (1, 0, 0)],  # z = 0
        [(0, 0, 1), (1, 0, 1), (1, 1, 1), (0, 0, 1), (1, 1, 1), (0, 1, 1)],  # z = 1
        [(0, 0, 0), (1, 0, 0), (1, 0, 1), (0, 0, 0), (1, 0, 1), (0, 0, 1)],  # y = 0
        [(0, 1, 0), (0, 1, 1), (1, 1, 1), (0, 1, 0), (1, 1, 1), (1, 1, 0)],  # y = 1
        [(0, 0, 0), (0, 0, 1), (0, 1, 1), (0, 0, 0), (0, 1, 1), (0, 1, 0)],  # x = 0
        [(1, 0, 0), (1, 1, 0), (1, 1, 1), (1, 0, 0), (1, 1, 1), (1, 0, 1)],  # x = 1
    )
], dtype=np.float32).reshape(-1, 3)


@dataclass(frozen=True)
class Framebuffer:
    fbo: int
    resolve_fbo: int | None
    renderbuffers: tuple[int, ...]
    width: int
    height: int
    samples: int
    textures: tuple[int, ...] = ()  # colour attachments that shaders read (texture_framebuffer)


class Program:
    """A linked GL program and its uniform locations, looked up once each."""

    def __init__(self, gl, program: int):
        self._gl = gl
        self.id = program
        self._locations: dict[str, int] = {}

    def location(self, name: str) -> int:
        loc = self._locations.get(name)
        if loc is None:
            loc = self._locations[name] = self._gl.glGetUniformLocation(self.id, name)
        return loc


class GLResources:
    """An offscreen GL context with its programs, uploads, framebuffers and caches.

    Parameters
    ----------
    platform : {"egl", "osmesa"}, optional
        GL platform; see `drrreg.render.select_platform` for the default.
    max_framebuffer_px : int
        Largest framebuffer side used for tiling batches (capped by the driver).
    cache_mb : float
        GPU memory kept for meshes and volumes not used by the current draw;
        beyond it the least recently used are released.

    Notes
    -----
    A context belongs to the thread that made it; give each process of a pool
    its own.  If the context is lost during `run` (it cannot be made current, a
    GL or EGL call raises, or ``glGetError`` reports ``GL_CONTEXT_LOST``), the
    GPU objects that died with it are forgotten, a fresh context is created on
    the same platform, one WARNING is logged and the draw runs again; cached
    meshes and volumes re-upload on their next use.  If the retry fails too,
    `run` raises `GLUnavailableError` (chained to the first failure) and the
    resources are closed; it never retries more than once.
    """

    def __init__(self, platform: str | None = None, max_framebuffer_px: int = 4096, cache_mb: float = 1024.0):
        self._max_framebuffer_px = int(max_framebuffer_px)
        self._cache_bytes = int(cache_mb * 2**20)
        self._models: OrderedDict[tuple, MeshBuffers | VolumeTexture] = OrderedDict()  # least recently used first
        self._in_use: set[tuple] = set()  # keys the current draw holds: never released under it
        self._programs: dict[tuple[str, str], Program] = {}
        self._framebuffers: dict[tuple, Framebuffer] = {}
        self._read_buffers: dict[tuple, np.ndarray] = {}
        self.closed = True  # until a context exists, close() has nothing to release
        self._open(platform)

    def _open(self, platform: str | None) -> None:
        self._context = create_context(platform)
        self.platform = self._context.platform
        from OpenGL import GL
        from OpenGL.error import GLError  # EGLError is one too

        self.gl = GL
        self._lost_errors = (ContextLostError, GLError)
        self.max_framebuffer_px = int(min(self._max_framebuffer_px, GL.glGetIntegerv(GL.GL_MAX_RENDERBUFFER_SIZE)))
        self.coverage_samples = int(min(COVERAGE_SAMPLES, GL.glGetIntegerv(GL.GL_MAX_SAMPLES)))
        GL.glPixelStorei(GL.GL_PACK_ALIGNMENT, 1)
        GL.glPixelStorei(GL.GL_UNPACK_ALIGNMENT, 1)
        self.closed = False

    @property
    def context(self):
        """The current `drrreg.render.Context` (a new one after a recovery)."""
        return self._context

    @property
    def cached_models(self) -> int:
        """Meshes and volumes held on the GPU."""
        return len(self._models)

    @property
    def cached_framebuffers(self) -> int:
        return len(self._framebuffers)

    # --- running draws ----------------------------------------------------
    def run(self, draw, uploads: str):
        """Call ``draw()`` with the context current, recovering once from a lost context.

        `uploads` names what the draw uploads again after a recovery (e.g.
        ``"2 mesh(es)"``), for the warning.
        """
        if self.closed:
            raise RuntimeError("this Renderer is closed")
        try:
            return self._draw(draw)
        except self._lost_errors as lost:
            # Retry once on a fresh context, never in a loop: a context that dies
            # twice running points at the driver or the machine, not at this call.
            try:
                self._reset_context()
                result = self._draw(draw)
            except (GLUnavailableError, *self._lost_errors) as again:
                self._reset_context(recreate=False)
                raise GLUnavailableError(
                    f"the {self.platform} GL context died twice running (first {_describe(lost)}, then "
                    f"{_describe(again)}); this Renderer is closed. Check the GL driver "
                    "(`python -m drrreg.render --check`) and that the machine has free (GPU) memory") from lost
            _log.warning("drrreg: the GL context (%s) was lost (%s); recreated it, re-uploaded %s and "
                         "rendered again: results are unaffected", self.platform, _describe(lost), uploads)
            return result

    def _draw(self, draw):
        self._in_use.clear()
        try:
            self._context.make_current()
            return draw()
        finally:
            self._in_use.clear()

    def check_errors(self, what: str) -> None:
        """Raise if GL reports an error: `ContextLostError` for a lost context."""
        err = self.gl.glGetError()
        if err == self.gl.GL_CONTEXT_LOST:
            raise ContextLostError(f"{self.platform}: glGetError reports GL_CONTEXT_LOST while rendering {what}")
        if err != self.gl.GL_NO_ERROR:
            raise RuntimeError(f"{self.platform}: OpenGL error 0x{int(err):x} while rendering {what}")

    def _reset_context(self, recreate: bool = True) -> None:
        """Forget the GL objects of a lost context, destroy it and, if `recreate`, open a fresh one.

        They died with the context, so they are dropped without a GL call (on
        a dead context one may crash).
        """
        self._models.clear()
        self._framebuffers.clear()
        self._programs.clear()
        self.closed = True  # until a new context works, close() must not touch the dead one
        with contextlib.suppress(*self._lost_errors):  # a lost context may refuse to be destroyed: leak it
            self._context.release()
        if recreate:
            self._open(self.platform)

    # --- programs ---------------------------------------------------------
    def program(self, vert: str, frag: str) -> Program:
        """The program linking shaders `vert` and `frag` (file names in ``shaders/``), compiled once."""
        key = (vert, frag)
        cached = self._programs.get(key)
        if cached is not None:
            return cached
        GL = self.gl
        program = GL.glCreateProgram()
        shaders = []
        for name, stage in ((vert, GL.GL_VERTEX_SHADER), (frag, GL.GL_FRAGMENT_SHADER)):
            shader = GL.glCreateShader(stage)
            GL.glShaderSource(shader, shader_source(name))
            GL.glCompileShader(shader)
            if not GL.glGetShaderiv(shader, GL.GL_COMPILE_STATUS):
                raise RuntimeError(f"shader {name} does not compile: {GL.glGetShaderInfoLog(shader).decode()}")
            GL.glAttachShader(program, shader)
            shaders.append(shader)
        GL.glLinkProgram(program)
        if not GL.glGetProgramiv(program, GL.GL_LINK_STATUS):
            raise RuntimeError(f"shaders {vert} + {frag} do not link: {GL.glGetProgramInfoLog(program).decode()}")
        for shader in shaders:
            GL.glDeleteShader(shader)
        self._programs[key] = Program(GL, int(program))
        return self._programs[key]

    # --- meshes and volumes -----------------------------------------------
    def _cached(self, key: tuple):
        entry = self._models.get(key)
        if entry is not None:
            self._models.move_to_end(key)
            self._in_use.add(key)
        return entry

    def _store(self, key: tuple, entry) -> None:
        self._models[key] = entry
        self._in_use.add(key)
        budget = self._cache_bytes
        for old in list(self._models):
            if sum(e.nbytes for e in self._models.values()) <= budget:
                break
            if old not in self._in_use:
                self._release(old)

    def mesh_buffers(self, mesh) -> MeshBuffers:
        """`mesh`'s vertex and index buffers, uploaded on first use of its content.

        Raises
        ------
        ValueError
            If `mesh` is not a triangle mesh with finite vertices.
        """
        vertices, faces = getattr(mesh, "vertices", None), getattr(mesh, "faces", None)
        if vertices is None or faces is None:
            raise ValueError("mesh must be a triangle mesh (trimesh.Trimesh) with vertices (N, 3) and faces (M, 3)")
        key = ("mesh",) + content_key(vertices, faces)
        cached = self._cached(key)
        if cached is not None:
            return cached
        vertices = np.asarray(vertices, dtype=np.float64)
        faces = np.asarray(faces)
        if vertices.ndim != 2 or vertices.shape[1:] != (3,) or faces.ndim != 2 or faces.shape[1:] != (3,) or len(faces) == 0:
            raise ValueError("mesh must be a triangle mesh (trimesh.Trimesh) with vertices (N, 3) and faces (M, 3)")
        if not np.all(np.isfinite(vertices)):
            raise ValueError("mesh vertices contain NaN or infinite values")
        if faces.min() < 0 or faces.max() >= len(vertices):
            raise ValueError("mesh faces index vertices that do not exist")
        GL = self.gl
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
        entry = MeshBuffers(int(vao), (int(vbo), int(ebo)), int(faces.size), centre, radius, vertices,
                            12 * len(vertices) + 4 * faces.size)
        self._store(key, entry)
        return entry

    def volume_texture(self, values, brick_voxels: int) -> VolumeTexture:
        """A ``(nk, nj, ni)`` float32 array as an R32F 3D texture with its occupied bricks, uploaded once per content.

        Texel ``(i, j, k)`` holds ``values[k, j, i]``; sampling is trilinear
        and clamps to the edge texels.  The boxes (`occupied_boxes`) are an
        instanced unit cube: vertex attribute 0 the corner, 1 and 2 each
        box's low and high texture coordinates.
        """
        key = ("volume", int(brick_voxels)) + content_key(values)
        cached = self._cached(key)
        if cached is not None:
            return cached
        data = np.ascontiguousarray(values, dtype=np.float32)
        lo, hi = occupied_boxes(data, brick_voxels)
        GL = self.gl
        texture = GL.glGenTextures(1)
        GL.glBindTexture(GL.GL_TEXTURE_3D, texture)
        for name, value in ((GL.GL_TEXTURE_MIN_FILTER, GL.GL_LINEAR), (GL.GL_TEXTURE_MAG_FILTER, GL.GL_LINEAR),
                            (GL.GL_TEXTURE_WRAP_S, GL.GL_CLAMP_TO_EDGE), (GL.GL_TEXTURE_WRAP_T, GL.GL_CLAMP_TO_EDGE),
                            (GL.GL_TEXTURE_WRAP_R, GL.GL_CLAMP_TO_EDGE), (GL.GL_TEXTURE_MAX_LEVEL, 0)):
            GL.glTexParameteri(GL.GL_TEXTURE_3D, name, value)
        nk, nj, ni = data.shape
        GL.glTexImage3D(GL.GL_TEXTURE_3D, 0, GL.GL_R32F, ni, nj, nk, 0, GL.GL_RED, GL.GL_FLOAT, data)
        GL.glBindTexture(GL.GL_TEXTURE_3D, 0)
        vao = GL.glGenVertexArrays(1)
        corners_vbo, bricks_vbo = GL.glGenBuffers(2)
        GL.glBindVertexArray(vao)
        GL.glBindBuffer(GL.GL_ARRAY_BUFFER, corners_vbo)
        GL.glBufferData(GL.GL_ARRAY_BUFFER, _CUBE_CORNERS, GL.GL_STATIC_DRAW)
        GL.glEnableVertexAttribArray(0)
        GL.glVertexAttribPointer(0, 3, GL.GL_FLOAT, GL.GL_FALSE, 0, None)
        GL.glBindBuffer(GL.GL_ARRAY_BUFFER, bricks_vbo)
        bricks = np.ascontiguousarray(np.hstack([lo, hi]), dtype=np.float32)
        GL.glBufferData(GL.GL_ARRAY_BUFFER, bricks if len(bricks) else np.zeros((1, 6), np.float32), GL.GL_STATIC_DRAW)
        for attribute, offset in ((1, 0), (2, 12)):
            GL.glEnableVertexAttribArray(attribute)
            GL.glVertexAttribPointer(attribute, 3, GL.GL_FLOAT, GL.GL_FALSE, 24, ctypes.c_void_p(offset))
            GL.glVertexAttribDivisor(attribute, 1)
        GL.glBindVertexArray(0)
        entry = VolumeTexture(int(texture), (nk, nj, ni), int(vao), (int(corners_vbo), int(bricks_vbo)), len(bricks),
                              data.nbytes + bricks.nbytes)
        self._store(key, entry)
        return entry

    def _release(self, key: tuple) -> None:
        entry = self._models.pop(key, None)
        if entry is None or self.closed:
            return
        self._context.make_current()
        self.gl.glDeleteVertexArrays(1, [entry.vao])
        self.gl.glDeleteBuffers(2, list(entry.buffers))
        if isinstance(entry, VolumeTexture):
            self.gl.glDeleteTextures(1, [entry.texture])

    def forget(self, model) -> None:
        """Release the GPU copy of a mesh (or of a volume's voxel array) now rather than when evicted."""
        if hasattr(model, "vertices") and hasattr(model, "faces"):
            self._release(("mesh",) + content_key(model.vertices, model.faces))
            return
        values = content_key(model)
        for key in [k for k in self._models if k[0] == "volume" and k[2:] == values]:
            self._release(key)

    # --- framebuffers -----------------------------------------------------
    def framebuffer(self, color_format: str, width: int, height: int, samples: int = 0) -> Framebuffer:
        """A framebuffer with one red channel (``"r8"`` or ``"r32f"``) and a depth buffer, made once per size."""
        key = (color_format, samples, width, height)
        if key in self._framebuffers:
            return self._framebuffers[key]
        GL = self.gl
        internal = {"r8": GL.GL_R8, "r32f": GL.GL_R32F}[color_format]
        fbo = GL.glGenFramebuffers(1)
        GL.glBindFramebuffer(GL.GL_FRAMEBUFFER, fbo)
        color, depth = GL.glGenRenderbuffers(2)
        GL.glBindRenderbuffer(GL.GL_RENDERBUFFER, color)
        GL.glRenderbufferStorageMultisample(GL.GL_RENDERBUFFER, samples, internal, width, height)
        GL.glFramebufferRenderbuffer(GL.GL_FRAMEBUFFER, GL.GL_COLOR_ATTACHMENT0, GL.GL_RENDERBUFFER, color)
        GL.glBindRenderbuffer(GL.GL_RENDERBUFFER, depth)
        GL.glRenderbufferStorageMultisample(GL.GL_RENDERBUFFER, samples, GL.GL_DEPTH_COMPONENT24, width, height)
        GL.glFramebufferRenderbuffer(GL.GL_FRAMEBUFFER, GL.GL_DEPTH_ATTACHMENT, GL.GL_RENDERBUFFER, depth)
        self._check_framebuffer(width, height)
        renderbuffers = [int(color), int(depth)]
        resolve = None
        if samples:
            # Resolving averages the samples: the covered fraction, in steps of
            # 1/samples, which 8 bits hold exactly enough.
            resolve = GL.glGenFramebuffers(1)
            GL.glBindFramebuffer(GL.GL_FRAMEBUFFER, resolve)
            resolved = GL.glGenRenderbuffers(1)
            GL.glBindRenderbuffer(GL.GL_RENDERBUFFER, resolved)
            GL.glRenderbufferStorage(GL.GL_RENDERBUFFER, internal, width, height)
            GL.glFramebufferRenderbuffer(GL.GL_FRAMEBUFFER, GL.GL_COLOR_ATTACHMENT0, GL.GL_RENDERBUFFER, resolved)
            self._check_framebuffer(width, height)
            renderbuffers.append(int(resolved))
            resolve = int(resolve)
        target = Framebuffer(int(fbo), resolve, tuple(renderbuffers), width, height, samples)
        self._framebuffers[key] = target
        return target

    def texture_framebuffer(self, width: int, height: int, attachments: int) -> Framebuffer:
        """A framebuffer of `attachments` R32F textures (nearest), for a later pass to read; made once per size."""
        key = ("textures", attachments, width, height)
        if key in self._framebuffers:
            return self._framebuffers[key]
        GL = self.gl
        fbo = GL.glGenFramebuffers(1)
        GL.glBindFramebuffer(GL.GL_FRAMEBUFFER, fbo)
        textures = np.atleast_1d(GL.glGenTextures(attachments))
        for i, texture in enumerate(textures):
            GL.glBindTexture(GL.GL_TEXTURE_2D, texture)
            GL.glTexImage2D(GL.GL_TEXTURE_2D, 0, GL.GL_R32F, width, height, 0, GL.GL_RED, GL.GL_FLOAT, None)
            for name, value in ((GL.GL_TEXTURE_MIN_FILTER, GL.GL_NEAREST), (GL.GL_TEXTURE_MAG_FILTER, GL.GL_NEAREST),
                                (GL.GL_TEXTURE_MAX_LEVEL, 0)):
                GL.glTexParameteri(GL.GL_TEXTURE_2D, name, value)
            GL.glFramebufferTexture2D(GL.GL_FRAMEBUFFER, GL.GL_COLOR_ATTACHMENT0 + i, GL.GL_TEXTURE_2D, texture, 0)
        GL.glBindTexture(GL.GL_TEXTURE_2D, 0)
        GL.glDrawBuffers(attachments, [GL.GL_COLOR_ATTACHMENT0 + i for i in range(attachments)])
        self._check_framebuffer(width, height)
        target = Framebuffer(int(fbo), None, (), width, height, 0, tuple(int(t) for t in textures))
        self._framebuffers[key] = target
        return target

    def _check_framebuffer(self, width, height) -> None:
        GL = self.gl
        status = GL.glCheckFramebufferStatus(GL.GL_FRAMEBUFFER)
        if status != GL.GL_FRAMEBUFFER_COMPLETE:
            raise RuntimeError(f"{self.platform}: cannot create a {width}x{height} framebuffer (status 0x{int(status):x})")

    def read_tiles(self, target: Framebuffer, dtype, count: int, cols: int, w: int, h: int) -> np.ndarray:
        """The first `count` ``h x w`` tiles of `target`'s red channel (row-major tiles, `cols` a row).

        The array returned is a view of a read-back buffer reused by the next
        read of the same size: copy it before reading again.
        """
        GL = self.gl
        rows_used = -(-count // cols)
        width = target.width if rows_used > 1 else min(count, cols) * w
        height = rows_used * h
        if target.resolve_fbo is not None:
            GL.glBindFramebuffer(GL.GL_READ_FRAMEBUFFER, target.fbo)
            GL.glBindFramebuffer(GL.GL_DRAW_FRAMEBUFFER, target.resolve_fbo)
            GL.glBlitFramebuffer(0, 0, width, height, 0, 0, width, height, GL.GL_COLOR_BUFFER_BIT, GL.GL_NEAREST)
            GL.glBindFramebuffer(GL.GL_READ_FRAMEBUFFER, target.resolve_fbo)
        else:
            GL.glBindFramebuffer(GL.GL_READ_FRAMEBUFFER, target.fbo)
        dtype = np.dtype(dtype)
        gl_type = GL.GL_UNSIGNED_BYTE if dtype == np.uint8 else GL.GL_FLOAT
        key = (dtype.str, height, width)
        buffer = self._read_buffers.get(key)
        if buffer is None:
            buffer = self._read_buffers[key] = np.empty((height, width), dtype=dtype)
        GL.glReadPixels(0, 0, width, height, GL.GL_RED, gl_type, buffer)
        return buffer.reshape(rows_used, h, width // w, w).transpose(0, 2, 1, 3).reshape(-1, h, w)[:count]

    # --- lifetime ---------------------------------------------------------
    def close(self) -> None:
        """Release every GPU object and the context (idempotent)."""
        if self.closed:
            return
        self._context.make_current()
        GL = self.gl
        for key in list(self._models):
            self._release(key)
        for target in self._framebuffers.values():
            GL.glDeleteFramebuffers(1, [target.fbo] + ([target.resolve_fbo] if target.resolve_fbo else []))
            if target.renderbuffers:
                GL.glDeleteRenderbuffers(len(target.renderbuffers), list(target.renderbuffers))
            if target.textures:
                GL.glDeleteTextures(len(target.textures), list(target.textures))
        for program in self._programs.values():
            GL.glDeleteProgram(program.id)
        self._framebuffers.clear()
        self._programs.clear()
        self.closed = True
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



class DrawingHalf:
    """What the drawing halves (`Renderer`, `VolumeRenderer`) share: `GLResources` they own or borrow.

    Given ``resources`` (another renderer's), they draw on its context and
    caches, and `close` leaves them to their owner; otherwise they make their
    own on `platform`.
    """

    def __init__(self, platform: str | None = None, max_framebuffer_px: int = 4096,
                 resources: GLResources | None = None):
        self._owns_resources = resources is None
        self.resources = GLResources(platform, max_framebuffer_px) if resources is None else resources

    @property
    def platform(self) -> str:
        return self.resources.platform

    def close(self) -> None:
        """Release GPU resources and the GL context (idempotent); shared resources stay with their owner."""
        if self._owns_resources:
            self.resources.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

def _describe(exc: BaseException) -> str:
    """An exception on one line (PyOpenGL's errors print over several)."""
    name, text = type(exc).__name__, " ".join(str(exc).split())
    return text if text.startswith(name) else f"{name}: {text}" if text else name
