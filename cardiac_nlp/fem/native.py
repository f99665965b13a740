"""Compiled element loops for the hot path of the Taylor-Hood assembly.

Per Newton iteration the mechanics problem needs: F and p at every quadrature point from the nodal state, the
residual vector from the point stresses, and the tangent matrix from the point tangents.  In numpy these need
large temporaries (an (n_cells, 34, 34) element-matrix array and a bincount over all its entries); this module
compiles (once, cached like the material kernels) small C loops that do the same arithmetic and scatter
straight into the global vector and the CSR data of a fixed sparsity pattern:

* :func:`point_state` -- F = I + grad u (row-major 3x3) and p at all points;
* :func:`residual` -- R_u[a, i] = sum_q w P_iJ dN_a,J and R_p[b] = sum_q w (J - 1) N_b, scattered into R;
* :func:`tangent_into` -- element tangents [[K_uu, K_up], [K_up^T, 0]] added into CSR data through a position
  map (``-1`` drops an entry, e.g. a Dirichlet row), OpenMP-parallel over cells with thread-private copies
  of the data when more than one thread is allowed;
* :func:`tangent_blocks` -- the element tangents themselves (nc, 34, 34);
* :func:`scatter_add` -- data[pos] += values for any block (facets), skipping negative positions.

K_uu is symmetric because the point tangent A = d2psi/dF2 + p dcof/dF of a hyperelastic law has major
symmetry; the loops compute the node pairs b >= a and mirror them (half the arithmetic, exactly symmetric).
The C is compiled with ``-O3 -march=native`` into the kernel cache, keyed by source, flags and CPU, so a cache
shared between machines never loads code built for another processor.  Without a C compiler every function
returns ``None`` and callers use the numpy forms (same numbers up to round-off).
"""
from __future__ import annotations

import ctypes
import logging
import platform

import numpy as np

log = logging.getLogger(__name__)

