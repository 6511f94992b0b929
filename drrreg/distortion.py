"""Image-intensifier distortion: models, bead-plate calibration and resampling.

An image intensifier bends the picture a flat detector would form: its curved
input phosphor gives *pincushion* (points pushed outward, more so toward the
rim) and the Earth's magnetic field deflects its electrons into an
*S-distortion* (a rotation about the centre that grows with the radius).

Conventions (the same as `drrreg.fluoroscope`)
----------------------------------------------
Images are numpy arrays indexed ``[v, u]`` (row, column) of shape
``(height, width)``; sizes are written ``(width, height)``; pixel
``(u, v) = (0, 0)`` is the *centre* of the top-left pixel.  Point sets are
``(N, 2)`` arrays of ``(u, v)`` pixels.  *Observed* coordinates are those of
the image the intensifier delivers, *ideal* ones those of the undistorted
image that the pinhole model of `drrreg.fluoroscope` describes.  Every model
has ``distort(uv_ideal) -> uv_observed`` and ``undistort(uv_observed) ->
uv_ideal``; points with NaN coordinates (a projection behind the source) stay
NaN.

Models
------
`RadialDistortion`
    Closed-form pincushion/barrel plus S-distortion: the truth of simulations.
`PolynomialDistortion`
    Bivariate polynomials observed -> ideal: what a calibration estimates.

Calibration
-----------
`detect_beads` -> `match_grid` -> `fit_distortion`, or all three at once with
`calibrate_from_grid_image`, from an image of a regular bead plate (dark beads
on a bright background) or of a grid of dark lines (its bright cells are the
"beads": ``polarity="bright"`` and cell-sized diameters).  The ideal grid is a
similarity of the integer lattice fitted to the beads nearest the image
centre, where distortion is smallest: it fixes the scale, rotation and offset
of the ideal image, which the polynomial alone cannot tell apart from
distortion.  `bead_plate_image` and `line_grid_image` make synthetic
calibration images with a known distortion.

Images
------
`undistort_image` (observed -> ideal) and `distort_image` (ideal -> observed,
for simulation) resample with ``cv2.remap``, through tables of source pixels
that `remap_tables` caches per model, image size and direction (the frames
of a sequence share them);
`undistort_points` maps points.
`undistortion_error_px` compares two models up to the similarity that fixes
an ideal image (a calibration against the truth).
"""

from __future__ import annotations

import dataclasses
import functools
import heapq
import math
from dataclasses import dataclass

import cv2
import numpy as np
import numpy.polynomial.polynomial as npoly
from scipy.spatial import cKDTree
from skimage.filters import threshold_otsu

from .fluoroscope import pixel_grid, positive_pair

__all__ = [
    "CalibrationReport",
    "FitReport",
    "PolynomialDistortion",
    "RadialDistortion",
    "bead_plate_image",
    "calibrate_from_grid_image",
    "detect_beads",
    "distort_image",
    "fit_distortion",
    "line_grid_image",
    "match_grid",
    "remap_tables",
    "undistort_image",
    "undistort_points",
    "undistortion_error_px",
]

_NEWTON_ITERATIONS = 50
_NEWTON_STEP_PX = 1e-10  # iterate until every step is below this...
_CONVERGED_PX = 1e-7  # ...and call a point converged when its residual is below this
_MAX_DEGREE = 7
_MIN_GRID_POINTS = 9
_MATCH_TOLERANCE = 0.35  # of the local pitch: how far a bead may lie from its predicted position
_INTERPOLATION = {0: cv2.INTER_NEAREST, 1: cv2.INTER_LINEAR, 3: cv2.INTER_CUBIC}
_REMAP_DTYPES = (np.uint8, np.uint16, np.int16, np.float32, np.float64)
_SOURCE_METHOD = {"undistort": "distort", "distort": "undistort"}  # remap_tables direction -> the model's mapping
_TABLE_CACHE_SIZE = 8  # (model, image size, direction) combinations whose tables are kept


# --- small helpers ------------------------------------------------------------
def _uv(points, name: str) -> np.ndarray:
    pts = np.asarray(points, dtype=float)
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise ValueError(f"{name} must be an (N, 2) array of (u, v) pixels, got shape {pts.shape}")
    return pts


