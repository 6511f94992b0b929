"""The drrreg command line: outputs, and one clear message with exit status 2 for every bad input."""

import json

import cv2
import numpy as np
import pytest

from drrreg.cli import main
from drrreg.fluoroscope import biplane
from drrreg.io.files import write_json
from drrreg.io.scene import load_scene, scene_dict
from drrreg.mesh import mesh_centroid
from drrreg.phantoms import phantom_path
from drrreg.pose import world_from_mesh
from drrreg.synthetic import write_case

MESH = phantom_path("humerus")


@pytest.fixture
def scene_file(tmp_path, humerus):
    pose = world_from_mesh([5, -10, 20], [1, 2, 3], "thesis", mesh_centroid(humerus))
    return write_json(tmp_path / "scene.json", scene_dict(MESH, biplane(1000, 700, 2.0, (128, 128)), pose))


@pytest.fixture
def case(tmp_path, renderer, humerus, gl_platform):
    pivot = mesh_centroid(humerus)
    views = biplane(1000, 700, 1.6, (320, 320))
    truth = world_from_mesh([10, -20, 5], [2, -3, 4], "thesis", pivot)
    start = world_from_mesh([3, -2, 2], [2, 2, -1], "rotvec", truth[:3, :3] @ pivot + truth[:3, 3]) @ truth
    return write_case(tmp_path / "case", MESH, humerus, views, truth, start, renderer, target="mask",
                      search={"rotation_deg": 5, "translation_mm": 5},
                      optimizer={"max_evals": 300, "local_max_evals": 150, "seed": 1})


def test_render_writes_png_and_npy_per_view_and_kind(scene_file, tmp_path, gl_platform):
    out = tmp_path / "renders"
    assert main(["render", str(scene_file), "--kind", "silhouette", "depth", "drr", "--out", str(out),
                 "--platform", gl_platform]) == 0
    index = json.loads((out / "renders.json").read_text())
    assert len(index) == 6
    for entry in index.values():
        image = np.load(out / entry["npy"])
        assert image.dtype == np.float32 and image.shape == (128, 128)
        png = cv2.imread(str(out / entry["png"]), cv2.IMREAD_UNCHANGED)
        assert png.dtype == (np.uint8 if entry["kind"] == "silhouette" else np.uint16)
    drr = np.load(out / "A_drr.npy")
    png = cv2.imread(str(out / "A_drr.png"), cv2.IMREAD_UNCHANGED)
    np.testing.assert_allclose(png * index["A_drr"]["png_scale"]["mm_per_level"], drr, atol=0.01)
    assert 20 < drr.max() < 80  # mm of bone through a humerus
    assert np.isnan(np.load(out / "A_depth.npy")[0, 0])


@pytest.mark.slow
def test_register_writes_result_and_overlays(case, tmp_path, gl_platform, capsys):
    out = tmp_path / "result.json"
    assert main(["register", str(case), "--out", str(out), "--overlay", str(tmp_path / "ov"), "--quiet",
                 "--platform", gl_platform]) == 0
    result = json.loads(out.read_text())
    assert result["pose"]["convention"] == "thesis"
    found = np.array(result["world_from_mesh"])
    truth = np.array(json.loads(case.read_text())["truth"]["world_from_mesh"])
    assert np.abs(found - truth)[:3, 3].max() < 0.1
    for view in ("A", "B"):
        overlay = cv2.imread(str(tmp_path / "ov" / f"{view}_overlay.png"))
        assert min(overlay.shape[:2]) > 320  # the bone's crop, upscaled, under its header
        b, g, r = (overlay[..., i].astype(int) for i in range(3))
        green = (g > 60) & (g > 2 * b) & (g > 2 * r)  # target and projection overlap
        blue_or_red = ((b > 60) & (b > 2 * g)) | ((r > 60) & (r > 2 * g))  # either alone, or outlines
        assert green.sum() > 1000 and blue_or_red.sum() < 0.25 * green.sum()
    assert "pose (thesis)" in capsys.readouterr().out


