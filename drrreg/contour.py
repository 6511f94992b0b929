"""The projected occluding contour of a mesh, computed from its geometry (CPU).

A closed mesh's silhouette is bounded by its *contour edges*: the edges
between a face that faces the X-ray source and one that faces away.  Projected
through a fluoroscope they give the outline with exact sub-pixel positions, at
the cost of a few vectorised numpy operations and without rendering, which
makes the objective smooth in the pose for the local refinement (a rendered
whole-pixel silhouette makes it a staircase).

The contour also holds interior pieces (folds of the surface seen edge-on,
inside the silhouette); measured from the target outline toward the contour,
they only ever shorten distances away from the optimum and do not change it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .pose import invert_rigid

__all__ = ["ContourModel", "contour_model", "projected_contour"]


@dataclass(frozen=True, eq=False)
class ContourModel:
    """Geometry precomputed once per mesh (mesh frame, mm).

    Attributes
    ----------
    vertices : (N, 3) float64
    face_normals, face_centres : (F, 3) float64
    edges : (E, 2) int
        Vertex pairs of the edges shared by two faces.
    edge_faces : (E, 2) int
        The two faces of each edge.
    boundary_edges : (B, 2) int
        Edges of only one face (an open mesh): always part of the contour.
    """

    vertices: np.ndarray
    face_normals: np.ndarray
    face_centres: np.ndarray
    edges: np.ndarray
    edge_faces: np.ndarray
    boundary_edges: np.ndarray


def contour_model(mesh) -> ContourModel:
    """Precompute the contour geometry of a ``trimesh.Trimesh``."""
    if not hasattr(mesh, "face_adjacency"):
        raise ValueError(f"contour_model needs a trimesh.Trimesh, got {type(mesh).__name__}")
    counts = np.bincount(mesh.edges_unique_inverse, minlength=len(mesh.edges_unique))
    return ContourModel(
        vertices=np.asarray(mesh.vertices, dtype=float),
        face_normals=np.asarray(mesh.face_normals, dtype=float),
        face_centres=np.asarray(mesh.triangles_center, dtype=float),
        edges=np.asarray(mesh.face_adjacency_edges),
        edge_faces=np.asarray(mesh.face_adjacency),
        boundary_edges=np.asarray(mesh.edges_unique[counts == 1]).reshape(-1, 2),
    )


def projected_contour(model: ContourModel, fluoroscope, world_from_mesh) -> np.ndarray:
    """Contour edges of a posed mesh in pixel coordinates.

    Parameters
    ----------
    model : ContourModel
    fluoroscope : PerspectiveFluoroscope or OrthographicFluoroscope
    world_from_mesh : (4, 4) array_like

    Returns
    -------
    segments : (K, 2, 2) float64
        ``segments[k] = [[u0, v0], [u1, v1]]``; K = 0 when nothing is seen.
    """
    T = np.asarray(world_from_mesh, dtype=float)
    mesh_from_world = invert_rigid(T)
    if fluoroscope.projection == "perspective":
        source = mesh_from_world[:3, :3] @ fluoroscope.source_position_mm + mesh_from_world[:3, 3]
        towards_source = np.einsum("ij,ij->i", model.face_normals, source - model.face_centres) > 0
    else:
        towards_source = model.face_normals @ (mesh_from_world[:3, :3] @ fluoroscope.direction) < 0
    f0, f1 = model.edge_faces.T
    edges = model.edges[towards_source[f0] != towards_source[f1]]
    if len(model.boundary_edges):
        edges = np.vstack([edges, model.boundary_edges])
    P = fluoroscope.projection_matrix @ T
    ends = model.vertices[edges.ravel()] @ P[:, :3].T + P[:, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = ends[:, :2] / ends[:, 2:3]
    uv = uv.reshape(-1, 2, 2)
    return uv[np.all(np.isfinite(uv), axis=(1, 2)) & np.all(ends[:, 2].reshape(-1, 2) > 0, axis=1)]
