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

Noise over time (``strain_noise``).  Speckle-tracking drift is a random walk: one step of covariance Sigma per
measurement step, W_k = z_1 + ... + z_k.  The clinical curves are drift-corrected, W_k - f_k W_N with
f_k = (t_k - t_0) / (t_N - t_0) and t_N the closing of the cycle one mean step after the last point, so the
noise of point k has covariance v_k Sigma with

    v_k = k - 2 f_k k + f_k^2 N        (equally spaced points: v_k = k (N - k) / N, a Gaussian bridge),

largest mid-cycle (v = 2.2 at points 4 and 5 of the 8-point cycle) and smallest at its ends (0.89 at points
1 and 8).  ``independent`` weighs every point's strains alike (v_k = 1, eq. 3.14); ``bridge`` divides point
k's strain misfit by v_k, its maximum-likelihood weight when each point is fitted on its own.  Times count
from the reference frame (t_0 = 0, strain zero), as ``lv synthetic`` writes them.

The noise of neighbouring points is strongly correlated: for j <= k, Cov(e_j, e_k) = c_jk Sigma with
c_jk = j - f_k j - f_j k + f_j f_k N, and the bridge is a Markov process, so given the noise of point k - 1 that
of point k has mean rho_k e_(k-1), rho_k = c_(k-1,k) / v_(k-1), and covariance (v_k - c_(k-1,k)^2 / v_(k-1))
Sigma -- equally spaced: rho_k = (N - k) / (N - k + 1) and the variance factor (N - k) / (N - k + 1) <= 1,
against v_k up to 2.2 (:func:`strain_noise_prediction`).  ``bridge-sequential`` uses this in the sequential fit:
point k's measured strains are corrected by rho_k times the residual of the fit of point k - 1 (measured minus
model strains: the passive fit's at the first contraction point, where gamma = 0 cannot absorb the noise) and
weighed by the conditional variance factor; the a, a_f fit of the atrial-systole points keeps the weights 1 / v_k
of ``bridge``.  A previous point without a strain leaves that entry uncorrected.

A filter uses the past only, yet the strains of point k + 1 say as much about the noise of point k as those of
point k - 1.  The joint maximum-likelihood fit of all contraction points weighs the stacked residuals by the
inverse of the bridge covariance C (:func:`strain_noise_covariance`, c_jk above; tridiagonal for equally
spaced points, where the bridge is Markov), so the part of the joint misfit that depends on point k alone is,
up to a constant,

    P_kk (r_k - mu_k)^T Sigma^-1 (r_k - mu_k),    mu_k = -sum_(j != k) P_kj r_j / P_kk,    P = C^-1,

with r_j the residual (measured minus model strains) of point j: mu_k is the noise of point k expected from
the other points and 1 / P_kk the variance factor left (:func:`strain_noise_conditional`, Gaussian
conditioning on any set of known points; equally spaced, mu_k is the mean of the two neighbours' residuals with
variance factor 1/2, and conditioning on the points before k gives rho_k and the sequential variance).  The
sequential fits condition on all points before k, which is the previous point alone when they are equally
spaced.
``bridge-smoothed`` therefore runs the sequential fit and then sweeps over the contraction points, refitting
each with its strains corrected by mu_k from the current residuals of all other points: block Gauss-Seidel on
the joint misfit, every refit lowering it, with the volumes and the gradient penalty of each point unchanged.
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
#: models of the strain noise over the time points (module docstring)
STRAIN_NOISE_MODELS = ("independent", "bridge", "bridge-sequential", "bridge-smoothed")
#: the models whose point fits condition the strain noise on the residuals of other points
CONDITIONED_NOISE_MODELS = ("bridge-sequential", "bridge-smoothed")


def cycle_end(times: Sequence[float], t_reference: float = 0.0) -> float:
    """Time at which the cycle closes, back at the reference: one mean measurement step after the last point."""
    times = np.asarray(times, float)
    if times.size == 0:
        return t_reference + 1.0
    return float(times[-1] + (times[-1] - t_reference) / times.size)


def strain_noise_variances(times: Sequence[float], model: str = "independent", t_reference: float = 0.0, *,
                           source: str | None = None) -> np.ndarray:
    """v_k per time point: the strain noise of point k has covariance v_k Sigma (module docstring);
    ``source``: the file the times come from, named in errors."""
    times = np.asarray(times, float)
    if model not in STRAIN_NOISE_MODELS:
        raise InputError(f"unknown strain noise model '{model}'", field="strain_noise",
                         fix=f"use {', '.join(STRAIN_NOISE_MODELS[:-1])} or {STRAIN_NOISE_MODELS[-1]}")
    if model == "independent":
        return np.ones(times.size)
    if times.size and (times[0] <= t_reference or np.any(np.diff(times) <= 0)):
        raise InputError(f"the bridge noise model needs increasing times after the reference frame t = "
                         f"{t_reference:g}, got {times[0]:g} first", field="time", source=source,
                         fix="count the times from the reference frame (e.g. 1, 2, ... for the points)")
    n_steps, f, total = _bridge_coordinates(times, t_reference)
    return n_steps - 2.0 * f * n_steps + f * f * total


