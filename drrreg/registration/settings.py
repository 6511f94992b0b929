"""How a registration searches: `RegistrationSettings`, the scene file's search, objective and optimizer."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .. import objectives as obj
from ..errors import InputError
from ..optimize import GLOBAL_ALGORITHMS, LEAST_SQUARES, LOCAL_ALGORITHMS

__all__ = ["RegistrationSettings", "settings_from_options"]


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
    finest_size_px : int or None
        Longest image side at the finest level, where the last refinement,
        the uncertainty and the polish run.  None: for a CT volume, from its
        voxels (`drrreg.registration.stages.levels_for`), else the full
        images.  The level used is reported as `RegistrationResult.finest_size_px`.
    hypotheses : int or None
        Distinct poses carried from the global search through the finer levels
        (`drrreg.registration.stages`): its best point, the lowest points of its
        other basins and the initial pose; the finest level's objective chooses.
        None: 3 when the refinement compares grey images (DRRs), whose coarse
        levels have minima of their own, else 1.
    axial_starts, axial_range_mm : int, float
        The axial scan (`drrreg.registration.stages`): the initial pose, and
        the global search's best, turned about the bone's long axis (its
        surface's main direction) by ``360 k / axial_starts`` deg, k = 0 ...
        axial_starts - 1 (a full turn; 0 or 1: no turn), and slid along it in
        steps of `drrreg.registration.stages.AXIAL_STEP_MM` within +/-
        `axial_range_mm` (0: no slide), scored at the coarsest level; the
        `hypotheses` best grid poses join the search's.  For a start whose
        roll or position along the axis is a guess (the wrist's radius: 37
        deg and 17 mm off).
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
        finite-difference derivatives (73 evaluations at the finest level)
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
    finest_size_px: int | None = None
    hypotheses: int | None = None
    axial_starts: int = 0
    axial_range_mm: float = 0.0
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
        for name, most in (("rotation_range_deg", 180.0), ("translation_range_mm", 1000.0)):
            arr = np.broadcast_to(np.asarray(getattr(self, name), dtype=float), (3,))
            if not np.all(np.isfinite(arr)) or np.any(arr <= 0):
                raise ValueError(f"{name} must be positive (a search range of 0 or less is empty), got {getattr(self, name)!r}")
            if np.any(arr < 1e-6) or np.any(arr > most):  # a wider box overflows nlopt's, a narrower one is no search
                raise InputError(f"{name} must be from 1e-06 to {most:g}, got {getattr(self, name)!r}")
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
        if isinstance(self.axial_range_mm, bool) or not isinstance(self.axial_range_mm, (int, float)) or not (
                0 <= self.axial_range_mm <= 1000):
            raise InputError(f"axial_range_mm must be a distance in mm from 0 to 1000, got {self.axial_range_mm!r}")
        if not (np.isfinite(self.sid_range_mm) and 0 < self.sid_range_mm <= 1000):
            raise ValueError(f"sid_range_mm must be positive and at most 1000, got {self.sid_range_mm!r}")
        # nlopt stops at once or never on tolerances beyond these, or refuses them
        for name, least, most, optional in (("xtol_deg", 1e-12, 10.0, False), ("xtol_mm", 1e-12, 10.0, False),
                                            ("ftol_rel", 1e-15, 0.5, True), ("ftol_abs", 1e-12, 1e6, True)):
            value = getattr(self, name)
            if not (optional and value is None) and (isinstance(value, bool) or not isinstance(value, (int, float))
                                                     or not least <= value <= most):
                raise InputError(f"{name} must be a number from {least:g} to {most:g}{' or null' if optional else ''}, "
                                 f"got {value!r}")
        if self.population is not None and (isinstance(self.population, bool) or not isinstance(self.population, int)
                                            or not 1 <= self.population <= 100_000):
            raise InputError(f"population must be a whole number from 1 to 100000 or null, got {self.population!r}")
        if self.hypotheses is None:
            grey = {obj.OBJECTIVES[n].render_kind for n, w in self.refine_objective.items() if w} == {"path_length"}
            self.hypotheses = 3 if grey else 1
        for name, least in (("global_max_evals", 1), ("local_max_evals", 1), ("coarse_size_px", 1), ("seed", 0),
                            ("restarts", 0), ("hypotheses", 1), ("axial_starts", 0)):
            value = getattr(self, name)
            try:
                whole = not isinstance(value, bool) and int(value) == value and least <= int(value) < 2 ** 32
            except (TypeError, ValueError, OverflowError):
                whole = False
            if not whole:
                raise InputError(f"{name} must be a whole number of at least {least} (below 2^32), got {value!r}")
            setattr(self, name, int(value))
        if self.finest_size_px is not None:
            value = self.finest_size_px
            if isinstance(value, bool) or not isinstance(value, (int, float)) or value != int(value) or value < 16:
                raise InputError(f"finest_size_px must be a whole number of pixels of at least 16 (or null: the full "
                                 f"images), got {value!r}")
            self.finest_size_px = int(value)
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
