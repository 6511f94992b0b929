"""Tracking a bone (or several) through a whole fluoroscopy sequence.

Every frame k starts from a constant-velocity prediction of the pose, on
SE(3), from the last two tracked frames a < b::

    T_pred = T_b (T_a^-1 T_b)^s,    s = (k - b) / (b - a)

which is ``T_k-1 (T_k-2^-1 T_k-1)`` without gaps (a fractional power,
through the matrix logarithm, across missing frames), and runs a narrow local search around it (`TrackingSettings`:
+/-5 deg / mm, the local algorithm only, at full or half resolution).  When
the fit is poor (objective above the fallback threshold) the local search
runs again in a box `WIDEN_FACTOR` times wider around the same prediction (a
jump beyond the narrow box), and if that is still poor the frame is
registered with the global search of the file's "search", "objective" and
"optimizer" sections, centred on the prediction; the best of the searches is
kept (the global one's with ``downsample`` > 1, whose objectives are at
another resolution).  The first frame is predicted by the initial pose, the second by the
first frame's pose.  Poses flagged ``poor`` or missing do not feed the
prediction while a good pose exists: a poor frame never sends the next
searches back to an old pose (before any good frame, the poor ones predict).

The fallback threshold is ``tracking.fallback_threshold`` when given, else
each bone's own (`threshold_from_floor`): `FLOOR_MULTIPLE` times the median
objective of its first `FLOOR_FRAMES` frames (the floor a model reaches on
this sequence: a coarse mesh's is above a fine one's), and for
``contour_distance`` at least `THRESHOLD_PER_VIEW` px^2 a view.  Until it
is known, the threshold of the frames so far serves (the first frame falls
back when its fit is not "good" in plain units,
`drrreg.registration.fit_quality`), and those frames' rows are written,
flagged with the threshold, once it is known; the value is logged.  `TrackResult.advice`
says what to change when many frames are poor.

The sequence file (JSON) is read by `drrreg.io.sequence` (its docstring has the
format); `load_sequence` builds the settings from it.

Output CSV, one row per frame and bone (`COLUMNS`): ``frame, bone``, the
4x4 ``world_from_mesh`` row by row (``T00 .. T33``), the 6-DOF pose in the
thesis convention about the mesh centroid (``alpha_deg, beta_deg, gamma_deg``
about X, Y, Z; ``x_mm, y_mm, z_mm``: the centroid's displacement), the final
``objective`` of the search that gave the pose (px^2 of ``contour_distance``
at that search's resolution, summed over the views), the ``evaluations`` and
``seconds`` of all searches of the frame, and ``flag``: ``ok`` (the narrow
search fits), ``global_fallback`` (a fallback, the widened or the global
search, was needed and fits), ``poor`` (none fits; the best pose is
written) or ``missing_frame`` (no pose).  Each frame's rows are appended in one write,
flushed and fsync'ed: an interrupted run loses at most the frame in
progress, and a rerun skips the frames already in the file (their poses feed
the prediction), so it writes the same poses as an uninterrupted run.  A
hidden file beside the CSV (`inputs_path`) records the inputs its rows come
from (`drrreg.io.scene.input_record`: the sequence's content, its meshes and
other files, frames aside); a rerun whose inputs differ is refused, naming
what changed.
"""

from __future__ import annotations

import csv
import json
import logging
import math
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from . import objectives as obj
from .checks import plain
from .errors import InputError
from .features import outline_contours
from .io.files import append_text, lock_file, read_text, write_json, write_text
from .io.images import read_mask, read_target_file, write_png
from .io.scene import SceneError, changed_inputs, input_record
from .io.sequence import Bone, read_sequence
from .overlay import SheetCell, contact_sheet, overlay_picture, write_overlay
from .pose import geodesic_angle_deg, invert_rigid, pose_parameters, rigid, transform_points
from .registration import register, settings_from_options
from .targets import make_target

_log = logging.getLogger(__name__)

__all__ = ["COLUMNS", "POSE_COLUMNS", "DOF_COLUMNS", "SE_COLUMNS", "FLAGS", "TrackingSettings", "Sequence",
           "TrackResult", "load_sequence", "predict_pose", "threshold_from_floor", "track", "read_poses", "write_poses",
           "smooth_poses", "write_overlays", "overlay_paths", "inputs_path"]

FLAGS = ("ok", "global_fallback", "poor", "missing_frame")
GOOD_FLAGS = ("ok", "global_fallback")  # frames whose poses feed the prediction and the smoothing
POSE_COLUMNS = [f"T{i}{j}" for i in range(4) for j in range(4)]
DOF_COLUMNS = ["alpha_deg", "beta_deg", "gamma_deg", "x_mm", "y_mm", "z_mm"]
#: Standard errors of each frame's pose (`drrreg.registration.RegistrationResult.standard_errors`): rotation
#: about the bone's own x, y, z axes (deg), and translation along and across the beams (mm, the largest over
#: the views: a single plane's depth is its along-beam error).
SE_COLUMNS = ["se_rotation_x_deg", "se_rotation_y_deg", "se_rotation_z_deg", "se_along_beam_mm", "se_across_beam_mm"]
COLUMNS = ["frame", "bone", *POSE_COLUMNS, *DOF_COLUMNS, *SE_COLUMNS, "objective", "evaluations", "seconds", "flag"]

