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
    bottom, and ``Z = -f`` (f in pixels, one for both axes); and ``scale,
    width, height`` (a size of 0 means 1024).  In drrreg terms ``cx = u0 - 1``,
    ``cy = height - v0``, ``fx = fy = -Z`` and ``world_from_source = [R
    diag(1, -1, -1) | position]``.

    Lengths are in the units of the calibration object (Autoscoper's
    loadMayaCam1 says centimetres): `length_unit_mm` converts (10 for cm).
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from ..errors import InputError
from ..fluoroscope import PerspectiveFluoroscope
from ..pose import check_rigid, invert_rigid, rigid
from .files import write_json, write_text

__all__ = [
    "DLT_ORIGINS",
    "POINT_COLUMNS",
    "dlt_coefficients",
    "fluoroscope_from_camera_matrix",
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
#: Image origins of DLT coefficients' 1-based pixel coordinates (XMALab's first).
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
    InputError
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


def _unit(length_unit_mm) -> float:
    if not (np.isfinite(length_unit_mm) and length_unit_mm > 0):
        raise InputError(f"length_unit_mm must be positive (mm per length unit of the file, 10 for cm), "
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
    fluoro = PerspectiveFluoroscope.from_projection_matrix(P @ np.diag([1.0 / _unit(length_unit_mm)] * 3 + [1.0]),
                                                           size, pixel_spacing_mm)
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
    P = P @ np.diag([_unit(length_unit_mm)] * 3 + [1.0])
    if abs(P[2, 3]) <= 1e-9 * np.linalg.norm(P[2, :3]):
        raise InputError("the world origin lies in the source's plane parallel to the detector: DLT coefficients "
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
                         f"got {image_size_px!r}")
    try:
        return [fluoroscope_from_dlt(c, s, pixel_spacing_mm, origin, length_unit_mm) for c, s in zip(columns, sizes)]
    except ValueError as exc:
        raise InputError(f"{path}: {exc}") from None


def write_xmalab_dlt(path, fluoroscopes, origin: str = "bottom-left", length_unit_mm: float = 1.0) -> Path:
    """Write DLT coefficients as XMALab does: 11 lines, one column per fluoroscope, 17 digits."""
    columns = np.array([dlt_coefficients(f, origin, length_unit_mm) for f in fluoroscopes])
    return write_text(path, _csv_rows(columns.T))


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
    InputError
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
        raise InputError(msg if msg.startswith(str(p)) else f"{p}: {msg}") from None


def _read_mayacam1(path: Path, spacing: float, unit: float) -> PerspectiveFluoroscope:
    rows = _read_numbers(path, "MayaCam 1")
    if len(rows) != 5 or any(len(r) != 3 for r in rows):
        raise InputError("MayaCam 1 must have 5 lines of 3 numbers (position; rotation deg; image plane; "
                         f"u0, v0, Z; scale, width, height), got {[len(r) for r in rows]} numbers per line")
    position, (rx, ry, rz), _, (u0, v0, z), (_, w, h) = rows
    size = (w or _MAYACAM1_DEFAULT_SIZE, h or _MAYACAM1_DEFAULT_SIZE)
    if not z < 0:
        raise InputError(f"MayaCam 1 line 4: Z (the third value) is minus the focal length in pixels and must be "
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
            raise InputError(f"line {lineno}: expected a section title ({', '.join(_MAYACAM2_SECTIONS)})")
        try:
            sections[name].append([float(c) for c in text.split(",")])
        except ValueError:
            raise InputError(f"line {lineno}: not comma-separated numbers: {text!r}") from None
    for name, n in _MAYACAM2_SECTIONS.items():
        if len(sections.get(name, [])) != n:
            raise InputError(f"MayaCam 2 section {name!r} must have {n} line(s) of numbers, "
                             f"got {len(sections.get(name, []))}")
    return sections


def _read_mayacam2(lines: list[str], spacing: float, unit: float) -> PerspectiveFluoroscope:
    s = _mayacam2_sections(lines)
    K = np.array(s["camera matrix"])
    t = np.array(s["translation"])
    if len(s["image size"][0]) != 2:
        raise InputError("MayaCam 2 'image size' must be one line 'width,height'")
    if K.shape != (3, 3) or not np.allclose(K[1:, :2], [[0.0, K[1, 1]], [0.0, 0.0]]) or K[2, 2] != 1.0:
        raise InputError(f"MayaCam 2 'camera matrix' must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]], got {K.tolist()}")
    if t.shape != (3, 1):
        raise InputError("MayaCam 2 'translation' must be three lines of one number")
    source_from_world = check_rigid(rigid(np.array(s["rotation"]), unit * t[:, 0]), "MayaCam 2 rotation")
    return fluoroscope_from_camera_matrix(K, invert_rigid(source_from_world), tuple(s["image size"][0]), spacing)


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
