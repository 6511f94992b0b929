"""Targets: what is known about one view, prepared once for the objectives (`drrreg.objectives`).

`make_target` turns a view's target data into a `ViewTarget`:

- a *silhouette*, given as a mask (bool, nonzero numbers, or coverage in
  [0, 1]) or as an outline (closed polygon pieces in pixel coordinates), from
  which the coverage, mask, sub-pixel outline, outline KD-tree, area and
  moments of inertia are derived;
- a *grey image* (fluoroscopy), prepared for the intensity objectives: its
  polarity (how bone appears) and its zero-mean, unit-norm samples and
  Sobel gradients inside the ROI (`IntensitySamples`);
- a *region of interest*, a mask or a box of pixel centres, that limits what
  the objectives compare;
- the *open sides*: image sides the bone may cross without penalty (by
  default those the silhouette or the ROI touches).

`ViewTarget.downsampled` gives the same target at a coarser level of the
image pyramid.  The renders the objectives compare with a target are checked
against it by `check_image`; `zero_mean_unit` and `sobel_gradients` prepare
rendered images exactly as the target image was prepared.

Image conventions are those of `drrreg.features`: arrays ``[v, u]`` of shape
``(height, width)``, sizes ``(width, height)``, pixel centres at integer
``(u, v)``.

>>> import numpy as np
>>> mask = np.zeros((40, 50), bool)
>>> mask[10:30, 15:35] = True
>>> target = make_target((50, 40), mask=mask)
>>> target.area_px, sorted(target.open_sides)
(400.0, [])
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from . import checks
from . import features as F
from .contour import SegmentRows
from .preparation import Preparation, prepare_image

__all__ = [
    "RoiSpec",
    "ViewTarget",
    "IntensitySamples",
    "make_target",
    "check_image",
    "zero_mean_unit",
    "sobel_gradients",
    "SIDES",
    "POLARITIES",
    "OUTLINE_LEVEL",
    "OUTLINE_STEP_PX",
    "BORDER_COVERAGE",
]

SIDES = ("left", "right", "top", "bottom")
POLARITIES = ("dark", "bright")
"""How bone appears in a grey image: darker (raw fluoroscopy) or brighter (inverted display) than its surroundings."""
OUTLINE_LEVEL = 0.5  # coverage of the iso-line that is the outline, of targets and renders alike
OUTLINE_STEP_PX = 0.25  # spacing of the densified target outline (KD-tree)
BORDER_COVERAGE = 1e-3  # coverage above which a border pixel counts as touched
_SIGNS = {"dark": -1.0, "bright": 1.0}  # path length -> grey-level direction, per polarity


# --------------------------------------------------------------------------
# the target of one view
# --------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class IntensitySamples:
    """A grey target image prepared for the intensity objectives, inside its ROI.

    Attributes
    ----------
    box : (slice, slice)
        Rows and columns of the ROI's bounding box.
    inner : (h_box, w_box) bool array or None
        The ROI inside the box (None: the whole box).
    grad_box : (slice, slice)
        The box grown by one pixel inside the image (for 3x3 gradients).
    grad_inner : (slice, slice)
        `box` inside `grad_box`.
    image_n : 1-D float64 array or None
        Zero-mean, unit-norm image samples of the ROI (`zero_mean_unit`; None
        where the image is constant there).
    gu_n, gv_n : 1-D float64 arrays or None
        The same for the Sobel gradients along u and v (`sobel_gradients`).
    """

    box: tuple
    inner: np.ndarray | None
    grad_box: tuple
    grad_inner: tuple
    image_n: np.ndarray | None
    gu_n: np.ndarray | None
    gv_n: np.ndarray | None

    def samples(self, image_box: np.ndarray) -> np.ndarray:
        """The ROI's pixels of an image cropped to `box`, in the order of `image_n`."""
        return image_box.ravel() if self.inner is None else image_box[self.inner]


