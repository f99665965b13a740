"""Paper III in ``cardiac-nlp lv``: the ``stiffness`` case of ``lv synthetic`` and ``lv fit-stiffness``.

* ``lv synthetic --case stiffness [--scar SEGMENTS]`` -- the synthetic data of thesis §4.3.1 (a known
  zero-pressure LV with a = a_f = 1.5 kPa, b = b_f = 5, its image at 0.1 kPa and the regional strains to
  0.2 kPa) or, with ``--scar``, a heterogeneous case (a, a_f x3 and b, b_f x2 on the scar segments, six
  pressures 0-2 kPa, image at zero pressure).  Writes ``mesh.vtu`` (the image mesh with its fibres),
  ``strains.csv``, ``volumes.csv``, ``scar.csv`` and ``truth/``; ``--json`` prints the keys ``mesh``,
  ``strains``, ``volumes``, ``truth``.
* ``lv fit-stiffness --mesh MESH --strains CSV --volumes CSV`` -- the four P1 fields a, b, a_f, b_f (or
  ``--fit``/``--homogeneous`` subsets) fitted to the segment strains (eq. 4.5) with the smoothing of eq. 4.6,
  lam from ``--lam`` or the L-corner; ``--unload`` runs Algorithm 2 (unloaded reference with the parameters);
  ``--init-grid`` gives several starts (run in parallel with ``--workers``); ``--truth DIR`` compares with a
  synthetic truth (D_max_mm, eps_a, eps_af, segmental errors).

The ``stiffness`` case is :func:`write_stiffness_synthetic`, registered in the case table of
:mod:`cardiac_nlp.cli.cmd_lv`; ``--noise SIGMA`` is the standard deviation of Gaussian strain noise.
"""
from __future__ import annotations

import argparse
import hashlib
from pathlib import Path

import numpy as np

from cardiac_nlp.cli.context import (add_geometry_options, add_output_options, add_parallel_options, cli_mesh_error,
                                     facet_markers, positive_int, run_settings)
from cardiac_nlp.errors import InputError, MeshError
from cardiac_nlp.experiments.lv.stiffness import DEFAULT_SPRING


# ------------------------------------------------------------------------------------------------ parsing
def _float_list(text: str, field: str) -> list[float]:
    try:
        vals = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise InputError(f"'{text}' is not a comma-separated list of numbers", field=field,
                         fix="write e.g. 0.1,0.2") from None
    if not vals:
        raise InputError("empty list", field=field, fix="write e.g. 0.1,0.2")
    return vals


def _segments(text: str | None) -> list[int]:
    if not text:
        return []
    out = []
    for item in text.split(","):
        item = item.strip()
        try:
            out.append(int(item))
        except ValueError:
            raise InputError(f"'{item}' is not an AHA segment number", field="scar",
                             fix="write e.g. --scar 4,5,10,11") from None
    return out


def _names(text: str, field: str) -> list[str]:
    from cardiac_nlp.experiments.lv.stiffness import parameter_name

    names = []
    for item in text.split(","):
        item = item.strip()
        if not item:
            continue
        try:
            names.append(parameter_name(item))
        except InputError:
            raise InputError(f"unknown parameter '{item}'", field=field, fix="use a, b, af, bf") from None
    if not names:
        raise InputError("no parameter named", field=field, fix="e.g. --fit a,af")
    return names


def _markers(text):
    return facet_markers(text)


# ------------------------------------------------------------------------------------------------ synthetic
def add_synthetic_stiffness_options(p) -> None:
    """The options only the stiffness case of ``lv synthetic`` reads (noise, seed, spring and the mesh
    options are the command's)."""
    g = p.add_argument_group("stiffness case (Paper III)")
    g.add_argument("--scar", metavar="SEGMENTS", default=None,
                   help="AHA segments (1-16) of a scar, e.g. 4,5,10,11: a, a_f x3 and b, b_f x2 there "
                        "(--scar-factors); default: the homogeneous case of thesis §4.3.1")
    g.add_argument("--scar-factors", metavar="a=3,af=3,b=2,bf=2", default=None,
                   help="scar multipliers of the healthy parameters")
    g.add_argument("--material", metavar="a=1.5,b=5,af=1.5,bf=5", default=None,
                   help="healthy (or homogeneous) parameters of the truth (default thesis §4.3.1)")
    g.add_argument("--pressures", metavar="P0,P1,...", default=None,
                   help="cavity pressures (kPa, increasing; the first is the image's): default 0.1,0.2 "
                        "(homogeneous), 0,0.4,...,2.0 (scar)")


