"""The reduced-space drivers: IPOPT with our own callbacks, and SciPy's SLSQP.

IPOPT is called through its C interface (:class:`~cardiac_nlp.nlp.ipopt_capi.IpoptCProblem`, the same
library and callback protocol as ``cyipopt.Problem``), which copies a dense Gauss-Newton matrix (3.56 M
entries for one gamma per vertex of the medium ventricle) into IPOPT's buffer in one vectorised copy instead
of element by element (1.4 s per Hessian through cyipopt).

Both minimise f(x) = J(m(x)) for any :class:`~cardiac_nlp.nlp.reduced.ReducedFunctional` -- eight shear
parameters or a field of 10^4 vertex values -- over the optimiser's variables x of a
:class:`~cardiac_nlp.nlp.controls.Scaling` subject to the controls' bounds, and return a
:class:`~cardiac_nlp.nlp.result.FitResult` in physical units.

IPOPT (:func:`minimize_ipopt`)
------------------------------
* ``hessian="limited-memory"`` (default): IPOPT's L-BFGS; objective and gradient callbacks only, memory
  O(n) (no n x n matrix is ever formed).
* ``hessian="gauss-newton"``: IPOPT's exact-Hessian mode with the functional's Gauss-Newton matrix
  D G D (D = dm/dx) as the Lagrangian Hessian: dense lower triangle, or the functional's fixed sparsity
  pattern (:meth:`~cardiac_nlp.nlp.reduced.ReducedFunctional.gauss_newton_pattern`).  It comes with the
  adjoint Jacobians of a least-squares misfit and converges quadratically on zero-residual problems.
* ``hessian="exact"``: the Hessian assembled from n Hessian-vector products (functionals that give
  :meth:`~cardiac_nlp.nlp.reduced.ReducedFunctional.hessp`; small n only).
* A :class:`~cardiac_nlp.errors.ConvergenceError` of the forward model in the objective callback becomes
  ``cyipopt.CyIpoptEvaluationError``: IPOPT cuts the step and tries a shorter one.  The start itself must
  be solvable (the error propagates).
* The objective is scaled by 1 / f(x0) (``obj_scaling_factor``), so ``tol`` is relative to the initial
  misfit -- unless f(x0) <= :data:`ZERO_OBJECTIVE`: a start at a zero-residual minimum (clean synthetic
  data, started at the truth), whose rounding-level gradient that scaling would blow up into a search
  IPOPT cannot finish; ``options`` are passed verbatim to IPOPT and win over :data:`IPOPT_DEFAULTS`.
* The start is moved into the bounds as IPOPT's initialisation would move it (:func:`interior_start`), so the
  evaluation that sets the objective scaling is IPOPT's first point (one forward solve and one adjoint
  fewer per fit: a factorisation of the medium ventricle per contraction point).
* A functional with ``max_trial_step`` (the largest change of any control from IPOPT's iterate to a trial
  point) has longer trial points rejected before they are evaluated, as an evaluation error: IPOPT halves
  the step, at no cost.  The contraction fits use it because a homotopy's cost grows with the step: the
  interior-point barrier sends the first Gauss-Newton steps from gamma = 0 to changes of 0.36 at a vertex,
  at 44-60 s each, with the misfit rising (medium ventricle, clean point 4, two fits side by side: 18
  iterations and 374 s without the limit, 17 and 236 s with 0.1, 22 and 289 s with 0.05; the same gamma_err
  0.0052).  The count is ``counts["step_rejections"]``.
* ``objective_change_tol``: an absolute change of the objective between iterations that makes an iterate
  acceptable (the thesis's stopping rule for the gamma fits), converted to IPOPT's scaled objective.
* ``history``: one entry per IPOPT iteration (from the ``intermediate`` callback), with the iterate's
  controls when there are at most :data:`HISTORY_MAX_CONTROLS` of them.

Measured on the shear fits (``scripts/shear_optimizer_comparison.py``, packaged Dokos data; mean objective
evaluations to the common minimum):

=====================================  =========  =========  ===============================
setting                                log m      m / m_ref  m
=====================================  =========  =========  ===============================
homogeneous, G=40, 5 starts: IPOPT GN   19.4       15.8       12.2
homogeneous: IPOPT L-BFGS               97.2       110.2      53.2
homogeneous: SLSQP                      128.8      189.2 (2 of 5 stuck)  127.0 (1 not converged)
FE N=1, G=10, from ho2009: IPOPT GN     14         11         10
FE N=1: IPOPT L-BFGS                    49         55         54
FE N=1: SLSQP                           56         58         61
FE N=1, 4 random starts: IPOPT GN       18.0       14.2       14.5
=====================================  =========  =========  ===============================

So the Gauss-Newton Hessian needs 3-7x fewer (expensive, FE) evaluations than L-BFGS or SLSQP; the scaling
matters little for IPOPT-GN (log costs ~25 % more trial points but its relative steps keep the FE Newton
solves easy), while SLSQP is only reliable in log variables.  Defaults from that study: ``mu_strategy``
adaptive, no NLP scaling, L-BFGS with 50 updates (``limited_memory_max_history``; IPOPT's default 6 needed
~5x more evaluations).

SLSQP (:func:`minimize_slsqp`)
------------------------------
``scipy.optimize.minimize(method="SLSQP")`` with bounds, as in the thesis, on f / f(x0) with ``ftol``
1e-15 (1e-12 stopped zero-residual fits at 6e-5 relative).  SLSQP cannot recover from a failed evaluation,
so a ConvergenceError becomes a large objective (100 f(x0) + 1) with a zero gradient, which makes its line
search back off; if it ends on such a point the best evaluated point is returned.
"""
from __future__ import annotations

