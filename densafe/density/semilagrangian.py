"""A semi-Lagrangian (Markov chain) discretization of a closed loop and its exact dual.

For a fixed closed loop ``x' = f(x)`` on a :class:`~densafe.grid.Grid`, node ``i`` follows
its characteristic over a time step ``dt`` (``M`` RK4 substeps, the path's points ``x_i(t_m)``,
``t_m = m dt / M``), to ``y_i = x_i(dt)``, and the chain jumps to the nodes of ``y_i``'s cell
with the multilinear interpolation weights: ``P_ij >= 0``, rows summing to 1. On a bounded
axis the path is projected onto the box after every substep (the chain never leaves the
grid, as the upwind chain of :mod:`densafe.hjb.operator`, whose outward rates vanish at the
edge); on a periodic axis it wraps and the cell past the last node blends it with node 0
(as :meth:`Grid.interpolate`).

**The path deposit** ``Q = sum_m w_m P_m``: ``P_m`` the multilinear weights of the path's
``m``-th point (``P_0 = I``, ``P_M = P``) and ``w_m`` the integrals of ``e^{-kappa t}``
against the hat functions of the substep times (:func:`path_weights`), so that
``(Q C)_i`` is the discounted cost along node ``i``'s path over ``[0, dt]``, exact for a
cost linear in time between substeps, and ``Q 1 = (1 - gamma) / kappa``,
``gamma = e^{-kappa dt}``.

**Primal** (the discounted cost of the chain): ``V = Q C + gamma P V``, i.e.
``(I - gamma P) V = Q C``, a monotone scheme (``V >= 0`` when ``C >= 0``; ``C = 1`` gives
``V = 1 / kappa`` exactly).

**Dual**: ``rho = Q^T Y`` with ``(I - gamma P^T) Y = phi_+``. Then
``<phi_+, V> = <phi_+, (I - gamma P)^{-1} Q C> = <rho, C>`` exactly (to the solver's
rounding), and ``1^T Q^T = (1 - gamma) / kappa 1^T`` with ``(1 - gamma) sum(Y) = sum(phi_+)``
give ``kappa sum(rho) = sum(phi_+)`` exactly (the mass identity of the continuous density,
eq. 8 with eq. 10). ``rho`` is a density in the units of the upwind adjoint's.

Why it is less diffusive than upwind: a step of linear interpolation adds the variance
``theta (1 - theta) dx^2 <= dx^2 / 4`` per axis, once per ``dt`` (the deposit ``Q`` smooths
once, it does not accumulate), so the numerical diffusion is at most ``dx^2 / (8 dt)`` =
``|f| dx / (8 cfl)`` for ``dt = cfl dx / |f|``, against upwind's ``|f| dx / 2``: first order
at a fixed ``cfl``, second order at a fixed ``dt``. Without ``Q`` (cost and mass at the
step's two ends only) a long step misses the mass between its ends, and the error grows
again past ``cfl ~ 16`` (BENCHMARKS.md).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator

import numba
import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from numpy.typing import NDArray

from densafe.errors import InvalidInput, SolverFailure
from densafe.grid import Grid
from densafe.resources import check_memory

__all__ = ["SemiLagrangianChain", "semi_lagrangian_chain", "cfl_step", "time_weights",
           "path_weights", "interpolation_matrix", "interpolation_weights", "DEFAULT_CFL"]

Array = NDArray[np.float64]

#: Default ``cfl``: ``dt`` is this many times the largest step that moves no node by more
#: than one cell (measured on the Fig. 3 toy, BENCHMARKS.md "Adjoint density").
DEFAULT_CFL = 16.0
#: Bytes of path points kept between the chain's two passes (more are recomputed).
PATH_BYTES = 5e8


def cfl_step(grid: Grid, drift: Array) -> float:
    """``min_k dx_k / max_i |f_k(x_i)|``: the largest step moving no node over one cell.

    ``inf`` for a drift that is zero everywhere.
    """
    f = np.abs(np.asarray(drift, dtype=float).reshape(grid.ndim, -1))
    fmax = f.max(axis=1) if f.size else np.zeros(grid.ndim)
    moving = fmax > 0
    if not moving.any():
        return math.inf
    return float(np.min(grid.spacing[moving] / fmax[moving]))


def time_weights(kappa: float, dt: float) -> tuple[float, float, float]:
    """``(gamma, a, c)`` of one step: ``gamma = e^{-kappa dt}`` and ``a``, ``c = b + gamma a``.

    ``a = int_0^dt e^{-kappa t} (1 - t/dt) dt``, ``b = int_0^dt e^{-kappa t} t/dt dt``,
    ``c = b + gamma a``; computed with ``expm1`` so that small ``kappa dt`` keeps its digits.
    """
    s = kappa * dt
    gamma = math.exp(-s)
    one_minus = -math.expm1(-s)  # 1 - gamma
    # b = (1 - gamma (1 + s)) / (kappa s); 1 - gamma(1+s) = one_minus - s gamma, which
    # cancels for small s: use its series there
    if s < 1e-3:
        num = s * s * (0.5 - s / 3.0 + s * s / 8.0 - s**3 / 30.0)
    else:
        num = one_minus - s * gamma
    b = num / (kappa * s)
    a = one_minus / kappa - b
    return gamma, a, b + gamma * a


class SemiLagrangianChain:
    """The chain ``P`` and the path deposit ``Q`` of a closed loop, with primal and dual.

    Parameters
    ----------
    grid : Grid
    f : callable or ndarray
        The closed loop ``f(x)`` state-first ``(n, N) -> (n, N)``, or its values at the nodes
        ``(n, *grid.shape)`` (then interpolated multilinearly between nodes).
    kappa : float
        The discount rate.
    dt : float
        The time step.
    substeps : int
        RK4 steps per ``dt``; also the quadrature points of ``Q`` along each path.

    Attributes
    ----------
    P : scipy.sparse.csr_matrix, shape (size, size)
        Row-stochastic, ``2^n`` entries per row: the multilinear weights of ``y_i``.
    landing : ndarray, shape (n, size)
        ``y_i`` before the projection onto the box.
    gamma : float
        ``exp(-kappa dt)``.
    weights : ndarray, shape (substeps + 1,)
        The quadrature weights of ``Q`` at the substep times (they sum to
        ``(1 - gamma) / kappa``).
    """

    def __init__(self, grid: Grid, f: Callable[[Array], Array] | Array, kappa: float,
                 dt: float, substeps: int = 1) -> None:
        if not (math.isfinite(kappa) and kappa > 0):
            raise InvalidInput(f"`kappa` must be positive and finite, got {kappa!r}")
        if not (math.isfinite(dt) and dt > 0):
            raise InvalidInput(f"`dt` must be positive and finite, got {dt!r}")
        if int(substeps) != substeps or substeps < 1:
            raise InvalidInput(f"`substeps` must be a positive integer, got {substeps!r}")
        self.grid, self.kappa, self.dt, self.substeps = grid, float(kappa), float(dt), int(substeps)
        if callable(f):
            fun = f
        else:
            table = np.asarray(f, dtype=float)
            if table.shape != (grid.ndim,) + grid.shape:
                raise InvalidInput(f"the drift must have shape {(grid.ndim,) + grid.shape}, "
                                 f"got {table.shape}")

            def fun(x: Array) -> Array:
                return grid.interpolate(table, x)
        self._fun = fun
        M = self.substeps
        check_memory(8.0 * grid.ndim * grid.size * 8 + 24.0 * grid.size * (1 << grid.ndim),
                     f"the semi-Lagrangian chain on {grid.size} nodes")
        # the path's points are kept for Q when they fit in PATH_BYTES, else recomputed
        keep = 8.0 * grid.ndim * grid.size * M <= PATH_BYTES
        self._path: list[Array] | None = [] if keep else None
        x = grid.points().reshape(grid.ndim, -1)
        for x in self._walk():
            if self._path is not None:
                self._path.append(x)
        if not np.all(np.isfinite(x)):
            bad = int(np.sum(~np.all(np.isfinite(x), axis=0)))
            raise InvalidInput(f"the characteristics of {bad} nodes are not finite after "
                             f"dt = {self.dt:g}: the closed loop is not finite there")
        self.landing = x
        self.P = interpolation_matrix(grid, x)
        self.gamma = math.exp(-self.kappa * self.dt)
        self.weights = path_weights(self.kappa, self.dt, M)

    def _walk(self) -> Iterator[Array]:
        """The path's points at ``t_1, ..., t_M`` (RK4; projected onto the box on bounded
        axes and wrapped on periodic ones after every substep)."""
        g = self.grid
        h = self.dt / self.substeps
        fun = self._fun
        per = np.asarray(g.periodic, dtype=bool)
        lo = np.where(per, -np.inf, g.lo)[:, None]
        hi = np.where(per, np.inf, g.hi)[:, None]
        x = g.points().reshape(g.ndim, -1)
        with np.errstate(invalid="ignore", over="ignore"):
            for _ in range(self.substeps):
                k1 = np.asarray(fun(x), dtype=float)
                k2 = np.asarray(fun(x + 0.5 * h * k1), dtype=float)
                k3 = np.asarray(fun(x + 0.5 * h * k2), dtype=float)
                k4 = np.asarray(fun(x + h * k3), dtype=float)
                x = np.clip(x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4), lo, hi)
                if g.any_periodic:
                    x = g.wrap(x)
                yield x

    def _points(self) -> Iterator[Array]:
        return iter(self._path) if self._path is not None else self._walk()

    def deposit_cost(self, cost: Array) -> Array:
        """``Q C``: the discounted cost along each node's path over ``[0, dt]``."""
        C = np.asarray(cost, dtype=float).ravel()
        out: Array = self.weights[0] * C
        for m, x in enumerate(self._points(), start=1):
            cols, w = interpolation_weights(self.grid, x)
            out += self.weights[m] * np.einsum("ij,ij->i", w, C[cols])
        return out

    def deposit_mass(self, y: Array) -> Array:
        """``Q^T y``: the mass of the nodes spread along their paths over ``[0, dt]``."""
        out_y = np.asarray(y, dtype=float).ravel()
        out: Array = self.weights[0] * out_y
        for m, x in enumerate(self._points(), start=1):
            cols, w = interpolation_weights(self.grid, x)
            out += self.weights[m] * np.bincount(cols.ravel(), (w * out_y[:, None]).ravel(),
                                                 minlength=self.grid.size)
        return out

    def value(self, cost: Array, *, solver: str = "auto",
              rtol: float = 1e-12) -> tuple[Array, dict[str, float | str | int]]:
        """The primal: ``(I - gamma P) V = Q C`` (a monotone scheme: ``V >= 0`` if ``C >= 0``)."""
        V, info = _solve(self.P, self.gamma, self.deposit_cost(cost), np.inf, solver, rtol)
        return V.reshape(self.grid.shape), info

    def density(self, phi: Array, *, solver: str = "auto",
                rtol: float = 1e-12) -> tuple[Array, dict[str, float | str | int]]:
        """The dual: ``rho = Q^T Y`` with ``(I - gamma P^T) Y = phi_+``."""
        b = np.asarray(phi, dtype=float).ravel()
        Y, info = _solve(self.P.T.tocsr(), self.gamma, b, 1.0, solver, rtol)
        return self.deposit_mass(Y).reshape(self.grid.shape), info


