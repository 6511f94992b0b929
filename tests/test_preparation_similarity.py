"""Image preparation and the radiograph similarity measures, against hand-made images."""

import numpy as np
import pytest

from drrreg.errors import InputError
from drrreg.preparation import Preparation, prepare_image
from drrreg.similarity import local_ncc, mutual_information


def _bone(shape=(96, 96)):
    v, u = np.mgrid[:shape[0], :shape[1]]
    return np.clip(20.0 - np.hypot(u - 48.0, (v - 48.0) / 2.0), 0.0, None)  # mm of bone, an ellipse


def test_log_recovers_line_integral_up_to_offset():
    line_integral = 0.05 * _bone()
    raw = 230.0 * np.exp(-line_integral)
    prepared, valid = prepare_image(raw, Preparation(log=True, normalise=False))
    assert valid.all()
    np.testing.assert_allclose(prepared - prepared.min(), line_integral - line_integral.min(), atol=1e-5)


def test_dark_polarity_makes_bone_bright_and_normalises():
    raw = 200.0 - 4.0 * _bone()
    prepared, _ = prepare_image(raw, Preparation(polarity="dark"))
    assert prepared[48, 48] > prepared[0, 0]
    assert abs(prepared.mean()) < 1e-5 and abs(prepared.std() - 1.0) < 1e-4
    bright, _ = prepare_image(-raw, Preparation(polarity="bright"))
    np.testing.assert_allclose(prepared, bright, atol=1e-5)


def test_flattening_removes_a_smooth_trend_not_the_bone():
    v, u = np.mgrid[:96, :96]
    trend = 0.5 * u + 0.3 * v                        # heel effect / soft-tissue wedge
    prepared, _ = prepare_image(_bone() + trend, Preparation(polarity="bright", flatten_px=12.0, normalise=False))
    reference, _ = prepare_image(_bone(), Preparation(polarity="bright", flatten_px=12.0, normalise=False))
    inner = (slice(24, 72), slice(24, 72))           # away from the border, where the blur is one-sided
    np.testing.assert_allclose(prepared[inner], reference[inner], atol=0.1)  # of a 20 mm relief
    assert np.ptp(prepared[inner]) > 10             # the bone's relief is kept


def test_excluded_pixels_are_invalid_and_neutral():
    raw = 200.0 - 4.0 * _bone()
    exclude = np.zeros(raw.shape, bool)
    exclude[:, :10] = True
    raw[:, :10] = 0.0                                # a collimator edge
    prepared, valid = prepare_image(raw, Preparation(), exclude=exclude)
    assert not valid[:, :10].any() and valid[:, 10:].all()
    assert np.allclose(prepared[:, :10], 0.0)        # the valid mean after normalising
    clean, _ = prepare_image(200.0 - 4.0 * _bone()[:, 10:], Preparation())
    np.testing.assert_allclose(prepared[:, 10:], clean, atol=1e-5)


@pytest.mark.parametrize("kwargs, key", [({"polarity": "up"}, "polarity"), ({"flatten_px": -1}, "flatten_px")])
def test_bad_preparation_names_the_key(kwargs, key):
    with pytest.raises(InputError, match=key):
        Preparation(**kwargs)
    with pytest.raises(InputError, match="views.A.preparation"):
        Preparation.from_dict({**kwargs}, where="views.A.preparation")
    with pytest.raises(InputError, match="unknown key"):
        Preparation.from_dict({"polarty": "dark"})


def test_log_of_an_attenuation_image_is_refused():
    with pytest.raises(InputError, match="log"):
        prepare_image(-np.ones((8, 8)), Preparation(log=True))


def _ncc(a, b):
    a, b = a - a.mean(), b - b.mean()
    return float((a * b).sum() / np.sqrt((a * a).sum() * (b * b).sum()))


def test_local_ncc_ignores_smooth_gain_and_offset_that_spoil_global_ncc():
    rng = np.random.default_rng(1)
    a = rng.normal(size=(128, 128))
    v, u = np.mgrid[:128, :128]
    b = a * (1.0 + u / 64.0) + 5.0 * np.sin(v / 20.0)   # slowly varying gain and offset
    assert _ncc(a, b) < 0.6
    assert local_ncc(a, b, patch_px=(7, 11)) > 0.95
    assert local_ncc(a, -b, patch_px=7) < -0.95
    assert abs(local_ncc(a, rng.normal(size=a.shape), patch_px=7)) < 0.05


def test_local_ncc_and_mi_only_see_weighted_pixels():
    rng = np.random.default_rng(2)
    a = rng.normal(size=(64, 64))
    b = a.copy()
    b[:, 40:] = rng.normal(size=(64, 24))           # unrelated outside the region
    w = np.zeros_like(a)
    w[:, :32] = 1.0
    assert local_ncc(a, b, patch_px=5, weights=w) > 0.99
    assert mutual_information(a, b, weights=w) == pytest.approx(mutual_information(a[:, :32], b[:, :32]), rel=1e-9)


def test_mutual_information_is_maximal_for_a_monotone_map_and_smooth_in_shifts():
    rng = np.random.default_rng(3)
    a = ndimage_blur(rng.normal(size=(96, 96)), 2.0)
    assert mutual_information(a, 2 * a + 1) == pytest.approx(mutual_information(a, a), rel=1e-9)
    assert mutual_information(a, np.exp(a)) > 1.4
    shifts = [mutual_information(a, np.roll(a, s, axis=1)) for s in range(0, 6)]
    assert all(x > y for x, y in zip(shifts, shifts[1:]))    # falls steadily as the images part
    assert 1.0 <= mutual_information(a, rng.normal(size=a.shape)) < 1.1


def ndimage_blur(x, sigma):
    from scipy import ndimage
    return ndimage.gaussian_filter(x, sigma)


def test_similarity_refuses_mismatched_images():
    with pytest.raises(InputError, match="shape"):
        local_ncc(np.zeros((4, 4)), np.zeros((4, 5)))
    with pytest.raises(InputError, match="at least 3"):
        local_ncc(np.zeros((8, 8)), np.zeros((8, 8)), patch_px=1)
    with pytest.raises(InputError, match="positive weight"):
        mutual_information(np.ones((4, 4)), np.ones((4, 4)), weights=np.zeros((4, 4)))


def test_target_with_preparation_and_exclusion_compares_prepared_pixels():
    from drrreg import objectives as O
    from drrreg.targets import make_target

    drr = 0.05 * _bone()
    raw = 230.0 * np.exp(-drr)
    raw[:, :8] = 0.0                                  # collimator: no model explains it
    exclude = np.zeros(raw.shape, bool)
    exclude[:, :8] = True
    size = raw.shape[::-1]
    target = make_target(size, image=raw, preparation=Preparation(log=True), exclude=exclude)
    assert target.polarity == "bright" and not target.roi[:, :8].any()
    assert O.ncc(target, drr) < 1e-6                  # log turns intensity back into the line integral
    plain = make_target(size, image=raw, polarity="dark")
    assert O.ncc(plain, drr) > 0.01                   # the collimator and the exponential spoil it
