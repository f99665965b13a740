"""The full-space (all-at-once) builder and solver: mechanics states as Pyomo blocks, IPOPT on the whole NLP.

The reduced path eliminates the states: every objective evaluation solves R(w_k, m) = 0 for each load state
k by Newton and the gradient needs an adjoint per state.  Here the states are optimisation variables beside
the controls and the discretised equilibrium equations are equality constraints::

    min_{m, w_1..w_K}  J(y_1(w_1), .., y_K(w_K), m)         y_k: observations of state k
    s.t.               R_F(w_k, m) = 0,      k = 1..K
                       m_lower <= m <= m_upper

and IPOPT converges states and controls together (one KKT factorisation per iteration).

Two formulations of the state blocks, with the same interface (``add_state(block, key, inputs, w0,
fields)`` -> a block with ``reaction(e)``, ``linear_observation(name, B, offset)``, ``cavity_volume(vol)``,
``state_vector()``, ``equilibrium_duals(result)``):

* ``"greybox"`` (:class:`StateBuilder`, :mod:`cardiac_nlp.nlp.greybox_states`, the default): the variables
  are the states and the controls only; the equilibrium rows of all states of one mechanics problem are one
  Pyomo grey-box block whose residual, Jacobian and Lagrangian Hessian come from the forward solver's
  compiled element kernels (:class:`~cardiac_nlp.mechanics.state_batch.StateBatch`);
* ``"lifted"`` (:class:`LiftedStateBuilder`, :mod:`cardiac_nlp.nlp.lifted_states`): the residual written out
  in algebraic Pyomo constraints with F, p and the stress lifted at every quadrature point -- about 14 times
  more variables, kept as the independent cross-check.

:func:`state_builder` picks one by name.  :class:`FullSpaceNLP` is the built model (controls, states, counts;
it attaches the grey-box blocks of its states) and :func:`solve_full_space` solves it through the Pyomo-IPOPT
bridge into a :class:`~cardiac_nlp.nlp.result.FitResult`.  With the AMPL dual convention
``grad f = sum_i dual_i grad g_i`` (:mod:`cardiac_nlp.nlp.pyomo_ipopt`) and the equilibrium written
``R_F(w) == 0``, the duals of a state's equilibrium rows solve K_FF^T y = dJ/dw_F: they *are* the reduced
path's adjoint states (same sign, no scaling).  A compiled NLP is re-solved without rebuilding (new data in
mutable Params, new start, warm start from a previous result).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping, Sequence

import numpy as np
import pyomo.environ as pyo
from pyomo.common.gc_manager import PauseGC

from ..errors import InputError
from ..mechanics.linear_solver import PardisoFactorization
from ..mechanics.problem import MechanicsProblem
from .controls import Controls
from .greybox_states import StateBlock, StateBuilder
from .lifted_states import LiftedStateBlock, LiftedStateBuilder
from .result import FitResult

#: IPOPT defaults of full-space fits (overridden by ``options``); ``obj_scaling_factor`` = 1 / f(x0) is
#: added so that ``tol`` is relative to the initial misfit, as in the reduced driver.  ``mu_strategy``
#: adaptive: 7 instead of 12 iterations on the FE N = 1 Dokos fit and 11 instead of 20 on the coarse LV
#: (``scripts/solver_options_study.py``).
FULL_SPACE_IPOPT_DEFAULTS: dict[str, Any] = {"tol": 1e-8, "mu_strategy": "adaptive"}

#: state-block formulations of :func:`state_builder`
FORMULATIONS = ("greybox", "lifted")

#: MUMPS settings per formulation (``mumps_defaults``; measured by ``scripts/solver_options_study.py``):
#: the grey-box KKT (per state [[H, K^T], [K, 0]] with dense control columns) factorises ~6x faster with
#: the weighted-matching permutation (2x2 pivots preselected) than without; the lifted KKT the other way round.
FORMULATION_MUMPS_OPTIONS: dict[str, dict[str, int]] = {
    "greybox": {"mumps_pivot_order": 0, "mumps_permuting_scaling": 7},
    "lifted": {"mumps_pivot_order": 0, "mumps_permuting_scaling": 0},
}


def state_builder(problem: MechanicsProblem, free_fields: Sequence[str], *, formulation: str = "greybox",
                  **options) -> StateBuilder | LiftedStateBuilder:
    """A state builder of ``formulation`` (``greybox``: :class:`StateBuilder` with its ``parameter_copies``
    option; ``lifted``: :class:`LiftedStateBuilder` with ``share_threshold``, ``max_tree``)."""
    if formulation == "greybox":
        return StateBuilder(problem, free_fields, **options)
    if formulation == "lifted":
        return LiftedStateBuilder(problem, free_fields, **options)
    raise InputError(f"unknown full-space formulation {formulation!r}", field="formulation",
                     fix=f"use {' or '.join(FORMULATIONS)}")


# --------------------------------------------------------------------------------------------------
# The built NLP and its solve
# --------------------------------------------------------------------------------------------------
@dataclass
class FullSpaceNLP:
    """A built full-space model.

    ``model`` (a ``ConcreteModel`` with one active objective and the ``dual``/``ipopt_zL_out``/
    ``ipopt_zU_out`` import suffixes), ``controls`` and ``control_vars`` (the Pyomo variable of each control
    entry, in order), ``states`` (:class:`StateBlock` or :class:`LiftedStateBlock` s), ``counts`` (equality
    rows and variables by kind), ``build_s``; ``report`` (optional) gives the problem's quantities at the
    current values.  Construction attaches the grey-box blocks of the states' builders to ``model``
    (``equilibrium_0``, ...; their time is added to ``build_s``).  The compiled bridge is kept in ``bridge``
    after the first solve and reused by later ones.
    """

    model: pyo.ConcreteModel
    controls: Controls
    control_vars: list
    states: list = field(default_factory=list)
    counts: dict = field(default_factory=dict)
    build_s: float = 0.0
    report: Callable[["FullSpaceNLP"], dict] | None = None
    bridge: Any = None

    def __post_init__(self) -> None:
        started = time.perf_counter()
        builders = []
        for st in self.states:
            if hasattr(st.builder, "attach") and all(st.builder is not b for b in builders):
                builders.append(st.builder)
        for i, b in enumerate(builders):
            if b.block is None:
                b.attach(self.model, f"equilibrium_{i}")
        self.build_s += time.perf_counter() - started

    def control_values(self) -> np.ndarray:
        return np.array([pyo.value(v) for v in self.control_vars], float)

    def set_controls(self, m) -> None:
        for v, x in zip(self.control_vars, self.controls.join(m).tolist()):
            v.set_value(float(x))

    def state(self, key) -> StateBlock:
        for s in self.states:
            if s.key == key:
                return s
        raise KeyError(key)

    def equilibrium_duals(self, result) -> dict:
        """Duals of every state's equilibrium rows in a :class:`~cardiac_nlp.nlp.pyomo_ipopt.BridgeResult`."""
        return {s.key: s.equilibrium_duals(result) for s in self.states}


