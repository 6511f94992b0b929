"""Synthetic bone phantoms: a right humerus and a right scapula, in mm.

Both bones are implicit surfaces -- signed distance functions (SDFs) of
capsules, ellipsoids, spheres and thick polygons joined by smooth unions --
sampled on a regular grid, meshed by marching cubes (scikit-image) and
decimated by quadric edge collapse to the requested face count.  Generation is
fully deterministic (no randomness) and takes about 7 s per bone at the
default 0.75 mm grid (well under a second at 2 mm).

Frame
-----
Both meshes share one anatomical frame (right-handed, mm), that of a **right
humerus** in the anatomical position:

* +Z superior, along the humeral shaft (the head is at the top);
* +X lateral (the greater tubercle and the lateral epicondyle are at +X, the
  humeral head and the medial epicondyle at -X);
* +Y anterior (the bicipital groove and the capitulum face +Y).

The origin is the volume centroid of the default humerus
(``humerus_phantom()``); other resolutions of the humerus are within about
0.1 mm of it.  Rotations about the origin (``p' = R p + T``) therefore spin the
humerus about its own centroid.

Default meshes (30000 faces each, genus 0)::

    humerus   x [-38.1, 31.4]  y [-27.0, 22.3]  z [-167.8, 132.2] mm   202 cm^3
    scapula   x [-120.3, 9.2]  y [-55.7, 20.0]  z [-3.0, 162.3] mm     72 cm^3

`scapula_phantom` returns the scapula in the *same* frame, articulated with the
humerus as generated: the glenoid fossa faces the humeral head from the medial
side (-X) with a 3 mm joint space, the acromion lies above the head and the
coracoid in front of it, so that humerus-over-scapula overlap scenes need no
extra transform.  Mirror X (and flip the faces) for left bones.

The committed files ``data/humerus_phantom.stl`` and
``data/scapula_phantom.stl`` are written by ``data/make_phantoms.py`` with
the defaults; `load_phantom` reads them (and falls back to generating).
"""

from __future__ import annotations

import importlib.resources
import os
from pathlib import Path

import numpy as np
import trimesh

from .checks import plain, unit_vector
from .mesh import load_mesh, validate_mesh

__all__ = [
    "DATA_DIR",
    "HUMERUS_FACES",
    "SCAPULA_FACES",
    "SPACING_MM",
    "humerus_phantom",
    "scapula_phantom",
    "load_phantom",
    "phantom_path",
    "phantom_from_scapula",
]

#: Folder of the committed phantom STL files (in a source checkout).
#: The bundled data (package data: the phantoms, the reference study's tables); ``data/`` in the repository.
DATA_DIR = Path(os.fspath(importlib.resources.files("drrreg") / "data"))

#: Default face counts.
HUMERUS_FACES = 30000
SCAPULA_FACES = 30000

#: Default grid spacing of the implicit surfaces, mm.
SPACING_MM = 0.75

# Design frame -> phantom frame: the design coordinates (z = 0 near the distal
# end) minus the volume centroid of the default humerus.  data/make_phantoms.py
# checks that this constant still matches the generated humerus.
_HUMERUS_CENTROID_DESIGN = np.array([-1.7332, 0.3351, 171.8418])

# --------------------------------------------------------------------------
# signed distance primitives (points p: array (..., 3); negative inside)
# --------------------------------------------------------------------------


def _sphere(p, center, radius):
    return np.linalg.norm(p - np.asarray(center, float), axis=-1) - radius


def _capsule(p, a, b, ra, rb=None):
    """Segment a-b swept by a sphere whose radius goes linearly from ra to rb."""
    a = np.asarray(a, float)
    b = np.asarray(b, float)
    rb = ra if rb is None else rb
    ab = b - a
    t = np.clip(((p - a) @ ab) / (ab @ ab), 0.0, 1.0)
    closest = a + t[..., None] * ab
    return np.linalg.norm(p - closest, axis=-1) - (ra + t * (rb - ra))


def _chain(p, points, radii, k=0.0):
    """Tapered capsules through consecutive points (a tube with varying radius)."""
    d = _capsule(p, points[0], points[1], radii[0], radii[1])
    for i in range(1, len(points) - 1):
        d2 = _capsule(p, points[i], points[i + 1], radii[i], radii[i + 1])
        d = _smin(d, d2, k) if k > 0 else np.minimum(d, d2)
    return d


