"""Rigid poses of a mesh in the world: 4x4 matrices and 6-DOF parameters.

A pose is a 4x4 homogeneous matrix ``world_from_mesh`` that maps mesh
coordinates (mm) to world coordinates (mm).  Six-DOF parameters describe it as
a rotation about a *pivot* (a point given in mesh coordinates, usually the
mesh centroid) followed by a translation of that pivot::

    p_world = R (p_mesh - pivot) + pivot + t

so that ``t`` is the displacement of the pivot and rotating never moves it.
With ``pivot = 0`` this is the thesis's ``p' = R p + T`` (eq. 1).

Rotation conventions
--------------------
``"thesis"``
    Angles ``(alpha, beta, gamma)`` about X, Y, Z (in that order in the
    parameter vector) composed as ``R = Rx(alpha) Rz(gamma) Ry(beta)``, i.e.
    scipy's ``Rotation.from_euler("yzx", [beta, gamma, alpha])`` (thesis eq. 2).
``"rotvec"``
    Rotation vector (axis times angle), in degrees.
any scipy Euler sequence
    Three letters from ``xyz`` (extrinsic, fixed axes) or ``XYZ`` (intrinsic,
    moving axes), e.g. ``"xyz"`` or ``"ZXY"``; the angles are given in the
    order of the sequence, as scipy's ``Rotation.from_euler``.

Angles are degrees at the interface and radians inside.
"""

from __future__ import annotations

import logging

import numpy as np
from scipy.spatial.transform import Rotation

from .checks import finite_vector
from .errors import InputError

__all__ = [
    "CONVENTIONS",
    "rotation_from_angles",
    "angles_from_rotation",
    "world_from_mesh",
    "pose_parameters",
    "rigid",
    "nearest_rotation",
    "check_rigid",
    "invert_rigid",
    "transform_points",
    "geodesic_angle_deg",
]

logger = logging.getLogger(__name__)

#: Largest max |R^T R - I| of a pose's rotation that `check_rigid` corrects as rounding: rotations written with 6
#: decimals are orthonormal to about 1e-6, a scaling by 1.001 is 2e-3 away.
RIGID_TOLERANCE = 1e-4

#: Named conventions; any valid scipy Euler sequence is accepted as well.
CONVENTIONS = ("thesis", "rotvec", "xyz", "XYZ", "zyx", "ZYX", "zxy", "ZXY", "yzx", "YZX")

_THESIS_SEQ = "yzx"
_THESIS_ORDER = [1, 2, 0]  # (alpha, beta, gamma) -> scipy's (beta, gamma, alpha)


def _check_convention(convention: str) -> None:
    if convention in ("thesis", "rotvec"):
        return
    seq = str(convention)
    if len(seq) == 3 and (set(seq) <= set("xyz") or set(seq) <= set("XYZ")) and all(
        seq[i] != seq[i + 1] for i in range(2)
    ):
        return
    raise ValueError(
        f"unknown rotation convention {convention!r}: use 'thesis', 'rotvec' or a scipy "
        "Euler sequence such as 'xyz' (extrinsic) or 'XYZ' (intrinsic)"
    )


def rotation_from_angles(angles_deg, convention: str = "thesis") -> np.ndarray:
    """Rotation matrix from three angles in degrees.

    Parameters
    ----------
    angles_deg : array_like, shape (3,)
        Angles in degrees, ordered as the convention says (``"thesis"``:
        alpha about X, beta about Y, gamma about Z).
    convention : str
        ``"thesis"``, ``"rotvec"`` or a scipy Euler sequence.

    Returns
    -------
    R : ndarray, shape (3, 3), float64
    """
    _check_convention(convention)
    angles = finite_vector(angles_deg, "rotation angles")
    if convention == "rotvec":
        return Rotation.from_rotvec(np.radians(angles)).as_matrix()
    if convention == "thesis":
        return Rotation.from_euler(_THESIS_SEQ, np.radians(angles[_THESIS_ORDER])).as_matrix()
    return Rotation.from_euler(convention, np.radians(angles)).as_matrix()


