#!/usr/bin/env python
"""Cost of the adjoint gradient relative to the forward model on growing shear cubes (thesis Fig. 2.4).

Per cube size N (Taylor-Hood N x N x N, mode FS, HO law at ho2009):

* **single state** (thesis §2.3.4: one mode, one shear state, reduced forward = one Newton iteration):
  ``newton_s``   one Newton iteration at the converged state gamma = --gamma: residual + tangent assembly,
                 factorisation, solve, line-search residual;
  ``gradient_s`` the adjoint gradient of the state's force, as ``FEShearModel.forces(jacobian=True)`` does
                 it: force partials (plate cells only), adjoint solve with Newton's factorisation reused
                 (iterative refinement, no new factorisation), lam^T dR/dm;
  ``ratio``      gradient_s / newton_s (Fig. 2.4);
  ``fd_s``       finite-difference gradient of the same force: 8 Newton solves warm-started from the
                 converged state (the cheapest possible FD), ``fd_newton_its`` their mean iteration count;
  ``fd_over_adjoint`` fd_s / gradient_s, to compare with 8 x (Newton iterations per solve).
* **full objective** (one mode, --full-gauss Gauss points on [0, 0.5], continuation from zero shear as in a
  fit; N <= --full-max-n): ``fwd_s`` forward of all states, ``grad_s`` extra time of the Jacobian (timed
  inside ``forces``: adjoint solves + lam^T dR/dm + force partials),
  ``full_ratio`` grad_s / fwd_s; the FD gradient costs 8 forward evaluations: ``full_fd_over_adjoint``
  = 8 fwd_s / grad_s, against 8 x ``newton_its_per_state``.

    python scripts/gradient_efficiency.py --sizes 2,4,6,8,10 --json /tmp/shear_grad.json --png /tmp/shear_grad.png
"""
from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np


def _best(f, repeat=3):
    ts = []
    out = None
    for _ in range(repeat):
        t = time.perf_counter()
        out = f()
        ts.append(time.perf_counter() - t)
    return min(ts), out


def single_state(n: int, gamma: float, repeat: int) -> dict:
    from cardiac_nlp.experiments.parameter_sets import get_parameter_set
    from cardiac_nlp.experiments.shear.model import make_shear_model, parse_mode
    from cardiac_nlp.mechanics.adjoint import adjoint_solve
    from cardiac_nlp.mechanics.linear_solver import factorize
    from cardiac_nlp.mechanics.newton import newton_solve

    ho = get_parameter_set("ho2009")
    fe = make_shear_model("fe", n)
    t0 = time.perf_counter()
    shears = np.arange(0.05, gamma + 1e-9, 0.05)
    resp = fe.forces("FS", shears, ho)
    reach_s = time.perf_counter() - t0
    pb, cs = fe.problem("FS")
    res = cs.last
    w = res.w
    _, j = parse_mode("FS")
    rows = pb.space.u_dofs(pb.bc_nodes("dirichlet:top"), (j,)).ravel()
    e = np.zeros(pb.space.n_dofs)
    e[rows] = 1.0
    names = list(fe.param_names)

    def gradient():
        f, dt_dw, explicit = fe._force_and_partials(pb, w, e, j, True)
        lam = adjoint_solve(pb, res, dt_dw[pb.free])
        vjp = pb.input_vjp(w, lam, names)
        return np.array([explicit[k][0] - vjp[k][0] for k in names])

    t_grad, g = _best(gradient, repeat)  # first: Newton's factorisation is still the current one
    t_rk, (R, K) = _best(lambda: pb.residual_and_tangent(w), repeat)
    t_fac, fac = _best(lambda: factorize(K, symmetric=pb.symmetric_tangent), repeat)
    t_sol, dw = _best(lambda: fac.solve(R), repeat)
    t_ls, _ = _best(lambda: (pb.min_jacobian(w), pb.residual(w)), repeat)
    t_newton = t_rk + t_fac + t_sol + t_ls
    # finite differences of the same force, each a Newton solve warm-started at the converged state
    inputs0 = dict(pb.inputs)
    its = []
    t0 = time.perf_counter()
    g_fd = np.zeros(len(names))
    f0 = fe._force_and_partials(pb, w, e, j, False)[0]
    for k, name in enumerate(names):
        h = 1e-6 * ho[name]
        inp = dict(inputs0)
        inp[name] = inputs0[name] + h
        r = newton_solve(pb, w, inp, fe.newton)
        its.append(r.iterations)
        pb.inputs = inp
        g_fd[k] = (fe._force_and_partials(pb, r.w, e, j, False)[0] - f0) / h
        pb.inputs = inputs0
    t_fd = time.perf_counter() - t0
    return {"n": n, "dofs": int(pb.space.n_dofs), "gamma": gamma, "reach_s": reach_s,
            "newton_s": t_newton, "assembly_s": t_rk, "factorize_s": t_fac, "solve_s": t_sol,
            "line_search_s": t_ls, "gradient_s": t_grad, "ratio": t_grad / t_newton, "fd_s": t_fd,
            "fd_newton_its": float(np.mean(its)), "fd_over_adjoint": t_fd / t_grad,
            "fd_gradient_rel_error": float(np.max(np.abs(g_fd - g)) / np.max(np.abs(g))),
            "forward_newton_its_per_state": resp.newton_iterations / len(shears)}


