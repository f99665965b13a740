"""The shear fit in full space: one Pyomo block per load state (mode, Gauss point), all solved at once.

::

    min_{m, w_1..w_K}  sum_k omega_k (t_k(w_k) - t_k^data)^2          (thesis eq. 2.15, squared)
    s.t.               R_F(w_k, m) = 0,      k = 1..K = modes x Gauss points
                       m_lower <= m <= m_upper

The FE cube's states come from :func:`~cardiac_nlp.nlp.fullspace.state_builder` (one builder per mode's
mesh and boundary conditions), each with its consistent plate reaction t_k as the observation: by default
grey-box blocks (states and parameters are the only variables, the equilibrium rows of a mode's states served
by the compiled element kernels), or the lifted Taylor-Hood residual (``formulation="lifted"``, the pure-Pyomo
cross-check).  The eight parameters are constants shared by all states (or copied per state,
``parameter_copies``).  The homogeneous model has no
state: the force L^2 (dpsi/dF)_ji(F(gamma_k), m) is a closed expression of the parameters (the lifted law
with F numeric, constant-folded), and the NLP has only the parameters as variables.  The data forces are
mutable ``Param`` s (:meth:`ShearFullSpace.set_data`), so new data re-solve the compiled NLP, warm.

Checks: :func:`state_residuals` (the forward solver's residual at the full-space states),
:func:`reduced_adjoints` and :func:`compare_duals_with_adjoints` (the equilibrium duals are the reduced
adjoint states lambda_k = 2 omega_k (t_k - d_k) lambda_t,k, same sign, no scaling).
"""
from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pyomo.environ as pyo
from pyomo.common.gc_manager import PauseGC

from ...errors import ConvergenceError, InputError
from ...mechanics.adjoint import adjoint_solve
from ...mechanics.newton import ContinuationSolver
from ...nlp.fullspace import FullSpaceNLP, control_fields, new_model, solve_full_space, state_builder, tally
from ...nlp.lifting import lifted_stress_law
from ...nlp.result import FitResult
from .data import ShearData
from .model import parse_mode
from .problem import ShearFitProblem


#: Newton's relative tolerance and the continuation's largest shear step of the full space's forward start
#: (IPOPT converges the states): at N = 3 (60 states) 242 instead of 409 Newton iterations (281 with rtol
#: 1e-6), 1.05 s instead of 2.05 s; the fits at N = 1-3 take the same IPOPT iterations from either start
INITIAL_RTOL = 1e-3
INITIAL_MAX_SHEAR_INCREMENT = 0.2


@dataclass
class ShearFullSpace(FullSpaceNLP):
    """The full-space shear NLP: ``problem`` (the data it was built for) and ``state_keys`` (mode, k)."""

    problem: ShearFitProblem | None = None
    state_keys: list = field(default_factory=list)

    def forces(self) -> dict[str, np.ndarray]:
        pb = self.problem
        if pb.model_kind == "fe":
            out = {m: np.zeros(pb.points[m][0].size) for m in pb.modes}
            for st in self.states:
                mode, k = st.key
                out[mode][k] = pyo.value(st.block.t)
            return out
        return {m: np.array([pyo.value(self.model.force[m, k]) for k in range(pb.points[m][0].size)])
                for m in pb.modes}

    def set_data(self, data: ShearData) -> None:
        """New measurements (same modes and G): the next solve reuses the compiled NLP."""
        self.problem = self.problem.with_data(data)
        for mode in self.problem.modes:
            for k, d in enumerate(self.problem.points[mode][2]):
                self.model.data[mode, k] = float(d)


#: state initialisations of :func:`build_full_space`
INITIALIZATIONS = ("forward", "affine", "zero")


def _top_values(pb, j: int, c: float) -> np.ndarray:
    v = np.zeros_like(pb.inputs["dirichlet:top"])
    v[:, j] = c
    return v


def _param_fields(model, m) -> dict[str, np.ndarray]:
    return {k: np.array([x]) for k, x in zip(model.param_names, model._param_vector(m))}


def _top_row_indicator(pb, j: int) -> np.ndarray:
    rows = pb.space.u_dofs(pb.bc_nodes("dirichlet:top"), (j,)).ravel()
    e = np.zeros(pb.space.n_dofs)
    e[rows] = 1.0
    return e


