"""One registration through the image pyramid: global search, local refinement per level, restarts, polish."""

from __future__ import annotations

import time

import numpy as np

from .. import objectives as obj
from ..mesh import levels_of_detail
from ..model import BoneModel
from ..optimize import LEAST_SQUARES, least_squares, minimize
from ..pose import pose_parameters, transform_points
from ..uncertainty import pose_standard_errors
from .polish import beam_directions, covariance_and_polish, sid_profile
from .problem import Problem, pose_from_x
from .quality import fit_quality, warn_fit
from .result import RegistrationResult
from .rois import rois_at

__all__ = ["pyramid_levels", "search_pyramid", "agree", "AGREEMENT_DEG", "AGREEMENT_MM"]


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


def search_pyramid(model, fluoroscopes, targets, T0, pivot, settings, renderer, progress, x0, fixed, follow_roi):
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
        moved = rois_at(renderer, model, fluoroscopes, targets, follow_roi, pose, pivot)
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
            agreed = any(agree(x, earlier["x"]) for earlier in attempts[:-1])
            if agreed:
                break
        elif settings.restart_threshold is None or best[0] <= settings.restart_threshold:
            break
    value, terms, pose, x, final = best
    covariance = None
    if settings.uncertainty:
        began, values = time.perf_counter(), []
        covariance, polished = covariance_and_polish(final, x, value, lower, upper, values)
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
    warn_fit(quality, errors, attempt, fitted, settings.restart_threshold == "agree")
    return RegistrationResult(pose, settings.convention, rotation, translation, pivot, float(value), terms,
                              sum(s["evaluations"] for s in stages), time.perf_counter() - start, stages,
                              np.asarray(history), attempt, attempts,
                              sid_mm={n: fitted[n].source_to_image_mm for n in sid_views},
                              sid_profiles={n: sid_profile(final, x, 6 + i, lower, upper)
                                            for i, n in enumerate(sid_views)},
                              covariance=covariance, standard_errors=errors, quality=quality)


#: Two searches agree on a pose when they end within these of each other (search coordinates, deg and mm):
#: wide enough for the spread of one basin along its flattest direction (up to 1.7 deg about the humerus's
#: long axis on the realistic-radiograph benchmark), narrower than the distance to other basins there.
AGREEMENT_DEG, AGREEMENT_MM = 2.0, 2.0


def agree(x, y) -> bool:
    d = np.abs(np.asarray(x, dtype=float)[:6] - np.asarray(y, dtype=float)[:6])
    return bool(np.all(d[:3] <= AGREEMENT_DEG) and np.all(d[3:] <= AGREEMENT_MM))
