"""Batches of scenes and sequences: the local process pool and a Dask cluster give the same results."""

import json

import numpy as np
import pytest

from drrreg.batch import read_manifest, run_batch
from drrreg.cli import main
from drrreg.fluoroscope import biplane
from drrreg.mesh import mesh_centroid
from drrreg.pose import world_from_mesh
from drrreg.synthetic import write_case, write_synthetic_sequence
from drrreg.track import COLUMNS

from conftest import decimated_file

SMALL = {"search": {"rotation_deg": 5, "translation_mm": 5},
         "optimizer": {"max_evals": 60, "local_max_evals": 30, "restarts": 0}}


@pytest.fixture(scope="module")
def manifest(tmp_path_factory, renderer, humerus):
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


def test_dask_cluster_gives_the_same_results_as_the_local_pool(manifest, tmp_path, gl_platform, monkeypatch):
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
