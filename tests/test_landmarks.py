"""Initial poses from landmarks: triangulation, the rigid fit, its refusals, the landmark files, drrreg init."""

import json
import logging
import os
from pathlib import Path

import numpy as np
import pytest

from drrreg.cli import main
from drrreg.errors import InputError
from drrreg.fluoroscope import biplane, orthographic_views
from drrreg.io.files import write_json
from drrreg.io.landmarks import read_landmarks_2d, read_landmarks_3d
from drrreg.io.scene import load_scene, scene_dict
from drrreg.landmarks import MAX_RMS_PX, fit_landmarks, triangulate
from drrreg.mesh import mesh_centroid
from drrreg.phantoms import phantom_path
from drrreg.pose import geodesic_angle_deg, transform_points, world_from_mesh

MESH = phantom_path("humerus")
SHARED = Path(os.environ.get("DRRREG_SHARED", Path(__file__).resolve().parents[1].parent / "shared"))
WRIST = SHARED / "data" / "autoscoper_wrist"


@pytest.fixture(scope="module")
def model(humerus):
    """Five vertices of the humerus phantom far apart: its two ends and its extremes across the shaft."""
    v = humerus.vertices
    index = [np.argmin(v[:, 2]), np.argmax(v[:, 2]), np.argmin(v[:, 0]), np.argmax(v[:, 0]), np.argmax(v[:, 1])]
    return {f"L{i}": v[k] for i, k in enumerate(index)}


@pytest.fixture(scope="module")
def truth(humerus):
    return world_from_mesh([10, -20, 5], [2, -3, 4], "thesis", mesh_centroid(humerus))


def picks(model, views, pose, noise_px=0.0, seed=0):
    """Each model landmark at `pose` projected into every view, with Gaussian noise (px)."""
    rng = np.random.default_rng(seed)
    return {name: {v: f.project(transform_points(pose, [p]))[0] + rng.normal(0, noise_px, 2) for v, f in views.items()}
            for name, p in model.items()}


def centre_error_mm(found, truth, centre):
    return transform_points(found, centre) - transform_points(truth, centre)


def test_triangulation_is_exact_through_perspective_and_orthographic_views(model, truth):
    for views in (biplane(), orthographic_views(pixel_spacing_mm=1.0)):
        tri = triangulate(picks(model, views, truth), views)
        for name, p in model.items():
            np.testing.assert_allclose(tri.points_mm[name], transform_points(truth, p), atol=1e-6)
            assert set(tri.residuals_px[name]) == set(views) and max(tri.residuals_px[name].values()) < 1e-6


def test_triangulation_leaves_out_a_landmark_in_one_view_and_reports_residuals(model, truth):
    views = biplane()
    seen = picks(model, views, truth, noise_px=1.0)
    del seen["L0"]["B"]
    tri = triangulate(seen, views)
    assert "L0" not in tri.points_mm and len(tri.points_mm) == 4
    # 1 px of noise per pick: the triangulated point reprojects within a few px of each pick
    assert all(0 < r < 4 for views_ in tri.residuals_px.values() for r in views_.values())


def test_triangulation_leaves_out_landmarks_whose_rays_are_nearly_parallel(model, truth):
    views = biplane(inter_beam_angle_deg=1.0)  # below MIN_RAY_ANGLE_DEG: no depth to speak of
    assert triangulate(picks(model, views, truth), views).points_mm == {}
    views = biplane(inter_beam_angle_deg=3.0)
    assert len(triangulate(picks(model, views, truth), views).points_mm) == len(model)


def test_biplane_pose_within_the_bound_that_1_px_of_noise_allows(model, truth, humerus):
    """1 px at the detector is 0.35 mm at the isocentre (0.5 mm / magnification 1.43); five landmarks
    whose least spread off the humerus's long axis is 24 mm give a rotation error of about
    0.35 / (24 sqrt(5)) rad = 0.2 deg per axis and 0.35 / sqrt(5) = 0.16 mm at the centroid: 1 deg and 1 mm
    are over 3 standard deviations (the largest of 100 seeds: 0.86 deg, 0.48 mm)."""
    views = biplane()
    fit = fit_landmarks(model, picks(model, views, truth, noise_px=1.0, seed=3), views)
    assert geodesic_angle_deg(fit.world_from_mesh, truth) < 1.0
    assert np.linalg.norm(centre_error_mm(fit.world_from_mesh, truth, mesh_centroid(humerus))) < 1.0
    assert {name: set(r) for name, r in fit.residuals_px.items()} == {name: {"A", "B"} for name in model}
    assert 0.5 < fit.rms_px < 2.0  # 2 x 10 residuals, 6 fitted: about sqrt(14 / 20) of the noise's 1.41 px
    assert set(fit.residuals_mm) == set(model) and max(fit.residuals_mm.values()) < 2.0


