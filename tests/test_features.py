"""Tests of drrreg.features: outlines, polygons, files, inertia, pyramids."""

import numpy as np
import pytest

from drrreg import features as F
from drrreg.fluoroscope import PerspectiveFluoroscope
from drrreg.io.images import read_image, read_mask, read_outline_csv, read_soft_mask, write_outline_csv


# --------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------
def disk_coverage(size, cx, cy, radius, ss=32):
    """Anti-aliased disk: exact 0/1 away from the edge, ss x ss supersampling within 1 px of it."""
    w, h = size
    v, u = np.mgrid[0:h, 0:w].astype(float)
    r = np.hypot(u - cx, v - cy)
    cov = (r <= radius).astype(float)
    band = np.abs(r - radius) < 1.0
    offs = (np.arange(ss) + 0.5) / ss - 0.5
    du, dv = np.meshgrid(offs, offs)
    ub, vb = u[band][:, None] + du.ravel(), v[band][:, None] + dv.ravel()
    cov[band] = (np.hypot(ub - cx, vb - cy) <= radius).mean(axis=1)
    return cov.astype(np.float32)


def rectangle_boundary_lattice(a, b):
    """Integer points on the boundary of the rectangle [-a, a] x [-b, b]."""
    pts = set()
    for x in range(-a, a + 1):
        pts.add((x, -b))
        pts.add((x, b))
    for y in range(-b, b + 1):
        pts.add((-a, y))
        pts.add((a, y))
    return np.array(sorted(pts), dtype=float)


# --------------------------------------------------------------------------
# outlines
# --------------------------------------------------------------------------
def test_outline_of_antialiased_disk_is_at_radius():
    cx, cy, radius = 40.3, 45.7, 30.2
    cov = disk_coverage((96, 90), cx, cy, radius)
    pts = F.outline_from_mask(cov)
    assert pts.shape[1] == 2 and len(pts) > 150
    r = np.hypot(pts[:, 0] - cx, pts[:, 1] - cy)
    assert np.max(np.abs(r - radius)) < 0.1
    assert abs(np.mean(r) - radius) < 0.02


def test_outline_coordinates_follow_pixel_centre_convention():
    m = np.zeros((6, 8), bool)
    m[1:4, 2:7] = True  # rows 1..3 (v), columns 2..6 (u)
    pts = F.outline_from_mask(m)
    assert pts[:, 0].min() == pytest.approx(1.5) and pts[:, 0].max() == pytest.approx(6.5)
    assert pts[:, 1].min() == pytest.approx(0.5) and pts[:, 1].max() == pytest.approx(3.5)


def test_outline_empty_and_border_and_holes():
    assert F.outline_from_mask(np.zeros((10, 12))).shape == (0, 2)
    assert F.outline_contours(np.zeros((10, 12), bool)) == []
    # touching the left and top border: still one closed contour, passing at u = -0.5 / v = -0.5
    m = np.zeros((10, 12), bool)
    m[0:4, 0:3] = True
    (c,) = F.outline_contours(m)
    assert np.isclose(c[:, 0].min(), -0.5) and np.isclose(c[:, 1].min(), -0.5)
    steps = np.hypot(*np.diff(np.vstack([c, c[:1]]), axis=0).T)
    assert steps.max() < 1.5  # closed: the last point is next to the first
    # an annulus gives an outer and an inner contour, both in outline_from_mask
    cov = disk_coverage((64, 64), 32, 32, 25) - disk_coverage((64, 64), 32, 32, 10)
    pieces = F.outline_contours(cov)
    assert len(pieces) == 2
    r = np.hypot(*(F.outline_from_mask(cov) - 32).T)
    assert np.any(np.abs(r - 25) < 0.1) and np.any(np.abs(r - 10) < 0.1)
    assert len(F.outline_from_mask(cov)) == sum(len(p) for p in pieces)
    # two separate pieces
    m = np.zeros((20, 30), bool)
    m[2:6, 2:6] = m[10:15, 20:25] = True
    assert len(F.outline_contours(m)) == 2


