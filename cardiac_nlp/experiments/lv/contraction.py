"""One LV contraction state (thesis Paper II, §3.2.1-3.2.7): the model, its misfit and the reduced functional.

The question every measurement point i of the contraction phase asks (thesis eqs. 3.10-3.16)::

    min_gamma  J(w, gamma) = alpha ((V_obs - V(w)) / V_obs)^2 + (1 - alpha) sum_{j,k} (eps_obs - eps_jk(w))^2
                             + lam ||Grad gamma||^2_{L2}
    s.t.       R(w, gamma) = 0           (eq. 3.3: Taylor-Hood, isochoric reduced HO law with active strain
                                          eqs. 3.6-3.9, follower blood pressure on endo, springs k and
                                          u_z = 0 on the base)
               0 <= gamma_v <= gamma_max < 1   for every vertex (gamma is a P1 field)

The data part is a weighted sum of squares of at most 52 residuals (17 x 3 strains and one volume)::

    r = [sqrt(alpha) (V(w) - V_obs) / V_obs,  sqrt(1 - alpha) (eps(w) - eps_obs)],   J = |r|^2 + lam g^T K g,

where the strain entries that were not measured (NaN) are left out.  With a covariance Sigma of the strain
noise (``strain_covariance``) the strain residuals are whitened per segment, M (eps(w) - eps_obs) with
M^T M = trace(Sigma)/3 Sigma^-1 (generalised least squares, :mod:`.strain_weighting`).

* :class:`ContractionModel` -- what all points of one ventricle share: geometry, the mechanics problem, the
  cavity-volume and segment-strain operators, the P1 stiffness K (||Grad gamma||^2 = gamma^T K gamma) and
  the segment-averaging operator of P1 fields (thesis eq. 3.12).
* :class:`LVContractionProblem` -- one measurement point: pressure, observations, alpha, lam, the control
  representation (``regional``: one gamma per vertex; ``global``: one gamma for the whole ventricle, thesis
  §3.3.3) and the homotopy Newton solver (Algorithm 1: increments of at most ``max_gamma_increment`` = 0.02
  in every vertex and ``max_pressure_increment`` kPa, halved on failure; a path that still fails raises
  :class:`~cardiac_nlp.errors.ConvergenceError`, which the optimiser turns into an infeasible trial point).
* :class:`ContractionMisfit` -- the reduced functional.  States by continuation from the last converged
  state (warm start); gradient by one adjoint solve with Newton's factorisation, K_FF^T lam = dJ/dw_F,
  dJ/dgamma = 2 lam K gamma - lam^T dR/dgamma; the Gauss-Newton matrix from the residual Jacobian
  dr/dgamma = -C K_FF^{-1} dR/dgamma built by one block back-substitution with the 52 rows of C = dr/dw
  (52 adjoint solves with Newton's factorisation), 2 (dr/dgamma)^T (dr/dgamma) + 2 lam K.  The block is
  solved to the relative residual ``GAUSS_NEWTON_RTOL`` only: Newton's factorisation is of a tangent a few
  GMRES steps before convergence, and the matrix of that nearby tangent is a good Hessian approximation
  (measured on the medium ventricle, one optimiser step: residual 0.11-0.3, 1.6 % error in the adjoints),
  while every refinement sweep of 52 right-hand sides costs a third of a factorisation.  The gradient
  beside it is the exact adjoint one.
* :func:`make_lv_problem` -- a coarse single-state synthetic problem (tests, full- vs reduced-space
  comparisons).
"""
from __future__ import annotations

import time
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np
import scipy.sparse as sp

from ...errors import ConvergenceError, InputError
from ...mechanics.adjoint import ADJOINT_RTOL, adjoint_solve
from ...mechanics.newton import ContinuationSolver, NewtonOptions, NewtonResult
from ...mechanics.problem import MechanicsProblem
from ...nlp.controls import Controls
from ...nlp.reduced import Evaluation, ReducedFunctional
from .model import LVGeometry, cavity_volume, load_geometry, lv_mechanics, segment_strains
from . import strain_weighting

