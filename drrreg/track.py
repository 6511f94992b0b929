"""Tracking a bone (or several) through a whole fluoroscopy sequence.

Every frame k starts from a constant-velocity prediction of the pose, on
SE(3), from the last two tracked frames a < b::

    T_pred = T_b (T_a^-1 T_b)^s,    s = (k - b) / (b - a)

which is ``T_k-1 (T_k-2^-1 T_k-1)`` without gaps (a fractional power,
through the matrix logarithm, across missing frames), and runs a narrow local search around it (`TrackingSettings`:
+/-5 deg / mm, the local algorithm only, at full or half resolution).  When
the fit is poor (objective above ``fallback_threshold``) the frame is
registered again with the global search of the file's "search", "objective"
and "optimizer" sections, centred on the prediction.  The first frame is
predicted by the initial pose, the second by the first frame's pose.  Poses
flagged ``poor`` or missing do not feed the prediction.

The sequence file (JSON) is read by `drrreg.io.sequence` (its docstring has the
format); `load_sequence` builds the settings from it.

Output CSV, one row per frame and bone (`COLUMNS`): ``frame, bone``, the
4x4 ``world_from_mesh`` row by row (``T00 .. T33``), the 6-DOF pose in the
thesis convention about the mesh centroid (``alpha_deg, beta_deg, gamma_deg``
about X, Y, Z; ``x_mm, y_mm, z_mm``: the centroid's displacement), the final
``objective`` of the search that gave the pose (px^2 of ``contour_distance``
at that search's resolution, summed over the views), the ``evaluations`` and
``seconds`` of all searches of the frame, and ``flag``: ``ok`` (the narrow
search fits), ``global_fallback`` (the global search was needed and fits),
``poor`` (neither fits; the global search's pose is written) or
``missing_frame`` (no pose).  Each frame's rows are appended in one write,
flushed and fsync'ed: an interrupted run loses at most the frame in
progress, and a rerun skips the frames already in the file (their poses feed
the prediction), so it writes the same poses as an uninterrupted run.
"""

from __future__ import annotations

import csv
import logging
import math
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from . import objectives as obj
from .features import outline_contours
from .io.files import append_text, lock_file, read_text, write_text
from .io.images import read_mask, read_target_file, write_png
from .io.scene import SceneError
from .io.sequence import Bone, read_sequence
from .overlay import SheetCell, contact_sheet, overlay_picture, write_overlay
from .pose import geodesic_angle_deg, invert_rigid, pose_parameters, rigid, transform_points
from .registration import register, settings_from_options
from .targets import make_target

_log = logging.getLogger(__name__)

__all__ = ["COLUMNS", "POSE_COLUMNS", "DOF_COLUMNS", "FLAGS", "TrackingSettings", "Sequence", "TrackResult",
           "load_sequence", "predict_pose", "track", "read_poses", "write_poses", "smooth_poses",
           "write_overlays"]

FLAGS = ("ok", "global_fallback", "poor", "missing_frame")
GOOD_FLAGS = ("ok", "global_fallback")  # frames whose poses feed the prediction and the smoothing
POSE_COLUMNS = [f"T{i}{j}" for i in range(4) for j in range(4)]
DOF_COLUMNS = ["alpha_deg", "beta_deg", "gamma_deg", "x_mm", "y_mm", "z_mm"]
COLUMNS = ["frame", "bone", *POSE_COLUMNS, *DOF_COLUMNS, "objective", "evaluations", "seconds", "flag"]

