"""Simple-shear tests of myocardium cubes (thesis §2.2.5): forces and their parameter Jacobians.

Cube [0, L]^3 (L = 3 mm) with axes (f, s, n) = (x, y, z).  Mode (i, j) -- e.g. "FS" -- shifts the face X_i = L
by c in direction e_j with the opposite face fixed (both plates glued: full Dirichlet on the two faces, the
other faces free).  The amount of shear is gamma = c / L; the model force (mN) is the shear reaction on the
moving plate in direction e_j.

Two models answer ``forces(mode, shears, params, jacobian)``:

* :class:`HomogeneousShearModel` -- analytic homogeneous deformation F = I + gamma e_j x e_i; force
  = L^2 (dpsi/dF)_{ji} (the hydrostatic pressure does not enter the shear component, thesis eq. 2.23);
* :class:`FEShearModel` -- Taylor-Hood N x N x N cube; force = consistent reaction of the constrained dofs
  (includes the hydrostatic-pressure term) or, with ``force="dpsi_dF"``, the thesis's eq. 2.16 surface integral
  of dpsi/dF (without the pressure term).  States along the Gauss points are reached by continuation in c with
  warm starts, and the Jacobian d force / d params comes from one adjoint solve per state that reuses Newton's
  factorisation.

The Jacobian (G x n_params per mode) serves the gradient of any misfit, the Gauss-Newton Hessian and the
identifiability analysis alike.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ...errors import ConvergenceError, InputError
from ...materials.constitutive import ConstitutiveModel
from ...materials.kernels import kernels_for
from ...materials.laws import get_law
from ...mechanics.adjoint import adjoint_solve
from ...mechanics.boundary import DirichletBC
from ...mechanics.newton import ContinuationSolver, NewtonOptions
from ...mechanics.problem import MechanicsProblem
from ...mesh.box import box_mesh

MODES = ("FS", "FN", "SF", "SN", "NF", "NS")
AXIS = {"F": 0, "S": 1, "N": 2}
_FACE = {0: "x", 1: "y", 2: "z"}


def parse_mode(mode: str) -> tuple[int, int]:
    m = str(mode).upper()
    if m not in MODES:
        raise InputError(f"unknown shear mode '{mode}'", field="mode", fix=f"use one of {', '.join(MODES)}")
    return AXIS[m[0]], AXIS[m[1]]


@dataclass
class ShearResponse:
    mode: str
    shear: np.ndarray  # amount of shear gamma
    force: np.ndarray  # mN
    jacobian: np.ndarray | None  # (G, n_params) d force / d params
    newton_iterations: int = 0


class ShearModel:
    """Common interface: ``forces(mode, shears, params, jacobian=False) -> ShearResponse``."""
    name = "abstract"

    def __init__(self, law: str = "ho", isochoric: bool = True, side: float = 3.0):
        self.law = get_law(law)
        self.param_names = self.law.parameter_names
        self.model = ConstitutiveModel(self.law, isochoric=isochoric)
        self.side = float(side)
        self.face_area = self.side ** 2

    def forces(self, mode, shears, params, jacobian=False) -> ShearResponse:  # pragma: no cover
        raise NotImplementedError

    def _param_vector(self, params) -> np.ndarray:
        if isinstance(params, dict):
            self.law.check_parameters(params)
            return np.array([float(params[k]) for k in self.param_names])
        v = np.asarray(params, float).reshape(-1)
        if v.size != len(self.param_names):
            raise InputError(f"expected {len(self.param_names)} parameters, got {v.size}", field="params",
                             fix=f"give {', '.join(self.param_names)}")
        return v


class HomogeneousShearModel(ShearModel):
    name = "homogeneous"

    def forces(self, mode, shears, params, jacobian=False) -> ShearResponse:
        i, j = parse_mode(mode)
        g = np.asarray(shears, float).reshape(-1)
        m = self._param_vector(params)
        n = g.size
        F = np.tile(np.eye(3), (n, 1, 1))
        F[:, j, i] += g
        k = kernels_for(self.model)
        fib = np.tile(np.eye(3).reshape(9), (n, 1))
        M = np.tile(m, (n, 1))
        P, _, _ = k.stress(F, np.zeros(n), fib, M)
        force = self.face_area * P[:, j, i]
        jac = None
        if jacobian:
            jac = self.face_area * k.field_derivatives(F, np.zeros(n), fib, M)[:, j, i, :]
        return ShearResponse(mode.upper(), g, force, jac)


class FEShearModel(ShearModel):
    """Finite-element N x N x N shear cube with per-mode problems built once and warm starts across calls."""
    name = "fe"

    def __init__(self, n: int = 2, law: str = "ho", isochoric: bool = True, side: float = 3.0,
                 force: str = "reaction", max_shear_increment: float = 0.05,
                 newton: NewtonOptions | None = None, quadrature_degree: int = 4):
        super().__init__(law, isochoric, side)
        if force not in ("reaction", "dpsi_dF"):
            raise InputError(f"unknown force definition '{force}'", field="force", fix="use reaction or dpsi_dF")
        self.n = int(n)
        self.force_kind = force
        self.mesh = box_mesh(self.n, (self.side,) * 3)
        self.max_shear_increment = max_shear_increment
        self.newton = newton or NewtonOptions(atol=1e-10, rtol=1e-12)
        self.quadrature_degree = quadrature_degree
        self._problems: dict[str, tuple[MechanicsProblem, ContinuationSolver]] = {}
        self.stats = {"forward_solves": 0, "newton_iterations": 0, "adjoint_solves": 0}

    @property
    def dofs(self) -> int:
        return self.problem("FS")[0].space.n_dofs

    def problem(self, mode: str) -> tuple[MechanicsProblem, ContinuationSolver]:
        mode = mode.upper()
        if mode not in self._problems:
            i, j = parse_mode(mode)
            face = _FACE[i]
            params = {k: 1.0 for k in self.param_names}
            bcs = [DirichletBC(f"{face}0", (0, 1, 2), 0.0, name="bottom"),
                   DirichletBC(f"{face}1", (0, 1, 2), 0.0, name="top")]
            pb = MechanicsProblem(self.mesh, self.model, params, dirichlet=bcs,
                                  quadrature_degree=self.quadrature_degree)
            cs = ContinuationSolver(pb, max_increment={"dirichlet:top": self.max_shear_increment * self.side},
                                    newton=self.newton)
            self._problems[mode] = (pb, cs)
        return self._problems[mode]

    def _top_values(self, pb: MechanicsProblem, j: int, c: float) -> np.ndarray:
        v = np.zeros_like(pb.inputs["dirichlet:top"])
        v[:, j] = c
        return v

    def forces(self, mode, shears, params, jacobian=False) -> ShearResponse:
        i, j = parse_mode(mode)
        g = np.asarray(shears, float).reshape(-1)
        if np.any(np.diff(g) < 0) or np.any(g < 0):
            raise InputError("shears must be non-negative and ascending", field="shear")
        m = self._param_vector(params)
        pb, cs = self.problem(mode)
        fields = {k: np.array([v]) for k, v in zip(self.param_names, m)}
        # restart the path at c = 0 with the new parameters (a state for old parameters is no equilibrium)
        start = pb.with_inputs({**fields, "dirichlet:top": self._top_values(pb, j, 0.0)})
        w = pb.zero_state()
        force = np.zeros(g.size)
        jac = np.zeros((g.size, len(self.param_names))) if jacobian else None
        rows = pb.space.u_dofs(pb.bc_nodes("dirichlet:top"), (j,)).ravel()
        e = np.zeros(pb.space.n_dofs)
        e[rows] = 1.0
        iters = 0
        for k, gk in enumerate(g):
            target = {**fields, "dirichlet:top": self._top_values(pb, j, gk * self.side)}
            try:
                res = cs.solve(target, w, start)
            except ConvergenceError as exc:
                raise ConvergenceError(f"shear {mode} at gamma = {gk:.4g}: {exc}", residual_norm=exc.residual_norm,
                                       reached_fraction=exc.reached_fraction) from exc
            iters += res.iterations
            w, start = res.w, dict(pb.inputs)
            force[k], dt_dw, explicit = self._force_and_partials(pb, res.w, e, j, jacobian)
            if jacobian:
                lam = adjoint_solve(pb, res, dt_dw[pb.free])
                vjp = pb.input_vjp(res.w, lam, self.param_names)
                jac[k] = [explicit[n][0] - vjp[n][0] for n in self.param_names]
                self.stats["adjoint_solves"] += 1
        self.stats["forward_solves"] += g.size
        self.stats["newton_iterations"] += iters
        return ShearResponse(mode.upper(), g, force, jac, iters)

    def _force_and_partials(self, pb: MechanicsProblem, w, e, j, jacobian):
        """Force and, if needed, its partial derivatives w.r.t. the state (all dofs) and the parameters."""
        if self.force_kind == "reaction":
            # e . R_full, K_full^T e, e . dR/dm assembled over the plate's cells only (same numbers, ~N x cheaper)
            from .surface import reaction_force_and_partials
            return reaction_force_and_partials(pb, w, e, j, jacobian, self.param_names)
        from .surface import surface_force_and_partials  # thesis eq. 2.16 without the pressure term
        return surface_force_and_partials(pb, w, j, jacobian, self.param_names, self.quadrature_degree)


def make_shear_model(kind: str, n: int = 1, law: str = "ho", **kw) -> ShearModel:
    if kind == "homogeneous":
        return HomogeneousShearModel(law, **{k: v for k, v in kw.items() if k in ("isochoric", "side")})
    if kind == "fe":
        return FEShearModel(n, law, **kw)
    raise InputError(f"unknown shear model '{kind}'", field="model", fix="use homogeneous or fe")
