"""Tests of drrreg.synthetic.ct: synthetic CT volumes of the phantoms and the target bone's models."""

import doctest

import numpy as np
import pytest
import trimesh
from scipy import ndimage
from scipy.spatial import cKDTree

import drrreg.synthetic.ct
from drrreg.errors import InputError
from drrreg.phantoms import load_phantom
from drrreg.synthetic import (
    MU_CORTICAL_PER_MM,
    MU_FAT_PER_MM,
    MU_MARROW_PER_MM,
    MU_MUSCLE_PER_MM,
    MU_CANCELLOUS_PER_MM,
    phantom_ct,
    target_model,
)

SPACING_MM = 1.0


@pytest.fixture(scope="module")
def ct():
    return phantom_ct("humerus", spacing_mm=SPACING_MM, seed=3)


@pytest.fixture(scope="module")
def humerus():
    return load_phantom("humerus")


def sample(volume, points_mm, order=1):
    """Attenuation at points (N, 3) in mm, interpolated between voxel centres."""
    voxel_from_mesh = np.linalg.inv(volume.mesh_from_voxel)
    ijk = points_mm @ voxel_from_mesh[:3, :3].T + voxel_from_mesh[:3, 3]
    return ndimage.map_coordinates(volume.attenuation_per_mm, ijk[:, ::-1].T, order=order)


def mid_shaft(humerus, n=40):
    """Surface points of the humerus around mid-shaft (|z| < 10 mm) and their outward normals."""
    v, normals = humerus.vertices, humerus.vertex_normals
    near = np.flatnonzero((np.abs(v[:, 2]) < 10.0) & (np.abs(normals[:, 2]) < 0.3))
    pick = near[np.linspace(0, len(near) - 1, n).astype(int)]
    return v[pick], normals[pick]


def test_volume_layout(ct):
    a = ct.volume.attenuation_per_mm
    assert a.dtype == np.float32 and a.flags.c_contiguous and ct.labels.shape == a.shape
    np.testing.assert_allclose(np.diag(ct.volume.mesh_from_voxel)[:3], SPACING_MM)
    assert ct.structures == ("air", "soft_tissue", "rib", "humerus", "scapula") and ct.target == "humerus"
    assert np.all(a >= 0) and a.max() <= MU_CORTICAL_PER_MM * 1.001
    faces = [a[0], a[-1], a[:, 0], a[:, -1], a[:, :, 0], a[:, :, -1]]
    assert max(face.max() for face in faces) == 0.0  # air all around: the skin is not cut by the volume's box


def test_structures_where_the_meshes_put_them(ct, humerus):
    surface, normal = mid_shaft(humerus)
    cortex = sample(ct.volume, surface - 1.0 * normal)  # 1 mm deep: inside the 3 mm mid-shaft cortex
    soft = sample(ct.volume, surface + 8.0 * normal)  # 8 mm out: inside the 15 mm envelope
    # Marrow: the centre of the shaft's cross-section, averaged over a few voxels against the texture.
    centre = np.array([*surface[:, :2].mean(axis=0), 0.0])
    marrow = sample(ct.volume, centre + np.mgrid[-1:2, -1:2, -1:2].reshape(3, -1).T * SPACING_MM).mean()
    assert np.all(cortex > 0.9 * MU_CORTICAL_PER_MM)
    assert MU_MARROW_PER_MM * 0.95 < marrow < MU_CANCELLOUS_PER_MM * 1.05
    assert np.mean((soft >= MU_FAT_PER_MM * 0.999) & (soft <= MU_MUSCLE_PER_MM * 1.001)) > 0.9  # ribs may pass
    assert ct.volume.attenuation_per_mm[0, 0, 0] == 0.0 and ct.labels[0, 0, 0] == 0  # a corner: air
    assert cortex.min() > marrow > soft.max() > 0.0
    index = np.rint((centre - ct.volume.mesh_from_voxel[:3, 3]) / SPACING_MM).astype(int)
    assert ct.structures[ct.labels[index[2], index[1], index[0]]] == "humerus"


def test_bones_have_the_meshes_volumes(ct, humerus):
    voxel_mm3 = SPACING_MM**3
    assert ct.mask("humerus").sum() * voxel_mm3 == pytest.approx(humerus.volume, rel=0.02)
    assert ct.mask("scapula").sum() * voxel_mm3 == pytest.approx(load_phantom("scapula").volume, rel=0.03)
    assert ct.mask("rib").sum() > 0 and ct.mask("soft_tissue").sum() > ct.mask("humerus").sum()


@pytest.mark.slow
def test_seeded():
    a, b = (phantom_ct("scapula", spacing_mm=2.5, seed=11, n_ribs=2) for _ in range(2))
    assert np.array_equal(a.volume.attenuation_per_mm, b.volume.attenuation_per_mm)
    assert np.array_equal(a.labels, b.labels)
    c = phantom_ct("scapula", spacing_mm=2.5, seed=12, n_ribs=2)
    assert not np.array_equal(a.volume.attenuation_per_mm, c.volume.attenuation_per_mm)


def test_without_other_bone_or_ribs():
    ct = phantom_ct("humerus", spacing_mm=2.0, other_bone=False, n_ribs=0)
    assert not ct.mask("scapula").any() and not ct.mask("rib").any() and ct.mask("humerus").any()


@pytest.mark.slow
def test_target_model_is_resampled_and_keeps_the_mass(ct, humerus):
    volume, mesh = target_model(ct, spacing_mm=0.8, rotation_deg=(6.0, -4.0, 3.0))
    model_axes = volume.mesh_from_voxel[:3, :3]
    assert not np.allclose(model_axes, ct.volume.mesh_from_voxel[:3, :3])
    np.testing.assert_allclose(np.linalg.norm(model_axes, axis=0), 0.8)
    ct_mass = np.where(ct.mask("humerus"), ct.volume.attenuation_per_mm, 0.0).sum() * SPACING_MM**3
    model_mass = volume.attenuation_per_mm.astype(float).sum() * 0.8**3
    assert model_mass == pytest.approx(ct_mass, rel=0.01)
    assert mesh.is_watertight and mesh.body_count == 1
    assert mesh.volume == pytest.approx(humerus.volume, rel=0.02)
    # Same frame as the phantom: the surfaces lie within a voxel of each other (distances to dense
    # samples of the phantom's surface, about 0.3 mm apart).
    samples, _ = trimesh.sample.sample_surface(humerus, 400000, seed=0)
    distance, _ = cKDTree(samples).query(mesh.vertices[::10])
    assert np.median(distance) < 0.5 and distance.max() < 2.0


def test_bad_arguments():
    with pytest.raises(InputError, match="target"):
        phantom_ct("femur")
    with pytest.raises(InputError, match="spacing_mm"):
        phantom_ct("humerus", spacing_mm=0.0)
    with pytest.raises(InputError, match="n_ribs"):
        phantom_ct("humerus", n_ribs=2.5)


def test_docstring_examples():
    result = doctest.testmod(drrreg.synthetic.ct, optionflags=doctest.NORMALIZE_WHITESPACE)
    assert result.failed == 0 and result.attempted > 0
