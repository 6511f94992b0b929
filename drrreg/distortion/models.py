"""Distortion models and their fitting to point correspondences.

`RadialDistortion` (closed-form pincushion/barrel plus S-distortion, the truth
of simulations) and `PolynomialDistortion` (bivariate polynomials observed ->
ideal, what a calibration estimates), `fit_distortion` of the latter to
observed/ideal point pairs, `undistort_points`, and `undistortion_error_px`
comparing two models up to the similarity that fixes an ideal image.
Conventions as in `drrreg.distortion`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.polynomial.polynomial as npoly

from ..checks import finite, finite_pair, plain, positive_pair
from .points import fit_similarity, rotate_uv, transform_uv, uv_points

__all__ = [
    "FitReport",
    "PolynomialDistortion",
    "RadialDistortion",
    "fit_distortion",
    "min_correspondences",
    "undistort_points",
    "undistortion_error_px",
]

_NEWTON_ITERATIONS = 50
_NEWTON_STEP_PX = 1e-10  # iterate until every step is below this...
_CONVERGED_PX = 1e-7  # ...and call a point converged when its residual is below this
_MAX_DEGREE = 7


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
        set_(self, "centre_px", finite_pair(self.centre_px, "centre_px"))
        radius = finite(self.radius_px, "radius_px")
        if radius <= 0:
            raise ValueError(f"radius_px must be a positive number of pixels, got {plain(self.radius_px)}")
        set_(self, "radius_px", radius)
        for name in ("k1", "k2", "s"):
            set_(self, name, finite(getattr(self, name), name))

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
        d = uv_points(uv_ideal, "uv_ideal") - self.centre_px
        rho2 = (d * d).sum(axis=1) / self.radius_px**2
        return self.centre_px + self._gain(rho2)[:, None] * rotate_uv(d, self.s * rho2)

    def undistort(self, uv_observed) -> np.ndarray:
        """Ideal pixels ``(u, v)`` of observed ones, shape (N, 2); NaN outside the valid range."""
        d = uv_points(uv_observed, "uv_observed") - self.centre_px
        rho = self._ideal_radius(np.hypot(d[:, 0], d[:, 1]) / self.radius_px)
        rho2 = rho * rho
        return self.centre_px + rotate_uv(d, -self.s * rho2) / self._gain(rho2)[:, None]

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
        raise ValueError(f"degree must be a whole number from 1 to {_MAX_DEGREE} (3 to 5 for distortion), "
                         f"got {plain(degree)}")
    return int(degree)


def _total_degree(degree: int) -> np.ndarray:
    """Mask of the ``(degree + 1, degree + 1)`` coefficient grid: ``i + j <= degree``."""
    i, j = np.indices((degree + 1, degree + 1))
    return i + j <= degree


def min_correspondences(degree) -> int:
    """The fewest correspondences `fit_distortion` accepts for a degree: twice the polynomial's terms.

    Examples
    --------
    >>> min_correspondences(3), min_correspondences(4), min_correspondences(5)
    (20, 30, 42)
    """
    degree = _check_degree(degree)
    return (degree + 1) * (degree + 2)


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
        set_(self, "centre_px", finite_pair(self.centre_px, "centre_px"))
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
        return _polyval(self._normalised(uv_points(uv_observed, "uv_observed")), self.coefficients)

    def distort(self, uv_ideal) -> np.ndarray:
        """Observed pixels ``(u, v)`` of ideal ones, shape (N, 2), by Newton's method.

        Starts from the inverse of the mapping's linearisation at the centre of
        its domain and iterates to 1e-7 px; points where the mapping folds or
        the iteration does not converge (far outside the fitted domain) are NaN.
        """
        target = uv_points(uv_ideal, "uv_ideal")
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
    obs, ideal = uv_points(observed_uv, "observed_uv"), uv_points(ideal_uv, "ideal_uv")
    if len(obs) != len(ideal):
        raise ValueError(f"observed_uv and ideal_uv must pair up, got {len(obs)} and {len(ideal)} points")
    if not (np.all(np.isfinite(obs)) and np.all(np.isfinite(ideal))):
        raise ValueError("observed_uv and ideal_uv must be finite: drop unmatched (NaN) points first")
    degree = _check_degree(degree)
    needed = min_correspondences(degree)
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
    return np.linalg.norm(transform_uv(fit_similarity(ours, theirs), ours) - theirs, axis=1)
