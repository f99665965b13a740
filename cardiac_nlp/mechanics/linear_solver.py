"""Sparse direct factorisations of the (non-symmetric) Taylor-Hood saddle-point systems.

``factorize(A)`` returns a :class:`Factorization` with ``solve`` and ``solve_transpose`` (the adjoint uses the
transpose with the forward factorisation).  Backends: MKL PARDISO (default where it loads: fastest measured
here, see ``scripts/bench_forward.py``), called directly through ctypes on the MKL library that ``pypardiso``
locates -- one symbolic analysis per sparsity pattern, then only the numeric refactorisation of each new
tangent, on the CSR arrays the assembler shares between all tangents of a problem (no copies, no index
conversion, the upper triangle of a symmetric tangent gathered through a precomputed index) --, SciPy SuperLU
(always available), UMFPACK if ``scikit-umfpack`` is installed.  ``$CARDIAC_NLP_LINEAR_SOLVER`` or the
``method`` argument selects one.
"""
from __future__ import annotations

import ctypes
import os

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from ..errors import SolverError


#: factorisation precisions of :func:`factorize`
PRECISIONS = ("double", "single")


def _same_memory(a: np.ndarray, b: np.ndarray) -> bool:
    """True if two arrays are views of the same memory with the same layout (hence equal)."""
    return a is b or (a.shape == b.shape and a.strides == b.strides and a.dtype == b.dtype
                      and a.__array_interface__["data"][0] == b.__array_interface__["data"][0])


class Factorization:
    method = "abstract"

    def __init__(self, A: sp.csr_matrix):
        self.matrix = A
        self.n_solves = 0

    @property
    def current(self) -> bool:
        """True while solves need no new factorisation (always, except for a superseded PARDISO one)."""
        return True

    def solve(self, b: np.ndarray, rtol: float | None = None) -> np.ndarray:  # pragma: no cover - interface
        """A^{-1} b.  ``rtol``: the relative residual ||b - A x|| / ||b|| the caller needs (an inexact Newton
        step); None: as exact as the factorisation can be.  Only refined solves (single precision, symmetric
        part) stop earlier for it; a direct solve with exact factors is at least that exact anyway."""
        raise NotImplementedError

    def solve_transpose(self, b: np.ndarray, rtol: float | None = None) -> np.ndarray:  # pragma: no cover
        raise NotImplementedError

    def precondition(self, b: np.ndarray, transpose: bool = False) -> np.ndarray:
        """An approximation of A^{-1} b (or A^{-T} b) by one substitution with the factors as they are, for
        preconditioning and refinement against another matrix; the exact solve for exact factors."""
        return self.solve_transpose(b) if transpose else self.solve(b)


class SuperLUFactorization(Factorization):
    method = "superlu"

    def __init__(self, A):
        super().__init__(A)
        try:
            self._lu = spla.splu(A.tocsc(), permc_spec="COLAMD")
        except RuntimeError as exc:
            raise SolverError(f"singular tangent matrix ({exc})") from exc

    def solve(self, b, rtol=None):
        self.n_solves += 1
        return self._lu.solve(np.asarray(b, float))

    def solve_transpose(self, b, rtol=None):
        self.n_solves += 1
        return self._lu.solve(np.asarray(b, float), trans="T")


