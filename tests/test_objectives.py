"""Tests of drrreg.objectives and drrreg.targets: each objective on anti-aliased synthetic silhouettes and DRRs."""

import math

import numpy as np
import pytest

from drrreg import features as F
from drrreg import objectives as O
from drrreg import similarity
from drrreg.errors import InputError
from drrreg.render import KINDS
from drrreg.targets import make_target

SIZE = (128, 120)  # width, height
CX, CY, A, B, THETA = 60.3, 62.8, 34.0, 19.0, 20.0  # target ellipse: centre, semi-axes (px), angle (deg)
COVERAGE_OBJECTIVES = [n for n, o in O.OBJECTIVES.items() if o.render_kind == "coverage"]
INTENSITY_OBJECTIVES = [n for n, o in O.OBJECTIVES.items() if o.render_kind == "path_length"]
# correlations: 0 at a perfect match, 2 at the wrong polarity (mutual information is neither)
CORRELATION_OBJECTIVES = [n for n in INTENSITY_OBJECTIVES if n != "mutual_information"]


# --------------------------------------------------------------------------
# synthetic renders
# --------------------------------------------------------------------------
def _ellipse_coords(size, ss, cx, cy, theta):
    w, h = size
    v, u = np.mgrid[0:h * ss, 0:w * ss].astype(float)
    u = (u + 0.5) / ss - 0.5 - cx
    v = (v + 0.5) / ss - 0.5 - cy
    t = math.radians(theta)
    return math.cos(t) * u + math.sin(t) * v, -math.sin(t) * u + math.cos(t) * v


def _block(fine, size, ss):
    w, h = size
    return fine.reshape(h, ss, w, ss).mean(axis=(1, 3)).astype(np.float32)


def ellipse_coverage(du=0.0, dv=0.0, dtheta=0.0, scale=1.0, size=SIZE, ss=4, cx=CX, cy=CY, a=A, b=B):
    """Coverage of the target ellipse moved by (du, dv), turned by dtheta (deg), scaled; 4x4 supersampled."""
    x, y = _ellipse_coords(size, ss, cx + du, cy + dv, THETA + dtheta)
    return _block(((x / (a * scale)) ** 2 + (y / (b * scale)) ** 2 <= 1).astype(float), size, ss)


def ellipsoid_path_length(du=0.0, dv=0.0, size=SIZE, depth_mm=30.0):
    """Path length (mm) through an ellipsoid whose silhouette is the target ellipse, 2x2 supersampled."""
    x, y = _ellipse_coords(size, 2, CX + du, CY + dv, THETA)
    r2 = (x / A) ** 2 + (y / B) ** 2
    return _block(depth_mm * np.sqrt(np.clip(1 - r2, 0, None)), size, 2)


def ellipse_outline(n=400):
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    x, y = A * np.cos(t), B * np.sin(t)
    th = math.radians(THETA)
    return np.column_stack([CX + math.cos(th) * x - math.sin(th) * y, CY + math.sin(th) * x + math.cos(th) * y])


@pytest.fixture(scope="module")
def truth():
    return ellipse_coverage()


@pytest.fixture(scope="module", params=["outline", "soft_mask", "bool_mask"])
def target(request, truth):
    if request.param == "outline":
        return make_target(SIZE, outline=ellipse_outline())
    if request.param == "soft_mask":
        return make_target(SIZE, mask=truth)
    return make_target(SIZE, mask=truth >= 0.5)


@pytest.fixture(scope="module")
def outline_target():
    return make_target(SIZE, outline=ellipse_outline())


SWEEPS = {
    "shift_u": [dict(du=d) for d in (0, 1, 2, 4, 8, 16)],
    "shift_v": [dict(dv=-d) for d in (0, 1, 2, 4, 8, 16)],
    "rotate": [dict(dtheta=d) for d in (0, 3, 6, 12, 24, 48)],
    "shrink": [dict(scale=s) for s in (1, 0.96, 0.92, 0.85, 0.7, 0.5)],
    "enlarge": [dict(scale=s) for s in (1, 1.04, 1.08, 1.15, 1.3)],
}


def _expected_flat(name, sweep):
    # thesis eq. 10 ignores area outside the target; the thesis's inertia terms ignore translation
    return (name == "area" and sweep == "enlarge")


