"""Offscreen OpenGL rendering of posed meshes through virtual fluoroscopes.

`Renderer` is the drawing half: it draws with drrreg's own GLSL shaders into
framebuffers of a `drrreg.render.GLResources` (a headless EGL or OSMesa
context, see `drrreg.render.context`, with its uploads and caches).  Kinds of
image:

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
size) are drawn in one call as tiles of one framebuffer and read back at once
(`drrreg.render.views`).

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

import numpy as np

from ..checks import plain
from ..errors import GeometryError
from ..pose import transform_points
from .resources import DrawingHalf, GLResources
from .views import clip_from_camera, draw_tiles, pose_batch, view_list

__all__ = ["KINDS", "Renderer"]

KINDS = ("silhouette", "coverage", "depth", "path_length")

# Fragment shader, framebuffer format and clear value of each kind.
_FRAGMENT = {"silhouette": "silhouette.frag", "coverage": "silhouette.frag", "depth": "depth.frag",
             "path_length": "path_length.frag"}
_FORMAT = {"silhouette": "r8", "coverage": "r8", "depth": "r32f", "path_length": "r32f"}


class Renderer(DrawingHalf):
    """Headless renderer of meshes through fluoroscopes; one GL context, reused.

    Parameters
    ----------
    platform : {"egl", "osmesa"}, optional
        GL platform; see `drrreg.render.select_platform` for the default.
    max_framebuffer_px : int
        Largest framebuffer side used for tiling batches.
    resources : GLResources, optional
        Share another renderer's context and caches (its ``resources``)
        instead of creating a context; `platform` and `max_framebuffer_px`
        are then ignored, and `close` leaves them to their owner.

    Notes
    -----
    Meshes are uploaded to the GPU on first use and cached by their content
    (vertices and faces): equal meshes upload once, a trimesh edited in place
    uploads again, and the least recently used are released beyond the
    resources' memory budget (`forget` releases one at once).  Use the
    renderer as a context manager, or call `close`, to release the GL context.
    A renderer belongs to the thread that made it; give each process of a pool
    its own.

    If the GL context is lost during a render (it cannot be made current, a
    GL or EGL call raises, or ``glGetError`` reports ``GL_CONTEXT_LOST``), the
    renderer drops the GPU objects that died with it, creates a fresh context
    on the same platform, logs one WARNING on the ``drrreg.render.resources``
    logger and renders again: the result is the same image, and cached meshes
    re-upload on their next use.  If that retry fails too, `render` raises
    `drrreg.render.GLUnavailableError` (chained to the first failure) and the
    renderer is closed; it never retries more than once.
    """

    def __init__(self, platform: str | None = None, max_framebuffer_px: int = 4096,
                 resources: GLResources | None = None):
        super().__init__(platform, max_framebuffer_px, resources)

    @property
    def coverage_samples(self) -> int:
        """Multisamples per pixel of the "coverage" kind."""
        return self.resources.coverage_samples

    def forget(self, mesh) -> None:
        """Release the GPU copy of `mesh` now."""
        self.resources.forget(mesh)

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
        if self.resources.closed:
            raise RuntimeError("this Renderer is closed")
        if kind not in KINDS:
            raise ValueError(f"unknown render kind {kind!r}: use one of {', '.join(KINDS)}")
        views, single_view = view_list(fluoroscope)
        mesh_list = [meshes] if hasattr(meshes, "vertices") else list(meshes)
        if not mesh_list:
            raise ValueError("no mesh to render")
        poses, batched = pose_batch(world_from_mesh, len(mesh_list))
        weights = _attenuations(attenuation, len(mesh_list))
        images = self.resources.run(lambda: self._draw(views, mesh_list, poses, weights, kind),
                                    f"{len(mesh_list)} mesh(es)")
        images = images.reshape((len(poses), len(views)) + images.shape[1:])
        if single_view:
            images = images[:, 0]
        return images if batched else images[0]

    def _draw(self, views, mesh_list, poses, weights, kind) -> np.ndarray:
        res = self.resources
        GL = res.gl
        gpu = [res.mesh_buffers(m) for m in mesh_list]
        program = res.program("mesh.vert", _FRAGMENT[kind])
        GL.glUseProgram(program.id)
        GL.glFrontFace(GL.GL_CW)
        blend = kind == "path_length"
        (GL.glEnable if blend else GL.glDisable)(GL.GL_BLEND)
        (GL.glEnable if kind == "depth" else GL.glDisable)(GL.GL_DEPTH_TEST)
        # A closed mesh's outline and nearest surface are made of front faces
        # only; the path length needs the back faces too.
        (GL.glDisable if blend else GL.glEnable)(GL.GL_CULL_FACE)
        GL.glCullFace(GL.GL_BACK)
        if blend:
            GL.glBlendFunc(GL.GL_ONE, GL.GL_ONE)
        (GL.glEnable if kind == "coverage" else GL.glDisable)(GL.GL_MULTISAMPLE)
        GL.glDepthFunc(GL.GL_LESS)
        loc = {name: program.location(name) for name in
               ("camera_from_mesh", "clip_from_camera", "perspective", "attenuation", "reference_mm")}

        def draw_tile(index: int, x0: int, y0: int) -> None:
            b, v = divmod(index, len(views))
            view = views[v]
            camera_from_meshes = [view.camera_from_world @ pose for pose in poses[b]]
            near, far = _depth_range(view, gpu, camera_from_meshes)
            perspective = view.projection == "perspective"
            GL.glUniformMatrix4fv(loc["clip_from_camera"], 1, GL.GL_TRUE,
                                  clip_from_camera(view, near, far).astype(np.float32))
            GL.glUniform1i(loc["perspective"], int(perspective))
            for mesh, camera_from_mesh, weight in zip(gpu, camera_from_meshes, weights):
                GL.glUniformMatrix4fv(loc["camera_from_mesh"], 1, GL.GL_TRUE, camera_from_mesh.astype(np.float32))
                if blend:
                    centre = transform_points(camera_from_mesh, mesh.centre_mm)
                    GL.glUniform1f(loc["attenuation"], weight)
                    GL.glUniform1f(loc["reference_mm"], np.linalg.norm(centre) if perspective else centre[2])
                GL.glBindVertexArray(mesh.vao)
                GL.glDrawElements(GL.GL_TRIANGLES, mesh.index_count, GL.GL_UNSIGNED_INT, None)

        samples = res.coverage_samples if kind == "coverage" else 0
        read_dtype = np.uint8 if _FORMAT[kind] == "r8" else np.float32
        out = draw_tiles(res, _FORMAT[kind], samples, views[0].image_size_px, len(poses) * len(views),
                         np.nan if kind == "depth" else 0.0, draw_tile, read_dtype)
        GL.glBindVertexArray(0)
        res.check_errors(repr(kind))
        if kind == "silhouette":
            # R8 stores 1.0 as 255; the silhouette is binary, so map it to 0/1.
            return np.minimum(out, 1).view(bool)
        if kind == "coverage":
            return out * np.float32(1 / 255)
        return out



def _attenuations(attenuation, mesh_count: int) -> np.ndarray:
    weights = np.ones(mesh_count) if attenuation is None else np.broadcast_to(np.asarray(attenuation, dtype=float), (mesh_count,))
    if not np.all(np.isfinite(weights)) or np.any(weights < 0):
        raise ValueError(f"attenuation must be finite and non-negative, got {plain(attenuation)}")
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
            raise GeometryError("a mesh reaches behind the X-ray source (source-frame z <= 0): "
                             "check world_from_mesh and world_from_source")
        near = 0.5 * z_min
    return near, far
