#!/usr/bin/env python
"""Full space vs the reduced space (L-BFGS and Gauss-Newton) on the shear cube (Paper I) and an LV state.

Every (case, path) runs in its own subprocess (``--worker``); the parent reads the child's peak resident
memory and CPU time from ``os.wait4`` (the rusage of exactly that child) and the child's own timings and
counters from a JSON file.  All paths of a case start from the same point:

* ``shear-homogeneous``: homogeneous cube, G = 40 (thesis), ho2009 start, Dokos data;
* ``shear-fe-n<N>`` (or ``shear-fe-n<N>-g<G>``): Taylor-Hood N x N x N cube, quadrature degree 2 in every
  path (keeps the full-space NLP small), G = ``--gauss-fe`` (default 10) or the ``-g<G>`` suffix Gauss
  points per mode;
* ``lv-coarse``: one contraction state of the coarse prolate-ellipsoid LV (86 gamma unknowns), synthetic data;
* ``lv-paper2-<NL>x<NC>x<NT>`` (e.g. ``lv-paper2-4x8x1``, 62 vertices) and ``lv-paper2-small`` (687
  vertices): the first contraction point of the Paper II synthetic cycle (human-sized ellipsoid, a = 1.291
  kPa, ..., 4.8 kPa, apex wave) with alpha = 0.8, lambda = 0.01, started from the passive state at gamma = 0 --
  the problem the 8-point workflow solves, on meshes the full space can hold.

Paths: ``full`` -- :func:`cardiac_nlp.experiments.shear.fit.fit` with ``space="full"`` /
:func:`cardiac_nlp.experiments.lv.contraction.fit_contraction` (the grey-box formulation: states and
parameters only, equilibrium served by the compiled kernels; hybrid / exact Hessian; IPOPT's KKT systems
solved by eliminating each state through its own Jacobian, :mod:`cardiac_nlp.nlp.block_kkt`);
``full-mumps`` -- the same NLP with the whole KKT matrix factorised by IPOPT's MUMPS (settings of
:data:`cardiac_nlp.nlp.fullspace.FORMULATION_MUMPS_OPTIONS`); ``reduced-lbfgs`` and ``reduced-gn`` -- the reduced driver
:func:`cardiac_nlp.nlp.minimize.minimize_ipopt` with IPOPT's L-BFGS or the misfit's Gauss-Newton matrix
(log-scaled parameters).  The comparison always includes both reduced Hessians: Gauss-Newton is the best
reduced method on the shear fits.

Columns: ``lin.solves`` are the full space's KKT factorisations and the reduced path's Newton and adjoint
solves; ``state_fact`` the state-sized factorisations (block elimination: KKT factorisations x states;
reduced: Newton iterations, each at most one).

Output: a table on stdout and, with ``--json PATH``, ``{"cases": [{"case", "full", "reduced-lbfgs",
"reduced-gn", "ratio_over_full": {path: {...}}}]}`` (rewritten after every case).  Children run
single-threaded (``OMP_NUM_THREADS=1`` etc., ``--threads``): on the shared 2-core machine the OpenMP point
kernels were 8x slower with the default thread count.

    PYTHONPATH=. python scripts/compare_full_vs_reduced.py --json /tmp/full_compare.json
    PYTHONPATH=. python scripts/compare_full_vs_reduced.py --cases shear-homogeneous,shear-fe-n1 --gauss-fe 4
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

DEFAULT_CASES = ("shear-homogeneous", "shear-fe-n1", "shear-fe-n2", "shear-fe-n3-g3", "lv-coarse", "lv-paper2-4x8x1")
PATHS = ("full", "full-mumps", "reduced-lbfgs", "reduced-gn")
KEYS = ("params", "objective", "iterations", "wall_s", "peak_mem_mb", "n_variables", "n_constraints",
        "function_evaluations", "gradient_evaluations", "linear_solves", "state_factorizations", "build_s")


# ------------------------------------------------------------------------------------------------ worker
def _shear_problem(case: str, args):
    from cardiac_nlp.experiments.shear.data import load_builtin_dokos
    from cardiac_nlp.experiments.shear.problem import ShearFitProblem

    data = load_builtin_dokos()
    if case == "shear-homogeneous":
        kind, n, G = "homogeneous", 1, args.gauss_hom
    else:  # shear-fe-n<N> or shear-fe-n<N>-g<G>
        kind, G = "fe", args.gauss_fe
        tail = case.split("shear-fe-n", 1)[1]
        if "-g" in tail:
            tail, g = tail.split("-g", 1)
            G = int(g)
        n = int(tail)
    opts = {"quadrature_degree": args.quadrature_degree} if kind == "fe" else {}
    lower = 0.01 if kind == "fe" else 1e-4
    return ShearFitProblem(data, kind, n, args.law, gauss=G, lower=lower, upper=args.upper,
                           model_options=opts), G


def _lv_problem(case: str, args):
    """(one LV contraction state, gamma start) of an ``lv-*`` case (see the module docstring)."""
    from cardiac_nlp.experiments.lv import contraction as lvc
    from cardiac_nlp.experiments.lv import contraction_synthetic as cs

    if case == "lv-coarse":
        return lvc.make_lv_problem(), args.gamma0
    tail = case.split("lv-paper2-", 1)[1]
    if tail in ("small", "medium", "large"):
        model = lvc.contraction_model(size=tail)
    else:
        model = lvc.contraction_model(size=None, resolution=tuple(int(v) for v in tail.split("x")))
    pressures = cs.PAPER2_PRESSURES[:4]
    gamma = cs.wave_gamma(model, len(pressures), 3)
    states, volumes, strains = cs.simulate(model, pressures, gamma)
    k = 3
    problem = lvc.contraction_problem(model, pressure=pressures[k], volume_mL=volumes[k],
                                      strains=model.strain.values(states[k]), alpha=0.8, lam=0.01)
    problem.w_passive = states[k - 1]  # equilibrium at gamma = 0 and the same pressure (4.8 kPa)
    problem.gamma_true = gamma[k]
    return problem, 0.0


def _newton_iterations(model_stats):
    """The reduced path's Newton iterations (each at most one state factorisation)."""
    return model_stats.get("newton_iterations") if isinstance(model_stats, dict) else None


