"""Scene files: the bones, the fluoroscope views with their images, the initial poses.

A scene is a JSON file (YAML too, when PyYAML is installed)::

    {
      "mesh": "humerus.stl",                 # STL, PLY, OBJ or VTP; relative to this file
      "mesh_scale": 1.0,                     # or "m" / "cm" / "mm": units of the mesh file
      "repair_mesh": false,                  # fix holes/winding of a non-watertight mesh
      "views": [
        {"name": "A",
         "image": "a.png",                   # grey-level image, or "mask": ..., or "contour": "a.csv"
         "roi": "a_roi.png",                 # optional region of interest: a mask, or
                                             #   {"margin_px": 20} / {"margin_mm": 5, "follow": true}:
                                             #   the bone's projection at the initial pose, dilated
                                             #   ("follow": re-made at the estimate of each stage)
         "preparation": {"log": true},       # optional, image targets: see drrreg.preparation
         "exclude": "a_collimator.png",      # optional mask of pixels no model explains, or, of an
                                             #   image, {"below": 8, "margin_px": 24}: its pixels darker
                                             #   than 8 and 24 px around them (a collimator's border;
                                             #   drrreg.preparation.DarkExclusion)
         "fluoroscope": {"projection": "perspective", "source_to_image_mm": 1000.0,
                         "pixel_spacing_mm": [0.3, 0.3], "image_size_px": [512, 512],
                         "principal_point_px": [255.5, 255.5], "world_from_source": 4x4}}
                                             # world_from_source is required: `drrreg rig` writes
                                             #   the views of a single-plane, biplane or N-view rig
      ],
      "initial_pose": {"world_from_mesh": 4x4}
         # or {"rotation_deg": [a, b, g], "translation_mm": [x, y, z], "convention": "thesis",
         #     "pivot": "centroid" | "origin" | [x, y, z]}: drrreg.pose.world_from_mesh, rotating
         #     about the pivot (mesh frame, mm; default: search.pivot, itself the centroid by default)
      "search": {...}, "objective": {...}, "optimizer": {...}    # used by registration: the
         # fields of drrreg.registration.RegistrationSettings, e.g. "optimizer": {"restarts": 2,
         # "restart_threshold": "agree"} searches again until two searches agree on the pose;
         # "search": {"axial_starts": 12, "axial_range_mm": 20} also scans turns about the bone's
         # long axis and slides along it (a start set by eye); "optimizer": {"finest_size_px": 880}
         # finishes the fit at that image size
      "truth": {"world_from_mesh": 4x4}        # optional, ignored (a synthetic case's true pose)
      "notes": [...], "autoscoper": {...}      # optional, ignored (what `drrreg import-autoscoper` records)
    }

Unknown keys are refused at every level, naming the closest known key
(`drrreg.checks.check_keys`): a misspelt key would otherwise leave its
default in silence.

Several bones, or a CT volume as a bone, replace ``mesh`` and
``initial_pose`` by a ``bones`` list::

      "bones": [
        {"name": "radius", "volume": {"path": "rad.tif", "voxel_size_mm": [0.39625, 0.39625, 0.625]},
         "initial_pose": {...}},
        {"name": "ulna", "mesh": "ulna.stl", "shell": {"thickness_mm": 1.5},
         "initial_pose": {...}, "register": false}          # drawn in the DRR, kept fixed
      ],
      "passes": 1                             # rounds of registering the bones one after another

Each bone has a ``mesh`` and / or a ``volume`` (`drrreg.io.volumes.volume_from_dict`;
a volume's mesh is made by marching cubes when an outline objective needs
one), an optional cortical ``shell`` (`drrreg.model.CorticalShell`; ``true``
for its defaults) for a mesh-only bone's DRR, its ``initial_pose``, and
``register`` (default true).  Bones are registered in the listed order, each
with the others drawn at their latest poses; ``passes`` repeats the round.

The "search", "objective" and "optimizer" sections set
`drrreg.registration.RegistrationSettings` (`SETTINGS_KEYS` maps their keys
to its fields; `registration_options` reads them).

The fluoroscope forms are those of `drrreg.fluoroscope.fluoroscope_from_dict`,
plus ``{"dicom": "a.dcm"}``: the geometry of a DICOM image's tags
(`drrreg.io.dicom.read_dicom_geometry`: the header alone), and a camera file
(`drrreg.io.cameras`; the path relative to the scene file)::

    {"camera_file": "calibration/cam01.txt", "format": "mayacam", "pixel_spacing_mm": 0.2}

with ``format`` (`CAMERA_FORMATS`) one of "drrreg" (the JSON ``drrreg
calibrate`` writes), "mayacam" (Autoscoper MayaCam 1 or 2), "vtkcam" or
"xmalab" (DLT coefficients; with ``image_size_px`` [w, h], ``camera``: the
file's column, from 0, where it has several, and ``origin`` as ``drrreg
calibrate --origin``).  The options are those of ``drrreg calibrate``:
``pixel_spacing_mm`` (along u) gives SID in mm (without it SID is in pixels;
the projection is the same) and ``length_unit`` ("mm", "cm" or "m") is that
of the file's world.
Every error is a `SceneError` naming the file and the key to fix.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..checks import all_finite, check_keys, image_size_px, plain
from ..errors import InputError
from ..fluoroscope import MIN_BEAM_ANGLE_DEG, close_views, fluoroscope_from_dict
from ..mesh import load_mesh
from ..model import BoneModel, CorticalShell
from ..pose import check_rigid, world_from_mesh
from ..preparation import DarkExclusion, Preparation
from ..targets import RoiSpec
from .cameras import DLT_ORIGINS, LENGTH_UNITS_MM, read_mayacam, read_vtkcam, read_xmalab_dlt
from .dicom import read_dicom_geometry
from .files import read_text
from .volumes import volume_from_dict

__all__ = ["SceneError", "View", "Scene", "SceneBone", "load_scene", "parse_bone", "scene_dict", "resolve_path", "parse_views",
           "parse_initial_pose", "registration_options", "search_half_width", "SETTINGS_KEYS", "input_record",
           "changed_inputs", "warn_close_views"]

TARGET_KEYS = ("image", "mask", "contour")

logger = logging.getLogger(__name__)


class SceneError(InputError):
    """An unreadable or inconsistent scene file; the message names file and key."""


@dataclass
class View:
    """One fluoroscope view of a scene and the paths of its target data (absolute)."""

    name: str
    fluoroscope: object
    image: Path | None = None
    mask: Path | None = None
    contour: Path | None = None
    roi: Path | RoiSpec | None = None
    exclude: Path | DarkExclusion | None = None
    preparation: Preparation | None = None


@dataclass
class SceneBone:
    """One bone of a scene: its model, initial pose and pivot, and whether it is registered."""

    name: str
    model: BoneModel
    initial_world_from_mesh: np.ndarray
    pivot_mm: np.ndarray
    register: bool = True
    mesh_path: Path | None = None


@dataclass
class Scene:
    """A parsed scene file.

    Attributes
    ----------
    path : Path or None
        The scene file (None for a scene built in Python).
    bones : list[SceneBone]
        In the order they are registered.
    views : dict[str, View]
    settings : dict
        The remaining sections ("search", "objective", "optimizer", ...) as written.
    passes : int
        Rounds of registering the bones one after another.

    The first bone to register (`primary`) also gives `mesh`, `mesh_path`,
    `initial_world_from_mesh` and `pivot_mm`, the scene's bone when it has one.
    """

    path: Path | None
    bones: list
    views: dict[str, View]
    settings: dict = field(default_factory=dict)
    passes: int = 1

    @property
    def primary(self) -> SceneBone:
        return next(b for b in self.bones if b.register)

    @property
    def mesh(self):
        return self.primary.model.mesh

    @property
    def mesh_path(self) -> Path | None:
        return self.primary.mesh_path

    @property
    def initial_world_from_mesh(self) -> np.ndarray:
        return self.primary.initial_world_from_mesh

    @property
    def pivot_mm(self) -> np.ndarray:
        return self.primary.pivot_mm

    @property
    def fluoroscopes(self) -> dict:
        return {name: view.fluoroscope for name, view in self.views.items()}

    @property
    def registration_options(self) -> dict:
        """`drrreg.registration.RegistrationSettings` keyword arguments of the settings (see `registration_options`)."""
        return registration_options(self.settings, str(self.path))


def _read_document(path: Path) -> dict:
    if not path.is_file():
        raise SceneError(f"{path}: scene file not found")
    text = read_text(path, "scene file")
    try:
        if path.suffix.lower() in (".yaml", ".yml"):
            doc = _read_yaml(path, text)
        else:
            doc = json.loads(text)
    except RecursionError:
        raise SceneError(f"{path}: nested too deeply to read; is it a scene file?") from None
    except (json.JSONDecodeError, ValueError) as exc:
        if isinstance(exc, SceneError):
            raise
        raise SceneError(f"{path}: not valid {'YAML' if path.suffix.lower() in ('.yaml', '.yml') else 'JSON'}: {exc}") from None
    if not isinstance(doc, dict):
        raise SceneError(f"{path}: the scene must be an object with keys 'mesh', 'views', 'initial_pose'")
    return doc


def _read_yaml(path: Path, text: str):
    """A YAML scene's document: safe types only, no aliases, errors named by line."""
    try:
        import yaml
    except ImportError:
        raise SceneError(f"{path}: YAML scene files need PyYAML (pip install pyyaml), or use JSON") from None

    class Loader(yaml.SafeLoader):
        def compose_node(self, parent, index):
            # an alias repeats a node: nested ones multiply (1.9 KB grow to GBs), and a scene needs none
            if self.check_event(yaml.AliasEvent):
                event = self.peek_event()
                raise SceneError(f"{path}, line {event.start_mark.line + 1}: a YAML alias (*{event.anchor}): scene "
                                 "files are read without aliases; write the value out where it is used (or use JSON)")
            return super().compose_node(parent, index)

    try:
        return yaml.load(text, Loader=Loader)
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark or exc.context_mark
        hint = ("; scene files hold plain values (numbers, strings, lists, mappings): remove the tag"
                if isinstance(exc, yaml.constructor.ConstructorError) else
                "; indent with spaces, not tabs" if "\\t" in str(exc.problem) else "")
        at = f", line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        raise SceneError(f"{path}{at}: not valid YAML: {exc.problem or exc.context}{hint}") from None
    except yaml.YAMLError as exc:
        raise SceneError(f"{path}: not valid YAML: {exc}") from None


