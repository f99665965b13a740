"""The outcome of every fit, reduced or full space, IPOPT or SLSQP: :class:`FitResult`.

=========================  ====================================================================================
``params``                 the controls at the optimum by name, physical units: a float per scalar block, a
                           list per field block
``objective``              J at ``params`` (the problem's own objective, e.g. I^2 in mN^2 for the shear fit)
``status``                 IPOPT's ApplicationReturnStatus (0 solved, 1 acceptable, ...); ``None`` for SciPy
``message``                the optimiser's message
``success``                converged (IPOPT status 0 or 1; SciPy's success flag)
``iterations``             optimiser iterations
``evaluations``            objective evaluations (reduced space: distinct points at which all states were
                           solved; full space: objective callbacks, each covering all states at once)
``gradient_evaluations``   gradient evaluations (same conventions)
``wall_s``                 wall-clock seconds of the whole fit (model building included)
``multipliers``            ``{"lower": {name: z}, "upper": {name: z}}`` bound multipliers in IPOPT's signs
                           (both >= 0) and physical units, i.e. |dJ/dm| at an active bound and zero where
                           inactive; the full space adds ``"equilibrium"``: the duals of each state's
                           equilibrium rows (= the reduced path's adjoint states)
``active_bounds``          names of the control entries at a bound
``history``                one dict per optimiser iteration (``iter``, ``objective``, ``inf_du``, ...)
``space``, ``optimizer``   ``"reduced"`` / ``"full"``; ``"ipopt-lbfgs"``, ``"ipopt-gauss-newton"``,
                           ``"ipopt-exact"``, ``"slsqp"``, ``"ipopt-full-space"``
``report``                 the problem's quantities at the optimum (e.g. ``I_mN``, misfit parts)
``counts``                 sizes and costs: ``n_variables``, ``n_constraints``, ``linear_solves``,
                           ``build_s``, ``solve_s``, forward-model counters, ...
``settings``               what the fit was run with (optimiser options, scaling)
=========================  ====================================================================================

``nlp``, ``raw`` and the equilibrium duals are not serialised by :meth:`FitResult.to_dict`; ``nlp`` and ``raw`` keep the compiled full-space model and the raw solver result of a
full-space fit, for re-solves and warm starts.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from typing import Any, Mapping

import numpy as np


@dataclass
class FitResult:
    """Outcome of one fit; see the module docstring for the fields."""

    params: dict
    objective: float
    status: int | None = None
    message: str = ""
    success: bool = False
    iterations: int = 0
    evaluations: int = 0
    gradient_evaluations: int = 0
    wall_s: float = 0.0
    multipliers: dict = field(default_factory=dict)
    active_bounds: list = field(default_factory=list)
    history: list = field(default_factory=list)
    space: str = "reduced"
    optimizer: str = ""
    report: dict = field(default_factory=dict)
    counts: dict = field(default_factory=dict)
    settings: dict = field(default_factory=dict)
    nlp: Any = field(default=None, repr=False, compare=False)
    raw: Any = field(default=None, repr=False, compare=False)

    @property
    def x(self) -> np.ndarray:
        """The controls as one vector (blocks in ``params`` order)."""
        return np.concatenate([np.atleast_1d(np.asarray(v, float)) for v in self.params.values()])

    def to_dict(self) -> dict:
        """JSON-able form (without ``nlp``, ``raw`` and the per-state equilibrium duals)."""
        out = {f.name: getattr(self, f.name) for f in fields(self) if f.name not in ("nlp", "raw")}
        out["multipliers"] = {k: v for k, v in self.multipliers.items() if k != "equilibrium"}
        return jsonable(out)

    @classmethod
    def from_dict(cls, d: Mapping) -> "FitResult":
        known = {f.name for f in fields(cls)} - {"nlp", "raw"}
        return cls(**{k: v for k, v in d.items() if k in known})


def jsonable(v):
    """``v`` with numpy values as Python ones, tuples as lists and non-finite floats as None."""
    if isinstance(v, Mapping):
        return {str(k): jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [jsonable(x) for x in v]
    if isinstance(v, np.ndarray):
        return jsonable(v.tolist())
    if isinstance(v, np.generic):
        return jsonable(v.item())
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


__all__ = ["FitResult", "jsonable"]
