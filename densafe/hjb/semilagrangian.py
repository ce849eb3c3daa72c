"""Policy iteration on a semi-Lagrangian Markov decision chain (a less diffusive primal).

The upwind primal (:mod:`densafe.hjb.solver`) jumps to a neighbouring node at a rate
``|F_k| / dx_k``: a first-order scheme whose numerical diffusion ``|F| dx / 2`` carries the
cost of the nodes where the nominal controller ``u0`` saturates to every node (on the
Segway with no penalty the discrete ``V`` is at least 2.08 everywhere, where the exact
value is 0 wherever u0's loop runs unsaturated; BENCHMARKS.md, "Where the penalty
reaches"). This module discretizes the same discounted problem

.. math::

    V(x) = \\min_u \\int_0^\\infty e^{-\\kappa t} (C(x, u) + \\sigma 1_{X_d})(x(t)) dt

as a Markov decision chain on the grid's nodes (Falcone and Ferretti):

- **Action.** Node ``i`` holds an action ``a_i`` constant over a step ``dt``. For a cost
  with a reference (:class:`~densafe.problem.QuadraticCost` with ``reference = u0``) the
  action is a *deviation* from the nominal controller, ``u(s) = clip(u0(x(s)) + a_i)``
  along the path (``mode = "deviation"``); otherwise the input itself, ``u(s) = a_i``
  (``mode = "constant"``). With ``a = 0`` the path is u0's own closed loop and its running
  cost ``|clip(u0) - u0|^2_R`` is exactly 0 where u0 is unsaturated: no diffusion adds cost
  there.
- **Path.** ``M`` RK4 substeps of ``h = dt / M`` from ``x_i`` (projected onto the box on
  bounded axes after every substep, wrapped on periodic ones, as
  :class:`~densafe.density.semilagrangian.SemiLagrangianChain`), the points ``x_i(t_m)``.
- **Step cost.** ``b_i(a) = sum_m w_m [C(x(t_m), u(t_m)) + I[sigma 1_Xd](x(t_m))]``: the
  weights ``w_m`` of :func:`~densafe.density.semilagrangian.path_weights` (the exact
  integral of ``e^{-kappa t}`` against hat functions in time), the running cost evaluated
  on the path, the penalty interpolated multilinearly (``I``) from its node values.
- **Jump.** The chain lands at ``y_i = x_i(dt)`` with the multilinear weights of its cell
  (``P``, row-stochastic, ``2^n`` entries per row), discount ``gamma = e^{-kappa dt}``.

Policy iteration: **evaluation** ``(I - gamma P_a) V = b(a)`` (the Neumann iteration, a
contraction by ``gamma`` in the max norm, warm-started, with an a-posteriori error bound;
or SuperLU); **improvement** per node ``a_i <- argmin_a b_i(a) + gamma (I V)(y_i(a))``,
vectorized over the nodes: a lattice of ``n_candidates`` actions per input axis over the
node's range (deviation mode: ``[u_lo - clip(u0(x_i)), u_hi - clip(u0(x_i))]``, which
holds 0 and reaches every input of the box at the node; constant mode: the box), then
golden-section search per input axis within the lattice cells beside the best one. A node
takes the new action only when its Q-value is lower than the current action's by more than
rounding, so every improvement is monotone (``V_{k+1} <= V_k`` node by node, Howard) and
the iteration ends when no node's action moves by more than ``policy_tol`` of the range.
With the system's compiled parts (``compiled``) and eq. (26)'s cost, the paths and the
whole improvement of each node run in the compiled kernels of :mod:`densafe.hjb.sl_kernel`
(the same arithmetic, nothing of size ``candidates x nodes`` stored); otherwise, and with
``engine = "numpy"``, in the vectorized numpy code below.

Consistency: the local error of a step is ``O(h^4)`` (RK4) + ``O(dt^2)`` (the action frozen
over the step) + ``O(dx^2)`` (interpolation), i.e. ``O(dt + dx^2 / dt)`` globally; with
``dt = cfl * dx / |F|_max`` (``cfl`` fixed) the scheme is first order in ``dx`` with an
error constant ``~1/cfl`` times smaller in its diffusive part than upwind's.

**Dual** (:meth:`SLSolution.density`): for the returned policy, ``Y`` solves
``(I - gamma P^T) Y = phi_+`` and ``rho = Q^T Y`` deposits the mass along the paths
(``Q = sum_m w_m P_m``, ``P_m`` the weights of the ``m``-th path point). Then exactly, to
the solver's rounding, ``<phi_+, V> = <Y, b> = <Y, b_run> + <rho, sigma 1_Xd>`` and
``kappa sum(rho) = sum(phi_+)``: ``<rho, 1_Xd>`` is the sensitivity of the primal cost to
the multiplier (the danger mass of Algorithm 1), sampling-free.

References
----------
M. Falcone and R. Ferretti, *Semi-Lagrangian Approximation Schemes for Linear and
Hamilton-Jacobi Equations*, SIAM, 2013, ch. 8.
R. A. Howard, *Dynamic Programming and Markov Processes*, MIT Press, 1960.
"""

