"""``cardiac-nlp lv``: left-ventricle geometry, fibres, AHA segments and passive inflation.

* ``lv mesh``    -- generate a truncated prolate-ellipsoid LV (presets) or import your own tetrahedral mesh
  with endo/epi/base facet markers; compute rule-based fibres (Laplace/LDRB), AHA-17 segments and the local
  (c, r, l) directions; write VTU + XDMF with the fields for ParaView, the bare mesh as gmsh .msh, and a JSON
  summary.  Every mesh file carries the endo/epi/base facet markers, so ``--mesh lv/lv.msh`` (or .vtu, .xdmf)
  reads it back, also after editing it in gmsh or ParaView.
* ``lv inflate`` -- passive inflation with the thesis's boundary conditions (u_z = 0 on the base, basal
  springs, endocardial pressure; Paper II eq. 3.3): cavity volume (eq. 3.13) and AHA-segment strains
  (eq. 3.11) per pressure step, with the deformed mesh as VTU/XDMF and a figure.
* ``lv synthetic --case NAME`` -- synthetic measurements of a case from :data:`SYNTHETIC_CASES` (mesh with
  markers, strains CSV, pressure/volume CSV and a ``truth`` folder), e.g. ``contraction`` and
  ``dyssynchronous`` (Paper II §3.2.4, Table 3.1 noise with ``--noise``) and ``stiffness`` (Paper III
  §4.3.1, with ``--scar`` a heterogeneous case).
* ``lv fit-contraction`` -- Paper II assimilation: a, a_f from the atrial-systole volumes, then gamma per
  vertex (or one global gamma) at every later point from segment strains and cavity volumes.
* ``lv fit-stiffness`` -- Paper III (:mod:`cardiac_nlp.cli.lv_stiffness`).
"""
from __future__ import annotations

import json
import math

from cardiac_nlp.cli.context import (add_geometry_options, add_output_options, cli_mesh_error, facet_markers,
                                     positive_int)
from cardiac_nlp.errors import InputError, MeshError


def _add_mesh_options(p) -> None:
    add_geometry_options(p, mesh_help="your own tetrahedral mesh (.msh, .vtu, .xdmf) with facet markers; default: "
                                      "a generated ellipsoid")


def _markers(text: str | None) -> dict | None:
    return facet_markers(text)


def _load(args):
    """The LV geometry of the mesh options: mesh aligned with the base at z = 0, fibres, segments, directions."""
    from cardiac_nlp.experiments.lv.model import load_geometry

    try:
        return load_geometry(args.mesh, markers=_markers(args.markers), geometry=args.geometry, size=args.size,
                             alpha_endo=args.alpha_endo, alpha_epi=args.alpha_epi,
                             fix_orientation=args.fix_orientation)
    except MeshError as exc:
        raise cli_mesh_error(exc) from None


def mesh_handler(args, ctx) -> dict:
    import numpy as np

    from cardiac_nlp.mechanics.observations import CavityVolume
    from cardiac_nlp.mesh.io import write_fields, write_mesh
    from cardiac_nlp.runtime.checkpoint import atomic_write_json

    g = _load(args)
    mesh, fib, seg, crl, info = g.mesh, g.fibres, g.segments, g.directions, dict(g.info)
    vol = CavityVolume(mesh, "endo", base_point=(0, 0, 0))
    info["cavity_volume_mL"] = vol.value_ml(np.zeros(vol.space.n_dofs))
    info["facet_markers"] = dict(sorted(mesh.facet_names.items()))
    with ctx.output_dir(args.out, overwrite=args.overwrite) as out:
        fields = {"fibre": fib[:, 0], "sheet": fib[:, 1], "sheet_normal": fib[:, 2], "aha_segment": seg,
                  "circumferential": crl[:, 0], "radial": crl[:, 1], "longitudinal": crl[:, 2]}
        write_fields(out / "lv.vtu", mesh, fields)
        write_fields(out / "lv.xdmf", mesh, fields)
        write_mesh(out / "lv.msh", mesh)
        atomic_write_json(out / "summary.json", info)
    info["out"] = str(args.out)
    return info


