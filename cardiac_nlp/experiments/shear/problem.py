"""The shear-cube fit problem (thesis Paper I, §2.2): data, model, Gauss rule, bounds, misfit, gradient.

:class:`ShearFitProblem` is the reduced functional of the shear fit (a
:class:`~cardiac_nlp.nlp.reduced.ReducedFunctional`) and the one object both solve paths read (reduced space
through :mod:`cardiac_nlp.nlp.minimize`, full space through :mod:`cardiac_nlp.experiments.shear.fullspace`).
It holds

* ``data`` (:class:`~cardiac_nlp.experiments.shear.data.ShearData`) and ``modes`` (those of the data);
* ``model`` -- a :class:`~cardiac_nlp.experiments.shear.model.ShearModel` (homogeneous or FE N x N x N) with
  ``model_kind``, ``n``, ``law``, ``param_names``;
* ``gauss`` G and ``points[mode] = (c_k, w_k, t_data_k)``: the G-point Gauss-Legendre rule on
  ``[0, C^{ij}]`` and the linearly interpolated data there (thesis eq. 2.15); with ``sampling="data"`` the
  measured points themselves with unit weights instead (ordinary least squares, each measurement counted
  once: the likelihood of independent measurement errors used by :mod:`cardiac_nlp.discovery`);
* ``controls`` with the bounds ``lower``/``upper`` of the physical parameters (thesis: 0.01 for FE models, 60
  for multi-start; 1e-4 for the homogeneous model, whose energy needs b > 0);
* ``reference`` -- typical parameter magnitudes (for the ``ref`` scaling of the optimiser's variables).

The misfit is (eq. 2.15)  I^2(m) = sum_modes sum_k w_k (t_model(c_k, m) - t_data(c_k))^2  (mN^2), reported as
``I_mN = sqrt(I^2)``.  :meth:`ShearFitProblem.misfit_evaluation` returns I^2, its adjoint gradient and the
Gauss-Newton matrix 2 J^T W J from the same force Jacobians J = d t_model / d m (one adjoint solve per Gauss
point, see :mod:`cardiac_nlp.experiments.shear.model`), so the Gauss-Newton Hessian costs nothing extra.
With ``eager_gradient`` (default) the Jacobians are computed with every forward solve (they reuse Newton's
factorisations, measured ~10-40 % extra): a gradient request never re-solves, and a solver failure always
surfaces in the objective callback, where IPOPT can backtrack.
"""
from __future__ import annotations

import math
import time
from collections import OrderedDict
from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np

from ...errors import ConvergenceError, InputError
from ...nlp.controls import Controls, Scaling
from ...nlp.minimize import fd_gradient
from ...nlp.reduced import Evaluation, ReducedFunctional, taylor_test
from ..parameter_sets import get_parameter_set
from .data import ShearData
from .model import make_shear_model

#: Thesis defaults.
DEFAULT_GAUSS = 40
FE_LOWER_BOUND = 0.01
HOM_LOWER_BOUND = 1e-4
#: where the misfit samples model and data: the Gauss rule of eq. 2.15, or the measured points
SAMPLINGS = ("gauss", "data")


@dataclass
class MisfitEvaluation:
    """Misfit, residuals and derivatives at ``m`` (physical parameters)."""

    m: np.ndarray
    I2: float
    forces: dict  # mode -> model force at the Gauss points (mN)
    residuals: dict  # mode -> t_model - t_data
    jacobians: dict | None  # mode -> (G, n) d t_model / d m
    gradient: np.ndarray | None  # d I^2 / d m
    gauss_newton: np.ndarray | None  # 2 sum_k w_k J_k^T J_k
    newton_iterations: int = 0
    seconds: float = 0.0

    @property
    def I_mN(self) -> float:
        return math.sqrt(max(self.I2, 0.0))


