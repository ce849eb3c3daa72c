"""The triangular sweeps of ILU(0), in both storage forms, and Eisenstat's trick once.

The ILU(0) factors of a (2n+1)-point stencil are kept in unit-triangular form, ``(I + Lh)``
and ``(I + Uh)``, in one of two forms:

table form (:class:`densafe.hjb.stencil.StencilSystem`)
    ``Lh``, ``Uh`` as ``(N, n)`` tables, ``c = diag(A) / D~ - 2`` and ``dinv = 1 / D~``;
compact form (:class:`densafe.hjb.compact.UpwindSystem`)
    one ``(N, n)`` table ``H`` of signed upwind weights (``Lh = D~^{-1} min(H, 0)``,
    ``Uh = -D~^{-1} max(H, 0)``), the diagonal and ``dinv``.

Column ``a`` of a table pairs with stride ``s_a`` (``s_0 > ... > s_{n-1}``); the
stride-1 term is the carried chain of each sweep (one fused multiply-add per row). The
sweeps of each form are below; :func:`_eisenstat`, the preconditioned operator, is written
once for both forms (the form picks each row's arithmetic, so each form's results are
bit for bit those of its own sweeps).
"""

from __future__ import annotations

import numba

_FM = {"contract"}  # fastmath: allow fused multiply-add only (no reassociation)


# ---------------------------------------------------------------------- table form
@numba.njit(cache=True, fastmath=_FM)
def _unit_lower(Lh, st, z, y):  # type: ignore[no-untyped-def]
    """``y = (I + Lh)^{-1} z``: forward sweep (in place allowed)."""
    N, nd = Lh.shape
    last = nd - 1
    prev = 0.0
    for i in range(N):
        s = z[i]
        for a in range(last):
            j = i - st[a]
            if j >= 0:
                s -= Lh[i, a] * y[j]
        prev = s - Lh[i, last] * prev  # Lh[i, last] == 0 at a line's start
        y[i] = prev
    return y


@numba.njit(cache=True, fastmath=_FM)
def _unit_upper(Uh, st, z, y):  # type: ignore[no-untyped-def]
    """``y = (I + Uh)^{-1} z``: backward sweep (in place allowed: ``y`` is ``z``). The rows
    more than ``s_0`` from the end skip the bounds tests; also Eisenstat's first sweep."""
    N, nd = Uh.shape
    last = nd - 1
    lo = N - st[0] if N > st[0] else 0
    prev = 0.0
    for i in range(N - 1, lo - 1, -1):
        s = z[i]
        for a in range(last):
            j = i + st[a]
            if j < N:
                s -= Uh[i, a] * y[j]
        prev = s - Uh[i, last] * prev
        y[i] = prev
    for i in range(lo - 1, -1, -1):
        s = z[i]
        for a in range(last):
            s -= Uh[i, a] * y[i + st[a]]
        prev = s - Uh[i, last] * prev
        y[i] = prev
    return y


@numba.njit(cache=True, fastmath=_FM)
def _unit_upper_times(Uh, st, x, out):  # type: ignore[no-untyped-def]
    """``out = (I + Uh) x``: the transformed unknown of a warm start."""
    N, nd = Uh.shape
    for i in range(N):
        s = x[i]
        for a in range(nd):
            j = i + st[a]
            if j < N:
                s += Uh[i, a] * x[j]
        out[i] = s
    return out


@numba.njit(cache=True, fastmath=_FM)
def _true_norm2(Lh, st, dinv, r):  # type: ignore[no-untyped-def]
    """``||D~ (I + Lh) r||^2``: the true residual of the split system's residual ``r``."""
    N, nd = Lh.shape
    acc = 0.0
    for i in range(N):
        s = r[i]
        for a in range(nd):
            j = i - st[a]
            if j >= 0:
                s += Lh[i, a] * r[j]
        s /= dinv[i]
        acc += s * s
    return acc


