"""Fluoroscope calibration: a camera from the markers of a calibration object (DLT).

Calibration object (DLT)
    `calibrate_dlt` takes the 3D positions of the markers of a calibration
    object (mm, world frame) and their 2D positions in one image (pixels, the
    convention of `drrreg.fluoroscope`: ``(0, 0)`` is the centre of the
    top-left pixel, u right, v down).  It solves the direct linear
    transformation for the 3x4 projection matrix P with Hartley's
    conditioning, decomposes P into a `PerspectiveFluoroscope`, then refines
    ``fx, fy, cx, cy`` (skew optional, 0 by default), the source orientation
    and the source position by non-linear least squares of the reprojection
    error.  The markers must not all lie in one plane: a planar object cannot
    give P by DLT (use a 3D cage, or two planes at an angle).

    Focal lengths come out in pixels.  ``SID = fx * pixel_spacing_u``, so the
    nominal detector spacing along u gives SID in mm; the pixel aspect
    ``fx / fy`` gives the spacing along v.  Without a spacing the fluoroscope
    has spacing 1 along u and its ``source_to_image_mm`` is SID in pixels.

The camera files of XROMM tools (XMALab DLT coefficients, Autoscoper MayaCam)
and calibration-point CSV files are read and written by `drrreg.io.cameras`.
"""

from __future__ import annotations

import logging
import math

import numpy as np
import scipy.optimize
from scipy.spatial import cKDTree

from .checks import plain
from .errors import GeometryError
from .fluoroscope import PerspectiveFluoroscope
from .io.cameras import fluoroscope_from_camera_matrix, read_calibration_points
from .pose import rigid, rotation_from_angles

__all__ = [
    "calibrate_dlt",
    "calibrate_dlt_file",
    "calibration_cage",
    "dlt_projection_matrix",
]

logger = logging.getLogger(__name__)

MIN_POINTS = 6
#: Reprojection RMS, px, above which a calibration is suspect (marker positions of one pixel give well under 1 px).
SUSPECT_RMS_PX = 2.0
#: Out-of-plane (or off-line) spread, relative to the largest, below which points count as planar (collinear).
FLATNESS_TOLERANCE = 1e-3


def _check_points(points_mm, uv_px) -> tuple[np.ndarray, np.ndarray]:
    """Validate 3D-2D correspondences for a DLT (shape, finiteness, count, duplicates, spread)."""
    pts = np.asarray(points_mm, dtype=float)
    uv = np.asarray(uv_px, dtype=float)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points_mm must have shape (N, 3), got {pts.shape}")
    if uv.shape != (len(pts), 2):
        raise ValueError(f"uv_px must have shape ({len(pts)}, 2), one (u, v) per point, got {uv.shape}")
    bad = np.flatnonzero(~np.all(np.isfinite(np.column_stack([pts, uv])), axis=1))
    if len(bad):
        raise ValueError(f"point {bad[0]} (counting from 0) has a NaN or infinite coordinate; "
                         f"remove or fix the {len(bad)} such point(s)")
    if len(pts) < MIN_POINTS:
        raise ValueError(f"a DLT needs at least {MIN_POINTS} points that are not coplanar, got {len(pts)}")
    extent = float(np.ptp(pts, axis=0).max())
    pairs = sorted(cKDTree(pts).query_pairs(r=1e-9 * extent + 1e-12)) if extent > 0 else [(0, 1)]
    if pairs:
        i, j = pairs[0]
        raise ValueError(f"points {i} and {j} (counting from 0) have the same world position "
                         f"{pts[i].tolist()}: each marker must appear once")
    spread = _spread(pts)
    if spread[1] <= FLATNESS_TOLERANCE * spread[0]:
        raise ValueError("the calibration points are collinear: a DLT needs markers spread in 3D "
                         "(a cage, or two planes at an angle)")
    if spread[2] <= FLATNESS_TOLERANCE * spread[0]:
        raise ValueError("the calibration points are coplanar: a planar calibration object cannot give the "
                         "projection matrix by DLT; use a 3D object (a cage) or two planes at an angle")
    # A plane and one point off it leave the DLT two solutions (Hartley & Zisserman, sec. 7.1).
    centred = pts - pts.mean(axis=0)
    farthest = int(np.argmax(np.abs(centred @ np.linalg.svd(centred)[2][2])))
    rest = _spread(np.delete(pts, farthest, axis=0))
    if rest[2] <= FLATNESS_TOLERANCE * rest[0]:
        raise ValueError(f"all calibration points but point {farthest} (counting from 0) are coplanar: a plane "
                         "and one point cannot give the projection matrix by DLT; add markers off the plane")
    return pts, uv


