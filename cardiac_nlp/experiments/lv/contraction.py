"""One LV contraction state (thesis Paper II, §3.2.1-3.2.7): problem, reduced functional, fits in both spaces.

The question both paths answer (thesis eq. 3.16 for one measurement point, with the squared gradient norm
of §3.2.7's L-criterion)::

    min_gamma  J(w, gamma) = alpha ((V_obs - V(w)) / V_obs)^2 + (1 - alpha) sum_{j,k} (eps_obs - eps_jk(w))^2
                             + lam ||Grad gamma||^2_{L2}
    s.t.       R(w, gamma) = 0           (eq. 3.3: Taylor-Hood, isochoric HO-TI law with active strain,
                                          follower blood pressure on endo, springs + u_z = 0 on the base)
               0 <= gamma_v <= gamma_max < 1   for every vertex (gamma is a P1 field)

* :class:`ContractionMisfit` -- the reduced functional: states by Newton continuation in gamma (warm started
  from the previous evaluation), gradient by one adjoint solve, K_FF^T lambda = dJ/dw_F,
  dJ/dgamma = 2 lam K gamma - lambda^T dR/dgamma (``MechanicsProblem.input_vjp(..., ['gamma'])``);
* :mod:`~cardiac_nlp.experiments.lv.contraction_fullspace` -- the same problem as one Pyomo NLP;
* :mod:`~cardiac_nlp.experiments.lv.contraction_fit` -- either space, one :class:`~cardiac_nlp.nlp.result.FitResult`.

Geometry and observations come from :mod:`cardiac_nlp.geometry` (prolate ellipsoid, rule-based fibres, AHA
segments, c/r/l directions) and :mod:`cardiac_nlp.mechanics.observations`; the data are synthetic (§3.2.4): a
Gaussian contraction wave along the long axis, observed volume and strains.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np
import scipy.sparse as sp

from ...materials.constitutive import ConstitutiveModel
from ...materials.laws import get_law
from ...mechanics.adjoint import adjoint_solve
from ...mechanics.newton import ContinuationSolver, NewtonOptions
from ...mechanics.problem import MechanicsProblem
from ...nlp.controls import Controls
from ...nlp.reduced import Evaluation, ReducedFunctional

#: reduced HO-TI parameters of the LV (kPa, -): a, b, a_f, b_f (order of magnitude of thesis Paper II)
DEFAULT_MATERIAL = {"a": 2.28, "b": 9.726, "a_f": 1.685, "b_f": 15.779}
#: coarse land2015 ellipsoid: n_long, n_circ, n_trans
COARSE_RESOLUTION = (4, 12, 1)


@dataclass
class LVContractionProblem:
    """The data, operators and forward solver of one LV contraction state (see the module docstring)."""

    mechanics: MechanicsProblem
    volume: Any  # observations.CavityVolume
    strain: Any  # observations.RegionalStrain
    V_obs: float  # mm^3
    eps_obs: np.ndarray
    alpha: float
    lam: float
    gamma_max: float
    K_reg: sp.csr_matrix  # P1 stiffness: ||Grad gamma||^2 = gamma^T K gamma
    pressure: float
    gamma_true: np.ndarray | None = None
    w_passive: np.ndarray | None = None  # equilibrium at gamma = 0 under the pressure
    newton: NewtonOptions = field(default_factory=lambda: NewtonOptions(atol=1e-10, rtol=1e-12))
    max_gamma_increment: float = 0.05

    @property
    def n_gamma(self) -> int:
        return self.mechanics.mesh.n_vertices

    def inputs(self, gamma) -> dict:
        return self.mechanics.with_inputs({"gamma": np.asarray(gamma, float)})

    def objective_parts(self, w, gamma) -> dict[str, float]:
        V = self.volume.value(w)
        eps = self.strain.values(w)
        gamma = np.asarray(gamma, float)
        parts = {"volume": float(((self.V_obs - V) / self.V_obs) ** 2),
                 "strain": float(np.sum((self.eps_obs - eps) ** 2)),
                 "regularisation": float(gamma @ (self.K_reg @ gamma))}
        parts["total"] = (self.alpha * parts["volume"] + (1 - self.alpha) * parts["strain"]
                          + self.lam * parts["regularisation"])
        return parts

    def state_gradient(self, w) -> np.ndarray:
        """dJ/dw over all dofs."""
        V = self.volume.value(w)
        eps = self.strain.values(w)
        g = self.alpha * 2.0 * (V - self.V_obs) / self.V_obs ** 2 * self.volume.gradient(w)
        g = g + (1 - self.alpha) * 2.0 * (self.strain.jacobian(w).T @ (eps - self.eps_obs))
        return np.asarray(g).ravel()

    def solver(self) -> ContinuationSolver:
        return ContinuationSolver(self.mechanics, max_increment={"gamma": self.max_gamma_increment,
                                                                 "pressure:endo": 0.5},
                                  newton=self.newton)

    def forward(self, gamma, w_start=None, start_inputs=None, solver: ContinuationSolver | None = None):
        """Newton result at ``gamma`` (continuation from ``w_start`` at ``start_inputs``, default: passive)."""
        cs = solver or self.solver()
        if w_start is None:
            w_start, start_inputs = self.w_passive, self.inputs(np.zeros(self.n_gamma))
        return cs.solve({"gamma": np.asarray(gamma, float)}, w_start, start_inputs)


def _gaussian_wave(mesh, amplitude: float, centre: float, width: float) -> np.ndarray:
    """gamma_true: a Gaussian in the normalised apico-basal height (thesis section 3.2.4)."""
    from ...geometry.aha import lv_axes

    axes = lv_axes(mesh)
    h = np.clip(axes.height(mesh.points), 0.0, 1.2)
    return amplitude * np.exp(-((h - centre) / width) ** 2)


def make_lv_problem(*, resolution=COARSE_RESOLUTION, geometry: str = "land2015", pressure: float = 1.0,
                    spring: float = 1.0, material: Mapping[str, float] | None = None, alpha: float = 0.5,
                    lam: float = 1e-4, gamma_amplitude: float = 0.1, gamma_centre: float = 0.5,
                    gamma_width: float = 0.35, gamma_max: float = 0.9, noise: float = 0.0, seed: int = 0,
                    quadrature_degree: int = 2) -> LVContractionProblem:
    """Coarse prolate-ellipsoid LV with synthetic observations of one contraction state.

    Observations: cavity volume and the 3 directional strains (c, r, l; eq. 3.11 ``grad_u``) of every AHA
    segment present, computed from the forward solution at a Gaussian gamma wave (amplitude, centre and width
    in the normalised apico-basal height), plus relative Gaussian ``noise``.
    """
    from ...geometry import aha_segments, local_directions, prolate_ellipsoid, rule_based_fibres
    from ...geometry.fibres import p1_stiffness
    from ...mechanics.observations import CavityVolume, RegionalStrain, lv_boundary_conditions

    n_long, n_circ, n_trans = resolution
    mesh = prolate_ellipsoid(geometry, None, n_long=n_long, n_circ=n_circ, n_trans=n_trans).mesh
    fibres = rule_based_fibres(mesh, 60.0, -60.0)
    model = ConstitutiveModel(get_law("ho-ti"), isochoric=True, active_strain=True)
    mat = dict(DEFAULT_MATERIAL if material is None else material)
    bcs = lv_boundary_conditions(spring=spring, pressure=0.0)
    pb = MechanicsProblem(mesh, model, {**mat, "gamma": np.zeros(mesh.n_vertices)}, fibres=fibres,
                          quadrature_degree=quadrature_degree, **bcs)
    volume = CavityVolume(pb, "endo")
    strain = RegionalStrain(pb, aha_segments(mesh), local_directions(mesh), kind="grad_u")
    lvp = LVContractionProblem(pb, volume, strain, 1.0, np.zeros(strain.n_obs), alpha, lam, gamma_max,
                               p1_stiffness(mesh), pressure)
    cs = lvp.solver()
    passive = cs.solve({"pressure:endo": np.array([pressure])}, pb.zero_state(), pb.inputs)
    pb.inputs = pb.with_inputs({"pressure:endo": np.array([pressure]), "gamma": np.zeros(mesh.n_vertices)})
    lvp.w_passive = passive.w.copy()
    gamma_true = _gaussian_wave(mesh, gamma_amplitude, gamma_centre, gamma_width)
    true = lvp.forward(gamma_true, solver=cs)
    rng = np.random.default_rng(seed)
    V = volume.value(true.w)
    eps = strain.values(true.w)
    lvp.V_obs = float(V * (1 + noise * rng.standard_normal()))
    lvp.eps_obs = eps * (1 + noise * rng.standard_normal(eps.size))
    lvp.gamma_true = gamma_true
    pb.inputs = pb.with_inputs({"gamma": np.zeros(mesh.n_vertices)})
    return lvp


class ContractionMisfit(ReducedFunctional):
    """J(gamma) of one contraction state with the state eliminated (see the module docstring).

    Every forward solve continues from the last converged state (warm start); the adjoint reuses Newton's
    last factorisation.  ``report`` gives the objective's parts.
    """

    def __init__(self, problem: LVContractionProblem):
        super().__init__(Controls([("gamma", problem.n_gamma)], lower=0.0, upper=problem.gamma_max))
        self.problem = problem
        self.solver = problem.solver()
        self.w = problem.w_passive.copy()
        self.start = problem.inputs(np.zeros(problem.n_gamma))
        self.stats = {"newton_iterations": 0, "adjoint_solves": 0, "forward_solves": 0}
        self._gamma = None
        self._result = None
        self.adjoint = None

    def _forward(self, gamma):
        if self._gamma is not None and np.array_equal(gamma, self._gamma):
            return self._result
        res = self.problem.forward(gamma, self.w, self.start, self.solver)
        self.stats["newton_iterations"] += res.iterations
        self.stats["forward_solves"] += 1
        self.w, self.start = res.w.copy(), dict(self.problem.mechanics.inputs)
        self._gamma, self._result = np.array(gamma, float), res
        return res

    def compute(self, m, *, gradient: bool, gauss_newton: bool) -> Evaluation:
        p = self.problem
        res = self._forward(m)
        parts = p.objective_parts(res.w, m)
        g = None
        if gradient:
            pb = p.mechanics
            lam = adjoint_solve(pb, res, p.state_gradient(res.w)[pb.free])
            self.stats["adjoint_solves"] += 1
            vjp = pb.input_vjp(res.w, lam, ["gamma"], p.inputs(m))["gamma"]
            g = 2.0 * p.lam * (p.K_reg @ m) - vjp
            self.adjoint = lam
        return Evaluation(parts["total"], g, report={"parts": parts})

    def state(self, gamma) -> np.ndarray:
        """The equilibrium state w at ``gamma``."""
        return self._forward(np.asarray(gamma, float)).w


def lv_reduced_gradient(problem: LVContractionProblem, gamma) -> tuple[float, np.ndarray, np.ndarray, Any]:
    """(J, dJ/dgamma, adjoint lambda (free dofs), Newton result) at ``gamma`` (forward from the passive state)."""
    rf = ContractionMisfit(problem)
    gamma = np.asarray(gamma, float)
    value, grad = rf.value_and_gradient(gamma)
    return value, grad, rf.adjoint, rf._result


__all__ = ["LVContractionProblem", "make_lv_problem", "ContractionMisfit", "lv_reduced_gradient",
           "DEFAULT_MATERIAL", "COARSE_RESOLUTION"]
