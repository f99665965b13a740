"""The optimisation layer: problem-agnostic contracts and drivers, both solve paths.

* :mod:`.controls` -- named blocks of controls with bounds; the optimiser's variables (log/ref scaling);
* :mod:`.reduced` -- the reduced-space contract :class:`~.reduced.ReducedFunctional` and the Taylor test;
* :mod:`.minimize` -- the one reduced driver: IPOPT through cyipopt (L-BFGS, Gauss-Newton, exact) and SLSQP;
* :mod:`.lifting`, :mod:`.fullspace` -- the full-space builder: mechanics states as Pyomo blocks with their
  equilibrium rows as constraints, and its IPOPT solve;
* :mod:`.pyomo_templates`, :mod:`.pyomo_bridge`, :mod:`.pyomo_ipopt` -- Pyomo models to IPOPT without AMPL,
  through :mod:`.ipopt_capi` (IPOPT's C interface: cyipopt's callback protocol, vectorised buffer copies);
* :mod:`.result` -- :class:`~.result.FitResult`, the outcome of every fit.

No module here knows a particular experiment: problems live in :mod:`cardiac_nlp.experiments`.
"""