def test_score_scores_poses_without_moving_them(case, tmp_path, gl_platform, capsys):
    doc = json.loads(case.read_text())
    truth = np.array(doc["truth"]["world_from_mesh"])
    poses = tmp_path / "truth.json"
    poses.write_text(json.dumps({"world_from_mesh": truth.tolist()}))
    out, at_truth = tmp_path / "start.json", tmp_path / "truth_score.json"
    assert main(["score", str(case), "--out", str(out), "--platform", gl_platform]) == 0
    assert main(["score", str(case), "--poses", str(poses), "--out", str(at_truth), "--platform", gl_platform]) == 0
    (start,), (true,) = json.loads(out.read_text())["bones"].values(), json.loads(at_truth.read_text())["bones"].values()
    # the scored poses are the given ones, unmoved
    np.testing.assert_array_equal(start["world_from_mesh"], doc["initial_pose"]["world_from_mesh"])
    np.testing.assert_array_equal(true["world_from_mesh"], truth)
    # the masks were rendered at the truth: its contour distance is a pixel's fraction, the start's several px
    assert true["objective"] < 0.3 < 3.0 < start["objective"], (true["objective"], start["objective"])
    assert true["quality"]["flag"] == "good" and start["quality"]["flag"] != "good"
    assert "objective" in capsys.readouterr().out


def _edit(path, change):
    doc = json.loads(path.read_text())
    change(doc)
    path.write_text(json.dumps(doc))
    return path


def _fails(args, capsys, *fragments):
    assert main(args) == 2
    err = capsys.readouterr().err
    assert err.startswith("drrreg: error:") and "Traceback" not in err
    for fragment in fragments:
        assert fragment in err, err
    return err


@pytest.mark.parametrize("change, fragments", [
    (lambda d: d.pop("mesh"), ["missing key 'mesh'"]),
    (lambda d: d.update(mesh="nowhere.stl"), ["mesh", "not found"]),
    (lambda d: d.pop("views"), ["'views'"]),
    (lambda d: d["views"][0]["fluoroscope"].pop("image_size_px"), ["views[0]", "image_size_px"]),
    (lambda d: d["views"][1]["fluoroscope"].update(world_from_source=np.diag([1, 1, 2, 1]).tolist()),
     ["views[1]", "world_from_source", "not rigid"]),
    (lambda d: d["views"][1]["fluoroscope"].pop("world_from_source"),
     ["views[1].fluoroscope", "missing key 'world_from_source'", "drrreg rig"]),
    (lambda d: d["views"][0]["fluoroscope"].update(source_to_image_mm=-5), ["source_to_image_mm"]),
    (lambda d: d["views"][0]["fluoroscope"].update(projection="fisheye"), ["unknown projection"]),
    (lambda d: d["initial_pose"].update(world_from_mesh=[[1, 0], [0, 1]]), ["initial_pose", "4x4"]),
    (lambda d: d["initial_pose"].update(world_from_mesh=np.full((4, 4), np.nan).tolist()), ["NaN"]),
])
def test_bad_scenes_name_file_and_key(scene_file, tmp_path, capsys, change, fragments, gl_platform):
    _edit(scene_file, change)
    err = _fails(["render", str(scene_file), "--out", str(tmp_path / "r"), "--platform", gl_platform],
                 capsys, *fragments)
    assert str(scene_file) in err
    assert not (tmp_path / "r").exists()


@pytest.mark.parametrize("change, fragments", [
    (lambda d: d.update(search={"rotation_deg": 0, "translation_mm": 5}), ["search.rotation_deg", "positive"]),
    (lambda d: d.update(objective={"areas": 1.0}), ["unknown objective", "areas"]),
    (lambda d: d.update(optimizer={"global": "GA"}), ["unknown global algorithm"]),
    (lambda d: d.update(optimizer={"generations": 5}), ["unknown key", "generations"]),
    (lambda d: d["views"][0].pop("mask"), ["view 'A'", "no target"]),
])
def test_bad_registration_settings_write_nothing(case, tmp_path, capsys, change, fragments, gl_platform):
    _edit(case, change)
    out = tmp_path / "result.json"
    _fails(["register", str(case), "--out", str(out), "--quiet", "--platform", gl_platform], capsys, *fragments)
    assert not out.exists()


