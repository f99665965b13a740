"""IPOPT's KKT systems solved by eliminating every load state through its own constraint Jacobian.

A full-space fit couples K load states only through a few control variables m (the parameters): with the
states' variables v_k (dofs, outputs, parameter copies) and constraints c_k (equilibrium, output and linking
rows), the KKT matrix IPOPT factorises at every iteration is, after a permutation,

    [ B_1            C_1 ]        B_k = [ H_k   J_k^T ]      C_k = [ H_km ]
    [      ...       ... ]              [ J_k  -d_c I ]            [ J_km ]
    [           B_K  C_K ]
    [ C_1^T .. C_K^T  D  ]        D: the controls' Hessian rows (+ bound barrier and regularisation)

with J_k = dc_k/dv_k square (a state's equilibrium, output and linking rows against its own variables).
While IPOPT does not regularise the constraints (d_c = 0) and J_k is regular, B_k z = (f, g) is solved with
two substitutions of one factorisation of J_k -- J_k x = g, J_k^T y = f - H_k x (:class:`_JacobianFactor`:
an LDL^T or LU of the equilibrium core, the output and copy rows by a small Schur complement) -- and the controls by
the dense Schur complement S = D - sum_k C_k^T B_k^{-1} C_k.  By Haynsworth's inertia formula each B_k
has exactly |c_k| negative eigenvalues, so the inertia IPOPT checks is sum_k |c_k| + (negative
eigenvalues of S): S is the reduced Hessian, and its definiteness is what IPOPT's inertia correction needs.
The work per factorisation is K sparse factorisations of state size (what a reduced-space Newton step
factorises) instead of one factorisation of the whole indefinite system, whose fill couples each state's
two halves; memory is the K state-sized factors.  States with one Jacobian pattern share its analysis
(:class:`_JacobianPattern`: one PARDISO handle, a factor slot per state); states that lie in the matrix alike (one mode's shear levels) share their index
arrays, as positions relative to each state's first entry; a later solve of the same NLP reuses the whole
analysis.

The blocks are found from the matrix: removing the control rows and columns, the connected components of
the rest are the states.  Components that are not square (as many variables as constraints) join the
dense coupling block.  Whenever the structure does not allow the elimination -- a regularised constraint
block (d_c > 0, after IPOPT found the Jacobian singular), a single state (nothing to decouple), or a dense
block above :data:`MAX_COUPLING` --
the whole matrix is factorised by MKL PARDISO (symmetric indefinite, Bunch-Kaufman pivots, matching),
which reports the inertia itself.

IPOPT loads linear solvers with the pardiso-project interface from a shared library (``linear_solver =
pardiso``, ``pardisolib``).  :func:`entry_library` compiles a small C library with that interface whose
functions forward every call (analysis, factorisation, solve, release) to the Python
:class:`BlockEliminationKKT` registered for the running solve (:meth:`BlockEliminationKKT.active`).
"""
from __future__ import annotations

import ctypes
import hashlib
import logging
import threading
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import scipy.linalg
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components, maximum_bipartite_matching

from ..errors import SolverError
from ..mechanics.linear_solver import MKLPardiso, transpose_order, upper_triangle

log = logging.getLogger(__name__)

#: largest dense coupling block (controls plus non-square components) factorised by eigendecomposition
MAX_COUPLING = 2000

#: PARDISO error codes returned to IPOPT
_OK, _SINGULAR, _FAILED = 0, -4, -1

_ENTRY_SOURCE = r"""
/* The pardiso-project entry points IPOPT loads (pardisoinit, pardiso, pardiso_ipopt_newinterface), each
   call forwarded to one registered callback: (phase, n, a, ia, ja, nrhs, b, iparm, pt) -> error code. */
typedef int (*kkt_callback)(int, int, const double*, const int*, const int*, int, double*, int*, void**);
static kkt_callback callback = 0;

void kkt_set_callback(kkt_callback f) { callback = f; }

void pardiso_ipopt_newinterface(void) {}

void pardisoinit(void* pt, const int* mtype, const int* solver, int* iparm, double* dparm, int* error) {
  (void) pt; (void) mtype; (void) solver; (void) dparm;
  for (int i = 0; i < 64; ++i) iparm[i] = 0;
  *error = callback ? 0 : -10;
}

void pardiso(void** pt, const int* maxfct, const int* mnum, const int* mtype, const int* phase, const int* n,
             const double* a, const int* ia, const int* ja, const int* perm, const int* nrhs, int* iparm,
             const int* msglvl, double* b, double* x, int* error, double* dparm) {
  (void) maxfct; (void) mnum; (void) mtype; (void) perm; (void) msglvl; (void) x; (void) dparm;
  *error = callback ? callback(*phase, *n, a, ia, ja, *nrhs, b, iparm, pt) : -10;
}
"""

