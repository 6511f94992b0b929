"""Objective functions comparing renders of the bone with the target images (thesis 3.2.2).

Every objective takes a `drrreg.targets.ViewTarget` (what is known about one
view, made once by `drrreg.targets.make_target`) and one render of the current
pose for that view, and returns a finite float to minimise:

=======================  ============  =====================================================
name                     render        value (0 at a perfect match)
=======================  ============  =====================================================
``distance``             coverage      thesis eq. 11: mean squared outline distance, px^2
``symmetric_distance``   coverage      eq. 11 both ways (render->target + target->render)
``contour_distance``     contour       target outline -> the mesh's projected contour edges, px^2
``area``                 coverage      thesis eq. 10, ``((I - Ref) / Ref)^2``
``iou``                  coverage      ``1 - I / U`` (soft Jaccard)
``dice``                 coverage      ``1 - 2 I / (A + Ref)`` (soft Dice)
``inertia``              coverage      thesis eqs. 3-9 + centroid term
``contour_area``         outline       ``area`` of the exact outline (smooth in the pose)
``contour_iou``          outline       ``iou`` of the exact outline
``contour_inertia``      outline       ``inertia`` of the exact outline
``ncc``                  path_length   ``1 - NCC`` with the grey image, in [0, 2]
``gradient_correlation`` path_length   ``1 - GC`` (Penney et al. 1998), in [0, 2]
``local_ncc``            path_length   ``1 - `` patch-wise NCC, in [0, 2]
``mutual_information``   path_length   ``2 - NMI`` (normalised mutual information), in [0, 1]
=======================  ============  =====================================================

Each is registered in `OBJECTIVES` as an `Objective` record: its metric, the
render it compares, what the target must hold, and the bound of its values.
The record applies the checks and penalties below, the same for every metric;
the public functions (`distance`, `iou_loss`, ...) call their records.

Renders (`RENDER_KINDS`)
------------------------
``coverage``
    float image in [0, 1] of shape (height, width): fraction of each pixel
    covered by the projected bone (anti-aliased silhouette); a bool mask is
    accepted.
``path_length``
    float image: mm of bone along each pixel's ray (DRR-like).
``contour``
    (K, 2, 2) array of the projected contour edges of the mesh
    (`drrreg.contour.projected_contour`), exact to sub-pixel precision.
``outline``
    (P, 2, 2) array of the pieces of the contour that bound the silhouette,
    oriented around it (`drrreg.contour.silhouette_outline`).

Outlines of renders are the 0.5 iso-line of the coverage, by marching squares
(`drrreg.features.level_crossings`), sub-pixel accurate for anti-aliased
renders.  Areas are in pixels and use the coverage, so they vary smoothly
with sub-pixel motion.

Silhouettes that leave the view
-------------------------------
If the rendered silhouette is *empty* (no pixel with coverage > 0.5), or
*leaves the view* (coverage > 1e-3 on the outermost row or column of a side
of the image that the target itself does not touch), the objective is not
computed and a penalty is returned instead::

    penalty = bound * (PENALTY_OFFSET + u),     PENALTY_OFFSET = 2,

where ``bound`` (`Objective.bound`) is an upper bound of the objective over
silhouettes inside the view (``w^2 + h^2`` for ``distance``, twice that for
``symmetric_distance``, 1 for ``area``, ``iou`` and ``dice``, ``Ref^2`` for
the thesis form of ``area``, 2 for ``ncc`` and ``gradient_correlation``, see
`inertia` for its bound), so that a penalty always exceeds every in-view
value, and ``u`` in [0, 1] still tells the optimiser which way to go back:
the fraction of the target area the render does not cover, ``1 - I / Ref``
(1 for an empty render, so an empty render is the worst case, ``3 * bound``).
A value that cannot be computed (no outline point of the render in the ROI)
or is not finite is penalised the same way.  For the path-length objectives
``u`` is half the correlation loss (the value over its bound), or 1 if the
render is empty in the ROI; for ``contour_distance`` an empty contour gives
``u = 1``.  Sides the target touches (a bone that runs out of the image, e.g.
the humeral shaft) are *open*: the render may cross them freely, and outline
points on them are not compared.  A target with only a grey image has all
sides open.  The exact-outline objectives (``contour_area``, ``contour_iou``,
``contour_inertia``) share the bounds of their pixel twins, penalise an
outline that leaves the image on any side (``I`` then from the exact
overlap), and refuse targets with open sides.

Bad inputs (a render of the wrong size, NaN in a render, an objective that
the target cannot support, unknown names or options) raise `ValueError`
saying what to fix.
"""

from __future__ import annotations

import functools
import inspect
import math
from dataclasses import dataclass
from typing import Callable

import numpy as np
from scipy.spatial import cKDTree

from . import features as F
from . import similarity
from .checks import plain
from .contour import cut_at_crossings, cut_into_pieces, winding_number
from .errors import GeometryError, InputError
from .targets import (BORDER_COVERAGE, OUTLINE_LEVEL, ViewTarget, check_image, sobel_gradients,
                      zero_mean_unit)

__all__ = [
    "Objective",
    "OBJECTIVES",
    "RENDER_KINDS",
    "PENALTY_OFFSET",
    "LOSSES",
    "evaluate",
    "check_objectives",
    "distance",
    "symmetric_distance",
    "contour_distance",
    "contour_residuals",
    "contour_points",
    "area",
    "iou_loss",
    "dice_loss",
    "inertia",
    "inertia_terms",
    "contour_area",
    "contour_iou",
    "contour_inertia",
    "ncc",
    "gradient_correlation",
    "local_ncc",
    "mutual_information",
]

RENDER_KINDS = ("coverage", "path_length", "contour", "outline")
"""The renders objectives compare (see the module docstring); `Problem.renders` of `drrreg.registration` makes them."""
PENALTY_OFFSET = 2.0
LOSSES = ("squared", "huber", "truncated")
_PATH_EPS_MM = 1e-6  # path length above which a pixel counts as bone
_SHIFT = np.array([1.234e-7, 2.718e-7])  # px, generic: off every line of the outlines' edges


