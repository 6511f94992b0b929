"""Tests of drrreg.calibration: DLT calibration, XMALab DLT and Autoscoper MayaCam files."""

import json
import os
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from drrreg.calibration import (
    calibrate_dlt,
    calibrate_dlt_file,
    calibration_cage,
    dlt_projection_matrix,
)
from drrreg.errors import GeometryError
from drrreg.fluoroscope import (
    PerspectiveFluoroscope,
    fluoroscope_from_dict,
    world_from_source_looking_at,
)
from drrreg.io.cameras import (
    dlt_coefficients,
    fluoroscope_from_dlt,
    read_calibration_points,
    LENGTH_UNITS_MM,
    nearest_rotation,
    read_autoscoper_camera,
    read_mayacam,
    read_mayacam_distortion,
    read_vtkcam,
    read_xmalab_dlt,
    write_fluoroscope,
    write_mayacam,
    write_xmalab_dlt,
)
from drrreg.pose import geodesic_angle_deg

SIZE = (1024, 1024)
SPACING = 0.35
# the repository's ../shared, or where $DRRREG_SHARED points (a worktree elsewhere)
SHARED = Path(os.environ.get("DRRREG_SHARED", Path(__file__).resolve().parents[1].parent / "shared"))


@pytest.fixture
def truth():
    """SID 1100 mm, 1024 px at 0.35 x 0.351 mm, principal point off centre, cage centre 750 mm from the source."""
    pose = world_from_source_looking_at([30.0, -750.0, 40.0], [0.0, 0.0, 0.0], up=(0.1, 0.0, 1.0))
    return PerspectiveFluoroscope(1100.0, (SPACING, 0.351), SIZE, (521.3, 497.8), pose)


def csv_rows(rows) -> str:
    return "".join(",".join(repr(float(x)) for x in row) + "\n" for row in rows)


def write_points(path, pts, uv):
    path.write_text("X,Y,Z,u,v\n" + csv_rows(np.column_stack([pts, uv])))
    return path


# --- DLT calibration ----------------------------------------------------------
@pytest.mark.parametrize("layout, n", [("cube", 27), ("two-plane", 40)])
def test_exact_points_recover_the_fluoroscope(truth, layout, n):
    cage = calibration_cage(n, 150.0, layout)
    uv = truth.project(cage)
    P = dlt_projection_matrix(cage, uv)
    Pt = truth.projection_matrix / np.linalg.norm(truth.projection_matrix)
    np.testing.assert_allclose(P, Pt, atol=1e-9)
    fluoro, report = calibrate_dlt(cage, uv, SIZE, SPACING)
    assert report["rms_reprojection_px"] < 1e-6 and report["n_points"] == n
    assert fluoro.source_to_image_mm == pytest.approx(1100.0, rel=1e-9)
    np.testing.assert_allclose(fluoro.pixel_spacing_mm, truth.pixel_spacing_mm, rtol=1e-9)
    np.testing.assert_allclose(fluoro.principal_point_px, truth.principal_point_px, atol=1e-6)
    np.testing.assert_allclose(fluoro.world_from_source, truth.world_from_source, atol=1e-6)
    assert fluoro.skew_px == 0.0 and report["source_to_image_unit"] == "mm" and report["notes"] == []