class ShearFitProblem(ReducedFunctional):
    """Data + model + Gauss rule + bounds of the shear fit, as a reduced functional (module docstring).

    Parameters
    ----------
    data:
        the measurements.
    model_kind, n, law:
        ``"homogeneous"`` or ``"fe"`` with N elements per edge; material law ``ho`` or ``ho-ti``.
    gauss:
        G Gauss points per mode (default 40, thesis).
    lower, upper:
        parameter bounds (scalars or per-parameter); default lower 0.01 (FE) / 1e-4 (homogeneous), no upper.
    reference:
        typical magnitudes for the ``ref`` scaling (default: ho2009).
    model_options:
        extra keywords of :class:`~cardiac_nlp.experiments.shear.model.FEShearModel` (``force``, ...).
    eager_gradient:
        compute the force Jacobians with every forward solve.
    """

    supports_gauss_newton = True

    def __init__(self, data: ShearData, model_kind: str = "homogeneous", n: int = 1, law: str = "ho", *,
                 gauss: int = DEFAULT_GAUSS, lower=None, upper=None, reference=None,
                 model_options: Mapping | None = None, modes: Sequence[str] | None = None,
                 eager_gradient: bool = True, sampling: str = "gauss"):
        if isinstance(gauss, bool) or not isinstance(gauss, (int, np.integer)) or gauss < 1:
            raise InputError(f"the number of Gauss points must be a positive integer, got {gauss!r}",
                             field="gauss", fix="the thesis uses 40")
        if model_kind not in ("homogeneous", "fe"):
            raise InputError(f"unknown shear model '{model_kind}'", field="model", fix="use homogeneous or fe")
        if model_kind == "fe" and (isinstance(n, bool) or int(n) != n or n < 1):
            raise InputError(f"the cube needs N >= 1 elements per edge, got {n!r}", field="n")
        self.data = data
        self.model_kind = model_kind
        self.n = int(n) if model_kind == "fe" else 0
        self.model_options = dict(model_options or {})
        self.model = make_shear_model(model_kind, max(self.n, 1), law, **self.model_options)
        self.law = self.model.law.name
        self.param_names = tuple(self.model.param_names)
        self.n_params = len(self.param_names)
        self.gauss = int(gauss)
        self.modes = tuple(m.upper() for m in (modes or data.modes))
        for m in self.modes:
            if m not in data.modes:
                raise InputError(f"mode {m} is not in the data (present: {', '.join(data.modes)})", field="modes")
        if sampling not in SAMPLINGS:
            raise InputError(f"unknown sampling '{sampling}'", field="sampling", fix=f"use {' or '.join(SAMPLINGS)}")
        self.sampling = sampling
        if sampling == "gauss":
            self.points = {m: data.gauss_points(m, self.gauss) for m in self.modes}
        else:
            self.points = {m: (np.asarray(data.curves[m].shear, float), np.ones(data.curves[m].shear.size),
                               np.asarray(data.curves[m].force_mN, float)) for m in self.modes}
        default_lower = FE_LOWER_BOUND if model_kind == "fe" else HOM_LOWER_BOUND
        lo = self._bound(default_lower if lower is None else lower, "lower")
        hi = self._bound(np.inf if upper is None else upper, "upper")
        if np.any(lo >= hi):
            raise InputError("lower bound >= upper bound", field="bounds")
        super().__init__(Controls(self.param_names, lo, hi))
        if reference is None:
            ref = get_parameter_set("ho2009", "ho")
            reference = [ref.get(k, 1.0) for k in self.param_names]
        self.reference = np.asarray(reference, float)
        self.eager_gradient = bool(eager_gradient)
        self._misfits: OrderedDict[bytes, MisfitEvaluation] = OrderedDict()
        self.stats = {"evaluations": 0, "jacobian_evaluations": 0, "failures": 0, "seconds": 0.0,
                      "newton_iterations": 0, "adjoint_solves": 0}

    # -- description (pickle-free rebuild for workers) -----------------------------------------------------
    @property
    def lower(self) -> np.ndarray:
        return self.controls.lower

    @property
    def upper(self) -> np.ndarray:
        return self.controls.upper

    def _bound(self, value, name) -> np.ndarray:
        v = np.asarray(value, float)
        if v.ndim == 0:
            v = np.full(self.n_params, float(v))
        if v.shape != (self.n_params,) or np.any(np.isnan(v)):
            raise InputError(f"{name} bounds must be a number or {self.n_params} numbers", field=name)
        return v

    def spec(self) -> dict:
        """Plain-data description from which :meth:`from_spec` rebuilds an identical problem."""
        return {"curves": {m: [self.data.curves[m].shear.tolist(), self.data.curves[m].force_mN.tolist()]
                           for m in self.data.modes},
                "face_area_mm2": self.data.face_area_mm2, "source": self.data.source,
                "model": self.model_kind, "n": self.n, "law": self.law, "gauss": self.gauss,
                "lower": self.lower.tolist(), "upper": [u if math.isfinite(u) else None for u in self.upper],
                "reference": self.reference.tolist(), "model_options": dict(self.model_options),
                "modes": list(self.modes), "sampling": self.sampling}

    @classmethod
    def from_spec(cls, spec: Mapping) -> "ShearFitProblem":
        data = ShearData({m: (np.array(c[0]), np.array(c[1])) for m, c in spec["curves"].items()},
                         face_area_mm2=spec["face_area_mm2"], source=spec.get("source", "<spec>"))
        upper = [np.inf if u is None else u for u in spec["upper"]]
        return cls(data, spec["model"], max(int(spec["n"]), 1), spec["law"], gauss=int(spec["gauss"]),
                   lower=spec["lower"], upper=upper, reference=spec["reference"],
                   model_options=spec.get("model_options"), modes=spec.get("modes"),
                   sampling=spec.get("sampling", "gauss"))

    def with_model(self, model_kind: str, n: int = 1, **kw) -> "ShearFitProblem":
        """The same data, law, G on another model (bounds default to that model's)."""
        return ShearFitProblem(self.data, model_kind, n, self.law, gauss=kw.pop("gauss", self.gauss),
                               reference=self.reference, model_options=kw.pop("model_options", self.model_options),
                               modes=self.modes, sampling=kw.pop("sampling", self.sampling), **kw)

    def with_data(self, data: ShearData) -> "ShearFitProblem":
        """The same model, G, bounds and options on other data."""
        return ShearFitProblem(data, self.model_kind, max(self.n, 1), self.law, gauss=self.gauss,
                               lower=self.lower, upper=self.upper, reference=self.reference,
                               model_options=self.model_options, modes=self.modes,
                               eager_gradient=self.eager_gradient, sampling=self.sampling)

    @property
    def label(self) -> str:
        return "homogeneous" if self.model_kind == "homogeneous" else f"fe N={self.n}"

    @property
    def dofs(self) -> int:
        return int(self.model.dofs) if self.model_kind == "fe" else 0

    def param_vector(self, params) -> np.ndarray:
        if isinstance(params, Mapping):
            missing = [k for k in self.param_names if k not in params]
            if missing:
                raise InputError(f"missing parameter(s) {', '.join(missing)}", field="params")
            return np.array([float(params[k]) for k in self.param_names])
        v = np.asarray(params, float).reshape(-1)
        if v.size != self.n_params:
            raise InputError(f"expected {self.n_params} parameters, got {v.size}", field="params")
        return v

    def param_dict(self, m) -> dict:
        return {k: float(v) for k, v in zip(self.param_names, np.asarray(m, float))}

    def clip(self, m) -> np.ndarray:
        return self.controls.clip(m)

    def eps_rel(self) -> float:
        """eps_rel of eq. 2.18 for this G (zero model, Gauss vs midpoint over the full data)."""
        return float(self.data.relative_gauss_error(self.gauss))

    # -- evaluation -----------------------------------------------------------------------------------------
    def misfit_evaluation(self, params, jacobian: bool = True) -> MisfitEvaluation:
        """I^2 (and with ``jacobian`` its gradient and Gauss-Newton matrix) at ``params``.

        Raises :class:`~cardiac_nlp.errors.ConvergenceError` when a forward solve fails.  The last few
        evaluations are cached (figures, identifiability and the optimiser ask for the same point).
        """
        m = self.param_vector(params)
        if not self.model.law.admissible(m):
            raise ConvergenceError(f"parameters outside the admissible set of the {self.law} law: {m.tolist()}")
        key = m.tobytes()
        hit = self._misfits.get(key)
        if hit is not None and (hit.jacobians is not None or not jacobian):
            self._misfits.move_to_end(key)
            return hit
        t0 = time.perf_counter()
        forces, residuals, jacs = {}, {}, ({} if jacobian else None)
        iters = 0
        try:
            with np.errstate(over="ignore", invalid="ignore"):  # non-finite results are rejected below
                for mode in self.modes:
                    c, w, t = self.points[mode]
                    resp = self.model.forces(mode, c, m, jacobian=jacobian)
                    iters += int(resp.newton_iterations)
                    forces[mode], residuals[mode] = resp.force, resp.force - t
                    if jacobian:
                        jacs[mode] = resp.jacobian
                I2 = sum(float(np.sum(self.points[md][1] * residuals[md] ** 2)) for md in self.modes)
                grad = gn = None
                if jacobian:
                    grad = np.zeros(self.n_params)
                    gn = np.zeros((self.n_params, self.n_params))
                    for md in self.modes:
                        w, r, J = self.points[md][1], residuals[md], jacs[md]
                        grad += 2.0 * (w * r) @ J
                        gn += 2.0 * (J.T * w) @ J
            if not (math.isfinite(I2) and (grad is None or (np.all(np.isfinite(grad)) and np.all(np.isfinite(gn))))):
                raise ConvergenceError(f"the model forces are not finite at {m.tolist()}")
        except ConvergenceError:
            self.stats["failures"] += 1
            raise
        dt = time.perf_counter() - t0
        self.stats["evaluations"] += 1
        self.stats["jacobian_evaluations"] += int(jacobian)
        self.stats["seconds"] += dt
        self.stats["newton_iterations"] += iters
        if jacobian and self.model_kind == "fe":
            self.stats["adjoint_solves"] += int(sum(self.points[md][0].size for md in self.modes))
        ev = MisfitEvaluation(m.copy(), I2, forces, residuals, jacs, grad, gn, iters, dt)
        self._misfits[key] = ev
        while len(self._misfits) > 6:
            self._misfits.popitem(last=False)
        return ev

    def compute(self, m, *, gradient: bool, gauss_newton: bool) -> Evaluation:
        ev = self.misfit_evaluation(m, jacobian=gradient or gauss_newton or self.eager_gradient)
        return Evaluation(ev.I2, ev.gradient, ev.gauss_newton, report={"I_mN": ev.I_mN})

    def misfit(self, params) -> float:
        """I (mN), thesis eq. 2.15."""
        return self.misfit_evaluation(params, jacobian=False).I_mN

    def fd_gradient(self, params, rel_step: float = 1e-6, scheme: str = "forward") -> np.ndarray:
        """Finite-difference d I^2 / d m (comparison only: n or 2n extra forward solves of every mode)."""
        eager, self.eager_gradient = self.eager_gradient, False
        try:
            return fd_gradient(self, self.param_vector(params), rel_step, scheme)
        finally:
            self.eager_gradient = eager

    def curves(self, params) -> dict:
        """Per mode: Gauss points, weights, data and model forces (for figures and CSV)."""
        ev = self.misfit_evaluation(params, jacobian=False)
        return {m: {"shear": self.points[m][0], "weight": self.points[m][1], "data_mN": self.points[m][2],
                    "model_mN": ev.forces[m]} for m in self.modes}