# --------------------------------------------------------------------------
# the record of one objective, and the penalty step they share
# --------------------------------------------------------------------------
@dataclass(eq=False)
class _Seen:
    """A render checked against the target: what the metric and the penalty step need."""

    data: np.ndarray  # the render, validated
    measurable: bool  # the metric can be computed (the render is not empty)
    inside: bool  # ... and stays inside the view: no penalty
    away: Callable[[float], float]  # value / bound (NaN: not computed) -> u in [0, 1] of the penalty
    above: np.ndarray | None = None  # coverage: pixels above the outline level
    bbox: tuple | None = None  # coverage: their bounding box, grown by one pixel
    points: np.ndarray | None = None  # contour: the target outline points compared


@dataclass(frozen=True, eq=False)
class Objective:
    """One registered objective: its metric, the render it compares, what it needs, its bound.

    Calling the record, ``objective(target, render, **options)``, checks the
    target and the render, and returns the metric's value or the penalty (see
    the module docstring); it is what `evaluate` and the public functions
    (`distance`, ...) call.

    Attributes
    ----------
    name : str
        The objective's name in `OBJECTIVES`, registration weights and scene files.
    function : callable
        The public function, ``function(target, render, **options) -> float``;
        its keyword arguments and their defaults are the objective's `options`.
    render_kind : str
        The render it compares, one of `RENDER_KINDS`.
    needs : {"silhouette", "image"}
        What the target must hold: a mask or outline, or a grey image.
    bound : callable
        ``bound(target, **options) -> float``: above every value of a render
        inside the view, the scale of the penalty.  Raises `ValueError` where
        the objective is undefined for the target (e.g. ``ncc`` of a constant image).
    metric : callable
        ``metric(target, seen, **options) -> float``: the value for a render
        the penalty step found inside the view; NaN where it cannot be computed.
    """

    name: str
    function: Callable
    render_kind: str
    needs: str
    bound: Callable
    metric: Callable

    @functools.cached_property
    def options(self) -> dict:
        """Keyword options of the objective and their defaults (those of `function`)."""
        parameters = list(inspect.signature(self.function).parameters.values())[2:]
        return {p.name: p.default for p in parameters}

    def check_options(self, options: dict) -> None:
        """Raise `drrreg.errors.InputError` for keys of `options` that are not the objective's `options`."""
        if options.keys() <= self.options.keys():
            return
        unknown = sorted(set(options) - set(self.options))
        raise InputError(f"objective {self.name!r} has no option(s) {unknown}; its options: "
                         f"{', '.join(self.options) or 'none'}")

    def __call__(self, target: ViewTarget, render, **options) -> float:
        """The metric of `render`, or the penalty where it leaves the view: the one place penalties are applied."""
        self.check_options(options)
        options = {**self.options, **options}
        _require(target, self)
        bound = float(self.bound(target, **options))
        seen = _SCREENS[self.render_kind](target, render, self.name)
        value = float(self.metric(target, seen, **options)) if seen.measurable else math.nan
        if seen.inside and math.isfinite(value):
            return value
        u = seen.away(value / bound)
        return float(bound * (PENALTY_OFFSET + min(max(u, 0.0), 1.0)))


def _require(target: ViewTarget, objective: Objective) -> None:
    if objective.needs == "silhouette" and not target.has_silhouette:
        raise ValueError(f"objective {objective.name!r} needs a target mask or outline; "
                         f"this target has only a grey image")
    if objective.needs == "image" and target.intensity is None:
        raise ValueError(f"objective {objective.name!r} needs a target grey image; give make_target(image=...)")


# --------------------------------------------------------------------------
# renders and the view test, per render kind
# --------------------------------------------------------------------------
def _see_coverage(target: ViewTarget, coverage, name: str) -> _Seen:
    """Whether the silhouette is non-empty and stays inside the view (on the closed sides)."""
    cov = check_image(coverage, target.image_size_px, "the coverage render")
    if cov.dtype != bool and not math.isfinite(float(cov.sum(dtype=np.float64))):
        raise ValueError("the coverage render contains NaN or infinite values")

    def away(_):
        return 1.0 - _intersection(target, cov) / target.area_px

    above = cov > OUTLINE_LEVEL
    bbox = F.nonzero_bbox(above)
    if bbox is None or target.leaves_view(cov, BORDER_COVERAGE):
        return _Seen(cov, False, False, away)
    return _Seen(cov, True, True, away, above, F.grow_bbox(bbox, cov.shape))


def _see_path_length(target: ViewTarget, path_length, name: str) -> _Seen:
    """Whether the render has bone in the ROI's box, and whether it stays inside the view."""
    pl = check_image(path_length, target.image_size_px, "the path_length render")
    if pl.dtype == bool:
        pl = pl.astype(np.float32)
    if not math.isfinite(float(pl.sum(dtype=np.float64))):
        raise ValueError("the path_length render contains NaN or infinite values")
    measurable = bool(np.any(pl[target.intensity.box] > _PATH_EPS_MM))
    inside = measurable and not target.leaves_view(pl, _PATH_EPS_MM)
    return _Seen(pl, measurable, inside, lambda fraction: fraction if math.isfinite(fraction) else 1.0)


def _contour_segments(contour) -> np.ndarray:
    segments = np.asarray(contour, dtype=float)
    if segments.ndim != 3 or segments.shape[1:] != (2, 2):
        raise ValueError(f"the contour render must have shape (K, 2, 2), got {segments.shape}")
    return segments


def _see_contour(target: ViewTarget, contour, name: str) -> _Seen:
    """Whether there are contour edges and target outline points to compare."""
    segments = _contour_segments(contour)
    points = contour_points(target)
    ok = len(segments) > 0 and len(points) > 0
    return _Seen(segments, ok, ok, lambda _: 1.0, points=points)


