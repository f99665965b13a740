"""The Paper III workflow: smoothing weight, starts, Algorithm 2, post-processing, comparison with a truth.

:func:`run_stiffness_fit` is what ``cardiac-nlp lv fit-stiffness`` runs:

1. lam -- given, or from the L-corner (:mod:`~cardiac_nlp.experiments.lv.lcurve`) of fits on the image mesh
   for a grid of lam values (thesis §4.3.2; only when fields are fitted -- constants have I_smooth = 0);
2. the starts (one, or a grid such as the 16 of §4.3.1), each a unit of
   :func:`cardiac_nlp.runtime.parallel.map_units` (serial or on dask): a fit on the image mesh, or
   Algorithm 2 (:func:`~cardiac_nlp.experiments.lv.unloading.unload`) whose iterations are themselves
   checkpointed units, so ``--resume`` continues inside a start;
3. the best start (lowest I*) is post-processed: model strains at the measured pressures, the passive PV
   curve of the reference from 0 to beyond the last pressure with the strains along it (Fig. 4.6), the
   regional parameter table (Table 4.3), equibiaxial curves per region (Figs. 4.10-4.11) and the Klotz EDPVR
   of the last measured point (Fig. 4.9);
4. with a truth (synthetic data): per start D_max (the largest distance of the reference to the true
   unloaded mesh), the parameter errors eps_a, eps_af (constants, Table 4.1) and the segmental relative
   errors of the averages (fields).

Why the thesis lost 2 of its 16 starts at the lower bounds (a = a_f = 0.15 kPa), and what changed.  The
thesis ran SLSQP on the raw parameters with bounds 0.15 kPa.  Measured on the small synthetic LV, iteration
0 of Algorithm 2 from (a, a_f) = (10, 0.5) with the same optimiser (``method="slsqp", scaling="none"``,
lower bounds 0.15): SLSQP's first quasi-Newton steps have unit curvature in kPa, so from
the stiff start (where I is nearly flat in a) they are kPa-sized -- a_f is on its bound after 3 evaluations,
and the line search then tries the corner (0.15, 0.15) itself five times (I there is 2.6 x the starting
value: a model ten times too soft) before it crawls back along a_f = 0.15; it needs 35 evaluations in all.
The corner is exactly where the two thesis runs ended: one failed or inaccurate forward solve on that
soft, strongly inflated state (the thesis's solver stopped there, ours halves the load step) ends an SLSQP
run on its current iterate.  The fix here is in the formulation, not in luck: log variables (steps are
relative, the bounds are never approached from a stiff start), the Gauss-Newton Hessian (the first step
is already a Newton step of the data misfit), objective scaling by the size of the data, and IPOPT turning
a failed forward solve into a shorter step.  From the same start IPOPT-GN needs 7 evaluations, descends
monotonically and stays inside [1.5, 10] x [0.49, 1.9] kPa; all 16 starts of §4.3.1 then converge.
"""
from __future__ import annotations

import itertools
import logging
import time
from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

import numpy as np

from ...errors import ConvergenceError, InputError, SolverError
from ...mechanics.newton import ContinuationSolver
from ...runtime.checkpoint import Checkpoint
from ...runtime.parallel import map_units
from .equibiaxial import regional_curves
from .klotz import klotz_curve
from .lcurve import LCurve, l_corner, refine_around
from .model import LVGeometry
from .stiffness import (PARAMETERS, StiffnessMisfit, StiffnessSettings, StrainSeries, fit_stiffness,
                        mean_parameters, parameter_name, regional_table, segment_averages)
from .unloading import Truth, UnloadingOptions, fit_reference, reference_geometry, unload

log = logging.getLogger(__name__)

#: the 16 starts of thesis §4.3.1: (a, a_f) in {0.5, 1, 5, 10}^2 kPa
THESIS_STARTS = tuple({"a": a, "a_f": af} for a, af in itertools.product((0.5, 1.0, 5.0, 10.0), repeat=2))
#: default lam grid of the L-curve (I_data of clinical strains is O(1e-2 .. 1); I_smooth O(1) kPa^2/mm^2)
DEFAULT_LAM_GRID = (1e-6, 1e-5, 1e-4, 1e-3, 1e-2, 1e-1)


