"""Overlay pictures of a registration, for a person to check it.

As in the thesis's figures: the target (the bone in the image) in blue, the
projection of the registered model in red, their overlap in green; both
outlines drawn as lines over the grey image when there is one.

`overlay_image` is the plain full-frame overlay.  `overlay_picture` is what a
person reads: cropped to the bone (the union of target and projection, with a
margin), upscaled when the crop is small, under a header with the view's
name, the fit in plain units (`fit_text`), a legend of the colours and a
full-frame thumbnail with the crop's rectangle.  `contact_sheet` lays many
such panels out on one page (`drrreg.track.write_overlays`).

Examples
--------
>>> import numpy as np
>>> target = np.zeros((200, 300), bool); target[80:120, 100:140] = True
>>> projection = np.roll(target, 2, axis=1)
>>> picture = overlay_picture(target, projection, title="view A", fit={"rms_px": 1.4, "rms_mm": 0.5})
>>> picture.crop_px  # columns 100..141, rows 80..119, margins of 8 px; widened to the header's width
(87, 72, 156, 128)
>>> round(picture.scale, 2)  # upscaled until the crop's longer side (58 px) is 560 px
9.66
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .io.images import write_png

__all__ = ["BLUE", "RED", "GREEN", "LEGEND", "OverlayPicture", "SheetCell", "contact_sheet", "crop_box", "fit_text",
           "overlay_image", "overlay_picture", "residual_image", "write_overlay"]

BLUE, RED, GREEN = (0, 90, 255), (255, 40, 40), (40, 200, 40)  # RGB
CROP_RGB = (255, 210, 0)  # the crop's rectangle on the thumbnail
HEADER_RGB, PANEL_RGB, TEXT_RGB = (28, 28, 28), (12, 12, 12), (235, 235, 235)
#: The full-frame thumbnail's height, at least and at most, in header lines.
THUMBNAIL_LINES = (3, 4)
#: What each colour of an overlay shows.
LEGEND = (("target (image)", BLUE), ("model projection", RED), ("overlap", GREEN))


def _grey(image, shape) -> np.ndarray:
    if image is None:
        return np.zeros(shape + (3,), dtype=np.float32)
    img = np.asarray(image, dtype=np.float32)
    lo, hi = np.nanpercentile(img, [1, 99]) if img.size else (0, 1)
    img = np.clip((img - lo) / (hi - lo if hi > lo else 1.0), 0, 1)
    return np.repeat(img[..., None], 3, axis=2)


def _pieces(outline) -> list:
    if outline is None:
        return []
    pieces = [outline] if isinstance(outline, np.ndarray) else list(outline)
    return [np.asarray(c, dtype=float).reshape(-1, 2) for c in pieces if len(c)]


def _blend(rgb, t, p, alpha) -> np.ndarray:
    tint = np.asarray([(0, 0, 0), BLUE, RED, GREEN], np.float32)[t.astype(np.uint8) + 2 * p.astype(np.uint8)]
    weight = np.float32(alpha) * (t | p)[..., None]
    return np.ascontiguousarray(np.clip(rgb + weight * (tint - rgb), 0, 255).astype(np.uint8))


def _alpha(alpha, image) -> float:
    return (0.45 if image is not None else 0.75) if alpha is None else float(alpha)


def _polylines(out, outlines, thickness: int = 1) -> None:
    import cv2

    for pieces, colour in outlines:
        # 4 fractional bits: cv2 draws at sub-pixel positions (pixel centres at integers, as drrreg's).
        pts = [np.round(c * 16).astype(np.int32).reshape(-1, 1, 2) for c in pieces]
        if pts:
            cv2.polylines(out, pts, True, colour, thickness, cv2.LINE_AA, shift=4)


def _shape(*arrays) -> tuple:
    """(height, width) of the first of a picture's masks and image that is given."""
    for a in arrays:
        if a is not None:
            return tuple(np.shape(a)[:2])
    raise ValueError("an overlay needs a target mask, a projection mask or an image")


def _masks(shape, target_mask, projection_mask):
    t = np.zeros(shape, bool) if target_mask is None else np.asarray(target_mask) > 0.5
    p = np.zeros(shape, bool) if projection_mask is None else np.asarray(projection_mask) > 0.5
    return t, p


