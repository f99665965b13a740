"""Simple-shear tests of myocardium cubes (thesis Paper I), one module per part of the problem.

* :mod:`~.model` -- the homogeneous and finite-element cube: forces and their parameter Jacobians;
* :mod:`~.surface` -- plate reactions and the eq. 2.16 surface force with their partial derivatives;
* :mod:`~.data` -- the measurements (CSV formats, the packaged Dokos et al. 2002 data, Gauss sampling);
* :mod:`~.synthetic` -- synthetic data from a model;
* :mod:`~.problem` -- :class:`ShearFitProblem`, the misfit eq. 2.15 as a reduced functional;
* :mod:`~.fullspace` -- the same fit as one Pyomo NLP over parameters and all load states;
* :mod:`~.fit` -- one fit in either space, multi-start, mesh continuation;
* :mod:`~.identifiability`, :mod:`~.figures` -- standard errors and sloppy directions; Fig. 2.3 and friends;
* :mod:`~.discovery` -- which strain-energy terms the data ask for (model-discrepancy discovery).
"""
from .model import (MODES, FEShearModel, HomogeneousShearModel, ShearModel, ShearResponse, make_shear_model,
                    parse_mode)
from .problem import ShearFitProblem

__all__ = ["MODES", "FEShearModel", "HomogeneousShearModel", "ShearModel", "ShearResponse", "make_shear_model",
           "parse_mode", "ShearFitProblem"]
