"""Tests of drrreg.fluoroscope against the documented camera convention."""

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import drrreg.pose
from drrreg.fluoroscope import (
    OrthographicFluoroscope,
    PerspectiveFluoroscope,
    biplane,
    fluoroscope_from_dict,
    orthographic_views,
    single_plane,
    world_from_source_looking_at,
)
from drrreg.pose import invert_rigid, rigid


def random_rigid(rng, max_t=500.0):
    return rigid(Rotation.random(random_state=int(rng.integers(1 << 31))).as_matrix(), rng.uniform(-max_t, max_t, 3))


def to_world(T, pts):
    return pts @ T[:3, :3].T + T[:3, 3]


@pytest.fixture
def rng():
    return np.random.default_rng(20240611)


@pytest.fixture
def persp(rng):
    """Non-centred principal point, non-square pixels, arbitrary pose."""
    return PerspectiveFluoroscope(
        source_to_image_mm=1100.0, pixel_spacing_mm=(0.3, 0.45), image_size_px=(640, 480),
        principal_point_px=(301.25, 260.75), world_from_source=random_rigid(rng))


# --- perspective projection ---------------------------------------------------
def test_perspective_projects_to_analytic_pixels(persp, rng):
    fx, fy = 1100.0 / 0.3, 1100.0 / 0.45
    cx, cy = 301.25, 260.75
    assert persp.focal_length_px == pytest.approx((fx, fy), rel=1e-15)
    src = np.column_stack([rng.uniform(-80, 80, 500), rng.uniform(-60, 60, 500), rng.uniform(300, 1000, 500)])
    uv = persp.project(to_world(persp.world_from_source, src))
    x, y, z = src.T
    np.testing.assert_allclose(uv[:, 0], fx * x / z + cx, atol=1e-6, rtol=0)
    np.testing.assert_allclose(uv[:, 1], fy * y / z + cy, atol=1e-6, rtol=0)
    # The same through the projection matrix P = K [R | t].
    homog = np.column_stack([to_world(persp.world_from_source, src), np.ones(len(src))]) @ persp.projection_matrix.T
    np.testing.assert_allclose(homog[:, :2] / homog[:, 2:], uv, atol=1e-6, rtol=0)
    # Depth is the distance from the source; source_to_object the z along the central ray.
    np.testing.assert_allclose(persp.depth(to_world(persp.world_from_source, src)), np.linalg.norm(src, axis=1),
                               rtol=1e-12)
    np.testing.assert_allclose(persp.source_to_object_mm(to_world(persp.world_from_source, src)), z, rtol=1e-12)
    np.testing.assert_allclose(persp.source_position_mm, persp.world_from_source[:3, 3])


def test_perspective_skew(rng):
    f = PerspectiveFluoroscope(1000.0, (0.25, 0.2), (300, 200), (140.0, 110.0), random_rigid(rng), skew_px=3.5)
    src = np.column_stack([rng.uniform(-30, 30, 100), rng.uniform(-30, 30, 100), rng.uniform(500, 900, 100)])
    uv = f.project(to_world(f.world_from_source, src))
    x, y, z = src.T
    np.testing.assert_allclose(uv[:, 0], 4000.0 * x / z + 3.5 * y / z + 140.0, atol=1e-6, rtol=0)
    np.testing.assert_allclose(uv[:, 1], 5000.0 * y / z + 110.0, atol=1e-6, rtol=0)


def test_behind_the_source_is_nan():
    f = PerspectiveFluoroscope(1000.0, 0.5, (64, 64))
    uv = f.project([[0.0, 0.0, -100.0], [0.0, 0.0, 0.0], [1.0, 1.0, 100.0]])
    assert np.all(np.isnan(uv[:2])) and np.all(np.isfinite(uv[2]))