def _spread(pts: np.ndarray) -> np.ndarray:
    """Singular values of the centred points: their spread along the principal axes."""
    return np.linalg.svd(pts - pts.mean(axis=0), compute_uv=False)


def _image_size(image_size_px) -> tuple[int, int]:
    """``(width, height)``, validated as a fluoroscope validates it."""
    return PerspectiveFluoroscope(1.0, 1.0, image_size_px).image_size_px


def _check_in_image(uv: np.ndarray, image_size_px) -> tuple[int, int]:
    w, h = _image_size(image_size_px)
    outside = np.flatnonzero((uv[:, 0] < -0.5) | (uv[:, 0] > w - 0.5) | (uv[:, 1] < -0.5) | (uv[:, 1] > h - 0.5))
    if len(outside):
        i = outside[0]
        raise ValueError(f"point {i} (counting from 0) at (u, v) = ({uv[i, 0]:g}, {uv[i, 1]:g}) px lies outside "
                         f"the {w}x{h} image ({len(outside)} such point(s)): check image_size_px and that u, v "
                         "are pixels from the centre of the top-left pixel")
    return w, h


def _conditioning(x: np.ndarray) -> np.ndarray:
    """Hartley's similarity: centroid to the origin, mean distance sqrt(dim)."""
    dim = x.shape[1]
    centroid = x.mean(axis=0)
    scale = math.sqrt(dim) / np.linalg.norm(x - centroid, axis=1).mean()
    T = np.eye(dim + 1)
    T[:dim, :dim] *= scale
    T[:dim, dim] = -scale * centroid
    return T


def _homogeneous(x: np.ndarray) -> np.ndarray:
    return np.column_stack([x, np.ones(len(x))])


def dlt_projection_matrix(points_mm, uv_px) -> np.ndarray:
    """Projection matrix P by the normalised direct linear transformation.

    Parameters
    ----------
    points_mm : (N, 3) array_like
        World positions of N >= 6 markers, not coplanar.
    uv_px : (N, 2) array_like
        Their pixel positions.

    Returns
    -------
    P : ndarray, shape (3, 4)
        Scaled to unit Frobenius norm, signed so that the points lie in front
        of the source (positive third homogeneous coordinate).

    Raises
    ------
    ValueError
        For fewer than 6 points, NaN, duplicate points, collinear or coplanar
        points.
    GeometryError
        For points that determine no projection, or pixel coordinates that are
        a mirror image of a projection (the points behind the source).
    """
    return _dlt(*_check_points(points_mm, uv_px))


def _dlt(pts: np.ndarray, uv: np.ndarray) -> np.ndarray:
    T3, T2 = _conditioning(pts), _conditioning(uv)
    X = _homogeneous(pts) @ T3.T
    x = _homogeneous(uv) @ T2.T
    zero = np.zeros_like(X)
    A = np.vstack([np.hstack([X, zero, -x[:, :1] * X]), np.hstack([zero, X, -x[:, 1:2] * X])])
    _, s, vt = np.linalg.svd(A, full_matrices=False)
    if s[-2] <= 1e-10 * s[0]:
        raise GeometryError("the calibration points do not determine a projection (a degenerate arrangement); "
                         "add markers spread in 3D")
    P = np.linalg.solve(T2, vt[-1].reshape(3, 4)) @ T3
    P /= np.linalg.norm(P) * np.sign(np.linalg.det(P[:, :3]))
    w = _homogeneous(pts) @ P[2]
    if np.all(w < 0):
        raise GeometryError("the pixel coordinates are a mirror image of a projection (the points come out behind "
                         "the source): is v measured upward from the bottom? drrreg's v runs down from the "
                         "top row; convert with v = (height - 1) - v")
    if np.any(w <= 0):
        raise GeometryError("the calibration fits no camera: the points fall on both sides of the source; "
                         "check that each (u, v) belongs to its (X, Y, Z)")
    return P


