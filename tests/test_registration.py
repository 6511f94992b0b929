"""Registration end to end on small synthetic cases (the benchmarks hold the full-size figures)."""

import logging

import numpy as np
import pytest

from drrreg.fluoroscope import biplane, orthographic_views
from drrreg.io.scene import SceneError, registration_options
from drrreg.mesh import levels_of_detail, mesh_centroid
from drrreg.targets import make_target
from drrreg.pose import geodesic_angle_deg, pose_parameters, world_from_mesh
from drrreg.registration import (Problem, RegistrationSettings, points_jacobian, pose_from_x, register,
                                 settings_from_options)


@pytest.fixture(scope="module")
def case(renderer, humerus):
    model = levels_of_detail(humerus, [4000])[0]
    pivot = mesh_centroid(humerus)
    views = biplane(1000.0, 700.0, 1.0, (512, 512))
    truth = world_from_mesh([10.0, -20.0, 5.0], [2.0, -3.0, 4.0], "thesis", pivot)
    targets = {n: make_target(f.image_size_px, mask=renderer.render(f, model, truth, "silhouette"))
               for n, f in views.items()}
    start = world_from_mesh([6.0, -4.0, 3.0], [5.0, 4.0, -3.0], "rotvec", truth[:3, :3] @ pivot + truth[:3, 3]) @ truth
    return model, pivot, views, truth, targets, start


def _errors(result, truth, pivot):
    rotation = geodesic_angle_deg(result.world_from_mesh, truth)
    centre = lambda T: T[:3, :3] @ pivot + T[:3, 3]
    return rotation, np.linalg.norm(centre(result.world_from_mesh) - centre(truth))


def test_pose_from_x_is_the_initial_pose_at_zero_and_rotates_about_the_pivot():
    T0 = world_from_mesh([30, 10, -20], [5, 6, 7], "thesis", [1, 2, 3])
    np.testing.assert_allclose(pose_from_x(np.zeros(6), T0, [1, 2, 3]), T0, atol=1e-12)
    T = pose_from_x([0, 0, 40, 0, 0, 0], T0, [1, 2, 3])
    pivot_world = T0 @ [1, 2, 3, 1]
    np.testing.assert_allclose(T @ [1, 2, 3, 1], pivot_world, atol=1e-9)
    assert geodesic_angle_deg(T, T0) == pytest.approx(40.0)


@pytest.mark.slow
def test_biplane_registration_recovers_the_pose(renderer, case):
    model, pivot, views, truth, targets, start = case
    settings = RegistrationSettings(rotation_range_deg=10, translation_range_mm=10, global_max_evals=600, seed=0)
    result = register(model, views, targets, start, pivot, settings, renderer)
    rotation, translation = _errors(result, truth, pivot)
    assert rotation < 0.1 and translation < 0.05  # 512 px, 1 mm pixels: coarser than the benchmark
    assert result.evaluations == sum(s["evaluations"] for s in result.stages) == len(result.history)
    assert [s["algorithm"] for s in result.stages][0] == "GN_CRS2_LM"
    assert result.stages[-1]["level"] == 1
    angles, t = pose_parameters(result.world_from_mesh, "thesis", pivot)
    np.testing.assert_allclose(result.rotation_deg, angles)
    np.testing.assert_allclose(result.translation_mm, t)
    doc = result.to_dict()
    assert set(doc) >= {"world_from_mesh", "pose", "objective", "evaluations", "seconds", "history", "stages"}


@pytest.mark.slow
def test_seeded_registration_is_reproducible(renderer, case):
    model, pivot, views, truth, targets, start = case
    settings = RegistrationSettings(rotation_range_deg=5, translation_range_mm=5, global_max_evals=150,
                                    local_max_evals=40, seed=3, restarts=0)
    a = register(model, views, targets, start, pivot, settings, renderer)
    b = register(model, views, targets, start, pivot, settings, renderer)
    np.testing.assert_array_equal(a.world_from_mesh, b.world_from_mesh)
    np.testing.assert_array_equal(a.history, b.history)


