"""Full-space (all-at-once) Pyomo/IPOPT paths vs the reduced space: shear cube and one LV contraction state.

All tests are fast (about 1 minute, up to 2-3 minutes when the shared 2-core machine is busy): the
homogeneous cube, the FE N = 1 cube with quadrature degree 2, four modes and G = 2, and the coarsest
prolate-ellipsoid LV (38 vertices) for the contraction state.
"""
from __future__ import annotations

import dataclasses
import os

os.environ.setdefault("OMP_NUM_THREADS", "1")  # the kernels' OpenMP threads oversubscribe 2 shared cores

import numpy as np
import pyomo.environ as pyo
import pytest

from cardiac_nlp.experiments.shear import fullspace as sfs
from cardiac_nlp.experiments.shear.data import ShearData, load_builtin_dokos
from cardiac_nlp.experiments.shear.model import MODES, FEShearModel, HomogeneousShearModel
from cardiac_nlp.experiments.shear.problem import ShearFitProblem
from cardiac_nlp.experiments.shear.synthetic import synthetic_shear_grid
from cardiac_nlp.materials import ConstitutiveModel
from cardiac_nlp.materials.kernels import kernels_for
from cardiac_nlp.materials.laws import get_law
from cardiac_nlp.nlp.lifting import lifted_stress_law
from cardiac_nlp.nlp.minimize import minimize_ipopt

HO_TRUE = np.array([0.5, 5.0, 2.0, 5.0, 1.0, 5.0, 0.5, 5.0])
HO_START = np.array([1.0, 4.0, 1.0, 4.0, 1.0, 4.0, 1.0, 4.0])


def _equality_rows(model) -> int:
    rows = 0
    for con in model.component_data_objects(pyo.Constraint, active=True, descend_into=True):
        lower, _, upper = con.to_bounded_expression(True)
        assert lower is not None and upper is not None and lower == upper, con.name
        rows += 1
    return rows


def _rel(a, b) -> float:
    a, b = np.asarray(a, float), np.asarray(b, float)
    return float(np.max(np.abs(a - b) / np.maximum(np.abs(b), 1e-12)))


def _synthetic_problem(model_kind, law, true, *, modes=None, gauss=2, max_shear=0.4, noise=0.0, seed=0,
                       **model_options):
    """A fit problem on data of the model itself at the G Gauss points of [0, max_shear] (no interpolation
    error), with relative Gaussian noise at the Gauss points (one draw of G values per mode, in mode order)."""
    model = FEShearModel(1, law, **model_options) if model_kind == "fe" else HomogeneousShearModel(law)
    rng = np.random.default_rng(seed)
    shears = synthetic_shear_grid(max_shear, gauss=gauss)  # G Gauss points, then max_shear
    curves = {}
    for mode in modes or MODES:
        t = model.forces(mode, shears, true).force
        t[:gauss] *= 1.0 + noise * rng.standard_normal(gauss)
        curves[mode] = (shears, t)
    return ShearFitProblem(ShearData(curves), model_kind, 1, law, gauss=gauss, upper=60.0,
                           lower=0.01 if model_kind == "fe" else 1e-6, model_options=model_options)


@pytest.fixture(scope="module")
def fe_ti_problem():
    """FE N = 1, ho-ti, 4 modes x G = 2 on synthetic data with 2 % noise (a non-zero-residual optimum)."""
    return _synthetic_problem("fe", "ho-ti", HO_TRUE[:4], modes=("FS", "FN", "SF", "NS"), gauss=2, max_shear=0.3,
                              noise=0.02, seed=1, quadrature_degree=2)


def _reduced_gn(problem, start):
    """The reduced twin on the parameters themselves (no log scaling: parameters at their lower bound are
    then resolved as sharply as in the full space, where the objective is flat in log m)."""
    return minimize_ipopt(problem, start, hessian="gauss-newton", scaling="none",
                          options={"tol": 1e-10, "acceptable_tol": 1e-9, "acceptable_iter": 2})


