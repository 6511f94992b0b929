"""What every drawing half shares: views and poses checked, the exact pixel projection, tiled batches.

The projection is exact: a point that `fluoroscope.project` puts at pixel
``(u, v)`` is rasterised at that pixel centre, for perspective and
orthographic fluoroscopes alike.  Many poses (and views of the same image
size) are drawn in one call as tiles of one framebuffer and read back at once.
"""

from __future__ import annotations

import numpy as np

__all__ = ["clip_from_camera", "view_list", "pose_batch", "draw_tiles"]


def clip_from_camera(fluoroscope, near: float, far: float) -> np.ndarray:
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


def view_list(fluoroscope) -> tuple[list, bool]:
    """The views to render as a list, and whether a single fluoroscope was given.

    Raises
    ------
    ValueError
        If an item is not a fluoroscope, or the views differ in image size.
    """
    single = hasattr(fluoroscope, "image_size_px")
    views = [fluoroscope] if single else list(fluoroscope)
    if not views or not all(hasattr(v, "image_size_px") and hasattr(v, "camera_from_world") for v in views):
        raise ValueError("fluoroscope must be a PerspectiveFluoroscope/OrthographicFluoroscope or a sequence of them")
    if any(v.image_size_px != views[0].image_size_px for v in views):
        raise ValueError("views rendered together must share one image size; render them separately")
    return views, single


def pose_batch(world_from_mesh, model_count: int) -> tuple[np.ndarray, bool]:
    """Poses as ``(B, M, 4, 4)`` and whether a batch axis was given."""
    poses = np.asarray(world_from_mesh, dtype=np.float64)
    expected = "(4, 4) or (B, 4, 4)" if model_count == 1 else f"({model_count}, 4, 4) or (B, {model_count}, 4, 4)"
    if poses.shape[-2:] != (4, 4):
        raise ValueError(f"world_from_mesh must have shape {expected}, got {poses.shape}")
    if model_count == 1 and poses.ndim in (2, 3):
        batched = poses.ndim == 3
        poses = poses.reshape(-1, 1, 4, 4)
    elif model_count > 1 and poses.ndim in (3, 4) and poses.shape[-3] == model_count:
        batched = poses.ndim == 4
        poses = poses.reshape(-1, model_count, 4, 4)
    else:
        raise ValueError(f"world_from_mesh must have shape {expected}, got {poses.shape}")
    if not np.all(np.isfinite(poses)):
        raise ValueError("world_from_mesh contains NaN or infinite values")
    return poses, batched


def draw_tiles(resources, color_format: str, samples: int, size, tile_count: int, clear_value: float,
               draw_tile, read_dtype) -> np.ndarray:
    """Draw `tile_count` tiles of ``size = (w, h)`` pixels, as many per framebuffer pass as fit.

    ``draw_tile(index, x0, y0)`` draws tile `index` into the viewport set for
    it, whose lower-left corner is window pixel ``(x0, y0)``; the tiles come
    back as ``(tile_count, h, w)`` of `read_dtype`.
    """
    GL = resources.gl
    w, h = size
    cols = max(1, min(tile_count, resources.max_framebuffer_px // w))
    rows = max(1, min(-(-tile_count // cols), resources.max_framebuffer_px // h))
    per_pass = cols * rows
    target = resources.framebuffer(color_format, cols * w, rows * h, samples)
    out = np.empty((tile_count, h, w), dtype=read_dtype)
    for start in range(0, tile_count, per_pass):
        count = min(per_pass, tile_count - start)
        GL.glBindFramebuffer(GL.GL_FRAMEBUFFER, target.fbo)
        GL.glViewport(0, 0, target.width, target.height)
        GL.glClearColor(clear_value, 0.0, 0.0, 0.0)
        GL.glClearDepth(1.0)
        GL.glClear(GL.GL_COLOR_BUFFER_BIT | GL.GL_DEPTH_BUFFER_BIT)
        for i in range(count):
            x0, y0 = (i % cols) * w, (i // cols) * h
            GL.glViewport(x0, y0, w, h)
            draw_tile(start + i, x0, y0)
        out[start:start + count] = resources.read_tiles(target, read_dtype, count, cols, w, h)
    return out
