"""Calibration from an image of a bead plate or line grid.

`detect_beads` -> `match_grid` -> `fit_distortion`, or all three at once with
`calibrate_from_grid_image`, from an image of a regular bead plate (dark beads
on a bright background) or of a grid of dark lines (its bright cells are the
"beads": ``polarity="bright"`` and cell-sized diameters).  The ideal grid is a
similarity of the integer lattice fitted to the beads nearest the image
centre, where distortion is smallest: it fixes the scale, rotation and offset
of the ideal image, which the polynomial alone cannot tell apart from
distortion.  Conventions as in `drrreg.distortion`.
"""

from __future__ import annotations

import heapq
import math
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.spatial import cKDTree
from skimage.filters import threshold_otsu

from ..fluoroscope import pixel_grid
from .models import FitReport, PolynomialDistortion, fit_distortion, min_correspondences
from ..checks import finite_pair, plain
from .points import fit_similarity, transform_uv, uv_points

__all__ = ["CalibrationReport", "calibrate_from_grid_image", "detect_beads", "match_grid"]

_MIN_GRID_POINTS = 9
_MATCH_TOLERANCE = 0.35  # of the local pitch: how far a bead may lie from its predicted position


def _image(image) -> np.ndarray:
    img = np.asarray(image)
    if img.ndim != 2 or min(img.shape) < 2:
        raise ValueError(f"image must be a 2D (height, width) array, got shape {img.shape}")
    if not (np.issubdtype(img.dtype, np.number) or img.dtype == bool):
        raise ValueError(f"image must be numeric, got dtype {img.dtype}")
    if not np.all(np.isfinite(img)):
        raise ValueError("image contains NaN or inf: fill undefined pixels (e.g. np.nan_to_num) first")
    return img


# --- calibration from an image of a bead plate or line grid ------------------------
def detect_beads(image, min_diameter_px: float = 3.0, max_diameter_px: float = 20.0,
                 polarity: str = "dark") -> np.ndarray:
    """Sub-pixel centres of round blobs (the beads of a dewarping phantom).

    The image is smoothed (Gaussian of 1 px) against noise; a morphological
    top-hat (black for dark beads, white for bright ones) with a square wider
    than ``max_diameter_px`` removes the background and its slow variations;
    Otsu's threshold of the top-hat separates blobs from background.
    Connected components whose area-equivalent diameter lies within the
    limits and that do not touch the image border (a cut bead has a biased
    centre) are kept, and each centre is the centroid of its pixels weighted
    by the top-hat signal above the threshold.

    Parameters
    ----------
    image : (h, w) array_like
        Grey image, finite.
    min_diameter_px, max_diameter_px : float
        Range of the diameter of a thresholded bead, pixels.
    polarity : {"dark", "bright"}
        Beads darker (radio-opaque beads on a radiograph) or brighter than
        the background (the cells of a grid of dark lines).

    Returns
    -------
    (N, 2) ndarray
        Bead centres ``(u, v)``, pixels, in no particular order; possibly empty.
    """
    img = _image(image).astype(np.float32)
    if not 0 < min_diameter_px <= max_diameter_px:
        raise ValueError("need 0 < min_diameter_px <= max_diameter_px, "
                         f"got {plain(min_diameter_px)} and {plain(max_diameter_px)}")
    if polarity not in ("dark", "bright"):
        raise ValueError(f"polarity must be 'dark' or 'bright', got {polarity!r}")
    side = 2 * math.ceil(max_diameter_px) + 1
    operation = cv2.MORPH_BLACKHAT if polarity == "dark" else cv2.MORPH_TOPHAT
    smooth = cv2.GaussianBlur(img, (0, 0), 1.0)
    signal = cv2.morphologyEx(smooth, operation, cv2.getStructuringElement(cv2.MORPH_RECT, (side, side)))
    if signal.max() <= signal.min():
        return np.empty((0, 2))
    level = threshold_otsu(signal)
    n, labels, stats, _ = cv2.connectedComponentsWithStats((signal > level).astype(np.uint8), connectivity=8)
    x, y, w, h, area = (stats[:, k] for k in (cv2.CC_STAT_LEFT, cv2.CC_STAT_TOP, cv2.CC_STAT_WIDTH,
                                                  cv2.CC_STAT_HEIGHT, cv2.CC_STAT_AREA))
    diameter = 2.0 * np.sqrt(area / np.pi)
    inside = (x > 0) & (y > 0) & (x + w < img.shape[1]) & (y + h < img.shape[0])
    keep = inside & (diameter >= min_diameter_px) & (diameter <= max_diameter_px)
    keep[0] = False  # label 0 is the background
    weight = np.clip(signal - level, 0.0, None).astype(float).ravel()
    lab = labels.ravel()
    grid = pixel_grid((img.shape[1], img.shape[0]))
    total = np.bincount(lab, weight, n)
    centres = np.column_stack([np.bincount(lab, weight * grid[:, 0], n), np.bincount(lab, weight * grid[:, 1], n)])
    return centres[keep] / total[keep, None]


