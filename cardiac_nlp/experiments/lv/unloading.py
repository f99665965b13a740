"""The unloaded reference geometry and the parameters together (thesis Paper III, §4.2.5, Algorithm 2).

The image mesh Omega^0 (vertices X^0, fibres e_f^0) is loaded by the image pressure p_0.  Algorithm 2
alternates a parameter fit with a backward-displacement update (Bols et al. 2013):

    j = 0: fit m^0 on Omega^0
    repeat:  inflate Omega^j to p_0 with m^j  ->  vertex displacements u^j
             X^{j+1}   = X^0 - u^j                          (backward displacement)
             e_f^{j+1} = F(-u^j) e_f^0,  F(-u^j) = d X^{j+1} / d X^0   (fibres follow the map)
             fit m^{j+1} on Omega^{j+1}, started from m^j
    until |V(Omega^{j+1}) - V(Omega^j)| < volume_tol (mL)  or  max_v |X^j + u^j - X^0| < distance_tol (mm).

The fixed point is a stress-free reference that the model, inflated to p_0, maps onto the image.

:func:`unload_geometry` is the same backward-displacement fixed point for *given* parameters (no fit):
geometry + law + parameters + image pressure -> the unloaded reference (vertices and pushed-forward fibres),
for any caller that models its data from a stress-free state.

Implementation choices:

* The inflation of Omega^j is the time-0 state of the fit on Omega^j (no extra solve).
* Fibres are kept per quadrature point (nc, nq, 3, 3).  The map between two meshes of the same topology is
  piecewise linear, so F(-u^j) is constant per cell and the push-forward is exact: the pulled-back image
  fibres of a synthetic case are the true reference fibres again (unit vectors; the sheet is
  re-orthonormalised by the mechanics problem).
* Inversion safety: an update whose map X^0 -> X^{j+1} would invert or collapse a tetrahedron (volume ratio
  det F(-u^j) <= ``min_volume_ratio``) is shrunk, X^{j+1} = X^j + theta (X^0 - u^j - X^j) with theta halved
  until every cell is valid, and the shrink is logged as a warning and recorded in the iteration's row.
* Every iteration is one unit of a :class:`~cardiac_nlp.runtime.checkpoint.Checkpoint` (``<prefix>unload-<j>``:
  the reference, its fibres, the fitted controls and the row), so an interrupted run resumes at the first
  unfinished iteration with identical results.

:func:`unload` runs it from one start; the rows are thesis Table 4.2 (volume, I*, optimiser iterations, mean
parameters) plus the re-inflation distance, the shrink factor and, with a known truth (synthetic data), the
distance D_max of the reference to the true unloaded mesh and the parameter errors (Table 4.1).
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np

from ...errors import ConvergenceError, InputError, SolverError
from ...fem.geometry import CellQuadrature
from ...fem.spaces import P2Space
from ...mechanics.newton import ContinuationSolver, NewtonOptions
from ...mechanics.problem import fibres_at_points
from ...mesh.tetmesh import TetMesh
from ...runtime.checkpoint import Checkpoint
from .model import LVGeometry, cavity_volume, lv_mechanics
from .stiffness import DEFAULT_SPRING, PARAMETERS, StiffnessMisfit, StiffnessSettings, StrainSeries, fit_stiffness, mean_parameters

log = logging.getLogger(__name__)


@dataclass
class UnloadingOptions:
    """Stopping rules of Algorithm 2: volume change of successive references (mL), distance of the
    re-inflated reference to the image (mm; either may be None), iteration limit and the inversion guard."""

    volume_tol_mL: float | None = 1.0
    distance_tol_mm: float | None = None
    max_iterations: int = 30
    min_volume_ratio: float = 0.05
    max_shrinks: int = 12

    def __post_init__(self):
        from ...errors import InputError

        if self.volume_tol_mL is None and self.distance_tol_mm is None:
            raise InputError("Algorithm 2 needs a stopping rule", field="unload",
                             fix="give a volume tolerance (mL) or a distance tolerance (mm)")
        for name in ("volume_tol_mL", "distance_tol_mm"):
            v = getattr(self, name)
            if v is not None and not (np.isfinite(v) and v > 0):
                raise InputError(f"{name} must be > 0, got {v}", field=name)
        if self.max_iterations < 1:
            raise InputError("max_iterations must be >= 1", field="max_iterations")

    def as_dict(self) -> dict:
        return {"volume_tol_mL": self.volume_tol_mL, "distance_tol_mm": self.distance_tol_mm,
                "max_iterations": self.max_iterations, "min_volume_ratio": self.min_volume_ratio,
                "max_shrinks": self.max_shrinks}


# ------------------------------------------------------------------------------------------------ geometry
def cell_map_gradients(mesh: TetMesh, X_from: np.ndarray, X_to: np.ndarray) -> np.ndarray:
    """Per-cell gradient (nc, 3, 3) of the piecewise-linear map X_from -> X_to on ``mesh``'s cells."""
    c = mesh.cells
    A = np.transpose(X_from[c][:, 1:] - X_from[c][:, :1], (0, 2, 1))
    B = np.transpose(X_to[c][:, 1:] - X_to[c][:, :1], (0, 2, 1))
    return B @ np.linalg.inv(A)


