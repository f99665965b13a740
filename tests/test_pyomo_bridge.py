"""Tests of the Pyomo -> IPOPT bridge (cardiac_nlp.nlp.pyomo_bridge / pyomo_templates / pyomo_ipopt).

Independent references: central finite differences for every derivative, Pyomo's own ``value()`` for
function values, the ungrouped (one kernel per constraint) evaluator for the template grouping, and
POUNCE -- a separate IPOPT implementation fed through Pyomo's .nl writer -- for solutions,
iteration counts and the signs of the duals.
"""
from __future__ import annotations

import math
import re
import shutil
from pathlib import Path

import cyipopt
import numpy as np
import pyomo.environ as pyo
import pytest

from cardiac_nlp.errors import InputError
from cardiac_nlp.nlp.pyomo_bridge import PyomoNLP
from cardiac_nlp.nlp.pyomo_ipopt import BridgeResult, _IpoptCallbacks, solve_pyomo


# --------------------------------------------------------------------------------------------------
# POUNCE (optional cross-check)
# --------------------------------------------------------------------------------------------------
def _pounce_solver():
    try:
        import pyomo_pounce  # noqa: F401  (registers 'pounce' with the SolverFactory)
    except ImportError:
        return None
    solver = pyo.SolverFactory("pounce")
    return solver if solver.available(exception_flag=False) else None


POUNCE = _pounce_solver()
requires_pounce = pytest.mark.skipif(POUNCE is None, reason="pyomo-pounce is not installed")


def solve_with_pounce(model, tmp_path: Path) -> int:
    """Solve ``model`` in place with POUNCE (no NL-writer presolve); return its iteration count."""
    log = tmp_path / f"pounce-{id(model)}.log"
    result = POUNCE.solve(model, linear_presolve=False, logfile=str(log))
    assert str(result.solver.termination_condition) == "optimal"
    return int(re.search(r"Number of Iterations\.*:\s*(\d+)", log.read_text()).group(1))


# --------------------------------------------------------------------------------------------------
# Models
# --------------------------------------------------------------------------------------------------
def with_suffixes(m):
    m.dual = pyo.Suffix(direction=pyo.Suffix.IMPORT)
    m.ipopt_zL_out = pyo.Suffix(direction=pyo.Suffix.IMPORT)
    m.ipopt_zU_out = pyo.Suffix(direction=pyo.Suffix.IMPORT)
    return m


def hs071():
    m = pyo.ConcreteModel()
    m.x = pyo.Var(range(1, 5), bounds=(1, 5), initialize={1: 1, 2: 5, 3: 5, 4: 1})
    m.obj = pyo.Objective(expr=m.x[1] * m.x[4] * (m.x[1] + m.x[2] + m.x[3]) + m.x[3])
    m.c1 = pyo.Constraint(expr=m.x[1] * m.x[2] * m.x[3] * m.x[4] >= 25)
    m.c2 = pyo.Constraint(expr=sum(m.x[i] ** 2 for i in m.x) == 40)
    return with_suffixes(m)


def rosenbrock():
    m = pyo.ConcreteModel()
    m.x = pyo.Var(initialize=-1.2)
    m.y = pyo.Var(initialize=1.0)
    m.obj = pyo.Objective(expr=(1 - m.x) ** 2 + 100 * (m.y - m.x ** 2) ** 2)
    return m


