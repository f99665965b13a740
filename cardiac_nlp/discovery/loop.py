"""The discovery loop: fit -> analyse residuals -> score candidates -> confirm by refits -> add the winner.

A problem plugs in by subclassing :class:`DiscoveryProblem` (the shear cube in
:mod:`cardiac_nlp.experiments.shear.discovery`, the LV in :mod:`cardiac_nlp.experiments.lv.discovery`); its
models are opaque to the loop, which only asks to fit one, to linearise a fit with respect to the
candidates not yet in it (one adjoint pass), and to extend a model by a candidate.

Every round of :func:`discover`

1. analyses the residuals of the current fit per region against the noise (:mod:`.residuals`);
2. scores every remaining candidate at theta_e = 0 (:func:`~.scoring.score_candidates`: adjoint
   derivative, Gauss-Newton predicted misfit reduction, score test, Bonferroni over the candidates) and
   groups those the data cannot tell apart;
3. refits the model extended by each of the ``confirm`` best significant candidates (and the members of
   their collinearity groups), and tests each refit against the current fit: the likelihood-ratio (F) test
   of the nested models at the Bonferroni level, and BIC, so that the extra parameters must pay for
   themselves;
4. adds the accepted refit with the smallest misfit.  Accepted refits whose misfits differ from it by less
   than the noise can explain (the 95 % chi-square_1 quantile of sigma^2) and that are collinear with it,
   or no longer significant in the next round, are alternatives the data cannot tell apart: the step names
   them (``ambiguous_with``) instead of presenting the winner as the only explanation.

It stops when no candidate is significant, no refit is accepted, or after ``max_steps`` additions.
"""
from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np
from scipy import stats

from ..errors import ConvergenceError, InputError
from ..nlp.result import FitResult, jsonable
from .candidates import Candidate, check_catalogue
from .residuals import ResidualAnalysis, Residuals, analyse
from .scoring import Linearisation, Score, score_candidates, significance_level
from .statistics import Significance, information_criteria, nested_test, noise_estimate

log = logging.getLogger(__name__)


@dataclass
class Fit:
    """One fitted model: the problem's model object, the optimiser's result and the residuals."""

    model: Any
    result: FitResult
    residuals: Residuals
    n_params: int
    label: str
    params: dict = field(default_factory=dict)

    @property
    def misfit(self) -> float:
        return self.residuals.misfit

    @property
    def rms(self) -> float:
        return math.sqrt(self.misfit / max(float(np.sum(self.residuals.weights)), 1e-300))


class DiscoveryProblem:
    """What the loop needs from a problem (see the module docstring)."""

    #: residual labels whose combinations are the regions of the residual maps, e.g. ("mode", "range")
    region_by: tuple[str, ...] = ()
    #: name of the problem in reports
    title: str = ""
    #: units of the residuals
    units: str = ""

    def initial_model(self) -> Any:  # pragma: no cover - interface
        raise NotImplementedError

    def candidates(self, model) -> list[Candidate]:  # pragma: no cover - interface
        """The catalogue entries not yet in ``model``."""
        raise NotImplementedError

    def fit(self, model, start: dict | None = None) -> Fit:  # pragma: no cover - interface
        """Fit ``model`` from ``start`` (parameter values by name; default: the model's own)."""
        raise NotImplementedError

    def linearise(self, fit: Fit, candidates: list[Candidate]) -> Linearisation:  # pragma: no cover
        """Residual Jacobian of the free parameters and of every candidate's theta_e at 0, at ``fit``."""
        raise NotImplementedError

    def extend(self, model, candidate: Candidate) -> Any:  # pragma: no cover - interface
        raise NotImplementedError

    def start(self, fit: Fit, score: Score) -> dict:
        """Start of the refit of ``fit.model`` extended by ``score.candidate``: the fit's parameters and
        the predicted theta_e (problems may override, e.g. to keep theta_e off a bound)."""
        return {**fit.params, **dict(zip(score.candidate.parameters, score.step.tolist()))}

    def describe_fit(self, fit: Fit) -> dict:
        """Problem quantities reported with every fit (e.g. the thesis's I_mN)."""
        return {}


@dataclass
class Refit:
    candidate: Candidate
    fit: Fit | None
    test: Significance | None
    bic: float
    aic: float
    accepted: bool
    message: str = ""

    def to_dict(self) -> dict:
        return {"effect": self.candidate.name, "misfit": None if self.fit is None else self.fit.misfit,
                "test": None if self.test is None else self.test.to_dict(), "bic": self.bic, "aic": self.aic,
                "accepted": self.accepted, "message": self.message,
                "params": None if self.fit is None else self.fit.params}