def _content_digest(path: Path) -> str:
    """SHA-256 of a file's bytes, or of every file in a folder (a DICOM series) with its relative name."""
    digest = hashlib.sha256()
    for file in sorted(p for p in path.rglob("*") if p.is_file()) if path.is_dir() else [path]:
        digest.update(file.relative_to(path).as_posix().encode() if path.is_dir() else b"")
        with open(file, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                digest.update(block)
    return digest.hexdigest()


#: Keys whose strings name no input `input_record` hashes: names (a view's may be a frame folder's) and frame
#: patterns (a resumed sequence may have gained frames).
_UNHASHED_KEYS = {"name", "frames"}
#: Top-level keys that registration and tracking ignore (`SCENE_KEYS`): left out of `input_record`.
_IGNORED_KEYS = {"truth", "notes"}


def input_record(path) -> dict:
    """What a scene or sequence file resolves to, so that a resumed run can tell it produced the kept results.

    Returns ``{"document": sha256 of the parsed document (its settings, seed,
    start, geometry; not its layout), "files": {path as written: sha256 of the
    content}}`` for every string of the document that names an existing file
    or folder relative to the file's folder (meshes, volumes, targets, ROIs,
    camera files), frame patterns left out; the ignored "truth" and "notes"
    are left out of both.
    """
    path = Path(path).expanduser().resolve()
    doc = {k: v for k, v in _read_document(path).items() if k not in _IGNORED_KEYS}
    files = {}

    def walk(value) -> None:
        if isinstance(value, dict):
            for key, item in value.items():
                if key not in _UNHASHED_KEYS:
                    walk(item)
        elif isinstance(value, list):
            for item in value:
                walk(item)
        elif isinstance(value, str) and value and value not in files:
            named = (path.parent / Path(value).expanduser()).resolve()
            if named.exists() and not path.is_relative_to(named):  # "." would hash the whole case folder
                files[value] = _content_digest(named)

    walk(doc)
    text = json.dumps(doc, sort_keys=True, allow_nan=True)
    return {"document": hashlib.sha256(text.encode()).hexdigest(), "files": files}


def changed_inputs(old: dict, new: dict) -> list[str]:
    """What differs between two `input_record` results, in words (empty if nothing)."""
    changed = ["the document's content (its settings, seed, start pose or geometry)"] if (
        old.get("document") != new["document"]) else []
    before = old.get("files", {})
    for name in sorted(set(before) | set(new["files"])):
        if before.get(name) != new["files"].get(name):
            how = "new" if name not in before else "gone" if name not in new["files"] else "edited"
            changed.append(f"{name} ({how})")
    return changed


def resolve_path(base: Path, value, where: str, must_exist: bool = True) -> Path:
    """A scene file's path `value`, relative to `base`; `where` names the key in errors."""
    if not isinstance(value, str) or not value:
        raise SceneError(f"{where}: must be a file path (string)")
    p = Path(value).expanduser()
    p = p if p.is_absolute() else base / p
    if must_exist and not p.is_file():
        raise SceneError(f"{where}: file not found: {p}")
    return p


def _pivot(spec, model: BoneModel, where: str) -> np.ndarray:
    if spec is None or spec == "centroid":
        return model.centroid_mm
    if spec == "origin":
        return np.zeros(3)
    try:
        arr = np.asarray(spec, dtype=float) if isinstance(spec, (list, tuple)) else None
    except (TypeError, ValueError, OverflowError):
        arr = None
    if arr is None or arr.shape != (3,) or not np.all(np.isfinite(arr)):
        raise SceneError(f"{where}: pivot must be 'centroid', 'origin' or three numbers (mm, mesh frame)")
    return arr


#: Keys of an ``initial_pose`` given as 6-DOF parameters (the other form is ``world_from_mesh`` alone).
POSE_PARAMETER_KEYS = ("rotation_deg", "translation_mm", "convention", "pivot")


def parse_initial_pose(spec, pivot, where: str, model: BoneModel) -> np.ndarray:
    """``world_from_mesh`` of an ``initial_pose`` object (a 4x4, or 6-DOF about a pivot).

    Parameters
    ----------
    spec : dict
        ``{"world_from_mesh": 4x4}`` or ``{"rotation_deg", "translation_mm",
        "convention", "pivot"}`` (`drrreg.pose.world_from_mesh`).
    pivot : (3,) array_like
        Mesh-frame point (mm) the rotation is about where `spec` names no ``"pivot"``.
    where : str
        The file and key, for errors.
    model : BoneModel
        The bone, whose centroid ``"pivot": "centroid"`` names.
    """
    check_keys(spec, {"world_from_mesh", *POSE_PARAMETER_KEYS}, where, SceneError)
    parameters = [k for k in POSE_PARAMETER_KEYS if k in spec]
    if "world_from_mesh" in spec and parameters:
        raise SceneError(f"{where}: give 'world_from_mesh' (4x4) or 6-DOF parameters {parameters}, not both: "
                         "one would be ignored")
    if "pivot" in spec:
        pivot = _pivot(spec["pivot"], model, f"{where}.pivot")
    try:
        if "world_from_mesh" in spec:
            return check_rigid(spec["world_from_mesh"], "world_from_mesh")
        if "rotation_deg" in spec or "translation_mm" in spec:
            return world_from_mesh(spec.get("rotation_deg", [0, 0, 0]), spec.get("translation_mm", [0, 0, 0]),
                                   spec.get("convention", "thesis"), pivot)
    except (TypeError, ValueError, OverflowError) as exc:
        raise SceneError(f"{where}: {exc}") from None
    raise SceneError(f"{where}: give 'world_from_mesh' (4x4) or 'rotation_deg' and 'translation_mm'")


#: Formats of a fluoroscope's ``camera_file`` -> the keys each takes besides ``camera_file`` and ``format``
#: (those of ``drrreg calibrate``'s options).  "drrreg" is the JSON ``drrreg calibrate`` writes.
CAMERA_FORMATS = {"drrreg": (), "mayacam": ("pixel_spacing_mm", "length_unit"),
                  "vtkcam": ("pixel_spacing_mm", "length_unit"),
                  "xmalab": ("image_size_px", "camera", "pixel_spacing_mm", "length_unit", "origin")}


def _camera_file(spec: dict, base: Path, where: str):
    """The fluoroscope of ``{"camera_file": path, "format": ..., ...}`` (see `CAMERA_FORMATS`)."""
    path = resolve_path(base, spec["camera_file"], f"{where}.camera_file")
    fmt = spec.get("format")
    if not isinstance(fmt, str) or fmt not in CAMERA_FORMATS:
        raise SceneError(f"{where}.format: give the camera file's format, one of {', '.join(CAMERA_FORMATS)}, "
                         f"got {fmt!r}")
    check_keys(spec, {"camera_file", "format", *CAMERA_FORMATS[fmt]}, where, SceneError)
    # without a pixel spacing SID is in pixels (as drrreg calibrate without --pixel-spacing): the same projection
    spacing = spec.get("pixel_spacing_mm", 1.0)
    if isinstance(spacing, bool) or not isinstance(spacing, (int, float)) or not all_finite(spacing) or spacing <= 0:
        raise SceneError(f"{where}.pixel_spacing_mm: the detector's pixel spacing along u must be a positive number "
                         f"of mm, got {plain(spacing)}")
    unit = spec.get("length_unit", "mm")
    if not isinstance(unit, str) or unit not in LENGTH_UNITS_MM:
        raise SceneError(f"{where}.length_unit: the camera file's length unit must be one of "
                         f"{', '.join(LENGTH_UNITS_MM)}, got {unit!r}")
    try:
        if fmt == "drrreg":
            doc = json.loads(read_text(path, "camera file"))
            if not isinstance(doc, dict) or "fluoroscope" not in doc:
                raise SceneError(f"{path}: not a file of drrreg calibrate (an object with a 'fluoroscope')")
            return fluoroscope_from_dict(doc["fluoroscope"], f"{path}: fluoroscope")
        if fmt != "xmalab":
            return (read_mayacam if fmt == "mayacam" else read_vtkcam)(path, spacing, LENGTH_UNITS_MM[unit])
        if "image_size_px" not in spec:
            raise SceneError(f"{where}: XMALab DLT coefficients need 'image_size_px' [width, height]")
        size = image_size_px(spec["image_size_px"], f"{where}.image_size_px")
        origin = spec.get("origin", DLT_ORIGINS[0])
        if origin not in DLT_ORIGINS:
            raise SceneError(f"{where}.origin: the DLT's image origin must be one of {', '.join(DLT_ORIGINS)}, "
                             f"got {origin!r}")
        cameras = read_xmalab_dlt(path, size, spacing, origin, LENGTH_UNITS_MM[unit])
    except (json.JSONDecodeError, RecursionError) as exc:
        raise SceneError(f"{where}.camera_file: {path}: not valid JSON: {exc}") from None
    except (OSError, ValueError) as exc:
        msg = str(exc)
        raise SceneError(msg if msg.startswith(where) else f"{where}.camera_file: {msg}") from None
    camera = spec.get("camera", 0 if len(cameras) == 1 else None)
    if isinstance(camera, bool) or not isinstance(camera, int) or not 0 <= camera < len(cameras):
        raise SceneError(f"{where}.camera: {path} has {len(cameras)} cameras (columns): give the view's, 0 to "
                         f"{len(cameras) - 1}" + (f", got {camera!r}" if "camera" in spec else ""))
    return cameras[camera]


def _fluoroscope(spec, base: Path, where: str):
    if isinstance(spec, dict) and "camera_file" in spec:
        return _camera_file(spec, base, where)
    if isinstance(spec, dict) and "dicom" in spec:
        check_keys(spec, {"dicom"}, where, SceneError)
        path = resolve_path(base, spec["dicom"], f"{where}.dicom")
        dicom = read_dicom_geometry(path)
        if dicom.fluoroscope is None:
            raise SceneError(f"{where}.dicom: {path} lacks the geometry tags {', '.join(dicom.missing)}; "
                             "give the fluoroscope explicitly or calibrate it")
        return dicom.fluoroscope
    return fluoroscope_from_dict(spec, "fluoroscope")


def parse_views(specs, base: Path, where: str, extra_keys=()) -> dict[str, View]:
    """The ``views`` list of a scene (or sequence) file: fluoroscopes and target paths.

    `extra_keys` are further keys the caller reads itself (a sequence's ``frames``).
    """
    if not isinstance(specs, list) or not specs:
        raise SceneError(f"{where}: 'views' must be a non-empty list of views")
    views = {}
    for i, spec in enumerate(specs):
        at = f"{where}: views[{i}]"
        if not isinstance(spec, dict):
            raise SceneError(f"{at}: must be an object")
        name = spec.get("name", chr(ord("A") + i) if i < 26 else f"view{i}")
        if not isinstance(name, str) or not name:
            raise SceneError(f"{at}.name: must be a non-empty string, got {name!r}")
        if name in views:
            raise SceneError(f"{at}: duplicate view name {name!r}")
        check_keys(spec, VIEW_KEYS | set(extra_keys), at, SceneError)
        if "fluoroscope" not in spec:
            raise SceneError(f"{at}: missing key 'fluoroscope'")
        try:
            fluoro = _fluoroscope(spec["fluoroscope"], base, f"{at}.fluoroscope")
        except ValueError as exc:
            raise SceneError(f"{at}.{exc}" if not str(exc).startswith(at) else str(exc)) from None
        paths = {key: resolve_path(base, spec[key], f"{at}.{key}") for key in TARGET_KEYS + ("exclude",)
                 if spec.get(key) is not None and not (key == "exclude" and isinstance(spec[key], dict))}
        if sum(key in paths for key in TARGET_KEYS) > 1:
            raise SceneError(f"{at}: give one of 'image', 'mask' or 'contour', not several")
        roi = spec.get("roi")
        roi = _roi_spec(roi, f"{at}.roi") if isinstance(roi, dict) else (
            None if roi is None else resolve_path(base, roi, f"{at}.roi"))
        preparation = None
        if spec.get("preparation") is not None:
            if "image" not in paths:
                raise SceneError(f"{at}.preparation: only an 'image' target is prepared")
            try:
                preparation = Preparation.from_dict(spec["preparation"], f"{at}.preparation")
            except InputError as exc:
                raise SceneError(str(exc)) from None
        if isinstance(spec.get("exclude"), dict):
            paths["exclude"] = _dark_exclusion(spec["exclude"], "image" in paths, f"{at}.exclude")
        views[name] = View(name, fluoro, roi=roi, preparation=preparation, **paths)
    return views


VIEW_KEYS = {"name", "fluoroscope", "roi", "exclude", "preparation", *TARGET_KEYS}


def _dark_exclusion(spec: dict, has_image: bool, where: str) -> DarkExclusion:
    check_keys(spec, {f.name for f in dataclasses.fields(DarkExclusion)}, where, SceneError)
    if not has_image:
        raise SceneError(f"{where}: pixels below a grey level are excluded from an 'image' target; give the view "
                         "an image, or an exclusion mask file")
    if "below" not in spec:
        raise SceneError(f"{where}: give 'below': the grey level of the raw image below which pixels are excluded")
    try:
        return DarkExclusion(**spec)
    except InputError as exc:
        raise SceneError(f"{where}.{exc}") from None


def _roi_spec(spec: dict, where: str) -> RoiSpec:
    check_keys(spec, {"margin_px", "margin_mm", "follow"}, where, SceneError)
    if ("margin_px" in spec) == ("margin_mm" in spec):
        raise SceneError(f"{where}: give one of 'margin_px' or 'margin_mm' (the dilation of the bone's projection)")
    key = "margin_px" if "margin_px" in spec else "margin_mm"
    value = spec[key]
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value) or value < 0:
        raise SceneError(f"{where}.{key}: must be a number of at least 0, got {plain(value)}")
    follow = spec.get("follow", False)
    if not isinstance(follow, bool):
        raise SceneError(f"{where}.follow: must be true or false, got {follow!r}")
    return RoiSpec(**{key: float(value)}, follow=follow)