def _ellipsoid(p, center, radii, axes=None):
    """Approximate SDF of an ellipsoid; `axes` rows are its unit axes (default x, y, z)."""
    q = p - np.asarray(center, float)
    if axes is not None:
        q = q @ np.asarray(axes, float).T
    r = np.asarray(radii, float)
    k0 = np.linalg.norm(q / r, axis=-1)
    k1 = np.linalg.norm(q / (r * r), axis=-1)
    return k0 * (k0 - 1.0) / np.maximum(k1, 1e-12)


def _polygon2d(x, y, verts):
    """Signed distance to a convex polygon in 2D (vertices in either order)."""
    verts = np.asarray(verts, float)
    n = len(verts)
    x0, y0 = verts[:, 0], verts[:, 1]
    if np.sum(x0 * np.roll(y0, -1) - np.roll(x0, -1) * y0) < 0:  # clockwise: reverse
        verts = verts[::-1]
    d_edge = np.full(np.shape(x), np.inf)
    inside = np.full(np.shape(x), -np.inf)
    for i in range(n):
        a, b = verts[i], verts[(i + 1) % n]
        e = b - a
        px, py = x - a[0], y - a[1]
        t = np.clip((px * e[0] + py * e[1]) / (e @ e), 0.0, 1.0)
        d_edge = np.minimum(d_edge, np.hypot(px - t * e[0], py - t * e[1]))
        # outward normal of a CCW edge is (e_y, -e_x)
        inside = np.maximum(inside, (px * e[1] - py * e[0]) / np.linalg.norm(e))
    return np.where(inside > 0, d_edge, -d_edge)


def _slab(d2, w, half_thickness, rounding=0.0):
    """Extrude a 2D distance d2 into a slab |w| <= half_thickness with rounded edges."""
    qx = d2 + rounding
    qy = np.abs(w) - half_thickness + rounding
    outside = np.hypot(np.maximum(qx, 0.0), np.maximum(qy, 0.0))
    return np.minimum(np.maximum(qx, qy), 0.0) + outside - rounding


def _smin(a, b, k):
    """Polynomial smooth union of two SDFs with blend radius k (mm)."""
    h = np.clip(0.5 + 0.5 * (b - a) / k, 0.0, 1.0)
    return b + (a - b) * h - k * h * (1.0 - h)


def _smax(a, b, k):
    """Smooth intersection."""
    return -_smin(-a, -b, k)


def _ssub(a, b, k):
    """Smooth subtraction: a minus b."""
    return _smax(a, -b, k)


# --------------------------------------------------------------------------
# humerus (design coordinates: right humerus, X lateral, Y anterior, Z up,
# z = 0 just below the trochlea)
# --------------------------------------------------------------------------

_NECK_SHAFT_DEG = 135.0
_RETROVERSION_DEG = 25.0
_HEAD_RADIUS = 23.0
_HEAD_CENTER = np.array([-7.0, -3.5, 281.0])
_JOINT_GAP = 3.0


def _head_axis() -> np.ndarray:
    """Unit axis of the humeral head: medial, posterior (retroversion) and superior."""
    incl = np.radians(_NECK_SHAFT_DEG - 90.0)  # elevation above the horizontal plane
    rv = np.radians(_RETROVERSION_DEG)
    horizontal = np.array([-np.cos(rv), -np.sin(rv), 0.0])
    return np.cos(incl) * horizontal + np.array([0.0, 0.0, np.sin(incl)])


# Shaft cross-sections: z, centre x, centre y, half-width x, half-depth y, mm.
_SHAFT = np.array(
    [
        [36.0, -3.0, 0.5, 18.0, 8.5],
        [55.0, -2.2, 0.6, 16.0, 9.2],
        [75.0, -0.8, 1.0, 13.0, 9.8],
        [105.0, 0.4, 1.6, 11.6, 10.4],
        [145.0, 1.3, 1.8, 11.0, 10.8],
        [185.0, 1.6, 1.4, 11.2, 11.2],
        [225.0, 1.1, 0.6, 12.0, 12.0],
        [245.0, 0.4, 0.2, 12.8, 12.4],
        [262.0, 0.0, 0.0, 12.5, 12.0],
    ]
)


def _shaft(p):
    z = p[..., 2]
    zs = _SHAFT[:, 0]
    cx = np.interp(z, zs, _SHAFT[:, 1])
    cy = np.interp(z, zs, _SHAFT[:, 2])
    rx = np.interp(z, zs, _SHAFT[:, 3])
    ry = np.interp(z, zs, _SHAFT[:, 4])
    qx, qy = p[..., 0] - cx, p[..., 1] - cy
    k0 = np.hypot(qx / rx, qy / ry)
    k1 = np.hypot(qx / rx**2, qy / ry**2)
    d = k0 * (k0 - 1.0) / np.maximum(k1, 1e-12)
    return np.maximum(d, np.maximum(zs[0] - z, z - zs[-1]))


