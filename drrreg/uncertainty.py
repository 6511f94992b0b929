"""How well a registration's pose is determined: covariance and per-DOF standard errors.

At the optimum ``x*`` of an objective that is a sum (or mean) of ``n``
squared residuals, the pose's covariance is the Gauss-Newton one::

    C = s^2 (J^T J)^-1,    s^2 = sum r^2 / (n - p)

with ``J`` the residuals' Jacobian (`covariance_from_residuals`).  Written
with the objective's Hessian ``H`` (``H = 2 J^T J`` for a sum, ``(2/n) J^T J``
for a mean) both forms give the same ``C = 2 f / (n - p) H^-1``
(`covariance_from_hessian`): this serves objectives without residuals, with
``n`` the number of independent samples they compare (e.g. ROI pixels for
``1 - NCC = |a_n - b_n|^2 / 2``, divided by the area over which image noise
is correlated).  Both scale with the residual noise actually left at the
optimum: a model that cannot explain the image gets wide intervals.

Residuals along an outline are not independent: a segmentation error, a
blurred edge or a facet of a coarse mesh moves many neighbouring outline
points together.  Treating them as independent would shrink the intervals by
the square root of the number of points each error spans (about 3x for errors
correlated over 15 px of outline sampled every 2 px).  `covariance_from_residuals`
therefore counts ``n / tau`` effective independent samples, ``tau`` the
residuals' integrated autocorrelation along each ordered run of them
(`correlation_inflation`).

The search coordinates are ``x = (r, t)``: a rotation vector (deg) in the
world frame about the pivot and the pivot's displacement (mm), see
`drrreg.registration.pose_from_x`.  `pose_standard_errors` turns ``C`` into
what a reader wants: rotations about the bone's own axes and about each
beam, and translations along and across each beam.

Examples
--------
>>> import numpy as np
>>> J = np.eye(2); r = np.array([0.1, -0.1, 0.2, 0.0])
>>> cov = covariance_from_residuals(r, np.vstack([J, J]))
>>> cov.shape
(2, 2)
"""

from __future__ import annotations

import numpy as np

from .errors import InputError

__all__ = ["MIN_SAMPLES_PER_PARAMETER", "correlation_inflation", "covariance_from_hessian", "covariance_from_residuals",
           "hessian", "derivatives", "pose_standard_errors"]


#: The fewest effective (independent) residuals per parameter that `covariance_from_residuals` assumes.
MIN_SAMPLES_PER_PARAMETER = 10


def covariance_from_residuals(residuals, jacobian, runs=None) -> np.ndarray:
    """Gauss-Newton covariance ``s^2 (J^T J)^+`` with ``s^2 = sum r^2 / (n / tau - p)``.

    With ``n`` residuals correlated over ``tau`` samples the fit's variance is
    ``tau`` times that of independent ones, and the residuals keep about
    ``n - p tau`` samples' worth of the noise: both give this ``s^2``.  As
    ``tau`` is estimated from the residuals, which lack the slow part of the
    errors that the fit absorbed, short outlines with errors correlated over
    many pixels get intervals somewhat narrow (``benchmarks/uncertainty_coverage.py``).

    Parameters
    ----------
    residuals : (n,) array_like
    jacobian : (n, p) array_like
    runs : sequence of int, optional
        Lengths of the consecutive runs of `residuals` that are ordered
        samples along a curve (e.g. one outline per view), whose neighbours
        may be correlated: ``tau`` is their `correlation_inflation`.  None:
        independent residuals (``tau = 1``).

    ``tau`` is at most ``n / (MIN_SAMPLES_PER_PARAMETER p)``.  Directions the
    residuals do not constrain get an infinite variance (pseudo-inverse of the
    constrained part; ``inf`` on the rest), and so does everything when there
    are no more samples than parameters.

    Examples
    --------
    Residuals that repeat each value 4 times carry a quarter of the information:

    >>> rng = np.random.default_rng(0)
    >>> r = np.repeat(rng.normal(size=500), 4)
    >>> J = np.ones((2000, 1))
    >>> wide = covariance_from_residuals(r, J, runs=[2000])[0, 0] / covariance_from_residuals(r, J)[0, 0]
    >>> bool(3 < wide < 5)
    True
    """
    r = np.asarray(residuals, dtype=float).ravel()
    J = np.asarray(jacobian, dtype=float)
    n, p = J.shape
    if len(r) != n:
        raise InputError(f"{len(r)} residuals but a Jacobian of {n} rows")
    # Residuals correlated over a whole outline are a systematic error of the model or the target, which
    # no interval covers; at most n / (MIN_SAMPLES_PER_PARAMETER p), or it would call the pose unconstrained.
    tau = 1.0 if runs is None else min(correlation_inflation(r, runs), max(n / (MIN_SAMPLES_PER_PARAMETER * p), 1.0))
    if n / tau <= p:
        return np.full((p, p), np.inf)
    s2 = float(r @ r) / (n / tau - p)
    return s2 * _inverse(J.T @ J)