def test_default_principal_point_and_axes():
    f = PerspectiveFluoroscope(1000.0, 0.5, (512, 300))
    assert f.principal_point_px == ((512 - 1) / 2, (300 - 1) / 2)
    o = OrthographicFluoroscope(0.5, (101, 40))
    assert o.principal_point_px == (50.0, 19.5)
    # The central ray's foot is the principal point; +x goes right (u), +y down (v).
    np.testing.assert_allclose(f.project([[0, 0, 700.0]]), [[255.5, 149.5]], atol=1e-12)
    du, dv = (f.project([[1.0, 2.0, 700.0]]) - f.project([[0, 0, 700.0]]))[0]
    assert du > 0 and dv > 0


def test_magnification(rng):
    f = PerspectiveFluoroscope(1000.0, 0.25, (1024, 1024), world_from_source=random_rigid(rng))
    for sod in (400.0, 700.0, 950.0):
        assert f.magnification(sod) == pytest.approx(1000.0 / sod, rel=1e-15)
        # An object of 10 mm across at SOD spans 10 * SID / SOD mm on the detector.
        pts = to_world(f.world_from_source, np.array([[-5.0, 0, sod], [5.0, 0, sod]]))
        span_px = np.diff(f.project(pts)[:, 0])[0]
        assert span_px * 0.25 == pytest.approx(10.0 * f.magnification(sod), rel=1e-12)
    np.testing.assert_allclose(f.magnification([500.0, 250.0]), [2.0, 4.0])
    with pytest.raises(ValueError):
        f.magnification(0.0)


# --- orthographic -------------------------------------------------------------
def test_orthographic_projects_to_analytic_pixels(rng):
    T = random_rigid(rng)
    o = OrthographicFluoroscope((0.4, 0.7), (200, 150), T, principal_point_px=(90.5, 80.25))
    det = rng.uniform(-50, 50, size=(300, 3))
    world = to_world(T, det)
    uv = o.project(world)
    np.testing.assert_allclose(uv[:, 0], det[:, 0] / 0.4 + 90.5, atol=1e-6, rtol=0)
    np.testing.assert_allclose(uv[:, 1], det[:, 1] / 0.7 + 80.25, atol=1e-6, rtol=0)
    np.testing.assert_allclose(o.depth(world), det[:, 2], atol=1e-9)
    np.testing.assert_allclose(o.direction, T[:3, 2], atol=1e-15)
    P = o.projection_matrix
    assert P.shape == (3, 4)
    np.testing.assert_allclose(P[2], [0, 0, 0, 1])
    np.testing.assert_allclose(np.column_stack([world, np.ones(len(world))]) @ P[:2].T, uv, atol=1e-9)


# --- projection matrices ------------------------------------------------------
def _normalised(P):
    return P / np.linalg.norm(P)


@pytest.mark.parametrize("scale", [1.0, 3.7e-4, -1.0, -250.0])
@pytest.mark.parametrize("skew", [0.0, 2.5])
def test_projection_matrix_round_trip(rng, scale, skew):
    for _ in range(10):
        K = np.array([[rng.uniform(2000, 5000), skew, rng.uniform(100, 400)],
                      [0.0, rng.uniform(2000, 5000), rng.uniform(100, 400)],
                      [0.0, 0.0, 1.0]])
        source_from_world = invert_rigid(random_rigid(rng))
        P = K @ source_from_world[:3]
        f = PerspectiveFluoroscope.from_projection_matrix(scale * P, (512, 480), pixel_spacing_mm=0.3)
        np.testing.assert_allclose(_normalised(f.projection_matrix), _normalised(P), rtol=0, atol=1e-9)
        np.testing.assert_allclose(f.pixel_from_camera, K, rtol=0, atol=1e-9 * np.linalg.norm(K))
        np.testing.assert_allclose(f.source_from_world, source_from_world, rtol=0, atol=1e-9 * 500)
        assert f.source_to_image_mm == pytest.approx(K[0, 0] * 0.3, rel=1e-9)
        assert f.pixel_spacing_mm[1] == pytest.approx(K[0, 0] * 0.3 / K[1, 1], rel=1e-9)
        assert f.skew_px == pytest.approx(skew, abs=1e-9 * K[0, 0])
        # Recompose from the fluoroscope's own matrix: exact round trip.
        g = PerspectiveFluoroscope.from_projection_matrix(f.projection_matrix, f.image_size_px, 0.3)
        np.testing.assert_allclose(g.projection_matrix, f.projection_matrix, rtol=1e-9, atol=1e-9)


