"""Contraction assimilation over a cardiac cycle (thesis Paper II §3.2.5-3.2.7): the multi-point workflow.

1. **Elasticity** (eq. 3.15): a and a_f (b, b_f fixed) from the first ``n_passive`` points (atrial systole,
   gamma = 0) -- :func:`~.contraction_passive.fit_passive` -- by default from their volumes and strains with
   the weight alpha of eq. 3.14 (``passive_alpha = 1``: the volumes alone, as eq. 3.15); or the given
   material with ``fit_material=False``.
2. **Contraction** (eq. 3.16): for every later point, gamma (one value per vertex, or one global value) in
   [0, gamma_max] minimising I_alpha + lam ||Grad gamma||^2, warm-started from the previous point (its gamma
   as the start, its state as the start of the homotopy to the new pressure), with the reduced driver
   :func:`~cardiac_nlp.nlp.minimize.minimize` (IPOPT with the 52-residual Gauss-Newton matrix by default, or
   L-BFGS).

The strain misfits of both stages are whitened by the noise covariance (``strain_covariance``) and, with
``strain_noise = "bridge"``, divided point by point by the variance factor of the drift-corrected random walk
(:mod:`.strain_weighting`); with ``"bridge-sequential"`` each contraction point's strains are also corrected by the
noise that the previous point's residual predicts, and weighed by the variance that remains; a point's
misfits (``PointFit.parts``) are then those of the strains it was fitted to, and the strain curves and
:func:`model_observations` compare the model with the measured ones.

Every finished stage is a checkpoint unit (``passive``, ``point-04``, ...) holding the fitted gamma and state,
so an interrupted run resumes at the first unfinished point.  :func:`assimilate` returns an
:class:`AssimilationResult`; with the truth of a synthetic cycle :func:`assimilation_errors` gives the
Table 3.2 measures.
"""
from __future__ import annotations

import logging
import time
from dataclasses import asdict, dataclass, field
from typing import Any, Callable, Mapping

import numpy as np

from ...errors import ConvergenceError, InputError
from ...nlp.minimize import minimize
from .contraction import (DEFAULT_ALPHA, DEFAULT_LAMBDA, GAMMA_MAX, MAX_GAMMA_INCREMENT, MAX_PRESSURE_INCREMENT,
                          REPRESENTATIONS, ContractionMisfit, ContractionModel, contraction_problem)
from .contraction_errors import displacement_error, gamma_error, mean_misfits
from .contraction_passive import PASSIVE_PARAMETERS, fit_passive
from .data import LVMeasurements
from .strain_weighting import strain_covariance, strain_noise_conditional, strain_noise_variances

log = logging.getLogger(__name__)

HESSIANS = ("gauss-newton", "limited-memory")
#: thesis §3.3: a gamma fit ends when the misfit changes by less than 1e-6 from one iteration to the next
#: (absolute; here twice in a row, with IPOPT's ``acceptable_tol`` on the scaled dual infeasibility).  Medium
#: ventricle, clean point 4: 15 iterations against 17 with 1e-6 relative to the start misfit, the misfit
#: 0.06 % higher, gamma_err 0.0053 against 0.0052
GAMMA_OBJECTIVE_CHANGE = 1e-6
#: IPOPT options of the gamma fits.  Each point
#: starts from the previous point's gamma, much of which sits at its zero bound: the default bound push (0.01)
#: moves all of it off the bound.  With bound_push = bound_frac
#: = 1e-6 the start stays the previous optimum (medium ventricle, noisy point 5 from the true gamma of point 4:
#: the misfit fell monotonically, 1.4e-2 after three iterations, where the defaults first raised it from 4.4e-2
#: to 7.8e-2 through homotopies three times as long)
GAMMA_IPOPT_OPTIONS = {"tol": 1e-7, "acceptable_tol": 1e-4, "acceptable_iter": 2,
                       "max_iter": 200, "bound_push": 1e-6, "bound_frac": 1e-6}


