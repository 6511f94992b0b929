"""Tests of drrreg.distortion: models, bead-plate calibration and image resampling."""


import numpy as np
import numpy.polynomial.polynomial as npoly
import pytest
from scipy.signal import find_peaks
from scipy.spatial import cKDTree

from drrreg.distortion import (
    PolynomialDistortion,
    RadialDistortion,
    calibrate_from_grid_image,
    detect_beads,
    distort_image,
    fit_distortion,
    match_grid,
    remap_tables,
    undistort_image,
    undistort_points,
    undistortion_error_px,
)
from drrreg.synthetic import bead_plate_image, line_grid_image


def rms(x):
    return float(np.sqrt(np.mean(np.square(x))))


@pytest.fixture
def rng():
    return np.random.default_rng(20240611)


@pytest.fixture
def intensifier():
    """Pincushion of 15 px plus an S-rotation of 2.9 px at the corners of a 1024 px image, off-centre."""
    return RadialDistortion((530.0, 498.0), 724.1, k1=0.02, s=0.004)


def lattice(n, pitch, centre):
    j, i = np.mgrid[-n : n + 1, -n : n + 1]
    idx = np.column_stack([i.ravel(), j.ravel()])
    return idx, idx * pitch + centre


# --- RadialDistortion ----------------------------------------------------------
@pytest.mark.parametrize("k1, k2, s", [(0.02, 0.0, 0.004), (-0.03, 0.005, -0.006), (0.01, 0.02, 0.01), (0.0, 0.0, 0.0)])
def test_radial_round_trip(rng, k1, k2, s):
    model = RadialDistortion.centred((1024, 768), k1, k2, s)
    pts = rng.uniform(-100.0, 1124.0, (20000, 2))
    np.testing.assert_allclose(model.undistort(model.distort(pts)), pts, atol=1e-6, rtol=0)
    np.testing.assert_allclose(model.distort(model.undistort(pts)), pts, atol=1e-6, rtol=0)


def test_radial_model_is_as_documented():
    model = RadialDistortion((100.0, 50.0), 200.0, k1=0.03, k2=0.01, s=0.05)
    # A point at rho = 1 along +u moves out by (k1 + k2) * radius and turns by s radians toward +v.
    observed = model.distort([[300.0, 50.0]])[0] - (100.0, 50.0)
    assert np.hypot(*observed) == pytest.approx(200.0 * 1.04, rel=1e-12)
    assert np.arctan2(observed[1], observed[0]) == pytest.approx(0.05, rel=1e-12)
    # At rho = 0.5 the stretch is k1/4 + k2/16 and the turn s/4.
    observed = model.distort([[100.0, 150.0]])[0] - (100.0, 50.0)
    assert np.hypot(*observed) == pytest.approx(100.0 * (1 + 0.03 / 4 + 0.01 / 16), rel=1e-12)
    assert np.arctan2(observed[1], observed[0]) == pytest.approx(np.pi / 2 + 0.05 / 4, rel=1e-12)
    np.testing.assert_array_equal(model.distort([[100.0, 50.0]]), [[100.0, 50.0]])


def test_radial_validity_range():
    barrel = RadialDistortion((0.0, 0.0), 100.0, k1=-0.2)
    assert barrel.max_radius_px == pytest.approx(100.0 / np.sqrt(0.6))
    assert RadialDistortion((0.0, 0.0), 100.0, k1=0.02, k2=0.01).max_radius_px == np.inf
    r_max = barrel.max_radius_px
    edge = r_max * (1 - 0.2 * (r_max / 100.0) ** 2)  # observed radius of the fold
    out = barrel.undistort([[0.99 * edge, 0.0], [1.01 * edge, 0.0], [np.nan, 0.0]])
    assert np.hypot(*out[0]) < r_max
    assert np.isnan(out[1:]).all()


def test_radial_rejects_bad_parameters():
    with pytest.raises(ValueError, match="radius_px"):
        RadialDistortion((0.0, 0.0), 0.0)
    with pytest.raises(ValueError, match="centre_px"):
        RadialDistortion((0.0, np.nan), 100.0)
    with pytest.raises(ValueError, match="k1"):
        RadialDistortion((0.0, 0.0), 100.0, k1=np.inf)
    with pytest.raises(ValueError, match=r"\(N, 2\)"):
        RadialDistortion((0.0, 0.0), 100.0).distort([1.0, 2.0])


