"""The upwind system ``kappa I - A_u`` held in compact form: ``n + 2`` numbers a node.

The upwind generator couples a node to at most ONE neighbour per axis: the forward one
where the drift component is positive, the backward one where it is negative
(:mod:`densafe.hjb.operator`). So the whole matrix is the signed table

    ``H[i, k] = f_k(x_i) / dx_k``   (0 where that neighbour is missing),

one number per node and axis: the off-diagonal of axis ``k`` is ``min(H, 0)`` in the
backward slot and ``-max(H, 0)`` in the forward slot, and the diagonal is ``kappa`` plus
the sum of their magnitudes (kept, as ``diag``, because it also holds the couplings across
periodic seams). ILU(0) of such a (2n+1)-point stencil keeps A's off-diagonals and changes
only the pivots (:func:`densafe.hjb.stencil._ilu0_tables`), so its factors are ``H`` and
the inverse pivots ``dinv`` again: the unit-triangular entries ``D~^{-1} L`` and
``D~^{-1} U`` are formed on the fly inside the sweeps.

The tables are built directly in the reflected node order that ILU(0) uses (the
reflection is chosen from the drift by the same fill estimate as
:func:`densafe.hjb.stencil._choose_reflection`; reflecting axis ``k`` negates column
``k``), so the solve never touches a slot table:

=====================  ==========  ===========================================
array                  B/node      note
=====================  ==========  ===========================================
``H``                  ``8 n``     signed couplings, reflected order [4-D: 32]
``diag``               8           diagonal, reflected order
``dinv``               8           inverse ILU(0) pivots
seam lists             ~0          boundary faces of periodic axes only
Eisenstat scratch      16          two vectors (``t``, ``y``)
=====================  ==========  ===========================================

That is ``8 n + 32`` B/node [64 in 4-D] against ``8 (2n+1) + 16 n + 16`` [152] for a slot
table and its factors. BiCGSTAB adds six vectors and the transformed right-hand side (56).
Every other use (``S``, ``to_csr``, ``transpose``, Jacobi, multigrid, another ordering)
builds the slot table on first use, equal entry by entry to
:meth:`densafe.hjb.stencil.StencilSystem.from_drift` (tested). The transpose ``M^T`` (the
discrete adjoint's matrix) is solved on the same tables by :meth:`UpwindSystem.transposed`
(:class:`TransposedUpwindSystem`: the same 64 B/node, ILU(0) the transpose of ``M``'s).
"""

from __future__ import annotations

from typing import Any

import numba
import numpy as np
from numpy.typing import NDArray

from densafe.errors import InvalidInput
from densafe.hjb._sweeps import (
    _c_lower,
    _c_true_norm2,
    _c_upper,
    _c_upper_times,
    _ct_eisenstat,
    _ct_lower,
    _ct_residual,
    _ct_true_norm2,
    _ct_upper,
    _ct_upper_times,
    _eisenstat,
)
from densafe.hjb.operator import UpwindStencil
from densafe.hjb.stencil import (
    _FILL_SAMPLES,
    SplitILU,
    StencilSystem,
    _reflect_vector,
    _reflection_maps,
    _reflection_score,
)

__all__ = ["TransposedUpwindSystem", "UpwindSystem"]

Array = NDArray[np.float64]


# ---------------------------------------------------------------------- building
@numba.njit(cache=True)
def _row_slots(f, inv_dx, shape, periodic, kappa, i, row):  # type: ignore[no-untyped-def]
    """Slot-table row ``i`` of ``kappa I - A_u`` (in-range part: seam slots 0, their
    coefficients on the diagonal), with the same arithmetic as
    :func:`densafe.hjb.operator._system_table`."""
    n = f.shape[0]
    K = 2 * n + 1
    rem = i
    s = 0.0
    for k in range(n - 1, -1, -1):
        ik = rem % shape[k]
        rem //= shape[k]
        fk = f[k, i]
        fw = fk * inv_dx[k] if fk > 0.0 else 0.0
        bw = -fk * inv_dx[k] if fk < 0.0 else 0.0
        if not periodic[k]:
            if ik == 0:
                bw = 0.0
            if ik == shape[k] - 1:
                fw = 0.0
        row[k] = bw
        row[K - 1 - k] = fw
    for a in range(K):
        if a != n:
            s += row[a]
            row[a] = -row[a]
    row[n] = s + kappa
    rem = i
    for k in range(n - 1, -1, -1):  # seam slots carry nothing in range
        ik = rem % shape[k]
        rem //= shape[k]
        if periodic[k]:
            if ik == 0:
                row[k] = 0.0
            if ik == shape[k] - 1:
                row[K - 1 - k] = 0.0
    return row