@dataclass
class AssimilationSettings:
    """What a contraction assimilation is run with (the checkpoint fingerprint)."""

    alpha: float = DEFAULT_ALPHA
    lam: float = DEFAULT_LAMBDA
    gamma_max: float = GAMMA_MAX
    representation: str = "regional"
    hessian: str = "gauss-newton"
    n_passive: int = 3
    fit_material: bool = True
    #: volume weight of the a, a_f fit: None = alpha (volumes and strains as eq. 3.14); 1 = volumes only
    #: (eq. 3.15), ill-conditioned with noisy volumes (see :mod:`.contraction_passive`)
    passive_alpha: float | None = None
    material0: dict | None = None
    max_gamma_increment: float = MAX_GAMMA_INCREMENT
    max_pressure_increment: float = MAX_PRESSURE_INCREMENT
    ipopt: dict = field(default_factory=dict)
    #: weighting of the strain misfit: ``identity`` (eq. 3.14), ``table-3.1`` or the six entries CC, CR, CL,
    #: RR, RL, LL of the (c, r, l) noise covariance (:mod:`.strain_weighting`), in the passive and gamma fits
    strain_covariance: Any = "identity"
    #: strain noise over the time points: ``independent`` (every point weighed alike), ``bridge`` (the
    #: drift-corrected random walk of speckle tracking: point k's misfit divided by its variance factor v_k) or
    #: ``bridge-sequential`` (the same noise, predicted from the residual of point k - 1 and subtracted) or
    #: ``bridge-smoothed`` (the sequential fit, then sweeps refitting each point with the noise predicted from
    #: the residuals of the points on both sides: block Gauss-Seidel on the joint misfit of all points)
    strain_noise: str = "independent"
    #: sweeps over the contraction points after the sequential fit, with ``bridge-smoothed``
    smoothing_sweeps: int = 1

    def __post_init__(self):
        if self.representation not in REPRESENTATIONS:
            raise InputError(f"unknown gamma representation '{self.representation}'", field="gamma",
                             fix=f"use {' or '.join(REPRESENTATIONS)}")
        if self.hessian not in HESSIANS:
            raise InputError(f"unknown hessian '{self.hessian}'", field="hessian", fix=f"use {', '.join(HESSIANS)}")
        if self.n_passive < 0:
            raise InputError("the number of atrial-systole points must be >= 0", field="passive_points")
        if not 0 < self.max_gamma_increment <= 0.5:
            raise InputError(f"gamma increment {self.max_gamma_increment} outside (0, 0.5]", field="gamma_increment",
                             fix="Algorithm 1 of the thesis uses 0.02")
        if not 0 <= self.smoothing_sweeps <= 20:
            raise InputError(f"{self.smoothing_sweeps} smoothing sweeps outside 0-20", field="smoothing_sweeps",
                             fix="use 1 or 2 (the first sweep takes most of the gain)")
        strain_covariance(self.strain_covariance)  # a clear error before any solve
        strain_noise_variances([], self.strain_noise)

    @property
    def sweeps(self) -> int:
        """Smoothing sweeps after the sequential fit (``smoothing_sweeps`` with ``bridge-smoothed``, else 0)."""
        return self.smoothing_sweeps if self.strain_noise == "bridge-smoothed" else 0

    def ipopt_options(self) -> dict:
        return {**GAMMA_IPOPT_OPTIONS, **dict(self.ipopt)}


@dataclass
class PointFit:
    """The fit of one contraction point."""

    index: int  # 0-based point index
    time: float
    pressure: float
    gamma: np.ndarray  # P1 field (n_vertices,)
    state: np.ndarray  # (n_dofs,)
    parts: dict  # at the optimum (objective_parts)
    parts_initial: dict  # at the start (the previous point's gamma)
    fit: dict  # FitResult.to_dict() without the field-sized entries
    #: IPOPT's bound multipliers at the optimum ({"lower": ..., "upper": ...}), the warm start of a refit
    multipliers: dict | None = None

    @property
    def iterations(self) -> int:
        return int(self.fit.get("iterations", 0))


