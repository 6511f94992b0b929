"""Volumes as bones in scene files, end to end through the command line.

The target radiographs are rendered by the CPU reference (`volume_line_integrals`),
never by the GL code under test, then turned into 8-bit raw intensities.
"""

import json

import cv2
import nrrd
import numpy as np
import pytest

from drrreg.cli import main
from drrreg.fluoroscope import biplane
from drrreg.io.scene import load_scene
from drrreg.pose import geodesic_angle_deg, world_from_mesh
from drrreg.render.reference import volume_line_integrals
from drrreg.volume import Volume, hu_to_attenuation

SPACING_MM = (1.0, 1.2, 1.5)
SIZE_PX = 96


def _bone_hu(shape, centre, radii) -> np.ndarray:
    """CT numbers of an ellipsoidal bone: a 2-voxel cortex (1500 HU) around marrow (300 HU) in air."""
    k, j, i = np.indices(shape, dtype=float)
    r = np.sqrt(((i - centre[0]) / radii[0]) ** 2 + ((j - centre[1]) / radii[1]) ** 2
                + ((k - centre[2]) / radii[2]) ** 2)
    return np.where(r <= 1.0, np.where(r > 0.8, 1500.0, 300.0), -1000.0)


@pytest.fixture(scope="module")
def case(tmp_path_factory):
    folder = tmp_path_factory.mktemp("volume_scene")
    hu = {"a": _bone_hu((40, 24, 28), (13, 11, 20), (9, 7, 17)), "b": _bone_hu((30, 20, 20), (10, 10, 15), (6, 6, 12))}
    volumes = {}
    for name, values in hu.items():
        # NRRD stores columns fastest: the [k, j, i] array is written transposed to (i, j, k)
        nrrd.write(str(folder / f"{name}.nrrd"), values.transpose(2, 1, 0).astype(np.int16),
                   {"space": "left-posterior-superior", "space directions": np.diag(SPACING_MM),
                    "space origin": np.zeros(3)})
        volumes[name] = Volume(hu_to_attenuation(values).astype(np.float32), np.diag([*SPACING_MM, 1.0]))
    views = biplane(source_to_image_mm=1000.0, source_to_isocentre_mm=700.0, pixel_spacing_mm=1.0,
                    image_size_px=(SIZE_PX, SIZE_PX), inter_beam_angle_deg=90.0)
    pivot = volumes["a"].centroid_mm
    truth = world_from_mesh([8.0, -5.0, 12.0], [1.0, -2.0, 3.0], "rotvec", pivot) @ world_from_mesh(
        [0, 0, 0], -pivot, "rotvec")
    other = truth @ world_from_mesh([0, 0, 0], [14.0, 0.0, 5.0], "rotvec")  # beside the target, overlapping it
    for name, view in views.items():
        line = volume_line_integrals([volumes["a"], volumes["b"]], view, [truth, other], step_voxels=0.1)
        raw = np.clip(np.round(230.0 * np.exp(-line)), 0, 255).astype(np.uint8)  # bone dark, 8 bits
        cv2.imwrite(str(folder / f"{name}.png"), raw)
    start = world_from_mesh([2.0, -2.5, 1.5], [1.5, 1.0, -1.5], "rotvec", pivot) @ truth

    def pose(T):
        return {"world_from_mesh": np.asarray(T).tolist()}

    scene = {
        "bones": [{"name": "a", "volume": "a.nrrd", "initial_pose": pose(start)},
                  {"name": "b", "volume": "b.nrrd", "initial_pose": pose(other), "register": False}],
        "views": [{"name": name, "image": f"{name}.png", "preparation": {"log": True}, "roi": {"margin_mm": 8},
                   "fluoroscope": view.to_dict()} for name, view in views.items()],
        "search": {"rotation_deg": 6, "translation_mm": 5},
        "objective": {"gradient_correlation": 1.0},
        "optimizer": {"seed": 1, "max_evals": 300, "coarse_size_px": 48},
    }
    (folder / "scene.json").write_text(json.dumps(scene))
    return folder, volumes, views, truth, other, start, pivot


def test_scene_loads_volume_bones_with_their_frame(case):
    folder, volumes, *_ = case
    scene = load_scene(folder / "scene.json")
    assert [b.name for b in scene.bones] == ["a", "b"] and [b.register for b in scene.bones] == [True, False]
    loaded = scene.bones[0].model.volume
    np.testing.assert_allclose(loaded.mesh_from_voxel, volumes["a"].mesh_from_voxel)
    np.testing.assert_allclose(loaded.attenuation_per_mm, volumes["a"].attenuation_per_mm, rtol=1e-6)
    assert scene.bones[0].model.drr == "volume"


