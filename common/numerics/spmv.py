"""Sparse products of the coupled step: a symmetric 3 x 3 block stiffness, and CSR times (n, 3).

The assembled SCNI stiffness of a 3D CNEM beam is symmetric, made of 3 x 3
node blocks, and dense for a sparse matrix (~420 nonzeros per dof row at
h = 2 mm: every node is coupled to its natural neighbours' natural
neighbours). Its product with the displacements is the CNEM's whole step and
is bound by memory traffic: scipy's CSR product streams a float64 and an
int32 per nonzero. Here only the diagonal blocks and the strictly upper
blocks are kept (the lower ones are their transposes), with one int64 index
per block: about a third of the bytes per product. The kernel walks the
upper blocks once, adding B x_j to row i and B^T x_i to row j.

Measured (2-core Xeon, validation beam coupled at h_C = 2 mm: 4 370 nodes,
5.50 M nonzeros, 610 790 blocks, one thread): scipy CSR 11.2 ms, scipy BSR
10.9 ms, this kernel 4.6-4.7 ms per product (``bdcouple bench cnem`` has the
sizes of the cylinder). Blocks stored in float32 on top of this gained
nothing (5.7 against 5.4 ms): the bytes no longer bound the product.

Rows and columns of clamped nodes are dropped (their blocks are not stored),
so the product is that of the free-free block with zeros at the clamped
nodes: what the engines' ``K_ff`` product gave, to round-off (another
summation order). A row scaling (the particle form's ``diag(alpha) K0``,
not symmetric) is applied after the symmetric product.

:class:`Csr3` is a CSR matrix times a (n, 3) array (the interface's coupling
operators on the bridge velocities, and their transposes on the multipliers,
every step): one serial pass that reads each index and value once for the
three columns, with none of scipy's per-call dispatch. Measured on the
interface's operators of the same run (546 mediator nodes, 7 546 bridge
particles, 153 452 nonzeros): 0.47 ms against scipy's 0.70 ms, and 0.55
against 0.80 ms for the transpose with the inverse masses folded in.
"""
from __future__ import annotations

import numba
import numpy as np
import scipy.sparse as sp

_JIT = dict(cache=True, nogil=True, fastmath=False, error_model="numpy")


