"""Model-discrepancy discovery on the left ventricle: regional strains and cavity volumes at a few pressures.

The starting model is the homogeneous passive LV of :func:`~cardiac_nlp.experiments.lv.model.lv_mechanics`
(isochoric reduced HO law eq. 3.4, u_z = 0 and springs k on the base, follower endocardial pressure) with
the stiffnesses a, a_f fitted (b, b_f held) to the AHA segment strains (eq. 3.11, relative to the image
geometry) and the cavity volumes (eq. 3.13) measured at the time points of an
:class:`~cardiac_nlp.experiments.lv.data.LVMeasurements`.  Its catalogue (:func:`lv_candidates`):

=====================  ===================================================================================
``scar:K``             a stiffer region in AHA segment K: a, a_f -> a, a_f (1 + theta chi_K(x)), theta >= 0
                       (chi_K the vertex share of segment K); one candidate per observed segment
``basal-spring``       the basal spring stiffness k -> k exp(theta) (thesis §4.4)
``fibre-angle``        a helix-angle offset theta (degrees) of every fibre (f, n rotated about s)
``loaded-reference``   the image geometry is loaded by a residual cavity pressure p_0 = theta >= 0 (kPa;
                       thesis §3.4.3: missing unloading): the stress-free reference is the backward-
                       displacement fixed point (Algorithm 2 with the parameters given,
                       :func:`~.unloading.unload_geometry`, fibres carried by vertex) that the model
                       inflated to p_0 maps onto the image; the states at the measured pressures are solved on
                       it and observed relative to the image state (p_0 at most the lowest measured
                       pressure: the image is the least loaded state)
``atrial-tension``     residual active tension T_a = theta >= 0 (kPa, active stress along f) at the last
                       time point (atrial systole, thesis §4.4)
=====================  ===================================================================================

Each evaluation solves the states at the measured pressures in time order (Newton continuation, warm
started), and the residual Jacobian with respect to all free parameters and all candidates comes from one
forward-sensitivity solve per parameter direction and state (K_FF dw = -dR/dtheta with Newton's
factorisation, :func:`~cardiac_nlp.mechanics.adjoint.tangent_solve`): the inputs are few and the
observations many.  dS/dtheta = 2 J^T W r is the same number the adjoint gives (K_FF^T lam = dS/dw); the
tests check both against each other and against finite differences.  The fibre-angle direction dR/dtheta
is a central difference of the residual (not of a solve) in the rotated fibres.

Residuals: strains (dimensionless) and relative volume errors (V - V_obs) / V_obs, both weighted 1 (the
thesis's objective eq. 3.16 with alpha = 1/2); regions segment x direction x time point, the volume as
segment ``cavity``; each sequence runs over the segments of one direction and time point.

With p_0 > 0 the observations depend on the parameters through the unloaded reference as well; their
Jacobian is then a forward difference of whole evaluations (unloading warm-started from the last
reference, tolerance :data:`UNLOADING_TOL_MM`), and at p_0 = 0 the p_0 column is the one-sided difference
of the same exact model (the other columns stay forward sensitivities).

The regional-stiffness refit here is per AHA segment (a different, coarser model than the P1 stiffness
fields of Paper III).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Mapping

import numpy as np

from ...discovery.candidates import Candidate
from ...discovery.loop import DiscoveryProblem, Fit
from ...discovery.residuals import Residuals
from ...discovery.scoring import Linearisation, Score
from ...errors import ConvergenceError, InputError
from ...materials.constitutive import ConstitutiveModel
from ...materials.laws import get_law
from ...mechanics.adjoint import adjoint_solve, tangent_solve
from ...mechanics.newton import ContinuationSolver, NewtonOptions
from ...mechanics.observations import CavityVolume, RegionalStrain, lv_boundary_conditions
from ...mechanics.problem import MechanicsProblem, fibres_at_points
from ...nlp.controls import Controls
from ...nlp.minimize import minimize
from ...nlp.reduced import Evaluation, ReducedFunctional
from .data import DIRECTIONS, LVMeasurements
from .model import PAPER2_MATERIAL, LVGeometry

#: fitted in every model
BASE_PARAMETERS = ("a", "a_f")
#: relative misfit of round-off size (observations to ~1e-10 relative: the Newton tolerances)
ROUND_OFF = 1e-20
#: upper bound of the residual active tension (kPa)
TA_UPPER = 20.0
#: step of the central difference of the residual in the fibre angle (degrees)
FIBRE_ANGLE_STEP = 0.05
#: re-inflation distance (mm) at which the unloaded reference of a loaded image is accepted
UNLOADING_TOL_MM = 1e-9
#: relative step of the forward differences through the unloading (p_0: this many kPa)
UNLOADED_FD_STEP = 1e-5


def rotate_fibres(fibres: np.ndarray, degrees: float) -> np.ndarray:
    """Rows (f, s, n) with the helix angle shifted by ``degrees``: f, n rotated about the transmural s.

    For the rule-based fibres (f = cos a e_c + sin a e_l, s = e_t, n = f x s) this is exactly the rule with
    alpha_endo and alpha_epi shifted by the same angle.
    """
    d = math.radians(float(degrees))
    f, s, n = fibres[:, 0], fibres[:, 1], fibres[:, 2]
    f2 = math.cos(d) * f - math.sin(d) * n
    n2 = math.sin(d) * f + math.cos(d) * n
    return np.stack([f2, s, n2], axis=1)


def segment_shares(geom: LVGeometry) -> np.ndarray:
    """(17, nv) share chi_K(v) of each vertex in AHA segment K: volume fraction of its cells there."""
    mesh = geom.mesh
    P = mesh.points[mesh.cells]
    vol = np.abs(np.einsum("ci,ci->c", np.cross(P[:, 1] - P[:, 0], P[:, 2] - P[:, 0]), P[:, 3] - P[:, 0])) / 6
    chi = np.zeros((17, mesh.n_vertices))
    total = np.bincount(mesh.cells.ravel(), np.repeat(vol, 4), mesh.n_vertices)
    for k in range(1, 18):
        sel = geom.segments == k
        if np.any(sel):
            chi[k - 1] = np.bincount(mesh.cells[sel].ravel(), np.repeat(vol[sel], 4), mesh.n_vertices)
    return chi / np.where(total > 0, total, 1.0)


def lv_candidates(geom: LVGeometry, meas: LVMeasurements | None = None) -> list[Candidate]:
    """The LV catalogue of the module docstring (scar candidates for the segments present and observed)."""
    present = sorted(int(s) for s in np.unique(geom.segments) if 1 <= s <= 17)
    if meas is not None:
        present = [s for s in present if s in meas.segments_observed()] or present
    out = [Candidate(f"scar:{k}", "heterogeneity",
                     f"a stiffer region (scar) in AHA segment {k}: a and a_f scaled by 1 + theta there",
                     (f"scar_{k}",), (0.0,), (math.inf,), where=f"segment {k}", family="scar")
           for k in present]
    out += [
        Candidate("basal-spring", "boundary", "the basal spring stiffness k differs: k -> k exp(theta)",
                  ("log_spring",), where="base"),
        Candidate("fibre-angle", "fibres", "the fibre helix angle is offset by theta degrees everywhere",
                  ("fibre_offset_deg",), where="all segments"),
        Candidate("loaded-reference", "reference geometry",
                  "the image geometry is loaded by a residual cavity pressure p_0 = theta (missing unloading)",
                  ("p0_kPa",), (0.0,), (math.inf,), where="cavity pressure"),
        Candidate("atrial-tension", "active", "residual active tension T_a = theta along the fibres at the last "
                                              "time point (atrial systole)",
                  ("Ta_kPa",), (0.0,), (math.inf,), where="last time point"),
    ]
    return out


@dataclass(frozen=True)
class LVModelSpec:
    """The parameters a model fits (``free``) and the values of all (defaults: the starting model)."""

    free: tuple[str, ...] = BASE_PARAMETERS
    values: Mapping = field(default_factory=dict)
    effects: tuple[str, ...] = ()

    @property
    def label(self) -> str:
        return "homogeneous" + "".join(f"+{e}" for e in self.effects)


class LVPassiveModel:
    """Forward model, observations and their parameter Jacobian (see the module docstring)."""

    def __init__(self, geom: LVGeometry, meas: LVMeasurements, *, material: Mapping | None = None,
                 law: str = "ho-ti", spring: float = 1.0, quadrature_degree: int = 2,
                 newton: NewtonOptions | None = None):
        if get_law(law).name != "ho-ti":
            raise InputError(f"LV discovery starts from the reduced HO law ho-ti, not '{law}'", field="law",
                             fix="use --law ho-ti")
        if not (math.isfinite(spring) and spring > 0):
            raise InputError(f"the basal spring stiffness must be > 0 kPa/mm, got {spring!r}", field="spring")
        self.geom = geom
        self.meas = meas
        self.material = dict(PAPER2_MATERIAL if material is None else material)
        get_law("ho-ti").check_parameters(self.material, source="material")
        self.spring = float(spring)
        self.quadrature_degree = quadrature_degree
        self.newton = newton or NewtonOptions(atol=1e-10, rtol=1e-11)
        p = np.asarray(meas.pressure_kPa, float)
        if np.any(~np.isfinite(p)) or np.any(p < 0) or np.any(np.diff(p) < 0):
            raise InputError("LV discovery needs non-negative, non-decreasing pressures (passive filling)",
                             source=meas.source, field="pressure_kPa", fix="give the diastolic time points")
        self.segment_ids = [s for s in meas.segments_observed() if np.any(geom.segments == s)]
        if not self.segment_ids:
            raise InputError("no measured segment is present in the mesh", source=meas.source, field="segment")
        self.chi = segment_shares(geom)
        self.model = ConstitutiveModel(get_law("ho-ti"), isochoric=True, active_stress=True)
        self._problem: MechanicsProblem | None = None
        self._offset = 0.0
        self._states: list | None = None
        self._reference: np.ndarray | None = None  # last unloaded reference (warm start of the next)
        self.stats = {"forward_solves": 0, "newton_iterations": 0, "sensitivity_solves": 0,
                      "unloading_iterations": 0}
        self._obs_index()

    # -- observations ----------------------------------------------------------------------------------------
    def _obs_index(self):
        rows, labels = [], []
        for k in range(self.meas.n_times):
            if np.isfinite(self.meas.volume_mL[k]):
                rows.append((k, "volume", None, None))
                labels.append((k, "cavity", "volume"))
            eps = self.meas.strain_vector(k, self.segment_ids)
            for i, s in enumerate(self.segment_ids):
                for j, d in enumerate(DIRECTIONS):
                    if np.isfinite(eps[i * 3 + j]):
                        rows.append((k, "strain", i * 3 + j, None))
                        labels.append((k, str(s), d))
        if not rows:
            raise InputError("no finite measurement", source=self.meas.source)
        self.rows = rows
        self.labels = labels

    def data_vector(self) -> np.ndarray:
        out = []
        for k, kind, i, _ in self.rows:
            out.append(1.0 if kind == "volume" else self.meas.strain_vector(k, self.segment_ids)[i])
        return np.array(out)

    # -- the mechanics -------------------------------------------------------------------------------------
    def problem(self, fibre_offset: float) -> MechanicsProblem:
        """The mechanics problem with the fibres rotated by ``fibre_offset`` degrees (one problem, fibres
        swapped at the quadrature points, so that warm starts survive a change of the angle)."""
        if self._problem is None:
            pb = self._mechanics(self.geom)
            self._problem, self._offset = pb, 0.0
            self.volume = CavityVolume(pb, "endo", base_point=(0.0, 0.0, 0.0))
            self.strain = RegionalStrain(pb, self.geom.segments, self.geom.directions, kind="grad_u",
                                         segment_ids=self.segment_ids)
        pb = self._problem
        if float(fibre_offset) != self._offset:
            pb.fibres = self.fibres_at(float(fibre_offset))
            self._offset = float(fibre_offset)
        return pb

    def _mechanics(self, geom: LVGeometry) -> MechanicsProblem:
        """The LV problem of the module docstring on ``geom`` (its fibres), unloaded, with the starting
        material (each state sets a, a_f, the spring, the pressure and T_a)."""
        nv = geom.n_vertices
        fields = {"a": np.full(nv, self.material["a"]), "b": self.material["b"],
                  "a_f": np.full(nv, self.material["a_f"]), "b_f": self.material["b_f"], "Ta": 0.0}
        return MechanicsProblem(geom.mesh, self.model, fields, fibres=geom.fibres,
                                quadrature_degree=self.quadrature_degree,
                                **lv_boundary_conditions(spring=self.spring, pressure=0.0))

    def fibres_at(self, offset: float) -> np.ndarray:
        """Fibres (f, s, n) at the quadrature points, rotated by ``offset`` degrees."""
        pb = self._problem
        return fibres_at_points(rotate_fibres(self.geom.fibres, offset), pb.mesh, pb.cq)

    def stiffness_scale(self, values: Mapping) -> np.ndarray:
        s = np.ones(self.geom.n_vertices)
        for k in range(1, 18):
            th = float(values.get(f"scar_{k}", 0.0))
            if th:
                s = s + th * self.chi[k - 1]
        return s

    def state_inputs(self, values: Mapping, k: int) -> dict:
        fields = self.material_fields(values)
        last = k == self.meas.n_times - 1
        return {"a": fields["a"], "a_f": fields["a_f"],
                "spring:base": np.array([self.spring * math.exp(float(values.get("log_spring", 0.0)))]),
                "pressure:endo": np.array([float(self.meas.pressure_kPa[k])]),
                "Ta": np.array([float(values.get("Ta_kPa", 0.0)) if last else 0.0])}

    def material_fields(self, values: Mapping) -> dict:
        """The law's parameters at the vertices (a, a_f scaled by the scar candidates; b, b_f held)."""
        s = self.stiffness_scale(values)
        return {"a": values["a"] * s, "b": self.material["b"], "a_f": values["a_f"] * s, "b_f": self.material["b_f"]}

    def unloaded_reference(self, values: Mapping):
        """The stress-free reference of the image geometry loaded by ``values["p0_kPa"]`` for these
        parameters (:func:`~.unloading.unload_geometry`, fibres carried by vertex, warm-started from the last
        reference)."""
        from .unloading import unload_geometry

        offset = float(values.get("fibre_offset_deg", 0.0))
        image = self.geom if offset == 0.0 else LVGeometry(self.geom.mesh, rotate_fibres(self.geom.fibres, offset),
                                                           self.geom.segments, self.geom.directions,
                                                           dict(self.geom.info))
        un = unload_geometry(image, self.material_fields(values), float(values["p0_kPa"]),
                             spring=self.spring * math.exp(float(values.get("log_spring", 0.0))),
                             fibres="carry", distance_tol_mm=UNLOADING_TOL_MM, max_iterations=200,
                             newton=self.newton, quadrature_degree=self.quadrature_degree, start=self._reference)
        if not un.converged:
            raise ConvergenceError(f"unloading by {values['p0_kPa']:g} kPa did not converge "
                                   f"(re-inflation distance {un.reinflation_distance_mm:.3g} mm)")
        self._reference = un.points.copy()
        self.stats["unloading_iterations"] += un.iterations
        return un.geometry

    def _solve_unloaded(self, values: Mapping) -> tuple[MechanicsProblem, list]:
        """States on the unloaded reference at the image pressure and every measured pressure, returned as
        displacements from the image state in the image problem's space (the observation operators live
        on the image geometry)."""
        ref = self.unloaded_reference(values)
        offset = float(values.get("fibre_offset_deg", 0.0))
        pb_img = self.problem(offset)
        pb = self._mechanics(ref)
        cs = ContinuationSolver(pb, max_increment={"pressure:endo": 0.25, "Ta": 2.0}, newton=self.newton)
        first = self.state_inputs(values, 0)
        base = cs.solve({**first, "pressure:endo": np.array([float(values["p0_kPa"])]), "Ta": np.array([0.0])},
                        pb.zero_state(), pb.with_inputs({**first, "pressure:endo": np.array([0.0]),
                                                         "Ta": np.array([0.0])}))
        self.stats["newton_iterations"] += base.iterations
        w, start = base.w, dict(pb.inputs)
        results = []
        for k in range(self.meas.n_times):
            res, inputs = self._solve_state(pb, cs, values, k, w, start)
            w, start = res.w, inputs
            results.append((_Relative(res.w - base.w, res.iterations), inputs))
        self.stats["forward_solves"] += 1
        return pb_img, results

    def solve(self, values: Mapping) -> tuple[MechanicsProblem, list]:
        """Newton results at every time point (with p_0 > 0: :meth:`_solve_unloaded`).

        Each state continues from the same time point of the last solve (new parameters, same data: a few
        Newton steps); the first solve, or one whose warm start fails, follows the pressures from the
        unloaded state in time order.
        """
        if float(values.get("p0_kPa", 0.0)) > 0.0:
            return self._solve_unloaded(values)
        offset = float(values.get("fibre_offset_deg", 0.0))
        pb = self.problem(offset)
        cs = ContinuationSolver(pb, max_increment={"pressure:endo": 0.25, "Ta": 2.0, "a": 0.5 * values["a"],
                                                   "a_f": 0.5 * values["a_f"]}, newton=self.newton)
        results = None
        warm = self._states
        if warm is not None:
            try:
                results = [self._solve_state(pb, cs, values, k, w, start) for k, (w, start) in enumerate(warm)]
            except ConvergenceError:
                results = None
        if results is None:
            w = pb.zero_state()
            start = pb.with_inputs({**self.state_inputs(values, 0), "pressure:endo": np.array([0.0]),
                                    "Ta": np.array([0.0])})
            results = []
            for k in range(self.meas.n_times):
                results.append(self._solve_state(pb, cs, values, k, w, start))
                w, start = results[-1][0].w, results[-1][1]
        self._states = [(res.w.copy(), dict(inputs)) for res, inputs in results]
        self.stats["forward_solves"] += 1
        return pb, results

    def _solve_state(self, pb, cs, values, k, w, start):
        res = cs.solve(self.state_inputs(values, k), w, start)
        self.stats["newton_iterations"] += res.iterations
        return res, dict(pb.inputs)

    def observations(self, pb, results) -> np.ndarray:
        out = []
        cache = {}
        for k, kind, i, _ in self.rows:
            w = results[k][0].w
            if kind == "volume":
                out.append(self.volume.value(w) / 1000.0 / self.meas.volume_mL[k])
            else:
                if k not in cache:
                    cache[k] = self.strain.values(w)
                out.append(cache[k][i])
        return np.array(out)

    def _dR(self, pb, res, inputs, values, name, cache=None) -> np.ndarray:
        """dR_F/d(parameter) at one state (a dense column over the free dofs); ``cache`` keeps the state's
        input Jacobians of the stiffness fields between parameters."""
        w = res.w
        cache = {} if cache is None else cache

        def field_jacobian(field):
            if field not in cache:
                cache[field] = pb.input_jacobian(w, field, inputs)
            return cache[field]

        if name in ("a", "a_f"):
            return field_jacobian(name) @ self.stiffness_scale(values)
        if name.startswith("scar_"):
            chi = self.chi[int(name.split("_")[1]) - 1]
            return field_jacobian("a") @ (values["a"] * chi) + field_jacobian("a_f") @ (values["a_f"] * chi)
        if name == "log_spring":
            return pb.input_jacobian(w, "spring:base", inputs).toarray().ravel() * float(inputs["spring:base"][0])
        if name == "Ta_kPa":
            return pb.input_jacobian(w, "Ta", inputs).toarray().ravel()
        if name == "fibre_offset_deg":
            off = float(values.get("fibre_offset_deg", 0.0))
            h = FIBRE_ANGLE_STEP
            saved = pb.fibres
            try:
                pb.fibres = self.fibres_at(off + h)
                rp = pb.residual(w, inputs)
                pb.fibres = self.fibres_at(off - h)
                rm = pb.residual(w, inputs)
            finally:
                pb.fibres = saved
            return (rp - rm) / (2 * h)
        raise InputError(f"unknown LV parameter '{name}'", field="parameters")

    def _difference_columns(self, values, names, obs0) -> np.ndarray:
        """Forward differences of the observations (through the unloaded reference); p_0 steps upwards
        from its value (one-sided at p_0 = 0)."""
        keep = (self._states, self._reference)
        cols = []
        for n in names:
            h = UNLOADED_FD_STEP * (1.0 if n == "p0_kPa" else max(abs(float(values.get(n, 0.0))), 1.0))
            step = {**values, n: float(values.get(n, 0.0)) + h}
            if n == "p0_kPa" and step[n] > float(np.min(self.meas.pressure_kPa)):
                step[n], h = float(values[n]) - h, -h
            cols.append((self.observations(*self.solve(step)) - obs0) / h)
            self._reference = keep[1]
        self._states, self._reference = keep
        return np.column_stack(cols) if cols else np.zeros((len(self.rows), 0))

    def jacobian(self, pb, results, values, names) -> np.ndarray:
        """d observations / d parameters (n_obs, len(names)): forward sensitivities of the states, or, with
        p_0 > 0 (and for the p_0 column), differences through the unloaded reference."""
        names = list(names)
        if float(values.get("p0_kPa", 0.0)) > 0.0 or "p0_kPa" in names:
            obs0 = self.observations(pb, results)
            if float(values.get("p0_kPa", 0.0)) > 0.0:
                return self._difference_columns(values, names, obs0)
            other = [n for n in names if n != "p0_kPa"]
            J = np.zeros((len(self.rows), len(names)))
            if other:
                J[:, [names.index(n) for n in other]] = self.jacobian(pb, results, values, other)
            J[:, names.index("p0_kPa")] = self._difference_columns(values, ["p0_kPa"], obs0)[:, 0]
            return J
        J = np.zeros((len(self.rows), len(names)))
        if not names:
            return J
        for k in range(self.meas.n_times):
            res, inputs = results[k]
            if k == self.meas.n_times - 1 or "Ta_kPa" not in names:
                use = names
            else:
                use = [n for n in names if n != "Ta_kPa"]
            cache: dict = {}
            rhs = np.column_stack([np.asarray(self._dR(pb, res, inputs, values, n, cache)).ravel() for n in use])
            dw = np.zeros((pb.space.n_dofs, len(use)))
            dw[pb.free] = -tangent_solve(pb, res, rhs)
            self.stats["sensitivity_solves"] += len(use)
            sel = [r for r, row in enumerate(self.rows) if row[0] == k]
            if not sel:
                continue
            dV = self.volume.gradient(res.w) @ dw / 1000.0 / (self.meas.volume_mL[k] if np.isfinite(
                self.meas.volume_mL[k]) else 1.0)
            dE = self.strain.jacobian(res.w) @ dw
            cols = [names.index(n) for n in use]
            for r in sel:
                _, kind, i, _ = self.rows[r]
                J[r, cols] = dV if kind == "volume" else dE[i]
        return J

    def adjoint_gradient(self, values, names, residual_weights) -> np.ndarray:
        """dS/dtheta of S = sum w r^2 by one adjoint solve per state (K_FF^T lam = dS/dw_F), for checks of
        the models on the image geometry (no loaded reference)."""
        if "p0_kPa" in names or float(values.get("p0_kPa", 0.0)) > 0.0:
            raise InputError("the adjoint check covers the models without a loaded reference", field="p0_kPa")
        pb, results = self.solve(values)
        r = self.observations(pb, results) - self.data_vector()
        g = np.zeros(len(names))
        for k in range(self.meas.n_times):
            res, inputs = results[k]
            dSdw = np.zeros(pb.space.n_dofs)
            eps_rows = [(ri, row) for ri, row in enumerate(self.rows) if row[0] == k]
            for ri, (_, kind, i, _) in eps_rows:
                c = 2.0 * residual_weights[ri] * r[ri]
                if kind == "volume":
                    dSdw += c * self.volume.gradient(res.w) / 1000.0 / self.meas.volume_mL[k]
                else:
                    dSdw += c * np.asarray(self.strain.jacobian(res.w)[i].todense()).ravel()
            lam = adjoint_solve(pb, res, dSdw[pb.free])
            cache: dict = {}
            for j, n in enumerate(names):
                if n == "Ta_kPa" and k != self.meas.n_times - 1:
                    continue
                g[j] -= float(lam @ np.asarray(self._dR(pb, res, inputs, values, n, cache)).ravel())
        return g


