"""CT volumes as bone models: the `Volume` model, CT numbers to attenuation, masks, meshes.

A `Volume` holds linear attenuation per voxel and the map from voxel indices
to the bone model's mm frame: the frame that ``world_from_mesh`` poses move,
shared with meshes, so a mesh and a volume of the same bone in the same frame
share their poses.

Convention
----------
``attenuation_per_mm[k, j, i]`` is the voxel with indices ``(i, j, k)``
(``i`` fastest: a TIFF stack's column, ``j`` its row, ``k`` its page), and
``mesh_from_voxel @ (i, j, k, 1)`` is the position in mm of that voxel's
*centre*.  Trilinear interpolation between voxel centres defines the
attenuation everywhere inside the box spanned by the centres, half a voxel
beyond them on every side it is clamped to the edge value, and outside it is 0.
`Volume.corners_mm` is that outer box (voxel indices -0.5 and n - 0.5).

Which axis of the mm frame each index runs along, and where index 0 lies,
depends on the file; `drrreg.io.volumes` documents it per format (DICOM
patient LPS for DICOM, NIfTI and NRRD; Autoscoper's volume frame for TIFF
stacks).

Values to attenuation
---------------------
`Volume.from_values` turns stored values into attenuation in four steps:

1. ``ct = slope * value + intercept`` (``rescale``), CT numbers in Hounsfield
   units (HU) unless ``value_unit="per_mm"`` says they are attenuation already;
2. voxels with ``ct < threshold`` are air (0);
3. ``mu = MU_WATER_PER_MM * (1 + ct / 1000)``, clipped at 0 (the definition of
   the CT number: -1000 HU is air, 0 HU water);
4. with ``bone_only=HU``, the attenuation of that CT number is subtracted
   (clipped at 0): soft tissue around the bone vanishes from the DRR while
   cortex, marrow and trabeculae keep their contrast;

then a label / mask volume or a closed mesh restricts the model to one bone.
`MU_WATER_PER_MM` is water's linear attenuation at 60 keV, a typical
effective energy of a diagnostic (fluoroscopy) spectrum; DRR intensities only
need attenuation up to a common factor, so the energy matters little.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from functools import cached_property

import numpy as np
import trimesh
from scipy.ndimage import map_coordinates
from skimage.measure import marching_cubes

from . import checks
from .errors import InputError
from .mesh import validate_mesh
from .pose import transform_points

__all__ = [
    "MU_WATER_PER_MM",
    "Volume",
    "hu_to_attenuation",
    "mesh_from_voxel_affine",
    "mesh_from_volume",
]

#: Linear attenuation of water at 60 keV, 1/mm (NIST XCOM: mu/rho = 0.2059 cm^2/g
#: with coherent scattering, density 1 g/cm^3).
MU_WATER_PER_MM = 0.02059


def hu_to_attenuation(hu, mu_water_per_mm: float = MU_WATER_PER_MM) -> np.ndarray:
    """Linear attenuation (1/mm) of CT numbers (HU): ``mu_water * (1 + HU / 1000)``, at least 0.

    Examples
    --------
    >>> hu_to_attenuation([-1000, 0, 1000]).round(5).tolist()
    [0.0, 0.02059, 0.04118]
    """
    hu = np.asarray(hu, dtype=np.float64)
    return np.maximum(mu_water_per_mm * (1.0 + hu / 1000.0), 0.0)


def mesh_from_voxel_affine(voxel_size_mm, origin_mm=(0.0, 0.0, 0.0), directions=None) -> np.ndarray:
    """The 4x4 map from voxel indices ``(i, j, k, 1)`` to mm for a regular grid.

    Parameters
    ----------
    voxel_size_mm : (3,) float
        Spacing of voxel centres along i, j and k, mm.
    origin_mm : (3,) float
        Centre of voxel (0, 0, 0), mm.
    directions : (3, 3) array, optional
        Unit vectors of the i, j and k axes as *columns* (default: the mm
        frame's x, y, z).

    Examples
    --------
    >>> mesh_from_voxel_affine([0.5, 0.5, 2.0], origin_mm=[10, 0, 0]) @ [1, 2, 3, 1]
    array([10.5,  1. ,  6. ,  1. ])
    """
    size = np.asarray(voxel_size_mm, dtype=np.float64).reshape(3)
    axes = np.eye(3) if directions is None else np.asarray(directions, dtype=np.float64).reshape(3, 3)
    matrix = np.eye(4)
    matrix[:3, :3] = axes * size[None, :]
    matrix[:3, 3] = np.asarray(origin_mm, dtype=np.float64).reshape(3)
    return matrix


@dataclass(frozen=True, eq=False)
class Volume:
    """A CT volume in a bone model's mm frame.

    Parameters
    ----------
    attenuation_per_mm : (nk, nj, ni) ndarray
        Linear attenuation, 1/mm, indexed ``[k, j, i]``; stored as a read-only
        C-contiguous float32 copy.  Finite and non-negative.
    mesh_from_voxel : (4, 4) ndarray
        Voxel indices ``(i, j, k, 1)`` -> mm in the model frame (voxel
        centres).  Affine (last row 0, 0, 0, 1) and non-singular; axes may be
        anisotropic, oblique or mirrored.
    name : str
        A label for messages and outputs (e.g. the file and key it came from).

    Raises
    ------
    drrreg.errors.InputError
        Not 3-D, empty, NaN / infinite or negative attenuation, or a singular,
        non-affine or non-finite ``mesh_from_voxel``.

    Examples
    --------
    >>> v = Volume(np.ones((4, 3, 2)), mesh_from_voxel_affine([0.5, 0.5, 1.0]))
    >>> v.shape, v.voxel_size_mm.tolist()
    ((4, 3, 2), [0.5, 0.5, 1.0])
    >>> v.bounds_mm.tolist()
    [[-0.25, -0.25, -0.5], [0.75, 1.25, 3.5]]
    """

    attenuation_per_mm: np.ndarray
    mesh_from_voxel: np.ndarray
    name: str = "volume"

    def __post_init__(self):
        where = self.name
        try:
            values = np.array(self.attenuation_per_mm, dtype=np.float32, order="C")
        except (TypeError, ValueError) as exc:
            raise InputError(f"{where}: attenuation is not a numeric array ({exc})") from None
        if values.ndim != 3:
            raise InputError(f"{where}: a volume needs 3 dimensions [k, j, i], got shape {values.shape}; "
                             "give one slice per page / file of a 3-D stack")
        if values.size == 0:
            raise InputError(f"{where}: the volume is empty (shape {values.shape})")
        finite = np.isfinite(values)
        if not finite.all():
            raise InputError(f"{where}: {int((~finite).sum())} of {values.size} voxels are NaN or infinite; "
                             "fix or mask them before use")
        if values.min() < 0:
            raise InputError(f"{where}: attenuation must be >= 0 (1/mm), minimum is {float(values.min()):.6g}")
        values.setflags(write=False)
        matrix = _checked_matrix(self.mesh_from_voxel, where)
        object.__setattr__(self, "attenuation_per_mm", values)
        object.__setattr__(self, "mesh_from_voxel", matrix)

    # ----------------------------------------------------------------------
    # construction

    @classmethod
    def from_values(cls, values, mesh_from_voxel, *, rescale=(1.0, 0.0), value_unit: str = "hu",
                    threshold=None, bone_only=None, mask=None, label=None, mesh=None,
                    mu_water_per_mm: float = MU_WATER_PER_MM, name: str = "volume") -> "Volume":
        """A volume from stored values (CT numbers or raw stack values) and its geometry.

        Parameters
        ----------
        values : (nk, nj, ni) array
            Stored values, indexed ``[k, j, i]``.
        mesh_from_voxel : (4, 4) array
            See `Volume`.
        rescale : (slope, intercept)
            ``slope * value + intercept`` gives CT numbers (HU), or attenuation
            (1/mm) with ``value_unit="per_mm"``.
        value_unit : {"hu", "per_mm"}
            What the rescaled values are.
        threshold : float, optional
            Rescaled values below this are air (attenuation 0), e.g. 200 HU
            to keep only bone.
        bone_only : float, optional
            A CT number (HU) whose attenuation is subtracted from every voxel
            (clipped at 0), e.g. 100 HU to remove soft tissue; ``"hu"`` only.
        mask : (nk, nj, ni) array, optional
            A label or mask volume on the same grid: voxels where it is 0 (or,
            with `label`, where it differs from `label`) are air.
        label : int, optional
            The label of the bone in `mask`.
        mesh : trimesh.Trimesh, optional
            A closed mesh in the model's mm frame: voxels whose centres lie
            outside it are air.
        mu_water_per_mm : float
            Attenuation of 0 HU (default `MU_WATER_PER_MM`, 60 keV).
        name : str
            The file and key the values came from, for messages.

        Raises
        ------
        drrreg.errors.InputError
            Bad shapes or options, NaN values, or nothing left after the
            threshold and masks.

        Examples
        --------
        >>> v = Volume.from_values([[[0, 1024, 2024]]], np.eye(4), rescale=(1, -1024), threshold=-500)
        >>> np.round(v.attenuation_per_mm.astype(float), 5).tolist()
        [[[0.0, 0.02059, 0.04118]]]
        """
        where = name
        raw = np.asarray(values)
        if raw.ndim != 3:
            raise InputError(f"{where}: a volume needs 3 dimensions [k, j, i], got shape {raw.shape}")
        if not (np.issubdtype(raw.dtype, np.number) or raw.dtype == bool):
            raise InputError(f"{where}: values must be numbers, got dtype {raw.dtype}")
        slope, intercept = _pair(rescale, f"{where}: rescale")
        if slope == 0:
            raise InputError(f"{where}: rescale slope is 0: every voxel would be the same; give (slope, intercept)")
        ct = raw.astype(np.float64) * slope + intercept
        bad = ~np.isfinite(ct)
        if bad.any():
            raise InputError(f"{where}: {int(bad.sum())} of {ct.size} voxels are NaN or infinite; "
                             "fix or mask them before use")
        if value_unit == "hu":
            mu = hu_to_attenuation(ct, checks.positive(mu_water_per_mm, f"{where}: mu_water_per_mm"))
            if bone_only is not None:
                bone_only_hu = checks.finite(bone_only, f"{where}: bone_only")
                mu = np.maximum(mu - hu_to_attenuation(bone_only_hu, mu_water_per_mm), 0.0)
        elif value_unit == "per_mm":
            if bone_only is not None:
                raise InputError(f"{where}: bone_only is a CT number (HU) and needs value_unit='hu'")
            if ct.min() < 0:
                raise InputError(f"{where}: attenuation values must be >= 0 (1/mm), minimum is {ct.min():.6g}; "
                                 "check the rescale")
            mu = ct
        else:
            raise InputError(f"{where}: value_unit must be 'hu' or 'per_mm', got {value_unit!r}")
        if threshold is not None:
            mu = np.where(ct >= checks.finite(threshold, f"{where}: threshold"), mu, 0.0)
        if mask is not None:
            mu = np.where(_mask_keep(mask, label, raw.shape, where), mu, 0.0)
        elif label is not None:
            raise InputError(f"{where}: a label needs a mask (label) volume")
        if mesh is not None:
            mu = np.where(_inside_mesh(mesh, mesh_from_voxel, raw.shape, where), mu, 0.0)
        if not np.any(mu > 0):
            steps = [s for s, given in (("threshold", threshold is not None), ("bone_only", bone_only is not None),
                                        ("mask", mask is not None), ("mesh", mesh is not None)) if given]
            raise InputError(f"{where}: the volume is empty (no voxel has attenuation > 0"
                             + (f" after {', '.join(steps)}" if steps else "")
                             + f"; rescaled values span {ct.min():.6g} to {ct.max():.6g}); "
                             "lower the threshold or check the rescale and mask")
        return cls(mu.astype(np.float32), mesh_from_voxel, name)

    # ----------------------------------------------------------------------
    # geometry

    @property
    def shape(self) -> tuple[int, int, int]:
        """Array shape ``(nk, nj, ni)``."""
        return tuple(int(n) for n in self.attenuation_per_mm.shape)

    @property
    def voxel_size_mm(self) -> np.ndarray:
        """Spacing of voxel centres along i, j, k, mm."""
        return np.linalg.norm(self.mesh_from_voxel[:3, :3], axis=0)

    @cached_property
    def voxel_from_mesh(self) -> np.ndarray:
        """Inverse of `mesh_from_voxel`: mm -> voxel indices (i, j, k)."""
        inverse = np.linalg.inv(self.mesh_from_voxel)
        inverse.setflags(write=False)
        return inverse

    @property
    def corners_mm(self) -> np.ndarray:
        """(8, 3) corners of the box the volume fills (voxel indices -0.5 and n - 0.5), mm.

        Corner ``b`` has index ``n - 0.5`` along i, j, k where bits 0, 1, 2 of ``b`` are set.
        """
        ni, nj, nk = self.shape[::-1]
        bits = (np.arange(8)[:, None] >> np.arange(3)[None, :]) & 1
        index = np.where(bits, np.array([ni, nj, nk]) - 0.5, -0.5)
        return transform_points(self.mesh_from_voxel, index)

    @property
    def bounds_mm(self) -> np.ndarray:
        """(2, 3) axis-aligned bounding box of `corners_mm`: minimum and maximum, mm."""
        corners = self.corners_mm
        return np.stack([corners.min(axis=0), corners.max(axis=0)])

    @cached_property
    def surface_level_per_mm(self) -> float:
        """Attenuation at the bone's edge, 1/mm: half the 99th percentile of the voxels above background.

        Background is attenuation 0 (air, and what a threshold, ``bone_only`` or a mask removed): a CT
        padded or cropped loosely around a small bone has it in most voxels, and the percentile of every
        voxel would be 0, no surface.
        """
        bone = self.attenuation_per_mm[self.attenuation_per_mm > 0]
        if not bone.size:
            raise InputError(f"{self.name}: the volume is empty (all attenuation 0): it has no surface")
        return 0.5 * float(np.percentile(bone, 99.0))

    @cached_property
    def centroid_mm(self) -> np.ndarray:
        """Attenuation-weighted centre of the voxel centres, mm: the volume's default rotation pivot."""
        mu = self.attenuation_per_mm.astype(np.float64)
        total = mu.sum()
        if total <= 0:
            raise InputError(f"{self.name}: the volume is empty (all attenuation 0): it has no centroid")
        k, j, i = (np.tensordot(mu.sum(axis=tuple(a for a in range(3) if a != axis)), np.arange(n), 1) / total
                   for axis, n in enumerate(mu.shape))
        centroid = transform_points(self.mesh_from_voxel, [i, j, k])
        centroid.setflags(write=False)
        return centroid

    @cached_property
    def content_hash(self) -> str:
        """A hex digest of the attenuation and geometry, for caches (equal volumes, equal hashes)."""
        digest = hashlib.blake2b(digest_size=16)
        digest.update(np.asarray(self.shape, dtype=np.int64).tobytes())
        digest.update(self.mesh_from_voxel.tobytes())
        digest.update(self.attenuation_per_mm.tobytes())
        return digest.hexdigest()

    def sample(self, points_mm) -> np.ndarray:
        """Attenuation (1/mm) at points in the model's mm frame, by the convention above.

        Trilinear between voxel centres, clamped to the edge value up to half
        a voxel beyond them, 0 outside.

        Examples
        --------
        >>> v = Volume(np.ones((2, 2, 2)), np.eye(4))
        >>> v.sample([[0.5, 0.5, 0.5], [1.4, 0, 0], [1.6, 0, 0]]).tolist()
        [1.0, 1.0, 0.0]
        """
        points = np.asarray(points_mm, dtype=np.float64).reshape(-1, 3)
        ijk = transform_points(self.voxel_from_mesh, points)
        n = np.array(self.shape[::-1], dtype=np.float64)
        inside = np.all((ijk >= -0.5) & (ijk <= n - 0.5), axis=1)
        clamped = np.clip(ijk, 0.0, n - 1.0)
        values = map_coordinates(self.attenuation_per_mm, clamped[:, ::-1].T, order=1, mode="nearest")
        return np.where(inside, values, 0.0)


def _checked_matrix(matrix, where: str) -> np.ndarray:
    try:
        m = np.array(matrix, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"{where}: mesh_from_voxel must be a 4x4 matrix of numbers") from None
    if m.shape != (4, 4):
        raise InputError(f"{where}: mesh_from_voxel must be 4x4, got shape {m.shape}")
    if not np.all(np.isfinite(m)):
        raise InputError(f"{where}: mesh_from_voxel has NaN or infinite entries")
    if not np.allclose(m[3], [0, 0, 0, 1], atol=1e-9):
        raise InputError(f"{where}: mesh_from_voxel's last row must be (0, 0, 0, 1) (an affine map), got {m[3]}")
    linear = m[:3, :3]
    sizes = np.linalg.norm(linear, axis=0)
    if np.any(sizes <= 0) or abs(np.linalg.det(linear / sizes)) < 1e-6:
        raise InputError(f"{where}: the voxel axes are singular (zero spacing or parallel orientation vectors: "
                         f"spacing {np.round(sizes, 6).tolist()} mm); check the orientation and spacing")
    m[3] = [0, 0, 0, 1]
    m.setflags(write=False)
    return m


def _pair(value, what: str) -> tuple[float, float]:
    if isinstance(value, (str, bytes)) or np.ndim(value) != 1 or len(value) != 2:
        raise InputError(f"{what} must be [slope, intercept], got {checks.plain(value)}")
    return checks.finite(value[0], what), checks.finite(value[1], what)


def _mask_keep(mask, label, shape, where: str) -> np.ndarray:
    m = np.asarray(mask)
    if m.shape != tuple(shape):
        raise InputError(f"{where}: the mask's shape {m.shape} differs from the volume's {tuple(shape)}; "
                         "give a label / mask volume on the same grid")
    if label is None:
        keep = m != 0
    else:
        keep = m == checks.finite(label, f"{where}: label")
    if not keep.any():
        raise InputError(f"{where}: the mask selects no voxel" + ("" if label is None else f" with label {label}"))
    return keep


def _inside_mesh(mesh, mesh_from_voxel, shape, where: str) -> np.ndarray:
    """Voxels whose centres lie inside a closed mesh (in the model's mm frame)."""
    if not isinstance(mesh, trimesh.Trimesh) or not mesh.is_watertight:
        raise InputError(f"{where}: the mask mesh must be a closed (watertight) trimesh.Trimesh in the volume's mm "
                         "frame")
    matrix = _checked_matrix(mesh_from_voxel, where)
    # only the voxels in the mesh's bounding box (in index space) are tested
    ijk = transform_points(np.linalg.inv(matrix), mesh.vertices)
    n = np.array(shape[::-1])
    lo = np.clip(np.floor(ijk.min(axis=0)).astype(int), 0, n)
    hi = np.clip(np.ceil(ijk.max(axis=0)).astype(int) + 1, 0, n)
    keep = np.zeros(shape, bool)
    if np.all(hi > lo):
        k, j, i = np.meshgrid(*(np.arange(a, b) for a, b in zip(lo[::-1], hi[::-1])), indexing="ij")
        centres = transform_points(matrix, np.stack([i.ravel(), j.ravel(), k.ravel()], axis=1))
        keep[lo[2]:hi[2], lo[1]:hi[1], lo[0]:hi[0]] = mesh.contains(centres).reshape(k.shape)
    if not keep.any():
        raise InputError(f"{where}: no voxel centre lies inside the mask mesh; is the mesh in the volume's mm frame?")
    return keep


# --------------------------------------------------------------------------
# meshes from volumes
# --------------------------------------------------------------------------


def mesh_from_volume(volume: Volume, threshold: float, max_faces: int | None = None) -> trimesh.Trimesh:
    """The closed surface where a volume's attenuation crosses `threshold`, in its mm frame.

    Marching cubes (scikit-image, on the voxel grid padded with one voxel of
    air so that the surface closes) places vertices where the trilinear
    attenuation crosses `threshold` on the grid's edges; they are mapped
    through ``mesh_from_voxel``, so the mesh shares the volume's poses.  Only
    the largest connected piece (by enclosed volume: the outer surface, not
    the marrow cavities' or loose specks') is kept, wound outward.

    With `max_faces`, the surface is taken on a coarser grid instead (the
    trilinear volume sampled every ``s`` voxels, the finest ``s`` found by
    three bisection steps that gives at most `max_faces` faces): unlike
    quadric decimation (fast_simplification), which left hundreds of
    non-manifold edges on the wrist CT's bones, this keeps the surface closed
    and manifold.

    Parameters
    ----------
    volume : Volume
    threshold : float
        Attenuation, 1/mm, e.g. ``hu_to_attenuation(300)`` for bone.
    max_faces : int, optional
        At most this many faces.

    Returns
    -------
    mesh : trimesh.Trimesh
        Watertight, outward normals, checked with `drrreg.mesh.validate_mesh`.

    Raises
    ------
    drrreg.errors.InputError
        A threshold that no voxel reaches, or that every voxel does.
    """
    level = checks.finite(threshold, f"{volume.name}: threshold")
    top = float(volume.attenuation_per_mm.max())
    if not 0 < level < top:
        raise InputError(f"{volume.name}: threshold {level:.6g}/mm must lie between 0 and the volume's maximum "
                         f"attenuation {top:.6g}/mm for a surface to exist")
    if max_faces is not None and (int(max_faces) != max_faces or max_faces < 100):
        raise InputError(f"{volume.name}: the face count must be a whole number >= 100, got {checks.plain(max_faces)}")
    name = f"surface of {volume.name} at {level:.6g}/mm"
    mesh = _surface(volume.attenuation_per_mm, np.eye(4), volume, level, name)
    if max_faces is None or len(mesh.faces) <= max_faces:
        return mesh
    # Grow the grid step until the surface fits (faces scale about as 1 / step^2, fewer where coarse
    # sampling smooths the surface), then bisect between the last steps that did not and did fit.
    fine, step = 1.0, 1.0
    while len(mesh.faces) > max_faces:
        fine, step = step, step * max(1.05, 0.98 * np.sqrt(len(mesh.faces) / max_faces))
        mesh = _coarse_surface(volume, step, level, name, max_faces)
    for _ in range(3):
        middle = 0.5 * (fine + step)
        candidate = _coarse_surface(volume, middle, level, name, max_faces)
        if len(candidate.faces) <= max_faces:
            mesh, step = candidate, middle
        else:
            fine = middle
    return mesh


def _coarse_surface(volume: Volume, step: float, level: float, name: str, max_faces: int) -> trimesh.Trimesh:
    """The surface of the trilinear volume sampled every ``step`` voxels."""
    n = np.maximum(np.ceil(np.array(volume.shape[::-1]) / step).astype(int), 2)
    # coarse voxel c covers old indices [c s - 1/2, (c + 1) s - 1/2]: its centre is old index s c + (s - 1) / 2
    old_from_coarse = np.diag([step, step, step, 1.0])
    old_from_coarse[:3, 3] = (step - 1.0) / 2.0
    k, j, i = np.meshgrid(*(np.arange(c) for c in n[::-1]), indexing="ij")
    centres = np.stack([i.ravel(), j.ravel(), k.ravel(), np.ones(i.size)], axis=1) @ (
        volume.mesh_from_voxel @ old_from_coarse).T
    coarse = volume.sample(centres[:, :3]).reshape(i.shape)
    if coarse.max() <= level:
        raise InputError(f"{volume.name}: no surface is left at {max_faces} faces; allow more faces")
    return _surface(coarse, old_from_coarse, volume, level, name)


def _surface(values: np.ndarray, voxel_from_grid: np.ndarray, volume: Volume, level: float, name: str):
    """Marching cubes of ``values`` [k, j, i] (a grid on `volume`'s voxel indices) at ``level``, in mm.

    The largest piece, wound outward, checked.
    """
    padded = np.pad(values.astype(np.float64), 1, mode="constant", constant_values=0.0)
    # A voxel at (or within rounding of) the level puts marching-cubes vertices on its grid point: degenerate,
    # non-manifold triangles.  Pushing such voxels 0.1% of the range off the level keeps every vertex at least
    # 1/1000 of a voxel from a grid point and moves the surface by no more than that.
    delta = 1e-3 * float(volume.attenuation_per_mm.max())
    near = np.abs(padded - level) < delta
    padded[near] = np.where(padded[near] >= level, level + delta, level - delta)
    verts_kji, faces, _, _ = marching_cubes(padded, level=level, allow_degenerate=False)
    grid = verts_kji.astype(np.float64)[:, ::-1] - 1.0  # undo the padding; (k, j, i) -> (i, j, k)
    # Where bone reaches the grid's face, the crossing towards the padding's air is where the volume's
    # attenuation steps to 0: on the face of the box it fills, half a voxel beyond the last centres.
    n = np.array(values.shape[::-1])
    grid = np.where(grid < 0, -0.5, np.where(grid > n - 1, n - 0.5, grid))
    ijk = np.clip(transform_points(voxel_from_grid, grid), -0.5, np.array(volume.shape[::-1]) - 0.5)
    m = volume.mesh_from_voxel
    mesh = _largest_piece(trimesh.Trimesh(vertices=transform_points(m, ijk), faces=faces, process=False))
    if mesh.volume < 0:  # mesh_from_voxel mirrors the index axes
        mesh.invert()
    return validate_mesh(mesh, name=name)


def _largest_piece(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """The connected piece enclosing the largest volume: the outer surface, without cavities and specks."""
    labels = trimesh.graph.connected_component_labels(mesh.face_adjacency, node_count=len(mesh.faces))
    tri = mesh.triangles
    signed = np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])) / 6.0
    enclosed = np.abs(np.bincount(labels, weights=signed))
    if len(enclosed) == 1:
        return mesh
    piece = trimesh.Trimesh(vertices=mesh.vertices, faces=mesh.faces[labels == np.argmax(enclosed)], process=False)
    piece.remove_unreferenced_vertices()
    return piece
