"""CT volumes as bone models.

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
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Volume"]


@dataclass(frozen=True, eq=False)
class Volume:
    """A CT volume in a bone model's mm frame.

    Parameters
    ----------
    attenuation_per_mm : (nk, nj, ni) ndarray
        Linear attenuation, 1/mm, float32, indexed ``[k, j, i]``.
    mesh_from_voxel : (4, 4) ndarray
        Voxel indices ``(i, j, k, 1)`` -> mm in the model frame (voxel centres).
    name : str
        A label for messages and outputs.
    """

    attenuation_per_mm: np.ndarray
    mesh_from_voxel: np.ndarray
    name: str = "volume"
