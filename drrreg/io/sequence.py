"""Sequence files: the bones, views and frame files that `drrreg.track` tracks.

A sequence file (JSON)::

    {
      "bones": [                                  # one entry per bone: its own mesh and pose
        {"name": "humerus", "mesh": "humerus.stl", "mesh_scale": 1.0,
         "initial_pose": {"world_from_mesh": 4x4}}      # of the first frame; or rotation_deg + translation_mm
      ],                                                # (+ convention, pivot: the centroid by default)
      "views": [
        {"name": "A", "fluoroscope": {...},       # as in scene files (drrreg.io.scene)
         "frames": "A/mask_*.png",                # glob (sorted; frame number = last number in the
                                                  # file name), or a list of paths (frame = index);
                                                  # with several bones: {"humerus": ..., "scapula": ...}
         "roi": "A_roi.png"}                      # optional fixed region of interest
      ],
      "frame_type": "mask",                       # the frame files: mask, soft_mask (coverage or probability,
                                                  # see drrreg.io.images.read_soft_mask), contour (CSV) or image
      "polarity": "dark",                         # of grey images
      "tracking": {"rotation_deg": 5, "translation_mm": 5, "downsample": 1, "max_evals": 200,
                   "xtol_deg": 0.001, "xtol_mm": 0.001, "fallback_threshold": null,
                   "mask_others": false, "mask_margin_px": 5},
      "search": {...}, "objective": {...}, "optimizer": {...},   # the global fallback, as in scenes
      "truth": {...}                              # optional: synthetic sequences' true poses (drrreg.evaluate.read_truth)
    }

Paths are relative to the sequence file; unknown keys are refused at every
level, naming the closest known key.  A frame number missing from one
view's files, or a file that cannot be read, makes a ``missing_frame`` row
of the track.  `read_sequence` checks the file's
keys and values, loads the meshes and lists the frame files (read while
tracking); `drrreg.track.load_sequence` builds the settings from it.
Every error is a `drrreg.io.scene.SceneError` naming the file and the key.
"""

from __future__ import annotations

import glob
import json
import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..checks import check_keys, plain
from .files import read_text
from .images import TARGET_KINDS
from .scene import (SceneError, parse_bone, parse_views, registration_options, resolve_path, search_half_width,
                    warn_close_views)

__all__ = ["FRAME_TYPES", "TRACKING_KEYS", "Bone", "SequenceFile", "read_sequence"]

#: Kinds of frame files (`drrreg.io.images.TARGET_KINDS`).
FRAME_TYPES = tuple(TARGET_KINDS)
_SEQUENCE_KEYS = {"bones", "views", "frame_type", "polarity", "tracking", "search", "objective", "optimizer", "truth"}
_BONE_KEYS = {"name", "mesh", "mesh_scale", "repair_mesh", "volume", "shell", "initial_pose"}
_VIEW_KEYS = {"name", "fluoroscope", "frames", "roi"}
#: Keys of the "tracking" section -> `drrreg.track.TrackingSettings` fields.
TRACKING_KEYS = {"rotation_deg": "rotation_range_deg", "translation_mm": "translation_range_mm",
                  "downsample": "downsample", "max_evals": "max_evals", "xtol_deg": "xtol_deg", "xtol_mm": "xtol_mm",
                  "fallback_threshold": "fallback_threshold", "mask_others": "mask_others",
                  "mask_margin_px": "mask_margin_px"}


@dataclass
class Bone:
    """One tracked bone of a sequence.

    Attributes
    ----------
    name : str
    model : drrreg.model.BoneModel
        Its mesh and / or volume (loaded, validated, mm).
    pivot_mm : ndarray (3,)
        The model's centroid: centre of the search's rotations and of the CSV's 6-DOF pose.
    initial_world_from_mesh : ndarray (4, 4)
        Pose of the first frame.
    frames : dict[str, dict[int, Path]]
        Per view, frame number -> file.
    mesh_path : Path or None
    """

    name: str
    model: object
    pivot_mm: np.ndarray
    initial_world_from_mesh: np.ndarray
    frames: dict
    mesh_path: Path | None = None

    @property
    def mesh(self):
        return self.model.mesh


@dataclass
class SequenceFile:
    """A parsed sequence file.

    Attributes
    ----------
    path : Path
    views : dict[str, drrreg.io.scene.View]
        Fluoroscope and ``roi`` path per view.
    bones : list[Bone]
    frames : list[int]
        Frame numbers, sorted: every number any view has a file for.
    frame_type : {"mask", "soft_mask", "contour", "image"}
    polarity : str
    tracking : dict
        `drrreg.track.TrackingSettings` keyword arguments of the "tracking" section.
    registration : dict
        `drrreg.registration.RegistrationSettings` keyword arguments of the
        "search", "objective", "optimizer" sections (the global fallback).
    """

    path: Path
    views: dict
    bones: list
    frames: list
    frame_type: str
    polarity: str
    tracking: dict
    registration: dict


def _read_json(path: Path) -> dict:
    if not path.is_file():
        raise SceneError(f"{path}: sequence file not found")
    text = read_text(path, "sequence file")
    try:
        doc = json.loads(text)
    except RecursionError:
        raise SceneError(f"{path}: nested too deeply to read; is it a sequence file?") from None
    except json.JSONDecodeError as exc:
        raise SceneError(f"{path}: not valid JSON: {exc}") from None
    if not isinstance(doc, dict):
        raise SceneError(f"{path}: a sequence file must be an object with keys 'bones' and 'views'")
    return doc