def test_noisy_cage_meets_the_accuracy_targets(truth):
    """0.2 px noise on a 150 mm cube lattice (64 markers): the errors are within 3 reported sigma and the targets."""
    cage = calibration_cage(64, 150.0)
    rng = np.random.default_rng(20240611)
    noise = 0.2
    uv = truth.project(cage) + rng.normal(0.0, noise, cage.shape[:1] + (2,))
    fluoro, report = calibrate_dlt(cage, uv, SIZE, SPACING)
    sigma = report["uncertainty"]
    # RMS of the per-point distance: sqrt(2) noise, less the 10 fitted parameters' share.
    expected_rms = noise * np.sqrt(2.0 * (1.0 - 10 / (2 * len(cage))))
    assert report["rms_reprojection_px"] <= 0.3
    assert report["rms_reprojection_px"] == pytest.approx(expected_rms, rel=0.15)
    assert report["dlt_rms_reprojection_px"] == pytest.approx(report["rms_reprojection_px"], rel=0.1)
    assert len(report["residuals_px"]) == len(cage) == len(report["reprojection_error_px"])
    sid_error = fluoro.source_to_image_mm - 1100.0
    assert abs(sid_error) <= 0.005 * 1100.0 and abs(sid_error) <= 3 * sigma["source_to_image"]
    pp_error = np.subtract(fluoro.principal_point_px, truth.principal_point_px)
    assert np.all(np.abs(pp_error) <= 3 * np.array(sigma["principal_point_px"])) and np.hypot(*pp_error) <= 10.0
    assert report["pixel_aspect"] == pytest.approx(0.351 / 0.35, abs=3e-3)
    position_error = fluoro.source_position_mm - truth.source_position_mm
    assert np.all(np.abs(position_error) <= 3 * np.array(sigma["source_position_mm"]))
    assert np.linalg.norm(position_error) <= 2.0
    assert geodesic_angle_deg(fluoro.world_from_source, truth.world_from_source) <= 0.2


def test_skew_is_estimated_on_request(truth):
    skewed = PerspectiveFluoroscope(1100.0, SPACING, SIZE, (515.0, 505.0), truth.world_from_source, skew_px=4.0)
    cage = calibration_cage(27, 150.0)
    fixed, fixed_report = calibrate_dlt(cage, skewed.project(cage), SIZE, SPACING)
    free, free_report = calibrate_dlt(cage, skewed.project(cage), SIZE, SPACING, estimate_skew=True)
    assert fixed.skew_px == 0.0 and fixed_report["rms_reprojection_px"] > 0.01
    assert free.skew_px == pytest.approx(4.0, abs=1e-6) and free_report["rms_reprojection_px"] < 1e-6
    assert "skew_px" in free_report["uncertainty"] and "skew_px" not in fixed_report["uncertainty"]


def test_without_pixel_spacing_sid_is_in_pixels(truth):
    cage = calibration_cage(27, 150.0)
    fluoro, report = calibrate_dlt(cage, truth.project(cage), SIZE)
    assert report["source_to_image_unit"] == "px" and report["pixel_spacing_mm"] is None
    assert report["source_to_image"] == pytest.approx(1100.0 / SPACING, rel=1e-9)
    assert fluoro.pixel_spacing_mm[0] == 1.0
    assert "pixel_spacing_mm was not given" in report["notes"][0]
    # The projection is the same whatever the spacing.
    np.testing.assert_allclose(fluoro.project(cage), truth.project(cage), atol=1e-6)


def degenerate_cases(truth):
    cage = calibration_cage(27, 150.0)
    uv = truth.project(cage)
    grid = np.stack(np.meshgrid(np.linspace(-60, 60, 5), np.linspace(-60, 60, 5)), -1).reshape(-1, 2)
    plane = np.column_stack([grid[:, 0], np.zeros(len(grid)), grid[:, 1]])
    plane_and_one = np.vstack([plane[:7], [[10.0, 50.0, 20.0]], plane[7:]])
    line = np.outer(np.linspace(-50, 50, 10), [1.0, 0.5, 0.2])
    nan_uv = uv.copy()
    nan_uv[3, 1] = np.nan
    duplicate = cage.copy()
    duplicate[5] = duplicate[2]
    return {
        "coplanar": (plane, truth.project(plane), "planar calibration object cannot give the projection matrix"),
        "plane and one": (plane_and_one, truth.project(plane_and_one), "all calibration points but point 7"),
        "collinear": (line, truth.project(line), "collinear"),
        "too few": (cage[:5], uv[:5], "at least 6 points"),
        "nan": (cage, nan_uv, r"point 3 \(counting from 0\) has a NaN"),
        "duplicate": (duplicate, uv, r"points 2 and 5 \(counting from 0\) have the same world position"),
        "mirrored v": (cage, np.column_stack([uv[:, 0], SIZE[1] - 1 - uv[:, 1]]), "mirror image"),
        "shape": (cage, uv[:, :1], r"uv_px must have shape \(27, 2\)"),
    }


