"""CPU reference renderers by ray casting: the oracles for the OpenGL renders.

One ray per pixel centre, exactly as the fluoroscope defines it
(`PerspectiveFluoroscope.rays` / `OrthographicFluoroscope.rays`), is cast
against the meshes (`raycast`) with trimesh's ray engines: Embree (through
``embreex``) when it is installed, else trimesh's pure-numpy triangle
intersector; or through volumes (`volume_line_integrals`), sampled with
scipy's ``map_coordinates``.  Nothing here imports OpenGL, so this module
works on machines without a display or a GPU.

Images
------
``"silhouette"`` (bool)
    True where the pixel-centre ray hits any mesh.
``"depth"`` (float32, mm)
    Distance along the ray from its origin to the first hit: from the X-ray
    source for a perspective fluoroscope, from the detector frame's ``z = 0``
    plane for an orthographic one (the same quantity as
    ``fluoroscope.depth(point)``).  NaN where nothing is hit.
``"path_length"`` (float32)
    ``sum_i attenuation_i * L_i`` with ``L_i`` the length in mm of the ray
    inside mesh ``i`` (attenuation 1 by default, so the X-ray path length in
    mm).  It is the signed sum of the distances of all crossings of the
    surface, ``+t`` where the ray leaves the mesh (direction . outward face
    normal > 0) and ``-t`` where it enters, which is exact for closed,
    consistently oriented (outward-facing) meshes whose inside does not
    contain the ray origin.  Overlapping meshes add up.

Robustness of the crossings
---------------------------
Rays through shared edges or vertices may be reported once per adjacent
face; crossings of the same mesh, along the same ray, in the same sense and
within `DEDUPE_TOL_MM` of each other are merged into one.  Embree works in
single precision and may miss such a crossing instead: every ray whose
entering and leaving crossings of a mesh do not pair up is cast again with
trimesh's double-precision triangle intersector (whose tolerant
barycentric test finds every face of an edge, duplicates then merged).  Rays
that still do not pair up (an open mesh, or a ray starting inside a mesh)
keep their signed sum and log a warning (logger ``drrreg.render.reference``).
"""

from __future__ import annotations

import logging
from collections.abc import Sequence

import numpy as np
import scipy.ndimage
import trimesh
from trimesh.ray import ray_triangle

from ..checks import plain
from ..fluoroscope import OrthographicFluoroscope, PerspectiveFluoroscope
from ..pose import check_rigid, transform_points

try:  # embreex is optional (x86_64 wheels only)
    from trimesh.ray import ray_pyembree as _ray_pyembree
except (ImportError, OSError):  # pragma: no cover - depends on the platform
    _ray_pyembree = None

try:  # rtree is optional: trimesh's triangle intersector needs it for its broad phase
    import rtree as _rtree  # noqa: F401
    _HAVE_RTREE = True
except (ImportError, OSError):  # pragma: no cover - depends on the environment
    _HAVE_RTREE = False

__all__ = ["KINDS", "ENGINES", "DEDUPE_TOL_MM", "available_engines", "raycast", "volume_line_integrals"]

logger = logging.getLogger(__name__)

#: Image kinds that `raycast` can produce.
KINDS = ("silhouette", "depth", "path_length")

#: Engine names accepted by `raycast` (``"auto"`` picks Embree when installed).
ENGINES = ("auto", "embree", "triangle")

#: Crossings of one mesh by one ray, in the same sense, closer than this (mm)
#: are one crossing reported by several faces (a shared edge or vertex).
DEDUPE_TOL_MM = 1e-6

# Hits this far behind the ray origin (mm) still count (trimesh's native
# engine reports them, to catch a surface through the origin).
_BEHIND_TOL_MM = 1e-6

# Embree's limit on the number of crossings followed along one ray.
_MAX_HITS = 1000


def available_engines() -> tuple[str, ...]:
    """Names of the ray engines usable here: ``"triangle"`` and, with embreex, ``"embree"``."""
    return ("embree", "triangle") if _ray_pyembree is not None else ("triangle",)


