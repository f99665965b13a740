"""Compiled, vectorised point kernels of a :class:`~.constitutive.ConstitutiveModel`.

CasADi differentiates the symbolic energy exactly; the resulting functions are C-code generated and compiled
once with the system C compiler into a cache folder (``$CARDIAC_NLP_CACHE`` or ``~/.cache/cardiac-nlp``), then
evaluated for all quadrature points at once through ``Function.map``.  Without a compiler the CasADi virtual
machine evaluates the same functions (slower, identical numbers).

Kernels (inputs per point: F row-major (9), p, fibres f|s|n (9), fields (k)):
  * ``stress``:  P_total (9), J - 1, cof(F) (9)
  * ``tangent``: the same plus A = dP_total/dF (81, row-major [iJ, kL])
  * ``fields``:  dP_total/dfields (9 x k, row-major)
  * ``energy``:  psi
  * ``lagrangian`` (compiled on first use, in its own library): second derivatives of the point Lagrangian
    phi = G : P_total(F, p, m) + mu (J - 1) for a given 3x3 G and scalar mu (the gradient of a displacement
    multiplier and the value of a pressure multiplier at the point), with respect to z = (F, p, m):
    d2phi/dF2 (81, [iJ, kL]), d2phi/dF dp (9), d2phi/dF dm (9 x k, row-major [iJ, k]) and d2phi/dm2 (k x k).
    d2phi/dp2 = d2phi/dp dm = 0 because P_total = dpsi/dF + p cof(F).  Summed over quadrature points they
    give the Hessian of lambda^T R(w, m), the equilibrium rows' share of a full-space Lagrangian Hessian.
"""
from __future__ import annotations

import logging
import os
import tempfile
from pathlib import Path

import casadi as ca
import numpy as np

from ..runtime.native_build import shared_library
from .constitutive import ConstitutiveModel

log = logging.getLogger(__name__)
_CACHE: dict[str, "MaterialKernels"] = {}


def _threads() -> int:
    """Threads for point kernels: ``$CARDIAC_NLP_THREADS`` or the number of cores."""
    return max(1, int(os.environ.get("CARDIAC_NLP_THREADS", os.cpu_count() or 1)))


_BATCH_DRIVER = """
#include <stdlib.h>
int {name}_batch(casadi_int n, const casadi_real** ins, casadi_real** outs) {{
  casadi_int sz_arg, sz_res, sz_iw, sz_w;
  {name}_work(&sz_arg, &sz_res, &sz_iw, &sz_w);
  /* threads only pay off for many points; small calls (and busy machines) stay serial */
  #pragma omp parallel if(n >= 4096)
  {{
    const casadi_real** arg = (const casadi_real**) malloc(sizeof(casadi_real*) * (sz_arg > 0 ? sz_arg : 1));
    casadi_real** res = (casadi_real**) malloc(sizeof(casadi_real*) * (sz_res > 0 ? sz_res : 1));
    casadi_int* iw = (casadi_int*) malloc(sizeof(casadi_int) * (sz_iw > 0 ? sz_iw : 1));
    casadi_real* w = (casadi_real*) malloc(sizeof(casadi_real) * (sz_w > 0 ? sz_w : 1));
    casadi_int i;
    #pragma omp for schedule(static)
    for (i = 0; i < n; ++i) {{
{assign}
      {name}(arg, res, iw, w, 0);
    }}
    free(arg); free(res); free(iw); free(w);
  }}
  return 0;
}}
"""


def _batch_driver(fn: ca.Function) -> str:
    """C loop evaluating ``fn`` at n points stored contiguously per point (OpenMP over points)."""
    lines = [f"      arg[{k}] = ins[{k}] + {fn.nnz_in(k)} * i;" for k in range(fn.n_in())]
    lines += [f"      res[{k}] = outs[{k}] + {fn.nnz_out(k)} * i;" for k in range(fn.n_out())]
    return _BATCH_DRIVER.format(name=fn.name(), assign="\n".join(lines))


