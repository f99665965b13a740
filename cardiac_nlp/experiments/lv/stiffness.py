"""Heterogeneous passive stiffness from regional strains (thesis Paper III, §4.2.3-4.2.4).

The question (eqs. 4.4-4.7): on a reference geometry Omega (the image mesh, or an unloaded estimate of it,
:mod:`~cardiac_nlp.experiments.lv.unloading`), find the reduced Holzapfel-Ogden parameters of eq. 4.1 --
each of a, b, a_f, b_f a P1 field (one value per vertex), a constant, or fixed -- that minimise

    I = I_data + lam I_smooth,
    I_data   = sum_{i >= 1} sum_{j in 1..16} sum_{k in c,r,l} (e_k . <F_i F_0^{-1}>_j e_k - 1 - eps_ijk)^2,   (4.5)
    I_smooth = 1/|Omega| sum_{z fitted field} int_Omega |Grad z|^2 dV,                                 (4.6)

subject to R(w_i; m, p_i) = 0 at every measured cavity pressure p_i (eq. 4.4: isochoric law, follower
pressure on the endocardium, u_z = 0 and springs k on the base).  Time point 0 is the image: F_0 is the
*simulated* deformation gradient of the reference at the image pressure p_0, so the model strains are
measured from the same configuration as the image-based ones.  ``eps_ijk`` are the measured strains
diag_crl(F~_i) - 1 (the strain CSV stores diag F - 1, i.e. zero at the image time); the directions e_k and
the AHA segments are those of the image mesh (segment 17, the apex, is not observed).

* :class:`StrainSeries` -- the data: pressures with the image time first and segment strains (NaN = missing).
* :class:`StiffnessProblem` -- geometry, law, boundary conditions, observation (eq. 4.5 with both states
  variable, :class:`~cardiac_nlp.mechanics.observations.RelativeDeformation`), smoothing matrix and the
  controls: ``fit`` names the fitted parameters, ``homogeneous`` makes them constants instead of fields.
* :class:`StiffnessMisfit` -- the :class:`~cardiac_nlp.nlp.reduced.ReducedFunctional`.  One Newton solve per
  time point, warm started from the previous evaluation's state at the same pressure (parameter
  continuation; on failure a pressure continuation from the previous time point).  Derivatives use Newton's
  factorisations right after each solve:

  - few controls (constants): forward sensitivities S_i = -K_i^{-1} dR_i/dm (one right-hand side per
    control), exact Jacobian dr/dm = dr_i/dw_i S_i + dr_i/dw_0 S_0, gradient 2 J^T r and Gauss-Newton
    2 J^T J with no extra factorisation;
  - fields: one adjoint per time point, K_i^T lam_i = dI/dw_i, dI/dm = -sum_i lam_i^T dR_i/dm; time point 0
    collects dI/dw_0 from every later time point, so its adjoint comes last (one refactorisation).  The
    Gauss-Newton matrix uses the same adjoints with one right-hand side per observation (<= 48 per time
    point), J = -Lambda^T dR/dm.

  Both paths give the same numbers (tested); which is used follows the number of right-hand sides.
* :func:`fit_stiffness` -- one fit through :func:`cardiac_nlp.nlp.minimize.minimize` (IPOPT, log scaling:
  the parameters stay positive and their relative steps keep the forward solves easy).
* :func:`segment_averages` -- the regional parameter table (thesis Table 4.3).
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Mapping, Sequence

import numpy as np
import scipy.sparse as sp

from ...errors import ConvergenceError, InputError
from ...geometry.aha import SEGMENT_NAMES
from ...geometry.fibres import p1_stiffness
from ...mechanics.adjoint import adjoint_solve, tangent_solve
from ...mechanics.newton import ContinuationSolver, NewtonOptions, NewtonResult
from ...mechanics.observations import RelativeDeformation
from ...nlp.controls import Controls
from ...nlp.minimize import minimize
from ...nlp.reduced import Evaluation, ReducedFunctional
from ...nlp.result import FitResult
from .data import DIRECTIONS, LVMeasurements
from .model import PAPER2_MATERIAL, LVGeometry, cavity_volume, lv_mechanics

log = logging.getLogger(__name__)

#: the reduced Holzapfel-Ogden parameters (eq. 4.1), in control order
PARAMETERS = ("a", "b", "a_f", "b_f")
#: accepted spellings on the command line and in files
NAME_ALIASES = {"a": "a", "b": "b", "af": "a_f", "a_f": "a_f", "a-f": "a_f", "bf": "b_f", "b_f": "b_f",
                "b-f": "b_f"}
#: positivity bounds (kPa for a, a_f; dimensionless exponents b, b_f)
DEFAULT_LOWER = {"a": 0.05, "b": 0.5, "a_f": 0.05, "b_f": 0.5}
DEFAULT_UPPER = {"a": 200.0, "b": 60.0, "a_f": 200.0, "b_f": 60.0}
#: AHA segments fitted in Paper III (the apex, 17, excluded)
FITTED_SEGMENTS = tuple(range(1, 17))
#: basal spring of Paper III (kPa/mm, §4.3.2: 0.1 avoided both buckling and rigid translation)
DEFAULT_SPRING = 0.1
#: controls up to which derivatives use forward sensitivities instead of adjoints
FORWARD_SENSITIVITY_MAX_CONTROLS = 16


def parameter_name(text: str) -> str:
    """The canonical name (a, b, a_f, b_f) of ``text`` (af, bf, a-f accepted)."""
    key = str(text).strip().lower()
    if key not in NAME_ALIASES:
        raise InputError(f"unknown material parameter '{text}'", field="parameter",
                         fix="use a, b, af (a_f) or bf (b_f)")
    return NAME_ALIASES[key]


# ------------------------------------------------------------------------------------------------ data
@dataclass
class StrainSeries:
    """Pressures (n_t,) in kPa with the image time first, and the measured strains diag_crl(F~_i) - 1 as
    (n_t, len(segment_ids), 3) over (c, r, l); NaN where not measured.  Time 0 is the strain reference."""

    pressures: np.ndarray
    strains: np.ndarray
    segment_ids: tuple = FITTED_SEGMENTS
    times: np.ndarray | None = None
    volumes_mL: np.ndarray | None = None
    source: str = "<memory>"

    def __post_init__(self):
        self.pressures = np.asarray(self.pressures, float).reshape(-1)
        self.strains = np.asarray(self.strains, float)
        self.segment_ids = tuple(int(s) for s in self.segment_ids)
        n = self.pressures.size
        if self.times is None:
            self.times = np.arange(n, dtype=float)
        self.times = np.asarray(self.times, float)
        if self.volumes_mL is None:
            self.volumes_mL = np.full(n, np.nan)
        self.volumes_mL = np.asarray(self.volumes_mL, float)
        if n < 2:
            raise InputError(f"{n} time point(s): the strains of Paper III need the image time and at least one "
                             "later pressure", source=self.source, field="time",
                             fix="give the image (reference) time and the later time points")
        if self.strains.shape != (n, len(self.segment_ids), 3):
            raise InputError(f"strain array of shape {self.strains.shape}, expected "
                             f"({n}, {len(self.segment_ids)}, 3)", source=self.source, field="strain")
        if not np.all(np.isfinite(self.pressures)) or np.any(self.pressures < 0):
            raise InputError("pressures must be finite and >= 0 kPa", source=self.source, field="pressure_kPa")
        if not np.any(np.isfinite(self.strains[1:])):
            raise InputError("no strains after the image time", source=self.source, field="strain",
                             fix="give strains at the time points after the first (image) one")
        first = self.strains[0][np.isfinite(self.strains[0])]
        if first.size and np.max(np.abs(first)) > 1e-12:
            log.warning("%s: strains at the image time are not zero (max |eps| = %.3g); eq. 4.5 measures strains "
                        "from the image, so they are ignored", self.source, np.max(np.abs(first)))

    @classmethod
    def from_measurements(cls, meas: LVMeasurements, segment_ids: Sequence[int] = FITTED_SEGMENTS) -> "StrainSeries":
        """The series of :class:`~cardiac_nlp.experiments.lv.data.LVMeasurements`: the first time point is
        the image; later time points without any strain of these segments are left out (no forward solve)."""
        seg = np.asarray(list(segment_ids), int)
        eps = meas.strains[:, seg - 1, :]
        keep = [0] + [k for k in range(1, meas.n_times) if np.any(np.isfinite(eps[k]))]
        return cls(meas.pressure_kPa[keep], eps[keep], tuple(seg.tolist()), meas.times[keep],
                   meas.volume_mL[keep], meas.source)

    @property
    def n_times(self) -> int:
        return int(self.pressures.size)

    def observed(self) -> np.ndarray:
        """Mask (n_t - 1, n_obs) of the measured entries after the image time (segment-major)."""
        return np.isfinite(self.strains[1:].reshape(self.n_times - 1, -1))

    def targets(self) -> np.ndarray:
        """Measured e_k . F~ e_k (= strain + 1), (n_t - 1, n_obs), NaN where not measured."""
        return self.strains[1:].reshape(self.n_times - 1, -1) + 1.0


# ------------------------------------------------------------------------------------------------ problem
def _bound_map(given, default: Mapping[str, float]) -> dict:
    out = dict(default)
    for k, v in (given or {}).items():
        out[parameter_name(k)] = float(v)
    return out


class StiffnessProblem:
    """Geometry, data, controls and forward model of the stiffness fit (see the module docstring).

    Parameters
    ----------
    geom:
        the reference geometry: mesh (Omega), fibres (per vertex or per cell), AHA cell segments and the
        (c, r, l) directions of the image mesh (per vertex).
    series:
        the measured pressures and strains.
    values:
        values of all four parameters: the fixed ones, and the default start of the fitted ones (numbers or
        one value per vertex).
    fit:
        names of the fitted parameters (default all four).
    homogeneous:
        fitted parameters are constants (one control each) instead of P1 fields.
    lam:
        weight of I_smooth (eq. 4.7; irrelevant for constants).
    spring:
        basal spring k (kPa/mm).
    lower, upper:
        bounds per parameter name (defaults :data:`DEFAULT_LOWER`, :data:`DEFAULT_UPPER`).
    """

    def __init__(self, geom: LVGeometry, series: StrainSeries, values: Mapping[str, float | np.ndarray], *,
                 fit: Sequence[str] = PARAMETERS, homogeneous: bool = False, lam: float = 0.0,
                 spring: float = DEFAULT_SPRING, lower: Mapping | None = None, upper: Mapping | None = None,
                 newton: NewtonOptions | None = None, max_pressure_step: float = 0.25,
                 quadrature_degree: int = 2):
        self.geom = geom
        self.series = series
        self.fit = tuple(dict.fromkeys(parameter_name(n) for n in fit))
        if not self.fit:
            raise InputError("nothing to fit", field="fit", fix="name at least one of a, b, af, bf")
        self.fit = tuple(n for n in PARAMETERS if n in self.fit)
        self.homogeneous = bool(homogeneous)
        if not (np.isfinite(lam) and lam >= 0):
            raise InputError(f"lam must be a number >= 0, got {lam}", field="lam")
        self.lam = float(lam)
        if not (np.isfinite(spring) and spring >= 0):
            raise InputError(f"the basal spring must be >= 0 kPa/mm, got {spring}", field="spring")
        self.spring = float(spring)
        nv = geom.n_vertices
        self.values = {}
        for name in PARAMETERS:
            if name not in {parameter_name(k) for k in values}:
                raise InputError(f"no value for '{name}'", field=name, fix="give a, b, af and bf")
        for k, v in values.items():
            arr = np.atleast_1d(np.asarray(v, float)).reshape(-1)
            if arr.size not in (1, nv) or not np.all(np.isfinite(arr)) or np.any(arr <= 0):
                raise InputError(f"'{k}' must be a positive number or {nv} positive vertex values", field=k,
                                 fix="stiffnesses and exponents are > 0")
            self.values[parameter_name(k)] = arr
        self.lower = _bound_map(lower, DEFAULT_LOWER)
        self.upper = _bound_map(upper, DEFAULT_UPPER)
        for n in self.fit:
            if not 0 < self.lower[n] < self.upper[n]:
                raise InputError(f"bounds of '{n}' must satisfy 0 < lower < upper", field=n)
        size = 1 if self.homogeneous else nv
        self.controls = Controls([(n, size) for n in self.fit], [self.lower[n] for n in self.fit],
                                 [self.upper[n] for n in self.fit])
        self.newton = newton or NewtonOptions(atol=1e-10, rtol=1e-12)
        self.max_pressure_step = float(max_pressure_step)
        self.mechanics = lv_mechanics(geom, {n: self.values[n] for n in PARAMETERS}, spring=self.spring,
                                      quadrature_degree=quadrature_degree)
        self.strain = RelativeDeformation(self.mechanics, geom.segments, geom.directions,
                                          segment_ids=series.segment_ids)
        self.volume = cavity_volume(self.mechanics)
        self.wall_volume = float(geom.mesh.volume())
        self.K_smooth = p1_stiffness(geom.mesh) / self.wall_volume
        self.mask = series.observed()
        self.targets = np.where(self.mask, series.targets(), 0.0)

    # -- controls <-> material ------------------------------------------------------------------------
    @property
    def n_vertices(self) -> int:
        return self.geom.n_vertices

    @property
    def pressures(self) -> np.ndarray:
        return self.series.pressures

    def initial_controls(self, start: Mapping[str, float | np.ndarray] | None = None) -> np.ndarray:
        """Controls from ``start`` (by parameter name; default :attr:`values`), clipped to the bounds."""
        vals = dict(self.values)
        for k, v in (start or {}).items():
            vals[parameter_name(k)] = np.atleast_1d(np.asarray(v, float))
        blocks = {}
        for n in self.fit:
            v = vals[n]
            if self.homogeneous and v.size > 1:
                v = np.array([float(np.mean(v))])
            blocks[n] = v
        return self.controls.clip(self.controls.join(blocks))

    def material(self, m) -> dict[str, np.ndarray]:
        """All four parameters (arrays of 1 or n_vertices values) at controls ``m``."""
        out = {n: self.values[n] for n in PARAMETERS}
        for n, v in self.controls.split(m).items():
            out[n] = np.atleast_1d(np.asarray(v, float))
        return out

    def smoothing(self, m) -> tuple[float, np.ndarray]:
        """I_smooth (eq. 4.6 over the fitted fields) and its gradient."""
        m = np.asarray(m, float)
        g = np.zeros_like(m)
        value = 0.0
        if self.homogeneous:
            return 0.0, g
        for n in self.fit:
            sl = self.controls.block(n)
            Kz = self.K_smooth @ m[sl]
            value += float(m[sl] @ Kz)
            g[sl] = 2.0 * Kz
        return value, g

    def smoothing_hessian(self) -> sp.csr_matrix | None:
        """The constant Hessian of I_smooth (block diagonal), None for constants."""
        if self.homogeneous:
            return None
        return sp.block_diag([2.0 * self.K_smooth] * len(self.fit), format="csr")

    def inputs(self, material: Mapping[str, np.ndarray], k: int) -> dict:
        return self.mechanics.with_inputs({**material, "pressure:endo": np.array([self.pressures[k]])})

    def solver(self) -> ContinuationSolver:
        return ContinuationSolver(self.mechanics, max_increment={"pressure:endo": self.max_pressure_step},
                                  newton=self.newton)

    # -- observations ---------------------------------------------------------------------------------
    def model_deformation(self, states: Sequence[np.ndarray]) -> np.ndarray:
        """Model e_k . <F_i F_0^{-1}> e_k for i >= 1, (n_t - 1, n_obs)."""
        return np.array([self.strain.values(states[0], w) for w in states[1:]])

    def model_strains(self, states: Sequence[np.ndarray]) -> np.ndarray:
        """Model strains diag_crl(F_i F_0^{-1}) - 1 as (n_t, n_segments, 3) (zero at the image time)."""
        d = self.model_deformation(states) - 1.0
        out = np.zeros((len(states), len(self.series.segment_ids), len(DIRECTIONS)))
        out[1:] = d.reshape(len(states) - 1, len(self.series.segment_ids), len(DIRECTIONS))
        return out

    def data_misfit(self, states: Sequence[np.ndarray]) -> float:
        r = np.where(self.mask, self.model_deformation(states) - self.targets, 0.0)
        return float(np.sum(r * r))

    def volumes_mL(self, states: Sequence[np.ndarray]) -> np.ndarray:
        return np.array([self.volume.value_ml(w) for w in states])

    def reference_volume_mL(self) -> float:
        return self.volume.value_ml(self.mechanics.zero_state())


# ------------------------------------------------------------------------------------------------ functional
@dataclass
class _Derivatives:
    """What is accumulated over the time points of one evaluation."""

    gradient: np.ndarray | None = None
    rhs0: np.ndarray | None = None  # adjoint path: dI/dw_0 (all dofs)
    jac_rows: list = field(default_factory=list)  # Gauss-Newton: dr_i/dm per time point i >= 1
    lam0_rhs: list = field(default_factory=list)  # adjoint GN path: (dr_i/dw_0)^T blocks


class StiffnessMisfit(ReducedFunctional):
    """I(m) = I_data + lam I_smooth with the states eliminated (see the module docstring).

    ``stats`` counts newton_iterations, forward_solves (time-point solves), adjoint_solves (right-hand sides
    of the adjoint or sensitivity solves) and failures.  ``states`` are the equilibria of the last
    successful evaluation (one per time point, at controls ``states_at``), ``eager_gauss_newton`` computes the Gauss-Newton matrix with
    every evaluation (set by :func:`fit_stiffness` for ``hessian="gauss-newton"``: the factorisations are
    fresh right after each solve).
    """

    supports_gauss_newton = True
    eager_gradient = True

    def __init__(self, problem: StiffnessProblem, *, sensitivities: str | None = None):
        super().__init__(problem.controls)
        self.problem = problem
        self.solver = problem.solver()
        n_t = problem.series.n_times
        self._w: list[np.ndarray | None] = [None] * n_t
        self._inp: list[dict | None] = [None] * n_t
        self.states: list[np.ndarray] | None = None
        self.states_at: np.ndarray | None = None  # the controls of ``states``
        self.eager_gauss_newton = False
        if sensitivities is None:
            sensitivities = "forward" if problem.controls.n <= FORWARD_SENSITIVITY_MAX_CONTROLS else "adjoint"
        if sensitivities not in ("forward", "adjoint"):
            raise InputError(f"unknown sensitivities '{sensitivities}'", field="sensitivities",
                             fix="use forward or adjoint")
        self.sensitivities = sensitivities
        self.stats = {"newton_iterations": 0, "forward_solves": 0, "adjoint_solves": 0, "failures": 0}

    # -- forward ----------------------------------------------------------------------------------------
    def _solve_time(self, k: int, material: dict, new_w: list, new_inp: list) -> NewtonResult:
        p, pb, cs = self.problem, self.problem.mechanics, self.solver
        target = {**material, "pressure:endo": np.array([p.pressures[k]])}
        if self._w[k] is not None:
            try:
                return cs.solve(target, self._w[k], self._inp[k])
            except ConvergenceError as exc:
                log.debug("time %d: parameter continuation failed (%s); continuing in pressure", k, exc)
        if k == 0:
            start_w, start = pb.zero_state(), pb.with_inputs({**material, "pressure:endo": np.array([0.0])})
        else:
            start_w, start = new_w[k - 1], new_inp[k - 1]
        return cs.solve(target, start_w, start)

    def solve_states(self, m) -> list[NewtonResult]:
        """The equilibria at every time point for controls ``m`` (warm started; updates :attr:`states`)."""
        return self._evaluate(np.asarray(m, float), derivatives=False, gauss_newton=False)[0]

    # -- derivatives of the observation at one time point -----------------------------------------------
    def _input_matrix(self, w, inputs) -> sp.csr_matrix:
        """dR_free/dm over the controls (n_free x n_controls)."""
        pb = self.problem.mechanics
        blocks = [pb.input_jacobian(w, n, inputs) for n in self.problem.fit]
        return sp.hstack(blocks, format="csr")

    def _input_vjp(self, w, lam, inputs) -> np.ndarray:
        pb = self.problem.mechanics
        vjp = pb.input_vjp(w, lam, list(self.problem.fit), inputs)
        return np.concatenate([np.atleast_1d(vjp[n]) for n in self.problem.fit])

    def _evaluate(self, m, *, derivatives: bool, gauss_newton: bool):
        p = self.problem
        pb = p.mechanics
        free = pb.free
        material = p.material(m)
        n_t = p.series.n_times
        new_w: list = [None] * n_t
        new_inp: list = [None] * n_t
        results: list[NewtonResult] = []
        d = _Derivatives()
        forward_mode = self.sensitivities == "forward"
        n_c = self.controls.n
        residual = np.zeros((n_t - 1, p.strain.n_obs))
        S0 = None
        try:
            for k in range(n_t):
                res = self._solve_time(k, material, new_w, new_inp)
                self.stats["newton_iterations"] += int(res.iterations)
                self.stats["forward_solves"] += 1
                new_w[k], new_inp[k] = res.w.copy(), dict(pb.inputs)
                results.append(res)
                if k == 0:
                    if derivatives and forward_mode:
                        S0 = self._sensitivity(res, new_inp[0])
                    continue
                mask = p.mask[k - 1]
                r = np.where(mask, p.strain.values(new_w[0], res.w) - p.targets[k - 1], 0.0)
                residual[k - 1] = r
                if not derivatives:
                    continue
                J0, Jk = p.strain.jacobians(new_w[0], res.w)
                J0 = J0[mask]
                Jk = Jk[mask]
                rm = r[mask]
                if forward_mode:
                    Sk = self._sensitivity(res, new_inp[k])
                    Jm = np.asarray(Jk[:, free] @ Sk + J0[:, free] @ S0)  # (n_obs_k, n_c)
                    d.jac_rows.append((mask, Jm))
                elif gauss_newton:
                    lam_k = self._adjoint(res, Jk[:, free].T.toarray())
                    dRdm = self._input_matrix(res.w, new_inp[k])
                    d.jac_rows.append((mask, -np.asarray((dRdm.T @ lam_k).T)))
                    d.lam0_rhs.append(J0)
                else:
                    lam_k = self._adjoint(res, 2.0 * (Jk.T @ rm)[free])
                    gk = -self._input_vjp(res.w, lam_k, new_inp[k])
                    d.gradient = gk if d.gradient is None else d.gradient + gk
                    g0 = 2.0 * (J0.T @ rm)
                    d.rhs0 = g0 if d.rhs0 is None else d.rhs0 + g0
            if derivatives and not forward_mode:
                if gauss_newton:
                    rhs = sp.vstack(d.lam0_rhs, format="csr")
                    lam0 = self._adjoint(results[0], rhs[:, free].T.toarray())
                    J_0 = -np.asarray((self._input_matrix(results[0].w, new_inp[0]).T @ lam0).T)
                    row = 0
                    for i, (mask, Jm) in enumerate(d.jac_rows):
                        n_k = int(mask.sum())
                        d.jac_rows[i] = (mask, Jm + J_0[row:row + n_k])
                        row += n_k
                elif d.rhs0 is not None:
                    lam0 = self._adjoint(results[0], d.rhs0[free])
                    d.gradient = d.gradient - self._input_vjp(results[0].w, lam0, new_inp[0])
        except ConvergenceError:
            self.stats["failures"] += 1
            raise
        self._w, self._inp = new_w, new_inp
        self.states = [w.copy() for w in new_w]
        self.states_at = np.array(m, float)
        grad = gn = None
        if derivatives and d.jac_rows:
            grad = np.zeros(n_c)
            gn = np.zeros((n_c, n_c)) if (gauss_newton or forward_mode) else None
            for k, (mask, Jm) in enumerate(d.jac_rows):
                rm = residual[k][mask]
                grad += 2.0 * (Jm.T @ rm)
                if gn is not None:
                    gn += 2.0 * (Jm.T @ Jm)
        elif derivatives:
            grad = d.gradient if d.gradient is not None else np.zeros(n_c)
        return results, residual, grad, gn

    def _sensitivity(self, res: NewtonResult, inputs) -> np.ndarray:
        """S = -K^{-1} dR/dm on the free dofs (n_free x n_controls), with Newton's factorisation."""
        rhs = -self._input_matrix(res.w, inputs).toarray()
        self.stats["adjoint_solves"] += rhs.shape[1]
        return tangent_solve(self.problem.mechanics, res, rhs)

    def _adjoint(self, res: NewtonResult, rhs: np.ndarray) -> np.ndarray:
        self.stats["adjoint_solves"] += 1 if rhs.ndim == 1 else rhs.shape[1]
        return adjoint_solve(self.problem.mechanics, res, rhs)

    # -- the contract ---------------------------------------------------------------------------------------
    def compute(self, m, *, gradient: bool, gauss_newton: bool) -> Evaluation:
        p = self.problem
        want_gn = gauss_newton or self.eager_gauss_newton
        derivs = gradient or want_gn or self.eager_gradient
        _, residual, grad, gn = self._evaluate(m, derivatives=derivs, gauss_newton=want_gn)
        I_data = float(np.sum(residual ** 2))
        I_smooth, g_smooth = p.smoothing(m)
        value = I_data + p.lam * I_smooth
        if grad is not None:
            grad = grad + p.lam * g_smooth
        if gn is not None and want_gn:
            H = p.smoothing_hessian()
            if H is not None and p.lam > 0:
                gn = gn + p.lam * H.toarray()
        else:
            gn = None
        report = {"I_data": I_data, "I_smooth": I_smooth, "lam": p.lam, "I": value}
        return Evaluation(value, grad, gn, report=report)


