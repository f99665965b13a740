"""Model-discrepancy discovery on the shear cube: which strain-energy terms the data ask for.

The catalogue (:data:`SHEAR_CANDIDATES`) holds the terms of :data:`~cardiac_nlp.materials.laws.INVARIANT_TERMS`
that the starting law lacks: the sheet family I4s and the fibre-sheet coupling I8fs of the orthotropic
Holzapfel-Ogden law (missing from a transversely isotropic fit), the invariants beyond it -- the
sheet-normal family I4n, the couplings I8fn and I8sn, an I2 term (so that the result can be set beside the
four-term I2/I4f/I4n/I8fs model that constitutive neural networks found for human myocardium, Martonova et
al. 2024) -- and compressibility.  Each term's amplitude a_e (kPa, >= 0: one-sided) is theta_e; its exponent
b_e is held at a nominal value for the score (the data cannot see b_e while a_e = 0) and freed by the
confirmation refit.

Every model is the one law ``ho-ti+s+fs+n+fn+sn+i2+vol`` (all terms) with the amplitudes of absent terms fixed at
0, so one adjoint pass of the force Jacobian (:class:`~cardiac_nlp.experiments.shear.model.FEShearModel`:
one adjoint solve per state gives d force / d all 17 parameters) prices every candidate.  The misfit is
ordinary least squares over the measured points (``sampling="data"`` of
:class:`~cardiac_nlp.experiments.shear.problem.ShearFitProblem`: each measurement counted once, the
likelihood of independent errors); the thesis's eq. 2.15 misfit I (mN, G Gauss points) is reported beside
it.  Regions of the residual maps: mode x shear range (:data:`RANGES`: thirds of each mode's range).

Compressibility is in the catalogue for completeness, and the report shows it as unseen: with the
incompressible formulation (J = 1 enforced, the law evaluated on C-bar) its column is zero.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Mapping

import numpy as np

from ...discovery.candidates import Candidate
from ...discovery.loop import DiscoveryProblem, Fit
from ...discovery.residuals import Residuals
from ...discovery.scoring import Linearisation, Score
from ...errors import InputError
from ...materials.laws import INVARIANT_BASES, INVARIANT_TERMS, InvariantLaw, get_law
from ...nlp.controls import Controls
from ...nlp.minimize import minimize
from ...nlp.reduced import Evaluation, ReducedFunctional
from ..parameter_sets import get_parameter_set
from .data import ShearData
from .problem import DEFAULT_GAUSS, ShearFitProblem

#: the law every discovery model is a restriction of
FULL_LAW = "ho-ti+s+fs+n+fn+sn+i2+vol"
#: exponents held while an amplitude is scored at 0: Holzapfel & Ogden 2009 where the term is theirs
NOMINAL_EXPONENTS = {"b": 8.023, "b_f": 16.026, "b_s": 11.120, "b_fs": 11.436, "b_n": 10.0, "b_fn": 10.0,
                     "b_sn": 10.0, "b_2": 10.0}
#: shear ranges of the residual maps: thirds of each mode's measured range
RANGES = ("low shear", "mid shear", "high shear")
#: noise models of the likelihood (see :class:`ShearDiscovery`)
NOISE_MODELS = ("absolute", "relative")
#: relative weights 1 / max(|t|, floor)^2 with floor = this fraction of the mode's largest force
RELATIVE_FLOOR = 0.05
#: relative misfit of round-off size (forces to ~1e-10 relative: the Newton tolerances)
ROUND_OFF = 1e-20
#: upper bound of a freed exponent (exp(b x) overflows the forward solves far beyond)
EXPONENT_UPPER = 100.0

_EXPLAIN = {
    "s": ("sheet", "a sheet family that bears load when stretched along s (I4s): raises the SF and SN modes",
          "modes SF, SN"),
    "fs": ("fibre-sheet", "fibre-sheet shear coupling (I8fs): raises the FS and SF modes", "modes FS, SF"),
    "n": ("sheet-normal", "a sheet-normal family in tension (I4n): raises the NF and NS modes", "modes NF, NS"),
    "fn": ("fibre-normal", "fibre-normal shear coupling (I8fn): raises the FN and NF modes", "modes FN, NF"),
    "sn": ("sheet-normal-coupling", "sheet-normal shear coupling (I8sn): raises the SN and NS modes",
           "modes SN, NS"),
    "i2": ("I2", "an isotropic term in the second invariant I2 (in simple shear I2 = I1: it can only differ "
                 "from the I1 term by its exponent)", "all modes"),
    "vol": ("compressibility", "a volumetric penalty kappa/2 (J - 1)^2 (unseen while the model is "
                               "incompressible)", "volume change"),
}


def shear_candidates(terms=("s", "fs", "n", "fn", "sn", "i2", "vol")) -> list[Candidate]:
    """One candidate per invariant term (see the module docstring)."""
    out = []
    for key in terms:
        t = INVARIANT_TERMS[key]
        name, explanation, where = _EXPLAIN[key]
        freed = () if t.exponent is None else (t.exponent,)
        out.append(Candidate(name, "constitutive", explanation, (t.amplitude,), (0.0,), (math.inf,), freed, where,
                             family=t.invariant))
    return out


SHEAR_CANDIDATES = shear_candidates()
_CANDIDATE_TERM = {c.name: k for c, k in zip(SHEAR_CANDIDATES, ("s", "fs", "n", "fn", "sn", "i2", "vol"))}


@dataclass(frozen=True)
class ShearModelSpec:
    """A restriction of :data:`FULL_LAW` to ``terms``: their parameters are fitted, the others fixed."""

    terms: tuple[str, ...]
    values: Mapping = field(default_factory=dict)  # parameter values by name (start or fit)

    @property
    def label(self) -> str:
        base = "ho" if all(t in self.terms for t in ("s", "fs")) else "ho-ti"
        base_terms = ("iso", "f", "s", "fs") if base == "ho" else ("iso", "f")
        extra = [t for t in INVARIANT_TERMS if t in self.terms and t not in base_terms]
        return "+".join([base] + extra)

    def free_names(self) -> tuple[str, ...]:
        return tuple(p for t in INVARIANT_TERMS if t in self.terms for p in INVARIANT_TERMS[t].parameter_names)


class ShearRestriction(ReducedFunctional):
    """The misfit of a shear problem on :data:`FULL_LAW` over the free parameters only (others fixed)."""

    supports_gauss_newton = True
    eager_gradient = True

    def __init__(self, problem: ShearFitProblem, free: tuple[str, ...], fixed: Mapping[str, float],
                 lower, upper):
        super().__init__(Controls(free, lower, upper))
        self.problem = problem
        self.free = tuple(free)
        self.index = np.array([problem.param_names.index(k) for k in free])
        self.base = problem.param_vector({**{k: 0.0 for k in problem.param_names}, **fixed})
        self.stats = problem.stats

    def full(self, m) -> np.ndarray:
        x = self.base.copy()
        x[self.index] = np.asarray(m, float)
        return x

    def compute(self, m, *, gradient: bool, gauss_newton: bool) -> Evaluation:
        ev = self.problem.misfit_evaluation(self.full(m), jacobian=True)
        i = self.index
        return Evaluation(ev.I2, ev.gradient[i], ev.gauss_newton[np.ix_(i, i)], report={"S_mN2": ev.I2})


class ShearDiscovery(DiscoveryProblem):
    """The shear cube as a :class:`~cardiac_nlp.discovery.loop.DiscoveryProblem` (module docstring).

    Parameters
    ----------
    data:
        the measurements.
    model_kind, n:
        ``homogeneous`` or ``fe`` (N elements per edge).
    law:
        the starting law: ``ho-ti``, ``ho`` or a base with terms (``ho-ti+n``).
    init:
        starting parameters of the first fit (a set name or a mapping; default ho2009).
    noise:
        the measurement noise sigma when known (mN; a fraction of the force with the ``relative`` noise
        model); else it is estimated from the residuals.
    noise_model:
        ``absolute`` -- errors of one size sigma everywhere (digitisation, a load cell's resolution): ordinary
        least squares; ``relative`` -- errors proportional to the force (sigma |t_i|): weights 1 / t_i^2,
        floored at :data:`RELATIVE_FLOOR` of the mode's largest force.
    candidates:
        the catalogue (default :data:`SHEAR_CANDIDATES`).
    options:
        IPOPT options of every fit.
    """

    region_by = ("mode", "range")
    units = "mN"

    def __init__(self, data: ShearData, model_kind: str = "homogeneous", n: int = 1, law: str = "ho-ti", *,
                 init="ho2009", noise: float | None = None, noise_model: str = "absolute", candidates=None,
                 gauss: int = DEFAULT_GAUSS,
                 model_options: Mapping | None = None, options: Mapping | None = None):
        start_law = get_law(law)
        if isinstance(start_law, InvariantLaw):
            terms = start_law.base_terms + start_law.extra_terms
        elif start_law.name in INVARIANT_BASES:
            terms = INVARIANT_BASES[start_law.name]
        else:
            raise InputError(f"discovery on the shear cube starts from a Holzapfel-Ogden-type law, not '{law}'",
                             field="law", fix="use ho-ti, ho or e.g. ho-ti+n")
        if "vol" in terms:
            raise InputError("the starting law may not contain the volumetric term", field="law")
        if noise is not None and not (isinstance(noise, (int, float)) and math.isfinite(noise) and noise > 0):
            raise InputError(f"the noise level must be a positive number of mN, got {noise!r}", field="noise")
        self.problem = ShearFitProblem(data, model_kind, n, FULL_LAW, gauss=gauss, model_options=model_options,
                                       sampling="data")
        if noise_model not in NOISE_MODELS:
            raise InputError(f"unknown noise model '{noise_model}'", field="noise_model",
                             fix=f"use {' or '.join(NOISE_MODELS)}")
        self.noise_model = noise_model
        if noise_model == "relative":
            for md, (c, _, t) in list(self.problem.points.items()):
                floor = RELATIVE_FLOOR * max(float(np.max(np.abs(t))), 1e-300)
                self.problem.points[md] = (c, 1.0 / np.maximum(np.abs(t), floor) ** 2, t)
        self.gauss_problem = ShearFitProblem(data, model_kind, n, FULL_LAW, gauss=gauss,
                                             model_options=model_options, eager_gradient=False)
        self.gauss_problem.model = self.problem.model  # one FE model (meshes, factorisations) for both
        self.noise = None if noise is None else float(noise)
        self.catalogue = list(SHEAR_CANDIDATES if candidates is None else candidates)
        self.options = {"max_iter": 150, "tol": 1e-10, "acceptable_tol": 1e-8, **dict(options or {})}
        self.start_terms = tuple(terms)
        self.title = f"shear ({self.problem.label}, {data.source})"
        if isinstance(init, Mapping):
            values = dict(init)
        else:
            values = get_parameter_set(str(init), "ho")
        self.init = {**NOMINAL_EXPONENTS, **{k: v for k, v in values.items()}}
        self.lower_default = float(self.problem.lower[0])

    # -- models ------------------------------------------------------------------------------------------
    def initial_model(self) -> ShearModelSpec:
        return ShearModelSpec(self.start_terms, dict(self.init))

    def candidates(self, model: ShearModelSpec) -> list[Candidate]:
        return [c for c in self.catalogue if _CANDIDATE_TERM[c.name] not in model.terms]

    def extend(self, model: ShearModelSpec, candidate: Candidate) -> ShearModelSpec:
        return ShearModelSpec(model.terms + (_CANDIDATE_TERM[candidate.name],), dict(model.values))

    def _fixed(self, model: ShearModelSpec) -> dict:
        fixed = {}
        for key, t in INVARIANT_TERMS.items():
            if key in model.terms:
                continue
            fixed[t.amplitude] = 0.0
            if t.exponent is not None:
                fixed[t.exponent] = NOMINAL_EXPONENTS[t.exponent]
        return fixed

    def _bounds(self, free):
        base = {"a", "b", "a_f", "b_f"}
        lo, hi = [], []
        for k in free:
            term = self.problem.model.law.term_of(k)
            if k in base:
                lo.append(self.lower_default)
                hi.append(math.inf)
            elif k == term.amplitude:
                lo.append(0.0)
                hi.append(math.inf)
            else:
                lo.append(self.lower_default)
                hi.append(EXPONENT_UPPER)
        return np.array(lo), np.array(hi)

    def restriction(self, model: ShearModelSpec) -> ShearRestriction:
        free = model.free_names()
        lo, hi = self._bounds(free)
        fixed = self._fixed(model)
        fixed.update({k: model.values.get(k, self.init.get(k, 1.0)) for k in free})
        return ShearRestriction(self.problem, free, fixed, lo, hi)

    def fit(self, model: ShearModelSpec, start: dict | None = None) -> Fit:
        rf = self.restriction(model)
        values = {**self.init, **dict(model.values), **dict(start or {})}
        m0 = rf.controls.clip(np.array([float(values[k]) for k in rf.free]))
        ref = np.maximum(np.abs(m0), 1e-2)
        res = minimize(rf, m0, method="ipopt", hessian="gauss-newton", scaling="ref", reference=ref,
                       options=self.options)
        params = {k: float(v) for k, v in res.params.items()}
        spec = ShearModelSpec(model.terms, {**dict(model.values), **params})
        full = rf.full(rf.controls.join(params))
        ev = self.problem.misfit_evaluation(full, jacobian=True)
        residuals = self._residuals(ev)
        I_mN = self.gauss_problem.misfit_evaluation(full, jacobian=False).I_mN
        res.report.update({"I_mN": I_mN, "S_mN2": ev.I2})
        return Fit(spec, res, residuals, len(rf.free), spec.label, params)

    def _residuals(self, ev) -> Residuals:
        values, modes, ranges, seq = [], [], [], []
        for md in self.problem.modes:
            c = self.problem.points[md][0]
            top = float(c[-1]) if c.size else 1.0
            third = np.minimum((3 * c / top).astype(int), 2) if top > 0 else np.zeros(c.size, int)
            values.append(ev.residuals[md])
            modes += [md] * c.size
            ranges += [RANGES[k] for k in third]
            seq += [md] * c.size
        weights = np.concatenate([self.problem.points[md][1] for md in self.problem.modes])
        data = np.concatenate([self.problem.points[md][2] for md in self.problem.modes])
        return Residuals(np.concatenate(values), weights, {"mode": np.array(modes), "range": np.array(ranges)},
                         np.array(seq), self.noise, "mN", n_effective=float(weights.size),
                         floor=ROUND_OFF * float(np.sum(weights * data ** 2)))

    def linearise(self, fit: Fit, candidates) -> Linearisation:
        rf = self.restriction(fit.model)
        m = rf.controls.join(fit.params)
        ev = self.problem.misfit_evaluation(rf.full(m), jacobian=True)
        J = np.vstack([ev.jacobians[md] for md in self.problem.modes])
        names = self.problem.param_names
        cols = {c.name: J[:, [names.index(p) for p in c.parameters]] for c in candidates}
        return Linearisation(fit.residuals, J[:, rf.index], cols, rf.controls.lower - m, rf.controls.upper - m,
                             rf.free)

    def start(self, fit: Fit, score: Score) -> dict:
        out = dict(fit.params)
        a = fit.params.get("a", 1.0)
        for k, v in zip(score.candidate.parameters, score.step.tolist()):
            out[k] = max(float(v), 1e-3 * a)
        for k in score.candidate.freed:
            out[k] = NOMINAL_EXPONENTS.get(k, 10.0)
        return out

    def describe_fit(self, fit: Fit) -> dict:
        return {"I_mN": fit.result.report.get("I_mN"), "law": fit.label, "noise_model": self.noise_model,
                "eq_2_15_gauss_points": self.gauss_problem.gauss}

    # -- figures -----------------------------------------------------------------------------------------
    def curves(self, fit: Fit) -> dict:
        """Per mode: data points and the model forces at them (for figures)."""
        rf = self.restriction(fit.model)
        ev = self.problem.misfit_evaluation(rf.full(rf.controls.join(fit.params)), jacobian=False)
        return {md: {"shear": self.problem.points[md][0], "data_mN": self.problem.points[md][2],
                     "model_mN": ev.forces[md]} for md in self.problem.modes}

    def figures(self, result, folder) -> list:
        from ...reports.figures import pyplot, save_figure

        first, last = result.initial, result.final
        modes = self.problem.modes
        fig, axes = pyplot().subplots(2, 3, figsize=(12, 6.5))
        c0, c1 = self.curves(first), self.curves(last)
        for ax, md in zip(np.ravel(axes), modes):
            d = c0[md]
            ax.plot(d["shear"], d["data_mN"], "ko", ms=3, label="data")
            ax.plot(d["shear"], d["model_mN"], "C3--", label=f"start: {first.label}")
            ax.plot(d["shear"], c1[md]["model_mN"], "C0-", label=f"final: {last.label}")
            ax.set_title(md)
            ax.set_xlabel("amount of shear")
            ax.set_ylabel("force (mN)")
            ax.grid(alpha=0.3)
        np.ravel(axes)[0].legend(fontsize=8)
        fig.suptitle(f"shear data and models before/after discovery ({self.problem.label})")
        fig.tight_layout()
        path = folder / "discovery_curves.png"
        save_figure(fig, path)
        return [path]


__all__ = ["ShearDiscovery", "ShearModelSpec", "ShearRestriction", "SHEAR_CANDIDATES", "shear_candidates",
           "FULL_LAW", "NOMINAL_EXPONENTS"]