_SOURCE = r"""
#include <stdlib.h>
#include <string.h>
#ifdef _OPENMP
#include <omp.h>
#endif
typedef long long i64;

/* one cell: dN (nq, 10, 3), dx (nq), N1 (nq, 4), A (nq, 81) [iJ, kL], cof (nq, 9) -> Ke (34, 34) */
static void element_tangent(i64 nq, const double* dN, const double* dx, const double* N1, const double* A,
                            const double* cof, double* Ke) {
  memset(Ke, 0, sizeof(double) * 34 * 34);
  for (i64 q = 0; q < nq; ++q) {
    const double* g = dN + q * 30;
    const double* a = A + q * 81;
    const double* cf = cof + q * 9;
    const double* n1 = N1 + q * 4;
    const double w = dx[q];
    double T[10][3][9]; /* T[a][i][k L] = w sum_J g[a][J] A[i J][k L] */
    for (int aa = 0; aa < 10; ++aa) {
      const double g0 = w * g[aa * 3], g1 = w * g[aa * 3 + 1], g2 = w * g[aa * 3 + 2];
      for (int i = 0; i < 3; ++i) {
        const double* r0 = a + (i * 3 + 0) * 9;
        const double* r1 = a + (i * 3 + 1) * 9;
        const double* r2 = a + (i * 3 + 2) * 9;
        for (int kl = 0; kl < 9; ++kl) T[aa][i][kl] = g0 * r0[kl] + g1 * r1[kl] + g2 * r2[kl];
      }
    }
    for (int aa = 0; aa < 10; ++aa) {
      for (int b = aa; b < 10; ++b) {
        const double h0 = g[b * 3], h1 = g[b * 3 + 1], h2 = g[b * 3 + 2];
        for (int i = 0; i < 3; ++i) {
          double* row = Ke + (aa * 3 + i) * 34 + b * 3;
          const double* t = T[aa][i];
          row[0] += t[0] * h0 + t[1] * h1 + t[2] * h2;
          row[1] += t[3] * h0 + t[4] * h1 + t[5] * h2;
          row[2] += t[6] * h0 + t[7] * h1 + t[8] * h2;
        }
      }
      for (int i = 0; i < 3; ++i) {
        const double gc = w * (g[aa * 3] * cf[i * 3] + g[aa * 3 + 1] * cf[i * 3 + 1] + g[aa * 3 + 2] * cf[i * 3 + 2]);
        double* row = Ke + (aa * 3 + i) * 34 + 30;
        for (int bp = 0; bp < 4; ++bp) row[bp] += gc * n1[bp];
      }
    }
  }
  /* mirror: K_uu lower part (including the lower half of the diagonal node blocks) and K_pu = K_up^T */
  for (int r = 0; r < 30; ++r) {
    for (int c = (r / 3) * 3; c < r; ++c) Ke[r * 34 + c] = Ke[c * 34 + r];
    for (int c = 0; c < (r / 3) * 3; ++c) Ke[r * 34 + c] = Ke[c * 34 + r];
    for (int bp = 0; bp < 4; ++bp) Ke[(30 + bp) * 34 + r] = Ke[r * 34 + 30 + bp];
  }
}

void th_tangent(i64 nc, i64 nq, const double* dN, const double* dx, const double* N1, const double* A,
                const double* cof, double* K) {
  i64 c;
  #pragma omp parallel for schedule(static) if(nc >= 512)
  for (c = 0; c < nc; ++c)
    element_tangent(nq, dN + c * nq * 30, dx + c * nq, N1, A + c * nq * 81, cof + c * nq * 9, K + c * 34 * 34);
}

static void scatter_cell(const int* pc, const double* Ke, double* data) {
  for (int r = 0; r < 34 * 34; ++r) {
    const int p = pc[r];
    if (p >= 0) data[p] += Ke[r];
  }
}

/* element tangents added into CSR data (length nnz) through pos (nc, 34*34); returns the threads used */
int th_tangent_into(i64 nc, i64 nq, const double* dN, const double* dx, const double* N1, const double* A,
                    const double* cof, const int* pos, double* data, i64 nnz) {
  int nt = 1;
#ifdef _OPENMP
  if (nc >= 2048) nt = omp_get_max_threads();
#endif
  double* bufs = NULL;
  if (nt > 1) {
    bufs = (double*) calloc((size_t) (nt - 1) * (size_t) nnz, sizeof(double));
    if (!bufs) nt = 1;
  }
  if (nt <= 1) {
    double Ke[34 * 34];
    for (i64 c = 0; c < nc; ++c) {
      element_tangent(nq, dN + c * nq * 30, dx + c * nq, N1, A + c * nq * 81, cof + c * nq * 9, Ke);
      scatter_cell(pos + c * 34 * 34, Ke, data);
    }
    return 1;
  }
  #pragma omp parallel num_threads(nt)
  {
    int t = 0;
#ifdef _OPENMP
    t = omp_get_thread_num();
#endif
    double* d = t == 0 ? data : bufs + (size_t) (t - 1) * (size_t) nnz;
    double Ke[34 * 34];
    i64 c;
    #pragma omp for schedule(static)
    for (c = 0; c < nc; ++c) {
      element_tangent(nq, dN + c * nq * 30, dx + c * nq, N1, A + c * nq * 81, cof + c * nq * 9, Ke);
      scatter_cell(pos + c * 34 * 34, Ke, d);
    }
  }
  i64 j;
  #pragma omp parallel for schedule(static) num_threads(nt)
  for (j = 0; j < nnz; ++j)
    for (int t = 1; t < nt; ++t) data[j] += bufs[(size_t) (t - 1) * (size_t) nnz + j];
  free(bufs);
  return nt;
}

/* F = I + grad u (nc*nq, 9 row-major) and p (nc*nq) from nodal u (n_nodes, 3) and vertex p */
void th_point_state(i64 nc, i64 nq, const i64* cell_nodes, const i64* cells, const double* dN, const double* N1,
                    const double* u, const double* pv, double* F, double* pq) {
  i64 c;
  #pragma omp parallel for schedule(static) if(nc >= 4096)
  for (c = 0; c < nc; ++c) {
    double ue[10][3], pe[4];
    for (int a = 0; a < 10; ++a) {
      const double* un = u + 3 * cell_nodes[c * 10 + a];
      ue[a][0] = un[0]; ue[a][1] = un[1]; ue[a][2] = un[2];
    }
    for (int b = 0; b < 4; ++b) pe[b] = pv[cells[c * 4 + b]];
    for (i64 q = 0; q < nq; ++q) {
      const double* g = dN + (c * nq + q) * 30;
      double* Fq = F + (c * nq + q) * 9;
      for (int i = 0; i < 3; ++i)
        for (int j = 0; j < 3; ++j) {
          double s = (i == j) ? 1.0 : 0.0;
          for (int a = 0; a < 10; ++a) s += ue[a][i] * g[a * 3 + j];
          Fq[i * 3 + j] = s;
        }
      const double* n1 = N1 + q * 4;
      pq[c * nq + q] = n1[0] * pe[0] + n1[1] * pe[1] + n1[2] * pe[2] + n1[3] * pe[3];
    }
  }
}

/* R[cell_dofs] += [sum_q w P_iJ dN_aJ, sum_q w (J-1) N_b] */
void th_residual(i64 nc, i64 nq, const i64* cell_dofs, const double* dN, const double* dx, const double* N1,
                 const double* P, const double* Jm1, double* R) {
  for (i64 c = 0; c < nc; ++c) {
    double Re[34];
    memset(Re, 0, sizeof(Re));
    for (i64 q = 0; q < nq; ++q) {
      const i64 k = c * nq + q;
      const double w = dx[k];
      const double* g = dN + k * 30;
      const double* Pq = P + k * 9;
      for (int a = 0; a < 10; ++a)
        for (int i = 0; i < 3; ++i)
          Re[a * 3 + i] += w * (Pq[i * 3] * g[a * 3] + Pq[i * 3 + 1] * g[a * 3 + 1] + Pq[i * 3 + 2] * g[a * 3 + 2]);
      const double wj = w * Jm1[k];
      const double* n1 = N1 + q * 4;
      for (int b = 0; b < 4; ++b) Re[30 + b] += wj * n1[b];
    }
    const i64* dofs = cell_dofs + c * 34;
    for (int r = 0; r < 34; ++r) R[dofs[r]] += Re[r];
  }
}

void scatter_add(i64 n, const int* pos, const double* vals, double* data) {
  for (i64 j = 0; j < n; ++j) {
    const int p = pos[j];
    if (p >= 0) data[p] += vals[j];
  }
}
"""