from __future__ import annotations

import itertools
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numba
import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from numpy.typing import ArrayLike, NDArray

from densafe.density.semilagrangian import (
    cell_of,
    cfl_step,
    corner_of,
    interpolation_matrix,
    interpolation_weights,
    path_weights,
)
from densafe.errors import InvalidInput, SolverFailure
from densafe.grid import Grid
from densafe.hjb.sl_kernel import CompiledChain, compiled_chain
from densafe.hjb.solver import penalty_field
from densafe.problem import Cost, Dynamics, QuadraticCost, as_input_box

__all__ = ["SLSolution", "solve_hjb_sl", "interpolate_values", "DEFAULT_SL_CFL"]

Array = NDArray[np.float64]

#: Default ``cfl`` of the primal chain: ``dt`` is this many CFL steps (the largest step
#: moving no node over one cell with the fastest input), ``substeps = cfl``.
DEFAULT_SL_CFL = 4.0
MODES = ("auto", "deviation", "constant")
#: The ``engine`` values of :func:`solve_hjb_sl`.
ENGINES = ("auto", "compiled", "numpy")


@dataclass
class SLSolution:
    """Result of :func:`solve_hjb_sl`.

    Attributes
    ----------
    grid : Grid
    value : ndarray, shape grid.shape
        ``V`` of the returned policy on the chain.
    policy : ndarray, shape (m, *grid.shape)
        The runtime table: ``clip(u0(x_i) + a_i)`` (deviation mode) or ``a_i``.
    action : ndarray, shape (m, *grid.shape)
        The chain's actions ``a_i`` (deviations from ``u0`` in deviation mode).
    mode : str
        ``"deviation"`` or ``"constant"``.
    converged : bool
        No node's action would move by more than ``policy_tol`` of the range AND the last
        evaluation met ``rtol`` (never True otherwise).
    message : str
    iterations : int
        Policy evaluations done.
    value_max, value_change, policy_change : list of float
        ``max V``, ``max (V_{k-1} - V_k)`` (>= 0: monotone) and the largest action change
        (fraction of the range) per iteration.
    increase : float
        ``max (V_k - V_{k-1})`` over the iterations: 0 up to the solver's rounding.
    linear_residual : float
        Relative a-posteriori error bound (Neumann) or residual (direct) of the last solve.
    dt, gamma : float
    substeps : int
    timings : dict
        Seconds in ``evaluation``, ``improvement`` and ``total``.
    running, penalty : ndarray, shape (size,)
        ``b_run`` and ``Q (sigma 1_Xd)`` of the returned policy (``b = running + penalty``).
    P : scipy.sparse.csr_matrix
        The landing weights of the returned policy's chain.
    path : list of ndarray, shape (n, size)
        The path points ``x_i(t_m)``, ``m = 1..substeps``, of the returned policy.
    weights : ndarray, shape (substeps + 1,)
        The path weights ``w_m`` (they sum to ``(1 - gamma) / kappa``).
    engine : str
        ``"compiled"`` (the paths and the improvement ran in
        :mod:`densafe.hjb.sl_kernel`) or ``"numpy"``.
    engine_note : str
        Why the numpy path ran where ``engine = "auto"`` was asked ('' otherwise).
    """

    grid: Grid
    value: Array
    policy: Array
    action: Array
    mode: str
    converged: bool
    message: str
    iterations: int
    value_max: list[float]
    value_change: list[float]
    policy_change: list[float]
    increase: float
    linear_residual: float
    dt: float
    gamma: float
    substeps: int
    timings: dict[str, float]
    running: Array
    penalty: Array
    P: sp.csr_matrix = field(repr=False)
    path: list[Array] = field(repr=False)
    weights: Array = field(repr=False)
    engine: str = "numpy"
    engine_note: str = ""

    def density(self, phi: ArrayLike, *, solver: str = "auto",
                rtol: float = 1e-12) -> tuple[Array, Array]:
        """The exact dual of the returned policy: ``(rho, Y)``.

        ``(I - gamma P^T) Y = phi_+`` and ``rho = Q^T Y`` (the mass deposited along the
        paths), so that ``<phi_+, V> = <Y, running> + <rho, sigma 1_Xd>`` and
        ``kappa sum(rho) = sum(phi_+)`` to the solver's rounding.

        Parameters
        ----------
        phi : array_like, shape grid.shape
            The initial density ``phi_+ >= 0``.
        solver : {"auto", "direct", "iterative"}
        rtol : float
            Relative error bound of the Neumann iteration (1-norm).

        Returns
        -------
        rho, Y : ndarray, shape grid.shape
        """
        g = self.grid
        b = np.asarray(phi, dtype=float)
        if b.shape != g.shape:
            raise InvalidInput(f"`phi` must have shape {g.shape}, got {b.shape}")
        if not np.all(np.isfinite(b)) or np.any(b < 0):
            raise InvalidInput("`phi` must be finite and non-negative")
        Y, _ = _solve(self.P.T.tocsr(), self.gamma, b.ravel(), None, 1.0, solver, rtol)
        rho: Array = self.weights[0] * Y
        for m, x in enumerate(self.path, start=1):
            cols, w = interpolation_weights(g, x)
            rho = rho + self.weights[m] * np.bincount(cols.ravel(), (w * Y[:, None]).ravel(),
                                                      minlength=g.size)
        return rho.reshape(g.shape), Y.reshape(g.shape)


