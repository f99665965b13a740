"""``cardiac-nlp demo``: the main job on built-in data, a few minutes on a laptop.

1. Paper I shear fit of the shipped Dokos et al. (2002) data: homogeneous model from the Holzapfel-Ogden 2009
   parameters, then the finite-element cube warm-started from it, solved twice from the same start -- in
   reduced space (Newton-eliminated states, adjoint gradient, IPOPT through cyipopt) and in full space (Pyomo
   model with the discretised equilibrium as constraints, IPOPT through our bridge) -- side by side.
2. Land et al. (2015) benchmark: Problem 1 (beam under follower pressure) and Problem 2 (inflation of the
   truncated-ellipsoid ventricle to 10 kPa).

Everything is written into one report folder (JSON, CSV, PNG figures, VTU/XDMF meshes) whose path is printed.
"""
from __future__ import annotations

import time

from cardiac_nlp.cli.context import add_output_options, positive_int

DEFAULT_OUT = "cardiac-nlp-demo"


def _shear_part(out, args, ctx) -> dict:
    from cardiac_nlp.experiments.parameter_sets import get_parameter_set
    from cardiac_nlp.experiments.shear import figures
    from cardiac_nlp.experiments.shear import fit as sf
    from cardiac_nlp.experiments.shear.data import load_builtin_dokos
    from cardiac_nlp.experiments.shear.problem import ShearFitProblem
    from cardiac_nlp.reports.tables import write_csv
    from cardiac_nlp.runtime.checkpoint import atomic_write_json

    log = ctx.logger
    folder = out / "shear"
    folder.mkdir()
    data = load_builtin_dokos()
    init = get_parameter_set("ho2009", "ho")
    hom = ShearFitProblem(data, "homogeneous", gauss=args.gauss)
    log.info("shear: homogeneous fit from ho2009 (G = %d)", args.gauss)
    r_hom = sf.fit(hom, init)
    fe = ShearFitProblem(data, "fe", args.n, gauss=args.gauss,
                            model_options={"quadrature_degree": args.quadrature_degree})
    runs = {"homogeneous": (hom, r_hom)}
    log.info("shear: FE N = %d (%d dofs per state), reduced space from the homogeneous optimum", args.n, fe.dofs)
    runs["fe-reduced"] = (fe, sf.fit(fe, r_hom.params, optimizer="ipopt", space="reduced"))
    if not args.skip_full_space:
        log.info("shear: FE N = %d, full space from the same start", args.n)
        runs["fe-full"] = (fe, sf.fit(fe, r_hom.params, optimizer="ipopt", space="full"))
    table = []
    for name, (pb, res) in runs.items():
        rows = figures.stress_strain_rows(pb, pb.param_vector(res.params))
        write_csv(folder / f"stress_strain_{name}.csv", rows)
        figures.plot_stress_strain(rows, folder / f"stress_strain_{name}.png",
                                   title=f"{name} ({pb.label}): I = {sf.misfit_mN(res):.4g} mN")
        atomic_write_json(folder / f"result_{name}.json", res.to_dict())
        table.append({"run": name, "model": pb.label, "I_mN": sf.misfit_mN(res), "iterations": res.iterations,
                      "evaluations": res.evaluations, "gradient_evaluations": res.gradient_evaluations,
                      "wall_s": res.wall_s, "ipopt_status": res.status, **res.params})
    write_csv(folder / "comparison.csv", table)
    _plot_histories(runs, folder / "convergence.png")
    return {"eps_rel": hom.eps_rel(), "gauss": args.gauss, "n": args.n, "runs": table}


