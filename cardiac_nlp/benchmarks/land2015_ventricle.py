"""Land et al. (2015) cardiac mechanics benchmark, Problems 2 and 3: the truncated-ellipsoid left ventricle.

Geometry (:func:`~cardiac_nlp.geometry.ventricle.land2015_ventricle`): the wall between the endocardium
r_s = 7, r_l = 17 mm and the epicardium r_s = 10, r_l = 20 mm, x = (r_s sin u cos v, r_s sin u sin v, r_l cos u),
truncated by the base plane z = 5 mm; the base is clamped (u = 0 in all directions).  Material: the
incompressible Guccione law (P2-P1 Taylor-Hood, pressure multiplier).

* Problem 2 (passive inflation): isotropic C = 10 kPa, b_f = b_t = b_fs = 1, endocardial pressure 10 kPa.
* Problem 3 (inflation and active contraction): C = 2 kPa, b_f = 8, b_t = 2, b_fs = 4, fibres by the analytic
  rule f = n(dx/du) sin(alpha) + n(dx/dv) cos(alpha), alpha = 90 - 180 t degrees (evaluated at every quadrature
  point), active stress T_a = 60 kPa along f, endocardial pressure 15 kPa; pressure and T_a are continued
  together.

Reported (JSON-ready dict): ``endo_apex`` and ``epi_apex`` -- deformed positions of the material points
(0, 0, -17) and (0, 0, -20) (mesh vertices); ``cavity_volume_mm3`` (thesis eq. 3.13 with the base plane z = 5
as origin plane; exact for the P2 surface) and the reference volume; ``dofs``; ``newton_iterations`` (total
over the continuation); ``n_vertices``; timing.  Reference values (Land et al. 2015, spread over the
participating codes): Problem 2 endocardial apex z ~ -27.2 mm, Problem 3 z ~ -26.5 mm.

Measured (isochoric default, P2-P1, quadrature degree 4; levels of :data:`LAND_LEVELS`):

  level  vertices   dofs   P2 endo apex z  epi apex z  cavity mm^3 | P3 endo apex z  epi apex z  cavity mm^3
  0        134     2,411      -26.204        -27.466      9,897    |     -12.250       -17.121     1,844
  1        381     7,686      -26.329        -27.956     10,306    |     -12.081       -16.209     1,804
  2      1,012    21,697      -26.465        -28.134     10,525    |     -12.081       -15.686     1,798
  3      2,795    62,114      -26.540        -28.217     10,643    |     -12.191       -15.565     1,796

Problem 2 on the graded gmsh mesh (``mesher="gmsh"``, :data:`~cardiac_nlp.geometry.gmsh_ventricle.GMSH_LAND_LEVELS`,
``scripts/land_refinement.py``):

  level  size mm  vertices   dofs   P2 endo apex z  epi apex z  cavity mm^3
  0        3.0       394     7,375      -26.488        -28.071     10,455
  1        2.2       723    13,725      -26.567        -28.238     10,613
  2        1.6     1,640    32,867      -26.592        -28.254     10,660

With a fifth of the dofs (13,725) the gmsh mesh is nearer the fine-mesh limit than structured level 3 (62,114);
at 32,867 dofs it matches fenicsx-pulse on its gmsh mesh (36,367 dofs: -26.571 / -28.240 mm, 10,656 mm^3).
The structured mesh converges slowly because its cells stretch along the meridians away from the apex fan.

(reference cavity at rest 2,402 / 2,446 mm^3 on levels 1 / 2, analytic 2,492 mm^3).  Problem 2 converges
towards about -26.6 mm, 0.6 mm (2 %) above the quoted -27.2 mm.  Problem 3 gives -12.1 to -12.2 mm (the
endocardial apex sits on the axis where the analytic fibre rule is singular, so it converges erratically; the
epicardial apex converges monotonically; the non-isochoric law gives -12.06 on level 1): the contraction
*shortens* the ventricle, whereas the quoted -26.5 mm lies below even our passive inflation at 15 kPa
without active tension (-22.05 mm on level 0).  With S_active = T_a f0 x f0 (which can only shorten fibres) the quoted value is not reachable;
the reference or the definition it belongs to needs checking.

Formulation note (measured): with the *non-isochoric* energy
psi(C) = C/2 (exp(Q(C)) - 1) the discrete P2-P1 Problem 2 cannot be continued past 3.8 kPa (level 0),
2.3 kPa (level 1) or 1.9 kPa (level 1 with 4 element layers): Newton stagnates, with or without line search,
while J at the endocardial quadrature points falls to 0.3-0.4 and below: the exponential energy decreases
under volumetric compression, which the P1 multiplier only controls in the mean, and the J > 0 safeguard
then rejects the steps (Problem 3, with its softer C, converges either way).  The default is therefore the
isochoric variant psi(J^{-2/3} C) (thesis eq. 3.6), which has the same exact-incompressibility solution
(J = 1) and converges to the end load; pass ``isochoric=False`` for the literal law.
"""
from __future__ import annotations

import logging
import time
from typing import Sequence

import numpy as np