@numba.njit(cache=True, fastmath=_FM)
def _ilu_solve(Lh, Uh, st, dinv, r, out):  # type: ignore[no-untyped-def]
    """``out = (I + Uh)^{-1} (I + Lh)^{-1} D~^{-1} r``: one ILU(0) solve (in place allowed)."""
    for i in range(r.shape[0]):
        out[i] = r[i] * dinv[i]
    _unit_lower(Lh, st, out, out)
    return _unit_upper(Uh, st, out, out)


# -------------------------------------------------------------------- compact form
@numba.njit(cache=True, fastmath=_FM)
def _c_lower(H, dinv, st, b, y):  # type: ignore[no-untyped-def]
    """``y = (I + Lh)^{-1} D~^{-1} b``, ``Lh = D~^{-1} min(H, 0)`` (forward sweep)."""
    N, nd = H.shape
    last = nd - 1
    prev = 0.0
    for i in range(N):
        s = b[i]
        for a in range(last):
            j = i - st[a]
            if j >= 0:
                s -= min(H[i, a], 0.0) * y[j]
        di = dinv[i]
        prev = di * s - (di * min(H[i, last], 0.0)) * prev  # one fma on the carried chain
        y[i] = prev
    return y


@numba.njit(cache=True, fastmath=_FM)
def _c_upper(H, dinv, st, z, y):  # type: ignore[no-untyped-def]
    """``y = (I + Uh)^{-1} z``, ``Uh = -D~^{-1} max(H, 0)`` (backward sweep; the rows more
    than ``s_0`` from the end skip the bounds tests). Also Eisenstat's first sweep."""
    N, nd = H.shape
    last = nd - 1
    lo = N - st[0] if N > st[0] else 0
    prev = 0.0
    for i in range(N - 1, lo - 1, -1):
        s = 0.0
        for a in range(last):
            j = i + st[a]
            if j < N:
                s += max(H[i, a], 0.0) * y[j]
        di = dinv[i]
        prev = (z[i] + di * s) + (di * max(H[i, last], 0.0)) * prev
        y[i] = prev
    for i in range(lo - 1, -1, -1):
        s = 0.0
        for a in range(last):
            s += max(H[i, a], 0.0) * y[i + st[a]]
        di = dinv[i]
        prev = (z[i] + di * s) + (di * max(H[i, last], 0.0)) * prev
        y[i] = prev
    return y


@numba.njit(cache=True, fastmath=_FM)
def _c_upper_times(H, dinv, st, x, out):  # type: ignore[no-untyped-def]
    """``out = (I + Uh) x``."""
    N, nd = H.shape
    for i in range(N):
        s = 0.0
        for a in range(nd):
            j = i + st[a]
            if j < N:
                s += max(H[i, a], 0.0) * x[j]
        out[i] = x[i] - dinv[i] * s
    return out


@numba.njit(cache=True, fastmath=_FM)
def _c_true_norm2(H, dinv, st, r):  # type: ignore[no-untyped-def]
    """``||D~ (I + Lh) r||^2 = sum_i (r_i / dinv_i + sum_a min(H, 0) r_{i - s_a})^2``."""
    N, nd = H.shape
    acc = 0.0
    for i in range(N):
        s = r[i] / dinv[i]
        for a in range(nd):
            j = i - st[a]
            if j >= 0:
                s += min(H[i, a], 0.0) * r[j]
        acc += s * s
    return acc


# ------------------------------------------------------------------ both forms
@numba.njit(cache=True, fastmath=_FM, inline="always")
def _lower_row(F, G, d, dinv, st, wr, wc, wv, v, t, y, i, e, prev, interior):  # type: ignore[no-untyped-def]
    """Row ``i`` of Eisenstat's forward sweep: ``(y_i, next seam entry)``, in the form's
    own arithmetic (``G is None``: the compact form; numba compiles each form on its own);
    ``interior`` rows (``i >= s_0``) skip the bounds tests."""
    last = F.shape[1] - 1
    ti = t[i]
    if G is None:
        di = dinv[i]
        s = v[i] + (d[i] * di - 2.0) * ti
    else:
        di = 0.0
        s = v[i] + d[i] * ti
    ne = wr.shape[0]
    while e < ne and wr[e] == i:  # the seam terms D~^{-1} W t of row i
        s += wv[e] * t[wc[e]]
        e += 1
    if G is None:
        acc = 0.0
        for a in range(last):
            j = i - st[a]
            if interior or j >= 0:
                acc += min(F[i, a], 0.0) * y[j]
        return (s - di * acc) - (di * min(F[i, last], 0.0)) * prev, e
    for a in range(last):
        j = i - st[a]
        if interior or j >= 0:
            s -= F[i, a] * y[j]
    return s - F[i, last] * prev, e


