"""``cardiac-nlp shear ...``: simple-shear cubes of myocardium (thesis Paper I).

Subcommands (JSON keys are a contract; more keys may be added, none removed):

* ``shear forward --model {homogeneous,fe} [--n N] --params NAME_OR_JSON --mode MODE --shear 0.1,0.3``
  -> ``{"mode", "shear", "force_mN", ...}``
* ``shear synthetic --params NAME --scale 0.8 --model ... [--n N] [--gauss G] --out data.csv``
  -> a CSV (``mode,shear,force_mN,stress_kPa``) that :func:`~cardiac_nlp.experiments.shear.data.load_shear_data`
  reads.  Shear grid: 50 equispaced values in (0, 0.5] per mode (``--max-shear``, ``--points``); with
  ``--gauss G`` the G Gauss points of [0, max-shear] plus max-shear itself, so a fit with the same G samples
  the synthetic forces exactly (thesis Table 2.1 test).
* ``shear fit --data CSV --model ... --out DIR`` -> ``{"params", "I_mN", "evaluations",
  "gradient_evaluations", "ipopt_status", "iterations", "wall_s", "eps_rel", ...}``; DIR holds
  ``result.json``, ``stress_strain.png`` + ``stress_strain.csv`` (thesis Fig. 2.3), ``correlation.png``
  (+ ``identifiability.json``), and for ``--multistart`` ``multistart.png`` + ``multistart.csv``, for
  ``--continuation`` ``continuation.csv``.
* ``shear taylor --model fe --n 2 [--law ho]`` -> ``{"rates", "min_rate", ...}`` (thesis eq. 2.21).
* ``shear sets`` -> the named parameter sets.
"""
from __future__ import annotations

import hashlib
import math

from cardiac_nlp.cli.context import add_output_options, add_parallel_options, positive_int, run_settings
from cardiac_nlp.errors import InputError

LAWS = ("ho", "ho-ti")
MODELS = ("homogeneous", "fe")


# ----------------------------------------------------------------------------------------------------------
# Argument helpers
# ----------------------------------------------------------------------------------------------------------

def _shear_list(text: str) -> list[float]:
    values = []
    for part in str(text).split(","):
        part = part.strip()
        if not part:
            continue
        try:
            v = float(part)
        except ValueError:
            raise InputError(f"not a number: {part!r}", field="shear", fix="give e.g. --shear 0.1,0.3") from None
        if not math.isfinite(v) or v < 0:
            raise InputError(f"shear values must be finite and >= 0, got {part}", field="shear",
                             fix="give e.g. --shear 0.1,0.3")
        values.append(v)
    if not values:
        raise InputError("no shear values given", field="shear", fix="give e.g. --shear 0.1,0.3")
    return values


def _data(spec: str | None, gauss: int | None = None):
    """Shear data: a CSV path, ``builtin`` (the packaged Dokos data), or ``synthetic:MODEL`` with MODEL
    ``homogeneous`` or ``feN`` -- the Table 2.1 data: forces of that model at the ``synthetic-target``
    parameters (80 % of ho2009) at the G Gauss points of [0, 0.5] (plus 0.5), computed on the fly."""
    from cardiac_nlp.experiments.shear.data import BUILTIN_DOKOS, load_shear_data
    if spec in (None, "", "builtin", "dokos", BUILTIN_DOKOS):
        return load_shear_data(BUILTIN_DOKOS)
    text = str(spec)
    if text.lower().startswith("synthetic:"):
        from cardiac_nlp.experiments.parameter_sets import get_parameter_set
        from cardiac_nlp.experiments.shear.model import make_shear_model
        from cardiac_nlp.experiments.shear.synthetic import synthetic_data, synthetic_shear_grid
        kind = text.split(":", 1)[1].strip().lower()
        if kind in ("homogeneous", "hom"):
            model = make_shear_model("homogeneous")
        elif kind.startswith("fe") and kind[2:].isdigit() and int(kind[2:]) >= 1:
            model = make_shear_model("fe", int(kind[2:]))
        else:
            raise InputError(f"unknown synthetic data '{text}'", field="data",
                             fix="use synthetic:homogeneous or synthetic:feN, e.g. synthetic:fe1")
        data = synthetic_data(model, get_parameter_set("synthetic-target"),
                              shears=synthetic_shear_grid(gauss=gauss or 40))
        data.source = text
        return data
    return load_shear_data(spec)


