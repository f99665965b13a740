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
            if np.any(v <= 0):
                raise InputError(f"parameter '{name}' must be positive (got {v.min():g})", source=source,
                                 field=name, fix="material parameters are stiffnesses/exponents > 0")
        unknown = set(values) - set(self.parameter_names)
        if unknown:
            raise InputError(f"unknown parameter(s) {sorted(unknown)} for the {self.name} law", source=source,
                             fix=f"use {', '.join(self.parameter_names)}")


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
        psi += ca.if_else(I4f >= 1, _exp_term(m["a_f"], m["b_f"], (I4f - 1) ** 2), 0)
        psi += ca.if_else(I4s >= 1, _exp_term(m["a_s"], m["b_s"], (I4s - 1) ** 2), 0)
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
        psi += ca.if_else(I4f >= 1, _exp_term(m["a_f"], m["b_f"], (I4f - 1) ** 2), 0)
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


LAWS = {cls.name: cls for cls in (HolzapfelOgden, HolzapfelOgdenTI, Guccione, NeoHookean)}


def get_law(name: str) -> MaterialLaw:
    key = name.lower().replace("_", "-")
    aliases = {"holzapfel-ogden": "ho", "ho-orthotropic": "ho", "ho-transverse": "ho-ti", "neohookean": "neo-hookean"}
    key = aliases.get(key, key)
    if key not in LAWS:
        raise InputError(f"unknown material law '{name}'", field="law",
                         fix=f"choose one of {', '.join(sorted(LAWS))}")
    return LAWS[key]()
