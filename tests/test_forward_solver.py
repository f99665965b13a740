"""The forward solver at its floor: compiled assembly against the numpy forms, the fixed-pattern PARDISO path,
the matrix-free tangent action, the Newton globalisation (merits, damping) and the continuation predictors,
and the gmsh ventricle."""
from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from cardiac_nlp.errors import InputError
from cardiac_nlp.fem import native
from cardiac_nlp.fem.assembly import SparseAssembler, scatter_vector
from cardiac_nlp.materials import ConstitutiveModel, get_law
from cardiac_nlp.mechanics import forms
from cardiac_nlp.mechanics import linear_solver as ls
from cardiac_nlp.mechanics.boundary import DirichletBC, PressureBC
from cardiac_nlp.mechanics.newton import ContinuationSolver, NewtonOptions, newton_solve, tangent_predictor
from cardiac_nlp.mechanics.problem import MechanicsProblem
from cardiac_nlp.mesh import box_mesh
from cardiac_nlp.verification.mms import HO2009
from cardiac_nlp.verification.tangent import DEFAULT_MODELS, build_test_problem, stretched_state

MODELS = {label: ConstitutiveModel(get_law(law), isochoric=iso, active_strain=a_s, active_stress=a_t)
          for label, law, iso, a_s, a_t in DEFAULT_MODELS}


def _cube(n=2, shift=0.3, law="ho", params=HO2009):
    model = ConstitutiveModel(get_law(law), isochoric=True)
    return MechanicsProblem(box_mesh(n, (3.0, 3.0, 3.0)), model, dict(params), fibres=np.eye(3),
                            dirichlet=[DirichletBC("x0", (0, 1, 2), 0.0, name="x0"),
                                       DirichletBC("x1", (0, 1, 2), (0.0, shift, 0.0), name="x1")])


# ----------------------------------------------------------------------------------------- compiled assembly
@pytest.mark.skipif(not native.available(), reason="no C compiler")
@pytest.mark.parametrize("label", ["ho-iso", "neo-hookean-active-stress"])
def test_compiled_assembly_equals_the_numpy_forms(label):
    pb = build_test_problem(MODELS[label], n=2, p1_fields=True)
    w = pb.apply_dirichlet(stretched_state(pb))
    cq = pb.cq
    u, p = pb.space.split(w)
    F, pq = pb._point_state(w)
    F_np = np.einsum("cai,cqaj->cqij", u[cq.cell_nodes], cq.dN).reshape(-1, 3, 3) + np.eye(3)
    np.testing.assert_allclose(F, F_np, rtol=0, atol=1e-13)
    np.testing.assert_allclose(pq, cq.p1_at_points(p).reshape(-1), rtol=0, atol=1e-13)
    m = pb.fields_at_points(pb.inputs)
    P, Jm1, cof, A = pb.kernels.tangent(F, pq, pb.fibres, m)
    R = np.zeros(pb.space.n_dofs)
    assert native.residual(R, pb.space.cell_dofs, cq.dN, cq.dx, cq.N1, P, Jm1)
    Re = np.hstack([forms.residual_u(cq.dN, cq.dx, P), forms.residual_p(cq.dx, cq.N1, Jm1)])
    np.testing.assert_allclose(R, scatter_vector(pb.space.cell_dofs, Re, pb.space.n_dofs), atol=1e-12)
    # tangent: compiled scatter into the fixed pattern == numpy element blocks + bincount
    Ke = forms.tangent_blocks_numpy(cq.dN, cq.dx, cq.N1, A, cof)
    asm = pb._tangent_assembler()
    data = asm.new_data()
    assert native.tangent_into(data, asm.block_positions[0], cq.dN, cq.dx, cq.N1, A, cof)
    pos = asm.block_positions[0].reshape(-1)
    keep = pos >= 0
    ref = np.bincount(pos[keep], weights=Ke.reshape(-1)[keep], minlength=asm.nnz)
    np.testing.assert_allclose(data, ref, atol=1e-10 * np.abs(ref).max())
    K = asm.csr(data)
    assert abs(K - K.T).max() <= 1e-9 * abs(K).max()  # hyperelastic K_uu and K_pu = K_up^T
    np.testing.assert_allclose(native.tangent_blocks(cq.dN, cq.dx, cq.N1, A, cof), Ke, atol=1e-10 * np.abs(Ke).max())


