#!/usr/bin/env python
"""IPOPT option sweep on both paths of the shear-cube fit (full space and reduced space).

One problem (default: FE N = 1 cube, quadrature degree 2, G = 4 Gauss points per mode, Dokos data, ho2009
start), one IPOPT setting per unit of work:

* full space (:func:`cardiac_nlp.experiments.shear.fullspace.fit_full_space`, baseline = its defaults:
  grey-box states with parameter copies, hybrid Hessian, mu_strategy adaptive, the MUMPS settings of
  :data:`cardiac_nlp.nlp.fullspace.FORMULATION_MUMPS_OPTIONS`): exact, Gauss-Newton and limited-memory
  Hessians, shared parameters, the lifted formulation, mu_strategy monotone, nlp_scaling_method, MUMPS pivot order / permuting scaling, bound_push and
  bound_frac, tol, states initialised by forward solves or at zero, and a warm start: solve, perturb the
  data by 2 %, re-solve warm (previous primal and multipliers, ``warm_start_init_point``) vs cold;
* reduced space (:func:`cardiac_nlp.nlp.minimize.minimize_ipopt`): L-BFGS vs Gauss-Newton Hessian, mu_strategy,
  nlp_scaling_method, bound_push/bound_frac, tol, and the same warm-start experiment (start at the previous
  optimum).

Each finished setting is checkpointed (``cardiac_nlp.runtime.checkpoint.Checkpoint`` in ``--out``), so
``--resume`` continues an interrupted sweep; the table is printed and written as ``options_study.csv``, the
figure (time and iterations per setting) as ``options_study.png``.

    PYTHONPATH=. python scripts/solver_options_study.py --out /tmp/full_options
    PYTHONPATH=. python scripts/solver_options_study.py --out /tmp/full_options --resume
"""
from __future__ import annotations

import argparse
import csv
import math
import os
import shutil
import sys
import time
from pathlib import Path

for _k in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "CARDIAC_NLP_THREADS"):
    os.environ.setdefault(_k, "1")  # before numpy/the kernels load: OpenMP oversubscription on 2 shared cores

#: (id, path, options, kind) -- kind "fit" or "warm"/"cold" (perturbed-data re-solve)
FULL_SETTINGS = [
    ("full-baseline", {}),  # fit_full_space defaults: grey-box, parameter copies, hybrid Hessian, mu adaptive
    ("full-exact-hessian", {"hessian": "exact"}),
    ("full-gauss-newton-hessian", {"hessian": "gauss-newton"}),
    ("full-shared-parameters", {"parameter_copies": False}),
    ("full-lifted", {"formulation": "lifted"}),
    ("full-mu-monotone", {"mu_strategy": "monotone"}),
    ("full-limited-memory", {"hessian": "limited-memory"}),
    ("full-scaling-none", {"nlp_scaling_method": "none"}),
    ("full-mumps-ipopt-defaults", {"mumps_defaults": False}),
    ("full-mumps-pivot-amf", {"mumps_pivot_order": 2, "mumps_permuting_scaling": 0}),
    ("full-mumps-permuting-scaling-7", {"mumps_pivot_order": 0, "mumps_permuting_scaling": 7}),
    ("full-bound-push-1e-6", {"bound_push": 1e-6, "bound_frac": 1e-6}),
    ("full-bound-push-1e-1", {"bound_push": 1e-1, "bound_frac": 1e-1}),
    ("full-tol-1e-6", {"tol": 1e-6}),
    ("full-tol-1e-10", {"tol": 1e-10}),
    ("full-init-zero-states", {"initialize": "zero"}),
    ("full-init-affine-states", {"initialize": "affine"}),
    ("full-perturbed-cold", {"_kind": "cold"}),
    ("full-perturbed-warm", {"_kind": "warm"}),
]
REDUCED_SETTINGS = [
    ("reduced-baseline", {}),
    ("reduced-mu-monotone", {"mu_strategy": "monotone"}),
    ("reduced-gauss-newton", {"hessian": "gauss-newton"}),
    ("reduced-scaling-gradient", {"nlp_scaling_method": "gradient-based"}),
    ("reduced-bound-push-1e-6", {"bound_push": 1e-6, "bound_frac": 1e-6}),
    ("reduced-tol-1e-6", {"tol": 1e-6}),
    ("reduced-tol-1e-10", {"tol": 1e-10}),
    ("reduced-perturbed-cold", {"_kind": "cold"}),
    ("reduced-perturbed-warm", {"_kind": "warm"}),
]
PERTURBATION = 1.02  # data scaled by this for the warm-start experiment


