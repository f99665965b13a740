"""Simulated equibiaxial extension of the reduced Holzapfel-Ogden law (thesis §4.3.3, Figs. 4.10-4.11).

An incompressible sheet with the fibre along e_1 in its plane is stretched equally in the fibre and the
cross-fibre directions, F = diag(lam, lam, lam^-2), with no load normal to it (sigma_33 = 0).  For
psi(I_1, I_4f) of eq. 4.1 (the isochoric form eq. 4.3 coincides at J = 1) the Cauchy stresses are
(Holzapfel & Ogden 2009, eqs. 17-18 with the fibre angle 0):

    sigma_ff = 2 psi_1 (lam^2 - lam^-4) + 2 psi_4f lam^2,
    sigma_cc = 2 psi_1 (lam^2 - lam^-4),
    psi_1  = a/2 exp(b (I_1 - 3)),                 I_1  = 2 lam^2 + lam^-4,
    psi_4f = a_f (I_4f - 1) exp(b_f (I_4f - 1)^2),  I_4f = lam^2   (zero for I_4f <= 1),

in kPa.  Per AHA region the thesis evaluates them with the regional mean parameters (Table 4.3): cross-fibre
stresses far below the fibre stresses (anisotropy) and higher fibre stresses in scarred segments.
:func:`group_average` averages curves over healthy and scarred segments (Fig. 4.11).
"""
from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np

#: stretch range of the thesis figures (in-plane diagonal components of F)
DEFAULT_STRETCH = np.linspace(1.0, 1.15, 31)


def equibiaxial_stress(params: Mapping[str, float], stretch=DEFAULT_STRETCH) -> tuple[np.ndarray, np.ndarray]:
    """(sigma_ff, sigma_cc) in kPa at the equibiaxial ``stretch`` values for parameters a, b, a_f, b_f."""
    lam = np.asarray(stretch, float)
    a, b, af, bf = (float(params[k]) for k in ("a", "b", "a_f", "b_f"))
    I1 = 2 * lam ** 2 + lam ** -4
    I4 = lam ** 2
    psi1 = 0.5 * a * np.exp(b * (I1 - 3.0))
    e4 = np.maximum(I4 - 1.0, 0.0)
    psi4 = af * e4 * np.exp(bf * e4 ** 2)
    cross = 2 * psi1 * (lam ** 2 - lam ** -4)
    return cross + 2 * psi4 * lam ** 2, cross


def regional_curves(rows: Sequence[Mapping], stretch=DEFAULT_STRETCH) -> list[dict]:
    """One curve pair per regional-table row (keys segment, a, b, a_f, b_f): {segment, fibre, cross}."""
    out = []
    for r in rows:
        sf, sc = equibiaxial_stress(r, stretch)
        out.append({"segment": int(r["segment"]), "fibre_kPa": sf, "cross_kPa": sc,
                    "scar_fraction": float(r.get("scar_fraction", 0.0))})
    return out


def group_average(curves: Sequence[Mapping], segments: Sequence[int]) -> tuple[np.ndarray, np.ndarray] | None:
    """Mean fibre and cross-fibre curves over the given segments (None if none of them is present)."""
    sel = [c for c in curves if int(c["segment"]) in set(int(s) for s in segments)]
    if not sel:
        return None
    return (np.mean([c["fibre_kPa"] for c in sel], axis=0), np.mean([c["cross_kPa"] for c in sel], axis=0))


__all__ = ["equibiaxial_stress", "regional_curves", "group_average", "DEFAULT_STRETCH"]
