"""The mechanics core: derivatives vs finite differences, incompressibility, objectivity, Newton and
continuation behaviour, quadrature and interpolation exactness, mesh validation."""
from __future__ import annotations

import math
from itertools import product

import numpy as np
import pytest

from cardiac_nlp.errors import ConvergenceError, MeshError
from cardiac_nlp.fem import CellQuadrature, TaylorHoodSpace, tet_rule, tri_rule
from cardiac_nlp.materials import ConstitutiveModel, get_law
from cardiac_nlp.materials.kernels import kernels_for
from cardiac_nlp.mechanics.boundary import DirichletBC
from cardiac_nlp.mechanics.newton import ContinuationSolver, NewtonOptions, newton_solve
from cardiac_nlp.mechanics.problem import MechanicsProblem
from cardiac_nlp.mesh import TetMesh, box_mesh
from cardiac_nlp.verification.mms import DEFAULT_PARAMETERS, HO2009
from cardiac_nlp.verification.tangent import (DEFAULT_MODELS, build_test_problem, input_fd_errors,
                                              stretched_state, tangent_fd_error)

MODELS = {label: ConstitutiveModel(get_law(law), isochoric=iso, active_strain=a_s, active_stress=a_t)
          for label, law, iso, a_s, a_t in DEFAULT_MODELS}


def _shear_problem(n=2, shift=0.3, law="ho", isochoric=True, params=HO2009):
    """The thesis shear cube [0, 3]^3: x0 clamped, x1 shifted along y."""
    model = ConstitutiveModel(get_law(law), isochoric=isochoric)
    return MechanicsProblem(box_mesh(n, (3.0, 3.0, 3.0)), model, dict(params),
                            dirichlet=[DirichletBC("x0", (0, 1, 2), 0.0, name="x0"),
                                       DirichletBC("x1", (0, 1, 2), (0.0, shift, 0.0), name="x1")])


# ------------------------------------------------------------------------------------------- derivatives
@pytest.mark.parametrize("p1", [False, True], ids=["constant", "P1"])
@pytest.mark.parametrize("label", list(MODELS))
def test_tangent_matches_central_differences(label, p1):
    pb = build_test_problem(MODELS[label], n=1, p1_fields=p1)
    w = pb.apply_dirichlet(stretched_state(pb))
    assert tangent_fd_error(pb, w, eps=1e-6, n_dirs=2) < 1e-6


@pytest.mark.parametrize("p1", [False, True], ids=["constant", "P1"])
@pytest.mark.parametrize("label", ["ho", "ho-ti-active-strain", "neo-hookean-active-stress"])
def test_input_derivatives_match_central_differences(label, p1):
    pb = build_test_problem(MODELS[label], n=1, p1_fields=p1)
    w = pb.apply_dirichlet(stretched_state(pb))
    assert {"pressure:z0", "spring:x1", "dirichlet:x0"} <= set(pb.inputs)
    for name in pb.inputs:
        errs = input_fd_errors(pb, w, name, eps=1e-6)
        for kind, e in errs.items():
            tol = 1e-12 if kind == "vjp_vs_jacobian" else 1e-5
            assert e < tol, (name, kind, e)


def test_p1_field_jacobian_shape_and_constant_consistency():
    """A P1 field equal to a constant everywhere has a Jacobian whose row sums equal the constant's column."""
    model = MODELS["ho"]
    pc = build_test_problem(model, n=1, p1_fields=False)
    pv = build_test_problem(model, n=1, p1_fields=False)
    pv.set_inputs(a_f=np.full(pv.mesh.n_vertices, pc.inputs["a_f"][0]))
    w = pc.apply_dirichlet(stretched_state(pc))
    Jc = pc.input_jacobian(w, "a_f").toarray()
    Jv = pv.input_jacobian(w, "a_f")
    assert Jv.shape == (pv.n_free, pv.mesh.n_vertices)
    np.testing.assert_allclose(Jv.toarray().sum(axis=1), Jc[:, 0], rtol=1e-12, atol=1e-12)