def _row(r, setup_s: float, **extra) -> dict:
    """The comparison's columns from a FitResult."""
    c = r.counts
    return {"params": r.params, "objective": r.objective, "iterations": r.iterations, "wall_s": r.wall_s,
            "n_variables": c.get("n_variables"), "n_constraints": c.get("n_constraints"),
            "function_evaluations": r.evaluations, "gradient_evaluations": r.gradient_evaluations,
            "linear_solves": c.get("linear_solves"), "build_s": c.get("build_s", 0.0),
            "state_factorizations": c.get("state_factorizations", _newton_iterations(c.get("model"))),
            "kkt": {k: v for k, v in c.items() if k.startswith("kkt_")},
            "solve_s": c.get("solve_s", r.wall_s), "setup_s": setup_s, "status": r.status, "status_msg": r.message,
            "optimizer": r.optimizer, **extra}


def run_worker(case: str, path: str, args) -> dict:
    """One (case, path): path is ``full``, ``reduced-lbfgs`` or ``reduced-gn``."""
    t_start = time.perf_counter()
    opts = {"tol": args.tol, "max_iter": args.max_iter}
    if args.max_wall:
        opts["max_wall_time"] = float(args.max_wall)
    hessian = {"full": None, "full-mumps": None, "reduced-lbfgs": "limited-memory",
               "reduced-gn": "gauss-newton"}[path]
    full = path.startswith("full")
    kkt = {"kkt": "whole"} if path == "full-mumps" else {}
    if case.startswith("lv-"):
        from cardiac_nlp.experiments.lv import contraction_fit as lv

        problem, gamma0 = _lv_problem(case, args)
        setup_s = time.perf_counter() - t_start
        r = lv.fit_contraction(problem, gamma0, space="full" if full else "reduced", hessian=hessian,
                               options=opts, **kkt)
        return _row(r, setup_s, state_residual=lv.lv_state_residual(problem, r),
                    objective_parts=r.report["parts"], n_gamma=problem.n_gamma)

    from cardiac_nlp.experiments.parameter_sets import get_parameter_set
    from cardiac_nlp.experiments.shear import fit as sf
    from cardiac_nlp.experiments.shear import fullspace as sfs

    problem, G = _shear_problem(case, args)
    m0 = get_parameter_set("ho2009", args.law)
    setup_s = time.perf_counter() - t_start
    if full:
        r = sf.fit(problem, m0, space="full", options=opts, **kkt)
        extra = {}
        if r.nlp.states:
            extra["state_residual"] = max(sfs.state_residuals(r.nlp).values())
        return _row(r, setup_s, I_mN=sf.misfit_mN(r), gauss_points=G,
                    pyomo_build_s=r.counts.get("pyomo_build_s"), bridge_build_s=r.counts.get("bridge_build_s"),
                    forward_init_s=r.counts.get("forward_init_s"), **extra)
    r = sf.fit(problem, m0, hessian=hessian, options=opts)
    return _row(r, setup_s, I_mN=sf.misfit_mN(r), gauss_points=G, hessian=hessian, model_stats=r.counts["model"])