def test_projection_matrix_of_a_fluoroscope_round_trips(persp):
    f = PerspectiveFluoroscope.from_projection_matrix(persp.projection_matrix, persp.image_size_px, 0.3)
    assert f.source_to_image_mm == pytest.approx(1100.0, rel=1e-9)
    np.testing.assert_allclose(f.pixel_spacing_mm, (0.3, 0.45), rtol=1e-9)
    np.testing.assert_allclose(f.principal_point_px, (301.25, 260.75), rtol=1e-9)
    np.testing.assert_allclose(f.world_from_source, persp.world_from_source, atol=1e-8)
    assert abs(f.skew_px) < 1e-9


@pytest.mark.parametrize("P", [
    np.zeros((3, 4)),
    np.array([[1.0, 0, 0, 0], [0, 1.0, 0, 0], [0, 0, 0, 1.0]]),  # affine camera: singular left block
    np.array([[1.0, 2.0, 3.0, 0], [2.0, 4.0, 6.0, 1.0], [0, 0, 1.0, 5.0]]),  # rank-2 left block
])
def test_singular_projection_matrix(P):
    with pytest.raises(ValueError, match="degenerate.*singular"):
        PerspectiveFluoroscope.from_projection_matrix(P, (64, 64))


@pytest.mark.parametrize("P", [np.eye(3), np.ones((3, 4)) * np.nan, np.ones((4, 4))])
def test_bad_projection_matrix(P):
    with pytest.raises(ValueError, match="3x4"):
        PerspectiveFluoroscope.from_projection_matrix(P, (64, 64))


# --- rays -----------------------------------------------------------------------
def _check_rays_hit_their_pixels(f, uv_expected, origins, directions):
    assert origins.shape == directions.shape == (len(uv_expected), 3)
    np.testing.assert_allclose(np.linalg.norm(directions, axis=1), 1.0, rtol=1e-12)
    for s in (50.0, 400.0, 900.0):
        np.testing.assert_allclose(f.project(origins + s * directions), uv_expected, atol=1e-9, rtol=0)


def test_perspective_rays_pass_through_their_pixels(persp, rng):
    origins, directions = persp.rays()
    w, h = persp.image_size_px
    v, u = np.mgrid[0:h, 0:w]
    uv = np.column_stack([u.ravel(), v.ravel()]).astype(float)  # row-major pixel centres
    _check_rays_hit_their_pixels(persp, uv, origins, directions)
    np.testing.assert_allclose(origins, np.broadcast_to(persp.source_position_mm, origins.shape))
    # Rays go forward (+z of the source frame).
    assert np.all(directions @ persp.world_from_source[:3, 2] > 0)
    # Explicit sub-pixel positions.
    uv = rng.uniform(-0.5, 639.5, size=(200, 2))
    _check_rays_hit_their_pixels(persp, uv, *persp.rays(uv))


def test_perspective_rays_with_skew(rng):
    f = PerspectiveFluoroscope(1000.0, (0.25, 0.2), (30, 20), (14.0, 11.0), random_rigid(rng), skew_px=3.5)
    o, d = f.rays()
    v, u = np.mgrid[0:20, 0:30]
    _check_rays_hit_their_pixels(f, np.column_stack([u.ravel(), v.ravel()]).astype(float), o, d)


def test_orthographic_rays_pass_through_their_pixels(rng):
    o = OrthographicFluoroscope((0.4, 0.7), (50, 30), random_rigid(rng), (20.5, 10.0))
    origins, directions = o.rays()
    v, u = np.mgrid[0:30, 0:50]
    uv = np.column_stack([u.ravel(), v.ravel()]).astype(float)
    _check_rays_hit_their_pixels(o, uv, origins, directions)
    np.testing.assert_allclose(directions, np.broadcast_to(o.direction, directions.shape))
    np.testing.assert_allclose(o.depth(origins), 0.0, atol=1e-9)  # origins on the z = 0 plane


