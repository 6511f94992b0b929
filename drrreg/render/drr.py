"""DRRs of bone models: the line integrals the intensity objectives compare with a radiograph.

`DRRRenderer.render` sums, per pixel, the DRR of every posed `drrreg.model.BoneModel`
(its `BoneModel.drr` kind): a volume's ray-marched line integral of
attenuation (`VolumeRenderer`), a cortical shell's two weighted path lengths,
or a uniform mesh's path length (`Renderer`, kind ``"path_length"``).  Several
bones in one DRR (radius and ulna) explain their overlap instead of leaving
it as noise.  Volumes give ``integral mu dl`` (mu in 1/mm); meshes give mm
times their relative attenuation, so bones of both kinds in one scene should
carry comparable scales (e.g. a shell's ``cortex`` in 1/mm).
"""

from __future__ import annotations

import numpy as np

from .mesh_renderer import Renderer
from .volume_renderer import VolumeRenderer

__all__ = ["DRRRenderer"]


class DRRRenderer:
    """Mesh and volume DRRs on one GL context: a mesh `Renderer` and a `VolumeRenderer` sharing its resources."""

    def __init__(self, renderer: Renderer):
        self.mesh = renderer
        self._volume = None

    @property
    def volume(self) -> VolumeRenderer:
        if self._volume is None:
            self._volume = VolumeRenderer(resources=self.mesh.resources)
        return self._volume

    def render(self, fluoroscopes, models, world_from_mesh) -> np.ndarray:
        """The summed DRR of posed models through a list of views of one image size: ``(V, h, w)`` float32.

        Parameters
        ----------
        fluoroscopes : sequence of fluoroscopes
        models : sequence of drrreg.model.BoneModel
        world_from_mesh : sequence of (4, 4) arrays, one per model
        """
        views = list(fluoroscopes)
        volumes, volume_poses, meshes, mesh_poses, weights = [], [], [], [], []
        for model, pose in zip(models, world_from_mesh, strict=True):
            if model.drr == "volume":
                volumes.append(model.volume)
                volume_poses.append(pose)
            elif model.drr == "shell":
                meshes += [model.mesh, model.inner_mesh]
                mesh_poses += [pose, pose]
                weights += [model.shell.cortex, model.shell.marrow - model.shell.cortex]
            else:
                meshes.append(model.mesh)
                mesh_poses.append(pose)
                weights.append(1.0)
        w, h = views[0].image_size_px
        out = np.zeros((len(views), h, w), np.float32)
        # The mesh renderer takes non-negative attenuations: a shell's inner surface (marrow - cortex < 0)
        # renders apart and is subtracted.
        for sign in (1.0, -1.0):
            part = [i for i, weight in enumerate(weights) if sign * weight > 0]
            if part:
                out += np.float32(sign) * self.mesh.render(views, [meshes[i] for i in part],
                                                           _poses([mesh_poses[i] for i in part]), "path_length",
                                                           [sign * weights[i] for i in part])
        if volumes:
            out += self.volume.render(views, volumes, _poses(volume_poses))
        return out


def _poses(poses: list) -> np.ndarray:
    """One model's pose as (4, 4), several as (M, 4, 4): the renderers read (1, 4, 4) as a batch of one."""
    return np.asarray(poses[0] if len(poses) == 1 else poses, dtype=float)