def interpolate_values(grid: Grid, table: Array, y: Array) -> Array:
    """``sum_c w_c(y) table[col_c(y)]``: the multilinear interpolation of a node field at
    ``y`` (``(n, N)``), with the conventions of
    :func:`~densafe.density.semilagrangian.interpolation_weights` (bounded axes projected,
    periodic ones wrapped), in one compiled pass without the ``(N, 2^n)`` weights."""
    t = np.ascontiguousarray(np.asarray(table, dtype=np.float64).ravel())
    y = np.ascontiguousarray(y, dtype=np.float64)
    if y.ndim != 2 or y.shape[0] != grid.ndim:
        raise InvalidInput(f"`y` must have shape ({grid.ndim}, N), got {y.shape}")
    if t.size != grid.size:
        raise InvalidInput(f"`table` must have {grid.size} values, got {t.size}")
    out = np.empty(y.shape[1])
    _interp(y, np.asarray(grid.lo, dtype=np.float64), np.asarray(grid.spacing, dtype=np.float64),
            np.asarray(grid.shape, dtype=np.int64), np.asarray(grid.strides, dtype=np.int64),
            np.asarray(grid.periodic, dtype=np.bool_), t, out)
    return out


@numba.njit(cache=True)
def _interp(y, lo, dx, shape, strides, periodic, table, out):  # type: ignore[no-untyped-def]
    n, N = y.shape
    K = 1 << n
    i0 = np.empty(n, dtype=np.int64)
    i1 = np.empty(n, dtype=np.int64)
    th = np.empty(n)
    for i in range(N):
        cell_of(y, i, lo, dx, shape, periodic, i0, i1, th)
        s = 0.0
        for c in range(K):
            col, wt = corner_of(c, n, i0, i1, th, strides)
            if wt != 0.0:
                s += wt * table[col]
        out[i] = s


