"""The reduced-space contract and its one driver, on problems whose solutions are known exactly.

A smoothed, bound-constrained field fit J(m) = 1/2 |m - c|^2 + mu/2 |D m|^2 (D: first differences along a
chain) with m in [0, 0.9] stands in for a contraction field of 10^4 vertex values: it is checked by its KKT
conditions, the Gauss-Newton path by its sparse pattern, the memory of L-BFGS by tracemalloc, failed
evaluations by a wall the forward model cannot cross.
"""
from __future__ import annotations

import tracemalloc

import numpy as np
import pytest
import scipy.sparse as sp

from cardiac_nlp.errors import ConvergenceError, InputError
from cardiac_nlp.nlp.controls import Controls, Scaling
from cardiac_nlp.nlp.minimize import minimize, minimize_ipopt, minimize_slsqp
from cardiac_nlp.nlp.reduced import Evaluation, ReducedFunctional, taylor_test
from cardiac_nlp.nlp.result import FitResult


class SmoothedField(ReducedFunctional):
    """J(m) = 1/2 |m - c|^2 + mu/2 |D m|^2 over one field block with bounds [0, 0.9]."""

    supports_gauss_newton = True
    supports_hessp = True

    def __init__(self, n: int, mu: float = 2.0, seed: int = 0, wall: float | None = None):
        super().__init__(Controls([("gamma", n)], lower=0.0, upper=0.9))
        rng = np.random.default_rng(seed)
        self.c = rng.uniform(-0.5, 1.5, n)
        D = sp.diags([-np.ones(n - 1), np.ones(n - 1)], [0, 1], shape=(n - 1, n), format="csr")
        self.mu = mu
        self.H = (sp.identity(n, format="csr") + mu * (D.T @ D)).tocsr()
        self.wall = wall
        self.gauss_newton_calls = 0

    def compute(self, m, *, gradient, gauss_newton):
        if self.wall is not None and m[0] > self.wall:
            raise ConvergenceError("simulated Newton failure beyond the wall")
        r = self.H @ m - self.c
        value = 0.5 * float(m @ (self.H @ m)) - float(self.c @ m) + 0.5 * float(self.c @ self.c)
        g = r if gradient else None
        G = None
        if gauss_newton:
            self.gauss_newton_calls += 1
            G = self.H
        return Evaluation(value, g, G, report={"residual_norm": float(np.linalg.norm(r))})

    def gauss_newton_pattern(self):
        H = sp.tril(self.H).tocoo()
        return H.row, H.col

    def hessp(self, m, v):
        return self.H @ v


class RecordedField(SmoothedField):
    """SmoothedField that keeps every point it is evaluated at."""

    def __init__(self, *a, **k):
        super().__init__(*a, **k)
        self.points = []

    def compute(self, m, *, gradient, gauss_newton):
        self.points.append(np.array(m))
        return super().compute(m, gradient=gradient, gauss_newton=gauss_newton)


def kkt_violation(rf: SmoothedField, m) -> float:
    """|m - P(m - grad J(m))|_inf, P the projection on the bounds: zero exactly at the bound-constrained
    minimiser (an interior-point iterate stays O(mu / z) off its active bounds)."""
    g = rf.H @ m - rf.c
    return float(np.abs(m - np.clip(m - g, rf.controls.lower, rf.controls.upper)).max())


def exact_minimiser(rf: SmoothedField) -> np.ndarray:
    """The bound-constrained minimiser as a bounded linear least-squares problem (SciPy, to 1e-14)."""
    from scipy.optimize import lsq_linear

    n = rf.n_controls
    D = sp.diags([-np.ones(n - 1), np.ones(n - 1)], [0, 1], shape=(n - 1, n), format="csr")
    A = sp.vstack([sp.identity(n), np.sqrt(rf.mu) * D]).tocsr()
    b = np.concatenate([rf.c, np.zeros(n - 1)])
    return lsq_linear(A, b, bounds=(0.0, 0.9), lsmr_tol=1e-14, tol=1e-14, method="trf").x


