#!/usr/bin/env python
"""Costs of the Paper II contraction assimilation on the >= 2,500-vertex ellipsoid, measured in one run.

Prints, with the machine load (``os.getloadavg``) beside every timing:

* **forward solve** -- one evaluation of the work-balance equation as the optimiser does it: from the
  converged state at the first contraction point, a Gauss-Newton-sized step of gamma (``--step``, a smooth
  random field of that max-amplitude) solved by the homotopy Newton method (Algorithm 1);
* **gradient** -- the adjoint gradient at that state: one back-substitution with Newton's factorisation
  (refined to the converged tangent) and the gamma-VJP, and their ratio to the forward solve (thesis: 13.5 s /
  8.4 s = 1.6 on 8 cores; target <= 0.25);
* **Gauss-Newton matrix** -- the 52 residual Jacobian rows by one block back-substitution, J^T J + 2 lam K;
* **finite differences** -- the one-sided FD gradient it replaces: n_controls forward solves (measured on
  ``--fd-samples`` controls, extrapolated);
* **Taylor test** -- second-order remainders of the adjoint gradient at that state in a smooth direction
  (``--taylor-steps``; rates ~2 with one control per vertex);
* with ``--fit``: the wall time of the whole 8-point synthetic assimilation (passive a, a_f, then 5 gamma
  fits), per point IPOPT iterations, and the Table 3.2 errors;
* with ``--lbfgs-point K``: the same point fitted with L-BFGS instead of Gauss-Newton (iterations, wall).

    PYTHONPATH=. python scripts/bench_contraction.py --size medium --json /tmp/bench.json   # costs only
    cardiac-nlp lv synthetic --case contraction --size medium --out syn      # the cycle, once
    PYTHONPATH=. python scripts/bench_contraction.py --data syn --fit --lbfgs-point 4 --json /tmp/bench.json

Without ``--data`` or ``--fit`` the costs are measured at the first contraction point of the synthetic cycle,
reached by one homotopy from the reference (no other point is simulated).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np


def load() -> str:
    return "load %.2f %.2f %.2f" % os.getloadavg()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--size", default="medium", help="mesh size preset (default medium, 2,668 vertices)")
    ap.add_argument("--resolution", default=None, help="NL,NC,NT instead of --size")
    ap.add_argument("--noise", action="store_true", help="noisy synthetic data (Table 3.1) for --fit")
    ap.add_argument("--step", type=float, default=0.01, help="max |delta gamma| of the optimiser-like step")
    ap.add_argument("--fd-samples", type=int, default=3, help="FD components actually computed")
    ap.add_argument("--data", metavar="DIR", help="synthetic data written by 'cardiac-nlp lv synthetic' (instead of "
                                                  "simulating; needed by --fit unless the cycle is simulated here)")
    ap.add_argument("--taylor-steps", type=int, default=4,
                    help="Taylor test of the adjoint gradient at the benchmark state (0: skip)")
    ap.add_argument("--fit", action="store_true", help="time the whole 8-point assimilation")
    ap.add_argument("--alpha", type=float, default=None, help="strain-volume weight of --fit (default: the package's)")
    ap.add_argument("--lam", type=float, default=None, help="gradient regularisation of --fit (default: the package's)")
    ap.add_argument("--lbfgs-point", type=int, default=0, help="also fit this point (1-based) with L-BFGS")
    ap.add_argument("--lbfgs-max-iter", type=int, default=200)
    ap.add_argument("--strain-covariance", default=None,
                    help="strain-misfit weighting of --fit: identity (default), table-3.1 or CC,CR,CL,RR,RL,LL")
    ap.add_argument("--strain-noise", default=None, help="strain noise over the points of --fit: independent "
                    "(default), bridge, bridge-sequential or bridge-smoothed")
    ap.add_argument("--json", help="write the numbers here")
    args = ap.parse_args(argv)
    os.environ.setdefault("OMP_NUM_THREADS", "1")

    from cardiac_nlp.experiments.lv import contraction as lv
    from cardiac_nlp.experiments.lv import contraction_assimilation as ca
    from cardiac_nlp.experiments.lv import contraction_synthetic as cs
    from cardiac_nlp.geometry.fibres import p1_stiffness

    out: dict = {"load_start": os.getloadavg()}
    t0 = time.perf_counter()
    geom = {"size": None, "resolution": tuple(int(v) for v in args.resolution.split(","))} if args.resolution \
        else {"size": args.size}
    syn = truth = None
    if args.data:  # a folder written by 'cardiac-nlp lv synthetic'
        from cardiac_nlp.experiments.lv.data import load_measurements
        from cardiac_nlp.experiments.lv.model import PAPER2_MATERIAL

        data = Path(args.data)
        truth = cs.read_truth(data / "truth")
        material = truth.info.get("material", PAPER2_MATERIAL)
        model = lv.contraction_model(material=material, spring=truth.info.get("spring_kPa_mm", 1.0),
                                     mesh_file=str(data / "mesh.vtu"))
        meas = load_measurements(data / "strains.csv", data / "volumes.csv")
        n_passive = int(truth.info.get("n_passive", cs.PAPER2_PASSIVE_POINTS))
        k = n_passive
        gamma_k, w_k = truth.gamma[k], truth.states[k]
        setup = f"synthetic data read from {data}"
    elif args.fit:  # the whole synthetic cycle (8 states)
        syn = cs.synthetic_contraction(noise=args.noise, **geom)
        model, meas, n_passive = syn.model, syn.measurements, syn.n_passive
        truth = cs.ContractionTruth(syn.gamma, syn.states, meas.times, syn.info)
        material = syn.info["material"]
        k = n_passive
        gamma_k, w_k = syn.gamma[k], syn.states[k]
        setup = "synthetic cycle (8 states)"
    else:  # only the first contraction state of the synthetic cycle: one homotopy from the reference
        model = lv.contraction_model(**geom)
        n_passive = cs.PAPER2_PASSIVE_POINTS
        k = n_passive
        gamma_all = cs.wave_gamma(model, len(cs.PAPER2_PRESSURES), n_passive)
        # setup only (not timed as a forward solve): long homotopy steps, halved by the solver where needed
        from cardiac_nlp.mechanics.newton import ContinuationSolver

        pb = model.mechanics
        solver = ContinuationSolver(pb, max_increment={"gamma": 0.1, "pressure:endo": 2.5}, newton=lv.newton_options())
        res0 = solver.solve({"gamma": gamma_all[k], "pressure:endo": np.array([cs.PAPER2_PRESSURES[k]])},
                            pb.zero_state(), model.unloaded_inputs())
        states = [res0.w.copy()]
        vols = [model.volume.value(res0.w) / 1000.0]
        strains = np.full((1, 17, 3), np.nan)
        strains[0, np.asarray(model.segment_ids) - 1] = model.strain.table(res0.w)
        from cardiac_nlp.experiments.lv.data import LVMeasurements

        meas = LVMeasurements(np.arange(1.0, 9.0), np.array(cs.PAPER2_PRESSURES),
                              np.full(8, np.nan), np.full((8, 17, 3), np.nan))
        meas.volume_mL[k], meas.strains[k] = vols[0], strains[0]
        gamma_k, w_k = gamma_all[k], states[0]
        setup = f"state of point {k + 1} ({cs.PAPER2_PRESSURES[k]} kPa, gamma wave)"
    out["setup_s"] = time.perf_counter() - t0
    out["n_vertices"] = model.n_vertices
    out["n_dofs"] = model.mechanics.space.n_dofs
    print(f"mesh: {model.n_vertices} vertices, {model.geometry.mesh.n_cells} cells, {out['n_dofs']} dofs; "
          f"{setup}: {out['setup_s']:.1f} s ({load()})", flush=True)

    problem = lv.contraction_problem(model, pressure=float(meas.pressure_kPa[k]), volume_mL=float(meas.volume_mL[k]),
                                     strains=meas.strain_vector(k, model.segment_ids))
    rf = lv.ContractionMisfit(problem, w_start=w_k, start_inputs=problem.inputs(gamma_k))
    rf.eager_gradient = False
    rf(gamma_k)  # the converged state at the truth (a cache hit of the continuation)
    rng = np.random.default_rng(0)
    # a smooth step: a random field smoothed by a few Laplacian (heat) steps, scaled to max |d| = step
    K = p1_stiffness(model.geometry.mesh)
    d = rng.standard_normal(model.n_vertices)
    M = np.asarray(K.diagonal())
    for _ in range(20):
        d = d - 0.3 * (K @ d) / M
    d *= args.step / np.abs(d).max()
    gamma_new = np.clip(gamma_k + d, 0.0, 0.9)

    t = time.perf_counter()
    rf(gamma_new)
    fwd = time.perf_counter() - t
    res = rf._result
    out.update(forward_s=fwd, forward_newton_iterations=int(res.iterations), forward_load=os.getloadavg())
    print(f"forward solve (|dgamma| <= {args.step}): {fwd:.2f} s, {res.iterations} Newton iterations ({load()})",
          flush=True)

    t = time.perf_counter()
    rf.evaluate(gamma_new, gradient=True, gauss_newton=False)
    grad_s = time.perf_counter() - t
    out.update(gradient_s=grad_s, gradient_over_forward=grad_s / fwd, gradient_load=os.getloadavg())
    print(f"adjoint gradient: {grad_s:.2f} s; gradient / forward = {grad_s / fwd:.3f} "
          f"(thesis 13.5 / 8.4 = 1.6 on 8 cores; target <= 0.25) ({load()})", flush=True)

    t = time.perf_counter()
    ev_gn = rf.evaluate(gamma_new, gradient=True, gauss_newton=True)  # the gradient from the cache
    gn_s = time.perf_counter() - t
    out.update(gauss_newton_s=gn_s, gauss_newton_over_forward=gn_s / fwd, n_residuals=problem.n_residuals)
    # (not timed) the matrix from the block solved exactly: what solving it to GAUSS_NEWTON_RTOL costs in accuracy
    exact = problem.gauss_newton_matrix(rf.residual_jacobian(gamma_new))
    rel = float(np.abs(np.asarray(ev_gn.gauss_newton) - exact).max() / np.abs(exact).max())
    out.update(gauss_newton_rel_error=rel)
    print(f"Gauss-Newton matrix ({problem.n_residuals} back-substitutions in one block, relative residual "
          f"<= {lv.GAUSS_NEWTON_RTOL}): {gn_s:.2f} s = {gn_s / fwd:.3f} forward solves; max error against the "
          f"exactly solved block {rel:.1e} of its largest entry ({load()})", flush=True)

    # finite differences: n forward solves of h = 1e-6 perturbations from the converged state
    times = []
    for i in rng.choice(model.n_vertices, size=args.fd_samples, replace=False):
        g = gamma_new.copy()
        g[i] += 1e-6
        rf.start_from(res.w, problem.inputs(gamma_new))
        t = time.perf_counter()
        rf(g)
        times.append(time.perf_counter() - t)
    fd_one = float(np.mean(times))
    fd_total = fd_one * model.n_vertices
    out.update(fd_forward_s=fd_one, fd_gradient_s=fd_total, fd_over_adjoint=fd_total / grad_s)
    print(f"finite-difference gradient: {model.n_vertices} x {fd_one:.2f} s = {fd_total / 3600:.2f} h "
          f"({fd_total / grad_s:.0f} x the adjoint gradient) ({load()})", flush=True)

    if args.taylor_steps:
        from cardiac_nlp.nlp.reduced import taylor_test

        dx = rng.standard_normal(model.n_vertices)
        for _ in range(20):
            dx = dx - 0.3 * (K @ dx) / M
        dx *= args.step / np.abs(dx).max()
        # away from the optimum (volume 2 % off, strains 0.01 off) so that the first-order term matters
        p_t = lv.contraction_problem(model, pressure=problem.pressure, volume_mL=problem.V_obs / 1000.0 * 1.02,
                                     strains=problem.eps_obs + 0.01)
        rf_t = lv.ContractionMisfit(p_t, w_start=res.w, start_inputs=problem.inputs(gamma_new))
        rf_t.eager_gradient = False
        t = time.perf_counter()
        tt = taylor_test(rf_t, rf_t.gradient(gamma_new), gamma_new, dx, h0=1.0, steps=args.taylor_steps)
        out.update(taylor={"h": tt.h, "remainders_1": tt.remainders_1, "rates_1": tt.rates_1, "rates_0": tt.rates_0,
                           "min_rate": tt.min_rate, "n_controls": int(model.n_vertices),
                           "wall_s": time.perf_counter() - t})
        print(f"Taylor test of the gamma gradient ({model.n_vertices} controls, |dx| <= {args.step}): remainders "
              f"{', '.join(f'{r:.2e}' for r in tt.remainders_1)}, rates {', '.join(f'{r:.2f}' for r in tt.rates_1)} "
              f"(first-order rates {', '.join(f'{r:.2f}' for r in tt.rates_0)}) ({load()})", flush=True)

    if args.lbfgs_point:
        from cardiac_nlp.nlp.minimize import minimize

        j = args.lbfgs_point - 1
        rows = {}
        if truth is None:
            raise SystemExit("--lbfgs-point needs the synthetic cycle: add --fit or --data DIR")
        prev_gamma, prev_w = truth.gamma[j - 1], truth.states[j - 1]
        for hess in ("gauss-newton", "limited-memory"):
            p = lv.contraction_problem(model, pressure=float(meas.pressure_kPa[j]), volume_mL=float(meas.volume_mL[j]),
                                       strains=meas.strain_vector(j, model.segment_ids))
            r = lv.ContractionMisfit(p, w_start=prev_w, start_inputs=p.inputs(prev_gamma))
            opts = {**ca.GAMMA_IPOPT_OPTIONS, **({"max_iter": args.lbfgs_max_iter} if hess != "gauss-newton" else {})}
            t = time.perf_counter()
            fit = minimize(r, prev_gamma, hessian=hess, scaling="none", options=opts,
                           objective_change_tol=ca.GAMMA_OBJECTIVE_CHANGE)
            rows[hess] = {"iterations": fit.iterations, "evaluations": fit.evaluations, "wall_s": time.perf_counter() - t,
                          "objective": fit.objective, "status": fit.status, "load": os.getloadavg()}
            print(f"point {j + 1} with {hess}: {fit.iterations} iterations, {fit.evaluations} evaluations, "
                  f"{rows[hess]['wall_s']:.1f} s, objective {fit.objective:.4e} ({fit.message[:60]}) ({load()})",
                  flush=True)
        out["lbfgs_vs_gauss_newton"] = rows

    if args.fit:
        if truth is None:
            raise SystemExit("--fit needs the synthetic cycle")
        t = time.perf_counter()

        def on_point(pf):
            print(f"  point {pf.index + 1}: {pf.iterations} IPOPT iterations, {pf.fit.get('wall_s', 0):.1f} s, "
                  f"I_vol {pf.parts['volume']:.2e}, I_strain {pf.parts['strain']:.2e} ({load()})", flush=True)

        model.set_material(material)
        weights = {k: v for k, v in (("alpha", args.alpha), ("lam", args.lam),
                                     ("strain_covariance", args.strain_covariance),
                                     ("strain_noise", args.strain_noise)) if v is not None}
        settings = ca.AssimilationSettings(**weights)
        res_fit = ca.assimilate(model, meas, settings, on_point=on_point)
        wall = time.perf_counter() - t
        errs = ca.assimilation_errors(model, res_fit, truth)
        out.update(alpha=settings.alpha, lam=settings.lam, strain_covariance=settings.strain_covariance, strain_noise=settings.strain_noise, fit_wall_s=wall, fit_load_end=os.getloadavg(), errors=errs,
                   iterations=[p.iterations for p in res_fit.points], material=res_fit.material)
        print(f"8-point assimilation (alpha {settings.alpha:g}, lambda {settings.lam:g}): {wall / 60:.1f} min (target <= 20 min on 2 cores); gamma_err "
              f"{errs['gamma_err']:.4f}, u_err {errs['u_err_mm']:.3f} mm; a, a_f = {res_fit.material['a']:.4f}, "
              f"{res_fit.material['a_f']:.4f} ({load()})", flush=True)
    out["load_end"] = os.getloadavg()
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(out, fh, indent=1, default=float)
    return 0


if __name__ == "__main__":
    sys.exit(main())