class _Chain:
    """The paths of the nodes under an action field: step cost and landing points."""

    def __init__(self, grid: Grid, dynamics: Dynamics, cost: Cost, lo: Array, hi: Array,
                 ref: Callable[[Array], Array] | None, pen: Array, kappa: float, dt: float,
                 substeps: int) -> None:
        self.grid, self.dynamics, self.cost = grid, dynamics, cost
        self.lo, self.hi, self.ref = lo[:, None], hi[:, None], ref
        self.pen = np.ascontiguousarray(pen.ravel())
        self.any_pen = bool(np.any(self.pen != 0))
        self.dt, self.M = dt, substeps
        self.gamma = math.exp(-kappa * dt)
        self.w = path_weights(kappa, dt, substeps)
        per = np.asarray(grid.periodic, dtype=bool)
        self.blo = np.where(per, -np.inf, grid.lo)[:, None]
        self.bhi = np.where(per, np.inf, grid.hi)[:, None]
        self.X = grid.points().reshape(grid.ndim, -1)

    def inputs(self, x: Array, a: Array) -> Array:
        if self.ref is None:
            return a
        u: Array = np.clip(np.asarray(self.ref(x), dtype=float).reshape(a.shape) + a,
                           self.lo, self.hi)
        return u

    def _field(self, x: Array, a: Array) -> tuple[Array, Array]:
        u = self.inputs(x, a)
        return np.asarray(self.dynamics(x, u), dtype=float), u

    def run(self, a: Array, rows: NDArray[np.int64] | None = None,
            keep: bool = False) -> tuple[Array, Array, Array, list[Array]]:
        """``(b_run, b_pen, y, path)`` for the actions ``a`` ``(m, N)`` of the nodes ``rows``."""
        x = self.X if rows is None else self.X[:, rows]
        h = self.dt / self.M
        f, u = self._field(x, a)
        run = self.w[0] * np.asarray(self.cost(x, u), dtype=float)
        pen = self.w[0] * (self.pen if rows is None else self.pen[rows])
        path: list[Array] = []
        with np.errstate(invalid="ignore", over="ignore"):
            for m in range(1, self.M + 1):
                k1 = f
                k2 = self._field(x + 0.5 * h * k1, a)[0]
                k3 = self._field(x + 0.5 * h * k2, a)[0]
                k4 = self._field(x + h * k3, a)[0]
                x = np.clip(x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4), self.blo, self.bhi)
                if self.grid.any_periodic:
                    x = self.grid.wrap(x)
                if not np.all(np.isfinite(x)):
                    bad = int(np.sum(~np.all(np.isfinite(x), axis=0)))
                    raise InvalidInput(f"the paths of {bad} nodes are not finite after "
                                       f"{m} substeps: the dynamics are not finite there")
                f, u = self._field(x, a)
                run = run + self.w[m] * np.asarray(self.cost(x, u), dtype=float)
                if self.any_pen:
                    pen = pen + self.w[m] * interpolate_values(self.grid, self.pen, x)
                if keep:
                    path.append(x)
        return run, pen, x, path

    def q(self, a: Array, V: Array, rows: NDArray[np.int64] | None = None) -> Array:
        """The Q-values ``b(a) + gamma (I V)(y(a))``."""
        run, pen, y, _ = self.run(a, rows)
        result: Array = run + pen + self.gamma * interpolate_values(self.grid, V, y)
        return result