def ranged_with_fixed(z: float = 2.0):
    """Ranged and one-sided inequalities, a fixed variable, a mutable Param, a named Expression."""
    m = pyo.ConcreteModel()
    m.x = pyo.Var([1, 2, 3], initialize={1: 1.0, 2: 0.5, 3: 1.0})
    m.w = pyo.Var(bounds=(0, 4), initialize=1.0)
    m.z = pyo.Var(initialize=z)
    m.z.fix()
    m.p = pyo.Param(mutable=True, initialize=1.5)
    m.e = pyo.Expression(expr=m.x[1] ** 2 + m.z * m.x[2])
    m.ranged = pyo.Constraint(expr=pyo.inequality(1.0, m.e, 3.0))
    m.lower = pyo.Constraint(expr=m.x[1] * m.x[3] >= m.p)
    m.upper = pyo.Constraint(expr=pyo.exp(m.x[2]) - m.z * m.w <= 1.0)
    m.both_sides = pyo.Constraint(expr=m.x[3] + m.w == 2 * m.x[1] - m.x[2] + 1)
    m.obj = pyo.Objective(expr=(m.x[1] - 3) ** 2 + (m.x[2] - m.z) ** 2 + (m.x[3] - 1) ** 2
                          + m.p * m.x[1] * m.x[2] + (m.w - 3) ** 2)
    return with_suffixes(m)


def expression_zoo():
    """Every supported node type at least once, at a point where all of them are smooth."""
    m = pyo.ConcreteModel()
    m.x = pyo.Var(range(4), initialize={0: 0.7, 1: 1.3, 2: 0.4, 3: 2.1}, bounds=(0.1, 5))
    m.q = pyo.Param(mutable=True, initialize=1.7)
    m.fixed = pyo.Var(initialize=0.3)
    m.fixed.fix()
    m.named = pyo.Expression(expr=pyo.sin(m.x[0]) * m.x[1] + m.fixed)
    x = m.x
    m.c = pyo.ConstraintList()
    m.c.add(pyo.exp(x[0]) + pyo.log(x[1]) - pyo.sqrt(x[2]) <= 10)
    m.c.add(pyo.cos(x[0]) * pyo.tan(x[2]) + pyo.tanh(x[3]) >= -10)
    m.c.add(x[0] / x[1] - x[2] ** m.q + x[3] ** x[0] == 1)
    m.c.add(-(x[0] * x[1]) + abs(x[2] - 1.0) + m.named ** 2 <= 5)
    m.c.add(pyo.Expr_if(x[0] <= 0.5, x[1] ** 2, x[1] ** 3) + pyo.log10(x[3]) >= -3)
    m.c.add(pyo.inequality(-5, pyo.atan(x[0]) + pyo.asinh(x[1]) * pyo.cosh(x[2]) / m.q, 5))
    m.c.add(pyo.Expr_if(pyo.inequality(0.2, x[2], 0.9), x[3] * x[0], x[3]) + x[1] ** -2 <= 8)
    m.c.add((x[0] + x[1] + 2) ** 3 / (1 + x[2] ** 2) - 3 * x[3] <= 100)
    m.obj = pyo.Objective(expr=sum((x[i] - 0.5 * i) ** 2 for i in x) + pyo.sinh(x[0]) * m.q)
    return m


def maximise_with_active_bound():
    """max -(x-1)^2 - (y-2)^2 s.t. x + y <= 1, x <= -1/2: the constraint and x's bound are active."""
    m = with_suffixes(pyo.ConcreteModel())
    m.x = pyo.Var(initialize=-1.0, bounds=(-5, -0.5))
    m.y = pyo.Var(initialize=0.0, bounds=(None, 10))
    m.budget = pyo.Constraint(expr=m.x + m.y <= 1)
    m.obj = pyo.Objective(expr=-(m.x - 1) ** 2 - (m.y - 2) ** 2, sense=pyo.maximize)
    return m


