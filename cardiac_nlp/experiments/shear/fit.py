"""Fitting the shear parameters (thesis Paper I, §2.2-2.4): one fit, multi-start, mesh continuation.

:func:`fit` runs one fit of a :class:`~cardiac_nlp.experiments.shear.problem.ShearFitProblem` in the reduced
space (:func:`~cardiac_nlp.nlp.minimize.minimize`: IPOPT with the Gauss-Newton or L-BFGS Hessian, or SLSQP;
log-scaled parameters by default) or in the full space
(:func:`~cardiac_nlp.experiments.shear.fullspace.fit_full_space`), and returns a
:class:`~cardiac_nlp.nlp.result.FitResult` with ``report["I_mN"]`` the misfit I (mN).

:func:`multistart` (thesis §2.2.3: P_max = 40, N = 8 sorted uniform points, parameters are successive
differences; K starts; seeded; each start a checkpointed unit of :func:`~cardiac_nlp.runtime.map_units`,
optionally on dask) and :func:`mesh_continuation` (Table 2.2: homogeneous -> N = 1, 2, 4, 6, 8, each level
warm-started from the previous one, one checkpointed unit per level).
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass
from typing import Callable, Mapping, Sequence

import numpy as np

from ...errors import ConvergenceError, InputError
from ...nlp.minimize import minimize
from ...nlp.result import FitResult, jsonable
from ...runtime.parallel import map_units
from ...runtime.threads import limit_threads
from .problem import ShearFitProblem

MULTISTART_UPPER_BOUND = 60.0
MULTISTART_P_MAX = 40.0
CONTINUATION_LEVELS = ("homogeneous", 1, 2, 4, 6, 8)
SPACES = ("reduced", "full")


def misfit_mN(res: FitResult) -> float:
    """I (mN) of a shear fit: the square root of its objective I^2."""
    v = res.objective
    return math.sqrt(max(v, 0.0)) if v is not None and math.isfinite(v) else math.nan


def fit(problem: ShearFitProblem, params0, *, optimizer: str = "ipopt", space: str = "reduced",
        hessian: str = "gauss-newton", options: Mapping | None = None, kkt: str = "blocks",
        **reduced_options) -> FitResult:
    """Fit ``problem`` from ``params0`` with ``optimizer`` (``ipopt`` or ``slsqp``) in ``space``.

    ``hessian``: ``gauss-newton`` (reduced: the misfit's Gauss-Newton matrix; full space: the ``hybrid``
    Lagrangian Hessian, Gauss-Newton until the misfit stagnates and exact after -- 7 instead of 31 IPOPT
    iterations on the Dokos FE N = 2 fit, G = 10) or ``limited-memory`` (L-BFGS in both).  ``options`` go to the optimiser verbatim;
    ``reduced_options`` (``scaling``, ``gradient``, ``fd_step``) to :func:`~cardiac_nlp.nlp.minimize.minimize`;
    ``kkt`` (full space): IPOPT's KKT solver (:func:`~cardiac_nlp.nlp.fullspace.solve_full_space`).
    """
    m0 = problem.clip(problem.param_vector(params0))
    if space == "full":
        from .fullspace import fit_full_space

        if optimizer != "ipopt":
            raise InputError("the full space is solved by IPOPT only", field="optimizer", fix="use --optimizer ipopt")
        return fit_full_space(problem, m0, hessian="limited-memory" if hessian == "limited-memory" else "hybrid",
                              options=options, kkt=kkt)
    if space != "reduced":
        raise InputError(f"unknown space '{space}'", field="space", fix=f"use {' or '.join(SPACES)}")
    if optimizer == "ipopt":
        reduced_options["hessian"] = hessian
    return minimize(problem, m0, method=optimizer, reference=problem.reference, options=options,
                    **reduced_options)


# ----------------------------------------------------------------------------------------------------------
# Multi-start (thesis §2.2.3)
# ----------------------------------------------------------------------------------------------------------

def multistart_points(K: int, n_params: int = 8, seed: int = 0, p_max: float = MULTISTART_P_MAX) -> np.ndarray:
    """K random starts: N = n_params sorted uniform points on [0, P_max], parameters = successive
    differences (p_0 = 0).  Row k depends only on (seed, k): more starts extend the list."""
    if K < 1:
        raise InputError(f"the number of starts must be >= 1, got {K}", field="multistart")
    rng = np.random.default_rng(seed)
    out = np.empty((K, n_params))
    for k in range(K):
        p = np.sort(rng.uniform(0.0, p_max, n_params))
        out[k] = np.diff(np.concatenate([[0.0], p]))
    return out


_PROBLEMS: dict[str, ShearFitProblem] = {}


def problem_from_spec_cached(spec: Mapping) -> ShearFitProblem:
    """One problem per spec and process (FE models are expensive to build; workers reuse them)."""
    key = json.dumps(jsonable(spec), sort_keys=True)
    pb = _PROBLEMS.get(key)
    if pb is None:
        pb = ShearFitProblem.from_spec(spec)
        _PROBLEMS.clear()
        _PROBLEMS[key] = pb
    return pb


def _summary(res: FitResult, start: np.ndarray) -> dict:
    return {"start": np.asarray(start, float).tolist(), "params": res.params, "I_mN": misfit_mN(res),
            "success": bool(res.success), "status": res.status, "message": res.message,
            "evaluations": res.evaluations, "gradient_evaluations": res.gradient_evaluations,
            "iterations": res.iterations, "wall_s": res.wall_s}


def run_multistart_unit(unit: Mapping) -> dict:
    """One start of a multi-start (module level: picklable for dask workers)."""
    if unit.get("threads"):
        limit_threads(int(unit["threads"]))
    pb = problem_from_spec_cached(unit["spec"])
    start = np.asarray(unit["start"], float)
    try:
        res = fit(pb, start, **dict(unit.get("fit", {})))
    except ConvergenceError as exc:  # the start itself is infeasible for the forward model
        return {"start": start.tolist(), "params": None, "I_mN": float("inf"), "success": False,
                "status": None, "message": f"failed: {exc}", "evaluations": 0, "gradient_evaluations": 0,
                "iterations": 0, "wall_s": 0.0}
    return _summary(res, start)


@dataclass
class MultiStartResult:
    starts: np.ndarray
    runs: list  # one dict per start (see _summary)
    best_index: int | None

    @property
    def best(self) -> dict | None:
        return None if self.best_index is None else self.runs[self.best_index]

    @property
    def minima(self) -> np.ndarray:
        """Misfits of all starts (inf for failed ones), sorted."""
        return np.sort([r["I_mN"] if r["I_mN"] is not None else np.inf for r in self.runs])

    def summary(self, tol: float = 1e-3) -> dict:
        finite = self.minima[np.isfinite(self.minima)]
        best = self.best
        near = int(np.sum(finite <= finite[0] * (1 + tol))) if finite.size else 0
        return {"starts": len(self.runs), "converged": int(sum(bool(r["success"]) for r in self.runs)),
                "failed": int(np.sum(~np.isfinite(self.minima))),
                "best_index": self.best_index, "best_I_mN": best["I_mN"] if best else None,
                "best_params": best["params"] if best else None,
                "hits_of_best": near, "minima_sorted": [float(v) if np.isfinite(v) else None for v in self.minima],
                "median_I_mN": float(np.median(finite)) if finite.size else None}


def multistart(problem: ShearFitProblem, K: int = 30, *, seed: int = 0, p_max: float = MULTISTART_P_MAX,
               upper: float = MULTISTART_UPPER_BOUND, fit_options: Mapping | None = None, checkpoint=None,
               workers: int | None = None, scheduler: str | None = None, progress=None,
               threads: int | None = 1) -> MultiStartResult:
    """Multi-start optimisation (thesis §2.2.3) through :func:`~cardiac_nlp.runtime.map_units`.

    Each start is a unit with id ``start-<k>``; with a ``checkpoint`` finished starts are recorded and an
    interrupted run resumes with identical results.  The optimisation uses the upper bound ``upper`` (60).
    """
    pb = ShearFitProblem.from_spec({**problem.spec(), "upper": [upper] * problem.n_params})
    starts = np.clip(multistart_points(K, problem.n_params, seed, p_max), pb.lower, pb.upper)
    spec = pb.spec()
    units = [{"spec": spec, "start": s.tolist(), "fit": dict(fit_options or {}), "threads": threads}
             for s in starts]
    runs = map_units(_unit_function(), units, workers=workers, scheduler=scheduler, checkpoint=checkpoint,
                     progress=progress, ids=[f"start-{k}" for k in range(K)], desc="starts")
    values = [r["I_mN"] if r["I_mN"] is not None and r["params"] is not None else np.inf for r in runs]
    best = int(np.argmin(values)) if np.any(np.isfinite(values)) else None
    return MultiStartResult(starts, runs, best)


def _unit_function():
    # looked up at call time so tests can wrap it (e.g. to simulate an interruption)
    return globals()["run_multistart_unit"]


# ----------------------------------------------------------------------------------------------------------
# Mesh continuation (thesis Table 2.2)
# ----------------------------------------------------------------------------------------------------------

def level_name(level) -> str:
    return "homogeneous" if level in ("homogeneous", "hom", 0) else f"N{int(level)}"


def mesh_continuation(problem: ShearFitProblem, params0, levels: Sequence = CONTINUATION_LEVELS, *,
                      fit_options: Mapping | None = None, checkpoint=None, progress=None,
                      on_level: Callable[[str, FitResult], None] | None = None) -> list[tuple[str, FitResult]]:
    """Fit level by level (homogeneous -> N = 1, 2, 4, ...), each warm-started from the previous optimum.

    ``problem`` supplies data, law, G; each level builds its model.  With a ``checkpoint`` every finished level
    is a unit ``level-<name>`` and a resumed run continues from the last finished level.
    """
    out = []
    m = problem.param_vector(params0)
    bar = progress(len(levels), "levels") if progress else None
    for level in levels:
        name = level_name(level)
        uid = f"level-{name}"
        if checkpoint is not None and uid in checkpoint:
            res = FitResult.from_dict(checkpoint.load(uid))
        else:
            if name == "homogeneous":
                pb = problem.with_model("homogeneous")
            else:
                pb = problem.with_model("fe", int(level))
            res = fit(pb, pb.clip(m), **dict(fit_options or {}))
            res.counts["level"] = name
            res.counts["dofs"] = pb.dofs
            if checkpoint is not None:
                checkpoint.save(uid, res.to_dict())
        m = problem.param_vector(res.params)
        out.append((name, res))
        if on_level:
            on_level(name, res)
        if bar:
            bar.update(1)
    if bar:
        bar.close()
    return out


__all__ = ["fit", "misfit_mN", "multistart", "multistart_points", "run_multistart_unit", "MultiStartResult",
           "mesh_continuation", "level_name", "MULTISTART_UPPER_BOUND", "MULTISTART_P_MAX", "CONTINUATION_LEVELS"]
