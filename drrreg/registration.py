"""2D/3D registration: the pose of a mesh whose renders match the target views.

The search runs in a well-conditioned parametrisation around the initial pose
``T0``: ``x = (r, t)`` with ``r`` a rotation vector (deg) applied in the world
frame about the pivot, and ``t`` the pivot's displacement (mm)::

    R(x) = exp([r]) R0,    pivot(x) = T0 pivot + t

so ``x = 0`` is the initial pose and the box ``|r_i| <= rotation range``,
``|t_i| <= translation range`` has no gimbal lock anywhere.  Results are
reported in any convention of `drrreg.pose`.

Stages: a global nlopt search (GN_CRS2_LM by default) on a coarse level of
the image pyramid (small renders, light mesh), then local refinement on each
finer level down to full resolution.  The refinement's objective defaults to
``contour_distance`` (the mesh's exact projected contour, smooth at sub-pixel
scale) when the search objective is outline-based, refined by Gauss-Newton
least squares on its residuals with their analytic Jacobian
(`Problem.residuals`); other objectives by LN_BOBYQA.  When the final
objective is above ``restart_threshold`` the global stage restarts with the
next seed, up to ``restarts`` times, and the best result is kept; with
``restart_threshold="agree"`` it restarts until two searches agree on the pose.
"""

from __future__ import annotations

import functools
import logging
import math
import time
import weakref
from dataclasses import dataclass, field, replace

import numpy as np
from scipy import ndimage
from scipy.spatial.transform import Rotation

from . import objectives as obj
from .contour import contour_model, projected_contour, silhouette_outline
from .errors import GeometryError, InputError
from .fluoroscope import pixel_jacobian, pixel_sid_derivative
from .io.images import read_view_targets
from .mesh import facet_deviation_mm, levels_of_detail
from .model import BoneModel
from .optimize import (
    GLOBAL_ALGORITHMS,
    LEAST_SQUARES,
    LOCAL_ALGORITHMS,
    least_squares,
    minimize,
)
from .pose import check_rigid, pose_parameters, rigid, transform_points
from .render.drr import DRRRenderer
from .targets import RoiSpec, make_target
from .uncertainty import covariance_from_hessian, covariance_from_residuals, derivatives, pose_standard_errors

_log = logging.getLogger(__name__)

__all__ = ["RegistrationSettings", "RegistrationResult", "Problem", "register", "register_scene", "register_bones",
           "SHELL_THICKNESSES_MM",
           "pose_from_x", "points_jacobian", "projection_roi", "beam_directions", "fit_quality",
           "pyramid_levels", "settings_from_options", "targets_from_scene"]


@dataclass
class RegistrationSettings:
    """How to search; the scene file's "search", "objective" and "optimizer" sections.

    Attributes
    ----------
    rotation_range_deg, translation_range_mm : float or (3,) floats
        Half-widths of the search box around the initial pose (> 0).
    objective : dict[str, float]
        Objective name -> weight (see `drrreg.objectives.OBJECTIVES`) of the
        global stage, and of the refinement unless `refine_objective` says otherwise.
    refine_objective : dict[str, float] or "auto"
        Objective of the local stages; "auto" is ``{"contour_distance": 1}``
        for outline distances (``distance``, ``symmetric_distance``), else `objective`.
    antialias : bool
        Render multisampled coverage instead of binary silhouettes for the
        image-based terms (slower on CPU GL; sub-pixel edges).
    objective_options : dict[str, dict]
        Keyword arguments per objective.
    global_algorithm, local_algorithm : str
        nlopt algorithms, or for the refinement ``"least_squares"``
        (`drrreg.optimize.least_squares`: Gauss-Newton on the residuals of
        ``contour_distance`` with their analytic Jacobian, the only objective
        it supports); ``local_algorithm=None`` skips refinement.  "auto"
        (default): ``"least_squares"`` when the refinement objective is
        ``contour_distance`` alone, else ``"LN_BOBYQA"``.
    global_max_evals, local_max_evals : int
        Budgets of the global stage and of each local stage.
    coarse_size_px : int
        Longest image side at the global stage (the pyramid's coarsest level).
    global_faces : int or None
        Decimate the mesh to about this many faces for the coarser levels
        (None: always the full mesh).
    seed : int
    restarts : int
        Extra global searches allowed when the result is poor.
    restart_threshold : float, "auto", "agree" or None
        Final objective above which to restart (None: never; 0: always, i.e.
        a plain multi-start of ``restarts + 1`` global searches keeping the
        best).  "auto": 0.5 px^2 when the refinement is ``contour_distance``
        (a converged whole-pixel target gives about 0.1 per view), else None.
        "agree": restart until a search ends within `AGREEMENT_DEG` and
        `AGREEMENT_MM` of an earlier one (the basin is then confirmed), for
        objectives without an absolute scale of a good fit (the intensity
        ones); the lowest objective is kept.
    max_seconds : float or None
        Wall-time limit of each stage.
    xtol_deg, xtol_mm : float
        Local stages stop when steps are below these.
    ftol_rel, ftol_abs : float or None
        Local stages also stop when the objective changes by less than this
        fraction of itself, or than this amount.
    population : int or None
        Population of the global algorithm (nlopt's default otherwise).
    convention : str
        Rotation convention of the reported 6-DOF pose.
    estimate_sid : bool
        Fit each perspective view's source-to-image distance with the pose
        (unknown magnification), within +/- `sid_range_mm` of the nominal one;
        the result reports the objective's profile along it.
    sid_range_mm : float
        Half-width of the SID search, mm.
    second_stage_range : (deg, mm) or None
        The thesis's two-stage fit: after the first registration, search again
        around its result within +/- these ranges (e.g. (30, 30)); the better
        of the two results is kept and both stages are reported.
    estimate_shell_thickness : bool
        For a mesh model with a cortical shell (`drrreg.model.CorticalShell`):
        after the registration, the objective at its pose for each of
        `SHELL_THICKNESSES_MM` (and the vertex of a parabola through the
        lowest three) picks the shell's thickness, and the pose is refined
        again (local stages only, and `uncertainty` there) with it, up to 3
        times until the thickness moves less than 0.1 mm; the result reports
        ``shell_thickness_mm`` and the last profile.  A guessed thickness 1 mm off
        biased a humerus's axial rotation by 1 deg on the realistic-radiograph benchmark.
        A numeric `restart_threshold` is then judged on the fit with the estimated
        thickness (the restarts search with it), not on the guessed one's.
    uncertainty : bool
        Compute the pose's covariance and standard errors at the optimum
        (`RegistrationResult.covariance`): one Jacobian for contour distances,
        finite-difference derivatives (73 evaluations at full resolution)
        otherwise, then a Newton step (2 more) and a line search along the
        Hessian's flattest direction (up to 10 more) that move the pose where
        the objective is lower.
    """

    rotation_range_deg: float | tuple = 20.0
    translation_range_mm: float | tuple = 20.0
    objective: dict = field(default_factory=lambda: {"distance": 1.0})
    refine_objective: dict | str = "auto"
    antialias: bool = False
    objective_options: dict = field(default_factory=dict)
    global_algorithm: str | None = "GN_CRS2_LM"
    local_algorithm: str | None = "auto"
    global_max_evals: int = 1000
    local_max_evals: int = 400
    coarse_size_px: int = 64
    global_faces: int | None = 1000
    seed: int = 0
    restarts: int = 2
    restart_threshold: float | str | None = "auto"
    max_seconds: float | None = None
    xtol_deg: float = 1e-3
    xtol_mm: float = 1e-3
    ftol_rel: float | None = 1e-10
    ftol_abs: float | None = None
    population: int | None = None
    convention: str = "thesis"
    estimate_sid: bool = False
    sid_range_mm: float = 100.0
    second_stage_range: tuple | None = None
    estimate_shell_thickness: bool = False
    uncertainty: bool = True

    def __post_init__(self):
        for name in ("rotation_range_deg", "translation_range_mm"):
            arr = np.broadcast_to(np.asarray(getattr(self, name), dtype=float), (3,))
            if not np.all(np.isfinite(arr)) or np.any(arr <= 0):
                raise ValueError(f"{name} must be positive (a search range of 0 or less is empty), got {getattr(self, name)!r}")
            setattr(self, name, tuple(float(a) for a in arr))
        if not isinstance(self.objective, dict) or not self.objective:
            raise ValueError("objective must map objective names to weights, e.g. {'distance': 1.0}")
        if self.refine_objective == "auto":
            outline_only = set(self.objective) <= {"distance", "symmetric_distance"}
            self.refine_objective = {"contour_distance": 1.0} if outline_only else dict(self.objective)
        if self.restart_threshold == "auto":
            # 0.5 px^2: several times the floor of whole-pixel targets (~0.1 px^2 a view).
            self.restart_threshold = 0.5 if set(self.refine_objective) == {"contour_distance"} else None
        threshold = self.restart_threshold
        if not (threshold is None or threshold == "agree" or (
                isinstance(threshold, (int, float)) and not isinstance(threshold, bool) and threshold >= 0)):
            raise InputError(f"restart_threshold must be a number >= 0, 'auto', 'agree' or null, got {threshold!r}")
        if not isinstance(self.refine_objective, dict) or not self.refine_objective:
            raise ValueError("refine_objective must be 'auto' or map objective names to weights")
        contour_only = {n for n, w in self.refine_objective.items() if w} == {"contour_distance"}
        if self.local_algorithm == "auto":
            self.local_algorithm = LEAST_SQUARES if contour_only else "LN_BOBYQA"
        if self.local_algorithm == LEAST_SQUARES and not contour_only:
            raise ValueError(f"local algorithm {LEAST_SQUARES!r} refines contour_distance alone; the refinement "
                             f"objective is {self.refine_objective}: choose an LN_ algorithm")
        for name, weights, options in (("objective", self.objective, None),
                                       ("refine_objective", self.refine_objective, None),
                                       ("objective_options", {}, self.objective_options)):
            try:
                obj.check_objectives(weights, options)
            except ValueError as exc:
                raise type(exc)(f"{name}: {exc}") from None
        if self.global_algorithm is not None and self.global_algorithm not in GLOBAL_ALGORITHMS:
            raise ValueError(f"unknown global algorithm {self.global_algorithm!r}: use one of {', '.join(GLOBAL_ALGORITHMS)}")
        if self.local_algorithm is not None and self.local_algorithm not in LOCAL_ALGORITHMS:
            raise ValueError(f"unknown local algorithm {self.local_algorithm!r}: use one of {', '.join(LOCAL_ALGORITHMS)}")
        if self.global_algorithm is None and self.local_algorithm is None:
            raise ValueError("give a global or a local algorithm (or both)")
        if self.second_stage_range is not None:
            second = np.asarray(self.second_stage_range, dtype=float)
            if second.shape != (2,) or not np.all(np.isfinite(second)) or np.any(second <= 0):
                raise ValueError(f"second_stage_range must be two positive numbers (deg, mm), "
                                 f"got {self.second_stage_range!r}")
            self.second_stage_range = (float(second[0]), float(second[1]))
        if not (np.isfinite(self.sid_range_mm) and self.sid_range_mm > 0):
            raise ValueError(f"sid_range_mm must be positive, got {self.sid_range_mm!r}")
        for name, least in (("global_max_evals", 1), ("local_max_evals", 1), ("coarse_size_px", 1), ("seed", 0),
                            ("restarts", 0)):
            value = getattr(self, name)
            try:
                whole = not isinstance(value, bool) and int(value) == value and least <= int(value) < 2 ** 32
            except (TypeError, ValueError, OverflowError):
                whole = False
            if not whole:
                raise InputError(f"{name} must be a whole number of at least {least} (below 2^32), got {value!r}")
            setattr(self, name, int(value))
        if self.restart_threshold == "agree" and self.restarts < 1:
            raise InputError("restart_threshold 'agree' compares searches: give restarts of at least 1")

    @property
    def bounds(self) -> np.ndarray:
        """Upper bounds of x (the lower ones are their negatives)."""
        return np.r_[self.rotation_range_deg, self.translation_range_mm]