# --- input validation --------------------------------------------------------
def _as_mesh_list(meshes) -> list[trimesh.Trimesh]:
    if isinstance(meshes, trimesh.Trimesh):
        meshes = [meshes]
    elif isinstance(meshes, (str, bytes)) or not isinstance(meshes, Sequence):
        raise ValueError(f"meshes must be a trimesh.Trimesh or a list of them, got {type(meshes).__name__}")
    meshes = list(meshes)
    if not meshes:
        raise ValueError("meshes is empty: give at least one trimesh.Trimesh")
    for i, mesh in enumerate(meshes):
        if not isinstance(mesh, trimesh.Trimesh):
            raise ValueError(f"meshes[{i}] must be a trimesh.Trimesh, got {type(mesh).__name__}")
        if len(mesh.faces) == 0 or len(mesh.vertices) == 0:
            raise ValueError(f"meshes[{i}] is empty (it has no faces)")
        if not np.all(np.isfinite(mesh.vertices)):
            raise ValueError(f"meshes[{i}] has NaN or infinite vertex coordinates")
    return meshes


def _as_poses(world_from_mesh, n: int) -> list[np.ndarray]:
    if world_from_mesh is None:
        return [np.eye(4)] * n
    arr = None
    try:
        arr = np.asarray(world_from_mesh, dtype=float)
    except (TypeError, ValueError):
        pass  # ragged: validated item by item below
    if arr is not None and arr.shape == (4, 4):
        T = check_rigid(arr, "world_from_mesh")
        return [T] * n
    if isinstance(world_from_mesh, (str, bytes)) or not (
        isinstance(world_from_mesh, Sequence) or (arr is not None and arr.ndim == 3)
    ):
        raise ValueError(
            f"world_from_mesh must be a 4x4 matrix or a list of {n} 4x4 matrices, got {type(world_from_mesh).__name__}"
        )
    poses = list(world_from_mesh)
    if len(poses) != n:
        raise ValueError(f"world_from_mesh has {len(poses)} poses for {n} meshes; give one 4x4 per mesh")
    return [check_rigid(T, f"world_from_mesh[{i}]") for i, T in enumerate(poses)]


def _as_attenuation(attenuation, n: int) -> np.ndarray:
    if attenuation is None:
        return np.ones(n)
    try:
        arr = np.asarray(attenuation, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"attenuation must be numbers, got {plain(attenuation)}") from None
    if arr.ndim == 0:
        arr = np.full(n, float(arr))
    if arr.shape != (n,):
        raise ValueError(f"attenuation has shape {arr.shape} for {n} meshes; give one number per mesh")
    if not np.all(np.isfinite(arr)) or np.any(arr < 0):
        raise ValueError(f"attenuation must be finite and non-negative (per mm), got {arr.tolist()}")
    return arr


def _as_kinds(kinds) -> tuple[str, ...]:
    if isinstance(kinds, str):
        kinds = (kinds,)
    try:
        kinds = tuple(kinds)
    except TypeError:
        raise ValueError(f"kinds must be a sequence of names from {KINDS}, got {kinds!r}") from None
    if not kinds:
        raise ValueError(f"kinds is empty: ask for at least one of {KINDS}")
    unknown = [k for k in kinds if k not in KINDS]
    if unknown:
        raise ValueError(f"unknown image kind(s) {unknown}: use any of {KINDS}")
    return tuple(dict.fromkeys(kinds))


def _resolve_engine(engine: str) -> str:
    if engine not in ENGINES:
        raise ValueError(f"unknown engine {engine!r}: use one of {ENGINES}")
    if engine == "auto":
        return "embree" if _ray_pyembree is not None else "triangle"
    if engine == "embree" and _ray_pyembree is None:
        raise ValueError("engine 'embree' needs the embreex package, which is not importable here; use 'triangle'")
    return engine


