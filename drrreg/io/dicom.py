"""DICOM X-ray angiography / radio-fluoroscopy images and their geometry (pydicom).

`read_dicom_geometry` reads the acquisition geometry from the header alone
(``stop_before_pixels``: header-only files and any transfer syntax give it);
`read_dicom_fluoroscopy` adds the pixel data (one frame of a multi-frame
run).  Compressed pixel data (JPEG, JPEG-LS, JPEG 2000, as XA / RF machines
write) is decoded by pydicom's pylibjpeg plugins (pylibjpeg,
pylibjpeg-libjpeg, pylibjpeg-openjpeg; dependencies of drrreg).  The tags:

==============================  =========================================  ============================================
tag                             keyword                                    use
==============================  =========================================  ============================================
(0018,1110)                     DistanceSourceToDetector                   SID, mm
(0018,1111)                     DistanceSourceToPatient                    source to isocentre (SOD), mm
(0018,1114)                     EstimatedRadiographicMagnificationFactor   SID / SOD: gives SOD when that is missing
(0018,1164)                     ImagerPixelSpacing                         detector pixel spacing (row, column), mm
(0018,1510) / (0018,1511)       PositionerPrimaryAngle /                   C-arm angles, deg
                                PositionerSecondaryAngle
(0020,0020)                     PatientOrientation                         image axes (flips)
==============================  =========================================  ============================================

and says which were missing.  The geometry is in the DICOM patient frame (LPS:
+x the patient's left, +y posterior, +z head), isocentre at the origin, for a
supine patient: at primary = secondary = 0 the beam runs posterior to
anterior (source under the table); a positive primary angle (LAO) turns the
detector toward the patient's left, a positive secondary angle (cranial)
toward the head (DICOM PS3.3 C.8.7.5).  Image rows run from head to feet
unless PatientOrientation says otherwise; columns follow for a right-handed
source frame, and the pixel array is flipped if PatientOrientation says the
columns run the other way, so that drrreg's camera model holds.

Checks: an SID outside `SID_RANGE_MM` (a value in cm or m, most likely) or
an SOD not between 0 and the SID is refused; a magnification factor that
disagrees with SID / SOD by more than 2 % is logged as a warning, as is a
PatientOrientation that contradicts the positioner angles (an image axis
along the beam): the image's up is then taken perpendicular to the beam
(the head, else anterior), never along it.  Vendors differ: check the
overlay of a first registration.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..checks import check_image_size, plain
from ..errors import InputError
from ..fluoroscope import PerspectiveFluoroscope, world_from_source_looking_at

__all__ = ["GEOMETRY_TAGS", "SID_RANGE_MM", "DicomFluoroscopy", "read_dicom_fluoroscopy", "read_dicom_geometry"]

logger = logging.getLogger(__name__)

GEOMETRY_TAGS = ("DistanceSourceToDetector", "DistanceSourceToPatient", "EstimatedRadiographicMagnificationFactor",
                 "ImagerPixelSpacing", "PositionerPrimaryAngle", "PositionerSecondaryAngle", "PatientOrientation")
#: Plausible source-to-image distances, mm: others are refused.
SID_RANGE_MM = (100.0, 3000.0)
#: Largest relative disagreement of the magnification factor with SID / SOD that passes without a warning.
_MAGNIFICATION_TOLERANCE = 0.02
#: An image axis at less than this angle from the beam contradicts the positioner angles.
_CONTRADICTION_DEG = 45.0

_LPS = {"L": (1, 0, 0), "R": (-1, 0, 0), "P": (0, 1, 0), "A": (0, -1, 0), "H": (0, 0, 1), "F": (0, 0, -1)}


@dataclass
class DicomFluoroscopy:
    """A fluoroscopic image from DICOM and what its tags say about the geometry.

    Attributes
    ----------
    image : (h, w) float32 or None
        Stored pixel values (rescaled by Rescale Slope/Intercept when present),
        flipped as needed for drrreg's image convention; None from
        `read_dicom_geometry`.
    fluoroscope : PerspectiveFluoroscope or None
        None when SID or pixel spacing is missing.
    missing : list[str]
        Geometry tags that were absent (keywords).
    tags : dict
        The geometry values read.
    flipped_columns : bool
        Whether the image is (to be) mirrored left-right to match the camera model.
    frames : int
        Number of frames of the file (1 for a single image).
    """

    image: np.ndarray | None
    fluoroscope: PerspectiveFluoroscope | None
    missing: list = field(default_factory=list)
    tags: dict = field(default_factory=dict)
    flipped_columns: bool = False
    frames: int = 1


def _beam(primary_deg: float, secondary_deg: float) -> np.ndarray:
    """Unit vector from source to detector in LPS for the C-arm angles."""
    a, b = np.radians(primary_deg), np.radians(secondary_deg)
    return np.array([np.sin(a) * np.cos(b), -np.cos(a) * np.cos(b), np.sin(b)])


def _direction(letters: str, where: str) -> np.ndarray:
    """LPS direction of a PatientOrientation value such as "L", "FL" or "HP"."""
    vec = sum((np.asarray(_LPS[c], float) for c in letters.upper() if c in _LPS), np.zeros(3))
    if not np.any(vec):
        raise InputError(f"{where}: PatientOrientation value {letters!r} has none of L, R, A, P, H, F")
    return vec / np.linalg.norm(vec)


def _pydicom():
    try:
        import pydicom
    except ImportError:
        raise InputError("reading DICOM needs pydicom: pip install pydicom") from None
    return pydicom


def _dataset(path, stop_before_pixels: bool):
    pydicom = _pydicom()
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: DICOM file not found")
    try:
        return path, pydicom.dcmread(path, stop_before_pixels=stop_before_pixels)
    except Exception as exc:  # pydicom raises many kinds: report them as one
        raise InputError(f"{path}: not a readable DICOM file ({type(exc).__name__}: {exc})") from None


def _number(ds, key: str, where: str) -> float:
    try:
        value = float(getattr(ds, key))
    except (TypeError, ValueError):
        raise InputError(f"{where}: {key} is not a number: {getattr(ds, key)!r}") from None
    if not np.isfinite(value):
        raise InputError(f"{where}: {key} is not finite: {plain(value)}")
    return value


def read_dicom_geometry(path) -> DicomFluoroscopy:
    """The geometry of a DICOM XA/RF (or DX/CR) image from its header, without decoding pixels.

    Header-only files and compressed transfer syntaxes give their geometry;
    ``image`` is None.  See the module docstring for the tags and checks.

    Raises
    ------
    FileNotFoundError, InputError
        Missing file, not DICOM, implausible or contradictory distances; the
        message names the file and the tag.
    """
    path, ds = _dataset(path, stop_before_pixels=True)
    return _geometry(ds, str(path))


def read_dicom_fluoroscopy(path, frame: int = 0) -> DicomFluoroscopy:
    """Read one frame of a DICOM XA/RF (or DX/CR) image and its geometry.

    Parameters
    ----------
    path : str or Path
    frame : int
        Frame of a multi-frame image (cine run); 0 for a single image.

    Raises
    ------
    FileNotFoundError, InputError
        Missing file, not DICOM, no pixel data or no decoder for its transfer
        syntax, frame out of range, implausible geometry; the message names
        the file.
    """
    path, ds = _dataset(path, stop_before_pixels=False)
    where = str(path)
    geometry = _geometry(ds, where)
    if not 0 <= frame < geometry.frames:
        raise InputError(f"{where}: frame {frame} out of range (the file has {geometry.frames} frame"
                         f"{'s' if geometry.frames > 1 else ''}: 0 to {geometry.frames - 1})")
    if "PixelData" not in ds and "FloatPixelData" not in ds and "DoubleFloatPixelData" not in ds:
        raise InputError(f"{where}: the file has no pixel data (a header-only file: use read_dicom_geometry)")
    check_image_size(ds.get("Columns") or 0, ds.get("Rows") or 0, where)  # from the header, before decoding
    if geometry.frames > 1:
        ds.pixel_array_options(index=frame)  # decode that frame only, not the whole run
    try:
        pixels = ds.pixel_array
    except Exception as exc:  # a missing decoder, a corrupt stream: say which transfer syntax
        syntax = getattr(getattr(ds, "file_meta", None), "TransferSyntaxUID", None)
        name = getattr(syntax, "name", syntax)
        raise InputError(f"{where}: cannot decode the pixel data (transfer syntax {name}; JPEG, JPEG-LS and "
                         f"JPEG 2000 need pylibjpeg, pylibjpeg-libjpeg and pylibjpeg-openjpeg): "
                         f"{type(exc).__name__}: {exc}") from None
    if pixels.ndim != 2:
        raise InputError(f"{where}: expected a grey image, got pixel data of shape {pixels.shape}")
    image = pixels.astype(np.float32) * float(getattr(ds, "RescaleSlope", 1) or 1) + float(
        getattr(ds, "RescaleIntercept", 0) or 0)
    if geometry.flipped_columns:
        image = image[:, ::-1].copy()
    geometry.image = image
    return geometry


def _geometry(ds, where: str) -> DicomFluoroscopy:
    frames = int(getattr(ds, "NumberOfFrames", 1) or 1)
    tags = {k: getattr(ds, k) for k in GEOMETRY_TAGS if k in ds and getattr(ds, k) not in (None, "")}
    missing = [k for k in GEOMETRY_TAGS if k not in tags]
    if "DistanceSourceToDetector" not in tags or "ImagerPixelSpacing" not in tags:
        return DicomFluoroscopy(None, None, missing, _plain(tags), frames=frames)
    try:
        h, w = int(ds.Rows), int(ds.Columns)
    except (AttributeError, TypeError, ValueError):
        raise InputError(f"{where}: Rows and Columns (the image size) are missing or not numbers") from None
    check_image_size(w, h, where)
    sid = _number(ds, "DistanceSourceToDetector", where)
    if not SID_RANGE_MM[0] <= sid <= SID_RANGE_MM[1]:
        raise InputError(f"{where}: DistanceSourceToDetector (SID) = {sid:g} mm is outside the plausible "
                         f"{SID_RANGE_MM[0]:g}-{SID_RANGE_MM[1]:g} mm (a value in cm or m?): fix the tag or give the "
                         "fluoroscope's geometry another way")
    try:
        row_spacing, column_spacing = (float(v) for v in tags["ImagerPixelSpacing"])
    except (TypeError, ValueError):
        raise InputError(f"{where}: ImagerPixelSpacing must be two numbers (row, column spacing, mm), "
                         f"got {tags['ImagerPixelSpacing']!r}") from None
    if not (row_spacing > 0 and column_spacing > 0):
        raise InputError(f"{where}: ImagerPixelSpacing must be positive, got {row_spacing:g}, {column_spacing:g}")
    sod = _source_to_isocentre(ds, tags, sid, where)
    beam = _beam(_number(ds, "PositionerPrimaryAngle", where) if "PositionerPrimaryAngle" in tags else 0.0,
                 _number(ds, "PositionerSecondaryAngle", where) if "PositionerSecondaryAngle" in tags else 0.0)
    orientation = tags.get("PatientOrientation")
    if orientation is not None and len(orientation) != 2:
        logger.warning("%s: PatientOrientation %r is not two values (row, column directions): ignored",
                       where, list(orientation))
        orientation = None
    world_from_source = world_from_source_looking_at(-sod * beam, np.zeros(3), _up(orientation, beam, where))
    flipped = False
    if orientation is not None:
        columns_run = _direction(str(orientation[0]), where)
        along = float(world_from_source[:3, 0] @ columns_run)
        flipped = along < 0
        if abs(along) < np.cos(np.radians(_CONTRADICTION_DEG)):
            logger.warning("%s: PatientOrientation %r contradicts the positioner angles: the rows run %s, at %.0f deg "
                           "from the image's horizontal for this beam; check the overlay of a first registration",
                           where, list(orientation), orientation[0], np.degrees(np.arccos(min(abs(along), 1.0))))
    fluoro = PerspectiveFluoroscope(sid, (column_spacing, row_spacing), (w, h), world_from_source=world_from_source)
    return DicomFluoroscopy(None, fluoro, missing, _plain(tags), flipped, frames)


def _source_to_isocentre(ds, tags: dict, sid: float, where: str) -> float:
    magnification = None
    if "EstimatedRadiographicMagnificationFactor" in tags:
        magnification = _number(ds, "EstimatedRadiographicMagnificationFactor", where)
        if magnification < 1:
            raise InputError(f"{where}: EstimatedRadiographicMagnificationFactor = {magnification:g} is below 1 "
                             "(it is SID / SOD)")
    if "DistanceSourceToPatient" in tags:
        sod = _number(ds, "DistanceSourceToPatient", where)
        if not 0 < sod < sid:
            raise InputError(f"{where}: DistanceSourceToPatient (SOD) = {sod:g} mm must lie between 0 and the SID "
                             f"({sid:g} mm)")
        if magnification is not None and abs(sid / sod - magnification) > _MAGNIFICATION_TOLERANCE * magnification:
            logger.warning("%s: EstimatedRadiographicMagnificationFactor %.4g disagrees with SID / SOD = %.4g "
                           "(%g / %g mm) by more than %.0f%%; using the distances", where, magnification, sid / sod,
                           sid, sod, 100 * _MAGNIFICATION_TOLERANCE)
        return sod
    if magnification is not None:
        return sid / magnification
    logger.info("%s: neither DistanceSourceToPatient nor EstimatedRadiographicMagnificationFactor: "
                "the isocentre is assumed at 0.75 SID", where)
    return 0.75 * sid


def _up(orientation, beam: np.ndarray, where: str) -> np.ndarray:
    """The world direction that appears up in the image: from PatientOrientation, never along the beam."""
    if orientation is not None:
        up = -_direction(str(orientation[1]), where)  # rows run along orientation[1]: image up is its opposite
        angle = np.degrees(np.arccos(min(abs(float(up @ beam)), 1.0)))
        if angle >= 90.0 - _CONTRADICTION_DEG:
            return up
        logger.warning("%s: PatientOrientation %r contradicts the positioner angles: the columns run %s, %.0f deg "
                       "from the beam %s; taking the image's up perpendicular to the beam instead",
                       where, list(orientation), orientation[1], angle, np.round(beam, 3).tolist())
    # the head, unless the beam runs head to foot: then anterior (they are perpendicular, so one is > 45 deg off)
    for up in (np.array([0.0, 0.0, 1.0]), np.array([0.0, -1.0, 0.0])):
        if abs(float(up @ beam)) < np.cos(np.radians(45.0)):
            return up
    return np.array([0.0, 0.0, 1.0]) if abs(beam[2]) < abs(beam[1]) else np.array([0.0, -1.0, 0.0])


def _plain(tags: dict) -> dict:
    """Tag values as JSON-friendly Python values."""
    out = {}
    for key, value in tags.items():
        if hasattr(value, "__len__") and not isinstance(value, str):
            out[key] = [float(v) if key != "PatientOrientation" else str(v) for v in value]
        else:
            out[key] = float(value) if key != "PatientOrientation" else str(value)
    return out
