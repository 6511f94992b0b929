"""The realistic-radiograph benchmark's core on a tiny case, and the cortical-shell DRR it registers."""

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh

from drrreg.fluoroscope import orthographic_views
from drrreg.model import BoneModel, CorticalShell
from drrreg.pose import world_from_mesh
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
        # is weakly seen (one search of the two seeds ends 15 deg off about it; two that agree, 0.5 and 2.6 deg)
        assert abs(row["rz_deg"]) < 4.0, row
    assert list(tmp_path.glob("*.npz"))  # the rendered radiographs are cached