# ------------------------------------------------------------------------------------------------ fits
@dataclass
class StiffnessSettings:
    """Everything that defines one stiffness fit besides geometry and data (plain data: picklable, and
    :meth:`as_dict` is the checkpoint fingerprint).  ``values``: the fixed parameters and the default start."""

    values: dict = field(default_factory=lambda: dict(PAPER2_MATERIAL))
    fit: tuple = PARAMETERS
    homogeneous: bool = False
    lam: float = 0.0
    spring: float = DEFAULT_SPRING
    lower: dict = field(default_factory=dict)
    upper: dict = field(default_factory=dict)
    method: str = "ipopt"
    hessian: str = "auto"
    scaling: str = "log"
    options: dict = field(default_factory=dict)

    def __post_init__(self):
        self.values = {parameter_name(k): v for k, v in dict(self.values).items()}
        self.fit = tuple(n for n in PARAMETERS if n in {parameter_name(k) for k in self.fit})
        self.lower = {parameter_name(k): float(v) for k, v in dict(self.lower).items()}
        self.upper = {parameter_name(k): float(v) for k, v in dict(self.upper).items()}

    def problem(self, geom: LVGeometry, series: StrainSeries) -> "StiffnessProblem":
        return StiffnessProblem(geom, series, self.values, fit=self.fit, homogeneous=self.homogeneous,
                                lam=self.lam, spring=self.spring, lower=self.lower, upper=self.upper)

    def optimiser(self) -> dict:
        """Keyword arguments of :func:`fit_stiffness`."""
        return {"method": self.method, "hessian": self.hessian, "scaling": self.scaling,
                "options": dict(self.options)}

    def with_lam(self, lam: float) -> "StiffnessSettings":
        from dataclasses import replace

        return replace(self, lam=float(lam))

    def as_dict(self) -> dict:
        vals = {k: (float(np.asarray(v).reshape(-1)[0]) if np.asarray(v).size == 1 else np.asarray(v, float))
                for k, v in self.values.items()}
        return {"values": vals, "fit": list(self.fit), "homogeneous": self.homogeneous, "lam": self.lam,
                "spring": self.spring, "lower": self.lower, "upper": self.upper, "method": self.method,
                "hessian": self.hessian, "scaling": self.scaling, "options": self.options}


