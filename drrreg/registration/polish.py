"""At the optimum: the pose's covariance, a Newton step and a line search that polish it, SID profiles."""

from __future__ import annotations

import numpy as np

from .. import objectives as obj
from ..uncertainty import covariance_from_hessian, covariance_from_residuals, derivatives
from .problem import Problem

__all__ = ["covariance_and_polish", "beam_directions", "sid_profile"]


#: Finite-difference steps of the Hessian: rotation deg, translation mm, SID mm.  Wide enough that
#: the renders' sampling noise (about 3e-5 in a volume DRR's gradient correlation) stays small against
#: the second differences of the flattest direction: at 0.05 deg it made a humerus's axial rotation
#: look 3x better determined than it is; 0.25 and 0.5 agree within 2%.
_HESSIAN_STEP = (0.25, 0.25, 0.5)


#: The Newton step's longest move (deg and mm in x, Euclidean) trusted, and the line search along the
#: flattest direction after it: samples over +/- this (deg or mm along a unit direction).
_NEWTON_REACH = 2.0
_VALLEY_SPAN, _VALLEY_SAMPLES = 1.5, 9


def covariance_and_polish(problem: Problem, x, value: float, lower, upper, values: list) -> tuple[np.ndarray, np.ndarray]:
    """The covariance of the search coordinates at the optimum x (see `drrreg.uncertainty`), and x polished.

    Without residuals the objective's finite-difference derivatives give the
    covariance, a Newton step from x (`_newton_step`) and then a line search
    along the Hessian's flattest direction (`_along_flattest`); x is returned
    unchanged where neither lowers the objective.  The objective's value at
    every evaluation is appended to `values` (the registration's history).
    """
    if problem.least_squares:
        f, jacobian = problem.residuals(x)
        values.append(float(f @ f))
        # each view's residuals run along its outline, where neighbouring errors are correlated
        runs = [len(obj.contour_points(problem.targets[n])) for n in problem.views(x)]
        return covariance_from_residuals(f, jacobian, runs), x

    def evaluate(y):
        values.append(problem(y))
        return values[-1]

    x = np.asarray(x, dtype=float)
    step = np.r_[[_HESSIAN_STEP[0]] * 3, [_HESSIAN_STEP[1]] * 3, [_HESSIAN_STEP[2]] * (len(x) - 6)]
    value, gradient, H = derivatives(evaluate, x, step)
    x, value = _newton_step(evaluate, x, value, gradient, H, lower, upper)
    x, value = _along_flattest(evaluate, x, value, H, lower, upper)
    return covariance_from_hessian(value, H, problem.sample_count()), x


def _newton_step(problem, x, value: float, gradient, hess, lower, upper) -> tuple[np.ndarray, float]:
    """The lowest of x and two points along its Newton direction, with that point's objective.

    A derivative-free search stops anywhere along a valley whose floor falls
    little between its last steps: a long bone's axial rotation under
    gradient correlation is 30-100x flatter than the other directions, and
    BOBYQA stopped up to 1 deg along it on the realistic-radiograph benchmark
    while the objective still fell 1e-3 towards the truth, 200x the DRR's
    sampling noise.  The Hessian's curvatures, made positive (1e-6 of the
    largest at least) and the step cut to `_NEWTON_REACH`, give the direction;
    its full step and the vertex of the parabola through x (value and slope)
    and that step's value are tried, inside the bounds.
    """
    w, V = np.linalg.eigh(0.5 * (hess + hess.T))
    w = np.maximum(np.abs(w), 1e-6 * np.abs(w).max(initial=0.0))
    if not np.all(np.isfinite(w)) or not np.all(np.isfinite(gradient)) or not w.max() > 0:
        return x, value
    direction = -(V / w) @ (V.T @ gradient)
    direction *= min(1.0, _NEWTON_REACH / max(float(np.linalg.norm(direction)), 1e-300))
    slope = float(gradient @ direction)
    if not slope < 0:
        return x, value
    best = (value, x)
    full = np.clip(x + direction, lower, upper)
    f1 = problem(full)
    best = min(best, (f1, full), key=lambda c: c[0])
    curvature = f1 - value - slope  # of f(x + a d) = value + slope a + curvature a^2
    if curvature > 0 and -slope / (2 * curvature) < 0.9:
        vertex = np.clip(x - slope / (2 * curvature) * direction, lower, upper)
        best = min(best, (problem(vertex), vertex), key=lambda c: c[0])
    return best[1], best[0]


def _along_flattest(problem, x, value: float, hess, lower, upper) -> tuple[np.ndarray, float]:
    """x moved to the lowest of samples along the Hessian's flattest direction and their parabola's vertex.

    The valley of a long bone's axial rotation holds shallow minima a few
    tenths of a degree apart: BOBYQA and the Newton step stayed in one
    0.18 deg from, and 1.2e-4 above, the lowest on the realistic-radiograph
    benchmark.  Samples spread over +/- `_VALLEY_SPAN`
    step over them.  Returns ``(x, value)``, unchanged if nothing is lower.
    """
    direction = np.linalg.eigh(0.5 * (hess + hess.T))[1][:, 0]
    ts = np.array([t for t in np.linspace(-_VALLEY_SPAN, _VALLEY_SPAN, _VALLEY_SAMPLES)
                   if np.all((lower <= x + t * direction) & (x + t * direction <= upper))])
    if len(ts) < 3:
        return x, value
    f = np.array([value if t == 0 else problem(x + t * direction) for t in ts])
    a, b, _ = np.polyfit(ts, f, 2)
    vertex = float(np.clip(-b / (2 * a), ts.min(), ts.max())) if a > 0 else float(ts[np.argmin(f)])
    candidates = [(problem(x + vertex * direction), vertex), (float(f.min()), float(ts[np.argmin(f)]))]
    lowest, t = min(candidates)
    return (x + t * direction, lowest) if lowest < value else (x, value)


def beam_directions(fluoroscopes: dict, point_world) -> dict:
    """Per view, the unit direction of the ray from the X-ray source through `point_world` (mm)."""
    out = {}
    for name, f in fluoroscopes.items():
        d = np.asarray(point_world, dtype=float) - f.source_position_mm if f.projection == "perspective" \
            else np.asarray(f.direction, dtype=float)
        out[name] = d / np.linalg.norm(d)
    return out


def sid_profile(problem, x, index, lower, upper, half_width_mm: float = 20.0, samples: int = 11) -> dict:
    """The objective along one SID parameter about the optimum, the others fixed."""
    offsets = np.linspace(max(lower[index], x[index] - half_width_mm), min(upper[index], x[index] + half_width_mm),
                          samples)
    values = []
    for offset in offsets:
        xi = np.array(x, dtype=float)
        xi[index] = offset
        values.append(problem(xi))
    values = np.asarray(values)
    nominal = problem.fluoroscopes[problem.sid_views[index - 6]].source_to_image_mm
    curvature = float(np.polyfit(offsets - x[index], values, 2)[0])
    rise = 0.1 * max(float(values.min()), 1e-12)
    return {"sid_mm": (nominal + offsets).tolist(), "objective": values.tolist(), "curvature": curvature,
            "uncertainty_mm": float(np.sqrt(rise / curvature)) if curvature > 0 else float("inf")}