@pytest.mark.parametrize("case", ["coplanar", "plane and one", "collinear", "too few", "nan", "duplicate",
                                  "mirrored v", "shape"])
def test_degenerate_input_is_refused(truth, case):
    pts, uv, message = degenerate_cases(truth)[case]
    with pytest.raises(GeometryError if case == "mirrored v" else ValueError, match=message) as raised:
        calibrate_dlt(pts, uv, SIZE, SPACING)
    assert isinstance(raised.value, GeometryError) == (case == "mirrored v")  # the points behind the source


def test_points_outside_the_image_are_refused(truth):
    cage = calibration_cage(27, 150.0)
    with pytest.raises(ValueError, match="lies outside the 512x512 image.*check image_size_px"):
        calibrate_dlt(cage, truth.project(cage), (512, 512), SPACING)
    with pytest.raises(ValueError, match="pixel_spacing_mm must be a positive"):
        calibrate_dlt(cage, truth.project(cage), SIZE, -0.3)


def test_the_coplanar_message_suggests_a_3d_object(truth):
    pts, uv, _ = degenerate_cases(truth)["coplanar"]
    with pytest.raises(ValueError, match="use a 3D object .* or two planes at an angle"):
        dlt_projection_matrix(pts, uv)


# --- files: points in, fluoroscope out ------------------------------------------
def test_calibrate_from_csv_and_write_json(truth, tmp_path):
    cage = calibration_cage(40, 150.0, "two-plane")
    uv = truth.project(cage)
    csv_path = write_points(tmp_path / "points.csv", cage, uv)
    pts, read_uv = read_calibration_points(csv_path)
    np.testing.assert_array_equal(pts, cage)
    np.testing.assert_array_equal(read_uv, uv)
    fluoro, report = calibrate_dlt_file(csv_path, SIZE, SPACING)
    assert report["points_csv"] == str(csv_path)
    out = write_fluoroscope(tmp_path / "out" / "fluoroscope.json", fluoro, report)
    doc = json.loads(out.read_text())
    assert doc["calibration"]["rms_reprojection_px"] == report["rms_reprojection_px"]
    again = fluoroscope_from_dict(doc["fluoroscope"])
    np.testing.assert_allclose(again.project(cage), uv, atol=1e-6)
    assert not list(out.parent.glob(".*.tmp"))


@pytest.mark.parametrize("text, message", [
    ("X,Y,Z,x,y\n1,2,3,4,5\n", "the header must be X,Y,Z,u,v"),
    ("u,v\n1,2\n", "the header must be X,Y,Z,u,v"),
    ("X,Y,Z,u,v\n1,2,3,4\n", "line 2: expected 5 columns"),
    ("X,Y,Z,u,v\n1,2,3,four,5\n", "line 2: not a number"),
    ("\n", "empty file"),
])
def test_wrong_csv_is_refused(tmp_path, text, message):
    path = tmp_path / "points.csv"
    path.write_text(text)
    with pytest.raises(ValueError, match=message):
        read_calibration_points(path)


def test_file_errors_name_the_file(truth, tmp_path):
    cage = calibration_cage(27, 150.0)
    path = write_points(tmp_path / "few.csv", cage[:5], truth.project(cage[:5]))
    with pytest.raises(ValueError, match=r"few\.csv: a DLT needs at least 6 points"):
        calibrate_dlt_file(path, SIZE)
    with pytest.raises(FileNotFoundError):
        calibrate_dlt_file(tmp_path / "missing.csv", SIZE)


# --- XMALab DLT coefficients --------------------------------------------------------
def xmalab_get_dlt(K, R, t, height):
    """Transcription of XMALab's Camera::getDLT (src/core/Camera.cpp) from OpenCV's K, R, t."""
    K, R, t = K.copy(), R.copy(), t.copy()
    t[0], t[2] = -t[0], -t[2]  # "adjust y - inversion"
    R[0], R[2] = -R[0], -R[2]
    K[1, 2] = (height - 1) - K[1, 2]
    out = (K @ np.column_stack([R, t])).ravel()
    for i in range(4):  # "normalize" (+1 for coordinates from 1)
        out[i] = (out[i] + out[i + 8]) / out[11]
        out[i + 4] = (out[i + 4] + out[i + 8]) / out[11]
        out[i + 8] = out[i + 8] / out[11]
    return out[:11]


