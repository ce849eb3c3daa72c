"""Uniform n-D lattices and multilinear interpolation on them."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numba
import numpy as np
from numpy.typing import ArrayLike, NDArray

from densafe.errors import InvalidInput

__all__ = ["Grid"]

MAX_DIM = 6

#: A coordinate on a periodic axis ``(x - lo) / spacing`` cells or more from ``lo`` counts as
#: non-finite: a double no longer resolves its position within the period (and the wrap's
#: ``t - n floor(t / n)`` leaves ``[0, n)`` there, as far as ``1e+262`` for ``n = 7``).
WRAP_LIMIT = 2.0**52


@dataclass(frozen=True, eq=False)
class Grid:
    """A uniform lattice on the box ``[lo, hi]`` in 1 to 6 dimensions.

    A bounded axis ``k`` has ``shape[k]`` nodes ``lo[k] + i * spacing[k]`` that include
    both ends, ``spacing[k] = (hi[k] - lo[k]) / (shape[k] - 1)``.

    A **periodic** axis (an angle, say) has period ``hi[k] - lo[k]``: the point ``hi[k]`` is
    identified with ``lo[k]`` and is *not* a node. Its ``shape[k]`` nodes are
    ``lo[k] + i * spacing[k]``, ``i = 0 .. shape[k] - 1``, with
    ``spacing[k] = (hi[k] - lo[k]) / shape[k]``; node ``shape[k] - 1`` and node ``0`` are
    neighbours across the seam. States on a periodic axis are wrapped into
    ``[lo[k], hi[k])`` (:meth:`wrap`) before any lookup.

    Fields on the grid are arrays of shape ``grid.shape`` indexed ``[i_0, ..., i_{n-1}]``
    (C order, so the last axis has stride 1 in the flattened vector).

    Parameters
    ----------
    lo, hi : array_like, shape (n,)
        Lower and upper corners; ``lo < hi`` on every axis.
    shape : sequence of int, length n
        Nodes per axis, each at least 2 (at least 3 on a periodic axis).
    periodic : bool or sequence of bool, length n, optional
        Which axes wrap around (default: none). One bool applies to every axis.

    Examples
    --------
    >>> g = Grid(lo=[-1, 0], hi=[1, 2], shape=(3, 5))
    >>> g.spacing
    array([1. , 0.5])
    >>> g.size
    15
    >>> h = Grid(lo=[0.0], hi=[2 * np.pi], shape=(8,), periodic=[True])
    >>> float(h.spacing[0]) == np.pi / 4, h.axes[0].size
    (True, 8)
    """

    lo: NDArray[np.float64]
    hi: NDArray[np.float64]
    shape: tuple[int, ...]
    periodic: tuple[bool, ...] = field(default=())
    spacing: NDArray[np.float64] = field(init=False)

    def __init__(
        self,
        lo: ArrayLike,
        hi: ArrayLike,
        shape: Sequence[int],
        periodic: bool | Sequence[bool] | None = None,
    ) -> None:
        lo_a = np.atleast_1d(np.asarray(lo, dtype=float))
        hi_a = np.atleast_1d(np.asarray(hi, dtype=float))
        if lo_a.ndim != 1 or not 1 <= lo_a.size <= MAX_DIM:
            raise InvalidInput(f"`lo` must be a 1-D sequence of 1 to {MAX_DIM} bounds, got {lo!r}")
        if hi_a.shape != lo_a.shape:
            raise InvalidInput(f"`hi` must have the shape of `lo` {lo_a.shape}, got {hi_a.shape}")
        if not (np.all(np.isfinite(lo_a)) and np.all(np.isfinite(hi_a))):
            raise InvalidInput("`lo` and `hi` must be finite")
        if np.any(lo_a >= hi_a):
            bad = int(np.argmax(lo_a >= hi_a))
            raise InvalidInput(
                f"`lo` must be below `hi` on every axis; axis {bad}: lo={lo_a[bad]}, hi={hi_a[bad]}"
            )
        try:
            shape_t = tuple(int(s) for s in shape)
        except TypeError as err:
            raise InvalidInput(f"`shape` must be a sequence of integers, got {shape!r}") from err
        if any(int(s) != s for s in shape):
            raise InvalidInput(f"`shape` must hold integers, got {shape!r}")
        if len(shape_t) != lo_a.size:
            raise InvalidInput(
                f"`shape` must have {lo_a.size} entries (one per axis), got {shape_t}")
        if any(s < 2 for s in shape_t):
            raise InvalidInput(f"`shape` needs at least 2 nodes per axis, got {shape_t}")
        per = _as_periodic(periodic, lo_a.size)
        if any(p and s < 3 for p, s in zip(per, shape_t, strict=True)):
            raise InvalidInput(f"`shape` needs at least 3 nodes on a periodic axis, got {shape_t}")
        lo_a.setflags(write=False)
        hi_a.setflags(write=False)
        cells = np.asarray(shape_t, dtype=float) - 1.0 + np.asarray(per, dtype=float)
        spacing = (hi_a - lo_a) / cells
        spacing.setflags(write=False)
        object.__setattr__(self, "lo", lo_a)
        object.__setattr__(self, "hi", hi_a)
        object.__setattr__(self, "shape", shape_t)
        object.__setattr__(self, "periodic", per)
        object.__setattr__(self, "spacing", spacing)

    def __repr__(self) -> str:
        tail = f", periodic={list(self.periodic)}" if any(self.periodic) else ""
        return f"Grid(lo={self.lo.tolist()}, hi={self.hi.tolist()}, shape={self.shape}{tail})"

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Grid):
            return NotImplemented
        return (self.shape == other.shape and self.periodic == other.periodic
                and bool(np.array_equal(self.lo, other.lo))
                and bool(np.array_equal(self.hi, other.hi)))

    def __hash__(self) -> int:
        return hash((self.shape, self.periodic, tuple(self.lo), tuple(self.hi)))

    @property
    def any_periodic(self) -> bool:
        """Whether some axis wraps around."""
        return any(self.periodic)

    @property
    def period(self) -> NDArray[np.float64]:
        """``hi - lo`` on periodic axes, ``inf`` on bounded ones."""
        return np.where(np.asarray(self.periodic, dtype=bool), self.hi - self.lo, np.inf)

    def wrap(self, x: ArrayLike) -> NDArray[np.float64]:
        """States ``x`` (shape ``(n, ...)``) with periodic coordinates mapped into ``[lo, hi)``.

        Bounded coordinates are returned unchanged (a copy); non-finite values stay
        non-finite.
        """
        xa = np.array(self._states(x, "x"), dtype=float, copy=True)
        for k in range(self.ndim):
            if self.periodic[k]:
                L = self.hi[k] - self.lo[k]
                y = np.mod(xa[k] - self.lo[k], L)
                # mod can round up to exactly L for tiny negative inputs
                xa[k] = self.lo[k] + np.where(y >= L, 0.0, y)
        return xa

    def difference(self, x: ArrayLike, y: ArrayLike) -> NDArray[np.float64]:
        """``x - y`` (state-first), taken the short way round on periodic axes."""
        d = np.asarray(x, dtype=float) - np.asarray(y, dtype=float)
        if not self.any_periodic:
            result: NDArray[np.float64] = d
            return result
        d = np.array(d, copy=True)
        for k in range(self.ndim):
            if self.periodic[k]:
                L = self.hi[k] - self.lo[k]
                d[k] = d[k] - L * np.round(d[k] / L)
        return d

    # ------------------------------------------------------------------ geometry
    @property
    def ndim(self) -> int:
        """Number of state dimensions n."""
        return len(self.shape)

    @property
    def size(self) -> int:
        """Number of nodes (a Python int: no overflow however large the grid)."""
        return math.prod(self.shape)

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

    def points(self, rows: slice | None = None) -> NDArray[np.float64]:
        """All node coordinates, shape ``(n, *shape)`` (the layout dynamics functions take);
        with ``rows``, only the nodes of that slice of axis 0, ``(n, len, *shape[1:])``."""
        axes = self.axes
        if rows is not None:
            axes = (axes[0][rows],) + axes[1:]
        return np.stack(np.meshgrid(*axes, indexing="ij"), axis=0)

    def contains(self, x: ArrayLike) -> NDArray[np.bool_]:
        """Whether states ``x`` (shape ``(n, ...)``) lie in the closed box.

        Periodic axes impose no bound (any finite value is inside); non-finite states are
        never inside.
        """
        xa = self._states(x, "x")
        inside = np.all(np.isfinite(xa), axis=0)
        for k in range(self.ndim):
            if not self.periodic[k]:
                inside &= (xa[k] >= self.lo[k]) & (xa[k] <= self.hi[k])
        return np.asarray(inside)

    def nearest_index(self, x: ArrayLike) -> tuple[NDArray[np.intp], ...]:
        """Index tuple of the node nearest to each state ``x`` (shape ``(n, ...)``).

        Clamped on bounded axes, wrapped on periodic ones.
        """
        xa = self._states(x, "x")
        idx = []
        for k in range(self.ndim):
            i = np.rint((xa[k] - self.lo[k]) / self.spacing[k]).astype(np.intp)
            if self.periodic[k]:
                idx.append(np.mod(i, self.shape[k]))
            else:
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
            On bounded axes, states outside the box take the value at the nearest point of
            the box; periodic axes wrap (the cell between the last node and ``hi`` blends
            the last node with node 0). A state with a NaN coordinate gives NaN, and so
            does one with a periodic coordinate :data:`WRAP_LIMIT` (2^52) cells or more
            from ``lo``, where a double no longer resolves its place in the period.
        """
        v = np.asarray(values, dtype=float)
        single = v.shape == self.shape
        if single:
            v = v[None]
        if v.shape[1:] != self.shape:
            raise InvalidInput(
                f"`values` must have shape {self.shape} or (c, *{self.shape}), got {v.shape}"
            )
        xa = self._states(x, "x")
        batch = xa.shape[1:]
        pts = np.ascontiguousarray(xa.reshape(self.ndim, -1))
        flat = np.ascontiguousarray(v.reshape(v.shape[0], -1))
        out = np.empty((v.shape[0], pts.shape[1]))
        inf = np.full(self.ndim, np.inf)
        interp_many(flat, pts, *self.kernel_constants(), out, -inf, inf, 0)
        res: NDArray[np.float64] = out.reshape((v.shape[0],) + batch)
        return res[0] if single else res

    def kernel_constants(
        self,
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.int64], NDArray[np.int64],
               NDArray[np.bool_]]:
        """``(lo, spacing, shape, strides, periodic)`` as the arrays compiled kernels take."""
        return (
            np.ascontiguousarray(self.lo), np.ascontiguousarray(self.spacing),
            np.asarray(self.shape, dtype=np.int64), np.asarray(self.strides, dtype=np.int64),
            np.asarray(self.periodic, dtype=np.bool_),
        )

    def _states(self, x: ArrayLike, name: str) -> NDArray[np.float64]:
        xa = np.asarray(x, dtype=float)
        if xa.ndim == 0 or xa.shape[0] != self.ndim:
            raise InvalidInput(
                f"`{name}` must have shape (n, ...) with n = {self.ndim} states first, "
                f"got {xa.shape}"
            )
        return xa