@pytest.mark.parametrize("sweep", list(SWEEPS))
@pytest.mark.parametrize("name", COVERAGE_OBJECTIVES)
def test_coverage_objective_grows_away_from_truth(name, sweep, target):
    fn = O.OBJECTIVES[name]
    values = [fn(target, ellipse_coverage(**kw)) for kw in SWEEPS[sweep]]
    assert all(np.isfinite(values))
    at_truth = values[0]
    small = {"distance": 0.1, "symmetric_distance": 0.2, "area": 5e-4, "iou": 0.03, "dice": 0.015, "inertia": 2e-3}
    assert at_truth < small[name], (name, at_truth)
    if _expected_flat(name, sweep):
        assert max(values) < small[name]
        return
    assert np.all(np.diff(values) > 0), (name, sweep, values)
    assert values[-1] > 10 * max(at_truth, small[name] / 10)


def test_area_thesis_form_and_normalisation(outline_target):
    t = outline_target
    cov = ellipse_coverage(du=6)
    inter = float(np.minimum(cov, t.coverage).sum())
    assert O.area(t, cov, normalise=False) == pytest.approx((inter - t.area_px) ** 2)
    assert O.area(t, cov) == pytest.approx(((inter - t.area_px) / t.area_px) ** 2)
    # scale free: the same relative motion of a twice larger image gives the same normalised value
    big_size = (SIZE[0] * 2, SIZE[1] * 2)
    big_t = make_target(big_size, mask=ellipse_coverage(size=big_size, cx=2 * CX + 0.5, cy=2 * CY + 0.5, a=2 * A, b=2 * B))
    big_cov = ellipse_coverage(du=12, size=big_size, cx=2 * CX + 0.5, cy=2 * CY + 0.5, a=2 * A, b=2 * B)
    assert O.area(big_t, big_cov) == pytest.approx(O.area(t, cov), rel=0.1)


def test_distance_is_thesis_equation_11(outline_target):
    t = outline_target
    cov = ellipse_coverage(du=3.0, dtheta=5)
    pts = F.outline_from_mask(cov)
    dense = F.resample_polyline(ellipse_outline(), 0.05)
    d2 = np.min(((pts[:, None, :] - dense[None, :, :]) ** 2).sum(axis=2), axis=1)
    assert O.distance(t, cov) == pytest.approx(d2.mean(), rel=0.02)
    # a shift by 3 px moves every outline point at most 3 px from the target outline
    assert 1 < O.distance(t, ellipse_coverage(du=3.0)) < 9.05


def test_symmetric_distance_sees_a_too_small_silhouette(outline_target):
    t = outline_target
    cov = ellipse_coverage(scale=0.6)
    one_way = O.distance(t, cov)
    assert O.symmetric_distance(t, cov) > one_way + 1


def test_iou_dice_values(outline_target):
    t = outline_target
    cov = ellipse_coverage(du=10)
    inter = np.minimum(cov, t.coverage).sum()
    union = np.maximum(cov, t.coverage).sum()
    assert O.iou_loss(t, cov) == pytest.approx(1 - inter / union, rel=1e-5)
    assert O.dice_loss(t, cov) == pytest.approx(1 - 2 * inter / (cov.sum() + t.coverage.sum()), rel=1e-5)
    # bool render accepted
    assert O.iou_loss(t, cov >= 0.5) == pytest.approx(O.iou_loss(t, cov), abs=0.02)


# --------------------------------------------------------------------------
# inertia
# --------------------------------------------------------------------------
def _lattice_rectangle(a=6, b=3):
    pts = {(x, s * b) for x in range(-a, a + 1) for s in (-1, 1)} | {(s * a, y) for y in range(-b, b + 1) for s in (-1, 1)}
    return np.array(sorted(pts), float)


def test_inertia_terms_match_hand_computation():
    pts = _lattice_rectangle()
    ref = F.inertia(pts)
    # scaled by s: the same number of points, so the thesis's sums scale by s^2
    s = 1.5
    lam, nu = O.inertia_terms(ref, F.inertia(s * pts))
    assert lam == pytest.approx(2 * (s**2 - 1) ** 2) and nu == pytest.approx(0, abs=1e-12)
    # turned by theta: eigenvalues unchanged; (vRef1 . v2)^2 + (vRef2 . v1)^2 = 2 sin^2 theta
    t = math.radians(30)
    R = np.array([[math.cos(t), -math.sin(t)], [math.sin(t), math.cos(t)]])
    lam, nu = O.inertia_terms(ref, F.inertia(pts @ R.T + [3, 4]))
    assert lam == pytest.approx(0, abs=1e-12) and nu == pytest.approx(2 * math.sin(t) ** 2)
    # eigenvalues of the rectangle's boundary points, by hand
    a, b = 6, 3
    assert np.allclose(ref[0], [2 * a * (a + 1) * (2 * a + 1) / 3 + 2 * (2 * b - 1) * a**2,
                                2 * b * (b + 1) * (2 * b + 1) / 3 + 2 * (2 * a - 1) * b**2])