def diffusion_fit(n: int = 12):
    """FE-like: rule-generated 2D nonlinear diffusion residuals, three global parameters fitted."""
    h = 1.0 / (n + 1)
    m = pyo.ConcreteModel()
    nodes = [(i, j) for i in range(n + 2) for j in range(n + 2)]
    interior = [(i, j) for i in range(1, n + 1) for j in range(1, n + 1)]
    m.u = pyo.Var(nodes, initialize=0.0)
    for i, j in nodes:
        if i in (0, n + 1) or j in (0, n + 1):
            m.u[i, j].fix(0.0)
    m.t = pyo.Var([1, 2, 3], bounds=(1e-3, 100.0), initialize=1.0)
    shape = {p: math.sin(math.pi * p[0] * h) * math.sin(math.pi * p[1] * h) for p in interior}

    def residual(model, i, j):
        flux = sum((m.t[1] + m.t[2] * ((m.u[i, j] + m.u[q]) / 2) ** 2) * (m.u[i, j] - m.u[q]) / h**2
                   for q in ((i + 1, j), (i - 1, j), (i, j + 1), (i, j - 1)))
        return flux - m.t[3] * shape[i, j] == 0

    m.pde = pyo.Constraint(interior, rule=residual)
    data = {p: 0.08 * shape[p] * (1 + 0.05 * math.cos(7 * p[0] * h)) for p in interior}
    m.obj = pyo.Objective(expr=100 * h**2 * sum((m.u[p] - data[p]) ** 2 for p in interior)
                          + 1e-4 * sum((m.t[k] - 1) ** 2 for k in m.t))
    return with_suffixes(m)


# --------------------------------------------------------------------------------------------------
# Reference derivatives
# --------------------------------------------------------------------------------------------------
def dense_jacobian(nlp: PyomoNLP, x) -> np.ndarray:
    rows, cols = nlp.jacobian_structure()
    result = np.zeros((nlp.m, nlp.n))
    np.add.at(result, (rows, cols), nlp.jacobian(x))
    return result


def dense_hessian(nlp: PyomoNLP, x, lam, obj_factor) -> np.ndarray:
    rows, cols = nlp.hessian_structure()
    assert np.all(rows >= cols)
    lower = np.zeros((nlp.n, nlp.n))
    np.add.at(lower, (rows, cols), nlp.hessian(x, lam, obj_factor))
    return lower + np.tril(lower, -1).T


def central_difference(function, x, step=1e-6) -> np.ndarray:
    """d function / dx by central differences; columns are the components of x."""
    columns = []
    for j in range(x.size):
        e = np.zeros_like(x)
        e[j] = step * max(1.0, abs(x[j]))
        columns.append((np.atleast_1d(function(x + e)) - np.atleast_1d(function(x - e))) / (2 * e[j]))
    return np.column_stack(columns)


def assert_derivatives_match_finite_differences(nlp: PyomoNLP, x, lam, obj_factor=0.7):
    gradient_fd = central_difference(nlp.objective, x).ravel()
    np.testing.assert_allclose(nlp.gradient(x), gradient_fd, rtol=1e-6, atol=1e-6)
    if nlp.m:
        np.testing.assert_allclose(dense_jacobian(nlp, x), central_difference(nlp.constraints, x),
                                   rtol=1e-6, atol=1e-6)

    def lagrangian_gradient(point):
        gradient = obj_factor * nlp.gradient(point)
        return gradient + dense_jacobian(nlp, point).T @ lam if nlp.m else gradient

    hessian_fd = central_difference(lagrangian_gradient, x)
    np.testing.assert_allclose(dense_hessian(nlp, x, lam, obj_factor), 0.5 * (hessian_fd + hessian_fd.T),
                               rtol=1e-5, atol=1e-5)


def random_point(nlp: PyomoNLP, seed=0, scale=0.1):
    rng = np.random.default_rng(seed)
    x = nlp.x0 + scale * rng.standard_normal(nlp.n)
    return np.clip(x, nlp.x_lower, nlp.x_upper), rng.standard_normal(nlp.m)


def assert_stationary(result: BridgeResult, tol=1e-6):
    """grad f = sum_i dual_i grad body_i + zL + zU in the model's sense (Pyomo/AMPL convention)."""
    nlp = result.nlp
    gradient = nlp.objective_sign * nlp.gradient(result.x)
    jacobian = dense_jacobian(nlp, result.x) if nlp.m else np.zeros((0, nlp.n))
    residual = gradient - jacobian.T @ result.duals - result.z_lower - result.z_upper
    assert np.max(np.abs(residual)) <= tol * max(1.0, np.max(np.abs(gradient)))