#: reduced HO-TI parameters of the coarse single-state problem (kPa, -): a, b, a_f, b_f
DEFAULT_MATERIAL = {"a": 2.28, "b": 9.726, "a_f": 1.685, "b_f": 15.779}
#: coarse land2015 ellipsoid: n_long, n_circ, n_trans
COARSE_RESOLUTION = (4, 12, 1)
#: thesis §3.3.1: strain-volume weight and gradient regularisation selected by the L-criterion
DEFAULT_ALPHA = 0.8
DEFAULT_LAMBDA = 0.01
#: thesis §3.3: gamma limited to [0, 0.9]; Algorithm 1 with delta gamma_max = 0.02
GAMMA_MAX = 0.9
MAX_GAMMA_INCREMENT = 0.02
#: largest pressure step of the homotopy between measurement points (kPa)
MAX_PRESSURE_INCREMENT = 0.5
#: tolerance of the homotopy's intermediate increments, relative to their first residual.  Medium ventricle, a
#: gamma step of 0.12 in 6 increments from a converged state: 19 Newton iterations and 38.4 s converging every
#: increment, 9 and 19.3 s with one correction per intermediate increment; the end state is the same
#: (converged to the same tolerance)
INTERMEDIATE_RTOL = 1e-2
#: Paper II fibres: helix angle 40 degrees at the endocardium to -50 degrees at the epicardium (§3.2.3)
PAPER2_FIBRE_ANGLES = (40.0, -50.0)
REPRESENTATIONS = ("regional", "global")
#: largest change of gamma at any vertex from an optimiser's iterate to its trial points (5 homotopy increments)
MAX_TRIAL_STEP = 0.1
#: relative residual of the 52 block adjoint solves of the Gauss-Newton matrix
GAUSS_NEWTON_RTOL = 0.5


#: halvings of a failing homotopy step before the point counts as infeasible (thesis §3.3: "reduced
#: several times"); with Newton's iteration cap this bounds the cost of an optimiser's failed trial point
MAX_HALVINGS = 5


#: Newton's absolute residual tolerance of the fits (mN).  Nodal forces of the ventricles are O(10) mN; on the
#: medium ventricle, a gamma step of 0.03 stopped at 1e-5 instead of 1e-9 ends one iteration earlier (2 instead
#: of 3, the residual then 1.9e-7), and the state moves by 1.5e-10 mm, the misfit by 6e-12 and its adjoint
#: gradient by 8e-11 (relative)
NEWTON_ATOL = 1e-5


def newton_options(atol: float = NEWTON_ATOL) -> NewtonOptions:
    """Newton tolerances of the LV forward solves (residual in mN); 15 iterations per homotopy step."""
    return NewtonOptions(atol=atol, rtol=1e-11, max_iter=15)


def segment_average_operator(geom_or_mesh, segments: np.ndarray, segment_ids) -> sp.csr_matrix:
    """S (n_segments, n_vertices) with (S g)_j = G_j(g) = 1/|Omega_j| int_{Omega_j} g dX for a P1 field g
    (thesis eq. 3.12; exact: the mean of a P1 field over a tetrahedron is the mean of its vertex values)."""
    mesh = getattr(geom_or_mesh, "mesh", geom_or_mesh)
    vol = np.abs(mesh.cell_volumes())
    ids = list(segment_ids)
    row_of = {s: i for i, s in enumerate(ids)}
    keep = np.array([s in row_of for s in segments])
    rows = np.array([row_of[s] for s in segments[keep]], dtype=np.int64)
    cells = mesh.cells[keep]
    data = np.repeat(vol[keep] / 4.0, 4)
    S = sp.csr_matrix((data, (np.repeat(rows, 4), cells.ravel())), shape=(len(ids), mesh.n_vertices))
    seg_vol = np.bincount(rows, vol[keep], len(ids))
    return sp.diags(1.0 / seg_vol) @ S


@dataclass
class ContractionModel:
    """What every measurement point of one ventricle shares (see the module docstring)."""

    geometry: LVGeometry
    mechanics: MechanicsProblem
    volume: Any  # observations.CavityVolume
    strain: Any  # observations.RegionalStrain
    K_reg: sp.csr_matrix
    segment_average: sp.csr_matrix  # (n_segments, nv) over strain.segment_ids
    spring: float = 1.0

    @property
    def n_vertices(self) -> int:
        return self.mechanics.mesh.n_vertices

    @property
    def segment_ids(self) -> list[int]:
        return list(self.strain.segment_ids)

    @property
    def material(self) -> dict[str, float]:
        return {k: float(self.mechanics.inputs[k][0]) for k in self.mechanics.model.law.parameter_names}

    def set_material(self, material: Mapping[str, float]) -> None:
        self.mechanics.inputs = self.mechanics.with_inputs({k: np.atleast_1d(float(v)) for k, v in material.items()})

    def zero_state(self) -> np.ndarray:
        return self.mechanics.zero_state()

    def unloaded_inputs(self) -> dict:
        """Inputs of the stress-free reference: gamma = 0, no pressure."""
        return self.mechanics.with_inputs({"gamma": np.zeros(self.n_vertices), "pressure:endo": [0.0]})