def forward_states(model, mode: str, shears, params, rtol: float | None = None,
                   max_shear_increment: float | None = None) -> list:
    """Converged Newton results along the shears of one mode (as ``FEShearModel.forces``), with ``inputs``.

    ``rtol``: Newton's relative residual tolerance instead of the model's, ``max_shear_increment``: the
    continuation's largest shear step instead of the model's (halved on failure as always) -- a start for
    the full space, whose IPOPT iterations converge the states themselves, needs neither all the digits nor
    the small steps of a forward answer.
    """
    _, j = parse_mode(mode)
    pb, cs = model.problem(mode)
    if rtol is not None or max_shear_increment is not None:
        cap = {"dirichlet:top": max_shear_increment * model.side} if max_shear_increment else cs.max_increment
        cs = ContinuationSolver(pb, max_increment=cap, predictor=cs.predictor,
                                newton=dataclasses.replace(cs.newton, rtol=rtol or cs.newton.rtol))
    fields = _param_fields(model, params)
    start = pb.with_inputs({**fields, "dirichlet:top": _top_values(pb, j, 0.0)})
    w = pb.zero_state()
    results = []
    for gk in np.asarray(shears, float):
        target = {**fields, "dirichlet:top": _top_values(pb, j, gk * model.side)}
        try:
            res = cs.solve(target, w, start)
        except ConvergenceError as exc:
            raise ConvergenceError(f"shear {mode} at gamma = {gk:.4g}: {exc}", residual_norm=exc.residual_norm,
                                   reached_fraction=exc.reached_fraction) from exc
        res.inputs = dict(pb.inputs)
        results.append(res)
        w, start = res.w, dict(pb.inputs)
    return results


def _report(nlp: ShearFullSpace) -> dict:
    return {"I_mN": math.sqrt(max(float(pyo.value(nlp.model.misfit)), 0.0))}


def build_full_space(problem: ShearFitProblem, m0, *, initialize: str = "forward", formulation: str = "greybox",
                     parameter_copies: bool = True, share_threshold: int = 8, max_tree: int = 60,
                     initial_rtol: float | None = INITIAL_RTOL) -> ShearFullSpace:
    """The Pyomo model of the full-space shear fit (see the module docstring).

    ``initialize="forward"`` starts every state at the forward solution for ``m0`` (Newton continuation
    along each mode; lifted variables at their definitions); ``"affine"`` at the homogeneous simple shear
    u = c/L X_i e_j (which meets both plates' conditions) with zero pressure, without any forward solve;
    ``"zero"`` at the undeformed state with the prescribed plate displacement; ``initial_rtol``: Newton's
    relative tolerance of the forward start, whose continuation then takes shear steps up to
    :data:`INITIAL_MAX_SHEAR_INCREMENT` (None: the model's own settings, a converged forward solution).
    ``formulation``: ``greybox`` (states and parameters only, kernel-served equilibrium; ``parameter_copies`` per state, the default:
    the shared parameter columns couple all states in the KKT factorisation, and on the Dokos N = 3 fit,
    G = 10, the fit took about 7x more CPU time without copies) or ``lifted``
    (the pure-Pyomo cross-check; ``share_threshold``, ``max_tree``).  Built with Python's cyclic garbage
    collector paused: millions of small expression objects otherwise trigger full collections over the
    growing model (3-4x slower).
    """
    if formulation == "greybox":
        options = {"parameter_copies": parameter_copies}
    else:
        options = {"share_threshold": share_threshold, "max_tree": max_tree}
    with PauseGC():
        return _build(problem, m0, initialize, formulation, options, initial_rtol)


def _affine_state(pb, mode: str, c: float) -> np.ndarray:
    """The homogeneous simple shear u = (c / L) X_i e_j of mode (i, j), zero pressure."""
    i, j = parse_mode(mode)
    X = pb.space.p2.node_coords
    u = np.zeros_like(X)
    u[:, j] = c * (X[:, i] - X[:, i].min()) / (X[:, i].max() - X[:, i].min())
    return np.concatenate([u.reshape(-1), np.zeros(pb.space.n_p)])


