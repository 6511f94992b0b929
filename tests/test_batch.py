"""Batches of scenes and sequences: the local process pool and a Dask cluster give the same results; the runner's
workers end with their parent."""

import json
import operator
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import drrreg
from drrreg.batch import JobError, run_batch, run_jobs
from drrreg.io.files import lock_folder
from drrreg.cli import main
from drrreg.fluoroscope import biplane
from drrreg.io.manifest import read_manifest
from drrreg.mesh import mesh_centroid
from drrreg.pose import world_from_mesh
from drrreg.synthetic import write_case, write_synthetic_sequence
from drrreg.track import COLUMNS

SMALL = {"search": {"rotation_deg": 5, "translation_mm": 5},
         "optimizer": {"max_evals": 60, "local_max_evals": 30, "restarts": 0}}


@pytest.fixture(scope="module")
def manifest(tmp_path_factory, renderer, humerus, decimated_file):
    """Two 128 px scenes and a 3-frame sequence of a 2000-face humerus, with small budgets."""
    folder = tmp_path_factory.mktemp("batch")
    mesh_path = folder / "humerus_2k.stl"
    mesh = decimated_file(humerus, 2000, mesh_path)
    pivot = mesh_centroid(mesh)
    views = biplane(1000, 700, 4.0, (128, 128))
    truth = world_from_mesh([10, -20, 5], [2, -3, 4], "thesis", pivot)
    centre = truth[:3, :3] @ pivot + truth[:3, 3]
    for i, offset in enumerate(([2, -1, 1], [-1, 2, -2])):
        start = world_from_mesh(offset, offset[::-1], "rotvec", centre) @ truth
        write_case(folder / f"case{i}", mesh_path, mesh, views, truth, start, renderer, target="mask",
                   **{**SMALL, "optimizer": {**SMALL["optimizer"], "seed": i}})
    poses = np.stack([world_from_mesh([k, -k, 0.5 * k], [k, 0.5 * k, -k], "rotvec", centre) @ truth for k in range(3)])
    write_synthetic_sequence(folder / "walk", views, {"humerus": (mesh_path, mesh)}, {"humerus": poses}, renderer,
                             optimizer=SMALL["optimizer"], tracking={"max_evals": 60})
    path = folder / "manifest.json"
    path.write_text(json.dumps(["case0/scene.json", "case1/scene.json", "walk/sequence.json"]))
    return path


def outputs(summary):
    """Per entry: a scene's pose and objective, or a sequence's CSV without its seconds column."""
    seconds = COLUMNS.index("seconds")
    out = {}
    for entry in summary["entries"]:
        assert entry["status"] == "done", entry
        name = entry["out"].rsplit("/", 1)[-1]
        text = open(entry["out"]).read()
        if entry["kind"] == "scene":
            result = json.loads(text)
            out[name] = (result["world_from_mesh"], result["objective"], result["evaluations"])
        else:
            out[name] = [line.split(",")[:seconds] + line.split(",")[seconds + 1:] for line in text.splitlines()]
    return out


@pytest.mark.slow
def test_dask_cluster_gives_the_same_results_as_the_local_pool(manifest, tmp_path, gl_platform, monkeypatch, capfd):
    from dask.distributed import LocalCluster

    monkeypatch.setenv("PYOPENGL_PLATFORM", gl_platform)  # inherited by the spawned workers
    local = run_batch(manifest, tmp_path / "local", "local", workers=2, platform=gl_platform)
    with LocalCluster(n_workers=2, processes=True, threads_per_worker=1, dashboard_address=None) as cluster:
        dask = run_batch(manifest, tmp_path / "dask", cluster.scheduler_address, platform=gl_platform)
    expected = outputs(local)
    assert sorted(expected) == ["case0__scene.json", "case1__scene.json", "walk__sequence.csv"]
    assert outputs(dask) == expected
    assert len(expected["walk__sequence.csv"]) == 1 + 3
    assert json.loads((tmp_path / "dask" / "batch.json").read_text())["scheduler"] == cluster.scheduler_address
    # GL resources are released on the thread that owns their context: no clean-up error from any worker
    err = capfd.readouterr().err
    assert "Exception ignored" not in err and "cannot be made current" not in err


@pytest.mark.slow
def test_cli_batch_reports_a_failed_entry_and_resumes(manifest, tmp_path, gl_platform, monkeypatch, capsys):
    monkeypatch.setenv("PYOPENGL_PLATFORM", gl_platform)
    broken = manifest.parent / "broken"
    broken.mkdir(exist_ok=True)
    scene = json.loads((manifest.parent / "case0" / "scene.json").read_text())
    scene["mesh"] = "../humerus_2k.stl"
    scene["views"][0]["mask"] = "../case0/A_mask.png"
    scene["views"][1]["mask"] = "../case0/B_mask.png"
    scene["optimizer"]["local"] = "LN_NOSUCH"
    (broken / "scene.json").write_text(json.dumps(scene))
    listing = manifest.parent / "with_broken.json"
    listing.write_text(json.dumps(["case0/scene.json", "broken/scene.json"]))
    out = tmp_path / "out"
    assert main(["batch", str(listing), "--out", str(out), "--jobs", "1", "--quiet", "--platform", gl_platform]) == 1
    captured = capsys.readouterr()
    assert "unknown local algorithm 'LN_NOSUCH'" in captured.err and "1 of 2 entries done, 1 failed" in captured.out
    summary = json.loads((out / "batch.json").read_text())
    assert [e["status"] for e in summary["entries"]] == ["done", "error"]
    first = (out / "case0__scene.json").read_text()
    assert main(["batch", str(listing), "--out", str(out), "--jobs", "1", "--quiet", "--platform", gl_platform]) == 1
    assert [e["status"] for e in json.loads((out / "batch.json").read_text())["entries"]] == ["kept", "error"]
    assert (out / "case0__scene.json").read_text() == first


