"""The thesis's idealised-environment study (thesis 3.3.1, Tables 4.1-4.6) in one call.

Protocol
--------
The five reference poses of Table 3.1 (``data/thesis_poses.csv``: SP1-SP3,
RGP1-RGP2, thesis convention, rotating about the mesh centroid) are applied to
a bone mesh centred at its centroid (as the thesis's centred point cloud).
Targets are rendered from the same mesh at the true pose ("idealised"):

* ``orthographic`` projection onto the XZ and YZ planes (``dual``) or XZ only
  (``single``), as the thesis, and its twin
* ``perspective``: a biplane (or single-plane) fluoroscope whose central rays
  cross at the world origin, along the same directions.

Both have the same pixel size at the isocentre.  Each case (pose, search range,
objective, planes, projection) is registered ``runs`` times (20): the
search box is +/-range (deg of rotation vector, mm) centred on the *true* pose,
and run ``i`` starts at a point drawn uniformly inside it with seed ``i``
(`drrreg.registration.register`'s ``start_x``).  Errors are
``found - true`` per DOF in the thesis convention (thesis eq. 12 takes their
absolute mean), and the geodesic rotation angle, which stays well
conditioned near a gimbal lock.

Objectives (`OBJECTIVES`): thesis "distances" (eq. 11) is drrreg ``distance``
refined with ``contour_distance``; "areas" (eq. 10) is ``iou`` refined with
``contour_iou``; "moments" (eqs. 3-9) is ``inertia`` with its centroid term,
refined with ``contour_inertia`` (the exact outline of the mesh: smooth where
rendered pixels are a staircase); "intensity" (the thesis's
suggested future term) is ``ncc`` on a DRR-like image (`drrreg.render.beer_lambert`,
log-converted back to line integrals).

Output folder
-------------
``runs.csv``
    One line per registration, appended atomically (one write, flush and
    fsync per line) as each finishes; runs already there are not redone.
``errors.csv``
    Per case and selection (all runs, the 3 with the lowest objective), the
    columns of ``data/thesis_errors.csv`` plus projection, evaluations,
    seconds and the geodesic error.
``report.md`` and ``figures/``
    The thesis's tables with its numbers beside drrreg's, error and
    convergence plots and overlays of the best run per pose.

The summary files are regenerated from the whole ``runs.csv`` at the end.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import math
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import asdict, dataclass, field, replace
from datetime import datetime, timezone
from multiprocessing import get_context
from pathlib import Path

import numpy as np

from .io.files import append_text, write_atomic, write_text

__all__ = [
    "DEFAULT_MESH",
    "THESIS_POSES",
    "THESIS_ERRORS",
    "OBJECTIVES",
    "PLANES",
    "PROJECTIONS",
    "RANGES",
    "StudySettings",
    "Case",
    "StudyResult",
    "read_thesis_poses",
    "read_thesis_errors",
    "thesis_cases",
    "euler_error_deg",
    "read_runs",
    "summarise",
    "run_study",
    "comparison_lines",
]

DATA_DIR = Path(__file__).resolve().parent.parent / "data"
DEFAULT_MESH = DATA_DIR / "humerus_phantom.stl"
THESIS_POSES = DATA_DIR / "thesis_poses.csv"
THESIS_ERRORS = DATA_DIR / "thesis_errors.csv"

DOFS = ("alpha", "beta", "gamma", "x", "y", "z")
UNITS = ("deg", "deg", "deg", "mm", "mm", "mm")
IN_PLANE = ("beta", "x", "z")  # of the XZ view (thesis 3.4)
OUT_OF_PLANE = ("alpha", "gamma", "y")


@dataclass(frozen=True, eq=False)
class Objective:
    """How the study registers with one of the thesis's objectives.

    Attributes
    ----------
    thesis_name : str
        The name in the thesis's tables ("intensity" is not in them).
    target : {"mask", "image"}
        A silhouette target, or a DRR-like grey image.
    search, refine : dict[str, float]
        drrreg objective weights of the global search and of the refinement.
    options : dict
        Further `drrreg.registration.RegistrationSettings` of its runs.
    """

    thesis_name: str
    target: str
    search: dict
    refine: dict
    options: dict


_SMOOTH = {"antialias": True}  # area terms need sub-pixel (multisampled) coverage to refine
OBJECTIVES = {
    # cheap evaluations (binary renders, exact contours): a larger local budget, and one restart when the
    # residual exceeds 0.005 px^2 (an RMS outline distance of 0.05 px per view; a fit in the basin of the
    # truth leaves less in the idealised environment)
    "distance": Objective("distances", "mask", {"distance": 1.0}, {"contour_distance": 1.0},
                          {"local_max_evals": 150, "restarts": 1, "restart_threshold": 0.005}),
    # searched on rendered pixels, refined on the exact outline (smooth at sub-pixel scale); one restart
    # above twice the residual of a fit in the basin of the truth (1 - IoU ~ 0.002, moments ~ 1e-5).
    # 1 - IoU has a kink at its minimum (it grows as |outline offset|): BOBYQA's trust region shrinks
    # fast there, and a step tolerance of 1e-3 stopped it up to 0.05 deg short along the flattest direction.
    "area": Objective("areas", "mask", {"iou": 1.0}, {"contour_iou": 1.0},
                      {**_SMOOTH, "restarts": 1, "restart_threshold": 0.005, "local_max_evals": 150,
                       "xtol_deg": 1e-4, "xtol_mm": 1e-4}),
    # The moments have other minima, 3 to 200 times above the truth's basin, where up to 40% of the global
    # searches end (SP1, SP2, RGP2 orthographic: the report's "Other minima"); a restart leaves those above
    # the threshold, and five make a run that ends there rare (0.4^6 = 0.4%) at the cost of the runs that
    # need them only.
    "inertia": Objective("moments", "mask", {"inertia": 1.0}, {"contour_inertia": 1.0},
                         {**_SMOOTH, "restarts": 5, "restart_threshold": 3e-5}),
    # 1 - NCC of line integrals is ~1e-7 at the truth: restart above 1e-5
    "ncc": Objective("intensity", "image", {"ncc": 1.0}, {"ncc": 1.0},
                     {"local_max_evals": 100, "restarts": 1, "restart_threshold": 1e-5}),
}
"""Study objective name -> `Objective`."""

PLANES = {"dual": ("XZ", "YZ"), "single": ("XZ",)}
PROJECTIONS = ("orthographic", "perspective")
RANGES = (5.0, 20.0)
FINE_TARGET_PX = 4096  # the default supersampled render of a mask target (GL's size limit is 8192 or more)
SINGLE_PLANE_OBJECTIVES = ("distance",)  # the thesis ran single plane with distances only (4.1.3)

#: (planes, range, selection) -> thesis table.
THESIS_TABLES = {("dual", 5.0, "all"): "4.1", ("dual", 5.0, "best3"): "4.2", ("dual", 20.0, "all"): "4.3",
                 ("dual", 20.0, "best3"): "4.4", ("single", 5.0, "all"): "4.5", ("single", 20.0, "all"): "4.6"}


@dataclass(frozen=True)
class StudySettings:
    """Images and optimiser budgets of the study (everything but which cases run).

    Attributes
    ----------
    model_faces : int or None
        Decimate the mesh to about this many faces (None: as given); the
        renders' cost grows with the faces on a CPU GL.
    image_size_px : int
        Side of the square images.
    field_of_view_mm : float
        Image side at the isocentre, mm (512 px at 0.82 mm in the prototype);
        the pixel size is ``field_of_view_mm / image_size_px``.
    target_supersample : int or None
        Mask targets are rendered this many times finer and block-averaged,
        so that their outline is sub-pixel accurate; None: as many times as
        keep that render within 4096 px (16 at 256 px: the error that the
        outline's extraction leaves in a fit is 3-4 times smaller than at 8).
    source_to_image_mm, source_to_isocentre_mm : float
        Geometry of the perspective fluoroscope.
    mu_per_mm : float
        Attenuation of the DRR-like image target of ``ncc``.
    global_max_evals : dict[float, int]
        Budget of the global search per search range (a box 4 times narrower
        needs fewer evaluations).
    local_max_evals, coarse_size_px, global_faces, restarts
        `drrreg.registration.RegistrationSettings` of every run (with the
        `Objective` options of its objective).
    """

    model_faces: int | None = 2500
    image_size_px: int = 256
    field_of_view_mm: float = 420.0
    target_supersample: int | None = None
    source_to_image_mm: float = 1000.0
    source_to_isocentre_mm: float = 700.0
    mu_per_mm: float = 0.05
    global_max_evals: dict = field(default_factory=lambda: {5.0: 200, 20.0: 400})
    local_max_evals: int = 80
    coarse_size_px: int = 64
    global_faces: int = 1000
    restarts: int = 0

    def __post_init__(self):
        if int(self.image_size_px) != self.image_size_px or not 32 <= self.image_size_px <= 4096:
            raise ValueError(f"image_size_px must be a whole number of pixels in [32, 4096], "
                             f"got {self.image_size_px!r}")
        if self.target_supersample is None:
            object.__setattr__(self, "target_supersample", max(1, FINE_TARGET_PX // int(self.image_size_px)))
        if not self.field_of_view_mm > 0:
            raise ValueError(f"field_of_view_mm must be positive, got {self.field_of_view_mm!r}")
        if int(self.target_supersample) != self.target_supersample or self.target_supersample < 1:
            raise ValueError(f"target_supersample must be a positive integer, got {self.target_supersample!r}")
        missing = [r for r in RANGES if r not in self.global_max_evals]
        if missing:
            raise ValueError(f"global_max_evals needs a budget for every range, missing {missing}")

    @property
    def pixel_mm(self) -> float:
        """Pixel size at the isocentre, mm."""
        return self.field_of_view_mm / self.image_size_px

    def registration(self, objective: str, range_deg_mm: float, seed: int):
        """`RegistrationSettings` of one run."""
        from .registration import RegistrationSettings

        spec = OBJECTIVES[objective]
        options = {"global_max_evals": self.global_max_evals[float(range_deg_mm)],
                   "local_max_evals": self.local_max_evals, "coarse_size_px": self.coarse_size_px,
                   "global_faces": self.global_faces, "restarts": self.restarts, **spec.options}
        return RegistrationSettings(
            rotation_range_deg=range_deg_mm, translation_range_mm=range_deg_mm, objective=dict(spec.search),
            refine_objective=dict(spec.refine), seed=seed, convention="thesis", **options)


@dataclass(frozen=True, order=True)
class Case:
    """One row of the thesis's tables: a pose registered from many starts."""

    projection: str
    planes: str
    objective: str
    range_deg_mm: float
    pose: str


# --------------------------------------------------------------------------
# reference data
# --------------------------------------------------------------------------
def _read_csv(path) -> list[dict]:
    path = Path(path)
    with path.open(newline="") as f:
        return list(csv.DictReader(line for line in f if line.strip() and not line.startswith("#")))


def read_thesis_poses(path=THESIS_POSES) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Table 3.1: pose name -> (rotation (alpha, beta, gamma) deg, translation (x, y, z) mm)."""
    poses = {}
    for row in _read_csv(path):
        try:
            rotation = np.array([float(row[f"{d}_deg"]) for d in DOFS[:3]])
            translation = np.array([float(row[f"{d}_mm"]) for d in DOFS[3:]])
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"{path}: pose {row.get('pose')!r}: bad or missing value ({exc})") from None
        poses[row["pose"]] = (rotation, translation)
    return poses


def read_thesis_errors(path=THESIS_ERRORS) -> dict[tuple, dict]:
    """Tables 4.1-4.6: (objective, range, planes, runs, pose) -> {column: float or None}."""
    out = {}
    for row in _read_csv(path):
        key = (row["objective"], float(row["range_deg_mm"]), row["planes"], row["runs"], row["pose"])
        out[key] = {k: (float(v) if v not in ("", None) else None) for k, v in row.items()
                    if k.startswith(("d_", "sd_"))} | {"table": row["table"]}
    return out


# --------------------------------------------------------------------------
# cases
# --------------------------------------------------------------------------
def _name(value) -> str:
    return f"{value:g}" if isinstance(value, float) else repr(value)


def _pick(given, known, what: str) -> list:
    if given is None:
        return list(known)
    given = list(given)
    unknown = [g for g in given if g not in known]
    if unknown:
        raise ValueError(f"unknown {what} {', '.join(map(_name, unknown))}: use {', '.join(map(_name, known))}")
    if not given:
        raise ValueError(f"no {what} selected")
    return list(dict.fromkeys(given))


def thesis_cases(poses=None, ranges=None, objectives=None, planes=None, projections=None) -> list[Case]:
    """The study's cases, optionally filtered.

    Parameters
    ----------
    poses, ranges, objectives, planes, projections : sequences, optional
        Keep only these (default: all).  Without `objectives`, dual plane runs
        every objective and single plane ``distance`` only, as the thesis.

    Raises
    ------
    ValueError
        An unknown name or range, or a selection without cases.
    """
    known_poses = list(read_thesis_poses())
    try:
        range_values = None if ranges is None else [float(r) for r in ranges]
    except (TypeError, ValueError):
        raise ValueError(f"ranges must be numbers (deg and mm), got {list(ranges)!r}") from None
    pose_list = _pick(poses, known_poses, "pose(s)")
    range_list = _pick(range_values, RANGES, "range(s)")
    planes_list = _pick(planes, list(PLANES), "planes")
    projection_list = _pick(projections, PROJECTIONS, "projection(s)")
    objective_list = None if objectives is None else _pick(objectives, list(OBJECTIVES), "objective(s)")
    cases = []
    for projection in projection_list:
        for plane in planes_list:
            names = objective_list or (list(OBJECTIVES) if plane == "dual" else list(SINGLE_PLANE_OBJECTIVES))
            cases += [Case(projection, plane, o, r, p) for o in names for r in range_list for p in pose_list]
    if not cases:
        raise ValueError("the selection has no case")
    return cases


# --------------------------------------------------------------------------
# errors
# --------------------------------------------------------------------------
def _wrap_deg(a):
    return (np.asarray(a, dtype=float) + 180.0) % 360.0 - 180.0


def euler_error_deg(found_deg, true_deg) -> np.ndarray:
    """Signed error ``found - true`` of thesis angles (alpha, beta, gamma), deg.

    A rotation has two triplets in the thesis convention, ``(a, b, c)`` and
    ``(a + 180, b + 180, 180 - c)``; the one nearer the truth is compared, and
    differences are wrapped into [-180, 180).
    """
    found = np.asarray(found_deg, dtype=float)
    other = found + np.array([180.0, 180.0, 0.0])
    other[2] = 180.0 - found[2]
    errors = [_wrap_deg(f - np.asarray(true_deg, dtype=float)) for f in (found, other)]
    return min(errors, key=lambda e: float(np.abs(e).sum()))


# --------------------------------------------------------------------------
# runs.csv
# --------------------------------------------------------------------------
ERR = [f"e_{d}_{u}" for d, u in zip(DOFS, UNITS)]
FOUND = [f"{d}_{u}" for d, u in zip(DOFS, UNITS)]
RUN_COLUMNS = (["setup", "projection", "planes", "objective", "range_deg_mm", "pose", "seed", "search_objective",
                "refine_objective", "start_x"] + FOUND + ERR
               + ["geodesic_deg", "objective_value", "evaluations", "restarts", "attempts", "seconds", "cpu_seconds",
                  "stage_evals", "history", "finished_utc"])
_NUMERIC = set(FOUND + ERR + ["range_deg_mm", "geodesic_deg", "objective_value", "seconds", "cpu_seconds"])
_INTEGER = {"seed", "evaluations", "restarts"}


def _run_line(row: dict) -> str:
    buf = io.StringIO()
    csv.writer(buf, lineterminator="\n").writerow([row[c] for c in RUN_COLUMNS])
    return buf.getvalue()


def _corrupt(path, lineno, why) -> ValueError:
    return ValueError(f"{path}, line {lineno}: {why}; delete that line (or the file) and run again to recompute it")


def _parse_run(path, lineno: int, fields: list, pose_names) -> dict:
    if len(fields) != len(RUN_COLUMNS):
        raise _corrupt(path, lineno, f"{len(fields)} fields instead of {len(RUN_COLUMNS)} (an interrupted write?)")
    row = dict(zip(RUN_COLUMNS, fields))
    try:
        for c in _NUMERIC:
            row[c] = float(row[c])
            if not math.isfinite(row[c]):
                raise ValueError(f"{c} is not finite")
        for c in _INTEGER:
            row[c] = int(row[c])
    except ValueError as exc:
        raise _corrupt(path, lineno, f"bad number ({exc})") from None
    checks = (("projection", PROJECTIONS), ("planes", PLANES), ("objective", OBJECTIVES), ("pose", pose_names))
    for column, known in checks:
        if row[column] not in known:
            raise _corrupt(path, lineno, f"unknown {column} {row[column]!r}")
    return row


def read_runs(path, pose_names=None) -> list[dict]:
    """The runs of a study's ``runs.csv`` (numbers converted); [] if there is no file.

    Raises
    ------
    ValueError
        A wrong header or a malformed line (the message names the line).
    """
    path = Path(path)
    if not path.exists():
        return []
    pose_names = list(read_thesis_poses()) if pose_names is None else pose_names
    with path.open(newline="") as f:
        reader = csv.reader(f)
        header = next(reader, None)
        if header is None:
            return []
        if header != RUN_COLUMNS:
            raise ValueError(f"{path}: the header is not that of a drrreg study's runs.csv "
                             f"(expected {','.join(RUN_COLUMNS[:4])},...); use another --out folder")
        rows = []
        try:
            for fields in reader:
                rows.append(_parse_run(path, reader.line_num, fields, pose_names))
        except csv.Error as exc:
            raise _corrupt(path, reader.line_num, f"unreadable CSV ({exc})") from None
    return rows


# --------------------------------------------------------------------------
# one registration
# --------------------------------------------------------------------------
def _finer(view, factor: int):
    """The same view with pixels `factor` times smaller (inverse of ``downsampled``)."""
    su, sv = view.pixel_spacing_mm
    w, h = view.image_size_px
    return replace(view, pixel_spacing_mm=(su / factor, sv / factor), image_size_px=(w * factor, h * factor),
                   principal_point_px=None)


def study_views(projection: str, planes: str, settings: StudySettings) -> dict:
    """The fluoroscopes of a case: views named "XZ" (along +Y) and "YZ" (along -X)."""
    from .fluoroscope import biplane, orthographic_views, single_plane

    size = (settings.image_size_px, settings.image_size_px)
    names = PLANES[planes]
    if projection == "orthographic":
        return orthographic_views(names, settings.pixel_mm, size)
    spacing = settings.pixel_mm * settings.source_to_image_mm / settings.source_to_isocentre_mm
    geometry = (settings.source_to_image_mm, settings.source_to_isocentre_mm, spacing, size)
    if len(names) == 1:
        return single_plane(*geometry, name=names[0])
    return biplane(*geometry, names=names)


def study_mesh(path, faces: int | None = None):
    """The study's bone model, centred at its centroid (the thesis's centred model).

    The mesh of `path`, decimated to about `faces` faces if it has more, then
    moved so that its centroid is the origin.  Targets and registrations use
    this same model, as the thesis's idealised environment.
    """
    from .mesh import levels_of_detail, load_mesh, mesh_centroid

    mesh = load_mesh(path)
    if faces is not None:
        mesh = levels_of_detail(mesh, [faces], name=Path(path).name)[0].copy()
    mesh.apply_translation(-mesh_centroid(mesh))
    return mesh


def _history_samples(history, points: int = 32) -> str:
    h = np.asarray(history, dtype=float)
    if len(h) == 0:
        return ""
    idx = np.unique(np.round(np.geomspace(1, len(h), points)).astype(int)) - 1
    return " ".join(f"{i + 1}:{h[i]:.6g}" for i in idx)


def _attempts_text(attempts) -> str:
    """``value:x1,...,x6`` per attempt, space separated (x: search coordinates about the truth)."""
    return " ".join(f"{a['objective']:.6g}:" + ",".join(f"{v:.4f}" for v in a["x"]) for a in attempts)


def _attempts(text: str) -> list[tuple[float, np.ndarray]]:
    """(final objective, search coordinates) per attempt of a run, from its ``attempts`` field."""
    pairs = [a.split(":") for a in text.split()]
    return [(float(v), np.array([float(c) for c in x.split(",")])) for v, x in pairs]


def _weights_text(weights: dict) -> str:
    return "+".join(weights)


class _Worker:
    """What one process needs to run registrations: the mesh, a renderer, cached targets."""

    def __init__(self, mesh_path, settings: StudySettings, setup: str, platform=None, renderer=None):
        from .render import Renderer

        self.mesh = study_mesh(mesh_path, settings.model_faces)
        self.settings, self.setup_id = settings, setup
        self.poses = read_thesis_poses()
        self.renderer = renderer if renderer is not None else Renderer(platform)
        self._cache = {}

    def truth(self, pose: str) -> np.ndarray:
        from .pose import world_from_mesh

        rotation, translation = self.poses[pose]
        return world_from_mesh(rotation, translation, "thesis")

    def targets(self, case: Case):
        """(views, targets) of a case, made once per process."""
        from .targets import make_target
        from .render import beer_lambert

        kind = OBJECTIVES[case.objective].target
        key = (case.projection, case.planes, case.pose, kind)
        if key not in self._cache:
            views = study_views(case.projection, case.planes, self.settings)
            truth, factor = self.truth(case.pose), self.settings.target_supersample
            targets = {}
            for name, view in views.items():
                if kind == "image":
                    path_length = self.renderer.render(view, self.mesh, truth, "path_length")
                    image = beer_lambert(path_length, self.settings.mu_per_mm)
                    # log conversion back to line integrals: NCC is linear, exp(-mu L) is not
                    targets[name] = make_target(view.image_size_px, image=-np.log(image), polarity="bright")
                else:
                    fine = _finer(view, factor)
                    coverage = self.renderer.render(fine, self.mesh, truth, "coverage")
                    targets[name] = make_target(fine.image_size_px, mask=coverage).downsampled(factor)
            self._cache[key] = (views, targets)
        return self._cache[key]

    def run(self, case: Case, seed: int) -> dict:
        """Register one case from the start of `seed`; the runs.csv row."""
        from .pose import geodesic_angle_deg
        from .registration import register

        views, targets = self.targets(case)
        truth = self.truth(case.pose)
        settings = self.settings.registration(case.objective, case.range_deg_mm, seed)
        start = np.random.default_rng(seed).uniform(-1.0, 1.0, 6) * settings.bounds
        t0, cpu0 = time.perf_counter(), time.process_time()
        result = register(self.mesh, views, targets, truth, np.zeros(3), settings, self.renderer, start_x=start)
        seconds, cpu_seconds = time.perf_counter() - t0, time.process_time() - cpu0
        true_rotation, true_translation = self.poses[case.pose]
        errors = np.r_[euler_error_deg(result.rotation_deg, true_rotation), result.translation_mm - true_translation]
        row = {"setup": self.setup_id, "projection": case.projection, "planes": case.planes,
               "objective": case.objective, "range_deg_mm": float(case.range_deg_mm), "pose": case.pose, "seed": seed,
               "search_objective": _weights_text(settings.objective),
               "refine_objective": _weights_text(settings.refine_objective),
               "start_x": " ".join(f"{v:.4f}" for v in start),
               "geodesic_deg": geodesic_angle_deg(result.world_from_mesh, truth),
               "objective_value": result.objective, "evaluations": result.evaluations, "restarts": result.restarts,
               "attempts": _attempts_text(result.attempts),
               "seconds": round(seconds, 3), "cpu_seconds": round(cpu_seconds, 3),
               "stage_evals": " ".join(str(s["evaluations"]) for s in result.stages),
               "history": _history_samples(result.history),
               "finished_utc": datetime.now(timezone.utc).isoformat(timespec="seconds")}
        row.update(zip(FOUND, np.r_[result.rotation_deg, result.translation_mm].tolist()))
        row.update(zip(ERR, errors.tolist()))
        return row


_WORKER: _Worker | None = None


def _init_worker(mesh_path, settings, setup, platform) -> None:
    global _WORKER
    _WORKER = _Worker(mesh_path, settings, setup, platform)


def _run_job(job) -> dict:
    return _WORKER.run(*job)


# --------------------------------------------------------------------------
# summaries
# --------------------------------------------------------------------------
def _mean_sd(values) -> tuple[float, float]:
    v = np.asarray(values, dtype=float)
    return float(v.mean()), float(v.std(ddof=1)) if len(v) > 1 else 0.0


def _case_of(row: dict) -> Case:
    return Case(row["projection"], row["planes"], row["objective"], row["range_deg_mm"], row["pose"])


ERROR_COLUMNS = (["table", "objective", "range_deg_mm", "planes", "runs", "pose"]
                 + [c for d, u in zip(DOFS, UNITS) for c in (f"d_{d}_{u}", f"sd_{d}")]
                 + ["projection", "evaluations", "seconds", "geodesic_deg", "sd_geodesic", "n_runs",
                    "search_objective", "refine_objective", "study_objective"])


def summarise(runs: list[dict]) -> list[dict]:
    """errors.csv rows: per case, all runs and the 3 with the lowest objective value.

    Means and sample standard deviations of ``|error|`` per DOF (thesis eq. 12),
    of the geodesic rotation error, evaluations and seconds.
    """
    groups: dict[Case, list] = {}
    for row in runs:
        groups.setdefault(_case_of(row), []).append(row)
    out = []
    for case in sorted(groups, key=_case_order):
        rows = sorted(groups[case], key=lambda r: r["seed"])
        best = sorted(rows, key=lambda r: r["objective_value"])[:3]
        for selection, part in (("all", rows), ("best3", best)):
            if selection == "best3" and len(rows) <= 3:
                continue
            entry = {"table": THESIS_TABLES.get((case.planes, case.range_deg_mm, selection), ""),
                     "objective": OBJECTIVES[case.objective].thesis_name, "range_deg_mm": f"{case.range_deg_mm:g}",
                     "planes": case.planes, "runs": f"all{len(rows)}" if selection == "all" else "best3",
                     "pose": case.pose, "projection": case.projection, "n_runs": len(part),
                     "search_objective": part[0]["search_objective"], "refine_objective": part[0]["refine_objective"],
                     "study_objective": case.objective}
            for d, u in zip(DOFS, UNITS):
                entry[f"d_{d}_{u}"], entry[f"sd_{d}"] = _mean_sd([abs(r[f"e_{d}_{u}"]) for r in part])
            entry["geodesic_deg"], entry["sd_geodesic"] = _mean_sd([r["geodesic_deg"] for r in part])
            entry["evaluations"] = float(np.mean([r["evaluations"] for r in part]))
            entry["seconds"] = float(np.mean([r["seconds"] for r in part]))
            out.append(entry)
    return out


def _case_order(case: Case) -> tuple:
    return (list(PLANES).index(case.planes), case.range_deg_mm, list(OBJECTIVES).index(case.objective),
            case.pose, PROJECTIONS.index(case.projection))


def _write_csv_atomic(path: Path, columns, rows) -> None:
    with write_atomic(path, newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(columns), lineterminator="\n")
        writer.writeheader()
        for row in rows:
            writer.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in row.items()})


def comparison_lines(summary: list[dict], thesis: dict) -> list[str]:
    """Text lines: drrreg's mean |error| per DOF beside the thesis's, per case (all runs)."""
    head = f"{'table':5} {'objective':10} {'range':>5} {'planes':6} {'projection':12} {'pose':5} {'source':7} " \
           + " ".join(f"{'d' + d:>7}" for d in DOFS) + f" {'geodesic':>8}"
    lines = [head]
    for row in summary:
        if not row["runs"].startswith("all"):
            continue
        ours = [row[f"d_{d}_{u}"] for d, u in zip(DOFS, UNITS)]
        prefix = (f"{row['table'] or '-':5} {row['objective']:10} {row['range_deg_mm']:>5} {row['planes']:6} "
                  f"{row['projection']:12} {row['pose']:5}")
        lines.append(f"{prefix} {'drrreg':7} " + " ".join(f"{v:7.3f}" for v in ours) + f" {row['geodesic_deg']:8.3f}")
        ref = _thesis_row(thesis, row)
        if ref is not None:
            lines.append(f"{prefix} {'thesis':7} " + " ".join(
                f"{'':>7}" if ref[f'd_{d}_{u}'] is None else f"{ref[f'd_{d}_{u}']:7.2f}" for d, u in zip(DOFS, UNITS)))
    return lines


def _thesis_row(thesis: dict, row: dict):
    runs = "all20" if row["runs"].startswith("all") else row["runs"]
    return thesis.get((row["objective"], float(row["range_deg_mm"]), row["planes"], runs, row["pose"]))


# --------------------------------------------------------------------------
# the study
# --------------------------------------------------------------------------
@dataclass
class StudyResult:
    """What `run_study` did.

    Attributes
    ----------
    out : Path
        The output folder.
    computed, skipped : int
        Runs computed now, and runs found done in ``runs.csv``.
    wall_seconds : float
        Wall time of the registrations of this call.
    summary : list of dict
        The rows of ``errors.csv``.
    """

    out: Path
    computed: int
    skipped: int
    wall_seconds: float
    summary: list


def _setup_id(mesh, settings: StudySettings) -> str:
    digest = hashlib.sha1()
    digest.update(np.ascontiguousarray(mesh.vertices, dtype=np.float64).tobytes())
    digest.update(np.ascontiguousarray(mesh.faces, dtype=np.int64).tobytes())
    digest.update(json.dumps(asdict(settings), sort_keys=True).encode())
    digest.update(json.dumps({k: asdict(v) for k, v in OBJECTIVES.items()}, sort_keys=True).encode())
    return digest.hexdigest()[:12]


def run_study(out, cases: list[Case], runs: int = 20, mesh_path=DEFAULT_MESH, settings: StudySettings | None = None,
              jobs: int = 2, platform=None, renderer=None, progress: bool = True) -> StudyResult:
    """Run the cases' registrations not yet in ``out/runs.csv``, then write the summaries.

    Parameters
    ----------
    out : path
        Output folder (created).
    cases : list of Case
        From `thesis_cases`.
    runs : int
        Seeded runs per case (seeds 0 .. runs - 1).
    mesh_path : path
        The bone mesh (centred at its centroid for the study).
    settings : StudySettings, optional
    jobs : int
        Worker processes, one renderer each; 1 runs in this process.
    platform : str, optional
        GL platform of the renderers.
    renderer : drrreg.render.Renderer, optional
        Reused when ``jobs == 1`` (and for the overlays).
    progress : bool
        Show a tqdm bar on stderr.

    Notes
    -----
    Workers are spawned (a forked GL context is unusable), so a script that
    calls this with ``jobs > 1`` needs the usual ``if __name__ == "__main__":``
    guard.

    Raises
    ------
    ValueError
        Bad arguments, or a ``runs.csv`` that is malformed or was made with
        other settings or another mesh.
    """
    from tqdm import tqdm

    from .render import Renderer

    if int(runs) != runs or runs < 1:
        raise ValueError(f"runs must be a positive integer, got {runs!r}")
    if int(jobs) != jobs or jobs < 1:
        raise ValueError(f"jobs must be a positive integer, got {jobs!r}")
    settings = settings or StudySettings()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    runs_path = out / "runs.csv"
    setup = _setup_id(study_mesh(mesh_path, settings.model_faces), settings)
    pose_names = list(read_thesis_poses())
    done = read_runs(runs_path, pose_names)
    other = sorted({r["setup"] for r in done} - {setup})
    if other:
        raise ValueError(f"{runs_path} holds runs made with other settings or another mesh (setup {other[0]}, "
                         f"now {setup}): use another --out folder, or delete it to start again")
    finished = {(_case_of(r), r["seed"]) for r in done}
    pending = [(case, seed) for case in cases for seed in range(int(runs)) if (case, seed) not in finished]
    if not runs_path.exists() or runs_path.stat().st_size == 0:
        append_text(runs_path, ",".join(RUN_COLUMNS) + "\n")
    own = renderer is None
    renderer = Renderer(platform) if own else renderer  # here, so that a GL problem shows before any worker starts
    bar = tqdm(total=len(pending), unit="run", file=sys.stderr, disable=not progress or not pending, smoothing=0.05)
    start = time.perf_counter()
    try:
        if jobs == 1 or len(pending) <= 1:
            worker = _Worker(mesh_path, settings, setup, platform, renderer)
            for case, seed in pending:
                append_text(runs_path, _run_line(worker.run(case, seed)))
                bar.update()
        else:
            _run_pool(pending, int(jobs), (str(mesh_path), settings, setup, renderer.platform), runs_path, bar)
        bar.close()
        wall = time.perf_counter() - start
        all_runs = read_runs(runs_path, pose_names)
        summary = summarise(all_runs)
        _write_csv_atomic(out / "errors.csv", ERROR_COLUMNS, summary)
        timing = {"computed": len(pending), "wall_seconds": wall, "jobs": int(jobs)}
        write_report(out, all_runs, summary, settings, mesh_path, timing, renderer)
    finally:
        bar.close()
        if own:
            renderer.close()
    return StudyResult(out, len(pending), len(done), wall, summary)


def _run_pool(pending, jobs: int, initargs, runs_path: Path, bar) -> None:
    # spawn, not fork: a forked GL context is not usable in the child
    pool = ProcessPoolExecutor(jobs, mp_context=get_context("spawn"), initializer=_init_worker, initargs=initargs)
    try:
        futures = [pool.submit(_run_job, job) for job in pending]
        for future in as_completed(futures):
            append_text(runs_path, _run_line(future.result()))
            bar.update()
    except BrokenProcessPool:
        raise ChildProcessError(f"a worker process died (killed, or out of memory); the finished runs are kept in "
                                f"{runs_path}: run the same command again to resume") from None
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


# --------------------------------------------------------------------------
# report
# --------------------------------------------------------------------------
SYMBOLS = {"alpha": "Δα", "beta": "Δβ", "gamma": "Δγ", "x": "Δx", "y": "Δy", "z": "Δz"}

#: (study objective, planes, range or None for both) -> the issue's aims for the worst mean |error| per DOF.
AIMS = {("distance", "dual", None): {"rotation": 0.05, "translation": 0.02, "all_runs": True},
        ("area", "dual", 20.0): {"rotation": 0.2, "translation": 0.05},
        ("inertia", "dual", 20.0): {"rotation": 1.0}}
SINGLE_AIM = {"in_rotation": 0.05, "in_translation": 0.02, "out_translation": 1.0}  # perspective single plane
RUN_TOLERANCE = (0.05, 0.02)  # deg, mm: a run "within" has every DOF inside


def _col(d: str) -> str:
    return f"d_{d}_{UNITS[DOFS.index(d)]}"


def _fmt(mean, sd=None, digits: int = 3) -> str:
    if mean is None:
        return "—"
    return f"{mean:.{digits}f}" if sd is None else f"{mean:.{digits}f} ± {sd:.{digits}f}"


def _ratio(ours, theirs) -> str:
    if ours is None or theirs is None:
        return "—"
    return "n/a" if theirs <= 0 else f"{ours / theirs:.2g}"


def _index(summary) -> dict:
    return {(r["projection"], r["planes"], r["study_objective"], float(r["range_deg_mm"]),
             "all" if r["runs"].startswith("all") else "best3", r["pose"]): r for r in summary}


def _thesis_cell(ref, d):
    if ref is None or ref[_col(d)] is None:
        return None, None
    return ref[_col(d)], ref[f"sd_{d}"]


def _table_section(spec, index, thesis, poses) -> list[str]:
    """One thesis table: thesis, drrreg orthographic and perspective, and the ratio, per objective and pose."""
    planes, rng, selection = spec
    order = list(IN_PLANE + OUT_OF_PLANE) if planes == "single" else list(DOFS)
    head = "| objective (search → refine) | pose | source | " + " | ".join(SYMBOLS[d] for d in order)
    if planes == "single":
        head += f" | uniform ±{rng:g}: R/2"
    head += " | geodesic (deg) |"
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for objective in OBJECTIVES:
        for pose in poses:
            rows = {p: index.get((p, planes, objective, rng, selection, pose)) for p in PROJECTIONS}
            if not any(rows.values()):
                continue
            any_row = next(r for r in rows.values() if r)
            name = f"{any_row['objective']} ({any_row['search_objective']} → {any_row['refine_objective']})"
            ref = thesis.get((any_row["objective"], rng, planes, "all20" if selection == "all" else "best3", pose))
            lines.append(_table_line(name, pose, "thesis", [_thesis_cell(ref, d) for d in order], planes, rng,
                                     None, digits=2))
            for projection, row in rows.items():
                if row is not None:
                    cells = [(row[_col(d)], row[f"sd_{d}"]) for d in order]
                    lines.append(_table_line(name, pose, f"drrreg {projection} (n={row['n_runs']})", cells, planes,
                                             rng, (row["geodesic_deg"], row["sd_geodesic"])))
            ortho = rows["orthographic"]
            if ref is not None and ortho is not None:
                ratios = [_ratio(ortho[_col(d)], ref[_col(d)]) for d in order]
                lines.append(f"| {name} | {pose} | ratio orthographic / thesis | " + " | ".join(ratios)
                             + (" |" if planes == "single" else "") + " | |")
    return lines


def _table_line(name, pose, source, cells, planes, rng, geodesic, digits: int = 3) -> str:
    text = [_fmt(m, s, digits) for m, s in cells]
    extra = f" | {rng / 2:.2f} ± {rng / math.sqrt(12):.2f}" if planes == "single" else ""
    geo = "—" if geodesic is None else _fmt(*geodesic)
    return f"| {name} | {pose} | {source} | " + " | ".join(text) + extra + f" | {geo} |"


def _within(run, geodesic: bool = False) -> bool:
    """Whether every DOF's error (or the geodesic rotation error) is inside `RUN_TOLERANCE`."""
    rot = run["geodesic_deg"] if geodesic else max(abs(run[f"e_{d}_deg"]) for d in DOFS[:3])
    tra = max(abs(run[f"e_{d}_mm"]) for d in DOFS[3:])
    return rot <= RUN_TOLERANCE[0] and tra <= RUN_TOLERANCE[1]


