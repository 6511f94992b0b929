"""Synthetic CT volumes of the phantoms: bone in soft tissue, with the clutter of real radiographs.

`phantom_ct` voxelises the bundled phantoms (`drrreg.phantoms`) into linear
attenuation, 1/mm (about 60 keV effective energy), in the phantoms' shared
frame:

* the *target* bone (humerus or scapula): a dense cortical shell from the
  surface inward, thicker along the middle of the bone than at its ends, over
  a weaker marrow with a low-amplitude trabecular texture;
* the *other* phantom, built the same way where the phantoms place it
  (articulated: the glenoid over the humeral head);
* a few rib-like tubes (cortical wall, marrow core), one above the other,
  crossing the target bone in the antero-posterior view;
* a soft-tissue envelope around all of them (muscle under a layer of fat), a
  smooth blob with a seeded uneven thickness, in air.

Every voxel averages its materials over its extent (partial volume: the
bones' occupancy is exact to the mesh, by scan conversion of its triangles).
`PhantomCT.labels` says which structure each voxel belongs to, and
`target_model` makes what a user would have of the target bone: the bone
segmented from the CT, resampled to another grid, and a mesh of it by
marching cubes.

Examples
--------
>>> ct = phantom_ct("humerus", spacing_mm=1.5, seed=1)
>>> ct.volume.attenuation_per_mm.dtype, ct.structures
(dtype('float32'), ('air', 'soft_tissue', 'rib', 'humerus', 'scapula'))
>>> bool(ct.volume.attenuation_per_mm[ct.mask("humerus")].mean() > MU_MUSCLE_PER_MM)
True
>>> model, mesh = target_model(ct, spacing_mm=1.6)
>>> mesh.is_watertight
True
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
import trimesh
from scipy import ndimage, special
from skimage.measure import marching_cubes

from ..checks import plain
from ..errors import InputError
from ..phantoms import load_phantom
from ..pose import rotation_from_angles, transform_points
from ..volume import Volume

__all__ = [
    "MU_CANCELLOUS_PER_MM",
    "MU_CORTICAL_PER_MM",
    "MU_FAT_PER_MM",
    "MU_MARROW_PER_MM",
    "MU_MUSCLE_PER_MM",
    "STRUCTURES",
    "PhantomCT",
    "phantom_ct",
    "target_model",
]

#: Linear attenuations at about 60 keV, 1/mm (ICRU tissue compositions): cortical bone, cancellous bone
#: at the ends of a bone, the marrow of a long bone's shaft, muscle, fat.  Air is 0.
MU_CORTICAL_PER_MM = 0.060
MU_CANCELLOUS_PER_MM = 0.030
MU_MARROW_PER_MM = 0.025
MU_MUSCLE_PER_MM = 0.0215
MU_FAT_PER_MM = 0.019

#: Structure of each label value (`PhantomCT.labels`).
STRUCTURES = ("air", "soft_tissue", "rib", "humerus", "scapula")

_BONES = ("humerus", "scapula")
# Cortical thickness at the ends and along the middle of the bone's long axis, mm, and whether its
# middle holds a marrow canal (a long bone) or cancellous bone throughout (a flat bone).
_CORTEX_MM = {"humerus": (1.0, 3.0), "scapula": (0.8, 1.5)}
_CANAL = {"humerus": True, "scapula": False}
# The chest wall's side, +/-Y: behind the arm, in front of the scapula.
_RIB_SIDE = {"humerus": -1.0, "scapula": 1.0}
_RIB_RADIUS_MM = 4.5
_RIB_WALL_MM = 1.2
_RIB_CURVATURE_RADIUS_MM = 90.0
_RIB_PITCH_MM = 32.0  # spacing of the ribs along the target's long axis
_TEXTURE_MM = 0.8  # correlation length of the trabecular texture
_TEXTURE_AMPLITUDE = 0.08  # of the marrow's attenuation, one standard deviation
_FAT_MM = 4.0
_ENVELOPE_SPACING_MM = 4.0  # grid of the envelope's distance field, before smooth upsampling
_ENVELOPE_ROUGHNESS_MM = 4.0  # standard deviation of the envelope's thickness
_ENVELOPE_WAVELENGTH_MM = 40.0
_ENVELOPE_CLOSING_MM = 40.0
_DEPTH_SIGMA_MM = 2.0  # blur that measures the depth below the surface (to about 2 sigma)
_SUPERSAMPLE = 2  # scan lines per voxel side across the rays, for the bones' partial volume
_NUDGES = (0.0, 1e-6, -3e-6)  # shifts of a set of rays, voxels, should one graze an edge


@dataclass(frozen=True, eq=False)
class PhantomCT:
    """A synthetic CT volume and the structure of each voxel.

    Attributes
    ----------
    volume : drrreg.volume.Volume
        Linear attenuation, 1/mm, in the phantoms' frame (the mesh frame of
        `drrreg.phantoms.load_phantom`).
    labels : (nk, nj, ni) uint8 ndarray
        Per voxel, the index in `structures` of the structure that fills at
        least half of it (where several do: the target bone, else the other
        bone, else a rib); ``0`` (air) where none does.
    structures : tuple of str
        `STRUCTURES`.
    target : str
        The target bone, ``"humerus"`` or ``"scapula"``.
    """

    volume: Volume
    labels: np.ndarray
    structures: tuple
    target: str

    def mask(self, structure: str) -> np.ndarray:
        """Boolean (nk, nj, ni) mask of one structure's voxels."""
        if structure not in self.structures:
            raise InputError(f"unknown structure {structure!r}: use one of {', '.join(self.structures)}")
        return self.labels == self.structures.index(structure)