#: Least fallback threshold per view, px^2 of contour_distance (a converged fit of whole-pixel masks gives ~0.1).
THRESHOLD_PER_VIEW = 0.25
#: Without a given fallback threshold: FLOOR_MULTIPLE x the median objective of each bone's first FLOOR_FRAMES frames.
FLOOR_FRAMES = 3
FLOOR_MULTIPLE = 3.0
#: The search box of the second try around the prediction, in narrow boxes.
WIDEN_FACTOR = 3.0
#: `TrackResult.advice` speaks up when more than this fraction of a bone's frames are poor.
POOR_FRACTION = 0.2

logger = logging.getLogger(__name__)


@dataclass
class TrackingSettings:
    """The narrow local search of each frame; the sequence file's "tracking" section.

    Attributes
    ----------
    rotation_range_deg, translation_range_mm : float
        Half-widths of the search box around the predicted pose.
    downsample : int
        1: search at full resolution; 2: at half resolution (faster, coarser).
    max_evals : int
        Evaluation budget of each local stage.
    xtol_deg, xtol_mm : float
        The local search stops when its steps are below these.
    fallback_threshold : float or None
        Objective above which the widened, then the global search run (px^2
        of the tracking resolution for ``contour_distance``); None: each
        bone's from its first frames (`threshold_from_floor`).
    mask_others : bool
        With several bones: leave out of each bone's comparison the pixels
        that the other bones' renders cover (their poses of this frame, or
        predicted), grown by `mask_margin_px`.
    mask_margin_px : int
    """

    rotation_range_deg: float = 5.0
    translation_range_mm: float = 5.0
    downsample: int = 1
    max_evals: int = 200
    xtol_deg: float = 1e-3
    xtol_mm: float = 1e-3
    fallback_threshold: float | None = None
    mask_others: bool = False
    mask_margin_px: int = 5

    def __post_init__(self):
        for name in ("rotation_range_deg", "translation_range_mm", "xtol_deg", "xtol_mm"):
            value = getattr(self, name)
            if not _positive_number(value):
                raise ValueError(f"{name} must be a positive number, got {plain(value)}")
        for name in ("xtol_deg", "xtol_mm"):  # as RegistrationSettings', which the narrow search is
            if not 1e-12 <= getattr(self, name) <= 10:
                raise ValueError(f"{name} must be a number from 1e-12 to 10, got {plain(getattr(self, name))}")
        for name, low in (("downsample", 1), ("max_evals", 1), ("mask_margin_px", 0)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                raise ValueError(f"{name} must be a whole number >= {low}, got {plain(value)}")
        if self.fallback_threshold is not None and not _positive_number(self.fallback_threshold):
            raise ValueError("fallback_threshold must be a positive number or null, "
                             f"got {plain(self.fallback_threshold)}")
        if not isinstance(self.mask_others, bool):
            raise ValueError(f"mask_others must be true or false, got {self.mask_others!r}")


def _positive_number(value) -> bool:
    """Whether `value` is a finite number > 0 (not a bool, not an integer beyond float range)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return False
    try:
        return math.isfinite(value) and value > 0
    except OverflowError:
        return False


@dataclass
class Sequence:
    """A parsed sequence file.

    Attributes
    ----------
    path : Path
    fluoroscopes : dict[str, fluoroscope]
    rois : dict[str, ndarray or None]
        Fixed region of interest per view.
    bones : list[drrreg.io.sequence.Bone]
    frames : list[int]
        Frame numbers, sorted: every number any view has a file for.
    frame_type : {"mask", "soft_mask", "contour", "image"}
    polarity : str
    tracking : TrackingSettings
    settings : drrreg.registration.RegistrationSettings
        The global fallback search.
    """

    path: Path
    fluoroscopes: dict
    rois: dict
    bones: list
    frames: list
    frame_type: str
    polarity: str
    tracking: TrackingSettings
    settings: object

    @property
    def contour_only(self) -> bool:
        """Whether the frames' objective is ``contour_distance`` alone (px^2, whose floor has a known least value)."""
        return {n for n, w in self.settings.refine_objective.items() if w} == {"contour_distance"}


@dataclass
class TrackResult:
    """Outcome of `track`.

    Attributes
    ----------
    rows : list[dict]
        Every row of the CSV (earlier runs' too), by frame then bone; values
        parsed (pose columns NaN for missing frames).
    computed, resumed : int
        Frames tracked by this call, and frames found already in the CSV.
    seconds : float
        Wall time of this call.
    thresholds : dict[str, float or None]
        The fallback threshold per bone (None where no frame set it yet).
    advice : str
        What to change when more than `POOR_FRACTION` of a bone's frames are
        poor (its floor, the threshold, the remedies); empty otherwise.
    """

    rows: list
    computed: int
    resumed: int
    seconds: float
    thresholds: dict = field(default_factory=dict)
    advice: str = ""

    def frames_with(self, flag: str) -> list[int]:
        """Sorted frame numbers with at least one bone flagged `flag`."""
        return sorted({r["frame"] for r in self.rows if r["flag"] == flag})


class FrameError(ValueError):
    """A frame file that is missing or cannot be read."""


# --------------------------------------------------------------------------
# sequence files
# --------------------------------------------------------------------------
def load_sequence(path) -> Sequence:
    """Read and validate a sequence file (see `drrreg.io.sequence`) and build its settings.

    Raises
    ------
    SceneError
        On a missing key, a wrong value, a missing mesh or an empty frame
        pattern, naming the file and the key.  Frame files themselves are
        read while tracking (a bad one is a ``missing_frame``).
    """
    file = read_sequence(path)
    where, views = str(file.path), file.views
    try:
        tracking = TrackingSettings(**file.tracking)
    except ValueError as exc:
        raise SceneError(f"{where}: tracking: {exc}") from None
    try:
        settings = settings_from_options(file.registration, where)
    except ValueError as exc:
        raise SceneError(str(exc)) from None
    if settings.estimate_sid or settings.second_stage_range is not None:
        raise SceneError(f"{where}: optimizer: estimate_sid and second_stage_range are not used for tracking; "
                         "calibrate the SID first (drrreg register with estimate_sid) and remove them")
    if settings.estimate_shell_thickness:
        raise SceneError(f"{where}: optimizer: estimate_shell_thickness is not used for tracking; estimate it on one "
                         "frame (drrreg register with estimate_shell_thickness), give it as the bone's "
                         "shell.thickness_mm and remove it")
    if settings.local_algorithm is None:
        raise SceneError(f"{where}: optimizer.local: tracking needs a local algorithm (e.g. 'LN_BOBYQA')")
    intensity = any(obj.OBJECTIVES[n].needs == "image" for n in {**settings.objective, **settings.refine_objective})
    if file.frame_type == "image" and not intensity:
        raise SceneError(f"{where}: frame_type 'image' (grey frames) needs the intensity objectives ('ncc', "
                         "'gradient_correlation'); outline objectives need masks or contours")
    for view in views.values():
        size = view.fluoroscope.image_size_px
        if tracking.downsample > 1 and min(size) // tracking.downsample < 16:
            raise SceneError(f"{where}: tracking.downsample: view {view.name!r} of {size} px is too small to "
                             f"downsample by {tracking.downsample}")
    rois = {}
    for name, view in views.items():
        try:
            rois[name] = None if view.roi is None else read_mask(view.roi)
        except (OSError, ValueError) as exc:
            raise SceneError(f"{where}: view {name!r}: roi: {exc}") from None
    return Sequence(file.path, {n: v.fluoroscope for n, v in views.items()}, rois, file.bones, file.frames,
                    file.frame_type, file.polarity, tracking, settings)


# --------------------------------------------------------------------------
# tracking
# --------------------------------------------------------------------------
def predict_pose(history, frame: int, initial) -> np.ndarray:
    """Constant-velocity prediction of a pose on SE(3).

    Parameters
    ----------
    history : sequence of (frame number, (4, 4) world_from_mesh)
        Earlier tracked frames, in order.
    frame : int
        The frame to predict.
    initial : (4, 4) array_like
        The prediction without history.

    Returns
    -------
    ndarray (4, 4)
        ``T2 (T1^-1 T2)^s`` from the last two entries ``(f1, T1), (f2, T2)``
        with ``s = (frame - f2) / (f2 - f1)``, its rotation re-orthonormalised
        (rounding errors would otherwise grow from frame to frame); ``T2``
        with one entry.
    """
    from scipy.linalg import expm, logm
    from scipy.spatial.transform import Rotation

    if not history:
        return np.asarray(initial, dtype=float)
    if len(history) == 1:
        return np.asarray(history[-1][1], dtype=float)
    (f1, T1), (f2, T2) = history[-2], history[-1]
    step = invert_rigid(T1) @ np.asarray(T2, dtype=float)
    s = (frame - f2) / (f2 - f1)
    if s != 1:
        step = expm(s * np.real(logm(step)))
    T = np.asarray(T2, dtype=float) @ step
    return rigid(Rotation.from_matrix(T[:3, :3]).as_matrix(), T[:3, 3])


def _read_frame_file(frame_type: str, path: Path) -> dict:
    """``{make_target argument: array}`` of one frame file; FrameError if it is missing or unreadable."""
    if not path.is_file():
        raise FrameError(f"{path}: file not found")
    try:
        return read_target_file(frame_type, path)
    except (OSError, ValueError) as exc:
        raise FrameError(str(exc)) from None


def _target(sequence: Sequence, view: str, data: dict, roi):
    return make_target(sequence.fluoroscopes[view].image_size_px, roi=roi, polarity=sequence.polarity, **data)


def _render_bones(renderer, fluoroscope, posed) -> np.ndarray:
    """Silhouette of several (mesh, world_from_mesh) pairs together."""
    meshes, poses = zip(*posed)
    return renderer.render(fluoroscope, list(meshes), poses[0] if len(poses) == 1 else np.stack(poses), "silhouette")


def _others_roi(sequence, bone, poses, view, renderer):
    """The view's ROI without the pixels the other bones' renders cover (grown by the margin)."""
    import cv2

    others = [b for b in sequence.bones if b is not bone]
    covered = _render_bones(renderer, sequence.fluoroscopes[view], [(b.mesh, poses[b.name]) for b in others])
    margin = sequence.tracking.mask_margin_px
    if margin:
        kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * margin + 1, 2 * margin + 1))
        covered = cv2.dilate(covered.astype(np.uint8), kernel).astype(bool)
    fixed = sequence.rois[view]
    return ~covered if fixed is None else fixed & ~covered


