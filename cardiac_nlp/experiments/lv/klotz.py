"""The Klotz et al. (2006) end-diastolic pressure-volume relation, for comparison with a model PV curve
(thesis §4.3.2, Fig. 4.9).

From one measured end-diastolic point (EDV_m in mL, EDP_m in mmHg) Klotz's single-beat estimate is

    V_0  = EDV_m (0.6 - 0.006 EDP_m)                              (unloaded volume)
    V_30 = V_0 + (EDV_m - V_0) / (EDP_m / A_n)^(1 / B_n),   A_n = 27.78 mmHg, B_n = 2.76
    EDP  = alpha EDV^beta,  beta = ln(EDP_m / 30) / ln(EDV_m / V_30),  alpha = 30 / V_30^beta

(for EDP_m > 22 mmHg the fit goes through V_15 = 0.8 (V_30 - V_0) + V_0 at 15 mmHg instead of V_30; Klotz,
Dickstein & Burkhoff, Nat Protoc 2007).  Pressures here are in kPa (1 mmHg = 0.133322 kPa).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ...errors import InputError

MMHG_KPA = 0.133322387415
A_N = 27.78  # mmHg
B_N = 2.76


@dataclass
class KlotzCurve:
    edv_mL: float
    edp_kPa: float
    v0_mL: float
    v30_mL: float
    alpha: float  # mmHg / mL^beta
    beta: float

    def pressure_kPa(self, volume_mL) -> np.ndarray:
        v = np.asarray(volume_mL, float)
        return self.alpha * np.maximum(v, 0.0) ** self.beta * MMHG_KPA

    def volume_mL(self, pressure_kPa) -> np.ndarray:
        p = np.maximum(np.asarray(pressure_kPa, float) / MMHG_KPA, 0.0)
        return np.maximum((p / self.alpha) ** (1.0 / self.beta), self.v0_mL)

    def as_dict(self) -> dict:
        return {"edv_mL": self.edv_mL, "edp_kPa": self.edp_kPa, "v0_mL": self.v0_mL, "v30_mL": self.v30_mL,
                "alpha_mmHg": self.alpha, "beta": self.beta}


def klotz_curve(edv_mL: float, edp_kPa: float) -> KlotzCurve:
    """The Klotz EDPVR through the measured end-diastolic volume and pressure."""
    if not (np.isfinite(edv_mL) and edv_mL > 0 and np.isfinite(edp_kPa) and edp_kPa > 0):
        raise InputError(f"the Klotz relation needs a positive end-diastolic volume and pressure, got "
                         f"{edv_mL} mL, {edp_kPa} kPa", field="volume_mL",
                         fix="give the volume at the last (end-diastolic) time point")
    edp = edp_kPa / MMHG_KPA
    v0 = edv_mL * (0.6 - 0.006 * edp)
    v30 = v0 + (edv_mL - v0) / (edp / A_N) ** (1.0 / B_N)
    if edp <= 22.0:
        beta = np.log(edp / 30.0) / np.log(edv_mL / v30)
        alpha = 30.0 / v30 ** beta
    else:
        v15 = 0.8 * (v30 - v0) + v0
        beta = np.log(edp / 15.0) / np.log(edv_mL / v15)
        alpha = edp / edv_mL ** beta
    return KlotzCurve(float(edv_mL), float(edp_kPa), float(v0), float(v30), float(alpha), float(beta))


__all__ = ["KlotzCurve", "klotz_curve", "MMHG_KPA"]
