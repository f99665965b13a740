"""Land et al. (2015) cardiac mechanics benchmark, Problem 1: bending of a beam by a follower pressure.

Geometry [0, 10] x [0, 1] x [0, 1] mm, fibres along x, incompressible transversely isotropic Guccione law
(C = 2 kPa, b_f = 8, b_t = 2, b_fs = 4; not isochoric: incompressibility is exact, through the pressure
multiplier), the face x = 0 clamped, and a follower pressure of 0.004 kPa on the bottom face z = 0.  The
residual's pressure term is + p int cof(F) N . v dS with the outward normal N, i.e. the traction is - p n: on
z = 0 (n = -e_z) it pushes the beam upwards, and the reference solutions put the material point
(10, 0.5, 1) at z ~ 4.1-4.2 mm.

Meshes are (10 k) x k x k boxes of 6 tetrahedra each (k = 1, 2, 3, 4 ...); the pressure is applied by load
continuation (:class:`~cardiac_nlp.mechanics.newton.ContinuationSolver`, halving on failure).

Problems 2 and 3 (the LV ellipsoid) are in :mod:`cardiac_nlp.benchmarks.land2015_ventricle`
(``run_problem2(**kw)``, ``run_problem3(**kw)``); :func:`run_land2015` dispatches to them.
"""
from __future__ import annotations

import logging
import time
from typing import Sequence

import numpy as np

from ..errors import InputError
from ..fem.basis import p2_values
from ..materials.constitutive import ConstitutiveModel
from ..materials.laws import get_law
from ..mechanics.boundary import DirichletBC, PressureBC
from ..mechanics.newton import ContinuationSolver, NewtonOptions
from ..mechanics.problem import MechanicsProblem
from ..mesh.box import box_mesh

log = logging.getLogger(__name__)

#: Land et al. 2015, Problem 1 material (kPa, 1)
GUCCIONE_PROBLEM1 = dict(C=2.0, b_f=8.0, b_t=2.0, b_fs=4.0)
BEAM_SIZE = (10.0, 1.0, 1.0)
PROBLEM1_POINT = (10.0, 0.5, 1.0)
PROBLEM1_PRESSURE = 0.004  # kPa


def evaluate_displacement(problem: MechanicsProblem, w: np.ndarray, point, tol: float = 1e-10) -> np.ndarray:
    """The P2 displacement u_h(X) at a reference point X (3,): exact nodal value when X is a P2 node."""
    X = np.asarray(point, float).reshape(3)
    space = problem.space
    u = space.split(w)[0]
    coords = space.p2.node_coords
    scale = max(float(np.ptp(coords, axis=0).max()), 1.0)
    d = np.linalg.norm(coords - X, axis=1)
    k = int(np.argmin(d))
    if d[k] <= tol * scale:
        return u[k].copy()
    mesh = problem.mesh
    P = mesh.points[mesh.cells]  # (nc, 4, 3)
    T = np.transpose(P[:, 1:, :] - P[:, :1, :], (0, 2, 1))
    xi = np.linalg.solve(T, (X - P[:, 0, :])[:, :, None])[:, :, 0]  # reference coordinates per cell
    lam = np.column_stack([1 - xi.sum(axis=1), xi])
    inside = np.flatnonzero(lam.min(axis=1) >= -1e-9)
    if inside.size == 0:
        raise InputError(f"point {X.tolist()} lies outside the mesh", field="point",
                         fix="give a point of the reference configuration")
    c = int(inside[0])
    N = p2_values(xi[c][None, :])[0]  # (10,)
    return N @ u[space.p2.cell_nodes[c]]


def problem1(refinement: int = 1, *, pressure: float = PROBLEM1_PRESSURE, quadrature_degree: int = 4):
    """The Problem 1 :class:`MechanicsProblem` on the (10 k) x k x k beam mesh (pressure input 'pressure:z0')."""
    k = int(refinement)
    if k < 1:
        raise InputError(f"refinement must be >= 1 (got {refinement})", field="refine", fix="e.g. --refine 1,2,3")
    mesh = box_mesh((10 * k, k, k), BEAM_SIZE)
    model = ConstitutiveModel(get_law("guccione"), isochoric=False)
    return MechanicsProblem(mesh, model, dict(GUCCIONE_PROBLEM1),
                            fibres=np.eye(3),  # f = e_x, s = e_y, n = e_z
                            dirichlet=[DirichletBC("x0", (0, 1, 2), 0.0, name="x0")],
                            pressure=[PressureBC("z0", 0.0, name="z0")],
                            quadrature_degree=quadrature_degree)