def taylor_check(problem: ShearFitProblem, params, *, seed: int = 0, h0: float = 0.01, steps: int = 4,
                 per_parameter: bool = False, scaling: str = "log") -> dict:
    """Taylor remainder test of the adjoint gradient of I^2 at ``params`` (thesis eq. 2.21).

    The direction perturbs all parameters at once (random signs and sizes, relative perturbations through
    the ``log`` variables x = log m); |I^2(m(x + h dx)) - I^2(m(x)) - h dI^2/dx.dx| must fall as h^2 (rates
    ~ 2).  With ``per_parameter`` each parameter is also tested alone (n more Taylor tests).
    """
    sc = Scaling(scaling, problem.reference if scaling == "ref" else None)

    def value(x):
        return problem(sc.to_m(x))

    x = sc.to_x(problem.param_vector(params))
    g = problem.gradient(sc.to_m(x)) * sc.dm_dx(x)
    rng = np.random.default_rng(seed)
    dx = rng.uniform(0.5, 1.0, x.size) * rng.choice([-1.0, 1.0], x.size)
    res = taylor_test(value, g, x, dx, h0=h0, steps=steps)
    out = {"rates": res.rates_1, "min_rate": res.min_rate, "rates_0": res.rates_0, "h": res.h,
           "remainders": res.remainders_1, "direction": problem.param_dict(dx), "gradient_x": g.tolist(),
           "I_mN": math.sqrt(value(x))}
    if per_parameter:
        per = {}
        for k, name in enumerate(problem.param_names):
            e = np.zeros(x.size)
            e[k] = 1.0
            r = taylor_test(value, g, x, e, h0=h0, steps=steps)
            per[name] = {"rates": r.rates_1, "min_rate": r.min_rate, "remainders": r.remainders_1}
        out["per_parameter"] = per
    return out


__all__ = ["ShearFitProblem", "MisfitEvaluation", "taylor_check", "DEFAULT_GAUSS", "FE_LOWER_BOUND",
           "HOM_LOWER_BOUND"]
