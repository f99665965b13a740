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
(:class:`_JacobianPattern`: one PARDISO handle, a numeric factor slot per state); states that lie in the
matrix alike (one mode's shear levels) share their index arrays, their positions in IPOPT's values as
offsets in the runs of consecutive positions the state's entries lie in (:class:`_Positions`); a later solve
of the same NLP reuses the whole analysis.  Nothing of the matrix is copied: the blocks read IPOPT's values
array, which holds the system from its factorisation to its last solve, where they use them.

The blocks are found from the matrix: removing the control rows and columns, the connected components of
the rest are the states.  Components that are not square (as many variables as constraints) join the
dense coupling block.  Whenever the structure does not allow the elimination -- a regularised constraint
block (d_c > 0, after IPOPT found the Jacobian singular), a single state (nothing to decouple), or a dense
block above :data:`MAX_COUPLING` --
the whole matrix is factorised by MKL PARDISO (symmetric indefinite, Bunch-Kaufman pivots, matching),
which reports the inertia itself.

IPOPT loads the HSL MA27 interface from a shared library (``linear_solver = ma27``, ``hsllib``), and that
interface takes the KKT matrix as IPOPT assembles it: triplets of the lower triangle, duplicates included
(the Hessian's diagonal and the barrier diagonal are separate entries), which this solver sums itself.  The
CSR interfaces (pardiso) make IPOPT convert every matrix first: a CSR copy of the values and of the
structure, a triplet-to-CSR map, and a triplet copy of the values at every fill (shear cube N = 3, 5.6 M
entries: about 90 MB of the peak).  :func:`entry_library` compiles a small C library with MA27's entry
points (``ma27id``, ``ma27ad``, ``ma27bd``, ``ma27cd``), which forward the analysis, factorisation and solve to
the Python :class:`BlockEliminationKKT` registered for the running solve (:meth:`BlockEliminationKKT.active`).
MA27 has no release call: a system lives until the end of the solve that analysed it, and the next solve
of the same NLP takes it over when its structure is the same.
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

#: factorisation status returned to IPOPT's MA27 interface (MA27's IFLAG): success, singular, failure
_OK, _SINGULAR, _FAILED = 0, -5, -1

_ENTRY_SOURCE = r"""
/* The HSL MA27 entry points IPOPT loads from hsllib, each call forwarded to one registered callback:
   (phase, n, nz, irn, icn, a, rhs, key, negative) -> status.  The system's key lives in IKEEP(1) from the
   analysis and in IW(1) from the factorisation: arrays IPOPT keeps per linear-solver instance. */
typedef int (*kkt_callback)(int, int, int, const int*, const int*, double*, double*, int*, int*);
static kkt_callback callback = 0;

void kkt_set_callback(kkt_callback f) { callback = f; }

void ma27id(int* icntl, double* cntl) {
  for (int i = 0; i < 30; ++i) icntl[i] = 0;
  for (int i = 0; i < 5; ++i) cntl[i] = 0.0;
}

void ma27ad(int* n, int* nz, const int* irn, const int* icn, int* iw, int* liw, int* ikeep, int* iw1,
            int* nsteps, int* iflag, int* icntl, double* cntl, int* info, double* ops) {
  (void) iw; (void) liw; (void) iw1; (void) iflag; (void) icntl; (void) cntl;
  int key = 0;
  for (int i = 0; i < 20; ++i) info[i] = 0;
  info[0] = callback ? callback(11, *n, *nz, irn, icn, 0, 0, &key, 0) : -1;
  ikeep[0] = key;
  info[4] = 1;  /* workspace MA27 would need: none, the values array is all IPOPT keeps */
  info[5] = 1;
  *nsteps = 1;
  *ops = 0.0;
}

void ma27bd(int* n, int* nz, const int* irn, const int* icn, double* a, int* la, int* iw, int* liw,
            int* ikeep, int* nsteps, int* maxfrt, int* iw1, int* icntl, double* cntl, int* info) {
  (void) la; (void) liw; (void) nsteps; (void) iw1; (void) icntl; (void) cntl;
  int key = ikeep[0], negative = 0;
  for (int i = 0; i < 20; ++i) info[i] = 0;
  info[0] = callback ? callback(22, *n, *nz, irn, icn, a, 0, &key, &negative) : -1;
  info[14] = negative;
  iw[0] = key;
  *maxfrt = 1;
}

void ma27cd(int* n, double* a, int* la, int* iw, int* liw, double* w, int* maxfrt, double* rhs, int* iw1,
            int* nsteps, int* icntl, int* info) {
  (void) la; (void) liw; (void) w; (void) maxfrt; (void) iw1; (void) nsteps; (void) icntl;
  int key = iw[0];
  info[0] = callback ? callback(33, *n, 0, 0, 0, a, rhs, &key, 0) : -1;
}
"""

_P = ctypes.POINTER
_CALLBACK = ctypes.CFUNCTYPE(ctypes.c_int, ctypes.c_int, ctypes.c_int, ctypes.c_int, _P(ctypes.c_int),
                             _P(ctypes.c_int), _P(ctypes.c_double), _P(ctypes.c_double), _P(ctypes.c_int),
                             _P(ctypes.c_int))
_entry: tuple[Path, ctypes.CDLL] | None = None
_lock = threading.Lock()


def entry_library() -> Path:
    """The compiled MA27-interface library (IPOPT's ``hsllib``), built once into the kernel cache."""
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
    permanent memory once instead of per state (shear cube N = 3: 60 states of three patterns, 85 MB less at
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
            # minimum-degree ordering: on the shear cube's states (800 dofs) 16 % less fill than METIS and 12 %
            # faster factorisations; Bunch-Kaufman pivots (symmetric): a shared analysis is not redone
            settings = {1: 0, 20: 1} if mtype == -2 else {1: 0}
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
    """One numeric factor of a shared PARDISO handle (``MKLPardiso(factors=...)``).  The matrix is not
    copied: PARDISO gets it again at every solve (``values``, gathered from IPOPT's array, which holds the
    system from its factorisation to its last solve)."""

    def __init__(self, handle: MKLPardiso, slot: int):
        self.handle, self.slot = handle, slot
        self.iparm = handle.iparm

    def factorize(self, values):
        return self.handle.factorize(values, self.slot, keep=False)

    def solve(self, b, values, transpose=False):
        return self.handle.solve(b, transpose=transpose, slot=self.slot, data=values)


class _JacobianFactor:
    """A factorisation of one state's square constraint Jacobian J with the analysis of its pattern
    (:class:`_JacobianPattern`) and the positions of its entries in IPOPT's values ``a``, which every
    method takes: the values are read where IPOPT keeps them, not copied.

    The core J_CC is factorised sparse: LDL^T (1x1 pivots) where it is symmetric in the order of its rows
    and columns, as the tangent of a hyperelastic energy is, LU otherwise; the rest enters through the small
    dense Schur complement Z = J_RR - J_RC J_CC^{-1} J_CR.
    """

    def __init__(self, indptr, indices, pos, size, patterns: dict, shared: dict):
        pattern = self.pattern = _JacobianPattern.shared(indptr, indices, size, patterns)
        pattern.users += 1
        self.rc, self.cc, self.rr, self.cr = pattern.rc, pattern.cc, pattern.rr, pattern.cr
        # positions in IPOPT's values of the core, of its mirror entries and upper triangle where its pattern is
        # symmetric, and of the dense parts (offsets shared by the states of one layout)
        self.core_a = _Positions(pos[pattern.core_entries], shared)
        self.symmetric = pattern.symmetric
        if self.symmetric:
            self.mirror_a = self.core_a.subset(pattern.mirror, shared)
            self.upper_a = self.core_a.subset(pattern.upper, shared)
        self.dense = {name: (flat, _Positions(pos[entries], shared), shape)
                      for name, (flat, entries, shape) in pattern.dense.items()}
        self.solver: _FactorSlot | None = None

    def _dense(self, a, name) -> np.ndarray:
        return _scatter_dense(a, *self.dense[name])

    def values(self, a: np.ndarray) -> np.ndarray:
        """The values PARDISO factorises, from IPOPT's ``a``: the core's upper triangle (symmetric) or the
        whole core (the ``v`` that :meth:`solve` and :meth:`solve_transpose` take)."""
        return (self.upper_a if self.symmetric else self.core_a).take(a)

    def factorize(self, a: np.ndarray, g: np.ndarray) -> np.ndarray | None:
        """Factorise J at IPOPT's values ``a`` and return J^{-1} g (None if J is numerically singular).

        The core solve for the Schur complement Z of the rest shares one call with ``g``; its transposed
        counterpart shares the first :meth:`solve_transpose` call.
        """
        if self.symmetric:
            core = self.core_a.take(a)
            if np.any(np.abs(core - self.mirror_a.take(a)) > 1e-12 * np.abs(core).max()):
                self.symmetric, self.solver = False, None  # not a symmetric core after all: LU from here on
            del core
        values = self.values(a)
        if self.solver is None:
            self.solver = self.pattern.solver(-2 if self.symmetric else 11, values)
        self.solver.factorize(values)
        if self.solver.iparm[13] > 0:
            return None
        self.Wt = None
        if not len(self.rr):
            return self.solve(g, values)
        JCR = self._dense(a, "CR")  # rebuilt from ``a`` where a solve needs it (not kept)
        self.JRC = _LiveRows(self._dense(a, "RC"))  # the force output's row: the rest are copy rows
        nr = len(self.rr)
        both = self._core(np.hstack([JCR, g[self.rc].reshape(len(self.rc), -1)]), values)
        del JCR
        self.W = _LiveColumns(both[:, :nr])
        Z = self._dense(a, "RR") - self.JRC @ both[:, :nr]
        self.Z = scipy.linalg.lu_factor(Z, check_finite=False)
        d = np.abs(np.diag(self.Z[0]))
        if d.min() <= 1e-14 * max(d.max(), 1e-300):
            return None
        return self._combine(g, both[:, nr:].reshape(g[self.rc].shape))

    def _core(self, b, v, transpose=False):
        """J_CC^{-1} b (or J_CC^{-T} b), solving for the nonzero columns of b only: the parameter copies'
        coupling columns are zero on the equilibrium rows, and only the force output's rest row depends on
        the dofs."""
        transpose = transpose and not self.symmetric
        if b.ndim == 1:
            return self.solver.solve(b, v, transpose=transpose) if b.any() else np.zeros_like(b)
        live = np.flatnonzero(b.any(axis=0))
        if len(live) == b.shape[1]:
            return self.solver.solve(b, v, transpose=transpose)
        out = np.zeros_like(b)
        if len(live):
            out[:, live] = self.solver.solve(b[:, live], v, transpose=transpose).reshape(len(b), len(live))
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

    def solve(self, g: np.ndarray, v: np.ndarray) -> np.ndarray:
        """x with J x = g (g by constraint, x by variable; vectors or columns); ``v``: :meth:`values`."""
        return self._combine(g, self._core(g[self.rc], v))

    def on_rest_rows(self, g: np.ndarray) -> bool:
        """Whether ``g`` is zero on the core's rows (the parameter copies' link rows against the controls):
        J^{-1} g is then :meth:`solve_rest`, without a core solve."""
        return bool(len(self.rr)) and not np.any(g[self.rc])

    def solve_rest(self, g: np.ndarray) -> np.ndarray:
        """x with J x = g for ``g`` zero on the core's rows, from the rest's Schur complement alone."""
        return self._combine(g, np.zeros((len(self.rc),) + g.shape[1:]))

    def solve_transpose(self, f: np.ndarray, v: np.ndarray, a: np.ndarray) -> np.ndarray:
        """y with J^T y = f (f by variable, y by constraint); ``v``: :meth:`values` of IPOPT's ``a``."""
        y = np.empty_like(f)
        if not len(self.rr):
            y[self.rc] = self._core(f[self.cc], v, transpose=True)
            return y
        fc = f[self.cc]
        if self.Wt is None:
            nr = len(self.rr)
            both = self._core(np.hstack([self.JRC.dense().T, fc.reshape(len(self.cc), -1)]), v, transpose=True)
            self.Wt, u = _LiveColumns(both[:, :nr]), both[:, nr:].reshape(fc.shape)
        else:
            u = self._core(fc, v, transpose=True)
        yr = scipy.linalg.lu_solve(self.Z, f[self.cr] - self._dense(a, "CR").T @ u, trans=1, check_finite=False)
        y[self.rr] = yr
        y[self.rc] = u - self.Wt @ yr
        return y


class _LiveColumns:
    """A dense matrix kept by its nonzero columns (``M @ x``): J_CC^{-1} J_CR and J_CC^{-T} J_RC^T, whose
    columns of rest entries not coupled to the core -- the copies' link rows, the output's own column -- are
    zero."""

    __slots__ = ("shape", "live", "columns")

    def __init__(self, M: np.ndarray):
        self.shape = M.shape
        self.live = np.flatnonzero(np.any(M != 0.0, axis=0))
        self.columns = np.ascontiguousarray(M[:, self.live])

    def __matmul__(self, x: np.ndarray) -> np.ndarray:
        return self.columns @ x[self.live]


class _StateBlock:
    """One state's rows of the KKT matrix: J_k (:class:`_JacobianFactor`), H_k, H_km, J_km.  H_k is read
    from IPOPT's values ``a`` where it is used; H_km and J_km (with parameter copies: none, and the copy
    rows' -1) are kept sparse."""

    def __init__(self, var_nodes, con_nodes, J, H, Hm, Jm, n_global, patterns, shared):
        self.var_nodes, self.con_nodes = var_nodes, con_nodes
        nv = len(var_nodes)
        self.J = _JacobianFactor(*J, nv, patterns, shared)
        # H_k whole (both triangles) from IPOPT's upper triangle: pattern arrays and the positions of every
        # entry shared by the states of one layout; its values are put in only for a product (_hessian_times)
        indptr, indices, full_entry = _whole_symmetric_pattern(H[0], H[1], nv, shared)
        self.H = sp.csr_matrix((np.zeros(len(indices)), indices, indptr), shape=(nv, nv))
        self.H.data = _NO_VALUES
        self.H_pos = _Positions(H[2], shared).subset(full_entry, shared)
        self.Hm, self.Jm = _Coupling(*Hm, (nv, n_global)), _Coupling(*Jm, (len(con_nodes), n_global))
        self.n_global = n_global
        # B_k^{-1} C_k, variable and constraint halves; X is not kept when J_km lies on the rest rows (with
        # parameter copies: their links), as X z = J^{-1} (J_km z) then costs no core solve
        self.X = self.Y = None
        self.schur = None  # C_k^T B_k^{-1} C_k

    def factorize(self, a: np.ndarray) -> bool:
        self.Hm.read(a)
        self.Jm.read(a)
        Jm = self.Jm.dense()
        X = self.J.factorize(a, Jm)
        if X is None:
            return False
        if self.n_global:
            self.Y = self.J.solve_transpose(self.Hm.dense() - self._hessian_times(X, a), self.J.values(a), a)
            self.schur = self.Hm.rmatmul(X) + self.Jm.rmatmul(self.Y)
            self.X = None if self.J.on_rest_rows(Jm) else X
        return True

    def coupling_solution(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(X z, Y z): B_k^{-1} C_k z."""
        x = self.X @ z if self.X is not None else self.J.solve_rest(self.Jm.matmul(z))
        return x, self.Y @ z

    def _hessian_times(self, x: np.ndarray, a: np.ndarray) -> np.ndarray:
        """H_k x."""
        H = self.H
        H.data = self.H_pos.take(a)
        try:
            return H @ x
        finally:
            H.data = _NO_VALUES

    def substitute(self, f: np.ndarray, g: np.ndarray, a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """B_k^{-1} (f, g) with d_c = 0: J x = g, J^T y = f - H x."""
        v = self.J.values(a)
        x = self.J.solve(g, v)
        y = self.J.solve_transpose(f - self._hessian_times(x, a), v, a)
        return x, y

    def schur_part(self) -> np.ndarray:
        return self.schur


class _System:
    """One sparsity pattern of IPOPT's augmented system (one IPOPT linear-solver instance), given as IPOPT's
    triplets: ``irn``, ``jcn`` (1-based, lower triangle, duplicates allowed)."""

    def __init__(self, owner: "BlockEliminationKKT", n: int, irn: np.ndarray, jcn: np.ndarray):
        self.n = n
        self.nnz = len(irn)
        self.signature = self.signature_of(n, irn, jcn)
        self.general: MKLPardiso | None = None
        self.mode = "blocks"
        self.counts = owner.counts
        try:
            self._analyse(owner, irn, jcn)
        except _Unstructured as why:
            self.mode = "general"
            self.why = str(why)
            self._general_pattern(*self._entries(irn, jcn))
        owner.counts.update(self.structure)

    def _entries(self, irn: np.ndarray, jcn: np.ndarray):
        """(rows, columns, positions) of the upper triangle's distinct entries, by position, for the
        whole-matrix path: every repeated place (IPOPT repeats the diagonal: the Hessian's entry, then the
        barrier and regularisation terms) is summed into its first entry before every factorisation
        (``fold``)."""
        rows = (jcn - 1).astype(np.int32)  # the transposed lower triangle: row <= column
        cols = (irn - 1).astype(np.int32)
        self.fold, extra = _repeated_places(np.arange(len(rows)), rows.astype(np.int64) * self.n + cols)
        keep = np.ones(len(rows), bool)
        keep[extra] = False
        pos = np.flatnonzero(keep).astype(np.int32)
        return rows[pos], cols[pos], pos

    @staticmethod
    def signature_of(n: int, irn: np.ndarray, jcn: np.ndarray) -> tuple:
        """The sparsity pattern's identity (size, entries and a digest of IPOPT's triplets)."""
        return n, len(irn), _digest(irn, jcn)

    def _general_pattern(self, rows, cols, pos) -> None:
        """The upper CSR pattern of the whole matrix and the triplet position of each entry (whole-matrix
        factorisation)."""
        order = np.lexsort((cols, rows))
        self.general_pos = pos[order]
        self.indptr = np.concatenate([[0], np.cumsum(np.bincount(rows, minlength=self.n))]).astype(np.int32)
        self.indices = cols[order]

    @property
    def structure(self) -> dict:
        """The counts that describe the analysis (blocks and coupling rows, or why the whole matrix)."""
        if self.mode == "blocks":
            return {"blocks": len(self.blocks), "coupling": len(self.global_nodes)}
        return {"unstructured": self.why}

    # ------------------------------------------------------------------------------------------ analysis
    def _analyse(self, owner: "BlockEliminationKKT", irn: np.ndarray, jcn: np.ndarray) -> None:
        """The state blocks and the coupling block from IPOPT's triplets.

        The matrix has millions of entries: nothing of its length is kept but one block code (int32) per
        entry and the entries' positions grouped by block, and the connected components are found over
        chunks of it (:data:`_CHUNK` entries at a time)."""
        n, n_x = self.n, owner.n_variables
        if n != n_x + owner.n_constraints:
            raise _Unstructured(f"augmented system of size {n}, expected {n_x} + {owner.n_constraints}")
        nnz = len(irn)
        self.fold, dropped = _diagonal_duplicates(irn, jcn)
        is_var = np.arange(n) < n_x
        is_global = np.zeros(n, bool)
        is_global[owner.global_variables] = True
        label = np.arange(n, dtype=np.int32)  # connected components of the entries between local nodes
        for start in range(0, nnz, _CHUNK):
            r, c = jcn[start:start + _CHUNK] - 1, irn[start:start + _CHUNK] - 1
            keep = (r != c) & ~is_global[r] & ~is_global[c]
            graph = sp.csr_matrix((np.ones(int(keep.sum()), np.int8), (label[r[keep]], label[c[keep]])), shape=(n, n))
            del r, c, keep
            label = connected_components(graph, directed=False)[1].astype(np.int32)[label]
            del graph
        n_comp = int(label.max()) + 1 if n else 0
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
        del label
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
        groups = np.split(order.astype(np.int32), starts[1:])
        var_nodes, con_nodes = groups[0::2], groups[1::2]
        del key, order, starts, groups

        # every entry's block (n_blocks: one end global, n_blocks + 1: both, n_blocks + 2: a folded duplicate)
        code = np.empty(nnz, np.int32)
        for start in range(0, nnz, _CHUNK):
            r, c = jcn[start:start + _CHUNK] - 1, irn[start:start + _CHUNK] - 1
            gr, gc = is_global[r], is_global[c]
            code[start:start + len(r)] = np.where(gr | gc, n_blocks + (gr & gc), block[np.minimum(r, c)])
            del r, c, gr, gc
        code[dropped] = n_blocks + 2
        positions = _group_positions(code, n_blocks + 3)
        del code

        def ends(at):  # (row, column) of the upper triangle, 0-based
            return jcn[at] - 1, irn[at] - 1

        r, c = ends(positions[n_blocks])  # one end global: H_km (a variable) or J_km (a constraint) entries
        other, gnode = np.where(is_global[r], c, r), np.where(is_global[r], r, c)
        to_var = is_var[other]
        coupling = {}
        for name, sel in (("H", to_var), ("J", ~to_var)):
            o, at = other[sel], positions[n_blocks][sel]
            flat = loc[o].astype(np.int64) * g + gidx[gnode[sel]]
            coupling[name] = _split_by(block[o], n_blocks, flat, at)
        del r, c, other, gnode, to_var
        r, c = ends(positions[n_blocks + 1])  # both global: the dense block D
        self.D_rows, self.D_cols, self.D_pos = gidx[r], gidx[c], positions[n_blocks + 1]
        _check_distinct(self.D_rows.astype(np.int64) * g + self.D_cols)
        self.blocks = []
        cc_pos = []
        patterns: dict = {}  # Jacobian pattern -> its analysis, shared by the blocks
        shared: dict = {}  # index arrays shared by the blocks of one layout
        for b in range(n_blocks):
            at = positions[b]
            positions[b] = None
            r, c = ends(at)
            con_col = ~is_var[c]  # upper triangle: a constraint column, variable or constraint row
            both_con = con_col & ~is_var[r]
            if np.any(r[both_con] != c[both_con]):
                raise _Unstructured("off-diagonal entries between constraints")
            cc_pos.append(at[both_con])
            jac = con_col & ~both_con  # J entries: row c (constraint), column r (variable)
            size = len(var_nodes[b])
            J = _csr_positions(loc[c[jac]], loc[r[jac]], at[jac], size)
            hes = ~con_col  # H entries (both variables): the upper triangle
            H = _csr_positions(loc[r[hes]], loc[c[hes]], at[hes], size)
            del r, c, con_col, both_con, jac, hes, at
            if np.any(H[1] < np.repeat(np.arange(size), np.diff(H[0]))):
                raise _Unstructured("a state's Hessian entries are not in the upper triangle")
            Hm, Jm = coupling["H"][b], coupling["J"][b]
            _check_distinct(Hm[0])
            _check_distinct(Jm[0])
            self.blocks.append(_StateBlock(var_nodes[b], con_nodes[b], J, H, Hm, Jm, g, patterns, shared))
        self.cc_pos = np.concatenate(cc_pos).astype(np.int32)
        self.n_negative_blocks = int(sum(len(c) for c in con_nodes))

    # ------------------------------------------------------------------------------------- factorisation
    def factorize(self, a: np.ndarray, irn: np.ndarray, jcn: np.ndarray) -> tuple[int, int]:
        """(status, negative eigenvalues) of the matrix with IPOPT's triplet values ``a`` (structure ``irn``,
        ``jcn``), whose duplicate entries are summed into the first of their place here (the array is the
        linear solver's own)."""
        if self.fold is not None:
            primary, extra = self.fold
            np.add.at(a, primary, a[extra])
            a[extra] = 0.0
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
        if self.general is None and self.mode == "blocks":  # a regularised constraint block: whole from here on
            self._general_pattern(*self._entries(irn, jcn))
        values = a[self.general_pos]
        if self.general is None:
            # symmetric indefinite: Bunch-Kaufman pivots with scaling and weighted matching (saddle points)
            self.general = MKLPardiso(self.indptr, self.indices, -2, values, settings={10: 1, 12: 1, 20: 1})
        self.general.factorize(values)
        self.use_general = True
        if self.general.iparm[13] > 0:
            return _SINGULAR, 0
        return _OK, int(self.general.iparm[22])

    def solve(self, b: np.ndarray, a: np.ndarray) -> np.ndarray:
        """Solutions for the right-hand sides in the columns of ``b`` (n, nrhs), with IPOPT's values ``a``
        of the last factorisation."""
        if self.use_general:
            return self.general.solve(b)
        g = len(self.global_nodes)
        out = np.empty_like(b)
        rhs_g = b[self.global_nodes].copy()
        parts = []
        for blk in self.blocks:
            x, y = blk.substitute(b[blk.var_nodes], b[blk.con_nodes], a)
            parts.append((x, y))
            if g:
                rhs_g -= blk.Hm.rmatmul(x) + blk.Jm.rmatmul(y)
        w, V = self.schur
        z = V @ ((V.T @ rhs_g) / w[:, None]) if g else rhs_g
        out[self.global_nodes] = z
        for blk, (x, y) in zip(self.blocks, parts):
            if g:
                dx, dy = blk.coupling_solution(z)
                x -= dx
                y -= dy
            out[blk.var_nodes] = x
            out[blk.con_nodes] = y
        return out


#: entries of IPOPT's matrix handled at a time by the analysis's full-length passes
_CHUNK = 1 << 20


def _repeated_places(candidates: np.ndarray, key: np.ndarray):
    """(fold, extra) of the entries ``candidates`` whose places ``key`` repeat: (first entry of the place,
    further entry) int32 pairs, None if no place repeats; and the further entries' positions."""
    by_key = np.argsort(key, kind="stable")
    order, key = candidates[by_key], key[by_key]
    del by_key
    first = np.empty(len(order), bool)
    first[:1] = True
    np.not_equal(key[1:], key[:-1], out=first[1:])
    del key
    group = np.cumsum(first) - 1
    primary, extra = order[first], order[~first]
    if not len(extra):
        return None, extra
    return (primary[group[~first]].astype(np.int32), extra.astype(np.int32)), extra


def _diagonal_duplicates(irn: np.ndarray, jcn: np.ndarray):
    """:func:`_repeated_places` of the diagonal, which IPOPT gives more than once (the Hessian's entry, then
    the barrier and regularisation terms)."""
    diagonal = np.flatnonzero(irn == jcn)
    return _repeated_places(diagonal, irn[diagonal])


def _group_positions(code: np.ndarray, n_codes: int) -> list[np.ndarray]:
    """The positions (int32) of each code's entries, in order.  IPOPT's matrix lists a state's entries in a
    few runs (its Hessian entries, its Jacobian entries): the groups are built from the runs of equal codes
    when there are few, else by one stable sort."""
    change = np.flatnonzero(code[1:] != code[:-1]) + 1
    if len(change) > 64 * n_codes:
        return [group for (group,) in _split_by(code, n_codes, np.arange(len(code), dtype=np.int32))]
    run_starts = np.concatenate([[0], change])
    run_ends = np.concatenate([change, [len(code)]])
    run_code = code[run_starts] if len(code) else np.zeros(0, np.int32)
    groups: list[list[np.ndarray]] = [[] for _ in range(n_codes)]
    for k, a, b in zip(run_code.tolist(), run_starts.tolist(), run_ends.tolist()):
        groups[k].append(np.arange(a, b, dtype=np.int32))
    return [np.concatenate(p) if p else np.zeros(0, np.int32) for p in groups]


def _split_by(key: np.ndarray, n: int, *arrays: np.ndarray) -> list[tuple[np.ndarray, ...]]:
    """``arrays`` split by ``key`` (0 .. n-1), stable: one tuple of parts per key."""
    srt = np.argsort(key, kind="stable")
    cuts = np.searchsorted(key[srt], np.arange(1, n))
    parts = [np.split(arr[srt], cuts) for arr in arrays]
    return list(zip(*parts))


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


class _Positions:
    """The positions in IPOPT's values of one block's entries, as runs: ``starts`` of the runs of consecutive
    positions the block's entries lie in (its own), and each entry's ``run`` and ``offset`` in it, which are
    shared (:func:`_shared`) by the blocks of one layout -- the states of one pattern lie in the matrix alike
    (their Hessian entries, their objective entry, their Jacobian entries), shifted."""

    __slots__ = ("starts", "run", "offset")

    #: more runs than this: one run from the first position (nothing shared when the layouts differ)
    MAX_RUNS = 64

    def __init__(self, pos: np.ndarray, shared: dict):
        ordered = np.sort(pos)
        ordered = ordered[np.diff(ordered, prepend=-1) != 0]  # one position may serve several entries (H_k's
        # two triangles); a sort, not np.unique, whose hashing is 20x slower on these arrays
        starts = ordered[np.concatenate([[0], np.flatnonzero(np.diff(ordered) != 1) + 1])] if len(pos) else \
            np.zeros(1, np.int64)
        if len(starts) > self.MAX_RUNS:
            starts = starts[:1]
        self.starts = np.asarray(starts, np.int64)
        run = np.searchsorted(self.starts, pos, side="right") - 1  # every position is at or after starts[0]
        self.run = _shared(run, shared) if len(self.starts) > 1 else None
        self.offset = _shared(pos - self.starts[run], shared)

    def subset(self, index: np.ndarray, shared: dict) -> "_Positions":
        """The positions of the entries ``index`` of these."""
        out = _Positions.__new__(_Positions)
        out.starts = self.starts
        out.run = None if self.run is None else _shared(self.run[index], shared)
        out.offset = _shared(self.offset[index], shared)
        return out

    def take(self, a: np.ndarray) -> np.ndarray:
        """The values at these positions."""
        if self.run is None:
            return a[self.starts[0]:][self.offset]
        return a[self.starts[self.run] + self.offset]


def _scatter_dense(a: np.ndarray, flat: np.ndarray, pos: "_Positions", shape: tuple[int, int]) -> np.ndarray:
    """The dense matrix of ``shape`` with the values at ``pos`` at the row-major flat indices ``flat``, zeros
    elsewhere."""
    out = np.zeros(shape[0] * shape[1])
    out[flat] = pos.take(a)
    return out.reshape(shape)


#: the data of a state's Hessian CSR between products (its values are IPOPT's, see _StateBlock)
_NO_VALUES = np.zeros(0)


def _whole_symmetric_pattern(indptr: np.ndarray, indices: np.ndarray, n: int, shared: dict):
    """(indptr, indices, entry) of the CSR pattern of the symmetric matrix whose upper triangle has the CSR
    pattern (indptr, indices), ``entry`` the upper-triangle entry that holds each entry's value; computed once
    per pattern (``shared``)."""
    key = ("symmetric", n, _digest(indptr, indices))
    if key not in shared:
        rows = np.repeat(np.arange(n, dtype=np.int32), np.diff(indptr))
        entry = np.arange(len(indices), dtype=np.int32)
        lower = rows != indices
        full = sp.csr_matrix((np.concatenate([entry, entry[lower]]).astype(np.float64) + 1.0,
                              (np.concatenate([rows, indices[lower]]), np.concatenate([indices, rows[lower]]))),
                             shape=(n, n))
        full.sort_indices()
        shared[key] = (full.indptr.astype(np.int32), full.indices.astype(np.int32),
                       (full.data - 1.0).astype(np.int32))
    return shared[key]


class _Coupling:
    """A state's coupling block (H_km or J_km: its variables or constraints against the controls) by its
    entries: rows, columns and positions in IPOPT's values, the values of the last factorisation (with
    parameter copies: no entry in H_km, J_km the copies' -1)."""

    __slots__ = ("rows", "cols", "pos", "shape", "values")

    def __init__(self, flat: np.ndarray, pos: np.ndarray, shape: tuple[int, int]):
        self.rows, self.cols = (flat // shape[1]).astype(np.int32), (flat % shape[1]).astype(np.int32)
        self.pos, self.shape = pos, shape
        self.values = np.zeros(0)

    def read(self, a: np.ndarray) -> None:
        self.values = a[self.pos]

    def dense(self) -> np.ndarray:
        out = np.zeros(self.shape)
        out[self.rows, self.cols] = self.values
        return out

    def matmul(self, z: np.ndarray) -> np.ndarray:
        """M z for z by control (a vector or columns)."""
        out = np.zeros((self.shape[0],) + z.shape[1:])
        if len(self.rows):
            np.add.at(out, self.rows, self.values.reshape((-1,) + (1,) * (z.ndim - 1)) * z[self.cols])
        return out

    def rmatmul(self, x: np.ndarray) -> np.ndarray:
        """M^T x for x by row (a vector or columns)."""
        out = np.zeros((self.shape[1],) + x.shape[1:])
        if len(self.rows):
            np.add.at(out, self.cols, self.values.reshape((-1,) + (1,) * (x.ndim - 1)) * x[self.rows])
        return out


class _LiveRows:
    """A dense matrix kept by its nonzero rows: J_RC, of which only the force output's row meets the core."""

    __slots__ = ("shape", "live", "rows")

    def __init__(self, M: np.ndarray):
        self.shape = M.shape
        self.live = np.flatnonzero(np.any(M != 0.0, axis=1))
        self.rows = np.ascontiguousarray(M[self.live])

    def __matmul__(self, x: np.ndarray) -> np.ndarray:
        out = np.zeros((self.shape[0],) + x.shape[1:])
        out[self.live] = self.rows @ x
        return out

    def dense(self) -> np.ndarray:
        out = np.zeros(self.shape)
        out[self.live] = self.rows
        return out


def _check_distinct(flat: np.ndarray) -> None:
    """:class:`_Unstructured` if a dense block's entries repeat a place (their values would be summed)."""
    if len(np.unique(flat)) != len(flat):
        raise _Unstructured("repeated off-diagonal entries")


def _csr_positions(r, c, pos, size) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(indptr, indices, positions in a) of the CSR matrix with entries a[pos] at (r, c)."""
    A = sp.csr_matrix((pos.astype(np.float64) + 1.0, (r, c)), shape=(size, size))
    A.sum_duplicates()
    if A.nnz != len(pos):
        raise _Unstructured("repeated off-diagonal entries")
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
        self.systems: dict[int, _System] = {}  # key (IKEEP(1)) -> system; those of the last solve kept
        self._claimed: set[int] = set()  # the systems the running solve analysed or took over
        self._next_key = 1
        self.counts: dict = {}
        self._reset_counts()
        self.error: BaseException | None = None
        self._callback = _CALLBACK(self._dispatch)

    def ipopt_options(self) -> dict[str, str | int]:
        """IPOPT's options for this solver: the library as IPOPT's MA27, no scaling of the linear system (the
        default would load MC19 from the same library), no forced iterative-refinement solve (the block
        solves are direct; IPOPT still refines when a residual asks for it), and no gradient-based scaling
        of the NLP: it scales the constraint rows whose gradient exceeds 100 but not the columns, so a state's
        symmetric tangent reaches the solver non-symmetric and takes an LU instead of an LDL^T (shear cube
        N = 3: 6 of 60 states, 11 MB more at the peak; the same iterates otherwise)."""
        return {"linear_solver": "ma27", "hsllib": str(entry_library()), "linear_system_scaling": "none",
                "min_refinement_steps": 0, "nlp_scaling_method": "none"}

    def _reset_counts(self) -> None:
        self.counts.clear()  # in place: the systems hold this dictionary
        self.counts.update(block_factorizations=0, general_factorizations=0, solves=0, reused_analyses=0)

    @contextmanager
    def active(self):
        """Route the MA27-interface calls to this solver while IPOPT runs (one solve at a time; the counts
        are this solve's).  A later solve of the same NLP reuses the analysis and the factor handles."""
        entry_library()
        self._reset_counts()
        self._claimed = set()
        with _lock:
            _entry[1].kkt_set_callback(self._callback)
            try:
                yield self
            finally:
                _entry[1].kkt_set_callback(_CALLBACK())
                # MA27 has no release: this solve's systems stay for the next solve, the others go
                self.systems = {k: v for k, v in self.systems.items() if k in self._claimed}
        if self.error is not None:
            error, self.error = self.error, None
            raise SolverError(f"block-elimination KKT solver failed: {error}") from error

    def _dispatch(self, phase, n, nz, irn, jcn, a, rhs, key, negative) -> int:
        started = time.perf_counter()
        try:
            return self._phase(phase, n, nz, irn, jcn, a, rhs, key, negative)
        except Exception as exc:  # reported after IPOPT returns; IPOPT sees a failed linear solve
            self.error = exc
            if phase == 33:  # MA27's solve has no status: a solution IPOPT cannot use
                np.ctypeslib.as_array(rhs, shape=(n,))[:] = np.nan
            return _FAILED
        finally:
            what = {11: "analysis_s", 33: "solve_s"}.get(phase, "factorization_s")
            self.counts[what] = self.counts.get(what, 0.0) + time.perf_counter() - started

    def _phase(self, phase, n, nz, irn, jcn, a, rhs, key, negative) -> int:
        if phase == 11:
            irn_v = np.ctypeslib.as_array(irn, shape=(nz,))
            jcn_v = np.ctypeslib.as_array(jcn, shape=(nz,))
            signature = _System.signature_of(n, irn_v, jcn_v)
            for k, system in self.systems.items():
                if k not in self._claimed and system.signature == signature:
                    self.counts["reused_analyses"] += 1
                    self.counts.update(system.structure)
                    break
            else:
                # an earlier solve's systems go before the new analysis allocates
                self.systems = {k: v for k, v in self.systems.items() if k in self._claimed}
                k = self._next_key
                self._next_key += 1
                self.systems[k] = _System(self, n, irn_v, jcn_v)
                _release_free_memory()
            self._claimed.add(k)
            key[0] = k
            return _OK
        system = self.systems[key[0]]
        if phase == 22:
            values = np.ctypeslib.as_array(a, shape=(system.nnz,))
            status, negatives = system.factorize(values, np.ctypeslib.as_array(irn, shape=(nz,)),
                                                 np.ctypeslib.as_array(jcn, shape=(nz,)))
            negative[0] = negatives
            return status
        if phase == 33:
            self.counts["solves"] += 1
            b = np.ctypeslib.as_array(rhs, shape=(n,))
            b[:] = system.solve(b[:, None].copy(), np.ctypeslib.as_array(a, shape=(system.nnz,)))[:, 0]
            return _OK
        raise SolverError(f"unsupported MA27 phase {phase}")


__all__ = ["BlockEliminationKKT", "block_kkt_available", "entry_library", "MAX_COUPLING"]
