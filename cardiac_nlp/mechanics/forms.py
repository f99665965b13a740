"""Element forms of the mixed incompressible formulation as plain vectorised functions.

Notation: ``dN`` (nc, nq, 10, 3) physical gradients of the P2 basis, ``dx`` (nc, nq) quadrature weights times
|det J|, ``N1`` (nq, 4) P1 basis values.  Per point: ``P`` = dpsi/dF + p cof(F) (n, 3, 3), ``A`` = dP/dF
(n, 3, 3, 3, 3), ``cof`` = J F^{-T}, ``Jm1`` = J - 1.  Local dof order: 30 displacement dofs (node-major,
3*a + i) then 4 pressure dofs.  Thesis eq. 1.15 / 2.6:

    R_u[a, i] = int P_iJ dN_a,J dX,     R_p[b] = int (J - 1) N_b dX.
"""
from __future__ import annotations

import numpy as np

from ..fem import native


def residual_u(dN, dx, P):
    """(nc, 30) displacement rows; P may hold the points of K states on the same mesh (K nc cells, state
    after state): then (K nc, 30), without repeating dN and dx per state."""
    nc, nq = dx.shape
    K = P.size // (nc * nq * 9)
    if K == 1:
        Pw = P.reshape(nc, nq, 3, 3) * dx[:, :, None, None]
        return np.einsum("cqaj,cqij->cai", dN, Pw, optimize=True).reshape(nc, 30)
    Pw = P.reshape(K, nc, nq, 3, 3) * dx[None, :, :, None, None]
    return np.einsum("cqaj,kcqij->kcai", dN, Pw, optimize=True).reshape(K * nc, 30)


def residual_p(dx, N1, Jm1):
    """(nc, 4) pressure rows."""
    nc, nq = dx.shape
    return np.einsum("cq,qb->cb", dx * Jm1.reshape(nc, nq), N1, optimize=True)


def tangent_blocks(dN, dx, N1, A, cof):
    """Element tangent (nc, 34, 34): [[K_uu, K_up], [K_pu, 0]] with K_pu = K_up^T (dJ/dF = cof).

    Uses the compiled loop of :mod:`cardiac_nlp.fem.native` when available (same numbers, ~10x faster).
    """
    K = native.tangent_blocks(dN, dx, N1, A, cof)
    if K is not None:
        return K
    return tangent_blocks_numpy(dN, dx, N1, A, cof)


def tangent_blocks_numpy(dN, dx, N1, A, cof):
    """Pure-numpy element tangent (reference implementation and fallback)."""
    nc, nq = dx.shape
    A = A.reshape(nc, nq, 3, 3, 3, 3)
    # T[c, a, i, k, (q, L)] = sum_J dN[c,q,a,J] A[c,q,i,J,k,L]
    T = np.einsum("cqaj,cqijkl->caikql", dN, A, optimize=True).reshape(nc, 90, nq * 3)
    dNw = (dN * dx[:, :, None, None]).transpose(0, 1, 3, 2).reshape(nc, nq * 3, 10)  # [(q, L), b]
    Kuu = np.matmul(T, dNw).reshape(nc, 10, 3, 3, 10).transpose(0, 1, 2, 4, 3).reshape(nc, 30, 30)
    cofw = cof.reshape(nc, nq, 3, 3) * dx[:, :, None, None]
    Kup = np.einsum("cqaj,cqij,qb->caib", dN, cofw, N1, optimize=True).reshape(nc, 30, 4)
    K = np.zeros((nc, 34, 34))
    K[:, :30, :30] = Kuu
    K[:, :30, 30:] = Kup
    K[:, 30:, :30] = Kup.transpose(0, 2, 1)
    return K


def field_rows(dN, dx, dPdm):
    """d R_u / d(field value at each point): (nc, nq, 30, k)."""
    nc, nq = dx.shape
    d = dPdm.reshape(nc, nq, 3, 3, -1) * dx[:, :, None, None, None]
    return np.einsum("cqaj,cqijk->cqaik", dN, d, optimize=True).reshape(nc, nq, 30, -1)


# ----------------------------------------------------------------------------------------- facet forms
def _skew(v):
    """[v]_x with ([v]_x)_{ik} = (v x e_k)_i, v (..., 3) -> (..., 3, 3)."""
    z = np.zeros(v.shape[:-1])
    return np.stack([np.stack([z, -v[..., 2], v[..., 1]], -1),
                     np.stack([v[..., 2], z, -v[..., 0]], -1),
                     np.stack([-v[..., 1], v[..., 0], z], -1)], -2)


def follower_pressure(fq, x_nodes, pressure: float, tangent: bool):
    """Follower pressure on facets: residual (nf, 18) = p int (x_,1 x x_,2) . phi and its tangent (nf, 18, 18).

    ``x_nodes`` (nf, 6, 3) current positions X + u of the facet's P2 nodes; ``fq`` a FacetQuadrature.
    """
    x1 = np.einsum("qa,fak->fqk", fq.dN[:, :, 0], x_nodes)
    x2 = np.einsum("qa,fak->fqk", fq.dN[:, :, 1], x_nodes)
    nda = np.cross(x1, x2)  # (nf, nq, 3) = cof(F) N dA / dxi
    Rf = pressure * np.einsum("q,qa,fqi->fai", fq.w, fq.N, nda).reshape(-1, 18)
    if not tangent:
        return Rf, None
    S1, S2 = _skew(x1), _skew(x2)
    # d(nda)_i / d(x_b)_k = -dN_b,1 [x2]_x,ik + dN_b,2 [x1]_x,ik
    Kf = pressure * (np.einsum("q,qa,qb,fqik->faibk", fq.w, fq.N, fq.dN[:, :, 1], S1)
                     - np.einsum("q,qa,qb,fqik->faibk", fq.w, fq.N, fq.dN[:, :, 0], S2))
    return Rf, Kf.reshape(-1, 18, 18)


def follower_pressure_load(fq, x_nodes):
    """d(residual)/d(pressure): (nf, 18)."""
    return follower_pressure(fq, x_nodes, 1.0, False)[0]


def facet_mass(fq, components) -> np.ndarray:
    """Spring stiffness pattern (nf, 18, 18): int N_a N_b dS on the chosen displacement components."""
    M = np.einsum("fq,qa,qb->fab", fq.dA, fq.N, fq.N)
    mask = np.zeros((3, 3))
    for c in components:
        mask[c, c] = 1.0
    return np.einsum("fab,ik->faibk", M, mask).reshape(-1, 18, 18)
