"""Autoscoper trials (``.cfg``) and tracking results (``.tra``), so a lab can move between Autoscoper and drrreg.

Trial files
    `read_autoscoper_trial` reads a trial configuration as Autoscoper's
    ``Trial::parse`` does (BrownBiomechanics/Autoscoper,
    libautoscoper/src/Trial.cpp): one ``Key value`` per line, the key up to
    the first space; blank lines and lines starting with ``#`` are skipped::

        Version 1.1
        mayaCam_csv calibration/cam01.txt      # one per camera, in order
        CameraRootDir radiographs/cam01         # one per camera: a folder of TIFF frames
        VolumeFile volumes/rad.tif              # one per volume (bone)
        VolumeFlip 0 0 0                        # per volume, by order; missing: 0 0 0
        VoxelSize 0.39625 0.39625 0.625         # per volume, by order; mm
        RenderResolution 512 512                # the last one counts; default 512 512
        OptimizationOffsets 0.1 0.1 0.1 0.1 0.1 0.1   # the last one counts; default 0.1 each

    ``TrackingFolder`` and ``FilterFolder`` are kept; other keys are logged
    and ignored, as Autoscoper prints "Unknown key".  Backslashes become
    slashes.  From ``Version 1.1`` relative paths are relative to the trial
    file; before (no ``Version``: 1.0) Autoscoper took them relative to its
    working directory, and drrreg takes them relative to the trial file too
    (logged).  Autoscoper requires at least one camera, as many
    ``CameraRootDir`` as ``mayaCam_csv``, at least one volume and one
    ``VoxelSize`` per volume: so does drrreg, and `autoscoper_scene` and
    `autoscoper_sequence` refuse a ``VolumeFile`` that is missing or not a
    TIFF stack (from its header).  A camera file is MayaCam 1, 2
    or VTKCam (`drrreg.io.cameras.read_autoscoper_camera`).  A camera's
    frames are the files of its folder whose suffix starts with ``tif``, not
    hidden, sorted by name (``Video::Video``).

    `autoscoper_scene` turns a trial into a drrreg scene dictionary: one view
    per camera (the fluoroscope and the image of one frame) and one bone per
    volume, ``{"name", "volume": {"path", "voxel_size_mm", "flip"}}`` (the
    ``"volume"`` object of `drrreg.io.volumes.volume_from_dict`, read in
    Autoscoper's volume frame).  `autoscoper_sequence` gives the whole trial
    as a `drrreg.io.sequence` document: each view's ``"frames"`` the list of
    its TIFF files, so drrreg's frame numbers are Autoscoper's frame indices.

Tracking results
    Autoscoper's ``save_tracking_results`` (autoscoper/src/ui/
    AutoscoperMainWindow.cpp) writes one line per frame; per volume (the
    current one, or all side by side) either 16 numbers, the 4x4 matrix of
    ``CoordFrame::from_xyzypr`` of the frame's pose, or 6 (x, y, z, yaw,
    pitch, roll).  Its export dialog's defaults, which `write_tra` writes:
    a matrix, row by row (``R00,R01,R02,tx,R10,...,0,0,0,1``; "Column"
    writes the transpose order), commas (or spaces), mm (or cm for the
    translation), 16 decimals; a frame without a key pose is 16 ``NaN``.
    `read_tra` reads these with either delimiter and order.

    What the matrix maps: Autoscoper renders a volume with the model-view
    ``camera.coord_frame().inverse() * from_xyzypr(pose)``
    (``Tracker::trackFrame``), so the matrix maps the volume's frame, the
    frame ``VolumeDescription`` places the voxels in (column 0 at x = 0, rows
    upward in y, pages toward -z; `drrreg.io.volumes` reads TIFF stacks in it
    by default), to the world frame of the calibration: it is
    ``world_from_volume``.  The manipulator's pivot (``volumeMatrix``, the
    volume's centre) is only the GUI's handle and is not in the file.  For a
    drrreg model whose frame is that volume frame (a volume read with
    ``frame="autoscoper"``, or a mesh made from it), ``world_from_mesh`` is
    the matrix; for another model frame pass ``volume_from_mesh``.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath

import numpy as np

from ..checks import plain
from ..errors import InputError
from ..pose import check_rigid
from .cameras import read_autoscoper_camera
from .files import read_text, write_text

__all__ = ["TRA_DELIMITERS", "AutoscoperTrial", "AutoscoperVolume", "autoscoper_frames", "autoscoper_scene",
           "autoscoper_sequence", "read_autoscoper_trial", "read_tra", "write_tra"]

logger = logging.getLogger(__name__)

#: Delimiters of Autoscoper's ``.tra`` files, by the export dialog's name.
TRA_DELIMITERS = {"comma": ",", "space": " "}
_PATH_KEYS = ("mayaCam_csv", "CameraRootDir", "VolumeFile")
_KEYS = _PATH_KEYS + ("VolumeFlip", "VoxelSize", "RenderResolution", "OptimizationOffsets", "Version",
                      "TrackingFolder", "FilterFolder")


@dataclass
class AutoscoperVolume:
    """One volume of a trial: the file, its voxel size (mm, x y z) and flips (x y z)."""

    path: Path
    voxel_size_mm: tuple[float, float, float]
    flip: tuple[bool, bool, bool] = (False, False, False)

    def to_dict(self) -> dict:
        """The scene file's ``"volume"`` object (`drrreg.io.volumes.volume_from_dict`)."""
        return {"path": str(self.path), "voxel_size_mm": list(self.voxel_size_mm), "flip": [int(f) for f in self.flip]}