def test_inertia_objective_terms(outline_target):
    t = outline_target
    ref_vals = t.inertia[0]
    # a translation only moves the centroid: J = |dc|^2 / lambdaRef1 (plus the rendering error)
    j = O.inertia(t, ellipse_coverage(du=5))
    assert j == pytest.approx(25 / ref_vals[0], rel=0.05)
    assert O.inertia(t, ellipse_coverage(du=5), centroid_weight=0) < 2e-3
    # a rotation: nu_T = 2 sin^2(dtheta)
    assert O.inertia(t, ellipse_coverage(dtheta=20), centroid_weight=0) == pytest.approx(
        2 * math.sin(math.radians(20)) ** 2, rel=0.05)
    # a scaling by s: the length-normalised moments scale by s^2
    assert O.inertia(t, ellipse_coverage(scale=1.2)) == pytest.approx(2 * (1.44 - 1) ** 2, rel=0.05)


# --------------------------------------------------------------------------
# penalties: empty and out-of-view silhouettes
# --------------------------------------------------------------------------
def _in_view_max(target, name):
    fn = O.OBJECTIVES[name]
    return max(fn(target, ellipse_coverage(**kw)) for sweep in SWEEPS.values() for kw in sweep)


@pytest.mark.parametrize("name", COVERAGE_OBJECTIVES)
def test_penalties_exceed_in_view_values_and_lead_back(name, outline_target):
    t, fn = outline_target, O.OBJECTIVES[name]
    in_view = _in_view_max(t, name)
    empty = fn(t, np.zeros((SIZE[1], SIZE[0]), np.float32))
    assert np.isfinite(empty) and empty > in_view
    assert fn(t, np.zeros((SIZE[1], SIZE[0]), bool)) == empty
    # leaving the view on the left, more and more, then entirely (an empty image)
    out = [fn(t, ellipse_coverage(du=-d)) for d in (40, 60, 80, 100)]
    assert all(np.isfinite(out)) and min(out) > in_view
    assert np.all(np.diff(out) >= 0) and out[-1] > out[0]  # the penalty falls as the silhouette comes back
    assert out[-1] <= empty
    # far away in the view (no overlap): in-view value, below any penalty
    far = fn(t, ellipse_coverage(du=-25, dv=30, scale=0.5))
    assert np.isfinite(far) and far < min(out)


def test_open_sides_follow_the_target():
    # a bone running out of the bottom of the image
    size = (100, 90)
    cov = ellipse_coverage(size=size, cx=50, cy=80, a=20, b=35, dtheta=70)
    t = make_target(size, mask=cov)
    assert t.open_sides == frozenset({"bottom"})
    moved = ellipse_coverage(du=2, size=size, cx=50, cy=80, a=20, b=35, dtheta=70)
    for name in COVERAGE_OBJECTIVES:
        fn = O.OBJECTIVES[name]
        at, off = fn(t, cov), fn(t, moved)
        assert at < off < 50, name  # no penalty for crossing an open side
    # the artificial outline along the border is not part of the target outline
    assert t.tree.data[:, 1].max() <= size[1] - 1
    # crossing a closed side is still penalised
    left = ellipse_coverage(du=-45, size=size, cx=50, cy=80, a=20, b=35, dtheta=70)
    assert O.iou_loss(t, left) >= 2 * 1.0


# --------------------------------------------------------------------------
# intensity objectives
# --------------------------------------------------------------------------
@pytest.fixture(scope="module")
def drr():
    return ellipsoid_path_length()


