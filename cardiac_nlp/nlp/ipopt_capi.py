"""IPOPT's C interface (``IpStdCInterface``) called through ctypes: :class:`IpoptCProblem`.

The full-space NLPs hand IPOPT Jacobians and Hessians of millions of nonzeros at every iteration.
``cyipopt.Problem`` copies each returned array into IPOPT's buffer one element at a time through Python
indexing (about 0.4 us per entry): on the shear cube at N = 3 (3.56 M Jacobian and 1.97 M Hessian entries)
that copy was a quarter of the whole solve.  Here the callbacks view IPOPT's buffers as NumPy arrays and
fill them with one vectorised copy, or, for a problem object with ``fills_buffers``, let its ``jacobian``
and ``hessian`` write into them (``out``: no full-size temporary of millions of entries).  Everything else
-- the library (the ``libipopt`` that cyipopt-wheels ships, with MUMPS), the options, the ``problem_obj``
protocol of ``cyipopt.Problem`` (``objective``, ``gradient``, ``constraints``, ``jacobian``,
``jacobianstructure``, ``hessian``, ``hessianstructure``, ``intermediate``) and the ``solve`` result -- is the
same, so a callback object works with either.

Evaluation errors: a callback raising ``cyipopt.CyIpoptEvaluationError`` returns "evaluation failed" to
IPOPT, which then shortens the step; any other exception (``KeyboardInterrupt`` included) stops IPOPT at
once (user stop) and is re-raised by :meth:`IpoptCProblem.solve`.

The library is located as ``$CARDIAC_NLP_LIBIPOPT``, else next to the cyipopt package
(``cyipopt_wheels.libs``, ``cyipopt.libs``), else by the system loader (``libipopt.so``).
"""
from __future__ import annotations

import ctypes
import ctypes.util
import os
from pathlib import Path
from typing import Any

import numpy as np
from cyipopt import CyIpoptEvaluationError

from cardiac_nlp.errors import SolverError

_c_int = ctypes.c_int  # ipindex of the bundled IPOPT (32-bit)
_c_double_p = ctypes.POINTER(ctypes.c_double)
_c_int_p = ctypes.POINTER(ctypes.c_int)
_c_bool = ctypes.c_bool  # IPOPT >= 3.14 callbacks return C99 bool

_EVAL_F = ctypes.CFUNCTYPE(_c_bool, _c_int, _c_double_p, _c_bool, _c_double_p, ctypes.c_void_p)
_EVAL_GRAD_F = ctypes.CFUNCTYPE(_c_bool, _c_int, _c_double_p, _c_bool, _c_double_p, ctypes.c_void_p)
_EVAL_G = ctypes.CFUNCTYPE(_c_bool, _c_int, _c_double_p, _c_bool, _c_int, _c_double_p, ctypes.c_void_p)
_EVAL_JAC_G = ctypes.CFUNCTYPE(_c_bool, _c_int, _c_double_p, _c_bool, _c_int, _c_int, _c_int_p, _c_int_p,
                               _c_double_p, ctypes.c_void_p)
_EVAL_H = ctypes.CFUNCTYPE(_c_bool, _c_int, _c_double_p, _c_bool, ctypes.c_double, _c_int, _c_double_p,
                           _c_bool, _c_int, _c_int_p, _c_int_p, _c_double_p, ctypes.c_void_p)
_INTERMEDIATE = ctypes.CFUNCTYPE(_c_bool, _c_int, _c_int, ctypes.c_double, ctypes.c_double, ctypes.c_double,
                                 ctypes.c_double, ctypes.c_double, ctypes.c_double, ctypes.c_double,
                                 ctypes.c_double, _c_int, ctypes.c_void_p)

#: IPOPT's ApplicationReturnStatus, with the messages cyipopt reports
STATUS_MESSAGES = {
    0: "Algorithm terminated successfully at a locally optimal point, satisfying the convergence tolerances "
       "(can be specified by options).",
    1: "Algorithm stopped at a point that was converged, not to \"desired\" tolerances, but to \"acceptable\" "
       "tolerances (see the acceptable-... options).",
    2: "Algorithm converged to a point of local infeasibility. Problem may be infeasible.",
    3: "Algorithm proceeds with very little progress.",
    4: "It seems that the iterates diverge.",
    5: "The user call-back function intermediate_callback (see Section 3.3.4 in the documentation) requested "
       "a premature termination of the optimization.",
    6: "Feasible point for square problem found.",
    -1: "Maximum number of iterations exceeded (can be specified by an option).",
    -2: "Restoration phase failed, algorithm doesn't know how to proceed.",
    -3: "An unrecoverable error occurred while Ipopt tried to compute the search direction.",
    -4: "Maximum CPU time exceeded.",
    -5: "Maximum wall time exceeded.",
    -10: "Problem has too few degrees of freedom.",
    -11: "Problem has inconsistent variable bounds or constraint sides.",
    -12: "Invalid option encountered.",
    -13: "Algorithm received an invalid number (such as NaN or Inf) from the NLP; see also option "
         "check_derivatives_for_nan_inf.",
    -100: "Some uncaught Ipopt exception encountered.",
    -101: "Unknown Exception caught in Ipopt.",
    -102: "Not enough memory.",
    -199: "Unknown Error caught in Ipopt.",
}

