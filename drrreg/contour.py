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
Their winding number about a point counts the bone's source-facing layers
there: `silhouette_outline` keeps the pieces with no layer on one side, the
silhouette's exact outline, whose areas and moments (`drrreg.objectives`
``contour_iou``, ``contour_inertia``) vary smoothly with the pose.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .pose import invert_rigid, transform_points

__all__ = ["ContourModel", "SegmentRows", "contour_model", "cut_at_crossings", "cut_into_pieces", "projected_contour",
           "silhouette_outline", "winding_number"]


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
        source = transform_points(mesh_from_world, fluoroscope.source_position_mm)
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
    world = transform_points(T, points).reshape(-1, 2, 3)
    return uv[seen], world[seen]


def silhouette_outline(segments) -> np.ndarray:
    """The parts of a projected contour that bound the silhouette, oriented around it.

    Folds inside the silhouette and edges hidden behind other parts of the
    bone belong to the contour but not to the silhouette's outline.  The
    winding number of the oriented contour about a point counts the bone's
    source-facing layers there (the edges run as in their source-facing
    faces), so the outline is where it is zero on one side: the edges are cut
    where they cross each other (where an edge passes behind another part of
    the silhouette), and a piece is kept when the winding number just beside
    its middle is zero on one side only.  The outline is exact, so its area
    (``sum cross(a, b) / 2``), its moments and its overlap with another
    polygon vary continuously with the pose, where those of rendered pixels jump.

    Parameters
    ----------
    segments : (K, 2, 2) array_like
        `projected_contour` of a pose, pixels.

    Returns
    -------
    (P, 2, 2) float64
        Pieces ``[a, b]`` with the silhouette on their left, i.e. where
        ``cross(b - a, p - a) > 0``: outer boundaries run counterclockwise in
        ``(u, v)`` (signed area ``> 0``), holes clockwise.
    """
    segments = np.asarray(segments, dtype=float).reshape(-1, 2, 2)
    if len(segments) == 0:
        return segments
    pieces = cut_at_crossings(segments)[0]
    d = pieces[:, 1] - pieces[:, 0]
    # the winding number just right of a piece; just left of it, one more
    right = pieces.mean(axis=1) + 1e-6 * np.column_stack([d[:, 1], -d[:, 0]]) / np.hypot(*d.T)[:, None]
    w = winding_number(right, segments)
    keep = (w == 0) | (w == -1)
    return _closed(np.where((w[keep] == 0)[:, None, None], pieces[keep], pieces[keep][:, ::-1]))


def _closed(pieces: np.ndarray, tol_px: float = 1e-6) -> np.ndarray:
    """Pieces with each end that no piece starts from joined to the nearest start that no piece ends at.

    Where contour edges are seen exactly edge-on (a face whose normal is
    perpendicular to the rays: common in orthographic views of meshes with
    flat parts), overlapping edges run both ways and the winding number
    beside them cannot tell which bounds the silhouette; the chord across
    such a gap keeps the outline closed, and so its area and the windings
    about it well defined.
    """
    from scipy.spatial import cKDTree

    if len(pieces) == 0:
        return pieces
    starts, ends = pieces[:, 0], pieces[:, 1]
    open_end = cKDTree(starts).query(ends)[0] > tol_px
    open_start = cKDTree(ends).query(starts)[0] > tol_px
    if not np.any(open_end) or not np.any(open_start):
        return pieces
    loose_ends, loose_starts = ends[open_end], starts[open_start]
    distance, nearest = cKDTree(loose_starts).query(loose_ends)
    joins = []
    taken = np.zeros(len(loose_starts), bool)
    for k in np.argsort(distance):  # nearest pairs first, each start once
        if not taken[nearest[k]]:
            taken[nearest[k]] = True
            joins.append([loose_ends[k], loose_starts[nearest[k]]])
    return np.concatenate([pieces, np.asarray(joins, dtype=float).reshape(-1, 2, 2)])


def cut_at_crossings(segments, cutters=None, piece_px: float = 2.0) -> tuple[np.ndarray, np.ndarray]:
    """Two sets of segments (K, 2, 2) and (M, 2, 2) cut where they cross each other.

    Both are first cut into pieces of at most `piece_px`; ends shared with the
    other set, and overlaps along one line, are no crossing.  Without
    `cutters`, `segments` are cut where they cross themselves.

    Returns
    -------
    segments, cutters : (K', 2, 2), (M', 2, 2) float64
        The pieces, in the order of the segments they come from.
    """
    from scipy.spatial import cKDTree

    own = cutters is None
    segments = cut_into_pieces(segments, piece_px)[0]
    cutters = segments if own else cut_into_pieces(cutters, piece_px)[0]
    if len(segments) == 0 or len(cutters) == 0:
        return segments, cutters
    # two pieces of at most piece_px that cross have middles at most piece_px apart
    tree = cKDTree(segments.mean(axis=1))
    pairs = tree.sparse_distance_matrix(tree if own else cKDTree(cutters.mean(axis=1)), piece_px,
                                        output_type="ndarray")
    i, j = pairs["i"], pairs["j"]
    a, e = segments[i, 0], segments[i, 1] - segments[i, 0]
    c, f = cutters[j, 0], cutters[j, 1] - cutters[j, 0]
    denom = e[:, 0] * f[:, 1] - e[:, 1] * f[:, 0]
    w = c - a
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (w[:, 0] * f[:, 1] - w[:, 1] * f[:, 0]) / denom
        t = (w[:, 0] * e[:, 1] - w[:, 1] * e[:, 0]) / denom
    cross = (denom != 0) & (s > 0) & (s < 1) & (t > 0) & (t < 1)
    cut = _cut(segments, i[cross], s[cross])
    # each crossing of a self-cut set appears as (i, j) and as (j, i)
    return cut, cut if own else _cut(cutters, j[cross], t[cross])