def _params(spec, law: str, field: str = "params") -> dict:
    from cardiac_nlp.experiments.parameter_sets import resolve_parameters
    return resolve_parameters(spec, law, source=field)


def _model_options(args) -> dict:
    opts = {}
    if getattr(args, "force", None) and args.model == "fe":
        opts["force"] = args.force
    return opts


def _add_model_options(p, *, model_default="homogeneous", n_default=1) -> None:
    g = p.add_argument_group("model")
    g.add_argument("--model", choices=MODELS, default=model_default,
                   help=f"homogeneous deformation or Taylor-Hood FE cube (default: {model_default})")
    g.add_argument("--n", type=positive_int, default=n_default, metavar="N",
                   help=f"FE cube: N x N x N boxes of 6 tetrahedra (default: {n_default})")
    g.add_argument("--law", choices=LAWS, default="ho",
                   help="ho: orthotropic Holzapfel-Ogden (8 parameters); ho-ti: transversely isotropic "
                        "(a, b, a_f, b_f) (default: ho)")
    g.add_argument("--force", choices=("reaction", "dpsi_dF"), default="reaction",
                   help="FE force: consistent reaction incl. the pressure term, or the thesis's eq. 2.16 "
                        "surface integral of dpsi/dF (default: reaction)")
    g.add_argument("--threads", type=positive_int, default=None, metavar="T",
                   help="OpenMP/MKL threads of the solver (default: 1 for cubes below 5000 dofs, where "
                        "threads only add overhead)")


def _threads(args, dofs: int) -> None:
    from cardiac_nlp.runtime.threads import limit_threads
    if args.threads is not None:
        limit_threads(args.threads)
    elif dofs < 5000:
        limit_threads(1)


def _expected_dofs(args) -> int:
    if args.model != "fe":
        return 0
    n = args.n
    nodes = (2 * n + 1) ** 3
    return 3 * nodes + (n + 1) ** 3


# ----------------------------------------------------------------------------------------------------------
# forward
# ----------------------------------------------------------------------------------------------------------

def forward_handler(args, ctx) -> dict:
    import numpy as np
    from cardiac_nlp.experiments.shear.model import make_shear_model, parse_mode

    mode = args.mode.upper()
    parse_mode(mode)
    shears = _shear_list(args.shear)
    params = _params(args.params, args.law)
    _threads(args, _expected_dofs(args))
    model = make_shear_model(args.model, args.n, args.law, **_model_options(args))
    order = np.argsort(shears, kind="stable")
    resp = model.forces(mode, np.asarray(shears)[order], params)
    force = np.empty(len(shears))
    force[order] = resp.force
    area = model.face_area
    return {"mode": mode, "shear": shears, "force_mN": force.tolist(),
            "stress_kPa": (force / area).tolist(), "model": args.model,
            "n": args.n if args.model == "fe" else None, "law": model.law.name, "params": params}


# ----------------------------------------------------------------------------------------------------------
# synthetic
# ----------------------------------------------------------------------------------------------------------

