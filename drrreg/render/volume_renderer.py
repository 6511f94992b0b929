"""Ray-marched DRRs of CT volumes through fluoroscopes, in GL: the drawing half for volumes.

`VolumeRenderer` integrates each pixel ray's attenuation through posed
`drrreg.volume.Volume` s, exactly along the rays `fluoroscope.rays` defines
(perspective: from the source through the pixel centre; orthographic: the
whole line through the pixel centre along the projection direction):

``"line_integral"``
    float32, dimensionless ``sum over volumes of integral mu dl`` (mu in 1/mm,
    l in mm); 0 where a ray misses every volume.
``"intensity"``
    `beer_lambert` of the line integral: ``exp(-L)`` (``polarity="dark"``,
    bone dark) or ``1 - exp(-L)`` (``"bright"``).

The attenuation follows `drrreg.volume`'s convention: trilinear between voxel
centres, clamped to the edge value up to half a voxel beyond them, 0 outside
that box.  The volume is a 3D texture (R32F, trilinear, clamped to the edge)
uploaded once per content, with the boxes outside which its attenuation is
exactly 0 (rows of bricks of `BRICK_VOXELS` voxels, `occupied_boxes`).  Each
volume is drawn in two passes: the boxes' faces give every pixel ray's entry
into and exit from them (``volume_bounds.frag``, min-blended), then the
volume's box, back faces only, marches each ray once between the two
(``volume_line_integral.frag``) in cells of ``step_voxels`` times the
smallest voxel size that move with the volume (as the CPU reference's, so a
DRR changes continuously with the pose), each sampled at its midpoint.  So
the air around a cropped bone costs no samples.  Volumes add up (additive
blending), each with its own pose; poses and views are batched as tiles like
the mesh renders.

Examples
--------
>>> from drrreg.fluoroscope import PerspectiveFluoroscope
>>> from drrreg.pose import world_from_mesh
>>> from drrreg.volume import Volume
>>> cube = Volume(np.full((20, 20, 20), 0.02, np.float32), np.eye(4))  # 1 mm voxels, 0.02/mm
>>> renderer = VolumeRenderer()                                           # doctest: +SKIP
>>> fluoro = PerspectiveFluoroscope(1000.0, 0.5, (64, 64), principal_point_px=(9.0, 9.0))
>>> pose = world_from_mesh([0, 0, 0], [-9.5, -9.5, 700.0])               # box centred on the central ray
>>> image = renderer.render(fluoro, cube, pose)                          # doctest: +SKIP
>>> round(float(image[9, 9]), 3)                                          # 0.02/mm * 20 mm  # doctest: +SKIP
0.4
"""

from __future__ import annotations

import numpy as np

from ..checks import plain
from ..errors import GeometryError, InputError
from ..volume import Volume
from .intensity import beer_lambert
from .resources import DrawingHalf, GLResources
from .views import clip_from_camera, pose_batch, view_list

__all__ = ["VOLUME_KINDS", "VolumeRenderer", "texture_from_voxel"]

VOLUME_KINDS = ("line_integral", "intensity")

#: Default brick side, voxels: small enough to bound a cropped bone tightly, large enough
#: that its boxes are quick to draw (4 was the fastest of 2, 4, 8 on the wrist radius).
BRICK_VOXELS = 4


def texture_from_voxel(shape) -> np.ndarray:
    """4x4 map from voxel indices ``(i, j, k)`` to 3D texture coordinates, for ``shape = (nk, nj, ni)``.

    Voxel centre ``i`` lands on texel centre ``(i + 0.5) / ni``, so the
    volume's box ``[-0.5, n - 0.5]`` is ``[0, 1]`` on every axis.
    """
    size = np.array(shape[::-1], dtype=float)
    T = np.diag(np.append(1.0 / size, 1.0))
    T[:3, 3] = 0.5 / size
    return T


def _check_volume(volume, index: int):
    """The (voxels, mesh_from_voxel) of a `Volume` (which validated them when it was made)."""
    if not isinstance(volume, Volume):
        raise InputError(f"volumes[{index}] must be a drrreg.volume.Volume, got {type(volume).__name__}")
    return volume.attenuation_per_mm, volume.mesh_from_voxel


