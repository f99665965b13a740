"""The statistical yardsticks of model discrepancy: noise level, chi-square and runs tests, nested-model tests.

All of them read a weighted least-squares misfit S = sum_i w_i r_i^2 of N_eff independent measurements whose
errors have a common standard deviation sigma (in the units of r).  With sigma known (the noise level of
the instrument, or of synthetic data) the tests use the chi-square distribution of S / sigma^2; without it,
sigma^2 is estimated from the residuals of the larger model (S / (N_eff - p)) and the tests become F tests.

* :func:`noise_estimate` -- sigma from the residuals of a fit with p parameters;
* :func:`chi_square_test` -- is S larger than N_eff - p measurements of noise sigma can explain?
* :func:`runs_test` -- Wald-Wolfowitz runs of residual signs along a curve: too few runs mean the residuals
  follow a systematic pattern rather than noise, whatever their size;
* :func:`nested_test` -- the likelihood-ratio test of a model with k more parameters (chi-square with sigma
  known, the F test otherwise);
* :func:`information_criteria` -- AIC and BIC of a least-squares fit (Gaussian likelihood, profiled sigma
  when unknown).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import stats


def noise_estimate(S: float, n_effective: float, n_params: int) -> float:
    """sigma^2 = S / (N_eff - p) of a least-squares fit (the unbiased estimate when the model is right)."""
    dof = max(float(n_effective) - int(n_params), 1.0)
    return math.sqrt(max(float(S), 0.0) / dof)


@dataclass
class Significance:
    """A statistic, its null distribution and its p-value (small: the data disagree with the null)."""

    name: str
    statistic: float
    p_value: float
    dof: float | tuple
    detail: str = ""

    def to_dict(self) -> dict:
        return {"test": self.name, "statistic": self.statistic, "p_value": self.p_value,
                "dof": list(self.dof) if isinstance(self.dof, tuple) else self.dof, "detail": self.detail}


def chi_square_test(S: float, sigma: float, dof: float) -> Significance:
    """P(chi^2_dof >= S / sigma^2): the probability that noise of level sigma gives a misfit this large."""
    chi2 = float(S) / float(sigma) ** 2
    dof = max(float(dof), 1.0)
    return Significance("chi-square", chi2, float(stats.chi2.sf(chi2, dof)), dof,
                      f"S/sigma^2 = {chi2:.4g} for {dof:g} degrees of freedom")


def runs_test(values) -> Significance:
    """Wald-Wolfowitz runs test of the signs of ``values`` (in measurement order), one-sided: too few runs.

    The statistic is the normal score z = (R - E R) / sd R of the number of runs R; p = P(Z <= z).  Zeros
    are dropped; with fewer than two signs of each kind the test cannot see anything (p = 1).
    """
    v = np.asarray(values, float)
    v = v[np.isfinite(v) & (v != 0)]
    pos = int(np.sum(v > 0))
    neg = int(np.sum(v < 0))
    n = pos + neg
    if pos < 2 or neg < 2:
        return Significance("runs", 0.0, 1.0, float(n), "fewer than two residuals of each sign")
    runs = 1 + int(np.sum(np.sign(v[1:]) != np.sign(v[:-1])))
    mean = 2.0 * pos * neg / n + 1.0
    var = 2.0 * pos * neg * (2.0 * pos * neg - n) / (n ** 2 * (n - 1.0))
    z = (runs - mean) / math.sqrt(var) if var > 0 else 0.0
    return Significance("runs", float(z), float(stats.norm.cdf(z)), float(n),
                      f"{runs} runs of signs, {mean:.1f} expected from noise")


def combine_runs(tests: list[Significance]) -> Significance:
    """Stouffer's combination of independent runs tests (several curves) into one."""
    usable = [t for t in tests if t.dof >= 4 and t.detail != "fewer than two residuals of each sign"]
    if not usable:
        return Significance("runs", 0.0, 1.0, 0.0, "no curve with enough residuals of each sign")
    z = float(sum(t.statistic for t in usable) / math.sqrt(len(usable)))
    return Significance("runs", z, float(stats.norm.cdf(z)), float(sum(t.dof for t in usable)),
                      f"{len(usable)} curves combined (Stouffer)")


def nested_test(S_small: float, S_large: float, n_effective: float, p_large: int, k: int,
                sigma: float | None = None) -> Significance:
    """Likelihood-ratio test of the larger of two nested least-squares models (k extra parameters).

    With ``sigma`` known: (S_small - S_large) / sigma^2 ~ chi^2_k.  Otherwise the F test
    ((S_small - S_large) / k) / (S_large / (N_eff - p_large)) ~ F(k, N_eff - p_large).
    """
    k = max(int(k), 1)
    drop = max(float(S_small) - float(S_large), 0.0)
    if sigma is not None:
        chi2 = drop / float(sigma) ** 2
        return Significance("likelihood-ratio", chi2, float(stats.chi2.sf(chi2, k)), float(k),
                          f"(S0 - S1)/sigma^2 with sigma = {sigma:.4g}")
    dof2 = max(float(n_effective) - int(p_large), 1.0)
    if S_large <= 0:
        return Significance("F", math.inf, 0.0, (float(k), dof2), "the larger model fits exactly")
    F = (drop / k) / (float(S_large) / dof2)
    return Significance("F", float(F), float(stats.f.sf(F, k, dof2)), (float(k), dof2),
                      "((S0 - S1)/k) / (S1/(N - p1))")


def information_criteria(S: float, n_effective: float, k: int, sigma: float | None = None) -> dict:
    """AIC and BIC (smaller is better) of a least-squares fit with k parameters.

    -2 log L is S / sigma^2 with sigma known, N log(S / N) with sigma profiled out (constants dropped: only
    differences between models of the same data mean anything).
    """
    n = float(n_effective)
    if sigma is not None:
        m2ll = float(S) / float(sigma) ** 2
    else:
        m2ll = n * math.log(max(float(S), 1e-300) / n)
    return {"aic": m2ll + 2.0 * k, "bic": m2ll + k * math.log(max(n, 1.0)), "minus_2_log_likelihood": m2ll}


__all__ = ["noise_estimate", "Significance", "chi_square_test", "runs_test", "combine_runs", "nested_test",
           "information_criteria"]
