"""Scoring poses against known ones: the outputs of ``register``, ``track`` and ``batch`` against the truth.

Errors of a found pose ``F = world_from_mesh`` against the true one ``T``
(`pose_errors`):

``rotation_x_deg, rotation_y_deg, rotation_z_deg``
    The rotation that takes the true pose to the found one, ``T_R^-1 F_R``,
    as a rotation vector in the bone's own (mesh) frame: its components are
    the error rotations about the bone's x, y and z axes (the axes of
    `drrreg.uncertainty.pose_standard_errors`' ``rotation_bone_deg``).
``geodesic_deg``
    The angle of that rotation (`drrreg.pose.geodesic_angle_deg`): the
    convention-free rotation error.
``translation_x_mm, translation_y_mm, translation_z_mm``, ``translation_mm``
    Where the found pose puts the pivot minus where the true pose puts it,
    world frame, and its length.  The pivot is the bone model's centroid (the
    point whose displacement ``x_mm, y_mm, z_mm`` of a track CSV report)
    where the scene or sequence is at hand, else the mesh frame's origin.
``landmark_mm``
    The distance between where the two poses put a landmark (mesh frame,
    mm; the pivot unless one is given).

Pose tables (`read_pose_table`) are CSV files with a ``frame`` column, an
optional ``bone`` column and the pose either as the 4x4 ``T00 .. T33`` of a
track CSV (read from them when all are there) or as the track CSV's 6-DOF
columns ``alpha_deg, beta_deg, gamma_deg`` (thesis convention) and
``x_mm, y_mm, z_mm`` (the centroid's displacement), about each bone's
centroid.  A truth is such a table, or the ``truth`` of a scene file
(``{"world_from_mesh": 4x4}``, or ``{BONE: {"world_from_mesh": 4x4}}``) or of
a sequence file (``{BONE: [4x4 of frame 0, 1, ...]}`` or
``{BONE: {"frames": [...], "world_from_mesh": [...]}}``).

Examples
--------
>>> import numpy as np
>>> from drrreg.pose import world_from_mesh
>>> truth = world_from_mesh([0, 0, 0], [0, 0, 0])
>>> found = world_from_mesh([0, 0, 2], [1, 0, 0], "xyz")
>>> e = pose_errors(found, truth, pivot_mm=[0, 0, 0], landmark_mm=[0, 100, 0])
>>> [round(float(e[k]), 3) for k in ("rotation_z_deg", "geodesic_deg", "translation_mm", "landmark_mm")]
[2.0, 2.0, 1.0, 2.491]
"""

from __future__ import annotations

import csv
import io
import json
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from .errors import InputError
from .io.files import write_atomic, write_text
from .io.scene import load_scene
from .io.sequence import read_sequence
from .pose import check_rigid, geodesic_angle_deg, transform_points, world_from_mesh
from .track import DOF_COLUMNS, POSE_COLUMNS, read_poses

__all__ = ["ERROR_COLUMNS", "KEY_COLUMNS", "Evaluation", "FoundPoses", "pose_errors", "read_pose_table", "read_truth",
           "read_results", "evaluate", "summarise", "write_errors", "error_figure"]

logger = logging.getLogger(__name__)

#: The error columns of `pose_errors` and of the evaluation CSV, deg and mm.
ERROR_COLUMNS = ["rotation_x_deg", "rotation_y_deg", "rotation_z_deg", "geodesic_deg", "translation_x_mm",
                 "translation_y_mm", "translation_z_mm", "translation_mm", "landmark_mm"]
#: Columns of the evaluation CSV before the errors.
KEY_COLUMNS = ["source", "bone", "frame", "flag"]