def _humerus_sdf(p):
    d = _shaft(p)

    # distal end: a flattened block between the epicondyles
    d = _smin(d, _ellipsoid(p, [-3.0, 0.5, 38.0], [24.0, 9.5, 22.0]), 8.0)
    # medial epicondyle (large, posteromedial) and its supracondylar ridge
    d = _smin(d, _ellipsoid(p, [-31.0, -3.0, 30.0], [8.5, 7.0, 9.5]), 4.0)
    d = _smin(d, _capsule(p, [-30.0, -2.5, 32.0], [-10.0, 0.0, 82.0], 6.5, 2.5), 6.0)
    # lateral epicondyle (smaller) and the longer lateral supracondylar ridge
    d = _smin(d, _ellipsoid(p, [23.5, -1.0, 29.0], [5.5, 6.5, 7.5]), 4.0)
    d = _smin(d, _capsule(p, [22.0, -1.0, 31.0], [9.0, 0.5, 108.0], 5.0, 2.0), 6.0)
    # trochlea: a spool along X, anterior of the shaft axis, with a deeper medial lip
    trochlea = _chain(p, [[-18.0, 4.0, 16.0], [-8.5, 4.0, 17.0], [0.5, 4.5, 16.5]], [12.0, 9.0, 10.5])
    d = _smin(d, trochlea, 2.5)
    # capitulum: an anterior-inferior hemisphere on the lateral side
    d = _smin(d, _sphere(p, [12.5, 7.0, 17.5], 10.0), 3.0)
    # olecranon fossa (posterior) and coronoid / radial fossae (anterior)
    d = _ssub(d, _ellipsoid(p, [-5.5, -14.5, 37.0], [10.0, 9.0, 11.0]), 3.0)
    d = _ssub(d, _ellipsoid(p, [-7.0, 13.5, 35.0], [6.5, 6.0, 6.5]), 2.5)
    d = _ssub(d, _ellipsoid(p, [11.0, 12.5, 33.0], [5.0, 4.5, 5.0]), 2.5)

    # deltoid tuberosity: an anterolateral ridge at mid-shaft
    d = _smin(d, _ellipsoid(p, [10.0, 5.0, 168.0], [4.0, 5.5, 24.0]), 6.0)

    # proximal metaphysis (surgical neck) and tubercles
    d = _smin(d, _ellipsoid(p, [-1.5, 0.0, 273.0], [21.0, 19.0, 24.0]), 8.0)
    # greater tubercle (lateral) with its crest running down the lateral lip of the groove
    d = _smin(d, _ellipsoid(p, [16.5, 2.0, 283.0], [8.5, 12.5, 14.0]), 5.0)
    d = _smin(d, _capsule(p, [14.0, 11.0, 276.0], [8.0, 9.0, 205.0], 4.0, 0.5), 6.0)
    # lesser tubercle (anterior) with its crest
    d = _smin(d, _ellipsoid(p, [-3.5, 15.5, 276.0], [7.0, 6.0, 9.0]), 4.0)
    d = _smin(d, _capsule(p, [-3.0, 13.5, 268.0], [-1.0, 9.0, 212.0], 3.5, 0.5), 6.0)
    # bicipital (intertubercular) groove between the tubercles
    d = _ssub(d, _capsule(p, [5.5, 22.0, 300.0], [4.0, 13.0, 215.0], 5.0, 1.5), 3.0)

    # humeral head: a spherical cap cut at the anatomical neck, facing
    # medially, superiorly (neck-shaft angle) and posteriorly (retroversion)
    axis = _head_axis()
    d = _smin(d, _sphere(p, _HEAD_CENTER - 7.0 * axis, _HEAD_RADIUS - 1.0), 6.0)  # neck
    cap = _sphere(p, _HEAD_CENTER, _HEAD_RADIUS)
    neck_plane = -((p - _HEAD_CENTER) @ axis) - 1.0  # > 0 below the anatomical neck
    head = _smax(cap, neck_plane, 4.0)
    d = _smin(d, head, 6.0)
    return d


# bounds of the humerus in design coordinates (with margin)
_HUMERUS_BOX = (np.array([-44.0, -32.0, -2.0]), np.array([34.0, 28.0, 310.0]))