# --------------------------------------------------------------------------
# refinement
# --------------------------------------------------------------------------
def _unpack(params: np.ndarray, R0: np.ndarray, estimate_skew: bool):
    fx, fy, cx, cy = params[:4]
    skew = params[4] if estimate_skew else 0.0
    k = 5 if estimate_skew else 4
    R = R0 @ rotation_from_angles(params[k:k + 3], "rotvec")  # world_from_source rotation
    return np.array([[fx, skew, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]]), R, params[k + 3:k + 6]


def _residuals(params, R0, estimate_skew, pts, uv) -> np.ndarray:
    K, R, source = _unpack(params, R0, estimate_skew)
    uvw = ((pts - source) @ R) @ K.T
    return (uvw[:, :2] / uvw[:, 2:3] - uv).ravel()


def _rms(residuals_uv: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum(residuals_uv ** 2, axis=1))))


def calibrate_dlt(points_mm, uv_px, image_size_px, pixel_spacing_mm: float | None = None,
                  estimate_skew: bool = False, markers_file: str | None = None
                  ) -> tuple[PerspectiveFluoroscope, dict]:
    """Calibrate a fluoroscope from markers of a 3D calibration object seen in one image.

    DLT (`dlt_projection_matrix`), decomposition, then Levenberg-Marquardt
    refinement of the reprojection error over ``fx, fy, cx, cy`` (and skew if
    `estimate_skew`), the rotation of the source frame (a rotation vector,
    deg, about the DLT's source axes) and the source position (mm).

    Parameters
    ----------
    points_mm : (N, 3) array_like
        World positions of N >= 6 markers, not coplanar, mm.
    uv_px : (N, 2) array_like
        Their pixel positions (``(0, 0)`` the centre of the top-left pixel, v down).
    image_size_px : (int, int)
        Width and height of the image, pixels; every point must lie inside.
    pixel_spacing_mm : float, optional
        Nominal detector pixel spacing along u, mm: sets SID in mm.  Without
        it SID is reported in pixels (spacing 1 along u).
    estimate_skew : bool
        Refine the skew ``K[0, 1]`` too (it is 0 for a real detector).
    markers_file : str, optional
        The file the markers came from, named in the warnings.

    Returns
    -------
    fluoroscope : PerspectiveFluoroscope
    report : dict
        ``rms_reprojection_px`` (root mean square of the per-point distance
        between measured and reprojected position, as OpenCV and XMALab
        report it), ``max_reprojection_px``, ``reprojection_error_px`` (per
        point), ``residuals_px`` (reprojected minus measured ``(du, dv)`` per
        point), ``dlt_rms_reprojection_px`` (before refinement),
        ``source_to_image`` and ``source_to_image_unit`` ("mm" or "px"),
        ``focal_length_px``, ``pixel_aspect`` (``fx / fy``, the spacing along v
        over that along u), ``principal_point_px``, ``skew_px``,
        ``source_position_mm``, ``world_from_source``, ``n_points``,
        ``uncertainty`` (one standard deviation from the Jacobian at the
        solution: ``focal_length_px``, ``principal_point_px``,
        ``source_to_image``, ``rotation_deg`` about the source axes,
        ``source_position_mm``, and ``skew_px`` when estimated) and ``notes``.

    A fit whose reprojection RMS exceeds `SUSPECT_RMS_PX` or whose principal
    point lies outside the image is returned, with a logged warning giving
    the figures (also in ``notes``): mismatched markers, a wrong image size
    or a distorted image are likely.

    Raises
    ------
    ValueError
        For degenerate input (fewer than 6 points, NaN, duplicates, collinear
        or coplanar points, points outside the image) or a non-positive pixel
        spacing; a `GeometryError` (a ``ValueError`` too) where the points
        determine no camera or come out behind the source (a mirrored image
        convention).
    """
    pts, uv = _check_points(points_mm, uv_px)
    size = _check_in_image(uv, image_size_px)
    if pixel_spacing_mm is not None and not (np.isfinite(pixel_spacing_mm) and pixel_spacing_mm > 0):
        raise ValueError(f"pixel_spacing_mm must be a positive spacing along u (mm), got {plain(pixel_spacing_mm)}")
    spacing = 1.0 if pixel_spacing_mm is None else float(pixel_spacing_mm)
    linear = PerspectiveFluoroscope.from_projection_matrix(_dlt(pts, uv), size, spacing)
    R0 = linear.world_from_source[:3, :3]
    K0 = linear.pixel_from_camera
    start = [K0[0, 0], K0[1, 1], K0[0, 2], K0[1, 2]] + ([K0[0, 1]] if estimate_skew else []) + [0.0, 0.0, 0.0]
    start = np.array(start + linear.source_position_mm.tolist())
    fit = scipy.optimize.least_squares(_residuals, start, args=(R0, estimate_skew, pts, uv), method="lm",
                                       x_scale="jac", xtol=1e-12, ftol=1e-12, gtol=1e-12)
    K, R, source = _unpack(fit.x, R0, estimate_skew)
    fluoro = fluoroscope_from_camera_matrix(K, rigid(R, source), size, spacing)
    return fluoro, _report(fluoro, linear, fit, pts, uv, estimate_skew, pixel_spacing_mm is None, markers_file)


