"""DICOM X-ray angiography / radio-fluoroscopy images and their geometry (pydicom).

`read_dicom_fluoroscopy` reads the pixel data (one frame of a multi-frame
run) and the acquisition geometry when the tags are present:

==============================  ===========  ===============================================
tag                             keyword      use
==============================  ===========  ===============================================
(0018,1110)                     DistanceSourceToDetector   SID, mm
(0018,1111)                     DistanceSourceToPatient    source to isocentre, mm
(0018,1164)                     ImagerPixelSpacing         detector pixel spacing (row, column), mm
(0018,1510) / (0018,1511)       PositionerPrimaryAngle /   C-arm angles, deg
                                PositionerSecondaryAngle
(0020,0020)                     PatientOrientation         image axes (flips)
==============================  ===========  ===============================================

and says which were missing.  The geometry is in the DICOM patient frame (LPS:
+x the patient's left, +y posterior, +z head), isocentre at the origin, for a
supine patient: at primary = secondary = 0 the beam runs posterior to
anterior (source under the table); a positive primary angle (LAO) turns the
detector toward the patient's left, a positive secondary angle (cranial)
toward the head (DICOM PS3.3 C.8.7.5).  Image rows run from head to feet
unless PatientOrientation says otherwise; columns follow for a right-handed
source frame, and the pixel array is flipped if PatientOrientation says the
columns run the other way, so that drrreg's camera model holds.  Vendors
differ: check the overlay of a first registration.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..fluoroscope import PerspectiveFluoroscope, world_from_source_looking_at

__all__ = ["GEOMETRY_TAGS", "DicomFluoroscopy", "read_dicom_fluoroscopy"]

GEOMETRY_TAGS = ("DistanceSourceToDetector", "DistanceSourceToPatient", "ImagerPixelSpacing",
                 "PositionerPrimaryAngle", "PositionerSecondaryAngle", "PatientOrientation")

_LPS = {"L": (1, 0, 0), "R": (-1, 0, 0), "P": (0, 1, 0), "A": (0, -1, 0), "H": (0, 0, 1), "F": (0, 0, -1)}


@dataclass
class DicomFluoroscopy:
    """A fluoroscopic image from DICOM and what its tags say about the geometry.

    Attributes
    ----------
    image : (h, w) float32
        Stored pixel values (rescaled by Rescale Slope/Intercept when present),
        flipped as needed for drrreg's image convention.
    fluoroscope : PerspectiveFluoroscope or None
        None when SID or pixel spacing is missing.
    missing : list[str]
        Geometry tags that were absent (keywords).
    tags : dict
        The geometry values read.
    flipped_columns : bool
        Whether the image was mirrored left-right to match the camera model.
    """

    image: np.ndarray
    fluoroscope: PerspectiveFluoroscope | None
    missing: list = field(default_factory=list)
    tags: dict = field(default_factory=dict)
    flipped_columns: bool = False


def _beam(primary_deg: float, secondary_deg: float) -> np.ndarray:
    """Unit vector from source to detector in LPS for the C-arm angles."""
    a, b = np.radians(primary_deg), np.radians(secondary_deg)
    return np.array([np.sin(a) * np.cos(b), -np.cos(a) * np.cos(b), np.sin(b)])


def _direction(letters: str) -> np.ndarray:
    """LPS direction of a PatientOrientation value such as "L", "FL" or "HP"."""
    vec = sum((np.asarray(_LPS[c], float) for c in letters.upper() if c in _LPS), np.zeros(3))
    if not np.any(vec):
        raise InputError(f"PatientOrientation value {letters!r} has none of L, R, A, P, H, F")
    return vec / np.linalg.norm(vec)


def read_dicom_fluoroscopy(path, frame: int = 0) -> DicomFluoroscopy:
    """Read one frame of a DICOM XA/RF (or DX/CR) image and its geometry.

    Parameters
    ----------
    path : str or Path
    frame : int
        Frame of a multi-frame image (cine run).

    Raises
    ------
    FileNotFoundError, InputError
        Missing file, not DICOM, no pixel data, frame out of range.
    """
    try:
        import pydicom
    except ImportError:
        raise InputError("reading DICOM needs pydicom: pip install pydicom") from None
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: DICOM file not found")
    try:
        ds = pydicom.dcmread(path)
        pixels = ds.pixel_array
    except Exception as exc:  # pydicom raises many kinds: report them as one
        raise InputError(f"{path}: not a readable DICOM image ({type(exc).__name__}: {exc})") from None
    frames = int(getattr(ds, "NumberOfFrames", 1) or 1)
    if frames > 1:
        if not 0 <= frame < frames:
            raise InputError(f"{path}: frame {frame} out of range (the run has {frames} frames)")
        pixels = pixels[frame]
    if pixels.ndim != 2:
        raise InputError(f"{path}: expected a grey image, got pixel data of shape {pixels.shape}")
    image = pixels.astype(np.float32) * float(getattr(ds, "RescaleSlope", 1) or 1) + float(
        getattr(ds, "RescaleIntercept", 0) or 0)
    tags = {k: getattr(ds, k) for k in GEOMETRY_TAGS if k in ds and getattr(ds, k) not in (None, "")}
    missing = [k for k in GEOMETRY_TAGS if k not in tags]
    h, w = image.shape
    if "DistanceSourceToDetector" not in tags or "ImagerPixelSpacing" not in tags:
        return DicomFluoroscopy(image, None, missing, _plain(tags))
    sid = float(tags["DistanceSourceToDetector"])
    row_spacing, column_spacing = (float(v) for v in tags["ImagerPixelSpacing"])
    sod = float(tags.get("DistanceSourceToPatient", 0.75 * sid))
    beam = _beam(float(tags.get("PositionerPrimaryAngle", 0.0)), float(tags.get("PositionerSecondaryAngle", 0.0)))
    up = np.array([0.0, 0.0, 1.0])
    orientation = tags.get("PatientOrientation")
    if orientation is not None and len(orientation) == 2:
        up = -_direction(str(orientation[1]))  # rows run along orientation[1]: image up is its opposite
    if abs(up @ beam) > 0.99:  # a beam along the head-foot axis: take anterior as up
        up = np.array([0.0, -1.0, 0.0])
    world_from_source = world_from_source_looking_at(-sod * beam, np.zeros(3), up)
    flipped = False
    if orientation is not None and len(orientation) == 2:
        flipped = bool(world_from_source[:3, 0] @ _direction(str(orientation[0])) < 0)
        if flipped:
            image = image[:, ::-1].copy()
    fluoro = PerspectiveFluoroscope(sid, (column_spacing, row_spacing), (w, h), world_from_source=world_from_source)
    return DicomFluoroscopy(image, fluoro, missing, _plain(tags), flipped)


def _plain(tags: dict) -> dict:
    """Tag values as JSON-friendly Python values."""
    out = {}
    for key, value in tags.items():
        if hasattr(value, "__len__") and not isinstance(value, str):
            out[key] = [float(v) if key != "PatientOrientation" else str(v) for v in value]
        else:
            out[key] = float(value) if key != "PatientOrientation" else str(value)
    return out
