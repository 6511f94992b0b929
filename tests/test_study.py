"""`drrreg study thesis`: a tiny study end to end, resuming, and clear errors for bad input."""

import csv
import shutil

import numpy as np
import pytest

from drrreg import study
from drrreg.io.files import lock_folder
from drrreg.cli import main
from drrreg.errors import OutputError
from drrreg.pose import angles_from_rotation, rotation_from_angles

TINY = study.StudySettings(image_size_px=128, model_faces=1500, target_supersample=4,
                           global_max_evals={5.0: 150, 20.0: 300}, local_max_evals=60)
CASES = {"poses": ["SP2"], "ranges": [5], "objectives": ["distance"], "planes": ["dual"],
         "projections": ["orthographic"]}
CLI_CASE = ["study", "thesis", "--poses", "SP2", "--ranges", "5", "--objectives", "distance", "--planes", "dual",
            "--projection", "orthographic", "--runs", "2", "--quiet"]


def _rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def tiny(tmp_path_factory, renderer):
    out = tmp_path_factory.mktemp("study") / "tiny"
    result = study.run_study(out, study.thesis_cases(**CASES), runs=2, settings=TINY, jobs=1, renderer=renderer,
                             progress=False)
    return out, result


@pytest.fixture
def copy_of_tiny(tiny, tmp_path):
    return shutil.copytree(tiny[0], tmp_path / "copy")


@pytest.mark.slow
def test_tiny_study_writes_runs_errors_report_and_figures(tiny):
    out, result = tiny
    assert result.computed == 2 and result.skipped == 0
    runs = _rows(out / "runs.csv")
    assert [r["seed"] for r in runs] == ["0", "1"]
    for r in runs:
        start = np.array(r["start_x"].split(), dtype=float)
        assert np.all(np.abs(start) <= 5) and np.abs(start).max() > 1  # inside the box, not at the truth
        assert r["search_objective"] == "distance" and r["refine_objective"] == "contour_distance"
        assert float(r["geodesic_deg"]) < 0.3
        assert max(abs(float(r[f"e_{d}_mm"])) for d in "xyz") < 0.1
    with open(study.THESIS_ERRORS, newline="") as f:
        thesis_columns = next(csv.reader(f))
    errors = _rows(out / "errors.csv")
    assert list(errors[0])[:len(thesis_columns)] == thesis_columns
    assert {"projection", "evaluations", "seconds", "geodesic_deg", "sd_geodesic"} <= set(errors[0])
    (row,) = errors  # two runs: no best3 selection
    assert (row["table"], row["objective"], row["range_deg_mm"], row["planes"], row["runs"], row["pose"]) == (
        "4.1", "distances", "5", "dual", "all2", "SP2")
    assert float(row["d_alpha_deg"]) < 0.2 and float(row["d_x_mm"]) < 0.05
    report = (out / "report.md").read_text()
    assert "## Table 4.1" in report and "thesis" in report and "ratio orthographic / thesis" in report
    assert "0.01 ± 0.01" in report  # the thesis's SP2 distances row beside drrreg's
    for name in ("errors.png", "convergence.png", "overlays/SP2_orthographic_XZ.png",
                 "overlays/SP2_orthographic_YZ.png"):
        assert (out / "figures" / name).stat().st_size > 1000


@pytest.mark.slow
def test_runs_record_every_attempt(tiny):
    for run in study.read_runs(tiny[0] / "runs.csv"):
        attempts = study.parse_attempts(run["attempts"])
        assert len(attempts) == run["restarts"] + 1
        value, x = min(attempts, key=lambda a: a[0])
        assert value == pytest.approx(run["objective_value"], rel=1e-5)
        # search coordinates about the truth: the rotation vector's length is the geodesic error
        assert np.linalg.norm(x[:3]) == pytest.approx(run["geodesic_deg"], abs=1e-3)


