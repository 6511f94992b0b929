"""Tests of drrreg.pose: 6-DOF parametrisations, rigid checks, rotation error."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from drrreg.pose import (
    CONVENTIONS,
    angles_from_rotation,
    check_rigid,
    geodesic_angle_deg,
    invert_rigid,
    pose_parameters,
    rigid,
    rotation_from_angles,
    world_from_mesh,
)

N_RANDOM = 200


def Rx(a):
    c, s = np.cos(np.radians(a)), np.sin(np.radians(a))
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def Ry(a):
    c, s = np.cos(np.radians(a)), np.sin(np.radians(a))
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def Rz(a):
    c, s = np.cos(np.radians(a)), np.sin(np.radians(a))
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def random_angles(rng, convention, n=N_RANDOM):
    """Angles (deg) in the convention's canonical range, at least 10 deg from gimbal lock."""
    if convention == "rotvec":
        axis = rng.normal(size=(n, 3))
        axis /= np.linalg.norm(axis, axis=1, keepdims=True)
        return axis * rng.uniform(0.1, 175.0, size=(n, 1))
    a = rng.uniform(-175.0, 175.0, size=(n, 3))
    # The middle angle of a Tait-Bryan sequence lies in [-90, 90]; for the thesis
    # convention (scipy "yzx" of (beta, gamma, alpha)) the middle one is gamma.
    middle = 2 if convention == "thesis" else 1
    a[:, middle] = rng.uniform(-80.0, 80.0, size=n)
    return a


def scipy_rotation(angles, convention):
    if convention == "rotvec":
        return Rotation.from_rotvec(np.radians(angles)).as_matrix()
    if convention == "thesis":
        alpha, beta, gamma = angles
        return Rotation.from_euler("yzx", np.radians([beta, gamma, alpha])).as_matrix()
    return Rotation.from_euler(convention, np.radians(angles)).as_matrix()


ROUND_TRIP_CONVENTIONS = ["thesis", "rotvec", "xyz", "XYZ", "zyx", "ZXY"]


@pytest.mark.parametrize("convention", ROUND_TRIP_CONVENTIONS)
def test_rotation_matches_scipy_and_round_trips(convention):
    rng = np.random.default_rng(1234)
    for angles in random_angles(rng, convention):
        R = rotation_from_angles(angles, convention)
        np.testing.assert_allclose(R, scipy_rotation(angles, convention), atol=1e-12)
        np.testing.assert_allclose(angles_from_rotation(R, convention), angles, atol=1e-8)


@pytest.mark.parametrize("convention", ROUND_TRIP_CONVENTIONS)
def test_pose_round_trip_with_pivot(convention):
    rng = np.random.default_rng(99)
    angles_all = random_angles(rng, convention, n=50)
    for angles in angles_all:
        t = rng.uniform(-200, 200, size=3)
        pivot = rng.uniform(-100, 100, size=3)
        T = world_from_mesh(angles, t, convention, pivot=pivot)
        check_rigid(T)
        rot, trans = pose_parameters(T, convention, pivot=pivot)
        np.testing.assert_allclose(rot, angles, atol=1e-8)
        np.testing.assert_allclose(trans, t, atol=1e-9)
        # And back again to the same matrix.
        np.testing.assert_allclose(world_from_mesh(rot, trans, convention, pivot=pivot), T, atol=1e-12)


def test_thesis_convention_is_explicit_product():
    rng = np.random.default_rng(7)
    for alpha, beta, gamma in random_angles(rng, "thesis", n=100):
        R = rotation_from_angles([alpha, beta, gamma], "thesis")
        np.testing.assert_allclose(R, Rx(alpha) @ Rz(gamma) @ Ry(beta), atol=1e-12)
        np.testing.assert_allclose(
            R, Rotation.from_euler("yzx", [beta, gamma, alpha], degrees=True).as_matrix(), atol=1e-12)


def test_thesis_single_axis_angles():
    np.testing.assert_allclose(rotation_from_angles([30, 0, 0]), Rx(30), atol=1e-15)
    np.testing.assert_allclose(rotation_from_angles([0, 30, 0]), Ry(30), atol=1e-15)
    np.testing.assert_allclose(rotation_from_angles([0, 0, 30]), Rz(30), atol=1e-15)
    # The documented example: Rx(90) takes +Y to +Z, then translate by 10 along Z.
    T = world_from_mesh([90, 0, 0], [0, 0, 10])
    np.testing.assert_allclose(T @ [0, 1, 0, 1], [0, 0, 11, 1], atol=1e-12)


def test_rotation_about_pivot_leaves_pivot_fixed():
    rng = np.random.default_rng(3)
    for _ in range(50):
        angles = rng.uniform(-170, 170, size=3)
        pivot = rng.uniform(-300, 300, size=3)
        T0 = world_from_mesh(angles, [0, 0, 0], pivot=pivot)
        np.testing.assert_allclose(T0[:3, :3] @ pivot + T0[:3, 3], pivot, atol=1e-9)
        t = rng.uniform(-50, 50, size=3)
        T = world_from_mesh(angles, t, pivot=pivot)
        # The translation is the pivot's displacement.
        np.testing.assert_allclose(T[:3, :3] @ pivot + T[:3, 3], pivot + t, atol=1e-9)
        # A point p maps to R (p - pivot) + pivot + t.
        p = rng.uniform(-100, 100, size=3)
        np.testing.assert_allclose((T @ np.append(p, 1))[:3], T[:3, :3] @ (p - pivot) + pivot + t, atol=1e-9)
    # With pivot 0, translation is the matrix's translation column (thesis eq. 1).
    T = world_from_mesh([10, 20, 30], [1, 2, 3])
    np.testing.assert_allclose(T[:3, 3], [1, 2, 3])


