"""Regions of interest from the bone's projection."""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from ..errors import GeometryError, InputError
from ..fluoroscope import pixels_per_mm
from ..model import BoneModel
from ..pose import transform_points

__all__ = ["projection_roi", "rois_at"]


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
        margin_px = float(margin_mm) * pixels_per_mm(fluoroscope, transform_points(T, pivot))
    silhouette = np.asarray(renderer.render(fluoroscope, model.mesh, T, "silhouette"), dtype=bool)
    if not silhouette.any():
        raise GeometryError("the bone does not project into the view at its initial pose: check the initial pose "
                            "and the fluoroscope (units, world_from_source)")
    return ndimage.distance_transform_edt(~silhouette) <= float(margin_px)


def rois_at(renderer, model, fluoroscopes, targets, follow_roi, pose, pivot) -> dict:
    """The targets, the ROIs of the `follow_roi` views re-made from the bone's projection at `pose`."""
    moved = dict(targets)
    for name, spec in follow_roi.items():
        try:
            roi = projection_roi(renderer, model, fluoroscopes[name], pose, spec.margin_px, spec.margin_mm, pivot)
            moved[name] = targets[name].with_roi(roi)
        except (GeometryError, ValueError):  # out of the view, or nothing left after exclusions: keep the ROI
            pass
    return moved