def _as_periodic(periodic: bool | Sequence[bool] | None, n: int) -> tuple[bool, ...]:
    if periodic is None:
        return (False,) * n
    if isinstance(periodic, bool | np.bool_):
        return (bool(periodic),) * n
    try:
        per = tuple(periodic)
    except TypeError as err:
        raise InvalidInput(f"`periodic` must be a bool or {n} bools, got {periodic!r}") from err
    if len(per) != n or not all(isinstance(p, bool | np.bool_) for p in per):
        raise InvalidInput(
            f"`periodic` must be a bool or {n} bools (one per axis), got {periodic!r}")
    return tuple(bool(p) for p in per)


# ------------------------------------------------- multilinear interpolation, written once
# The pieces below are inlined (numba IR) into the per-dimension simulation kernels that
# interpolate a grid table at every RK4 stage: the compiled rollouts
# (densafe.density.rollout._make_fused) and the compiled verification
# (densafe.verify._make_mc); ``n`` is there a compile-time constant and the small loops
# unroll. interp_many and interp_point_ws (``n`` known at run time only) keep the same
# operations written out: inlined there, the pieces measured 1.14-1.21x slower
# (benchmarks/kernels.py, BENCHMARKS.md "One source per kernel"). The tests tie all of them
# together bit for bit.
@numba.njit(inline="always")
def off_lattice(v, lo, dx, periodic):  # type: ignore[no-untyped-def]
    """Whether coordinate ``v`` of an axis starting at ``lo``, spacing ``dx``, cannot be
    interpolated: not finite, or on a ``periodic`` axis :data:`WRAP_LIMIT` cells or more
    from ``lo``."""
    return not math.isfinite(v) or (periodic and not abs((v - lo) / dx) < WRAP_LIMIT)