# ------------------------------------------------------------------------------------------- incompressibility
def test_incompressibility_at_solution():
    pb = _shear_problem(n=2)
    res = newton_solve(pb, pb.zero_state())
    assert res.converged
    R = pb.residual(res.w, full=True)
    # int (J - 1) q = 0 for every P1 test function q, to the Newton tolerance
    assert np.abs(R[pb.space.n_u:]).max() < 1e-10
    J = np.linalg.det(pb.deformation_gradient(res.w))
    l2 = math.sqrt(float(np.sum(pb.cq.dx * (J - 1) ** 2)))
    assert l2 / math.sqrt(pb.mesh.volume()) < 5e-3
    # the discrete constraint holds exactly while J itself is only approximately 1
    assert np.abs(J - 1).max() > 1e-8


# ------------------------------------------------------------------------------------------- objectivity
def _random_rotations(rng, n):
    Q, R = np.linalg.qr(rng.standard_normal((n, 3, 3)))
    Q = Q * np.sign(np.diagonal(R, axis1=1, axis2=2))[:, None, :]
    Q[np.linalg.det(Q) < 0, :, 0] *= -1
    return Q


ENERGY_VARIANTS = [(law, iso, a_s, a_t) for law in ("ho", "ho-ti", "guccione", "neo-hookean")
                   for iso, a_s, a_t in ((False, False, False), (True, False, False), (False, True, False),
                                         (False, False, True), (True, True, True))]


@pytest.mark.parametrize("law,iso,a_s,a_t", ENERGY_VARIANTS)
def test_strain_energy_is_frame_indifferent(law, iso, a_s, a_t):
    model = ConstitutiveModel(get_law(law), isochoric=iso, active_strain=a_s, active_stress=a_t)
    k = kernels_for(model)
    rng = np.random.default_rng(3)
    n = 64
    F = np.eye(3) + 0.3 * rng.standard_normal((n, 3, 3))
    F[np.linalg.det(F) < 0, :, 0] *= -1
    Q = _random_rotations(rng, n)
    fib = np.tile(np.eye(3).reshape(9), (n, 1))
    params = DEFAULT_PARAMETERS[model.law.name]
    m = np.array([[params.get(name, {"gamma": 0.15, "Ta": 3.0}.get(name)) for name in model.field_names]] * n)
    p = np.zeros(n)
    e0 = k.energy(F, p, fib, m)
    e1 = k.energy(Q @ F, p, fib, m)
    np.testing.assert_allclose(e1, e0, rtol=1e-10, atol=1e-12)
    # and the first Piola stress transforms as P(QF) = Q P(F)
    P0 = k.stress(F, p, fib, m)[0]
    P1 = k.stress(Q @ F, p, fib, m)[0]
    np.testing.assert_allclose(P1, Q @ P0, rtol=1e-8, atol=1e-10 * np.abs(P0).max())


# ------------------------------------------------------------------------------------------- Newton
def test_newton_converges_quadratically():
    """Smooth law (Guccione): |R_k+1| <= C |R_k|^2 once close.  (With HO the Heaviside of I4 > 1 makes the
    tangent jump while quadrature points cross I4 = 1, so Newton is only quadratic once that set settles.)"""
    pb = _shear_problem(n=2, shift=0.6, law="guccione", isochoric=False, params=DEFAULT_PARAMETERS["guccione"])
    res = newton_solve(pb, pb.zero_state(), options=NewtonOptions(atol=1e-12, rtol=1e-14))
    assert res.converged and res.iterations <= 6
    h = res.history
    assert h[-1] < 1e-11
    tail = [(a, b) for a, b in zip(h[:-1], h[1:]) if a < 1e-1 and b > 1e-13]
    assert len(tail) >= 2, h
    for a, b in tail:
        assert b < 1.0 * a ** 2, h


def _stretch_problem():
    model = ConstitutiveModel(get_law("neo-hookean"))
    return MechanicsProblem(box_mesh(1, (1.0, 1.0, 1.0)), model, {"mu": 1.0},
                            dirichlet=[DirichletBC("x0", (0, 1, 2), 0.0, name="x0"),
                                       DirichletBC("x1", (0, 1, 2), 0.0, name="x1")])


def _x1_target(pb, dx):
    t = np.zeros_like(pb.inputs["dirichlet:x1"])
    t[:, 0] = dx
    return t