@dataclass
class AssimilationResult:
    settings: AssimilationSettings
    measurements: LVMeasurements
    material: dict
    passive: dict  # the passive fit (FitResult.to_dict()) or {"fixed": True}
    passive_states: list  # states of the atrial-systole points
    points: list  # PointFit of the contraction points
    wall_s: float = 0.0

    @property
    def n_points(self) -> int:
        return self.measurements.n_times

    def states(self) -> np.ndarray:
        """States of all points (n_t, n_dofs), atrial systole first."""
        return np.array(list(self.passive_states) + [p.state for p in self.points])

    def gamma(self, n_vertices: int) -> np.ndarray:
        """gamma of all points (n_t, n_vertices), zero in atrial systole."""
        out = np.zeros((self.n_points, n_vertices))
        for p in self.points:
            out[p.index] = p.gamma
        return out

    def summary(self) -> dict:
        rows = []
        for p in self.points:
            rows.append({"point": p.index + 1, "time": p.time, "pressure_kPa": p.pressure,
                         "I_vol": p.parts["volume"], "I_strain": p.parts["strain"],
                         "grad_gamma_sq": p.parts["regularisation"], "objective": p.parts["total"],
                         "I_vol_initial": p.parts_initial["volume"], "I_strain_initial": p.parts_initial["strain"],
                         "volume_mL": p.parts["volume_mL"], "ipopt_iterations": p.iterations,
                         "ipopt_iterations_per_sweep": p.fit.get("sweep_iterations", [p.iterations]),
                         "evaluations": p.fit.get("evaluations"), "status": p.fit.get("status"),
                         "success": p.fit.get("success"), "wall_s": p.fit.get("wall_s"),
                         "newton_iterations": p.fit.get("counts", {}).get("model", {}).get("newton_iterations"),
                         "gamma_mean": float(np.mean(p.gamma)), "gamma_max": float(np.max(p.gamma))})
        passive = {k: self.passive.get(k) for k in ("objective", "iterations", "status", "success", "wall_s")
                   if k in self.passive}
        if "identifiability" in self.passive.get("report", {}):
            passive["identifiability"] = self.passive["report"]["identifiability"]
        return {"material": self.material, "passive": passive,
                "points": rows, "wall_s": self.wall_s}


def _strip(fit_dict: dict) -> dict:
    """A FitResult dict without the field-sized entries (params, multipliers) of gamma."""
    out = dict(fit_dict)
    out.pop("params", None)
    out.pop("multipliers", None)
    out.get("report", {}).pop("w", None)
    return out


def _passive_stage(model: ContractionModel, meas: LVMeasurements, settings: AssimilationSettings, checkpoint):
    n = settings.n_passive
    if checkpoint is not None and "passive" in checkpoint:
        rec = checkpoint.load("passive")
        model.set_material(rec["material"])
        return rec["material"], rec["fit"], list(rec["states"])
    if settings.material0:
        model.set_material(settings.material0)
    if n and settings.fit_material:
        strains = [meas.strain_vector(k, model.segment_ids) for k in range(n)]
        res = fit_passive(model, meas.pressure_kPa[:n], meas.volume_mL[:n], settings.material0, strains=strains,
                          alpha=settings.alpha if settings.passive_alpha is None else settings.passive_alpha,
                          parameters=PASSIVE_PARAMETERS, strain_covariance=settings.strain_covariance,
                          strain_variances=strain_noise_variances(meas.times, settings.strain_noise,
                                                                   source=meas.source)[:n])
        states = list(res.report.pop("states"))
        material = dict(res.report["material"])
        fit = res.to_dict()
        log.info("elastic parameters from %d atrial-systole points: %s (misfit %.3g, %d iterations, correlation "
                 "%.4f)", n, ", ".join(f"{k} = {material[k]:.4g}" for k in PASSIVE_PARAMETERS), res.objective,
                 res.iterations, res.report["identifiability"].get("correlation", float("nan")))
    else:
        from .contraction_passive import AtrialSystoleMisfit

        material = model.material
        states = []
        if n:
            rf = AtrialSystoleMisfit(model, meas.pressure_kPa[:n], np.where(np.isfinite(meas.volume_mL[:n]),
                                                                               meas.volume_mL[:n], 1.0))
            states = rf.states([material[p] for p in PASSIVE_PARAMETERS])
        fit = {"fixed": True}
    if checkpoint is not None:
        checkpoint.save("passive", {"material": material, "fit": fit, "states": np.array(states)})
    return material, fit, states


