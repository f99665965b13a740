#!/usr/bin/env python
"""Memory and time of the reduced driver with thousands of bound-constrained controls (L-BFGS).

Two parts, each run in its own subprocess so that the peak resident memory (``ru_maxrss``) is that of one fit:

* ``field``: a smoothed bound-constrained field J(m) = 1/2 |m - c|^2 + mu/2 |D m|^2, m in [0, 0.9], for
  n = 2,500 .. 40,000 controls (the test suite's stand-in for a contraction field): the growth of the peak
  RSS during the fit divided by n (bytes per control) must stay flat -- O(n) memory, no n x n matrix (which
  would be 50 MB at n = 2,500 and 12.8 GB at n = 40,000) -- and the time per IPOPT iteration is reported;
* ``lv``: the contraction field gamma (one control per vertex) of one LV state on the medium human-sized
  ellipsoid (2,668 vertices, 57,877 dofs) with the adjoint gradient, L-BFGS for ``--lv-iterations``
  iterations: peak RSS before and after the fit, objective decrease, evaluations, seconds per evaluation.

    PYTHONPATH=. python scripts/bench_reduced_driver.py                 # field sizes only (about a minute)
    PYTHONPATH=. python scripts/bench_reduced_driver.py --lv --lv-iterations 10
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
import tracemalloc
from pathlib import Path

for _k in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ.setdefault(_k, "1")


def _rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def field_worker(n: int) -> dict:
    import numpy as np
    import scipy.sparse as sp

    from cardiac_nlp.nlp.controls import Controls
    from cardiac_nlp.nlp.minimize import minimize_ipopt
    from cardiac_nlp.nlp.reduced import Evaluation, ReducedFunctional

    class SmoothedField(ReducedFunctional):
        def __init__(self, n, mu=2.0):
            super().__init__(Controls([("gamma", n)], lower=0.0, upper=0.9))
            self.c = np.random.default_rng(0).uniform(-0.5, 1.5, n)
            D = sp.diags([-np.ones(n - 1), np.ones(n - 1)], [0, 1], shape=(n - 1, n), format="csr")
            self.H = (sp.identity(n, format="csr") + mu * (D.T @ D)).tocsr()

        def compute(self, m, *, gradient, gauss_newton):
            value = 0.5 * float(m @ (self.H @ m)) - float(self.c @ m) + 0.5 * float(self.c @ self.c)
            return Evaluation(value, self.H @ m - self.c if gradient else None)

    minimize_ipopt(SmoothedField(10), np.full(10, 0.45), scaling="none")  # load IPOPT and MUMPS first
    rf = SmoothedField(n)
    rf(np.full(n, 0.45))
    before = _rss_mb()
    t0 = time.perf_counter()
    res = minimize_ipopt(rf, np.full(n, 0.45), scaling="none", options={"tol": 1e-9, "max_iter": 60})
    wall = time.perf_counter() - t0
    after = _rss_mb()
    return {"n": n, "iterations": res.iterations, "status": res.status, "wall_s": wall,
            "s_per_iteration": wall / max(res.iterations, 1), "rss_before_mb": before, "rss_after_mb": after,
            "growth_mb": after - before, "bytes_per_control": (after - before) * 2 ** 20 / n,
            "dense_matrix_mb": 8.0 * n * n / 2 ** 20}


def lv_worker(iterations: int) -> dict:
    import numpy as np

    from cardiac_nlp.experiments.lv import contraction as lv
    from cardiac_nlp.nlp.minimize import minimize_ipopt
    from cardiac_nlp.runtime.threads import limit_threads

    limit_threads(1)
    t0 = time.perf_counter()
    problem = lv.make_lv_problem(resolution=(21, 36, 3), geometry="human", pressure=1.0)
    setup_s = time.perf_counter() - t0
    rf = lv.ContractionMisfit(problem)
    g0 = np.full(problem.n_gamma, 0.02)
    f0 = rf(g0)
    rf.gradient(g0)
    minimize_ipopt(rf, g0, scaling="none", options={"max_iter": 0})  # load IPOPT and MUMPS first
    before = _rss_mb()
    tracemalloc.start()
    t0 = time.perf_counter()
    res = minimize_ipopt(rf, g0, scaling="none", options={"max_iter": iterations, "tol": 1e-10})
    wall = time.perf_counter() - t0
    held = _held_by_layer(tracemalloc.take_snapshot())
    tracemalloc.stop()
    after = _rss_mb()
    gamma = np.asarray(res.params["gamma"])
    return {"controls": problem.n_gamma, "dofs": problem.mechanics.space.n_dofs, "setup_s": setup_s,
            "iterations": res.iterations, "evaluations": res.evaluations,
            "gradient_evaluations": res.gradient_evaluations, "newton_iterations": res.counts["model"],
            "objective_start": f0, "objective_end": res.objective, "wall_s": wall,
            "s_per_evaluation": wall / max(res.evaluations, 1), "rss_before_mb": before, "rss_after_mb": after,
            "growth_mb": after - before, "dense_matrix_mb": 8.0 * problem.n_gamma ** 2 / 2 ** 20,
            "held_mb_by_layer": held,
            "gamma_range": [float(gamma.min()), float(gamma.max())],
            "gamma_err_vs_truth": float(np.abs(gamma - problem.gamma_true).max()), "status": res.status}


def _held_by_layer(snapshot) -> dict:
    """Python-heap memory still held after the fit (numpy arrays included), in MB, by package layer of the
    line that allocated it: what the optimisation layer keeps versus the forward model's caches."""
    out: dict[str, float] = {}
    for stat in snapshot.statistics("filename"):
        name = stat.traceback[0].filename.replace("\\", "/")
        layer = name.split("cardiac_nlp/")[1].split("/")[0] if "cardiac_nlp/" in name else "other"
        out[layer] = out.get(layer, 0.0) + stat.size / 2 ** 20
    return {k: round(v, 2) for k, v in sorted(out.items(), key=lambda kv: -kv[1])}


