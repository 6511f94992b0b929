"""OpenGL renders against the analytic projection and the CPU ray-cast reference."""

import numpy as np
import pytest
import trimesh

from drrreg.fluoroscope import (OrthographicFluoroscope, PerspectiveFluoroscope, biplane, orthographic_views,
                               world_from_source_looking_at)
from drrreg.mesh import mesh_centroid
from drrreg.pose import rigid, world_from_mesh
from drrreg.render.reference import raycast
from drrreg.render import Renderer, beer_lambert


def _slab(corners_uv, fluoro, depth):
    """A thin closed slab whose front face projects onto the polygon `corners_uv` at `depth`."""
    rays_o, rays_d = fluoro.rays(np.asarray(corners_uv, dtype=float))
    if fluoro.projection == "perspective":
        cos = rays_d @ fluoro.world_from_source[:3, 2]
        front = rays_o + rays_d * (depth / cos)[:, None]
        back = rays_o + rays_d * ((depth + 5.0) / cos)[:, None]
    else:
        front, back = rays_o + rays_d * depth, rays_o + rays_d * (depth + 5.0)
    n = len(corners_uv)
    vertices = np.vstack([front, back])
    faces = [[0, i, i + 1] for i in range(1, n - 1)] + [[n, n + i + 1, n + i] for i in range(1, n - 1)]
    for i in range(n):
        j = (i + 1) % n
        faces += [[i, j, n + j], [i, n + j, n + i]]
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    trimesh.repair.fix_normals(mesh)
    return mesh


def _inside(poly_uv, shape):
    from matplotlib.path import Path as MplPath

    v, u = np.mgrid[0:shape[0], 0:shape[1]]
    return MplPath(poly_uv).contains_points(np.column_stack([u.ravel(), v.ravel()])).reshape(shape)


FLUOROSCOPES = {
    "perspective": PerspectiveFluoroscope(
        900.0, (0.31, 0.27), (96, 80), principal_point_px=(41.3, 37.8),
        world_from_source=world_from_source_looking_at([30.0, -500.0, 40.0], [0.0, 0.0, 0.0], up=(0.2, 0.0, 1.0))),
    "orthographic": OrthographicFluoroscope(
        (0.5, 0.4), (96, 80), principal_point_px=(50.2, 33.1),
        world_from_detector=world_from_source_looking_at([0.0, 0.0, -400.0], [0.0, 0.0, 0.0], up=(0.0, 1.0, 0.3))),
}


@pytest.mark.parametrize("name", FLUOROSCOPES)
def test_pixel_exact_silhouette_of_an_asymmetric_polygon(renderer, name):
    # Edges at fractional pixel positions: an off-by-half-pixel or a flipped axis changes pixels.
    fluoro = FLUOROSCOPES[name]
    poly = np.array([[10.3, 8.6], [70.7, 12.2], [60.4, 55.45], [30.1, 40.8], [14.2, 66.3]])
    mesh = _slab(poly, fluoro, 380.0)
    sil = renderer.render(fluoro, mesh, np.eye(4), "silhouette")
    expected = _inside(poly, sil.shape)
    assert sil.dtype == bool and sil.shape == (80, 96)
    # Only pixels whose centre lies within float32 rounding of an edge may differ.
    assert np.count_nonzero(sil != expected) <= 2
    assert sil.sum() > 1000


@pytest.mark.parametrize("name", FLUOROSCOPES)
def test_vertices_land_on_their_projected_pixels(renderer, name):
    fluoro = FLUOROSCOPES[name]
    # Tiny squares centred on chosen pixel centres light exactly those pixels.
    for u, v in [(5, 7), (50, 40), (90, 3)]:
        square = np.array([[u - 0.3, v - 0.3], [u + 0.3, v - 0.3], [u + 0.3, v + 0.3], [u - 0.3, v + 0.3]])
        sil = renderer.render(fluoro, _slab(square, fluoro, 380.0), np.eye(4), "silhouette")
        assert np.argwhere(sil).tolist() == [[v, u]]


def test_sphere_silhouette_radius_matches_magnification(renderer):
    sid, sod, r, spacing = 1000.0, 700.0, 20.0, 0.5
    fluoro = PerspectiveFluoroscope(sid, spacing, (256, 256))
    sphere = trimesh.creation.icosphere(6, radius=r)
    sil = renderer.render(fluoro, sphere, world_from_mesh([0, 0, 0], [0, 0, sod]), "silhouette")
    analytic = sid * r / np.sqrt(sod**2 - r**2) / spacing
    assert abs(np.sqrt(sil.sum() / np.pi) - analytic) < 0.5