import logging
import math
import time
from typing import Any, Mapping

import numpy as np
import scipy.sparse as sp

from ..errors import ConvergenceError, InputError
from .controls import Scaling, as_scaling
from .ipopt_capi import IpoptCProblem
from .reduced import ReducedFunctional
from .result import FitResult

log = logging.getLogger(__name__)

HESSIANS = ("limited-memory", "gauss-newton", "exact")
GRADIENTS = ("adjoint", "fd")
METHODS = ("ipopt", "slsqp")

#: IPOPT defaults of every reduced fit (overridden by ``options``).
IPOPT_DEFAULTS: dict[str, Any] = {"tol": 1e-8, "acceptable_tol": 1e-6, "acceptable_iter": 3, "max_iter": 200,
                                  "print_level": 0, "sb": "yes", "mu_strategy": "adaptive",
                                  "nlp_scaling_method": "none", "limited_memory_max_history": 50}
#: SLSQP defaults (on f / f(x0)).
SLSQP_DEFAULTS: dict[str, Any] = {"maxiter": 200, "ftol": 1e-15}
#: history entries carry the iterate's controls up to this many controls
HISTORY_MAX_CONTROLS = 64
#: a start misfit at or below this is a zero-residual minimum: the objective is not scaled by 1 / f(x0).  A
#: residual norm of 1e-8 is far below any measurement's precision, and far above the rounding of the forward
#: solves (clean ventricle data at the true a, a_f: f = 1e-20 with Newton stopped at 1e-5 mN, 5e-28 at 1e-9)
ZERO_OBJECTIVE = 1e-16
#: largest n for which ``hessian="exact"`` assembles the Hessian from n Hessian-vector products
HESSP_MAX_CONTROLS = 200


def fd_gradient(rf: ReducedFunctional, m, rel_step: float = 1e-6, scheme: str = "forward") -> np.ndarray:
    """Finite-difference dJ/dm (n or 2n extra evaluations; for comparisons with the adjoint)."""
    m = np.asarray(m, float)
    f0 = rf(m) if scheme == "forward" else None
    g = np.zeros(m.size)
    for k in range(m.size):
        h = rel_step * max(abs(m[k]), 1e-8)
        mp = m.copy()
        mp[k] += h
        if scheme == "central":
            mm = m.copy()
            mm[k] -= h
            g[k] = (rf(mp) - rf(mm)) / (2 * h)
        else:
            g[k] = (rf(mp) - f0) / h
    return g