def write_stiffness_synthetic(options: dict, out: Path, progress=None) -> dict:
    """The ``stiffness`` case of ``lv synthetic``: the options of the command (``vars(args)``), the files
    written into ``out`` (mesh, strains, volumes, truth, scar; ``summary.json``) and the JSON result."""
    from cardiac_nlp.experiments.lv.stiffness_fit import parse_assignments
    from cardiac_nlp.experiments.lv.stiffness_synthetic import make_stiffness_case, write_stiffness_case
    from cardiac_nlp.runtime.checkpoint import atomic_write_json

    get = options.get
    if get("noise") is True:
        raise InputError("the stiffness case needs the noise level", field="noise",
                         fix="give the standard deviation of the strain noise, e.g. --noise 0.01")
    noise = 0.0 if get("noise") is None else float(get("noise"))
    material = parse_assignments(get("material"), field_name="material") if get("material") else None
    factors = parse_assignments(get("scar_factors"), field_name="scar-factors") if get("scar_factors") else None
    pressures = _float_list(get("pressures"), "pressures") if get("pressures") else None
    spring = DEFAULT_SPRING if get("spring") is None else float(get("spring"))
    if not (spring >= 0):
        raise InputError(f"--spring must be >= 0 kPa/mm, got {spring}", field="spring")
    angles = {k: float(get(k)) for k in ("alpha_endo", "alpha_epi") if get(k) is not None}
    try:
        case = make_stiffness_case(mesh_file=get("mesh"), markers=get("markers"),
                                   geometry=get("geometry") or "human", size=get("size") or "small",
                                   resolution=get("resolution"), material=material, pressures=pressures,
                                   spring=spring, scar=_segments(get("scar")), scar_factors=factors, noise=noise,
                                   seed=int(get("seed") or 0), fix_orientation=bool(get("fix_orientation")),
                                   **angles)
    except MeshError as exc:
        raise cli_mesh_error(exc) from None
    paths = write_stiffness_case(case, out)
    atomic_write_json(Path(out) / "summary.json", case.info)
    return {**{k: str(v) for k, v in paths.items()}, "case": "stiffness", "n_vertices": case.info["n_vertices"],
            "pressures_kPa": case.info["pressures_kPa"], "scar_segments": case.info["scar_segments"],
            "image_to_truth_distance_mm": case.info["image_to_truth_distance_mm"],
            "true_volume_mL": case.info["true_volume_mL"]}


# ------------------------------------------------------------------------------------------------ fit
def _file_sha(*paths) -> str:
    h = hashlib.sha256()
    for p in paths:
        if p:
            h.update(Path(p).read_bytes())
    return h.hexdigest()


