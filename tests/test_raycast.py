"""Analytic checks of the CPU reference renderer drrreg.render.reference.

Polygon error: an icosphere's vertices lie on the sphere of radius r and its
faces are tangent to no sphere, but the whole surface lies between the sphere
of radius r (circumscribed) and the sphere of radius r_in (the smallest
distance from the centre to a face plane).  As the polyhedron is convex, a ray
meets it where it meets some sphere in between, so every analytic quantity is
bracketed by its values for r_in and r (plus float32 rounding of the output).
"""

import logging
import subprocess
import sys
import warnings

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from drrreg.fluoroscope import OrthographicFluoroscope, PerspectiveFluoroscope, world_from_source_looking_at
from drrreg.pose import rigid
from drrreg.render.reference import DEDUPE_TOL_MM, KINDS, available_engines, raycast

HAVE_EMBREE = "embree" in available_engines()
needs_embree = pytest.mark.skipif(not HAVE_EMBREE, reason="embreex is not installed")
F32 = 4e-7  # relative rounding of a float32 output (2**-23 with margin)

SID, SOD, R = 1000.0, 700.0, 20.0


@pytest.fixture(scope="module")
def sphere():
    return trimesh.creation.icosphere(subdivisions=5, radius=R)  # 20480 faces


def inradius(mesh, centre=(0.0, 0.0, 0.0)):
    """Smallest distance from `centre` to a face plane of a convex mesh."""
    n = mesh.face_normals
    return float(np.abs(np.einsum("ij,ij->i", n, mesh.triangles[:, 0] - centre)).min())


def translation(t):
    return rigid(np.eye(3), t)


def random_rotation(seed):
    return Rotation.random(random_state=seed).as_matrix()


@pytest.fixture(scope="module")
def tilted_fluoroscope():
    """Perspective view with a non-centred principal point on a pixel centre, tilted in the world."""
    source = np.array([30.0, -650.0, 120.0])
    T = world_from_source_looking_at(source, [0.0, 50.0, -40.0], up=(0.2, 0.1, 1.0))
    return PerspectiveFluoroscope(SID, 0.3, (256, 240), principal_point_px=(131.0, 117.0), world_from_source=T)


def on_central_ray(f, distance):
    return f.source_position_mm + distance * f.world_from_source[:3, 2]


# --- perspective sphere ----------------------------------------------------------
def test_sphere_silhouette_radius_and_depth(sphere, tilted_fluoroscope):
    f = tilted_fluoroscope
    centre = on_central_ray(f, SOD)
    img = raycast(sphere, f, world_from_mesh=translation(centre))
    assert set(img) == set(KINDS)
    h, w = 240, 256
    assert img["silhouette"].shape == img["depth"].shape == img["path_length"].shape == (h, w)
    assert img["silhouette"].dtype == bool
    assert img["depth"].dtype == np.float32 and img["path_length"].dtype == np.float32

    # Silhouette: a disc of radius SID r / sqrt(SOD^2 - r^2) on the detector, centred on the principal point.
    sil = img["silhouette"]
    expected_px = SID * R / np.sqrt(SOD**2 - R**2) / 0.3
    assert expected_px == pytest.approx(95.3, abs=0.1)
    assert np.sqrt(sil.sum() / np.pi) == pytest.approx(expected_px, abs=0.5)
    v, u = np.nonzero(sil)
    assert u.mean() == pytest.approx(131.0, abs=0.05) and v.mean() == pytest.approx(117.0, abs=0.05)

    # Depth on the central ray (pixel (131, 117)): SOD - r, up to the polygon error.
    r_in = inradius(sphere)
    assert R - r_in < 0.01
    d0 = float(img["depth"][117, 131])
    assert SOD - R * (1 + 1e-12) - F32 * SOD <= d0 <= SOD - r_in + F32 * SOD

    # Depth everywhere: between the first hits on the spheres of radius r_in and r.
    origins, dirs = f.rays()
    b = np.einsum("ij,ij->i", centre - origins, dirs)  # distance along the ray to the foot from the centre
    c2 = np.sum((centre - origins) ** 2, axis=1)

    def first_hit(radius):
        disc = b**2 - (c2 - radius**2)
        return np.where(disc >= 0, b - np.sqrt(np.maximum(disc, 0)), np.nan)

    lo, hi = first_hit(R * (1 + 1e-12)).reshape(h, w), first_hit(r_in).reshape(h, w)
    depth = img["depth"].astype(float)
    inner = np.isfinite(hi)  # rays that certainly hit the polyhedron
    assert sil[inner].all()
    assert not sil[~np.isfinite(lo)].any()  # rays that miss the circumscribed sphere miss
    assert np.all(depth[inner] >= lo[inner] - F32 * SID) and np.all(depth[inner] <= hi[inner] + F32 * SID)
    assert np.array_equal(np.isfinite(img["depth"]), sil)
    # The hit point of every pixel is at that depth according to the fluoroscope (its `depth`).
    hit = sil.ravel()
    points = origins[hit] + depth.ravel()[hit, None] * dirs[hit]
    np.testing.assert_allclose(f.depth(points), depth.ravel()[hit], rtol=1e-12)
    v_hit, u_hit = np.nonzero(sil)
    np.testing.assert_allclose(f.project(points), np.column_stack([u_hit, v_hit]), atol=1e-6)

    # Path length: the chord 2 sqrt(r^2 - p^2) with p the ray's distance to the centre.
    p2 = c2 - b**2
    chord = lambda radius: 2 * np.sqrt(np.maximum(radius**2 - p2, 0)).reshape(h, w)  # noqa: E731
    path = img["path_length"].astype(float)
    tol = F32 * 2 * R + 1e-9
    assert np.all(path >= chord(r_in) - tol) and np.all(path <= chord(R * (1 + 1e-12)) + tol)
    assert float(path[117, 131]) == pytest.approx(2 * R, abs=2 * (R - r_in) + tol)


