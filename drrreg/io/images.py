"""Image, mask, soft-mask and outline files, and the target files of a view.

Images are numpy arrays indexed ``[v, u]`` of shape ``(height, width)``;
outlines ``(N, 2)`` arrays of ``(u, v)`` pixel coordinates, ``(0, 0)`` the
centre of the top-left pixel (the conventions of `drrreg.features`).

A view's target is one file of a *kind* (`TARGET_KINDS`): a ``mask``
(nonzero inside), a ``soft_mask`` (coverage or probability in [0, 1]), a
``contour`` (outline CSV) or a grey ``image``; `read_target_file` reads one
as the keyword argument of `drrreg.objectives.make_target` it gives, and
`read_view_targets` reads a scene view's target and region of interest.

Sizes are checked from the file's header before its pixels are decoded
(`drrreg.checks.check_image_size`), so a small file of a huge image is
refused without filling the memory.

A transparent PNG (grey + alpha, RGBA) whose colour channels are constant
but whose alpha channel varies holds its picture, typically a mask, in the
alpha channel: that channel is read, with a logged warning saying so.  A
varying alpha channel beside varying colours is ignored, with a warning; an
opaque one is dropped silently.
"""

from __future__ import annotations

import csv
import io
import logging
import math
import os
import warnings
from pathlib import Path

import numpy as np

from ..checks import MAX_IMAGE_PIXELS, MAX_IMAGE_SIZE_PX, check_image_size
from ..errors import InputError, OutputError
from ..preparation import DarkExclusion
from .dicom import read_dicom_fluoroscopy
from .files import check_writable, read_text, write_atomic

__all__ = ["IMAGE_SUFFIXES", "MASK_SUFFIXES", "TARGET_KINDS", "check_mask_path", "read_image", "read_mask",
           "read_outline_csv", "read_soft_mask", "read_target_file", "read_view_targets", "write_mask",
           "write_outline_csv", "write_png"]

logger = logging.getLogger(__name__)

#: Image file types `read_image` reads.
IMAGE_SUFFIXES = (".png", ".tif", ".tiff", ".npy", ".dcm")
#: Mask file types `write_mask` writes (lossless, read back by `read_mask`).
MASK_SUFFIXES = (".png", ".tif", ".tiff", ".npy")


def _pillow_size(path: Path) -> tuple[int, int]:
    """(width, height) from the header of a file Pillow reads (``Image.open`` decodes no pixel)."""
    from PIL import Image

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", Image.DecompressionBombWarning)  # our own, lower limit follows
        try:
            with Image.open(path) as image:
                return image.size
        except Image.DecompressionBombError as exc:  # beyond twice Pillow's limit, which is beyond ours
            raise InputError(f"{path}: the image is larger than drrreg reads ({exc}); at most {MAX_IMAGE_PIXELS} "
                             f"pixels and {MAX_IMAGE_SIZE_PX} px a side: downsample or crop it first") from None


def _existing(path) -> Path:
    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"no such file: {os.fspath(p)!r}")
    if not p.is_file():
        raise InputError(f"{os.fspath(p)!r} is not a file")
    return p


def read_outline_csv(path) -> np.ndarray:
    """Read an outline (closed polygon) from a CSV file of pixel coordinates.

    The file has two columns, ``u`` (column, x) and ``v`` (row, y), in the
    image convention of this module, with an optional header ``x,y`` or
    ``u,v`` (any case, spaces allowed); blank lines are skipped.

    Returns
    -------
    ndarray, shape (N, 2), float64

    Raises
    ------
    FileNotFoundError
        If the file does not exist.
    InputError
        For a wrong header, a row without exactly two columns, a value that is
        not a number, NaN or infinite values, or fewer than 3 points; the
        message names the file and the line.
    """
    p = _existing(path)
    rows = []
    first = True
    with io.StringIO(read_text(p, "outline CSV"), newline="") as fh:
        for lineno, row in enumerate(csv.reader(fh), start=1):
            cells = [c.strip() for c in row]
            if not cells or all(c == "" for c in cells):
                continue
            if first:
                first = False
                if not _is_number(cells[0]):
                    header = [c.lower() for c in cells]
                    if header not in (["x", "y"], ["u", "v"]):
                        raise InputError(
                            f"{p}: line {lineno}: header must be 'x,y' or 'u,v' (or no header), got {','.join(cells)!r}")
                    continue
            if len(cells) != 2:
                raise InputError(f"{p}: line {lineno}: expected 2 columns (x, y), got {len(cells)}: {row!r}")
            try:
                x, y = float(cells[0]), float(cells[1])
            except ValueError:
                raise InputError(f"{p}: line {lineno}: not a number: {row!r}") from None
            if not (math.isfinite(x) and math.isfinite(y)):
                raise InputError(f"{p}: line {lineno}: NaN or infinite coordinate: {row!r}")
            rows.append((x, y))
    if len(rows) < 3:
        raise InputError(f"{p}: an outline needs at least 3 points, got {len(rows)}")
    return np.array(rows, dtype=float)