@pytest.mark.slow
def test_attempts_in_other_minima_are_tabled_and_profiled(tiny, renderer, tmp_path):
    runs = study.read_runs(tiny[0] / "runs.csv")
    assert study.minima_lines(runs) == []
    assert study.ambiguity_figure(tmp_path / "none.png", runs, TINY, study.DEFAULT_MESH, renderer) is None
    # a restart that left a minimum 8 deg away, with 100 times the objective
    value = study.parse_attempts(runs[0]["attempts"])[0][0]
    runs[0] = {**runs[0], "restarts": 1, "attempts": f"{100 * value:.6g}:8,0,0,0,0,0 {runs[0]['attempts']}"}
    _header, _rule, row = study.minima_lines(runs)
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[:8] == ["distances (distance)", "dual", "orthographic", "±5", "2", "3", "1", f"{100 * value:.3g}"]
    assert cells[-1] == "0"  # no run ended there
    path = study.ambiguity_figure(tmp_path / "ambiguity.png", runs, TINY, study.DEFAULT_MESH, renderer)
    assert path.stat().st_size > 1000


def test_orthographic_depth_is_compared_with_a_uniform_draw_and_the_bounds():
    runs = [{"planes": "single", "projection": "orthographic", "range_deg_mm": 5.0, "objective": "distance",
             "e_y_mm": y} for y in (5.0, -5.0, 1.0, -2.0)]
    (line,) = study.uniform_check(runs)
    assert "mean |Δy| over 4 runs = 3.25 mm" in line and "R/2 = 2.50" in line
    assert "50% of the runs end on a bound" in line and "gives 3.75 mm" in line  # 0.5 * 5 + 0.5 * 2.5


@pytest.mark.slow
def test_rerun_computes_nothing(copy_of_tiny, renderer, monkeypatch):
    before = (copy_of_tiny / "runs.csv").read_bytes()

    def fail(*args):
        raise AssertionError("a finished run was computed again")

    monkeypatch.setattr(study.StudyWorker, "run", fail)
    result = study.run_study(copy_of_tiny, study.thesis_cases(**CASES), runs=2, settings=TINY, jobs=1,
                             renderer=renderer, progress=False)
    assert (result.computed, result.skipped) == (0, 2)
    assert (copy_of_tiny / "runs.csv").read_bytes() == before
    assert (copy_of_tiny / "errors.csv").exists()


@pytest.mark.slow
def test_interrupted_study_computes_only_the_missing_runs(copy_of_tiny, renderer, monkeypatch):
    path = copy_of_tiny / "runs.csv"
    header, first, _ = path.read_text().splitlines(keepends=True)
    path.write_text(header + first)  # as if stopped after the first run
    seeds = []
    real = study.StudyWorker.run

    def counted(self, case, seed):
        seeds.append(seed)
        return real(self, case, seed)

    monkeypatch.setattr(study.StudyWorker, "run", counted)
    result = study.run_study(copy_of_tiny, study.thesis_cases(**CASES), runs=2, settings=TINY, jobs=1,
                             renderer=renderer, progress=False)
    assert seeds == [1] and (result.computed, result.skipped) == (1, 1)
    lines = path.read_text().splitlines(keepends=True)
    assert lines[:2] == [header, first] and len(lines) == 3
    assert lines[2].split(",")[6] == "1"  # the seed column


@pytest.mark.slow
def test_cli_runs_a_tiny_study_in_two_workers(tmp_path, gl_platform, capsys):
    out = tmp_path / "cli"
    assert main(CLI_CASE + ["--size", "96", "--jobs", "2", "--out", str(out), "--platform", gl_platform]) == 0
    text = capsys.readouterr().out
    assert "distances" in text and "drrreg" in text and "thesis" in text and "2 runs computed" in text
    assert len(_rows(out / "runs.csv")) == 2
    assert (out / "report.md").exists() and (out / "errors.csv").exists()


@pytest.mark.parametrize("option, value, message", [
    ("--poses", "SP9", "unknown pose(s) 'SP9': use 'SP1'"),
    ("--objectives", "edges", "unknown objective(s) 'edges': use 'distance'"),
    ("--ranges", "7", "unknown range(s) 7: use 5, 20"),
    ("--planes", "triple", "unknown planes 'triple'"),
    ("--projection", "fisheye", "unknown projection(s) 'fisheye'"),
])
def test_unknown_filters_exit_2_with_a_clear_message(tmp_path, gl_platform, capsys, option, value, message):
    assert main(["study", "thesis", option, value, "--out", str(tmp_path / "x"), "--platform", gl_platform]) == 2
    err = capsys.readouterr().err
    assert err.startswith("drrreg: error: ") and message in err
    assert not (tmp_path / "x").exists()