def _lattice_vectors(pts, tree, centre, pitch_guess) -> tuple[np.ndarray, np.ndarray]:
    """The two lattice vectors near the centre, the first nearest +u, the second nearest +v."""
    central = tree.query(centre, k=min(len(pts), 25))[1]
    dist, nn = tree.query(pts[central], k=5)
    pitch = float(pitch_guess) if pitch_guess is not None else float(np.median(dist[:, 1]))
    vectors = (pts[nn[:, 1:]] - pts[central][:, None]).reshape(-1, 2)
    vectors = vectors[np.abs(dist[:, 1:].ravel() / pitch - 1.0) < 0.4]
    if len(vectors) < 8:
        raise ValueError(f"no grid structure: few neighbouring centroids lie about {pitch:.1f} px apart "
                         "(check pitch_px_guess)")
    # A square lattice's neighbour directions are theta + k 90 deg: average them as 4 * angle.
    coherence = np.mean(np.exp(4j * np.arctan2(vectors[:, 1], vectors[:, 0])))
    if abs(coherence) < 0.5:
        raise ValueError("no grid structure: neighbouring centroids are not along two perpendicular directions")
    theta = np.angle(coherence) / 4.0
    c1 = vectors @ [np.cos(theta), np.sin(theta)]
    c2 = vectors @ [-np.sin(theta), np.cos(theta)]
    first = np.abs(c1) >= np.abs(c2)
    if first.all() or not first.any():
        raise ValueError("no grid structure: the centroids lie along a single line")
    a1 = np.median(vectors[first] * np.sign(c1[first])[:, None], axis=0)
    a2 = np.median(vectors[~first] * np.sign(c2[~first])[:, None], axis=0)
    return a1, a2


def _seed(pts, tree, centre, a1, a2) -> int:
    """The centroid nearest the centre that has its four lattice neighbours (a stray blob has not)."""
    tolerance = _MATCH_TOLERANCE * min(np.linalg.norm(a1), np.linalg.norm(a2))
    candidates = tree.query(centre, k=min(len(pts), 25))[1]
    for k in candidates:
        dist, _ = tree.query(pts[k] + np.array([a1, -a1, a2, -a2]))
        if np.all(dist <= tolerance):
            return int(k)
    return int(candidates[0])


def _predict(q, parent, index_of, pts, a1, a2) -> tuple[np.ndarray, float]:
    """Predicted position of grid node ``q`` and the local pitch, from matched nodes around it.

    A local affine map of the matched nodes within two steps, when they span
    the plane; otherwise a step of the central lattice vectors from
    ``parent``, the matched neighbour that proposed ``q``.
    """
    near = [(q[0] + di, q[1] + dj) for di in range(-2, 3) for dj in range(-2, 3) if (q[0] + di, q[1] + dj) in index_of]
    if len(near) >= 3:
        design = np.column_stack([np.array(near, dtype=float), np.ones(len(near))])
        if np.linalg.matrix_rank(design) == 3:
            affine = np.linalg.lstsq(design, pts[[index_of[k] for k in near]], rcond=None)[0]
            return np.array([q[0], q[1], 1.0]) @ affine, float(min(np.linalg.norm(affine[0]), np.linalg.norm(affine[1])))
    step = (q[0] - parent[0]) * a1 + (q[1] - parent[1]) * a2
    return pts[index_of[parent]] + step, float(min(np.linalg.norm(a1), np.linalg.norm(a2)))


