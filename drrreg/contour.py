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

Each edge is oriented as it runs in its source-facing face, so the projected
contour is a set of consistently oriented curves around the silhouette: the
sign of a point's cross product with the nearest edge tells its side, and
signed distances to the contour vary smoothly as it moves across a point.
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
        Vertex pairs of the edges shared by two faces, in the order they run
        in the first face of `edge_faces`.
    edge_faces : (E, 2) int
        The two faces of each edge.
    boundary_edges : (B, 2) int
        Edges of only one face (an open mesh), in that face's order: always
        part of the contour.
    boundary_faces : (B,) int
        The face of each boundary edge.
    """

    vertices: np.ndarray
    face_normals: np.ndarray
    face_centres: np.ndarray
    edges: np.ndarray
    edge_faces: np.ndarray
    boundary_edges: np.ndarray
    boundary_faces: np.ndarray


def contour_model(mesh) -> ContourModel:
    """Precompute the contour geometry of a ``trimesh.Trimesh``."""
    if not hasattr(mesh, "face_adjacency"):
        raise ValueError(f"contour_model needs a trimesh.Trimesh, got {type(mesh).__name__}")
    faces = np.asarray(mesh.faces)
    edges = np.asarray(mesh.face_adjacency_edges).reshape(-1, 2)
    edge_faces = np.asarray(mesh.face_adjacency).reshape(-1, 2)
    first = faces[edge_faces[:, 0]]
    after_a = first[np.arange(len(first)), (np.argmax(first == edges[:, :1], axis=1) + 1) % 3]
    edges = np.where((after_a == edges[:, 1])[:, None], edges, edges[:, ::-1])
    # mesh.edges are the faces' directed edges, three per face in winding order
    counts = np.bincount(mesh.edges_unique_inverse, minlength=len(mesh.edges_unique))
    boundary = np.flatnonzero(counts[mesh.edges_unique_inverse] == 1)
    return ContourModel(
        vertices=np.asarray(mesh.vertices, dtype=float),
        face_normals=np.asarray(mesh.face_normals, dtype=float),
        face_centres=np.asarray(mesh.triangles_center, dtype=float),
        edges=edges,
        edge_faces=edge_faces,
        boundary_edges=np.asarray(mesh.edges)[boundary].reshape(-1, 2),
        boundary_faces=boundary // 3,
    )


def projected_contour(model: ContourModel, fluoroscope, world_from_mesh, world_points: bool = False):
    """Contour edges of a posed mesh in pixel coordinates.

    Parameters
    ----------
    model : ContourModel
    fluoroscope : PerspectiveFluoroscope or OrthographicFluoroscope
    world_from_mesh : (4, 4) array_like
    world_points : bool
        Also return the edges' ends in world coordinates.

    Returns
    -------
    segments : (K, 2, 2) float64
        ``segments[k] = [[u0, v0], [u1, v1]]``, each edge oriented as it runs
        in its source-facing face; K = 0 when nothing is seen.
    ends_world_mm : (K, 2, 3) float64
        Only with `world_points`: the same ends in world coordinates.
    """
    T = np.asarray(world_from_mesh, dtype=float)
    mesh_from_world = invert_rigid(T)
    if fluoroscope.projection == "perspective":
        source = mesh_from_world[:3, :3] @ fluoroscope.source_position_mm + mesh_from_world[:3, 3]
        towards_source = np.einsum("ij,ij->i", model.face_normals, source - model.face_centres) > 0
    else:
        towards_source = model.face_normals @ (mesh_from_world[:3, :3] @ fluoroscope.direction) < 0
    f0, f1 = model.edge_faces.T
    on_contour = towards_source[f0] != towards_source[f1]
    # reversed where the source-facing face is the second one (it runs the edge the other way)
    edges = np.where(towards_source[f0][on_contour, None], model.edges[on_contour], model.edges[on_contour, ::-1])
    if len(model.boundary_edges):
        front = towards_source[model.boundary_faces][:, None]
        edges = np.vstack([edges, np.where(front, model.boundary_edges, model.boundary_edges[:, ::-1])])
    P = fluoroscope.projection_matrix @ T
    points = model.vertices[edges.ravel()]
    ends = points @ P[:, :3].T + P[:, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = ends[:, :2] / ends[:, 2:3]
    uv = uv.reshape(-1, 2, 2)
    seen = np.all(np.isfinite(uv), axis=(1, 2)) & np.all(ends[:, 2].reshape(-1, 2) > 0, axis=1)
    if not world_points:
        return uv[seen]
    world = (points @ T[:3, :3].T + T[:3, 3]).reshape(-1, 2, 3)
    return uv[seen], world[seen]