def test_level_crossings_and_segments_match_marching_squares():
    cov = disk_coverage((80, 70), 36.4, 33.1, 22.0, ss=8)
    ms = F.outline_from_mask(cov)
    fast = F.level_crossings(cov)
    # the same points, each once (also pixels exactly at the level, crossings of several edges)
    assert np.any(cov == 0.5)
    assert len(fast) == len(np.unique(fast.round(9), axis=0)) == len(np.unique(ms.round(9), axis=0))
    d = np.min(np.hypot(*(fast[:, None, :] - ms[None, :, :]).transpose(2, 0, 1)), axis=1)
    assert d.max() < 1e-9
    p0, p1 = F.level_segments(cov)
    assert abs(len(p0) - len(ms)) <= 4  # a closed polyline has as many segments as vertices
    length = np.hypot(*(p1 - p0).T).sum()
    assert length == pytest.approx(2 * np.pi * 22.0, rel=0.01)
    assert F.level_crossings(np.zeros((5, 5))).shape == (0, 2)
    assert F.level_segments(np.zeros((5, 5)))[0].shape == (0, 2)


def test_level_segments_saddle():
    m = np.zeros((4, 4), bool)
    m[1, 1] = m[2, 2] = True  # diagonal neighbours: a saddle cell between them
    p0, p1 = F.level_segments(m)
    # 4 crossed cells around each pixel, the saddle cell shared: 4 + 4 - 1 cells, 2 segments in the saddle
    assert len(p0) == 8
    assert np.allclose(np.hypot(*(p1 - p0).T), np.sqrt(0.5))


def test_resample_polyline_uniform_and_on_curve():
    square = np.array([[0, 0], [10, 0], [10, 10], [0, 10]], float)
    r = F.resample_polyline(square, 0.3)
    steps = np.hypot(*np.diff(np.vstack([r, r[:1]]), axis=0).T)
    assert steps.max() <= 0.3 + 1e-9
    assert len(r) == int(np.ceil(40 / 0.3))
    on_edge = (np.isclose(r[:, 0], 0) | np.isclose(r[:, 0], 10) | np.isclose(r[:, 1], 0) | np.isclose(r[:, 1], 10))
    assert on_edge.all()
    # arc-length uniform: all steps equal, except where a step cuts a corner
    assert np.sum(~np.isclose(steps, 40 / len(r))) <= 4
    open_ = F.resample_polyline(square, 1.0, closed=False)
    assert np.allclose(open_[0], [0, 0]) and np.allclose(open_[-1], [0, 10]) and len(open_) == 31
    with pytest.raises(ValueError):
        F.resample_polyline(square, 0)
    with pytest.raises(ValueError):
        F.resample_polyline(np.zeros((4, 3)), 1)


# --------------------------------------------------------------------------
# polygons
# --------------------------------------------------------------------------
def test_mask_from_outline_pixel_centre_rule():
    box = [(-0.5, -0.5), (2.5, -0.5), (2.5, 1.5), (-0.5, 1.5)]  # pixel centres u = 0..2, v = 0..1
    m = F.mask_from_outline(box, (5, 4))
    assert m.shape == (4, 5) and m.dtype == bool
    assert m.sum() == 6 and m[0:2, 0:3].all()
    assert not F.mask_from_outline([(0.2, 0.2), (0.8, 0.2), (0.8, 0.8)], (5, 4)).any()
    # clipped outside the image
    assert F.mask_from_outline([(-10, -10), (100, -10), (100, 100), (-10, 100)], (5, 4)).all()


def test_mask_from_outline_matches_skimage_polygon():
    from skimage.draw import polygon

    rng = np.random.default_rng(1)
    ang = np.sort(rng.uniform(0, 2 * np.pi, 12))
    rad = rng.uniform(10, 25, 12)
    pts = np.column_stack([32.3 + rad * np.cos(ang), 30.7 + rad * np.sin(ang)])
    m = F.mask_from_outline(pts, (64, 60))
    rr, cc = polygon(pts[:, 1], pts[:, 0], (60, 64))
    ref = np.zeros((60, 64), bool)
    ref[rr, cc] = True
    assert (m ^ ref).sum() <= 2  # only pixel centres exactly on an edge may differ