def path_weights(kappa: float, dt: float, substeps: int) -> Array:
    """Weights ``w_m`` of ``int_0^dt e^{-kappa t} C(x(t)) dt ~ sum_m w_m C(x(t_m))``.

    ``t_m = m dt / substeps``; exact for ``C`` linear in time between the ``t_m`` (hat
    functions in time), so they sum to ``(1 - e^{-kappa dt}) / kappa`` (to rounding).
    """
    h = dt / substeps
    _, a, c = time_weights(kappa, h)
    gh = math.exp(-kappa * h)
    b = c - gh * a
    w = np.zeros(substeps + 1)
    for m in range(substeps):
        d = gh**m
        w[m] += d * a
        w[m + 1] += d * b
    return w


def semi_lagrangian_chain(grid: Grid, f: Callable[[Array], Array] | Array, kappa: float,
                          *, cfl: float = DEFAULT_CFL, dt: float | None = None,
                          drift: Array | None = None) -> SemiLagrangianChain:
    """The chain with ``dt = cfl * cfl_step(grid, drift)`` (or the given ``dt``).

    ``drift`` (the closed loop at the nodes) sets the CFL step; evaluated from ``f`` when
    None. RK4 substeps: ``ceil(dt / cfl_step)``, so that each moves a node by at most
    about one cell (the spacing of the quadrature points of ``Q``).
    """
    if not (math.isfinite(cfl) and cfl > 0):
        raise InvalidInput(f"`cfl` must be positive and finite, got {cfl!r}")
    if drift is None:
        X = grid.points().reshape(grid.ndim, -1)
        drift = np.asarray(f(X), dtype=float) if callable(f) else np.asarray(f, dtype=float)
    step = cfl_step(grid, drift)
    if dt is None:
        if not math.isfinite(step):
            step = 1.0 / kappa  # no motion: any step is exact; one per 1/kappa
        dt = cfl * step
    dt = float(dt)
    if not (math.isfinite(dt) and dt > 0):
        raise InvalidInput(f"`dt` must be positive and finite, got {dt!r}")
    sub = max(1, math.ceil(dt / step * (1 - 1e-12))) if math.isfinite(step) else 1
    return SemiLagrangianChain(grid, f, kappa, dt, substeps=sub)