def _cut(segments: np.ndarray, owner: np.ndarray, param: np.ndarray) -> np.ndarray:
    """Segments cut at the parameters `param` of segments `owner`, in order along each."""
    n = len(segments)
    owner = np.r_[np.arange(n), np.arange(n), owner]
    param = np.r_[np.zeros(n), np.ones(n), param]
    order = np.lexsort((param, owner))
    owner, param = owner[order], param[order]
    same = owner[:-1] == owner[1:]
    k, t0, t1 = owner[:-1][same], param[:-1][same], param[1:][same]
    a, e = segments[k, 0], segments[k, 1] - segments[k, 0]
    out = np.stack([a + t0[:, None] * e, a + t1[:, None] * e], axis=1)
    return out[np.any(out[:, 0] != out[:, 1], axis=1)]  # no empty pieces (repeated cuts, points seen edge-on)


def cut_into_pieces(segments, piece_px: float):
    """Segments (K, 2, 2) cut into equal pieces of at most `piece_px`.

    Returns
    -------
    pieces : (P, 2, 2) float64
        In order along each segment; the segments' own ends are kept exactly.
    owner : (P,) int
        The segment of each piece.
    t0, t1 : (P,) float64
        The parameters along it where the piece starts and ends, in [0, 1].
    """
    segments = np.asarray(segments, dtype=float).reshape(-1, 2, 2)
    a, e = segments[:, 0], segments[:, 1] - segments[:, 0]
    count = np.maximum(1, np.ceil(np.hypot(*e.T) / piece_px)).astype(int)
    owner = np.repeat(np.arange(len(segments)), count)
    k = np.arange(len(owner)) - np.repeat(np.cumsum(count) - count, count)
    t0, t1 = k / count[owner], (k + 1) / count[owner]
    start = a[owner] + t0[:, None] * e[owner]
    end = np.where((k == count[owner] - 1)[:, None], segments[owner, 1], a[owner] + t1[:, None] * e[owner])
    return np.stack([start, end], axis=1), owner, t0, t1


def winding_number(points, segments) -> np.ndarray:
    """Winding numbers of oriented segments (K, 2, 2) about points (N, 2); see `SegmentRows`."""
    return SegmentRows(segments).winding(points)


class SegmentRows:
    """Oriented segments bucketed by the pixel rows they cross, for winding numbers.

    The winding number about a point counts the segments that cross the ray
    from it towards +u, upwards (+v) as +1 and downwards as -1, so that
    counterclockwise loops in ``(u, v)`` (positive signed area) count +1.
    Each point meets only the segments of its pixel row; horizontal segments
    cross no ray and are left out.  Build once for segments that are tested
    against many sets of points (a target outline).
    """

    def __init__(self, segments):
        segments = np.asarray(segments, dtype=float).reshape(-1, 2, 2)
        segments = segments[segments[:, 0, 1] != segments[:, 1, 1]]
        self.a, self.b = segments[:, 0], segments[:, 1]
        self.slope = (self.b[:, 0] - self.a[:, 0]) / (self.b[:, 1] - self.a[:, 1])
        if len(segments) == 0:
            self.first_row, self.start, self.entries = 0, np.zeros(1, int), np.zeros(0, int)
            return
        v0, v1 = np.minimum(self.a[:, 1], self.b[:, 1]), np.maximum(self.a[:, 1], self.b[:, 1])
        low, high = np.floor(v0).astype(int), np.floor(v1).astype(int)
        self.first_row = int(low.min())
        rows = high - low + 1
        owner = np.repeat(np.arange(len(segments)), rows)
        row = np.repeat(low - self.first_row, rows) + np.arange(rows.sum()) - np.repeat(np.cumsum(rows) - rows, rows)
        order = np.argsort(row, kind="stable")
        self.entries = owner[order]
        self.start = np.searchsorted(row[order], np.arange(high.max() - self.first_row + 2))

    def winding(self, points) -> np.ndarray:
        """Winding numbers about points (N, 2), int."""
        points = np.asarray(points, dtype=float).reshape(-1, 2)
        out = np.zeros(len(points), dtype=int)
        row = np.floor(points[:, 1]).astype(int) - self.first_row
        inside = (row >= 0) & (row < len(self.start) - 1)
        if not np.any(inside):
            return out
        pts, row = points[inside], row[inside]
        first, count = self.start[row], self.start[row + 1] - self.start[row]
        width = int(count.max())
        if width == 0:
            return out
        slot = np.arange(width)
        valid = slot < count[:, None]
        seg = self.entries[np.minimum(first[:, None] + slot, len(self.entries) - 1)]
        av, bv = self.a[seg, 1], self.b[seg, 1]
        u, v = pts[:, :1], pts[:, 1:]
        ahead = valid & (self.a[seg, 0] + (v - av) * self.slope[seg] > u)
        up = (av <= v) & (bv > v)
        down = (bv <= v) & (av > v)
        out[inside] = np.count_nonzero(ahead & up, axis=1) - np.count_nonzero(ahead & down, axis=1)
        return out
