"""Residual analysis after a fit: where model and data disagree, measured against the noise.

A problem hands its fit over as :class:`Residuals`: one entry per measurement with the residual
r = model - data (in the measurement's units), a likelihood weight w (S = sum w r^2: 1 when all errors
have one size sigma, (sigma / sigma_i)^2-type ratios for measurements of different precision, so that
w_i r_i^2 / sigma^2 ~ chi^2_1 for each), the number of independent measurements, region labels (e.g.
``mode`` and ``range`` of a shear test, ``segment``, ``direction``, ``time`` of LV strains) and the
``sequence`` each entry belongs to, in measurement order (a curve: the runs test reads signs along it).

:func:`analyse` compares each region's misfit with what the noise can explain: the noise level sigma is
the known one when given (``Residuals.sigma``), else estimated from all residuals (S / (N - p)), and a
region disagrees when its chi-square test (S_region / sigma^2 against its n measurements) or its runs test
(systematic sign pattern along its curve) is significant at the Bonferroni-corrected level.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..errors import InputError
from .statistics import Significance, chi_square_test, combine_runs, noise_estimate, runs_test


@dataclass
class Residuals:
    """Residuals of one fit, one entry per measurement (see the module docstring)."""

    values: np.ndarray
    weights: np.ndarray
    labels: dict = field(default_factory=dict)  # name -> array of region labels, one per entry
    sequence: np.ndarray | None = None  # curve id of each entry, entries in measurement order within a curve
    sigma: float | None = None  # known noise level (units of values), or None
    units: str = ""
    n_effective: float | None = None  # independent measurements (default: the number of entries)
    floor: float = 0.0  # misfit of round-off size (e.g. 1e-20 sum w d^2): changes below it explain nothing

    def __post_init__(self):
        self.values = np.asarray(self.values, float).reshape(-1)
        self.weights = np.broadcast_to(np.asarray(self.weights, float), self.values.shape).copy()
        n = self.values.size
        if n == 0:
            raise InputError("no residuals to analyse", field="residuals")
        if not np.all(np.isfinite(self.values)) or not np.all(np.isfinite(self.weights)) or \
                np.any(self.weights < 0):
            raise InputError("residuals or weights are not finite / non-negative", field="residuals")
        self.labels = {k: np.asarray(v).reshape(-1) for k, v in self.labels.items()}
        for k, v in self.labels.items():
            if v.size != n:
                raise InputError(f"label '{k}' has {v.size} entries for {n} residuals", field="residuals")
        if self.sequence is not None:
            self.sequence = np.asarray(self.sequence).reshape(-1)
        if self.sigma is not None and not (math.isfinite(self.sigma) and self.sigma > 0):
            raise InputError(f"the noise level must be a positive number, got {self.sigma!r}", field="noise")
        if self.n_effective is None:
            self.n_effective = float(n)

    @property
    def misfit(self) -> float:
        """S = sum w r^2."""
        return float(np.sum(self.weights * self.values ** 2))

    def subset(self, mask) -> "Residuals":
        mask = np.asarray(mask, bool)
        frac = float(np.sum(mask)) / self.values.size
        return Residuals(self.values[mask], self.weights[mask], {k: v[mask] for k, v in self.labels.items()},
                         None if self.sequence is None else self.sequence[mask], self.sigma, self.units,
                         self.n_effective * frac, self.floor * frac)


@dataclass
class RegionMisfit:
    """Misfit of one region against the noise (``ratio`` ~ 1 for noise, >> 1 where the model is wrong)."""

    region: dict
    n: float
    misfit: float
    rms: float
    mean: float  # weighted mean residual (sign: model above data > 0)
    ratio: float  # S_region / (n sigma^2)
    chi_square: Significance
    runs: Significance
    disagrees: bool = False

    def to_dict(self) -> dict:
        return {"region": self.region, "n": self.n, "misfit": self.misfit, "rms": self.rms, "mean": self.mean,
                "ratio": self.ratio, "chi_square_p": self.chi_square.p_value, "runs_p": self.runs.p_value,
                "disagrees": self.disagrees}


@dataclass
class ResidualAnalysis:
    """The whole picture: noise level used, global tests and the per-region table."""

    misfit: float
    n_effective: float
    n_params: int
    sigma: float
    sigma_source: str  # "known" or "estimated"
    chi_square: Significance
    runs: Significance
    regions: list[RegionMisfit]
    by: tuple[str, ...]
    alpha: float

    @property
    def disagreeing(self) -> list[RegionMisfit]:
        return [r for r in self.regions if r.disagrees]

    def to_dict(self) -> dict:
        return {"misfit": self.misfit, "n_effective": self.n_effective, "n_params": self.n_params,
                "sigma": self.sigma, "sigma_source": self.sigma_source, "chi_square": self.chi_square.to_dict(),
                "runs": self.runs.to_dict(), "by": list(self.by), "alpha": self.alpha,
                "regions": [r.to_dict() for r in self.regions]}


def _sequence_runs(res: Residuals) -> Significance:
    if res.sequence is None:
        return runs_test(res.values)
    tests = [runs_test(res.values[res.sequence == s]) for s in _unique(res.sequence)]
    return combine_runs(tests) if len(tests) > 1 else tests[0]


def _unique(values) -> list:
    seen, out = set(), []
    for v in (values.tolist() if isinstance(values, np.ndarray) else values):
        if v not in seen:
            seen.add(v)
            out.append(v)
    return out


def analyse(res: Residuals, n_params: int, by=None, alpha: float = 0.01) -> ResidualAnalysis:
    """Per-region misfits against the noise level (see the module docstring).

    ``by``: the label names whose combinations are the regions (default: all labels); ``alpha``: the
    family-wise significance level (Bonferroni over the regions and the two tests).
    """
    by = tuple(res.labels) if by is None else tuple(by)
    for b in by:
        if b not in res.labels:
            raise InputError(f"unknown residual label '{b}'", field="by", fix=f"use {', '.join(res.labels)}")
    S = res.misfit
    if res.sigma is not None:
        sigma, source = float(res.sigma), "known"
    else:
        sigma, source = noise_estimate(S, res.n_effective, n_params), "estimated"
    sigma = max(sigma, 1e-300)
    chi = chi_square_test(S, sigma, res.n_effective - n_params)
    runs = _sequence_runs(res)
    keys = list(zip(*[res.labels[b].tolist() for b in by])) if by else [()] * res.values.size
    regions = []
    groups = _unique(keys) if by else [()]
    for key in groups:
        mask = np.array([k == key for k in keys]) if by else np.ones(res.values.size, bool)
        sub = res.subset(mask)
        n = float(sub.n_effective)
        Sr = sub.misfit
        wsum = max(float(np.sum(sub.weights)), 1e-300)
        rms = math.sqrt(Sr / wsum)
        mean = float(np.sum(sub.weights * sub.values) / wsum)
        regions.append(RegionMisfit(dict(zip(by, key)), n, Sr, rms, mean, Sr / (max(n, 1e-300) * sigma ** 2),
                                    chi_square_test(Sr, sigma, n), _sequence_runs(sub)))
    level = alpha / max(2 * len(regions), 1)
    for r in regions:
        r.disagrees = bool(r.chi_square.p_value < level or r.runs.p_value < level)
    return ResidualAnalysis(S, float(res.n_effective), int(n_params), sigma, source, chi, runs, regions, by, alpha)


__all__ = ["Residuals", "RegionMisfit", "ResidualAnalysis", "analyse"]