def inflate_handler(args, ctx) -> dict:
    import numpy as np

    from cardiac_nlp.experiments.lv.model import cavity_volume, lv_mechanics, segment_strains
    from cardiac_nlp.experiments.parameter_sets import get_parameter_set
    from cardiac_nlp.materials.laws import get_law
    from cardiac_nlp.mechanics.newton import ContinuationSolver
    from cardiac_nlp.mesh.io import write_fields
    from cardiac_nlp.reports.mesh_figures import plot_deformed_mesh
    from cardiac_nlp.runtime.checkpoint import atomic_write_json

    law = get_law(args.law)
    if args.params.strip().startswith("{"):
        try:
            params = json.loads(args.params)
        except json.JSONDecodeError as exc:
            raise InputError(f"--params is not valid JSON ({exc.msg})", field="params") from None
    else:
        params = get_parameter_set(args.params, law.name)
    law.check_parameters(params, source="--params")
    if not (args.pressure > 0) or not np.isfinite(args.pressure):
        raise InputError(f"--pressure must be a positive number of kPa, got {args.pressure}", field="pressure")
    if args.spring < 0:
        raise InputError("--spring must be >= 0 kPa/mm", field="spring")
    g = _load(args)
    mesh, fib, seg, info = g.mesh, g.fibres, g.segments, dict(g.info)
    pb = lv_mechanics(g, params, law=law.name, spring=args.spring, quadrature_degree=4)
    vol = cavity_volume(pb)
    strain = segment_strains(pb, g)
    solver = ContinuationSolver(pb, max_increment={"pressure:endo": args.pressure / args.steps})
    rows = [{"pressure_kPa": 0.0, "volume_mL": vol.value_ml(pb.zero_state())}]
    w = None
    bar = ctx.progress(total=args.steps, desc="pressure steps")
    for k in range(1, args.steps + 1):
        p = args.pressure * k / args.steps
        res = solver.solve({"pressure:endo": [p]}, w)
        w = res.w
        rows.append({"pressure_kPa": p, "volume_mL": vol.value_ml(w), "newton_iterations": res.iterations})
        bar.update(1)
    bar.close()
    eps = strain.values(w).reshape(len(strain.segment_ids), -1)
    seg_rows = [{"segment": s, "circumferential": e[0], "radial": e[1], "longitudinal": e[2]}
                for s, e in zip(strain.segment_ids, eps)]
    result = {**info, "law": law.name, "params": params, "pressure_kPa": args.pressure, "spring_kPa_mm": args.spring,
              "dofs": pb.space.n_dofs, "pv": rows, "end_volume_mL": rows[-1]["volume_mL"],
              "segment_strains": seg_rows}
    with ctx.output_dir(args.out, overwrite=args.overwrite) as out:
        u = pb.space.vertex_displacement(w)
        fields = {"w": w, "fibre": fib[:, 0], "aha_segment": seg}
        write_fields(out / "inflated.vtu", mesh, fields)
        write_fields(out / "inflated.xdmf", mesh, fields)
        plot_deformed_mesh(mesh, u, out / "inflated.png", surfaces=("epi",),
                           title=f"passive inflation to {args.pressure:g} kPa ({law.name})")
        atomic_write_json(out / "result.json", result)
    return {k: v for k, v in result.items() if k != "segment_strains"} | {"out": str(args.out)}


# ----------------------------------------------------------------------------------------------------------
# lv synthetic
# ----------------------------------------------------------------------------------------------------------

#: ``lv synthetic --case NAME`` -> ("module:function", help).  The function is
#: ``fn(options: dict, out: pathlib.Path, progress: callable(k) | None) -> dict`` with the command's options
#: (``vars(args)``; ``None`` for what the user did not give, so the case picks its own defaults), writes the
#: case's files into ``out`` and returns the JSON result: at least ``mesh``, ``strains``, ``volumes`` (file
#: paths) and ``truth`` (a folder with the true fields).
SYNTHETIC_CASES = {
    "contraction": ("cardiac_nlp.experiments.lv.contraction_synthetic:write_contraction_case",
                    "Paper II: Gaussian gamma wave from apex to base, 8 points (3 atrial systole)"),
    "dyssynchronous": ("cardiac_nlp.experiments.lv.contraction_synthetic:write_dyssynchronous_case",
                       "Paper II: as 'contraction' but the lateral wall contracts two points late"),
    "stiffness": ("cardiac_nlp.cli.lv_stiffness:write_stiffness_synthetic",
                  "Paper III: image loaded at the first pressure, homogeneous (§4.3.1) or with --scar"),
}

#: the synthetic cases whose measurements ``lv fit-contraction --synthetic`` fits
CONTRACTION_CASES = ("contraction", "dyssynchronous")


def _synthetic_case(name: str):
    import importlib

    if name not in SYNTHETIC_CASES:
        import difflib
        close = difflib.get_close_matches(name, list(SYNTHETIC_CASES), n=1)
        raise InputError(f"unknown synthetic case '{name}'", field="case",
                         fix=f"did you mean '{close[0]}'?" if close else f"use one of {', '.join(SYNTHETIC_CASES)}")
    module, _, func = SYNTHETIC_CASES[name][0].partition(":")
    return getattr(importlib.import_module(module), func)


def _resolution(text: str | None):
    if not text:
        return None
    try:
        parts = tuple(int(v) for v in text.split(","))
    except ValueError:
        parts = ()
    if len(parts) != 3 or min(parts) < 1:
        raise InputError(f"bad resolution '{text}'", field="resolution",
                         fix="give n_long,n_circ,n_trans, e.g. 6,12,1")
    return parts