def contraction_model(geom: LVGeometry | None = None, material: Mapping[str, float] | None = None, *,
                      spring: float = 1.0, quadrature_degree: int = 2, **geometry_options) -> ContractionModel:
    """The shared model of a ventricle: ``geom`` (default :func:`~.model.load_geometry` with the Paper II
    fibre angles and ``geometry_options``: ``mesh_file``, ``size``, ``resolution``, ...), the isochoric
    reduced HO law with active strain, basal spring ``spring`` (kPa/mm) and u_z = 0 on the base; the
    material defaults to the Paper II synthetic values."""
    from ...geometry.fibres import p1_stiffness
    from .model import PAPER2_MATERIAL

    geometry = geom
    if geometry is None:
        geometry_options.setdefault("alpha_endo", PAPER2_FIBRE_ANGLES[0])
        geometry_options.setdefault("alpha_epi", PAPER2_FIBRE_ANGLES[1])
        geometry = load_geometry(**geometry_options)
    if not (np.isfinite(spring) and spring >= 0):
        raise InputError(f"basal spring {spring} must be >= 0 kPa/mm", field="spring")
    mat = dict(PAPER2_MATERIAL if material is None else material)
    pb = lv_mechanics(geometry, mat, active_strain=True, gamma=np.zeros(geometry.n_vertices), spring=spring,
                      quadrature_degree=quadrature_degree)
    strain = segment_strains(pb, geometry)
    S = segment_average_operator(geometry, geometry.segments, strain.segment_ids)
    return ContractionModel(geometry, pb, cavity_volume(pb), strain, p1_stiffness(geometry.mesh), S, spring)


