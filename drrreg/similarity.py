"""Similarity of two grey images inside a weight mask: the radiograph objectives' measures.

Each function compares a fixed image ``a`` (the prepared radiograph) with a
moving one ``b`` (the DRR) over the pixels where ``weights > 0`` and returns a
similarity; the objectives turn it into a loss.

``local_ncc``
    Patch-wise normalised cross-correlation: the NCC of every
    ``patch_px x patch_px`` window (Gaussian-weighted), averaged with weights
    that favour patches with structure in both images.  A global NCC is
    spoilt by what the model lacks (soft tissue, other bones); a local one
    asks only that each neighbourhood's edges line up.
``mutual_information``
    Normalised mutual information ``(H(a) + H(b)) / H(a, b)`` in [1, 2] of a
    joint histogram built with linear (partial-volume) binning, so it changes
    smoothly with the moving image.

Examples
--------
>>> import numpy as np
>>> rng = np.random.default_rng(0)
>>> a = rng.normal(size=(64, 64))
>>> round(local_ncc(a, 3 * a + 1, patch_px=9), 6)
1.0
>>> bool(mutual_information(a, a) > mutual_information(a, rng.normal(size=(64, 64))))
True
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from .checks import plain
from .errors import InputError

__all__ = ["local_ncc", "mutual_information"]


def _weights(a, b, weights):
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    if a.shape != b.shape or a.ndim != 2:
        raise InputError(f"the images to compare must be 2-D and of one shape, got {a.shape} and {b.shape}")
    w = np.ones(a.shape) if weights is None else np.asarray(weights, dtype=np.float64)
    if w.shape != a.shape:
        raise InputError(f"the weights have shape {w.shape}, the images {a.shape}")
    return a, b, w


def local_ncc(a, b, patch_px=(15,), weights=None) -> float:
    """Mean patch-wise NCC of ``a`` and ``b`` in [-1, 1] (1: every patch alike up to gain and offset).

    Parameters
    ----------
    a, b : (h, w) array_like
    patch_px : float or sequence of float
        Patch widths (pixels): a Gaussian window of sigma ``patch_px / 4``;
        several sizes are averaged.
    weights : (h, w) array_like, optional
        Pixel weights (0 outside the region compared).

    Notes
    -----
    Each pixel's window gives ``ncc = cov / sqrt(var_a var_b)``; the windows
    are averaged with weights ``w * sqrt(var_a var_b)``, so flat patches (no
    edge in either image, where NCC is noise) count for little and the result
    varies smoothly as an edge of ``b`` enters a window.
    """
    a, b, w = _weights(a, b, weights)
    sizes = np.atleast_1d(np.asarray(patch_px, dtype=float))
    if sizes.size == 0 or not np.all(np.isfinite(sizes)) or np.any(sizes < 3):
        raise InputError(f"patch sizes must be at least 3 px, got {plain(patch_px)}")
    values = []
    for size in sizes:
        sigma = size / 4.0
        blur = lambda x: ndimage.gaussian_filter(x, sigma, mode="constant", truncate=2.0)  # noqa: E731
        n = blur(w)
        ok = n > 1e-9
        n = np.where(ok, n, 1.0)
        ma, mb = blur(w * a) / n, blur(w * b) / n
        va = np.maximum(blur(w * a * a) / n - ma * ma, 0.0)
        vb = np.maximum(blur(w * b * b) / n - mb * mb, 0.0)
        cov = blur(w * a * b) / n - ma * mb
        scale = np.sqrt(va * vb)
        total = float((w * scale * ok).sum())
        values.append(float((w * cov * ok).sum()) / total if total > 0 else 0.0)
    return float(np.mean(values))


def mutual_information(a, b, weights=None, bins: int = 32) -> float:
    """Normalised mutual information ``(H(a) + H(b)) / H(a, b)`` in [1, 2].

    Parameters
    ----------
    a, b : (h, w) array_like
    weights : (h, w) array_like, optional
        Pixel weights (0 outside the region compared).
    bins : int
        Histogram bins per image, spanning each image's range inside the region.
    """
    a, b, w = _weights(a, b, weights)
    if int(bins) != bins or bins < 2:
        raise InputError(f"bins must be an integer of at least 2, got {plain(bins)}")
    keep = w > 0
    a, b, w = a[keep], b[keep], w[keep]
    if w.size == 0:
        raise InputError("mutual_information: no pixel has a positive weight")

    def scaled(x):
        lo, hi = x.min(), x.max()
        return np.zeros_like(x) if hi <= lo else (x - lo) / (hi - lo) * (bins - 1)

    sa, sb = scaled(a), scaled(b)
    ia, ib = np.minimum(np.floor(sa).astype(int), bins - 2), np.minimum(np.floor(sb).astype(int), bins - 2)
    fa, fb = sa - ia, sb - ib
    joint = np.zeros(bins * bins)
    for da, wa in ((0, 1 - fa), (1, fa)):
        for db, wb in ((0, 1 - fb), (1, fb)):
            joint += np.bincount((ia + da) * bins + ib + db, weights=w * wa * wb, minlength=bins * bins)
    p = joint.reshape(bins, bins) / joint.sum()

    def entropy(q):
        q = q[q > 0]
        return float(-(q * np.log(q)).sum())

    h_joint = entropy(p)
    return (entropy(p.sum(axis=1)) + entropy(p.sum(axis=0))) / h_joint if h_joint > 0 else 2.0
