"""The synthesized controller as a runtime object: a policy table on a grid."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from densafe.grid import Grid

__all__ = ["GridPolicy"]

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

    def __post_init__(self) -> None:
        t = np.asarray(self.table, dtype=float)
        if t.shape == self.grid.shape:
            t = t[None]
        if t.shape[1:] != self.grid.shape:
            raise ValueError(
                f"`table` must have shape (m, *{self.grid.shape}), got {np.shape(self.table)}"
            )
        t = np.ascontiguousarray(t)
        t.setflags(write=False)
        object.__setattr__(self, "table", t)

    @property
    def n_inputs(self) -> int:
        return int(self.table.shape[0])

    def __call__(self, x: ArrayLike) -> Array:
        return self.grid.interpolate(self.table, x)
