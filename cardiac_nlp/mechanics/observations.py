"""Differentiable observation operators on a mechanics state w = [u, p] (thesis §3.2.6, Paper III eq. 4.5).

* :class:`CavityVolume` -- cavity volume by the surface integral of thesis eq. 3.13,

      V(u) = -1/3 int_endo (X + u - x_0) . cof(F) N dS,

  evaluated exactly on the P2 facet parametrisation: cof(F) N dS = x_,1 x x_,2 dxi on the reference triangle
  (as in :func:`~cardiac_nlp.mechanics.forms.follower_pressure`).  The integrand is a polynomial of degree 4,
  integrated exactly by the degree-4 triangle rule.  The endocardial facets are oriented out of the tissue,
  i.e. *into* the cavity, hence the minus sign.  The formula needs the cavity to be closed by the base plane
  and (x - x_0) . N_base = 0 there: x_0 is a point of the base plane (default: the area centroid of the
  ``base`` facets, or the origin), and the base must not move normal to its plane (u_z = 0 on the base).  At
  u = 0 it equals the volume of the polyhedral cavity exactly (P2 geometry is affine per cell).
  Units mm^3 (1 mL = 1000 mm^3).

* :class:`RegionalStrain` -- segment averages (thesis eq. 3.11-3.12)

      eps_{k,j} = 1/|Omega_j| int_{Omega_j} e_k . Grad u e_k dX                    (kind="grad_u"), or
      d_{k,j}   = 1/|Omega_j| int_{Omega_j} e_k . (F F_0^{-1}) e_k dX              (kind="deformation", eq. 4.5),
      E_{k,j}   = 1/|Omega_j| int_{Omega_j} e_k . E e_k dX,  E = (F^T F - I)/2     (kind="green"),

  for segments j (e.g. the 17 AHA segments) and directions k in (c, r, l).  The first two are affine in u, so
  the Jacobian is one constant sparse matrix (n_obs x n_dofs) built once; values are ``B @ w + offset``.  The
  Green-Lagrange variant (invariant under finite rigid rotations, unlike the linearised eq. 3.11) has the
  state-dependent Jacobian (F e_k)_i (e_k . Grad N_a) on the same sparsity pattern.  Eq. 4.5
  writes diag_crl of the segment-averaged tensor; with direction fields that vary inside a segment we project
  pointwise and then average (identical when e_k is constant on the segment).  Integrals are over the
  reference configuration.

* :class:`RelativeDeformation` -- eq. 4.5 with *both* states variable: the segment averages of
  e_k . F F_0^{-1} e_k where F_0 is the deformation gradient of a second state w_0 (the simulated image
  configuration) rather than a constant.  Nonlinear in w_0; :meth:`RelativeDeformation.jacobians` gives the
  exact sparse Jacobians with respect to both states.

* :func:`stack_observations` -- concatenate several observations into one vector and one sparse Jacobian.

* :func:`lv_boundary_conditions` -- the thesis's LV conditions (eq. 3.3 / 4.4): u_z = 0 on the base
  (longitudinal, for a base plane normal to z), linear springs k on the base in x and y, blood pressure on the
  endocardium.

None of the observations depends explicitly on the problem inputs (materials, pressure, ...): their input
derivatives are zero and the total derivative follows from the state Jacobian and the adjoint.
"""
from __future__ import annotations

from typing import Iterable, Sequence

import numpy as np
import scipy.sparse as sp

from ..errors import InputError
from ..fem.basis import p2_gradients, p2_values
from ..fem.geometry import CellQuadrature
from ..fem.quadrature import tri_rule
from ..fem.spaces import TaylorHoodSpace
from .boundary import DirichletBC, PressureBC, SpringBC

DIRECTION_NAMES = ("c", "r", "l")


def _space_of(obj) -> TaylorHoodSpace:
    if isinstance(obj, TaylorHoodSpace):
        return obj
    if hasattr(obj, "space") and isinstance(obj.space, TaylorHoodSpace):
        return obj.space
    if hasattr(obj, "cells") and hasattr(obj, "points"):
        return TaylorHoodSpace(obj)
    raise InputError("observations need a MechanicsProblem, a TaylorHoodSpace or a TetMesh", field="problem")