def settings_from_options(options: dict, where: str = "settings", **overrides) -> RegistrationSettings:
    """`RegistrationSettings` from keyword options and overrides (None: keep), errors prefixed by `where`.

    The options of a scene or sequence file are `drrreg.io.scene.registration_options`.
    """
    kwargs = {**options, **{k: v for k, v in overrides.items() if v is not None}}
    try:
        return RegistrationSettings(**kwargs)
    except (TypeError, ValueError, OverflowError) as exc:
        raise InputError(f"{where}: {exc}") from None


def _shifted(mask: np.ndarray, du: int, dv: int) -> np.ndarray:
    """`mask` moved by whole pixels (du columns right, dv rows down), False where it enters."""
    out = np.zeros_like(mask)
    h, w = mask.shape
    if abs(du) < w and abs(dv) < h:
        out[max(dv, 0):h + min(dv, 0), max(du, 0):w + min(du, 0)] = mask[max(-dv, 0):h - max(dv, 0),
                                                                           max(-du, 0):w - max(du, 0)]
    return out


def pose_from_x(x, initial_world_from_mesh, pivot_mm) -> np.ndarray:
    """``world_from_mesh`` of search coordinates ``x = (rotvec deg, translation mm)``."""
    x = np.asarray(x, dtype=float)
    T0 = np.asarray(initial_world_from_mesh, dtype=float)
    c = np.asarray(pivot_mm, dtype=float)
    R = Rotation.from_rotvec(np.radians(x[:3])).as_matrix() @ T0[:3, :3]
    pivot_world = transform_points(T0, c) + x[3:6]
    return rigid(R, pivot_world - R @ c)


def _left_jacobian(rotvec_rad) -> np.ndarray:
    """``J`` with ``exp([r + dr]) = exp([J dr]) exp([r])`` to first order (SO(3)'s left Jacobian)."""
    r = np.asarray(rotvec_rad, dtype=float)
    theta = float(np.linalg.norm(r))
    K = np.cross(r, -np.eye(3))  # [r]x
    if theta < 1e-6:
        return np.eye(3) + 0.5 * K
    return (np.eye(3) + (1 - math.cos(theta)) / theta ** 2 * K
            + (theta - math.sin(theta)) / theta ** 3 * (K @ K))


def points_jacobian(x, points_world, initial_world_from_mesh, pivot_mm) -> np.ndarray:
    """``dX / dx`` of world points X that move with the bone, at search point x: (N, 3, 6).

    Columns are per degree of rotation vector and per mm of translation (see `pose_from_x`).
    """
    x = np.asarray(x, dtype=float)
    T0 = np.asarray(initial_world_from_mesh, dtype=float)
    pivot_world = transform_points(T0, pivot_mm) + x[3:6]
    arm = np.asarray(points_world, dtype=float) - pivot_world
    # a rotation omega moves X by omega x arm; omega = J dr (rad)
    columns = np.radians(_left_jacobian(np.radians(x[:3]))).T  # row k: omega per degree of r_k
    rotation = np.cross(columns[None, :, :], arm[:, None, :]).transpose(0, 2, 1)
    return np.concatenate([rotation, np.broadcast_to(np.eye(3), rotation.shape)], axis=2)


