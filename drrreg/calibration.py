"""Fluoroscope calibration: a camera from a calibration object, and the camera files of XROMM tools.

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

XMALab DLT coefficients
    XMALab (``Project::exportDLT`` / ``Camera::getDLT`` in
    github.com/XROMMPackages/xmalab, src/core/Project.cpp and Camera.cpp)
    writes ``MergedDlts_Frame<k>.csv``: 11 lines, one per coefficient L1..L11,
    with one comma-separated column per camera.  A world point ``(X, Y, Z)``
    maps to::

        u' = (L1 X + L2 Y + L3 Z + L4) / (L9 X + L10 Y + L11 Z + 1)
        v' = (L5 X + L6 Y + L7 Z + L8) / (L9 X + L10 Y + L11 Z + 1)

    XMALab calibrates with OpenCV (origin at the centre of the top-left pixel,
    as drrreg) and converts before writing: it replaces ``cy`` by
    ``(height - 1) - cy`` and negates the camera's x and z axes, which
    mirrors v (``v -> (height - 1) - v``), then adds the third row of P to the
    first two ("+1 for x coordinates from 1").  So XMALab's image coordinates
    are 1-based with the origin at the bottom-left (DLTdv's dlt_invert.m
    says the same of older "Hedrick style" coefficients)::

        u' = u + 1,    v' = height - v        (origin="bottom-left", the default)

    Coefficients whose v runs down from the top (1-based, as MATLAB image
    indices) are read with ``origin="top-left"``: ``u' = u + 1, v' = v + 1``.
    A reflected convention puts the calibration object behind the source, and
    is refused with a message that names the other origin.  A camera marked
    "flipped" in XMALab is calibrated on its images mirrored left-right
    (``cv::flip(image, image, 1)`` in src/core/Image.cpp): mirror them too.

Autoscoper MayaCam files
    Both versions are read as Autoscoper reads them (``Camera::loadMayaCam1``
    and ``loadMayaCam2`` in github.com/BrownBiomechanics/Autoscoper,
    libautoscoper/src/Camera.cpp) and written as XMALab writes them
    (``Camera::getMayaCam`` / ``saveMayaCamVersion2`` with
    ``Project::exportMayaCam``).

    MayaCam 2 (first line ``image size``) is OpenCV's camera, which is
    drrreg's: ``K`` is ``pixel_from_camera`` (origin at the centre of the
    top-left pixel, v down; Autoscoper ignores a skew ``K[0, 1]``, drrreg
    keeps it) and ``[R | t]`` is ``source_from_world``::

        image size
        1024,1024

        camera matrix
        fx,0,cx
        0,fy,cy
        0,0,1

        rotation
        r11,r12,r13
        r21,r22,r23
        r31,r32,r33

        translation
        t1
        t2
        t3

    MayaCam 1 is five lines of three comma-separated numbers: the camera
    position (world); rotations ``rx, ry, rz`` (deg) of a camera frame with x
    right, y up and z toward the viewer (it looks along -z), composed about
    its own axes z, then y, then x (``R = Rz(rz) Ry(ry) Rx(rx)``, world from
    camera); the image plane position (ignored, Autoscoper recomputes it);
    ``u0, v0, Z``: the principal point, 1-based with v0 counted from the
    bottom, and ``Z = -f`` (f in pixels, one for both axes); and ``scale,
    width, height`` (a size of 0 means 1024).  In drrreg terms ``cx = u0 - 1``,
    ``cy = height - v0``, ``fx = fy = -Z`` and ``world_from_source = [R
    diag(1, -1, -1) | position]``.

    Lengths are in the units of the calibration object (Autoscoper's
    loadMayaCam1 says centimetres): `length_unit_mm` converts (10 for cm).
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np
import scipy.optimize
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from .fluoroscope import PerspectiveFluoroscope
from .pose import check_rigid, invert_rigid, rigid, rotation_from_angles
from .scene import write_json

__all__ = [
    "POINT_COLUMNS",
    "calibrate_dlt",
    "calibrate_dlt_file",
    "calibration_cage",
    "dlt_coefficients",
    "dlt_projection_matrix",
    "fluoroscope_from_dlt",
    "read_calibration_points",
    "read_mayacam",
    "read_xmalab_dlt",
    "write_fluoroscope",
    "write_mayacam",
    "write_xmalab_dlt",
]

#: Columns of a calibration-point CSV file: world position (mm), then pixel position.
POINT_COLUMNS = ("X", "Y", "Z", "u", "v")
MIN_POINTS = 6
#: Out-of-plane (or off-line) spread, relative to the largest, below which points count as planar (collinear).
FLATNESS_TOLERANCE = 1e-3
DLT_ORIGINS = ("bottom-left", "top-left")


# --------------------------------------------------------------------------
# calibration points
# --------------------------------------------------------------------------
def read_calibration_points(path) -> tuple[np.ndarray, np.ndarray]:
    """Read calibration markers from a CSV file with the header ``X,Y,Z,u,v``.

    ``X, Y, Z`` are a marker's world position (mm), ``u, v`` its pixel
    position (see the module docstring); blank lines are skipped.

    Returns
    -------
    points_mm : ndarray, shape (N, 3)
    uv_px : ndarray, shape (N, 2)

    Raises
    ------
    FileNotFoundError
        If the file does not exist.
    ValueError
        For another header, a row of another length or a value that is not a
        number; the message names the file and line.
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"no such file: {str(p)!r}")
    rows = []
    header = None
    with open(p, newline="") as fh:
        for lineno, row in enumerate(csv.reader(fh), start=1):
            cells = [c.strip() for c in row]
            if not any(cells):
                continue
            if header is None:
                header = cells
                if [c.lower() for c in cells] != [c.lower() for c in POINT_COLUMNS]:
                    raise ValueError(f"{p}: line {lineno}: the header must be {','.join(POINT_COLUMNS)} "
                                     f"(world mm, then pixels), got {','.join(cells)!r}")
                continue
            if len(cells) != len(POINT_COLUMNS):
                raise ValueError(f"{p}: line {lineno}: expected {len(POINT_COLUMNS)} columns "
                                 f"({','.join(POINT_COLUMNS)}), got {len(cells)}")
            try:
                rows.append([float(c) for c in cells])
            except ValueError:
                raise ValueError(f"{p}: line {lineno}: not a number: {','.join(cells)!r}") from None
    if header is None:
        raise ValueError(f"{p}: empty file: expected a header {','.join(POINT_COLUMNS)} and one row per marker")
    data = np.array(rows, dtype=float).reshape(-1, len(POINT_COLUMNS))
    return data[:, :3], data[:, 3:]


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
        points, or pixel coordinates that are a mirror image of a projection.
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
        raise ValueError("the calibration points do not determine a projection (a degenerate arrangement); "
                         "add markers spread in 3D")
    P = np.linalg.solve(T2, vt[-1].reshape(3, 4)) @ T3
    P /= np.linalg.norm(P) * np.sign(np.linalg.det(P[:, :3]))
    w = _homogeneous(pts) @ P[2]
    if np.all(w < 0):
        raise ValueError("the pixel coordinates are a mirror image of a projection (the points come out behind "
                         "the source): is v measured upward from the bottom? drrreg's v runs down from the "
                         "top row; convert with v = (height - 1) - v")
    if np.any(w <= 0):
        raise ValueError("the calibration fits no camera: the points fall on both sides of the source; "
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


def _fluoroscope(K, world_from_source, image_size_px, spacing_u: float) -> PerspectiveFluoroscope:
    fx, fy = K[0, 0], K[1, 1]
    return PerspectiveFluoroscope(fx * spacing_u, (spacing_u, fx * spacing_u / fy), image_size_px,
                                  (K[0, 2], K[1, 2]), world_from_source, K[0, 1])


def _rms(residuals_uv: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum(residuals_uv ** 2, axis=1))))