def test_sphere_requested_kinds_only(sphere, tilted_fluoroscope):
    f = tilted_fluoroscope
    T = translation(on_central_ray(f, SOD))
    full = raycast(sphere, f, world_from_mesh=T)
    depth_only = raycast(sphere, f, kinds=("depth",), world_from_mesh=T)
    assert set(depth_only) == {"depth"}
    # The first-hit-only path gives the same depths.
    np.testing.assert_array_equal(np.isnan(depth_only["depth"]), np.isnan(full["depth"]))
    np.testing.assert_allclose(depth_only["depth"], full["depth"], rtol=1e-6)
    sil = raycast(sphere, f, kinds="silhouette", world_from_mesh=T)
    assert set(sil) == {"silhouette"}
    np.testing.assert_array_equal(sil["silhouette"], full["silhouette"])


# --- orthographic sphere -----------------------------------------------------------
@pytest.fixture(scope="module")
def ortho():
    T = rigid(random_rotation(11), [5.0, -7.0, 3.0])
    return OrthographicFluoroscope(0.25, (200, 190), T, principal_point_px=(100.0, 90.0))


def test_orthographic_sphere_path_length(sphere, ortho):
    dist = 500.0  # sphere centre 500 mm in front of the detector frame's z = 0 plane
    centre = ortho.world_from_detector[:3, 3] + dist * ortho.direction
    img = raycast(sphere, ortho, world_from_mesh=rigid(random_rotation(5), centre))
    r_in = inradius(sphere)
    path = img["path_length"].astype(float)
    tol = F32 * 2 * R + 1e-9
    # Through the centre: 2r.
    assert float(path[90, 100]) == pytest.approx(2 * R, abs=2 * (R - r_in) + tol)
    assert 2 * r_in - tol <= path[90, 100] <= 2 * R + tol
    # Everywhere: 2 sqrt(r^2 - d^2), d the distance of the pixel centre from the image of the centre.
    v, u = np.mgrid[0:190, 0:200]
    d2 = ((u - 100.0) * 0.25) ** 2 + ((v - 90.0) * 0.25) ** 2
    lo = 2 * np.sqrt(np.maximum(r_in**2 - d2, 0))
    hi = 2 * np.sqrt(np.maximum((R * (1 + 1e-12)) ** 2 - d2, 0))
    assert np.all(path >= lo - tol) and np.all(path <= hi + tol)
    # and a close fit: the chord's sensitivity to the radius, 2r / sqrt(r^2 - d^2), is <= 6.5
    # within 0.95 r, times r - r_in = 0.0057 mm, bounds the error by 0.04 mm; its RMS is smaller.
    inside = d2 < (0.95 * R) ** 2
    assert np.abs(path[inside] - hi[inside]).max() < 6.5 * (R - r_in) + tol
    assert np.sqrt(np.mean((path[inside] - hi[inside]) ** 2)) < 0.02
    # Silhouette between the two discs, depth = dist - sqrt(r^2 - d^2).
    sil = img["silhouette"]
    assert sil[d2 < r_in**2].all() and not sil[d2 > R**2].any()
    depth = img["depth"].astype(float)
    inner = d2 < r_in**2
    assert np.all(depth[inner] >= dist - np.sqrt(R**2 * (1 + 1e-12) - d2[inner]) - F32 * dist)
    assert np.all(depth[inner] <= dist - np.sqrt(r_in**2 - d2[inner]) + F32 * dist)
    assert np.isnan(img["depth"][~sil]).all() and (img["path_length"][~sil] == 0).all()
    # Integral of the path length over the detector = volume of the mesh (to pixelisation).
    assert path.sum() * 0.25**2 == pytest.approx(sphere.volume, rel=2e-3)