def test_depth_and_path_length_of_a_sphere(renderer):
    fluoro = orthographic_views(["XZ"], pixel_spacing_mm=0.25, image_size_px=(200, 200))["XZ"]
    r = 20.0
    sphere = trimesh.creation.icosphere(6, radius=r)
    path = renderer.render(fluoro, sphere, np.eye(4), "path_length")
    depth = renderer.render(fluoro, sphere, np.eye(4), "depth")
    u, v = np.meshgrid(np.arange(200), np.arange(200))
    d2 = ((u - 99.5) ** 2 + (v - 99.5) ** 2) * 0.25**2
    inner = d2 < (0.95 * r) ** 2
    np.testing.assert_allclose(path[inner], 2 * np.sqrt(r**2 - d2[inner]), atol=0.15)
    np.testing.assert_allclose(depth[inner], 1000.0 - np.sqrt(r**2 - d2[inner]), atol=0.1)
    assert np.isnan(depth[0, 0]) and path[0, 0] == 0


def _phantom_cases(humerus):
    c = mesh_centroid(humerus)
    poses = [world_from_mesh(a, t, "thesis", c) for a, t in
             [([0, 0, 0], [0, 0, 0]), ([30, -20, 45], [5, -8, 3]), ([-93.5, 54.2, -98.5], [14.7, 8.7, 17.3])]]
    return poses


@pytest.mark.parametrize("size", [256, pytest.param(512, marks=pytest.mark.slow)])
@pytest.mark.parametrize("projection", ["perspective", "orthographic"])
def test_gl_matches_cpu_reference_on_the_humerus(renderer, humerus, size, projection):
    if projection == "perspective":
        views = biplane(1000.0, 700.0, 0.9 * 512 / size, (size, size))
    else:
        views = orthographic_views(["XZ", "YZ"], 0.7 * 512 / size, (size, size))
    for pose in _phantom_cases(humerus):
        for fluoro in views.values():
            ref = raycast(humerus, fluoro, world_from_mesh=pose)
            sil = renderer.render(fluoro, humerus, pose, "silhouette")
            iou = (sil & ref["silhouette"]).sum() / (sil | ref["silhouette"]).sum()
            assert iou >= 0.995
            path = renderer.render(fluoro, humerus, pose, "path_length")
            assert np.abs(path - ref["path_length"]).mean() <= 0.005 * ref["path_length"].max()
            depth = renderer.render(fluoro, humerus, pose, "depth")
            # Where a ray grazes the surface (the outline, and folds where one part hides
            # another) depth jumps between neighbouring pixels and a float32 hair decides
            # which surface is hit: compare where the reference depth is continuous.
            ref_depth = np.nan_to_num(ref["depth"], nan=1e6)
            jump = np.zeros(depth.shape, bool)
            for axis in (0, 1):
                step = np.abs(np.diff(ref_depth, axis=axis)) > 5.0
                jump |= np.pad(step, [(0, 1) if a == axis else (0, 0) for a in (0, 1)])
                jump |= np.pad(step, [(1, 0) if a == axis else (0, 0) for a in (0, 1)])
            both = np.isfinite(depth) & np.isfinite(ref["depth"]) & ~jump
            assert both.sum() > 0.7 * ref["silhouette"].sum()
            assert np.abs(depth[both] - ref["depth"][both]).max() <= 0.1


def test_batches_equal_single_renders_and_views_stack(renderer, humerus):
    views = biplane(1000.0, 700.0, 1.8, (128, 128))
    c = mesh_centroid(humerus)
    poses = np.stack([world_from_mesh([i * 7.0, -i * 3.0, i * 11.0], [i, -i, 2 * i], "thesis", c) for i in range(7)])
    for kind in ("silhouette", "depth", "path_length", "coverage"):
        batch = renderer.render(list(views.values()), humerus, poses, kind)
        assert batch.shape == (7, 2, 128, 128)
        for i in (0, 6):
            for v, fluoro in enumerate(views.values()):
                single = renderer.render(fluoro, humerus, poses[i], kind)
                if kind == "silhouette":
                    assert np.count_nonzero(batch[i, v] != single) <= 2
                else:
                    # Fixed-point interpolation differs by tile position: float32-level agreement.
                    np.testing.assert_allclose(batch[i, v], single, rtol=2e-5, atol=0.02)