class _BatchLibrary:
    """A compiled shared library exposing ``<name>_batch`` for each kernel function."""

    def __init__(self, path: Path, functions: list[ca.Function]):
        import ctypes
        self._lib = ctypes.CDLL(str(path))
        self._ct = ctypes
        self.sizes = {fn.name(): ([fn.nnz_in(k) for k in range(fn.n_in())],
                                  [fn.nnz_out(k) for k in range(fn.n_out())]) for fn in functions}
        for fn in functions:
            f = getattr(self._lib, f"{fn.name()}_batch")
            f.restype = ctypes.c_int
            f.argtypes = [ctypes.c_longlong, ctypes.c_void_p, ctypes.c_void_p]

    def __call__(self, name: str, inputs: list[np.ndarray]) -> list[np.ndarray]:
        ct = self._ct
        n_in, n_out = self.sizes[name]
        n = inputs[0].shape[0]
        ins = [np.ascontiguousarray(a, dtype=float).reshape(n, k) for a, k in zip(inputs, n_in)]
        outs = [np.empty((n, k)) for k in n_out]
        pin = (ct.c_void_p * len(ins))(*[a.ctypes.data for a in ins])
        pout = (ct.c_void_p * len(outs))(*[a.ctypes.data for a in outs])
        getattr(self._lib, f"{name}_batch")(n, pin, pout)
        return outs


def _compile(functions: list[ca.Function], tag: str) -> _BatchLibrary | None:
    """Generate C for ``functions`` plus batch drivers, compile (cached by source hash) and load."""
    try:
        with tempfile.TemporaryDirectory() as tmp:
            cg = ca.CodeGenerator(f"k_{tag}.c", {"with_header": False})
            for fn in functions:
                cg.add(fn)
            cwd = os.getcwd()
            os.chdir(tmp)
            try:
                cg.generate()
            finally:
                os.chdir(cwd)
            src = Path(tmp, f"k_{tag}.c").read_text() + "".join(_batch_driver(fn) for fn in functions)
        so = shared_library(src, tag, ["-O2", "-fopenmp"], libraries=["-lm"])
        return _BatchLibrary(so, functions)
    except Exception as exc:  # no compiler, or no writable cache: fall back to the CasADi VM
        log.warning("kernel compilation failed (%s); using the CasADi virtual machine", exc)
        return None


