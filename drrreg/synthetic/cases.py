"""Synthetic registration cases: target images of a mesh at a known pose.

`write_case` renders a mesh at its true pose through each fluoroscope and
writes what a user would bring (a mask PNG, an outline CSV or a DRR-like grey
image per view) with a scene file whose initial pose is elsewhere, plus the
truth, so that registration can be run and scored (demo, tests, benchmarks).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from ..features import outline_contours
from ..io.files import write_json
from ..io.images import write_outline_csv
from ..io.scene import scene_dict
from ..render import beer_lambert

__all__ = ["TARGET_KINDS", "write_case"]

TARGET_KINDS = ("mask", "contour", "image")


def write_case(out_dir, mesh_path, mesh, fluoroscopes: dict, true_world_from_mesh, initial_world_from_mesh,
               renderer, target: str = "mask", mu_per_mm: float = 0.04, **settings) -> Path:
    """Write target files and ``scene.json`` for a synthetic registration case.

    Parameters
    ----------
    out_dir : path
        Created if needed.
    mesh_path : path
        The mesh file (written into the scene relative to `out_dir` when possible).
    mesh : trimesh.Trimesh
        The loaded mesh (as the scene will load it).
    fluoroscopes : dict[str, fluoroscope]
    true_world_from_mesh, initial_world_from_mesh : (4, 4) arrays
        The pose that makes the images, and the one the search starts from.
    renderer : drrreg.render.Renderer
    target : {"mask", "contour", "image"}
        Binary silhouette PNG, outline CSV (sub-pixel, from the silhouette),
        or 16-bit DRR-like image ``exp(-mu L)`` (bone dark).
    **settings
        Scene sections (search, objective, optimizer).

    Returns
    -------
    Path of the scene file.  It also holds ``"truth": {"world_from_mesh": ...}``.
    """
    if target not in TARGET_KINDS:
        raise ValueError(f"target must be one of {', '.join(TARGET_KINDS)}, got {target!r}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    targets = {}
    for name, fluoro in fluoroscopes.items():
        silhouette = renderer.render(fluoro, mesh, true_world_from_mesh, "silhouette")
        if not silhouette.any():
            raise ValueError(f"view {name!r}: the mesh at the true pose is outside the field of view")
        if target == "mask":
            cv2.imwrite(str(out / f"{name}_mask.png"), silhouette.astype(np.uint8) * 255)
            targets[name] = {"mask": f"{name}_mask.png"}
        elif target == "contour":
            pieces = outline_contours(silhouette)
            write_outline_csv(out / f"{name}_contour.csv", max(pieces, key=len))
            targets[name] = {"contour": f"{name}_contour.csv"}
        else:
            path = renderer.render(fluoro, mesh, true_world_from_mesh, "path_length")
            grey = np.round(beer_lambert(path, mu_per_mm, "dark") * 65535).astype(np.uint16)
            cv2.imwrite(str(out / f"{name}_image.png"), grey)
            targets[name] = {"image": f"{name}_image.png"}
    mesh_path = Path(mesh_path).resolve()
    try:
        mesh_ref = mesh_path.relative_to(out.resolve())
    except ValueError:
        mesh_ref = mesh_path
    doc = scene_dict(mesh_ref, fluoroscopes, initial_world_from_mesh, targets, **settings)
    doc["truth"] = {"world_from_mesh": np.asarray(true_world_from_mesh, dtype=float).tolist()}
    return write_json(out / "scene.json", doc)
