"""Weighted kernel density estimation with the product Epanechnikov kernel (eqs. 22-23).

The kernel ``K_h(s) = prod_k 3 / (4 h_k) (1 - (s_k / h_k)^2)`` on ``|s_k| <= h_k`` has
compact support, so a sample touches only the nodes within ``h_k`` of it on every axis,
about ``prod_k (2 h_k / dx_k + 1)`` of them. :func:`kde_on_grid` scatters each sample onto
exactly those nodes and evaluates the kernel exactly there: the cost is
O(samples x support), never O(samples x grid).

References
----------
V. A. Epanechnikov, "Non-parametric estimation of a multivariate probability density",
Theory Probab. Appl. 14 (1969).
M. P. Wand and M. C. Jones, *Kernel Smoothing*, Chapman & Hall, 1995.
"""

from __future__ import annotations

import numba
import numpy as np
from numpy.typing import ArrayLike, NDArray

from densafe.grid import Grid

__all__ = ["epanechnikov", "kde_on_grid", "kde_at", "default_bandwidth", "check_bandwidth"]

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
        raise ValueError(f"`bandwidth` must be positive and finite, got {h}")
    u = np.asarray(s, dtype=float) / h
    return np.where(np.abs(u) <= 1.0, 0.75 / h * (1.0 - u * u), 0.0)


def check_bandwidth(bandwidth: ArrayLike, ndim: int, grid: Grid | None = None) -> Array:
    """Validate a bandwidth (scalar or ``(n,)``) and return it as a ``(n,)`` float array.

    Raises a ValueError naming ``bandwidth`` if any entry is not positive and finite, and,
    when ``grid`` is given, naming the axis where it is smaller than the grid spacing.
    """
    h = np.asarray(bandwidth, dtype=float)
    if h.ndim == 0:
        h = np.full(ndim, float(h))
    if h.shape != (ndim,):
        raise ValueError(f"`bandwidth` must be a scalar or have shape ({ndim},), got {h.shape}")
    if not np.all(np.isfinite(h)) or np.any(h <= 0):
        raise ValueError(f"`bandwidth` must be positive and finite on every axis, got {h}")
    if grid is not None:
        small = h < grid.spacing * (1 - 1e-12)
        if np.any(small):
            k = int(np.argmax(small))
            raise ValueError(
                f"`bandwidth` on axis {k} is {h[k]:.4g}, smaller than the grid spacing "
                f"{grid.spacing[k]:.4g}: the kernel would fall between nodes"
            )
    return h


def _check_samples(samples: ArrayLike, weights: ArrayLike | None, ndim: int) -> tuple[Array, Array]:
    s = np.asarray(samples, dtype=float)
    if s.ndim == 1 and ndim == 1:
        s = s[None]
    if s.ndim != 2 or s.shape[0] != ndim:
        raise ValueError(f"`samples` must have shape ({ndim}, S), got {np.shape(samples)}")
    if weights is None:
        w = np.ones(s.shape[1])
    else:
        w = np.asarray(weights, dtype=float)
        if w.shape != (s.shape[1],):
            raise ValueError(f"`weights` must have shape ({s.shape[1]},), got {w.shape}")
    if not np.all(np.isfinite(s)):
        bad = int(np.flatnonzero(~np.all(np.isfinite(s), axis=0))[0])
        raise ValueError(f"`samples` must be finite; sample {bad} is {s[:, bad]}")
    if not np.all(np.isfinite(w)):
        raise ValueError("`weights` must be finite")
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
    floor = MIN_SPACINGS * grid.spacing
    if s.shape[1] < 2 or not np.abs(w).sum() > 0:
        return np.asarray(floor, dtype=float)
    wn = np.abs(w) / np.abs(w).sum()
    mean = s @ wn
    sd = np.sqrt(np.maximum(((s - mean[:, None]) ** 2) @ wn, 0.0))
    n_eff = 1.0 / np.sum(wn**2)
    sparse = sd * (MIN_EFFECTIVE / n_eff) ** (1.0 / grid.ndim)
    return np.asarray(np.maximum(floor, sparse), dtype=float)


