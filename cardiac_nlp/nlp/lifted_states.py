"""The lifted full-space state blocks: the Taylor-Hood residual written out in Pyomo (the cross-check).

:class:`LiftedStateBuilder` turns one :class:`~cardiac_nlp.mechanics.problem.MechanicsProblem` into Pyomo
blocks (:meth:`LiftedStateBuilder.add_state`, one block per load state; the sparse operators are built once
per problem and shared by its states) whose every row is an algebraic Pyomo constraint.  The residual is
*lifted*: per quadrature point q the deformation gradient, the point pressure, the law's internal quantities
and the stress are variables with one defining equation each (the nonlinear ones from
:class:`~cardiac_nlp.nlp.lifting.LiftedPointLaw`):

* ``F~_q = (I + sum_a u_a (x) dN_a(X_q)) Q_q^T``   linear (9 per point; Q_q = [f; s; n] the fibre frame,
  omitted when the fibres are the coordinate axes)
* ``p_q = sum_b N_b(X_q) p_b``, ``m_q = sum_b N_b(X_q) m_b`` for P1 control fields   linear
* ``aux_q = a(F~_q, p_q, m_q)``, ``P~_q = P(F~_q, p_q, m_q; aux_q)``, ``Jm1_q = det F~_q - 1``  nonlinear,
  the same few templates at every point: the law is frame-indifferent, P(F; f, s, n) = P~(F Q^T; e) Q, so
  the axis-aligned law is lifted once for all points;
* follower pressure: per facet point x_,1 and x_,2 (linear) and n da = x_,1 x x_,2 (bilinear);
* ``R = Bu (I (x) Q^T) vec(P~) + Bp Jm1 + p Bnda nda + k S w``  on the free dofs: the equilibrium rows,
  exactly ``MechanicsProblem.residual(w)``.

The NLP is about 14 times larger than the state (every lifted quantity is a variable) and the Pyomo model
and its templates are built for every fit; the grey-box formulation of :mod:`cardiac_nlp.nlp.greybox_states`
has only the states and controls as variables.  This one stays as the independent cross-check: it shares
nothing with the forward solver but the law's CasADi graph.

Dirichlet dofs are variables fixed at the prescribed values (constants for the bridge).  The states start at
the forward solutions given by the caller, the lifted variables at their definitions there, so IPOPT starts
feasible.  Observations of a state (:class:`LiftedStateBlock`): :meth:`~LiftedStateBlock.reaction` (e . R_full,
the consistent reaction of constrained dofs), :meth:`~LiftedStateBlock.linear_observation` (B w + offset,
e.g. segment strains) and :meth:`~LiftedStateBlock.cavity_volume` (thesis eq. 3.13, cubic in u).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

import numpy as np
import pyomo.environ as pyo
import scipy.sparse as sp

from ..errors import InputError
from ..mechanics import forms
from ..mechanics.problem import MechanicsProblem
from ..mechanics.state_batch import facet_quadrature
from .lifting import LiftedPointLaw, lifted_stress_law
from .pyomo_linear import csr_rows, linear, linear_definitions, linear_observation, var_list


# --------------------------------------------------------------------------------------------------
# Sparse operators of a mechanics problem
# --------------------------------------------------------------------------------------------------
def _rotation_blocks(fib: np.ndarray) -> sp.csr_matrix:
    """T = blockdiag_q(T_q), vec(F Q_q^T) = T_q vec(F) (row-major 3x3), Q_q rows (f, s, n) of point q."""
    n = fib.shape[0]
    Q = fib.reshape(n, 3, 3)
    i = np.arange(3)
    rows = 9 * np.arange(n)[:, None, None, None] + 3 * i[None, :, None, None] + i[None, None, :, None]
    cols = 9 * np.arange(n)[:, None, None, None] + 3 * i[None, :, None, None] + i[None, None, None, :]
    vals = np.broadcast_to(Q[:, None, :, :], (n, 3, 3, 3))
    return sp.csr_matrix((vals.ravel(), (np.broadcast_to(rows, (n, 3, 3, 3)).ravel(),
                                         np.broadcast_to(cols, (n, 3, 3, 3)).ravel())), shape=(9 * n, 9 * n))


def _facet_point_operators(nodes, N, dN, n_u):
    """Sparse maps u -> (x_q - X_q, x_,1, x_,2) at facet points (3 comps each), rows (facet, q, k)."""
    nf, nq = nodes.shape[0], N.shape[0]
    k = np.arange(3)
    rows = (3 * (np.arange(nf)[:, None, None, None] * nq + np.arange(nq)[None, :, None, None])
            + k[None, None, None, :])
    cols = 3 * nodes[:, None, :, None] + k[None, None, None, :]
    shape = (nf, nq, nodes.shape[1], 3)
    r, c = np.broadcast_to(rows, shape).ravel(), np.broadcast_to(cols, shape).ravel()

    def op(values):
        v = np.broadcast_to(values[None, :, :, None], shape).ravel()
        M = sp.csr_matrix((v, (r, c)), shape=(3 * nf * nq, n_u))
        M.sum_duplicates()
        return M
    return op(N), op(dN[:, :, 0]), op(dN[:, :, 1])


@dataclass
class _PressureOperators:
    key: str
    X1: sp.csr_matrix  # u -> x_,1 at the facet points (3 per point)
    X2: sp.csr_matrix
    X1_ref: np.ndarray  # x_,1 of the reference geometry
    X2_ref: np.ndarray
    Bnda: sp.csr_matrix  # (n_dofs, 3 n_points) residual rows per unit pressure


@dataclass
class MechanicsOperators:
    """Linear operators of the lifted residual of one :class:`MechanicsProblem` (shared by its states)."""

    n_dofs: int
    n_u: int
    n_points: int
    free: np.ndarray
    constrained: np.ndarray
    D: sp.csr_matrix  # (9 n_points, n_u): vec(F~_q) = D u + offset
    offset: np.ndarray  # (9 n_points,)
    Np: sp.csr_matrix  # (n_points, n_p): p_q = Np p
    Nv: sp.csr_matrix  # (n_points, n_vertices): P1 field values at the points
    Bu: sp.csr_matrix  # (n_u, 9 n_points): R_u = Bu vec(P~)
    Bp: sp.csr_matrix  # (n_p, n_points): R_p = Bp Jm1
    pressure: list  # of _PressureOperators
    springs: dict  # key -> (n_dofs, n_dofs) spring matrix per unit stiffness
    rotated: bool


def mechanics_operators(pb: MechanicsProblem) -> MechanicsOperators:
    """The sparse operators of the lifted Taylor-Hood residual of ``pb`` (cells, pressures, springs)."""
    cq = pb.cq
    nc, nq = cq.dx.shape
    n_points = nc * nq
    space = pb.space
    nodes = space.p2.cell_nodes  # (nc, 10)
    point = np.arange(n_points).reshape(nc, nq)
    rows = (9 * point[:, :, None, None, None] + 3 * np.arange(3)[None, None, None, :, None]
            + np.arange(3)[None, None, None, None, :])
    rows = np.broadcast_to(rows, (nc, nq, 10, 3, 3))
    cols = np.broadcast_to((3 * nodes[:, None, :, None, None] + np.arange(3)[None, None, None, :, None]),
                           (nc, nq, 10, 3, 3))
    vals = np.broadcast_to(cq.dN[:, :, :, None, :], (nc, nq, 10, 3, 3))
    D = sp.csr_matrix((vals.ravel(), (rows.ravel(), cols.ravel())), shape=(9 * n_points, space.n_u))
    prow = np.broadcast_to(point[:, :, None], (nc, nq, 4))
    pcol = np.broadcast_to(pb.mesh.cells[:, None, :], (nc, nq, 4))
    pval = np.broadcast_to(cq.N1[None, :, :], (nc, nq, 4))
    Np = sp.csr_matrix((pval.ravel(), (prow.ravel(), pcol.ravel())), shape=(n_points, space.n_p))
    Nv = sp.csr_matrix((pval.ravel(), (prow.ravel(), pcol.ravel())), shape=(n_points, pb.mesh.n_vertices))
    wP = np.repeat(cq.dx.reshape(-1), 9)
    Bu = (D.T @ sp.diags(wP)).tocsr()
    Bp = (Np.T @ sp.diags(cq.dx.reshape(-1))).tocsr()
    offset = np.tile(np.eye(3).reshape(9), n_points)
    rotated = not np.allclose(pb.fibres, np.eye(3).reshape(1, 9), rtol=0, atol=1e-14)
    if rotated:
        T = _rotation_blocks(pb.fibres)
        D = (T @ D).tocsr()
        offset = T @ offset
        Bu = (Bu @ T.T).tocsr()
    for M in (D, Np, Nv, Bu, Bp):
        M.sum_duplicates()
        M.sort_indices()
    n_u = space.n_u
    pressure = []
    Xref = space.p2.node_coords.reshape(-1)
    for bc in pb.pressure:
        fnodes, fdofs, quad = facet_quadrature(pb, bc.marker)
        _, X1, X2 = _facet_point_operators(fnodes, quad.N, quad.dN, n_u)
        nf, nfq = fnodes.shape[0], quad.N.shape[0]
        k = np.arange(3)
        brow = np.broadcast_to(fdofs.reshape(-1, 1, 6, 3), (nf, nfq, 6, 3))
        bcol = np.broadcast_to((3 * (np.arange(nf)[:, None] * nfq + np.arange(nfq)[None, :]))[:, :, None, None] + k,
                               brow.shape)
        bval = np.broadcast_to((quad.w[:, None] * quad.N)[None, :, :, None], brow.shape)
        Bnda = sp.csr_matrix((bval.ravel(), (brow.ravel(), bcol.ravel())), shape=(space.n_dofs, 3 * nf * nfq))
        pressure.append(_PressureOperators(bc.key, X1, X2, X1 @ Xref, X2 @ Xref, Bnda))
    springs = {}
    for bc in pb.springs:
        _, fdofs, quad = facet_quadrature(pb, bc.marker)
        Ks = forms.facet_mass(quad, bc.components)
        r = np.broadcast_to(fdofs[:, :, None], Ks.shape).ravel()
        c = np.broadcast_to(fdofs[:, None, :], Ks.shape).ravel()
        S = sp.csr_matrix((Ks.ravel(), (r, c)), shape=(space.n_dofs, space.n_dofs))
        S.sum_duplicates()
        springs[bc.key] = S
    return MechanicsOperators(space.n_dofs, n_u, n_points, pb.free, pb.constrained, D, offset, Np, Nv, Bu, Bp,
                              pressure, springs, rotated)


# --------------------------------------------------------------------------------------------------
# State blocks
# --------------------------------------------------------------------------------------------------
@dataclass
class LiftedStateBlock:
    """The Pyomo block of one lifted load state and handles to its variables (see the module docstring)."""

    key: Any
    block: Any
    builder: "LiftedStateBuilder"
    w: list  # all dofs (Dirichlet dofs fixed)
    stress: list  # P~ (9 per point)
    jm1: list  # J - 1 per point
    nda: list  # n da per pressure facet point (3 each), all pressure conditions
    pressures: dict  # key -> value of this state
    stiffnesses: dict  # spring key -> value of this state
    w0: np.ndarray
    counts: dict = field(default_factory=dict)

    def _full_rows(self) -> tuple[sp.csr_matrix, list]:
        """R_full = M [P~, Jm1, nda, w] over all dofs, and those column variables."""
        ops = self.builder.operators
        n_p = ops.n_dofs - ops.n_u
        blocks = [sp.vstack([ops.Bu, sp.csr_matrix((n_p, 9 * ops.n_points))]),
                  sp.vstack([sp.csr_matrix((ops.n_u, ops.n_points)), ops.Bp])]
        for po in ops.pressure:
            blocks.append(self.pressures[po.key] * po.Bnda)
        S = sp.csr_matrix((ops.n_dofs, ops.n_dofs))
        for key, Sk in ops.springs.items():
            S = S + self.stiffnesses[key] * Sk
        blocks.append(S)
        return sp.hstack(blocks, format="csr"), self.stress + self.jm1 + self.nda + self.w

    def reaction(self, indicator: np.ndarray, name: str = "t"):
        """A variable t = e . R_full(w) (e over all dofs: the consistent reaction of constrained dofs)."""
        M, cols = self._full_rows()
        row = sp.csr_matrix(np.asarray(indicator, float)[None, :]) @ M
        row.sum_duplicates()
        t0 = float((row @ self.builder.column_values(self))[0])
        setattr(self.block, name, pyo.Var(initialize=t0))
        t = getattr(self.block, name)
        coefs, idx = csr_rows(row)[0]
        setattr(self.block, f"{name}_def",
                pyo.Constraint(expr=linear([1.0] + [-c for c in coefs], [t] + [cols[i] for i in idx]) == 0.0))
        self.counts[name] = 1
        return t

    def linear_observation(self, name: str, B: sp.spmatrix, offset=0.0) -> list:
        """Variables y = B w + offset (e.g. segment strains of kind ``grad_u`` or ``deformation``)."""
        y, self.counts[name] = linear_observation(self.block, name, B, self.w, self.w0, offset)
        return y

    def cavity_volume(self, volume, name: str = "V"):
        """A variable V = -1/3 sum_q w_q (x_q - x_0) . (x_,1 x x_,2) (thesis eq. 3.13) of a CavityVolume."""
        ops = self.builder.operators
        blk = self.block
        n_u = ops.n_u
        XV, XV1, XV2 = _facet_point_operators(volume.nodes, volume.N, volume.dN, n_u)
        nvq = volume.nodes.shape[0] * volume.N.shape[0]
        Xref = self.builder.problem.space.p2.node_coords.reshape(-1)
        x_all = Xref + self.w0[:n_u]
        base = np.tile(volume.base_point, nvq)
        xv0, xv10, xv20 = XV @ x_all - base, XV1 @ x_all, XV2 @ x_all
        xv = var_list(blk, f"{name}_x", xv0)
        xv1 = var_list(blk, f"{name}_x1", xv10)
        xv2 = var_list(blk, f"{name}_x2", xv20)
        u = self.w[:n_u]
        n = linear_definitions(blk, f"{name}_x_def", xv, csr_rows(XV), u, XV @ Xref - base)
        n += linear_definitions(blk, f"{name}_x1_def", xv1, csr_rows(XV1), u, XV1 @ Xref)
        n += linear_definitions(blk, f"{name}_x2_def", xv2, csr_rows(XV2), u, XV2 @ Xref)
        wq = np.tile(volume.w, volume.nodes.shape[0])  # facet-major (facet, q)
        V0 = float(-np.sum(wq * np.einsum("ik,ik->i", xv0.reshape(-1, 3),
                                          np.cross(xv10.reshape(-1, 3), xv20.reshape(-1, 3)))) / 3.0)
        setattr(blk, name, pyo.Var(initialize=V0))
        V = getattr(blk, name)
        triple = []
        for f in range(nvq):
            x, a, b = xv[3 * f:3 * f + 3], xv1[3 * f:3 * f + 3], xv2[3 * f:3 * f + 3]
            c = float(wq[f]) / 3.0
            for i, j, kk in ((0, 1, 2), (1, 2, 0), (2, 0, 1)):
                triple.append(c * x[i] * (a[j] * b[kk] - a[kk] * b[j]))
        setattr(blk, f"{name}_def", pyo.Constraint(expr=V + sum(triple) == 0.0))
        self.counts[name] = n + 1
        return V

    def state_vector(self) -> np.ndarray:
        """All dofs w of the state (Dirichlet values included)."""
        return np.array([v.value for v in self.w], dtype=float)

    def equilibrium_duals(self, result) -> np.ndarray:
        """Duals of the equilibrium rows (free-dof order) of a :class:`~cardiac_nlp.nlp.pyomo_ipopt.BridgeResult`."""
        eq = self.block.equilibrium
        row = result.nlp.constraint_rows()
        return np.array([result.duals[row[id(eq[r])]] for r in range(len(eq))])


class LiftedStateBuilder:
    """Builds the Pyomo blocks of the load states of one :class:`MechanicsProblem`.

    Parameters
    ----------
    problem:
        the mechanics problem (mesh, law, fibres, boundary conditions).
    free_fields:
        the law's fields that are optimisation variables; the others are folded into the lifted law at
        their current (constant) values in ``problem.inputs``.
    share_threshold, max_tree:
        lifting parameters (:class:`~cardiac_nlp.nlp.lifting.LiftedPointLaw`).
    """

    formulation = "lifted"

    def __init__(self, problem: MechanicsProblem, free_fields: Sequence[str], *, share_threshold: int = 8,
                 max_tree: int = 60):
        self.problem = problem
        names = problem.model.field_names
        unknown = [f for f in free_fields if f not in names]
        if unknown:
            raise InputError(f"unknown field(s) {unknown} of the law {problem.model.key}", field="controls",
                             fix=f"use {', '.join(names)}")
        fixed = {}
        for f in names:
            if f in free_fields:
                continue
            v = problem.inputs[f]
            if v.size != 1:
                raise InputError(f"field '{f}' is a P1 field: the full space folds only constant fixed fields",
                                 field=f, fix=f"make '{f}' a control or a constant")
            fixed[f] = float(v[0])
        self.law: LiftedPointLaw
        self.law, free = lifted_stress_law(problem.model, fibres=np.eye(3), fixed_fields=fixed,
                                           share_threshold=share_threshold, max_tree=max_tree)
        self.free_fields = tuple(free)  # in the law's order
        self.operators = mechanics_operators(problem)
        ops = self.operators
        self._rows = {"D": csr_rows(ops.D), "Np": csr_rows(ops.Np), "Nv": csr_rows(ops.Nv)}

    def column_values(self, state: LiftedStateBlock) -> np.ndarray:
        """Current values of the columns of :meth:`StateBlock._full_rows`."""
        return np.array([v.value for v in state.stress + state.jm1 + state.nda + state.w], float)

    def add_state(self, blk, key, inputs: Mapping[str, np.ndarray], w0: np.ndarray,
                  fields: Mapping[str, Sequence]) -> LiftedStateBlock:
        """Variables and constraints of one load state in the Pyomo block ``blk``.

        ``inputs``: the state's inputs (Dirichlet values, pressures, spring stiffnesses; the problem's
        ``with_inputs``); ``w0``: its starting state (a forward solution: feasible); ``fields``: for each
        free field, its Pyomo variables (one: a constant, n_vertices: a P1 field) with numeric values.
        """
        pb = self.problem
        ops = self.operators
        law = self.law
        n_pts, n_u = ops.n_points, ops.n_u
        w0 = pb.apply_dirichlet(np.asarray(w0, float), dict(inputs))
        counts: dict[str, int] = {}

        blk.w = pyo.Var(range(ops.n_dofs), initialize=dict(enumerate(w0.tolist())))
        for d in ops.constrained.tolist():
            blk.w[d].fix(float(w0[d]))
        w = [blk.w[d] for d in range(ops.n_dofs)]

        # lifted point values of the free fields (constants are used directly)
        leaves_m, m0 = [], []
        for name in self.free_fields:
            vs = list(fields[name])
            values = np.array([pyo.value(v) for v in vs], float)
            if len(vs) == 1:
                leaves_m.append([vs[0]] * n_pts)
                m0.append(np.full(n_pts, values[0]))
            elif len(vs) == pb.mesh.n_vertices:
                mq0 = ops.Nv @ values
                mq = var_list(blk, f"{name}_q", mq0)
                counts[f"{name}_q"] = linear_definitions(blk, f"{name}_q_def", mq, self._rows["Nv"], vs, 0.0)
                leaves_m.append(mq)
                m0.append(mq0)
            else:
                raise InputError(f"field '{name}' has {len(vs)} variables", field=name,
                                 fix=f"give 1 or {pb.mesh.n_vertices} (one per vertex)")

        F0 = ops.D @ w0[:n_u] + ops.offset
        pq0 = ops.Np @ w0[n_u:]
        aux0, out0 = law.evaluate({"F": F0.reshape(n_pts, 9), "p": pq0[:, None],
                                   "m": np.column_stack(m0) if m0 else np.zeros((n_pts, 0))})
        F = var_list(blk, "F", F0)
        pq = var_list(blk, "pq", pq0)
        n_aux = law.n_aux
        aux = var_list(blk, "aux", aux0.reshape(-1))
        P = var_list(blk, "P", out0[:, :9].reshape(-1))
        Jm1 = var_list(blk, "Jm1", out0[:, 9])
        counts["F"] = linear_definitions(blk, "F_def", F, self._rows["D"], w, ops.offset)
        counts["p"] = linear_definitions(blk, "p_def", pq, self._rows["Np"], w[n_u:], 0.0)

        aux_exprs, P_exprs, J_exprs = [], [], []
        leaves: dict[str, Any] = {}
        for q in range(n_pts):
            A = aux[n_aux * q:n_aux * (q + 1)]
            leaves["F"], leaves["p"] = F[9 * q:9 * q + 9], [pq[q]]
            leaves["m"] = [lm[q] for lm in leaves_m]
            definitions, outputs = law.point_expressions(leaves, A)
            aux_exprs.extend(A[a] - e == 0.0 for a, e in enumerate(definitions))
            P_exprs.extend(P[9 * q + c] - outputs[c] == 0.0 for c in range(9))
            J_exprs.append(Jm1[q] - outputs[9] == 0.0)
        blk.aux_def = pyo.Constraint(range(len(aux_exprs)), rule=lambda b, i: aux_exprs[i])
        blk.P_def = pyo.Constraint(range(len(P_exprs)), rule=lambda b, i: P_exprs[i])
        blk.J_def = pyo.Constraint(range(len(J_exprs)), rule=lambda b, i: J_exprs[i])
        counts.update(aux=len(aux_exprs), P=len(P_exprs), J=len(J_exprs))

        # follower pressure: x_,1, x_,2 (linear) and n da = x_,1 x x_,2 (bilinear) per facet point
        nda_all = []
        pressures = {}
        for k, po in enumerate(ops.pressure):
            pressures[po.key] = float(inputs[po.key][0])
            x10, x20 = po.X1 @ w0[:n_u] + po.X1_ref, po.X2 @ w0[:n_u] + po.X2_ref
            nda0 = np.cross(x10.reshape(-1, 3), x20.reshape(-1, 3)).reshape(-1)
            x1 = var_list(blk, f"x1_{k}", x10)
            x2 = var_list(blk, f"x2_{k}", x20)
            nda = var_list(blk, f"nda_{k}", nda0)
            counts[f"x1_{k}"] = linear_definitions(blk, f"x1_{k}_def", x1, csr_rows(po.X1), w[:n_u], po.X1_ref)
            counts[f"x2_{k}"] = linear_definitions(blk, f"x2_{k}_def", x2, csr_rows(po.X2), w[:n_u], po.X2_ref)
            exprs = []
            for f in range(len(nda) // 3):
                a, b = x1[3 * f:3 * f + 3], x2[3 * f:3 * f + 3]
                for i, j, kk in ((0, 1, 2), (1, 2, 0), (2, 0, 1)):
                    exprs.append(nda[3 * f + i] - (a[j] * b[kk] - a[kk] * b[j]) == 0.0)
            setattr(blk, f"nda_{k}_def", pyo.Constraint(range(len(exprs)), rule=lambda b, i, e=exprs: e[i]))
            counts[f"nda_{k}"] = len(exprs)
            nda_all.extend(nda)
        stiffnesses = {key: float(inputs[key][0]) for key in ops.springs}

        state = LiftedStateBlock(key, blk, self, w, P, Jm1, nda_all, pressures, stiffnesses, w0, counts)
        M, cols = state._full_rows()
        rows = csr_rows(M[ops.free])
        eq_exprs = [linear(coefs, [cols[j] for j in idx]) == 0.0 for coefs, idx in rows]
        blk.equilibrium = pyo.Constraint(range(len(eq_exprs)), rule=lambda b, r: eq_exprs[r])
        counts["equilibrium"] = len(eq_exprs)
        counts["points"] = n_pts
        return state


__all__ = ["LiftedStateBuilder", "LiftedStateBlock", "MechanicsOperators", "mechanics_operators"]