@pytest.mark.parametrize("content, fragment", [
    ("{}", "a manifest is a non-empty JSON list"),
    ("[1, 2]", "a manifest is a non-empty JSON list"),
    ('["nowhere.json"]', "entry 0 ('nowhere.json'): file not found"),
    ('["case0/scene.json", "case1/../case0/scene.json"]', "the same file as entry 0"),
    ("[", "not valid JSON"),
])
def test_bad_manifests_say_what_to_fix(manifest, tmp_path, content, fragment):
    path = manifest.parent / "bad_manifest.json"
    path.write_text(content)
    with pytest.raises(ValueError, match="bad_manifest.json") as info:
        read_manifest(path, tmp_path)
    assert fragment in str(info.value)


SLEEPER = """
import os
import time
from pathlib import Path


def setup():
    return "state"


def task(state, path):
    Path(path).write_text(f"{os.getpid()} {state}")
    time.sleep(120)
"""

PARENT = """
import sys

import sleeper
from drrreg.batch import run_jobs

if __name__ == "__main__":
    for _ in run_jobs(sleeper.task, sys.argv[1:], sleeper.setup, workers=2):
        pass
"""


def _running(pid: int) -> bool:
    """Whether a process exists and has not ended (a zombie, not yet reaped, has ended)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except (FileNotFoundError, ProcessLookupError):
        return False


@pytest.mark.slow
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads process states from /proc (Linux)")
def test_local_workers_die_when_their_parent_is_killed(tmp_path):
    (tmp_path / "sleeper.py").write_text(SLEEPER)
    (tmp_path / "parent.py").write_text(PARENT)
    pid_files = [tmp_path / f"worker{i}.txt" for i in range(2)]
    root = str(Path(drrreg.__file__).resolve().parents[1])
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tmp_path), root])}
    parent = subprocess.Popen([sys.executable, str(tmp_path / "parent.py"), *map(str, pid_files)], env=env)
    workers = []
    try:
        deadline = time.monotonic() + 120
        while not all(p.exists() and p.read_text().endswith("state") for p in pid_files):
            assert parent.poll() is None, "the parent ended before its workers started"
            assert time.monotonic() < deadline, "the workers did not start"
            time.sleep(0.2)
        workers = [int(p.read_text().split()[0]) for p in pid_files]
        assert len(set(workers)) == 2 and all(map(_running, workers))  # each sleeping in its own process
        parent.send_signal(signal.SIGKILL)
        parent.wait()
        deadline = time.monotonic() + 10
        while any(map(_running, workers)) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not [pid for pid in workers if _running(pid)], "workers outlived their killed parent"
    finally:
        parent.kill()
        for pid in workers:
            if _running(pid):
                os.kill(pid, signal.SIGKILL)


def test_inline_jobs_share_one_state_and_a_failure_does_not_stop_the_others():
    outcomes = list(run_jobs(operator.truediv, [3, 0, 4], float, (12,), "inline"))  # state: float(12)
    assert [job for job, _ in outcomes] == [3, 0, 4]
    failed = outcomes[1][1]  # as a local worker's failure travels back: its type's name, message and traceback
    assert isinstance(failed, JobError) and str(failed) == "ZeroDivisionError: float division by zero"
    assert failed.traceback_text.startswith("Traceback") and failed.traceback_text.endswith("division by zero\n")
    assert outcomes[0][1] == 4.0 and outcomes[2][1] == 3.0


def test_a_second_batch_into_a_folder_in_use_is_refused_before_any_work(manifest, tmp_path, capsys):
    out = tmp_path / "out"
    with lock_folder(out):
        assert main(["batch", str(manifest), "--out", str(out), "--quiet"]) == 2
        assert "another drrreg run is writing into this folder" in capsys.readouterr().err
        assert list(out.iterdir()) == []
    with lock_folder(out):  # released with the run that held it
        pass


def test_files_whose_output_names_would_collide_get_distinct_outputs(manifest, tmp_path):
    scene = (manifest.parent / "case0" / "scene.json").read_text()
    for rel in ("a__b/scene.json", "a/b__scene.json"):
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_text(scene)
    listing = tmp_path / "manifest.json"
    listing.write_text(json.dumps(["a__b/scene.json", "a/b__scene.json", "case/scene.json"]))
    (tmp_path / "case").mkdir()
    (tmp_path / "case" / "scene.json").write_text(scene)
    names = [Path(job.out).name for job in read_manifest(listing, tmp_path / "out")]
    assert len(set(names)) == 3 and names[0].startswith("a__b__scene-") and names[1].startswith("a__b__scene-")
    assert names[2] == "case__scene.json"  # a name no other file has is unchanged
    listing.write_text(json.dumps(["a/b__scene.json", "a__b/scene.json"]))  # the order does not change the names
    assert sorted(Path(job.out).name for job in read_manifest(listing, tmp_path / "out")) == sorted(names[:2])