class _Objective:
    """f(x) = J(m(x)) on the optimiser's variables, with its derivatives and the best point seen.

    With finite-difference gradients the functional's ``eager_gradient`` is off until :meth:`close`.
    """

    def __init__(self, rf: ReducedFunctional, scaling: Scaling, gradient: str, fd_step: float):
        if gradient not in GRADIENTS:
            raise InputError(f"unknown gradient '{gradient}'", field="gradient", fix="use adjoint or fd")
        self.rf = rf
        self._eager = rf.eager_gradient
        if gradient == "fd":
            rf.eager_gradient = False
        self.scaling = scaling
        self.gradient_kind = gradient
        self.fd_step = fd_step
        self.best = (math.inf, None)

    def close(self) -> None:
        self.rf.eager_gradient = self._eager

    def f(self, x) -> float:
        x = np.asarray(x, float)
        v = self.rf(self.scaling.to_m(x))
        if v < self.best[0]:
            self.best = (v, x.copy())
        return v

    def g(self, x) -> np.ndarray:
        x = np.asarray(x, float)
        m = self.scaling.to_m(x)
        if self.gradient_kind == "fd":
            return fd_gradient(self.rf, m, self.fd_step) * self.scaling.dm_dx(x)
        return self.rf.gradient(m) * self.scaling.dm_dx(x)

    def gauss_newton(self, x):
        x = np.asarray(x, float)
        G = self.rf.gauss_newton(self.scaling.to_m(x))
        d = self.scaling.dm_dx(x)
        if sp.issparse(G):
            D = sp.diags(d)
            return (D @ G @ D).tocsr()
        return d[:, None] * np.asarray(G, float) * d[None, :]

    def hessian(self, x) -> np.ndarray:
        """Exact Hessian in x from n Hessian-vector products: D H D + diag(g_m * d2m/dx2)."""
        x = np.asarray(x, float)
        m = self.scaling.to_m(x)
        d = self.scaling.dm_dx(x)
        n = x.size
        H = np.column_stack([self.rf.hessp(m, d * e) for e in np.eye(n)]) * d[:, None]
        H = 0.5 * (H + H.T)
        if self.scaling.kind == "log":  # d2m/dx2 = m
            H += np.diag(self.rf.gradient(m) * m)
        return H