def fibres_per_point(geom: LVGeometry, quadrature_degree: int = 2) -> np.ndarray:
    """The geometry's fibres (any accepted layout) at the quadrature points, (nc, nq, 3, 3) orthonormal."""
    mesh = geom.mesh
    cq = CellQuadrature(mesh, P2Space(mesh).cell_nodes, quadrature_degree)
    return fibres_at_points(geom.fibres, mesh, cq).reshape(mesh.n_cells, cq.nq, 3, 3)


def push_forward_fibres(fibres: np.ndarray, F: np.ndarray) -> np.ndarray:
    """Fibre frames (nc, nq, 3, 3) rows (f, s, n) mapped by per-cell F (nc, 3, 3): f' = F f / |F f|,
    s' = F s made orthogonal to f', n' = f' x s'."""
    f = np.einsum("cij,cqj->cqi", F, fibres[:, :, 0])
    s = np.einsum("cij,cqj->cqi", F, fibres[:, :, 1])
    f /= np.linalg.norm(f, axis=-1, keepdims=True)
    s -= np.einsum("cqi,cqi->cq", s, f)[..., None] * f
    s /= np.linalg.norm(s, axis=-1, keepdims=True)
    return np.stack([f, s, np.cross(f, s)], axis=2)


def reference_geometry(image: LVGeometry, points: np.ndarray, fibres: np.ndarray | None = None) -> LVGeometry:
    """The image geometry's topology, segments and directions on new vertex ``points``; ``fibres`` default
    to the image fibres pushed forward by the map image -> points."""
    points = np.asarray(points, float)
    if fibres is None:
        F = cell_map_gradients(image.mesh, image.mesh.points, points)
        fibres = push_forward_fibres(fibres_per_point(image), F)
    mesh = image.mesh.copy()
    mesh.points = points.copy()
    mesh.source = f"{image.mesh.source or 'image'} (unloaded)"
    return LVGeometry(mesh, fibres, image.segments, image.directions, dict(image.info))


@dataclass
class BackwardUpdate:
    points: np.ndarray
    theta: float
    n_bad_full: int  # cells the full update would invert or collapse
    min_volume_ratio: float  # of the accepted update (w.r.t. the image)


def backward_displacement_update(image_mesh: TetMesh, X_current: np.ndarray, u_image: np.ndarray, *,
                                 min_volume_ratio: float = 0.05, max_shrinks: int = 12) -> BackwardUpdate:
    """X^{j+1} = X^0 - u^j, shrunk towards X^j while a cell's volume ratio to the image is <= the guard."""
    X0 = image_mesh.points
    target = X0 - np.asarray(u_image, float)
    vol0 = image_mesh.cell_volumes()

    def ratios(X):
        m = image_mesh.copy()
        m.points = X
        return m.cell_volumes() / vol0

    r = ratios(target)
    bad = int(np.sum(r <= min_volume_ratio))
    theta = 1.0
    X = target
    shrinks = 0
    while np.min(r) <= min_volume_ratio:
        shrinks += 1
        if shrinks > max_shrinks:
            raise SolverError(f"the backward-displacement update inverts {bad} tetrahedra even when shrunk to "
                              f"theta = {theta:.3g}; the fitted material is too soft for this mesh")
        theta *= 0.5
        X = X_current + theta * (target - X_current)
        r = ratios(X)
    return BackwardUpdate(X, theta, bad, float(np.min(r)))