@dataclass(frozen=True)
class RoiSpec:
    """A region of interest made from the bone's projection at the initial pose, dilated.

    Attributes
    ----------
    margin_px, margin_mm : float or None
        The dilation, in image pixels or in mm at the bone (one of them).
    follow : bool
        Re-make the region from the bone's projection at the current
        estimate before each stage of the search, and shift it with the bone
        within a stage (False: fixed where the initial pose put it).
    """

    margin_px: float | None = None
    margin_mm: float | None = None
    follow: bool = False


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
        ``"dark"`` (bone darker than background) or ``"bright"`` (`POLARITIES`).
    open_sides : frozenset of str
        Sides (`SIDES`) the render may cross without penalty.
    support : (slice, slice) or None
        Rows and columns of the target's nonzero coverage (None without a silhouette).
    intensity : IntensitySamples or None
        The grey image prepared for the intensity objectives (None without an image).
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
    usable: np.ndarray | None = field(default=None, repr=False)  # pixels not excluded (None: all)
    support: tuple | None = field(default=None, repr=False)
    intensity: IntensitySamples | None = field(default=None, repr=False)

    @functools.cached_property
    def polygon(self) -> tuple[np.ndarray, SegmentRows]:
        """The outline's edges (K, 2, 2) with the silhouette on their left, and their `SegmentRows`.

        For the exact-outline objectives; made on first use.
        """
        polygon = _oriented_polygon(self.contours, self.coverage)
        return polygon, SegmentRows(polygon)

    @property
    def has_silhouette(self) -> bool:
        """Whether a mask or outline was given (needed by the coverage objectives)."""
        return self.coverage is not None

    @property
    def path_length_sign(self) -> float:
        """-1 or +1: the sign that turns a path length (bone) into the image's grey levels (`polarity`)."""
        return _SIGNS[self.polarity]

    def leaves_view(self, image: np.ndarray, above: float) -> bool:
        """Whether `image` exceeds `above` on the outermost row or column of a side not in `open_sides`."""
        closed = set(SIDES) - self.open_sides
        if not closed:
            return False
        edges = {"left": image[:, 0], "right": image[:, -1], "top": image[0, :], "bottom": image[-1, :]}
        return any(edges[s].max() > above for s in closed)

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
        f = checks.downsampling_factor(factor, self.image_size_px)
        if f == 1:
            return self
        w, h = self.image_size_px
        size = (w // f, h // f)
        cov = None if self.coverage is None else F.downsample_image(self.coverage, f)
        contours = [F.downsample_points(c, f) for c in self.contours]
        image = None if self.image is None else F.downsample_image(self.image, f)
        roi = None if self.roi is None else _downsampled_mask(self.roi, f)
        usable = None if self.usable is None else _downsampled_mask(self.usable, f)
        return _build(size, cov, None, contours, image, roi, self.polarity, set(self.open_sides) | _touched_sides(cov),
                      usable)

    def with_roi(self, roi: np.ndarray) -> "ViewTarget":
        """The target with another ROI (a bool mask), still without the pixels excluded when it was made."""
        roi = _roi_mask(roi, self.image_size_px)
        if self.usable is not None:
            roi = roi & self.usable
        if not roi.any():
            raise ValueError("the ROI is empty (after exclusions): nothing to compare")
        return _build(self.image_size_px, self.coverage, self.mask, list(self.contours) or None, self.image, roi,
                      self.polarity, self.open_sides, self.usable)


def make_target(image_size_px, mask=None, outline=None, image=None, roi=None, polarity: str = "dark",
                open_sides=None, preparation: Preparation | None = None, exclude=None) -> ViewTarget:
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
    preparation : drrreg.preparation.Preparation, optional
        Prepare `image` first (log, polarity, background flattening, contrast
        normalisation: `drrreg.preparation.prepare_image`); the prepared image
        is bone bright, so `polarity` is then that of the preparation's raw image.
    exclude : (h, w) bool array_like, optional
        Pixels of `image` that no model explains (collimator, text, markers,
        other bones): left out of the ROI.

    Returns
    -------
    ViewTarget

    Raises
    ------
    ValueError
        If nothing is given, shapes do not match `image_size_px`, values are
        NaN, the silhouette is empty, or an option is unknown.

    Examples
    --------
    >>> t = make_target((64, 48), outline=[(10, 10), (40, 10), (40, 30), (10, 30)])
    >>> t.mask.shape, round(t.area_px)
    ((48, 64), 600)
    """
    size = checks.image_size_px(image_size_px)
    if mask is None and outline is None and image is None:
        raise ValueError("make_target needs a mask, an outline or an image")
    if polarity not in POLARITIES:
        raise ValueError(f"polarity must be one of {sorted(POLARITIES)}, got {polarity!r}")
    cov = bin_mask = None
    if mask is not None:
        m = check_image(mask, size, "mask")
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
        pieces = F.polygon_pieces(outline)
        if sum(len(p) for p in pieces) < 3 or any(len(p) < 3 for p in pieces):
            raise ValueError("an outline needs at least 3 points per piece")
        if cov is None:
            cov = F.coverage_from_outline(pieces, size, supersample=4)
            bin_mask = F.mask_from_outline(pieces, size)
    img = None
    if image is not None:
        img = check_image(image, size, "image").astype(np.float32)
        if not np.all(np.isfinite(img)):
            raise ValueError("image contains NaN or infinite values")
    roi_mask = _roi_mask(roi, size)
    excluded = None if exclude is None else check_image(exclude, size, "exclusion mask").astype(bool)
    usable = None if excluded is None else ~excluded
    if preparation is not None:
        if img is None:
            raise ValueError("a preparation needs a grey image")
        img, usable = prepare_image(img, preparation, excluded)
        polarity = "bright"
    if usable is not None:
        roi_mask = usable if roi_mask is None else roi_mask & usable
    if roi_mask is not None and not roi_mask.any():
        raise ValueError("the ROI is empty (after exclusions): nothing to compare")
    if open_sides is None:
        # A segmentation may stop short of the border its ROI reaches: the bone may go on there.
        sides = _touched_sides(cov) | (_touched_sides(roi_mask) if roi_mask is not None else set())
    else:
        sides = {open_sides} if isinstance(open_sides, str) else set(open_sides)
        if not sides <= set(SIDES):
            raise ValueError(f"open_sides must be among {SIDES}, got {sorted(sides - set(SIDES))}")
    return _build(size, cov, bin_mask, pieces, img, roi_mask, polarity, sides, usable)


def _downsampled_mask(mask: np.ndarray, factor: int) -> np.ndarray:
    """A mask at a coarser level: the coarse pixels at least half inside it (or any part, if none is)."""
    frac = F.downsample_image(mask, factor)
    return frac >= 0.5 if np.any(frac >= 0.5) else frac > 0


def _build(size, cov, bin_mask, pieces, img, roi, polarity, sides, usable=None) -> ViewTarget:
    w, h = size
    contours, outline, tree, outline_1px, area_px, inert, support = (), np.zeros((0, 2)), None, np.zeros((0, 2)), 0.0, None, None
    if cov is not None:
        area_px = float(cov.sum(dtype=np.float64))
        if not area_px > 0:
            raise ValueError(
                f"the target silhouette is empty in the {w}x{h} image: check the mask, or that the outline is in "
                f"pixel coordinates (u = column, v = row) of this image")
        if bin_mask is None:
            bin_mask = cov >= OUTLINE_LEVEL
        if pieces is None:
            pieces = F.outline_contours(cov, OUTLINE_LEVEL)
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
        r0, r1, c0, c1 = F.nonzero_bbox(cov > 0)
        support = (slice(r0, r1), slice(c0, c1))
    intensity = None if img is None else _intensity_samples(img, roi)
    return ViewTarget(
        image_size_px=size, coverage=cov, mask=bin_mask, contours=contours, outline=outline, tree=tree,
        outline_1px=outline_1px, area_px=area_px, inertia=inert, image=img, roi=roi, polarity=polarity,
        open_sides=frozenset(sides), usable=usable, support=support, intensity=intensity)


# --------------------------------------------------------------------------
# images of the view: checks, sides, ROI
# --------------------------------------------------------------------------
def check_image(array, image_size_px, name: str) -> np.ndarray:
    """`array` as an image of the view: boolean or numeric, of shape (height, width).

    Parameters
    ----------
    array : array_like
    image_size_px : (int, int)
        Width and height of the view.
    name : str
        What the array is, for the error message (e.g. ``"mask"``, ``"the coverage render"``).

    Returns
    -------
    ndarray
        ``np.asarray(array)``.

    Raises
    ------
    ValueError
        Saying what to fix: not numeric, not 2-D, or of another size (a
        transposed array is named as such).

    Examples
    --------
    >>> check_image(np.zeros((2, 3)), (3, 2), "mask").shape
    (2, 3)
    """
    arr = np.asarray(array)
    if arr.dtype != bool and not np.issubdtype(arr.dtype, np.number):
        raise ValueError(f"{name} must be boolean or numeric, got dtype {arr.dtype}")
    _check_shape(arr, image_size_px, name)
    return arr


def _check_shape(arr, size, name) -> None:
    w, h = size
    if arr.ndim != 2:
        raise ValueError(f"{name} must be a 2-D (height, width) image, got shape {arr.shape}")
    if arr.shape != (h, w):
        hint = " (it looks transposed: arrays are indexed [row, column] = [v, u])" if arr.shape == (w, h) else ""
        raise ValueError(
            f"{name} has shape {arr.shape} (height, width) but image_size_px is ({w}, {h}) (width, height), "
            f"so shape ({h}, {w}) is expected{hint}; fix image_size_px or the image")


def _touched_sides(cov) -> set:
    if cov is None:
        return set(SIDES)
    edges = {"left": cov[:, 0], "right": cov[:, -1], "top": cov[0, :], "bottom": cov[-1, :]}
    return {s for s, e in edges.items() if e.max() > BORDER_COVERAGE}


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


# --------------------------------------------------------------------------
# silhouettes and outlines
# --------------------------------------------------------------------------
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


# --------------------------------------------------------------------------
# grey images: intensity normalisation and gradients
# --------------------------------------------------------------------------
def zero_mean_unit(samples) -> np.ndarray | None:
    """`samples` (float64) less their mean, divided by their norm; None if they are constant.

    The dot product of two such vectors is their normalised cross-correlation.

    Examples
    --------
    >>> zero_mean_unit(np.array([1.0, 2.0, 3.0])).round(4).tolist()
    [-0.7071, 0.0, 0.7071]
    >>> zero_mean_unit(np.ones(4)) is None
    True
    """
    x = samples.astype(np.float64) - samples.mean(dtype=np.float64)
    # not `x @ x`: a BLAS call, whose threads cost milliseconds on a busy machine
    n = math.sqrt(float(np.multiply(x, x).sum()))
    return x / n if n > 1e-12 * max(1.0, np.abs(x).max()) and n > 0 else None


def _intensity_samples(img, roi) -> IntensitySamples:
    h, w = img.shape
    if roi is None:
        r0, r1, c0, c1, inner = 0, h, 0, w, None
    else:
        r0, r1, c0, c1 = F.nonzero_bbox(roi)
        inner = roi[r0:r1, c0:c1]
        inner = None if inner.all() else inner.copy()
    box = (slice(r0, r1), slice(c0, c1))
    g0, g1, gc0, gc1 = max(r0 - 1, 0), min(r1 + 1, h), max(c0 - 1, 0), min(c1 + 1, w)
    grad_box = (slice(g0, g1), slice(gc0, gc1))
    grad_inner = (slice(r0 - g0, r1 - g0), slice(c0 - gc0, c1 - gc0))
    gu, gv = sobel_gradients(img[grad_box])
    pick = (lambda a: a.ravel()) if inner is None else (lambda a: a[inner])
    return IntensitySamples(box, inner, grad_box, grad_inner, zero_mean_unit(pick(img[box])),
                            zero_mean_unit(pick(gu[grad_inner])), zero_mean_unit(pick(gv[grad_inner])))


try:  # OpenCV's Sobel is several times faster than scipy's
    import cv2

    def sobel_gradients(image) -> tuple[np.ndarray, np.ndarray]:
        """3x3 Sobel gradients ``(d/du, d/dv)`` of `image` (float32), reflected at its border."""
        a = np.ascontiguousarray(image, dtype=np.float32)
        return (cv2.Sobel(a, cv2.CV_32F, 1, 0, ksize=3, borderType=cv2.BORDER_REFLECT_101),
                cv2.Sobel(a, cv2.CV_32F, 0, 1, ksize=3, borderType=cv2.BORDER_REFLECT_101))
except ImportError:  # pragma: no cover
    from scipy import ndimage

    def sobel_gradients(image) -> tuple[np.ndarray, np.ndarray]:
        """3x3 Sobel gradients ``(d/du, d/dv)`` of `image` (float32), reflected at its border."""
        a = np.asarray(image, dtype=np.float32)
        return ndimage.sobel(a, axis=1, mode="mirror"), ndimage.sobel(a, axis=0, mode="mirror")