@pytest.mark.parametrize("polarity, image_of", [
    ("dark", lambda pl: 1000.0 - 5.0 * pl),
    ("bright", lambda pl: 20.0 + 3.0 * pl),
])
@pytest.mark.parametrize("name", CORRELATION_OBJECTIVES)
def test_intensity_objectives(name, polarity, image_of, drr):
    fn = O.OBJECTIVES[name]
    t = make_target(SIZE, image=image_of(drr), polarity=polarity)
    values = [fn(t, ellipsoid_path_length(du=d)) for d in (0, 1, 2, 4, 8, 16)]
    assert values[0] < 1e-5
    assert np.all(np.diff(values) > 0), values
    assert all(0 <= v <= 2 for v in values)
    # the wrong polarity anti-correlates
    other = "bright" if polarity == "dark" else "dark"
    assert fn(make_target(SIZE, image=image_of(drr), polarity=other), drr) > 1.99
    # empty render: finite penalty above any loss
    assert fn(t, np.zeros_like(drr)) > 2


@pytest.mark.parametrize("image_of", [lambda pl: 1000.0 - 5.0 * pl, lambda pl: 4000.0 * np.exp(-0.02 * pl),
                                      lambda pl: np.sqrt(1.0 + pl)])
def test_mutual_information_needs_no_linear_relation(image_of, drr):
    t = make_target(SIZE, image=image_of(drr), polarity="dark")
    values = [O.mutual_information(t, ellipsoid_path_length(du=d)) for d in (0, 1, 2, 4, 8, 16)]
    assert np.all(np.diff(values) > 0), values     # lowest at the truth, whatever the grey-level map
    assert all(0 <= v <= 1 for v in values)
    assert O.mutual_information(t, np.zeros_like(drr)) > 2


def test_local_ncc_ignores_a_smooth_background_that_spoils_ncc(drr):
    v, u = np.mgrid[:SIZE[1], :SIZE[0]]
    image = 1000.0 - 5.0 * drr + 3000.0 * ((u - SIZE[0] / 2) / SIZE[0]) ** 2   # a soft-tissue-like bowl
    t = make_target(SIZE, image=image, polarity="dark")
    assert O.local_ncc(t, drr, patch_px=9) < 0.1 < 0.5 < O.ncc(t, drr)
    assert O.local_ncc(t, drr, patch_px=9) < O.local_ncc(t, ellipsoid_path_length(du=2), patch_px=9)


def test_ncc_of_attenuation_image_is_small(drr):
    image = 4000.0 * np.exp(-0.02 * drr)  # raw fluoroscopy: dark bone
    t = make_target(SIZE, image=image, polarity="dark")
    assert O.ncc(t, drr) < 0.02
    assert O.ncc(t, drr) < O.ncc(t, ellipsoid_path_length(du=3))
    assert O.gradient_correlation(t, drr) < 0.05


@pytest.mark.parametrize("name", INTENSITY_OBJECTIVES)
def test_roi_restricts_the_comparison(name, drr):
    fn = O.OBJECTIVES[name]
    image = 1000.0 - 5.0 * drr
    spoilt = image.copy()
    spoilt[:, 110:] = np.random.default_rng(0).normal(1000, 200, spoilt[:, 110:].shape)
    box = (0, 0, 105, SIZE[1] - 1)  # u_min, v_min, u_max, v_max: columns 0..105
    roi_mask = np.zeros((SIZE[1], SIZE[0]), bool)
    roi_mask[:, :106] = True
    clean = fn(make_target(SIZE, image=image, roi=box), drr)
    assert clean < (1e-5 if name in CORRELATION_OBJECTIVES else 0.3)
    for roi in (box, roi_mask):
        t = make_target(SIZE, image=spoilt, roi=roi)
        assert fn(t, drr) == pytest.approx(clean, abs=1e-9)
    if name != "local_ncc":  # it weights patches by the DRR's structure: noise where the DRR is flat is ignored anyway
        assert fn(make_target(SIZE, image=spoilt), drr) > clean + 1e-3
    # the render outside the ROI is ignored too
    changed = drr.copy()
    changed[:, 115:] = 7.0
    t = make_target(SIZE, image=image, roi=box)
    assert fn(t, changed) == pytest.approx(fn(t, drr), abs=1e-9)


def test_intensity_penalty_with_a_silhouette_target(drr, truth):
    t = make_target(SIZE, mask=truth, image=1000.0 - 5.0 * drr)
    assert t.open_sides == frozenset()
    leaving = ellipsoid_path_length(du=-45)
    for name in INTENSITY_OBJECTIVES:
        fn = O.OBJECTIVES[name]
        bound = fn.bound(t, **fn.options)
        assert fn(t, leaving) > bound * O.PENALTY_OFFSET
        assert fn(t, ellipsoid_path_length(du=-20)) < bound