def _report(fluoro, linear, fit, pts, uv, estimate_skew: bool, spacing_missing: bool, markers_file=None) -> dict:
    residuals = fluoro.project(pts) - uv
    dof = residuals.size - len(fit.x)  # >= 1: at least 6 points, at most 11 parameters
    cov = np.linalg.pinv(fit.jac.T @ fit.jac) * float(np.sum(residuals ** 2)) / dof
    sigma = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    k = 5 if estimate_skew else 4
    spacing_u = fluoro.pixel_spacing_mm[0]
    unit = "px" if spacing_missing else "mm"
    uncertainty = {
        "focal_length_px": sigma[:2].tolist(),
        "principal_point_px": sigma[2:4].tolist(),
        "source_to_image": float(sigma[0] * spacing_u),
        "rotation_deg": sigma[k:k + 3].tolist(),
        "source_position_mm": sigma[k + 3:k + 6].tolist(),
    }
    if estimate_skew:
        uncertainty["skew_px"] = float(sigma[4])
    notes = []
    if spacing_missing:
        notes.append("pixel_spacing_mm was not given: source_to_image is SID in pixels (the fluoroscope's "
                     "source_to_image_mm and pixel_spacing_mm are in pixel units); give the detector's pixel "
                     "spacing along u for SID in mm")
    rms = _rms(residuals)
    (w, h), (cx, cy) = fluoro.image_size_px, fluoro.principal_point_px
    if rms > SUSPECT_RMS_PX:
        notes.append(f"suspect fit: reprojection RMS {rms:.3g} px (above {SUSPECT_RMS_PX:g} px); check that each "
                     "marker's 3D position and pixel position belong together, and the image's distortion")
    if not (-0.5 <= cx <= w - 0.5 and -0.5 <= cy <= h - 0.5):
        notes.append(f"suspect fit: the principal point ({cx:.1f}, {cy:.1f}) px lies outside the {w}x{h} px image; "
                     "check the image size and the markers")
    for note in notes[1 if spacing_missing else 0:]:
        logger.warning("%s%s", f"{markers_file}: " if markers_file else "", note)
    fx, fy = fluoro.focal_length_px
    return {
        "n_points": len(pts),
        "rms_reprojection_px": rms,
        "max_reprojection_px": float(np.linalg.norm(residuals, axis=1).max()),
        "dlt_rms_reprojection_px": _rms(linear.project(pts) - uv),
        "reprojection_error_px": np.linalg.norm(residuals, axis=1).tolist(),
        "residuals_px": residuals.tolist(),
        "source_to_image": fluoro.source_to_image_mm,
        "source_to_image_unit": unit,
        "pixel_spacing_mm": None if spacing_missing else list(fluoro.pixel_spacing_mm),
        "focal_length_px": [fx, fy],
        "pixel_aspect": fx / fy,
        "principal_point_px": list(fluoro.principal_point_px),
        "skew_px": fluoro.skew_px,
        "source_position_mm": fluoro.source_position_mm.tolist(),
        "world_from_source": fluoro.world_from_source.tolist(),
        "uncertainty": uncertainty,
        "optimizer": {"evaluations": int(fit.nfev), "status": int(fit.status), "message": str(fit.message)},
        "notes": notes,
    }


