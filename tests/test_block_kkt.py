"""The block-elimination KKT solver against dense linear algebra on small augmented systems.

The matrices have IPOPT's layout: variables first (each state's dofs, an output variable that only its
own equilibrium rows feed, the shared controls), then one constraint per state variable.  They are passed
as IPOPT passes them to MA27: 1-based triplets of the lower triangle, the Hessian block first, then a
second entry on every diagonal position (IPOPT's barrier and regularisation diagonal, here part of the
value), then the constraint rows.
"""
import numpy as np
import pytest
import scipy.sparse as sp

from cardiac_nlp.nlp.block_kkt import _OK, _SINGULAR, BlockEliminationKKT, _System


def _kkt(seed=0, states=3, dofs=7, controls=2, symmetric_core=True, delta_c=0.0, shared_pattern=False):
    """(dense augmented matrix, triplets irn, jcn (1-based, lower), values, n_variables, control indices);
    with ``shared_pattern`` every state's tangent and Hessian have the same sparsity (one mesh), other
    values."""
    rng = np.random.default_rng(seed)
    tangent_pattern = sp.random(dofs, dofs, density=0.4, random_state=seed).toarray() != 0
    hessian_pattern = sp.random(dofs + 1, dofs + 1, density=0.3, random_state=seed + 1).toarray() != 0
    size = dofs + 1  # dofs plus one output variable per state
    n_x = states * size + controls
    n_c = states * size
    n = n_x + n_c
    A = np.zeros((n, n))
    mask = np.zeros((n, n), bool)
    glob = np.arange(states * size, n_x)
    for k in range(states):
        v = np.arange(k * size, (k + 1) * size)
        c = n_x + np.arange(k * size, (k + 1) * size)
        # equilibrium rows: a sparse tangent K (symmetric or not) against the dofs, plus the controls
        K = sp.random(dofs, dofs, density=0.4, random_state=rng.integers(1 << 30)).toarray()
        if shared_pattern:
            K = tangent_pattern * rng.random((dofs, dofs))
        K = K + K.T  # the pattern of a tangent; its values symmetric for an energy, not for follower loads
        if not symmetric_core:
            K *= 1.0 + rng.random((dofs, dofs))
        K += np.diag(4.0 + rng.random(dofs))
        J = np.zeros((size, size))
        J[:dofs, :dofs] = K
        # output row: y - w . u = 0 (the output depends on the dofs, nothing depends on the output)
        J[dofs, :dofs] = rng.standard_normal(dofs)
        J[dofs, dofs] = -1.0
        Jm = rng.standard_normal((size, controls))
        Jm[dofs] = 0.0
        H = sp.random(size, size, density=0.3, random_state=rng.integers(1 << 30)).toarray()
        if shared_pattern:
            H = hessian_pattern * rng.random((size, size))
        H = H + H.T + np.diag(rng.random(size))
        Hm = rng.standard_normal((size, controls))
        for rows, cols, block in ((c, v, J), (c, glob, Jm), (v, v, H), (v, glob, Hm)):
            A[np.ix_(rows, cols)] = block
            A[np.ix_(cols, rows)] = block.T
            mask[np.ix_(rows, cols)] = mask[np.ix_(cols, rows)] = True
    D = rng.standard_normal((controls, controls))
    A[np.ix_(glob, glob)] = D @ D.T + 5.0 * np.eye(controls)
    mask[np.ix_(glob, glob)] = True
    A[n_x:, n_x:] = -delta_c * np.eye(n_c)
    return (A,) + _triplets(A, mask, n_x, rng) + (n_x, glob)


def _triplets(A, mask, n_x, rng):
    """IPOPT's MA27 triplets of A on ``mask``: (irn, jcn, values), the diagonal given twice."""
    n = A.shape[0]
    mask = mask.copy()
    mask |= np.eye(n, dtype=bool)
    mask &= (A != 0) | np.eye(n, dtype=bool)
    rows, cols = np.nonzero(np.tril(mask))
    values = A[rows, cols].copy()
    hessian = cols < n_x  # variable columns: the Hessian block and the constraint rows against variables
    hessian &= rows < n_x
    diag = np.arange(n)
    share = rng.random(n)  # the diagonal in two entries, as IPOPT's W and its barrier diagonal
    values[rows == cols] *= share[rows[rows == cols]]
    order = np.concatenate([np.flatnonzero(hessian), [len(rows) + i for i in range(n)], np.flatnonzero(~hessian)])
    rows = np.concatenate([rows, diag])[order]
    cols = np.concatenate([cols, diag])[order]
    values = np.concatenate([values, np.diag(A) * (1 - share)])[order]
    return (rows + 1).astype(np.int32), (cols + 1).astype(np.int32), values