def interpolation_weights(grid: Grid, y: Array) -> tuple[NDArray[np.int64], Array]:
    """Columns and weights ``(N, 2^n)`` of the multilinear interpolation at ``y``.

    Bounded axes: ``y`` projected onto ``[lo, hi]``; periodic axes: wrapped, the cell past
    the last node blending it with node 0. Each row's weights are ``>= 0`` and sum to 1.
    Corner ``c`` takes the upper node on axis ``k`` where bit ``n - 1 - k`` of ``c`` is set.
    """
    y = np.ascontiguousarray(y, dtype=np.float64)
    if y.ndim != 2 or y.shape[0] != grid.ndim:
        raise InvalidInput(f"`y` must have shape ({grid.ndim}, N), got {y.shape}")
    if not np.all(np.isfinite(y)):
        raise InvalidInput("`y` must be finite")
    n = grid.ndim
    N = y.shape[1]
    cols = np.empty((N, 1 << n), dtype=np.int64)
    w = np.empty((N, 1 << n))
    _weights(y, np.asarray(grid.lo, dtype=np.float64), np.asarray(grid.spacing, dtype=np.float64),
             np.asarray(grid.shape, dtype=np.int64), np.asarray(grid.strides, dtype=np.int64),
             np.asarray(grid.periodic, dtype=np.bool_), cols, w)
    return cols, w


