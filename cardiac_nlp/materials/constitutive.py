"""Composition of a strain-energy law into the incompressible constitutive model used by the residual.

For a deformation gradient F, hydrostatic pressure p (the thesis's Lagrange multiplier, eq. 1.15) and the point
"fields" (material parameters, contraction gamma, active tension T_a), the model defines

    P_total(F, p) = d psi_model / dF + p cof(F),     cof(F) = J F^{-T},   c(F) = J - 1,

where  psi_model(F) = psi(Cbar_e) + T_a/2 (I4f(C) - 1) with
  * active strain (thesis eq. 3.7-3.9): F_e = F F_a(gamma)^{-1}, F_a = (1-gamma) f x f + (I - f x f)/sqrt(1-gamma);
  * isochoric split (eq. 3.6): Cbar_e = J^{-2/3} F_e^T F_e when ``isochoric`` (J_e = J since det F_a = 1);
  * active stress: S += T_a f0 x f0 in the second Piola stress, i.e. the energy T_a/2 (I4f - 1).
Every field may be a constant or a P1 field: kernels see one value per quadrature point either way.
"""
from __future__ import annotations

from dataclasses import dataclass

import casadi as ca

from .laws import MaterialLaw, get_law


def cofactor(F):
    """cof(F) = det(F) F^{-T} for a 3x3 SX matrix, as polynomials (columns are cross products)."""
    c0, c1, c2 = F[:, 0], F[:, 1], F[:, 2]
    return ca.horzcat(ca.cross(c1, c2), ca.cross(c2, c0), ca.cross(c0, c1))


def active_strain_tensor(f, gamma):
    """F_a(gamma) of thesis eq. 3.8 (det F_a = 1)."""
    ff = ca.mtimes(f, f.T)
    return (1 - gamma) * ff + (ca.SX.eye(3) - ff) / ca.sqrt(1 - gamma)


def active_strain_inverse(f, gamma):
    ff = ca.mtimes(f, f.T)
    return ff / (1 - gamma) + (ca.SX.eye(3) - ff) * ca.sqrt(1 - gamma)


@dataclass
class ConstitutiveModel:
    law: MaterialLaw
    isochoric: bool = False
    active_strain: bool = False
    active_stress: bool = False

    @classmethod
    def from_name(cls, law: str, **kw) -> "ConstitutiveModel":
        return cls(get_law(law), **kw)

    @property
    def field_names(self) -> tuple[str, ...]:
        """Names of all per-point inputs: law parameters, then 'gamma', then 'Ta' if active."""
        names = list(self.law.parameter_names)
        if self.active_strain:
            names.append("gamma")
        if self.active_stress:
            names.append("Ta")
        return tuple(names)

    @property
    def key(self) -> str:
        law = "".join(c if c.isalnum() or c == "-" else "_" for c in self.law.name)  # a C identifier in kernels
        return f"{law}-iso{int(self.isochoric)}-as{int(self.active_strain)}-at{int(self.active_stress)}"

    def energy(self, F, f, s, n, fields: dict):
        """Strain energy density per reference volume (without the p (J-1) term)."""
        m = {k: fields[k] for k in self.law.parameter_names}
        Fe = F
        if self.active_strain:
            Fe = ca.mtimes(F, active_strain_inverse(f, fields["gamma"]))
        Ce = ca.mtimes(Fe.T, Fe)
        if self.isochoric:
            J = ca.det(F)
            Ce = J ** (-2.0 / 3.0) * Ce
        psi = self.law.strain_energy(Ce, f, s, n, m)
        if self.active_stress:
            C = ca.mtimes(F.T, F)
            psi = psi + fields["Ta"] / 2 * (ca.dot(f, ca.mtimes(C, f)) - 1)
        return psi

    def symbols(self):
        """Symbolic inputs (F row-major 9, p, fibres f|s|n 9, fields k) and derived expressions."""
        Fv = ca.SX.sym("F", 9)
        p = ca.SX.sym("p")
        fib = ca.SX.sym("fib", 9)
        names = self.field_names
        mv = ca.SX.sym("m", len(names))
        F = ca.reshape(Fv, 3, 3).T
        f, s, n = fib[0:3], fib[3:6], fib[6:9]
        fields = {k: mv[i] for i, k in enumerate(names)}
        psi = self.energy(F, f, s, n, fields)
        cof = cofactor(F)
        J = ca.det(F)
        dpsi = ca.reshape(ca.jacobian(psi, Fv), 9, 1)  # gradient w.r.t. row-major F = row-major dpsi/dF
        cofv = ca.reshape(cof.T, 9, 1)
        Ptot = dpsi + p * cofv
        return dict(F=Fv, p=p, fib=fib, m=mv, psi=psi, P=Ptot, cof=cofv, Jm1=J - 1)