class CavityVolume:
    """Cavity volume V(w) (mm^3) of thesis eq. 3.13 and its exact derivative dV/dw."""

    n_obs = 1

    def __init__(self, problem, marker="endo", base_point=None, base_marker="base"):
        self.space = sp_ = _space_of(problem)
        mesh = sp_.mesh
        self.marker = marker
        ids = mesh.facets_of(marker)
        self.nodes = sp_.p2.facet_nodes(mesh.facets[ids])  # (nf, 6)
        self.dofs = (3 * self.nodes[:, :, None] + np.arange(3)).reshape(len(ids), 18)
        self.X = sp_.p2.node_coords[self.nodes]  # (nf, 6, 3)
        xi, w = tri_rule(4)
        self.w = w
        self.N = p2_values(xi)  # (nq, 6)
        self.dN = p2_gradients(xi)  # (nq, 6, 2)
        if base_point is None:
            if isinstance(base_marker, str) and base_marker in mesh.facet_names:
                tri = mesh.points[mesh.facets[mesh.facets_of(base_marker)]]
                area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
                base_point = (tri.mean(axis=1) * area[:, None]).sum(axis=0) / area.sum()
            else:
                base_point = np.zeros(3)
        self.base_point = np.asarray(base_point, float).reshape(3)
        self.labels = [f"volume:{marker}"]

    def _positions(self, w):
        u = np.asarray(w)[: self.space.n_u].reshape(-1, 3)
        return self.X + u[self.nodes] - self.base_point

    def value(self, w) -> float:
        x = self._positions(w)
        xq = np.einsum("qa,fak->fqk", self.N, x)
        x1 = np.einsum("qa,fak->fqk", self.dN[:, :, 0], x)
        x2 = np.einsum("qa,fak->fqk", self.dN[:, :, 1], x)
        return float(-np.einsum("q,fqk,fqk->", self.w, xq, np.cross(x1, x2)) / 3.0)

    def gradient(self, w) -> np.ndarray:
        """dV/dw over all dofs (dense, zero on the pressure dofs)."""
        x = self._positions(w)
        xq = np.einsum("qa,fak->fqk", self.N, x)
        x1 = np.einsum("qa,fak->fqk", self.dN[:, :, 0], x)
        x2 = np.einsum("qa,fak->fqk", self.dN[:, :, 1], x)
        # d[x . (x1 x x2)] / dx_b = N_b (x1 x x2) + dN_b,1 (x2 x x) + dN_b,2 (x x x1)
        g = (np.einsum("q,qb,fqk->fbk", self.w, self.N, np.cross(x1, x2))
             + np.einsum("q,qb,fqk->fbk", self.w, self.dN[:, :, 0], np.cross(x2, xq))
             + np.einsum("q,qb,fqk->fbk", self.w, self.dN[:, :, 1], np.cross(xq, x1)))
        return -np.bincount(self.dofs.ravel(), g.reshape(-1), self.space.n_dofs) / 3.0

    def hessian_blocks(self, w) -> np.ndarray:
        """d2V/dx_b,i dx_c,k per endocardial facet, (nf, 18, 18) over :attr:`dofs` (the integrand is the
        triple product [x, x_,1, x_,2], so each entry is linear in the positions)."""
        x = self._positions(w)
        xq = np.einsum("qa,fak->fqk", self.N, x)
        x1 = np.einsum("qa,fak->fqk", self.dN[:, :, 0], x)
        x2 = np.einsum("qa,fak->fqk", self.dN[:, :, 1], x)
        N, d1, d2 = self.N, self.dN[:, :, 0], self.dN[:, :, 1]

        def pair(a, b):  # a_b b_c - b_b a_c per point
            return np.einsum("qb,qc->qbc", a, b) - np.einsum("qb,qc->qbc", b, a)

        eps = np.zeros((3, 3, 3))
        for i, k, j in ((0, 1, 2), (1, 2, 0), (2, 0, 1)):
            eps[i, k, j], eps[k, i, j] = 1.0, -1.0
        H = (np.einsum("q,qbc,ikn,fqn->fbick", self.w, pair(N, d1), eps, x2, optimize=True)
             - np.einsum("q,qbc,ikn,fqn->fbick", self.w, pair(N, d2), eps, x1, optimize=True)
             + np.einsum("q,qbc,ikn,fqn->fbick", self.w, pair(d1, d2), eps, xq, optimize=True))
        return -H.reshape(-1, 18, 18) / 3.0

    def values(self, w) -> np.ndarray:
        return np.array([self.value(w)])

    def jacobian(self, w) -> sp.csr_matrix:
        return sp.csr_matrix(self.gradient(w)[None, :])

    def evaluate(self, w):
        """(value in mm^3, gradient (n_dofs,))."""
        return self.value(w), self.gradient(w)

    def value_ml(self, w) -> float:
        return self.value(w) / 1000.0

    def input_derivative(self, w, names: Iterable[str]) -> dict:
        return {n: 0.0 for n in names}


