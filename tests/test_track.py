"""Tracking sequences: accuracy on synthetic motion, missing frames, resuming, smoothing, the CLI."""

import gc
import json
import logging
import shutil

import cv2
import numpy as np
import pytest

from drrreg.cli import main
from drrreg.fluoroscope import biplane
from drrreg.mesh import load_mesh, mesh_centroid
from drrreg.phantoms import phantom_path
from drrreg.pose import geodesic_angle_deg, pose_parameters, world_from_mesh
from drrreg.io.scene import SceneError
from drrreg.synthetic import write_synthetic_sequence
from drrreg.track import (
    COLUMNS,
    DOF_COLUMNS,
    FLOOR_FRAMES,
    FLOOR_MULTIPLE,
    FLAG_COLOURS,
    POSE_COLUMNS,
    SE_COLUMNS,
    load_sequence,
    predict_pose,
    read_poses,
    smooth_poses,
    threshold_from_floor,
    track,
)

FRAMES = 6
TOLERANCE = (0.2, 0.1)  # deg, mm at the centroid: 384 px images of 1.33 mm pixels (0.95 mm at the bone)


def true_poses(pivot):
    """About 1 deg and 1 mm per frame, with a little acceleration."""
    base = world_from_mesh([10, -20, 5], [2, -3, 4], "thesis", pivot)
    centre = base[:3, :3] @ pivot + base[:3, 3]
    return np.stack([world_from_mesh([0.6 * k, -0.5 * k, 0.4 * k + 0.03 * k * k],
                                     [0.6 * k, -0.5 * k + 0.04 * k * k, 0.5 * k], "rotvec", centre) @ base
                     for k in range(FRAMES)])


def errors(pose, truth, pivot):
    d = (pose - truth)[:3, :3] @ pivot + (pose - truth)[:3, 3]
    return geodesic_angle_deg(pose, truth), float(np.linalg.norm(d))


def pose_of(row):
    return np.array([row[c] for c in POSE_COLUMNS]).reshape(4, 4)


@pytest.fixture(scope="module")
def case(tmp_path_factory, renderer, humerus, decimated_file):
    """A 6-frame biplane sequence of a 3000-face humerus, tracked once."""
    folder = tmp_path_factory.mktemp("sequence")
    mesh_path = folder / "humerus_3k.stl"
    mesh = decimated_file(humerus, 3000, mesh_path)
    pivot = mesh_centroid(mesh)
    truth = true_poses(pivot)
    centre = truth[0, :3, :3] @ pivot + truth[0, :3, 3]
    start = world_from_mesh([1.0, -0.5, 0.5], [1.0, 0.5, -1.0], "rotvec", centre) @ truth[0]
    path = write_synthetic_sequence(folder / "case", biplane(1000, 700, 512 / 384, (384, 384)),
                                    {"humerus": (mesh_path, mesh)}, {"humerus": truth}, renderer, {"humerus": start},
                                    optimizer={"max_evals": 300, "local_max_evals": 100})
    result = track(load_sequence(path), folder / "poses.csv", renderer)
    return {"path": path, "truth": truth, "pivot": pivot, "result": result, "csv": folder / "poses.csv"}


def test_tracking_recovers_every_frame(case):
    result = case["result"]
    assert result.computed == FRAMES and result.resumed == 0
    assert [r["frame"] for r in result.rows] == list(range(FRAMES))
    for row in result.rows:
        assert row["flag"] == "ok", row
        rotation, translation = errors(pose_of(row), case["truth"][row["frame"]], case["pivot"])
        assert rotation < TOLERANCE[0] and translation < TOLERANCE[1], (row["frame"], rotation, translation)
        dofs = np.r_[pose_parameters(pose_of(row), "thesis", case["pivot"])]
        np.testing.assert_allclose([row[c] for c in DOF_COLUMNS], dofs, atol=1e-9)
        # each frame's standard errors: biplane, so every one small, yet above the floating-point floor
        standard_errors = [row[c] for c in SE_COLUMNS]
        assert all(1e-5 < e < 0.5 for e in standard_errors), (row["frame"], standard_errors)
    assert read_poses(case["csv"]) == result.rows
    assert case["csv"].read_text().splitlines()[0] == ",".join(COLUMNS)