# --- ray engines -------------------------------------------------------------
class _NumpyBoundsTree:
    """Stand-in for the rtree index of triangle bounds when rtree is missing.

    It offers the two members `trimesh.ray.ray_triangle.ray_triangle_id` uses:
    ``bounds`` (``[xmin, ymin, zmin, xmax, ymax, zmax]``) and
    ``intersection(box)`` (indices of the triangles whose bounds meet `box`).
    """

    def __init__(self, triangles: np.ndarray):
        lo, hi = triangles.min(axis=1), triangles.max(axis=1)
        self._lo = [np.ascontiguousarray(lo[:, k]) for k in range(3)]
        self._hi = [np.ascontiguousarray(hi[:, k]) for k in range(3)]
        self.bounds = np.concatenate([lo.min(axis=0), hi.max(axis=0)])

    def intersection(self, box):
        overlap = (self._lo[0] <= box[3]) & (self._hi[0] >= box[0])
        for k in (1, 2):
            overlap &= (self._lo[k] <= box[3 + k]) & (self._hi[k] >= box[k])
        return np.flatnonzero(overlap)


def _triangle_hits(mesh: trimesh.Trimesh, origins, directions):
    """All hits, trimesh's native double-precision engine: (index_ray, index_tri, locations)."""
    if _HAVE_RTREE:
        tri, ray, loc = ray_triangle.RayMeshIntersector(mesh).intersects_id(
            origins, directions, multiple_hits=True, return_locations=True)
    else:
        triangles = np.asarray(mesh.triangles, dtype=float)
        tri, ray, loc = ray_triangle.ray_triangle_id(
            triangles, origins, directions, triangles_normal=np.asarray(mesh.face_normals),
            tree=_NumpyBoundsTree(triangles), multiple_hits=True)
    return np.asarray(ray, dtype=np.int64), np.asarray(tri, dtype=np.int64), np.asarray(loc, dtype=float).reshape(-1, 3)


def _embree_hits(mesh: trimesh.Trimesh, origins, directions, multiple: bool):
    """Hits from Embree (all of them, or the first per ray): (index_ray, index_tri, locations)."""
    tri, ray, loc = _ray_pyembree.RayMeshIntersector(mesh).intersects_id(
        origins, directions, multiple_hits=multiple, max_hits=_MAX_HITS, return_locations=True)
    return np.asarray(ray, dtype=np.int64), np.asarray(tri, dtype=np.int64), np.asarray(loc, dtype=float).reshape(-1, 3)


class _Crossings:
    """Surface crossings of one mesh: ray index, distance t (mm), sense (+1 leaving, -1 entering)."""

    def __init__(self, ray, t, sense):
        self.ray, self.t, self.sense = ray, t, sense

    @classmethod
    def from_hits(cls, ray, tri, loc, origins, directions, face_vectors, dedupe: bool):
        t = np.einsum("ij,ij->i", loc - origins[ray], directions[ray])
        sense = np.sign(np.einsum("ij,ij->i", directions[ray], face_vectors[tri])).astype(np.int8)
        keep = t > -_BEHIND_TOL_MM
        ray, t, sense = ray[keep], t[keep], sense[keep]
        if dedupe and len(ray):
            order = np.lexsort((t, sense, ray))  # by ray, then sense, then distance
            ray, t, sense = ray[order], t[order], sense[order]
            dup = np.zeros(len(ray), dtype=bool)
            dup[1:] = (ray[1:] == ray[:-1]) & (sense[1:] == sense[:-1]) & (t[1:] - t[:-1] <= DEDUPE_TOL_MM)
            ray, t, sense = ray[~dup], t[~dup], sense[~dup]
        return cls(ray, t, sense)

    def unpaired_rays(self, n_rays: int) -> np.ndarray:
        """Rays whose entering and leaving crossings are not equal in number."""
        balance = np.bincount(self.ray, weights=self.sense, minlength=n_rays)
        return np.flatnonzero(balance != 0)

    def replace_rays(self, rays: np.ndarray, other: "_Crossings") -> "_Crossings":
        """These crossings with those of `rays` taken from `other` (indexed by position in `rays`)."""
        keep = ~np.isin(self.ray, rays)
        return _Crossings(
            np.concatenate([self.ray[keep], rays[other.ray]]),
            np.concatenate([self.t[keep], other.t]),
            np.concatenate([self.sense[keep], other.sense]),
        )


