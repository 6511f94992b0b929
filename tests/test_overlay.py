"""Overlay pictures a person reads: cropped to the bone, labelled, with a legend, a thumbnail; contact sheets."""

import cv2
import numpy as np
import pytest

from drrreg.features import outline_contours
from drrreg.fluoroscope import biplane
from drrreg.evaluate import read_truth
from drrreg.mesh import mesh_centroid
from drrreg.overlay import (BLUE, GREEN, LEGEND, RED, SheetCell, contact_sheet, crop_box, fit_text, overlay_image,
                            overlay_picture, residual_image, write_overlay)
from drrreg.phantoms import phantom_path
from drrreg.pose import world_from_mesh
from drrreg.synthetic import write_synthetic_sequence
from drrreg.track import FLAG_COLOURS, POSE_COLUMNS, load_sequence, write_overlays

H, W = 300, 400


def _ellipse(cu, cv, ru=40.0, rv=25.0):
    v, u = np.mgrid[:H, :W]
    return ((u - cu) / ru) ** 2 + ((v - cv) / rv) ** 2 <= 1


@pytest.fixture
def masks():
    target, projection = _ellipse(150, 120), _ellipse(158, 124)
    outlines = [outline_contours(m.astype(np.float32)) for m in (target, projection)]
    return target, projection, *outlines


def _colour(rgb, colour):
    return (rgb == np.asarray(colour, np.uint8)).all(axis=-1)


def _bbox(mask):
    vs, us = np.nonzero(mask)
    return us.min(), vs.min(), us.max(), vs.max()


def test_the_crop_holds_the_whole_bone_with_its_margin_and_is_upscaled(masks):
    target, projection, t_out, p_out = masks
    picture = overlay_picture(target, projection, None, t_out, p_out, title="view A")
    u0, v0, u1, v1 = picture.crop_px
    assert (u1 - u0) < W and (v1 - v0) < H  # cropped
    both = target | projection
    bu0, bv0, bu1, bv1 = _bbox(both)
    extent = max(bu1 - bu0, bv1 - bv0) + 1
    assert u0 <= bu0 - 0.15 * extent + 1 and bu1 + 0.15 * extent - 1 <= u1 - 1
    assert v0 <= bv0 - 0.15 * extent + 1 and bv1 + 0.15 * extent - 1 <= v1 - 1
    assert picture.scale > 2  # a crop of ~100 px upscaled to the default 560 px
    # the projection's pixels, mapped into the picture, lie in its panel and are drawn there red or green
    ph = picture.rgb.shape[0] - picture.panel_px[1]
    vs, us = np.nonzero(projection)
    xy = np.round(picture.picture_from_frame(np.c_[us, vs])).astype(int)
    x0, y0 = picture.panel_px
    assert xy[:, 0].min() >= x0 and xy[:, 1].min() >= y0 and xy[:, 1].max() < y0 + ph
    only = projection & ~target
    inner = only & np.roll(only, 2, 0) & np.roll(only, -2, 0) & np.roll(only, 2, 1) & np.roll(only, -2, 1)
    vs, us = np.nonzero(inner)
    x, y = np.round(picture.picture_from_frame([us[0], vs[0]])).astype(int)
    r, g, b = picture.rgb[y, x].astype(int)
    assert r > 3 * g and r > 3 * b  # red fill


def test_the_thumbnail_marks_the_crop(masks):
    target, projection, t_out, p_out = masks
    picture = overlay_picture(target, projection, None, t_out, p_out, title="view A")
    x0, y0, x1, y1 = picture.thumbnail_px
    assert (x1 - x0) / (y1 - y0) == pytest.approx(W / H, rel=0.03)
    inset = picture.rgb[y0:y1, x0:x1]
    ys, xs = np.nonzero(_colour(inset, (255, 210, 0)))
    s = (x1 - x0) / W
    u0, v0, u1, v1 = picture.crop_px
    assert xs.min() == pytest.approx(u0 * s, abs=1.5) and xs.max() == pytest.approx(u1 * s - 1, abs=1.5)
    assert ys.min() == pytest.approx(v0 * s, abs=1.5) and ys.max() == pytest.approx(v1 * s - 1, abs=1.5)
    # the bone is drawn in the thumbnail inside that rectangle
    bone = inset[..., 1].astype(int) > 60
    by0, bx0 = np.argwhere(bone).min(axis=0)
    by1, bx1 = np.argwhere(bone).max(axis=0)
    assert u0 * s - 1 <= bx0 and bx1 <= u1 * s and v0 * s - 1 <= by0 and by1 <= v1 * s


