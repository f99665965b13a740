#!/usr/bin/env python
"""DOLFINx worker of ``scripts/bench_forward.py``: the same shear-cube problem solved with DOLFINx + PETSc SNES.

Runs in its own Python 3.12 virtual environment (DOLFINx is not a dependency of cardiac-nlp):

    python3.12 -m venv ~/.venvs/dolfinx
    ~/.venvs/dolfinx/bin/pip install mpi4py dolfinx-solver-real

``bench_forward.py`` writes the mesh (vertices, tetrahedra), the quadrature rule, the law and its parameters to
an ``.npz`` file and runs ``DOLFINX_PYTHON bench_forward_dolfinx.py CASE.npz OUT.json``.  This script builds
the Taylor-Hood P2-P1 mixed space on that mesh, the residual

    R_u = int (dpsi/dF + p J F^-T) : grad v dX,   R_p = int (J - 1) q dX

with the same strain energy written in UFL (neo-Hookean mu/2 (I1 - 3), or the isochoric Holzapfel-Ogden law
on Cbar = J^-2/3 C with the fibre/sheet switch I4 >= 1 on Cbar as in cardiac-nlp -- or on C with
``switch = "C"``), the same custom quadrature rule, x = 0 clamped and x = 3 shifted by (0, shift, 0), and
solves it with SNES newtonls (backtracking line search ``bt``, the setup DOLFINx documents as robust) and an
LU (or LDL^T: ``cholesky``) factorisation by MUMPS, one process, one thread; ``lu-lagK`` / ``cholesky-lagK``
refactorise every K-th Newton iteration only (``snes_lag_preconditioner``) and solve the others by GMRES
preconditioned with the last factorisation to 1e-13 (the counterpart of cardiac-nlp's lagged factorisation).  Times come from PETSc's event
log: assembly (residual + Jacobian evaluations), numeric factorisation, symbolic factorisation, solves.
"""
from __future__ import annotations

import json
import sys
import time

from mpi4py import MPI  # noqa: F401  (initialise MPI before DOLFINx)

import basix
import basix.ufl
import numpy as np
import ufl
from dolfinx import fem
from dolfinx import mesh as dmesh
from dolfinx.fem import petsc as fpetsc
from petsc4py import PETSc


def build(case):
    pts, cells = case["points"], case["cells"].astype(np.int64)
    coord = ufl.Mesh(basix.ufl.element("Lagrange", "tetrahedron", 1, shape=(3,)))
    domain = dmesh.create_mesh(MPI.COMM_SELF, cells, coord, pts)
    P2 = basix.ufl.element("Lagrange", "tetrahedron", 2, shape=(3,))
    P1 = basix.ufl.element("Lagrange", "tetrahedron", 1)
    W = fem.functionspace(domain, basix.ufl.mixed_element([P2, P1]))
    w = fem.Function(W)
    u, p = ufl.split(w)
    v, q = ufl.TestFunctions(W)
    d = 3
    I = ufl.Identity(d)
    F = ufl.variable(I + ufl.grad(u))
    J = ufl.det(F)
    params = {k: float(v) for k, v in zip(case["param_names"], case["param_values"])}
    law = str(case["law"])
    if law == "neo-hookean":
        psi = params["mu"] / 2 * (ufl.tr(F.T * F) - 3)
    else:
        f0 = ufl.as_vector([1.0, 0.0, 0.0])
        s0 = ufl.as_vector([0.0, 1.0, 0.0])
        C = F.T * F
        Cbar = J ** (-2.0 / 3.0) * C
        I1 = ufl.tr(Cbar)
        I4f, I4s, I8fs = ufl.inner(f0, Cbar * f0), ufl.inner(s0, Cbar * s0), ufl.inner(f0, Cbar * s0)
        switch = str(case["switch"])
        I4f_sw = I4f if switch == "Cbar" else ufl.inner(f0, C * f0)
        I4s_sw = I4s if switch == "Cbar" else ufl.inner(s0, C * s0)

        def term(a, b, x):
            return a / (2 * b) * (ufl.exp(b * x) - 1)

        psi = (term(params["a"], params["b"], I1 - 3)
               + ufl.conditional(ufl.ge(I4f_sw, 1.0), term(params["a_f"], params["b_f"], (I4f - 1) ** 2), 0.0)
               + ufl.conditional(ufl.ge(I4s_sw, 1.0), term(params["a_s"], params["b_s"], (I4s - 1) ** 2), 0.0)
               + term(params["a_fs"], params["b_fs"], I8fs ** 2))
    P = ufl.diff(psi, F) + p * J * ufl.inv(F).T
    md = {"quadrature_rule": "custom", "quadrature_points": case["quad_points"],
          "quadrature_weights": case["quad_weights"], "quadrature_degree": int(case["quad_degree"])}
    dx = ufl.Measure("dx", domain=domain, metadata=md)
    R = ufl.inner(P, ufl.grad(v)) * dx + (J - 1) * q * dx
    size, shift = float(case["size"]), float(case["shift"])
    fdim = 2
    V0, _ = W.sub(0).collapse()
    left = dmesh.locate_entities_boundary(domain, fdim, lambda x: np.isclose(x[0], 0.0))
    right = dmesh.locate_entities_boundary(domain, fdim, lambda x: np.isclose(x[0], size))
    zero, moved = fem.Function(V0), fem.Function(V0)
    moved.interpolate(lambda x: np.vstack([0 * x[0], shift + 0 * x[0], 0 * x[0]]))
    bcs = [fem.dirichletbc(zero, fem.locate_dofs_topological((W.sub(0), V0), fdim, left), W.sub(0)),
           fem.dirichletbc(moved, fem.locate_dofs_topological((W.sub(0), V0), fdim, right), W.sub(0))]
    return domain, W, w, R, bcs


