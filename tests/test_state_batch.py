"""StateBatch (all states of a mechanics problem at once) against MechanicsProblem and finite differences.

The batch must reproduce the forward solver's residual, tangent and input Jacobian exactly (same kernels
and element forms), and its Lagrangian Hessian must be the derivative of its Jacobian: checked by central
differences of J(x)^T y along random directions over all columns (states and controls), on the coarsest LV
(follower pressure, base springs, rotated fibres, gamma a P1 field) and the N = 1 shear cube (eight
constant parameters, consistent plate reactions as functionals).
"""
from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np
import pytest
import scipy.sparse as sp

from cardiac_nlp.errors import InputError
from cardiac_nlp.experiments.shear.fullspace import _top_row_indicator, forward_states
from cardiac_nlp.experiments.shear.model import FEShearModel
from cardiac_nlp.materials import ConstitutiveModel
from cardiac_nlp.materials.kernels import kernels_for
from cardiac_nlp.materials.laws import get_law
from cardiac_nlp.mechanics.state_batch import StateBatch

HO = np.array([0.5, 5.0, 2.0, 5.0, 1.0, 5.0, 0.5, 5.0])


@pytest.fixture(scope="module")
def lv_case():
    from cardiac_nlp.experiments.lv import contraction as lv

    problem = lv.make_lv_problem(resolution=(3, 6, 1))
    pb = problem.mechanics
    nv = pb.mesh.n_vertices
    rng = np.random.default_rng(1)
    gamma = np.array([0.03 + 0.02 * rng.random(nv), 0.05 * rng.random(nv)])
    W = np.array([problem.forward(g).w for g in gamma]) + 1e-3 * rng.standard_normal((2, pb.space.n_dofs))
    inputs = [pb.with_inputs({"pressure:endo": np.array([1.0 + 0.3 * k])}) for k in range(2)]
    e = np.zeros(pb.space.n_dofs)
    e[pb.free[:40]] = rng.standard_normal(40)
    batch = StateBatch(pb, inputs, {"gamma": nv}, functionals=[(1, e)])
    return problem, batch, batch.full_states(W), gamma, problem.volume


@pytest.fixture(scope="module")
def shear_case():
    sm = FEShearModel(1, "ho", quadrature_degree=2)
    pb, _ = sm.problem("FS")
    res = forward_states(sm, "FS", [0.1, 0.3], HO)
    rng = np.random.default_rng(2)
    W = np.array([r.w for r in res]) + 1e-3 * rng.standard_normal((2, pb.space.n_dofs))
    e = _top_row_indicator(pb, 1)
    batch = StateBatch(pb, [r.inputs for r in res], {k: 1 for k in sm.param_names}, functionals=[(0, e), (1, e)])
    return sm, batch, batch.full_states(W), np.array([HO, 1.1 * HO]), e


def _state_inputs(batch, k, M):
    inputs = dict(batch.inputs[k])
    for f in batch.fields:
        inputs[f.name] = M[k, f.offset:f.offset + f.size]
    return inputs


def _unpack(batch, W, x):
    K, nf = batch.K, batch.n_free
    Wx = W.copy()
    Wx[:, batch.free] = x[:K * nf].reshape(K, nf)
    return Wx, x[K * nf:].reshape(K, batch.n_m)


def _point(batch, W, M):
    return np.concatenate([W[:, batch.free].ravel(), M.ravel()])