def test_render_volume_drr_matches_the_cpu_reference(case, tmp_path):
    folder, volumes, views, truth, other, start, _ = case
    assert main(["render", str(folder / "scene.json"), "--kind", "volume_drr", "--out", str(tmp_path)]) == 0
    for name, view in views.items():
        gl = np.load(tmp_path / f"{name}_volume_drr.npy")
        ref = volume_line_integrals([volumes["a"], volumes["b"]], view, [start, other], step_voxels=0.5)
        big = ref > 0.05 * ref.max()
        assert np.max(np.abs(gl[big] - ref[big]) / ref[big]) < 0.005
    assert json.loads((tmp_path / "renders.json").read_text())[f"{name}_volume_drr"]["kind"] == "volume_drr"


@pytest.mark.slow
def test_register_a_volume_bone_with_the_other_in_the_drr(case, tmp_path):
    folder, _, _, truth, _, start, pivot = case
    out = tmp_path / "result.json"
    assert main(["register", str(folder / "scene.json"), "--out", str(out), "--quiet"]) == 0
    result = json.loads(out.read_text())
    found = np.asarray(result["world_from_mesh"])
    assert geodesic_angle_deg(start, truth) > 3.0
    assert geodesic_angle_deg(found, truth) < 0.5
    assert np.linalg.norm((found - truth)[:3, :3] @ pivot + (found - truth)[:3, 3]) < 0.5
    errors = result["standard_errors"]
    assert len(errors["rotation_bone_deg"]) == 3 and set(errors["views"]) == {"A", "B"}


@pytest.mark.slow
def test_a_following_roi_moves_with_the_bone_and_registers(case, tmp_path):
    from drrreg.registration import Problem
    from drrreg.scene_registration import register_bones, targets_from_scene
    from drrreg.render import Renderer

    folder, _, _, truth, _, start, pivot = case
    doc = json.loads((folder / "scene.json").read_text())
    for view in doc["views"]:
        view["roi"] = {"margin_mm": 8, "follow": True}
    (folder / "follow.json").write_text(json.dumps(doc))
    scene = load_scene(folder / "follow.json")
    with Renderer() as renderer:
        bone = scene.bones[0]
        targets = targets_from_scene(scene, "dark", renderer, bone)
        problem = Problem(renderer, bone.model, scene.fluoroscopes, targets, {"gradient_correlation": 1.0},
                          bone.initial_world_from_mesh, bone.pivot_mm, follow_roi=list(scene.views))
        moved = world_from_mesh([0, 0, 0], [1.0, 0.0, 2.0], "rotvec") @ bone.initial_world_from_mesh
        for name, f in scene.fluoroscopes.items():
            shift = np.round(problem._pivot_projection(moved, f) - problem._pivot_projection(start, f)).astype(int)
            assert np.any(shift)
            rows, cols = np.nonzero(problem.targets_at(moved)[name].roi)
            rows0, cols0 = np.nonzero(targets[name].roi)
            assert (cols.mean() - cols0.mean(), rows.mean() - rows0.mean()) == pytest.approx(tuple(shift), abs=0.6)
        (result,) = register_bones(scene, renderer).values()
    assert geodesic_angle_deg(result.world_from_mesh, truth) < 0.5


@pytest.mark.slow
def test_uncertainty_comes_with_a_line_search_that_never_raises_the_objective(case):
    from drrreg.registration import RegistrationSettings, register
    from drrreg.scene_registration import targets_from_scene
    from drrreg.render import Renderer

    folder, _, _, truth, other, start, pivot = case
    scene = load_scene(folder / "scene.json")
    bone, fixed = scene.bones
    settings = RegistrationSettings(objective={"gradient_correlation": 1.0}, rotation_range_deg=6.0,
                                    translation_range_mm=5.0, global_algorithm=None, local_max_evals=60,
                                    coarse_size_px=48)
    with Renderer() as renderer:
        targets = targets_from_scene(scene, "dark", renderer, bone)
        result = register(bone.model, scene.fluoroscopes, targets, start, pivot, settings, renderer,
                          fixed=[(fixed.model, other)])
    *search, last = result.stages
    assert last["algorithm"] == "uncertainty" and last["evaluations"] >= 73  # the Hessian, then the line search
    assert result.evaluations == sum(s["evaluations"] for s in result.stages)
    assert result.objective <= search[-1]["value"] + 1e-12
    assert all(0 < e < 1.0 for e in result.standard_errors["rotation_bone_deg"])
    assert geodesic_angle_deg(result.world_from_mesh, truth) < geodesic_angle_deg(start, truth)
