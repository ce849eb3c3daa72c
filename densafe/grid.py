"""Uniform n-D lattices and multilinear interpolation on them."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numba
import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["Grid"]

MAX_DIM = 6


@dataclass(frozen=True, eq=False)
class Grid:
    """A uniform lattice on the box ``[lo, hi]`` in 1 to 6 dimensions.

    Nodes include both ends of every axis: axis ``k`` has ``shape[k]`` nodes
    ``lo[k] + i * spacing[k]``, ``spacing[k] = (hi[k] - lo[k]) / (shape[k] - 1)``.
    Fields on the grid are arrays of shape ``grid.shape`` indexed ``[i_0, ..., i_{n-1}]``
    (C order, so the last axis has stride 1 in the flattened vector).

    Parameters
    ----------
    lo, hi : array_like, shape (n,)
        Lower and upper corners; ``lo < hi`` on every axis.
    shape : sequence of int, length n
        Nodes per axis, each at least 2.

    Examples
    --------
    >>> g = Grid(lo=[-1, 0], hi=[1, 2], shape=(3, 5))
    >>> g.spacing
    array([1. , 0.5])
    >>> g.size
    15
    """

    lo: NDArray[np.float64]
    hi: NDArray[np.float64]
    shape: tuple[int, ...]
    spacing: NDArray[np.float64] = field(init=False)

    def __init__(self, lo: ArrayLike, hi: ArrayLike, shape: Sequence[int]) -> None:
        lo_a = np.atleast_1d(np.asarray(lo, dtype=float))
        hi_a = np.atleast_1d(np.asarray(hi, dtype=float))
        if lo_a.ndim != 1 or not 1 <= lo_a.size <= MAX_DIM:
            raise ValueError(f"`lo` must be a 1-D sequence of 1 to {MAX_DIM} bounds, got {lo!r}")
        if hi_a.shape != lo_a.shape:
            raise ValueError(f"`hi` must have the shape of `lo` {lo_a.shape}, got {hi_a.shape}")
        if not (np.all(np.isfinite(lo_a)) and np.all(np.isfinite(hi_a))):
            raise ValueError("`lo` and `hi` must be finite")
        if np.any(lo_a >= hi_a):
            bad = int(np.argmax(lo_a >= hi_a))
            raise ValueError(
                f"`lo` must be below `hi` on every axis; axis {bad}: lo={lo_a[bad]}, hi={hi_a[bad]}"
            )
        try:
            shape_t = tuple(int(s) for s in shape)
        except TypeError as err:
            raise ValueError(f"`shape` must be a sequence of integers, got {shape!r}") from err
        if any(int(s) != s for s in shape):
            raise ValueError(f"`shape` must hold integers, got {shape!r}")
        if len(shape_t) != lo_a.size:
            raise ValueError(f"`shape` must have {lo_a.size} entries (one per axis), got {shape_t}")
        if any(s < 2 for s in shape_t):
            raise ValueError(f"`shape` needs at least 2 nodes per axis, got {shape_t}")
        lo_a.setflags(write=False)
        hi_a.setflags(write=False)
        spacing = (hi_a - lo_a) / (np.asarray(shape_t, dtype=float) - 1.0)
        spacing.setflags(write=False)
        object.__setattr__(self, "lo", lo_a)
        object.__setattr__(self, "hi", hi_a)
        object.__setattr__(self, "shape", shape_t)
        object.__setattr__(self, "spacing", spacing)

    def __repr__(self) -> str:
        return f"Grid(lo={self.lo.tolist()}, hi={self.hi.tolist()}, shape={self.shape})"

    # ------------------------------------------------------------------ geometry
    @property
    def ndim(self) -> int:
        """Number of state dimensions n."""
        return len(self.shape)

    @property
    def size(self) -> int:
        """Number of nodes."""
        return int(np.prod(self.shape))

    @property
    def cell_volume(self) -> float:
        """Volume of one grid cell, ``prod(spacing)``: the quadrature weight of a node."""
        return float(np.prod(self.spacing))

    @property
    def axes(self) -> tuple[NDArray[np.float64], ...]:
        """The 1-D node coordinates of each axis."""
        return tuple(
            self.lo[k] + self.spacing[k] * np.arange(self.shape[k]) for k in range(self.ndim)
        )

    @property
    def strides(self) -> tuple[int, ...]:
        """Strides (in nodes) of each axis in the flattened C-order vector."""
        out = []
        s = 1
        for n in reversed(self.shape):
            out.append(s)
            s *= n
        return tuple(reversed(out))

    def points(self) -> NDArray[np.float64]:
        """All node coordinates, shape ``(n, *shape)`` (the layout dynamics functions take)."""
        return np.stack(np.meshgrid(*self.axes, indexing="ij"), axis=0)

    def contains(self, x: ArrayLike) -> NDArray[np.bool_]:
        """Whether states ``x`` (shape ``(n, ...)``) lie in the closed box."""
        xa = self._states(x, "x")
        lo = self.lo.reshape((-1,) + (1,) * (xa.ndim - 1))
        hi = self.hi.reshape((-1,) + (1,) * (xa.ndim - 1))
        return np.all((xa >= lo) & (xa <= hi), axis=0)

    def nearest_index(self, x: ArrayLike) -> tuple[NDArray[np.intp], ...]:
        """Index tuple of the node nearest to each state ``x`` (shape ``(n, ...)``), clamped."""
        xa = self._states(x, "x")
        idx = []
        for k in range(self.ndim):
            i = np.rint((xa[k] - self.lo[k]) / self.spacing[k]).astype(np.intp)
            idx.append(np.clip(i, 0, self.shape[k] - 1))
        return tuple(idx)

    # ------------------------------------------------------------ interpolation
    def interpolate(self, values: ArrayLike, x: ArrayLike) -> NDArray[np.float64]:
        """Multilinear interpolation of grid field(s) at states ``x``, clamped at the edges.

        Parameters
        ----------
        values : array_like, shape ``shape`` or ``(c, *shape)``
            One field, or ``c`` fields stacked on a leading axis.
        x : array_like, shape ``(n, ...)``
            Query states, state index first (the layout of the dynamics).

        Returns
        -------
        ndarray, shape ``x.shape[1:]`` or ``(c, *x.shape[1:])``
            States outside the box take the value at the nearest point of the box.
        """
        v = np.asarray(values, dtype=float)
        single = v.shape == self.shape
        if single:
            v = v[None]
        if v.shape[1:] != self.shape:
            raise ValueError(
                f"`values` must have shape {self.shape} or (c, *{self.shape}), got {v.shape}"
            )
        xa = self._states(x, "x")
        batch = xa.shape[1:]
        pts = np.ascontiguousarray(xa.reshape(self.ndim, -1))
        flat = np.ascontiguousarray(v.reshape(v.shape[0], -1))
        out = np.empty((v.shape[0], pts.shape[1]))
        _interp_kernel(
            flat, pts, self.lo, self.spacing, np.asarray(self.shape, dtype=np.int64),
            np.asarray(self.strides, dtype=np.int64), out,
        )
        res: NDArray[np.float64] = out.reshape((v.shape[0],) + batch)
        return res[0] if single else res

    def _states(self, x: ArrayLike, name: str) -> NDArray[np.float64]:
        xa = np.asarray(x, dtype=float)
        if xa.ndim == 0 or xa.shape[0] != self.ndim:
            raise ValueError(
                f"`{name}` must have shape (n, ...) with n = {self.ndim} states first, "
                f"got {xa.shape}"
            )
        return xa


@numba.njit(cache=True)
def _interp_kernel(values, pts, lo, dx, shape, strides, out):  # type: ignore[no-untyped-def]
    # serial on purpose: the batches here are small to medium, and a threaded kernel that
    # waits for busy cores costs far more than it saves on a shared two-core machine
    n = pts.shape[0]
    nq = pts.shape[1]
    nc = values.shape[0]
    ncorner = 1 << n
    frac = np.empty(n)
    w = np.empty(ncorner)
    off = np.empty(ncorner, np.int64)
    for q in range(nq):
        base = 0
        bad = False
        for k in range(n):
            t = (pts[k, q] - lo[k]) / dx[k]
            if np.isnan(t):
                bad = True
                t = 0.0
            top = shape[k] - 1
            t = min(max(t, 0.0), float(top))
            i = min(int(t), top - 1)
            frac[k] = t - i
            base += i * strides[k]
        if bad:  # a NaN state gives NaN, never a silently clamped value
            for c in range(nc):
                out[c, q] = np.nan
            continue
        # corner weights and offsets by doubling: 2 + 4 + ... + 2^n products
        w[0] = 1.0
        off[0] = base
        cnt = 1
        for k in range(n):
            fk = frac[k]
            sk = strides[k]
            for j in range(cnt):
                w[j + cnt] = w[j] * fk
                off[j + cnt] = off[j] + sk
                w[j] *= 1.0 - fk
            cnt *= 2
        for c in range(nc):
            acc = 0.0
            for j in range(ncorner):
                acc += w[j] * values[c, off[j]]
            out[c, q] = acc