def synthetic_handler(args, ctx) -> dict:
    import os

    import numpy as np
    from cardiac_nlp.experiments.shear.model import MODES, make_shear_model, parse_mode
    from cardiac_nlp.experiments.shear.synthetic import synthetic_data, synthetic_shear_grid

    base = _params(args.params, args.law)
    if not (math.isfinite(args.scale) and args.scale > 0):
        raise InputError(f"--scale must be a positive number, got {args.scale:g}", field="scale")
    if not (math.isfinite(args.max_shear) and args.max_shear > 0):
        raise InputError(f"--max-shear must be a positive number, got {args.max_shear:g}", field="max-shear")
    modes = [m.strip().upper() for m in args.modes.split(",")] if args.modes else list(MODES)
    for m in modes:
        parse_mode(m)
    out = args.out
    if os.path.isdir(out):
        raise InputError("is a folder", source=out, field="out", fix="give a CSV file name")
    if os.path.exists(out) and not args.overwrite:
        raise InputError("file exists", source=out, field="out", fix="pass --overwrite or choose another --out")
    parent = os.path.dirname(os.path.abspath(out))
    if not os.path.isdir(parent):
        raise InputError("the folder of the output file does not exist", source=out, field="out")
    params = {k: v * args.scale for k, v in base.items()}
    _threads(args, _expected_dofs(args))
    model = make_shear_model(args.model, args.n, args.law, **_model_options(args))
    shears = synthetic_shear_grid(args.max_shear, args.points, args.gauss)
    data = synthetic_data(model, params, modes, shears)
    data.to_csv(out)
    return {"out": out, "modes": modes, "points_per_mode": int(shears.size), "max_shear": float(args.max_shear),
            "gauss": args.gauss, "params": params, "model": args.model,
            "n": args.n if args.model == "fe" else None, "law": model.law.name,
            "max_force_mN": {m: float(np.max(c.force_mN)) for m, c in data.curves.items()}}


# ----------------------------------------------------------------------------------------------------------
# fit
# ----------------------------------------------------------------------------------------------------------

def _ipopt_options(pairs) -> dict:
    out = {}
    for text in pairs or []:
        if "=" not in text:
            raise InputError(f"--ipopt-option expects KEY=VALUE, got {text!r}", field="ipopt-option")
        k, v = text.split("=", 1)
        k, v = k.strip(), v.strip()
        for conv in (int, float):
            try:
                v = conv(v)
                break
            except ValueError:
                continue
        out[k] = v
    return out


def _levels(args) -> list:
    if args.levels:
        levels = []
        for part in args.levels.split(","):
            part = part.strip().lower()
            if part in ("hom", "homogeneous"):
                levels.append("homogeneous")
            else:
                try:
                    v = int(part)
                except ValueError:
                    raise InputError(f"bad level {part!r}", field="levels",
                                     fix="give e.g. homogeneous,1,2,4") from None
                if v < 1:
                    raise InputError(f"bad level {part!r}", field="levels", fix="FE levels are N >= 1")
                levels.append(v)
        return levels
    if args.model == "homogeneous":
        return ["homogeneous"]
    from cardiac_nlp.experiments.shear.fit import CONTINUATION_LEVELS
    levels = [lv for lv in CONTINUATION_LEVELS if lv == "homogeneous" or lv <= args.n]
    if args.n not in levels:
        levels.append(args.n)
    return levels


def _fit_options(args) -> dict:
    opts = {"optimizer": args.optimizer, "space": args.space, "scaling": args.scaling, "gradient": args.gradient}
    if args.optimizer == "ipopt":
        opts["hessian"] = args.hessian
    ipopt = _ipopt_options(args.ipopt_option)
    if args.max_iter is not None:
        ipopt["max_iter" if args.optimizer == "ipopt" else "maxiter"] = args.max_iter
    if ipopt:
        opts["options"] = ipopt
    return opts


def _data_fingerprint(data) -> str:
    h = hashlib.sha256()
    for m, c in data.curves.items():
        h.update(m.encode())
        h.update(c.shear.tobytes())
        h.update(c.force_mN.tobytes())
    return h.hexdigest()[:16]


