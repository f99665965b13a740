"""Passive elasticity from the atrial-systole points (thesis Paper II eq. 3.15): a and a_f with b, b_f fixed.

During atrial systole the ventricle is relaxed (gamma = 0), so its volumes and strains at the measured
pressures depend on the elastic parameters alone.  Eq. 3.15 fits the volumes::

    min_{a, a_f}  sum_{i=1}^{N_AS} ((V_i(w_i) - V_obs,i) / V_obs,i)^2     s.t.  R(w_i; a, a_f, p_i, gamma = 0) = 0.

On the idealised ventricle a and a_f change the cavity volume in almost the same way: the Gauss-Newton
matrix of the three volumes has a correlation of 0.995 in log parameters (reported as ``identifiability``).
With the Table 3.1 volume noise IPOPT then crawls along that valley (measured on the 62-vertex mesh: more than
40 iterations with 9-10 line-search trials each, not converged after 25 min).  ``alpha < 1`` adds the
atrial-systole strains with the weight of eq. 3.14, alpha I_vol + (1 - alpha) I_strain, which separates them
(alpha = 0.8: correlation 0.54, converged in 7 iterations on the same data); ``alpha = 1`` is eq. 3.15.
With ``strain_covariance`` the strain residuals are whitened as in the contraction fits
(:mod:`.strain_weighting`).

:class:`AtrialSystoleMisfit` is the reduced functional: the states are solved in pressure order, each by
homotopy from its own last equilibrium (a warm start; the first time by pressure continuation from the
previous point); the residual Jacobian dr_i/d(a, a_f) comes from forward sensitivities K dw/dm = -dR/dm (two
back-substitutions per state with Newton's factorisation), so the gradient and the (2 x 2) Gauss-Newton
matrix come with every evaluation.  :func:`fit_passive` solves it with IPOPT-Gauss-Newton in log variables.
"""
from __future__ import annotations

import time
from typing import Mapping, Sequence

import numpy as np

from ...errors import InputError
from ...mechanics.adjoint import tangent_solve
from ...mechanics.newton import ContinuationSolver
from ...nlp.controls import Controls
from ...nlp.minimize import minimize
from ...nlp.reduced import Evaluation, ReducedFunctional
from ...nlp.result import FitResult
from . import strain_weighting
from .contraction import INTERMEDIATE_RTOL, MAX_HALVINGS, MAX_PRESSURE_INCREMENT, ContractionModel, newton_options

#: the estimated parameters (the exponents b, b_f stay fixed, thesis §3.2.7)
PASSIVE_PARAMETERS = ("a", "a_f")
#: IPOPT options of the a, a_f fit.  Thesis §3.3 stops the passive fit when the misfit changes by less than 1e-9;
#: here an iterate whose objective changes by less than 1e-7 of itself ends the fit once its optimality error is
#: below acceptable_tol.  The gradient (in log parameters, of the misfit scaled by its start value) is exact
#: only to the Newton tolerance of the states: on the medium ventricle the noisy data's optimality error stalls
#: above 1e-10 with the misfit constant to 7 digits (18 evaluations and no end with tol = 1e-10), and clean data
#: at the true a, a_f (misfit 5e-20, no scaling) give 2e-10, which sent IPOPT into line searches on rounding
#: (443 s).  On the noisy data of seed 3 it stalls at 3.3e-6: iteration 2 changed the misfit by 6e-8 of itself,
#: and the next 11 iterations took steps of 6e-7 and less, with about 10 line-search trials each at the misfit's
#: rounding level (23 min; 2 iterations in 1.0 min with these options).  acceptable_tol = 1e-4 is a
#: step of about 1e-4 in log a, log a_f, 300 times below the spread of the noisy estimates (a = 1.24-1.33 kPa
#: on seeds 0, 1, 3 and 4); tol = 1e-8 a step of 1e-8.
PASSIVE_IPOPT_OPTIONS = {"tol": 1e-8, "acceptable_tol": 1e-4, "acceptable_obj_change_tol": 1e-7, "acceptable_iter": 1,
                         "max_iter": 100}
#: bounds of the estimated parameters (kPa).  The fit runs in log variables, which keep them positive; finite
#: bounds would add a barrier term that moves IPOPT off a start that is already optimal (medium ventricle, clean
#: data from the true a, a_f: 6 evaluations in 264 s with bounds [1e-2, 1e2], away to a_f = 2.44 and back, 1
#: evaluation in 110 s without; noisy data: 6 evaluations in 281 s against 4 in 146 s)
PASSIVE_BOUNDS = (0.0, np.inf)