def angles_from_rotation(R, convention: str = "thesis") -> np.ndarray:
    """Three angles in degrees of a rotation matrix, inverse of `rotation_from_angles`.

    Near a gimbal lock of an Euler sequence the angles are not unique; scipy's
    choice is returned (and warns).  Use ``"rotvec"`` or `geodesic_angle_deg`
    to compare rotations there.
    """
    _check_convention(convention)
    rot = Rotation.from_matrix(np.asarray(R, dtype=float))
    if convention == "rotvec":
        return np.degrees(rot.as_rotvec())
    if convention == "thesis":
        beta, gamma, alpha = rot.as_euler(_THESIS_SEQ)
        return np.degrees([alpha, beta, gamma])
    return np.degrees(rot.as_euler(convention))


def rigid(R, t) -> np.ndarray:
    """4x4 homogeneous matrix ``[[R, t], [0, 1]]``."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def nearest_rotation(R, where: str = "rotation", tolerance: float = RIGID_TOLERANCE) -> np.ndarray:
    """The rotation nearest to `R` (SVD: ``U V^T``), for rotations printed with few digits.

    A rotation printed with 5-6 significant digits is orthonormal to about
    1e-5; it is replaced by the nearest rotation and the size of the
    correction is logged (info).  A rotation orthonormal to 1e-12 is returned
    as it is.

    Raises
    ------
    drrreg.errors.InputError
        If `R` is further than `tolerance` from a rotation (max ``|R^T R - I|``:
        a scaling or a shear), or a reflection.

    Examples
    --------
    >>> R = np.round(Rotation.from_euler("z", 30, degrees=True).as_matrix(), 5)
    >>> bool(np.abs(nearest_rotation(R).T @ nearest_rotation(R) - np.eye(3)).max() < 1e-12)
    True
    """
    R = np.asarray(R, dtype=float)
    if R.shape != (3, 3) or not np.all(np.isfinite(R)):
        raise InputError(f"{where} must be a 3x3 matrix of finite numbers, got {np.asarray(R).tolist()}")
    error = float(np.abs(R.T @ R - np.eye(3)).max())
    det = float(np.linalg.det(R))
    if error > tolerance or det < 0:
        raise InputError(f"{where} is not a rotation: max |R^T R - I| = {error:.2e}, det = {det:.6f}: not rigid (a "
                         f"scaling, shear or reflection; up to {tolerance:g} is corrected as rounding); check its rows")
    if error <= 1e-12:  # orthonormal to rounding of float64: kept bit for bit
        return R
    U, _, Vt = np.linalg.svd(R)
    nearest = U @ Vt
    logger.info("%s: re-orthonormalised (max |R^T R - I| = %.2e, largest element change %.2e)",
                where, error, float(np.abs(nearest - R).max()))
    return nearest


def check_rigid(T, name: str = "matrix", atol: float = RIGID_TOLERANCE) -> np.ndarray:
    """Validate a 4x4 rigid transform and return it as float64, its rotation re-orthonormalised.

    A rotation printed with few decimals (orthonormal to `atol`) is replaced by
    the nearest rotation (`nearest_rotation`, which logs the correction).

    Raises
    ------
    ValueError
        If the shape is not (4, 4), values are not finite, the last row is not
        ``[0, 0, 0, 1]`` or the rotation part is further than `atol` from a
        rotation (a reflection, a scaling or a shear).
    """
    try:
        T = np.asarray(T, dtype=float)
    except (TypeError, ValueError, OverflowError):
        raise ValueError(f"{name} must be a 4x4 matrix of finite numbers (4 rows of 4)") from None
    if T.shape != (4, 4):
        raise ValueError(f"{name} must be a 4x4 matrix, got shape {T.shape}")
    if not np.all(np.isfinite(T)):
        raise ValueError(f"{name} contains NaN or infinite values")
    if not np.allclose(T[3], [0, 0, 0, 1], atol=atol):
        raise ValueError(f"{name} must have last row [0, 0, 0, 1], got {T[3].tolist()}")
    T = T.copy()
    T[:3, :3] = nearest_rotation(T[:3, :3], name, atol)
    return T


def invert_rigid(T) -> np.ndarray:
    """Inverse of a rigid 4x4 transform, exact (transpose of the rotation)."""
    T = np.asarray(T, dtype=float)
    R = T[:3, :3]
    return rigid(R.T, -R.T @ T[:3, 3])


def transform_points(T, points) -> np.ndarray:
    """Map points through a 4x4 homogeneous transform: ``T[:3, :3] @ p + T[:3, 3]``.

    The one place for the pivot arithmetic (where a pose puts a mesh point,
    e.g. its rotation pivot, in the world), for any affine `T`: rigid poses
    such as ``world_from_mesh`` or voxel grids such as ``mesh_from_voxel``.

    Parameters
    ----------
    T : (4, 4) or (..., 4, 4) array_like
        ``a_from_b``; a stack of transforms maps one point each.
    points : (3,) or (..., 3) array_like
        Points in b coordinates (mm); one point may go through a stack of
        transforms, several points through one transform.

    Returns
    -------
    ndarray, float64
        The points in a coordinates: shape (3,) for one point and one
        transform, (..., 3) otherwise.

    Raises
    ------
    InputError
        If `T` is not (..., 4, 4), `points` not (..., 3), or both are stacks.

    Examples
    --------
    >>> T = world_from_mesh([0, 0, 90], [1, 0, 0], "xyz")
    >>> transform_points(T, [1, 0, 0]).round(12).tolist()
    [1.0, 1.0, 0.0]
    >>> transform_points(T, [[0, 0, 0], [0, 2, 0]]).round(12).tolist()
    [[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]]
    """
    T = np.asarray(T, dtype=float)
    p = np.asarray(points, dtype=float)
    if T.ndim < 2 or T.shape[-2:] != (4, 4):
        raise InputError(f"transform_points: T must be a 4x4 matrix (or a stack of them), got shape {T.shape}")
    if p.ndim < 1 or p.shape[-1] != 3:
        raise InputError(f"transform_points: points must have shape (3,) or (N, 3), got {p.shape}")
    if p.ndim == 1:
        return T[..., :3, :3] @ p + T[..., :3, 3]
    if T.ndim != 2:
        raise InputError(f"transform_points: a stack of transforms {T.shape} maps one point, got points {p.shape}")
    return p @ T[:3, :3].T + T[:3, 3]


def world_from_mesh(rotation_deg, translation_mm, convention: str = "thesis", pivot=(0, 0, 0)):
    """4x4 pose from 6-DOF parameters, rotating about `pivot`.

    Parameters
    ----------
    rotation_deg : array_like, shape (3,)
        Angles in degrees in `convention`.
    translation_mm : array_like, shape (3,)
        Displacement of the pivot in world coordinates, mm.
    convention : str
        See the module docstring.
    pivot : array_like, shape (3,)
        Centre of rotation in mesh coordinates, mm (e.g. the mesh centroid).

    Returns
    -------
    world_from_mesh : ndarray, shape (4, 4), float64

    Examples
    --------
    >>> T = world_from_mesh([90, 0, 0], [0, 0, 10])
    >>> np.round(T @ [0, 1, 0, 1], 12)
    array([ 0.,  0., 11.,  1.])
    """
    R = rotation_from_angles(rotation_deg, convention)
    t = finite_vector(translation_mm, "translation_mm")
    c = finite_vector(pivot, "pivot")
    return rigid(R, c + t - R @ c)


def pose_parameters(world_from_mesh, convention: str = "thesis", pivot=(0, 0, 0)):
    """6-DOF parameters of a pose, inverse of `world_from_mesh`.

    Returns
    -------
    rotation_deg : ndarray, shape (3,)
    translation_mm : ndarray, shape (3,)
    """
    T = check_rigid(world_from_mesh, "world_from_mesh")
    c = finite_vector(pivot, "pivot")
    R = T[:3, :3]
    return angles_from_rotation(R, convention), T[:3, 3] - c + R @ c


def geodesic_angle_deg(R_a, R_b) -> float:
    """Angle in degrees of the rotation that takes `R_a` to `R_b`.

    This is the convention-free rotation error: it is well conditioned where
    per-axis Euler angle errors are not (near a gimbal lock).
    """
    R = np.asarray(R_a, dtype=float)[:3, :3].T @ np.asarray(R_b, dtype=float)[:3, :3]
    cos = np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)
    # arccos loses precision near 0; use the norm of the skew part there.
    sin = np.linalg.norm([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / 2.0
    return float(np.degrees(np.arctan2(sin, cos)))