def _worst(rows, dofs):
    """Largest mean |error| over rows and DOFs, and which (pose, DOF)."""
    best = (None, "")
    for row in rows:
        for d in dofs:
            v = row.get(_col(d))
            if v is not None and (best[0] is None or v > best[0]):
                best = (v, f"{row['pose']} {SYMBOLS[d]}")
    return best


def _worst_text(value_where, digits=3) -> str:
    value, where = value_where
    return "—" if value is None else f"{value:.{digits}f} ({where})"


def _aim_text(aim: dict) -> str:
    parts = []
    if "rotation" in aim:
        parts.append(f"≤ {aim['rotation']:g}°")
    if "translation" in aim:
        parts.append(f"≤ {aim['translation']:g} mm")
    if aim.get("all_runs"):
        parts.append("all runs within")
    return ", ".join(parts)


def _headline_dual(summary, runs, thesis) -> list[str]:
    lines = ["| objective | range | projection | worst mean Δrot (deg) | worst mean Δtrans (mm) | worst mean geodesic "
             "(deg) | runs within 0.05° / 0.02 mm: per DOF; geodesic | thesis worst Δrot | thesis worst Δtrans | aim "
             "| met |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for objective in OBJECTIVES:
        for rng in RANGES:
            for projection in PROJECTIONS:
                rows = [r for r in summary if r["study_objective"] == objective and r["planes"] == "dual"
                        and float(r["range_deg_mm"]) == rng and r["projection"] == projection
                        and r["runs"].startswith("all")]
                if not rows:
                    continue
                part = [r for r in runs if r["objective"] == objective and r["planes"] == "dual"
                        and r["range_deg_mm"] == rng and r["projection"] == projection]
                rot, tra = _worst(rows, DOFS[:3]), _worst(rows, DOFS[3:])
                geo = max(r["geodesic_deg"] for r in rows)
                refs = [thesis.get((rows[0]["objective"], rng, "dual", "all20", r["pose"])) for r in rows]
                refs = [r for r in refs if r is not None]
                t_rot = max((r[_col(d)] for r in refs for d in DOFS[:3]), default=None)
                t_tra = max((r[_col(d)] for r in refs for d in DOFS[3:] if r[_col(d)] is not None), default=None)
                aim = AIMS.get((objective, "dual", rng)) or AIMS.get((objective, "dual", None))
                met = "—" if aim is None else "yes" if (
                    rot[0] <= aim.get("rotation", math.inf) and (tra[0] or 0) <= aim.get("translation", math.inf)
                    and (not aim.get("all_runs") or all(_within(r) for r in part))) else "no"
                lines.append(f"| {rows[0]['objective']} ({objective}) | ±{rng:g} | {projection} | {_worst_text(rot)} "
                             f"| {_worst_text(tra)} | {geo:.3f} | {sum(map(_within, part))}/{len(part)}; "
                             f"{sum(_within(r, geodesic=True) for r in part)}/{len(part)} "
                             f"| {_fmt(t_rot, digits=2)} | {_fmt(t_tra, digits=2)} | {_aim_text(aim or {}) or '—'} "
                             f"| {met} |")
    return lines


def _headline_single(summary, runs, thesis) -> list[str]:
    lines = ["| objective | range | projection | in-plane worst Δβ (deg) | in-plane worst Δx, Δz (mm) | out-of-plane "
             "worst Δα, Δγ (deg) | out-of-plane worst Δy (mm) | uniform R/2 (mm) | thesis worst Δy | aim | met |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for objective in OBJECTIVES:
        for rng in RANGES:
            for projection in PROJECTIONS:
                rows = [r for r in summary if r["study_objective"] == objective and r["planes"] == "single"
                        and float(r["range_deg_mm"]) == rng and r["projection"] == projection
                        and r["runs"].startswith("all")]
                if not rows:
                    continue
                b, xz, ag, y = (_worst(rows, d) for d in (("beta",), ("x", "z"), ("alpha", "gamma"), ("y",)))
                refs = [thesis.get((rows[0]["objective"], rng, "single", "all20", r["pose"])) for r in rows]
                t_y = max((r[_col("y")] for r in refs if r is not None), default=None)
                aimed = projection == "perspective" and objective == "distance"
                met = "—" if not aimed else "yes" if (
                    b[0] <= SINGLE_AIM["in_rotation"] and xz[0] <= SINGLE_AIM["in_translation"]
                    and y[0] <= SINGLE_AIM["out_translation"]) else "no"
                aim = (f"Δy ≤ {SINGLE_AIM['out_translation']:g} mm, in-plane ≤ {SINGLE_AIM['in_rotation']:g}° / "
                       f"{SINGLE_AIM['in_translation']:g} mm") if aimed else "—"
                lines.append(f"| {rows[0]['objective']} ({objective}) | ±{rng:g} | {projection} | {_worst_text(b)} "
                             f"| {_worst_text(xz)} | {_worst_text(ag)} | {_worst_text(y)} | {rng / 2:.1f} "
                             f"| {_fmt(t_y, digits=2)} | {aim} | {met} |")
    return lines


def _uniform_check(runs) -> list[str]:
    """Pooled |Δy| of orthographic single-plane runs against a uniform draw over the bounds."""
    lines = []
    for rng in RANGES:
        for objective in OBJECTIVES:
            y = [abs(r["e_y_mm"]) for r in runs if r["planes"] == "single" and r["projection"] == "orthographic"
                 and r["range_deg_mm"] == rng and r["objective"] == objective]
            if not y:
                continue
            se = rng / math.sqrt(12 * len(y))
            on_bound = float(np.mean(np.isclose(y, rng, atol=1e-3)))
            lines.append(f"- {objective}, ±{rng:g}: mean |Δy| over {len(y)} runs = {np.mean(y):.2f} mm, sd "
                         f"{np.std(y, ddof=1) if len(y) > 1 else 0:.2f} mm; a uniform draw over ±{rng:g} mm gives "
                         f"R/2 = {rng / 2:.2f} ± {se:.2f} mm (standard error), "
                         f"sd R/√12 = {rng / math.sqrt(12):.2f} mm. {100 * on_bound:.0f}% of the runs end on a "
                         f"bound (|Δy| = R: the global search's reflections are clipped to the box); a uniform draw "
                         f"with that share on the bounds gives {on_bound * rng + (1 - on_bound) * rng / 2:.2f} mm.")
    return lines


def _objective_table(runs) -> list[str]:
    from .registration import RegistrationSettings

    lines = ["| study objective | thesis name | target | search objective | refinement objective | refinement "
             "algorithm | coverage renders | options |", "|---|---|---|---|---|---|---|---|"]
    used = {r["objective"] for r in runs}
    for name, spec in OBJECTIVES.items():
        if name in used:
            target = ("supersampled silhouette (mask)" if spec.target == "mask"
                      else "DRR-like image (Beer-Lambert, log-converted)")
            options = asdict(RegistrationSettings(objective=dict(spec.search), refine_objective=dict(spec.refine),
                                                  **spec.options))
            renders = "multisampled" if options["antialias"] else "binary"
            lines.append(f"| {name} | {spec.thesis_name} | {target} | {_weights_text(spec.search)} "
                         f"| {_weights_text(spec.refine)} | {options['local_algorithm']} | {renders} "
                         f"| {', '.join(f'{k}={v}' for k, v in spec.options.items()) or '—'} |")
    return lines


def _timing_lines(runs, timing) -> list[str]:
    total, cpu = sum(r["seconds"] for r in runs), sum(r["cpu_seconds"] for r in runs)
    stamps = [datetime.fromisoformat(r["finished_utc"]).timestamp() for r in runs]
    first = min((s - r["seconds"] for s, r in zip(stamps, runs)), default=None)
    span = (max(stamps) - first) if stamps else 0.0
    lines = [f"- study time, first start to last finish recorded in runs.csv: {span:.0f} s ({span / 60:.1f} min; "
             "includes any pause between an interrupted invocation and its resumption).",
             f"- runs in runs.csv: {len(runs)}; sum of the registrations' times {total:.0f} s "
             f"({total / max(len(runs), 1):.2f} s per run, one process each); CPU time {cpu:.0f} s "
             f"({cpu / max(len(runs), 1):.2f} s per run): on 2 otherwise idle cores about {cpu / 2 / 60:.0f} min."]
    if timing["computed"]:
        lines.append(f"- this invocation computed {timing['computed']} runs in {timing['wall_seconds']:.0f} s wall "
                     f"({timing['wall_seconds'] / 60:.1f} min) with {timing['jobs']} process(es) on "
                     f"{os.cpu_count()} cores (other jobs may have shared them: compare the CPU time).")
    return lines


def _preferred_case(runs, pose: str, projection: str):
    """The case of a pose shown in the overlays: distance (else the first objective), dual, largest range."""
    cands = {_case_of(r) for r in runs if r["pose"] == pose and r["projection"] == projection}
    if not cands:
        return None
    return min(cands, key=lambda c: (list(OBJECTIVES).index(c.objective), list(PLANES).index(c.planes),
                                     -c.range_deg_mm))


def _figures(out: Path, runs, summary, settings, mesh_path, renderer) -> list[str]:
    figures = out / "figures"
    figures.mkdir(exist_ok=True)
    written = [_error_figure(figures / "errors.png", summary), _convergence_figure(figures / "convergence.png", runs),
               _ambiguity_figure(figures / "ambiguity.png", runs, settings, mesh_path, renderer)]
    written += _overlays(figures / "overlays", runs, settings, mesh_path, renderer)
    return [str(p.relative_to(out)) for p in written if p is not None]


def _error_figure(path: Path, summary):
    from matplotlib.figure import Figure

    panels = sorted({(r["planes"], float(r["range_deg_mm"])) for r in summary},
                    key=lambda k: (list(PLANES).index(k[0]), k[1]))
    projections = [p for p in PROJECTIONS if any(r["projection"] == p for r in summary)]
    if not panels:
        return None
    fig = Figure(figsize=(4.2 * len(projections), 2.6 * len(panels)), dpi=80)
    axes = np.atleast_2d(fig.subplots(len(panels), len(projections), squeeze=False))
    labels = [f"{SYMBOLS[d]} {u}" for d, u in zip(DOFS, UNITS)] + ["geo deg"]
    for i, (planes, rng) in enumerate(panels):
        for j, projection in enumerate(projections):
            ax = axes[i, j]
            names = [o for o in OBJECTIVES if any(r["study_objective"] == o for r in summary)]
            for k, objective in enumerate(names):
                rows = [r for r in summary if (r["planes"], float(r["range_deg_mm"]), r["projection"],
                                               r["study_objective"]) == (planes, rng, projection, objective)
                        and r["runs"].startswith("all")]
                if rows:
                    values = ([np.mean([r[_col(d)] for r in rows]) for d in DOFS]
                              + [np.mean([r["geodesic_deg"] for r in rows])])
                    x = np.arange(len(labels)) + (k - (len(names) - 1) / 2) * 0.8 / len(names)
                    ax.bar(x, np.maximum(values, 1e-5), width=0.8 / len(names), label=objective)
            ax.set_yscale("log")
            ax.set_xticks(np.arange(len(labels)), labels, fontsize=6)
            ax.tick_params(axis="y", labelsize=6)
            ax.set_title(f"{planes} {projection} ±{rng:g}: mean |error| over poses", fontsize=7)
            ax.legend(fontsize=5)
    fig.tight_layout()
    fig.savefig(path)
    return path


def _history(text: str):
    pairs = [p.split(":") for p in text.split()]
    return np.array([int(i) for i, _ in pairs]), np.array([float(v) for _, v in pairs])


def _convergence_figure(path: Path, runs):
    from matplotlib.figure import Figure

    names = [o for o in OBJECTIVES if any(r["objective"] == o and r["history"] for r in runs)]
    if not names:
        return None
    fig = Figure(figsize=(3.2 * len(names), 2.6), dpi=80)
    axes = np.atleast_1d(fig.subplots(1, len(names), squeeze=False)[0])
    for ax, objective in zip(axes, names):
        part = [r for r in runs if r["objective"] == objective and r["history"]]
        case = min({_case_of(r) for r in part},
                   key=lambda c: (list(PLANES).index(c.planes), c.projection != "orthographic", -c.range_deg_mm))
        for pose in sorted({r["pose"] for r in part}):
            rows = sorted((r for r in part if _case_of(r) == replace(case, pose=pose)),
                          key=lambda r: r["objective_value"])
            if not rows:
                continue
            run = rows[len(rows) // 2]  # the median run by final objective
            x, y = _history(run["history"])
            ax.plot(x, np.maximum(y, 1e-12), label=pose, lw=1)
            for edge in np.cumsum([int(e) for e in run["stage_evals"].split()])[:-1]:
                ax.axvline(edge, color="0.85", lw=0.5)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("evaluation", fontsize=7)
        ax.set_title(f"{objective}: {case.planes} {case.projection} ±{case.range_deg_mm:g}, median run", fontsize=7)
        ax.tick_params(labelsize=6)
        ax.legend(fontsize=5)
    axes[0].set_ylabel("best objective so far (per stage)", fontsize=7)
    fig.tight_layout()
    fig.savefig(path)
    return path


AMBIGUOUS_DEG = 1.0  # attempts that end this far from the truth (geodesic) found another minimum


def _far_attempts(runs) -> list[tuple[dict, float, np.ndarray]]:
    """(run, objective, search coordinates) of every attempt that ended more than `AMBIGUOUS_DEG` from the truth."""
    return [(r, value, x) for r in runs for value, x in _attempts(r["attempts"])
            if np.linalg.norm(x[:3]) > AMBIGUOUS_DEG]


def _minima_lines(runs) -> list[str]:
    """Per objective and case group: how often an attempt ended in another minimum, and how deep it was."""
    def group(run):
        return run["objective"], run["planes"], run["projection"], run["range_deg_mm"]

    far = _far_attempts(runs)
    if not far:
        return []
    lines = ["| objective | planes | projection | range | runs | attempts | attempts in another minimum | "
             "their objective (median) | objective in the truth's basin (median) | runs that ended there |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    groups = sorted({group(r) for r, _, _ in far},
                    key=lambda g: (list(OBJECTIVES).index(g[0]), list(PLANES).index(g[1]), g[2], g[3]))
    for key in groups:
        part = [r for r in runs if group(r) == key]
        other = [v for r, v, _ in far if group(r) == key]
        attempts = sum(r["restarts"] + 1 for r in part)
        basin = [v for r in part for v, x in _attempts(r["attempts"]) if np.linalg.norm(x[:3]) <= AMBIGUOUS_DEG]
        stuck = sum(r["geodesic_deg"] > AMBIGUOUS_DEG for r in part)
        objective, planes, projection, rng = key
        lines.append(f"| {OBJECTIVES[objective].thesis_name} ({objective}) | {planes} | {projection} | ±{rng:g} | "
                     f"{len(part)} | {attempts} | {len(other)} | {np.median(other):.3g} | "
                     f"{np.median(basin) if basin else float('nan'):.3g} | {stuck} |")
    return lines


def _ambiguity_figure(path: Path, runs, settings, mesh_path, renderer, samples: int = 41):
    """The refinement objective along the straight path from the truth to the farthest attempts' poses.

    Per study objective and pose, the attempt (first search or restart) that
    ended farthest from the truth, if more than `AMBIGUOUS_DEG`: a second
    minimum at its end as deep as the truth's shows an objective that cannot
    tell the two poses apart (the pose is ambiguous for it); a higher one is
    a local minimum that a restart can leave (above the restart threshold);
    a slope towards the truth shows a search that stopped early.
    """
    from matplotlib.figure import Figure

    from .registration import Problem

    far = {}
    for run, value, x in _far_attempts(runs):
        key = (run["objective"], run["pose"])
        if key not in far or np.linalg.norm(x[:3]) > np.linalg.norm(far[key][2][:3]):
            far[key] = (run, value, x)
    if not far:
        return None
    worker = _Worker(mesh_path, settings, "", renderer=renderer)
    names = [o for o in OBJECTIVES if any(k[0] == o for k in far)]
    fig = Figure(figsize=(3.4 * len(names), 2.6), dpi=80)
    axes = np.atleast_1d(fig.subplots(1, len(names), squeeze=False)[0])
    t = np.linspace(-0.5, 1.5, samples)
    for ax, objective in zip(axes, names):
        for (name, pose), (run, value, x) in sorted(far.items()):
            if name != objective:
                continue
            case = _case_of(run)
            views, targets = worker.targets(case)
            reg = settings.registration(objective, case.range_deg_mm, 0)
            # search coordinates about the truth, rotating about the mesh centroid (the origin)
            problem = Problem(renderer, worker.mesh, views, targets, reg.refine_objective, worker.truth(pose),
                              np.zeros(3), reg.objective_options, reg.antialias)
            values = np.array([problem(k * x) for k in t])
            ended = "the run ended there" if run["geodesic_deg"] > AMBIGUOUS_DEG else "a restart left it"
            ax.plot(t, values, lw=1, label=f"{pose} {case.planes} {case.projection[:5]} ±{case.range_deg_mm:g} "
                                           f"({np.linalg.norm(x[:3]):.1f}°; {ended})")
        ax.axvline(0, color="0.6", lw=0.5)
        ax.axvline(1, color="0.6", lw=0.5)
        ax.set_yscale("log")
        ax.set_xlabel("0: truth, 1: the attempt's result", fontsize=7)
        ax.set_title(f"{OBJECTIVES[objective].thesis_name}: {_weights_text(OBJECTIVES[objective].refine)} "
                     "from the truth to the farthest attempt", fontsize=7)
        ax.tick_params(labelsize=6)
        ax.legend(fontsize=5)
    fig.tight_layout()
    fig.savefig(path)
    return path


def _overlays(folder: Path, runs, settings, mesh_path, renderer) -> list[Path]:
    from .features import outline_contours
    from .overlay import write_overlay
    from .pose import world_from_mesh
    from .render import beer_lambert

    mesh, poses = study_mesh(mesh_path, settings.model_faces), read_thesis_poses()
    written = []
    for pose in sorted({r["pose"] for r in runs}):
        for projection in PROJECTIONS:
            case = _preferred_case(runs, pose, projection)
            if case is None:
                continue
            best = min((r for r in runs if _case_of(r) == case), key=lambda r: r["objective_value"])
            found = world_from_mesh([best[c] for c in FOUND[:3]], [best[c] for c in FOUND[3:]], "thesis")
            truth = world_from_mesh(*poses[pose], "thesis")
            for name, view in study_views(projection, case.planes, settings).items():
                target = renderer.render(view, mesh, truth, "silhouette")
                projected = renderer.render(view, mesh, found, "silhouette")
                image = beer_lambert(renderer.render(view, mesh, truth, "path_length"), settings.mu_per_mm)
                written.append(write_overlay(
                    folder / f"{pose}_{projection}_{name}.png", target, projected, image,
                    outline_contours(target.astype(np.float32)), outline_contours(projected.astype(np.float32))))
    return written


def write_report(out: Path, runs, summary, settings: StudySettings, mesh_path, timing: dict, renderer) -> Path:
    """Write ``report.md`` and its figures from the runs of a study."""
    thesis = read_thesis_errors()
    poses = list(read_thesis_poses())
    index = _index(summary)
    figures = _figures(out, runs, summary, settings, mesh_path, renderer)
    mesh = study_mesh(mesh_path, settings.model_faces)
    s = settings
    lines = [
        "# The thesis's idealised-environment study, with drrreg",
        "",
        "Generated by `drrreg study thesis` from `runs.csv` (every registration) into `errors.csv` and this report.",
        "",
        "## Setup",
        "",
        f"- Mesh: `{Path(mesh_path).name}`, {len(mesh.faces)} faces (decimated to about {s.model_faces} if it had "
        "more), centred at its centroid, otherwise as given; the same model makes the targets and is registered "
        "(idealised). Rotations about the centroid, translations of the centroid (thesis eq. 1-2, R = Rx(α) Rz(γ) "
        "Ry(β)).",
        "- Truth: the Table 3.1 values (`data/thesis_poses.csv`). The thesis's own errors are measured against its "
        "appendix angles (about 0.9948 × Table 3.1, a degree conversion by 57); drrreg's are against Table 3.1.",
        f"- Images: {s.image_size_px} × {s.image_size_px} px at {s.pixel_mm:.3f} mm at the isocentre "
        f"({s.field_of_view_mm:g} mm field). Orthographic: onto XZ (along +Y) and YZ (along −X), as the thesis. "
        f"Perspective twin: SID {s.source_to_image_mm:g} mm, source–isocentre {s.source_to_isocentre_mm:g} mm, "
        "central rays along the same directions, the same pixel size at the isocentre. Single plane: XZ only.",
        f"- Targets: silhouettes rendered {s.target_supersample}× finer and block-averaged (sub-pixel outline); "
        f"the intensity target is the Beer-Lambert image exp(−{s.mu_per_mm:g}/mm × path length) at the image "
        "resolution, log-converted back to line integrals before NCC (NCC is linear; without the log its minimum "
        "lies off the truth, by about 1-2° about the long axis at this attenuation).",
        "- Search: the box is ±range in a rotation vector (deg) about the centroid and ±range mm of its "
        "displacement, centred on the true pose as in the thesis (the thesis's box was in Euler angles); run i "
        "starts at a point drawn uniformly in the box with seed i, so no run starts at the truth.",
        "- Optimiser per run: GN_CRS2_LM, " + ", ".join(f"{n} evaluations at ±{r:g}" for r, n in
                                                      sorted(s.global_max_evals.items()))
        + f", on {s.coarse_size_px} px images with the mesh "
        f"decimated to {s.global_faces} faces, then the objective's local algorithm (≤ {s.local_max_evals} evaluations "
        "per level) down "
        f"the image pyramid to full resolution, the last level twice; {s.restarts} restarts; per objective as "
        "below. The thesis's GA used up to 400 × 200 = 80,000 evaluations.",
        "- Errors: mean ± sample sd of |found − true| per DOF in the thesis convention (eq. 12), the thesis triplet "
        "nearest the truth; the geodesic rotation error beside it, since per-DOF Euler errors are ill-conditioned "
        "near gimbal lock (RGP2 is 8.5° from γ = −90°, where Δα and Δβ trade off).",
        "",
        "Objectives:",
        "",
        *_objective_table(runs),
        "",
        "## Time",
        "",
        *_timing_lines(runs, timing),
        "",
        "## Headline",
        "",
        "Dual plane (all runs of each case; worst over poses and DOFs of the mean |error|):",
        "",
        *_headline_dual(summary, runs, thesis),
        "",
        "Single plane (XZ; in-plane β, x, z and out-of-plane α, γ, y as the thesis):",
        "",
        *_headline_single(summary, runs, thesis),
        "",
    ]
    check = _uniform_check(runs)
    if check:
        lines += [("Under orthographic single-plane projection y does not change the image: its error is that of "
                   "a uniform draw over the bounds (the start and the global search's population are uniform), and "
                   "of the bounds themselves where the search pushed y onto them:"), "",
                  *check, ""]
    minima = _minima_lines(runs)
    if minima:
        lines += ["## Other minima", "",
                  (f"Attempts (a global search and its refinement; a run restarts while its best is above the "
                   f"objective's restart threshold) that ended more than {AMBIGUOUS_DEG:g}° from the truth, with "
                   "the objective there and in the truth's basin (figures/ambiguity.png profiles the farthest per "
                   "pose):"), "", *minima, ""]
    for spec, table in THESIS_TABLES.items():
        section = _table_section(spec, index, thesis, poses)
        if len(section) > 2:
            planes, rng, selection = spec
            which = "all runs" if selection == "all" else "the 3 runs with the lowest objective"
            lines += [f"## Table {table}: {planes} plane, ±{rng:g} mm / ±{rng:g}°, {which}", "",
                      "Mean ± sd of |error| (deg, mm). Rows 'ratio' divide drrreg's orthographic mean by the "
                      "thesis's (n/a where the thesis printed 0.00).", "", *section, ""]
    if figures:
        lines += ["## Figures", ""] + [f"![{f}]({f})" for f in figures if not f.startswith("figures/overlays")]
        if "figures/ambiguity.png" in figures:
            lines += ["", (f"ambiguity.png: the refinement objective along the straight path (in rotation vector "
                           f"and translation) from the true pose (0) to the pose where an attempt (a global search "
                           f"and its refinement) ended farthest from it (1), for each objective and pose with an "
                           f"attempt more than {AMBIGUOUS_DEG:g}° off. A second minimum at 1 about as deep as the "
                           "truth's is an ambiguity of the objective (it cannot tell the poses apart); a higher one "
                           "is a local minimum that restarts leave; a slope down towards 0 is a search that stopped "
                           "early.")]
        overlays = [f for f in figures if f.startswith("figures/overlays")]
        if overlays:
            lines += ["", "Best run (lowest objective) per pose and projection, target blue, projection red, overlap "
                      "green, over the DRR-like image: " + ", ".join(f"[{Path(f).stem}]({f})" for f in overlays)]
    return write_text(out / "report.md", "\n".join(lines) + "\n")