def _frame_targets(sequence, bone, frame, files_read, renderer, poses) -> dict:
    """ViewTarget per view of one bone in one frame; FrameError if a file is missing or unreadable."""
    targets = {}
    for view in sequence.fluoroscopes:
        path = bone.frames[view].get(frame)
        if path is None:
            raise FrameError(f"view {view!r} has no file for frame {frame}")
        if path not in files_read:
            files_read[path] = _read_frame_file(sequence.frame_type, path)
        mask_others = sequence.tracking.mask_others and len(sequence.bones) > 1
        roi = _others_roi(sequence, bone, poses, view, renderer) if mask_others else sequence.rois[view]
        try:
            targets[view] = _target(sequence, view, files_read[path], roi)
        except ValueError as exc:
            raise FrameError(f"{path}: {exc}") from None
    return targets


def _narrow_settings(sequence: Sequence):
    """`RegistrationSettings` of the per-frame local search (one level, at the tracking resolution)."""
    t = sequence.tracking
    longest = max(max(f.image_size_px) for f in sequence.fluoroscopes.values()) // t.downsample
    return replace(sequence.settings, rotation_range_deg=t.rotation_range_deg,
                   translation_range_mm=t.translation_range_mm, global_algorithm=None, local_max_evals=t.max_evals,
                   coarse_size_px=longest, restarts=0, restart_threshold=None, xtol_deg=t.xtol_deg, xtol_mm=t.xtol_mm)