def _kkt_with_copies(seed=0, states=4, dofs=9, controls=3):
    """The full-space shear layout: every state has its own copies m_k of the controls m (link rows m_k - m =
    0), its equilibrium rows depend on the dofs and the copies, its output row on the dofs, and no state
    variable meets m in the Hessian.  Returns what :func:`_kkt` does."""
    rng = np.random.default_rng(seed)
    size = dofs + 1 + controls  # dofs, output, copies
    n_x = states * size + controls
    n = n_x + states * size
    A = np.zeros((n, n))
    mask = np.zeros((n, n), bool)
    glob = np.arange(states * size, n_x)
    for k in range(states):
        v = np.arange(k * size, (k + 1) * size)
        c = n_x + v
        K = sp.random(dofs, dofs, density=0.4, random_state=rng.integers(1 << 30)).toarray()
        K = K + K.T + np.diag(4.0 + rng.random(dofs))
        J = np.zeros((size, size))
        J[:dofs, :dofs] = K
        J[:dofs, dofs + 1:] = rng.standard_normal((dofs, controls))  # the residual against the copies
        J[dofs, :dofs] = rng.standard_normal(dofs)
        J[dofs, dofs] = -1.0
        J[dofs + 1:, dofs + 1:] = np.eye(controls)  # links m_k - m
        Jm = np.zeros((size, controls))
        Jm[dofs + 1:] = -np.eye(controls)
        H = sp.random(size, size, density=0.3, random_state=rng.integers(1 << 30)).toarray()
        H[dofs] = H[:, dofs] = 0.0
        H = H + H.T + np.diag(rng.random(size))
        for rows, cols, block in ((c, v, J), (c, glob, Jm), (v, v, H)):
            A[np.ix_(rows, cols)] = block
            A[np.ix_(cols, rows)] = block.T
            mask[np.ix_(rows, cols)] = block != 0
            mask[np.ix_(cols, rows)] = (block != 0).T
    A[np.ix_(glob, glob)] = 3.0 * np.eye(controls)
    mask[np.ix_(glob, glob)] = np.eye(controls, dtype=bool)
    return (A,) + _triplets(A, mask, n_x, rng) + (n_x, glob)


def _system(A, irn, jcn, n_x, glob):
    owner = BlockEliminationKKT(n_x, A.shape[0] - n_x, glob)
    return owner, _System(owner, A.shape[0], irn, jcn)


@pytest.mark.parametrize("symmetric_core", [True, False])
def test_block_solve_and_inertia_match_dense_linear_algebra(symmetric_core):
    A, irn, jcn, a, n_x, glob = _kkt(symmetric_core=symmetric_core)
    owner, system = _system(A, irn, jcn, n_x, glob)
    assert system.mode == "blocks" and owner.counts["blocks"] == 3 and owner.counts["coupling"] == len(glob)
    assert all(len(b.J.rr) == 1 for b in system.blocks)  # the output row is split off the core
    values = a.copy()
    status, negative = system.factorize(values, irn, jcn)
    assert status == _OK and owner.counts["block_factorizations"] == 1
    assert negative == int((np.linalg.eigvalsh(A) < 0).sum())
    assert owner.counts["symmetric_cores"] == (3 if symmetric_core else 0)
    b = np.random.default_rng(1).standard_normal((A.shape[0], 3))
    x = system.solve(b, values)
    np.testing.assert_allclose(A @ x, b, atol=1e-10 * np.abs(b).max())
    np.testing.assert_allclose(x, np.linalg.solve(A, b), rtol=1e-8, atol=1e-10)


def test_controls_coupled_through_parameter_copies_keep_no_state_sized_coupling_solution():
    A, irn, jcn, a, n_x, glob = _kkt_with_copies()
    owner, system = _system(A, irn, jcn, n_x, glob)
    assert system.mode == "blocks" and owner.counts["blocks"] == 4
    values = a.copy()
    status, negative = system.factorize(values, irn, jcn)
    assert status == _OK and negative == int((np.linalg.eigvalsh(A) < 0).sum())
    for blk in system.blocks:  # the copies' links are rest rows: X z from the rest's Schur complement
        assert blk.X is None and blk.Y.shape == (len(blk.con_nodes), len(glob))
        assert len(blk.J.Wt.live) == 1  # J_CC^-T J_RC^T: only the output row meets the core
    b = np.random.default_rng(6).standard_normal((A.shape[0], 2))
    np.testing.assert_allclose(system.solve(b, values), np.linalg.solve(A, b), rtol=1e-8, atol=1e-10)


