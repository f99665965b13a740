"""The L-criterion for the smoothing weight lam of I = I_data + lam I_smooth (thesis §4.3.2, Fig. 4.5).

Fits for increasing lam trace the curve (I_data*(lam), I_smooth*(lam)): small lam fits the data with rough
fields, large lam gives smooth fields that miss the data.  In log-log axes the curve is L-shaped and the
corner is the smoothest fit that still fits the data (Hansen 1992).  The thesis picked the corner by eye;
:func:`l_corner` finds it as the point of largest discrete (Menger) curvature of the curve in log-log axes
scaled to the unit square (so neither functional's units matter), the curvature being signed so that only
a turn from "steep" to "flat" counts.  When no interior point turns that way (too few or too narrow lam
values) it falls back to the point nearest the (min I_data, min I_smooth) corner of the square, and
:func:`refine_around` proposes the lam values between the corner and its neighbours for a second pass.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ...errors import InputError
from ...nlp.lcurve import menger_curvature


@dataclass
class LCurve:
    """Points of the L-curve (sorted by lam), the curvature at interior points and the selected corner."""

    lams: np.ndarray
    I_data: np.ndarray
    I_smooth: np.ndarray
    curvature: np.ndarray  # nan at the end points
    corner: int
    method: str  # "curvature" or "nearest-corner"

    @property
    def lam(self) -> float:
        return float(self.lams[self.corner])

    def as_dict(self) -> dict:
        return {"lam": self.lam, "corner_index": self.corner, "method": self.method,
                "points": [{"lam": float(l), "I_data": float(d), "I_smooth": float(s),
                            "curvature": None if not np.isfinite(k) else float(k)}
                           for l, d, s, k in zip(self.lams, self.I_data, self.I_smooth, self.curvature)]}


def _unit_log(v: np.ndarray) -> np.ndarray:
    x = np.log10(v)
    span = x.max() - x.min()
    return (x - x.min()) / span if span > 0 else np.zeros_like(x)


def l_corner(lams, I_data, I_smooth) -> LCurve:
    """The L-curve corner of fits at ``lams`` with optimal ``I_data`` and ``I_smooth`` (see the module)."""
    lams = np.asarray(lams, float)
    rho = np.asarray(I_data, float)
    eta = np.asarray(I_smooth, float)
    if not (lams.shape == rho.shape == eta.shape) or lams.size < 1:
        raise InputError("the L-curve needs one I_data and one I_smooth per lam", field="lam")
    if np.any(~np.isfinite(lams)) or np.any(lams <= 0):
        raise InputError("L-curve lam values must be > 0", field="lam", fix="e.g. 1e-6,1e-5,...,1")
    order = np.argsort(lams)
    lams, rho, eta = lams[order], rho[order], eta[order]
    floor = 1e-300
    x = _unit_log(np.maximum(rho, floor))
    y = _unit_log(np.maximum(eta, floor))
    kappa = menger_curvature(x, y)
    kappa[[0, -1]] = np.nan  # the ends have no curvature
    interior = np.isfinite(kappa) & (kappa > 0)
    if np.any(interior):
        corner = int(np.nanargmax(np.where(interior, kappa, -np.inf)))
        method = "curvature"
    else:
        corner = int(np.argmin(x ** 2 + y ** 2))
        method = "nearest-corner"
    return LCurve(lams, rho, eta, kappa, corner, method)


def refine_around(curve: LCurve) -> list[float]:
    """lam values halfway (geometrically) between the corner and its neighbours."""
    i = curve.corner
    out = []
    for j in (i - 1, i + 1):
        if 0 <= j < curve.lams.size:
            out.append(float(np.sqrt(curve.lams[i] * curve.lams[j])))
    return out


__all__ = ["LCurve", "l_corner", "refine_around"]
