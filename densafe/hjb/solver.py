"""Policy iteration for the discounted HJB equation with a danger penalty (eqs. 2, 16-20).

For a fixed policy ``u`` the upwind scheme gives one linear system (MATH.md)

.. math::

    (\\kappa I - A_u) V = C_u + \\sigma 1_{X_d},

a nonsingular M-matrix. Policy iteration alternates one solve of it with the exact
minimization of the upwind Hamiltonian (:mod:`densafe.hjb.improve`).

References
----------
R. A. Howard, *Dynamic Programming and Markov Processes*, MIT Press, 1960.
M. S. Santos and J. Rust, "Convergence properties of policy iteration", SIAM J. Control
Optim. 42 (2004).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from densafe.grid import Grid
from densafe.hjb.improve import improve_affine_quadratic, improve_by_search
from densafe.hjb.linsolve import LinearSolverSettings, StencilSystem, solve_linear
from densafe.hjb.operator import UpwindStencil, forward_backward_differences
from densafe.problem import ControlAffine, Cost, Dynamics, QuadraticCost, as_input_box

__all__ = ["HJBSettings", "HJBSolution", "solve_hjb", "evaluate_policy", "penalty_field"]

Array = NDArray[np.float64]


@dataclass(frozen=True)
class HJBSettings:
    """Settings of policy iteration.

    Parameters
    ----------
    max_iter : int
        Policy iterations at most.
    policy_tol : float
        Converged when, after an evaluation solved to full accuracy, no node's greedy
        input moves by more than ``policy_tol * (u_hi - u_lo)``: V is then the value of
        its own greedy policy, so neither changes any more.
    inexact : bool
        Solve early evaluations loosely (relative residual ``0.1 x`` the last relative
        value change, never looser than 1e-3); the last evaluation is always solved to
        ``linear.rtol``.
    n_candidates : int
        Inputs per axis of the lattice searched when the fast exact path does not apply.
    exact : bool or None
        Force (True) or forbid (False) the exact control-affine/quadratic minimization;
        None picks it when the dynamics are :class:`ControlAffine` and the cost
        :class:`QuadraticCost`.
    linear : LinearSolverSettings
    """

    max_iter: int = 50
    policy_tol: float = 1e-6
    inexact: bool = True
    n_candidates: int = 21
    exact: bool | None = None
    linear: LinearSolverSettings = field(default_factory=LinearSolverSettings)

    def __post_init__(self) -> None:
        if self.max_iter < 1:
            raise ValueError(f"`max_iter` must be at least 1, got {self.max_iter}")
        if not self.policy_tol >= 0:
            raise ValueError(f"`policy_tol` must be non-negative, got {self.policy_tol}")
        if self.n_candidates < 2:
            raise ValueError(f"`n_candidates` must be at least 2, got {self.n_candidates}")


@dataclass
class HJBSolution:
    """Result of :func:`solve_hjb`.

    Attributes
    ----------
    value : ndarray, shape grid.shape
    policy : ndarray, shape (m, *grid.shape)
    converged : bool
        The policy and the value stopped changing within the tolerances.
    message : str
    iterations : int
        Policy evaluations done.
    residual_history : list of float
        Relative residual of each linear solve.
    value_change, policy_change : list of float
        ``max |V_k - V_{k-1}|`` and ``max |u_{k+1} - u_k|`` per iteration.
    linear_iterations : list of int
        Krylov iterations of each solve.
    timings : dict
        Seconds spent in ``assembly``, ``linear``, ``improvement`` and ``total``.
    """

    grid: Grid
    value: Array
    policy: Array
    converged: bool
    message: str
    iterations: int
    residual_history: list[float]
    value_change: list[float]
    policy_change: list[float]
    linear_iterations: list[int]
    timings: dict[str, float]


def penalty_field(grid: Grid, sigma: ArrayLike | None, danger: ArrayLike | None) -> Array:
    """``sigma * 1_Xd`` on the grid, validated (eq. 16).

    ``sigma`` is a scalar or a field of shape ``grid.shape``, non-negative; ``danger`` a
    boolean mask of shape ``grid.shape``. With ``danger`` None, ``sigma`` applies everywhere.
    """
    if sigma is None:
        if danger is not None:
            _mask(grid, danger)
        return np.zeros(grid.shape)
    sig = np.asarray(sigma, dtype=float)
    if sig.ndim and sig.shape != grid.shape:
        raise ValueError(f"`sigma` must be a scalar or have shape {grid.shape}, got {sig.shape}")
    if not np.all(np.isfinite(sig)) or np.any(sig < 0):
        raise ValueError("`sigma` must be finite and non-negative")
    mask = np.ones(grid.shape, bool) if danger is None else _mask(grid, danger)
    return np.broadcast_to(sig, grid.shape) * mask


def _mask(grid: Grid, danger: ArrayLike) -> NDArray[np.bool_]:
    d = np.asarray(danger)
    if d.shape != grid.shape:
        raise ValueError(f"`danger` must be a boolean mask of shape {grid.shape}, got {d.shape}")
    if d.dtype != bool:
        raise ValueError(f"`danger` must be boolean, got dtype {d.dtype}")
    return d


def _check_kappa(kappa: float) -> float:
    k = float(kappa)
    if not np.isfinite(k) or k <= 0:
        raise ValueError(f"`kappa` must be positive and finite, got {kappa}")
    return k


def _eval_fields(
    grid: Grid, x: Array, dynamics: Dynamics, cost: Cost, u: Array
) -> tuple[Array, Array]:
    f = np.asarray(dynamics(x, u), dtype=float)
    if f.shape != x.shape:
        raise ValueError(
            f"`dynamics(x, u)` must return an array shaped like x {x.shape}, got {f.shape}"
        )
    if not np.all(np.isfinite(f)):
        bad = np.unravel_index(int(np.argmax(~np.isfinite(f).all(axis=0))), grid.shape)
        raise ValueError(f"`dynamics` returned a non-finite value at grid node {bad}")
    c = np.asarray(cost(x, u), dtype=float)
    if c.shape != grid.shape:
        raise ValueError(f"`cost(x, u)` must return an array of shape {grid.shape}, got {c.shape}")
    if not np.all(np.isfinite(c)):
        bad = np.unravel_index(int(np.argmax(~np.isfinite(c))), grid.shape)
        raise ValueError(f"`cost` returned a non-finite value at grid node {bad}")
    return f, c


class _Evaluator:
    """Policy evaluation on one grid, with the stencil pattern built once."""

    def __init__(self, grid: Grid, kappa: float, linear: LinearSolverSettings) -> None:
        self.grid = grid
        self.kappa = kappa
        self.linear = linear
        self.stencil = UpwindStencil(grid)

    def system(self, drift: Array) -> StencilSystem:
        return StencilSystem.from_drift(self.stencil, drift, self.kappa)

    def solve(
        self, drift: Array, rhs: Array, V0: Array | None, rtol: float | None = None
    ) -> tuple[Array, float, int, float, float]:
        t0 = time.perf_counter()
        sysm = self.system(drift)
        t1 = time.perf_counter()
        V, info = solve_linear(
            sysm, rhs.ravel(), x0=None if V0 is None else V0.ravel(), settings=self.linear,
            rtol=rtol,
        )
        t2 = time.perf_counter()
        return V.reshape(self.grid.shape), info.residual, info.iterations, t1 - t0, t2 - t1


def evaluate_policy(
    grid: Grid,
    dynamics: Dynamics,
    cost: Cost,
    kappa: float,
    policy: ArrayLike,
    *,
    sigma: ArrayLike | None = None,
    danger: ArrayLike | None = None,
    linear: LinearSolverSettings | None = None,
    initial_value: ArrayLike | None = None,
) -> Array:
    """Value of a fixed grid policy: solve ``(kappa I - A_u) V = C_u + sigma 1_Xd``.

    Parameters
    ----------
    policy : array_like, shape (m, *grid.shape)

    Returns
    -------
    ndarray, shape grid.shape
    """
    k = _check_kappa(kappa)
    u = np.asarray(policy, dtype=float)
    if u.ndim == grid.ndim:
        u = u[None]
    if u.shape[1:] != grid.shape:
        raise ValueError(f"`policy` must have shape (m, *{grid.shape}), got {u.shape}")
    pen = penalty_field(grid, sigma, danger)
    x = grid.points()
    f, c = _eval_fields(grid, x, dynamics, cost, u)
    ev = _Evaluator(grid, k, linear or LinearSolverSettings())
    V0 = None if initial_value is None else np.asarray(initial_value, dtype=float)
    V, *_ = ev.solve(f, c + pen, V0)
    return V


def solve_hjb(
    grid: Grid,
    *,
    dynamics: Dynamics,
    cost: Cost,
    kappa: float,
    u_lo: ArrayLike,
    u_hi: ArrayLike,
    sigma: ArrayLike | None = None,
    danger: ArrayLike | None = None,
    initial_value: ArrayLike | None = None,
    initial_policy: ArrayLike | None = None,
    settings: HJBSettings | None = None,
    callback: Callable[[int, Array, Array], None] | None = None,
) -> HJBSolution:
    """Solve ``min_u {grad V . F + C + sigma 1_Xd} = kappa V`` on a grid by policy iteration.

    Parameters
    ----------
    grid : Grid
    dynamics : callable
        ``F(x, u)``: ``(n, *grid.shape), (m, *grid.shape) -> (n, *grid.shape)``. A
        :class:`~densafe.problem.ControlAffine` enables the exact improvement step.
    cost : callable
        ``C(x, u) -> grid.shape``. A :class:`~densafe.problem.QuadraticCost` enables the
        exact improvement step.
    kappa : float
        Discount rate, ``> 0``.
    u_lo, u_hi : array_like, shape (m,)
        The input box.
    sigma : float or array_like, shape grid.shape, optional
        Multiplier of the danger penalty (eq. 16), ``>= 0``.
    danger : array_like of bool, shape grid.shape, optional
        The danger set ``X_d`` on the nodes.
    initial_value, initial_policy : array_like, optional
        Warm start: ``V`` (grid.shape) and ``u`` ((m, *grid.shape)). Without a policy the
        first one minimizes the Hamiltonian with ``V = initial_value`` (or ``V = 0``).
    settings : HJBSettings, optional
    callback : callable, optional
        ``callback(iteration, value, policy)`` after each evaluation.

    Returns
    -------
    HJBSolution

    Examples
    --------
    >>> import numpy as np
    >>> from densafe import Grid, ControlAffine, QuadraticCost, solve_hjb
    >>> grid = Grid([-1.0], [1.0], (41,))
    >>> sol = solve_hjb(grid, dynamics=ControlAffine.linear([[-1.0]], [[1.0]]),
    ...                 cost=QuadraticCost.lqr([[1.0]], [[1.0]]), kappa=0.5,
    ...                 u_lo=[-2.0], u_hi=[2.0])
    >>> sol.converged
    True
    """
    t_start = time.perf_counter()
    if not isinstance(grid, Grid):
        raise ValueError(f"`grid` must be a densafe.Grid, got {type(grid).__name__}")
    st = settings or HJBSettings()
    k = _check_kappa(kappa)
    lo, hi = as_input_box(u_lo, u_hi)
    m = lo.size
    if not callable(dynamics):
        raise ValueError("`dynamics` must be callable as F(x, u)")
    if not callable(cost):
        raise ValueError("`cost` must be callable as C(x, u)")
    pen = penalty_field(grid, sigma, danger)
    x = grid.points()
    V = None if initial_value is None else np.asarray(initial_value, dtype=float)
    if V is not None and (V.shape != grid.shape or not np.all(np.isfinite(V))):
        raise ValueError(f"`initial_value` must be finite with shape {grid.shape}")
    exact = st.exact
    structured = isinstance(dynamics, ControlAffine) and isinstance(cost, QuadraticCost)
    if exact is None:
        exact = structured
    elif exact and not structured:
        raise ValueError("`settings.exact=True` needs ControlAffine dynamics and a QuadraticCost")
    if structured and isinstance(cost, QuadraticCost) and cost.n_inputs != m:
        raise ValueError(f"`cost.R` is {cost.n_inputs}x{cost.n_inputs} but the box has {m} inputs")
    candidates = _lattice(lo, hi, st.n_candidates)
    # validate the callables' shapes and values once, before any minimization or solve
    probe = np.broadcast_to(np.clip(0.0, lo, hi).reshape((m,) + (1,) * grid.ndim),
                            (m,) + grid.shape)
    _eval_fields(grid, x, dynamics, cost, np.ascontiguousarray(probe))

    def improve(Vf: Array, current: Array | None) -> Array:
        Dp, Dm = forward_backward_differences(grid, Vf)
        if exact:
            assert isinstance(dynamics, ControlAffine) and isinstance(cost, QuadraticCost)
            return improve_affine_quadratic(x, dynamics, cost, Dp, Dm, lo, hi, current)
        return improve_by_search(x, dynamics, cost, Dp, Dm, candidates, current)

    t_imp = 0.0
    if initial_policy is not None:
        u = np.asarray(initial_policy, dtype=float)
        if u.ndim == grid.ndim:
            u = u[None]
        if u.shape != (m,) + grid.shape:
            raise ValueError(f"`initial_policy` must have shape {(m,) + grid.shape}, got {u.shape}")
        u = np.clip(u, lo.reshape((m,) + (1,) * grid.ndim), hi.reshape((m,) + (1,) * grid.ndim))
    else:
        t0 = time.perf_counter()
        u = improve(np.zeros(grid.shape) if V is None else V, None)
        t_imp += time.perf_counter() - t0
    f, c = _eval_fields(grid, x, dynamics, cost, u)

    ev = _Evaluator(grid, k, st.linear)
    span = np.maximum(hi - lo, 1e-300).reshape((m,) + (1,) * grid.ndim)
    res_hist: list[float] = []
    lin_its: list[int] = []
    dV_hist: list[float] = []
    du_hist: list[float] = []
    t_asm = t_lin = 0.0
    converged = False
    rel_change = 1.0
    it = 0
    message = f"policy iteration stopped at max_iter={st.max_iter} before converging"
    while it < st.max_iter:
        it += 1
        rtol = st.linear.rtol
        if st.inexact:
            rtol = max(rtol, min(1e-3, 0.1 * rel_change))
        V_new, res, lits, ta, tl = ev.solve(f, c + pen, V, rtol)
        t_asm += ta
        t_lin += tl
        res_hist.append(res)
        lin_its.append(lits)
        scale = max(1.0, float(np.max(np.abs(V_new))))
        dV = float(np.max(np.abs(V_new - V))) if V is not None else float("inf")
        dV_hist.append(dV)
        rel_change = dV / scale if np.isfinite(dV) else 1.0
        V = V_new
        if callback is not None:
            callback(it, V, u)
        t0 = time.perf_counter()
        u_new = improve(V, u)
        t_imp += time.perf_counter() - t0
        du = float(np.max(np.abs(u_new - u) / span))
        du_hist.append(du)
        if du <= st.policy_tol and rtol <= st.linear.rtol:
            # the greedy policy of V is the policy V was computed for: a fixed point
            converged = True
            message = (
                f"policy iteration converged in {it} evaluations "
                f"(last value change {dV:.3g}, policy change {du:.3g} of the input range)"
            )
            break
        if du <= st.policy_tol:
            rel_change = 0.0  # policy settled: the next evaluation is solved to full accuracy
        u = u_new
        f, c = _eval_fields(grid, x, dynamics, cost, u)
    assert V is not None
    total = time.perf_counter() - t_start
    return HJBSolution(
        grid=grid,
        value=V,
        policy=u,
        converged=converged,
        message=message,
        iterations=it,
        residual_history=res_hist,
        value_change=dV_hist,
        policy_change=du_hist,
        linear_iterations=lin_its,
        timings={"assembly": t_asm, "linear": t_lin, "improvement": t_imp, "total": total},
    )


def _lattice(lo: Array, hi: Array, n: int) -> Array:
    axes = [np.linspace(lo[j], hi[j], n) if hi[j] > lo[j] else np.array([lo[j]])
            for j in range(lo.size)]
    mesh = np.meshgrid(*axes, indexing="ij")
    return np.stack([g.ravel() for g in mesh], axis=1)