# --------------------------------------------------------------------------
# scapula: designed in its own frame (s medial along the scapular plane,
# t superior, w anterior = normal of the plane), origin at the glenoid centre
# --------------------------------------------------------------------------

_GLENOID_ELEVATION_DEG = 10.0


def _scapula_frame():
    """(origin, rotation) with rows s, t, w in design coordinates of the humerus."""
    rv = np.radians(_RETROVERSION_DEG)
    medial = np.array([-np.cos(rv), -np.sin(rv), 0.0])  # along the scapular plane
    el = np.radians(_GLENOID_ELEVATION_DEG)
    to_glenoid = np.cos(el) * medial + np.array([0.0, 0.0, np.sin(el)])
    origin = _HEAD_CENTER + (_HEAD_RADIUS + _JOINT_GAP) * to_glenoid
    s = medial
    t = np.array([0.0, 0.0, 1.0])
    w = np.cross(s, t)  # anterior (costal side)
    return origin, np.array([s, t, w])


def _scapula_sdf(q):
    """SDF in scapula coordinates (s, t, w), mm."""
    origin, rows = _scapula_frame()
    s, t, w = q[..., 0], q[..., 1], q[..., 2]
    # the blade follows the rib cage: its medial part bends anteriorly
    bend = 0.0009 * np.maximum(s - 20.0, 0.0) ** 2
    qb = np.stack([s, t, w - bend], axis=-1)

    # blade: a thin quadrilateral plate (3.6 mm) with thick rounded borders
    coracoid_base = [30.0, 22.0]
    superior_angle = [95.0, 45.0]
    inferior_angle = [78.0, -112.0]
    lateral_angle = [17.0, -12.0]
    blade2d = [lateral_angle, inferior_angle, superior_angle, coracoid_base]  # CCW in (s, t)
    d = _slab(_polygon2d(s, t, blade2d), qb[..., 2], 1.8, 0.5)
    w0 = lambda st: [st[0], st[1], 0.0009 * max(st[0] - 20.0, 0.0) ** 2]  # noqa: E731
    lateral_border = _capsule(q, w0([14.0, -6.0]), w0(inferior_angle), 5.2, 4.0)
    medial_border = _capsule(q, w0(superior_angle), w0(inferior_angle), 3.0, 3.8)
    superior_border = _capsule(q, w0(coracoid_base), w0(superior_angle), 2.6, 2.8)
    d = _smin(d, lateral_border, 4.0)
    d = _smin(d, medial_border, 3.0)
    d = _smin(d, superior_border, 3.0)

    # spine: a triangular crest on the posterior (-w) surface, thick free border
    root_medial = np.array(w0([91.0, 8.0])) - [0.0, 0.0, 2.0]
    root_lateral = np.array([26.0, 12.0, -2.0])
    crest_lateral = np.array([13.0, 33.0, -24.0])
    crest_medial = np.array(w0([91.0, 11.0])) - [0.0, 0.0, 4.0]
    d = _smin(d, _plate(q, [root_medial, root_lateral, crest_lateral, crest_medial], 1.8), 2.0)
    d = _smin(d, _capsule(q, crest_medial, crest_lateral, 3.0, 4.5), 3.0)

    # acromion: a flat process over the humeral head, continuing the spine
    acromion = _polygon2d(
        s,
        w,
        [[14.0, -29.0], [12.0, -18.0], [-8.0, 10.0], [-27.0, 14.0], [-39.0, -6.0], [-14.0, -31.0]],
    )
    d = _smin(d, _slab(acromion, t - 35.0 - 0.12 * s, 3.5, 3.0), 4.0)  # tip slopes down laterally

    # glenoid neck and fossa: a pear (wider below), hollowed by the head's sphere
    d = _smin(d, _ellipsoid(q, [15.0, -1.0, 0.0], [12.0, 15.0, 9.0]), 5.0)
    rim = _smin(
        _ellipsoid(q, [5.0, -6.0, 0.0], [7.5, 13.5, 13.0]),
        _ellipsoid(q, [5.0, 7.0, 0.0], [7.5, 11.5, 9.5]),
        9.0,
    )
    d = _smin(d, rim, 3.0)
    head_center = (_HEAD_CENTER - origin) @ rows.T
    d = _ssub(d, _sphere(q, head_center, _HEAD_RADIUS + _JOINT_GAP), 1.0)

    # coracoid process: up from the superior neck, then hooked forward and laterally
    coracoid = _chain(
        q,
        [[24.0, 18.0, 3.0], [19.0, 33.0, 9.0], [8.0, 32.0, 22.0], [-6.0, 25.0, 31.0]],
        [6.0, 6.0, 5.0, 4.0],
        k=3.0,
    )
    d = _smin(d, coracoid, 4.0)
    return d


