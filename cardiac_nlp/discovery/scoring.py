"""Score tests of candidate effects at theta_e = 0 with the Gauss-Newton curvature, and collinearity groups.

At a fit of the current model (parameters m, residuals r, weights W) a problem gives a
:class:`Linearisation`: the residual Jacobian J_m = dr/dm and, for every candidate e, J_e = dr/dtheta_e at
theta_e = 0 -- all from the adjoint solves of one pass (the derivative of the misfit is
g_e = dS/dtheta_e = 2 J_e^T W r).  The Gauss-Newton model of the misfit of the extended model is

    S(m + dm, theta_e) ~ || W^(1/2) (r + J_m dm + J_e theta_e) ||^2,

and :func:`score_candidates` minimises it over dm (within the bounds of m) and theta_e (within the
candidate's bounds: one-sided for stiffnesses) by bounded linear least squares.  The predicted reduction
dS_e = S_lin(current) - S_lin(extended) is the score-test statistic (the Gauss-Newton form of Rao's score
test, g_e^T (Schur complement of the GN matrix)^-1 g_e / 2 for an interior step): with the noise level
sigma known dS_e / sigma^2 ~ chi^2_k under "no such effect", else the F statistic with sigma^2 estimated
from the extended fit.  A reduction below ``Residuals.floor`` (round-off of the forward model) is no
evidence at all, whatever the statistic of an exact fit would say.  p-values are Bonferroni-corrected over the candidates scored.

Collinearity: the effect of candidate e on the residuals that the current model cannot mimic is
P J_e (P = W-orthogonal projection off the columns of J_m), along the predicted step (for a zero step:
the direction of a positive theta_e).  ``visibility``
||P J_e|| / ||J_e|| ~ 0 means the current model absorbs the effect, 0 exactly that the data do not see it at
all (a column below round-off of the model's own columns), and
candidates whose effect vectors have cos >= ``collinearity`` (|cos| unless both are one-sided, see
:func:`effect_cosines`) form one group: the data cannot tell them
apart, and the report names the group.  Two one-sided candidates with cos <= -``collinearity`` are
``opposite``: the data see only their difference (adding one is removing the other).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy import stats
from scipy.optimize import lsq_linear

from ..errors import InputError
from .candidates import Candidate
from .residuals import Residuals

#: a candidate whose effect the current model mimics to within this fraction is "invisible"
INVISIBLE = 1e-6


@dataclass
class Linearisation:
    """Residuals, free-parameter Jacobian and candidate columns at a fit (see the module docstring)."""

    residuals: Residuals
    jacobian: np.ndarray  # (N, p) dr/dm of the free parameters
    columns: dict  # candidate name -> (N, k_e) dr/dtheta_e at theta_e = 0
    lower_step: np.ndarray | None = None  # bounds of dm (lower - m, upper - m), default unbounded
    upper_step: np.ndarray | None = None
    parameter_names: tuple = ()

    def __post_init__(self):
        n = self.residuals.values.size
        self.jacobian = np.asarray(self.jacobian, float).reshape(n, -1)
        p = self.jacobian.shape[1]
        self.lower_step = np.full(p, -np.inf) if self.lower_step is None else np.asarray(self.lower_step, float)
        self.upper_step = np.full(p, np.inf) if self.upper_step is None else np.asarray(self.upper_step, float)
        self.columns = {k: np.asarray(v, float).reshape(n, -1) for k, v in self.columns.items()}
        for k, v in self.columns.items():
            if not np.all(np.isfinite(v)):
                raise InputError(f"the derivative of the residuals w.r.t. candidate {k} is not finite",
                                 field="candidates")


@dataclass
class Score:
    """The score test of one candidate (see the module docstring)."""

    candidate: Candidate
    gradient: np.ndarray  # dS/dtheta_e at theta_e = 0
    predicted_misfit: float
    reduction: float
    statistic: float
    p_value: float
    p_adjusted: float
    significant: bool
    step: np.ndarray  # predicted theta_e
    visibility: float
    effect: np.ndarray = field(repr=False, default=None)  # P J_e theta_e (or P J_e[:, 0] for a zero step)
    group: tuple = ()
    opposite: tuple = ()  # one-sided candidates whose effect is the negative of this one's (cos <= -threshold)
    rank: int = 0

    @property
    def name(self) -> str:
        return self.candidate.name

    def to_dict(self) -> dict:
        return {"effect": self.name, "kind": self.candidate.kind, "where": self.candidate.where,
                "gradient": self.gradient.tolist(), "predicted_misfit": self.predicted_misfit,
                "score": self.reduction, "statistic": self.statistic, "p_value": self.p_value,
                "p_adjusted": self.p_adjusted, "significant": self.significant,
                "predicted_step": dict(zip(self.candidate.parameters, self.step.tolist())),
                "visibility": self.visibility, "group": list(self.group), "opposite": list(self.opposite),
                "rank": self.rank}


def _solve(A, b, lo, hi):
    """min ||A x - b|| within [lo, hi] with column scaling; returns x and the residual norm squared."""
    if A.shape[1] == 0:
        return np.zeros(0), float(b @ b)
    norms = np.linalg.norm(A, axis=0)
    scale = np.where(norms > 0, norms, 1.0)
    As = A / scale
    lo_s, hi_s = lo * scale, hi * scale
    if np.all(~np.isfinite(lo_s)) and np.all(~np.isfinite(hi_s)):
        xs = np.linalg.lstsq(As, b, rcond=1e-12)[0]
    else:
        xs = lsq_linear(As, b, bounds=(lo_s, hi_s), method="bvls", lsmr_tol="auto").x
    x = xs / scale
    r = A @ x - b
    return x, float(r @ r)


def _project_out(Wj, Q):
    return Wj - Q @ (Q.T @ Wj) if Q.shape[1] else Wj


def score_candidates(lin: Linearisation, candidates, *, alpha: float = 0.01, n_params: int | None = None,
                     collinearity: float = 0.99) -> list[Score]:
    """Score every candidate (see the module docstring); returns the scores ranked by predicted reduction."""
    res = lin.residuals
    sw = np.sqrt(res.weights)
    b = -sw * res.values
    Jm = sw[:, None] * lin.jacobian
    p = Jm.shape[1] if n_params is None else int(n_params)
    _, S0 = _solve(Jm, b, lin.lower_step, lin.upper_step)
    # orthonormal basis of the current model's directions (free parameters off their bounds)
    free = ~((lin.lower_step >= 0) & (lin.upper_step <= 0))
    Jf = Jm[:, free]
    if Jf.shape[1]:
        U, s, _ = np.linalg.svd(Jf, full_matrices=False)
        Q = U[:, s > s[0] * 1e-10] if s.size and s[0] > 0 else U[:, :0]
    else:
        Q = np.zeros((Jm.shape[0], 0))
    # columns below round-off of the model's own columns: the data do not see the effect at all
    scale_floor = 1e-12 * max(float(np.max(np.linalg.norm(Jm, axis=0))) if Jm.size else 0.0, 1e-300)
    cands = list(candidates)
    scores = []
    n_tests = max(len(cands), 1)
    for c in cands:
        if c.name not in lin.columns:
            raise InputError(f"no derivative for candidate {c.name}", field="candidates")
        Je = sw[:, None] * lin.columns[c.name]
        k = Je.shape[1]
        if k != len(c.parameters):
            raise InputError(f"candidate {c.name}: {k} columns for {len(c.parameters)} parameters",
                             field="candidates")
        A = np.hstack([Jm, Je])
        lo = np.concatenate([lin.lower_step, np.asarray(c.lower, float)])
        hi = np.concatenate([lin.upper_step, np.asarray(c.upper, float)])
        x, S1 = _solve(A, b, lo, hi)
        step = x[Jm.shape[1]:]
        drop = max(S0 - S1, 0.0)
        PJ = _project_out(Je, Q)
        norm_full = float(np.linalg.norm(Je))
        visibility = float(np.linalg.norm(PJ) / norm_full) if norm_full > scale_floor else 0.0
        effect = PJ @ step if np.any(step != 0) else PJ[:, 0]
        dof2 = max(res.n_effective - p - k, 1.0)
        if visibility < INVISIBLE or drop <= res.floor:
            stat, pval = 0.0, 1.0
        elif res.sigma is not None:
            stat = drop / res.sigma ** 2
            pval = float(stats.chi2.sf(stat, k))
        else:
            s2 = max(S1, res.floor, 1e-300) / dof2
            stat = (drop / k) / s2
            pval = float(stats.f.sf(stat, k, dof2))
        padj = min(1.0, pval * n_tests)
        grad = 2.0 * (lin.columns[c.name].T @ (res.weights * res.values))
        scores.append(Score(c, grad, S1, drop, float(stat), pval, padj, bool(padj < alpha), step, visibility,
                            effect))
    _groups(scores, collinearity)
    scores.sort(key=lambda s: (-s.reduction, s.name))
    for i, s in enumerate(scores):
        s.rank = i + 1
    return scores


def effect_cosines(scores: list[Score]) -> np.ndarray:
    """Cosines between the candidates' effect vectors (1: the data cannot tell them apart).

    Two one-sided candidates (stiffnesses that may only be added) mimic each other only with the same sign
    (cos -> +1); otherwise |cos| counts, as a negative theta can undo the opposite effect.
    """
    E = np.array([s.effect for s in scores], float)
    nrm = np.linalg.norm(E, axis=1)
    En = E / np.where(nrm > 0, nrm, 1.0)[:, None]
    C = En @ En.T
    sided = np.array([s.candidate.one_sided for s in scores], bool)
    both = sided[:, None] & sided[None, :]
    C = np.where(both, C, np.abs(C))
    C[nrm == 0, :] = 0.0
    C[:, nrm == 0] = 0.0
    return C


def _groups(scores: list[Score], threshold: float) -> None:
    """Connected components of |cos| >= threshold among visible candidates, stored in ``Score.group``."""
    visible = [s for s in scores if s.visibility >= INVISIBLE]
    if not visible:
        return
    C = effect_cosines(visible)
    n = len(visible)
    label = list(range(n))

    def find(i):
        while label[i] != i:
            label[i] = label[label[i]]
            i = label[i]
        return i

    for i in range(n):
        for j in range(i + 1, n):
            if C[i, j] >= threshold:
                label[find(i)] = find(j)
    comps: dict[int, list[str]] = {}
    for i in range(n):
        comps.setdefault(find(i), []).append(visible[i].name)
    for i, s in enumerate(visible):
        members = comps[find(i)]
        s.group = tuple(members) if len(members) > 1 else ()
        s.opposite = tuple(visible[j].name for j in range(n) if j != i and C[i, j] <= -threshold)


def significance_level(alpha: float, n_tests: int) -> float:
    """The Bonferroni level of one of n tests."""
    return alpha / max(int(n_tests), 1)


__all__ = ["Linearisation", "Score", "score_candidates", "effect_cosines", "significance_level", "INVISIBLE"]