@dataclass
class LVContractionProblem:
    """One measurement point of the contraction phase (see the module docstring).

    ``V_obs`` in mm^3 (NaN: not measured), ``eps_obs`` in the order of ``strain`` (NaN: not measured);
    ``material`` (optional) overrides the mechanics problem's law parameters at this point.
    """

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
    newton: NewtonOptions = field(default_factory=newton_options)
    max_gamma_increment: float = MAX_GAMMA_INCREMENT
    max_pressure_increment: float = MAX_PRESSURE_INCREMENT
    representation: str = "regional"
    material: dict | None = None
    #: (c, r, l) covariance of the strain noise (None: eq. 3.14's equal weights), see :mod:`.strain_weighting`
    strain_covariance: np.ndarray | None = None
    #: v of this point: its strain noise has covariance v Sigma (:func:`.strain_weighting.strain_noise_variances`)
    strain_variance: float = 1.0

    def __post_init__(self):
        if self.representation not in REPRESENTATIONS:
            raise InputError(f"unknown gamma representation '{self.representation}'", field="representation",
                             fix=f"use {' or '.join(REPRESENTATIONS)}")
        if not 0.0 <= self.alpha <= 1.0:
            raise InputError(f"alpha = {self.alpha} outside [0, 1]", field="alpha",
                             fix="the strain-volume weight is a number in [0, 1] (thesis default 0.8)")
        if not (np.isfinite(self.lam) and self.lam >= 0):
            raise InputError(f"lambda = {self.lam} must be >= 0", field="lam",
                             fix="the gradient regularisation weight is >= 0 (thesis default 0.01)")
        if not 0.0 < self.gamma_max < 1.0:
            raise InputError(f"gamma_max = {self.gamma_max} outside (0, 1)", field="gamma_max",
                             fix="F_a(gamma) is singular at gamma = 1: use e.g. 0.9")
        self.eps_obs = np.asarray(self.eps_obs, float).reshape(-1)
        if self.eps_obs.size != self.strain.n_obs:
            raise InputError(f"{self.eps_obs.size} strain observations for {self.strain.n_obs} model strains",
                             field="strains")
        self.strain_covariance = strain_weighting.strain_covariance(self.strain_covariance)
        #: M of the whitened strain residuals over the measured strains (None: equal weights)
        self.whitening = strain_weighting.strain_whitening(self.strain_covariance, self.strain_mask,
                                                           float(self.strain_variance))

    # -- controls ---------------------------------------------------------------------------------------
    @property
    def n_vertices(self) -> int:
        return self.mechanics.mesh.n_vertices

    @property
    def n_gamma(self) -> int:
        """Number of controls: one per vertex (regional) or one (global)."""
        return self.n_vertices if self.representation == "regional" else 1

    def gamma_field(self, m) -> np.ndarray:
        """The P1 field gamma (n_vertices,) of the controls ``m``."""
        m = np.asarray(m, float).reshape(-1)
        if self.representation == "global":
            return np.full(self.n_vertices, float(m[0]))
        return m

    def field_to_controls(self, g) -> np.ndarray:
        """Controls of a P1 field (its volume average for the global representation)."""
        g = np.broadcast_to(np.asarray(g, float).reshape(-1), (self.n_vertices,))
        if self.representation == "global":
            return np.array([float(np.mean(g))])
        return np.array(g, float)

    def pull_back(self, field_derivative) -> np.ndarray:
        """dJ/dm from dJ/dgamma (n_vertices,) for the representation (the sum for the global gamma)."""
        d = np.asarray(field_derivative, float).reshape(-1)
        return np.array([d.sum()]) if self.representation == "global" else d

    def inputs(self, gamma) -> dict:
        """Mechanics inputs at this point for the P1 field ``gamma`` (or controls of the global representation)."""
        g = np.asarray(gamma, float).reshape(-1)
        if g.size != self.n_vertices:
            g = self.gamma_field(g)
        over = {"gamma": g, "pressure:endo": np.array([self.pressure])}
        if self.material:
            over.update({k: np.atleast_1d(float(v)) for k, v in self.material.items()})
        return self.mechanics.with_inputs(over)

    # -- misfit -----------------------------------------------------------------------------------------
    @property
    def strain_mask(self) -> np.ndarray:
        return np.isfinite(self.eps_obs)

    @property
    def has_volume(self) -> bool:
        return bool(np.isfinite(self.V_obs))

    @property
    def n_residuals(self) -> int:
        return int(self.has_volume) + int(self.strain_mask.sum())

    def _weigh(self, d):
        """M d: the measured strain differences (or their Jacobian rows) whitened by the noise covariance."""
        return d if self.whitening is None else self.whitening @ d

    def residuals(self, w) -> np.ndarray:
        """r (n_residuals,) with J_data = |r|^2 (see the module docstring)."""
        eps = self.strain.values(w)[self.strain_mask]
        r = np.sqrt(1.0 - self.alpha) * self._weigh(eps - self.eps_obs[self.strain_mask])
        if self.has_volume:
            r = np.concatenate([[np.sqrt(self.alpha) * (self.volume.value(w) - self.V_obs) / self.V_obs], r])
        return r

    def residual_state_jacobian(self, w) -> np.ndarray:
        """dr/dw over the free dofs, dense (n_residuals, n_free)."""
        free = self.mechanics.free
        rows = [np.sqrt(1.0 - self.alpha) * sp.csr_matrix(self._weigh(self.strain.jacobian(w)[self.strain_mask]))
                [:, free].toarray()]
        if self.has_volume:
            rows.insert(0, np.sqrt(self.alpha) / self.V_obs * self.volume.gradient(w)[free][None, :])
        return np.vstack(rows)

    def gauss_newton_matrix(self, residual_jacobian: np.ndarray) -> np.ndarray:
        """2 J^T J of the residuals' Jacobian dr/dm, plus the regulariser's exact 2 lam K (regional gamma)."""
        J = np.asarray(residual_jacobian)
        G = 2.0 * (J.T @ J)
        if self.lam > 0 and self.representation == "regional":
            G = G + 2.0 * self.lam * self.K_reg.toarray()
        return G

    def objective_parts(self, w, gamma) -> dict[str, float]:
        """volume (I_vol), strain (I_strain of eq. 3.11, equal weights), strain_weighted (the strain misfit
        minimised: I_strain, or I_strain,W with a noise covariance), regularisation (||Grad gamma||^2) and
        total J; gamma is the P1 field or the controls."""
        g = np.asarray(gamma, float).reshape(-1)
        if g.size != self.n_vertices:
            g = self.gamma_field(g)
        mask = self.strain_mask
        d = self.strain.values(w)[mask] - self.eps_obs[mask]
        V = self.volume.value(w)
        parts = {"volume": float(((self.V_obs - V) / self.V_obs) ** 2) if self.has_volume else 0.0,
                 "strain": float(d @ d), "strain_weighted": float(np.sum(self._weigh(d) ** 2)),
                 "regularisation": float(g @ (self.K_reg @ g))}
        parts["total"] = (self.alpha * parts["volume"] + (1 - self.alpha) * parts["strain_weighted"]
                          + self.lam * parts["regularisation"])
        parts["volume_mL"] = float(V / 1000.0)
        return parts

    def state_gradient(self, w) -> np.ndarray:
        """dJ/dw over all dofs."""
        mask = self.strain_mask
        d = self.strain.values(w)[mask] - self.eps_obs[mask]
        if self.whitening is not None:
            d = self.whitening.T @ (self.whitening @ d)
        g = (1 - self.alpha) * 2.0 * (self.strain.jacobian(w)[mask].T @ d)
        if self.has_volume:
            V = self.volume.value(w)
            g = g + self.alpha * 2.0 * (V - self.V_obs) / self.V_obs ** 2 * self.volume.gradient(w)
        return np.asarray(g).ravel()

    # -- forward model ----------------------------------------------------------------------------------
    def solver(self) -> ContinuationSolver:
        """Algorithm 1's homotopy.  Its increments are equal steps along a straight path in gamma, so the
        secant through the last two states predicts the next one better than the Euler tangent (medium
        ventricle, a gamma step of 0.12 in 6 increments: Newton's first residual 9 against 30-40, 19 against
        22 iterations, 35.5 against 46.2 s).  The increments before the last stop at
        ``INTERMEDIATE_RTOL`` of their first residual, which is one Newton correction each."""
        return ContinuationSolver(self.mechanics, max_increment={"gamma": self.max_gamma_increment,
                                                                 "pressure:endo": self.max_pressure_increment},
                                  newton=self.newton, max_halvings=MAX_HALVINGS, predictor="secant",
                                  intermediate_rtol=INTERMEDIATE_RTOL)

    def forward(self, gamma, w_start=None, start_inputs=None, solver: ContinuationSolver | None = None):
        """Newton result at ``gamma`` (continuation from ``w_start`` at ``start_inputs``, default: passive)."""
        cs = solver or self.solver()
        if w_start is None:
            if self.w_passive is not None:
                w_start, start_inputs = self.w_passive, self.inputs(np.zeros(self.n_vertices))
            else:
                w_start = self.mechanics.zero_state()
                start_inputs = self.mechanics.with_inputs({"gamma": np.zeros(self.n_vertices),
                                                           "pressure:endo": [0.0]})
        target = self.inputs(gamma)
        return cs.solve({k: target[k] for k in ("gamma", "pressure:endo", *(self.material or {}))},
                        w_start, start_inputs)