@pytest.mark.slow
def test_poor_result_triggers_a_restart(renderer, case):
    model, pivot, views, truth, targets, start = case
    # A 20-evaluation global stage cannot find the bone; the threshold makes it retry.
    settings = RegistrationSettings(rotation_range_deg=10, translation_range_mm=10, global_max_evals=20,
                                    local_max_evals=20, restarts=2, restart_threshold=1e-6, seed=0)
    result = register(model, views, targets, start, pivot, settings, renderer)
    assert result.restarts == 2
    assert sum(s["algorithm"] == "GN_CRS2_LM" for s in result.stages) == 3
    # every attempt is reported; the result is the lowest, at that attempt's search coordinates
    assert len(result.attempts) == 3
    kept = min(result.attempts, key=lambda a: a["objective"])
    assert result.objective == kept["objective"]
    np.testing.assert_allclose(result.world_from_mesh, pose_from_x(kept["x"], start, pivot), atol=1e-9)
    assert result.to_dict()["attempts"] == result.attempts


def test_every_objective_is_minimal_near_the_truth(renderer, case):
    model, pivot, views, truth, targets, start = case
    small = {n: f.downsampled(4) for n, f in views.items()}
    coarse = {n: t.downsampled(4) for n, t in targets.items()}
    image_targets = {n: make_target(f.image_size_px, image=-renderer.render(f, model, truth, "path_length"))
                     for n, f in small.items()}
    for weights in ({"distance": 1}, {"symmetric_distance": 1}, {"contour_distance": 1}, {"iou": 1},
                    {"area": 1}, {"inertia": 1}, {"contour_iou": 1}, {"contour_area": 1}, {"contour_inertia": 1},
                    {"ncc": 1}, {"gradient_correlation": 1}):
        tg = image_targets if set(weights) & {"ncc", "gradient_correlation"} else coarse
        problem = Problem(renderer, model, small, tg, weights, truth, pivot)
        at_truth = problem(np.zeros(6))
        for axis in range(6):
            for sign in (-1, 1):
                x = np.zeros(6)
                x[axis] = sign * 3.0
                assert problem(x) > at_truth, (weights, axis, sign)


def test_orthographic_single_plane_leaves_depth_unobservable(renderer, humerus):
    # Translation along the projection direction does not change an orthographic image at all.
    view = orthographic_views(["XZ"], 1.0, (256, 256))
    pivot = mesh_centroid(humerus)
    targets = {"XZ": make_target((256, 256), mask=renderer.render(view["XZ"], humerus, np.eye(4), "silhouette"))}
    problem = Problem(renderer, humerus, view, targets, {"distance": 1}, np.eye(4), pivot)
    assert problem([0, 0, 0, 0, 7.0, 0]) == pytest.approx(problem(np.zeros(6)))
    assert problem([0, 0, 0, 7.0, 0, 0]) > problem(np.zeros(6)) + 1


def test_mismatched_targets_are_refused(renderer, case):
    model, pivot, views, truth, targets, start = case
    with pytest.raises(ValueError, match="same names"):
        register(model, views, {"A": targets["A"]}, start, pivot, RegistrationSettings(), renderer)
    wrong = {"A": targets["A"].downsampled(2), "B": targets["B"]}
    with pytest.raises(ValueError, match="target is"):
        register(model, views, wrong, start, pivot, RegistrationSettings(), renderer)


def test_a_bone_outside_a_view_at_the_start_is_warned_of(renderer, case, caplog):
    model, pivot, views, truth, targets, start = case
    away = world_from_mesh([0, 0, 0], [400.0, 0.0, 0.0], "rotvec") @ start  # 400 mm aside: out of the images
    settings = RegistrationSettings(global_algorithm=None, local_max_evals=3, restarts=0, uncertainty=False)
    # 200 mm along the shaft: the centre projects 37 px above the images, half the bone is still in them
    shaft_out = world_from_mesh([0, 0, 0], [0.0, 0.0, 200.0], "rotvec") @ start
    with caplog.at_level(logging.WARNING, logger="drrreg.registration"):
        register(model, views, targets, start, pivot, settings, renderer)
        register(model, views, targets, shaft_out, pivot, settings, renderer)
        assert "projects outside" not in caplog.text
        register(model, views, targets, away, pivot, settings, renderer)
    assert "the bone projects outside the" in caplog.text and "initial pose" in caplog.text, caplog.text