def match_grid(centroids, pitch_px_guess: float | None = None, centre_px=None) -> tuple[np.ndarray, np.ndarray]:
    """Integer grid coordinates of bead centroids on a (distorted) square lattice.

    Estimates the two lattice vectors from the nearest neighbours of the
    centroids near ``centre_px``, starts from the centroid nearest it that has
    its four neighbours where the lattice puts them, then grows
    outward ring by ring: each unmatched neighbour of a matched node is
    predicted by a local affine fit of the matched nodes around it, and takes
    the nearest unmatched centroid within 0.35 local pitches.  Following the
    local lattice this way tracks strong distortion toward the edges;
    spurious blobs away from the nodes stay unmatched.

    Parameters
    ----------
    centroids : (N, 2) array_like
        Bead centres ``(u, v)``, pixels (`detect_beads`).
    pitch_px_guess : float, optional
        Rough bead spacing near the centre, pixels; the median nearest-neighbour
        distance by default.
    centre_px : (float, float), optional
        Where to start (the image centre); the centre of the centroids'
        bounding box by default.

    Returns
    -------
    observed_uv : (M, 2) ndarray
        The matched centroids.
    grid_indices : (M, 2) int ndarray
        Their grid coordinates ``(i, j)``: ``i`` grows along the lattice axis
        nearest +u, ``j`` along the one nearest +v, ``(0, 0)`` at the start.

    Raises
    ------
    ValueError
        Fewer than 9 centroids, non-finite ones, or no regular grid: the
        neighbours are not at right angles and a common pitch, or fewer than
        half of the centroids fit one lattice.
    """
    pts = uv_points(centroids, "centroids")
    if not np.all(np.isfinite(pts)):
        raise ValueError("centroids must be finite")
    if len(pts) < _MIN_GRID_POINTS:
        raise ValueError(f"need at least {_MIN_GRID_POINTS} bead centroids to find a grid, got {len(pts)}: "
                         "check the image and the detection settings")
    if pitch_px_guess is not None and not (np.isfinite(pitch_px_guess) and pitch_px_guess > 0):
        raise ValueError(f"pitch_px_guess must be a positive number of pixels, got {plain(pitch_px_guess)}")
    centre = (pts.min(axis=0) + pts.max(axis=0)) / 2.0 if centre_px is None else np.array(finite_pair(centre_px, "centre_px"))
    tree = cKDTree(pts)
    a1, a2 = _lattice_vectors(pts, tree, centre, pitch_px_guess)
    seed = _seed(pts, tree, centre, a1, a2)
    index_of, used = {(0, 0): seed}, {seed}
    frontier = [(1, n, (0, 0)) for n in ((1, 0), (-1, 0), (0, 1), (0, -1))]  # (ring, node, proposed by)
    while frontier:
        _, q, parent = heapq.heappop(frontier)
        if q in index_of:
            continue
        predicted, pitch = _predict(q, parent, index_of, pts, a1, a2)
        dist, k = tree.query(predicted)
        if dist > _MATCH_TOLERANCE * pitch or k in used:
            continue
        index_of[q] = int(k)
        used.add(int(k))
        for n in ((q[0] + 1, q[1]), (q[0] - 1, q[1]), (q[0], q[1] + 1), (q[0], q[1] - 1)):
            if n not in index_of:
                heapq.heappush(frontier, (n[0] ** 2 + n[1] ** 2, n, q))
    if len(index_of) < max(_MIN_GRID_POINTS, len(pts) / 2):
        raise ValueError(f"no grid structure: only {len(index_of)} of {len(pts)} centroids lie on one regular "
                         "lattice (check pitch_px_guess and the detection settings)")
    indices = np.array(list(index_of.keys()), dtype=int)
    return pts[list(index_of.values())], indices


