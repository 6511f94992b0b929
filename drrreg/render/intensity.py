"""X-ray intensity from line integrals (Beer-Lambert), for mesh path lengths and volume DRRs alike."""

from __future__ import annotations

import numpy as np

__all__ = ["beer_lambert"]


def beer_lambert(path_length, mu_per_mm: float = 0.05, polarity: str = "dark") -> np.ndarray:
    """X-ray intensity from a path-length (or line-integral) image.

    Parameters
    ----------
    path_length : ndarray
        Path length in mm (or an attenuation-weighted line integral with
        ``mu_per_mm = 1``).
    mu_per_mm : float
        Linear attenuation coefficient, 1/mm (cortical-bone-like 0.05 by default).
    polarity : {"dark", "bright"}
        ``"dark"``: transmitted intensity ``exp(-mu L)``, bone dark as in
        fluoroscopy; ``"bright"``: ``1 - exp(-mu L)``, bone bright as in a
        radiograph's film convention.

    Returns
    -------
    intensity : ndarray, float32 in [0, 1]

    Examples
    --------
    >>> beer_lambert(np.array([0.0, 20.0]), 0.05).round(3)
    array([1.   , 0.368], dtype=float32)
    """
    if polarity not in ("dark", "bright"):
        raise ValueError(f"polarity must be 'dark' or 'bright', got {polarity!r}")
    transmitted = np.exp(-mu_per_mm * np.asarray(path_length, dtype=np.float32))
    return (transmitted if polarity == "dark" else 1.0 - transmitted).astype(np.float32)