def _json_value(v):
    """JSON form of numpy values in a result (arrays as lists, e.g. the LV gamma field)."""
    return v.tolist() if hasattr(v, "tolist") else float(v)


# ------------------------------------------------------------------------------------------------ parent
def child_env(threads: int) -> dict:
    env = dict(os.environ)
    for k in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "CARDIAC_NLP_THREADS"):
        env[k] = str(threads)
    root = str(Path(__file__).resolve().parent.parent)
    env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return env


def run_child(case: str, path: str, args, worker_args: list[str]) -> dict:
    """Run one (case, path) in a subprocess; returns its JSON result plus peak_mem_mb and cpu_s."""
    with tempfile.NamedTemporaryFile(prefix="full_compare_", suffix=".json", delete=False) as fh:
        out = fh.name
    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", case, path, "--out", out, *worker_args]
    started = time.perf_counter()
    with tempfile.TemporaryFile("w+") as log:
        proc = subprocess.Popen(cmd, env=child_env(args.threads), stdout=log, stderr=subprocess.STDOUT, text=True)
        # wait4 (not Popen.wait) gives the rusage of exactly this child: its own peak RSS and CPU time
        _, status, usage = os.wait4(proc.pid, 0)
        proc.returncode = os.waitstatus_to_exitcode(status)
        log.seek(0)
        stderr = stdout = log.read()
    wall = time.perf_counter() - started
    result: dict = {}
    try:
        result = json.loads(Path(out).read_text())
    except (OSError, ValueError):
        result = {"error": (stderr or stdout)[-2000:]}
    finally:
        Path(out).unlink(missing_ok=True)
    if proc.returncode != 0 and "error" not in result:
        result["error"] = stderr[-2000:]
    result["peak_mem_mb"] = usage.ru_maxrss / 1024.0  # Linux: kilobytes
    result["cpu_s"] = usage.ru_utime + usage.ru_stime
    result["process_wall_s"] = wall
    for k in KEYS:
        result.setdefault(k, None)
    return result


def _ratio(a, b):
    if a is None or b is None or not isinstance(a, (int, float)) or not isinstance(b, (int, float)) or b == 0:
        return None
    return a / b


def _fmt(v, spec=".3g"):
    if v is None:
        return "-"
    if isinstance(v, float):
        return format(v, spec)
    return str(v)


def print_table(cases: list[dict]) -> None:
    cols = ("path", "status", "objective", "iter", "f-evals", "lin.solves", "state_fact", "n_var", "n_con",
            "build_s", "wall_s", "cpu_s", "peak_MB")
    print(f"{'case':18s} " + " ".join(f"{c:>13s}" for c in cols))
    for c in cases:
        for path in PATHS:
            r = c.get(path) or {}
            vals = (path, r.get("status"), r.get("objective"), r.get("iterations"), r.get("function_evaluations"),
                    r.get("linear_solves"), r.get("state_factorizations"), r.get("n_variables"), r.get("n_constraints"), r.get("build_s"),
                    r.get("wall_s"), r.get("cpu_s"), r.get("peak_mem_mb"))
            print(f"{c['case']:18s} " + " ".join(f"{_fmt(v):>13s}" for v in vals))
        for path, q in c["ratio_over_full"].items():
            print(f"{'':18s}   {path}/full: wall {_fmt(q.get('wall_s'))}, cpu {_fmt(q.get('cpu_s'))}, "
                  f"memory {_fmt(q.get('peak_mem_mb'))}, objective {_fmt(q.get('objective'), '.10g')}, "
                  f"max |param rel diff| {_fmt(agreement(c['full'], c[path])['params_max_rel_diff'])}")