def test_noise_free_orthographic_biplane_fit_is_exact(model, truth):
    views = orthographic_views(pixel_spacing_mm=1.0)
    fit = fit_landmarks(model, picks(model, views, truth), views)
    np.testing.assert_allclose(fit.world_from_mesh, truth, atol=1e-6)


def test_landmarks_seen_in_one_view_each_still_count(model, truth, humerus):
    """Two landmarks in both views, the others in one: too few to triangulate a start, found by the search."""
    views = biplane()
    seen = picks(model, views, truth, noise_px=1.0, seed=1)
    for name, lacking in (("L2", "B"), ("L3", "A"), ("L4", "B")):
        del seen[name][lacking]
    fit = fit_landmarks(model, seen, views)
    assert geodesic_angle_deg(fit.world_from_mesh, truth) < 2.0
    assert np.linalg.norm(centre_error_mm(fit.world_from_mesh, truth, mesh_centroid(humerus))) < 2.0
    assert set(fit.residuals_mm) == {"L0", "L1"} and set(fit.residuals_px["L3"]) == {"B"}


def test_single_view_fits_with_a_weak_depth_and_says_so(model, truth, humerus, caplog):
    """One view: the depth along the beam rests on the landmarks' size in the picture (over 20 seeds up to
    5 mm along the beam, 1 mm across it, 2 deg)."""
    view = {"A": biplane()["A"]}  # looks along world +Y
    with caplog.at_level(logging.WARNING, logger="drrreg.landmarks"):
        fit = fit_landmarks(model, picks(model, view, truth, noise_px=1.0, seed=0), view)
    assert "every landmark is in view 'A'" in caplog.text and "weak" in caplog.text
    error = centre_error_mm(fit.world_from_mesh, truth, mesh_centroid(humerus))
    assert np.hypot(error[0], error[2]) < 1.5 and abs(error[1]) < 10.0
    assert geodesic_angle_deg(fit.world_from_mesh, truth) < 3.0
    assert fit.residuals_mm == {} and fit.rms_px < 2.0


def test_three_landmarks_in_one_view_are_said_to_fit_several_poses(model, truth, caplog):
    """Three points in one perspective view fit up to four poses exactly (P3P): the warning names a rival."""
    three = {name: model[name] for name in ("L0", "L1", "L2")}
    view = {"A": biplane()["A"]}
    with caplog.at_level(logging.WARNING, logger="drrreg.landmarks"):
        fit = fit_landmarks(three, picks(three, view, truth), view)
    assert "fits the landmarks almost as well" in caplog.text and "add a landmark" in caplog.text
    assert fit.rms_px < 1e-6


def fails(*args, match, **kwargs):
    with pytest.raises(InputError, match=match) as error:
        fit_landmarks(*args, **kwargs)
    return str(error.value)


def test_refusals_name_what_to_fix(model, truth):
    views = biplane()
    seen = picks(model, views, truth, noise_px=0.5)
    files = {"observations_file": "picks.csv", "model_file": "model.csv"}
    three = {k: model[k] for k in ("L0", "L1", "L2")}
    fails(three, {k: seen[k] for k in ("L0", "L1")}, views, **files, match="'L2' of model.csv are picked in no view")
    fails({k: model[k] for k in ("L0", "L1")}, {k: seen[k] for k in ("L0", "L1")}, views,
          match="2 landmark.*at least 3")
    fails({**model, "extra": [0, 0, 0]}, seen, views, **files, match="'extra' of model.csv are picked in no view")
    fails(model, {**seen, "elbow": seen["L0"]}, views, **files, match="'elbow' of picks.csv are not in model.csv")
    line = {f"P{i}": np.array([0.0, 0.0, 40.0 * i]) + [0.5 * (i % 2), 0, 0] for i in range(4)}
    fails(line, picks(line, views, truth), views, **files, match="model.csv: the landmarks .* lie on one line")
    fails(model, {**seen, "L0": {"A": seen["L0"]["A"], "C": seen["L0"]["B"]}}, views, **files,
          match="picks.csv: landmark 'L0' is picked in view 'C', which the scene does not have \\(views: A, B\\)")
    fails(model, {**seen, "L1": {"A": np.array([1024.0, 10.0])}}, views, match="outside the view's 1024x1024 px")