def test_batches_larger_than_one_framebuffer(gl_platform):
    fluoro = PerspectiveFluoroscope(1000.0, 1.0, (64, 64))
    sphere = trimesh.creation.icosphere(2, radius=10.0)
    poses = np.stack([world_from_mesh([0, 0, 0], [x, 0, 700.0]) for x in np.linspace(-20, 20, 11)])
    with Renderer(gl_platform, max_framebuffer_px=128) as small:  # 4 tiles per pass: 3 passes
        batch = small.render(fluoro, sphere, poses, "path_length")
        for i in range(11):
            # Interpolation is fixed-point in window coordinates: tiles agree to float32 rounding.
            np.testing.assert_allclose(batch[i], small.render(fluoro, sphere, poses[i], "path_length"), atol=1e-3)
    centres = [np.argwhere(b > 0).mean(axis=0)[1] for b in batch]
    assert np.all(np.diff(centres) > 0)


def test_coverage_is_fractional_at_edges(renderer):
    fluoro = PerspectiveFluoroscope(1000.0, 0.5, (128, 128))
    sphere = trimesh.creation.icosphere(5, radius=15.0)
    pose = world_from_mesh([0, 0, 0], [0.13, 0.0, 700.0])
    cov = renderer.render(fluoro, sphere, pose, "coverage")
    sil = renderer.render(fluoro, sphere, pose, "silhouette")
    assert cov.dtype == np.float32 and cov.min() >= 0 and cov.max() <= 1
    assert np.count_nonzero((cov > 0) & (cov < 1)) > 50
    assert abs(cov.sum() - sil.sum()) < 0.01 * sil.sum()


def test_several_meshes_with_attenuation_add_up(renderer):
    fluoro = orthographic_views(["XZ"], 0.5, (128, 128))["XZ"]
    a = trimesh.creation.box((20, 20, 20))
    b = trimesh.creation.box((10, 40, 10))
    poses = np.stack([np.eye(4), rigid(np.eye(3), [5.0, 0.0, 0.0])])
    both = renderer.render(fluoro, [a, b], poses, "path_length", attenuation=[1.0, 0.5])
    only_a = renderer.render(fluoro, a, poses[0], "path_length")
    only_b = renderer.render(fluoro, b, poses[1], "path_length")
    np.testing.assert_allclose(both, only_a + 0.5 * only_b, atol=1e-3)
    assert both.max() == pytest.approx(20 + 0.5 * 40, abs=1e-3)
    depth = renderer.render(fluoro, [a, b], poses, "depth")
    # Box b reaches 20 mm toward the source (along -Y), box a only 10 mm.
    assert np.nanmin(depth) == pytest.approx(1000.0 - 20.0, abs=1e-3)


def test_empty_and_out_of_view_render_blank(renderer):
    fluoro = PerspectiveFluoroscope(1000.0, 0.5, (64, 64))
    sphere = trimesh.creation.icosphere(2, radius=10.0)
    far_left = world_from_mesh([0, 0, 0], [-500.0, 0, 700.0])
    assert not renderer.render(fluoro, sphere, far_left, "silhouette").any()
    assert np.isnan(renderer.render(fluoro, sphere, far_left, "depth")).all()


def test_bad_input_gives_clear_errors(renderer):
    fluoro = PerspectiveFluoroscope(1000.0, 0.5, (64, 64))
    sphere = trimesh.creation.icosphere(2, radius=10.0)
    with pytest.raises(ValueError, match="behind the X-ray source"):
        renderer.render(fluoro, sphere, world_from_mesh([0, 0, 0], [0, 0, 5.0]), "silhouette")
    with pytest.raises(ValueError, match="unknown render kind"):
        renderer.render(fluoro, sphere, np.eye(4), "xray")
    with pytest.raises(ValueError, match="shape"):
        renderer.render(fluoro, sphere, np.eye(3), "silhouette")
    with pytest.raises(ValueError, match="NaN"):
        renderer.render(fluoro, sphere, np.full((4, 4), np.nan), "silhouette")
    with pytest.raises(ValueError, match="share one image size"):
        renderer.render([fluoro, PerspectiveFluoroscope(1000.0, 0.5, (32, 64))], sphere, np.eye(4))
    with pytest.raises(ValueError, match="triangle mesh"):
        renderer.render(fluoro, trimesh.Trimesh(), np.eye(4))
    with pytest.raises(ValueError, match="attenuation"):
        renderer.render(fluoro, sphere, world_from_mesh([0, 0, 0], [0, 0, 700.0]), "path_length", attenuation=-1)


