"""Strain-energy laws psi(C; fibres, m) written once in CasADi symbols.

Every law declares ``parameter_names`` (kPa for the linear "a"-type parameters, dimensionless exponents) and
``strain_energy(C, f, s, n, m)`` where ``C`` is a 3x3 SX right Cauchy-Green tensor (possibly isochoric or
elastic), ``f, s, n`` SX 3-vectors of the reference fibre, sheet and sheet-normal directions, and ``m`` a dict of
SX parameters.  Derivatives (stress, tangent, d/dm) come from CasADi's exact AD in :mod:`.kernels`.
"""
from __future__ import annotations

import casadi as ca

from ..errors import InputError


def _dot(a, b):
    return ca.dot(a, b)


class MaterialLaw:
    name: str = ""
    parameter_names: tuple[str, ...] = ()
    description: str = ""

    def strain_energy(self, C, f, s, n, m):  # pragma: no cover - interface
        raise NotImplementedError

    def may_vanish(self, name: str) -> bool:
        """The parameter may be 0 (an amplitude whose term then drops out); the others must be > 0."""
        return False

    def admissible(self, values) -> bool:
        """Finite values in ``parameter_names`` order with every parameter > 0 (>= 0 where it may vanish)."""
        import numpy as np
        v = np.asarray(values, float).reshape(-1)
        if v.size != len(self.parameter_names) or not np.all(np.isfinite(v)):
            return False
        floor = np.array([0.0 if self.may_vanish(k) else np.nextafter(0.0, 1.0) for k in self.parameter_names])
        return bool(np.all(v >= floor))

    def check_parameters(self, values: dict, source: str | None = None) -> None:
        import numpy as np
        for name in self.parameter_names:
            if name not in values:
                raise InputError(f"missing parameter '{name}' for the {self.name} law", source=source,
                                 field=name, fix=f"give all of {', '.join(self.parameter_names)}")
            v = np.asarray(values[name], float)
            if not np.all(np.isfinite(v)):
                raise InputError(f"parameter '{name}' is NaN or infinite", source=source, field=name,
                                 fix="give finite values")
            if np.any(v < 0) or (np.any(v == 0) and not self.may_vanish(name)):
                raise InputError(f"parameter '{name}' must be positive (got {v.min():g})", source=source,
                                 field=name, fix="material parameters are stiffnesses/exponents > 0")
        unknown = set(values) - set(self.parameter_names)
        if unknown:
            raise InputError(f"unknown parameter(s) {sorted(unknown)} for the {self.name} law", source=source,
                             fix=f"use {', '.join(self.parameter_names)}")


#: I4 within this distance below 1 counts as "in tension".  At rest F = I and I4 = |f|^2 = 1 up to the rounding
#: of the unit fibre vectors, so a plain ``I4 >= 1`` switches the fibre stiffness of the rest tangent on or off
#: point by point at random (about 30 % off on the LV).  Newton's first step from rest then sees a stiffness the
#: law does not have (12 instead of 10 iterations for the first 0.2 kPa of ``lv inflate``).  The energy and stress
#: change by at most (1e-12)^2 and 1e-12 a_f.
TENSION_ROUNDING = 1e-12


def _in_tension(i4):
    """The switch of a tension-only family: I4 >= 1 (``TENSION_ROUNDING`` below 1 included)."""
    return i4 >= 1 - TENSION_ROUNDING


def _exp_term(a, b, x):
    """a/(2b) (exp(b x) - 1), written stably for small b via expm1."""
    return a / (2 * b) * ca.expm1(b * x)


class HolzapfelOgden(MaterialLaw):
    """Orthotropic Holzapfel-Ogden (2009), thesis eq. 2.2, Heaviside on I4 > 1 for fibre and sheet terms."""
    name = "ho"
    parameter_names = ("a", "b", "a_f", "b_f", "a_s", "b_s", "a_fs", "b_fs")
    description = "orthotropic Holzapfel-Ogden, 8 parameters (thesis eq. 2.2)"

    def strain_energy(self, C, f, s, n, m):
        I1 = ca.trace(C)
        I4f = _dot(f, ca.mtimes(C, f))
        I4s = _dot(s, ca.mtimes(C, s))
        I8fs = _dot(f, ca.mtimes(C, s))
        psi = _exp_term(m["a"], m["b"], I1 - 3)
        psi += ca.if_else(_in_tension(I4f), _exp_term(m["a_f"], m["b_f"], (I4f - 1) ** 2), 0)
        psi += ca.if_else(_in_tension(I4s), _exp_term(m["a_s"], m["b_s"], (I4s - 1) ** 2), 0)
        psi += _exp_term(m["a_fs"], m["b_fs"], I8fs ** 2)
        return psi


class HolzapfelOgdenTI(MaterialLaw):
    """Reduced transversely isotropic Holzapfel-Ogden, thesis eq. 1.21 / 3.4."""
    name = "ho-ti"
    parameter_names = ("a", "b", "a_f", "b_f")
    description = "transversely isotropic Holzapfel-Ogden, 4 parameters (thesis eq. 3.4)"

    def strain_energy(self, C, f, s, n, m):
        I1 = ca.trace(C)
        I4f = _dot(f, ca.mtimes(C, f))
        psi = _exp_term(m["a"], m["b"], I1 - 3)
        psi += ca.if_else(_in_tension(I4f), _exp_term(m["a_f"], m["b_f"], (I4f - 1) ** 2), 0)
        return psi


