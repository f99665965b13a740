"""Compiled element loops for the hot path (tangent blocks of the mixed formulation).

The element tangent contracts per-point 4th-order tangents with P2 gradients; in numpy this needs large
temporaries and transposes.  This module compiles (once, cached like the material kernels) a small C loop over
cells and quadrature points, parallel over cells with OpenMP.  Without a C compiler the numpy forms are used.
"""
from __future__ import annotations

import ctypes
import hashlib
import logging
import os
import subprocess

import numpy as np

log = logging.getLogger(__name__)

_SOURCE = r"""
#include <string.h>
/* K (nc, 34, 34): [[Kuu, Kup], [Kup^T, 0]] for one Taylor-Hood tetrahedron per cell.
   dN (nc, nq, 10, 3), dx (nc, nq), N1 (nq, 4), A (nc, nq, 3, 3, 3, 3) [i J k L], cof (nc, nq, 3, 3). */
void th_tangent(long nc, long nq, const double* dN, const double* dx, const double* N1, const double* A,
                const double* cof, double* K) {
  long c;
  #pragma omp parallel for schedule(static) if(nc >= 512)
  for (c = 0; c < nc; ++c) {
    double* Ke = K + c * 34 * 34;
    memset(Ke, 0, sizeof(double) * 34 * 34);
    for (long q = 0; q < nq; ++q) {
      const double* g = dN + (c * nq + q) * 30;
      const double* a = A + (c * nq + q) * 81;
      const double* cf = cof + (c * nq + q) * 9;
      const double* n1 = N1 + q * 4;
      const double w = dx[c * nq + q];
      double T[10][3][3][3]; /* T[a][i][k][L] = w sum_J g[a][J] A[i][J][k][L] */
      for (int aa = 0; aa < 10; ++aa)
        for (int i = 0; i < 3; ++i)
          for (int k = 0; k < 3; ++k)
            for (int L = 0; L < 3; ++L) {
              double s = 0.0;
              for (int J = 0; J < 3; ++J) s += g[aa * 3 + J] * a[((i * 3 + J) * 3 + k) * 3 + L];
              T[aa][i][k][L] = w * s;
            }
      for (int aa = 0; aa < 10; ++aa)
        for (int i = 0; i < 3; ++i) {
          double* row = Ke + (aa * 3 + i) * 34;
          for (int b = 0; b < 10; ++b)
            for (int k = 0; k < 3; ++k)
              row[b * 3 + k] += T[aa][i][k][0] * g[b * 3] + T[aa][i][k][1] * g[b * 3 + 1]
                                + T[aa][i][k][2] * g[b * 3 + 2];
          double gc = w * (g[aa * 3] * cf[i * 3] + g[aa * 3 + 1] * cf[i * 3 + 1] + g[aa * 3 + 2] * cf[i * 3 + 2]);
          for (int bp = 0; bp < 4; ++bp) {
            row[30 + bp] += gc * n1[bp];
            Ke[(30 + bp) * 34 + aa * 3 + i] += gc * n1[bp];
          }
        }
    }
  }
}
"""

_lib = None
_tried = False


def _load():
    global _lib, _tried
    if _tried:
        return _lib
    _tried = True
    try:
        from ..materials.kernels import cache_dir
        digest = hashlib.sha1(_SOURCE.encode()).hexdigest()[:16]
        so = cache_dir() / f"th_native_{digest}.so"
        if not so.exists():
            c_file = so.with_suffix(".c")
            c_file.write_text(_SOURCE)
            tmp = so.with_suffix(f".{os.getpid()}.tmp")
            subprocess.run([os.environ.get("CC", "gcc"), "-O3", "-fopenmp", "-shared", "-fPIC", "-o", str(tmp),
                            str(c_file)], check=True, capture_output=True)
            os.replace(tmp, so)
        lib = ctypes.CDLL(str(so))
        lib.th_tangent.restype = None
        lib.th_tangent.argtypes = [ctypes.c_long, ctypes.c_long] + [ctypes.c_void_p] * 6
        _lib = lib
    except Exception as exc:  # pragma: no cover - depends on the machine
        log.warning("native element loops unavailable (%s); using numpy", exc)
        _lib = None
    return _lib


def tangent_blocks(dN, dx, N1, A, cof) -> np.ndarray | None:
    """Compiled version of :func:`cardiac_nlp.mechanics.forms.tangent_blocks` (None if unavailable)."""
    lib = _load()
    if lib is None:
        return None
    nc, nq = dx.shape
    arrs = [np.ascontiguousarray(x, dtype=float) for x in (dN, dx, N1, A, cof)]
    K = np.empty((nc, 34, 34))
    lib.th_tangent(nc, nq, *[a.ctypes.data for a in arrs], K.ctypes.data)
    return K
