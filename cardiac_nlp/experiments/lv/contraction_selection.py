"""Choosing alpha and lambda by the L-criterion (thesis Paper II §3.2.7, §3.3.1, Fig. 3.3).

Two sweeps, as in the thesis: first alpha (strain-volume weight) at a fixed lambda, tracing the mean strain
misfit against the mean volume misfit (eqs. 3.19-3.20); then lambda at the chosen alpha, tracing the mean
data misfit I_alpha against the mean ||Grad gamma||^2 (eq. 3.21).  The corner of each curve (maximum
curvature on log-log axes, :func:`~cardiac_nlp.nlp.lcurve.l_corner`) is the selected weight.

Every sweep value refits gamma at the chosen contraction points, each warm-started from a reference
assimilation (its gamma and state at that point), so a sweep costs a few Gauss-Newton iterations per value
and point rather than a full assimilation.  ``points`` limits the sweep to some of the contraction points.
"""
from __future__ import annotations

import logging
from dataclasses import replace
from typing import Callable, Sequence

import numpy as np

from ...nlp.lcurve import l_corner
from .contraction import ContractionModel
from .contraction_assimilation import AssimilationResult, AssimilationSettings, fit_point
from .contraction_errors import mean_misfits
from .data import LVMeasurements

log = logging.getLogger(__name__)

#: thesis §3.3.1: alpha from 0 to 1 in steps of 0.1 (at lambda = 0), lambda from 1e-4 to 10 in powers of 10
ALPHA_SWEEP = tuple(round(0.1 * i, 1) for i in range(11))
LAMBDA_SWEEP = (1e-4, 1e-3, 1e-2, 1e-1, 1.0, 10.0)


def sweep(model: ContractionModel, meas: LVMeasurements, reference: AssimilationResult, which: str,
          values: Sequence[float], *, settings: AssimilationSettings | None = None,
          points: Sequence[int] | None = None, checkpoint=None,
          on_value: Callable[[dict], None] | None = None) -> dict:
    """Refit the contraction points (0-based indices ``points``, default all) for every ``values`` of
    ``which`` (``alpha`` or ``lam``); returns ``{"which", "fixed", "rows", "corner", "corner_value"}``, each
    row with the value, the means of eqs. 3.19-3.21, ``data_mean`` (mean I_alpha) and the fits' iterations."""
    if which not in ("alpha", "lam"):
        raise ValueError(which)
    base = settings or reference.settings
    fits = {p.index: p for p in reference.points}
    use = [k for k in (points if points is not None else fits) if k in fits]
    n_strains = int(np.sum(np.isfinite(meas.strain_vector(use[0], model.segment_ids)))) if use else 51
    rows = []
    for value in values:
        s = replace(base, **{which: float(value)})
        uid = f"sweep-{which}-{float(value):.6g}".replace("+", "")
        if checkpoint is not None and uid in checkpoint:
            row = checkpoint.load(uid)
        else:
            parts, iters, fails = [], 0, 0
            for k in use:
                ref = fits[k]
                start = model.mechanics.with_inputs({"gamma": ref.gamma, "pressure:endo": [ref.pressure],
                                                     **{n: np.atleast_1d(v) for n, v in reference.material.items()}})
                try:
                    pf = fit_point(model, meas, k, s, ref.gamma, ref.state, start, reference.material)
                except Exception as exc:  # a sweep value the forward model cannot follow: no point on the curve
                    log.warning("%s = %g, point %d: %s", which, value, k + 1, exc)
                    fails += 1
                    continue
                parts.append(pf.parts)
                iters += pf.iterations
            means = mean_misfits(parts, n_strains)
            data = [s.alpha * p["volume"] + (1 - s.alpha) * p.get("strain_weighted", p["strain"]) for p in parts]
            row = {"value": float(value), **means, "data_mean": float(np.mean(data)) if data else float("nan"),
                   "iterations": iters, "failed_points": fails}
            if checkpoint is not None:
                checkpoint.save(uid, row)
        rows.append(row)
        if on_value:
            on_value(row)
    ok = [i for i, r in enumerate(rows) if r["n_points"] > 0 and not r["failed_points"]]
    if which == "alpha":
        x = [rows[i]["I_vol_mean"] for i in ok]
        y = [rows[i]["I_strain_mean"] for i in ok]
    else:
        x = [rows[i]["data_mean"] for i in ok]
        y = [rows[i]["grad_gamma_sq_mean"] for i in ok]
    corner = l_corner(np.asarray(x), np.asarray(y)).index if len(ok) >= 3 else -1
    corner = ok[corner] if corner >= 0 else -1
    fixed = base.lam if which == "alpha" else base.alpha
    return {"which": which, "fixed": float(fixed), "rows": rows, "corner": corner,
            "corner_value": rows[corner]["value"] if corner >= 0 else None,
            "points": [k + 1 for k in use]}


__all__ = ["sweep", "ALPHA_SWEEP", "LAMBDA_SWEEP"]
