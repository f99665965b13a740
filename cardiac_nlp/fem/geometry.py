"""Geometry of cells and facets evaluated at quadrature points (precomputed once per mesh).

:class:`CellQuadrature` holds, for every cell and quadrature point, the weights times |det J|, the physical
gradients of the P2 basis (nc, nq, 10, 3), P1 and P2 basis values and the physical point coordinates.
:class:`FacetQuadrature` holds, for a set of boundary triangles, the reference P2 basis values and their
parametric derivatives, and the reference-configuration area elements and normals.
"""
from __future__ import annotations

import numpy as np

from ..mesh.tetmesh import TetMesh
from . import native
from .basis import p1_values, p2_gradients, p2_values
from .quadrature import tet_rule, tri_rule


#: vertex rows of a cell whose cosine is below minus this are the same director of opposite signs (more than 154
#: degrees apart: their plain average is at most 0.22 long where they balance, of arbitrary direction); rows
#: nearer each other are a turning field -- the 120 degree helix across one cell of a one-layer ventricle mesh --
#: and are interpolated as they are
DIRECTOR_FLIP_COSINE = 0.9


class CellQuadrature:
    def __init__(self, mesh: TetMesh, cell_nodes: np.ndarray, degree: int = 4):
        xi, w = tet_rule(degree)
        self.degree = degree
        self.xi = xi
        self.nq = len(w)
        P = mesh.points[mesh.cells]  # (nc, 4, 3)
        Jc = np.transpose(P[:, 1:, :] - P[:, :1, :], (0, 2, 1))  # columns are edge vectors
        self.detJ = np.linalg.det(Jc)
        invJ = np.linalg.inv(Jc)
        self.dx = w[None, :] * np.abs(self.detJ)[:, None]  # (nc, nq)
        dref = p2_gradients(xi)  # (nq, 10, 3)
        self.dN = np.ascontiguousarray(np.einsum("qaj,cjk->cqak", dref, invJ, optimize=True))  # (nc, nq, 10, 3)
        self.N2 = p2_values(xi)  # (nq, 10)
        self.N1 = p1_values(xi)  # (nq, 4)
        self.points = np.einsum("qa,cak->cqk", self.N1, P)  # (nc, nq, 3)
        self.cell_nodes = cell_nodes
        self.cells = mesh.cells

    @property
    def n_points(self) -> int:
        return self.dx.size

    def gradient(self, nodal_u: np.ndarray) -> np.ndarray:
        """Grad u at all points (nc, nq, 3, 3) from nodal P2 displacements (n_nodes, 3)."""
        nc = self.dx.shape[0]
        out = native.point_state(self.cell_nodes, self.cells, self.dN, self.N1, nodal_u,
                                 np.zeros(int(self.cells.max()) + 1 if self.cells.size else 0))
        if out is not None:
            return (out[0] - np.eye(3)).reshape(nc, self.nq, 3, 3)
        ue = nodal_u[self.cell_nodes]  # (nc, 10, 3)
        return np.einsum("cai,cqaj->cqij", ue, self.dN, optimize=True)

    def deformation_gradient_and_p1(self, nodal_u: np.ndarray, vertex_p: np.ndarray):
        """(F = I + grad u (nc*nq, 3, 3), p (nc*nq,)) at all points: the state at the points in one pass."""
        out = native.point_state(self.cell_nodes, self.cells, self.dN, self.N1, nodal_u, vertex_p)
        if out is not None:
            return out
        ue = nodal_u[self.cell_nodes]
        F = np.einsum("cai,cqaj->cqij", ue, self.dN, optimize=True).reshape(-1, 3, 3) + np.eye(3)
        return F, self.p1_at_points(vertex_p).reshape(-1)

    def p1_at_points(self, vertex_values: np.ndarray) -> np.ndarray:
        """Values at points (nc, nq, ...) of a P1 field given at vertices (nv, ...)."""
        return np.einsum("qa,ca...->cq...", self.N1, vertex_values[self.cells])

    def p1_directors_at_points(self, vertex_rows: np.ndarray) -> np.ndarray:
        """Direction rows at points (nc, nq, k, 3) of a P1 field of k directors per vertex (nv, k, 3), not normalised.

        A director d is the same direction as -d (a fibre, a sheet normal, a strain direction).  Around the apex
        of a ventricle rule-based directions turn by 360 degrees about the long axis, so rows of one cell can be
        nearly opposite; their plain average is short and of arbitrary direction (on the generated human LVs it
        put fibres up to 88 (small mesh) and 81 (medium) degrees out of the wall).  Before the linear
        interpolation, every vertex row more than 154 degrees from the row of the cell's vertex nearest to the
        point (largest P1 weight; cosine below -``DIRECTOR_FLIP_COSINE``) is turned round: then 75 and 52 degrees
        at the worst point, 25 instead of 35 and 5 instead of 18 points beyond 30 degrees.  Rows less far apart
        are taken as a turning field and interpolated as they are -- a one-layer mesh has the 120 degree helix
        across every cell, and flipping at any negative cosine would turn its mid-wall fibres from
        circumferential to longitudinal.  Cells without such rows get the plain interpolation, bit for bit.
        """
        out = self.p1_at_points(vertex_rows)
        d = vertex_rows[self.cells]  # (nc, 4, k, 3)
        ref = d[:, np.argmax(self.N1, axis=1)]  # (nc, nq, k, 3): the nearest vertex's rows
        flip = np.einsum("cqkx,cakx->cqak", ref, d) < -DIRECTOR_FLIP_COSINE  # (nc, nq, 4, k)
        mixed = np.flatnonzero(flip.any(axis=(1, 2, 3)))
        if mixed.size:
            sign = np.where(flip[mixed], -1.0, 1.0)
            out[mixed] = np.einsum("qa,cqak,cakx->cqkx", self.N1, sign, d[mixed])
        return out


class FacetQuadrature:
    def __init__(self, mesh: TetMesh, facet_nodes: np.ndarray, facets: np.ndarray, degree: int = 4):
        xi, w = tri_rule(degree)
        self.w = w
        self.N = p2_values(xi)  # (nq, 6)
        self.dN = p2_gradients(xi)  # (nq, 6, 2)
        self.N1 = p1_values(xi)  # (nq, 3)
        self.facet_nodes = facet_nodes  # (nf, 6)
        self.facets = facets
        P = mesh.points[facets]
        t1 = P[:, 1] - P[:, 0]
        t2 = P[:, 2] - P[:, 0]
        an = np.cross(t1, t2)  # |an| = 2*area
        self.area_normal = an  # reference (X_1 x X_2), constant per flat facet
        self.dA = w[None, :] * np.linalg.norm(an, axis=1)[:, None]  # (nf, nq)
        self.normal = an / np.linalg.norm(an, axis=1)[:, None]
        self.points = np.einsum("qa,fak->fqk", self.N1, P)
