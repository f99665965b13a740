"""Full-space state blocks whose equilibrium rows are a Pyomo grey-box block served by the element kernels.

The variables of a full-space fit built here are the states and the controls only::

    min_{m, w_1..w_K}  J(y_1(w_1, m), .., y_K(w_K, m), m)
    s.t.               R_F(w_k, m) = 0,      k = 1..K         (one grey-box block per mechanics problem)

:class:`StateBuilder` collects the load states of one :class:`~cardiac_nlp.mechanics.problem.MechanicsProblem`
(:meth:`StateBuilder.add_state`: the state's dofs as a Pyomo ``Var`` in the caller's block, Dirichlet dofs
fixed at the prescribed values) and their nonlinear observations, then :meth:`StateBuilder.attach` adds one
``ExternalGreyBoxBlock`` (Pyomo's grey-box interface, served to IPOPT by the bridge,
:mod:`cardiac_nlp.nlp.pyomo_greybox`) holding

* equality rows: the free residual rows R_F(w_k, m) of every state,
* outputs: the consistent reactions t = e . R_full(w_k, m) of :meth:`StateBlock.reaction` and the cavity
  volumes of :meth:`StateBlock.cavity_volume`,

with values, Jacobians and the Lagrangian Hessian from :class:`~cardiac_nlp.mechanics.state_batch.StateBatch`
-- the forward solver's compiled point kernels plus their second derivatives, for all states together.
Linear observations (:meth:`StateBlock.linear_observation`, e.g. segment strains) are plain linear Pyomo
constraints on the state variables.

Controls enter as the Pyomo variables given in ``fields`` (shared by all states) or, with
``parameter_copies=True``, as per-state copies m_k with linking rows m_k - m = 0: the KKT matrix is then
block-diagonal per state plus the linking rows, instead of having dense control columns over all states.

With the bridge's dual convention the duals of a state's equilibrium rows solve K_FF^T y = dJ/dw_F: they are
the reduced path's adjoint states (:meth:`StateBlock.equilibrium_duals`).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

import numpy as np
import pyomo.environ as pyo
import scipy.sparse as sp
from pyomo.contrib.pynumero.interfaces.external_grey_box import ExternalGreyBoxBlock, ExternalGreyBoxModel

from ..errors import InputError
from ..fem.assembly import SparseAssembler, compact_index
from ..mechanics.problem import MechanicsProblem
from ..mechanics.state_batch import StateBatch
from .pyomo_linear import linear_observation, var_list


@dataclass
class _Output:
    state: int
    kind: str  # "reaction" | "volume"
    var: Any
    e: np.ndarray | None = None
    volume: Any = None


@dataclass
class StateBlock:
    """One load state: its Pyomo block, dof variables and observation handles (see the module docstring)."""

    key: Any
    block: Any
    builder: "StateBuilder"
    index: int  # position in the builder
    w: list  # VarData of all dofs (Dirichlet dofs fixed)
    controls: list  # VarData of the control entries this state uses (shared or copies)
    inputs: dict
    w0: np.ndarray
    counts: dict = field(default_factory=dict)

    def reaction(self, indicator: np.ndarray, name: str = "t"):
        """A variable t = e . R_full(w, m) (e over all dofs: the consistent reaction of constrained dofs).

        Its value is set when the grey-box block is attached (all states' reactions in one evaluation).
        """
        e = np.asarray(indicator, float).reshape(-1)
        if e.shape != (self.builder.problem.space.n_dofs,):
            raise InputError(f"reaction indicator has {e.size} entries", field=name,
                             fix=f"give one per dof ({self.builder.problem.space.n_dofs})")
        t = self._output_var(name, 0.0)
        self.builder._register(_Output(self.index, "reaction", t, e=e))
        self.counts[name] = 1
        return t

    def cavity_volume(self, volume, name: str = "V"):
        """A variable V = V(w) of a :class:`~cardiac_nlp.mechanics.observations.CavityVolume` (eq. 3.13)."""
        V = self._output_var(name, float(volume.value(self.w0)))
        self.builder._register(_Output(self.index, "volume", V, volume=volume))
        self.counts[name] = 1
        return V

    def linear_observation(self, name: str, B: sp.spmatrix, offset=0.0) -> list:
        """Variables y = B w + offset (e.g. segment strains of kind ``grad_u`` or ``deformation``)."""
        y, self.counts[name] = linear_observation(self.block, name, B, self.w, self.w0, offset)
        return y

    def _output_var(self, name: str, value: float):
        self.builder._check_open()
        setattr(self.block, name, pyo.Var(initialize=value))
        return getattr(self.block, name)

    def state_vector(self) -> np.ndarray:
        """All dofs w of the state (Dirichlet values included)."""
        return np.array([v.value for v in self.w], dtype=float)

    def equilibrium_duals(self, result) -> np.ndarray:
        """Duals of the state's equilibrium rows (free-dof order) of a
        :class:`~cardiac_nlp.nlp.pyomo_ipopt.BridgeResult`."""
        eq, _ = result.nlp.greybox.block_rows(self.builder.block)
        nf = self.builder.problem.n_free
        return np.asarray(result.duals[eq][self.index * nf:(self.index + 1) * nf], float)


class StateBuilder:
    """Builds the load states of one :class:`MechanicsProblem` and their grey-box equilibrium block.

    Parameters
    ----------
    problem:
        the mechanics problem (mesh, law, fibres, boundary conditions).
    free_fields:
        the law's fields that are optimisation variables; the others keep their values in each state's
        inputs (constants or P1 fields).
    parameter_copies:
        give every state its own copy of the controls, linked to the shared ones (module docstring).
    """

    formulation = "greybox"

    def __init__(self, problem: MechanicsProblem, free_fields: Sequence[str], *, parameter_copies: bool = False):
        names = problem.model.field_names
        unknown = [f for f in free_fields if f not in names]
        if unknown:
            raise InputError(f"unknown field(s) {unknown} of the law {problem.model.key}", field="controls",
                             fix=f"use {', '.join(names)}")
        self.problem = problem
        self.free_fields = tuple(f for f in names if f in free_fields)  # in the law's order
        self.parameter_copies = bool(parameter_copies)
        self.states: list[StateBlock] = []
        self.outputs: list[_Output] = []
        self.control_sizes: dict[str, int] | None = None
        self.control_slices: dict[str, slice] = {}
        self.block = None  # the ExternalGreyBoxBlock once attached
        self.batch: StateBatch | None = None
        self.model: EquilibriumGreyBox | None = None

    def _check_open(self) -> None:
        if self.block is not None:
            raise InputError("the grey-box block of these states is already attached", field="states",
                             fix="add states and observations before building the FullSpaceNLP")

    def _register(self, output: _Output) -> None:
        self._check_open()
        self.outputs.append(output)

    def add_state(self, blk, key, inputs: Mapping[str, np.ndarray], w0: np.ndarray,
                  fields: Mapping[str, Sequence]) -> StateBlock:
        """The variables of one load state in the Pyomo block ``blk``.

        ``inputs``: the state's inputs (Dirichlet values, pressures, spring stiffnesses; the problem's
        ``with_inputs``); ``w0``: its starting state; ``fields``: for each free field, its Pyomo variables
        (one: a constant, n_vertices: a P1 field) with numeric values.
        """
        self._check_open()
        pb = self.problem
        inputs = pb.with_inputs(dict(inputs))
        w0 = pb.apply_dirichlet(np.asarray(w0, float), inputs)
        sizes = {}
        controls = []
        for name in self.free_fields:
            vs = list(fields[name])
            if len(vs) not in (1, pb.mesh.n_vertices):
                raise InputError(f"field '{name}' has {len(vs)} variables", field=name,
                                 fix=f"give 1 or {pb.mesh.n_vertices} (one per vertex)")
            sizes[name] = len(vs)
            controls.extend(vs)
        if self.control_sizes is None:
            self.control_sizes = sizes
            offset = 0
            for name, n in sizes.items():
                self.control_slices[name] = slice(offset, offset + n)
                offset += n
        elif sizes != self.control_sizes:
            raise InputError(f"state {key!r} has control sizes {sizes}, the others {self.control_sizes}",
                             field="fields", fix="give every state the same control fields")
        counts: dict[str, int] = {}
        w = var_list(blk, "w", w0)
        for d in pb.constrained.tolist():
            w[d].fix()
        if self.parameter_copies and controls:
            values = [pyo.value(v) for v in controls]
            copies = var_list(blk, "m", values)
            blk.m_link = pyo.Constraint(range(len(copies)), rule=lambda b, i: copies[i] - controls[i] == 0.0)
            counts["copies"] = len(copies)
            controls = copies
        counts["equilibrium"] = pb.n_free
        state = StateBlock(key, blk, self, len(self.states), w, controls, dict(inputs), w0, counts)
        self.states.append(state)
        return state

    def attach(self, model, name: str):
        """Add the grey-box block ``name`` of all states and outputs to ``model`` (once)."""
        if self.block is not None:
            return self.block
        if not self.states:
            raise InputError("no state to attach", field="states", fix="add states first")
        functionals = [(o.state, o.e) for o in self.outputs if o.kind == "reaction"]
        self.batch = StateBatch(self.problem, [s.inputs for s in self.states], self.control_sizes or {},
                                functionals=functionals)
        self.model = EquilibriumGreyBox(self)
        inputs = [v for s in self.states for v in s.w] + self.model.control_vars
        blk = ExternalGreyBoxBlock()
        model.add_component(name, blk)
        blk.set_external_model(self.model, inputs=inputs, outputs=[o.var for o in self.outputs])
        self.block = blk
        self.model.set_input_values(np.array([v.value for v in inputs], float))
        for o, y in zip(self.outputs, self.model.evaluate_outputs().tolist()):
            o.var.set_value(y)  # start on the outputs' definitions
        return blk


class EquilibriumGreyBox(ExternalGreyBoxModel):
    """The grey-box model of a :class:`StateBuilder`'s states (see the module docstring).

    Inputs: all dofs of state 0, .., K-1 (Dirichlet dofs are fixed variables, hence constants), then the
    distinct control variables.  Equality rows: the free rows of every state.  Outputs: the builder's
    reactions and volumes in registration order.  The Hessian of the Lagrangian of all rows comes from one
    evaluation (:meth:`evaluate_hessian_lagrangian`); the split Pyomo methods are provided as well.
    ``jacobian_equality_values`` writes into the solver's buffer (``fills_buffers``).
    """

    fills_buffers = True

    def __init__(self, builder: StateBuilder):
        self.builder = builder
        batch = self.batch = builder.batch
        pb = builder.problem
        K, n_dofs, nf, n_m = batch.K, batch.n_dofs, batch.n_free, batch.n_m
        # distinct control variables and the input position of every state's control entry
        self.control_vars: list = []
        position: dict[int, int] = {}
        m_index = np.zeros((K, n_m), dtype=np.int64)
        for k, st in enumerate(builder.states):
            for j, v in enumerate(st.controls):
                if id(v) not in position:
                    position[id(v)] = K * n_dofs + len(self.control_vars)
                    self.control_vars.append(v)
                m_index[k, j] = position[id(v)]
        self.m_index = m_index
        self.n_in = K * n_dofs + len(self.control_vars)
        # batch column -> input position
        free = pb.free
        self.colmap = compact_index(np.concatenate([(np.arange(K)[:, None] * n_dofs + free[None, :]).ravel(),
                                                    m_index.ravel()]), self.n_in)
        # outputs: reactions are the batch's functionals (in order), volumes are evaluated here
        self.outputs = builder.outputs
        reaction_rank = {}
        for i, o in enumerate(self.outputs):
            if o.kind == "reaction":
                reaction_rank[len(reaction_rank)] = i
        fun_rows, fun_cols = batch.functional_structure()
        out_rows = [compact_index([reaction_rank[r] for r in (fun_rows - K * nf).tolist()], len(self.outputs))]
        out_cols = [self.colmap[fun_cols]]
        self._volumes = []
        free_mask = pb.free_mask
        for i, o in enumerate(self.outputs):
            if o.kind != "volume":
                continue
            dofs = np.unique(o.volume.dofs)
            dofs = dofs[free_mask[dofs]]
            asm = SparseAssembler(o.volume.dofs, o.volume.dofs, (n_dofs, n_dofs), free_mask, free_mask)
            indptr = np.asarray(asm.indptr, np.int64)
            hr = free[np.repeat(np.arange(indptr.size - 1), np.diff(indptr))]
            hc = free[np.asarray(asm.indices, np.int64)]
            lower = hr >= hc
            base = o.state * n_dofs
            self._volumes.append((i, o, dofs, asm, lower, base + hr[lower], base + hc[lower]))
            out_rows.append(compact_index(np.full(dofs.size, i), len(self.outputs)))
            out_cols.append(compact_index(base + dofs, self.n_in))
        self._jac_out = (np.concatenate(out_rows), np.concatenate(out_cols))
        self._u = np.zeros(self.n_in)
        self._lam_eq = np.zeros(K * nf)
        self._lam_out = np.zeros(len(self.outputs))
        self.stats = {"evaluations": 0, "jacobians": 0, "hessians": 0}

    # -- structures (read by the bridge instead of evaluating at the start) ---------------------------
    # (built on each call from the batch's one-state pattern: the bridge asks once per solve, and a model of
    # many states does not hold millions of coordinates beside the solver's copy)
    def _equality_structure(self):
        rows, cols = self.batch.equality_structure()
        return rows, self.colmap[cols]

    def jacobian_structure(self):
        """((equality rows, cols), (output rows, cols)) over the inputs."""
        return self._equality_structure(), self._jac_out

    def hessian_structure(self):
        """(rows, cols) of :meth:`evaluate_hessian_lagrangian`, lower triangle over the inputs."""
        hr, hc = self.batch.hessian_structure()
        hr, hc = self.colmap[hr], self.colmap[hc]
        rows = [np.maximum(hr, hc)] + [compact_index(v[5], self.n_in) for v in self._volumes]
        cols = [np.minimum(hr, hc)] + [compact_index(v[6], self.n_in) for v in self._volumes]
        del hr, hc
        return np.concatenate(rows), np.concatenate(cols)

    # -- Pyomo grey-box interface ----------------------------------------------------------------------
    def input_names(self):
        return list(range(self.n_in))

    def equality_constraint_names(self):
        # a range, not a list: Pyomo keeps the names, and a list of them is 1.8 MB at N = 3 of the shear cube
        return range(self.batch.K * self.batch.n_free)

    def output_names(self):
        return list(range(len(self.outputs)))

    def set_input_values(self, input_values):
        self._u = np.asarray(input_values, float)

    def set_equality_constraint_multipliers(self, eq_con_multiplier_values):
        self._lam_eq = np.asarray(eq_con_multiplier_values, float)

    def set_output_constraint_multipliers(self, output_con_multiplier_values):
        self._lam_out = np.asarray(output_con_multiplier_values, float)

    def _states(self):
        b = self.batch
        W = self._u[:b.K * b.n_dofs].reshape(b.K, b.n_dofs)
        M = self._u[self.m_index] if b.n_m else np.zeros((b.K, 0))
        return W, M

    def evaluate_equality_constraints(self):
        self.stats["evaluations"] += 1
        return self.batch.free_residuals(*self._states()).reshape(-1)

    def evaluate_outputs(self):
        W, M = self._states()
        out = np.zeros(len(self.outputs))
        reactions = [i for i, o in enumerate(self.outputs) if o.kind == "reaction"]
        if reactions:
            out[reactions] = self.batch.functional_values(W, M)
        for i, o, *_ in self._volumes:
            out[i] = o.volume.value(W[o.state])
        return out

    def jacobian_equality_values(self, out: np.ndarray | None = None):
        """The values of :meth:`evaluate_jacobian_equality_constraints` in the declared order (written into
        ``out`` if given: ``fills_buffers``)."""
        self.stats["jacobians"] += 1
        return self.batch.equality_jacobian(*self._states(), out=out)

    def jacobian_output_values(self):
        """The values of :meth:`evaluate_jacobian_outputs` in the declared order."""
        W, M = self._states()
        parts = [self.batch.functional_jacobian(W, M)]
        for _, o, dofs, *_ in self._volumes:
            parts.append(o.volume.gradient(W[o.state])[dofs])
        return np.concatenate(parts)

    def hessian_lagrangian_values(self):
        """The values of :meth:`evaluate_hessian_lagrangian` in the declared order."""
        return np.concatenate([values for _, values in self.hessian_lagrangian_parts()])

    def hessian_lagrangian_parts(self):
        """(offset, values): :meth:`hessian_lagrangian_values` state by state (the batch's states, then the
        volumes), for a solver that scatters them without the whole array."""
        self.stats["hessians"] += 1
        W, M = self._states()
        b = self.batch
        mu = np.array([self._lam_out[i] for i, o in enumerate(self.outputs) if o.kind == "reaction"])
        Lam = b.multipliers(self._lam_eq.reshape(b.K, b.n_free), mu)
        yield from b.hessian_parts(W, M, Lam)
        at = b.K * b.hess_entries_per_state
        for i, o, _, asm, lower, _, _ in self._volumes:
            values = self._lam_out[i] * asm.matrix(o.volume.hessian_blocks(W[o.state])).data[lower]
            yield at, values
            at += values.size

    def evaluate_jacobian_equality_constraints(self):
        return sp.coo_matrix((self.jacobian_equality_values(), self._equality_structure()),
                             shape=(self.batch.K * self.batch.n_free, self.n_in))

    def evaluate_jacobian_outputs(self):
        return sp.coo_matrix((self.jacobian_output_values(), self._jac_out), shape=(len(self.outputs), self.n_in))

    def evaluate_hessian_lagrangian(self):
        """sum_i lam_eq,i Hess c_i + sum_o lam_out,o Hess h_o over the inputs (lower triangle)."""
        return sp.coo_matrix((self.hessian_lagrangian_values(), self.hessian_structure()),
                             shape=(self.n_in, self.n_in))

    def evaluate_hessian_equality_constraints(self):
        lam_out = self._lam_out
        self._lam_out = np.zeros_like(lam_out)
        try:
            return self.evaluate_hessian_lagrangian()
        finally:
            self._lam_out = lam_out

    def evaluate_hessian_outputs(self):
        lam_eq = self._lam_eq
        self._lam_eq = np.zeros_like(lam_eq)
        try:
            return self.evaluate_hessian_lagrangian()
        finally:
            self._lam_eq = lam_eq


__all__ = ["StateBuilder", "StateBlock", "EquilibriumGreyBox"]