def contraction_problem(model: ContractionModel, *, pressure: float, volume_mL: float, strains, alpha=DEFAULT_ALPHA,
                        lam=DEFAULT_LAMBDA, gamma_max=GAMMA_MAX, representation="regional",
                        material: Mapping[str, float] | None = None, **options) -> LVContractionProblem:
    """One measurement point on ``model``: ``pressure`` (kPa), ``volume_mL`` (NaN: not measured) and
    ``strains`` in the model's observation order (segment-major over ``model.segment_ids`` x (c, r, l))."""
    if not (np.isfinite(pressure) and pressure >= 0):
        raise InputError(f"cavity pressure {pressure} kPa must be >= 0", field="pressure_kPa")
    return LVContractionProblem(model.mechanics, model.volume, model.strain, float(volume_mL) * 1000.0,
                                np.asarray(strains, float), float(alpha), float(lam), float(gamma_max),
                                model.K_reg, float(pressure), representation=representation,
                                material=dict(material) if material else None, **options)


def gaussian_wave(mesh, amplitude: float, centre: float, width: float) -> np.ndarray:
    """gamma: a Gaussian in the normalised apico-basal depth h (0 at the base, 1 at the endocardial apex;
    thesis §3.2.4)."""
    from ...geometry.aha import lv_axes

    axes = lv_axes(mesh)
    h = np.clip(axes.height(mesh.points), 0.0, 1.2)
    return amplitude * np.exp(-((h - centre) / width) ** 2)


