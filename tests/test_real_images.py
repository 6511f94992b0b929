"""The realistic-radiograph benchmark's core on a tiny case, and the cortical-shell DRR it registers."""

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh

from drrreg.fluoroscope import orthographic_views
from drrreg.model import BoneModel, CorticalShell
from drrreg.pose import geodesic_angle_deg, world_from_mesh
from drrreg.render import DRRRenderer
from drrreg.render.reference import raycast

BENCHMARK = Path(__file__).resolve().parent.parent / "benchmarks" / "real_images.py"


def _benchmark():
    spec = importlib.util.spec_from_file_location("real_images", BENCHMARK)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its dataclasses look their module up
    spec.loader.exec_module(module)
    return module


def test_shell_drr_is_the_weighted_path_lengths_of_both_surfaces(renderer):
    # The inner surface's weight (marrow - cortex) is negative: drawn apart and subtracted.
    fluoro = orthographic_views(["XZ"], 0.5, (96, 96))["XZ"]
    bone = BoneModel(mesh=trimesh.creation.icosphere(3, radius=15.0), shell=CorticalShell(3.0, cortex=1.0, marrow=0.3))
    pose = world_from_mesh([0, 0, 0], [2.0, 0.0, -1.0])
    drr = DRRRenderer(renderer).render([fluoro], [bone], [pose])[0]
    outer = raycast(bone.mesh, fluoro, ["path_length"], pose)["path_length"]
    inner = raycast(bone.inner_mesh, fluoro, ["path_length"], pose)["path_length"]
    assert inner.max() > 20.0  # the marrow term matters
    np.testing.assert_allclose(drr, outer - 0.7 * inner, atol=2e-3 * outer.max())


@pytest.mark.slow
def test_volume_model_converges_on_a_tiny_realistic_case(tmp_path, renderer):
    bench = _benchmark()
    args = bench.parser().parse_args(["--ct-spacing", "1.5", "--model-spacing", "1.5", "--faces", "5000",
                                      "--size", "96", "--local-evals", "60", "--restarts", "2",
                                      "--restart-threshold", '{"gradient_correlation": "agree"}',
                                      "--cache", str(tmp_path)])
    args.flatten = args.flatten or None
    case = bench.make_case(args)
    assert all(image.dtype == np.uint8 and image.shape == (96, 96) for image in case.images.values())
    rows = [bench.run_one(case, "volume", "gradient_correlation", seed, args, renderer, {}) for seed in range(2)]
    for row in rows:
        assert row["start_deg"] > 10 and row["start_mm"] > 9
        assert abs(row["rx_deg"]) < 1.0 and abs(row["ry_deg"]) < 1.0 and row["translation_mm"] < 1.5, row
        # 96 px over 250 mm: 2.6 mm pixels at the bone, where the rotation about the long axis (world z)
        # is weakly seen: measured 2.8 and 4.5 deg for these seeds (1.2-2.8 for seeds 2-3), and a fit that far
        # off in roll is not called good (another basin scores within 0.3%, or it ends on the box's bound)
        assert abs(row["rz_deg"]) < 5.0, row
        assert row["flag"] != "good" or abs(row["rz_deg"]) < 2.0, row
    assert list(tmp_path.glob("*.npz"))  # the rendered radiographs are cached


# A restart threshold is judged on the fit with the estimated shell (objective ~0.002 here), not on the first
# fit's with the guessed one (0.35): 0.1 restarts nothing, 0 (always) restarts once, with the estimated shell.
@pytest.mark.parametrize("restart_threshold, restarts", [(0.1, 0), (0.0, 1)])
def test_the_shell_thickness_is_estimated_from_the_images(renderer, humerus, restart_threshold, restarts):
    from drrreg.fluoroscope import biplane
    from drrreg.mesh import levels_of_detail
    from drrreg.preparation import Preparation
    from drrreg.registration import RegistrationSettings, projection_roi, register
    from drrreg.targets import RoiSpec, make_target

    mesh = levels_of_detail(humerus, [3000])[0]
    pivot = np.asarray(mesh.center_mass, dtype=float)
    views = biplane(1000.0, 700.0, 1.2, (128, 128), 75.0)
    truth = world_from_mesh([4.0, -6.0, 10.0], [3.0, -2.0, -40.0], "rotvec", pivot)
    true_bone = BoneModel(mesh=mesh, shell=CorticalShell(3.0, cortex=0.05, marrow=0.01))
    # Radiographs of the 3 mm shell by the CPU ray caster: transmission of the weighted path lengths, bone dark.
    images = {}
    for name, f in views.items():
        outer = raycast(true_bone.mesh, f, ["path_length"], truth)["path_length"]
        inner = raycast(true_bone.inner_mesh, f, ["path_length"], truth)["path_length"]
        images[name] = 200.0 * np.exp(-(0.05 * outer - 0.04 * inner))
    guess = BoneModel(mesh=mesh, shell=CorticalShell(1.5, cortex=0.05, marrow=0.01))
    start = world_from_mesh([1.0, -1.0, 1.5], [1.0, 1.0, -1.0], "rotvec", truth[:3, :3] @ pivot + truth[:3, 3]) @ truth
    preparation = Preparation(polarity="dark", log=True, normalise=True)
    targets = {n: make_target(f.image_size_px, image=images[n], preparation=preparation,
                              roi=projection_roi(renderer, guess, f, start, margin_mm=10.0, pivot_mm=pivot))
               for n, f in views.items()}
    settings = RegistrationSettings(objective={"gradient_correlation": 1.0}, rotation_range_deg=4.0,
                                    translation_range_mm=4.0, global_algorithm=None, local_max_evals=150,
                                    restarts=1, restart_threshold=restart_threshold, estimate_shell_thickness=True)
    result = register(guess, views, targets, start, pivot, settings, renderer,
                      follow_roi={n: RoiSpec(margin_mm=10.0) for n in views})
    assert result.restarts == restarts and len(result.attempts) == 1 + restarts, result.attempts
    assert result.attempts[0]["objective"] > 0.1 > result.objective, (result.attempts, result.objective)
    assert all(a["objective"] < 0.01 for a in result.attempts[1:]), result.attempts
    assert result.shell_thickness_mm == pytest.approx(3.0, abs=0.3)
    profile = dict(zip(result.shell_profile["thickness_mm"], result.shell_profile["objective"]))
    assert profile[3.0] < profile[1.5] and profile[3.0] < profile[5.0]
    # the first fit (its pose leaning towards 1.5 mm gave 2.7 mm), then refits with the estimates (and the restart)
    assert {s["stage"] for s in result.stages} >= set(range(1, 4 + restarts))
    assert geodesic_angle_deg(result.world_from_mesh, truth) < 0.5  # 1 px = 0.8 mm at the bone
    assert result.to_dict()["shell_thickness_mm"] == result.shell_thickness_mm


def test_the_shell_thickness_needs_a_shell(renderer, humerus):
    from drrreg.errors import InputError
    from drrreg.fluoroscope import biplane
    from drrreg.registration import RegistrationSettings, register
    from drrreg.targets import make_target

    views = biplane(1000.0, 700.0, 1.2, (64, 64), 75.0)
    targets = {n: make_target(f.image_size_px, image=np.ones((64, 64))) for n, f in views.items()}
    with pytest.raises(InputError, match="estimate_shell_thickness needs a mesh model with a cortical shell"):
        register(humerus, views, targets, world_from_mesh([0, 0, 0], [0, 0, 0]),
                 settings=RegistrationSettings(objective={"gradient_correlation": 1.0},
                                               estimate_shell_thickness=True), renderer=renderer)