def pose_errors(found, truth, pivot_mm=(0.0, 0.0, 0.0), landmark_mm=None) -> dict:
    """Errors of a found pose against the true one (see the module docstring).

    Parameters
    ----------
    found, truth : (4, 4) array_like
        ``world_from_mesh`` poses.
    pivot_mm : (3,) array_like
        Mesh-frame point whose displacement gives the translation errors (the centroid, usually).
    landmark_mm : (3,) array_like, optional
        Mesh-frame point of ``landmark_mm``; the pivot by default.

    Returns
    -------
    dict
        `ERROR_COLUMNS` -> float (deg, mm).
    """
    F, T = check_rigid(found, "found pose"), check_rigid(truth, "true pose")
    pivot = np.asarray(pivot_mm, dtype=float)
    landmark = pivot if landmark_mm is None else np.asarray(landmark_mm, dtype=float)
    rotation = np.degrees(Rotation.from_matrix(T[:3, :3].T @ F[:3, :3]).as_rotvec())
    translation = transform_points(F, pivot) - transform_points(T, pivot)
    landmark_error = np.linalg.norm(transform_points(F, landmark) - transform_points(T, landmark))
    values = [*rotation, geodesic_angle_deg(F, T), *translation, np.linalg.norm(translation), landmark_error]
    return dict(zip(ERROR_COLUMNS, map(float, values)))


# --------------------------------------------------------------------------
# reading poses
# --------------------------------------------------------------------------
def read_pose_table(path, pivots=None) -> dict:
    """The poses of a CSV table: ``{(bone, frame): world_from_mesh}``.

    Parameters
    ----------
    path : path
        CSV with ``frame``, optionally ``bone``, and the 4x4 columns ``T00 .. T33``
        or the 6-DOF columns (see the module docstring).
    pivots : dict[str, (3,) array_like] or (3,) array_like, optional
        Per bone (or for every bone), the centroid the 6-DOF columns rotate
        about; needed only for a table without the 4x4 columns.

    Returns
    -------
    dict
        ``(bone, frame) -> (4, 4) ndarray``; ``bone`` is None in a table without a bone column.

    Raises
    ------
    InputError
        A file that is missing or not such a table, naming the missing columns
        or the line at fault.
    """
    path = Path(path)
    try:
        lines = path.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: cannot read the pose table: {exc}") from None
    reader = csv.DictReader(lines)
    header = reader.fieldnames or []
    use_matrix = set(POSE_COLUMNS) <= set(header)
    needed = ["frame"] + ([] if use_matrix else DOF_COLUMNS)
    missing = [c for c in needed if c not in header]
    if missing:
        raise InputError(f"{path}: missing column(s) {', '.join(missing)}: a pose table has frame, optionally "
                         "bone, and alpha_deg, beta_deg, gamma_deg (thesis convention, deg), x_mm, y_mm, z_mm "
                         "(the centroid's displacement, mm), or the 4x4 columns T00..T33 of a track CSV")
    poses = {}
    for line, row in enumerate(reader, 2):
        where = f"{path}, line {line}"
        bone = row.get("bone") if "bone" in header else None
        try:
            frame = int(row["frame"])
            values = np.array([float(row[c]) if row[c] not in ("", None) else math.nan
                               for c in (POSE_COLUMNS if use_matrix else DOF_COLUMNS)])
        except (TypeError, ValueError) as exc:
            raise InputError(f"{where}: {exc}") from None
        if (bone, frame) in poses:
            raise InputError(f"{where}: frame {frame}{f' of bone {bone!r}' if bone else ''} is given twice")
        if not np.all(np.isfinite(values)):
            raise InputError(f"{where}: pose values must be finite numbers (a frame without a pose has no row)")
        try:
            if use_matrix:
                pose = check_rigid(values.reshape(4, 4), "T00..T33")
            else:
                pose = world_from_mesh(values[:3], values[3:], "thesis", _pivot(pivots, bone, path))
        except ValueError as exc:
            raise InputError(f"{where}: {exc}") from None
        poses[bone, frame] = pose
    return poses