@numba.njit(cache=True, inline="always")
def cell_of(y, i, lo, dx, shape, periodic, i0, i1, th):  # type: ignore[no-untyped-def]
    """The multilinear cell of the state ``y[:, i]`` into ``i0``, ``i1`` (its lower and
    upper node per axis) and ``th`` (the offsets in ``[0, 1]``): bounded axes projected
    onto the box, periodic ones wrapped (the cell past the last node blends it with node
    0). Inlined into :func:`interpolation_weights`' kernel and
    :func:`densafe.hjb.semilagrangian.interpolate_values`' so both use the same weights."""
    for k in range(y.shape[0]):
        nk = shape[k]
        t = (y[k, i] - lo[k]) / dx[k]
        if periodic[k]:
            t = t - nk * np.floor(t / nk)
            f = np.floor(t)
            th[k] = t - f
            a = np.int64(f) % nk  # t may round up to exactly nk
            i0[k] = a
            i1[k] = (a + 1) % nk
        else:
            t = min(max(t, 0.0), nk - 1.0)
            a = min(np.int64(np.floor(t)), nk - 2)
            th[k] = t - a
            i0[k] = a
            i1[k] = a + 1


@numba.njit(cache=True, inline="always")
def corner_of(c, n, i0, i1, th, strides):  # type: ignore[no-untyped-def]
    """Corner ``c`` (bit ``n - 1 - k`` picks axis ``k``'s upper node) of the cell from
    :func:`cell_of`: ``(flat node index, multilinear weight)``."""
    col = 0
    wt = 1.0
    for k in range(n):
        if (c >> (n - 1 - k)) & 1:
            col += i1[k] * strides[k]
            wt *= th[k]
        else:
            col += i0[k] * strides[k]
            wt *= 1.0 - th[k]
    return col, wt