def kde_on_grid(
    grid: Grid,
    samples: ArrayLike,
    weights: ArrayLike | None,
    bandwidth: ArrayLike,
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

    Returns
    -------
    ndarray, shape ``grid.shape``
        The kernel is evaluated exactly at the nodes; samples near or beyond the edge lose
        the part of their kernel outside the box.
    """
    h = check_bandwidth(bandwidth, grid.ndim, grid)
    s, w = _check_samples(samples, weights, grid.ndim)
    nthreads = numba.get_num_threads()
    acc = np.zeros((nthreads, grid.size))
    if s.shape[1]:
        _scatter(
            s, w, np.asarray(grid.lo), np.asarray(grid.spacing),
            np.asarray(grid.shape, dtype=np.int64), np.asarray(grid.strides, dtype=np.int64),
            h, acc,
        )
    return acc.sum(axis=0).reshape(grid.shape)


@numba.njit(cache=True, parallel=True, error_model="numpy")
def _scatter(samples, weights, lo, dx, shape, strides, h, acc):  # type: ignore[no-untyped-def]
    # Thread t owns the accumulator acc[t] and the t-th contiguous block of samples: no races.
    n = samples.shape[0]
    S = samples.shape[1]
    nthreads = acc.shape[0]
    L = 1
    for k in range(n):
        Lk = int(2.0 * h[k] / dx[k]) + 3
        if Lk > L:
            L = Lk
    inv_dx = 1.0 / dx
    inv_h = 1.0 / h
    norm = 0.75 * inv_h  # eq. (23): 3 / (4 h_k)
    chunk = (S + nthreads - 1) // nthreads
    n_out = max(n - 2, 0)  # axes walked by the odometer; the last two are nested loops
    for t in numba.prange(nthreads):
        out = acc[t]
        wbuf = np.zeros((max(n, 2), L))
        start = np.zeros(max(n, 2), np.int64)
        cnt = np.ones(max(n, 2), np.int64)
        idx = np.zeros(n_out + 1, np.int64)
        pw = np.empty(n_out + 1)
        poff = np.empty(n_out + 1, np.int64)
        for s in range(t * chunk, min(S, (t + 1) * chunk)):
            w = weights[s]
            if w == 0.0:
                continue
            empty = False
            for k in range(n):
                xk = samples[k, s]
                a = int(np.ceil((xk - h[k] - lo[k]) * inv_dx[k]))
                b = int(np.floor((xk + h[k] - lo[k]) * inv_dx[k]))
                if a < 0:
                    a = 0
                if b > shape[k] - 1:
                    b = shape[k] - 1
                if a > b:
                    empty = True
                    break
                for c in range(b - a + 1):
                    d = (lo[k] + (a + c) * dx[k] - xk) * inv_h[k]
                    v = 1.0 - d * d
                    wbuf[k, c] = norm[k] * v if v > 0.0 else 0.0
                start[k] = a
                cnt[k] = b - a + 1
            if empty:
                continue
            if n == 1:
                for c in range(cnt[0]):
                    out[start[0] + c] += w * wbuf[0, c]
                continue
            ka = n - 2
            kb = n - 1
            sa = strides[ka]
            pw[0] = w
            poff[0] = 0
            for k in range(n_out):
                idx[k] = 0
                pw[k + 1] = pw[k] * wbuf[k, 0]
                poff[k + 1] = poff[k] + start[k] * strides[k]
            while True:
                p = pw[n_out]
                o = poff[n_out] + start[ka] * sa + start[kb]
                for c1 in range(cnt[ka]):
                    p1 = p * wbuf[ka, c1]
                    o1 = o + c1 * sa
                    for c2 in range(cnt[kb]):
                        out[o1 + c2] += p1 * wbuf[kb, c2]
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
                    poff[j + 1] = poff[j] + (start[j] + idx[j]) * strides[j]


def kde_at(
    points: ArrayLike,
    samples: ArrayLike,
    weights: ArrayLike | None,
    bandwidth: ArrayLike,
) -> Array:
    """Weighted KDE at arbitrary query points, ``sum_s w_s K_h(x - x_s)`` (eq. 22).

    Samples are hashed into cells of side ``h`` and sorted by cell; a query visits only the
    ``3^n`` cells around its own, so the cost is O((points + samples) log samples +
    points x samples-per-neighbourhood), not O(points x samples).

    Parameters
    ----------
    points : array_like, shape (n, *b)
        Query states, state-first.
    samples : array_like, shape (n, S)
    weights : array_like, shape (S,) or None
    bandwidth : float or array_like, shape (n,)

    Returns
    -------
    ndarray, shape ``b``
    """
    pts = np.asarray(points, dtype=float)
    if pts.ndim == 0:
        raise ValueError("`points` must have shape (n, ...)")
    n = pts.shape[0]
    h = check_bandwidth(bandwidth, n)
    s, w = _check_samples(samples, weights, n)
    batch = pts.shape[1:]
    q = np.ascontiguousarray(pts.reshape(n, -1))
    out = np.zeros(q.shape[1])
    if s.shape[1] == 0 or q.shape[1] == 0:
        return out.reshape(batch)
    smin = s.min(axis=1)
    cells = np.floor((s - smin[:, None]) / h[:, None]).astype(np.int64)
    ncell = cells.max(axis=1) + 1
    if np.prod(ncell.astype(float)) > 2.0**62:
        raise ValueError("`bandwidth` is too small for the spread of `samples` (cell overflow)")
    cstride = np.ones(n, dtype=np.int64)
    for k in range(n - 2, -1, -1):
        cstride[k] = cstride[k + 1] * ncell[k + 1]
    keys = cells.T @ cstride
    order = np.argsort(keys, kind="stable")
    _kde_query(
        q, np.ascontiguousarray(s[:, order]), np.ascontiguousarray(w[order]),
        np.ascontiguousarray(keys[order]), smin, h, ncell, cstride, out,
    )
    return out.reshape(batch)


@numba.njit(cache=True, parallel=True)
def _kde_query(q, s, w, keys, smin, h, ncell, cstride, out):  # type: ignore[no-untyped-def]
    n = q.shape[0]
    nq = q.shape[1]
    nnb = 3**n
    for j in numba.prange(nq):
        cell = np.empty(n, np.int64)
        for k in range(n):
            cell[k] = int(np.floor((q[k, j] - smin[k]) / h[k]))
        total = 0.0
        for nb in range(nnb):
            r = nb
            key = 0
            ok = True
            for k in range(n):
                c = cell[k] + (r % 3) - 1
                r //= 3
                if c < 0 or c >= ncell[k]:
                    ok = False
                    break
                key += c * cstride[k]
            if not ok:
                continue
            a = np.searchsorted(keys, key, side="left")
            b = np.searchsorted(keys, key, side="right")
            for i in range(a, b):
                kv = w[i]
                for k in range(n):
                    d = (q[k, j] - s[k, i]) / h[k]
                    v = 1.0 - d * d
                    if v <= 0.0:
                        kv = 0.0
                        break
                    kv *= 0.75 / h[k] * v  # eq. (23)
                total += kv
        out[j] = total