def new_model(name: str, controls: Controls, initial) -> tuple[pyo.ConcreteModel, list]:
    """A ConcreteModel with the import suffixes and one Var per control entry (bounded, initialised)."""
    model = pyo.ConcreteModel(name=name)
    x0 = controls.join(initial)
    index = list(range(controls.n))
    lo, hi = controls.lower, controls.upper
    model.controls = pyo.Var(index, initialize=dict(enumerate(x0.tolist())),
                             bounds=lambda m, i: (None if not math.isfinite(lo[i]) else float(lo[i]),
                                                  None if not math.isfinite(hi[i]) else float(hi[i])))
    model.dual = pyo.Suffix(direction=pyo.Suffix.IMPORT)
    model.ipopt_zL_out = pyo.Suffix(direction=pyo.Suffix.IMPORT)
    model.ipopt_zU_out = pyo.Suffix(direction=pyo.Suffix.IMPORT)
    return model, [model.controls[i] for i in index]


def tally(controls: Controls, states: Sequence[StateBlock | LiftedStateBlock]) -> dict[str, int]:
    """Equality rows by kind over all states, with ``equilibrium``, ``lifted`` (every other row),
    ``equality_constraints`` and ``variables`` (controls + one variable per row: the free dofs for the
    equilibrium rows, the defined quantity for the others)."""
    out: dict[str, int] = {"states": len(states)}
    for st in states:
        for k, v in st.counts.items():
            out[k] = out.get(k, 0) + int(v)
    rows = sum(v for k, v in out.items() if k not in ("states", "points"))
    out["lifted"] = rows - out.get("equilibrium", 0)
    out["equality_constraints"] = rows
    out["variables"] = controls.n + rows
    return out


def control_fields(controls: Controls, control_vars: list) -> dict[str, list]:
    """Per control block, its Pyomo variables (for :meth:`StateBuilder.add_state`)."""
    return {n: control_vars[controls.block(n)] for n in controls.names}


#: IPOPT's KKT solvers of :func:`solve_full_space`
KKT_SOLVERS = ("blocks", "whole")