# --- several meshes, attenuation, poses ------------------------------------------------
def test_two_meshes_attenuations_add(sphere, ortho):
    # 0.5 mm pixels: a 100 x 95 mm field around the detector origin, room for both meshes.
    ortho = OrthographicFluoroscope(0.5, (200, 190), ortho.world_from_detector, (100.0, 90.0))
    box = trimesh.creation.box(extents=(30.0, 12.0, 25.0))
    z0 = ortho.world_from_detector[:3, 3] + 400.0 * ortho.direction
    x_axis = ortho.world_from_detector[:3, 0]
    Ta = translation(z0 - 12.0 * x_axis)
    Tb = rigid(random_rotation(3), z0 + 15.0 * x_axis)  # overlaps the sphere in projection and in space
    a = raycast(sphere, ortho, world_from_mesh=Ta)
    b = raycast(box, ortho, world_from_mesh=Tb)
    both = raycast([sphere, box], ortho, world_from_mesh=[Ta, Tb], attenuation=[2.0, 0.5])
    np.testing.assert_allclose(both["path_length"], 2.0 * a["path_length"] + 0.5 * b["path_length"],
                               rtol=1e-6, atol=1e-5)
    np.testing.assert_array_equal(both["silhouette"], a["silhouette"] | b["silhouette"])
    np.testing.assert_allclose(both["depth"], np.fmin(a["depth"], b["depth"]), rtol=1e-6)
    # Both parts visible, and the overlap really exists.
    assert (a["silhouette"] & b["silhouette"]).sum() > 100
    assert (a["silhouette"] & ~b["silhouette"]).sum() > 100 and (b["silhouette"] & ~a["silhouette"]).sum() > 100
    # Default attenuation is 1: the sum of the lengths in mm; a scalar applies to all.
    plain = raycast([sphere, box], ortho, world_from_mesh=[Ta, Tb])
    np.testing.assert_allclose(plain["path_length"], a["path_length"] + b["path_length"], rtol=1e-6, atol=1e-5)
    half = raycast([sphere, box], ortho, world_from_mesh=[Ta, Tb], attenuation=0.5)
    np.testing.assert_allclose(half["path_length"], 0.5 * plain["path_length"], rtol=1e-6, atol=1e-5)
    # The box's chord through its centre along its axes would be its extent: check the volume instead.
    assert not b["silhouette"][[0, -1]].any() and not b["silhouette"][:, [0, -1]].any()  # all in view
    assert b["path_length"].astype(float).sum() * 0.5**2 == pytest.approx(box.volume, rel=5e-3)
    # One pose for all meshes.
    same = raycast([sphere, sphere], ortho, world_from_mesh=Ta)
    np.testing.assert_allclose(same["path_length"], 2 * a["path_length"], rtol=1e-6, atol=1e-5)


def test_pose_equals_transformed_mesh_and_mesh_untouched(tilted_fluoroscope):
    mesh = trimesh.creation.capsule(height=30.0, radius=8.0)
    before_vertices = mesh.vertices.copy()
    before_hash = mesh.identifier_hash
    T = rigid(random_rotation(8), on_central_ray(tilted_fluoroscope, 650.0))
    posed = raycast(mesh, tilted_fluoroscope, world_from_mesh=T)
    moved = raycast(mesh.copy().apply_transform(T), tilted_fluoroscope)
    np.testing.assert_array_equal(mesh.vertices, before_vertices)
    assert mesh.identifier_hash == before_hash
    # The two differ only by rounding: at most a few grazing pixels of the silhouette.
    assert (posed["silhouette"] != moved["silhouette"]).sum() <= 3
    both = posed["silhouette"] & moved["silhouette"]
    np.testing.assert_allclose(posed["depth"][both], moved["depth"][both], rtol=1e-6)
    np.testing.assert_allclose(posed["path_length"][both], moved["path_length"][both], atol=1e-4)