def assert_suffixes_hold(model, result: BridgeResult):
    nlp = result.nlp
    assert len(model.dual) == nlp.m
    for con, dual in zip(nlp.pyomo_constraints, result.duals):
        assert model.dual[con] == pytest.approx(dual, abs=1e-14)
    for var, z_lower, z_upper in zip(nlp.pyomo_variables, result.z_lower, result.z_upper):
        assert model.ipopt_zL_out[var] == pytest.approx(z_lower, abs=1e-14)
        assert model.ipopt_zU_out[var] == pytest.approx(z_upper, abs=1e-14)


# --------------------------------------------------------------------------------------------------
# Evaluation
# --------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("build", [hs071, rosenbrock, ranged_with_fixed, expression_zoo,
                                   diffusion_fit])
def test_derivatives_match_central_differences(build):
    nlp = PyomoNLP(build())
    x, lam = random_point(nlp, scale=0.05)
    assert_derivatives_match_finite_differences(nlp, x, lam)


@pytest.mark.parametrize("build", [hs071, ranged_with_fixed, expression_zoo, diffusion_fit])
def test_values_match_pyomo(build):
    model = build()
    nlp = PyomoNLP(model)
    x, _ = random_point(nlp, seed=3, scale=0.05)
    nlp.load_primal(x)
    expected = [pyo.value(con.to_bounded_expression()[1]) for con in nlp.pyomo_constraints]
    np.testing.assert_allclose(nlp.constraints(x), expected, rtol=1e-13, atol=1e-13)
    assert nlp.objective(x) == pytest.approx(pyo.value(nlp.objective_component), rel=1e-13)