def _is_number(s: str) -> bool:
    try:
        float(s)
    except ValueError:
        return False
    return True


def write_outline_csv(path, points) -> None:
    """Write outline points ``(u, v)`` to a CSV file with header ``x,y`` (readable by `read_outline_csv`)."""
    pts = np.asarray(points, dtype=float)
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise InputError(f"points must have shape (N, 2), got {pts.shape}")
    with write_atomic(path, newline="") as fh:
        fh.write("x,y\n")
        for x, y in pts:
            fh.write(f"{float(x)!r},{float(y)!r}\n")


def write_png(path, picture) -> Path:
    """Write a uint8 picture, grey ``(h, w)`` or RGB ``(h, w, 3)``, as a PNG, atomically; returns the path."""
    picture = np.asarray(picture)
    if picture.dtype != np.uint8 or picture.ndim not in (2, 3):
        raise OutputError(f"{path}: a PNG picture must be uint8 (h, w) or (h, w, 3), got {picture.dtype} "
                          f"{picture.shape}")
    return _write_encoded(path, ".png", picture if picture.ndim == 2 else picture[..., ::-1])


def _write_encoded(path, suffix: str, pixels) -> Path:
    """Encode ``pixels`` (OpenCV's channel order) as `suffix` and write them atomically."""
    import cv2

    ok, data = cv2.imencode(suffix, np.ascontiguousarray(pixels))
    if not ok:
        raise OutputError(f"{path}: cannot encode the picture as {suffix}")
    with write_atomic(path, "wb") as fh:
        fh.write(data.tobytes())
    return Path(path)


def read_image(path) -> np.ndarray:
    """Read a grey image as float32, values unscaled.

    Supported: PNG (8- or 16-bit, grey, grey+alpha, RGB or RGBA), TIFF (8-
    or 16-bit integer or 32/64-bit float, single page), NPY (any real 2-D
    array or a (h, w, 3|4) colour array) and DICOM (first frame, rescaled and
    oriented as `drrreg.io.dicom.read_dicom_fluoroscopy` does).  Values keep their range: an 8-bit
    image gives 0..255, a 16-bit one 0..65535.  Colour images become grey by
    the Rec. 709 luminance ``0.2125 R + 0.7154 G + 0.0721 B``.  An alpha
    channel is read instead where the colour channels are constant and it
    varies (a mask drawn as transparency), else dropped (see the module
    docstring); both cases with a varying alpha log a warning.

    Returns
    -------
    ndarray, shape (height, width), float32

    Raises
    ------
    FileNotFoundError
        If the file does not exist.
    InputError
        For an unsupported suffix, an unreadable file, an image larger than
        `drrreg.checks.check_image_size` allows (checked from the header), or
        an array that is not a 2-D grey or colour image (e.g. a multi-page TIFF).
    """
    return _read_grey(path)[0]


def _read_grey(path) -> tuple[np.ndarray, float | None]:
    """`read_image`, and the full scale of the file's integer type (None for floats)."""
    p = _existing(path)
    suffix = p.suffix.lower()
    if suffix not in IMAGE_SUFFIXES:
        raise InputError(f"{p}: unsupported image type {suffix!r}; use one of {', '.join(IMAGE_SUFFIXES)}")
    try:
        arr = _decode(p, suffix)
    except InputError:
        raise
    except Exception as exc:  # noqa: BLE001 - report any reader failure the same way
        raise InputError(f"{p}: cannot read image: {exc}") from exc
    if arr.dtype == bool:
        arr = arr.astype(np.uint8)
    if not (np.issubdtype(arr.dtype, np.integer) or np.issubdtype(arr.dtype, np.floating)):
        raise InputError(f"{p}: image must hold real numbers, got dtype {arr.dtype}")
    full_scale = float(np.iinfo(arr.dtype).max) if np.issubdtype(arr.dtype, np.integer) else None
    if arr.ndim == 3 and arr.shape[2] in (2, 4):
        arr = _without_alpha(arr, p)
    if arr.ndim == 3 and arr.shape[2] in (1, 3):
        if arr.shape[2] == 1:
            arr = arr[..., 0]
        else:
            arr = arr.astype(np.float64) @ np.array([0.2125, 0.7154, 0.0721])
    if arr.ndim != 2:
        raise InputError(f"{p}: expected a 2-D grey or (h, w, 3|4) colour image, got shape {arr.shape}")
    out = arr.astype(np.float32)
    if not np.all(np.isfinite(out)):
        raise InputError(f"{p}: image contains NaN or infinite values")
    return out, full_scale