def test_xmalab_coefficients_import_to_the_same_projection(truth, tmp_path):
    second = PerspectiveFluoroscope(1000.0, (0.3, 0.3), (800, 600), (410.2, 287.9),
                                    world_from_source_looking_at([700.0, 60.0, -30.0], [0.0, 0.0, 0.0]))
    cams = [truth, second]
    coefficients = [xmalab_get_dlt(f.pixel_from_camera, f.source_from_world[:3, :3], f.source_from_world[:3, 3],
                                   f.image_size_px[1]) for f in cams]
    path = tmp_path / "MergedDlts_Frame0.csv"  # as Project::exportDLT writes it: a line per coefficient
    path.write_text("".join(f"{a:.17g},{b:.17g}\n" for a, b in zip(*coefficients)))
    imported = read_xmalab_dlt(path, [f.image_size_px for f in cams], pixel_spacing_mm=0.35)
    pts = calibration_cage(27, 150.0)
    for f, L, g in zip(cams, coefficients, imported):
        X, Y, Z = pts.T
        den = L[8] * X + L[9] * Y + L[10] * Z + 1
        u_xma = (L[0] * X + L[1] * Y + L[2] * Z + L[3]) / den
        v_xma = (L[4] * X + L[5] * Y + L[6] * Z + L[7]) / den
        # XMALab: 1-based, origin at the bottom-left; drrreg: u = u' - 1, v = height - v'.
        np.testing.assert_allclose(np.column_stack([u_xma - 1, f.image_size_px[1] - v_xma]), f.project(pts),
                                   atol=1e-6, rtol=0)
        np.testing.assert_allclose(g.project(pts), f.project(pts), atol=1e-6, rtol=0)
        np.testing.assert_allclose(g.source_position_mm, f.source_position_mm, atol=1e-6)
        np.testing.assert_allclose(dlt_coefficients(f), L, rtol=1e-9, atol=1e-12)
    assert imported[0].source_to_image_mm == pytest.approx(1100.0, rel=1e-9)
    # One image size for every camera works too, and the export reads back the same.
    out = write_xmalab_dlt(tmp_path / "out.csv", cams)
    again = read_xmalab_dlt(out, [f.image_size_px for f in cams])
    np.testing.assert_allclose(again[1].project(pts), second.project(pts), atol=1e-6)
    assert len(read_xmalab_dlt(path, SIZE)) == 2


def test_xmalab_conventions_and_units(truth):
    L = dlt_coefficients(truth)
    with pytest.raises(ValueError, match="behind the source.*try origin='bottom-left'"):
        fluoroscope_from_dlt(L, SIZE, origin="top-left")
    top = dlt_coefficients(truth, origin="top-left")
    pts = calibration_cage(27, 150.0)
    np.testing.assert_allclose(fluoroscope_from_dlt(top, SIZE, origin="top-left").project(pts), truth.project(pts),
                               atol=1e-6)
    # Coefficients of a world in cm project cm points; length_unit_mm=10 reads them in mm.
    cm = dlt_coefficients(truth, length_unit_mm=10.0)
    g = fluoroscope_from_dlt(cm, SIZE, SPACING, length_unit_mm=10.0)
    np.testing.assert_allclose(g.project(pts), truth.project(pts), atol=1e-6)
    with pytest.raises(ValueError, match="11 finite numbers"):
        fluoroscope_from_dlt(L[:10], SIZE)
    with pytest.raises(ValueError, match="origin must be one of"):
        fluoroscope_from_dlt(L, SIZE, origin="centre")