def test_image_is_row_major(sphere):
    # Sphere to the right of (+x) and below (+y) the central ray: larger u (column) and v (row).
    f = PerspectiveFluoroscope(SID, 1.0, (120, 80))
    img = raycast(sphere, f, kinds=("silhouette",), world_from_mesh=translation([15.0, 6.0, 900.0]))
    v, u = np.nonzero(img["silhouette"])
    expected = f.project([[15.0, 6.0, 900.0]])[0]
    assert u.mean() == pytest.approx(expected[0], abs=0.5) and v.mean() == pytest.approx(expected[1], abs=0.5)
    assert expected[0] > 59.5 + 10 and expected[1] > 39.5 + 5


# --- nothing in view -------------------------------------------------------------------
@pytest.mark.parametrize("where", ["behind", "beside"])
def test_nothing_in_view(sphere, tilted_fluoroscope, where):
    f = tilted_fluoroscope
    if where == "behind":
        centre = on_central_ray(f, -SOD)
    else:  # far outside the field of view, in front of the source
        centre = on_central_ray(f, SOD) + 500.0 * f.world_from_source[:3, 0]
    img = raycast(sphere, f, world_from_mesh=translation(centre))
    assert not img["silhouette"].any()
    assert np.isnan(img["depth"]).all()
    assert (img["path_length"] == 0).all()


def test_orthographic_behind_detector_plane(sphere, ortho):
    centre = ortho.world_from_detector[:3, 3] - 200.0 * ortho.direction
    img = raycast(sphere, ortho, world_from_mesh=translation(centre))
    assert not img["silhouette"].any() and (img["path_length"] == 0).all()


# --- engines and multiple hits -------------------------------------------------------------
def u_shape():
    """Union of three boxes (a U), touching along shared faces: closed, non-convex."""
    parts = [((30.0, 10.0, 10.0), (15.0, 5.0, 5.0)), ((10.0, 20.0, 10.0), (5.0, 20.0, 5.0)),
             ((10.0, 20.0, 10.0), (25.0, 20.0, 5.0))]
    boxes = [trimesh.creation.box(extents=e, transform=translation(c)) for e, c in parts]
    return trimesh.util.concatenate(boxes)


@pytest.mark.parametrize("name", [pytest.param("torus", marks=pytest.mark.slow), "u_shape"])
def test_engines_agree_on_non_convex_mesh(name):
    if name == "torus":
        mesh = trimesh.creation.torus(major_radius=20.0, minor_radius=6.0, major_sections=48, minor_sections=24)
        pivot = np.zeros(3)
    else:
        mesh = u_shape()
        pivot = np.array([15.0, 15.0, 5.0])
    assert mesh.is_volume
    # Oblique orthographic view: rays cross the torus (and the U) up to four times.
    R = Rotation.from_euler("xyz", [55.0, 20.0, 10.0], degrees=True).as_matrix()
    world_from_mesh = rigid(R, [0.0, 0.0, 300.0] - R @ pivot)
    f = OrthographicFluoroscope(1.2, (48, 44), np.eye(4))
    engines = ["triangle"] + (["embree"] if HAVE_EMBREE else [])
    imgs = {e: raycast(mesh, f, world_from_mesh=world_from_mesh, engine=e) for e in engines}
    for e, img in imgs.items():
        # Integral of the path length = volume: fails if crossings are missed or double-counted.
        assert img["path_length"].astype(float).sum() * 1.2**2 == pytest.approx(mesh.volume, rel=0.03), e
        assert img["path_length"].min() >= -1e-4, e
    # Rays that cross the surface four times exist (longest path > one tube's diameter for the torus).
    ref = imgs["triangle"]
    if name == "torus":
        assert ref["path_length"].max() > 2 * 6.0 * 1.05
    if HAVE_EMBREE:
        a, b = imgs["embree"]["silhouette"], ref["silhouette"]
        assert (a & b).sum() / (a | b).sum() >= 0.999
        both = a & b
        np.testing.assert_allclose(imgs["embree"]["path_length"][both], ref["path_length"][both], atol=1e-4)
        np.testing.assert_allclose(imgs["embree"]["depth"][both], ref["depth"][both], rtol=1e-6)


