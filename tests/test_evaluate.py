"""`drrreg.evaluate` and `drrreg evaluate`: errors of found poses against known ones.

References are independent: scipy's rotations built from the bone-frame
perturbation that made the found pose, and plain numpy for the pivot and
landmark arithmetic.  No rendering: the results are written by hand in the
formats that register, track and batch write.
"""


import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from drrreg.cli import main
from drrreg.errors import InputError
from drrreg.evaluate import ERROR_COLUMNS, evaluate, pose_errors, read_pose_table, read_truth, summarise
from drrreg.fluoroscope import biplane
from drrreg.io.files import write_json, write_text
from drrreg.io.scene import scene_dict
from drrreg.phantoms import phantom_path
from drrreg.track import COLUMNS, DOF_COLUMNS, POSE_COLUMNS, write_poses

MESH = phantom_path("humerus")


def _rigid(R, t):
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def _perturbed(truth, rotvec_bone_deg, shift_world_mm, pivot):
    """A found pose: the truth turned by `rotvec_bone_deg` about the bone's own axes at `pivot`, then shifted."""
    R = truth[:3, :3] @ Rotation.from_rotvec(np.radians(rotvec_bone_deg)).as_matrix()
    at_pivot = truth[:3, :3] @ pivot + truth[:3, 3] + shift_world_mm
    return _rigid(R, at_pivot - R @ pivot)


def _random_truths(rng, n):
    return [_rigid(Rotation.random(random_state=rng).as_matrix(), rng.uniform(-50, 50, 3)) for _ in range(n)]


def test_pose_errors_match_the_perturbation_that_made_the_pose():
    rng = np.random.default_rng(3)
    pivot = np.array([5.0, -3.0, 40.0])
    landmark = np.array([0.0, 10.0, -150.0])
    for truth in _random_truths(rng, 20):
        rotvec, shift = rng.normal(0, 2.0, 3), rng.normal(0, 1.5, 3)
        found = _perturbed(truth, rotvec, shift, pivot)
        e = pose_errors(found, truth, pivot, landmark)
        np.testing.assert_allclose([e["rotation_x_deg"], e["rotation_y_deg"], e["rotation_z_deg"]], rotvec, atol=1e-9)
        assert e["geodesic_deg"] == pytest.approx(np.linalg.norm(rotvec), abs=1e-9)
        np.testing.assert_allclose([e["translation_x_mm"], e["translation_y_mm"], e["translation_z_mm"]], shift,
                                   atol=1e-9)
        assert e["translation_mm"] == pytest.approx(np.linalg.norm(shift), abs=1e-9)
        where = [(T[:3, :3] @ landmark + T[:3, 3]) for T in (found, truth)]
        assert e["landmark_mm"] == pytest.approx(np.linalg.norm(where[0] - where[1]), abs=1e-9)
    # the landmark defaults to the pivot
    e = pose_errors(found, truth, pivot)
    assert e["landmark_mm"] == pytest.approx(e["translation_mm"])


def _dof_table(path, rows, bone=None):
    header = ["frame"] + (["bone"] if bone else []) + DOF_COLUMNS
    lines = [",".join(header)] + [",".join(map(str, [f] + ([bone] if bone else []) + list(v))) for f, v in rows]
    return write_text(path, "\n".join(lines) + "\n")


def _thesis_pose(angles_deg, translation_mm, pivot):
    alpha, beta, gamma = angles_deg
    R = Rotation.from_euler("yzx", [beta, gamma, alpha], degrees=True).as_matrix()  # Rx(alpha) Rz(gamma) Ry(beta)
    return _rigid(R, pivot + np.asarray(translation_mm) - R @ pivot)


def test_pose_table_of_six_dof_columns_rotates_about_the_centroid(tmp_path):
    pivot = np.array([1.0, 2.0, -30.0])
    rows = [(0, [10, -20, 5, 2, -3, 4]), (4, [12.5, -18.0, 6.0, 3.5, -2.0, 4.5])]
    table = read_pose_table(_dof_table(tmp_path / "p.csv", rows), {"humerus": pivot})
    assert sorted(table) == [(None, 0), (None, 4)]
    for frame, values in rows:
        np.testing.assert_allclose(table[None, frame], _thesis_pose(values[:3], values[3:], pivot), atol=1e-12)
    with pytest.raises(InputError, match="centroid"):
        read_pose_table(tmp_path / "p.csv")  # 6-DOF columns without a pivot


def test_pose_table_refuses_missing_columns_naming_them(tmp_path):
    path = write_text(tmp_path / "p.csv", "frame,alpha_deg,gamma_deg,x_mm,y_mm\n0,1,2,3,4\n")
    with pytest.raises(InputError, match="missing column\\(s\\) beta_deg, z_mm") as info:
        read_pose_table(path, [0, 0, 0])
    assert str(path) in str(info.value)
    path = _dof_table(tmp_path / "twice.csv", [(1, [0] * 6), (1, [1] * 6)])
    with pytest.raises(InputError, match="line 3.*twice"):
        read_pose_table(path, [0, 0, 0])
    path = write_text(tmp_path / "nan.csv", "frame,alpha_deg,beta_deg,gamma_deg,x_mm,y_mm,z_mm\n0,1,2,3,4,5,nan\n")
    with pytest.raises(InputError, match="line 2.*finite"):
        read_pose_table(path, [0, 0, 0])


