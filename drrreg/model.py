"""Bone models: what a registration moves and a renderer draws.

A `BoneModel` is one bone as a mesh, a CT volume, or both, in one mm frame
(the frame ``world_from_mesh`` poses move).  Its DRR (`BoneModel.drr`) is
what the intensity objectives compare with a radiograph:

``"volume"``
    The CT volume's line integral of attenuation: cortex, marrow and
    trabeculae as the CT saw them.
``"shell"``
    For a mesh alone, a cortical-shell model (`CorticalShell`): dense bone
    between the surface and an inner surface `thickness_mm` inside it, and a
    weaker marrow term inside that, i.e. the path lengths of both surfaces
    weighted ``cortex`` and ``marrow - cortex``.  Real bone is brightest
    along its edges (where rays graze the cortex), which a uniform density
    misses.
``"path_length"``
    A mesh of uniform density (the length of each ray inside the mesh).

The outline objectives need a mesh: a volume-only model makes one by
marching cubes at `mesh_threshold_per_mm` on first use.

Examples
--------
>>> import trimesh
>>> bone = BoneModel(mesh=trimesh.creation.icosphere(3, radius=10.0), shell=CorticalShell(thickness_mm=2.0))
>>> bone.drr, round(float(bone.inner_mesh.volume) / float(bone.mesh.volume), 2)
('shell', 0.51)
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
import trimesh

from .checks import plain
from .errors import InputError
from .mesh import mesh_centroid, offset_surface
from .volume import Volume, mesh_from_volume

__all__ = ["BoneModel", "CorticalShell", "DRR_KINDS"]

DRR_KINDS = ("volume", "shell", "path_length")


@dataclass(frozen=True)
class CorticalShell:
    """A mesh-only bone's density: a cortical shell around weaker marrow.

    Attributes
    ----------
    thickness_mm : float
        Cortical thickness, mm (long bones' shafts: 2-5 mm; metaphyses: ~1 mm).
    cortex : float
        Relative attenuation of cortical bone (the DRR's unit).
    marrow : float
        Relative attenuation inside the inner surface (cancellous bone and
        marrow), below `cortex`.
    """

    thickness_mm: float = 1.5
    cortex: float = 1.0
    marrow: float = 0.35

    def __post_init__(self):
        if not (np.isfinite(self.thickness_mm) and self.thickness_mm > 0):
            raise InputError(f"shell: thickness_mm must be a positive number of mm, got {plain(self.thickness_mm)}")
        if not (np.isfinite(self.cortex) and self.cortex > 0):
            raise InputError(f"shell: cortex must be a positive relative attenuation, got {plain(self.cortex)}")
        if not (np.isfinite(self.marrow) and 0 <= self.marrow <= self.cortex):
            raise InputError(f"shell: marrow must be between 0 and cortex ({self.cortex}), got {plain(self.marrow)}")


class BoneModel:
    """One bone: a mesh, a volume, or both, in the same mm frame.

    Parameters
    ----------
    mesh : trimesh.Trimesh, optional
    volume : drrreg.volume.Volume, optional
    shell : CorticalShell, optional
        Gives a mesh-only model the ``"shell"`` DRR (ignored with a volume).
    name : str
    mesh_threshold_per_mm : float, optional
        Attenuation (1/mm) of the surface made from the volume when no mesh is
        given; default: `Volume.surface_level_per_mm` (the cortex's edge).
    """

    def __init__(self, mesh: trimesh.Trimesh | None = None, volume: Volume | None = None,
                 shell: CorticalShell | None = None, name: str = "bone",
                 mesh_threshold_per_mm: float | None = None):
        if mesh is None and volume is None:
            raise InputError(f"bone {name!r}: give a mesh, a volume, or both")
        self._mesh, self.volume, self.shell, self.name = mesh, volume, shell, name
        self.mesh_threshold_per_mm = mesh_threshold_per_mm

    @property
    def drr(self) -> str:
        """The kind of DRR this model renders (one of `DRR_KINDS`)."""
        if self.volume is not None:
            return "volume"
        return "shell" if self.shell is not None else "path_length"

    @cached_property
    def mesh(self) -> trimesh.Trimesh:
        """The bone's surface: the given mesh, or one made from the volume."""
        if self._mesh is not None:
            return self._mesh
        level = self.mesh_threshold_per_mm
        return mesh_from_volume(self.volume, self.volume.surface_level_per_mm if level is None else level)

    @cached_property
    def inner_mesh(self) -> trimesh.Trimesh:
        """The shell's inner surface (`CorticalShell.thickness_mm` inside the mesh)."""
        if self.shell is None:
            raise InputError(f"bone {self.name!r} has no cortical shell")
        return offset_surface(self.mesh, -self.shell.thickness_mm)

    @cached_property
    def centroid_mm(self) -> np.ndarray:
        """Default rotation pivot: the volume's attenuation-weighted centroid, else the mesh's."""
        return self.volume.centroid_mm if self.volume is not None else mesh_centroid(self.mesh)

    def __repr__(self) -> str:
        parts = [f"mesh={len(self._mesh.faces)} faces" if self._mesh is not None else None,
                 f"volume={self.volume.shape}" if self.volume is not None else None]
        return f"BoneModel({self.name!r}, {', '.join(p for p in parts if p)}, drr={self.drr!r})"