# --- PolynomialDistortion and fit_distortion -----------------------------------------
def test_polynomial_fitted_to_radial_undistorts_the_image(rng, intensifier):
    corner = np.hypot(*(intensifier.distort([[0.0, 0.0]])[0]))
    assert 10 < corner < 20
    _, ideal = lattice(13, 40.0, (511.5, 511.5))
    model, report = fit_distortion(intensifier.distort(ideal), ideal)
    assert report.n_rejected == 0 and report.rms_residual_px < 0.01
    test = rng.uniform(-0.5, 1023.5, (20000, 2))
    assert rms(model.undistort(test) - intensifier.undistort(test)) <= 0.1
    # The Newton inverse converges to 1e-6 px.
    np.testing.assert_allclose(model.undistort(model.distort(test)), test, atol=1e-6, rtol=0)
    np.testing.assert_allclose(undistort_points(test, model), model.undistort(test))
    assert np.isnan(model.distort([[np.nan, 0.0]])).all() and np.isnan(model.undistort([[np.nan, 0.0]])).all()


def test_fit_rejects_bad_matches(rng, intensifier):
    _, ideal = lattice(10, 48.0, (511.5, 511.5))
    observed = intensifier.distort(ideal) + rng.normal(0.0, 0.05, ideal.shape)
    bad = [3, 200, 401]
    observed[bad] += [[12.0, -5.0], [0.0, 30.0], [-3.0, 2.0]]
    model, report = fit_distortion(observed, ideal, degree=5)
    assert report.n_rejected == 3 and not report.inliers[bad].any()
    assert report.n_used + report.n_rejected == len(ideal) == len(report.residuals_px)
    assert report.rms_residual_px < 0.1 and report.max_residual_px < 0.3
    test = rng.uniform(0.0, 1023.0, (5000, 2))
    assert rms(model.undistort(test) - intensifier.undistort(test)) < 0.05
    _, plain = fit_distortion(observed, ideal, degree=5, outlier_rounds=0)
    assert plain.n_rejected == 0 and plain.rms_residual_px > 5 * report.rms_residual_px


def test_fit_distortion_bad_input(rng):
    idx, ideal = lattice(5, 40.0, (200.0, 200.0))
    observed = ideal + 1.0
    with pytest.raises(ValueError, match="at least 42"):
        fit_distortion(observed[:30], ideal[:30], degree=5)
    with pytest.raises(ValueError, match="pair up"):
        fit_distortion(observed, ideal[:-1])
    with pytest.raises(ValueError, match=r"\(N, 2\)"):
        fit_distortion(observed.T, ideal.T)
    observed_nan = observed.copy()
    observed_nan[4, 0] = np.nan
    with pytest.raises(ValueError, match="finite"):
        fit_distortion(observed_nan, ideal)
    with pytest.raises(ValueError, match="degree"):
        fit_distortion(observed, ideal, degree=0)
    # Points on three lines cannot determine a degree-3 polynomial.
    rows = ideal[np.isin(idx[:, 1], [-3, 0, 3])]
    with pytest.raises(ValueError, match="do not determine"):
        fit_distortion(rows, rows, degree=3)
    with pytest.raises(ValueError, match="coefficients"):
        PolynomialDistortion(3, (0.0, 0.0), (1.0, 1.0), np.ones((2, 4, 4)))


# --- calibration from images ----------------------------------------------------------
def test_detect_beads_subpixel(rng):
    image, ideal = bead_plate_image((256, 192), 20.0, 5.0, noise_sigma=0.0, rotation_deg=7.0)
    for img, polarity in ((image, "dark"), (2.0 - image, "bright")):
        found = detect_beads(img, 3.0, 10.0, polarity)
        dist, _ = cKDTree(found).query(ideal)
        assert len(found) >= len(ideal) and dist.max() < 0.05
    assert len(detect_beads(image, 3.0, 10.0, "bright")) == 0  # the bright gaps are not round blobs
    assert detect_beads(np.ones((64, 64)), 3.0, 10.0).shape == (0, 2)


def test_match_grid_follows_strong_distortion(rng):
    strong = RadialDistortion.centred((1024, 1024), k1=0.06, k2=0.03, s=0.02)  # 66 px at the corners
    idx, ideal = lattice(14, 40.0, (511.5, 511.5))
    observed = strong.distort(ideal)
    inside = np.all((observed > 5) & (observed < 1018), axis=1)
    keep = inside & (rng.random(len(ideal)) > 0.03)  # 3% of the beads missed
    centre = (531.5, 531.5)  # mid-cell, where a stray blob lies nearest the centre
    spurious = np.vstack([centre, rng.uniform(0.0, 1023.0, (15, 2))])
    pts = np.vstack([observed[keep] + rng.normal(0.0, 0.1, (keep.sum(), 2)), spurious])
    matched, indices = match_grid(pts, centre_px=centre)
    true_idx = idx[keep]
    tree = cKDTree(pts[: keep.sum()])
    dist, which = tree.query(matched)
    assert dist.max() < 1e-9  # no spurious blob matched
    assert len(matched) >= 0.98 * keep.sum()
    offset = true_idx[which] - indices
    assert (offset == offset[0]).all()  # one consistent lattice: i along u, j along v