def parse_assignments(text: str, *, field_name: str, allow_lists: bool = False) -> dict:
    """``a=1.5,af=2`` -> {"a": 1.5, "a_f": 2.0}; with ``allow_lists`` ``a=0.5:1:5,af=1`` -> lists."""
    out: dict[str, Any] = {}
    if not text or not text.strip():
        raise InputError("empty value", field=field_name, fix="write e.g. a=1.5,af=1.5")
    for item in text.split(","):
        name, eq, value = item.partition("=")
        if not eq:
            raise InputError(f"'{item}' is not NAME=VALUE", field=field_name, fix="write e.g. a=1.5,af=1.5")
        key = parameter_name(name)
        parts = value.split(":") if allow_lists else [value]
        try:
            vals = [float(v) for v in parts]
        except ValueError:
            raise InputError(f"'{value}' is not a number{' list' if allow_lists else ''}", field=field_name,
                             fix="write e.g. a=1.5" + (" or a=0.5:1:5:10" if allow_lists else "")) from None
        if any(not np.isfinite(v) or v <= 0 for v in vals):
            raise InputError(f"{key} must be > 0, got {value}", field=field_name,
                             fix="stiffnesses and exponents are positive")
        out[key] = vals if allow_lists else vals[0]
    return out


def start_grid(grid: Mapping[str, Sequence[float]]) -> list[dict]:
    """The cartesian product of per-parameter value lists (first parameter slowest)."""
    names = list(grid)
    return [dict(zip(names, combo)) for combo in itertools.product(*[grid[n] for n in names])]


# ------------------------------------------------------------------------------------------------ units
@dataclass
class StartUnit:
    """One start: plain data, picklable for dask workers."""

    image: LVGeometry
    series: StrainSeries
    settings: StiffnessSettings
    start: dict
    unloading: UnloadingOptions | None
    truth: Truth | None = None
    checkpoint: tuple | None = None  # (folder, config) of the run's checkpoint store
    prefix: str = ""
    warm: np.ndarray | None = None  # controls to start from instead of ``start`` (the L-corner's fit)


def run_start(unit: StartUnit) -> dict:
    """Algorithm 2 (or, without ``unloading``, one fit on the image mesh) from one start: a JSON/NPZ-able
    summary with the final reference vertices."""
    t0 = time.perf_counter()
    ckpt = Checkpoint(*unit.checkpoint) if unit.checkpoint is not None else None
    start = unit.start if unit.warm is None else unit.warm
    try:
        if unit.unloading is None:
            res = fit_reference(unit.image, unit.series, unit.settings, start, truth=unit.truth)
        else:
            res = unload(unit.image, unit.series, unit.settings, start, options=unit.unloading,
                         checkpoint=ckpt, prefix=unit.prefix, truth=unit.truth)
    except (ConvergenceError, SolverError) as exc:
        log.warning("start %s failed: %s", unit.start, exc)
        return {"start": dict(unit.start), "failed": str(exc), "rows": [], "wall_s": time.perf_counter() - t0}
    return {"start": dict(unit.start), "failed": None, "rows": res.rows, "controls": res.controls,
            "points": res.geometry.mesh.points, "fit": res.fit,
            "converged": bool(res.converged and res.rows[-1]["fit_success"]),
            "wall_s": time.perf_counter() - t0}


@dataclass
class LambdaUnit:
    image: LVGeometry
    series: StrainSeries
    settings: StiffnessSettings
    start: dict


def run_lambda(unit: LambdaUnit) -> dict:
    """One point of the L-curve: a fit on the image mesh at ``unit.settings.lam``."""
    problem = unit.settings.problem(unit.image, unit.series)
    misfit = StiffnessMisfit(problem)
    fit = fit_stiffness(misfit, unit.start, **unit.settings.optimiser())
    return {"lam": unit.settings.lam, "I_data": float(fit.report.get("I_data", np.nan)),
            "I_smooth": float(fit.report.get("I_smooth", np.nan)), "I": float(fit.objective),
            "iterations": int(fit.iterations), "success": bool(fit.success), "controls": fit.x}


