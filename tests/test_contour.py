"""The projected occluding contour (drrreg.contour) and the residuals built on it."""

import numpy as np
import pytest
import trimesh

from drrreg import objectives as O
from drrreg.targets import make_target
from drrreg.contour import (
    SegmentRows,
    contour_model,
    cut_at_crossings,
    projected_contour,
    silhouette_outline,
    winding_number,
)
from drrreg.errors import GeometryError
from drrreg.fluoroscope import PerspectiveFluoroscope, biplane, orthographic_views, pixel_jacobian
from drrreg.pose import rigid, world_from_mesh

VIEWS = {**biplane(1000.0, 700.0, 0.5, (512, 512), 90.0), **orthographic_views(("XZ", "YZ"), 0.5, (512, 512))}
# pixels large enough for the whole humerus to be in view
WHOLE = {**biplane(1000.0, 700.0, 1.5, (512, 512), 90.0), **orthographic_views(("XZ", "YZ"), 1.5, (512, 512))}


def shoelace(segments):
    a, b = segments[:, 0], segments[:, 1]
    return 0.5 * float(np.sum(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]))


@pytest.mark.parametrize("view", sorted(VIEWS))
def test_sphere_contour_is_its_analytic_silhouette_and_consistently_oriented(view):
    fluoro = VIEWS[view]
    sphere = trimesh.creation.icosphere(5, radius=20.0)
    segments = projected_contour(contour_model(sphere), fluoro, rigid(np.eye(3), [3.0, -2.0, 1.0]))
    centre = fluoro.project([[3.0, -2.0, 1.0]])[0]
    if fluoro.projection == "perspective":
        sod = float(fluoro.source_to_object_mm([[3.0, -2.0, 1.0]])[0])
        radius = fluoro.source_to_image_mm * 20.0 / np.sqrt(sod ** 2 - 400.0) / 0.5
    else:
        radius = 20.0 / 0.5
    r = np.linalg.norm(segments.reshape(-1, 2) - centre, axis=1)
    assert np.all(np.abs(r / radius - 1) < 2e-3)  # vertices of the 5k-face sphere, near the true circle
    # every edge runs the same way round: the signed area is the whole disc (clockwise in u, v)
    assert shoelace(segments) == pytest.approx(-np.pi * radius ** 2, rel=2e-3)


def test_holes_run_the_other_way():
    torus = trimesh.creation.torus(major_radius=30.0, minor_radius=8.0, major_sections=96, minor_sections=48)
    # seen along its axis (the XZ view looks along world y): an annulus between radii 22 and 38 mm
    segments = projected_contour(contour_model(torus), VIEWS["XZ"], rigid(trimesh.transformations.rotation_matrix(
        np.pi / 2, [1, 0, 0])[:3, :3], [0, 0, 0]))
    annulus = np.pi * (38.0 ** 2 - 22.0 ** 2) / 0.25
    assert shoelace(segments) == pytest.approx(-annulus, rel=0.01)


def test_world_points_project_onto_the_segments(humerus):
    model = contour_model(humerus)
    pose = world_from_mesh([10, -20, 5], [2, -3, 4], "thesis", humerus.centroid)
    for fluoro in VIEWS.values():
        segments, ends = projected_contour(model, fluoro, pose, world_points=True)
        assert ends.shape == (len(segments), 2, 3)
        np.testing.assert_allclose(fluoro.project(ends.reshape(-1, 3)), segments.reshape(-1, 2), atol=1e-9)


def test_contour_bounds_the_rendered_silhouette(renderer, humerus):
    pose = world_from_mesh([10, -20, 5], [2, -3, 4], "thesis", humerus.centroid)
    model = contour_model(humerus)
    for fluoro in VIEWS.values():
        mask = renderer.render(fluoro, humerus, pose, "silhouette")
        target = make_target(fluoro.image_size_px, mask=mask)
        # the rendered outline lies on the contour to within the pixel staircase
        assert O.contour_distance(target, projected_contour(model, fluoro, pose)) < 0.15