def test_match_grid_rejects_no_grid(rng):
    with pytest.raises(ValueError, match="no grid structure"):
        match_grid(rng.uniform(0.0, 1000.0, (300, 2)))
    with pytest.raises(ValueError, match="at least 9"):
        match_grid(np.array([[0.0, 0.0], [10.0, 0.0], [0.0, 10.0]]))
    with pytest.raises(ValueError, match="single line"):
        match_grid(np.column_stack([np.arange(20.0) * 10.0, np.zeros(20)]))
    with pytest.raises(ValueError, match="finite"):
        match_grid(np.full((20, 2), np.nan))


@pytest.mark.slow
def test_bead_plate_pipeline_recovers_the_truth(rng):
    size = (640, 480)
    truth = RadialDistortion((335.0, 228.0), 400.0, k1=0.025, s=0.006)  # 10 px + 2.4 px at the corners
    image, ideal = bead_plate_image(size, 24.0, 5.0, truth, noise_sigma=0.05, seed=3, rotation_deg=2.0)
    assert image.dtype == np.float32 and image.shape == (480, 640)
    model, report = calibrate_from_grid_image(image, 24.0, min_diameter_px=3.0, max_diameter_px=10.0)
    dist, _ = cKDTree(report.observed_uv).query(truth.distort(ideal))
    assert np.mean(dist < 1.0) >= 0.95
    assert report.n_matched <= report.n_detected
    assert report.fit.n_used + report.fit.n_rejected == report.n_matched
    assert report.fit.rms_residual_px < 0.2 and report.pitch_px == pytest.approx(24.0)
    lo, hi = report.observed_uv.min(axis=0), report.observed_uv.max(axis=0)
    error = undistortion_error_px(model, truth, rng.uniform(lo, hi, (5000, 2)))
    assert rms(error) <= 0.2
    # Without a calibration the error would be the distortion less its best similarity.
    identity = RadialDistortion((0.0, 0.0), 1.0)
    assert rms(undistortion_error_px(identity, truth, rng.uniform(lo, hi, (5000, 2)))) > 1.0