@pytest.mark.parametrize("engine", available_engines())
def test_rays_through_shared_edges_are_counted_once(engine):
    # Each face of a box is two triangles sharing a diagonal; rays along x = +-y meet
    # those diagonals (and the centre ray meets both diagonals' crossing).
    box = trimesh.creation.box(extents=(2.0, 2.0, 2.0))
    f = OrthographicFluoroscope(0.25, (7, 7), np.eye(4), principal_point_px=(3.0, 3.0))
    img = raycast(box, f, world_from_mesh=translation([0.0, 0.0, 10.0]), engine=engine)
    assert img["silhouette"].all()
    np.testing.assert_allclose(img["path_length"], 2.0, atol=1e-5)
    np.testing.assert_allclose(img["depth"], 9.0, atol=1e-5)
    # Same with a perspective view straight through the box corners' diagonals.
    g = PerspectiveFluoroscope(100.0, 0.5, (9, 9), principal_point_px=(4.0, 4.0))
    img = raycast(box, g, world_from_mesh=translation([0.0, 0.0, 50.0]), engine=engine)
    origins, dirs = g.rays()
    # Every ray within the front face's shadow on the back face crosses z = 49 and z = 51.
    t_front, t_back = 49.0 / dirs[:, 2], 51.0 / dirs[:, 2]
    xy_back = (origins + t_back[:, None] * dirs)[:, :2]
    through = (np.abs(xy_back) < 1 - 1e-9).all(axis=1).reshape(9, 9)
    assert through.sum() >= 25
    np.testing.assert_allclose(img["path_length"][through], (t_back - t_front).reshape(9, 9)[through], atol=1e-5)


def test_duplicate_tolerance_is_small():
    assert 0 < DEDUPE_TOL_MM <= 1e-6


def test_open_mesh_warns(sphere, caplog):
    open_mesh = sphere.copy()
    open_mesh.update_faces(np.arange(len(open_mesh.faces)) % 7 != 0)  # punch holes
    f = OrthographicFluoroscope(1.0, (40, 40))
    with caplog.at_level(logging.WARNING, logger="drrreg.render.reference"):
        raycast(open_mesh, f, world_from_mesh=translation([0, 0, 100.0]))
    assert [r.levelno for r in caplog.records] == [logging.WARNING] and "pair up" in caplog.text
    # A closed mesh does not warn.
    caplog.clear()
    with caplog.at_level(logging.WARNING), warnings.catch_warnings():
        warnings.simplefilter("error")
        raycast(sphere, f, world_from_mesh=translation([0, 0, 100.0]))
    assert not caplog.records, caplog.text


# --- validation ---------------------------------------------------------------------------
def test_input_validation(sphere):
    f = OrthographicFluoroscope(1.0, (8, 8))
    T = translation([0, 0, 100.0])
    with pytest.raises(ValueError, match="fluoroscope"):
        raycast(sphere, {"projection": "orthographic"}, world_from_mesh=T)
    with pytest.raises(ValueError, match="world_from_mesh"):
        raycast(sphere, f, world_from_mesh=np.diag([1.0, 1.0, -1.0, 1.0]))
    with pytest.raises(ValueError, match=r"world_from_mesh\[1\]"):
        raycast([sphere, sphere], f, world_from_mesh=[T, np.diag([2.0, 2.0, 2.0, 1.0])])
    with pytest.raises(ValueError, match="4x4"):
        raycast(sphere, f, world_from_mesh=np.eye(3))
    with pytest.raises(ValueError, match="2 poses for 1 meshes"):
        raycast(sphere, f, world_from_mesh=[T, T])
    with pytest.raises(ValueError, match="1 poses for 2 meshes"):
        raycast([sphere, sphere], f, world_from_mesh=[T])
    with pytest.raises(ValueError, match="attenuation"):
        raycast([sphere, sphere], f, world_from_mesh=T, attenuation=[1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="attenuation"):
        raycast(sphere, f, world_from_mesh=T, attenuation=-1.0)
    with pytest.raises(ValueError, match="attenuation"):
        raycast(sphere, f, world_from_mesh=T, attenuation=np.nan)
    with pytest.raises(ValueError, match="empty"):
        raycast(trimesh.Trimesh(), f)
    with pytest.raises(ValueError, match=r"meshes\[1\] is empty"):
        raycast([sphere, trimesh.Trimesh()], f)
    with pytest.raises(ValueError, match="empty"):
        raycast([], f)
    with pytest.raises(ValueError, match="trimesh.Trimesh"):
        raycast("sphere.stl", f)
    with pytest.raises(ValueError, match=r"meshes\[0\]"):
        raycast([np.zeros((3, 3))], f)
    with pytest.raises(ValueError, match="kind"):
        raycast(sphere, f, kinds=("silhouette", "drr"))
    with pytest.raises(ValueError, match="kind"):
        raycast(sphere, f, kinds=())
    with pytest.raises(ValueError, match="engine"):
        raycast(sphere, f, engine="optix")


@pytest.mark.slow
def test_no_opengl_import():
    code = ("import sys, drrreg.render.reference; bad = [m for m in sys.modules if m.split('.')[0] in "
            "('OpenGL', 'pyrender', 'pyglet')]; assert not bad, bad")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)
