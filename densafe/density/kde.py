"""Weighted kernel density estimation with the product Epanechnikov kernel (eqs. 22-23).

The kernel ``K_h(s) = prod_k 3 / (4 h_k) (1 - (s_k / h_k)^2)`` on ``|s_k| <= h_k`` has
compact support, so a sample touches only the nodes within ``h_k`` of it on every axis,
about ``prod_k (2 h_k / dx_k + 1)`` of them. :func:`kde_scatter` deposits each sample onto
exactly those nodes: the cost is O(samples x support), never O(samples x grid).

**Mass to rounding.** The node sum of a kernel, ``sum_I K_h(x_I - x_s) dV``, is a Riemann
sum that depends on where ``x_s`` falls between nodes (about +-5% at ``h = 1.5 dx``). By
default (``normalize=True``) each sample's 1-D kernel weights on axis ``k`` are divided by
their node sum over the whole (unbounded) lattice, ``dx_k sum_i K(lo_k + i dx_k - x_k)``:
the kernel stays exactly Epanechnikov up to that one factor per axis, and every sample puts
exactly its mass on the lattice. On a bounded axis the nodes past the edge do not exist:
a sample deposits only the part of its kernel on the grid, and the rest is *outflow*
(returned by :func:`kde_scatter`). Since the factor depends only on the sample's offset
from the lattice, it is the same for every sample sitting on a node, so the kernel matrix
between nodes stays symmetric (the primal penalty of Algorithm 1 is still its adjoint).

**Periodic axes** wrap: the support's node indices are taken modulo the axis length and
distances the short way round, so a sample near the seam deposits on both sides of it and
no mass is lost there. A periodic axis needs ``h_k < period_k / 2``.

**Threads.** With more than one numba thread (``NUMBA_NUM_THREADS``,
``numba.set_num_threads``) :func:`kde_scatter` cuts the axis-0 rows of nodes into slabs of
about equal sample counts, one per thread (Python threads running the compiled scatter
without the GIL: no numba threading layer). Each thread walks all the samples in order and
deposits only on its own slab, so every node receives its terms in the serial order, and
each sample's outflow is summed once, in sample order: field and outflow are the serial
scatter's bit for bit, whatever the thread count, with no copy of the grid per thread.
The price: every thread finds the axis-0 support of every sample, and a sample across a
cut has its weights computed by each slab it touches.

References
----------
V. A. Epanechnikov, "Non-parametric estimation of a multivariate probability density",
Theory Probab. Appl. 14 (1969).
M. P. Wand and M. C. Jones, *Kernel Smoothing*, Chapman & Hall, 1995.
"""

from __future__ import annotations

from typing import Any

import numba
import numpy as np
from numpy.typing import ArrayLike, NDArray

from densafe.errors import InvalidInput
from densafe.grid import Grid
from densafe.tasks import run_tasks, thread_count

__all__ = [
    "epanechnikov",
    "kde_on_grid",
    "kde_scatter",
    "kde_at",
    "default_bandwidth",
    "bandwidth_from_moments",
    "check_bandwidth",
]

Array = NDArray[np.float64]

#: Floor of :func:`default_bandwidth`, in grid spacings.
MIN_SPACINGS = 1.5
#: Effective samples the sparsity guard of :func:`default_bandwidth` asks per kernel support.
MIN_EFFECTIVE = 100.0


def epanechnikov(s: ArrayLike, h: float) -> Array:
    """The 1-D Epanechnikov kernel of eq. (23), ``3/(4h) (1 - (s/h)^2)`` on ``|s| <= h``.

    Parameters
    ----------
    s : array_like
        Offsets.
    h : float
        Bandwidth, positive.

    Returns
    -------
    ndarray, shape of ``s``
        Integrates to 1 over R; exactly zero for ``|s| > h``.
    """
    if not (np.isfinite(h) and h > 0):
        raise InvalidInput(f"`bandwidth` must be positive and finite, got {h}")
    u = np.asarray(s, dtype=float) / h
    return np.where(np.abs(u) <= 1.0, 0.75 / h * (1.0 - u * u), 0.0)