@pytest.mark.parametrize("case", ["lv_case", "shear_case"])
def test_batch_reproduces_the_forward_residual_tangent_and_input_jacobian(case, request):
    _, batch, W, M, _ = request.getfixturevalue(case)
    pb = batch.problem
    R = batch.residuals(W, M)
    J = batch.jacobian_matrix(W, M).toarray()
    nf, K = batch.n_free, batch.K
    for k in range(K):
        inputs = _state_inputs(batch, k, M)
        Rk = pb.residual(W[k], inputs, full=True)
        assert np.allclose(R[k], Rk, rtol=1e-12, atol=1e-12 * np.abs(Rk).max())
        _, Kk = pb.residual_and_tangent(W[k], inputs)
        rows = slice(k * nf, (k + 1) * nf)
        assert np.allclose(J[rows, rows], Kk.toarray(), rtol=1e-12, atol=1e-12 * abs(Kk).max())
        for f in batch.fields:
            c0 = K * nf + k * batch.n_m + f.offset
            Jm = pb.input_jacobian(W[k], f.name, inputs).toarray()
            assert np.allclose(J[rows, c0:c0 + f.size], Jm, rtol=1e-12, atol=1e-12 * np.abs(Jm).max())
        off_state = np.delete(np.arange(K * nf), np.arange(k * nf, (k + 1) * nf))
        assert not J[rows][:, off_state].any()  # block-diagonal in the states


@pytest.mark.parametrize("case", ["lv_case", "shear_case"])
def test_batch_jacobian_and_hessian_match_central_differences(case, request):
    _, batch, W, M, _ = request.getfixturevalue(case)
    rng = np.random.default_rng(3)
    x = _point(batch, W, M)
    J = batch.jacobian_matrix(W, M)
    lam = rng.standard_normal(batch.K * batch.n_free)
    mu = rng.standard_normal(batch.n_functionals)
    H = batch.hessian_matrix(W, M, batch.multipliers(lam.reshape(batch.K, -1), mu))
    assert abs(H - H.T).max() <= 1e-12 * abs(H).max()
    y = np.concatenate([lam, mu])
    for _ in range(2):
        d = rng.standard_normal(x.size)
        h = 1e-6
        (Wp, Mp), (Wm, Mm) = _unpack(batch, W, x + h * d), _unpack(batch, W, x - h * d)

        def rows(Wx, Mx):
            return np.concatenate([batch.free_residuals(Wx, Mx).ravel(), batch.functional_values(Wx, Mx)])

        fd_J = (rows(Wp, Mp) - rows(Wm, Mm)) / (2 * h)
        assert np.abs(fd_J - J @ d).max() <= 1e-7 * np.abs(J @ d).max()
        fd_H = (batch.jacobian_matrix(Wp, Mp).T @ y - batch.jacobian_matrix(Wm, Mm).T @ y) / (2 * h)
        assert np.abs(fd_H - H @ d).max() <= 1e-6 * np.abs(H @ d).max()


@pytest.mark.parametrize("case", ["lv_case", "shear_case"])
def test_states_in_groups_give_the_matrices_of_one_group(case, request, monkeypatch):
    """One state per kernel call (groups of ``CHUNK_POINTS``) against all states in one call."""
    import cardiac_nlp.mechanics.state_batch as state_batch

    _, batch, W, M, _ = request.getfixturevalue(case)
    lam = np.random.default_rng(4).standard_normal((batch.K, batch.n_free))
    Lam = batch.multipliers(lam, np.ones(batch.n_functionals))
    monkeypatch.setattr(state_batch, "CHUNK_POINTS", 10 ** 9)
    batch._cache_key = None
    assert len(batch._state_groups()) == 1
    J1, H1 = batch.jacobian(W, M), batch.hessian(W, M, Lam)
    monkeypatch.setattr(state_batch, "CHUNK_POINTS", 1)
    batch._cache_key = None
    assert len(batch._state_groups()) == batch.K
    J2, H2 = batch.jacobian(W, M), batch.hessian(W, M, Lam)
    assert J2.size == J1.size and H2.size == H1.size and batch.functional_jacobian(W, M).size
    assert np.abs(J2 - J1).max() <= 1e-14 * np.abs(J1).max()
    assert np.abs(H2 - H1).max() <= 1e-14 * np.abs(H1).max()


def test_functionals_are_the_consistent_reactions(shear_case):
    sm, batch, W, M, e = shear_case
    pb = batch.problem
    t = batch.functional_values(W, M)
    for k in range(2):
        assert t[k] == pytest.approx(e @ pb.residual(W[k], _state_inputs(batch, k, M), full=True), rel=1e-12)


