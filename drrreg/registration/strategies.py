"""`register`: the pyramid search with the strategies around it (two-stage fit, cortical shell estimation)."""

from __future__ import annotations

import functools
from dataclasses import replace

import numpy as np

from .. import objectives as obj
from ..errors import InputError
from ..model import BoneModel
from ..pose import check_rigid, transform_points
from ..targets import RoiSpec
from .problem import Problem
from .quality import warn_faceting, warn_fit, warn_outside
from .result import RegistrationResult, joined
from .rois import rois_at
from .settings import RegistrationSettings
from .stages import search_pyramid

__all__ = ["register", "SHELL_THICKNESSES_MM"]


def register(model, fluoroscopes: dict, targets: dict, initial_world_from_mesh, pivot_mm=None,
             settings: RegistrationSettings | None = None, renderer=None, progress=None,
             start_x=None, fixed=(), follow_roi=(), warn: bool = True) -> RegistrationResult:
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
    warn : bool
        Log the result's one warning line (`drrreg.registration.quality.warn_fit`);
        a caller that flags the fit in its own terms (the tracker) says its own.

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
        warn_faceting(model, fluoroscopes, transform_points(T0, pivot))
    warn_outside(fluoroscopes, model, T0)
    own_renderer = renderer is None
    if own_renderer:
        from .render import Renderer

        renderer = Renderer()
    try:
        result = _strategies(model, fluoroscopes, targets, T0, pivot, settings, renderer, progress, x0, fixed,
                             follow_roi)
    finally:
        if own_renderer:
            renderer.close()
    if warn:
        warn_fit(result.quality, result.standard_errors, result.restarts, len(fluoroscopes),
                 settings.restart_threshold == "agree")
    return result


def _strategies(model, fluoroscopes, targets, T0, pivot, settings, renderer, progress, x0, fixed, follow_roi):
    """The pyramid search, then the two-stage fit's second search or the shell's estimation and refits."""
    # With the shell's thickness to estimate, the first fit only gives the pose its profile is taken at, and
    # a restart threshold is judged on the fit with the estimated shell: the guessed one's objective is higher.
    restart_later = settings.estimate_shell_thickness and settings.restart_threshold not in (None, "agree")
    first = search_pyramid(model, fluoroscopes, targets, T0, pivot,
                           replace(settings, uncertainty=False, restarts=0 if restart_later else settings.restarts)
                           if settings.estimate_shell_thickness else settings,
                           renderer, progress, x0, fixed, follow_roi)
    if settings.second_stage_range is not None:
        deg, mm = settings.second_stage_range
        wider = replace(settings, rotation_range_deg=deg, translation_range_mm=mm, second_stage_range=None)
        second = search_pyramid(model, fluoroscopes, targets, first.world_from_mesh, pivot, wider, renderer,
                                progress, np.zeros(6), fixed, follow_roi)
        first = joined(second if second.objective < first.objective else first, first, second)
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
        second = search_pyramid(shelled, fluoroscopes, targets, first.world_from_mesh, pivot, local, renderer,
                                progress, np.zeros(6), fixed, follow_roi)
        first = joined(second, first, second)
    for restart in range(settings.restarts if restart_later else 0):
        if first.objective <= settings.restart_threshold:
            break
        again = search_pyramid(shelled, fluoroscopes, targets, T0, pivot,
                               replace(settings, restarts=0, estimate_shell_thickness=False,
                                       seed=settings.seed + 1 + restart), renderer, progress, x0, fixed, follow_roi)
        first = joined(again if again.objective < first.objective else first, first, again, restarted=True)
    return replace(first, shell_thickness_mm=shelled.shell.thickness_mm, shell_profile=profile)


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
    targets = rois_at(renderer, model, fluoroscopes, targets, follow_roi, pose, pivot)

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