@pytest.mark.parametrize("kwargs, message", [
    ({"rotation_range_deg": 0}, "positive"),
    ({"translation_range_mm": [1, -1, 1]}, "positive"),
    ({"objective": {"areas": 1}}, "unknown objective"),
    ({"objective_options": {"area": {"normalize": False}}}, "objective_options: objective 'area' has no option"),
    ({"global_algorithm": "GA"}, "unknown global algorithm"),
    ({"local_algorithm": "LN_FOO"}, "unknown local algorithm"),
    ({"global_algorithm": None, "local_algorithm": None}, "global or a local"),
    ({"global_max_evals": 0}, "whole number of at least 1"),
    ({"seed": -1}, "seed must be a whole number of at least 0"),
    ({"restarts": 1.5}, "restarts must be a whole number"),
    ({"objective": {"iou": 1}, "local_algorithm": "least_squares"}, "refines contour_distance alone"),
])
def test_bad_settings(kwargs, message):
    with pytest.raises(ValueError, match=message):
        RegistrationSettings(**kwargs)


def settings_from_scene(sections, where="scene"):
    return settings_from_options(registration_options(sections, where), where)


def test_settings_from_scene_sections():
    s = settings_from_scene({"search": {"rotation_deg": 5, "translation_mm": [1, 2, 3], "pivot": "centroid"},
                             "objective": {"iou": 1.0},
                             "optimizer": {"global": "GN_ISRES", "local": "LN_SBPLX", "max_evals": 99, "seed": 4}})
    assert s.rotation_range_deg == (5.0, 5.0, 5.0) and s.translation_range_mm == (1.0, 2.0, 3.0)
    assert s.global_algorithm == "GN_ISRES" and s.local_algorithm == "LN_SBPLX" and s.global_max_evals == 99
    assert s.refine_objective == {"iou": 1.0}
    assert settings_from_scene({}).refine_objective == {"contour_distance": 1.0}
    assert settings_from_scene({}).local_algorithm == "least_squares"  # "auto" for contour distances
    assert settings_from_scene({"objective": {"iou": 1.0}}).local_algorithm == "LN_BOBYQA"
    assert settings_from_scene({"optimizer": {"estimate_shell_thickness": True}}).estimate_shell_thickness
    with pytest.raises(SceneError, match=r"s\.json: optimizer: unknown key\(s\) \['generations'\]"):
        settings_from_scene({"optimizer": {"generations": 200}}, "s.json")
    with pytest.raises(ValueError, match="s.json: search.rotation_deg: a search range is a half-width"):
        settings_from_scene({"search": {"rotation_deg": 0}}, "s.json")


@pytest.mark.slow
def test_robust_losses_ignore_outline_the_bone_cannot_explain(renderer, case):
    # A blob overlapping the bone in one view's mask (another bone, a segmentation error)
    # pulls the squared distance off the truth; the truncated loss stays.
    model, pivot, views, truth, targets, start = case
    from drrreg.features import mask_from_outline

    masks = {n: targets[n].mask.copy() for n in views}
    rows, cols = np.nonzero(masks["A"])
    centre = np.array([cols.mean() + 25.0, rows.mean()])
    angle = np.linspace(0, 2 * np.pi, 64, endpoint=False)
    masks["A"] |= mask_from_outline(centre + 22.0 * np.c_[np.cos(angle), np.sin(angle)], (512, 512))
    spoiled = {n: make_target((512, 512), mask=m) for n, m in masks.items()}
    shifts = np.linspace(-1.0, 1.0, 11)

    def best_shift(options):
        problem = Problem(renderer, model, views, spoiled, {"contour_distance": 1}, truth, pivot,
                          {"contour_distance": options})
        profiles = [[problem(np.r_[0, 0, 0, np.eye(3)[axis] * s]) for s in shifts] for axis in range(3)]
        return np.abs(shifts[np.argmin(profiles, axis=1)]).max()

    assert best_shift({"loss": "truncated", "scale_px": 2.0}) <= 0.1
    assert best_shift({"loss": "huber", "scale_px": 1.0}) <= 0.2
    assert best_shift({"loss": "squared"}) >= 0.4