def overlay_image(target_mask, projection_mask, image=None, target_outline=None, projection_outline=None,
                  alpha: float | None = None) -> np.ndarray:
    """RGB uint8 overlay of the whole frame, shape (height, width, 3).

    Parameters
    ----------
    target_mask, projection_mask : (h, w) bool arrays or None
        Filled regions: target blue, projection red, both green.
    image : (h, w) array, optional
        Grey background (contrast-stretched to its 1st-99th percentiles).
    target_outline, projection_outline : (N, 2) array or list of them, optional
        Outline pieces in (u, v) pixels, drawn as closed 1-pixel lines (blue,
        red) over everything.
    alpha : float, optional
        Opacity of the filled regions (default 0.45 over an image, 0.75 over black).
    """
    shape = _shape(target_mask, projection_mask, image)
    out = _blend(_grey(image, shape) * 255, *_masks(shape, target_mask, projection_mask), _alpha(alpha, image))
    _polylines(out, [(_pieces(target_outline), BLUE), (_pieces(projection_outline), RED)])
    return out


def crop_box(shape, masks=(), outlines=(), margin_fraction: float = 0.15, min_margin_px: float = 8.0,
             min_aspect: float = 0.5) -> tuple:
    """The part of a frame to show: the union of masks and outlines, with a margin.

    Parameters
    ----------
    shape : (height, width)
        Of the frame.
    masks : sequence of (h, w) arrays or None
    outlines : sequence of (N, 2) arrays (u, v pixels) or lists of them, or None
    margin_fraction, min_margin_px : float
        Margin on every side: this fraction of the union's longer side, at
        least `min_margin_px`.
    min_aspect : float
        The shorter side is widened to at least this fraction of the longer
        one (a thin bone keeps some context beside it), inside the frame.

    Returns
    -------
    (u0, v0, u1, v1) : int
        Columns ``u0 .. u1 - 1`` and rows ``v0 .. v1 - 1``; the whole frame
        when there is nothing to show.

    Examples
    --------
    >>> mask = np.zeros((100, 100), bool); mask[40:60, 45:55] = True
    >>> crop_box(mask.shape, [mask])
    (37, 32, 63, 68)
    """
    h, w = int(shape[0]), int(shape[1])
    lo, hi = [], []
    for mask in masks:
        if mask is None:
            continue
        vs, us = np.nonzero(np.asarray(mask) > 0.5)
        if len(us):  # pixel i covers [i - 0.5, i + 0.5]
            lo.append([us.min() - 0.5, vs.min() - 0.5])
            hi.append([us.max() + 0.5, vs.max() + 0.5])
    for outline in outlines:
        for piece in _pieces(outline):
            lo.append(piece.min(axis=0))
            hi.append(piece.max(axis=0))
    if not lo:
        return 0, 0, w, h
    a, b = np.min(lo, axis=0), np.max(hi, axis=0)
    margin = max(float(min_margin_px), margin_fraction * float(np.max(b - a)))
    a, b = a - margin, b + margin
    short = min_aspect * float(np.max(b - a))
    grow = np.maximum(short - (b - a), 0) / 2
    a, b = a - grow, b + grow
    u0, v0 = (max(0, int(np.floor(x + 0.5))) for x in a)
    u1, v1 = (min(n, int(np.ceil(x - 0.5)) + 1) for x, n in zip(b, (w, h)))
    if u1 <= u0 or v1 <= v0:  # everything outside the frame
        return 0, 0, w, h
    return u0, v0, u1, v1


_CORRELATIONS = {"ncc_correlation": "NCC", "local_ncc_correlation": "local NCC",
                 "gradient_correlation_correlation": "gradient correlation"}


def fit_text(fit: dict | None) -> str:
    """One line of a view's fit in plain units (a view of `drrreg.registration.fit_quality`'s ``views``).

    Examples
    --------
    >>> fit_text({"rms_px": 0.42, "rms_mm": 0.17})
    'RMS outline distance 0.42 px (0.17 mm at the bone)'
    >>> fit_text({"iou": 0.9712, "ncc_correlation": 0.93})
    'IoU 0.971; NCC 0.9300'
    """
    fit = fit or {}
    parts = []
    if "rms_px" in fit:
        mm = f" ({fit['rms_mm']:.2f} mm at the bone)" if "rms_mm" in fit else ""
        parts.append(f"RMS outline distance {fit['rms_px']:.2f} px{mm}")
    if "iou" in fit:
        parts.append(f"IoU {fit['iou']:.3f}")
    parts += [f"{_CORRELATIONS.get(key, key.replace('_', ' '))} {value:.4f}" for key, value in fit.items()
              if key.endswith("_correlation")]
    return "; ".join(parts)