def run_child(args: list[str]) -> dict:
    out = subprocess.run([sys.executable, str(Path(__file__).resolve()), "--worker", *args], capture_output=True,
                         text=True, env={**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])})
    if out.returncode != 0:
        return {"error": out.stderr[-2000:]}
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", default="2500,10000,40000", help="field sizes n")
    ap.add_argument("--lv", action="store_true", help="also the LV gamma field on the medium human mesh")
    ap.add_argument("--lv-iterations", type=int, default=10)
    ap.add_argument("--json", help="write the results here")
    ap.add_argument("--worker", nargs="+", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        kind, value = args.worker[0], int(args.worker[1])
        print(json.dumps(field_worker(value) if kind == "field" else lv_worker(value)))
        return 0
    print(f"load average at start: {os.getloadavg()}")
    results = {"field": [], "lv": None}
    print(f"{'n':>7s} {'iter':>5s} {'wall_s':>8s} {'s/iter':>7s} {'RSS growth MB':>14s} {'bytes/control':>14s} "
          f"{'n x n MB':>10s}")
    for n in [int(v) for v in args.sizes.split(",") if v]:
        r = run_child(["field", str(n)])
        results["field"].append(r)
        if "error" in r:
            print(f"{n:7d} error: {r['error'][-300:]}")
            continue
        print(f"{n:7d} {r['iterations']:5d} {r['wall_s']:8.2f} {r['s_per_iteration']:7.3f} {r['growth_mb']:14.1f} "
              f"{r['bytes_per_control']:14.0f} {r['dense_matrix_mb']:10.0f}")
    if args.lv:
        r = run_child(["lv", str(args.lv_iterations)])
        results["lv"] = r
        print(json.dumps(r, indent=1))
    print(f"load average at end: {os.getloadavg()}")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
