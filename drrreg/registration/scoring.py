"""A given pose scored as a registration would score it, without moving it: to compare poses."""

from __future__ import annotations

import numpy as np

from ..model import BoneModel
from ..pose import check_rigid, transform_points
from .problem import Problem
from .quality import fit_quality
from .rois import rois_at
from .settings import RegistrationSettings
from .stages import levels_for

__all__ = ["score_pose"]


def score_pose(model, fluoroscopes: dict, targets: dict, world_from_mesh, pivot_mm=None,
               settings: RegistrationSettings | None = None, renderer=None, fixed=(), follow_roi=()) -> dict:
    """The refinement objective, its terms and the fit's quality at a pose, at the finest level of `settings`.

    The ROIs of the `follow_roi` views are made at the pose, as a registration
    ending there would make them, so a pose's score is the one its fit reports.

    Parameters
    ----------
    model, fluoroscopes, targets, pivot_mm, fixed, follow_roi
        As for `drrreg.registration.register`.
    world_from_mesh : (4, 4) array_like
        The pose to score.
    settings : RegistrationSettings, optional
        Its ``refine_objective``, ``objective_options``, ``antialias``,
        ``coarse_size_px`` and ``finest_size_px`` are used.
    renderer : drrreg.render.Renderer, optional

    Returns
    -------
    dict
        ``objective`` (float), ``terms`` (per objective and view),
        ``quality`` (`fit_quality`, without basins) and ``finest_size_px``.
    """
    settings = settings or RegistrationSettings()
    model = model if isinstance(model, BoneModel) else BoneModel(mesh=model)
    pose = check_rigid(world_from_mesh, "world_from_mesh to score")
    pivot = model.centroid_mm if pivot_mm is None else np.asarray(pivot_mm, dtype=float)
    fixed = [(m if isinstance(m, BoneModel) else BoneModel(mesh=m), check_rigid(T, "fixed bone's world_from_mesh"))
             for m, T in fixed]
    own_renderer = renderer is None
    if own_renderer:
        from ..render import Renderer

        renderer = Renderer()
    try:
        finest = levels_for(settings, model, fluoroscopes, transform_points(pose, pivot))[-1]
        moved = rois_at(renderer, model, fluoroscopes, targets, dict(follow_roi), pose, pivot)
        views = {n: f.downsampled(finest) for n, f in fluoroscopes.items()}
        problem = Problem(renderer, model, views, {n: t.downsampled(finest) for n, t in moved.items()},
                          settings.refine_objective, pose, pivot, settings.objective_options, settings.antialias,
                          fixed=fixed)
        value, terms = problem.terms(pose)
        quality = fit_quality(terms, problem.targets, views, transform_points(pose, pivot),
                              options=settings.objective_options)
    finally:
        if own_renderer:
            renderer.close()
    return {"objective": float(value), "terms": terms, "quality": quality,
            "finest_size_px": max(max(f.image_size_px) for f in views.values())}
