"""`drrreg render SCENE --poses CSV --out DIR`: a sequence folder that `drrreg track` reads, the poses as its truth.

The round trip renders three poses of the bundled humerus phantom (soft masks,
192 px) and tracks them back; the tracked poses are compared with poses built
from the CSV's angles by scipy (thesis convention about the centroid), not
with drrreg's own conversion.
"""

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from drrreg.cli import main
from drrreg.fluoroscope import biplane
from drrreg.io.files import write_json, write_text
from drrreg.io.scene import scene_dict
from drrreg.mesh import load_mesh, mesh_centroid
from drrreg.phantoms import phantom_path
from drrreg.pose import world_from_mesh
from drrreg.track import POSE_COLUMNS, load_sequence, track

MESH = phantom_path("humerus")
POSES = {0: [10.0, -20.0, 5.0, 2.0, -3.0, 4.0], 1: [11.0, -19.0, 5.5, 3.0, -2.5, 4.2], 2: [12.5, -18.2, 6.0, 3.8, -2.0, 4.5]}
HEADER = "frame,alpha_deg,beta_deg,gamma_deg,x_mm,y_mm,z_mm"


@pytest.fixture(scope="module")
def centroid():
    return mesh_centroid(load_mesh(MESH))


@pytest.fixture
def scene(tmp_path, centroid):
    start = world_from_mesh([10, -18, 6], [3, -2, 4], "thesis", centroid)  # the tracking's start, off frame 0
    return write_json(tmp_path / "scene.json", scene_dict(MESH, biplane(1000, 700, 2.4, (192, 192)), start))


def _csv(path, poses=POSES, header=HEADER):
    return write_text(path, "\n".join([header] + [",".join(map(str, [f, *v])) for f, v in poses.items()]) + "\n")


def _thesis(values, pivot):
    alpha, beta, gamma, *t = values
    R = Rotation.from_euler("yzx", [beta, gamma, alpha], degrees=True).as_matrix()
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, pivot + np.asarray(t) - R @ pivot
    return T


@pytest.mark.slow
def test_rendered_poses_track_back(scene, tmp_path, renderer, gl_platform, centroid, capsys):
    out = tmp_path / "seq"
    assert main(["render", str(scene), "--poses", str(_csv(tmp_path / "poses.csv")), "--kind", "coverage",
                 "--out", str(out), "--platform", gl_platform]) == 0
    assert "sequence.json" in capsys.readouterr().out
    doc = json.loads((out / "sequence.json").read_text())
    assert doc["frame_type"] == "soft_mask"
    assert sorted(p.name for p in (out / "A").iterdir()) == ["bone_00000.png", "bone_00001.png", "bone_00002.png"]
    truth = doc["truth"]["bone"]
    assert truth["frames"] == [0, 1, 2]
    for frame, pose in zip(truth["frames"], truth["world_from_mesh"]):
        np.testing.assert_allclose(pose, _thesis(POSES[frame], centroid), atol=1e-9)
    result = track(load_sequence(out / "sequence.json"), tmp_path / "track.csv", renderer)
    assert [r["flag"] for r in result.rows] == ["ok"] * 3
    for row in result.rows:
        found = np.array([row[c] for c in POSE_COLUMNS]).reshape(4, 4)
        true = _thesis(POSES[row["frame"]], centroid)
        angle = np.degrees(Rotation.from_matrix(true[:3, :3].T @ found[:3, :3]).magnitude())
        at_centroid = (found - true)[:3] @ np.r_[centroid, 1.0]
        assert angle < 0.1 and np.linalg.norm(at_centroid) < 0.1, (row["frame"], angle, at_centroid)


def test_frame_numbers_of_the_csv_name_the_files(scene, tmp_path, gl_platform):
    out = tmp_path / "seq"
    poses = {7: POSES[0], 12: POSES[2]}
    assert main(["render", str(scene), "--poses", str(_csv(tmp_path / "p.csv", poses)), "--out", str(out),
                 "--platform", gl_platform]) == 0
    assert sorted(p.name for p in (out / "B").iterdir()) == ["bone_00007.png", "bone_00012.png"]
    assert load_sequence(out / "sequence.json").frames == [7, 12]
    assert json.loads((out / "sequence.json").read_text())["truth"]["bone"]["frames"] == [7, 12]


