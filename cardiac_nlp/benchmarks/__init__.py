"""Community benchmarks of the mechanics core.

* :mod:`.land2015` -- Land et al. (2015) cardiac mechanics benchmark: Problem 1 (deflection of a Guccione
  beam under follower pressure) here; Problems 2 and 3 (LV ellipsoid inflation / active contraction) live in
  :mod:`.land2015_ventricle`.  :func:`~.land2015.run_land2015` dispatches on the problem number.
"""
from .land2015 import run_problem1, run_problem1_refinement, run_land2015, evaluate_displacement

__all__ = ["run_problem1", "run_problem1_refinement", "run_land2015", "evaluate_displacement"]