def _track_csv(path, poses: dict, flags=None):
    """A track CSV as `drrreg track` writes it: {(bone, frame): pose or None}."""
    rows = []
    for (bone, frame), pose in poses.items():
        row = {"frame": frame, "bone": bone, "objective": 0.1, "evaluations": 10, "seconds": 0.5,
               "flag": (flags or {}).get((bone, frame), "ok" if pose is not None else "missing_frame")}
        row.update({c: np.nan for c in POSE_COLUMNS + DOF_COLUMNS} if pose is None else
                   {**dict(zip(POSE_COLUMNS, pose.ravel().tolist())), **dict(zip(DOF_COLUMNS, [0.0] * 6))})
        rows.append({c: row.get(c, np.nan) for c in COLUMNS})  # no standard errors
    return write_poses(path, rows)


def test_track_csv_against_a_truth_table_without_a_scene_uses_the_origin(tmp_path, capsys):
    rng = np.random.default_rng(5)
    truths = _random_truths(rng, 4)
    perturbations = [(rng.normal(0, 1, 3), rng.normal(0, 1, 3)) for _ in truths]
    found = {("radius", k): _perturbed(T, r, s, np.zeros(3)) for k, (T, (r, s)) in enumerate(zip(truths, perturbations))}
    found["radius", 4] = None  # a missing frame
    results = _track_csv(tmp_path / "track.csv", found, {("radius", 2): "poor"})
    truth = _track_csv(tmp_path / "truth.csv", {("radius", k): T for k, T in enumerate(truths + truths[:1])})
    result = evaluate(results, truth)
    assert "origin" in result.landmark
    assert [r["frame"] for r in result.rows] == [0, 1, 2, 3] and result.missing == [("track", "radius", 4)]
    assert [r["flag"] for r in result.rows] == ["ok", "ok", "poor", "ok"]
    for row, (rotvec, shift) in zip(result.rows, perturbations):
        assert row["geodesic_deg"] == pytest.approx(np.linalg.norm(rotvec), abs=1e-9)
        assert row["translation_mm"] == pytest.approx(np.linalg.norm(shift), abs=1e-9)
    # the CLI: CSV, figure and a summary of median, 95th percentile and max
    out = tmp_path / "errors.csv"
    assert main(["evaluate", str(results), str(truth), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    geodesic = np.array([np.linalg.norm(r) for r, _ in perturbations])
    line = next(s for s in printed.splitlines() if s.startswith("geodesic_deg")).split()
    np.testing.assert_allclose([float(v) for v in line[1:]],
                               [np.median(geodesic), np.percentile(geodesic, 95), geodesic.max()], atol=1e-4)
    assert "origin" in printed and "1 with a truth but no pose" in printed
    written = np.genfromtxt(out, delimiter=",", names=True, dtype=None, encoding=None)
    np.testing.assert_allclose(written["geodesic_deg"], geodesic, atol=1e-12)
    assert (tmp_path / "errors.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.fixture
def scene_case(tmp_path):
    """A scene file with its truth, and a register result 1 deg / 1 mm off it (about the bone's centroid)."""
    truth = _rigid(Rotation.from_euler("xyz", [10, -20, 5], degrees=True).as_matrix(), [2.0, -3.0, 4.0])
    doc = scene_dict(MESH, biplane(1000, 700, 2.0, (64, 64)), np.eye(4))
    doc["truth"] = {"world_from_mesh": truth.tolist()}
    scene = write_json(tmp_path / "case" / "scene.json", doc)
    centroid = trimesh.load(MESH).center_mass  # the volume centroid of the watertight phantom
    rotvec, shift = np.array([0.6, -0.8, 0.0]), np.array([0.0, 0.6, -0.8])
    found = _perturbed(truth, rotvec, shift, centroid)
    result = write_json(tmp_path / "case" / "result.json", {"scene": str(scene), "world_from_mesh": found.tolist(),
                                                            "objective": 0.1})
    return scene, result, truth, found, centroid


def test_register_result_against_its_own_scene_measures_at_the_centroid(scene_case):
    scene, result, truth, found, centroid = scene_case
    ev = evaluate(result)
    (row,) = ev.rows
    assert "centroid" in ev.landmark and str(scene) in ev.landmark
    assert row["geodesic_deg"] == pytest.approx(1.0, abs=1e-9)
    assert row["translation_mm"] == pytest.approx(1.0, abs=1e-5)  # at the centroid (to the mesh's volume centroid)
    # a landmark away from the centroid also sees the rotation error: 1 deg at 150 mm
    landmark = centroid + [0.0, 0.0, 150.0]
    (row,) = evaluate(result, landmark_mm=landmark).rows
    expected = np.linalg.norm((found - truth)[:3] @ np.r_[landmark, 1.0])
    assert row["landmark_mm"] == pytest.approx(expected, abs=1e-9)
    assert row["landmark_mm"] > 2.0


def _sequence(folder, truths, centroid_shift_mm):
    """A sequence file of the phantom with frames 3, 4, ... and its truth; the track CSV 0.5 deg / 0.5 mm off it."""
    for k in range(len(truths)):
        (folder / "A").mkdir(parents=True, exist_ok=True)
        (folder / "A" / f"m_{k + 3}.png").write_bytes(b"")  # never read: loading lists the names
    view = {"name": "A", "fluoroscope": biplane(1000, 700, 2.0, (64, 64))["A"].to_dict(), "frames": "A/m_*.png"}
    path = write_json(folder / "sequence.json", {
        "bones": [{"name": "humerus", "mesh": str(MESH), "initial_pose": {"world_from_mesh": truths[0].tolist()}}],
        "views": [view], "truth": {"humerus": {"frames": [k + 3 for k in range(len(truths))],
                                               "world_from_mesh": [t.tolist() for t in truths]}}})
    centroid = trimesh.load(MESH).center_mass
    found = {("humerus", k + 3): _perturbed(t, [0.5, 0, 0], centroid_shift_mm, centroid) for k, t in enumerate(truths)}
    return path, _track_csv(folder / "walk.csv", found)


def test_batch_entries_are_scored_against_their_own_files(scene_case, tmp_path, caplog):
    scene, result, truth, found, centroid = scene_case
    sequence, poses = _sequence(tmp_path / "walk", _random_truths(np.random.default_rng(2), 3), [0.0, 0.0, 0.5])
    batch = write_json(tmp_path / "out" / "batch.json", {
        "manifest": str(tmp_path / "manifest.json"), "scheduler": "local", "seconds": 1.0,
        "entries": [{"path": str(scene), "kind": "scene", "out": str(result), "status": "done"},
                    {"path": str(scene), "kind": "scene", "out": str(tmp_path / "x.json"), "status": "error"},
                    {"path": str(sequence), "kind": "sequence", "out": str(poses), "status": "done"}]})
    ev = evaluate(tmp_path / "out")  # the folder, or its batch.json
    assert [(r["source"], r["frame"]) for r in ev.rows] == [("result", ""), ("walk", 3), ("walk", 4), ("walk", 5)]
    assert ev.rows[0]["geodesic_deg"] == pytest.approx(1.0, abs=1e-9)
    for row in ev.rows[1:]:  # at the centroid, which the sequence file gives
        assert row["geodesic_deg"] == pytest.approx(0.5, abs=1e-9)
        assert row["translation_mm"] == pytest.approx(0.5, abs=1e-5)
    assert str(scene) in ev.landmark and str(sequence) in ev.landmark
    assert evaluate(batch).rows == ev.rows
    assert "has status 'error': not scored" in caplog.text


def test_truth_of_a_sequence_file_by_frame(tmp_path):
    poses = _random_truths(np.random.default_rng(1), 3)
    listed = write_json(tmp_path / "a.json", {"bones": [], "truth": {"ulna": [p.tolist() for p in poses]}})
    framed = write_json(tmp_path / "b.json", {"bones": [], "truth": {"ulna": {"frames": [3, 5, 9],
                                                                              "world_from_mesh": poses}}})
    assert sorted(read_truth(listed)) == [("ulna", 0), ("ulna", 1), ("ulna", 2)]
    got = read_truth(framed)
    assert sorted(got) == [("ulna", 3), ("ulna", 5), ("ulna", 9)]
    np.testing.assert_array_equal(got["ulna", 5], poses[1])
    with pytest.raises(InputError, match="no 'truth'"):
        read_truth(write_json(tmp_path / "c.json", {"bones": []}))
    assert read_truth(tmp_path / "c.json", required=False) is None
    with pytest.raises(InputError, match="truth"):
        read_truth(write_json(tmp_path / "d.json", {"truth": {"ulna": [[1, 2, 3]]}}), required=False)


def test_summary_is_of_magnitudes():
    rows = [dict(zip(ERROR_COLUMNS, np.full(len(ERROR_COLUMNS), v))) for v in (-3.0, 1.0, 2.0)]
    stats = summarise(rows)["rotation_x_deg"]
    assert stats == {"median": 2.0, "p95": pytest.approx(np.percentile([3, 1, 2], 95)), "max": 3.0}


def test_cli_refuses_results_it_cannot_read(tmp_path, capsys):
    bad = write_json(tmp_path / "r.json", {"something": 1})
    assert main(["evaluate", str(bad), str(bad), "--out", str(tmp_path / "e.csv")]) == 2
    assert "neither a register result" in capsys.readouterr().err
    assert not (tmp_path / "e.csv").exists()
