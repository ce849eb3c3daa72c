"""Linear systems in stencil form: the slot table, its kernels and its ILU(0).

The matrix of one policy evaluation, ``kappa I - A_u``, is kept as a table ``S`` of shape
``(N, 2n+1)`` whose columns are the coefficients of the neighbours at ``offsets`` (see
:class:`densafe.hjb.operator.UpwindStencil`), plus a short COO list of seam couplings on
periodic axes. This module holds that :class:`StencilSystem`, the compiled kernels that
walk it (products, residuals, the triangular sweeps of ILU(0) and Eisenstat's trick) and
the choice of the node reflection for ILU(0). The solvers are in
:mod:`densafe.hjb.linsolve` (which describes the method and the memory budget), the
aggregation multigrid in :mod:`densafe.hjb.multigrid`; both build on this module and
nothing here imports them.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import Protocol

import numba
import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from densafe.errors import InvalidInput
from densafe.hjb._sweeps import (
    _eisenstat,
    _true_norm2,
    _unit_lower,
    _unit_upper,
    _unit_upper_times,
)
from densafe.hjb.operator import UpwindStencil, seam_index

__all__ = ["ORDERINGS", "PRECONDITIONERS", "Hierarchy", "SplitILU", "StencilSystem"]

Array = NDArray[np.float64]

PRECONDITIONERS = ("ilu0", "jacobi", "mg")
ORDERINGS = ("auto", "natural")
_FILL_SAMPLES = 40000  # rows sampled by the reflection estimate


class Hierarchy(Protocol):
    """What a :class:`StencilSystem` keeps of a preconditioner hierarchy built on it (the
    multigrid of :mod:`densafe.hjb.multigrid`): it caches it and counts its bytes."""

    @property
    def nbytes(self) -> int:
        """Bytes held beyond the system's own table."""


# ---------------------------------------------------------------------------- kernels
@numba.njit(cache=True)
def _matvec(S, offs, x, out):  # type: ignore[no-untyped-def]
    N, K = S.shape
    for i in range(N):
        s = 0.0
        for a in range(K):
            j = i + offs[a]
            if 0 <= j < N:  # out-of-range slots carry a zero coefficient
                s += S[i, a] * x[j]
        out[i] = s
    return out


@numba.njit(cache=True)
def _residual(S, offs, x, b, out):  # type: ignore[no-untyped-def]
    N, K = S.shape
    for i in range(N):
        s = b[i]
        for a in range(K):
            j = i + offs[a]
            if 0 <= j < N:
                s -= S[i, a] * x[j]
        out[i] = s
    return out


@numba.njit(cache=True)
def _ilu0_tables(S, perm, cols, offs, nd):  # type: ignore[no-untyped-def]
    """Unit-triangular ILU(0) factors of a (2n+1)-point stencil, in one sweep.

    For such a stencil the fill of ILU(0) never lands inside the pattern except on the
    diagonal, so L and U keep A's off-diagonals and only the pivots ``D~`` change:
    ``D~_i = a_ii - sum_{lower k} a_ik a_ki / D~_k``. Returns ``Lh = D~^{-1} L`` and
    ``Uh = D~^{-1} U`` as ``(N, n)`` tables (column ``a`` pairs with stride ``s_a``,
    ``s_0 > ... > s_{n-1}``), ``c = diag(A) / D~ - 2`` and ``1 / D~`` (the pivots
    themselves are not kept: ``D~ = 1 / dinv`` where needed). Returns
    ``(dinv, c, Lh, Uh)``.

    Row ``i`` of the reordered system is row ``perm[i]`` of ``S`` with its slots
    permuted by ``cols`` (an axis reflection; see :func:`_reflection_maps`).
    """
    N, K = S.shape
    dinv = np.empty(N)
    c = np.empty(N)
    Lh = np.empty((N, nd))
    Uh = np.empty((N, nd))
    for i in range(N):
        pi = perm[i]
        acc = 0.0
        for a in range(nd):
            lower = S[pi, cols[a]]
            Lh[i, a] = lower
            Uh[i, a] = S[pi, cols[K - 1 - a]]
            if lower != 0.0:
                k = i + offs[a]
                acc += lower * Uh[k, a]  # a_ik a_ki / D~_k: row k is already scaled
        diag = S[pi, nd]
        d = diag - acc
        di = 1.0 / d
        dinv[i] = di
        c[i] = diag * di - 2.0
        for a in range(nd):
            Lh[i, a] *= di
            Uh[i, a] *= di
    return dinv, c, Lh, Uh