class MaterialKernels:
    """Vectorised kernels for one constitutive model."""

    def __init__(self, model: ConstitutiveModel, compile: bool = True):
        self.model = model
        s = model.symbols()
        ins = [s["F"], s["p"], s["fib"], s["m"]]
        names = ["F", "p", "fib", "m"]
        A = ca.jacobian(s["P"], s["F"])  # (9, 9): A[r, c] = dP_r/dF_c
        dPm = ca.jacobian(s["P"], s["m"])  # (9, k)
        tag = model.key.replace("-", "_")
        fns = [
            ca.Function(f"stress_{tag}", ins, [ca.densify(s["P"]), ca.densify(s["Jm1"]), ca.densify(s["cof"])], names,
                        ["P", "Jm1", "cof"]),
            ca.Function(f"tangent_{tag}", ins, [ca.densify(s["P"]), ca.densify(s["Jm1"]), ca.densify(s["cof"]),
                                                 ca.densify(ca.reshape(A.T, 81, 1))], names,
                        ["P", "Jm1", "cof", "A"]),
            ca.Function(f"fields_{tag}", ins, [ca.densify(ca.reshape(dPm.T, dPm.numel(), 1))], names, ["dPdm"]),
            ca.Function(f"energy_{tag}", ins, [ca.densify(s["psi"])], names, ["psi"]),
        ]
        self.library = _compile(fns, tag) if compile else None
        self.functions = {fn.name(): fn for fn in fns}
        self.compiled = self.library is not None
        self._compile_requested = compile
        self._tag = tag
        self._maps: dict[tuple[str, int], ca.Function] = {}
        self.n_fields = len(model.field_names)
        self._second_library: _BatchLibrary | None = None
        self._second_built = False

    def _lagrangian_function(self) -> ca.Function:
        """phi = G : P_total + mu (J - 1): its (F, p, m) second derivatives (see the module docstring)."""
        s = self.model.symbols()
        G = ca.SX.sym("G", 9)
        mu = ca.SX.sym("mu")
        phi = ca.dot(G, s["P"]) + mu * s["Jm1"]
        z = ca.vertcat(s["F"], s["p"], s["m"])
        H = ca.hessian(phi, z)[0]
        k = self.n_fields
        blocks = [ca.reshape(H[0:9, 0:9].T, 81, 1), H[0:9, 9], ca.reshape(H[0:9, 10:10 + k].T, 9 * k, 1),
                  ca.reshape(H[10:10 + k, 10:10 + k].T, k * k, 1)]
        return ca.Function(f"lagrangian_{self._tag}", [s["F"], s["p"], s["fib"], s["m"], G, mu],
                           [ca.densify(b) for b in blocks], ["F", "p", "fib", "m", "G", "mu"],
                           ["HFF", "HFp", "HFm", "Hmm"])

    def _ensure_second(self) -> None:
        if self._second_built:
            return
        fn = self._lagrangian_function()
        self.functions[fn.name()] = fn
        if self._compile_requested:
            self._second_library = _compile([fn], f"lagrangian_{self._tag}")
        self._second_built = True

    def _call(self, kind: str, F, p, fib, m, *extra):
        n = F.shape[0]
        library = self._second_library if kind == "lagrangian" else self.library
        arrays = [F.reshape(n, 9), p.reshape(n, 1), fib.reshape(n, 9), m.reshape(n, -1)]
        arrays += [a.reshape(n, -1) for a in extra]
        if library is not None:
            return library(f"{kind}_{self._tag}", arrays)
        key = (kind, n)
        fm = self._maps.get(key)
        if fm is None:
            fn = self.functions[f"{kind}_{self._tag}"]
            threads = _threads()
            fm = fn.map(n, "thread", threads) if threads > 1 and n >= 256 else fn.map(n, "serial")
            self._maps = {k: v for k, v in self._maps.items() if k[0] != kind}  # keep one size per kind
            self._maps[key] = fm
        out = fm(*[np.ascontiguousarray(a.T) for a in arrays])
        if not isinstance(out, (list, tuple)):
            out = [out]
        return [o.full().T for o in out]

    def stress(self, F, p, fib, m):
        """F (n,3,3), p (n,), fib (n,9), m (n,k) -> P (n,3,3), J-1 (n,), cof (n,3,3)."""
        P, Jm1, cof = self._call("stress", F, p, fib, m)
        n = F.shape[0]
        return P.reshape(n, 3, 3), Jm1.reshape(n), cof.reshape(n, 3, 3)

    def tangent(self, F, p, fib, m):
        P, Jm1, cof, A = self._call("tangent", F, p, fib, m)
        n = F.shape[0]
        return P.reshape(n, 3, 3), Jm1.reshape(n), cof.reshape(n, 3, 3), A.reshape(n, 3, 3, 3, 3)

    def field_derivatives(self, F, p, fib, m):
        """dP_total/dfields, shape (n, 3, 3, k)."""
        (d,) = self._call("fields", F, p, fib, m)
        n = F.shape[0]
        return d.reshape(n, 3, 3, self.n_fields)

    def energy(self, F, p, fib, m):
        (e,) = self._call("energy", F, p, fib, m)
        return e.reshape(-1)

    def lagrangian_hessian(self, F, p, fib, m, G, mu):
        """Second derivatives of phi = G : P_total(F, p, m) + mu (J - 1) at n points.

        F (n,3,3), p (n,), fib (n,9), m (n,k), G (n,3,3), mu (n,) -> d2phi/dF2 (n,3,3,3,3) [i,J,k,L],
        d2phi/dF dp (n,3,3), d2phi/dF dm (n,3,3,k), d2phi/dm2 (n,k,k).
        """
        self._ensure_second()
        HFF, HFp, HFm, Hmm = self._call("lagrangian", F, p, fib, m, G, mu)
        n, k = F.shape[0], self.n_fields
        return HFF.reshape(n, 3, 3, 3, 3), HFp.reshape(n, 3, 3), HFm.reshape(n, 3, 3, k), Hmm.reshape(n, k, k)


def kernels_for(model: ConstitutiveModel) -> MaterialKernels:
    """Kernels for a model, built once per process."""
    k = _CACHE.get(model.key)
    if k is None:
        k = MaterialKernels(model)
        _CACHE[model.key] = k
    return k
