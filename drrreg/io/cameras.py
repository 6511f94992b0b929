"""Camera files: XMALab DLT coefficients, Autoscoper MayaCam, calibration points, calibrated fluoroscopes.

Calibration points
    A CSV file with the header ``X,Y,Z,u,v``: a marker's world position (mm),
    then its pixel position in the convention of `drrreg.fluoroscope`
    (``(0, 0)`` is the centre of the top-left pixel, u right, v down), read by
    `read_calibration_points` for `drrreg.calibration.calibrate_dlt_file`.

Calibrated fluoroscopes
    `write_fluoroscope` writes ``{"fluoroscope": ..., "calibration": report}``
    (JSON), the fluoroscope in the form a scene file's view takes.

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
    bottom, and ``Z = -f`` (f in pixels, one for both axes; Autoscoper takes
    ``|Z|``, so a positive Z is read too); and ``scale, width, height`` (a
    size of 0 means 1024).  In drrreg terms ``cx = u0 - 1``, ``cy = height -
    v0``, ``fx = fy = |Z|`` and ``world_from_source = [R diag(1, -1, -1) |
    position]``.

    XMALab follows either version with a blank line, ``undistortion`` and
    the 8 coefficients of OpenCV's lens model when the camera has one
    (Autoscoper reads only the first 17 lines and ignores it): drrreg warns
    that it is not applied, and `read_mayacam_distortion` returns it.

    Lengths are in the units of the calibration object (Autoscoper's
    loadMayaCam1 says centimetres, the files in use are in mm):
    `length_unit_mm` converts (10 for cm; `LENGTH_UNITS_MM`).

Autoscoper VTKCam files
    `read_vtkcam`: a VTK camera (position, focal point, view up, view angle,
    image size), as ``Camera::loadVTKCamera`` reads it.
    `read_autoscoper_camera` picks VTKCam or MayaCam as Autoscoper does.
"""

from __future__ import annotations

import csv
import io
import json
import logging
import re
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from ..checks import plain
from ..errors import InputError
from ..fluoroscope import PerspectiveFluoroscope
from ..pose import invert_rigid, nearest_rotation, rigid
from .files import read_text, write_json, write_text

logger = logging.getLogger(__name__)

__all__ = [
    "DLT_ORIGINS",
    "LENGTH_UNITS_MM",
    "POINT_COLUMNS",
    "ROTATION_TOLERANCE",
    "VTKCAM_SUFFIXES",
    "dlt_coefficients",
    "fluoroscope_from_camera_matrix",
    "fluoroscope_from_dlt",
    "nearest_rotation",
    "read_autoscoper_camera",
    "read_calibration_points",
    "read_mayacam",
    "read_mayacam_distortion",
    "read_vtkcam",
    "read_xmalab_dlt",
    "write_fluoroscope",
    "write_mayacam",
    "write_xmalab_dlt",
]

#: Columns of a calibration-point CSV file: world position (mm), then pixel position.
POINT_COLUMNS = ("X", "Y", "Z", "u", "v")
#: Image origins of DLT coefficients' 1-based pixel coordinates (XMALab's first).
DLT_ORIGINS = ("bottom-left", "top-left")
#: mm per length unit of a calibration file, by the unit's name (``length_unit_mm``).
LENGTH_UNITS_MM = {"mm": 1.0, "cm": 10.0, "m": 1000.0}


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
    InputError
        For another header, a row of another length or a value that is not a
        number; the message names the file and line.
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"no such file: {str(p)!r}")
    rows = []
    header = None
    with io.StringIO(read_text(p, "calibration points CSV"), newline="") as fh:
        for lineno, row in enumerate(csv.reader(fh), start=1):
            cells = [c.strip() for c in row]
            if not any(cells):
                continue
            if header is None:
                header = cells
                if [c.lower() for c in cells] != [c.lower() for c in POINT_COLUMNS]:
                    raise InputError(f"{p}: line {lineno}: the header must be {','.join(POINT_COLUMNS)} "
                                     f"(world mm, then pixels), got {','.join(cells)!r}")
                continue
            if len(cells) != len(POINT_COLUMNS):
                raise InputError(f"{p}: line {lineno}: expected {len(POINT_COLUMNS)} columns "
                                 f"({','.join(POINT_COLUMNS)}), got {len(cells)}")
            try:
                rows.append([float(c) for c in cells])
            except ValueError:
                raise InputError(f"{p}: line {lineno}: not a number: {','.join(cells)!r}") from None
    if header is None:
        raise InputError(f"{p}: empty file: expected a header {','.join(POINT_COLUMNS)} and one row per marker")
    data = np.array(rows, dtype=float).reshape(-1, len(POINT_COLUMNS))
    return data[:, :3], data[:, 3:]