def test_wrong_xmalab_file_is_refused(tmp_path):
    path = tmp_path / "dlt.csv"
    path.write_text("1,2\n" * 10)
    with pytest.raises(ValueError, match="expected 11 lines"):
        read_xmalab_dlt(path, SIZE)
    path.write_text("1,2\n" * 11)
    with pytest.raises(ValueError, match="one image size"):
        read_xmalab_dlt(path, [SIZE, SIZE, SIZE])


# --- Autoscoper MayaCam ---------------------------------------------------------------
def autoscoper_world_from_camera(rx, ry, rz):
    """Rotation of Autoscoper's CoordFrame::from_xyzypr(x, y, z, rz, ry, rx), transcribed.

    From libautoscoper/src/CoordFrame.cpp; loadMayaCam1 passes line 2 as (rz, ry, rx).
    """
    def rotate(M, axis, angle):  # CoordFrame::rotate on the column-major array M
        x, y, z = np.asarray(axis) / np.linalg.norm(axis)
        c, s = np.cos(np.radians(angle)), np.sin(np.radians(angle))
        oc = 1 - c
        R = [oc * x * x + c, oc * x * y + s * z, oc * x * z - s * y, oc * x * y - s * z, oc * y * y + c,
             oc * y * z + s * x, oc * x * z + s * y, oc * y * z - s * x, oc * z * z + c]
        return np.array([sum(M[3 * r + k] * R[3 * k + col] for k in range(3)) for r in range(3) for col in range(3)])
    M = np.eye(3).ravel()
    for axis, angle in ((6, rz), (3, ry), (0, rx)):
        M = rotate(M, M[axis:axis + 3].copy(), angle)
    return M.reshape(3, 3).T


def test_mayacam1_hand_written_example(tmp_path):
    # A camera 1000 mm in front (-Y) looking along +Y at the origin, world Z up: the MayaCam
    # camera (x right, y up, z toward the viewer) is Rx(90) from the world.  f = 4000 px,
    # principal point (513, 500) 1-based, v from the bottom, so (512, 524) in drrreg's pixels.
    path = tmp_path / "cam_MayaCam.csv"
    path.write_text("0,-1000,0\n90,0,0\n-0.1,1.2,-400\n513,500,-4000\n0.1,1024,1024\n")
    f = read_mayacam(path, pixel_spacing_mm=0.25)
    assert f.image_size_px == (1024, 1024) and f.principal_point_px == (512.0, 524.0)
    assert f.source_to_image_mm == pytest.approx(1000.0) and f.focal_length_px == pytest.approx((4000.0, 4000.0))
    np.testing.assert_allclose(f.source_position_mm, [0.0, -1000.0, 0.0])
    # 10 mm right and 20 mm up of the origin: right of and above the principal point.
    np.testing.assert_allclose(f.project([[10.0, 0.0, 20.0]]), [[552.0, 444.0]], atol=1e-9)


def test_mayacam1_rotation_follows_autoscoper(tmp_path):
    rx, ry, rz = 23.0, -41.0, 117.0
    path = tmp_path / "cam.csv"
    path.write_text(f"10,20,30\n{rx},{ry},{rz}\n0,0,0\n400,300,-3000\n0.1,0,0\n")
    f = read_mayacam(path)
    assert f.image_size_px == (1024, 1024)  # Autoscoper's default for a size of 0
    np.testing.assert_allclose(f.world_from_source[:3, :3] @ np.diag([1.0, -1.0, -1.0]),
                               autoscoper_world_from_camera(rx, ry, rz), atol=1e-12)