def load_scene(path, mesh_scale=None) -> Scene:
    """Read and validate a scene file; relative paths resolve against its folder.

    Parameters
    ----------
    path : str or Path
    mesh_scale : float or {"m", "cm", "mm"}, optional
        Units of the mesh file, overriding the scene's ``mesh_scale`` (e.g.
        "m" or 1000 for an OpenSim mesh in metres).

    Raises
    ------
    SceneError
        On any missing key, wrong value or missing file, naming the file and key.
    """
    path = Path(path).expanduser().resolve()
    doc = _read_document(path)
    base = path.parent
    where = str(path)
    check_keys(doc, SCENE_KEYS | SETTINGS_SECTIONS, where, SceneError)
    views = parse_views(doc.get("views"), base, where)
    search = doc.get("search") or {}
    pivot = search.get("pivot") if isinstance(search, dict) else None
    if "bones" in doc:
        legacy = sorted(set(doc) & {"mesh", "mesh_scale", "repair_mesh", "initial_pose"})
        if legacy:
            raise SceneError(f"{where}: {legacy} belong inside each entry of 'bones'")
        specs = doc["bones"]
        if not isinstance(specs, list) or not specs:
            raise SceneError(f"{where}: 'bones' must be a non-empty list of bones")
        bones = [parse_bone(spec, base, f"{where}: bones[{i}]", pivot, mesh_scale, i) for i, spec in enumerate(specs)]
    else:
        if "mesh" not in doc:
            raise SceneError(f"{where}: missing key 'mesh' (path of the bone mesh), or give 'bones'")
        bones = [parse_bone({k: doc[k] for k in ("mesh", "mesh_scale", "repair_mesh", "initial_pose") if k in doc},
                       base, where, pivot, mesh_scale, 0)]
    names = [b.name for b in bones]
    if len(set(names)) < len(names):
        raise SceneError(f"{where}: bones: duplicate names {sorted({n for n in names if names.count(n) > 1})}")
    if not any(b.register for b in bones):
        raise SceneError(f"{where}: bones: every bone has \"register\": false; register at least one")
    passes = doc.get("passes", 1)
    if isinstance(passes, bool) or not isinstance(passes, int) or passes < 1:
        raise SceneError(f"{where}: passes must be a whole number of at least 1, got {plain(passes)}")
    settings = {k: v for k, v in doc.items() if k not in SCENE_KEYS}
    registration_options(settings, where)  # the sections' keys and forms, before any work
    scene = Scene(path, bones, views, settings, passes)
    warn_close_views(scene.fluoroscopes, scene.primary, where)
    return scene