def test_entries_are_grouped_by_block_from_runs_or_by_sorting():
    from cardiac_nlp.nlp.block_kkt import _group_positions

    rng = np.random.default_rng(3)
    runs = np.repeat(np.array([2, 0, 1, 0, 2], np.int32), [4, 3, 5, 2, 1])  # few runs
    scattered = rng.integers(0, 3, 2000).astype(np.int32)  # more runs than the run path takes
    for code in (runs, scattered):
        groups = _group_positions(code, 4)
        assert len(groups) == 4
        for k, group in enumerate(groups):
            np.testing.assert_array_equal(group, np.flatnonzero(code == k))


@pytest.mark.parametrize("symmetric_core", [True, False])
def test_states_of_one_pattern_share_its_analysis_and_ordering(symmetric_core):
    A, irn, jcn, a, n_x, glob = _kkt(seed=11, states=4, shared_pattern=True, symmetric_core=symmetric_core)
    owner, system = _system(A, irn, jcn, n_x, glob)
    assert len({id(b.J.pattern) for b in system.blocks}) == 1
    # the states lie in the matrix alike: one copy of their relative positions and Hessian pattern
    assert len({id(b.J.core_a.offset) for b in system.blocks}) == 1
    assert len({int(b.J.core_a.starts[0]) for b in system.blocks}) == 4
    first = system.blocks[0]
    assert all(b.H_pos.offset is first.H_pos.offset and np.shares_memory(b.H.indices, first.H.indices)
               for b in system.blocks)
    values = a.copy()
    status, negative = system.factorize(values, irn, jcn)
    assert status == _OK and negative == int((np.linalg.eigvalsh(A) < 0).sum())
    # one PARDISO analysis for the pattern, a numeric factor slot per state
    pattern = system.blocks[0].J.pattern
    mtype = -2 if symmetric_core else 11
    assert list(pattern.handles) == [mtype] and pattern.handles[mtype][0].factors == 4
    assert sorted(b.J.solver.slot for b in system.blocks) == [1, 2, 3, 4]
    assert all(b.J.solver.handle is pattern.handles[mtype][0] for b in system.blocks)
    b = np.random.default_rng(3).standard_normal((A.shape[0], 2))
    np.testing.assert_allclose(system.solve(b, values), np.linalg.solve(A, b), rtol=1e-8, atol=1e-10)


def test_inertia_counts_an_indefinite_reduced_hessian():
    A, irn, jcn, a, n_x, glob = _kkt(seed=3)
    a = a.copy()
    for g in glob:  # a negative curvature in one control direction (on the first of its diagonal entries)
        a[np.flatnonzero((irn == g + 1) & (jcn == g + 1))[0]] -= 1e3
    A = A.copy()
    A[glob, glob] -= 1e3
    owner, system = _system(A, irn, jcn, n_x, glob)
    values = a.copy()
    status, negative = system.factorize(values, irn, jcn)
    assert status == _OK
    assert negative == int((np.linalg.eigvalsh(A) < 0).sum()) > A.shape[0] - n_x


def test_regularised_constraints_fall_back_to_the_whole_matrix():
    A, irn, jcn, a, n_x, glob = _kkt(seed=5, delta_c=1e-6)
    owner, system = _system(A, irn, jcn, n_x, glob)
    values = a.copy()
    status, negative = system.factorize(values, irn, jcn)
    assert status == _OK and owner.counts["general_factorizations"] == 1
    assert negative == int((np.linalg.eigvalsh(A) < 0).sum())
    b = np.random.default_rng(2).standard_normal((A.shape[0], 2))
    np.testing.assert_allclose(system.solve(b, values), np.linalg.solve(A, b), rtol=1e-6, atol=1e-8)


def test_singular_state_jacobian_is_reported_to_ipopt_as_singular():
    A, irn, jcn, a, n_x, glob = _kkt(seed=7)
    a = a.copy()
    # zero the first state's equilibrium row 0 against its dofs and controls: J_1 loses rank
    a[(jcn - 1 < 8) & (irn - 1 == n_x)] = 0.0
    owner, system = _system(A, irn, jcn, n_x, glob)
    status, _ = system.factorize(a.copy(), irn, jcn)
    assert status == _SINGULAR


def test_one_state_is_factorised_whole():
    A, irn, jcn, a, n_x, glob = _kkt(seed=9, states=1)
    owner, system = _system(A, irn, jcn, n_x, glob)
    assert system.mode == "general"
    values = a.copy()
    status, negative = system.factorize(values, irn, jcn)
    assert status == _OK and negative == int((np.linalg.eigvalsh(A) < 0).sum())
    b = np.random.default_rng(4).standard_normal(A.shape[0])
    np.testing.assert_allclose(system.solve(b[:, None], values)[:, 0], np.linalg.solve(A, b), rtol=1e-8, atol=1e-10)


