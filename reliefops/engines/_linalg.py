"""3x3 linear algebra inside the compiled kernels (numba).

The engines' set-up inverts and solves a few 3x3 matrices per call (a camera's ``K``, a
frame's basis).  As NumPy, LAPACK and torch ops these cost 20-200 us each right after a
render (their code out of the caches); inside a compiled call, well under a microsecond.
"""

from __future__ import annotations

import numpy as np

from reliefops.engines._numba import njit, njit_inline

__all__ = ["batch_item", "camera_rays", "solve3"]


@njit_inline
def batch_item(array, b):
    """The item of ``array`` that item ``b`` of a batch reads: ``b``, or 0 where ``array`` has
    batch 1 (broadcast)."""
    return b if array.shape[0] > 1 else 0


@njit
def solve3(a_in, rhs, out):
    """``out = a_in^-1 rhs`` for ``a_in`` ``(3, 3)``, ``rhs`` ``(3, K)`` float64: Gaussian
    elimination with partial pivoting (LAPACK's method), then back substitution; a singular
    matrix gives inf/NaN (no pivot is tested)."""
    a = a_in.copy()
    x = rhs.astype(np.float64)
    for col in range(3):
        pivot = col
        for row in range(col + 1, 3):
            if abs(a[row, col]) > abs(a[pivot, col]):
                pivot = row
        if pivot != col:
            for k in range(3):
                a[col, k], a[pivot, k] = a[pivot, k], a[col, k]
            for k in range(x.shape[1]):
                x[col, k], x[pivot, k] = x[pivot, k], x[col, k]
        for row in range(col + 1, 3):
            factor = a[row, col] / a[col, col]
            for k in range(col, 3):
                a[row, k] -= factor * a[col, k]
            for k in range(x.shape[1]):
                x[row, k] -= factor * x[col, k]
    for k in range(x.shape[1]):
        for row in range(2, -1, -1):
            total = x[row, k]
            for j in range(row + 1, 3):
                total -= a[row, j] * out[j, k]
            out[row, k] = total / a[row, row]


@njit_inline
def camera_rays(K, R, bk, br, out):
    """``out`` ``(3, 3)`` = ``R[br]^T K[bk]^-1`` in float64 (the matrix that takes a pixel
    ``(x, y, 1)`` to its ray's direction in world coordinates): ``K`` inverted by
    :func:`solve3`, the product summed ``(a0 b0 + a1 b1) + a2 b2`` as a matrix product."""
    k_in = np.empty((3, 3))
    k_inv = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            k_in[i, j] = K[bk, i, j]
    solve3(k_in, np.eye(3), k_inv)
    for i in range(3):
        for j in range(3):
            out[i, j] = (np.float64(R[br, 0, i]) * k_inv[0, j]
                         + np.float64(R[br, 1, i]) * k_inv[1, j]) \
                + np.float64(R[br, 2, i]) * k_inv[2, j]