def _decode(p: Path, suffix: str) -> np.ndarray:
    """The pixels of an image file, its size checked from the header before they are decoded."""
    if suffix == ".npy":
        arr = np.load(p, mmap_mode="r", allow_pickle=False)  # the header only, until read
        if arr.ndim >= 2:
            check_image_size(arr.shape[1], arr.shape[0], p)
        return np.array(arr)
    if suffix == ".dcm":
        return read_dicom_fluoroscopy(p).image
    if suffix in (".tif", ".tiff"):
        import tifffile

        with tifffile.TiffFile(p) as tif:
            page = tif.pages[0]
            check_image_size(page.imagewidth, page.imagelength, p)
            if len(tif.pages) > 1:
                raise InputError(f"{p}: a TIFF of {len(tif.pages)} pages; an image is one page (a volume's TIFF "
                                 "stack goes in a bone's 'volume')")
            return page.asarray()
    import imageio.v3 as iio

    check_image_size(*_pillow_size(p), p)
    return np.asarray(iio.imread(p, plugin="pillow"))


def _without_alpha(arr: np.ndarray, p: Path) -> np.ndarray:
    """A grey + alpha or RGBA image without its alpha channel, or the alpha channel where it holds the picture."""
    colour, alpha = arr[..., :-1], arr[..., -1]
    if alpha.min() == alpha.max():
        return colour
    if colour.min() == colour.max():
        logger.warning("%s: the colour channels are constant and the alpha (transparency) channel varies: reading "
                       "the alpha channel as the image", p)
        return alpha
    logger.warning("%s: the alpha (transparency) channel varies but is ignored: the image is read from its colour "
                   "channels", p)
    return colour


def read_mask(path) -> np.ndarray:
    """Read a segmentation mask (any `read_image` format): nonzero pixels are inside.

    Returns
    -------
    ndarray of bool, shape (height, width)
    """
    return read_image(path) != 0


def check_mask_path(path) -> Path:
    """Refuse, before any work, a mask output of a type `write_mask` does not write or that cannot be written.

    Returns the path that will be written (`drrreg.io.files.check_writable`).

    Examples
    --------
    >>> check_mask_path("bone_mask.jpg")
    Traceback (most recent call last):
    ...
    drrreg.errors.InputError: bone_mask.jpg: cannot write a mask as '.jpg'; use one of .png, .tif, .tiff, .npy
    """
    suffix = Path(path).suffix.lower()
    if suffix not in MASK_SUFFIXES:
        raise InputError(f"{path}: cannot write a mask as {suffix or 'a file without a suffix'!r}; use one of "
                         f"{', '.join(MASK_SUFFIXES)}")
    return check_writable(path)


def write_mask(path, mask) -> Path:
    """Write a boolean mask atomically: 8-bit 0 / 255 PNG or TIFF, or a bool NPY (`MASK_SUFFIXES`).

    Examples
    --------
    >>> import tempfile, pathlib
    >>> path = pathlib.Path(tempfile.mkdtemp()) / "mask.png"
    >>> mask = np.zeros((3, 4), bool); mask[1, 2] = True
    >>> bool(np.array_equal(read_mask(write_mask(path, mask)), mask))
    True
    """
    target = check_mask_path(path)
    mask = np.asarray(mask, dtype=bool)
    if mask.ndim != 2:
        raise InputError(f"{path}: a mask is a 2-D (height, width) array, got shape {mask.shape}")
    if target.suffix.lower() == ".npy":
        with write_atomic(target, "wb") as f:
            np.save(f, mask)
        return Path(path)
    _write_encoded(target, target.suffix.lower(), mask.astype(np.uint8) * 255)
    return Path(path)