@dataclass
class OverlayPicture:
    """An overlay as `overlay_picture` draws it.

    Attributes
    ----------
    rgb : (H, W, 3) uint8 ndarray
    crop_px : (u0, v0, u1, v1)
        The frame's part shown (`crop_box`).
    scale : float
        Picture pixels per frame pixel.
    panel_px : (x, y)
        Where the crop's top-left corner (the edge of pixel (u0, v0)) lies in `rgb`.
    thumbnail_px : (x0, y0, x1, y1) or None
        The full-frame thumbnail's place in `rgb` (None: not drawn).
    residual_px : (x, y) or None
        Where the residual panel's crop corner lies in `rgb` (None: not drawn).
    """

    rgb: np.ndarray
    crop_px: tuple
    scale: float
    panel_px: tuple
    thumbnail_px: tuple | None = None
    residual_px: tuple | None = None

    def picture_from_frame(self, points_uv) -> np.ndarray:
        """Frame pixel coordinates (u, v), pixel centres at integers, to picture coordinates (x, y)."""
        uv = np.asarray(points_uv, dtype=float)
        return (uv - np.asarray(self.crop_px[:2]) + 0.5) * self.scale - 0.5 + np.asarray(self.panel_px)


@functools.lru_cache(maxsize=32)
def _font(size_px: int, bold: bool = False):
    """DejaVu Sans (matplotlib's bundled font) at `size_px`; Pillow's default font without it."""
    from PIL import ImageFont

    try:
        from matplotlib import font_manager

        path = font_manager.findfont(font_manager.FontProperties(family="DejaVu Sans",
                                                                 weight="bold" if bold else "normal"),
                                     fallback_to_default=False)
        return ImageFont.truetype(path, size_px)
    except (ImportError, OSError, ValueError):
        return ImageFont.load_default(size_px)


def _text_width(text: str, font) -> int:
    from PIL import Image, ImageDraw

    return int(np.ceil(ImageDraw.Draw(Image.new("RGB", (1, 1))).textlength(text, font=font)))


def _wrap(text: str, font, width: float) -> list[str]:
    """`text` broken at spaces into lines at most `width` px wide (a longer word keeps its own line)."""
    lines = []
    for word in text.split(" "):
        if lines and _text_width(f"{lines[-1]} {word}", font) <= width:
            lines[-1] += f" {word}"
        else:
            lines.append(word)
    return lines