def _row(frame, bone: Bone, pose, objective, evaluations, seconds, flag, errors=None) -> dict:
    row = {"frame": int(frame), "bone": bone.name}
    if pose is None:
        row.update({c: math.nan for c in POSE_COLUMNS + DOF_COLUMNS})
    else:
        row.update(zip(POSE_COLUMNS, np.asarray(pose, dtype=float).ravel().tolist()))
        rotation, translation = pose_parameters(pose, "thesis", bone.pivot_mm)
        row.update(zip(DOF_COLUMNS, np.r_[rotation, translation].tolist()))
    row.update(dict.fromkeys(SE_COLUMNS, math.nan))
    if errors:
        views = errors["views"].values()
        row.update(zip(SE_COLUMNS, [*map(float, errors["rotation_bone_deg"]),
                                    max(v["translation_along_beam_mm"] for v in views),
                                    max(v["translation_across_beam_mm"] for v in views)]))
    row.update(objective=float(objective), evaluations=int(evaluations), seconds=float(seconds), flag=flag)
    return row


def threshold_from_floor(objectives, least: float = 0.0) -> float:
    """The fallback threshold of a sequence from its own floor: ``FLOOR_MULTIPLE x median(objectives)``, >= `least`.

    Parameters
    ----------
    objectives : sequence of float
        The best objective of each of a bone's first frames (`FLOOR_FRAMES`).
    least : float
        The lowest threshold allowed (`track` gives `THRESHOLD_PER_VIEW` px^2
        a view for ``contour_distance``, where a floor of whole-pixel masks
        is ~0.1 px^2 a view; 0 for the other objectives).

    Examples
    --------
    A coarse mesh whose fits stay 3 px^2 off each of two views: frames up to 18 px^2 are good.

    >>> threshold_from_floor([6.1, 5.9, 6.0], least=0.5)
    18.0
    """
    values = np.asarray(objectives, dtype=float)
    values = values[np.isfinite(values)]
    if len(values) == 0:
        raise ValueError("no finite objective to take the floor from")
    return max(FLOOR_MULTIPLE * float(np.median(values)), float(least))


def _flag(objectives, threshold) -> str:
    """A frame's flag from its searches' objectives (narrow first) and the fallback threshold."""
    if objectives[0] <= threshold:
        return "ok"
    return "global_fallback" if min(objectives) <= threshold else "poor"


def _track_frame(sequence, frame, history, renderer, narrow, views_narrow, thresholds) -> tuple[list, dict]:
    """Rows of one frame, bone by bone, and per bone the objectives of the searches it ran (narrow first).

    A bone without a threshold (None) falls back while its fit's quality is
    not "good".
    """
    factor = sequence.tracking.downsample
    predicted = {b.name: predict_pose(history[b.name], frame, b.initial_world_from_mesh) for b in sequence.bones}
    wide = replace(narrow, rotation_range_deg=WIDEN_FACTOR * sequence.tracking.rotation_range_deg,
                   translation_range_mm=WIDEN_FACTOR * sequence.tracking.translation_range_mm)
    files_read, rows, tries = {}, [], {}
    for bone in sequence.bones:
        start = time.perf_counter()
        try:
            targets = _frame_targets(sequence, bone, frame, files_read, renderer, predicted)
        except FrameError as exc:
            logger.warning("frame %d, bone %r: %s; skipped (missing_frame)", frame, bone.name, exc)
            rows.append(_row(frame, bone, None, math.nan, 0, time.perf_counter() - start, "missing_frame"))
            continue
        guess = predicted[bone.name]
        threshold = thresholds[bone.name]

        def poor(result) -> bool:
            return result.objective > threshold if threshold is not None else result.quality.get("flag") != "good"

        # for grey images the other bones are drawn into the DRR, so their overlap is explained
        fixed = [(b.model, predicted[b.name]) for b in sequence.bones
                 if b is not bone] if sequence.frame_type == "image" else []
        coarse = {n: t.downsampled(factor) for n, t in targets.items()}
        # the frame's flag says how its searches fit (`_track`'s write logs the poor ones): the searches say nothing
        results = [register(bone.model, views_narrow, coarse, guess, bone.pivot_mm, narrow, renderer, fixed=fixed,
                            warn=False)]
        if poor(results[-1]):
            # the same local search in a wider box, on from where the narrow one stopped (a jump beyond its box)
            results.append(register(bone.model, views_narrow, coarse, guess, bone.pivot_mm, wide, renderer,
                                    start_x=np.asarray(results[0].attempts[-1]["x"])[:6], fixed=fixed, warn=False))
        best = min(results, key=lambda r: r.objective)
        if poor(best):
            results.append(register(bone.model, sequence.fluoroscopes, targets, guess, bone.pivot_mm,
                                    sequence.settings, renderer, fixed=fixed, warn=False))
            # objectives at the tracking resolution and at full resolution do not compare: the global one's counts
            best = min(results, key=lambda r: r.objective) if factor == 1 else results[-1]
        objectives = [r.objective for r in results]
        if len(results) > 1:
            logger.info("frame %d, bone %r: objective %.3g after the narrow search; %s", frame, bone.name,
                        objectives[0], ", ".join(f"{o:.3g} after the {n} search"
                                                 for n, o in zip(("widened", "global"), objectives[1:])))
        flag = _flag(objectives, threshold) if threshold is not None else (
            "ok" if len(results) == 1 else "global_fallback" if not poor(best) else "poor")
        predicted[bone.name] = best.world_from_mesh  # the other bones' masks use this frame's pose
        rows.append(_row(frame, bone, best.world_from_mesh, best.objective, sum(r.evaluations for r in results),
                         time.perf_counter() - start, flag, best.standard_errors))
        tries[bone.name] = objectives
    return rows, tries