def warn_close_views(fluoroscopes: dict, bone, where: str) -> None:
    """Warn of views whose beams through `bone` (at its initial pose) lie within `MIN_BEAM_ANGLE_DEG` of one line."""
    centre = bone.initial_world_from_mesh[:3, :3] @ bone.pivot_mm + bone.initial_world_from_mesh[:3, 3]
    for a, b, angle in close_views(fluoroscopes, centre):
        logger.warning("%s: views %r and %r look at bone %r along beams %.2g deg apart: together they see it as one "
                       "view does, and its depth along the beams is unseen (a fit there can look good and be mm "
                       "off); set the views at least %g deg apart (60 to 90 is best)", where, a, b, bone.name, angle,
                       MIN_BEAM_ANGLE_DEG)


#: Top-level keys of a scene that are not registration settings.
SCENE_KEYS = {"mesh", "mesh_scale", "repair_mesh", "views", "initial_pose", "bones", "passes", "truth", "notes",
              "autoscoper"}
#: Top-level keys that hold settings (`Scene.settings`).
SETTINGS_SECTIONS = {"search", "objective", "optimizer", "polarity"}
BONE_KEYS = {"name", "mesh", "mesh_scale", "repair_mesh", "volume", "shell", "initial_pose", "register"}


def parse_bone(spec, base: Path, where: str, pivot_spec=None, mesh_scale=None, index: int = 0) -> SceneBone:
    """One entry of a scene's (or sequence's) ``bones`` list (`where` names it in errors)."""
    if not isinstance(spec, dict):
        raise SceneError(f"{where}: must be an object with 'mesh' and/or 'volume' and 'initial_pose'")
    check_keys(spec, BONE_KEYS, where, SceneError)
    name = str(spec.get("name", "bone" if index == 0 else f"bone{index}"))
    mesh = mesh_path = volume = None
    if spec.get("mesh") is not None:
        mesh_path = resolve_path(base, spec["mesh"], f"{where}: mesh")
        repair = spec.get("repair_mesh", False)
        if not isinstance(repair, bool):
            raise SceneError(f"{where}: repair_mesh must be true or false, got {repair!r}")
        scale = spec.get("mesh_scale", 1.0) if mesh_scale is None else mesh_scale
        try:
            mesh = load_mesh(mesh_path, scale=scale, repair=repair)
        except (OSError, ValueError) as exc:
            scaled = f" with mesh_scale {plain(scale)}" if mesh_scale is None and "mesh_scale" in spec else ""
            raise SceneError(f"{where}: mesh{scaled}: {exc}") from None
    if spec.get("volume") is not None:
        try:
            volume = volume_from_dict(spec["volume"], base, f"{where}: volume")
        except (OSError, InputError) as exc:
            raise SceneError(str(exc)) from None
    if mesh is None and volume is None:
        raise SceneError(f"{where}: give the bone a 'mesh' or a 'volume' (or both)")
    shell = spec.get("shell")
    if isinstance(shell, dict):
        check_keys(shell, {f.name for f in dataclasses.fields(CorticalShell)}, f"{where}: shell", SceneError)
    try:
        shell = CorticalShell() if shell is True else (
            CorticalShell(**shell) if isinstance(shell, dict) else None if shell in (None, False) else shell)
    except (TypeError, InputError) as exc:
        raise SceneError(f"{where}: shell: {exc}") from None
    if shell is not None and not isinstance(shell, CorticalShell):
        raise SceneError(f"{where}: shell must be true, false or an object with thickness_mm, cortex, marrow")
    register = spec.get("register", True)
    if not isinstance(register, bool):
        raise SceneError(f"{where}: register must be true or false, got {register!r}")
    model = BoneModel(mesh=mesh, volume=volume, shell=shell, name=name)
    pivot = _pivot(pivot_spec, model, f"{where}: search.pivot")
    if "initial_pose" not in spec:
        raise SceneError(f"{where}: missing key 'initial_pose'")
    initial = parse_initial_pose(spec["initial_pose"], pivot, f"{where}: initial_pose", model)
    return SceneBone(name, model, initial, pivot, register, mesh_path)