def test_mask_outline_round_trip():
    cov = disk_coverage((100, 90), 48.2, 41.9, 30.5, ss=8)
    mask = cov >= 0.5
    back = F.mask_from_outline(F.outline_from_mask(cov), (100, 90))
    assert (back & mask).sum() / (back | mask).sum() > 0.99
    # polygon -> mask -> outline -> mask
    poly = np.array([[10.2, 12.5], [70.1, 20.3], [60.7, 70.2], [35.3, 50.1], [15.8, 65.6]])
    m1 = F.mask_from_outline(poly, (90, 80))
    pieces = F.outline_contours(m1)
    m2 = F.mask_from_outline(pieces, (90, 80))
    assert (m1 & m2).sum() / (m1 | m2).sum() > 0.99
    # several pieces, even-odd: a hole
    ring = F.mask_from_outline([np.array(poly), 0.3 * (poly - 40) + 40], (90, 80))
    assert ring.sum() < m1.sum() and not ring[int(round(40)), int(round(40))]


def test_coverage_from_outline_has_polygon_area():
    poly = np.array([[10.2, 12.5], [70.1, 20.3], [60.7, 70.2], [35.3, 50.1], [15.8, 65.6]])
    x, y = poly.T
    shoelace = 0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))
    cov = F.coverage_from_outline(poly, (90, 80), supersample=8)
    assert cov.dtype == np.float32 and cov.min() >= 0 and cov.max() <= 1
    assert cov.sum() == pytest.approx(shoelace, rel=2e-3)


# --------------------------------------------------------------------------
# files
# --------------------------------------------------------------------------
def test_outline_csv_round_trip(tmp_path):
    pts = np.array([[1.25, 2.5], [10.0, 3.125], [7.5, 9.0], [0.1, 5.0]])
    path = tmp_path / "outline.csv"
    write_outline_csv(path, pts)
    assert path.read_text().splitlines()[0] == "x,y"
    assert np.array_equal(read_outline_csv(path), pts)


@pytest.mark.parametrize("text", ["u,v\n1,2\n3,4\n5,6\n", "1,2\n3,4\n5,6\n", " X , Y \n1,2\n\n3,4\n5,6\n"])
def test_outline_csv_headers(tmp_path, text):
    path = tmp_path / "o.csv"
    path.write_text(text)
    assert np.array_equal(read_outline_csv(path), [[1, 2], [3, 4], [5, 6]])


@pytest.mark.parametrize("text, words", [
    ("x,y,z\n1,2,3\n3,4,5\n5,6,7\n", "header"),
    ("x,y\n1,2,3\n3,4,5\n5,6,7\n", "2 columns"),
    ("x,y\n1,2\n3,nan\n5,6\n", "NaN"),
    ("x,y\n1,2\n3,4\n", "at least 3"),
    ("x,y\n1,2\n3,four\n5,6\n", "not a number"),
    ("", "at least 3"),
])
def test_outline_csv_errors(tmp_path, text, words):
    path = tmp_path / "bad.csv"
    path.write_text(text)
    with pytest.raises(ValueError, match=words):
        read_outline_csv(path)


def test_outline_csv_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="no such file"):
        read_outline_csv(tmp_path / "nothing.csv")