def _directions_at_points(directions, mesh, cq: CellQuadrature) -> np.ndarray:
    """Unit direction rows (nc, nq, 3, 3) from (3,3), (nv,3,3) (interpolated as directors), (nc,3,3) or (nc,nq,3,3)
    arrays."""
    d = np.asarray(directions, float)
    nc, nq = cq.dx.shape
    if d.shape == (3, 3):
        d = np.broadcast_to(d, (nc, nq, 3, 3))
    elif d.shape == (mesh.n_vertices, 3, 3) and mesh.n_vertices != nc:
        d = cq.p1_directors_at_points(d)
    elif d.shape == (nc, 3, 3):
        d = np.broadcast_to(d[:, None], (nc, nq, 3, 3))
    elif d.shape != (nc, nq, 3, 3):
        raise InputError(f"direction array has shape {d.shape}", field="directions",
                         fix="give (n_vertices,3,3), (n_cells,3,3) or (n_cells,n_quad,3,3) rows (c, r, l)")
    n = np.linalg.norm(d, axis=-1, keepdims=True)
    if np.any(n == 0):
        raise InputError("zero direction vector", field="directions", fix="give unit direction fields")
    return d / n


def _tensor_at_points(T, mesh, cq: CellQuadrature) -> np.ndarray:
    T = np.asarray(T, float)
    nc, nq = cq.dx.shape
    if T.shape == (3, 3):
        return np.broadcast_to(T, (nc, nq, 3, 3))
    if T.shape == (mesh.n_vertices, 3, 3) and mesh.n_vertices != nc:
        return cq.p1_at_points(T)
    if T.shape == (nc, 3, 3):
        return np.broadcast_to(T[:, None], (nc, nq, 3, 3))
    if T.shape == (nc, nq, 3, 3):
        return T
    raise InputError(f"reference deformation gradient has shape {T.shape}", field="F0",
                     fix="give (3,3), (n_vertices,3,3), (n_cells,3,3) or (n_cells,n_quad,3,3)")