_FLAGS = ["-O3", "-march=native", "-fopenmp"]
_lib = None
_tried = False


def _cpu_signature() -> str:
    """Model and feature flags of this processor (the cache key of code built with -march=native)."""
    sig = platform.machine() + platform.processor()
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith(("model name", "flags")):
                    sig += line
                if line.startswith("flags"):
                    break
    except OSError:
        pass
    return sig


def _load():
    global _lib, _tried
    if _tried:
        return _lib
    _tried = True
    try:
        from ..runtime.native_build import shared_library
        so = shared_library(_SOURCE, "th_native", _FLAGS, key=_cpu_signature())
        lib = ctypes.CDLL(str(so))
        vp, i64 = ctypes.c_void_p, ctypes.c_longlong
        lib.th_tangent.restype = None
        lib.th_tangent.argtypes = [i64, i64] + [vp] * 6
        lib.th_tangent_into.restype = ctypes.c_int
        lib.th_tangent_into.argtypes = [i64, i64] + [vp] * 7 + [i64]
        lib.th_point_state.restype = None
        lib.th_point_state.argtypes = [i64, i64] + [vp] * 8
        lib.th_residual.restype = None
        lib.th_residual.argtypes = [i64, i64] + [vp] * 7
        lib.scatter_add.restype = None
        lib.scatter_add.argtypes = [i64, vp, vp, vp]
        _lib = lib
    except Exception as exc:  # pragma: no cover - depends on the machine
        log.warning("native element loops unavailable (%s); using numpy", exc)
        _lib = None
    return _lib