def test_read_image_png_tiff_npy(tmp_path):
    import imageio.v3 as iio
    import tifffile

    rng = np.random.default_rng(0)
    img8 = rng.integers(0, 256, (20, 30), dtype=np.uint8)
    img16 = rng.integers(0, 65536, (20, 30), dtype=np.uint16)
    imgf = rng.normal(size=(20, 30)).astype(np.float32)
    iio.imwrite(tmp_path / "a8.png", img8)
    iio.imwrite(tmp_path / "a16.png", img16)
    tifffile.imwrite(tmp_path / "a8.tif", img8)
    tifffile.imwrite(tmp_path / "a16.tiff", img16)
    tifffile.imwrite(tmp_path / "af.tif", imgf)
    np.save(tmp_path / "a.npy", img16.astype(np.float64))
    for name, ref in [("a8.png", img8), ("a16.png", img16), ("a8.tif", img8), ("a16.tiff", img16),
                      ("af.tif", imgf), ("a.npy", img16)]:
        out = read_image(tmp_path / name)
        assert out.dtype == np.float32 and out.shape == (20, 30), name
        assert np.array_equal(out, ref.astype(np.float32)), name
    rgb = np.zeros((5, 6, 3), np.uint8)
    rgb[..., 1] = 200
    iio.imwrite(tmp_path / "rgb.png", rgb)
    assert np.allclose(read_image(tmp_path / "rgb.png"), 0.7154 * 200, atol=1e-3)


def test_read_image_errors(tmp_path):
    with pytest.raises(FileNotFoundError):
        read_image(tmp_path / "missing.png")
    (tmp_path / "x.bmp").write_bytes(b"BM")
    with pytest.raises(ValueError, match="unsupported"):
        read_image(tmp_path / "x.bmp")
    (tmp_path / "broken.png").write_text("not a png")
    with pytest.raises(ValueError, match="cannot read"):
        read_image(tmp_path / "broken.png")
    np.save(tmp_path / "vol.npy", np.zeros((3, 4, 5, 6)))
    with pytest.raises(ValueError, match="2-D"):
        read_image(tmp_path / "vol.npy")
    np.save(tmp_path / "nan.npy", np.full((3, 4), np.nan))
    with pytest.raises(ValueError, match="NaN"):
        read_image(tmp_path / "nan.npy")


def test_read_mask(tmp_path):
    import imageio.v3 as iio

    m = np.zeros((8, 9), np.uint8)
    m[2:5, 3:7] = 255
    iio.imwrite(tmp_path / "m.png", m)
    out = read_mask(tmp_path / "m.png")
    assert out.dtype == bool and np.array_equal(out, m > 0)
    np.save(tmp_path / "m.npy", m > 0)
    assert np.array_equal(read_mask(tmp_path / "m.npy"), m > 0)


def test_read_soft_mask_scales_by_the_file_type(tmp_path):
    import imageio.v3 as iio

    m = np.array([[0, 64, 128, 255]], np.uint8)
    iio.imwrite(tmp_path / "m8.png", m)
    np.testing.assert_allclose(read_soft_mask(tmp_path / "m8.png"), m / 255.0, atol=1e-7)
    iio.imwrite(tmp_path / "m16.png", (m.astype(np.uint16) * 257))  # 16 bits: the same fractions
    np.testing.assert_allclose(read_soft_mask(tmp_path / "m16.png"), m / 255.0, atol=1e-7)
    np.save(tmp_path / "p.npy", np.array([[0.0, 0.25, 1.0]]))
    np.testing.assert_allclose(read_soft_mask(tmp_path / "p.npy"), [[0.0, 0.25, 1.0]])
    np.save(tmp_path / "bad.npy", np.array([[0.0, 2.0]]))
    with pytest.raises(ValueError, match=r"must lie in \[0, 1\]"):
        read_soft_mask(tmp_path / "bad.npy")


# --------------------------------------------------------------------------
# inertia
# --------------------------------------------------------------------------
def test_inertia_of_rectangle_boundary_by_hand():
    a, b = 6, 3
    pts = rectangle_boundary_lattice(a, b) + [20.0, 10.0]  # off-origin: moments are about the centroid
    # by hand: top and bottom rows have x = -a..a, the side columns x = +-a for y = -(b-1)..(b-1)
    sum_x2 = 2 * a * (a + 1) * (2 * a + 1) / 3 + 2 * (2 * b - 1) * a**2
    sum_y2 = 2 * b * (b + 1) * (2 * b + 1) / 3 + 2 * (2 * a - 1) * b**2
    vals, vecs, c = F.inertia(pts)
    assert np.allclose(c, [20, 10])
    # I = [[sum y^2, 0], [0, sum x^2]]: largest moment sum x^2, about the v axis
    assert np.allclose(vals, [sum_x2, sum_y2])
    assert np.allclose(np.abs(vecs[:, 0]), [0, 1]) and np.allclose(np.abs(vecs[:, 1]), [1, 0])
    vals_n, _, _ = F.inertia(pts, normalise=True)
    assert np.allclose(vals_n, vals / len(pts))