def _pivot(pivots, bone, path) -> np.ndarray:
    if isinstance(pivots, dict):
        if bone is None and len(pivots) == 1:
            return np.asarray(next(iter(pivots.values())), dtype=float)
        if bone in pivots:
            return np.asarray(pivots[bone], dtype=float)
        raise InputError(f"{path}: bone {bone!r} is not one of {', '.join(map(str, pivots))}"
                         + (": add a bone column" if bone is None else ""))
    if pivots is None:
        raise InputError(f"{path}: 6-DOF pose columns rotate about the bone's centroid, which is unknown here: give "
                         "the scene or sequence file, or the 4x4 columns T00..T33")
    return np.asarray(pivots, dtype=float)


def _load_model_file(path: Path):
    """A scene or sequence file (its views have frames), parsed: its meshes loaded."""
    views = _read_json(path).get("views")
    sequence = isinstance(views, list) and any(isinstance(v, dict) and "frames" in v for v in views)
    return read_sequence(path) if sequence else load_scene(path)


def _read_json(path: Path) -> dict:
    try:
        doc = json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise InputError(f"{path}: file not found") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(f"{path}: not a readable JSON file: {exc}") from None
    if not isinstance(doc, dict):
        raise InputError(f"{path}: expected a JSON object")
    return doc


def _centroids(parsed) -> dict:
    """``{bone: centroid (mesh frame, mm)}`` of a parsed scene or sequence."""
    return {b.name: np.asarray(b.model.centroid_mm, dtype=float) for b in parsed.bones}


def read_truth(path, pivots=None, required: bool = True) -> dict | None:
    """The true poses of a pose table, a scene file or a sequence file: ``{(bone, frame): world_from_mesh}``.

    A scene's poses have frame None; a ``{"world_from_mesh": ...}`` truth is its first bone's (named
    ``"bone"`` in a scene of one mesh).  A sequence's list of poses is of frames 0, 1, ...

    Parameters
    ----------
    path : path
    pivots : dict or (3,) array_like, optional
        The centroids of a pose table's 6-DOF columns (see `read_pose_table`).
    required : bool
        Whether a scene or sequence file without a "truth" section is an
        error (otherwise None is returned).

    Raises
    ------
    InputError
        A file without a truth, or one that cannot be read (naming it and the key).
    """
    path = Path(path)
    if path.suffix.lower() == ".csv":
        return read_pose_table(path, pivots)
    doc = _read_json(path)
    truth = doc.get("truth")
    if truth is None and not required:
        return None
    if not isinstance(truth, dict) or not truth:
        raise InputError(f"{path}: no 'truth' section (the known poses): give a pose table (CSV) or a scene or "
                         "sequence file that has one")
    out = {}
    try:
        if "world_from_mesh" in truth:
            bones = doc.get("bones")
            name = bones[0].get("name", "bone") if isinstance(bones, list) and bones else "bone"
            return {(name, None): check_rigid(truth["world_from_mesh"], "truth.world_from_mesh")}
        for bone, spec in truth.items():
            if isinstance(spec, dict) and "frames" in spec:
                frames, poses = spec["frames"], spec.get("world_from_mesh")
            elif isinstance(spec, dict):
                frames, poses = [None], [spec.get("world_from_mesh")]
            else:
                frames, poses = range(len(spec)), spec
            if poses is None or len(frames) != len(poses):
                raise InputError(f"{path}: truth.{bone}: give 'frames' and as many 'world_from_mesh' poses")
            for frame, pose in zip(frames, poses):
                out[bone, None if frame is None else int(frame)] = check_rigid(pose, f"truth.{bone}")
    except (TypeError, ValueError) as exc:
        raise InputError(f"{path}: truth: {exc}") from None
    return out


