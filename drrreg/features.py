"""Image features: silhouettes, outlines, inertia and image pyramids, on numpy arrays.

Conventions (the same as `drrreg.fluoroscope`)
----------------------------------------------
An image is a numpy array indexed ``[v, u]`` (row, column) of shape
``(height, width)``; sizes are written ``(width, height)``.  Pixel
``(u, v) = (0, 0)`` is the *centre* of the top-left pixel: ``u`` grows to the
right, ``v`` down, and the image spans ``[-0.5, width - 0.5] x [-0.5, height - 0.5]``.
Point sets (outlines) are ``(N, 2)`` float arrays of ``(u, v)`` pixel coordinates.

A *coverage* image holds, per pixel, the fraction of the pixel covered by the
projected bone (an anti-aliased silhouette, in [0, 1]); a boolean mask is a
coverage image with values 0 and 1.  Outlines are the ``level = 0.5`` iso-line
of the coverage, found by marching squares (linear interpolation between pixel
centres), so that they are sub-pixel accurate for anti-aliased silhouettes.
"""

from __future__ import annotations

import math

import numpy as np
from skimage.measure import find_contours

from . import checks

__all__ = [
    "outline_contours",
    "outline_from_mask",
    "level_crossings",
    "level_segments",
    "crossing_points",
    "crossing_segments",
    "nonzero_bbox",
    "grow_bbox",
    "polygon_pieces",
    "resample_polyline",
    "mask_from_outline",
    "coverage_from_outline",
    "inertia",
    "segment_inertia",
    "attenuation_image",
    "downsample_image",
    "downsample_points",
]

# --------------------------------------------------------------------------
# outlines
# --------------------------------------------------------------------------
def _as_image(coverage, name: str = "coverage") -> np.ndarray:
    arr = np.asarray(coverage)
    if arr.ndim != 2:
        raise ValueError(f"{name} must be a 2-D (height, width) image, got shape {arr.shape}")
    if arr.dtype != bool and not np.issubdtype(arr.dtype, np.number):
        raise ValueError(f"{name} must be boolean or numeric, got dtype {arr.dtype}")
    return arr


def nonzero_bbox(arr: np.ndarray):
    """``(r0, r1, c0, c1)`` (half-open) of the nonzero pixels, or None if there are none."""
    rows = np.flatnonzero(arr.any(axis=1))
    if rows.size == 0:
        return None
    cols = np.flatnonzero(arr.any(axis=0))
    return rows[0], rows[-1] + 1, cols[0], cols[-1] + 1


def outline_contours(coverage, level: float = 0.5) -> list[np.ndarray]:
    """Closed sub-pixel outline pieces of a silhouette, one ``(N_i, 2)`` array of ``(u, v)`` each.

    Marching squares (`skimage.measure.find_contours`) on the coverage image,
    cropped to the bounding box of its nonzero pixels and padded with one pixel
    of zeros, so that a silhouette touching the image border still gives closed
    contours (the closing part runs half a pixel outside the image, at
    ``u = -0.5`` etc. for a plain mask).  Each piece is a closed polyline given
    without repeating its first point.  Outer boundaries and holes both appear.

    Parameters
    ----------
    coverage : (height, width) array_like of bool or float
        Silhouette: boolean mask or coverage in [0, 1].
    level : float
        Iso-value of the outline (0.5: the edge of an anti-aliased silhouette).

    Returns
    -------
    list of ndarray, each (N_i, 2) float64
        Empty list for an empty silhouette.
    """
    arr = _as_image(coverage)
    bbox = nonzero_bbox(arr)
    if bbox is None:
        return []
    r0, r1, c0, c1 = bbox
    crop = np.zeros((r1 - r0 + 2, c1 - c0 + 2), dtype=float)
    crop[1:-1, 1:-1] = arr[r0:r1, c0:c1]
    out = []
    for c in find_contours(crop, level):
        if len(c) > 1 and np.array_equal(c[0], c[-1]):
            c = c[:-1]
        if len(c) == 0:
            continue
        # (row, col) in the padded crop -> (u, v) in the image
        out.append(np.column_stack([c[:, 1] + (c0 - 1), c[:, 0] + (r0 - 1)]))
    return out