def scene_dict(mesh_path, fluoroscopes: dict, world_from_mesh, targets: dict | None = None, **settings) -> dict:
    """A scene-file dictionary (the inverse of `load_scene`).

    Parameters
    ----------
    mesh_path : str or Path
        Written as given (use a path relative to the scene file's folder).
    fluoroscopes : dict[str, fluoroscope]
    world_from_mesh : (4, 4) array_like
        Initial pose.
    targets : dict[str, dict], optional
        Per view, e.g. ``{"A": {"mask": "a_mask.png"}}``.
    **settings
        Further sections: search, objective, optimizer.
    """
    targets = targets or {}
    return {
        "mesh": str(mesh_path),
        "views": [{"name": name, **targets.get(name, {}), "fluoroscope": f.to_dict()} for name, f in fluoroscopes.items()],
        "initial_pose": {"world_from_mesh": np.asarray(world_from_mesh, dtype=float).tolist()},
        **settings,
    }


#: Keys of a scene's (or sequence's) registration sections -> `drrreg.registration.RegistrationSettings`
#: fields (None: read elsewhere).  The "objective" section is the weights dict itself.
SETTINGS_KEYS = {
    "search": {"rotation_deg": "rotation_range_deg", "translation_mm": "translation_range_mm", "pivot": None,
               "axial_starts": "axial_starts", "axial_range_mm": "axial_range_mm"},
    "objective": None,
    "optimizer": {"global": "global_algorithm", "local": "local_algorithm", "max_evals": "global_max_evals",
                  "local_max_evals": "local_max_evals", "coarse_size_px": "coarse_size_px",
                  "finest_size_px": "finest_size_px", "hypotheses": "hypotheses",
                  "global_faces": "global_faces", "seed": "seed", "restarts": "restarts",
                  "restart_threshold": "restart_threshold", "time_limit_s": "max_seconds",
                  "xtol_deg": "xtol_deg", "xtol_mm": "xtol_mm", "ftol_rel": "ftol_rel", "ftol_abs": "ftol_abs",
                  "population": "population",
                  "convention": "convention", "objective_options": "objective_options",
                  "refine_objective": "refine_objective", "antialias": "antialias",
                  "estimate_sid": "estimate_sid", "sid_range_mm": "sid_range_mm",
                  "second_stage_range": "second_stage_range", "estimate_shell_thickness": "estimate_shell_thickness"},
}