class _IpoptCallbacks:
    """cyipopt problem object of a bound-constrained reduced problem (no general constraints)."""

    def __init__(self, obj: _Objective, hessian: str, pattern):
        self.obj = obj
        self.hessian_mode = hessian
        self.rows, self.cols = pattern if pattern is not None else (np.zeros(0, int), np.zeros(0, int))
        self.history: list[dict] = []
        self.iterations = 0
        self.problem = None
        self.max_step = obj.rf.max_trial_step
        self.iterate: np.ndarray | None = None  # controls of IPOPT's current iterate (with a trial-step limit)
        self.step_rejections = 0

    def objective(self, x):
        import cyipopt
        if self.max_step is not None and self.iterate is not None:
            step = float(np.max(np.abs(self.obj.scaling.to_m(np.asarray(x, float)) - self.iterate), initial=0.0))
            if step > self.max_step:
                self.step_rejections += 1
                raise cyipopt.CyIpoptEvaluationError(f"trial step {step:.3g} beyond {self.max_step:.3g}")
        try:
            return self.obj.f(x)
        except ConvergenceError as exc:
            log.debug("forward solve failed: %s", exc)
            raise cyipopt.CyIpoptEvaluationError(str(exc)) from exc

    def gradient(self, x):
        import cyipopt
        try:
            return self.obj.g(x)
        except ConvergenceError as exc:
            raise cyipopt.CyIpoptEvaluationError(str(exc)) from exc

    def constraints(self, x):
        return np.zeros(0)

    def jacobian(self, x):
        return np.zeros(0)

    def jacobianstructure(self):
        return np.zeros(0, dtype=int), np.zeros(0, dtype=int)

    def hessianstructure(self):
        return self.rows, self.cols

    def hessian(self, x, lagrange, obj_factor):
        import cyipopt
        try:
            H = self.obj.gauss_newton(x) if self.hessian_mode == "gauss-newton" else self.obj.hessian(x)
        except ConvergenceError as exc:
            raise cyipopt.CyIpoptEvaluationError(str(exc)) from exc
        if sp.issparse(H):
            values = np.asarray(H.tocsr()[self.rows, self.cols], float).ravel()
        else:
            values = H[self.rows, self.cols]
        return obj_factor * values

    def intermediate(self, alg_mod, iter_count, obj_value, inf_pr, inf_du, mu, d_norm, regularization_size,
                     alpha_du, alpha_pr, ls_trials):
        self.iterations = int(iter_count)
        entry = {"iter": int(iter_count), "objective": float(obj_value), "inf_du": float(inf_du), "mu": float(mu),
                 "d_norm": float(d_norm), "alpha_pr": float(alpha_pr), "ls_trials": int(ls_trials),
                 "restoration": bool(alg_mod)}
        controls = self.obj.rf.controls
        keep = controls.n <= HISTORY_MAX_CONTROLS
        if self.problem is not None and (keep or self.max_step is not None):
            try:
                it = self.problem.get_current_iterate(scaled=False)
            except Exception:  # pragma: no cover - an IPOPT without iterate access
                it = None
            if it is not None:
                m = self.obj.scaling.to_m(it["x"])
                if self.max_step is not None:
                    self.iterate = None if alg_mod else m  # no limit in the restoration phase
                if keep:
                    entry["params"] = controls.split(m)
        self.history.append(entry)
        return True


def _hessian_pattern(rf: ReducedFunctional, hessian: str):
    n = rf.n_controls
    if hessian == "limited-memory":
        return None
    if hessian == "gauss-newton":
        if not rf.supports_gauss_newton:
            raise InputError(f"{type(rf).__name__} gives no Gauss-Newton matrix", field="hessian",
                             fix="use limited-memory")
        pattern = rf.gauss_newton_pattern()
        if pattern is not None:
            rows, cols = (np.asarray(a, int) for a in pattern)
            lower = rows >= cols
            return rows[lower], cols[lower]
    else:
        if not rf.supports_hessp:
            raise InputError(f"{type(rf).__name__} gives no Hessian-vector products", field="hessian",
                             fix="use gauss-newton or limited-memory")
        if n > HESSP_MAX_CONTROLS:
            raise InputError(f"the exact Hessian of {n} controls would take {n} Hessian-vector products "
                             "per iteration", field="hessian", fix="use gauss-newton or limited-memory")
    return np.tril_indices(n)


def _stats(rf: ReducedFunctional) -> dict:
    return {k: v for k, v in dict(getattr(rf, "stats", {}) or {}).items() if isinstance(v, (int, float))}


def _start(rf: ReducedFunctional, m0, scaling, reference):
    m0 = rf.controls.clip(rf.controls.join(m0))
    sc = as_scaling(scaling, reference)
    lo, hi = sc.bounds_x(rf.controls.lower, rf.controls.upper)
    return m0, sc, sc.to_x(m0), lo, hi