@numba.njit(inline="always")
def cell_corners(X, q, n, lo, dx, shape, strides, periodic, frac, step, w, off):  # type: ignore[no-untyped-def]
    """The cell of state ``X[:, q]`` (X (n, Q)) and its ``2^n`` corners: weights into ``w``,
    flat node numbers into ``off`` (``frac``, ``step``: scratch of ``n``). A state is a
    column, not a view ``X[:, q]``: a view per state costs its reference counts.

    Bounded axes clamp to the box; periodic axes wrap (the neighbour above the last node is
    node 0, across the seam). The weights are built by doubling: ``2 + 4 + ... + 2^n``
    products.
    """
    base = 0
    for k in range(n):
        t = (X[k, q] - lo[k]) / dx[k]
        nk = shape[k]
        if periodic[k]:
            t = t - nk * np.floor(t / nk)
            if t >= nk or t < 0.0:  # rounding up to nk; t < 0 never seen below WRAP_LIMIT
                t = 0.0
            i = int(t)
            if i > nk - 1:
                i = nk - 1
            frac[k] = t - i
            step[k] = strides[k] if i < nk - 1 else -(nk - 1) * strides[k]
        else:
            top = nk - 1
            t = min(max(t, 0.0), float(top))
            i = min(int(t), top - 1)
            frac[k] = t - i
            step[k] = strides[k]
        base += i * strides[k]
    w[0] = 1.0
    off[0] = base
    cnt = 1
    for k in range(n):
        fk = frac[k]
        sk = step[k]
        for j in range(cnt):
            w[j + cnt] = w[j] * fk
            off[j + cnt] = off[j] + sk
            w[j] *= 1.0 - fk
        cnt *= 2