@pytest.mark.slow
def test_soft_mask_frames(case, renderer, tmp_path):
    doc = json.loads(case["path"].read_text())
    mesh_path = case["path"].parent / doc["bones"][0]["mesh"]
    path = write_synthetic_sequence(tmp_path / "soft", biplane(1000, 700, 512 / 384, (384, 384)),
                                    {"humerus": (mesh_path, load_mesh(mesh_path))}, {"humerus": case["truth"]},
                                    renderer, {"humerus": pose_of(case["result"].rows[0])}, frame_type="soft_mask")
    frame = cv2.imread(str(next((tmp_path / "soft" / "A").glob("*.png"))), cv2.IMREAD_UNCHANGED)
    assert len(np.unique(frame)) > 2  # graded edges
    result = track(load_sequence(path), tmp_path / "poses.csv", renderer)
    assert [r["flag"] for r in result.rows] == ["ok"] * FRAMES
    for row in result.rows:
        rotation, translation = errors(pose_of(row), case["truth"][row["frame"]], case["pivot"])
        assert rotation < TOLERANCE[0] and translation < TOLERANCE[1], (row["frame"], rotation, translation)
    with pytest.raises(ValueError, match="frame_type"):
        write_synthetic_sequence(tmp_path / "x", {}, {}, {}, renderer, frame_type="probability")


@pytest.mark.slow
def test_a_jump_beyond_the_narrow_search_falls_back_to_the_global_search(case, renderer, tmp_path):
    doc = json.loads(case["path"].read_text())
    mesh_path = case["path"].parent / doc["bones"][0]["mesh"]
    mesh = load_mesh(mesh_path)
    truth = case["truth"][:4].copy()
    truth[3, :3, 3] += [9.0, -4.0, 0.0]  # 10 mm off the constant-velocity prediction
    path = write_synthetic_sequence(tmp_path / "jump", biplane(1000, 700, 512 / 384, (384, 384)),
                                    {"humerus": (mesh_path, mesh)}, {"humerus": truth}, renderer,
                                    search={"rotation_deg": 10, "translation_mm": 15},
                                    optimizer={"max_evals": 300, "local_max_evals": 100, "seed": 0})
    result = track(load_sequence(path), tmp_path / "poses.csv", renderer)
    assert [r["flag"] for r in result.rows] == ["ok", "ok", "ok", "global_fallback"]
    assert result.frames_with("global_fallback") == [3]
    rotation, translation = errors(pose_of(result.rows[3]), truth[3], case["pivot"])
    assert rotation < TOLERANCE[0] and translation < TOLERANCE[1], (rotation, translation)


@pytest.mark.slow
def test_two_bones_each_with_its_own_mesh_pose_and_masks(tmp_path, renderer, humerus, decimated_file):
    meshes, truth = {}, {}
    for name, mesh in (("humerus", humerus), ("scapula", load_mesh(phantom_path("scapula")))):
        meshes[name] = (tmp_path / f"{name}.stl", decimated_file(mesh, 3000, tmp_path / f"{name}.stl"))
        pivot = mesh_centroid(meshes[name][1])
        truth[name] = true_poses(pivot)[:3] if name == "humerus" else np.stack(
            [world_from_mesh([0.3 * k, 0.2 * k, -0.4 * k], [-0.5 * k, 0.3 * k, 0.2 * k], "rotvec", pivot)
             for k in range(3)])
    path = write_synthetic_sequence(tmp_path / "case", biplane(1000, 700, 512 / 384, (384, 384)), meshes, truth,
                                    renderer, tracking={"mask_others": True})
    assert set(json.loads(path.read_text())["views"][0]["frames"]) == {"humerus", "scapula"}
    result = track(load_sequence(path), tmp_path / "poses.csv", renderer)
    assert [(r["frame"], r["bone"]) for r in result.rows] == [(k, b) for k in range(3) for b in ("humerus", "scapula")]
    for row in result.rows:
        assert row["flag"] == "ok", row
        rotation, translation = errors(pose_of(row), truth[row["bone"]][row["frame"]],
                                       mesh_centroid(meshes[row["bone"]][1]))
        assert rotation < 0.3 and translation < TOLERANCE[1], (row["bone"], row["frame"], rotation, translation)


def _without_seconds(text):
    i = COLUMNS.index("seconds")
    return [line.split(",")[:i] + line.split(",")[i + 1:] for line in text.splitlines()]