# --- image pyramid ----------------------------------------------------------------
@pytest.mark.parametrize("factor", [1, 2, 3, 4])
def test_perspective_downsampled_block_centres(persp, rng, factor):
    coarse = persp.downsampled(factor)
    w, h = persp.image_size_px
    assert coarse.image_size_px == (w // factor, h // factor)
    assert coarse.source_to_image_mm == persp.source_to_image_mm
    # The coarse pixel (i, j) is the block of fine pixels f*i .. f*i + f - 1 (each axis);
    # its centre is the mean of the fine centres.
    cw, ch = coarse.image_size_px
    jj, ii = np.mgrid[0:ch, 0:cw]
    fine_mean = np.column_stack([factor * ii.ravel() + (factor - 1) / 2, factor * jj.ravel() + (factor - 1) / 2])
    _, d_coarse = coarse.rays()
    _, d_fine = persp.rays(fine_mean)
    np.testing.assert_allclose(d_coarse, d_fine, atol=1e-12)
    # Projection: u_coarse = (u_fine + 0.5) / f - 0.5.
    pts = to_world(persp.world_from_source, np.column_stack([rng.uniform(-50, 50, (50, 2)), rng.uniform(400, 900, 50)]))
    np.testing.assert_allclose(coarse.project(pts), (persp.project(pts) + 0.5) / factor - 0.5, atol=1e-9)


def test_skewed_downsampled(rng):
    f = PerspectiveFluoroscope(1000.0, (0.25, 0.2), (64, 48), (30.0, 20.0), random_rigid(rng), skew_px=4.0)
    c = f.downsampled(4)
    pts = to_world(f.world_from_source, np.column_stack([rng.uniform(-5, 5, (50, 2)), rng.uniform(400, 900, 50)]))
    np.testing.assert_allclose(c.project(pts), (f.project(pts) + 0.5) / 4 - 0.5, atol=1e-9)


@pytest.mark.parametrize("factor", [2, 3])
def test_orthographic_downsampled_block_centres(rng, factor):
    o = OrthographicFluoroscope((0.4, 0.7), (50, 31), random_rigid(rng), (20.5, 10.0))
    c = o.downsampled(factor)
    assert c.image_size_px == (50 // factor, 31 // factor)
    cw, ch = c.image_size_px
    jj, ii = np.mgrid[0:ch, 0:cw]
    fine_mean = np.column_stack([factor * ii.ravel() + (factor - 1) / 2, factor * jj.ravel() + (factor - 1) / 2])
    np.testing.assert_allclose(c.rays()[0], o.rays(fine_mean)[0], atol=1e-9)


@pytest.mark.parametrize("factor", [0, -1, 1.5, 1000])
def test_bad_downsampling_factor(persp, factor):
    with pytest.raises(ValueError, match="downsampl"):
        persp.downsampled(factor)
    with pytest.raises(ValueError, match="downsampl"):
        OrthographicFluoroscope(0.5, (64, 64)).downsampled(factor)


# --- standard set-ups -------------------------------------------------------------
def _central_ray(f):
    o, d = f.rays([f.principal_point_px])
    return o[0], d[0]


def _distance_to_line(p, o, d):
    return np.linalg.norm(np.cross(p - o, d))


@pytest.mark.parametrize("angle", [90.0, 60.0, 120.0, 35.0])
def test_biplane_central_rays_cross_at_isocentre(angle):
    iso = np.array([12.0, -30.0, 45.0])
    views = biplane(1200.0, 800.0, 0.3, (256, 200), inter_beam_angle_deg=angle, isocentre_mm=iso)
    assert set(views) == {"A", "B"}
    rays = {k: _central_ray(v) for k, v in views.items()}
    for name, (o, d) in rays.items():
        assert _distance_to_line(iso, o, d) < 1e-9
        assert np.linalg.norm(iso - o) == pytest.approx(800.0, rel=1e-12)
        np.testing.assert_allclose(views[name].project([iso]), [views[name].principal_point_px], atol=1e-9)
        # World up (+Z) appears at the top of the image.
        dv = views[name].project([iso + [0, 0, 10.0]])[0, 1] - views[name].project([iso])[0, 1]
        assert dv < 0
    cos = rays["A"][1] @ rays["B"][1]
    assert np.degrees(np.arccos(np.clip(cos, -1, 1))) == pytest.approx(angle, abs=1e-9)
    # View A looks along +Y; 90 deg turns B to look along -X.
    np.testing.assert_allclose(rays["A"][1], [0, 1, 0], atol=1e-12)
    if angle == 90.0:
        np.testing.assert_allclose(rays["B"][1], [-1, 0, 0], atol=1e-12)


def test_single_plane_orientation():
    (name, f), = single_plane(1000.0, 700.0, 0.5, (128, 128), name="AP").items()
    assert name == "AP"
    np.testing.assert_allclose(f.source_position_mm, [0, -700.0, 0], atol=1e-12)
    du = f.project([[10.0, 0, 0]])[0] - f.project([[0.0, 0, 0]])[0]
    dv = f.project([[0, 0, 10.0]])[0] - f.project([[0.0, 0, 0]])[0]
    assert du[0] > 0 and abs(du[1]) < 1e-9  # world X to the right
    assert dv[1] < 0 and abs(dv[0]) < 1e-9  # world Z up


def test_biplane_rejects_bad_distances():
    with pytest.raises(ValueError, match="source_to_isocentre_mm"):
        biplane(1000.0, 1000.0)
    with pytest.raises(ValueError, match="source_to_isocentre_mm"):
        biplane(1000.0, -5.0)


def test_orthographic_views_directions():
    centre = np.array([5.0, -3.0, 8.0])
    views = orthographic_views(("XZ", "YZ", "XY"), 0.5, (100, 80), centre_mm=centre, distance_mm=600.0)
    expected = {  # projection direction, world axis to the right, world axis up
        "XZ": ([0, 1, 0], [1, 0, 0], [0, 0, 1]),
        "YZ": ([-1, 0, 0], [0, 1, 0], [0, 0, 1]),
        "XY": ([0, 0, -1], [1, 0, 0], [0, 1, 0]),
    }
    for plane, (direction, right, up) in expected.items():
        o = views[plane]
        np.testing.assert_allclose(o.direction, direction, atol=1e-12)
        np.testing.assert_allclose(o.project([centre]), [[49.5, 39.5]], atol=1e-9)
        assert o.depth([centre])[0] == pytest.approx(600.0)
        np.testing.assert_allclose(o.project([centre + 10 * np.array(right)]) - o.project([centre]), [[20, 0]],
                                   atol=1e-9)
        np.testing.assert_allclose(o.project([centre + 10 * np.array(up)]) - o.project([centre]), [[0, -20]],
                                   atol=1e-9)
        # Moving along the projection direction does not move the image point.
        np.testing.assert_allclose(o.project([centre + 50 * np.array(direction)]), o.project([centre]), atol=1e-9)
    with pytest.raises(ValueError, match="plane"):
        orthographic_views(("XW",))


def test_looking_at_is_rigid_and_rejects_degenerate():
    T = world_from_source_looking_at([100, 200, 300], [0, 0, 0])
    drrreg.pose.check_rigid(T)
    np.testing.assert_allclose(T[:3, 2], -np.array([100, 200, 300]) / np.linalg.norm([100, 200, 300]))
    with pytest.raises(ValueError):
        world_from_source_looking_at([0, 0, 0], [0, 0, 0])
    with pytest.raises(ValueError, match="up"):
        world_from_source_looking_at([0, 0, -10], [0, 0, 0])


# --- scene-file dictionaries -------------------------------------------------------
def test_from_dict_three_forms(persp, rng):
    d = {"projection": "perspective", "source_to_image_mm": 1100.0, "pixel_spacing_mm": [0.3, 0.45],
         "image_size_px": [640, 480], "principal_point_px": [301.25, 260.75],
         "world_from_source": persp.world_from_source.tolist()}
    f = fluoroscope_from_dict(d)
    assert isinstance(f, PerspectiveFluoroscope)
    np.testing.assert_allclose(f.projection_matrix, persp.projection_matrix, rtol=1e-15)
    # "projection" defaults to perspective, principal point to the centre.
    g = fluoroscope_from_dict({"source_to_image_mm": 1000, "pixel_spacing_mm": 0.5, "image_size_px": [64, 32],
                               "world_from_source": np.eye(4).tolist()})
    assert g.principal_point_px == (31.5, 15.5) and g.pixel_spacing_mm == (0.5, 0.5)
    # Projection-matrix form.
    h = fluoroscope_from_dict({"projection_matrix": persp.projection_matrix.tolist(), "image_size_px": [640, 480],
                               "pixel_spacing_mm": [0.3, 0.3]})
    assert isinstance(h, PerspectiveFluoroscope)
    np.testing.assert_allclose(_normalised(h.projection_matrix), _normalised(persp.projection_matrix), atol=1e-9)
    assert h.source_to_image_mm == pytest.approx(1100.0, rel=1e-9)
    # Orthographic form.
    T = random_rigid(rng)
    o = fluoroscope_from_dict({"projection": "orthographic", "pixel_spacing_mm": [0.5, 0.6],
                               "image_size_px": [100, 90], "world_from_detector": T.tolist()})
    assert isinstance(o, OrthographicFluoroscope)
    np.testing.assert_allclose(o.world_from_detector, T)
    assert o.pixel_spacing_mm == (0.5, 0.6) and o.principal_point_px == (49.5, 44.5)


def test_to_dict_round_trip(persp, rng):
    skewed = PerspectiveFluoroscope(1000.0, (0.25, 0.2), (300, 200), (140.0, 110.0), random_rigid(rng), skew_px=3.5)
    ortho = OrthographicFluoroscope((0.4, 0.7), (50, 30), random_rigid(rng), (20.5, 10.0))
    for f in (persp, skewed, ortho):
        d = json.loads(json.dumps(f.to_dict()))  # must be JSON-serialisable
        g = fluoroscope_from_dict(d)
        assert type(g) is type(f)
        assert g.to_dict() == f.to_dict()
        np.testing.assert_array_equal(g.projection_matrix, f.projection_matrix)


_GOOD = {"source_to_image_mm": 1000.0, "pixel_spacing_mm": [0.3, 0.3], "image_size_px": [64, 64],
         "world_from_source": np.eye(4).tolist()}
_NOT_RIGID = np.diag([1.0, 1.0, -1.0, 1.0]).tolist()


@pytest.mark.parametrize("change, key", [
    ({"source_to_image_mm": -1000.0}, "source_to_image_mm"),
    ({"source_to_image_mm": 0.0}, "source_to_image_mm"),
    ({"source_to_image_mm": float("nan")}, "source_to_image_mm"),
    ({"pixel_spacing_mm": [0.0, 0.3]}, "pixel_spacing_mm"),
    ({"pixel_spacing_mm": 0.0}, "pixel_spacing_mm"),
    ({"pixel_spacing_mm": [0.3, -0.3]}, "pixel_spacing_mm"),
    ({"pixel_spacing_mm": [0.3, 0.3, 0.3]}, "pixel_spacing_mm"),
    ({"image_size_px": [64.5, 64]}, "image_size_px"),
    ({"image_size_px": [0, 64]}, "image_size_px"),
    ({"image_size_px": [64, -1]}, "image_size_px"),
    ({"image_size_px": [10 ** 6, 64]}, "image_size_px"),
    ({"principal_point_px": [1.0, float("nan")]}, "principal_point_px"),
    ({"world_from_source": _NOT_RIGID}, "world_from_source"),
    ({"world_from_source": np.diag([2.0, 2, 2, 1]).tolist()}, "world_from_source"),
    ({"world_from_source": np.eye(3).tolist()}, "world_from_source"),
    ({"projection": "fisheye"}, "projection"),
])
def test_from_dict_bad_perspective(change, key):
    with pytest.raises(ValueError, match=key) as info:
        fluoroscope_from_dict({**_GOOD, **change}, where="views.A")
    assert str(info.value).startswith("views.A")


@pytest.mark.parametrize("key", ["source_to_image_mm", "pixel_spacing_mm", "image_size_px", "world_from_source"])
def test_from_dict_missing_perspective_key(key):
    d = dict(_GOOD)
    del d[key]
    with pytest.raises(ValueError, match=f"views.B: missing key '{key}'"):
        fluoroscope_from_dict(d, where="views.B")


def test_a_missing_source_pose_says_what_to_give():
    # without it the source would sit at the world origin unnoticed (issue 14)
    d = {k: v for k, v in _GOOD.items() if k != "world_from_source"}
    with pytest.raises(ValueError, match="world_from_source") as info:
        fluoroscope_from_dict(d, where="views.A")
    assert "drrreg rig" in str(info.value) and "world_from_source_looking_at" in str(info.value)


@pytest.mark.parametrize("key", ["pixel_spacing_mm", "image_size_px", "world_from_detector"])
def test_from_dict_missing_orthographic_key(key):
    d = {"projection": "orthographic", "pixel_spacing_mm": 0.5, "image_size_px": [10, 10],
         "world_from_detector": np.eye(4).tolist()}
    del d[key]
    with pytest.raises(ValueError, match=f"missing key '{key}'"):
        fluoroscope_from_dict(d)


def test_from_dict_bad_orthographic():
    d = {"projection": "orthographic", "pixel_spacing_mm": 0.5, "image_size_px": [10, 10],
         "world_from_detector": np.eye(4).tolist()}
    with pytest.raises(ValueError, match="world_from_detector"):
        fluoroscope_from_dict({**d, "world_from_detector": _NOT_RIGID})
    with pytest.raises(ValueError, match="pixel_spacing_mm"):
        fluoroscope_from_dict({**d, "pixel_spacing_mm": -0.5})


def test_from_dict_bad_projection_matrix():
    with pytest.raises(ValueError, match="missing key 'image_size_px'"):
        fluoroscope_from_dict({"projection_matrix": np.eye(3, 4).tolist()})
    singular = [[1.0, 0, 0, 0], [0, 1.0, 0, 0], [0, 0, 0, 1.0]]
    # The message names the projection matrix (in words: "projection matrix").
    with pytest.raises(ValueError, match=r"^fluoroscope: projection[ _]matrix .*singular"):
        fluoroscope_from_dict({"projection_matrix": singular, "image_size_px": [64, 64]})
    with pytest.raises(ValueError, match="projection[ _]matrix"):
        fluoroscope_from_dict({"projection_matrix": [[1.0, 2.0]], "image_size_px": [64, 64]})


def test_from_dict_not_a_dict():
    with pytest.raises(ValueError, match="must be an object"):
        fluoroscope_from_dict([1, 2, 3])


@pytest.mark.parametrize("kwargs, key", [
    (dict(source_to_image_mm=-1.0, pixel_spacing_mm=0.3, image_size_px=(8, 8)), "source_to_image_mm"),
    (dict(source_to_image_mm=1.0, pixel_spacing_mm=(0.3, 0.0), image_size_px=(8, 8)), "pixel_spacing_mm"),
    (dict(source_to_image_mm=1.0, pixel_spacing_mm=0.3, image_size_px=(8, 0)), "image_size_px"),
    (dict(source_to_image_mm=1.0, pixel_spacing_mm=0.3, image_size_px=(8.2, 8)), "image_size_px"),
    (dict(source_to_image_mm=1.0, pixel_spacing_mm=0.3, image_size_px=(8, 8), skew_px=np.inf), "skew_px"),
])
def test_constructor_validation(kwargs, key):
    with pytest.raises(ValueError, match=key):
        PerspectiveFluoroscope(**kwargs)


def test_fluoroscope_is_immutable(persp):
    with pytest.raises(Exception):
        persp.source_to_image_mm = 5.0
    with pytest.raises(ValueError):
        persp.world_from_source[0, 3] = 1.0  # read-only array
