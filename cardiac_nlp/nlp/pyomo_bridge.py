"""The NLP of a Pyomo model as numpy callbacks: :class:`PyomoNLP`.

``PyomoNLP(model)`` turns the active objective and constraints of a Pyomo model into

    minimise    s * f(x)                 (s = +1 for minimize, -1 for maximize: ``objective_sign``)
    subject to  g_lower <= g(x) <= g_upper
                x_lower <=  x   <= x_upper

where x are the *non-fixed* variables that appear in an active constraint, a grey-box block or the objective
(in order of first appearance), g are the active constraint bodies in the orientation of Pyomo's
``Constraint.to_bounded_expression()`` (the one the NL writer, hence AMPL/IPOPT, uses) followed by the rows of
the active ``ExternalGreyBoxBlock`` s (equalities c(u) = 0, then outputs h(u) - y = 0;
:mod:`cardiac_nlp.nlp.pyomo_greybox`), and fixed variables and mutable Params are constants.  Evaluation goes
through the expression templates of :mod:`cardiac_nlp.nlp.pyomo_templates` (no Python loop over constraints
runs in any callback) and the grey-box models' own callbacks.

The IPOPT driver of such a model lives in :mod:`cardiac_nlp.nlp.pyomo_ipopt`.
"""
from __future__ import annotations

from time import perf_counter

import numpy as np
from pyomo.common.gc_manager import PauseGC
from pyomo.core.base.constraint import Constraint
from pyomo.core.base.objective import Objective

from cardiac_nlp.errors import InputError
from cardiac_nlp.fem.assembly import compact_index
from cardiac_nlp.nlp.pyomo_greybox import GreyBoxRows, greybox_block_type
from cardiac_nlp.nlp.pyomo_templates import (CompiledRows, TemplateCollector, VariableIndex,
                                              scatter_into)