#: Default fallback threshold per view, px^2 of contour_distance (a converged fit of whole-pixel masks gives ~0.1).
THRESHOLD_PER_VIEW = 0.25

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
        Objective above which the global search runs (px^2 of the tracking
        resolution for ``contour_distance``); None: 0.25 px^2 per view.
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
                raise ValueError(f"{name} must be a positive number, got {value!r}")
        for name, low in (("downsample", 1), ("max_evals", 1), ("mask_margin_px", 0)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                raise ValueError(f"{name} must be a whole number >= {low}, got {value!r}")
        if self.fallback_threshold is not None and not _positive_number(self.fallback_threshold):
            raise ValueError(f"fallback_threshold must be a positive number or null, got {self.fallback_threshold!r}")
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
    def threshold(self) -> float:
        """Objective above which a frame falls back to the global search."""
        t = self.tracking.fallback_threshold
        return THRESHOLD_PER_VIEW * len(self.fluoroscopes) if t is None else float(t)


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
    """

    rows: list
    computed: int
    resumed: int
    seconds: float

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
    if settings.local_algorithm is None:
        raise SceneError(f"{where}: optimizer.local: tracking needs a local algorithm (e.g. 'LN_BOBYQA')")
    if tracking.fallback_threshold is None and set(settings.refine_objective) != {"contour_distance"}:
        raise SceneError(f"{where}: tracking.fallback_threshold: give it for the objective "
                         f"{settings.refine_objective} (the default {THRESHOLD_PER_VIEW} px^2 per view is for "
                         "contour_distance)")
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


def _row(frame, bone: Bone, pose, objective, evaluations, seconds, flag) -> dict:
    row = {"frame": int(frame), "bone": bone.name}
    if pose is None:
        row.update({c: math.nan for c in POSE_COLUMNS + DOF_COLUMNS})
    else:
        row.update(zip(POSE_COLUMNS, np.asarray(pose, dtype=float).ravel().tolist()))
        rotation, translation = pose_parameters(pose, "thesis", bone.pivot_mm)
        row.update(zip(DOF_COLUMNS, np.r_[rotation, translation].tolist()))
    row.update(objective=float(objective), evaluations=int(evaluations), seconds=float(seconds), flag=flag)
    return row


def _track_frame(sequence, frame, history, renderer, narrow, views_narrow) -> list[dict]:
    """Rows of one frame, bone by bone."""
    factor = sequence.tracking.downsample
    predicted = {b.name: predict_pose(history[b.name], frame, b.initial_world_from_mesh) for b in sequence.bones}
    files_read, rows = {}, []
    for bone in sequence.bones:
        start = time.perf_counter()
        try:
            targets = _frame_targets(sequence, bone, frame, files_read, renderer, predicted)
        except FrameError as exc:
            logger.warning("frame %d, bone %r: %s; skipped (missing_frame)", frame, bone.name, exc)
            rows.append(_row(frame, bone, None, math.nan, 0, time.perf_counter() - start, "missing_frame"))
            continue
        guess = predicted[bone.name]
        # for grey images the other bones are drawn into the DRR, so their overlap is explained
        fixed = [(b.model, predicted[b.name]) for b in sequence.bones
                 if b is not bone] if sequence.frame_type == "image" else []
        result = register(bone.model, views_narrow, {n: t.downsampled(factor) for n, t in targets.items()}, guess,
                          bone.pivot_mm, narrow, renderer, fixed=fixed)
        evaluations, flag = result.evaluations, "ok"
        if result.objective > sequence.threshold:
            result = register(bone.model, sequence.fluoroscopes, targets, guess, bone.pivot_mm, sequence.settings,
                              renderer, fixed=fixed)
            evaluations += result.evaluations
            flag = "global_fallback" if result.objective <= sequence.threshold else "poor"
        predicted[bone.name] = result.world_from_mesh  # the other bones' masks use this frame's pose
        rows.append(_row(frame, bone, result.world_from_mesh, result.objective, evaluations,
                         time.perf_counter() - start, flag))
    return rows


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
        bones or frames).
    drrreg.errors.OutputError
        If another run is writing `out_csv` (`drrreg.io.files.lock_file`).
    """
    with lock_file(out_csv) as out:
        return _track(sequence, out, renderer, progress)


def _track(sequence: Sequence, out: Path, renderer, progress) -> TrackResult:
    start = time.perf_counter()
    rows = sorted(_resume(out, sequence), key=lambda r: r["frame"])
    history = {b.name: [] for b in sequence.bones}
    for row in rows:
        if row["flag"] in GOOD_FLAGS:
            history[row["bone"]].append((row["frame"], _pose(row)))
    done = {r["frame"] for r in rows}
    pending = [f for f in sequence.frames if f not in done]
    narrow = _narrow_settings(sequence)
    views_narrow = {n: f.downsampled(sequence.tracking.downsample) for n, f in sequence.fluoroscopes.items()}
    for i, frame in enumerate(pending, 1):
        new = _track_frame(sequence, frame, history, renderer, narrow, views_narrow)
        append_text(out, "".join(_line(r) for r in new))
        for row in new:
            if row["flag"] in GOOD_FLAGS:
                history[row["bone"]].append((frame, _pose(row)))
        rows.extend(new)
        if progress is not None:
            progress(i, len(pending))
    order = {b.name: i for i, b in enumerate(sequence.bones)}
    rows.sort(key=lambda r: (r["frame"], order[r["bone"]]))
    return TrackResult(rows, len(pending), len(done), time.perf_counter() - start)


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
                    for c in POSE_COLUMNS + DOF_COLUMNS + ["objective", "seconds"]})
    except ValueError as exc:
        raise ValueError(f"{where}: {exc}") from None
    if out["flag"] not in FLAGS:
        raise ValueError(f"{where}: unknown flag {out['flag']!r}; flags are {', '.join(FLAGS)}")
    return {c: out[c] for c in COLUMNS}