# ------------------------------------------------------------------------------------------------ fixed parameters
@dataclass
class UnloadedGeometry:
    """The result of :func:`unload_geometry`.

    ``geometry`` is the stress-free reference (the image's cells, facet markers, AHA segments and (c, r, l)
    directions on the unloaded vertices; fibres per quadrature point, or the image's fibre array when
    ``fibres="carry"``).  ``rows`` has one entry per iteration: ``iteration``, ``reinflation_distance_mm``
    (max_v |X^j + u^j - X^0| before the update), ``reference_volume_mL`` (cavity of X^j), ``image_volume_mL``
    (cavity of the inflated X^j), ``theta`` (1, or the shrink of an update that would invert a cell),
    ``bad_cells_full_update``, ``newton_iterations``.
    """

    geometry: LVGeometry
    converged: bool
    rows: list[dict]
    wall_s: float

    @property
    def points(self) -> np.ndarray:
        """Unloaded vertex coordinates (n_vertices, 3), in the image mesh's vertex order."""
        return self.geometry.mesh.points

    @property
    def iterations(self) -> int:
        return len(self.rows)

    @property
    def reinflation_distance_mm(self) -> float:
        return float(self.rows[-1]["reinflation_distance_mm"])


def unload_geometry(image: LVGeometry, material: Mapping[str, float | np.ndarray], pressure: float, *,
                    law: str = "ho-ti", spring: float = DEFAULT_SPRING, distance_tol_mm: float = 5e-4,
                    max_iterations: int = 30, fibres: str = "push-forward", min_volume_ratio: float = 0.05,
                    max_shrinks: int = 12, max_pressure_step: float = 0.25, newton: NewtonOptions | None = None,
                    quadrature_degree: int = 2, checkpoint: Checkpoint | None = None,
                    prefix: str = "", start: np.ndarray | None = None) -> UnloadedGeometry:
    """The stress-free reference of ``image`` (imaged at cavity pressure ``pressure``, kPa) for a known material.

    Backward displacement (Bols et al. 2013, the geometry step of Algorithm 2 with the parameters fixed):
    inflate the current reference X^j to ``pressure`` with ``material`` (the law ``law`` -- ``ho-ti`` takes
    a, b, a_f, b_f; each a number or one value per vertex -- isochoric, follower pressure on the endocardium,
    u_z = 0 and springs ``spring`` kPa/mm on the base, as :func:`~.model.lv_mechanics`), get the vertex
    displacements u^j and set X^{j+1} = X^0 - u^j, until the re-inflated reference is within
    ``distance_tol_mm`` of the image (max over vertices).  Each inflation starts from the previous one's state
    (same topology), and falls back to a pressure continuation from zero.

    ``fibres``: ``push-forward`` (default) -- the image fibres mapped to the reference by F(-u), exact per cell
    (the reference geometry's fibres are then per quadrature point, (n_cells, n_quad, 3, 3)); ``carry`` -- the
    image's fibre array kept as it is, vertex by vertex (for data whose fibres were defined on the reference
    vertices and carried to the image unchanged).  An update that would invert or collapse a tetrahedron
    (volume ratio to the image <= ``min_volume_ratio``) is shrunk and logged.  With ``checkpoint``, every
    iteration is a unit ``<prefix>unload-geometry-<j>`` and a rerun resumes at the first unfinished one.
    ``start``: vertex coordinates of a first guess of the reference (e.g. the reference of nearby
    parameters; default the image itself).

    Raises :class:`~cardiac_nlp.errors.InputError` for a negative or non-finite pressure or an unknown fibre
    mode, :class:`~cardiac_nlp.errors.ConvergenceError` when an inflation fails, and
    :class:`~cardiac_nlp.errors.SolverError` when even a shrunk update inverts cells.  ``pressure = 0`` returns
    the image itself.
    """
    if not (np.isfinite(pressure) and pressure >= 0):
        raise InputError(f"the image pressure must be a number >= 0 kPa, got {pressure!r}", field="pressure")
    if fibres not in ("push-forward", "carry"):
        raise InputError(f"unknown fibre mode '{fibres}'", field="fibres", fix="use push-forward or carry")
    if not (np.isfinite(distance_tol_mm) and distance_tol_mm > 0):
        raise InputError(f"distance_tol_mm must be > 0, got {distance_tol_mm!r}", field="distance_tol_mm")
    t0 = time.perf_counter()
    newton = newton or NewtonOptions(atol=1e-10, rtol=1e-12)
    X0 = image.mesh.points
    X = X0.copy()
    if start is not None:
        start = np.asarray(start, float)
        if start.shape != X0.shape or not np.all(np.isfinite(start)):
            raise InputError(f"the starting reference must be finite vertex coordinates {X0.shape}", field="start")
        X = start.copy()
    rows: list[dict] = []
    w_prev = None
    converged = False
    for j in range(max_iterations):
        uid = f"{prefix}unload-geometry-{j:03d}"
        if checkpoint is not None and uid in checkpoint:
            rec = checkpoint.load(uid)
            rows.append(rec["row"])
            w_prev = None  # the state of a loaded iteration is not stored; the next inflation starts afresh
            if rec["row"]["converged"]:
                X = np.asarray(rec["points"], float)
                converged = True
                break
            X = np.asarray(rec["next_points"], float)
            continue
        geom = image if np.array_equal(X, X0) else (reference_geometry(image, X, image.fibres) if fibres == "carry"
                                                    else reference_geometry(image, X))
        pb = lv_mechanics(geom, material, law=law, spring=spring, quadrature_degree=quadrature_degree)
        cs = ContinuationSolver(pb, max_increment={"pressure:endo": max_pressure_step}, newton=newton)
        target = {"pressure:endo": np.array([float(pressure)])}
        res = None
        if w_prev is not None:
            try:
                res = cs.solve(target, w_prev, pb.with_inputs(target))
            except ConvergenceError:
                res = None
        if res is None:
            res = cs.solve(target, pb.zero_state(), pb.with_inputs({"pressure:endo": np.array([0.0])}))
        w_prev = res.w
        u = pb.space.vertex_displacement(res.w)
        vol = cavity_volume(pb)
        row = {"iteration": j, "reinflation_distance_mm": float(np.max(np.linalg.norm(X + u - X0, axis=1))),
               "reference_volume_mL": float(vol.value_ml(pb.zero_state())), "image_volume_mL": float(vol.value_ml(res.w)),
               "theta": 1.0, "bad_cells_full_update": 0, "newton_iterations": int(cs.stats["newton_iterations"]),
               "converged": False}
        rec: dict[str, Any] = {"points": X, "row": row}
        if row["reinflation_distance_mm"] < distance_tol_mm:
            row["converged"] = True
        else:
            upd = backward_displacement_update(image.mesh, X, u, min_volume_ratio=min_volume_ratio,
                                               max_shrinks=max_shrinks)
            if upd.theta < 1.0:
                log.warning("unloading iteration %d: the full backward-displacement update would invert or collapse "
                            "%d tetrahedra (volume ratio <= %g); shrunk to theta = %g", j, upd.n_bad_full,
                            min_volume_ratio, upd.theta)
            row["theta"], row["bad_cells_full_update"] = upd.theta, upd.n_bad_full
            rec["next_points"] = upd.points
        log.info("unloading iteration %d: re-inflation distance %.3g mm, reference cavity %.3f mL%s", j,
                 row["reinflation_distance_mm"], row["reference_volume_mL"], " (converged)" if row["converged"] else "")
        if checkpoint is not None:
            checkpoint.save(uid, rec)
        rows.append(row)
        if row["converged"]:
            converged = True
            break
        X = rec["next_points"]
    if not converged:
        log.warning("unloading stopped after %d iterations at a re-inflation distance of %.3g mm (tolerance %g mm)",
                    len(rows), rows[-1]["reinflation_distance_mm"], distance_tol_mm)
    if np.array_equal(X, X0):
        final = image
    else:
        final = reference_geometry(image, X, image.fibres) if fibres == "carry" else reference_geometry(image, X)
    return UnloadedGeometry(final, converged, rows, time.perf_counter() - t0)