def fit_point(model: ContractionModel, meas: LVMeasurements, k: int, settings: AssimilationSettings,
              gamma0: np.ndarray, w_start: np.ndarray, start_inputs: Mapping, material: Mapping,
              residuals: Mapping[int, np.ndarray] | None = None, warm_start: PointFit | None = None) -> PointFit:
    """Fit gamma at point ``k`` from the field ``gamma0``, continuing the state from ``w_start``;
    ``warm_start``: an earlier fit of this point (at ``gamma0``), whose bound multipliers start IPOPT and whose
    objective scaling it keeps (a refit of a smoothing sweep: without the multipliers a fresh barrier first
    moves the start, an optimum of nearly the same problem, into the interior; with the scaling 1 / f of that
    near-optimal start the stopping tests would be stricter than the first fit's, and the fit of point 8 of the
    noisy medium case ran on for over 15 minutes at a flat misfit).

    ``residuals``: measured minus model strains of other points (0-based index -> vector); with a strain noise
    model that conditions on them (``bridge-sequential``, ``bridge-smoothed``) point k's strains are corrected
    by the noise they predict and weighed by the variance left
    (:func:`~.strain_weighting.strain_noise_conditional`); without them, by the marginal variance.  A residual
    entry without a strain (NaN) predicts no noise."""
    strains = meas.strain_vector(k, model.segment_ids)
    known = sorted(int(j) for j in (residuals or {}) if int(j) != k)
    weights, variance = strain_noise_conditional(meas.times, settings.strain_noise, k, known, source=meas.source)
    for j, w in zip(known, weights):
        if w != 0.0:
            strains = strains - w * np.nan_to_num(np.asarray(residuals[j], float))
    problem = contraction_problem(model, pressure=float(meas.pressure_kPa[k]), volume_mL=float(meas.volume_mL[k]),
                                  strains=strains, alpha=settings.alpha,
                                  lam=settings.lam, gamma_max=settings.gamma_max,
                                  representation=settings.representation, material=material,
                                  max_gamma_increment=settings.max_gamma_increment,
                                  max_pressure_increment=settings.max_pressure_increment,
                                  strain_covariance=settings.strain_covariance,
                                  strain_variance=float(variance))
    rf = ContractionMisfit(problem, w_start=w_start, start_inputs=start_inputs)
    m0 = rf.controls.clip(problem.field_to_controls(gamma0))
    try:  # the state only: IPOPT's first point is m0 pushed into the bounds, where the adjoint is computed
        initial = problem.objective_parts(rf.state(m0), m0)
    except ConvergenceError as exc:
        raise ConvergenceError(f"point {k + 1}: the forward model fails at the start of the fit ({exc})") from exc
    options, multipliers = settings.ipopt_options(), None
    if warm_start is not None and warm_start.multipliers:
        multipliers = warm_start.multipliers
        scaling = warm_start.fit.get("settings", {}).get("ipopt_options", {}).get("obj_scaling_factor")
        if scaling is not None:
            options.setdefault("obj_scaling_factor", float(scaling))
    res = minimize(rf, m0, method="ipopt", hessian=settings.hessian, scaling="none",
                   options=options, objective_change_tol=GAMMA_OBJECTIVE_CHANGE, multipliers=multipliers)
    m = np.asarray(res.x, float)
    w = rf.state(m)
    parts = problem.objective_parts(w, m)
    return PointFit(k, float(meas.times[k]), float(meas.pressure_kPa[k]), problem.gamma_field(m), w.copy(), parts,
                    initial, _strip(res.to_dict()), multipliers=res.multipliers)


