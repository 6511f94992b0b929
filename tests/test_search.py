"""The multi-hypothesis search: a coarse level's false minimum, and the basins and flags it reports."""

import re

import numpy as np
import pytest
import trimesh
from scipy import ndimage

from drrreg.fluoroscope import biplane
from drrreg.mesh import levels_of_detail
from drrreg.model import BoneModel
from drrreg.pose import geodesic_angle_deg, transform_points, world_from_mesh
from drrreg.preparation import Preparation
from drrreg.registration import RegistrationSettings, register
from drrreg.registration.stages import long_axis, pyramid_levels
from drrreg.render.reference import raycast
from drrreg.targets import make_target


@pytest.fixture(scope="module")
def decoy_case(humerus):
    """Radiographs of a humerus beside a blurred, twice as dense copy of it 12 mm away (CPU ray caster).

    At 32 px the blur is gone and the copy's stronger edges win; at 128 px its edges are 6 px wide and the
    bone's sharp ones win: the coarse level's minimum is not the finest level's.
    """
    mesh = levels_of_detail(humerus, [3000])[0]
    pivot = np.asarray(mesh.center_mass, dtype=float)
    views = biplane(1000.0, 700.0, 1.2, (128, 128), 75.0)
    truth = world_from_mesh([4.0, -6.0, 10.0], [3.0, -2.0, -40.0], "rotvec", pivot)
    centre = transform_points(truth, pivot)
    decoy = world_from_mesh([0, 0, 0], [12.0, 0, 0], "rotvec", centre) @ truth
    start = world_from_mesh([0, 0, 0], [3.0, 0, 0], "rotvec", centre) @ truth
    preparation = Preparation(polarity="dark", log=True, normalise=True)
    targets = {}
    for name, f in views.items():
        bone = raycast(mesh, f, ["path_length"], truth)["path_length"]
        copy = ndimage.gaussian_filter(raycast(mesh, f, ["path_length"], decoy)["path_length"], 6.0)
        targets[name] = make_target(f.image_size_px, image=200.0 * np.exp(-0.02 * (bone + 2.0 * copy)),
                                    preparation=preparation)
    return BoneModel(mesh=mesh), views, targets, truth, start, pivot


# Seeds 0 and 3 are those whose single search the coarse level leads into the copy's basin.
@pytest.mark.parametrize("seed", [0, 3])
def test_hypotheses_reach_the_true_basin_where_a_single_basin_does_not(renderer, decoy_case, seed):
    model, views, targets, truth, start, pivot = decoy_case

    def error_mm(result):
        return float(np.linalg.norm(transform_points(result.world_from_mesh, pivot) - transform_points(truth, pivot)))

    settings = RegistrationSettings(objective={"gradient_correlation": 1.0}, coarse_size_px=32, global_max_evals=300,
                                    local_max_evals=100, restarts=0, uncertainty=False, seed=seed)
    assert settings.hypotheses == 3  # the default for grey-image objectives
    single = register(model, views, targets, start, pivot, RegistrationSettings(
        **{**vars(settings), "hypotheses": 1}), renderer)
    several = register(model, views, targets, start, pivot, settings, renderer)
    assert error_mm(single) > 8.0 and len(single.basins) == 1
    assert error_mm(several) < 1.5, several.basins
    # the single search's basin is among those the wider search refined, and scores worse at the finest level
    assert several.objective < single.objective
    assert any(b["translation_from_best_mm"] > 8.0 and b["objective"] > several.objective for b in several.basins)
    assert [b["objective"] for b in several.basins] == sorted(b["objective"] for b in several.basins)
    assert several.basins[0]["objective"] == several.objective
    assert several.quality["basin_gap"] > 0.02 and several.quality["flag"] == "good"


def test_a_basin_that_is_not_clearly_the_best_is_flagged(renderer, decoy_case):
    from drrreg.registration import fit_quality

    model, views, targets, truth, start, pivot = decoy_case
    basins = [{"objective": 1.0, "rotation_from_best_deg": 0.0, "translation_from_best_mm": 0.0},
              {"objective": 1.01, "rotation_from_best_deg": 6.0, "translation_from_best_mm": 4.6}]
    terms = {"gradient_correlation": {name: 0.75 for name in views}}  # correlation 0.25: poor on its own
    centre = transform_points(truth, pivot)
    alone = fit_quality(terms, targets, views, centre)
    assert alone["flag"] == "poor" and alone["basin_gap"] is None
    # against the model's own basins, a correlation of 0.25 is no evidence; a 1% gap to another basin is
    close = fit_quality(terms, targets, views, centre, basins=basins)
    assert close["flag"] == "poor" and close["basin_gap"] == pytest.approx(0.01)
    assert "another basin 6.0 deg / 4.6 mm away" in close["reason"]
    clear = fit_quality(terms, targets, views, centre, basins=[basins[0], {**basins[1], "objective": 1.1}])
    assert clear["flag"] == "good", clear