class Guccione(MaterialLaw):
    """Transversely isotropic Guccione law: psi = C/2 (exp(Q) - 1), Q in Green strain E in (f, s, n) axes.

    Q = b_f E_ff^2 + b_t (E_ss^2 + E_nn^2 + 2 E_sn^2) + 2 b_fs (E_fs^2 + E_fn^2)   (Land et al. 2015).
    """
    name = "guccione"
    parameter_names = ("C", "b_f", "b_t", "b_fs")
    description = "Guccione transversely isotropic exponential law, 4 parameters (Land et al. 2015)"

    def strain_energy(self, C, f, s, n, m):
        E = 0.5 * (C - ca.SX.eye(3))
        def e(a, b):
            return _dot(a, ca.mtimes(E, b))
        Eff, Ess, Enn = e(f, f), e(s, s), e(n, n)
        Efs, Efn, Esn = e(f, s), e(f, n), e(s, n)
        Q = (m["b_f"] * Eff ** 2 + m["b_t"] * (Ess ** 2 + Enn ** 2 + 2 * Esn ** 2)
             + 2 * m["b_fs"] * (Efs ** 2 + Efn ** 2))
        return m["C"] / 2 * ca.expm1(Q)


class NeoHookean(MaterialLaw):
    """Incompressible neo-Hookean psi = mu/2 (I1 - 3) (for comparisons with other codes)."""
    name = "neo-hookean"
    parameter_names = ("mu",)
    description = "neo-Hookean, shear modulus mu"

    def strain_energy(self, C, f, s, n, m):
        return m["mu"] / 2 * (ca.trace(C) - 3)


class InvariantTerm:
    """One strain-energy term of :class:`InvariantLaw`: an amplitude (kPa) and, for exponential terms, an
    exponent (-), acting on one invariant of C in the (f, s, n) frame."""

    def __init__(self, key: str, amplitude: str, exponent: str | None, invariant: str, description: str,
                 energy):
        self.key = key
        self.amplitude = amplitude
        self.exponent = exponent
        self.invariant = invariant
        self.description = description
        self._energy = energy

    @property
    def parameter_names(self) -> tuple[str, ...]:
        return (self.amplitude,) if self.exponent is None else (self.amplitude, self.exponent)

    def energy(self, C, f, s, n, m):
        return self._energy(C, f, s, n, m.get(self.amplitude), m.get(self.exponent))


def _invariant_4(a):
    return lambda C, f, s, n: _dot(a(f, s, n), ca.mtimes(C, a(f, s, n)))


def _invariant_8(a, b):
    return lambda C, f, s, n: _dot(a(f, s, n), ca.mtimes(C, b(f, s, n)))


def _tension_term(inv):
    """a/(2b) (exp(b (I4 - 1)^2) - 1) for I4 >= 1 (a fibre family that bears load in tension only; the switch
    includes I4 = 1 like :class:`HolzapfelOgden`, so the tangent at rest has the family's stiffness)."""
    def energy(C, f, s, n, a, b):
        i4 = inv(C, f, s, n)
        return ca.if_else(_in_tension(i4), _exp_term(a, b, (i4 - 1) ** 2), 0)
    return energy


def _coupling_term(inv):
    """a/(2b) (exp(b I8^2) - 1) (shear coupling of two material directions)."""
    return lambda C, f, s, n, a, b: _exp_term(a, b, inv(C, f, s, n) ** 2)


def _iso_energy(C, f, s, n, a, b):
    return _exp_term(a, b, ca.trace(C) - 3)


def _i2_energy(C, f, s, n, a, b):
    I1 = ca.trace(C)
    I2 = 0.5 * (I1 ** 2 - ca.trace(ca.mtimes(C, C)))
    return _exp_term(a, b, I2 - 3)


def _volumetric_energy(C, f, s, n, kappa, _):
    J = ca.sqrt(ca.det(C))
    return kappa / 2 * (J - 1) ** 2


_F, _S, _N = (lambda f, s, n: f), (lambda f, s, n: s), (lambda f, s, n: n)

