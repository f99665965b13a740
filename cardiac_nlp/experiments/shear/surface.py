"""Shear force as the surface integral of dpsi/dF over the moving plate (thesis eq. 2.16, no pressure term).

For mode (i, j) the top face is X_i = L with outward normal N = e_i and the force is

    t(w, m) = int_top (dpsi/dF(F) N) . e_j dS,      F = I + Grad u,

evaluated with the deformation gradient of the cell adjacent to each top facet at the facet quadrature points
(the P2 displacement is only C0, so F is taken from the inside).  Unlike the consistent reaction
(``force="reaction"`` of :class:`~cardiac_nlp.experiments.shear.FEShearModel`) it omits the hydrostatic term
p cof(F) N, as the thesis's eq. 2.16 does; for a homogeneous shear both agree because cof(F)_{ji} = 0.

:func:`surface_force_and_partials` returns t, dt/dw over all dofs and the explicit dt/dm at fixed state, the
three things the adjoint of :meth:`FEShearModel.forces` needs.  The facet geometry of each problem is built
once and cached (weakly) per :class:`~cardiac_nlp.mechanics.problem.MechanicsProblem`.
"""
from __future__ import annotations

import weakref

import numpy as np

from ...fem.basis import p2_gradients
from ...fem.quadrature import tri_rule
from ...mesh.tetmesh import TET_FACES

_CACHE: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()


