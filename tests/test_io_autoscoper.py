"""Autoscoper trials (.cfg), scenes from them, and .tra tracking files; the CLI commands around them."""

import json
import os
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from drrreg.cli import main
from drrreg.fluoroscope import PerspectiveFluoroscope, fluoroscope_from_dict, world_from_source_looking_at
from drrreg.io.autoscoper import (
    AutoscoperVolume,
    autoscoper_frames,
    autoscoper_scene,
    autoscoper_sequence,
    read_autoscoper_trial,
    read_tra,
    write_tra,
)
from drrreg.io.cameras import write_mayacam
from drrreg.pose import rigid

SHARED = Path(os.environ.get("DRRREG_SHARED", Path(__file__).resolve().parents[1].parent / "shared"))
WRIST = SHARED / "data" / "autoscoper_wrist"


def camera(x_mm):
    pose = world_from_source_looking_at([x_mm, -900.0, 0.0], [0.0, 0.0, 0.0], up=(0.0, 0.0, 1.0))
    return PerspectiveFluoroscope(6000.0, 1.0, (64, 48), (31.5, 23.5), pose)


@pytest.fixture
def trial_dir(tmp_path):
    """A trial as Autoscoper's sample data lays it out, written with Windows separators and CRLF."""
    tifffile = pytest.importorskip("tifffile")
    for i, name in enumerate(("cam01", "cam02")):
        write_mayacam(tmp_path / "Calibration" / f"xr_{name}.txt", camera(300.0 * (2 * i - 1)))
        frames = tmp_path / "Radiographs" / name
        frames.mkdir(parents=True)
        for k in (2, 0, 1):  # written out of order: Autoscoper sorts the names
            tifffile.imwrite(frames / f"{name}.{k:04d}.tif", np.full((48, 64), k, np.uint8))
        (frames / ".hidden.tif").write_bytes(b"")
        (frames / "notes.txt").write_text("not a frame")
    (tmp_path / "Volumes").mkdir()
    for name in ("rad", "uln"):
        tifffile.imwrite(tmp_path / "Volumes" / f"{name}.tif", np.full((4, 5, 6), 1500, np.uint16),
                         photometric="minisblack")
    cfg = ("# written by Autoscoper\nVersion 1.1\n"
           "mayaCam_csv Calibration\\xr_cam01.txt\nmayaCam_csv Calibration\\xr_cam02.txt\n"
           "CameraRootDir Radiographs\\cam01\\\nCameraRootDir Radiographs/cam02\n"
           "VolumeFile Volumes\\rad.tif\nVolumeFlip 0 1 0\nVoxelSize 0.39625 0.39625 0.625\n"
           "VolumeFile Volumes/uln.tif\nVoxelSize 0.4 0.4 0.6\n"
           "RenderResolution 512 256\nOptimizationOffsets 0.1 0.2 0.3 0.4 0.5 0.6\nNewKey 3\n\n")
    (tmp_path / "trial.cfg").write_bytes(cfg.replace("\n", "\r\n").encode())
    return tmp_path


def test_trial_is_read_as_autoscoper_reads_it(trial_dir, caplog):
    with caplog.at_level("WARNING", logger="drrreg.io.autoscoper"):
        t = read_autoscoper_trial(trial_dir / "trial.cfg")
    assert "unknown key 'NewKey'" in caplog.text and "trial.cfg: line" in caplog.text
    assert t.version == (1, 1)
    assert t.cameras == [trial_dir / "Calibration" / "xr_cam01.txt", trial_dir / "Calibration" / "xr_cam02.txt"]
    assert t.camera_root_dirs == [trial_dir / "Radiographs" / "cam01", trial_dir / "Radiographs" / "cam02"]
    assert t.volumes == [AutoscoperVolume(trial_dir / "Volumes" / "rad.tif", (0.39625, 0.39625, 0.625),
                                          (False, True, False)),
                         AutoscoperVolume(trial_dir / "Volumes" / "uln.tif", (0.4, 0.4, 0.6), (False, False, False))]
    assert t.render_resolution_px == (512, 256) and t.optimization_offsets == (0.1, 0.2, 0.3, 0.4, 0.5, 0.6)
    assert [f.name for f in autoscoper_frames(t.camera_root_dirs[0])] == [f"cam01.{k:04d}.tif" for k in range(3)]