_CALLBACK = ctypes.CFUNCTYPE(ctypes.c_int, ctypes.c_int, ctypes.c_int, ctypes.POINTER(ctypes.c_double),
                             ctypes.POINTER(ctypes.c_int), ctypes.POINTER(ctypes.c_int), ctypes.c_int,
                             ctypes.POINTER(ctypes.c_double), ctypes.POINTER(ctypes.c_int),
                             ctypes.POINTER(ctypes.c_void_p))
_entry: tuple[Path, ctypes.CDLL] | None = None
_lock = threading.Lock()


def entry_library() -> Path:
    """The compiled pardiso-interface library (IPOPT's ``pardisolib``), built once into the kernel cache."""
    global _entry
    if _entry is None:
        from ..runtime.native_build import shared_library
        path = shared_library(_ENTRY_SOURCE, "ipopt_block_kkt", ["-O2"])
        lib = ctypes.CDLL(str(path))
        lib.kkt_set_callback.argtypes = [_CALLBACK]
        lib.kkt_set_callback.restype = None
        _entry = (path, lib)
    return _entry[0]


def block_kkt_available() -> bool:
    """Whether MKL PARDISO (pypardiso's MKL) and a C compiler for :func:`entry_library` are at hand."""
    try:
        MKLPardiso.library()
        entry_library()
    except Exception as exc:  # no MKL on this platform, or no compiler / writable cache
        log.warning("block-elimination KKT solver unavailable (%s); IPOPT factorises the whole matrix", exc)
        return False
    return True


class _Unstructured(Exception):
    """The matrix does not have the block structure the elimination needs."""


class _JacobianPattern:
    """The analysis of one sparsity pattern of a state's square constraint Jacobian J, shared by the states
    with that pattern (those of one shear mode share mesh and boundary conditions).

    The block-triangular structure of J (a perfect matching, then the strongly connected components of the
    matched graph) separates its largest irreducible block -- the equilibrium rows against the dofs -- from
    the few rows and columns of outputs and parameter copies, which J couples only one way.  Entries are
    numbered in J's CSR order: ``core_entries`` of the core's CSR (rows ``rc``, columns ``cc``), ``upper``
    and ``mirror`` of its upper triangle and transpose where its pattern is symmetric, ``dense`` of the rest
    (rows ``rr``, columns ``cr``).  ``handles`` holds one MKL PARDISO handle per matrix type, whose symbolic
    analysis (METIS ordering, supernodes) serves every state of the pattern, with one numeric factor slot
    per state (PARDISO's ``maxfct``): one analysis instead of one per state, and the analysis's 1.1 MB of
    permanent memory once instead of per state (shear cube N = 3: 60 states of six patterns, 85 MB less at
    the peak).
    """

    MAX_REST = 64

    def __init__(self, indptr, indices, size):
        pattern = sp.csr_matrix((np.ones(len(indices)), indices, indptr), shape=(size, size))
        match = maximum_bipartite_matching(pattern, perm_type="column")
        core_rows = np.arange(size)
        if np.all(match >= 0):
            _, comp = connected_components(pattern[:, match], directed=True, connection="strong")
            biggest = np.bincount(comp).argmax()
            if size - np.count_nonzero(comp == biggest) <= self.MAX_REST:
                core_rows = np.flatnonzero(comp == biggest)
        self.rc = core_rows
        self.cc = np.sort(match[core_rows]) if len(core_rows) < size else core_rows
        self.rr = np.setdiff1d(np.arange(size), self.rc)
        self.cr = np.setdiff1d(np.arange(size), self.cc)
        where = sp.csr_matrix((np.arange(1, len(indices) + 1, dtype=np.float64), indices, indptr),
                              shape=(size, size))
        core = where[self.rc][:, self.cc].tocsr()
        core.sort_indices()
        self.core_indptr, self.core_indices = core.indptr.astype(np.int32), core.indices.astype(np.int32)
        self.core_entries = (core.data - 1.0).astype(np.int32)
        self.symmetric = self._symmetric_pattern(core)
        self.dense = {name: self._dense_entries(where, r, c) for name, (r, c) in
                      {"CR": (self.rc, self.cr), "RC": (self.rr, self.cc), "RR": (self.rr, self.cr)}.items()}
        self.users = 0  # the states of this pattern: factor slots of one PARDISO handle per matrix type
        self.handles: dict[int, list] = {}  # mtype -> [handle, slots handed out]

    def _symmetric_pattern(self, core) -> bool:
        mirror = transpose_order(core.indptr, core.indices)
        if mirror is None:
            return False
        self.mirror = mirror.astype(np.int32)
        upper, self.upper_indptr = upper_triangle(core.indptr, core.indices)
        self.upper = upper.astype(np.int32)
        self.upper_indices = self.core_indices[self.upper]
        return True

    @staticmethod
    def _dense_entries(where, r, c):
        sub = where[r][:, c].tocoo()
        return sub.row * len(c) + sub.col, (sub.data - 1.0).astype(np.int32), (len(r), len(c))

    def solver(self, mtype: int, values: np.ndarray) -> "_FactorSlot":
        """A factor slot of the MKL PARDISO handle on the cores of this pattern (``mtype`` -2: their upper
        triangle, 11: all of it): one symbolic analysis for the pattern's states, one numeric factor each."""
        entry = self.handles.get(mtype)
        if entry is None:
            indptr, indices = ((self.upper_indptr, self.upper_indices) if mtype == -2
                               else (self.core_indptr, self.core_indices))
            settings = {20: 1} if mtype == -2 else {}  # Bunch-Kaufman: a shared analysis is not redone
            handle = MKLPardiso(indptr, indices, mtype, values, settings=settings, factors=max(self.users, 1))
            entry = self.handles[mtype] = [handle, 0]
        entry[1] += 1
        if entry[1] > entry[0].factors:
            raise SolverError("more factors than states of the pattern")
        return _FactorSlot(entry[0], entry[1])

    @staticmethod
    def shared(indptr, indices, size, patterns: dict) -> "_JacobianPattern":
        """The analysis of this pattern from ``patterns`` (pattern digest -> analysis), made if missing."""
        key = (size, _digest(indptr, indices))
        if key not in patterns:
            patterns[key] = _JacobianPattern(indptr, indices, size)
        return patterns[key]