@pytest.mark.parametrize("header, fragments", [
    ("frame,alpha_deg,beta_deg,x_mm,y_mm,z_mm", ["missing column(s) gamma_deg"]),
    ("alpha_deg,beta_deg,gamma_deg,x_mm,y_mm", ["missing column(s) frame, z_mm"]),
])
def test_a_csv_with_missing_columns_is_refused_naming_them(scene, tmp_path, capsys, gl_platform, header, fragments):
    poses = {f: v[:len(header.split(",")) - 1] for f, v in POSES.items()}
    csv_path = _csv(tmp_path / "p.csv", poses, header)
    out = tmp_path / "seq"
    assert main(["render", str(scene), "--poses", str(csv_path), "--out", str(out), "--platform", gl_platform]) == 2
    err = capsys.readouterr().err
    assert err.startswith("drrreg: error:") and str(csv_path) in err
    assert all(f in err for f in fragments), err
    assert not out.exists()


def test_nothing_is_written_on_a_refusal(scene, tmp_path, capsys, gl_platform):
    csv_path = _csv(tmp_path / "p.csv")
    out = tmp_path / "seq"
    # a kind that is not a mask
    assert main(["render", str(scene), "--poses", str(csv_path), "--kind", "depth", "--out", str(out)]) == 2
    assert "--kind silhouette" in capsys.readouterr().err and not out.exists()
    # an output folder that holds something
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    assert main(["render", str(scene), "--poses", str(csv_path), "--out", str(out), "--platform", gl_platform]) == 2
    assert "not an empty folder" in capsys.readouterr().err
    assert [p.name for p in out.iterdir()] == ["keep.txt"]
    target = tmp_path / "other"
    # an unreadable pose, found before anything is rendered
    write_text(csv_path, HEADER + "\n0,1,2,3,4,5,x\n")
    assert main(["render", str(scene), "--poses", str(csv_path), "--out", str(target), "--platform",
                 gl_platform]) == 2
    assert "line 2" in capsys.readouterr().err
    # a pose that cannot be rendered (the bone at view A's source) fails while the folder is being written (its
    # meshes are there already): no folder, temporary or not, is left behind
    _csv(csv_path, {0: POSES[0], 1: [0, 0, 0, 0, -700, 0]})
    assert main(["render", str(scene), "--poses", str(csv_path), "--out", str(target), "--platform",
                 gl_platform]) == 2
    assert "behind the X-ray source" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["p.csv", "scene.json", "seq"]


def test_several_bones_need_a_bone_column(tmp_path, gl_platform, capsys):
    views = biplane(1000, 700, 4.0, (96, 96))
    bones = [{"name": name, "mesh": str(phantom_path(name)), "initial_pose": {"world_from_mesh": np.eye(4).tolist()}}
             for name in ("humerus", "scapula")]
    scene = write_json(tmp_path / "scene.json", {"bones": bones, "views": [
        {"name": n, "fluoroscope": f.to_dict()} for n, f in views.items()]})
    out = tmp_path / "seq"
    assert main(["render", str(scene), "--poses", str(_csv(tmp_path / "p.csv")), "--out", str(out)]) == 2
    assert "add a bone column" in capsys.readouterr().err and not out.exists()
    rows = [f"{f},{bone},{','.join(map(str, v))}" for f, v in POSES.items() for bone in ("humerus", "scapula")]
    write_text(tmp_path / "p.csv", "\n".join([HEADER.replace("frame,", "frame,bone,")] + rows[:-1]) + "\n")
    assert main(["render", str(scene), "--poses", str(tmp_path / "p.csv"), "--out", str(out)]) == 2
    assert "bone 'scapula' has no pose for frame(s) 2" in capsys.readouterr().err and not out.exists()
    write_text(tmp_path / "p.csv", "\n".join([HEADER.replace("frame,", "frame,bone,")] + rows) + "\n")
    assert main(["render", str(scene), "--poses", str(tmp_path / "p.csv"), "--out", str(out), "--platform",
                 gl_platform]) == 0
    sequence = load_sequence(out / "sequence.json")
    assert [b.name for b in sequence.bones] == ["humerus", "scapula"] and sequence.frames == [0, 1, 2]
    assert sorted(p.name for p in (out / "A").iterdir())[:2] == ["humerus_00000.png", "humerus_00001.png"]
    scapula = next(b for b in sequence.bones if b.name == "scapula")
    truth = json.loads((out / "sequence.json").read_text())["truth"]["scapula"]["world_from_mesh"][1]
    np.testing.assert_allclose(truth, _thesis(POSES[1], scapula.pivot_mm), atol=1e-9)