# --------------------------------------------------------------------------
# pyramid
# --------------------------------------------------------------------------
def test_downsampled_target_is_consistent(drr):
    t = make_target(SIZE, outline=ellipse_outline(), image=1000.0 - 5.0 * drr, roi=(10, 10, 117, 109))
    f = 2
    c = t.downsampled(f)
    assert c.image_size_px == (64, 60)
    assert c.coverage.shape == (60, 64) and c.image.shape == (60, 64) and c.roi.shape == (60, 64)
    assert c.area_px == pytest.approx(t.area_px / f**2, rel=1e-6)
    assert np.allclose(c.contours[0], (t.contours[0] + 0.5) / f - 0.5)
    assert np.allclose(c.inertia[0], t.inertia[0] / f**2, rtol=1e-6)
    assert t.downsampled(1) is t
    # a coarse render of the truth matches; the coarse distance of a shift is about (shift / f)^2
    coarse_truth = F.downsample_image(ellipse_coverage(ss=8), f)
    assert O.distance(c, coarse_truth) < 0.05
    assert O.iou_loss(c, coarse_truth) < 0.05
    fine_d = O.distance(t, ellipse_coverage(du=6))
    coarse_d = O.distance(c, F.downsample_image(ellipse_coverage(du=6, ss=8), f))
    assert coarse_d == pytest.approx(fine_d / f**2, rel=0.2)
    assert O.ncc(c, F.downsample_image(drr, f)) < 1e-3
    # odd sizes crop like fluoroscope.downsampled
    odd = make_target((101, 77), mask=ellipse_coverage(size=(101, 77), cx=50, cy=38, a=20, b=12))
    assert odd.downsampled(3).image_size_px == (33, 25)
    assert odd.downsampled(3).coverage.shape == (25, 33)
    with pytest.raises(ValueError):
        t.downsampled(0)


# --------------------------------------------------------------------------
# evaluate and the registry
# --------------------------------------------------------------------------
PUBLIC = {"iou": "iou_loss", "dice": "dice_loss"}  # objective name -> public function, where they differ


def test_registry_records_are_consistent():
    assert set(O.OBJECTIVES) == {"distance", "symmetric_distance", "contour_distance", "area", "iou", "dice",
                                 "inertia", "contour_area", "contour_iou", "contour_inertia", "ncc",
                                 "gradient_correlation", "local_ncc", "mutual_information"}
    for name, o in O.OBJECTIVES.items():
        assert o.name == name
        assert getattr(O, PUBLIC.get(name, name)) is o.function
        assert o.render_kind in O.RENDER_KINDS
        assert o.needs == ("image" if o.render_kind == "path_length" else "silhouette")
    assert {o.render_kind for o in O.OBJECTIVES.values()} == set(O.RENDER_KINDS)
    # images come from the renderer; contours and outlines from drrreg.contour
    assert set(O.RENDER_KINDS) - {"contour", "outline"} <= set(KINDS)
    assert O.OBJECTIVES["contour_iou"].render_kind == "outline"
    assert O.OBJECTIVES["ncc"].render_kind == "path_length" and O.OBJECTIVES["distance"].render_kind == "coverage"
    assert O.OBJECTIVES["contour_distance"].render_kind == "contour"
    assert O.OBJECTIVES["area"].options == {"normalise": True}
    assert O.OBJECTIVES["distance"].options == {"loss": "squared", "scale_px": 3.0}
    assert O.OBJECTIVES["iou"].options == {}


def _gradient_loss(image, path_length):
    """1 - GC by scipy's Sobel (the 'mirror' border is OpenCV's BORDER_REFLECT_101)."""
    from scipy import ndimage

    corr = [np.corrcoef(ndimage.sobel(image.astype(np.float64), axis=a, mode="mirror").ravel(),
                        ndimage.sobel(-path_length.astype(np.float64), axis=a, mode="mirror").ravel())[0, 1]
            for a in (1, 0)]
    return 1 - np.mean(corr)


