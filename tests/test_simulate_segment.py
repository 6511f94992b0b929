"""In-vivo-like simulation and segmentation inside an ROI."""

import numpy as np
import pytest

from drrreg.fluoroscope import single_plane
from drrreg.phantoms import load_phantom
from drrreg.pose import world_from_mesh
from drrreg.segmentation import roi_from_box, roi_from_polygon, segment_bone
from drrreg.synthetic import nominal_geometry, simulate_fluoroscopy


@pytest.fixture(scope="module")
def sim(renderer):
    pose = world_from_mesh([0, 0, 0], [0, 0, -60], "thesis", [0, 0, 0])
    fluoro = single_plane(1000, 700, 1.2, (256, 256))["A"]
    return simulate_fluoroscopy(renderer, load_phantom("humerus"), pose, fluoro,
                                others=[(load_phantom("scapula"), pose, 0.9)], seed=3)


def test_simulated_image_looks_like_fluoroscopy(sim):
    image, bone = sim.image, sim.bone_mask
    assert image.dtype == np.uint8 and image.shape == (256, 256)
    assert bone.any() and (~bone).any()
    assert image[bone].mean() < image[~bone].mean() - 30  # bone dark
    # Quantum noise: neighbouring background pixels differ.
    flat = image[200:230, 20:50].astype(float)
    assert 0 < np.std(np.diff(flat, axis=1)) < 20


def test_simulation_is_seeded(renderer, sim):
    again = simulate_fluoroscopy(renderer, load_phantom("humerus"), sim.world_from_mesh, sim.true_fluoroscope,
                                 others=[(load_phantom("scapula"), sim.world_from_mesh, 0.9)], seed=3)
    np.testing.assert_array_equal(again.image, sim.image)


def test_nominal_geometry_differs_from_the_truth(sim):
    true, nominal = sim.true_fluoroscope, sim.nominal_fluoroscope
    assert nominal.source_to_image_mm == pytest.approx(1.03 * true.source_to_image_mm)
    assert nominal.principal_point_px != true.principal_point_px
    assert nominal_geometry(true, 0.0, (0, 0)).projection_matrix == pytest.approx(true.projection_matrix)


@pytest.mark.parametrize("method, min_iou", [("otsu", 0.55), pytest.param("chan_vese", 0.7, marks=pytest.mark.slow),
                                             pytest.param("geodesic", 0.5, marks=pytest.mark.slow)])  # otsu: a baseline
def test_segmentation_finds_the_bone_in_its_roi(sim, method, min_iou):
    roi = roi_from_box((256, 256), (80, 30, 180, 255))
    mask = segment_bone(sim.image, roi, method)
    truth = sim.bone_mask & roi
    assert not (mask & ~roi).any()
    assert (mask & truth).sum() / (mask | truth).sum() >= min_iou


def test_segmentation_errors(sim):
    roi = roi_from_box((256, 256), (80, 30, 180, 255))
    with pytest.raises(ValueError, match="unknown segmentation method"):
        segment_bone(sim.image, roi, "watershed")
    with pytest.raises(ValueError, match="shape"):
        segment_bone(sim.image, roi[:100], "otsu")
    with pytest.raises(ValueError, match="seed point"):
        segment_bone(sim.image, roi, "otsu", seed_uv=(82, 32))
    with pytest.raises(ValueError, match="no pixel"):
        roi_from_box((256, 256), (300, 300, 400, 400))
    with pytest.raises(ValueError, match="u_max > u_min"):
        roi_from_box((256, 256), (50, 50, 10, 100))
    with pytest.raises(ValueError, match="no pixel centre"):
        roi_from_polygon((256, 256), [[0.1, 0.1], [0.3, 0.1], [0.2, 0.3]])
    bad = sim.image.astype(float)
    bad[100, 100] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        segment_bone(bad, roi, "otsu")