# --- scan conversion of closed meshes ---------------------------------------------------------
def _cross2(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]


def _crossings(triangles: np.ndarray):
    """Where the rays ``x = i, y = j`` (integers, along +z) cross a closed mesh's triangles.

    ``triangles`` are (T, 3, 3) in grid units.  Returns the crossings' ``j``,
    ``i``, ``z`` and sign (+1 entering, -1 leaving).  A ray through a shared
    edge or vertex is counted once: edges belong to the triangle on their
    left by a tie rule that is antisymmetric in the edge's direction.
    """
    a, b, c = triangles[:, 0], triangles[:, 1], triangles[:, 2]
    area = _cross2(b[:, :2] - a[:, :2], c[:, :2] - a[:, :2])
    keep = area != 0  # edge-on triangles: their neighbours hold the crossings
    a, b, c, area = a[keep], b[keep], c[keep], area[keep]
    sign = np.where(area < 0, 1.0, -1.0)  # outward normal toward -z: the ray enters
    b, c = np.where((area < 0)[:, None], c, b), np.where((area < 0)[:, None], b, c)  # counter-clockwise
    area = np.abs(area)
    xy = np.stack([a[:, :2], b[:, :2], c[:, :2]], axis=1)
    lo, hi = np.ceil(xy.min(axis=1)).astype(np.int64), np.floor(xy.max(axis=1)).astype(np.int64)
    nx, ny = np.maximum(hi[:, 0] - lo[:, 0] + 1, 0), np.maximum(hi[:, 1] - lo[:, 1] + 1, 0)
    count = nx * ny
    t = np.repeat(np.arange(len(area)), count)
    r = np.arange(count.sum()) - np.repeat(np.cumsum(count) - count, count)
    p = np.column_stack([lo[t, 0] + r % nx[t], lo[t, 1] + r // nx[t]]).astype(float)
    weights, inside = [], np.ones(len(t), dtype=bool)  # the barycentric weights of a, b, c, times the area
    for start, end in ((b, c), (c, a), (a, b)):
        edge = end[t, :2] - start[t, :2]
        w = _cross2(edge, p - start[t, :2])
        owns_edge = (edge[:, 1] > 0) | ((edge[:, 1] == 0) & (edge[:, 0] < 0))
        inside &= (w > 0) | ((w == 0) & owns_edge)
        weights.append(w)
    w_a, w_b, w_c = (w[inside] for w in weights)
    t = t[inside]
    z = (w_a * a[t, 2] + w_b * b[t, 2] + w_c * c[t, 2]) / area[t]
    return p[inside, 1].astype(np.int64), p[inside, 0].astype(np.int64), z, sign[t]


def _occupancy(mesh: trimesh.Trimesh, origin_mm, spacing_mm, shape, supersample: int) -> np.ndarray:
    """Fraction of each voxel ``[k, j, i]`` inside a closed mesh, float32.

    Exact along the rays (+z, through the crossings' positions) and averaged
    over ``supersample^2`` rays per voxel across them.  ``spacing_mm`` is a
    number or one per axis (x, y, z).
    """
    nk, nj, ni = shape
    triangles = (mesh.triangles - np.asarray(origin_mm, dtype=float)) / spacing_mm
    steps = np.zeros((nk + 1) * nj * ni)  # occupancy's increments from voxel k - 1 to k, summed over the rays
    offsets = (np.arange(supersample) + 0.5) / supersample - 0.5
    for dy in offsets:
        for dx in offsets:
            for nudge in _NUDGES:
                j, i, z, sign = _crossings(triangles - (dx + nudge, dy + nudge, 0.0))
                cell = j * ni + i
                # A ray that grazes an edge or vertex can see one crossing too many or too few (rounding):
                # every ray must leave the mesh as often as it enters, or this set of rays is moved a little.
                if not np.any(np.bincount(cell, sign, nj * ni)):
                    break
            else:
                raise RuntimeError("scan conversion failed: is the mesh watertight?")
            # Inside above an entry: voxel k0 (extent k0 - 0.5 .. k0 + 0.5) holds the fraction `above`.
            k0 = np.floor(z + 0.5).astype(np.int64)
            above = k0 + 0.5 - z
            if len(k0) and (k0.min() < 0 or k0.max() >= nk or j.min() < 0 or j.max() >= nj or i.min() < 0 or i.max() >= ni):
                raise RuntimeError("the mesh reaches beyond the grid")  # a bug: grids are sized to their meshes
            steps += np.bincount(np.concatenate([k0 * nj * ni + cell, (k0 + 1) * nj * ni + cell]),
                                 np.concatenate([sign * above, sign * (1.0 - above)]), len(steps))
    steps /= supersample**2
    occupancy = np.cumsum(steps.reshape(nk + 1, nj, ni)[:nk], axis=0, dtype=np.float32)
    return np.clip(occupancy, 0.0, 1.0, out=occupancy)


# --- the structures ----------------------------------------------------------------------------------
@dataclass(frozen=True)
class _Grid:
    """Voxel centres ``origin_mm + spacing_mm * (i, j, k)``, arrays ``[k, j, i]``."""

    origin_mm: np.ndarray
    spacing_mm: float
    shape: tuple

    def sub(self, lo_mm, hi_mm) -> tuple[tuple[slice, ...], _Grid]:
        """The part of the grid covering ``lo_mm .. hi_mm`` (clipped), as slices and a grid."""
        lo = np.clip(np.floor((np.asarray(lo_mm) - self.origin_mm) / self.spacing_mm).astype(int), 0, None)
        hi = np.minimum(np.ceil((np.asarray(hi_mm) - self.origin_mm) / self.spacing_mm).astype(int) + 1,
                        self.shape[::-1])
        slices = tuple(slice(lo[a], hi[a]) for a in (2, 1, 0))
        return slices, _Grid(self.origin_mm + lo * self.spacing_mm, self.spacing_mm, tuple((hi - lo)[::-1]))

    def axes(self):
        """Voxel-centre coordinates, mm, broadcastable to the grid: x (1, 1, ni), y (1, nj, 1), z (nk, 1, 1)."""
        n = self.shape[::-1]
        x, y, z = (self.origin_mm[a] + self.spacing_mm * np.arange(n[a], dtype=np.float32) for a in range(3))
        return x[None, None, :], y[None, :, None], z[:, None, None]


def _long_axis(mesh: trimesh.Trimesh) -> tuple[np.ndarray, np.ndarray, float]:
    """Centroid, unit long axis (least inertia) and half-length along it of a mesh."""
    centre = mesh.center_mass
    axis = mesh.principal_inertia_vectors[np.argmin(mesh.principal_inertia_components)]
    reach = (mesh.vertices - centre) @ axis
    return centre, axis, float(np.abs(reach).max())


def _texture(shape, spacing_mm: float, rng) -> np.ndarray:
    """Smooth unit-variance noise of correlation length `_TEXTURE_MM`, float32."""
    noise = ndimage.gaussian_filter(rng.standard_normal(shape, dtype=np.float32), _TEXTURE_MM / spacing_mm, truncate=3.0)
    noise /= max(float(noise.std()), 1e-12)
    return noise


def _bone(mesh, name: str, grid: _Grid, rng) -> tuple[np.ndarray, np.ndarray]:
    """Occupancy and bone attenuation (cortex over marrow) of a phantom on its part of the grid.

    The attenuation is computed where the occupancy is not 0 (0 elsewhere).
    """
    occupancy = _occupancy(mesh, grid.origin_mm, grid.spacing_mm, grid.shape, _SUPERSAMPLE)
    texture = _texture(grid.shape, grid.spacing_mm, rng)
    bone = np.nonzero(occupancy)
    h = grid.spacing_mm
    # Depth below the surface, smooth: under a plane, occupancy blurred by a Gaussian of width sigma is
    # Phi(depth / sigma); curved and thin parts come out shallower (a little more cortex there).  The blur
    # runs on a grid of twice the spacing (voxels averaged 2 x 2 x 2), read back at the bone's voxels.
    even = np.pad(occupancy, [(0, n % 2) for n in grid.shape])
    pooled = even.reshape(even.shape[0] // 2, 2, even.shape[1] // 2, 2, even.shape[2] // 2, 2).mean(axis=(1, 3, 5))
    blurred = ndimage.gaussian_filter(pooled, _DEPTH_SIGMA_MM / (2.0 * h), truncate=3.0)
    coverage = ndimage.map_coordinates(blurred, [(index - 0.5) / 2.0 for index in bone], order=1, mode="nearest")
    with np.errstate(divide="ignore"):
        depth = _DEPTH_SIGMA_MM * special.ndtri(np.clip(coverage, 0.0, 1.0))
    centre, axis, half_length = _long_axis(mesh)
    position = grid.origin_mm + h * np.column_stack(bone[::-1])  # (x, y, z) of the bone's voxels
    middle = np.clip(1.0 - (((position - centre) @ axis) / half_length) ** 2, 0.0, 1.0) ** 2  # 1 mid-bone, 0 at the ends
    end_mm, middle_mm = _CORTEX_MM[name]
    cortex = np.clip((end_mm + (middle_mm - end_mm) * middle - depth) / h + 0.5, 0.0, 1.0)
    marrow = MU_CANCELLOUS_PER_MM + (MU_MARROW_PER_MM - MU_CANCELLOUS_PER_MM) * np.clip(2.0 * middle, 0.0, 1.0) * _CANAL[name]
    marrow *= 1.0 + _TEXTURE_AMPLITUDE * texture[bone]
    attenuation = np.zeros(grid.shape, dtype=np.float32)
    attenuation[bone] = cortex * MU_CORTICAL_PER_MM + (1.0 - cortex) * marrow
    return occupancy, attenuation


@dataclass(frozen=True)
class _Rib:
    """The centre line of a rib: an arc of a circle (centre, in-plane unit vectors), radius `_RIB_CURVATURE_RADIUS_MM`."""

    centre: np.ndarray
    inward: np.ndarray  # from the arc's middle toward the centre
    along: np.ndarray
    angles_rad: tuple  # extent of the arc from its middle, (negative, positive)

    def points(self, n: int = 200) -> np.ndarray:
        phi = np.linspace(*self.angles_rad, n)[:, None]
        return self.centre + _RIB_CURVATURE_RADIUS_MM * (-np.cos(phi) * self.inward + np.sin(phi) * self.along)

    def distance(self, x, y, z) -> np.ndarray:
        """Distance, mm, from points (broadcast arrays) to the arc."""
        c, w, a = (self.centre.tolist(), self.inward.tolist(), self.along.tolist())  # floats keep x's dtype
        q = [x - c[0], y - c[1], z - c[2]]
        phi = np.clip(np.arctan2(q[0] * a[0] + q[1] * a[1] + q[2] * a[2], -(q[0] * w[0] + q[1] * w[1] + q[2] * w[2])),
                      *self.angles_rad)
        cos, sin = _RIB_CURVATURE_RADIUS_MM * np.cos(phi), _RIB_CURVATURE_RADIUS_MM * np.sin(phi)
        squared = sum((q[n] + cos * w[n] - sin * a[n]) ** 2 for n in range(3))
        return np.sqrt(squared)


def _ribs(target_mesh, side: float, n_ribs: int, bounds_mm, rng) -> list[_Rib]:
    """Ribs crossing the target on its ``side`` (+/-1: +/-Y), one above the other (along +Z), sloping at random.

    Each rib runs 50 to 80 mm each way from where it crosses, but not beyond
    ``bounds_mm`` (the bones' box), so that it does not enlarge the volume.
    """
    centre, axis = target_mesh.center_mass, np.array([0.0, 0.0, 1.0])  # the phantoms' superior axis
    ribs = []
    for s in (np.arange(n_ribs) - (n_ribs - 1) / 2.0) * _RIB_PITCH_MM + rng.uniform(-6.0, 6.0, n_ribs):
        # Sloping like ribs: about x, so that they curve in the antero-posterior view, and about y.
        normal = rotation_from_angles([rng.uniform(25.0, 40.0), rng.uniform(8.0, 20.0), 0.0], "xyz") @ axis
        crossing = centre + s * axis
        # The arc's middle lies just beyond the bone's surface near this height, on the chest wall's side.
        toward = np.array([0.0, side, 0.0]) - normal * side * normal[1]
        toward /= np.linalg.norm(toward)
        near = np.abs((target_mesh.vertices - crossing) @ axis) < 15.0
        reach = float(((target_mesh.vertices[near] - crossing) @ toward).max()) if near.any() else 0.0
        middle = crossing + toward * (reach + _RIB_RADIUS_MM + rng.uniform(3.0, 8.0))
        along = np.cross(normal, toward)
        span = rng.uniform(50.0, 80.0, 2) / _RIB_CURVATURE_RADIUS_MM
        rib = _Rib(middle + _RIB_CURVATURE_RADIUS_MM * toward, toward, along, (-span[0], span[1]))
        phi = np.linspace(-span[0], span[1], 400)
        points = rib.points(400)
        outside = np.any((points < bounds_mm[0]) | (points > bounds_mm[1]), axis=1)
        first = np.max(phi[outside & (phi < 0)], initial=-span[0])
        last = np.min(phi[outside & (phi > 0)], initial=span[1])
        ribs.append(dataclasses.replace(rib, angles_rad=(float(first), float(last))))
    return ribs


def _rib_attenuation(rib: _Rib, grid: _Grid) -> tuple[np.ndarray, np.ndarray]:
    """Occupancy and attenuation (cortical wall, cancellous core) of a rib on a grid."""
    distance = rib.distance(*grid.axes())
    occupancy = np.clip(0.5 - (distance - _RIB_RADIUS_MM) / grid.spacing_mm, 0.0, 1.0).astype(np.float32)
    wall = np.clip(0.5 + (distance - _RIB_RADIUS_MM + _RIB_WALL_MM) / grid.spacing_mm, 0.0, 1.0)
    return occupancy, (wall * MU_CORTICAL_PER_MM + (1.0 - wall) * MU_CANCELLOUS_PER_MM).astype(np.float32)


def _envelope(bones, ribs, grid: _Grid, thickness_mm: float, rng) -> tuple[np.ndarray, np.ndarray]:
    """Attenuation (muscle under fat) of a smooth soft-tissue blob around the structures, and where it is.

    The skin lies at an uneven distance (``thickness_mm`` on average) from
    the bones and ribs: a distance field on a coarse grid whose first and last
    centres are the fine grid's, smoothed, then interpolated (trilinear) to
    the fine grid, where each voxel's tissue fraction follows from it.
    """
    n_fine = np.array(grid.shape[::-1])
    n_coarse = np.ceil((n_fine - 1) * grid.spacing_mm / _ENVELOPE_SPACING_MM).astype(int) + 1
    spacing = (n_fine - 1) * grid.spacing_mm / (n_coarse - 1)  # per axis (x, y, z)
    coarse = tuple(n_coarse[::-1])
    inside = np.zeros(coarse, dtype=bool)
    for mesh in bones:
        inside |= _occupancy(mesh, grid.origin_mm, spacing, coarse, 1) >= 0.5
    x, y, z = (grid.origin_mm[a] + spacing[a] * np.arange(n_coarse[a]) for a in range(3))
    for rib in ribs:
        inside |= rib.distance(x[None, None, :], y[None, :, None], z[:, None, None]) <= _RIB_RADIUS_MM
    # A morphological closing (by distances): the skin `thickness_mm` from the structures, gaps between them
    # narrower than about twice `_ENVELOPE_CLOSING_MM` filled; on a padded grid, so that the closing's
    # erosion also works inward from the volume's faces.
    pad = [(n, n) for n in np.ceil((thickness_mm + _ENVELOPE_CLOSING_MM) / spacing[::-1]).astype(int) + 2]
    inside = np.pad(inside, pad)
    sampling = spacing[::-1]
    closed = ndimage.distance_transform_edt(~inside, sampling=sampling) <= thickness_mm + _ENVELOPE_CLOSING_MM
    signed = ndimage.distance_transform_edt(~closed, sampling=sampling) - ndimage.distance_transform_edt(closed, sampling=sampling)
    crop = tuple(slice(before, before + n) for (before, _), n in zip(pad, coarse))
    rough = ndimage.gaussian_filter(rng.standard_normal(coarse), _ENVELOPE_WAVELENGTH_MM / 2.0 / sampling)
    rough *= _ENVELOPE_ROUGHNESS_MM / max(float(rough.std()), 1e-12)
    field = ndimage.gaussian_filter(signed[crop] + _ENVELOPE_CLOSING_MM - rough, 6.0 / sampling)  # mm, < 0 inside
    # Trilinear interpolation axis by axis (much faster than scipy.ndimage.zoom), the last one plane by plane.
    field = field.astype(np.float32)
    for axis in (2, 1):
        below, weight = _linear(coarse[axis], grid.shape[axis])
        shape = [1, 1, 1]
        shape[axis] = -1
        lower = np.take(field, below, axis=axis)
        field = lower + weight.reshape(shape) * (np.take(field, below + 1, axis=axis) - lower)
    attenuation = np.empty(grid.shape, dtype=np.float32)
    tissue = np.empty(grid.shape, dtype=bool)
    for k, (below, weight) in enumerate(zip(*_linear(coarse[0], grid.shape[0]))):
        plane = field[below] + weight * (field[below + 1] - field[below])
        fat = np.clip((plane + _FAT_MM) / 2.0 + 0.5, 0.0, 1.0)  # 2 mm from muscle to fat
        inside = np.clip(0.5 - plane / grid.spacing_mm, 0.0, 1.0)  # the voxel's fraction inside the skin
        attenuation[k] = inside * (MU_MUSCLE_PER_MM + (MU_FAT_PER_MM - MU_MUSCLE_PER_MM) * fat)
        tissue[k] = inside >= 0.5
    return attenuation, tissue


def _linear(n_in: int, n_out: int) -> tuple[np.ndarray, np.ndarray]:
    """Linear interpolation from ``n_in >= 2`` centres to ``n_out`` with the same first and last: lower index, weight."""
    position = np.arange(n_out) * ((n_in - 1) / max(n_out - 1, 1))
    below = np.minimum(position.astype(np.int64), n_in - 2)
    return below, (position - below).astype(np.float32)


def _check(value, name: str, lo: float, hi: float) -> float:
    try:
        number = float(value)
    except (TypeError, ValueError):
        number = math.nan
    if not lo <= number <= hi:
        raise InputError(f"{name} must be a number from {lo:g} to {hi:g}, got {plain(value)}")
    return number


def phantom_ct(target: str = "humerus", spacing_mm: float = 0.75, seed: int = 0, *, other_bone: bool = True,
               n_ribs: int = 3, soft_tissue_mm: float = 15.0) -> PhantomCT:
    """A synthetic CT of a phantom bone in soft tissue, with another bone and ribs around it.

    Parameters
    ----------
    target : {"humerus", "scapula"}
        The bone to register.
    spacing_mm : float
        Voxel size, 0.3 to 3 mm.
    seed : int
        Seed of the random steps: the trabecular texture, the ribs' heights,
        tilts and lengths, and the envelope's thickness.
    other_bone : bool
        Include the other phantom (the scapula for the humerus, and the
        reverse), where the phantoms' frame puts it.
    n_ribs : int
        Rib-like tubes, 0 to 6, crossing the target about 32 mm apart along
        the superior axis (+Z).
    soft_tissue_mm : float
        Mean distance from the bones and ribs to the skin, 5 to 60 mm.

    Returns
    -------
    PhantomCT
        The volume spans the envelope, with air around it: for the humerus
        with the scapula about 215 x 140 x 390 mm (28 million voxels at
        0.75 mm, about 4 s), for the humerus alone 130 x 110 x 360 mm (2 s).
    """
    if target not in _BONES:
        raise InputError(f"unknown target {target!r}: use 'humerus' or 'scapula'")
    spacing = _check(spacing_mm, "spacing_mm", 0.3, 3.0)
    thickness = _check(soft_tissue_mm, "soft_tissue_mm", 5.0, 60.0)
    if isinstance(n_ribs, bool) or int(_check(n_ribs, "n_ribs", 0, 6)) != n_ribs:
        raise InputError(f"n_ribs must be a whole number from 0 to 6, got {plain(n_ribs)}")
    rng = np.random.default_rng(seed)
    names = [name for name in _BONES if name == target or other_bone]
    meshes = {name: load_phantom(name) for name in names}
    bounds = np.vstack([m.bounds for m in meshes.values()])
    ribs = _ribs(meshes[target], _RIB_SIDE[target], int(n_ribs), (bounds.min(axis=0), bounds.max(axis=0)), rng)
    points = np.vstack([bounds] + [rib.points() for rib in ribs])
    margin = thickness + 2.5 * _ENVELOPE_ROUGHNESS_MM + _RIB_RADIUS_MM + 2.0 * spacing
    lo, hi = points.min(axis=0) - margin, points.max(axis=0) + margin
    grid = _Grid(lo, spacing, tuple((np.ceil((hi - lo) / spacing).astype(int) + 1)[::-1]))

    attenuation, tissue = _envelope(list(meshes.values()), ribs, grid, thickness, rng)
    labels = tissue.astype(np.uint8) * np.uint8(STRUCTURES.index("soft_tissue"))
    del tissue
    for rib in ribs:
        box = rib.points()
        where, part = grid.sub(box.min(axis=0) - _RIB_RADIUS_MM - spacing, box.max(axis=0) + _RIB_RADIUS_MM + spacing)
        occupancy, mu = _rib_attenuation(rib, part)
        attenuation[where] += occupancy * (mu - attenuation[where])
        labels[where][occupancy >= 0.5] = STRUCTURES.index("rib")
    for name in sorted(names, key=lambda n: n == target):  # the target last: it wins where bones touch
        where, part = grid.sub(meshes[name].bounds[0] - 2.0 * spacing, meshes[name].bounds[1] + 2.0 * spacing)
        occupancy, mu = _bone(meshes[name], name, part, rng)
        attenuation[where] += occupancy * (mu - attenuation[where])
        labels[where][occupancy >= 0.5] = STRUCTURES.index(name)
    mesh_from_voxel = np.diag([spacing, spacing, spacing, 1.0])
    mesh_from_voxel[:3, 3] = lo
    return PhantomCT(Volume(attenuation, mesh_from_voxel, name=f"{target} phantom CT"), labels, STRUCTURES, target)


def target_model(ct: PhantomCT, spacing_mm: float = 0.8, rotation_deg=(6.0, -4.0, 3.0)) -> tuple[Volume, trimesh.Trimesh]:
    """The models of the target bone a user would make from the CT: a volume and a mesh.

    The bone is segmented (the attenuation of the voxels labelled as the
    target, 0 elsewhere), then resampled by trilinear interpolation to a grid
    of another spacing whose axes are rotated from the CT's, and its mesh is
    the 0.5 level of the resampled segmentation by marching cubes
    (`skimage.measure.marching_cubes`).  Neither model shares the
    CT's voxels; both are in the CT's (the phantoms') mm frame, so the poses
    that move the CT move them.

    Parameters
    ----------
    ct : PhantomCT
    spacing_mm : float
        Voxel size of the model, 0.3 to 3 mm.
    rotation_deg : (3,) float
        Rotation of the model grid's axes from the CT's, degrees (``"xyz"``
        convention of `drrreg.pose.rotation_from_angles`).

    Returns
    -------
    volume : drrreg.volume.Volume
        The segmented bone; its total attenuation (``sum * spacing^3``)
        matches the CT's segmentation to within about 0.1%.
    mesh : trimesh.Trimesh
        Watertight, outward wound, with marching cubes' faces (about 140000
        for the humerus at 0.8 mm): `drrreg.mesh.levels_of_detail` decimates it.
    """
    spacing = _check(spacing_mm, "spacing_mm", 0.3, 3.0)
    rotation = rotation_from_angles(rotation_deg, "xyz")
    segmented = ct.mask(ct.target)
    k, j, i = np.nonzero(segmented)
    ct_from_voxel = np.asarray(ct.volume.mesh_from_voxel, dtype=float)
    corners = np.array([[a, b, c] for a in (i.min(), i.max()) for b in (j.min(), j.max()) for c in (k.min(), k.max())])
    corners_mm = transform_points(ct_from_voxel, corners)
    # The model grid's axes are the rotated ones; it spans the segmentation with two empty voxels around.
    in_model_axes = corners_mm @ rotation
    pad = 2.0 * spacing + float(np.linalg.norm(ct_from_voxel[:3, :3], axis=0).max())  # beyond the CT's voxels
    lo, hi = in_model_axes.min(axis=0) - pad, in_model_axes.max(axis=0) + pad
    shape = tuple((np.ceil((hi - lo) / spacing).astype(int) + 1)[::-1])
    mesh_from_voxel = np.eye(4)
    mesh_from_voxel[:3, :3] = rotation * spacing
    mesh_from_voxel[:3, 3] = rotation @ lo
    ct_voxel_from_model_voxel = np.linalg.inv(ct_from_voxel) @ mesh_from_voxel

    # Only the segmentation's box of the CT (and a voxel around it) is read.
    crop = tuple(slice(max(a.min() - 1, 0), a.max() + 2) for a in (k, j, i))
    bone = np.where(segmented[crop], ct.volume.attenuation_per_mm[crop], 0.0).astype(np.float32)
    inside = segmented[crop].astype(np.float32)
    ct_voxel_from_model_voxel[:3, 3] -= [crop[2].start, crop[1].start, crop[0].start]
    attenuation = np.empty(shape, dtype=np.float32)
    fraction = np.empty(shape, dtype=np.float32)
    nk, nj, ni = shape
    jj, ii = np.mgrid[0:nj, 0:ni]
    for kk in range(nk):  # plane by plane keeps the coordinate arrays small
        index = np.stack([ii.ravel(), jj.ravel(), np.full(ii.size, kk), np.ones(ii.size)])
        where = (ct_voxel_from_model_voxel @ index)[2::-1]  # (k, j, i): map_coordinates indexes [k, j, i]
        attenuation[kk] = ndimage.map_coordinates(bone, where, order=1, cval=0.0).reshape(nj, ni)
        fraction[kk] = ndimage.map_coordinates(inside, where, order=1, cval=0.0).reshape(nj, ni)
    # Marching cubes works in array order [k, j, i]; the vertices go to (i, j, k) and then to mm.
    verts, faces, _, _ = marching_cubes(fraction, level=0.5, allow_degenerate=False)
    verts_mm = transform_points(mesh_from_voxel, verts[:, ::-1])
    mesh = trimesh.Trimesh(verts_mm, faces, process=True)
    if mesh.volume < 0:
        mesh.invert()
    return Volume(attenuation, mesh_from_voxel, name=f"{ct.target} model"), mesh
