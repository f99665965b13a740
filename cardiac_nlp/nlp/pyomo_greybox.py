"""Pyomo grey-box blocks in the bridge's NLP: rows whose values and derivatives come from Python callbacks.

A Pyomo ``ExternalGreyBoxBlock`` (``pyomo.contrib.pynumero.interfaces.external_grey_box``) holds an
``ExternalGreyBoxModel`` with inputs u (Pyomo variables), equality rows c(u) = 0 and outputs y = h(u).
PyNumero serves such blocks to its own IPOPT interface through the AMPL solver library; here
:class:`GreyBoxRows` serves them to :class:`~cardiac_nlp.nlp.pyomo_bridge.PyomoNLP` instead, beside the
template-compiled algebraic rows.  Each block contributes, in this order,

    c(u)      = 0        (``evaluate_equality_constraints``; Jacobian ``evaluate_jacobian_equality_constraints``)
    h(u) - y  = 0        (``evaluate_outputs``; Jacobian ``evaluate_jacobian_outputs`` and -1 on y)

-- PyNumero's orientation, so a row's dual follows the bridge's convention ``grad f = sum_i dual_i grad
body_i`` with body c(u) or h(u) - y.  The Lagrangian Hessian is ``evaluate_hessian_equality_constraints``
+ ``evaluate_hessian_outputs`` after ``set_equality_constraint_multipliers`` /
``set_output_constraint_multipliers`` (lower triangles over the inputs); a model may instead offer
``evaluate_hessian_lagrangian()`` returning their sum from one evaluation, which is then used.

Structures come from the model's optional ``jacobian_structure()`` (``((eq_rows, eq_cols), (out_rows,
out_cols))`` over the inputs) and ``hessian_structure()`` (``(rows, cols)``, lower triangle) or else from one
evaluation at the start point (Hessian with unit multipliers), and must stay fixed: later matrices with the
same (row, col) arrays are used as they are, others are mapped entry by entry into the structure (an entry
outside it is an error).  Declared structures are not held here but asked for again when the solver needs
them (once per solve).  A model that declares its structures may also offer their values alone, in the
declared order, without building matrices: ``jacobian_equality_values()``, ``jacobian_output_values()`` and
``hessian_lagrangian_values()`` (after the multipliers are set); the bridge then uses those.  Fixed input
variables are constants: their values are passed to the model and their columns dropped.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from cardiac_nlp.errors import InputError
from cardiac_nlp.fem.assembly import compact_index


def greybox_block_type():
    """Pyomo's ``ExternalGreyBoxBlock`` class."""
    from pyomo.contrib.pynumero.interfaces.external_grey_box import ExternalGreyBoxBlock

    return ExternalGreyBoxBlock


def _coo(matrix, shape) -> sp.coo_matrix:
    if matrix is None:
        return sp.coo_matrix(shape)
    m = matrix if isinstance(matrix, sp.coo_matrix) else sp.coo_matrix(matrix)
    if m.shape != shape:
        raise InputError(f"grey-box matrix has shape {m.shape}, expected {shape}", field="ExternalGreyBoxModel",
                         fix="return matrices over (rows, inputs) of the model")
    return m


def _declared(provider, shape) -> "_FixedStructure":
    """The structure a model declares: fetched from ``provider()`` -> (rows, cols) whenever it is needed."""
    return _FixedStructure(None, None, shape[1], provider)


class _FixedStructure:
    """Maps the entries of a model's COO matrices onto the structure seen at the start.

    Either the (row, col) arrays taken from a matrix at the start, or a model's declared structure, which is
    not held here but fetched from the model when needed (a model of many states builds its coordinates on
    request).  The sorted keys that map a differently ordered matrix are built on the first such matrix only.
    """

    def __init__(self, row, col, ncols: int, provider=None):
        self._row, self._col = row, col
        self._provider = provider
        self._ncols = ncols
        self._sorted = self._keys = None
        self.keep: np.ndarray | None = None  # entries whose columns are not fixed inputs (None: all)
        self.nnz = 0  # entries kept (set with ``keep``)

    @classmethod
    def of(cls, matrix: sp.coo_matrix) -> "_FixedStructure":
        return cls(np.asarray(matrix.row).copy(), np.asarray(matrix.col).copy(), matrix.shape[1])

    @property
    def declared(self) -> bool:
        """Whether this is a model's declared structure (its values may come in that order alone)."""
        return self._provider is not None

    def coordinates(self) -> tuple[np.ndarray, np.ndarray]:
        if self._provider is None:
            return self._row, self._col
        return tuple(np.asarray(a) for a in self._provider())

    def data(self, matrix: sp.coo_matrix) -> np.ndarray:
        """``matrix``'s values in start-structure order (duplicates summed)."""
        row, col = self.coordinates()
        if matrix.row is row or (matrix.row.shape == row.shape and np.array_equal(matrix.row, row)
                                 and np.array_equal(matrix.col, col)):
            return np.asarray(matrix.data, float)
        if self._keys is None:
            keys = row.astype(np.int64) * self._ncols + col
            self._sorted = np.argsort(keys, kind="stable")
            self._keys = keys[self._sorted]
        keys = matrix.row.astype(np.int64) * self._ncols + matrix.col
        pos = np.searchsorted(self._keys, keys)
        pos = np.minimum(pos, self._keys.size - 1)
        if keys.size and (self._keys.size == 0 or np.any(self._keys[pos] != keys)):
            raise InputError("a grey-box model changed its sparsity structure", field="ExternalGreyBoxModel",
                             fix="return every structurally non-zero entry (zeros included) at every call")
        out = np.zeros(row.size)
        np.add.at(out, self._sorted[pos], np.asarray(matrix.data, float))
        return out