@numba.njit(cache=True)
def _fill_weights_drift(f, inv_dx, shape, periodic, kappa, offs, step):  # type: ignore[no-untyped-def]
    """:func:`densafe.hjb.stencil._fill_weights` of the in-range slot table, its rows
    computed from the drift on the fly (no table)."""
    n, N = f.shape
    K = 2 * n + 1
    W = np.zeros((K, K))
    ri = np.empty(K)
    rk = np.empty(K)
    for i in range(0, N, step):
        _row_slots(f, inv_dx, shape, periodic, kappa, i, ri)
        di = ri[n]
        for a in range(K):
            la = ri[a]
            if a == n or la == 0.0:
                continue
            k = i + offs[a]
            _row_slots(f, inv_dx, shape, periodic, kappa, k, rk)
            w = la / (rk[n] * di)
            for cc in range(K):
                if cc != n and cc != K - 1 - a:
                    W[a, cc] += w * rk[cc]
    return W


@numba.njit(cache=True)
def _compact_tables(f, inv_dx, shape, periodic, kappa, flips, H, diag):  # type: ignore[no-untyped-def]
    """``H`` and ``diag`` in the node order with the axes ``flips`` reversed.

    Natural node ``i`` goes to row ``i'`` (its multi-index with the flipped axes reversed);
    ``H[i', k] = f_k / dx_k``, negated on a flipped axis, and 0 where the neighbour it
    points to is missing (past a bounded edge) or across a periodic seam (those couplings
    travel in the seam lists). ``diag`` is ``kappa`` plus the generator's off-diagonals,
    added in the slot order of :func:`densafe.hjb.operator._system_table` (the same
    number, bit for bit).
    """
    n, N = f.shape
    idx = np.zeros(n, dtype=np.int64)
    st = np.ones(n, dtype=np.int64)
    for k in range(n - 2, -1, -1):
        st[k] = st[k + 1] * shape[k + 1]
    fw = np.empty(n)
    bw = np.empty(n)
    ip = 0  # the row of node i in the reflected order
    for k in range(n):
        if flips[k]:
            ip += (shape[k] - 1) * st[k]
    for i in range(N):
        for k in range(n):
            fk = f[k, i]
            h = fk * inv_dx[k]
            fwk = h if fk > 0.0 else 0.0
            bwk = -h if fk < 0.0 else 0.0
            last = idx[k] == shape[k] - 1
            first = idx[k] == 0
            if not periodic[k]:
                if first:
                    bwk = 0.0
                if last:
                    fwk = 0.0
            fw[k] = fwk
            bw[k] = bwk
            # the in-range coupling: none past an edge (zeroed above) or across a seam
            if fwk != 0.0 and not last:
                hk = h
            elif bwk != 0.0 and not first:
                hk = h
            else:
                hk = 0.0
            H[ip, k] = -hk if flips[k] else hk
        s = 0.0
        for k in range(n):
            s += bw[k]
        for k in range(n - 1, -1, -1):
            s += fw[k]
        diag[ip] = s + kappa
        # advance the multi-index (C order: the last axis fastest) and its reflected row
        k = n - 1
        while k >= 0:
            idx[k] += 1
            ip += -st[k] if flips[k] else st[k]
            if idx[k] < shape[k]:
                break
            idx[k] = 0
            ip -= -shape[k] * st[k] if flips[k] else shape[k] * st[k]
            k -= 1
    return H, diag


@numba.njit(cache=True)
def _compact_pivots(H, diag, st, dinv):  # type: ignore[no-untyped-def]
    """Inverse ILU(0) pivots: ``D~_i = a_ii - sum_{lower k} a_ik a_ki / D~_k``, as
    :func:`densafe.hjb.stencil._ilu0_tables` (same arithmetic)."""
    N, nd = H.shape
    for i in range(N):
        acc = 0.0
        for a in range(nd):
            lower = H[i, a]
            if lower < 0.0:
                k = i - st[a]
                hk = H[k, a]
                if hk > 0.0:
                    acc += lower * ((-hk) * dinv[k])
        dinv[i] = 1.0 / (diag[i] - acc)
    return dinv


# ---------------------------------------------------------------------- applying
@numba.njit(cache=True)
def _c_residual(H, diag, st, wr, wc, wv, x, b, out):  # type: ignore[no-untyped-def]
    """``out = b - A x`` (reflected order; ``(wr, wc, wv)`` the raw seam couplings)."""
    N, nd = H.shape
    for i in range(N):
        s = b[i] - diag[i] * x[i]
        for a in range(nd):
            h = H[i, a]
            if h < 0.0:
                s -= h * x[i - st[a]]
            elif h > 0.0:
                s += h * x[i + st[a]]
        out[i] = s
    for e in range(wr.shape[0]):
        out[wr[e]] -= wv[e] * x[wc[e]]
    return out


