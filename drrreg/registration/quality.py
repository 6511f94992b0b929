"""Whether a registration fits: `fit_quality`, and the warnings a result's reader must see."""

from __future__ import annotations

import logging
import math
import weakref

import numpy as np

from .. import objectives as obj
from ..fluoroscope import close_views, pixels_per_mm
from ..mesh import facet_deviation_mm
from ..model import BoneModel
from ..pose import transform_points

_log = logging.getLogger("drrreg.registration")

__all__ = ["fit_quality", "warn_fit", "warn_outside", "warn_faceting",
           "GOOD_RMS_PX", "POOR_RMS_PX", "GOOD_CORRELATION", "POOR_CORRELATION", "CLEAR_BASIN_GAP",
           "FACET_WARNING_PX"]


#: Fit-quality thresholds: RMS outline distance (px) and correlation (1 - loss) of a good and of a poor fit.
#: Registered real radiographs correlate less than synthetic ones (soft tissue, the carpus and beads are in
#: no DRR): the wrist's radius and ulna at their optimum have a gradient correlation of 0.37-0.41 a view.
GOOD_RMS_PX, POOR_RMS_PX = 1.0, 3.0
GOOD_CORRELATION, POOR_CORRELATION = 0.3, 0.15
#: A fit's basin is clearly the best when the next distinct basin's objective is at least this fraction above
#: its own: the wrist radius's two minima 5 deg apart differ by 1.3-1.4%, the held-out radiographs' wrong and
#: true basins by 8-11%.
CLEAR_BASIN_GAP = 0.02


def fit_quality(terms: dict, targets: dict, fluoroscopes: dict, pivot_world, on_bound: bool = False,
                options: dict | None = None, unconfirmed_searches: int = 0, basins: list | None = None) -> dict:
    """How well a registration's renders fit each view, in plain units, and a flag with its reason.

    Per view: ``rms_px`` and ``rms_mm`` (at the bone) of the outline distance
    for ``contour_distance`` / ``distance`` terms, ``iou`` for the overlap
    terms, ``correlation`` (1 - loss) for ``ncc``, ``gradient_correlation``
    and ``local_ncc``.  The flag is "failed" when the pose ended on the
    search box's bound or a view shows a penalty (the bone left the view),
    "poor" when a view's RMS exceeds `GOOD_RMS_PX` or its correlation is
    below `GOOD_CORRELATION`, or two views look along one line
    (`drrreg.fluoroscope.close_views`: depth unseen), else "good" (beyond `POOR_RMS_PX` /
    `POOR_CORRELATION`: "failed").  `unconfirmed_searches` global searches
    that ended in as many poses (``restart_threshold="agree"``) make it at best "poor".

    With `basins` (`RegistrationResult.basins`, the distinct poses a
    multi-hypothesis search refined, best first) a correlation is judged
    against what the model reaches on the same images, not against
    `GOOD_CORRELATION`: real radiographs hold much that no DRR has, and right
    fits correlated 0.3 while wrong ones 12 mm off passed it.  The fit is
    "poor" when another basin's objective is within `CLEAR_BASIN_GAP` of the
    best's; ``basin_gap`` is that fraction (None with one basin).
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
                mm_per_px = 1.0 / pixels_per_mm(f, pivot_world)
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
                if corr < (POOR_CORRELATION if basins else GOOD_CORRELATION):
                    worse("poor" if corr >= POOR_CORRELATION else "failed",
                          f"view {view}: {term} correlation {corr:.2f} only")
    for a, b, angle in close_views(fluoroscopes, pivot_world):
        worse("poor", f"views {a} and {b} look along one line ({angle:.2g} deg apart): the bone's depth along their "
                      "beams is unseen, as in a single view")
    if far:
        reasons.append("far from any fit: check the initial pose, the mesh's units (mesh_scale) and the "
                       "fluoroscope's geometry")
    if on_bound:
        worse("failed", "the pose ended on the search box's bound: widen the search or check the initial pose "
                        "(mesh units, fluoroscope geometry)")
    if unconfirmed_searches:
        worse("poor", f"{unconfirmed_searches} global searches ended in {unconfirmed_searches} different poses "
                      "(the lowest objective is kept): check the start, widen the search or add restarts")
    gap = None
    if basins and len(basins) > 1:
        best, runner_up = basins[0], basins[1]
        gap = (runner_up["objective"] - best["objective"]) / max(abs(best["objective"]), 1e-12)
        if gap < CLEAR_BASIN_GAP:
            worse("poor", f"another basin {runner_up['rotation_from_best_deg']:.1f} deg / "
                          f"{runner_up['translation_from_best_mm']:.1f} mm away scores within {100 * gap:.1f}% of "
                          "this one: the images do not settle between them; overlay both (drrreg render --overlay) "
                          "and check the start")
    return {"flag": flag, "reason": "; ".join(reasons) or "every view fits", "views": views, "basin_gap": gap}


def warn_fit(quality: dict, errors: dict, restarts: int, views: int, agreeing: bool = False) -> None:
    """Say in one logged line per registration what its reader must know (and what to do about it)."""
    parts = []
    if quality["flag"] != "good":
        parts.append(f"fit {quality['flag']}: {quality['reason']}")
    if restarts and not agreeing:
        parts.append(f"the global search was restarted {restarts} time(s): the first fit's objective was above "
                     "restart_threshold (each restart costs another search; a start nearer the pose, or a wider "
                     "first search, saves them)")
    if views == 1 and errors:
        # Always: a sub-mm standard error still hid depth errors of 3-4 of them (the model's and the
        # target's systematic errors are in no standard error), and in-plane errors are far smaller.
        (view,) = errors["views"].values()
        along, across = view["translation_along_beam_mm"], view["translation_across_beam_mm"]
        parts.append(f"single plane: the depth along the beam is weakly determined (standard error {along:.3g} mm, "
                     f"{along / across if across > 0 else math.inf:.0f}x the {across:.2g} mm across it; errors of "
                     "the model or the target add to it); add a second view or trust the in-plane pose only")
    if parts:
        _log.warning("; ".join(parts))
    elif restarts:
        _log.info("%d global searches until two agreed on the pose", restarts + 1)


def warn_outside(fluoroscopes: dict, model: BoneModel, world_from_mesh) -> None:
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


def warn_faceting(model: BoneModel, fluoroscopes: dict, point_world) -> None:
    """Warn (once per mesh) when the mesh's facets are coarse for the views' pixels at the bone."""
    px_per_mm = {name: pixels_per_mm(f, point_world) for name, f in fluoroscopes.items()}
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
