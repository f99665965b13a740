"""Solve a Pyomo model with IPOPT: :func:`solve_pyomo` -> :class:`BridgeResult`.

The model is compiled once into a :class:`~cardiac_nlp.nlp.pyomo_bridge.PyomoNLP` (expression
templates, vectorised callbacks) and handed to IPOPT's C interface
(:class:`~cardiac_nlp.nlp.ipopt_capi.IpoptCProblem`: cyipopt's callback protocol and library, with the
Jacobian and Hessian values copied into IPOPT's buffers in one vectorised step); no AMPL executable or ASL
is needed.  After the solve the primal values are written back into the Pyomo variables and the
multipliers into the model's import suffixes, with the signs Pyomo's ``ipopt`` (AMPL) interface uses.

Sign conventions (s = +1 for ``minimize``, -1 for ``maximize``)
-----------------------------------------------------------------
IPOPT minimises ``s*f`` with the Lagrangian ``s*f(x) + mult_g' g(x) - z_L'(x - x_L) + z_U'(x - x_U)``.
Pyomo's AMPL ipopt interface reports (Ipopt's ``AmplTNLP::finalize_solution``)::

    dual          = -s * mult_g      (suffix ``dual``, one per constraint)
    ipopt_zL_out  =  s * z_L         (>= 0 for minimize)
    ipopt_zU_out  = -s * z_U         (<= 0 for minimize)

so that, in the model's own sense, at a KKT point

    grad f(x) = sum_i dual_i * grad body_i(x) + ipopt_zL_out + ipopt_zU_out,

i.e. ``dual_i = d f* / d (bound of constraint i)``: for a minimisation an active ``body >= lb`` has
``dual >= 0`` and an active ``body <= ub`` has ``dual <= 0``.  ``body`` is the constraint body in the
orientation of ``Constraint.to_bounded_expression()``.  :class:`BridgeResult` carries the vectors in
this convention (``duals``, ``z_lower``, ``z_upper``) and also IPOPT's raw ``mult_g``; the
``warm_start`` argument takes them back in the same convention.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from time import perf_counter
from typing import Any, Mapping

import cyipopt
import numpy as np
from pyomo.core.base.suffix import Suffix

from cardiac_nlp.errors import InputError, SolverError
from cardiac_nlp.nlp.block_kkt import BlockEliminationKKT, block_kkt_available
from cardiac_nlp.nlp.ipopt_capi import IpoptCProblem
from cardiac_nlp.nlp.pyomo_bridge import PyomoNLP

#: MUMPS settings that were fastest on finite-element NLPs here (not forced; pass them in ``options``).
MUMPS_FE_OPTIONS: dict[str, int] = {"mumps_pivot_order": 0, "mumps_permuting_scaling": 0}

#: IPOPT ApplicationReturnStatus values counted as success.
SUCCESS_STATUSES = (0, 1)  # Solve_Succeeded, Solved_To_Acceptable_Level

_CALLBACKS = ("objective", "gradient", "constraints", "jacobian", "hessian")


@dataclass
class BridgeResult:
    """Outcome of :func:`solve_pyomo`.

    ``objective`` is the model's objective value in its own sense; ``history`` has one dict per IPOPT
    iteration (``iter, objective, inf_pr, inf_du, mu, alpha_pr``, objective in the model's sense);
    ``counts``/``callback_s`` are the number of calls / seconds spent per callback; ``ipopt_s`` is the
    time inside IPOPT's solve (callbacks included), ``build_s`` the model compilation time
    and ``wall_s`` everything including loading the solution.  Vectors are in ``nlp`` order
    (``nlp.pyomo_variables`` / ``nlp.pyomo_constraints``); see the module docstring for their signs.
    """

    status: int
    status_msg: str
    success: bool
    iterations: int
    objective: float
    wall_s: float
    ipopt_s: float
    build_s: float
    counts: dict[str, int]
    callback_s: dict[str, float]
    history: list[dict[str, float]]
    x: np.ndarray
    constraint_values: np.ndarray
    duals: np.ndarray
    z_lower: np.ndarray
    z_upper: np.ndarray
    mult_g: np.ndarray
    nlp: PyomoNLP = field(repr=False)


class _IpoptCallbacks:
    """IPOPT problem object (cyipopt's protocol): forwards to a :class:`PyomoNLP`, counts, times, records iterations.

    Arithmetic failures (and :class:`~cardiac_nlp.errors.SolverError`) in the objective or constraint
    callbacks, and non-finite values there, become ``cyipopt.CyIpoptEvaluationError`` so that IPOPT
    cuts the step instead of aborting.  ``jacobian`` and ``hessian`` take IPOPT's value buffer as ``out``
    (:class:`~cardiac_nlp.nlp.ipopt_capi.IpoptCProblem` with ``fills_buffers``).
    """

    fills_buffers = True

    def __init__(self, nlp: PyomoNLP, record_history: bool):
        self.nlp = nlp
        self.record_history = record_history
        self.counts = dict.fromkeys(_CALLBACKS, 0)
        self.seconds = dict.fromkeys(_CALLBACKS, 0.0)
        self.history: list[dict[str, float]] = []
        self.iterations = 0

    def _tally(self, name: str, started: float) -> None:
        self.counts[name] += 1
        self.seconds[name] += perf_counter() - started

    def objective(self, x):
        started = perf_counter()
        try:
            with np.errstate(all="ignore"):
                result = self.nlp.objective(x)
        except (ArithmeticError, SolverError) as err:
            raise cyipopt.CyIpoptEvaluationError(str(err)) from err
        finally:
            self._tally("objective", started)
        if not math.isfinite(result):
            raise cyipopt.CyIpoptEvaluationError("objective is not finite")
        return result

    def constraints(self, x):
        started = perf_counter()
        try:
            with np.errstate(all="ignore"):
                result = self.nlp.constraints(x)
        except (ArithmeticError, SolverError) as err:
            raise cyipopt.CyIpoptEvaluationError(str(err)) from err
        finally:
            self._tally("constraints", started)
        if not np.isfinite(result).all():
            raise cyipopt.CyIpoptEvaluationError("constraint values are not finite")
        return result

    def gradient(self, x):
        started = perf_counter()
        try:
            with np.errstate(all="ignore"):
                return self.nlp.gradient(x)
        finally:
            self._tally("gradient", started)

    def jacobian(self, x, out=None):
        started = perf_counter()
        try:
            with np.errstate(all="ignore"):
                return self.nlp.jacobian(x, out=out)
        finally:
            self._tally("jacobian", started)

    def jacobianstructure(self):
        return self.nlp.jacobian_structure()

    def intermediate(self, alg_mod, iter_count, obj_value, inf_pr, inf_du, mu, d_norm,
                     regularization_size, alpha_du, alpha_pr, ls_trials):
        self.iterations = int(iter_count)
        if self.record_history:
            self.history.append({"iter": int(iter_count),
                                 "objective": self.nlp.objective_sign * float(obj_value),
                                 "inf_pr": float(inf_pr), "inf_du": float(inf_du), "mu": float(mu),
                                 "alpha_pr": float(alpha_pr)})
        return True


class _ExactHessianCallbacks(_IpoptCallbacks):
    """:class:`_IpoptCallbacks` plus the exact Lagrangian Hessian."""

    def hessian(self, x, lagrange, obj_factor, out=None):
        started = perf_counter()
        try:
            with np.errstate(all="ignore"):
                return self.nlp.hessian(x, lagrange, obj_factor, out=out)
        finally:
            self._tally("hessian", started)

    def hessianstructure(self):
        return self.nlp.hessian_structure()


class _GaussNewtonCallbacks(_IpoptCallbacks):
    """:class:`_IpoptCallbacks` plus the objective's Hessian as the Lagrangian Hessian (no constraint
    curvature): for a least-squares objective on constrained quantities its reduced Hessian is the
    Gauss-Newton matrix of the reduced problem."""

    def hessian(self, x, lagrange, obj_factor, out=None):
        started = perf_counter()
        try:
            with np.errstate(all="ignore"):
                return self.nlp.objective_hessian(x, obj_factor, out=out)
        finally:
            self._tally("hessian", started)

    def hessianstructure(self):
        return self.nlp.objective_hessian_structure()


class _HybridHessianCallbacks(_ExactHessianCallbacks):
    """Gauss-Newton Hessian (:class:`_GaussNewtonCallbacks`) until the objective stagnates, the exact one
    after: the Gauss-Newton steps keep the reduced Hessian positive definite far from the solution (no
    inertia correction), the exact ones converge quadratically near it.  The switch happens after an
    accepted full step (alpha_pr = 1) that changed the objective by less than ``switch_tol`` relatively;
    ``switched_at`` records the iteration."""

    def __init__(self, nlp: PyomoNLP, record_history: bool, switch_tol: float = 1e-3):
        super().__init__(nlp, record_history)
        self.switch_tol = float(switch_tol)
        self.switched_at: int | None = None
        self._last_objective: float | None = None

    def hessian(self, x, lagrange, obj_factor, out=None):
        started = perf_counter()
        try:
            with np.errstate(all="ignore"):
                return self.nlp.hessian(x, lagrange, obj_factor, curvature=self.switched_at is not None, out=out)
        finally:
            self._tally("hessian", started)

    def intermediate(self, alg_mod, iter_count, obj_value, inf_pr, inf_du, mu, d_norm,
                     regularization_size, alpha_du, alpha_pr, ls_trials):
        last, self._last_objective = self._last_objective, float(obj_value)
        if (self.switched_at is None and last is not None and alpha_pr == 1.0
                and abs(obj_value - last) <= self.switch_tol * max(abs(obj_value), 1e-300)):
            self.switched_at = int(iter_count)
        return super().intermediate(alg_mod, iter_count, obj_value, inf_pr, inf_du, mu, d_norm,
                                    regularization_size, alpha_du, alpha_pr, ls_trials)


#: Lagrangian Hessians of :func:`solve_pyomo`
HESSIANS = ("exact", "gauss-newton", "hybrid", "limited-memory")


def solve_pyomo(model, options: Mapping[str, Any] | None = None, *, hessian: str = "exact",
                tee: bool = False, max_iter: int = 3000, history: bool = True,
                warm_start: BridgeResult | Mapping[str, np.ndarray] | None = None,
                load_solution: bool = True, jit: bool = False, coupling_variables=None) -> BridgeResult:
    """Solve a Pyomo model (or a prebuilt :class:`PyomoNLP`) with IPOPT (C interface, module docstring).

    Parameters
    ----------
    model:
        a Pyomo model, or a ``PyomoNLP`` built from one: it is then :meth:`~PyomoNLP.refresh` ed
        (fixed values, Params, bounds and start point re-read) instead of rebuilt.
    options:
        IPOPT options, passed verbatim (e.g. ``{"tol": 1e-10, **MUMPS_FE_OPTIONS}``); they win over
        the defaults below.
    hessian:
        ``"exact"`` (template and grey-box Hessians), ``"gauss-newton"`` (the objective's Hessian alone,
        without the constraints' curvature), ``"hybrid"`` (Gauss-Newton until the objective stagnates, then
        exact) or ``"limited-memory"`` (IPOPT's L-BFGS; no Hessian callback).
    tee:
        print IPOPT's log (``print_level`` 5) instead of nothing.
    max_iter:
        IPOPT ``max_iter`` unless ``options`` sets it.
    history:
        record one dict per iteration in :attr:`BridgeResult.history`.
    warm_start:
        initial multipliers, a previous :class:`BridgeResult` or a mapping with ``duals``, and
        optionally ``z_lower``/``z_upper``, in Pyomo's sign convention (module docstring).  Sets
        ``warm_start_init_point=yes`` unless ``options`` says otherwise.  The primal start is always the
        model's current variable values.
    load_solution:
        write the final iterate into the variables and fill the model's import suffixes ``dual``,
        ``ipopt_zL_out`` and ``ipopt_zU_out`` if they exist (whatever the status, as the final iterate
        is what a warm start needs).
    jit:
        build the ``PyomoNLP`` with CasADi-JIT-compiled kernels (ignored for a prebuilt one).
    coupling_variables:
        Pyomo variables that couple otherwise independent groups of variables and equality constraints
        (the controls of a full-space fit with one group per load state): IPOPT's KKT systems are then
        solved by eliminating each group through its own Jacobian (:mod:`cardiac_nlp.nlp.block_kkt`),
        unless ``options`` names a ``linear_solver``.  Ignored for NLPs with inequalities or variables
        fixed by equal bounds.
    """
    started = perf_counter()
    if hessian not in HESSIANS:
        raise InputError(f"unknown hessian mode {hessian!r}", field="hessian", fix=f"use {', '.join(HESSIANS)}")
    if isinstance(model, PyomoNLP):
        nlp = model
        nlp.refresh()
        build_s = 0.0
    else:
        nlp = PyomoNLP(model, jit=jit)
        build_s = nlp.build_seconds
    if nlp.n == 0:
        raise InputError("the model has no free variable in an active constraint or objective",
                         fix="unfix variables or activate components")

    callbacks_type = {"exact": _ExactHessianCallbacks, "gauss-newton": _GaussNewtonCallbacks,
                      "hybrid": _HybridHessianCallbacks, "limited-memory": _IpoptCallbacks}[hessian]
    callbacks = callbacks_type(nlp, history)
    problem = IpoptCProblem(n=nlp.n, m=nlp.m, problem_obj=callbacks,
                            lb=_ipopt_bounds(nlp.x_lower), ub=_ipopt_bounds(nlp.x_upper),
                            cl=_ipopt_bounds(nlp.g_lower), cu=_ipopt_bounds(nlp.g_upper))
    merged_options: dict[str, Any] = {"print_level": 5 if tee else 0, "max_iter": int(max_iter)}
    if not tee:
        merged_options["sb"] = "yes"
    if hessian == "limited-memory":
        merged_options["hessian_approximation"] = "limited-memory"
    if warm_start is not None:
        merged_options["warm_start_init_point"] = "yes"
    merged_options.update(options or {})
    for key, val in merged_options.items():
        problem.add_option(key, val)

    kkt = _block_kkt(nlp, coupling_variables, merged_options)
    if kkt is not None:
        for key, val in kkt.ipopt_options().items():
            if key not in merged_options:
                problem.add_option(key, val)

    mult_g, z_l, z_u = _ipopt_multipliers(nlp, warm_start)
    solve_started = perf_counter()
    if kkt is None:
        x, info = problem.solve(nlp.x0, lagrange=mult_g, zl=z_l, zu=z_u)
    else:
        with kkt.active():
            x, info = problem.solve(nlp.x0, lagrange=mult_g, zl=z_l, zu=z_u)
    ipopt_s = perf_counter() - solve_started

    s = nlp.objective_sign
    duals = -s * np.asarray(info["mult_g"], dtype=float)
    z_lower = s * np.asarray(info["mult_x_L"], dtype=float)
    z_upper = -s * np.asarray(info["mult_x_U"], dtype=float)
    if load_solution:
        from pyomo.common.gc_manager import PauseGC
        with PauseGC():  # setting 1e5 component values is dominated by garbage collection otherwise
            nlp.load_primal(x)
            _load_suffixes(nlp, duals, z_lower, z_upper)
    status_msg = info["status_msg"]
    if isinstance(status_msg, bytes):
        status_msg = status_msg.decode()
    status = int(info["status"])
    counts = dict(callbacks.counts)
    if isinstance(callbacks, _HybridHessianCallbacks):  # iteration of the switch to the exact Hessian
        counts["exact_hessian_from"] = -1 if callbacks.switched_at is None else callbacks.switched_at
    if kkt is not None:
        counts.update({f"kkt_{k}": v for k, v in kkt.counts.items()})
    return BridgeResult(
        status=status, status_msg=status_msg, success=status in SUCCESS_STATUSES,
        iterations=callbacks.iterations,
        objective=s * float(info["obj_val"]) if nlp.objective_component is not None else 0.0,
        wall_s=perf_counter() - started, ipopt_s=ipopt_s, build_s=build_s,
        counts=counts, callback_s=dict(callbacks.seconds), history=callbacks.history,
        x=np.asarray(x, dtype=float), constraint_values=np.asarray(info["g"], dtype=float),
        duals=duals, z_lower=z_lower, z_upper=z_upper,
        mult_g=np.asarray(info["mult_g"], dtype=float), nlp=nlp)


def _block_kkt(nlp: PyomoNLP, coupling_variables, options: Mapping[str, Any]) -> BlockEliminationKKT | None:
    """The block-elimination KKT solver for ``coupling_variables`` where it applies (:func:`solve_pyomo`)."""
    if coupling_variables is None or "linear_solver" in options:
        return None
    if nlp.m and not np.array_equal(nlp.g_lower, nlp.g_upper):
        return None
    if np.any(nlp.x_lower == nlp.x_upper):
        return None
    if not block_kkt_available():
        return None  # IPOPT's MUMPS on the whole matrix
    index = {id(v): i for i, v in enumerate(nlp.pyomo_variables)}
    coupling = sorted({index[id(v)] for v in coupling_variables if id(v) in index})
    kkt = getattr(nlp, "block_kkt", None)  # a re-solve of this NLP reuses the analysis and factor handles
    if kkt is None or (kkt.n_variables, kkt.n_constraints) != (nlp.n, nlp.m) \
            or not np.array_equal(kkt.global_variables, coupling):
        kkt = nlp.block_kkt = BlockEliminationKKT(nlp.n, nlp.m, coupling)
    return kkt


def _ipopt_bounds(bounds: np.ndarray) -> np.ndarray:
    """IPOPT reads |bound| >= 1e19 as 'no bound'; send +-1e20 instead of +-inf."""
    return np.clip(bounds, -1e20, 1e20)


def _ipopt_multipliers(nlp: PyomoNLP, warm_start) -> tuple[list | np.ndarray, ...]:
    """Convert warm-start multipliers from Pyomo's convention to IPOPT's (empty: none given)."""
    if warm_start is None:
        return [], [], []
    if isinstance(warm_start, BridgeResult):
        warm_start = {"duals": warm_start.duals, "z_lower": warm_start.z_lower,
                      "z_upper": warm_start.z_upper}
    s = nlp.objective_sign
    duals = np.asarray(warm_start["duals"], dtype=float)
    if duals.shape != (nlp.m,):
        raise InputError(f"warm start has {duals.size} duals for {nlp.m} constraints",
                         field="warm_start", fix="warm start from a solve of the same model")
    z_lower = warm_start.get("z_lower")
    z_upper = warm_start.get("z_upper")
    return (-s * duals,
            [] if z_lower is None else s * np.asarray(z_lower, dtype=float),
            [] if z_upper is None else -s * np.asarray(z_upper, dtype=float))


def _load_suffixes(nlp: PyomoNLP, duals: np.ndarray, z_lower: np.ndarray,
                   z_upper: np.ndarray) -> None:
    """Fill the model's import suffixes ``dual``, ``ipopt_zL_out``, ``ipopt_zU_out`` (if declared)."""
    for name, components, values in (("dual", nlp.pyomo_constraints, duals),
                                     ("ipopt_zL_out", nlp.pyomo_variables, z_lower),
                                     ("ipopt_zU_out", nlp.pyomo_variables, z_upper)):
        suffix = nlp.model.component(name)
        if isinstance(suffix, Suffix) and suffix.import_enabled():
            suffix.clear()
            suffix.update(zip(components, values.tolist()))


__all__ = ["solve_pyomo", "BridgeResult", "MUMPS_FE_OPTIONS", "SUCCESS_STATUSES", "HESSIANS"]