def select_lambda(image: LVGeometry, series: StrainSeries, settings: StiffnessSettings, start: dict,
                  lams: Sequence[float] = DEFAULT_LAM_GRID, *, refine: bool = True,
                  **map_options) -> tuple[LCurve, np.ndarray]:
    """The L-corner lam of fits on the image mesh (see :mod:`~cardiac_nlp.experiments.lv.lcurve`) and the
    controls of the fit at that lam."""
    def fits(values):
        units = [LambdaUnit(image, series, settings.with_lam(v), start) for v in values]
        return map_units(run_lambda, units, ids=[f"lcurve-{v:.6e}" for v in values], desc="L-curve fits",
                         **map_options)

    done = fits(list(lams))
    curve = l_corner([d["lam"] for d in done], [d["I_data"] for d in done], [d["I_smooth"] for d in done])
    if refine:
        extra = [v for v in refine_around(curve) if not any(np.isclose(v, d["lam"]) for d in done)]
        if extra:
            done += fits(extra)
            curve = l_corner([d["lam"] for d in done], [d["I_data"] for d in done],
                             [d["I_smooth"] for d in done])
    log.info("L-curve: lam = %g (%s, %d fits)", curve.lam, curve.method, len(done))
    at = min(done, key=lambda d: abs(np.log(d["lam"] / curve.lam)))
    return curve, np.asarray(at["controls"], float)


# ------------------------------------------------------------------------------------------------ post
def pressure_path(series: StrainSeries, n: int = 12, beyond: float = 1.1) -> np.ndarray:
    """0 .. beyond * max pressure in n steps, merged with the measured pressures."""
    pmax = float(np.max(series.pressures))
    return np.unique(np.concatenate([np.linspace(0.0, beyond * pmax, n + 1), series.pressures]))


def model_curves(misfit: StiffnessMisfit, controls: np.ndarray, n: int = 12) -> dict:
    """Passive inflation of the reference with the fitted material: volumes and strains (relative to p_0)
    along a pressure path, and the model strains and volumes at the measured pressures."""
    p = misfit.problem
    misfit.solve_states(controls)
    states = misfit.states
    pb = p.mechanics
    material = p.material(controls)
    path = pressure_path(p.series, n)
    cs = ContinuationSolver(pb, max_increment={"pressure:endo": max(path[-1] / n, 1e-3)}, newton=p.newton)
    w = pb.zero_state()
    start = pb.with_inputs({**material, "pressure:endo": np.array([0.0])})
    ws = []
    for pr in path:
        if pr == 0.0:
            ws.append(pb.zero_state())
            continue
        res = cs.solve({**material, "pressure:endo": np.array([pr])}, w, start)
        w, start = res.w.copy(), dict(pb.inputs)
        ws.append(w)
    volumes = np.array([p.volume.value_ml(x) for x in ws])
    k0 = int(np.argmin(np.abs(path - p.series.pressures[0])))
    after = path >= p.series.pressures[0] - 1e-12
    strains = np.array([p.strain.values(ws[k0], ws[k]) - 1.0 for k in np.flatnonzero(after)])
    u_image = pb.space.vertex_displacement(states[0])
    return {"path_kPa": path, "path_volume_mL": volumes, "strain_path_kPa": path[after], "u_image": u_image,
            "strain_path": strains.reshape(len(strains), len(p.series.segment_ids), 3),
            "measured_model_strains": p.model_strains(states), "measured_model_volume_mL": p.volumes_mL(states),
            "reference_volume_mL": p.reference_volume_mL()}