class RegionalStrain:
    """Segment-averaged strains along local directions; affine in w, constant sparse Jacobian.

    Parameters: ``segments`` (nc,) integer label per cell; ``directions`` rows (c, r, l) per vertex, per cell,
    per point or constant; ``kind`` "grad_u" (eq. 3.11, e_k . Grad u e_k) or "deformation" (eq. 4.5,
    e_k . F F0^{-1} e_k); ``F0`` optional reference deformation gradient (3,3)/(nv,3,3)/(nc,3,3)/(nc,nq,3,3)
    (kind "deformation" only); ``segment_ids`` the segments to observe (default: all labels > 0 present,
    sorted; e.g. ``range(1, 17)`` drops the apex as in Paper III); ``direction_names`` which rows to use.
    Observations are ordered segment-major: index = i_segment * n_directions + k.
    """

    def __init__(self, problem, segments, directions, *, kind: str = "grad_u", F0=None,
                 segment_ids: Sequence[int] | None = None, direction_names: Sequence[str] = DIRECTION_NAMES,
                 quadrature_degree: int | None = None):
        if kind not in ("grad_u", "deformation", "green"):
            raise InputError(f"unknown strain kind '{kind}'", field="kind",
                             fix="use 'grad_u', 'deformation' or 'green'")
        if F0 is not None and kind != "deformation":
            raise InputError("F0 is only used with kind='deformation'", field="F0")
        self.space = space = _space_of(problem)
        mesh = space.mesh
        cq = getattr(problem, "cq", None)
        if cq is None or (quadrature_degree is not None and cq.degree != quadrature_degree):
            cq = CellQuadrature(mesh, space.p2.cell_nodes, quadrature_degree or 2)
        self.cq = cq
        segments = np.asarray(segments, dtype=np.int64).reshape(-1)
        if segments.shape[0] != mesh.n_cells:
            raise InputError(f"{segments.shape[0]} segment labels for {mesh.n_cells} cells", field="segments",
                             fix="give one label per cell (aha_segments(mesh))")
        if segment_ids is None:
            segment_ids = sorted(int(s) for s in np.unique(segments) if s > 0)
        self.segment_ids = [int(s) for s in segment_ids]
        self.kind = kind
        idx = {n: i for i, n in enumerate(DIRECTION_NAMES)}
        bad = [d for d in direction_names if d not in idx]
        if bad:
            raise InputError(f"unknown direction(s) {bad}", field="direction_names", fix="use c, r, l")
        self.direction_names = tuple(direction_names)
        rows_k = [idx[d] for d in self.direction_names]
        nd = len(rows_k)
        E = _directions_at_points(directions, mesh, cq)[:, :, rows_k, :]  # (nc, nq, nd, 3)
        if kind == "deformation" and F0 is not None:
            F0inv = np.linalg.inv(_tensor_at_points(F0, mesh, cq))
            G = np.einsum("cqij,cqkj->cqki", F0inv, E)  # g_k = F0^{-1} e_k
        else:
            G = E
        nc, nq = cq.dx.shape
        lookup = np.full(max(int(segments.max()), max(self.segment_ids)) + 1, -1)
        lookup[self.segment_ids] = np.arange(len(self.segment_ids))
        seg_row = np.where(segments >= 0, lookup[np.maximum(segments, 0)], -1)
        keep = seg_row >= 0
        vol = np.bincount(seg_row[keep], cq.dx[keep].sum(axis=1), len(self.segment_ids))
        empty = [s for s, v in zip(self.segment_ids, vol) if v <= 0]
        if empty:
            raise InputError(f"segment(s) {empty} contain no cells", field="segments",
                             fix="observe only labelled segments (segment_ids=...)")
        self.segment_volumes = vol
        # local rows: L[c, k, a, i] = sum_q dx e_k,i (dN_a . g_k)
        L = np.einsum("cq,cqki,cqaj,cqkj->ckai", cq.dx, E, cq.dN, G, optimize=True)[keep]
        scale = 1.0 / vol[seg_row[keep]]
        udofs = space.cell_dofs[keep, :30]  # (nk, 30) node-major 3a + i
        rows = (seg_row[keep][:, None] * nd + np.arange(nd)[None, :])  # (nk, nd)
        R = np.broadcast_to(rows[:, :, None], (len(rows), nd, 30))
        C = np.broadcast_to(udofs[:, None, :], (len(rows), nd, 30))
        V = L.reshape(len(rows), nd, 30) * scale[:, None, None]
        self.n_obs = len(self.segment_ids) * nd
        self.B = sp.csr_matrix((V.ravel(), (R.ravel(), C.ravel())), shape=(self.n_obs, space.n_dofs))
        self.B.sum_duplicates()
        self._keep, self._rows, self._cols, self._scale, self._E = keep, R, C, scale, E
        if kind == "deformation":
            off = np.einsum("cq,cqki,cqki->ck", cq.dx, E, G)[keep] * scale[:, None]  # e_k . F0^{-1} e_k
            self.offset = np.zeros((len(self.segment_ids), nd))
            np.add.at(self.offset, seg_row[keep], off)
            self.offset = self.offset.ravel()
        else:
            self.offset = np.zeros(self.n_obs)
        self.labels = [f"strain:{s}:{d}" for s in self.segment_ids for d in self.direction_names]

    def _green_parts(self, w):
        u = np.asarray(w, float)[: self.space.n_u].reshape(-1, 3)
        cq = self.cq
        k = self._keep
        H = np.einsum("cai,cqaj->cqij", u[cq.cell_nodes[k]], cq.dN[k], optimize=True)  # Grad u
        E = self._E[k]
        He = np.einsum("cqij,cqkj->cqki", H, E)  # (Grad u) e_k
        return H, E, He

    def values(self, w) -> np.ndarray:
        """(n_obs,) segment-major observations."""
        if self.kind != "green":
            return self.B @ np.asarray(w, float) + self.offset
        _, E, He = self._green_parts(w)
        dx = self.cq.dx[self._keep]
        loc = np.einsum("cq,cqki,cqki->ck", dx, E, He) + 0.5 * np.einsum("cq,cqki,cqki->ck", dx, He, He)
        out = np.zeros(self.n_obs)
        np.add.at(out, self._rows[:, :, 0].ravel(), (loc * self._scale[:, None]).ravel())
        return out

    def table(self, w) -> np.ndarray:
        """Observations as (n_segments, n_directions)."""
        return self.values(w).reshape(len(self.segment_ids), len(self.direction_names))

    def jacobian(self, w=None) -> sp.csr_matrix:
        """d(values)/dw, (n_obs, n_dofs) sparse; independent of w except for kind="green"."""
        if self.kind != "green":
            return self.B
        if w is None:
            raise InputError("the Green-strain Jacobian depends on the state", field="w", fix="pass w")
        _, E, He = self._green_parts(w)
        cq = self.cq
        k = self._keep
        Fe = E + He  # F e_k
        L = np.einsum("cq,cqki,cqaj,cqkj->ckai", cq.dx[k], Fe, cq.dN[k], E, optimize=True)
        V = L.reshape(len(L), -1, 30) * self._scale[:, None, None]
        J = sp.csr_matrix((V.ravel(), (self._rows.ravel(), self._cols.ravel())), shape=self.B.shape)
        J.sum_duplicates()
        return J

    def evaluate(self, w):
        return self.values(w), self.jacobian(w)

    def input_derivative(self, w, names: Iterable[str]) -> dict:
        return {n: 0.0 for n in names}