#: IPOPT options of the stiffness fits (besides the driver's defaults and :func:`objective_scale`)
IPOPT_OPTIONS = {"max_iter": 300}


def objective_scale(problem: "StiffnessProblem") -> float:
    """IPOPT's objective scaling factor: 1 / I_data of the undeformed model, sum of the squared measured
    strains (the size of the data).  The driver's default 1 / I(m0) fails inside Algorithm 2: later
    iterations start next to an optimum with I ~ 1e-12 .. 1e-15, and a tolerance relative to that is below
    the round-off of the forward solves, so IPOPT would never stop."""
    size = float(np.sum(np.where(problem.mask, problem.targets - 1.0, 0.0) ** 2))
    return 1.0 / size if size > 0 else 1.0


#: ``hessian="auto"`` uses the (dense) Gauss-Newton matrix up to this many controls, L-BFGS above
AUTO_GAUSS_NEWTON_MAX_CONTROLS = 3000
#: a dense Gauss-Newton matrix beyond this many controls would not fit in memory (8 n^2 bytes, IPOPT's copy)
GAUSS_NEWTON_MAX_CONTROLS = 12000


def resolve_hessian(hessian: str, n_controls: int) -> str:
    """``auto`` -> ``gauss-newton`` for at most :data:`AUTO_GAUSS_NEWTON_MAX_CONTROLS` controls, else
    ``limited-memory``; an explicit Gauss-Newton request beyond :data:`GAUSS_NEWTON_MAX_CONTROLS` is refused."""
    if hessian == "auto":
        return "gauss-newton" if n_controls <= AUTO_GAUSS_NEWTON_MAX_CONTROLS else "limited-memory"
    if hessian == "gauss-newton" and n_controls > GAUSS_NEWTON_MAX_CONTROLS:
        raise InputError(f"a dense Gauss-Newton matrix of {n_controls} controls needs "
                         f"{8 * n_controls ** 2 / 1e9:.1f} GB", field="hessian",
                         fix="use --hessian limited-memory (or auto), or a coarser mesh")
    return hessian