def outline_from_mask(coverage, level: float = 0.5) -> np.ndarray:
    """Sub-pixel outline points of a silhouette, all pieces concatenated.

    See `outline_contours`, whose pieces (outer boundaries, holes, and several
    separate pieces if the silhouette has them) are concatenated in the order
    marching squares finds them.  Use `outline_contours` where the pieces must
    stay apart (e.g. before `resample_polyline`).

    Parameters
    ----------
    coverage : (height, width) array_like of bool or float
        Silhouette: boolean mask or coverage in [0, 1].
    level : float
        Iso-value of the outline.

    Returns
    -------
    ndarray, shape (N, 2), float64
        ``(u, v)`` points; shape ``(0, 2)`` for an empty silhouette.

    Examples
    --------
    >>> m = np.zeros((5, 5), bool); m[1:4, 1:4] = True
    >>> p = outline_from_mask(m)
    >>> float(p[:, 0].min()), float(p[:, 0].max())
    (0.5, 3.5)
    """
    pieces = outline_contours(coverage, level)
    return np.concatenate(pieces) if pieces else np.zeros((0, 2))


def level_crossings(coverage, level: float = 0.5) -> np.ndarray:
    """Unordered outline points: where the coverage crosses `level` between two neighbouring pixels.

    These are the vertices marching squares would produce (linear
    interpolation along each horizontal and vertical pair of pixel centres),
    without the ordering into polylines and without padding: nothing is
    returned outside the pixel centres' box ``[0, w - 1] x [0, h - 1]``.  It is
    several times faster than `outline_from_mask`, and is what the
    distance objectives use.

    Returns
    -------
    ndarray, shape (N, 2), float64
        ``(u, v)`` points, possibly empty.
    """
    arr = _as_image(coverage)
    above = arr > level
    bbox = nonzero_bbox(above)
    if bbox is None:
        return np.zeros((0, 2))
    r0, r1, c0, c1 = grow_bbox(bbox, arr.shape)
    return crossing_points(arr[r0:r1, c0:c1], above[r0:r1, c0:c1], level, c0, r0)


def grow_bbox(bbox, shape):
    """`nonzero_bbox`'s ``(r0, r1, c0, c1)`` grown by one pixel each way, clipped to an image of `shape`."""
    r0, r1, c0, c1 = bbox
    return max(r0 - 1, 0), min(r1 + 1, shape[0]), max(c0 - 1, 0), min(c1 + 1, shape[1])


def _nonzero2(a: np.ndarray):
    """``np.nonzero`` of a 2-D array, several times faster (via ``flatnonzero``)."""
    return np.divmod(np.flatnonzero(a), a.shape[1])


def crossing_points(vals, above, level, u0, v0) -> np.ndarray:
    """`level_crossings` of a window ``vals`` (``above = vals > level``) whose top-left pixel is ``(u0, v0)``.

    For callers that keep `above` and the window from an earlier step.
    """
    hr, hc = _nonzero2(above[:, 1:] != above[:, :-1])  # between (r, c) and (r, c + 1)
    vr, vc = _nonzero2(above[1:, :] != above[:-1, :])  # between (r, c) and (r + 1, c)
    a = vals[hr, hc].astype(float)
    th = (level - a) / (vals[hr, hc + 1] - a)
    a = vals[vr, vc].astype(float)
    tv = (level - a) / (vals[vr + 1, vc] - a)
    u = np.concatenate([hc + th, vc.astype(float)]) + u0
    v = np.concatenate([hr.astype(float), vr + tv]) + v0
    pts = np.column_stack([u, v])
    # a pixel exactly at the level is a crossing of each edge to an "above" neighbour: keep it once
    t = np.concatenate([th, tv])
    exact = (t == 0) | (t == 1)
    if exact.any():  # these are pixel centres: integer coordinates
        e = pts[exact].astype(np.int64)
        key = np.unique(e[:, 1] * (vals.shape[1] + u0 + 1) + e[:, 0])
        v_e, u_e = np.divmod(key, vals.shape[1] + u0 + 1)
        pts = np.concatenate([pts[~exact], np.column_stack([u_e, v_e]).astype(float)])
    return pts


