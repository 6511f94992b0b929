"""Validation of the numbers at drrreg's interfaces, shared by every module.

Each check returns the value in the form the caller works with and raises
`drrreg.errors.InputError` (a ``ValueError``) naming the argument (`name`) and
what was given, so the caller's message says what to fix.
"""

from __future__ import annotations

import difflib

import numpy as np

from .errors import InputError

__all__ = ["MAX_IMAGE_PIXELS", "MAX_IMAGE_SIZE_PX", "all_finite", "check_image_size", "check_keys", "finite",
           "plain", "positive",
           "finite_pair", "finite_vector", "positive_pair", "image_size_px", "downsampling_factor", "unit_vector"]

#: Largest image side, px, a fluoroscope or image may have (far beyond any detector).
MAX_IMAGE_SIZE_PX = 16384
#: Most pixels of an image drrreg reads (8192 x 8192; a detector has at most about 4096 x 4096).
MAX_IMAGE_PIXELS = 8192 * 8192


def plain(value) -> str:
    """`value` as a message shows it: its repr, with numpy scalars and arrays (also inside lists and tuples) as
    plain numbers, since ``np.int64(27)`` and ``array([1., 2.])`` are Python's words, not the user's.

    Examples
    --------
    >>> plain([np.int64(27), np.array([1.5, np.inf])])
    '[27, [1.5, inf]]'
    >>> plain(("mm", np.float32(0.5)))
    "('mm', 0.5)"
    """
    def python(v):
        if isinstance(v, np.ndarray | np.generic):
            return v.tolist()
        if isinstance(v, list | tuple):
            return [python(x) for x in v] if isinstance(v, list) else tuple(python(x) for x in v)
        return v

    return repr(python(value))


def check_image_size(width: int, height: int, where) -> None:
    """Refuse an image of more than `MAX_IMAGE_PIXELS` pixels or `MAX_IMAGE_SIZE_PX` a side.

    `where` (the file) starts the message.  Called with the size in a file's
    header, before its pixels are decoded.

    Examples
    --------
    >>> check_image_size(1024, 1024, "a.png")
    >>> check_image_size(13000, 13000, "big.png")
    Traceback (most recent call last):
    ...
    drrreg.errors.InputError: big.png: the image is 13000x13000 px (169000000 pixels), more than drrreg reads \
(at most 67108864 pixels, e.g. 8192x8192, and 16384 px a side); downsample or crop it first
    """
    width, height = int(width), int(height)
    if width * height > MAX_IMAGE_PIXELS or max(width, height) > MAX_IMAGE_SIZE_PX:
        raise InputError(f"{where}: the image is {width}x{height} px ({width * height} pixels), more than drrreg "
                         f"reads (at most {MAX_IMAGE_PIXELS} pixels, e.g. 8192x8192, and {MAX_IMAGE_SIZE_PX} px a "
                         "side); downsample or crop it first")


def check_keys(spec, known, where: str, error: type = InputError) -> dict:
    """Refuse an object with keys outside `known`, suggesting the closest known key for each.

    A misspelt key of a file (``principle_point_px``) would otherwise be
    ignored and its default used in silence.  `where` (the file and the key
    path) starts the message; `error` is the exception raised (an
    `InputError` type).  Returns `spec`.

    Examples
    --------
    >>> check_keys({"rotation": 5}, {"rotation_deg", "translation_mm"}, "s.json: search")
    Traceback (most recent call last):
    ...
    drrreg.errors.InputError: s.json: search: unknown key(s) ['rotation'] (did you mean 'rotation_deg'?); known: \
rotation_deg, translation_mm
    """
    known = sorted(known)
    if not isinstance(spec, dict):
        raise error(f"{where}: must be an object with keys among {', '.join(known)}")
    unknown = sorted(set(spec) - set(known), key=str)
    if unknown:
        hints = {k: difflib.get_close_matches(str(k), known, 1) for k in unknown}
        hints = {k: h[0] for k, h in hints.items() if h}
        said = "" if not hints else (f" (did you mean {next(iter(hints.values()))!r}?)" if len(unknown) == 1 else
                                     f" (did you mean {', '.join(f'{h!r} for {k!r}' for k, h in hints.items())}?)")
        raise error(f"{where}: unknown key(s) {unknown}{said}; known: {', '.join(known)}")
    return spec


def all_finite(value) -> bool:
    """Whether every number in a JSON value (nested lists and objects included) is a finite float.

    Examples
    --------
    >>> all_finite({"bounds": [1, 2.5], "name": "a"}), all_finite([1, [float("nan")]]), all_finite(10**400)
    (True, False, False)
    """
    if isinstance(value, dict):
        return all(all_finite(v) for v in value.values())
    if isinstance(value, list):
        return all(all_finite(v) for v in value)
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        try:
            return bool(np.isfinite(float(value)))
        except OverflowError:
            return False
    return True


def finite(value, name: str) -> float:
    """A finite number as float.

    Examples
    --------
    >>> finite("2.5", "level")
    2.5
    >>> finite(float("nan"), "level")
    Traceback (most recent call last):
    ...
    drrreg.errors.InputError: level must be finite, got nan
    """
    try:
        x = float(value)
    except (TypeError, ValueError, OverflowError):
        raise InputError(f"{name} must be a number, got {plain(value)}") from None
    if not np.isfinite(x):
        raise InputError(f"{name} must be finite, got {plain(value)}")
    return x


def positive(value, name: str) -> float:
    """A finite number > 0 as float.

    Examples
    --------
    >>> positive(3, "spacing_mm")
    3.0
    >>> positive(0, "spacing_mm")
    Traceback (most recent call last):
    ...
    drrreg.errors.InputError: spacing_mm must be > 0, got 0
    """
    x = finite(value, name)
    if x <= 0:
        raise InputError(f"{name} must be > 0, got {plain(value)}")
    return x