@pytest.fixture(scope="module")
def penalty_cases(truth, drr, square_target):
    """Render kind -> (target, renders inside the view, empty render, a render leaving the view, its u)."""
    ellipse = make_target(SIZE, outline=ellipse_outline())
    coverage_out = ellipse_coverage(du=-45)
    image = 1000.0 - 5.0 * drr
    grey = make_target(SIZE, mask=truth, image=image)
    path_out = ellipsoid_path_length(du=-45)
    square = square_outline(16.0, 16.0, 32.0)
    return {
        "coverage": (ellipse, [ellipse_coverage(**kw) for s in SWEEPS.values() for kw in s],
                     np.zeros_like(truth), coverage_out,
                     lambda name: 1 - np.minimum(coverage_out, ellipse.coverage).sum() / ellipse.area_px),
        "path_length": (grey, [ellipsoid_path_length(du=d) for d in (0, 2, 8, -20)], np.zeros_like(drr), path_out,
                        lambda name: {
                            "ncc": lambda: (1 - np.corrcoef(image.ravel(), -path_out.ravel())[0, 1]) / 2,
                            "gradient_correlation": lambda: _gradient_loss(image, path_out) / 2,
                            # the similarity measures have their own tests against hand-made images
                            "local_ncc": lambda: (1 - similarity.local_ncc(image, -path_out, 15.0)) / 2,
                            "mutual_information": lambda: 2 - similarity.mutual_information(image, path_out),
                        }[name]()),
        "outline": (square_target, [square_outline(16.0 + d, 16.0 - d / 2, 32.0 * s) for d in (0, 0.5, 3)
                                    for s in (0.8, 1, 1.1)], np.zeros((0, 2, 2)),
                    square_outline(-10.0, 16.0, 32.0), lambda name: 1 - 6 * 32 / 1024),  # overlap 6 x 32 px
        "contour": (square_target, [square + [d, -d] for d in (0, 0.5, 3, 10)], np.zeros((0, 2, 2)), None, None),
    }


@pytest.mark.parametrize("name", list(O.OBJECTIVES))
def test_every_objective_is_penalised_alike(name, penalty_cases):
    objective = O.OBJECTIVES[name]
    target, in_view, empty, leaving, u_of = penalty_cases[objective.render_kind]
    bound = objective.bound(target, **objective.options)
    assert math.isfinite(bound) and bound > 0
    values = [objective.function(target, r) for r in in_view]
    assert all(0 <= v < bound for v in values), (bound, values)
    assert objective(target, empty) == objective.function(target, empty) == bound * (O.PENALTY_OFFSET + 1)
    if leaving is not None:
        u = u_of(name)
        assert 0 < u < 1
        assert objective(target, leaving) == pytest.approx(bound * (O.PENALTY_OFFSET + u), rel=1e-6)


def test_objective_options_are_checked(outline_target, truth):
    with pytest.raises(ValueError, match="no option.*'normalize'.*its options: normalise"):
        O.OBJECTIVES["area"](outline_target, truth, normalize=False)
    with pytest.raises(ValueError, match="'iou' has no option.*its options: none"):
        O.evaluate({"iou": 1.0}, {"A": outline_target}, {"A": {"coverage": truth}}, {"iou": {"loss": "huber"}})


def test_evaluate_weights_terms_and_views(drr, truth):
    t = make_target(SIZE, mask=truth, image=1000.0 - 5.0 * drr)
    targets = {"A": t, "B": t}
    renders = {"A": {"coverage": ellipse_coverage(du=2), "path_length": ellipsoid_path_length(du=2)},
               "B": {"coverage": ellipse_coverage(dtheta=5), "path_length": drr}}
    weights = {"distance": 2.0, "iou": 0.5, "ncc": 3.0, "dice": 0.0}
    total, per = O.evaluate(weights, targets, renders)
    assert set(per) == {"distance", "iou", "ncc"} and set(per["distance"]) == {"A", "B"}
    assert per["distance"]["A"] == O.distance(t, renders["A"]["coverage"])
    assert per["ncc"]["B"] == O.ncc(t, drr)
    expected = sum(weights[n] * v for n, views in per.items() for v in views.values())
    assert total == pytest.approx(expected)
    total2, per2 = O.evaluate({"area": 1.0}, targets, renders, options={"area": {"normalise": False}})
    assert per2["area"]["A"] == O.area(t, renders["A"]["coverage"], normalise=False)
    with pytest.raises(ValueError, match="known objectives: .*distance"):
        O.evaluate({"distanse": 1.0}, targets, renders)
    with pytest.raises(ValueError, match="lacks 'path_length'"):
        O.evaluate({"ncc": 1.0}, targets, {"A": {"coverage": truth}, "B": {"coverage": truth}})
    with pytest.raises(ValueError, match="no render for view 'B'"):
        O.evaluate({"iou": 1.0}, targets, {"A": renders["A"]})
    with pytest.raises(ValueError, match="finite"):
        O.evaluate({"iou": float("nan")}, targets, renders)