def assimilate(model: ContractionModel, meas: LVMeasurements, settings: AssimilationSettings | None = None, *,
               checkpoint=None, on_point: Callable[[PointFit], None] | None = None) -> AssimilationResult:
    """Run the workflow of the module docstring on ``meas`` (its time points in order); ``on_point`` is called
    after every point fit, those of the smoothing sweeps included (``PointFit.fit["sweep"]``)."""
    settings = settings or AssimilationSettings()
    started = time.perf_counter()
    n_t = meas.n_times
    if settings.n_passive >= n_t:
        raise InputError(f"{n_t} time points leave none for the contraction after {settings.n_passive} "
                         "atrial-systole points", field="passive_points", fix="lower --passive-points")
    missing = [int(k) + 1 for k in range(n_t) if not np.any(np.isfinite(meas.strain_vector(k, model.segment_ids)))
               and not np.isfinite(meas.volume_mL[k])]
    if missing:
        raise InputError(f"time point(s) {missing} have neither strains nor a volume", source=meas.source,
                         fix="give strains or a volume at every time point")
    material, passive_fit, passive_states = _passive_stage(model, meas, settings, checkpoint)
    pb = model.mechanics
    nv = model.n_vertices

    def inputs(gamma: np.ndarray, pressure: float) -> dict:
        """The forward model's inputs at gamma and endocardial pressure, with the fitted material."""
        return pb.with_inputs({"gamma": gamma, "pressure:endo": [float(pressure)],
                               **{k2: np.atleast_1d(v) for k2, v in material.items()}})

    def residual(j: int, w: np.ndarray) -> np.ndarray:
        """Measured minus model strains of point j at the state w."""
        return meas.strain_vector(j, model.segment_ids) - model.strain.values(np.asarray(w, float))

    if passive_states:
        w_prev = np.asarray(passive_states[-1], float)
        start = inputs(np.zeros(nv), meas.pressure_kPa[settings.n_passive - 1])
    else:
        w_prev, start = pb.zero_state(), model.unloaded_inputs()
    gamma_prev = np.zeros(nv)
    residuals = {j: residual(j, w) for j, w in enumerate(passive_states)}

    def fitted(uid: str, k: int, fit: Callable[[], PointFit]) -> PointFit:
        """Point k's fit from the checkpoint unit ``uid``, or ``fit()`` saved there."""
        if checkpoint is not None and uid in checkpoint:
            rec = checkpoint.load(uid)
            return PointFit(k, rec["time"], rec["pressure"], np.asarray(rec["gamma"]), np.asarray(rec["state"]),
                            rec["parts"], rec["parts_initial"], rec["fit"], rec.get("multipliers"))
        pf = fit()
        if checkpoint is not None:
            checkpoint.save(uid, {"time": pf.time, "pressure": pf.pressure, "gamma": pf.gamma, "state": pf.state,
                                  "parts": pf.parts, "parts_initial": pf.parts_initial, "fit": pf.fit,
                                  "multipliers": pf.multipliers})
        return pf

    points: list[PointFit] = []
    for k in range(settings.n_passive, n_t):
        pf = fitted(f"point-{k + 1:02d}", k, lambda: fit_point(model, meas, k, settings, gamma_prev, w_prev, start,
                                                                 material, residuals))
        pf.fit["sweep"], pf.fit["sweep_iterations"] = 0, [pf.iterations]
        points.append(pf)
        gamma_prev, w_prev = pf.gamma, pf.state
        residuals[k] = residual(k, pf.state)
        start = inputs(pf.gamma, pf.pressure)
        if on_point:
            on_point(pf)
    for sweep in range(1, settings.sweeps + 1):
        for i, k in enumerate(range(settings.n_passive, n_t)):
            old = points[i]
            others = {j: r for j, r in residuals.items() if j != k}
            pf = fitted(f"sweep-{sweep}-point-{k + 1:02d}", k,
                        lambda: fit_point(model, meas, k, settings, old.gamma, old.state,
                                          inputs(old.gamma, old.pressure), material, others, old))
            pf.fit["sweep"], pf.fit["sweep_iterations"] = sweep, old.fit["sweep_iterations"] + [pf.iterations]
            log.info("point %d, sweep %d: %d IPOPT iterations, max |gamma change| %.3g", k + 1, sweep,
                     pf.iterations, float(np.max(np.abs(pf.gamma - old.gamma))))
            points[i] = pf
            residuals[k] = residual(k, pf.state)
            if on_point:
                on_point(pf)
    return AssimilationResult(settings, meas, dict(material), passive_fit, list(passive_states), points,
                              time.perf_counter() - started)