@dataclass
class _Relative:
    """A state's displacement from the image state (the observed motion on a loaded image)."""

    w: np.ndarray
    iterations: int


class LVRestriction(ReducedFunctional):
    """S(theta) = sum w r^2 of the LV model over the free parameters of a spec (Gauss-Newton, sensitivities)."""

    supports_gauss_newton = True
    eager_gradient = True

    def __init__(self, lv: LVPassiveModel, spec: LVModelSpec, weights: np.ndarray, lower, upper):
        super().__init__(Controls(spec.free, lower, upper))
        self.lv = lv
        self.spec = spec
        self.weights = weights
        self.stats = lv.stats
        self.data = lv.data_vector()

    def values(self, m) -> dict:
        return {**dict(self.spec.values), **self.controls.split(m)}

    def compute(self, m, *, gradient: bool, gauss_newton: bool) -> Evaluation:
        vals = self.values(m)
        pb, results = self.lv.solve(vals)
        r = self.lv.observations(pb, results) - self.data
        J = self.lv.jacobian(pb, results, vals, self.spec.free)
        W = self.weights
        S = float(np.sum(W * r ** 2))
        return Evaluation(S, 2.0 * J.T @ (W * r), 2.0 * (J.T * W) @ J, report={"S": S})


class LVDiscovery(DiscoveryProblem):
    """The passive LV as a :class:`~cardiac_nlp.discovery.loop.DiscoveryProblem` (module docstring)."""

    region_by = ("segment", "direction", "time")
    units = "strain"

    def __init__(self, geom: LVGeometry, meas: LVMeasurements, *, material: Mapping | None = None,
                 law: str = "ho-ti", spring: float = 1.0, noise: float | None = None, candidates=None,
                 options: Mapping | None = None):
        self.lv = LVPassiveModel(geom, meas, material=material, law=law, spring=spring)
        if noise is not None and not (math.isfinite(noise) and noise > 0):
            raise InputError(f"the noise level must be a positive number, got {noise!r}", field="noise")
        self.noise = noise
        self.catalogue = list(lv_candidates(geom, meas) if candidates is None else candidates)
        self.weights = np.ones(len(self.lv.rows))
        self.options = {"max_iter": 60, "tol": 1e-7, "acceptable_tol": 1e-5, **dict(options or {})}
        self.title = f"LV ({geom.n_vertices} vertices, {meas.n_times} time points, {meas.source})"
        self._by_name = {c.name: c for c in self.catalogue}

    def initial_model(self) -> LVModelSpec:
        return LVModelSpec(BASE_PARAMETERS, {"a": self.lv.material["a"], "a_f": self.lv.material["a_f"]}, ())

    def candidates(self, model: LVModelSpec) -> list[Candidate]:
        return [c for c in self.catalogue if c.name not in model.effects]

    def extend(self, model: LVModelSpec, candidate: Candidate) -> LVModelSpec:
        return LVModelSpec(model.free + candidate.parameters, dict(model.values), model.effects + (candidate.name,))

    def _bounds(self, free):
        lo, hi = [], []
        for n in free:
            c = next((c for c in self.catalogue if n in c.parameters), None)
            if n in BASE_PARAMETERS:
                lo.append(1e-3)
                hi.append(1e3)
            elif n == "fibre_offset_deg":
                lo.append(-45.0)
                hi.append(45.0)
            elif n == "log_spring":
                lo.append(-7.0)
                hi.append(7.0)
            elif n == "p0_kPa":  # the image is the least loaded state: p_0 <= the lowest measured pressure
                lo.append(0.0)
                hi.append(max(float(np.min(self.lv.meas.pressure_kPa)), 1e-3))
            elif n == "Ta_kPa":
                lo.append(0.0)
                hi.append(TA_UPPER)
            else:
                lo.append(c.lower[c.parameters.index(n)] if c is not None else -np.inf)
                hi.append(min(c.upper[c.parameters.index(n)], 50.0) if c is not None else np.inf)
        return np.array(lo), np.array(hi)

    def restriction(self, model: LVModelSpec) -> LVRestriction:
        lo, hi = self._bounds(model.free)
        return LVRestriction(self.lv, model, self.weights, lo, hi)

    def fit(self, model: LVModelSpec, start: dict | None = None) -> Fit:
        rf = self.restriction(model)
        values = {**dict(model.values), **dict(start or {})}
        m0 = rf.controls.clip(np.array([float(values.get(k, 0.0)) for k in model.free]))
        ref = np.array([max(abs(v), 1.0 if k not in BASE_PARAMETERS else abs(v)) for k, v in zip(model.free, m0)])
        res = minimize(rf, m0, method="ipopt", hessian="gauss-newton", scaling="ref", reference=ref,
                       options=self.options)
        params = {k: float(v) for k, v in res.params.items()}
        spec = LVModelSpec(model.free, {**dict(model.values), **params}, model.effects)
        r = self._residual_vector(spec)
        return Fit(spec, res, self._residuals(r), len(model.free), spec.label, params)

    def _residual_vector(self, spec: LVModelSpec) -> np.ndarray:
        pb, results = self.lv.solve(dict(spec.values))
        self._last = (spec, pb, results)
        return self.lv.observations(pb, results) - self.lv.data_vector()

    def _residuals(self, r) -> Residuals:
        lab = self.lv.labels
        times = np.array([self.lv.meas.times[k] for k, _, _ in lab])
        seg = np.array([s for _, s, _ in lab])
        dirs = np.array([d for _, _, d in lab])
        seq = np.array([f"{t:g}/{d}" for t, d in zip(times, dirs)])
        data = self.lv.data_vector()
        return Residuals(r, self.weights, {"segment": seg, "direction": dirs, "time": times.astype(str)}, seq,
                         self.noise, "strain", floor=ROUND_OFF * float(np.sum(self.weights * data ** 2)))

    def linearise(self, fit: Fit, candidates) -> Linearisation:
        spec = fit.model
        vals = dict(spec.values)
        if getattr(self, "_last", (None,))[0] == spec:
            _, pb, results = self._last
        else:
            pb, results = self.lv.solve(vals)
        cand_params = [p for c in candidates for p in c.parameters]
        J = self.lv.jacobian(pb, results, vals, list(spec.free) + cand_params)
        p = len(spec.free)
        cols, j = {}, p
        for c in candidates:
            cols[c.name] = J[:, j:j + len(c.parameters)]
            j += len(c.parameters)
        rf = self.restriction(spec)
        m = rf.controls.join({k: vals[k] for k in spec.free})
        return Linearisation(fit.residuals, J[:, :p], cols, rf.controls.lower - m, rf.controls.upper - m, spec.free)

    def start(self, fit: Fit, score: Score) -> dict:
        out = dict(fit.params)
        for k, v in zip(score.candidate.parameters, score.step.tolist()):
            out[k] = float(v)
        return out

    def describe_fit(self, fit: Fit) -> dict:
        vals = dict(fit.model.values)
        res = fit.residuals
        vol = np.array([row[1] == "volume" for row in self.lv.rows])
        parts = {"volume": float(np.sum(res.weights[vol] * res.values[vol] ** 2)),
                 "strain": float(np.sum(res.weights[~vol] * res.values[~vol] ** 2))}
        out = {"a_kPa": vals.get("a"), "a_f_kPa": vals.get("a_f"), "effects": list(fit.model.effects),
               "misfit_parts": parts,
               "volume_rms_relative": math.sqrt(parts["volume"] / max(int(np.sum(vol)), 1)),
               "strain_rms": math.sqrt(parts["strain"] / max(int(np.sum(~vol)), 1))}
        for e in fit.model.effects:
            c = self._by_name.get(e)
            if c is not None:
                out[e] = {p: vals.get(p) for p in c.parameters}
        return out

    def figures(self, result, folder) -> list:
        """``discovery_fit.png``: model against measured strains, and the pressure-volume points, of the
        starting and the final model."""
        from ...reports.figures import pyplot, save_figure

        plt = pyplot()
        lv = self.lv
        data = lv.data_vector()
        is_vol = np.array([row[1] == "volume" for row in lv.rows])
        dirs = np.array([lab[2] for lab in lv.labels])
        fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4.6))
        for fit, marker, tag in ((result.initial, "x", "start"), (result.final, "o", "final")):
            model = fit.residuals.values + data
            for d, col in zip(DIRECTIONS, ("tab:red", "tab:green", "tab:blue")):
                sel = (dirs == d) & ~is_vol
                ax1.plot(data[sel], model[sel], marker, color=col, ms=4, mfc="none" if marker == "o" else col,
                         label=f"{tag} ({fit.label}): {d}")
            k_vol = [row[0] for row in lv.rows if row[1] == "volume"]
            V_obs = lv.meas.volume_mL[k_vol]
            ax2.plot(V_obs * model[is_vol], lv.meas.pressure_kPa[k_vol], marker + "-", ms=5,
                     label=f"{tag}: {fit.label}")
        k_vol = [row[0] for row in lv.rows if row[1] == "volume"]
        ax2.plot(lv.meas.volume_mL[k_vol], lv.meas.pressure_kPa[k_vol], "ks", ms=6, label="data")
        lim = [float(np.min(data[~is_vol])), float(np.max(data[~is_vol]))]
        ax1.plot(lim, lim, "k--", lw=1)
        ax1.set_xlabel("measured segment strain")
        ax1.set_ylabel("model segment strain")
        ax1.legend(fontsize=7, ncol=2)
        ax1.grid(alpha=0.3)
        ax2.set_xlabel("cavity volume (mL)")
        ax2.set_ylabel("pressure (kPa)")
        ax2.legend(fontsize=8)
        ax2.grid(alpha=0.3)
        fig.suptitle("LV: segment strains (c red, r green, l blue) and pressure-volume points, start vs final")
        fig.tight_layout()
        path = folder / "discovery_fit.png"
        save_figure(fig, path)
        return [path]