def test_repeated_off_diagonal_entries_are_summed_by_the_whole_matrix():
    A, irn, jcn, a, n_x, glob = _kkt(seed=13)
    k = int(np.flatnonzero(irn > jcn)[0])  # an off-diagonal entry given twice, its value in two parts
    irn, jcn = np.append(irn, irn[k]).astype(np.int32), np.append(jcn, jcn[k]).astype(np.int32)
    a = np.append(a, 0.25 * a[k])
    a[k] *= 0.75
    owner, system = _system(A, irn, jcn, n_x, glob)
    assert system.mode == "general" and "repeated" in owner.counts["unstructured"]
    values = a.copy()
    status, negative = system.factorize(values, irn, jcn)
    assert status == _OK and negative == int((np.linalg.eigvalsh(A) < 0).sum())
    b = np.random.default_rng(4).standard_normal((A.shape[0], 2))
    np.testing.assert_allclose(system.solve(b, values), np.linalg.solve(A, b), rtol=1e-8, atol=1e-10)


def _ma27_call(lib, A, irn, jcn, a, rhs):
    """IPOPT's MA27 calls on the entry library: analysis, factorisation, one solve; (info of the
    factorisation, solution)."""
    import ctypes

    n, nz = A.shape[0], len(irn)
    i32 = lambda *shape: np.zeros(shape, np.int32)  # noqa: E731
    ptr = lambda arr: arr.ctypes.data_as(ctypes.c_void_p)  # noqa: E731
    icntl, cntl, info = i32(30), np.zeros(5), i32(20)
    ikeep, iw, iw1 = i32(3 * n), i32(8), i32(2 * n)
    nsteps, maxfrt, n_c, nz_c, la, liw = (np.array([v], np.int32) for v in (0, 0, n, nz, nz, 8))
    ops = np.zeros(1)
    lib.ma27id(ptr(icntl), ptr(cntl))
    lib.ma27ad(ptr(n_c), ptr(nz_c), ptr(irn), ptr(jcn), ptr(iw), ptr(liw), ptr(ikeep), ptr(iw1), ptr(nsteps),
               ptr(i32(1)), ptr(icntl), ptr(cntl), ptr(info), ptr(ops))
    assert info[0] == 0 and ikeep[0] > 0
    values = a.copy()
    lib.ma27bd(ptr(n_c), ptr(nz_c), ptr(irn), ptr(jcn), ptr(values), ptr(la), ptr(iw), ptr(liw), ptr(ikeep),
               ptr(nsteps), ptr(maxfrt), ptr(iw1), ptr(icntl), ptr(cntl), ptr(info))
    factorisation = info.copy()
    x = np.array(rhs, float)
    lib.ma27cd(ptr(n_c), ptr(values), ptr(la), ptr(iw), ptr(liw), ptr(np.zeros(1)), ptr(maxfrt), ptr(x),
               ptr(iw1), ptr(nsteps), ptr(icntl), ptr(info))
    return factorisation, x


def test_ma27_entry_points_reach_the_registered_solver_and_a_later_solve_reuses_its_analysis():
    import ctypes

    from cardiac_nlp.nlp.block_kkt import entry_library

    A, irn, jcn, a, n_x, glob = _kkt(seed=17)
    lib = ctypes.CDLL(str(entry_library()))
    owner = BlockEliminationKKT(n_x, A.shape[0] - n_x, glob)
    b = np.random.default_rng(5).standard_normal(A.shape[0])
    for solve in range(2):
        with owner.active():
            info, x = _ma27_call(lib, A, irn, jcn, a, b)
        assert info[0] == _OK and info[14] == int((np.linalg.eigvalsh(A) < 0).sum())
        np.testing.assert_allclose(x, np.linalg.solve(A, b), rtol=1e-8, atol=1e-10)
        assert owner.counts["reused_analyses"] == solve and owner.counts["block_factorizations"] == 1
    assert len(owner.systems) == 1  # kept for the next solve of the same structure
    A2, irn2, jcn2, a2, _, _ = _kkt(seed=19)  # same sizes, another pattern: a new analysis replaces the old
    with owner.active():
        info, x = _ma27_call(lib, A2, irn2, jcn2, a2, b)
    np.testing.assert_allclose(x, np.linalg.solve(A2, b), rtol=1e-8, atol=1e-10)
    assert owner.counts["reused_analyses"] == 0 and len(owner.systems) == 1
