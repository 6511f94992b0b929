"""Synthetic calibration images: bead plates and line grids seen through a known distortion.

The images of `drrreg.distortion`'s calibration (`calibrate_from_grid_image`)
with their truth, for tests, benchmarks and demonstrations.  Conventions as in
`drrreg.distortion`.
"""

from __future__ import annotations

import math

import numpy as np

from ..distortion.points import rotate_uv
from ..checks import plain, positive_pair
from ..fluoroscope import pixel_grid

__all__ = ["bead_plate_image", "line_grid_image"]


def _render(image_size_px, pattern, distortion, supersample: int = 4) -> np.ndarray:
    """Mean of ``pattern(ideal uv)`` over ``supersample^2`` points of each observed pixel.

    The ideal positions of the sub-pixel points come from the undistortion of
    the pixel centre and its derivatives (forward differences over half a
    pixel): a linearisation good to about 1e-4 px for intensifier distortion,
    for three undistortions instead of ``supersample^2``.
    """
    w, h = positive_pair(image_size_px, "image_size_px", integer=True)
    grid = pixel_grid((w, h))
    if distortion is None:
        centre, along_u, along_v = grid, np.array([1.0, 0.0]), np.array([0.0, 1.0])
    else:
        centre = distortion.undistort(grid)
        along_u = (distortion.undistort(grid + (0.5, 0.0)) - centre) / 0.5
        along_v = (distortion.undistort(grid + (0.0, 0.5)) - centre) / 0.5
    offsets = (np.arange(supersample) + 0.5) / supersample - 0.5
    total = np.zeros(len(grid))
    for dv in offsets:
        for du in offsets:
            total += pattern(centre + du * along_u + dv * along_v)
    return (total / supersample**2).reshape(h, w)


def _plate_coordinates(uv, image_size_px, pitch_px, rotation_deg) -> np.ndarray:
    """Ideal pixels in units of the pitch, in the plate's axes, from the image centre."""
    w, h = image_size_px
    return rotate_uv(uv - ((w - 1) / 2.0, (h - 1) / 2.0), -math.radians(rotation_deg)) / pitch_px


def _noisy(image, noise_sigma, seed) -> np.ndarray:
    if not (np.isfinite(noise_sigma) and noise_sigma >= 0):
        raise ValueError(f"noise_sigma must be a non-negative number, got {plain(noise_sigma)}")
    return (image + np.random.default_rng(seed).normal(0.0, noise_sigma, image.shape)).astype(np.float32)


def bead_plate_image(image_size_px=(1024, 1024), pitch_px: float = 40.0, bead_diameter_px: float = 6.0,
                     distortion=None, noise_sigma: float = 0.02, seed: int = 0,
                     rotation_deg: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """A synthetic radiograph of a bead plate, with the true bead positions.

    Spherical beads on a square lattice centred on the image, background 1
    and bead centres 0.5 (attenuation along the chord through a sphere),
    seen through ``distortion``: each observed pixel averages the ideal
    pattern at the undistorted positions of 4 x 4 sub-pixel points (exact
    anti-aliasing of the distorted beads, without a resampling blur), then
    Gaussian noise is added.

    Parameters
    ----------
    image_size_px : (int, int)
        Width and height, pixels.
    pitch_px, bead_diameter_px : float
        Bead spacing and diameter in the ideal image, pixels.
    distortion : optional
        Model with ``undistort`` and ``distort`` (e.g. `drrreg.distortion.RadialDistortion`); none by default.
    noise_sigma : float
        Standard deviation of additive Gaussian noise (background = 1).
    seed : int
        Seed of the noise.
    rotation_deg : float
        Rotation of the plate on the detector, degrees from +u toward +v.

    Returns
    -------
    image : (h, w) float32 ndarray
    ideal_uv : (N, 2) ndarray
        Ideal centres of the beads whose observed centres lie at least a bead
        diameter inside the image (the detectable ones), row by row.
    """
    size = positive_pair(image_size_px, "image_size_px", integer=True)
    if not (0 < bead_diameter_px < pitch_px):
        raise ValueError(f"need 0 < bead_diameter_px < pitch_px, got {plain(bead_diameter_px)} and {plain(pitch_px)}")
    radius = bead_diameter_px / (2.0 * pitch_px)  # in pitches

    def pattern(uv):
        q = _plate_coordinates(uv, size, pitch_px, rotation_deg)
        r2 = ((q - np.round(q)) ** 2).sum(axis=1) / radius**2
        return 1.0 - 0.5 * np.sqrt(np.clip(1.0 - r2, 0.0, None))

    image = _noisy(_render(size, pattern, distortion), noise_sigma, seed)
    n = math.ceil(math.hypot(*size) / pitch_px)
    j, i = np.mgrid[-n : n + 1, -n : n + 1]
    lattice = np.column_stack([i.ravel(), j.ravel()]) * pitch_px
    ideal = rotate_uv(lattice, math.radians(rotation_deg)) + ((size[0] - 1) / 2.0, (size[1] - 1) / 2.0)
    observed = ideal if distortion is None else distortion.distort(ideal)
    margin = bead_diameter_px
    with np.errstate(invalid="ignore"):
        inside = np.all((observed >= margin - 0.5) & (observed <= np.array(size) - 0.5 - margin), axis=1)
    return image, ideal[inside]


def line_grid_image(image_size_px=(1024, 1024), pitch_px: float = 40.0, line_width_px: float = 3.0,
                    distortion=None, noise_sigma: float = 0.02, seed: int = 0, rotation_deg: float = 0.0) -> np.ndarray:
    """A synthetic radiograph of a grid of dark lines (background 1, lines 0.5).

    Lines every ``pitch_px`` along both axes of the ideal image, crossing at
    the image centre, rendered like `bead_plate_image` (4 x 4 supersampling
    through ``distortion``, then Gaussian noise).  The cells between the lines
    are bright squares of side ``pitch_px - line_width_px``, centred on the
    lattice ``centre + pitch_px * (i + 1/2, j + 1/2)`` (before rotation).

    Parameters
    ----------
    image_size_px, distortion, noise_sigma, seed, rotation_deg
        As in `bead_plate_image` (``distortion`` needs only ``undistort``).
    pitch_px, line_width_px : float
        Line spacing and width in the ideal image, pixels.

    Returns
    -------
    (h, w) float32 ndarray
    """
    size = positive_pair(image_size_px, "image_size_px", integer=True)
    if not (0 < line_width_px < pitch_px):
        raise ValueError(f"need 0 < line_width_px < pitch_px, got {plain(line_width_px)} and {plain(pitch_px)}")
    half_width = line_width_px / (2.0 * pitch_px)  # in pitches

    def pattern(uv):
        q = _plate_coordinates(uv, size, pitch_px, rotation_deg)
        on_line = np.any(np.abs(q - np.round(q)) < half_width, axis=1)
        return 1.0 - 0.5 * on_line

    return _noisy(_render(size, pattern, distortion), noise_sigma, seed)
