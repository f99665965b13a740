"""Vectorised scatter of element vectors and matrices into global arrays and CSR matrices.

The sparsity pattern is computed once per (row dofs, column dofs) layout, together with the position of every
element-matrix entry in the CSR data array (``-1`` for entries outside the kept rows/columns).  Assembling a
matrix is then one pass over the element entries -- compiled (:mod:`.native`) or ``np.bincount`` -- with no
Python loop over elements, and every matrix shares the same ``indices``/``indptr`` arrays, so a direct
solver recognises the pattern at once and reuses its symbolic analysis.  An optional ``keep`` mask of global
dofs yields the matrix restricted to those rows/columns (e.g. free dofs after Dirichlet elimination).
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from . import native


class SparseAssembler:
    def __init__(self, row_dofs, col_dofs, shape: tuple[int, int],
                 row_keep: np.ndarray | None = None, col_keep: np.ndarray | None = None):
        """row_dofs (ne, nr), col_dofs (ne, nc) local-to-global maps -- or lists of such blocks (e.g. cells and
        boundary facets) assembled into one fixed pattern; *_keep: boolean masks of kept dofs.

        One pattern for all blocks keeps the sparsity identical from one assembly to the next (adding
        separately assembled matrices would drop entries that happen to cancel), so a direct solver's
        symbolic analysis can be reused.
        """
        self.shape = shape
        if isinstance(row_dofs, np.ndarray):
            row_dofs, col_dofs = [row_dofs], [col_dofs]
        self.block_sizes = [r.shape[0] * r.shape[1] * c.shape[1] for r, c in zip(row_dofs, col_dofs)]
        self.block_shapes = [(r.shape[0], r.shape[1], c.shape[1]) for r, c in zip(row_dofs, col_dofs)]
        rows = np.concatenate([np.broadcast_to(r[:, :, None], (r.shape[0], r.shape[1], c.shape[1])).ravel()
                               for r, c in zip(row_dofs, col_dofs)])
        cols = np.concatenate([np.broadcast_to(c[:, None, :], (r.shape[0], r.shape[1], c.shape[1])).ravel()
                               for r, c in zip(row_dofs, col_dofs)])
        if row_keep is None:
            row_keep = np.ones(shape[0], bool)
        if col_keep is None:
            col_keep = np.ones(shape[1], bool)
        row_new = np.cumsum(row_keep) - 1
        col_new = np.cumsum(col_keep) - 1
        mask = row_keep[rows] & col_keep[cols]
        self.reduced_shape = (int(row_keep.sum()), int(col_keep.sum()))
        key = row_new[rows[mask]].astype(np.int64) * self.reduced_shape[1] + col_new[cols[mask]]
        del rows, cols
        uniq, inverse = np.unique(key, return_inverse=True)
        del key
        self.nnz = len(uniq)
        if self.nnz >= 2 ** 31:
            raise ValueError(f"{self.nnz} nonzeros exceed the int32 index range of the CSR pattern")
        self.indices = (uniq % self.reduced_shape[1]).astype(np.int32)
        row_of = (uniq // self.reduced_shape[1]).astype(np.int64)
        self.indptr = np.zeros(self.reduced_shape[0] + 1, dtype=np.int64)
        np.add.at(self.indptr, row_of + 1, 1)
        self.indptr = np.cumsum(self.indptr).astype(np.int32)
        #: CSR data position of every element entry, block after block (-1: row or column not kept)
        self.positions = np.full(mask.size, -1, dtype=np.int32)
        self.positions[mask] = inverse.astype(np.int32)
        offsets = np.concatenate([[0], np.cumsum(self.block_sizes)])
        self.block_positions = [self.positions[offsets[k]:offsets[k + 1]].reshape(self.block_shapes[k][0], -1)
                                for k in range(len(self.block_sizes))]
        for arr in (self.indices, self.indptr, self.positions):
            arr.flags.writeable = False  # shared by every assembled matrix: in-place edits would corrupt them

    # ---------------------------------------------------------------------------------------- data arrays
    def new_data(self) -> np.ndarray:
        return np.zeros(self.nnz)

    def add_block(self, data: np.ndarray, block: int, element_matrices: np.ndarray) -> None:
        """data += the scatter of one block's element matrices (ne, nr, nc) (in place); ``data`` may be the
        leading part of the pattern's data that holds the block's entries (e.g. its first rows')."""
        pos = self.block_positions[block]
        vals = np.asarray(element_matrices, float)
        if not native.scatter_add(data, pos, vals):
            keep = pos.reshape(-1) >= 0
            data += np.bincount(pos.reshape(-1)[keep], weights=vals.reshape(-1)[keep], minlength=data.size)

    def csr(self, data: np.ndarray) -> sp.csr_matrix:
        """The CSR matrix with this pattern and ``data`` (shares the pattern arrays; do not modify them)."""
        A = sp.csr_matrix((data, self.indices, self.indptr), shape=self.reduced_shape, copy=False)
        A.has_sorted_indices = True
        return A

    def matrix(self, element_matrices) -> sp.csr_matrix:
        """CSR matrix from element matrices (one array, or a list in the order of the blocks)."""
        if isinstance(element_matrices, np.ndarray):
            vals = element_matrices.reshape(-1)
        else:
            vals = np.concatenate([np.asarray(m, float).reshape(-1) for m in element_matrices])
        data = np.zeros(self.nnz)
        if not native.scatter_add(data, self.positions, vals):
            keep = self.positions >= 0
            data = np.bincount(self.positions[keep], weights=vals[keep], minlength=self.nnz)
        return self.csr(data)


def compact_index(values, bound: int) -> np.ndarray:
    """``values`` as int32 when every index of the range they live in (``0 .. bound - 1``) fits, else int64:
    halves the index arrays of large sparse structures.  Products of such indices need an int64 cast first."""
    return np.asarray(values, np.int32 if bound < 2 ** 31 else np.int64)


def scatter_vector(dofs: np.ndarray, element_vectors: np.ndarray, n: int) -> np.ndarray:
    """Sum element vectors (ne, nloc) into a global vector of length n."""
    return np.bincount(dofs.ravel(), weights=element_vectors.ravel(), minlength=n)
