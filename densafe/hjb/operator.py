"""The monotone upwind discretization of ``grad V . F`` (the Markov chain approximation).

References
----------
H. J. Kushner and P. Dupuis, *Numerical Methods for Stochastic Control Problems in
Continuous Time*, Springer, 2001 (ch. 5: the upwind chain).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from densafe.grid import Grid

__all__ = ["UpwindStencil", "upwind_generator", "system_matrix", "forward_backward_differences"]

Array = NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class UpwindStencil:
    """Fixed CSR sparsity of the upwind generator on a grid, reused for every policy.

    Row ``I`` holds the slots ``I - s_0, ..., I - s_{n-1}, I, I + s_{n-1}, ..., I + s_0``
    (``s_k`` the stride of axis k), with the slots whose neighbour lies outside the grid
    removed: the paper's boundary rule, a missing neighbour contributes nothing. Since
    strides decrease with k, the slots are in increasing column order, so the CSR data of a
    policy is just its ``(size, 2n+1)`` table of slot values masked by :attr:`valid`.
    """

    grid: Grid

    @cached_property
    def offsets(self) -> NDArray[np.int64]:
        s = np.asarray(self.grid.strides, dtype=np.int64)
        return np.concatenate([-s, [0], s[::-1]])

    @cached_property
    def valid(self) -> NDArray[np.bool_]:
        """``(size, 2n+1)`` mask of slots whose neighbour exists."""
        g = self.grid
        n = g.ndim
        idx = np.indices(g.shape).reshape(n, -1)
        mask = np.ones((g.size, 2 * n + 1), dtype=bool)
        for k in range(n):
            mask[:, k] = idx[k] > 0  # backward neighbour on axis k
            mask[:, 2 * n - k] = idx[k] < g.shape[k] - 1  # forward neighbour on axis k
        return mask

    @cached_property
    def _csr_index(self) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
        rows = np.arange(self.grid.size, dtype=np.int64)
        cols = (rows[:, None] + self.offsets[None, :])[self.valid]
        indptr = np.concatenate([[0], np.cumsum(self.valid.sum(axis=1))]).astype(np.int64)
        return indptr, cols.astype(np.int64)

    def slot_values(self, drift: Array) -> Array:
        """Generator entries ``(size, 2n+1)`` for a drift field of shape ``(n, *grid.shape)``.

        Forward neighbour on axis k: ``max(f_k, 0) / dx_k``; backward: ``max(-f_k, 0) / dx_k``;
        diagonal: minus the sum of the present off-diagonals, so rows sum to zero.
        """
        g = self.grid
        n = g.ndim
        f = np.asarray(drift, dtype=float).reshape(n, -1)
        vals = np.zeros((g.size, 2 * n + 1))
        for k in range(n):
            vals[:, 2 * n - k] = np.maximum(f[k], 0.0) / g.spacing[k]
            vals[:, k] = np.maximum(-f[k], 0.0) / g.spacing[k]
        vals *= self.valid
        vals[:, n] = -vals.sum(axis=1)
        return vals

    def matrix(self, slot_values: Array) -> sp.csr_matrix:
        """CSR matrix from a ``(size, 2n+1)`` slot table (explicit zeros kept: fixed pattern)."""
        indptr, cols = self._csr_index
        data = slot_values[self.valid]
        N = self.grid.size
        return sp.csr_matrix((data, cols, indptr), shape=(N, N))


def upwind_generator(grid: Grid, drift: Array) -> sp.csr_matrix:
    """The generator ``A_u`` of the upwind Markov chain for ``x' = drift``.

    Parameters
    ----------
    grid : Grid
    drift : ndarray, shape ``(n, *grid.shape)``
        Closed-loop velocity ``F(x_I, u_I)`` at every node.

    Returns
    -------
    scipy.sparse.csr_matrix, shape ``(grid.size, grid.size)``
        Off-diagonals ``>= 0``, rows summing to zero: ``(A V)_I`` is the upwind
        approximation of ``grad V(x_I) . F(x_I, u_I)`` (eq. 18, with eq. 17's difference
        formulas corrected: the forward difference where ``F_k > 0``).
    """
    _check_drift(grid, drift)
    st = UpwindStencil(grid)
    return st.matrix(st.slot_values(drift))


def system_matrix(grid: Grid, drift: Array, kappa: float) -> sp.csr_matrix:
    """``kappa I - A_u``: the matrix of one policy evaluation (a nonsingular M-matrix).

    The discounted scheme ``(kappa I - A_u) V = C_u + sigma 1_Xd`` discretizes
    ``kappa V = C + sigma 1_Xd + grad V . F``; eq. (19) of the paper drops the ``kappa V``.
    """
    if not kappa > 0:
        raise ValueError(f"`kappa` must be positive, got {kappa}")
    _check_drift(grid, drift)
    st = UpwindStencil(grid)
    vals = -st.slot_values(drift)
    vals[:, grid.ndim] += kappa
    return st.matrix(vals)


def forward_backward_differences(grid: Grid, V: Array) -> tuple[Array, Array]:
    """One-sided differences ``D_k^+ V`` and ``D_k^- V``, each ``(n, *grid.shape)``.

    Each is zero where its neighbour lies outside the grid (the paper's boundary rule).
    """
    n = grid.ndim
    Dp = np.zeros((n,) + grid.shape)
    Dm = np.zeros((n,) + grid.shape)
    for k in range(n):
        d = np.diff(V, axis=k) / grid.spacing[k]
        lo = [slice(None)] * n
        hi = [slice(None)] * n
        lo[k] = slice(0, -1)
        hi[k] = slice(1, None)
        Dp[k][tuple(lo)] = d
        Dm[k][tuple(hi)] = d
    return Dp, Dm


def _check_drift(grid: Grid, drift: Array) -> None:
    shape = (grid.ndim,) + grid.shape
    if np.shape(drift) != shape:
        raise ValueError(f"`drift` must have shape {shape}, got {np.shape(drift)}")
    if not np.all(np.isfinite(drift)):
        raise ValueError("`drift` must be finite at every grid node")