@numba.njit(cache=True)
def _seam_add(rows, cols, vals, x, out, sign):  # type: ignore[no-untyped-def]
    """``out[rows] += sign * vals * x[cols]`` (the seam part of a product; rows may repeat)."""
    for e in range(rows.shape[0]):
        out[rows[e]] += sign * vals[e] * x[cols[e]]
    return out


@numba.njit(cache=True)
def _fill_weights(S, offs, step):  # type: ignore[no-untyped-def]
    """``W[a, c]``: sampled weight of the ILU(0) fill made by slot ``a`` of a row and slot
    ``c`` of that neighbour's row (diagonals in place of pivots)."""
    N, K = S.shape
    n = (K - 1) // 2
    W = np.zeros((K, K))
    for i in range(0, N, step):
        di = S[i, n]
        for a in range(K):
            la = S[i, a]
            if a == n or la == 0.0:
                continue
            k = i + offs[a]
            w = la / (S[k, n] * di)
            for cc in range(K):
                if cc != n and cc != K - 1 - a:
                    W[a, cc] += w * S[k, cc]
    return W


@numba.njit(cache=True)
def _dot(a, b):  # type: ignore[no-untyped-def]
    # a plain loop: BLAS threads that spin between calls starve a busy 2-core machine
    s = 0.0
    for i in range(a.shape[0]):
        s += a[i] * b[i]
    return s


# --------------------------------------------------------------------- the system
def _offsets(shape: tuple[int, ...]) -> NDArray[np.int64]:
    strides = []
    s = 1
    for n in reversed(shape):
        strides.append(s)
        s *= n
    st = np.asarray(list(reversed(strides)), dtype=np.int64)
    return np.concatenate([-st, [0], st[::-1]]).astype(np.int64)