def _plate(p, verts, half_thickness):
    """Thick planar convex polygon through 3D vertices (projected onto the plane of the first three)."""
    v = np.asarray(verts, float)
    e1 = unit_vector(v[1] - v[0], "edge")
    n = unit_vector(np.cross(v[1] - v[0], v[2] - v[0]), "normal")
    e2 = np.cross(n, e1)
    q = p - v[0]
    x, y, z = q @ e1, q @ e2, q @ n
    poly = np.column_stack([(v - v[0]) @ e1, (v - v[0]) @ e2])
    return _slab(_polygon2d(x, y, poly), z, half_thickness, min(half_thickness, 1.0) * 0.9)


_SCAPULA_BOX = (np.array([-48.0, -124.0, -38.0]), np.array([106.0, 54.0, 42.0]))


# --------------------------------------------------------------------------
# meshing
# --------------------------------------------------------------------------


def _mesh_sdf(sdf, box, spacing: float) -> trimesh.Trimesh:
    """Marching cubes of the zero level of `sdf` on a grid over `box`, outward wound."""
    from skimage.measure import marching_cubes

    lo, hi = box
    axes = [np.arange(lo[i], hi[i] + 0.5 * spacing, spacing) for i in range(3)]
    shape = tuple(len(a) for a in axes)
    values = np.empty(shape, dtype=np.float64)
    yy, zz = np.meshgrid(axes[1], axes[2], indexing="ij")
    for i, x in enumerate(axes[0]):  # slab by slab keeps memory small
        pts = np.stack([np.full_like(yy, x), yy, zz], axis=-1)
        values[i] = sdf(pts)
    border = np.concatenate(
        [values[[0, -1]].ravel(), values[:, [0, -1]].ravel(), values[:, :, [0, -1]].ravel()]
    )
    if border.min() <= 0:
        raise RuntimeError("phantom surface reaches the grid border; enlarge the design box")
    verts, faces, _, _ = marching_cubes(values, level=0.0, spacing=(spacing,) * 3, allow_degenerate=False)
    mesh = trimesh.Trimesh(vertices=verts + lo, faces=faces, process=True)
    if mesh.volume < 0:
        mesh.invert()
    return mesh


def _check_face_count(face_count):
    if face_count is None:
        return None
    try:
        ok = int(face_count) == face_count and face_count >= 500
    except (TypeError, ValueError, OverflowError):
        ok = False
    if not ok:
        raise ValueError("face_count must be a whole number >= 500 (or None for no decimation), "
                         f"got {plain(face_count)}")
    return int(face_count)


def _finish(mesh: trimesh.Trimesh, face_count, name: str) -> trimesh.Trimesh:
    if face_count is not None:
        if face_count < len(mesh.faces):
            mesh = mesh.simplify_quadric_decimation(face_count=int(face_count))
    mesh = validate_mesh(mesh, name=name, repair=False)
    if not mesh.is_watertight or mesh.volume <= 0 or mesh.body_count != 1:
        raise RuntimeError(
            f"{name} came out broken (watertight={mesh.is_watertight}, volume={mesh.volume:.1f}, "
            f"bodies={mesh.body_count}); use a finer spacing_mm or a larger face_count"
        )
    return mesh


def _check_spacing(spacing_mm) -> float:
    spacing = float(spacing_mm)
    if not np.isfinite(spacing) or not 0.2 <= spacing <= 3.0:
        raise ValueError(f"spacing_mm must be between 0.2 and 3 mm, got {plain(spacing_mm)}")
    return spacing