@dataclass
class Round:
    """One pass of the loop: the fit it started from, its residual analysis, scores and refits."""

    index: int
    fit: Fit
    analysis: ResidualAnalysis
    scores: list[Score]
    refits: list[Refit]
    added: Refit | None
    ambiguous: list[str]
    info: dict
    seconds: float

    def to_dict(self, problem: DiscoveryProblem) -> dict:
        return {"round": self.index, "model": self.fit.label, "misfit": self.fit.misfit, "rms": self.fit.rms,
                "n_params": self.fit.n_params, "fit": {**problem.describe_fit(self.fit),
                                                        "params": self.fit.params,
                                                        "iterations": self.fit.result.iterations,
                                                        "success": self.fit.result.success},
                "residuals": self.analysis.to_dict(), "scores": [s.to_dict() for s in self.scores],
                "refits": [r.to_dict() for r in self.refits],
                "added": None if self.added is None else self.added.candidate.name,
                "ambiguous_with": self.ambiguous, "info": self.info, "seconds": self.seconds}


@dataclass
class DiscoveryResult:
    problem: DiscoveryProblem
    rounds: list[Round]
    final: Fit
    final_analysis: ResidualAnalysis
    settings: dict
    seconds: float

    @property
    def added(self) -> list[str]:
        return [r.added.candidate.name for r in self.rounds if r.added is not None]

    @property
    def initial(self) -> Fit:
        return self.rounds[0].fit if self.rounds else self.final

    def steps(self) -> list[dict]:
        """One entry per added effect: JSON keys ``effect``, ``score``, ``misfit_before``, ``misfit_after``."""
        out = []
        for r in self.rounds:
            if r.added is None:
                continue
            sc = next(s for s in r.scores if s.name == r.added.candidate.name)
            before = r.fit
            after = r.added.fit
            out.append({"effect": sc.name, "kind": sc.candidate.kind, "where": sc.candidate.where,
                        "explanation": sc.candidate.explanation, "score": sc.reduction,
                        "score_statistic": sc.statistic, "score_p_adjusted": sc.p_adjusted,
                        "rank": sc.rank, "gradient": sc.gradient.tolist(),
                        "misfit_before": before.misfit, "misfit_after": after.misfit,
                        "relative_drop": 1.0 - after.misfit / before.misfit if before.misfit > 0 else 0.0,
                        "rms_before": before.rms, "rms_after": after.rms,
                        "test": r.added.test.to_dict(), "bic_before": information_criteria(
                            before.misfit, before.residuals.n_effective, before.n_params,
                            before.residuals.sigma)["bic"], "bic_after": r.added.bic,
                        "group": list(sc.group), "ambiguous_with": r.ambiguous,
                        "params": after.params, "model": after.label,
                        "regions_before": [g.to_dict() for g in r.analysis.regions],
                        "fit_after": self.problem.describe_fit(after)})
        return out

    def to_dict(self) -> dict:
        final_scores = self.rounds[-1].scores if self.rounds and self.rounds[-1].added is None else []
        return jsonable({
            "problem": self.problem.title, "units": self.problem.units, "settings": self.settings,
            "initial_model": self.initial.label, "initial_misfit": self.initial.misfit,
            "steps": self.steps(), "final_model": self.final.label, "final_misfit": self.final.misfit,
            "final_rms": self.final.rms, "final_params": self.final.params,
            "final_fit": self.problem.describe_fit(self.final), "final_residuals": self.final_analysis.to_dict(),
            "final_scores": [s.to_dict() for s in final_scores],
            "rounds": [r.to_dict(self.problem) for r in self.rounds], "seconds": self.seconds})


def _checkpointed_fit(problem: DiscoveryProblem, model, start, checkpoint, unit: str) -> Fit:
    """``problem.fit``; with a checkpoint the optimum is stored, and a resumed run refits from it."""
    if checkpoint is not None and unit in checkpoint:
        return problem.fit(model, start=checkpoint.load(unit))
    f = problem.fit(model, start=start)
    if checkpoint is not None:
        checkpoint.save(unit, jsonable(f.params))
    return f


def _refit(problem: DiscoveryProblem, fit: Fit, score: Score, alpha_level: float, checkpoint=None,
           unit: str = "") -> Refit:
    c = score.candidate
    try:
        f1 = _checkpointed_fit(problem, problem.extend(fit.model, c), problem.start(fit, score), checkpoint, unit)
    except ConvergenceError as exc:
        return Refit(c, None, None, math.inf, math.inf, False, f"refit failed: {exc}")
    res = fit.residuals
    sigma = res.sigma
    test = nested_test(fit.misfit, f1.misfit, res.n_effective, f1.n_params, f1.n_params - fit.n_params, sigma)
    ic0 = information_criteria(fit.misfit, res.n_effective, fit.n_params, sigma)
    ic1 = information_criteria(f1.misfit, res.n_effective, f1.n_params, sigma)
    real = fit.misfit - f1.misfit > res.floor
    accepted = bool(real and test.p_value < alpha_level and ic1["bic"] < ic0["bic"])
    msg = "accepted" if accepted else ("below round-off" if not real else
                                       "not significant" if test.p_value >= alpha_level else "BIC does not improve")
    return Refit(c, f1, test, ic1["bic"], ic1["aic"], accepted, msg)