# Marching-squares edges of a cell: 0 top (ul-ur), 1 right (ur-lr), 2 bottom (ll-lr), 3 left (ul-ll).
def level_segments(coverage, level: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """Marching-squares segments of the `level` iso-line, unordered, without padding.

    Every 2x2 cell of pixel centres that the iso-line crosses contributes one
    segment (two for a saddle, resolved by the cell's mean value), joining the
    crossing points on its edges.  The segments form the same polylines as
    `outline_contours` inside the image, but are neither ordered nor closed
    along the image border.  Used for length-weighted moments
    (`segment_inertia`).

    Returns
    -------
    p0, p1 : ndarray, shape (M, 2)
        End points ``(u, v)`` of the M segments.
    """
    arr = _as_image(coverage)
    above = arr > level
    bbox = nonzero_bbox(above)
    if bbox is None:
        return np.zeros((0, 2)), np.zeros((0, 2))
    r0, r1, c0, c1 = grow_bbox(bbox, arr.shape)
    return crossing_segments(arr[r0:r1, c0:c1], above[r0:r1, c0:c1], level, c0, r0)


def crossing_segments(vals, above, level, u0, v0):
    """`level_segments` of a window ``vals`` (``above = vals > level``) whose top-left pixel is ``(u0, v0)``."""
    H = above[:, 1:] != above[:, :-1]
    V = above[1:, :] != above[:-1, :]
    if H.shape[0] < 2 or V.shape[1] < 2:
        return np.zeros((0, 2)), np.zeros((0, 2))
    flags_all = (H[:-1], V[:, 1:], H[1:], V[:, :-1])
    r, c = _nonzero2(flags_all[0] | flags_all[1] | flags_all[2] | flags_all[3])
    if r.size == 0:
        return np.zeros((0, 2)), np.zeros((0, 2))
    ul = vals[r, c].astype(float)
    ur = vals[r, c + 1].astype(float)
    ll = vals[r + 1, c].astype(float)
    lr = vals[r + 1, c + 1].astype(float)
    flags = np.column_stack([f[r, c] for f in flags_all])
    with np.errstate(divide="ignore", invalid="ignore"):
        pts = np.empty((r.size, 4, 2))
        pts[:, 0, 0] = c + (level - ul) / (ur - ul)
        pts[:, 0, 1] = r
        pts[:, 1, 0] = c + 1
        pts[:, 1, 1] = r + (level - ur) / (lr - ur)
        pts[:, 2, 0] = c + (level - ll) / (lr - ll)
        pts[:, 2, 1] = r + 1
        pts[:, 3, 0] = c
        pts[:, 3, 1] = r + (level - ul) / (ll - ul)
    pts[..., 0] += u0
    pts[..., 1] += v0
    n_cross = flags.sum(axis=1)
    plain = n_cross == 2
    cell, edge = np.nonzero(flags[plain])
    sel = pts[plain][cell, edge].reshape(-1, 2, 2)
    p0, p1 = sel[:, 0], sel[:, 1]
    saddle = np.flatnonzero(n_cross == 4)
    if saddle.size:
        sp = pts[saddle]
        centre_above = (ul[saddle] + ur[saddle] + ll[saddle] + lr[saddle]) / 4 > level
        ul_cut = (ul[saddle] > level) != centre_above  # ul (and lr) isolated
        # ul & lr isolated: (top, left), (right, bottom); else ur & ll: (top, right), (left, bottom)
        a0 = np.where(ul_cut[:, None], sp[:, 0], sp[:, 0])
        a1 = np.where(ul_cut[:, None], sp[:, 3], sp[:, 1])
        b0 = np.where(ul_cut[:, None], sp[:, 1], sp[:, 3])
        b1 = np.where(ul_cut[:, None], sp[:, 2], sp[:, 2])
        p0 = np.concatenate([p0, a0, b0])
        p1 = np.concatenate([p1, a1, b1])
    return p0, p1


def resample_polyline(points, step_px: float, closed: bool = True) -> np.ndarray:
    """Resample a polyline at uniform arc length, at most `step_px` apart.

    The polyline is cut into ``n = ceil(length / step_px)`` equal pieces of its
    arc length (``n`` points for a closed polyline, ``n + 1`` for an open one),
    so that nearest-point distances to the result approximate point-to-curve
    distances within ``step_px / 2``, and unit point masses on it approximate
    a uniform line density.  Vertices are not kept (corners are cut by at most
    ``step_px / 2``).

    Parameters
    ----------
    points : (N, 2) array_like
        Polyline vertices; a closed polyline need not repeat its first point.
    step_px : float
        Largest spacing of the result, pixels (> 0).
    closed : bool
        Whether the last vertex joins the first.

    Returns
    -------
    ndarray, shape (M, 2)
    """
    pts = np.asarray(points, dtype=float)
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise ValueError(f"points must have shape (N, 2), got {pts.shape}")
    if not (step_px > 0 and math.isfinite(step_px)):
        raise ValueError(f"step_px must be a positive finite number, got {checks.plain(step_px)}")
    if len(pts) < 2:
        return pts.copy()
    if closed:
        pts = np.vstack([pts, pts[:1]])
    seg = np.hypot(*np.diff(pts, axis=0).T)
    keep = np.concatenate([[True], seg > 0])
    pts, seg = pts[keep], seg[seg > 0]
    if seg.size == 0:
        return pts[:1].copy()
    s = np.concatenate([[0.0], np.cumsum(seg)])
    n = max(int(math.ceil(s[-1] / step_px)), 1)
    t = np.linspace(0.0, s[-1], n + 1)
    if closed:
        t = t[:-1]
    return np.column_stack([np.interp(t, s, pts[:, 0]), np.interp(t, s, pts[:, 1])])


def polygon_pieces(points) -> list[np.ndarray]:
    """An outline as a list of ``(N_i, 2)`` float arrays: one array, or a list of pieces; checked finite."""
    if isinstance(points, (list, tuple)) and len(points) and np.ndim(points[0]) == 2:
        pieces = [np.asarray(p, dtype=float) for p in points]
    else:
        pieces = [np.asarray(points, dtype=float)]
    for p in pieces:
        if p.ndim != 2 or p.shape[1] != 2:
            raise ValueError(f"outline points must have shape (N, 2), got {p.shape}")
        if not np.all(np.isfinite(p)):
            raise ValueError("outline points contain NaN or infinite values")
    return pieces


def _even_odd_fill(pieces, width: int, height: int) -> np.ndarray:
    """Pixels whose centre is inside the polygon(s), even-odd rule, by scan lines."""
    toggles = np.zeros((height, width + 1), dtype=np.int8)
    for p in pieces:
        if len(p) < 3:
            continue
        p0, p1 = p, np.roll(p, -1, axis=0)
        vlo, vhi = np.minimum(p0[:, 1], p1[:, 1]), np.maximum(p0[:, 1], p1[:, 1])
        # a scan line v = y (a row of pixel centres) crosses an edge if vlo <= y < vhi
        y0 = np.clip(np.ceil(vlo), 0, height).astype(int)
        y1 = np.clip(np.ceil(vhi), 0, height).astype(int)
        counts = y1 - y0
        if counts.sum() == 0:
            continue
        edge = np.repeat(np.arange(len(p)), counts)
        y = np.repeat(y0, counts) + (np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts))
        a, b = p0[edge], p1[edge]
        x = a[:, 0] + (y - a[:, 1]) * (b[:, 0] - a[:, 0]) / (b[:, 1] - a[:, 1])
        col = np.clip(np.ceil(x), 0, width).astype(int)  # first pixel centre right of the crossing
        np.add.at(toggles, (y, col), 1)
    return (np.cumsum(toggles[:, :width], axis=1) & 1).astype(bool)