def test_assembled_matrices_share_one_read_only_pattern():
    pb = _cube(1)
    w = pb.apply_dirichlet(pb.zero_state(), pb.inputs) * 0.1
    K1 = pb.residual_and_tangent(w)[1]
    K2 = pb.residual_and_tangent(2 * w)[1]
    assert np.shares_memory(K1.indices, K2.indices) and np.shares_memory(K1.indptr, K2.indptr)
    with pytest.raises(ValueError):
        K1.indices[0] = 1  # an in-place edit would corrupt every matrix of the problem
    # the generic assembler keeps its old contract: a list of blocks into one pattern
    mesh = box_mesh(1)
    asm = SparseAssembler([mesh.cells, mesh.cells[:2]], [mesh.cells, mesh.cells[:2]], (mesh.n_vertices,) * 2)
    M = asm.matrix([np.ones((mesh.n_cells, 4, 4)), np.ones((2, 4, 4))]).toarray()
    dense = np.zeros((mesh.n_vertices,) * 2)
    for c in list(mesh.cells) + list(mesh.cells[:2]):
        dense[np.ix_(c, c)] += 1
    np.testing.assert_array_equal(M, dense)


@pytest.mark.parametrize("label", ["ho", "ho-ti-active-strain"])
def test_tangent_action_is_the_full_tangent_times_a_vector(label):
    pb = build_test_problem(MODELS[label], n=1, p1_fields=True)  # with follower pressure and springs
    w = pb.apply_dirichlet(stretched_state(pb))
    v = np.random.default_rng(4).standard_normal(pb.space.n_dofs)
    lin = pb.evaluate(w)
    Kv = pb.tangent_full(w) @ v
    np.testing.assert_allclose(lin.tangent_action(v), Kv, atol=1e-10 * np.abs(Kv).max())


def test_evaluate_reports_min_jacobian_and_admissibility():
    pb = _cube(1)
    w = pb.apply_dirichlet(pb.zero_state())
    w[pb.free] = 0.0
    lin = pb.evaluate(pb.zero_state(), tangent=False)
    assert lin.min_jacobian == pytest.approx(1.0) and lin.admissible
    with pytest.raises(ValueError):
        lin.tangent()
    u = np.zeros((pb.space.p2.n_nodes, 3))
    u[:, 0] = -2.0 * pb.space.p2.node_coords[:, 0]  # x -> -x: every cell inverted
    bad = pb.evaluate(pb.space.join(u, np.zeros(pb.space.n_p)), tangent=False)
    assert bad.min_jacobian < 0 and not bad.admissible
    assert pb.min_jacobian(pb.space.join(u, np.zeros(pb.space.n_p))) == pytest.approx(bad.min_jacobian)


# ----------------------------------------------------------------------------------------- PARDISO
@pytest.mark.skipif(not ls.available("pardiso"), reason="pypardiso/MKL not available")
@pytest.mark.parametrize("symmetric", [True, False])
def test_pardiso_on_the_fixed_pattern(symmetric):
    pb = build_test_problem(MODELS["ho"], n=1, pressure=not symmetric)
    assert pb.symmetric_tangent == symmetric
    w = pb.apply_dirichlet(stretched_state(pb))
    R, K = pb.residual_and_tangent(w)
    ls.PardisoFactorization._handles.clear()
    f = ls.factorize(K, "pardiso", symmetric=symmetric)
    x, xt = f.solve(R), f.solve_transpose(R)
    B = np.column_stack([R, 2 * R])
    X = f.solve(B)
    assert np.linalg.norm(K @ x - R) <= 1e-10 * np.linalg.norm(R)
    assert np.linalg.norm(K.T @ xt - R) <= 1e-10 * np.linalg.norm(R)
    np.testing.assert_allclose(X[:, 1], 2 * x, rtol=1e-10, atol=1e-14)
    handle = f._h
    g = ls.factorize(pb.residual_and_tangent(1.01 * w)[1], "pardiso", symmetric=symmetric)
    assert g._h is handle  # same pattern: the analysis is reused
    assert g.current and not f.current
    x2 = f.solve(R)  # superseded: refactorises privately, same answer
    np.testing.assert_allclose(x2, x, rtol=1e-9, atol=1e-14)
    with pytest.raises(ls.SolverError):
        bad = K.copy()
        bad.data[0] = np.nan
        ls.factorize(bad, "pardiso", symmetric=symmetric)


@pytest.mark.skipif(not ls.available("pardiso"), reason="pypardiso/MKL not available")
def test_pardiso_symmetric_indefinite_falls_back_to_bunch_kaufman_on_a_zero_pivot():
    # two 2x2 saddle blocks with zero diagonals (stored): in any order the first 1x1 pivot is zero, diagonal
    # pivoting must perturb it, the factorisation is redone with Bunch-Kaufman 2x2 pivots and the solve is exact
    dense = np.array([[0.0, 1.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 2.0], [0.0, 0.0, 2.0, 0.0]])
    K = sp.csr_matrix(dense + np.eye(4))
    K.setdiag(0.0)  # the diagonal stays in the pattern, with zero values
    assert K.nnz == 8 and np.array_equal(K.toarray(), dense)
    b = np.array([1.0, -2.0, 0.5, 3.0])
    ls.PardisoFactorization._handles.clear()
    f = ls.factorize(K, "pardiso", symmetric=True)
    x = f.solve(b)
    np.testing.assert_allclose(K @ x, b, rtol=1e-12, atol=1e-12)
    assert f._h.solver.iparm[20] == 1