class RelativeDeformation:
    """Segment averages d_{k,j} = 1/|Omega_j| int_{Omega_j} e_k . F F_0^{-1} e_k dX of two states (eq. 4.5).

    F = I + Grad u(w) and F_0 = I + Grad u(w_0) on the same reference; the directions e_k live in the
    configuration of w_0 (the image, for Paper III's strains measured from the first image).  With
    g_k = F_0^{-1} e_k and h_k = F_0^{-T} F^T e_k the variations are

        d(e_k . F g_k)/du   = e_k . Grad(du) g_k,
        d(e_k . F g_k)/du_0 = -h_k . Grad(du_0) g_k,

    both on the sparsity pattern of :class:`RegionalStrain` (segment rows x displacement dofs of the cells).
    Parameters as for :class:`RegionalStrain` (``segments``, ``directions``, ``segment_ids``,
    ``direction_names``); observations are segment-major.
    """

    def __init__(self, problem, segments, directions, *, segment_ids: Sequence[int] | None = None,
                 direction_names: Sequence[str] = DIRECTION_NAMES, quadrature_degree: int | None = None):
        self._layout = layout = RegionalStrain(problem, segments, directions, kind="deformation",
                                               segment_ids=segment_ids, direction_names=direction_names,
                                               quadrature_degree=quadrature_degree)
        self.space = layout.space
        self.cq = layout.cq
        self.segment_ids = layout.segment_ids
        self.direction_names = layout.direction_names
        self.segment_volumes = layout.segment_volumes
        self.n_obs = layout.n_obs
        self.labels = layout.labels

    def _gradients(self, w):
        L = self._layout
        u = np.asarray(w, float)[: self.space.n_u].reshape(-1, 3)
        k = L._keep
        return np.einsum("cai,cqaj->cqij", u[self.cq.cell_nodes[k]], self.cq.dN[k], optimize=True)

    def _parts(self, w0, w):
        H0 = self._gradients(w0)
        H = self._gradients(w)
        eye = np.eye(3)
        G = np.linalg.inv(H0 + eye)  # F_0^{-1}
        E = self._layout._E[self._layout._keep]  # (nk, nq, nd, 3)
        g = np.einsum("cqij,cqkj->cqki", G, E)  # F_0^{-1} e_k
        Fg = g + np.einsum("cqij,cqkj->cqki", H, g)  # F F_0^{-1} e_k
        return E, g, Fg, H, G

    def _scatter(self, local):
        """Sum (nk, nd) cell integrals into segment-major observations (divided by segment volumes)."""
        L = self._layout
        out = np.zeros(self.n_obs)
        np.add.at(out, L._rows[:, :, 0].ravel(), (local * L._scale[:, None]).ravel())
        return out

    def values(self, w0, w) -> np.ndarray:
        """(n_obs,) segment-major d_{k,j}; equal to 1 when w = w0."""
        E, _, Fg, _, _ = self._parts(w0, w)
        dx = self.cq.dx[self._layout._keep]
        return self._scatter(np.einsum("cq,cqki,cqki->ck", dx, E, Fg))

    def table(self, w0, w) -> np.ndarray:
        return self.values(w0, w).reshape(len(self.segment_ids), len(self.direction_names))

    def _matrix(self, left, g):
        L = self._layout
        dN = self.cq.dN[L._keep]
        dx = self.cq.dx[L._keep]
        loc = np.einsum("cq,cqki,cqaj,cqkj->ckai", dx, left, dN, g, optimize=True)
        V = loc.reshape(len(loc), -1, 30) * L._scale[:, None, None]
        J = sp.csr_matrix((V.ravel(), (L._rows.ravel(), L._cols.ravel())), shape=L.B.shape)
        J.sum_duplicates()
        return J

    def jacobians(self, w0, w) -> tuple[sp.csr_matrix, sp.csr_matrix]:
        """(d values / d w_0, d values / d w), each (n_obs, n_dofs) sparse, zero on pressure dofs."""
        E, g, Fg, H, G = self._parts(w0, w)
        # h_k = F_0^{-T} F^T e_k = G^T (e_k + H^T e_k)
        FtE = E + np.einsum("cqji,cqkj->cqki", H, E)
        h = np.einsum("cqji,cqkj->cqki", G, FtE)
        return -self._matrix(h, g), self._matrix(E, g)

    def input_derivative(self, w, names: Iterable[str]) -> dict:
        return {n: 0.0 for n in names}


