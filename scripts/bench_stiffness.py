"""Cost of the Paper III stiffness fit, measured in one run (thesis §4.2.4: the adjoint gradient of 2,964
controls costs about one forward solve, one-sided finite differences 2,964).

On the synthetic LV of thesis §4.3.1 (``--size small``: 687 vertices, 4 x 687 = 2,748 P1 controls):

* forward: one evaluation of I = I_data + lam I_smooth at a perturbed point -- one Newton solve per time
  point, warm started from the previous point (an optimiser step);
* gradient: the extra cost of the adjoint gradient at such a point (one adjoint per time point with Newton's
  factorisation, plus the time-0 adjoint), and the ratio gradient / forward; the estimated finite-difference
  cost n_controls x forward;
* Gauss-Newton: the extra cost of the Gauss-Newton matrix (<= 48 right-hand sides per time point);
* the Taylor remainder rates of that gradient in a random direction of all four fields (should be ~2);
* Algorithm 2: the wall time of one full run of the homogeneous synthetic test (a, a_f constants, from
  ``--start``, stopping at a re-inflation distance of 5e-4 mm), with its iterations, D_max and errors;
* ``--compare-optimizers``: the four-field fit of the scar case (segments 4, 5, 10, 11; noise-free, the
  reference known, lam = ``--lam``) with IPOPT Gauss-Newton and with IPOPT L-BFGS from the same start:
  iterations, evaluations, wall time, I*, and the largest segmental errors of a and a_f.

Prints the machine load (``uptime``) next to the timings; every ratio comes from this one run.

    python scripts/bench_stiffness.py [--size small] [--repeats 3] [--start a=5,af=0.5] [--json]
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import time

import numpy as np


def load() -> str:
    try:
        return subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()
    except OSError:
        return "n/a"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", default="small", help="mesh preset (default small, ~700 vertices)")
    ap.add_argument("--resolution", default=None, metavar="NL,NC,NT",
                    help="explicit ellipsoid resolution instead of --size (e.g. 4,12,1: 86 vertices)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--start", default="a=5,af=0.5", help="start of the Algorithm 2 run")
    ap.add_argument("--skip-algorithm-2", action="store_true")
    ap.add_argument("--compare-optimizers", action="store_true")
    ap.add_argument("--lam", type=float, default=1e-5, help="smoothing weight of the optimiser comparison")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    os.environ.setdefault("OMP_NUM_THREADS", "1")

    from cardiac_nlp.experiments.lv.stiffness import StiffnessMisfit, StiffnessProblem, StiffnessSettings, StrainSeries
    from cardiac_nlp.experiments.lv.stiffness_fit import parse_assignments
    from cardiac_nlp.experiments.lv.stiffness_synthetic import HOMOGENEOUS_TRUTH, make_stiffness_case
    from cardiac_nlp.experiments.lv.unloading import UnloadingOptions, unload

    out: dict = {"load_start": load()}
    t = time.perf_counter()
    mesh_kw = {"resolution": tuple(int(v) for v in args.resolution.split(","))} if args.resolution else \
        {"size": args.size}
    case = make_stiffness_case(**mesh_kw)
    out["setup_s"] = time.perf_counter() - t
    series = StrainSeries.from_measurements(case.measurements)
    problem = StiffnessProblem(case.image, series, HOMOGENEOUS_TRUTH, lam=1e-4)
    misfit = StiffnessMisfit(problem)
    n = problem.controls.n
    out.update({"n_vertices": case.image.n_vertices, "n_controls": n, "n_time_points": series.n_times,
                "n_observations": int(problem.mask.sum()), "dofs": problem.mechanics.space.n_dofs})
    rng = np.random.default_rng(0)
    m0 = problem.initial_controls()
    misfit.eager_gradient = False
    misfit.compute(m0, gradient=False, gauss_newton=False)  # first solve from the unloaded state (not timed)

    def point():
        return m0 * np.exp(0.05 * rng.standard_normal(n))

    fwd, grad, gn, newton = [], [], [], []
    for _ in range(args.repeats):
        it0 = misfit.stats["newton_iterations"]
        t = time.perf_counter()
        misfit.compute(point(), gradient=False, gauss_newton=False)
        fwd.append(time.perf_counter() - t)
        newton.append(misfit.stats["newton_iterations"] - it0)
        t = time.perf_counter()
        misfit.compute(point(), gradient=True, gauss_newton=False)
        grad.append(time.perf_counter() - t - fwd[-1])
        t = time.perf_counter()
        misfit.compute(point(), gradient=True, gauss_newton=True)
        gn.append(time.perf_counter() - t - fwd[-1])
    f, g, h = float(np.median(fwd)), float(np.median(grad)), float(np.median(gn))
    misfit.eager_gradient = True
    taylor = misfit.taylor_test(m0 * np.exp(0.1 * rng.standard_normal(n)), m0 * rng.uniform(-0.5, 0.5, n),
                                h0=0.1, steps=4)
    out["taylor_rates_all_four_fields"] = taylor.rates_1
    out.update({"forward_s": f, "newton_iterations_per_forward": float(np.median(newton)),
                "gradient_extra_s": g, "gradient_over_forward": g / f, "gauss_newton_extra_s": h,
                "gauss_newton_over_forward": h / f, "finite_difference_estimate_s": n * f,
                "finite_difference_over_adjoint": n * f / max(g, 1e-12), "load_after_gradients": load()})

    if not args.skip_algorithm_2:
        start = parse_assignments(args.start, field_name="start")
        settings = StiffnessSettings(values=dict(HOMOGENEOUS_TRUTH), fit=("a", "a_f"), homogeneous=True)
        t = time.perf_counter()
        res = unload(case.image, series, settings, start,
                     options=UnloadingOptions(volume_tol_mL=None, distance_tol_mm=5e-4), truth=case.truth)
        last = res.rows[-1]
        out.update({"algorithm_2_wall_s": time.perf_counter() - t, "algorithm_2_start": start,
                    "algorithm_2_iterations": len(res.rows) - 1, "algorithm_2_converged": res.converged,
                    "algorithm_2_D_max_mm": last["D_max_mm"], "algorithm_2_eps_a": last["eps_a"],
                    "algorithm_2_eps_af": last["eps_af"],
                    "algorithm_2_optimizer_iterations": int(sum(r["optimizer_iterations"] for r in res.rows)),
                    "load_end": load()})
    if args.compare_optimizers:
        out["optimizers"] = compare_optimizers(mesh_kw, args.lam)
        out["load_after_optimizers"] = load()
    if args.json:
        print(json.dumps(out, indent=2))
        return
    print(f"load at start: {out['load_start']}")
    print(f"mesh: {out['n_vertices']} vertices, {out['dofs']} dofs; controls: {n} (4 P1 fields); "
          f"{out['n_time_points']} time points, {out['n_observations']} observations")
    print(f"forward (one evaluation, {out['newton_iterations_per_forward']:.0f} Newton iterations): {f:.3f} s")
    print(f"adjoint gradient (extra): {g:.3f} s  -> gradient / forward = {g / f:.2f}")
    print(f"Gauss-Newton matrix (extra): {h:.3f} s  -> {h / f:.2f} x forward")
    print(f"one-sided finite differences would take {n} x forward = {n * f:.0f} s "
          f"({n * f / max(g, 1e-12):.0f} x the adjoint)")
    print(f"load after the gradient timings: {out['load_after_gradients']}")
    print(f"Taylor test of the gradient w.r.t. all {n} controls: rates {np.round(taylor.rates_1, 3).tolist()}")
    if "algorithm_2_wall_s" in out:
        print(f"Algorithm 2 (homogeneous synthetic, start {out['algorithm_2_start']}): "
              f"{out['algorithm_2_wall_s']:.1f} s, {out['algorithm_2_iterations']} unloading iterations, "
              f"{out['algorithm_2_optimizer_iterations']} optimiser iterations, D_max = "
              f"{out['algorithm_2_D_max_mm']:.2e} mm, eps_a = {out['algorithm_2_eps_a']:.2e}, "
              f"eps_af = {out['algorithm_2_eps_af']:.2e} kPa")
        print(f"load at the end: {out['load_end']}")
    for row in out.get("optimizers", []):
        print(f"scar case, {row['hessian']}: {row['iterations']} iterations, {row['evaluations']} evaluations, "
              f"{row['wall_s']:.0f} s, I* = {row['I']:.3e}, max segmental error a {row['max_rel_a']:.3f}, "
              f"a_f {row['max_rel_af']:.3f} ({row['message'][:40]})")
    if "optimizers" in out:
        print(f"load after the optimiser comparison: {out['load_after_optimizers']}")


def compare_optimizers(mesh_kw: dict, lam: float) -> list[dict]:
    from cardiac_nlp.experiments.lv.model import PAPER2_MATERIAL
    from cardiac_nlp.experiments.lv.stiffness import StiffnessMisfit, StiffnessSettings, StrainSeries, fit_stiffness
    from cardiac_nlp.experiments.lv.stiffness_fit import truth_errors
    from cardiac_nlp.experiments.lv.stiffness_synthetic import make_stiffness_case

    case = make_stiffness_case(scar=(4, 5, 10, 11), **mesh_kw)
    series = StrainSeries.from_measurements(case.measurements)
    rows = []
    for hessian in ("gauss-newton", "limited-memory"):
        settings = StiffnessSettings(values=dict(PAPER2_MATERIAL), lam=lam, hessian=hessian,
                                     options={"max_iter": 500})
        problem = settings.problem(case.image, series)
        misfit = StiffnessMisfit(problem)
        t = time.perf_counter()
        fit = fit_stiffness(misfit, None, **settings.optimiser())
        err = truth_errors(case.image, problem.material(fit.x), case.truth, scar=case.scar_fractions)
        rows.append({"hessian": hessian, "iterations": fit.iterations, "evaluations": fit.evaluations,
                     "wall_s": time.perf_counter() - t, "I": fit.objective, "message": fit.message,
                     "max_rel_a": err["segment_errors"]["a"]["max_abs_relative_error"],
                     "max_rel_af": err["segment_errors"]["a_f"]["max_abs_relative_error"],
                     "newton_iterations": misfit.stats["newton_iterations"],
                     "adjoint_solves": misfit.stats["adjoint_solves"]})
    return rows


if __name__ == "__main__":
    main()
