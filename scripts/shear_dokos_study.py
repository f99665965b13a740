#!/usr/bin/env python
"""Fits of the packaged Dokos et al. (2002) shear data (thesis Paper I, Tables 2.2-2.4).

Stages (each checkpointed in OUT/checkpoints, so an interrupted study resumes where it stopped):

* ``sets``          misfit of the named parameter sets (Table 2.4) with the homogeneous and FE models;
* ``continuation``  homogeneous fit from ho2009, then FE N = 1, 2, 4 (..., --max-n) each warm-started from
                    the previous optimum (Table 2.2);
* ``direct``        FE fits straight from ho2009 at the --direct levels (no continuation), for comparison;
* ``multistart``    K random starts without prior knowledge (P_max = 40, upper bound 60) on the homogeneous
                    model and on FE N = --ms-n, compared with the continuation optimum at that N (Table 2.3).

Writes OUT/study.json (every number), OUT/continuation.csv, OUT/fit_<level>.png (Fig. 2.3 style),
OUT/multistart_<model>.png and OUT/correlation_<level>.png.

    python scripts/shear_dokos_study.py --out /tmp/shear_study --max-n 4 --starts 30 --ms-n 1
"""
from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path

from cardiac_nlp.experiments.parameter_sets import PARAMETER_SETS, get_parameter_set
from cardiac_nlp.experiments.shear import figures
from cardiac_nlp.experiments.shear import fit as sf
from cardiac_nlp.experiments.shear.data import load_builtin_dokos
from cardiac_nlp.experiments.shear.identifiability import identifiability
from cardiac_nlp.experiments.shear.problem import ShearFitProblem
from cardiac_nlp.nlp.result import FitResult, jsonable
from cardiac_nlp.reports.tables import write_csv
from cardiac_nlp.runtime.checkpoint import Checkpoint, atomic_write_json
from cardiac_nlp.runtime.threads import limit_threads

log = logging.getLogger("shear_dokos_study")


def _levels(max_n: int) -> list:
    return ["homogeneous"] + [n for n in (1, 2, 4, 6, 8) if n <= max_n]


def _level_problem(base: ShearFitProblem, level) -> ShearFitProblem:
    return base.with_model("homogeneous") if level == "homogeneous" else base.with_model("fe", int(level))