def fit_stiffness(misfit: StiffnessMisfit, start: Mapping[str, float | np.ndarray] | np.ndarray | None = None, *,
                  method: str = "ipopt", hessian: str = "auto", scaling: str = "log",
                  options: Mapping | None = None) -> FitResult:
    """Minimise I from ``start`` (by name, or a control vector; default the problem's values).

    ``report`` gets I_data, I_smooth and the parts at the optimum; ``misfit.states`` hold the equilibria
    there.  ``hessian``: ``auto`` (default, :func:`resolve_hessian`), ``gauss-newton`` or
    ``limited-memory``; ``method``: ``ipopt`` or ``slsqp`` (the thesis's optimiser).
    """
    p = misfit.problem
    if start is None or isinstance(start, Mapping):
        m0 = p.initial_controls(start)
    else:
        m0 = p.controls.clip(np.asarray(start, float))
    hessian = resolve_hessian(hessian, p.controls.n)
    misfit.eager_gauss_newton = method == "ipopt" and hessian == "gauss-newton"
    options = dict(options or {})
    if method == "slsqp":
        opts = {"maxiter": int(options.pop("max_iter", IPOPT_OPTIONS["max_iter"])), **options}
    else:
        opts = {**IPOPT_OPTIONS, "obj_scaling_factor": objective_scale(p), **options}
    try:
        res = minimize(misfit, m0, method=method, hessian=hessian, scaling=scaling, options=opts)
    finally:
        misfit.eager_gauss_newton = False
    m = res.x
    if misfit.states_at is None or not np.array_equal(m, misfit.states_at):
        misfit.solve_states(m)  # the optimiser's last evaluation may have been a trial point
    return res


