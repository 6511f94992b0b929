import numpy as np
import pytest

from drrreg.optimize import LEAST_SQUARES, least_squares, minimize


def quadratic(x):
    return float(((np.asarray(x) - [0.3, -0.2, 0.1]) ** 2).sum())


@pytest.mark.parametrize("algorithm", ["GN_CRS2_LM", "GN_ISRES", "LN_BOBYQA", "LN_SBPLX", "LN_NELDERMEAD"])
def test_finds_the_minimum_and_traces_history(algorithm):
    budget = 3000 if algorithm.startswith("GN") else 400
    res = minimize(quadratic, [-1] * 3, [1] * 3, [0.9, 0.9, 0.9], algorithm, budget, seed=1,
                   xtol_abs=1e-8 if algorithm.startswith("LN") else None)
    np.testing.assert_allclose(res.x, [0.3, -0.2, 0.1], atol=0.05 if algorithm == "GN_ISRES" else 1e-3)
    assert res.evaluations == len(res.history) <= budget + 5
    assert np.all(np.diff(res.history) <= 0) and res.history[-1] == res.value


def test_same_seed_same_result_other_seed_differs():
    a = minimize(quadratic, [-1] * 3, [1] * 3, [0, 0, 0], "GN_CRS2_LM", 200, seed=7)
    b = minimize(quadratic, [-1] * 3, [1] * 3, [0, 0, 0], "GN_CRS2_LM", 200, seed=7)
    c = minimize(quadratic, [-1] * 3, [1] * 3, [0, 0, 0], "GN_CRS2_LM", 200, seed=8)
    np.testing.assert_array_equal(a.x, b.x)
    np.testing.assert_array_equal(a.history, b.history)
    assert not np.array_equal(a.history, c.history)


def test_exceptions_in_the_objective_come_back_unchanged():
    calls = []

    def boom(x):
        calls.append(1)
        if len(calls) == 5:
            raise KeyError("from the objective")
        return 1.0

    with pytest.raises(KeyError, match="from the objective"):
        minimize(boom, [-1, -1], [1, 1], [0, 0], "LN_BOBYQA", 100)
    assert len(calls) == 5


def test_non_finite_values_do_not_win():
    def f(x):
        return np.nan if x[0] > 0.5 else float((x[0] - 0.2) ** 2)

    res = minimize(f, [-1], [1], [0.45], "LN_NELDERMEAD", 200, xtol_abs=1e-9, initial_step=0.3)
    assert abs(res.x[0] - 0.2) < 1e-3 and np.isfinite(res.value)


@pytest.mark.parametrize("lower, upper, x0, message", [
    ([1, -1], [1, 1], [1, 0], "upper bound must exceed"),
    ([1, -1], [0, 1], [0.5, 0], "upper bound must exceed"),
    ([-1, -1], [1, 1], [2, 0], "outside the bounds"),
    ([-1, np.nan], [1, 1], [0, 0], "finite"),
    ([-1], [1, 1], [0, 0], "2 values"),
])
def test_bad_bounds(lower, upper, x0, message):
    with pytest.raises(ValueError, match=message):
        minimize(quadratic, lower, upper, x0, "LN_BOBYQA", 10)


def test_unknown_algorithm_and_budget():
    with pytest.raises(ValueError, match="unknown optimisation algorithm"):
        minimize(quadratic, [-1] * 3, [1] * 3, [0] * 3, "GA_MATLAB", 10)
    with pytest.raises(ValueError, match="max_evals"):
        minimize(quadratic, [-1] * 3, [1] * 3, [0] * 3, "LN_BOBYQA", 0)


def test_the_objective_is_released_after_the_run():
    import gc
    import weakref

    class Objective:
        def __call__(self, x):
            return quadratic(x)

    fun = Objective()
    alive = weakref.ref(fun)
    minimize(fun, [-1] * 3, [1] * 3, [0] * 3, "LN_BOBYQA", 20)
    del fun
    gc.collect()
    assert alive() is None


def rosenbrock_residuals(x):
    """Rosenbrock as a sum of squares: minimum 0 at (1, 1)."""
    f = np.array([10.0 * (x[1] - x[0] ** 2), 1.0 - x[0]])
    return f, np.array([[-20.0 * x[0], 10.0], [-1.0, 0.0]])


def test_least_squares_converges_in_few_evaluations_and_traces_history():
    res = least_squares(rosenbrock_residuals, [-2, -2], [2, 2], [-1.2, 1.0], max_evals=100)
    np.testing.assert_allclose(res.x, [1.0, 1.0], atol=1e-8)
    assert res.value < 1e-16 and res.algorithm == LEAST_SQUARES
    assert res.evaluations == len(res.history) < 40  # BOBYQA needs hundreds here
    assert np.all(np.diff(res.history) <= 0) and res.history[-1] == res.value


def test_least_squares_respects_bounds_and_budget():
    res = least_squares(rosenbrock_residuals, [-2, -2], [0.5, 2], [-1.2, 1.0], max_evals=100)
    assert res.x[0] <= 0.5 and res.x[0] == pytest.approx(0.5, abs=1e-6)
    short = least_squares(rosenbrock_residuals, [-2, -2], [2, 2], [-1.2, 1.0], max_evals=3)
    assert short.evaluations <= 3 and short.status == "max evaluations reached"


def test_least_squares_refuses_bad_input():
    with pytest.raises(ValueError, match="upper bound must exceed"):
        least_squares(rosenbrock_residuals, [1, 1], [0, 2], [0.5, 1.5])
    with pytest.raises(ValueError, match="not finite"):
        least_squares(lambda x: (np.array([np.nan]), np.zeros((1, 2))), [-1, -1], [1, 1], [0, 0])
    with pytest.raises(ValueError, match="optimize.least_squares"):
        minimize(quadratic, [-1] * 3, [1] * 3, [0, 0, 0], LEAST_SQUARES)


def test_least_squares_refuses_residuals_that_change_length():
    calls = []

    def growing(x):
        calls.append(1)
        return np.ones(len(calls)) * x[0], np.ones((len(calls), 1))

    with pytest.raises(ValueError, match="residuals of length 2"):
        least_squares(growing, [-1], [1], [0.5])
