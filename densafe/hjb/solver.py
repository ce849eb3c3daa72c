"""Policy iteration for the discounted HJB equation with a danger penalty (eqs. 2, 16-20).

For a fixed policy ``u`` the upwind scheme gives one linear system (MATH.md)

.. math::

    (\\kappa I - A_u) V = C_u + \\sigma 1_{X_d},

a nonsingular M-matrix. Policy iteration alternates one solve of it with the
minimization of the upwind Hamiltonian (:mod:`densafe.hjb.improve`): exact where the
dynamics are affine and the cost quadratic in the input (typed, or detected by probing
plain callables), else a lattice search refined by golden-section search.

Memory budget
-------------
Bytes per grid node (``N`` nodes, ``n`` state axes, ``m`` inputs; float64 unless said),
what :func:`solve_hjb` holds while a linear solve runs, which is the peak phase:

=====================  ============  ================================================
array                  B/node        notes
=====================  ============  ================================================
``pen``                8             ``sigma 1_Xd`` (:func:`penalty_field`)
``rhs``                8             ``C_u + sigma 1_Xd``, one buffer refilled per policy
``V``                  8             the previous value (warm start)
``u``                  ``8 m``       the present policy
exact model            ``~8 m``      :class:`~densafe.hjb.improve.CompactModel`: each
                                     coefficient only along the axes it varies on (Segway:
                                     ``g`` full, ``a`` without ``s``, ``G`` theta only,
                                     ``R`` one number); ``c_0`` is not kept
system                 ``8 n + 32``  :class:`~densafe.hjb.compact.UpwindSystem`: signed
                                     couplings ``H`` (``8 n``), diagonal, ILU(0) pivots,
                                     two sweep vectors
Krylov vectors         56            BiCGSTAB's ``x, r, rhat, p, v, t`` and the
                                     transformed right-hand side
=====================  ============  ================================================

In all ``24 + 16 m + 8 n + 88`` B/node [Segway, n = 4, m = 1: 176; measured by
tracemalloc 170 at 148k nodes, ``tests/test_scaling_memory.py``], plus reflected copies
of ``b`` and ``V`` while a solve starts. Never alive together with the linear solver: the
drift ``F(x, u)`` (``8 n``, dropped once the system is built from it), the set-up of the
exact model (its full-grid fields ``8 (n + nm + m + m^2)``, compacted at once), ``u_new``
(``8 m``) in the improvement, which takes the differences of ``V`` node by node in one
compiled loop (:func:`~densafe.hjb.improve.improve_compact`). Typed callables
(:class:`~densafe.problem.ControlAffine`, :class:`~densafe.problem.QuadraticCost`) are
evaluated in slabs of about 16k nodes along the first axis, so neither the node
coordinates nor the callables' temporaries ever exist for the whole grid; plain callables
are promised the grid's shape and get it whole (their temporaries then add to the peak).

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
from typing import Any

import numba
import numpy as np
from numpy.typing import ArrayLike, NDArray

from densafe._validate import policy_array, positive
from densafe.errors import InvalidArgumentType, InvalidInput, SolverFailure
from densafe.grid import Grid
from densafe.hjb.compact import UpwindSystem
from densafe.hjb.improve import (
    AffineQuadraticModel,
    CompactModel,
    GridWalk,
    hamiltonian_from_value,
    improve_compact,
    input_lattice,
    probe_affine_quadratic,
    refine_inputs,
    search_inputs,
)
from densafe.hjb.linsolve import (
    LinearSolveInfo,
    LinearSolverSettings,
    StencilSystem,
    solve_linear,
)
from densafe.hjb.operator import UpwindStencil
from densafe.problem import ControlAffine, Cost, Dynamics, QuadraticCost, as_input_box
from densafe.signals import check_interrupt

__all__ = [
    "HJBSettings",
    "HJBSolution",
    "PolicyEvaluationError",
    "evaluate_policy",
    "penalty_field",
    "solve_hjb",
]

Array = NDArray[np.float64]


IMPROVEMENTS = ("auto", "exact", "search")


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
        its own greedy policy, so neither changes any more. With the search path the
        greedy input is only resolved to the refinement tolerance, so the test uses
        ``max(policy_tol, 2 * refine_tol)`` there (``policy_tol`` alone without refinement).
    inexact : bool
        Solve early evaluations loosely (relative residual ``0.1 x`` the last relative
        value change, never looser than 1e-3); the last evaluation is always solved to
        ``linear.rtol``.
    n_candidates : int
        Inputs per axis of the lattice searched when the exact step does not apply.
    linear : LinearSolverSettings
    improvement : {"auto", "exact", "search"}
        How the upwind Hamiltonian is minimized (:mod:`densafe.hjb.improve`).
        ``"exact"``: the exact affine-quadratic step, from :class:`ControlAffine` dynamics
        with a :class:`QuadraticCost` (``"typed-exact"``) or, for any other callables,
        from the form recovered by probing them once on the grid nodes
        (:func:`~densafe.hjb.improve.probe_affine_quadratic`, ``"probed-exact"``); a
        failed probe raises ValueError. ``"search"``: the input lattice, then refinement.
        ``"auto"`` (default): ``"exact"`` where it applies, else ``"search"``.
    refine : bool
        Refine the best lattice input by golden-section search per input axis within the
        neighbouring lattice cells (``"search"`` path only).
    refine_tol : float or None
        Final bracket width of the refinement, as a fraction of ``u_hi - u_lo`` per axis.
        None (default) ties it to the grid: ``0.01 * min_k spacing_k / (hi_k - lo_k)``, a
        hundredth of the finest relative grid spacing, so the input error adds at most a
        percent of an ``O(h)`` step to ``H`` where ``H`` is Lipschitz in ``u``.
    probe_rtol : float
        Tolerance of the probe's affine/quadratic identities, relative to the values' scale.
    probe_samples : int
        Random inputs per node with which the probe checks the identities.
    multilevel : bool
        Nested iteration for a cold start (no ``initial_value`` or ``initial_policy``) on a
        grid of at least ``multilevel_min_nodes`` nodes: solve the same problem on the grid
        with every axis coarsened by two (recursively), and start the fine policy
        iteration from the interpolated coarse value and policy. Policy iteration converges
        to the same fixed point from any start, so only the work changes: the fine grid
        needs a few evaluations instead of the 15-20 of a cold start.
    multilevel_min_nodes : int
        Smallest grid that is solved by coarsening first.
    """

    max_iter: int = 50
    policy_tol: float = 1e-6
    inexact: bool = True
    n_candidates: int = 21
    linear: LinearSolverSettings = field(default_factory=LinearSolverSettings)
    improvement: str = "auto"
    refine: bool = True
    refine_tol: float | None = None
    probe_rtol: float = 1e-8
    probe_samples: int = 4
    multilevel: bool = True
    multilevel_min_nodes: int = 100_000

    def __post_init__(self) -> None:
        if self.max_iter < 1:
            raise InvalidInput(f"`max_iter` must be at least 1, got {self.max_iter}")
        if not self.policy_tol >= 0:
            raise InvalidInput(f"`policy_tol` must be non-negative, got {self.policy_tol}")
        if self.n_candidates < 2:
            raise InvalidInput(f"`n_candidates` must be at least 2, got {self.n_candidates}")
        if self.improvement not in IMPROVEMENTS:
            raise InvalidInput(
                f"`improvement` must be one of {IMPROVEMENTS}, got {self.improvement!r}"
            )
        if self.refine_tol is not None and not 0 < self.refine_tol < 1:
            raise InvalidInput(f"`refine_tol` must lie in (0, 1) or be None, got {self.refine_tol}")
        if not 0 < self.probe_rtol < 1:
            raise InvalidInput(f"`probe_rtol` must lie in (0, 1), got {self.probe_rtol}")
        if self.probe_samples < 1:
            raise InvalidInput(f"`probe_samples` must be at least 1, got {self.probe_samples}")
        if not isinstance(self.linear, LinearSolverSettings):
            raise InvalidArgumentType(
                f"`linear` must be a LinearSolverSettings, got {type(self.linear).__name__}"
            )