class _FactorSlot:
    """One numeric factor of a shared PARDISO handle (``MKLPardiso(factors=...)``)."""

    def __init__(self, handle: MKLPardiso, slot: int):
        self.handle, self.slot = handle, slot
        self.iparm = handle.iparm

    def factorize(self, values):
        return self.handle.factorize(values, self.slot)

    def solve(self, b, transpose=False):
        return self.handle.solve(b, transpose=transpose, slot=self.slot)


class _JacobianFactor:
    """A factorisation of one state's square constraint Jacobian J with the analysis of its pattern
    (:class:`_JacobianPattern`) and the positions of its entries in IPOPT's values.

    The core J_CC is factorised sparse: LDL^T (1x1 pivots) where it is symmetric in the order of its rows
    and columns, as the tangent of a hyperelastic energy is, LU otherwise; the rest enters through the small
    dense Schur complement Z = J_RR - J_RC J_CC^{-1} J_CR.
    """

    def __init__(self, indptr, indices, pos, size, patterns: dict, shared: dict):
        pattern = self.pattern = _JacobianPattern.shared(indptr, indices, size, patterns)
        pattern.users += 1
        self.rc, self.cc, self.rr, self.cr = pattern.rc, pattern.cc, pattern.rr, pattern.cr
        # positions in IPOPT's values of the core, and of its mirror entries where its pattern is symmetric
        # (relative to ``base``: shared by the states of one layout); of the dense parts
        self.base, self.core_a = _relative(pos[pattern.core_entries], shared)
        self.symmetric = pattern.symmetric
        if self.symmetric:
            self.mirror_a = _shared(self.core_a[pattern.mirror], shared)
        self.dense = {name: (flat, pos[entries], shape) for name, (flat, entries, shape) in pattern.dense.items()}
        self.solver: MKLPardiso | None = None

    def _dense(self, a, name) -> np.ndarray:
        return _scatter_dense(a, *self.dense[name])

    def factorize(self, a: np.ndarray, g: np.ndarray) -> np.ndarray | None:
        """Factorise J at IPOPT's values ``a`` and return J^{-1} g (None if J is numerically singular).

        The core solve for the Schur complement Z of the rest shares one call with ``g``; its transposed
        counterpart shares the first :meth:`solve_transpose` call.
        """
        at = a[self.base:]
        core = at[self.core_a]
        if self.symmetric and np.any(np.abs(core - at[self.mirror_a]) > 1e-12 * np.abs(core).max()):
            self.symmetric, self.solver = False, None  # not a symmetric core after all: LU from here on
        values = core[self.pattern.upper] if self.symmetric else core
        if self.solver is None:
            self.solver = self.pattern.solver(-2 if self.symmetric else 11, values)
        self.solver.factorize(values)
        if self.solver.iparm[13] > 0:
            return None
        self.Wt = None
        if not len(self.rr):
            return self.solve(g)
        self.JCR, self.JRC = self._dense(a, "CR"), self._dense(a, "RC")
        nr = len(self.rr)
        both = self._core(np.hstack([self.JCR, g[self.rc].reshape(len(self.rc), -1)]))
        self.W = both[:, :nr]
        Z = self._dense(a, "RR") - self.JRC @ self.W
        self.Z = scipy.linalg.lu_factor(Z, check_finite=False)
        d = np.abs(np.diag(self.Z[0]))
        if d.min() <= 1e-14 * max(d.max(), 1e-300):
            return None
        return self._combine(g, both[:, nr:].reshape(g[self.rc].shape))

    def _core(self, b, transpose=False):
        """J_CC^{-1} b (or J_CC^{-T} b), solving for the nonzero columns of b only: the parameter copies'
        coupling columns are zero on the equilibrium rows, and only the force output's rest row depends on
        the dofs."""
        transpose = transpose and not self.symmetric
        if b.ndim == 1:
            return self.solver.solve(b, transpose=transpose) if b.any() else np.zeros_like(b)
        live = np.flatnonzero(b.any(axis=0))
        if len(live) == b.shape[1]:
            return self.solver.solve(b, transpose=transpose)
        out = np.zeros_like(b)
        if len(live):
            out[:, live] = self.solver.solve(b[:, live], transpose=transpose).reshape(len(b), len(live))
        return out

    def _combine(self, g, u):
        """x from u = J_CC^{-1} g_C (the rest by the Schur complement)."""
        x = np.empty_like(g)
        if len(self.rr):
            xr = scipy.linalg.lu_solve(self.Z, g[self.rr] - self.JRC @ u, check_finite=False)
            u = u - self.W @ xr
            x[self.cr] = xr
        x[self.cc] = u
        return x

    def solve(self, g: np.ndarray) -> np.ndarray:
        """x with J x = g (g by constraint, x by variable; vectors or columns)."""
        return self._combine(g, self._core(g[self.rc]))

    def solve_transpose(self, f: np.ndarray) -> np.ndarray:
        """y with J^T y = f (f by variable, y by constraint)."""
        y = np.empty_like(f)
        if not len(self.rr):
            y[self.rc] = self._core(f[self.cc], transpose=True)
            return y
        fc = f[self.cc]
        if self.Wt is None:
            nr = len(self.rr)
            both = self._core(np.hstack([self.JRC.T, fc.reshape(len(self.cc), -1)]), transpose=True)
            self.Wt, v = both[:, :nr], both[:, nr:].reshape(fc.shape)
        else:
            v = self._core(fc, transpose=True)
        yr = scipy.linalg.lu_solve(self.Z, f[self.cr] - self.JCR.T @ v, trans=1, check_finite=False)
        y[self.rr] = yr
        y[self.rc] = v - self.Wt @ yr
        return y


