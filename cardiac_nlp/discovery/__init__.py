"""Model-discrepancy discovery: locate the misfit, name the missing effect, add it, show the gap shrink.

Problem-agnostic, on the shared optimisation contract (:mod:`cardiac_nlp.nlp`); the problems and their
catalogues of candidate effects live with their experiments
(:mod:`cardiac_nlp.experiments.shear.discovery`, :mod:`cardiac_nlp.experiments.lv.discovery`).

* :mod:`.residuals` -- per-region residual analysis against the noise level;
* :mod:`.statistics` -- noise estimate, chi-square and runs tests, nested-model (likelihood-ratio / F)
  tests, AIC/BIC;
* :mod:`.candidates` -- :class:`Candidate`: an extension of a model by theta_e, theta_e = 0 the model;
* :mod:`.scoring` -- score tests at theta_e = 0 with the Gauss-Newton curvature, collinearity groups;
* :mod:`.loop` -- :class:`DiscoveryProblem` (what a problem provides) and :func:`discover` (fit -> rank ->
  confirm -> add -> repeat);
* :mod:`.report` -- Markdown, JSON and figures.
"""
from .candidates import Candidate
from .loop import DiscoveryProblem, DiscoveryResult, Fit, discover
from .residuals import Residuals, analyse
from .scoring import Linearisation, Score, score_candidates

__all__ = ["Candidate", "DiscoveryProblem", "DiscoveryResult", "Fit", "discover", "Residuals", "analyse",
           "Linearisation", "Score", "score_candidates"]