def test_an_outlying_pick_is_named_with_its_view(model, truth):
    views = biplane()
    seen = picks(model, views, truth, noise_px=1.0)
    seen["L3"]["B"] = seen["L3"]["B"] + [0.0, 40.0]  # picked on another feature
    message = fails(model, seen, views, match="landmark 'L3' in view 'B' is .* px from where the fitted pose")
    assert "check that 'L3' is picked on the same feature" in message


def test_picks_that_fit_no_rigid_pose_are_refused_by_their_rms(model, truth):
    views = biplane()
    scaled = {name: 1.15 * p for name, p in model.items()}  # a model of another size: every pick off
    fails(scaled, picks(model, views, truth), views, match=f"RMS reprojection error .*more than {MAX_RMS_PX:g} px")


# --------------------------------------------------------------------------
# landmark files


def test_landmark_files_are_read_by_column_name(tmp_path):
    (tmp_path / "p.csv").write_text("view,landmark,u_px,v_px,note\nA,tip,10.5,20\n\nB,tip,30,40.25,x\n"
                                    "A,base,1,2,\n")
    (tmp_path / "m.csv").write_text("landmark,x_mm,y_mm,z_mm\ntip,1,2,3\nbase,-4,5.5,6e1\n")
    picked = read_landmarks_2d(tmp_path / "p.csv")
    assert {n: {v: uv.tolist() for v, uv in views.items()} for n, views in picked.items()} == {
        "tip": {"A": [10.5, 20.0], "B": [30.0, 40.25]}, "base": {"A": [1.0, 2.0]}}
    assert {n: p.tolist() for n, p in read_landmarks_3d(tmp_path / "m.csv").items()} == {
        "tip": [1.0, 2.0, 3.0], "base": [-4.0, 5.5, 60.0]}


@pytest.mark.parametrize("text, message", [
    ("landmark,view,u,v\ntip,A,1,2\n", "line 1: the header lacks column\\(s\\) u_px, v_px"),
    ("landmark,view,u_px,v_px\ntip,A,1,two\n", "line 2, column v_px: not a number: 'two'"),
    ("landmark,view,u_px,v_px\ntip,A,nan,2\n", "line 2, column u_px: must be finite"),
    ("landmark,view,u_px,v_px\ntip,A,1,2\ntip,A,3,4\n", "line 3: landmark 'tip' is given twice in view 'A'"),
    ("landmark,view,u_px,v_px\n,A,1,2\n", "line 2, column landmark: empty"),
    ("landmark,view,u_px,v_px\ntip,A,1\n", "line 2: 3 values, too few for the header"),
    ("\n\n", "empty file"),
])
def test_bad_2d_landmark_files_name_file_line_and_column(tmp_path, text, message):
    path = tmp_path / "p.csv"
    path.write_text(text)
    with pytest.raises(InputError, match=message) as error:
        read_landmarks_2d(path)
    assert str(error.value).startswith(str(path))


def test_bad_model_landmark_files_name_file_line_and_column(tmp_path):
    path = tmp_path / "m.csv"
    path.write_text("landmark,x_mm,y_mm,z_mm\ntip,1,2,3\ntip,4,5,6\n")
    with pytest.raises(InputError, match=r"m\.csv: line 3: landmark 'tip' is given twice"):
        read_landmarks_3d(path)
    path.write_text("landmark,x_mm,y_mm,z_mm\ntip,1,2,3mm\n")
    with pytest.raises(InputError, match=r"m\.csv: line 2, column z_mm: not a number: '3mm'"):
        read_landmarks_3d(path)
    with pytest.raises(InputError, match="not found"):
        read_landmarks_3d(tmp_path / "missing.csv")