_LIB = None


def _candidates() -> list[str]:
    env = os.environ.get("CARDIAC_NLP_LIBIPOPT")
    if env:
        return [env]
    import cyipopt
    site = Path(cyipopt.__file__).resolve().parents[1]
    found: list[str] = []
    for folder in ("cyipopt_wheels.libs", "cyipopt.libs"):
        found += sorted(str(p) for p in (site / folder).glob("libipopt*.so*"))
    name = ctypes.util.find_library("ipopt")
    if name:
        found.append(name)
    return found


def library() -> ctypes.CDLL:
    """The IPOPT shared library with the C-interface prototypes set."""
    global _LIB
    if _LIB is None:
        lib, tried = None, _candidates()
        for path in tried:
            try:
                lib = ctypes.CDLL(path)
                break
            except OSError:
                continue
        if lib is None:
            raise SolverError("IPOPT's shared library was not found (looked for "
                              f"{', '.join(tried) or 'libipopt'}); install cyipopt-wheels or set "
                              "CARDIAC_NLP_LIBIPOPT to the path of libipopt.so")
        lib.CreateIpoptProblem.restype = ctypes.c_void_p
        lib.CreateIpoptProblem.argtypes = [_c_int, _c_double_p, _c_double_p, _c_int, _c_double_p, _c_double_p,
                                           _c_int, _c_int, _c_int, _EVAL_F, _EVAL_G, _EVAL_GRAD_F, _EVAL_JAC_G,
                                           _EVAL_H]
        lib.FreeIpoptProblem.restype = None
        lib.FreeIpoptProblem.argtypes = [ctypes.c_void_p]
        for name, kind in (("AddIpoptStrOption", ctypes.c_char_p), ("AddIpoptNumOption", ctypes.c_double),
                           ("AddIpoptIntOption", _c_int)):
            fn = getattr(lib, name)
            fn.restype = _c_bool
            fn.argtypes = [ctypes.c_void_p, ctypes.c_char_p, kind]
        lib.SetIntermediateCallback.restype = _c_bool
        lib.SetIntermediateCallback.argtypes = [ctypes.c_void_p, _INTERMEDIATE]
        lib.IpoptSolve.restype = ctypes.c_int
        lib.IpoptSolve.argtypes = [ctypes.c_void_p] + [_c_double_p] * 6 + [ctypes.c_void_p]
        lib.GetIpoptCurrentIterate.restype = _c_bool
        lib.GetIpoptCurrentIterate.argtypes = [ctypes.c_void_p, _c_bool, _c_int, _c_double_p, _c_double_p,
                                               _c_double_p, _c_int, _c_double_p, _c_double_p]
        _LIB = lib
    return _LIB


def _ptr(a: np.ndarray):
    return a.ctypes.data_as(_c_double_p)