class TopSurface:
    """Quadrature on the facets of ``marker`` with the adjacent cells' P2 gradients at the facet points."""

    def __init__(self, pb, marker: str, degree: int = 4):
        mesh = pb.mesh
        ids = mesh.facets_of(marker)
        tri = mesh.facets[ids]
        faces = np.sort(mesh.cells[:, TET_FACES].reshape(-1, 3), axis=1)
        lookup = {tuple(f): k // 4 for k, f in enumerate(map(tuple, faces))}
        cells = np.array([lookup[tuple(sorted(t))] for t in tri])
        xi, w = tri_rule(degree)
        P = mesh.points[tri]  # (nf, 3, 3)
        t1, t2 = P[:, 1] - P[:, 0], P[:, 2] - P[:, 0]
        an = np.cross(t1, t2)
        X = P[:, None, 0] + xi[None, :, 0, None] * t1[:, None] + xi[None, :, 1, None] * t2[:, None]  # (nf, nq, 3)
        Pc = mesh.points[mesh.cells[cells]]  # (nf, 4, 3)
        Jc = np.transpose(Pc[:, 1:, :] - Pc[:, :1, :], (0, 2, 1))
        invJ = np.linalg.inv(Jc)
        ref = np.einsum("fij,fqj->fqi", invJ, X - Pc[:, None, 0])  # cell reference coordinates
        nf, nq = ref.shape[:2]
        dref = p2_gradients(ref.reshape(-1, 3)).reshape(nf, nq, 10, 3)
        self.dN = np.einsum("fqaj,fjk->fqak", dref, invJ)  # physical gradients (nf, nq, 10, 3)
        self.dA = w[None, :] * np.linalg.norm(an, axis=1)[:, None]  # (nf, nq), sums to the face area
        self.normal = an / np.linalg.norm(an, axis=1)[:, None]  # outward (facets are oriented)
        nodes = pb.space.p2.cell_nodes[cells]
        self.udofs = (3 * nodes[:, :, None] + np.arange(3)).reshape(nf, 30)
        self.cells = cells
        fib = np.asarray(pb.fibres)
        if not np.allclose(fib, fib[0]):
            raise NotImplementedError("surface force with spatially varying fibres")
        self.fibres = fib[0]
        self.n_points = nf * nq
        self.area = float(self.dA.sum())

    def deformation_gradient(self, w) -> np.ndarray:
        u = w[self.udofs].reshape(-1, 10, 3)
        return np.einsum("fai,fqaj->fqij", u, self.dN).reshape(-1, 3, 3) + np.eye(3)


def top_surface(pb, degree: int = 4) -> TopSurface:
    """The cached :class:`TopSurface` of the problem's ``top`` Dirichlet condition."""
    surf = _CACHE.get(pb)
    if surf is None:
        top = next(bc for bc in pb.dirichlet if bc.name == "top")
        surf = TopSurface(pb, top.marker, degree)
        _CACHE[pb] = surf
    return surf


def surface_force_and_partials(pb, w, j: int, jacobian: bool, names, degree: int = 4):
    """(t, dt/dw over all dofs or None, {name: dt/dm_name (1,)} or None) at state ``w`` (see module doc)."""
    surf = top_surface(pb, degree)
    n = surf.n_points
    F = surf.deformation_gradient(w)
    p0 = np.zeros(n)
    fib = np.tile(surf.fibres, (n, 1))
    field_names = list(pb.model.field_names)
    M = np.tile([float(pb.inputs[name][0]) for name in field_names], (n, 1))  # constant parameters
    nq = surf.dA.shape[1]
    wN = (surf.dA[:, :, None] * surf.normal[:, None, :]).reshape(n, 3)  # dA N per point
    k = pb.kernels
    if not jacobian:
        P, _, _ = k.stress(F, p0, fib, M)
        return float(np.einsum("nK,nK->", P[:, j, :], wN)), None, None
    P, _, _, A = k.tangent(F, p0, fib, M)  # with p = 0, P = dpsi/dF and A = d2psi/dF2
    t = float(np.einsum("nK,nK->", P[:, j, :], wN))
    # dt/du_{a,k} = sum_points dA N_K A[j, K, k, L] dN_{a, L}
    G = np.einsum("nK,nKkL->nkL", wN, A[:, j]).reshape(-1, nq, 3, 3)
    local = np.einsum("fqkL,fqaL->fak", G, surf.dN).reshape(-1, 30)
    dt_dw = np.bincount(surf.udofs.ravel(), local.ravel(), minlength=pb.space.n_dofs)
    dPdm = k.field_derivatives(F, p0, fib, M)  # (n, 3, 3, k)
    dm = np.einsum("nK,nKk->k", wN, dPdm[:, j])
    explicit = {name: np.array([dm[field_names.index(name)]]) for name in names}
    return t, dt_dw, explicit


# ----------------------------------------------------------------------------------------------------------
# Consistent reaction restricted to the cells that touch the moving plate
# ----------------------------------------------------------------------------------------------------------

class _PlateCells:
    """The cells with a dof of the reaction row set ``e`` (the cells touching the moving plate)."""

    def __init__(self, pb, e: np.ndarray):
        cd = pb.space.cell_dofs
        cells = np.flatnonzero((e[cd] != 0).any(axis=1))
        nc, nq = pb.cq.dx.shape
        self.e = e.copy()
        self.cells = cells
        self.dofs = cd[cells]  # (nt, 34)
        self.e_u = e[self.dofs[:, :30]].reshape(-1, 10, 3)
        self.dN = pb.cq.dN[cells]
        self.dx = pb.cq.dx[cells]
        self.N1 = pb.cq.N1
        self.fibres = pb.fibres.reshape(nc, nq, 9)[cells].reshape(-1, 9)
        self.vertices = pb.mesh.cells[cells]


_PLATES: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()


def reaction_force_and_partials(pb, w, e, j: int, jacobian: bool, names):
    """Consistent reaction e . R_full(w) (thesis eq. 2.16 *with* the pressure term), d/dw and explicit d/dm.

    The same numbers as ``e @ pb.residual(w, full=True)``, ``pb.tangent_full(w).T @ e`` and
    ``pb.input_vjp(w, e, names, full_rows=True)``, assembled over the cells touching the plate only (about
    1/N of the cube), which keeps the adjoint gradient cheap relative to a Newton iteration on fine cubes.
    """
    from ...mechanics import forms
    pc = _PLATES.get(pb)
    if pc is None or not np.array_equal(pc.e, e):
        pc = _PlateCells(pb, e)
        _PLATES[pb] = pc
    nt = pc.cells.size
    nq = pc.dx.shape[1]
    u, p = pb.space.split(w)
    ue = u[pb.space.p2.cell_nodes[pc.cells]]  # (nt, 10, 3)
    F = (np.einsum("cai,cqaj->cqij", ue, pc.dN) + np.eye(3)).reshape(-1, 3, 3)
    pq = np.einsum("qa,ca->cq", pc.N1, p[pc.vertices]).reshape(-1)
    field_names = list(pb.model.field_names)
    M = np.tile([float(pb.inputs[name][0]) for name in field_names], (nt * nq, 1))
    k = pb.kernels
    if not jacobian:
        P, _, _ = k.stress(F, pq, pc.fibres, M)
        Re = forms.residual_u(pc.dN, pc.dx, P).reshape(nt, 10, 3)
        return float(np.sum(Re * pc.e_u)), None, None
    P, _, cof, A = k.tangent(F, pq, pc.fibres, M)
    Re = forms.residual_u(pc.dN, pc.dx, P).reshape(nt, 10, 3)
    t = float(np.sum(Re * pc.e_u))
    Ke = forms.tangent_blocks(pc.dN, pc.dx, pc.N1, A, cof)  # (nt, 34, 34)
    local = np.einsum("ca,cab->cb", pc.e_u.reshape(nt, 30), Ke[:, :30, :])
    dt_dw = np.bincount(pc.dofs.ravel(), local.ravel(), minlength=pb.space.n_dofs)
    dPdm = k.field_derivatives(F, pq, pc.fibres, M).reshape(nt, nq, 3, 3, -1)
    g = np.einsum("cai,cqaj,cqijk,cq->k", pc.e_u, pc.dN, dPdm, pc.dx, optimize=True)
    explicit = {name: np.array([g[field_names.index(name)]]) for name in names}
    return t, dt_dw, explicit