class AtrialSystoleMisfit(ReducedFunctional):
    """alpha sum_i I_vol,i + (1 - alpha) sum_i I_strain,i over the atrial-systole points as a function of
    the elastic parameters (see the module docstring)."""

    supports_gauss_newton = True
    eager_gradient = True

    def __init__(self, model: ContractionModel, pressures: Sequence[float], volumes_mL: Sequence[float],
                 strains: Sequence[np.ndarray] | None = None, *, alpha: float = 1.0,
                 parameters: Sequence[str] = PASSIVE_PARAMETERS, bounds=PASSIVE_BOUNDS,
                 max_pressure_increment: float = MAX_PRESSURE_INCREMENT, strain_covariance=None,
                 strain_variances: Sequence[float] | None = None):
        pressures = np.asarray(pressures, float)
        volumes = np.asarray(volumes_mL, float) * 1000.0
        if pressures.size == 0 or pressures.size != volumes.size:
            raise InputError("the passive fit needs one volume per atrial-systole pressure", field="volume_mL")
        if not 0.0 <= alpha <= 1.0:
            raise InputError(f"passive alpha {alpha} outside [0, 1]", field="passive-alpha")
        if alpha > 0 and not np.all(np.isfinite(volumes)):
            raise InputError("a volume of the atrial-systole points is missing", field="volume_mL",
                             fix="give the cavity volume of every point used for the elastic parameters")
        if alpha < 1 and strains is None:
            raise InputError("a passive fit with strains needs the atrial-systole strains", field="strains")
        law_names = model.mechanics.model.law.parameter_names
        unknown = [p for p in parameters if p not in law_names]
        if unknown:
            raise InputError(f"unknown elastic parameter(s) {unknown}", field="parameters",
                             fix=f"choose from {', '.join(law_names)}")
        super().__init__(Controls([(p, 1) for p in parameters], lower=bounds[0], upper=bounds[1]))
        self.model = model
        self.pressures = pressures
        self.V_obs = volumes
        self.alpha = float(alpha)
        n_obs = model.strain.n_obs
        self.eps_obs = [np.full(n_obs, np.nan) if strains is None else np.asarray(e, float).reshape(n_obs)
                        for e in (strains if strains is not None else [None] * pressures.size)]
        cov = strain_weighting.strain_covariance(strain_covariance)
        variances = np.ones(pressures.size) if strain_variances is None else np.asarray(strain_variances, float)
        if variances.shape != (pressures.size,):
            raise InputError(f"{variances.size} strain noise variances for {pressures.size} points",
                             field="strain_noise")
        #: per point: M of the whitened strain residuals over its measured strains (None: equal weights)
        self.whitening = [strain_weighting.strain_whitening(cov, np.isfinite(e), float(v))
                          for e, v in zip(self.eps_obs, variances)]
        self.parameters = tuple(parameters)
        pb = model.mechanics
        self.solver = ContinuationSolver(pb, max_increment={"pressure:endo": max_pressure_increment},
                                         newton=newton_options(), max_halvings=MAX_HALVINGS,
                                         intermediate_rtol=INTERMEDIATE_RTOL)
        self._states: list[tuple[np.ndarray, dict] | None] = [None] * pressures.size
        self.stats = {"newton_iterations": 0, "sensitivity_solves": 0, "forward_solves": 0, "forward_s": 0.0}

    def _inputs(self, m, pressure) -> dict:
        over = {k: np.atleast_1d(float(v)) for k, v in zip(self.parameters, m)}
        over.update({"pressure:endo": np.array([float(pressure)]), "gamma": np.zeros(self.model.n_vertices)})
        return self.model.mechanics.with_inputs(over)

    def _residuals(self, i: int, w) -> tuple[np.ndarray, np.ndarray]:
        """Residuals of point i and their state Jacobian (n_r, n_free)."""
        pb, vol, st = self.model.mechanics, self.model.volume, self.model.strain
        r, C = [], []
        if self.alpha > 0:
            r.append([np.sqrt(self.alpha) * (vol.value(w) - self.V_obs[i]) / self.V_obs[i]])
            C.append(np.sqrt(self.alpha) / self.V_obs[i] * vol.gradient(w)[pb.free][None, :])
        mask = np.isfinite(self.eps_obs[i])
        if self.alpha < 1 and mask.any():
            d, D = st.values(w)[mask] - self.eps_obs[i][mask], st.jacobian(w)[mask][:, pb.free]
            if self.whitening[i] is not None:
                d, D = self.whitening[i] @ d, self.whitening[i] @ D
            r.append(np.sqrt(1 - self.alpha) * d)
            C.append(np.sqrt(1 - self.alpha) * D.toarray())
        return np.concatenate(r), np.vstack(C)

    def compute(self, m, *, gradient: bool, gauss_newton: bool) -> Evaluation:
        pb = self.model.mechanics
        rs, Js, vols = [], [], []
        prev = (pb.zero_state(), self.model.unloaded_inputs())
        started = time.perf_counter()
        for i, p in enumerate(self.pressures):
            target = self._inputs(m, p)
            w0, start = self._states[i] if self._states[i] is not None else prev
            res = self.solver.solve({k: target[k] for k in (*self.parameters, "pressure:endo", "gamma")}, w0, start)
            self.stats["newton_iterations"] += res.iterations
            self.stats["forward_solves"] += 1
            self._states[i] = (res.w.copy(), dict(target))
            prev = self._states[i]
            r, C = self._residuals(i, res.w)
            dRdm = np.column_stack([pb.input_jacobian(res.w, k, target).toarray()[:, 0] for k in self.parameters])
            dw = tangent_solve(pb, res, -dRdm)
            self.stats["sensitivity_solves"] += 1
            rs.append(r)
            Js.append(C @ dw)
            vols.append(self.model.volume.value(res.w) / 1000.0)
        self.stats["forward_s"] += time.perf_counter() - started
        r = np.concatenate(rs)
        Jr = np.vstack(Js)
        report = {"volumes_mL": vols, "residual_norm": float(np.linalg.norm(r))}
        return Evaluation(float(r @ r), 2.0 * Jr.T @ r, 2.0 * Jr.T @ Jr, report=report)

    def states(self, m) -> list[np.ndarray]:
        """Equilibria at the atrial-systole pressures for the parameters ``m``."""
        self.evaluate(m, gradient=False)
        return [s[0] for s in self._states]


