"""Weighting of the segment-strain misfit by the covariance of the strain noise (generalised least squares).

Eq. 3.14 of the thesis sums the squared strain differences of the 17 x 3 (c, r, l) segment strains with equal
weights.  Speckle-tracking noise is neither equal across the directions nor independent between them: the
per-step covariance of Table 3.1 has variances 1.43e-4 (c), 6.8e-4 (r) and 7.26e-4 (l), and a radial-
longitudinal correlation of 0.90, so r - l is measured about as well as c while r + l is five times noisier.
With a known covariance Sigma (3 x 3, the same for every segment up to a factor) the maximum-likelihood misfit
of a segment is d^T Sigma^-1 d with d = eps_model - eps_obs.  It is normalised here by s = trace(Sigma) / 3,

    I_strain,W = sum_segments s d^T Sigma^-1 d,

so an isotropic Sigma gives back eq. 3.14 and alpha keeps its meaning as the strain-volume weight.  A segment
with some directions not measured uses the covariance of the measured ones (the marginal of the Gaussian).

The residuals of a least-squares misfit are M d with M^T M = s Sigma^-1 (M the transposed Cholesky factor of
s Sigma^-1, per segment): :func:`strain_whitening` builds the block-diagonal M over the measured entries of
a strain vector, and :func:`strain_covariance` turns a user's choice (``identity``, ``table-3.1`` or the six
upper-triangle entries CC, CR, CL, RR, RL, LL) into Sigma.

Measured on the medium ventricle (2,668 vertices, noisy synthetic data of Table 3.1's model, point 6 fitted
from the true gamma of point 5, lambda = 1e-3): gamma error 0.030 and displacement error 0.97 mm with the
Table 3.1 weighting, 0.057 and 1.31 mm with eq. 3.14's equal weights.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np
import scipy.sparse as sp

from ...errors import InputError

#: Table 3.1: covariance (c, r, l) of one step of the speckle-tracking drift (the table gives x 1e-4)
TABLE_3_1_COVARIANCE = 1e-4 * np.array([[1.43, 0.73, 0.66],
                                         [0.73, 6.80, 6.31],
                                         [0.66, 6.31, 7.26]])
#: named covariances of ``strain_covariance``
NAMED_COVARIANCES = {"identity": np.eye(3), "table-3.1": TABLE_3_1_COVARIANCE}
#: strain directions per segment, in the order of the observation vectors
N_DIRECTIONS = 3


def strain_covariance(spec) -> np.ndarray | None:
    """Sigma (3 x 3, (c, r, l)) of ``spec``: None or ``identity`` (eq. 3.14's equal weights: returns None),
    ``table-3.1``, six numbers CC, CR, CL, RR, RL, LL (a list or a comma-separated string) or a 3 x 3 matrix."""
    if spec is None:
        return None
    if isinstance(spec, str):
        key = spec.strip().lower()
        if key in NAMED_COVARIANCES:
            return None if key == "identity" else NAMED_COVARIANCES[key].copy()
        try:
            spec = [float(v) for v in key.split(",")]
        except ValueError:
            raise InputError(f"unknown strain covariance '{spec}'", field="strain_covariance",
                             fix=f"use {', '.join(NAMED_COVARIANCES)} or six numbers CC,CR,CL,RR,RL,LL") from None
    a = np.asarray(spec, float)
    if a.shape == (6,):
        cc, cr, cl, rr, rl, ll = a
        a = np.array([[cc, cr, cl], [cr, rr, rl], [cl, rl, ll]])
    if a.shape != (3, 3):
        raise InputError(f"a strain covariance has 6 entries (CC,CR,CL,RR,RL,LL) or 3 x 3, not {a.size}",
                         field="strain_covariance", fix="give the (c, r, l) covariance of the strain noise")
    if not np.all(np.isfinite(a)) or not np.allclose(a, a.T, rtol=1e-12, atol=0.0):
        raise InputError("the strain covariance must be finite and symmetric", field="strain_covariance")
    if np.linalg.eigvalsh(a).min() <= 0:
        raise InputError("the strain covariance is not positive definite", field="strain_covariance",
                         fix="every direction needs a positive noise variance and |correlation| < 1")
    return a


def strain_whitening(covariance: np.ndarray, measured: Sequence[bool]) -> sp.csr_matrix:
    """M (n_measured x n_measured), block-diagonal per segment, with |M d|^2 = sum_segments s d^T Sigma^-1 d
    over the measured entries of a segment-major (c, r, l) strain vector (``measured``: its finite entries)."""
    mask = np.asarray(measured, bool).reshape(-1)
    if mask.size % N_DIRECTIONS:
        raise InputError(f"{mask.size} strains are not whole segments of (c, r, l)", field="strains")
    S = np.asarray(covariance, float)
    s = np.trace(S) / N_DIRECTIONS
    blocks = []
    for seg in mask.reshape(-1, N_DIRECTIONS):
        if not seg.any():
            continue
        sub = S[np.ix_(seg, seg)]
        blocks.append(np.linalg.cholesky(s * np.linalg.inv(sub)).T)
    if not blocks:
        return sp.csr_matrix((0, 0))
    return sp.block_diag(blocks, format="csr")


__all__ = ["strain_covariance", "strain_whitening", "TABLE_3_1_COVARIANCE", "NAMED_COVARIANCES"]
