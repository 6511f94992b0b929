"""Overlay pictures of a registration, for a person to check it.

As in the thesis's figures: target silhouette in blue, the projection of the
registered mesh in red, their overlap in green; both outlines drawn as lines
over the grey image when there is one.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["overlay_image", "write_overlay"]

BLUE, RED, GREEN = (0, 90, 255), (255, 40, 40), (40, 200, 40)  # RGB


def _grey(image, shape) -> np.ndarray:
    if image is None:
        return np.zeros(shape + (3,), dtype=np.float32)
    img = np.asarray(image, dtype=np.float32)
    lo, hi = np.nanpercentile(img, [1, 99]) if img.size else (0, 1)
    img = np.clip((img - lo) / (hi - lo if hi > lo else 1.0), 0, 1)
    return np.repeat(img[..., None], 3, axis=2)


def overlay_image(target_mask, projection_mask, image=None, target_outline=None, projection_outline=None,
                  alpha: float = 0.45) -> np.ndarray:
    """RGB uint8 overlay, shape (height, width, 3).

    Parameters
    ----------
    target_mask, projection_mask : (h, w) bool arrays or None
        Filled regions: target blue, projection red, both green.
    image : (h, w) array, optional
        Grey background (contrast-stretched to its 1st-99th percentiles).
    target_outline, projection_outline : (N, 2) array or list of them, optional
        Outline pieces in (u, v) pixels, drawn as closed 1-pixel lines (blue,
        red) over everything.
    """
    import cv2

    shape = np.shape(target_mask if target_mask is not None else projection_mask)
    rgb = _grey(image, tuple(shape)) * 255
    t = np.zeros(shape, bool) if target_mask is None else np.asarray(target_mask, bool)
    p = np.zeros(shape, bool) if projection_mask is None else np.asarray(projection_mask, bool)
    for region, colour in ((t & ~p, BLUE), (p & ~t, RED), (t & p, GREEN)):
        rgb[region] = (1 - alpha) * rgb[region] + alpha * np.asarray(colour, np.float32)
    out = np.ascontiguousarray(np.clip(rgb, 0, 255).astype(np.uint8))
    for outline, colour in ((target_outline, BLUE), (projection_outline, RED)):
        pieces = [] if outline is None else [outline] if isinstance(outline, np.ndarray) else list(outline)
        # 4 fractional bits: cv2 draws at sub-pixel positions (pixel centres at integers, as drrreg's).
        pts = [np.round(np.asarray(c, dtype=float) * 16).astype(np.int32).reshape(-1, 1, 2) for c in pieces if len(c)]
        if pts:
            cv2.polylines(out, pts, True, colour, 1, cv2.LINE_AA, shift=4)
    return out


def write_overlay(path, *args, **kwargs) -> Path:
    """Write `overlay_image` as a PNG; returns the path."""
    import cv2

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), overlay_image(*args, **kwargs)[..., ::-1]):
        raise OSError(f"cannot write {path}")
    return path
