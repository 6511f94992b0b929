"""Objective functions comparing renders of the bone with the target images (thesis 3.2.2).

Every objective takes a `ViewTarget` (what is known about one view, made once
by `make_target`) and one render of the current pose for that view, and
returns a finite float to minimise:

=======================  ============  =====================================================
name                     render        value (0 at a perfect match)
=======================  ============  =====================================================
``distance``             coverage      thesis eq. 11: mean squared outline distance, px^2
``symmetric_distance``   coverage      eq. 11 both ways (render->target + target->render)
``contour_distance``     contour       target outline -> the mesh's projected contour edges, px^2
``area``                 coverage      thesis eq. 10, ``((I - Ref) / Ref)^2``
``iou``                  coverage      ``1 - I / U`` (soft Jaccard)
``dice``                 coverage      ``1 - 2 I / (A + Ref)`` (soft Dice)
``inertia``              coverage      thesis eqs. 3-9 + centroid term
``contour_area``         outline       ``area`` of the exact outline (smooth in the pose)
``contour_iou``          outline       ``iou`` of the exact outline
``contour_inertia``      outline       ``inertia`` of the exact outline
``ncc``                  path_length   ``1 - NCC`` with the grey image, in [0, 2]
``gradient_correlation`` path_length   ``1 - GC`` (Penney et al. 1998), in [0, 2]
=======================  ============  =====================================================

Renders
-------
``coverage``
    float image in [0, 1] of shape (height, width): fraction of each pixel
    covered by the projected bone (anti-aliased silhouette); a bool mask is
    accepted.
``path_length``
    float image: mm of bone along each pixel's ray (DRR-like).
``contour``
    (K, 2, 2) array of the projected contour edges of the mesh
    (`drrreg.contour.projected_contour`), exact to sub-pixel precision.
``outline``
    (P, 2, 2) array of the pieces of the contour that bound the silhouette,
    oriented around it (`drrreg.contour.silhouette_outline`).

Outlines of renders are the 0.5 iso-line of the coverage, by marching squares
(`drrreg.features.level_crossings`), sub-pixel accurate for anti-aliased
renders.  Areas are in pixels and use the coverage, so they vary smoothly
with sub-pixel motion.

Silhouettes that leave the view
-------------------------------
If the rendered silhouette is *empty* (no pixel with coverage > 0.5), or
*leaves the view* (coverage > 1e-3 on the outermost row or column of a side
of the image that the target itself does not touch), the objective is not
computed and a penalty is returned instead::

    penalty = bound * (PENALTY_OFFSET + u),     PENALTY_OFFSET = 2,

where ``bound`` is an upper bound of the objective over silhouettes inside
the view (``w^2 + h^2`` for ``distance``, twice that for
``symmetric_distance``, 1 for ``area``, ``iou`` and ``dice``, ``Ref^2`` for
the thesis form of ``area``, 2 for ``ncc`` and ``gradient_correlation``, see
`inertia` for its bound), so that a penalty always exceeds every in-view
value, and ``u`` in [0, 1] still tells the optimiser which way to go back:
the fraction of the target area the render does not cover, ``1 - I / Ref``
(1 for an empty render, so an empty render is the worst case, ``3 * bound``).
For the path-length objectives ``u`` is half the correlation loss, or 1 if
the render is empty in the ROI.  Sides the target touches (a bone that runs
out of the image, e.g. the humeral shaft) are *open*: the render may cross
them freely, and outline points on them are not compared.  A target with
only a grey image has all sides open.  The exact-outline objectives
(``contour_area``, ``contour_iou``, ``contour_inertia``) share the bounds of
their pixel twins, penalise an outline that leaves the image on any side
(``I`` then from the exact overlap), and refuse targets with open sides.

Bad inputs (a render of the wrong size, NaN in a render, an objective that
the target cannot support, unknown names) raise `ValueError` saying what to
fix.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from . import features as F
from .contour import SegmentRows, cut_at_crossings, cut_into_pieces, winding_number

__all__ = [
    "ViewTarget",
    "make_target",
    "distance",
    "symmetric_distance",
    "contour_distance",
    "contour_residuals",
    "area",
    "iou_loss",
    "dice_loss",
    "inertia",
    "inertia_terms",
    "contour_area",
    "contour_iou",
    "contour_inertia",
    "ncc",
    "gradient_correlation",
    "OBJECTIVES",
    "RENDER_KIND",
    "LOSSES",
    "SIDES",
    "PENALTY_OFFSET",
    "evaluate",
]

SIDES = ("left", "right", "top", "bottom")
PENALTY_OFFSET = 2.0
OUTLINE_STEP_PX = 0.25  # spacing of the densified target outline (KD-tree)
_LEVEL = 0.5
_BORDER_EPS = 1e-3  # coverage above which a border pixel counts as touched
_PATH_EPS_MM = 1e-6  # path length above which a pixel counts as bone
_POLARITIES = {"dark": -1.0, "bright": 1.0}
_SHIFT = np.array([1.234e-7, 2.718e-7])  # px, generic: off every line of the outlines' edges


# --------------------------------------------------------------------------
# targets
# --------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class _Intensity:
    """Grey-image data precomputed for `ncc` and `gradient_correlation`."""

    box: tuple  # slices of the ROI's bounding box
    inner: np.ndarray | None  # ROI inside the box (None: the whole box)
    grad_box: tuple  # box grown by one pixel (for 3x3 gradients)
    grad_inner: tuple  # slices of `box` inside `grad_box`
    image_n: np.ndarray | None  # zero-mean, unit-norm image samples
    gu_n: np.ndarray | None  # same for the Sobel gradients along u and v
    gv_n: np.ndarray | None


@dataclass(frozen=True, eq=False)
class ViewTarget:
    """What the objectives need to know about one view, precomputed once by `make_target`.

    Attributes
    ----------
    image_size_px : (int, int)
        Width and height of the view's images.
    coverage : (h, w) float32 array or None
        Target silhouette as coverage in [0, 1] (a mask as 0/1, an outline
        anti-aliased by 4x4 supersampling, or the block mean of a finer level).
    mask : (h, w) bool array or None
        Target silhouette as a mask (pixel centres inside the outline, or
        ``coverage >= 0.5``).
    contours : tuple of (N_i, 2) arrays
        Closed outline pieces ``(u, v)``, sub-pixel.
    outline : (N, 2) array
        The pieces concatenated.
    tree : scipy.spatial.cKDTree or None
        KD-tree of the outline resampled every `OUTLINE_STEP_PX` px, without
        the parts on open sides (outside the pixel centres' box).
    outline_1px : (M, 2) array
        The same outline resampled every pixel (for ``symmetric_distance``).
    area_px : float
        Target area ``Ref``, pixels (sum of the coverage).
    inertia : (eigenvalues, eigenvectors, centroid) or None
        Of the outline as a uniform line density (`drrreg.features.segment_inertia`).
    image : (h, w) float32 array or None
        Grey target image.
    roi : (h, w) bool array or None
        Pixels compared by the intensity objectives (None: all).
    polarity : str
        ``"dark"`` (bone darker than background) or ``"bright"``.
    open_sides : frozenset of str
        Sides (`SIDES`) the render may cross without penalty.
    """

    image_size_px: tuple[int, int]
    coverage: np.ndarray | None
    mask: np.ndarray | None
    contours: tuple
    outline: np.ndarray
    tree: cKDTree | None
    outline_1px: np.ndarray
    area_px: float
    inertia: tuple | None
    image: np.ndarray | None
    roi: np.ndarray | None
    polarity: str
    open_sides: frozenset
    _support: tuple | None = field(default=None, repr=False)  # slices of the target's nonzero coverage
    _intensity: _Intensity | None = field(default=None, repr=False)

    @functools.cached_property
    def _polygon(self) -> tuple[np.ndarray, SegmentRows]:
        """The outline's edges (K, 2, 2) with the silhouette on their left, and their `SegmentRows`.

        For the exact-outline objectives; made on first use.
        """
        polygon = _oriented_polygon(self.contours, self.coverage)
        return polygon, SegmentRows(polygon)

    @property
    def has_silhouette(self) -> bool:
        """Whether a mask or outline was given (needed by the coverage objectives)."""
        return self.coverage is not None

    def downsampled(self, factor: int) -> "ViewTarget":
        """The target at a coarser level of the image pyramid.

        Images are cropped to multiples of `factor` and block-averaged
        (`drrreg.features.downsample_image`): the mask becomes a coverage
        image, the grey image its block mean, and the ROI keeps the coarse
        pixels at least half inside it.  Outline coordinates are mapped with
        ``(p + 0.5) / factor - 0.5``.  The size is ``image_size_px // factor``,
        that of ``fluoroscope.downsampled(factor)``.  Open sides are kept (and
        sides the coarse target touches are added).
        """
        f = F._factor(factor, self.image_size_px[::-1])
        if f == 1:
            return self
        w, h = self.image_size_px
        size = (w // f, h // f)
        cov = None if self.coverage is None else F.downsample_image(self.coverage, f)
        contours = [F.downsample_points(c, f) for c in self.contours]
        image = None if self.image is None else F.downsample_image(self.image, f)
        roi = None
        if self.roi is not None:
            frac = F.downsample_image(self.roi, f)
            roi = frac >= 0.5 if np.any(frac >= 0.5) else frac > 0
        return _build(size, cov, None, contours, image, roi, self.polarity, set(self.open_sides) | _touched_sides(cov))


def _touched_sides(cov) -> set:
    if cov is None:
        return set(SIDES)
    edges = {"left": cov[:, 0], "right": cov[:, -1], "top": cov[0, :], "bottom": cov[-1, :]}
    return {s for s, e in edges.items() if e.max() > _BORDER_EPS}


def _check_shape(arr, size, name) -> None:
    w, h = size
    if arr.ndim != 2:
        raise ValueError(f"{name} must be a 2-D (height, width) image, got shape {arr.shape}")
    if arr.shape != (h, w):
        hint = " (it looks transposed: arrays are indexed [row, column] = [v, u])" if arr.shape == (w, h) else ""
        raise ValueError(
            f"{name} has shape {arr.shape} (height, width) but image_size_px is ({w}, {h}) (width, height), "
            f"so shape ({h}, {w}) is expected{hint}; fix image_size_px or the image, or use "
            f"target.downsampled(factor) for a coarser pyramid level")


def _numeric(arr, name) -> np.ndarray:
    if arr.dtype != bool and not np.issubdtype(arr.dtype, np.number):
        raise ValueError(f"{name} must be boolean or numeric, got dtype {arr.dtype}")
    return arr


def make_target(image_size_px, mask=None, outline=None, image=None, roi=None, polarity: str = "dark",
                open_sides=None) -> ViewTarget:
    """Precompute what the objectives need for one view.

    Parameters
    ----------
    image_size_px : (int, int)
        Width and height of the view (the fluoroscope's ``image_size_px``).
    mask : (h, w) array_like, optional
        Target silhouette: bool, or numbers with nonzero = inside, or floats in
        [0, 1] taken as coverage.
    outline : (N, 2) array_like or list of them, optional
        Target outline, ``(u, v)`` pixel coordinates of a closed polygon (or
        several pieces, even-odd rule).  Without a mask, the mask is filled
        from it (pixel centres inside) and the coverage by 4x4 supersampling;
        without an outline, it is the 0.5 iso-line of the mask.
    image : (h, w) array_like, optional
        Grey fluoroscopy image, for ``ncc`` and ``gradient_correlation``.
    roi : (h, w) bool array_like or (u_min, v_min, u_max, v_max), optional
        Region compared by the intensity objectives: a mask, or the box of
        pixel centres with ``u_min <= u <= u_max`` and ``v_min <= v <= v_max``.
        The whole image by default.
    polarity : {"dark", "bright"}
        How bone appears in `image`: ``"dark"`` (raw fluoroscopy, low
        intensity ``exp(-mu L)`` behind bone) compares the image with
        ``-path_length``, ``"bright"`` (inverted display) with ``+path_length``.
    open_sides : iterable of {"left", "right", "top", "bottom"}, optional
        Image sides the bone may cross; by default those the target or its
        ROI touches (all four for a target with only a grey image).

    Returns
    -------
    ViewTarget

    Raises
    ------
    ValueError
        If nothing is given, shapes do not match `image_size_px`, values are
        NaN, the silhouette is empty, or an option is unknown.
    """
    size = F._size(image_size_px)
    w, h = size
    if mask is None and outline is None and image is None:
        raise ValueError("make_target needs a mask, an outline or an image")
    if polarity not in _POLARITIES:
        raise ValueError(f"polarity must be one of {sorted(_POLARITIES)}, got {polarity!r}")
    cov = bin_mask = None
    if mask is not None:
        m = _numeric(np.asarray(mask), "mask")
        _check_shape(m, size, "mask")
        if m.dtype != bool and not np.all(np.isfinite(m)):
            raise ValueError("mask contains NaN or infinite values")
        if m.dtype == bool:
            cov = m.astype(np.float32)
        elif np.issubdtype(m.dtype, np.floating) and m.min() >= 0 and m.max() <= 1:
            cov = m.astype(np.float32)
        else:
            cov = (m != 0).astype(np.float32)
    pieces = None
    if outline is not None:
        pieces = F._polygon_pieces(outline)
        if sum(len(p) for p in pieces) < 3 or any(len(p) < 3 for p in pieces):
            raise ValueError("an outline needs at least 3 points per piece")
        if cov is None:
            cov = F.coverage_from_outline(pieces, size, supersample=4)
            bin_mask = F.mask_from_outline(pieces, size)
    img = None
    if image is not None:
        img = _numeric(np.asarray(image), "image")
        _check_shape(img, size, "image")
        img = img.astype(np.float32)
        if not np.all(np.isfinite(img)):
            raise ValueError("image contains NaN or infinite values")
    roi_mask = _roi_mask(roi, size)
    if open_sides is None:
        # A segmentation may stop short of the border its ROI reaches: the bone may go on there.
        sides = _touched_sides(cov) | (_touched_sides(roi_mask) if roi_mask is not None else set())
    else:
        sides = {open_sides} if isinstance(open_sides, str) else set(open_sides)
        if not sides <= set(SIDES):
            raise ValueError(f"open_sides must be among {SIDES}, got {sorted(sides - set(SIDES))}")
    return _build(size, cov, bin_mask, pieces, img, roi_mask, polarity, sides)


def _roi_mask(roi, size):
    if roi is None:
        return None
    w, h = size
    arr = np.asarray(roi)
    if arr.shape == (4,) and arr.dtype != bool:
        u0, v0, u1, v1 = (float(x) for x in arr)
        m = np.zeros((h, w), bool)
        c0, c1 = max(math.ceil(u0), 0), min(math.floor(u1), w - 1)
        r0, r1 = max(math.ceil(v0), 0), min(math.floor(v1), h - 1)
        if c1 >= c0 and r1 >= r0:
            m[r0:r1 + 1, c0:c1 + 1] = True
    else:
        _check_shape(arr, size, "roi")
        m = arr.astype(bool)
    if not m.any():
        raise ValueError(f"roi {roi if arr.shape == (4,) else 'mask'} contains no pixel of the {w}x{h} image")
    return m


def _build(size, cov, bin_mask, pieces, img, roi, polarity, sides) -> ViewTarget:
    w, h = size
    contours, outline, tree, outline_1px, area_px, inert, support = (), np.zeros((0, 2)), None, np.zeros((0, 2)), 0.0, None, None
    if cov is not None:
        area_px = float(cov.sum(dtype=np.float64))
        if not area_px > 0:
            raise ValueError(
                f"the target silhouette is empty in the {w}x{h} image: check the mask, or that the outline is in "
                f"pixel coordinates (u = column, v = row) of this image")
        if bin_mask is None:
            bin_mask = cov >= _LEVEL
        if pieces is None:
            pieces = F.outline_contours(cov, _LEVEL)
        contours = tuple(np.asarray(p, dtype=float) for p in pieces)
        outline = np.concatenate(contours) if contours else np.zeros((0, 2))
        fine = _inside_box(np.concatenate([F.resample_polyline(c, OUTLINE_STEP_PX) for c in contours]), size)
        if len(fine) == 0:
            raise ValueError("the target outline lies entirely on the image border or outside it")
        tree = cKDTree(fine)
        outline_1px = _inside_box(np.concatenate([F.resample_polyline(c, 1.0) for c in contours]), size)
        p0 = np.concatenate(contours)
        p1 = np.concatenate([np.roll(c, -1, axis=0) for c in contours])
        keep = _in_box(p0, size) & _in_box(p1, size)
        if np.any(keep):
            inert = F.segment_inertia(p0[keep], p1[keep], normalise=True)
        r0, r1, c0, c1 = F._nonzero_bbox(cov > 0)
        support = (slice(r0, r1), slice(c0, c1))
    intensity = None if img is None else _intensity(img, roi)
    return ViewTarget(
        image_size_px=size, coverage=cov, mask=bin_mask, contours=contours, outline=outline, tree=tree,
        outline_1px=outline_1px, area_px=area_px, inertia=inert, image=img, roi=roi, polarity=polarity,
        open_sides=frozenset(sides), _support=support, _intensity=intensity)


def _oriented_polygon(contours, cov) -> np.ndarray:
    """The closed outline pieces as edges (K, 2, 2), each piece turned to have the silhouette on its left.

    Pieces are resampled every pixel at most (chords of an outline whose
    radius of curvature is 10 px or more stray by 0.01 px or less).
    """
    from scipy.ndimage import map_coordinates

    edges = []
    for c in contours:
        c = F.resample_polyline(c, 1.0)
        e = np.stack([c, np.roll(c, -1, axis=0)], axis=1)
        d = e[:, 1] - e[:, 0]
        k = int(np.argmax(np.hypot(*d.T)))
        left = e[k].mean(axis=0) + 0.5 * np.array([-d[k, 1], d[k, 0]]) / np.hypot(*d[k])
        right = 2 * e[k].mean(axis=0) - left
        covered = map_coordinates(cov, [[left[1], right[1]], [left[0], right[0]]], order=1, mode="constant")
        edges.append(e if covered[0] > covered[1] else e[::-1, ::-1])
    return np.concatenate(edges)


def _in_box(p, size):
    w, h = size
    tol = 1e-9
    return (p[:, 0] >= -tol) & (p[:, 0] <= w - 1 + tol) & (p[:, 1] >= -tol) & (p[:, 1] <= h - 1 + tol)


def _inside_box(p, size):
    return p[_in_box(p, size)]


def _dot(a, b) -> float:
    # not `a @ b`: a BLAS call, whose threads cost milliseconds on a busy machine
    return float(np.multiply(a, b).sum())


def _unit(x):
    x = x.astype(np.float64) - x.mean(dtype=np.float64)
    n = math.sqrt(_dot(x, x))
    return x / n if n > 1e-12 * max(1.0, np.abs(x).max()) and n > 0 else None


def _intensity(img, roi) -> _Intensity:
    h, w = img.shape
    if roi is None:
        r0, r1, c0, c1, inner = 0, h, 0, w, None
    else:
        r0, r1, c0, c1 = F._nonzero_bbox(roi)
        inner = roi[r0:r1, c0:c1]
        inner = None if inner.all() else inner.copy()
    box = (slice(r0, r1), slice(c0, c1))
    g0, g1, gc0, gc1 = max(r0 - 1, 0), min(r1 + 1, h), max(c0 - 1, 0), min(c1 + 1, w)
    grad_box = (slice(g0, g1), slice(gc0, gc1))
    grad_inner = (slice(r0 - g0, r1 - g0), slice(c0 - gc0, c1 - gc0))
    gu, gv = _sobel(img[grad_box])
    pick = (lambda a: a.ravel()) if inner is None else (lambda a: a[inner])
    return _Intensity(box, inner, grad_box, grad_inner, _unit(pick(img[box])),
                      _unit(pick(gu[grad_inner])), _unit(pick(gv[grad_inner])))


try:  # OpenCV's Sobel is several times faster than scipy's
    import cv2

    def _sobel(a):
        a = np.ascontiguousarray(a, dtype=np.float32)
        return (cv2.Sobel(a, cv2.CV_32F, 1, 0, ksize=3, borderType=cv2.BORDER_REFLECT_101),
                cv2.Sobel(a, cv2.CV_32F, 0, 1, ksize=3, borderType=cv2.BORDER_REFLECT_101))
except ImportError:  # pragma: no cover
    from scipy import ndimage

    def _sobel(a):
        a = np.asarray(a, dtype=np.float32)
        return ndimage.sobel(a, axis=1, mode="mirror"), ndimage.sobel(a, axis=0, mode="mirror")


# --------------------------------------------------------------------------
# renders and the view test
# --------------------------------------------------------------------------
def _render(target: ViewTarget, arr, kind: str) -> np.ndarray:
    a = _numeric(np.asarray(arr), kind)
    _check_shape(a, target.image_size_px, f"the {kind} render")
    return a


def _need_silhouette(target: ViewTarget, name: str) -> None:
    if not target.has_silhouette:
        raise ValueError(f"objective {name!r} needs a target mask or outline; this target has only a grey image")


@dataclass
class _View:
    ok: bool
    above: np.ndarray | None = None
    bbox: tuple | None = None


def _view(target: ViewTarget, cov: np.ndarray) -> _View:
    """Whether the silhouette is non-empty and stays inside the view (on the closed sides)."""
    if cov.dtype != bool and not math.isfinite(float(cov.sum(dtype=np.float64))):
        raise ValueError("the coverage render contains NaN or infinite values")
    above = cov > _LEVEL
    bbox = F._nonzero_bbox(above)
    if bbox is None:
        return _View(False)
    closed = set(SIDES) - target.open_sides
    if closed:
        edges = {"left": cov[:, 0], "right": cov[:, -1], "top": cov[0, :], "bottom": cov[-1, :]}
        if any(edges[s].max() > _BORDER_EPS for s in closed):
            return _View(False)
    return _View(True, above, F._grow_bbox(bbox, cov.shape))


def _intersection(target: ViewTarget, cov: np.ndarray) -> float:
    """Soft intersection ``I = sum(min(coverage, target coverage))``, pixels."""
    sl = target._support
    c = cov[sl]
    if c.dtype == bool:
        return float(target.coverage[sl][c].sum(dtype=np.float64))
    return float(np.minimum(c, target.coverage[sl]).sum(dtype=np.float64))


def _penalty(target: ViewTarget, cov: np.ndarray, bound: float) -> float:
    """``bound * (PENALTY_OFFSET + u)``, ``u = 1 - I / Ref``: see the module docstring."""
    u = 1.0 - _intersection(target, cov) / target.area_px
    return float(bound * (PENALTY_OFFSET + min(max(u, 0.0), 1.0)))


def _finite(value: float, target: ViewTarget, cov: np.ndarray, bound: float) -> float:
    """`value`, or the penalty should it not be finite (it always is for valid renders)."""
    value = float(value)
    return value if math.isfinite(value) else _penalty(target, cov, bound)


def _distance_bound(target: ViewTarget) -> float:
    w, h = target.image_size_px
    return float(w * w + h * h)


# --------------------------------------------------------------------------
# outline distances (thesis eq. 11)
# --------------------------------------------------------------------------
def _render_points(cov, view: _View) -> np.ndarray:
    r0, r1, c0, c1 = view.bbox
    return F._crossings(cov[r0:r1, c0:c1], view.above[r0:r1, c0:c1], _LEVEL, c0, r0)


LOSSES = ("squared", "huber", "truncated")


def _robust(d2: np.ndarray, loss: str, scale_px: float) -> np.ndarray:
    """Per-point loss of squared distances (px^2), robust to missing or extra outline.

    ``"squared"``: ``d^2`` (the thesis); ``"huber"``: ``d^2`` up to `scale_px`,
    then linear ``2 s d - s^2``; ``"truncated"``: ``min(d^2, s^2)``, so that an
    outline piece farther than `scale_px` (overlap, a segmentation cut) pulls
    no harder than any other.
    """
    if loss == "squared":
        return d2
    if loss not in LOSSES:
        raise ValueError(f"unknown loss {loss!r}: use one of {', '.join(LOSSES)}")
    if not scale_px > 0:
        raise ValueError(f"scale_px must be positive, got {scale_px!r}")
    s2 = scale_px * scale_px
    if loss == "truncated":
        return np.minimum(d2, s2)
    return np.where(d2 <= s2, d2, 2.0 * scale_px * np.sqrt(d2) - s2)


def _in_roi(target: ViewTarget, points: np.ndarray) -> np.ndarray:
    """The points (u, v) whose nearest pixel lies in the target's ROI (all without one)."""
    if target.roi is None or len(points) == 0:
        return points
    h, w = target.roi.shape
    u = np.clip(np.rint(points[:, 0]).astype(int), 0, w - 1)
    v = np.clip(np.rint(points[:, 1]).astype(int), 0, h - 1)
    return points[target.roi[v, u]]


def distance(target: ViewTarget, coverage, loss: str = "squared", scale_px: float = 3.0) -> float:
    """Mean squared distance from the render's outline to the target's (thesis eq. 11), px^2.

    ::

        J = (1 / q) sum_i rho(d_i^2),   d_i = min_j |P_i - g_j|

    over the q outline points ``P_i`` of the render (0.5 iso-line crossings,
    `drrreg.features.level_crossings`) inside the target's ROI, and the
    target outline ``g_j`` resampled every `OUTLINE_STEP_PX` px, so ``d_i``
    approximates the distance to the target curve.  ``rho`` is the identity
    (the thesis) or a robust `loss` with `scale_px` (see `_robust`).  One view
    of the thesis's sum over planes k.  Penalty bound ``w^2 + h^2``.
    """
    _need_silhouette(target, "distance")
    cov = _render(target, coverage, "coverage")
    view = _view(target, cov)
    bound = _distance_bound(target)
    if not view.ok:
        return _penalty(target, cov, bound)
    pts = _in_roi(target, _render_points(cov, view))
    if len(pts) == 0:
        return _penalty(target, cov, bound)
    d, _ = target.tree.query(pts)
    return _finite(np.mean(_robust(d * d, loss, scale_px)), target, cov, bound)


def symmetric_distance(target: ViewTarget, coverage) -> float:
    """`distance` plus the same from the target to the render, px^2.

    ::

        J = (1 / q) sum_i min_j |P_i - g_j|^2 + (1 / r) sum_j min_i |g_j - P'_i|^2

    with ``g_j`` here the r target outline points every pixel
    (``target.outline_1px``) and ``P'`` the render's outline vertices and
    segment midpoints.  Unlike eq. 11 alone it also penalises target outline
    that the render does not reach (a too small silhouette).  Penalty bound
    ``2 (w^2 + h^2)``.
    """
    _need_silhouette(target, "symmetric_distance")
    cov = _render(target, coverage, "coverage")
    view = _view(target, cov)
    bound = 2 * _distance_bound(target)
    if not view.ok:
        return _penalty(target, cov, bound)
    r0, r1, c0, c1 = view.bbox
    pts = _render_points(cov, view)
    p0, p1 = F._segments(cov[r0:r1, c0:c1], view.above[r0:r1, c0:c1], _LEVEL, c0, r0)
    if len(pts) == 0 or len(p0) == 0:
        return _penalty(target, cov, bound)
    d, _ = target.tree.query(pts)
    back, _ = cKDTree(np.concatenate([pts, (p0 + p1) / 2])).query(target.outline_1px)
    return _finite(np.mean(d * d) + np.mean(back * back), target, cov, bound)


def _nearest_segments(points, segments, piece_px: float = 2.0, k: int = 4):
    """The nearest of `segments` (K, 2, 2) to each point: squared distance (px^2), index and parameter.

    Segments are cut into pieces of at most `piece_px`, and each point
    compared with the pieces whose middles are nearest: the `k` nearest,
    twice as many for the points where a piece beyond them could still be
    nearer (the farthest middle closer than the best distance plus half a
    piece), and so on, so the distance is exact.

    Returns
    -------
    d2 : (M,) squared distances
    index : (M,) int, the nearest segment
    t : (M,) in [0, 1], the nearest point ``a + t (b - a)`` on it
    """
    pieces, owner, t0, t1 = cut_into_pieces(segments, piece_px)
    s0, d = pieces[:, 0], pieces[:, 1] - pieces[:, 0]
    tree = cKDTree(s0 + 0.5 * d)
    half = 0.5 * float(np.hypot(*d.T).max())
    d2, piece, t = np.empty(len(points)), np.empty(len(points), dtype=int), np.empty(len(points))
    todo = np.arange(len(points))
    while len(todo):
        k = min(k, len(s0))
        middle, nearest = tree.query(points[todo], k=k)
        middle, nearest = middle.reshape(len(todo), k), nearest.reshape(len(todo), k)
        e, w = d[nearest], points[todo, None, :] - s0[nearest]
        along = np.clip((w * e).sum(axis=2) / np.maximum((e * e).sum(axis=2), 1e-300), 0.0, 1.0)
        r = w - along[..., None] * e
        dist2 = (r * r).sum(axis=2)
        best = np.argmin(dist2, axis=1)
        rows = np.arange(len(todo))
        d2[todo], piece[todo], t[todo] = dist2[rows, best], nearest[rows, best], along[rows, best]
        todo = todo[(middle[:, -1] < np.sqrt(d2[todo]) + half) & (k < len(s0))]
        k *= 2
    return d2, owner[piece], t0[piece] + t * (t1[piece] - t0[piece])


def _contour_points(target: ViewTarget) -> np.ndarray:
    """The target outline points that `contour_distance` compares: every 2 px, inside the ROI."""
    return _in_roi(target, target.outline_1px[::2])


def _contour_segments(contour) -> np.ndarray:
    segments = np.asarray(contour, dtype=float)
    if segments.ndim != 3 or segments.shape[1:] != (2, 2):
        raise ValueError(f"the contour render must have shape (K, 2, 2), got {segments.shape}")
    return segments


def contour_distance(target: ViewTarget, contour, loss: str = "squared", scale_px: float = 3.0) -> float:
    """Mean squared distance from the target outline to the mesh's projected contour, px^2.

    ::

        J = (1 / r) sum_j rho(min_k dist(g_j, s_k)^2)

    over the target outline points ``g_j`` every 2 pixels (off the image
    border, inside the ROI) and the projected contour edges ``s_k`` of the
    mesh (exact point-to-segment distances); ``rho`` is the identity or a
    robust `loss` (see `_robust`): target outline that the bone cannot
    explain (a neighbouring bone's edge, a segmentation error) then pulls
    no harder than `scale_px`.  The contour moves continuously with the pose, so J is smooth
    at sub-pixel scale where rendered outlines are a staircase: it is the
    objective of the local refinement.  Interior contour pieces can only
    shorten distances, so the optimum is that of the outline.  An empty
    contour gives the penalty ``3 (w^2 + h^2)``.
    """
    _need_silhouette(target, "contour_distance")
    segments = _contour_segments(contour)
    bound = _distance_bound(target)
    points = _contour_points(target)
    if len(segments) == 0 or len(points) == 0:
        return float(bound * (PENALTY_OFFSET + 1.0))
    value = float(_robust(_nearest_segments(points, segments)[0], loss, scale_px).mean())
    return value if math.isfinite(value) else float(bound * (PENALTY_OFFSET + 1.0))


def _robust_residual(d: np.ndarray, loss: str, scale_px: float) -> tuple[np.ndarray, np.ndarray]:
    """``psi(d) = sign(d) sqrt(rho(d^2))`` (so ``psi^2`` is the `_robust` loss) and its derivative."""
    psi = np.sign(d) * np.sqrt(_robust(d * d, loss, scale_px))
    a = np.abs(d)
    if loss == "squared":
        return psi, np.ones_like(d)
    far = a > scale_px
    if loss == "truncated":
        return psi, np.where(far, 0.0, 1.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        return psi, np.where(far, scale_px / np.abs(psi), 1.0)


def contour_residuals(target: ViewTarget, contour, loss: str = "squared", scale_px: float = 3.0):
    """`contour_distance` as a sum of squares, with the derivatives of its terms.

    ::

        contour_distance = sum_j f_j^2,    f_j = psi(d_j) / sqrt(r)

    where ``d_j`` is the *signed* distance (px) from target outline point
    ``g_j`` to the nearest contour edge ``[a_k, b_k]`` (the sign of the cross
    product ``(b_k - a_k) x (g_j - a_k)``: the projected contour is oriented,
    see `drrreg.contour`), so that ``f_j`` changes smoothly as the contour
    crosses ``g_j``, and ``psi(d) = sign(d) sqrt(rho(d^2))`` with ``rho`` the
    robust `loss` (see `contour_distance`).  The nearest point is
    ``c_j = (1 - t_j) a_k + t_j b_k``, and ``df_j/dc_j`` is its derivative,
    so that for contour edges whose ends move at ``da``, ``db``:
    ``df_j = df_dc_j . ((1 - t_j) da + t_j db)`` (to first order; the nearest
    point's sliding along the edge does not change the distance).

    Returns
    -------
    f : (r,) float64
        Residuals; none (shape (0,)) when no outline point is compared.
    index : (r,) int
        Nearest contour edge of each point.
    t : (r,) float64
        Parameter of the nearest point on it, in [0, 1].
    df_dc : (r, 2) float64
        Derivative of ``f_j`` with respect to ``c_j`` (u, v), 1/sqrt(r) scaled.

    Raises
    ------
    ValueError
        As `contour_distance`; also when the contour is empty (nothing of
        the bone projects in front of the source).
    """
    _need_silhouette(target, "contour_distance")
    segments = _contour_segments(contour)
    points = _contour_points(target)
    if len(segments) == 0:
        raise ValueError("the contour render is empty: no residuals")
    if len(points) == 0:
        return np.zeros(0), np.zeros(0, int), np.zeros(0), np.zeros((0, 2))
    d2, index, t = _nearest_segments(points, segments)
    a, b = segments[index, 0], segments[index, 1]
    e = b - a
    offset = points - (a + t[:, None] * e)
    side = np.where(e[:, 0] * (points[:, 1] - a[:, 1]) - e[:, 1] * (points[:, 0] - a[:, 0]) < 0, -1.0, 1.0)
    d = side * np.sqrt(d2)
    # d(d)/dc = -side * offset / |offset|; on the edge itself, minus its unit normal on the positive side
    length = np.maximum(np.hypot(e[:, 0], e[:, 1]), 1e-300)
    normal = np.column_stack([-e[:, 1], e[:, 0]]) / length[:, None]
    with np.errstate(divide="ignore", invalid="ignore"):
        away = np.where((d2 > 1e-18)[:, None], side[:, None] * offset / np.sqrt(d2)[:, None], normal)
    psi, dpsi = _robust_residual(d, loss, scale_px)
    scale = 1.0 / math.sqrt(len(points))
    return psi * scale, index, t, -(dpsi * scale)[:, None] * away


# --------------------------------------------------------------------------
# areas (thesis eq. 10) and overlaps
# --------------------------------------------------------------------------
def _areas(target: ViewTarget, coverage, name: str):
    _need_silhouette(target, name)
    cov = _render(target, coverage, "coverage")
    view = _view(target, cov)
    return cov, view


def area(target: ViewTarget, coverage, normalise: bool = True) -> float:
    """Intersection-area objective (thesis eq. 10).

    ::

        J = ((I - Ref) / Ref)^2       (normalise=True, default: scale free, in [0, 1])
        J = (I - Ref)^2               (normalise=False: the thesis's form, px^4)

    with ``Ref`` the target area and ``I = sum_pixels min(coverage, target
    coverage)`` the soft intersection, both in pixels (for a plain target mask
    ``I`` is the render's coverage summed inside the mask).  As in the thesis,
    J is 0 for any silhouette that contains the target: enlarging is not
    penalised (use ``iou`` or ``dice`` for that).  Penalty bound 1, or
    ``Ref^2`` when not normalised.
    """
    cov, view = _areas(target, coverage, "area")
    ref = target.area_px
    bound = 1.0 if normalise else ref * ref
    if not view.ok:
        return _penalty(target, cov, bound)
    diff = _intersection(target, cov) - ref
    return _finite((diff / ref) ** 2 if normalise else diff * diff, target, cov, bound)


def _coverage_sum(cov) -> float:
    return float(np.count_nonzero(cov)) if cov.dtype == bool else float(cov.sum(dtype=np.float64))


def iou_loss(target: ViewTarget, coverage) -> float:
    """``1 - I / U``: soft Jaccard loss, in [0, 1].

    ``I = sum min(c, t)`` and ``U = sum max(c, t) = A + Ref - I`` with ``c``
    the render's coverage, ``t`` the target coverage, ``A = sum c``.
    Penalty bound 1.
    """
    cov, view = _areas(target, coverage, "iou")
    if not view.ok:
        return _penalty(target, cov, 1.0)
    inter = _intersection(target, cov)
    union = _coverage_sum(cov) + target.area_px - inter
    return _finite(1.0 - inter / union, target, cov, 1.0)


def dice_loss(target: ViewTarget, coverage) -> float:
    """``1 - 2 I / (A + Ref)``: soft Dice loss, in [0, 1] (``I``, ``A`` as in `iou_loss`).  Penalty bound 1."""
    cov, view = _areas(target, coverage, "dice")
    if not view.ok:
        return _penalty(target, cov, 1.0)
    inter = _intersection(target, cov)
    return _finite(1.0 - 2.0 * inter / (_coverage_sum(cov) + target.area_px), target, cov, 1.0)


# --------------------------------------------------------------------------
# areas and moments of the exact outline (drrreg.contour.silhouette_outline)
# --------------------------------------------------------------------------
def _outline_render(target: ViewTarget, outline, name: str) -> np.ndarray:
    _need_silhouette(target, name)
    if target.open_sides:
        raise ValueError(f"objective {name!r} compares whole silhouettes, but the target touches the image's "
                         f"{', '.join(sorted(target.open_sides))} side(s): use {name.removeprefix('contour_')!r}")
    segments = np.asarray(outline, dtype=float)
    if segments.ndim != 3 or segments.shape[1:] != (2, 2):
        raise ValueError(f"the outline render must have shape (K, 2, 2), got {segments.shape}")
    if not np.all(np.isfinite(segments)):
        raise ValueError("the outline render contains NaN or infinite values")
    return segments


def _cross_sum(segments) -> float:
    """``sum cross(a, b) / 2``: the area enclosed by closed oriented edges (Green's theorem), px^2."""
    a, b = segments[:, 0], segments[:, 1]
    return 0.5 * float(np.sum(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]))


def _outline_overlap(target: ViewTarget, outline: np.ndarray) -> tuple[float, float, float]:
    """``(I, A, Ref)``: exact areas of the overlap, the render and the target polygon, px^2.

    The boundary of the overlap is the render's outline inside the target
    polygon and the target's inside the render, both cut where they cross.
    The render is moved by a tiny generic shift first (its area and the
    overlap's change by 1e-7 px times their perimeters), so that where the
    outlines share edges or vertices they cross properly.
    """
    poly, rows = target._polygon
    moved = outline + _SHIFT
    render, own = cut_at_crossings(moved, poly)
    inter = (_cross_sum(render[rows.winding(render.mean(axis=1)) != 0])
             + _cross_sum(own[winding_number(own.mean(axis=1), moved) != 0]))
    return inter, _cross_sum(outline), _cross_sum(poly)


def _outline_view(target: ViewTarget, outline: np.ndarray) -> bool:
    """Whether the outline is non-empty and inside the image (beyond the outermost pixel centres by < 0.5 px)."""
    w, h = target.image_size_px
    p = outline.reshape(-1, 2)
    return len(p) > 0 and bool(np.all((p > -0.5) & (p < (w - 0.5, h - 0.5))))


def _outline_penalty(target, outline, bound) -> float:
    inter = _outline_overlap(target, outline)[0] if len(outline) else 0.0
    u = 1.0 - inter / target.area_px
    return float(bound * (PENALTY_OFFSET + min(max(u, 0.0), 1.0)))


def contour_area(target: ViewTarget, outline, normalise: bool = True) -> float:
    """`area` (thesis eq. 10) of the exact outline: smooth in the pose at sub-pixel scale.

    ``I`` is the exact area of the overlap of the render's outline
    (`drrreg.contour.silhouette_outline`) with the target's outline polygon
    (whose area ``Ref`` it also uses), not a sum over pixels; penalties as
    `area`.  The target must not touch the image border.
    """
    outline = _outline_render(target, outline, "contour_area")
    ref = target.area_px
    bound = 1.0 if normalise else ref * ref
    if not _outline_view(target, outline):
        return _outline_penalty(target, outline, bound)
    inter, _, ref = _outline_overlap(target, outline)
    diff = inter - ref
    return float((diff / ref) ** 2 if normalise else diff * diff)


def contour_iou(target: ViewTarget, outline) -> float:
    """`iou_loss` of the exact outline, ``1 - I / (A + Ref - I)`` (see `contour_area`); in [0, 1]."""
    outline = _outline_render(target, outline, "contour_iou")
    if not _outline_view(target, outline):
        return _outline_penalty(target, outline, 1.0)
    inter, render, ref = _outline_overlap(target, outline)
    return float(1.0 - inter / (render + ref - inter))


def contour_inertia(target: ViewTarget, outline, centroid_weight: float = 1.0) -> float:
    """`inertia` (thesis eqs. 3-9 and the centroid term) of the exact outline, as a line density.

    The render's outline (`drrreg.contour.silhouette_outline`) replaces the
    iso-line of rendered pixels, so the moments vary smoothly with the pose;
    penalties and bound as `inertia`.  The target must not touch the image border.
    """
    outline = _outline_render(target, outline, "contour_inertia")
    bound = _inertia_bound(target, centroid_weight)
    if not _outline_view(target, outline):
        return _outline_penalty(target, outline, bound)
    return _inertia_value(target, F.segment_inertia(outline[:, 0], outline[:, 1], normalise=True), centroid_weight)


# --------------------------------------------------------------------------
# moments of inertia (thesis eqs. 3-9)
# --------------------------------------------------------------------------
def inertia_terms(reference, current) -> tuple[float, float]:
    """The thesis's eigenvalue and eigenvector terms for one plane (eqs. 3 and 4).

    ::

        lambda_T = (lambda1 / lambdaRef1 - 1)^2 + (lambda2 / lambdaRef2 - 1)^2
        nu_T     = (vRef1 . v2)^2 + (vRef2 . v1)^2

    ``nu_T`` is 0 when the principal axes coincide (and ``2 sin^2 theta`` for
    axes turned by theta); it is ill-defined for a round outline
    (``lambda1 ~ lambda2``).

    Parameters
    ----------
    reference, current : (eigenvalues, eigenvectors, centroid)
        As returned by `drrreg.features.inertia` (eigenvalues descending,
        eigenvectors as columns).

    Returns
    -------
    lambda_T, nu_T : float
    """
    lr, vr = np.asarray(reference[0], float), np.asarray(reference[1], float)
    lc, vc = np.asarray(current[0], float), np.asarray(current[1], float)
    lam = (lc[0] / lr[0] - 1.0) ** 2 + (lc[1] / lr[1] - 1.0) ** 2
    nu = float(np.sum(vr[:, 0] * vc[:, 1])) ** 2 + float(np.sum(vr[:, 1] * vc[:, 0])) ** 2
    return float(lam), nu


def inertia(target: ViewTarget, coverage, centroid_weight: float = 1.0) -> float:
    """Moments-of-inertia objective (thesis eqs. 3-9) with a centroid term.

    ::

        J = lambda_T + nu_T + centroid_weight * |c - cRef|^2 / lambdaRef1

    with ``lambda_T``, ``nu_T`` from `inertia_terms`, and eigenvalues,
    eigenvectors and centroids of the inertia tensors of the two outlines
    (eqs. 6-9: ``I_xx = sum y^2``, ``I_yy = sum x^2``, ``I_xy = -sum x y``
    about the centroid).  The outlines are taken as uniform line densities
    (`drrreg.features.segment_inertia`: the limit of the thesis's unit masses
    on densely resampled outline points) and the tensors divided by the
    outline length, so the values do not depend on how densely either
    outline is sampled (the thesis's plain sums would also scale with the
    number of points).  The eigenvalue ratios make ``lambda_T`` scale free,
    as the thesis's normalisation.  The thesis's terms constrain rotation and
    scale only; the centroid term, the squared centroid distance divided by
    ``lambdaRef1`` (about half the squared radius of the target along its
    long axis, px^2), makes translation observable and is scale free too.

    Penalty bound: ``max(1, (L / lambdaRef1 - 1)^2) + max(1, (L / lambdaRef2 - 1)^2)
    + 2 + centroid_weight * (w^2 + h^2) / lambdaRef1`` with ``L = (w^2 + h^2) / 4``,
    the largest eigenvalue an outline inside the image can have.
    """
    _need_silhouette(target, "inertia")
    cov = _render(target, coverage, "coverage")
    view = _view(target, cov)
    bound = _inertia_bound(target, centroid_weight)
    if not view.ok:
        return _penalty(target, cov, bound)
    r0, r1, c0, c1 = view.bbox
    p0, p1 = F._segments(cov[r0:r1, c0:c1], view.above[r0:r1, c0:c1], _LEVEL, c0, r0)
    if len(p0) == 0:
        return _penalty(target, cov, bound)
    return _finite(_inertia_value(target, F.segment_inertia(p0, p1, normalise=True), centroid_weight),
                   target, cov, bound)


def _inertia_bound(target: ViewTarget, centroid_weight: float) -> float:
    if target.inertia is None or not target.inertia[0][1] > 0:
        raise ValueError("the target outline is degenerate (no extent inside the image): inertia is undefined")
    ref_vals = target.inertia[0]
    w, h = target.image_size_px
    big = (w * w + h * h) / 4.0
    return (max(1.0, (big / ref_vals[0] - 1) ** 2) + max(1.0, (big / ref_vals[1] - 1) ** 2) + 2.0
            + abs(centroid_weight) * 4 * big / ref_vals[0])


def _inertia_value(target: ViewTarget, current, centroid_weight: float) -> float:
    lam, nu = inertia_terms(target.inertia, current)
    ref_vals, _, ref_c = target.inertia
    return lam + nu + centroid_weight * float(np.sum((current[2] - ref_c) ** 2)) / ref_vals[0]


# --------------------------------------------------------------------------
# intensity objectives
# --------------------------------------------------------------------------
def _intensity_render(target: ViewTarget, path_length, name: str):
    it = target._intensity
    if it is None:
        raise ValueError(f"objective {name!r} needs a target grey image; give make_target(image=...)")
    pl = _render(target, path_length, "path_length")
    if pl.dtype == bool:
        pl = pl.astype(np.float32)
    if not math.isfinite(float(pl.sum(dtype=np.float64))):
        raise ValueError("the path_length render contains NaN or infinite values")
    return it, pl


def _leaves_view(target: ViewTarget, pl) -> bool:
    closed = set(SIDES) - target.open_sides
    if not closed:
        return False
    edges = {"left": pl[:, 0], "right": pl[:, -1], "top": pl[0, :], "bottom": pl[-1, :]}
    return any(edges[s].max() > _PATH_EPS_MM for s in closed)


def _correlation_loss(target, it, pl, signals) -> float:
    """Shared tail of `ncc` and `gradient_correlation`: penalties and the [0, 2] loss."""
    empty = not np.any(pl[it.box] > _PATH_EPS_MM)
    corr = []
    for ref, s in signals:
        u = None if empty else _unit(s)
        corr.append(None if u is None else _dot(ref, u))
    if empty or all(c is None for c in corr):
        return 2.0 * (PENALTY_OFFSET + 1.0)
    loss = 1.0 - sum(0.0 if c is None else c for c in corr) / len(corr)
    loss = min(max(loss, 0.0), 2.0)
    if _leaves_view(target, pl):
        return 2.0 * (PENALTY_OFFSET + loss / 2.0)
    return loss


def ncc(target: ViewTarget, path_length) -> float:
    """``1 - NCC`` between the grey image and the signed path length, inside the ROI; in [0, 2].

    ::

        NCC = sum (a - mean a)(b - mean b) / sqrt(sum (a - mean a)^2 sum (b - mean b)^2)

    over the ROI pixels, ``a`` the target image, ``b = -path_length`` for
    polarity ``"dark"`` and ``+path_length`` for ``"bright"``.  NCC is
    invariant to a linear change of grey levels, not to the exponential of
    X-ray attenuation, so a real image correlates well but not perfectly.
    Penalty (see the module docstring) when the render has no bone in the
    ROI (``2 * 3 = 6``) or leaves the view on a closed side.
    """
    it, pl = _intensity_render(target, path_length, "ncc")
    if it.image_n is None:
        raise ValueError("the target image is constant inside the ROI: ncc is undefined")
    b = pl[it.box] * _POLARITIES[target.polarity]
    b = b.ravel() if it.inner is None else b[it.inner]
    return _correlation_loss(target, it, pl, [(it.image_n, b)])


def gradient_correlation(target: ViewTarget, path_length) -> float:
    """``1 - GC`` (Penney et al. 1998), inside the ROI; in [0, 2].

    ::

        GC = (NCC(dI/du, dB/du) + NCC(dI/dv, dB/dv)) / 2

    with 3x3 Sobel gradients of the target image ``I`` and of the signed path
    length ``B`` (as in `ncc`), computed on the ROI's box grown by one pixel
    (reflected at the image border) and compared on the ROI pixels.  A
    gradient of the render with no variance counts as zero correlation.
    Penalties as `ncc`.
    """
    it, pl = _intensity_render(target, path_length, "gradient_correlation")
    if it.gu_n is None or it.gv_n is None:
        raise ValueError("the target image has no gradient along u or v inside the ROI: "
                         "gradient_correlation is undefined")
    gu, gv = _sobel(pl[it.grad_box] * _POLARITIES[target.polarity])
    gu, gv = gu[it.grad_inner], gv[it.grad_inner]
    pick = (lambda a: a.ravel()) if it.inner is None else (lambda a: a[it.inner])
    return _correlation_loss(target, it, pl, [(it.gu_n, pick(gu)), (it.gv_n, pick(gv))])


# --------------------------------------------------------------------------
# registry and weighted sum
# --------------------------------------------------------------------------
OBJECTIVES = {
    "distance": distance,
    "symmetric_distance": symmetric_distance,
    "contour_distance": contour_distance,
    "area": area,
    "iou": iou_loss,
    "dice": dice_loss,
    "inertia": inertia,
    "contour_area": contour_area,
    "contour_iou": contour_iou,
    "contour_inertia": contour_inertia,
    "ncc": ncc,
    "gradient_correlation": gradient_correlation,
}
"""Objective name -> function ``f(target, render) -> float``."""

RENDER_KIND = {name: {"ncc": "path_length", "gradient_correlation": "path_length", "contour_distance": "contour",
                      "contour_area": "outline", "contour_iou": "outline", "contour_inertia": "outline"
                      }.get(name, "coverage") for name in OBJECTIVES}
"""Objective name -> the render it needs: ``"coverage"``, ``"path_length"``, ``"contour"`` or ``"outline"``."""

for _name, _fn in OBJECTIVES.items():
    _fn.kind = RENDER_KIND[_name]
del _name, _fn


def evaluate(weights: dict, targets: dict, renders: dict, options: dict | None = None):
    """Weighted sum of objectives over views.

    ::

        total = sum_terms sum_views weights[term] * OBJECTIVES[term](targets[view], renders[view][kind])

    Parameters
    ----------
    weights : dict[str, float]
        Objective name -> weight; names from `OBJECTIVES`.  Zero weights are skipped.
    targets : dict[str, ViewTarget]
        View name -> target.  Every view of `targets` is evaluated.
    renders : dict[str, dict[str, ndarray]]
        View name -> ``{"coverage": ..., "path_length": ...}``, with at least
        the kinds (`RENDER_KIND`) the weighted objectives need.
    options : dict[str, dict], optional
        Objective name -> keyword arguments, e.g. ``{"area": {"normalise": False}}``.

    Returns
    -------
    total : float
    per_term : dict[str, dict[str, float]]
        ``per_term[name][view]``: the unweighted value of each term in each view.

    Raises
    ------
    ValueError
        Unknown objective names (the message lists the known ones), non-finite
        weights, or missing views or render kinds.
    """
    unknown = sorted(set(weights) - set(OBJECTIVES))
    if unknown:
        raise ValueError(f"unknown objective(s) {unknown}; known objectives: {', '.join(OBJECTIVES)}")
    options = options or {}
    unknown = sorted(set(options) - set(OBJECTIVES))
    if unknown:
        raise ValueError(f"options for unknown objective(s) {unknown}; known objectives: {', '.join(OBJECTIVES)}")
    for name, wt in weights.items():
        if not math.isfinite(float(wt)):
            raise ValueError(f"weight of {name!r} must be finite, got {wt!r}")
    if not targets:
        raise ValueError("no target views to evaluate")
    total = 0.0
    per_term: dict[str, dict[str, float]] = {}
    for name, wt in weights.items():
        if wt == 0:
            continue
        fn, kind, kwargs = OBJECTIVES[name], RENDER_KIND[name], options.get(name, {})
        per_term[name] = {}
        for view, target in targets.items():
            if view not in renders:
                raise ValueError(f"no render for view {view!r} (renders have {sorted(renders)})")
            if kind not in renders[view]:
                raise ValueError(f"the render of view {view!r} lacks {kind!r}, needed by {name!r}")
            value = fn(target, renders[view][kind], **kwargs)
            per_term[name][view] = value
            total += float(wt) * value
    return float(total), per_term