def _see_outline(target: ViewTarget, outline, name: str) -> _Seen:
    """Whether the outline is non-empty and inside the image (beyond the outermost pixel centres by < 0.5 px)."""
    if target.open_sides:
        raise ValueError(f"objective {name!r} compares whole silhouettes, but the target touches the image's "
                         f"{', '.join(sorted(target.open_sides))} side(s): use {name.removeprefix('contour_')!r}")
    segments = np.asarray(outline, dtype=float)
    if segments.ndim != 3 or segments.shape[1:] != (2, 2):
        raise ValueError(f"the outline render must have shape (K, 2, 2), got {segments.shape}")
    if not np.all(np.isfinite(segments)):
        raise ValueError("the outline render contains NaN or infinite values")

    def away(_):
        inter = _outline_overlap(target, segments)[0] if len(segments) else 0.0
        return 1.0 - inter / target.area_px

    w, h = target.image_size_px
    p = segments.reshape(-1, 2)
    ok = len(p) > 0 and bool(np.all((p > -0.5) & (p < (w - 0.5, h - 0.5))))
    return _Seen(segments, ok, ok, away)


_SCREENS = {"coverage": _see_coverage, "path_length": _see_path_length, "contour": _see_contour,
            "outline": _see_outline}


def _intersection(target: ViewTarget, cov: np.ndarray) -> float:
    """Soft intersection ``I = sum(min(coverage, target coverage))``, pixels."""
    sl = target.support
    c = cov[sl]
    if c.dtype == bool:
        return float(target.coverage[sl][c].sum(dtype=np.float64))
    return float(np.minimum(c, target.coverage[sl]).sum(dtype=np.float64))


def _distance_bound(target: ViewTarget, **_) -> float:
    w, h = target.image_size_px
    return float(w * w + h * h)


# --------------------------------------------------------------------------
# outline distances (thesis eq. 11)
# --------------------------------------------------------------------------
def _render_points(seen: _Seen) -> np.ndarray:
    r0, r1, c0, c1 = seen.bbox
    return F.crossing_points(seen.data[r0:r1, c0:c1], seen.above[r0:r1, c0:c1], OUTLINE_LEVEL, c0, r0)


def _robust(d2: np.ndarray, loss: str, scale_px: float) -> np.ndarray:
    """Per-point loss of squared distances (px^2), robust to missing or extra outline.

    ``"squared"``: ``d^2`` (the thesis); ``"huber"``: ``d^2`` up to `scale_px`,
    then linear ``2 s d - s^2``; ``"truncated"``: ``min(d^2, s^2)``, so that an
    outline piece farther than `scale_px` (overlap, a segmentation cut) pulls
    no harder than any other.
    """
    if loss == "squared":
        return d2
    if loss not in LOSSES:
        raise ValueError(f"unknown loss {loss!r}: use one of {', '.join(LOSSES)}")
    if not scale_px > 0:
        raise ValueError(f"scale_px must be positive, got {plain(scale_px)}")
    s2 = scale_px * scale_px
    if loss == "truncated":
        return np.minimum(d2, s2)
    return np.where(d2 <= s2, d2, 2.0 * scale_px * np.sqrt(d2) - s2)


def _in_roi(target: ViewTarget, points: np.ndarray) -> np.ndarray:
    """The points (u, v) whose nearest pixel lies in the target's ROI (all without one)."""
    if target.roi is None or len(points) == 0:
        return points
    h, w = target.roi.shape
    u = np.clip(np.rint(points[:, 0]).astype(int), 0, w - 1)
    v = np.clip(np.rint(points[:, 1]).astype(int), 0, h - 1)
    return points[target.roi[v, u]]


def distance(target: ViewTarget, coverage, loss: str = "squared", scale_px: float = 3.0) -> float:
    """Mean squared distance from the render's outline to the target's (thesis eq. 11), px^2.

    ::

        J = (1 / q) sum_i rho(d_i^2),   d_i = min_j |P_i - g_j|

    over the q outline points ``P_i`` of the render (0.5 iso-line crossings,
    `drrreg.features.level_crossings`) inside the target's ROI, and the
    target outline ``g_j`` resampled every `drrreg.targets.OUTLINE_STEP_PX`
    px, so ``d_i`` approximates the distance to the target curve.  ``rho`` is
    the identity (the thesis) or a robust `loss` (one of `LOSSES`) with
    `scale_px`: ``"huber"`` is ``d^2`` up to `scale_px`, then linear
    ``2 s d - s^2``; ``"truncated"`` is ``min(d^2, s^2)``, so that an outline
    piece farther than `scale_px` (overlap, a segmentation cut) pulls no
    harder than any other.  One view of the thesis's sum over planes k.
    Penalty bound ``w^2 + h^2``.
    """
    return OBJECTIVES["distance"](target, coverage, loss=loss, scale_px=scale_px)


def _distance(target: ViewTarget, seen: _Seen, loss: str, scale_px: float) -> float:
    pts = _in_roi(target, _render_points(seen))
    if len(pts) == 0:
        return math.nan
    d, _ = target.tree.query(pts)
    return np.mean(_robust(d * d, loss, scale_px))


def symmetric_distance(target: ViewTarget, coverage) -> float:
    """`distance` plus the same from the target to the render, px^2.

    ::

        J = (1 / q) sum_i min_j |P_i - g_j|^2 + (1 / r) sum_j min_i |g_j - P'_i|^2

    with ``g_j`` here the r target outline points every pixel
    (``target.outline_1px``) and ``P'`` the render's outline vertices and
    segment midpoints.  Unlike eq. 11 alone it also penalises target outline
    that the render does not reach (a too small silhouette).  Penalty bound
    ``2 (w^2 + h^2)``.
    """
    return OBJECTIVES["symmetric_distance"](target, coverage)


