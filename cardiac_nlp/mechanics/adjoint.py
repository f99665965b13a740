"""Adjoint solves for functionals of converged states (thesis eqs. 2.9-2.14).

For a state w(q) with R_F(w, q) = 0 and a quantity t(w, q), the total derivative is

    dt/dq = dt/dq|_w - lam^T dR_F/dq,   K_FF^T lam = dt/dw_F,

with K_FF the tangent at the converged state; :func:`tangent_solve` gives the forward sensitivities
dw_F/dq = -K_FF^-1 dR_F/dq instead, when there are fewer inputs than observations.  The transposed system is solved with Newton's last
factorisation (one step before convergence, or older: the last steps may have been GMRES steps with it) as
a preconditioner: GMRES (one right-hand side) or a few refinement sweeps (a block,
:func:`~.linear_solver.solve_with_refinement`) make it exact for K(w*) without another factorisation; where
they do not converge, a new factorisation of K(w*) (the symmetric part, refined, for a non-symmetric K;
else the exact one).
"""
from __future__ import annotations

import logging

import numpy as np

from ..errors import SolverError
from .linear_solver import LaggedKrylovSolver, solve_with_refinement
from .newton import FactorizationKind, NewtonResult, factorize_and_solve
from .problem import MechanicsProblem

log = logging.getLogger(__name__)

#: relative residual of the adjoint and tangent solves
ADJOINT_RTOL = 1e-12
#: GMRES iterations of an adjoint solve preconditioned with Newton's factorisation before refactorising
ADJOINT_KRYLOV_MAX_ITER = 40


def _solve_at_state(problem: MechanicsProblem, result: NewtonResult, rhs_free: np.ndarray,
                    transpose: bool, rtol: float) -> np.ndarray:
    K = getattr(result, "tangent", None)
    if K is None:
        _, K = problem.residual_and_tangent(result.w)
    fac = result.factorization
    if fac is not None and rhs_free.ndim == 1 and fac.current:
        # GMRES preconditioned with Newton's factorisation: never more iterations than refinement sweeps, and
        # it converges where they do not (an older factorisation, after GMRES steps of Newton); accepted at
        # the floor of the refinement, 1e-10 (GMRES's preconditioned residual is smaller than the true one)
        try:
            gmres = LaggedKrylovSolver(K, fac, rtol, ADJOINT_KRYLOV_MAX_ITER, transpose=transpose,
                                       accept=max(10.0, 1e-10 / rtol))
            return gmres.solve(rhs_free)
        except SolverError as exc:
            log.debug("adjoint GMRES: %s", exc)
    elif fac is not None:
        try:  # a block of right-hand sides: refinement sweeps, one block substitution each
            return solve_with_refinement(K, fac, rhs_free, transpose=transpose, rtol=rtol)[0]
        except SolverError:
            pass
    # a new factorisation of K(w*) in double precision: the symmetric part of a non-symmetric K unless Newton
    # fell back from it, with the same fallback to the exact one
    newton_kind = getattr(result, "kind", None)
    symmetric_part = not problem.symmetric_tangent and (newton_kind is None or newton_kind.symmetric_part)
    fac, x, _, _ = factorize_and_solve(K, rhs_free, FactorizationKind("double", symmetric_part),
                                       symmetric=problem.symmetric_tangent, rtol=rtol, transpose=transpose)
    result.factorization = fac
    return x


def adjoint_solve(problem: MechanicsProblem, result: NewtonResult, rhs_free: np.ndarray,
                  rtol: float = ADJOINT_RTOL) -> np.ndarray:
    """lam with K_FF(w*)^T lam = rhs (rhs may be (n_free,) or (n_free, m)), to the relative residual ``rtol``
    per column (a looser one for e.g. a Gauss-Newton matrix, which needs no more than a few digits)."""
    return _solve_at_state(problem, result, rhs_free, transpose=True, rtol=rtol)


def tangent_solve(problem: MechanicsProblem, result: NewtonResult, rhs_free: np.ndarray,
                  rtol: float = ADJOINT_RTOL) -> np.ndarray:
    """x with K_FF(w*) x = rhs (rhs (n_free,) or (n_free, m)): forward sensitivities dw_F/dq = -K_FF^-1 dR_F/dq.

    The counterpart of :func:`adjoint_solve` for few inputs and many observations (one solve per input
    direction instead of one per observation), with the same reuse of Newton's last factorisation.
    """
    return _solve_at_state(problem, result, rhs_free, transpose=False, rtol=rtol)


def total_derivative(problem: MechanicsProblem, result: NewtonResult, dt_dw_full: np.ndarray,
                     explicit: dict[str, np.ndarray], names: list[str]) -> dict[str, np.ndarray]:
    """dt/dq for each input name, given dt/dw over all dofs and the explicit partials dt/dq|_w."""
    lam = adjoint_solve(problem, result, dt_dw_full[problem.free])
    vjp = problem.input_vjp(result.w, lam, names)
    return {n: np.asarray(explicit.get(n, 0.0)) - vjp[n] for n in names}