def stack_observations(observations, w) -> tuple[np.ndarray, sp.csr_matrix, list[str]]:
    """Values (n,), sparse Jacobian (n, n_dofs) and labels of several observations at state w."""
    vals, jacs, labels = [], [], []
    for ob in observations:
        vals.append(np.atleast_1d(ob.values(w)))
        jacs.append(ob.jacobian(w))
        labels.extend(ob.labels)
    return np.concatenate(vals), sp.vstack(jacs, format="csr"), labels


def lv_boundary_conditions(*, spring: float = 1.0, pressure: float = 0.0, base="base", endo="endo",
                           longitudinal: int = 2, fix_base_fully: bool = False) -> dict:
    """Keyword arguments ``dirichlet``, ``pressure``, ``springs`` for MechanicsProblem (thesis eq. 3.3/4.4).

    u_{longitudinal} = 0 on ``base`` (input ``dirichlet:base``), a spring of stiffness ``spring`` (kPa/mm, input
    ``spring:base``) on the other two components of the base, and the endocardial blood pressure (kPa, input
    ``pressure:endo``).  ``fix_base_fully`` clamps all components instead (no springs; Land et al. 2015).
    The base plane must be normal to the chosen axis (see :func:`~cardiac_nlp.geometry.aha.align_to_base`).
    """
    if fix_base_fully:
        return {"dirichlet": [DirichletBC(base, (0, 1, 2), 0.0, name="base")],
                "pressure": [PressureBC(endo, pressure, name="endo")], "springs": []}
    others = tuple(c for c in (0, 1, 2) if c != longitudinal)
    return {"dirichlet": [DirichletBC(base, (longitudinal,), 0.0, name="base")],
            "pressure": [PressureBC(endo, pressure, name="endo")],
            "springs": [SpringBC(base, spring, others, name="base")]}