def _finish(rf: ReducedFunctional, obj: _Objective, x: np.ndarray, started: float, stats0: dict, *,
            status, message, success, iterations, history, z_lower, z_upper, optimizer, settings) -> FitResult:
    controls = rf.controls
    m = obj.scaling.to_m(x)
    try:
        ev = rf.evaluate(m, gradient=False)
        value, report = float(ev.value), dict(ev.report)
    except ConvergenceError:
        value, report = math.nan, {}
    stats = _stats(rf)
    delta = {k: stats[k] - stats0.get(k, 0) for k in stats}
    counts = {"n_variables": controls.n, "n_constraints": 0, "failed_evaluations": rf.failures,
              "linear_solves": int(delta.get("newton_iterations", 0) + delta.get("adjoint_solves", 0)),
              "model": delta}
    return FitResult(params=controls.split(m), objective=value, status=status, message=message, success=success,
                     iterations=iterations, evaluations=rf.evaluations,
                     gradient_evaluations=rf.gradient_evaluations, wall_s=time.perf_counter() - started,
                     multipliers={"lower": controls.split(z_lower), "upper": controls.split(z_upper)},
                     active_bounds=controls.active_bounds(m), history=history, space="reduced",
                     optimizer=optimizer, report=report, counts=counts, settings=settings)


def minimize_ipopt(rf: ReducedFunctional, m0, *, hessian: str = "limited-memory", scaling="log",
                   reference=None, gradient: str = "adjoint", fd_step: float = 1e-6,
                   options: Mapping[str, Any] | None = None,
                   objective_change_tol: float | None = None,
                   multipliers: Mapping[str, Any] | None = None) -> FitResult:
    """Minimise ``rf`` with IPOPT from the physical start ``m0`` (see the module docstring).

    ``scaling``: ``log`` | ``ref`` (with ``reference`` magnitudes) | ``none`` or a
    :class:`~cardiac_nlp.nlp.controls.Scaling`; ``gradient="fd"`` replaces the adjoint by finite
    differences (comparisons only).  ``objective_change_tol``: a change of the objective (in its own units,
    not scaled by 1 / f(x0)) between iterations below which an iterate is acceptable (IPOPT's
    ``acceptable_obj_change_tol`` in the scaled objective; the fit ends after ``acceptable_iter`` of them).
    ``multipliers``: bound multipliers ``{"lower": ..., "upper": ...}`` (``FitResult.multipliers`` of an earlier
    fit of the same controls) for a warm start: IPOPT starts from them (``warm_start_init_point``) with its
    pushes off the bounds as small as ``bound_push`` and ``bound_frac``, so that a start at or near an
    optimum stays there instead of being moved into the interior by a fresh barrier.  The objective is scaled
    by 1 / f(x0) unless ``options`` gives ``obj_scaling_factor``: a warm start near an optimum should pass the
    earlier fit's (its ``settings["ipopt_options"]``), or IPOPT's scaled stopping tests become stricter by
    f(x0_earlier) / f(x0).
    """
    if hessian not in HESSIANS:
        raise InputError(f"unknown hessian '{hessian}'", field="hessian", fix=f"use {', '.join(HESSIANS)}")
    started = time.perf_counter()
    rf.reset_counters()
    stats0 = _stats(rf)
    pattern = _hessian_pattern(rf, hessian)
    m0, sc, x0, lo, hi = _start(rf, m0, scaling, reference)
    obj = _Objective(rf, sc, gradient, fd_step)
    if multipliers is not None:  # in the controls' units; _solve_ipopt converts them to IPOPT's
        multipliers = (rf.controls.join(multipliers["lower"]), rf.controls.join(multipliers["upper"]))
    try:
        return _solve_ipopt(rf, obj, x0, lo, hi, hessian, pattern, options, started, stats0, objective_change_tol,
                            multipliers)
    finally:
        obj.close()