def test_continuation_halves_a_too_large_increment_and_reaches_the_target():
    pb = _stretch_problem()
    solver = ContinuationSolver(pb, max_increment={"dirichlet:x1": 10.0},  # one increment requested
                                newton=NewtonOptions(max_iter=4), max_halvings=4)
    res = solver.solve({"dirichlet:x1": _x1_target(pb, 0.8)})
    assert res.converged
    assert solver.stats["halvings"] >= 1
    np.testing.assert_allclose(pb.inputs["dirichlet:x1"][:, 0], 0.8)
    u = pb.space.split(res.w)[0]
    np.testing.assert_allclose(u[pb.bc_nodes("dirichlet:x1"), 0], 0.8)
    # the cache answers a repeated solve at once
    solver.solve({"dirichlet:x1": _x1_target(pb, 0.8)})
    assert solver.stats["cache_hits"] == 1


def test_impossible_solve_raises_convergence_error():
    pb = _stretch_problem()
    solver = ContinuationSolver(pb, max_increment={"dirichlet:x1": 0.5}, newton=NewtonOptions(max_iter=8),
                                max_halvings=3)
    with pytest.raises(ConvergenceError) as info:
        solver.solve({"dirichlet:x1": _x1_target(pb, -1.2)})  # squeeze the unit cube beyond zero length
    assert info.value.reached_fraction is not None and info.value.reached_fraction < 1
    np.testing.assert_allclose(pb.inputs["dirichlet:x1"], 0.0)  # inputs unchanged after the failure


# ------------------------------------------------------------------------------------------- quadrature
@pytest.mark.parametrize("degree", range(1, 11))
def test_tet_rule_is_exact(degree):
    xi, w = tet_rule(degree)
    assert np.all(w > 0) and np.all(xi >= -1e-14) and np.all(xi.sum(axis=1) <= 1 + 1e-14)
    for a, b, c in product(range(degree + 1), repeat=3):
        if a + b + c > degree:
            continue
        exact = math.factorial(a) * math.factorial(b) * math.factorial(c) / math.factorial(a + b + c + 3)
        approx = float(np.sum(w * xi[:, 0] ** a * xi[:, 1] ** b * xi[:, 2] ** c))
        assert abs(approx - exact) < 1e-14 + 1e-12 * exact, (degree, a, b, c)


@pytest.mark.parametrize("degree", range(1, 11))
def test_tri_rule_is_exact(degree):
    xi, w = tri_rule(degree)
    assert np.all(w > 0)
    for a, b in product(range(degree + 1), repeat=2):
        if a + b > degree:
            continue
        exact = math.factorial(a) * math.factorial(b) / math.factorial(a + b + 2)
        approx = float(np.sum(w * xi[:, 0] ** a * xi[:, 1] ** b))
        assert abs(approx - exact) < 1e-14 + 1e-12 * exact, (degree, a, b)


def test_cell_quadrature_integrates_polynomials_over_a_distorted_mesh():
    mesh = box_mesh(2, (2.0, 1.0, 3.0), origin=(0.5, -1.0, 0.0))
    rng = np.random.default_rng(0)
    mesh.points[:] += 0.02 * rng.standard_normal(mesh.points.shape) * (mesh.points != mesh.points.min(0)) \
        * (mesh.points != mesh.points.max(0))
    mesh.validate()
    cq = CellQuadrature(mesh, TaylorHoodSpace(mesh).p2.cell_nodes, 4)
    assert abs(cq.dx.sum() - mesh.volume()) < 1e-12
    # points move only within their boundary planes, so the domain is still the box: int y^2 is exact
    X = cq.points
    approx = float(np.sum(cq.dx * X[..., 1] ** 2))
    exact = 2.0 * 3.0 * ((0.0 ** 3 - (-1.0) ** 3) / 3.0)
    assert abs(approx - exact) < 1e-12