def test_controls_split_join_bounds_and_names():
    c = Controls([("a", 1), ("b", 1), ("gamma", 4)], lower=[0.1, 0.2, 0.0], upper=np.inf)
    assert c.n == 6 and not c.scalar and c.sizes == (1, 1, 4)
    assert np.allclose(c.lower, [0.1, 0.2, 0, 0, 0, 0])
    parts = c.split(np.arange(6.0))
    assert parts["a"] == 0.0 and parts["b"] == 1.0 and np.allclose(parts["gamma"], [2, 3, 4, 5])
    assert np.allclose(c.join({"a": 1.0, "b": 2.0, "gamma": 0.5}), [1, 2, 0.5, 0.5, 0.5, 0.5])
    assert c.entry_name(0) == "a" and c.entry_name(3) == "gamma[1]"
    assert c.active_bounds([0.1, 1.0, 0.0, 0.3, 0.0, 0.2]) == ["a", "gamma[0]", "gamma[2]"]
    with pytest.raises(InputError, match="missing control"):
        c.join({"a": 1.0})
    with pytest.raises(InputError, match="lower bound >= upper bound"):
        Controls(["a"], lower=1.0, upper=1.0)
    with pytest.raises(InputError, match="positive upper bounds"):
        Scaling("log").bounds_x(np.zeros(2), np.array([1.0, -1.0]))


def test_cache_counters_and_taylor_remainder_of_the_contract():
    rf = SmoothedField(50)
    m = np.full(50, 0.3)
    v, g = rf.value_and_gradient(m)
    assert rf(m) == v and rf.evaluations == 1 and rf.gradient_evaluations == 1
    rf(m + 0.1)
    assert rf.evaluations == 2 and rf.gradient_evaluations == 1
    res = taylor_test(rf, g, m, np.random.default_rng(1).standard_normal(50))
    # J is quadratic: the second-order remainder is exact h^2 dm.H.dm/2, rate 2 to round-off
    assert res.min_rate == pytest.approx(2.0, abs=1e-6)


def test_lbfgs_solves_a_10000_control_field_in_O_n_memory():
    n = 10_000
    rf = SmoothedField(n)
    tracemalloc.start()
    res = minimize_ipopt(rf, np.full(n, 0.45), hessian="limited-memory", scaling="none",
                         options={"tol": 1e-10, "acceptable_tol": 1e-10, "limited_memory_max_history": 6})
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert isinstance(res, FitResult) and res.success and res.space == "reduced"
    assert res.optimizer == "ipopt-lbfgs" and rf.gauss_newton_calls == 0
    m = np.asarray(res.params["gamma"])
    assert m.shape == (n,) and m.min() >= 0.0 and m.max() <= 0.9
    assert kkt_violation(rf, m) < 2e-4
    # both bounds are active somewhere, and the field summaries say so per block
    assert (m < 1e-6).sum() > 100 and (m > 0.9 - 1e-6).sum() > 100
    assert res.active_bounds and res.active_bounds[0].startswith("gamma: ")
    # Python-side memory of the whole fit: a few dozen vectors, nowhere near one n x n matrix (800 MB)
    assert peak < 400 * 8 * n, peak
    assert "params" not in res.history[-1]  # iterates of large problems are not kept in the history
    lower = np.asarray(res.multipliers["lower"]["gamma"])
    assert lower.shape == (n,) and np.all(lower >= -1e-8)


def test_gauss_newton_uses_the_sparse_pattern_and_converges_in_few_iterations():
    n = 2_000
    rf = SmoothedField(n)
    tight = {"tol": 1e-12, "acceptable_tol": 1e-12}
    lbfgs = minimize_ipopt(rf, np.full(n, 0.45), scaling="none", options=tight)
    gn = minimize_ipopt(rf, np.full(n, 0.45), hessian="gauss-newton", scaling="none", options=tight)
    assert gn.success and gn.optimizer == "ipopt-gauss-newton" and rf.gauss_newton_calls > 0
    assert gn.iterations < lbfgs.iterations
    exact = exact_minimiser(rf)
    for res in (gn, lbfgs):
        m = np.asarray(res.params["gamma"])
        assert np.abs(m - exact).max() < 1e-6 and kkt_violation(rf, m) < 1e-6
        assert res.objective == pytest.approx(rf(exact), rel=1e-8)