def _mesh_crossings(mesh, origins, directions, engine: str, multiple: bool) -> tuple[_Crossings, int]:
    """Crossings of one mesh by rays given in its own frame, and the number of unpaired rays."""
    tris = np.asarray(mesh.triangles, dtype=float)
    # Outward normal direction from the winding (not the possibly stored face_normals).
    face_vectors = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
    if engine == "embree":
        hits = _embree_hits(mesh, origins, directions, multiple)
    else:
        hits = _triangle_hits(mesh, origins, directions)
    crossings = _Crossings.from_hits(*hits, origins, directions, face_vectors, dedupe=True)
    if not multiple:
        return crossings, 0
    unpaired = crossings.unpaired_rays(len(origins))
    if len(unpaired) and engine == "embree":
        # Single precision may have missed an edge crossing: redo these rays in double precision.
        redo = _Crossings.from_hits(*_triangle_hits(mesh, origins[unpaired], directions[unpaired]),
                                    origins[unpaired], directions[unpaired], face_vectors, dedupe=True)
        crossings = crossings.replace_rays(unpaired, redo)
        unpaired = crossings.unpaired_rays(len(origins))
    return crossings, len(unpaired)


# --- the renderer -------------------------------------------------------------
def raycast(
    meshes,
    fluoroscope,
    kinds=KINDS,
    world_from_mesh=None,
    attenuation=None,
    engine: str = "auto",
) -> dict[str, np.ndarray]:
    """Render meshes by casting one ray per pixel centre (CPU reference).

    Parameters
    ----------
    meshes : trimesh.Trimesh or sequence of trimesh.Trimesh
        Closed, outward-oriented surfaces, vertex coordinates in mm in each
        mesh's own frame.  They are not modified.
    fluoroscope : PerspectiveFluoroscope or OrthographicFluoroscope
        The camera; its `rays` (pixel centres, row-major) are cast.
    kinds : sequence of str, optional
        Images to produce, any of ``"silhouette"``, ``"depth"``,
        ``"path_length"`` (all by default).  Asking for no path length is
        faster (first hits only).
    world_from_mesh : (4, 4) array_like or sequence of them, optional
        Rigid pose (mm) of each mesh in the world; a single 4x4 applies to
        every mesh; identity by default.  The rays are moved into each mesh's
        frame, so distances are unchanged.
    attenuation : float or sequence of float, optional
        Linear attenuation (per mm, >= 0) of each mesh for ``"path_length"``;
        1 by default, which makes the path length in mm.
    engine : {"auto", "embree", "triangle"}, optional
        ``"embree"`` (trimesh's `ray_pyembree`, needs embreex), ``"triangle"``
        (trimesh's pure-numpy `ray_triangle`, double precision but much
        slower) or ``"auto"``: Embree when importable.

    Returns
    -------
    images : dict of str to ndarray, each of shape (height, width)
        ``"silhouette"``: bool; ``"depth"``: float32 mm from the ray origin to
        the first hit (source for perspective, detector ``z = 0`` plane for
        orthographic), NaN where nothing is hit; ``"path_length"``: float32,
        attenuation-weighted length inside the meshes (mm when attenuation is
        1), 0 where nothing is hit.  Only the requested kinds are present.

    Raises
    ------
    ValueError
        For a wrong fluoroscope type, an empty or non-mesh input, a non-rigid
        pose, a length mismatch between meshes and poses or attenuations, an
        unknown kind or engine, or ``engine="embree"`` without embreex.

    Notes
    -----
    Logs a warning where some rays cross a mesh an unequal number of times
    inward and outward (an open mesh, or a ray starting inside a mesh): their
    path length is the signed sum and may be wrong.

    Examples
    --------
    >>> import trimesh
    >>> from drrreg.fluoroscope import OrthographicFluoroscope
    >>> from drrreg.pose import rigid
    >>> f = OrthographicFluoroscope(1.0, (5, 5))
    >>> ball = trimesh.creation.icosphere(4, radius=1.8)
    >>> img = raycast(ball, f, world_from_mesh=rigid(np.eye(3), [0, 0, 10]))
    >>> int(img["silhouette"].sum()), round(float(img["path_length"][2, 2]), 2)
    (9, 3.6)
    >>> round(float(img["depth"][2, 2]), 2)
    8.2
    """
    if not isinstance(fluoroscope, (PerspectiveFluoroscope, OrthographicFluoroscope)):
        raise ValueError(
            "fluoroscope must be a PerspectiveFluoroscope or an OrthographicFluoroscope, "
            f"got {type(fluoroscope).__name__}"
        )
    kinds = _as_kinds(kinds)
    meshes = _as_mesh_list(meshes)
    poses = _as_poses(world_from_mesh, len(meshes))
    weights = _as_attenuation(attenuation, len(meshes))
    engine = _resolve_engine(engine)

    w, h = fluoroscope.image_size_px
    origins_w, directions_w = fluoroscope.rays()
    n = len(origins_w)
    multiple = "path_length" in kinds

    first = np.full(n, np.inf)
    path = np.zeros(n)
    unpaired = []
    for i, (mesh, T, weight) in enumerate(zip(meshes, poses, weights)):
        R, t = T[:3, :3], T[:3, 3]
        origins = (origins_w - t) @ R  # R^T (p - t), row vectors
        directions = directions_w @ R
        crossings, n_unpaired = _mesh_crossings(mesh, origins, directions, engine, multiple)
        if len(crossings.ray):
            np.minimum.at(first, crossings.ray, np.maximum(crossings.t, 0.0))
            if multiple and weight:
                path += weight * np.bincount(crossings.ray, weights=crossings.sense * crossings.t, minlength=n)
        if n_unpaired:
            unpaired.append(f"meshes[{i}]: {n_unpaired} rays")
    if unpaired:
        logger.warning("entering and leaving crossings do not pair up (open mesh, or ray origin inside a mesh?); "
                       "the path length of those rays may be wrong: %s", ", ".join(unpaired))

    hit = np.isfinite(first)
    out = {}
    for kind in kinds:
        if kind == "silhouette":
            out[kind] = hit.reshape(h, w)
        elif kind == "depth":
            out[kind] = np.where(hit, first, np.nan).astype(np.float32).reshape(h, w)
        else:
            out[kind] = path.astype(np.float32).reshape(h, w)
    return out


