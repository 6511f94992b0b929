"""CT volume files: NIfTI, NRRD, DICOM series and Autoscoper TIFF stacks, read as `drrreg.volume.Volume`.

`read_volume` picks the reader by the path: a folder is a DICOM series,
``.nii`` / ``.nii.gz`` NIfTI (nibabel), ``.nrrd`` / ``.nhdr`` NRRD (pynrrd),
``.tif`` / ``.tiff`` a TIFF stack (tifffile; one page a slice, 8- or 16-bit,
any compression imagecodecs reads, LZW and PackBits included).
`read_volume_values` returns the stored values and geometry before they
become attenuation (`drrreg.volume.Volume.from_values` documents that step);
`volume_from_dict` reads a scene file's ``"volume"`` key.

Every reader returns values indexed ``[k, j, i]`` and ``mesh_from_voxel``,
the map from voxel indices ``(i, j, k)`` to the voxel *centres* in the bone
model's mm frame (see `drrreg.volume`).  What that frame is, per format:

DICOM series, NIfTI, NRRD: the patient frame, LPS by default
    DICOM's patient frame (LPS: +x the patient's left, +y posterior, +z
    head), which is also ITK's and 3D Slicer's default for saved models, so a
    mesh exported from the same CT shares the volume's poses.
    ``frame="ras"`` gives RAS (+x right, +y anterior) instead: x and y negated.

    - DICOM: ``i`` runs along a slice's rows (ImageOrientationPatient[0:3],
      spaced PixelSpacing[1]), ``j`` down its columns (IOP[3:6],
      PixelSpacing[0]), ``k`` from slice to slice sorted along the normal
      IOP[0:3] x IOP[3:6]; ImagePositionPatient of the first slice is voxel
      (0, 0, 0)'s centre; RescaleSlope / RescaleIntercept are applied per
      slice (values in HU).  Unevenly spaced, duplicated or differently
      oriented slices are refused, as are series mixed in one folder.
    - NIfTI: nibabel's affine (the sform, else the qform, else the pixdim
      scaling of nibabel's base affine) maps ``(i, j, k)`` to RAS+ mm; drrreg
      negates x and y for LPS.  A zero voxel size (pixdim) without an sform is
      refused (nibabel would read 1 mm), as are CIFTI-2 and other non-volume images.
      scl_slope / scl_inter are applied (once); values are read as float32.
    - NRRD: ``space directions`` (one column per axis, i first) and
      ``space origin``; a ``space`` of right-anterior-superior (or
      left-anterior-superior) is turned into LPS; ``scanner-xyz``,
      ``3D-right-handed`` or no space are taken as they are.  Without
      directions, ``spacings`` (or ``voxel_size_mm``) give an axis-aligned grid.

TIFF stacks: Autoscoper's volume frame (``frame="autoscoper"``, the default)
    The frame in which Autoscoper (BrownBiomechanics/Autoscoper,
    ``libautoscoper/src/VolumeDescription.cpp`` and the ray casters
    ``gpu/{opencl/kernel/RayCaster.cl, cuda/RayCaster_kernels.cu}``) places a
    stack of W columns, H rows and D pages with ``VoxelSize sx sy sz``: the
    ray marcher's unit box ``[0, 1] x [0, 1] x [-1, 0]`` is scaled by the
    stack's size in mm and sampled at texture coordinates ``(x, 1 - y, -z)``,
    so the centre of column ``i``, row ``j``, page ``k`` is at::

        x = sx * (i + 0.5)            column 0 at the left, x grows with i
        y = sy * (H - j - 0.5)        row 0 (the first row of a page) at the top, y grows upward
        z = -sz * (k + 0.5)           page 0 at z = 0, later pages towards -z

    The stack fills ``[0, W sx] x [0, H sy] x [-D sz, 0]`` mm; the frame is
    right-handed (a 180 deg turn about x of the index axes, no mirror).
    ``VolumeFlip fx fy fz`` reverses the index along i, j or k first
    (``i -> W - 1 - i`` where fx is 1; one flip mirrors the bone).  Autoscoper
    crops the stack to its non-zero voxels without moving this frame, and
    the pose it tracks (``Tracker.cpp``: ``CoordFrame::from_xyzypr`` of the
    x, y, z, yaw, pitch, roll curves its tracking files store) maps this frame
    to the cameras' world frame: it is drrreg's ``world_from_mesh`` for a
    volume read this way (check the files' matrix layout when exchanging).  ``origin_mm``
    is added to every position (default 0).
    ``frame="index"`` instead puts voxel ``(i, j, k)`` (after flips) at
    ``voxel_size_mm * (i, j, k) + origin_mm``.

    TIFF stacks store raw values; the default ``rescale`` (1, -1024) reads
    them as 12-bit CT numbers (HU + 1024, 0 to 4095, as DICOM CT with a
    RescaleIntercept of -1024 stores them), so 0, the masked-out background
    of a cropped bone, is air.  The wrist sample stacks hold 0 to 4095 in an
    undocumented encoding; a DRR needs attenuation only up to a common
    factor, and this default makes it proportional to ``value - 24``: within
    2.4% of proportional to the stored value (as Autoscoper's own DRR takes
    it) for bone above 1000.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import NamedTuple

import numpy as np

from ..checks import check_image_size, plain
from ..errors import InputError
from ..mesh import SUPPORTED_EXTENSIONS, load_mesh
from ..volume import Volume, mesh_from_voxel_affine

__all__ = [
    "MAX_VOLUME_VOXELS",
    "TIFF_RESCALE",
    "VOLUME_KEYS",
    "VOLUME_SUFFIXES",
    "VolumeValues",
    "autoscoper_mesh_from_voxel",
    "read_volume",
    "read_volume_values",
    "volume_from_dict",
]

#: Most voxels of a volume that is read (1024^3: a 512^3 CT is an eighth of it); checked from the file's header.
MAX_VOLUME_VOXELS = 1024 ** 3


def _check_voxels(shape, where: str, stored_bytes: int = 4) -> None:
    """Refuse, from its header, a volume of more than `MAX_VOLUME_VOXELS` voxels or one that cannot fit in memory.

    Reading holds the stored values (`stored_bytes` a voxel) beside float32 values and their reordered copy.
    """
    count = int(np.prod([int(n) for n in shape], dtype=object))
    size = " x ".join(str(int(n)) for n in shape)
    if count > MAX_VOLUME_VOXELS:
        raise InputError(f"{where}: the volume is {size} voxels ({count}), more "
                         f"than drrreg reads (at most {MAX_VOLUME_VOXELS}, e.g. 1024^3); crop or resample it first")
    need, free = count * (stored_bytes + 8), _available_memory_bytes()
    if free is not None and need > free:
        raise InputError(f"{where}: reading the volume ({size} voxels of {stored_bytes} bytes) needs about "
                         f"{need / 2 ** 30:.1f} GiB of memory, {free / 2 ** 30:.1f} GiB is available; crop it to the "
                         "bone (e.g. 3D Slicer's Crop Volume) or downsample it (e.g. every second voxel) first")


def _available_memory_bytes() -> int | None:
    """Memory this process can still have (Linux's MemAvailable, within a cgroup limit); None where unknown."""
    try:
        with open("/proc/meminfo", encoding="ascii") as f:
            free = next(int(line.split()[1]) * 1024 for line in f if line.startswith("MemAvailable:"))
    except (OSError, StopIteration, ValueError):
        return None
    try:  # a container's limit (cgroup v2)
        limit = Path("/sys/fs/cgroup/memory.max").read_text().strip()
        if limit != "max":
            free = min(free, int(limit) - int(Path("/sys/fs/cgroup/memory.current").read_text()))
    except (OSError, ValueError):
        pass
    return free


#: File name endings `read_volume` reads (a folder is a DICOM series).
VOLUME_SUFFIXES = (".nii", ".nii.gz", ".nrrd", ".nhdr", ".tif", ".tiff")

#: Default (slope, intercept) of TIFF stacks: stored values are HU + 1024.
TIFF_RESCALE = (1.0, -1024.0)

#: Keys of a scene's ``"volume"`` object.
VOLUME_KEYS = ("path", "voxel_size_mm", "origin_mm", "flip", "frame", "rescale", "value_unit", "threshold",
               "bone_only", "mask")

_LPS_FROM_RAS = np.diag([-1.0, -1.0, 1.0, 1.0])
_NRRD_SPACES = {  # NRRD space -> 4x4 from that space to LPS
    "right-anterior-superior": _LPS_FROM_RAS, "ras": _LPS_FROM_RAS,
    "left-anterior-superior": np.diag([1.0, -1.0, 1.0, 1.0]), "las": np.diag([1.0, -1.0, 1.0, 1.0]),
    "left-posterior-superior": np.eye(4), "lps": np.eye(4),
}


class VolumeValues(NamedTuple):
    """Stored values and geometry of a volume file, before conversion to attenuation."""

    values: np.ndarray
    """(nk, nj, ni) stored values (DICOM / NIfTI rescale applied), indexed ``[k, j, i]``."""
    mesh_from_voxel: np.ndarray
    """4x4 map from voxel indices (i, j, k, 1) to voxel centres, mm."""
    rescale: tuple[float, float]
    """The format's default (slope, intercept) to CT numbers (HU)."""


def autoscoper_mesh_from_voxel(shape, voxel_size_mm, flip=(0, 0, 0)) -> np.ndarray:
    """``mesh_from_voxel`` of a TIFF stack in Autoscoper's volume frame (see the module notes).

    Parameters
    ----------
    shape : (nk, nj, ni)
        The stack's array shape: pages, rows, columns.
    voxel_size_mm : (3,) float
        Autoscoper's ``VoxelSize``: along columns, rows, pages.
    flip : (3,) bool
        Autoscoper's ``VolumeFlip``.

    Examples
    --------
    >>> m = autoscoper_mesh_from_voxel((10, 20, 30), (0.5, 0.5, 1.0))
    >>> (m @ [0, 0, 0, 1])[:3].tolist(), (m @ [29, 19, 9, 1])[:3].tolist()
    ([0.25, 9.75, -0.5], [14.75, 0.25, -9.5])
    """
    nk, nj, ni = (int(n) for n in shape)
    sx, sy, sz = (float(s) for s in voxel_size_mm)
    fx, fy, fz = (bool(f) for f in flip)
    # the flipped index t = a * index + b, then x = sx (t_i + 1/2), y = sy (H - t_j - 1/2), z = -sz (t_k + 1/2)
    (ai, bi), (aj, bj), (ak, bk) = ((-1.0, n - 1.0) if f else (1.0, 0.0) for n, f in ((ni, fx), (nj, fy), (nk, fz)))
    m = np.eye(4)
    m[0, 0], m[0, 3] = sx * ai, sx * (bi + 0.5)
    m[1, 1], m[1, 3] = -sy * aj, sy * (nj - bj - 0.5)
    m[2, 2], m[2, 3] = -sz * ak, -sz * (bk + 0.5)
    return m


# --------------------------------------------------------------------------
# entry points
# --------------------------------------------------------------------------


def read_volume_values(path, *, voxel_size_mm=None, origin_mm=None, flip=None, frame=None,
                       where: str | None = None) -> VolumeValues:
    """Read a volume file's stored values and geometry (see the module notes for each format).

    Parameters
    ----------
    path : path-like
        A NIfTI, NRRD or TIFF file, or a folder holding one DICOM CT series.
    voxel_size_mm : (3,) float, optional
        Voxel size along i, j, k (columns, rows, pages), mm: required for
        TIFF stacks and NRRD files without spacing, refused where the file
        has its own.
    origin_mm : (3,) float, optional
        TIFF stacks and NRRD files without directions: added to every position.
    flip : (3,) bool, optional
        TIFF stacks: Autoscoper's ``VolumeFlip``.
    frame : str, optional
        TIFF: ``"autoscoper"`` (default) or ``"index"``; others: ``"lps"``
        (default) or ``"ras"``.
    where : str, optional
        How messages name the input (default: the path).

    Raises
    ------
    drrreg.errors.InputError
        A missing or unreadable file, wrong dimensions, no spacing, singular
        orientation, unevenly spaced DICOM slices, or options the format does
        not take.
    """
    path = Path(os.fspath(path))
    where = where or str(path)
    if not path.exists():
        raise InputError(f"{where}: volume file not found")
    kind = _format(path, where)
    if kind == "tiff":
        _check_frame(frame, ("autoscoper", "index"), where)
        return _read_tiff(path, voxel_size_mm, origin_mm, flip, frame or "autoscoper", where)
    _check_frame(frame, ("lps", "ras"), where)
    if flip is not None and any(flip):
        raise InputError(f"{where}: flip applies to TIFF stacks; {kind.upper()} files carry their orientation")
    if kind == "nrrd":
        values, matrix = _read_nrrd(path, voxel_size_mm, origin_mm, where)
    else:
        for key, given in (("voxel_size_mm", voxel_size_mm), ("origin_mm", origin_mm)):
            if given is not None:
                raise InputError(f"{where}: {key} applies to TIFF stacks (and NRRD without spacing); "
                                 f"this {kind.upper()} volume carries its own geometry: remove {key}")
        values, matrix = _read_nifti(path, where) if kind == "nifti" else _read_dicom_series(path, where)
    if frame == "ras":
        matrix = _LPS_FROM_RAS @ matrix  # the same sign flip maps LPS to RAS
    return VolumeValues(values, matrix, (1.0, 0.0))


def read_volume(path, *, voxel_size_mm=None, origin_mm=None, flip=None, frame=None, rescale=None,
                value_unit: str = "hu", threshold=None, bone_only=None, mask=None, label=None,
                where: str | None = None) -> Volume:
    """Read a CT volume file as a `Volume` in its documented mm frame.

    Parameters
    ----------
    path, voxel_size_mm, origin_mm, flip, frame, where
        See `read_volume_values`.
    rescale : (slope, intercept), optional
        Stored values to CT numbers (HU); default `TIFF_RESCALE` for TIFF
        stacks, (1, 0) for the others (whose files carry their own rescale).
    value_unit, threshold, bone_only, label
        See `drrreg.volume.Volume.from_values`.
    mask : path-like or array, optional
        A label / mask volume on the same grid (a file read with the same
        geometry options, or an array ``[k, j, i]``), or a closed mesh file
        (``.stl``, ``.ply``, ``.obj``, ``.vtp``) in the volume's mm frame: only
        voxels inside it are kept.

    Examples
    --------
    >>> import tempfile, pathlib, tifffile
    >>> path = pathlib.Path(tempfile.mkdtemp()) / "bone.tif"
    >>> tifffile.imwrite(path, np.full((3, 4, 5), 2024, np.uint16), photometric="minisblack",
    ...                  compression="lzw")
    >>> v = read_volume(path, voxel_size_mm=(0.5, 0.5, 1.0))
    >>> v.shape, v.bounds_mm.tolist()
    ((3, 4, 5), [[0.0, 0.0, -3.0], [2.5, 2.0, 0.0]])
    """
    where = where or str(path)
    values, matrix, default_rescale = read_volume_values(path, voxel_size_mm=voxel_size_mm, origin_mm=origin_mm,
                                                         flip=flip, frame=frame, where=where)
    mesh = None
    mask_values = None
    if mask is not None:
        if isinstance(mask, (str, os.PathLike)):
            mask_path = Path(os.fspath(mask))
            mask_where = f"{where}: mask {mask_path}"
            if mask_path.suffix.lower() in SUPPORTED_EXTENSIONS:
                try:
                    mesh = load_mesh(mask_path)
                except (OSError, ValueError) as exc:
                    raise InputError(f"{mask_where}: {exc}") from None
            else:
                mask_values, mask_matrix, _ = read_volume_values(mask_path, voxel_size_mm=voxel_size_mm,
                                                                 origin_mm=origin_mm, flip=flip, frame=frame,
                                                                 where=mask_where)
                if mask_values.shape != values.shape or not np.allclose(mask_matrix, matrix, atol=1e-4):
                    raise InputError(f"{mask_where}: the mask's grid (shape {mask_values.shape}) differs from the "
                                     f"volume's (shape {values.shape}) or lies elsewhere; give a mask on the same grid")
        else:
            mask_values = np.asarray(mask)
    return Volume.from_values(values, matrix, rescale=default_rescale if rescale is None else rescale,
                              value_unit=value_unit, threshold=threshold, bone_only=bone_only, mask=mask_values,
                              label=label, mesh=mesh, name=where)


def volume_from_dict(d, base_dir, where: str) -> Volume:
    """A scene file's ``"volume"`` key: a path, or an object with the keys `VOLUME_KEYS`.

    ``{"path": ..., "voxel_size_mm": [sx, sy, sz], "origin_mm": [x, y, z],
    "flip": [fx, fy, fz], "frame": ..., "rescale": [slope, intercept],
    "value_unit": "hu", "threshold": HU, "bone_only": HU,
    "mask": PATH or {"path": PATH, "label": N}}``, as `read_volume` takes them;
    relative paths are relative to `base_dir` (the scene file's folder).

    Parameters
    ----------
    d : str or dict
    base_dir : path-like
    where : str
        The file and key, e.g. ``"scene.json: bones.radius.volume"``; every
        message starts with it and names the key at fault.

    Examples
    --------
    >>> import tempfile, pathlib, tifffile
    >>> folder = pathlib.Path(tempfile.mkdtemp())
    >>> tifffile.imwrite(folder / "rad.tif", np.full((3, 4, 5), 2024, np.uint16), photometric="minisblack")
    >>> volume_from_dict({"path": "rad.tif", "voxel_size_mm": [0.4, 0.4, 0.6]}, folder, "scene.json: volume").shape
    (3, 4, 5)
    """
    if isinstance(d, (str, os.PathLike)):
        d = {"path": d}
    if not isinstance(d, dict):
        raise InputError(f"{where} must be a path or an object with keys {', '.join(VOLUME_KEYS)}, "
                         f"got {type(d).__name__}")
    unknown = sorted(set(d) - set(VOLUME_KEYS))
    if unknown:
        raise InputError(f"{where}: unknown key(s) {', '.join(unknown)}; a volume takes {', '.join(VOLUME_KEYS)}")
    if "path" not in d:
        raise InputError(f"{where}.path is missing: give the volume file (or DICOM folder)")
    base_dir = Path(os.fspath(base_dir))
    path = _path(d["path"], base_dir, f"{where}.path")
    options = {
        "voxel_size_mm": _triple(d.get("voxel_size_mm"), f"{where}.voxel_size_mm", positive=True),
        "origin_mm": _triple(d.get("origin_mm"), f"{where}.origin_mm"),
        "flip": _flip(d.get("flip"), f"{where}.flip"),
        "frame": _string(d.get("frame"), f"{where}.frame"),
        "value_unit": _string(d.get("value_unit"), f"{where}.value_unit") or "hu",
        "threshold": _number(d.get("threshold"), f"{where}.threshold"),
        "bone_only": _number(d.get("bone_only"), f"{where}.bone_only"),
    }
    rescale = d.get("rescale")
    if rescale is not None:
        if (not isinstance(rescale, (list, tuple)) or len(rescale) != 2
                or not all(_is_number(x) for x in rescale) or rescale[0] == 0):
            raise InputError(f"{where}.rescale must be [slope, intercept] with a non-zero slope, got {plain(rescale)}")
        options["rescale"] = tuple(float(x) for x in rescale)
    mask = d.get("mask")
    if mask is not None:
        if isinstance(mask, dict):
            extra = sorted(set(mask) - {"path", "label"})
            if extra or "path" not in mask:
                raise InputError(f"{where}.mask must be a path or {{\"path\": ..., \"label\": N}}, got {mask!r}")
            if "label" in mask and (not _is_number(mask["label"]) or int(mask["label"]) != mask["label"]):
                raise InputError(f"{where}.mask.label must be a whole number, got {plain(mask['label'])}")
            options["label"] = None if mask.get("label") is None else int(mask["label"])
            mask = mask["path"]
        options["mask"] = _path(mask, base_dir, f"{where}.mask")
    try:
        return read_volume(path, where=f"{where} ({path})", **options)
    except InputError:
        raise
    except (OSError, ValueError) as exc:
        raise InputError(f"{where} ({path}): {exc}") from None


# --------------------------------------------------------------------------
# scene-file values
# --------------------------------------------------------------------------


def _is_number(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and bool(np.isfinite(x))


def _number(x, what: str):
    if x is None:
        return None
    if not _is_number(x):
        raise InputError(f"{what} must be a number, got {plain(x)}")
    return float(x)


def _string(x, what: str):
    if x is not None and not isinstance(x, str):
        raise InputError(f"{what} must be a string, got {plain(x)}")
    return x


def _triple(x, what: str, positive: bool = False):
    if x is None:
        return None
    if not isinstance(x, (list, tuple)) or len(x) != 3 or not all(_is_number(v) for v in x):
        raise InputError(f"{what} must be three numbers (mm), got {plain(x)}")
    if positive and min(x) <= 0:
        raise InputError(f"{what} must be three positive numbers (mm), got {plain(x)}")
    return tuple(float(v) for v in x)


def _flip(x, what: str):
    if x is None:
        return None
    if not isinstance(x, (list, tuple)) or len(x) != 3 or not all(v in (0, 1) for v in x):
        raise InputError(f"{what} must be three 0 / 1 values (Autoscoper's VolumeFlip), got {plain(x)}")
    return tuple(bool(v) for v in x)


def _path(x, base_dir: Path, what: str) -> Path:
    if not isinstance(x, (str, os.PathLike)) or not os.fspath(x):
        raise InputError(f"{what} must be a file path (a string), got {plain(x)}")
    path = Path(os.fspath(x)).expanduser()
    return path if path.is_absolute() else base_dir / path


# --------------------------------------------------------------------------
# readers
# --------------------------------------------------------------------------


def _format(path: Path, where: str) -> str:
    if path.is_dir():
        return "dicom"
    name = path.name.lower()
    if name.endswith((".nii", ".nii.gz")):
        return "nifti"
    if name.endswith((".nrrd", ".nhdr")):
        return "nrrd"
    if name.endswith((".tif", ".tiff")):
        return "tiff"
    hint = " (a DICOM CT volume is a series: give its folder)" if name.endswith(".dcm") else ""
    raise InputError(f"{where}: unsupported volume format{hint}; give a folder of DICOM slices or a file ending in "
                     f"{', '.join(VOLUME_SUFFIXES)}")


def _check_frame(frame, allowed, where: str) -> None:
    if frame is not None and frame not in allowed:
        raise InputError(f"{where}: frame must be one of {', '.join(allowed)} for this format, got {frame!r}")


def _three_d_shape(shape: tuple, where: str, what: str) -> tuple:
    """The 3-D shape of a volume of `shape`, without trailing singleton axes (NIfTI / NRRD keep them)."""
    given = tuple(shape)
    while len(shape) > 3 and shape[-1] == 1:
        shape = shape[:-1]
    if len(shape) != 3:
        raise InputError(f"{where}: a volume needs 3 dimensions, this {what} has shape {given}")
    if min(shape) < 1:
        raise InputError(f"{where}: the {what} is empty (shape {given})")
    return tuple(shape)


def _three_d(values: np.ndarray, where: str, what: str) -> np.ndarray:
    return values.reshape(_three_d_shape(values.shape, where, what))


def _voxel_size(voxel_size_mm, where: str, why: str) -> np.ndarray:
    if voxel_size_mm is None:
        raise InputError(f"{where}: no spacing: {why}; give voxel_size_mm (mm along columns, rows, slices)")
    size = np.asarray(voxel_size_mm, dtype=np.float64).reshape(-1)
    if size.shape != (3,) or not np.all(np.isfinite(size)) or np.any(size <= 0):
        raise InputError(f"{where}: voxel_size_mm must be three positive numbers (mm), got {plain(voxel_size_mm)}")
    return size


def _origin(origin_mm, where: str) -> np.ndarray:
    if origin_mm is None:
        return np.zeros(3)
    origin = np.asarray(origin_mm, dtype=np.float64).reshape(-1)
    if origin.shape != (3,) or not np.all(np.isfinite(origin)):
        raise InputError(f"{where}: origin_mm must be three finite numbers (mm), got {plain(origin_mm)}")
    return origin


def _read_tiff(path: Path, voxel_size_mm, origin_mm, flip, frame: str, where: str) -> VolumeValues:
    import tifffile

    size = _voxel_size(voxel_size_mm, where, "a TIFF stack carries no voxel size")
    flips = (False, False, False) if flip is None else tuple(bool(f) for f in flip)
    if len(flips) != 3:
        raise InputError(f"{where}: flip must be three 0 / 1 values (Autoscoper's VolumeFlip), got {plain(flip)}")
    try:
        with tifffile.TiffFile(path) as tif:
            if len(tif.pages):  # sizes from the headers, before any slice is decoded
                first = tif.pages[0]
                check_image_size(first.imagewidth, first.imagelength, f"{where}: slice 0")
                _check_voxels((len(tif.pages), first.imagelength, first.imagewidth), where)
                for n, page in enumerate(tif.pages):
                    if (page.imagewidth, page.imagelength) != (first.imagewidth, first.imagelength):
                        raise InputError(f"{where}: page {n} is {page.imagewidth}x{page.imagelength} px, page 0 "
                                         f"{first.imagewidth}x{first.imagelength}: all slices of a stack must match")
            pages = [page.asarray() for page in tif.pages]
    except InputError:
        raise
    except (tifffile.TiffFileError, ValueError, OSError, RuntimeError) as exc:
        raise InputError(f"{where}: cannot read the TIFF stack: {exc}") from None
    if not pages:
        raise InputError(f"{where}: the TIFF file has no pages")
    first = pages[0]
    for n, page in enumerate(pages):
        if page.ndim != 2:
            raise InputError(f"{where}: page {n} has shape {page.shape}: a volume's pages must be single-channel "
                             "(grey) images, one slice each")
        if page.shape != first.shape or page.dtype != first.dtype:
            raise InputError(f"{where}: page {n} is {page.shape} {page.dtype}, page 0 {first.shape} {first.dtype}: "
                             "all slices of a stack must match")
    if len(pages) < 2:
        raise InputError(f"{where}: a volume needs 3 dimensions, this TIFF has a single page {first.shape}; "
                         "store one slice per page")
    if not (np.issubdtype(first.dtype, np.integer) or np.issubdtype(first.dtype, np.floating)):
        raise InputError(f"{where}: pages of dtype {first.dtype} are not grey values")
    values = np.stack(pages)
    if frame == "autoscoper":
        matrix = autoscoper_mesh_from_voxel(values.shape, size, flips)
        matrix[:3, 3] += _origin(origin_mm, where)
    else:
        flip_matrix = np.eye(4)
        for axis, (n, f) in enumerate(zip(values.shape[::-1], flips)):
            if f:
                flip_matrix[axis, axis], flip_matrix[axis, 3] = -1.0, n - 1.0
        matrix = mesh_from_voxel_affine(size, _origin(origin_mm, where)) @ flip_matrix
    return VolumeValues(values, matrix, TIFF_RESCALE)


def _read_nifti(path: Path, where: str):
    import nibabel

    unreadable = (nibabel.filebasedimages.ImageFileError, nibabel.spatialimages.HeaderDataError, OSError, ValueError,
                  EOFError)
    try:
        with nibabel.openers.ImageOpener(str(path)) as f:  # the header as written: loading sets a zero pixdim to 1
            block = f.read(nibabel.Nifti2Header.sizeof_hdr)
        kinds = [kind for kind in (nibabel.Nifti1Header, nibabel.Nifti2Header) if kind.may_contain_header(block)]
        written = kinds[0](block[:kinds[0].sizeof_hdr], check=False) if kinds else None  # else nibabel says why
        pixdim = None if written is None else [float(x) for x in written["pixdim"][1:4]]
        if pixdim is not None and written["sform_code"] == 0 and 0 in pixdim:
            raise InputError(f"{where}: header field pixdim[1:4] (the voxel size, mm) is {pixdim} and there is no "
                             "sform: the file gives no voxel size (it is not 1 mm); fix pixdim or the sform")
        image = nibabel.load(str(path))
    except InputError:
        raise
    except unreadable as exc:
        raise InputError(f"{where}: cannot read the NIfTI file: {exc}") from None
    if not isinstance(image, nibabel.Nifti1Image):  # NIfTI-2 is one; CIFTI-2 (.dtseries.nii, ...) is not a volume
        raise InputError(f"{where}: a {type(image).__name__} file, not a NIfTI-1 or NIfTI-2 volume; give a 3-D CT "
                         "volume")
    shape = _three_d_shape(image.shape, where, "NIfTI image")
    _check_voxels(shape, where, image.get_data_dtype().itemsize)
    affine = np.asarray(image.affine, dtype=np.float64)
    if not np.all(np.isfinite(affine)) or abs(np.linalg.det(affine[:3, :3])) == 0:
        raise InputError(f"{where}: the NIfTI affine (sform / qform / pixdim) is singular or not finite: no spacing "
                         "or orientation; fix the header")
    try:  # scl_slope / scl_inter applied once, by nibabel
        values = image.get_fdata(dtype=np.float32, caching="unchanged").reshape(shape)
    except (*unreadable, TypeError) as exc:
        raise InputError(f"{where}: cannot read the NIfTI file's values: {exc}") from None
    return np.ascontiguousarray(values.transpose(2, 1, 0)), _LPS_FROM_RAS @ affine


def _read_nrrd(path: Path, voxel_size_mm, origin_mm, where: str):
    import nrrd

    try:
        _check_voxels(nrrd.read_header(str(path)).get("sizes", ()), where)
        values, header = nrrd.read(str(path), index_order="C")
    except InputError:
        raise
    except (nrrd.NRRDError, OSError, ValueError) as exc:
        raise InputError(f"{where}: cannot read the NRRD file: {exc}") from None
    values = np.asarray(values)
    if values.ndim != 3:
        raise InputError(f"{where}: a volume needs 3 dimensions, this NRRD file has {values.ndim} "
                         f"(sizes {plain(header.get('sizes', []))})")
    space = str(header.get("space", "")).lower()
    directions = header.get("space directions")
    if directions is not None:
        for key, given in (("voxel_size_mm", voxel_size_mm), ("origin_mm", origin_mm)):
            if given is not None:
                raise InputError(f"{where}: the NRRD file has space directions; remove {key}")
        directions = np.asarray(directions, dtype=np.float64)
        if directions.shape != (3, 3) or not np.all(np.isfinite(directions)):
            raise InputError(f"{where}: 'space directions' must give one 3-vector per axis, got {directions.tolist()}")
        matrix = np.eye(4)
        matrix[:3, :3] = directions.T  # row a of the header is axis a's direction
        origin = header.get("space origin")
        if origin is not None:
            origin = np.asarray(origin, dtype=np.float64).reshape(-1)
            if origin.shape != (3,) or not np.all(np.isfinite(origin)):
                raise InputError(f"{where}: 'space origin' must be three numbers, got {origin.tolist()}")
            matrix[:3, 3] = origin
    else:
        spacings = header.get("spacings")
        if spacings is not None and voxel_size_mm is not None:
            raise InputError(f"{where}: the NRRD file has spacings; remove voxel_size_mm")
        if spacings is not None:
            spacings = np.asarray(spacings, dtype=np.float64)
            if spacings.shape != (3,) or not np.all(np.isfinite(spacings)) or np.any(spacings <= 0):
                raise InputError(f"{where}: 'spacings' must be three positive numbers, got {spacings.tolist()}")
        else:
            spacings = _voxel_size(voxel_size_mm, where, "the NRRD file has neither space directions nor spacings")
        matrix = mesh_from_voxel_affine(spacings, _origin(origin_mm, where))
    matrix = _NRRD_SPACES.get(space, np.eye(4)) @ matrix
    return values, matrix


def _read_dicom_series(folder: Path, where: str):
    import pydicom
    from pydicom.errors import InvalidDicomError

    slices = []
    for file in sorted(p for p in folder.iterdir() if p.is_file()):
        try:
            ds = pydicom.dcmread(file)
        except (InvalidDicomError, OSError, ValueError, EOFError):
            continue  # not DICOM: folders often hold a DICOMDIR-less mix of files
        if "PixelData" in ds:
            slices.append((file, ds))
    if not slices:
        raise InputError(f"{where}: no DICOM image files in the folder")
    series = {str(ds.get("SeriesInstanceUID", "")) for _, ds in slices}
    if len(series) > 1:
        raise InputError(f"{where}: the folder mixes {len(series)} DICOM series ({', '.join(sorted(series))}); "
                         "give a folder holding one CT series")
    for file, ds in slices:
        if int(ds.get("NumberOfFrames", 1) or 1) > 1:
            raise InputError(f"{where}: {file.name} is a multi-frame (enhanced) image; export the CT as a classic "
                             "series of single-slice files")
        for keyword in ("ImagePositionPatient", "ImageOrientationPatient", "PixelSpacing"):
            if keyword not in ds:
                raise InputError(f"{where}: {file.name} has no {keyword}"
                                 + (": no spacing" if keyword == "PixelSpacing" else "")
                                 + "; a CT series needs ImagePositionPatient, ImageOrientationPatient and PixelSpacing")
    if len(slices) < 2:
        raise InputError(f"{where}: a volume needs 3 dimensions: the series has a single slice")
    file0, ds0 = slices[0]
    orientation = np.asarray(ds0.ImageOrientationPatient, dtype=np.float64)
    spacing = np.asarray(ds0.PixelSpacing, dtype=np.float64)
    shape = (int(ds0.Rows), int(ds0.Columns))
    row_dir, col_dir = orientation[:3], orientation[3:]
    if orientation.shape != (6,) or spacing.shape != (2,) or np.any(spacing <= 0):
        raise InputError(f"{where}: {file0.name} has a malformed ImageOrientationPatient or PixelSpacing")
    normal = np.cross(row_dir, col_dir)
    if abs(np.linalg.norm(row_dir) - 1) > 1e-3 or abs(np.linalg.norm(col_dir) - 1) > 1e-3 \
            or abs(np.linalg.norm(normal) - 1) > 1e-3:
        raise InputError(f"{where}: {file0.name}'s ImageOrientationPatient {orientation.tolist()} is singular "
                         "(row and column directions must be orthogonal unit vectors)")
    for file, ds in slices:
        if not np.allclose(np.asarray(ds.ImageOrientationPatient, dtype=np.float64), orientation, atol=1e-4):
            raise InputError(f"{where}: {file.name}'s ImageOrientationPatient differs from {file0.name}'s: "
                             "the series is not one volume")
        if (int(ds.Rows), int(ds.Columns)) != shape \
                or not np.allclose(np.asarray(ds.PixelSpacing, dtype=np.float64), spacing, rtol=1e-4):
            raise InputError(f"{where}: {file.name}'s size or PixelSpacing differs from {file0.name}'s")
    positions = np.array([np.asarray(ds.ImagePositionPatient, dtype=np.float64) for _, ds in slices])
    order = np.argsort(positions @ normal, kind="stable")
    slices = [slices[n] for n in order]
    positions = positions[order]
    along = positions @ normal
    gaps = np.diff(along)
    if np.any(gaps < 1e-3):
        n = int(np.argmax(gaps < 1e-3))
        raise InputError(f"{where}: {slices[n][0].name} and {slices[n + 1][0].name} lie at the same position: "
                         "duplicated slices (two series in one folder?)")
    if np.ptp(gaps) > max(1e-3, 0.01 * float(np.median(gaps))):
        raise InputError(f"{where}: uneven slice spacing ({gaps.min():.4g} to {gaps.max():.4g} mm along the normal): "
                         "resample the series to even spacing or remove the missing / extra slices")
    try:
        stack = np.stack([ds.pixel_array.astype(np.float64) * float(ds.get("RescaleSlope", 1) or 1)
                          + float(ds.get("RescaleIntercept", 0) or 0) for _, ds in slices])
    except (AttributeError, ValueError, RuntimeError, NotImplementedError) as exc:
        raise InputError(f"{where}: cannot decode the pixel data: {exc}") from None
    matrix = np.eye(4)
    matrix[:3, 0] = row_dir * spacing[1]  # i: along a row, the column spacing
    matrix[:3, 1] = col_dir * spacing[0]  # j: down a column, the row spacing
    matrix[:3, 2] = (positions[-1] - positions[0]) / (len(positions) - 1)
    matrix[:3, 3] = positions[0]
    return stack, matrix