def test_warm_start_with_multipliers_keeps_a_start_at_the_optimum_of_a_nearby_problem():
    """A refit of slightly changed data from the old optimum: with the old bound multipliers IPOPT stays near
    it (few iterations, the objective never above its start); without them a fresh barrier first moves the
    start into the interior.  Both reach the new minimiser."""
    n = 2_000
    rf = SmoothedField(n)
    opts = {"bound_push": 1e-6, "bound_frac": 1e-6, "tol": 1e-10, "acceptable_tol": 1e-10}
    first = minimize_ipopt(rf, np.full(n, 0.45), hessian="gauss-newton", scaling="none", options=opts)
    m_old = np.asarray(first.params["gamma"])
    rf.c = rf.c + 1e-3 * np.random.default_rng(1).standard_normal(n)  # the data of the refit
    rf.reset_counters()
    exact = exact_minimiser(rf)
    cold = minimize_ipopt(rf, m_old, hessian="gauss-newton", scaling="none", options=opts)
    warm = minimize_ipopt(rf, m_old, hessian="gauss-newton", scaling="none", options=opts,
                          multipliers=first.multipliers)
    for res in (cold, warm):  # the data moved by 1e-3; both minimisers to 1e-5 (measured 2.9e-6 and 5.0e-6)
        m = np.asarray(res.params["gamma"])
        assert res.success and np.abs(m - exact).max() < 1e-5 and kkt_violation(rf, m) < 1e-5
    assert warm.settings["ipopt_options"]["warm_start_init_point"] == "yes"
    assert warm.iterations <= cold.iterations // 3  # measured 1 against 15
    start = rf(np.clip(m_old, 1e-6, 0.9 - 1e-6))
    assert max(h["objective"] for h in warm.history) <= start * (1 + 1e-9)  # cold: 24 % above its start
    assert max(h["objective"] for h in cold.history) > 1.1 * start


def test_exact_hessian_from_hessian_vector_products_and_slsqp_agree():
    rf = SmoothedField(30, seed=3)
    exact = minimize(rf, np.full(30, 0.45), hessian="exact", scaling="none", options={"tol": 1e-10})
    slsqp = minimize(rf, np.full(30, 0.45), method="slsqp", scaling="none")
    assert exact.optimizer == "ipopt-exact" and slsqp.optimizer == "slsqp" and slsqp.status is None
    assert np.abs(exact.x - slsqp.x).max() < 1e-5
    assert exact.report["residual_norm"] > 0 and "history" in exact.to_dict()
    # log-scaled exact Hessian (chain rule with d2m/dx2) reaches the same point on a strictly positive problem
    rf_pos = SmoothedField(30, seed=3)
    rf_pos.controls = Controls([("gamma", 30)], lower=1e-3, upper=0.9)
    logged = minimize(rf_pos, np.full(30, 0.45), hessian="exact", scaling="log", options={"tol": 1e-10})
    ref = minimize(rf_pos, np.full(30, 0.45), method="slsqp", scaling="none")
    assert np.abs(logged.x - ref.x).max() < 1e-4


def test_failed_evaluations_become_shorter_steps_and_the_start_must_be_solvable():
    rf = SmoothedField(20, seed=5, wall=0.5)
    rf.c[:] = 1.0  # the unconstrained optimum lies beyond the wall at m_0 = 0.5
    res = minimize_ipopt(rf, np.full(20, 0.3), scaling="none", options={"max_iter": 300})
    assert res.counts["failed_evaluations"] > 0 and res.params["gamma"][0] <= 0.5
    assert np.isfinite(res.objective)
    with pytest.raises(ConvergenceError):
        minimize_ipopt(rf, np.full(20, 0.6), scaling="none")
    slsqp = minimize_slsqp(rf, np.full(20, 0.3), scaling="none")
    assert slsqp.params["gamma"][0] <= 0.5 and np.isfinite(slsqp.objective)