# ------------------------------------------------------------------------------------------------ algorithm
@dataclass
class Truth:
    """Known answer of a synthetic case: the true reference vertices and parameters (constants or fields)."""

    points: np.ndarray
    material: Mapping[str, np.ndarray]


@dataclass
class UnloadingResult:
    rows: list[dict]
    geometry: LVGeometry  # final reference
    controls: np.ndarray
    fit: dict  # FitResult.to_dict() of the final fit
    converged: bool
    wall_s: float
    misfit: StiffnessMisfit | None = field(default=None, repr=False)  # None when loaded from a checkpoint

    @property
    def iterations(self) -> int:
        return len(self.rows) - 1


def _errors(geom: LVGeometry, material, truth: Truth | None, prefix: str = "") -> dict:
    """D_max (mm) of the reference to the true one and |errors| of constant parameters (Table 4.1)."""
    if truth is None:
        return {}
    out = {f"{prefix}D_max_mm": float(np.max(np.linalg.norm(geom.mesh.points - truth.points, axis=1)))}
    for n in PARAMETERS:
        est = np.atleast_1d(np.asarray(material[n], float))
        tru = np.atleast_1d(np.asarray(truth.material[n], float))
        if est.size == 1 and tru.size == 1:
            out[f"{prefix}eps_{n.replace('_', '')}"] = float(abs(est[0] - tru[0]))
    return out