@numba.njit(inline="always")
def corner_sum(values, c, w, off, ncorner):  # type: ignore[no-untyped-def]
    """``sum_j w[j] values[c, off[j]]``: component ``c`` of the interpolant."""
    acc = 0.0
    for j in range(ncorner):
        acc += w[j] * values[c, off[j]]
    return acc


@numba.njit(cache=True)
def interp_many(values, pts, lo, dx, shape, strides, periodic, out, blo, bhi, mode):  # type: ignore[no-untyped-def]
    """Multilinear interpolation of ``values`` (c, N) at the states ``pts`` (n, Q) into ``out``.

    The one interpolation kernel of the package (grid fields, runtime policies, simulation).
    Bounded axes clamp to the box; periodic axes wrap; a NaN coordinate gives NaN, and so
    does a periodic one :data:`WRAP_LIMIT` cells or more from ``lo``. A state outside the
    bounds ``[blo, bhi]`` (per axis, ``-inf``/``inf`` where there are none) or not finite
    is handled by ``mode``: 0 clamp (a non-finite state gives NaN), 1 NaN,
    2 stop and return its index. Returns -1 when every state was interpolated. One fused
    loop: no per-point call, no allocation. (The cell search and the corner weights are
    :func:`cell_corners`'s operations, written out: see the note above it.)
    """
    n = pts.shape[0]
    nc = values.shape[0]
    ncorner = 1 << n
    frac = np.empty(n)
    step = np.empty(n, np.int64)
    w = np.empty(ncorner)
    off = np.empty(ncorner, np.int64)
    for q in range(pts.shape[1]):
        bad = False
        outside = False
        for k in range(n):
            v = pts[k, q]
            if not np.isfinite(v) or (periodic[k] and not abs((v - lo[k]) / dx[k]) < WRAP_LIMIT):
                bad = True
            elif v < blo[k] or v > bhi[k]:
                outside = True
        if (bad or outside) and mode == 2:
            return q
        if bad or (outside and mode == 1):
            for c in range(nc):
                out[c, q] = np.nan
            continue
        base = 0
        for k in range(n):
            t = (pts[k, q] - lo[k]) / dx[k]
            nk = shape[k]
            if periodic[k]:
                t = t - nk * np.floor(t / nk)
                if t >= nk or t < 0.0:  # rounding up to nk; t < 0 never seen below WRAP_LIMIT
                    t = 0.0
                i = int(t)
                if i > nk - 1:
                    i = nk - 1
                frac[k] = t - i
                # the neighbour above the last node is node 0, across the seam
                step[k] = strides[k] if i < nk - 1 else -(nk - 1) * strides[k]
            else:
                top = nk - 1
                t = min(max(t, 0.0), float(top))
                i = min(int(t), top - 1)
                frac[k] = t - i
                step[k] = strides[k]
            base += i * strides[k]
        # corner weights and offsets by doubling: 2 + 4 + ... + 2^n products
        w[0] = 1.0
        off[0] = base
        cnt = 1
        for k in range(n):
            fk = frac[k]
            sk = step[k]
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
    return -1