def make_problem(args):
    from cardiac_nlp.experiments.shear.data import load_builtin_dokos
    from cardiac_nlp.experiments.shear.problem import ShearFitProblem

    kind = "homogeneous" if args.n == 0 else "fe"
    opts = {"quadrature_degree": args.quadrature_degree} if kind == "fe" else {}
    return ShearFitProblem(load_builtin_dokos(), kind, max(args.n, 1), args.law, gauss=args.gauss,
                           lower=0.01 if kind == "fe" else 1e-4, upper=60.0, model_options=opts)


def _perturbed(problem):
    """The same problem with the data forces scaled by PERTURBATION."""
    from cardiac_nlp.experiments.shear.data import ShearData

    data = ShearData({m: (problem.data.curves[m].shear, PERTURBATION * problem.data.curves[m].force_mN)
                      for m in problem.data.modes}, face_area_mm2=problem.data.face_area_mm2)
    return problem.with_data(data)


#: keys of a setting that are options of the full-space fit itself, not of IPOPT
_FULL_DRIVER_KEYS = ("hessian", "mumps_defaults", "initialize", "parameter_copies", "formulation")


def run_full(setting: dict, args, x0) -> dict:
    from cardiac_nlp.experiments.shear.fullspace import fit_full_space

    opts = {"tol": args.tol, "max_iter": args.max_iter, **setting}
    kind = opts.pop("_kind", "fit")
    driver = {k: opts.pop(k) for k in _FULL_DRIVER_KEYS if k in opts}
    problem = make_problem(args)
    if kind == "fit":
        return _row(fit_full_space(problem, x0, options=opts, **driver))
    perturbed = _perturbed(problem)
    if kind == "cold":
        return _row(fit_full_space(perturbed, x0, options=opts, **driver))
    first = fit_full_space(problem, x0, options=opts, **driver)  # then re-solve the perturbed data warm
    first.nlp.set_data(perturbed.data)
    warm_opts = {**opts, "warm_start_bound_push": 1e-9, "warm_start_bound_frac": 1e-9,
                 "warm_start_slack_bound_push": 1e-9, "warm_start_slack_bound_frac": 1e-9,
                 "warm_start_mult_bound_push": 1e-9, "mu_init": 1e-6}
    row = _row(fit_full_space(first.nlp.problem, None, warm_start=first, options=warm_opts,
                              **{k: v for k, v in driver.items()
                                 if k not in ("initialize", "parameter_copies", "formulation")}))
    row["note"] = f"warm from the solution for the unperturbed data ({first.iterations} iterations, " \
                  f"{first.wall_s:.1f} s, not counted)"
    return row


def _row(r) -> dict:
    return {"status": r.status, "iterations": r.iterations, "wall_s": r.wall_s,
            "solve_s": r.counts.get("solve_s", r.wall_s), "build_s": r.counts.get("build_s", 0.0),
            "objective": r.objective, "function_evaluations": r.evaluations,
            "gradient_evaluations": r.gradient_evaluations, "n_variables": r.counts.get("n_variables"),
            "params": dict(r.params), "note": ""}


def run_reduced(setting: dict, args, x0) -> dict:
    from cardiac_nlp.nlp.minimize import minimize_ipopt

    opts = {"tol": args.tol, "max_iter": args.max_iter, **setting}
    kind = opts.pop("_kind", "fit")
    hessian = opts.pop("hessian", "limited-memory")
    problem = make_problem(args)
    target, start, note = problem, x0, ""
    if kind != "fit":
        target = _perturbed(problem)
        if kind == "warm":
            first = minimize_ipopt(problem, x0, hessian=hessian, options=opts)
            start = first.params
            note = f"started at the optimum for the unperturbed data ({first.iterations} iterations, " \
                   f"{first.wall_s:.1f} s, not counted)"
    row = _row(minimize_ipopt(target, start, hessian=hessian, options=opts))
    row["note"] = note
    return row


COLUMNS = ("setting", "path", "status", "iterations", "wall_s", "solve_s", "build_s", "objective",
           "function_evaluations", "gradient_evaluations", "n_variables", "note")


def write_csv(rows: list[dict], path: Path) -> None:
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=COLUMNS, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow(r)


def print_table(rows: list[dict]) -> None:
    print(f"{'setting':34s} {'status':>6s} {'iter':>5s} {'wall_s':>8s} {'solve_s':>8s} {'objective':>14s} "
          f"{'f-evals':>7s}")
    for r in rows:
        obj = r.get("objective")
        print(f"{r['setting']:34s} {str(r.get('status')):>6s} {str(r.get('iterations')):>5s} "
              f"{r.get('wall_s', float('nan')):8.2f} {r.get('solve_s', float('nan')):8.2f} "
              f"{(obj if obj is not None else float('nan')):14.8g} {str(r.get('function_evaluations')):>7s}")