def _finite_pair(values, name: str) -> tuple[float, float]:
    arr = np.asarray(values, dtype=float)
    if arr.shape != (2,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be two finite numbers (u, v) in pixels, got {values!r}")
    return (float(arr[0]), float(arr[1]))


def _finite(value, name: str) -> float:
    if not np.isscalar(value) or not np.isfinite(value):
        raise ValueError(f"{name} must be a finite number, got {value!r}")
    return float(value)


def _image(image) -> np.ndarray:
    img = np.asarray(image)
    if img.ndim != 2 or min(img.shape) < 2:
        raise ValueError(f"image must be a 2D (height, width) array, got shape {img.shape}")
    if not (np.issubdtype(img.dtype, np.number) or img.dtype == bool):
        raise ValueError(f"image must be numeric, got dtype {img.dtype}")
    if not np.all(np.isfinite(img)):
        raise ValueError("image contains NaN or inf: fill undefined pixels (e.g. np.nan_to_num) first")
    return img


def _rotate(d: np.ndarray, angle) -> np.ndarray:
    """Rotate vectors ``d`` (N, 2) by ``angle`` (scalar or (N,)) radians, from +u toward +v."""
    c, s = np.cos(angle), np.sin(angle)
    return np.column_stack([c * d[:, 0] - s * d[:, 1], s * d[:, 0] + c * d[:, 1]])


def _similarity(src: np.ndarray, dst: np.ndarray, scale: float | None = None) -> np.ndarray:
    """Least-squares similarity ``dst ~ a src + b`` (3x3 matrix), optionally of fixed scale.

    In complex numbers ``z = u + i v`` the similarity is ``a z + b``; the
    least-squares ``a`` is ``sum(conj(zs) zd) / sum(|zs|^2)`` over the centred
    points, and its argument is also the best rotation for a fixed scale.
    (skimage's ``SimilarityTransform`` changed its estimation API in 0.26.)
    """
    zs, zd = src @ [1, 1j], dst @ [1, 1j]
    zs_c, zd_c = zs - zs.mean(), zd - zd.mean()
    a = np.vdot(zs_c, zd_c) / np.vdot(zs_c, zs_c).real
    if scale is not None:
        a = scale * a / abs(a)
    b = zd.mean() - a * zs.mean()
    return np.array([[a.real, -a.imag, b.real], [a.imag, a.real, b.imag], [0.0, 0.0, 1.0]])


def _apply(matrix: np.ndarray, pts: np.ndarray) -> np.ndarray:
    return pts @ matrix[:2, :2].T + matrix[:2, 2]


# --- the physical model: radial + S-distortion ---------------------------------
@dataclass(frozen=True)
class RadialDistortion:
    """Pincushion/barrel and S-distortion about a centre, in closed form.

    An ideal point at offset ``d = uv_ideal - centre_px`` and normalised
    radius ``rho = |d| / radius_px`` is observed at::

        uv_observed = centre_px + (1 + k1 rho^2 + k2 rho^4) R(s rho^2) d

    with ``R(a)`` the rotation by ``a`` radians from +u toward +v.  So ``k1`` and
    ``k2`` are dimensionless (the radial stretch at ``rho = 1`` is
    ``(k1 + k2) * radius_px`` pixels; ``k1 > 0`` is pincushion, ``k1 < 0``
    barrel) and ``s`` is the S-rotation in radians at ``rho = 1``.

    Parameters
    ----------
    centre_px : (float, float)
        Distortion centre ``(u, v)``, pixels.
    radius_px : float
        The radius that normalises ``rho``, pixels; `centred` uses half the
        image diagonal, so that ``rho = 1`` at the corners.
    k1, k2 : float
        Radial coefficients of ``rho^2`` and ``rho^4``.
    s : float
        S-distortion, radians of rotation at ``rho = 1``.

    Notes
    -----
    Range of validity: `distort` is one-to-one for ideal radii below
    `max_radius_px`, where ``d/drho [rho (1 + k1 rho^2 + k2 rho^4)]`` first
    vanishes (never for ``k1, k2 >= 0``; at ``rho = 1.8`` for ``k1 = -0.1``),
    far outside the image for intensifier-like magnitudes (``|k1|, |k2|``
    of a few hundredths).  `undistort` solves the radial equation by Newton's
    method to 1e-7 px and returns NaN for observed points beyond the image of
    that radius.

    Examples
    --------
    >>> d = RadialDistortion.centred((1024, 1024), k1=0.02, s=0.004)
    >>> d.distort([[1023.0, 1023.0]]).round(2)
    array([[1031.12, 1035.29]])
    >>> d.undistort(d.distort([[1023.0, 1023.0]])).round(6)
    array([[1023., 1023.]])
    """

    centre_px: tuple[float, float]
    radius_px: float
    k1: float = 0.0
    k2: float = 0.0
    s: float = 0.0

    def __post_init__(self):
        set_ = object.__setattr__
        set_(self, "centre_px", _finite_pair(self.centre_px, "centre_px"))
        radius = _finite(self.radius_px, "radius_px")
        if radius <= 0:
            raise ValueError(f"radius_px must be a positive number of pixels, got {self.radius_px!r}")
        set_(self, "radius_px", radius)
        for name in ("k1", "k2", "s"):
            set_(self, name, _finite(getattr(self, name), name))

    @classmethod
    def centred(cls, image_size_px, k1: float = 0.0, k2: float = 0.0, s: float = 0.0) -> RadialDistortion:
        """The distortion centred on an image, ``rho = 1`` at its corners.

        Parameters
        ----------
        image_size_px : (int, int)
            Image width and height, pixels.
        k1, k2, s : float
            As in the class.
        """
        w, h = positive_pair(image_size_px, "image_size_px", integer=True)
        return cls(((w - 1) / 2.0, (h - 1) / 2.0), math.hypot(w, h) / 2.0, k1, k2, s)

    @property
    def max_radius_px(self) -> float:
        """Ideal radius, pixels, up to which `distort` is one-to-one (``inf`` if always)."""
        # d/drho [rho g] = 1 + 3 k1 t + 5 k2 t^2 with t = rho^2; np.roots drops zero leading terms.
        roots = np.roots([5.0 * self.k2, 3.0 * self.k1, 1.0])
        t = [r.real for r in roots if abs(r.imag) < 1e-12 and r.real > 0]
        return self.radius_px * math.sqrt(min(t)) if t else math.inf

    def _gain(self, rho2: np.ndarray) -> np.ndarray:
        return 1.0 + self.k1 * rho2 + self.k2 * rho2 * rho2

    def distort(self, uv_ideal) -> np.ndarray:
        """Observed pixels ``(u, v)`` of ideal ones, shape (N, 2)."""
        d = _uv(uv_ideal, "uv_ideal") - self.centre_px
        rho2 = (d * d).sum(axis=1) / self.radius_px**2
        return self.centre_px + self._gain(rho2)[:, None] * _rotate(d, self.s * rho2)

    def undistort(self, uv_observed) -> np.ndarray:
        """Ideal pixels ``(u, v)`` of observed ones, shape (N, 2); NaN outside the valid range."""
        d = _uv(uv_observed, "uv_observed") - self.centre_px
        rho = self._ideal_radius(np.hypot(d[:, 0], d[:, 1]) / self.radius_px)
        rho2 = rho * rho
        return self.centre_px + _rotate(d, -self.s * rho2) / self._gain(rho2)[:, None]

    def _ideal_radius(self, r: np.ndarray) -> np.ndarray:
        """Solve ``rho (1 + k1 rho^2 + k2 rho^4) = r`` for rho (normalised radii) by Newton's method."""
        rho_max = self.max_radius_px / self.radius_px
        rho = np.minimum(r, rho_max)
        active = np.flatnonzero(np.isfinite(r))  # points still iterating
        with np.errstate(divide="ignore", invalid="ignore"):
            for _ in range(_NEWTON_ITERATIONS):
                x, t = rho[active], rho[active] ** 2
                step = (x * self._gain(t) - r[active]) / (1.0 + 3.0 * self.k1 * t + 5.0 * self.k2 * t * t)
                rho[active] = np.clip(x - step, 0.0, rho_max)
                active = active[np.abs(step) * self.radius_px > _NEWTON_STEP_PX]
                if not len(active):
                    break
            residual_px = np.abs(rho * self._gain(rho * rho) - r) * self.radius_px
        return np.where(residual_px <= _CONVERGED_PX, rho, np.nan)


# --- the calibrated model: bivariate polynomials ----------------------------------
def _check_degree(degree) -> int:
    if isinstance(degree, bool) or not isinstance(degree, (int, np.integer)) or not 1 <= degree <= _MAX_DEGREE:
        raise ValueError(f"degree must be a whole number from 1 to {_MAX_DEGREE} (3 to 5 for distortion), got {degree!r}")
    return int(degree)


def _total_degree(degree: int) -> np.ndarray:
    """Mask of the ``(degree + 1, degree + 1)`` coefficient grid: ``i + j <= degree``."""
    i, j = np.indices((degree + 1, degree + 1))
    return i + j <= degree


def _n_terms(degree: int) -> int:
    return (degree + 1) * (degree + 2) // 2


def _horner(t: np.ndarray, c: np.ndarray) -> np.ndarray:
    """``sum_j c[j] t^j`` by Horner's rule, in place (``c`` non-empty)."""
    acc = np.full_like(t, c[-1])
    for a in c[-2::-1]:
        acc *= t
        acc += a
    return acc


def _polyval(xy: np.ndarray, coefficients: np.ndarray) -> np.ndarray:
    """Evaluate polynomials ``coefficients[c]`` (polyval2d grids) at normalised points, shape (N, C).

    Horner's rule in ``x`` over polynomials in ``y``, skipping the zero
    coefficients of a total degree (``i + j > degree``): the same values as
    `numpy.polynomial.polynomial.polyval2d`, about five times faster.
    """
    x, y = np.ascontiguousarray(xy[:, 0]), np.ascontiguousarray(xy[:, 1])
    out = np.zeros((len(xy), len(coefficients)))
    for k, grid in enumerate(coefficients):
        acc = None
        for row in grid[::-1]:  # from the highest power of x
            nonzero = np.flatnonzero(row)
            if acc is not None:
                acc *= x
                if len(nonzero):
                    acc += _horner(y, row[: nonzero[-1] + 1])
            elif len(nonzero):
                acc = _horner(y, row[: nonzero[-1] + 1])
        if acc is not None:
            out[:, k] = acc
    return out


@dataclass(frozen=True, eq=False)
class PolynomialDistortion:
    """A smooth observed -> ideal mapping by bivariate polynomials.

    ``uv_ideal[c] = sum_ij coefficients[c, i, j] x^i y^j`` for ``c = 0`` (u)
    and 1 (v), over the terms of total degree ``i + j <= degree`` (the
    `numpy.polynomial.polynomial.polyval2d` convention, zero where
    ``i + j > degree``), in normalised observed coordinates
    ``(x, y) = (uv_observed - centre_px) / half_size_px``.  `fit_distortion`
    sets the normalisation to the bounding box of the fitted points, which is
    ``[-1, 1]^2``; outside it the polynomials extrapolate.

    Parameters
    ----------
    degree : int
        Total degree, 1 to 7; 3 to 5 for image intensifiers.
    centre_px, half_size_px : (float, float)
        Normalisation of the observed coordinates, pixels.
    coefficients : (2, degree + 1, degree + 1) array_like
        Coefficients of ideal u and v, pixels.
    """

    degree: int
    centre_px: tuple[float, float]
    half_size_px: tuple[float, float]
    coefficients: np.ndarray

    def __post_init__(self):
        degree = _check_degree(self.degree)
        set_ = object.__setattr__
        set_(self, "degree", degree)
        set_(self, "centre_px", _finite_pair(self.centre_px, "centre_px"))
        set_(self, "half_size_px", positive_pair(self.half_size_px, "half_size_px"))
        coef = np.array(self.coefficients, dtype=float)
        n = degree + 1
        if coef.shape != (2, n, n) or not np.all(np.isfinite(coef)) or np.any(coef[:, ~_total_degree(degree)]):
            raise ValueError(f"coefficients of a degree-{degree} polynomial must be a finite (2, {n}, {n}) array, "
                             f"zero where i + j > {degree}; got shape {coef.shape}")
        coef.flags.writeable = False
        set_(self, "coefficients", coef)

    def _normalised(self, uv: np.ndarray) -> np.ndarray:
        return (uv - self.centre_px) / self.half_size_px

    def undistort(self, uv_observed) -> np.ndarray:
        """Ideal pixels ``(u, v)`` of observed ones, shape (N, 2)."""
        return _polyval(self._normalised(_uv(uv_observed, "uv_observed")), self.coefficients)

    def distort(self, uv_ideal) -> np.ndarray:
        """Observed pixels ``(u, v)`` of ideal ones, shape (N, 2), by Newton's method.

        Starts from the inverse of the mapping's linearisation at the centre of
        its domain and iterates to 1e-7 px; points where the mapping folds or
        the iteration does not converge (far outside the fitted domain) are NaN.
        """
        target = _uv(uv_ideal, "uv_ideal")
        # Derivatives of ideal (u, v) along observed u and along observed v, per pixel.
        d_du = npoly.polyder(self.coefficients, axis=1) / self.half_size_px[0]
        d_dv = npoly.polyder(self.coefficients, axis=2) / self.half_size_px[1]
        linear = np.column_stack([d_du[:, 0, 0], d_dv[:, 0, 0]])  # at the domain centre
        uv = self.centre_px + np.linalg.solve(linear, (target - self.coefficients[:, 0, 0]).T).T
        active = np.flatnonzero(np.isfinite(uv).all(axis=1))  # points still iterating
        with np.errstate(invalid="ignore", over="ignore", divide="ignore"):
            for _ in range(_NEWTON_ITERATIONS):
                xy = self._normalised(uv[active])
                r = _polyval(xy, self.coefficients) - target[active]
                (a, c), (b, d) = _polyval(xy, d_du).T, _polyval(xy, d_dv).T
                det = a * d - b * c
                step = np.column_stack([d * r[:, 0] - b * r[:, 1], a * r[:, 1] - c * r[:, 0]]) / det[:, None]
                uv[active] -= step
                active = active[np.abs(step).max(axis=1) > _NEWTON_STEP_PX]
                if not len(active):
                    break
            error = np.abs(self.undistort(uv) - target).max(axis=1)
        uv[~(error <= _CONVERGED_PX)] = np.nan
        return uv


# --- fitting ---------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class FitReport:
    """How well a `PolynomialDistortion` fits its correspondences.

    Attributes
    ----------
    rms_residual_px, max_residual_px : float
        RMS and largest residual ``|undistort(observed) - ideal|`` over the
        points used, pixels.
    n_used, n_rejected : int
        Points kept, and rejected as outliers.
    residuals_px : (N,) ndarray
        Residual of every input point, used or not.
    inliers : (N,) bool ndarray
        Which points were used.
    """

    rms_residual_px: float
    max_residual_px: float
    n_used: int
    n_rejected: int
    residuals_px: np.ndarray
    inliers: np.ndarray


def _least_squares(design, ideal, inliers, degree) -> tuple[np.ndarray, np.ndarray]:
    coef, _, rank, _ = np.linalg.lstsq(design[inliers], ideal[inliers], rcond=None)
    if rank < design.shape[1]:
        raise ValueError(f"the points do not determine a degree-{degree} polynomial (they lie on a few lines "
                         "or curves): spread them over the image or lower the degree")
    return coef, np.linalg.norm(design @ coef - ideal, axis=1)


def fit_distortion(observed_uv, ideal_uv, degree: int = 5, *, outlier_k: float = 4.0, outlier_rounds: int = 2,
                   min_outlier_px: float = 0.5) -> tuple[PolynomialDistortion, FitReport]:
    """Fit a `PolynomialDistortion` (observed -> ideal) to point correspondences.

    Linear least squares, then up to ``outlier_rounds`` rounds that reject
    points whose residual exceeds ``median + outlier_k * 1.4826 * MAD`` of the
    residuals of the points in use (about 4 standard deviations of centroid
    noise for ``outlier_k = 4``), but never below ``min_outlier_px``, so that
    the systematic misfit of a low degree does not cost the outermost beads.
    Each round refits from all points under the new threshold.

    Parameters
    ----------
    observed_uv, ideal_uv : (N, 2) array_like
        Corresponding observed and ideal pixels, finite.
    degree : int
        Total polynomial degree, 1 to 7 (3 to 5 for intensifiers).  5 by
        default: radial distortion and its inverse are odd in the offset from
        the centre, so degree 4 adds only even terms to degree 3 (a 15 px
        pincushion of a 1024 px image undistorts to 0.02 px RMS at degree 3
        or 4, 0.0004 px at degree 5).  Needs at least twice as many points as
        terms: 20, 30 and 42 for degrees 3, 4 and 5.
    outlier_k : float
        Rejection threshold in robust standard deviations.
    outlier_rounds : int
        Rounds of rejection (0: plain least squares).
    min_outlier_px : float
        Residuals below this are never rejected, pixels.

    Returns
    -------
    PolynomialDistortion, FitReport

    Raises
    ------
    ValueError
        Shapes differ or are not (N, 2); non-finite points; too few points or
        points that do not span the plane; too many outliers.
    """
    obs, ideal = _uv(observed_uv, "observed_uv"), _uv(ideal_uv, "ideal_uv")
    if len(obs) != len(ideal):
        raise ValueError(f"observed_uv and ideal_uv must pair up, got {len(obs)} and {len(ideal)} points")
    if not (np.all(np.isfinite(obs)) and np.all(np.isfinite(ideal))):
        raise ValueError("observed_uv and ideal_uv must be finite: drop unmatched (NaN) points first")
    degree = _check_degree(degree)
    needed = 2 * _n_terms(degree)
    if len(obs) < needed:
        raise ValueError(f"fitting a degree-{degree} polynomial needs at least {needed} correspondences, "
                         f"got {len(obs)}: use more points or a lower degree")
    if not (outlier_k > 0 and min_outlier_px >= 0 and int(outlier_rounds) == outlier_rounds >= 0):
        raise ValueError("outlier_k must be positive, min_outlier_px non-negative and outlier_rounds a whole number >= 0")
    lo, hi = obs.min(axis=0), obs.max(axis=0)
    if np.any(hi - lo <= 0):
        raise ValueError("observed_uv must spread along both u and v")
    centre, half = (lo + hi) / 2.0, (hi - lo) / 2.0
    xy = (obs - centre) / half
    terms = _total_degree(degree)
    design = npoly.polyvander2d(xy[:, 0], xy[:, 1], [degree, degree])[:, terms.ravel()]
    inliers = np.ones(len(obs), dtype=bool)
    coef, residuals = _least_squares(design, ideal, inliers, degree)
    for _ in range(int(outlier_rounds)):
        used = residuals[inliers]
        median = np.median(used)
        threshold = max(median + outlier_k * 1.4826 * np.median(np.abs(used - median)), min_outlier_px)
        keep = residuals <= threshold
        if np.array_equal(keep, inliers):
            break
        if keep.sum() < needed:
            raise ValueError(f"only {keep.sum()} of {len(obs)} correspondences fit a degree-{degree} polynomial "
                             f"(needs {needed}): check the matching or lower the degree")
        inliers = keep
        coef, residuals = _least_squares(design, ideal, inliers, degree)
    coefficients = np.zeros((2, degree + 1, degree + 1))
    coefficients[:, terms] = coef.T
    model = PolynomialDistortion(degree, tuple(centre), tuple(half), coefficients)
    used = residuals[inliers]
    report = FitReport(float(np.sqrt(np.mean(used**2))), float(used.max()), int(inliers.sum()),
                       int((~inliers).sum()), residuals, inliers)
    return model, report


# --- calibration from an image of a bead plate or line grid ------------------------
def detect_beads(image, min_diameter_px: float = 3.0, max_diameter_px: float = 20.0,
                 polarity: str = "dark") -> np.ndarray:
    """Sub-pixel centres of round blobs (the beads of a dewarping phantom).

    The image is smoothed (Gaussian of 1 px) against noise; a morphological
    top-hat (black for dark beads, white for bright ones) with a square wider
    than ``max_diameter_px`` removes the background and its slow variations;
    Otsu's threshold of the top-hat separates blobs from background.
    Connected components whose area-equivalent diameter lies within the
    limits and that do not touch the image border (a cut bead has a biased
    centre) are kept, and each centre is the centroid of its pixels weighted
    by the top-hat signal above the threshold.

    Parameters
    ----------
    image : (h, w) array_like
        Grey image, finite.
    min_diameter_px, max_diameter_px : float
        Range of the diameter of a thresholded bead, pixels.
    polarity : {"dark", "bright"}
        Beads darker (radio-opaque beads on a radiograph) or brighter than
        the background (the cells of a grid of dark lines).

    Returns
    -------
    (N, 2) ndarray
        Bead centres ``(u, v)``, pixels, in no particular order; possibly empty.
    """
    img = _image(image).astype(np.float32)
    if not 0 < min_diameter_px <= max_diameter_px:
        raise ValueError(f"need 0 < min_diameter_px <= max_diameter_px, got {min_diameter_px!r} and {max_diameter_px!r}")
    if polarity not in ("dark", "bright"):
        raise ValueError(f"polarity must be 'dark' or 'bright', got {polarity!r}")
    side = 2 * math.ceil(max_diameter_px) + 1
    operation = cv2.MORPH_BLACKHAT if polarity == "dark" else cv2.MORPH_TOPHAT
    smooth = cv2.GaussianBlur(img, (0, 0), 1.0)
    signal = cv2.morphologyEx(smooth, operation, cv2.getStructuringElement(cv2.MORPH_RECT, (side, side)))
    if signal.max() <= signal.min():
        return np.empty((0, 2))
    level = threshold_otsu(signal)
    n, labels, stats, _ = cv2.connectedComponentsWithStats((signal > level).astype(np.uint8), connectivity=8)
    x, y, w, h, area = (stats[:, k] for k in (cv2.CC_STAT_LEFT, cv2.CC_STAT_TOP, cv2.CC_STAT_WIDTH,
                                                  cv2.CC_STAT_HEIGHT, cv2.CC_STAT_AREA))
    diameter = 2.0 * np.sqrt(area / np.pi)
    inside = (x > 0) & (y > 0) & (x + w < img.shape[1]) & (y + h < img.shape[0])
    keep = inside & (diameter >= min_diameter_px) & (diameter <= max_diameter_px)
    keep[0] = False  # label 0 is the background
    weight = np.clip(signal - level, 0.0, None).astype(float).ravel()
    lab = labels.ravel()
    grid = pixel_grid((img.shape[1], img.shape[0]))
    total = np.bincount(lab, weight, n)
    centres = np.column_stack([np.bincount(lab, weight * grid[:, 0], n), np.bincount(lab, weight * grid[:, 1], n)])
    return centres[keep] / total[keep, None]


def _lattice_vectors(pts, tree, centre, pitch_guess) -> tuple[np.ndarray, np.ndarray]:
    """The two lattice vectors near the centre, the first nearest +u, the second nearest +v."""
    central = tree.query(centre, k=min(len(pts), 25))[1]
    dist, nn = tree.query(pts[central], k=5)
    pitch = float(pitch_guess) if pitch_guess is not None else float(np.median(dist[:, 1]))
    vectors = (pts[nn[:, 1:]] - pts[central][:, None]).reshape(-1, 2)
    vectors = vectors[np.abs(dist[:, 1:].ravel() / pitch - 1.0) < 0.4]
    if len(vectors) < 8:
        raise ValueError(f"no grid structure: few neighbouring centroids lie about {pitch:.1f} px apart "
                         "(check pitch_px_guess)")
    # A square lattice's neighbour directions are theta + k 90 deg: average them as 4 * angle.
    coherence = np.mean(np.exp(4j * np.arctan2(vectors[:, 1], vectors[:, 0])))
    if abs(coherence) < 0.5:
        raise ValueError("no grid structure: neighbouring centroids are not along two perpendicular directions")
    theta = np.angle(coherence) / 4.0
    c1 = vectors @ [np.cos(theta), np.sin(theta)]
    c2 = vectors @ [-np.sin(theta), np.cos(theta)]
    first = np.abs(c1) >= np.abs(c2)
    if first.all() or not first.any():
        raise ValueError("no grid structure: the centroids lie along a single line")
    a1 = np.median(vectors[first] * np.sign(c1[first])[:, None], axis=0)
    a2 = np.median(vectors[~first] * np.sign(c2[~first])[:, None], axis=0)
    return a1, a2


def _seed(pts, tree, centre, a1, a2) -> int:
    """The centroid nearest the centre that has its four lattice neighbours (a stray blob has not)."""
    tolerance = _MATCH_TOLERANCE * min(np.linalg.norm(a1), np.linalg.norm(a2))
    candidates = tree.query(centre, k=min(len(pts), 25))[1]
    for k in candidates:
        dist, _ = tree.query(pts[k] + np.array([a1, -a1, a2, -a2]))
        if np.all(dist <= tolerance):
            return int(k)
    return int(candidates[0])


def _predict(q, parent, index_of, pts, a1, a2) -> tuple[np.ndarray, float]:
    """Predicted position of grid node ``q`` and the local pitch, from matched nodes around it.

    A local affine map of the matched nodes within two steps, when they span
    the plane; otherwise a step of the central lattice vectors from
    ``parent``, the matched neighbour that proposed ``q``.
    """
    near = [(q[0] + di, q[1] + dj) for di in range(-2, 3) for dj in range(-2, 3) if (q[0] + di, q[1] + dj) in index_of]
    if len(near) >= 3:
        design = np.column_stack([np.array(near, dtype=float), np.ones(len(near))])
        if np.linalg.matrix_rank(design) == 3:
            affine = np.linalg.lstsq(design, pts[[index_of[k] for k in near]], rcond=None)[0]
            return np.array([q[0], q[1], 1.0]) @ affine, float(min(np.linalg.norm(affine[0]), np.linalg.norm(affine[1])))
    step = (q[0] - parent[0]) * a1 + (q[1] - parent[1]) * a2
    return pts[index_of[parent]] + step, float(min(np.linalg.norm(a1), np.linalg.norm(a2)))


def match_grid(centroids, pitch_px_guess: float | None = None, centre_px=None) -> tuple[np.ndarray, np.ndarray]:
    """Integer grid coordinates of bead centroids on a (distorted) square lattice.

    Estimates the two lattice vectors from the nearest neighbours of the
    centroids near ``centre_px``, starts from the centroid nearest it that has
    its four neighbours where the lattice puts them, then grows
    outward ring by ring: each unmatched neighbour of a matched node is
    predicted by a local affine fit of the matched nodes around it, and takes
    the nearest unmatched centroid within 0.35 local pitches.  Following the
    local lattice this way tracks strong distortion toward the edges;
    spurious blobs away from the nodes stay unmatched.

    Parameters
    ----------
    centroids : (N, 2) array_like
        Bead centres ``(u, v)``, pixels (`detect_beads`).
    pitch_px_guess : float, optional
        Rough bead spacing near the centre, pixels; the median nearest-neighbour
        distance by default.
    centre_px : (float, float), optional
        Where to start (the image centre); the centre of the centroids'
        bounding box by default.

    Returns
    -------
    observed_uv : (M, 2) ndarray
        The matched centroids.
    grid_indices : (M, 2) int ndarray
        Their grid coordinates ``(i, j)``: ``i`` grows along the lattice axis
        nearest +u, ``j`` along the one nearest +v, ``(0, 0)`` at the start.

    Raises
    ------
    ValueError
        Fewer than 9 centroids, non-finite ones, or no regular grid: the
        neighbours are not at right angles and a common pitch, or fewer than
        half of the centroids fit one lattice.
    """
    pts = _uv(centroids, "centroids")
    if not np.all(np.isfinite(pts)):
        raise ValueError("centroids must be finite")
    if len(pts) < _MIN_GRID_POINTS:
        raise ValueError(f"need at least {_MIN_GRID_POINTS} bead centroids to find a grid, got {len(pts)}: "
                         "check the image and the detection settings")
    if pitch_px_guess is not None and not (np.isfinite(pitch_px_guess) and pitch_px_guess > 0):
        raise ValueError(f"pitch_px_guess must be a positive number of pixels, got {pitch_px_guess!r}")
    centre = (pts.min(axis=0) + pts.max(axis=0)) / 2.0 if centre_px is None else np.array(_finite_pair(centre_px, "centre_px"))
    tree = cKDTree(pts)
    a1, a2 = _lattice_vectors(pts, tree, centre, pitch_px_guess)
    seed = _seed(pts, tree, centre, a1, a2)
    index_of, used = {(0, 0): seed}, {seed}
    frontier = [(1, n, (0, 0)) for n in ((1, 0), (-1, 0), (0, 1), (0, -1))]  # (ring, node, proposed by)
    while frontier:
        _, q, parent = heapq.heappop(frontier)
        if q in index_of:
            continue
        predicted, pitch = _predict(q, parent, index_of, pts, a1, a2)
        dist, k = tree.query(predicted)
        if dist > _MATCH_TOLERANCE * pitch or k in used:
            continue
        index_of[q] = int(k)
        used.add(int(k))
        for n in ((q[0] + 1, q[1]), (q[0] - 1, q[1]), (q[0], q[1] + 1), (q[0], q[1] - 1)):
            if n not in index_of:
                heapq.heappush(frontier, (n[0] ** 2 + n[1] ** 2, n, q))
    if len(index_of) < max(_MIN_GRID_POINTS, len(pts) / 2):
        raise ValueError(f"no grid structure: only {len(index_of)} of {len(pts)} centroids lie on one regular "
                         "lattice (check pitch_px_guess and the detection settings)")
    indices = np.array(list(index_of.keys()), dtype=int)
    return pts[list(index_of.values())], indices


@dataclass(frozen=True, eq=False)
class CalibrationReport:
    """What `calibrate_from_grid_image` found.

    Attributes
    ----------
    n_detected, n_matched : int
        Blobs detected, and those matched to the grid.
    pitch_px : float
        Pitch of the ideal grid, pixels.
    ideal_from_grid : (3, 3) ndarray
        The similarity taking grid coordinates ``(i, j, 1)`` to ideal pixels.
    observed_uv : (n_matched, 2) ndarray
        The matched bead centres.
    grid_indices : (n_matched, 2) int ndarray
        Their grid coordinates.
    fit : FitReport
        Residuals of the polynomial fit (beads used and rejected, RMS, max).
    """

    n_detected: int
    n_matched: int
    pitch_px: float
    ideal_from_grid: np.ndarray
    observed_uv: np.ndarray
    grid_indices: np.ndarray
    fit: FitReport


def calibrate_from_grid_image(image, pitch_px: float | None = None, *, min_diameter_px: float = 3.0,
                              max_diameter_px: float = 20.0, polarity: str = "dark", degree: int = 5,
                              n_central: int = 25) -> tuple[PolynomialDistortion, CalibrationReport]:
    """Distortion correction from one image of a bead plate or line grid.

    `detect_beads`, `match_grid` from the image centre, then the ideal grid:
    the similarity of the integer lattice fitted to the ``n_central`` matched
    beads nearest the image centre (where distortion is smallest), of scale
    ``pitch_px`` if given; then `fit_distortion` of the observed beads to
    their ideal positions.

    For a grid of dark lines use ``polarity="bright"`` and diameters bracketing
    the cells (a square cell of side ``a`` has a diameter of ``1.13 a``): the
    centroids of the cells form the lattice.

    Parameters
    ----------
    image : (h, w) array_like
        The observed calibration image, finite.
    pitch_px : float, optional
        Bead spacing in the ideal image, pixels (the plate's pitch in mm times
        the magnification over the detector's pixel spacing); fitted to the
        central beads by default.
    min_diameter_px, max_diameter_px, polarity
        Passed to `detect_beads`.
    degree : int
        Polynomial degree, 3 to 5 (see `fit_distortion`).
    n_central : int
        Beads that define the ideal grid (at least 4).

    Returns
    -------
    PolynomialDistortion, CalibrationReport

    Raises
    ------
    ValueError
        A NaN image, too few beads for the degree, or no grid structure.
    """
    img = _image(image)
    if pitch_px is not None and not (np.isfinite(pitch_px) and pitch_px > 0):
        raise ValueError(f"pitch_px must be a positive number of pixels, got {pitch_px!r}")
    if int(n_central) != n_central or n_central < 4:
        raise ValueError(f"n_central must be a whole number >= 4, got {n_central!r}")
    needed = 2 * _n_terms(_check_degree(degree))
    centroids = detect_beads(img, min_diameter_px, max_diameter_px, polarity)
    if len(centroids) < needed:
        raise ValueError(f"found only {len(centroids)} beads, a degree-{degree} fit needs {needed}: check polarity "
                         "and min_diameter_px / max_diameter_px, or lower the degree")
    centre = ((img.shape[1] - 1) / 2.0, (img.shape[0] - 1) / 2.0)
    observed, indices = match_grid(centroids, pitch_px, centre)
    central = np.argsort(np.linalg.norm(observed - centre, axis=1))[: int(n_central)]
    ideal_from_grid = _similarity(indices[central].astype(float), observed[central],
                                  None if pitch_px is None else float(pitch_px))
    model, fit = fit_distortion(observed, _apply(ideal_from_grid, indices.astype(float)), degree)
    report = CalibrationReport(len(centroids), len(observed), float(np.hypot(*ideal_from_grid[:2, 0])),
                               ideal_from_grid, observed, indices, fit)
    return model, report


# --- points and images ----------------------------------------------------------------
def undistort_points(points, model) -> np.ndarray:
    """Ideal pixels of observed ones, ``model.undistort(points)``, shape (N, 2)."""
    return model.undistort(points)


def undistortion_error_px(model, reference, uv_observed) -> np.ndarray:
    """Distance between two models' undistortions of the same points, up to a similarity.

    The ideal image of a calibration is defined up to scale, rotation and
    offset (the ideal grid), as is that of any other model: the best
    least-squares similarity of ``model``'s ideal points onto ``reference``'s
    is removed before measuring.

    Parameters
    ----------
    model, reference
        Distortion models (``undistort``), e.g. a calibration and the truth.
    uv_observed : (N, 2) array_like
        Observed test points, pixels.

    Returns
    -------
    (N,) ndarray
        Per-point error, pixels.
    """
    ours, theirs = model.undistort(uv_observed), reference.undistort(uv_observed)
    if not (np.all(np.isfinite(ours)) and np.all(np.isfinite(theirs))):
        raise ValueError("the models do not undistort every test point: choose points inside their valid range")
    return np.linalg.norm(_apply(_similarity(ours, theirs), ours) - theirs, axis=1)


def _tables(model, image_size_px, direction: str) -> tuple[np.ndarray, np.ndarray]:
    w, h = image_size_px
    src = np.asarray(getattr(model, _SOURCE_METHOD[direction])(pixel_grid((w, h))), dtype=float).reshape(h, w, 2)
    with np.errstate(invalid="ignore"):
        outside = ~((src[..., 0] >= -0.5) & (src[..., 0] <= w - 0.5) & (src[..., 1] >= -0.5) & (src[..., 1] <= h - 0.5))
    src[outside] = 0.0
    maps = src.astype(np.float32)
    maps.flags.writeable = False
    outside.flags.writeable = False
    return maps, outside


def _model_key(model):
    """A hashable snapshot of a frozen dataclass model's parameters (arrays by their bytes), or None."""
    params = getattr(type(model), "__dataclass_params__", None)
    if params is None or not params.frozen or isinstance(model, type):
        return None
    key = [type(model)]
    for field in dataclasses.fields(model):
        value = getattr(model, field.name)
        if isinstance(value, np.ndarray):
            value = (value.dtype.str, value.shape, value.tobytes())
        try:
            hash(value)
        except TypeError:
            return None
        key.append((field.name, value))
    return tuple(key)


class _Keyed:
    """A model that hashes and compares by `_model_key`, for `functools.lru_cache`."""

    __slots__ = ("key", "model")

    def __init__(self, key, model):
        self.key, self.model = key, model

    def __hash__(self):
        return hash(self.key)

    def __eq__(self, other):
        return isinstance(other, _Keyed) and self.key == other.key


@functools.lru_cache(maxsize=_TABLE_CACHE_SIZE)
def _cached_tables(keyed: _Keyed, image_size_px, direction: str) -> tuple[np.ndarray, np.ndarray]:
    return _tables(keyed.model, image_size_px, direction)


def remap_tables(model, image_size_px, direction: str = "undistort") -> tuple[np.ndarray, np.ndarray]:
    """The resampling tables of `undistort_image` or `distort_image`, cached.

    For ``direction="undistort"`` pixel ``(u, v)`` of the ideal image is read
    at ``model.distort((u, v))`` of the observed one; for ``"distort"`` pixel
    ``(u, v)`` of the observed image at ``model.undistort((u, v))`` of the
    ideal one.  The sources are computed once per model, image size and
    direction, and the tables of the last 8 (model, size, direction)
    combinations are kept (9 MiB each for 1024 x 1024 pixels), keyed by the
    model's type and field values (array fields by their bytes), so that
    equal models share tables and a changed parameter gives new ones.  Only
    frozen dataclasses (`RadialDistortion`, `PolynomialDistortion`) whose
    fields are hashable or arrays are cached; other models are recomputed on
    every call.  ``remap_tables.cache_info()`` and
    ``remap_tables.cache_clear()`` are those of `functools.lru_cache`.

    Parameters
    ----------
    model
        Distortion model with ``distort`` (``"undistort"``) or ``undistort``
        (``"distort"``).
    image_size_px : (int, int)
        Image width and height, pixels.
    direction : {"undistort", "distort"}
        Which resampling the tables serve.

    Returns
    -------
    maps : (h, w, 2) float32 ndarray, read-only
        Source ``(u, v)`` of every output pixel, a ``CV_32FC2`` map for
        ``cv2.remap(image, maps, None, ...)``; 0 where ``outside``.
    outside : (h, w) bool ndarray, read-only
        Output pixels whose source lies outside the image (beyond its border
        ``-0.5 .. size - 0.5``) or where the model is undefined.

    Examples
    --------
    >>> d = RadialDistortion.centred((64, 48), k1=0.02)
    >>> maps, outside = remap_tables(d, (64, 48))
    >>> maps.shape, outside.shape
    ((48, 64, 2), (48, 64))
    >>> remap_tables(RadialDistortion.centred((64, 48), k1=0.02), (64, 48))[0] is maps  # an equal model: cached
    True
    """
    size = positive_pair(image_size_px, "image_size_px", integer=True)
    if direction not in _SOURCE_METHOD:
        raise ValueError(f"direction must be 'undistort' or 'distort', got {direction!r}")
    key = _model_key(model)
    if key is None:
        return _tables(model, size, direction)
    return _cached_tables(_Keyed(key, model), size, direction)


remap_tables.cache_info = _cached_tables.cache_info
remap_tables.cache_clear = _cached_tables.cache_clear


def _remap(image, model, direction: str, order: int, fill) -> np.ndarray:
    """``out[v, u] = image`` at the sources of `remap_tables`; ``fill`` where they lie outside or are undefined."""
    img = np.asarray(image)
    if img.ndim != 2 or min(img.shape) < 1:
        raise ValueError(f"image must be a 2D (height, width) array, got shape {img.shape}")
    if img.dtype.type not in _REMAP_DTYPES:
        raise ValueError(f"image dtype {img.dtype} cannot be resampled: convert it to uint8, uint16, int16, "
                         "float32 or float64")
    if order not in _INTERPOLATION:
        raise ValueError(f"order must be 0 (nearest), 1 (linear) or 3 (cubic), got {order!r}")
    img = np.ascontiguousarray(img)
    floating = np.issubdtype(img.dtype, np.floating)
    fill = (np.nan if floating else 0) if fill is None else fill
    if not floating and not np.isfinite(fill):
        raise ValueError(f"fill must be a finite number for a {img.dtype} image, got {fill!r}")
    h, w = img.shape
    maps, outside = remap_tables(model, (w, h), direction)
    out = cv2.remap(img, maps, None, _INTERPOLATION[order], borderMode=cv2.BORDER_REPLICATE)
    out[outside] = fill
    return out


def undistort_image(image, model, order: int = 1, fill=None) -> np.ndarray:
    """The ideal image of an observed one: ``out[v, u] = image at model.distort((u, v))``.

    The sources ``model.distort((u, v))`` of every pixel are those of
    `remap_tables` (``direction="undistort"``), cached, so that undistorting
    every frame of a sequence with one model and image size pays for them
    once (a second or two at 1024 x 1024 pixels for a `PolynomialDistortion`,
    whose inverse is iterative), and each frame then costs one ``cv2.remap``
    (milliseconds).

    Parameters
    ----------
    image : (h, w) array_like
        Observed image: uint8, uint16, int16, float32 or float64.
    model
        Distortion model with ``distort`` (`PolynomialDistortion`, `RadialDistortion`).
    order : {0, 1, 3}
        Nearest, bilinear or bicubic interpolation (``cv2.remap`` with float
        maps; OpenCV 4 quantises the interpolation weights to 1/32 pixel).
    fill : float, optional
        Value of ideal pixels that see outside the observed image or where the
        model is undefined; NaN for float images, 0 otherwise.

    Returns
    -------
    (h, w) ndarray
        Same size and dtype as ``image``.
    """
    return _remap(image, model, "undistort", order, fill)


def distort_image(image, model, order: int = 1, fill=None) -> np.ndarray:
    """The observed image of an ideal one, for simulation: ``out[v, u] = image at model.undistort((u, v))``.

    Values are resampled, not redistributed: the brightness change of the
    intensifier's local magnification is not modelled.  Parameters as in
    `undistort_image` (the model needs ``undistort``); the sources are those
    of `remap_tables` with ``direction="distort"``, cached likewise.
    """
    return _remap(image, model, "distort", order, fill)


# --- synthetic calibration images -----------------------------------------------------------
def _render(image_size_px, pattern, distortion, supersample: int = 4) -> np.ndarray:
    """Mean of ``pattern(ideal uv)`` over ``supersample^2`` points of each observed pixel.

    The ideal positions of the sub-pixel points come from the undistortion of
    the pixel centre and its derivatives (forward differences over half a
    pixel): a linearisation good to about 1e-4 px for intensifier distortion,
    for three undistortions instead of ``supersample^2``.
    """
    w, h = positive_pair(image_size_px, "image_size_px", integer=True)
    grid = pixel_grid((w, h))
    if distortion is None:
        centre, along_u, along_v = grid, np.array([1.0, 0.0]), np.array([0.0, 1.0])
    else:
        centre = distortion.undistort(grid)
        along_u = (distortion.undistort(grid + (0.5, 0.0)) - centre) / 0.5
        along_v = (distortion.undistort(grid + (0.0, 0.5)) - centre) / 0.5
    offsets = (np.arange(supersample) + 0.5) / supersample - 0.5
    total = np.zeros(len(grid))
    for dv in offsets:
        for du in offsets:
            total += pattern(centre + du * along_u + dv * along_v)
    return (total / supersample**2).reshape(h, w)


def _plate_coordinates(uv, image_size_px, pitch_px, rotation_deg) -> np.ndarray:
    """Ideal pixels in units of the pitch, in the plate's axes, from the image centre."""
    w, h = image_size_px
    return _rotate(uv - ((w - 1) / 2.0, (h - 1) / 2.0), -math.radians(rotation_deg)) / pitch_px


def _noisy(image, noise_sigma, seed) -> np.ndarray:
    if not (np.isfinite(noise_sigma) and noise_sigma >= 0):
        raise ValueError(f"noise_sigma must be a non-negative number, got {noise_sigma!r}")
    return (image + np.random.default_rng(seed).normal(0.0, noise_sigma, image.shape)).astype(np.float32)


def bead_plate_image(image_size_px=(1024, 1024), pitch_px: float = 40.0, bead_diameter_px: float = 6.0,
                     distortion=None, noise_sigma: float = 0.02, seed: int = 0,
                     rotation_deg: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """A synthetic radiograph of a bead plate, with the true bead positions.

    Spherical beads on a square lattice centred on the image, background 1
    and bead centres 0.5 (attenuation along the chord through a sphere),
    seen through ``distortion``: each observed pixel averages the ideal
    pattern at the undistorted positions of 4 x 4 sub-pixel points (exact
    anti-aliasing of the distorted beads, without a resampling blur), then
    Gaussian noise is added.

    Parameters
    ----------
    image_size_px : (int, int)
        Width and height, pixels.
    pitch_px, bead_diameter_px : float
        Bead spacing and diameter in the ideal image, pixels.
    distortion : optional
        Model with ``undistort`` and ``distort`` (e.g. `RadialDistortion`); none by default.
    noise_sigma : float
        Standard deviation of additive Gaussian noise (background = 1).
    seed : int
        Seed of the noise.
    rotation_deg : float
        Rotation of the plate on the detector, degrees from +u toward +v.

    Returns
    -------
    image : (h, w) float32 ndarray
    ideal_uv : (N, 2) ndarray
        Ideal centres of the beads whose observed centres lie at least a bead
        diameter inside the image (the detectable ones), row by row.
    """
    size = positive_pair(image_size_px, "image_size_px", integer=True)
    if not (0 < bead_diameter_px < pitch_px):
        raise ValueError(f"need 0 < bead_diameter_px < pitch_px, got {bead_diameter_px!r} and {pitch_px!r}")
    radius = bead_diameter_px / (2.0 * pitch_px)  # in pitches

    def pattern(uv):
        q = _plate_coordinates(uv, size, pitch_px, rotation_deg)
        r2 = ((q - np.round(q)) ** 2).sum(axis=1) / radius**2
        return 1.0 - 0.5 * np.sqrt(np.clip(1.0 - r2, 0.0, None))

    image = _noisy(_render(size, pattern, distortion), noise_sigma, seed)
    n = math.ceil(math.hypot(*size) / pitch_px)
    j, i = np.mgrid[-n : n + 1, -n : n + 1]
    lattice = np.column_stack([i.ravel(), j.ravel()]) * pitch_px
    ideal = _rotate(lattice, math.radians(rotation_deg)) + ((size[0] - 1) / 2.0, (size[1] - 1) / 2.0)
    observed = ideal if distortion is None else distortion.distort(ideal)
    margin = bead_diameter_px
    with np.errstate(invalid="ignore"):
        inside = np.all((observed >= margin - 0.5) & (observed <= np.array(size) - 0.5 - margin), axis=1)
    return image, ideal[inside]


def line_grid_image(image_size_px=(1024, 1024), pitch_px: float = 40.0, line_width_px: float = 3.0,
                    distortion=None, noise_sigma: float = 0.02, seed: int = 0, rotation_deg: float = 0.0) -> np.ndarray:
    """A synthetic radiograph of a grid of dark lines (background 1, lines 0.5).

    Lines every ``pitch_px`` along both axes of the ideal image, crossing at
    the image centre, rendered like `bead_plate_image` (4 x 4 supersampling
    through ``distortion``, then Gaussian noise).  The cells between the lines
    are bright squares of side ``pitch_px - line_width_px``, centred on the
    lattice ``centre + pitch_px * (i + 1/2, j + 1/2)`` (before rotation).

    Parameters
    ----------
    image_size_px, distortion, noise_sigma, seed, rotation_deg
        As in `bead_plate_image` (``distortion`` needs only ``undistort``).
    pitch_px, line_width_px : float
        Line spacing and width in the ideal image, pixels.

    Returns
    -------
    (h, w) float32 ndarray
    """
    size = positive_pair(image_size_px, "image_size_px", integer=True)
    if not (0 < line_width_px < pitch_px):
        raise ValueError(f"need 0 < line_width_px < pitch_px, got {line_width_px!r} and {pitch_px!r}")
    half_width = line_width_px / (2.0 * pitch_px)  # in pitches

    def pattern(uv):
        q = _plate_coordinates(uv, size, pitch_px, rotation_deg)
        on_line = np.any(np.abs(q - np.round(q)) < half_width, axis=1)
        return 1.0 - 0.5 * on_line

    return _noisy(_render(size, pattern, distortion), noise_sigma, seed)