def truth_errors(geom: LVGeometry, material: Mapping[str, np.ndarray], truth: Truth,
                 scar: Mapping[int, float] | None = None) -> dict:
    """D_max_mm, eps_a/eps_af (|error| of constants) and per-segment relative errors of the averages."""
    out: dict[str, Any] = {"D_max_mm": float(np.max(np.linalg.norm(geom.mesh.points - truth.points, axis=1)))}
    tg = reference_geometry(geom, truth.points, geom.fibres)
    seg_ids = list(range(1, 17))
    errors = {}
    for n in PARAMETERS:
        est = np.atleast_1d(np.asarray(material[n], float))
        tru = np.atleast_1d(np.asarray(truth.material[n], float))
        if est.size == 1 and tru.size == 1:
            out[f"eps_{n.replace('_', '')}"] = float(abs(est[0] - tru[0]))
        e = segment_averages(geom, est, seg_ids)
        t = segment_averages(tg, tru, seg_ids)
        rel = (e - t) / t
        errors[n] = {"estimate": e.tolist(), "truth": t.tolist(), "relative_error": rel.tolist(),
                     "max_abs_relative_error": float(np.max(np.abs(rel)))}
        if scar:
            sc = np.array([scar.get(s, 0.0) > 0.5 for s in seg_ids])
            if np.any(sc):
                errors[n]["max_abs_relative_error_scar"] = float(np.max(np.abs(rel[sc])))
            if np.any(~sc):
                errors[n]["max_abs_relative_error_healthy"] = float(np.max(np.abs(rel[~sc])))
    out["segment_errors"] = errors
    return out


def table_4_1(rows: Sequence[Mapping]) -> dict:
    """Mean and standard deviation over starts of D_max, I_data, eps_a, eps_af before and after (Table 4.1)."""
    out = {}
    for stage, prefix in (("initial", "initial_"), ("optimized", "")):
        block = {}
        for k in ("D_max_mm", "I_data", "eps_a", "eps_af"):
            vals = [r.get(f"{prefix}{k}") for r in rows]
            vals = np.array([v for v in vals if v is not None], float)
            if vals.size:
                block[k] = {"mean": float(vals.mean()), "std": float(vals.std())}
        out[stage] = block
    return out


# ------------------------------------------------------------------------------------------------ run
@dataclass
class StiffnessRunResult:
    """Everything ``lv fit-stiffness`` reports and writes (arrays kept for files and figures)."""

    summary: dict
    best: dict  # the best start's unit result
    geometry: LVGeometry  # its reference
    material: dict
    curves: dict
    lcurve: LCurve | None = None
    starts: list = field(default_factory=list)
    equibiaxial: list = field(default_factory=list)
    regions: list = field(default_factory=list)