def _geometry_options(args) -> dict:
    """Keyword arguments of :func:`~cardiac_nlp.experiments.lv.model.load_geometry` from the mesh options
    (only what was given: the experiment supplies its own defaults)."""
    out = {}
    res = _resolution(args.resolution)  # checked even when --mesh makes it moot
    if args.mesh:
        out["mesh_file"] = args.mesh
        out["markers"] = _markers(args.markers)
    else:
        if res:
            out["resolution"] = res
            out["size"] = None
        elif args.size:
            out["size"] = args.size
        out["geometry"] = args.geometry or "human"
    for k in ("alpha_endo", "alpha_epi"):
        if getattr(args, k) is not None:
            out[k] = getattr(args, k)
    return out


def _add_contraction_mesh_options(p, *, size_default: str | None) -> None:
    add_geometry_options(p, mesh_help="your own tetrahedral mesh (.msh, .vtu, .xdmf) with facet markers endo, epi, "
                                      "base; default: a generated ellipsoid",
                         geometry=None, size=size_default, resolution=True, alpha_endo=None, alpha_epi=None,
                         alpha_note=("; Paper II: 40", "; Paper II: -50"))


def _write_case(ctx, name: str, options: dict, out, desc: str) -> dict:
    """Run the writer of synthetic case ``name`` into ``out``; the progress bar opens at the first state, so
    a case that refuses its options says so in one line."""
    writer = _synthetic_case(name)
    bar = None

    def progress(k):
        nonlocal bar
        if bar is None:
            bar = ctx.progress(desc=desc)
        bar.update(1)

    try:
        return writer(options, out, progress)
    finally:
        if bar is not None:
            bar.close()


def synthetic_handler(args, ctx) -> dict:
    """``lv synthetic``: the case's files in ``--out``."""
    import os

    from cardiac_nlp.nlp.result import jsonable
    from cardiac_nlp.runtime.checkpoint import atomic_write_json

    _synthetic_case(args.case)  # an unknown case is refused before the output folder exists
    if args.noise not in (None, True) and not (math.isfinite(args.noise) and args.noise >= 0):
        raise InputError(f"--noise must be a number >= 0, got {args.noise}", field="noise")
    if args.case != "stiffness":
        given = [f"--{k.replace('_', '-')}" for k in ("scar", "scar_factors", "material", "pressures")
                 if getattr(args, k) is not None]
        if given:
            raise InputError(f"{', '.join(given)} belong to the stiffness case", field="case",
                             fix="drop them or use --case stiffness")
    if args.spring is not None and not args.spring >= 0:
        raise InputError("--spring must be >= 0 kPa/mm", field="spring")
    options = {k: v for k, v in vars(args).items() if not callable(v)}
    options["resolution"] = _resolution(args.resolution)
    options["markers"] = _markers(args.markers)
    final = os.path.abspath(args.out)
    with ctx.output_dir(args.out, overwrite=args.overwrite) as out:
        ctx.logger.info("synthetic case %s (noise: %s, seed %d)", args.case, bool(args.noise), args.seed)
        made = _write_case(ctx, args.case, options, out, f"synthetic {args.case}: states")
        result = {k: (final + v[len(str(out)):] if isinstance(v, str) and v.startswith(str(out)) else v)
                  for k, v in made.items()}  # paths as they are once the folder is published
        atomic_write_json(out / "synthetic.json", jsonable(result))
    result["out"] = str(args.out)
    return result


def _register_synthetic(sub) -> None:
    cases = "; ".join(f"{k}: {v[1]}" for k, v in SYNTHETIC_CASES.items())
    p = sub.add_parser("synthetic", help="synthetic LV measurements of a case (mesh, strains, volumes, truth)",
                       description="Write synthetic LV measurements in the formats 'lv fit-*' read: the mesh with "
                                   "facet markers (mesh.vtu), segment strains (strains.csv: time,segment,"
                                   "direction,strain), pressures and volumes (volumes.csv: time,pressure_kPa,"
                                   f"volume_mL) and the true fields (truth/).  Cases: {cases}.")
    p.add_argument("--case", default="contraction", help=f"one of {', '.join(SYNTHETIC_CASES)} (default contraction)")
    p.add_argument("--noise", nargs="?", type=float, const=True, default=None, metavar="SIGMA",
                   help="add measurement noise: contraction cases the Table 3.1 model (strain random walk with "
                        "drift correction, N(0, 4.3 mL) volumes; no value); stiffness Gaussian strain noise of "
                        "standard deviation SIGMA")
    p.add_argument("--seed", type=int, default=0, help="seed of the noise (default 0)")
    p.add_argument("--spring", type=float, default=None,
                   help="basal spring stiffness (kPa/mm; default 1.0, stiffness case 0.1 as in Paper III)")
    _add_contraction_mesh_options(p, size_default=None)
    from cardiac_nlp.cli.lv_stiffness import add_synthetic_stiffness_options

    add_synthetic_stiffness_options(p)
    add_output_options(p)
    p.set_defaults(handler=synthetic_handler)