def full_objective(n: int, G: int, max_shear: float = 0.5) -> dict:
    """Forward of all G states of one mode (continuation from zero shear, as in a fit) and the extra time of
    the Jacobian, measured inside ``FEShearModel.forces`` (timers around the adjoint solves, lam^T dR/dm and
    the force partials), so that load fluctuations between two separate runs do not enter the ratio."""
    import cardiac_nlp.experiments.shear.model as shear_mod
    from cardiac_nlp.experiments.parameter_sets import get_parameter_set
    from cardiac_nlp.experiments.shear.model import make_shear_model

    ho = get_parameter_set("ho2009")
    m = np.array(list(ho.values()))
    fe = make_shear_model("fe", n)
    x, _ = np.polynomial.legendre.leggauss(G)
    c = 0.5 * max_shear * (x + 1)
    fe.forces("FS", c[:1], m * 0.999)  # build the problem, compile, warm caches
    pb, _ = fe.problem("FS")
    clock = {"adjoint": 0.0, "vjp": 0.0, "partials_jac": 0.0, "partials": 0.0}
    real_adjoint, real_vjp, real_partials = shear_mod.adjoint_solve, pb.input_vjp, fe._force_and_partials

    def timed(name, f):
        def g(*a, **k):
            t = time.perf_counter()
            out = f(*a, **k)
            clock[name] += time.perf_counter() - t
            return out
        return g

    def partials(pb_, w, e, j, jacobian):
        return timed("partials_jac" if jacobian else "partials", real_partials)(pb_, w, e, j, jacobian)

    shear_mod.adjoint_solve = timed("adjoint", real_adjoint)
    pb.input_vjp = timed("vjp", real_vjp)
    fe._force_and_partials = partials
    try:
        t0 = time.perf_counter()
        r0 = fe.forces("FS", c, m, jacobian=False)
        fwd = time.perf_counter() - t0
        force_only = clock["partials"] / G
        t0 = time.perf_counter()
        r1 = fe.forces("FS", c, m * 1.0001, jacobian=True)  # fresh parameters: no cached states
        fwd_jac = time.perf_counter() - t0
    finally:
        shear_mod.adjoint_solve = real_adjoint
        del pb.input_vjp
        del fe._force_and_partials
    grad = clock["adjoint"] + clock["vjp"] + clock["partials_jac"] - force_only * G
    return {"n": n, "dofs": int(fe.dofs), "gauss": G, "fwd_s": fwd, "fwd_jac_s": fwd_jac, "grad_s": grad,
            "grad_adjoint_s": clock["adjoint"], "grad_vjp_s": clock["vjp"],
            "grad_partials_s": clock["partials_jac"] - force_only * G,
            "full_ratio": grad / fwd, "full_fd_over_adjoint": 8 * fwd / grad,
            "newton_its_per_state": r0.newton_iterations / G, "states": G,
            "its_fwd": r0.newton_iterations, "its_fwd_jac": r1.newton_iterations}