def interior_start(x0, lo, hi, options: Mapping[str, Any] | None = None) -> np.ndarray:
    """x0 moved into the bounds as IPOPT's initialisation would move it (``bound_push``, ``bound_frac``),
    with a 1 % margin so that IPOPT keeps it: the start evaluated before the solve (the objective scaling
    1 / f(x0)) is then IPOPT's first point, and its forward solve and adjoint are not repeated."""
    opts = {**IPOPT_DEFAULTS, **dict(options or {})}
    push, frac = float(opts.get("bound_push", 0.01)), float(opts.get("bound_frac", 0.01))
    x = np.array(x0, float)
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    low, high = np.isfinite(lo), np.isfinite(hi)
    width = np.full(x.shape, np.inf)
    both = low & high
    width[both] = hi[both] - lo[both]
    for side, bound, sign in ((low, lo, 1.0), (high, hi, -1.0)):
        b = bound[side]
        inner = b + sign * 1.01 * np.minimum(push * np.maximum(1.0, np.abs(b)), frac * width[side])
        x[side] = np.maximum(x[side], inner) if sign > 0 else np.minimum(x[side], inner)
    return x


#: IPOPT's pushes of a warm start's multipliers off zero (``warm_start_mult_bound_push``)
WARM_START_MULT_PUSH = 1e-9


def _solve_ipopt(rf, obj, x0, lo, hi, hessian, pattern, options, started, stats0,
                 objective_change_tol=None, multipliers=None) -> FitResult:
    sc = obj.scaling
    x0 = interior_start(x0, lo, hi, options)
    f0 = obj.f(x0)  # the start must be solvable: a ConvergenceError here propagates
    cb = _IpoptCallbacks(obj, hessian, pattern)
    problem = IpoptCProblem(n=rf.n_controls, m=0, problem_obj=cb, lb=np.where(np.isfinite(lo), lo, -1e20),
                            ub=np.where(np.isfinite(hi), hi, 1e20), cl=np.zeros(0), cu=np.zeros(0))
    cb.problem = problem
    opts = dict(IPOPT_DEFAULTS)
    opts["obj_scaling_factor"] = 1.0 / f0 if f0 > ZERO_OBJECTIVE else 1.0
    if hessian == "limited-memory":
        opts["hessian_approximation"] = "limited-memory"
    user = dict(options or {})
    if multipliers is not None:
        opts.update({"warm_start_init_point": "yes", "warm_start_mult_bound_push": WARM_START_MULT_PUSH,
                     "warm_start_bound_push": float(user.get("bound_push", 0.01)),
                     "warm_start_bound_frac": float(user.get("bound_frac", 0.01))})
    opts.update(user)
    if objective_change_tol is not None and "acceptable_obj_change_tol" not in user:
        opts["acceptable_obj_change_tol"] = float(objective_change_tol) * opts["obj_scaling_factor"]
    for k, v in opts.items():
        problem.add_option(k, v)
    if multipliers is not None:  # dm/dx at the (pushed) start turns multipliers in m into multipliers in x
        d = sc.dm_dx(x0)
        zl, zu = multipliers[0] * d, multipliers[1] * d
    else:
        zl, zu = (), ()
    x, info = problem.solve(x0, zl=zl, zu=zu)
    problem.close()
    status = int(info["status"])
    msg = info["status_msg"].decode() if isinstance(info["status_msg"], bytes) else str(info["status_msg"])
    x = np.asarray(x, float)
    if not np.all(np.isfinite(x)) and obj.best[1] is not None:
        x = obj.best[1]
    d = sc.dm_dx(x)
    name = {"limited-memory": "ipopt-lbfgs", "gauss-newton": "ipopt-gauss-newton", "exact": "ipopt-exact"}[hessian]
    settings = {"scaling": sc.kind, "gradient": obj.gradient_kind, "hessian": hessian,
                "ipopt_options": {k: v for k, v in opts.items() if k != "sb"}}
    result = _finish(rf, obj, x, started, stats0, status=status, message=msg, success=status in (0, 1),
                     iterations=cb.iterations, history=cb.history,
                     z_lower=np.asarray(info["mult_x_L"], float) / d, z_upper=np.asarray(info["mult_x_U"], float) / d,
                     optimizer=name, settings=settings)
    if cb.max_step is not None:
        result.counts["step_rejections"] = cb.step_rejections
    return result


