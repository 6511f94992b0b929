"""GL ray-marched volume DRRs against hand-computed chords and the CPU reference (map_coordinates)."""

from pathlib import Path

import numpy as np
import pytest
import scipy.ndimage

from drrreg.errors import GeometryError, InputError
from drrreg.fluoroscope import OrthographicFluoroscope, PerspectiveFluoroscope, world_from_source_looking_at
from drrreg.pose import rigid, world_from_mesh
from drrreg.render import VolumeRenderer, beer_lambert
from drrreg.render.reference import volume_line_integrals
from drrreg.volume import Volume

VOXEL_MM = (0.4, 0.5, 0.7)  # along i, j, k
ROOT = Path(__file__).resolve().parent.parent
# ../shared beside the checkout (or beside the worktrees' folder).
WRIST_RADIUS = next((p for p in (root / "shared/data/autoscoper_wrist/volumes/rad_dcm_cropped.tif"
                                 for root in (ROOT.parent, ROOT.parent.parent)) if p.exists()), None)

VIEWS = {
    "perspective": PerspectiveFluoroscope(
        1000.0, 0.25, (64, 48), principal_point_px=(30.2, 25.7),
        world_from_source=world_from_source_looking_at([30.0, -600.0, 40.0], [0.0, 0.0, 0.0], up=(0.2, 0.0, 1.0))),
    "orthographic": OrthographicFluoroscope(
        (0.3, 0.35), (64, 48), principal_point_px=(31.3, 22.1),
        world_from_detector=world_from_source_looking_at([0.0, 0.0, -100.0], [0.0, 0.0, 0.0], up=(0.0, 1.0, 0.3))),
}


@pytest.fixture(scope="module")
def volume_renderer(renderer):
    return VolumeRenderer(resources=renderer.resources)


def _bone(shape, seed: int, voxel_mm=VOXEL_MM) -> Volume:
    """A CT-like test volume: a textured ellipsoid with a soft edge, exactly 0 around it."""
    rng = np.random.default_rng(seed)
    centre = (np.array(shape) - 1) / 2
    r2 = sum(((x - c) / (0.42 * n)) ** 2 for x, c, n in zip(np.indices(shape, dtype=float), centre, shape))
    shell = scipy.ndimage.gaussian_filter((r2 < 1).astype(float), 1.5)
    texture = np.clip(1 + 5 * scipy.ndimage.gaussian_filter(rng.standard_normal(shape), 2.0), 0.2, None)
    values = 0.03 * shell * texture
    values[values < 1e-3 * values.max()] = 0
    mesh_from_voxel = np.diag([*voxel_mm, 1.0])
    mesh_from_voxel[:3, 3] = -mesh_from_voxel[:3, :3] @ (np.array(shape[::-1]) - 1) / 2  # centred
    return Volume(values.astype(np.float32), mesh_from_voxel)


def _assert_matches_reference(image, reference, min_coverage=0.2):
    significant = reference > 0.05 * reference.max()
    assert significant.mean() > min_coverage  # the test sees the volume
    relative = np.abs(image - reference)[significant] / reference[significant]
    assert relative.max() < 0.005
    assert np.abs(image - reference)[~significant].max() < 0.005 * reference.max()


@pytest.mark.parametrize("projection", ["perspective", "orthographic"])
def test_gl_matches_cpu_reference_for_an_oblique_pose(volume_renderer, projection):
    fluoro = VIEWS[projection]
    volume = _bone((40, 32, 28), seed=0)
    pose = world_from_mesh([25.0, -35.0, 50.0], [1.0, 2.0, 3.0])
    image = volume_renderer.render(fluoro, volume, pose)
    assert image.dtype == np.float32 and image.shape == (48, 64)
    _assert_matches_reference(image, volume_line_integrals(volume, fluoro, pose, step_voxels=0.05))