class Problem:
    """The objective of one pyramid level: x -> render -> weighted objectives.

    Parameters
    ----------
    renderer : drrreg.render.Renderer
    model : drrreg.model.BoneModel or trimesh.Trimesh
        The bone moved by x: its mesh gives silhouettes and contours, its
        `drrreg.model.BoneModel.drr` the ``path_length`` render.
    fluoroscopes : dict[str, fluoroscope]
    targets : dict[str, ViewTarget]
    weights : dict[str, float]
        Objective name -> weight.
    initial_world_from_mesh, pivot_mm
        Define the search coordinates (see `pose_from_x`).
    options : dict, optional
        Keyword arguments per objective.
    antialias : bool
        "coverage" renders multisampled instead of as binary silhouettes.
    sid_views : sequence of str
        Views whose SID offsets (mm) follow the pose in x: ``x[6 + i]`` for ``sid_views[i]``.
    fixed : sequence of (BoneModel, (4, 4) world_from_mesh)
        Other bones drawn into the ``path_length`` render (the DRR) at fixed poses.
    follow_roi : sequence of str
        Views whose ROI moves with the bone: shifted by the whole pixels its
        pivot's projection moved from `roi_world_from_mesh` (otherwise fixed).
    roi_world_from_mesh : (4, 4) array_like, optional
        The pose whose projection the following ROIs were made at (default:
        `initial_world_from_mesh`).
    """

    def __init__(self, renderer, model, fluoroscopes, targets, weights, initial_world_from_mesh, pivot_mm,
                 options=None, antialias=False, sid_views=(), fixed=(), follow_roi=(), roi_world_from_mesh=None):
        model = model if isinstance(model, BoneModel) else BoneModel(mesh=model)
        self.renderer, self.model, self.fluoroscopes, self.targets = renderer, model, fluoroscopes, targets
        self.weights, self.options = weights, options or {}
        self.initial, self.pivot = initial_world_from_mesh, pivot_mm
        self.fixed = list(fixed)
        self.kinds = sorted({obj.OBJECTIVES[name].render_kind for name, w in weights.items() if w})
        self._coverage_kind = "coverage" if antialias else "silhouette"
        self._contour = contour_model(model.mesh) if {"contour", "outline"} & set(self.kinds) else None
        self._drr = DRRRenderer(renderer) if "path_length" in self.kinds else None
        self.follow_roi = tuple(v for v in follow_roi if targets[v].roi is not None)
        roi_pose = initial_world_from_mesh if roi_world_from_mesh is None else roi_world_from_mesh
        self._pivot_px = {v: self._pivot_projection(roi_pose, fluoroscopes[v]) for v in self.follow_roi}
        self._followed = {}
        sizes = {f.image_size_px for f in fluoroscopes.values()}
        # Views of one size render in one call (tiles of one framebuffer).
        self._groups = [list(fluoroscopes)] if len(sizes) == 1 else [[n] for n in fluoroscopes]
        self.sid_views = tuple(sid_views)
        self.evaluations = 0

    def views(self, x) -> dict:
        """The fluoroscopes at search point x (their SIDs moved by ``x[6:]``)."""
        if not self.sid_views:
            return self.fluoroscopes
        views = dict(self.fluoroscopes)
        for name, offset in zip(self.sid_views, np.asarray(x, dtype=float)[6:]):
            f = views[name]
            views[name] = replace(f, source_to_image_mm=f.source_to_image_mm + offset)
        return views

    def renders(self, world_from_mesh, fluoroscopes=None) -> dict:
        fluoroscopes = fluoroscopes or self.fluoroscopes
        out = {name: {} for name in fluoroscopes}
        for kind in self.kinds:
            if kind in ("contour", "outline"):
                for name, fluoro in fluoroscopes.items():
                    if "contour" not in out[name]:
                        out[name]["contour"] = projected_contour(self._contour, fluoro, world_from_mesh)
                    if kind == "outline":
                        out[name]["outline"] = silhouette_outline(out[name]["contour"])
                continue
            for group in self._groups:
                views = [fluoroscopes[n] for n in group]
                if kind == "path_length":
                    images = self._drr.render(views, [self.model] + [m for m, _ in self.fixed],
                                              [world_from_mesh] + [pose for _, pose in self.fixed])
                else:
                    render_kind = self._coverage_kind if kind == "coverage" else kind
                    images = self.renderer.render(views, self.model.mesh, world_from_mesh, render_kind)
                for name, image in zip(group, images):
                    out[name][kind] = image
        return out

    def sample_count(self) -> float:
        """How many independent residual-like terms the objective compares (for `drrreg.uncertainty`).

        Outline objectives: the target outline points every 2 px; intensity
        objectives: the ROI's pixels over 4 (image noise and the pyramid's
        block means are correlated over about 2 x 2 px).
        """
        count = 0.0
        for target in self.targets.values():
            if "path_length" in self.kinds:
                count += (target.roi.sum() if target.roi is not None else np.prod(target.image_size_px)) / 4.0
            else:
                count += len(obj.contour_points(target))
        return float(count)

    @property
    def least_squares(self) -> bool:
        """Whether the objective is a sum of squares with residuals (`residuals`): contour distances only."""
        return {n for n, w in self.weights.items() if w} == {"contour_distance"}

    def residuals(self, x) -> tuple[np.ndarray, np.ndarray]:
        """Residuals f with ``sum(f^2)`` the objective at x, and their Jacobian ``df/dx``.

        For `least_squares` objectives (`drrreg.objectives.contour_residuals`),
        analytically: the contour edges' ends move with the pose by
        `points_jacobian`, projected by `drrreg.fluoroscope.pixel_jacobian`,
        and with the SID by `drrreg.fluoroscope.pixel_sid_derivative`.  An
        empty contour gives constant residuals of the penalty and a zero Jacobian.
        """
        if not self.least_squares:
            raise ValueError(f"residuals need contour_distance as the only objective, got {self.weights}")
        self.evaluations += 1
        weight = float(self.weights["contour_distance"])
        kwargs = self.options.get("contour_distance", {})
        pose = pose_from_x(x, self.initial, self.pivot)
        views = self.views(x)
        fs, jacobians = [], []
        for name, fluoro in views.items():
            target = self.targets[name]
            segments, ends = projected_contour(self._contour, fluoro, pose, world_points=True)
            if len(segments) == 0:
                count = len(obj.contour_points(target))
                penalty = obj.contour_distance(target, segments, **kwargs)
                fs.append(np.full(count, math.sqrt(weight * penalty / max(count, 1))))
                jacobians.append(np.zeros((count, len(x))))
                continue
            f, index, t, df_dc = obj.contour_residuals(target, segments, **kwargs)
            moves = np.einsum("nij,njk->nik", pixel_jacobian(fluoro, ends.reshape(-1, 3)),
                              points_jacobian(x, ends.reshape(-1, 3), self.initial, self.pivot))
            columns = [moves]
            if name in self.sid_views:
                columns.append(pixel_sid_derivative(fluoro, segments.reshape(-1, 2))[:, :, None])
            moves = np.concatenate(columns, axis=2).reshape(len(segments), 2, 2, -1)
            dc = (1 - t)[:, None, None] * moves[index, 0] + t[:, None, None] * moves[index, 1]
            jac = np.zeros((len(f), len(x)))
            jac[:, :6] = np.einsum("ni,nik->nk", df_dc, dc[:, :, :6])
            if name in self.sid_views:
                jac[:, 6 + self.sid_views.index(name)] = np.einsum("ni,ni->n", df_dc, dc[:, :, 6])
            fs.append(math.sqrt(weight) * f)
            jacobians.append(math.sqrt(weight) * jac)
        return np.concatenate(fs), np.concatenate(jacobians)

    def _pivot_projection(self, world_from_mesh, fluoroscope) -> np.ndarray:
        T = np.asarray(world_from_mesh, dtype=float)
        return fluoroscope.project(transform_points(T, self.pivot)[None])[0]

    def targets_at(self, world_from_mesh, fluoroscopes=None) -> dict:
        """The targets, their ROIs moved with the bone in the `follow_roi` views."""
        if not self.follow_roi:
            return self.targets
        fluoroscopes = fluoroscopes or self.fluoroscopes
        targets = dict(self.targets)
        for view in self.follow_roi:
            moved = self._pivot_projection(world_from_mesh, fluoroscopes[view]) - self._pivot_px[view]
            du, dv = (int(round(d)) for d in np.nan_to_num(moved))
            key = (view, du, dv)
            if key not in self._followed:
                if len(self._followed) > 256:  # a search visits a few dozen shifts; keep memory bounded
                    self._followed.clear()
                base = self.targets[view]
                roi = _shifted(base.roi, du, dv)
                # a region pushed out of the image keeps the last one: the objective's own penalty takes over
                self._followed[key] = base.with_roi(roi) if (du, dv) != (0, 0) and roi.any() else base
            targets[view] = self._followed[key]
        return targets

    def terms(self, world_from_mesh, fluoroscopes=None) -> tuple[float, dict]:
        return obj.evaluate(self.weights, self.targets_at(world_from_mesh, fluoroscopes),
                            self.renders(world_from_mesh, fluoroscopes), self.options)

    def __call__(self, x) -> float:
        self.evaluations += 1
        try:
            return self.terms(pose_from_x(x, self.initial, self.pivot), self.views(x))[0]
        except GeometryError:  # a pose the bounds allow but the geometry does not (bone behind a source)
            return math.inf


