"""``cardiac-nlp discover``: which physics is the model missing? (model-discrepancy discovery)

``cardiac-nlp discover --problem {shear,lv} --data ... [--model homogeneous|fe] [--law ho-ti|ho|...]
[--mesh ...] --out DIR --json`` fits the starting model (``--law``), analyses the residuals per region
against the noise, scores every candidate effect of the problem's catalogue at theta_e = 0 by adjoints with
a Gauss-Newton curvature, confirms the best by refits with a likelihood-ratio test and BIC, adds the winner
and repeats until nothing is significant.

JSON keys (a contract; more may be added, none removed): ``steps`` (each with ``effect``, ``score``,
``misfit_before``, ``misfit_after``, ...), ``final_misfit``, ``final_model``, ``final_params``, ``out``.
DIR holds ``discovery.json``, ``report.md``, ``residual_maps.png``, ``scores.png`` and the problem's
figures; with ``--resume`` an interrupted run continues from its finished fits.
"""
from __future__ import annotations

from cardiac_nlp.cli.context import add_output_options, positive_float, positive_int, run_settings
from cardiac_nlp.errors import InputError

PROBLEMS = ("shear", "lv")


def _probability(text: str) -> float:
    import argparse
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number in (0, 1), got {text!r}") from None
    if not (0 < v < 1):
        raise argparse.ArgumentTypeError(f"expected a number in (0, 1), got {text}")
    return v


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "discover", help="name the physics a fitted model is missing: residual analysis, adjoint score tests, "
                         "confirmation refits",
        description=__doc__.split("\n\n", 1)[1])
    p.add_argument("--problem", choices=PROBLEMS, required=True, help="shear cube or left ventricle")
    p.add_argument("--data", default=None,
                   help="shear: a CSV (mode,shear,force_mN | stress_kPa | x,y,mode) or 'builtin' (Dokos et al. "
                        "2002, default); lv: STRAINS.csv,PRESSURE_VOLUME.csv (time,segment,direction,strain and "
                        "time,pressure_kPa,volume_mL)")
    p.add_argument("--model", choices=("homogeneous", "fe"), default=None,
                   help="shear: homogeneous deformation (default) or FE cube; lv: fe only")
    p.add_argument("--n", type=positive_int, default=1, metavar="N", help="FE shear cube: N elements per edge")
    p.add_argument("--law", default="ho-ti",
                   help="starting model: ho-ti (default), ho, or a base with invariant terms, e.g. ho-ti+n")
    p.add_argument("--init", default="ho2009",
                   help="shear: starting parameters (set name or JSON; default ho2009); lv: JSON of a, b, a_f, "
                        "b_f (default Paper II material)")
    p.add_argument("--noise", type=positive_float, default=None,
                   help="the measurement noise sigma when known (shear: mN, or a fraction with "
                        "--noise-model relative; lv: strain units); default: estimated from the residuals")
    p.add_argument("--noise-model", choices=("absolute", "relative"), default="absolute",
                   help="shear: errors of one size (default) or proportional to the force")
    p.add_argument("--alpha", type=_probability, default=0.01,
                   help="family-wise significance level of each test (default 0.01)")
    p.add_argument("--max-steps", type=int, default=4, help="at most this many effects are added (default 4)")
    p.add_argument("--confirm", type=positive_int, default=3,
                   help="refit the best N significant candidates per round (default 3)")
    p.add_argument("--collinearity", type=_probability, default=0.99,
                   help="|cos| of two candidates' effects above which the data cannot tell them apart")
    p.add_argument("--candidates", default=None,
                   help="comma-separated candidate names to score (default: the whole catalogue)")
    g = p.add_argument_group("lv geometry")
    g.add_argument("--mesh", metavar="FILE", default=None,
                   help="lv: your own tetrahedral mesh with endo/epi/base facet markers (default: generated)")
    g.add_argument("--size", default="small", help="lv: generated mesh size (default small)")
    g.add_argument("--spring", type=float, default=1.0, help="lv: basal spring stiffness of the starting model "
                                                              "(kPa/mm, default 1.0)")
    add_output_options(p)
    p.set_defaults(handler=discover_handler)