def plot(rows: list[dict], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [r["setting"] for r in rows]
    colours = ["tab:blue" if r["path"] == "full" else "tab:orange" for r in rows]
    fig, axes = plt.subplots(1, 2, figsize=(13, 0.32 * len(rows) + 1.8), sharey=True)
    y = range(len(rows))
    axes[0].barh(y, [r.get("wall_s") or 0.0 for r in rows], color=colours)
    axes[0].barh(y, [r.get("solve_s") or 0.0 for r in rows], color="none", edgecolor="k", hatch="//",
                 linewidth=0.5)
    axes[0].set_xscale("log")
    axes[0].set_xlabel("wall time [s] (hatched: IPOPT solve only)")
    axes[1].barh(y, [r.get("iterations") or 0 for r in rows], color=colours)
    axes[1].set_xscale("log")
    axes[1].set_xlabel("IPOPT iterations")
    for ax in axes:
        ax.grid(axis="x", which="both", alpha=0.3)
    for i, r in enumerate(rows):
        if r.get("status") not in (0, 1):
            axes[1].text((r.get("iterations") or 1) * 1.05, i, f"status {r.get('status')}", va="center",
                         fontsize=7, color="red")
    axes[0].set_yticks(list(y))
    axes[0].set_yticklabels(names, fontsize=8)
    axes[0].invert_yaxis()
    from matplotlib.patches import Patch

    axes[1].legend(handles=[Patch(color="tab:blue", label="full space"),
                            Patch(color="tab:orange", label="reduced space")], loc="lower right", fontsize=8)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="/tmp/full_options_study", help="output folder (checkpoints, CSV, PNG)")
    ap.add_argument("--resume", action="store_true", help="continue an interrupted sweep in --out")
    ap.add_argument("--n", type=int, default=1, help="cube elements per edge (0: homogeneous)")
    ap.add_argument("--gauss", type=int, default=4, help="Gauss points per mode")
    ap.add_argument("--quadrature-degree", type=int, default=2)
    ap.add_argument("--law", default="ho")
    ap.add_argument("--tol", type=float, default=1e-8)
    ap.add_argument("--max-iter", type=int, default=1000)
    ap.add_argument("--only", default="", help="comma list of setting ids (default: all)")
    ap.add_argument("--paths", default="full,reduced")
    args = ap.parse_args(argv)

    from cardiac_nlp.experiments.parameter_sets import get_parameter_set
    from cardiac_nlp.runtime.checkpoint import Checkpoint, atomic_write_json

    out = Path(args.out)
    config = {"n": args.n, "gauss": args.gauss, "quadrature_degree": args.quadrature_degree, "law": args.law,
              "tol": args.tol, "max_iter": args.max_iter, "study": "solver-options-2"}
    if not args.resume and (out / "checkpoints").exists():
        shutil.rmtree(out / "checkpoints")
    from cardiac_nlp.errors import InputError

    try:
        ckpt = Checkpoint(out, config)
    except InputError as exc:  # --resume with other settings
        print(f"error: {exc}", file=sys.stderr)
        return 2
    x0 = list(get_parameter_set("ho2009", args.law).values())
    only = {s for s in args.only.split(",") if s}
    paths = set(args.paths.split(","))
    plan = [(sid, "full", opts) for sid, opts in FULL_SETTINGS if "full" in paths]
    plan += [(sid, "reduced", opts) for sid, opts in REDUCED_SETTINGS if "reduced" in paths]
    rows = []
    for sid, path, opts in plan:
        if only and sid not in only:
            continue
        if sid in ckpt:
            row = ckpt.load(sid)
            print(f"[resume] {sid}: from checkpoint", flush=True)
        else:
            print(f"[{time.strftime('%H:%M:%S')}] {sid} {opts}", flush=True)
            try:
                row = (run_full if path == "full" else run_reduced)(dict(opts), args, x0)
            except Exception as exc:  # record the failure as a result of the setting
                row = {"status": "error", "iterations": None, "wall_s": math.nan, "solve_s": math.nan,
                       "build_s": math.nan, "objective": None, "note": f"{type(exc).__name__}: {exc}"[:300]}
            row.update(setting=sid, path=path, options={k: v for k, v in opts.items()})
            row["options"] = {k: str(v) for k, v in row["options"].items()}
            ckpt.save(sid, row)
        rows.append(row)
        print(f"    status {row.get('status')}, {row.get('iterations')} iterations, "
              f"{row.get('wall_s', float('nan')):.2f} s, objective {row.get('objective')}", flush=True)
    print_table(rows)
    write_csv(rows, out / "options_study.csv")
    atomic_write_json(out / "options_study.json", {"config": config, "rows": rows})
    model = "homogeneous" if args.n == 0 else f"FE N={args.n} (quadrature degree {args.quadrature_degree})"
    plot(rows, out / "options_study.png",
         f"IPOPT options, shear fit: {model}, G={args.gauss}/mode, ho2009 start, tol {args.tol:g}")
    print(f"wrote {out / 'options_study.csv'} and {out / 'options_study.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