def test_mayacam2_hand_written_example(tmp_path):
    R = Rotation.from_euler("xyz", [100.0, -20.0, 35.0], degrees=True).as_matrix()
    t = np.array([12.0, -30.0, 780.0])
    K = np.array([[3500.0, 0.0, 505.5], [0.0, 3490.0, 520.25], [0.0, 0.0, 1.0]])
    path = tmp_path / "cam_MayaCam2.txt"
    path.write_text("image size\n1024,768\n\ncamera matrix\n" + csv_rows(K) + "\nrotation\n" + csv_rows(R)
                    + "\ntranslation\n" + csv_rows(t[:, None]))
    f = read_mayacam(path, pixel_spacing_mm=0.3)
    assert f.image_size_px == (1024, 768) and f.source_to_image_mm == pytest.approx(1050.0)
    np.testing.assert_allclose(f.pixel_from_camera, K, atol=1e-12)
    np.testing.assert_allclose(f.source_from_world[:3], np.column_stack([R, t]), atol=1e-12)
    X = np.array([[5.0, -7.0, 11.0]])
    uvw = K @ (R @ X[0] + t)
    np.testing.assert_allclose(f.project(X)[0], uvw[:2] / uvw[2], atol=1e-9)


def test_mayacam_round_trips(truth, tmp_path):
    pts = calibration_cage(27, 150.0)
    v2 = read_mayacam(write_mayacam(tmp_path / "v2.txt", truth), pixel_spacing_mm=SPACING)
    np.testing.assert_allclose(v2.project(pts), truth.project(pts), atol=1e-9)
    assert v2.pixel_spacing_mm == pytest.approx(truth.pixel_spacing_mm)
    with pytest.raises(ValueError, match="MayaCam 1 has one focal length.*write version 2"):
        write_mayacam(tmp_path / "v1.csv", truth, version=1)
    square = PerspectiveFluoroscope(1100.0, SPACING, SIZE, (521.3, 497.8), truth.world_from_source)
    v1 = read_mayacam(write_mayacam(tmp_path / "v1.csv", square, version=1, length_unit_mm=10.0),
                      pixel_spacing_mm=SPACING, length_unit_mm=10.0)
    np.testing.assert_allclose(v1.project(pts), square.project(pts), atol=1e-9)
    np.testing.assert_allclose(v1.world_from_source, square.world_from_source, atol=1e-9)
    # Version 1 and 2 of one camera are the same camera.
    v2_square = read_mayacam(write_mayacam(tmp_path / "sq2.txt", square), pixel_spacing_mm=SPACING)
    np.testing.assert_allclose(v2_square.projection_matrix, v1.projection_matrix, rtol=1e-9, atol=1e-6)


MAYACAM2 = ("image size\n1024,1024\ncamera matrix\n1000,0,5\n{k21},1000,5\n0,0,1\n"
            "rotation\n1,0,0\n0,1,0\n0,0,{r33}\ntranslation\n0\n0\n9\n")


@pytest.mark.parametrize("text, message", [
    ("1,2,3\n4,5,6\n", "5 lines of 3 numbers"),
    ("0,0,0\n0,0,0\n0,0,0\n512,512,0\n0.1,1024,1024\n", "Z .* must not be 0"),
    ("image size\n1024,1024\nlens\n1\n", "unknown MayaCam 2 section 'lens'"),
    ("image size\n1024,1024\n\ncamera matrix\n1,0,0\n0,1,0\n0,0,1\n", "section 'rotation' must have 3"),
    (MAYACAM2.format(k21=3, r33=1), "camera matrix' must be"),
    (MAYACAM2.format(k21=0, r33=-1), "cam.txt: MayaCam 2 'rotation' is not a rotation.*det = -1"),
    (MAYACAM2.format(k21=0, r33=1.01), "cam.txt: MayaCam 2 'rotation' is not a rotation: max .* = 2.01e-02"),
])
def test_wrong_mayacam_is_refused(tmp_path, text, message):
    path = tmp_path / "cam.txt"
    path.write_text(text)
    with pytest.raises(ValueError, match=message):
        read_mayacam(path)


def test_mayacam1_accepts_either_sign_of_z(tmp_path):
    # Autoscoper's loadMayaCam1 takes |Z| as the focal length: +4000 is the camera of -4000.
    negative, positive = tmp_path / "n.csv", tmp_path / "p.csv"
    negative.write_text("0,-1000,0\n90,0,0\n-0.1,1.2,-400\n513,500,-4000\n0.1,1024,1024\n")
    positive.write_text("0,-1000,0\n90,0,0\n-0.1,1.2,-400\n513,500,4000\n0.1,1024,1024\n")
    np.testing.assert_allclose(read_mayacam(positive).projection_matrix, read_mayacam(negative).projection_matrix)