def _symmetric_bound(target: ViewTarget) -> float:
    return 2 * _distance_bound(target)


def _symmetric_distance(target: ViewTarget, seen: _Seen) -> float:
    r0, r1, c0, c1 = seen.bbox
    pts = _render_points(seen)
    p0, p1 = F.crossing_segments(seen.data[r0:r1, c0:c1], seen.above[r0:r1, c0:c1], OUTLINE_LEVEL, c0, r0)
    if len(pts) == 0 or len(p0) == 0:
        return math.nan
    d, _ = target.tree.query(pts)
    back, _ = cKDTree(np.concatenate([pts, (p0 + p1) / 2])).query(target.outline_1px)
    return np.mean(d * d) + np.mean(back * back)


def _nearest_segments(points, segments, piece_px: float = 2.0, k: int = 4):
    """The nearest of `segments` (K, 2, 2) to each point: squared distance (px^2), index and parameter.

    Segments are cut into pieces of at most `piece_px`, and each point
    compared with the pieces whose middles are nearest: the `k` nearest,
    twice as many for the points where a piece beyond them could still be
    nearer (the farthest middle closer than the best distance plus half a
    piece), and so on, so the distance is exact.

    Returns
    -------
    d2 : (M,) squared distances
    index : (M,) int, the nearest segment
    t : (M,) in [0, 1], the nearest point ``a + t (b - a)`` on it
    """
    pieces, owner, t0, t1 = cut_into_pieces(segments, piece_px)
    s0, d = pieces[:, 0], pieces[:, 1] - pieces[:, 0]
    tree = cKDTree(s0 + 0.5 * d)
    half = 0.5 * float(np.hypot(*d.T).max())
    d2, piece, t = np.empty(len(points)), np.empty(len(points), dtype=int), np.empty(len(points))
    todo = np.arange(len(points))
    while len(todo):
        k = min(k, len(s0))
        middle, nearest = tree.query(points[todo], k=k)
        middle, nearest = middle.reshape(len(todo), k), nearest.reshape(len(todo), k)
        e, w = d[nearest], points[todo, None, :] - s0[nearest]
        along = np.clip((w * e).sum(axis=2) / np.maximum((e * e).sum(axis=2), 1e-300), 0.0, 1.0)
        r = w - along[..., None] * e
        dist2 = (r * r).sum(axis=2)
        best = np.argmin(dist2, axis=1)
        rows = np.arange(len(todo))
        d2[todo], piece[todo], t[todo] = dist2[rows, best], nearest[rows, best], along[rows, best]
        todo = todo[(middle[:, -1] < np.sqrt(d2[todo]) + half) & (k < len(s0))]
        k *= 2
    return d2, owner[piece], t0[piece] + t * (t1[piece] - t0[piece])


def contour_points(target: ViewTarget) -> np.ndarray:
    """The target outline points (M, 2) that `contour_distance` compares: every 2 px, inside the ROI."""
    return _in_roi(target, target.outline_1px[::2])


def contour_distance(target: ViewTarget, contour, loss: str = "squared", scale_px: float = 3.0) -> float:
    """Mean squared distance from the target outline to the mesh's projected contour, px^2.

    ::

        J = (1 / r) sum_j rho(min_k dist(g_j, s_k)^2)

    over the target outline points ``g_j`` every 2 pixels (off the image
    border, inside the ROI: `contour_points`) and the projected contour
    edges ``s_k`` of the mesh (exact point-to-segment distances); ``rho`` is
    the identity or a robust `loss` (see `distance`): target outline that
    the bone cannot explain (a neighbouring bone's edge, a segmentation
    error) then pulls no harder than `scale_px`.  The contour moves
    continuously with the pose, so J is smooth at sub-pixel scale where
    rendered outlines are a staircase: it is the objective of the local
    refinement.  Interior contour pieces can only shorten distances, so the
    optimum is that of the outline.  An empty contour gives the penalty
    ``3 (w^2 + h^2)``.
    """
    return OBJECTIVES["contour_distance"](target, contour, loss=loss, scale_px=scale_px)


def _contour_distance(target: ViewTarget, seen: _Seen, loss: str, scale_px: float) -> float:
    return float(_robust(_nearest_segments(seen.points, seen.data)[0], loss, scale_px).mean())


