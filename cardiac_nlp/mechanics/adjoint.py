"""Adjoint solves for functionals of converged states (thesis eqs. 2.9-2.14).

For a state w(q) with R_F(w, q) = 0 and a quantity t(w, q), the total derivative is

    dt/dq = dt/dq|_w - lam^T dR_F/dq,   K_FF^T lam = dt/dw_F,

with K_FF the tangent at the converged state; :func:`tangent_solve` gives the forward sensitivities
dw_F/dq = -K_FF^-1 dR_F/dq instead, when there are fewer inputs than observations.  The transposed system is solved with Newton's last
factorisation (one step before convergence) as a preconditioner: a few refinement sweeps make it exact for
K(w*) without another factorisation (:func:`~.linear_solver.solve_with_refinement`).
"""
from __future__ import annotations

import numpy as np

from ..errors import SolverError
from .linear_solver import factorize, solve_with_refinement
from .newton import NewtonResult
from .problem import MechanicsProblem


def _solve_at_state(problem: MechanicsProblem, result: NewtonResult, rhs_free: np.ndarray,
                    transpose: bool) -> np.ndarray:
    K = getattr(result, "tangent", None)
    if K is None:
        _, K = problem.residual_and_tangent(result.w)
    fac = result.factorization
    if fac is not None:
        try:
            return solve_with_refinement(K, fac, rhs_free, transpose=transpose)[0]
        except SolverError:
            pass
    fac = factorize(K, symmetric=problem.symmetric_tangent)
    result.factorization = fac
    return fac.solve_transpose(rhs_free) if transpose else fac.solve(rhs_free)


def adjoint_solve(problem: MechanicsProblem, result: NewtonResult, rhs_free: np.ndarray) -> np.ndarray:
    """lam with K_FF(w*)^T lam = rhs (rhs may be (n_free,) or (n_free, m))."""
    return _solve_at_state(problem, result, rhs_free, transpose=True)


def tangent_solve(problem: MechanicsProblem, result: NewtonResult, rhs_free: np.ndarray) -> np.ndarray:
    """x with K_FF(w*) x = rhs (rhs (n_free,) or (n_free, m)): forward sensitivities dw_F/dq = -K_FF^-1 dR_F/dq.

    The counterpart of :func:`adjoint_solve` for few inputs and many observations (one solve per input
    direction instead of one per observation), with the same reuse of Newton's last factorisation.
    """
    return _solve_at_state(problem, result, rhs_free, transpose=False)


def total_derivative(problem: MechanicsProblem, result: NewtonResult, dt_dw_full: np.ndarray,
                     explicit: dict[str, np.ndarray], names: list[str]) -> dict[str, np.ndarray]:
    """dt/dq for each input name, given dt/dw over all dofs and the explicit partials dt/dq|_w."""
    lam = adjoint_solve(problem, result, dt_dw_full[problem.free])
    vjp = problem.input_vjp(result.w, lam, names)
    return {n: np.asarray(explicit.get(n, 0.0)) - vjp[n] for n in names}
