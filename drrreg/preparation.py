"""Image preparation: a radiograph made comparable with a DRR.

A real radiograph differs from a DRR of the bone by more than noise: raw
detector intensity falls exponentially with the line integral, bone may be
shown dark or bright, soft tissue and the beam's heel effect add a smooth
trend, and collimator edges, text and markers add pixels that no model
explains.  `prepare_image` removes what can be removed and returns an image
that is *bone bright and line-integral-like*, so every intensity objective
compares it with ``+DRR``:

1. ``log``: raw intensity ``I`` -> ``-log(I / I_max)`` (Beer-Lambert inverted);
   off for images already shown as attenuation.
2. ``polarity``: ``"dark"`` (bone dark, as fluoroscopy shows it) is negated,
   ``"bright"`` kept.  With ``log`` the result is already bone bright and the
   polarity describes the raw image.
3. ``flatten_px``: the large-scale trend (a Gaussian blur of this sigma, in
   pixels, computed over the valid pixels only) is subtracted: soft-tissue
   thickness and the heel effect vary over tens of millimetres, a bone's
   edges over one or two.
4. ``normalise``: zero mean and unit standard deviation over the valid pixels.

Invalid pixels (``exclude``: collimator, burnt-in text, markers, other bones)
are set to the valid mean after preparation and reported in the returned
mask, which the objectives use as weights.  `DarkExclusion` makes such a mask
from the raw image itself: a collimator's dark border, below a grey level.

Examples
--------
>>> import numpy as np
>>> raw = np.full((64, 64), 200.0); raw[20:40, 20:40] = 80.0   # bone dark
>>> prepared, valid = prepare_image(raw, Preparation(polarity="dark"))
>>> bool(prepared[30, 30] > prepared[5, 5]), bool(valid.all())
(True, True)
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from .checks import MAX_IMAGE_SIZE_PX, all_finite, check_keys, plain
from .errors import InputError

__all__ = ["POLARITIES", "DarkExclusion", "Preparation", "prepare_image"]

POLARITIES = ("dark", "bright")


@dataclass(frozen=True)
class Preparation:
    """How a view's grey image is prepared (the scene file's ``"preparation"`` object).

    Attributes
    ----------
    polarity : {"dark", "bright"}
        How bone appears in the raw image.
    log : bool
        Take ``-log(I / I_max)`` first (raw detector intensity -> line integral).
    flatten_px : float or None
        Sigma (pixels) of the large-scale trend removed; None keeps it.
    normalise : bool
        Zero mean, unit standard deviation over the valid pixels.
    """

    polarity: str = "dark"
    log: bool = False
    flatten_px: float | None = None
    normalise: bool = True

    def __post_init__(self):
        if self.polarity not in POLARITIES:
            raise InputError(f"preparation: polarity must be one of {POLARITIES}, got {self.polarity!r}")
        if self.flatten_px is not None and not (np.isfinite(self.flatten_px) and self.flatten_px > 0):
            raise InputError("preparation: flatten_px must be a positive number of pixels or null, "
                             f"got {plain(self.flatten_px)}")

    @classmethod
    def from_dict(cls, d, where: str = "preparation") -> "Preparation":
        """From a scene file's ``"preparation"`` object; unknown keys are refused."""
        check_keys(d, {f.name for f in dataclasses.fields(cls)}, where)
        for key in ("log", "normalise"):
            if key in d and not isinstance(d[key], bool):
                raise InputError(f"{where}.{key} must be true or false, got {plain(d[key])}")
        try:
            return cls(**d)
        except InputError as exc:
            raise InputError(f"{where}: {str(exc).removeprefix('preparation: ')}") from None


