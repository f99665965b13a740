#!/usr/bin/env python
"""Newton globalisation and continuation predictors measured on three problems of the package.

* ``lv``: ``cardiac-nlp lv inflate --pressure 1.0`` -- human ventricle (small), reduced HO law with the HO2009
  parameters, basal springs 1 kPa/mm, endocardial pressure 0 -> 1 kPa in 5 steps of 0.2 kPa;
* ``beam``: Land et al. (2015) Problem 1 at k = 1 -- follower pressure 0 -> 0.004 kPa in 4 increments;
* ``cube``: the thesis shear cube, isochoric HO, N = 4 -- one Newton solve from rest (Dirichlet shift 0.3 mm).

For each variant (merit of the line search, predictor of the continuation) the script prints the Newton
iterations per load step, their total, the residual evaluations and the wall time; ``--json`` keeps all.

    python scripts/newton_globalisation.py
    python scripts/newton_globalisation.py --cases lv --json /tmp/globalisation.json
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from cardiac_nlp.benchmarks.land2015 import PROBLEM1_PRESSURE, problem1  # noqa: E402
from cardiac_nlp.mechanics import newton as newton_module  # noqa: E402
from cardiac_nlp.mechanics.newton import ContinuationSolver, NewtonOptions, newton_solve  # noqa: E402

VARIANTS = {
    "plain Newton (no line search), no predictor": dict(line_search=False, predictor="none"),
    "plain Newton (no line search), tangent predictor": dict(line_search=False, predictor="tangent"),
    "monotone ||R|| backtracking, no predictor": dict(merit="residual", predictor="none"),
    "monotone ||R|| backtracking, tangent predictor": dict(merit="residual", predictor="tangent"),
    "natural merit, tangent predictor (default)": dict(merit="natural", predictor="tangent"),
    "natural merit, secant predictor": dict(merit="natural", predictor="secant"),
}


class _Counter:
    """Counts residual evaluations of all Newton solves run inside a block."""

    def __enter__(self):
        self.evaluations = 0
        self._orig = newton_module.newton_solve

        def counted(*a, **k):
            res = self._orig(*a, **k)
            self.evaluations += res.evaluations
            return res
        newton_module.newton_solve = counted
        return self

    def __exit__(self, *exc):
        newton_module.newton_solve = self._orig


def _newton(variant, **kw):
    return NewtonOptions(line_search=variant.get("line_search", True), merit=variant.get("merit", "natural"), **kw)


def case_lv(variant):
    from cardiac_nlp.experiments.lv.model import load_geometry, lv_mechanics
    from cardiac_nlp.experiments.parameter_sets import get_parameter_set

    g = load_geometry(None, geometry="human", size="small")
    pb = lv_mechanics(g, get_parameter_set("ho2009", "ho-ti"), law="ho-ti", spring=1.0, quadrature_degree=4)
    solver = ContinuationSolver(pb, max_increment={"pressure:endo": 0.2}, newton=_newton(variant),
                                predictor=variant["predictor"])
    w, its = None, []
    for k in range(1, 6):
        res = solver.solve({"pressure:endo": [0.2 * k]}, w)
        w = res.w
        its.append(res.iterations)
    return {"dofs": pb.space.n_dofs, "iterations_per_step": its, "halvings": solver.stats["halvings"]}


def case_beam(variant):
    pb = problem1(1)
    solver = ContinuationSolver(pb, max_increment={"pressure:z0": PROBLEM1_PRESSURE / 4},
                                newton=_newton(variant, atol=1e-10, rtol=1e-11, max_iter=30),
                                predictor=variant["predictor"])
    res = solver.solve({"pressure:z0": [PROBLEM1_PRESSURE]})
    from cardiac_nlp.benchmarks.land2015 import PROBLEM1_POINT, evaluate_displacement
    z = float(PROBLEM1_POINT[2] + evaluate_displacement(pb, res.w, PROBLEM1_POINT)[2])
    return {"dofs": pb.space.n_dofs, "iterations_per_step": [res.iterations], "deflection_z": z,
            "load_steps": solver.stats["steps"], "halvings": solver.stats["halvings"]}


def case_cube(variant, n=4):
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from bench_forward import SHIFT, ours_problem  # noqa: F401

    pb = ours_problem(n, "ho")
    target = pb.inputs["dirichlet:x1"].copy()
    pb.inputs = pb.with_inputs({"dirichlet:x1": 0 * target})
    res = newton_solve(pb, pb.zero_state(), pb.with_inputs({"dirichlet:x1": target}),
                       _newton(variant, max_iter=50))
    return {"dofs": pb.space.n_dofs, "iterations_per_step": [res.iterations], "converged": bool(res.converged),
            "damping": res.damping, "cube_evaluations": res.evaluations}


CASES = {"lv": case_lv, "beam": case_beam, "cube": case_cube}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", default="lv,beam,cube")
    ap.add_argument("--variants", default=None, help="comma-separated indices into the variant list (default all)")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    names = list(VARIANTS)
    if args.variants:
        names = [names[int(i)] for i in args.variants.split(",")]
    out = {}
    print(f"load average: {os.getloadavg()[0]:.2f}")
    for case in args.cases.split(","):
        for name in names:
            t0 = time.perf_counter()
            with _Counter() as c:
                try:
                    r = CASES[case](VARIANTS[name])
                except Exception as exc:  # a variant that fails is a result too
                    r = {"error": f"{type(exc).__name__}: {exc}"}
            r["evaluations"] = r.pop("cube_evaluations", c.evaluations)
            r["seconds"] = time.perf_counter() - t0
            out[f"{case}: {name}"] = r
            its = r.get("iterations_per_step")
            print(f"{case:>5} | {name:<50} | iterations {its} total {sum(its) if its else '-'} | evaluations "
                  f"{r['evaluations']} | {r['seconds']:.1f} s" + (f" | {r['error']}" if "error" in r else ""),
                  flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1, default=lambda o: o.tolist() if isinstance(o, np.ndarray) else str(o)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