def test_scene_from_a_trial(trial_dir):
    scene = autoscoper_scene(trial_dir / "trial.cfg", frame=1, pixel_spacing_mm=0.2)
    assert [v["name"] for v in scene["views"]] == ["xr_cam01", "xr_cam02"]
    assert scene["views"][1]["image"] == str(trial_dir / "Radiographs" / "cam02" / "cam02.0001.tif")
    f = fluoroscope_from_dict(scene["views"][0]["fluoroscope"])
    expected = camera(-300.0)
    np.testing.assert_allclose(f.projection_matrix, expected.projection_matrix, rtol=1e-9, atol=1e-9)
    assert f.source_to_image_mm == pytest.approx(6000.0 * 0.2) and scene["notes"] == []
    assert scene["bones"][0] == {"name": "rad", "volume": {"path": str(trial_dir / "Volumes" / "rad.tif"),
                                                           "voxel_size_mm": [0.39625, 0.39625, 0.625],
                                                           "flip": [0, 1, 0]}}
    assert "SID in pixels" in autoscoper_scene(trial_dir / "trial.cfg")["notes"][0]
    with pytest.raises(ValueError, match="frame 3 out of range.*3 frames"):
        autoscoper_scene(trial_dir / "trial.cfg", frame=3)
    sequence = autoscoper_sequence(trial_dir / "trial.cfg", pixel_spacing_mm=0.2)
    assert sequence["frame_type"] == "image" and sequence["bones"] == scene["bones"]
    assert sequence["views"][1]["frames"] == [str(trial_dir / "Radiographs" / "cam02" / f"cam02.{k:04d}.tif")
                                              for k in range(3)]
    assert sequence["views"][0]["fluoroscope"] == scene["views"][0]["fluoroscope"]


@pytest.mark.parametrize("text, message", [
    ("CameraRootDir a\n", "at least one mayaCam_csv"),
    ("mayaCam_csv a.txt\n", "1 mayaCam_csv but 0 CameraRootDir"),
    ("mayaCam_csv a.txt\nCameraRootDir d\n", "at least one VolumeFile"),
    ("mayaCam_csv a.txt\nCameraRootDir d\nVolumeFile v.tif\n", "1 VolumeFile but 0 VoxelSize"),
    ("mayaCam_csv a.txt\nCameraRootDir d\nVolumeFile v.tif\nVoxelSize 1 1\n", "line 4: VoxelSize: expected 3"),
    ("mayaCam_csv a.txt\nCameraRootDir d\nVolumeFile v.tif\nVoxelSize 1 1 -1\n", "3 positive numbers"),
    ("Version one\n", "line 1: Version: expected a version"),
])
def test_wrong_trial_is_refused(tmp_path, text, message):
    path = tmp_path / "t.cfg"
    path.write_text(text)
    with pytest.raises(ValueError, match="t.cfg: .*" + message):
        read_autoscoper_trial(path)


def autoscoper_row_order(xyzypr):
    """Autoscoper's .tra line (matrix, rows, commas, 16 decimals) of CoordFrame::from_xyzypr, transcribed.

    from_xyzypr rotates the identity frame about its own z (yaw), then y (pitch), then x (roll), then
    translates; to_matrix is column-major and the "row" export prints m[0], m[4], m[8], m[12], m[1], ...
    """
    x, y, z, yaw, pitch, roll = xyzypr
    R = Rotation.from_euler("ZYX", [yaw, pitch, roll], degrees=True).as_matrix()
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = R, [x, y, z]
    column_major = m.T.ravel()
    order = [0, 4, 8, 12, 1, 5, 9, 13, 2, 6, 10, 14, 3, 7, 11, 15]
    return ",".join(f"{column_major[i]:.16f}" for i in order)


def test_tra_reads_what_autoscoper_writes(tmp_path):
    # yaw 90 alone maps x to y: the first row of the matrix is 0, -1, 0, tx
    first_row = [float(v) for v in autoscoper_row_order([1, 2, 3, 90, 0, 0]).split(",")[:4]]
    np.testing.assert_allclose(first_row, [0.0, -1.0, 0.0, 1.0], atol=1e-15)
    poses = [[12.5, -3.0, 40.0, 30.0, -20.0, 10.0], None, [0.0, 1.0, 2.0, -170.0, 5.0, 95.0]]
    path = tmp_path / "bone.tra"
    path.write_text("".join((autoscoper_row_order(p) if p else ",".join(["NaN"] * 16)) + "\n" for p in poses))
    read = read_tra(path)
    assert read[1] is None
    for got, p in zip((read[0], read[2]), (poses[0], poses[2])):
        np.testing.assert_allclose(got[:3, 3], p[:3], atol=1e-12)
        np.testing.assert_allclose(got[:3, :3], Rotation.from_euler("ZYX", p[3:], degrees=True).as_matrix(),
                                   atol=1e-12)
    # space-separated, column order and cm are Autoscoper's other choices
    write_tra(tmp_path / "cols.tra", read, delimiter=" ", rows=False, length_unit_mm=10.0)
    text = (tmp_path / "cols.tra").read_text().splitlines()
    assert "," not in text[0] and text[0].split()[12] == f"{12.5 / 10:.16f}"
    again = read_tra(tmp_path / "cols.tra", rows=False, length_unit_mm=10.0)
    np.testing.assert_allclose(again[0], read[0], atol=1e-14)
    with pytest.raises(ValueError, match="cols.tra: line 1.*rows=False"):
        read_tra(tmp_path / "cols.tra")