# --------------------------------------------------------------------------
# bad inputs
# --------------------------------------------------------------------------
def test_bad_inputs_raise_clear_errors(truth, drr):
    t = make_target(SIZE, mask=truth)
    with pytest.raises(ValueError, match=r"shape \(120, 128\) is expected"):
        O.distance(t, np.zeros((64, 64)))
    with pytest.raises(ValueError, match="transposed"):
        O.iou_loss(t, np.zeros((128, 120)))
    with pytest.raises(ValueError, match="expected"):
        make_target((100, 100), mask=truth)
    with pytest.raises(ValueError, match="transposed"):
        make_target((120, 128), mask=truth)
    with pytest.raises(ValueError, match="NaN"):
        O.distance(t, np.full(truth.shape, np.nan, np.float32))
    with pytest.raises(ValueError, match="polarity"):
        make_target(SIZE, image=drr, polarity="white")
    with pytest.raises(ValueError, match="empty"):
        make_target(SIZE, mask=np.zeros_like(truth))
    with pytest.raises(ValueError, match="empty"):
        make_target(SIZE, outline=[(500, 500), (600, 500), (600, 600)])
    with pytest.raises(ValueError, match="needs a mask"):
        make_target(SIZE)
    with pytest.raises(ValueError, match="needs a target mask or outline"):
        O.distance(make_target(SIZE, image=drr), truth)
    with pytest.raises(ValueError, match="needs a target grey image"):
        O.ncc(t, drr)
    with pytest.raises(ValueError, match="constant"):
        O.ncc(make_target(SIZE, image=np.ones_like(drr)), drr)
    with pytest.raises(ValueError, match="no pixel"):
        make_target(SIZE, image=drr, roi=(500, 500, 600, 600))
    with pytest.raises(ValueError, match="open_sides"):
        make_target(SIZE, mask=truth, open_sides=["up"])


def test_sides_the_roi_reaches_are_open():
    # A segmentation that stops 3 px short of the border its ROI reaches: the bone goes on there.
    bone = np.zeros((64, 64), bool)
    bone[20:, 25:40] = True
    seg = bone.copy()
    seg[-3:] = False
    roi = np.zeros((64, 64), bool)
    roi[10:, 15:50] = True
    image = np.where(bone, 0.3, 1.0).astype(np.float32)
    path = np.where(bone, 20.0, 0.0).astype(np.float32)
    closed = make_target((64, 64), mask=seg, image=image)
    assert O.distance(closed, bone.astype(np.float32)) > 1000  # a penalty: the render leaves the view
    t = make_target((64, 64), mask=seg, image=image, roi=roi)
    assert "bottom" in t.open_sides
    assert O.distance(t, bone.astype(np.float32)) < 1.0
    assert O.gradient_correlation(t, path) < 0.1


# --------------------------------------------------------------------------
# exact-outline objectives
# --------------------------------------------------------------------------
def square_outline(lo_u, lo_v, side, pieces=8):
    """A counterclockwise square (silhouette on the left) as edges of side / pieces px."""
    corners = np.array([[lo_u, lo_v], [lo_u + side, lo_v], [lo_u + side, lo_v + side], [lo_u, lo_v + side]])
    pts = np.concatenate([np.linspace(corners[i], corners[(i + 1) % 4], pieces + 1)[:-1] for i in range(4)])
    return np.stack([pts, np.roll(pts, -1, axis=0)], axis=1)


@pytest.fixture(scope="module")
def square_target():
    return make_target((64, 64), outline=square_outline(16.0, 16.0, 32.0)[:, 0])


@pytest.mark.parametrize("du, dv", [(0.0, 0.0), (0.3, 0.0), (2.5, -1.25), (40.0, 0.0)])
def test_contour_overlaps_are_exact(square_target, du, dv):
    render = square_outline(16.0 + du, 16.0 + dv, 32.0)
    inter = max(32.0 - abs(du), 0) * max(32.0 - abs(dv), 0)
    if du < 40:  # to within the 1e-7 px generic shift of the overlap test (see _outline_overlap)
        assert O.contour_iou(square_target, render) == pytest.approx(1 - inter / (2048 - inter), abs=1e-6)
        assert O.contour_area(square_target, render) == pytest.approx(((inter - 1024) / 1024) ** 2, abs=1e-6)
        assert O.contour_area(square_target, render, normalise=False) == pytest.approx((inter - 1024) ** 2, abs=0.1)
    else:  # outside the image: the penalty, above every value in view
        assert O.contour_iou(square_target, render) >= O.PENALTY_OFFSET