def synthetic_measurements(geom: LVGeometry, pressures, *, material: Mapping | None = None, spring: float = 1.0,
                           scar: Mapping[int, float] | None = None, log_spring: float = 0.0,
                           fibre_offset_deg: float = 0.0, Ta_kPa: float = 0.0, noise: float = 0.0,
                           seed: int = 0, segments=None) -> LVMeasurements:
    """Strains and volumes of the LV model with the given effects at ``pressures`` (+ Gaussian noise of
    standard deviation ``noise`` on strains and ``noise`` relative on volumes), as measurements."""
    from .data import N_SEGMENTS

    pressures = np.asarray(pressures, float)
    n = pressures.size
    seg = list(range(1, 18)) if segments is None else list(segments)
    probe = LVMeasurements(np.arange(n, dtype=float), pressures, np.ones(n), np.zeros((n, N_SEGMENTS, 3)) * np.nan)
    probe.strains[:, [s - 1 for s in seg], :] = 0.0
    lv = LVPassiveModel(geom, probe, material=material, spring=spring)
    values = {"a": lv.material["a"], "a_f": lv.material["a_f"], "log_spring": log_spring,
              "fibre_offset_deg": fibre_offset_deg, "Ta_kPa": Ta_kPa,
              **{f"scar_{k}": float(v) for k, v in (scar or {}).items()}}
    pb, results = lv.solve(values)
    rng = np.random.default_rng(seed)
    strains = np.full((n, N_SEGMENTS, 3), np.nan)
    vol = np.zeros(n)
    for k in range(n):
        w = results[k][0].w
        eps = lv.strain.values(w).reshape(-1, 3)
        for i, s in enumerate(lv.segment_ids):
            strains[k, s - 1] = eps[i] + noise * rng.standard_normal(3)
        vol[k] = lv.volume.value(w) / 1000.0 * (1 + noise * rng.standard_normal())
    return LVMeasurements(np.arange(n, dtype=float), pressures, vol, strains, source="<synthetic LV>")