class MKLPardiso:
    """MKL PARDISO called directly through ctypes on a fixed CSR pattern (0-based int32, no per-call copies).

    Phase 11 (ordering and symbolic factorisation) runs once per pattern; :meth:`factorize` runs the numeric
    phase 22 on new values and :meth:`solve` the phase 33 substitutions.  Settings: METIS nested dissection,
    pivot perturbation 1e-13 (non-symmetric, with scaling and weighted matching) or 1e-8 (symmetric
    indefinite), automatic iterative refinement when pivots were perturbed.  Symmetric indefinite matrices are
    factorised with 1x1 diagonal pivots (on the P2-P1 tangents METIS places every pressure dof after the
    displacement dofs it couples to, so its pivot is a nonzero Schur complement; 1.6-1.7x faster than
    Bunch-Kaufman at N = 8 of the shear cube, same residual); a factorisation that had to perturb a pivot is
    redone with Bunch-Kaufman pivoting, which the handle then keeps.  ``factors`` > 1 (PARDISO's ``maxfct``)
    holds that many numeric factors of matrices with this pattern on the one analysis, addressed by ``slot``
    in :meth:`factorize` and :meth:`solve` (the fallback to Bunch-Kaufman, which redoes the analysis, is then
    the caller's: it sets ``settings={20: 1}`` from the start).  The MKL library is the one pypardiso finds.
    """

    _lib = None
    _threads = None  # MKL_Set_Num_Threads_Local: PARDISO runs on the calling thread only (see _call)

    @classmethod
    def library(cls):
        if cls._lib is None:
            import pypardiso
            lib = pypardiso.PyPardisoSolver().libmkl
            fn = lib.pardiso
            P = ctypes.POINTER
            fn.argtypes = [P(ctypes.c_int64), P(ctypes.c_int32), P(ctypes.c_int32), P(ctypes.c_int32),
                           P(ctypes.c_int32), P(ctypes.c_int32), ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p,
                           ctypes.c_void_p, P(ctypes.c_int32), ctypes.c_void_p, P(ctypes.c_int32), ctypes.c_void_p,
                           ctypes.c_void_p, P(ctypes.c_int32)]
            fn.restype = None
            local = getattr(lib, "MKL_Set_Num_Threads_Local", None)
            if local is not None:
                local.argtypes = [ctypes.c_int]
                local.restype = ctypes.c_int
            cls._threads = local
            cls._lib = fn
        return cls._lib

    def __init__(self, indptr: np.ndarray, indices: np.ndarray, mtype: int, data: np.ndarray,
                 single: bool = False, settings: dict[int, int] | None = None, perm: np.ndarray | None = None,
                 factors: int = 1):
        self.fn = self.library()
        self.factors = int(factors)  # PARDISO's maxfct: numeric factors of this pattern held at once
        self.mtype = mtype
        self.dtype = np.float32 if single else np.float64
        self.n = len(indptr) - 1
        self.indptr = np.ascontiguousarray(indptr, dtype=np.int32)
        self.indices = np.ascontiguousarray(indices, dtype=np.int32)
        self.pt = np.zeros(64, dtype=np.int64)
        ip = np.zeros(64, dtype=np.int32)
        ip[0] = 1  # user settings below
        ip[1] = 2  # METIS nested dissection
        ip[9] = 13 if mtype == 11 else 8  # pivot perturbation 10^-iparm[9]
        ip[10] = ip[12] = 1 if mtype == 11 else 0  # scaling and weighted matching (non-symmetric)
        ip[17] = -1  # report nnz of the factors
        ip[20] = 0  # symmetric indefinite: 1x1 diagonal pivots (Bunch-Kaufman after a perturbed pivot)
        ip[27] = 1 if single else 0  # single precision: values, factors, right-hand sides and solutions
        ip[34] = 1  # zero-based indices
        for k, v in (settings or {}).items():  # the caller's iparm entries (0-based positions)
            ip[k] = v
        self.perm = np.zeros(max(self.n, 1), dtype=np.int32)
        if perm is not None:  # the caller's fill-reducing ordering (e.g. of an earlier matrix of this pattern)
            ip[4] = 1
            self.perm[:] = perm
        self.iparm = ip
        self.generation = 0
        self._alive = False
        # the analysis reads the values too (weighted matching and scaling of the non-symmetric case)
        self._data = self._values(data)
        z = np.zeros(1, dtype=self.dtype)
        self._call(11, self._data, z, z, 1)
        self._alive = True

    def _call(self, phase: int, data, b, x, nrhs: int, slot: int = 1):
        # one MKL thread for PARDISO: its OpenMP-parallel phases crash (segmentation fault) on these tangents
        # when MKL runs several threads (reproduced with MKL 2026.2 on 2 cores); the kernels and assembly keep
        # their own threads
        previous = self._threads(1) if self._threads is not None else None
        try:
            self._call_pardiso(phase, data, b, x, nrhs, slot)
        finally:
            if previous is not None:
                self._threads(previous)

    def _call_pardiso(self, phase: int, data, b, x, nrhs: int, slot: int = 1):
        err = ctypes.c_int32(0)
        self.fn(self.pt.ctypes.data_as(ctypes.POINTER(ctypes.c_int64)), ctypes.byref(ctypes.c_int32(self.factors)),
                ctypes.byref(ctypes.c_int32(slot)),
                ctypes.byref(ctypes.c_int32(self.mtype)), ctypes.byref(ctypes.c_int32(phase)),
                ctypes.byref(ctypes.c_int32(self.n)), None if data is None else data.ctypes.data,
                self.indptr.ctypes.data, self.indices.ctypes.data, self.perm.ctypes.data,
                ctypes.byref(ctypes.c_int32(nrhs)), self.iparm.ctypes.data, ctypes.byref(ctypes.c_int32(0)),
                b.ctypes.data, x.ctypes.data, ctypes.byref(err))
        if err.value != 0:
            raise SolverError(f"PARDISO phase {phase} failed (error {err.value}{_PARDISO_ERRORS.get(err.value, '')})")

    def _values(self, data: np.ndarray) -> np.ndarray:
        if not np.all(np.isfinite(data)):
            raise SolverError("tangent matrix has NaN or infinite entries")
        with np.errstate(over="ignore"):
            values = np.ascontiguousarray(data, dtype=self.dtype)
        if self.dtype != np.float64 and not np.all(np.isfinite(values)):
            raise SolverError("tangent matrix entries overflow single precision")
        return values

    def factorize(self, data: np.ndarray, slot: int = 1, keep: bool = True) -> int:
        """Numeric factorisation of ``data`` into factor ``slot`` (1 ... ``factors``).  PARDISO reads the
        matrix again in :meth:`solve` (for its iterative refinement): slot 1's is kept for that unless
        ``keep`` is False; the other slots' are not, and every :meth:`solve` of them passes it."""
        data = self._values(data)
        z = np.zeros(1, dtype=self.dtype)
        self._call(22, data, z, z, 1, slot)
        if self.mtype == -2 and self.iparm[20] == 0 and self.iparm[13] > 0 and self.factors == 1:
            self.iparm[20] = 1  # a perturbed 1x1 pivot: Bunch-Kaufman from here on
            self._call(12, data, z, z, 1)
        if keep and slot == 1:
            self._data = data  # PARDISO's iterative refinement reads the matrix during phase 33
        self.generation += 1
        return self.generation

    def solve(self, b: np.ndarray, transpose: bool = False, slot: int = 1, data: np.ndarray | None = None) -> np.ndarray:
        """The solution with factor ``slot`` of the matrix ``data`` (slot 1: the one kept by :meth:`factorize`
        if None)."""
        b = np.asarray(b, dtype=float)
        nrhs = 1 if b.ndim == 1 else b.shape[1]
        bf = np.asfortranarray(b, dtype=self.dtype)
        x = np.zeros_like(bf, order="F")
        if data is None:
            if slot != 1:
                raise ValueError(f"the matrix of factor slot {slot} is not kept: pass it as data")
            data = self._data
        else:
            data = np.ascontiguousarray(data, dtype=self.dtype)
        self.iparm[11] = 2 if transpose else 0
        try:
            self._call(33, data, bf, x, nrhs, slot)
        finally:
            self.iparm[11] = 0
        return np.ascontiguousarray(x, dtype=float)

    def __del__(self):
        if getattr(self, "_alive", False):
            try:
                z = np.zeros(1)
                self._call(-1, None, z, z, 1)
            except Exception:
                pass