def mask_from_outline(points, image_size_px) -> np.ndarray:
    """Fill a closed polygon given in ``(u, v)`` pixel coordinates.

    A pixel is inside if its centre is inside the polygon (even-odd rule, so a
    list of pieces may contain holes; centres exactly on a left or top edge
    count as inside, on a right or bottom edge as outside).  Parts outside
    the image are clipped.

    Parameters
    ----------
    points : (N, 2) array_like, or list of them
        Polygon vertices (not repeating the first), or several polygons.
    image_size_px : (int, int)
        Image width and height.

    Returns
    -------
    ndarray of bool, shape (height, width)
    """
    w, h = checks.image_size_px(image_size_px)
    return _even_odd_fill(polygon_pieces(points), w, h)


def coverage_from_outline(points, image_size_px, supersample: int = 4) -> np.ndarray:
    """Anti-aliased coverage of a polygon: `mask_from_outline` on a finer grid, block-averaged.

    Each pixel is split into ``supersample x supersample`` sub-pixels; the
    result (float32, multiples of ``1 / supersample**2``) approximates the
    fraction of the pixel inside the polygon, like the renderer's coverage.
    """
    w, h = checks.image_size_px(image_size_px)
    s = int(supersample)
    if s < 1:
        raise ValueError(f"supersample must be a positive integer, got {checks.plain(supersample)}")
    fine = [(p + 0.5) * s - 0.5 for p in polygon_pieces(points)]
    return downsample_image(_even_odd_fill(fine, w * s, h * s), s)


