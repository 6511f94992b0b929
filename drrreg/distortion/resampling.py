"""Resampling images through a distortion model.

`undistort_image` (observed -> ideal) and `distort_image` (ideal -> observed,
for simulation) resample with ``cv2.remap``, through tables of source pixels
that `remap_tables` caches per model, image size and direction (the frames
of a sequence share them).  Conventions as in `drrreg.distortion`.
"""

from __future__ import annotations

import dataclasses
import functools

import cv2
import numpy as np

from ..checks import plain, positive_pair
from ..fluoroscope import pixel_grid

__all__ = ["distort_image", "remap_tables", "undistort_image"]

_INTERPOLATION = {0: cv2.INTER_NEAREST, 1: cv2.INTER_LINEAR, 3: cv2.INTER_CUBIC}
_REMAP_DTYPES = (np.uint8, np.uint16, np.int16, np.float32, np.float64)
_SOURCE_METHOD = {"undistort": "distort", "distort": "undistort"}  # remap_tables direction -> the model's mapping
_TABLE_CACHE_SIZE = 8  # (model, image size, direction) combinations whose tables are kept


def _tables(model, image_size_px, direction: str) -> tuple[np.ndarray, np.ndarray]:
    w, h = image_size_px
    src = np.asarray(getattr(model, _SOURCE_METHOD[direction])(pixel_grid((w, h))), dtype=float).reshape(h, w, 2)
    with np.errstate(invalid="ignore"):
        outside = ~((src[..., 0] >= -0.5) & (src[..., 0] <= w - 0.5) & (src[..., 1] >= -0.5) & (src[..., 1] <= h - 0.5))
    src[outside] = 0.0
    maps = src.astype(np.float32)
    maps.flags.writeable = False
    outside.flags.writeable = False
    return maps, outside


def _model_key(model):
    """A hashable snapshot of a frozen dataclass model's parameters (arrays by their bytes), or None."""
    params = getattr(type(model), "__dataclass_params__", None)
    if params is None or not params.frozen or isinstance(model, type):
        return None
    key = [type(model)]
    for field in dataclasses.fields(model):
        value = getattr(model, field.name)
        if isinstance(value, np.ndarray):
            value = (value.dtype.str, value.shape, value.tobytes())
        try:
            hash(value)
        except TypeError:
            return None
        key.append((field.name, value))
    return tuple(key)


class _Keyed:
    """A model that hashes and compares by `_model_key`, for `functools.lru_cache`."""

    __slots__ = ("key", "model")

    def __init__(self, key, model):
        self.key, self.model = key, model

    def __hash__(self):
        return hash(self.key)

    def __eq__(self, other):
        return isinstance(other, _Keyed) and self.key == other.key


@functools.lru_cache(maxsize=_TABLE_CACHE_SIZE)
def _cached_tables(keyed: _Keyed, image_size_px, direction: str) -> tuple[np.ndarray, np.ndarray]:
    return _tables(keyed.model, image_size_px, direction)


def remap_tables(model, image_size_px, direction: str = "undistort") -> tuple[np.ndarray, np.ndarray]:
    """The resampling tables of `undistort_image` or `distort_image`, cached.

    For ``direction="undistort"`` pixel ``(u, v)`` of the ideal image is read
    at ``model.distort((u, v))`` of the observed one; for ``"distort"`` pixel
    ``(u, v)`` of the observed image at ``model.undistort((u, v))`` of the
    ideal one.  The sources are computed once per model, image size and
    direction, and the tables of the last 8 (model, size, direction)
    combinations are kept (9 MiB each for 1024 x 1024 pixels), keyed by the
    model's type and field values (array fields by their bytes), so that
    equal models share tables and a changed parameter gives new ones.  Only
    frozen dataclasses (`RadialDistortion`, `PolynomialDistortion`) whose
    fields are hashable or arrays are cached; other models are recomputed on
    every call.  ``remap_tables.cache_info()`` and
    ``remap_tables.cache_clear()`` are those of `functools.lru_cache`.

    Parameters
    ----------
    model
        Distortion model with ``distort`` (``"undistort"``) or ``undistort``
        (``"distort"``).
    image_size_px : (int, int)
        Image width and height, pixels.
    direction : {"undistort", "distort"}
        Which resampling the tables serve.

    Returns
    -------
    maps : (h, w, 2) float32 ndarray, read-only
        Source ``(u, v)`` of every output pixel, a ``CV_32FC2`` map for
        ``cv2.remap(image, maps, None, ...)``; 0 where ``outside``.
    outside : (h, w) bool ndarray, read-only
        Output pixels whose source lies outside the image (beyond its border
        ``-0.5 .. size - 0.5``) or where the model is undefined.

    Examples
    --------
    >>> from drrreg.distortion import RadialDistortion
    >>> d = RadialDistortion.centred((64, 48), k1=0.02)
    >>> maps, outside = remap_tables(d, (64, 48))
    >>> maps.shape, outside.shape
    ((48, 64, 2), (48, 64))
    >>> remap_tables(RadialDistortion.centred((64, 48), k1=0.02), (64, 48))[0] is maps  # an equal model: cached
    True
    """
    size = positive_pair(image_size_px, "image_size_px", integer=True)
    if direction not in _SOURCE_METHOD:
        raise ValueError(f"direction must be 'undistort' or 'distort', got {direction!r}")
    key = _model_key(model)
    if key is None:
        return _tables(model, size, direction)
    return _cached_tables(_Keyed(key, model), size, direction)