class SymmetricBlockMatrix:
    """A symmetric (3n, 3n) node-major matrix as diagonal (n, 3, 3) and strict upper 3 x 3 blocks.

    ``indptr`` (n + 1,), ``indices`` (m,) int64 block columns > their row, ``blocks`` (m, 3, 3);
    ``row_scale`` (n,) or None multiplies the product's rows (per node)."""

    def __init__(self, diag: np.ndarray, indptr: np.ndarray, indices: np.ndarray, blocks: np.ndarray,
                 row_scale: np.ndarray | None = None):
        self.diag = np.ascontiguousarray(diag, dtype=float)
        self.indptr = np.ascontiguousarray(indptr, dtype=np.int64)
        self.indices = np.ascontiguousarray(indices, dtype=np.int64)
        self.blocks = np.ascontiguousarray(blocks, dtype=float)
        self.n = self.diag.shape[0]
        self.row_scale = None if row_scale is None else np.ascontiguousarray(row_scale, dtype=float)
        if self.indptr.shape != (self.n + 1,) or self.indices.shape[0] != self.blocks.shape[0]:
            raise ValueError("inconsistent block structure")

    @classmethod
    def from_csr(cls, K: sp.spmatrix, dropped: np.ndarray | None = None, *, row_scale: np.ndarray | None = None,
                 symmetry_tol: float = 1e-12) -> "SymmetricBlockMatrix":
        """From a symmetric sparse K (3n, 3n), node-major; the nodes where ``dropped`` (n,) bool is
        True lose their rows and columns. Raises ValueError when K is not symmetric to
        ``symmetry_tol`` relative to its largest entry (the lower blocks would be lost)."""
        K = sp.csr_matrix(K)
        if K.shape[0] != K.shape[1] or K.shape[0] % 3:
            raise ValueError(f"expected a square (3n, 3n) matrix, got {K.shape}")
        n = K.shape[0] // 3
        scale = float(abs(K).max()) if K.nnz else 0.0
        asym = float(abs(K - K.T).max()) if K.nnz else 0.0
        if asym > symmetry_tol * scale:
            raise ValueError(f"the matrix is not symmetric: max |K - K^T| = {asym:.3g} (max |K| {scale:.3g})")
        B = K.tobsr(blocksize=(3, 3))
        B.sum_duplicates()
        B.sort_indices()
        rows = np.repeat(np.arange(n, dtype=np.int64), np.diff(B.indptr))
        cols = B.indices.astype(np.int64)
        keep = np.ones(rows.size, bool)
        if dropped is not None:
            dropped = np.asarray(dropped, bool)
            if dropped.shape != (n,):
                raise ValueError(f"dropped must be ({n},) bool, got {dropped.shape}")
            keep &= ~dropped[rows] & ~dropped[cols]
        diag = np.zeros((n, 3, 3))
        on = keep & (rows == cols)
        diag[rows[on]] = B.data[on]
        up = keep & (cols > rows)
        indptr = np.zeros(n + 1, dtype=np.int64)
        np.cumsum(np.bincount(rows[up], minlength=n), out=indptr[1:])
        return cls(diag, indptr, cols[up], B.data[up], row_scale)

    def matvec(self, u: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """K u for u (n, 3) (or (3n,)); returns (n, 3), written into ``out`` when given."""
        U = np.ascontiguousarray(np.asarray(u, dtype=float).reshape(self.n, 3))
        y = np.empty((self.n, 3)) if out is None else out
        _sym_block_matvec(self.diag, self.indptr, self.indices, self.blocks, U, y)
        if self.row_scale is not None:
            y *= self.row_scale[:, None]
        return y

    __matmul__ = matvec

    def matvec_reference(self, u: np.ndarray) -> np.ndarray:
        """Plain-Python K u (the kernel's reference, for small matrices)."""
        U = np.asarray(u, dtype=float).reshape(self.n, 3)
        y = np.zeros((self.n, 3))
        for i in range(self.n):
            y[i] += self.diag[i] @ U[i]
            for k in range(self.indptr[i], self.indptr[i + 1]):
                j = self.indices[k]
                y[i] += self.blocks[k] @ U[j]
                y[j] += self.blocks[k].T @ U[i]
        if self.row_scale is not None:
            y *= self.row_scale[:, None]
        return y

    def to_csr(self) -> sp.csr_matrix:
        """The full (3n, 3n) matrix (without the row scaling), for checks."""
        up = sp.bsr_matrix((self.blocks, self.indices, self.indptr), shape=(3 * self.n, 3 * self.n))
        d = sp.bsr_matrix((self.diag, np.arange(self.n), np.arange(self.n + 1)), shape=up.shape)
        return (d + up + up.T).tocsr()


@numba.njit(**_JIT)
def _sym_block_matvec(diag, indptr, indices, blocks, U, y):
    """y = (D + B_up + B_up^T) U: diagonal blocks diag (n, 3, 3), strict upper blocks (m, 3, 3) in block-CSR
    rows; U, y (n, 3) (y overwritten). Serial: row i gathers B x_j, row j receives B^T x_i."""
    n = diag.shape[0]
    for i in range(n):
        u0, u1, u2 = U[i, 0], U[i, 1], U[i, 2]
        y[i, 0] = diag[i, 0, 0] * u0 + diag[i, 0, 1] * u1 + diag[i, 0, 2] * u2
        y[i, 1] = diag[i, 1, 0] * u0 + diag[i, 1, 1] * u1 + diag[i, 1, 2] * u2
        y[i, 2] = diag[i, 2, 0] * u0 + diag[i, 2, 1] * u1 + diag[i, 2, 2] * u2
    for i in range(n):
        u0, u1, u2 = U[i, 0], U[i, 1], U[i, 2]
        a0 = 0.0
        a1 = 0.0
        a2 = 0.0
        for k in range(indptr[i], indptr[i + 1]):
            j = indices[k]
            b00, b01, b02 = blocks[k, 0, 0], blocks[k, 0, 1], blocks[k, 0, 2]
            b10, b11, b12 = blocks[k, 1, 0], blocks[k, 1, 1], blocks[k, 1, 2]
            b20, b21, b22 = blocks[k, 2, 0], blocks[k, 2, 1], blocks[k, 2, 2]
            v0, v1, v2 = U[j, 0], U[j, 1], U[j, 2]
            a0 += b00 * v0 + b01 * v1 + b02 * v2
            a1 += b10 * v0 + b11 * v1 + b12 * v2
            a2 += b20 * v0 + b21 * v1 + b22 * v2
            y[j, 0] += b00 * u0 + b10 * u1 + b20 * u2
            y[j, 1] += b01 * u0 + b11 * u1 + b21 * u2
            y[j, 2] += b02 * u0 + b12 * u1 + b22 * u2
        y[i, 0] += a0
        y[i, 1] += a1
        y[i, 2] += a2


class Csr3:
    """A sparse (m, n) matrix kept as CSR arrays, applied to (n, 3) arrays."""

    def __init__(self, A: sp.spmatrix):
        A = sp.csr_matrix(A)
        A.sum_duplicates()
        self.shape = A.shape
        self.indptr = A.indptr.astype(np.int64)
        self.indices = A.indices.astype(np.int64)
        self.data = np.ascontiguousarray(A.data, dtype=float)

    def matvec(self, X: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """A X for X (n, 3); returns (m, 3), written into ``out`` when given."""
        X = np.ascontiguousarray(X, dtype=float)
        if X.shape != (self.shape[1], 3):
            raise ValueError(f"expected ({self.shape[1]}, 3), got {X.shape}")
        y = np.empty((self.shape[0], 3)) if out is None else out
        _csr_times3(self.indptr, self.indices, self.data, X, y)
        return y

    __matmul__ = matvec

    def matvec_reference(self, X: np.ndarray) -> np.ndarray:
        """Plain-Python A X (the kernel's reference, for small matrices)."""
        y = np.zeros((self.shape[0], 3))
        for i in range(self.shape[0]):
            for k in range(self.indptr[i], self.indptr[i + 1]):
                y[i] += self.data[k] * np.asarray(X[self.indices[k]], dtype=float)
        return y


@numba.njit(**_JIT)
def _csr_times3(indptr, indices, data, X, y):
    """y (m, 3) = A X, A (m, n) in CSR arrays, X (n, 3) (y overwritten)."""
    for i in range(indptr.shape[0] - 1):
        a0 = 0.0
        a1 = 0.0
        a2 = 0.0
        for k in range(indptr[i], indptr[i + 1]):
            j = indices[k]
            w = data[k]
            a0 += w * X[j, 0]
            a1 += w * X[j, 1]
            a2 += w * X[j, 2]
        y[i, 0] = a0
        y[i, 1] = a1
        y[i, 2] = a2