def check_bandwidth(bandwidth: ArrayLike, ndim: int, grid: Grid | None = None) -> Array:
    """Validate a bandwidth (scalar or ``(n,)``) and return it as a ``(n,)`` float array.

    Raises a ValueError naming ``bandwidth`` if any entry is not positive and finite, and,
    when ``grid`` is given, naming the axis where it is smaller than the grid spacing or, on
    a periodic axis, not below half the period.
    """
    h = np.asarray(bandwidth, dtype=float)
    if h.ndim == 0:
        h = np.full(ndim, float(h))
    if h.shape != (ndim,):
        raise InvalidInput(f"`bandwidth` must be a scalar or have shape ({ndim},), got {h.shape}")
    if not np.all(np.isfinite(h)) or np.any(h <= 0):
        raise InvalidInput(f"`bandwidth` must be positive and finite on every axis, got {h}")
    if grid is not None:
        small = h < grid.spacing * (1 - 1e-12)
        if np.any(small):
            k = int(np.argmax(small))
            raise InvalidInput(
                f"`bandwidth` on axis {k} is {h[k]:.4g}, smaller than the grid spacing "
                f"{grid.spacing[k]:.4g}: the kernel would fall between nodes"
            )
        wide = h >= 0.5 * grid.period
        if np.any(wide):
            k = int(np.argmax(wide))
            raise InvalidInput(
                f"`bandwidth` on periodic axis {k} is {h[k]:.4g}, not below half the period "
                f"{0.5 * grid.period[k]:.4g}: the kernel would overlap itself across the seam"
            )
    return h


def _check_samples(samples: ArrayLike, weights: ArrayLike | None, ndim: int) -> tuple[Array, Array]:
    s = np.asarray(samples, dtype=float)
    if s.ndim == 1 and ndim == 1:
        s = s[None]
    if s.ndim != 2 or s.shape[0] != ndim:
        raise InvalidInput(f"`samples` must have shape ({ndim}, S), got {np.shape(samples)}")
    if weights is None:
        w = np.ones(s.shape[1])
    else:
        w = np.asarray(weights, dtype=float)
        if w.shape != (s.shape[1],):
            raise InvalidInput(f"`weights` must have shape ({s.shape[1]},), got {w.shape}")
    if not np.all(np.isfinite(s)):
        bad = int(np.flatnonzero(~np.all(np.isfinite(s), axis=0))[0])
        raise InvalidInput(f"`samples` must be finite; sample {bad} is {s[:, bad]}")
    if not np.all(np.isfinite(w)):
        raise InvalidInput("`weights` must be finite")
    return np.ascontiguousarray(s), np.ascontiguousarray(w)


def default_bandwidth(grid: Grid, samples: ArrayLike, weights: ArrayLike | None = None) -> Array:
    """The default bandwidth: ``h_k = max(1.5 dx_k, sd_k (100 / n_eff)^(1/n))``.

    The first term is the grid-resolution floor: 1.5 spacings keep about three nodes inside
    the support on every axis, so the estimate never falls between nodes, and the bias is
    that of the grid. The second is a sparsity guard in units of the sample spread:
    ``sd_k`` is the weighted standard deviation on axis k and ``n_eff = (sum w)^2 / sum w^2``
    the effective (Kish) sample size; the box of half-widths ``h`` then holds about 100
    effective samples if they were spread evenly over the box of half-widths ``sd``. With the
    many samples of a rollout the floor wins; Scott's global Gaussian rule is not used
    because trajectory data are far from Gaussian (it oversmooths the spiral of Fig. 3).
    On a periodic axis the result is capped just below half the period.

    Parameters
    ----------
    grid : Grid
    samples : array_like, shape (n, S)
    weights : array_like, shape (S,), optional

    Returns
    -------
    ndarray, shape (n,)
    """
    s, w = _check_samples(samples, weights, grid.ndim)
    if s.shape[1] < 2 or not np.abs(w).sum() > 0:
        return bandwidth_from_moments(grid, np.zeros(grid.ndim), 0.0)
    wn = np.abs(w) / np.abs(w).sum()
    mean = s @ wn
    sd = np.sqrt(np.maximum(((s - mean[:, None]) ** 2) @ wn, 0.0))
    n_eff = 1.0 / np.sum(wn**2)
    return bandwidth_from_moments(grid, sd, float(n_eff))