_gaussian_wave = gaussian_wave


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
    n_long, n_circ, n_trans = resolution
    geom = load_geometry(geometry=geometry, size=None, resolution=(n_long, n_circ, n_trans))
    mat = dict(DEFAULT_MATERIAL if material is None else material)
    model = contraction_model(geom, mat, spring=spring, quadrature_degree=quadrature_degree)
    pb = model.mechanics
    nv = model.n_vertices
    lvp = LVContractionProblem(pb, model.volume, model.strain, 1.0, np.zeros(model.strain.n_obs), alpha, lam,
                               gamma_max, model.K_reg, pressure, max_gamma_increment=0.05)
    cs = lvp.solver()
    passive = cs.solve({"pressure:endo": np.array([pressure])}, pb.zero_state(), pb.inputs)
    pb.inputs = pb.with_inputs({"pressure:endo": np.array([pressure]), "gamma": np.zeros(nv)})
    lvp.w_passive = passive.w.copy()
    gamma_true = gaussian_wave(geom.mesh, gamma_amplitude, gamma_centre, gamma_width)
    true = lvp.forward(gamma_true, solver=cs)
    rng = np.random.default_rng(seed)
    V = model.volume.value(true.w)
    eps = model.strain.values(true.w)
    lvp.V_obs = float(V * (1 + noise * rng.standard_normal()))
    lvp.eps_obs = eps * (1 + noise * rng.standard_normal(eps.size))
    lvp.gamma_true = gamma_true
    pb.inputs = pb.with_inputs({"gamma": np.zeros(nv)})
    return lvp