def _solve(T: sp.csr_matrix, gamma: float, b: Array, x0: Array | None, norm: float,
           solver: str, rtol: float) -> tuple[Array, float]:
    """``(I - gamma T) x = b`` (``T >= 0`` of unit ``norm``-norm): warm-started Neumann
    iteration with the bound ``gamma ||r|| / (1 - gamma) <= rtol ||x||``, or SuperLU."""
    nb = max(float(np.linalg.norm(b, ord=norm)), 1e-300)
    if solver == "direct":
        A = (sp.identity(T.shape[0], format="csc") - gamma * T.tocsc()).tocsc()
        x = np.asarray(spla.spsolve(A, b))
        return x, float(np.linalg.norm(A @ x - b, ord=norm)) / nb
    if solver not in ("auto", "iterative"):
        raise InvalidInput(f"`solver` must be 'auto', 'direct' or 'iterative', got {solver!r}")
    one_minus = -math.expm1(math.log(gamma))
    need = math.log(rtol * one_minus) / math.log(gamma)
    maxiter = 100 + 2 * math.ceil(need)
    x = b.copy() if x0 is None else x0.copy()
    bound = math.inf
    for _ in range(maxiter):
        nxt = b + gamma * (T @ x)
        bound = gamma * float(np.linalg.norm(nxt - x, ord=norm)) / one_minus
        x = nxt
        scale = max(float(np.linalg.norm(x, ord=norm)), 1e-300)
        if bound <= rtol * scale:
            return x, bound / scale
    raise SolverFailure(f"the semi-Lagrangian policy evaluation stopped at error bound "
                        f"{bound:.2e} after {maxiter} iterations (rtol = {rtol:g})")


def _speed_step(grid: Grid, dynamics: Dynamics, lo: Array, hi: Array,
                ref: Callable[[Array], Array] | None) -> float:
    """The CFL step of the fastest input: ``cfl_step`` of ``max |F(x_i, u)|`` over the box's
    corners (and ``clip(u0)``), a bound for inputs affine in ``u``."""
    X = grid.points().reshape(grid.ndim, -1)
    m = lo.size
    fmax = np.zeros((grid.ndim, X.shape[1]))
    us = [np.array(c, dtype=float) for c in itertools.product(*zip(lo, hi, strict=True))]
    for c in us:
        u = np.broadcast_to(c[:, None], (m, X.shape[1]))
        fmax = np.maximum(fmax, np.abs(np.asarray(dynamics(X, u), dtype=float)))
    if ref is not None:
        u = np.clip(np.asarray(ref(X), dtype=float).reshape(m, -1), lo[:, None], hi[:, None])
        fmax = np.maximum(fmax, np.abs(np.asarray(dynamics(X, u), dtype=float)))
    return cfl_step(grid, fmax)


def _golden(chain: _Chain, V: Array, a: Array, best_q: Array, k: int, left: Array,
            right: Array, tol: float) -> tuple[Array, Array]:
    """Golden-section search on input ``k`` of ``a`` in ``[left, right]`` (per node);
    returns the better of ``a`` and the bracket's best, with its Q-value."""
    r = (math.sqrt(5.0) - 1.0) / 2.0
    lft, rgt = left.copy(), right.copy()
    c = rgt - r * (rgt - lft)
    d = lft + r * (rgt - lft)
    ac, ad = a.copy(), a.copy()
    ac[k], ad[k] = c, d
    fc, fd = chain.q(ac, V), chain.q(ad, V)
    width = float(np.max(rgt - lft)) if rgt.size else 0.0
    its = max(0, math.ceil(math.log(max(tol, 1e-300) / max(width, 1e-300)) / math.log(r)))
    for _ in range(its):
        go_left = fc < fd  # the minimum is in [lft, d], else in [c, rgt]
        rgt = np.where(go_left, d, rgt)
        lft = np.where(go_left, lft, c)
        new = np.where(go_left, rgt - r * (rgt - lft), lft + r * (rgt - lft))
        an = a.copy()
        an[k] = new
        fn = chain.q(an, V)
        c, d, fc, fd = (np.where(go_left, new, d), np.where(go_left, c, new),
                        np.where(go_left, fn, fd), np.where(go_left, fc, fn))
    out = a.copy()
    q = best_q.copy()
    for pt, fp in ((c, fc), (d, fd)):
        better = fp < q
        out[k] = np.where(better, pt, out[k])
        q = np.where(better, fp, q)
    return out, q