def bandwidth_from_moments(grid: Grid, sd: ArrayLike, n_eff: float) -> Array:
    """The rule of :func:`default_bandwidth` from the weighted spread ``sd`` (n,) and the
    effective sample size ``n_eff`` (the floor alone when ``n_eff`` is not positive)."""
    floor = MIN_SPACINGS * grid.spacing
    if not n_eff > 0:
        return np.asarray(floor, dtype=float)
    sparse = np.asarray(sd, dtype=float) * (MIN_EFFECTIVE / n_eff) ** (1.0 / grid.ndim)
    h = np.maximum(floor, sparse)
    cap = np.maximum(0.45 * grid.period, grid.spacing)  # inf on bounded axes
    return np.asarray(np.minimum(h, cap), dtype=float)


def kde_scatter(
    grid: Grid,
    samples: ArrayLike,
    weights: ArrayLike | None,
    bandwidth: ArrayLike,
    *,
    out: Array | None = None,
    normalize: bool = True,
) -> float:
    """Add the weighted KDE of ``samples`` to the node field ``out``; return the outflow.

    ``out_I += sum_s w_s K_h(x_I - x_s)`` (eq. 22), each sample's kernel normalized on the
    lattice when ``normalize`` (module docstring), wrapped on periodic axes.

    Parameters
    ----------
    grid : Grid
    samples : array_like, shape (n, S)
        Sample states (periodic coordinates need not be wrapped).
    weights : array_like, shape (S,) or None
        Sample masses (eq. 21); ones when None.
    bandwidth : float or array_like, shape (n,)
        ``h``, at least the grid spacing on every axis, below half the period on periodic
        axes.
    out : ndarray, shape ``grid.shape``, float64, C-contiguous, optional
        Accumulator, updated in place; a fresh zero field when None (then the call only
        measures the outflow).
    normalize : bool
        Normalize each sample's kernel on the lattice (exact mass); False gives the plain
        kernel at the nodes.

    Returns
    -------
    float
        The outflow: the mass of the kernels that falls past the edge of a bounded axis
        (whole samples outside the box included). With ``normalize``,
        ``sum(added) * grid.cell_volume + outflow == sum(weights)`` to rounding.
    """
    h = check_bandwidth(bandwidth, grid.ndim, grid)
    s, w = _check_samples(samples, weights, grid.ndim)
    if out is None:
        out = np.zeros(grid.shape)
    if out.shape != grid.shape or out.dtype != np.float64 or not out.flags.c_contiguous:
        raise InvalidInput(f"`out` must be a C-contiguous float64 array of shape {grid.shape}")
    if s.shape[1] == 0:
        return 0.0
    lo, dx, shape, strides, periodic = grid.kernel_constants()
    flat = out.reshape(-1)
    S = s.shape[1]
    T = _threads(S)
    if T > 1 and shape[0] > 1:
        cuts = _slab_cuts(s[0], float(lo[0]), float(dx[0]), int(shape[0]), bool(periodic[0]),
                          min(T, int(shape[0])))
        if cuts.size > 2:
            return float(_scatter_slabs(s, w, lo, dx, shape, strides, periodic, h,
                                        bool(normalize), flat, cuts, PIECE, T))
    return float(_scatter(s, w, lo, dx, shape, strides, periodic, h, bool(normalize), flat,
                          0, int(shape[0]), 0, S, _NO_TERMS))