def run_problem1(refinement: int = 1, *, pressure: float = PROBLEM1_PRESSURE, increments: int = 4,
                 line_search: bool = True, linear_solver: str | None = None, quadrature_degree: int = 4) -> dict:
    """Solve Problem 1 on the (10 k) x k x k mesh, k = ``refinement``.

    For this slender beam the first Newton step of a load increment raises the residual norm about 30-fold and
    then converges quadratically: Newton's non-monotone watchdog takes that step (a monotone residual
    backtracking would crawl, about 27 damped iterations for the first quarter load), and the tangent
    predictor starts each later increment close to its solution, so the globalised solve takes as many
    iterations as plain Newton (``line_search=False``: 5 for the first quarter load, 3-4 for the others).
    Failed increments are halved by the continuation.

    Returns ``point`` (deformed position of the material point (10, 0.5, 1), mm), ``displacement`` there,
    ``deflection_z`` (= point z), ``dofs``, ``newton_iterations`` (total over the load increments), the mesh
    size and timing.
    """
    t0 = time.perf_counter()
    pb = problem1(refinement, pressure=pressure, quadrature_degree=quadrature_degree)
    solver = ContinuationSolver(pb, max_increment={"pressure:z0": pressure / max(int(increments), 1)},
                                newton=NewtonOptions(atol=1e-10, rtol=1e-11, max_iter=30, line_search=line_search,
                                                     linear_solver=linear_solver))
    res = solver.solve({"pressure:z0": [pressure]})
    u = evaluate_displacement(pb, res.w, PROBLEM1_POINT)
    point = np.asarray(PROBLEM1_POINT) + u
    k = int(refinement)
    return {
        "problem": 1, "refinement": k, "mesh": {"boxes": [10 * k, k, k], "cells": pb.mesh.n_cells,
                                               "vertices": pb.mesh.n_vertices, "hmax_mm": pb.mesh.hmax()},
        "dofs": pb.space.n_dofs, "point": point.tolist(), "displacement": u.tolist(),
        "deflection_z": float(point[2]), "newton_iterations": int(res.iterations),
        "load_steps": int(solver.stats["steps"]), "halvings": int(solver.stats["halvings"]),
        "residual_norm": float(res.residual_norm), "pressure_kPa": float(pressure),
        "seconds": time.perf_counter() - t0,
    }


def run_problem1_refinement(refinements: Sequence[int] = (1, 2, 3, 4), **kw) -> dict:
    """Problem 1 on several meshes: per-mesh results and the change of the deflection between meshes."""
    runs = [run_problem1(k, **kw) for k in refinements]
    z = [r["deflection_z"] for r in runs]
    return {"problem": 1, "refinements": [int(k) for k in refinements], "runs": runs, "deflection_z": z,
            "deflection_change": [z[i] - z[i - 1] for i in range(1, len(z))],
            "point": runs[-1]["point"], "dofs": runs[-1]["dofs"], "newton_iterations": runs[-1]["newton_iterations"]}


def run_land2015(problem: int = 1, refine: Sequence[int] | None = None, **kw) -> dict:
    """Dispatcher: Problem 1 here (one mesh, or a refinement study if ``refine`` lists several), Problems 2/3
    from :mod:`cardiac_nlp.benchmarks.land2015_ventricle` (``run_problem2/3(**kw)``; ``refine`` is passed on
    as ``refinement`` when given)."""
    problem = int(problem)
    if problem == 1:
        ks = list(refine) if refine else [1]
        if len(ks) == 1:
            return run_problem1(ks[0], **kw)
        return run_problem1_refinement(ks, **kw)
    if problem in (2, 3):
        from . import land2015_ventricle

        fn = land2015_ventricle.run_problem2 if problem == 2 else land2015_ventricle.run_problem3
        if refine:
            if len(refine) == 1:
                kw["refinement"] = refine[0]
            else:
                kw["refinement"] = list(refine)
        return fn(**kw)
    raise InputError(f"unknown Land 2015 problem {problem}", field="problem", fix="use 1, 2 or 3")
