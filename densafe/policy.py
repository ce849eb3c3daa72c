"""The synthesized controller as a runtime object: a policy table on a grid."""

from __future__ import annotations

import os
from dataclasses import dataclass, field

import numba
import numpy as np
from numpy.typing import ArrayLike, NDArray

from densafe.grid import Grid
from densafe.io import read_result_file

__all__ = ["GridPolicy", "load_policy"]

Array = NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class GridPolicy:
    """A feedback law ``u(x)`` given by a table on grid nodes, multilinear in between.

    States outside the grid's box use the value at the nearest point of the box (clamped).

    Parameters
    ----------
    grid : Grid
    table : ndarray, shape ``(m, *grid.shape)``
        The input at every node.

    Notes
    -----
    Calls are state-first like the dynamics: ``x`` of shape ``(n,)`` gives ``(m,)``;
    ``x`` of shape ``(n, *b)`` gives ``(m, *b)``.
    """

    grid: Grid
    table: Array
    _flat: Array = field(init=False, repr=False)
    _consts: tuple[Array, Array, NDArray[np.int64], NDArray[np.int64]] = field(
        init=False, repr=False
    )

    def __post_init__(self) -> None:
        t = np.asarray(self.table, dtype=float)
        if t.shape == self.grid.shape:
            t = t[None]
        if t.shape[1:] != self.grid.shape:
            raise ValueError(
                f"`table` must have shape (m, *{self.grid.shape}), got {np.shape(self.table)}"
            )
        if not np.all(np.isfinite(t)):
            raise ValueError("`table` must be finite")
        t = np.ascontiguousarray(t)
        t.setflags(write=False)
        object.__setattr__(self, "table", t)
        object.__setattr__(self, "_flat", t.reshape(t.shape[0], -1))
        g = self.grid
        object.__setattr__(self, "_consts", (
            np.ascontiguousarray(g.lo), np.ascontiguousarray(g.spacing),
            np.asarray(g.shape, dtype=np.int64), np.asarray(g.strides, dtype=np.int64),
        ))

    @property
    def n_inputs(self) -> int:
        return int(self.table.shape[0])

    def __call__(self, x: ArrayLike) -> Array:
        xa = np.asarray(x, dtype=float)
        if xa.shape == (self.grid.ndim,):
            # one state: a dedicated compiled path, a few microseconds per call
            out = np.empty(self._flat.shape[0])
            lo, dx, shape, strides = self._consts
            _interp_one(self._flat, xa, lo, dx, shape, strides, out)
            return out
        return self.grid.interpolate(self.table, xa)


@numba.njit(cache=True)
def _interp_one(flat, x, lo, dx, shape, strides, out):  # type: ignore[no-untyped-def]
    n = x.shape[0]
    nc = flat.shape[0]
    base = 0
    frac = np.empty(n)
    for k in range(n):
        t = (x[k] - lo[k]) / dx[k]
        if np.isnan(t):
            out[:] = np.nan
            return
        top = shape[k] - 1
        t = min(max(t, 0.0), float(top))
        i = min(int(t), top - 1)
        frac[k] = t - i
        base += i * strides[k]
    out[:] = 0.0
    for corner in range(1 << n):
        w = 1.0
        off = 0
        for k in range(n):
            if (corner >> k) & 1:
                w *= frac[k]
                off += strides[k]
            else:
                w *= 1.0 - frac[k]
        if w != 0.0:
            for c in range(nc):
                out[c] += w * flat[c, base + off]


def load_policy(path: str | os.PathLike[str]) -> GridPolicy:
    """The synthesized controller saved at ``path`` as a runtime callable ``u(x)``.

    Parameters
    ----------
    path : path
        A ``result.npz`` written by :meth:`densafe.SynthesisResult.save` or ``densafe
        segway``, or the folder holding it. Loaded without pickle.

    Returns
    -------
    GridPolicy
        ``u(x)`` for one state ``x`` of shape ``(n,)`` (returns ``(m,)``) or a batch of
        shape ``(n, N)`` (returns ``(m, N)``); multilinear, clamped at the grid's edge.

    Examples
    --------
    >>> u = load_policy("out/segway")                         # doctest: +SKIP
    >>> u(np.array([-1.5, 0.0, 0.0, 0.0]))                    # doctest: +SKIP
    array([3.1])
    """
    _, _, grid, table = read_result_file(os.fspath(path))
    return GridPolicy(grid, table)