def track(sequence: Sequence, out_csv, renderer, progress=None) -> TrackResult:
    """Track every frame of a sequence, appending rows to `out_csv` frame by frame.

    Parameters
    ----------
    sequence : Sequence
        From `load_sequence`.
    out_csv : path
        Created with its header, or resumed: frames already in it are
        skipped and their poses feed the prediction (an incomplete last frame
        left by an interrupted run is dropped and redone).
    renderer : drrreg.render.Renderer
    progress : callable, optional
        Called as ``progress(frames_done, frames_to_do)`` after each frame.

    Returns
    -------
    TrackResult

    Raises
    ------
    ValueError
        If `out_csv` is not a track CSV of this sequence (other columns,
        bones or frames), or its rows were tracked from other inputs
        (`drrreg.errors.InputError`, naming what changed).
    drrreg.errors.OutputError
        If another run is writing `out_csv` (`drrreg.io.files.lock_file`).
    """
    with lock_file(out_csv) as out:
        return _track(sequence, out, renderer, progress)


def _history(rows, bones) -> dict:
    """Per bone, the last two (frame, pose) that feed the prediction: good frames, or before any the posed ones."""
    good = {b.name: [] for b in bones}
    posed = {b.name: [] for b in bones}
    for row in reversed(rows):  # rows run in frame order
        name = row["bone"]
        if row["flag"] in GOOD_FLAGS and len(good[name]) < 2:
            good[name].insert(0, (row["frame"], _pose(row)))
        elif row["flag"] != "missing_frame" and len(posed[name]) < 2:
            posed[name].insert(0, (row["frame"], _pose(row)))
        if all(len(g) == 2 for g in good.values()):
            break
    return {name: good[name] or posed[name] for name in good}


def _track(sequence: Sequence, out: Path, renderer, progress) -> TrackResult:
    start = time.perf_counter()
    rows = sorted(_resume(out, sequence), key=lambda r: r["frame"])
    given = sequence.tracking.fallback_threshold
    least = THRESHOLD_PER_VIEW * len(sequence.fluoroscopes) if sequence.contour_only else 0.0
    thresholds = {b.name: given for b in sequence.bones}
    floors = {b.name: [] for b in sequence.bones}  # the best objective of each bone's first frames

    def learn(rows_of_frame) -> None:
        for row in rows_of_frame:
            if thresholds[row["bone"]] is None and row["flag"] != "missing_frame":
                floors[row["bone"]].append(row["objective"])
                if len(floors[row["bone"]]) == FLOOR_FRAMES:
                    settle(row["bone"])

    def settle(name) -> None:
        thresholds[name] = threshold_from_floor(floors[name], least)
        logger.info("bone %r: fallback threshold %.4g, %g x the median objective %.4g of its first %d frame(s)%s",
                    name, thresholds[name], FLOOR_MULTIPLE, float(np.median(floors[name])), len(floors[name]),
                    f" (at least {least:g} px^2: {THRESHOLD_PER_VIEW:g} a view)" if least else "")

    learn(rows)  # the rows of an earlier run: their flags were given with the same thresholds
    history = _history(rows, sequence.bones)
    done = {r["frame"] for r in rows}
    pending = [f for f in sequence.frames if f not in done]
    narrow = _narrow_settings(sequence)
    views_narrow = {n: f.downsampled(sequence.tracking.downsample) for n, f in sequence.fluoroscopes.items()}
    held = []  # frames tracked before every bone's threshold was known: (rows, tries), written once it is

    def write(frames) -> None:
        for new, tries in frames:
            for row in new:
                if row["bone"] in tries and thresholds[row["bone"]] is not None:
                    row["flag"] = _flag(tries[row["bone"]], thresholds[row["bone"]])
                if row["flag"] == "poor":  # one line per poor frame, what its CSV row says
                    threshold = thresholds[row["bone"]]
                    logger.warning("frame %d, bone %r: poor fit, objective %.4g %s", row["frame"], row["bone"],
                                   row["objective"], f"above the fallback threshold {threshold:.4g} after every "
                                   "search" if threshold is not None else "flagged by every search's fit quality")
        append_text(out, "".join(_line(r) for new, _ in frames for r in new))

    for i, frame in enumerate(pending, 1):
        # until a bone's threshold is known, that of its frames so far (none before the first: the fit's quality)
        limits = {name: threshold_from_floor(floors[name], least) if t is None and floors[name] else t
                  for name, t in thresholds.items()}
        new, tries = _track_frame(sequence, frame, history, renderer, narrow, views_narrow, limits)
        learn(new)
        rows.extend(new)
        held.append((new, tries))
        if all(t is not None for t in thresholds.values()) or i == len(pending):
            for name, t in thresholds.items():
                if t is None and floors[name]:
                    settle(name)  # a sequence shorter than FLOOR_FRAMES
            write(held)
            held = []
        history = _history(rows, sequence.bones)
        if progress is not None:
            progress(i, len(pending))
    order = {b.name: i for i, b in enumerate(sequence.bones)}
    rows.sort(key=lambda r: (r["frame"], order[r["bone"]]))
    advice = _advice(rows, thresholds)
    if advice:
        logger.warning("%s", advice)
    return TrackResult(rows, len(pending), len(done), time.perf_counter() - start, dict(thresholds), advice)