# ----------------------------------------------------------------------------------------- Newton
def test_newton_options_reject_an_unknown_merit():
    with pytest.raises(InputError):
        NewtonOptions(merit="energy")
    with pytest.raises(InputError):
        ContinuationSolver(_cube(1), predictor="quadratic")


@pytest.mark.parametrize("merit", ["natural", "residual"])
def test_newton_merits_reach_the_same_solution(merit):
    pb = _cube(2, shift=0.6)
    target = pb.inputs
    res = newton_solve(pb, pb.zero_state(), target, NewtonOptions(merit=merit, max_iter=40))
    assert res.converged and res.residual_norm < 1e-10
    assert res.evaluations >= res.iterations and len(res.damping) == res.iterations
    assert all(0 < d <= 1 for d in res.damping)
    plain = newton_solve(pb, pb.zero_state(), target, NewtonOptions(line_search=False, max_iter=40))
    assert plain.converged
    np.testing.assert_allclose(res.w, plain.w, atol=1e-9)


def test_newton_result_tangent_is_the_tangent_at_the_returned_state():
    pb = _cube(2)
    res = newton_solve(pb, pb.zero_state())
    K_ref = pb.residual_and_tangent(res.w)[1]
    assert abs(res.tangent - K_ref).max() <= 1e-12 * abs(K_ref).max()
    assert res.tangent is res.tangent  # assembled once


def test_watchdog_accepts_a_full_step_that_raises_the_residual():
    """The beam's first Newton step raises ||R|| 30-fold and is still the right step: the non-monotone
    watchdog takes it (as many iterations as plain Newton), the monotone test crawls."""
    model = ConstitutiveModel(get_law("guccione"), isochoric=False)
    from cardiac_nlp.benchmarks.land2015 import GUCCIONE_PROBLEM1
    pb = MechanicsProblem(box_mesh((10, 1, 1), (10.0, 1.0, 1.0)), model, dict(GUCCIONE_PROBLEM1),
                          fibres=np.eye(3), dirichlet=[DirichletBC("x0", (0, 1, 2), 0.0, name="x0")],
                          pressure=[PressureBC("z0", 0.001, name="z0")])
    nat = newton_solve(pb, pb.zero_state(), options=NewtonOptions(merit="natural"))
    mono = newton_solve(pb, pb.zero_state(), options=NewtonOptions(merit="residual", watchdog=0, max_iter=40))
    plain = newton_solve(pb, pb.zero_state(), options=NewtonOptions(line_search=False))
    assert nat.converged and plain.converged
    assert nat.history[1] > 10 * nat.history[0]  # the residual grew on the way
    assert nat.iterations <= plain.iterations
    assert not mono.converged or mono.iterations > 2 * nat.iterations  # the monotone test crawls here
    np.testing.assert_allclose(nat.w, plain.w, atol=1e-9)


def test_tangent_predictor_lifts_dirichlet_values_and_saves_iterations():
    pb = _cube(2, shift=0.2)
    res0 = newton_solve(pb, pb.zero_state())
    target = pb.with_inputs({"dirichlet:x1": 1.5 * pb.inputs["dirichlet:x1"]})
    guess = tangent_predictor(pb, res0.w, target, res0.factorization)
    assert guess is not None
    np.testing.assert_allclose(guess[pb.constrained], pb.apply_dirichlet(res0.w, target)[pb.constrained])
    with_pred = newton_solve(pb, guess, target)
    without = newton_solve(pb, res0.w, target)
    assert with_pred.converged and without.converged
    assert with_pred.iterations < without.iterations
    np.testing.assert_allclose(with_pred.w, without.w, atol=1e-9)


@pytest.mark.parametrize("predictor", ["tangent", "secant", "none"])
def test_continuation_predictors_reach_the_same_state(predictor):
    from cardiac_nlp.benchmarks.land2015 import problem1
    pb = problem1(1)
    solver = ContinuationSolver(pb, max_increment={"pressure:z0": 0.001}, predictor=predictor,
                                newton=NewtonOptions(max_iter=30))
    res = solver.solve({"pressure:z0": [0.004]})
    assert res.converged
    if predictor == "none":
        assert solver.stats["predictions"] == 0
    else:
        assert solver.stats["predictions"] >= 2
    ref = ContinuationSolver(problem1(1), max_increment={"pressure:z0": 0.001}, predictor="none",
                             newton=NewtonOptions(line_search=False)).solve({"pressure:z0": [0.004]})
    np.testing.assert_allclose(res.w, ref.w, atol=1e-8)