_PARDISO_ERRORS = {-1: ": input inconsistent", -2: ": not enough memory", -3: ": reordering problem",
                   -4: ": zero pivot, numerical factorization or iterative refinement problem",
                   -7: ": diagonal matrix is singular", -8: ": 32-bit integer overflow problem"}


def _csr_rows(indptr: np.ndarray) -> np.ndarray:
    return np.repeat(np.arange(len(indptr) - 1, dtype=np.int32), np.diff(indptr))


def upper_triangle(indptr: np.ndarray, indices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(positions of the entries with column >= row, the indptr of those entries) of a square CSR pattern."""
    rows = _csr_rows(indptr)
    upper = indices >= rows
    counts = np.bincount(rows[upper], minlength=len(indptr) - 1)
    return np.flatnonzero(upper), np.concatenate([[0], np.cumsum(counts)])


def transpose_order(indptr: np.ndarray, indices: np.ndarray) -> np.ndarray | None:
    """For each entry (i, j) of a square CSR pattern with sorted indices, the position of entry (j, i);
    None if the pattern is not structurally symmetric."""
    rows = _csr_rows(indptr)
    order = np.lexsort((rows, indices))  # the entries in the CSR order of the transpose
    if not (np.array_equal(rows[order], indices) and np.array_equal(indices[order], rows)):
        return None
    return order


class _PatternHandle:
    """One PARDISO instance per sparsity pattern (and matrix type), shared by the factorisations of the
    successive tangents of a Newton solve; for symmetric matrices it also holds the positions of the upper
    triangle in the full CSR data.  ``symmetric_part``: the matrices are non-symmetric with a symmetric
    pattern, and what is factorised is their symmetric part (A + A^T) / 2 (``mirror``: the position of
    A[j, i] for each upper-triangle entry A[i, j])."""

    def __init__(self, A: sp.csr_matrix, mtype: int, single: bool = False, symmetric_part: bool = False):
        self.mtype = mtype
        self.single = single
        self.symmetric_part = symmetric_part
        self.full_indptr = A.indptr
        self.full_indices = A.indices
        self.mirror = None
        if mtype == -2:
            self.upper, indptr = upper_triangle(A.indptr, A.indices)
            if symmetric_part:
                order = transpose_order(A.indptr, A.indices)
                if order is None:
                    raise SolverError("the symmetric part needs a structurally symmetric matrix")
                self.mirror = order[self.upper]
            self.solver = MKLPardiso(indptr, A.indices[self.upper], mtype, self.values(A), single)
        else:
            self.upper = None
            self.solver = MKLPardiso(A.indptr, A.indices, mtype, A.data, single)

    def matches(self, A) -> bool:
        if _same_memory(A.indices, self.full_indices) and _same_memory(A.indptr, self.full_indptr):
            return True
        return (A.indptr.shape == self.full_indptr.shape and A.indices.shape == self.full_indices.shape
                and np.array_equal(A.indptr, self.full_indptr) and np.array_equal(A.indices, self.full_indices))

    def values(self, A) -> np.ndarray:
        if self.upper is None:
            return A.data
        if self.mirror is None:
            return A.data[self.upper]
        return 0.5 * (A.data[self.upper] + A.data[self.mirror])

    def factorize(self, A) -> int:
        return self.solver.factorize(self.values(A))

    @property
    def generation(self) -> int:
        return self.solver.generation


class PardisoFactorization(Factorization):
    """MKL PARDISO: real non-symmetric (mtype 11) or, for symmetric tangents, symmetric indefinite (mtype -2,
    upper triangle).  Factorisations of matrices with the same pattern share one symbolic analysis; the handle
    holds one numeric factorisation at a time, so a factorisation that has been superseded by a later one
    re-factorises privately when it is used again (e.g. by an adjoint solve after another Newton solve).

    Two inexact factorisations, whose solves are refined in double precision against the matrix
    (x += F^{-1}(b - A x)) until the relative residual is below ``SINGLE_RTOL`` -- as exact as a direct solve --
    or below the ``rtol`` the caller asks for, if larger:

    * ``precision="single"``: the factors are computed in single precision (about half the time and memory of
      the double-precision ones; one substitution often reaches 1e-5 alone);
    * ``symmetric_part=True`` (non-symmetric A with a symmetric pattern): the symmetric indefinite LDL^T of
      (A + A^T) / 2 instead of the LU of A.  For tangents that are symmetric but for a follower pressure (the
      ventricle: ||A - A^T|| ~ 3e-4 ||A||) it is half the cost of the LU and each sweep gains about three
      digits.

    A refinement that stalls (A too ill-conditioned for single precision, kappa(A) ~ 1e7 or more, or too far
    from symmetric) raises :class:`SolverError` -- the caller refactorises exactly.
    """
    method = "pardiso"
    _handles: dict[tuple, _PatternHandle] = {}
    #: relative residual of a refined single-precision solve, and its maximum number of sweeps
    SINGLE_RTOL = 1e-14
    SINGLE_MAX_SWEEPS = 8

    def __init__(self, A, symmetric: bool = False, precision: str = "double", symmetric_part: bool = False):
        if precision not in PRECISIONS:
            raise ValueError(f"unknown factorisation precision '{precision}' (choose {', '.join(PRECISIONS)})")
        A = A if isinstance(A, sp.csr_matrix) else sp.csr_matrix(A)
        if not A.has_sorted_indices:
            A = A.sorted_indices()
        super().__init__(A)
        self.symmetric = symmetric
        self.symmetric_part = symmetric_part and not symmetric
        self.precision = precision
        self.refinement_sweeps = 0
        self._refined = precision == "single" or self.symmetric_part
        mtype = -2 if symmetric or self.symmetric_part else 11
        key = (mtype, A.shape[0], precision, self.symmetric_part)
        h = self._handles.get(key)
        if h is None or not h.matches(A):
            h = _PatternHandle(A, mtype, precision == "single", self.symmetric_part)
            self._handles[key] = h
        self._h = h
        self._gen = h.factorize(A)

    @classmethod
    def release_handles(cls) -> None:
        """Forget the shared handles (their analyses and factors go with the last factorisation that uses
        them): for a caller done with Newton solves for a while, e.g. the full space before IPOPT starts."""
        cls._handles.clear()

    @property
    def current(self) -> bool:
        return self._h.generation == self._gen

    def _handle(self) -> _PatternHandle:
        if self._h.generation != self._gen:  # superseded by a later factorisation: take a private handle
            self._h = _PatternHandle(self.matrix, self._h.mtype, self._h.single, self._h.symmetric_part)
            self._gen = self._h.factorize(self.matrix)
        return self._h

    def _substitute(self, b, transpose: bool):
        return self._handle().solver.solve(b, transpose and self._h.mtype != -2)

    def _solve(self, b, transpose: bool, rtol: float | None):
        self.n_solves += 1
        b = np.asarray(b, float)
        rhs = b.reshape(b.shape[0], -1) if b.ndim > 1 else b
        x = self._substitute(rhs, transpose)
        if self._refined:
            x = self._refine(rhs, x, transpose, self.SINGLE_RTOL if rtol is None else max(rtol, self.SINGLE_RTOL))
        return x.reshape(b.shape)

    def precondition(self, b, transpose=False):
        b = np.asarray(b, float)
        return self._substitute(b.reshape(b.shape[0], -1) if b.ndim > 1 else b, transpose).reshape(b.shape)

    def _refine(self, b, x, transpose: bool, target: float):
        A = self.matrix.T if transpose and not self.symmetric else self.matrix
        x, sweeps, rel = refine(A, lambda r: self._substitute(r, transpose), b, x, target, self.SINGLE_MAX_SWEEPS)
        self.refinement_sweeps += sweeps
        if rel <= max(target, 100 * self.SINGLE_RTOL):
            return x
        kind = "symmetric-part" if self.symmetric_part else "single-precision"
        raise SolverError(f"{kind} factorisation: refined solve stalls at relative residual {rel:.1e}")

    def solve(self, b, rtol=None):
        return self._solve(b, False, rtol)

    def solve_transpose(self, b, rtol=None):
        return self._solve(b, True, rtol)


class UmfpackFactorization(Factorization):
    method = "umfpack"

    def __init__(self, A):
        import scikits.umfpack as um  # noqa: F401
        super().__init__(A)
        self._lu = spla.factorized(A.tocsc())
        self._luT = None

    def solve(self, b, rtol=None):
        self.n_solves += 1
        return self._lu(np.asarray(b, float))

    def solve_transpose(self, b, rtol=None):
        self.n_solves += 1
        if self._luT is None:
            self._luT = spla.factorized(self.matrix.T.tocsc())
        return self._luT(np.asarray(b, float))


BACKENDS = {"pardiso": PardisoFactorization, "superlu": SuperLUFactorization, "umfpack": UmfpackFactorization}
_available: dict[str, bool] = {}


def available(method: str) -> bool:
    if method not in _available:
        try:
            if method == "pardiso":
                import pypardiso
                os.environ.setdefault("PYPARDISO_MKL_RT", pypardiso.PyPardisoSolver().libmkl._name)  # glob once
            elif method == "umfpack":
                import scikits.umfpack  # noqa: F401
            _available[method] = True
        except Exception:
            _available[method] = False
    return _available[method]


def default_method() -> str:
    env = os.environ.get("CARDIAC_NLP_LINEAR_SOLVER")
    if env:
        return env
    return "pardiso" if available("pardiso") else "superlu"


def factorize(A: sp.spmatrix, method: str | None = None, symmetric: bool = False,
              precision: str = "double", symmetric_part: bool = False) -> Factorization:
    """Factorise A; ``symmetric`` declares A = A^T (lets PARDISO use a symmetric indefinite factorisation);
    ``precision="single"``: single-precision PARDISO factors, ``symmetric_part``: PARDISO's LDL^T of
    (A + A^T) / 2 for a nearly symmetric A, both with solves refined to double-precision accuracy
    (:class:`PardisoFactorization`; the other backends factorise A exactly in double)."""
    method = method or default_method()
    if method not in BACKENDS:
        raise ValueError(f"unknown linear solver '{method}' (choose {', '.join(BACKENDS)})")
    if not available(method):
        method = "superlu"
    if method == "pardiso":
        return PardisoFactorization(A, symmetric=symmetric, precision=precision, symmetric_part=symmetric_part)
    return BACKENDS[method](sp.csr_matrix(A))


class _SlowKrylov(Exception):
    pass


class LaggedKrylovSolver:
    """Solves with the current tangent K by GMRES, preconditioned with the factorisation ``fac`` of an earlier
    tangent.  ``solve`` raises SolverError when GMRES misses its tolerance (``rtol``, or the looser one a call
    asks for) within ``max_iter`` iterations, or -- after ``max_iter // 4`` of them -- when its rate so far
    would not reach it in ``max_iter`` (the tangent has moved too far from the factorised one: a
    refactorisation is cheaper), or when the true residual of its solution is more than ``accept`` times
    that tolerance.  The preconditioner is one substitution with the factors
    (:meth:`Factorization.precondition`).  ``transpose``: solves with K^T (adjoints)."""

    def __init__(self, K, fac: Factorization, rtol: float, max_iter: int, transpose: bool = False,
                 accept: float = 10.0):
        self.K = K.T if transpose else K  # (a view: no copy of the matrix per solve)
        self.fac, self.rtol, self.max_iter, self.transpose = fac, rtol, max_iter, transpose
        self.accept = accept  # the true relative residual may be this many times GMRES's tolerance
        self.iterations = 0
        self._target = rtol

    def _monitor(self, rel: float) -> None:
        self.iterations += 1
        k, check = self.iterations, max(self.max_iter // 4, 1)
        if k == check and not rel <= 10.0 * self._target ** (k / self.max_iter):
            raise _SlowKrylov(rel)

    def solve(self, b: np.ndarray, rtol: float | None = None) -> np.ndarray:
        b = np.asarray(b, float)
        nb = float(np.linalg.norm(b))
        if nb == 0.0:
            return np.zeros_like(b)
        target = self._target = self.rtol if rtol is None else max(self.rtol, rtol)
        M = spla.LinearOperator(self.K.shape, matvec=lambda v: self.fac.precondition(v, self.transpose), dtype=float)
        self.iterations = 0
        try:
            with np.errstate(all="ignore"):  # a non-finite iterate is refused below
                x, _ = spla.gmres(self.K, b, M=M, rtol=target, atol=0.0, restart=self.max_iter, maxiter=1,
                                  callback=self._monitor, callback_type="pr_norm")
        except _SlowKrylov as slow:
            raise SolverError(f"GMRES with the lagged factorisation: relative residual {slow.args[0]:.1e} after "
                              f"{self.iterations} iterations") from None
        rel = float(np.linalg.norm(b - self.K @ x)) / nb
        if not np.all(np.isfinite(x)) or not rel <= self.accept * target:
            raise SolverError(f"GMRES with the lagged factorisation: relative residual {rel:.1e} after "
                              f"{self.iterations} iterations")
        return x


def refine(A, apply, b: np.ndarray, x: np.ndarray, rtol: float, max_sweeps: int) -> tuple[np.ndarray, int, float]:
    """Iterative refinement x += apply(b - A x), ``apply`` an approximate inverse of A, until the relative
    residual of every column of b is at most ``rtol``, for at most ``max_sweeps`` sweeps, or until a sweep
    gains less than a factor 2 (the approximation is too poor for A).  Returns (x, sweeps, relative residual)."""
    nb = np.linalg.norm(b, axis=0)
    nb = np.where(nb > 0, nb, 1.0)
    previous = np.inf
    sweeps = 0
    while True:
        r = b - A @ x
        with np.errstate(over="ignore", invalid="ignore"):
            rel = float(np.max(np.linalg.norm(r, axis=0) / nb))
        if rel <= rtol or sweeps == max_sweeps or not rel <= 0.5 * previous:  # (NaN: a stall)
            return x, sweeps, rel
        previous = rel
        x = x + apply(r)
        sweeps += 1


def solve_with_refinement(K: sp.spmatrix, fac: Factorization, b: np.ndarray, *, transpose: bool = False,
                          rtol: float = 1e-12, max_iter: int = 8) -> tuple[np.ndarray, int]:
    """Solve K x = b (or K^T x = b) using ``fac``, a factorisation of a nearby matrix, as preconditioner.

    Used by the adjoint: Newton's last factorisation is of the tangent one step before convergence; a few
    refinement sweeps (:func:`refine`) make the solve exact for the converged tangent K.  Returns the
    solution and the number of sweeps; raises SolverError if it does not reach ``rtol`` (1e-10 at most).
    """
    Kop = K.T if transpose else K
    b = np.asarray(b, float)
    x, sweeps, rel = refine(Kop, lambda v: fac.precondition(v, transpose), b, fac.precondition(b, transpose),
                            rtol, max_iter)
    if rel <= max(rtol, 1e-10):
        return x, sweeps
    raise SolverError(f"iterative refinement did not converge (relative residual {rel:.2e})")