def _plot_histories(runs, path) -> None:
    """Objective per IPOPT iteration for each run (the full-vs-reduced convergence history)."""
    import csv

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    rows = []
    for name, (_, res) in runs.items():
        hist = [h for h in res.history if isinstance(h, dict) and "objective" in h]
        if not hist:
            continue
        it = [h.get("iter", k) for k, h in enumerate(hist)]
        obj = [h["objective"] for h in hist]
        ax.semilogy(it, obj, marker="o", ms=3, label=f"{name} ({res.wall_s:.1f} s)")
        rows += [{"run": name, "iter": i, "objective": o, "inf_pr": h.get("inf_pr"), "inf_du": h.get("inf_du")}
                 for i, o, h in zip(it, obj, hist)]
    ax.set_xlabel("IPOPT iteration")
    ax.set_ylabel("objective I^2 (mN^2)")
    ax.set_title("shear fit: convergence histories")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)
    with open(path.with_suffix(".csv"), "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=["run", "iter", "objective", "inf_pr", "inf_du"])
        w.writeheader()
        w.writerows(rows)


def _land_part(out, args, ctx) -> dict:
    from cardiac_nlp.benchmarks.land2015 import run_problem1
    from cardiac_nlp.benchmarks.land2015_ventricle import build_problem
    from cardiac_nlp.mechanics.newton import ContinuationSolver
    from cardiac_nlp.mechanics.observations import CavityVolume
    from cardiac_nlp.mesh.io import write_fields
    from cardiac_nlp.reports.mesh_figures import plot_deformed_mesh
    from cardiac_nlp.runtime.checkpoint import atomic_write_json

    folder = out / "land2015"
    folder.mkdir()
    ctx.logger.info("Land 2015 problem 1 (beam)")
    p1 = run_problem1(1)
    atomic_write_json(folder / "problem1.json", p1)
    ctx.logger.info("Land 2015 problem 2 (ventricle inflation to 10 kPa)")
    t0 = time.perf_counter()
    pb, lv = build_problem(2, 0)
    solver = ContinuationSolver(pb, max_increment={"pressure:endo": 1.0})
    steps = ctx.progress(total=10, desc="inflation (kPa)")
    res = None
    for k in range(1, 11):  # one converged state per kPa, so progress shows load steps
        res = solver.solve({"pressure:endo": [float(k)]}, None if res is None else res.w)
        steps.update(1)
    steps.close()
    w = res.w
    u = pb.space.vertex_displacement(w)
    vol = CavityVolume(pb, "endo", base_point=(0, 0, lv.geometry.base_z))
    p2 = {"endo_apex": (lv.mesh.points[lv.endo_apex_vertex] + u[lv.endo_apex_vertex]).tolist(),
          "epi_apex": (lv.mesh.points[lv.epi_apex_vertex] + u[lv.epi_apex_vertex]).tolist(),
          "cavity_volume_mm3": vol.value(w), "reference_cavity_volume_mm3": vol.value(pb.zero_state()),
          "dofs": pb.space.n_dofs, "newton_iterations": solver.stats["newton_iterations"],
          "seconds": time.perf_counter() - t0}
    atomic_write_json(folder / "problem2.json", p2)
    write_fields(folder / "problem2.vtu", lv.mesh, {"w": w})
    write_fields(folder / "problem2.xdmf", lv.mesh, {"w": w})
    plot_deformed_mesh(lv.mesh, u, folder / "problem2.png", surfaces=("epi",),
                       title="Land 2015 problem 2: inflation to 10 kPa")
    return {"problem1": {k: p1[k] for k in ("point", "dofs", "newton_iterations")},
            "problem2": {k: p2[k] for k in ("endo_apex", "epi_apex", "cavity_volume_mm3", "dofs")}}


def demo_handler(args, ctx) -> dict:
    from cardiac_nlp.runtime.checkpoint import atomic_write_json

    t0 = time.perf_counter()
    with ctx.output_dir(args.out, overwrite=args.overwrite) as out:
        summary = {"shear": _shear_part(out, args, ctx), "land2015": _land_part(out, args, ctx)}
        summary["seconds"] = time.perf_counter() - t0
        atomic_write_json(out / "summary.json", summary)
    summary["out"] = str(args.out)
    ctx.logger.info("report written to %s", args.out)
    return summary


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "demo", help="the main job on built-in data: Dokos shear fit (reduced vs full space) + Land benchmark",
        description=__doc__)
    p.add_argument("--n", type=positive_int, default=1, help="FE cube elements per edge (default 1)")
    p.add_argument("--gauss", type=positive_int, default=10,
                   help="Gauss points per shear mode (default 10; the thesis uses 40)")
    p.add_argument("--quadrature-degree", type=positive_int, default=2,
                   help="FE quadrature degree used by both paths (default 2: a small full-space NLP)")
    p.add_argument("--skip-full-space", action="store_true", help="only the reduced-space FE fit")
    add_output_options(p, default=DEFAULT_OUT)
    p.set_defaults(handler=demo_handler)