def _build(problem: ShearFitProblem, m0, initialize, formulation, builder_options, initial_rtol) -> ShearFullSpace:
    started = time.perf_counter()
    m0 = problem.clip(problem.param_vector(m0))
    model, cvars = new_model("shear_fullspace", problem.controls, m0)
    keys = [(mode, k) for mode in problem.modes for k in range(problem.points[mode][0].size)]
    model.data = pyo.Param(keys, mutable=True, initialize={(md, k): float(problem.points[md][2][k])
                                                           for md, k in keys})
    weights = {(md, k): float(problem.points[md][1][k]) for md, k in keys}
    sm = problem.model
    if problem.model_kind == "homogeneous":
        law, _ = lifted_stress_law(sm.model, fibres=np.eye(3))

        def force_rule(mdl, mode, k):
            i, j = parse_mode(mode)
            F = np.eye(3)
            F[j, i] += problem.points[mode][0][k]
            outputs = law.inlined_outputs({"F": F.reshape(9).tolist(), "p": [0.0], "m": cvars})
            return sm.face_area * outputs[3 * j + i]

        model.force = pyo.Expression(keys, rule=force_rule)
        model.misfit = pyo.Objective(expr=sum(weights[key] * (model.force[key] - model.data[key]) ** 2
                                              for key in keys), sense=pyo.minimize)
        counts = {"states": 0, "equality_constraints": 0, "variables": problem.n_params}
        return ShearFullSpace(model, problem.controls, cvars, [], counts, time.perf_counter() - started,
                              report=_report, problem=problem, state_keys=[])

    builders, initial, inputs = {}, {}, {}
    forward_s = 0.0
    for mode in problem.modes:
        _, j = parse_mode(mode)
        pb, _ = sm.problem(mode)
        fields = _param_fields(sm, m0)
        builders[mode] = state_builder(pb, problem.param_names, formulation=formulation, **builder_options)
        shears = problem.points[mode][0]
        if initialize == "forward":
            t0 = time.perf_counter()
            for k, res in enumerate(forward_states(sm, mode, shears, m0, rtol=initial_rtol,
                                                      max_shear_increment=INITIAL_MAX_SHEAR_INCREMENT
                                                      if initial_rtol is not None else None)):
                initial[mode, k] = res.w
            forward_s += time.perf_counter() - t0
        elif initialize not in INITIALIZATIONS:
            raise InputError(f"unknown initialisation {initialize!r}", field="initialize",
                             fix=f"use {', '.join(INITIALIZATIONS)}")
        for k, gk in enumerate(shears):
            inputs[mode, k] = pb.with_inputs({**fields, "dirichlet:top": _top_values(pb, j, gk * sm.side)})
            if initialize == "zero":
                initial[mode, k] = pb.apply_dirichlet(pb.zero_state(), inputs[mode, k])
            elif initialize == "affine":
                initial[mode, k] = _affine_state(pb, mode, gk * sm.side)
    fields = control_fields(problem.controls, cvars)
    states = []

    def state_rule(blk, s):
        mode, k = keys[s]
        b = builders[mode]
        st = b.add_state(blk, keys[s], inputs[mode, k], initial[mode, k], fields)
        st.reaction(_top_row_indicator(b.problem, parse_mode(mode)[1]), name="t")
        states.append(st)

    model.state = pyo.Block(range(len(keys)), rule=state_rule)
    model.misfit = pyo.Objective(expr=sum(weights[key] * (model.state[s].t - model.data[key]) ** 2
                                          for s, key in enumerate(keys)), sense=pyo.minimize)
    counts = tally(problem.controls, states)
    counts["forward_init_s"] = forward_s
    counts["formulation"] = formulation
    if formulation == "lifted":
        counts["n_aux"] = next(iter(builders.values())).law.n_aux
    return ShearFullSpace(model, problem.controls, cvars, states, counts, time.perf_counter() - started,
                          report=_report, problem=problem, state_keys=keys)