def model_observations(model: ContractionModel, result: AssimilationResult) -> dict:
    """Model volumes (mL, n_t) and strains (n_t, 17, 3; NaN for absent segments) at the fitted states."""
    states = result.states()
    rows = np.asarray(model.segment_ids) - 1
    strains = np.full((len(states), 17, 3), np.nan)
    for i, w in enumerate(states):
        strains[i, rows] = model.strain.table(w)
    return {"volume_mL": np.array([model.volume.value(w) / 1000.0 for w in states]), "strains": strains}


def check_truth(model: ContractionModel, truth, n_points: int) -> None:
    """InputError unless ``truth`` belongs to the mesh of ``model`` and has ``n_points`` time points."""
    nv = model.n_vertices
    if truth.gamma.shape[1] != nv or truth.states.shape[1] != model.mechanics.space.n_dofs:
        raise InputError(f"the truth has {truth.gamma.shape[1]} vertices, the mesh {nv}", field="truth",
                         fix="pass the truth folder written with this mesh")
    if truth.gamma.shape[0] != n_points:
        raise InputError(f"the truth has {truth.gamma.shape[0]} points, the data {n_points}", field="truth",
                         fix="pass the truth folder of these measurements")


def assimilation_errors(model: ContractionModel, result: AssimilationResult, truth) -> dict:
    """Table 3.2 measures against a synthetic truth (:class:`~.contraction_synthetic.ContractionTruth`):
    ``gamma_err`` over the contraction points, ``u_err_mm`` over all points (and over the contraction points
    only), with per-point lists."""
    check_truth(model, truth, result.n_points)
    idx = [p.index for p in result.points]
    g = gamma_error(np.array([p.gamma for p in result.points]), truth.gamma[idx], model.segment_average)
    n_u = model.mechanics.space.n_u
    u_all = displacement_error(result.states(), truth.states, n_u)
    u_act = displacement_error(np.array([p.state for p in result.points]), truth.states[idx], n_u)
    return {"gamma_err": g["gamma_err"], "u_err_mm": u_all["u_err_mm"],
            "u_err_contraction_mm": u_act["u_err_mm"], "gamma_err_per_point": g["per_point"],
            "u_err_per_point_mm": u_all["per_point_mm"]}


def misfit_means(result: AssimilationResult, n_strains: int) -> dict:
    """Eqs. 3.19-3.21 over the contraction points."""
    return mean_misfits([p.parts for p in result.points], n_strains)


def settings_dict(settings: AssimilationSettings) -> dict[str, Any]:
    return asdict(settings)


__all__ = ["AssimilationSettings", "AssimilationResult", "PointFit", "assimilate", "fit_point", "model_observations",
           "assimilation_errors", "check_truth", "misfit_means", "settings_dict", "GAMMA_IPOPT_OPTIONS", "GAMMA_OBJECTIVE_CHANGE", "HESSIANS"]