def _robust_residual(d: np.ndarray, loss: str, scale_px: float) -> tuple[np.ndarray, np.ndarray]:
    """``psi(d) = sign(d) sqrt(rho(d^2))`` (so ``psi^2`` is the `_robust` loss) and its derivative."""
    psi = np.sign(d) * np.sqrt(_robust(d * d, loss, scale_px))
    a = np.abs(d)
    if loss == "squared":
        return psi, np.ones_like(d)
    far = a > scale_px
    if loss == "truncated":
        return psi, np.where(far, 0.0, 1.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        return psi, np.where(far, scale_px / np.abs(psi), 1.0)


def contour_residuals(target: ViewTarget, contour, loss: str = "squared", scale_px: float = 3.0):
    """`contour_distance` as a sum of squares, with the derivatives of its terms.

    ::

        contour_distance = sum_j f_j^2,    f_j = psi(d_j) / sqrt(r)

    where ``d_j`` is the *signed* distance (px) from target outline point
    ``g_j`` (`contour_points`) to the nearest contour edge ``[a_k, b_k]``
    (the sign of the cross product ``(b_k - a_k) x (g_j - a_k)``: the
    projected contour is oriented, see `drrreg.contour`), so that ``f_j``
    changes smoothly as the contour crosses ``g_j``, and
    ``psi(d) = sign(d) sqrt(rho(d^2))`` with ``rho`` the robust `loss` (see
    `contour_distance`).  The nearest point is ``c_j = (1 - t_j) a_k + t_j b_k``,
    and ``df/dc_j`` is its derivative, so that for contour edges whose ends
    move at ``da``, ``db``: ``df_j = df_dc_j . ((1 - t_j) da + t_j db)`` (to
    first order; the nearest point's sliding along the edge does not change
    the distance).

    Returns
    -------
    f : (r,) float64
        Residuals; none (shape (0,)) when no outline point is compared.
    index : (r,) int
        Nearest contour edge of each point.
    t : (r,) float64
        Parameter of the nearest point on it, in [0, 1].
    df_dc : (r, 2) float64
        Derivative of ``f_j`` with respect to ``c_j`` (u, v), 1/sqrt(r) scaled.

    Raises
    ------
    ValueError
        As `contour_distance`.
    GeometryError
        When the contour is empty (nothing of the bone projects in front of
        the source); a ``ValueError`` too.
    """
    _require(target, OBJECTIVES["contour_distance"])
    segments = _contour_segments(contour)
    points = contour_points(target)
    if len(segments) == 0:
        raise GeometryError("the contour render is empty (nothing of the bone projects in front of the source): "
                            "no residuals")
    if len(points) == 0:
        return np.zeros(0), np.zeros(0, int), np.zeros(0), np.zeros((0, 2))
    d2, index, t = _nearest_segments(points, segments)
    a, b = segments[index, 0], segments[index, 1]
    e = b - a
    offset = points - (a + t[:, None] * e)
    side = np.where(e[:, 0] * (points[:, 1] - a[:, 1]) - e[:, 1] * (points[:, 0] - a[:, 0]) < 0, -1.0, 1.0)
    d = side * np.sqrt(d2)
    # d(d)/dc = -side * offset / |offset|; on the edge itself, minus its unit normal on the positive side
    length = np.maximum(np.hypot(e[:, 0], e[:, 1]), 1e-300)
    normal = np.column_stack([-e[:, 1], e[:, 0]]) / length[:, None]
    with np.errstate(divide="ignore", invalid="ignore"):
        away = np.where((d2 > 1e-18)[:, None], side[:, None] * offset / np.sqrt(d2)[:, None], normal)
    psi, dpsi = _robust_residual(d, loss, scale_px)
    scale = 1.0 / math.sqrt(len(points))
    return psi * scale, index, t, -(dpsi * scale)[:, None] * away


# --------------------------------------------------------------------------
# areas (thesis eq. 10) and overlaps
# --------------------------------------------------------------------------
def _area_bound(target: ViewTarget, normalise: bool) -> float:
    ref = target.area_px
    return 1.0 if normalise else ref * ref


def _unit_bound(target: ViewTarget) -> float:
    return 1.0


def area(target: ViewTarget, coverage, normalise: bool = True) -> float:
    """Intersection-area objective (thesis eq. 10).

    ::

        J = ((I - Ref) / Ref)^2       (normalise=True, default: scale free, in [0, 1])
        J = (I - Ref)^2               (normalise=False: the thesis's form, px^4)

    with ``Ref`` the target area and ``I = sum_pixels min(coverage, target
    coverage)`` the soft intersection, both in pixels (for a plain target mask
    ``I`` is the render's coverage summed inside the mask).  As in the thesis,
    J is 0 for any silhouette that contains the target: enlarging is not
    penalised (use ``iou`` or ``dice`` for that).  Penalty bound 1, or
    ``Ref^2`` when not normalised.
    """
    return OBJECTIVES["area"](target, coverage, normalise=normalise)


def _area(target: ViewTarget, seen: _Seen, normalise: bool) -> float:
    ref = target.area_px
    diff = _intersection(target, seen.data) - ref
    return (diff / ref) ** 2 if normalise else diff * diff


def _coverage_sum(cov) -> float:
    return float(np.count_nonzero(cov)) if cov.dtype == bool else float(cov.sum(dtype=np.float64))


def iou_loss(target: ViewTarget, coverage) -> float:
    """``1 - I / U``: soft Jaccard loss, in [0, 1].

    ``I = sum min(c, t)`` and ``U = sum max(c, t) = A + Ref - I`` with ``c``
    the render's coverage, ``t`` the target coverage, ``A = sum c``.
    Penalty bound 1.
    """
    return OBJECTIVES["iou"](target, coverage)


def _iou(target: ViewTarget, seen: _Seen) -> float:
    inter = _intersection(target, seen.data)
    union = _coverage_sum(seen.data) + target.area_px - inter
    return 1.0 - inter / union


def dice_loss(target: ViewTarget, coverage) -> float:
    """``1 - 2 I / (A + Ref)``: soft Dice loss, in [0, 1] (``I``, ``A`` as in `iou_loss`).  Penalty bound 1."""
    return OBJECTIVES["dice"](target, coverage)


def _dice(target: ViewTarget, seen: _Seen) -> float:
    inter = _intersection(target, seen.data)
    return 1.0 - 2.0 * inter / (_coverage_sum(seen.data) + target.area_px)


# --------------------------------------------------------------------------
# areas and moments of the exact outline (drrreg.contour.silhouette_outline)
# --------------------------------------------------------------------------
def _cross_sum(segments) -> float:
    """``sum cross(a, b) / 2``: the area enclosed by closed oriented edges (Green's theorem), px^2."""
    a, b = segments[:, 0], segments[:, 1]
    return 0.5 * float(np.sum(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]))


def _outline_overlap(target: ViewTarget, outline: np.ndarray) -> tuple[float, float, float]:
    """``(I, A, Ref)``: exact areas of the overlap, the render and the target polygon, px^2.

    The boundary of the overlap is the render's outline inside the target
    polygon and the target's inside the render, both cut where they cross.
    The render is moved by a tiny generic shift first (its area and the
    overlap's change by 1e-7 px times their perimeters), so that where the
    outlines share edges or vertices they cross properly.
    """
    poly, rows = target.polygon
    moved = outline + _SHIFT
    render, own = cut_at_crossings(moved, poly)
    inter = (_cross_sum(render[rows.winding(render.mean(axis=1)) != 0])
             + _cross_sum(own[winding_number(own.mean(axis=1), moved) != 0]))
    return inter, _cross_sum(outline), _cross_sum(poly)