# --------------------------------------------------------------------------
# drrreg init


def write_picks(path, seen):
    rows = [f"{name},{view},{uv[0]:.3f},{uv[1]:.3f}" for name, views in seen.items() for view, uv in views.items()]
    path.write_text("landmark,view,u_px,v_px\n" + "\n".join(rows) + "\n")
    return path


def write_model(path, model):
    path.write_text("landmark,x_mm,y_mm,z_mm\n" + "".join(f"{n},{p[0]:.17g},{p[1]:.17g},{p[2]:.17g}\n"
                                                          for n, p in model.items()))
    return path


@pytest.fixture
def init_files(tmp_path, model, truth):
    views = biplane(1000, 700, 2.0, (256, 256))
    doc = scene_dict(MESH, views, np.eye(4), optimizer={"seed": 4}, truth={"world_from_mesh": truth.tolist()})
    scene = write_json(tmp_path / "scene.json", doc)
    return (scene, write_picks(tmp_path / "picks.csv", picks(model, views, truth, noise_px=0.5)),
            write_model(tmp_path / "model.csv", model))


def test_init_writes_the_scene_with_the_fitted_pose_and_keeps_the_rest(init_files, tmp_path, truth, capsys):
    scene, picked, model_csv = init_files
    before = scene.read_bytes()
    out = tmp_path / "scene_init.json"
    assert main(["init", str(scene), "--landmarks-2d", str(picked), "--landmarks-3d", str(model_csv),
                 "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "RMS" in printed and all(f"L{i} " in printed for i in range(5)) and "A px" in printed
    assert scene.read_bytes() == before
    written, original = json.loads(out.read_text()), json.loads(before)
    pose = np.array(written.pop("initial_pose")["world_from_mesh"])
    original.pop("initial_pose")
    assert written == original  # views, mesh, settings and truth as they were
    # 2 mm pixels at 256 px: 0.5 px of noise is 0.7 mm at the isocentre, about 4 x the 1024 px case's error
    assert geodesic_angle_deg(pose, truth) < 2.0 and np.linalg.norm(pose[:3, 3] - truth[:3, 3]) < 4.0
    np.testing.assert_allclose(load_scene(out).initial_world_from_mesh, pose)


def test_init_poses_the_named_bone_of_a_scene_without_initial_poses(tmp_path, model, truth):
    views = biplane(1000, 700, 2.0, (256, 256))
    doc = {"views": scene_dict(MESH, views, np.eye(4))["views"],
           "bones": [{"name": "ulna", "mesh": str(MESH), "initial_pose": {"world_from_mesh": np.eye(4).tolist()}},
                     {"name": "radius", "mesh": str(MESH)}]}
    scene = write_json(tmp_path / "scene.json", doc)
    picked = write_picks(tmp_path / "p.csv", picks(model, views, truth, noise_px=0.5))
    model_csv = write_model(tmp_path / "m.csv", model)
    args = ["init", str(scene), "--landmarks-2d", str(picked), "--landmarks-3d", str(model_csv)]
    assert main([*args, "--bone", "radius", "--out", str(tmp_path / "out.json")]) == 0
    bones = {b.name: b for b in load_scene(tmp_path / "out.json").bones}
    assert geodesic_angle_deg(bones["radius"].initial_world_from_mesh, truth) < 2.0
    np.testing.assert_array_equal(bones["ulna"].initial_world_from_mesh, np.eye(4))


def test_init_refusals_exit_2_and_say_what_to_fix(init_files, tmp_path, model, capsys):
    scene, picked, model_csv = init_files
    args = ["init", str(scene), "--landmarks-2d", str(picked), "--landmarks-3d", str(model_csv)]
    other = tmp_path / "elsewhere"
    other.mkdir()
    bad_model = write_model(tmp_path / "bad.csv", {**model, "L0": model["L0"] + [0.0, 0.0, 60.0]})
    for argv, fragment in [
        ([*args, "--out", str(scene)], f"--out {scene}: is the input"),
        ([*args, "--out", str(picked)], "is the input"),
        ([*args, "--out", str(other / "s.json")], "write the new scene into the folder of"),
        ([*args, "--bone", "femur", "--out", str(tmp_path / "o.json")],
         "has one bone, 'bone' (its 'mesh'); leave --bone out"),
        ([*args[:4], "--landmarks-3d", str(bad_model), "--out", str(tmp_path / "o.json")], "check that 'L0'"),
    ]:
        before = scene.read_bytes()
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert err.startswith("drrreg: error: ") and fragment in err, err
        assert scene.read_bytes() == before and not (tmp_path / "o.json").exists()


@pytest.mark.skipif(not WRIST.is_dir(), reason="../shared/data/autoscoper_wrist is not present")
def test_init_recovers_the_wrists_radius_pose_from_its_ct_through_both_cameras():
    """Six landmarks of the radius CT (its bone voxels' extremes, mm in the volume's frame) projected
    through the two MayaCam cameras at the reference pose of frame 0002 with 2 px of noise (up to 1.3 deg
    and 0.45 mm over 10 seeds)."""
    from drrreg.io.cameras import read_autoscoper_camera
    from drrreg.io.volumes import read_volume

    volume = read_volume(WRIST / "volumes" / "rad_dcm_cropped.tif", voxel_size_mm=(0.39625, 0.39625, 0.625))
    k, j, i = np.nonzero(volume.attenuation_per_mm)
    voxels = transform_points(volume.mesh_from_voxel, np.stack([i, j, k], 1).astype(float))
    extremes = [f(voxels[:, axis]) for axis in range(3) for f in (np.argmin, np.argmax)]
    model = {f"P{n}": voxels[e] for n, e in enumerate(extremes)}
    cameras = {name: read_autoscoper_camera(WRIST / "calibration" / f"xr_calib_wrist_{name}.txt")
               for name in ("cam01", "cam02")}
    reference = json.loads((WRIST / "reference_0002.json").read_text())["bones"]["radius"]
    truth = np.array(reference["world_from_mesh"])
    fit = fit_landmarks(model, picks(model, cameras, truth, noise_px=2.0, seed=0), cameras)
    assert geodesic_angle_deg(fit.world_from_mesh, truth) < 3.0
    assert np.linalg.norm(centre_error_mm(fit.world_from_mesh, truth, reference["centroid_mesh_mm"])) < 1.5


def overlap_fraction(path):
    """Of an overlay picture's coloured pixels, the fraction where target and projection overlap (green)."""
    import cv2

    b, g, r = (channel.astype(int) for channel in cv2.split(cv2.imread(str(path))))
    green = (g > 60) & (g > 2 * b) & (g > 2 * r)
    blue_or_red = ((b > 60) & (b > 2 * g)) | ((r > 60) & (r > 2 * g))
    return green.sum() / (green.sum() + blue_or_red.sum())


def test_render_overlay_shows_the_initial_pose_that_init_found(tmp_path, renderer, humerus, model, truth,
                                                               gl_platform, capsys):
    from drrreg.synthetic import write_case

    views = biplane(1000, 700, 1.6, (320, 320))
    start = world_from_mesh([10, 0, 5], [15, -10, 5], "rotvec", mesh_centroid(humerus)) @ truth
    scene = write_case(tmp_path / "case", MESH, humerus, views, truth, start, renderer, target="mask")
    picked = write_picks(tmp_path / "p.csv", picks(model, views, truth, noise_px=0.5))
    found = scene.with_name("scene_init.json")
    assert main(["init", str(scene), "--landmarks-2d", str(picked), "--landmarks-3d",
                 str(write_model(tmp_path / "m.csv", model)), "--out", str(found)]) == 0
    for path, folder in ((scene, tmp_path / "start"), (found, tmp_path / "found")):
        assert main(["render", str(path), "--overlay", str(folder), "--platform", gl_platform]) == 0
        assert "overlay(s) of the initial pose" in capsys.readouterr().out
        assert not (folder / "renders.json").exists()  # no --out: the overlays alone
    for view in views:
        # the mask is the silhouette at the truth: the found pose covers it, the start pose misses much of it
        assert overlap_fraction(tmp_path / "found" / f"{view}_overlay.png") > 0.8
        assert overlap_fraction(tmp_path / "start" / f"{view}_overlay.png") < 0.6
    assert main(["render", str(scene), "--platform", gl_platform]) == 2
    assert "give --out DIR" in capsys.readouterr().err