@dataclass
class HJBSolution:
    """Result of :func:`solve_hjb`.

    Attributes
    ----------
    value : ndarray, shape grid.shape
    policy : ndarray, shape (m, *grid.shape)
    converged : bool
        The policy and the value stopped changing within the tolerances AND the last
        linear solve met ``settings.linear.rtol`` (never True otherwise).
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
    linear_converged : bool
        The last evaluation was solved to the full tolerance ``settings.linear.rtol``.
    linear_residual : float
        Its true relative residual ``||b - M V|| / ||b||``.
    improvement : str
        The improvement path that ran: ``"typed-exact"``, ``"probed-exact"``,
        ``"search"`` (lattice and refinement) or ``"lattice"`` (no refinement).
    improvement_detail : str
        Why that path: the probe's verdict, the lattice and the refinement tolerance.
    levels : list of dict
        The coarse solves of a multilevel cold start (``shape``, ``iterations``,
        ``seconds``), coarsest first; empty without one. Their time is in
        ``timings["coarse"]`` and ``timings["total"]``; ``iterations`` counts the fine
        grid's evaluations only.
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
    linear_converged: bool = False
    linear_residual: float = float("nan")
    improvement: str = ""
    improvement_detail: str = ""
    levels: list[dict[str, Any]] = field(default_factory=list)


class PolicyEvaluationError(SolverFailure):
    """:func:`evaluate_policy` could not solve its linear system to the tolerance.

    Attributes
    ----------
    value : ndarray, shape grid.shape
        The unconverged iterate (do not use it as the policy's value).
    info : LinearSolveInfo
        What the solve did (method, iterations, residual).
    rtol : float
        The tolerance it missed.
    """

    def __init__(self, value: Array, info: LinearSolveInfo, rtol: float) -> None:
        self.value = value
        self.info = info
        self.rtol = rtol
        super().__init__(
            f"evaluate_policy: the linear solve ({info.method}) missed its tolerance: "
            f"relative residual {info.residual:.3e} > rtol {rtol:.1e} after "
            f"{info.iterations} iterations; raise `linear.maxiter` or use method='direct'"
        )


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
        raise InvalidInput(f"`sigma` must be a scalar or have shape {grid.shape}, got {sig.shape}")
    if not np.all(np.isfinite(sig)) or np.any(sig < 0):
        raise InvalidInput("`sigma` must be finite and non-negative")
    mask = np.ones(grid.shape, bool) if danger is None else _mask(grid, danger)
    result: Array = np.broadcast_to(sig, grid.shape) * mask
    return result


def _mask(grid: Grid, danger: ArrayLike) -> NDArray[np.bool_]:
    d = np.asarray(danger)
    if d.shape != grid.shape:
        raise InvalidInput(f"`danger` must be a boolean mask of shape {grid.shape}, got {d.shape}")
    if d.dtype != bool:
        raise InvalidInput(f"`danger` must be boolean, got dtype {d.dtype}")
    return d


def _check_kappa(kappa: float) -> float:
    return positive("kappa", kappa)


def _eval_fields(
    x: Array, dynamics: Dynamics, cost: Cost, u: Array, start: int = 0
) -> tuple[Array, Array]:
    """``F(x, u)`` and ``C(x, u)`` on a batch of nodes, checked; ``start`` is the batch's
    first index along axis 0 (for the node named in an error)."""
    batch = x.shape[1:]

    def node(flat: int) -> tuple[int, ...]:
        idx = np.unravel_index(flat, batch)
        return (int(idx[0]) + start,) + tuple(int(i) for i in idx[1:])

    f = np.asarray(dynamics(x, u), dtype=float)
    if f.shape != x.shape:
        raise InvalidInput(
            f"`dynamics(x, u)` must return an array shaped like x {x.shape}, got {f.shape}"
        )
    if not np.all(np.isfinite(f)):
        bad = node(int(np.argmax(~np.isfinite(f).all(axis=0))))
        raise InvalidInput(f"`dynamics` returned a non-finite value at grid node {bad}")
    c = np.asarray(cost(x, u), dtype=float)
    if c.shape != batch:
        raise InvalidInput(f"`cost(x, u)` must return an array of shape {batch}, got {c.shape}")
    if not np.all(np.isfinite(c)):
        bad = node(int(np.argmax(~np.isfinite(c))))
        raise InvalidInput(f"`cost` returned a non-finite value at grid node {bad}")
    return f, c


_SLAB_NODES = 1 << 14  # nodes per batch when typed callables are evaluated in slabs


def _pointwise(dynamics: Dynamics, cost: Cost) -> bool:
    """Typed dynamics and cost take any batch of nodes ``(n, *b)``; plain callables are
    promised the grid's shape, so they get the whole grid at once."""
    return isinstance(dynamics, ControlAffine) and isinstance(cost, QuadraticCost)


def _slabs(grid: Grid, pointwise: bool) -> list[slice]:
    """Slices of axis 0 holding about :data:`_SLAB_NODES` nodes each (one slice, the whole
    grid, for callables that are not pointwise)."""
    n0 = grid.shape[0]
    if not pointwise:
        return [slice(0, n0)]
    step = max(1, _SLAB_NODES // max(1, grid.size // n0))
    return [slice(i, min(i + step, n0)) for i in range(0, n0, step)]


def _closed_loop(
    grid: Grid, dynamics: Dynamics, cost: Cost, u: Array, pen: Array, rhs: Array,
    known: tuple[NDArray[np.bool_], Array] | None = None,
) -> Array:
    """Drift ``F(x, u)`` (returned, ``(n, *grid.shape)``) and ``C(x, u) + sigma 1_Xd``
    (written into ``rhs``). Typed callables run slab by slab, so their temporaries and the
    node coordinates never take more than a slab's memory. At the ``known`` nodes
    (``(mask, kappa * V there)``) the drift is 0 and the right-hand side ``kappa V``:
    their rows read ``kappa V = kappa V_known``."""
    f = np.empty((grid.ndim,) + grid.shape)
    for sl in _slabs(grid, _pointwise(dynamics, cost)):
        fs, cs = _eval_fields(grid.points(sl), dynamics, cost,
                              np.ascontiguousarray(u[:, sl]), sl.start)
        f[:, sl] = fs
        np.add(cs, pen[sl], out=rhs[sl])
    if known is not None:
        f[:, known[0]] = 0.0
        rhs[known[0]] = known[1]
    return f


def _check_known(grid: Grid, known: ArrayLike | None, known_policy: ArrayLike | None,
                 lo: Array, hi: Array, known_value: ArrayLike | None = None,
                 ) -> tuple[NDArray[np.bool_], Array, Array] | None:
    """``(mask, policy, value)`` of :func:`solve_hjb`'s known region at its nodes, checked
    (None without one)."""
    if known is None:
        for name, arg in (("known_policy", known_policy), ("known_value", known_value)):
            if arg is not None:
                raise InvalidInput(f"`{name}` needs `known`, the mask of its nodes")
        return None
    mask = np.asarray(known)
    if mask.shape != grid.shape or mask.dtype != bool:
        raise InvalidInput(f"`known` must be a boolean mask of shape {grid.shape}, got "
                           f"{mask.dtype} {mask.shape}")
    if known_policy is None:
        raise InvalidInput("`known` needs `known_policy`, the policy at its nodes")
    pol = policy_array("known_policy", known_policy, grid.shape, lo.size)
    vals = pol[:, mask]
    if not np.all(np.isfinite(vals)):
        raise InvalidInput("`known_policy` must be finite at the `known` nodes")
    if np.any(vals < lo[:, None]) or np.any(vals > hi[:, None]):
        raise InvalidInput("`known_policy` must lie in the input box [u_lo, u_hi] at the "
                           "`known` nodes")
    if known_value is None:
        value = np.zeros(int(mask.sum()))
    else:
        kv = np.asarray(known_value, dtype=float)
        if kv.shape != grid.shape:
            raise InvalidInput(f"`known_value` must have shape {grid.shape}, got {kv.shape}")
        value = np.ascontiguousarray(kv[mask])
        if not np.all(np.isfinite(value)) or np.any(value < 0):
            raise InvalidInput("`known_value` must be finite and >= 0 at the `known` nodes")
    return mask, np.ascontiguousarray(vals), value


def _typed_model(grid: Grid, dynamics: ControlAffine, cost: QuadraticCost, lo: Array,
                 hi: Array) -> CompactModel:
    """The compact exact model of typed callables, built slab by slab: the full-grid
    coefficients ``a, G, g, R`` (``8 (n + nm + m + m^2)`` B/node) exist once, never the
    constant term ``c_0`` (the step does not need it), the coordinates or the callables'
    temporaries."""
    n, N = grid.ndim, grid.size
    m = lo.size
    a = np.empty((n,) + grid.shape)
    G = np.empty((n * m,) + grid.shape)
    g = np.empty((m,) + grid.shape)
    R = np.empty((m * m,) + grid.shape)
    origin = None
    for sl in _slabs(grid, True):
        mod = AffineQuadraticModel.from_typed(grid.points(sl), dynamics, cost, lo, hi)
        b = mod.shape
        a[:, sl] = mod.a.reshape((n,) + b)
        G[:, sl] = mod.G.reshape((n * m,) + b)
        g[:, sl] = mod.g.reshape((m,) + b)
        R[:, sl] = mod.R.reshape((m * m,) + b)
        origin = mod.origin
    assert origin is not None
    return CompactModel.of_fields(origin, a.reshape(n, N), G.reshape(n * m, N),
                                  g.reshape(m, N), R.reshape(m * m, N), grid.shape)


class _Evaluator:
    """Policy evaluation on one grid, with the stencil pattern built once."""

    def __init__(self, grid: Grid, kappa: float, linear: LinearSolverSettings) -> None:
        self.grid = grid
        self.kappa = kappa
        self.linear = linear
        self.stencil = UpwindStencil(grid)

    def system(self, drift: Array) -> StencilSystem:
        return UpwindSystem(self.stencil, drift, self.kappa, self.linear.ordering)

    def assemble(self, drift: Array) -> tuple[StencilSystem, float]:
        """The system of ``drift`` and the seconds it took (the caller may drop ``drift``)."""
        t0 = time.perf_counter()
        sysm = self.system(drift)
        return sysm, time.perf_counter() - t0

    def solve_system(
        self, sysm: StencilSystem, rhs: Array, V0: Array | None, rtol: float | None = None
    ) -> tuple[Array, LinearSolveInfo, float]:
        """``V, info, solve seconds``; solver errors propagate."""
        t0 = time.perf_counter()
        V, info = solve_linear(
            sysm, rhs.reshape(-1), x0=None if V0 is None else V0.reshape(-1),
            settings=self.linear, rtol=rtol,
        )
        return V.reshape(self.grid.shape), info, time.perf_counter() - t0

    def solve(
        self, drift: Array, rhs: Array, V0: Array | None, rtol: float | None = None
    ) -> tuple[Array, LinearSolveInfo, float, float]:
        """``V, info, assembly seconds, solve seconds``; solver errors propagate."""
        sysm, ta = self.assemble(drift)
        V, info, tl = self.solve_system(sysm, rhs, V0, rtol)
        return V, info, ta, tl


@numba.njit(cache=True)
def _max_abs(a):  # type: ignore[no-untyped-def]
    """``max |a|`` over a flat array, with no temporary (0 for an empty one)."""
    best = 0.0
    for i in range(a.size):
        v = abs(a[i])
        if v > best:
            best = v
    return best


@numba.njit(cache=True)
def _max_abs_diff(a, b):  # type: ignore[no-untyped-def]
    """``max |a - b|`` over flat arrays of equal size, with no temporary."""
    best = 0.0
    for i in range(a.size):
        v = abs(a[i] - b[i])
        if v > best:
            best = v
    return best


@numba.njit(cache=True)
def _max_scaled_change(a, b, span):  # type: ignore[no-untyped-def]
    """``max_{j,i} |a[j, i] - b[j, i]| / span[j]`` for ``(m, N)`` arrays, no temporary."""
    best = 0.0
    for j in range(a.shape[0]):
        for i in range(a.shape[1]):
            v = abs(a[j, i] - b[j, i]) / span[j]
            if v > best:
                best = v
    return best


def _flat(a: Array, rows: int | None = None) -> Array:
    a = np.ascontiguousarray(a, dtype=float)
    return a.reshape(-1) if rows is None else a.reshape(rows, -1)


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

    The solve must reach ``linear.rtol``: a value is returned only then. A solve that
    stops short (``linear.maxiter`` reached) raises :class:`PolicyEvaluationError`, which
    carries the unconverged iterate and the solver's :class:`LinearSolveInfo`; a diverging
    solve raises the linear solver's own error.

    Parameters
    ----------
    policy : array_like, shape (m, *grid.shape)

    Returns
    -------
    ndarray, shape grid.shape

    Raises
    ------
    PolicyEvaluationError
        When the linear solve missed its tolerance.
    """
    k = _check_kappa(kappa)
    u = np.asarray(policy, dtype=float)
    if u.ndim == grid.ndim:
        u = u[None]
    if u.shape[1:] != grid.shape:
        raise InvalidInput(f"`policy` must have shape (m, *{grid.shape}), got {u.shape}")
    lin = linear or LinearSolverSettings()
    pen = penalty_field(grid, sigma, danger)
    V0 = None if initial_value is None else np.asarray(initial_value, dtype=float)
    if V0 is not None and V0.shape != grid.shape:
        raise InvalidInput(f"`initial_value` must have shape {grid.shape}, got {V0.shape}")
    rhs = np.empty(grid.shape)
    f = _closed_loop(grid, dynamics, cost, u, pen, rhs)
    del pen
    ev = _Evaluator(grid, k, lin)
    sysm, _ = ev.assemble(f)
    del f
    V, info, _ = ev.solve_system(sysm, rhs, V0)
    if not (info.converged and np.all(np.isfinite(V))):
        raise PolicyEvaluationError(V, info, lin.rtol)
    return V


class _Improver:
    """One improvement strategy, chosen once per solve: ``improve(V, current) -> u``."""

    name: str
    detail: str
    resolution: float  # the policy change, relative to the input range, it cannot resolve

    def improve(self, V: Array, current: Array | None) -> Array:
        raise NotImplementedError


class _ExactImprover(_Improver):
    """The exact affine-quadratic step, fused with the differences of V (compact model)."""

    def __init__(self, grid: Grid, model: AffineQuadraticModel | CompactModel, lo: Array,
                 hi: Array, name: str, detail: str) -> None:
        # the full model is dropped by the caller
        self.model = model if isinstance(model, CompactModel) else CompactModel.of(model)
        self.walk = GridWalk.of(grid)
        self.lo, self.hi = lo, hi
        self.name, self.detail, self.resolution = name, detail, 0.0

    def improve(self, V: Array, current: Array | None) -> Array:
        return improve_compact(self.model, V, self.walk, self.lo, self.hi, current)


class _SearchImprover(_Improver):
    """Lattice search, then golden-section refinement, on ``H`` from V (compiled loop)."""

    def __init__(self, grid: Grid, dynamics: Dynamics, cost: Cost, lo: Array, hi: Array,
                 n_candidates: int, refine_tol: float | None, detail: str) -> None:
        self.grid, self.dynamics, self.cost, self.lo, self.hi = grid, dynamics, cost, lo, hi
        self.walk = GridWalk.of(grid)
        self.candidates = input_lattice(lo, hi, n_candidates)
        span = hi - lo
        self.step = span / (n_candidates - 1)
        self.tol = None if refine_tol is None else refine_tol * span
        self.name = "lattice" if refine_tol is None else "search"
        self.resolution = 0.0 if refine_tol is None else 2.0 * refine_tol
        lat = f"lattice of {n_candidates} inputs per axis"
        self.detail = detail + (
            f"; {lat}" if refine_tol is None
            else f"; {lat}, golden-section refinement to {refine_tol:.2g} of the input range"
        )

    def improve(self, V: Array, current: Array | None) -> Array:
        x = self.grid.points()
        H = hamiltonian_from_value(x, self.dynamics, self.cost, V, self.walk)
        u = search_inputs(H, self.grid.shape, self.candidates, current)
        if self.tol is None:
            return u
        m = self.lo.size
        return refine_inputs(H, u, self.lo, self.hi, self.step, self.tol, 1 if m == 1 else 2)


class _KnownImprover(_Improver):
    """Another improver, with the policy of the known nodes pinned to its given value."""

    def __init__(self, inner: _Improver, mask: NDArray[np.bool_], values: Array) -> None:
        self.inner, self.mask, self.values = inner, mask, values
        self.name, self.detail = inner.name, inner.detail
        self.resolution = inner.resolution

    def pin(self, u: Array) -> Array:
        u[:, self.mask] = self.values
        return u

    def improve(self, V: Array, current: Array | None) -> Array:
        return self.pin(self.inner.improve(V, current))


def _choose_improver(
    grid: Grid, dynamics: Dynamics, cost: Cost, lo: Array, hi: Array, st: HJBSettings
) -> _Improver:
    m = lo.size
    typed = isinstance(dynamics, ControlAffine) and isinstance(cost, QuadraticCost)
    if isinstance(cost, QuadraticCost) and cost.n_inputs != m:
        raise InvalidInput(
            f"`cost.R` is {cost.n_inputs}x{cost.n_inputs} but the box has {m} inputs")
    why = "improvement='search' requested"
    if st.improvement != "search":
        if typed:
            assert isinstance(dynamics, ControlAffine) and isinstance(cost, QuadraticCost)
            return _ExactImprover(grid, _typed_model(grid, dynamics, cost, lo, hi), lo, hi,
                                  "typed-exact", "ControlAffine dynamics and a QuadraticCost")
        x = grid.points()
        probe = probe_affine_quadratic(x, dynamics, cost, lo, hi, rtol=st.probe_rtol,
                                       samples=st.probe_samples)
        del x
        if probe.model is not None:
            return _ExactImprover(grid, probe.model, lo, hi, "probed-exact",
                                  "probed: " + probe.message)
        if st.improvement == "exact":
            raise InvalidInput(
                f"`settings.improvement='exact'` needs dynamics affine and a cost quadratic "
                f"(and convex) in u, but probing found: {probe.message}"
            )
        why = "probe failed: " + probe.message
    tol = st.refine_tol
    if tol is None:
        tol = 0.01 * float(np.min(grid.spacing / (grid.hi - grid.lo)))
    return _SearchImprover(grid, dynamics, cost, lo, hi, st.n_candidates,
                           tol if st.refine else None, why)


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
    known: ArrayLike | None = None,
    known_policy: ArrayLike | None = None,
    known_value: ArrayLike | None = None,
) -> HJBSolution:
    """Solve ``min_u {grad V . F + C + sigma 1_Xd} = kappa V`` on a grid by policy iteration.

    Parameters
    ----------
    grid : Grid
    dynamics : callable
        ``F(x, u)``: ``(n, *grid.shape), (m, *grid.shape) -> (n, *grid.shape)``.
    cost : callable
        ``C(x, u) -> grid.shape``.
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
    known : array_like of bool, shape grid.shape, optional
        Nodes where the solution is given: ``V = known_value`` (0 by default) with the
        policy ``known_policy`` (a Dirichlet region: e.g. :func:`densafe.engine.nominal_loops`,
        the nodes from which the nominal controller's own loop stays far from the
        penalty, with its cost). Their rows become ``kappa V = kappa known_value`` and their
        policy is never improved; every other row is the upwind scheme as before.
    known_policy : array_like, shape (m, *grid.shape), optional
        The policy at the ``known`` nodes (read only there); required with ``known``.
    known_value : array_like, shape grid.shape, optional
        ``V`` at the ``known`` nodes (read only there; finite, ``>= 0``); 0 when None.

    Returns
    -------
    HJBSolution
        ``converged`` is True only when the policy is a fixed point AND the last linear
        solve met ``settings.linear.rtol``; ``improvement`` names the path that ran.

    Notes
    -----
    The improvement step (``settings.improvement``, :mod:`densafe.hjb.improve`) is exact
    when the dynamics are affine and the cost quadratic in ``u``: given as
    :class:`~densafe.problem.ControlAffine` and :class:`~densafe.problem.QuadraticCost`,
    or, for plain callables, detected and recovered by probing them once on the nodes.
    Otherwise it searches a lattice of inputs and refines the best one by golden-section
    search. Every path never increases the upwind Hamiltonian over the present policy, so
    ``V`` decreases monotonically from one evaluation to the next.

    Examples
    --------
    >>> import numpy as np
    >>> from densafe import Grid, ControlAffine, QuadraticCost, solve_hjb
    >>> grid = Grid([-1.0], [1.0], (41,))
    >>> sol = solve_hjb(grid, dynamics=ControlAffine.linear([[-1.0]], [[1.0]]),
    ...                 cost=QuadraticCost.lqr([[1.0]], [[1.0]]), kappa=0.5,
    ...                 u_lo=[-2.0], u_hi=[2.0])
    >>> sol.converged, sol.improvement
    (True, 'typed-exact')
    >>> plain = solve_hjb(grid, dynamics=lambda x, u: -x + u,
    ...                   cost=lambda x, u: x[0] ** 2 + u[0] ** 2, kappa=0.5,
    ...                   u_lo=[-2.0], u_hi=[2.0])
    >>> plain.improvement, bool(np.allclose(plain.value, sol.value))
    ('probed-exact', True)
    """
    t_start = time.perf_counter()
    st, k, lo, hi, pen, V, u_init = _check_inputs(
        grid, dynamics, cost, kappa, u_lo, u_hi, sigma, danger, initial_value, initial_policy,
        settings)
    m = lo.size
    fix = _check_known(grid, known, known_policy, lo, hi, known_value)
    levels: list[dict[str, Any]] = []
    t_coarse = 0.0
    coarse = _coarser(grid) if (st.multilevel and V is None and u_init is None
                                and grid.size >= st.multilevel_min_nodes) else None
    if coarse is not None:
        t0 = time.perf_counter()
        V, u_init, levels = _coarse_start(grid, coarse, dynamics, cost, k, lo, hi, pen, st)
        t_coarse = time.perf_counter() - t0
    trace = _Trace()
    t0 = time.perf_counter()
    improver = _choose_improver(grid, dynamics, cost, lo, hi, st)
    trace.t_imp = time.perf_counter() - t0

    if u_init is not None:
        bshape = (m,) + (1,) * grid.ndim
        u = np.clip(u_init, lo.reshape(bshape), hi.reshape(bshape))
        del u_init
    else:
        t0 = time.perf_counter()
        u = improver.improve(np.zeros(grid.shape) if V is None else V, None)
        trace.t_imp += time.perf_counter() - t0
    if fix is not None:
        improver = _KnownImprover(improver, fix[0], fix[1])
        u = improver.pin(u)
    V, u, converged, info, message = _iterate(
        grid, dynamics, cost, k, pen, V, u, improver, max(st.policy_tol, improver.resolution),
        np.ascontiguousarray(np.maximum(hi - lo, 1e-300)), st, trace, callback,
        None if fix is None else (fix[0], k * fix[2]))
    total = time.perf_counter() - t_start
    return HJBSolution(
        grid=grid,
        value=V,
        policy=u,
        converged=converged,
        message=message,
        iterations=trace.iterations,
        residual_history=trace.residuals,
        value_change=trace.value_change,
        policy_change=trace.policy_change,
        linear_iterations=trace.linear_iterations,
        timings={"assembly": trace.t_asm, "linear": trace.t_lin, "improvement": trace.t_imp,
                 "coarse": t_coarse, "total": total},
        linear_converged=trace.lin_ok,
        linear_residual=float(info.residual),
        improvement=improver.name,
        improvement_detail=improver.detail,
        levels=levels,
    )


def _check_inputs(
    grid: Grid, dynamics: Dynamics, cost: Cost, kappa: float, u_lo: ArrayLike,
    u_hi: ArrayLike, sigma: ArrayLike | None, danger: ArrayLike | None,
    initial_value: ArrayLike | None, initial_policy: ArrayLike | None,
    settings: HJBSettings | None,
) -> tuple[HJBSettings, float, Array, Array, Array, Array | None, Array | None]:
    """:func:`solve_hjb`'s arguments checked, the callables' shapes and values included,
    before any minimization or solve: ``(settings, kappa, u_lo, u_hi, penalty, V0, u0)``."""
    if not isinstance(grid, Grid):
        raise InvalidArgumentType(f"`grid` must be a densafe.Grid, got {type(grid).__name__}")
    st = settings or HJBSettings()
    if not isinstance(st, HJBSettings):
        raise InvalidArgumentType(f"`settings` must be an HJBSettings, got {type(st).__name__}")
    k = _check_kappa(kappa)
    lo, hi = as_input_box(u_lo, u_hi)
    m = lo.size
    if not callable(dynamics):
        raise InvalidInput("`dynamics` must be callable as F(x, u)")
    if not callable(cost):
        raise InvalidInput("`cost` must be callable as C(x, u)")
    pen = penalty_field(grid, sigma, danger)
    V = None if initial_value is None else np.asarray(initial_value, dtype=float)
    if V is not None and (V.shape != grid.shape or not np.all(np.isfinite(V))):
        raise InvalidInput(f"`initial_value` must be finite with shape {grid.shape}")
    u_init = None
    if initial_policy is not None:
        u_init = policy_array("initial_policy", initial_policy, grid.shape, m)
    probe = np.broadcast_to(np.clip(0.0, lo, hi).reshape((m,) + (1,) * grid.ndim),
                            (m,) + grid.shape)
    for sl in _slabs(grid, _pointwise(dynamics, cost)):
        _eval_fields(grid.points(sl), dynamics, cost,
                     np.ascontiguousarray(probe[:, sl]), sl.start)
    return st, k, lo, hi, pen, V, u_init


def _coarse_start(grid: Grid, coarse: Grid, dynamics: Dynamics, cost: Cost, k: float,
                  lo: Array, hi: Array, pen: Array, st: HJBSettings
                  ) -> tuple[Array, Array, list[dict[str, Any]]]:
    """The multilevel warm start: :func:`solve_hjb` on ``coarse``, its value and policy
    interpolated to ``grid``, and the levels' records."""
    pen_c = np.maximum(grid.interpolate(pen, coarse.points()), 0.0)
    sol_c = solve_hjb(coarse, dynamics=dynamics, cost=cost, kappa=k, u_lo=lo, u_hi=hi,
                      sigma=pen_c, settings=st)
    del pen_c
    xf = grid.points()
    V = coarse.interpolate(sol_c.value, xf)
    u_init = coarse.interpolate(sol_c.policy, xf)
    del xf
    levels = sol_c.levels + [{"shape": list(coarse.shape), "iterations": sol_c.iterations,
                              "converged": sol_c.converged,
                              "seconds": sol_c.timings["total"] - sol_c.timings.get(
                                  "coarse", 0.0)}]
    return V, u_init, levels


@dataclass
class _Trace:
    """What policy iteration records: per evaluation, and its times (s)."""

    iterations: int = 0
    residuals: list[float] = field(default_factory=list)
    linear_iterations: list[int] = field(default_factory=list)
    value_change: list[float] = field(default_factory=list)
    policy_change: list[float] = field(default_factory=list)
    lin_ok: bool = False
    t_asm: float = 0.0
    t_lin: float = 0.0
    t_imp: float = 0.0


def _iterate(grid: Grid, dynamics: Dynamics, cost: Cost, k: float, pen: Array,
             V: Array | None, u: Array, improver: _Improver, pol_tol: float, span: Array,
             st: HJBSettings, trace: _Trace,
             callback: Callable[[int, Array, Array], None] | None,
             known: tuple[NDArray[np.bool_], Array] | None = None,
             ) -> tuple[Array, Array, bool, LinearSolveInfo, str]:
    """Policy iteration from the policy ``u``: ``(V, u, converged, last solve, message)``."""
    m = u.shape[0]
    rhs = np.empty(grid.shape)  # C_u + sigma 1_Xd, refilled for every policy
    f: Array | None = _closed_loop(grid, dynamics, cost, u, pen, rhs, known)
    ev = _Evaluator(grid, k, st.linear)
    converged = False
    lin_ok = False
    info: LinearSolveInfo | None = None
    sysm: StencilSystem | None = None
    rel_change = 1.0
    it = 0
    message = f"policy iteration stopped at max_iter={st.max_iter} before converging"
    while it < st.max_iter:
        check_interrupt()  # Ctrl-C / SIGTERM: stop between policy evaluations
        it += 1
        rtol = st.linear.rtol
        if st.inexact:
            rtol = max(rtol, min(1e-3, 0.1 * rel_change))
        try:
            if f is not None:  # a new policy: assemble, then drop the drift
                sysm, ta = ev.assemble(f)
                f = None
                trace.t_asm += ta
            assert sysm is not None
            V_new, info, tl = ev.solve_system(sysm, rhs, V, rtol)
        except Exception as err:
            err.add_note(f"densafe.solve_hjb: in policy evaluation {it} on a grid of "
                         f"{grid.size} nodes (linear rtol {rtol:.1e})")
            raise
        if not np.all(np.isfinite(V_new)):
            raise SolverFailure(
                f"solve_hjb: policy evaluation {it}: the linear solver ({info.method}) "
                f"returned non-finite values (relative residual {info.residual:.3e})"
            )
        trace.t_lin += tl
        trace.residuals.append(info.residual)
        trace.linear_iterations.append(info.iterations)
        # the evaluation counts as exact only when solved to the full tolerance
        lin_ok = bool(info.converged and rtol <= st.linear.rtol)
        scale = max(1.0, float(_max_abs(_flat(V_new))))
        dV = float(_max_abs_diff(_flat(V_new), _flat(V))) if V is not None else float("inf")
        trace.value_change.append(dV)
        rel_change = dV / scale if np.isfinite(dV) else 1.0
        V = V_new
        del V_new
        if callback is not None:
            callback(it, V, u)
        t0 = time.perf_counter()
        u_new = improver.improve(V, u)
        trace.t_imp += time.perf_counter() - t0
        du = float(_max_scaled_change(_flat(u_new, m), _flat(u, m), span))
        trace.policy_change.append(du)
        if du <= pol_tol and lin_ok:
            # the greedy policy of V is the policy V was computed for: a fixed point
            converged = True
            message = (
                f"policy iteration converged in {it} evaluations "
                f"(last value change {dV:.3g}, policy change {du:.3g} of the input range, "
                f"linear residual {info.residual:.2g})"
            )
            break
        if du <= pol_tol:
            # policy settled: solve the next evaluation to full accuracy, warm-started
            rel_change = 0.0
            if not lin_ok:
                del u_new
                continue  # same policy, same system: the next solve continues from V
        u = u_new
        del u_new
        sysm = None  # free the old system (and its preconditioner) before the callables run
        f = _closed_loop(grid, dynamics, cost, u, pen, rhs, known)
    del sysm, f
    assert V is not None and info is not None
    trace.iterations = it
    trace.lin_ok = lin_ok
    if not converged and not lin_ok:
        why = (
            "a loose early solve of inexact policy iteration" if info.converged
            else f"it stopped after {info.iterations} iterations of {info.method}: raise "
                 f"`linear.maxiter`"
        )
        message += (
            f"; the last linear solve is above the linear tolerance: relative residual "
            f"{info.residual:.3e} > {st.linear.rtol:.1e} ({why})"
        )
    return V, u, converged, info, message


def _coarser(grid: Grid) -> Grid | None:
    """The grid with every axis of at least 9 nodes coarsened by two (None if none is).

    A bounded axis of ``n`` nodes gets ``(n + 1) // 2`` (its odd-indexed nodes dropped when
    ``n`` is odd); a periodic one ``n // 2`` (rounded up). Short axes are kept.
    """
    shape = [n if n < 9 else (n + 1) // 2 for n in grid.shape]
    if tuple(shape) == grid.shape:
        return None
    return Grid(grid.lo, grid.hi, shape, periodic=grid.periodic)