def read_soft_mask(path) -> np.ndarray:
    """Read a soft segmentation (any `read_image` format) as coverage in [0, 1].

    The fraction of each pixel inside the bone, or a segmentation's
    probability: integer images are divided by their type's full scale (255
    for 8 bits, 65535 for 16), float images must already lie in [0, 1].  The
    outline is the 0.5 iso-line, sub-pixel where the values are graded (an
    anti-aliased mask, partial-volume edges).

    Returns
    -------
    ndarray of float32, shape (height, width)

    Raises
    ------
    InputError
        Float values outside [0, 1], or as `read_image`.
    """
    image, full_scale = _read_grey(path)
    if full_scale is not None:
        return image / np.float32(full_scale)
    if image.size and (image.min() < 0 or image.max() > 1):
        raise InputError(f"{path}: a float soft mask must lie in [0, 1], got values in "
                         f"[{image.min():g}, {image.max():g}]")
    return image


#: Target file kind -> the `drrreg.objectives.make_target` argument its array is.
TARGET_KINDS = {"mask": "mask", "soft_mask": "mask", "contour": "outline", "image": "image"}
_READERS = {"mask": read_mask, "soft_mask": read_soft_mask, "contour": read_outline_csv, "image": read_image}


def read_target_file(kind: str, path) -> dict:
    """Read one target file of `kind` (see `TARGET_KINDS`) as ``{make_target argument: array}``.

    Examples
    --------
    >>> import tempfile, pathlib
    >>> path = pathlib.Path(tempfile.mkdtemp()) / "outline.csv"
    >>> write_outline_csv(path, [[0, 0], [4, 0], [0, 3]])
    >>> read_target_file("contour", path)["outline"].shape
    (3, 2)
    """
    if kind not in TARGET_KINDS:
        raise InputError(f"unknown target file kind {kind!r}: use one of {', '.join(TARGET_KINDS)}")
    return {TARGET_KINDS[kind]: _READERS[kind](path)}


def read_view_targets(view) -> dict:
    """The target files of a scene view as `drrreg.objectives.make_target` keyword arguments.

    Parameters
    ----------
    view : drrreg.io.scene.View
        Its ``mask``, ``contour`` or ``image`` path (the first given, in that
        order), its optional ``roi`` mask file, ``exclude`` mask file (or
        `drrreg.preparation.DarkExclusion` of the image) and ``preparation``.

    Returns
    -------
    dict
        ``"roi"`` (bool array or None), one of ``"mask"``, ``"outline"``
        or ``"image"``, and ``"exclude"`` / ``"preparation"`` where given.

    Raises
    ------
    InputError
        A view without a target file, an unreadable one, or an image whose
        size is not the view's ``fluoroscope.image_size_px``.
    FileNotFoundError
        A missing file.
    """
    size = view.fluoroscope.image_size_px
    # a ROI made from the bone's projection (a `drrreg.io.scene.RoiSpec`) is the registration's to make
    roi = _sized(read_mask(view.roi), size, "roi", view.roi) if isinstance(view.roi, (str, os.PathLike)) else None
    extra = {}
    exclude = getattr(view, "exclude", None)
    if isinstance(exclude, (str, os.PathLike)):
        extra["exclude"] = _sized(read_mask(exclude), size, "exclude", exclude)
    if getattr(view, "preparation", None) is not None:
        extra["preparation"] = view.preparation
    for kind in ("mask", "contour", "image"):
        path = getattr(view, kind)
        if path is not None:
            data = read_target_file(kind, path)
            if kind != "contour":
                _sized(next(iter(data.values())), size, kind, path)
            if isinstance(exclude, DarkExclusion):
                if kind != "image":
                    raise InputError(f"exclude: pixels below a grey level are excluded from an image, not a {kind}")
                extra["exclude"] = exclude.mask(data["image"])
            return {"roi": roi, **data, **extra}
    raise InputError("no target: give 'image', 'mask' or 'contour'")


def _sized(image: np.ndarray, size, key: str, path) -> np.ndarray:
    """`image`, refused unless it has the fluoroscope's ``image_size_px = (width, height)``."""
    w, h = size
    if image.shape != (h, w):
        raise InputError(f"{key}: {path} is {image.shape[1]}x{image.shape[0]} px (width x height) but the view's "
                         f"fluoroscope.image_size_px is [{w}, {h}]; give a {key} of the fluoroscope's size or fix "
                         "image_size_px")
    return image