def calibrate_dlt_file(points_csv, image_size_px, pixel_spacing_mm: float | None = None
                       ) -> tuple[PerspectiveFluoroscope, dict]:
    """`calibrate_dlt` on a CSV file of markers (see `read_calibration_points`).

    Errors about the points name the file; the report gains ``points_csv``.
    """
    pts, uv = read_calibration_points(points_csv)
    try:
        fluoro, report = calibrate_dlt(pts, uv, image_size_px, pixel_spacing_mm, markers_file=str(points_csv))
    except GeometryError as exc:
        raise GeometryError(f"{points_csv}: {exc}") from None
    except ValueError as exc:
        raise ValueError(f"{points_csv}: {exc}") from None
    return fluoro, {"points_csv": str(points_csv), **report}


def calibration_cage(n_points: int = 64, size_mm: float = 150.0, layout: str = "cube") -> np.ndarray:
    """Markers of a synthetic 3D calibration object centred on the world origin, for simulations.

    Parameters
    ----------
    n_points : int
        ``k**3`` for the cube, an even number for two planes.
    size_mm : float
        Side of the cube, or width of each plane.
    layout : {"cube", "two-plane"}
        ``"cube"``: a ``k x k x k`` lattice filling the cube.  ``"two-plane"``:
        two grids of ``n_points / 2`` markers on planes that meet at 90 deg
        along the world Z axis and open toward -Y (an open book facing a
        source on the -Y side).

    Returns
    -------
    ndarray, shape (n_points, 3), mm
    """
    if layout == "cube":
        k = round(n_points ** (1 / 3))
        if k ** 3 != n_points or k < 2:
            raise ValueError(f"a cube lattice has k**3 >= 8 points (27, 64, 125, ...), got {plain(n_points)}")
        g = np.linspace(-0.5, 0.5, k) * size_mm
        return np.stack(np.meshgrid(g, g, g, indexing="ij"), axis=-1).reshape(-1, 3)
    if layout != "two-plane":
        raise ValueError(f"layout must be 'cube' or 'two-plane', got {layout!r}")
    if int(n_points) != n_points or n_points < MIN_POINTS or n_points % 2:
        raise ValueError(f"two planes take an even number >= {MIN_POINTS} of points, got {plain(n_points)}")
    half = int(n_points) // 2
    rows = max(r for r in range(1, math.isqrt(half) + 1) if half % r == 0)
    depth, height = np.meshgrid(np.linspace(0.15, 1.0, half // rows) * size_mm / math.sqrt(2),
                                np.linspace(-0.5, 0.5, rows) * size_mm, indexing="ij")
    cage = np.vstack([np.column_stack([side * depth.ravel(), depth.ravel(), height.ravel()]) for side in (-1.0, 1.0)])
    return cage - cage.mean(axis=0)
