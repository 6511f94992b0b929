"""Bounded minimisation, seeded and traced: nlopt, and least squares for sums of squares.

`minimize` runs one nlopt algorithm on a scalar function inside box bounds
and returns a `StageResult` with the best point, the number of evaluations,
the wall time and the convergence history (best value after each
evaluation).  Global algorithms (``GN_*``) search the whole box; local ones
(``LN_*``) refine from a start point.  The same seed gives the same result.

`least_squares` refines a sum of squares whose residuals come with their
Jacobian (scipy's bounded trust-region Gauss-Newton, ``"trf"``): where it
applies it needs tens of evaluations where the derivative-free local
algorithms need hundreds.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import nlopt
import numpy as np
import scipy.optimize

__all__ = ["GLOBAL_ALGORITHMS", "LEAST_SQUARES", "LOCAL_ALGORITHMS", "StageResult", "least_squares", "minimize"]

GLOBAL_ALGORITHMS = ("GN_CRS2_LM", "GN_ISRES", "GN_ESCH", "GN_DIRECT_L", "GN_DIRECT_L_RAND", "GN_MLSL_LDS")
LEAST_SQUARES = "least_squares"
LOCAL_ALGORITHMS = ("LN_BOBYQA", "LN_SBPLX", "LN_NELDERMEAD", "LN_COBYLA", "LN_NEWUOA_BOUND", "LN_PRAXIS",
                    LEAST_SQUARES)

_RESULTS = {
    nlopt.SUCCESS: "success", nlopt.STOPVAL_REACHED: "stopval reached", nlopt.FTOL_REACHED: "ftol reached",
    nlopt.XTOL_REACHED: "xtol reached", nlopt.MAXEVAL_REACHED: "max evaluations reached",
    nlopt.MAXTIME_REACHED: "time limit reached", nlopt.FORCED_STOP: "stopped",
}


@dataclass
class StageResult:
    """Outcome of one optimisation stage.

    Attributes
    ----------
    algorithm : str
    x : ndarray
        Best point found.
    value : float
        Objective at `x`.
    evaluations : int
    seconds : float
    status : str
        Why nlopt stopped (e.g. ``"max evaluations reached"``, ``"xtol reached"``).
    history : ndarray
        Best value so far after each evaluation, shape (evaluations,).
    """

    algorithm: str
    x: np.ndarray
    value: float
    evaluations: int
    seconds: float
    status: str
    history: np.ndarray = field(repr=False)


def _released(x, grad) -> float:
    return 0.0


def _algorithm(name: str) -> int:
    known = GLOBAL_ALGORITHMS + LOCAL_ALGORITHMS
    if name == LEAST_SQUARES:
        raise ValueError(f"{LEAST_SQUARES!r} minimises residuals, not a scalar function: use optimize.least_squares")
    if name not in known:
        raise ValueError(f"unknown optimisation algorithm {name!r}: use one of {', '.join(known)}")
    return getattr(nlopt, name)


def _checked(lower, upper, x0, max_evals):
    lower, upper, x0 = (np.asarray(a, dtype=float).ravel() for a in (lower, upper, x0))
    n = len(x0)
    if lower.shape != (n,) or upper.shape != (n,):
        raise ValueError(f"bounds must have {n} values each, like x0")
    if not (np.all(np.isfinite(lower)) and np.all(np.isfinite(upper)) and np.all(np.isfinite(x0))):
        raise ValueError("bounds and start must be finite")
    if np.any(upper <= lower):
        raise ValueError(f"every upper bound must exceed its lower bound (search ranges must be > 0): "
                         f"lower {lower.tolist()}, upper {upper.tolist()}")
    if np.any(x0 < lower) or np.any(x0 > upper):
        raise ValueError("the start point lies outside the bounds")
    if int(max_evals) < 1:
        raise ValueError("max_evals must be at least 1")
    return lower, upper, x0


def minimize(
    fun,
    lower,
    upper,
    x0,
    algorithm: str = "GN_CRS2_LM",
    max_evals: int = 2000,
    seed: int = 0,
    xtol_abs=None,
    ftol_rel: float | None = None,
    ftol_abs: float | None = None,
    stop_value: float | None = None,
    max_seconds: float | None = None,
    initial_step=None,
    population: int | None = None,
) -> StageResult:
    """Minimise ``fun(x) -> float`` inside ``lower <= x <= upper``.

    Parameters
    ----------
    fun : callable
        Objective; it should return a finite float everywhere in the box (a
        non-finite value is replaced by the largest value seen, times 10).
    lower, upper : array_like, shape (n,)
        Bounds; ``lower < upper`` elementwise.
    x0 : array_like, shape (n,)
        Start (local algorithms) or first point (global ones).
    algorithm : str
        One of `GLOBAL_ALGORITHMS` or `LOCAL_ALGORITHMS`.
    max_evals : int
        Evaluation budget.
    seed : int
        Seed of nlopt's random generator (global algorithms are stochastic).
    xtol_abs, ftol_rel, ftol_abs, stop_value, max_seconds : optional
        Further stopping criteria (per-coordinate absolute step; relative and
        absolute change of the objective; a value good enough to stop at;
        wall time).
    initial_step : array_like, optional
        First step of local algorithms per coordinate (default: a tenth of the box).
    population : int, optional
        Population of CRS2, ISRES, ESCH (nlopt's default otherwise).

    Raises
    ------
    ValueError
        Bad bounds, start outside the bounds, unknown algorithm, no budget.
    Exception
        Whatever `fun` raised, re-raised after nlopt has stopped cleanly.
    """
    lower, upper, x0 = _checked(lower, upper, x0, max_evals)
    n = len(x0)
    opt = nlopt.opt(_algorithm(algorithm), n)
    nlopt.srand(int(seed))
    opt.set_lower_bounds(lower)
    opt.set_upper_bounds(upper)
    opt.set_maxeval(int(max_evals))
    if xtol_abs is not None:
        opt.set_xtol_abs(np.broadcast_to(np.asarray(xtol_abs, dtype=float), (n,)).copy())
    if ftol_rel is not None:
        opt.set_ftol_rel(float(ftol_rel))
    if ftol_abs is not None:
        opt.set_ftol_abs(float(ftol_abs))
    if stop_value is not None:
        opt.set_stopval(float(stop_value))
    if max_seconds is not None:
        opt.set_maxtime(float(max_seconds))
    if population is not None and algorithm in ("GN_CRS2_LM", "GN_ISRES", "GN_ESCH"):
        opt.set_population(int(population))
    if algorithm.startswith("LN_"):
        step = (upper - lower) / 10.0 if initial_step is None else np.broadcast_to(np.asarray(initial_step, float), (n,))
        opt.set_initial_step(np.asarray(step, dtype=float).copy())

    history: list[float] = []
    best = {"value": np.inf, "x": x0.copy(), "worst": 1.0}
    failure: list[BaseException] = []

    def wrapped(x, grad):
        try:
            value = float(fun(x))
        except BaseException as exc:  # re-raised below; nlopt cannot carry Python exceptions
            failure.append(exc)
            opt.force_stop()
            return float(best["worst"])
        if not np.isfinite(value):
            value = 10.0 * best["worst"]
        best["worst"] = max(best["worst"], abs(value))
        if value < best["value"]:
            best["value"], best["x"] = value, np.array(x, dtype=float)
        history.append(best["value"])
        return value

    opt.set_min_objective(wrapped)
    start = time.perf_counter()
    try:
        opt.optimize(x0)
        status = _RESULTS.get(opt.last_optimize_result(), str(opt.last_optimize_result()))
    except nlopt.RoundoffLimited:
        status = "roundoff limited"
    except (nlopt.ForcedStop, SystemError):
        status = "stopped"
    finally:
        # The callback refers to `opt` (force_stop) and nlopt's C++ side to the callback: a
        # cycle the garbage collector cannot see.  Replacing the callback breaks it, so that
        # the objective (renders, targets, meshes) is freed.
        opt.set_min_objective(_released)
    seconds = time.perf_counter() - start
    if failure:
        raise failure[0]
    return StageResult(algorithm, best["x"], float(best["value"]), len(history), seconds, status, np.asarray(history))


def least_squares(residuals, lower, upper, x0, max_evals: int = 100, xtol: float = 1e-10,
                  ftol: float = 1e-10) -> StageResult:
    """Minimise ``sum(f(x)^2)`` inside ``lower <= x <= upper`` by bounded Gauss-Newton.

    scipy's trust-region reflective least squares (``method="trf"``) with
    the Jacobian given by `residuals`.

    Parameters
    ----------
    residuals : callable
        ``residuals(x) -> (f, J)``: residual vector (m,) and its Jacobian
        (m, n), with the same m everywhere in the box.
    lower, upper, x0 : array_like, shape (n,)
        Bounds and start.
    max_evals : int
        Budget of `residuals` calls.
    xtol, ftol : float
        Stop when a step is below ``xtol (xtol + |x|)``, or the sum of squares
        changes by less than ``ftol`` times itself.

    Returns
    -------
    StageResult
        ``value`` is ``sum(f^2)``; ``history`` the best value after each call.

    Raises
    ------
    ValueError
        Bad bounds or start, no budget, or residuals that are not finite or
        whose length changes.
    """
    lower, upper, x0 = _checked(lower, upper, x0, max_evals)
    history: list[float] = []
    best = {"value": np.inf, "x": x0.copy()}
    cache: dict = {}
    size: dict = {}

    def evaluate(x):
        key = np.asarray(x, dtype=float).tobytes()
        if key not in cache:
            f, jac = residuals(np.array(x, dtype=float))
            f, jac = np.asarray(f, dtype=float), np.asarray(jac, dtype=float)
            if not (np.all(np.isfinite(f)) and np.all(np.isfinite(jac))):
                raise ValueError("least_squares: the residuals or their Jacobian are not finite")
            if (history and len(f) != size["m"]) or jac.shape != (len(f), len(x0)):
                raise ValueError(f"least_squares: residuals of length {len(f)} and a Jacobian of shape {jac.shape}; "
                                 f"expected {size['m'] if history else len(f)} and ({len(f)}, {len(x0)})")
            size["m"] = len(f)
            value = float(np.dot(f, f))
            if value < best["value"]:
                best["value"], best["x"] = value, np.array(x, dtype=float)
            history.append(best["value"])
            cache.clear()  # scipy asks for the Jacobian of the point it just evaluated
            cache[key] = (f, jac)
        return cache[key]

    start = time.perf_counter()
    if len(evaluate(x0)[0]) == 0:
        return StageResult(LEAST_SQUARES, x0, 0.0, 1, time.perf_counter() - start, "no residuals", np.asarray(history))
    # lsmr: the exact solver's dense SVD of the tall Jacobian costs tens of ms on a busy machine (BLAS threads)
    res = scipy.optimize.least_squares(lambda x: evaluate(x)[0], x0, jac=lambda x: evaluate(x)[1],
                                       bounds=(lower, upper), method="trf", tr_solver="lsmr", xtol=xtol, ftol=ftol,
                                       gtol=None, max_nfev=max(int(max_evals) - 1, 1))
    status = {0: "max evaluations reached", 2: "ftol reached", 3: "xtol reached", 4: "ftol reached"}.get(
        res.status, res.message)
    return StageResult(LEAST_SQUARES, best["x"], float(best["value"]), len(history), time.perf_counter() - start,
                       status, np.asarray(history))
