"""Initial poses from anatomical landmarks picked in the views and on the bone model.

A landmark is a named anatomical point (a styloid tip, an epicondyle) that the
user picks in each radiograph where it shows, as pixel ``(u, v)`` in drrreg's
image convention (`drrreg.fluoroscope`: ``(0, 0)`` is the centre of the
top-left pixel, ``u`` along columns, ``v`` down the rows), and on the bone
model, in mm in the model's frame.

`triangulate` intersects the back-projected rays (`rays` of each fluoroscope)
of the landmarks seen in two or more views.  `fit_landmarks` finds the rigid
``world_from_mesh`` that puts the model's landmarks where the views see them:
a rigid fit (Kabsch, no scale) to the triangulated points as the start, then
all six degrees of freedom refined on the pixel reprojection error of every
observation, so that a landmark seen in one view counts as well and a
single-plane rig works from three landmarks (with a weak depth).

``drrreg init`` reads the landmark files (`drrreg.io.landmarks`) and writes the
pose into a scene as a bone's ``initial_pose``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import scipy.optimize
from scipy.spatial.transform import Rotation

from .errors import InputError
from .pose import geodesic_angle_deg, rigid, transform_points, world_from_mesh

__all__ = ["LandmarkFit", "Triangulation", "triangulate", "fit_landmarks", "MIN_LANDMARKS", "MIN_OFF_LINE_MM",
           "MIN_RAY_ANGLE_DEG", "MAX_RMS_PX", "OUTLIER_PX", "OUTLIER_RATIO"]

logger = logging.getLogger(__name__)

#: Fewest landmarks that fix a rigid pose: three points off one line.
MIN_LANDMARKS = 3
#: Least RMS distance (mm) of the model's landmarks from their best-fit line.  Landmarks are picked to about
#: 1 px, some 0.3 mm at the bone: 3 mm off the line leaves about 6 deg of the rotation about it unknown.
MIN_OFF_LINE_MM = 3.0
#: Least angle between a landmark's rays for triangulating it: below 2 deg its depth along the rays is over
#: 30 times (1 / sin 2 deg) less certain than its position across them; it then counts in the pixel fit only.
MIN_RAY_ANGLE_DEG = 2.0
#: Largest RMS reprojection error (px) accepted.  Landmarks picked by eye are good to a few px; beyond 10 px
#: one is on the wrong feature or in the wrong view, or the model does not match the images (scale, side).
MAX_RMS_PX = 10.0
#: An observation is refused as an outlier when its residual exceeds both OUTLIER_PX and OUTLIER_RATIO times
#: the median residual: the floor keeps the worst of a careful set (1-3 px) from being flagged, the ratio
#: catches one bad pick among good ones before it pulls the RMS past MAX_RMS_PX.
OUTLIER_PX = 5.0
OUTLIER_RATIO = 4.0
#: Starts fitted from no triangulated start that end within AMBIGUOUS_PX of the best RMS but more than
#: AMBIGUOUS_DEG away from it are another pose that the landmarks cannot tell apart (a mirror in depth).
AMBIGUOUS_PX = 1.0
AMBIGUOUS_DEG = 5.0
#: Residual (px) that stands in for a point behind a source, where the projection is undefined: large, so
#: the optimiser steps back, and finite, so it can.
_BEHIND_SOURCE_PX = 1e4


@dataclass(frozen=True)
class Triangulation:
    """Landmarks triangulated from two or more views.

    Attributes
    ----------
    points_mm : dict[str, ndarray]
        Each triangulated landmark's world point, (3,) mm.
    residuals_px : dict[str, dict[str, float]]
        Per landmark and view, the distance (px) between the picked pixel and
        the projection of the triangulated point (NaN behind the view's source).
    """

    points_mm: dict
    residuals_px: dict


@dataclass(frozen=True)
class LandmarkFit:
    """The rigid pose that best maps the model's landmarks onto the observed ones.

    Attributes
    ----------
    world_from_mesh : ndarray, shape (4, 4)
        Rigid, mm.
    residuals_px : dict[str, dict[str, float]]
        Per landmark and view, the distance (px) between the picked pixel and
        the projection of the posed model landmark.
    residuals_mm : dict[str, float]
        Per triangulated landmark (seen in two or more views), the distance
        (mm) between the triangulated point and the posed model landmark.
    rms_px : float
        RMS of `residuals_px` over every observation.
    """

    world_from_mesh: np.ndarray
    residuals_px: dict
    residuals_mm: dict
    rms_px: float


def _checked_observations(observations, fluoroscopes, where: str) -> dict:
    """``{landmark: {view: (2,) uv}}``, every view known and every pixel inside its image."""
    checked = {}
    for name, seen in observations.items():
        checked[name] = {}
        for view, uv in seen.items():
            if view not in fluoroscopes:
                raise InputError(f"{where}: landmark {name!r} is picked in view {view!r}, which the scene does "
                                 f"not have (views: {', '.join(fluoroscopes)}); use the scene's view names")
            uv = np.asarray(uv, dtype=float)
            if uv.shape != (2,) or not np.all(np.isfinite(uv)):
                raise InputError(f"{where}: landmark {name!r} in view {view!r}: give two finite pixel "
                                 f"coordinates (u, v), got {uv.tolist()}")
            w, h = fluoroscopes[view].image_size_px
            if not (-0.5 <= uv[0] <= w - 0.5 and -0.5 <= uv[1] <= h - 0.5):
                raise InputError(f"{where}: landmark {name!r} in view {view!r} at ({uv[0]:g}, {uv[1]:g}) px is "
                                 f"outside the view's {w}x{h} px image; pixels are 0-based, (0, 0) the centre "
                                 "of the top-left pixel, v down the rows")
            checked[name][view] = uv
    return checked


def _ray_point(rays) -> np.ndarray | None:
    """The point nearest to rays ``[(origin, unit direction), ...]`` (least squares), or None if they are
    nearly parallel (within `MIN_RAY_ANGLE_DEG`)."""
    normal = np.zeros((3, 3))
    rhs = np.zeros(3)
    for origin, direction in rays:
        across = np.eye(3) - np.outer(direction, direction)  # projects onto the plane across the ray
        normal += across
        rhs += across @ origin
    # Two rays at angle a give a smallest eigenvalue 1 - cos(a); more rays only raise it.
    if np.linalg.eigvalsh(normal)[0] < 1.0 - np.cos(np.radians(MIN_RAY_ANGLE_DEG)):
        return None
    return np.linalg.solve(normal, rhs)


def triangulate(observations, fluoroscopes, *, observations_file: str | None = None) -> Triangulation:
    """The world points of the landmarks seen in two or more views.

    Each landmark's point is the least-squares intersection of its
    back-projected rays (`PerspectiveFluoroscope.rays`, `OrthographicFluoroscope.rays`):
    the point with the least sum of squared distances to them.

    Parameters
    ----------
    observations : dict[str, dict[str, (float, float)]]
        Per landmark, per view name, the picked pixel ``(u, v)``.
    fluoroscopes : dict[str, fluoroscope]
        The views by name.
    observations_file : str, optional
        Names the observations' source in errors.

    Returns
    -------
    Triangulation
        The landmarks seen in one view only, or whose rays are within
        `MIN_RAY_ANGLE_DEG` of parallel, are left out.

    Raises
    ------
    InputError
        A view that is not in `fluoroscopes`, or a pixel outside its image.

    Examples
    --------
    >>> from drrreg.fluoroscope import biplane
    >>> views = biplane(image_size_px=(512, 512))
    >>> point = [[10.0, -5.0, 20.0]]
    >>> seen = {"tip": {name: f.project(point)[0] for name, f in views.items()}}
    >>> triangulate(seen, views).points_mm["tip"].round(6).tolist()
    [10.0, -5.0, 20.0]
    """
    checked = _checked_observations(observations, fluoroscopes, observations_file or "observations")
    points, residuals = {}, {}
    for name, seen in checked.items():
        if len(seen) < 2:
            continue
        rays = [tuple(a[0] for a in fluoroscopes[view].rays(uv)) for view, uv in seen.items()]
        point = _ray_point(rays)
        if point is None:
            continue
        points[name] = point
        residuals[name] = {view: float(np.linalg.norm(fluoroscopes[view].project(point[None])[0] - uv))
                           for view, uv in seen.items()}
    return Triangulation(points, residuals)


def _off_line_mm(points) -> float:
    """RMS distance (mm) of points from their best-fit line."""
    centred = points - points.mean(axis=0)
    s = np.linalg.svd(centred, compute_uv=False)
    return float(np.sqrt(np.sum(s[1:] ** 2) / len(points)))


def _kabsch(model_mm, world_mm) -> np.ndarray:
    """The rigid ``world_from_mesh`` (no scale) that best maps `model_mm` onto `world_mm` (least squares)."""
    model_centre, world_centre = model_mm.mean(axis=0), world_mm.mean(axis=0)
    rotation, _ = Rotation.align_vectors(world_mm - world_centre, model_mm - model_centre)
    R = rotation.as_matrix()
    return rigid(R, world_centre - R @ model_centre)


def _pixel_errors(pose, model_mm, per_view, fluoroscopes) -> np.ndarray:
    """``projection - picked`` of every observation, (n, 2) px, views in `per_view`'s order."""
    world = transform_points(pose, model_mm)
    return np.concatenate([fluoroscopes[view].project(world[index]) - uv for view, (index, uv) in per_view.items()])


def _refine(start, model_mm, per_view, fluoroscopes) -> tuple[np.ndarray, float]:
    """The pose that minimises the pixel reprojection error from `start`, and its RMS (px)."""
    pivot = transform_points(start, model_mm.mean(axis=0))  # rotations about the landmarks' centre: well scaled

    def pose(x):  # x: rotation vector (deg) and translation (mm) applied to `start` in the world
        return world_from_mesh(x[:3], x[3:], "rotvec", pivot) @ start

    def residuals(x):
        return np.nan_to_num(_pixel_errors(pose(x), model_mm, per_view, fluoroscopes).ravel(),
                             nan=_BEHIND_SOURCE_PX)

    solution = scipy.optimize.least_squares(residuals, np.zeros(6))
    found = pose(solution.x)
    errors = np.linalg.norm(_pixel_errors(found, model_mm, per_view, fluoroscopes), axis=1)
    return found, float(np.sqrt(np.mean(errors ** 2)))


def _depth_start(view, model_mm, per_view, fluoroscope) -> np.ndarray:
    """A world point for the centre of a view's landmarks: on the ray through their picked centre, at the
    depth where their model spread appears as large as their picked spread (perspective), or nearest the
    world origin, the rigs' isocentre (orthographic: no depth in the picture)."""
    index, uv = per_view[view]
    origin, direction = (a[0] for a in fluoroscope.rays(uv.mean(axis=0)))
    if fluoroscope.projection == "orthographic":
        return origin - (origin @ direction) * direction
    spread_mm = np.sqrt(np.mean(np.sum((model_mm[index] - model_mm[index].mean(axis=0)) ** 2, axis=1)))
    spread_px = np.sqrt(np.mean(np.sum((uv - uv.mean(axis=0)) ** 2, axis=1)))
    focal_px = np.mean(fluoroscope.focal_length_px)
    return origin + direction * focal_px * spread_mm / max(spread_px, 1.0)  # a picture spans at least 1 px


def _search(model_mm, per_view, fluoroscopes) -> np.ndarray:
    """The best pose refined from starts in every orientation (no triangulated start to begin from)."""
    view = max(per_view, key=lambda v: len(per_view[v][0]))
    index = per_view[view][0]
    centre = model_mm[index].mean(axis=0)
    target = _depth_start(view, model_mm, per_view, fluoroscopes[view])
    # The 60 rotations of the icosahedron: no orientation is more than 37 deg from one of them.
    found = [_refine(rigid(R, target - R @ centre), model_mm, per_view, fluoroscopes)
             for R in Rotation.create_group("I").as_matrix()]
    best, best_rms = min(found, key=lambda f: f[1])
    rivals = [(geodesic_angle_deg(best, pose), rms) for pose, rms in found
              if rms <= best_rms + AMBIGUOUS_PX and geodesic_angle_deg(best, pose) > AMBIGUOUS_DEG]
    if rivals:
        angle, rms = max(rivals)
        logger.warning("another pose %.0f deg from the fitted one fits the landmarks almost as well (RMS %.2f px "
                       "against %.2f px): the landmarks cannot tell them apart; add a landmark, or one seen in a "
                       "second view, and look at the pose (drrreg render --overlay) before registering",
                       angle, rms, best_rms)
    return best


def _check_names(observations, model_points_mm, observations_file: str, model_file: str) -> list[str]:
    """The landmarks of both, in the model's order; refuse a landmark that one of them lacks."""
    unseen = [name for name in model_points_mm if not observations.get(name)]
    unknown = [name for name in observations if name not in model_points_mm]
    if unknown:
        raise InputError(f"landmark(s) {', '.join(map(repr, unknown))} of {observations_file} are not in "
                         f"{model_file}: give each its model point (mm) there, or remove it")
    if unseen:
        raise InputError(f"landmark(s) {', '.join(map(repr, unseen))} of {model_file} are picked in no view of "
                         f"{observations_file}: pick each in at least one view, or remove it")
    names = list(model_points_mm)
    if len(names) < MIN_LANDMARKS:
        raise InputError(f"{len(names)} landmark(s) ({', '.join(map(repr, names))}): a pose needs at least "
                         f"{MIN_LANDMARKS}, off one line; pick more in {observations_file} and {model_file}")
    return names


def _model_points(model_points_mm, names, model_file: str) -> np.ndarray:
    model = np.array([np.asarray(model_points_mm[name], dtype=float) for name in names])
    if model.shape != (len(names), 3) or not np.all(np.isfinite(model)):
        raise InputError(f"{model_file}: each landmark needs three finite coordinates (mm)")
    off_line = _off_line_mm(model)
    if off_line < MIN_OFF_LINE_MM:
        raise InputError(f"{model_file}: the landmarks {', '.join(map(repr, names))} lie on one line (RMS "
                         f"{off_line:.2g} mm off it, less than {MIN_OFF_LINE_MM:g} mm): the rotation about it is "
                         "not determined; add a landmark away from that line")
    return model


def _check_consistent(residuals_px: dict, rms_px: float) -> None:
    """Refuse an outlying observation or a fit whose RMS exceeds `MAX_RMS_PX`, naming the worst one."""
    flat = [(error, name, view) for name, views in residuals_px.items() for view, error in views.items()]
    worst, name, view = max(flat)
    median = float(np.median([error for error, _, _ in flat]))
    check = (f"check that {name!r} is picked on the same feature in view {view!r} as on the model and in the "
             "other views, and in the right view")
    if worst > OUTLIER_PX and worst > OUTLIER_RATIO * median:
        raise InputError(f"landmark {name!r} in view {view!r} is {worst:.1f} px from where the fitted pose puts "
                         f"it, the others a median {median:.1f} px: {check}")
    if rms_px > MAX_RMS_PX:
        raise InputError(f"the landmarks do not fit one rigid pose: RMS reprojection error {rms_px:.1f} px (more "
                         f"than {MAX_RMS_PX:g} px), worst {name!r} in view {view!r} at {worst:.1f} px: {check}; "
                         "check too that the model file is this bone's (side, mm) and the scene's views are "
                         "these images'")


def fit_landmarks(model_points_mm, observations, fluoroscopes, *, observations_file: str | None = None,
                  model_file: str | None = None) -> LandmarkFit:
    """The rigid ``world_from_mesh`` that best maps the model's landmarks onto their picked pixels.

    The landmarks seen in two or more views are triangulated (`triangulate`);
    when three or more off one line are, a rigid fit (Kabsch, no scale) to
    them is the start, else starts in 60 orientations are tried.  The pose's
    six degrees of freedom are then refined on the pixel reprojection error of
    every observation (``scipy.optimize.least_squares``).

    Parameters
    ----------
    model_points_mm : dict[str, (float, float, float)]
        Per landmark, its point in the model's frame, mm.
    observations : dict[str, dict[str, (float, float)]]
        Per landmark, per view name, the picked pixel ``(u, v)`` (0-based,
        ``(0, 0)`` the centre of the top-left pixel).
    fluoroscopes : dict[str, fluoroscope]
        The views by name.
    observations_file, model_file : str, optional
        Name the sources of the observations and of the model points in errors.

    Returns
    -------
    LandmarkFit

    Raises
    ------
    InputError
        A landmark in one of `model_points_mm` and `observations` but not the
        other; fewer than `MIN_LANDMARKS`; model landmarks on one line
        (`MIN_OFF_LINE_MM`); an unknown view or a pixel outside its image; an
        outlying observation (`OUTLIER_PX`, `OUTLIER_RATIO`) or an RMS above
        `MAX_RMS_PX`, naming the landmark and view to check.

    Notes
    -----
    With every observation in one view, the depth along its beam rests on the
    landmarks' perspective size alone (an orthographic view has none), and a
    warning says so.

    Examples
    --------
    >>> from drrreg.fluoroscope import biplane
    >>> views = biplane(image_size_px=(512, 512))
    >>> model = {"a": [0, 0, 0], "b": [40, 0, 0], "c": [0, 30, 0], "d": [0, 0, 50]}
    >>> truth = world_from_mesh([10, -20, 30], [5, 0, -8], "xyz")
    >>> seen = {n: {v: f.project(transform_points(truth, [p]))[0] for v, f in views.items()}
    ...         for n, p in model.items()}
    >>> fit = fit_landmarks(model, seen, views)
    >>> bool(np.allclose(fit.world_from_mesh, truth, atol=1e-6)), fit.rms_px < 1e-6
    (True, True)
    """
    observations_file = observations_file or "the observations"
    model_file = model_file or "the model points"
    names = _check_names(observations, model_points_mm, observations_file, model_file)
    model = _model_points(model_points_mm, names, model_file)
    seen = _checked_observations(observations, fluoroscopes, observations_file)
    per_view = {}
    for i, name in enumerate(names):
        for view, uv in seen[name].items():
            per_view.setdefault(view, ([], []))
            per_view[view][0].append(i)
            per_view[view][1].append(uv)
    per_view = {view: (np.array(index), np.array(uv)) for view, (index, uv) in per_view.items()}
    triangulated = triangulate(seen, fluoroscopes).points_mm
    paired = [i for i, name in enumerate(names) if name in triangulated]
    if len(paired) >= MIN_LANDMARKS and _off_line_mm(model[paired]) >= MIN_OFF_LINE_MM:
        start = _kabsch(model[paired], np.array([triangulated[names[i]] for i in paired]))
        pose = _refine(start, model, per_view, fluoroscopes)[0]
    else:
        pose = _search(model, per_view, fluoroscopes)
    errors = np.linalg.norm(_pixel_errors(pose, model, per_view, fluoroscopes), axis=1)
    residuals_px = {name: {} for name in names}
    order = [(names[i], view) for view, (index, _) in per_view.items() for i in index]
    for (name, view), error in zip(order, errors):
        residuals_px[name][view] = float(error)
    rms = float(np.sqrt(np.mean(errors ** 2)))
    if len(per_view) == 1:
        (view,) = per_view
        weak = ("is not determined at all: an orthographic view shows none"
                if fluoroscopes[view].projection == "orthographic"
                else "rests on the landmarks' perspective size alone, so it is weak")
        logger.warning("every landmark is in view %r: the depth along its beam %s; check the pose in another "
                       "view or register from it", view, weak)
    _check_consistent(residuals_px, rms)
    world = transform_points(pose, model)
    residuals_mm = {names[i]: float(np.linalg.norm(world[i] - triangulated[names[i]])) for i in paired}
    return LandmarkFit(pose, residuals_px, residuals_mm, rms)
