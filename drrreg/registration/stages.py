"""One registration through the image pyramid: global search, hypotheses refined level by level, restarts, polish.

The coarse levels have minima of their own, and the basin a single search
picks there is often not the finest level's lowest.  So the global search
hands on several distinct hypotheses (`RegistrationSettings.hypotheses`: its
best point, the lowest points of its other basins, the initial pose, and the
bone turned about its long axis by `RegistrationSettings.axial_starts`); each is
refined at every finer level with its ROIs made at its own pose, duplicates
merge, and the finest level's objective chooses.  The result reports every
distinct basin at the finest level (`RegistrationResult.basins`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from .. import objectives as obj
from ..fluoroscope import pixels_per_mm
from ..mesh import levels_of_detail
from ..model import BoneModel
from ..optimize import LEAST_SQUARES, least_squares, minimize
from ..pose import geodesic_angle_deg, pose_parameters, transform_points
from ..uncertainty import pose_standard_errors
from .polish import beam_directions, covariance_and_polish, sid_profile
from .problem import Problem, pose_from_x, x_from_pose
from .quality import fit_quality
from .result import RegistrationResult
from .rois import rois_at

__all__ = ["pyramid_levels", "levels_for", "search_pyramid", "agree", "long_axis", "AGREEMENT_DEG", "AGREEMENT_MM", "AXIAL_STEP_MM",
           "DISTINCT_FRACTION"]


def pyramid_levels(fluoroscopes, coarse_size_px: int, finest_size_px: int | None = None) -> list[int]:
    """Downsampling factors of the pyramid, coarse to fine: powers of two, 4x apart.

    The coarsest keeps the longest image side at or above `coarse_size_px`
    (and every side at 16 px or more); the finest is 1 (full resolution), or
    the largest factor that keeps the longest side at or above
    `finest_size_px`.  A 1024 px image with 64 px at the global stage gives
    [16, 4, 1]; with a finest size of 256 px, [16, 4].
    """
    longest = max(max(f.image_size_px) for f in fluoroscopes.values())
    shortest = min(min(f.image_size_px) for f in fluoroscopes.values())

    def factor_for(size_px):
        factor = 1
        while longest / (2 * factor) >= size_px and shortest // (2 * factor) >= 16:
            factor *= 2
        return factor

    finest = 1 if finest_size_px is None else min(factor_for(finest_size_px), factor_for(coarse_size_px))
    levels = [factor_for(coarse_size_px)]
    while levels[-1] > finest:
        levels.append(max(finest, levels[-1] // 4))
    return levels


def levels_for(settings, model: BoneModel, fluoroscopes: dict, point_world) -> list[int]:
    """The pyramid of a registration (`pyramid_levels`), its finest level `RegistrationSettings.finest_size_px`.

    Without one, a CT volume's finest level is the coarsest whose pixels at `point_world` (the bone) are at most
    its smallest voxel: finer pixels show only the DRR's interpolation between voxels, at 4 times the cost a
    level.  The wrist's 0.40 mm voxels at 0.17 mm a pixel of its 1760 px radiographs: 880 px, where the ulna
    ends 4.1 deg from the reference as at 1760 px (3.9), and at 440 px 11.6 deg, its roll left unsettled.
    Meshes use the full images.
    """
    finest = settings.finest_size_px
    if finest is None and model.drr == "volume":
        voxel_mm = float(np.min(model.volume.voxel_size_mm))
        mm_per_px = min(1.0 / pixels_per_mm(f, point_world) for f in fluoroscopes.values())
        factor = 1
        while 2 * factor * mm_per_px <= voxel_mm:
            factor *= 2
        finest = max(max(f.image_size_px) for f in fluoroscopes.values()) // factor if factor > 1 else None
    return pyramid_levels(fluoroscopes, settings.coarse_size_px, finest)


#: Spacing (mm) of the axial scan's slides along the bone's long axis: half its basin's width there.
AXIAL_STEP_MM = 4.0
#: Two searches agree on a pose when they end within these of each other (search coordinates, deg and mm):
#: wide enough for the spread of one basin along its flattest direction (up to 1.7 deg about the humerus's
#: long axis on the realistic-radiograph benchmark), narrower than the distance to other basins there.
AGREEMENT_DEG, AGREEMENT_MM = 2.0, 2.0
#: Points of the global search this far apart, as a fraction of the search box (the norm of their difference
#: with each coordinate divided by its half-width), are taken as lying in different basins.
DISTINCT_FRACTION = 0.3


def agree(x, y) -> bool:
    d = np.abs(np.asarray(x, dtype=float)[:6] - np.asarray(y, dtype=float)[:6])
    return bool(np.all(d[:3] <= AGREEMENT_DEG) and np.all(d[3:] <= AGREEMENT_MM))


def _distinct(x, y, half_widths) -> bool:
    d = (np.asarray(x, dtype=float)[:6] - np.asarray(y, dtype=float)[:6]) / np.asarray(half_widths)[:6]
    return bool(np.linalg.norm(d) > DISTINCT_FRACTION)


def long_axis(model: BoneModel) -> np.ndarray:
    """The unit direction (model frame) along which the bone's surface points spread most: a long bone's axis."""
    vertices = np.asarray(model.mesh.vertices, dtype=float)
    vertices = vertices[::max(1, len(vertices) // 20000)]
    _, _, vt = np.linalg.svd(vertices - vertices.mean(axis=0), full_matrices=False)
    return vt[0]


@dataclass
class _Hypothesis:
    """A candidate pose: search coordinates `x` in the box around `centre` (a pose), where it came from."""

    centre: np.ndarray
    x: np.ndarray
    origin: str
    value: float = np.inf


class _PyramidSearch:
    """The levels, problems and optimiser runs of one registration (`search_pyramid`)."""

    def __init__(self, model, fluoroscopes, targets, T0, pivot, settings, renderer, progress, fixed, follow_roi):
        self.model, self.fluoroscopes, self.targets, self.T0, self.pivot = model, fluoroscopes, targets, T0, pivot
        self.settings, self.renderer, self.progress, self.fixed, self.follow_roi = (settings, renderer, progress,
                                                                                     fixed, follow_roi)
        self.levels = levels_for(settings, model, fluoroscopes, transform_points(T0, pivot))
        self.light = model
        kinds = {obj.OBJECTIVES[n].render_kind for n in {**settings.objective, **settings.refine_objective}}
        needs_mesh = kinds != {"path_length"} or model.drr != "volume"
        if (needs_mesh and settings.global_faces and len(model.mesh.faces) > 1.5 * settings.global_faces
                and len(self.levels) > 1):
            self.light = BoneModel(mesh=levels_of_detail(model.mesh, [settings.global_faces])[0],
                                   volume=model.volume, shell=model.shell, name=model.name)
        self.views = {f: {n: v.downsampled(f) for n, v in fluoroscopes.items()} for f in self.levels}
        self.pyramid = {f: {n: t.downsampled(f) for n, t in targets.items()} for f in self.levels}
        self.sid_views = ([n for n, f in fluoroscopes.items() if f.projection == "perspective"]
                          if settings.estimate_sid else [])
        extra = len(self.sid_views)
        self.upper = np.r_[settings.bounds, [settings.sid_range_mm] * extra]
        self.lower = -self.upper
        self.xtol = np.r_[[settings.xtol_deg] * 3, [settings.xtol_mm] * 3, [10 * settings.xtol_mm] * extra]
        self.stages, self.history, self.done = [], [], 0
        self.budget = ((settings.global_max_evals if settings.global_algorithm else 0)
                       + (settings.local_max_evals * len(self.levels) * settings.hypotheses
                          if settings.local_algorithm else 0))
        self._fixed_roi_problems = {}

    def problem(self, level, weights, centre, level_targets=None, roi_pose=None) -> Problem:
        return Problem(self.renderer, self.light if level > self.levels[-1] else self.model, self.views[level],
                       self.pyramid[level] if level_targets is None else level_targets, weights, centre, self.pivot,
                       self.settings.objective_options, self.settings.antialias, self.sid_views, self.fixed,
                       list(self.follow_roi), roi_pose)

    def refine_at(self, level, centre, x) -> Problem:
        """The refinement problem of a level around `centre`, its following ROIs re-made at x."""
        if not self.follow_roi:
            key = (level, np.asarray(centre).tobytes())
            if key not in self._fixed_roi_problems:
                self._fixed_roi_problems[key] = self.problem(level, self.settings.refine_objective, centre)
            return self._fixed_roi_problems[key]
        pose = pose_from_x(x, centre, self.pivot)
        moved = rois_at(self.renderer, self.model, self.fluoroscopes, self.targets, self.follow_roi, pose, self.pivot)
        return self.problem(level, self.settings.refine_objective, centre,
                            {n: t.downsampled(level) for n, t in moved.items()}, pose)

    def run(self, problem, level, algorithm, x0, max_evals, seed, step=None, seen=None):
        """One optimiser stage; every evaluation's ``(value, x)`` appended to `seen` if given."""
        settings, first = self.settings, problem.evaluations
        rendering, comparing = problem.render_seconds, problem.objective_seconds

        def traced(evaluate):
            def fun(x):
                value = evaluate(x)
                if seen is not None:
                    seen.append((value, np.array(x, dtype=float)))
                if self.progress is not None:
                    self.progress(f"{algorithm} @1/{level}", self.done + problem.evaluations - first, self.budget)
                return value
            return fun

        local = algorithm.startswith("LN_")
        if algorithm == LEAST_SQUARES:
            res = least_squares(traced(problem.residuals), self.lower, self.upper, x0, max_evals)
        else:
            res = minimize(traced(problem), self.lower, self.upper, x0, algorithm, max_evals, seed,
                           xtol_abs=self.xtol if local else None, ftol_rel=settings.ftol_rel if local else None,
                           ftol_abs=settings.ftol_abs if local else None, max_seconds=settings.max_seconds,
                           initial_step=step, population=settings.population)
        self.done += res.evaluations
        self.stages.append({"algorithm": algorithm, "level": level, "evaluations": res.evaluations,
                            "seconds": res.seconds, "render_seconds": problem.render_seconds - rendering,
                            "objective_seconds": problem.objective_seconds - comparing, "value": res.value,
                            "status": res.status})
        self.history.extend(res.history.tolist())
        return res

    def hypotheses(self, x0, seed) -> list[_Hypothesis]:
        """The global search's best point and its other basins' lowest, the start, and the axial scan's best."""
        settings = self.settings
        coarse = self.problem(self.levels[0], settings.objective, self.T0)
        found = [_Hypothesis(self.T0, x0, "initial pose")]
        if settings.global_algorithm:
            seen = []
            best = self.run(coarse, self.levels[0], settings.global_algorithm, x0, settings.global_max_evals, seed,
                            seen=seen).x
            found = [_Hypothesis(self.T0, best, "global search")]
            for value, x in sorted(seen, key=lambda item: item[0]):
                if len(found) >= settings.hypotheses:
                    break
                if np.isfinite(value) and all(_distinct(x, h.x, self.upper) for h in found):
                    found.append(_Hypothesis(self.T0, x, "global search, another basin"))
            if settings.hypotheses > 1 and all(_distinct(x0, h.x, self.upper) for h in found):
                found.append(_Hypothesis(self.T0, x0, "initial pose"))
        centres = {"start": pose_from_x(x0, self.T0, self.pivot)}
        if settings.global_algorithm and _distinct(found[0].x, x0, self.upper):
            # the shaft's edges fix a long bone's axis first: the search's best may hold it, its roll and slide wrong
            centres["global search's best"] = self.pose_of(found[0])
        return found + self._axial_scan(coarse, centres, x0[6:])

    def _axial_scan(self, coarse: Problem, centres: dict, sid_x) -> list[_Hypothesis]:
        """The `hypotheses` best poses of grids of turns about the bone's long axis and slides along it.

        A long bone's roll and its position along its axis are what a start set by eye gets most wrong, and
        their basins are narrow (the wrist radius's: about +/-4 mm along the axis at 110 px, behind a barrier
        of 50% of the objective): a grid over both about each of `centres` (name -> pose), scored at the
        coarsest level, finds them where a global search in a box about the start does not.
        """
        settings = self.settings
        turns = max(settings.axial_starts, 1)
        reach = int(settings.axial_range_mm // AXIAL_STEP_MM)
        if turns == 1 and reach == 0:
            return []
        began = time.perf_counter()
        scored = []
        for name, centre in centres.items():
            axis_world = centre[:3, :3] @ long_axis(self.model)
            for k in range(turns):
                for slide in AXIAL_STEP_MM * np.arange(-reach, reach + 1):
                    if k == 0 and slide == 0:
                        continue  # the centre itself: already a hypothesis
                    pose = pose_from_x(np.r_[360.0 * k / turns * axis_world, slide * axis_world], centre, self.pivot)
                    value = coarse(np.r_[x_from_pose(pose, self.T0, self.pivot), sid_x])
                    scored.append((value, pose, f"axial scan about the {name}: turned {360.0 * k / turns:.0f} deg, "
                                                f"slid {slide:+.0f} mm"))
        self.stages.append({"algorithm": "axial scan", "level": self.levels[0], "evaluations": len(scored),
                            "seconds": time.perf_counter() - began, "value": float(min(v for v, _, _ in scored)),
                            "status": f"{turns} turns x {2 * reach + 1} slides about {len(centres)} pose(s)"})
        self.history.extend(v for v, _, _ in scored)
        self.done += len(scored)
        best = sorted((item for item in scored if np.isfinite(item[0])), key=lambda item: item[0])
        return [_Hypothesis(pose, np.r_[np.zeros(6), sid_x], origin) for _, pose, origin in best[:settings.hypotheses]]

    def refine(self, hypotheses, seed) -> list[_Hypothesis]:
        """Each hypothesis refined level by level, duplicates merged after each; sorted, best first."""
        settings = self.settings
        last = self.levels[-1]
        for level in self.levels:
            # Steps of a few coarse pixels: the staircase of whole-pixel renders would stall a smaller first step;
            # SID moves the image 1/magnification as much as the bone: ten times the step.
            extra = len(self.upper) - 6
            step = np.minimum(self.upper / 4, np.r_[np.full(6, 0.5 * level), np.full(extra, 5.0 * level)])
            for h in hypotheses:
                res = self.run(self.refine_at(level, h.centre, h.x), level, settings.local_algorithm, h.x,
                               settings.local_max_evals, seed, step)
                h.x, h.value = res.x, res.value
            hypotheses = self._merged(hypotheses)
        if settings.local_algorithm != LEAST_SQUARES:
            # Derivative-free refinement runs the finest level twice (the best hypothesis's): a fresh trust region
            # leaves the shallow local minima of the flattest direction (the rotation about a long bone's axis).
            best = hypotheses[0]
            step = np.minimum(self.upper / 4, np.r_[np.full(6, 0.5 * last), np.full(len(self.upper) - 6, 5.0 * last)])
            res = self.run(self.refine_at(last, best.centre, best.x), last, settings.local_algorithm, best.x,
                           settings.local_max_evals, seed, step)
            best.x, best.value = res.x, res.value
        return hypotheses

    def _merged(self, hypotheses) -> list[_Hypothesis]:
        """Hypotheses in order of objective, those within `AGREEMENT_DEG` and `AGREEMENT_MM` of a lower one dropped.

        Compared as poses (geodesic angle, pivot distance): the search coordinates of poses turned about the
        axis by half a turn, near the rotation vector's wrap, can be far apart for two close poses.
        """
        kept = []
        for h in sorted(hypotheses, key=lambda h: h.value):
            pose, pivot = self.pose_of(h), transform_points(self.pose_of(h), self.pivot)
            if not any(geodesic_angle_deg(pose, self.pose_of(k)) <= AGREEMENT_DEG and np.linalg.norm(
                    pivot - transform_points(self.pose_of(k), self.pivot)) <= AGREEMENT_MM for k in kept):
                kept.append(h)
        return kept

    def pose_of(self, h: _Hypothesis) -> np.ndarray:
        return pose_from_x(h.x, h.centre, self.pivot)

    def x_of(self, h: _Hypothesis) -> np.ndarray:
        """A hypothesis's search coordinates around the initial pose (its SID offsets kept)."""
        return np.r_[x_from_pose(self.pose_of(h), self.T0, self.pivot), h.x[6:]]


def search_pyramid(model, fluoroscopes, targets, T0, pivot, settings, renderer, progress, x0, fixed, follow_roi):
    """Register once: hypotheses from the global search refined through the pyramid, restarts, polish, quality."""
    start = time.perf_counter()
    search = _PyramidSearch(model, fluoroscopes, targets, T0, pivot, settings, renderer, progress, fixed, follow_roi)
    finest = search.levels[-1]
    x0 = np.r_[x0, np.zeros(len(search.sid_views))]
    best, attempts, agreed, attempt = None, [], False, 0
    for attempt in range(settings.restarts + 1):
        found = search.hypotheses(x0, settings.seed + attempt)
        if settings.local_algorithm:
            found = search.refine(found, settings.seed + attempt)
        scored = []
        for h in found:
            final = search.refine_at(finest, h.centre, h.x)
            value, terms = final.terms(search.pose_of(h), final.views(h.x))
            scored.append((float(value), terms, h, final))
        scored.sort(key=lambda item: item[0])
        value, terms, h, final = scored[0]
        x = search.x_of(h)
        attempts.append({"objective": value, "x": x.tolist()})
        if best is None or value < best[0]:
            best = (value, terms, h, final, scored)
        if settings.restart_threshold == "agree":
            agreed = any(agree(x, earlier["x"]) for earlier in attempts[:-1])
            if agreed:
                break
        elif settings.restart_threshold is None or best[0] <= settings.restart_threshold:
            break
    value, terms, h, final, scored = best
    pose, covariance = search.pose_of(h), None
    if settings.uncertainty:
        began, values = time.perf_counter(), []
        covariance, polished = covariance_and_polish(final, h.x, value, search.lower, search.upper, values)
        moved = not np.array_equal(polished, h.x)
        if moved:
            h.x = polished
            pose = search.pose_of(h)
            value, terms = final.terms(pose, final.views(h.x))
        search.stages.append({"algorithm": "uncertainty", "level": finest, "evaluations": len(values),
                              "seconds": time.perf_counter() - began, "value": float(value),
                              "status": "moved by the Newton step and line search" if moved else "covariance"})
        search.history.extend(values)
    basins = []
    for v, _, other, _ in scored:
        apart_deg = float(geodesic_angle_deg(pose, search.pose_of(other)))
        apart_mm = float(np.linalg.norm(transform_points(search.pose_of(other), pivot) - transform_points(pose, pivot)))
        # the best's last pass and polish may end beside another hypothesis: the same basin, not a rival
        if other is h or apart_deg > AGREEMENT_DEG or apart_mm > AGREEMENT_MM:
            basins.append({"objective": float(value) if other is h else float(v), "origin": other.origin,
                           "x": search.x_of(other).tolist(), "rotation_from_best_deg": apart_deg,
                           "translation_from_best_mm": apart_mm})
    rotation, translation = pose_parameters(pose, settings.convention, pivot)
    fitted = final.views(h.x)
    errors = ({} if covariance is None else
              pose_standard_errors(covariance, pose, beam_directions(fitted, transform_points(pose, pivot))))
    on_bound = bool(np.any(np.abs(np.asarray(h.x)[:6]) >= 0.999 * settings.bounds))
    unconfirmed = len(attempts) if settings.restart_threshold == "agree" and not agreed else 0
    quality = fit_quality(terms, final.targets, fitted, transform_points(pose, pivot), on_bound,
                          settings.objective_options, unconfirmed,
                          basins if settings.hypotheses > 1 or len(basins) > 1 else None)
    if errors and quality["flag"] != "good":
        # Small standard errors at a pose in the wrong basin would reassure a reader: say what they describe.
        errors["caveat"] = (f"the fit is flagged {quality['flag']}: these standard errors are the spread within "
                            "the basin found, not the error of the pose")
    return RegistrationResult(pose, settings.convention, rotation, translation, pivot, float(value), terms,
                              sum(s["evaluations"] for s in search.stages), time.perf_counter() - start,
                              search.stages, np.asarray(search.history), attempt, attempts,
                              sid_mm={n: fitted[n].source_to_image_mm for n in search.sid_views},
                              sid_profiles={n: sid_profile(final, h.x, 6 + i, search.lower, search.upper)
                                            for i, n in enumerate(search.sid_views)},
                              covariance=covariance, standard_errors=errors, quality=quality, basins=basins,
                              finest_size_px=max(max(f.image_size_px) for f in fitted.values()))