from ..errors import ConvergenceError, InputError
from ..fem.basis import p1_values
from ..fem.quadrature import tet_rule
from ..geometry.fibres import analytic_fibres
from ..geometry.ventricle import LAND_LEVELS, Ventricle, land2015_ventricle
from ..materials.constitutive import ConstitutiveModel
from ..materials.laws import get_law
from ..mechanics.boundary import DirichletBC, PressureBC
from ..mechanics.newton import ContinuationSolver, NewtonOptions
from ..mechanics.observations import CavityVolume
from ..mechanics.problem import MechanicsProblem

log = logging.getLogger(__name__)

PROBLEM2 = {"C": 10.0, "b_f": 1.0, "b_t": 1.0, "b_fs": 1.0}
PROBLEM3 = {"C": 2.0, "b_f": 8.0, "b_t": 2.0, "b_fs": 4.0}
REFERENCE = {2: {"endo_apex_z": -27.2}, 3: {"endo_apex_z": -26.5}}


def _quadrature_points(mesh, degree: int) -> np.ndarray:
    xi, _ = tet_rule(degree)
    return np.einsum("qa,cak->cqk", p1_values(xi), mesh.points[mesh.cells])


MESHERS = ("structured", "gmsh")


def land_ventricle(refinement: int = 0, mesher: str = "structured") -> Ventricle:
    """The benchmark ellipsoid at a refinement level: the structured mesh (:data:`LAND_LEVELS`) or the graded
    gmsh mesh (:data:`~cardiac_nlp.geometry.gmsh_ventricle.GMSH_LAND_LEVELS`)."""
    if mesher == "structured":
        return land2015_ventricle(refinement)
    if mesher == "gmsh":
        from ..geometry.gmsh_ventricle import gmsh_land2015_ventricle
        return gmsh_land2015_ventricle(refinement)
    raise InputError(f"unknown mesher '{mesher}'", field="mesher", fix=f"choose one of {', '.join(MESHERS)}")


def build_problem(problem: int, refinement: int = 0, *, isochoric: bool = True, quadrature_degree: int = 4,
                  ventricle: Ventricle | None = None, mesher: str = "structured") -> tuple[MechanicsProblem, Ventricle]:
    """The MechanicsProblem of Land Problem 2 or 3 at zero load, and its ventricle."""
    lv = ventricle or land_ventricle(refinement, mesher)
    mesh = lv.mesh
    bcs = dict(dirichlet=[DirichletBC("base", (0, 1, 2), 0.0, name="base")],
               pressure=[PressureBC("endo", 0.0, name="endo")])
    if problem == 2:
        model = ConstitutiveModel(get_law("guccione"), isochoric=isochoric)
        pb = MechanicsProblem(mesh, model, dict(PROBLEM2), quadrature_degree=quadrature_degree, **bcs)
    elif problem == 3:
        model = ConstitutiveModel(get_law("guccione"), isochoric=isochoric, active_stress=True)
        nc = mesh.n_cells
        pts = _quadrature_points(mesh, quadrature_degree)
        fib = analytic_fibres(pts.reshape(-1, 3), lv.geometry).reshape(nc, pts.shape[1], 3, 3)
        pb = MechanicsProblem(mesh, model, dict(PROBLEM3, Ta=0.0), fibres=fib,
                              quadrature_degree=quadrature_degree, **bcs)
    else:
        raise ValueError("problem must be 2 or 3")
    return pb, lv


def _run(problem: int, refinement: int, target: dict, max_increment: dict, *, isochoric: bool,
         quadrature_degree: int, linear_solver: str | None, line_search: bool, output: str | None,
         mesher: str = "structured") -> dict:
    t0 = time.perf_counter()
    pb, lv = build_problem(problem, refinement, isochoric=isochoric, quadrature_degree=quadrature_degree,
                           mesher=mesher)
    t_setup = time.perf_counter() - t0
    solver = ContinuationSolver(pb, max_increment=max_increment,
                                newton=NewtonOptions(atol=1e-8, rtol=1e-10, max_iter=30, line_search=line_search,
                                                     linear_solver=linear_solver))
    converged = True
    try:
        res = solver.solve(target)
        w = res.w
        err = None
    except ConvergenceError as exc:
        converged = False
        w = None
        err = str(exc)
    mesh = lv.mesh
    out = {
        "problem": problem, "refinement": int(refinement), "mesher": mesher, "isochoric": bool(isochoric),
        "n_vertices": mesh.n_vertices, "n_cells": mesh.n_cells, "dofs": pb.space.n_dofs,
        "mesh": dict(lv.resolution, hmax_mm=mesh.hmax()),
        "loads": {k: float(np.ravel(v)[0]) for k, v in target.items()},
        "converged": converged, "newton_iterations": int(solver.stats["newton_iterations"]),
        "load_steps": int(solver.stats["steps"]), "halvings": int(solver.stats["halvings"]),
        "reference": REFERENCE[problem],
        "reference_cavity_volume_mm3": CavityVolume(pb, "endo", base_point=(0, 0, lv.geometry.base_z))
        .value(pb.zero_state()),
        "analytic_cavity_volume_mm3": lv.geometry.cavity_volume(),
    }
    if converged:
        u = pb.space.split(w)[0]
        endo = mesh.points[lv.endo_apex_vertex] + u[lv.endo_apex_vertex]
        epi = mesh.points[lv.epi_apex_vertex] + u[lv.epi_apex_vertex]
        vol = CavityVolume(pb, "endo", base_point=(0, 0, lv.geometry.base_z)).value(w)
        out.update({"endo_apex": endo.tolist(), "epi_apex": epi.tolist(), "cavity_volume_mm3": vol,
                    "cavity_volume_ml": vol / 1000.0, "residual_norm": float(res.residual_norm),
                    "min_jacobian": pb.min_jacobian(w),
                    "endo_apex_z_error_vs_reference": float(endo[2] - REFERENCE[problem]["endo_apex_z"])})
        if output:
            from ..mesh.io import write_fields
            fields = {"w": w}
            if problem == 3:
                fields["fibres"] = analytic_fibres(mesh.points, lv.geometry)
            write_fields(output, mesh, fields)
            out["output"] = str(output)
    else:
        out.update({"endo_apex": None, "epi_apex": None, "cavity_volume_mm3": None, "error": err})
    out["setup_seconds"] = t_setup
    out["seconds"] = time.perf_counter() - t0
    log.info("Land problem %d level %d: %s", problem, refinement,
             {k: out[k] for k in ("dofs", "endo_apex", "newton_iterations", "seconds")})
    return out