class PyomoNLP:
    """Template-compiled evaluator of a Pyomo model's NLP (independent of any solver).

    Parameters
    ----------
    model:
        a Pyomo block (usually a ``ConcreteModel``).  At most one active ``Objective``; none means a
        feasibility problem (f = 0).
    ungrouped:
        reference mode: every constraint body (and the whole objective) is its own template and is
        not split into summands.  Slow to build; used to test that grouping changes nothing.
    jit:
        compile each non-linear template's mapped kernels with gcc (CasADi JIT): ~0.3 s per kernel
        (three per template) at build, callbacks ~10-30x faster.  Pays off for long or repeated solves
        of one ``PyomoNLP`` (``solve_pyomo`` accepts a prebuilt one).

    Attributes
    ----------
    pyomo_variables, pyomo_constraints:
        the Pyomo ``VarData`` of each column and ``ConstraintData`` of each algebraic row (the first
        ``len(pyomo_constraints)`` rows; the grey-box rows follow, see :attr:`greybox`).
    greybox:
        the :class:`~cardiac_nlp.nlp.pyomo_greybox.GreyBoxRows` of the model's grey-box blocks
        (``greybox.block_rows(block)`` gives a block's row slices).
    objective_component:
        the active ``ObjectiveData`` or ``None``.
    objective_sign:
        +1 (minimize) or -1 (maximize); :meth:`objective` returns ``objective_sign * f(x)``.
    x0, x_lower, x_upper, g_lower, g_upper:
        initial point (variables without a value start at 0) and bounds; infinite bounds are +-inf.
    build_seconds:
        wall time of the construction, broken down in :attr:`build_breakdown`.
    """

    def __init__(self, model, *, ungrouped: bool = False, jit: bool = False):
        with PauseGC():  # the walk allocates millions of small objects over a huge Pyomo heap
            self._build(model, ungrouped, jit)

    def _build(self, model, ungrouped: bool, jit: bool) -> None:
        started = perf_counter()
        self.model = model
        self.ungrouped = ungrouped
        self.objective_component = _active_objective(model)
        self.objective_sign = 1.0 if self.objective_component is None else float(
            int(self.objective_component.sense))

        variable_index = VariableIndex()
        constraint_terms = TemplateCollector(variable_index, ungrouped=ungrouped)
        self.pyomo_constraints = []
        lower_bounds, upper_bounds = [], []
        for con in model.component_data_objects(Constraint, active=True, descend_into=True):
            lower, body, upper = con.to_bounded_expression(True)
            if lower is None and upper is None:
                continue  # no bound: not a constraint for the solver (as in Pyomo's NL writer)
            constraint_terms.add_row(len(self.pyomo_constraints), body)
            self.pyomo_constraints.append(con)
            lower_bounds.append(-np.inf if lower is None else lower)
            upper_bounds.append(np.inf if upper is None else upper)
        greybox_blocks = list(model.component_data_objects(greybox_block_type(), active=True, descend_into=True))
        self.greybox = GreyBoxRows(greybox_blocks, variable_index, len(self.pyomo_constraints))
        lower_bounds.extend([0.0] * self.greybox.n_rows)
        upper_bounds.extend([0.0] * self.greybox.n_rows)
        objective_terms = TemplateCollector(variable_index, ungrouped=ungrouped)
        if self.objective_component is not None:
            objective_terms.add_row(0, self.objective_component.expr)
        self.pyomo_variables = variable_index.variables
        _check_continuous(self.pyomo_variables)
        walked = perf_counter()

        kernel_cache: dict = {}
        self._constraint_rows = CompiledRows(constraint_terms, len(self.pyomo_constraints), self.n,
                                             kernel_cache, jit=jit)
        self._objective_rows = CompiledRows(objective_terms, 1, self.n, kernel_cache, jit=jit)
        compiled = perf_counter()

        self.g_lower = np.asarray(lower_bounds, dtype=np.float64)
        self.g_upper = np.asarray(upper_bounds, dtype=np.float64)
        self._read_variable_data()
        self.greybox.finalize(self.x0)
        self._n_algebraic = len(self.pyomo_constraints)
        self._hessian_maps: tuple | None = None  # (nnz, objective, constraints, grey-box): slices or index arrays
        self.build_breakdown = {"walk_s": walked - started, "compile_s": compiled - walked,
                                "bounds_s": perf_counter() - compiled}
        self.build_seconds = perf_counter() - started

    # -- sizes and diagnostics ---------------------------------------------------------------------
    @property
    def n(self) -> int:
        """Number of NLP variables (non-fixed Pyomo variables in use)."""
        return len(self.pyomo_variables)

    @property
    def m(self) -> int:
        """Number of constraint rows (algebraic, then grey-box)."""
        return len(self.pyomo_constraints) + self.greybox.n_rows

    @property
    def template_counts(self) -> dict[str, int]:
        """Templates, terms and walked nodes (program tokens), for the objective and the constraints."""
        return {"constraint_templates": self._constraint_rows.n_templates,
                "constraint_terms": self._constraint_rows.n_terms,
                "objective_templates": self._objective_rows.n_templates,
                "objective_terms": self._objective_rows.n_terms,
                "nodes": self._constraint_rows.n_tokens + self._objective_rows.n_tokens}

    # -- callbacks ---------------------------------------------------------------------------------
    def objective(self, x: np.ndarray) -> float:
        """``objective_sign * f(x)`` (the value IPOPT minimises)."""
        return self.objective_sign * float(self._objective_rows.values(x)[0])

    def gradient(self, x: np.ndarray) -> np.ndarray:
        """Dense gradient of :meth:`objective`."""
        result = np.zeros(self.n)
        result[self._objective_rows.jacobian_cols] = (
            self.objective_sign * self._objective_rows.jacobian_values(x))
        return result

    def constraints(self, x: np.ndarray) -> np.ndarray:
        """g(x): the rows of :attr:`pyomo_constraints`, then the grey-box rows."""
        if not self.greybox.n_rows:
            return self._constraint_rows.values(x)
        return np.concatenate([self._constraint_rows.values(x), self.greybox.values(x)])

    def jacobian_structure(self) -> tuple[np.ndarray, np.ndarray]:
        """(rows, cols) of the Jacobian non-zeros, fixed for the lifetime of the object."""
        if not self.greybox.n_rows:
            return self._constraint_rows.jacobian_rows, self._constraint_rows.jacobian_cols
        rows, cols = self.greybox.jacobian_structure()
        return (np.concatenate([self._constraint_rows.jacobian_rows, rows]),
                np.concatenate([self._constraint_rows.jacobian_cols, cols]))

    def jacobian(self, x: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """Jacobian non-zeros of g at x, in :meth:`jacobian_structure` order (into ``out`` if given: the
        solver's buffer, without a full-size temporary)."""
        algebraic = self._constraint_rows.jacobian_values(x)
        if out is None:
            out = np.empty(algebraic.size + (self.greybox.nnz_jacobian if self.greybox.n_rows else 0))
        out[:algebraic.size] = algebraic
        if self.greybox.n_rows:
            self.greybox.jacobian_values(x, out=out[algebraic.size:])
        return out

    def hessian_structure(self) -> tuple[np.ndarray, np.ndarray]:
        """(rows, cols), rows >= cols, of the lower triangle of the Lagrangian Hessian: the entries of the
        objective, the algebraic constraints and the grey-box blocks in their own order when no two of
        them share a place (built on each call, nothing of the size of the Hessian is kept), else the
        distinct places in sorted order."""
        layout = self._hessian_structure_maps()
        if isinstance(layout[3], slice):
            parts = self._hessian_entry_parts()
            return (np.concatenate([compact_index(r, self.n) for r, _ in parts]),
                    np.concatenate([compact_index(c, self.n) for _, c in parts]))
        return self._hessian_places

    def hessian(self, x: np.ndarray, lam: np.ndarray, obj_factor: float, curvature: bool = True,
                out: np.ndarray | None = None) -> np.ndarray:
        """Lower-triangular non-zeros of ``obj_factor * Hess(s f) + sum_i lam_i Hess(g_i)`` (without the
        constraints' term if not ``curvature``: the Gauss-Newton Lagrangian Hessian of a least-squares f),
        accumulated into ``out`` if given (the solver's buffer)."""
        nnz, objective_at, constraint_at, greybox_at = self._hessian_structure_maps()
        lam = np.asarray(lam, dtype=float)
        m_alg = self._n_algebraic
        if out is None:
            out = np.zeros(nnz)
        else:
            out[:] = 0.0
        if curvature and _size(constraint_at):
            _place(out, constraint_at, self._constraint_rows.hessian_entries(x, lam[:m_alg]))
        if obj_factor != 0.0 and _size(objective_at):
            weight = np.array([obj_factor * self.objective_sign])
            _place(out, objective_at, self._objective_rows.hessian_entries(x, weight))
        if curvature and self.greybox.n_rows:
            for at, values in self.greybox.hessian_parts(x, lam[m_alg:]):
                _place(out, _part(greybox_at, at, len(values)), values)
        return out

    def objective_hessian_structure(self) -> tuple[np.ndarray, np.ndarray]:
        """(rows, cols), rows >= cols, of the lower triangle of the objective's Hessian alone."""
        if getattr(self, "_objective_hessian_maps", None) is None:
            rows, cols = self._objective_rows.hessian_entry_structure()
            n = max(self.n, 1)
            unique_keys, position = np.unique(rows.astype(np.int64) * n + cols, return_inverse=True)
            self._objective_hessian_maps = (unique_keys // n, unique_keys % n, position)
        rows, cols, _ = self._objective_hessian_maps
        return rows, cols

    def objective_hessian(self, x: np.ndarray, obj_factor: float, out: np.ndarray | None = None) -> np.ndarray:
        """Lower-triangular non-zeros of ``obj_factor * Hess(s f)`` (the constraints' curvature left out:
        a Gauss-Newton Lagrangian Hessian when f is a least-squares misfit of constrained quantities), into
        ``out`` if given."""
        rows, _ = self.objective_hessian_structure()
        position = self._objective_hessian_maps[2]
        if out is None:
            out = np.zeros(rows.size)
        else:
            out[:] = 0.0
        if position.size:
            weight = np.array([obj_factor * self.objective_sign])
            scatter_into(out, position, self._objective_rows.hessian_entries(x, weight))
        return out

    # -- model <-> arrays --------------------------------------------------------------------------
    def refresh(self) -> None:
        """Re-read everything numeric from the model without recompiling.

        Fixed-variable and mutable-Param values, variable bounds and start values, constraint bounds.
        Structural changes (fixing or unfixing a variable, (de)activating components, editing an
        expression) need a new ``PyomoNLP``; fixing/unfixing is detected and raises ``InputError``.
        """
        for var in self.pyomo_variables:
            if var.fixed:
                raise InputError(f"variable {var.name} was fixed after the NLP was built",
                                 fix="build a new PyomoNLP after fixing or unfixing variables")
        self.greybox.check_fixed()
        self._constraint_rows.refresh_parameters()
        self._objective_rows.refresh_parameters()
        for row, con in enumerate(self.pyomo_constraints):
            lower, _, upper = con.to_bounded_expression(True)
            self.g_lower[row] = -np.inf if lower is None else lower
            self.g_upper[row] = np.inf if upper is None else upper
        self._read_variable_data()

    def constraint_rows(self) -> dict[int, int]:
        """``id(ConstraintData)`` -> NLP row of every algebraic constraint (built on first use)."""
        if getattr(self, "_row_of", None) is None:
            self._row_of = {id(con): row for row, con in enumerate(self.pyomo_constraints)}
        return self._row_of

    def load_primal(self, x: np.ndarray) -> None:
        """Write x into the Pyomo variables."""
        for var, val in zip(self.pyomo_variables, np.asarray(x, dtype=float).tolist()):
            var.set_value(val, skip_validation=True)

    def current_x(self) -> np.ndarray:
        """The model's current variable values (None -> 0)."""
        return np.array([0.0 if v.value is None else v.value for v in self.pyomo_variables], dtype=float)

    # -- internals ---------------------------------------------------------------------------------
    def _read_variable_data(self) -> None:
        bounds = [var.bounds for var in self.pyomo_variables]
        self.x_lower = np.array([-np.inf if lb is None else lb for lb, _ in bounds], dtype=float)
        self.x_upper = np.array([np.inf if ub is None else ub for _, ub in bounds], dtype=float)
        self.x0 = self.current_x()

    def _hessian_entry_parts(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """(rows, cols) of the Hessian entries of the objective, the algebraic constraints and the grey-box
        blocks, duplicates included (the templates bind their Hessian buffers on this call)."""
        return [self._objective_rows.hessian_entry_structure(), self._constraint_rows.hessian_entry_structure(),
                self.greybox.hessian_structure()]

    def _hessian_structure_maps(self):
        """(nnz, where the objective's, the constraints' and the grey-box's entries go): a slice of the
        structure when every entry of the three has its own place, else an index array per entry into the
        sorted distinct places (:attr:`_hessian_places`)."""
        if self._hessian_maps is None:
            parts = self._hessian_entry_parts()
            n = max(self.n, 1)
            keys = np.concatenate([r.astype(np.int64) * n + c for r, c in parts])
            sizes = [r.size for r, _ in parts]
            del parts
            unique_keys, position = np.unique(keys, return_inverse=True)
            del keys
            ends = np.cumsum(sizes).tolist()
            if unique_keys.size == position.size:
                self._hessian_maps = (int(position.size),) + tuple(slice(e - s, e) for s, e in zip(sizes, ends))
                return self._hessian_maps
            position = compact_index(position, unique_keys.size)
            self._hessian_places = (compact_index(unique_keys // n, n), compact_index(unique_keys % n, n))
            self._hessian_maps = (int(unique_keys.size),) + tuple(position[e - s:e] for s, e in zip(sizes, ends))
        return self._hessian_maps


def _size(where) -> int:
    return where.stop - where.start if isinstance(where, slice) else where.size


def _part(where, at: int, size: int):
    """The places of entries ``at`` .. ``at + size`` of a part placed at ``where`` (slice or index array)."""
    if isinstance(where, slice):
        return slice(where.start + at, where.start + at + size)
    return where[at:at + size]


def _place(out: np.ndarray, where, values: np.ndarray) -> None:
    """``out[where] += values``: ``where`` a slice (distinct places in order) or an index array (summed)."""
    if isinstance(where, slice):
        out[where] += values
    else:
        scatter_into(out, where, values)


def _active_objective(model):
    objectives = list(model.component_data_objects(Objective, active=True, descend_into=True))
    if len(objectives) > 1:
        raise InputError(f"{len(objectives)} active objectives", field="Objective",
                         fix="deactivate all but one objective")
    return objectives[0] if objectives else None


def _check_continuous(variables) -> None:
    discrete = [v.name for v in variables if not v.is_continuous()]
    if discrete:
        raise InputError(f"{len(discrete)} integer/binary variables (e.g. {discrete[0]}) in an NLP",
                         field="Var", fix="relax their domain to Reals or fix them")


__all__ = ["PyomoNLP"]