def _iteration(j: int, image: LVGeometry, series: StrainSeries, settings: StiffnessSettings, points, fibres,
               start, previous_volume, options: UnloadingOptions | None, truth: Truth | None):
    """One unit of Algorithm 2 (``options`` None: a fit on ``points`` without an update)."""
    t0 = time.perf_counter()
    geom = reference_geometry(image, points, fibres)
    problem = settings.problem(geom, series)
    misfit = StiffnessMisfit(problem)
    m_start = problem.initial_controls(start) if start is None or isinstance(start, Mapping) else \
        problem.controls.clip(np.asarray(start, float))
    start_row = {}
    if j == 0:
        start_row = {"I_data_start": float(misfit.evaluate(m_start, gradient=False).report["I_data"]),
                     **_errors(geom, problem.material(m_start), truth, prefix="initial_")}
    fit = fit_stiffness(misfit, m_start, **settings.optimiser())
    m = fit.x
    material = problem.material(m)
    states = misfit.states
    u0 = problem.mechanics.space.vertex_displacement(states[0])
    reinflation = float(np.max(np.linalg.norm(points + u0 - image.mesh.points, axis=1)))
    volume = problem.reference_volume_mL()
    parts = fit.report
    row = {"iteration": j, "volume_mL": volume, "I_star": float(fit.objective), "I_data": parts.get("I_data"),
           "I_smooth": parts.get("I_smooth"), "optimizer_iterations": int(fit.iterations),
           "evaluations": int(fit.evaluations), "fit_success": bool(fit.success),
           **{f"{n}_mean": v for n, v in mean_parameters(geom, material).items()},
           "reinflation_distance_mm": reinflation, "theta": 1.0, "bad_cells_full_update": 0, **start_row}
    row.update(_errors(geom, material, truth))
    converged = options is None
    if options is not None and options.distance_tol_mm is not None and reinflation < options.distance_tol_mm:
        converged = True
    if options is not None and options.volume_tol_mL is not None and previous_volume is not None and \
            abs(volume - previous_volume) < options.volume_tol_mL:
        converged = True
    rec: dict[str, Any] = {"row": row, "controls": m, "converged": converged, "fit": fit.to_dict()}
    if not converged:
        upd = backward_displacement_update(image.mesh, points, u0, min_volume_ratio=options.min_volume_ratio,
                                           max_shrinks=options.max_shrinks)
        if upd.theta < 1.0:
            log.warning("unloading iteration %d: the full backward-displacement update would invert or collapse %d "
                        "tetrahedra (volume ratio <= %g); shrunk to theta = %g", j, upd.n_bad_full,
                        options.min_volume_ratio, upd.theta)
        rec["next_points"] = upd.points
        rec["next_fibres"] = reference_geometry(image, upd.points).fibres
        row["theta"] = upd.theta
        row["bad_cells_full_update"] = upd.n_bad_full
    row["wall_s"] = time.perf_counter() - t0
    log.info("%s %d: V = %.3f mL, I* = %.4g, %d optimiser iterations, re-inflation distance %.3g mm%s",
             "unloading iteration" if options is not None else "fit on the image mesh, iteration", j, volume,
             row["I_star"], row["optimizer_iterations"], reinflation, " (converged)" if converged else "")
    return rec, misfit