@pytest.mark.parametrize("law,active", [("ho", False), ("ho-ti", True)])
def test_lagrangian_kernel_is_the_derivative_of_the_tangent_and_field_kernels(law, active):
    model = ConstitutiveModel(get_law(law), isochoric=True, active_strain=active)
    k = kernels_for(model)
    rng = np.random.default_rng(0)
    n = 6
    F = np.eye(3) + 0.2 * rng.standard_normal((n, 3, 3))
    p = rng.standard_normal(n)
    Q = np.linalg.qr(rng.standard_normal((n, 3, 3)))[0]
    fib = Q.reshape(n, 9)
    m = 1 + rng.random((n, k.n_fields))
    if active:
        m[:, -1] = 0.2
    G = rng.standard_normal((n, 3, 3))
    mu = rng.standard_normal(n)
    HFF, HFp, HFm, Hmm = k.lagrangian_hessian(F, p, fib, m, G, mu)

    def grad_F(F, p, m):  # d phi / dF = G : A + mu cof(F)
        _, _, cof, A = k.tangent(F, p, fib, m)
        return np.einsum("nij,nijkl->nkl", G, A) + mu[:, None, None] * cof

    def grad_m(F, p, m):
        return np.einsum("nij,nijk->nk", G, k.field_derivatives(F, p, fib, m))

    h = 1e-6
    for a in range(9):
        d = np.zeros((n, 3, 3))
        d.reshape(n, 9)[:, a] = h
        assert np.allclose((grad_F(F + d, p, m) - grad_F(F - d, p, m)) / (2 * h), HFF.reshape(n, 9, 3, 3)[:, a],
                           rtol=1e-6, atol=1e-6 * np.abs(HFF).max())
        assert np.allclose((grad_m(F + d, p, m) - grad_m(F - d, p, m)) / (2 * h), HFm.reshape(n, 9, -1)[:, a],
                           rtol=1e-6, atol=1e-6 * np.abs(HFm).max())
    hp = 1e-2  # dphi/dF is linear in p (A depends on p through p dcof/dF): no truncation error, less round-off
    assert np.allclose((grad_F(F, p + hp, m) - grad_F(F, p - hp, m)) / (2 * hp), HFp, rtol=1e-6,
                       atol=1e-6 * np.abs(HFp).max())
    for j in range(k.n_fields):
        d = np.zeros_like(m)
        d[:, j] = h
        assert np.allclose((grad_m(F, p, m + d) - grad_m(F, p, m - d)) / (2 * h), Hmm[:, j], rtol=1e-6,
                           atol=1e-6 * np.abs(Hmm).max())


def test_cavity_volume_hessian_matches_its_gradient(lv_case):
    problem, batch, W, _, volume = lv_case
    rng = np.random.default_rng(4)
    w = W[0] + 0.05 * rng.standard_normal(W.shape[1])
    Hb = volume.hessian_blocks(w)
    r = np.broadcast_to(volume.dofs[:, :, None], Hb.shape).ravel()
    c = np.broadcast_to(volume.dofs[:, None, :], Hb.shape).ravel()
    H = sp.csr_matrix((Hb.ravel(), (r, c)), shape=(W.shape[1],) * 2)
    d = rng.standard_normal(W.shape[1])
    h = 1e-5
    fd = (volume.gradient(w + h * d) - volume.gradient(w - h * d)) / (2 * h)
    assert np.abs(fd - H @ d).max() <= 1e-8 * np.abs(fd).max()


def test_bad_batch_inputs_are_reported(shear_case):
    sm, batch, _, _, e = shear_case
    pb = batch.problem
    with pytest.raises(InputError, match="unknown field"):
        StateBatch(pb, batch.inputs, {"gamma": 1})
    with pytest.raises(InputError, match="functional 0"):
        StateBatch(pb, batch.inputs, {"a": 1}, functionals=[(5, e)])
    with pytest.raises(InputError, match="at least one state"):
        StateBatch(pb, [], {"a": 1})
