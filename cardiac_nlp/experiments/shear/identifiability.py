"""Uncertainty and identifiability of the shear parameters at an optimum (thesis §2.4.2)."""
from __future__ import annotations

import math

import numpy as np

from .problem import ShearFitProblem


def identifiability(problem: ShearFitProblem, params, *, bound_rtol: float = 1e-3) -> dict:
    """Standard errors, correlations and poorly determined parameter combinations at ``params``.

    With weighted residuals r_k (weights w_k of the Gauss rule) and J = d t_model / d m, the Gauss-Newton
    matrix is H = J^T W J (half that of I^2).  Treating the Gauss-point residuals as independent with a common
    variance s^2 = sum r_k^2 / (n_obs - n_free), the covariance of the weighted least-squares estimate is the
    sandwich  C = s^2 H^{-1} (J^T W^2 J) H^{-1}.  Parameters at a bound are held fixed (excluded).  The
    eigen-decomposition of the relative Fisher matrix D H D (D = diag m: sensitivities to relative changes)
    tells which combinations of log-parameters the data cannot see (small eigenvalues); the correlation matrix
    of C and its eigenvectors are reported as well.  Caveat: Gauss-point values are interpolated from the data,
    not independent measurements, so the standard errors are indicative.
    """
    m = problem.param_vector(params)
    ev = problem.misfit_evaluation(m, jacobian=True)
    names = list(problem.param_names)
    at_lower = np.abs(m - problem.lower) <= bound_rtol * np.maximum(np.abs(problem.lower), 1e-12)
    at_upper = np.isfinite(problem.upper) & (np.abs(m - problem.upper) <= bound_rtol * np.abs(problem.upper))
    bounded = at_lower | at_upper
    free = np.flatnonzero(~bounded)
    J = np.vstack([ev.jacobians[md] for md in problem.modes])
    w = np.concatenate([problem.points[md][1] for md in problem.modes])
    r = np.concatenate([ev.residuals[md] for md in problem.modes])
    n_obs = r.size
    Jf = J[:, free]
    H = (Jf.T * w) @ Jf
    B = (Jf.T * w ** 2) @ Jf
    dof = max(n_obs - free.size, 1)
    s2 = float(np.sum(r ** 2) / dof)
    n = len(names)
    se = np.full(n, np.nan)
    corr = np.full((n, n), np.nan)
    cond = float("inf")
    try:
        Hinv = np.linalg.inv(H)
        C = s2 * Hinv @ B @ Hinv
        sd = np.sqrt(np.maximum(np.diag(C), 0))
        se[free] = sd
        with np.errstate(invalid="ignore", divide="ignore"):
            cf = C / np.outer(sd, sd)
        corr[np.ix_(free, free)] = cf
        cond = float(np.linalg.cond(H))
    except np.linalg.LinAlgError:
        cf = None
    D = m[free]
    Hrel = D[:, None] * H * D[None, :]
    lam, V = np.linalg.eigh(Hrel)
    directions = []
    for k in range(lam.size):
        v = V[:, k] * np.sign(V[np.argmax(np.abs(V[:, k])), k])
        order = np.argsort(-np.abs(v))
        directions.append({"eigenvalue": float(lam[k]),
                           "relative_eigenvalue": float(lam[k] / lam[-1]) if lam[-1] > 0 else None,
                           "vector": {names[free[i]]: float(v[i]) for i in range(v.size)},
                           "dominant": [names[free[i]] for i in order[:3] if abs(v[i]) >= 0.2]})
    corr_eig = None
    if cf is not None and np.all(np.isfinite(cf)):
        lc, Vc = np.linalg.eigh(cf)
        corr_eig = [{"eigenvalue": float(lc[k]), "vector": {names[free[i]]: float(Vc[i, k]) for i in range(lc.size)}}
                    for k in range(lc.size)]
    strong = [(names[i], names[j], float(corr[i, j])) for i in range(n) for j in range(i + 1, n)
              if np.isfinite(corr[i, j]) and abs(corr[i, j]) >= 0.9]
    return {"params": problem.param_dict(m), "I_mN": ev.I_mN, "residual_sd_mN": math.sqrt(s2),
            "n_observations": int(n_obs), "at_bounds": [names[i] for i in np.flatnonzero(bounded)],
            "standard_errors": {k: (None if not np.isfinite(v) else float(v)) for k, v in zip(names, se)},
            "relative_standard_errors": {k: (None if not np.isfinite(v) else float(v / mk))
                                         for k, v, mk in zip(names, se, m)},
            "correlation": [[None if not np.isfinite(c) else float(c) for c in row] for row in corr],
            "strong_correlations": [{"pair": [a, b], "r": c} for a, b, c in strong],
            "condition_number": cond, "sloppy_directions": directions, "correlation_eigen": corr_eig,
            "names": names}



__all__ = ["identifiability"]
