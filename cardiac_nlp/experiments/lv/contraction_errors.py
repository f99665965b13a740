"""Error measures of a contraction assimilation (thesis Paper II §3.2.9, eqs. 3.17-3.21).

* :func:`gamma_error` -- eq. 3.17: the relative segment error of gamma, averaged over the AHA segments and
  maximised over the points i,

      ||gamma||_err = max_i 1/17 sum_j |G_j(gamma_fit^i) - G_j(gamma_true^i)| / max_k |G_j(gamma_true^k)|,

  with G_j the segment average (eq. 3.12, exact for P1 fields).  A segment whose true gamma is zero at every
  point has no scale and is left out of the mean (none is, in the synthetic cases).
* :func:`displacement_error` -- eq. 3.18: max over the points and the displacement nodes (the P2 nodes) of
  |u_fit(X) - u_true(X)| (mm).
* :func:`mean_misfits` -- eqs. 3.19-3.21: I_strain_bar = sum_i I_strain^i / (n_strains N) (n_strains = 51
  for 17 segments x 3 directions), I_vol_bar = mean_i |V^i - V_model^i| / V^i = mean_i sqrt(I_vol^i) and the
  mean ||Grad gamma^i||^2.
"""
from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np
import scipy.sparse as sp


def segment_means(gamma: np.ndarray, segment_average: sp.spmatrix) -> np.ndarray:
    """G_j(gamma^i) (n_points, n_segments) of P1 fields gamma (n_points, n_vertices)."""
    g = np.atleast_2d(np.asarray(gamma, float))
    return np.asarray(segment_average @ g.T).T


def gamma_error(gamma_fit, gamma_true, segment_average: sp.spmatrix) -> dict:
    """Eq. 3.17 over the points given (rows); ``per_point`` lists the inner mean of every point."""
    Gf = segment_means(gamma_fit, segment_average)
    Gt = segment_means(gamma_true, segment_average)
    scale = np.abs(Gt).max(axis=0)
    use = scale > 1e-12 * max(float(scale.max()), 1e-300)
    rel = np.abs(Gf - Gt)[:, use] / scale[use]
    per_point = rel.mean(axis=1)
    return {"gamma_err": float(per_point.max()) if per_point.size else 0.0, "per_point": per_point.tolist(),
            "segments_used": int(use.sum()), "segment_error": rel.max(axis=0).tolist()}


def displacement_error(states_fit, states_true, n_u: int) -> dict:
    """Eq. 3.18: max_i max_X |u_fit - u_true| (mm) over the P2 displacement nodes (``n_u`` = 3 n_nodes)."""
    sf = np.atleast_2d(np.asarray(states_fit, float))[:, :n_u]
    st = np.atleast_2d(np.asarray(states_true, float))[:, :n_u]
    d = np.linalg.norm((sf - st).reshape(sf.shape[0], -1, 3), axis=2)  # (n_points, n_nodes)
    per_point = d.max(axis=1)
    return {"u_err_mm": float(per_point.max()) if per_point.size else 0.0, "per_point_mm": per_point.tolist()}


def mean_misfits(parts: Sequence[Mapping[str, float]], n_strains: int) -> dict:
    """Eqs. 3.19-3.21 from the objective parts (``strain``, ``volume``, ``regularisation``) of N points."""
    n = len(parts)
    if n == 0:
        return {"I_strain_mean": 0.0, "I_vol_mean": 0.0, "grad_gamma_sq_mean": 0.0, "n_points": 0}
    return {"I_strain_mean": float(sum(p["strain"] for p in parts) / (max(n_strains, 1) * n)),
            "I_vol_mean": float(sum(np.sqrt(p["volume"]) for p in parts) / n),
            "grad_gamma_sq_mean": float(sum(p["regularisation"] for p in parts) / n),
            "n_points": n}


__all__ = ["segment_means", "gamma_error", "displacement_error", "mean_misfits"]