def calibrate_dlt(points_mm, uv_px, image_size_px, pixel_spacing_mm: float | None = None,
                  estimate_skew: bool = False) -> tuple[PerspectiveFluoroscope, dict]:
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

    Raises
    ------
    ValueError
        For degenerate input (fewer than 6 points, NaN, duplicates, collinear
        or coplanar points, points outside the image, a mirrored image
        convention) or a non-positive pixel spacing.
    """
    pts, uv = _check_points(points_mm, uv_px)
    size = _check_in_image(uv, image_size_px)
    if pixel_spacing_mm is not None and not (np.isfinite(pixel_spacing_mm) and pixel_spacing_mm > 0):
        raise ValueError(f"pixel_spacing_mm must be a positive spacing along u (mm), got {pixel_spacing_mm!r}")
    spacing = 1.0 if pixel_spacing_mm is None else float(pixel_spacing_mm)
    linear = PerspectiveFluoroscope.from_projection_matrix(_dlt(pts, uv), size, spacing)
    R0 = linear.world_from_source[:3, :3]
    K0 = linear.pixel_from_camera
    start = [K0[0, 0], K0[1, 1], K0[0, 2], K0[1, 2]] + ([K0[0, 1]] if estimate_skew else []) + [0.0, 0.0, 0.0]
    start = np.array(start + linear.source_position_mm.tolist())
    fit = scipy.optimize.least_squares(_residuals, start, args=(R0, estimate_skew, pts, uv), method="lm",
                                       x_scale="jac", xtol=1e-12, ftol=1e-12, gtol=1e-12)
    K, R, source = _unpack(fit.x, R0, estimate_skew)
    fluoro = _fluoroscope(K, rigid(R, source), size, spacing)
    return fluoro, _report(fluoro, linear, fit, pts, uv, estimate_skew, pixel_spacing_mm is None)


def _report(fluoro, linear, fit, pts, uv, estimate_skew: bool, spacing_missing: bool) -> dict:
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
    fx, fy = fluoro.focal_length_px
    return {
        "n_points": len(pts),
        "rms_reprojection_px": _rms(residuals),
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
        fluoro, report = calibrate_dlt(pts, uv, image_size_px, pixel_spacing_mm)
    except ValueError as exc:
        raise ValueError(f"{points_csv}: {exc}") from None
    return fluoro, {"points_csv": str(points_csv), **report}


def write_fluoroscope(path, fluoroscope, report: dict | None = None) -> Path:
    """Write ``{"fluoroscope": <scene-file form>, "calibration": report}`` as JSON (atomically).

    The ``"fluoroscope"`` object is what `drrreg.fluoroscope.fluoroscope_from_dict`
    reads and what a scene file's view takes.
    """
    doc = {"fluoroscope": fluoroscope.to_dict()}
    if report is not None:
        doc["calibration"] = report
    return write_json(path, doc)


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
            raise ValueError(f"a cube lattice has k**3 >= 8 points (27, 64, 125, ...), got {n_points!r}")
        g = np.linspace(-0.5, 0.5, k) * size_mm
        return np.stack(np.meshgrid(g, g, g, indexing="ij"), axis=-1).reshape(-1, 3)
    if layout != "two-plane":
        raise ValueError(f"layout must be 'cube' or 'two-plane', got {layout!r}")
    if int(n_points) != n_points or n_points < MIN_POINTS or n_points % 2:
        raise ValueError(f"two planes take an even number >= {MIN_POINTS} of points, got {n_points!r}")
    half = int(n_points) // 2
    rows = max(r for r in range(1, math.isqrt(half) + 1) if half % r == 0)
    depth, height = np.meshgrid(np.linspace(0.15, 1.0, half // rows) * size_mm / math.sqrt(2),
                                np.linspace(-0.5, 0.5, rows) * size_mm, indexing="ij")
    cage = np.vstack([np.column_stack([side * depth.ravel(), depth.ravel(), height.ravel()]) for side in (-1.0, 1.0)])
    return cage - cage.mean(axis=0)


# --------------------------------------------------------------------------
# XMALab DLT coefficients
# --------------------------------------------------------------------------
def _pixel_from_dlt_pixel(origin: str, height: int) -> np.ndarray:
    """3x3 map from the DLT's 1-based image coordinates to drrreg's pixels."""
    if origin == "bottom-left":
        return np.array([[1.0, 0.0, -1.0], [0.0, -1.0, float(height)], [0.0, 0.0, 1.0]])
    if origin == "top-left":
        return np.array([[1.0, 0.0, -1.0], [0.0, 1.0, -1.0], [0.0, 0.0, 1.0]])
    raise ValueError(f"origin must be one of {', '.join(DLT_ORIGINS)}, got {origin!r}")


def _unit(length_unit_mm) -> float:
    if not (np.isfinite(length_unit_mm) and length_unit_mm > 0):
        raise ValueError(f"length_unit_mm must be positive (mm per length unit of the file, 10 for cm), "
                         f"got {length_unit_mm!r}")
    return float(length_unit_mm)


def fluoroscope_from_dlt(coefficients, image_size_px, pixel_spacing_mm: float = 1.0, origin: str = "bottom-left",
                         length_unit_mm: float = 1.0) -> PerspectiveFluoroscope:
    """A fluoroscope from 11 DLT coefficients (XMALab's, by default).

    Parameters
    ----------
    coefficients : array_like, shape (11,)
        L1..L11 of the module docstring.
    image_size_px : (int, int)
        Width and height of the camera's images, pixels.
    pixel_spacing_mm : float
        Nominal pixel spacing along u: sets SID in mm (1 leaves it in pixels).
    origin : {"bottom-left", "top-left"}
        Image origin of the coefficients' 1-based pixel coordinates:
        XMALab's is the bottom-left (the module docstring has the derivation).
    length_unit_mm : float
        mm per length unit of the coefficients' world frame (10 for cm).

    Raises
    ------
    ValueError
        For a wrong number of coefficients, NaN, a degenerate projection, or
        coefficients that put the world origin behind the source (the other
        `origin` convention, most likely).
    """
    L = np.asarray(coefficients, dtype=float).ravel()
    if L.shape != (11,) or not np.all(np.isfinite(L)):
        raise ValueError(f"DLT coefficients must be 11 finite numbers (L1..L11), got {np.size(coefficients)}")
    size = _image_size(image_size_px)
    P = _pixel_from_dlt_pixel(origin, size[1]) @ np.append(L, 1.0).reshape(3, 4)
    fluoro = PerspectiveFluoroscope.from_projection_matrix(P @ np.diag([1.0 / _unit(length_unit_mm)] * 3 + [1.0]),
                                                           size, pixel_spacing_mm)
    # L12 = 1 gives the world origin a homogeneous depth of +1: in front of the
    # source, unless the image convention is mirrored (the decomposition then
    # flips the sign of P to keep a proper rotation and positive focal lengths).
    if fluoro.source_to_object_mm(np.zeros((1, 3)))[0] <= 0:
        other = DLT_ORIGINS[1 - DLT_ORIGINS.index(origin)]
        raise ValueError(f"with origin={origin!r} these DLT coefficients put the world origin behind the source, "
                         f"as a mirrored image convention does: try origin={other!r}")
    return fluoro


def dlt_coefficients(fluoroscope: PerspectiveFluoroscope, origin: str = "bottom-left",
                     length_unit_mm: float = 1.0) -> np.ndarray:
    """The 11 DLT coefficients of a fluoroscope (XMALab's convention by default), inverse of `fluoroscope_from_dlt`.

    Raises
    ------
    ValueError
        If the world origin lies in the plane through the source parallel to
        the detector (the coefficients normalise its depth to 1).
    """
    P = np.linalg.solve(_pixel_from_dlt_pixel(origin, fluoroscope.image_size_px[1]), fluoroscope.projection_matrix)
    P = P @ np.diag([_unit(length_unit_mm)] * 3 + [1.0])
    if abs(P[2, 3]) <= 1e-9 * np.linalg.norm(P[2, :3]):
        raise ValueError("the world origin lies in the source's plane parallel to the detector: DLT coefficients "
                         "cannot express this camera; move the world origin toward the imaged object")
    return (P / P[2, 3]).ravel()[:11]


def _read_numbers(path, what: str) -> list[list[float]]:
    """Non-blank lines of comma-separated numbers (Autoscoper's and XMALab's text files)."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"no such file: {str(p)!r}")
    rows = []
    for lineno, line in enumerate(p.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        try:
            rows.append([float(c) for c in line.split(",")])
        except ValueError:
            raise ValueError(f"{p}: line {lineno}: {what}: not comma-separated numbers: {line.strip()!r}") from None
    return rows


def read_xmalab_dlt(path, image_size_px, pixel_spacing_mm: float = 1.0, origin: str = "bottom-left",
                    length_unit_mm: float = 1.0) -> list[PerspectiveFluoroscope]:
    """Fluoroscopes from an XMALab DLT file (11 lines, one column per camera).

    Parameters
    ----------
    path : path
        E.g. XMALab's ``MergedDlts_Frame0.csv``.
    image_size_px : (int, int) or sequence of them
        One ``(width, height)`` for every camera, or one per column.
    pixel_spacing_mm, origin, length_unit_mm
        As `fluoroscope_from_dlt`.

    Returns
    -------
    list of PerspectiveFluoroscope, in column order.
    """
    rows = _read_numbers(path, "DLT coefficients")
    if len(rows) != 11 or len({len(r) for r in rows}) != 1:
        raise ValueError(f"{path}: expected 11 lines (L1..L11) of the same number of comma-separated columns "
                         f"(one per camera), got {len(rows)} lines of {sorted({len(r) for r in rows})} columns")
    columns = np.array(rows).T
    sizes = np.asarray(image_size_px)
    sizes = np.broadcast_to(sizes, (len(columns), 2)) if sizes.shape == (2,) else sizes
    if sizes.shape != (len(columns), 2):
        raise ValueError(f"{path}: give one image size (width, height) or one per camera ({len(columns)}), "
                         f"got {image_size_px!r}")
    try:
        return [fluoroscope_from_dlt(c, s, pixel_spacing_mm, origin, length_unit_mm) for c, s in zip(columns, sizes)]
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None


def write_xmalab_dlt(path, fluoroscopes, origin: str = "bottom-left", length_unit_mm: float = 1.0) -> Path:
    """Write DLT coefficients as XMALab does: 11 lines, one column per fluoroscope, 17 digits."""
    columns = np.array([dlt_coefficients(f, origin, length_unit_mm) for f in fluoroscopes])
    p = Path(path)
    p.write_text(_csv_rows(columns.T))
    return p


# --------------------------------------------------------------------------
# Autoscoper MayaCam
# --------------------------------------------------------------------------
#: MayaCam 1 camera (x right, y up, z toward the viewer) from drrreg's source frame; its own inverse.
_MAYACAM1_FROM_SOURCE = np.diag([1.0, -1.0, -1.0])
_MAYACAM1_DEFAULT_SIZE = 1024
_MAYACAM2_SECTIONS = {"image size": 1, "camera matrix": 3, "rotation": 3, "translation": 3}


def read_mayacam(path, pixel_spacing_mm: float = 1.0, length_unit_mm: float = 1.0) -> PerspectiveFluoroscope:
    """A fluoroscope from an Autoscoper MayaCam file, version 1 or 2 (told apart as Autoscoper does).

    Parameters
    ----------
    path : path
    pixel_spacing_mm : float
        Nominal pixel spacing along u: sets SID in mm (1 leaves it in pixels).
    length_unit_mm : float
        mm per length unit of the file (10 for cm).

    Raises
    ------
    ValueError
        For a malformed file (the message names file and line or section).
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"no such file: {str(p)!r}")
    lines = p.read_text().splitlines()
    try:
        if lines and lines[0].strip().lower() == "image size":
            return _read_mayacam2(lines, pixel_spacing_mm, _unit(length_unit_mm))
        return _read_mayacam1(p, pixel_spacing_mm, _unit(length_unit_mm))
    except ValueError as exc:
        msg = str(exc)
        raise ValueError(msg if msg.startswith(str(p)) else f"{p}: {msg}") from None


def _read_mayacam1(path: Path, spacing: float, unit: float) -> PerspectiveFluoroscope:
    rows = _read_numbers(path, "MayaCam 1")
    if len(rows) != 5 or any(len(r) != 3 for r in rows):
        raise ValueError("MayaCam 1 must have 5 lines of 3 numbers (position; rotation deg; image plane; "
                         f"u0, v0, Z; scale, width, height), got {[len(r) for r in rows]} numbers per line")
    position, (rx, ry, rz), _, (u0, v0, z), (_, w, h) = rows
    size = (w or _MAYACAM1_DEFAULT_SIZE, h or _MAYACAM1_DEFAULT_SIZE)
    if not z < 0:
        raise ValueError(f"MayaCam 1 line 4: Z (the third value) is minus the focal length in pixels and must be "
                         f"negative, got {z:g}")
    world_from_camera = Rotation.from_euler("ZYX", [rz, ry, rx], degrees=True).as_matrix()
    pose = rigid(world_from_camera @ _MAYACAM1_FROM_SOURCE, unit * np.asarray(position))
    return PerspectiveFluoroscope(-z * spacing, spacing, size, (u0 - 1.0, size[1] - v0), pose)


def _mayacam2_sections(lines: list[str]) -> dict[str, list[list[float]]]:
    sections, name = {}, None
    for lineno, line in enumerate(lines, start=1):
        text = line.strip()
        if not text:
            continue
        if text.lower() in _MAYACAM2_SECTIONS:
            name = text.lower()
            sections[name] = []
            continue
        if name is None:
            raise ValueError(f"line {lineno}: expected a section title ({', '.join(_MAYACAM2_SECTIONS)})")
        try:
            sections[name].append([float(c) for c in text.split(",")])
        except ValueError:
            raise ValueError(f"line {lineno}: not comma-separated numbers: {text!r}") from None
    for name, n in _MAYACAM2_SECTIONS.items():
        if len(sections.get(name, [])) != n:
            raise ValueError(f"MayaCam 2 section {name!r} must have {n} line(s) of numbers, "
                             f"got {len(sections.get(name, []))}")
    return sections


def _read_mayacam2(lines: list[str], spacing: float, unit: float) -> PerspectiveFluoroscope:
    s = _mayacam2_sections(lines)
    K = np.array(s["camera matrix"])
    t = np.array(s["translation"])
    if len(s["image size"][0]) != 2:
        raise ValueError("MayaCam 2 'image size' must be one line 'width,height'")
    if K.shape != (3, 3) or not np.allclose(K[1:, :2], [[0.0, K[1, 1]], [0.0, 0.0]]) or K[2, 2] != 1.0:
        raise ValueError(f"MayaCam 2 'camera matrix' must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]], got {K.tolist()}")
    if t.shape != (3, 1):
        raise ValueError("MayaCam 2 'translation' must be three lines of one number")
    source_from_world = check_rigid(rigid(np.array(s["rotation"]), unit * t[:, 0]), "MayaCam 2 rotation")
    return _fluoroscope(K, invert_rigid(source_from_world), tuple(s["image size"][0]), spacing)


def write_mayacam(path, fluoroscope: PerspectiveFluoroscope, version: int = 2, length_unit_mm: float = 1.0) -> Path:
    """Write an Autoscoper MayaCam file as XMALab does (inverse of `read_mayacam`).

    Version 1 has one focal length and no skew: a fluoroscope with non-square
    pixels or skew is refused (write version 2).
    """
    unit = _unit(length_unit_mm)
    K = fluoroscope.pixel_from_camera
    w, h = fluoroscope.image_size_px
    if version == 2:
        R = fluoroscope.source_from_world[:3, :3]
        t = fluoroscope.source_from_world[:3, 3] / unit
        text = (f"image size\n{w},{h}\n\ncamera matrix\n" + _csv_rows(K) + "\nrotation\n" + _csv_rows(R)
                + "\ntranslation\n" + _csv_rows(t[:, None]))
    elif version == 1:
        fx, fy = fluoroscope.focal_length_px
        if abs(fx - fy) > 1e-9 * fx or fluoroscope.skew_px:
            raise ValueError("MayaCam 1 has one focal length and no skew, and this fluoroscope has "
                             f"fx = {fx:g}, fy = {fy:g}, skew = {fluoroscope.skew_px:g} px: write version 2")
        rz, ry, rx = Rotation.from_matrix(fluoroscope.world_from_source[:3, :3] @ _MAYACAM1_FROM_SOURCE
                                          ).as_euler("ZYX", degrees=True)
        u0, v0, f, scale = K[0, 2] + 1.0, h - K[1, 2], fx, 0.1  # XMALab's image plane sits at "near" = 0.1
        rows = [fluoroscope.source_position_mm / unit, [rx, ry, rz],
                [scale * (w / 2 - u0), scale * (h / 2 - v0), -scale * f], [u0, v0, -f], [scale, w, h]]
        text = _csv_rows(rows)
    else:
        raise ValueError(f"MayaCam version must be 1 or 2, got {version!r}")
    p = Path(path)
    p.write_text(text)
    return p


def _csv_rows(rows) -> str:
    return "".join(",".join(f"{float(x):.17g}" for x in row) + "\n" for row in rows)