class _StateBlock:
    """One state's rows of the KKT matrix: J_k (:class:`_JacobianFactor`), H_k, H_km, J_km."""

    def __init__(self, var_nodes, con_nodes, J, H, Hm, Jm, n_global, patterns, shared):
        self.var_nodes, self.con_nodes = var_nodes, con_nodes
        nv = len(var_nodes)
        self.J = _JacobianFactor(*J, nv, patterns, shared)
        # H_k by its upper triangle (IPOPT's), pattern arrays shared by the states of one layout
        indptr, indices = _shared(H[0], shared), _shared(H[1], shared)
        self.H = sp.csr_matrix((np.zeros(len(H[2])), indices, indptr), shape=(nv, nv))
        rows = np.repeat(np.arange(nv), np.diff(indptr))
        self.H_diagonal = _shared(np.flatnonzero(rows == indices), shared)  # data positions of the diagonal
        self.H_diagonal_rows = _shared(indices[self.H_diagonal], shared)
        del rows
        self.H_base, self.H_pos = _relative(H[2], shared)
        self.Hm_flat, self.Hm_pos = Hm  # flat index into (nv, n_global), position in a
        self.Jm_flat, self.Jm_pos = Jm
        self.n_global = n_global
        self.X = self.Y = None  # B_k^{-1} C_k, variable and constraint halves

    def factorize(self, a: np.ndarray) -> bool:
        nv, nc = len(self.var_nodes), len(self.con_nodes)
        self.Hm = _scatter_dense(a, self.Hm_flat, self.Hm_pos, (nv, self.n_global))
        self.Jm = _scatter_dense(a, self.Jm_flat, self.Jm_pos, (nc, self.n_global))
        X = self.J.factorize(a, self.Jm)
        if X is None:
            return False
        self.H.data[:] = a[self.H_base:][self.H_pos]
        self.H_diagonal_values = np.zeros(len(self.var_nodes))
        self.H_diagonal_values[self.H_diagonal_rows] = self.H.data[self.H_diagonal]
        if self.n_global:
            self.X, self.Y = X, self.J.solve_transpose(self.Hm - self._hessian_times(X))
        return True

    def _hessian_times(self, x: np.ndarray) -> np.ndarray:
        """H_k x from the upper triangle U: U x + U^T x - diag(U) x."""
        H, d = self.H, self.H_diagonal_values
        out = H @ x + H.T @ x
        out -= d[:, None] * x if x.ndim == 2 else d * x
        return out

    def substitute(self, f: np.ndarray, g: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """B_k^{-1} (f, g) with d_c = 0: J x = g, J^T y = f - H x."""
        x = self.J.solve(g)
        y = self.J.solve_transpose(f - self._hessian_times(x))
        return x, y

    def schur_part(self) -> np.ndarray:
        return self.Hm.T @ self.X + self.Jm.T @ self.Y


class _System:
    """One sparsity pattern of IPOPT's augmented system (one IPOPT linear-solver instance)."""

    def __init__(self, owner: "BlockEliminationKKT", n: int, ia: np.ndarray, ja: np.ndarray):
        self.n = n
        self.nnz = len(ja)
        self.signature = self.signature_of(n, ia, ja)
        self._csr(ia, ja)
        self.general: MKLPardiso | None = None
        self.mode = "blocks"
        self.counts = owner.counts
        try:
            self._analyse(owner)
            self.indptr = self.indices = None  # the blocks hold what they need; the general handle copies again
        except _Unstructured as why:
            self.mode = "general"
            self.why = str(why)
        owner.counts.update(self.structure)

    def _csr(self, ia: np.ndarray, ja: np.ndarray) -> None:
        """0-based int32 copies of IPOPT's CSR arrays (the upper triangle, 1-based)."""
        self.indptr = (ia - 1).astype(np.int32)
        self.indices = (ja - 1).astype(np.int32)

    @staticmethod
    def signature_of(n: int, ia: np.ndarray, ja: np.ndarray) -> tuple:
        """The sparsity pattern's identity (size, entries and a digest of IPOPT's CSR arrays)."""
        return n, len(ja), _digest(ia, ja)

    @property
    def structure(self) -> dict:
        """The counts that describe the analysis (blocks and coupling rows, or why the whole matrix)."""
        if self.mode == "blocks":
            return {"blocks": len(self.blocks), "coupling": len(self.global_nodes)}
        return {"unstructured": self.why}

    # ------------------------------------------------------------------------------------------ analysis
    def _analyse(self, owner: "BlockEliminationKKT") -> None:
        # int32 positions and few full-length temporaries: the matrix has millions of entries
        n, n_x = self.n, owner.n_variables
        if n != n_x + owner.n_constraints:
            raise _Unstructured(f"augmented system of size {n}, expected {n_x} + {owner.n_constraints}")
        rows = np.repeat(np.arange(n, dtype=np.int32), np.diff(self.indptr))
        cols = self.indices
        is_var = np.arange(n) < n_x
        is_global = np.zeros(n, bool)
        is_global[owner.global_variables] = True
        keep = ~(is_global[rows] | is_global[cols]) & (rows != cols)
        graph = sp.csr_matrix((np.ones(int(keep.sum()), bool), (rows[keep], cols[keep])), shape=(n, n))
        del keep
        n_comp, label = connected_components(graph, directed=False)
        del graph
        local = ~is_global
        nv = np.bincount(label[local & is_var], minlength=n_comp)
        nc = np.bincount(label[local & ~is_var], minlength=n_comp)
        square = (nv == nc) & (nv > 0)
        is_global |= ~square[label]
        if is_global.sum() > MAX_COUPLING:
            raise _Unstructured(f"{int(is_global.sum())} coupling rows (more than {MAX_COUPLING})")
        self.global_nodes = np.flatnonzero(is_global)
        g = len(self.global_nodes)
        gidx = np.full(n, -1, np.int32)
        gidx[self.global_nodes] = np.arange(g)
        used, block_of = np.unique(label[~is_global], return_inverse=True)
        n_blocks = len(used)
        if n_blocks < 2:
            raise _Unstructured(f"{n_blocks} state block: nothing to decouple")
        block = np.full(n, -1, np.int32)
        block[~is_global] = block_of
        # local position of each node among its block's variables (or constraints), in node order
        key = np.where(is_global, -1, 2 * block.astype(np.int64) + (~is_var))
        order = np.argsort(key, kind="stable")
        order = order[key[order] >= 0]
        starts = np.searchsorted(key[order], np.arange(2 * n_blocks))
        loc = np.full(n, -1, np.int32)
        loc[order] = np.arange(len(order)) - starts[key[order]]
        groups = np.split(order, starts[1:])
        var_nodes, con_nodes = groups[0::2], groups[1::2]

        kind = is_global[rows].astype(np.int8) * 2 + is_global[cols]  # 0: in a block, 1/2: one end global, 3: D
        del rows

        def entries(mask):
            pos = np.flatnonzero(mask).astype(np.int32)
            return pos, np.repeat(np.arange(n, dtype=np.int32), np.diff(self.indptr))[pos], cols[pos]

        def by_block(b_of, *arrays):
            srt = np.argsort(b_of, kind="stable")
            cuts = np.searchsorted(b_of[srt], np.arange(1, n_blocks))
            return [np.split(arr[srt], cuts) for arr in arrays]

        inner = kind == 0
        pos, r, c = entries(inner & ~is_var[cols])  # upper triangle: a constraint column, variable or constraint row
        cc = ~is_var[r]
        if np.any(r[cc] != c[cc]):
            raise _Unstructured("off-diagonal entries between constraints")
        self.cc_pos = pos[cc]
        pos, r, c = pos[~cc], r[~cc], c[~cc]  # J entries: row c (constraint), column r (variable)
        Jr, Jc, Jp = by_block(block[c], loc[c], loc[r], pos)
        pos, r, c = entries(inner & is_var[cols])  # H entries (both variables): the upper triangle
        del inner
        Hr, Hc, Hp = by_block(block[r], loc[r], loc[c], pos)
        pos, r, c = entries((kind == 1) | (kind == 2))
        other = np.where(is_global[r], c, r)
        gnode = np.where(is_global[r], r, c)
        to_var = is_var[other]
        ov, oc = other[to_var], other[~to_var]
        Mvr, Mvg, Mvp = by_block(block[ov], loc[ov], gidx[gnode[to_var]], pos[to_var])
        Mcr, Mcg, Mcp = by_block(block[oc], loc[oc], gidx[gnode[~to_var]], pos[~to_var])
        pos, r, c = entries(kind == 3)  # both global: the dense block D
        self.D_rows, self.D_cols, self.D_pos = gidx[r], gidx[c], pos
        del kind
        self.blocks = []
        patterns: dict = {}  # Jacobian pattern -> its analysis, shared by the blocks
        shared: dict = {}  # index arrays shared by the blocks of one layout
        for b in range(n_blocks):
            size = len(var_nodes[b])
            J = _csr_positions(Jr[b], Jc[b], Jp[b], size)
            H = _csr_positions(Hr[b], Hc[b], Hp[b], size)
            if np.any(H[1] < np.repeat(np.arange(size), np.diff(H[0]))):
                raise _Unstructured("a state's Hessian entries are not in the upper triangle")
            self.blocks.append(_StateBlock(var_nodes[b], con_nodes[b], J, H, (Mvr[b] * g + Mvg[b], Mvp[b]),
                                           (Mcr[b] * g + Mcg[b], Mcp[b]), g, patterns, shared))
            Jr[b] = Jc[b] = Jp[b] = Hr[b] = Hc[b] = Hp[b] = None
        self.n_negative_blocks = int(sum(len(c) for c in con_nodes))

    # ------------------------------------------------------------------------------------- factorisation
    def factorize(self, a: np.ndarray, ia: np.ndarray, ja: np.ndarray) -> tuple[int, int]:
        """(error code, negative eigenvalues) of the matrix with values ``a`` (IPOPT's CSR ``ia``, ``ja``)."""
        if self.mode == "blocks" and not np.any(a[self.cc_pos]):
            self.counts["block_factorizations"] += 1
            g = len(self.global_nodes)
            S = np.zeros((g, g))
            S[self.D_rows, self.D_cols] = a[self.D_pos]
            S[self.D_cols, self.D_rows] = a[self.D_pos]
            for blk in self.blocks:
                if not blk.factorize(a):
                    return _SINGULAR, 0
                if g:
                    S -= blk.schur_part()
            S = 0.5 * (S + S.T)
            w, V = np.linalg.eigh(S) if g else (np.zeros(0), np.zeros((0, 0)))
            scale = max(1.0, float(np.abs(w).max())) if g else 1.0
            if np.any(np.abs(w) <= 1e-14 * scale):
                return _SINGULAR, 0
            self.schur = (w, V)
            self.use_general = False
            self.counts["symmetric_cores"] = sum(blk.J.symmetric for blk in self.blocks)
            return _OK, self.n_negative_blocks + int((w < 0).sum())
        self.counts["general_factorizations"] += 1
        if self.general is None:
            if self.indices is None:
                self._csr(ia, ja)
            # symmetric indefinite: Bunch-Kaufman pivots with scaling and weighted matching (saddle points)
            self.general = MKLPardiso(self.indptr, self.indices, -2, a, settings={10: 1, 12: 1, 20: 1})
        self.general.factorize(a)
        self.use_general = True
        if self.general.iparm[13] > 0:
            return _SINGULAR, 0
        return _OK, int(self.general.iparm[22])

    def solve(self, b: np.ndarray) -> np.ndarray:
        """Solutions for the right-hand sides in the columns of ``b`` (n, nrhs)."""
        if self.use_general:
            return self.general.solve(b)
        g = len(self.global_nodes)
        out = np.empty_like(b)
        rhs_g = b[self.global_nodes].copy()
        parts = []
        for blk in self.blocks:
            x, y = blk.substitute(b[blk.var_nodes], b[blk.con_nodes])
            parts.append((x, y))
            if g:
                rhs_g -= blk.Hm.T @ x + blk.Jm.T @ y
        w, V = self.schur
        z = V @ ((V.T @ rhs_g) / w[:, None]) if g else rhs_g
        out[self.global_nodes] = z
        for blk, (x, y) in zip(self.blocks, parts):
            if g:
                x -= blk.X @ z
                y -= blk.Y @ z
            out[blk.var_nodes] = x
            out[blk.con_nodes] = y
        return out


def _release_free_memory() -> None:
    """Return the analysis's freed temporaries to the system (glibc keeps them in its heap otherwise)."""
    try:
        ctypes.CDLL(None).malloc_trim(0)
    except (OSError, AttributeError):  # not glibc
        pass


def _digest(*arrays: np.ndarray) -> str:
    """A digest of the arrays' bytes: the identity of a sparsity pattern."""
    digest = hashlib.sha1()
    for arr in arrays:
        digest.update(arr.tobytes())
    return digest.hexdigest()


def _shared(arr: np.ndarray, shared: dict) -> np.ndarray:
    """``arr`` (int32), or the equal array already in ``shared`` (digest -> array): the blocks of one layout
    hold one copy of their index arrays."""
    arr = np.ascontiguousarray(arr, dtype=np.int32)
    return shared.setdefault((arr.size, _digest(arr)), arr)


def _relative(pos: np.ndarray, shared: dict) -> tuple[int, np.ndarray]:
    """(base, positions - base) of a block's positions in IPOPT's values, the relative part shared by blocks
    with the same layout (the states of one pattern lie in the matrix alike, shifted)."""
    base = int(pos.min()) if len(pos) else 0
    return base, _shared(pos - base, shared)


def _scatter_dense(a: np.ndarray, flat: np.ndarray, pos: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """The dense matrix of ``shape`` with a[pos] at the row-major flat indices ``flat``, zeros elsewhere."""
    out = np.zeros(shape[0] * shape[1])
    out[flat] = a[pos]
    return out.reshape(shape)


def _csr_positions(r, c, pos, size) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(indptr, indices, positions in a) of the CSR matrix with entries a[pos] at (r, c)."""
    A = sp.csr_matrix((pos.astype(np.float64) + 1.0, (r, c)), shape=(size, size))
    A.sum_duplicates()
    return A.indptr.astype(np.int32), A.indices.astype(np.int32), (A.data - 1.0).astype(np.int32)


class BlockEliminationKKT:
    """The KKT solver of one IPOPT solve (module docstring).

    ``n_variables``/``n_constraints``: the NLP's sizes (all constraints equalities, no fixed variables);
    ``global_variables``: the indices of the coupling variables (the controls) among the NLP's variables.
    ``counts`` tallies blocks, factorisations of each kind and seconds.
    """

    def __init__(self, n_variables: int, n_constraints: int, global_variables):
        self.n_variables = int(n_variables)
        self.n_constraints = int(n_constraints)
        self.global_variables = np.asarray(global_variables, dtype=np.int64)
        self.systems: dict[int, _System] = {}
        self.released: _System | None = None  # the analysis of the last solve, for the next one
        self.counts: dict = {}
        self._reset_counts()
        self.error: BaseException | None = None
        self._callback = _CALLBACK(self._dispatch)

    def ipopt_options(self) -> dict[str, str | int]:
        """IPOPT's options for this solver: the library, and no forced iterative-refinement solve (the block
        solves are direct; IPOPT still refines when a residual asks for it)."""
        return {"linear_solver": "pardiso", "pardisolib": str(entry_library()), "min_refinement_steps": 0}

    def _reset_counts(self) -> None:
        self.counts.clear()  # in place: the systems hold this dictionary
        self.counts.update(block_factorizations=0, general_factorizations=0, solves=0, reused_analyses=0)

    @contextmanager
    def active(self):
        """Route the pardiso-interface calls to this solver while IPOPT runs (one solve at a time; the counts
        are this solve's).  A later solve of the same NLP reuses the analysis and the factor handles."""
        entry_library()
        self._reset_counts()
        with _lock:
            _entry[1].kkt_set_callback(self._callback)
            try:
                yield self
            finally:
                _entry[1].kkt_set_callback(_CALLBACK())
        if self.error is not None:
            error, self.error = self.error, None
            raise SolverError(f"block-elimination KKT solver failed: {error}") from error

    def _dispatch(self, phase, n, a, ia, ja, nrhs, b, iparm, pt) -> int:
        started = time.perf_counter()
        try:
            return self._phase(phase, n, a, ia, ja, nrhs, b, iparm, pt)
        except Exception as exc:  # reported after IPOPT returns; IPOPT sees a failed linear solve
            self.error = exc
            return _FAILED
        finally:
            kind = {11: "analysis_s", 33: "solve_s"}.get(phase, "factorization_s")
            self.counts[kind] = self.counts.get(kind, 0.0) + time.perf_counter() - started

    def _phase(self, phase, n, a, ia, ja, nrhs, b, iparm, pt) -> int:
        key = pt[0] or 0
        if phase == -1 or phase == 0:
            released = self.systems.pop(key, None)
            if released is not None:
                self.released = released
            return _OK
        iav = np.ctypeslib.as_array(ia, shape=(n + 1,))
        jav = np.ctypeslib.as_array(ja, shape=(int(iav[-1]) - 1,))
        if phase in (11, 12, 13):
            if key == 0:
                key = len(self.systems) + 1
                while key in self.systems:
                    key += 1
                pt[0] = key
            released, self.released = self.released, None
            if released is not None and released.signature == _System.signature_of(n, iav, jav):
                self.systems[key] = released
                self.counts["reused_analyses"] += 1
                self.counts.update(released.structure)
            else:
                del released  # its factors go before the new analysis allocates
                self.systems[key] = _System(self, n, iav, jav)
                _release_free_memory()
        system = self.systems[key]
        if phase in (11, 12, 13, 22, 23):
            if phase == 11:
                return _OK
            values = np.ctypeslib.as_array(a, shape=(system.nnz,))
            status, negative = system.factorize(values, iav, jav)
            iparm[13] = 0  # no perturbed pivots
            iparm[6] = 0
            if status != _OK:
                return status
            iparm[22] = negative
            iparm[21] = n - negative
            if phase in (13, 23):
                return self._phase(33, n, a, ia, ja, nrhs, b, iparm, pt)
            return _OK
        if phase == 33:
            self.counts["solves"] += 1
            rhs = np.ctypeslib.as_array(b, shape=(nrhs, n))
            rhs[:] = system.solve(rhs.T.copy()).T
            return _OK
        raise SolverError(f"unsupported pardiso phase {phase}")


__all__ = ["BlockEliminationKKT", "block_kkt_available", "entry_library", "MAX_COUPLING"]