remap_tables.cache_info = _cached_tables.cache_info
remap_tables.cache_clear = _cached_tables.cache_clear


def _remap(image, model, direction: str, order: int, fill) -> np.ndarray:
    """``out[v, u] = image`` at the sources of `remap_tables`; ``fill`` where they lie outside or are undefined."""
    img = np.asarray(image)
    if img.ndim != 2 or min(img.shape) < 1:
        raise ValueError(f"image must be a 2D (height, width) array, got shape {img.shape}")
    if img.dtype.type not in _REMAP_DTYPES:
        raise ValueError(f"image dtype {img.dtype} cannot be resampled: convert it to uint8, uint16, int16, "
                         "float32 or float64")
    if order not in _INTERPOLATION:
        raise ValueError(f"order must be 0 (nearest), 1 (linear) or 3 (cubic), got {order!r}")
    img = np.ascontiguousarray(img)
    floating = np.issubdtype(img.dtype, np.floating)
    fill = (np.nan if floating else 0) if fill is None else fill
    if not floating and not np.isfinite(fill):
        raise ValueError(f"fill must be a finite number for a {img.dtype} image, got {plain(fill)}")
    h, w = img.shape
    maps, outside = remap_tables(model, (w, h), direction)
    out = cv2.remap(img, maps, None, _INTERPOLATION[order], borderMode=cv2.BORDER_REPLICATE)
    out[outside] = fill
    return out


def undistort_image(image, model, order: int = 1, fill=None) -> np.ndarray:
    """The ideal image of an observed one: ``out[v, u] = image at model.distort((u, v))``.

    The sources ``model.distort((u, v))`` of every pixel are those of
    `remap_tables` (``direction="undistort"``), cached, so that undistorting
    every frame of a sequence with one model and image size pays for them
    once (a second or two at 1024 x 1024 pixels for a `PolynomialDistortion`,
    whose inverse is iterative), and each frame then costs one ``cv2.remap``
    (milliseconds).

    Parameters
    ----------
    image : (h, w) array_like
        Observed image: uint8, uint16, int16, float32 or float64.
    model
        Distortion model with ``distort`` (`PolynomialDistortion`, `RadialDistortion`).
    order : {0, 1, 3}
        Nearest, bilinear or bicubic interpolation (``cv2.remap`` with float
        maps; OpenCV 4 quantises the interpolation weights to 1/32 pixel).
    fill : float, optional
        Value of ideal pixels that see outside the observed image or where the
        model is undefined; NaN for float images, 0 otherwise.

    Returns
    -------
    (h, w) ndarray
        Same size and dtype as ``image``.
    """
    return _remap(image, model, "undistort", order, fill)


def distort_image(image, model, order: int = 1, fill=None) -> np.ndarray:
    """The observed image of an ideal one, for simulation: ``out[v, u] = image at model.undistort((u, v))``.

    Values are resampled, not redistributed: the brightness change of the
    intensifier's local magnification is not modelled.  Parameters as in
    `undistort_image` (the model needs ``undistort``); the sources are those
    of `remap_tables` with ``direction="distort"``, cached likewise.
    """
    return _remap(image, model, "distort", order, fill)
