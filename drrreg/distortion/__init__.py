"""Image-intensifier distortion: models, bead-plate calibration and resampling.

An image intensifier bends the picture a flat detector would form: its curved
input phosphor gives *pincushion* (points pushed outward, more so toward the
rim) and the Earth's magnetic field deflects its electrons into an
*S-distortion* (a rotation about the centre that grows with the radius).

Conventions (the same as `drrreg.fluoroscope`)
----------------------------------------------
Images are numpy arrays indexed ``[v, u]`` (row, column) of shape
``(height, width)``; sizes are written ``(width, height)``; pixel
``(u, v) = (0, 0)`` is the *centre* of the top-left pixel.  Point sets are
``(N, 2)`` arrays of ``(u, v)`` pixels.  *Observed* coordinates are those of
the image the intensifier delivers, *ideal* ones those of the undistorted
image that the pinhole model of `drrreg.fluoroscope` describes.  Every model
has ``distort(uv_ideal) -> uv_observed`` and ``undistort(uv_observed) ->
uv_ideal``; points with NaN coordinates (a projection behind the source) stay
NaN.

Modules
-------
`drrreg.distortion.models`
    `RadialDistortion` (closed-form pincushion/barrel plus S-distortion: the
    truth of simulations), `PolynomialDistortion` (bivariate polynomials
    observed -> ideal: what a calibration estimates), `fit_distortion`,
    `undistort_points` and `undistortion_error_px` (two models compared up to
    the similarity that fixes an ideal image, e.g. a calibration against the
    truth).
`drrreg.distortion.detection`
    `detect_beads` -> `match_grid` -> `fit_distortion`, or all three at once
    with `calibrate_from_grid_image`, from an image of a bead plate or a grid
    of dark lines.
`drrreg.distortion.resampling`
    `undistort_image` (observed -> ideal) and `distort_image` (ideal ->
    observed, for simulation) through the cached tables of `remap_tables`.
`drrreg.distortion.points`
    Checks, rotations and similarities of point sets.

Synthetic calibration images with a known distortion are made by
`drrreg.synthetic.bead_plate_image` and `drrreg.synthetic.line_grid_image`.
"""

from .detection import CalibrationReport, calibrate_from_grid_image, detect_beads, match_grid
from .models import (
    FitReport,
    PolynomialDistortion,
    RadialDistortion,
    fit_distortion,
    min_correspondences,
    undistort_points,
    undistortion_error_px,
)
from .resampling import distort_image, remap_tables, undistort_image

__all__ = [
    "CalibrationReport",
    "FitReport",
    "PolynomialDistortion",
    "RadialDistortion",
    "calibrate_from_grid_image",
    "detect_beads",
    "distort_image",
    "fit_distortion",
    "match_grid",
    "min_correspondences",
    "remap_tables",
    "undistort_image",
    "undistort_points",
    "undistortion_error_px",
]