# --------------------------------------------------------------------------
# inertia (thesis eqs. 6-9)
# --------------------------------------------------------------------------
def inertia(points, masses=None, normalise: bool = False):
    """Principal moments and axes of the 2-D inertia tensor of a point set (thesis eqs. 6-9).

    With point masses ``m_i`` (1 by default, as in the thesis) at ``(u_i, v_i)``
    and coordinates taken about the centroid ``c = sum m_i p_i / sum m_i``,
    ``x_i = u_i - c_u``, ``y_i = v_i - c_v``::

        I = [[ I_xx, I_xy],      I_xx =  sum m_i y_i**2    (about the u axis)
             [ I_xy, I_yy]]      I_yy =  sum m_i x_i**2    (about the v axis)
                                 I_xy = -sum m_i x_i y_i

    i.e. the inertia tensor (not the covariance): for an outline elongated
    along ``u`` the largest eigenvalue belongs to the eigenvector along ``v``.
    With ``normalise=True`` the tensor is divided by ``sum m_i`` (mean second
    moments, independent of how densely the outline is sampled).

    Parameters
    ----------
    points : (N, 2) array_like
        ``(u, v)`` points, N >= 1.
    masses : (N,) array_like, optional
        Non-negative masses with a positive sum; unit masses by default.
    normalise : bool
        Divide by the total mass.

    Returns
    -------
    eigenvalues : ndarray, shape (2,)
        ``(lambda1, lambda2)``, descending.
    eigenvectors : ndarray, shape (2, 2)
        Unit eigenvectors as columns, ``eigenvectors[:, k]`` for ``eigenvalues[k]``
        (sign arbitrary).
    centroid : ndarray, shape (2,)
    """
    pts = np.asarray(points, dtype=float)
    if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) == 0:
        raise ValueError(f"points must have shape (N, 2) with N >= 1, got {pts.shape}")
    m = np.ones(len(pts)) if masses is None else np.asarray(masses, dtype=float)
    if m.shape != (len(pts),) or np.any(m < 0) or not m.sum() > 0:
        raise ValueError("masses must be N non-negative numbers with a positive sum")
    total = m.sum()
    # sums, not `m @ ...`: BLAS calls are slow on small arrays on a busy machine
    centroid = (m[:, None] * pts).sum(axis=0) / total
    x, y = (pts - centroid).T
    ixx, iyy, ixy = (m * y * y).sum(), (m * x * x).sum(), -(m * x * y).sum()
    tensor = np.array([[ixx, ixy], [ixy, iyy]])
    if normalise:
        tensor /= total
    vals, vecs = np.linalg.eigh(tensor)
    return vals[::-1].copy(), vecs[:, ::-1].copy(), centroid