#: the name of eq. 3.15's functional (alpha = 1)
PassiveVolumeMisfit = AtrialSystoleMisfit


def identifiability(gauss_newton: np.ndarray, params: Sequence[float], names: Sequence[str]) -> dict:
    """Correlation and condition number of the Gauss-Newton matrix in relative (log) parameters."""
    m = np.asarray(params, float)
    H = np.asarray(gauss_newton, float) * np.outer(m, m)
    d = np.sqrt(np.maximum(np.diag(H), 1e-300))
    corr = H / np.outer(d, d)
    ev = np.linalg.eigvalsh(H)
    out = {"condition_number": float(ev.max() / max(ev.min(), 1e-300))}
    if len(names) == 2:
        out["correlation"] = float(corr[0, 1])
    else:
        out["correlation_matrix"] = corr.tolist()
    return out


def fit_passive(model: ContractionModel, pressures, volumes_mL, material0: Mapping[str, float] | None = None, *,
                strains=None, alpha: float = 1.0, parameters: Sequence[str] = PASSIVE_PARAMETERS,
                options: Mapping | None = None, strain_covariance=None,
                strain_variances: Sequence[float] | None = None) -> FitResult:
    """a, a_f (b, b_f fixed at ``material0``/the model's values) from the atrial-systole points, IPOPT with
    the Gauss-Newton Hessian in log variables from ``material0``.  ``report["states"]`` holds the equilibria,
    ``report["material"]`` the full parameter set and ``report["identifiability"]`` the correlation of the
    estimated pair at the optimum."""
    if material0:
        model.set_material(material0)
    start = model.material
    rf = AtrialSystoleMisfit(model, pressures, volumes_mL, strains, alpha=alpha, parameters=parameters,
                             strain_covariance=strain_covariance, strain_variances=strain_variances)
    m0 = [start[p] for p in parameters]
    opts = {**PASSIVE_IPOPT_OPTIONS, **dict(options or {})}
    res = minimize(rf, m0, method="ipopt", hessian="gauss-newton", scaling="log", options=opts)
    fitted = {**start, **{k: float(res.params[k]) for k in parameters}}
    model.set_material(fitted)
    m = np.array([fitted[p] for p in parameters])
    res.report["states"] = rf.states(m)
    res.report["material"] = fitted
    res.report["identifiability"] = identifiability(rf.gauss_newton(m), m, parameters)
    res.report["alpha"] = alpha
    return res


__all__ = ["AtrialSystoleMisfit", "PassiveVolumeMisfit", "fit_passive", "identifiability", "PASSIVE_PARAMETERS",
           "PASSIVE_BOUNDS"]
