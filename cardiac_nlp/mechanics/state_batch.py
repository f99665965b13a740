"""K load states of one mechanics problem at once: residuals, Jacobians and the Lagrangian Hessian.

An all-at-once (full-space) optimiser treats the states w_1..w_K of a :class:`~.problem.MechanicsProblem`
(one per load: shear amount, pressure, contraction) and the control fields m as unknowns together.  It needs,
at every iterate, for all states at once,

* the free residual rows R_F(w_k, m_k) and linear functionals t_o = e_o . R(w_k, m_k) of the full residual
  (e.g. the consistent reaction of a loaded plate),
* their Jacobian with respect to (w_F,k, m_k), and
* the Hessian of the Lagrangian part  sum_k Lambda_k^T R(w_k, m_k)  for given multipliers Lambda_k
  over all dofs (the equilibrium multipliers on the free rows plus the functionals' multipliers times e_o).

:class:`StateBatch` computes them with the forward solver's own pieces: the compiled point kernels of the
law (``kernels.stress`` / ``tangent`` / ``field_derivatives`` and the second-derivative kernel
``lagrangian_hessian``), the element forms of :mod:`.forms` (``tangent_blocks`` assembles the Hessian's
displacement-pressure block from d2phi/dF2 and d2phi/dF dp exactly as it assembles the tangent from A and
cof(F)) and the fixed-pattern :class:`~cardiac_nlp.fem.assembly.SparseAssembler`.  Residuals take one kernel
call for the quadrature points of all K states; Jacobians and Hessians go through the states in groups of about
``CHUNK_POINTS`` points, so their per-point tangents and element matrices exist for one group at a time.
Patterns are built for one state; the batch's coordinates are built from them on request
(:meth:`StateBatch.jacobian_structure`, :meth:`StateBatch.hessian_structure`).

Control fields are law fields (material parameters, gamma, ...) given per state as a vector ``M[k]``: the
concatenation of the fields in ``controls`` order, each a constant (1 value) or a P1 field (one value per
vertex).  Other fields, Dirichlet values, pressures and spring stiffnesses come from the states' inputs.

Column layout of the matrices: the free dofs of state 0, 1, .., K-1 (state-major), then the controls of
state 0, .., K-1.  Row layout of the Jacobian: the free rows of state 0, .., K-1, then the functionals.
The Hessian is returned as its lower triangle (row >= col) in the same column layout.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np
import scipy.sparse as sp

from ..errors import InputError
from ..fem.assembly import SparseAssembler, compact_index
from ..fem.geometry import FacetQuadrature
from . import forms
from .problem import Inputs, MechanicsProblem

#: quadrature points per kernel call of the Jacobian and the Hessian: the states go through in groups of about
#: this many points, so the point tangents and element matrices of all K states never exist at once (shear
#: cube N = 3, 648 points per state: one state per group, 1.5 MB of element matrices; with 5,000 points per
#: group the full-space fit's peak was 20 MB higher, at the same speed)
CHUNK_POINTS = 1_000

#: Levi-Civita symbol eps[i, k, j]
_LEVI_CIVITA = np.zeros((3, 3, 3))
for _i, _k, _j in ((0, 1, 2), (1, 2, 0), (2, 0, 1)):
    _LEVI_CIVITA[_i, _k, _j], _LEVI_CIVITA[_k, _i, _j] = 1.0, -1.0


def facet_quadrature(pb: MechanicsProblem, marker) -> tuple[np.ndarray, np.ndarray, FacetQuadrature]:
    """P2 nodes (nf, 6), displacement dofs (nf, 18) and the problem's quadrature of the facets ``marker``."""
    ids = pb.mesh.facets_of(marker)
    tri = pb.mesh.facets[ids]
    nodes = pb.space.p2.facet_nodes(tri)
    dofs = (3 * nodes[:, :, None] + np.arange(3)).reshape(len(ids), 18)
    return nodes, dofs, FacetQuadrature(pb.mesh, nodes, tri, pb.cq.degree)