def figure(rows, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4.2))
    d = [r["dofs"] for r in rows]
    a.semilogx(d, [r["ratio"] for r in rows], "o-", label="gradient / one Newton iteration")
    full = [r for r in rows if "full_ratio" in r]
    if full:
        a.semilogx([r["dofs"] for r in full], [r["full_ratio"] for r in full], "s--",
                   label="full objective: gradient / forward (one mode)")
    a.axhline(1.0, color="grey", lw=0.8)
    a.axhline(0.25, color="tab:red", lw=0.8, ls=":", label="target 0.25")
    a.set_xlabel("degrees of freedom")
    a.set_ylabel("runtime ratio")
    a.set_title("gradient efficiency (thesis Fig. 2.4)", fontsize=10)
    a.grid(alpha=0.3, which="both")
    a.legend(fontsize=8, loc="upper right")
    b.loglog(d, [r["fd_over_adjoint"] for r in rows], "o-", label="FD (warm-started solves) / adjoint")
    b.loglog(d, [0.9 * 8 * r["fd_newton_its"] for r in rows], "k:", label="0.9 x 8 x FD Newton its")
    if full:
        b.loglog([r["dofs"] for r in full], [r["full_fd_over_adjoint"] for r in full], "s--",
                 label="full objective: FD / adjoint")
        b.loglog([r["dofs"] for r in full], [0.9 * 8 * r["newton_its_per_state"] for r in full], "k--", lw=0.8,
                 label="0.9 x 8 x Newton its per state")
    b.set_xlabel("degrees of freedom")
    b.set_ylabel("runtime ratio")
    b.set_title("finite differences vs adjoint (8 parameters)", fontsize=10)
    b.grid(alpha=0.3, which="both")
    b.legend(fontsize=7, loc="lower right")
    b.set_ylim(1, None)
    fig.tight_layout()
    fig.savefig(path, dpi=130)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", default="2,4,6,8,10")
    ap.add_argument("--gamma", type=float, default=0.3)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--full-gauss", type=int, default=10)
    ap.add_argument("--full-max-n", type=int, default=6)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", default=None)
    ap.add_argument("--png", default=None)
    args = ap.parse_args(argv)
    from cardiac_nlp.runtime.threads import limit_threads
    limit_threads(args.threads)
    rows = []
    print(f"{'N':>3} {'dofs':>7} {'newton_s':>9} {'fact_s':>8} {'grad_s':>8} {'ratio':>6} {'fd_s':>8} {'FD/adj':>7} "
          f"{'FDits':>5} {'0.9*8*its':>9} | {'fwd_s':>8} {'grad_s':>8} {'ratio':>6} {'FD/adj':>7} {'its/st':>6}")
    for n in [int(s) for s in args.sizes.split(",") if s.strip()]:
        r = single_state(n, args.gamma, args.repeat)
        if n <= args.full_max_n:
            r.update(full_objective(n, args.full_gauss))
        rows.append(r)
        full = (f"{r['fwd_s']:8.2f} {r['grad_s']:8.2f} {r['full_ratio']:6.3f} {r['full_fd_over_adjoint']:7.1f} "
                f"{r['newton_its_per_state']:6.2f}") if "fwd_s" in r else ""
        print(f"{n:3d} {r['dofs']:7d} {r['newton_s']:9.3f} {r['factorize_s']:8.3f} {r['gradient_s']:8.3f} "
              f"{r['ratio']:6.3f} {r['fd_s']:8.2f} {r['fd_over_adjoint']:7.1f} {r['fd_newton_its']:5.1f} "
              f"{0.9 * 8 * r['fd_newton_its']:9.1f} | {full}", flush=True)
        if args.json:
            with open(args.json, "w") as fh:
                json.dump(rows, fh, indent=1)
        if args.png:
            figure(rows, args.png)
    return 0


if __name__ == "__main__":
    sys.exit(main())
