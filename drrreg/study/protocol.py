"""The study's protocol: reference poses and errors, cases, settings, aims and the per-run worker.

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

The aims the report checks the results against are data too (`AIMS`).
"""

from __future__ import annotations

import csv
import time
from dataclasses import dataclass, field, replace
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from ..checks import plain
from ..errors import InputError
from ..fluoroscope import biplane, orthographic_views, single_plane
from ..mesh import levels_of_detail, load_mesh, mesh_centroid
from ..phantoms import DATA_DIR
from ..pose import geodesic_angle_deg, world_from_mesh
from ..registration import RegistrationSettings, register
from ..render.intensity import beer_lambert
from ..targets import make_target

__all__ = [
    "DEFAULT_MESH",
    "THESIS_POSES",
    "THESIS_ERRORS",
    "OBJECTIVES",
    "PLANES",
    "PROJECTIONS",
    "RANGES",
    "AIMS",
    "Aim",
    "Objective",
    "StudySettings",
    "Case",
    "StudyWorker",
    "read_thesis_poses",
    "read_thesis_errors",
    "thesis_cases",
    "euler_error_deg",
    "study_views",
    "study_mesh",
    "run_case",
]

DEFAULT_MESH = DATA_DIR / "humerus_phantom.stl"
THESIS_POSES = DATA_DIR / "thesis_poses.csv"
THESIS_ERRORS = DATA_DIR / "thesis_errors.csv"

DOFS = ("alpha", "beta", "gamma", "x", "y", "z")
UNITS = ("deg", "deg", "deg", "mm", "mm", "mm")
IN_PLANE = ("beta", "x", "z")  # of the XZ view (thesis 3.4)
OUT_OF_PLANE = ("alpha", "gamma", "y")
FOUND = [f"{d}_{u}" for d, u in zip(DOFS, UNITS)]  # runs.csv columns of the pose found
ERR = [f"e_{d}_{u}" for d, u in zip(DOFS, UNITS)]  # and of its error, found - true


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


SYMBOLS = {"alpha": "Δα", "beta": "Δβ", "gamma": "Δγ", "x": "Δx", "y": "Δy", "z": "Δz"}
AMBIGUOUS_DEG = 1.0  # attempts that end this far from the truth (geodesic) found another minimum
RUN_TOLERANCE_DEG_MM = (0.05, 0.02)  # a run "within" has every rotation DOF and every translation DOF inside

#: Aim limit name -> the DOFs whose worst mean |error| it bounds (in-plane and out-of-plane: of the XZ view).
AIM_DOFS = {"rotation_deg": DOFS[:3], "translation_mm": DOFS[3:], "in_plane_rotation_deg": ("beta",),
            "in_plane_translation_mm": ("x", "z"), "out_of_plane_translation_mm": ("y",)}


@dataclass(frozen=True)
class Aim:
    """What the report checks a group of cases against.

    Attributes
    ----------
    objective, planes : str
        The study objective and the plane setup of the cases.
    limits : dict[str, float]
        `AIM_DOFS` name -> the largest allowed worst mean |error| over the
        cases' poses and those DOFs (deg or mm, as the name says).
    projections, ranges : tuple
        The projections and search ranges of the cases (default: all).
    all_runs_within : bool
        Whether every run must also have every DOF within `RUN_TOLERANCE_DEG_MM`.
    """

    objective: str
    planes: str
    limits: dict
    projections: tuple = PROJECTIONS
    ranges: tuple = RANGES
    all_runs_within: bool = False


AIMS = (
    Aim("distance", "dual", {"rotation_deg": 0.05, "translation_mm": 0.02}, all_runs_within=True),
    Aim("area", "dual", {"rotation_deg": 0.2, "translation_mm": 0.05}, ranges=(20.0,)),
    Aim("inertia", "dual", {"rotation_deg": 1.0}, ranges=(20.0,)),
    Aim("distance", "single", {"in_plane_rotation_deg": 0.05, "in_plane_translation_mm": 0.02,
                               "out_of_plane_translation_mm": 1.0}, projections=("perspective",)),
)
"""The study's aims for the worst mean |error| of its cases; cases without one are reported, not judged."""