@numba.njit(cache=True, fastmath=_FM)
def _eisenstat(F, G, d, dinv, st, wr, wc, wv, v, t, y, out):  # type: ignore[no-untyped-def]
    """``out = (I + Lh)^{-1} D~^{-1} A (I + Uh)^{-1} v`` in two sweeps (Eisenstat 1981).

    With ``D~^{-1} A = (I + Lh) + (I + Uh) + diag(c) + D~^{-1} W``, ``c = diag(A)/D~ - 2``,
    and ``t = (I + Uh)^{-1} v`` the product is ``t + y``, ``y = (I + Lh)^{-1} (v + c t +
    D~^{-1} W t)``. ``(wr, wc, wv)`` is ``D~^{-1} W`` in COO form sorted by row (empty
    without periodic axes): the forward sweep picks up row ``i``'s seam terms when it
    reaches ``i`` (all of ``t`` is known by then). ``t`` and ``y`` are scratch vectors.

    Table form: ``F = Lh``, ``G = Uh``, ``d = c`` (``dinv`` unused). Compact form:
    ``F = H``, ``G = None``, ``d = diag(A)``, ``dinv``. The form is a compile-time choice
    (``G``'s type): a run-time flag cost 8x, measured. (Keeping ``y`` in ``out`` and adding
    ``t`` with a lag saves the ``y`` vector but cost 13% per call on the compact form.)
    """
    N = v.shape[0]
    if G is None:
        _c_upper(F, dinv, st, v, t)
    else:
        _unit_upper(G, st, v, t)
    m = st[0] if st[0] < N else N
    e = 0
    prev = 0.0
    for i in range(m):
        prev, e = _lower_row(F, G, d, dinv, st, wr, wc, wv, v, t, y, i, e, prev, False)
        y[i] = prev
        out[i] = t[i] + prev
    for i in range(m, N):
        prev, e = _lower_row(F, G, d, dinv, st, wr, wc, wv, v, t, y, i, e, prev, True)
        y[i] = prev
        out[i] = t[i] + prev
    return out


# ------------------------------------------------------- compact form, transposed
# The transpose ``M^T`` of a compact system ``M`` (``densafe.hjb.compact.
# TransposedUpwindSystem``) in the same reflected order: its strictly lower part is
# ``U^T`` and its upper part ``L^T``, so row ``i`` reads the couplings *into* ``i``:
# ``U^T[i, i - s_a] = -max(H[i - s_a, a], 0)`` and ``L^T[i, i + s_a] = min(H[i + s_a, a], 0)``
# (a positive ``H[k, a]`` couples ``k`` forward to ``k + s_a``, a negative one backward,
# and both are 0 past an edge or across a seam, so no bounds test beyond ``[0, N)``).
# ILU(0)'s pivots are symmetric in ``a_ik a_ki``, so ``M^T``'s ILU(0) in this order is
# ``P^T`` with the same ``dinv``: ``Lh' = D~^{-1} U^T``, ``Uh' = D~^{-1} L^T``.
@numba.njit(cache=True, fastmath=_FM)
def _ct_lower(H, dinv, st, b, y):  # type: ignore[no-untyped-def]
    """``y = (I + Lh')^{-1} D~^{-1} b``, ``Lh' = D~^{-1} U^T`` (forward sweep)."""
    N, nd = H.shape
    last = nd - 1
    prev = 0.0
    for i in range(N):
        s = b[i]
        for a in range(last):
            j = i - st[a]
            if j >= 0:
                s += max(H[j, a], 0.0) * y[j]
        hl = max(H[i - 1, last], 0.0) if i > 0 else 0.0
        prev = dinv[i] * (s + hl * prev)
        y[i] = prev
    return y