def _kept(mask: np.ndarray) -> np.ndarray | None:
    """Positions of the True entries of ``mask``, or None when all are (no copy needed)."""
    return None if mask.all() else np.flatnonzero(mask)


def _take(values: np.ndarray, keep: np.ndarray | None) -> np.ndarray:
    return values if keep is None else values[keep]


@dataclass
class _Block:
    block: object
    model: object
    inputs: list  # VarData
    outputs: list  # VarData
    input_cols: np.ndarray  # NLP column per input, -1 if fixed
    output_cols: np.ndarray
    row0: int  # first NLP row of the block
    n_eq: int
    n_out: int
    fixed_values: np.ndarray | None = None  # current values of the fixed inputs
    jac_eq: _FixedStructure | None = None
    jac_out: _FixedStructure | None = None
    declared_jacobian: bool = False  # the model declares its Jacobian structure (fetched from it on request)
    hess: list | None = None  # [(_FixedStructure, kind)] kind: "lagrangian" | "eq" | "out"


class GreyBoxRows:
    """The rows of all active grey-box blocks of a model (see the module docstring).

    ``blocks``: the ``ExternalGreyBoxBlockData`` s; ``variable_index``: the bridge's
    :class:`~cardiac_nlp.nlp.pyomo_templates.VariableIndex` (their inputs and outputs get columns);
    ``row0``: NLP row of the first grey-box row.  :meth:`finalize` (after every column is known) takes the
    structures at the start point.
    """

    def __init__(self, blocks, variable_index, row0: int):
        self.blocks: list[_Block] = []
        row = row0
        for blk in blocks:
            model = blk.get_external_model()
            if model is None:
                continue
            inputs = list(blk.inputs.values())
            outputs = list(blk.outputs.values()) if blk.outputs is not None else []
            if any(v.fixed for v in outputs):
                raise InputError(f"an output of the grey-box block {blk.name} is fixed", field=blk.name,
                                 fix="constrain outputs with constraints, not by fixing them")
            in_cols = [-1 if v.fixed else variable_index.column(v) for v in inputs]
            out_cols = [variable_index.column(v) for v in outputs]
            in_cols, out_cols = (compact_index(c, len(variable_index)) for c in (in_cols, out_cols))
            n_eq, n_out = model.n_equality_constraints(), model.n_outputs()
            self.blocks.append(_Block(blk, model, inputs, outputs, in_cols, out_cols, row, n_eq, n_out))
            row += n_eq + n_out
        self.row0 = row0
        self.n_rows = row - row0

    # -- structures --------------------------------------------------------------------------------
    def finalize(self, x0: np.ndarray) -> None:
        """Take the Jacobian and Hessian structures at the start point ``x0``."""
        self.read_fixed_values()
        for b in self.blocks:
            self._set_inputs(b, x0)
            n_in = len(b.inputs)
            keep_col = b.input_cols >= 0
            b.declared_jacobian = hasattr(b.model, "jacobian_structure")
            declared = b.model.jacobian_structure() if b.declared_jacobian else None
            if b.n_eq:
                b.jac_eq = (_declared(lambda m=b.model: m.jacobian_structure()[0], (b.n_eq, n_in)) if declared
                            else _FixedStructure.of(_coo(b.model.evaluate_jacobian_equality_constraints(),
                                                         (b.n_eq, n_in))))
                col = np.asarray(declared[0][1]) if declared else b.jac_eq.coordinates()[1]
                b.jac_eq.keep = _kept(keep_col[col])
                b.jac_eq.nnz = col.size if b.jac_eq.keep is None else b.jac_eq.keep.size
            if b.n_out:
                b.jac_out = (_declared(lambda m=b.model: m.jacobian_structure()[1], (b.n_out, n_in)) if declared
                             else _FixedStructure.of(_coo(b.model.evaluate_jacobian_outputs(), (b.n_out, n_in))))
                col = np.asarray(declared[1][1]) if declared else b.jac_out.coordinates()[1]
                b.jac_out.keep = _kept(keep_col[col])
                b.jac_out.nnz = col.size if b.jac_out.keep is None else b.jac_out.keep.size
            del declared
            b.hess = []
            if hasattr(b.model, "hessian_structure") and hasattr(b.model, "evaluate_hessian_lagrangian"):
                hessians = [("lagrangian", _declared(b.model.hessian_structure, (n_in, n_in)))]
            else:
                hessians = [(kind, _FixedStructure.of(_coo(H, (n_in, n_in))))
                            for kind, H in self._hessians(b, np.ones(b.n_eq), np.ones(b.n_out))]
            for kind, st in hessians:
                b.hess.append((st, kind))
                row, col = st.coordinates()
                st.keep = _kept(keep_col[row] & keep_col[col])
                st.nnz = row.size if st.keep is None else st.keep.size
                del row, col
        self.nnz_jacobian = sum((b.jac_eq.nnz if b.n_eq else 0) + (b.jac_out.nnz + b.n_out if b.n_out else 0)
                                for b in self.blocks)

    def jacobian_structure(self) -> tuple[np.ndarray, np.ndarray]:
        """(rows, cols) of every Jacobian entry (built on each call: the caller hands them to the solver
        once, and the blocks' own structures are not copied in between)."""
        jr, jc = [], []
        for b in self.blocks:
            declared = b.model.jacobian_structure() if b.declared_jacobian else None  # once for both parts
            if b.n_eq:
                row, col = (np.asarray(a) for a in declared[0]) if declared else b.jac_eq.coordinates()
                jr.append(b.row0 + _take(row, b.jac_eq.keep))
                jc.append(b.input_cols[_take(col, b.jac_eq.keep)])
            if b.n_out:
                row, col = (np.asarray(a) for a in declared[1]) if declared else b.jac_out.coordinates()
                jr.append(b.row0 + b.n_eq + _take(row, b.jac_out.keep))
                jc.append(b.input_cols[_take(col, b.jac_out.keep)])
                jr.append(compact_index(b.row0 + b.n_eq + np.arange(b.n_out), b.row0 + b.n_eq + b.n_out))
                jc.append(b.output_cols)
            del declared
        empty = np.zeros(0, dtype=np.int64)
        return (np.concatenate(jr), np.concatenate(jc)) if jr else (empty, empty)

    def hessian_structure(self) -> tuple[np.ndarray, np.ndarray]:
        """(rows, cols) with rows >= cols of every Hessian entry (duplicates allowed; built on each call)."""
        hr, hc = [], []
        for b in self.blocks:
            for st, _ in b.hess:
                row, col = st.coordinates()
                r, c = b.input_cols[_take(row, st.keep)], b.input_cols[_take(col, st.keep)]
                del row, col
                hr.append(np.maximum(r, c))
                hc.append(np.minimum(r, c))
                del r, c
        empty = np.zeros(0, dtype=np.int64)
        return (np.concatenate(hr), np.concatenate(hc)) if hr else (empty, empty)

    # -- evaluation --------------------------------------------------------------------------------
    def read_fixed_values(self) -> None:
        """Re-read the values of the fixed inputs (at the start and on the bridge's refresh)."""
        for b in self.blocks:
            fixed = np.flatnonzero(b.input_cols < 0)
            b.fixed_values = (fixed, np.array([b.inputs[i].value for i in fixed.tolist()], float))

    def _set_inputs(self, b: _Block, x: np.ndarray) -> None:
        cols = b.input_cols
        values = x[np.maximum(cols, 0)]
        fixed, fixed_values = b.fixed_values
        values[fixed] = fixed_values
        b.model.set_input_values(values)

    @staticmethod
    def _set_multipliers(b: _Block, lam_eq: np.ndarray, lam_out: np.ndarray) -> None:
        if b.n_eq:
            b.model.set_equality_constraint_multipliers(lam_eq)
        if b.n_out:
            b.model.set_output_constraint_multipliers(lam_out)

    def _hessians(self, b: _Block, lam_eq: np.ndarray, lam_out: np.ndarray):
        self._set_multipliers(b, lam_eq, lam_out)
        if hasattr(b.model, "evaluate_hessian_lagrangian"):
            return [("lagrangian", b.model.evaluate_hessian_lagrangian())]
        out = []
        if b.n_eq and hasattr(b.model, "evaluate_hessian_equality_constraints"):
            out.append(("eq", b.model.evaluate_hessian_equality_constraints()))
        if b.n_out and hasattr(b.model, "evaluate_hessian_outputs"):
            out.append(("out", b.model.evaluate_hessian_outputs()))
        return out

    def values(self, x: np.ndarray) -> np.ndarray:
        out = np.empty(self.n_rows)
        for b in self.blocks:
            self._set_inputs(b, x)
            r = b.row0 - self.row0
            if b.n_eq:
                out[r:r + b.n_eq] = b.model.evaluate_equality_constraints()
            if b.n_out:
                out[r + b.n_eq:r + b.n_eq + b.n_out] = b.model.evaluate_outputs() - x[b.output_cols]
        return out

    def jacobian_values(self, x: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """Values in :meth:`jacobian_structure` order, written into ``out`` if given (a model's declared
        equality values straight into it, where its ``jacobian_equality_values`` takes ``out``)."""
        if out is None:
            out = np.empty(self.nnz_jacobian)
        at = 0

        def put(values):
            nonlocal at
            out[at:at + len(values)] = values
            at += len(values)

        for b in self.blocks:
            self._set_inputs(b, x)
            if b.n_eq:
                if b.declared_jacobian and hasattr(b.model, "jacobian_equality_values"):
                    if b.jac_eq.keep is None and getattr(b.model, "fills_buffers", False):
                        n = b.jac_eq.nnz
                        b.model.jacobian_equality_values(out=out[at:at + n])
                        at += n
                    else:
                        put(_take(b.model.jacobian_equality_values(), b.jac_eq.keep))
                else:
                    put(_take(b.jac_eq.data(_coo(b.model.evaluate_jacobian_equality_constraints(),
                                                 (b.n_eq, len(b.inputs)))), b.jac_eq.keep))
            if b.n_out:
                if b.declared_jacobian and hasattr(b.model, "jacobian_output_values"):
                    values = b.model.jacobian_output_values()
                else:
                    values = b.jac_out.data(_coo(b.model.evaluate_jacobian_outputs(), (b.n_out, len(b.inputs))))
                put(_take(values, b.jac_out.keep))
                put(-np.ones(b.n_out))
        if at != len(out):
            raise ValueError(f"grey-box Jacobian: {at} values for {len(out)} entries")
        return out

    def hessian_parts(self, x: np.ndarray, lam: np.ndarray):
        """(offset, values): the values in :meth:`hessian_structure` order from ``offset`` on, block by block,
        for the multipliers ``lam`` of the grey-box rows (no concatenated copy)."""
        at = 0
        for b in self.blocks:
            self._set_inputs(b, x)
            r = b.row0 - self.row0
            lam_eq = np.asarray(lam[r:r + b.n_eq], float)
            lam_out = np.asarray(lam[r + b.n_eq:r + b.n_eq + b.n_out], float)
            st = b.hess[0][0] if len(b.hess) == 1 else None
            if st is not None and st.declared and hasattr(b.model, "hessian_lagrangian_values"):
                self._set_multipliers(b, lam_eq, lam_out)
                if st.keep is None and hasattr(b.model, "hessian_lagrangian_parts"):
                    for offset, values in b.model.hessian_lagrangian_parts():
                        yield at + offset, values
                    at += st.nnz
                    continue
                values = _take(b.model.hessian_lagrangian_values(), st.keep)
                yield at, values
                at += len(values)
                continue
            for (st, kind), (_, H) in zip(b.hess, self._hessians(b, lam_eq, lam_out)):
                H = _coo(H, (len(b.inputs), len(b.inputs)))
                values = _take(st.data(H), st.keep)
                yield at, values
                at += len(values)

    # -- solution ----------------------------------------------------------------------------------
    def block_rows(self, block) -> tuple[slice, slice]:
        """(equality rows, output rows) of ``block`` as slices of the NLP's rows."""
        for b in self.blocks:
            if b.block is block:
                return slice(b.row0, b.row0 + b.n_eq), slice(b.row0 + b.n_eq, b.row0 + b.n_eq + b.n_out)
        raise KeyError(block.name)

    def check_fixed(self) -> None:
        """Raise if an input was fixed or unfixed after the structures were taken; re-read fixed values."""
        for b in self.blocks:
            now = np.array([v.fixed for v in b.inputs], bool)
            if not np.array_equal(now, b.input_cols < 0):
                raise InputError(f"an input of the grey-box block {b.block.name} was fixed or unfixed",
                                 fix="build a new PyomoNLP after fixing or unfixing variables")
        self.read_fixed_values()


__all__ = ["GreyBoxRows", "greybox_block_type"]