def fit_handler(args, ctx) -> dict:
    from cardiac_nlp.experiments.shear import figures
    from cardiac_nlp.experiments.shear import fit as sf
    from cardiac_nlp.experiments.shear.identifiability import identifiability
    from cardiac_nlp.experiments.shear.problem import ShearFitProblem
    from cardiac_nlp.nlp.result import FitResult, jsonable
    from cardiac_nlp.reports.tables import write_csv
    from cardiac_nlp.runtime.checkpoint import Checkpoint, atomic_write_json

    # ---- validate everything before an output folder exists
    init = _params(args.init, args.law, field="init")
    data = _data(args.data, args.gauss)
    if args.space == "full":
        if args.multistart or args.continuation:
            raise InputError("--multistart/--continuation run in the reduced space only", field="space",
                             fix="drop --space full")
    if args.multistart is not None and args.multistart < 1:
        raise InputError("--multistart needs K >= 1 starts", field="multistart")
    if args.upper is not None and not (args.upper > 0):
        raise InputError(f"--upper must be positive, got {args.upper:g}", field="upper")
    levels = _levels(args) if args.continuation else None
    fit_opts = _fit_options(args)
    _threads(args, _expected_dofs(args))
    problem = ShearFitProblem(data, args.model, args.n, args.law, gauss=args.gauss, upper=args.upper,
                                 model_options=_model_options(args))
    eps_rel = problem.eps_rel()
    settings = run_settings(args, exclude=("threads",))
    settings["data_sha"] = _data_fingerprint(data)
    log = ctx.logger

    with ctx.output_dir(args.out, overwrite=args.overwrite, resume=args.resume) as out:
        ckpt = Checkpoint(out, settings)
        summary: dict = {}
        cont_runs = None
        if levels:
            log.info("mesh continuation over %s", levels)

            def on_level(name, res):
                log.info("level %s: I = %.6g mN (%d evaluations, status %s)", name, sf.misfit_mN(res),
                         res.evaluations, res.status)

            cont_runs = sf.mesh_continuation(problem, init, levels, fit_options=fit_opts, checkpoint=ckpt,
                                             progress=ctx.progress, on_level=on_level)
            rows = [{"level": name, "dofs": r.counts.get("dofs", 0), "I_mN": sf.misfit_mN(r),
                     "evaluations": r.evaluations, "gradient_evaluations": r.gradient_evaluations,
                     "iterations": r.iterations, "ipopt_status": r.status, "wall_s": r.wall_s, **r.params}
                    for name, r in cont_runs]
            write_csv(out / "continuation.csv", rows)
            summary["continuation"] = rows
        ms = None
        if args.multistart:
            log.info("multi-start: %d starts (seed %d, P_max %g, upper bound %g)", args.multistart, args.seed,
                     args.p_max, args.upper or sf.MULTISTART_UPPER_BOUND)
            ms = sf.multistart(problem, args.multistart, seed=args.seed, p_max=args.p_max,
                               upper=args.upper or sf.MULTISTART_UPPER_BOUND, fit_options=fit_opts,
                               checkpoint=ckpt, workers=args.workers, scheduler=args.scheduler,
                               progress=ctx.progress, threads=args.threads or 1)
            ms_rows = [{"start": k, "I_mN": r["I_mN"], "success": r["success"], "status": r["status"],
                        "evaluations": r["evaluations"], "iterations": r["iterations"],
                        **{f"start_{n}": v for n, v in zip(problem.param_names, r["start"])},
                        **(r["params"] or {})} for k, r in enumerate(ms.runs)]
            write_csv(out / "multistart.csv", ms_rows)
            summary["multistart"] = ms.summary()
            summary["multistart"]["total_evaluations"] = int(sum(r["evaluations"] for r in ms.runs))
        if cont_runs is None and ms is None:
            if "fit" in ckpt:
                final = FitResult.from_dict(ckpt.load("fit"))
            else:
                final = sf.fit(problem, init, **fit_opts)
                ckpt.save("fit", final.to_dict())
        elif ms is not None and ms.best is not None and (
                cont_runs is None or ms.best["I_mN"] < sf.misfit_mN(cont_runs[-1][1])):
            best = ms.best
            final = FitResult(params=best["params"], objective=best["I_mN"] ** 2, status=best["status"],
                              message=best["message"], success=best["success"], iterations=best["iterations"],
                              evaluations=best["evaluations"], gradient_evaluations=best["gradient_evaluations"],
                              wall_s=best["wall_s"], optimizer=args.optimizer,
                              settings={"source": f"multistart start {ms.best_index}"})
        elif cont_runs is not None:
            final = cont_runs[-1][1]
        else:
            raise InputError("every multi-start failed", field="multistart", fix="try more starts or a lower --p-max")
        if cont_runs is not None and ms is not None and ms.best is not None:
            ref = sf.misfit_mN(cont_runs[-1][1])
            summary["multistart_vs_continuation"] = {
                "continuation_I_mN": ref, "multistart_best_I_mN": ms.best["I_mN"],
                "relative_difference": (ms.best["I_mN"] - ref) / ref}
        m_final = problem.param_vector(final.params)
        # ---- figures, identifiability
        I_final = sf.misfit_mN(final)
        rows = figures.stress_strain_rows(problem, m_final)
        write_csv(out / "stress_strain.csv", rows)
        figures.plot_stress_strain(rows, out / "stress_strain.png",
                                   title=f"{problem.label}, law {problem.law}: I = {I_final:.4g} mN")
        ident = identifiability(problem, m_final)
        atomic_write_json(out / "identifiability.json", jsonable(ident))
        figures.plot_correlation(ident, out / "correlation.png",
                                 title=f"correlation at the optimum ({problem.label})")
        if ms is not None:
            figures.plot_multistart(ms.minima.tolist(), out / "multistart.png",
                                    reference=sf.misfit_mN(cont_runs[-1][1]) if cont_runs else None,
                                    title=f"multi-start, {problem.label}: {len(ms.runs)} starts, seed {args.seed}")
        result = {"params": final.params, "I_mN": I_final, "evaluations": final.evaluations,
                  "gradient_evaluations": final.gradient_evaluations, "ipopt_status": final.status,
                  "status_message": final.message, "success": final.success,
                  "iterations": final.iterations, "wall_s": final.wall_s, "eps_rel": eps_rel,
                  "model": problem.label, "dofs": problem.dofs, "law": problem.law, "gauss": problem.gauss,
                  "optimizer": final.optimizer or args.optimizer, "space": args.space,
                  "active_bounds": final.active_bounds,
                  "multipliers": {k: final.multipliers.get(k, {}) for k in ("lower", "upper")},
                  "data": data.source, "init": init, **summary,
                  "identifiability": {k: ident[k] for k in ("standard_errors", "relative_standard_errors",
                                                            "strong_correlations", "at_bounds", "residual_sd_mN",
                                                            "condition_number")},
                  "sloppiest_direction": ident["sloppy_directions"][0] if ident["sloppy_directions"] else None,
                  "history": final.history}
        atomic_write_json(out / "result.json", jsonable(result))
    result = {k: v for k, v in result.items() if k != "history"}
    result["out"] = str(args.out)
    return result


