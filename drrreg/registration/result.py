"""What a registration returns: `RegistrationResult`."""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

__all__ = ["RegistrationResult", "joined"]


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
        Per stage: algorithm, level (downsampling factor), evaluations, seconds, value, status; the
        optimiser stages also ``render_seconds`` (GL render and read-back) and ``objective_seconds``
        (ROIs, preparation and objectives), the rest of their seconds being the optimiser's and Python's.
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
    basins : list[dict]
        The distinct poses the search refined to the finest level, best first
        (the first is the result): ``objective`` there, ``origin`` (global
        search, another basin, initial pose, an axial turn), ``x`` (search
        coordinates around the initial pose), ``rotation_from_best_deg`` and
        ``translation_from_best_mm`` (at the pivot).  A second basin whose
        objective is close to the best's makes the fit "poor" (`fit_quality`).
    finest_size_px : int or None
        Longest image side of the finest level, where `objective`, `terms`,
        the covariance and `quality` were computed.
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
    basins: list = field(default_factory=list)
    finest_size_px: int | None = None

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
            "basins": self.basins,
            "finest_size_px": self.finest_size_px,
            **({"shell_thickness_mm": self.shell_thickness_mm, "shell_profile": self.shell_profile}
               if self.shell_thickness_mm is not None else {}),
            "stages": self.stages,
            "history": np.asarray(self.history).tolist(),
        }


def joined(kept: RegistrationResult, first: RegistrationResult, second: RegistrationResult,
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