def humerus_phantom(face_count: int | None = HUMERUS_FACES, spacing_mm: float = SPACING_MM) -> trimesh.Trimesh:
    """A synthetic right humerus, about 300 mm long, watertight, in mm.

    Anatomy: a slightly tapered, subtly bowed shaft (about 22 mm across at
    mid-shaft, elliptical and widening distally); a spherical-cap head of
    46 mm diameter on an anatomical neck, with a 135 degree neck-shaft angle
    and 25 degrees of retroversion; greater (lateral) and lesser (anterior)
    tubercles with the bicipital groove between them; a deltoid tuberosity on
    the anterolateral mid-shaft; distally the trochlea, the capitulum, a
    large medial and a smaller lateral epicondyle, and the olecranon and
    coronoid fossae.  No plane or axis of symmetry, so every one of the 6 DOF
    changes its projections.

    Frame: +Z superior along the shaft (head up), +X lateral, +Y anterior,
    origin at the volume centroid (see the module docstring).

    Parameters
    ----------
    face_count : int or None
        Target number of faces after quadric decimation (None: keep the
        marching-cubes mesh, about 150k faces at the default spacing).
    spacing_mm : float
        Grid spacing of the implicit surface, mm (0.75 by default; 2 gives a
        quick coarse phantom).

    Returns
    -------
    mesh : trimesh.Trimesh
        Closed, outward wound, one body.
    """
    face_count = _check_face_count(face_count)
    mesh = _mesh_sdf(_humerus_sdf, _HUMERUS_BOX, _check_spacing(spacing_mm))
    mesh = _finish(mesh, face_count, "humerus phantom")
    mesh.apply_translation(-_HUMERUS_CENTROID_DESIGN)
    return mesh


def scapula_phantom(face_count: int | None = SCAPULA_FACES, spacing_mm: float = SPACING_MM) -> trimesh.Trimesh:
    """A synthetic right scapula, articulated with `humerus_phantom`, in mm.

    Anatomy: a thin triangular blade (3.6 mm in the body, with rounded
    borders 5-10 mm thick; the lateral border is the thickest) bent
    slightly forward along the rib cage; the spine on its posterior surface
    rising obliquely to the acromion, which roofs the humeral head about
    9 mm above it; the coracoid process hooking forward in front of the
    head; and a pear-shaped glenoid fossa whose concavity is the humeral
    head's sphere enlarged by a 3 mm joint space.  About 165 mm from the
    superior to the inferior angle and 130 mm across (acromion to medial
    border).

    Frame: the humerus's (see the module docstring): the glenoid lies
    medial (-X) of the humeral head, facing it; the scapular plane is turned
    25 degrees from the frontal plane, like the head's retroversion.

    Parameters
    ----------
    face_count : int or None
        Target number of faces after quadric decimation (None: no decimation).
    spacing_mm : float
        Grid spacing of the implicit surface, mm.

    Returns
    -------
    mesh : trimesh.Trimesh
        Closed, outward wound, one body.
    """
    face_count = _check_face_count(face_count)
    mesh = _mesh_sdf(_scapula_sdf, _SCAPULA_BOX, _check_spacing(spacing_mm))
    origin, rows = _scapula_frame()
    # scapula coordinates -> design coordinates -> phantom frame: `phantom_from_scapula`, applied to row vectors
    mesh.vertices = np.asarray(mesh.vertices) @ rows + (origin - _HUMERUS_CENTROID_DESIGN)
    return _finish(mesh, face_count, "scapula phantom")


def phantom_from_scapula() -> np.ndarray:
    """4x4 rigid map from the scapula's own coordinates (s, t, w) to the phantom frame, mm.

    The scapular plane is spanned by s (medial, along the blade) and t
    (superior); w is its normal, anterior (the costal side).  The origin lies
    on the glenoid's centre line, one joint space from the humeral head.

    Examples
    --------
    >>> T = phantom_from_scapula()
    >>> bool(np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3))), round(float(np.linalg.det(T[:3, :3])), 6)
    (True, 1.0)
    >>> bool(T[:3, 0][0] < -0.9)  # s points medially (-X)
    True
    """
    origin, rows = _scapula_frame()  # rows are orthonormal, det +1
    T = np.eye(4)
    T[:3, :3] = rows.T
    T[:3, 3] = origin - _HUMERUS_CENTROID_DESIGN
    return T


def phantom_path(name: str) -> Path:
    """Path of a committed phantom STL file, ``DATA_DIR / f"{name}_phantom.stl"``."""
    if name not in ("humerus", "scapula"):
        raise ValueError(f"unknown phantom {name!r}: use 'humerus' or 'scapula'")
    return DATA_DIR / f"{name}_phantom.stl"


def load_phantom(name: str) -> trimesh.Trimesh:
    """The committed phantom mesh ``"humerus"`` or ``"scapula"`` (generated if the file is missing).

    The files are the defaults of `humerus_phantom` and `scapula_phantom`
    stored as binary STL (float32 vertices).
    """
    path = phantom_path(name)
    if path.is_file():
        return load_mesh(path)
    return humerus_phantom() if name == "humerus" else scapula_phantom()
