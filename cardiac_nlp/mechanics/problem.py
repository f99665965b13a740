"""The discrete incompressible mechanics problem R(w; inputs) = 0 on Taylor-Hood tetrahedra.

``w = [u, p]`` is the state (see :class:`~cardiac_nlp.fem.TaylorHoodSpace`).  Everything that is not state is
an *input*, held in a dict of numpy arrays so that continuation, adjoints and optimisers treat them alike:

* constitutive fields (``model.field_names``: material parameters, ``gamma``, ``Ta``) -- each an array of length
  1 (a constant) or ``n_vertices`` (a P1 field): the same code path for both;
* ``dirichlet:<name>`` (n_bc_nodes, n_components) prescribed displacement values;
* ``pressure:<name>`` (1,) follower pressure in kPa, ``spring:<name>`` (1,) spring stiffness in kPa/mm.

Dirichlet dofs are eliminated: Newton works on the free dofs; ``residual`` returns the free rows unless
``full=True``.  The residual, its tangent K = dR/dw, its input derivatives (as vector-Jacobian products for the
adjoint, and as sparse Jacobians for sensitivities) and the reactions on constrained facets are first-class.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Iterable, Mapping

import numpy as np
import scipy.sparse as sp

from ..errors import InputError
from ..fem import native
from ..fem.assembly import SparseAssembler, scatter_vector
from ..fem.geometry import CellQuadrature, FacetQuadrature
from ..fem.spaces import TaylorHoodSpace
from ..materials.constitutive import ConstitutiveModel
from ..materials.kernels import kernels_for
from ..mesh.tetmesh import TetMesh
from . import forms
from .boundary import DirichletBC, PressureBC, SpringBC

Inputs = dict[str, np.ndarray]


def fibres_at_points(fibres, mesh: TetMesh, cq: CellQuadrature) -> np.ndarray:
    """Orthonormal (f, s, n) per quadrature point, (nc*nq, 9).

    ``fibres``: None (axes x, y, z), (3, 3) constant rows f, s, n, (nv, 3, 3) vertex fields (interpolated as
    directors, :meth:`~cardiac_nlp.fem.geometry.CellQuadrature.p1_directors_at_points`, and re-orthonormalised),
    (nc, 3, 3) per cell, or (nc, nq, 3, 3) per point.
    """
    nc, nq = cq.dx.shape
    if fibres is None:
        fib = np.broadcast_to(np.eye(3), (nc, nq, 3, 3))
    else:
        fibres = np.asarray(fibres, float)
        if fibres.shape == (3, 3):
            fib = np.broadcast_to(fibres, (nc, nq, 3, 3))
        elif fibres.shape == (mesh.n_vertices, 3, 3) and mesh.n_vertices != nc:
            fib = cq.p1_directors_at_points(fibres)
        elif fibres.shape == (nc, 3, 3):
            fib = np.broadcast_to(fibres[:, None], (nc, nq, 3, 3))
        elif fibres.shape == (nc, nq, 3, 3):
            fib = fibres
        else:
            raise InputError(f"fibre array has shape {fibres.shape}", field="fibres",
                             fix="give (3,3), (n_vertices,3,3), (n_cells,3,3) or (n_cells,n_quad,3,3)")
    fib = np.array(fib, dtype=float).reshape(-1, 3, 3)
    f = fib[:, 0] / np.linalg.norm(fib[:, 0], axis=1)[:, None]
    s = fib[:, 1] - np.einsum("ij,ij->i", fib[:, 1], f)[:, None] * f
    s /= np.linalg.norm(s, axis=1)[:, None]
    n = np.cross(f, s)
    return np.stack([f, s, n], axis=1).reshape(-1, 9)


@dataclass
class _FacetSet:
    key: str
    facet_ids: np.ndarray
    nodes: np.ndarray  # (nf, 6)
    dofs: np.ndarray  # (nf, 18)
    quad: FacetQuadrature


def _det3(F: np.ndarray) -> np.ndarray:
    """det of (n, 3, 3) matrices by the cofactor expansion (vectorised)."""
    return (F[:, 0, 0] * (F[:, 1, 1] * F[:, 2, 2] - F[:, 1, 2] * F[:, 2, 1])
            - F[:, 0, 1] * (F[:, 1, 0] * F[:, 2, 2] - F[:, 1, 2] * F[:, 2, 0])
            + F[:, 0, 2] * (F[:, 1, 0] * F[:, 2, 1] - F[:, 1, 1] * F[:, 2, 0]))


class Linearization:
    """One evaluation of the problem at a state: residual, min J, and the tangent assembled on demand.

    ``residual`` is R on the free dofs, ``R`` on all dofs; ``admissible`` says the state has no inverted
    quadrature point and a finite residual; :meth:`tangent` assembles K_FF (free rows and columns, the fixed
    CSR pattern of the problem) once and keeps it, :meth:`tangent_full` all rows and columns.
    """

    def __init__(self, problem: "MechanicsProblem", w, inputs, R, min_jacobian, A, cof, facet_K):
        self.problem = problem
        self.w = w
        self.inputs = inputs
        self.R = R
        self.min_jacobian = min_jacobian
        self._A, self._cof, self._facet_K = A, cof, facet_K
        self._K = None
        self._residual = None

    @property
    def residual(self) -> np.ndarray:
        if self._residual is None:
            self._residual = self.R[self.problem.free]
        return self._residual

    @property
    def admissible(self) -> bool:
        return self.min_jacobian > 0 and bool(np.all(np.isfinite(self.residual)))

    def tangent(self) -> sp.csr_matrix:
        if self._K is None:
            if self._A is None:
                raise ValueError("this evaluation has no point tangents (evaluate with tangent=True)")
            pb = self.problem
            pb.counters["tangent"] += 1
            self._K = pb._tangent_matrix(pb._tangent_assembler(), self._A, self._cof, self._facet_K)
        return self._K

    def tangent_full(self) -> sp.csr_matrix:
        if self._A is None:
            raise ValueError("this evaluation has no point tangents (evaluate with tangent=True)")
        pb = self.problem
        return pb._tangent_matrix(pb._full_tangent_assembler(), self._A, self._cof, self._facet_K)

    def tangent_action(self, v: np.ndarray) -> np.ndarray:
        """K v on all rows for a state increment ``v`` over all dofs, without assembling K (the directional
        derivative of the residual from the point tangents: dP = A : grad dv + cof dp, d(J - 1) = cof : grad dv,
        plus the facet blocks)."""
        if self._A is None:
            raise ValueError("this evaluation has no point tangents (evaluate with tangent=True)")
        pb = self.problem
        cq = pb.cq
        du, dp = pb.space.split(np.asarray(v, float))
        dF, dpq = cq.deformation_gradient_and_p1(du, dp)
        dF = dF.reshape(-1, 9) - np.eye(3).reshape(9)
        A = self._A.reshape(-1, 9, 9)
        cof = self._cof.reshape(-1, 9)
        dP = np.einsum("nab,nb->na", A, dF) + cof * dpq[:, None]
        dJ = np.einsum("na,na->n", cof, dF)
        n = pb.space.n_dofs
        out = np.zeros(n)
        if not native.residual(out, pb.space.cell_dofs, cq.dN, cq.dx, cq.N1, dP, dJ):
            Re = np.hstack([forms.residual_u(cq.dN, cq.dx, dP.reshape(-1, 3, 3)), forms.residual_p(cq.dx, cq.N1, dJ)])
            out = scatter_vector(pb.space.cell_dofs, Re, n)
        for key, Kf in self._facet_K.items():
            dofs = pb._facet_sets[key].dofs
            if Kf is not None:
                out += scatter_vector(dofs, np.einsum("fab,fb->fa", Kf, v[dofs]), n)
        return out

    def release_point_data(self) -> None:
        """Drop the point tangents (after the matrices needed have been assembled)."""
        self._A = self._cof = None


class MechanicsProblem:
    """Residual, tangent and derivatives of the discrete incompressible mechanics problem."""

    def __init__(self, mesh: TetMesh, model: ConstitutiveModel, fields: Mapping[str, float | np.ndarray], *,
                 fibres=None, dirichlet: Iterable[DirichletBC] = (), pressure: Iterable[PressureBC] = (),
                 springs: Iterable[SpringBC] = (), body_force: Callable | None = None,
                 quadrature_degree: int = 4, pin_pressure: bool = False):
        self.mesh = mesh
        self.model = model
        self.space = TaylorHoodSpace(mesh)
        self.cq = CellQuadrature(mesh, self.space.p2.cell_nodes, quadrature_degree)
        self.kernels = kernels_for(model)
        self.fibres = fibres_at_points(fibres, mesh, self.cq)
        self.dirichlet = list(dirichlet)
        self.pressure = list(pressure)
        self.springs = list(springs)
        self.inputs: Inputs = {}
        for name in model.field_names:
            if name not in fields:
                raise InputError(f"missing value for '{name}'", field=name,
                                 fix=f"give all of {', '.join(model.field_names)}")
            self.inputs[name] = self._field_array(name, fields[name])
        extra = set(fields) - set(model.field_names)
        if extra:
            raise InputError(f"unknown field(s) {sorted(extra)} for {model.key}",
                             fix=f"use {', '.join(model.field_names)}")

        # Dirichlet bookkeeping: later conditions override earlier ones on shared dofs
        sp2 = self.space.p2
        self._bc_dofs: dict[str, np.ndarray] = {}
        self._bc_nodes: dict[str, np.ndarray] = {}
        for bc in self.dirichlet:
            nodes = sp2.nodes_on(bc.marker)
            self._bc_nodes[bc.key] = nodes
            self._bc_dofs[bc.key] = self.space.u_dofs(nodes, bc.components)
            self.inputs[bc.key] = bc.values_at(sp2.node_coords[nodes])
        constrained = [d.ravel() for d in self._bc_dofs.values()]
        self.pinned_pressure_dof = None
        if pin_pressure:
            self.pinned_pressure_dof = self.space.n_u + int(np.argmin(np.linalg.norm(mesh.points, axis=1)))
            constrained.append(np.array([self.pinned_pressure_dof]))
        self.constrained = np.unique(np.concatenate(constrained)) if constrained else np.zeros(0, np.int64)
        self.free_mask = np.ones(self.space.n_dofs, bool)
        self.free_mask[self.constrained] = False
        self.free = np.flatnonzero(self.free_mask)
        self.n_free = self.free.size

        self._facet_sets: dict[str, _FacetSet] = {}
        for bc in self.pressure:
            self._facet_sets[bc.key] = self._facet_set(bc.key, bc.marker)
            self.inputs[bc.key] = np.array([float(bc.value)])
        self._spring_mass = {}
        for bc in self.springs:
            fs = self._facet_set(bc.key, bc.marker)
            self._facet_sets[bc.key] = fs
            self._spring_mass[bc.key] = forms.facet_mass(fs.quad, bc.components)
            self.inputs[bc.key] = np.array([float(bc.stiffness)])
        self.body_force = None
        if body_force is not None:
            b = np.asarray(body_force(self.cq.points.reshape(-1, 3)), float).reshape(self.cq.dx.shape + (3,))
            self.body_force = b

        # the tangent's patterns: one for cells and all boundary-facet blocks (in the order of
        # self._facet_sets), on the free dofs and on all dofs, built on first use
        self._assembler: SparseAssembler | None = None
        self._full_assembler: SparseAssembler | None = None
        self._fields_cache = None
        #: residual evaluations and tangent-matrix assemblies so far
        self.counters = {"residual": 0, "tangent": 0}
        #: hyperelastic tangents with Dirichlet/spring conditions are symmetric; follower pressure breaks it
        self.symmetric_tangent = not self.pressure

    # ------------------------------------------------------------------ setup helpers
    def _field_array(self, name, value) -> np.ndarray:
        v = np.atleast_1d(np.asarray(value, float)).reshape(-1)
        if v.size not in (1, self.mesh.n_vertices):
            raise InputError(f"field '{name}' has {v.size} values", field=name,
                             fix=f"give a constant or one value per vertex ({self.mesh.n_vertices})")
        if not np.all(np.isfinite(v)):
            raise InputError(f"field '{name}' contains NaN or inf", field=name, fix="give finite values")
        return v

    def _facet_set(self, key, marker) -> _FacetSet:
        ids = self.mesh.facets_of(marker)
        tri = self.mesh.facets[ids]
        nodes = self.space.p2.facet_nodes(tri)
        dofs = (3 * nodes[:, :, None] + np.arange(3)).reshape(len(ids), 18)
        return _FacetSet(key, ids, nodes, dofs, FacetQuadrature(self.mesh, nodes, tri, self.cq.degree))

    def with_inputs(self, overrides: Mapping[str, np.ndarray] | None = None) -> Inputs:
        """Current inputs updated with ``overrides`` (validated shapes)."""
        inp = dict(self.inputs)
        for k, v in (overrides or {}).items():
            if k not in inp:
                raise InputError(f"unknown input '{k}'", field=k, fix=f"known inputs: {', '.join(inp)}")
            v = np.asarray(v, float)
            if k in self.model.field_names:
                v = self._field_array(k, v)
            elif v.size == inp[k].size:
                v = v.reshape(inp[k].shape)
            else:
                raise InputError(f"input '{k}' has {v.size} values, expected {inp[k].size}", field=k)
            inp[k] = v
        return inp

    def set_inputs(self, **overrides) -> None:
        self.inputs = self.with_inputs({k.replace("__", ":"): v for k, v in overrides.items()})

    # ------------------------------------------------------------------ state helpers
    def zero_state(self) -> np.ndarray:
        return np.zeros(self.space.n_dofs)

    def apply_dirichlet(self, w: np.ndarray, inputs: Inputs | None = None) -> np.ndarray:
        inputs = inputs or self.inputs
        w = np.array(w, float, copy=True)
        for bc in self.dirichlet:
            w[self._bc_dofs[bc.key]] = inputs[bc.key]
        if self.pinned_pressure_dof is not None:
            w[self.pinned_pressure_dof] = 0.0
        return w

    def bc_dofs(self, key: str) -> np.ndarray:
        return self._bc_dofs[key]

    def bc_nodes(self, key: str) -> np.ndarray:
        return self._bc_nodes[key]

    def fields_at_points(self, inputs: Inputs) -> np.ndarray:
        """Constitutive fields at all points (n_points, k); reused while the field inputs do not change."""
        names = self.model.field_names
        cached = self._fields_cache
        if cached is not None and all(np.array_equal(inputs[n], v) for n, v in zip(names, cached[0])):
            return cached[1]
        nc, nq = self.cq.dx.shape
        cols = []
        for name in names:
            v = inputs[name]
            cols.append(np.full(nc * nq, v[0]) if v.size == 1 else self.cq.p1_at_points(v).reshape(-1))
        m = np.ascontiguousarray(np.column_stack(cols))
        self._fields_cache = ([np.array(inputs[n], float, copy=True) for n in names], m)
        return m

    def _point_state(self, w):
        u, p = self.space.split(w)
        return self.cq.deformation_gradient_and_p1(u, p)

    def deformation_gradient(self, w) -> np.ndarray:
        """F at all quadrature points, (nc, nq, 3, 3)."""
        return self._point_state(w)[0].reshape(self.cq.dx.shape + (3, 3))

    def min_jacobian(self, w) -> float:
        return float(_det3(self._point_state(w)[0]).min())

    # ------------------------------------------------------------------ residual and tangent
    def _facet_positions(self, fs: _FacetSet, w):
        u = self.space.split(w)[0]
        return self.space.p2.node_coords[fs.nodes] + u[fs.nodes]

    def evaluate(self, w, inputs: Inputs | None = None, *, tangent: bool = True) -> "Linearization":
        """Residual (all dofs), min J at the points and -- if ``tangent`` -- the point tangents of state ``w``.

        The tangent matrix itself is assembled on demand (:meth:`Linearization.tangent`), so a Newton line
        search can evaluate trial states once and assemble K only for the accepted one.
        """
        inputs = inputs or self.inputs
        self.counters["residual"] += 1
        F, pq = self._point_state(w)
        m = self.fields_at_points(inputs)
        cq = self.cq
        if tangent:
            P, Jm1, cof, A = self.kernels.tangent(F, pq, self.fibres, m)
        else:
            (P, Jm1, cof), A = self.kernels.stress(F, pq, self.fibres, m), None
        n = self.space.n_dofs
        R = np.zeros(n)
        if not native.residual(R, self.space.cell_dofs, cq.dN, cq.dx, cq.N1, P, Jm1):
            Re = np.hstack([forms.residual_u(cq.dN, cq.dx, P), forms.residual_p(cq.dx, cq.N1, Jm1)])
            R = scatter_vector(self.space.cell_dofs, Re, n)
        if self.body_force is not None:
            nc = cq.dx.shape[0]
            Rb = np.einsum("cq,qa,cqi->cai", cq.dx, cq.N2, self.body_force).reshape(nc, 30)
            R -= scatter_vector(self.space.cell_dofs[:, :30], Rb, n)
        facet_R, facet_K = self._facet_terms(w, inputs, tangent)
        for key, Rf in facet_R.items():
            R += scatter_vector(self._facet_sets[key].dofs, Rf, n)
        min_j = 1.0 + float(Jm1.min()) if Jm1.size else 1.0
        return Linearization(self, w, inputs, R, min_j, A, cof, facet_K)

    def _tangent_matrix(self, assembler: SparseAssembler, A, cof, facet_K) -> sp.csr_matrix:
        cq = self.cq
        data = assembler.new_data()
        if not native.tangent_into(data, assembler.block_positions[0], cq.dN, cq.dx, cq.N1, A, cof):
            assembler.add_block(data, 0, forms.tangent_blocks_numpy(cq.dN, cq.dx, cq.N1, A, cof))
        for k, key in enumerate(self._facet_sets):
            assembler.add_block(data, k + 1, facet_K[key])
        return assembler.csr(data)

    def _tangent_assembler(self) -> SparseAssembler:
        if self._assembler is None:
            blocks = [self.space.cell_dofs] + [fs.dofs for fs in self._facet_sets.values()]
            self._assembler = SparseAssembler(blocks, blocks, (self.space.n_dofs,) * 2, self.free_mask,
                                              self.free_mask)
        return self._assembler

    def release_tangent_patterns(self) -> None:
        """Drop the tangent's assembly patterns (rebuilt by the next tangent): for a caller that assembles
        no tangent for a while, e.g. the full space while IPOPT runs (shear cube N = 3: 0.9 MB per mode)."""
        self._assembler = self._full_assembler = None

    def _full_tangent_assembler(self) -> SparseAssembler:
        if self._full_assembler is None:
            blocks = [self.space.cell_dofs] + [fs.dofs for fs in self._facet_sets.values()]
            self._full_assembler = SparseAssembler(blocks, blocks, (self.space.n_dofs,) * 2)
        return self._full_assembler

    def _facet_terms(self, w, inputs, tangent: bool):
        """Residual (nf, 18) and, if asked, tangent (nf, 18, 18) blocks of pressure and spring facets."""
        Rs, Ks = {}, {}
        for bc in self.pressure:
            fs = self._facet_sets[bc.key]
            Rs[bc.key], Ks[bc.key] = forms.follower_pressure(fs.quad, self._facet_positions(fs, w),
                                                             float(inputs[bc.key][0]), tangent)
        for bc in self.springs:
            fs = self._facet_sets[bc.key]
            Ks[bc.key] = float(inputs[bc.key][0]) * self._spring_mass[bc.key]
            Rs[bc.key] = np.einsum("fab,fb->fa", Ks[bc.key], w[fs.dofs])
        return Rs, Ks

    def residual(self, w, inputs: Inputs | None = None, full: bool = False) -> np.ndarray:
        R = self.evaluate(w, inputs, tangent=False).R
        return R if full else R[self.free]

    def residual_and_tangent(self, w, inputs: Inputs | None = None):
        """(R on free dofs, K = dR/dw restricted to free rows and columns as CSR)."""
        lin = self.evaluate(w, inputs)
        return lin.residual, lin.tangent()

    def tangent_full(self, w, inputs: Inputs | None = None) -> sp.csr_matrix:
        """dR/dw on all rows and columns (for reactions and Dirichlet sensitivities)."""
        return self.evaluate(w, inputs).tangent_full()

    # ------------------------------------------------------------------ reactions
    def reaction(self, w, key: str, inputs: Inputs | None = None) -> np.ndarray:
        """Consistent reaction force (3,) on the nodes of Dirichlet condition ``key`` (mN for kPa, mm).

        It is the sum of the full residual rows of those nodes, i.e. int P_total N dS on the facets at
        equilibrium (thesis eq. 2.16 including the hydrostatic pressure term).
        """
        R = self.residual(w, inputs, full=True)
        nodes = self._bc_nodes[key]
        return R[self.space.u_dofs(nodes)].sum(axis=0)

    def reaction_state_derivative(self, w, key: str, direction: int, inputs: Inputs | None = None,
                                  K_full: sp.csr_matrix | None = None) -> np.ndarray:
        """d reaction[direction] / dw over all dofs."""
        K = K_full if K_full is not None else self.tangent_full(w, inputs)
        rows = self.space.u_dofs(self._bc_nodes[key], (direction,)).ravel()
        e = np.zeros(self.space.n_dofs)
        e[rows] = 1.0
        return K.T @ e

    def reaction_input_derivative(self, w, key: str, direction: int, names, inputs: Inputs | None = None):
        """d reaction[direction] / d inputs (explicit dependence at fixed state)."""
        rows = self.space.u_dofs(self._bc_nodes[key], (direction,)).ravel()
        e = np.zeros(self.space.n_dofs)
        e[rows] = 1.0
        return self.input_vjp(w, e, names, inputs, full_rows=True)

    # ------------------------------------------------------------------ input derivatives
    def input_vjp(self, w, lam: np.ndarray, names: Iterable[str], inputs: Inputs | None = None,
                  full_rows: bool = False) -> dict[str, np.ndarray]:
        """lam^T dR/d(input) for each name; ``lam`` over free dofs (or all dofs with ``full_rows``).

        For ``dirichlet:*`` inputs the result is lam^T dR/dw_D (the residual's dependence through the
        prescribed dofs), so the adjoint formula dJ/dq = dJ/dq|_w - lam^T dR/dq holds for every input.
        """
        inputs = inputs or self.inputs
        names = list(names)
        if full_rows:
            lam_full = np.asarray(lam, float)
        else:
            lam_full = np.zeros(self.space.n_dofs)
            lam_full[self.free] = lam
        out: dict[str, np.ndarray] = {}
        fnames = [n for n in names if n in self.model.field_names]
        if fnames:
            F, pq = self._point_state(w)
            m = self.fields_at_points(inputs)
            dPdm = self.kernels.field_derivatives(F, pq, self.fibres, m)
            cq = self.cq
            nc, nq = cq.dx.shape
            lam_e = lam_full[self.space.cell_dofs[:, :30]].reshape(nc, 10, 3)
            g = np.einsum("cai,cqaj,cqijk,cq->cqk", lam_e, cq.dN, dPdm.reshape(nc, nq, 3, 3, -1), cq.dx,
                          optimize=True)  # (nc, nq, k)
            for name in fnames:
                k = self.model.field_names.index(name)
                if inputs[name].size == 1:
                    out[name] = np.array([g[:, :, k].sum()])
                else:
                    gv = np.einsum("cq,qb->cb", g[:, :, k], cq.N1)
                    out[name] = np.bincount(self.mesh.cells.ravel(), gv.ravel(), self.mesh.n_vertices)
        for name in names:
            if name in out:
                continue
            if name.startswith("pressure:"):
                fs = self._facet_sets[name]
                load = forms.follower_pressure_load(fs.quad, self._facet_positions(fs, w))
                out[name] = np.array([np.sum(load * lam_full[fs.dofs])])
            elif name.startswith("spring:"):
                fs = self._facet_sets[name]
                ue = w[fs.dofs]
                f = np.einsum("fab,fb->fa", self._spring_mass[name], ue)
                out[name] = np.array([np.sum(f * lam_full[fs.dofs])])
            elif name.startswith("dirichlet:"):
                K = self.tangent_full(w, inputs)
                out[name] = (K.T @ lam_full)[self._bc_dofs[name]]
            elif name not in self.model.field_names:
                raise InputError(f"unknown input '{name}'", field=name)
        return out

    def input_jacobian(self, w, name: str, inputs: Inputs | None = None) -> sp.csr_matrix:
        """dR_free / d(input) as a sparse (n_free x n_controls) matrix (forward sensitivities)."""
        inputs = inputs or self.inputs
        if name in self.model.field_names:
            F, pq = self._point_state(w)
            m = self.fields_at_points(inputs)
            k = self.model.field_names.index(name)
            dPdm = self.kernels.field_derivatives(F, pq, self.fibres, m)[..., k:k + 1]
            cq = self.cq
            rows_q = forms.field_rows(cq.dN, cq.dx, dPdm)[..., 0]  # (nc, nq, 30)
            udofs = self.space.cell_dofs[:, :30]
            if inputs[name].size == 1:
                col = scatter_vector(udofs, rows_q.sum(axis=1), self.space.n_dofs)[self.free]
                return sp.csr_matrix(col[:, None])
            blocks = np.einsum("cqa,qb->cab", rows_q, cq.N1)  # (nc, 30, 4)
            asm = SparseAssembler(udofs, self.mesh.cells, (self.space.n_dofs, self.mesh.n_vertices),
                                  self.free_mask, None)
            return asm.matrix(blocks)
        if name.startswith("pressure:") or name.startswith("spring:"):
            fs = self._facet_sets[name]
            if name.startswith("pressure:"):
                load = forms.follower_pressure_load(fs.quad, self._facet_positions(fs, w))
            else:
                load = np.einsum("fab,fb->fa", self._spring_mass[name], w[fs.dofs])
            col = scatter_vector(fs.dofs, load, self.space.n_dofs)[self.free]
            return sp.csr_matrix(col[:, None])
        raise InputError(f"no Jacobian for input '{name}'", field=name)

    # ------------------------------------------------------------------ energies
    def strain_energy(self, w, inputs: Inputs | None = None) -> float:
        inputs = inputs or self.inputs
        F, pq = self._point_state(w)
        psi = self.kernels.energy(F, pq, self.fibres, self.fields_at_points(inputs))
        return float(np.sum(psi * self.cq.dx.ravel()))