@pytest.fixture(scope="module")
def fe_ti_fits(fe_ti_problem):
    full = sfs.fit_full_space(fe_ti_problem, HO_START[:4], options={"tol": 1e-10})
    reduced = _reduced_gn(fe_ti_problem, HO_START[:4])
    return full, reduced


# ------------------------------------------------------------------------------------------ lifting
@pytest.mark.parametrize("law", ["ho", "ho-ti"])
def test_lifted_law_reproduces_the_compiled_stress_kernel(law):
    model = ConstitutiveModel(get_law(law), isochoric=True)
    lifted, free = lifted_stress_law(model, fibres=np.eye(3))
    assert free == model.field_names and lifted.n_aux < 15 and lifted.nodes_per_point < 700
    rng = np.random.default_rng(0)
    n = 50
    F = np.eye(3) + 0.2 * rng.standard_normal((n, 3, 3))
    F[np.linalg.det(F) < 0.2] = np.eye(3)
    p = rng.standard_normal(n)
    m = np.tile(HO_TRUE[:len(free)], (n, 1)) * (1 + 0.1 * rng.random((n, len(free))))
    _, out = lifted.evaluate({"F": F.reshape(n, 9), "p": p[:, None], "m": m})
    P, Jm1, _ = kernels_for(model).stress(F, p, np.tile(np.eye(3).reshape(9), (n, 1)), m)
    assert np.allclose(out[:, :9], P.reshape(n, 9), rtol=1e-11, atol=1e-11)
    assert np.allclose(out[:, 9], Jm1, rtol=1e-12, atol=1e-12)


def test_fibre_frame_rotation_of_the_active_strain_law():
    """P(F; f, s, n) = P~(F Q^T; e1, e2, e3) Q: the LV path lifts the axis-aligned law in the fibre frame."""
    model = ConstitutiveModel(get_law("ho-ti"), isochoric=True, active_strain=True)
    mat = {"a": 2.28, "b": 9.726, "a_f": 1.685, "b_f": 15.779}
    lifted, free = lifted_stress_law(model, fibres=np.eye(3), fixed_fields=mat)
    assert free == ("gamma",)
    rng = np.random.default_rng(1)
    n = 20
    Q = np.linalg.qr(rng.standard_normal((n, 3, 3)))[0]
    Q[np.linalg.det(Q) < 0] *= -1  # right-handed frames (rows f, s, n)
    F = np.eye(3) + 0.15 * rng.standard_normal((n, 3, 3))
    p = rng.standard_normal(n)
    gamma = 0.3 * rng.random(n)
    Ft = np.einsum("nik,njk->nij", F, Q)
    _, out = lifted.evaluate({"F": Ft.reshape(n, 9), "p": p[:, None], "m": gamma[:, None]})
    P_rot = np.einsum("nij,njk->nik", out[:, :9].reshape(n, 3, 3), Q)
    m = np.column_stack([np.tile([mat[k] for k in model.law.parameter_names], (n, 1)), gamma])
    P, Jm1, _ = kernels_for(model).stress(F, p, Q.reshape(n, 9), m)
    assert np.allclose(P_rot, P, rtol=1e-10, atol=1e-10)
    assert np.allclose(out[:, 9], Jm1, atol=1e-12)