def segment_averages(geom: LVGeometry, values: np.ndarray | float, segment_ids: Sequence[int] = range(1, 18)) -> np.ndarray:
    """Volume averages over AHA segments of a P1 field (or a constant): (len(segment_ids),)."""
    mesh = geom.mesh
    v = np.atleast_1d(np.asarray(values, float))
    vol = np.abs(mesh.cell_volumes())
    cell_mean = np.full(mesh.n_cells, v[0]) if v.size == 1 else v[mesh.cells].mean(axis=1)
    out = []
    for s in segment_ids:
        c = geom.segments == int(s)
        out.append(float(np.sum(vol[c] * cell_mean[c]) / np.sum(vol[c])) if np.any(c) else float("nan"))
    return np.asarray(out)


def regional_table(geom: LVGeometry, material: Mapping[str, np.ndarray], segment_ids: Sequence[int] = range(1, 17),
                   scar: Mapping[int, float] | None = None) -> list[dict]:
    """Rows {segment, name, a, b, a_f, b_f[, scar_fraction]} of segment averages (thesis Table 4.3)."""
    avg = {n: segment_averages(geom, material[n], segment_ids) for n in PARAMETERS}
    rows = []
    for i, s in enumerate(segment_ids):
        row = {"segment": int(s), "name": SEGMENT_NAMES[int(s)], **{n: float(avg[n][i]) for n in PARAMETERS}}
        if scar is not None:
            row["scar_fraction"] = float(scar.get(int(s), 0.0))
        rows.append(row)
    return rows


def mean_parameters(geom: LVGeometry, material: Mapping[str, np.ndarray]) -> dict:
    """Volume averages of the four parameters over the whole wall (thesis Table 4.2)."""
    mesh = geom.mesh
    vol = np.abs(mesh.cell_volumes())
    out = {}
    for n in PARAMETERS:
        v = np.atleast_1d(np.asarray(material[n], float))
        cm = np.full(mesh.n_cells, v[0]) if v.size == 1 else v[mesh.cells].mean(axis=1)
        out[n] = float(np.sum(vol * cm) / np.sum(vol))
    return out


__all__ = ["StrainSeries", "StiffnessProblem", "StiffnessSettings", "StiffnessMisfit", "fit_stiffness", "segment_averages",
           "regional_table", "mean_parameters", "parameter_name", "resolve_hessian", "PARAMETERS", "DEFAULT_LOWER", "DEFAULT_UPPER",
           "FITTED_SEGMENTS", "DEFAULT_SPRING"]