def xmalab_text(text, variant):
    """The same MayaCam text as other writers and platforms have it."""
    if variant == "crlf":
        return text.replace("\n", "\r\n").encode()
    if variant == "bom":
        return b"\xef\xbb\xbf" + text.encode()
    if variant == "trailing-commas":
        return "".join(line + ",\n" if line and line[0] in "-0123456789" else line + "\n"
                       for line in text.splitlines()).encode()
    if variant == "spreadsheet":  # saved from a spreadsheet: every row padded to 3 cells, blank rows too
        return "".join(line + "," * (2 - line.count(",")) + "\r\n" for line in text.splitlines()).encode()
    return text.encode()


@pytest.mark.parametrize("variant", ["plain", "crlf", "bom", "trailing-commas", "spreadsheet"])
@pytest.mark.parametrize("version", [1, 2])
def test_mayacam_as_other_writers_write_it(truth, tmp_path, version, variant, caplog):
    camera = truth if version == 2 else PerspectiveFluoroscope(1100.0, SPACING, SIZE, (521.3, 497.8),
                                                               truth.world_from_source)
    text = write_mayacam(tmp_path / "w.txt", camera, version=version).read_text()
    undistortion = "\nundistortion\n0.12\n-0.034\n0.001\n-0.002\n0.0005\n0\n0\n0\n"
    path = tmp_path / f"cam_{variant}.txt"
    path.write_bytes(xmalab_text(text + undistortion, variant))
    pts = calibration_cage(27, 150.0)
    with caplog.at_level("WARNING", logger="drrreg.io.cameras"):
        f = read_mayacam(path, pixel_spacing_mm=SPACING)
    np.testing.assert_allclose(f.project(pts), camera.project(pts), atol=1e-6)
    assert "undistortion" in caplog.text and str(path) in caplog.text and "not applied" in caplog.text
    np.testing.assert_array_equal(read_mayacam_distortion(path), [0.12, -0.034, 0.001, -0.002, 0.0005, 0, 0, 0])
    assert read_mayacam_distortion(tmp_path / "w.txt") is None


def test_rounded_rotation_is_re_orthonormalised(truth, tmp_path, caplog):
    R, t = truth.source_from_world[:3, :3], truth.source_from_world[:3, 3]
    K = truth.pixel_from_camera
    rounded = np.array([[float(f"{x:.5g}") for x in row] for row in R])
    assert 1e-7 < np.abs(rounded.T @ rounded - np.eye(3)).max() < 1e-4  # as 5 significant digits leave it
    path = tmp_path / "rounded.txt"
    path.write_text("image size\n1024,1024\n\ncamera matrix\n" + csv_rows(K) + "\nrotation\n" + csv_rows(rounded)
                    + "\ntranslation\n" + csv_rows(t[:, None]))
    with caplog.at_level("INFO", logger="drrreg.pose"):
        f = read_mayacam(path, pixel_spacing_mm=SPACING)
    assert "re-orthonormalised" in caplog.text and str(path) in caplog.text
    R_read = f.source_from_world[:3, :3]
    np.testing.assert_allclose(R_read.T @ R_read, np.eye(3), atol=1e-12)
    assert geodesic_angle_deg(R_read, R) < 1e-3
    np.testing.assert_allclose(nearest_rotation(R), R, atol=1e-12)
    with pytest.raises(ValueError, match="M: not a rotation|is not a rotation"):
        nearest_rotation(R * 1.01, "M")