def minimize_slsqp(rf: ReducedFunctional, m0, *, scaling="log", reference=None, gradient: str = "adjoint",
                   fd_step: float = 1e-6, options: Mapping[str, Any] | None = None) -> FitResult:
    """Minimise ``rf`` with SciPy's SLSQP (the thesis's optimiser) from the physical start ``m0``."""
    started = time.perf_counter()
    rf.reset_counters()
    stats0 = _stats(rf)
    m0, sc, x0, lo, hi = _start(rf, m0, scaling, reference)
    obj = _Objective(rf, sc, gradient, fd_step)
    try:
        return _solve_slsqp(rf, obj, x0, lo, hi, options, started, stats0)
    finally:
        obj.close()


def _solve_slsqp(rf, obj, x0, lo, hi, options, started, stats0) -> FitResult:
    from scipy.optimize import minimize as scipy_minimize

    sc = obj.scaling
    f0 = obj.f(x0)
    scale = 1.0 / f0 if f0 > ZERO_OBJECTIVE else 1.0
    penalty = 100.0 * f0 + 1.0
    history: list[dict] = []
    controls = rf.controls

    def fun(x):
        try:
            return obj.f(x) * scale
        except ConvergenceError:
            return penalty * scale

    def jac(x):
        try:
            return obj.g(x) * scale
        except ConvergenceError:
            return np.zeros_like(x)

    def callback(xk):
        try:
            v = obj.f(xk)
        except ConvergenceError:
            return
        entry = {"iter": len(history) + 1, "objective": float(v)}
        if controls.n <= HISTORY_MAX_CONTROLS:
            entry["params"] = controls.split(sc.to_m(xk))
        history.append(entry)

    opts = {**SLSQP_DEFAULTS, **dict(options or {})}
    bounds = list(zip(np.where(np.isfinite(lo), lo, None), np.where(np.isfinite(hi), hi, None)))
    res = scipy_minimize(fun, x0, jac=jac, method="SLSQP", bounds=bounds, options=opts, callback=callback)
    x = np.asarray(res.x, float)
    message, success = str(res.message), bool(res.success)
    try:
        obj.f(x)
    except ConvergenceError:  # SLSQP ended on a failed point: report the best point it evaluated
        x = obj.best[1]
        message, success = f"{message} (last iterate infeasible for the forward model; best point kept)", False
    g = obj.g(x) / sc.dm_dx(x)
    m = sc.to_m(x)
    on = controls.at_bounds(m)
    near_lower = np.abs(m - controls.lower) < np.abs(m - controls.upper)
    zl = np.where(on & near_lower, np.maximum(g, 0), 0.0)
    zu = np.where(on & ~near_lower, np.maximum(-g, 0), 0.0)
    settings = {"scaling": sc.kind, "gradient": obj.gradient_kind, "slsqp_options": opts}
    return _finish(rf, obj, x, started, stats0, status=None, message=message, success=success,
                   iterations=int(res.nit), history=history, z_lower=zl, z_upper=zu, optimizer="slsqp",
                   settings=settings)


def minimize(rf: ReducedFunctional, m0, *, method: str = "ipopt", **options) -> FitResult:
    """:func:`minimize_ipopt` (``method="ipopt"``) or :func:`minimize_slsqp` (``"slsqp"``)."""
    if method == "ipopt":
        return minimize_ipopt(rf, m0, **options)
    if method == "slsqp":
        options.pop("hessian", None)
        return minimize_slsqp(rf, m0, **options)
    raise InputError(f"unknown optimizer '{method}'", field="optimizer", fix=f"use {' or '.join(METHODS)}")


__all__ = ["minimize", "minimize_ipopt", "minimize_slsqp", "fd_gradient", "interior_start", "IPOPT_DEFAULTS", "SLSQP_DEFAULTS",
           "HESSIANS", "METHODS"]