def test_tra_round_trips_with_a_model_frame(tmp_path):
    rng = np.random.default_rng(3)
    world_from_mesh = [rigid(Rotation.random(random_state=rng).as_matrix(), rng.normal(0, 50, 3)) for _ in range(4)]
    volume_from_mesh = rigid(Rotation.from_euler("x", 180, degrees=True).as_matrix(), [10.0, 20.0, -30.0])
    path = write_tra(tmp_path / "p.tra", [world_from_mesh[0], None, *world_from_mesh[1:]], volume_from_mesh)
    lines = path.read_text().splitlines()
    assert len(lines) == 5 and lines[1] == ",".join(["NaN"] * 16) and lines[0].endswith("1.0000000000000000")
    # the file holds world_from_volume
    first = np.array([float(v) for v in lines[0].split(",")]).reshape(4, 4)
    np.testing.assert_allclose(first @ volume_from_mesh, world_from_mesh[0], atol=1e-12)
    back = read_tra(path, volume_from_mesh)
    assert back[1] is None
    for got, want in zip([back[0], *back[2:]], world_from_mesh):
        np.testing.assert_allclose(got, want, atol=1e-12)
    two = tmp_path / "two.tra"  # "All" volumes: side by side on each line
    two.write_text(lines[0] + "," + lines[2] + "\n")
    both = read_tra(two, volumes=2)
    np.testing.assert_allclose(both[0][0], first, atol=0)
    np.testing.assert_allclose(both[0][1] @ volume_from_mesh, world_from_mesh[1], atol=1e-12)
    with pytest.raises(ValueError, match="two.tra: line 1: expected 16 numbers"):
        read_tra(two)


def test_cli_import_autoscoper_and_export_tra(trial_dir, tmp_path, capsys):
    out = tmp_path / "scene.json"
    assert main(["import-autoscoper", str(trial_dir / "trial.cfg"), "--frame", "2", "--out", str(out)]) == 0
    captured = capsys.readouterr()
    printed = captured.out
    assert "2 view(s), 2 volume(s)" in printed and "SID in pixels" in printed
    # the reader's logged warnings reach the user through the CLI's one handler, one line each
    warned = [line for line in captured.err.splitlines() if "unknown key 'NewKey'" in line]
    assert len(warned) == 1 and warned[0].startswith("drrreg: warning: ") and "trial.cfg: line" in warned[0]
    scene = json.loads(out.read_text())
    assert scene["views"][0]["image"].endswith("cam01.0002.tif")
    from drrreg.track import COLUMNS, POSE_COLUMNS, write_poses

    pose = rigid(Rotation.from_euler("z", 30, degrees=True).as_matrix(), [1.0, 2.0, 3.0])
    rows = []
    for frame in (0, 2):
        row = {c: np.nan for c in COLUMNS}
        row.update(frame=frame, bone="rad", evaluations=10, objective=0.1, seconds=1.0, flag="ok")
        row.update(zip(POSE_COLUMNS, pose.ravel().tolist()))
        rows.append(row)
    csv = write_poses(tmp_path / "poses.csv", rows)
    tra = tmp_path / "rad.tra"
    assert main(["export-tra", str(csv), "--out", str(tra)]) == 0
    got = read_tra(tra)
    assert len(got) == 3 and got[1] is None
    np.testing.assert_allclose(got[2], pose, atol=1e-15)
    assert main(["export-tra", str(csv), "--bone", "uln", "--out", str(tra)]) == 2
    assert "no poses of bone 'uln'" in capsys.readouterr().err