def test_title_and_fit_are_written_in_the_header(masks):
    target, projection, t_out, p_out = masks
    plain = overlay_picture(target, projection, None, t_out, p_out, thumbnail=False)
    titled = overlay_picture(target, projection, None, t_out, p_out, thumbnail=False, title="view A: fit good",
                             fit={"rms_px": 0.4, "rms_mm": 0.2})
    header = titled.panel_px[1]
    assert header > plain.panel_px[1]  # two more lines
    text = titled.rgb[:header - plain.panel_px[1]]  # the title's and fit's lines, above the legend
    assert (text.astype(int).sum(axis=-1) > 500).sum() > 200  # light text on the dark header
    assert not (plain.rgb[:plain.panel_px[1] // 4].astype(int).sum(axis=-1) > 500).any()
    # the panels are the same picture of the bone
    np.testing.assert_array_equal(titled.rgb[header:], plain.rgb[plain.panel_px[1]:])
    bare = overlay_picture(target, projection, None, t_out, p_out, labels=False)
    u0, v0, u1, v1 = bare.crop_px
    assert bare.rgb.shape[:2] == (round((v1 - v0) * bare.scale), round((u1 - u0) * bare.scale))


def test_the_legend_shows_the_colours_drawn(masks):
    target, projection, t_out, p_out = masks
    picture = overlay_picture(target, projection, None, t_out, p_out, title="A", alpha=0.5)
    header = picture.rgb[:picture.panel_px[1]]
    # the swatches, left to right, in the legend's order (target, projection, overlap)
    lefts = {}
    for _, colour in LEGEND:
        ys, xs = np.nonzero(_colour(header, colour))
        assert len(xs) > 50  # a filled swatch
        lefts[colour] = xs.min()
    target_rgb, projection_rgb, overlap_rgb = sorted(lefts, key=lefts.get)
    assert [label for label, _ in LEGEND] == ["target (image)", "model projection", "overlap"]

    def near(u, v, r=3):
        x, y = np.round(picture.picture_from_frame([u, v])).astype(int)
        return picture.rgb[y - r:y + r + 1, x - r:x + r + 1]

    # outlines: the target's left edge (u = 110) and the projection's right edge (u = 198) in their swatches' colours
    assert _colour(near(110, 120), target_rgb).any() and not _colour(near(110, 120), projection_rgb).any()
    assert _colour(near(198, 124), projection_rgb).any() and not _colour(near(198, 124), target_rgb).any()
    # fills: half the swatch colour over black
    np.testing.assert_allclose(near(150, 120, 0)[0, 0], np.multiply(overlap_rgb, 0.5), atol=1)
    np.testing.assert_allclose(near(113, 120, 0)[0, 0], np.multiply(target_rgb, 0.5), atol=1)
    np.testing.assert_allclose(near(195, 124, 0)[0, 0], np.multiply(projection_rgb, 0.5), atol=1)
    # over a radiograph with the model's outline alone: no target or overlap in the legend
    image = np.where(target, 0.2, 0.9) + 0.01 * np.random.default_rng(0).standard_normal((H, W))
    grey = overlay_picture(None, None, image, None, p_out, title="A")
    head = grey.rgb[:grey.panel_px[1]]
    assert _colour(head, RED).sum() > 50 and not _colour(head, BLUE).any() and not _colour(head, GREEN).any()
    assert _colour(grey.rgb[grey.panel_px[1]:], RED).sum() > 300


def test_crop_box_and_fit_text():
    mask = np.zeros((100, 100), bool)
    mask[40:60, 45:55] = True
    u0, v0, u1, v1 = crop_box(mask.shape, [mask], margin_fraction=0.25, min_margin_px=0, min_aspect=0)
    assert (u0, v0, u1, v1) == (40, 35, 60, 65)  # 5 px (25% of 20) on every side
    assert crop_box(mask.shape, [np.zeros_like(mask)]) == (0, 0, 100, 100)
    outside = np.array([[-30.0, 20.0], [-10.0, 40.0]])
    assert crop_box(mask.shape, outlines=[outside], min_margin_px=2) == (0, 0, 100, 100)
    assert crop_box(mask.shape, [mask], min_margin_px=50) == (0, 0, 100, 100)  # clipped to the frame
    assert fit_text({"rms_px": 0.5, "rms_mm": 0.25}) == "RMS outline distance 0.50 px (0.25 mm at the bone)"
    assert fit_text({"gradient_correlation_correlation": 0.99}) == "gradient correlation 0.9900"
    assert fit_text(None) == ""


def test_write_overlay_writes_the_picture(masks, tmp_path):
    target, projection, t_out, p_out = masks
    path = write_overlay(tmp_path / "sub" / "A.png", target, projection, None, t_out, p_out, title="view A")
    written = cv2.imread(str(path))[..., ::-1]
    np.testing.assert_array_equal(written, overlay_picture(target, projection, None, t_out, p_out, title="view A").rgb)
    full = overlay_image(target, projection)
    assert full.shape == (H, W, 3)


def test_contact_sheet_has_a_panel_per_frame_and_view_and_flag_borders():
    panel_colours = [(200, 0, 0), (0, 0, 200)]
    flags = ["ok", "poor", "ok", "global_fallback", "ok"]
    cells = [SheetCell([(view, np.full((50, 30 + 10 * k, 3), c, np.uint8)) for view, c in zip("AB", panel_colours)],
                       [f"frame {k}: {flag}"], FLAG_COLOURS[flag]) for k, flag in enumerate(flags)]
    sheet = contact_sheet(cells, panel_px=64, key=[("border: poor", FLAG_COLOURS["poor"])])
    for colour in panel_colours:
        n, _ = cv2.connectedComponents(_colour(sheet, colour).astype(np.uint8))
        assert n - 1 == len(flags)  # one panel per frame and view
    for flag in ("poor", "global_fallback"):
        border = _colour(sheet, FLAG_COLOURS[flag])
        n, _, stats, _ = cv2.connectedComponentsWithStats(border.astype(np.uint8))
        frames = [s for s in stats[1:] if s[cv2.CC_STAT_AREA] > 200]  # the cells' frames (swatches are smaller)
        assert len(frames) == flags.count(flag)
    # the legend once, at the top
    for _, colour in LEGEND:
        ys, _ = np.nonzero(_colour(sheet, colour))
        assert len(ys) and ys.max() < 40
    with pytest.raises(ValueError):
        contact_sheet([])


def test_tracking_overlays_are_cropped_labelled_and_flagged(tmp_path, renderer, humerus, gl_platform):
    pivot = mesh_centroid(humerus)
    base = world_from_mesh([10, -20, 5], [2, -3, 4], "thesis", pivot)
    truth = np.stack([world_from_mesh([k, 0, 0], [k, 0, 0], "rotvec", pivot) @ base for k in range(3)])
    path = write_synthetic_sequence(tmp_path / "seq", biplane(1000, 700, 2.0, (160, 160)),
                                    {"humerus": (phantom_path("humerus"), humerus)}, {"humerus": truth}, renderer)
    sequence = load_sequence(path)
    moved = world_from_mesh([4, 0, 0], [0, 3, 0], "rotvec", pivot) @ truth[1]
    rows = [{"frame": k, "bone": "humerus", **dict(zip(POSE_COLUMNS, (moved if k == 1 else T).ravel())),
             "objective": 5.0 if k == 1 else 0.1, "flag": "poor" if k == 1 else "ok"} for k, T in enumerate(truth)]
    sheet_path = write_overlays(sequence, rows, tmp_path / "ov", renderer, thumbnail_px=96,
                                truth=read_truth(path))
    sheet = cv2.imread(str(sheet_path))[..., ::-1]
    n, _, stats, _ = cv2.connectedComponentsWithStats(_colour(sheet, FLAG_COLOURS["poor"]).astype(np.uint8))
    assert sum(s[cv2.CC_STAT_AREA] > 200 for s in stats[1:]) == 1  # frame 1's border
    frame = cv2.imread(str(tmp_path / "ov" / "frame_00001_A.png"))[..., ::-1]
    assert frame.shape[0] > 160 and frame.shape[1] > 160  # the crop upscaled, under its header
    assert _colour(frame, BLUE).sum() > 100 and _colour(frame, RED).sum() > 100
    for k in range(3):
        assert (tmp_path / "ov" / f"frame_{k:05d}_B.png").is_file()


def test_residual_panel_shows_what_the_fitted_drr_leaves(masks):
    target, projection, _, p_out = masks
    drr = target * 30.0  # mm of bone
    rng = np.random.default_rng(1)
    image = 200.0 - 4.0 * drr + rng.normal(0, 0.5, drr.shape)  # bone dark
    roi = np.zeros_like(target)
    roi[60:200, 80:240] = True
    residual = residual_image(image, drr, roi)
    assert np.isnan(residual[~roi]).all() and np.nanstd(residual) == pytest.approx(0.5, rel=0.1)
    shifted = residual_image(image, np.roll(drr, 6, axis=1), roi)  # a DRR 6 px off: its edges stand out
    assert np.nanmax(np.abs(shifted)) > 50
    picture = overlay_picture(None, None, image, None, p_out, title="A", residual=shifted)
    x0, y0 = picture.residual_px
    assert x0 > picture.panel_px[0] + 0.8 * (picture.crop_px[2] - picture.crop_px[0]) * picture.scale
    right = picture.rgb[y0:, x0:].astype(int)

    def at(u, v):
        x, y = np.round((np.array([u, v]) - picture.crop_px[:2] + 0.5) * picture.scale - 0.5).astype(int)
        return right[y, x]

    # mid-grey inside the bone and the background; white / black where the shifted DRR's edges miss the image
    assert abs(at(150, 120)[0] - 128) < 20 and abs(at(100, 80)[0] - 128) < 20
    assert at(112, 120)[0] < 40 and at(192, 120)[0] > 220  # dark bone the DRR misses: -; DRR bone beyond it: +
    assert _colour(right, RED).sum() > 100  # the model's outline drawn on it