@numba.njit(cache=True, fastmath=_FM)
def _ct_upper(H, dinv, st, z, y):  # type: ignore[no-untyped-def]
    """``y = (I + Uh')^{-1} z``, ``Uh' = D~^{-1} L^T`` (backward sweep; in place allowed).
    Also Eisenstat's first sweep."""
    N, nd = H.shape
    last = nd - 1
    prev = 0.0
    for i in range(N - 1, -1, -1):
        s = 0.0
        for a in range(last):
            j = i + st[a]
            if j < N:
                s += min(H[j, a], 0.0) * y[j]
        hl = min(H[i + 1, last], 0.0) if i + 1 < N else 0.0
        prev = z[i] - dinv[i] * (s + hl * prev)
        y[i] = prev
    return y


@numba.njit(cache=True, fastmath=_FM)
def _ct_upper_times(H, dinv, st, x, out):  # type: ignore[no-untyped-def]
    """``out = (I + Uh') x``."""
    N, nd = H.shape
    for i in range(N):
        s = 0.0
        for a in range(nd):
            j = i + st[a]
            if j < N:
                s += min(H[j, a], 0.0) * x[j]
        out[i] = x[i] + dinv[i] * s
    return out


@numba.njit(cache=True, fastmath=_FM)
def _ct_true_norm2(H, dinv, st, r):  # type: ignore[no-untyped-def]
    """``||D~ (I + Lh') r||^2 = sum_i (r_i / dinv_i - sum_a max(H[i - s_a, a], 0)
    r_{i - s_a})^2``."""
    N, nd = H.shape
    acc = 0.0
    for i in range(N):
        s = r[i] / dinv[i]
        for a in range(nd):
            j = i - st[a]
            if j >= 0:
                s -= max(H[j, a], 0.0) * r[j]
        acc += s * s
    return acc


@numba.njit(cache=True, fastmath=_FM)
def _ct_residual(H, diag, st, wr, wc, wv, x, b, out):  # type: ignore[no-untyped-def]
    """``out = b - M^T x`` (reflected order; ``(wr, wc, wv)`` the transposed raw seam
    couplings)."""
    N, nd = H.shape
    for i in range(N):
        s = b[i] - diag[i] * x[i]
        for a in range(nd):
            j = i - st[a]
            if j >= 0:
                s += max(H[j, a], 0.0) * x[j]
            k = i + st[a]
            if k < N:
                s -= min(H[k, a], 0.0) * x[k]
        out[i] = s
    for e in range(wr.shape[0]):
        out[wr[e]] -= wv[e] * x[wc[e]]
    return out


@numba.njit(cache=True, fastmath=_FM)
def _ct_eisenstat(H, d, dinv, st, wr, wc, wv, v, t, y, out):  # type: ignore[no-untyped-def]
    """:func:`_eisenstat` of the transposed compact system: ``t = (I + Uh')^{-1} v``,
    ``y = (I + Lh')^{-1} (v + c t + D~^{-1} W^T t)``, ``out = t + y`` (``d = diag(A)``,
    ``(wr, wc, wv)`` the transposed seam list times ``dinv`` of its rows, sorted by row)."""
    N, nd = H.shape
    last = nd - 1
    _ct_upper(H, dinv, st, v, t)
    ne = wr.shape[0]
    e = 0
    prev = 0.0
    for i in range(N):
        ti = t[i]
        di = dinv[i]
        s = v[i] + (d[i] * di - 2.0) * ti
        while e < ne and wr[e] == i:
            s += wv[e] * t[wc[e]]
            e += 1
        acc = 0.0
        for a in range(last):
            j = i - st[a]
            if j >= 0:
                acc += max(H[j, a], 0.0) * y[j]
        hl = max(H[i - 1, last], 0.0) if i > 0 else 0.0
        prev = s + di * (acc + hl * prev)
        y[i] = prev
        out[i] = ti + prev
    return out