def _advice(rows, thresholds) -> str:
    """What to change when many of a bone's frames are poor (see `TrackResult.advice`)."""
    lines = []
    for name, threshold in thresholds.items():
        posed = [r for r in rows if r["bone"] == name and r["flag"] != "missing_frame"]
        poor = sum(r["flag"] == "poor" for r in posed)
        if threshold is None or poor <= POOR_FRACTION * len(posed):
            continue
        floor = float(np.median([r["objective"] for r in posed]))
        lines.append(f"{poor} of {len(posed)} frames poor for bone {name!r}: the model's floor on this sequence is "
                     f"{floor:.3g} (the median objective) and the fallback threshold {threshold:.3g}. If the poses "
                     "look right (drrreg track --overlay), raise tracking.fallback_threshold above the floor; if the "
                     "floor is high, use a finer mesh (drrreg mesh --subdivide for a faceted one); else check the "
                     "initial pose and widen tracking's search.")
    return "\n".join(lines)


# --------------------------------------------------------------------------
# the CSV
# --------------------------------------------------------------------------
def _pose(row) -> np.ndarray:
    return np.array([row[c] for c in POSE_COLUMNS], dtype=float).reshape(4, 4)


def _format(value) -> str:
    if isinstance(value, float):
        return "" if math.isnan(value) else repr(value)  # repr: the shortest text that reads back exactly
    return str(value)


def _line(row: dict) -> str:
    return ",".join(_format(row[c]) for c in COLUMNS) + "\n"


def _parse(fields: list[str], where: str) -> dict:
    if len(fields) != len(COLUMNS):
        raise ValueError(f"{where}: {len(fields)} values, expected {len(COLUMNS)}")
    row = dict(zip(COLUMNS, fields))
    try:
        out = {"frame": int(row["frame"]), "bone": row["bone"], "evaluations": int(row["evaluations"]),
               "flag": row["flag"]}
        out.update({c: float(row[c]) if row[c] else math.nan
                    for c in POSE_COLUMNS + DOF_COLUMNS + SE_COLUMNS + ["objective", "seconds"]})
    except ValueError as exc:
        raise ValueError(f"{where}: {exc}") from None
    if out["flag"] not in FLAGS:
        raise ValueError(f"{where}: unknown flag {out['flag']!r}; flags are {', '.join(FLAGS)}")
    return {c: out[c] for c in COLUMNS}


def _read_lines(path: Path, fix: str) -> tuple[list[str], str]:
    """Complete data lines of a track CSV, and the text after its last newline ("" if none), left off; `fix`
    says what to do with a file that is not one (an input to replace, an output to choose again)."""
    text = read_text(path, "track CSV")
    lines = text.split("\n")
    partial = lines.pop()  # a line cut by an interruption, or a whole one without its newline
    header = next(csv.reader([lines[0]])) if lines else []
    if header != COLUMNS:
        raise ValueError(f"{path} is not a drrreg track CSV (its first line should be the header "
                         f"{','.join(COLUMNS[:3])},...,flag): {fix}")
    return [line for line in lines[1:] if line], partial


def read_poses(path) -> list[dict]:
    """Rows of a track CSV, values parsed (empty pose columns as NaN).

    Raises
    ------
    ValueError
        If the file is not a track CSV or a line is malformed (naming the line).
    """
    path = Path(path)
    lines, last = _read_lines(path, "give drrreg track's output")
    rows = [_parse(fields, f"{path}, line {i}") for i, fields in enumerate(csv.reader(lines), 2)]
    if last:  # no newline at the end: a whole row (another tool's, an editor's) is read, a cut one left off
        try:
            rows.append(_parse(next(csv.reader([last])), ""))
        except ValueError:
            _log.warning("%s: its last line is incomplete (a run cut while writing it?) and is left out", path)
    return rows


def inputs_path(out) -> Path:
    """The hidden file beside a track CSV recording the inputs its rows were tracked from (`input_record`)."""
    out = Path(out)
    return out.with_name(f".{out.name}.inputs.json")