def finite_pair(values, name: str) -> tuple[float, float]:
    """Two finite numbers ``(u, v)`` in pixels as floats.

    Examples
    --------
    >>> finite_pair([511.5, 383], "principal_point_px")
    (511.5, 383.0)
    >>> finite_pair([1, float("inf")], "centre_px")
    Traceback (most recent call last):
    ...
    drrreg.errors.InputError: centre_px must be two finite numbers (u, v) in pixels, got [1, inf]
    """
    try:
        arr = np.asarray(values, dtype=float)
    except (TypeError, ValueError):
        arr = np.zeros(0)
    if arr.shape != (2,) or not np.all(np.isfinite(arr)):
        raise InputError(f"{name} must be two finite numbers (u, v) in pixels, got {plain(values)}")
    return (float(arr[0]), float(arr[1]))


def finite_vector(values, name: str, size: int = 3) -> np.ndarray:
    """`size` finite numbers as a float64 array (a point or translation in mm, angles in degrees).

    Examples
    --------
    >>> finite_vector([1, 2, 3], "translation_mm").tolist()
    [1.0, 2.0, 3.0]
    >>> finite_vector([1, 2], "pivot")
    Traceback (most recent call last):
    ...
    drrreg.errors.InputError: pivot must have 3 values, got shape (2,)
    """
    try:
        arr = np.asarray(values, dtype=float)
    except (TypeError, ValueError):
        raise InputError(f"{name} must be {size} numbers, got {plain(values)}") from None
    if arr.shape != (size,):
        raise InputError(f"{name} must have {size} values, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise InputError(f"{name} must be finite, got {arr.tolist()}")
    return arr


def positive_pair(values, name: str, integer: bool = False) -> tuple:
    """A (u, v) pair of positive finite numbers (whole pixels with `integer`); a scalar is used twice.

    Examples
    --------
    >>> positive_pair(0.3, "pixel_spacing_mm")
    (0.3, 0.3)
    >>> positive_pair((640, 480), "image_size_px", integer=True)
    (640, 480)
    >>> positive_pair((640, 0), "image_size_px")
    Traceback (most recent call last):
    ...
    drrreg.errors.InputError: image_size_px must be two positive finite numbers, got (640, 0)
    """
    try:
        arr = np.asarray(values, dtype=float)
    except (TypeError, ValueError):
        raise InputError(f"{name} must be two positive finite numbers, got {plain(values)}") from None
    arr = np.broadcast_to(arr, (2,)) if arr.ndim == 0 else arr
    if arr.shape != (2,) or not np.all(np.isfinite(arr)) or np.any(arr <= 0):
        raise InputError(f"{name} must be two positive finite numbers, got {plain(values)}")
    if integer:
        if np.any(arr != np.round(arr)) or np.any(arr > MAX_IMAGE_SIZE_PX):
            raise InputError(f"{name} must be two whole numbers of pixels <= {MAX_IMAGE_SIZE_PX}, "
                             f"got {plain(values)}")
        return (int(arr[0]), int(arr[1]))
    return (float(arr[0]), float(arr[1]))


def image_size_px(values, name: str = "image_size_px") -> tuple[int, int]:
    """``(width, height)`` of an image: two positive whole numbers of pixels.

    Examples
    --------
    >>> image_size_px([64.0, 48])
    (64, 48)
    >>> image_size_px([64, 48.5])
    Traceback (most recent call last):
    ...
    drrreg.errors.InputError: image_size_px must be (width, height), two positive integers, got [64, 48.5]
    """
    try:
        arr = np.asarray(values, dtype=float)
    except (TypeError, ValueError):
        arr = np.zeros(0)
    if arr.shape != (2,) or not np.all(np.isfinite(arr)) or np.any(arr <= 0) or np.any(arr != np.round(arr)):
        raise InputError(f"{name} must be (width, height), two positive integers, got {plain(values)}")
    return int(arr[0]), int(arr[1])


def downsampling_factor(factor, image_size_px) -> int:
    """A whole downsampling factor >= 1 that leaves at least one pixel of a ``(width, height)`` image.

    Examples
    --------
    >>> downsampling_factor(2.0, (64, 48))
    2
    >>> downsampling_factor(64, (64, 48))
    Traceback (most recent call last):
    ...
    drrreg.errors.InputError: downsampling by 64 leaves no pixel of a 64x48 image
    """
    try:
        whole = not isinstance(factor, bool) and int(factor) == factor and factor >= 1
    except (TypeError, ValueError, OverflowError):
        whole = False
    if not whole:
        raise InputError(f"downsampling factor must be a positive integer, got {plain(factor)}")
    factor = int(factor)
    if min(image_size_px) // factor < 1:
        raise InputError(f"downsampling by {factor} leaves no pixel of a {image_size_px[0]}x{image_size_px[1]} image")
    return factor


def unit_vector(values, name: str, size: int = 3) -> np.ndarray:
    """`values` scaled to length 1: `size` finite numbers, not all zero.

    Examples
    --------
    >>> unit_vector([0, 3, 4], "direction").tolist()
    [0.0, 0.6, 0.8]
    >>> unit_vector([0, 0, 0], "direction")
    Traceback (most recent call last):
    ...
    drrreg.errors.InputError: direction must not be the zero vector
    """
    v = finite_vector(values, name, size)
    length = np.linalg.norm(v)
    if length == 0:
        raise InputError(f"{name} must not be the zero vector")
    return v / length