def _resolve_ties(rounds: list[Round]) -> None:
    """A refit as good as the added one (within the noise) is an alternative the data cannot tell apart when
    it is collinear with it or no longer significant once the winner is in; if it stays significant it is a
    second real effect (added later), not an alternative."""
    for r, nxt in zip(rounds, rounds[1:] + [None]):
        tied = r.info.get("tied", [])
        if not tied:
            continue
        later = {s.name: s for s in nxt.scores} if nxt is not None and nxt.scores else None
        for name in tied:
            if name in r.ambiguous:
                continue
            if later is None or (name in later and not later[name].significant):
                r.ambiguous.append(name)


def discover(problem: DiscoveryProblem, *, alpha: float = 0.01, max_steps: int = 4, confirm: int = 3,
             collinearity: float = 0.99, start_model=None, checkpoint=None,
             progress: Callable[[str], None] | None = None) -> DiscoveryResult:
    """Run the loop of the module docstring on ``problem``; ``alpha`` is the family-wise level of each test.

    ``checkpoint`` (a :class:`~cardiac_nlp.runtime.checkpoint.Checkpoint`) stores every fit's optimum as
    it finishes; a resumed run refits from the stored optima (a few iterations each) and so takes the same
    path to the same result.
    """
    if not (0 < alpha < 1):
        raise InputError(f"the significance level must be in (0, 1), got {alpha!r}", field="alpha")
    if max_steps < 0 or confirm < 1:
        raise InputError("max_steps must be >= 0 and confirm >= 1", field="max_steps")
    say = progress or (lambda msg: log.info(msg))
    started = time.perf_counter()
    model = problem.initial_model() if start_model is None else start_model
    fit = _checkpointed_fit(problem, model, None, checkpoint, "fit-start")
    say(f"start: {fit.label}, misfit {fit.misfit:.6g} {problem.units}^2")
    rounds: list[Round] = []
    for index in range(max_steps + 1):
        t0 = time.perf_counter()
        cands = check_catalogue(problem.candidates(fit.model))
        analysis = analyse(fit.residuals, fit.n_params, by=problem.region_by, alpha=alpha)
        if not cands or index == max_steps:
            rounds.append(Round(index, fit, analysis, [], [], None, [],
                                {"stopped": "no candidates left" if not cands else "max_steps reached"},
                                time.perf_counter() - t0))
            break
        lin = problem.linearise(fit, cands)
        scores = score_candidates(lin, cands, alpha=alpha, n_params=fit.n_params, collinearity=collinearity)
        significant = [s for s in scores if s.significant]
        say(f"round {index}: " + ", ".join(f"{s.name} {s.reduction:.3g}{'*' if s.significant else ''}"
                                            for s in scores[:6]))
        if not significant:
            rounds.append(Round(index, fit, analysis, scores, [], None, [], {"stopped": "no significant candidate"},
                                time.perf_counter() - t0))
            break
        chosen: list[Score] = []
        for s in significant[:confirm]:
            for t in [s] + [x for x in significant if x.name in s.group]:
                if t not in chosen:
                    chosen.append(t)
        level = significance_level(alpha, len(cands))
        refits = [_refit(problem, fit, s, level, checkpoint, f"refit-{index}-{s.name.replace(':', '_')}")
                  for s in chosen]
        for r in refits:
            say(f"  refit +{r.candidate.name}: "
                + (r.message if r.fit is None else f"misfit {r.fit.misfit:.6g}, p = {r.test.p_value:.3g}, {r.message}"))
        accepted = sorted([r for r in refits if r.accepted], key=lambda r: r.fit.misfit)
        if not accepted:
            rounds.append(Round(index, fit, analysis, scores, refits, None, [],
                                {"stopped": "no refit passes the likelihood-ratio test and BIC"},
                                time.perf_counter() - t0))
            break
        best = accepted[0]
        sigma = fit.residuals.sigma if fit.residuals.sigma is not None else \
            noise_estimate(best.fit.misfit, best.fit.residuals.n_effective, best.fit.n_params)
        tie = stats.chi2.ppf(0.95, 1) * sigma ** 2
        tied = [r.candidate.name for r in accepted[1:] if r.fit.misfit - best.fit.misfit < tie]
        group = set(next(s for s in scores if s.name == best.candidate.name).group)
        rounds.append(Round(index, fit, analysis, scores, refits, best, [n for n in tied if n in group],
                            {"tie_tolerance": tie, "tied": tied}, time.perf_counter() - t0))
        say(f"  added {best.candidate.name}: misfit {fit.misfit:.6g} -> {best.fit.misfit:.6g}"
            + (f" (refits of {', '.join(tied)} within the noise)" if tied else ""))
        fit = best.fit
    _resolve_ties(rounds)
    final_analysis = analyse(fit.residuals, fit.n_params, by=problem.region_by, alpha=alpha)
    settings = {"alpha": alpha, "max_steps": max_steps, "confirm": confirm, "collinearity": collinearity}
    return DiscoveryResult(problem, rounds, fit, final_analysis, settings, time.perf_counter() - started)


__all__ = ["Fit", "DiscoveryProblem", "Refit", "Round", "DiscoveryResult", "discover"]