def test_target_of_the_wrong_size(case, tmp_path, capsys, gl_platform):
    cv2.imwrite(str(case.parent / "A_mask.png"), np.zeros((100, 90), np.uint8))
    err = _fails(["register", str(case), "--out", str(tmp_path / "r.json"), "--quiet", "--platform", gl_platform],
                 capsys, "view 'A'", "mask", "A_mask.png is 90x100 px", "image_size_px is [320, 320]")
    assert "downsampled(" not in err  # the CLI's user is told what to fix in the files, not a Python call


def test_missing_and_broken_files(tmp_path, capsys, gl_platform):
    _fails(["render", str(tmp_path / "none.json"), "--out", str(tmp_path)], capsys, "not found")
    bad = tmp_path / "bad.json"
    bad.write_text("{ not json")
    _fails(["render", str(bad), "--out", str(tmp_path)], capsys, "not valid JSON")
    empty = tmp_path / "empty.stl"
    empty.write_bytes(b"")
    scene = write_json(tmp_path / "s.json", scene_dict(empty, biplane(1000, 700, 2.0, (64, 64)), np.eye(4)))
    _fails(["render", str(scene), "--out", str(tmp_path / "o"), "--platform", gl_platform], capsys, "mesh")


def test_load_scene_accepts_six_dof_initial_pose(scene_file):
    _edit(scene_file, lambda d: d.update(initial_pose={"rotation_deg": [0, 90, 0], "translation_mm": [1, 2, 3],
                                                     "convention": "thesis"}))
    scene = load_scene(scene_file)
    c = scene.pivot_mm
    np.testing.assert_allclose(scene.initial_world_from_mesh @ np.r_[c, 1], np.r_[c + [1, 2, 3], 1], atol=1e-9)


def test_help_explains_every_command(capsys):
    for command in ("render", "register", "demo"):
        with pytest.raises(SystemExit) as exit_info:
            main([command, "--help"])
        assert exit_info.value.code == 0
        assert "--platform" in capsys.readouterr().out


def test_calibrate_dlt_writes_a_fluoroscope_the_scene_accepts(tmp_path, capsys):
    from drrreg.calibration import calibration_cage
    from drrreg.fluoroscope import fluoroscope_from_dict

    true = biplane(1100, 760, 0.35, (1024, 1024))["A"]
    cage = calibration_cage(64)
    uv = true.project(cage) + np.random.default_rng(0).normal(0, 0.2, (len(cage), 2))
    points = tmp_path / "points.csv"
    points.write_text("X,Y,Z,u,v\n" + "".join(f"{x},{y},{z},{u},{v}\n" for (x, y, z), (u, v) in zip(cage, uv)))
    out = tmp_path / "fluoro.json"
    assert main(["calibrate", "dlt", str(points), "--image-size", "1024", "1024", "--pixel-spacing", "0.35",
                 "--out", str(out)]) == 0
    f = fluoroscope_from_dict(json.loads(out.read_text())["fluoroscope"])
    assert f.source_to_image_mm == pytest.approx(1100, rel=0.005)
    assert "reprojection RMS" in capsys.readouterr().out
    plane = cage[:, 2] == cage[:, 2].min()
    points.write_text("X,Y,Z,u,v\n" + "".join(f"{x},{y},{z},{u},{v}\n" for (x, y, z), (u, v) in zip(cage[plane], uv[plane])))
    _fails(["calibrate", "dlt", str(points), "--image-size", "1024", "1024", "--out", str(out)], capsys, "coplanar")


def test_segment_writes_an_outline_csv(tmp_path, capsys):
    from drrreg.io.images import read_outline_csv

    v, u = np.mgrid[0:120, 0:160]
    image = np.where((u - 80) ** 2 / 30**2 + (v - 60) ** 2 / 20**2 < 1, 60, 200).astype(np.uint8)
    cv2.imwrite(str(tmp_path / "img.png"), image)
    out = tmp_path / "outline.csv"
    assert main(["segment", str(tmp_path / "img.png"), "--roi-box", "30", "20", "130", "100", "--method", "otsu",
                 "--out", str(out), "--overlay", str(tmp_path / "ov.png")]) == 0
    outline = read_outline_csv(out)
    radius = np.hypot((outline[:, 0] - 80) / 30, (outline[:, 1] - 60) / 20)
    assert np.abs(radius - 1).max() < 0.06 and (tmp_path / "ov.png").exists()
    _fails(["segment", str(tmp_path / "img.png"), "--out", str(out)], capsys, "--roi")