# ------------------------------------------------------------------------------------------ model structure
def test_lifted_full_space_model_is_a_concrete_model_with_the_expected_equalities():
    problem = _synthetic_problem("fe", "ho", HO_TRUE, modes=("FS", "NS"), gauss=2, quadrature_degree=2)
    model = problem.model
    nlp = sfs.build_full_space(problem, HO_START, formulation="lifted", initial_rtol=None)
    m = nlp.model
    assert isinstance(m, pyo.ConcreteModel)
    from pyomo.core.base.block import BlockData

    assert len(m.state) == 4 and all(isinstance(m.state[s], BlockData) for s in m.state)  # one block per state
    pb, _ = model.problem("FS")
    n_free = pb.n_free
    n_pts = pb.cq.dx.size  # 6 cells x 4 points
    n_aux = nlp.counts["n_aux"]
    per_point = 9 + 1 + n_aux + 9 + 1  # F, p_q, aux, P, J - 1
    per_state_lifted = n_pts * per_point + 1  # + reaction t
    assert _equality_rows(m) == 4 * (n_free + per_state_lifted)
    assert nlp.counts["equality_constraints"] == 4 * (n_free + per_state_lifted)
    assert nlp.counts["equilibrium"] == 4 * n_free and nlp.counts["lifted"] == 4 * per_state_lifted
    free_vars = [v for v in m.component_data_objects(pyo.Var, descend_into=True) if not v.fixed]
    assert len(free_vars) == 8 + 4 * (n_free + per_state_lifted)  # states' free dofs + lifted + parameters
    # the forward solutions make the start feasible: the lifted rows reproduce MechanicsProblem.residual
    from cardiac_nlp.nlp.pyomo_bridge import PyomoNLP

    bridge = PyomoNLP(m)
    assert bridge.n == len(free_vars) and bridge.m == _equality_rows(m)
    assert np.abs(bridge.constraints(bridge.x0) - bridge.g_lower).max() < 1e-9
    assert bridge.template_counts["constraint_templates"] < 30  # a handful of templates for all points
    assert np.allclose(nlp.forces()["FS"], model.forces("FS", problem.points["FS"][0], HO_START).force,
                       rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("copies", [False, True])
def test_greybox_full_space_has_states_and_parameters_only(copies):
    from cardiac_nlp.nlp.pyomo_bridge import PyomoNLP

    problem = _synthetic_problem("fe", "ho", HO_TRUE, modes=("FS", "NS"), gauss=2, quadrature_degree=2)
    model = problem.model
    nlp = sfs.build_full_space(problem, HO_START, parameter_copies=copies, initial_rtol=None)
    pb, _ = model.problem("FS")
    n_states = 4
    copies_n = 8 * n_states if copies else 0
    assert nlp.counts["equilibrium"] == n_states * pb.n_free
    assert nlp.counts.get("copies", 0) == copies_n
    bridge = PyomoNLP(nlp.model)
    # variables: parameters (+ copies), the states' free dofs, one reaction per state
    assert bridge.n == 8 + copies_n + n_states * (pb.n_free + 1)
    assert bridge.m == copies_n + n_states * (pb.n_free + 1)
    # the forward solutions make the start feasible: the kernel-served rows are MechanicsProblem.residual
    assert np.abs(bridge.constraints(bridge.x0) - bridge.g_lower).max() < 1e-9
    assert np.allclose(nlp.forces()["FS"], model.forces("FS", problem.points["FS"][0], HO_START).force,
                       rtol=1e-9, atol=1e-12)


def test_greybox_bridge_derivatives_match_finite_differences():
    """Jacobian and Lagrangian Hessian that the bridge gives IPOPT (kernel-served rows + algebraic rows)."""
    from cardiac_nlp.nlp.pyomo_bridge import PyomoNLP

    problem = _synthetic_problem("fe", "ho-ti", HO_TRUE[:4], modes=("FS", "NS"), gauss=2, quadrature_degree=2)
    nlp = sfs.build_full_space(problem, HO_START[:4], parameter_copies=True)
    bridge = PyomoNLP(nlp.model)
    rng = np.random.default_rng(2)
    x = bridge.x0 + 1e-3 * rng.standard_normal(bridge.n) * np.maximum(np.abs(bridge.x0), 1e-2)
    d = rng.standard_normal(bridge.n)
    lam = rng.standard_normal(bridge.m)
    import scipy.sparse as sp

    rows, cols = bridge.jacobian_structure()
    J = sp.csr_matrix((bridge.jacobian(x), (rows, cols)), shape=(bridge.m, bridge.n))
    h = 1e-6
    fd = (bridge.constraints(x + h * d) - bridge.constraints(x - h * d)) / (2 * h)
    assert np.abs(fd - J @ d).max() <= 1e-6 * np.abs(J @ d).max()
    hr, hc = bridge.hessian_structure()
    L = sp.coo_matrix((bridge.hessian(x, lam, 0.0), (hr, hc)), shape=(bridge.n, bridge.n)).tocsr()
    H = L + sp.tril(L, -1).T

    def lagrangian_gradient(y):
        Jy = sp.csr_matrix((bridge.jacobian(y), (rows, cols)), shape=(bridge.m, bridge.n))
        return Jy.T @ lam

    fd = (lagrangian_gradient(x + h * d) - lagrangian_gradient(x - h * d)) / (2 * h)
    assert np.abs(fd - H @ d).max() <= 1e-5 * np.abs(H @ d).max()
    # the Gauss-Newton Lagrangian Hessian is the objective's alone, in either structure
    orow, ocol = bridge.objective_hessian_structure()
    Hobj = sp.coo_matrix((bridge.objective_hessian(x, 2.0), (orow, ocol)), shape=(bridge.n, bridge.n)).toarray()
    Hgn = sp.coo_matrix((bridge.hessian(x, lam, 2.0, curvature=False), (hr, hc)), shape=(bridge.n, bridge.n))
    assert np.allclose(Hgn.toarray(), Hobj, rtol=1e-12, atol=0.0) and np.abs(Hobj).max() > 0
    # written into a solver's buffer (its old contents overwritten): the same values, the buffer returned
    for evaluate in (lambda out: bridge.jacobian(x, out=out), lambda out: bridge.hessian(x, lam, 2.0, out=out),
                     lambda out: bridge.objective_hessian(x, 2.0, out=out)):
        expected = evaluate(None)
        buffer = np.full(expected.size, np.nan)
        assert evaluate(buffer) is buffer
        np.testing.assert_array_equal(buffer, expected)


def test_homogeneous_full_space_has_only_parameters_and_matches_the_reduced_optimum():
    problem = _synthetic_problem("homogeneous", "ho", HO_TRUE, gauss=5, noise=0.05, seed=0)
    full = sfs.fit_full_space(problem, HO_START, options={"tol": 1e-10})
    reduced = minimize_ipopt(problem, HO_START, hessian="gauss-newton", scaling="none", options={"tol": 1e-10})
    assert full.success and reduced.success
    assert full.counts["n_variables"] == 8 and full.counts["n_constraints"] == 0
    assert _rel(full.x, reduced.x) < 1e-4
    assert abs(full.objective - reduced.objective) <= 1e-6 * reduced.objective
    assert full.report["I_mN"] == pytest.approx(np.sqrt(full.objective))
    # bound multipliers: IPOPT signs (z >= 0), physical units, equal in both paths where a bound is active
    for k in problem.param_names:
        assert full.multipliers["lower"][k] >= -1e-8
        assert full.multipliers["lower"][k] == pytest.approx(reduced.multipliers["lower"][k], rel=1e-3, abs=1e-6)


def test_full_space_fit_of_the_dokos_data_reports_the_misfit_of_the_problem():
    problem = ShearFitProblem(load_builtin_dokos(), "homogeneous", gauss=4, upper=60.0)
    res = sfs.fit_full_space(problem, [0.059, 8.023, 18.472, 16.026, 2.481, 11.120, 0.216, 11.436])
    assert res.success and res.report["I_mN"] == pytest.approx(problem.misfit(res.params), rel=1e-8)


# ------------------------------------------------------------------------------------------ FE cube
def test_fe_full_and_reduced_reach_the_same_optimum(fe_ti_fits):
    full, reduced = fe_ti_fits
    assert full.success and reduced.success, (full.message, reduced.message)
    assert _rel(full.x, reduced.x) < 1e-4
    assert abs(full.objective - reduced.objective) <= 1e-6 * reduced.objective
    # the grey-box NLP: parameters, their copies per state, the states' free dofs and one reaction per state
    problem = full.nlp.problem
    n_states = sum(problem.points[m][0].size for m in problem.modes)
    n_free = problem.model.problem("FS")[0].n_free
    assert full.counts["n_variables"] == 4 + n_states * (4 + n_free + 1)


def test_block_elimination_and_whole_kkt_factorisation_reach_the_same_optimum(fe_ti_problem, fe_ti_fits):
    full, _ = fe_ti_fits  # the default: every state eliminated through its own Jacobian
    n_states = sum(fe_ti_problem.points[m][0].size for m in fe_ti_problem.modes)
    assert full.counts["kkt_blocks"] == n_states and full.counts["kkt_coupling"] == 4
    assert full.counts["kkt_block_factorizations"] > 0
    assert full.counts["state_factorizations"] == full.counts["kkt_block_factorizations"] * n_states
    whole = sfs.fit_full_space(fe_ti_problem, HO_START[:4], options={"tol": 1e-10}, kkt="whole")
    assert whole.success and "kkt_blocks" not in whole.counts
    assert _rel(full.x, whole.x) < 1e-6 and whole.iterations == full.iterations
    assert abs(full.objective - whole.objective) <= 1e-8 * whole.objective


@pytest.mark.parametrize("hessian", ["exact", "gauss-newton"])
def test_full_space_lagrangian_hessians_reach_the_same_optimum(fe_ti_problem, fe_ti_fits, hessian):
    full, _ = fe_ti_fits  # the default, hybrid: Gauss-Newton, then exact once the misfit stagnates
    assert full.settings["hessian"] == "hybrid" and full.counts["exact_hessian_from"] > 0
    other = sfs.fit_full_space(fe_ti_problem, HO_START[:4], hessian=hessian, options={"tol": 1e-10})
    assert other.success and _rel(full.x, other.x) < 1e-6
    assert abs(full.objective - other.objective) <= 1e-8 * other.objective


def test_greybox_and_lifted_formulations_reach_the_same_optimum(fe_ti_problem, fe_ti_fits):
    full, _ = fe_ti_fits
    lifted = sfs.fit_full_space(fe_ti_problem, HO_START[:4], formulation="lifted", options={"tol": 1e-10})
    assert lifted.success and lifted.counts["n_variables"] > 10 * full.counts["n_variables"]
    assert _rel(full.x, lifted.x) < 1e-6
    assert abs(full.objective - lifted.objective) <= 1e-8 * lifted.objective


def test_forward_residual_at_the_full_space_states(fe_ti_fits):
    full, _ = fe_ti_fits
    residuals = sfs.state_residuals(full.nlp)
    problem = full.nlp.problem
    assert len(residuals) == sum(problem.points[m][0].size for m in problem.modes)
    assert max(residuals.values()) <= 1e-8
    # the reduced model's forces at the full-space parameters are the full-space reactions
    forces = full.nlp.forces()
    for mode in problem.modes:
        t = problem.model.forces(mode, problem.points[mode][0], full.x).force
        assert np.allclose(forces[mode], t, rtol=1e-7, atol=1e-9)


def test_equilibrium_duals_are_the_reduced_adjoint_states(fe_ti_fits):
    full, _ = fe_ti_fits
    check = sfs.compare_duals_with_adjoints(full)
    assert check["scale"] == pytest.approx(1.0, abs=1e-6)  # same sign, no scaling
    assert check["relative_error"] < 1e-6


def test_warm_start_after_new_data_reuses_the_compiled_nlp(fe_ti_problem, fe_ti_fits):
    full, _ = fe_ti_fits
    nlp = full.nlp
    data = fe_ti_problem.data
    nlp.set_data(ShearData({m: (c.shear, 1.01 * c.force_mN) for m, c in data.curves.items()},
                           face_area_mm2=data.face_area_mm2))
    warm = sfs.fit_full_space(nlp.problem, None, warm_start=full,
                              options={"tol": 1e-10, "mu_init": 1e-6, "warm_start_bound_push": 1e-9,
                                       "warm_start_mult_bound_push": 1e-9})
    assert warm.success and warm.counts["build_s"] == 0.0 and warm.iterations <= 10
    assert warm.counts["kkt_reused_analyses"] == 1 and warm.counts["kkt_blocks"] == full.counts["kkt_blocks"]
    cold = _reduced_gn(nlp.problem, HO_START[:4])
    # the perturbed optimum has b_f at its bound, where the reduced Gauss-Newton iterate stops at 0.0102:
    # compare relative to the parameter scale, and the objective
    assert np.abs(warm.x - cold.x).max() < 1e-4 * np.abs(cold.x).max()
    assert warm.objective <= cold.objective * (1 + 1e-6)
    nlp.set_data(data)


# ------------------------------------------------------------------------------------------ LV
@pytest.fixture(scope="module")
def small_lv():
    from cardiac_nlp.experiments.lv import contraction as lv

    return lv.make_lv_problem(resolution=(3, 6, 1))


@pytest.mark.parametrize("formulation", ["greybox", "lifted"])
def test_lv_full_space_model_reproduces_the_mechanics_residual(small_lv, formulation):
    from cardiac_nlp.experiments.lv import contraction_fullspace as lvf
    from cardiac_nlp.nlp.pyomo_bridge import PyomoNLP

    from cardiac_nlp.experiments.lv import contraction as lv

    # the start is the forward solution, here converged to rounding (the fits stop Newton at 1e-5 mN)
    tight = dataclasses.replace(small_lv, newton=lv.newton_options(atol=1e-9))
    nlp = lvf.build_full_space(tight, 0.03, formulation=formulation)
    c = nlp.counts
    pb = small_lv.mechanics
    assert c["equilibrium"] == pb.n_free
    bridge = PyomoNLP(nlp.model)
    if formulation == "lifted":
        assert c["points"] == pb.cq.dx.size and c["n_aux"] < 15
        assert _equality_rows(nlp.model) == c["equality_constraints"]
        assert bridge.m == c["equality_constraints"] and bridge.n == c["variables"]
    else:  # gamma, the free dofs, V and the strains
        n_eps = small_lv.eps_obs.size
        assert bridge.n == small_lv.n_gamma + pb.n_free + 1 + n_eps and bridge.m == pb.n_free + 1 + n_eps
    # the start is the forward solution at gamma = 0.03: every row (equilibrium with pressure, springs,
    # rotated constitutive templates, volume, strains) is satisfied
    assert np.abs(bridge.constraints(bridge.x0) - bridge.g_lower).max() < 1e-9
    parts = small_lv.objective_parts(nlp.state_vector(), nlp.gamma())
    assert pyo.value(nlp.model.misfit) == pytest.approx(parts["total"], rel=1e-10)


def test_lv_reduced_gradient_matches_finite_differences(small_lv):
    from cardiac_nlp.experiments.lv import contraction as lv

    rng = np.random.default_rng(3)
    g0 = 0.03 + 0.01 * rng.random(small_lv.n_gamma)
    J, grad, _, _ = lv.lv_reduced_gradient(small_lv, g0)
    d = rng.standard_normal(small_lv.n_gamma)
    h = 1e-5
    Jp = lv.lv_reduced_gradient(small_lv, g0 + h * d)[0]
    Jm = lv.lv_reduced_gradient(small_lv, g0 - h * d)[0]
    assert (Jp - Jm) / (2 * h) == pytest.approx(grad @ d, rel=1e-5)


def test_lv_full_and_reduced_agree_and_duals_are_adjoints(small_lv):
    from cardiac_nlp.experiments.lv import contraction_fit as lv
    from cardiac_nlp.experiments.lv import contraction_fullspace as lvf

    full = lv.fit_contraction(small_lv, 0.02, space="full", options={"tol": 1e-10})
    reduced = lv.fit_contraction(small_lv, 0.02, options={"tol": 1e-10})
    assert full.success and reduced.success
    g_full, g_red = np.asarray(full.params["gamma"]), np.asarray(reduced.params["gamma"])
    assert np.abs(g_full - g_red).max() < 1e-4 * max(g_full.max(), 1e-3) * 10
    assert abs(full.objective - reduced.objective) <= 1e-6 * full.objective
    assert lv.lv_state_residual(small_lv, full) <= 1e-8
    check = lvf.compare_duals(small_lv, full)
    assert check["scale"] == pytest.approx(1.0, abs=1e-6) and check["relative_error"] < 1e-6