class IpoptCProblem:
    """``cyipopt.Problem``'s interface on IPOPT's C API (module docstring).

    ``problem_obj`` provides the callbacks; ``lb``/``ub``/``cl``/``cu`` the variable and constraint bounds
    (|bound| >= 1e19: none).  :meth:`add_option` takes IPOPT options by their type (an integer also for a
    numeric option), :meth:`solve` returns ``(x, info)`` with cyipopt's ``info`` keys (``x, g, obj_val,
    mult_g, mult_x_L, mult_x_U, status, status_msg``).
    """

    def __init__(self, n: int, m: int, problem_obj: Any, lb, ub, cl=(), cu=()):
        self.n, self.m, self.obj = int(n), int(m), problem_obj
        self.lb, self.ub = (np.ascontiguousarray(v, dtype=float).reshape(self.n) for v in (lb, ub))
        self.cl, self.cu = (np.ascontiguousarray(v, dtype=float).reshape(self.m) for v in (cl, cu))
        self.options: list[tuple[str, Any]] = []
        self._error: BaseException | None = None
        self._handle = None  # IPOPT's problem while solve() runs
        # structures are checked here and fetched again when IPOPT asks for them: not held during the solve
        # (the ones fetched here wait for IPOPT's first request, which takes them)
        self._has_hessian = hasattr(problem_obj, "hessian") and hasattr(problem_obj, "hessianstructure")
        # ``jacobian(x, out)`` and ``hessian(x, lagrange, obj_factor, out)`` fill IPOPT's buffer ``out``
        self._fills = bool(getattr(problem_obj, "fills_buffers", False))
        self._pending = {"jacobian": self._structure("jacobian")}
        if self._has_hessian:
            self._pending["hessian"] = self._structure("hessian")
        self._nnz_jac = self._pending["jacobian"][0].size
        self._nnz_hess = self._pending["hessian"][0].size if self._has_hessian else 0

    def _structure(self, what: str) -> tuple[np.ndarray, np.ndarray]:
        """The problem's (rows, cols) of ``what`` ("jacobian" or "hessian") as int32, checked."""
        if what == "jacobian":
            if not self.m:
                return (np.zeros(0, np.int32),) * 2
            r, c = (np.asarray(v, dtype=np.int32).ravel() for v in self.obj.jacobianstructure())
            if r.shape != c.shape:
                raise SolverError("jacobianstructure returned rows and columns of different lengths")
        else:
            r, c = (np.asarray(v, dtype=np.int32).ravel() for v in self.obj.hessianstructure())
            if r.shape != c.shape or not np.all(r >= c):
                raise SolverError("hessianstructure must give matching rows and columns of the lower triangle")
        return r, c

    def add_option(self, key: str, value) -> None:
        self.options.append((key, value))

    def close(self) -> None:
        """Nothing to free between solves (``cyipopt.Problem.close`` counterpart)."""

    def get_current_iterate(self, scaled: bool = False) -> dict | None:
        """The iterate during an ``intermediate`` callback, with cyipopt's keys (``x``, ``mult_x_L``,
        ``mult_x_U``, ``g``, ``mult_g``); None if IPOPT cannot give it."""
        if self._handle is None:
            raise RuntimeError("get_current_iterate can only be called during solve, e.g. in intermediate")
        out = {"x": np.zeros(self.n), "mult_x_L": np.zeros(self.n), "mult_x_U": np.zeros(self.n),
               "g": np.zeros(self.m), "mult_g": np.zeros(self.m)}
        ok = library().GetIpoptCurrentIterate(self._handle, bool(scaled), self.n, _ptr(out["x"]),
                                              _ptr(out["mult_x_L"]), _ptr(out["mult_x_U"]), self.m,
                                              _ptr(out["g"]), _ptr(out["mult_g"]))
        return out if ok else None

    # -- callbacks: views of IPOPT's buffers, one vectorised copy each ------------------------------------
    def _guard(self, fn):
        """Run ``fn``; an evaluation error is a failed evaluation, any other exception stops IPOPT."""
        if self._error is not None:
            return False
        try:
            return bool(fn())
        except CyIpoptEvaluationError:
            return False
        except BaseException as exc:  # re-raised by solve()
            self._error = exc
            return False

    def _x(self, n, x):
        return np.ctypeslib.as_array(x, shape=(n,)).copy()

    def _eval_f(self, n, x, new_x, obj, _):
        def run():
            obj[0] = float(self.obj.objective(self._x(n, x)))
            return True
        return self._guard(run)

    def _eval_grad_f(self, n, x, new_x, grad, _):
        def run():
            np.ctypeslib.as_array(grad, shape=(n,))[:] = np.asarray(self.obj.gradient(self._x(n, x)), float).ravel()
            return True
        return self._guard(run)

    def _eval_g(self, n, x, new_x, m, g, _):
        def run():
            if m:
                np.ctypeslib.as_array(g, shape=(m,))[:] = np.asarray(self.obj.constraints(self._x(n, x)),
                                                                      float).ravel()
            return True
        return self._guard(run)

    def _sparse(self, nele, rows, cols, values, evaluate, what: str) -> bool:
        """Fill IPOPT's structure (``values`` NULL) or values buffer of a sparse callback; a problem object
        with ``fills_buffers`` writes the values into IPOPT's buffer itself (``out``)."""
        if nele == 0:
            return True
        if not values:
            r, c = self._pending.pop(what, None) or self._structure(what)
            if r.size != nele:
                raise SolverError(f"the {what} structure changed size ({r.size} entries for {nele})")
            np.ctypeslib.as_array(rows, shape=(nele,))[:] = r
            np.ctypeslib.as_array(cols, shape=(nele,))[:] = c
            return True
        buffer = np.ctypeslib.as_array(values, shape=(nele,))
        vals = evaluate(buffer) if self._fills else evaluate()
        if vals is buffer:
            return True
        vals = np.asarray(vals, float).ravel()
        if vals.size != nele:
            raise SolverError(f"{what} returned {vals.size} values for {nele} structural nonzeros")
        buffer[:] = vals
        return True

    def _eval_jac_g(self, n, x, new_x, m, nele, rows, cols, values, _):
        def evaluate(*out):
            return self.obj.jacobian(self._x(n, x), *out)

        return self._guard(lambda: self._sparse(nele, rows, cols, values, evaluate, "jacobian"))

    def _eval_h(self, n, x, new_x, obj_factor, m, lam, new_lam, nele, rows, cols, values, _):
        def evaluate(*out):
            mult = np.ctypeslib.as_array(lam, shape=(m,)).copy() if m else np.zeros(0)
            return self.obj.hessian(self._x(n, x), mult, float(obj_factor), *out)

        if not self._has_hessian:
            return False
        return self._guard(lambda: self._sparse(nele, rows, cols, values, evaluate, "hessian"))

    def _intermediate(self, alg_mod, iter_count, obj_value, inf_pr, inf_du, mu, d_norm, reg, alpha_du,
                      alpha_pr, ls_trials, _):
        fn = getattr(self.obj, "intermediate", None)
        if fn is None:
            return self._error is None

        def run():
            out = fn(alg_mod, iter_count, obj_value, inf_pr, inf_du, mu, d_norm, reg, alpha_du, alpha_pr,
                     ls_trials)
            return True if out is None else out
        return self._guard(run)

    def solve(self, x0, lagrange=(), zl=(), zu=()) -> tuple[np.ndarray, dict]:
        lib = library()
        callbacks = (_EVAL_F(self._eval_f), _EVAL_G(self._eval_g), _EVAL_GRAD_F(self._eval_grad_f),
                     _EVAL_JAC_G(self._eval_jac_g), _EVAL_H(self._eval_h))
        intermediate = _INTERMEDIATE(self._intermediate)  # kept alive until IpoptSolve returns
        handle = lib.CreateIpoptProblem(self.n, _ptr(self.lb), _ptr(self.ub), self.m, _ptr(self.cl),
                                        _ptr(self.cu), self._nnz_jac, self._nnz_hess, 0, *callbacks)
        if not handle:
            raise SolverError("IPOPT rejected the problem (inconsistent sizes or bounds)")
        try:
            for key, value in self.options:
                if isinstance(value, str):
                    ok = lib.AddIpoptStrOption(handle, key.encode(), value.encode())
                elif isinstance(value, (int, np.integer)) and not isinstance(value, bool):
                    # an integer for a numeric option (e.g. constr_mult_init_max = 0) is taken as a number
                    ok = (lib.AddIpoptIntOption(handle, key.encode(), int(value))
                          or lib.AddIpoptNumOption(handle, key.encode(), float(value)))
                else:
                    ok = lib.AddIpoptNumOption(handle, key.encode(), float(value))
                if not ok:
                    raise SolverError(f"IPOPT rejected the option {key} = {value!r}")
            lib.SetIntermediateCallback(handle, intermediate)
            x = np.array(x0, dtype=float).reshape(self.n)
            g = np.zeros(self.m)
            obj = np.zeros(1)
            mult_g = _start(lagrange, self.m)
            mult_l, mult_u = _start(zl, self.n), _start(zu, self.n)
            self._error = None
            self._handle = handle
            status = lib.IpoptSolve(handle, _ptr(x), _ptr(g), _ptr(obj), _ptr(mult_g), _ptr(mult_l),
                                    _ptr(mult_u), None)
        finally:
            self._handle = None
            lib.FreeIpoptProblem(handle)
        if self._error is not None:
            error, self._error = self._error, None
            raise error
        info = {"x": x, "g": g, "obj_val": float(obj[0]), "mult_g": mult_g, "mult_x_L": mult_l,
                "mult_x_U": mult_u, "status": int(status),
                "status_msg": STATUS_MESSAGES.get(int(status), f"IPOPT status {status}")}
        return x, info


def _start(values, size: int) -> np.ndarray:
    a = np.asarray(values, dtype=float).ravel()
    return a.copy() if a.size == size else np.zeros(size)