def contour_area(target: ViewTarget, outline, normalise: bool = True) -> float:
    """`area` (thesis eq. 10) of the exact outline: smooth in the pose at sub-pixel scale.

    ``I`` is the exact area of the overlap of the render's outline
    (`drrreg.contour.silhouette_outline`) with the target's outline polygon
    (whose area ``Ref`` it also uses), not a sum over pixels; penalties as
    `area`.  The target must not touch the image border.
    """
    return OBJECTIVES["contour_area"](target, outline, normalise=normalise)


def _contour_area(target: ViewTarget, seen: _Seen, normalise: bool) -> float:
    inter, _, ref = _outline_overlap(target, seen.data)
    diff = inter - ref
    return (diff / ref) ** 2 if normalise else diff * diff


def contour_iou(target: ViewTarget, outline) -> float:
    """`iou_loss` of the exact outline, ``1 - I / (A + Ref - I)`` (see `contour_area`); in [0, 1]."""
    return OBJECTIVES["contour_iou"](target, outline)


def _contour_iou(target: ViewTarget, seen: _Seen) -> float:
    inter, render, ref = _outline_overlap(target, seen.data)
    return 1.0 - inter / (render + ref - inter)


def contour_inertia(target: ViewTarget, outline, centroid_weight: float = 1.0) -> float:
    """`inertia` (thesis eqs. 3-9 and the centroid term) of the exact outline, as a line density.

    The render's outline (`drrreg.contour.silhouette_outline`) replaces the
    iso-line of rendered pixels, so the moments vary smoothly with the pose;
    penalties and bound as `inertia`.  The target must not touch the image border.
    """
    return OBJECTIVES["contour_inertia"](target, outline, centroid_weight=centroid_weight)


def _contour_inertia(target: ViewTarget, seen: _Seen, centroid_weight: float) -> float:
    outline = seen.data
    return _inertia_value(target, F.segment_inertia(outline[:, 0], outline[:, 1], normalise=True), centroid_weight)


# --------------------------------------------------------------------------
# moments of inertia (thesis eqs. 3-9)
# --------------------------------------------------------------------------
def inertia_terms(reference, current) -> tuple[float, float]:
    """The thesis's eigenvalue and eigenvector terms for one plane (eqs. 3 and 4).

    ::

        lambda_T = (lambda1 / lambdaRef1 - 1)^2 + (lambda2 / lambdaRef2 - 1)^2
        nu_T     = (vRef1 . v2)^2 + (vRef2 . v1)^2

    ``nu_T`` is 0 when the principal axes coincide (and ``2 sin^2 theta`` for
    axes turned by theta); it is ill-defined for a round outline
    (``lambda1 ~ lambda2``).

    Parameters
    ----------
    reference, current : (eigenvalues, eigenvectors, centroid)
        As returned by `drrreg.features.inertia` (eigenvalues descending,
        eigenvectors as columns).

    Returns
    -------
    lambda_T, nu_T : float
    """
    lr, vr = np.asarray(reference[0], float), np.asarray(reference[1], float)
    lc, vc = np.asarray(current[0], float), np.asarray(current[1], float)
    lam = (lc[0] / lr[0] - 1.0) ** 2 + (lc[1] / lr[1] - 1.0) ** 2
    nu = float(np.sum(vr[:, 0] * vc[:, 1])) ** 2 + float(np.sum(vr[:, 1] * vc[:, 0])) ** 2
    return float(lam), nu


def inertia(target: ViewTarget, coverage, centroid_weight: float = 1.0) -> float:
    """Moments-of-inertia objective (thesis eqs. 3-9) with a centroid term.

    ::

        J = lambda_T + nu_T + centroid_weight * |c - cRef|^2 / lambdaRef1

    with ``lambda_T``, ``nu_T`` from `inertia_terms`, and eigenvalues,
    eigenvectors and centroids of the inertia tensors of the two outlines
    (eqs. 6-9: ``I_xx = sum y^2``, ``I_yy = sum x^2``, ``I_xy = -sum x y``
    about the centroid).  The outlines are taken as uniform line densities
    (`drrreg.features.segment_inertia`: the limit of the thesis's unit masses
    on densely resampled outline points) and the tensors divided by the
    outline length, so the values do not depend on how densely either
    outline is sampled (the thesis's plain sums would also scale with the
    number of points).  The eigenvalue ratios make ``lambda_T`` scale free,
    as the thesis's normalisation.  The thesis's terms constrain rotation and
    scale only; the centroid term, the squared centroid distance divided by
    ``lambdaRef1`` (about half the squared radius of the target along its
    long axis, px^2), makes translation observable and is scale free too.

    Penalty bound: ``max(1, (L / lambdaRef1 - 1)^2) + max(1, (L / lambdaRef2 - 1)^2)
    + 2 + centroid_weight * (w^2 + h^2) / lambdaRef1`` with ``L = (w^2 + h^2) / 4``,
    the largest eigenvalue an outline inside the image can have.
    """
    return OBJECTIVES["inertia"](target, coverage, centroid_weight=centroid_weight)


def _inertia(target: ViewTarget, seen: _Seen, centroid_weight: float) -> float:
    r0, r1, c0, c1 = seen.bbox
    p0, p1 = F.crossing_segments(seen.data[r0:r1, c0:c1], seen.above[r0:r1, c0:c1], OUTLINE_LEVEL, c0, r0)
    if len(p0) == 0:
        return math.nan
    return _inertia_value(target, F.segment_inertia(p0, p1, normalise=True), centroid_weight)