def test_contour_inertia_is_zero_only_for_the_same_outline():
    rectangle = np.concatenate([square_outline(16.0, 16.0, 16.0), square_outline(32.0, 16.0, 16.0)])
    inner = np.all(np.isclose(rectangle[:, :, 0], 32.0), axis=1)  # the shared side, run both ways: drop it
    rectangle = rectangle[~inner]
    target = make_target((64, 64), outline=np.array([[16, 16], [48, 16], [48, 32], [16, 32]], float))
    assert O.contour_inertia(target, rectangle) == pytest.approx(0.0, abs=1e-12)
    shifted = rectangle + [0.5, 0.0]
    assert O.contour_inertia(target, shifted) > 0
    assert O.contour_inertia(target, shifted, centroid_weight=0.0) == pytest.approx(0.0, abs=1e-12)
    assert O.contour_inertia(target, rectangle * 1.02) > 0  # larger


def test_contour_objectives_refuse_open_targets_and_bad_renders(square_target):
    mask = np.zeros((64, 64), bool)
    mask[10:, 20:40] = True  # runs out of the bottom of the image
    with pytest.raises(ValueError, match="touches the image's bottom side"):
        O.contour_iou(make_target((64, 64), mask=mask), square_outline(20.0, 20.0, 10.0))
    with pytest.raises(ValueError, match="shape"):
        O.contour_iou(square_target, np.zeros((5, 2)))
    with pytest.raises(ValueError, match="NaN"):
        O.contour_iou(square_target, np.full((4, 2, 2), np.nan))
    empty = np.zeros((0, 2, 2))
    assert O.contour_iou(square_target, empty) == pytest.approx(O.PENALTY_OFFSET + 1.0)
    assert O.contour_inertia(square_target, empty) > O.contour_inertia(square_target, square_outline(20, 20, 20))


def test_contour_distance_is_exact_beside_long_edges_and_crowded_pieces():
    # A point 0.02 px from the middle of a 20 px edge, with short edges 0.4 px away: the short edges'
    # middles are nearer than the long edge's nearest piece's middle, but the long edge is nearer.
    target = make_target((64, 64), outline=np.array([[30.0, 20.0], [30.0, 40.0], [50.0, 40.0], [50.0, 20.0]]))
    long_edge = np.array([[[30.02, 10.0], [30.02, 50.0]]])
    crowd = np.array([[[29.6, 29.0 + k * 0.5], [29.6, 29.5 + k * 0.5]] for k in range(4)])
    far = np.array([[[50.0, 10.0], [50.0, 50.0]], [[20.0, 20.0], [60.0, 20.0]], [[20.0, 40.0], [60.0, 40.0]]])
    contour = np.concatenate([crowd, long_edge, far])
    points = O.contour_points(target)
    j = int(np.argmin(np.hypot(*(points - [30.0, 30.0]).T)))
    assert np.allclose(points[j], [30.0, 30.0])
    f, index, t, _ = O.contour_residuals(target, contour)
    assert index[j] == 4 and f[j] ** 2 * len(points) == pytest.approx(0.02 ** 2) and t[j] == pytest.approx(0.5)
    assert O.contour_distance(target, np.concatenate([crowd, long_edge, far])) < 0.02 ** 2 + 1e-12


def test_check_objectives_names_what_to_fix():
    O.check_objectives({"distance": 1.0, "ncc": 0.5}, {"distance": {"loss": "huber", "scale_px": 2.0}})
    with pytest.raises(InputError, match=r"unknown objective\(s\) \['areas'\]; known objectives: distance"):
        O.check_objectives({"areas": 1.0})
    with pytest.raises(InputError, match="options for unknown objective"):
        O.check_objectives({"area": 1.0}, {"areas": {}})
    with pytest.raises(InputError, match=r"'contour_distance' has no option\(s\) \['scale'\]; its options: loss, sc"):
        O.check_objectives({}, {"contour_distance": {"scale": 2.0}})
    with pytest.raises(InputError, match="keyword options"):
        O.check_objectives({}, {"area": False})
    with pytest.raises(InputError, match="finite number"):
        O.check_objectives({"iou": "one"})
