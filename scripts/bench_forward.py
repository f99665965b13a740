#!/usr/bin/env python
"""Forward-solver performance on the thesis shear cube: cardiac-nlp against DOLFINx (and scikit-fem).

Problem: cube [0, 3]^3 mm, N x N x N boxes of 6 tetrahedra, Taylor-Hood P2-P1, fibres x, sheets y: face x0
clamped, face x1 shifted by 0.3 mm along y, the other faces free; the isochoric Holzapfel-Ogden law (HO2009
parameters) and, for an exact comparison, neo-Hookean mu = 1 kPa; quadrature degree 4 (the same 14-point rule
in both codes); one thread.

Ours (cardiac_nlp): one Newton solve from the unloaded state (no continuation), its iterations and time per
iteration, and -- timed separately at the solution, best of ``--repeat`` -- the assembly of one iteration
(point state, material kernels, residual and tangent into the fixed pattern), the PARDISO numeric
refactorisation (symbolic analysis reused; in the precision Newton uses -- single with refined solves for
these symmetric tangents -- and, in the JSON, in double), the solve (refinement included), and ``overhead`` =
time per iteration / (assembly + refactorisation).  ``ovhRun`` is the same ratio with the floor timed inside the Newton solve itself (its mean
evaluation, tangent assembly and factorisation, ``NewtonResult.seconds``): insensitive to load that changes
between the solve and the separate timings; its remainder is the solves, the extra evaluations (line search,
final residual), a failed GMRES attempt and bookkeeping.

DOLFINx (``--dolfinx-python``, default ``$DOLFINX_PYTHON`` or ``~/.venvs/dolfinx/bin/python``): the same mesh,
law, boundary conditions and quadrature rule in UFL, solved by PETSc SNES (newtonls, bt line search) with
MUMPS LU and LDL^T (``scripts/bench_forward_dolfinx.py`` runs in that interpreter; it says how to make the
environment).  Per iteration time, assembly (residual + Jacobian evaluations per Jacobian), numeric
factorisation, iterations and the displacement at the shared vertex (1.5, 0, 3); the faster of the two MUMPS
variants is the reference of the ratio ``ours / DOLFINx``.  Skipped with a message where that interpreter or
DOLFINx is missing.

scikit-fem (``--skfem-max-n``): plain Newton with SuperLU on the neo-Hookean problem written with skfem forms.

    python scripts/bench_forward.py                      # N = 4, 8, 12
    python scripts/bench_forward.py --n 4,8 --json /tmp/bench.json
    python scripts/bench_forward.py --no-dolfinx --skfem-max-n 8
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from cardiac_nlp.materials import ConstitutiveModel, get_law  # noqa: E402
from cardiac_nlp.mechanics import linear_solver as ls  # noqa: E402
from cardiac_nlp.mechanics.boundary import DirichletBC  # noqa: E402
from cardiac_nlp.mechanics.newton import NewtonOptions, newton_solve, resolved_factorization  # noqa: E402
from cardiac_nlp.mechanics.problem import MechanicsProblem  # noqa: E402
from cardiac_nlp.mesh import box_mesh  # noqa: E402

HO2009 = dict(a=0.059, b=8.023, a_f=18.472, b_f=16.026, a_s=2.481, b_s=11.120, a_fs=0.216, b_fs=11.436)
SIZE = 3.0
SHIFT = 0.3
MU = 1.0
PROBE = (SIZE / 2, 0.0, SIZE)  # a vertex for even N: displacement compared between the codes


def _best(fn, repeat: int, clock=time.perf_counter) -> tuple[float, object]:
    best, out = float("inf"), None
    for _ in range(max(repeat, 1)):
        t0 = clock()
        out = fn()
        best = min(best, clock() - t0)
    return best, out


# ------------------------------------------------------------------------------------------------ MUMPS
def _mumps_factorize():
    """A callable A -> solve(b) using a MUMPS binding if one is importable (python-mumps or mumpspy), else None."""
    try:
        import mumps  # python-mumps

        def factor(A):
            ctx = mumps.Context()
            ctx.factor(sp.csr_matrix(A))
            return ctx.solve
        return "python-mumps", factor
    except Exception:
        pass
    try:
        import mumpspy

        def factor(A):
            solver = mumpspy.MumpsSolver(system="real")
            A = sp.coo_matrix(A)
            solver.set_mtx_centralized(A)
            solver._mumps_call(job=4)  # analysis + factorisation
            return lambda b: solver.solve(b)
        return "mumpspy", factor
    except Exception:
        return None, None


# ------------------------------------------------------------------------------------------------ ours
def ours_problem(n: int, law: str):
    mesh = box_mesh(n, (SIZE, SIZE, SIZE))
    if law == "ho":
        model, fields = ConstitutiveModel(get_law("ho"), isochoric=True), dict(HO2009)
    else:
        model, fields = ConstitutiveModel(get_law("neo-hookean")), {"mu": MU}
    return MechanicsProblem(mesh, model, fields, fibres=np.eye(3),
                            dirichlet=[DirichletBC("x0", (0, 1, 2), 0.0, name="x0"),
                                       DirichletBC("x1", (0, 1, 2), (0.0, SHIFT, 0.0), name="x1")])


def bench_ours(n: int, law: str = "ho", backends=("pardiso", "superlu"), repeat: int = 2,
               newton_backends=None) -> dict:
    """Time one forward problem.  ``newton_backends``: linear solvers used for full Newton solves (default:
    all of ``backends``); every backend in ``backends`` is timed on one factorisation of the tangent."""
    t0 = time.perf_counter()
    pb = ours_problem(n, law)
    setup = time.perf_counter() - t0
    out = {"code": "cardiac_nlp", "law": "ho-iso" if law == "ho" else "neo-hookean", "n": n,
           "dofs": pb.space.n_dofs, "free_dofs": pb.n_free, "setup_s": setup}
    newton = {}
    w_sol = None
    target_x1 = pb.inputs["dirichlet:x1"].copy()
    start_x1 = np.zeros_like(target_x1)
    for method in (backends if newton_backends is None else newton_backends):
        if not ls.available(method):
            continue
        opts = NewtonOptions(linear_solver=method, max_iter=50)
        pb.inputs = pb.with_inputs({"dirichlet:x1": start_x1})
        t0, c0 = time.perf_counter(), time.process_time()
        res = newton_solve(pb, pb.zero_state(), pb.with_inputs({"dirichlet:x1": target_x1}), options=opts)
        dt, dc = time.perf_counter() - t0, time.process_time() - c0
        newton[method] = {"converged": bool(res.converged), "iterations": res.iterations, "seconds": dt,
                          "per_iteration_s": dt / max(res.iterations, 1), "cpu_s": dc,
                          "per_iteration_cpu_s": dc / max(res.iterations, 1), "evaluations": res.evaluations,
                          "damping": res.damping, "strategy": "one Newton solve from the unloaded state",
                          "phase_seconds": res.seconds, "factorizations": res.factorizations}
        sec = res.seconds
        if res.iterations and res.factorizations and res.evaluations:
            # the same floor from inside this solve: one evaluation, one tangent, one factorisation (the first
            # one's symbolic analysis included) per iteration; everything else is overhead
            floor_run = (sec["evaluation"] / res.evaluations + sec["tangent"] / res.iterations
                         + sec["factorization"] / res.factorizations)
            newton[method]["assembly_plus_factor_in_run_s"] = floor_run
            newton[method]["overhead_in_run"] = newton[method]["per_iteration_s"] / floor_run
        w_sol = res.w
    pb.inputs = pb.with_inputs({"dirichlet:x1": target_x1})
    out["newton"] = newton
    from cardiac_nlp.benchmarks.land2015 import evaluate_displacement
    out["u_probe"] = evaluate_displacement(pb, w_sol, PROBE).tolist()
    # one iteration's assembly at the solution: point state, kernels, residual and tangent matrix
    out["assembly_s"], K = _best(lambda: pb.evaluate(w_sol).tangent(), repeat)
    out["assembly_cpu_s"], _ = _best(lambda: pb.evaluate(w_sol).tangent(), repeat, time.process_time)
    R = pb.residual(w_sol)
    out["residual_s"], _ = _best(lambda: pb.residual(w_sol), repeat)
    fact = {}
    for method in backends:
        if not ls.available(method):
            continue
        if method == "pardiso":
            # at the precision Newton factorises in (single for the symmetric tangents), and in double
            prec = resolved_factorization(pb, NewtonOptions()).precision
            ls.PardisoFactorization._handles.clear()
            t0 = time.perf_counter()
            f = ls.factorize(K, "pardiso", symmetric=pb.symmetric_tangent, precision=prec)
            first = time.perf_counter() - t0
            refac, f = _best(lambda: ls.factorize(K, "pardiso", symmetric=pb.symmetric_tangent, precision=prec),
                             repeat)
            refac_cpu, f = _best(lambda: ls.factorize(K, "pardiso", symmetric=pb.symmetric_tangent,
                                                      precision=prec), repeat, time.process_time)
            solve, _ = _best(lambda: f.solve(R), repeat)
            fact["pardiso"] = {"analysis+factor_s": first, "factor_s": refac, "factor_cpu_s": refac_cpu,
                               "solve_s": solve, "precision": prec,
                               "mtype": "symmetric indefinite" if pb.symmetric_tangent else "non-symmetric"}
            if prec != "double":
                fact["pardiso"]["factor_double_s"], _ = _best(
                    lambda: ls.factorize(K, "pardiso", symmetric=pb.symmetric_tangent), repeat)
        else:
            tf, f = _best(lambda: ls.factorize(K, method), repeat)
            solve, _ = _best(lambda: f.solve(R), repeat)
            fact[method] = {"factor_s": tf, "solve_s": solve}
    name, mumps_factor = _mumps_factorize()
    if mumps_factor is not None:
        try:
            tf, solve_fn = _best(lambda: mumps_factor(K), repeat)
            x = solve_fn(R)
            fact[name] = {"factor_s": tf, "residual": float(np.linalg.norm(K @ x - R) / np.linalg.norm(R))}
        except Exception as exc:  # pragma: no cover - optional backend
            fact[name] = {"error": str(exc)}
    out["factorization"] = fact
    main_method = "pardiso" if "pardiso" in newton else next(iter(newton), None)
    if main_method and main_method in fact:
        nw = newton[main_method]
        floor = out["assembly_s"] + fact[main_method]["factor_s"]
        out["assembly_plus_refactor_s"] = floor
        out["overhead"] = nw["per_iteration_s"] / floor
        if "factor_cpu_s" in fact[main_method]:  # the same ratio in CPU time: insensitive to other load
            floor_cpu = out["assembly_cpu_s"] + fact[main_method]["factor_cpu_s"]
            out["assembly_plus_refactor_cpu_s"] = floor_cpu
            out["overhead_cpu"] = nw["per_iteration_cpu_s"] / floor_cpu
    return out


# ------------------------------------------------------------------------------------------------ DOLFINx
def default_dolfinx_python() -> str:
    return os.environ.get("DOLFINX_PYTHON", str(Path.home() / ".venvs" / "dolfinx" / "bin" / "python"))


def bench_dolfinx(n: int, law: str, python: str, factors=("lu", "cholesky"), timeout: float = 3600,
                  switch: str = "Cbar") -> dict:
    """The same problem in DOLFINx, run by ``python`` (a Python with dolfinx); {"skipped": reason} if absent."""
    import subprocess
    import tempfile

    from cardiac_nlp.fem.quadrature import tet_rule

    if not Path(python).exists():
        return {"skipped": f"no DOLFINx interpreter at {python} (see scripts/bench_forward_dolfinx.py for how to "
                           "make one; set --dolfinx-python or $DOLFINX_PYTHON)"}
    mesh = box_mesh(n, (SIZE, SIZE, SIZE))
    xi, wq = tet_rule(4)
    params = dict(HO2009) if law == "ho" else {"mu": MU}
    worker = Path(__file__).with_name("bench_forward_dolfinx.py")
    with tempfile.TemporaryDirectory() as tmp:
        case, out = Path(tmp) / "case.npz", Path(tmp) / "out.json"
        np.savez(case, points=mesh.points, cells=mesh.cells, quad_points=xi, quad_weights=wq, quad_degree=4,
                 law="ho" if law == "ho" else "neo-hookean", param_names=list(params),
                 param_values=list(params.values()), size=SIZE, shift=SHIFT, probe=list(PROBE), atol=1e-10,
                 rtol=1e-11, max_iter=50, switch=switch, factors=list(factors))
        env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1")
        proc = subprocess.run([python, str(worker), str(case), str(out)], capture_output=True, text=True,
                              env=env, timeout=timeout)
        if proc.returncode != 0:
            tail = (proc.stderr or proc.stdout).strip().splitlines()[-1:] or ["(no output)"]
            return {"skipped": f"DOLFINx run failed: {tail[0]}"}
        res = json.loads(out.read_text())
    runs = res["runs"]
    best = min(runs, key=lambda k: runs[k]["per_iteration_s"] if runs[k]["converged"] else float("inf"))
    return {"version": res["dolfinx_version"], "petsc": res["petsc"], "runs": runs, "best": best, **runs[best]}


# ------------------------------------------------------------------------------------------------ scikit-fem
def bench_skfem(n: int, max_iter: int = 25, tol: float = 1e-10) -> dict:
    """Incompressible neo-Hookean on P2-P1 with scikit-fem, plain Newton with SuperLU."""
    from skfem import Basis, BilinearForm, ElementTetP1, ElementTetP2, ElementVector, LinearForm, MeshTet, \
        condense, solve as sk_solve  # noqa: F401
    from skfem.helpers import ddot, det, grad, inv, transpose

    t0 = time.perf_counter()
    m = box_mesh(n, (SIZE, SIZE, SIZE))
    mesh = MeshTet(m.points.T.copy(), m.cells.T.copy())
    ub = Basis(mesh, ElementVector(ElementTetP2()), intorder=4)
    pb = Basis(mesh, ElementTetP1(), intorder=4)
    nu, npp = ub.N, pb.N

    def kin(w):
        F = grad(w["u"]).copy()  # (3, 3, nelems, nqp); copy: grad() is the field's own array
        for i in range(3):
            F[i, i] += 1.0
        J = det(F)
        Finv = inv(F)
        FinvT = transpose(Finv)
        return F, J, Finv, FinvT

    @LinearForm
    def r_u(v, w):
        F, J, Finv, FinvT = kin(w)
        return ddot(MU * F + w["p"] * J * FinvT, grad(v))

    @LinearForm
    def r_p(q, w):
        _, J, _, _ = kin(w)
        return (J - 1.0) * q

    @BilinearForm
    def k_uu(du, v, w):
        F, J, Finv, FinvT = kin(w)
        G = grad(du)
        tr = ddot(FinvT, G)  # tr(F^-1 G)
        # d cof(F)[G] = J (tr(F^-1 G) F^-T - F^-T G^T F^-T)
        dcof = J * (tr * FinvT - np.einsum("ij...,kj...,kl...->il...", FinvT, G, FinvT))
        return ddot(MU * G + w["p"] * dcof, grad(v))

    @BilinearForm
    def k_up(dp, v, w):  # trial p, test v
        _, J, _, FinvT = kin(w)
        return dp * J * ddot(FinvT, grad(v))

    # Dirichlet dofs: x = 0 clamped, x = SIZE shifted by SHIFT along y
    comp = np.empty(nu, dtype=int)
    for i in range(3):
        comp[ub.nodal_dofs[i]] = i
        comp[ub.edge_dofs[i]] = i
    X = ub.doflocs
    left = np.flatnonzero(np.isclose(X[0], 0.0))
    right = np.flatnonzero(np.isclose(X[0], SIZE))
    D = np.concatenate([left, right])
    xu = np.zeros(nu)
    xu[comp == 1] = SHIFT * X[0, comp == 1] / SIZE  # homogeneous shear as initial guess (Dirichlet exact)
    xp = np.zeros(npp)
    D_all = D  # pressure dofs are all free
    setup = time.perf_counter() - t0

    def assemble(xu, xp):
        uf, pf = ub.interpolate(xu), pb.interpolate(xp)
        Ru = r_u.assemble(ub, u=uf, p=pf)
        Rp = r_p.assemble(pb, u=uf, p=pf)
        Kuu = k_uu.assemble(ub, u=uf, p=pf)
        Kup = k_up.assemble(pb, ub, u=uf, p=pf)  # (nu, np)
        K = sp.bmat([[Kuu, Kup], [Kup.T, None]], format="csr")
        return np.concatenate([Ru, Rp]), K

    free = np.setdiff1d(np.arange(nu + npp), D_all)
    history, t_asm, t_solve = [], 0.0, 0.0
    t_newton = time.perf_counter()
    it = 0
    while True:
        t1 = time.perf_counter()
        R, K = assemble(xu, xp)
        t_asm += time.perf_counter() - t1
        rn = float(np.linalg.norm(R[free]))
        history.append(rn)
        if rn < tol or it >= max_iter:
            break
        t1 = time.perf_counter()
        Kff = K[free][:, free].tocsc()
        dx = np.zeros(nu + npp)
        dx[free] = spla.spsolve(Kff, -R[free], permc_spec="COLAMD")  # SuperLU
        t_solve += time.perf_counter() - t1
        xu += dx[:nu]
        xp += dx[nu:]
        it += 1
    total = time.perf_counter() - t_newton
    centre = int(np.argmin(np.linalg.norm(mesh.p.T - np.asarray(PROBE), axis=1)))
    u_probe = xu[ub.nodal_dofs[:, centre]].tolist()
    # the last assembly only tested convergence; time per iteration counts assembly + solve of each step
    per_it = (total - t_asm / len(history)) / max(it, 1)
    return {"code": "scikit-fem", "law": "neo-hookean", "n": n, "dofs": nu + npp, "free_dofs": int(free.size),
            "setup_s": setup, "newton_iterations": it, "converged": history[-1] < tol, "history": history,
            "assembly_s": t_asm / len(history), "solve_s": t_solve / max(it, 1), "newton_s": total,
            "per_iteration_s": per_it, "u_probe": u_probe}


# ------------------------------------------------------------------------------------------------ main
def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    ap.add_argument("--n", default="4,8,12", help="mesh sizes (default 4,8,12)")
    ap.add_argument("--dolfinx-python", default=default_dolfinx_python(),
                    help="Python interpreter with DOLFINx (default $DOLFINX_PYTHON or ~/.venvs/dolfinx/bin/python)")
    ap.add_argument("--no-dolfinx", action="store_true", help="skip the DOLFINx column")
    ap.add_argument("--skfem-max-n", type=int, default=0, help="largest N solved with scikit-fem (default 0: none)")
    ap.add_argument("--superlu-newton-max-n", type=int, default=4,
                    help="largest N of the neo-Hookean Newton solve with SuperLU (default 4)")
    ap.add_argument("--superlu-max-n", type=int, default=8,
                    help="largest N whose tangent is also factorised with SuperLU for comparison (default 8)")
    ap.add_argument("--dolfinx-factors", default="lu,cholesky",
                    help="MUMPS factorisations run in DOLFINx, comma-separated: lu, cholesky (LDL^T), and lu-lagK / "
                         "cholesky-lagK (refactorise every K-th iteration, GMRES between) (default lu,cholesky)")
    ap.add_argument("--repeat", type=int, default=2, help="repetitions of the timed kernels (best of)")
    ap.add_argument("--switch-on-c", action="store_true",
                    help="also solve HO in DOLFINx with the fibre/sheet switch on I4(C) instead of I4(Cbar) and "
                         "print how far that moves the shared vertex")
    ap.add_argument("--json", metavar="PATH", help="write all results as JSON")
    args = ap.parse_args(argv)
    ns = [int(v) for v in args.n.split(",") if v]
    factors = tuple(v for v in args.dolfinx_factors.split(",") if v)
    import re
    if not factors or not all(re.fullmatch(r"(lu|cholesky)(-lag[1-9][0-9]*)?", f) for f in factors):
        ap.error(f"--dolfinx-factors takes lu, cholesky, lu-lagK, cholesky-lagK, got '{args.dolfinx_factors}'")
    rows = []
    bench_ours(1, "ho", repeat=1), bench_ours(1, "neo-hookean", repeat=1)  # warm-up: kernels compiled
    if args.skfem_max_n:
        bench_skfem(1)
    print(f"load average before: {os.getloadavg()[0]:.2f} (1 min); ovh = s/it / (asm + refac) in wall time, "
          f"ovhCPU the same in CPU time; ratio = ours / DOLFINx s/it (wall), ratioCPU in CPU time", flush=True)
    for n in ns:
        backends = ("pardiso", "superlu") if n <= args.superlu_max_n else ("pardiso",)
        ho = bench_ours(n, "ho", backends=backends, repeat=args.repeat, newton_backends=[ls.default_method()])
        nh = bench_ours(n, "neo-hookean", backends=backends, repeat=args.repeat,
                        newton_backends=None if n <= args.superlu_newton_max_n else [ls.default_method()])
        dx_ho = dx_nh = None
        if not args.no_dolfinx:
            dx_nh = bench_dolfinx(n, "neo-hookean", args.dolfinx_python, factors=factors)
            dx_ho = bench_dolfinx(n, "ho", args.dolfinx_python, factors=factors)
        sk = bench_skfem(n) if n <= args.skfem_max_n else None
        row = {"n": n, "dofs": ho["dofs"], "ours_ho": ho, "ours_neo_hookean": nh, "dolfinx_ho": dx_ho,
               "dolfinx_neo_hookean": dx_nh, "skfem": sk, "load_average": os.getloadavg()[0]}
        if args.switch_on_c and not args.no_dolfinx:
            dx_c = bench_dolfinx(n, "ho", args.dolfinx_python, factors=("lu",), switch="C")
            row["dolfinx_ho_switch_on_C"] = dx_c
            if "skipped" not in dx_c:
                du = np.subtract(dx_c["u_probe"], ho["u_probe"])
                row["ho_switch_on_C_u_probe_relative_difference"] = float(np.linalg.norm(du)
                                                                          / np.linalg.norm(ho["u_probe"]))
        for law, ours, ref in (("ho", ho, dx_ho), ("neo_hookean", nh, dx_nh)):
            if ref and "skipped" not in ref:
                nw = ours["newton"].get("pardiso") or next(iter(ours["newton"].values()))
                row[f"ratio_{law}_vs_dolfinx"] = nw["per_iteration_s"] / ref["per_iteration_s"]
                if ref.get("per_iteration_cpu_s"):
                    row[f"ratio_{law}_vs_dolfinx_cpu"] = nw["per_iteration_cpu_s"] / ref["per_iteration_cpu_s"]
                du = np.subtract(ref["u_probe"], ours["u_probe"])
                row[f"{law}_u_probe_relative_difference"] = float(np.linalg.norm(du) / np.linalg.norm(ours["u_probe"]))
        if sk is not None:  # same neo-Hookean problem: the solutions must agree
            row["neo_hookean_u_probe_difference_skfem"] = float(np.abs(np.subtract(sk["u_probe"],
                                                                                   nh["u_probe"])).max())
            nw = nh["newton"].get("pardiso") or next(iter(nh["newton"].values()))
            row["ratio_neo_hookean_vs_skfem"] = nw["per_iteration_s"] / sk["per_iteration_s"]
        rows.append(row)
        _print_row(row)
    for row in rows:
        for key in ("dolfinx_ho", "dolfinx_neo_hookean"):
            if row[key] and "skipped" in row[key]:
                print(f"DOLFINx skipped: {row[key]['skipped']}")
                break
    print(f"load average after: {os.getloadavg()[0]:.2f} (1 min)")
    if args.json:
        Path(args.json).write_text(json.dumps({"rows": rows, "threads": os.environ.get("OMP_NUM_THREADS"),
                                               "python": sys.version.split()[0]}, indent=1, default=_plain))
    return 0


def _plain(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(type(o))


_HEADER_DONE = False


def _f(v, fmt="{:7.3f}"):
    return fmt.format(v) if isinstance(v, (int, float)) and v is not None else f"{'-':>7}"


def _print_row(row):
    global _HEADER_DONE
    if not _HEADER_DONE:
        print(f"{'N':>3} {'dofs':>7} {'law':>3} | {'it':>3} {'s/it':>7} {'asm':>7} {'refac':>7} {'solve':>7} "
              f"{'ovh':>5} {'ovhCPU':>6} {'ovhRun':>6} | {'DOLFINx':>7} {'it':>3} {'s/it':>7} {'asm':>7} {'factor':>7} | "
              f"{'ratio':>6} {'rCPU':>6} {'du_rel':>8}")
        _HEADER_DONE = True
    for law, key, dkey in (("ho", "ours_ho", "dolfinx_ho"), ("nh", "ours_neo_hookean", "dolfinx_neo_hookean")):
        ours, ref = row[key], row[dkey]
        nw = ours["newton"].get("pardiso") or next(iter(ours["newton"].values()))
        fa = ours["factorization"].get("pardiso", {})
        line = (f"{row['n']:>3} {row['dofs']:>7} {law:>3} | {nw['iterations']:>3} {_f(nw['per_iteration_s'])} "
                f"{_f(ours['assembly_s'])} {_f(fa.get('factor_s'))} {_f(fa.get('solve_s'))} "
                f"{_f(ours.get('overhead'), '{:5.2f}')} {_f(ours.get('overhead_cpu'), '{:6.2f}')} "
                f"{_f(nw.get('overhead_in_run'), '{:6.2f}')} | ")
        if ref and "skipped" not in ref:
            name = "ho" if law == "ho" else "neo_hookean"
            ratio = row.get(f"ratio_{name}_vs_dolfinx")
            ratio_cpu = row.get(f"ratio_{name}_vs_dolfinx_cpu")
            du = row.get(f"{name}_u_probe_relative_difference", float("nan"))
            line += (f"{ref.get('variant', ref['factorization'][6:]):>7} {ref['iterations']:>3} {_f(ref['per_iteration_s'])} "
                     f"{_f(ref['assembly_s'])} {_f(ref['factor_s'])} | {_f(ratio, '{:6.3f}')} "
                     f"{_f(ratio_cpu, '{:6.3f}')} {du:8.1e}")
        else:
            line += f"{'(DOLFINx skipped)':>35} |"
        print(line, flush=True)
    if "ho_switch_on_C_u_probe_relative_difference" in row:
        print(f"{row['n']:>3} HO with the switch on I4(C) in DOLFINx (ours: on I4(Cbar)): shared vertex moves by "
              f"{row['ho_switch_on_C_u_probe_relative_difference']:.2e} (relative)", flush=True)
    if row.get("skfem"):
        sk = row["skfem"]
        print(f"    scikit-fem neo-Hookean: {sk['newton_iterations']} it, {sk['per_iteration_s']:.3f} s/it, "
              f"ours/skfem {row['ratio_neo_hookean_vs_skfem']:.3f}, |du| {row['neo_hookean_u_probe_difference_skfem']:.1e}")


if __name__ == "__main__":
    sys.exit(main())