def test_the_axial_scan_turns_the_bone_about_its_long_axis_and_slides_it_along(renderer, decoy_case):
    model, views, targets, truth, start, pivot = decoy_case
    axis = long_axis(model)
    assert np.ptp(np.asarray(model.mesh.vertices) @ axis) > 200.0  # the humerus's length, not a width
    settings = RegistrationSettings(objective={"gradient_correlation": 1.0}, coarse_size_px=32, global_algorithm=None,
                                    local_max_evals=30, restarts=0, uncertainty=False, axial_starts=4,
                                    axial_range_mm=8.0, hypotheses=20)
    result = register(model, views, targets, start, pivot, settings, renderer)
    (scan,) = [s for s in result.stages if s["algorithm"] == "axial scan"]
    assert scan["evaluations"] == 4 * 5 - 1  # turns 0, 90, 180, 270 x slides -8 ... +8 mm, less the start
    # 30 local evaluations turn a pose by up to about 20 deg (and undo slides): each basin keeps its quarter turn
    scanned = [b for b in result.basins if b["origin"].startswith("axial scan")]
    assert len(scanned) >= 10  # of 19 (20 hypotheses, the start's one), some refined into one basin
    assert {"-8", "+8"} <= {re.findall(r"slid ([-+]\d+) mm", b["origin"])[0] for b in scanned}
    for basin in scanned:
        turn = float(re.findall(r"turned (\d+) deg", basin["origin"])[0])
        assert np.linalg.norm(np.asarray(basin["x"])[:3]) == pytest.approx(min(turn, 360 - turn), abs=30.0), basin


def test_the_finest_level_is_chosen_by_size():
    views = biplane(1000.0, 700.0, 0.5, (1024, 1024), 90.0)
    assert pyramid_levels(views, 64) == [16, 4, 1]
    assert pyramid_levels(views, 64, 256) == [16, 4]
    assert pyramid_levels(views, 64, 300) == [16, 4, 2]
    assert pyramid_levels(views, 64, 2048) == [16, 4, 1]


def test_a_volume_s_finest_level_is_chosen_from_its_voxels():
    from drrreg.registration.stages import levels_for
    from drrreg.volume import Volume, mesh_from_voxel_affine

    # 0.25 mm pixels at the isocentre (1000 mm SID, 700 mm to the isocentre, 0.357 mm detector pixels)
    views = biplane(1000.0, 700.0, 0.25 * 1000 / 700, (1024, 1024), 90.0)
    settings = RegistrationSettings(objective={"gradient_correlation": 1.0})
    for voxel_mm, finest in ((0.4, 1), (0.5, 2), (1.0, 4), (2.0, 8), (0.1, 1)):
        volume = Volume(np.ones((8, 8, 8)), mesh_from_voxel_affine([voxel_mm, 1.5 * voxel_mm, 2 * voxel_mm]))
        levels = levels_for(settings, BoneModel(volume=volume), views, [0.0, 0.0, 0.0])
        assert levels[-1] == finest, (voxel_mm, levels)  # pixels at the bone at most the smallest voxel
    assert levels_for(settings, BoneModel(mesh=trimesh.creation.icosphere(2)), views, [0.0, 0.0, 0.0])[-1] == 1
    explicit = RegistrationSettings(objective={"gradient_correlation": 1.0}, finest_size_px=1024)
    assert levels_for(explicit, BoneModel(volume=volume), views, [0.0, 0.0, 0.0])[-1] == 1


def test_the_finest_level_is_where_the_result_is_scored(renderer, decoy_case):
    model, views, targets, truth, start, pivot = decoy_case
    settings = RegistrationSettings(objective={"gradient_correlation": 1.0}, coarse_size_px=32, finest_size_px=64,
                                    global_algorithm=None, local_max_evals=40, restarts=0, hypotheses=1)
    result = register(model, views, targets, truth, pivot, settings, renderer)
    assert result.finest_size_px == 64
    assert {s["level"] for s in result.stages} == {4, 2}  # 128 px over 4 and 2, never 1
    assert result.stages[-1]["algorithm"] == "uncertainty" and result.stages[-1]["level"] == 2
    assert result.to_dict()["finest_size_px"] == 64


def test_one_warning_line_per_registration(renderer, decoy_case, caplog):
    import logging

    model, views, targets, truth, start, pivot = decoy_case
    (name, view), = list(views.items())[:1]
    settings = RegistrationSettings(objective={"gradient_correlation": 1.0}, coarse_size_px=32, global_max_evals=60,
                                    local_max_evals=20, restarts=1, restart_threshold=0.0, hypotheses=1)
    with caplog.at_level(logging.WARNING, logger="drrreg.registration"):
        result = register(model, {name: view}, {name: targets[name]}, start, pivot, settings, renderer)
    records = [r for r in caplog.records if r.levelno >= logging.WARNING]
    assert result.restarts == 1 and len(records) == 1, [r.getMessage() for r in records]
    assert "restarted 1 time(s)" in records[0].getMessage() and "single plane" in records[0].getMessage()


def test_the_standard_errors_of_a_flagged_fit_say_what_they_describe(renderer, decoy_case):
    model, views, targets, truth, start, pivot = decoy_case
    # a box of 0.5 deg / 0.5 mm about a start 3 mm off: the fit ends on its bound, "failed"
    settings = RegistrationSettings(objective={"gradient_correlation": 1.0}, coarse_size_px=32, global_algorithm=None,
                                    rotation_range_deg=0.5, translation_range_mm=0.5, local_max_evals=40, restarts=0)
    result = register(model, views, targets, start, pivot, settings, renderer)
    assert result.quality["flag"] == "failed" and "bound" in result.quality["reason"]
    assert "not the error of the pose" in result.standard_errors["caveat"]
    assert result.to_dict()["standard_errors"]["caveat"] == result.standard_errors["caveat"]


def test_views_along_one_line_make_a_fit_poor(decoy_case):
    from drrreg.registration import fit_quality

    _, views, targets, truth, _, pivot = decoy_case
    along = biplane(1000.0, 700.0, 1.2, (128, 128), 0.0001)
    terms = {"gradient_correlation": {name: 0.2 for name in along}}
    centre = transform_points(truth, pivot)
    assert fit_quality(terms, targets, views, centre)["flag"] == "good"
    quality = fit_quality(terms, targets, along, centre)
    assert quality["flag"] == "poor" and "views A and B look along one line" in quality["reason"], quality