def test_mesh_scale_for_meshes_in_metres(tmp_path, humerus, gl_platform):
    metres = tmp_path / "humerus_m.stl"
    humerus.copy().apply_scale(0.001).export(metres)
    scene = write_json(tmp_path / "s.json", scene_dict(metres, biplane(1000, 700, 2.0, (96, 96)), np.eye(4)))
    assert main(["render", str(scene), "--mesh-scale", "m", "--kind", "drr", "--out", str(tmp_path / "m"),
                 "--platform", gl_platform]) == 0
    assert main(["render", str(scene), "--mesh-scale", "1000", "--kind", "drr", "--out", str(tmp_path / "k"),
                 "--platform", gl_platform]) == 0
    in_m, in_k = (np.load(tmp_path / d / "A_drr.npy") for d in ("m", "k"))
    np.testing.assert_allclose(in_m, in_k)
    assert 20 < in_m.max() < 80


@pytest.fixture(scope="module")
def demo_scene(tmp_path_factory, renderer, humerus):
    """A small scene file with its masks, made once."""
    pivot = mesh_centroid(humerus)
    truth = world_from_mesh([10, -20, 5], [2, -3, 4], "thesis", pivot)
    return write_case(tmp_path_factory.mktemp("small"), MESH, humerus, biplane(1000, 700, 5.0, (64, 64)), truth,
                      truth, renderer, target="mask", optimizer={"seed": 0})


@pytest.mark.slow
def test_a_mesh_in_metres_read_as_mm_is_flagged_failed_naming_units(demo_scene, tmp_path, humerus, gl_platform):
    metres = tmp_path / "humerus_m.stl"
    humerus.copy().apply_scale(0.001).export(metres)
    doc = json.loads(demo_scene.read_text())
    doc["mesh"] = str(metres)
    scene = write_json(demo_scene.parent / "metres.json", doc)
    out = tmp_path / "result.json"
    assert main(["register", str(scene), "--out", str(out), "--quiet", "--platform", gl_platform]) == 0
    quality = json.loads(out.read_text())["quality"]
    assert quality["flag"] == "failed" and "units" in quality["reason"], quality


@pytest.mark.parametrize("change, fragment", [
    ({"optimizer": {"seed": "x"}}, "seed must be a whole number"),
    ({"optimizer": {"seed": -1}}, "seed must be a whole number"),
    ({"optimizer": {"restarts": -1}}, "restarts must be a whole number"),
    ({"objective": {"iou": -1}}, "weight of 'iou' must be a finite number of at least 0"),
    ({"serach": {"rotation_deg": 5}}, "['serach'] (did you mean 'search'?)"),
    ({"optimiser": {"seed": 1}}, "['optimiser'] (did you mean 'optimizer'?)"),
])
def test_bad_settings_are_refused_before_any_work(demo_scene, tmp_path, capsys, change, fragment):
    """Values that used to crash with a traceback or be ignored in silence: exit 2, naming file and key."""
    doc = json.loads(demo_scene.read_text())
    for key, value in change.items():
        doc[key] = {**doc.get(key, {}), **value} if key in doc else value
    bad = demo_scene.with_name(f"bad_{abs(hash(fragment))}.json")
    bad.write_text(json.dumps(doc))
    capsys.readouterr()
    assert main(["register", str(bad), "--out", str(tmp_path / "r.json"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("drrreg: error: ") and str(bad) in err and fragment in err, err
    assert not (tmp_path / "r.json").exists()


def test_deeply_nested_json_is_refused_cleanly(tmp_path, capsys):
    deep = tmp_path / "deep.json"
    deep.write_text('{"a":' * 100000 + "1" + "}" * 100000)
    assert main(["register", str(deep), "--out", str(tmp_path / "r.json")]) == 2
    assert "nested too deeply" in capsys.readouterr().err