def _bridge_coordinates(times: np.ndarray, t_reference: float):
    """(random-walk steps k at each point, drift fractions f_k, steps N to the closing of the cycle)."""
    n_steps = np.arange(1, times.size + 1, dtype=float)
    f = (times - t_reference) / (cycle_end(times, t_reference) - t_reference)
    return n_steps, f, times.size + 1.0


def strain_noise_prediction(times: Sequence[float], model: str = "independent", t_reference: float = 0.0, *,
                            source: str | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(rho_k, variance factor) per time point for a sequential fit: the expected strain noise of point k is
    rho_k times that of point k - 1, and what remains has covariance (variance factor) Sigma (module docstring).
    ``bridge-sequential`` and ``bridge-smoothed``: the conditional values of the bridge (rho_0 = 0: the
    reference frame has no noise); the other models: rho = 0 and their :func:`strain_noise_variances`."""
    v = strain_noise_variances(times, model, t_reference, source=source)
    rho = np.zeros(v.size)
    if model not in CONDITIONED_NOISE_MODELS or v.size < 2:
        return rho, v
    k, f, total = _bridge_coordinates(np.asarray(times, float), t_reference)
    j, fj, fk = k[:-1], f[:-1], f[1:]
    c = j - fk * j - fj * k[1:] + fj * fk * total  # Cov(e_(k-1), e_k) / Sigma
    rho[1:] = c / v[:-1]
    out = v.copy()
    out[1:] = v[1:] - c * c / v[:-1]
    return rho, out


def strain_noise_covariance(times: Sequence[float], model: str = "independent", t_reference: float = 0.0, *,
                            source: str | None = None) -> np.ndarray:
    """C (n_t x n_t) with Cov(e_j, e_k) = C_jk Sigma: the identity for ``independent``; for the bridge models
    c_jk = min(j, k) - f_k j - f_j k + f_j f_k N (module docstring), whose diagonal is
    :func:`strain_noise_variances`."""
    times = np.asarray(times, float)
    strain_noise_variances(times, model, t_reference, source=source)  # the model and the times checked
    if model == "independent":
        return np.eye(times.size)
    k, f, total = _bridge_coordinates(times, t_reference)
    return np.minimum.outer(k, k) - np.outer(k, f) - np.outer(f, k) + total * np.outer(f, f)


def strain_noise_conditional(times: Sequence[float], model: str, k: int, known: Sequence[int],
                             t_reference: float = 0.0, *, source: str | None = None) -> tuple[np.ndarray, float]:
    """(weights w over ``known``, variance factor) of point ``k``'s strain noise given the noise e_j of the
    points ``known`` (indices other than k): mean sum_j w_j e_j, covariance (variance factor) Sigma -- Gaussian
    conditioning on :func:`strain_noise_covariance`.  The models without conditioning, or no known point: no
    weights and the marginal v_k."""
    C = strain_noise_covariance(times, model, t_reference, source=source)
    known = [int(j) for j in known]
    if k in known:
        raise ValueError(f"point {k} cannot be conditioned on itself")
    if model not in CONDITIONED_NOISE_MODELS or not known:
        return np.zeros(len(known)), float(C[k, k])
    c = C[k, known]
    w = np.linalg.solve(C[np.ix_(known, known)], c)
    return w, float(C[k, k] - c @ w)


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


def strain_whitening(covariance: np.ndarray | None, measured: Sequence[bool],
                     variance: float = 1.0) -> sp.csr_matrix | None:
    """M (n_measured x n_measured), block-diagonal per segment, with |M d|^2 = sum_segments s d^T Sigma^-1 d / v
    over the measured entries of a segment-major (c, r, l) strain vector (``measured``: its finite entries);
    ``covariance`` None: Sigma = I; ``variance``: v of the point (:func:`strain_noise_variances`).  None when
    both are the identity (eq. 3.14's unweighted misfit)."""
    if covariance is None and variance == 1.0:
        return None
    if not (np.isfinite(variance) and variance > 0):
        raise InputError(f"strain noise variance factor {variance} must be > 0", field="strain_noise")
    mask = np.asarray(measured, bool).reshape(-1)
    if mask.size % N_DIRECTIONS:
        raise InputError(f"{mask.size} strains are not whole segments of (c, r, l)", field="strains")
    S = np.eye(N_DIRECTIONS) if covariance is None else np.asarray(covariance, float)
    s = np.trace(S) / N_DIRECTIONS / float(variance)
    blocks = []
    for seg in mask.reshape(-1, N_DIRECTIONS):
        if not seg.any():
            continue
        sub = S[np.ix_(seg, seg)]
        blocks.append(np.linalg.cholesky(s * np.linalg.inv(sub)).T)
    if not blocks:
        return sp.csr_matrix((0, 0))
    return sp.block_diag(blocks, format="csr")


__all__ = ["strain_covariance", "strain_whitening", "strain_noise_variances", "strain_noise_prediction", "cycle_end",
           "strain_noise_covariance", "strain_noise_conditional", "CONDITIONED_NOISE_MODELS",
           "TABLE_3_1_COVARIANCE",
           "NAMED_COVARIANCES", "STRAIN_NOISE_MODELS"]