def test_inertia_rotates_with_points_and_masses():
    pts = rectangle_boundary_lattice(6, 3)
    t = np.radians(30)
    R = np.array([[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]])
    vals, vecs, _ = F.inertia(pts)
    vals_r, vecs_r, _ = F.inertia(pts @ R.T + 5)
    assert np.allclose(vals_r, vals)
    assert abs(abs(vecs_r[:, 0] @ (R @ vecs[:, 0])) - 1) < 1e-9
    # masses: doubling every mass doubles the moments, not the normalised ones
    assert np.allclose(F.inertia(pts, 2 * np.ones(len(pts)))[0], 2 * vals)
    with pytest.raises(ValueError):
        F.inertia(np.zeros((0, 2)))


def test_segment_inertia_is_dense_point_limit():
    poly = np.array([[0, 0], [12, 0], [12, 5], [4, 8]], float)
    dense = F.resample_polyline(poly, 0.01)
    vals_d, vecs_d, c_d = F.inertia(dense, normalise=True)
    vals_s, vecs_s, c_s = F.segment_inertia(poly, np.roll(poly, -1, axis=0))
    assert np.allclose(vals_s, vals_d, rtol=1e-3)
    assert np.allclose(c_s, c_d, atol=1e-3)
    assert abs(abs(vecs_s[:, 0] @ vecs_d[:, 0]) - 1) < 1e-6


# --------------------------------------------------------------------------
# pyramids
# --------------------------------------------------------------------------
def test_downsample_image_block_mean_and_crop():
    img = np.arange(7 * 9, dtype=float).reshape(7, 9)
    out = F.downsample_image(img, 2)
    assert out.shape == (3, 4) and out.dtype == np.float64
    assert out[0, 0] == pytest.approx(np.mean(img[0:2, 0:2]))
    assert out[2, 3] == pytest.approx(np.mean(img[4:6, 6:8]))
    m = np.zeros((4, 4), bool)
    m[0, 0] = True
    cov = F.downsample_image(m, 2)
    assert cov.dtype == np.float32 and cov[0, 0] == 0.25
    with pytest.raises(ValueError):
        F.downsample_image(img, 0)
    with pytest.raises(ValueError):
        F.downsample_image(img, 8)


def test_downsampling_matches_fluoroscope():
    fl = PerspectiveFluoroscope(1000.0, 0.3, (101, 77), principal_point_px=(48.3, 40.1))
    pts = np.array([[3.0, -2.0, 700.0], [-5.0, 4.0, 650.0]])
    for f in (2, 3, 4):
        coarse = fl.downsampled(f)
        w, h = coarse.image_size_px
        assert F.downsample_image(np.zeros((77, 101)), f).shape == (h, w)
        assert np.allclose(F.downsample_points(fl.project(pts), f), coarse.project(pts))
    # a coarse pixel centre is the mean of its fine pixel centres
    assert np.allclose(F.downsample_points([[0.5, 0.5]], 2), [[0, 0]])


def test_attenuation_image_is_linear_in_path_length():
    from drrreg.features import attenuation_image

    path = np.linspace(0, 60, 50).reshape(5, 10)
    np.testing.assert_allclose(attenuation_image(1000 * np.exp(-0.04 * path), background=1000), 0.04 * path,
                               atol=1e-5)
    with pytest.raises(ValueError, match="positive"):
        attenuation_image(np.zeros((4, 4)))