def run(case, factor: str) -> dict:
    t0 = time.perf_counter()
    domain, W, w, R, bcs = build(case)
    kind, _, lag = factor.partition("-lag")
    opts = {"snes_type": "newtonls", "snes_linesearch_type": "bt", "snes_atol": float(case["atol"]),
            "snes_rtol": float(case["rtol"]), "snes_stol": 0.0, "snes_max_it": int(case["max_iter"]),
            "ksp_type": "preonly", "pc_type": kind, "pc_factor_mat_solver_type": "mumps"}
    if lag:  # refactorise every lag-th iteration, GMRES with the last factorisation in between
        opts.update({"ksp_type": "gmres", "ksp_rtol": 1e-13, "ksp_atol": 0.0, "ksp_max_it": 60,
                     "ksp_gmres_restart": 60, "snes_lag_preconditioner": int(lag)})
    prefix = f"bench_{factor}_"
    problem = fpetsc.NonlinearProblem(R, w, bcs=bcs, petsc_options=opts, petsc_options_prefix=prefix)
    if kind == "cholesky":
        problem.A.setOption(PETSc.Mat.Option.SYMMETRIC, True)
    setup = time.perf_counter() - t0
    events = ["SNESFunctionEval", "SNESJacobianEval", "MatLUFactorNum", "MatLUFactorSym", "MatCholFctrNum",
              "MatCholFctrSym", "MatSolve", "SNESLineSearch"]
    before = {e: PETSc.Log.Event(e).getPerfInfo() for e in events}
    t1, c1 = time.perf_counter(), time.process_time()
    problem.solve()
    total, cpu = time.perf_counter() - t1, time.process_time() - c1
    snes = problem.solver
    its = int(snes.getIterationNumber())
    reason = int(snes.getConvergedReason())
    perf = {}
    for e in events:
        a, b = before[e], PETSc.Log.Event(e).getPerfInfo()
        perf[e] = {"time": b["time"] - a["time"], "count": int(b["count"] - a["count"])}
    fac_num = perf["MatLUFactorNum"]["time"] + perf["MatCholFctrNum"]["time"]
    n_fac = perf["MatLUFactorNum"]["count"] + perf["MatCholFctrNum"]["count"]
    fac_sym = perf["MatLUFactorSym"]["time"] + perf["MatCholFctrSym"]["time"]
    asm = perf["SNESFunctionEval"]["time"] + perf["SNESJacobianEval"]["time"]
    # displacement at the probe vertex
    V0, dofmap = W.sub(0).collapse()
    xdofs = V0.tabulate_dof_coordinates()
    k = int(np.argmin(np.linalg.norm(xdofs - np.asarray(case["probe"]), axis=1)))
    uvals = w.x.array[dofmap].reshape(-1, 3)
    label = f"mumps {'LDL^T' if kind == 'cholesky' else 'LU'}" + (f", refactorised every {lag} iterations, GMRES "
                                                                   "between" if lag else "")
    return {"code": "dolfinx", "factorization": label,
            "variant": ("LDLt" if kind == "cholesky" else "LU") + (f"-lag{lag}" if lag else ""),
            "dofs": int(W.dofmap.index_map.size_global * W.dofmap.index_map_bs), "converged": reason > 0,
            "snes_reason": reason, "iterations": its, "setup_s": setup, "solve_s": total,
            "per_iteration_s": total / max(its, 1), "solve_cpu_s": cpu, "per_iteration_cpu_s": cpu / max(its, 1),
            "assembly_s": asm / max(perf["SNESJacobianEval"]["count"], 1),
            "residual_evaluations": perf["SNESFunctionEval"]["count"],
            "jacobian_evaluations": perf["SNESJacobianEval"]["count"],
            "factor_s": fac_num / max(n_fac, 1), "analysis_s": fac_sym,
            "solve_each_s": perf["MatSolve"]["time"] / max(perf["MatSolve"]["count"], 1),
            "u_probe": uvals[k].tolist(), "probe_distance": float(np.linalg.norm(xdofs[k] - case["probe"])),
            "events": perf}


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    case = dict(np.load(argv[0], allow_pickle=False))
    PETSc.Log.begin()
    factors = [str(f) for f in case["factors"]]
    out = {"dolfinx_version": __import__("dolfinx").__version__, "petsc": ".".join(map(str, PETSc.Sys.getVersion())),
           "runs": {f: run(case, f) for f in factors}}
    with open(argv[1], "w") as fh:
        json.dump(out, fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