# --- volumes -------------------------------------------------------------------
def volume_line_integrals(volumes, fluoroscope, world_from_mesh=None, step_voxels: float = 0.1,
                          max_samples: int = 2**22) -> np.ndarray:
    """Line integrals of attenuation through volumes, one ray per pixel centre (CPU reference).

    Each ray's segment inside a volume's box (voxel centres plus half a voxel,
    `drrreg.volume`'s convention; from the source on for a perspective
    fluoroscope, the whole line for an orthographic one) is cut into cells
    of `step_voxels` times the smallest voxel size, centred on whole steps
    from the ray's point nearest the box's centre (in texture coordinates,
    the box scaled to the unit cube), the end cells clipped to the box; each
    is sampled at its midpoint by ``scipy.ndimage.map_coordinates``
    (trilinear, ``order=1``, edge values held: ``mode="nearest"``).  The cells
    move with the volume, so the integral is continuous in the pose.

    Parameters
    ----------
    volumes : Volume or sequence of Volume
        ``attenuation_per_mm`` [k, j, i] (1/mm) and ``mesh_from_voxel``.
    fluoroscope : PerspectiveFluoroscope or OrthographicFluoroscope
    world_from_mesh : (4, 4) array_like or sequence of them, optional
        Rigid pose of each volume's mm frame; a single 4x4 applies to every
        volume; identity by default.
    step_voxels : float
        Step as a fraction of the smallest voxel size.
    max_samples : int
        Samples evaluated at once (memory bound).

    Returns
    -------
    line_integral : (height, width) ndarray, float32
        ``sum over volumes of integral mu dl`` (dimensionless).

    Examples
    --------
    >>> from drrreg.fluoroscope import OrthographicFluoroscope
    >>> from drrreg.volume import Volume
    >>> from drrreg.pose import rigid
    >>> cube = Volume(np.full((10, 10, 10), 0.1, np.float32), np.diag([2.0, 2.0, 2.0, 1.0]))  # box -1 .. 19 mm
    >>> f = OrthographicFluoroscope(1.0, (3, 3))
    >>> image = volume_line_integrals(cube, f, rigid(np.eye(3), [-9.0, -9.0, 10.0]), step_voxels=0.5)
    >>> round(float(image[1, 1]), 4)  # the central ray: 0.1/mm * 20 mm
    2.0
    """
    if not isinstance(fluoroscope, (PerspectiveFluoroscope, OrthographicFluoroscope)):
        raise ValueError("fluoroscope must be a PerspectiveFluoroscope or an OrthographicFluoroscope, "
                         f"got {type(fluoroscope).__name__}")
    volumes = [volumes] if hasattr(volumes, "attenuation_per_mm") else list(volumes)
    poses = _as_poses(world_from_mesh, len(volumes))
    w, h = fluoroscope.image_size_px
    origins_w, directions_w = fluoroscope.rays()
    total = np.zeros(len(origins_w))
    for volume, T in zip(volumes, poses):
        values = np.asarray(volume.attenuation_per_mm, dtype=np.float64)
        M = np.asarray(volume.mesh_from_voxel, dtype=float)
        voxel_from_world = np.linalg.inv(T @ M)
        origins = transform_points(voxel_from_world, origins_w)
        directions = directions_w @ voxel_from_world[:3, :3].T  # voxels per mm travelled
        lo, hi = -0.5, np.array(values.shape[::-1], dtype=float) - 0.5
        with np.errstate(divide="ignore", invalid="ignore"):
            t_a, t_b = (lo - origins) / directions, (hi - origins) / directions
        # An axis the ray runs parallel to: inside its slab for all t, or never.
        parallel = directions == 0
        inside = (origins >= lo) & (origins <= hi)
        t0 = np.where(parallel, np.where(inside, -np.inf, np.inf), np.minimum(t_a, t_b)).max(axis=1)
        t1 = np.where(parallel, np.where(inside, np.inf, -np.inf), np.maximum(t_a, t_b)).min(axis=1)
        if fluoroscope.projection == "perspective":
            t0 = np.maximum(t0, 0.0)
        step_mm = step_voxels * np.linalg.norm(M[:3, :3], axis=0).min()
        hit = np.flatnonzero(t1 > t0)
        o, d, lo, hi = origins[hit], directions[hit], t0[hit], t1[hit]
        size = np.array(values.shape[::-1], dtype=float)
        o_tex, d_tex = (o + 0.5) / size, d / size
        anchor = np.einsum("ni,ni->n", 0.5 - o_tex, d_tex) / np.einsum("ni,ni->n", d_tex, d_tex)
        first = np.floor((lo - anchor) / step_mm + 0.5).astype(np.int64)
        cells = np.floor((hi - anchor) / step_mm + 0.5).astype(np.int64) - first + 1
        ends = np.cumsum(cells)
        start = 0
        while start < len(hit):  # rays in chunks of at most max_samples samples
            done = ends[start - 1] if start else 0
            stop = start + max(1, int(np.searchsorted(ends[start:] - done, max_samples)))
            rays, n = np.arange(start, stop), cells[start:stop]
            ray = np.repeat(rays, n)
            k = first[ray] + np.arange(len(ray)) - np.repeat(np.cumsum(n) - n, n)
            a = np.maximum(lo[ray], anchor[ray] + (k - 0.5) * step_mm)
            b = np.minimum(hi[ray], anchor[ray] + (k + 0.5) * step_mm)
            points = o[ray] + (0.5 * (a + b))[:, None] * d[ray]
            samples = scipy.ndimage.map_coordinates(values, points[:, ::-1].T, order=1, mode="nearest")
            total[hit[rays]] += np.bincount(ray - start, weights=samples * (b - a), minlength=len(rays))
            start = stop
    return total.astype(np.float32).reshape(h, w)