def _check_inputs(out: Path, sequence: Sequence, rows: list, inputs: dict) -> None:
    """Refuse to resume rows of `out` that other inputs (the sequence's settings, rig, meshes) produced."""
    try:
        kept = json.loads(inputs_path(out).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        kept = None
    if not isinstance(kept, dict):  # a CSV written before inputs were recorded, or copied without the record
        _log.warning("%s: no readable record of the inputs its %d row(s) were tracked from (%s): they are kept "
                     "unchecked", out, len(rows), inputs_path(out).name)
        return
    changed = changed_inputs(kept, inputs)
    if changed:
        raise InputError(f"{out}: its {len({r['frame'] for r in rows})} frame(s) were tracked from other inputs: "
                         f"{', '.join(changed)} of {sequence.path} changed since, and resuming would keep poses "
                         f"of the old ones; give a new --out file, or delete {out} to track again")


def _resume(out: Path, sequence: Sequence) -> list[dict]:
    """Complete frames already in `out`; writes the header to a new file, repairs a cut one.

    The sequence's `input_record` is kept beside `out` (`inputs_path`); rows from other inputs are refused.
    """
    inputs = input_record(sequence.path)
    if not out.exists() or out.stat().st_size == 0:
        out.parent.mkdir(parents=True, exist_ok=True)
        write_json(inputs_path(out), inputs)
        append_text(out, ",".join(COLUMNS) + "\n")
        return []
    lines, partial = _read_lines(out, "use another output file")
    rows = [_parse(fields, f"{out}, line {i}") for i, fields in enumerate(csv.reader(lines), 2)]
    names = {b.name for b in sequence.bones}
    foreign = sorted({r["bone"] for r in rows} - names) + sorted({r["frame"] for r in rows} - set(sequence.frames))
    if foreign:
        raise ValueError(f"{out} holds bones or frames that {sequence.path} does not have ({foreign[:5]}): it "
                         "belongs to another sequence; use another --out file, or delete it to start again")
    if rows:
        _check_inputs(out, sequence, rows, inputs)
    write_json(inputs_path(out), inputs)
    by_frame, duplicates = {}, 0
    for row, line in zip(rows, lines):
        entries = by_frame.setdefault(row["frame"], [])
        if any(r["bone"] == row["bone"] for r, _ in entries):
            duplicates += 1  # an earlier run's row of the same frame and bone is kept
            continue
        entries.append((row, line))
    if duplicates:
        _log.warning("%s: %d duplicated row(s) (the same frame and bone twice) dropped; the first of each is kept",
                     out, duplicates)
    complete = {f: entries for f, entries in by_frame.items() if {r["bone"] for r, _ in entries} == names}
    if partial or duplicates or len(complete) < len(by_frame):
        kept = [line for entries in complete.values() for _, line in entries]
        write_text(out, ",".join(COLUMNS) + "\n" + "".join(line + "\n" for line in kept))
    return [row for entries in complete.values() for row, _ in entries]


def write_poses(path, rows) -> Path:
    """Write rows (as `read_poses` gives them) as a track CSV, atomically."""
    return write_text(path, ",".join(COLUMNS) + "\n" + "".join(_line(r) for r in rows))


# --------------------------------------------------------------------------
# smoothing
# --------------------------------------------------------------------------
def smooth_poses(rows, pivots: dict, window: int = 5, degree: int = 2) -> list[dict]:
    """Temporal smoothing of each bone's poses: a local polynomial fit (Savitzky-Golay).

    For every frame ``f`` of a bone flagged ``ok`` or ``global_fallback``,
    the good frames ``f'`` with ``|f' - f| <= window // 2`` are fitted by
    least squares with a polynomial of `degree` in ``f' - f`` (of lower degree
    when there are too few of them), separately for

    * the rotation, as the rotation vectors of ``R_f^T R_f'`` (small, no
      wrap-around): the fit's value at ``f`` corrects ``R_f``;
    * the translation, as the pivot's position in the world.

    On evenly spaced frames this is the Savitzky-Golay filter; across missing
    or poor frames it stays a least-squares fit at the true frame offsets.
    Motion of polynomial `degree` (e.g. constant velocity and constant
    acceleration for 2) passes unchanged.  Rows of other frames are copied;
    ``objective``, ``evaluations`` and ``seconds`` keep the tracked values.

    Parameters
    ----------
    rows : list of dict
        As `track` or `read_poses` give them.
    pivots : dict[str, (3,) array]
        Centroid (mm, mesh frame) per bone, for the translations and the 6-DOF columns.
    window : int
        Odd number of frames, >= 3.
    degree : int
        Polynomial degree, 0 <= degree < window.
    """
    from scipy.spatial.transform import Rotation

    if isinstance(window, bool) or not isinstance(window, int) or window < 3 or window % 2 == 0:
        raise ValueError(f"the smoothing window must be an odd number of frames >= 3, got {plain(window)}")
    if isinstance(degree, bool) or not isinstance(degree, int) or not 0 <= degree < window:
        raise ValueError(f"the smoothing degree must be a whole number from 0 to window - 1, got {plain(degree)}")
    half = window // 2
    good = {}
    for row in rows:
        if row["flag"] in GOOD_FLAGS:
            good.setdefault(row["bone"], []).append((row["frame"], _pose(row)))
    out = []
    for row in rows:
        if row["flag"] not in GOOD_FLAGS:
            out.append(dict(row))
            continue
        frame, T = row["frame"], _pose(row)
        c = np.asarray(pivots[row["bone"]], dtype=float)
        near = [(f, P) for f, P in good[row["bone"]] if abs(f - frame) <= half]
        offsets = np.array([f - frame for f, _ in near], dtype=float)
        rotvecs = Rotation.from_matrix(np.stack([T[:3, :3].T @ P[:3, :3] for _, P in near])).as_rotvec()
        centres = np.stack([transform_points(P, c) for _, P in near])
        deg = min(degree, len(near) - 1)
        fit = np.polyfit(offsets, np.hstack([rotvecs, centres]), deg)[-1] if deg > 0 else np.hstack(
            [rotvecs, centres]).mean(axis=0)
        R = T[:3, :3] @ Rotation.from_rotvec(fit[:3]).as_matrix()
        pose = rigid(R, fit[3:] - R @ c)
        rotation, translation = pose_parameters(pose, "thesis", c)
        out.append({**row, **dict(zip(POSE_COLUMNS, pose.ravel().tolist())),
                    **dict(zip(DOF_COLUMNS, np.r_[rotation, translation].tolist()))})
    return out


# --------------------------------------------------------------------------
# overlays
# --------------------------------------------------------------------------
#: RGB of each flag's border on the contact sheet.
FLAG_COLOURS = {"ok": (90, 90, 90), "global_fallback": (255, 190, 0), "poor": (255, 40, 200),
                "missing_frame": (255, 40, 200)}


def _frame_overlay(sequence, frame, rows, view, renderer) -> tuple:
    """`drrreg.overlay.overlay_picture`'s arguments for one frame and view: its targets and the bones' renders."""
    fluoro = sequence.fluoroscopes[view]
    w, h = fluoro.image_size_px
    target_mask, image, outlines = np.zeros((h, w), bool), None, []
    for bone in sequence.bones:
        path = bone.frames[view].get(frame)
        try:
            target = _target(sequence, view, _read_frame_file(sequence.frame_type, path), None) if path else None
        except (FrameError, ValueError):
            target = None
        if target is not None:
            image = target.image if target.image is not None else image
            target_mask |= target.mask if target.mask is not None else False
            outlines += list(target.contours)
    posed = [(b.mesh, _pose(rows[b.name])) for b in sequence.bones
             if b.name in rows and rows[b.name]["flag"] != "missing_frame"]
    if not posed:
        return target_mask, None, image, outlines, None
    meshes, poses = zip(*posed)
    # coverage: its outline is sub-pixel smooth where a silhouette's is a staircase
    coverage = renderer.render(fluoro, list(meshes), poses[0] if len(poses) == 1 else np.stack(poses), "coverage")
    grey_only = image is not None and not target_mask.any()  # a radiograph: the model's outline over it, unfilled
    return target_mask, None if grey_only else coverage >= 0.5, image, outlines, outline_contours(coverage)


def _frame_caption(rows: dict, sequence, truth) -> tuple[str, list[str]]:
    """A frame's worst flag and the lines that describe it: flag, objective and (with `truth`) error per bone."""
    flag = max((r["flag"] for r in rows.values()), key=FLAGS.index)
    lines = []
    for bone in sequence.bones:
        row = rows.get(bone.name)
        if row is None:
            continue
        name = f"{bone.name}: " if len(sequence.bones) > 1 else ""
        if row["flag"] == "missing_frame":
            lines.append(f"{name}no pose")
            continue
        text = f"{name}objective {row['objective']:.3g}"
        true = (truth or {}).get((bone.name, row["frame"]))
        if true is not None:
            pose = _pose(row)
            pivot = np.asarray(bone.pivot_mm, dtype=float)
            mm = np.linalg.norm(transform_points(pose, pivot[None])[0] - transform_points(true, pivot[None])[0])
            text += f"; truth {geodesic_angle_deg(pose, true):.2f}° {mm:.2f} mm"
        lines.append(text)
    return flag, lines


#: The contact sheet's name in `write_overlays`' folder.
CONTACT_SHEET = "contact_sheet.png"


def write_overlays(sequence: Sequence, rows, out_dir, renderer, thumbnail_px: int = 192, truth=None) -> Path:
    """Overlay PNGs of every frame and view, and a contact sheet of them all.

    Writes ``frame_NNNNN_VIEW.png`` (`drrreg.overlay.overlay_picture`: target
    blue, tracked render red, overlap green, cropped to the bones, with the
    frame, view, flag, objective and a legend) and ``contact_sheet.png``:
    one cell per frame with its views' cropped panels side by side (each
    labelled with its view), captioned with the frame number, its worst flag
    and its objective (and its error against `truth`), framed in its flag's
    colour (`FLAG_COLOURS`: grey ok, amber global_fallback, magenta poor /
    missing_frame); the legend once at the top.

    Parameters
    ----------
    truth : dict, optional
        The true ``world_from_mesh`` of ``(bone name, frame number)`` keys, as
        `drrreg.evaluate.read_truth` reads a synthetic sequence's "truth" section.

    Returns
    -------
    Path of the contact sheet.
    """
    out = Path(out_dir)
    by_frame = {}
    for row in rows:
        by_frame.setdefault(row["frame"], {})[row["bone"]] = row
    cells = []
    for frame in sorted(by_frame):
        flag, caption = _frame_caption(by_frame[frame], sequence, truth)
        panels = []
        for view in sequence.fluoroscopes:
            args = _frame_overlay(sequence, frame, by_frame[frame], view, renderer)
            write_overlay(_overlay_path(out, frame, view), *args, title=f"frame {frame}, view {view}: {flag}",
                          notes=caption)
            panels.append((view, overlay_picture(*args, labels=False, min_size_px=thumbnail_px,
                                                 max_size_px=thumbnail_px, min_aspect=1.0).rgb))
        cells.append(SheetCell(panels, [f"frame {frame}: {flag}", *caption], FLAG_COLOURS[flag]))
    key = [(f"border: {flag}", FLAG_COLOURS[flag]) for flag in FLAGS[:3]]
    return write_png(out / CONTACT_SHEET, contact_sheet(cells, thumbnail_px, key=key))


def _overlay_path(out: Path, frame: int, view: str) -> Path:
    return out / f"frame_{frame:05d}_{view}.png"


def overlay_paths(sequence: Sequence, out_dir) -> list[Path]:
    """Every file `write_overlays` may write into `out_dir`: each frame's overlay per view, the contact sheet."""
    out = Path(out_dir)
    frames = [_overlay_path(out, f, view) for f in sequence.frames for view in sequence.fluoroscopes]
    return [*frames, out / CONTACT_SHEET]