def test_trial_step_limit_shortens_steps_without_evaluating_and_keeps_the_minimiser():
    """With ``max_trial_step`` no point farther than the limit from IPOPT's iterate is ever evaluated (the
    driver rejects it before the functional sees it), and the fit reaches the same minimiser."""
    n, limit = 200, 0.05
    tight = {"tol": 1e-12, "acceptable_tol": 1e-12}
    free = minimize_ipopt(SmoothedField(n, seed=7), np.zeros(n), hessian="gauss-newton", scaling="none",
                          options=tight)
    rf = RecordedField(n, seed=7)
    rf.max_trial_step = limit
    res = minimize_ipopt(rf, np.zeros(n), hessian="gauss-newton", scaling="none", options=tight)
    assert res.success and res.counts["step_rejections"] > 0 and "step_rejections" not in free.counts
    steps = [np.abs(b - a).max() for a, b in zip(rf.points, rf.points[1:])]
    # every evaluated point is within the limit of the one before (an iterate or a rejected-free trial)
    assert max(steps) <= limit * (1 + 1e-9), max(steps)
    assert res.iterations > free.iterations  # the limit costs iterations on this cheap problem ...
    exact = exact_minimiser(rf)
    assert np.abs(res.x - exact).max() < 1e-6 and np.abs(free.x - exact).max() < 1e-6  # ... not the answer


def test_the_start_evaluated_before_ipopt_is_ipopts_first_point():
    """The driver moves the start into the bounds as IPOPT would, so the start's evaluation (the objective
    scaling) is IPOPT's first point: on the bounds [0, 0.9], a start at 0 costs one evaluation, not two."""
    from cardiac_nlp.nlp.minimize import interior_start

    lo, hi = np.array([0.0, 0.0, -np.inf, 1.0]), np.array([0.9, 0.9, np.inf, np.inf])
    x = interior_start([0.0, 0.9, 3.0, 1.0], lo, hi, {"bound_push": 1e-6, "bound_frac": 1e-6})
    assert x[0] == pytest.approx(0.9e-6 * 1.01) and x[1] == pytest.approx(0.9 - 0.9e-6 * 1.01)
    assert x[2] == 3.0 and x[3] == pytest.approx(1.0 + 1e-6 * 1.01)

    rf = RecordedField(50, seed=2)
    minimize_ipopt(rf, np.zeros(50), hessian="gauss-newton", scaling="none",
                   options={"bound_push": 1e-6, "bound_frac": 1e-6, "max_iter": 1})
    distinct = {p.tobytes() for p in rf.points}
    assert np.all(rf.points[0] > 0) and len(distinct) == rf.evaluations == 2  # the start and one step


def test_absolute_objective_change_tolerance_ends_the_fit_in_the_objectives_units():
    """``objective_change_tol`` is an absolute change of J: a loose one ends the fit earlier than a tight
    one, whatever the start misfit (IPOPT sees the objective scaled by 1 / f(x0))."""
    its = {}
    for scale in (1.0, 1e3):
        for tol in (1e-2, 1e-12):
            rf = SmoothedField(300, seed=4)
            rf.H, rf.c = rf.H * scale, rf.c * scale
            res = minimize_ipopt(rf, np.full(300, 0.45), hessian="limited-memory", scaling="none",
                                 options={"tol": 1e-14, "acceptable_tol": 1e3, "acceptable_iter": 1},
                                 objective_change_tol=tol * scale)
            its[scale, tol] = res.iterations
    assert its[1.0, 1e-2] < its[1.0, 1e-12] and its[1e3, 1e-2] < its[1e3, 1e-12]


def test_unsupported_hessians_are_input_errors():
    class NoGN(SmoothedField):
        supports_gauss_newton = False
        supports_hessp = False

    rf = NoGN(10)
    for hessian in ("gauss-newton", "exact", "newton"):
        with pytest.raises(InputError):
            minimize_ipopt(rf, np.full(10, 0.3), hessian=hessian, scaling="none")
    with pytest.raises(InputError, match="exact Hessian of"):
        minimize_ipopt(SmoothedField(500), np.full(500, 0.3), hessian="exact", scaling="none")


def test_fit_result_round_trips_through_json():
    rf = SmoothedField(10)
    res = minimize_ipopt(rf, np.full(10, 0.3), scaling="none")
    again = FitResult.from_dict(res.to_dict())
    assert again.params["gamma"] == list(res.params["gamma"]) and again.status == res.status
    assert again.multipliers.keys() == {"lower", "upper"}