def line_straightness(image, pitch, exclude=4):
    """RMS and max residual of straight-line fits to the centres (darkness-weighted, row by row) of
    the dark vertical lines, away from the horizontal ones and from undefined pixels."""
    defined = np.isfinite(image)
    dark = np.clip(1.0 - np.where(defined, image, 1.0), 0.0, None)
    half = int(pitch // 4)
    columns, _ = find_peaks(dark.mean(axis=0), distance=pitch * 0.6, prominence=0.1)
    crossings, _ = find_peaks(dark.mean(axis=1), distance=pitch * 0.6, prominence=0.1)
    rows = np.arange(image.shape[0])
    clear = np.min(np.abs(rows[:, None] - crossings[None, :]), axis=1) > exclude
    residuals = []
    for u0 in columns[(columns > half) & (columns < image.shape[1] - half - 1)]:
        window = slice(u0 - half, u0 + half + 1)
        ok = clear & defined[:, window].all(axis=1)
        if ok.sum() < 50:
            continue
        weights = dark[ok, window]
        centres = weights @ np.arange(u0 - half, u0 + half + 1) / weights.sum(axis=1)
        line = np.polyfit(rows[ok], centres, 1)
        residuals.append(centres - np.polyval(line, rows[ok]))
    assert len(residuals) >= 8
    residuals = np.concatenate(residuals)
    return rms(residuals), float(np.abs(residuals).max())


@pytest.mark.slow
def test_undistort_image_straightens_a_line_grid():
    truth = RadialDistortion.centred((512, 512), k1=0.035, s=0.008)  # 12.7 px + 2.9 px at the corners
    observed = distort_image(line_grid_image((512, 512), 32.0, 3.0, noise_sigma=0.0), truth)
    assert np.isfinite(observed).all()  # pincushion: every observed pixel sees the ideal image
    # A grid of dark lines calibrates through its bright cells.
    model, report = calibrate_from_grid_image(observed, min_diameter_px=20.0, max_diameter_px=45.0, polarity="bright")
    assert report.n_matched >= 190 and report.pitch_px == pytest.approx(32.0, abs=0.2)
    corrected = undistort_image(observed, model)
    assert corrected.shape == observed.shape and corrected.dtype == observed.dtype
    assert np.isnan(corrected[0, 0]) and np.isfinite(corrected[256, 256])
    for img in (corrected, corrected.T):
        rms_px, max_px = line_straightness(img, 32.0)
        assert rms_px < 0.05 and max_px < 0.25
    assert line_straightness(observed, 32.0)[1] > 2.0  # the distorted lines are bent


def test_distort_then_undistort_image_round_trip(intensifier):
    model = RadialDistortion.centred((256, 256), k1=0.04, s=0.01)
    v, u = np.mgrid[0:256, 0:256]
    smooth = (np.sin(u / 9.0) * np.cos(v / 13.0)).astype(np.float32)
    back = undistort_image(distort_image(smooth, model, order=3), model, order=3)
    inner = np.hypot(u - 127.5, v - 127.5) < 110  # seen in the distorted image
    assert np.abs(back - smooth)[inner].max() < 0.01
    as_uint8 = distort_image(np.full((256, 256), 7, np.uint8), RadialDistortion.centred((256, 256), k1=-0.05))
    assert as_uint8.dtype == np.uint8 and as_uint8[0, 0] == 0 and as_uint8[128, 128] == 7
    assert distort_image(np.ones((256, 256)), RadialDistortion.centred((256, 256), k1=-0.05), fill=-1.0)[0, 0] == -1.0


def test_images_bad_input(intensifier):
    image, _ = bead_plate_image((100, 100), 20.0, 5.0, noise_sigma=0.0)
    nan_image = image.copy()
    nan_image[5, 5] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        detect_beads(nan_image)
    with pytest.raises(ValueError, match="NaN"):
        calibrate_from_grid_image(nan_image)
    with pytest.raises(ValueError, match="2D"):
        detect_beads(np.stack([image, image], axis=-1))
    with pytest.raises(ValueError, match="polarity"):
        detect_beads(image, polarity="black")
    with pytest.raises(ValueError, match="min_diameter_px"):
        detect_beads(image, 10.0, 5.0)
    with pytest.raises(ValueError, match="found only"):  # 25 beads cannot fit degree 5
        calibrate_from_grid_image(image, min_diameter_px=3.0, max_diameter_px=10.0)
    with pytest.raises(ValueError, match="found only"):
        calibrate_from_grid_image(np.ones((200, 200)))
    blobs = np.ones((512, 512), np.float32)
    for u, v in np.random.default_rng(1).uniform(10.0, 500.0, (200, 2)):
        blobs[int(v) - 2 : int(v) + 3, int(u) - 2 : int(u) + 3] = 0.5
    with pytest.raises(ValueError, match="no grid structure"):
        calibrate_from_grid_image(blobs, min_diameter_px=3.0, max_diameter_px=10.0)
    with pytest.raises(ValueError, match="order"):
        undistort_image(image, intensifier, order=2)
    with pytest.raises(ValueError, match="dtype"):
        undistort_image(image.astype(np.int64), intensifier)
    with pytest.raises(ValueError, match="2D"):
        distort_image(image[0], intensifier)
    with pytest.raises(ValueError, match="fill"):
        distort_image(image.astype(np.uint8), intensifier, fill=np.nan)
    with pytest.raises(ValueError, match="bead_diameter_px"):
        bead_plate_image((128, 128), 10.0, 12.0)


# --- remap tables: caching ---------------------------------
@pytest.fixture
def fresh_cache():
    remap_tables.cache_clear()
    yield
    remap_tables.cache_clear()


class CountingRadial(RadialDistortion):
    """A RadialDistortion that counts how many times its mappings run (a class attribute: instances are frozen)."""

    calls = 0

    def distort(self, uv_ideal):
        type(self).calls += 1
        return super().distort(uv_ideal)

    def undistort(self, uv_observed):
        type(self).calls += 1
        return super().undistort(uv_observed)


class DuckModel:
    """A model that is no frozen dataclass: its tables cannot be cached."""

    def __init__(self, inner):
        self.inner, self.calls = inner, 0

    def distort(self, uv):
        self.calls += 1
        return self.inner.distort(uv)


def fitted_polynomial(intensifier):
    _, ideal = lattice(13, 40.0, (511.5, 511.5))
    return fit_distortion(intensifier.distort(ideal), ideal)[0]


def test_remap_tables_are_cached_per_model_size_and_direction(fresh_cache):
    CountingRadial.calls = 0
    model = CountingRadial.centred((128, 96), k1=0.03, s=0.01)
    image = np.random.default_rng(0).random((96, 128)).astype(np.float32)
    first = undistort_image(image, model)
    computed = CountingRadial.calls
    assert computed > 0 and remap_tables.cache_info().misses == 1
    # The same model, or an equal one, reuses the tables: the model is not evaluated again.
    np.testing.assert_array_equal(undistort_image(image, model), first)
    np.testing.assert_array_equal(undistort_image(image, CountingRadial.centred((128, 96), k1=0.03, s=0.01)), first)
    maps = remap_tables(model, (128, 96))[0]
    assert CountingRadial.calls == computed
    assert remap_tables.cache_info().hits == 3 and remap_tables.cache_info().currsize == 1
    assert remap_tables(model, (128, 96))[0] is maps
    # Another size, direction or parameter value is another entry, with its own tables.
    others = [remap_tables(model, (96, 128)), remap_tables(model, (128, 96), "distort"),
              remap_tables(CountingRadial.centred((128, 96), k1=0.03 + 1e-9, s=0.01), (128, 96)),
              remap_tables(RadialDistortion.centred((128, 96), k1=0.03, s=0.01), (128, 96))]  # another type
    assert CountingRadial.calls > computed and remap_tables.cache_info().currsize == 5
    assert others[0][0].shape == (128, 96, 2)
    assert not np.array_equal(others[1][0], maps) and not np.array_equal(others[2][0], maps)
    assert others[3][0] is not maps and np.array_equal(others[3][0], maps)  # the same maps, not the same entry
    # At most 8 entries are kept.
    for k in range(10):
        remap_tables(RadialDistortion.centred((32, 32), k1=0.01 * k), (32, 32))
    assert remap_tables.cache_info().currsize == 8


def test_remap_tables_key_polynomials_by_their_coefficients(intensifier, fresh_cache):
    model = fitted_polynomial(intensifier)
    twin = PolynomialDistortion(model.degree, model.centre_px, model.half_size_px, model.coefficients.copy())
    assert twin is not model and twin != model  # identity equality (eq=False): the key is built from the parameters
    maps = remap_tables(model, (256, 256))[0]
    assert remap_tables(twin, (256, 256))[0] is maps
    coefficients = model.coefficients.copy()
    coefficients[0, 0, 0] += 0.5
    shifted = PolynomialDistortion(model.degree, model.centre_px, model.half_size_px, coefficients)
    other = remap_tables(shifted, (256, 256))[0]
    assert remap_tables.cache_info().currsize == 2
    inner = ~remap_tables(shifted, (256, 256))[1] & ~remap_tables(model, (256, 256))[1]
    assert np.abs(other - maps)[inner].max() > 0.1


def test_remap_tables_of_uncacheable_models(intensifier, fresh_cache):
    duck = DuckModel(intensifier)
    image = np.random.default_rng(1).random((64, 80)).astype(np.float32)
    first = undistort_image(image, duck)
    calls = duck.calls
    np.testing.assert_array_equal(undistort_image(image, duck), first)
    assert duck.calls == 2 * calls and remap_tables.cache_info().currsize == 0  # recomputed, not cached
    np.testing.assert_array_equal(first, undistort_image(image, intensifier))


def test_remap_tables_bad_input(intensifier):
    with pytest.raises(ValueError, match="direction"):
        remap_tables(intensifier, (64, 64), "inverse")
    with pytest.raises(ValueError, match="image_size_px"):
        remap_tables(intensifier, (64.5, 64))
    with pytest.raises(AttributeError):
        remap_tables(DuckModel(intensifier), (64, 64), "distort")  # no undistort


@pytest.mark.parametrize("degree", [1, 3, 5, 7])
def test_polynomial_evaluation_matches_polyval2d(rng, degree):
    i, j = np.indices((degree + 1, degree + 1))
    coefficients = rng.normal(0.0, 10.0, (2, degree + 1, degree + 1)) * (i + j <= degree)
    model = PolynomialDistortion(degree, (100.0, 50.0), (80.0, 40.0), coefficients)
    pts = rng.uniform(-50.0, 250.0, (1000, 2))
    xy = (pts - (100.0, 50.0)) / (80.0, 40.0)
    expected = np.column_stack([npoly.polyval2d(xy[:, 0], xy[:, 1], c) for c in coefficients])
    np.testing.assert_allclose(model.undistort(pts), expected, rtol=1e-12, atol=1e-9)