@dataclass
class AutoscoperTrial:
    """An Autoscoper trial configuration, paths absolute.

    Attributes
    ----------
    path : Path
        The ``.cfg`` file.
    version : (int, int)
    cameras : list[Path]
        ``mayaCam_csv`` files, one per camera.
    camera_root_dirs : list[Path]
        ``CameraRootDir`` folders of TIFF frames, one per camera.
    volumes : list[AutoscoperVolume]
    render_resolution_px : (int, int)
        Autoscoper's DRR size (width, height).
    optimization_offsets : tuple of 6 floats
        Initial simplex steps (x, y, z mm; yaw, pitch, roll deg).
    tracking_folder, filter_folder : str
    """

    path: Path
    version: tuple[int, int]
    cameras: list[Path]
    camera_root_dirs: list[Path]
    volumes: list[AutoscoperVolume]
    render_resolution_px: tuple[int, int] = (512, 512)
    optimization_offsets: tuple = (0.1,) * 6
    tracking_folder: str = "Tracking"
    filter_folder: str = "xParameters"
    unknown_keys: list[str] = field(default_factory=list)


def _unix_path(value: str) -> str:
    """Trial::convertToUnixSlashes: backslashes to slashes, no doubled slashes, no trailing slash."""
    value = value.replace("\\", "/")
    while "//" in value:
        value = value.replace("//", "/")
    if len(value) > 1 and value.endswith("/") and not (len(value) == 3 and value[1] == ":"):
        value = value[:-1]
    return value


def _floats(value: str, n: int, where: str, positive: bool = False) -> tuple:
    try:
        numbers = tuple(float(x) for x in value.split())
    except ValueError:
        raise InputError(f"{where}: expected {n} numbers separated by spaces, got {plain(value)}") from None
    if len(numbers) != n or not all(math.isfinite(x) for x in numbers) or (positive and min(numbers) <= 0):
        raise InputError(f"{where}: expected {n} {'positive ' if positive else ''}numbers separated by spaces, "
                         f"got {plain(value)}")
    return numbers


