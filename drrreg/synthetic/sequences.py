"""Synthetic tracking sequences: per-frame masks of bones moving along known poses.

`write_synthetic_sequence` renders each bone at every true pose through each
fluoroscope and writes the frames with a sequence file (the format of
`drrreg.track`) that holds the truth, so that tracking can be run and scored
(tests, benchmarks).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from ..io.files import write_json

__all__ = ["write_synthetic_sequence"]


def write_synthetic_sequence(out_dir, fluoroscopes: dict, meshes: dict, true_poses: dict, renderer,
                             initial_poses: dict | None = None, frame_type: str = "mask", frames=None,
                             **sections) -> Path:
    """Write per-frame masks and ``sequence.json`` of bones moving along known poses.

    Parameters
    ----------
    out_dir : path
        Created; masks go to ``VIEW/BONE_NNNNN.png``.
    fluoroscopes : dict[str, fluoroscope]
    meshes : dict[str, (path, trimesh.Trimesh)]
        Per bone, the mesh file (referenced relative to `out_dir` when
        possible) and the loaded mesh that renders the masks.
    true_poses : dict[str, (F, 4, 4) array]
        Per bone, the pose of every frame.
    renderer : drrreg.render.Renderer
    initial_poses : dict[str, (4, 4) array], optional
        The sequence's initial pose per bone (default: the first true pose).
    frame_type : {"mask", "soft_mask"}
        Binary silhouettes, or the multisampled coverage as 8-bit soft masks
        (the edges' partial pixels graded, as a probability map's).
    frames : sequence of int, optional
        The frame numbers of the poses (in the file names): 0, 1, ... by default.
    **sections
        Further sections of the file (tracking, search, objective, optimizer).

    Returns
    -------
    Path of the sequence file; its "truth" section holds the true poses,
    ``{BONE: {"frames": [...], "world_from_mesh": [...]}}``.
    """
    kinds = {"mask": "silhouette", "soft_mask": "coverage"}
    if frame_type not in kinds:
        raise ValueError(f"frame_type must be 'mask' or 'soft_mask', got {frame_type!r}")
    kind = kinds[frame_type]
    out = Path(out_dir)
    initial_poses = initial_poses or {}
    bones, patterns, numbers = [], {view: {} for view in fluoroscopes}, {}
    for name, (mesh_path, mesh) in meshes.items():
        poses = np.asarray(true_poses[name], dtype=float)
        numbers[name] = list(range(len(poses))) if frames is None else [int(k) for k in frames]
        if len(numbers[name]) != len(poses):
            raise ValueError(f"{len(numbers[name])} frame numbers for {len(poses)} poses of {name!r}")
        for view, fluoro in fluoroscopes.items():
            (out / view).mkdir(parents=True, exist_ok=True)
            for k, mask in zip(numbers[name], renderer.render(fluoro, mesh, poses, kind)):
                if not cv2.imwrite(str(out / view / f"{name}_{k:05d}.png"), np.rint(mask * 255.0).astype(np.uint8)):
                    raise OSError(f"cannot write {out / view / f'{name}_{k:05d}.png'}")
            patterns[view][name] = f"{view}/{name}_*.png"
        mesh_path = Path(mesh_path).resolve()
        try:
            mesh_ref = mesh_path.relative_to(out.resolve())
        except ValueError:
            mesh_ref = mesh_path
        initial = initial_poses.get(name, poses[0])
        bones.append({"name": name, "mesh": str(mesh_ref), "initial_pose": {"world_from_mesh": initial}})
    views = [{"name": view, "fluoroscope": f.to_dict(),
              "frames": patterns[view] if len(meshes) > 1 else next(iter(patterns[view].values()))}
             for view, f in fluoroscopes.items()]
    truth = {name: {"frames": numbers[name], "world_from_mesh": np.asarray(true_poses[name], dtype=float)}
             for name in meshes}
    return write_json(out / "sequence.json", {"bones": bones, "views": views, "frame_type": frame_type, **sections,
                                               "truth": truth})