@pytest.mark.slow
def test_corrupt_runs_line_is_reported_not_a_traceback(copy_of_tiny, gl_platform, capsys):
    with open(copy_of_tiny / "runs.csv", "a") as f:
        f.write("6c8af0f6,orthographic,dual,distance,5.0,SP2,2,distance,contour_dist")  # a cut-off write
    assert main(CLI_CASE + ["--out", str(copy_of_tiny), "--platform", gl_platform]) == 2
    err = capsys.readouterr().err
    assert "runs.csv, line 4:" in err and "fields instead of" in err and "delete that line" in err
    assert "Traceback" not in err


@pytest.mark.slow
def test_bad_number_in_runs_csv_names_the_line(copy_of_tiny, renderer):
    path = copy_of_tiny / "runs.csv"
    lines = path.read_text().splitlines(keepends=True)
    fields = lines[2].split(",")
    fields[22] = "abc"  # geodesic_deg
    path.write_text("".join(lines[:2]) + ",".join(fields))
    with pytest.raises(ValueError, match=r"runs.csv, line 3: bad number"):
        study.read_runs(path)


@pytest.mark.slow
def test_a_second_study_in_a_folder_in_use_is_refused(copy_of_tiny, renderer):
    before = (copy_of_tiny / "runs.csv").read_bytes()
    with lock_folder(copy_of_tiny), pytest.raises(OutputError, match="another drrreg run"):
        study.run_study(copy_of_tiny, study.thesis_cases(**CASES), runs=3, settings=TINY, jobs=1,
                        renderer=renderer, progress=False)
    assert (copy_of_tiny / "runs.csv").read_bytes() == before


@pytest.mark.slow
def test_runs_of_other_settings_are_refused(copy_of_tiny, renderer):
    other = study.StudySettings(image_size_px=96, model_faces=1500)
    with pytest.raises(ValueError, match="other settings or another mesh"):
        study.run_study(copy_of_tiny, study.thesis_cases(**CASES), runs=2, settings=other, jobs=1,
                        renderer=renderer, progress=False)


def test_single_plane_runs_distances_only_unless_asked():
    cases = study.thesis_cases(poses=["RGP1"], ranges=[20], projections=["perspective"])
    assert sorted(c.objective for c in cases if c.planes == "single") == ["distance"]
    assert sorted(c.objective for c in cases if c.planes == "dual") == sorted(study.OBJECTIVES)
    asked = study.thesis_cases(poses=["RGP1"], ranges=[20], planes=["single"], objectives=["area"])
    assert {(c.planes, c.objective) for c in asked} == {("single", "area")}
    assert len(study.thesis_cases()) == 5 * 2 * (4 + 1) * 2  # poses, ranges, objectives per planes, projections


def test_euler_error_compares_the_equivalent_triplet_nearest_the_truth():
    true = study.read_thesis_poses()["RGP1"][0]  # gamma -110.58: outside scipy's [-90, 90]
    found = angles_from_rotation(rotation_from_angles(true + [0.1, -0.2, 0.05]))
    assert abs(found[2]) <= 90  # scipy returns the other triplet
    np.testing.assert_allclose(study.euler_error_deg(found, true), [0.1, -0.2, 0.05], atol=1e-9)
    np.testing.assert_allclose(study.euler_error_deg([179.5, 0, 0], [-179.5, 0, 0]), [-1, 0, 0], atol=1e-9)


def test_register_refuses_a_start_outside_the_box(renderer, humerus):
    from drrreg.registration import RegistrationSettings, register

    with pytest.raises(ValueError, match="start_x must be 6 finite values inside the search box"):
        register(humerus, {}, {}, np.eye(4), settings=RegistrationSettings(5, 5), renderer=renderer,
                 start_x=[6, 0, 0, 0, 0, 0])