def test_real_autoscoper_calibrations_load():
    files = sorted((SHARED / "data" / "autoscoper_wrist" / "calibration").glob("*.txt"))
    if not files:
        pytest.skip("the shared Autoscoper wrist data is absent")
    cams = [read_mayacam(path) for path in files]
    for f in cams:
        assert f.image_size_px == (1760, 1760) and 5000 < f.source_to_image_mm < 8000
        # the world origin (the calibration object's) is 0.9-1.2 m in front of each source, inside the image
        assert 800 < f.source_to_object_mm(np.zeros((1, 3)))[0] < 1300
        assert np.all((0 <= f.project(np.zeros((1, 3)))) & (f.project(np.zeros((1, 3))) < 1760))
    # a biplane rig: central rays 110 deg apart that pass within 3 mm of each other
    (p0, d0), (p1, d1) = ((f.source_position_mm, f.world_from_source[:3, 2]) for f in cams)
    normal = np.cross(d0, d1)
    assert abs((p1 - p0) @ normal) / np.linalg.norm(normal) < 3.0
    assert np.degrees(np.arccos(d0 @ d1)) == pytest.approx(110.0, abs=0.5)


VTKCAM_JSON = """{
  "@schema": "https://autoscoperm.slicer.org/vtk-schema-1.0.json",
  "version": 1.0,
  "focal-point": [-8.0, -245.5, -186.65],
  "camera-position": [104.7, -255.2, -179.7],
  "view-up": [0.0, 1.0, 0.0],
  "view-angle": 30.0,
  "image-width": 1760,
  "image-height": 1000,
  "clipping-range": [0.1, 1000],
}
"""


def test_vtkcam_follows_autoscoper(tmp_path):
    json_path = tmp_path / "cam.json"
    json_path.write_text(VTKCAM_JSON)
    yaml_path = tmp_path / "cam.yaml"  # the key: value lines Autoscoper's own parser reads
    yaml_path.write_text("# VTKCam\nversion: 1.0\nfocal-point: [-8.0, -245.5, -186.65]\n"
                         "camera-position: [104.7, -255.2, -179.7]\nview-up: [0.0, 1.0, 0.0]\nview-angle: 30.0\n"
                         "image-width: 1760\nimage-height: 1000\n")
    f = read_vtkcam(json_path)
    g = read_autoscoper_camera(yaml_path)
    np.testing.assert_allclose(g.projection_matrix, f.projection_matrix)
    position, focal = np.array([104.7, -255.2, -179.7]), np.array([-8.0, -245.5, -186.65])
    np.testing.assert_allclose(f.source_position_mm, position)
    # Autoscoper: fx = w / (2 tan(a/2)), fy = h / (2 tan(a/2)), principal point (w/2, h/2) bottom-up.
    fx, fy = 1760 / (2 * np.tan(np.radians(15))), 1000 / (2 * np.tan(np.radians(15)))
    np.testing.assert_allclose(f.focal_length_px, (fx, fy))
    np.testing.assert_allclose(f.project([focal]), [[880.0, 499.0]], atol=1e-9)
    # World +y (view-up) is up in the image: smaller v.
    assert f.project([focal + [0, 10, 0]])[0, 1] < 499.0
    assert read_vtkcam(json_path, length_unit_mm=LENGTH_UNITS_MM["cm"]).source_position_mm[0] == pytest.approx(1047)
    for text, message in [(VTKCAM_JSON.replace('"version": 1.0', '"version": 2.0'), "version.*not supported"),
                          (VTKCAM_JSON.replace('"view-up": [0.0, 1.0, 0.0],', ''), "lacks view-up"),
                          (VTKCAM_JSON.replace('[0.0, 1.0, 0.0]', '[-112.7, 9.7, -6.95]'), "parallel"),
                          (VTKCAM_JSON.replace('30.0', '"wide"'), "view-angle")]:
        json_path.write_text(text)
        with pytest.raises(ValueError, match=message):
            read_vtkcam(json_path)


@pytest.mark.parametrize("variant", ["crlf", "bom", "spreadsheet"])
def test_xmalab_dlt_as_other_writers_write_it(truth, tmp_path, variant):
    plain = write_xmalab_dlt(tmp_path / "dlt.csv", [truth])
    path = tmp_path / f"dlt_{variant}.csv"
    path.write_bytes(xmalab_text(plain.read_text(), variant))
    pts = calibration_cage(27, 150.0)
    np.testing.assert_allclose(read_xmalab_dlt(path, SIZE)[0].project(pts), truth.project(pts), atol=1e-6)