def _inertia_bound(target: ViewTarget, centroid_weight: float) -> float:
    if target.inertia is None or not target.inertia[0][1] > 0:
        raise ValueError("the target outline is degenerate (no extent inside the image): inertia is undefined")
    ref_vals = target.inertia[0]
    w, h = target.image_size_px
    big = (w * w + h * h) / 4.0
    return (max(1.0, (big / ref_vals[0] - 1) ** 2) + max(1.0, (big / ref_vals[1] - 1) ** 2) + 2.0
            + abs(centroid_weight) * 4 * big / ref_vals[0])


def _inertia_value(target: ViewTarget, current, centroid_weight: float) -> float:
    lam, nu = inertia_terms(target.inertia, current)
    ref_vals, _, ref_c = target.inertia
    return lam + nu + centroid_weight * float(np.sum((current[2] - ref_c) ** 2)) / ref_vals[0]


# --------------------------------------------------------------------------
# intensity objectives
# --------------------------------------------------------------------------
def _dot(a, b) -> float:
    # not `a @ b`: a BLAS call, whose threads cost milliseconds on a busy machine
    return float(np.multiply(a, b).sum())


def _correlation_loss(signals) -> float:
    """``1 - mean NCC`` of (unit reference, render samples) pairs, in [0, 2]; NaN if no render signal varies."""
    corr = []
    for ref, s in signals:
        u = zero_mean_unit(s)
        corr.append(None if u is None else _dot(ref, u))
    if all(c is None for c in corr):
        return math.nan
    loss = 1.0 - sum(0.0 if c is None else c for c in corr) / len(corr)
    return min(max(loss, 0.0), 2.0)


def ncc(target: ViewTarget, path_length) -> float:
    """``1 - NCC`` between the grey image and the signed path length, inside the ROI; in [0, 2].

    ::

        NCC = sum (a - mean a)(b - mean b) / sqrt(sum (a - mean a)^2 sum (b - mean b)^2)

    over the ROI pixels, ``a`` the target image, ``b = -path_length`` for
    polarity ``"dark"`` and ``+path_length`` for ``"bright"``.  NCC is
    invariant to a linear change of grey levels, not to the exponential of
    X-ray attenuation, so a real image correlates well but not perfectly.
    Penalty (see the module docstring) when the render has no bone in the
    ROI (``2 * 3 = 6``) or leaves the view on a closed side.
    """
    return OBJECTIVES["ncc"](target, path_length)


def _ncc_bound(target: ViewTarget) -> float:
    if target.intensity.image_n is None:
        raise ValueError("the target image is constant inside the ROI: ncc is undefined")
    return 2.0


def _ncc(target: ViewTarget, seen: _Seen) -> float:
    it = target.intensity
    return _correlation_loss([(it.image_n, it.samples(seen.data[it.box] * target.path_length_sign))])


def gradient_correlation(target: ViewTarget, path_length) -> float:
    """``1 - GC`` (Penney et al. 1998), inside the ROI; in [0, 2].

    ::

        GC = (NCC(dI/du, dB/du) + NCC(dI/dv, dB/dv)) / 2

    with 3x3 Sobel gradients of the target image ``I`` and of the signed path
    length ``B`` (as in `ncc`), computed on the ROI's box grown by one pixel
    (reflected at the image border) and compared on the ROI pixels.  A
    gradient of the render with no variance counts as zero correlation.
    Penalties as `ncc`.
    """
    return OBJECTIVES["gradient_correlation"](target, path_length)


def _gradient_bound(target: ViewTarget) -> float:
    if target.intensity.gu_n is None or target.intensity.gv_n is None:
        raise ValueError("the target image has no gradient along u or v inside the ROI: "
                         "gradient_correlation is undefined")
    return 2.0


def _gradient_correlation(target: ViewTarget, seen: _Seen) -> float:
    it = target.intensity
    gu, gv = sobel_gradients(seen.data[it.grad_box] * target.path_length_sign)
    return _correlation_loss([(it.gu_n, it.samples(gu[it.grad_inner])), (it.gv_n, it.samples(gv[it.grad_inner]))])


def local_ncc(target: ViewTarget, path_length, patch_px=(15.0,)) -> float:
    """``1 - LNCC``: patch-wise NCC of the grey image and the signed DRR, inside the ROI; in [0, 2].

    `drrreg.similarity.local_ncc` over the ROI's box, the ROI as weights, at
    each of `patch_px` (Gaussian windows, px) averaged.  Unlike `ncc` it asks
    only that each neighbourhood's edges line up, so soft tissue, other bones
    and a smooth background trend that the model lacks spoil it far less.
    Penalties as `ncc`.
    """
    return OBJECTIVES["local_ncc"](target, path_length, patch_px=patch_px)


def _local_ncc(target: ViewTarget, seen: _Seen, patch_px) -> float:
    it = target.intensity
    drr = seen.data[it.box] * target.path_length_sign
    return 1.0 - similarity.local_ncc(target.image[it.box], drr, patch_px, it.inner)


def mutual_information(target: ViewTarget, path_length, bins: int = 32) -> float:
    """``2 - NMI``: normalised mutual information of the grey image and the DRR, inside the ROI; in [0, 1].

    `drrreg.similarity.mutual_information` (partial-volume binning, `bins`
    per image): it needs no linear relation between the image's grey levels
    and the line integral (raw intensities, unknown polarity or gamma).
    Penalties as `ncc`.
    """
    return OBJECTIVES["mutual_information"](target, path_length, bins=bins)


def _mutual_information(target: ViewTarget, seen: _Seen, bins) -> float:
    it = target.intensity
    return 2.0 - similarity.mutual_information(target.image[it.box], seen.data[it.box], it.inner, bins)


def _unit_image_bound(target: ViewTarget, **_) -> float:
    if target.intensity.image_n is None:
        raise ValueError("the target image is constant inside the ROI: intensity objectives are undefined")
    return 1.0


def _lncc_bound(target: ViewTarget, **_) -> float:
    return 2.0 * _unit_image_bound(target)