@pytest.mark.parametrize("projection", ["perspective", "orthographic"])
def test_several_volumes_add_up_each_with_its_pose(volume_renderer, projection):
    fluoro = VIEWS[projection]
    volumes = [_bone((40, 32, 28), seed=1), _bone((24, 20, 36), seed=2, voxel_mm=(0.6, 0.3, 0.45))]
    poses = np.stack([world_from_mesh([10.0, 0.0, -20.0], [-4.0, 1.0, 0.0]),
                      world_from_mesh([-30.0, 40.0, 15.0], [5.0, -2.0, 3.0])])
    image = volume_renderer.render(fluoro, volumes, poses)
    _assert_matches_reference(image, volume_line_integrals(volumes, fluoro, poses, step_voxels=0.05))
    separate = sum(volume_renderer.render(fluoro, v, p) for v, p in zip(volumes, poses))
    np.testing.assert_allclose(image, separate, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("projection", ["perspective", "orthographic"])
def test_line_integrals_change_continuously_with_the_pose(volume_renderer, projection):
    # Turns of 0.002 deg of a volume of voxel-sized texture, whose integrals the half-voxel quadrature
    # misses by up to a few percent: that error must change smoothly with the pose, so every pixel's
    # second differences stay at float32's rounding (below 1e-4 of the image's maximum).  Equal steps
    # between the box's faces, their count jumping as a chord crosses a multiple of the step, gave
    # jumps of 1-2e-3 at every turn.
    rng = np.random.default_rng(3)
    shape = (40, 32, 28)
    mesh_from_voxel = np.diag([*VOXEL_MM, 1.0])
    mesh_from_voxel[:3, 3] = -mesh_from_voxel[:3, :3] @ (np.array(shape[::-1]) - 1) / 2
    volume = Volume(rng.uniform(0.01, 0.05, shape).astype(np.float32), mesh_from_voxel)
    angles = np.arange(40) * 0.002
    poses = np.stack([world_from_mesh([25.0 + a, -35.0, 50.0 + 0.5 * a], [1.0, 2.0, 3.0]) for a in angles])
    images = volume_renderer.render(VIEWS[projection], volume, poses).astype(np.float64)
    inside = images.min(axis=0) > 0.2 * images.max()
    assert inside.mean() > 0.5
    second = np.abs(images[2:] - 2 * images[1:-1] + images[:-2])[:, inside]
    assert second.max() < 2e-4 * images.max()


def test_cpu_reference_is_the_same_in_chunks():
    # The reference marches its rays in chunks of at most max_samples samples: any chunking gives one image,
    # a chunk smaller than one ray's cells included (it then holds that ray alone).
    rng = np.random.default_rng(5)
    shape = (20, 16, 14)
    mesh_from_voxel = np.diag([*VOXEL_MM, 1.0])
    mesh_from_voxel[:3, 3] = -mesh_from_voxel[:3, :3] @ (np.array(shape[::-1]) - 1) / 2
    volume = Volume(rng.uniform(0.01, 0.05, shape).astype(np.float32), mesh_from_voxel)
    fluoro = OrthographicFluoroscope(0.2, (48, 40))
    pose = world_from_mesh([20.0, -30.0, 40.0], [0.5, -0.3, 0.0])
    whole = volume_line_integrals(volume, fluoro, pose)
    assert (whole > 0).mean() > 0.2
    for max_samples in (997, 5):
        np.testing.assert_array_equal(volume_line_integrals(volume, fluoro, pose, max_samples=max_samples), whole)


def test_uniform_box_integrates_to_mu_times_chord(volume_renderer):
    # 10 x 8 x 6 voxels: the box spans the centres plus half a voxel, 4.0 x 4.0 x 4.2 mm.
    mu = 0.05
    shape = (6, 8, 10)
    extent = np.array(shape[::-1]) * VOXEL_MM
    mesh_from_voxel = np.diag([*VOXEL_MM, 1.0])
    mesh_from_voxel[:3, 3] = -mesh_from_voxel[:3, :3] @ (np.array(shape[::-1]) - 1) / 2
    box = Volume(np.full(shape, mu, np.float32), mesh_from_voxel)
    # Parallel rays 30 deg off the box's z axis: those through both z faces have chord 4.2 mm / cos 30.
    tilt = np.radians(30.0)
    fluoro = OrthographicFluoroscope(0.05, (160, 160), world_from_detector=rigid(
        [[np.cos(tilt), 0, np.sin(tilt)], [0, 1, 0], [-np.sin(tilt), 0, np.cos(tilt)]], [-50 * np.sin(tilt), 0, -50 * np.cos(tilt)]))
    image = volume_renderer.render(fluoro, box, np.eye(4))
    origins, directions = fluoro.rays()
    chord = extent[2] / directions[:, 2]
    t_entry = (-extent[2] / 2 - origins[:, 2]) / directions[:, 2]
    entry, exit_ = origins + t_entry[:, None] * directions, origins + (t_entry + chord)[:, None] * directions
    through_z = np.all(np.abs(np.stack([entry, exit_])[..., :2]) < extent[:2] / 2 - 0.01, axis=(0, 2))
    assert through_z.sum() > 500
    np.testing.assert_allclose(image.ravel()[through_z], mu * extent[2] / np.cos(tilt), rtol=1e-4)
    # Every ray, through any faces: the detector integral of the line integrals is mu times the volume.
    assert image.sum() * 0.05**2 == pytest.approx(mu * np.prod(extent), rel=0.01)
    assert volume_line_integrals(box, fluoro, np.eye(4)).sum() * 0.05**2 == pytest.approx(mu * np.prod(extent), rel=0.01)


def test_perspective_chord_through_a_uniform_box(volume_renderer):
    mu = 0.02
    box = Volume(np.full((20, 20, 20), mu, np.float32), np.diag([1.0, 1.0, 1.0, 1.0]))  # box -0.5 .. 19.5 mm
    fluoro = PerspectiveFluoroscope(1000.0, 0.5, (64, 64), principal_point_px=(9.5, 9.5))
    # Posed at (-9.5, -9.5, 700): x and y within +-10 mm, z from 699.5 to 719.5 in the source frame.
    image = volume_renderer.render(fluoro, box, world_from_mesh([0, 0, 0], [-9.5, -9.5, 700.0]))
    # Pixel (0, 0): direction (-9.5 * 0.5, -9.5 * 0.5, 1000), in through z = 699.5 and out through 719.5.
    direction = np.array([-9.5 * 0.5, -9.5 * 0.5, 1000.0])
    assert image[0, 0] == pytest.approx(mu * 20.0 * np.linalg.norm(direction) / direction[2], rel=1e-4)
    assert image[9, 9] == pytest.approx(mu * 20.0 * np.linalg.norm([0.25, 0.25, 1000.0]) / 1000.0, rel=1e-4)


def test_a_mirrored_voxel_frame_renders_the_same_bone(volume_renderer):
    fluoro = VIEWS["perspective"]
    volume = _bone((40, 32, 28), seed=3)
    flip_i = np.diag([-1.0, 1.0, 1.0, 1.0])
    flip_i[0, 3] = volume.attenuation_per_mm.shape[2] - 1  # voxel i -> ni - 1 - i
    mirrored = Volume(np.ascontiguousarray(volume.attenuation_per_mm[:, :, ::-1]), volume.mesh_from_voxel @ flip_i)
    pose = world_from_mesh([5.0, 10.0, -20.0], [0.0, 0.0, 0.0])
    np.testing.assert_allclose(volume_renderer.render(fluoro, mirrored, pose), volume_renderer.render(fluoro, volume, pose),
                               rtol=1e-4, atol=1e-5)


def test_batches_and_views_equal_single_renders(volume_renderer):
    views = [VIEWS["perspective"], PerspectiveFluoroscope(1000.0, 0.25, (64, 48), world_from_source=world_from_source_looking_at(
        [-500.0, -300.0, 0.0], [0.0, 0.0, 0.0]))]
    volume = _bone((40, 32, 28), seed=4)
    poses = np.stack([world_from_mesh([a, 0.0, 10.0], [0.0, 1.0, 2.0]) for a in (0.0, 15.0, 30.0)])
    batch = volume_renderer.render(views, volume, poses)
    assert batch.shape == (3, 2, 48, 64)
    # Not bit-equal: a tile's place in the framebuffer moves the rasterised entry and exit by float rounding.
    for b in range(3):
        for v in range(2):
            np.testing.assert_allclose(batch[b, v], volume_renderer.render(views[v], volume, poses[b]), rtol=1e-4, atol=1e-5)
    rig = volume_renderer.render({"A": views[0], "B": views[1]}, volume, poses[0])
    np.testing.assert_array_equal(rig["B"], volume_renderer.render(views, volume, poses[0])[1])


def test_batches_larger_than_one_framebuffer(gl_platform):
    volume = _bone((20, 16, 14), seed=5)
    fluoro = PerspectiveFluoroscope(1000.0, 0.25, (64, 48))
    poses = np.stack([world_from_mesh([0.0, 0.0, a], [0.0, 0.0, 700.0]) for a in np.linspace(0, 90, 7)])
    with VolumeRenderer(gl_platform, max_framebuffer_px=128) as small:  # two 64 x 48 tiles a pass
        batch = small.render(fluoro, volume, poses)
        for b in range(len(poses)):
            np.testing.assert_allclose(batch[b], small.render(fluoro, volume, poses[b]), rtol=1e-4, atol=1e-5)
        assert batch[-1].max() > 0


def test_intensity_is_beer_lambert_of_the_line_integral(volume_renderer):
    fluoro = VIEWS["orthographic"]
    volume = _bone((40, 32, 28), seed=6)
    line = volume_renderer.render(fluoro, volume, np.eye(4))
    for polarity in ("dark", "bright"):
        np.testing.assert_allclose(volume_renderer.render(fluoro, volume, np.eye(4), "intensity", polarity),
                                   beer_lambert(line, 1.0, polarity), rtol=1e-6)


def test_voxels_upload_once_per_content(volume_renderer):
    fluoro = VIEWS["orthographic"]
    volume = _bone((20, 16, 14), seed=7)
    resources = volume_renderer.resources
    first = volume_renderer.render(fluoro, volume, np.eye(4))
    before = resources.cached_models
    same = Volume(volume.attenuation_per_mm.copy(), volume.mesh_from_voxel)  # equal content, another array
    np.testing.assert_array_equal(volume_renderer.render(fluoro, same, np.eye(4)), first)
    assert resources.cached_models == before
    with pytest.raises(ValueError, match="read-only"):  # content cannot change under the cache
        volume.attenuation_per_mm[...] *= 2.0
    double = Volume(2 * volume.attenuation_per_mm, volume.mesh_from_voxel)  # new content uploads anew
    np.testing.assert_allclose(volume_renderer.render(fluoro, double, np.eye(4)), 2 * first, rtol=1e-5, atol=1e-7)
    assert resources.cached_models == before + 1


def test_empty_and_out_of_view_volumes_render_blank(volume_renderer):
    fluoro = VIEWS["perspective"]
    empty = Volume(np.zeros((8, 8, 8), np.float32), np.eye(4))
    assert not volume_renderer.render(fluoro, empty, np.eye(4)).any()
    far_left = rigid(np.eye(3), fluoro.world_from_source[:3, 0] * 500.0)
    assert not volume_renderer.render(fluoro, _bone((20, 16, 14), seed=8), far_left).any()


def test_bad_input_gives_clear_errors(volume_renderer):
    fluoro = VIEWS["perspective"]
    volume = _bone((20, 16, 14), seed=9)
    for z_mm in (2.0, -20.0):  # across the source plane, and wholly behind it
        with pytest.raises(GeometryError, match="behind the X-ray source"):
            volume_renderer.render(fluoro, volume, fluoro.world_from_source @ rigid(np.eye(3), [0, 0, z_mm]))
    with pytest.raises(InputError, match="must be a drrreg.volume.Volume"):
        volume_renderer.render(fluoro, [volume, np.ones((4, 4, 4), np.float32)], np.stack([np.eye(4)] * 2))
    with pytest.raises(InputError, match="unknown volume render kind"):
        volume_renderer.render(fluoro, volume, np.eye(4), "depth")
    with pytest.raises(ValueError, match="shape"):
        volume_renderer.render(fluoro, [volume, volume], np.eye(4))


@pytest.mark.skipif(WRIST_RADIUS is None, reason="the autoscoper_wrist data (../shared) is absent")
@pytest.mark.slow
def test_the_wrist_radius_ct_matches_the_reference(volume_renderer):
    import tifffile

    values = tifffile.imread(WRIST_RADIUS).astype(np.float32) * np.float32(0.05 / 4095)
    mesh_from_voxel = np.diag([0.39625, 0.39625, 0.625, 1.0])
    radius = Volume(values, mesh_from_voxel)
    fluoro = PerspectiveFluoroscope(1000.0, 1.0, (96, 96), principal_point_px=(47.5, 47.5))
    pose = world_from_mesh([30.0, 60.0, 20.0], [0.0, 0.0, 900.0], "thesis", radius.mesh_from_voxel[:3, :3] @
                           (np.array(values.shape[::-1]) - 1) / 2)
    # The same steps as the reference's: the same quadrature, whatever the bricks skip.
    image = volume_renderer.render(fluoro, radius, pose)
    _assert_matches_reference(image, volume_line_integrals(radius, fluoro, pose, step_voxels=0.5), min_coverage=0.1)
    # Real CT's sharp bone edges need a quarter-voxel step for 0.5% of the converged integral
    # (half a voxel: about 1% at worst, 0.3% at the 99th percentile).
    image = volume_renderer.render(fluoro, radius, pose, step_voxels=0.25)
    _assert_matches_reference(image, volume_line_integrals(radius, fluoro, pose, step_voxels=0.05), min_coverage=0.1)
