"""Segmenting a bone in a fluoroscopic image inside a region of interest.

Real images need an outline before the outline objectives can run (the
thesis used active contours inside a manual ROI).  `segment_bone` offers
scikit-image's morphological Chan-Vese (region-based: bone vs. its
surroundings), the morphological geodesic active contour (edge-based) and a
three-class Otsu threshold (a baseline, and Chan-Vese's start), each restricted to the ROI, returning the
connected region at the ROI's seed point.  Where another bone overlaps, the
outline is wrong there: fit it with a robust loss (``objective_options`` of
`drrreg.registration.RegistrationSettings`, e.g. ``{"contour_distance":
{"loss": "truncated", "scale_px": 3}}``) so that those pieces do not pull.
"""

from __future__ import annotations

import numpy as np

from .checks import plain
from .errors import InputError
from .features import mask_from_outline

__all__ = ["METHODS", "roi_from_box", "roi_from_polygon", "segment_bone"]

METHODS = ("chan_vese", "geodesic", "otsu")


def roi_from_box(image_size_px, box) -> np.ndarray:
    """Mask of the pixels whose centres lie in ``(u_min, v_min, u_max, v_max)``."""
    w, h = image_size_px
    u0, v0, u1, v1 = (float(b) for b in box)
    if not (u1 > u0 and v1 > v0):
        raise ValueError(f"ROI box must have u_max > u_min and v_max > v_min, got {plain(box)}")
    v, u = np.mgrid[0:h, 0:w]
    roi = (u >= u0) & (u <= u1) & (v >= v0) & (v <= v1)
    if not roi.any():
        raise ValueError(f"ROI box {plain(box)} contains no pixel of the {w}x{h} image")
    return roi


def roi_from_polygon(image_size_px, points) -> np.ndarray:
    """Mask of the pixels whose centres lie inside a polygon of (u, v) points."""
    roi = mask_from_outline(np.asarray(points, dtype=float), image_size_px)
    if not roi.any():
        raise ValueError("the ROI polygon contains no pixel centre")
    return roi


def _normalised(image, roi) -> np.ndarray:
    img = np.asarray(image, dtype=np.float64)
    if img.ndim != 2:
        raise ValueError(f"image must be 2-D (height, width), got shape {img.shape}")
    if not roi.any():
        raise InputError("the ROI holds no pixel: give a ROI mask with nonzero pixels inside the image")
    if not np.all(np.isfinite(img[roi])):
        raise ValueError("the image has NaN or infinite values inside the ROI")
    if img[roi].min() == img[roi].max():
        raise InputError(f"the image is uniform (every pixel {img[roi].min():g}) inside the ROI: there is no bone "
                         "to segment; check the image and the ROI")
    lo, hi = np.percentile(img[roi], [1, 99])
    return np.clip((img - lo) / (hi - lo if hi > lo else 1.0), 0, 1)


def segment_bone(image, roi, method: str = "chan_vese", polarity: str = "dark", seed_uv=None,
                 iterations: int = 150, smoothing: int = 2) -> np.ndarray:
    """Mask of the bone inside `roi`.

    Parameters
    ----------
    image : (h, w) array
        Grey fluoroscopic image (any range).
    roi : (h, w) bool array
        Where the bone of interest is (see `roi_from_box`, `roi_from_polygon`).
    method : {"chan_vese", "geodesic", "otsu"}
    polarity : {"dark", "bright"}
        Whether the bone is darker (fluoroscopy) or brighter than its surroundings.
    seed_uv : (u, v), optional
        A pixel inside the bone; the connected region there is returned
        (default: the region with most pixels in the ROI).
    iterations, smoothing : int
        Of the active contours.

    Returns
    -------
    mask : (h, w) bool, False outside the ROI.
    """
    from scipy import ndimage
    from skimage import filters, segmentation

    roi = np.asarray(roi, dtype=bool)
    if roi.shape != np.shape(image):
        raise ValueError(f"roi shape {roi.shape} differs from the image's {np.shape(image)}")
    if method not in METHODS:
        raise ValueError(f"unknown segmentation method {method!r}: use one of {', '.join(METHODS)}")
    if polarity not in ("dark", "bright"):
        raise ValueError(f"polarity must be 'dark' or 'bright', got {polarity!r}")
    img = _normalised(image, roi)
    if polarity == "dark":
        img = 1.0 - img
    rows, cols = np.nonzero(roi)
    box = (slice(rows.min(), rows.max() + 1), slice(cols.min(), cols.max() + 1))
    sub, sub_roi = img[box], roi[box]
    # Three classes (background, overlapping soft tissue or bone, the bone itself):
    # two would lump a neighbouring bone's shadow in with the bone.
    values = sub[sub_roi]
    threshold = (filters.threshold_multiotsu(values, classes=3)[-1] if len(np.unique(values)) > 2
                 else filters.threshold_otsu(values))
    if method == "otsu":
        inside = sub > threshold
    elif method == "chan_vese":
        init = sub > threshold
        inside = segmentation.morphological_chan_vese(sub, iterations, init_level_set=init, smoothing=smoothing) > 0
    else:
        edges = segmentation.inverse_gaussian_gradient(sub)
        inside = segmentation.morphological_geodesic_active_contour(
            edges, iterations, init_level_set=sub_roi.astype(np.int8), smoothing=smoothing, balloon=-1) > 0
    inside &= sub_roi
    labels, count = ndimage.label(inside)
    if count == 0:
        raise ValueError(f"{method}: no bone found in the ROI; check the ROI and the polarity ({polarity!r})")
    if seed_uv is not None:
        u, v = (int(round(c)) for c in seed_uv)
        keep = labels[v - box[0].start, u - box[1].start] if box[0].start <= v < box[0].stop and \
            box[1].start <= u < box[1].stop else 0
        if keep == 0:
            raise ValueError(f"the seed point {plain(tuple(seed_uv))} is not inside a segmented region")
    else:
        keep = 1 + int(np.argmax(ndimage.sum_labels(inside, labels, range(1, count + 1))))
    mask = np.zeros(np.shape(image), dtype=bool)
    mask[box] = ndimage.binary_fill_holes(labels == keep)
    return mask