def test_geodesic_angle_known_rotations():
    rng = np.random.default_rng(5)
    for angle in [0.0, 1e-6, 1e-3, 1.0, 45.0, 90.0, 135.0, 179.0, 179.999, 180.0]:
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        Ra = Rotation.random(random_state=int(rng.integers(1 << 31))).as_matrix()
        Rd = Rotation.from_rotvec(np.radians(angle) * axis).as_matrix()
        got = geodesic_angle_deg(Ra, Ra @ Rd)
        # relative accuracy even for tiny angles, where arccos of the trace would fail
        assert got == pytest.approx(angle, rel=1e-6, abs=1e-12), (angle, got)
        assert geodesic_angle_deg(Ra @ Rd, Ra) == pytest.approx(angle, rel=1e-6, abs=1e-12)
    # Tiny angle exactly: 1e-6 deg about Z.
    assert geodesic_angle_deg(np.eye(3), Rz(1e-6)) == pytest.approx(1e-6, rel=1e-6)
    # Exactly 180 deg about X.
    assert geodesic_angle_deg(np.eye(3), np.diag([1.0, -1.0, -1.0])) == pytest.approx(180.0, abs=1e-12)
    # 4x4 input uses the rotation part only.
    T1 = rigid(Rz(30), [5, 6, 7])
    T2 = rigid(Rz(75), [-1, 0, 2])
    assert geodesic_angle_deg(T1, T2) == pytest.approx(45.0, abs=1e-10)


def test_check_rigid_accepts_and_returns_float():
    T = world_from_mesh([10, 20, 30], [1, 2, 3])
    out = check_rigid(T.tolist())
    assert out.dtype == np.float64 and out.shape == (4, 4)
    np.testing.assert_array_equal(out, T)


def test_check_rigid_re_orthonormalises_a_pose_printed_with_six_decimals(caplog):
    T = world_from_mesh([111.0, -39.0, 63.0], [12.345678, -3.5, 40.0])
    printed = np.round(T, 6)
    assert np.abs(printed[:3, :3].T @ printed[:3, :3] - np.eye(3)).max() > 1e-6
    with caplog.at_level("INFO", logger="drrreg.pose"):
        out = check_rigid(printed, "my_pose")
    R = out[:3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0) and geodesic_angle_deg(out, T) < 1e-4
    np.testing.assert_array_equal(out[:3, 3], printed[:3, 3])
    assert "my_pose: re-orthonormalised (max |R^T R - I| = 1.27e-06" in caplog.text


@pytest.mark.parametrize(
    "bad, match",
    [
        (np.diag([1.0, 1.0, -1.0, 1.0]), "not rigid"),  # reflection
        (np.diag([2.0, 2.0, 2.0, 1.0]), "not rigid"),  # uniform scaling
        (np.diag([1.0, 1.0, 1.001, 1.0]), "not rigid"),  # anisotropic scaling
        (np.diag([1.01, 1.01, 1.01, 1.0]), "not rigid"),  # uniform scaling by 1%
        (np.array([[1, 0.01, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]]), "not rigid"),  # shear
        (np.eye(3), "4x4"),
        (np.eye(4)[:3], "4x4"),
        (np.zeros((4, 4, 1)), "4x4"),
        (np.where(np.eye(4) == 1, np.nan, 0.0), "NaN"),
        (np.array([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, np.inf], [0, 0, 0, 1.0]]), "NaN or infinite"),
        (np.array([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 1, 1.0]]), "last row"),
    ],
)
def test_check_rigid_rejects(bad, match):
    with pytest.raises(ValueError, match=match):
        check_rigid(bad, "my_pose")
    with pytest.raises(ValueError, match="my_pose"):
        check_rigid(bad, "my_pose")


def test_pose_parameters_rejects_non_rigid():
    with pytest.raises(ValueError, match="world_from_mesh"):
        pose_parameters(np.diag([1.0, 1.0, -1.0, 1.0]))


def test_invert_rigid():
    T = world_from_mesh([12, -40, 77], [3, -4, 5], pivot=[1, 2, 3])
    np.testing.assert_allclose(invert_rigid(T) @ T, np.eye(4), atol=1e-12)
    np.testing.assert_allclose(T @ invert_rigid(T), np.eye(4), atol=1e-12)


@pytest.mark.parametrize("convention", ["foo", "xyzx", "xY z", "xxy", "xYz", "", None, "Thesis"])
def test_unknown_convention(convention):
    with pytest.raises(ValueError, match="convention"):
        rotation_from_angles([1, 2, 3], convention)
    with pytest.raises(ValueError, match="convention"):
        angles_from_rotation(np.eye(3), convention)
    with pytest.raises(ValueError, match="convention"):
        world_from_mesh([1, 2, 3], [0, 0, 0], convention)


def test_listed_conventions_work():
    for convention in CONVENTIONS:
        R = rotation_from_angles([10, 20, 30], convention)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)


@pytest.mark.parametrize("bad", [[1, 2], [1, 2, 3, 4], [1, np.nan, 3], [np.inf, 0, 0]])
def test_bad_vectors(bad):
    with pytest.raises(ValueError):
        rotation_from_angles(bad)
    with pytest.raises(ValueError):
        world_from_mesh([0, 0, 0], bad)
    with pytest.raises(ValueError):
        world_from_mesh([0, 0, 0], [0, 0, 0], pivot=bad)