# ----------------------------------------------------------------------------------------------------------
# lv fit-contraction
# ----------------------------------------------------------------------------------------------------------

def _number_list(text: str, field: str) -> list[float]:
    try:
        out = [float(v) for v in str(text).split(",") if v.strip()]
    except ValueError:
        raise InputError(f"bad list '{text}'", field=field, fix="give numbers separated by commas") from None
    if not out:
        raise InputError("empty list", field=field, fix="give numbers separated by commas")
    return out


def _material(text: str | None) -> dict | None:
    """--material: a parameter set name or JSON with a, b, a_f, b_f (kPa, -)."""
    if not text:
        return None
    from cardiac_nlp.experiments.parameter_sets import get_parameter_set
    from cardiac_nlp.materials.laws import get_law

    law = get_law("ho-ti")
    if text.strip().startswith("{"):
        try:
            params = json.loads(text)
        except json.JSONDecodeError as exc:
            raise InputError(f"--material is not valid JSON ({exc.msg})", field="material") from None
        if not isinstance(params, dict):
            raise InputError("--material must be a JSON object", field="material", fix='e.g. {"a": 1.291, ...}')
    else:
        params = get_parameter_set(text, law.name, field="material")
    law.check_parameters(params, source="--material")
    return {k: float(v) for k, v in params.items()}


def _contraction_settings(args):
    from cardiac_nlp.experiments.lv.contraction_assimilation import AssimilationSettings

    from .cmd_shear import _ipopt_options  # the same KEY=VALUE parsing as 'shear fit'

    for name, lo, hi in (("alpha", 0.0, 1.0), ("gamma_max", 0.0, 1.0)):
        v = getattr(args, name)
        if not (lo <= v <= hi) or (name == "gamma_max" and not 0 < v < 1):
            raise InputError(f"--{name.replace('_', '-')} = {v} outside [{lo}, {hi}]", field=name.replace("_", "-"))
    if not (args.lam >= 0):
        raise InputError(f"--lam = {args.lam} must be >= 0", field="lam")
    if args.passive_alpha is not None and not 0 <= args.passive_alpha <= 1:
        raise InputError(f"--passive-alpha = {args.passive_alpha} outside [0, 1]", field="passive-alpha")
    return AssimilationSettings(alpha=args.alpha, lam=args.lam, gamma_max=args.gamma_max, hessian=args.hessian,
                                n_passive=args.passive_points, fit_material=not args.fix_material,
                                passive_alpha=args.passive_alpha,
                                material0=_material(args.material), max_gamma_increment=args.gamma_increment,
                                ipopt=_ipopt_options(args.ipopt_option), strain_covariance=args.strain_covariance,
                                strain_noise=args.strain_noise, smoothing_sweeps=args.smoothing_sweeps)


