"""Covariances against problems whose truth and noise are known."""

import numpy as np
import pytest

from drrreg.uncertainty import covariance_from_hessian, covariance_from_residuals, hessian, pose_standard_errors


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
