"""Aggregation (geometric) multigrid of a stencil system, used as a preconditioner.

See :class:`_Multigrid` and the method notes of :mod:`densafe.hjb.linsolve`; the levels
are :class:`densafe.hjb.stencil.StencilSystem` objects, smoothed by their own ILU(0).
"""

from __future__ import annotations

import numba
import numpy as np
import scipy.sparse.linalg as spla
from numpy.typing import NDArray

from densafe.hjb._sweeps import _ilu_solve
from densafe.hjb.operator import seam_index
from densafe.hjb.stencil import (
    _ILU0,
    StencilSystem,
    _reflect_vector,
    _residual,
    _seam_add,
)

__all__: list[str] = []

Array = NDArray[np.float64]


@numba.njit(cache=True)
def _galerkin(S, shape, fac, wr, wc, ws, wv, cshape, Sc):  # type: ignore[no-untyped-def]
    """``Sc = P^T A P`` for the piecewise-constant prolongation of 2-node (or 1-node)
    aggregates per axis (``fac[k]`` 2 or 1), written as a coarse slot table.

    A fine coupling along axis k either stays inside its aggregate (it goes to the coarse
    diagonal) or joins neighbouring aggregates along axis k (it goes to the same slot of
    the coarse table), so the coarse matrix is again a (2n+1)-point stencil; seam
    couplings ``(wr, wc, ws, wv)`` go to the coarse seam slot of the same axis.
    ``Sc`` must be zero on entry; its seam slots receive the seam coefficients.
    """
    N, K = S.shape
    n = (K - 1) // 2
    cstr = np.ones(n, dtype=np.int64)
    fstr = np.ones(n, dtype=np.int64)
    for k in range(n - 2, -1, -1):
        cstr[k] = cstr[k + 1] * cshape[k + 1]
        fstr[k] = fstr[k + 1] * shape[k + 1]
    idx = np.zeros(n, dtype=np.int64)
    for i in range(N):
        J = 0
        for k in range(n):
            J += (idx[k] // fac[k]) * cstr[k]
        Sc[J, n] += S[i, n]
        for a in range(K):
            if a == n:
                continue
            v = S[i, a]
            if v == 0.0:
                continue
            if a < n:
                k = a
                nb = idx[k] - 1
            else:
                k = K - 1 - a
                nb = idx[k] + 1
            if nb // fac[k] == idx[k] // fac[k]:
                Sc[J, n] += v
            else:
                Sc[J, a] += v
        k = n - 1
        while k >= 0:
            idx[k] += 1
            if idx[k] < shape[k]:
                break
            idx[k] = 0
            k -= 1
    for e in range(wr.shape[0]):
        r = wr[e]
        c = wc[e]
        J = 0
        Jc = 0
        for k in range(n):
            ik = (r // fstr[k]) % shape[k]
            jk = (c // fstr[k]) % shape[k]
            J += (ik // fac[k]) * cstr[k]
            Jc += (jk // fac[k]) * cstr[k]
        if J == Jc:
            Sc[J, n] += wv[e]
        else:
            Sc[J, ws[e]] += wv[e]
    return Sc


@numba.njit(cache=True)
def _line_parent(line, shape, fac, cstr):  # type: ignore[no-untyped-def]
    """Flat coarse index of the aggregate holding node 0 of grid line ``line`` (the lines
    run along the last axis, numbered in C order)."""
    n = shape.shape[0]
    J = 0
    rem = line
    for k in range(n - 2, -1, -1):
        ik = rem % shape[k]
        rem //= shape[k]
        J += (ik // fac[k]) * cstr[k]
    return J


@numba.njit(cache=True)
def _coarse_strides(cshape):  # type: ignore[no-untyped-def]
    n = cshape.shape[0]
    cstr = np.ones(n, dtype=np.int64)
    for k in range(n - 2, -1, -1):
        cstr[k] = cstr[k + 1] * cshape[k + 1]
    return cstr


@numba.njit(cache=True)
def _restrict(r, shape, fac, cshape, rc):  # type: ignore[no-untyped-def]
    """``rc = P^T r``: sum over each aggregate."""
    cstr = _coarse_strides(cshape)
    n = shape.shape[0]
    m = shape[n - 1]
    sh = 1 if fac[n - 1] == 2 else 0
    rc[:] = 0.0
    for line in range(r.shape[0] // m):
        J0 = _line_parent(line, shape, fac, cstr)
        base = line * m
        for q in range(m):
            rc[J0 + (q >> sh)] += r[base + q]
    return rc


@numba.njit(cache=True)
def _residual_restrict(S, offs, x, b, shape, fac, cshape, rc):  # type: ignore[no-untyped-def]
    """``rc = P^T (b - S x)`` in one pass (the in-range part; seams added by the caller)."""
    N, K = S.shape
    cstr = _coarse_strides(cshape)
    n = shape.shape[0]
    m = shape[n - 1]
    sh = 1 if fac[n - 1] == 2 else 0
    rc[:] = 0.0
    for line in range(N // m):
        J0 = _line_parent(line, shape, fac, cstr)
        base = line * m
        for q in range(m):
            i = base + q
            s = b[i]
            for a in range(K):
                j = i + offs[a]
                if 0 <= j < N:
                    s -= S[i, a] * x[j]
            rc[J0 + (q >> sh)] += s
    return rc


@numba.njit(cache=True)
def _seam_restrict(rows, cols, vals, x, shape, fac, cshape, rc):  # type: ignore[no-untyped-def]
    """``rc -= P^T (W x)`` for the seam couplings ``W``."""
    n = shape.shape[0]
    cstr = _coarse_strides(cshape)
    fstr = _coarse_strides(shape)
    for e in range(rows.shape[0]):
        r = rows[e]
        J = 0
        for k in range(n):
            J += (((r // fstr[k]) % shape[k]) // fac[k]) * cstr[k]
        rc[J] -= vals[e] * x[cols[e]]
    return rc


@numba.njit(cache=True)
def _prolong_add(ec, shape, fac, cshape, x):  # type: ignore[no-untyped-def]
    """``x += P ec``: each node takes its aggregate's value."""
    cstr = _coarse_strides(cshape)
    n = shape.shape[0]
    m = shape[n - 1]
    sh = 1 if fac[n - 1] == 2 else 0
    for line in range(x.shape[0] // m):
        J0 = _line_parent(line, shape, fac, cstr)
        base = line * m
        for q in range(m):
            x[base + q] += ec[J0 + (q >> sh)]
    return x



def _coarsening(shape: tuple[int, ...], periodic: tuple[bool, ...],
                min_nodes: int) -> tuple[int, ...]:
    """Per axis 2 (pair the nodes) or 1 (keep): an axis is coarsened while it has at least
    ``2 * min_nodes`` nodes (semicoarsening of the short axes)."""
    return tuple(2 if nk >= 2 * min_nodes else 1 for nk in shape)


class _Multigrid:
    """Aggregation (geometric) multigrid of a stencil system, used as a preconditioner.

    Level ``l + 1`` is the grid of 2-node aggregates of level ``l`` along every axis with
    at least ``2 * min_nodes`` nodes; its matrix is the Galerkin product ``P^T A P`` with
    the piecewise-constant prolongation ``P``, which for the upwind operator is the upwind
    operator of the coarse grid with the face-averaged drift (a nonsingular M-matrix
    again: off-diagonals ``<= 0``, row sums ``2^d kappa``). Each level is smoothed by its
    own ILU(0) (in the reflection its fill estimate chooses); the coarsest is solved by
    SuperLU. One :meth:`apply` is one V-cycle (W with ``cycle="W"``) from a zero guess, a
    fixed linear operator, so BiCGSTAB can be preconditioned by it.
    """

    def __init__(self, system: StencilSystem, *, ordering: str, cycle: str, pre: int,
                 post: int, coarsest: int, min_nodes: int = 3) -> None:
        self.cycle = cycle
        self.pre = pre
        self.post = post
        self.levels: list[StencilSystem] = [system]
        self.facs: list[NDArray[np.int64]] = []
        self.ilus: list[_ILU0] = []
        sysl = system
        while sysl.size > coarsest:
            fac = _coarsening(sysl.shape, sysl.periodic, min_nodes)
            if all(f == 1 for f in fac):
                break
            cshape = tuple(-(-nk // f) for nk, f in zip(sysl.shape, fac, strict=True))
            K = 2 * sysl.nd + 1
            Sc = np.zeros((int(np.prod(cshape)), K))
            _galerkin(sysl.S, np.asarray(sysl.shape, dtype=np.int64),
                      np.asarray(fac, dtype=np.int64), sysl.seam_rows, sysl.seam_cols,
                      sysl.seam_slots, sysl.seam_vals, np.asarray(cshape, dtype=np.int64), Sc)
            rows, slots, cols = seam_index(cshape, sysl.periodic)
            if rows.size:
                vals = Sc[rows, slots]
                Sc[rows, slots] = 0.0
            else:
                vals = np.zeros(0)
            self.facs.append(np.asarray(fac, dtype=np.int64))
            sysl = StencilSystem._from_parts(Sc, cshape, sysl.periodic, rows, slots, cols, vals)
            self.levels.append(sysl)
        for lev in self.levels[:-1]:
            lev.setup("ilu0", ordering)
            self.ilus.append(lev._ilu[ordering])
        self.lu = spla.splu(self.levels[-1].to_csr().tocsc())
        self._work = [(np.empty(lev.size), np.empty(lev.size)) for lev in self.levels]

    @property
    def nbytes(self) -> int:
        """Bytes held by the hierarchy beyond the fine system's own table."""
        tot = 0
        for lev in self.levels[1:]:
            tot += lev.S.nbytes
        for ilu in self.ilus[1:]:
            tot += sum(a.nbytes for a in (ilu.dinv, ilu.c, ilu.Lh, ilu.Uh))
        for a, b in self._work:
            tot += a.nbytes + b.nbytes
        return tot

    def _smooth(self, lv: int, b: Array, x: Array, sweeps: int, zero: bool) -> None:
        """``sweeps`` ILU(0) steps ``x += M^{-1} (b - A x)`` (``x = M^{-1} b`` first when
        ``zero``: the guess is 0)."""
        lev, ilu = self.levels[lv], self.ilus[lv]
        r, z = self._work[lv]
        for s in range(sweeps):
            if zero and s == 0:
                r[:] = b
            else:
                _residual(lev.S, lev.offsets, x, b, r)
                if lev.has_seam:
                    _seam_add(lev.seam_rows, lev.seam_cols, lev.seam_vals, x, r, -1.0)
            rp = _reflect_vector(r, lev.shape, ilu.flips)
            _ilu_solve(ilu.Lh, ilu.Uh, ilu.strides, ilu.dinv, rp, z)
            zz = _reflect_vector(z, lev.shape, ilu.flips)
            if zero and s == 0:
                x[:] = zz
            else:
                x += zz

    def _solve(self, lv: int, b: Array) -> Array:
        if lv == len(self.levels) - 1:
            return np.asarray(self.lu.solve(b))
        lev = self.levels[lv]
        x = np.zeros_like(b)
        zero = True
        if self.pre:
            self._smooth(lv, b, x, self.pre, True)
            zero = False
        nxt = self.levels[lv + 1]
        shp = np.asarray(lev.shape, dtype=np.int64)
        cshp = np.asarray(nxt.shape, dtype=np.int64)
        fac = self.facs[lv]
        for _ in range(2 if self.cycle == "W" and lv + 2 < len(self.levels) else 1):
            rc = np.empty(nxt.size)
            if zero:
                _restrict(b, shp, fac, cshp, rc)
            else:
                _residual_restrict(lev.S, lev.offsets, x, b, shp, fac, cshp, rc)
                if lev.has_seam:
                    _seam_restrict(lev.seam_rows, lev.seam_cols, lev.seam_vals, x, shp, fac,
                                   cshp, rc)
            ec = self._solve(lv + 1, rc)
            _prolong_add(ec, shp, fac, cshp, x)
            zero = False
        if self.post:
            self._smooth(lv, b, x, self.post, False)
        return x

    def apply(self, b: Array, out: Array) -> Array:
        out[:] = self._solve(0, b)
        return out

