"""Fitting one LV contraction state in either space: :func:`fit_contraction` -> FitResult."""
from __future__ import annotations

from typing import Mapping

import numpy as np

from ...errors import InputError
from ...nlp.minimize import minimize
from ...nlp.result import FitResult
from .contraction import ContractionMisfit, LVContractionProblem
from .contraction_fullspace import fit_full_space

SPACES = ("reduced", "full")


def fit_contraction(problem: LVContractionProblem, gamma0=None, *, space: str = "reduced",
                    hessian: str | None = None, options: Mapping | None = None, **solve_options) -> FitResult:
    """Fit gamma from ``gamma0`` (default 0; a number or one value per vertex) in ``space``.

    Reduced: IPOPT with L-BFGS (``hessian`` default ``limited-memory``) on gamma itself (no scaling: gamma
    may sit at its zero bound).  Full: :func:`~cardiac_nlp.experiments.lv.contraction_fullspace.fit_full_space`
    (exact Hessian by default).  ``options`` go to IPOPT; ``report["parts"]`` holds the objective's parts and
    ``report["w"]`` the state at the optimum.
    """
    n = problem.n_gamma
    g0 = np.zeros(n) if gamma0 is None else np.broadcast_to(np.asarray(gamma0, float), (n,)).copy()
    if space == "full":
        return fit_full_space(problem, g0, hessian=hessian or "exact", options=options, **solve_options)
    if space != "reduced":
        raise InputError(f"unknown space '{space}'", field="space", fix=f"use {' or '.join(SPACES)}")
    rf = ContractionMisfit(problem)
    res = minimize(rf, g0, method="ipopt", hessian=hessian or "limited-memory", scaling="none",
                   options={"max_iter": 3000, **dict(options or {})}, **solve_options)
    res.report["w"] = rf.state(np.asarray(res.params["gamma"], float))
    return res


def lv_state_residual(problem: LVContractionProblem, fit: FitResult) -> float:
    """max |R_F(w, gamma)| of the forward solver at a fit's state and gamma."""
    gamma = np.asarray(fit.params["gamma"], float)
    return float(np.abs(problem.mechanics.residual(fit.report["w"], problem.inputs(gamma))).max())


__all__ = ["fit_contraction", "lv_state_residual", "SPACES"]