def _legend_width(entries, font, size_px: int) -> int:
    return sum(size_px + size_px // 3 + _text_width(label, font) + size_px for label, _ in entries)


def _draw_legend(draw, xy, entries, font, size_px: int) -> None:
    x, y = xy
    for label, colour in entries:
        draw.rectangle([x, y + size_px // 8, x + size_px - 1, y + size_px - 1 - size_px // 8], fill=tuple(colour),
                       outline=TEXT_RGB)
        x += size_px + size_px // 3
        draw.text((x, y), label, fill=TEXT_RGB, font=font)
        x += _text_width(label, font) + size_px


def _scaled(array, box, scale, smooth: bool) -> np.ndarray:
    """The crop `box` of a frame-sized array resized by `scale` (smooth: linear / area; else nearest)."""
    import cv2

    u0, v0, u1, v1 = box
    size = (max(1, round((u1 - u0) * scale)), max(1, round((v1 - v0) * scale)))
    interpolation = (cv2.INTER_LINEAR if scale > 1 else cv2.INTER_AREA) if smooth else cv2.INTER_NEAREST
    return cv2.resize(np.ascontiguousarray(array[v0:v1, u0:u1]), size, interpolation=interpolation)


def _draw_outlines(out, outlines, box, scale) -> np.ndarray:
    """Outlines in frame pixels drawn over a picture of the crop `box` at `scale` (pixel centres kept)."""
    shifted = [([(c - box[:2] + 0.5) * scale - 0.5 for c in pieces], colour) for pieces, colour in outlines]
    _polylines(out, shifted, 1 if scale < 2.5 else 2)
    return out


def _panel(image, t, p, outlines, box, scale, alpha) -> np.ndarray:
    """The crop `box` of the overlay, drawn at `scale` (masks as pixels, outlines as thin lines)."""
    u0, v0, u1, v1 = box
    grey = None if image is None else np.asarray(image, dtype=np.float32)[v0:v1, u0:u1]
    rgb = _scaled(_grey(grey, (v1 - v0, u1 - u0)) * 255, (0, 0, u1 - u0, v1 - v0), scale, True)
    masks = [_scaled(m.astype(np.uint8), box, scale, False) > 0 for m in (t, p)]
    return _draw_outlines(_blend(rgb, *masks, alpha), outlines, box, scale)


def residual_image(image, drr, roi=None) -> np.ndarray:
    """What an intensity registration leaves unexplained: ``image - (a * drr + b)``, a and b fitted by least squares.

    Inside `roi` (default: every finite pixel); NaN outside it.

    Examples
    --------
    >>> drr = np.arange(12.0).reshape(3, 4)
    >>> bool(np.allclose(residual_image(5.0 - 2.0 * drr, drr), 0.0))
    True
    """
    image, drr = np.asarray(image, dtype=float), np.asarray(drr, dtype=float)
    inside = np.isfinite(image) & np.isfinite(drr) & (True if roi is None else np.asarray(roi, bool))
    out = np.full(image.shape, np.nan)
    if inside.sum() >= 2:
        design = np.c_[drr[inside], np.ones(int(inside.sum()))]
        (a, b), *_ = np.linalg.lstsq(design, image[inside], rcond=None)
        out[inside] = image[inside] - (a * drr[inside] + b)
    return out


def _span(residual, box) -> float:
    """The residual panel's grey range: the 99th percentile of |residual| in the crop (1 without one)."""
    u0, v0, u1, v1 = box
    r = np.abs(np.asarray(residual, dtype=float)[v0:v1, u0:u1])
    r = r[np.isfinite(r)]
    span = float(np.percentile(r, 99)) if r.size else 0.0
    return span if span > 0 else 1.0


def _residual_panel(residual, box, scale, span, outlines) -> np.ndarray:
    r = np.asarray(residual, dtype=float)
    inside = np.isfinite(r)
    grey = _scaled(np.where(inside, 0.5 + 0.5 * np.clip(r / span, -1, 1), 0.5).astype(np.float32), box, scale, True)
    inside = _scaled(inside.astype(np.uint8), box, scale, False) > 0
    out = np.where(inside[..., None], np.round(grey * 255)[..., None], np.asarray((40, 40, 70), float))
    return _draw_outlines(np.ascontiguousarray(out.astype(np.uint8)), outlines, box, scale)


def overlay_picture(target_mask, projection_mask, image=None, target_outline=None, projection_outline=None, *,
                    title: str | None = None, fit: dict | None = None, notes=(), residual=None, crop: bool = True,
                    labels: bool = True, thumbnail: bool = True, min_size_px: int = 560,
                    max_size_px: int | None = None, margin_fraction: float = 0.15, min_margin_px: float = 8.0,
                    min_aspect: float = 0.5, alpha: float | None = None) -> OverlayPicture:
    """An overlay a person reads: cropped to the bone, upscaled, labelled, with a legend and a thumbnail.

    Parameters
    ----------
    target_mask, projection_mask, image, target_outline, projection_outline
        As `overlay_image`.
    title : str, optional
        The header's first line (e.g. ``"view A (humerus): fit good"``).
    fit : dict, optional
        The view's fit in plain units (`fit_text`), the header's second line.
    notes : sequence of str
        Further header lines.
    residual : (h, w) array, optional
        Drawn beside the overlay, same crop, in grey (mid-grey 0, NaN dark):
        e.g. `residual_image` of an intensity registration.
    crop : bool
        Show `crop_box` of the target and projection (else the whole frame).
    labels : bool
        Draw the header (title, fit, legend, thumbnail); False: the panel alone.
    thumbnail : bool
        Draw the full frame small in the header's corner with the crop's
        rectangle (when the crop is not the whole frame).
    min_size_px, max_size_px : int
        The crop is upscaled until its longer side is `min_size_px` and
        downscaled to at most `max_size_px` (None: never downscaled).
    margin_fraction, min_margin_px : float
        Of `crop_box`.
    min_aspect : float
        Of `crop_box` (1: a square crop, as a contact sheet's panels).
    alpha : float, optional
        Opacity of the filled regions (default 0.45 over an image, 0.75 over black).

    Returns
    -------
    OverlayPicture
    """
    from PIL import Image, ImageDraw

    shape = _shape(target_mask, projection_mask, image)
    t, p = _masks(shape, target_mask, projection_mask)
    outlines = [(_pieces(target_outline), BLUE), (_pieces(projection_outline), RED)]
    alpha = _alpha(alpha, image)
    box = crop_box(shape, [t, p], [target_outline, projection_outline], margin_fraction, min_margin_px, min_aspect) \
        if crop else (0, 0, shape[1], shape[0])
    long_side = max(box[2] - box[0], box[3] - box[1])
    scale = max(1.0, min_size_px / long_side)
    if max_size_px is not None:
        scale = min(scale, max_size_px / long_side)
    if not labels:
        return OverlayPicture(_panel(image, t, p, outlines, box, scale, alpha), box, scale, (0, 0))

    size = int(np.clip(round(long_side * scale / 30), 13, 30))
    font, bold = _font(size), _font(size, True)
    shown = [e for e, present in zip(LEGEND, (t.any() or outlines[0][0], p.any() or outlines[1][0],
                                              (t & p).any())) if present]
    span = None if residual is None else _span(residual, box)
    notes = [*notes, *([] if span is None else [f"right: residual (grey 0, black/white ±{span:.3g})"])]
    lines = [(text, f) for text, f in ((title, bold), (fit_text(fit), font), *((n, font) for n in notes)) if text]
    line_px, pad = round(1.4 * size), size // 2
    full = box == (0, 0, shape[1], shape[0])
    with_thumbnail = thumbnail and not full
    n_panels, gap = 1 + (residual is not None), size // 2
    # long lines wrap at the panels' width (less the thumbnail's, as tall as the lines before wrapping)
    guess_w = line_px * THUMBNAIL_LINES[1] * shape[1] / shape[0] if with_thumbnail else 0
    budget = max(max(n_panels * round((box[2] - box[0]) * scale), min_size_px) - 4 * pad - guess_w,
                 _legend_width(shown, font, size))
    lines = [(piece, f) for text, f in lines for piece in _wrap(text, f, budget)]
    header_h = 2 * pad + line_px * max(len(lines) + bool(shown), THUMBNAIL_LINES[0] if with_thumbnail else 0)
    text_w = max([_text_width(text, f) for text, f in lines] + [_legend_width(shown, font, size)])
    thumb_h = min(header_h - 2 * pad, line_px * THUMBNAIL_LINES[1])
    thumb_scale = thumb_h / shape[0]
    thumb_w = max(1, round(shape[1] * thumb_scale)) if with_thumbnail else 0
    width = max(n_panels * round((box[2] - box[0]) * scale) + (n_panels - 1) * gap,
                pad + text_w + 2 * pad + thumb_w + pad)
    if crop:  # show more of the frame beside a narrow bone rather than an empty band
        wanted = (width - (n_panels - 1) * gap) / n_panels
        extra = max(0, min(shape[1], int(np.ceil(wanted / scale))) - (box[2] - box[0]))
        u0 = int(np.clip(box[0] - extra // 2, 0, shape[1] - (box[2] - box[0]) - extra))
        box = (u0, box[1], u0 + box[2] - box[0] + extra, box[3])
    panel = _panel(image, t, p, outlines, box, scale, alpha)
    if residual is not None:
        right = _residual_panel(residual, box, scale, span, outlines[1:])
        panel = np.hstack([panel, np.full((panel.shape[0], gap, 3), PANEL_RGB, np.uint8), right])
    ph, pw = panel.shape[:2]
    width = max(width, pw)
    canvas = Image.new("RGB", (width, header_h + ph), PANEL_RGB)
    draw = ImageDraw.Draw(canvas)
    draw.rectangle([0, 0, width - 1, header_h - 1], fill=HEADER_RGB)
    y = pad
    for text, f in lines:
        draw.text((pad, y), text, fill=TEXT_RGB, font=f)
        y += line_px
    _draw_legend(draw, (pad, y), shown, font, size)
    panel_xy = ((width - pw) // 2, header_h)
    canvas.paste(Image.fromarray(panel), panel_xy)
    thumb_box = None
    if thumb_w:
        small = _panel(image, t, p, [], (0, 0, shape[1], shape[0]), thumb_scale, max(alpha, 0.6))
        x0 = width - pad - thumb_w
        canvas.paste(Image.fromarray(small), (x0, pad))
        thumb_box = (x0, pad, x0 + thumb_w, pad + thumb_h)
        u0, v0, u1, v1 = box
        draw.rectangle([x0 + u0 * thumb_scale, pad + v0 * thumb_scale, x0 + u1 * thumb_scale - 1,
                        pad + v1 * thumb_scale - 1], outline=CROP_RGB, width=max(1, size // 8))
        draw.rectangle([x0 - 1, pad - 1, x0 + thumb_w, pad + thumb_h], outline=(110, 110, 110))
    residual_xy = None if residual is None else (panel_xy[0] + (pw - gap) // 2 + gap, header_h)
    return OverlayPicture(np.asarray(canvas), box, scale, panel_xy, thumb_box, residual_xy)


@dataclass
class SheetCell:
    """One cell of a `contact_sheet`: panels side by side, a caption under them, a coloured border.

    Attributes
    ----------
    panels : list of (label, (h, w, 3) uint8 ndarray)
        Each panel (e.g. a view's `overlay_picture` without labels) with its
        label drawn in its corner (e.g. the view's name).
    caption : list of str
        Lines under the panels (e.g. the frame number, its flag, its fit).
    border_rgb : tuple
        Colour of the cell's border (e.g. the frame's flag).
    """

    panels: list
    caption: list
    border_rgb: tuple = (90, 90, 90)


def contact_sheet(cells, panel_px: int = 192, columns: int | None = None, legend=LEGEND, key=()) -> np.ndarray:
    """Many overlays on one page: `SheetCell` s in a grid under one legend.

    Parameters
    ----------
    cells : list of SheetCell
    panel_px : int
        Every panel is centred in a square of this side (panels are not scaled).
    columns : int, optional
        Cells per row (default: about the square root of their number).
    legend : sequence of (label, rgb)
        The overlay colours, drawn once at the top.
    key : sequence of (label, rgb)
        Further swatches (e.g. what each border colour means).

    Returns
    -------
    (H, W, 3) uint8 ndarray
    """
    from PIL import Image, ImageDraw

    cells = list(cells)
    if not cells:
        raise ValueError("a contact sheet needs at least one cell")
    size = int(np.clip(round(panel_px / 14), 12, 20))
    font, small = _font(size), _font(max(11, size - 2), True)
    border, gap, pad = max(3, size // 4), 2, size // 2
    line_px = round(1.35 * size)
    n_panels = max(len(c.panels) for c in cells)
    n_lines = max(len(c.caption) for c in cells)
    cell_w = 2 * border + n_panels * panel_px + (n_panels - 1) * gap
    cell_h = 2 * border + panel_px + pad + n_lines * line_px
    columns = columns or max(1, int(np.ceil(np.sqrt(len(cells)))))
    rows = int(np.ceil(len(cells) / columns))
    width = max(columns * (cell_w + gap) + gap, _legend_width([*legend, *key], font, size) + 2 * pad)
    header_h = 2 * pad + line_px if (legend or key) else 0
    sheet = Image.new("RGB", (width, header_h + rows * (cell_h + gap) + gap), HEADER_RGB)
    draw = ImageDraw.Draw(sheet)
    _draw_legend(draw, (pad, pad), [*legend, *key], font, size)
    for i, cell in enumerate(cells):
        r, c = divmod(i, columns)
        x, y = gap + c * (cell_w + gap), header_h + gap + r * (cell_h + gap)
        draw.rectangle([x, y, x + cell_w - 1, y + cell_h - 1], fill=PANEL_RGB, outline=tuple(cell.border_rgb),
                       width=border)
        for k, (label, panel) in enumerate(cell.panels):
            px = x + border + k * (panel_px + gap)
            ph, pw = panel.shape[:2]
            sheet.paste(Image.fromarray(panel[:panel_px, :panel_px]),
                        (px + (panel_px - min(pw, panel_px)) // 2, y + border + (panel_px - min(ph, panel_px)) // 2))
            if label:
                tw = _text_width(label, small)
                draw.rectangle([px, y + border, px + tw + 2 * gap + 3, y + border + line_px], fill=HEADER_RGB)
                draw.text((px + gap + 1, y + border + 1), label, fill=TEXT_RGB, font=small)
        for k, text in enumerate(cell.caption):
            draw.text((x + border + gap, y + border + panel_px + pad // 2 + k * line_px), text, fill=TEXT_RGB,
                      font=font)
    return np.asarray(sheet)


def write_overlay(path, *args, **kwargs) -> Path:
    """Write `overlay_picture` (same arguments) as a PNG; returns the path."""
    return write_png(path, overlay_picture(*args, **kwargs).rgb)
