"""Hyperelastic strain energies and their exact derivatives.

``laws`` defines strain energies psi(C) symbolically (CasADi SX) once; ``constitutive`` composes a law with the
isochoric split, active strain F = F_e F_a(gamma), active stress T_a f x f and the incompressibility multiplier;
``kernels`` turns the composition into compiled, vectorised point kernels (stress, tangent, parameter
derivatives) evaluated at all quadrature points at once.
"""
from .laws import (MaterialLaw, HolzapfelOgden, HolzapfelOgdenTI, Guccione, NeoHookean, get_law, LAWS,
                   InvariantLaw, InvariantTerm, INVARIANT_TERMS, invariant_law)
from .constitutive import ConstitutiveModel

__all__ = ["MaterialLaw", "HolzapfelOgden", "HolzapfelOgdenTI", "Guccione", "NeoHookean", "get_law", "LAWS",
           "InvariantLaw", "InvariantTerm", "INVARIANT_TERMS", "invariant_law", "ConstitutiveModel"]