def test_continuation_reuses_the_last_factorisation_only_for_its_own_state():
    from cardiac_nlp.benchmarks.land2015 import problem1
    pb = problem1(1)
    solver = ContinuationSolver(pb, max_increment={"pressure:z0": 0.002})
    r1 = solver.solve({"pressure:z0": [0.002]})
    n1 = solver.stats["predictions"]
    solver.solve({"pressure:z0": [0.003]}, r1.w)  # continues from the state it returned: predicted
    assert solver.stats["predictions"] == n1 + 1
    solver.solve({"pressure:z0": [0.0035]}, r1.w.copy())  # another array: no factorisation is assumed for it
    assert solver.stats["predictions"] == n1 + 1


# ----------------------------------------------------------------------------------------- gmsh ventricle
def test_gmsh_ventricle_is_a_valid_tagged_mesh_on_the_exact_surfaces():
    from cardiac_nlp.geometry.gmsh_ventricle import gmsh_ellipsoid
    lv = gmsh_ellipsoid("land2015", 3.0)
    mesh, g = lv.mesh, lv.geometry
    assert mesh.n_cells > 500 and np.all(mesh.cell_volumes() > 0)
    assert abs(mesh.volume() - g.wall_volume()) < 0.02 * g.wall_volume()
    np.testing.assert_allclose(mesh.points[lv.endo_apex_vertex], g.endo_apex, atol=1e-9)
    np.testing.assert_allclose(mesh.points[lv.epi_apex_vertex], g.epi_apex, atol=1e-9)
    for name, t in (("endo", 0.0), ("epi", 1.0)):
        v = np.unique(mesh.facets[mesh.facets_of(name)])
        np.testing.assert_allclose(lv.coords[v, 0], t, atol=1e-6)  # vertices on the ellipsoid
    base = np.unique(mesh.facets[mesh.facets_of("base")])
    np.testing.assert_allclose(mesh.points[base, 2], g.base_z, atol=1e-9)
    again = gmsh_ellipsoid("land2015", 3.0)
    np.testing.assert_array_equal(again.mesh.cells, mesh.cells)  # deterministic
    # graded: the edges at the apex are shorter than the edges at the base
    fine = gmsh_ellipsoid("land2015", 2.2)
    P = fine.mesh.points[fine.mesh.cells]
    edges = np.linalg.norm(P[:, [0, 0, 0, 1, 1, 2]] - P[:, [1, 2, 3, 2, 3, 3]], axis=2).mean(axis=1)
    centre = P.mean(axis=1)
    near_apex = np.linalg.norm(centre - g.endo_apex, axis=1) < 3.0
    near_base = centre[:, 2] > g.base_z - 3.0
    assert edges[near_apex].mean() < 0.9 * edges[near_base].mean()
    with pytest.raises(InputError):
        gmsh_ellipsoid("land2015", -1.0)


def test_land_problem2_first_load_step_on_the_gmsh_mesh():
    from cardiac_nlp.benchmarks.land2015_ventricle import run_problem2
    r = run_problem2(0, mesher="gmsh", pressure=1.0, pressure_increment=1.0)
    assert r["converged"] and r["mesher"] == "gmsh" and r["load_steps"] == 1
    endo, epi = np.array(r["endo_apex"]), np.array(r["epi_apex"])
    np.testing.assert_allclose(endo[:2], 0.0, atol=0.1)
    assert -22.0 < endo[2] < -17.0 and epi[2] < endo[2]
    assert r["cavity_volume_mm3"] > r["reference_cavity_volume_mm3"]
    with pytest.raises(InputError):
        run_problem2(0, mesher="delaunay")


@pytest.mark.slow
def test_land_problem2_on_the_gmsh_mesh():
    from cardiac_nlp.benchmarks.land2015_ventricle import run_problem2
    r = run_problem2(0, mesher="gmsh", pressure_increment=2.5)
    assert r["converged"] and r["mesher"] == "gmsh"
    endo, epi = np.array(r["endo_apex"]), np.array(r["epi_apex"])
    np.testing.assert_allclose(endo[:2], 0.0, atol=0.1)
    assert -29.0 < endo[2] < -25.0 and epi[2] < endo[2]
    with pytest.raises(InputError):
        run_problem2(0, mesher="delaunay")
