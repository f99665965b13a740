"""One LV contraction state in full space: gamma and the state as variables of one Pyomo NLP.

The state block comes from :func:`~cardiac_nlp.nlp.fullspace.state_builder`: by default the grey-box
formulation (the state's dofs and gamma are the only variables; equilibrium with follower pressure and base
springs served by the forward solver's compiled kernels), or ``formulation="lifted"`` (the lifted Taylor-Hood
residual in the fibre frame, the material constants folded into the law; the pure-Pyomo cross-check).
gamma is a P1 control field; the state's observations are the cavity volume (eq. 3.13) and the segment strains (eq. 3.11, linear
in the state).  The objective is eq. 3.16 plus the gradient regulariser lam gamma^T K gamma.  The duals of the
equilibrium rows are the reduced adjoint state (:func:`compare_duals`).
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import pyomo.environ as pyo
from pyomo.common.gc_manager import PauseGC

from ...errors import InputError
from ...nlp.controls import Controls
from ...nlp.fullspace import FullSpaceNLP, control_fields, new_model, solve_full_space, state_builder, tally
from ...nlp.result import FitResult
from .contraction import LVContractionProblem, lv_reduced_gradient


@dataclass
class ContractionFullSpace(FullSpaceNLP):
    """The full-space NLP of one contraction state (``problem`` it was built for)."""

    problem: LVContractionProblem | None = None

    def gamma(self) -> np.ndarray:
        return self.control_values()

    def state_vector(self) -> np.ndarray:
        return self.states[0].state_vector()


def _report(nlp: ContractionFullSpace) -> dict:
    w = nlp.state_vector()
    return {"parts": nlp.problem.objective_parts(w, nlp.gamma()), "w": w}


def build_full_space(problem: LVContractionProblem, gamma0=None, w0=None, *,
                     formulation: str = "greybox") -> ContractionFullSpace:
    """The Pyomo model of one contraction state, started at the forward solution for ``gamma0`` (``w0`` if
    given); ``formulation``: ``greybox`` or ``lifted`` (:func:`~cardiac_nlp.nlp.fullspace.state_builder`)."""
    with PauseGC():  # millions of small expression objects: the cyclic GC would rescan the model
        return _build(problem, gamma0, w0, formulation)


def _build(problem: LVContractionProblem, gamma0, w0, formulation) -> ContractionFullSpace:
    started = time.perf_counter()
    pb = problem.mechanics
    if problem.representation != "regional":
        raise InputError("the full-space contraction model has one gamma per vertex",
                         field="representation", fix="use the reduced space for the global gamma")
    nv = problem.n_gamma
    g0 = np.zeros(nv) if gamma0 is None else np.broadcast_to(np.asarray(gamma0, float), (nv,)).copy()
    if w0 is None:
        w0 = problem.forward(g0).w
    controls = Controls([("gamma", nv)], lower=0.0, upper=problem.gamma_max)
    model, gam = new_model("lv_contraction_fullspace", controls, g0)
    builder = state_builder(pb, ("gamma",), formulation=formulation)
    model.state = pyo.Block()
    state = builder.add_state(model.state, "contraction", problem.inputs(g0), w0, control_fields(controls, gam))
    mask = problem.strain_mask
    B, offset, obs = problem.strain.B[mask], problem.strain.offset[mask], problem.eps_obs[mask]
    if problem.whitening is not None:  # whitened strains M eps = (M B) w + M offset against M eps_obs
        M = problem.whitening
        B, offset, obs = M @ B, M @ offset, M @ obs
    eps = state.linear_observation("eps", B, offset)
    reg = problem.K_reg.tocoo()
    a = problem.alpha
    data = (1 - a) * sum((float(e) - eps[i]) ** 2 for i, e in enumerate(obs))
    if problem.has_volume:
        V = state.cavity_volume(problem.volume, name="V")
        data = data + a * ((problem.V_obs - V) / problem.V_obs) ** 2
    model.misfit = pyo.Objective(expr=(
        data + problem.lam * sum(float(v) * gam[i] * gam[j] for i, j, v in zip(reg.row, reg.col, reg.data))),
        sense=pyo.minimize)
    counts = tally(controls, [state])
    counts["formulation"] = formulation
    if formulation == "lifted":
        counts["n_aux"] = builder.law.n_aux
    return ContractionFullSpace(model, controls, gam, [state], counts, time.perf_counter() - started,
                                report=_report, problem=problem)


def fit_full_space(problem: LVContractionProblem, gamma0=None, *, nlp: ContractionFullSpace | None = None,
                   warm_start: FitResult | None = None, formulation: str = "greybox", **solve_options) -> FitResult:
    """Full-space IPOPT (exact Hessian by default) of one contraction state from ``gamma0``.

    ``nlp`` (or the ``nlp`` of ``warm_start``) is a compiled model to re-solve from its current values;
    otherwise one of ``formulation`` is built (:func:`build_full_space`).  ``solve_options`` go to
    :func:`~cardiac_nlp.nlp.fullspace.solve_full_space`.
    """
    if nlp is None and warm_start is not None:
        nlp = warm_start.nlp
    if nlp is None:
        nlp = build_full_space(problem, gamma0, formulation=formulation)
    return solve_full_space(nlp, warm_start=warm_start, **solve_options)


def compare_duals(problem: LVContractionProblem, fit: FitResult) -> dict[str, float]:
    """Equilibrium duals of a full-space fit vs the reduced adjoint at the same gamma."""
    _, _, lam, _ = lv_reduced_gradient(problem, np.asarray(fit.params["gamma"], float))
    duals = fit.multipliers["equilibrium"]["contraction"]
    scale = float(duals @ lam / max(lam @ lam, 1e-300))
    norm = float(np.linalg.norm(lam))
    return {"scale": scale, "relative_error": float(np.linalg.norm(duals - lam) / max(norm, 1e-300)),
            "adjoint_norm": norm}


__all__ = ["ContractionFullSpace", "build_full_space", "fit_full_space", "compare_duals"]