#: The invariant terms, in the order of their parameters in an :class:`InvariantLaw`.
INVARIANT_TERMS: dict[str, InvariantTerm] = {t.key: t for t in (
    InvariantTerm("iso", "a", "b", "I1", "isotropic matrix, a/(2b) (exp(b (I1 - 3)) - 1)", _iso_energy),
    InvariantTerm("f", "a_f", "b_f", "I4f", "fibre family in tension, (I4f - 1)^2", _tension_term(_invariant_4(_F))),
    InvariantTerm("s", "a_s", "b_s", "I4s", "sheet family in tension, (I4s - 1)^2", _tension_term(_invariant_4(_S))),
    InvariantTerm("fs", "a_fs", "b_fs", "I8fs", "fibre-sheet coupling, I8fs^2", _coupling_term(_invariant_8(_F, _S))),
    InvariantTerm("n", "a_n", "b_n", "I4n", "sheet-normal family in tension, (I4n - 1)^2",
                  _tension_term(_invariant_4(_N))),
    InvariantTerm("fn", "a_fn", "b_fn", "I8fn", "fibre-normal coupling, I8fn^2", _coupling_term(_invariant_8(_F, _N))),
    InvariantTerm("sn", "a_sn", "b_sn", "I8sn", "sheet-normal coupling, I8sn^2", _coupling_term(_invariant_8(_S, _N))),
    InvariantTerm("i2", "a_2", "b_2", "I2", "second isotropic invariant, a/(2b) (exp(b (I2 - 3)) - 1)", _i2_energy),
    InvariantTerm("vol", "kappa", None, "J", "volumetric penalty kappa/2 (J - 1)^2 (J = sqrt(det C))",
                  _volumetric_energy),
)}

#: Named term sets that start an invariant law name ("ho-ti+n" = the HO-TI terms and the I4n term).
INVARIANT_BASES = {"ho": ("iso", "f", "s", "fs"), "ho-ti": ("iso", "f")}


class InvariantLaw(MaterialLaw):
    """A sum of :data:`INVARIANT_TERMS`: the Holzapfel-Ogden family extended by an I2 term, the sheet-normal
    family I4n, the couplings I8fn and I8sn, and a volumetric penalty.

    Its name is a base (``ho`` or ``ho-ti``) followed by ``+term`` for each extra term in the order of
    :data:`INVARIANT_TERMS`, e.g. ``ho-ti+fs+n``.  ``ho`` and ``ho-ti`` alone name the laws
    :class:`HolzapfelOgden` and :class:`HolzapfelOgdenTI` (the same energies); this class gives the same
    numbers for the same terms.  The amplitudes of the extra terms may be 0 (the term then drops out, the
    starting model of a discovery step); every exponent must be > 0.

    With an isochoric model the law sees C-bar (det = 1) and the volumetric term is identically 0: it acts
    only where the law is used on the full C of a compressible formulation.
    """

    def __init__(self, base: str, extra: tuple[str, ...] = ()):
        if base not in INVARIANT_BASES:
            raise InputError(f"unknown base law '{base}' of an invariant law", field="law",
                             fix=f"start the name with {' or '.join(INVARIANT_BASES)}")
        unknown = [t for t in extra if t not in INVARIANT_TERMS]
        if unknown:
            raise InputError(f"unknown strain-energy term(s) {', '.join(unknown)} in the law name", field="law",
                             fix=f"add terms from {', '.join(INVARIANT_TERMS)}")
        base_terms = INVARIANT_BASES[base]
        extra = tuple(t for t in INVARIANT_TERMS if t in extra and t not in base_terms)
        self.base = base
        self.base_terms = base_terms
        self.extra_terms = extra
        self.terms = tuple(INVARIANT_TERMS[t] for t in base_terms + extra)
        self.name = "+".join((base,) + extra)
        self.parameter_names = tuple(p for t in self.terms for p in t.parameter_names)
        self.description = (f"{base} with the terms " + ", ".join(INVARIANT_TERMS[t].invariant for t in extra)
                            if extra else f"{base} as a sum of invariant terms")

    def may_vanish(self, name: str) -> bool:
        return any(name == INVARIANT_TERMS[t].amplitude for t in self.extra_terms)

    def term_of(self, name: str) -> InvariantTerm:
        """The term a parameter belongs to."""
        for t in self.terms:
            if name in t.parameter_names:
                return t
        raise InputError(f"parameter '{name}' is not in the {self.name} law", field="law")

    def strain_energy(self, C, f, s, n, m):
        psi = 0
        for t in self.terms:
            psi = psi + t.energy(C, f, s, n, m)
        return psi


def invariant_law(name: str) -> InvariantLaw:
    """The :class:`InvariantLaw` of a name ``base+term+...`` (also for a plain base: ``ho-ti``)."""
    parts = [p.strip().lower() for p in str(name).split("+")]
    return InvariantLaw(parts[0], tuple(parts[1:]))


LAWS = {cls.name: cls for cls in (HolzapfelOgden, HolzapfelOgdenTI, Guccione, NeoHookean)}


def get_law(name: str) -> MaterialLaw:
    key = name.lower().replace("_", "-")
    aliases = {"holzapfel-ogden": "ho", "ho-orthotropic": "ho", "ho-transverse": "ho-ti", "neohookean": "neo-hookean"}
    if "+" in key:
        base, *extra = key.split("+")
        return InvariantLaw(aliases.get(base, base), tuple(extra))
    key = aliases.get(key, key)
    if key not in LAWS:
        raise InputError(f"unknown material law '{name}'", field="law",
                         fix=f"choose one of {', '.join(sorted(LAWS))}, or a base with terms such as "
                             f"ho-ti+{'+'.join(t for t in INVARIANT_TERMS if t not in ('iso', 'f'))}")
    return LAWS[key]()