#: The least search half-width (deg or mm): a narrower box searches nothing.
LEAST_RANGE = 1e-6


def search_half_width(value, where: str, unit: str, around: str, per_axis: bool = True):
    """Check a search range as a scene or sequence file gives it: a half-width > 0, or three (one per axis).

    `where` names the file and key as written (e.g. ``"scene.json: search.rotation_deg"``);
    `around` says what the search is centred on.  A rotation (`unit` "deg")
    is at most 180: a larger turn about an axis repeats a smaller one; a
    translation at most 1000 mm.
    Returns `value`.

    Examples
    --------
    >>> search_half_width(20, "search.rotation_deg", "deg", "the initial pose")
    20
    >>> search_half_width([20, -20], "search.rotation_deg", "deg", "the initial pose")
    Traceback (most recent call last):
    ...
    drrreg.io.scene.SceneError: search.rotation_deg: a search range is a half-width in deg (the search runs from \
-it to +it around the initial pose): give one positive number such as 20, or three (one per axis) of at most 180 \
(and at least 1e-06), got [20, -20]
    """
    most = 180.0 if unit == "deg" else 1000.0  # a longer box overflows the optimiser's, and leaves any rig

    def positive(x):
        return isinstance(x, (int, float)) and not isinstance(x, bool) and all_finite(x) and LEAST_RANGE <= x <= most

    ok = positive(value) or (per_axis and isinstance(value, list) and len(value) == 3 and all(map(positive, value)))
    if not ok:
        form = ("one positive number such as 20" + (", or three (one per axis)" if per_axis else "")
                + f" of at most {most:g} (and at least {LEAST_RANGE:g})")
        hint = "; not a min / max object" if isinstance(value, dict) else (
            "; a number, not a string" if isinstance(value, str) else "")
        raise SceneError(f"{where}: a search range is a half-width in {unit} (the search runs from -it to +it around "
                         f"{around}): give {form}, got {plain(value)}{hint}")
    return value