def correlation_inflation(residuals, runs) -> float:
    """How many neighbouring residuals one independent error spans: ``tau = 1 + 2 sum_k rho_k`` (>= 1).

    ``rho_k`` is the residuals' autocorrelation at lag ``k`` within each run
    (pooled over runs, about zero: residuals at a least-squares optimum have
    no mean to remove), summed over lags while the sums of pairs of lags ``rho_2m + rho_2m+1``
    stay positive (Geyer's initial positive sequence; this stops before the noise
    of long lags adds up).  The variance of a fit to ``n`` such residuals is
    ``tau`` times that of ``n`` independent ones.

    Parameters
    ----------
    residuals : (n,) array_like
    runs : sequence of int
        Lengths of the consecutive ordered runs; they sum to ``n``.
    """
    r = np.asarray(residuals, dtype=float).ravel()
    runs = [int(k) for k in runs]
    if sum(runs) != len(r) or min(runs, default=0) < 0:
        raise InputError(f"runs of {sum(runs)} residuals for {len(r)} residuals")
    pieces = np.split(r, np.cumsum(runs)[:-1])
    c0 = float(r @ r) / max(len(r), 1)
    if not c0 > 0:
        return 1.0
    longest = max(len(piece) for piece in pieces)

    def rho(lag: int) -> float:
        pairs = [(piece[:-lag], piece[lag:]) for piece in pieces if len(piece) > lag]
        count = sum(len(a) for a, _ in pairs)
        return sum(float(a @ b) for a, b in pairs) / count / c0 if count else 0.0

    tau, lag = -1.0, 0
    while lag + 1 < longest // 2:
        pair = (1.0 if lag == 0 else rho(lag)) + rho(lag + 1)
        if pair <= 0:
            break
        tau += 2.0 * pair
        lag += 2
    return max(tau, 1.0)


def covariance_from_hessian(value: float, hess, n_samples: float) -> np.ndarray:
    """``C = 2 f / (n - p) H^-1`` for an objective ``f`` that behaves as a sum of ``n`` squared residuals."""
    H = np.asarray(hess, dtype=float)
    p = H.shape[0]
    if not n_samples > p:
        return np.full((p, p), np.inf)
    return 2.0 * max(float(value), 0.0) / (n_samples - p) * _inverse(0.5 * (H + H.T))


def _inverse(A: np.ndarray) -> np.ndarray:
    """Inverse of a symmetric positive semi-definite matrix; unconstrained directions get inf."""
    w, V = np.linalg.eigh(A)
    tol = max(w.max(initial=0.0), 0.0) * 1e-10
    if np.all(w > tol):
        return (V / w) @ V.T
    inv = (V[:, w > tol] / w[w > tol]) @ V[:, w > tol].T
    free = np.abs(V[:, w <= tol]).sum(axis=1) > 1e-9
    inv[free, :] = np.inf
    inv[:, free] = np.inf
    return inv


def hessian(fun, x, step) -> np.ndarray:
    """Central finite-difference Hessian of ``fun`` at ``x`` with per-coordinate steps."""
    return derivatives(fun, x, step)[2]


def derivatives(fun, x, step) -> tuple[float, np.ndarray, np.ndarray]:
    """``fun(x)``, its gradient and its Hessian by central finite differences with per-coordinate steps.

    ``1 + 2 p^2`` evaluations for ``p`` coordinates; the gradient costs
    nothing beyond the Hessian's.
    """
    x = np.asarray(x, dtype=float)
    h = np.broadcast_to(np.asarray(step, dtype=float), x.shape)
    p = len(x)
    f0 = fun(x)
    g, H = np.empty(p), np.empty((p, p))
    e = np.eye(p) * h
    for i in range(p):
        up, down = fun(x + e[i]), fun(x - e[i])
        g[i] = (up - down) / (2 * h[i])
        H[i, i] = (up - 2 * f0 + down) / h[i] ** 2
        for j in range(i):
            H[i, j] = H[j, i] = (fun(x + e[i] + e[j]) - fun(x + e[i] - e[j]) - fun(x - e[i] + e[j])
                                 + fun(x - e[i] - e[j])) / (4 * h[i] * h[j])
    return float(f0), g, H


def _std(direction, block) -> float:
    d = np.asarray(direction, dtype=float)
    with np.errstate(invalid="ignore"):
        var = float(d @ block @ d)
    return float(np.sqrt(var)) if np.isfinite(var) and var >= 0 else float("inf")


def pose_standard_errors(covariance, world_from_mesh, beams_world: dict) -> dict:
    """Per-DOF standard errors (deg, mm) of a pose from the covariance of ``x = (r deg, t mm)``.

    Parameters
    ----------
    covariance : (6, 6) array_like
        Of the search coordinates (further SID columns, if any, are ignored).
    world_from_mesh : (4, 4) array_like
        The pose (its rotation gives the bone's own axes).
    beams_world : dict[str, (3,) array_like]
        Per view, the beam's direction at the bone (source to bone), world frame.

    Returns
    -------
    dict
        ``rotation_bone_deg`` (about the mesh frame's x, y, z), and per view
        ``views[name]``: ``rotation_about_beam_deg``, ``translation_along_beam_mm``
        (depth) and ``translation_across_beam_mm`` (the larger of the two
        in-plane directions).
    """
    C = np.asarray(covariance, dtype=float)[:6, :6]
    R = np.asarray(world_from_mesh, dtype=float)[:3, :3]
    rot, trans = C[:3, :3], C[3:, 3:]
    out = {"rotation_bone_deg": [_std(R[:, k], rot) for k in range(3)], "views": {}}
    for name, beam in beams_world.items():
        d = np.asarray(beam, dtype=float)
        d = d / np.linalg.norm(d)
        across = np.linalg.svd(np.eye(3) - np.outer(d, d))[0][:, :2]  # two unit vectors across the beam
        out["views"][name] = {
            "rotation_about_beam_deg": _std(d, rot),
            "translation_along_beam_mm": _std(d, trans),
            "translation_across_beam_mm": max(_std(across[:, 0], trans), _std(across[:, 1], trans)),
        }
    return out