@pytest.mark.slow
def test_no_resource_growth_over_10000_renders(renderer):
    import resource

    fluoro = PerspectiveFluoroscope(1000.0, 1.0, (64, 64))
    sphere = trimesh.creation.icosphere(1, radius=10.0)
    pose = world_from_mesh([0, 0, 0], [0, 0, 700.0])

    def rss_mb():
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * resource.getpagesize() / 2**20

    for _ in range(500):
        renderer.render(fluoro, sphere, pose, "path_length")
    start = rss_mb()
    for i in range(10_000):
        renderer.render(fluoro, sphere, pose, ("silhouette", "path_length")[i % 2])
    assert rss_mb() - start < 10.0
    assert renderer.resources.cached_framebuffers <= len(("silhouette", "path_length", "depth", "coverage")) * 8


def test_meshes_are_cached_by_content(gl_platform):
    from drrreg.render import GLResources

    fluoro = PerspectiveFluoroscope(1000.0, 1.0, (32, 32))
    pose = world_from_mesh([0, 0, 0], [0, 0, 700.0])
    # A budget of about three small spheres: older meshes are released as new ones come.
    with GLResources(gl_platform, cache_mb=0.07) as resources:
        r = Renderer(resources=resources)
        for _ in range(5):  # equal content, new objects: one upload
            r.render(fluoro, trimesh.creation.icosphere(3, radius=5.0), pose)
        assert r.resources.cached_models == 1
        for radius in np.linspace(4.0, 9.0, 20):
            image = r.render(fluoro, trimesh.creation.icosphere(3, radius=radius), pose, "path_length")
            assert image.max() == pytest.approx(2 * radius, rel=0.02)  # pixel centres miss the centre
        assert 1 <= r.resources.cached_models <= 4
        sphere = trimesh.creation.icosphere(3, radius=5.0)
        small = r.render(fluoro, sphere, pose, "path_length")
        sphere.vertices *= 2.0  # edited in place: uploaded again
        np.testing.assert_allclose(r.render(fluoro, sphere, pose, "path_length").max(), 2 * small.max(), rtol=0.01)
        r.forget(sphere)
        np.testing.assert_allclose(r.render(fluoro, sphere, pose, "path_length").max(), 2 * small.max(), rtol=0.01)


def test_renderers_share_resources(renderer, humerus):
    fluoro = PerspectiveFluoroscope(1000.0, 1.0, (64, 64))
    pose = world_from_mesh([0, 0, 0], [0, 0, 700.0], "thesis", mesh_centroid(humerus))
    with Renderer(resources=renderer.resources) as shared:
        assert shared.platform == renderer.platform
        np.testing.assert_array_equal(shared.render(fluoro, humerus, pose), renderer.render(fluoro, humerus, pose))
    assert not renderer.resources.closed  # closing a sharing renderer leaves the owner's context


def test_beer_lambert_polarity():
    L = np.array([0.0, 10.0])
    np.testing.assert_allclose(beer_lambert(L, 0.1, "dark"), np.exp([-0.0, -1.0]), rtol=1e-6)
    np.testing.assert_allclose(beer_lambert(L, 0.1, "bright"), 1 - np.exp([-0.0, -1.0]), rtol=1e-6)
    with pytest.raises(ValueError):
        beer_lambert(L, 0.1, "grey")


def test_a_rig_renders_to_a_dict_of_views(renderer, humerus):
    views = biplane(1000.0, 700.0, 1.8, (128, 128))
    pose = np.eye(4)
    images = renderer.render(views, humerus, pose, "silhouette")
    assert list(images) == ["A", "B"]
    for name, fluoro in views.items():
        np.testing.assert_array_equal(images[name], renderer.render(fluoro, humerus, pose, "silhouette"))
    batch = renderer.render(views, humerus, np.stack([pose, pose]), "silhouette")
    assert batch["B"].shape == (2, 128, 128)