def _reflection_maps(
    shape: tuple[int, ...], flips: tuple[bool, ...]
) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Node and slot maps of the node order with the axes ``flips`` reversed.

    Node ``i`` of the new order is node ``perm[i]`` of the old; reversing axis k also
    swaps its backward and forward slots (columns ``k`` and ``2n - k``): new slot ``a`` is
    old slot ``cols[a]``.
    """
    n = len(shape)
    K = 2 * n + 1
    cols = np.arange(K, dtype=np.int64)
    for k in range(n):
        if flips[k]:
            cols[k], cols[K - 1 - k] = K - 1 - k, k
    sl = tuple(slice(None, None, -1) if f else slice(None) for f in flips)
    perm = np.ascontiguousarray(
        np.arange(int(np.prod(shape)), dtype=np.int64).reshape(shape)[sl].ravel()
    )
    return perm, cols


def _reflect_vector(v: Array, shape: tuple[int, ...], flips: tuple[bool, ...]) -> Array:
    """``v`` in the reflected node order (an involution: also maps it back)."""
    if not any(flips):
        return v
    sl = tuple(slice(None, None, -1) if f else slice(None) for f in flips)
    return np.ascontiguousarray(v.reshape(shape)[sl].ravel())


def _choose_reflection(S: Array, offs: NDArray[np.int64], n: int) -> tuple[bool, ...]:
    """The axis reflection with the least estimated ILU(0) dropped fill (module docstring).

    All ``2^n`` reflections are scored (a sum over a ``(2n+1)^2`` table each). Reflecting
    every axis reverses the whole order, which turns the LU into a UL factorization: the
    fill then runs through different intermediate nodes, so the estimate is *not*
    symmetric under it (measured: 4% fewer iterations in total over 33 test systems than
    scoring half the set, 21 -> 20 on the Segway). Ties keep the earlier candidate, the
    natural order first.
    """
    step = max(1, S.shape[0] // _FILL_SAMPLES)
    return _reflection_score(_fill_weights(S, offs, step), n)


def _reflection_score(W: Array, n: int) -> tuple[bool, ...]:
    """The reflection minimising the dropped-fill estimate of the weights ``W``
    (:func:`_fill_weights`), ties to the earlier candidate (natural order first)."""
    K = 2 * n + 1
    best: tuple[bool, ...] = (False,) * n
    best_score = np.inf
    for flips in itertools.product((False, True), repeat=n):
        lower = np.zeros(K, dtype=bool)
        for k in range(n):
            lower[K - 1 - k if flips[k] else k] = True
        upper = ~lower
        upper[n] = False
        score = float(W[np.ix_(lower, upper)].sum())
        if score < best_score * (1 - 1e-12):
            best, best_score = flips, score
    return best


@dataclass
class _ILU0:
    """ILU(0) of the system in a reflected node order, in unit-triangular form.

    ``seam_rows, seam_cols, seam_vals`` hold ``D~^{-1} W`` in the reflected order (COO,
    sorted by row); all empty without periodic axes.
    """

    flips: tuple[bool, ...]
    strides: NDArray[np.int64]
    dinv: Array
    c: Array
    Lh: Array
    Uh: Array
    seam_rows: NDArray[np.int64]
    seam_cols: NDArray[np.int64]
    seam_vals: Array

    @property
    def broke_down(self) -> bool:
        """A non-positive or non-finite pivot: not the ILU(0) of an M-matrix."""
        return not (bool(np.all(self.dinv > 0)) and bool(np.all(np.isfinite(self.dinv))))


class SplitILU(Protocol):
    """ILU(0) ``M = (D~ + L) D~^{-1} (D~ + U)`` of a system in a reflected node order, as
    Eisenstat's trick uses it. Every vector is in that order (``flips``).

    Implemented by the slot-table factors here (:class:`_TableILU`) and by those of the
    compact upwind system (:class:`densafe.hjb.compact.UpwindSystem`).
    """

    flips: tuple[bool, ...]

    def lower(self, b: Array, out: Array) -> Array:
        """``out = (I + Lh)^{-1} D~^{-1} b``: the transformed right-hand side."""

    def upper(self, y: Array, out: Array) -> Array:
        """``out = (I + Uh)^{-1} y``: back to the unknown."""

    def upper_times(self, x: Array, out: Array) -> Array:
        """``out = (I + Uh) x``: a warm start, transformed."""

    def apply(self, v: Array, out: Array) -> Array:
        """``out = (I + Lh)^{-1} D~^{-1} A (I + Uh)^{-1} v`` (two sweeps)."""

    def true_norm2(self, r: Array) -> float:
        """``||D~ (I + Lh) r||^2``: the squared true residual of a transformed residual."""


class _TableILU:
    """:class:`SplitILU` of the slot-table factors :class:`_ILU0`."""

    def __init__(self, ilu: _ILU0) -> None:
        self.ilu = ilu
        self.flips = ilu.flips
        n = ilu.dinv.shape[0]
        self._t = np.empty(n)
        self._y = np.empty(n)

    def lower(self, b: Array, out: Array) -> Array:
        r: Array = _unit_lower(self.ilu.Lh, self.ilu.strides, b * self.ilu.dinv, out)
        return r

    def upper(self, y: Array, out: Array) -> Array:
        r: Array = _unit_upper(self.ilu.Uh, self.ilu.strides, y, out)
        return r

    def upper_times(self, x: Array, out: Array) -> Array:
        r: Array = _unit_upper_times(self.ilu.Uh, self.ilu.strides, x, out)
        return r

    def apply(self, v: Array, out: Array) -> Array:
        f = self.ilu
        r: Array = _eisenstat(f.Lh, f.Uh, f.c, f.dinv, f.strides, f.seam_rows,
                              f.seam_cols, f.seam_vals, v, self._t, self._y, out)
        return r

    def true_norm2(self, r: Array) -> float:
        return float(_true_norm2(self.ilu.Lh, self.ilu.strides, self.ilu.dinv, r))


class StencilSystem:
    """The matrix ``kappa I - A_u`` in stencil form, with its preconditioner.

    Parameters
    ----------
    S : ndarray, shape (N, 2n+1)
        Slot table: ``S[i, a]`` is the coefficient of row ``i``'s neighbour in slot ``a``
        (:class:`densafe.hjb.operator.UpwindStencil`): in range at flat offset
        ``offsets[a]``, or across the seam of a periodic axis. It must be zero in a slot
        whose neighbour lies past a bounded edge.
    shape : tuple of int
        The grid shape (``prod(shape) == N``).
    periodic : sequence of bool, optional
        Which axes wrap around (default: none), as ``Grid.periodic``.

    Attributes
    ----------
    S : ndarray, shape (N, 2n+1)
        The in-range part: seam slots are zero here.
    seam_rows, seam_slots, seam_cols : ndarray of int64, shape (E,)
    seam_vals : ndarray, shape (E,)
        The seam couplings ``W`` (COO, sorted by row then column): entry
        ``(seam_rows[e], seam_cols[e])`` is ``seam_vals[e]``, from slot ``seam_slots[e]``.
    diagonal : ndarray, shape (N,)
    """

    def __init__(
        self, S: Array, shape: tuple[int, ...], periodic: tuple[bool, ...] | None = None
    ) -> None:
        shape_t = tuple(int(k) for k in shape)
        n = len(shape_t)
        per = (False,) * n if periodic is None else tuple(bool(p) for p in periodic)
        if len(per) != n:
            raise InvalidInput(f"`periodic` must have {n} entries (one per axis), got {periodic!r}")
        S = np.asarray(S, dtype=float)
        N = int(np.prod(shape_t, dtype=np.int64))
        if S.shape != (N, 2 * n + 1):
            raise InvalidInput(
                f"`S` must have shape (prod(shape), 2n+1) = {(N, 2 * n + 1)}, got {S.shape}"
            )
        if not np.all(np.isfinite(S)):
            raise InvalidInput("`S` must be finite")
        St = S.reshape(shape_t + (2 * n + 1,))
        for k in range(n):
            if not per[k] and (np.any(np.take(St[..., k], 0, axis=k))
                               or np.any(np.take(St[..., 2 * n - k], -1, axis=k))):
                raise InvalidInput(
                    f"`S` must be zero in the slots past the edge of bounded axis {k}"
                )
        rows, slots, cols = seam_index(shape_t, per)
        if rows.size:
            S = np.array(S, copy=True)
            vals = S[rows, slots]
            S[rows, slots] = 0.0
        else:
            vals = np.zeros(0)
        self._init(S, shape_t, per, rows, slots, cols, vals)

    def _init(
        self,
        S: Array | None,
        shape: tuple[int, ...],
        periodic: tuple[bool, ...],
        rows: NDArray[np.int64],
        slots: NDArray[np.int64],
        cols: NDArray[np.int64],
        vals: Array,
    ) -> None:
        self._S: Array | None = None if S is None else np.ascontiguousarray(S, dtype=float)
        self.shape = shape
        self.nd = len(shape)
        self.periodic = periodic
        self.offsets = _offsets(shape)
        self.seam_rows = np.ascontiguousarray(rows, dtype=np.int64)
        self.seam_slots = np.ascontiguousarray(slots, dtype=np.int64)
        self.seam_cols = np.ascontiguousarray(cols, dtype=np.int64)
        self.seam_vals = np.ascontiguousarray(vals, dtype=float)
        self._ilu: dict[str, _ILU0] = {}
        self._mg: dict[tuple[str, str, int, int, int], Hierarchy] = {}
        self._diagonal: Array | None = None

    @classmethod
    def _from_parts(
        cls,
        S: Array,
        shape: tuple[int, ...],
        periodic: tuple[bool, ...],
        rows: NDArray[np.int64],
        slots: NDArray[np.int64],
        cols: NDArray[np.int64],
        vals: Array,
    ) -> StencilSystem:
        """No checks: ``S`` is already the in-range table and ``(rows, ...)`` the seam."""
        obj = cls.__new__(cls)
        obj._init(S, shape, periodic, rows, slots, cols, vals)
        return obj

    @classmethod
    def from_drift(cls, stencil: UpwindStencil, drift: Array, kappa: float) -> StencilSystem:
        """``kappa I - A_u`` for the closed-loop ``drift`` (n, *grid.shape) on ``stencil``.

        Built by :meth:`UpwindStencil.system_values`, the same builder as
        :func:`densafe.hjb.operator.system_matrix`, so ``to_csr()`` equals that matrix.
        """
        g = stencil.grid
        S = stencil.system_values(drift, kappa)
        rows, slots, cols = stencil.seam
        if rows.size:
            vals = S[rows, slots]
            S[rows, slots] = 0.0
        else:
            vals = np.zeros(0)
        return cls._from_parts(S, g.shape, g.periodic, rows, slots, cols, vals)

    @property
    def S(self) -> Array:
        """``(N, 2n+1)`` the in-range slot table (seam slots zero)."""
        assert self._S is not None
        return self._S

    @property
    def size(self) -> int:
        return int(self.S.shape[0])

    @property
    def diagonal(self) -> Array:
        """``(N,)`` the diagonal (a contiguous copy, made on first use: Jacobi only)."""
        if self._diagonal is None:
            self._diagonal = np.ascontiguousarray(self.S[:, self.nd])
        return self._diagonal

    @property
    def has_seam(self) -> bool:
        """Whether there are seam couplings (some axis is periodic)."""
        return self.seam_rows.size > 0

    def nbytes(self) -> dict[str, int]:
        """Bytes held per table: the stencil, its diagonal, the seam list and every
        preconditioner built so far (ILU(0) factors, multigrid hierarchies)."""
        out = {"S": self.S.nbytes,
               "diagonal": 0 if self._diagonal is None else self._diagonal.nbytes,
               "seam": sum(a.nbytes for a in (self.seam_rows, self.seam_slots,
                                              self.seam_cols, self.seam_vals))}
        for key, ilu in self._ilu.items():
            for name in ("dinv", "c", "Lh", "Uh", "seam_rows", "seam_cols", "seam_vals"):
                out[f"ilu0[{key}].{name}"] = getattr(ilu, name).nbytes
        for mg in self._mg.values():
            out["multigrid"] = mg.nbytes
        return out

    def table(self) -> Array:
        """The full slot table ``(N, 2n+1)``, seam coefficients in their slots (a copy)."""
        T = self.S.copy()
        T[self.seam_rows, self.seam_slots] = self.seam_vals
        return T

    def matvec(self, x: Array) -> Array:
        """``M @ x`` for ``x`` of shape (N,)."""
        x = np.ascontiguousarray(x, dtype=float)
        out = _matvec(self.S, self.offsets, x, np.empty_like(x))
        if self.has_seam:
            _seam_add(self.seam_rows, self.seam_cols, self.seam_vals, x, out, 1.0)
        result: Array = out
        return result

    def residual(self, x: Array, b: Array) -> Array:
        """``b - M @ x``."""
        x = np.ascontiguousarray(x, dtype=float)
        out = _residual(self.S, self.offsets, x, np.ascontiguousarray(b, dtype=float),
                        np.empty_like(x))
        if self.has_seam:
            _seam_add(self.seam_rows, self.seam_cols, self.seam_vals, x, out, -1.0)
        result: Array = out
        return result

    def residual_norm(self, x: Array, b: Array) -> float:
        """``||b - M @ x||`` (2-norm)."""
        r = self.residual(x, b)
        return float(np.sqrt(_dot(r, r)))

    def to_csr(self) -> sp.csr_matrix:
        """The matrix in CSR form (seam entries included; zero off-diagonals dropped)."""
        return _stencil_to_csr(self.S, self.offsets, self.seam_rows, self.seam_cols,
                               self.seam_vals)

    def transpose(self) -> StencilSystem:
        """The transposed system, again in stencil form (the discrete adjoint's matrix).

        Entry ``(i, i + o_a)`` is ``S[i, a]``; in the transpose it sits in row ``i + o_a`` at
        the mirror offset ``-o_a``. A seam entry ``(i, j)`` of slot ``a`` becomes the seam
        entry ``(j, i)`` of the mirror slot.
        """
        N, K = self.S.shape
        T = np.zeros_like(self.S)
        for a in range(K):
            off = int(self.offsets[a])
            b = K - 1 - a
            if off >= 0:
                T[off:, b] = self.S[: N - off, a]
            else:
                T[: N + off, b] = self.S[-off:, a]
        rows, cols, slots = self.seam_cols, self.seam_rows, K - 1 - self.seam_slots
        order = np.lexsort((cols, rows))
        return StencilSystem._from_parts(T, self.shape, self.periodic, rows[order],
                                         slots[order], cols[order], self.seam_vals[order])

    # ---------------------------------------------------------------- preconditioners
    def setup(self, preconditioner: str, ordering: str = "auto") -> None:
        """Build (once) the preconditioner; ``ordering`` as in :class:`LinearSolverSettings`.

        ``"jacobi"`` needs no set-up. Unknown names raise ``ValueError``.
        """
        if preconditioner not in PRECONDITIONERS:
            raise InvalidInput(
                f"`preconditioner` must be one of {PRECONDITIONERS}, got {preconditioner!r}"
            )
        if ordering not in ORDERINGS:
            raise InvalidInput(f"`ordering` must be one of {ORDERINGS}, got {ordering!r}")
        if preconditioner not in ("ilu0", "mg") or ordering in self._ilu:
            return
        n = self.nd
        if ordering == "auto":
            flips = _choose_reflection(self.S, self.offsets, n)
        else:
            flips = (False,) * n
        perm, cols = _reflection_maps(self.shape, flips)
        dinv, c, Lh, Uh = _ilu0_tables(self.S, perm, cols, self.offsets, n)
        strides = np.ascontiguousarray(self.offsets[n + 1 :][::-1])  # s_0 > ... > s_{n-1}
        # the seam part in the reflected order (perm is an involution: old -> new too),
        # scaled by the pivots: D~^{-1} W
        wr = perm[self.seam_rows]
        wc = perm[self.seam_cols]
        order = np.lexsort((wc, wr))
        wr, wc = np.ascontiguousarray(wr[order]), np.ascontiguousarray(wc[order])
        wv = np.ascontiguousarray(self.seam_vals[order] * dinv[wr])
        self._ilu[ordering] = _ILU0(flips, strides, dinv, c, Lh, Uh, wr, wc, wv)

    def split_ilu(self, ordering: str = "auto") -> SplitILU | None:
        """ILU(0) in ``ordering``, ready for Eisenstat's trick (built once); ``None`` when
        it broke down (a non-positive pivot: not an M-matrix)."""
        self.setup("ilu0", ordering)
        ilu = self._ilu[ordering]
        return None if ilu.broke_down else _TableILU(ilu)


def _stencil_to_csr(
    S: Array,
    offs: NDArray[np.int64],
    seam_rows: NDArray[np.int64],
    seam_cols: NDArray[np.int64],
    seam_vals: Array,
) -> sp.csr_matrix:
    N, K = S.shape
    rows = np.repeat(np.arange(N), K).reshape(N, K)
    cols = rows + offs[None, :]
    keep = (S != 0.0) | (offs[None, :] == 0)
    sk = seam_vals != 0.0
    r = np.concatenate([rows[keep], seam_rows[sk]])
    c = np.concatenate([cols[keep], seam_cols[sk]])
    v = np.concatenate([S[keep], seam_vals[sk]])
    M = sp.csr_matrix((v, (r, c)), shape=(N, N))
    M.sort_indices()
    return M