def segment_inertia(p0, p1, normalise: bool = True):
    """`inertia` of polyline segments with a uniform line density (mass = length).

    Exact moments of the segments ``p0[j] -> p1[j]``: by Simpson's rule (exact
    for second moments) each segment of length ``L`` is equivalent to masses
    ``L/6`` at its ends and ``2L/3`` at its midpoint.  This is the limit of
    unit masses on the outline resampled ever more densely (divided by the
    spacing), so it does not depend on how the outline was sampled.

    Returns
    -------
    eigenvalues, eigenvectors, centroid
        As `inertia`.
    """
    p0, p1 = np.asarray(p0, dtype=float), np.asarray(p1, dtype=float)
    length = np.hypot(*(p1 - p0).T)
    pts = np.concatenate([p0, p1, (p0 + p1) / 2])
    m = np.concatenate([length / 6, length / 6, 2 * length / 3])
    return inertia(pts, m, normalise=normalise)


# --------------------------------------------------------------------------
# pyramids
# --------------------------------------------------------------------------
def attenuation_image(intensity, background=None) -> np.ndarray:
    """Line-integral image ``-log(I / I0)`` of a raw (linear) X-ray intensity image, float32.

    A DRR-like render is linear in the path length while detector intensity
    falls as ``exp(-mu L)``: correlating the two directly biases the pose.
    Taking the logarithm makes them linear again (bone bright: compare with
    ``polarity="bright"``).  `background` is the unattenuated intensity I0
    (default: the image's maximum).  Images already log-processed by a
    fluoroscope's display chain need no such step.
    """
    img = np.asarray(intensity, dtype=np.float64)
    i0 = float(np.nanmax(img)) if background is None else float(background)
    if not i0 > 0:
        raise ValueError("the intensity image must have positive values (raw detector intensity)")
    return (-np.log(np.clip(img / i0, 1e-6, None))).astype(np.float32)


def downsample_image(img, factor: int) -> np.ndarray:
    """Block mean over ``factor x factor`` pixels (one level of an image pyramid).

    The image is first cropped to ``(height // factor * factor, width // factor * factor)``
    (dropping the last rows and columns), so that the coarse size is
    ``size // factor`` as `drrreg.fluoroscope` ``downsampled(factor)`` and
    coarse pixel ``(u_c, v_c)`` covers fine pixels ``factor * u_c ... factor * u_c + factor - 1``.
    A boolean mask becomes a coverage image.

    Returns
    -------
    ndarray, shape (height // factor, width // factor)
        float64 for float64 input, float32 otherwise.
    """
    arr = _as_image(img, "image")
    f = checks.downsampling_factor(factor, arr.shape[::-1])
    h, w = arr.shape[0] // f, arr.shape[1] // f
    dtype = np.float64 if arr.dtype == np.float64 else np.float32
    block = arr[: h * f, : w * f].reshape(h, f, w, f)
    return block.mean(axis=(1, 3), dtype=np.float64).astype(dtype)


def downsample_points(points, factor: int) -> np.ndarray:
    """Map fine ``(u, v)`` pixel coordinates to the coarse image of `downsample_image`: ``(p + 0.5) / factor - 0.5``."""
    if int(factor) != factor or factor < 1:
        raise ValueError(f"downsampling factor must be a positive integer, got {checks.plain(factor)}")
    return (np.asarray(points, dtype=float) + 0.5) / int(factor) - 0.5