def solve_full_space(nlp: FullSpaceNLP, *, hessian: str = "exact", options: Mapping[str, Any] | None = None,
                     warm_start: FitResult | None = None, tee: bool = False, max_iter: int = 3000,
                     history: bool = True, mumps_defaults: bool = True, kkt: str = "blocks") -> FitResult:
    """Solve a :class:`FullSpaceNLP` with IPOPT through the Pyomo bridge.

    The primal start is the model's current values (the caller's forward solutions, or the previous
    solution); ``warm_start`` (a previous result of the same model) adds its multipliers
    (``warm_start_init_point=yes``).  ``options`` go to IPOPT and win over
    :data:`FULL_SPACE_IPOPT_DEFAULTS` and, for models with states and ``mumps_defaults``,
    :data:`FORMULATION_MUMPS_OPTIONS` of the states' formulation.  ``hessian``: ``exact`` (the Lagrangian's),
    ``gauss-newton`` (the objective's alone), ``hybrid`` (Gauss-Newton until the objective stagnates, then
    exact) or ``limited-memory`` (:mod:`cardiac_nlp.nlp.pyomo_ipopt`).  ``kkt``: ``blocks`` solves IPOPT's
    KKT systems by eliminating every state through its own Jacobian, the controls by their dense Schur
    complement (:mod:`cardiac_nlp.nlp.block_kkt`; the whole matrix by MKL PARDISO where that structure is
    absent, e.g. a single state; MUMPS for models without states); ``whole`` lets IPOPT factorise the whole
    matrix with MUMPS.  An ``options`` entry ``linear_solver`` overrides both.
    """
    from .pyomo_ipopt import solve_pyomo

    if kkt not in KKT_SOLVERS:
        raise InputError(f"unknown KKT solver {kkt!r}", field="kkt", fix=f"use one of {', '.join(KKT_SOLVERS)}")
    started = time.perf_counter()
    merged = dict(FULL_SPACE_IPOPT_DEFAULTS)
    if mumps_defaults and nlp.states:
        merged.update(FORMULATION_MUMPS_OPTIONS[nlp.states[0].builder.formulation])
    f0 = float(pyo.value(next(nlp.model.component_data_objects(pyo.Objective, active=True))))
    if f0 > 0 and math.isfinite(f0):
        merged["obj_scaling_factor"] = 1.0 / f0
    merged.update(options or {})
    reused = nlp.bridge is not None
    target = nlp.bridge if reused else nlp.model
    _release_forward_memory(nlp)
    raw_warm = warm_start.raw if warm_start is not None else None
    with PauseGC():  # loading ~1e5 primal values and duals into Pyomo is GC-bound otherwise
        res = solve_pyomo(target, merged, hessian=hessian, tee=tee, max_iter=max_iter, history=history,
                          warm_start=raw_warm,
                          coupling_variables=nlp.control_vars if kkt == "blocks" and nlp.states else None)
    nlp.bridge = res.nlp
    model_build = 0.0 if reused else nlp.build_s
    bridge_build = 0.0 if reused else res.nlp.build_seconds
    controls = nlp.controls
    index = {id(v): i for i, v in enumerate(res.nlp.pyomo_variables)}
    cols = [index.get(id(v)) for v in nlp.control_vars]
    zl = np.array([0.0 if c is None else res.z_lower[c] for c in cols])
    zu = np.array([0.0 if c is None else -res.z_upper[c] for c in cols])  # IPOPT sign: >= 0
    m = nlp.control_values()
    multipliers: dict[str, Any] = {"lower": controls.split(zl), "upper": controls.split(zu)}
    if nlp.states:
        multipliers["equilibrium"] = nlp.equilibrium_duals(res)
    counts = {**nlp.counts, **res.counts, **res.nlp.template_counts, "n_variables": res.nlp.n,
              "n_constraints": res.nlp.m, "build_s": model_build + bridge_build, "solve_s": res.ipopt_s,
              "pyomo_build_s": model_build, "bridge_build_s": bridge_build, "linear_solves": res.iterations + 1}
    if "kkt_solves" in counts:  # block elimination: KKT factorisations and the state-sized ones they took
        counts["linear_solves"] = counts["kkt_block_factorizations"] + counts["kkt_general_factorizations"]
        counts["state_factorizations"] = (counts["kkt_block_factorizations"] * counts.get("kkt_blocks", 0)
                                          + counts["kkt_general_factorizations"])
    return FitResult(params=controls.split(m), objective=float(res.objective), status=res.status,
                     message=res.status_msg, success=res.success, iterations=res.iterations,
                     evaluations=res.counts["objective"], gradient_evaluations=res.counts["gradient"],
                     wall_s=time.perf_counter() - started + model_build, multipliers=multipliers,
                     active_bounds=controls.active_bounds(m), history=res.history, space="full",
                     optimizer="ipopt-full-space", report=nlp.report(nlp) if nlp.report else {},
                     counts=counts, settings={"hessian": hessian, "ipopt_options": merged}, nlp=nlp, raw=res)


def _release_forward_memory(nlp: FullSpaceNLP) -> None:
    """Give back what the forward solves of the start keep for their next Newton step (the tangents'
    assembly patterns, the shared PARDISO handles): nothing forward is factorised while IPOPT runs."""
    for problem in {id(st.builder.problem): st.builder.problem for st in nlp.states}.values():
        problem.release_tangent_patterns()
    PardisoFactorization.release_handles()


__all__ = ["StateBuilder", "StateBlock", "LiftedStateBuilder", "LiftedStateBlock", "state_builder", "FORMULATIONS",
           "FORMULATION_MUMPS_OPTIONS",
           "FullSpaceNLP", "new_model", "control_fields", "tally", "solve_full_space", "FULL_SPACE_IPOPT_DEFAULTS",
           "KKT_SOLVERS"]