def run_stiffness_fit(image: LVGeometry, series: StrainSeries, settings: StiffnessSettings,
                      starts: Sequence[Mapping], *, unloading: UnloadingOptions | None = None,
                      lam: float | None = None, lam_grid: Sequence[float] = DEFAULT_LAM_GRID,
                      truth: Truth | None = None, scar: Mapping[int, float] | None = None,
                      checkpoint: Checkpoint | None = None, workers: int | None = None,
                      scheduler: str | None = None, progress=None) -> StiffnessRunResult:
    """The workflow of the module docstring; ``starts`` are parameter values by name (fitted ones)."""
    t0 = time.perf_counter()
    starts = [{parameter_name(k): v for k, v in s.items()} for s in (starts or [{}])]
    map_opts = {"workers": workers, "scheduler": scheduler, "checkpoint": checkpoint, "progress": progress}
    curve = None
    if lam is None:
        if settings.homogeneous:
            lam = 0.0
        else:
            curve, corner_controls = select_lambda(image, series, settings, starts[0], lam_grid, **map_opts)
            lam = curve.lam
    settings = settings.with_lam(lam)
    ck = (str(checkpoint.folder), checkpoint.config) if checkpoint is not None else None
    units = [StartUnit(image, series, settings, dict(s), unloading, truth, ck, f"start-{i:02d}-")
             for i, s in enumerate(starts)]
    if curve is not None:  # the corner's fit is the first fit of start 0: continue from it
        units[0].warm = corner_controls
    results = map_units(run_start, units, ids=[f"start-{i:02d}" for i in range(len(units))], desc="starts",
                        **map_opts)
    ok = [r for r in results if not r["failed"]]
    if not ok:
        raise ConvergenceError(f"all {len(results)} starts failed: {results[0]['failed']}")
    best = min(ok, key=lambda r: r["rows"][-1]["I_star"])
    geom = reference_geometry(image, best["points"])
    problem = settings.problem(geom, series)
    misfit = StiffnessMisfit(problem)
    controls = np.asarray(best["controls"], float)
    material = problem.material(controls)
    curves = model_curves(misfit, controls)
    regions = regional_table(geom, material, series.segment_ids, scar)
    eq = regional_curves(regions)
    start_rows = []
    for i, r in enumerate(results):
        row = {"index": i, "start": r["start"], "failed": r["failed"]}
        if r["rows"]:
            first, last = r["rows"][0], r["rows"][-1]
            row.update({"unloading_iterations": len(r["rows"]) - 1, "converged": bool(r.get("converged")),
                        "I_star": last["I_star"], "I_data": last["I_data"],
                        "reinflation_distance_mm": last["reinflation_distance_mm"],
                        "volume_mL": last["volume_mL"], "wall_s": r["wall_s"],
                        "optimizer_iterations": int(sum(x["optimizer_iterations"] for x in r["rows"]))})
            for k in ("D_max_mm", "eps_a", "eps_af"):
                if k in last:
                    row[k] = last[k]
                    row[f"initial_{k}"] = first.get(f"initial_{k}")
            row["initial_I_data"] = first.get("I_data_start")
            for n in settings.fit:
                v = np.atleast_1d(r["controls"][problem.controls.block(n)])
                row[n] = float(v[0]) if v.size == 1 else float(np.mean(v))
        start_rows.append(row)
    summary: dict[str, Any] = {
        "n_controls": problem.controls.n, "fitted": list(settings.fit), "homogeneous": settings.homogeneous,
        "lam": float(lam), "unload": unloading is not None, "n_starts": len(results),
        "best_start": results.index(best), "iterations": best["rows"], "regions": regions,
        "I_star": best["rows"][-1]["I_star"], "I_data": best["rows"][-1]["I_data"],
        "I_smooth": best["rows"][-1]["I_smooth"], "mean_parameters": mean_parameters(geom, material),
        "reference_volume_mL": curves["reference_volume_mL"],
        "model_volumes_mL": curves["measured_model_volume_mL"].tolist(),
        "measured_volumes_mL": [None if not np.isfinite(v) else float(v) for v in series.volumes_mL],
        "pressures_kPa": series.pressures.tolist(), "starts": start_rows,
        "converged_starts": int(sum(1 for r in ok if r.get("converged"))),
        "fit": {k: best["fit"].get(k) for k in ("optimizer", "status", "message", "success", "iterations",
                                                 "evaluations", "gradient_evaluations", "counts")},
        "settings": settings.as_dict(), "unloading_options": unloading.as_dict() if unloading else None,
    }
    if curve is not None:
        summary["l_curve"] = curve.as_dict()
    vols = series.volumes_mL
    if np.isfinite(vols[-1]) and series.pressures[-1] > 0:
        kl = klotz_curve(float(vols[-1]), float(series.pressures[-1]))
        summary["klotz"] = kl.as_dict()
    if truth is not None:
        summary.update(truth_errors(geom, material, truth, scar=scar))
        ok_rows = [s for s in start_rows if not s["failed"] and "D_max_mm" in s]
        if ok_rows:
            summary["starts_summary"] = {
                "n": len(start_rows), "converged": int(sum(1 for s in ok_rows if s["converged"])),
                **{f"max_{k}": float(max(s[k] for s in ok_rows)) for k in ("D_max_mm", "eps_a", "eps_af")
                   if all(k in s for s in ok_rows)}}
            summary["table_4_1"] = table_4_1(ok_rows)
    summary["wall_s"] = time.perf_counter() - t0
    return StiffnessRunResult(summary, best, geom, material, curves, curve, start_rows, eq, regions)


__all__ = ["run_stiffness_fit", "table_4_1", "run_start", "run_lambda", "select_lambda", "model_curves", "truth_errors",
           "parse_assignments", "start_grid", "StartUnit", "LambdaUnit", "StiffnessRunResult", "THESIS_STARTS",
           "DEFAULT_LAM_GRID"]