@dataclass(frozen=True, eq=False)
class CalibrationReport:
    """What `calibrate_from_grid_image` found.

    Attributes
    ----------
    n_detected, n_matched : int
        Blobs detected, and those matched to the grid.
    pitch_px : float
        Pitch of the ideal grid, pixels.
    ideal_from_grid : (3, 3) ndarray
        The similarity taking grid coordinates ``(i, j, 1)`` to ideal pixels.
    observed_uv : (n_matched, 2) ndarray
        The matched bead centres.
    grid_indices : (n_matched, 2) int ndarray
        Their grid coordinates.
    fit : FitReport
        Residuals of the polynomial fit (beads used and rejected, RMS, max).
    """

    n_detected: int
    n_matched: int
    pitch_px: float
    ideal_from_grid: np.ndarray
    observed_uv: np.ndarray
    grid_indices: np.ndarray
    fit: FitReport


def calibrate_from_grid_image(image, pitch_px: float | None = None, *, min_diameter_px: float = 3.0,
                              max_diameter_px: float = 20.0, polarity: str = "dark", degree: int = 5,
                              n_central: int = 25) -> tuple[PolynomialDistortion, CalibrationReport]:
    """Distortion correction from one image of a bead plate or line grid.

    `detect_beads`, `match_grid` from the image centre, then the ideal grid:
    the similarity of the integer lattice fitted to the ``n_central`` matched
    beads nearest the image centre (where distortion is smallest), of scale
    ``pitch_px`` if given; then `fit_distortion` of the observed beads to
    their ideal positions.

    For a grid of dark lines use ``polarity="bright"`` and diameters bracketing
    the cells (a square cell of side ``a`` has a diameter of ``1.13 a``): the
    centroids of the cells form the lattice.

    Parameters
    ----------
    image : (h, w) array_like
        The observed calibration image, finite.
    pitch_px : float, optional
        Bead spacing in the ideal image, pixels (the plate's pitch in mm times
        the magnification over the detector's pixel spacing); fitted to the
        central beads by default.
    min_diameter_px, max_diameter_px, polarity
        Passed to `detect_beads`.
    degree : int
        Polynomial degree, 3 to 5 (see `fit_distortion`).
    n_central : int
        Beads that define the ideal grid (at least 4).

    Returns
    -------
    PolynomialDistortion, CalibrationReport

    Raises
    ------
    ValueError
        A NaN image, too few beads for the degree, or no grid structure.
    """
    img = _image(image)
    if pitch_px is not None and not (np.isfinite(pitch_px) and pitch_px > 0):
        raise ValueError(f"pitch_px must be a positive number of pixels, got {plain(pitch_px)}")
    if int(n_central) != n_central or n_central < 4:
        raise ValueError(f"n_central must be a whole number >= 4, got {plain(n_central)}")
    needed = min_correspondences(degree)
    centroids = detect_beads(img, min_diameter_px, max_diameter_px, polarity)
    if len(centroids) < needed:
        raise ValueError(f"found only {len(centroids)} beads, a degree-{degree} fit needs {needed}: check polarity "
                         "and min_diameter_px / max_diameter_px, or lower the degree")
    centre = ((img.shape[1] - 1) / 2.0, (img.shape[0] - 1) / 2.0)
    observed, indices = match_grid(centroids, pitch_px, centre)
    central = np.argsort(np.linalg.norm(observed - centre, axis=1))[: int(n_central)]
    ideal_from_grid = fit_similarity(indices[central].astype(float), observed[central],
                                  None if pitch_px is None else float(pitch_px))
    model, fit = fit_distortion(observed, transform_uv(ideal_from_grid, indices.astype(float)), degree)
    report = CalibrationReport(len(centroids), len(observed), float(np.hypot(*ideal_from_grid[:2, 0])),
                               ideal_from_grid, observed, indices, fit)
    return model, report