def fit_reference(image: LVGeometry, series: StrainSeries, settings: StiffnessSettings, start: Mapping | None = None,
                  *, truth: Truth | None = None) -> UnloadingResult:
    """A fit on the image mesh itself (no unloading; iteration 0 of Algorithm 2), as an UnloadingResult."""
    t0 = time.perf_counter()
    fibres = fibres_per_point(image)
    rec, misfit = _iteration(0, image, series, settings, image.mesh.points.copy(), fibres, start, None, None, truth)
    return UnloadingResult([rec["row"]], misfit.problem.geom, np.asarray(rec["controls"], float), rec["fit"], True,
                           time.perf_counter() - t0, misfit)


def unload(image: LVGeometry, series: StrainSeries, settings: StiffnessSettings, start: Mapping | None = None, *,
           options: UnloadingOptions | None = None, checkpoint: Checkpoint | None = None, prefix: str = "",
           truth: Truth | None = None) -> UnloadingResult:
    """Algorithm 2 from ``start`` (parameter values by name, or a control vector; default ``settings.values``)."""
    options = options or UnloadingOptions()
    t0 = time.perf_counter()
    points = image.mesh.points.copy()
    fibres = fibres_per_point(image)
    start_m: Any = start
    rows: list[dict] = []
    previous_volume = None
    misfit = None
    rec = None
    for j in range(options.max_iterations):
        uid = f"{prefix}unload-{j:03d}"
        if checkpoint is not None and uid in checkpoint:
            rec = checkpoint.load(uid)
            misfit = None
            log.info("unloading iteration %d: loaded from the checkpoint", j)
        else:
            rec, misfit = _iteration(j, image, series, settings, points, fibres, start_m, previous_volume,
                                           options, truth)
            rec["points"], rec["fibres"] = points, fibres
            if checkpoint is not None:
                checkpoint.save(uid, rec)
        rows.append(rec["row"])
        previous_volume = rec["row"]["volume_mL"]
        if rec["converged"] or j == options.max_iterations - 1:
            points, fibres = rec["points"], rec["fibres"]
            break
        points, fibres, start_m = rec["next_points"], rec["next_fibres"], np.asarray(rec["controls"], float)
    if not rec["converged"]:
        log.warning("Algorithm 2 stopped after %d iterations without meeting its tolerance", len(rows))
    final = reference_geometry(image, points, fibres)
    return UnloadingResult(rows, final, np.asarray(rec["controls"], float), rec["fit"], bool(rec["converged"]),
                           time.perf_counter() - t0, misfit)


__all__ = ["UnloadingOptions", "UnloadingResult", "Truth", "unload", "fit_reference", "unload_geometry",
           "UnloadedGeometry", "backward_displacement_update",
           "push_forward_fibres", "cell_map_gradients", "fibres_per_point", "reference_geometry"]