def follower_pressure_hessian(fq: FacetQuadrature, lam_nodes: np.ndarray) -> np.ndarray:
    """Hessian of lam^T R_pressure at unit pressure (bilinear in the positions, so independent of them).

    ``lam_nodes`` (nf, 6, 3) multipliers of the facets' displacement rows; returns (nf, 18, 18):
    d2/dx_b,i dx_c,k  sum_q w_q lam_q . (x_,1 x x_,2) = sum_q w_q (N_b,1 N_c,2 - N_b,2 N_c,1) eps_ikj lam_q,j.
    """
    lam_q = np.einsum("qa,faj->fqj", fq.N, lam_nodes)
    d1, d2 = fq.dN[:, :, 0], fq.dN[:, :, 1]
    pair = np.einsum("qb,qc->qbc", d1, d2) - np.einsum("qb,qc->qbc", d2, d1)  # (nq, 6, 6)
    H = np.einsum("q,qbc,ikj,fqj->fbick", fq.w, pair, _LEVI_CIVITA, lam_q, optimize=True)
    return H.reshape(-1, 18, 18)


@dataclass
class _FieldLayout:
    name: str
    index: int  # position among the law's fields
    size: int  # 1 (constant) or n_vertices (P1)
    offset: int  # first entry in a state's control vector


@dataclass
class _Facets:
    key: str
    nodes: np.ndarray  # (nf, 6)
    dofs: np.ndarray  # (nf, 18)
    quad: FacetQuadrature
    values: np.ndarray  # (K,) pressure or stiffness per state
    mass: np.ndarray | None = None  # springs: (nf, 18, 18) per unit stiffness


