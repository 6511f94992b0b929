"""Point sets of the image plane: checks, rotations and similarities.

Points are ``(N, 2)`` arrays of ``(u, v)`` pixels (see `drrreg.distortion`);
rotations go from +u toward +v.  Shared by the distortion models, the grid
detection and the synthetic calibration plates (`drrreg.synthetic`).
"""

from __future__ import annotations

import numpy as np

__all__ = ["fit_similarity", "rotate_uv", "transform_uv", "uv_points"]


def uv_points(points, name: str) -> np.ndarray:
    """``points`` as an (N, 2) float array of ``(u, v)`` pixels; ValueError naming ``name`` otherwise."""
    pts = np.asarray(points, dtype=float)
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise ValueError(f"{name} must be an (N, 2) array of (u, v) pixels, got shape {pts.shape}")
    return pts


def rotate_uv(d: np.ndarray, angle) -> np.ndarray:
    """Rotate vectors ``d`` (N, 2) by ``angle`` (scalar or (N,)) radians, from +u toward +v."""
    c, s = np.cos(angle), np.sin(angle)
    return np.column_stack([c * d[:, 0] - s * d[:, 1], s * d[:, 0] + c * d[:, 1]])


def fit_similarity(src: np.ndarray, dst: np.ndarray, scale: float | None = None) -> np.ndarray:
    """Least-squares similarity ``dst ~ a src + b`` (3x3 matrix), optionally of fixed scale.

    In complex numbers ``z = u + i v`` the similarity is ``a z + b``; the
    least-squares ``a`` is ``sum(conj(zs) zd) / sum(|zs|^2)`` over the centred
    points, and its argument is also the best rotation for a fixed scale.
    (skimage's ``SimilarityTransform`` changed its estimation API in 0.26.)
    """
    zs, zd = src @ [1, 1j], dst @ [1, 1j]
    zs_c, zd_c = zs - zs.mean(), zd - zd.mean()
    a = np.vdot(zs_c, zd_c) / np.vdot(zs_c, zs_c).real
    if scale is not None:
        a = scale * a / abs(a)
    b = zd.mean() - a * zs.mean()
    return np.array([[a.real, -a.imag, b.real], [a.imag, a.real, b.imag], [0.0, 0.0, 1.0]])


def transform_uv(matrix: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Points ``pts`` (N, 2) mapped by the 2D affine ``matrix`` (3x3, e.g. `fit_similarity`'s)."""
    return pts @ matrix[:2, :2].T + matrix[:2, 2]