@dataclass
class RegistrationResult:
    """Outcome of `register`.

    Attributes
    ----------
    world_from_mesh : ndarray (4, 4)
    convention : str
    rotation_deg, translation_mm : ndarray (3,)
        6-DOF pose in `convention`, rotating about `pivot_mm`.
    pivot_mm : ndarray (3,)
    objective : float
        Final weighted objective at full resolution.
    terms : dict[str, dict[str, float]]
        Unweighted value per objective term and view.
    evaluations : int
    seconds : float
    stages : list[dict]
        Per stage: algorithm, level (downsampling factor), evaluations, seconds, value, status.
    history : ndarray
        Best objective so far after each evaluation (all stages in order;
        values of different levels are not comparable).
    restarts : int
    attempts : list[dict]
        Per attempt (the first search, then each restart): ``objective``, its
        final value at full resolution, and ``x``, its final search
        coordinates (`pose_from_x`).  An attempt far from the kept one that
        ended higher found another local minimum.
    sid_mm : dict[str, float]
        With ``estimate_sid``: the fitted SID per perspective view.
    sid_profiles : dict[str, dict]
        Per such view: the objective along its SID with the pose fixed
        (``sid_mm``, ``objective`` lists), the parabola's ``curvature``
        (objective units per mm^2) and ``uncertainty_mm``, the SID change that
        raises the objective by 10% of its minimum: a measure of how flat the
        objective is along the SID (it scales with the objective's floor), not
        a standard error.
    covariance : (p, p) ndarray or None
        Of the search coordinates at the optimum (rotation vector deg, pivot
        mm, then any SIDs), from the residuals' Jacobian (contour distances) or
        the objective's Hessian (others), scaled by the residual noise
        (`drrreg.uncertainty`); None when not computed.
    standard_errors : dict
        `drrreg.uncertainty.pose_standard_errors` of it: rotation about the
        bone's own axes and each beam, translation along and across each beam.
    quality : dict
        `fit_quality`: ``flag`` ("good", "poor" or "failed"), ``reason`` and
        per view the fit in plain units.
    shell_thickness_mm : float or None
        With ``estimate_shell_thickness``: the cortical shell's thickness the
        pose was refined with.
    shell_profile : dict
        Then: ``thickness_mm`` and ``objective`` lists, the objective for
        each thickness tried at the pose before the last refit.
    """

    world_from_mesh: np.ndarray
    convention: str
    rotation_deg: np.ndarray
    translation_mm: np.ndarray
    pivot_mm: np.ndarray
    objective: float
    terms: dict
    evaluations: int
    seconds: float
    stages: list
    history: np.ndarray
    restarts: int = 0
    attempts: list = field(default_factory=list)
    sid_mm: dict = field(default_factory=dict)
    sid_profiles: dict = field(default_factory=dict)
    covariance: np.ndarray | None = None
    standard_errors: dict = field(default_factory=dict)
    quality: dict = field(default_factory=dict)
    shell_thickness_mm: float | None = None
    shell_profile: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return {
            "world_from_mesh": np.asarray(self.world_from_mesh).tolist(),
            "pose": {"convention": self.convention, "rotation_deg": np.asarray(self.rotation_deg).tolist(),
                     "translation_mm": np.asarray(self.translation_mm).tolist(),
                     "pivot_mm": np.asarray(self.pivot_mm).tolist()},
            "objective": self.objective,
            "terms": self.terms,
            "evaluations": self.evaluations,
            "seconds": self.seconds,
            "restarts": self.restarts,
            "attempts": self.attempts,
            **({"sid_mm": self.sid_mm, "sid_profiles": self.sid_profiles} if self.sid_mm else {}),
            **({"covariance": np.asarray(self.covariance).tolist(), "standard_errors": self.standard_errors}
               if self.covariance is not None else {}),
            "quality": self.quality,
            **({"shell_thickness_mm": self.shell_thickness_mm, "shell_profile": self.shell_profile}
               if self.shell_thickness_mm is not None else {}),
            "stages": self.stages,
            "history": np.asarray(self.history).tolist(),
        }