#: Threads of :func:`kde_scatter`: None takes ``numba.get_num_threads()``
#: (``NUMBA_NUM_THREADS``, ``numba.set_num_threads``) from :data:`PARALLEL_MIN_SAMPLES`
#: samples on, False one, True at least two (to exercise the threaded path anywhere). The
#: result is the same bit for bit whatever the count.
PARALLEL: bool | None = None
#: Fewest samples for which :func:`kde_scatter` starts threads (by default).
PARALLEL_MIN_SAMPLES = 20_000
#: Samples per pass of the threaded scatter (its outflow buffer: 8 bytes each).
PIECE = 1 << 20
_NO_TERMS = np.empty(0)


def _threads(S: int) -> int:
    if PARALLEL is None and S < PARALLEL_MIN_SAMPLES:
        return 1
    return thread_count(PARALLEL)


def _slab_cuts(x0: Array, lo: float, dx: float, n0: int, periodic: bool,
               nslab: int) -> NDArray[np.int64]:
    """Axis-0 node rows ``0 = cuts[0] < ... < cuts[-1] = n0`` cut into at most ``nslab``
    slabs of about equal sample counts (by the rows of a subsample's nearest nodes): the
    load of each thread of :func:`_scatter_slabs`. Only the speed depends on the cuts."""
    x = x0[:: max(1, x0.size // 65536)]
    t = (x - lo) / dx
    if periodic:
        t = np.mod(t, n0)
    rows = np.clip(np.rint(t), 0, n0 - 1).astype(np.int64)
    cum = np.cumsum(np.bincount(rows, minlength=n0))  # samples in rows 0 .. r
    target = cum[-1] * np.arange(1, nslab) / nslab
    r = np.searchsorted(cum, target, side="left")  # the row where the target count falls
    below = np.where(r > 0, cum[np.maximum(r - 1, 0)], 0)
    inner = np.where(target - below < cum[r] - target, r, r + 1)  # cut before or after it
    cuts = np.unique(np.concatenate([[0], np.clip(inner, 1, n0 - 1), [n0]]))
    return np.asarray(cuts, dtype=np.int64)


def kde_on_grid(
    grid: Grid,
    samples: ArrayLike,
    weights: ArrayLike | None,
    bandwidth: ArrayLike,
    *,
    normalize: bool = True,
) -> Array:
    """Weighted KDE at every grid node: ``rho_I = sum_s w_s K_h(x_I - x_s)`` (eq. 22).

    Parameters
    ----------
    grid : Grid
    samples : array_like, shape (n, S)
        Sample states.
    weights : array_like, shape (S,) or None
        Sample masses (eq. 21); ones when None.
    bandwidth : float or array_like, shape (n,)
        ``h``, at least the grid spacing on every axis.
    normalize : bool
        Normalize each sample's kernel on the lattice, so that
        ``sum(rho) * cell_volume`` is the weight on the grid to rounding (module docstring).

    Returns
    -------
    ndarray, shape ``grid.shape``
        Samples near or beyond a bounded edge lose the part of their kernel outside the box
        (see :func:`kde_scatter` for that outflow); periodic axes wrap.
    """
    rho = np.zeros(grid.shape)
    kde_scatter(grid, samples, weights, bandwidth, out=rho, normalize=normalize)
    return rho


@numba.njit(cache=True)
def _axis_weights(xk, lo, dx, hk, nk, per, normalize, wrow, irow):  # type: ignore[no-untyped-def]
    """1-D kernel weights of one sample on one axis into ``wrow``/``irow``.

    Returns ``(count, inside)``: the number of grid nodes written and the fraction of the
    (normalized) kernel mass on them. On a periodic axis ``xk`` is wrapped first.
    """
    if per:
        L = nk * dx
        y = xk - lo
        y = y - L * np.floor(y / L)
        if y >= L:
            y = 0.0
        xk = lo + y
    a = int(np.ceil((xk - hk - lo) / dx))
    b = int(np.floor((xk + hk - lo) / dx))
    if not per and (b < 0 or a > nk - 1):
        return 0, 0.0
    norm = 0.75 / hk  # eq. (23): 3 / (4 h_k)
    z = 0.0
    inside = 0.0
    c = 0
    for i in range(a, b + 1):
        d = (lo + i * dx - xk) / hk
        v = 1.0 - d * d
        kv = norm * v if v > 0.0 else 0.0
        z += kv
        if per:
            ii = i % nk
        elif 0 <= i < nk:
            ii = i
        else:
            continue
        wrow[c] = kv
        irow[c] = ii
        inside += kv
        c += 1
    if normalize and z > 0.0:
        scale = 1.0 / (z * dx)  # sum over the whole lattice of wrow * dx is then 1
        for j in range(c):
            wrow[j] *= scale
        return c, inside * scale * dx
    return c, inside * dx


@numba.njit(cache=True, nogil=True)
def _scatter(samples, weights, lo, dx, shape, strides, periodic, h, normalize, out, r0, r1,  # type: ignore[no-untyped-def]
             s0, s1, oterm):
    """Deposit the kernels of samples ``s0 .. s1 - 1`` on the nodes whose axis-0 index lies
    in the slab ``[r0, r1)`` (``[0, shape[0])``: every node) and return their outflow.

    Each node receives its terms in sample order whatever the slab, so slabs scattered
    apart (on any threads: the kernel runs without the GIL) add up to the whole scatter
    bit for bit. A sample's outflow belongs to the slab of the first node of its axis-0
    support (to the slab with ``r0 == 0`` when it has none); with a non-empty ``oterm`` the
    slab writes the terms of its samples to ``oterm[s - s0]`` instead of summing them.
    """
    n = samples.shape[0]
    L = 1
    for k in range(n):
        Lk = int(2.0 * h[k] / dx[k]) + 3
        if Lk > L:
            L = Lk
    wbuf = np.zeros((n, L))
    ibuf = np.zeros((n, L), np.int64)
    cnt = np.zeros(n, np.int64)
    n_out = max(n - 2, 0)  # axes walked by the odometer; the last two are nested loops
    idx = np.zeros(n_out + 1, np.int64)
    pw = np.empty(n_out + 1)
    poff = np.empty(n_out + 1, np.int64)
    return deposit(samples, weights, s0, s1, lo, dx, shape, strides, periodic, h, normalize,
                   out, r0, r1, oterm, wbuf, ibuf, cnt, idx, pw, poff)


@numba.njit(inline="always")
def deposit(samples, weights, s0, s1, lo, dx, shape, strides, periodic, h, normalize, out,  # type: ignore[no-untyped-def]
            r0, r1, oterm, wbuf, ibuf, cnt, idx, pw, poff):
    """The per-sample loop of :func:`_scatter` (its arguments, the same result) with the
    scratch arrays passed in: ``wbuf``, ``ibuf`` (n, L) (L: :func:`support_length`),
    ``cnt`` (n,), ``idx``, ``pw``, ``poff`` (max(n - 2, 0) + 1,).

    Inlined into :func:`_scatter` and into compiled callers that deposit one sample at a
    time (the fused rollout-and-scatter kernel of :mod:`densafe.density.rollout`: ``samples``
    the state as a column (n, 1), ``weights`` its mass (1,), ``s0, s1 = 0, 1``, the whole
    grid ``r0, r1 = 0, shape[0]`` and an empty ``oterm``, so that the outflow
    ``w (1 - frac)`` is returned). One body serves both: an inlined helper called per
    sample costs a reference count per array argument and sample (1.3x slower scatter).
    """
    n = samples.shape[0]
    n_out = max(n - 2, 0)  # axes walked by the odometer; the last two are nested loops
    whole = r0 <= 0 and r1 >= shape[0]
    terms = oterm.shape[0] > 0
    outflow = 0.0
    for s in range(s0, s1):
        w = weights[s]
        if w == 0.0:
            continue
        frac = 1.0
        own = True
        for k in range(n):
            # _axis_weights written out on the rows of the 2-D buffers: a call per axis and
            # sample (with its row views) costs more than the arithmetic
            xk = samples[k, s]
            lok = lo[k]
            dxk = dx[k]
            hk = h[k]
            nk = shape[k]
            per = periodic[k]
            if per:
                Lp = nk * dxk
                y = xk - lok
                y = y - Lp * np.floor(y / Lp)
                if y >= Lp:
                    y = 0.0
                xk = lok + y
            a = int(np.ceil((xk - hk - lok) / dxk))
            b = int(np.floor((xk + hk - lok) / dxk))
            c = 0
            fk = 0.0
            if per or not (b < 0 or a > nk - 1):
                norm = 0.75 / hk  # eq. (23): 3 / (4 h_k)
                z = 0.0
                inside = 0.0
                for i in range(a, b + 1):
                    d = (lok + i * dxk - xk) / hk
                    v = 1.0 - d * d
                    kv = norm * v if v > 0.0 else 0.0
                    z += kv
                    if per:
                        ii = i % nk
                    elif 0 <= i < nk:
                        ii = i
                    else:
                        continue
                    wbuf[k, c] = kv
                    ibuf[k, c] = ii
                    inside += kv
                    c += 1
                if normalize and z > 0.0:
                    scale = 1.0 / (z * dxk)
                    for j in range(c):
                        wbuf[k, j] *= scale
                    fk = inside * scale * dxk
                else:
                    fk = inside * dxk
            cnt[k] = c
            if k == 0 and not whole:
                # this slab's share of the sample: its axis-0 nodes in [r0, r1), kept in order
                own = r0 == 0 if c == 0 else r0 <= ibuf[0, 0] < r1
                kept = 0
                for j in range(c):
                    ii = ibuf[0, j]
                    if r0 <= ii < r1:
                        wbuf[0, kept] = wbuf[0, j]
                        ibuf[0, kept] = ii
                        kept += 1
                cnt[0] = kept
                if kept == 0 and not own:
                    break
            frac *= fk
            if c == 0:
                frac = 0.0
                break
        if own:
            if terms:
                oterm[s - s0] = w * (1.0 - frac)
            else:
                outflow += w * (1.0 - frac)
        if frac == 0.0 or cnt[0] == 0:
            continue
        if n == 1:
            for c in range(cnt[0]):
                out[ibuf[0, c]] += w * wbuf[0, c]
            continue
        ka = n - 2
        kb = n - 1
        sa = strides[ka]
        pw[0] = w
        poff[0] = 0
        for k in range(n_out):
            idx[k] = 0
            pw[k + 1] = pw[k] * wbuf[k, 0]
            poff[k + 1] = poff[k] + ibuf[k, 0] * strides[k]
        while True:
            p = pw[n_out]
            o = poff[n_out]
            for c1 in range(cnt[ka]):
                p1 = p * wbuf[ka, c1]
                o1 = o + ibuf[ka, c1] * sa
                for c2 in range(cnt[kb]):
                    out[o1 + ibuf[kb, c2]] += p1 * wbuf[kb, c2]
            k = n_out - 1
            while k >= 0:
                idx[k] += 1
                if idx[k] < cnt[k]:
                    break
                idx[k] = 0
                k -= 1
            if k < 0:
                break
            for j in range(k, n_out):
                pw[j + 1] = pw[j] * wbuf[j, idx[j]]
                poff[j + 1] = poff[j] + ibuf[j, idx[j]] * strides[j]
    return outflow




def _scatter_slabs(samples: Array, weights: Array, lo: Array, dx: Array, shape: Any,
                   strides: Any, periodic: Any, h: Array, normalize: bool, out: Array,
                   cuts: Any, piece: int, threads: int) -> float:
    """:func:`_scatter` with the axis-0 slabs ``cuts[t] .. cuts[t + 1]`` on ``threads``
    threads, ``piece`` samples at a time; the outflow terms are summed in sample order (the
    serial sum). The node field and the outflow equal the serial scatter's bit for bit."""
    S = samples.shape[1]
    oterm = np.empty(max(1, min(S, piece)))
    outflow = 0.0
    for s0 in range(0, S, piece):
        s1 = min(S, s0 + piece)

        def slab(t: int, s0: int = s0, s1: int = s1) -> None:
            _scatter(samples, weights, lo, dx, shape, strides, periodic, h, normalize, out,
                     int(cuts[t]), int(cuts[t + 1]), s0, s1, oterm)

        run_tasks(slab, len(cuts) - 1, threads)
        outflow = float(_add_terms(outflow, weights, oterm, s0, s1))
    return outflow


@numba.njit(cache=True)
def _add_terms(total, weights, oterm, s0, s1):  # type: ignore[no-untyped-def]
    # the serial outflow sum: the terms of samples s0 .. s1 - 1 in order, zero weights skipped
    for s in range(s0, s1):
        if weights[s] != 0.0:
            total += oterm[s - s0]
    return total


@numba.njit(cache=True)
def _lattice_factors(samples, lo, dx, shape, periodic, h, out):  # type: ignore[no-untyped-def]
    # per-sample normalization of kde_scatter: prod_k 1 / (dx_k sum_i K(x_i - x_k))
    n = samples.shape[0]
    L = 1
    for k in range(n):
        Lk = int(2.0 * h[k] / dx[k]) + 3
        if Lk > L:
            L = Lk
    wrow = np.zeros(L)
    irow = np.zeros(L, np.int64)
    for s in range(samples.shape[1]):
        f = 1.0
        for k in range(n):
            # the lattice sum is translation invariant: on a bounded axis evaluate it on a
            # long enough stretch of the same lattice, so that the edge cuts nothing
            xk = samples[k, s]
            if periodic[k]:
                c, fk = _axis_weights(xk, lo[k], dx[k], h[k], shape[k], True, False, wrow, irow)
            else:
                base = np.floor((xk - lo[k] - h[k]) / dx[k]) - 2.0
                lo0 = lo[k] + base * dx[k]
                c, fk = _axis_weights(xk, lo0, dx[k], h[k], 1 << 62, False, False, wrow, irow)
            if fk > 0.0:
                f /= fk
        out[s] = f


def kde_at(
    points: ArrayLike,
    samples: ArrayLike,
    weights: ArrayLike | None,
    bandwidth: ArrayLike,
    *,
    grid: Grid | None = None,
) -> Array:
    """Weighted KDE at arbitrary query points, ``sum_s w_s K_h(x - x_s)`` (eq. 22).

    Samples are hashed into cells at least ``h`` wide and sorted by cell; a query visits only
    the ``3^n`` cells around its own, so the cost is O((points + samples) log samples +
    points x samples-per-neighbourhood), not O(points x samples).

    Parameters
    ----------
    points : array_like, shape (n, *b)
        Query states, state-first.
    samples : array_like, shape (n, S)
    weights : array_like, shape (S,) or None
    bandwidth : float or array_like, shape (n,)
    grid : Grid, optional
        Evaluate the estimate :func:`kde_on_grid` builds on this grid, anywhere: periodic
        axes wrap (distances the short way round) and each sample's kernel carries the
        lattice normalization of :func:`kde_scatter`, so at the nodes the two agree. When
        None: the plain kernel on R^n.

    Returns
    -------
    ndarray, shape ``b``
    """
    pts = np.asarray(points, dtype=float)
    if pts.ndim == 0:
        raise InvalidInput("`points` must have shape (n, ...)")
    n = pts.shape[0]
    if grid is not None and grid.ndim != n:
        raise InvalidInput(f"`points` has {n} states but `grid` has {grid.ndim} axes")
    h = check_bandwidth(bandwidth, n, grid)
    s, w = _check_samples(samples, weights, n)
    batch = pts.shape[1:]
    q = np.ascontiguousarray(pts.reshape(n, -1))
    out = np.zeros(q.shape[1])
    if s.shape[1] == 0 or q.shape[1] == 0:
        return out.reshape(batch)
    per = np.zeros(n, dtype=np.bool_)
    period = np.full(n, np.inf)
    if grid is not None:
        lo_g, dx_g, shape_g, _, per = grid.kernel_constants()
        zf = np.empty(s.shape[1])
        _lattice_factors(s, lo_g, dx_g, shape_g, per, h, zf)
        w = w * zf
        period = np.asarray(grid.period, dtype=float)
        if grid.any_periodic:
            s = np.ascontiguousarray(grid.wrap(s))
            q = np.ascontiguousarray(grid.wrap(q))
    # cells: on a bounded axis width h from the smallest sample; on a periodic one the
    # period cut into floor(period / h) equal cells (each at least h wide)
    origin = s.min(axis=1)
    width = h.copy()
    for k in range(n):
        if per[k]:
            origin[k] = float(grid.lo[k]) if grid is not None else 0.0
            m = max(1, int(np.floor(period[k] / h[k])))
            width[k] = period[k] / m
    cells = np.floor((s - origin[:, None]) / width[:, None]).astype(np.int64)
    ncell = cells.max(axis=1) + 1
    for k in range(n):
        if per[k]:
            ncell[k] = max(1, int(np.floor(period[k] / h[k])))
            cells[k] = np.minimum(cells[k], ncell[k] - 1)
    if np.prod(ncell.astype(float)) > 2.0**62:
        raise InvalidInput("`bandwidth` is too small for the spread of `samples` (cell overflow)")
    cstride = np.ones(n, dtype=np.int64)
    for k in range(n - 2, -1, -1):
        cstride[k] = cstride[k + 1] * ncell[k + 1]
    keys = cells.T @ cstride
    order = np.argsort(keys, kind="stable")
    _kde_query(
        q, np.ascontiguousarray(s[:, order]), np.ascontiguousarray(w[order]),
        np.ascontiguousarray(keys[order]), origin, width, h, ncell, cstride, per, period, out,
    )
    return out.reshape(batch)


@numba.njit(cache=True)
def _kde_query(q, s, w, keys, origin, width, h, ncell, cstride, per, period, out):  # type: ignore[no-untyped-def]
    n = q.shape[0]
    nq = q.shape[1]
    nb_cells = np.zeros((n, 3), np.int64)
    nb_cnt = np.zeros(n, np.int64)
    pos = np.zeros(n, np.int64)
    for j in range(nq):
        empty = False
        for k in range(n):
            ck = int(np.floor((q[k, j] - origin[k]) / width[k]))
            m = 0
            if per[k]:
                ck = min(max(ck, 0), ncell[k] - 1)
                if ncell[k] <= 3:
                    for c in range(ncell[k]):
                        nb_cells[k, m] = c
                        m += 1
                else:
                    for o in range(-1, 2):
                        nb_cells[k, m] = (ck + o) % ncell[k]
                        m += 1
            else:
                for o in range(-1, 2):
                    c = ck + o
                    if 0 <= c < ncell[k]:
                        nb_cells[k, m] = c
                        m += 1
            nb_cnt[k] = m
            pos[k] = 0
            if m == 0:
                empty = True
        if empty:
            out[j] = 0.0
            continue
        total = 0.0
        while True:
            key = 0
            for k in range(n):
                key += nb_cells[k, pos[k]] * cstride[k]
            a = np.searchsorted(keys, key, side="left")
            b = np.searchsorted(keys, key, side="right")
            for i in range(a, b):
                kv = w[i]
                for k in range(n):
                    d = q[k, j] - s[k, i]
                    if per[k]:
                        d -= period[k] * np.round(d / period[k])  # the short way round
                    d /= h[k]
                    v = 1.0 - d * d
                    if v <= 0.0:
                        kv = 0.0
                        break
                    kv *= 0.75 / h[k] * v  # eq. (23)
                total += kv
            k = n - 1
            while k >= 0:
                pos[k] += 1
                if pos[k] < nb_cnt[k]:
                    break
                pos[k] = 0
                k -= 1
            if k < 0:
                break
        out[j] = total


def support_length(h: Array, dx: Array) -> int:
    """Columns of :func:`deposit`'s ``wbuf``/``ibuf``: the most nodes a support spans."""
    return int(max(1, max(int(2.0 * float(hk) / float(dk)) + 3 for hk, dk in zip(h, dx,
                                                                                   strict=True))))