def _select(catalogue, names):
    if not names:
        return None
    wanted = [n.strip() for n in names.split(",") if n.strip()]
    known = {c.name: c for c in catalogue}
    unknown = [n for n in wanted if n not in known]
    if unknown:
        raise InputError(f"unknown candidate(s) {', '.join(unknown)}", field="candidates",
                         fix=f"use names from {', '.join(known)}")
    return [known[n] for n in wanted]


def _shear_problem(args):
    from cardiac_nlp.cli.cmd_shear import _data, _params
    from cardiac_nlp.experiments.shear.discovery import SHEAR_CANDIDATES, ShearDiscovery

    model = args.model or "homogeneous"
    data = _data(args.data)
    init = _params(args.init, "ho", field="init") if args.init else "ho2009"
    if args.mesh:
        raise InputError("--mesh is for --problem lv", field="mesh", fix="the shear cube is generated (--n)")
    return ShearDiscovery(data, model, args.n, args.law, init=init, noise=args.noise,
                          noise_model=args.noise_model, candidates=_select(SHEAR_CANDIDATES, args.candidates))


def _lv_problem(args):
    import json

    from cardiac_nlp.experiments.lv.data import load_measurements
    from cardiac_nlp.experiments.lv.discovery import LVDiscovery, lv_candidates
    from cardiac_nlp.experiments.lv.model import load_geometry

    if args.model not in (None, "fe"):
        raise InputError("the LV is a finite-element model only", field="model", fix="drop --model or use fe")
    if not args.data or "," not in args.data:
        raise InputError("--data needs the strain and the pressure/volume files", field="data",
                         fix="give --data strains.csv,pressure_volume.csv")
    strains, volumes = (s.strip() for s in args.data.split(",", 1))
    meas = load_measurements(strains, volumes)
    geom = load_geometry(args.mesh, size=args.size)
    material = None
    if args.init and args.init != "ho2009":
        try:
            material = json.loads(args.init)
        except json.JSONDecodeError as exc:
            raise InputError(f"malformed JSON material ({exc.msg})", field="init",
                             fix='give e.g. {"a": 1.291, "b": 5.0, "a_f": 2.582, "b_f": 5.0}') from None
    cands = lv_candidates(geom, meas)
    return LVDiscovery(geom, meas, material=material, law=args.law, spring=args.spring, noise=args.noise,
                       candidates=_select(cands, args.candidates))


def discover_handler(args, ctx) -> dict:
    from pathlib import Path

    from cardiac_nlp.discovery.loop import discover
    from cardiac_nlp.discovery.report import write_report
    from cardiac_nlp.runtime.checkpoint import Checkpoint
    from cardiac_nlp.runtime.threads import limit_threads

    if args.max_steps < 0:
        raise InputError(f"--max-steps must be >= 0, got {args.max_steps}", field="max-steps")
    limit_threads(1)
    problem = _shear_problem(args) if args.problem == "shear" else _lv_problem(args)
    settings = run_settings(args)
    with ctx.output_dir(args.out, overwrite=args.overwrite, resume=args.resume) as out:
        ckpt = Checkpoint(out, settings)
        result = discover(problem, alpha=args.alpha, max_steps=args.max_steps, confirm=args.confirm,
                          collinearity=args.collinearity, checkpoint=ckpt, progress=ctx.logger.info)
        files = write_report(result, out)
    d = result.to_dict()
    final = Path(args.out)
    files = {"json": str(final / Path(files["json"]).name), "markdown": str(final / Path(files["markdown"]).name),
             "figures": [str(final / Path(f).name) for f in files["figures"]]}
    return {"problem": args.problem, "initial_model": d["initial_model"], "initial_misfit": d["initial_misfit"],
            "steps": [{k: s[k] for k in ("effect", "kind", "where", "score", "rank", "misfit_before",
                                         "misfit_after", "relative_drop", "group", "ambiguous_with", "params")}
                      for s in d["steps"]],
            "final_model": d["final_model"], "final_misfit": d["final_misfit"], "final_rms": d["final_rms"],
            "final_params": d["final_params"], "final_fit": d["final_fit"], "units": d["units"],
            "out": str(args.out), "files": files, "seconds": d["seconds"]}