class ContractionMisfit(ReducedFunctional):
    """J(gamma) of one contraction point with the state eliminated (see the module docstring).

    Every forward solve continues from the last converged state (warm start; ``w_start`` at
    ``start_inputs`` for the first, default the problem's passive state); the gradient comes with every
    forward solve (one adjoint back-substitution with Newton's factorisation) and the Gauss-Newton matrix
    when asked, from the last few forward results kept with their factorisations.  ``report`` gives the
    objective's parts; ``stats`` counts forward solves, Newton iterations, adjoint solves (single and
    block) and the seconds spent in each.
    """

    supports_gauss_newton = True
    eager_gradient = True
    max_trial_step = MAX_TRIAL_STEP
    #: forward results (state, factorisation) kept for Gauss-Newton matrices asked after a line search
    results_kept = 3

    def __init__(self, problem: LVContractionProblem, w_start=None, start_inputs=None):
        super().__init__(Controls([("gamma", problem.n_gamma)], lower=0.0, upper=problem.gamma_max))
        self.problem = problem
        self.solver = problem.solver()
        if w_start is None:
            w_start = problem.w_passive if problem.w_passive is not None else problem.mechanics.zero_state()
            start_inputs = problem.inputs(np.zeros(problem.n_vertices)) if problem.w_passive is not None else \
                problem.mechanics.with_inputs({"gamma": np.zeros(problem.n_vertices), "pressure:endo": [0.0]})
        self.w = np.array(w_start, float)
        self.start = dict(start_inputs)
        self.stats = {"newton_iterations": 0, "adjoint_solves": 0, "forward_solves": 0, "block_adjoint_rhs": 0,
                      "forward_s": 0.0, "adjoint_s": 0.0, "gauss_newton_s": 0.0}
        self._results: OrderedDict[bytes, NewtonResult] = OrderedDict()
        self._dRdg: tuple[bytes, sp.csr_matrix] | None = None
        self.adjoint = None

    @property
    def _result(self) -> NewtonResult | None:
        return next(reversed(self._results.values())) if self._results else None

    def _forward(self, m) -> NewtonResult:
        m = np.asarray(m, float).reshape(-1)
        key = m.tobytes()
        hit = self._results.get(key)
        if hit is not None:
            self._results.move_to_end(key)
            return hit
        p = self.problem
        started = time.perf_counter()
        try:
            res = p.forward(p.gamma_field(m), self.w, self.start, self.solver)
        finally:
            self.stats["forward_s"] += time.perf_counter() - started
        self.stats["newton_iterations"] += res.iterations
        self.stats["forward_solves"] += 1
        self.w, self.start = res.w, dict(p.mechanics.inputs)
        self._results[key] = res
        while len(self._results) > self.results_kept:
            self._results.popitem(last=False)
        return res

    def _input_jacobian(self, m, res: NewtonResult) -> sp.csr_matrix:
        """dR_F/dgamma (n_free, n_vertices) at the state of ``res``."""
        key = np.asarray(m, float).tobytes()
        if self._dRdg is None or self._dRdg[0] != key:
            p = self.problem
            self._dRdg = (key, p.mechanics.input_jacobian(res.w, "gamma", p.inputs(p.gamma_field(m))))
        return self._dRdg[1]

    def compute(self, m, *, gradient: bool, gauss_newton: bool) -> Evaluation:
        p = self.problem
        res = self._forward(m)
        g_field = p.gamma_field(m)
        parts = p.objective_parts(res.w, g_field)
        reg_grad = p.pull_back(2.0 * p.lam * (p.K_reg @ g_field))
        grad = gn = None
        if gauss_newton:
            started = time.perf_counter()
            gn = p.gauss_newton_matrix(self.residual_jacobian(m, res, rtol=GAUSS_NEWTON_RTOL))
            self.stats["gauss_newton_s"] += time.perf_counter() - started
        if gradient or gauss_newton or self.eager_gradient:
            cached = self.cached(m)
            if cached is not None and cached.gradient is not None:  # asked again, now with the GN matrix
                grad = cached.gradient
            else:
                started = time.perf_counter()
                pb = p.mechanics
                lam = adjoint_solve(pb, res, p.state_gradient(res.w)[pb.free])
                self.stats["adjoint_solves"] += 1
                vjp = pb.input_vjp(res.w, lam, ["gamma"], p.inputs(g_field))["gamma"]
                grad = reg_grad - p.pull_back(vjp)
                self.adjoint = lam
                self.stats["adjoint_s"] += time.perf_counter() - started
        return Evaluation(parts["total"], grad, gn, report={"parts": parts})

    def residual_jacobian(self, m, res: NewtonResult | None = None, rtol: float = ADJOINT_RTOL) -> np.ndarray:
        """dr/dm (n_residuals, n_controls): 52 adjoint solves K_FF^T Lam = C^T in one block back-substitution
        with Newton's factorisation (to the relative residual ``rtol``), then dr/dgamma = -Lam^T dR_F/dgamma."""
        p = self.problem
        res = res or self._forward(m)
        C = p.residual_state_jacobian(res.w)  # (n_r, n_free)
        Lam = adjoint_solve(p.mechanics, res, np.ascontiguousarray(C.T), rtol=rtol)  # (n_free, n_r)
        self.stats["adjoint_solves"] += 1
        self.stats["block_adjoint_rhs"] += C.shape[0]
        Jg = -np.asarray((self._input_jacobian(m, res).T @ Lam).T)  # (n_r, n_vertices)
        return Jg.sum(axis=1, keepdims=True) if p.representation == "global" else Jg

    def gauss_newton_pattern(self):
        return None  # dense: the 52-rank J^T J couples every pair of vertices

    def state(self, gamma) -> np.ndarray:
        """The equilibrium state w at the controls ``gamma``."""
        return self._forward(np.asarray(gamma, float)).w

    def start_from(self, w, inputs) -> None:
        """Continue the next forward solve from the equilibrium ``w`` at ``inputs``."""
        self.w, self.start = np.array(w, float), dict(inputs)


def lv_reduced_gradient(problem: LVContractionProblem, gamma) -> tuple[float, np.ndarray, np.ndarray, Any]:
    """(J, dJ/dgamma, adjoint lambda (free dofs), Newton result) at ``gamma`` (forward from the passive state)."""
    rf = ContractionMisfit(problem)
    gamma = np.asarray(gamma, float)
    value, grad = rf.value_and_gradient(gamma)
    return value, grad, rf.adjoint, rf._result


__all__ = ["ContractionModel", "contraction_model", "LVContractionProblem", "contraction_problem",
           "make_lv_problem", "ContractionMisfit", "lv_reduced_gradient", "gaussian_wave",
           "segment_average_operator", "newton_options", "DEFAULT_MATERIAL", "COARSE_RESOLUTION", "DEFAULT_ALPHA",
           "DEFAULT_LAMBDA", "GAMMA_MAX", "MAX_GAMMA_INCREMENT", "MAX_HALVINGS", "MAX_PRESSURE_INCREMENT", "PAPER2_FIBRE_ANGLES",
           "REPRESENTATIONS", "ConvergenceError"]
