"""The bundled humerus and scapula phantoms: closed, plausible, asymmetric, deterministic."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from drrreg import phantoms
from drrreg.mesh import load_mesh, mesh_centroid


@pytest.fixture(scope="module")
def humerus():
    return load_mesh(phantoms.phantom_path("humerus"))


@pytest.fixture(scope="module")
def scapula():
    return load_mesh(phantoms.phantom_path("scapula"))


@pytest.fixture(scope="module")
def coarse():
    """Low-resolution phantoms generated here (the committed files are the defaults)."""
    return {
        "humerus": phantoms.humerus_phantom(face_count=4000, spacing_mm=2.0),
        "scapula": phantoms.scapula_phantom(face_count=4000, spacing_mm=2.0),
    }


def sample(mesh, n=20000, seed=0):
    points, _ = trimesh.sample.sample_surface(mesh, n, seed=seed)
    return points


def chamfer(a, b):
    """Mean of the two mean nearest-neighbour distances and the 99th percentile, mm."""
    da = cKDTree(b).query(a)[0]
    db = cKDTree(a).query(b)[0]
    return 0.5 * (da.mean() + db.mean()), max(np.percentile(da, 99), np.percentile(db, 99))


def fit_sphere(points):
    A = np.column_stack([2.0 * points, np.ones(len(points))])
    x = np.linalg.lstsq(A, (points**2).sum(axis=1), rcond=None)[0]
    center = x[:3]
    return center, float(np.sqrt(x[3] + center @ center))


# --------------------------------------------------------------------------
# the committed meshes
# --------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["humerus", "scapula"])
def test_committed_phantom_is_a_closed_solid(name, humerus, scapula):
    mesh = {"humerus": humerus, "scapula": scapula}[name]
    assert mesh.is_watertight
    assert mesh.is_winding_consistent
    assert mesh.volume > 0
    assert mesh.body_count == 1
    assert 20000 <= len(mesh.faces) <= 40000
    assert len(mesh.faces) == {"humerus": phantoms.HUMERUS_FACES, "scapula": phantoms.SCAPULA_FACES}[name]
    assert mesh.euler_number == 2  # a sphere-like surface, no handles or tunnels


def test_committed_files_are_binary_stl():
    for name in ("humerus", "scapula"):
        data = phantoms.phantom_path(name).read_bytes()
        assert not data.startswith(b"solid")
        n = int(np.frombuffer(data[80:84], "<u4")[0])
        assert len(data) == 84 + 50 * n


def test_humerus_frame_and_size(humerus):
    np.testing.assert_allclose(mesh_centroid(humerus), 0.0, atol=0.5)
    lo, hi = humerus.bounds
    size = hi - lo
    assert 290 <= size[2] <= 310  # length along +Z
    assert 55 <= size[0] <= 80  # epicondylar / proximal width
    assert 40 <= size[1] <= 60
    assert size[2] > 4 * size[0]
    # head at the top (+Z): the proximal end is the wide, bulky one
    top = humerus.vertices[humerus.vertices[:, 2] > hi[2] - 60]
    bottom = humerus.vertices[humerus.vertices[:, 2] < lo[2] + 60]
    assert np.ptp(top[:, 1]) > np.ptp(bottom[:, 1])  # the head is deep, the condyles are flat
    # mid-shaft diameter 20-25 mm
    mid = humerus.vertices[np.abs(humerus.vertices[:, 2] - (lo[2] + 0.5 * size[2])) < 2.0]
    assert 19 <= np.ptp(mid[:, 0]) <= 26 and 19 <= np.ptp(mid[:, 1]) <= 26


def test_humerus_head(humerus):
    v = humerus.vertices
    top = v[:, 2].max()
    cap = v[(v[:, 2] > top - 20) & (v[:, 0] < -8)]
    center, radius = fit_sphere(cap)
    assert 21.0 <= radius <= 25.0  # about 45 mm across
    assert np.abs(np.linalg.norm(cap - center, axis=1) - radius).max() < 1.0  # really spherical
    # the head sits medial (-X) and posterior (-Y, retroversion) of the shaft axis
    shaft = v[np.abs(v[:, 2] - (top - 90.0)) < 2.0]
    axis_xy = 0.5 * (shaft.min(axis=0) + shaft.max(axis=0))[:2]
    offset = center[:2] - axis_xy
    assert offset[0] < -2.0 and offset[1] < -2.0
    # its articular pole (farthest from the shaft axis and the greater tubercle) points medially up
    assert v[:, 2].argmax() in np.flatnonzero(v[:, 0] < 0)


def test_humerus_distal_end(humerus):
    v = humerus.vertices
    distal = v[v[:, 2] < v[:, 2].min() + 45]
    # medial epicondyle (-X) is more prominent than the lateral one (+X)
    assert -distal[:, 0].min() > distal[:, 0].max() + 4.0
    # the condyles project anteriorly (+Y) of the posterior olecranon fossa side
    assert distal[:, 1].max() > 12.0


def test_scapula_articulates_with_the_humerus(humerus, scapula):
    lo, hi = scapula.bounds
    assert 150 <= hi[2] - lo[2] <= 180  # acromion to inferior angle
    assert hi[0] < humerus.bounds[1][0]  # nothing lateral of the humerus
    assert mesh_centroid(scapula)[0] < -40  # the blade is medial
    # the glenoid faces the humeral head from the medial side, across a joint space
    v = humerus.vertices
    cap = v[(v[:, 2] > v[:, 2].max() - 20) & (v[:, 0] < -8)]
    center, radius = fit_sphere(cap)
    d, i = cKDTree(scapula.vertices).query(center)
    assert radius + 1.5 < d < radius + 6.0
    direction = (scapula.vertices[i] - center) / d
    assert direction[0] < -0.7  # medial
    # the bones do not touch
    gap = cKDTree(humerus.vertices).query(scapula.vertices)[0].min()
    assert 2.0 < gap < 6.0
    assert not humerus.contains(scapula.vertices).any()


def test_scapula_blade_is_thin_but_closed(scapula):
    phantom_from_scapula = phantoms.phantom_from_scapula()
    normal = phantom_from_scapula[:3, 2]

    def thickness(s, t):
        w = 0.0009 * max(s - 20.0, 0.0) ** 2  # the blade's forward bend
        p = phantom_from_scapula[:3, :3] @ [s, t, w - 40.0] + phantom_from_scapula[:3, 3]
        hits, _, _ = scapula.ray.intersects_location([p], [normal], multiple_hits=True)
        depth = np.sort((hits - p) @ normal)
        assert len(depth) == 2, f"ray at s={s}, t={t} crosses the blade {len(depth)} times"
        return depth[1] - depth[0]

    for s, t in [(60.0, -40.0), (70.0, -10.0), (65.0, 26.0)]:
        assert 2.5 < thickness(s, t) < 6.0  # body ~3.6 mm
    # the lateral border, half-way to the inferior angle, is the thick rim (~10 mm)
    assert 8.0 < thickness(46.0, -60.0) < 12.0


# --------------------------------------------------------------------------
# asymmetry: every rigid DOF changes the projections
# --------------------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.parametrize("name", ["humerus", "scapula"])
def test_no_mirror_or_rotational_symmetry(name, humerus, scapula):
    mesh = {"humerus": humerus, "scapula": scapula}[name]
    c = mesh_centroid(mesh)
    p = sample(mesh, seed=1) - c
    # two samplings of the same surface differ by this much
    baseline, baseline_p99 = chamfer(p, sample(mesh, seed=2) - c)
    assert baseline < 1.0
    transforms = {
        "mirror x=0": p * [-1, 1, 1],
        "mirror y=0": p * [1, -1, 1],
        "rotate 180 about Z": p * [-1, -1, 1],
        "rotate 180 about X": p * [1, -1, -1],
        "rotate 180 about Y": p * [-1, 1, -1],
    }
    for label, q in transforms.items():
        mean, p99 = chamfer(p, q)
        assert mean > baseline + 1.5, f"{name} looks symmetric under {label}: {mean:.2f} mm"
        assert p99 > 3 * baseline_p99, f"{name} looks symmetric under {label}: p99 {p99:.2f} mm"
    # small turns about each axis move the surface too (no axis of revolution)
    for axis in "xyz":
        q = p @ Rotation.from_euler(axis, 5, degrees=True).as_matrix().T
        mean, p99 = chamfer(p, q)
        assert mean > baseline + 0.1 and p99 > 1.25 * baseline_p99, (
            f"{name} barely changes under 5 deg about {axis}: {mean:.2f} mm"
        )


# --------------------------------------------------------------------------
# the generator
# --------------------------------------------------------------------------


@pytest.mark.slow
def test_generation_is_deterministic(coarse):
    again = phantoms.humerus_phantom(face_count=4000, spacing_mm=2.0)
    np.testing.assert_array_equal(again.vertices, coarse["humerus"].vertices)
    np.testing.assert_array_equal(again.faces, coarse["humerus"].faces)
    again = phantoms.scapula_phantom(face_count=4000, spacing_mm=2.0)
    np.testing.assert_array_equal(again.vertices, coarse["scapula"].vertices)
    np.testing.assert_array_equal(again.faces, coarse["scapula"].faces)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["humerus", "scapula"])
def test_coarse_phantoms_match_the_committed_ones(name, coarse, humerus, scapula):
    mesh = coarse[name]
    full = {"humerus": humerus, "scapula": scapula}[name]
    assert mesh.is_watertight and mesh.volume > 0 and mesh.body_count == 1
    assert abs(len(mesh.faces) - 4000) <= 200
    # same frame and shape up to the resolution
    np.testing.assert_allclose(mesh_centroid(mesh), mesh_centroid(full), atol=0.5)
    assert mesh.volume == pytest.approx(full.volume, rel=0.03)
    baseline, _ = chamfer(sample(full, 5000, seed=3), sample(full, 5000, seed=4))
    mean, _ = chamfer(sample(mesh, 5000, seed=3), sample(full, 5000, seed=4))
    assert mean < baseline + 0.3


def test_load_phantom_and_paths(humerus):
    mesh = phantoms.load_phantom("humerus")
    np.testing.assert_array_equal(mesh.faces, humerus.faces)
    assert phantoms.phantom_path("scapula").name == "scapula_phantom.stl"
    with pytest.raises(ValueError, match="humerus.*scapula"):
        phantoms.phantom_path("femur")


@pytest.mark.parametrize("kwargs", [dict(face_count=100), dict(face_count=1e3 + 0.5), dict(spacing_mm=5.0), dict(spacing_mm=0.0)])
def test_bad_generator_arguments(kwargs):
    with pytest.raises(ValueError, match="face_count|spacing_mm"):
        phantoms.humerus_phantom(**kwargs)