def pyramid_levels(fluoroscopes, coarse_size_px: int) -> list[int]:
    """Downsampling factors of the pyramid, coarse to 1: powers of two, 4x apart.

    The coarsest keeps the longest image side at or above `coarse_size_px`
    (and every side at 16 px or more); a 1024 px image with 64 px at the
    global stage gives [16, 4, 1].
    """
    longest = max(max(f.image_size_px) for f in fluoroscopes.values())
    shortest = min(min(f.image_size_px) for f in fluoroscopes.values())
    factor = 1
    while longest / (2 * factor) >= coarse_size_px and shortest // (2 * factor) >= 16:
        factor *= 2
    levels = [factor]
    while levels[-1] > 1:
        levels.append(max(1, levels[-1] // 4))
    return levels


def register(model, fluoroscopes: dict, targets: dict, initial_world_from_mesh, pivot_mm=None,
             settings: RegistrationSettings | None = None, renderer=None, progress=None,
             start_x=None, fixed=(), follow_roi=()) -> RegistrationResult:
    """Find the pose of a bone whose renders best match `targets`.

    Parameters
    ----------
    model : drrreg.model.BoneModel or trimesh.Trimesh
        The bone (a mesh is a uniform-density `BoneModel`), mm.
    fluoroscopes : dict[str, fluoroscope]
        The views.
    targets : dict[str, ViewTarget]
        Per view, from `drrreg.targets.make_target` (same names and image sizes).
    initial_world_from_mesh : (4, 4) array_like
        Centre of the search.
    pivot_mm : (3,) array_like, optional
        Centre of rotation in the model's frame (default: its centroid).
    settings : RegistrationSettings, optional
    renderer : drrreg.render.Renderer, optional
        Reused if given; otherwise one is created and closed.
    progress : callable, optional
        Called as ``progress(stage_description, evaluations_done, evaluations_budget)``.
    start_x : (6,) array_like, optional
        First point of the search in search coordinates (rotation vector deg,
        translation mm; see `pose_from_x`), inside the box; default 0, the
        initial pose.  With it the box stays centred on
        `initial_world_from_mesh` while the optimiser starts elsewhere.
    fixed : sequence of (BoneModel, (4, 4) array_like)
        Other bones drawn into the DRR at fixed poses (their overlap with the
        bone is then explained, not noise).
    follow_roi : dict[str, drrreg.targets.RoiSpec]
        Views whose ROI follows the bone: re-made from its projection at the
        current estimate, dilated by the spec's margin, before every stage of
        the search, and shifted with its pivot's projection within a stage
        (see `Problem`).  A ROI made once at the start is offset from the
        bone's projection at the optimum by the start's error, and its edges
        bias the weakly seen directions (a long bone's axial rotation).

    Returns
    -------
    RegistrationResult
    """
    settings = settings or RegistrationSettings()
    model = model if isinstance(model, BoneModel) else BoneModel(mesh=model)
    T0 = check_rigid(initial_world_from_mesh, "initial world_from_mesh")
    x0 = np.zeros(6) if start_x is None else np.asarray(start_x, dtype=float)
    if x0.shape != (6,) or not np.all(np.isfinite(x0)) or np.any(np.abs(x0) > settings.bounds):
        raise ValueError(f"start_x must be 6 finite values inside the search box +/-{settings.bounds.tolist()}, "
                         f"got {np.asarray(start_x).tolist()}")
    pivot = model.centroid_mm if pivot_mm is None else np.asarray(pivot_mm, dtype=float)
    follow_roi = dict(follow_roi)
    if not set(follow_roi) <= set(targets) or not all(isinstance(spec, RoiSpec) for spec in follow_roi.values()):
        raise ValueError(f"follow_roi must map view names of the targets to RoiSpecs, got {follow_roi!r}")
    fixed = [(m if isinstance(m, BoneModel) else BoneModel(mesh=m), check_rigid(T, "fixed bone's world_from_mesh"))
             for m, T in fixed]
    if set(fluoroscopes) != set(targets):
        raise ValueError(f"views {sorted(fluoroscopes)} and targets {sorted(targets)} must have the same names")
    for name, f in fluoroscopes.items():
        if tuple(targets[name].image_size_px) != tuple(f.image_size_px):
            raise ValueError(f"view {name!r}: target is {targets[name].image_size_px} px but the fluoroscope "
                             f"images are {f.image_size_px} px (width, height)")
    if settings.estimate_shell_thickness and model.drr != "shell":
        raise InputError(f"estimate_shell_thickness needs a mesh model with a cortical shell (BoneModel(mesh=..., "
                         f"shell=CorticalShell(...)), or \"shell\" in the scene's bone); {model.name!r} renders "
                         f"{model.drr!r} DRRs")
    if model.drr != "volume" or {obj.OBJECTIVES[n].render_kind for n in settings.refine_objective} != {"path_length"}:
        _warn_faceting(model, fluoroscopes, transform_points(T0, pivot))
    _warn_outside(fluoroscopes, model, T0)
    own_renderer = renderer is None
    if own_renderer:
        from .render import Renderer

        renderer = Renderer()
    try:
        # With the shell's thickness to estimate, the first fit only gives the pose its profile is taken at, and
        # a restart threshold is judged on the fit with the estimated shell: the guessed one's objective is higher.
        restart_later = settings.estimate_shell_thickness and settings.restart_threshold not in (None, "agree")
        first = _register(model, fluoroscopes, targets, T0, pivot,
                          replace(settings, uncertainty=False, restarts=0 if restart_later else settings.restarts)
                          if settings.estimate_shell_thickness else settings,
                          renderer, progress, x0, fixed, follow_roi)
        if settings.second_stage_range is not None:
            deg, mm = settings.second_stage_range
            wider = replace(settings, rotation_range_deg=deg, translation_range_mm=mm, second_stage_range=None)
            second = _register(model, fluoroscopes, targets, first.world_from_mesh, pivot, wider, renderer, progress,
                               np.zeros(6), fixed, follow_roi)
            first = _joined(second if second.objective < first.objective else first, first, second)
        if not settings.estimate_shell_thickness:
            return first
        # The first fit's pose leans towards its guessed thickness: profile and refit until the estimate settles.
        local = replace(settings, global_algorithm=None, restarts=0, restart_threshold=None, second_stage_range=None,
                        estimate_shell_thickness=False)
        # One model (and inner surface) per thickness, for every round's profile and refit.
        with_shell = functools.cache(lambda t: BoneModel(mesh=model.mesh, shell=replace(model.shell, thickness_mm=t),
                                                         name=model.name))
        shelled = model
        for round_ in range(_SHELL_ROUNDS):
            thickness, profile = _shell_profile(renderer, shelled, with_shell, fluoroscopes, targets,
                                                first.world_from_mesh, pivot, settings, fixed, follow_roi)
            if round_ and abs(thickness - shelled.shell.thickness_mm) < _SHELL_SETTLED_MM:
                break
            shelled = with_shell(thickness)
            second = _register(shelled, fluoroscopes, targets, first.world_from_mesh, pivot, local, renderer,
                               progress, np.zeros(6), fixed, follow_roi)
            first = _joined(second, first, second)
        for restart in range(settings.restarts if restart_later else 0):
            if first.objective <= settings.restart_threshold:
                break
            again = _register(shelled, fluoroscopes, targets, T0, pivot,
                              replace(settings, restarts=0, estimate_shell_thickness=False,
                                      seed=settings.seed + 1 + restart), renderer, progress, x0, fixed, follow_roi)
            first = _joined(again if again.objective < first.objective else first, first, again, restarted=True)
        if restart_later:
            _warn_restarts(first.restarts)
        return replace(first, shell_thickness_mm=shelled.shell.thickness_mm, shell_profile=profile)
    finally:
        if own_renderer:
            renderer.close()


def _joined(kept: RegistrationResult, first: RegistrationResult, second: RegistrationResult,
            restarted: bool = False) -> RegistrationResult:
    """`kept` with the evaluations, time, stages and history of two registrations run one after the other.

    The attempts are the first's (searches from the user's initial pose), and the second's too when it
    `restarted` the search from there."""
    last = max([s.get("stage", 1) for s in first.stages], default=1)
    return replace(kept, evaluations=first.evaluations + second.evaluations, seconds=first.seconds + second.seconds,
                   restarts=first.restarts + (1 + second.restarts if restarted else 0),
                   attempts=first.attempts + (second.attempts if restarted else []),
                   stages=[{**s, "stage": s.get("stage", 1)} for s in first.stages]
                   + [{**s, "stage": last + 1} for s in second.stages],
                   history=np.r_[first.history, second.history])


def _rois_at(renderer, model, fluoroscopes, targets, follow_roi, pose, pivot) -> dict:
    """The targets, the ROIs of the `follow_roi` views re-made from the bone's projection at `pose`."""
    moved = dict(targets)
    for name, spec in follow_roi.items():
        try:
            roi = projection_roi(renderer, model, fluoroscopes[name], pose, spec.margin_px, spec.margin_mm, pivot)
            moved[name] = targets[name].with_roi(roi)
        except (GeometryError, ValueError):  # out of the view, or nothing left after exclusions: keep the ROI
            pass
    return moved


#: Cortical thicknesses (mm) `estimate_shell_thickness` tries: metaphyses' ~1 mm to long bones' shafts' 5 mm.
SHELL_THICKNESSES_MM = (1.0, 1.5, 2.0, 2.5, 3.0, 3.5, 4.0, 5.0)
#: At most this many profiles and refits; the estimate has settled when it moves less than this (mm).
_SHELL_ROUNDS, _SHELL_SETTLED_MM = 3, 0.1


def _shell_profile(renderer, model, with_shell, fluoroscopes, targets, pose, pivot, settings, fixed, follow_roi):
    """The shell thickness (mm) whose DRR at `pose` fits best, and the profile: objective per thickness tried.

    Each `SHELL_THICKNESSES_MM` is tried (`with_shell(thickness)`: the model
    with that shell), then the vertex of the parabola through the lowest and
    its neighbours; following ROIs are re-made at `pose` from `model`.
    """
    targets = _rois_at(renderer, model, fluoroscopes, targets, follow_roi, pose, pivot)

    def value(thickness):
        return Problem(renderer, with_shell(thickness), fluoroscopes, targets, settings.refine_objective, pose, pivot,
                       settings.objective_options, settings.antialias, fixed=fixed)(np.zeros(6))

    tried = {t: value(t) for t in SHELL_THICKNESSES_MM}
    grid = list(tried)
    i = min(range(len(grid)), key=lambda k: tried[grid[k]])
    if 0 < i < len(grid) - 1:
        (a, b, c), (fa, fb, fc) = grid[i - 1:i + 2], (tried[t] for t in grid[i - 1:i + 2])
        denominator = (b - a) * (fb - fc) - (b - c) * (fb - fa)
        if denominator != 0:
            vertex = b - 0.5 * ((b - a) ** 2 * (fb - fc) - (b - c) ** 2 * (fb - fa)) / denominator
            if a < vertex < c:
                tried[round(float(vertex), 3)] = value(round(float(vertex), 3))
    best = min(tried, key=tried.get)
    order = sorted(tried)
    return float(best), {"thickness_mm": order, "objective": [float(tried[t]) for t in order]}


def _register(model, fluoroscopes, targets, T0, pivot, settings, renderer, progress, x0, fixed, follow_roi):
    start = time.perf_counter()
    levels = pyramid_levels(fluoroscopes, settings.coarse_size_px)
    light = model
    kinds = {obj.OBJECTIVES[n].render_kind for n in {**settings.objective, **settings.refine_objective}}
    needs_mesh = kinds != {"path_length"} or model.drr != "volume"
    if (needs_mesh and settings.global_faces and len(model.mesh.faces) > 1.5 * settings.global_faces
            and len(levels) > 1):
        light = BoneModel(mesh=levels_of_detail(model.mesh, [settings.global_faces])[0], volume=model.volume,
                          shell=model.shell, name=model.name)
    views = {f: {n: v.downsampled(f) for n, v in fluoroscopes.items()} for f in levels}
    pyramid = {f: {n: t.downsampled(f) for n, t in targets.items()} for f in levels}

    sid_views = [n for n, f in fluoroscopes.items() if f.projection == "perspective"] if settings.estimate_sid else []

    def problem(level, weights, level_targets=None, roi_pose=None):
        return Problem(renderer, light if level > 1 else model, views[level],
                       pyramid[level] if level_targets is None else level_targets, weights, T0, pivot,
                       settings.objective_options, settings.antialias, sid_views, fixed, list(follow_roi), roi_pose)

    search = problem(levels[0], settings.objective)
    refine = {f: problem(f, settings.refine_objective) for f in levels}

    def refine_at(level, x):
        """The refinement problem of a level, its following ROIs re-made at x."""
        if not follow_roi:
            return refine[level]
        pose = pose_from_x(x, T0, pivot)
        moved = _rois_at(renderer, model, fluoroscopes, targets, follow_roi, pose, pivot)
        return problem(level, settings.refine_objective, {n: t.downsampled(level) for n, t in moved.items()}, pose)
    extra = len(sid_views)
    upper = np.r_[settings.bounds, [settings.sid_range_mm] * extra]
    lower = -upper
    x0 = np.r_[x0, np.zeros(extra)]
    xtol = np.r_[[settings.xtol_deg] * 3, [settings.xtol_mm] * 3, [10 * settings.xtol_mm] * extra]
    stages, history = [], []
    budget = ((settings.global_max_evals if settings.global_algorithm else 0)
              + (settings.local_max_evals * len(levels) if settings.local_algorithm else 0))
    done = 0

    def run(problem, level, algorithm, x0, max_evals, seed, step=None):
        nonlocal done

        def traced(evaluate):
            def fun(x):
                value = evaluate(x)
                if progress is not None:
                    progress(f"{algorithm} @1/{level}", done + problem.evaluations - first, budget)
                return value
            return fun

        first = problem.evaluations
        local = algorithm.startswith("LN_")
        if algorithm == LEAST_SQUARES:
            res = least_squares(traced(problem.residuals), lower, upper, x0, max_evals)
        else:
            res = minimize(traced(problem), lower, upper, x0, algorithm, max_evals, seed,
                           xtol_abs=xtol if local else None, ftol_rel=settings.ftol_rel if local else None,
                           ftol_abs=settings.ftol_abs if local else None, max_seconds=settings.max_seconds,
                           initial_step=step, population=settings.population)
        done += res.evaluations
        stages.append({"algorithm": algorithm, "level": level, "evaluations": res.evaluations,
                       "seconds": res.seconds, "value": res.value, "status": res.status})
        history.extend(res.history.tolist())
        return res

    best = None
    attempt = 0
    attempts = []
    agreed = False
    for attempt in range(settings.restarts + 1):
        x = x0
        if settings.global_algorithm:
            x = run(search, levels[0], settings.global_algorithm, x,
                    settings.global_max_evals, settings.seed + attempt).x
        if settings.local_algorithm:
            # Steps of a few coarse pixels: the staircase of whole-pixel renders would
            # stall a smaller first step.  Derivative-free refinement runs the last level
            # twice: a fresh trust region leaves the shallow local minima of the flattest
            # direction (the rotation about a long bone's axis).
            for level in levels + ([] if settings.local_algorithm == LEAST_SQUARES else [1]):
                # SID moves the image 1/magnification as much as the bone: ten times the step.
                step = np.minimum(upper / 4, np.r_[np.full(6, 0.5 * level), np.full(extra, 5.0 * level)])
                final = refine_at(level, x)
                x = run(final, level, settings.local_algorithm, x, settings.local_max_evals,
                        settings.seed + attempt, step).x
        else:
            final = refine_at(1, x)
        pose = pose_from_x(x, T0, pivot)
        value, terms = final.terms(pose, final.views(x))
        attempts.append({"objective": float(value), "x": np.asarray(x, dtype=float).tolist()})
        if best is None or value < best[0]:
            best = (value, terms, pose, x, final)
        if settings.restart_threshold == "agree":
            agreed = any(_agree(x, earlier["x"]) for earlier in attempts[:-1])
            if agreed:
                break
        elif settings.restart_threshold is None or best[0] <= settings.restart_threshold:
            break
    value, terms, pose, x, final = best
    covariance = None
    if settings.uncertainty:
        began, values = time.perf_counter(), []
        covariance, polished = _covariance(final, x, value, lower, upper, values)
        moved = not np.array_equal(polished, x)
        if moved:
            x, pose = polished, pose_from_x(polished, T0, pivot)
            value, terms = final.terms(pose, final.views(x))
        stages.append({"algorithm": "uncertainty", "level": 1, "evaluations": len(values),
                       "seconds": time.perf_counter() - began, "value": float(value),
                       "status": "moved by the Newton step and line search" if moved else "covariance"})
        history.extend(values)
    rotation, translation = pose_parameters(pose, settings.convention, pivot)
    fitted = final.views(x)
    errors = ({} if covariance is None else
              pose_standard_errors(covariance, pose, beam_directions(fitted, transform_points(pose, pivot))))
    on_bound = bool(np.any(np.abs(np.asarray(x)[:6]) >= 0.999 * settings.bounds))
    unconfirmed = len(attempts) if settings.restart_threshold == "agree" and not agreed else 0
    quality = fit_quality(terms, targets, fitted, transform_points(pose, pivot), on_bound, settings.objective_options,
                          unconfirmed)
    _warn(quality, errors, attempt, fitted, settings.restart_threshold == "agree")
    return RegistrationResult(pose, settings.convention, rotation, translation, pivot, float(value), terms,
                              sum(s["evaluations"] for s in stages), time.perf_counter() - start, stages,
                              np.asarray(history), attempt, attempts,
                              sid_mm={n: fitted[n].source_to_image_mm for n in sid_views},
                              sid_profiles={n: _sid_profile(final, x, 6 + i, lower, upper)
                                            for i, n in enumerate(sid_views)},
                              covariance=covariance, standard_errors=errors, quality=quality)


#: Two searches agree on a pose when they end within these of each other (search coordinates, deg and mm):
#: wide enough for the spread of one basin along its flattest direction (up to 1.7 deg about the humerus's
#: long axis on the realistic-radiograph benchmark), narrower than the distance to other basins there.
AGREEMENT_DEG, AGREEMENT_MM = 2.0, 2.0


def _agree(x, y) -> bool:
    d = np.abs(np.asarray(x, dtype=float)[:6] - np.asarray(y, dtype=float)[:6])
    return bool(np.all(d[:3] <= AGREEMENT_DEG) and np.all(d[3:] <= AGREEMENT_MM))


#: Fit-quality thresholds: RMS outline distance (px) and correlation (1 - loss) of a good and of a poor fit.
#: Registered real radiographs correlate less than synthetic ones (soft tissue, the carpus and beads are in
#: no DRR): the wrist's radius and ulna at their optimum have a gradient correlation of 0.37-0.41 a view.
GOOD_RMS_PX, POOR_RMS_PX = 1.0, 3.0
GOOD_CORRELATION, POOR_CORRELATION = 0.3, 0.15


def fit_quality(terms: dict, targets: dict, fluoroscopes: dict, pivot_world, on_bound: bool = False,
                options: dict | None = None, unconfirmed_searches: int = 0) -> dict:
    """How well a registration's renders fit each view, in plain units, and a flag with its reason.

    Per view: ``rms_px`` and ``rms_mm`` (at the bone) of the outline distance
    for ``contour_distance`` / ``distance`` terms, ``iou`` for the overlap
    terms, ``correlation`` (1 - loss) for ``ncc``, ``gradient_correlation``
    and ``local_ncc``.  The flag is "failed" when the pose ended on the
    search box's bound or a view shows a penalty (the bone left the view),
    "poor" when a view's RMS exceeds `GOOD_RMS_PX` or its correlation is
    below `GOOD_CORRELATION`, else "good" (beyond `POOR_RMS_PX` /
    `POOR_CORRELATION`: "failed").  `unconfirmed_searches` global searches
    that ended in as many poses (``restart_threshold="agree"``) make it at best "poor".
    """
    views = {name: {} for name in fluoroscopes}
    flag, reasons = "good", []
    far = False  # a view far from any fit: most often units or geometry

    def worse(new: str, why: str) -> None:
        nonlocal flag
        order = ("good", "poor", "failed")
        if order.index(new) > order.index(flag):
            flag = new
        reasons.append(why)

    for term, per_view in terms.items():
        for view, value in per_view.items():
            f, objective = fluoroscopes[view], obj.OBJECTIVES[term]
            bound = objective.bound(targets[view], **{**objective.options, **(options or {}).get(term, {})})
            if value >= obj.PENALTY_OFFSET * bound:
                worse("failed", f"view {view}: the bone leaves the view or its render is empty ({term} = {value:.3g})")
                far = True
                continue
            if term in ("contour_distance", "distance"):
                rms = math.sqrt(max(value, 0.0))
                mm_per_px = 1.0 / float(np.mean(np.linalg.svd(pixel_jacobian(f, np.asarray(pivot_world)[None])[0],
                                                              compute_uv=False)))
                views[view].update(rms_px=rms, rms_mm=rms * mm_per_px)
                if rms > GOOD_RMS_PX:
                    far = far or rms > POOR_RMS_PX
                    worse("poor" if rms <= POOR_RMS_PX else "failed",
                          f"view {view}: RMS outline distance {rms:.2f} px ({rms * mm_per_px:.2f} mm at the bone)")
            elif term in ("iou", "contour_iou"):
                views[view]["iou"] = 1.0 - value
            elif term in ("ncc", "gradient_correlation", "local_ncc"):
                corr = 1.0 - value
                views[view][f"{term}_correlation"] = corr
                if corr < GOOD_CORRELATION:
                    worse("poor" if corr >= POOR_CORRELATION else "failed",
                          f"view {view}: {term} correlation {corr:.2f} only")
    if far:
        reasons.append("far from any fit: check the initial pose, the mesh's units (mesh_scale) and the "
                       "fluoroscope's geometry")
    if on_bound:
        worse("failed", "the pose ended on the search box's bound: widen the search or check the initial pose "
                        "(mesh units, fluoroscope geometry)")
    if unconfirmed_searches:
        worse("poor", f"{unconfirmed_searches} global searches ended in {unconfirmed_searches} different poses "
                      "(the lowest objective is kept): check the start, widen the search or add restarts")
    return {"flag": flag, "reason": "; ".join(reasons) or "every view fits", "views": views}


def _warn(quality: dict, errors: dict, restarts: int, fluoroscopes: dict, agreeing: bool = False) -> None:
    """Say, through logging, what a result's reader must know (and what to do about it)."""
    if quality["flag"] != "good":
        _log.warning("fit %s: %s", quality["flag"], quality["reason"])
    _warn_restarts(restarts, agreeing)
    if len(fluoroscopes) == 1 and errors:
        # Always: a sub-mm standard error still hid depth errors of 3-4 of them (the model's and the
        # target's systematic errors are in no standard error), and in-plane errors are far smaller.
        (view,) = errors["views"].values()
        along, across = view["translation_along_beam_mm"], view["translation_across_beam_mm"]
        _log.warning("single plane: the depth along the beam is weakly determined (standard error %.3g mm, %.0fx "
                     "the %.2g mm across it; errors of the model or the target add to it); add a second view or "
                     "trust the in-plane pose only", along, along / across if across > 0 else math.inf, across)


def _warn_restarts(restarts: int, agreeing: bool = False) -> None:
    if restarts and agreeing:
        _log.info("%d global searches until two agreed on the pose", restarts + 1)
    elif restarts:
        _log.warning("the global search was restarted %d time(s): the first fit's objective was above "
                     "restart_threshold (each restart costs another search; a start nearer the pose, or a wider "
                     "first search, saves them)", restarts)


def _warn_outside(fluoroscopes: dict, model: BoneModel, world_from_mesh) -> None:
    """Warn of the views whose image no part of the bone projects into at the initial pose.

    A bone whose centre lies outside the image while part of it is in view
    (a humeral shaft leaving the field) is not warned of.
    """
    vertices = np.asarray(model.mesh.vertices, dtype=float)
    points = transform_points(world_from_mesh, vertices[::max(1, len(vertices) // 2000)])
    centre = transform_points(world_from_mesh, model.centroid_mm)
    for name, f in fluoroscopes.items():
        w, h = f.image_size_px
        u, v = f.project(points).T
        if np.any((-0.5 <= u) & (u <= w - 0.5) & (-0.5 <= v) & (v <= h - 0.5)):  # NaN (behind the source): not
            continue
        cu, cv = f.project(centre[None])[0]
        _log.warning("view %s: the bone projects outside the %dx%d px image at the initial pose (its centre at "
                     "%.0f, %.0f px): check the initial pose, the mesh's units and the fluoroscope", name, w, h, cu, cv)


#: A mesh whose facets put its outline this far (px) off a smooth bone's is warned about.
FACET_WARNING_PX = 0.5
_faceting_warned = weakref.WeakSet()  # meshes already warned about: tracking registers every frame


def _warn_faceting(model: BoneModel, fluoroscopes: dict, point_world) -> None:
    """Warn (once per mesh) when the mesh's facets are coarse for the views' pixels at the bone."""
    px_per_mm = {name: float(np.mean(np.linalg.svd(pixel_jacobian(f, np.asarray(point_world)[None])[0],
                                                   compute_uv=False))) for name, f in fluoroscopes.items()}
    view = max(px_per_mm, key=px_per_mm.get)
    deviation_mm = facet_deviation_mm(model.mesh)
    error_px = deviation_mm * px_per_mm[view]
    if error_px <= FACET_WARNING_PX or model.mesh in _faceting_warned:
        return
    _faceting_warned.add(model.mesh)
    _log.warning("mesh %r (%d faces) is faceted coarsely for these images: its facets depart from a smooth surface "
                 "by about %.2f mm, %.1f px at the bone in view %s, so expect outline errors of that size and poses "
                 "off by degrees about the bone's long axis; subdivide it (drrreg mesh MESH --subdivide 2 --out "
                 "SMOOTH.stl, or drrreg.mesh.smooth_subdivide) or use a finer mesh",
                 model.mesh.metadata.get("name") or model.name,
                 len(model.mesh.faces), deviation_mm, error_px, view)


#: Finite-difference steps of the Hessian: rotation deg, translation mm, SID mm.  Wide enough that
#: the renders' sampling noise (about 3e-5 in a volume DRR's gradient correlation) stays small against
#: the second differences of the flattest direction: at 0.05 deg it made a humerus's axial rotation
#: look 3x better determined than it is; 0.25 and 0.5 agree within 2%.
_HESSIAN_STEP = (0.25, 0.25, 0.5)


#: The Newton step's longest move (deg and mm in x, Euclidean) trusted, and the line search along the
#: flattest direction after it: samples over +/- this (deg or mm along a unit direction).
_NEWTON_REACH = 2.0
_VALLEY_SPAN, _VALLEY_SAMPLES = 1.5, 9


def _covariance(problem: Problem, x, value: float, lower, upper, values: list) -> tuple[np.ndarray, np.ndarray]:
    """The covariance of the search coordinates at the optimum x (see `drrreg.uncertainty`), and x polished.

    Without residuals the objective's finite-difference derivatives give the
    covariance, a Newton step from x (`_newton_step`) and then a line search
    along the Hessian's flattest direction (`_along_flattest`); x is returned
    unchanged where neither lowers the objective.  The objective's value at
    every evaluation is appended to `values` (the registration's history).
    """
    if problem.least_squares:
        f, jacobian = problem.residuals(x)
        values.append(float(f @ f))
        # each view's residuals run along its outline, where neighbouring errors are correlated
        runs = [len(obj.contour_points(problem.targets[n])) for n in problem.views(x)]
        return covariance_from_residuals(f, jacobian, runs), x

    def evaluate(y):
        values.append(problem(y))
        return values[-1]

    x = np.asarray(x, dtype=float)
    step = np.r_[[_HESSIAN_STEP[0]] * 3, [_HESSIAN_STEP[1]] * 3, [_HESSIAN_STEP[2]] * (len(x) - 6)]
    value, gradient, H = derivatives(evaluate, x, step)
    x, value = _newton_step(evaluate, x, value, gradient, H, lower, upper)
    x, value = _along_flattest(evaluate, x, value, H, lower, upper)
    return covariance_from_hessian(value, H, problem.sample_count()), x


def _newton_step(problem, x, value: float, gradient, hess, lower, upper) -> tuple[np.ndarray, float]:
    """The lowest of x and two points along its Newton direction, with that point's objective.

    A derivative-free search stops anywhere along a valley whose floor falls
    little between its last steps: a long bone's axial rotation under
    gradient correlation is 30-100x flatter than the other directions, and
    BOBYQA stopped up to 1 deg along it on the realistic-radiograph benchmark
    while the objective still fell 1e-3 towards the truth, 200x the DRR's
    sampling noise.  The Hessian's curvatures, made positive (1e-6 of the
    largest at least) and the step cut to `_NEWTON_REACH`, give the direction;
    its full step and the vertex of the parabola through x (value and slope)
    and that step's value are tried, inside the bounds.
    """
    w, V = np.linalg.eigh(0.5 * (hess + hess.T))
    w = np.maximum(np.abs(w), 1e-6 * np.abs(w).max(initial=0.0))
    if not np.all(np.isfinite(w)) or not np.all(np.isfinite(gradient)) or not w.max() > 0:
        return x, value
    direction = -(V / w) @ (V.T @ gradient)
    direction *= min(1.0, _NEWTON_REACH / max(float(np.linalg.norm(direction)), 1e-300))
    slope = float(gradient @ direction)
    if not slope < 0:
        return x, value
    best = (value, x)
    full = np.clip(x + direction, lower, upper)
    f1 = problem(full)
    best = min(best, (f1, full), key=lambda c: c[0])
    curvature = f1 - value - slope  # of f(x + a d) = value + slope a + curvature a^2
    if curvature > 0 and -slope / (2 * curvature) < 0.9:
        vertex = np.clip(x - slope / (2 * curvature) * direction, lower, upper)
        best = min(best, (problem(vertex), vertex), key=lambda c: c[0])
    return best[1], best[0]


def _along_flattest(problem, x, value: float, hess, lower, upper) -> tuple[np.ndarray, float]:
    """x moved to the lowest of samples along the Hessian's flattest direction and their parabola's vertex.

    The valley of a long bone's axial rotation holds shallow minima a few
    tenths of a degree apart: BOBYQA and the Newton step stayed in one
    0.18 deg from, and 1.2e-4 above, the lowest on the realistic-radiograph
    benchmark.  Samples spread over +/- `_VALLEY_SPAN`
    step over them.  Returns ``(x, value)``, unchanged if nothing is lower.
    """
    direction = np.linalg.eigh(0.5 * (hess + hess.T))[1][:, 0]
    ts = np.array([t for t in np.linspace(-_VALLEY_SPAN, _VALLEY_SPAN, _VALLEY_SAMPLES)
                   if np.all((lower <= x + t * direction) & (x + t * direction <= upper))])
    if len(ts) < 3:
        return x, value
    f = np.array([value if t == 0 else problem(x + t * direction) for t in ts])
    a, b, _ = np.polyfit(ts, f, 2)
    vertex = float(np.clip(-b / (2 * a), ts.min(), ts.max())) if a > 0 else float(ts[np.argmin(f)])
    candidates = [(problem(x + vertex * direction), vertex), (float(f.min()), float(ts[np.argmin(f)]))]
    lowest, t = min(candidates)
    return (x + t * direction, lowest) if lowest < value else (x, value)


def beam_directions(fluoroscopes: dict, point_world) -> dict:
    """Per view, the unit direction of the ray from the X-ray source through `point_world` (mm)."""
    out = {}
    for name, f in fluoroscopes.items():
        d = np.asarray(point_world, dtype=float) - f.source_position_mm if f.projection == "perspective" \
            else np.asarray(f.direction, dtype=float)
        out[name] = d / np.linalg.norm(d)
    return out


def _sid_profile(problem, x, index, lower, upper, half_width_mm: float = 20.0, samples: int = 11) -> dict:
    """The objective along one SID parameter about the optimum, the others fixed."""
    offsets = np.linspace(max(lower[index], x[index] - half_width_mm), min(upper[index], x[index] + half_width_mm),
                          samples)
    values = []
    for offset in offsets:
        xi = np.array(x, dtype=float)
        xi[index] = offset
        values.append(problem(xi))
    values = np.asarray(values)
    nominal = problem.fluoroscopes[problem.sid_views[index - 6]].source_to_image_mm
    curvature = float(np.polyfit(offsets - x[index], values, 2)[0])
    rise = 0.1 * max(float(values.min()), 1e-12)
    return {"sid_mm": (nominal + offsets).tolist(), "objective": values.tolist(), "curvature": curvature,
            "uncertainty_mm": float(np.sqrt(rise / curvature)) if curvature > 0 else float("inf")}


def projection_roi(renderer, model, fluoroscope, world_from_mesh, margin_px: float | None = None,
                   margin_mm: float | None = None, pivot_mm=None) -> np.ndarray:
    """The bone's silhouette at a pose, dilated by a margin: the default ROI of the intensity objectives.

    Parameters
    ----------
    renderer : drrreg.render.Renderer
    model : drrreg.model.BoneModel or trimesh.Trimesh
    fluoroscope : fluoroscope
    world_from_mesh : (4, 4) array_like
    margin_px, margin_mm : float
        The dilation in pixels, or in mm at the bone (converted with the
        view's magnification at the pivot); one of them.
    pivot_mm : (3,) array_like, optional
        Where the mm margin is measured (default: the model's centroid).

    Returns
    -------
    (h, w) bool ndarray
    """
    model = model if isinstance(model, BoneModel) else BoneModel(mesh=model)
    if (margin_px is None) == (margin_mm is None):
        raise InputError("give one of margin_px or margin_mm")
    T = np.asarray(world_from_mesh, dtype=float)
    if margin_mm is not None:
        pivot = model.centroid_mm if pivot_mm is None else np.asarray(pivot_mm, dtype=float)
        J = pixel_jacobian(fluoroscope, transform_points(T, pivot)[None])[0]  # px per mm, (2, 3)
        margin_px = float(margin_mm) * float(np.mean(np.linalg.svd(J, compute_uv=False)))
    silhouette = np.asarray(renderer.render(fluoroscope, model.mesh, T, "silhouette"), dtype=bool)
    if not silhouette.any():
        raise GeometryError("the bone does not project into the view at its initial pose: check the initial pose "
                            "and the fluoroscope (units, world_from_source)")
    return ndimage.distance_transform_edt(~silhouette) <= float(margin_px)


def targets_from_scene(scene, polarity: str = "dark", renderer=None, bone=None, world_from_mesh=None) -> dict:
    """`ViewTarget` per view of a loaded scene, from its image, mask or contour files.

    A view whose ROI is a `drrreg.io.scene.RoiSpec` (the bone's projection,
    dilated) gets it from `projection_roi` of `bone` (default: the scene's
    first bone to register) at `world_from_mesh` (default: its initial pose),
    drawn with `renderer`; so does an image target without any ROI, with a
    margin of `DEFAULT_ROI_MARGIN_MM`.

    Raises
    ------
    ValueError
        A view without target data, an unreadable file, or one whose size is
        not the fluoroscope's image size (the message names view and file).
    """
    bone = bone or scene.primary
    pose = bone.initial_world_from_mesh if world_from_mesh is None else world_from_mesh
    targets = {}
    for name, view in scene.views.items():
        try:
            data = read_view_targets(view)
            if "image" in data:
                data["polarity"] = polarity
                spec = view.roi if isinstance(view.roi, RoiSpec) else (
                    RoiSpec(margin_mm=DEFAULT_ROI_MARGIN_MM) if view.roi is None else None)
                if spec is not None:
                    if renderer is None:
                        raise InputError("a ROI from the bone's projection needs a renderer")
                    data["roi"] = projection_roi(renderer, bone.model, view.fluoroscope, pose, spec.margin_px,
                                                 spec.margin_mm, bone.pivot_mm)
            targets[name] = make_target(view.fluoroscope.image_size_px, **data)
        except (OSError, ValueError) as exc:
            raise InputError(f"{scene.path}: view {name!r}: {exc}") from None
    return targets


#: mm at the bone around its projection that an image target's default ROI keeps.
DEFAULT_ROI_MARGIN_MM = 10.0


def register_bones(scene, renderer=None, progress=None, **overrides) -> dict:
    """Register every bone of a loaded scene that has ``register``, one after another; ``{name: RegistrationResult}``.

    Each bone is registered with the others drawn into the DRR at their
    latest poses (initial, or registered earlier in the round); the scene's
    ``passes`` repeats the round.  Keyword overrides replace settings of the
    scene file (e.g. ``seed=3``).
    """
    settings = settings_from_options(scene.registration_options, str(scene.path), **overrides)
    needs_image = any(obj.OBJECTIVES[n].needs == "image" for n in {**settings.objective, **settings.refine_objective})
    own_renderer = renderer is None
    if own_renderer:
        from .render import Renderer

        renderer = Renderer()
    try:
        poses = {b.name: b.initial_world_from_mesh for b in scene.bones}
        results = {}
        for _ in range(scene.passes):
            for bone in (b for b in scene.bones if b.register):
                targets = targets_from_scene(scene, scene.settings.get("polarity", "dark"), renderer, bone,
                                             poses[bone.name])
                for name, target in targets.items():
                    if target.has_silhouette is False and not needs_image:
                        raise InputError(f"{scene.path}: view {name!r} has a grey image only; outline objectives "
                                         "need a mask or contour, or use the intensity objectives ('ncc', "
                                         "'gradient_correlation', 'local_ncc', 'mutual_information')")
                fixed = [(b.model, poses[b.name]) for b in scene.bones if b is not bone]
                follow = {n: v.roi for n, v in scene.views.items() if isinstance(v.roi, RoiSpec) and v.roi.follow}
                result = register(bone.model, scene.fluoroscopes, targets, poses[bone.name], bone.pivot_mm,
                                  settings, renderer, progress, fixed=fixed, follow_roi=follow)
                poses[bone.name] = result.world_from_mesh
                results[bone.name] = result
        return results
    finally:
        if own_renderer:
            renderer.close()


def register_scene(scene, renderer=None, progress=None, **overrides) -> RegistrationResult:
    """`register` with everything a loaded scene (`drrreg.io.scene.load_scene`) gives: its one bone to register.

    Keyword overrides replace settings of the scene file (e.g. ``seed=3``).
    Scenes that register several bones use `register_bones`.
    """
    registered = [b.name for b in scene.bones if b.register]
    if len(registered) > 1:
        raise InputError(f"{scene.path}: the scene registers {len(registered)} bones ({', '.join(registered)}): "
                         "use register_bones")
    return register_bones(scene, renderer, progress, **overrides)[registered[0]]