def solve_hjb_sl(
    grid: Grid,
    *,
    dynamics: Dynamics,
    cost: Cost,
    kappa: float,
    u_lo: ArrayLike,
    u_hi: ArrayLike,
    sigma: ArrayLike | None = None,
    danger: ArrayLike | None = None,
    mode: str = "auto",
    cfl: float = DEFAULT_SL_CFL,
    dt: float | None = None,
    substeps: int | None = None,
    n_candidates: int = 11,
    refine_tol: float = 1e-3,
    policy_tol: float | None = None,
    max_iter: int = 50,
    solver: str = "auto",
    rtol: float = 1e-10,
    initial_action: ArrayLike | None = None,
    callback: Callable[[int, Array, Array], None] | None = None,
    evaluate_only: bool = False,
    compiled: Any = None,
    engine: str = "auto",
) -> SLSolution:
    """Policy iteration on the semi-Lagrangian chain of the discounted problem (module doc).

    Parameters
    ----------
    grid : Grid
    dynamics : callable
        ``F(x, u)``: ``(n, N), (m, N) -> (n, N)`` (called on flat batches of nodes).
    cost : callable
        ``C(x, u) -> (N,)``, ``>= 0``.
    kappa : float
        Discount rate, ``> 0``.
    u_lo, u_hi : array_like, shape (m,)
        The input box.
    sigma, danger : optional
        The penalty ``sigma 1_Xd`` (:func:`~densafe.hjb.solver.penalty_field`).
    mode : {"auto", "deviation", "constant"}
        ``"deviation"``: actions are deviations from ``cost.reference`` (a
        :class:`~densafe.problem.QuadraticCost` with a reference is required);
        ``"constant"``: actions are inputs. ``"auto"``: deviation where the cost has a
        reference.
    cfl : float
        ``dt = cfl * step``, ``step`` the CFL step of the fastest input (box corners).
    dt : float, optional
        The step (overrides ``cfl``).
    substeps : int, optional
        RK4 substeps per ``dt``; default ``ceil(dt / step)``.
    n_candidates : int
        Lattice actions per input axis (>= 3).
    refine_tol : float
        Final bracket of the golden-section search, fraction of the input range.
    policy_tol : float, optional
        Converged when no action would move by more than this fraction of the range
        (default ``2 * refine_tol``).
    max_iter : int
    solver : {"auto", "direct", "iterative"}
        Policy evaluation: the warm-started Neumann iteration (``"auto"``) or SuperLU.
    rtol : float
        Relative error bound of each evaluation.
    initial_action : array_like, shape (m, *grid.shape), optional
        Start (default 0: u0's own loop in deviation mode, ``clip(0)`` otherwise).
    callback : callable, optional
        ``callback(iteration, value, policy)`` after each evaluation.
    evaluate_only : bool
        Evaluate ``initial_action`` and return it, without improving it (``converged``
        then says whether the evaluation met ``rtol``); the chain and its dual are those
        of that policy.
    compiled : CompiledSystem, optional
        The system's compiled parts (``rhs``, ``nominal``, ``p``;
        :class:`~densafe.verify.CompiledSystem`). With them, a
        :class:`~densafe.problem.QuadraticCost` without a state cost whose reference is
        None or the compiled nominal, and ``rhs`` equal to ``dynamics`` (both checked on
        256 nodes, :func:`densafe.hjb.sl_kernel.why_not`), the paths and the whole
        improvement run in compiled kernels (:mod:`densafe.hjb.sl_kernel`; the same ``V``
        and policy to rounding, measured 1e-10 or closer in tests/test_sl_primal.py).
    engine : {"auto", "compiled", "numpy"}
        ``"auto"``: compiled where it can (else numpy, the reason in
        ``SLSolution.engine_note``); ``"compiled"``: raise where it cannot; ``"numpy"``:
        the vectorized numpy path.

    Returns
    -------
    SLSolution
        ``value`` is always the value of the returned ``policy`` (after ``max_iter``
        without convergence, the last evaluated one).
    """
    t_start = time.perf_counter()
    if not (isinstance(kappa, (int, float)) and math.isfinite(kappa) and kappa > 0):
        raise InvalidInput(f"`kappa` must be positive and finite, got {kappa!r}")
    lo, hi = as_input_box(u_lo, u_hi)
    if np.any(hi <= lo):
        raise InvalidInput("`u_hi` must exceed `u_lo` on every input")
    if mode not in MODES:
        raise InvalidInput(f"`mode` must be one of {MODES}, got {mode!r}")
    has_ref = isinstance(cost, QuadraticCost) and cost.reference is not None
    if mode == "deviation" and not has_ref:
        raise InvalidInput("`mode` = 'deviation' needs a QuadraticCost with a `reference`")
    deviation = has_ref if mode == "auto" else mode == "deviation"
    ref = cost.ref if deviation and isinstance(cost, QuadraticCost) else None
    if int(n_candidates) != n_candidates or n_candidates < 3:
        raise InvalidInput(f"`n_candidates` must be an integer >= 3, got {n_candidates!r}")
    if not 0 < refine_tol < 1:
        raise InvalidInput(f"`refine_tol` must lie in (0, 1), got {refine_tol!r}")
    ptol = 2 * refine_tol if policy_tol is None else float(policy_tol)
    if not ptol >= 0:
        raise InvalidInput(f"`policy_tol` must be non-negative, got {policy_tol!r}")
    if int(max_iter) != max_iter or max_iter < 1:
        raise InvalidInput(f"`max_iter` must be a positive integer, got {max_iter!r}")
    if not 0 < rtol < 1:
        raise InvalidInput(f"`rtol` must lie in (0, 1), got {rtol!r}")
    if not (math.isfinite(cfl) and cfl > 0):
        raise InvalidInput(f"`cfl` must be positive and finite, got {cfl!r}")
    if engine not in ENGINES:
        raise InvalidInput(f"`engine` must be one of {ENGINES}, got {engine!r}")
    if engine == "compiled" and compiled is None:
        raise InvalidInput("`engine` = 'compiled' needs `compiled` (the system's compiled parts)")
    pen = penalty_field(grid, sigma, danger)
    step = _speed_step(grid, dynamics, lo, hi, ref)
    if not math.isfinite(step):
        step = 1.0 / kappa
    if dt is None:
        dt = cfl * step
    if not (math.isfinite(dt) and dt > 0):
        raise InvalidInput(f"`dt` must be positive and finite, got {dt!r}")
    if substeps is None:
        substeps = max(1, math.ceil(dt / step * (1 - 1e-12)))
    if int(substeps) != substeps or substeps < 1:
        raise InvalidInput(f"`substeps` must be a positive integer, got {substeps!r}")
    chain = _Chain(grid, dynamics, cost, lo, hi, ref, pen, float(kappa), float(dt),
                   int(substeps))
    m, N = lo.size, grid.size
    X = chain.X
    fast: CompiledChain | None = None
    note = ""
    if engine != "numpy" and compiled is not None:
        fast, note = compiled_chain(grid, dynamics, cost, lo, hi, ref is not None, pen,
                                    chain.w, float(dt), chain.gamma, int(substeps), compiled)
        if fast is None and engine == "compiled":
            raise InvalidInput(f"`engine` = 'compiled' cannot run here: {note}")
    elif engine == "auto":
        note = "no compiled parts"
    runner: _Chain | CompiledChain = chain if fast is None else fast
    # the action's range per node
    if ref is not None:
        c0 = np.clip(np.asarray(ref(X), dtype=float).reshape(m, N), lo[:, None], hi[:, None])
        alo, ahi = lo[:, None] - c0, hi[:, None] - c0
    else:
        alo = np.broadcast_to(lo[:, None], (m, N)).copy()
        ahi = np.broadcast_to(hi[:, None], (m, N)).copy()
    span = (hi - lo)[:, None]
    if initial_action is None:
        a = np.zeros((m, N)) if ref is not None else np.clip(np.zeros((m, N)), alo, ahi)
    else:
        a0 = np.asarray(initial_action, dtype=float)
        if a0.shape != (m,) + grid.shape:
            raise InvalidInput(f"`initial_action` must have shape {(m,) + grid.shape}, "
                               f"got {a0.shape}")
        a = np.clip(a0.reshape(m, N), alo, ahi)
    tim = {"evaluation": 0.0, "improvement": 0.0}
    vmax: list[float] = []
    vchange: list[float] = []
    pchange: list[float] = []
    increase = 0.0
    V: Array | None = None
    converged, message, res = False, f"stopped at max_iter = {max_iter}", math.nan
    it = 0
    for it in range(1, int(max_iter) + 1):
        t0 = time.perf_counter()
        run, penv, y, _ = runner.run(a)
        P = interpolation_matrix(grid, y)
        Vn, res = _solve(P, chain.gamma, run + penv, V, np.inf, solver, rtol)
        tim["evaluation"] += time.perf_counter() - t0
        if V is not None:
            vchange.append(float(np.max(V - Vn)))
            increase = max(increase, float(np.max(Vn - V)))
        V = Vn
        vmax.append(float(V.max()))
        if callback is not None:
            callback(it, V.reshape(grid.shape), chain.inputs(X, a).reshape((m,) + grid.shape))
        if evaluate_only:
            converged = res <= rtol * (1 + 1e-9)
            message = "evaluation only (no improvement)" + (
                "" if converged else f"; the evaluation missed rtol ({res:.2e})")
            break
        t0 = time.perf_counter()
        q_cur = run + penv + chain.gamma * interpolate_values(grid, V, y)
        if fast is None:
            a_new = _improve(chain, V, a, q_cur, alo, ahi, span, n_candidates, refine_tol)
        else:
            a_new = fast.improve(V, a, q_cur, alo, ahi, span, n_candidates, refine_tol)
        tim["improvement"] += time.perf_counter() - t0
        change = float(np.max(np.abs(a_new - a) / span)) if N else 0.0
        pchange.append(change)
        if change <= ptol:
            converged = res <= rtol * (1 + 1e-9)
            message = (f"converged: no action moves by more than {ptol:g} of the range "
                       f"after {it} evaluations" if converged else
                       f"the policy is stable but the last evaluation missed rtol ({res:.2e})")
            break
        if it < max_iter:  # at max_iter keep the evaluated policy: V is its value
            a = a_new
    assert V is not None
    run, penv, y, path = runner.run(a, keep=True)
    P = interpolation_matrix(grid, y)
    tim["total"] = time.perf_counter() - t_start
    policy = chain.inputs(X, a).reshape((m,) + grid.shape)
    return SLSolution(grid=grid, value=V.reshape(grid.shape), policy=policy,
                      action=a.reshape((m,) + grid.shape),
                      mode="deviation" if ref is not None else "constant",
                      converged=converged, message=message, iterations=it, value_max=vmax,
                      value_change=vchange, policy_change=pchange, increase=increase,
                      linear_residual=res, dt=float(dt), gamma=chain.gamma,
                      substeps=int(substeps), timings=tim, running=run, penalty=penv, P=P,
                      path=path, weights=chain.w,
                      engine="numpy" if fast is None else "compiled", engine_note=note)