def loaded_reference_measurements(geom: LVGeometry, p0: float, pressures, *, material: Mapping | None = None,
                                  spring: float = 1.0, noise: float = 0.0,
                                  seed: int = 0) -> tuple[LVGeometry, LVMeasurements]:
    """Measurements of an LV whose stress-free geometry is ``geom`` but which is imaged loaded by ``p0``.

    Returns the image geometry (the vertices of ``geom`` moved by the equilibrium at ``p0``; cells, fibres,
    segments and directions carried over by vertex) and the measurements at ``pressures`` (>= p0) as an
    imaging pipeline reports them: strains of the displacement from the image state, and cavity volumes, both
    evaluated on the image geometry (+ noise as in :func:`synthetic_measurements`).
    """
    from ...mesh.tetmesh import TetMesh
    from .data import N_SEGMENTS

    pressures = np.asarray(pressures, float)
    if np.any(pressures < p0):
        raise InputError("the measured pressures must be >= the image pressure p0", field="pressure_kPa")
    n = pressures.size
    all_p = np.concatenate([[p0], pressures])
    probe = LVMeasurements(np.arange(n + 1, dtype=float), all_p, np.ones(n + 1),
                           np.zeros((n + 1, N_SEGMENTS, 3)))
    truth = LVPassiveModel(geom, probe, material=material, spring=spring)
    pb, results = truth.solve({"a": truth.material["a"], "a_f": truth.material["a_f"]})
    U = [pb.space.split(r.w)[0] for r, _ in results]
    mesh = geom.mesh
    image_mesh = TetMesh(mesh.points + U[0][: mesh.n_vertices], mesh.cells, mesh.facets, mesh.facet_markers,
                         mesh.facet_names, source=f"{mesh.source} loaded by {p0:g} kPa")
    image = LVGeometry(image_mesh, geom.fibres, geom.segments, geom.directions,
                       {**dict(geom.info), "image_pressure_kPa": float(p0)})
    seen = LVPassiveModel(image, LVMeasurements(np.arange(n, dtype=float), pressures, np.ones(n),
                                                np.zeros((n, N_SEGMENTS, 3))), material=material, spring=spring)
    pbi = seen.problem(0.0)
    rng = np.random.default_rng(seed)
    strains = np.full((n, N_SEGMENTS, 3), np.nan)
    vol = np.zeros(n)
    for k in range(n):
        w = pbi.space.join(U[k + 1] - U[0], np.zeros(pbi.space.n_p))
        eps = seen.strain.values(w).reshape(-1, 3)
        for i, sgm in enumerate(seen.segment_ids):
            strains[k, sgm - 1] = eps[i] + noise * rng.standard_normal(3)
        vol[k] = seen.volume.value(w) / 1000.0 * (1 + noise * rng.standard_normal())
    return image, LVMeasurements(np.arange(n, dtype=float), pressures, vol, strains,
                                 source=f"<synthetic LV imaged at {p0:g} kPa>")


__all__ = ["LVDiscovery", "LVPassiveModel", "LVRestriction", "LVModelSpec", "lv_candidates", "rotate_fibres",
           "segment_shares", "synthetic_measurements",
           "loaded_reference_measurements", "BASE_PARAMETERS"]