def test_open_mesh_boundary_edges_are_part_of_the_contour():
    sphere = trimesh.creation.icosphere(4, radius=20.0)
    bowl = sphere.submesh([sphere.triangles_center[:, 2] < 0], append=True)  # open along its rim at z = 0
    assert not bowl.is_watertight
    model = contour_model(bowl)
    rim = np.unique(model.boundary_edges)
    assert len(rim) > 20 and np.all(np.abs(bowl.vertices[rim, 2]) < 3.0)  # near the cut
    segments = projected_contour(model, VIEWS["A"], np.eye(4))
    ends = segments.reshape(-1, 2)
    for uv in VIEWS["A"].project(bowl.vertices[rim]):
        assert np.min(np.linalg.norm(ends - uv, axis=1)) < 1e-9


@pytest.mark.parametrize("view", ["A", "XZ"])
def test_pixel_jacobian_matches_finite_differences(view):
    fluoro = VIEWS[view]
    pts = np.array([[10.0, -20.0, 30.0], [-40.0, 5.0, 12.0]])
    jac = pixel_jacobian(fluoro, pts)
    numeric = np.stack([(fluoro.project(pts + e) - fluoro.project(pts - e)) / 2e-4 for e in 1e-4 * np.eye(3)], -1)
    np.testing.assert_allclose(jac, numeric, rtol=1e-6, atol=1e-9)


def square_target(size=64):
    mask = np.zeros((size, size), bool)
    mask[16:48, 16:48] = True
    return make_target((size, size), mask=mask)


def square_contour(shift=(0.0, 0.0), half=16.0, centre=31.5):
    """A clockwise square in (u, v) (the orientation of projected contours), cut in 1 px edges."""
    c = np.array([centre, centre]) + shift
    corners = c + half * np.array([[-1, -1], [-1, 1], [1, 1], [1, -1]])
    pts = np.concatenate([np.linspace(corners[i], corners[(i + 1) % 4], 33)[:-1] for i in range(4)])
    return np.stack([pts, np.roll(pts, -1, axis=0)], axis=1)


@pytest.mark.parametrize("loss", ["squared", "huber", "truncated"])
def test_contour_residuals_sum_to_the_objective(loss):
    target = square_target()
    contour = square_contour((0.7, -0.4))
    f, index, t, df_dc = O.contour_residuals(target, contour, loss=loss, scale_px=0.5)
    assert float(f @ f) == pytest.approx(O.contour_distance(target, contour, loss=loss, scale_px=0.5), rel=1e-12)
    assert np.all((t >= 0) & (t <= 1)) and index.max() < len(contour)


def test_a_bone_behind_the_source_has_no_residuals_and_says_so_by_type():
    fluoro = PerspectiveFluoroscope(1000.0, 1.0, (64, 64))  # source at the origin, looking along +z
    model = contour_model(trimesh.creation.icosphere(2, 10.0))
    in_front = projected_contour(model, fluoro, rigid(np.eye(3), [0.0, 0.0, 200.0]))
    behind = projected_contour(model, fluoro, rigid(np.eye(3), [0.0, 0.0, -200.0]))
    assert len(in_front) > 0 and len(behind) == 0
    with pytest.raises(GeometryError, match="in front of the source"):
        O.contour_residuals(square_target(), behind)


def test_contour_residuals_are_signed_and_their_derivative_is_the_motion_of_the_contour():
    target = square_target()
    inside, outside = (O.contour_residuals(target, square_contour(half=16.0 + s))[0] for s in (0.3, -0.3))
    assert np.all(inside < 0) or np.all(inside > 0)  # one sign when the contour is larger than the target ...
    assert np.sign(inside[0]) == -np.sign(outside[0])  # ... the other when smaller: f is smooth across 0
    contour = square_contour((0.3, -0.2))
    f, index, t, df_dc = O.contour_residuals(target, contour)
    for shift in np.eye(2):
        moved = O.contour_residuals(target, contour + 1e-6 * shift)[0]
        np.testing.assert_allclose((moved - f) / 1e-6, df_dc @ shift, atol=1e-5)


def test_contour_residuals_refuse_an_empty_contour():
    with pytest.raises(ValueError, match="empty"):
        O.contour_residuals(square_target(), np.zeros((0, 2, 2)))