@numba.njit(cache=True)
def _c_slot_table(H, diag, perm, flips, S):  # type: ignore[no-untyped-def]
    """The in-range slot table (natural order) of the compact tables."""
    N, nd = H.shape
    K = 2 * nd + 1
    for i in range(N):
        p = perm[i]
        for a in range(nd):
            h = -H[i, a] if flips[a] else H[i, a]
            S[p, a] = h if h < 0.0 else 0.0
            S[p, K - 1 - a] = -h if h > 0.0 else 0.0
        S[p, nd] = diag[i]
    return S


# ---------------------------------------------------------------------- the system
class _CompactTables:
    """What :class:`UpwindSystem` (``M``) and :class:`TransposedUpwindSystem` (``M^T``)
    share: the compact tables ``H, diag, dinv`` in the reflected order ``flips``, the seam
    lists, and the residual from them with the class's own kernel."""

    # set by the subclasses (StencilSystem's seam lists and slot table among them)
    H: Any
    diag: Any
    dinv: Any
    flips: Any
    strides: Any
    shape: Any
    seam_rows: Any
    seam_slots: Any
    seam_cols: Any
    seam_vals: Any
    _wr: Any
    _wc: Any
    _wraw: Any
    _wv: Any
    _t: Any
    _y: Any
    _S: Array | None
    #: ``(H, diag, strides, wr, wc, wraw, x, b, out) -> b - A x`` in the reflected order
    _residual_kernel: Any

    @property
    def size(self) -> int:
        return int(self.H.shape[0])

    def nbytes(self) -> dict[str, int]:
        """The compact tables (shared by ``M`` and ``M^T``), this system's seam lists and
        sweep scratch, and a slot table only once one was built."""
        out = {"H": self.H.nbytes, "diag": self.diag.nbytes, "dinv": self.dinv.nbytes,
               "seam": sum(a.nbytes for a in (self.seam_rows, self.seam_slots, self.seam_cols,
                                              self.seam_vals, self._wr, self._wc,
                                              self._wraw, self._wv)),
               "scratch": self._t.nbytes + self._y.nbytes}
        if self._S is not None:
            out.update(super().nbytes())  # type: ignore[misc]
        return out

    def residual(self, x: Array, b: Array) -> Array:
        """``b - A @ x`` (``A`` this system's matrix, ``M`` or ``M^T``) from the compact
        tables."""
        fl = self.flips
        x = _reflect_vector(np.ascontiguousarray(x, dtype=float), self.shape, fl)
        b = _reflect_vector(np.ascontiguousarray(b, dtype=float), self.shape, fl)
        r = self._residual_kernel(self.H, self.diag, self.strides, self._wr, self._wc,
                                  self._wraw, x, b, np.empty_like(x))
        out: Array = _reflect_vector(r, self.shape, fl)
        return out

    def matvec(self, x: Array) -> Array:
        """``A @ x`` from the compact tables."""
        x = np.ascontiguousarray(x, dtype=float)
        out: Array = -self.residual(x, np.zeros_like(x))
        return out