@pytest.mark.parametrize("build", [hs071, ranged_with_fixed, expression_zoo, diffusion_fit])
def test_templates_equal_ungrouped_evaluation(build):
    model = build()
    grouped, reference = PyomoNLP(model), PyomoNLP(model, ungrouped=True)
    assert [id(v) for v in grouped.pyomo_variables] == [id(v) for v in reference.pyomo_variables]
    x, lam = random_point(grouped, seed=1)
    assert grouped.objective(x) == pytest.approx(reference.objective(x), rel=1e-12, abs=1e-14)
    np.testing.assert_allclose(grouped.gradient(x), reference.gradient(x), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(grouped.constraints(x), reference.constraints(x), rtol=1e-12,
                               atol=1e-10)
    np.testing.assert_allclose(dense_jacobian(grouped, x), dense_jacobian(reference, x),
                               rtol=1e-12, atol=1e-10)
    np.testing.assert_allclose(dense_hessian(grouped, x, lam, 0.3),
                               dense_hessian(reference, x, lam, 0.3), rtol=1e-12, atol=1e-10)


@pytest.mark.skipif(shutil.which("gcc") is None, reason="CasADi JIT needs gcc")
def test_jit_compiled_kernels_give_identical_results():
    model = diffusion_fit(n=5)
    interpreted, compiled = PyomoNLP(model), PyomoNLP(model, jit=True)
    x, lam = random_point(interpreted, seed=2)
    assert compiled.objective(x) == interpreted.objective(x)
    np.testing.assert_array_equal(compiled.constraints(x), interpreted.constraints(x))
    np.testing.assert_allclose(compiled.jacobian(x), interpreted.jacobian(x), rtol=1e-15, atol=0)
    np.testing.assert_allclose(compiled.hessian(x, lam, 0.5), interpreted.hessian(x, lam, 0.5),
                               rtol=1e-14, atol=1e-14)


def test_rule_generated_model_collapses_to_few_templates():
    nlp = PyomoNLP(diffusion_fit(n=12))
    counts = nlp.template_counts
    assert nlp.m == 144 and nlp.n == 147
    assert counts["constraint_terms"] > 5 * nlp.m - 1
    # interior faces, faces next to the (fixed) boundary, the source term
    assert counts["constraint_templates"] <= 4
    assert counts["objective_templates"] <= 2
    assert counts["objective_terms"] == 147  # h^2 * sum(...) was distributed over its summands


def test_template_key_ignores_constants_but_not_structure():
    from cardiac_nlp.nlp.pyomo_templates import TermCompiler, VariableIndex

    m = pyo.ConcreteModel()
    m.x = pyo.Var(range(3))
    m.y = pyo.Var(range(3))
    compiler = TermCompiler(VariableIndex())
    first = compiler.compile(m.x[0] ** 2 + 3.1 * m.y[0])
    second = compiler.compile(m.x[1] ** 2 + 0.7 * m.y[1])
    assert first.key == second.key and first.params == [3.1] and second.params == [0.7]
    assert compiler.compile(m.x[0] * m.x[0]).key != compiler.compile(m.x[0] * m.x[1]).key
    assert compiler.compile(pyo.exp(m.x[0])).key != compiler.compile(pyo.log(m.x[0])).key
    assert compiler.compile(m.x[0] ** 2).key != compiler.compile(m.x[0] ** 3).key


def test_linear_constraints_form_a_constant_block():
    m = pyo.ConcreteModel()
    m.x = pyo.Var(range(50), initialize=1.0)
    m.c = pyo.Constraint(range(49), rule=lambda mm, i: 2 * mm.x[i] - 3 * mm.x[i + 1] + 1 == 0)
    m.obj = pyo.Objective(expr=sum(v ** 4 for v in m.x.values()))
    nlp = PyomoNLP(m)
    rows = nlp._constraint_rows
    assert not rows._templates  # all constraint terms went to the linear block
    x = np.linspace(-1, 1, 50)
    np.testing.assert_allclose(nlp.constraints(x), 2 * x[:-1] - 3 * x[1:] + 1, rtol=1e-14)
    assert nlp.hessian_structure()[0].size == 50


def test_refresh_rereads_fixed_values_params_and_bounds():
    model = ranged_with_fixed(z=2.0)
    nlp = PyomoNLP(model)
    model.z.fix(1.25)
    model.p = 0.75
    model.w.setub(3.5)
    nlp.refresh()
    fresh = PyomoNLP(model)
    x, lam = random_point(nlp, seed=5)
    assert nlp.objective(x) == pytest.approx(fresh.objective(x), rel=1e-14)
    np.testing.assert_allclose(nlp.constraints(x), fresh.constraints(x), rtol=1e-14)
    np.testing.assert_allclose(nlp.jacobian(x), fresh.jacobian(x), rtol=1e-14)
    np.testing.assert_allclose(nlp.g_lower, fresh.g_lower)
    np.testing.assert_allclose(nlp.x_upper, fresh.x_upper)
    model.z.unfix()
    with pytest.raises(InputError):
        nlp.refresh()


def test_discrete_variables_are_refused():
    m = pyo.ConcreteModel()
    m.n = pyo.Var(domain=pyo.Integers, initialize=1)
    m.obj = pyo.Objective(expr=(m.n - 0.5) ** 2)
    with pytest.raises(InputError):
        PyomoNLP(m)


def test_domain_errors_become_ipopt_evaluation_errors():
    m = pyo.ConcreteModel()
    m.x = pyo.Var(initialize=1.0)
    m.obj = pyo.Objective(expr=pyo.log(m.x) + m.x ** 2)
    callbacks = _IpoptCallbacks(PyomoNLP(m), record_history=False)
    assert callbacks.objective(np.array([1.0])) == pytest.approx(1.0)
    with pytest.raises(cyipopt.CyIpoptEvaluationError):
        callbacks.objective(np.array([-1.0]))


# --------------------------------------------------------------------------------------------------
# Solving
# --------------------------------------------------------------------------------------------------
def test_hs071_optimum_duals_and_suffixes():
    model = hs071()
    result = solve_pyomo(model)
    assert result.success and result.status == 0
    assert result.objective == pytest.approx(17.014017, abs=1e-6)
    assert pyo.value(model.obj) == pytest.approx(17.014017, abs=1e-6)
    assert result.iterations == len(result.history) - 1 == 8
    assert set(result.counts) == {"objective", "gradient", "constraints", "jacobian", "hessian"}
    assert result.history[-1]["objective"] == pytest.approx(result.objective)
    # HS071: the >= constraint is active with a positive shadow price in Pyomo's convention
    assert model.dual[model.c1] == pytest.approx(0.55229366, rel=1e-6)
    assert model.dual[model.c2] == pytest.approx(-0.16146857, rel=1e-6)
    assert_stationary(result)
    assert_suffixes_hold(model, result)


def test_rosenbrock_exact_and_limited_memory():
    exact = solve_pyomo(rosenbrock())
    assert exact.success and exact.objective == pytest.approx(0.0, abs=1e-12)
    np.testing.assert_allclose(exact.x, [1.0, 1.0], atol=1e-6)
    lbfgs = solve_pyomo(rosenbrock(), hessian="limited-memory")
    assert lbfgs.success and lbfgs.counts["hessian"] == 0
    np.testing.assert_allclose(lbfgs.x, [1.0, 1.0], atol=1e-5)


def test_ranged_fixed_model_is_stationary():
    model = ranged_with_fixed()
    result = solve_pyomo(model, {"tol": 1e-10})
    assert result.success
    assert model.z.value == 2.0 and id(model.z) not in {id(v) for v in result.nlp.pyomo_variables}
    body = [pyo.value(con.body) for con in result.nlp.pyomo_constraints]
    assert np.all(np.array(body) >= result.nlp.g_lower - 1e-7)
    assert np.all(np.array(body) <= result.nlp.g_upper + 1e-7)
    assert_stationary(result)
    assert_suffixes_hold(model, result)


def test_maximisation_duals_are_shadow_prices():
    """max -(x-1)^2 - (y-2)^2 s.t. x + y <= b: f*(b) = -(3-b)^2/2, so dual = df*/db = 3 - b."""
    m = with_suffixes(pyo.ConcreteModel())
    m.x = pyo.Var(initialize=0.0)
    m.y = pyo.Var(initialize=0.0, bounds=(None, 10))
    m.budget = pyo.Constraint(expr=m.x + m.y <= 1)
    m.obj = pyo.Objective(expr=-(m.x - 1) ** 2 - (m.y - 2) ** 2, sense=pyo.maximize)
    result = solve_pyomo(m, {"tol": 1e-10})
    assert result.success and result.objective == pytest.approx(-2.0, abs=1e-7)
    assert m.dual[m.budget] == pytest.approx(2.0, rel=1e-7)
    assert_stationary(result)


def test_warm_start_from_previous_result_converges_faster():
    model = hs071()
    cold = solve_pyomo(model)
    warm = solve_pyomo(model, {"warm_start_bound_push": 1e-9, "warm_start_mult_bound_push": 1e-9,
                               "mu_init": 1e-9}, warm_start=cold)
    assert warm.success and warm.objective == pytest.approx(cold.objective, abs=1e-7)
    assert warm.iterations < cold.iterations


def test_prebuilt_nlp_is_reused_and_refreshed():
    model = ranged_with_fixed(z=2.0)
    nlp = PyomoNLP(model)
    first = solve_pyomo(nlp)
    model.z.fix(1.0)
    second = solve_pyomo(nlp)
    reference = solve_pyomo(ranged_with_fixed(z=1.0))
    assert first.success and second.success and second.build_s == 0.0
    assert second.objective == pytest.approx(reference.objective, rel=1e-8)
    assert second.objective != pytest.approx(first.objective, rel=1e-3)


def test_diffusion_fit_solves_and_is_stationary():
    model = diffusion_fit(n=12)
    result = solve_pyomo(model)
    assert result.success
    assert_stationary(result, tol=1e-5)
    assert_suffixes_hold(model, result)
    assert all(h["inf_pr"] >= 0 for h in result.history)


# --------------------------------------------------------------------------------------------------
# Cross-check with POUNCE
# --------------------------------------------------------------------------------------------------
@requires_pounce
@pytest.mark.parametrize("build, iteration_slack", [(hs071, 0), (ranged_with_fixed, 1),
                                                    (diffusion_fit, 0),
                                                    (maximise_with_active_bound, 2)])
def test_agrees_with_pounce(build, iteration_slack, tmp_path):
    ours, theirs = build(), build()
    result = solve_pyomo(ours)
    pounce_iterations = solve_with_pounce(theirs, tmp_path)
    assert result.success
    assert abs(result.iterations - pounce_iterations) <= iteration_slack
    assert pyo.value(ours.obj) == pytest.approx(pyo.value(theirs.obj), rel=1e-6, abs=1e-9)
    for mine, other in zip(ours.component_data_objects(pyo.Var), theirs.component_data_objects(pyo.Var)):
        assert mine.value == pytest.approx(other.value, rel=1e-4, abs=1e-5)
    for con in ours.component_data_objects(pyo.Constraint, active=True):
        other = theirs.find_component(con.name)
        assert ours.dual[con] == pytest.approx(theirs.dual[other], rel=1e-4, abs=1e-6)
    for var in ours.component_data_objects(pyo.Var):
        if var in ours.ipopt_zU_out:
            other = theirs.find_component(var.name)
            # the .sol file lists non-zero suffix values only
            assert ours.ipopt_zL_out[var] == pytest.approx(theirs.ipopt_zL_out.get(other, 0.0),
                                                           rel=1e-4, abs=1e-6)
            assert ours.ipopt_zU_out[var] == pytest.approx(theirs.ipopt_zU_out.get(other, 0.0),
                                                           rel=1e-4, abs=1e-6)


def test_maximise_bound_multiplier_signs():
    """For a maximisation an active upper bound has ipopt_zU_out >= 0 (AMPL Ipopt convention)."""
    model = maximise_with_active_bound()
    result = solve_pyomo(model, {"tol": 1e-10})
    assert model.x.value == pytest.approx(-0.5, abs=1e-7)
    assert model.ipopt_zU_out[model.x] == pytest.approx(2.0, rel=1e-6)
    assert model.dual[model.budget] == pytest.approx(1.0, rel=1e-6)
    assert_stationary(result)


def test_hessian_parts_in_their_own_order_when_distinct_and_summed_when_they_share_places():
    def model(shared: bool):
        m = pyo.ConcreteModel()
        m.x = pyo.Var(range(3), initialize=0.5)
        m.c1 = pyo.Constraint(expr=m.x[0] * m.x[1] == 1)
        if shared:  # the same places as c1 and the objective: the parts' entries are summed
            m.c2 = pyo.Constraint(expr=m.x[0] * m.x[1] + m.x[1] ** 2 == 2)
            m.obj = pyo.Objective(expr=m.x[0] ** 2 + m.x[2])
        else:
            m.obj = pyo.Objective(expr=(m.x[2] - 1) ** 2 + m.x[0])
        return m

    x, obj_factor = np.array([0.3, -0.7, 1.1]), 0.6
    for shared, lam in ((False, np.array([1.7])), (True, np.array([1.7, -0.4]))):
        nlp = PyomoNLP(model(shared))
        where = {id(v): i for i, v in enumerate(nlp.pyomo_variables)}
        columns = [where[id(v)] for v in nlp.model.x.values()]
        expected = np.zeros((3, 3))
        if shared:
            expected[0, 0] = 2 * obj_factor
            expected[0, 1] = expected[1, 0] = lam[0] + lam[1]
            expected[1, 1] = 2 * lam[1]
        else:
            expected[2, 2] = 2 * obj_factor
            expected[0, 1] = expected[1, 0] = lam[0]
        x_nlp = np.empty(3)
        x_nlp[columns] = x
        H = dense_hessian(nlp, x_nlp, lam, obj_factor)[np.ix_(columns, columns)]
        np.testing.assert_allclose(H, expected, rtol=1e-14, atol=1e-14)
        layout = nlp._hessian_structure_maps()
        assert all(isinstance(where, slice) for where in layout[1:]) == (not shared)
        rows, cols = nlp.hessian_structure()
        assert rows.size == layout[0] and (len(set(zip(rows.tolist(), cols.tolist()))) == rows.size)