class StateBatch:
    """Residual rows, functionals, Jacobian and Lagrangian Hessian of K states of ``problem`` (module doc).

    Parameters
    ----------
    problem:
        the mechanics problem (mesh, law, fibres, boundary conditions).
    inputs:
        one inputs dict per state (Dirichlet values, pressures, springs, values of the non-control fields).
    controls:
        ordered ``{field name: 1 | n_vertices}``: the law fields that are variables.
    functionals:
        ``(state index, e)`` pairs, e over all dofs: the linear functionals t = e . R_full(w_k, m_k).
    """

    def __init__(self, problem: MechanicsProblem, inputs: Sequence[Inputs], controls: Mapping[str, int], *,
                 functionals: Sequence[tuple[int, np.ndarray]] = ()):
        pb = self.problem = problem
        self.K = K = len(inputs)
        if K == 0:
            raise InputError("a state batch needs at least one state", field="states")
        self.inputs = [pb.with_inputs(i) for i in inputs]
        space, cq = pb.space, pb.cq
        self.n_dofs, self.n_u = space.n_dofs, space.n_u
        self.free = pb.free
        self.n_free = pb.n_free
        nc, nq = cq.dx.shape
        self.nc, self.nq = nc, nq
        names = pb.model.field_names
        self.fields: list[_FieldLayout] = []
        offset = 0
        for name, size in controls.items():
            if name not in names:
                raise InputError(f"unknown field '{name}' of the law {pb.model.key}", field="controls",
                                 fix=f"use {', '.join(names)}")
            if size not in (1, pb.mesh.n_vertices):
                raise InputError(f"control field '{name}' has {size} values", field=name,
                                 fix=f"give 1 or {pb.mesh.n_vertices} (one per vertex)")
            self.fields.append(_FieldLayout(name, names.index(name), int(size), offset))
            offset += int(size)
        self.n_m = offset
        control_index = [f.index for f in self.fields]
        self._control_columns = np.array(control_index, dtype=np.int64)
        self._all_controls = control_index == list(range(len(names)))

        # per-point geometry of all states
        self._dN_rows = np.ascontiguousarray(cq.dN.transpose(0, 2, 1, 3).reshape(nc, 10, nq * 3))  # [c, a, (q, J)]
        self._dx = np.ascontiguousarray(np.tile(cq.dx, (K, 1)))
        self._N1 = cq.N1
        self._cell_nodes = space.p2.cell_nodes
        self._cells = pb.mesh.cells
        self._cd = space.cell_dofs
        # the non-control fields at the points, (K, nc*nq, n_fields), or (1, ...) when the states share them
        fixed = [pb.fields_at_points(i) for i in self.inputs]
        same = all(f is fixed[0] or np.array_equal(f, fixed[0]) for f in fixed)
        self._fixed_fields = np.stack(fixed[:1] if same else fixed)
        self._body = None
        if pb.body_force is not None:
            Re = -np.einsum("cq,qa,cqi->cai", cq.dx, cq.N2, pb.body_force).reshape(nc, 30)
            self._body = np.bincount(self._cd[:, :30].ravel(), Re.ravel(), self.n_dofs)
        self._pressure = []
        for bc in pb.pressure:
            nodes, dofs, quad = facet_quadrature(pb, bc.marker)
            vals = np.array([float(i[bc.key][0]) for i in self.inputs])
            self._pressure.append(_Facets(bc.key, nodes, dofs, quad, vals))
        self._springs = []
        for bc in pb.springs:
            nodes, dofs, quad = facet_quadrature(pb, bc.marker)
            vals = np.array([float(i[bc.key][0]) for i in self.inputs])
            self._springs.append(_Facets(bc.key, nodes, dofs, quad, vals, forms.facet_mass(quad, bc.components)))

        # control "dofs" of each cell: constants map to one entry, P1 fields to the cell's vertices;
        # basis[q, j, b]: value at point q of field j from local control entry b
        loc, blocks = [], []
        for f in self.fields:
            if f.size == 1:
                loc.append(np.full((nc, 1), f.offset))
                blocks.append(np.ones((nq, 1)))
            else:
                loc.append(f.offset + self._cells)
                blocks.append(self._N1)
        self._m_local = np.hstack(loc).astype(np.int64) if loc else np.zeros((nc, 0), np.int64)
        self._constant_controls = all(f.size == 1 for f in self.fields)
        n_loc = self._m_local.shape[1]
        self._m_basis = np.zeros((nq, len(self.fields), n_loc))
        start = 0
        for j, b in enumerate(blocks):
            self._m_basis[:, j, start:start + b.shape[1]] = b
            start += b.shape[1]
        self._build_patterns(functionals)
        self._cache_key: bytes | None = None
        self._cache: dict = {}
        self.stats = {"kernel_points": 0, "evaluations": 0, "jacobians": 0, "hessians": 0}

    # ------------------------------------------------------------------ patterns
    def _single_state_blocks(self):
        """(row dofs, col dofs) blocks of one state in the column space [n_dofs w, n_m controls]."""
        cd = self._cd
        mcols = self.n_dofs + self._m_local
        blocks = [(cd, cd)]
        blocks += [(f.dofs, f.dofs) for f in self._pressure + self._springs]
        return blocks, (cd[:, :30], mcols)

    def _build_patterns(self, functionals) -> None:
        n_dofs, n_m, K = self.n_dofs, self.n_m, self.K
        free_mask = self.problem.free_mask
        col_keep = np.concatenate([free_mask, np.ones(n_m, bool)])
        square, (mrow, mcol) = self._single_state_blocks()
        # one pattern for both matrices of a state, symmetric over [free w, m]: the Hessian's (w-w cells and
        # facets, w-m, m-w, m-m); its first n_free rows are the Jacobian's (free rows x [free w, m]: no
        # block adds a w-row entry the others lack), whose values are the first ``_jac_nnz`` of its data
        mm_rows = self.n_dofs + self._m_local
        blocks = square + [(mrow, mcol), (mcol, mrow), (mm_rows, mm_rows)]
        self._asm = SparseAssembler([b[0] for b in blocks], [b[1] for b in blocks], (n_dofs + n_m,) * 2,
                                    col_keep, col_keep)
        n_sq = len(square)
        self._jac_blocks = list(range(n_sq + 1))  # cells, facets, w-m
        self._hess_blocks = [0] + [1 + i for i in range(len(self._pressure))] + [n_sq, n_sq + 1, n_sq + 2]
        hr, hc = self._csr_coordinates(self._asm)
        self._jac_nnz = int(self._asm.indptr[self.n_free])
        r1, c1 = hr[:self._jac_nnz], hc[:self._jac_nnz]
        self._hess_lower = hr >= hc
        hr, hc = hr[self._hess_lower], hc[self._hess_lower]

        nf = self.n_free
        self.n_columns = K * nf + K * n_m
        # one state's coordinates; the batch's are built from them on request (:meth:`jacobian_structure`)
        self._jac_local = (r1, c1)
        self._hess_local = (hr, hc)
        #: the first ``n_eq_entries`` Jacobian entries are the free rows', the rest the functionals'
        self.n_eq_entries = K * r1.size

        # functionals: their support cells and facets, one assembler for all of them
        self.n_functionals = len(functionals)
        self._functionals = []
        rows_b, cols_b = [], []
        for o, (state, e) in enumerate(functionals):
            e = np.asarray(e, float).reshape(-1)
            if e.shape != (n_dofs,) or not 0 <= int(state) < K:
                raise InputError(f"functional {o}: state {state} with {e.size} coefficients", field="functionals",
                                 fix=f"give (state index < {K}, vector of {n_dofs})")
            cells = np.flatnonzero((e[self._cd] != 0).any(axis=1))
            facets = [np.flatnonzero((e[f.dofs] != 0).any(axis=1)) for f in self._pressure + self._springs]
            self._functionals.append((int(state), e, cells, facets))
            base = int(state) * (n_dofs + n_m)
            rows_b.append(np.full((cells.size, 1), o))
            cols_b.append(base + self._cd[cells])
            for f, ids in zip(self._pressure + self._springs, facets):
                rows_b.append(np.full((ids.size, 1), o))
                cols_b.append(base + f.dofs[ids])
            rows_b.append(np.full((cells.size, 1), o))
            cols_b.append(base + n_dofs + self._m_local[cells])
        self._E = None
        if functionals:
            ext_keep = np.tile(col_keep, K)
            self._fun_asm = SparseAssembler(rows_b, cols_b, (self.n_functionals, K * (n_dofs + n_m)), None, ext_keep)
            fr, fc = self._csr_coordinates(self._fun_asm)  # fc: among the kept columns, state-major [free w, m]
            per = nf + n_m
            self._fun_rows = K * nf + fr
            self._fun_cols = self._global_columns(fc % per, fc // per)
            E = np.zeros((self.n_functionals, K, n_dofs))
            for o, (state, e, _, _) in enumerate(self._functionals):
                E[o, state] = e
            self._E = sp.csr_matrix(E.reshape(self.n_functionals, K * n_dofs))
        else:
            self._fun_rows = self._fun_cols = np.zeros(0, np.int64)
        self.n_rows = K * nf + self.n_functionals

    def equality_structure(self) -> tuple[np.ndarray, np.ndarray]:
        """(rows, cols) of the free rows' Jacobian entries, state after state (built on each call)."""
        r1, c1 = self._jac_local
        k = np.arange(self.K)[:, None]
        return (compact_index((k * self.n_free + r1[None, :]).ravel(), self.n_rows),
                compact_index(self._global_columns(c1[None, :], k).ravel(), self.n_columns))

    def functional_structure(self) -> tuple[np.ndarray, np.ndarray]:
        """(rows, cols) of the functionals' Jacobian entries."""
        return compact_index(self._fun_rows, self.n_rows), compact_index(self._fun_cols, self.n_columns)

    def jacobian_structure(self) -> tuple[np.ndarray, np.ndarray]:
        """(rows, cols) of :meth:`jacobian` (built on each call: a batch of many states holds one state's)."""
        (er, ec), (fr, fc) = self.equality_structure(), self.functional_structure()
        return np.concatenate([er, fr]), np.concatenate([ec, fc])

    def hessian_structure(self) -> tuple[np.ndarray, np.ndarray]:
        """(rows, cols), rows >= cols, of :meth:`hessian` (built on each call)."""
        hr, hc = self._hess_local
        k = np.arange(self.K)[:, None]
        hrows = self._global_columns(hr[None, :], k).ravel()
        hcols = self._global_columns(hc[None, :], k).ravel()
        # lower triangle: m columns of state k come after all states' w
        return (compact_index(np.maximum(hrows, hcols), self.n_columns),
                compact_index(np.minimum(hrows, hcols), self.n_columns))

    @staticmethod
    def _assemble(asm: SparseAssembler, element_matrices: list, out: np.ndarray | None = None,
                  blocks: Sequence[int] | None = None, size: int | None = None) -> np.ndarray:
        """Values of ``asm``'s fixed pattern (CSR order) from element matrices (one per block of ``asm``, or
        per block of ``blocks``), without building a matrix; into ``out`` if given.  ``size``: the leading
        part of the pattern's data the blocks' entries lie in (the Jacobian's rows)."""
        if out is None:
            out = np.zeros(asm.nnz if size is None else size)
        else:
            out[:] = 0.0
        for block, matrices in zip(range(len(element_matrices)) if blocks is None else blocks, element_matrices):
            asm.add_block(out, block, matrices)
        return out

    @staticmethod
    def _csr_coordinates(asm: SparseAssembler) -> tuple[np.ndarray, np.ndarray]:
        indptr = np.asarray(asm.indptr, np.int64)
        rows = np.repeat(np.arange(indptr.size - 1, dtype=np.int32), np.diff(indptr))
        return rows, np.asarray(asm.indices, np.int32)

    def _global_columns(self, local, state):
        """Batch column of local column ``local`` (kept [free w, m] numbering) of ``state``."""
        nf = self.n_free
        local = np.asarray(local, np.int64)
        state = np.broadcast_to(np.asarray(state, np.int64), np.broadcast(local, state).shape)
        return np.where(local < nf, state * nf + local, self.K * nf + state * self.n_m + (local - nf))

    # ------------------------------------------------------------------ states
    def full_states(self, W) -> np.ndarray:
        """(K, n_dofs) states with the Dirichlet values of each state's inputs."""
        W = np.asarray(W, float).reshape(self.K, self.n_dofs)
        return np.stack([self.problem.apply_dirichlet(w, i) for w, i in zip(W, self.inputs)])

    def _gradients(self, nodal_u) -> np.ndarray:
        """sum_a u_a,i dN_a,J at every point of every state, (K*nc*nq, 3, 3), from (K, n_nodes, 3)."""
        ue = nodal_u[:, self._cell_nodes].transpose(0, 1, 3, 2)[:, :, None]  # (K, nc, 1, 3, 10)
        return np.matmul(ue, self.problem.cq.dN[None]).reshape(-1, 3, 3)

    def _p1_points(self, vertex_values) -> np.ndarray:
        """Point values of P1 fields (K, n_vertices) -> (K*nc*nq,)."""
        return np.matmul(vertex_values[:, self._cells], self._N1.T).reshape(-1)

    def _points(self, W, M, states: range) -> tuple:
        """(F, p, fibres, fields) at the points of ``states`` (computed on each call, not kept)."""
        W, M = W[states.start:states.stop], M[states.start:states.stop]
        K, nc, nq = len(states), self.nc, self.nq
        F = self._gradients(W[:, :self.n_u].reshape(K, -1, 3)) + np.eye(3)
        pq = self._p1_points(W[:, self.n_u:])
        fixed = self._fixed_fields
        fields = (np.repeat(fixed, K, axis=0) if len(fixed) == 1
                  else fixed[states.start:states.stop].copy())
        fib = self.problem.fibres
        fibres = fib if K == 1 else np.tile(fib, (K,) + (1,) * (fib.ndim - 1))
        for f in self.fields:
            v = M[:, f.offset:f.offset + f.size]
            if f.size == 1:
                fields[:, :, f.index] = v
            else:
                fields[:, :, f.index] = self._p1_points(v).reshape(K, nc * nq)
        return F, pq, fibres, fields.reshape(K * nc * nq, -1)

    def _key(self, W, M) -> bytes:
        return W.tobytes() + M.tobytes()

    def _evaluate(self, W, M) -> dict:
        """The point (W, M), cached for the last point with the residuals once computed."""
        W = np.ascontiguousarray(W, float).reshape(self.K, self.n_dofs)
        M = np.ascontiguousarray(M, float).reshape(self.K, self.n_m)
        key = self._key(W, M)
        if key != self._cache_key:
            self._cache_key = key
            self._cache = {"W": W, "M": M}
        return self._cache

    def _state_groups(self) -> list[range]:
        """The states in groups of about ``CHUNK_POINTS`` quadrature points (at least one state each)."""
        per = max(1, CHUNK_POINTS // (self.nc * self.nq))
        return [range(k, min(k + per, self.K)) for k in range(0, self.K, per)]

    def _group_points(self, c: dict, group: range) -> tuple:
        """(F, p, fibres, fields) at the points of the states in ``group``, and their cells' slice."""
        return self._points(c["W"], c["M"], group), slice(group.start * self.nc, group.stop * self.nc)

    def _cell_gradients(self, group: range) -> np.ndarray:
        """The shape-function gradients of the cells of the states in ``group`` (one mesh's, repeated)."""
        dN = self.problem.cq.dN
        return dN if len(group) == 1 else np.tile(dN, (len(group), 1, 1, 1))

    # ------------------------------------------------------------------ values
    def residuals(self, W, M) -> np.ndarray:
        """Full residuals R(w_k, m_k), (K, n_dofs)."""
        c = self._evaluate(W, M)
        if "R" in c:
            return c["R"]
        K, nc, n_dofs = self.K, self.nc, self.n_dofs
        points = self._points(c["W"], c["M"], range(K))
        P, Jm1, _ = self.problem.kernels.stress(*points)
        self.stats["kernel_points"] += points[0].shape[0]
        del points
        cq = self.problem.cq
        Re = np.hstack([forms.residual_u(cq.dN, cq.dx, P), forms.residual_p(self._dx, self._N1, Jm1)])
        R = np.stack([np.bincount(self._cd.ravel(), Re[k * nc:(k + 1) * nc].ravel(), n_dofs) for k in range(K)])
        Wm = c["W"]
        u = Wm[:, :self.n_u].reshape(K, -1, 3)
        X = self.problem.space.p2.node_coords
        for f in self._pressure:
            x = (X[f.nodes][None] + u[:, f.nodes]).reshape(-1, 6, 3)
            Rf = forms.follower_pressure(f.quad, x, 1.0, False)[0].reshape(K, -1, 18) * f.values[:, None, None]
            for k in range(K):
                R[k] += np.bincount(f.dofs.ravel(), Rf[k].ravel(), n_dofs)
        for f in self._springs:
            Rs = np.einsum("fab,kfb->kfa", f.mass, Wm[:, f.dofs]) * f.values[:, None, None]
            for k in range(K):
                R[k] += np.bincount(f.dofs.ravel(), Rs[k].ravel(), n_dofs)
        if self._body is not None:
            R += self._body
        c["R"] = R
        self.stats["evaluations"] += 1
        return R

    def free_residuals(self, W, M) -> np.ndarray:
        """R_F of every state, (K, n_free)."""
        return self.residuals(W, M)[:, self.free]

    def functional_values(self, W, M) -> np.ndarray:
        """t_o = e_o . R_full(w_k, m_k) of every functional, (n_functionals,)."""
        if self._E is None:
            return np.zeros(0)
        return self._E @ self.residuals(W, M).reshape(-1)

    # ------------------------------------------------------------------ Jacobian
    def _control_rows(self, point_derivative, K: int) -> np.ndarray:
        """(K*nc, 30, n_local_m): sum_q dx dN_aJ D_iJ,j basis_jb of per-point derivatives D (n, 3, 3, n_ctrl)
        of K states (the element form of :func:`~.forms.field_rows` summed against the control basis)."""
        nc, nq = self.nc, self.nq
        n_loc = self._m_local.shape[1]
        if not self.fields:
            return np.zeros((K * nc, 30, 0))
        D = point_derivative.reshape(K, nc, nq, 3, 3, -1) * self._dx[:K * nc].reshape(K, nc, nq, 1, 1, 1)
        D = D.transpose(0, 1, 2, 4, 3, 5)  # [k, c, q, J, i, j]
        if self._constant_controls:  # basis = identity
            B = np.ascontiguousarray(D).reshape(K, nc, nq * 3, 3 * n_loc)
        else:
            B = np.matmul(D[..., None, :], self._m_basis[None, None, :, None, None])  # [.., J, i, 1, b]
            B = B.reshape(K, nc, nq * 3, 3 * n_loc)
        rows = np.matmul(self._dN_rows[None], B)  # (K, nc, 10, 3 n_loc): [a, (i, b)]
        return rows.reshape(K * nc, 30, n_loc)

    def jacobian(self, W, M) -> np.ndarray:
        """Jacobian values in :meth:`jacobian_structure` order."""
        return np.concatenate([self.equality_jacobian(W, M), self.functional_jacobian(W, M)])

    def equality_jacobian(self, W, M, out: np.ndarray | None = None) -> np.ndarray:
        """The values of the free rows' entries: the first :attr:`n_eq_entries` of :meth:`jacobian` (written
        into ``out`` if given)."""
        return self._jacobian(W, M, out)

    def functional_jacobian(self, W, M) -> np.ndarray:
        """The values of the functionals' entries: the rest of :meth:`jacobian` (cached for the last point)."""
        c = self._evaluate(W, M)
        if "J_fun" not in c:
            self._jacobian(W, M)
        return c["J_fun"]

    def _jacobian(self, W, M, out: np.ndarray | None = None) -> np.ndarray:
        """The free rows' Jacobian values (into ``out`` if given), computed group of states by group
        (``_state_groups``); the functionals' values go to the cache."""
        c = self._evaluate(W, M)
        kern = self.problem.kernels
        per = self._jac_nnz
        eq = np.empty(self.n_eq_entries) if out is None else out
        if eq.shape != (self.n_eq_entries,):
            raise ValueError(f"{eq.shape} buffer for {self.n_eq_entries} Jacobian entries")
        nc = self.nc
        u = c["W"][:, :self.n_u].reshape(self.K, -1, 3)
        X = self.problem.space.p2.node_coords
        functional_entries: list = [None] * len(self._functionals)
        for group in self._state_groups():
            points, cells = self._group_points(c, group)
            _, _, cof, A = kern.tangent(*points)
            dPdm = kern.field_derivatives(*points)
            if not self._all_controls:
                dPdm = dPdm[..., self._control_columns]
            self.stats["kernel_points"] += 2 * points[0].shape[0]
            Ke = forms.tangent_blocks(self._cell_gradients(group), self._dx[cells], self._N1, A, cof)  # (n*nc, 34, 34)
            del A
            Km = self._control_rows(dPdm, len(group))  # (n*nc, 30, n_loc)
            facet_K = []
            for f in self._pressure:
                x = (X[f.nodes][None] + u[group.start:group.stop, f.nodes]).reshape(-1, 6, 3)
                Kf = forms.follower_pressure(f.quad, x, 1.0, True)[1].reshape(len(group), -1, 18, 18)
                facet_K.append(Kf * f.values[group.start:group.stop, None, None, None])
            for f in self._springs:
                facet_K.append(f.mass[None] * f.values[group.start:group.stop, None, None, None])
            for i, k in enumerate(group):
                s = slice(i * nc, (i + 1) * nc)
                self._assemble(self._asm, [Ke[s]] + [fk[i] for fk in facet_K] + [Km[s]],
                               out=eq[k * per:(k + 1) * per], blocks=self._jac_blocks, size=per)
            for o, functional in enumerate(self._functionals):
                if functional[0] in group:
                    functional_entries[o] = self._functional_entries(functional, group, Ke, Km, facet_K)
        c["J_fun"] = (self._assemble(self._fun_asm, [e for entries in functional_entries for e in entries])
                      if self._functionals else np.zeros(0))
        self.stats["jacobians"] += 1
        return eq

    def _functional_entries(self, functional, group: range, Ke, Km, facet_K) -> list:
        """Element entries of e_o^T dR/d(w, m) of one functional from its state's group's element matrices."""
        state, e, cells, facets = functional
        at = (state - group.start) * self.nc + cells
        entries = [np.einsum("ca,cab->cb", e[self._cd[cells]], Ke[at])]
        for f, fk, ids in zip(self._pressure + self._springs, facet_K, facets):
            entries.append(np.einsum("fa,fab->fb", e[f.dofs[ids]], fk[state - group.start][ids]))
        entries.append(np.einsum("ca,cab->cb", e[self._cd[cells, :30]], Km[at]))
        return entries

    def jacobian_matrix(self, W, M) -> sp.csr_matrix:
        """The Jacobian as a sparse (:attr:`n_rows`, :attr:`n_columns`) matrix (tests, diagnostics)."""
        return sp.csr_matrix((self.jacobian(W, M), self.jacobian_structure()),
                             shape=(self.n_rows, self.n_columns))

    # ------------------------------------------------------------------ Hessian
    def multipliers(self, lam_free, lam_functionals=None) -> np.ndarray:
        """Lambda over all dofs, (K, n_dofs): ``lam_free`` (K, n_free) on the free rows plus sum_o mu_o e_o."""
        Lam = np.zeros((self.K, self.n_dofs))
        Lam[:, self.free] = np.asarray(lam_free, float).reshape(self.K, self.n_free)
        if self._functionals and lam_functionals is not None:
            for (state, e, _, _), mu in zip(self._functionals, np.asarray(lam_functionals, float)):
                Lam[state] += mu * e
        return Lam

    @property
    def hess_entries_per_state(self) -> int:
        """Entries of one state's lower-triangle Hessian (:meth:`hessian` holds K of them)."""
        return self._hess_local[0].size

    def hessian(self, W, M, Lam) -> np.ndarray:
        """Lower-triangle values of  sum_k Hess_{(w_F,k, m_k)} Lambda_k^T R(w_k, m_k)  in
        :meth:`hessian_structure` order; ``Lam`` (K, n_dofs) from :meth:`multipliers`."""
        out = np.empty(self.K * self.hess_entries_per_state)
        for at, values in self.hessian_parts(W, M, Lam):
            out[at:at + values.size] = values
        return out

    def hessian_parts(self, W, M, Lam):
        """(offset, values): :meth:`hessian` state by state, computed group of states by group
        (``_state_groups``), so that a caller can scatter each state's values without the whole array."""
        c = self._evaluate(W, M)
        K, nc, npt = self.K, self.nc, self.nc * self.nq
        Lam = np.asarray(Lam, float).reshape(K, self.n_dofs)
        lam_u = Lam[:, :self.n_u].reshape(K, -1, 3)
        G = self._gradients(lam_u)
        mu = self._p1_points(Lam[:, self.n_u:])
        ctrl = self._control_columns
        per = self.hess_entries_per_state
        for group in self._state_groups():
            points, cells = self._group_points(c, group)
            pts = slice(group.start * npt, group.stop * npt)
            HFF, HFp, HFm, Hmm = self.problem.kernels.lagrangian_hessian(*points, G[pts], mu[pts])
            self.stats["kernel_points"] += points[0].shape[0]
            He = forms.tangent_blocks(self._cell_gradients(group), self._dx[cells], self._N1, HFF, HFp)
            del HFF
            if not self._all_controls:
                HFm, Hmm = HFm[..., ctrl], Hmm[:, ctrl][:, :, ctrl]
            Hum = self._control_rows(HFm, len(group))  # (n*nc, 30, n_loc)
            Hmm_e = self._control_block(Hmm, len(group))
            facet_H = []
            for f in self._pressure:
                lam_f = lam_u[group.start:group.stop, f.nodes].reshape(-1, 6, 3)
                Hf = follower_pressure_hessian(f.quad, lam_f).reshape(len(group), -1, 18, 18)
                facet_H.append(Hf * f.values[group.start:group.stop, None, None, None])
            for i, k in enumerate(group):
                s = slice(i * nc, (i + 1) * nc)
                blocks = [He[s]] + [fh[i] for fh in facet_H] + [Hum[s], Hum[s].transpose(0, 2, 1), Hmm_e[s]]
                yield k * per, self._assemble(self._asm, blocks, blocks=self._hess_blocks)[self._hess_lower]
        self.stats["hessians"] += 1

    def _control_block(self, Hmm, K: int) -> np.ndarray:
        """(K*nc, n_loc, n_loc): sum_q dx basis_q^T Hmm_q basis_q per cell, of K states."""
        Kc = K * self.nc
        n_loc = self._m_local.shape[1]
        if not self.fields:
            return np.zeros((Kc, 0, 0))
        nj = len(self.fields)
        H = Hmm.reshape(Kc, self.nq, nj, nj) * self._dx[:Kc, :, None, None]
        B = self._m_basis  # (nq, nj, n_loc)
        HB = np.matmul(H, B[None])  # (Kc, nq, nj, n_loc)
        BT = B.transpose(0, 2, 1)[None]  # (1, nq, n_loc, nj)
        return np.matmul(BT, HB).sum(axis=1).reshape(Kc, n_loc, n_loc)

    def hessian_matrix(self, W, M, Lam) -> sp.csr_matrix:
        """The full symmetric Hessian as a sparse matrix (tests, diagnostics)."""
        L = sp.csr_matrix((self.hessian(W, M, Lam), self.hessian_structure()),
                          shape=(self.n_columns,) * 2)
        return (L + L.T - sp.diags(L.diagonal())).tocsr()


__all__ = ["StateBatch", "facet_quadrature", "follower_pressure_hessian"]