def write_fluoroscope(path, fluoroscope, report: dict | None = None) -> Path:
    """Write ``{"fluoroscope": <scene-file form>, "calibration": report}`` as JSON (atomically).

    The ``"fluoroscope"`` object is what `drrreg.fluoroscope.fluoroscope_from_dict`
    reads and what a scene file's view takes.
    """
    doc = {"fluoroscope": fluoroscope.to_dict()}
    if report is not None:
        doc["calibration"] = report
    return write_json(path, doc)


def fluoroscope_from_camera_matrix(K, world_from_source, image_size_px, spacing_u: float) -> PerspectiveFluoroscope:
    """The fluoroscope of an OpenCV camera matrix ``K`` (px), SID in mm from the pixel spacing along u (mm)."""
    fx, fy = K[0, 0], K[1, 1]
    return PerspectiveFluoroscope(fx * spacing_u, (spacing_u, fx * spacing_u / fy), image_size_px,
                                  (K[0, 2], K[1, 2]), world_from_source, K[0, 1])


# --------------------------------------------------------------------------
# XMALab DLT coefficients
# --------------------------------------------------------------------------
def _pixel_from_dlt_pixel(origin: str, height: int) -> np.ndarray:
    """3x3 map from the DLT's 1-based image coordinates to drrreg's pixels."""
    if origin == "bottom-left":
        return np.array([[1.0, 0.0, -1.0], [0.0, -1.0, float(height)], [0.0, 0.0, 1.0]])
    if origin == "top-left":
        return np.array([[1.0, 0.0, -1.0], [0.0, 1.0, -1.0], [0.0, 0.0, 1.0]])
    raise InputError(f"origin must be one of {', '.join(DLT_ORIGINS)}, got {origin!r}")