# ------------------------------------------------------------------------------------------- interpolation
def test_p2_interpolation_is_exact_for_quadratics():
    mesh = box_mesh(2, (1.0, 2.0, 1.5))
    space = TaylorHoodSpace(mesh)
    A = np.random.default_rng(1).standard_normal((3, 10))

    def basis(X):
        x, y, z = X[..., 0], X[..., 1], X[..., 2]
        return np.stack([np.ones_like(x), x, y, z, x * x, y * y, z * z, x * y, y * z, x * z], -1)

    def field(X):
        return basis(X) @ A.T

    def grad(X):
        x, y, z = X[..., 0], X[..., 1], X[..., 2]
        o, zero = np.ones_like(x), np.zeros_like(x)
        dB = np.stack([np.stack([zero, o, zero, zero, 2 * x, zero, zero, y, zero, z], -1),
                       np.stack([zero, zero, o, zero, zero, 2 * y, zero, x, z, zero], -1),
                       np.stack([zero, zero, zero, o, zero, zero, 2 * z, zero, y, x], -1)], -1)  # (..., 10, 3)
        return np.einsum("ia,...aj->...ij", A, dB)

    u = space.interpolate_u(field)
    cq = CellQuadrature(mesh, space.p2.cell_nodes, 5)
    uh = np.einsum("qa,cai->cqi", cq.N2, u[cq.cell_nodes])
    np.testing.assert_allclose(uh, field(cq.points), atol=1e-12)
    np.testing.assert_allclose(cq.gradient(u), grad(cq.points), atol=1e-11)
    # P1 pressure: linear functions are reproduced
    pv = 1.0 + 2 * mesh.points[:, 0] - mesh.points[:, 2]
    np.testing.assert_allclose(cq.p1_at_points(pv), 1.0 + 2 * cq.points[..., 0] - cq.points[..., 2], atol=1e-12)


# ------------------------------------------------------------------------------------------- meshes
def _one_tet(points):
    return TetMesh(np.asarray(points, float), np.array([[0, 1, 2, 3]]))



def test_p1_directors_interpolate_sign_free_and_equal_plain_interpolation_otherwise():
    mesh = box_mesh(2)
    cq = CellQuadrature(mesh, np.zeros((mesh.n_cells, 10), int), degree=2)
    rng = np.random.default_rng(3)
    base = np.array([1.0, 0.2, 0.1]) / np.linalg.norm([1.0, 0.2, 0.1])
    rows = base + 0.05 * rng.standard_normal((mesh.n_vertices, 3))
    rows = (rows / np.linalg.norm(rows, axis=1)[:, None])[:, None, :]  # one director per vertex, all alike
    np.testing.assert_array_equal(cq.p1_directors_at_points(rows), cq.p1_at_points(rows))
    flipped = rows * np.where(np.arange(mesh.n_vertices) % 2, -1.0, 1.0)[:, None, None]
    d = cq.p1_directors_at_points(flipped)[:, :, 0]
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    assert np.abs(d @ base).min() > 0.98  # the same line field as before the flips
    plain = cq.p1_at_points(flipped)[:, :, 0]
    assert np.linalg.norm(plain, axis=-1).min() < 0.5  # the plain average of +-d is short (arbitrary once normalised)


def test_mesh_validation_rejects_inverted_and_degenerate_cells():
    good = [[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]]
    _one_tet(good).validate()
    inverted = TetMesh(np.asarray(good, float), np.array([[0, 2, 1, 3]]))
    with pytest.raises(MeshError, match="inverted"):
        inverted.validate()
    assert inverted.fix_orientation().validate().cell_volumes()[0] > 0
    with pytest.raises(MeshError, match="degenerate"):
        _one_tet([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]]).validate()
    with pytest.raises(MeshError, match="NaN"):
        _one_tet([[0, 0, 0], [1, 0, 0], [0, np.nan, 0], [0, 0, 1]]).validate()
    with pytest.raises(MeshError, match="out of range"):
        TetMesh(np.asarray(good, float), np.array([[0, 1, 2, 4]])).validate()
    with pytest.raises(MeshError, match="tetrahedral"):
        TetMesh(np.asarray(good, float), np.array([[0, 1, 2]])).validate()


def test_box_mesh_facets_are_outward_and_marked():
    mesh = box_mesh((2, 1, 3), (2.0, 1.0, 3.0))
    P = mesh.points[mesh.facets]
    an = np.cross(P[:, 1] - P[:, 0], P[:, 2] - P[:, 0])
    c = P.mean(axis=1) - np.array([1.0, 0.5, 1.5])
    assert np.all(np.einsum("ij,ij->i", an, c) > 0)
    assert sorted(mesh.facet_names) == ["x0", "x1", "y0", "y1", "z0", "z1"]
    areas = {name: 0.5 * np.linalg.norm(an[mesh.facets_of(name)], axis=1).sum() for name in mesh.facet_names}
    np.testing.assert_allclose([areas["x0"], areas["y1"], areas["z0"]], [3.0, 6.0, 2.0])
    with pytest.raises(MeshError):
        mesh.facets_of("endo")