# --- a lost GL context ---------------------------------------------------
def _lose_context(renderer, how, monkeypatch, times=1):
    """Make the renderer's context fail the next `times` tries, the way `how` names; count the tries."""
    from OpenGL import GL
    from OpenGL.error import GLError

    from drrreg.render import Context, ContextLostError

    calls = {"n": 0}
    if how == "released":  # destroyed behind the renderer's back: make_current fails
        renderer.resources.context.release()
        if times > 1:
            def refuse(context):  # every context, the recreated one too, is lost at once
                calls["n"] += 1
                context.release()
                raise ContextLostError("simulated: the context cannot be made current")

            monkeypatch.setattr(Context, "make_current", refuse)
        return calls
    name = "glReadPixels" if how == "readback" else "glGetError"
    real = getattr(GL, name)

    def failing(*args):
        calls["n"] += 1
        if calls["n"] > times:
            return real(*args)
        if how == "readback":
            raise GLError(err=GL.GL_CONTEXT_LOST, baseOperation=real)
        return GL.GL_CONTEXT_LOST

    monkeypatch.setattr(GL, name, failing)
    return calls


def _recovery_scene():
    fluoro = PerspectiveFluoroscope(1000.0, 1.0, (64, 48))
    meshes = [trimesh.creation.icosphere(2, radius=10.0), trimesh.creation.box((8, 30, 8))]
    poses = np.stack([world_from_mesh([0, 0, 0], [-5.0, 0, 700.0]), world_from_mesh([0, 0, 30], [8.0, 2.0, 690.0])])
    return fluoro, meshes, poses


@pytest.mark.parametrize("how", ["released", "readback", "context_lost"])
@pytest.mark.parametrize("kind", ["silhouette", "path_length"])
def test_a_lost_context_is_recreated_once_with_one_warning(gl_platform, monkeypatch, caplog, kind, how):
    import logging

    fluoro, meshes, poses = _recovery_scene()
    other = trimesh.creation.icosphere(1, radius=6.0)
    with Renderer(gl_platform) as r:
        before = r.render(fluoro, meshes, poses, kind)
        other_before = r.render(fluoro, other, poses[0], kind)
        old_context = r.resources.context
        _lose_context(r, how, monkeypatch)
        with caplog.at_level(logging.WARNING, logger="drrreg.render.resources"):
            after = r.render(fluoro, meshes, poses, kind)
            again = r.render(fluoro, meshes, poses, kind)
            other_after = r.render(fluoro, other, poses[0], kind)  # cached before: re-uploads lazily
        assert r.resources.context is not old_context and r.platform == gl_platform
        np.testing.assert_array_equal(after, before)
        np.testing.assert_array_equal(again, before)
        np.testing.assert_array_equal(other_after, other_before)
    records = [rec for rec in caplog.records if rec.name == "drrreg.render.resources"]
    assert len(records) == 1 and records[0].levelno == logging.WARNING
    message = records[0].getMessage()
    assert "\n" not in message
    assert message.startswith(f"drrreg: the GL context ({gl_platform}) was lost")
    assert "re-uploaded 2 mesh(es)" in message and "results are unaffected" in message


@pytest.mark.parametrize("how", ["released", "readback"])
@pytest.mark.parametrize("kind", ["silhouette", "path_length"])
def test_a_context_that_dies_twice_gives_one_clear_error(gl_platform, monkeypatch, caplog, kind, how):
    from OpenGL.error import GLError

    from drrreg.render import ContextLostError, GLUnavailableError

    fluoro, meshes, poses = _recovery_scene()
    r = Renderer(gl_platform)
    r.render(fluoro, meshes, poses, kind)
    calls = _lose_context(r, how, monkeypatch, times=100)
    with pytest.raises(GLUnavailableError, match="died twice") as info:
        r.render(fluoro, meshes, poses, kind)
    assert "GL driver" in str(info.value) and "memory" in str(info.value)
    assert isinstance(info.value.__cause__, ContextLostError if how == "released" else GLError)
    assert calls["n"] == 2  # the first try and one retry: no loop
    assert not [rec for rec in caplog.records if rec.name == "drrreg.render.resources"]
    with pytest.raises(RuntimeError, match="closed"):
        r.render(fluoro, meshes, poses, kind)
    r.close()  # nothing left to release: no GL call on the dead context