def fit_full_space(problem: ShearFitProblem, m0=None, *, nlp: ShearFullSpace | None = None,
                   warm_start: FitResult | None = None, initialize: str = "forward", formulation: str = "greybox",
                   parameter_copies: bool = True, share_threshold: int = 8, max_tree: int = 60,
                   **solve_options: Any) -> FitResult:
    """Full-space IPOPT fit of the shear parameters (``cardiac-nlp shear fit ... --space full``).

    ``nlp`` (or the ``nlp`` of ``warm_start``) is a compiled model to re-solve: its current values are the
    start, unless ``m0`` is given without a warm start (then the parameters are reset to ``m0``, the states
    kept).  The other build options are those of :func:`build_full_space`; ``solve_options`` go to
    :func:`~cardiac_nlp.nlp.fullspace.solve_full_space` (``hessian``, default ``hybrid``: Gauss-Newton
    steps on the least-squares misfit until it stagnates, then exact; ``options`` for IPOPT, ``tee``,
    ``max_iter``, ``history``, ``mumps_defaults``).
    """
    solve_options.setdefault("hessian", "hybrid")
    started = time.perf_counter()
    if nlp is None and warm_start is not None:
        nlp = warm_start.nlp
    if nlp is None:
        nlp = build_full_space(problem, problem.param_vector(m0) if m0 is not None else np.ones(problem.n_params),
                               initialize=initialize, formulation=formulation, parameter_copies=parameter_copies,
                               share_threshold=share_threshold, max_tree=max_tree)
    elif m0 is not None and warm_start is None:
        nlp.set_controls(problem.clip(problem.param_vector(m0)))
    res = solve_full_space(nlp, warm_start=warm_start, **solve_options)
    res.params = problem.param_dict(nlp.control_values())
    res.counts.update(model=problem.label, dofs=problem.dofs, gauss=problem.gauss, law=problem.law)
    res.wall_s = time.perf_counter() - started
    return res


# --------------------------------------------------------------------------------------------------
# Checks
# --------------------------------------------------------------------------------------------------
def state_residuals(nlp: ShearFullSpace) -> dict[tuple[str, int], float]:
    """max |R_F(w_k, m)| of the forward solver's residual at the full-space states and parameters."""
    pb_fit = nlp.problem
    fields = _param_fields(pb_fit.model, nlp.control_values())
    out = {}
    for st in nlp.states:
        mode, k = st.key
        _, j = parse_mode(mode)
        pb, _ = pb_fit.model.problem(mode)
        inputs = pb.with_inputs({**fields, "dirichlet:top": _top_values(pb, j, pb_fit.points[mode][0][k]
                                                                        * pb_fit.model.side)})
        out[st.key] = float(np.abs(pb.residual(st.state_vector(), inputs)).max())
    return out


def reduced_adjoints(problem: ShearFitProblem, params) -> dict[tuple[str, int], np.ndarray]:
    """The reduced path's adjoint states lambda_k (free dofs) of I^2 at ``params``.

    K_FF^T lambda_k = dI^2/dw_F = 2 omega_k (t_k - d_k) dt_k/dw_F.
    """
    out = {}
    for mode in problem.modes:
        _, j = parse_mode(mode)
        pb, _ = problem.model.problem(mode)
        e = _top_row_indicator(pb, j)
        c, w, d = problem.points[mode]
        for k, res in enumerate(forward_states(problem.model, mode, c, params)):
            t = float(e @ pb.residual(res.w, res.inputs, full=True))
            dt_dw = pb.tangent_full(res.w, res.inputs).T @ e
            out[(mode, k)] = adjoint_solve(pb, res, 2.0 * w[k] * (t - d[k]) * dt_dw[pb.free])
    return out


def compare_duals_with_adjoints(fit: FitResult) -> dict[str, float]:
    """Equilibrium duals of a full-space fit vs the reduced adjoint states at the same parameters.

    Returns the best scalar ``scale`` with duals ~ scale * lambda (expected +1), the relative error
    ``||duals - lambda|| / ||lambda||`` and the same after fitting the scale.
    """
    nlp = fit.nlp
    lam = reduced_adjoints(nlp.problem, nlp.control_values())
    duals = np.concatenate([fit.multipliers["equilibrium"][key] for key in nlp.state_keys])
    adj = np.concatenate([lam[key] for key in nlp.state_keys])
    scale = float(duals @ adj / max(adj @ adj, 1e-300))
    norm = float(np.linalg.norm(adj))
    return {"scale": scale, "relative_error": float(np.linalg.norm(duals - adj) / max(norm, 1e-300)),
            "relative_error_scaled": float(np.linalg.norm(duals - scale * adj) / max(norm, 1e-300)),
            "adjoint_norm": norm}


__all__ = ["ShearFullSpace", "build_full_space", "fit_full_space", "forward_states", "state_residuals",
           "reduced_adjoints", "compare_duals_with_adjoints"]
