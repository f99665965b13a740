#!/usr/bin/env python
"""Which optimiser settings converge best on the shear fit?  IPOPT Gauss-Newton vs IPOPT L-BFGS vs SLSQP,
each in log / ref / plain parameters, on the packaged Dokos data.

* homogeneous model (G = 40): from ho2009 and from --starts multi-start points (seeded);
* FE N = --n (G = --fe-gauss): from ho2009.

Prints a table (final misfit, evaluations, gradient evaluations, iterations, status) and writes --json.

    python scripts/shear_optimizer_comparison.py --json /tmp/shear_opt.json --starts 4 --n 1 --fe-gauss 20
"""
from __future__ import annotations

import argparse
import json
import sys
import time

from cardiac_nlp.experiments.parameter_sets import get_parameter_set
from cardiac_nlp.experiments.shear import fit as sf
from cardiac_nlp.experiments.shear.data import load_builtin_dokos
from cardiac_nlp.experiments.shear.problem import ShearFitProblem
from cardiac_nlp.runtime.threads import limit_threads

CONFIGS = [("ipopt", "gauss-newton", "log"), ("ipopt", "gauss-newton", "ref"), ("ipopt", "gauss-newton", "none"),
           ("ipopt", "limited-memory", "log"), ("ipopt", "limited-memory", "ref"),
           ("ipopt", "limited-memory", "none"), ("slsqp", None, "log"), ("slsqp", None, "ref"),
           ("slsqp", None, "none")]


def run(pb, starts, configs, label):
    rows = []
    for opt, hess, sc in configs:
        for k, s in enumerate(starts):
            kw = {"optimizer": opt, "scaling": sc}
            if hess:
                kw["hessian"] = hess
            t0 = time.time()
            try:
                r = sf.fit(pb, s, **kw)
                row = {"model": label, "start": k, "optimizer": opt, "hessian": hess, "scaling": sc,
                       "I_mN": sf.misfit_mN(r), "evaluations": r.evaluations, "gradient_evaluations": r.gradient_evaluations,
                       "iterations": r.iterations, "status": r.status if opt == "ipopt" else r.success,
                       "wall_s": time.time() - t0}
            except Exception as exc:  # noqa: BLE001 - record and go on
                row = {"model": label, "start": k, "optimizer": opt, "hessian": hess, "scaling": sc,
                       "error": str(exc)}
            rows.append(row)
            print(json.dumps(row), flush=True)
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--starts", type=int, default=4, help="multi-start points for the homogeneous model")
    ap.add_argument("--n", type=int, default=1, help="FE level (0: skip the FE comparison)")
    ap.add_argument("--fe-gauss", type=int, default=20)
    ap.add_argument("--fe-configs", default="all", help="'all', 'gn' (Gauss-Newton only) or 'log' (log scaling only)")
    ap.add_argument("--skip-homogeneous", action="store_true")
    ap.add_argument("--fe-starts", type=int, default=0, help="FE fits also from K random multi-start points")
    ap.add_argument("--fe-random-only", action="store_true", help="skip the FE fit from ho2009")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    limit_threads(1)
    data = load_builtin_dokos()
    ho = get_parameter_set("ho2009")
    pb = ShearFitProblem(data, "homogeneous")
    starts = [ho] + [pb.param_dict(s) for s in sf.multistart_points(args.starts, 8, seed=1)]
    rows = [] if args.skip_homogeneous else run(pb, starts, CONFIGS, "homogeneous")
    if args.n > 0:
        pf = ShearFitProblem(data, "fe", args.n, gauss=args.fe_gauss)
        if args.fe_configs == "all":
            cfg = CONFIGS
        elif args.fe_configs == "gn":
            cfg = [c for c in CONFIGS if c[1] == "gauss-newton"]
        else:
            cfg = [c for c in CONFIGS if c[2] == "log"]
        if not args.fe_random_only:
            rows += run(pf, [ho], cfg, f"fe N={args.n} G={args.fe_gauss}")
        if args.fe_starts > 0:  # multi-start points with the multi-start bounds (upper 60)
            pm = ShearFitProblem(data, "fe", args.n, gauss=args.fe_gauss, upper=sf.MULTISTART_UPPER_BOUND)
            fs = [pm.param_dict(pm.clip(s)) for s in sf.multistart_points(args.fe_starts, 8, seed=2)]
            rows += run(pm, fs, cfg, f"fe N={args.n} G={args.fe_gauss} random")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(rows, fh, indent=1)
    # summary: mean evaluations per configuration and model
    print(f"{'model':>18} {'optimizer':>9} {'hessian':>15} {'scaling':>7} {'mean ev':>8} {'mean grad':>9} "
          f"{'worst I':>9} {'best I':>9}")
    keys = sorted({(r["model"], r["optimizer"], str(r["hessian"]), r["scaling"]) for r in rows}, key=str)
    for key in keys:
        sel = [r for r in rows if (r["model"], r["optimizer"], str(r["hessian"]), r["scaling"]) == key and "I_mN" in r]
        if not sel:
            continue
        ev = sum(r["evaluations"] for r in sel) / len(sel)
        ge = sum(r["gradient_evaluations"] for r in sel) / len(sel)
        print(f"{key[0]:>18} {key[1]:>9} {key[2]:>15} {key[3]:>7} {ev:8.1f} {ge:9.1f} "
              f"{max(r['I_mN'] for r in sel):9.5f} {min(r['I_mN'] for r in sel):9.5f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
