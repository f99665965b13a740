"""``cardiac-nlp verify mms|shear|tangent``: verification of the mechanics core (thesis section 2.3.1).

* ``verify mms [--n 2,4,8] [--law ho] [--isochoric] [--t 0.2] [--params ho-unit|ho2009]`` -- manufactured
  solution (eq. 2.19): L2 errors of u, Grad u, p and observed rates (expected 3, 2, 2);
* ``verify shear [--gamma 0.3]`` -- the six homogeneous simple-shear modes: analytic eq. 2.23 vs the FE
  reaction stress, isochoric and plain formulation (equal to round-off);
* ``verify tangent`` -- central finite-difference checks of the tangent and of the input derivatives.
"""
from __future__ import annotations

import argparse

from cardiac_nlp.cli.context import positive_float


def int_list(text: str, minimum: int = 1) -> list[int]:
    """argparse ``type``: comma-separated integers >= ``minimum`` ("2,4,8"; positive by default)."""
    try:
        values = [int(v) for v in text.replace(" ", "").split(",") if v]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers like 2,4,8, got {text!r}") from None
    if not values or min(values) < minimum:
        what = "positive integers" if minimum == 1 else f"integers >= {minimum}"
        raise argparse.ArgumentTypeError(f"expected {what} like 2,4,8, got {text!r}")
    return values


def verify_mms(args, ctx) -> dict:
    from cardiac_nlp.verification.mms import run_mms

    ctx.logger.info("MMS on N = %s (%s, isochoric=%s, t=%g)", args.n, args.law, args.isochoric, args.t)
    res = run_mms(args.n, args.t, args.law, args.isochoric, fields=args.params, initial_guess=args.initial_guess)
    res.pop("runs", None)
    return res


def verify_shear(args, ctx) -> dict:
    from cardiac_nlp.verification.homogeneous_shear import run_shear_check

    return run_shear_check(args.gamma, n=args.mesh_n)


def verify_tangent(args, ctx) -> dict:
    from cardiac_nlp.verification.tangent import run_tangent_checks

    res = run_tangent_checks(n=args.mesh_n, eps=args.eps)
    res["passed"] = bool(res["max_error"] < args.tol)
    res["tolerance"] = args.tol
    return res


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "verify", help="verify the mechanics core: manufactured solution, homogeneous shear, tangents",
        description="Verification of the finite element solver (thesis section 2.3.1): method of "
                    "manufactured solutions, analytic homogeneous shear stresses, finite-difference checks "
                    "of the tangent and the input derivatives.")
    sub = parser.add_subparsers(title="subcommands", metavar="SUBCOMMAND")

    mms = sub.add_parser("mms", help="manufactured solution (eq. 2.19): errors and convergence rates",
                         description="Solve the manufactured problem u = (t x^3, y (1/(3 t x^2 + 1) - 1), 0), "
                                     "p = 0 on N x N x N unit cubes and report L2 errors of u, Grad u and p "
                                     "and the observed rates (expected 3, 2, 2 for Taylor-Hood P2-P1).")
    mms.add_argument("--n", type=int_list, default=[2, 4, 8], metavar="N1,N2,...",
                     help="mesh sizes (boxes per edge; default 2,4,8)")
    mms.add_argument("--law", default="ho", help="material law: ho, ho-ti, guccione, neo-hookean (default ho)")
    mms.add_argument("--isochoric", action="store_true", help="use the isochoric split psi(Cbar)")
    mms.add_argument("--t", type=positive_float, default=0.2, help="scale t of the field (default 0.2)")
    mms.add_argument("--params", default=None, choices=["ho-unit", "ho2009"],
                     help="named parameter set (default: ho-unit for the HO laws; ho2009 needs t <= 0.05)")
    mms.add_argument("--initial-guess", default="interpolant", choices=["interpolant", "continuation"],
                     help="Newton start: interpolant of the exact solution, or homotopy in t from zero")
    mms.set_defaults(handler=verify_mms)

    shear = sub.add_parser("shear", help="six homogeneous shear modes: analytic (eq. 2.23) vs FE stresses",
                           description="Prescribe u = gamma X_i e_j on a 3 mm cube for each mode (i, j) and "
                                       "compare the reaction shear stress on the face X_i = 3 with the "
                                       "analytic Holzapfel-Ogden stress of eq. 2.23.")
    shear.add_argument("--gamma", type=float, default=0.3, help="shear amount (default 0.3)")
    shear.add_argument("--mesh-n", type=int, default=2, metavar="N", help="boxes per cube edge (default 2)")
    shear.set_defaults(handler=verify_shear)

    tangent = sub.add_parser("tangent", help="finite-difference checks of tangent and input derivatives",
                             description="Central finite differences of the residual against the assembled "
                                         "tangent, input_jacobian and input_vjp for every material law "
                                         "(constant and P1 fields, pressure, spring and Dirichlet inputs).")
    tangent.add_argument("--mesh-n", type=int, default=1, metavar="N", help="boxes per cube edge (default 1)")
    tangent.add_argument("--eps", type=float, default=1e-6, help="finite-difference step (default 1e-6)")
    tangent.add_argument("--tol", type=float, default=1e-5, help="pass threshold on relative errors")
    tangent.set_defaults(handler=verify_tangent)
