"""Covariances against problems whose truth and noise are known."""

import numpy as np
import pytest

from drrreg.errors import InputError
from drrreg.uncertainty import (
    correlation_inflation,
    covariance_from_hessian,
    covariance_from_residuals,
    derivatives,
    hessian,
    pose_standard_errors,
)


def _line_fit(rng, sigma=0.3, n=40):
    """Fit y = a + b x to noisy samples: the textbook case whose covariance is exact."""
    x = np.linspace(-1, 1, n)
    truth = np.array([0.5, -2.0])
    y = truth[0] + truth[1] * x + rng.normal(scale=sigma, size=n)
    J = np.column_stack([np.ones(n), x])
    est, *_ = np.linalg.lstsq(J, y, rcond=None)
    return truth, est, J, y - J @ est


def test_residual_covariance_gives_95_percent_coverage():
    rng = np.random.default_rng(0)
    inside = 0
    runs = 2000
    for _ in range(runs):
        truth, est, J, r = _line_fit(rng)
        se = np.sqrt(np.diag(covariance_from_residuals(r, J)))
        inside += abs(est[1] - truth[1]) <= 1.96 * se[1]
    assert 0.93 <= inside / runs <= 0.97


def test_hessian_form_equals_residual_form_for_sums_and_means():
    rng = np.random.default_rng(1)
    truth, est, J, r = _line_fit(rng)
    y = J @ est + r
    for scale in (1.0, 1.0 / len(y)):               # a sum and a mean of squares
        f = lambda p: scale * float(np.sum((y - J @ p) ** 2))  # noqa: E731
        H = hessian(f, est, 1e-3)
        np.testing.assert_allclose(H, 2 * scale * J.T @ J, rtol=1e-6, atol=1e-6 * np.abs(H).max())
        np.testing.assert_allclose(covariance_from_hessian(f(est), H, len(y)), covariance_from_residuals(r, J),
                                   rtol=1e-5, atol=1e-9)


def test_derivatives_of_a_cubic_match_its_analytic_gradient_and_hessian():
    A = np.array([[2.0, 0.5, 0.0], [0.5, 1.0, -0.3], [0.0, -0.3, 4.0]])
    b = np.array([0.3, -1.0, 2.0])
    f = lambda x: float(0.5 * x @ A @ x + b @ x + x[0] ** 3)  # noqa: E731
    x = np.array([0.4, -0.2, 1.5])
    calls = []
    value, gradient, H = derivatives(lambda y: calls.append(1) or f(y), x, [1e-3, 2e-3, 1e-3])
    assert value == f(x) and len(calls) == 1 + 2 * 3 ** 2
    np.testing.assert_allclose(gradient, A @ x + b + [3 * x[0] ** 2, 0, 0], rtol=1e-6)
    np.testing.assert_allclose(H, A + np.diag([6 * x[0], 0, 0]), rtol=1e-6, atol=1e-6)


def test_unconstrained_direction_is_infinite():
    J = np.column_stack([np.ones(10), np.zeros(10)])
    cov = covariance_from_residuals(np.linspace(-1, 1, 10), J)
    assert np.isfinite(cov[0, 0]) and np.isinf(cov[1, 1])


def test_pose_standard_errors_rotate_into_bone_and_beam_frames():
    # depth along world z poorly determined (sd 10 mm), in-plane 0.1 mm; rotation about world x 2 deg
    cov = np.diag([2.0 ** 2, 0.1 ** 2, 0.1 ** 2, 0.1 ** 2, 0.1 ** 2, 10.0 ** 2])
    pose = np.eye(4)
    pose[:3, :3] = [[0, 0, 1], [1, 0, 0], [0, 1, 0]]   # bone axes: x -> world y, y -> world z, z -> world x
    se = pose_standard_errors(cov, pose, {"A": [0, 0, 5.0], "B": [1, 0, 0]})
    assert se["rotation_bone_deg"] == pytest.approx([0.1, 0.1, 2.0])
    assert se["views"]["A"]["translation_along_beam_mm"] == pytest.approx(10.0)
    assert se["views"]["A"]["translation_across_beam_mm"] == pytest.approx(0.1)
    assert se["views"]["B"]["translation_along_beam_mm"] == pytest.approx(0.1)
    assert se["views"]["B"]["translation_across_beam_mm"] == pytest.approx(10.0)
    assert se["views"]["B"]["rotation_about_beam_deg"] == pytest.approx(2.0)


def test_fit_quality_flags_in_plain_units():
    from drrreg.fluoroscope import single_plane
    from drrreg.registration import fit_quality
    from drrreg.targets import make_target

    view = single_plane(source_to_image_mm=1000.0, source_to_isocentre_mm=500.0, pixel_spacing_mm=0.5,
                        image_size_px=(64, 64))
    mask = np.zeros((64, 64), bool)
    mask[20:40, 24:44] = True
    targets = {name: make_target((64, 64), mask=mask) for name in view}
    name = next(iter(view))
    pivot = view[name].source_position_mm + 500.0 * view[name].world_from_source[:3, 2]  # on the central ray
    good = fit_quality({"contour_distance": {name: 0.25}}, targets, view, pivot)
    assert good["flag"] == "good"
    assert good["views"][name]["rms_px"] == pytest.approx(0.5)
    assert good["views"][name]["rms_mm"] == pytest.approx(0.5 * 0.5 / 2.0)  # 0.5 mm pixels, magnification 2
    assert fit_quality({"contour_distance": {name: 4.0}}, targets, view, pivot)["flag"] == "poor"
    assert fit_quality({"contour_distance": {name: 16.0}}, targets, view, pivot)["flag"] == "failed"
    left = fit_quality({"contour_distance": {name: 2.5 * (64 ** 2 + 64 ** 2)}}, targets, view, pivot)
    assert left["flag"] == "failed" and "leaves the view" in left["reason"]
    bound = fit_quality({"contour_distance": {name: 0.25}}, targets, view, pivot, on_bound=True)
    assert bound["flag"] == "failed" and "bound" in bound["reason"]