def fit_stiffness_handler(args, ctx) -> dict:

    from cardiac_nlp.experiments.lv import stiffness_figures as figs
    from cardiac_nlp.experiments.lv.data import load_measurements, read_scar_fractions
    from cardiac_nlp.experiments.lv.klotz import klotz_curve
    from cardiac_nlp.experiments.lv.model import load_geometry
    from cardiac_nlp.experiments.lv.model import PAPER2_MATERIAL
    from cardiac_nlp.experiments.lv.stiffness import StiffnessSettings, StrainSeries, resolve_hessian
    from cardiac_nlp.experiments.lv.stiffness_fit import parse_assignments, run_stiffness_fit, start_grid
    from cardiac_nlp.experiments.lv.stiffness_synthetic import load_truth
    from cardiac_nlp.experiments.lv.unloading import UnloadingOptions
    from cardiac_nlp.mesh.io import write_fields, write_mesh
    from cardiac_nlp.nlp.result import jsonable
    from cardiac_nlp.reports.tables import write_csv
    from cardiac_nlp.runtime.checkpoint import Checkpoint, atomic_write_json

    # ---- everything is validated before an output folder exists
    meas = load_measurements(args.strains, args.volumes)
    series = StrainSeries.from_measurements(meas)
    scar = read_scar_fractions(args.scar_fractions) if args.scar_fractions else None
    try:
        image = load_geometry(args.mesh, markers=_markers(args.markers), alpha_endo=args.alpha_endo,
                              alpha_epi=args.alpha_epi, fibres=args.fibres, fix_orientation=args.fix_orientation)
    except MeshError as exc:
        raise cli_mesh_error(exc) from None
    fit = _names(args.fit, "fit")
    values = dict(PAPER2_MATERIAL)
    if args.init:
        values.update(parse_assignments(args.init, field_name="init"))
    if args.init_grid:
        grid = parse_assignments(args.init_grid, field_name="init-grid", allow_lists=True)
        extra = [k for k in grid if k not in fit]
        if extra:
            raise InputError(f"--init-grid varies {extra}, which are not fitted", field="init-grid",
                             fix="vary only parameters named in --fit")
        starts = start_grid(grid)
    else:
        starts = [{n: values[n] for n in fit}]
    if args.lam is not None and not (np.isfinite(args.lam) and args.lam >= 0):
        raise InputError(f"--lam must be >= 0, got {args.lam}", field="lam")
    lam_grid = _float_list(args.lam_grid, "lam-grid") if args.lam_grid else None
    if lam_grid and any(not (v > 0) for v in lam_grid):
        raise InputError("--lam-grid values must be > 0", field="lam-grid")
    if not (args.spring >= 0):
        raise InputError(f"--spring must be >= 0 kPa/mm, got {args.spring}", field="spring")
    unloading = None
    if args.unload:
        vol_tol = args.unload_volume_tol
        if vol_tol is None and args.unload_distance_tol is None:
            vol_tol = 1.0
        unloading = UnloadingOptions(volume_tol_mL=vol_tol, distance_tol_mm=args.unload_distance_tol,
                                     max_iterations=args.max_unload)
    truth = truth_info = None
    if args.truth:
        truth, truth_info = load_truth(args.truth)
        if truth.points.shape != image.mesh.points.shape:
            raise InputError(f"the truth has {truth.points.shape[0]} vertices, the mesh {image.n_vertices}",
                             source=str(args.truth), field="truth", fix="pass the truth of this synthetic case")
    resolve_hessian(args.hessian, len(fit) * (1 if args.homogeneous else image.n_vertices))
    options = {"max_iter": args.max_iter}
    settings = StiffnessSettings(values=values, fit=tuple(fit), homogeneous=args.homogeneous, spring=args.spring,
                                 method=args.optimizer, hessian=args.hessian, scaling=args.scaling,
                                 options=options)
    config = run_settings(args)
    config["data_sha"] = _file_sha(args.mesh, args.strains, args.volumes, args.scar_fractions)
    log = ctx.logger
    log.info("fit-stiffness: %d controls (%s, %s), %d time points, %d start(s)%s",
             len(fit) * (1 if args.homogeneous else image.n_vertices), ",".join(fit),
             "constants" if args.homogeneous else "P1 fields", series.n_times, len(starts),
             ", Algorithm 2" if unloading else "")

    with ctx.output_dir(args.out, overwrite=args.overwrite, resume=args.resume) as out:
        ckpt = Checkpoint(out, config)
        run = run_stiffness_fit(image, series, settings, starts, unloading=unloading, lam=args.lam,
                                **({"lam_grid": lam_grid} if lam_grid else {}), truth=truth, scar=scar,
                                checkpoint=ckpt, workers=args.workers, scheduler=args.scheduler,
                                progress=ctx.progress)
        s = run.summary
        geom, mat = run.geometry, run.material
        nv = geom.n_vertices
        fields = {n: np.broadcast_to(np.atleast_1d(mat[n]), (nv,)).copy() for n in mat}
        fib_cells = geom.fibres.mean(axis=1) if np.asarray(geom.fibres).ndim == 4 else geom.fibres
        cell_fields = {"fibres": fib_cells, "aha_segment": geom.segments}
        for ext in ("vtu", "xdmf"):
            write_fields(out / f"stiffness.{ext}", geom.mesh, {**fields, **cell_fields})
        write_mesh(out / "reference_mesh.vtu", geom.mesh, cell_data={"fibre": fib_cells[:, 0],
                                                                      "sheet": fib_cells[:, 1]})
        write_mesh(out / "reference_mesh.xdmf", geom.mesh)
        # the reference inflated to the image pressure, with its distance to the image mesh (Fig. 4.8)
        u0 = run.curves["u_image"]
        gap = np.linalg.norm(geom.mesh.points + u0 - image.mesh.points, axis=1)
        write_fields(out / "reinflated.vtu", geom.mesh.moved(u0), {"distance_to_image_mm": gap, **fields})
        write_csv(out / "iterations.csv", s["iterations"])
        write_csv(out / "regions.csv", run.regions)
        keys = sorted({k for r in run.starts for k in r if k != "start"})
        write_csv(out / "starts.csv", [{**{f"start_{k}": v for k, v in r["start"].items()},
                                        **{k: r.get(k) for k in keys}} for r in run.starts])
        klotz = klotz_curve(s["klotz"]["edv_mL"], s["klotz"]["edp_kPa"]) if "klotz" in s else None
        figs.plot_strain_pressure(series, run.curves, scar, out / "strain_pressure.png")
        figs.plot_equibiaxial(run.equibiaxial, scar, out / "equibiaxial.png", out / "equibiaxial_groups.png")
        figs.plot_pv_klotz(run.curves, series, klotz, out / "pv_klotz.png")
        figs.plot_unloading(s["iterations"], out / "unloading.png")
        figs.write_bullseyes(run.regions, out, scar)
        if run.lcurve is not None:
            figs.plot_l_curve(run.lcurve, out / "l_curve.png")
            write_csv(out / "l_curve.csv", s["l_curve"]["points"])
        curve_rows = [{"pressure_kPa": float(p), "volume_mL": float(v)}
                      for p, v in zip(run.curves["path_kPa"], run.curves["path_volume_mL"])]
        write_csv(out / "pv_curve.csv", curve_rows)
        if truth_info is not None:
            s["truth_source"] = str(args.truth)
        atomic_write_json(out / "result.json", jsonable(s))
    keep = ("n_controls", "fitted", "homogeneous", "lam", "unload", "n_starts", "converged_starts", "I_star",
            "I_data", "I_smooth", "reference_volume_mL", "mean_parameters", "iterations", "regions", "D_max_mm",
            "eps_a", "eps_af", "segment_errors", "starts_summary", "table_4_1", "starts", "l_curve", "klotz",
            "wall_s")
    return {**{k: s[k] for k in keep if k in s}, "out": str(args.out)}