class UpwindSystem(_CompactTables, StencilSystem):
    """``kappa I - A_u`` of the upwind scheme in compact form (module docstring).

    A :class:`~densafe.hjb.stencil.StencilSystem`: :func:`~densafe.hjb.linsolve.
    solve_linear` takes it, and with ILU(0) in its ``ordering`` (the default) solves it
    from the compact tables alone, in about a third of the memory. ``S`` and everything
    built on it are made on first use.

    Parameters
    ----------
    stencil : UpwindStencil
    drift : ndarray, shape ``(n, *grid.shape)``
        The closed-loop velocity at every node (finite).
    kappa : float
    ordering : {"auto", "natural"}
        The node order of the compact tables (:class:`~densafe.hjb.linsolve.
        LinearSolverSettings`).
    """

    def __init__(self, stencil: UpwindStencil, drift: Array, kappa: float,
                 ordering: str = "auto") -> None:
        g = stencil.grid
        n = g.ndim
        if ordering not in ("auto", "natural"):
            raise InvalidInput(f"`ordering` must be 'auto' or 'natural', got {ordering!r}")
        f = np.ascontiguousarray(drift, dtype=np.float64).reshape(n, -1)
        if f.shape[1] != g.size:
            raise InvalidInput(f"`drift` must have shape {(n,) + g.shape}, got {np.shape(drift)}")
        if not np.all(np.isfinite(f)):
            raise InvalidInput("`drift` must be finite at every grid node")
        kappa = float(kappa)
        if not (np.isfinite(kappa) and kappa >= 0.0):
            raise InvalidInput(f"`kappa` must be finite and >= 0, got {kappa!r}")
        inv_dx = 1.0 / np.asarray(g.spacing, dtype=np.float64)
        shape = np.asarray(g.shape, dtype=np.int64)
        per = np.asarray(g.periodic, dtype=np.bool_)
        rows, slots, cols = stencil.seam
        if rows.size:  # the seam coefficients, as the slot table would hold them
            axis = np.where(slots < n, slots, 2 * n - slots)
            fk = f[axis, rows] * inv_dx[axis]
            vals = np.where(slots > n, -np.maximum(fk, 0.0), np.minimum(fk, 0.0))
        else:
            vals = np.zeros(0)
        self._init(None, g.shape, g.periodic, rows, slots, cols, vals)
        if ordering == "auto":
            step = max(1, g.size // _FILL_SAMPLES)
            W = _fill_weights_drift(f, inv_dx, shape, per, kappa, self.offsets, step)
            flips = _reflection_score(W, n)
        else:
            flips = (False,) * n
        self.ordering = ordering
        self.flips = flips
        self.strides = np.ascontiguousarray(self.offsets[n + 1:][::-1])
        self.H = np.empty((g.size, n))
        self.diag = np.empty(g.size)
        _compact_tables(f, inv_dx, shape, per, kappa, np.asarray(flips, dtype=np.bool_),
                        self.H, self.diag)
        self.dinv = _compact_pivots(self.H, self.diag, self.strides, np.empty(g.size))
        perm, _ = _reflection_maps(g.shape, flips)
        wr, wc = perm[rows], perm[cols]  # perm is an involution: old -> new too
        order = np.lexsort((wc, wr))
        self._wr = np.ascontiguousarray(wr[order])
        self._wc = np.ascontiguousarray(wc[order])
        self._wraw = np.ascontiguousarray(vals[order])
        self._wv = self._wraw * self.dinv[self._wr]
        self._t = np.empty(0)
        self._y = np.empty(0)

    # the slot table, made only when asked for
    @property
    def S(self) -> Array:
        if self._S is None:
            perm, _ = _reflection_maps(self.shape, self.flips)
            self._S = _c_slot_table(self.H, self.diag, perm,
                                    np.asarray(self.flips, dtype=np.bool_),
                                    np.empty((self.H.shape[0], 2 * self.nd + 1)))
        return self._S

    _residual_kernel = staticmethod(_c_residual)

    def split_ilu(self, ordering: str = "auto") -> SplitILU | None:
        if ordering != self.ordering:
            return super().split_ilu(ordering)
        if not (bool(np.all(self.dinv > 0)) and bool(np.all(np.isfinite(self.dinv)))):
            return None
        return _CompactILU(self)

    def transposed(self) -> TransposedUpwindSystem:
        """``M^T`` on the same compact tables (no slot table; the discrete adjoint's
        matrix): :class:`TransposedUpwindSystem`. The tables are shared, not copied."""
        return TransposedUpwindSystem(self)


class _CompactILU:
    """:class:`densafe.hjb.stencil.SplitILU` of an :class:`UpwindSystem`."""

    def __init__(self, system: UpwindSystem) -> None:
        self.s = system
        self.flips = system.flips
        if system._t.shape[0] != system.size:  # the sweeps' scratch, made once
            system._t = np.empty(system.size)
            system._y = np.empty(system.size)

    def lower(self, b: Array, out: Array) -> Array:
        s = self.s
        r: Array = _c_lower(s.H, s.dinv, s.strides, b, out)
        return r

    def upper(self, y: Array, out: Array) -> Array:
        s = self.s
        r: Array = _c_upper(s.H, s.dinv, s.strides, y, out)
        return r

    def upper_times(self, x: Array, out: Array) -> Array:
        s = self.s
        r: Array = _c_upper_times(s.H, s.dinv, s.strides, x, out)
        return r

    def apply(self, v: Array, out: Array) -> Array:
        s = self.s
        r: Array = _eisenstat(s.H, None, s.diag, s.dinv, s.strides, s._wr, s._wc,
                              s._wv, v, s._t, s._y, out)
        return r

    def true_norm2(self, r: Array) -> float:
        s = self.s
        return float(_c_true_norm2(s.H, s.dinv, s.strides, r))


class TransposedUpwindSystem(_CompactTables, StencilSystem):
    """``(kappa I - A_u)^T`` on the compact tables of an :class:`UpwindSystem`.

    The discrete adjoint's matrix without a slot table: row ``i`` of ``M^T`` gathers the
    couplings that point *into* node ``i`` from the neighbours' rows of ``H`` (one on each
    side per axis at most), in the reflected order of ``M``. ILU(0) of ``M^T`` in that
    order is the transpose of ``M``'s ILU(0) (the pivots ``D~_i = a_ii - sum a_ik a_ki /
    D~_k`` are symmetric in the two couplings), so ``dinv`` serves both and the solve
    holds ``8 n + 32`` B/node [64 in 4-D] against ``8 (2n+1) + 16 n + 16`` [152] for the
    transposed slot table and its factors (and 72 more while that table is built from
    ``M``'s). Eisenstat's trick as for ``M`` (:func:`densafe.hjb._sweeps._ct_eisenstat`).
    Other solvers and orderings build the transposed slot table on first use.

    Parameters
    ----------
    base : UpwindSystem
        ``M``; its tables are shared, not copied.
    """

    def __init__(self, base: UpwindSystem) -> None:
        if not isinstance(base, UpwindSystem):
            raise InvalidInput(f"`base` must be an UpwindSystem, got {type(base).__name__}")
        n = base.nd
        K = 2 * n + 1
        rows, cols = base.seam_cols, base.seam_rows  # entry (i, j) of M is (j, i) of M^T
        slots = K - 1 - base.seam_slots
        order = np.lexsort((cols, rows))
        self._init(None, base.shape, base.periodic, rows[order], slots[order], cols[order],
                   base.seam_vals[order])
        self.base = base
        self.ordering = base.ordering
        self.flips = base.flips
        self.strides = base.strides
        self.H, self.diag, self.dinv = base.H, base.diag, base.dinv
        wr, wc, wraw = base._wc, base._wr, base._wraw
        order = np.lexsort((wc, wr))
        self._wr = np.ascontiguousarray(wr[order])
        self._wc = np.ascontiguousarray(wc[order])
        self._wraw = np.ascontiguousarray(wraw[order])
        self._wv = self._wraw * self.dinv[self._wr]
        self._t = np.empty(0)
        self._y = np.empty(0)

    @property
    def S(self) -> Array:
        """The transposed in-range slot table (natural order), made only when asked for."""
        if self._S is None:
            held = self.base._S
            self._S = StencilSystem._from_parts(
                self.base.S, self.shape, self.periodic, self.base.seam_rows,
                self.base.seam_slots, self.base.seam_cols, self.base.seam_vals).transpose().S
            self.base._S = held  # M's table is not kept for M^T's sake
        return self._S

    @property
    def diagonal(self) -> Array:
        """``(N,)`` the diagonal in the natural order (equal to ``M``'s)."""
        if self._diagonal is None:
            self._diagonal = np.ascontiguousarray(
                _reflect_vector(self.diag, self.shape, self.flips))
        return self._diagonal

    _residual_kernel = staticmethod(_ct_residual)

    def split_ilu(self, ordering: str = "auto") -> SplitILU | None:
        if ordering != self.ordering:
            return super().split_ilu(ordering)
        if not (bool(np.all(self.dinv > 0)) and bool(np.all(np.isfinite(self.dinv)))):
            return None
        return _TransposedILU(self)


class _TransposedILU:
    """:class:`densafe.hjb.stencil.SplitILU` of a :class:`TransposedUpwindSystem`."""

    def __init__(self, system: TransposedUpwindSystem) -> None:
        self.s = system
        self.flips = system.flips
        if system._t.shape[0] != system.size:
            system._t = np.empty(system.size)
            system._y = np.empty(system.size)

    def lower(self, b: Array, out: Array) -> Array:
        s = self.s
        r: Array = _ct_lower(s.H, s.dinv, s.strides, b, out)
        return r

    def upper(self, y: Array, out: Array) -> Array:
        s = self.s
        r: Array = _ct_upper(s.H, s.dinv, s.strides, y, out)
        return r

    def upper_times(self, x: Array, out: Array) -> Array:
        s = self.s
        r: Array = _ct_upper_times(s.H, s.dinv, s.strides, x, out)
        return r

    def apply(self, v: Array, out: Array) -> Array:
        s = self.s
        r: Array = _ct_eisenstat(s.H, s.diag, s.dinv, s.strides, s._wr, s._wc, s._wv, v,
                                 s._t, s._y, out)
        return r

    def true_norm2(self, r: Array) -> float:
        s = self.s
        return float(_ct_true_norm2(s.H, s.dinv, s.strides, r))