def _row(name, res: FitResult, dofs=0) -> dict:
    return {"level": name, "dofs": dofs, "I_mN": sf.misfit_mN(res), "evaluations": res.evaluations,
            "gradient_evaluations": res.gradient_evaluations, "iterations": res.iterations,
            "ipopt_status": res.status, "wall_s": round(res.wall_s, 2), **res.params}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", required=True)
    ap.add_argument("--stages", default="sets,continuation,multistart",
                    help="comma list of sets, continuation, direct, multistart")
    ap.add_argument("--max-n", type=int, default=4)
    ap.add_argument("--levels", default=None,
                    help="continuation FE levels, e.g. 1,2,4,8 (default: those of 1,2,4,6,8 up to --max-n)")
    ap.add_argument("--direct", default="1", help="levels for direct fits from ho2009, e.g. 1,2")
    ap.add_argument("--gauss", type=int, default=40)
    ap.add_argument("--law", default="ho")
    ap.add_argument("--hessian", default="gauss-newton")
    ap.add_argument("--optimizer", default="ipopt")
    ap.add_argument("--starts", type=int, default=30)
    ap.add_argument("--ms-n", type=int, default=1, help="FE level of the multi-start (0: homogeneous only)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workers", type=int, default=None)
    ap.add_argument("--sets-n", type=int, default=None, help="FE level for the Table 2.4 misfits (default: max-n)")
    ap.add_argument("--force", default="reaction", choices=("reaction", "dpsi_dF"),
                    help="FE force: consistent reaction (with pressure) or eq. 2.16 without the pressure term")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s", stream=sys.stderr)
    logging.getLogger("cyipopt").setLevel(logging.WARNING)
    limit_threads(1)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    config = {"gauss": args.gauss, "law": args.law, "hessian": args.hessian, "optimizer": args.optimizer,
              "seed": args.seed, **({"force": args.force} if args.force != "reaction" else {})}
    ckpt = Checkpoint(out, config)
    study_path = out / "study.json"
    study = json.loads(study_path.read_text()) if study_path.exists() else {}
    study["settings"] = {**config, "max_n": args.max_n, "starts": args.starts, "ms_n": args.ms_n}
    data = load_builtin_dokos()
    base = ShearFitProblem(data, "homogeneous", law=args.law, gauss=args.gauss,
                              model_options={"force": args.force} if args.force != "reaction" else None)
    study["eps_rel"] = {G: data.relative_gauss_error(G) for G in (5, 9, 20, 40)}
    fit_opts = {"optimizer": args.optimizer}
    if args.optimizer == "ipopt":
        fit_opts["hessian"] = args.hessian
    stages = [s.strip() for s in args.stages.split(",") if s.strip()]
    ho = get_parameter_set("ho2009", args.law)

    def save():
        atomic_write_json(study_path, jsonable(study))

    if "continuation" in stages:
        t0 = time.time()
        rows = []

        def on_level(name, res):
            log.info("level %s: I = %.5f mN, %d ev, %d grad ev, status %s, %.0f s", name, sf.misfit_mN(res),
                     res.evaluations, res.gradient_evaluations, res.status, res.wall_s)
            rows.append(_row(name, res, res.counts.get("dofs", 0)))
            study["continuation"] = rows
            save()

        levels = (["homogeneous"] + [int(v) for v in args.levels.split(",") if v.strip()] if args.levels
                  else _levels(args.max_n))
        runs = sf.mesh_continuation(base, ho, levels, fit_options=fit_opts, checkpoint=ckpt, on_level=on_level)
        write_csv(out / "continuation.csv", rows)
        for name, res in runs:
            pb = _level_problem(base, "homogeneous" if name == "homogeneous" else int(name[1:]))
            m = pb.param_vector(res.params)
            srows = figures.stress_strain_rows(pb, m)
            write_csv(out / f"fit_{name}.csv", srows)
            figures.plot_stress_strain(srows, out / f"fit_{name}.png",
                                  title=f"Dokos data, {pb.label}: I = {sf.misfit_mN(res):.4g} mN")
            ident = identifiability(pb, m)
            figures.plot_correlation(ident, out / f"correlation_{name}.png", title=f"correlation, {pb.label}")
            study.setdefault("identifiability", {})[name] = ident
        study["continuation_wall_s"] = time.time() - t0
        save()

    if "direct" in stages:
        study.setdefault("direct", [])
        done = {r["level"] for r in study["direct"]}
        for lv in [int(v) for v in args.direct.split(",") if v.strip()]:
            uid = f"direct-N{lv}"
            if uid in ckpt:
                res = FitResult.from_dict(ckpt.load(uid))
            else:
                pb = base.with_model("fe", lv)
                res = sf.fit(pb, pb.clip(pb.param_vector(ho)), **fit_opts)
                ckpt.save(uid, res.to_dict())
            log.info("direct N%d from ho2009: I = %.5f mN, %d ev", lv, sf.misfit_mN(res), res.evaluations)
            if f"N{lv}" not in done:
                study["direct"].append(_row(f"N{lv}", res))
            save()

    if "multistart" in stages:
        study.setdefault("multistart", {})
        for kind, n in [("homogeneous", 0)] + ([("fe", args.ms_n)] if args.ms_n > 0 else []):
            label = "homogeneous" if kind == "homogeneous" else f"N{n}"
            pb = base.with_model(kind, max(n, 1))
            sub = Checkpoint(out / f"ms_{label}", {**config, "starts_seed": args.seed, "level": label})
            t0 = time.time()
            ms = sf.multistart(pb, args.starts, seed=args.seed, fit_options=fit_opts, checkpoint=sub,
                               workers=args.workers)
            summ = ms.summary()
            summ["wall_s"] = time.time() - t0
            summ["total_evaluations"] = int(sum(r["evaluations"] for r in ms.runs))
            cont = {r["level"]: r for r in study.get("continuation", [])}
            ref = cont.get(label, {}).get("I_mN")
            if ref is not None and summ["best_I_mN"] is not None:
                summ["continuation_I_mN"] = ref
                summ["relative_difference"] = (summ["best_I_mN"] - ref) / ref
            summ["runs"] = ms.runs
            study["multistart"][label] = summ
            figures.plot_multistart(ms.minima.tolist(), out / f"multistart_{label}.png", reference=ref,
                               title=f"Dokos data, {pb.label}: {args.starts} starts (seed {args.seed})")
            log.info("multistart %s: best %.5f mN (continuation %s), %d/%d converged, %.0f s", label,
                     summ["best_I_mN"], ref, summ["converged"], summ["starts"], summ["wall_s"])
            save()

    if "sets" in stages:
        n_fe = args.sets_n or args.max_n
        rows = []
        pbh = base.with_model("homogeneous")
        pbf = base.with_model("fe", n_fe)
        for name in PARAMETER_SETS:
            p = get_parameter_set(name, args.law)
            uid = f"set-{name}-N{n_fe}"
            if uid in ckpt:
                row = ckpt.load(uid)
            else:
                row = {"set": name, "I_hom_mN": pbh.misfit(p)}
                try:
                    row[f"I_fe_N{n_fe}_mN"] = pbf.misfit(p)
                except Exception as exc:  # noqa: BLE001 - report a failed forward solve
                    row[f"I_fe_N{n_fe}_mN"] = None
                    row["error"] = str(exc)
                ckpt.save(uid, row)
            rows.append(row)
            log.info("set %s: %s", name, row)
        study["parameter_sets"] = rows
        save()
    brief = {k: v for k, v in study.items() if k not in ("identifiability", "multistart")}
    brief["multistart"] = {k: {kk: vv for kk, vv in v.items() if kk not in ("runs", "minima_sorted")}
                           for k, v in study.get("multistart", {}).items()}
    print(json.dumps(jsonable(brief), indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