def aim_of(objective: str, planes: str, projection: str, range_deg_mm: float) -> Aim | None:
    """The first of `AIMS` that applies to the cases of an objective, planes, projection and range."""
    return next((a for a in AIMS if (a.objective, a.planes) == (objective, planes)
                 and projection in a.projections and float(range_deg_mm) in a.ranges), None)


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
            raise InputError("image_size_px must be a whole number of pixels in [32, 4096], "
                             f"got {plain(self.image_size_px)}")
        if self.target_supersample is None:
            object.__setattr__(self, "target_supersample", max(1, FINE_TARGET_PX // int(self.image_size_px)))
        if not self.field_of_view_mm > 0:
            raise InputError(f"field_of_view_mm must be positive, got {plain(self.field_of_view_mm)}")
        if int(self.target_supersample) != self.target_supersample or self.target_supersample < 1:
            raise InputError(f"target_supersample must be a positive integer, got {plain(self.target_supersample)}")
        missing = [r for r in RANGES if r not in self.global_max_evals]
        if missing:
            raise InputError(f"global_max_evals needs a budget for every range, missing {missing}")

    @property
    def pixel_mm(self) -> float:
        """Pixel size at the isocentre, mm."""
        return self.field_of_view_mm / self.image_size_px

    def registration(self, objective: str, range_deg_mm: float, seed: int):
        """`RegistrationSettings` of one run."""
        spec = OBJECTIVES[objective]
        options = {"global_max_evals": self.global_max_evals[float(range_deg_mm)],
                   "local_max_evals": self.local_max_evals, "coarse_size_px": self.coarse_size_px,
                   "global_faces": self.global_faces, "restarts": self.restarts, **spec.options}
        # the study measures each run's error against the truth: no covariance (a Hessian's 73 renders)
        return RegistrationSettings(
            rotation_range_deg=range_deg_mm, translation_range_mm=range_deg_mm, objective=dict(spec.search),
            refine_objective=dict(spec.refine), seed=seed, convention="thesis", uncertainty=False, **options)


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
            raise InputError(f"{path}: pose {row.get('pose')!r}: bad or missing value ({exc})") from None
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
        raise InputError(f"unknown {what} {', '.join(map(_name, unknown))}: use {', '.join(map(_name, known))}")
    if not given:
        raise InputError(f"no {what} selected")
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
    drrreg.errors.InputError
        An unknown name or range, or a selection without cases.
    """
    known_poses = list(read_thesis_poses())
    try:
        range_values = None if ranges is None else [float(r) for r in ranges]
    except (TypeError, ValueError):
        raise InputError(f"ranges must be numbers (deg and mm), got {list(ranges)!r}") from None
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
        raise InputError("the selection has no case")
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


def weights_text(weights: dict) -> str:
    """Objective weights as their names joined by "+" (``"distance+contour_distance"``)."""
    return "+".join(weights)


class StudyWorker:
    """What one worker needs to run registrations: the mesh, a renderer, cached targets.

    The state of a `drrreg.batch.run_jobs` worker (made once per worker process
    or thread, kept for its life), `run_case` its task.
    """

    def __init__(self, mesh_path, settings: StudySettings, setup: str, platform=None, renderer=None):
        from ..render import Renderer  # GL: imported where used

        self.mesh = study_mesh(mesh_path, settings.model_faces)
        self.settings, self.setup_id = settings, setup
        self.poses = read_thesis_poses()
        self.renderer = renderer if renderer is not None else Renderer(platform)
        self._cache = {}

    def truth(self, pose: str) -> np.ndarray:
        rotation, translation = self.poses[pose]
        return world_from_mesh(rotation, translation, "thesis")

    def targets(self, case: Case):
        """(views, targets) of a case, made once per process."""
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
               "search_objective": weights_text(settings.objective),
               "refine_objective": weights_text(settings.refine_objective),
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


def run_case(worker: StudyWorker, job: tuple[Case, int]) -> dict:
    """The runs.csv row of one ``(case, seed)`` job, registered by `worker` (a `drrreg.batch.run_jobs` task)."""
    case, seed = job
    return worker.run(case, seed)