# --------------------------------------------------------------------------
# registry and weighted sum
# --------------------------------------------------------------------------
OBJECTIVES = {o.name: o for o in (
    Objective("distance", distance, "coverage", "silhouette", _distance_bound, _distance),
    Objective("symmetric_distance", symmetric_distance, "coverage", "silhouette", _symmetric_bound,
              _symmetric_distance),
    Objective("contour_distance", contour_distance, "contour", "silhouette", _distance_bound, _contour_distance),
    Objective("area", area, "coverage", "silhouette", _area_bound, _area),
    Objective("iou", iou_loss, "coverage", "silhouette", _unit_bound, _iou),
    Objective("dice", dice_loss, "coverage", "silhouette", _unit_bound, _dice),
    Objective("inertia", inertia, "coverage", "silhouette", _inertia_bound, _inertia),
    Objective("contour_area", contour_area, "outline", "silhouette", _area_bound, _contour_area),
    Objective("contour_iou", contour_iou, "outline", "silhouette", _unit_bound, _contour_iou),
    Objective("contour_inertia", contour_inertia, "outline", "silhouette", _inertia_bound, _contour_inertia),
    Objective("ncc", ncc, "path_length", "image", _ncc_bound, _ncc),
    Objective("gradient_correlation", gradient_correlation, "path_length", "image", _gradient_bound,
              _gradient_correlation),
    Objective("local_ncc", local_ncc, "path_length", "image", _lncc_bound, _local_ncc),
    Objective("mutual_information", mutual_information, "path_length", "image", _unit_image_bound,
              _mutual_information),
)}
"""Objective name -> its `Objective` record."""


#: The least and the largest non-zero objective weight.
WEIGHT_RANGE = (1e-6, 1e6)


def check_objectives(weights: dict, options: dict | None = None) -> None:
    """Check objective weights and options against `OBJECTIVES` before anything is rendered.

    Parameters
    ----------
    weights : dict[str, float]
        Objective name -> weight.
    options : dict[str, dict], optional
        Objective name -> keyword options (`Objective.options`).

    Raises
    ------
    drrreg.errors.InputError
        Unknown objective names or options (the message lists the known
        ones), or weights that are negative, not finite numbers or outside
        `WEIGHT_RANGE` (0 aside).

    Examples
    --------
    >>> check_objectives({"distance": 1.0}, {"distance": {"loss": "huber"}})
    >>> check_objectives({"distanse": 1.0})
    Traceback (most recent call last):
    ...
    drrreg.errors.InputError: unknown objective(s) ['distanse']; known objectives: distance, ...
    """
    unknown = sorted(set(weights) - set(OBJECTIVES))
    if unknown:
        raise InputError(f"unknown objective(s) {unknown}; known objectives: {', '.join(OBJECTIVES)}")
    options = {} if options is None else options
    if not isinstance(options, dict) or not all(isinstance(v, dict) for v in options.values()):
        raise InputError("options must map objective names to keyword options, "
                         f"e.g. {{'area': {{'normalise': False}}}}, got {options!r}")
    unknown = sorted(set(options) - set(OBJECTIVES))
    if unknown:
        raise InputError(f"options for unknown objective(s) {unknown}; known objectives: {', '.join(OBJECTIVES)}")
    for name, kwargs in options.items():
        OBJECTIVES[name].check_options(kwargs)
    for name, wt in weights.items():
        try:
            finite = math.isfinite(float(wt)) and not isinstance(wt, bool)
        except (TypeError, ValueError, OverflowError):
            finite = False
        if not finite or float(wt) < 0:
            # a negative weight would maximise the mismatch
            raise InputError(f"weight of {name!r} must be a finite number of at least 0, got {plain(wt)}")
        if float(wt) and not WEIGHT_RANGE[0] <= float(wt) <= WEIGHT_RANGE[1]:
            # only the weights' ratios matter; beyond these a weighted sum overflows or a term vanishes in the others
            raise InputError(f"weight of {name!r} must be 0 or from {WEIGHT_RANGE[0]:g} to {WEIGHT_RANGE[1]:g} (only "
                             f"the weights' ratios matter: scale them together), got {plain(wt)}")


def evaluate(weights: dict, targets: dict, renders: dict, options: dict | None = None):
    """Weighted sum of objectives over views.

    ::

        total = sum_terms sum_views weights[term] * OBJECTIVES[term](targets[view], renders[view][kind])

    Parameters
    ----------
    weights : dict[str, float]
        Objective name -> weight; names from `OBJECTIVES`.  Zero weights are skipped.
    targets : dict[str, ViewTarget]
        View name -> target.  Every view of `targets` is evaluated.
    renders : dict[str, dict[str, ndarray]]
        View name -> ``{"coverage": ..., "path_length": ...}``, with at least
        the kinds (`Objective.render_kind`) the weighted objectives need.
    options : dict[str, dict], optional
        Objective name -> keyword arguments, e.g. ``{"area": {"normalise": False}}``.

    Returns
    -------
    total : float
    per_term : dict[str, dict[str, float]]
        ``per_term[name][view]``: the unweighted value of each term in each view.

    Raises
    ------
    ValueError
        Unknown objective names or options (`check_objectives`), non-finite
        weights, or missing views or render kinds.
    """
    check_objectives(weights, options)
    options = options or {}
    if not targets:
        raise ValueError("no target views to evaluate")
    total = 0.0
    per_term: dict[str, dict[str, float]] = {}
    for name, wt in weights.items():
        if wt == 0:
            continue
        objective, kwargs = OBJECTIVES[name], options.get(name, {})
        kind = objective.render_kind
        per_term[name] = {}
        for view, target in targets.items():
            if view not in renders:
                raise ValueError(f"no render for view {view!r} (renders have {sorted(renders)})")
            if kind not in renders[view]:
                raise ValueError(f"the render of view {view!r} lacks {kind!r}, needed by {name!r}")
            value = objective(target, renders[view][kind], **kwargs)
            per_term[name][view] = value
            total += float(wt) * value
    return float(total), per_term