@numba.njit(cache=True)
def _weights(y, lo, dx, shape, strides, periodic, cols, w):  # type: ignore[no-untyped-def]
    n, N = y.shape
    K = 1 << n
    i0 = np.empty(n, dtype=np.int64)
    i1 = np.empty(n, dtype=np.int64)
    th = np.empty(n)
    for i in range(N):
        cell_of(y, i, lo, dx, shape, periodic, i0, i1, th)
        for c in range(K):
            cols[i, c], w[i, c] = corner_of(c, n, i0, i1, th, strides)


def interpolation_matrix(grid: Grid, y: Array) -> sp.csr_matrix:
    """Row ``i``: the multilinear weights of ``y[:, i]`` on the grid's nodes
    (:func:`interpolation_weights`), ``2^n`` per row, summing to 1."""
    cols, w = interpolation_weights(grid, y)
    N, K = cols.shape
    indptr = np.arange(0, N * K + 1, K, dtype=np.int64)
    P = sp.csr_matrix((w.ravel(), cols.ravel(), indptr), shape=(N, grid.size))
    if grid.any_periodic:  # a wrapped cell's upper node has the smaller column
        P.sort_indices()
    return P


def _solve(T: sp.csr_matrix, gamma: float, b: Array, norm: float, solver: str,
           rtol: float) -> tuple[Array, dict[str, float | str | int]]:
    """``(I - gamma T) x = b`` for a nonnegative ``T`` of unit ``norm``-norm.

    ``"iterative"``: the Neumann iteration ``x <- b + gamma T x``, a contraction by
    ``gamma`` in that norm (``T = P`` in the max norm, ``T = P^T`` in the 1-norm), stopped
    when the error bound ``||r|| / (1 - gamma)`` (``r`` the true residual) is at most
    ``rtol ||x||``. Krylov methods stall on this nearly unitary transport (measured:
    BiCGSTAB stagnates, GMRES is 30-100x slower). ``"direct"``: SuperLU.
    ``"auto"``: the iteration.
    """
    nb = max(float(np.linalg.norm(b, ord=norm)), 1e-300)
    if solver == "direct":
        M = (sp.identity(T.shape[0], format="csc") - gamma * T.tocsc()).tocsc()
        x = np.asarray(spla.spsolve(M, b))
        res = float(np.linalg.norm(M @ x - b, ord=norm)) / nb
        return x, {"solver": "direct", "residual": res}
    if solver not in ("auto", "iterative"):
        raise InvalidInput(f"`solver` must be 'auto', 'direct' or 'iterative', got {solver!r}")
    one_minus = -math.expm1(math.log(gamma)) if gamma > 0 else 1.0
    need = math.log(rtol * one_minus) / math.log(gamma) if 0 < gamma < 1 else 1.0
    maxiter = 100 + 2 * math.ceil(need)
    x = b.copy()
    bound = math.inf
    for it in range(1, maxiter + 1):
        nxt = b + gamma * (T @ x)
        r = nxt - x  # the true residual b - (I - gamma T) x of the previous iterate
        x = nxt
        # ||x_new - x*|| <= gamma ||r|| / (1 - gamma)
        bound = gamma * float(np.linalg.norm(r, ord=norm)) / one_minus
        if bound <= rtol * float(np.linalg.norm(x, ord=norm)):
            res = float(np.linalg.norm(b + gamma * (T @ x) - x, ord=norm)) / nb
            return x, {"solver": "neumann", "residual": res, "iterations": it,
                       "error_bound": bound / max(float(np.linalg.norm(x, ord=norm)), 1e-300)}
    raise SolverFailure(f"the semi-Lagrangian Neumann iteration stopped at error bound "
                        f"{bound:.2e} after {maxiter} iterations (rtol = {rtol:g})")