def _study(fn, levels: Sequence[int], **kw) -> dict:
    runs = [fn(int(k), **kw) for k in levels]
    z = [r["endo_apex"][2] if r["endo_apex"] else None for r in runs]
    ze = [r["epi_apex"][2] if r["epi_apex"] else None for r in runs]
    vols = [r["cavity_volume_mm3"] for r in runs]
    last = runs[-1]
    return {"problem": last["problem"], "refinements": [int(k) for k in levels], "runs": runs,
            "endo_apex_z": z, "epi_apex_z": ze, "cavity_volume_mm3_per_level": vols,
            "dofs_per_level": [r["dofs"] for r in runs],
            "endo_apex_z_change": [None if None in (z[i], z[i - 1]) else z[i] - z[i - 1] for i in range(1, len(z))],
            "endo_apex": last["endo_apex"], "epi_apex": last["epi_apex"],
            "cavity_volume_mm3": last["cavity_volume_mm3"], "dofs": last["dofs"],
            "newton_iterations": last["newton_iterations"], "n_vertices": last["n_vertices"],
            "reference": last["reference"]}


def run_problem2(refinement: int | Sequence[int] = 0, *, pressure: float = 10.0, pressure_increment: float = 1.0,
                 isochoric: bool = True, quadrature_degree: int = 4, linear_solver: str | None = None,
                 line_search: bool = True, output: str | None = None, mesher: str = "structured") -> dict:
    """Problem 2 (passive inflation to ``pressure`` kPa) at refinement level(s) 0..3 (:data:`LAND_LEVELS`, or
    the gmsh levels with ``mesher="gmsh"``).

    A list of levels gives a refinement study: per-level ``runs`` and the apex positions per level.
    """
    if not np.isscalar(refinement):
        return _study(run_problem2, list(refinement), pressure=pressure, pressure_increment=pressure_increment,
                      isochoric=isochoric, quadrature_degree=quadrature_degree, linear_solver=linear_solver,
                      line_search=line_search, output=None, mesher=mesher)
    return _run(2, int(refinement), {"pressure:endo": [pressure]}, {"pressure:endo": pressure_increment},
                isochoric=isochoric, quadrature_degree=quadrature_degree, linear_solver=linear_solver,
                line_search=line_search, output=output, mesher=mesher)


def run_problem3(refinement: int | Sequence[int] = 0, *, pressure: float = 15.0, Ta: float = 60.0,
                 increments: int = 15, isochoric: bool = True, quadrature_degree: int = 4,
                 linear_solver: str | None = None, line_search: bool = True, output: str | None = None,
                 mesher: str = "structured") -> dict:
    """Problem 3 (pressure ``pressure`` kPa and active stress ``Ta`` kPa, continued together in ``increments``
    equal steps, halved on failure) at refinement level(s) 0..3 of the structured or the gmsh mesh."""
    if not np.isscalar(refinement):
        return _study(run_problem3, list(refinement), pressure=pressure, Ta=Ta, increments=increments,
                      isochoric=isochoric, quadrature_degree=quadrature_degree, linear_solver=linear_solver,
                      line_search=line_search, output=None, mesher=mesher)
    n = max(int(increments), 1)
    return _run(3, int(refinement), {"pressure:endo": [pressure], "Ta": [Ta]},
                {"pressure:endo": pressure / n, "Ta": Ta / n}, isochoric=isochoric,
                quadrature_degree=quadrature_degree, linear_solver=linear_solver, line_search=line_search,
                output=output, mesher=mesher)


__all__ = ["run_problem2", "run_problem3", "build_problem", "land_ventricle", "LAND_LEVELS", "MESHERS",
           "REFERENCE"]