def square(lo=0.0, hi=10.0, ccw=True):
    pts = np.array([[lo, lo], [hi, lo], [hi, hi], [lo, hi]])
    if not ccw:
        pts = pts[::-1]
    return np.stack([pts, np.roll(pts, -1, axis=0)], axis=1)


def test_winding_number_counts_loops_with_their_orientation():
    pts = [[5, 5], [15, 5], [5, 10.0 - 1e-9], [-1, 5]]
    np.testing.assert_array_equal(winding_number(pts, square()), [1, 0, 1, 0])
    np.testing.assert_array_equal(winding_number(pts, square(ccw=False)), [-1, 0, -1, 0])
    nested = np.concatenate([square(), square(2, 8)])  # two counterclockwise loops: two layers
    np.testing.assert_array_equal(winding_number([[5, 5], [1, 1]], nested), [2, 1])
    rows = SegmentRows(nested)  # built once, tested many times
    np.testing.assert_array_equal(rows.winding([[5, 5], [1, 1], [5, -3]]), [2, 1, 0])


def test_cut_at_crossings_splits_both_sets_where_they_cross():
    a = np.array([[[0.0, 0.0], [4.0, 4.0]]])
    b = np.array([[[0.0, 4.0], [4.0, 0.0]], [[4.0, 4.0], [6.0, 4.0]]])  # crosses at (2, 2); shares (4, 4)
    cut_a, cut_b = cut_at_crossings(a, b, piece_px=10.0)
    np.testing.assert_allclose(cut_a, [[[0, 0], [2, 2]], [[2, 2], [4, 4]]])
    np.testing.assert_allclose(cut_b, [[[0, 4], [2, 2]], [[2, 2], [4, 0]], [[4, 4], [6, 4]]])
    pieces = cut_at_crossings(a, b, piece_px=1.0)[0]  # also cut into pieces of at most 1 px
    assert np.all(np.hypot(*(pieces[:, 1] - pieces[:, 0]).T) <= 1.0 + 1e-12)
    assert np.isclose(np.hypot(*(pieces[:, 1] - pieces[:, 0]).T).sum(), np.hypot(4, 4))


def test_silhouette_outline_drops_folds_and_hidden_edges_and_closes_around_the_silhouette(renderer, humerus):
    pose = world_from_mesh([10, -20, 5], [2, -3, 4], "thesis", humerus.centroid)
    model = contour_model(humerus)
    for fluoro in WHOLE.values():
        segments = projected_contour(model, fluoro, pose)
        outline = silhouette_outline(segments)
        coverage = renderer.render(fluoro, humerus, pose, "coverage")
        # its area is the silhouette's (counterclockwise: positive), to within the multisampled pixels' noise
        assert shoelace(outline) == pytest.approx(float(coverage.sum()), rel=2e-3)
        # closed: every piece's end starts another piece
        gaps = np.min(np.linalg.norm(outline[:, 1][:, None] - outline[None, :, 0], axis=2), axis=1)
        assert gaps.max() < 1e-6
        # it runs along the rendered silhouette's edge, and the contour's interior folds are gone
        target = make_target(fluoro.image_size_px, mask=coverage)
        assert O.contour_distance(target, outline) < 0.05
        assert len(outline) < len(cut_at_crossings(segments)[0])
        # the silhouette is on the left of every piece
        d = outline[:, 1] - outline[:, 0]
        left = outline.mean(axis=1) + 0.7 * np.column_stack([-d[:, 1], d[:, 0]]) / np.hypot(*d.T)[:, None]
        rows, cols = np.clip(np.rint(left[:, 1]).astype(int), 0, 511), np.clip(np.rint(left[:, 0]).astype(int), 0, 511)
        assert coverage[rows, cols].mean() > 0.9


def test_silhouette_outline_area_is_smooth_in_the_pose(humerus):
    model = contour_model(humerus)
    areas = [shoelace(silhouette_outline(projected_contour(
        model, WHOLE["XZ"], world_from_mesh([10, -20, 5 + a], [0, 0, 0], "thesis", humerus.centroid))))
        for a in np.linspace(0, 0.05, 11)]
    second = np.diff(areas, 2)  # a rendered silhouette's area jumps by whole pixels; this one is smooth
    assert np.abs(second).max() < 1e-3 and np.ptp(areas) > 0.3