def _read_lines(path: Path) -> tuple[list[str], bool]:
    """Complete data lines of a track CSV, and whether an incomplete last line was left off."""
    text = read_text(path, "track CSV")
    lines = text.split("\n")
    partial = lines.pop() != ""  # text after the last newline: a line cut by an interruption
    header = next(csv.reader([lines[0]])) if lines else []
    if header != COLUMNS:
        raise ValueError(f"{path} is not a drrreg track CSV (its first line should be the header "
                         f"{','.join(COLUMNS[:3])},...,flag): use another output file")
    return [line for line in lines[1:] if line], partial


def read_poses(path) -> list[dict]:
    """Rows of a track CSV, values parsed (empty pose columns as NaN).

    Raises
    ------
    ValueError
        If the file is not a track CSV or a line is malformed (naming the line).
    """
    path = Path(path)
    lines, _ = _read_lines(path)
    return [_parse(fields, f"{path}, line {i}") for i, fields in enumerate(csv.reader(lines), 2)]


def _resume(out: Path, sequence: Sequence) -> list[dict]:
    """Complete frames already in `out`; writes the header to a new file, repairs a cut one."""
    if not out.exists() or out.stat().st_size == 0:
        out.parent.mkdir(parents=True, exist_ok=True)
        append_text(out, ",".join(COLUMNS) + "\n")
        return []
    lines, partial = _read_lines(out)
    rows = [_parse(fields, f"{out}, line {i}") for i, fields in enumerate(csv.reader(lines), 2)]
    names = {b.name for b in sequence.bones}
    foreign = sorted({r["bone"] for r in rows} - names) + sorted({r["frame"] for r in rows} - set(sequence.frames))
    if foreign:
        raise ValueError(f"{out} holds bones or frames that {sequence.path} does not have ({foreign[:5]}): it "
                         "belongs to another sequence; use another --out file, or delete it to start again")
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
        raise ValueError(f"the smoothing window must be an odd number of frames >= 3, got {window!r}")
    if isinstance(degree, bool) or not isinstance(degree, int) or not 0 <= degree < window:
        raise ValueError(f"the smoothing degree must be a whole number from 0 to window - 1, got {degree!r}")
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
            write_overlay(out / f"frame_{frame:05d}_{view}.png", *args, title=f"frame {frame}, view {view}: {flag}",
                          notes=caption)
            panels.append((view, overlay_picture(*args, labels=False, min_size_px=thumbnail_px,
                                                 max_size_px=thumbnail_px, min_aspect=1.0).rgb))
        cells.append(SheetCell(panels, [f"frame {frame}: {flag}", *caption], FLAG_COLOURS[flag]))
    key = [(f"border: {flag}", FLAG_COLOURS[flag]) for flag in FLAGS[:3]]
    return write_png(out / "contact_sheet.png", contact_sheet(cells, thumbnail_px, key=key))