def available() -> bool:
    return _load() is not None


def _c(x, dtype=float) -> np.ndarray:
    return np.ascontiguousarray(x, dtype=dtype)


def tangent_blocks(dN, dx, N1, A, cof) -> np.ndarray | None:
    """Compiled version of :func:`cardiac_nlp.mechanics.forms.tangent_blocks` (None if unavailable)."""
    lib = _load()
    if lib is None:
        return None
    nc, nq = dx.shape
    arrs = [_c(x) for x in (dN, dx, N1, A, cof)]
    K = np.empty((nc, 34, 34))
    lib.th_tangent(nc, nq, *[a.ctypes.data for a in arrs], K.ctypes.data)
    return K


def tangent_into(data: np.ndarray, positions: np.ndarray, dN, dx, N1, A, cof) -> bool:
    """data[positions] += element tangents (positions (nc, 34*34) int32, -1 = dropped); False if unavailable."""
    lib = _load()
    if lib is None:
        return False
    nc, nq = dx.shape
    arrs = [_c(x) for x in (dN, dx, N1, A, cof)]
    pos = _c(positions, np.int32)
    assert data.flags.c_contiguous and data.dtype == np.float64 and pos.size == nc * 34 * 34
    lib.th_tangent_into(nc, nq, *[a.ctypes.data for a in arrs], pos.ctypes.data, data.ctypes.data, data.size)
    return True


def point_state(cell_nodes, cells, dN, N1, u_nodal, p_vertex) -> tuple[np.ndarray, np.ndarray] | None:
    """(F (nc*nq, 3, 3), p (nc*nq,)) at the points, or None if unavailable."""
    lib = _load()
    if lib is None:
        return None
    nc, nq = dN.shape[:2]
    cn, cl = _c(cell_nodes, np.int64), _c(cells, np.int64)
    dN, N1, u, p = _c(dN), _c(N1), _c(u_nodal), _c(p_vertex)
    F = np.empty((nc * nq, 3, 3))
    pq = np.empty(nc * nq)
    lib.th_point_state(nc, nq, cn.ctypes.data, cl.ctypes.data, dN.ctypes.data, N1.ctypes.data, u.ctypes.data,
                       p.ctypes.data, F.ctypes.data, pq.ctypes.data)
    return F, pq


def residual(R: np.ndarray, cell_dofs, dN, dx, N1, P, Jm1) -> bool:
    """R[cell_dofs] += cell residual vectors (in place); False if unavailable."""
    lib = _load()
    if lib is None:
        return False
    nc, nq = dx.shape
    cd = _c(cell_dofs, np.int64)
    arrs = [_c(x) for x in (dN, dx, N1, P, Jm1)]
    assert R.flags.c_contiguous and R.dtype == np.float64
    lib.th_residual(nc, nq, cd.ctypes.data, *[a.ctypes.data for a in arrs], R.ctypes.data)
    return True


def scatter_add(data: np.ndarray, positions: np.ndarray, values: np.ndarray) -> bool:
    """data[positions] += values for non-negative positions (repeats accumulate); False if unavailable."""
    lib = _load()
    if lib is None:
        return False
    pos = _c(positions, np.int32).reshape(-1)
    vals = _c(values).reshape(-1)
    assert pos.size == vals.size and data.flags.c_contiguous
    lib.scatter_add(pos.size, pos.ctypes.data, vals.ctypes.data, data.ctypes.data)
    return True
