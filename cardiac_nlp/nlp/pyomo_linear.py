"""Sparse linear rows as Pyomo components: variables defined by y = M x + c, built without operator overloading.

The full-space state blocks define many quantities linearly from the state (deformation gradients of the
lifted model, segment strains of either model): :func:`linear_definitions` turns the rows of a sparse matrix
into one indexed ``Constraint`` of ``LinearExpression`` s, which the bridge's template compiler folds into
one constant Jacobian block.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np
import pyomo.environ as pyo
import scipy.sparse as sp
from pyomo.core.expr.numeric_expr import LinearExpression


def linear(coefs: Sequence[float], variables: Sequence, constant: float = 0.0):
    """A Pyomo ``LinearExpression`` built directly (no operator overloading)."""
    return LinearExpression(constant=constant, linear_coefs=list(coefs), linear_vars=list(variables))


def csr_rows(M: sp.spmatrix) -> list[tuple[list, list]]:
    """(coefficients, columns) lists of every row of a sparse matrix."""
    M = sp.csr_matrix(M)
    data, indices, indptr = M.data.tolist(), M.indices.tolist(), M.indptr.tolist()
    return [(data[indptr[r]:indptr[r + 1]], indices[indptr[r]:indptr[r + 1]]) for r in range(M.shape[0])]


def var_list(blk, name: str, values) -> list:
    """An indexed ``Var`` ``name`` on ``blk`` initialised to ``values``; returns its VarData in order."""
    values = np.asarray(values, float).reshape(-1)
    setattr(blk, name, pyo.Var(range(values.size)))  # values set below: ~8x faster than an initializer
    out = list(getattr(blk, name).values())
    for v, x in zip(out, values.tolist()):
        v.set_value(x, skip_validation=True)
    return out


def linear_definitions(blk, name: str, lhs: Sequence, rows: list, rhs_vars: Sequence, const) -> int:
    """Rows lhs_r - sum_c M_rc rhs_c == const_r as one indexed constraint ``name``; returns the row count.

    ``rows`` from :func:`csr_rows` (M); fixed variables among ``rhs_vars`` are constants for the bridge.
    """
    const = np.broadcast_to(np.asarray(const, float), (len(rows),))
    exprs = [linear([1.0] + [-c for c in coefs], [lhs[r]] + [rhs_vars[j] for j in cols]) == float(const[r])
             for r, (coefs, cols) in enumerate(rows)]
    setattr(blk, name, pyo.Constraint(range(len(exprs)), rule=lambda b, r: exprs[r]))
    return len(exprs)


def linear_observation(blk, name: str, B: sp.spmatrix, w: Sequence, w0, offset=0.0) -> tuple[list, int]:
    """Variables ``name`` = B w + offset on ``blk`` (started at B w0 + offset) and their defining rows
    ``name_def``; returns (variables, row count)."""
    B = sp.csr_matrix(B)
    y = var_list(blk, name, B @ np.asarray(w0, float) + offset)
    return y, linear_definitions(blk, f"{name}_def", y, csr_rows(B), w, offset)


__all__ = ["linear", "csr_rows", "var_list", "linear_definitions", "linear_observation"]