@dataclass
class FoundPoses:
    """The poses of one output file (`read_results`).

    Attributes
    ----------
    source : str
        Its name (the file's stem).
    poses : dict
        ``(bone, frame) -> (4, 4) ndarray``, or None for a frame without a
        pose; bone None for a single-bone register result, frame None for a
        register result.
    flags : dict
        ``(bone, frame) -> flag`` of a track CSV's rows.
    inputs : Path or None
        The scene or sequence file it came from, where the output says.
    """

    source: str
    poses: dict
    flags: dict = field(default_factory=dict)
    inputs: Path | None = None


def read_results(path) -> list:
    """The poses of a ``register`` result (JSON), a ``track`` CSV or a ``batch`` output (``batch.json`` or its folder).

    Returns
    -------
    list[FoundPoses]
        One per output file (a batch has one per entry it finished).

    Raises
    ------
    InputError
        A file that is none of these.
    """
    path = Path(path)
    if path.is_dir():
        path = path / "batch.json"
    if path.suffix.lower() == ".csv":
        try:
            rows = read_poses(path)
        except (OSError, ValueError) as exc:
            raise InputError(f"{path}: {exc}") from None
        poses = {(r["bone"], r["frame"]): None if r["flag"] == "missing_frame" else
                 np.array([r[c] for c in POSE_COLUMNS]).reshape(4, 4) for r in rows}
        return [FoundPoses(path.stem, poses, {(r["bone"], r["frame"]): r["flag"] for r in rows})]
    doc = _read_json(path)
    if "entries" in doc and "manifest" in doc:
        found = []
        for entry in doc["entries"]:
            if entry.get("status") not in ("done", "kept"):
                logger.warning("%s: entry %s has status %r: not scored", path, entry.get("path"), entry.get("status"))
                continue
            (one,) = read_results(entry["out"])
            found.append(FoundPoses(Path(entry["out"]).stem, one.poses, one.flags, Path(entry["path"])))
        return found
    results = doc["bones"] if isinstance(doc.get("bones"), dict) else {None: doc} if "world_from_mesh" in doc else {}
    if not results:
        raise InputError(f"{path}: neither a register result (world_from_mesh), a batch.json nor a track CSV")
    try:
        poses = {(bone, None): check_rigid(r["world_from_mesh"], "world_from_mesh") for bone, r in results.items()}
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(f"{path}: {exc}") from None
    return [FoundPoses(path.stem, poses, {}, Path(doc["scene"]) if isinstance(doc.get("scene"), str) else None)]


# --------------------------------------------------------------------------
# scoring
# --------------------------------------------------------------------------
@dataclass
class Evaluation:
    """Outcome of `evaluate`.

    Attributes
    ----------
    rows : list[dict]
        One per scored pose: `KEY_COLUMNS` and `ERROR_COLUMNS`.
    missing : list[tuple]
        ``(source, bone, frame)`` with a truth but no pose (a track's missing frame, a pose not written).
    landmark : str
        What the pivot and landmark are, in words (the centroid of which file, or the origin).
    """

    rows: list
    missing: list
    landmark: str


def _match(poses: dict, truth: dict, where: str) -> list:
    """``[(bone, frame, found, true)]`` of the poses that have a truth, in order of bone and frame.

    One bone on each side is the same bone where one side has no name (a
    register result or a table without a bone column); two names that differ
    are refused.  A single pose of a bone (a scene's truth, a register
    result) matches whatever its frame.
    """
    pose_bones, truth_bones = {b for b, _ in poses}, {b for b, _ in truth}
    if len(pose_bones) == 1 and len(truth_bones) == 1:
        (bone,), (true_bone,) = pose_bones, truth_bones
        if None not in (bone, true_bone) and bone != true_bone:
            raise InputError(f"{where}: the results are of bone {bone!r} and the truth of bone {true_bone!r}: these "
                             "are different bones; give the truth of the same bone, or name the bone alike in both "
                             "files")
        truth = {(bone, f): t for (_, f), t in truth.items()}
    elif None in truth_bones:
        raise InputError(f"{where}: the results hold several bones ({', '.join(map(str, pose_bones))}): give the "
                         "truth a bone column")
    for bone in pose_bones:
        pose_frames = [f for b, f in poses if b == bone]
        truth_frames = [f for b, f in truth if b == bone]
        if len(truth_frames) == 1 and (truth_frames == [None] or pose_frames == [None]):
            true = truth.pop((bone, truth_frames[0]))
            truth.update({(bone, f): true for f in pose_frames})
    matched = [(b, f, p, truth[b, f]) for (b, f), p in poses.items() if (b, f) in truth]
    if not matched:
        raise InputError(f"{where}: no frame or bone of the results is in the truth (results: "
                         f"{sorted(poses, key=str)[:3]}..., truth: {sorted(truth, key=str)[:3]}...)")
    return sorted(matched, key=lambda m: (str(m[0]), -1 if m[1] is None else m[1]))