def test_cli_calibrate_options(tmp_path, capsys):
    cam = write_mayacam(tmp_path / "c.txt", camera(0.0), length_unit_mm=10.0)
    out = tmp_path / "f.json"
    assert main(["calibrate", "mayacam", str(cam), "--length-unit", "cm", "--out", str(out)]) == 0
    assert "SID in pixels" in capsys.readouterr().out
    doc = json.loads(out.read_text())
    assert doc["calibration"]["source_to_image_unit"] == "px" and "in pixels" in doc["calibration"]["notes"][0]
    f = fluoroscope_from_dict(doc["fluoroscope"])
    np.testing.assert_allclose(f.source_position_mm, camera(0.0).source_position_mm, atol=1e-9)
    assert main(["calibrate", "mayacam", str(cam), "--image-size", "64", "48", "--out", str(out)]) == 2
    assert "MayaCam and VTKCam files give the image size" in capsys.readouterr().err
    # XMALab DLT: one image size per camera, the origin option
    from drrreg.io.cameras import write_xmalab_dlt

    a = camera(-300.0)
    b = PerspectiveFluoroscope(6000.0, 1.0, (80, 40), (39.5, 19.5), camera(300.0).world_from_source)
    dlt = write_xmalab_dlt(tmp_path / "dlt.csv", [a, b], origin="top-left")
    assert main(["calibrate", "xmalab", str(dlt), "--image-size", "64", "48", "--image-size", "80", "40",
                 "--origin", "top-left", "--pixel-spacing", "0.2", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "f_0.json, f_1.json" in printed and "in pixels" not in printed
    g = fluoroscope_from_dict(json.loads((tmp_path / "f_1.json").read_text())["fluoroscope"])
    pts = np.array([[0.0, 0.0, 0.0], [20.0, -10.0, 5.0]])
    np.testing.assert_allclose(g.project(pts), b.project(pts), atol=1e-6)
    assert g.image_size_px == (80, 40)


def test_the_shared_wrist_cameras_make_a_scene(tmp_path):
    calibration = WRIST / "calibration"
    if not calibration.is_dir():
        pytest.skip("the shared Autoscoper wrist data is absent")
    cfg = tmp_path / "wrist.cfg"
    cfg.write_text(f"Version 1.1\nmayaCam_csv {calibration / 'xr_calib_wrist_cam01.txt'}\n"
                   f"mayaCam_csv {calibration / 'xr_calib_wrist_cam02.txt'}\n"
                   f"CameraRootDir {WRIST / 'radiographs' / 'cam01'}\nCameraRootDir {WRIST / 'radiographs' / 'cam02'}\n"
                   f"VolumeFile {WRIST / 'volumes' / 'rad_dcm_cropped.tif'}\nVolumeFlip 0 0 0\n"
                   "VoxelSize 0.39625 0.39625 0.625\nRenderResolution 512 512\n")
    scene = autoscoper_scene(cfg)
    assert [Path(v["image"]).name for v in scene["views"]] == ["xr_rad_uln_cam01_UND.0002.tif",
                                                               "xr_rad_uln_cam02_UND.0002.tif"]
    assert fluoroscope_from_dict(scene["views"][0]["fluoroscope"]).image_size_px == (1760, 1760)


def test_an_imported_trial_with_initial_tra_poses_loads_as_a_scene(trial_dir, tmp_path, capsys):
    from drrreg.io.scene import load_scene

    pose = rigid(Rotation.from_euler("xyz", [10, -20, 30], degrees=True).as_matrix(), [5.0, -3.0, 800.0])
    write_tra(tmp_path / "rad.tra", [None, None, pose])
    out = tmp_path / "scene.json"
    assert main(["import-autoscoper", str(trial_dir / "trial.cfg"), "--frame", "2",
                 "--initial-tra", f"rad={tmp_path / 'rad.tra'}", "--out", str(out)]) == 0
    assert "bones without an initial pose (uln)" in capsys.readouterr().out
    doc = json.loads(out.read_text())
    doc["bones"][1]["initial_pose"] = {"world_from_mesh": np.eye(4).tolist()}
    out.write_text(json.dumps(doc))
    scene = load_scene(out)
    np.testing.assert_allclose(scene.bones[0].initial_world_from_mesh, pose, atol=1e-12)
    assert scene.bones[0].model.volume.shape == (4, 5, 6)
    assert main(["import-autoscoper", str(trial_dir / "trial.cfg"), "--initial-tra", "femur=x.tra",
                 "--out", str(out)]) == 2
    assert "BONE one of rad, uln" in capsys.readouterr().err