def _improve(chain: _Chain, V: Array, a: Array, q_cur: Array, alo: Array, ahi: Array,
             span: Array, n_candidates: int, refine_tol: float) -> Array:
    """One monotone improvement: lattice then golden section; a node moves only when its
    Q-value falls below the current action's (``q_cur``) by more than rounding."""
    m, N = a.shape
    best, q_best = a.copy(), q_cur.copy()
    frac = np.linspace(0.0, 1.0, n_candidates)
    lattice = [alo + frac[list(combo)][:, None] * (ahi - alo)
               for combo in itertools.product(range(n_candidates), repeat=m)]
    if chain.ref is not None:
        lattice.append(np.zeros_like(a))  # u0's own loop, exactly
    for cand in lattice:
        qc = chain.q(cand, V)
        better = qc < q_best
        best = np.where(better[None], cand, best)
        q_best = np.where(better, qc, q_best)
    cell = (ahi - alo) / (n_candidates - 1)
    for k in range(m):
        left = np.maximum(best[k] - cell[k], alo[k])
        right = np.minimum(best[k] + cell[k], ahi[k])
        best, q_best = _golden(chain, V, best, q_best, k, left, right,
                               refine_tol * float(span[k, 0]))
    eps = 1e-12 * (1.0 + np.abs(q_cur))
    take = q_best < q_cur - eps
    return np.where(take[None], best, a)