@pytest.mark.slow
def test_unknown_magnification_is_estimated_with_the_pose(renderer, case):
    from dataclasses import replace

    model, pivot, views, truth, targets, start = case
    nominal = {n: replace(f, source_to_image_mm=f.source_to_image_mm * s) for (n, f), s in zip(views.items(), (1.05, 0.96))}
    settings = RegistrationSettings(rotation_range_deg=10, translation_range_mm=10, global_max_evals=600,
                                    estimate_sid=True, sid_range_mm=80)
    result = register(model, nominal, targets, start, pivot, settings, renderer)
    for name, f in views.items():
        assert result.sid_mm[name] == pytest.approx(f.source_to_image_mm, rel=0.01)
        profile = result.sid_profiles[name]
        assert profile["curvature"] > 0 and 0 < profile["uncertainty_mm"] < 10
        assert np.argmin(profile["objective"]) == len(profile["objective"]) // 2  # the fit is the profile's minimum
    rotation, translation = _errors(result, truth, pivot)
    assert rotation < 0.1 and translation < 0.1
    assert set(result.to_dict()) >= {"sid_mm", "sid_profiles"}
    wrong = register(model, nominal, targets, start, pivot,
                     RegistrationSettings(rotation_range_deg=10, translation_range_mm=10, global_max_evals=600,
                                          restarts=0), renderer)
    assert _errors(wrong, truth, pivot)[0] > 0.3  # a wrong magnification fails, as the thesis saw


@pytest.mark.slow
def test_two_stage_fit_searches_again_around_the_first_result(renderer, case):
    model, pivot, views, truth, targets, start = case
    settings = RegistrationSettings(rotation_range_deg=3, translation_range_mm=3, global_max_evals=150,
                                    local_max_evals=60, restarts=0, second_stage_range=(12, 12))
    result = register(model, views, targets, start, pivot, settings, renderer)
    assert {s["stage"] for s in result.stages} == {1, 2}
    assert result.evaluations == sum(s["evaluations"] for s in result.stages) == len(result.history)
    # The start is ~7 deg / 7 mm off: the first box (+/-3) cannot reach the truth, the second can.
    rotation, translation = _errors(result, truth, pivot)
    assert rotation < 0.1 and translation < 0.1


def test_points_jacobian_matches_finite_differences():
    T0 = world_from_mesh([30, 10, -20], [5, 6, 7], "thesis", [1, 2, 3])
    x = np.array([12.0, -7.0, 15.0, 1.0, 2.0, 3.0])  # far from 0: exercises SO(3)'s left Jacobian
    mesh_points = np.array([[10.0, 20.0, 30.0], [-5.0, 4.0, 2.0]])
    world = lambda x: mesh_points @ pose_from_x(x, T0, [1, 2, 3])[:3, :3].T + pose_from_x(x, T0, [1, 2, 3])[:3, 3]
    numeric = np.stack([(world(x + e) - world(x - e)) / 2e-5 for e in 1e-5 * np.eye(6)], -1)
    np.testing.assert_allclose(points_jacobian(x, world(x), T0, [1, 2, 3]), numeric, atol=1e-8)