def _length_unit(length_unit_mm) -> float:
    if not (np.isfinite(length_unit_mm) and length_unit_mm > 0):
        raise InputError("length_unit_mm must be positive (mm per length unit of the file, 10 for cm), "
                         f"got {plain(length_unit_mm)}")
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
    InputError
        For a wrong number of coefficients, NaN, a degenerate projection, or
        coefficients that put the world origin behind the source (the other
        `origin` convention, most likely).
    """
    L = np.asarray(coefficients, dtype=float).ravel()
    if L.shape != (11,) or not np.all(np.isfinite(L)):
        raise InputError(f"DLT coefficients must be 11 finite numbers (L1..L11), got {np.size(coefficients)}")
    size = PerspectiveFluoroscope(1.0, 1.0, image_size_px).image_size_px  # validated as a fluoroscope does
    P = _pixel_from_dlt_pixel(origin, size[1]) @ np.append(L, 1.0).reshape(3, 4)
    mm_per_unit = _length_unit(length_unit_mm)
    fluoro = PerspectiveFluoroscope.from_projection_matrix(P @ np.diag([1.0 / mm_per_unit] * 3 + [1.0]), size,
                                                           pixel_spacing_mm)
    # L12 = 1 gives the world origin a homogeneous depth of +1: in front of the
    # source, unless the image convention is mirrored (the decomposition then
    # flips the sign of P to keep a proper rotation and positive focal lengths).
    if fluoro.source_to_object_mm(np.zeros((1, 3)))[0] <= 0:
        other = DLT_ORIGINS[1 - DLT_ORIGINS.index(origin)]
        raise InputError(f"with origin={origin!r} these DLT coefficients put the world origin behind the source, "
                         f"as a mirrored image convention does: try origin={other!r}")
    return fluoro


def dlt_coefficients(fluoroscope: PerspectiveFluoroscope, origin: str = "bottom-left",
                     length_unit_mm: float = 1.0) -> np.ndarray:
    """The 11 DLT coefficients of a fluoroscope (XMALab's convention by default), inverse of `fluoroscope_from_dlt`.

    Raises
    ------
    InputError
        If the world origin lies in the plane through the source parallel to
        the detector (the coefficients normalise its depth to 1).
    """
    P = np.linalg.solve(_pixel_from_dlt_pixel(origin, fluoroscope.image_size_px[1]), fluoroscope.projection_matrix)
    P = P @ np.diag([_length_unit(length_unit_mm)] * 3 + [1.0])
    if abs(P[2, 3]) <= 1e-9 * np.linalg.norm(P[2, :3]):
        raise InputError("the world origin lies in the source's plane parallel to the detector: DLT coefficients "
                         "cannot express this camera; move the world origin toward the imaged object")
    return (P / P[2, 3]).ravel()[:11]


def _text_lines(path) -> tuple[Path, list[str]]:
    """The lines of a text file as Autoscoper and XMALab write them: UTF-8 with or without a byte-order mark,
    LF, CRLF or CR line ends."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"no such file: {str(p)!r}")
    return p, read_text(p, "camera file").splitlines()


def _numbers(text: str) -> list[float]:
    """Comma-separated numbers of one line; empty trailing cells (a trailing comma) are dropped."""
    cells = [c.strip() for c in text.split(",")]
    while cells and not cells[-1]:
        cells.pop()
    return [float(c) for c in cells]


def _read_numbers(path, what: str) -> list[list[float]]:
    """Non-blank lines of comma-separated numbers (Autoscoper's and XMALab's text files)."""
    p, lines = _text_lines(path)
    rows = []
    for lineno, line in enumerate(lines, start=1):
        if not line.strip(", \t"):
            continue
        try:
            rows.append(_numbers(line))
        except ValueError:
            raise InputError(f"{p}: line {lineno}: {what}: not comma-separated numbers: {line.strip()!r}") from None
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
        raise InputError(f"{path}: expected 11 lines (L1..L11) of the same number of comma-separated columns "
                         f"(one per camera), got {len(rows)} lines of {sorted({len(r) for r in rows})} columns")
    columns = np.array(rows).T
    sizes = np.asarray(image_size_px)
    sizes = np.broadcast_to(sizes, (len(columns), 2)) if sizes.shape == (2,) else sizes
    if sizes.shape != (len(columns), 2):
        raise InputError(f"{path}: give one image size (width, height) or one per camera ({len(columns)}), "
                         f"got {plain(image_size_px)}")
    try:
        return [fluoroscope_from_dlt(c, s, pixel_spacing_mm, origin, length_unit_mm) for c, s in zip(columns, sizes)]
    except ValueError as exc:
        raise InputError(f"{path}: {exc}") from None


def write_xmalab_dlt(path, fluoroscopes, origin: str = "bottom-left", length_unit_mm: float = 1.0) -> Path:
    """Write DLT coefficients as XMALab does: 11 lines, one column per fluoroscope, 17 digits."""
    columns = np.array([dlt_coefficients(f, origin, length_unit_mm) for f in fluoroscopes])
    return write_text(path, _csv_rows(columns.T))


# --------------------------------------------------------------------------
# Autoscoper MayaCam and VTKCam
# --------------------------------------------------------------------------


#: MayaCam 1 camera (x right, y up, z toward the viewer) from drrreg's source frame; its own inverse.
_MAYACAM1_FROM_SOURCE = np.diag([1.0, -1.0, -1.0])
_MAYACAM1_DEFAULT_SIZE = 1024
_MAYACAM2_SECTIONS = {"image size": 1, "camera matrix": 3, "rotation": 3, "translation": 3}
_UNDISTORTION = "undistortion"
#: Largest max |R^T R - I| of a printed rotation that is re-orthonormalised rather than refused.
ROTATION_TOLERANCE = 1e-3
#: Suffixes Autoscoper reads as VTKCam files (it checks ".yaml"; the documentation's example is JSON).
VTKCAM_SUFFIXES = (".yaml", ".yml", ".json")


def read_mayacam(path, pixel_spacing_mm: float = 1.0, length_unit_mm: float = 1.0) -> PerspectiveFluoroscope:
    """A fluoroscope from an Autoscoper MayaCam file, version 1 or 2 (told apart as Autoscoper does).

    Read as Autoscoper and XMALab write them: UTF-8 with or without a
    byte-order mark, any line ends, trailing commas, blank lines; MayaCam 1
    with either sign of Z (Autoscoper takes ``|Z|``); rotations printed with
    few digits are re-orthonormalised (`nearest_rotation`).  An
    ``undistortion`` section (XMALab writes one after either version when the
    camera has a lens model) is not applied: a warning says so, and
    `read_mayacam_distortion` returns its coefficients.

    Parameters
    ----------
    path : path
    pixel_spacing_mm : float
        Nominal pixel spacing along u: sets SID in mm (1 leaves it in pixels).
    length_unit_mm : float
        mm per length unit of the file (10 for cm).

    Raises
    ------
    InputError
        For a malformed file (the message names file and line or section).
    """
    p, lines = _text_lines(path)
    unit = _length_unit(length_unit_mm)
    version, sections = _mayacam_sections(p, lines)
    if sections.get(_UNDISTORTION):
        logger.warning("%s: the 'undistortion' section (OpenCV lens-model coefficients %s) is not applied: use "
                       "undistorted images (Autoscoper ignores it too) or read_mayacam_distortion",
                       p, ", ".join(f"{c:g}" for c in _flat(sections[_UNDISTORTION])))
    try:
        if version == 2:
            return _mayacam2(p, sections, pixel_spacing_mm, unit)
        return _mayacam1(p, sections["lines"], pixel_spacing_mm, unit)
    except ValueError as exc:
        msg = str(exc)
        raise InputError(msg if msg.startswith(str(p)) else f"{p}: {msg}") from None


def read_mayacam_distortion(path) -> np.ndarray | None:
    """The lens-model coefficients of a MayaCam file's ``undistortion`` section, or None without one.

    XMALab writes the 8 coefficients of OpenCV's camera model,
    ``(k1, k2, p1, p2, k3, k4, k5, k6)``, one per line after the title
    ``undistortion``: they map ideal to distorted pixel positions with the
    file's camera matrix ``K`` (OpenCV's pixels, drrreg's), so
    ``cv2.undistort(image, K, coefficients)`` gives the image the fluoroscope
    of `read_mayacam` sees.  Numbers are returned as written (any count).
    """
    p, lines = _text_lines(path)
    _, sections = _mayacam_sections(p, lines)
    rows = sections.get(_UNDISTORTION)
    return None if not rows else np.array(_flat(rows))


def _flat(rows) -> list[float]:
    return [x for row in rows for x in row]


def _mayacam_sections(p: Path, lines: list[str]) -> tuple[int, dict]:
    """(version, sections) of a MayaCam file: titled sections of number rows (version 1: untitled "lines")."""
    first = next((line.strip(", \t") for line in lines if line.strip(", \t")), "")
    version = 2 if first.lower() == "image size" else 1
    known = set(_MAYACAM2_SECTIONS) | {_UNDISTORTION} if version == 2 else {_UNDISTORTION}
    sections, name = {"lines": []} if version == 1 else {}, "lines" if version == 1 else None
    for lineno, line in enumerate(lines, start=1):
        text = line.strip()
        if not text.strip(", \t"):  # blank, or only the commas of a spreadsheet's empty cells
            continue
        title = text.rstrip(", \t").lower()
        if not title[:1].isdigit() and title[:1] not in "+-.":
            if title not in known:
                raise InputError(f"{p}: line {lineno}: unknown MayaCam {version} section {text!r} "
                                 f"(expected {', '.join(sorted(known))})")
            name = title
            sections[name] = []
            continue
        if name is None:
            raise InputError(f"{p}: line {lineno}: expected a section title ({', '.join(_MAYACAM2_SECTIONS)})")
        try:
            sections[name].append(_numbers(text))
        except ValueError:
            raise InputError(f"{p}: line {lineno}: MayaCam {version} section {name!r}: not comma-separated "
                             f"numbers: {text!r}") from None
    return version, sections


def _mayacam1(p: Path, rows: list[list[float]], spacing: float, unit: float) -> PerspectiveFluoroscope:
    if len(rows) != 5 or any(len(r) != 3 for r in rows):
        raise InputError(f"{p}: MayaCam 1 must have 5 lines of 3 numbers (position; rotation deg; image plane; "
                         f"u0, v0, Z; scale, width, height), got {[len(r) for r in rows]} numbers per line")
    position, (rx, ry, rz), _, (u0, v0, z), (_, w, h) = rows
    size = (w or _MAYACAM1_DEFAULT_SIZE, h or _MAYACAM1_DEFAULT_SIZE)
    if z == 0:
        raise InputError(f"{p}: MayaCam 1 line 4: Z (the third value, the focal length in pixels, usually "
                         "negative) must not be 0")
    world_from_camera = Rotation.from_euler("ZYX", [rz, ry, rx], degrees=True).as_matrix()
    pose = rigid(world_from_camera @ _MAYACAM1_FROM_SOURCE, unit * np.asarray(position))
    return PerspectiveFluoroscope(abs(z) * spacing, spacing, size, (u0 - 1.0, size[1] - v0), pose)


def _mayacam2(p: Path, s: dict, spacing: float, unit: float) -> PerspectiveFluoroscope:
    for name, n in _MAYACAM2_SECTIONS.items():
        if len(s.get(name, [])) != n:
            raise InputError(f"{p}: MayaCam 2 section {name!r} must have {n} line(s) of numbers, "
                             f"got {len(s.get(name, []))}")
    if len(s["image size"][0]) != 2:
        raise InputError(f"{p}: MayaCam 2 'image size' must be one line 'width,height'")
    if any(len(r) != 3 for r in s["camera matrix"] + s["rotation"]) or any(len(r) != 1 for r in s["translation"]):
        raise InputError(f"{p}: MayaCam 2 'camera matrix' and 'rotation' need 3 rows of 3 numbers, "
                         "'translation' 3 lines of one number")
    K = np.array(s["camera matrix"])
    t = np.array(s["translation"])[:, 0]
    if not np.allclose(K[1:, :2], [[0.0, K[1, 1]], [0.0, 0.0]]) or K[2, 2] != 1.0:
        raise InputError(f"{p}: MayaCam 2 'camera matrix' must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]], "
                         f"got {K.tolist()}")
    R = nearest_rotation(np.array(s["rotation"]), f"{p}: MayaCam 2 'rotation'", ROTATION_TOLERANCE)
    source_from_world = rigid(R, unit * t)
    return fluoroscope_from_camera_matrix(K, invert_rigid(source_from_world), tuple(s["image size"][0]), spacing)


def read_vtkcam(path, pixel_spacing_mm: float = 1.0, length_unit_mm: float = 1.0) -> PerspectiveFluoroscope:
    """A fluoroscope from an Autoscoper VTKCam 1.0 file (deprecated, still in use).

    The file (``.yaml`` for Autoscoper, JSON in its documentation) holds
    ``version`` (1.0), ``focal-point``, ``camera-position``, ``view-up``
    (world, length units), ``view-angle`` (deg), ``image-width`` and
    ``image-height`` (px); ``clipping-range`` and ``@schema`` are ignored.
    JSON (a trailing comma allowed) and Autoscoper's ``key: value`` lines are
    both read.  As Autoscoper's ``Camera::loadVTKCamera``
    (libautoscoper/src/Camera.cpp): the camera looks from the position to the
    focal point, its x axis is ``forward x view-up`` (normalised), ``fx =
    width / (2 tan(angle / 2))``, ``fy = height / (2 tan(angle / 2))``, and
    the principal point is ``(width / 2, height / 2)`` in Autoscoper's
    bottom-up pixels, that is ``(width / 2, height / 2 - 1)`` in drrreg's.
    (A VTK camera proper centres it at ``((width - 1) / 2, (height - 1) / 2)``
    and applies the angle to the height only: the two agree for square
    images to half a pixel.)

    Parameters
    ----------
    path : path
    pixel_spacing_mm : float
        Nominal pixel spacing along u: sets SID in mm (1 leaves it in pixels).
    length_unit_mm : float
        mm per length unit of the file (10 for cm).
    """
    p, lines = _text_lines(path)
    values = _vtkcam_values(p, lines)
    required = ("version", "focal-point", "camera-position", "view-up", "view-angle", "image-width", "image-height")
    missing = [k for k in required if k not in values]
    if missing:
        raise InputError(f"{p}: VTKCam file lacks {', '.join(missing)} (it needs {', '.join(required)})")

    def numbers(key, n):
        v = np.atleast_1d(np.asarray(values[key], dtype=object)).ravel()
        try:
            v = np.array([float(x) for x in v])
        except (TypeError, ValueError):
            raise InputError(f"{p}: VTKCam {key!r} must be {n} number(s), got {plain(values[key])}") from None
        if v.shape != (n,) or not np.all(np.isfinite(v)):
            raise InputError(f"{p}: VTKCam {key!r} must be {n} finite number(s), got {plain(values[key])}")
        return v if n > 1 else float(v[0])

    if numbers("version", 1) != 1.0:
        raise InputError(f"{p}: VTKCam 'version' {values['version']!r} is not supported (Autoscoper reads 1.0)")
    unit = _length_unit(length_unit_mm)
    position, focal, up = (unit * numbers(k, 3) for k in ("camera-position", "focal-point", "view-up"))
    angle, w, h = numbers("view-angle", 1), numbers("image-width", 1), numbers("image-height", 1)
    if not 0 < angle < 180:
        raise InputError(f"{p}: VTKCam 'view-angle' must be in (0, 180) degrees, got {angle:g}")
    forward = focal - position
    if np.linalg.norm(forward) == 0:
        raise InputError(f"{p}: VTKCam 'camera-position' and 'focal-point' coincide")
    forward /= np.linalg.norm(forward)
    side = np.cross(forward, up)
    if np.linalg.norm(side) < 1e-9 * max(np.linalg.norm(up), 1e-300):
        raise InputError(f"{p}: VTKCam 'view-up' {values['view-up']!r} is parallel to the viewing direction")
    side /= np.linalg.norm(side)
    camera_up = np.cross(side, forward)
    world_from_source = rigid(np.column_stack([side, -camera_up, forward]), position)
    focal_px = 1.0 / (2.0 * np.tan(np.radians(angle) / 2.0))
    K = np.array([[w * focal_px, 0.0, w / 2.0], [0.0, h * focal_px, h / 2.0 - 1.0], [0.0, 0.0, 1.0]])
    return fluoroscope_from_camera_matrix(K, world_from_source, (w, h), pixel_spacing_mm)


def _vtkcam_values(p: Path, lines: list[str]) -> dict:
    text = "\n".join(lines)
    try:  # JSON, as the documentation's example (with its trailing comma)
        doc = json.loads(re.sub(r",\s*([}\]])", r"\1", text))
        if isinstance(doc, dict):
            return doc
    except json.JSONDecodeError:
        pass
    values = {}
    for lineno, line in enumerate(lines, start=1):  # Autoscoper's parser: "key: value" lines, "#" comments
        stripped = line.strip()
        if not stripped or stripped.startswith("#") or stripped in "{}":
            continue
        key, sep, value = stripped.partition(":")
        if not sep:
            raise InputError(f"{p}: line {lineno}: expected 'key: value', got {stripped!r}")
        key = key.strip().strip("\"'")
        value = value.strip().rstrip(",").strip()
        if key.startswith("@") or key == "clipping-range":
            continue
        try:
            values[key] = [float(x) for x in value.strip("[]").replace(",", " ").split()] if "[" in value \
                else float(value.strip("\"'"))
        except ValueError:
            raise InputError(f"{p}: line {lineno}: VTKCam {key!r}: not a number or [x, y, z]: {plain(value)}") from None
    return values


def read_autoscoper_camera(path, pixel_spacing_mm: float = 1.0, length_unit_mm: float = 1.0) -> PerspectiveFluoroscope:
    """A fluoroscope from any camera file Autoscoper reads: VTKCam (by suffix, `VTKCAM_SUFFIXES`), else MayaCam 1 or 2.

    See `read_vtkcam` and `read_mayacam`.
    """
    reader = read_vtkcam if Path(path).suffix.lower() in VTKCAM_SUFFIXES else read_mayacam
    return reader(path, pixel_spacing_mm, length_unit_mm)


def write_mayacam(path, fluoroscope: PerspectiveFluoroscope, version: int = 2, length_unit_mm: float = 1.0) -> Path:
    """Write an Autoscoper MayaCam file as XMALab does (inverse of `read_mayacam`).

    Version 1 has one focal length and no skew: a fluoroscope with non-square
    pixels or skew is refused (write version 2).
    """
    unit = _length_unit(length_unit_mm)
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
            raise InputError("MayaCam 1 has one focal length and no skew, and this fluoroscope has "
                             f"fx = {fx:g}, fy = {fy:g}, skew = {fluoroscope.skew_px:g} px: write version 2")
        rz, ry, rx = Rotation.from_matrix(fluoroscope.world_from_source[:3, :3] @ _MAYACAM1_FROM_SOURCE
                                          ).as_euler("ZYX", degrees=True)
        u0, v0, f, scale = K[0, 2] + 1.0, h - K[1, 2], fx, 0.1  # XMALab's image plane sits at "near" = 0.1
        rows = [fluoroscope.source_position_mm / unit, [rx, ry, rz],
                [scale * (w / 2 - u0), scale * (h / 2 - v0), -scale * f], [u0, v0, -f], [scale, w, h]]
        text = _csv_rows(rows)
    else:
        raise InputError(f"MayaCam version must be 1 or 2, got {version!r}")
    return write_text(path, text)


def _csv_rows(rows) -> str:
    return "".join(",".join(f"{float(x):.17g}" for x in row) + "\n" for row in rows)