def _correlated_line_fit(rng, width=6, sigma=0.3, n=240):
    """A line fit to noise that is a moving average over `width` samples: errors span `width` neighbours."""
    x = np.linspace(-1, 1, n)
    noise = np.convolve(rng.normal(size=n + width - 1), np.ones(width) / np.sqrt(width), "valid") * sigma
    y = 0.5 - 2.0 * x + noise
    J = np.column_stack([np.ones(n), x])
    est, *_ = np.linalg.lstsq(J, y, rcond=None)
    return est, J, y - J @ est


def test_correlated_residuals_count_as_fewer_samples():
    rng = np.random.default_rng(2)
    runs, inside, naive, taus = 500, 0, 0, []
    for _ in range(runs):
        est, J, r = _correlated_line_fit(rng)
        taus.append(correlation_inflation(r, [len(r)]))
        se = np.sqrt(np.diag(covariance_from_residuals(r, J, runs=[len(r)])))
        inside += abs(est[1] + 2.0) <= 1.96 * se[1]
        naive += abs(est[1] + 2.0) <= 1.96 * np.sqrt(covariance_from_residuals(r, J)[1, 1])
    assert 5.0 < np.median(taus) < 7.0  # a moving average of 6 has tau = 6
    assert naive / runs < 0.75         # independent residuals assumed: intervals 2.4x too narrow
    assert 0.92 <= inside / runs <= 0.98


def test_independent_residuals_are_not_inflated():
    rng = np.random.default_rng(3)
    taus = [correlation_inflation(rng.normal(size=400), [150, 250]) for _ in range(200)]
    assert 1.0 <= np.median(taus) < 1.2
    with pytest.raises(InputError, match="runs of 300 residuals for 400"):
        correlation_inflation(np.zeros(400), [300])


def _noisy_outline(coverage, rng, sigma_px=0.5, length_px=1.0):
    """The outline of a rendered coverage displaced along its normal by smooth noise (sigma_px, over length_px)."""
    from scipy import ndimage

    from drrreg.features import outline_contours

    pieces = []
    for piece in outline_contours(coverage):
        tangent = np.roll(piece, -1, axis=0) - np.roll(piece, 1, axis=0)
        normal = np.c_[tangent[:, 1], -tangent[:, 0]] / np.maximum(np.linalg.norm(tangent, axis=1), 1e-9)[:, None]
        step = float(np.mean(np.linalg.norm(np.roll(piece, -1, axis=0) - piece, axis=1)))
        noise = ndimage.gaussian_filter1d(rng.normal(size=len(piece)), length_px / step, mode="wrap")
        pieces.append(piece + (sigma_px / noise.std() * noise)[:, None] * normal)
    return pieces


@pytest.mark.slow
def test_single_plane_depth_interval_covers_the_depth_error(renderer, humerus):
    """100 single-plane fits to noisy outlines (128 px): the 95% depth interval holds 90-99% of the errors.

    100 runs take ~20 s of CPU.  On this noise benchmarks/uncertainty_coverage.py --noise outline --length 1
    measures 94% for depth (81% with the residuals counted as independent) and prints every DOF.
    """
    from drrreg.fluoroscope import single_plane
    from drrreg.mesh import levels_of_detail, mesh_centroid
    from drrreg.pose import transform_points, world_from_mesh
    from drrreg.registration import RegistrationSettings, beam_directions, register
    from drrreg.targets import make_target

    mesh = levels_of_detail(humerus, [2000])[0]
    pivot = mesh_centroid(mesh)
    size = 128
    views = single_plane(1000.0, 700.0, 300 * 1000 / 700 / (0.8 * size), (size, size))
    base = world_from_mesh([10, 15, 20], [0, 0, 0], "thesis", pivot)
    settings = RegistrationSettings(global_algorithm=None, objective={"distance": 1.0}, coarse_size_px=size,
                                    rotation_range_deg=15, translation_range_mm=40, restarts=0)
    rng = np.random.default_rng(7)
    inside, runs, z = 0, 100, []
    for _ in range(runs):
        truth = world_from_mesh(rng.uniform(-5, 5, 3), rng.uniform(-5, 5, 3), "rotvec",
                                transform_points(base, pivot)) @ base
        centre = transform_points(truth, pivot)
        start = world_from_mesh(rng.uniform(-2, 2, 3), rng.uniform(-2, 2, 3), "rotvec", centre) @ truth
        outline = _noisy_outline(renderer.render(views["A"], mesh, truth, "coverage"), rng)
        result = register(mesh, views, {"A": make_target((size, size), outline=outline)}, start, pivot, settings,
                          renderer)
        beam = beam_directions(views, transform_points(result.world_from_mesh, pivot))["A"]
        depth_error = float(beam @ (transform_points(result.world_from_mesh, pivot) - centre))
        se = result.standard_errors["views"]["A"]["translation_along_beam_mm"]
        inside += abs(depth_error) <= 1.96 * se
        z.append(depth_error / se)
    assert 0.90 <= inside / runs <= 0.99, (inside, np.sqrt(np.mean(np.square(z))))