@pytest.mark.parametrize("sid", [False, True])
def test_contour_residuals_and_their_jacobian(renderer, case, sid):
    model, pivot, views, truth, targets, _ = case
    problem = Problem(renderer, model, views, targets, {"contour_distance": 2.0}, truth, pivot,
                      {"contour_distance": {"loss": "huber", "scale_px": 1.0}}, sid_views=["A"] if sid else ())
    x = np.r_[0.4, -0.3, 0.5, 0.3, -0.4, 0.2, [7.0] * sid]
    f, jac = problem.residuals(x)
    assert float(f @ f) == pytest.approx(problem(x), rel=1e-12)
    assert jac.shape == (len(f), len(x))
    h = np.r_[np.full(6, 1e-4), [0.05] * sid]
    numeric = np.stack([(problem.residuals(x + e)[0] - problem.residuals(x - e)[0]) / (2 * e[i])
                        for i, e in enumerate(np.diag(h))], -1)
    # a few outline points change their nearest contour edge within the step: compare the others
    close = np.all(np.abs(jac - numeric) <= 1e-3 * np.abs(numeric).max(axis=0) + 1e-4, axis=1)
    assert close.mean() > 0.98


@pytest.mark.slow
def test_least_squares_refinement_needs_few_evaluations(renderer, case):
    model, pivot, views, truth, targets, _ = case
    near = world_from_mesh([1.0, -0.5, 0.5], [0.5, 0.5, -0.5], "rotvec", truth[:3, :3] @ pivot + truth[:3, 3]) @ truth
    results = {}
    for algorithm in ("least_squares", "LN_BOBYQA"):
        settings = RegistrationSettings(rotation_range_deg=3, translation_range_mm=3, global_algorithm=None,
                                        local_algorithm=algorithm, local_max_evals=300, coarse_size_px=512,
                                        restarts=0, restart_threshold=None)
        results[algorithm] = register(model, views, targets, near, pivot, settings, renderer)
    lsq, bobyqa = results["least_squares"], results["LN_BOBYQA"]
    # no repeated last level; the covariance takes one more evaluation (the residuals' Jacobian)
    assert [s["algorithm"] for s in lsq.stages] == ["least_squares", "uncertainty"], lsq.stages
    assert lsq.stages[1]["evaluations"] == 1
    assert lsq.evaluations < 30 < bobyqa.evaluations
    assert lsq.objective <= bobyqa.objective * 1.01  # the same floor (its kinks stop both a little apart)
    rotation, translation = _errors(lsq, truth, pivot)
    assert rotation < 0.05 and translation < 0.02


class _Valley:
    """A stand-in objective with a registration problem's interface: a quadratic valley, one direction 100x flatter
    than the others and oblique to the axes, and a ripple of two shallow minima along it (as a DRR's)."""

    least_squares = False

    def __init__(self, minimum):
        self.minimum = np.asarray(minimum, dtype=float)
        q = np.linalg.qr(np.random.default_rng(0).standard_normal((6, 6)))[0]
        self.flat = q[:, 0]
        self.hess = q @ np.diag([0.004, 0.3, 0.4, 0.5, 0.6, 0.8]) @ q.T

    def __call__(self, x):
        d = np.asarray(x, dtype=float) - self.minimum
        return float(0.5 * d @ self.hess @ d + 1e-4 * np.cos(2 * np.pi * (d @ self.flat) / 0.4) ** 2)

    def sample_count(self):
        return 1000.0


def test_the_optimum_is_polished_along_a_flat_valley():
    from drrreg.registration.polish import covariance_and_polish

    problem = _Valley(np.zeros(6))
    # Stopped where a derivative-free search leaves such valleys: 1 along the flat direction, a little across it.
    x = 1.0 * problem.flat + 0.02 * np.linalg.qr(np.random.default_rng(1).standard_normal((6, 6)))[0][:, 2]
    values = []
    covariance, polished = covariance_and_polish(problem, x, problem(x), np.full(6, -10.0), np.full(6, 10.0), values)
    assert np.linalg.norm(polished) < 0.25 < np.linalg.norm(x)
    assert problem(polished) < problem(x) and len(values) <= 73 + 2 + 10
    # the covariance's flattest direction is the valley's
    assert abs(np.linalg.eigh(covariance)[1][:, -1] @ problem.flat) > 0.99