def _check_renamed_optimizer_keys(optimizer: dict, where: str) -> None:
    """The optimizer keys whose settings fields have other names, checked here so that errors use the file's names."""
    evals = optimizer.get("max_evals", 1)
    if isinstance(evals, bool) or not isinstance(evals, int) or not 1 <= evals < 2 ** 32:
        raise SceneError(f"{where}.max_evals: the global search's evaluation budget must be a whole number of at "
                         f"least 1 (below 2^32), got {plain(evals)}")
    limit = optimizer.get("time_limit_s")
    if limit is not None and not (isinstance(limit, (int, float)) and not isinstance(limit, bool)
                                  and all_finite(limit) and limit > 0):
        raise SceneError(f"{where}.time_limit_s: must be a positive number of seconds or null, got {plain(limit)}")
    for key in ("global", "local"):
        if not isinstance(optimizer.get(key, ""), (str, type(None))):
            raise SceneError(f"{where}.{key}: must be an nlopt algorithm name (e.g. "
                             f"{'GN_CRS2_LM' if key == 'global' else 'LN_BOBYQA'}) or null, "
                             f"got {plain(optimizer[key])}")


def registration_options(settings: dict, where: str = "scene") -> dict:
    """`drrreg.registration.RegistrationSettings` keyword arguments of the "search", "objective", "optimizer" sections.

    Parameters
    ----------
    settings : dict
        A scene's `Scene.settings` (or a sequence file's document).
    where : str
        Names the file in errors.

    Raises
    ------
    SceneError
        A section that is not an object, or an unknown key (naming the known ones).

    Examples
    --------
    >>> registration_options({"search": {"rotation_deg": 5}, "optimizer": {"seed": 3}})
    {'rotation_range_deg': 5, 'seed': 3}
    """
    kwargs = {}
    for section, keys in SETTINGS_KEYS.items():
        spec = settings.get(section)
        if spec is None:
            continue
        if not isinstance(spec, dict):
            raise SceneError(f"{where}: {section} must be an object")
        if keys is None:
            weights = [w for w in spec.values() if isinstance(w, (int, float)) and not isinstance(w, bool)]
            if spec and len(weights) == len(spec) and all(w == 0 for w in weights):
                raise SceneError(f"{where}: objective: every weight is 0, so there is nothing to minimise; "
                                 "give at least one positive weight, e.g. {\"distance\": 1}")
            kwargs["objective"] = spec
            continue
        check_keys(spec, keys, f"{where}: {section}", SceneError)
        kwargs.update({keys[k]: v for k, v in spec.items() if keys[k] is not None})
    search = settings.get("search") or {}
    for key, unit in (("rotation_deg", "deg"), ("translation_mm", "mm")):
        if key in search:
            search_half_width(search[key], f"{where}: search.{key}", unit, "the initial pose")
    _check_renamed_optimizer_keys(settings.get("optimizer") or {}, f"{where}: optimizer")
    for section in SETTINGS_KEYS:
        for key, value in (settings.get(section) or {}).items():
            if not all_finite(value):
                raise SceneError(f"{where}: {section}.{key}: numbers must be finite (no NaN, Infinity or values "
                                 f"beyond float range), got {plain(value)}")
    return kwargs