def evaluate(results, truth=None, landmark_mm=None, model=None) -> Evaluation:
    """Score the poses of `results` against `truth` (see the module docstring).

    Parameters
    ----------
    results : path
        A register result JSON, a track CSV, or a batch output (``batch.json`` or its folder).
    truth : path, optional
        A pose table, scene or sequence file with the true poses.  Without
        it each output is scored against the ``truth`` of the scene or
        sequence it came from (a register result or batch entry names it).
    landmark_mm : (3,) array_like, optional
        Mesh-frame point of the landmark error; default the model's centroid.
    model : path, optional
        Scene or sequence file whose bones give the centroids; default the
        truth file's, else the results' own input files, else none (the
        mesh frame's origin).

    Returns
    -------
    Evaluation
    """
    landmark = None if landmark_mm is None else np.asarray(landmark_mm, dtype=float)
    rows, missing, said, loaded = [], [], [], {}
    if model is not None:
        loaded[Path(model)] = (_centroids(_load_model_file(Path(model))), f"each bone's centroid from {model}")
    for found in read_results(results):
        source_file = next((Path(p) for p in (model, truth, found.inputs)
                            if p is not None and Path(p).suffix.lower() != ".csv"), None)
        if source_file not in loaded:
            loaded[source_file] = ({}, "the mesh frame's origin (no scene or sequence file at hand)")
            if source_file is not None:
                try:
                    loaded[source_file] = (_centroids(_load_model_file(source_file)),
                                           f"each bone's centroid from {source_file}")
                except InputError as exc:
                    loaded[source_file] = ({}, f"the mesh frame's origin ({source_file} does not load: {exc})")
        centroids, described = loaded[source_file]
        if described not in said:
            said.append(described)
        truth_file = truth if truth is not None else found.inputs
        if truth_file is None:
            raise InputError(f"{results}: give the truth (a pose table, scene or sequence file): a track CSV does "
                             "not say where it came from")
        true_poses = read_truth(truth_file, centroids or None)
        for bone, frame, pose, true in _match(found.poses, true_poses, str(results)):
            if pose is None:
                missing.append((found.source, bone, frame))
                continue
            pivot = centroids.get(bone, next(iter(centroids.values())) if len(centroids) == 1 else np.zeros(3))
            flag = found.flags.get((bone, frame), "")
            rows.append({"source": found.source, "bone": "" if bone is None else bone,
                         "frame": "" if frame is None else frame, "flag": flag,
                         **pose_errors(pose, true, pivot, landmark)})
    pivots = "; ".join(said)
    described = (f"pivot and landmark: {pivots}" if landmark is None else
                 f"pivot: {pivots}; landmark: [{', '.join(f'{v:g}' for v in landmark)}] mm (mesh frame, as given)")
    return Evaluation(rows, missing, described)


def summarise(rows) -> dict:
    """Median, 95th percentile and maximum of each error's magnitude: ``{column: {"median", "p95", "max"}}``.

    Signed per-DOF errors are summarised by their absolute values.
    """
    out = {}
    for column in ERROR_COLUMNS:
        values = np.abs([r[column] for r in rows], dtype=float)
        if len(values):
            out[column] = {"median": float(np.median(values)), "p95": float(np.percentile(values, 95)),
                           "max": float(values.max())}
    return out