@dataclass(frozen=True)
class DarkExclusion:
    """The pixels of a raw image below a grey level, and a margin around them: a collimator's dark border.

    The scene file's ``"exclude": {"below": 8, "margin_px": 24}`` (an
    exclusion mask made from the view's image instead of a mask file).

    Attributes
    ----------
    below : float
        Grey level of the raw image, in its units (0..255 for 8 bits):
        darker pixels are excluded.
    margin_px : int
        The excluded region grown by this many pixels (city-block distance),
        from the image's edge too: the collimator's edge is a blurred ramp
        brighter than `below`, and an edge the objectives would follow.

    Examples
    --------
    >>> raw = np.full((8, 8), 100.0); raw[:, :2] = 3.0           # a dark border on the left
    >>> DarkExclusion(below=8, margin_px=1).mask(raw)[4].astype(int)
    array([1, 1, 1, 0, 0, 0, 0, 1])
    """

    below: float
    margin_px: int = 0

    def __post_init__(self):
        if isinstance(self.below, bool) or not isinstance(self.below, (int, float)) or not all_finite(self.below):
            raise InputError(f"below must be a finite grey level of the raw image, got {plain(self.below)}")
        margin = self.margin_px
        if isinstance(margin, bool) or not isinstance(margin, int) or not 0 <= margin <= MAX_IMAGE_SIZE_PX:
            raise InputError(f"margin_px must be a whole number of pixels from 0 to {MAX_IMAGE_SIZE_PX}, "
                             f"got {plain(self.margin_px)}")

    def mask(self, image) -> np.ndarray:
        """The excluded pixels of the raw `image` (True = excluded), shaped as the image."""
        kept = np.asarray(image) >= self.below
        if self.margin_px:  # erosion's border value 0: the image's edge counts as excluded
            kept = ndimage.binary_erosion(kept, iterations=self.margin_px)
        return ~kept


def _smooth(values: np.ndarray, valid: np.ndarray, sigma_px: float) -> np.ndarray:
    """Gaussian blur over the valid pixels only (normalised convolution)."""
    weight = ndimage.gaussian_filter(valid.astype(np.float64), sigma_px, mode="nearest")
    blurred = ndimage.gaussian_filter(np.where(valid, values, 0.0), sigma_px, mode="nearest")
    return blurred / np.maximum(weight, 1e-12)


def prepare_image(image, preparation: Preparation = Preparation(), exclude=None) -> tuple[np.ndarray, np.ndarray]:
    """Prepare a grey image for comparison with a DRR (see the module docstring).

    Parameters
    ----------
    image : (h, w) array_like
        The radiograph, any numeric type.
    preparation : Preparation
    exclude : (h, w) bool array_like, optional
        Pixels no model explains (True = excluded).

    Returns
    -------
    prepared : (h, w) float32 ndarray
        Bone bright, line-integral-like.
    valid : (h, w) bool ndarray
        Pixels to compare (finite and not excluded; with ``log``, also positive).
    """
    img = np.asarray(image, dtype=np.float64)
    if img.ndim != 2:
        raise InputError(f"prepare_image needs a 2-D grey image, got shape {img.shape}")
    valid = np.isfinite(img)
    if exclude is not None:
        exclude = np.asarray(exclude, dtype=bool)
        if exclude.shape != img.shape:
            raise InputError(f"the exclusion mask has shape {exclude.shape}, the image {img.shape}: "
                             "give a mask of the image's size")
        valid &= ~exclude
    if preparation.log:
        valid &= img > 0
        if not valid.any():
            raise InputError("log preparation needs positive intensities; this image has none "
                             "(is it already an attenuation image? then set log to false)")
        img = -np.log(np.where(valid, img, 1.0) / img[valid].max())
    elif preparation.polarity == "dark":
        img = -img
    if not valid.any():
        raise InputError("every pixel of the image is excluded or not finite: nothing to compare")
    if preparation.flatten_px is not None:
        img = img - _smooth(img, valid, preparation.flatten_px)
    mean = img[valid].mean()
    if preparation.normalise:
        std = img[valid].std()
        img = (img - mean) / (std if std > 0 else 1.0)
        mean = 0.0
    return np.where(valid, img, mean).astype(np.float32), valid