def agreement(full: dict, reduced: dict) -> dict:
    pf, pr = full.get("params") or {}, reduced.get("params") or {}
    diffs = []
    for k, v in pf.items():
        a = v if isinstance(v, list) else [v]
        b = pr.get(k)
        if b is None:
            continue
        b = b if isinstance(b, list) else [b]
        scale = max(max(abs(x) for x in a), 1e-12)
        diffs.extend(abs(x - y) / (scale if isinstance(v, list) else max(abs(x), 1e-12)) for x, y in zip(a, b))
    fo, ro = full.get("objective"), reduced.get("objective")
    return {"params_max_rel_diff": max(diffs) if diffs else None,
            "objective_rel_diff": (abs(fo - ro) / abs(fo)) if fo and ro is not None else None}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", help="write the comparison JSON here")
    ap.add_argument("--cases", default=",".join(DEFAULT_CASES),
                    help="comma list of shear-homogeneous, shear-fe-n<N>, lv-coarse, lv-paper2-<NL>x<NC>x<NT>, "
                         "lv-paper2-small")
    ap.add_argument("--gauss-fe", type=int, default=10, help="Gauss points per mode of the FE cases")
    ap.add_argument("--gauss-hom", type=int, default=40, help="Gauss points per mode, homogeneous case")
    ap.add_argument("--quadrature-degree", type=int, default=2)
    ap.add_argument("--law", default="ho")
    ap.add_argument("--upper", type=float, default=60.0)
    ap.add_argument("--tol", type=float, default=1e-8)
    ap.add_argument("--max-iter", type=int, default=1000)
    ap.add_argument("--max-wall", type=float, default=0.0, help="IPOPT max_wall_time per path (0: none)")
    ap.add_argument("--gamma0", type=float, default=0.02, help="LV start: constant gamma")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--paths", default=",".join(PATHS), help=f"comma list of {', '.join(PATHS)}")
    ap.add_argument("--worker", nargs=2, metavar=("CASE", "PATH"), help=argparse.SUPPRESS)
    ap.add_argument("--out", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)

    if args.worker:
        case, path = args.worker
        try:
            result = run_worker(case, path, args)
        except Exception as exc:  # reported by the parent
            import traceback

            result = {"error": f"{type(exc).__name__}: {exc}", "traceback": traceback.format_exc()[-3000:]}
        Path(args.out).write_text(json.dumps(result, default=_json_value))
        return 0

    worker_args = ["--gauss-fe", str(args.gauss_fe), "--gauss-hom", str(args.gauss_hom), "--quadrature-degree",
                   str(args.quadrature_degree), "--law", args.law, "--upper", str(args.upper), "--tol",
                   str(args.tol), "--max-iter", str(args.max_iter), "--max-wall", str(args.max_wall),
                   "--gamma0", str(args.gamma0)]
    cases = []
    paths = [p for p in args.paths.split(",") if p]
    for case in [c.strip() for c in args.cases.split(",") if c.strip()]:
        entry = {"case": case}
        for path in PATHS:
            if path in paths:
                print(f"[{time.strftime('%H:%M:%S')}] {case} / {path} ...", flush=True)
                entry[path] = run_child(case, path, args, worker_args)
                if entry[path].get("error"):
                    print(f"    error: {entry[path]['error'][:500]}", flush=True)
            else:
                entry[path] = {k: None for k in KEYS}
        entry["ratio_over_full"] = {
            path: {k: _ratio(entry[path].get(k), entry["full"].get(k))
                   for k in ("wall_s", "peak_mem_mb", "cpu_s", "iterations", "objective")}
            for path in PATHS if path != "full"}
        cases.append(entry)
        if args.json:
            Path(args.json).write_text(json.dumps({"cases": cases}, indent=1, default=_json_value))
    print_table(cases)
    return 0


if __name__ == "__main__":
    sys.exit(main())