def _frame_number(path: str, where: str) -> int:
    numbers = re.findall(r"\d+", Path(path).stem)
    if not numbers:
        raise SceneError(f"{where}: {path} has no frame number in its name (e.g. mask_012.png); "
                         "name the files with numbers or list them in order")
    return int(numbers[-1])


def _frame_files(spec, base: Path, where: str) -> dict[int, Path]:
    """Frame number -> path, from a glob pattern or a list of paths."""
    if isinstance(spec, str) and spec:
        pattern = spec if Path(spec).is_absolute() else os.path.join(glob.escape(str(base)), spec)
        matches = sorted(glob.glob(pattern))
        if not matches:
            raise SceneError(f"{where}: no file matches {spec!r} (relative to {base})")
        files = {}
        for m in matches:
            number = _frame_number(m, where)
            if number in files:
                raise SceneError(f"{where}: {files[number].name} and {Path(m).name} have the same frame number "
                                 f"{number}")
            files[number] = Path(m)
        return files
    if isinstance(spec, list) and spec:
        return {i: resolve_path(base, p, f"{where}[{i}]", must_exist=False) for i, p in enumerate(spec)}
    raise SceneError(f"{where}: give a glob pattern such as 'A/mask_*.png' or a list of file paths")


def _bone(spec, index: int, base: Path, where: str):
    """A "bones" entry (`drrreg.io.scene.parse_bone`: mesh and / or volume, shell, the first frame's pose)."""
    at = f"{where}: bones[{index}]"
    check_keys(spec, _BONE_KEYS, at, SceneError)
    name = spec.get("name", f"bone{index}")
    if not isinstance(name, str) or not name or "," in name:
        raise SceneError(f"{at}.name: must be a non-empty string without commas")
    if "initial_pose" not in spec:
        raise SceneError(f"{at}: missing key 'initial_pose' (the pose of the first frame)")
    return parse_bone({**spec, "name": name}, base, at, index=index)


def read_sequence(path) -> SequenceFile:
    """Read and check a sequence file (see the module docstring).

    Raises
    ------
    SceneError
        On a missing or unknown key, a wrong value, a missing mesh or an empty
        frame pattern, naming the file and the key.
    """
    path = Path(path).expanduser().resolve()
    doc = _read_json(path)
    base, where = path.parent, str(path)
    check_keys(doc, _SEQUENCE_KEYS, where, SceneError)
    specs = doc.get("bones")
    if not isinstance(specs, list) or not specs:
        raise SceneError(f"{where}: 'bones' must be a non-empty list of {{'name', 'mesh', 'initial_pose'}} objects")
    bones = [_bone(spec, i, base, where) for i, spec in enumerate(specs)]
    names = [b.name for b in bones]
    if len(set(names)) != len(names):
        raise SceneError(f"{where}: bones: duplicate bone names {names}")
    view_specs = doc.get("views")
    if not isinstance(view_specs, list) or not view_specs:
        raise SceneError(f"{where}: 'views' must be a non-empty list of views")
    for i, spec in enumerate(view_specs):
        check_keys(spec, _VIEW_KEYS, f"{where}: views[{i}]", SceneError)
        if "frames" not in spec:
            raise SceneError(f"{where}: views[{i}]: missing key 'frames' (glob pattern or list of frame files)")
    views = parse_views(view_specs, base, where, extra_keys=("frames",))
    frames = {name: {} for name in names}
    for i, (view, spec) in enumerate(zip(views, view_specs)):
        at = f"{where}: views[{i}].frames"
        per_bone = spec["frames"]
        if isinstance(per_bone, dict):
            if set(per_bone) != set(names):
                raise SceneError(f"{at}: give the frames of each bone {names}, got {sorted(per_bone)}")
            for bone in names:
                frames[bone][view] = _frame_files(per_bone[bone], base, f"{at}.{bone}")
        else:
            files = _frame_files(per_bone, base, at)
            for bone in names:
                frames[bone][view] = files
    frame_type = doc.get("frame_type", "mask")
    if frame_type not in FRAME_TYPES:
        raise SceneError(f"{where}: frame_type must be one of {', '.join(FRAME_TYPES)}, got {frame_type!r}")
    polarity = doc.get("polarity", "dark")
    if polarity not in ("dark", "bright"):
        raise SceneError(f"{where}: polarity must be 'dark' or 'bright', got {polarity!r}")
    tracking = {} if doc.get("tracking") is None else doc["tracking"]
    check_keys(tracking, TRACKING_KEYS, f"{where}: tracking", SceneError)
    for key, unit in (("rotation_deg", "deg"), ("translation_mm", "mm")):
        if key in tracking:
            search_half_width(tracking[key], f"{where}: tracking.{key}", unit, "each frame's predicted pose",
                              per_axis=False)
    for key, least in (("downsample", 1), ("max_evals", 1), ("mask_margin_px", 0)):
        value = tracking.get(key, least)
        if isinstance(value, bool) or not isinstance(value, int) or not least <= value < 2 ** 31:
            raise SceneError(f"{where}: tracking.{key}: {key} must be a whole number >= {least} (below 2^31), "
                             f"got {plain(value)}")
    warn_close_views({n: v.fluoroscope for n, v in views.items()}, bones[0], where)
    bone_objects = [Bone(b.name, b.model, b.pivot_mm, b.initial_world_from_mesh, frames[b.name], b.mesh_path)
                    for b in bones]
    numbers = sorted({n for b in bone_objects for files in b.frames.values() for n in files})
    return SequenceFile(path, views, bone_objects, numbers, frame_type, polarity,
                        {TRACKING_KEYS[k]: v for k, v in tracking.items()}, registration_options(doc, where))