def test_resume_after_interruption_gives_the_same_csv(case, renderer, tmp_path):
    lines = case["csv"].read_text().splitlines(keepends=True)
    cut = tmp_path / "poses.csv"
    cut.write_text("".join(lines[:4]) + lines[4][: len(lines[4]) // 2])  # frames 0-2, then half of frame 3's line
    result = track(load_sequence(case["path"]), cut, renderer)
    assert (result.resumed, result.computed) == (3, FRAMES - 3)
    assert _without_seconds(cut.read_text()) == _without_seconds(case["csv"].read_text())


@pytest.mark.slow
def test_missing_and_corrupt_frames_are_flagged_and_skipped(case, renderer, tmp_path, caplog):
    folder = shutil.copytree(case["path"].parent, tmp_path / "case")
    (folder / "A" / "humerus_00002.png").unlink()
    (folder / "B" / "humerus_00004.png").write_bytes(b"not a PNG")
    with caplog.at_level(logging.WARNING, logger="drrreg.track"):
        result = track(load_sequence(folder / "sequence.json"), tmp_path / "poses.csv", renderer)
    err = caplog.text
    assert "frame 2" in err and "frame 4" in err and "missing_frame" in err
    flags = {r["frame"]: r["flag"] for r in result.rows}
    assert flags == {0: "ok", 1: "ok", 2: "missing_frame", 3: "ok", 4: "missing_frame", 5: "ok"}
    for row in result.rows:
        if row["flag"] == "missing_frame":
            assert np.isnan(pose_of(row)).all()
        else:
            rotation, translation = errors(pose_of(row), case["truth"][row["frame"]], case["pivot"])
            assert rotation < TOLERANCE[0] and translation < TOLERANCE[1], (row["frame"], rotation, translation)
    assert len(read_poses(tmp_path / "poses.csv")) == FRAMES


def test_cli_resumes_a_finished_run_and_writes_overlays_and_smoothing(case, tmp_path, gl_platform, capsys):
    out = tmp_path / "poses.csv"
    shutil.copy(case["csv"], out)
    assert main(["track", str(case["path"]), "--out", str(out), "--overlay", str(tmp_path / "ov"), "--smooth", "3",
                 "--quiet", "--platform", gl_platform]) == 0
    stdout = capsys.readouterr().out
    assert "tracked 0 frame(s)" in stdout and f"{FRAMES} already in" in stdout and f"{FRAMES} ok" in stdout
    assert "fallback threshold from the sequence's floor: humerus" in stdout
    sheet = cv2.imread(str(tmp_path / "ov" / "contact_sheet.png"))[..., ::-1]
    border = (sheet == np.asarray(FLAG_COLOURS["ok"], np.uint8)).all(axis=-1).astype(np.uint8)
    _, _, stats, _ = cv2.connectedComponentsWithStats(border)
    assert sum(s[cv2.CC_STAT_AREA] > 1000 for s in stats[1:]) == FRAMES  # every frame's cell framed as ok
    assert sheet.shape[1] >= 3 * 2 * 192  # 3 columns of 2 views of 192 px
    assert (tmp_path / "ov" / "frame_00005_B.png").is_file()
    smoothed = read_poses(tmp_path / "poses_smoothed.csv")
    assert [r["frame"] for r in smoothed] == list(range(FRAMES))


def test_tracking_keeps_no_frame_alive(case):
    # nlopt's callbacks once formed a cycle through C++ that kept every registration's Problem alive.
    from drrreg.registration import Problem

    gc.collect()
    assert not [o for o in gc.get_objects() if isinstance(o, Problem)]


def test_predict_pose_extrapolates_constant_velocity_across_gaps():
    step = world_from_mesh([1.0, -2.0, 0.5], [0.3, 0.2, -1.0], "rotvec", [10, 20, 30])
    first = world_from_mesh([10, 20, 30], [5, 6, 7])
    poses = [first @ np.linalg.matrix_power(step, k) for k in range(6)]
    initial = np.eye(4)
    np.testing.assert_array_equal(predict_pose([], 0, initial), initial)
    np.testing.assert_array_equal(predict_pose([(0, poses[0])], 1, initial), poses[0])
    np.testing.assert_allclose(predict_pose([(0, poses[0]), (1, poses[1])], 2, initial), poses[2], atol=1e-12)
    np.testing.assert_allclose(predict_pose([(1, poses[1]), (3, poses[3])], 4, initial), poses[4], atol=1e-9)
    np.testing.assert_allclose(predict_pose([(2, poses[2]), (3, poses[3])], 5, initial), poses[5], atol=1e-9)


def _rows(poses, pivot, flags=None):
    rows = []
    for k, T in enumerate(poses):
        rotation, translation = pose_parameters(T, "thesis", pivot)
        rows.append({"frame": k, "bone": "b", **dict(zip(POSE_COLUMNS, T.ravel().tolist())),
                     **dict(zip(DOF_COLUMNS, np.r_[rotation, translation].tolist())), "objective": 0.1,
                     "evaluations": 10, "seconds": 0.1, "flag": (flags or {}).get(k, "ok")})
    return rows


def test_smoothing_keeps_quadratic_motion_and_reduces_noise():
    pivot = np.array([1.0, 2.0, 3.0])
    truth = [world_from_mesh([0.8 * k, -0.3 * k, 0.5 * k], [k + 0.1 * k * k, -0.5 * k, 0.02 * k * k], "rotvec",
                             pivot) for k in range(15)]
    flags = {7: "poor"}  # left out of the fits, and copied as it is
    exact = smooth_poses(_rows(truth, pivot, flags), {"b": pivot}, window=7)
    for row, T in zip(exact, truth):
        np.testing.assert_allclose(pose_of(row), T, atol=1e-9)
    rng = np.random.default_rng(0)
    noisy = [world_from_mesh(rng.normal(0, 0.1, 3), rng.normal(0, 0.1, 3), "rotvec", pivot) @ T for T in truth]
    smoothed = smooth_poses(_rows(noisy, pivot), {"b": pivot}, window=7)

    def mean_error(rows):
        return np.mean([np.linalg.norm(pose_of(r)[:3, 3] - T[:3, 3]) for r, T in zip(rows, truth)])

    assert mean_error(smoothed) < 0.7 * mean_error(_rows(noisy, pivot))
    with pytest.raises(ValueError, match="odd number"):
        smooth_poses(exact, {"b": pivot}, window=4)


@pytest.mark.parametrize("change, fragment", [
    (lambda d: d.pop("bones"), "'bones' must be a non-empty list"),
    (lambda d: d["views"][0].update(frames="A/nothing_*.png"), "no file matches"),
    (lambda d: d["views"][1].update(frames={"femur": "B/*.png"}), "give the frames of each bone"),
    (lambda d: d.update(tracking={"rotation": 5}), "unknown key(s) ['rotation']"),
    (lambda d: d.update(tracking={"downsample": 0}), "downsample must be a whole number >= 1"),
    (lambda d: d.update(frame_type="image"), "needs the intensity objectives"),
    (lambda d: d["bones"][0].update(initial_pose={"world_from_mesh": np.eye(3).tolist()}), "4x4"),
    (lambda d: d.setdefault("optimizer", {}).update(estimate_shell_thickness=True),
     "estimate_shell_thickness is not used for tracking"),
])
def test_bad_sequence_files_name_the_key(case, tmp_path, change, fragment):
    doc = json.loads(case["path"].read_text())
    change(doc)
    path = case["path"].parent / "bad.json"
    path.write_text(json.dumps(doc))
    with pytest.raises(SceneError, match="bad.json") as info:
        load_sequence(path)
    assert fragment in str(info.value)


def test_a_second_writer_is_refused_and_resume_drops_duplicated_rows(case, renderer, tmp_path, caplog):
    from drrreg.errors import OutputError
    from drrreg.io.files import lock_file

    out = tmp_path / "poses.csv"
    with lock_file(out), pytest.raises(OutputError, match="another drrreg run is writing"):
        track(load_sequence(case["path"]), out, renderer)
    assert not out.exists()  # refused before anything was written
    lines = case["csv"].read_text().splitlines(keepends=True)
    out.write_text("".join(lines) + "".join(lines[2:4]) + lines[-1])  # as two runs appending to one file
    with caplog.at_level("WARNING", logger="drrreg.track"):
        result = track(load_sequence(case["path"]), out, renderer)
    assert (result.resumed, result.computed) == (FRAMES, 0)
    assert "3 duplicated row(s)" in caplog.text
    assert [r["frame"] for r in read_poses(out)] == list(range(FRAMES))


@pytest.fixture(scope="module")
def coarse_case(tmp_path_factory, renderer, humerus, decimated_file):
    """Masks of a 3000-face humerus tracked with a 300-face one: its floor (~6 px^2) is far above 0.25 px^2 a view."""
    folder = tmp_path_factory.mktemp("coarse")
    fine = decimated_file(humerus, 3000, folder / "fine.stl")
    decimated_file(humerus, 300, folder / "coarse.stl")
    truth = true_poses(mesh_centroid(fine))[:4]
    path = write_synthetic_sequence(folder / "case", biplane(1000, 700, 512 / 384, (384, 384)),
                                    {"humerus": (folder / "fine.stl", fine)}, {"humerus": truth}, renderer,
                                    optimizer={"max_evals": 100, "local_max_evals": 50})
    doc = json.loads(path.read_text())
    doc["bones"][0]["mesh"] = str(folder / "coarse.stl")
    path.write_text(json.dumps(doc))
    return path


def test_a_coarse_model_sets_its_own_threshold_and_tracks_at_narrow_search_speed(coarse_case, renderer, tmp_path,
                                                                                 caplog):
    with caplog.at_level(logging.INFO, logger="drrreg.track"):
        result = track(load_sequence(coarse_case), tmp_path / "poses.csv", renderer)
    objectives = [r["objective"] for r in result.rows]
    assert min(objectives) > 2 * 0.5  # the floor is above the old fixed threshold of 0.25 px^2 a view
    threshold = result.thresholds["humerus"]
    assert threshold == pytest.approx(FLOOR_MULTIPLE * np.median(objectives[:FLOOR_FRAMES]))
    assert f"fallback threshold {threshold:.4g}" in caplog.text
    assert [r["flag"] for r in result.rows] == ["ok"] * 4 and result.advice == ""
    # the first frame, from the initial pose, falls back; the others run the narrow search only (200 evaluations)
    assert all(r["evaluations"] <= 200 for r in result.rows[1:]), [r["evaluations"] for r in result.rows]
    assert read_poses(tmp_path / "poses.csv") == result.rows  # the held first frames were written, flagged
    resumed = track(load_sequence(coarse_case), tmp_path / "poses.csv", renderer)
    assert resumed.thresholds == result.thresholds and resumed.computed == 0


@pytest.mark.slow
def test_many_poor_frames_say_what_to_change(coarse_case, renderer, tmp_path, caplog):
    doc = json.loads(coarse_case.read_text())
    doc["tracking"] = {"fallback_threshold": 1.0}  # below the coarse model's floor: every frame poor
    path = coarse_case.parent / "low.json"
    path.write_text(json.dumps(doc))
    with caplog.at_level(logging.WARNING, logger="drrreg"):
        result = track(load_sequence(path), tmp_path / "poses.csv", renderer)
    assert [r["flag"] for r in result.rows] == ["poor"] * 4
    # what is logged is what the CSV says: one line per poor frame, none from the frames' searches
    poor_lines = [r.getMessage() for r in caplog.records if "poor fit, objective" in r.getMessage()]
    assert len(poor_lines) == 4 and all("above the fallback threshold 1" in line for line in poor_lines), poor_lines
    assert not [r for r in caplog.records if r.name == "drrreg.registration" and r.getMessage().startswith("fit ")]
    assert "4 of 4 frames poor for bone 'humerus'" in result.advice and "raise tracking.fallback_threshold" in \
        result.advice and "finer mesh" in result.advice
    assert result.advice in caplog.text
    truth = np.array(doc["truth"]["humerus"]["world_from_mesh"])
    pivot = mesh_centroid(load_mesh(coarse_case.parent.parent / "coarse.stl"))
    # the poor frames still predict the next ones (never the initial pose again): every frame near its truth
    for row in result.rows:
        rotation, translation = errors(pose_of(row), truth[row["frame"]], pivot)
        assert rotation < 10 and translation < 2, (row["frame"], rotation, translation)


def test_threshold_from_floor():
    assert threshold_from_floor([1.0, 2.0, 30.0]) == FLOOR_MULTIPLE * 2.0  # the median: one bad frame does not count
    assert threshold_from_floor([0.01, 0.02, 0.02], least=0.5) == 0.5
    with pytest.raises(ValueError, match="no finite objective"):
        threshold_from_floor([float("nan")])


@pytest.mark.slow
def test_poor_frames_still_predict_the_next_ones_not_the_initial_pose(case, renderer, tmp_path):
    doc = json.loads(case["path"].read_text())
    mesh_path = case["path"].parent / doc["bones"][0]["mesh"]
    pivot = case["pivot"]
    base = case["truth"][0]
    centre = base[:3, :3] @ pivot + base[:3, 3]
    # 4 mm a frame: frame 4 is 16 mm from the initial pose, beyond a +/-5 mm global search around it
    truth = np.stack([world_from_mesh([0, 0, 0], [4.0 * k, 0, 0], "rotvec", centre) @ base for k in range(5)])
    path = write_synthetic_sequence(tmp_path / "far", biplane(1000, 700, 512 / 384, (384, 384)),
                                    {"humerus": (mesh_path, load_mesh(mesh_path))}, {"humerus": truth}, renderer,
                                    tracking={"fallback_threshold": 1e-6},  # every frame poor
                                    search={"rotation_deg": 5, "translation_mm": 5},
                                    optimizer={"max_evals": 100, "local_max_evals": 50})
    result = track(load_sequence(path), tmp_path / "poses.csv", renderer)
    assert [r["flag"] for r in result.rows] == ["poor"] * 5
    for row in result.rows:
        rotation, translation = errors(pose_of(row), truth[row["frame"]], pivot)
        assert rotation < TOLERANCE[0] and translation < TOLERANCE[1], (row["frame"], rotation, translation)