def read_autoscoper_trial(path) -> AutoscoperTrial:
    """Read an Autoscoper trial configuration (``.cfg``); see the module docstring.

    Raises
    ------
    FileNotFoundError
        If the file does not exist.
    InputError
        For a malformed value or an incomplete trial; the message names the
        file, the line and the key.
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"no such file: {str(p)!r}")
    lists: dict[str, list] = {k: [] for k in _KEYS}
    version = None
    for lineno, line in enumerate(read_text(p, "Autoscoper trial file").splitlines(), start=1):
        if not line.strip() or line.startswith("#"):
            continue
        key, _, value = line.partition(" ")
        value = value.strip()
        where = f"{p}: line {lineno}: {key}"
        if key not in _KEYS:
            logger.warning("%s: unknown key %r (Autoscoper ignores it too)", where, key)
            lists.setdefault("unknown", []).append(key)
            continue
        if key == "Version":
            parts = (value.split(".") + ["0"])[:2]
            try:
                version = (int(parts[0]), int(parts[1]))
            except ValueError:
                raise InputError(f"{where}: expected a version such as 1.1, got {plain(value)}") from None
        elif key in _PATH_KEYS:
            if not value:
                raise InputError(f"{where}: a path is missing")
            lists[key].append(_unix_path(value))
        elif key == "VolumeFlip":
            lists[key].append(tuple(bool(f) for f in _floats(value, 3, where)))
        elif key == "VoxelSize":
            lists[key].append(_floats(value, 3, where, positive=True))
        elif key == "RenderResolution":
            w, h = _floats(value, 2, where, positive=True)
            if w != int(w) or h != int(h):
                raise InputError(f"{where}: expected two whole numbers of pixels, got {plain(value)}")
            lists[key].append((int(w), int(h)))
        elif key == "OptimizationOffsets":
            lists[key].append(_floats(value, 6, where))
        else:
            lists[key].append(value)
    if version is None:
        version = (1, 0)
        logger.info("%s: no Version key: version 1.0 (Autoscoper takes its relative paths from its working "
                    "directory; drrreg from the trial file's folder)", p)
    cams, dirs, vols, sizes = (lists[k] for k in ("mayaCam_csv", "CameraRootDir", "VolumeFile", "VoxelSize"))
    if not cams:
        raise InputError(f"{p}: a trial needs at least one mayaCam_csv line (a camera file)")
    if len(cams) != len(dirs):
        raise InputError(f"{p}: {len(cams)} mayaCam_csv but {len(dirs)} CameraRootDir lines: give one folder of "
                         "frames per camera, in the same order")
    if not vols:
        raise InputError(f"{p}: a trial needs at least one VolumeFile line")
    if len(vols) != len(sizes):
        raise InputError(f"{p}: {len(vols)} VolumeFile but {len(sizes)} VoxelSize lines: give each volume its voxel "
                         "size (x y z, mm), in the same order")
    flips = lists["VolumeFlip"]

    def absolute(value: str) -> Path:
        q = Path(PurePosixPath(value))
        return q if q.is_absolute() else p.parent / q

    return AutoscoperTrial(
        path=p, version=version, cameras=[absolute(c) for c in cams], camera_root_dirs=[absolute(d) for d in dirs],
        volumes=[AutoscoperVolume(absolute(v), sizes[i], flips[i] if i < len(flips) else (False, False, False))
                 for i, v in enumerate(vols)],
        render_resolution_px=lists["RenderResolution"][-1] if lists["RenderResolution"] else (512, 512),
        optimization_offsets=lists["OptimizationOffsets"][-1] if lists["OptimizationOffsets"] else (0.1,) * 6,
        tracking_folder=lists["TrackingFolder"][-1] if lists["TrackingFolder"] else "Tracking",
        filter_folder=lists["FilterFolder"][-1] if lists["FilterFolder"] else "xParameters",
        unknown_keys=lists.get("unknown", []))


def autoscoper_frames(folder) -> list[Path]:
    """A camera's frames as Autoscoper's ``Video`` lists them: not hidden, suffix starting "tif", sorted by name."""
    d = Path(folder)
    if not d.is_dir():
        raise InputError(f"{d}: CameraRootDir is not a folder")
    frames = sorted((f for f in d.iterdir() if not f.name.startswith(".") and "." in f.name
                     and f.name.rsplit(".", 1)[1].startswith("tif")), key=lambda f: f.name.encode())
    if not frames:
        raise InputError(f"{d}: no TIFF frames (*.tif) in the CameraRootDir folder")
    return frames


def autoscoper_scene(trial, frame: int = 0, pixel_spacing_mm: float | None = None,
                     length_unit_mm: float = 1.0) -> dict:
    """A drrreg scene dictionary of an Autoscoper trial at one frame.

    Parameters
    ----------
    trial : AutoscoperTrial or path
    frame : int
        Index of the frame (0-based, in `autoscoper_frames` order).
    pixel_spacing_mm : float, optional
        Nominal detector pixel spacing: sets SID in mm.  Without it the
        fluoroscopes' ``source_to_image_mm`` is SID in pixels (spacing 1), and
        the scene's ``"notes"`` say so.
    length_unit_mm : float
        mm per length unit of the camera files (10 for cm).

    Returns
    -------
    dict
        ``{"views": [{"name", "image", "fluoroscope"}], "bones": [{"name",
        "volume"}], "autoscoper": {...}, "notes": [...]}``; paths absolute.
    """
    trial, views, bones = _views_and_bones(trial, pixel_spacing_mm, length_unit_mm)
    for view in views:
        frames = view.pop("frames")
        if not 0 <= frame < len(frames):
            raise InputError(f"{trial.path}: frame {frame} out of range: {Path(frames[0]).parent} has "
                             f"{len(frames)} frames")
        view["image"] = frames[frame]
    notes = [] if pixel_spacing_mm is not None else [_PIXELS_NOTE]
    return {"views": views, "bones": bones, "notes": notes,
            "autoscoper": {"trial": str(trial.path), "frame": frame,
                           "render_resolution_px": list(trial.render_resolution_px),
                           "optimization_offsets": list(trial.optimization_offsets)}}


def autoscoper_sequence(trial, pixel_spacing_mm: float | None = None, length_unit_mm: float = 1.0) -> dict:
    """A `drrreg.io.sequence` document of a whole Autoscoper trial.

    ``{"bones": [{"name", "volume"}], "views": [{"name", "fluoroscope",
    "frames": [paths]}], "frame_type": "image"}``: frame ``i`` of every view
    is Autoscoper's frame ``i``.  Parameters as `autoscoper_scene`; without
    `pixel_spacing_mm`, SID is in pixels (a warning is logged).
    """
    trial, views, bones = _views_and_bones(trial, pixel_spacing_mm, length_unit_mm)
    if pixel_spacing_mm is None:
        logger.warning("%s: %s", trial.path, _PIXELS_NOTE)
    return {"bones": bones, "views": views, "frame_type": "image"}


_PIXELS_NOTE = "no pixel spacing was given: each fluoroscope's source_to_image_mm is SID in pixels (pixel_spacing_mm 1)"


def _views_and_bones(trial, pixel_spacing_mm, length_unit_mm):
    if not isinstance(trial, AutoscoperTrial):
        trial = read_autoscoper_trial(trial)
    views = []
    for camera, folder in zip(trial.cameras, trial.camera_root_dirs):
        fluoro = read_autoscoper_camera(camera, 1.0 if pixel_spacing_mm is None else pixel_spacing_mm,
                                        length_unit_mm)
        views.append({"name": camera.stem, "fluoroscope": fluoro.to_dict(),
                      "frames": [str(f) for f in autoscoper_frames(folder)]})
    if len({v["name"] for v in views}) != len(views):
        for i, v in enumerate(views):
            v["name"] = f"{v['name']}_{i}"
    for i, volume in enumerate(trial.volumes):
        _check_volume_file(volume.path, f"{trial.path}: VolumeFile {i + 1} of {len(trial.volumes)} ({volume.path})")
    bones = [{"name": v.path.name.split(".")[0], "volume": v.to_dict()} for v in trial.volumes]
    return trial, views, bones


def _check_volume_file(path: Path, where: str) -> None:
    """Refuse a volume that is missing or not a TIFF stack (Autoscoper's volumes), from its header alone."""
    import tifffile

    if not path.is_file():
        raise InputError(f"{where}: {'not a file' if path.exists() else 'no such file'}; fix the path (relative "
                         "to the trial file's folder) or put the volume there")
    try:
        with tifffile.TiffFile(path) as tif:
            pages = len(tif.pages)
    except (tifffile.TiffFileError, OSError, ValueError) as exc:
        raise InputError(f"{where}: cannot be read as a TIFF stack ({exc}); give the volume Autoscoper reads, "
                         "a TIFF of one slice per page") from None
    if pages < 2:
        raise InputError(f"{where}: a TIFF of {pages} page(s); a volume is a stack of one slice per page")


def write_tra(path, world_from_mesh, volume_from_mesh=None, delimiter: str = ",", rows: bool = True,
              length_unit_mm: float = 1.0) -> Path:
    """Write poses as an Autoscoper ``.tra`` file (one line per frame, the 4x4 matrix; None or NaN: a NaN line).

    Parameters
    ----------
    path : path
    world_from_mesh : sequence of (4, 4) arrays or None
        One pose per frame; None (or any NaN) for a frame without one.
    volume_from_mesh : (4, 4) array, optional
        Map from the model's frame to Autoscoper's volume frame (see the
        module docstring); identity by default.
    delimiter : {",", " "}
    rows : bool
        Row by row (Autoscoper's default) or column by column.
    length_unit_mm : float
        10 writes the translation in cm (Autoscoper's "cm" option).

    Examples
    --------
    >>> import tempfile, os
    >>> out = write_tra(os.path.join(tempfile.mkdtemp(), "p.tra"), [np.eye(4), None])
    >>> out.read_text().splitlines()[1].count("NaN")
    16
    """
    if delimiter not in TRA_DELIMITERS.values():
        raise InputError(f"delimiter must be ',' or ' ' (Autoscoper's choices), got {delimiter!r}")
    mesh_from_volume = None if volume_from_mesh is None else np.linalg.inv(
        check_rigid(volume_from_mesh, "volume_from_mesh"))
    lines = []
    for i, pose in enumerate(world_from_mesh):
        m = None if pose is None else np.asarray(pose, dtype=float)
        if m is None or np.isnan(m).any():
            lines.append(delimiter.join(["NaN"] * 16))
            continue
        try:
            m = check_rigid(m, f"pose {i} (world_from_mesh)")
        except ValueError as exc:
            raise InputError(str(exc)) from None
        if mesh_from_volume is not None:
            m = m @ mesh_from_volume
        m = m.copy()
        m[:3, 3] /= length_unit_mm
        values = m.ravel() if rows else m.T.ravel()
        lines.append(delimiter.join(f"{v:.16f}" for v in values))
    return write_text(path, "".join(line + "\n" for line in lines))


def read_tra(path, volume_from_mesh=None, rows: bool = True, length_unit_mm: float = 1.0,
             volumes: int = 1) -> list:
    """Read an Autoscoper ``.tra`` file of 4x4 matrices: per frame a ``world_from_mesh`` (4, 4) array, or None.

    Commas or spaces; one or several volumes per line (`volumes`: then each
    frame is a list of one pose per volume).  A frame of NaN is None.
    `volume_from_mesh`, `rows` and `length_unit_mm` as in `write_tra`.
    Rotations are checked (a file written row by row and read as columns is
    refused: its last row is not ``0 0 0 1``).
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"no such file: {str(p)!r}")
    if volumes < 1:
        raise InputError(f"volumes must be at least 1, got {volumes!r}")
    volume_to_mesh = None if volume_from_mesh is None else check_rigid(volume_from_mesh, "volume_from_mesh")
    frames = []
    for lineno, line in enumerate(read_text(p, ".tra file").splitlines(), start=1):
        if not line.strip():
            continue
        cells = [c for c in line.replace(",", " ").split()]
        if len(cells) != 16 * volumes:
            raise InputError(f"{p}: line {lineno}: expected {16 * volumes} numbers (a 4x4 matrix per volume, "
                             f"{volumes} volume(s)), got {len(cells)}; xyzypr .tra files are not read")
        try:
            values = np.array([float(c) for c in cells])
        except ValueError:
            raise InputError(f"{p}: line {lineno}: not numbers: {line.strip()[:80]!r}") from None
        poses = []
        for v in range(volumes):
            block = values[16 * v:16 * (v + 1)]
            if np.isnan(block).any():
                poses.append(None)
                continue
            m = block.reshape(4, 4) if rows else block.reshape(4, 4).T
            m = m.copy()
            m[:3, 3] *= length_unit_mm
            try:
                m = check_rigid(m, f"{p}: line {lineno}: volume {v} matrix")
            except ValueError as exc:
                raise InputError(f"{exc} (written column by column? read it by columns: rows=False, or "
                                 "import-autoscoper --tra-order columns)") from None
            poses.append(m if volume_to_mesh is None else m @ volume_to_mesh)
        frames.append(poses[0] if volumes == 1 else poses)
    return frames
