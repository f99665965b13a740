"""Single-precision PARDISO factorisations with solves refined in double (linear_solver, Newton)."""
import numpy as np
import pytest
import scipy.sparse as sp

from cardiac_nlp.errors import InputError, SolverError
from cardiac_nlp.materials import ConstitutiveModel, get_law
from cardiac_nlp.mechanics import linear_solver as ls
from cardiac_nlp.mechanics.boundary import DirichletBC
from cardiac_nlp.mechanics.newton import NewtonOptions, newton_solve, resolved_factorization
from cardiac_nlp.mechanics.problem import MechanicsProblem
from cardiac_nlp.mesh import box_mesh

pytestmark = pytest.mark.skipif(not ls.available("pardiso"), reason="MKL PARDISO not available")

HO = dict(a=0.059, b=8.023, a_f=18.472, b_f=16.026, a_s=2.481, b_s=11.120, a_fs=0.216, b_fs=11.436)


def _cube(n=3):
    return MechanicsProblem(box_mesh(n, (3.0, 3.0, 3.0)), ConstitutiveModel(get_law("ho"), isochoric=True), dict(HO),
                            fibres=np.eye(3), dirichlet=[DirichletBC("x0", (0, 1, 2), 0.0, name="x0"),
                                                         DirichletBC("x1", (0, 1, 2), (0.0, 0.3, 0.0), name="x1")])


def test_refined_single_precision_solves_are_as_exact_as_double():
    pb = _cube()
    K = pb.evaluate(pb.zero_state()).tangent()
    rng = np.random.default_rng(0)
    b = rng.standard_normal((K.shape[0], 2))
    single = ls.factorize(K, "pardiso", symmetric=True, precision="single")
    double = ls.factorize(K, "pardiso", symmetric=True)
    x, y = single.solve(b), double.solve(b)
    rel = np.linalg.norm(K @ x - b, axis=0) / np.linalg.norm(b, axis=0)
    rel_double = np.linalg.norm(K @ y - b, axis=0) / np.linalg.norm(b, axis=0)
    assert np.all(rel <= 100 * ls.PardisoFactorization.SINGLE_RTOL)  # where the sweeps stop contracting
    assert np.all(rel <= 100 * np.maximum(rel_double, 1e-16))
    assert single.refinement_sweeps >= 1  # the unrefined single-precision solve is not that accurate
    np.testing.assert_allclose(x, y, rtol=0, atol=1e-10 * np.abs(y).max())
    np.testing.assert_allclose(single.solve_transpose(b[:, 0]), y[:, 0], rtol=0, atol=1e-10 * np.abs(y).max())


def test_single_precision_refuses_a_matrix_too_ill_conditioned_for_it():
    n = 9  # Hilbert matrix: condition number ~5e11, beyond single precision
    H = sp.csr_matrix(1.0 / (np.arange(n)[:, None] + np.arange(n)[None, :] + 1.0))
    with pytest.raises(SolverError, match="single-precision"):
        ls.factorize(H, "pardiso", symmetric=True, precision="single").solve(np.ones(n))


def test_newton_in_single_precision_follows_the_double_precision_iterates():
    pb = _cube()
    target = pb.inputs["dirichlet:x1"].copy()
    pb.inputs = pb.with_inputs({"dirichlet:x1": np.zeros_like(target)})
    runs = {p: newton_solve(pb, pb.zero_state(), pb.with_inputs({"dirichlet:x1": target}),
                            NewtonOptions(factorization_precision=p, linear_solver="pardiso", forcing=0.0))
            for p in ("double", "single")}
    assert runs["single"].converged and runs["double"].converged
    assert runs["single"].iterations == runs["double"].iterations
    np.testing.assert_allclose(runs["single"].history, runs["double"].history, rtol=1e-6, atol=1e-13)
    d = runs["double"].w
    assert np.linalg.norm(runs["single"].w - d) <= 1e-12 * np.linalg.norm(d)
    assert set(runs["single"].seconds) == {"evaluation", "tangent", "factorization", "linear_solve"}


def test_inexact_newton_saves_substitutions_and_keeps_the_iterates(monkeypatch):
    pb = _cube()
    target = pb.inputs["dirichlet:x1"].copy()
    subs = []
    original = ls.PardisoFactorization._substitute

    def counted(self, b, transpose):
        subs[-1] += 1
        return original(self, b, transpose)

    monkeypatch.setattr(ls.PardisoFactorization, "_substitute", counted)
    runs = {}
    for forcing in (0.0, 1e-2):
        subs.append(0)
        pb.inputs = pb.with_inputs({"dirichlet:x1": np.zeros_like(target)})
        runs[forcing] = newton_solve(pb, pb.zero_state(), pb.with_inputs({"dirichlet:x1": target}),
                                     NewtonOptions(factorization_precision="single", linear_solver="pardiso",
                                                   forcing=forcing, reuse_factorization=False))
    exact, inexact = runs[0.0], runs[1e-2]
    assert inexact.converged and inexact.iterations == exact.iterations
    assert np.linalg.norm(inexact.w - exact.w) <= 1e-12 * np.linalg.norm(exact.w)
    assert subs[1] < subs[0]  # fewer refinement sweeps for the early, loose steps
    # the loosest step is still much more exact than the quadratic convergence needs
    np.testing.assert_allclose(inexact.history[:3], exact.history[:3], rtol=1e-3)


def test_newton_falls_back_to_double_when_the_refinement_stalls(monkeypatch):
    pb = _cube(2)
    target = pb.inputs["dirichlet:x1"].copy()
    pb.inputs = pb.with_inputs({"dirichlet:x1": np.zeros_like(target)})
    ref = newton_solve(pb, pb.zero_state(), pb.with_inputs({"dirichlet:x1": target}),
                       NewtonOptions(factorization_precision="double", linear_solver="pardiso", forcing=0.0))
    monkeypatch.setattr(ls.PardisoFactorization, "SINGLE_MAX_SWEEPS", 0)  # every refined solve "stalls"
    monkeypatch.setattr(ls.PardisoFactorization, "SINGLE_RTOL", 0.0)
    res = newton_solve(pb, pb.zero_state(), pb.with_inputs({"dirichlet:x1": target}),
                       NewtonOptions(factorization_precision="single", linear_solver="pardiso", forcing=0.0))
    assert res.converged and res.iterations == ref.iterations
    assert res.factorizations == ref.factorizations + 1  # the one single-precision attempt, then double
    assert np.linalg.norm(res.w - ref.w) <= 1e-13 * np.linalg.norm(ref.w)


def test_auto_precision_by_symmetry_and_size():
    small = _cube(2)
    assert resolved_factorization(small, NewtonOptions()).precision == "double"
    assert resolved_factorization(small, NewtonOptions(factorization_precision="single")).precision == "single"
    with pytest.raises(InputError, match="precision"):
        NewtonOptions(factorization_precision="half")