FIT_DESCRIPTION = """\
Fit the reduced Holzapfel-Ogden parameters a, b, a_f, b_f -- P1 fields (one value per vertex) or, with
--homogeneous, constants -- to AHA segment strains measured from the image (thesis eq. 4.5, segments 1-16),
with the smoothing I_smooth of eq. 4.6 weighted by --lam or by the L-corner of a lam grid (Fig. 4.5).
--unload runs Algorithm 2: backward-displacement unloading of the image mesh interleaved with the fits,
fibres pushed forward, inversion-safe updates, every iteration a resumable unit.  --init-grid runs several
starts (in parallel with --workers); --truth compares with a synthetic truth (D_max_mm, eps_a, eps_af,
segmental errors).

The output folder gets result.json, the four fields and the reference (unloaded) mesh as VTU/XDMF
(stiffness.*, reference_mesh.*), iterations.csv (Table 4.2), regions.csv (Table 4.3), starts.csv (Table 4.1),
and the figures strain_pressure.png, equibiaxial*.png, pv_klotz.png, unloading.png, bullseye_*.png,
l_curve.png."""


def register_fit_stiffness(sub) -> argparse.ArgumentParser:
    p = sub.add_parser("fit-stiffness", help="fit stiffness fields a, b, a_f, b_f to segment strains (Paper III), "
                                             "optionally with the unloaded geometry (Algorithm 2)",
                       description=FIT_DESCRIPTION)
    add_geometry_options(p, mesh_required=True, generated=False, alpha_endo=40.0, alpha_epi=-50.0,
                         alpha_note=(" as in Paper III", " as in Paper III"),
                         mesh_help="the image mesh (.vtu/.xdmf/.msh) with endo/epi/base facet markers; fibres from "
                                   "its 'fibre'/'sheet' arrays when present, else rule-based")
    p.add_argument("--fibres", default="auto", choices=("auto", "file", "rule"),
                   help="fibres of the image mesh: from its arrays (file), rule-based (rule), or file when "
                        "present (auto, default)")
    d = p.add_argument_group("data")
    d.add_argument("--strains", required=True, metavar="CSV", help="time,segment,direction,strain (diag F - 1 "
                                                                   "from the first time point, the image)")
    d.add_argument("--volumes", required=True, metavar="CSV", help="time,pressure_kPa,volume_mL")
    d.add_argument("--scar-fractions", metavar="CSV", default=None,
                   help="segment,scar_fraction (0-1) for colouring and healthy/scar averages")
    d.add_argument("--truth", metavar="DIR", default=None,
                   help="synthetic truth (the folder of 'lv synthetic --case stiffness' or its truth/)")
    f = p.add_argument_group("fit")
    f.add_argument("--fit", default="a,b,af,bf", help="fitted parameters (default all four)")
    f.add_argument("--homogeneous", action="store_true",
                   help="fitted parameters are constants instead of P1 fields (thesis §4.3.1)")
    f.add_argument("--init", metavar="a=...,af=...", default=None,
                   help="start and fixed values (default a=1.291,b=5,af=2.582,bf=5, thesis §4.3.2)")
    f.add_argument("--init-grid", metavar="a=0.5:1:5:10,af=0.5:1:5:10", default=None,
                   help="several starts: the product of the value lists (the 16 starts of §4.3.1)")
    f.add_argument("--lam", type=float, default=None, help="smoothing weight (default: the L-corner)")
    f.add_argument("--lam-grid", default=None, metavar="L1,L2,...", help="lam values of the L-curve")
    f.add_argument("--spring", type=float, default=0.1, help="basal spring (kPa/mm, default 0.1)")
    f.add_argument("--optimizer", default="ipopt", choices=("ipopt", "slsqp"), help="default ipopt")
    f.add_argument("--hessian", default="auto", choices=("auto", "gauss-newton", "limited-memory"),
                   help="IPOPT Hessian: Gauss-Newton from the strain Jacobian, or L-BFGS; auto (default) takes "
                        "Gauss-Newton up to 3,000 controls")
    f.add_argument("--scaling", default="log", choices=("log", "none"), help="optimiser variables (default log)")
    f.add_argument("--max-iter", type=positive_int, default=300, help="optimiser iterations per fit")
    u = p.add_argument_group("unloading (Algorithm 2)")
    u.add_argument("--unload", action="store_true", help="estimate the unloaded reference with the parameters")
    u.add_argument("--unload-volume-tol", type=float, default=None, metavar="ML",
                   help="stop when successive reference volumes differ by less (default 1 mL unless "
                        "--unload-distance-tol is given)")
    u.add_argument("--unload-distance-tol", type=float, default=None, metavar="MM",
                   help="stop when the re-inflated reference is this close to the image mesh (§4.3.1: 0.0005)")
    u.add_argument("--max-unload", type=positive_int, default=30, help="Algorithm 2 iteration limit")
    add_parallel_options(p)
    add_output_options(p)
    p.set_defaults(handler=fit_stiffness_handler)
    return p


__all__ = ["add_synthetic_stiffness_options", "write_stiffness_synthetic", "register_fit_stiffness",
           "fit_stiffness_handler"]