# ----------------------------------------------------------------------------------------------------------
# taylor
# ----------------------------------------------------------------------------------------------------------

def taylor_handler(args, ctx) -> dict:
    from cardiac_nlp.experiments.shear.problem import ShearFitProblem, taylor_check

    data = _data(args.data)
    params = _params(args.params, args.law)
    if not (args.h0 > 0 and math.isfinite(args.h0)):
        raise InputError(f"--h0 must be positive, got {args.h0:g}", field="h0")
    _threads(args, _expected_dofs(args))
    problem = ShearFitProblem(data, args.model, args.n, args.law, gauss=args.gauss,
                                 model_options=_model_options(args))
    per = args.per_parameter or args.model == "homogeneous"  # per-parameter tests are cheap without a PDE
    res = taylor_check(problem, params, seed=args.seed, h0=args.h0, steps=args.steps, per_parameter=per)
    out = {"rates": res["rates"], "min_rate": res["min_rate"], "passed": bool(res["min_rate"] >= 1.9),
           "remainders": res["remainders"], "h": res["h"], "rates_0": res["rates_0"],
           "model": problem.label, "dofs": problem.dofs, "law": problem.law, "gauss": problem.gauss,
           "I_mN": res["I_mN"], "params": params, "direction": res["direction"]}
    if "per_parameter" in res:
        out["per_parameter"] = {k: v["rates"] for k, v in res["per_parameter"].items()}
        out["per_parameter_min_rate"] = min(v["min_rate"] for v in res["per_parameter"].values())
    return out