def _sweep_points(text: str, contraction_points: list[int]) -> list[int] | None:
    """0-based indices of the contraction points a sweep refits ('all', 'peak' or 1-based numbers)."""
    t = (text or "peak").strip().lower()
    if t == "all":
        return None
    if t == "peak":
        return [contraction_points[len(contraction_points) // 2]]
    try:
        ks = [int(v) - 1 for v in t.split(",")]
    except ValueError:
        raise InputError(f"bad --sweep-points '{text}'", field="sweep-points",
                         fix="give 'all', 'peak' or point numbers such as 5,6") from None
    bad = [k + 1 for k in ks if k not in contraction_points]
    if bad:
        raise InputError(f"--sweep-points {bad} are not contraction points", field="sweep-points",
                         fix=f"choose from {', '.join(str(k + 1) for k in contraction_points)}")
    return ks


def fit_contraction_handler(args, ctx) -> dict:
    """``lv fit-contraction``: see :func:`_register_fit_contraction`."""
    import time

    import numpy as np

    from cardiac_nlp.cli.context import run_settings
    from cardiac_nlp.experiments.lv import contraction_assimilation as ca
    from cardiac_nlp.experiments.lv import contraction_figures as cf
    from cardiac_nlp.experiments.lv.contraction import contraction_model
    from cardiac_nlp.experiments.lv.contraction_errors import segment_means
    from cardiac_nlp.experiments.lv.contraction_synthetic import read_truth
    from cardiac_nlp.experiments.lv.data import load_measurements
    from cardiac_nlp.mesh.io import write_time_series
    from cardiac_nlp.nlp.result import jsonable
    from cardiac_nlp.reports.tables import write_csv
    from cardiac_nlp.runtime.checkpoint import Checkpoint, atomic_write_json, atomic_write_npz

    started = time.perf_counter()
    settings = _contraction_settings(args)
    if args.gamma not in ("regional", "global", "both"):
        raise InputError(f"unknown --gamma '{args.gamma}'", field="gamma", fix="use regional, global or both")
    if args.sweep not in ("none", "lam", "alpha", "both"):
        raise InputError(f"unknown --sweep '{args.sweep}'", field="sweep", fix="use none, lam, alpha or both")
    lam_values = _number_list(args.sweep_lam, "sweep-lam")
    alpha_values = _number_list(args.sweep_alpha, "sweep-alpha")
    if any(v < 0 for v in lam_values) or any(not 0 <= v <= 1 for v in alpha_values):
        raise InputError("sweep weights out of range", field="sweep-lam/sweep-alpha",
                         fix="lambda >= 0, alpha in [0, 1]")
    synthetic = args.synthetic
    if synthetic:
        _synthetic_case(synthetic)
        if synthetic not in CONTRACTION_CASES:
            raise InputError(f"the synthetic case '{synthetic}' has no contraction to fit", field="synthetic",
                             fix=f"use {' or '.join(CONTRACTION_CASES)} (the stiffness case: 'lv fit-stiffness')")
    elif not (args.strains and args.volumes):
        raise InputError("no measurements given", field="strains/volumes",
                         fix="pass --strains CSV and --volumes CSV (or --synthetic contraction)")
    geometry = _geometry_options(args)
    truth_dir = args.truth
    meas = None
    if not synthetic:
        meas = load_measurements(args.strains, args.volumes)
        if truth_dir:
            read_truth(truth_dir)
    config = run_settings(args)
    log = ctx.logger
    with ctx.output_dir(args.out, overwrite=args.overwrite, resume=args.resume) as out:
        ckpt = Checkpoint(out, config)
        files: dict = {}
        if synthetic:
            data_dir = out / "data"
            if not (data_dir / "synthetic.json").is_file():
                log.info("generating the synthetic case %s into %s", synthetic, data_dir)
                options = {"noise": args.noise, "seed": args.seed, "spring": args.spring,
                           **{k: v for k, v in vars(args).items() if k in ("size", "geometry", "alpha_endo",
                                                                           "alpha_epi", "mesh", "markers")}}
                options["resolution"] = _resolution(args.resolution)
                options["markers"] = _markers(args.markers)
                made = _write_case(ctx, synthetic, options, data_dir, "synthetic states")
                atomic_write_json(data_dir / "synthetic.json", jsonable(made))
            meas = load_measurements(data_dir / "strains.csv", data_dir / "volumes.csv")
            geometry = {"mesh_file": str(data_dir / "mesh.vtu"),
                        **{k: v for k, v in geometry.items() if k in ("alpha_endo", "alpha_epi")}}
            truth_dir = data_dir / "truth"
        model = contraction_model(material=settings.material0, spring=args.spring, **geometry)
        truth = read_truth(truth_dir) if truth_dir else None
        if truth is not None:
            ca.check_truth(model, truth, meas.n_times)
        n_c = (meas.n_times - settings.n_passive) * (1 + settings.sweeps)  # point fits, smoothing sweeps included
        bar = ctx.progress(total=n_c + 1, desc="points")

        def on_point(pf):
            bar.update(1)
            log.info("point %d%s (p = %.3g kPa): I_vol %.3e, I_strain %.3e, |grad gamma|^2 %.3e, %d IPOPT iterations, "
                     "%.1f s", pf.index + 1, f", sweep {pf.fit['sweep']}" if pf.fit.get("sweep") else "",
                     pf.pressure, pf.parts["volume"], pf.parts["strain"],
                     pf.parts["regularisation"], pf.iterations, pf.fit.get("wall_s", 0.0))
            if pf.fit.get("success") is False:
                log.warning("point %d: IPOPT stopped without convergence (%s); its gamma is the last iterate",
                            pf.index + 1, pf.fit.get("message", "?"))

        reps = ["regional", "global"] if args.gamma == "both" else [args.gamma]
        results = {}
        for rep in reps:
            s = ca.AssimilationSettings(**{**ca.settings_dict(settings), "representation": rep})
            sub = Checkpoint(out / f"checkpoints-{rep}", config) if len(reps) > 1 and rep != "regional" else ckpt
            log.info("%s gamma (%s controls per point), alpha = %g, lambda = %g", rep,
                     model.n_vertices if rep == "regional" else 1, s.alpha, s.lam)
            bar.reset(total=n_c + 1)
            results[rep] = ca.assimilate(model, meas, s, checkpoint=sub, on_point=on_point)
            bar.update(1)
        bar.close()
        main_rep = reps[0]
        res = results[main_rep]
        n_strains = len(model.segment_ids) * 3
        contraction_points = [p.index for p in res.points]
        # ---- alpha / lambda trade-off sweeps
        sweeps = {}
        if args.sweep != "none" or args.select:
            from cardiac_nlp.experiments.lv.contraction_selection import sweep

            pts = _sweep_points(args.sweep_points, contraction_points)
            kinds = ["alpha", "lam"] if args.select or args.sweep == "both" else [args.sweep]
            for kind in kinds:
                values = alpha_values if kind == "alpha" else lam_values
                base = settings if kind == "lam" else ca.AssimilationSettings(
                    **{**ca.settings_dict(settings), "lam": args.sweep_alpha_lam})
                if kind == "lam" and args.select and "alpha" in sweeps and sweeps["alpha"]["corner_value"] is not None:
                    base = ca.AssimilationSettings(**{**ca.settings_dict(settings),
                                                      "alpha": sweeps["alpha"]["corner_value"]})
                log.info("%s sweep over %s at points %s", kind, values, "all" if pts is None else [k + 1 for k in pts])
                sbar = ctx.progress(total=len(values), desc=f"{kind} sweep")
                sweeps[kind] = sweep(model, meas, res, kind, values, settings=base, points=pts, checkpoint=ckpt,
                                     on_value=lambda row: sbar.update(1))
                sbar.close()
                sweeps[kind]["selected"] = base.alpha if kind == "alpha" and not args.select else \
                    (base.lam if kind == "lam" and not args.select else sweeps[kind]["corner_value"])
            if args.select:
                a_sel = sweeps["alpha"]["corner_value"] if sweeps["alpha"]["corner_value"] is not None else settings.alpha
                l_sel = sweeps["lam"]["corner_value"] if sweeps["lam"]["corner_value"] is not None else settings.lam
                log.info("L-corners: alpha = %g, lambda = %g; refitting", a_sel, l_sel)
                settings = ca.AssimilationSettings(**{**ca.settings_dict(settings), "alpha": a_sel, "lam": l_sel,
                                                      "representation": main_rep})
                res = ca.assimilate(model, meas, settings, checkpoint=Checkpoint(out / "checkpoints-selected", config),
                                    on_point=on_point)
                results[main_rep] = res
        # ---- outputs
        obs = ca.model_observations(model, res)
        gamma = res.gamma(model.n_vertices)
        states = res.states()
        space = model.mechanics.space
        atomic_write_npz(out / "fields.npz", {"gamma": gamma, "states": states, "times": meas.times})
        write_time_series(out / "fields.xdmf", model.geometry.mesh,
                          [(t, {"gamma": g, "displacement": space.vertex_displacement(w)})
                           for t, g, w in zip(meas.times, gamma, states)])
        files["fields"] = "fields.xdmf"
        summary = res.summary()
        rows = summary["points"]
        write_csv(out / "points.csv", rows)
        strain_rows = [{"time": float(t), "segment": s + 1, "direction": d, "measured": float(meas.strains[i, s, j]),
                        "model": float(obs["strains"][i, s, j])}
                       for i, t in enumerate(meas.times) for s in range(17) for j, d in enumerate("crl")
                       if np.isfinite(obs["strains"][i, s, j])]
        write_csv(out / "strain_curves.csv", strain_rows)
        cf.plot_strain_curves(out / "strain_curves.png", meas.times, meas.strains, obs["strains"],
                              n_passive=settings.n_passive)
        pv_rows = [{"time": float(t), "pressure_kPa": float(p), "measured_mL": float(v), "model_mL": float(m)}
                   for t, p, v, m in zip(meas.times, meas.pressure_kPa, meas.volume_mL, obs["volume_mL"])]
        write_csv(out / "pv_loop.csv", pv_rows)
        cf.plot_pv_loop(out / "pv_loop.png", meas.pressure_kPa, meas.volume_mL, obs["volume_mL"],
                        n_passive=settings.n_passive, times=meas.times)
        cf.plot_misfits(out / "misfits.png", rows)
        seg = np.full((len(res.points), 17), np.nan)
        seg[:, np.asarray(model.segment_ids) - 1] = segment_means(np.array([p.gamma for p in res.points]),
                                                                  model.segment_average)
        tseg = None
        if truth is not None:
            tseg = np.full_like(seg, np.nan)
            tseg[:, np.asarray(model.segment_ids) - 1] = segment_means(truth.gamma[contraction_points],
                                                                       model.segment_average)
        cf.plot_gamma_bullseyes(out / "gamma_bullseye.png", [k + 1 for k in contraction_points], seg, tseg)
        figures = ["strain_curves.png", "pv_loop.png", "misfits.png", "gamma_bullseye.png"]
        if sweeps:
            cf.plot_tradeoff(out / "tradeoff.png", sweeps)
            figures.append("tradeoff.png")
        result = {"n_vertices": model.n_vertices, "n_cells": model.geometry.mesh.n_cells,
                  "n_controls": model.n_vertices if main_rep == "regional" else 1, "gamma": main_rep,
                  "alpha": settings.alpha, "lam": settings.lam, "hessian": settings.hessian,
                  "material": res.material, "passive": summary["passive"], "points": rows,
                  **ca.misfit_means(res, n_strains)}
        if truth is not None:
            errs = ca.assimilation_errors(model, res, truth)
            result.update(errs)
        if "global" in results and main_rep == "regional":
            g = results["global"]
            grow = g.summary()["points"]
            cf.plot_regional_vs_global(out / "regional_vs_global.png", rows, grow)
            figures.append("regional_vs_global.png")
            gm = ca.misfit_means(g, n_strains)
            result["global"] = {"points": grow, **gm}
            rm = result["I_strain_mean"]
            result["strain_misfit_ratio_global_over_regional"] = gm["I_strain_mean"] / rm if rm > 0 else None
            result["strain_misfit_ratio_per_point"] = [b["I_strain"] / a["I_strain"] if a["I_strain"] > 0 else None
                                                       for a, b in zip(rows, grow)]
        if sweeps:
            result["sweeps"] = sweeps
        result["files"] = {"fields": "fields.xdmf", "arrays": "fields.npz", "points": "points.csv",
                           "strain_curves": "strain_curves.csv", "pv_loop": "pv_loop.csv", "figures": figures}
        result["wall_s"] = time.perf_counter() - started
        result["fit_wall_s"] = sum(r.wall_s for r in results.values())
        atomic_write_json(out / "result.json", jsonable(result))
    result["out"] = str(args.out)
    return result


def _register_fit_contraction(sub) -> None:
    p = sub.add_parser(
        "fit-contraction", help="Paper II: contraction gamma per vertex (or global) from segment strains and volumes",
        description="Assimilate a contraction sequence (thesis Paper II): the elastic parameters a, a_f from the "
                    "volumes of the first --passive-points points (atrial systole, gamma = 0), then at every later "
                    "point the active-strain field gamma in [0, --gamma-max] (one value per vertex, or one global "
                    "value) minimising alpha I_vol + (1 - alpha) I_strain + lam ||grad gamma||^2, warm-started from "
                    "the previous point; IPOPT with the Gauss-Newton matrix of the 52 observations.  Writes gamma "
                    "and displacement per point (fields.xdmf for ParaView), strain curves per segment, the PV loop, "
                    "misfits per point, AHA bull's-eyes of gamma, trade-off curves (--sweep) and result.json; "
                    "with --truth the errors gamma_err (eq. 3.17) and u_err_mm (eq. 3.18).  Resumable (--resume) "
                    "at the first unfinished point.")
    d = p.add_argument_group("measurements")
    d.add_argument("--strains", metavar="CSV", help="segment strains: time,segment,direction,strain")
    d.add_argument("--volumes", metavar="CSV", help="pressures and volumes: time,pressure_kPa,volume_mL")
    d.add_argument("--truth", metavar="DIR", help="true fields of synthetic data (the 'truth' folder of "
                                                  "'lv synthetic'): report gamma_err and u_err_mm")
    d.add_argument("--synthetic", metavar="CASE", default=None,
                   help="instead of files: generate the synthetic case (see 'lv synthetic') into OUT/data and fit it")
    d.add_argument("--noise", action="store_true", help="with --synthetic: add the case's measurement noise")
    d.add_argument("--seed", type=int, default=0, help="with --synthetic: seed of the noise (default 0)")
    _add_contraction_mesh_options(p, size_default="medium")
    m = p.add_argument_group("model and estimation")
    m.add_argument("--alpha", type=float, default=0.8, help="strain-volume weight alpha (eq. 3.14; default 0.8)")
    m.add_argument("--lam", type=float, default=0.01, help="gradient regularisation lambda (eq. 3.16; ||Grad gamma||^2 with lengths in mm; "
                                                     "default 0.01; see --sweep lam for the L-corner)")
    m.add_argument("--gamma", default="regional",
                   help="regional (one gamma per vertex, default), global (one per point) or both (and compare)")
    m.add_argument("--gamma-max", type=float, default=0.9, help="upper bound of gamma (default 0.9)")
    m.add_argument("--gamma-increment", type=float, default=0.02,
                   help="largest gamma change per homotopy step (Algorithm 1; default 0.02)")
    m.add_argument("--passive-points", type=int, default=3,
                   help="leading points in atrial systole (gamma = 0) used for a, a_f (default 3)")
    m.add_argument("--material", default=None,
                   help="start (and b, b_f) of the elastic parameters: a parameter-set name or JSON "
                        "(default: Paper II a=1.291, b=5, a_f=2.582, b_f=5)")
    m.add_argument("--fix-material", action="store_true", help="keep --material instead of fitting a, a_f")
    m.add_argument("--passive-alpha", type=float, default=None,
                   help="weight of the volumes in the a, a_f fit (default: --alpha, i.e. volumes and strains); "
                        "1 = volumes only (eq. 3.15; ill-conditioned with noisy volumes)")
    m.add_argument("--spring", type=float, default=1.0, help="basal spring stiffness (kPa/mm, default 1.0)")
    m.add_argument("--strain-covariance", default="identity",
                   help="weighting of the strain misfit by the (c, r, l) noise covariance: identity (eq. 3.14, "
                        "default), table-3.1 (speckle-tracking drift, thesis Table 3.1) or CC,CR,CL,RR,RL,LL")
    m.add_argument("--strain-noise", default="independent",
                   help="strain noise over the points: independent (default: each point weighed alike), bridge "
                        "(drift-corrected random walk: a point's strains weighed by 1 / its noise variance "
                        "factor, largest mid-cycle; times counted from the reference frame), bridge-sequential "
                        "(the same, with the noise predicted from the previous point's residual subtracted) or "
                        "bridge-smoothed (bridge-sequential, then sweeps refitting each point with the noise "
                        "predicted from the points on both sides)")
    m.add_argument("--smoothing-sweeps", type=int, default=1,
                   help="sweeps over the contraction points after the sequential fit, with --strain-noise "
                        "bridge-smoothed (default 1)")
    m.add_argument("--hessian", default="gauss-newton", help="gauss-newton (default) or limited-memory (L-BFGS)")
    m.add_argument("--ipopt-option", action="append", metavar="KEY=VALUE", help="extra IPOPT option (repeatable)")
    s = p.add_argument_group("alpha / lambda selection (L-criterion)")
    s.add_argument("--sweep", default="none", help="trade-off sweep: none (default), lam, alpha or both")
    s.add_argument("--select", action="store_true",
                   help="sweep alpha (at --sweep-alpha-lam) then lambda, take the L-corners and refit")
    s.add_argument("--sweep-alpha", default="0,0.1,0.2,0.3,0.4,0.5,0.6,0.7,0.8,0.9,1.0",
                   help="alpha values of the sweep (default 0 to 1 by 0.1)")
    s.add_argument("--sweep-alpha-lam", type=float, default=0.0, help="lambda during the alpha sweep (default 0)")
    s.add_argument("--sweep-lam", default="1e-4,1e-3,1e-2,1e-1,1,10", help="lambda values of the sweep")
    s.add_argument("--sweep-points", default="peak",
                   help="contraction points refitted by a sweep: peak (the middle one, default), all, or numbers")
    add_output_options(p)
    p.set_defaults(handler=fit_contraction_handler)


def register(subparsers) -> None:
    p = subparsers.add_parser("lv", help="left-ventricle meshes, fibres, AHA segments and passive inflation",
                              description=__doc__)
    sub = p.add_subparsers(title="subcommands", metavar="SUBCOMMAND")
    m = sub.add_parser("mesh", help="generate or import an LV mesh with fibres and AHA segments",
                       description="Generate (or import) an LV mesh; write fibres, AHA-17 segments and (c, r, l) "
                                   "directions to VTU/XDMF for ParaView, the mesh to gmsh .msh (all with the facet "
                                   "markers, readable with --mesh), and a JSON summary.")
    _add_mesh_options(m)
    add_output_options(m)
    m.set_defaults(handler=mesh_handler)
    f = sub.add_parser("inflate", help="passive inflation: pressure-volume curve and AHA segment strains",
                       description="Passive inflation with base u_z = 0, basal springs and endocardial pressure "
                                   "(thesis eq. 3.3).")
    _add_mesh_options(f)
    f.add_argument("--law", default="ho-ti", help="material law: ho-ti (default), ho, guccione")
    f.add_argument("--params", default="ho2009", help="parameter set name or JSON (kPa)")
    f.add_argument("--pressure", type=float, default=1.0, help="end-diastolic pressure (kPa, default 1.0)")
    f.add_argument("--steps", type=positive_int, default=5, help="pressure steps (default 5)")
    f.add_argument("--spring", type=float, default=1.0, help="basal spring stiffness (kPa/mm, default 1.0)")
    add_output_options(f)
    f.set_defaults(handler=inflate_handler)
    _register_synthetic(sub)
    _register_fit_contraction(sub)

    # ---- Paper III: heterogeneous stiffness and the unloaded geometry (cardiac_nlp.cli.lv_stiffness)
    from cardiac_nlp.cli.lv_stiffness import register_fit_stiffness

    register_fit_stiffness(sub)
