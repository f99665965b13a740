"""The symmetric part of nearly symmetric (follower-pressure) tangents as PARDISO factorisation, refined
against K; inexact Newton steps with it; adjoints by GMRES with an older factorisation."""
import numpy as np
import pytest

from cardiac_nlp.errors import SolverError
from cardiac_nlp.experiments.lv import contraction as lv
from cardiac_nlp.mechanics import linear_solver as ls
from cardiac_nlp.mechanics.adjoint import adjoint_solve
from cardiac_nlp.mechanics.newton import ContinuationSolver, NewtonOptions, NewtonResult, resolved_factorization

pytestmark = pytest.mark.skipif(not ls.available("pardiso"), reason="MKL PARDISO not available")


@pytest.fixture(scope="module")
def lv_state():
    p = lv.make_lv_problem(resolution=(3, 6, 1))
    pb = p.mechanics
    return p, pb, pb.evaluate(p.w_passive).tangent()


def _rel(K, x, b):
    return np.linalg.norm(b - K @ x, axis=0) / np.linalg.norm(b, axis=0)


def test_symmetric_part_solves_are_as_exact_as_the_lu(lv_state):
    _, pb, K = lv_state
    asym = abs(K - K.T).max() / abs(K).max()
    assert 0 < asym < 1e-2  # the follower pressure: non-symmetric, but nearly
    rng = np.random.default_rng(0)
    b = rng.standard_normal((K.shape[0], 3))
    fac = ls.factorize(K, "pardiso", symmetric_part=True)
    assert fac.symmetric_part
    assert np.all(_rel(K, fac.solve(b), b) <= 1e-13)
    assert np.all(_rel(K.T, fac.solve_transpose(b), b) <= 1e-13)
    raw = _rel(K, fac.precondition(b), b)  # one substitution with the symmetric part: inexact
    assert np.all(raw > 1e-12) and np.all(raw < 1e-1)
    loose = fac.solve(b[:, 0], rtol=1e-4)
    assert 1e-14 < _rel(K, loose, b[:, 0]) <= 1e-4  # an inexact-Newton solve stops early
    assert resolved_factorization(pb, NewtonOptions()).symmetric_part
    assert not resolved_factorization(pb, NewtonOptions(nonsymmetric_factorization="lu")).symmetric_part


def test_symmetric_part_refuses_a_matrix_far_from_symmetric(lv_state):
    _, _, K = lv_state
    skew = K.copy()
    upper = (skew.indices > np.repeat(np.arange(K.shape[0]), np.diff(K.indptr)))
    skew.data = np.where(upper, 3.0 * skew.data, -skew.data)  # a large antisymmetric part
    with pytest.raises(SolverError, match="symmetric-part"):
        ls.factorize(skew, "pardiso", symmetric_part=True).solve(np.ones(K.shape[0]))


def test_newton_with_the_symmetric_part_reaches_the_lu_state(lv_state):
    p, pb, _ = lv_state
    target = {"pressure:endo": np.array([2.0]), "gamma": np.full(p.n_vertices, 0.05)}
    start = p.inputs(np.zeros(p.n_vertices))
    runs = {}
    for mode in ("lu", "auto"):
        cs = ContinuationSolver(pb, max_increment={"gamma": 0.02, "pressure:endo": 0.5},
                                newton=NewtonOptions(atol=1e-9, max_iter=15, nonsymmetric_factorization=mode))
        runs[mode] = (cs.solve(target, p.w_passive, start), cs)
    (lu, cs_lu), (sym, cs_sym) = runs["lu"], runs["auto"]
    assert lu.converged and sym.converged
    assert cs_sym.kind.symmetric_part  # no stall: the symmetric part all along
    assert abs(cs_sym.stats["newton_iterations"] - cs_lu.stats["newton_iterations"]) <= 1
    assert np.linalg.norm(sym.w - lu.w) <= 1e-10 * np.linalg.norm(lu.w)


def test_adjoint_by_gmres_with_an_older_factorisation(lv_state):
    p, pb, K0 = lv_state
    cs = ContinuationSolver(pb, max_increment={"gamma": 0.02, "pressure:endo": 0.5},
                            newton=NewtonOptions(atol=1e-9, max_iter=15))
    res = cs.solve({"pressure:endo": np.array([1.5]), "gamma": np.full(p.n_vertices, 0.04)}, p.w_passive,
                   p.inputs(np.zeros(p.n_vertices)))
    K = res.tangent
    older = ls.factorize(K0, "pardiso", symmetric_part=True)  # (after the solve: the handle holds it)
    rhs = np.random.default_rng(1).standard_normal(K.shape[0])
    # a result that holds only the factorisation of the passive tangent (refinement sweeps do not contract)
    stale = NewtonResult(res.w, True, 0, 0.0, factorization=older, kind=res.kind)
    stale.tangent = K
    lam = adjoint_solve(pb, stale, rhs)
    assert stale.factorization is older  # solved by GMRES with it, not by a new factorisation
    assert _rel(K.T, lam, rhs) <= 1e-10


def test_loose_intermediate_increments_reach_the_same_end_state(lv_state):
    """Algorithm 1's homotopy with one Newton correction per intermediate increment: fewer iterations, the same
    converged end of the path."""
    p, pb, _ = lv_state
    target = {"pressure:endo": np.array([1.0]), "gamma": np.full(p.n_vertices, 0.1)}
    start = p.inputs(np.zeros(p.n_vertices))
    runs = {}
    for rtol in (None, lv.INTERMEDIATE_RTOL):
        cs = ContinuationSolver(pb, max_increment={"gamma": 0.02, "pressure:endo": 0.5}, predictor="secant",
                                newton=NewtonOptions(atol=1e-9, max_iter=15), intermediate_rtol=rtol)
        runs[rtol] = (cs.solve(target, p.w_passive, start), cs.stats)
    (tight, st_tight), (loose, st_loose) = runs[None], runs[lv.INTERMEDIATE_RTOL]
    assert tight.converged and loose.converged
    assert st_loose["steps"] == st_tight["steps"] == 5
    assert st_loose["newton_iterations"] < st_tight["newton_iterations"]
    assert tight.residual_norm <= 1e-9 and loose.residual_norm <= 1e-9
    assert np.linalg.norm(loose.w - tight.w) <= 1e-9 * np.linalg.norm(tight.w)