class VolumeRenderer(DrawingHalf):
    """Headless ray marcher of CT volumes through fluoroscopes; one GL context, reused.

    Parameters
    ----------
    platform : {"egl", "osmesa"}, optional
        GL platform; see `drrreg.render.select_platform` for the default.
    max_framebuffer_px : int
        Largest framebuffer side used for tiling batches.
    resources : GLResources, optional
        Share a context and its caches, e.g. a mesh `Renderer`'s
        ``resources``; `close` then leaves them to their owner.
    brick_voxels : int
        Side of the bricks whose empty ones are skipped.

    Notes
    -----
    Voxel values upload once per content (a hash of the array, computed once
    for a read-only array, on every render for a writable one) and stay
    cached within the resources' memory budget.  Recovery from a lost context
    is that of `GLResources.run`.
    """

    def __init__(self, platform: str | None = None, max_framebuffer_px: int = 4096,
                 resources: GLResources | None = None, brick_voxels: int = BRICK_VOXELS):
        if int(brick_voxels) < 1:
            raise InputError(f"brick_voxels must be a positive whole number, got {plain(brick_voxels)}")
        super().__init__(platform, max_framebuffer_px, resources)
        self.brick_voxels = int(brick_voxels)

    def render(self, fluoroscope, volumes, world_from_mesh, kind: str = "line_integral", polarity: str = "dark",
               step_voxels: float = 0.5) -> np.ndarray:
        """Render posed volumes through one or several fluoroscopes.

        Parameters
        ----------
        fluoroscope : fluoroscope, sequence of fluoroscopes, or dict name -> fluoroscope
            Several views must share one image size; a dict gives a dict of images.
        volumes : Volume or sequence of M volumes
        world_from_mesh : ndarray
            ``(4, 4)`` or a batch ``(B, 4, 4)`` for one volume; ``(M, 4, 4)``
            or ``(B, M, 4, 4)`` for M volumes: the poses of their mm frames.
        kind : {"line_integral", "intensity"}
        polarity : {"dark", "bright"}
            For ``"intensity"``: see `beer_lambert`.
        step_voxels : float
            Step along a ray, as a fraction of the smallest voxel size.

        Returns
        -------
        images : ndarray or dict
            float32, shape ``[B,] [V,] height, width`` as `Renderer.render`.

        Raises
        ------
        InputError
            For a malformed volume or an unknown kind.
        GeometryError
            If a volume's box reaches behind an X-ray source.
        """
        if isinstance(fluoroscope, dict):
            images = self.render(list(fluoroscope.values()), volumes, world_from_mesh, kind, polarity, step_voxels)
            return {name: images[..., i, :, :] for i, name in enumerate(fluoroscope)}
        if self.resources.closed:
            raise RuntimeError("this VolumeRenderer is closed")
        if kind not in VOLUME_KINDS:
            raise InputError(f"unknown volume render kind {kind!r}: use one of {', '.join(VOLUME_KINDS)}")
        if kind == "intensity" and polarity not in ("dark", "bright"):
            raise InputError(f"polarity must be 'dark' or 'bright', got {polarity!r}")
        if not (np.isfinite(step_voxels) and 0 < step_voxels <= 1):
            raise InputError(f"step_voxels must be in (0, 1], got {plain(step_voxels)}")
        views, single_view = view_list(fluoroscope)
        volume_list = [volumes] if isinstance(volumes, Volume) else list(volumes)
        if not volume_list:
            raise InputError("no volume to render")
        checked = [_check_volume(v, i) for i, v in enumerate(volume_list)]
        poses, batched = pose_batch(world_from_mesh, len(volume_list))
        images = self.resources.run(lambda: self._draw(views, checked, poses, float(step_voxels)),
                                    f"{len(volume_list)} volume(s)")
        images = images.reshape((len(poses), len(views)) + images.shape[1:])
        if single_view:
            images = images[:, 0]
        if kind == "intensity":
            images = beer_lambert(images, 1.0, polarity)
        return images if batched else images[0]

    def _draw(self, views, checked, poses, step_voxels: float) -> np.ndarray:
        res = self.resources
        GL = res.gl
        gpu = [res.volume_texture(values, self.brick_voxels) for values, _ in checked]
        mesh_from_texture = [M @ np.linalg.inv(texture_from_voxel(values.shape)) for values, M in checked]
        step_mm = [step_voxels * float(np.linalg.norm(M[:3, :3], axis=0).min()) for _, M in checked]
        bounds = res.program("volume.vert", "volume_bounds.frag")
        march = res.program("volume.vert", "volume_line_integral.frag")
        names = ("clip_from_texture", "camera_z_from_texture", "whole_box", "origin_from_pixel", "direction_from_pixel",
                 "camera_direction_from_pixel", "tile_origin", "step_mm", "attenuation_per_mm", "entry_t",
                 "minus_exit_t")
        loc = {program: {name: program.location(name) for name in names} for program in (bounds, march)}
        GL.glUseProgram(march.id)
        for unit, name in enumerate(("attenuation_per_mm", "entry_t", "minus_exit_t")):
            GL.glUniform1i(loc[march][name], unit)
        GL.glDisable(GL.GL_DEPTH_TEST)
        GL.glDisable(GL.GL_MULTISAMPLE)
        GL.glEnable(GL.GL_BLEND)

        w, h = views[0].image_size_px
        tile_count = len(poses) * len(views)
        cols = max(1, min(tile_count, res.max_framebuffer_px // w))
        rows = max(1, min(-(-tile_count // cols), res.max_framebuffer_px // h))
        per_pass = cols * rows
        target = res.framebuffer("r32f", cols * w, rows * h)
        bounds_target = res.texture_framebuffer(cols * w, rows * h, 2)
        out = np.empty((tile_count, h, w), dtype=np.float32)
        # Per tile: each volume's box and its uniforms, in texture coordinates.
        tiles = []
        for index in range(tile_count):
            b, v = divmod(index, len(views))
            view = views[v]
            camera_from_textures = [view.camera_from_world @ pose @ T for pose, T in zip(poses[b], mesh_from_texture)]
            clip = clip_from_camera(view, *_depth_range(view, camera_from_textures))
            origin_cam, direction_cam = _camera_ray_from_pixel(view)
            per_volume = []
            for camera_from_texture in camera_from_textures:
                texture_from_camera = np.linalg.inv(camera_from_texture)
                R, t = texture_from_camera[:3, :3], texture_from_camera[:3, 3]
                per_volume.append({
                    "clip_from_texture": (clip @ camera_from_texture).astype(np.float32),
                    "camera_z_from_texture": camera_from_texture[2].astype(np.float32),
                    "origin_from_pixel": (R @ origin_cam + np.outer(t, (0.0, 0.0, 1.0))).astype(np.float32),
                    "direction_from_pixel": (R @ direction_cam).astype(np.float32),
                    # Rasterised winding follows the map's handedness: a mirror swaps front and back faces.
                    "front_face": GL.GL_CW if np.linalg.det(camera_from_texture[:3, :3]) > 0 else GL.GL_CCW,
                })
            tiles.append((direction_cam.astype(np.float32), per_volume))

        def set_box(program, uniforms) -> None:
            GL.glUniformMatrix4fv(loc[program]["clip_from_texture"], 1, GL.GL_TRUE, uniforms["clip_from_texture"])
            GL.glUniform4fv(loc[program]["camera_z_from_texture"], 1, uniforms["camera_z_from_texture"])

        for start in range(0, tile_count, per_pass):
            count = min(per_pass, tile_count - start)
            GL.glBindFramebuffer(GL.GL_FRAMEBUFFER, target.fbo)
            GL.glViewport(0, 0, target.width, target.height)
            GL.glClearColor(0.0, 0.0, 0.0, 0.0)
            GL.glClear(GL.GL_COLOR_BUFFER_BIT)
            for m, volume in enumerate(gpu):
                if not volume.box_count:
                    continue
                # Pass 1: entry and exit of the occupied boxes, every tile.
                GL.glBindFramebuffer(GL.GL_FRAMEBUFFER, bounds_target.fbo)
                GL.glViewport(0, 0, target.width, target.height)
                for attachment in (0, 1):
                    GL.glClearBufferfv(GL.GL_COLOR, attachment, _FAR)
                GL.glUseProgram(bounds.id)
                GL.glUniform1i(loc[bounds]["whole_box"], 0)
                GL.glDisable(GL.GL_CULL_FACE)
                GL.glBlendEquation(GL.GL_MIN)
                GL.glBindVertexArray(volume.vao)
                for i in range(count):
                    GL.glViewport((i % cols) * w, (i // cols) * h, w, h)
                    set_box(bounds, tiles[start + i][1][m])
                    GL.glDrawArraysInstanced(GL.GL_TRIANGLES, 0, 36, volume.box_count)
                # Pass 2: march between them, adding up into the image.
                GL.glBindFramebuffer(GL.GL_FRAMEBUFFER, target.fbo)
                GL.glUseProgram(march.id)
                GL.glUniform1i(loc[march]["whole_box"], 1)
                GL.glUniform1f(loc[march]["step_mm"], step_mm[m])
                GL.glEnable(GL.GL_CULL_FACE)
                GL.glCullFace(GL.GL_FRONT)  # back faces only: one fragment per pixel the box covers
                GL.glBlendEquation(GL.GL_FUNC_ADD)
                GL.glBlendFunc(GL.GL_ONE, GL.GL_ONE)
                for unit, texture in enumerate((volume.texture,) + bounds_target.textures):
                    GL.glActiveTexture(GL.GL_TEXTURE0 + unit)
                    GL.glBindTexture(GL.GL_TEXTURE_3D if unit == 0 else GL.GL_TEXTURE_2D, texture)
                for i in range(count):
                    x0, y0 = (i % cols) * w, (i // cols) * h
                    GL.glViewport(x0, y0, w, h)
                    direction_cam, per_volume = tiles[start + i]
                    uniforms = per_volume[m]
                    set_box(march, uniforms)
                    GL.glUniform2f(loc[march]["tile_origin"], float(x0), float(y0))
                    GL.glUniformMatrix3fv(loc[march]["camera_direction_from_pixel"], 1, GL.GL_TRUE, direction_cam)
                    GL.glUniformMatrix3fv(loc[march]["origin_from_pixel"], 1, GL.GL_TRUE, uniforms["origin_from_pixel"])
                    GL.glUniformMatrix3fv(loc[march]["direction_from_pixel"], 1, GL.GL_TRUE,
                                          uniforms["direction_from_pixel"])
                    GL.glFrontFace(uniforms["front_face"])
                    GL.glDrawArrays(GL.GL_TRIANGLES, 0, 36)
                for unit in (2, 1, 0):
                    GL.glActiveTexture(GL.GL_TEXTURE0 + unit)
                    GL.glBindTexture(GL.GL_TEXTURE_3D if unit == 0 else GL.GL_TEXTURE_2D, 0)
            out[start:start + count] = res.read_tiles(target, np.float32, count, cols, w, h)
        GL.glBindVertexArray(0)
        GL.glBlendEquation(GL.GL_FUNC_ADD)
        GL.glFrontFace(GL.GL_CW)
        GL.glCullFace(GL.GL_BACK)
        res.check_errors("'line_integral'")
        return out



def _camera_ray_from_pixel(view) -> tuple[np.ndarray, np.ndarray]:
    """3x3 maps from ``(u, v, 1)`` to the pixel ray's origin and direction in the camera frame.

    The direction's length is the mm travelled per unit of the ray parameter.
    """
    if view.projection == "perspective":
        return np.zeros((3, 3)), np.linalg.inv(view.pixel_from_camera)
    su, sv = view.pixel_spacing_mm
    cx, cy = view.principal_point_px
    origin = np.array([[su, 0.0, -cx * su], [0.0, sv, -cy * sv], [0.0, 0.0, 0.0]])
    return origin, np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 1.0]])


# Cleared entry and minus exit: no box on the ray (a huge float, not inf, for any driver).
_FAR = np.array([3e38, 0.0, 0.0, 0.0], dtype=np.float32)

_UNIT_CORNERS = np.array([[x, y, z, 1.0] for x in (0, 1) for y in (0, 1) for z in (0, 1)])


def _depth_range(view, camera_from_textures) -> tuple[float, float]:
    """Near and far clip distances (camera z, mm) enclosing every volume's box."""
    z = np.concatenate([_UNIT_CORNERS @ T[2] for T in camera_from_textures])
    if view.projection == "perspective" and z.min() <= 0:
        raise GeometryError("a volume's box reaches behind the X-ray source (source-frame z <= 0): "
                            "check world_from_mesh and world_from_source")
    margin = 1.0 + 1e-3 * np.abs(z).max()
    near, far = z.min() - margin, z.max() + margin
    if view.projection == "perspective":
        near = max(near, 0.5 * z.min())
    return float(near), float(far)