def write_errors(path, rows) -> Path:
    """Write the evaluation rows as CSV (`KEY_COLUMNS`, `ERROR_COLUMNS`), atomically."""
    text = io.StringIO()
    writer = csv.DictWriter(text, KEY_COLUMNS + ERROR_COLUMNS, lineterminator="\n")
    writer.writeheader()
    writer.writerows({k: (repr(v) if isinstance(v, float) else v) for k, v in r.items()} for r in rows)
    return write_text(path, text.getvalue())


_DEG = [("rotation_x_deg", "about bone x"), ("rotation_y_deg", "about bone y"), ("rotation_z_deg", "about bone z"),
        ("geodesic_deg", "geodesic")]
_MM = [("translation_x_mm", "world x"), ("translation_y_mm", "world y"), ("translation_z_mm", "world z"),
       ("translation_mm", "|translation|"), ("landmark_mm", "landmark")]


def error_figure(path, rows, title: str = "") -> Path:
    """Draw the errors' magnitudes as a PNG: degrees and millimetres on separate axes.

    Parameters
    ----------
    path : path
        PNG file, written atomically.
    rows : list[dict]
        `Evaluation.rows`.  Where every row has a frame, each error is a line
        over the frames (one per output and bone); otherwise a box per error
        with every run as a point.
    title : str, optional

    Returns
    -------
    Path
    """
    from matplotlib.figure import Figure
    from matplotlib.ticker import MaxNLocator

    if not rows:
        raise InputError("no pose to draw: nothing was scored")
    framed = all(r["frame"] != "" for r in rows)
    fig = Figure(figsize=(11, 4.2), dpi=110, layout="constrained")
    axes = fig.subplots(1, 2)
    for ax, columns, unit in zip(axes, (_DEG, _MM), ("deg", "mm")):
        if framed:
            groups = sorted({(r["source"], r["bone"]) for r in rows})
            for column, label in columns:
                for source, bone in groups:
                    part = sorted((r for r in rows if (r["source"], r["bone"]) == (source, bone)),
                                  key=lambda r: r["frame"])
                    name = label if len(groups) == 1 else f"{label} ({'/'.join(x for x in (source, bone) if x)})"
                    ax.plot([r["frame"] for r in part], [abs(r[column]) for r in part], marker="o", markersize=3,
                            linewidth=1.2, label=name, linestyle="--" if column == "landmark_mm" else "-")
            ax.set_xlabel("frame", fontsize=11)
            ax.xaxis.set_major_locator(MaxNLocator(integer=True))
            ax.legend(fontsize=10, ncol=3 if len(ax.lines) <= 5 else 2, loc="upper center",
                      bbox_to_anchor=(0.5, -0.16), frameon=False)  # below: the lines stay visible
        else:
            data = [[abs(r[c]) for r in rows] for c, _ in columns]
            ax.boxplot(data, widths=0.5)
            for i, values in enumerate(data, 1):
                jitter = np.linspace(-0.12, 0.12, len(values)) if len(values) > 1 else [0.0]
                ax.plot(i + np.asarray(jitter), values, "o", markersize=4, alpha=0.6, color="tab:blue")
            ax.set_xticks(range(1, len(columns) + 1), [label for _, label in columns], fontsize=10, rotation=20)
        ax.set_ylabel(f"|error| ({unit})", fontsize=11)
        ax.set_title(f"rotation errors ({unit})" if unit == "deg" else f"translation errors ({unit})", fontsize=12)
        ax.tick_params(labelsize=10)
        ax.set_ylim(bottom=0)
        ax.grid(alpha=0.3)
    if title:
        fig.suptitle(title, fontsize=12)
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png")
    with write_atomic(path, "wb") as f:
        f.write(buffer.getvalue())
    return Path(path)