def sets_handler(args, ctx) -> dict:
    from cardiac_nlp.experiments.parameter_sets import list_parameter_sets
    return {"sets": list_parameter_sets()}


# ----------------------------------------------------------------------------------------------------------
# Registration
# ----------------------------------------------------------------------------------------------------------

def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "shear", help="simple-shear cubes: forward forces, synthetic data, parameter fits, gradient checks",
        description="Simple shear of 3 mm myocardium cubes (Dokos et al. 2002; thesis Paper I): the "
                    "Holzapfel-Ogden law on a homogeneous deformation or a Taylor-Hood FE cube, the misfit "
                    "of eq. 2.15 over G Gauss points per mode, adjoint gradients and IPOPT/SLSQP fits.")
    sub = parser.add_subparsers(title="subcommands", metavar="SUBCOMMAND")

    p = sub.add_parser("forward", help="model shear force at given amounts of shear",
                       description="Shear force (mN) on the moving plate for one mode at the given amounts of "
                                   "shear gamma = c / L.")
    _add_model_options(p)
    p.add_argument("--params", default="ho2009", metavar="NAME_OR_JSON",
                   help="a parameter set name (see 'shear sets') or a JSON object, e.g. "
                        "'{\"base\": \"ho2009\", \"a\": 0.1}' (default: ho2009)")
    p.add_argument("--mode", required=True, type=str, help="FS, FN, SF, SN, NF or NS")
    p.add_argument("--shear", required=True, type=str, metavar="LIST",
                   help="comma-separated amounts of shear, e.g. 0.1,0.3")
    p.set_defaults(handler=forward_handler)

    p = sub.add_parser("synthetic", help="write synthetic shear data of a model (thesis Table 2.1)",
                       description="Forces of a model on a shear grid, written as a CSV the data loader reads "
                                   "(mode, shear, force_mN, stress_kPa).  Grid: --points equispaced values in "
                                   "(0, --max-shear] per mode, or with --gauss G the G Gauss points of "
                                   "[0, --max-shear] plus --max-shear (exact Gauss sampling for a fit with "
                                   "the same G).")
    _add_model_options(p)
    p.add_argument("--params", default="ho2009", metavar="NAME_OR_JSON", help="parameter set (default: ho2009)")
    p.add_argument("--scale", type=float, default=1.0,
                   help="multiply every parameter (Table 2.1 target: 0.8; default: 1)")
    p.add_argument("--gauss", "--gauss-points", dest="gauss", type=positive_int, default=None, metavar="G",
                   help="use the G Gauss points of [0, max-shear] as the grid")
    p.add_argument("--max-shear", type=float, default=0.5, help="largest amount of shear (default: 0.5)")
    p.add_argument("--points", type=positive_int, default=50, help="grid points per mode (default: 50)")
    p.add_argument("--modes", default=None, metavar="LIST", help="modes to write (default: all six)")
    p.add_argument("--out", required=True, metavar="FILE.csv", help="output CSV file (written atomically)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing file")
    p.set_defaults(handler=synthetic_handler)

    p = sub.add_parser("fit", help="fit the material parameters to shear data (IPOPT or SLSQP)",
                       description="Minimise the misfit I of thesis eq. 2.15 (G Gauss points per mode) over the "
                                   "material parameters, from --init, by multi-start (--multistart K, thesis "
                                   "§2.2.3) and/or by mesh continuation (--continuation: homogeneous -> N = 1, "
                                   "2, 4, 6, 8 up to --n, Table 2.2).  Results: result.json, stress-strain "
                                   "figure + CSV, correlation figure, multi-start spread figure.")
    p.add_argument("--data", default="builtin", metavar="CSV",
                   help="shear data CSV, 'builtin' for the packaged Dokos et al. (2002) data (default), or "
                        "'synthetic:homogeneous' / 'synthetic:feN': Table 2.1 data of that model at 80 %% of "
                        "ho2009 on the --gauss Gauss points")
    _add_model_options(p)
    p.add_argument("--init", default="ho2009", metavar="NAME_OR_JSON",
                   help="initial parameters: set name or JSON (default: ho2009)")
    p.add_argument("--gauss", "--gauss-points", dest="gauss", type=positive_int, default=40, metavar="G",
                   help="Gauss points per mode (default: 40, thesis)")
    p.add_argument("--multistart", type=int, default=None, metavar="K",
                   help="K random starts (thesis: 30) with upper bound 60 instead of one fit")
    p.add_argument("--p-max", type=float, default=40.0, help="multi-start P_max (default: 40)")
    p.add_argument("--seed", type=int, default=0, help="multi-start seed (default: 0)")
    p.add_argument("--continuation", action="store_true",
                   help="mesh continuation from the homogeneous model up to --n, each level warm-started")
    p.add_argument("--levels", default=None, metavar="LIST",
                   help="continuation levels, e.g. homogeneous,1,2,4 (default: homogeneous,1,2,4,6,8 up to --n)")
    p.add_argument("--space", choices=("reduced", "full"), default="reduced",
                   help="reduced space (states eliminated, adjoint gradient) or full space (Pyomo)")
    p.add_argument("--optimizer", choices=("ipopt", "slsqp"), default="ipopt", help="default: ipopt")
    p.add_argument("--hessian", choices=("gauss-newton", "limited-memory"), default="gauss-newton",
                   help="IPOPT Hessian: Gauss-Newton J^T W J from the adjoint Jacobians (default; 5-10x fewer "
                        "evaluations than L-BFGS in our measurements) or limited-memory (L-BFGS)")
    p.add_argument("--scaling", choices=("log", "ref", "none"), default="log",
                   help="optimisation variables: log m (default), m / m_ref, or m")
    p.add_argument("--gradient", choices=("adjoint", "fd"), default="adjoint",
                   help="adjoint gradient (default) or finite differences (comparison only)")
    p.add_argument("--upper", type=float, default=None,
                   help="upper bound of every parameter (default: none; multi-start: 60)")
    p.add_argument("--max-iter", type=positive_int, default=None, help="optimiser iteration limit")
    p.add_argument("--ipopt-option", action="append", default=None, metavar="KEY=VALUE",
                   help="IPOPT option passed verbatim (repeatable), e.g. tol=1e-10")
    add_output_options(p)
    add_parallel_options(p)
    p.set_defaults(handler=fit_handler)

    p = sub.add_parser("taylor", help="Taylor remainder test of the adjoint gradient (thesis eq. 2.21)",
                       description="|I^2(m + h dm) - I^2(m) - h dI^2.dm| for halving h with all parameters "
                                   "perturbed at once; the rates must be ~2.")
    p.add_argument("--data", default="builtin", metavar="CSV", help="shear data (default: builtin Dokos)")
    _add_model_options(p, model_default="fe", n_default=1)
    p.add_argument("--params", default="ho2009", metavar="NAME_OR_JSON", help="point of the test (default: ho2009)")
    p.add_argument("--gauss", "--gauss-points", dest="gauss", type=positive_int, default=4, metavar="G",
                   help="Gauss points per mode (default: 4, for speed; the gradient is exact for any G)")
    p.add_argument("--h0", type=float, default=0.01, help="first step in log-parameter space (default: 0.01)")
    p.add_argument("--steps", type=positive_int, default=4, help="number of step sizes (default: 4)")
    p.add_argument("--seed", type=int, default=0, help="seed of the random direction (default: 0)")
    p.add_argument("--per-parameter", action="store_true",
                   help="also test each parameter direction alone with the FE model (n more tests; always "
                        "done for the cheap homogeneous model)")
    p.set_defaults(handler=taylor_handler)

    p = sub.add_parser("sets", help="list the named parameter sets (thesis Table 2.4 and others)",
                       description="The named Holzapfel-Ogden parameter sets usable as --params/--init.")
    p.set_defaults(handler=sets_handler)