@numba.njit(cache=True)
def interp_workspace(n):  # type: ignore[no-untyped-def]
    """Scratch ``(frac, step, w, off)`` of :func:`interp_point_ws` for states of ``n`` axes."""
    return (np.empty(n), np.empty(n, np.int64), np.empty(1 << n), np.empty(1 << n, np.int64))


@numba.njit(cache=True)
def interp_point_ws(  # type: ignore[no-untyped-def]
    values, x, lo, dx, shape, strides, periodic, out, q, frac, step, w, off
):
    """:func:`interp_many`'s arithmetic at one state ``x`` (n,), clamped, into ``out[:, q]``.

    Allocation-free for loops that interpolate one state at a time (compiled simulators):
    the scratch comes from :func:`interp_workspace`. A non-finite state gives NaN. Tested
    equal to :func:`interp_many` bit for bit (written out as it: see :func:`cell_corners`).
    """
    n = x.shape[0]
    nc = values.shape[0]
    for k in range(n):
        v = x[k]
        if not np.isfinite(v) or (periodic[k] and not abs((v - lo[k]) / dx[k]) < WRAP_LIMIT):
            for c in range(nc):
                out[c, q] = np.nan
            return
    base = 0
    for k in range(n):
        t = (x[k] - lo[k]) / dx[k]
        nk = shape[k]
        if periodic[k]:
            t = t - nk * np.floor(t / nk)
            if t >= nk or t < 0.0:
                t = 0.0
            i = int(t)
            if i > nk - 1:
                i = nk - 1
            frac[k] = t - i
            step[k] = strides[k] if i < nk - 1 else -(nk - 1) * strides[k]
        else:
            top = nk - 1
            t = min(max(t, 0.0), float(top))
            i = min(int(t), top - 1)
            frac[k] = t - i
            step[k] = strides[k]
        base += i * strides[k]
    w[0] = 1.0
    off[0] = base
    cnt = 1
    for k in range(n):
        fk = frac[k]
        sk = step[k]
        for j in range(cnt):
            w[j + cnt] = w[j] * fk
            off[j + cnt] = off[j] + sk
            w[j] *= 1.0 - fk
        cnt *= 2
    for c in range(nc):
        acc = 0.0
        for j in range(1 << n):
            acc += w[j] * values[c, off[j]]
        out[c, q] = acc


@numba.njit(cache=True)
def interp_point(values, x, lo, dx, shape, strides, periodic, out, q):  # type: ignore[no-untyped-def]
    """:func:`interp_point_ws` with scratch of its own (one-off calls)."""
    frac, step, w, off = interp_workspace(x.shape[0])
    interp_point_ws(values, x, lo, dx, shape, strides, periodic, out, q, frac, step, w, off)
