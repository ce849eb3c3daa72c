"""Closed-loop Monte Carlo safety check of controllers, for any problem.

Initial states are drawn from the supply ``phi_+``; every run is integrated with fixed-step
RK4 over a horizon, and the danger set is judged on the continuous state at ``t = 0`` and
after *every* step, with the exact danger test (no grid margin). Periodic axes of the grid
wrap after every step. Only per-run summaries are kept (streaming: memory is
``O(samples)``, never ``O(samples * steps)``).

Two engines:

- ``"vectorized"``: numpy RK4 over a chunk of runs at once, the controller called on the
  whole chunk at each stage. Works for any dynamics, cost and controller.
- ``"compiled"``: a numba loop over runs, for systems that give a :class:`CompiledSystem`
  (right-hand side, nominal controller and signed distance as ``@njit`` functions); the
  controller is a :class:`~densafe.policy.GridPolicy` (the arithmetic of
  :func:`densafe.grid.interp_point_ws`, its pieces inlined in the kernel) or the nominal
  controller itself. One kernel per state dimension and controller kind, compiled once
  per process.

Per controller the report gives the unsafe count and its Clopper-Pearson bound, the
clearance (the per-run smallest signed distance: median and worst), the goal fraction,
the mean discounted cost ``int_0^T e^{-kappa t} C(x, u) dt`` and the runs that left the
grid's box.
"""

from __future__ import annotations

import functools
import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any, Protocol

import numba
import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import stats

from densafe._jitcache import cached
from densafe.errors import InvalidArgumentType, InvalidInput
from densafe.grid import Grid, cell_corners, corner_sum, off_lattice
from densafe.integrators import quad_diff, rk4_stage, rk4_step, rk4_update
from densafe.policy import GridPolicy
from densafe.problem import QuadraticCost, SafeControlProblem
from densafe.resources import check_memory, check_steps
from densafe.signals import check_interrupt
from densafe.tasks import run_tasks, thread_count

__all__ = ["CompiledSystem", "ControllerReport", "RunJudge", "RunSummary",
           "VerificationReport", "check_size", "check_step", "clopper_pearson", "liveness",
           "exit_side", "left_grid_where", "outside_grid", "simulate", "step_count",
           "summarize_runs", "trajectories", "trajectories_many", "verify", "wrap_periodic"]

Array = NDArray[np.float64]
#: Most time steps of all runs of one verification together (``samples * horizon / dt``):
#: beyond it the check would run for hours, so it is refused, not attempted.
MAX_RUN_STEPS = 10**10
ENGINES = ("auto", "compiled", "vectorized")
#: Largest move of one RK4 step, in grid spacings (:func:`check_step`): the grid resolves the
#: danger set to a cell, and a step of half a cell cannot jump across one.
MAX_STEP_CELLS = 0.5


def clopper_pearson(
    k: int, n: int, confidence: float = 0.95, *, two_sided: bool = False
) -> tuple[float, float]:
    """Clopper-Pearson interval for a binomial proportion ``k / n``.

    Parameters
    ----------
    k, n : int
        Successes (here: unsafe runs) and trials, ``0 <= k <= n``, ``n >= 1``.
    confidence : float
        In (0, 1).
    two_sided : bool
        If False (default) the bounds are one-sided at ``confidence`` each; for ``k = 0``
        the upper bound is ``1 - (1 - confidence)^(1/n)`` (3.0e-4 for ``n = 10^4``).

    Returns
    -------
    (lower, upper) : tuple of float
    """
    if not (isinstance(n, int | np.integer) and n >= 1):
        raise InvalidInput(f"`n` must be a positive integer, got {n!r}")
    if not (isinstance(k, int | np.integer) and 0 <= k <= n):
        raise InvalidInput(f"`k` must be an integer in [0, n], got {k!r}")
    if not 0 < confidence < 1:
        raise InvalidInput(f"`confidence` must be in (0, 1), got {confidence!r}")
    a = (1 - confidence) / 2 if two_sided else 1 - confidence
    lo = 0.0 if k == 0 else float(stats.beta.ppf(a, k, n - k + 1))
    hi = 1.0 if k == n else float(stats.beta.ppf(1 - a, k + 1, n - k))
    return lo, hi


@dataclass(frozen=True)
class CompiledSystem:
    """A system's compiled parts for the ``"compiled"`` engine (all ``@numba.njit``).

    Attributes
    ----------
    rhs : njit function
        ``rhs(x, u, p, out)``: ``dx/dt`` of state ``x`` (n,) under input ``u`` (m,) into
        ``out`` (n,).
    nominal : njit function
        ``nominal(x, p, out)``: the nominal input ``u0(x)`` into ``out`` (m,).
    distance : njit function
        ``distance(x, p) -> float``: signed distance to the danger set, negative inside.
    p : ndarray, shape (k,)
        The parameter vector the three functions take.
    """

    rhs: Any
    nominal: Any
    distance: Any
    p: Array


@dataclass(frozen=True)
class RunSummary:
    """Per-run results of :func:`simulate` (N runs, n states).

    Attributes
    ----------
    clearance : ndarray, shape (N,)
        Smallest signed distance to ``X_d`` over the run (NaN without a distance).
    unsafe, start_unsafe, left_grid, diverged, goal : ndarray of bool, shape (N,)
        Entered ``X_d`` (or diverged); was in it at ``t = 0``; left the grid's box on a
        bounded axis; became non-finite; met the goal test.
    left_side : ndarray of int, shape (N,)
        Where a run first left the grid's box: ``2 k`` below ``lo[k]``, ``2 k + 1`` above
        ``hi[k]`` (the lowest such axis of that state), ``-1`` for runs that never left
        (or, in a summary built without it, whose exit is not known: the default).
    t_left : ndarray, shape (N,)
        When it first left (0: it started outside; -1 if never or not known: the default).
    t_unsafe : ndarray, shape (N,)
        First time in ``X_d`` (-1 if never).
    cost : ndarray, shape (N,)
        Discounted cost ``int_0^T e^{-kappa t} C(x, u) dt`` (left Riemann sum).
    final : ndarray, shape (n, N)
        The state at the horizon (at divergence for diverged runs).
    """

    clearance: Array
    unsafe: NDArray[np.bool_]
    start_unsafe: NDArray[np.bool_]
    left_grid: NDArray[np.bool_]
    diverged: NDArray[np.bool_]
    goal: NDArray[np.bool_]
    t_unsafe: Array
    cost: Array
    final: Array
    left_side: NDArray[np.int64] = None  # type: ignore[assignment]  # filled in below
    t_left: Array = None  # type: ignore[assignment]

    def __post_init__(self) -> None:
        n = np.shape(self.unsafe)[-1]
        if self.left_side is None:  # a summary built by hand (before these fields)
            object.__setattr__(self, "left_side", np.full(n, -1, dtype=np.int64))
        if self.t_left is None:
            object.__setattr__(self, "t_left", np.full(n, -1.0))

    @staticmethod
    def concatenate(parts: list[RunSummary]) -> RunSummary:
        return RunSummary(**{
            f: np.concatenate([getattr(p, f) for p in parts], axis=-1)
            for f in RunSummary.__dataclass_fields__
        })


@dataclass(frozen=True)
class ControllerReport:
    """Monte Carlo statistics of one controller.

    Attributes
    ----------
    n_runs, n_unsafe : int
        Runs, and runs that entered ``X_d`` (or diverged).
    frac_unsafe, unsafe_upper95 : float
        ``n_unsafe / n_runs`` and its one-sided 95% Clopper-Pearson upper bound.
    n_start_unsafe, n_diverged, n_left_grid : int
        Runs in ``X_d`` at ``t = 0``; runs whose state became non-finite; runs that left
        the grid's box (where the policy table is only extrapolated).
    left_grid_where : list of dict
        Where those runs first left the box, one entry per axis and side with any:
        ``{"axis": k, "side": "lo" | "hi", "runs": ..., "unsafe": ..., "unsafe_first":
        ...}`` (``unsafe``: how many of those runs entered ``X_d``; ``unsafe_first``: how
        many of them were in ``X_d`` before they left, so that the box is not what failed
        them), most runs first.
    clearance_median, clearance_worst : float or None
        Median and minimum over runs of the per-run smallest signed distance to ``X_d``
        (None without a signed distance).
    goal_fraction : float or None
        Runs that met the goal test (None without one).
    mean_cost, cost_sem : float
        Mean discounted cost and its standard error.
    engine : str
    wall_s : float
    """

    name: str
    n_runs: int
    n_unsafe: int
    frac_unsafe: float
    unsafe_upper95: float
    n_start_unsafe: int
    n_diverged: int
    n_left_grid: int
    clearance_median: float | None
    clearance_worst: float | None
    goal_fraction: float | None
    mean_cost: float
    cost_sem: float
    engine: str
    wall_s: float
    left_grid_where: list[dict[str, Any]] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True)
class VerificationReport:
    """Result of :func:`verify`: one :class:`ControllerReport` per controller."""

    controllers: dict[str, ControllerReport]
    samples: int
    seed: int
    dt: float
    horizon: float
    kappa: float
    clip_input: bool
    liveness: dict[str, Any] | None = None

    def __getitem__(self, name: str) -> ControllerReport:
        return self.controllers[name]

    def to_dict(self) -> dict[str, Any]:
        """JSON-able nested dict."""
        return {
            "samples": self.samples, "seed": self.seed, "dt": self.dt, "horizon": self.horizon,
            "kappa": self.kappa, "clip_input": self.clip_input,
            "controllers": {k: v.to_dict() for k, v in self.controllers.items()},
            "liveness": self.liveness,
        }


#: "Safe but stalls": a controller reaching the goal in fewer than this share of all runs...
STALL_GOAL_FRACTION = 0.5
#: ... or this many percentage points (as a fraction) less often than ``u0`` does on the
#: runs where ``u0`` stays safe (when there are at least :data:`STALL_MIN_RUNS` of them).
STALL_MARGIN = 0.05
STALL_MIN_RUNS = 20


def liveness(runs: Mapping[str, RunSummary], nominal: str = "u0") -> dict[str, Any] | None:
    """Whether each controller reaches the goal as often as it should (None without a goal).

    Per controller other than ``nominal``: ``goal_fraction`` over all runs, and on the runs
    where the nominal controller stays safe (``n_nominal_safe``) its goal fraction
    ``goal_where_nominal_safe`` beside the nominal's own there. ``stalls`` is True when
    the controller reaches the goal in under :data:`STALL_GOAL_FRACTION` of all runs, or,
    on at least :data:`STALL_MIN_RUNS` runs where the nominal stays safe, more than
    :data:`STALL_MARGIN` less often than the nominal does there; ``verdict`` is then
    ``"safe but stalls"`` for a controller with no unsafe run.
    """
    nom = runs.get(nominal)
    out: dict[str, Any] = {}
    for name, r in runs.items():
        if name == nominal:
            continue
        g_all = float(r.goal.mean())
        entry: dict[str, Any] = {"goal_fraction": g_all, "n_nominal_safe": 0,
                                 "goal_where_nominal_safe": None,
                                 "nominal_goal_where_nominal_safe": None}
        stalls = g_all < STALL_GOAL_FRACTION
        if nom is not None and nom.goal.size == r.goal.size:
            ok = ~nom.unsafe
            n_ok = int(ok.sum())
            entry["n_nominal_safe"] = n_ok
            if n_ok:
                g_c, g_n = float(r.goal[ok].mean()), float(nom.goal[ok].mean())
                entry["goal_where_nominal_safe"] = g_c
                entry["nominal_goal_where_nominal_safe"] = g_n
                if n_ok >= STALL_MIN_RUNS and g_c < g_n - STALL_MARGIN:
                    stalls = True
        entry["stalls"] = bool(stalls)
        unsafe = bool(r.unsafe.any())
        entry["verdict"] = "unsafe" if unsafe else ("safe but stalls" if stalls else
                                                     "safe and live")
        out[name] = entry
    return out


# ---------------------------------------------------------------------- compiled engine
def _make_mc(ndim: int, use_grid: bool) -> Any:
    """The Monte Carlo kernel for states of ``ndim`` axes under a grid policy
    (``use_grid``) or the nominal controller, both compile-time constants.

    The structure of :func:`densafe.density.rollout._make_fused`: one kernel per
    ``(ndim, use_grid)``, its small loops unrolled, the policy's interpolation
    (:func:`densafe.grid.cell_corners`, :func:`~densafe.grid.corner_sum`) and the RK4 stages
    (:mod:`densafe.integrators`) inlined into it. A numba-to-numba call that is not inlined
    passes every array argument as its unpacked fields and increfs/decrefs it: a per-stage
    call of the interpolation (12 arrays) or of a control helper (16) cost more than the
    rest of the RK4 step.
    The system's ``rhs``, ``nominal`` and ``distance`` come in as dispatcher arguments:
    their types name them, so they are called directly and inlined.
    """
    NDIM = ndim
    NCORNER = 1 << ndim
    USE_GRID = use_grid

    @numba.njit(error_model="numpy", nogil=True)
    def kernel(rhs, nominal, distance, p, x0, dt, n_steps, table, lo, dx, shape, strides,  # type: ignore[no-untyped-def]
               periodic, commit, gap, blo, bhi, clip, u_lo, u_hi, R, ref_nominal, kappa,
               clear, cost, flags, t_unsafe, t_left, final):
        """Simulate every column of ``x0`` (n, N) for ``n_steps`` RK4 steps of ``dt``.

        The input is the grid table ``table`` (m, nodes) interpolated with the
        arithmetic of :func:`densafe.grid.interp_point_ws` (its pieces, inlined: the same
        operations in the same order, so the same bits), or, when ``commit``, with that of
        :func:`densafe.policy.commit_many` (the nearest corner in a cell whose corner
        inputs of some ``j`` span more than ``gap[j]``), or ``nominal``; clipped to
        ``[u_lo, u_hi]`` when ``clip``. Per run: ``clear`` the smallest ``distance``,
        ``cost`` the discounted cost ``(u - r)^T R (u - r)`` (left Riemann sum) with the
        reference
        ``r = nominal`` when ``ref_nominal`` (eq. 26), else ``r = 0``, ``flags`` (unsafe,
        start unsafe, where it first left the box ``[blo, bhi]`` on a bounded axis as
        ``1 +`` the code of :attr:`RunSummary.left_side` or 0, diverged), ``t_unsafe``,
        ``t_left`` (when it first left; -1 never) and ``final``.
        """
        n = NDIM
        ncorner = NCORNER
        m = u_lo.shape[0]
        decay = math.exp(-kappa * dt)
        hh = 0.5 * dt
        h6 = dt / 6.0
        x = np.empty(n)
        xs = np.empty(n)
        xs2 = xs.reshape((n, 1))  # the stage state as a column (cell_corners)
        k1 = np.empty(n)
        k2 = np.empty(n)
        k3 = np.empty(n)
        k4 = np.empty(n)
        u = np.empty(m)
        u0 = np.empty(m)
        frac = np.empty(n)
        stp = np.empty(n, np.int64)
        w = np.empty(ncorner)
        off = np.empty(ncorner, np.int64)
        for i in range(x0.shape[1]):
            for a in range(n):
                x[a] = x0[a, i]
            d = distance(x, p)
            dmin = d
            unsafe = d < 0.0
            flags[i, 1] = 1 if unsafe else 0
            tu = 0.0 if unsafe else -1.0
            left = -1
            tl = -1.0
            bad = False
            c = 0.0
            wt = 1.0
            for k in range(n_steps):
                for st in range(4):
                    if st == 0:
                        for a in range(n):
                            xs[a] = x[a]
                    elif st == 1:  # a literal stage per branch: 1.05x faster than one loop
                        for a in range(n):
                            xs[a] = rk4_stage(1, x[a], k1[a], k2[a], k3[a], hh, dt)
                    elif st == 2:
                        for a in range(n):
                            xs[a] = rk4_stage(2, x[a], k1[a], k2[a], k3[a], hh, dt)
                    else:
                        for a in range(n):
                            xs[a] = rk4_stage(3, x[a], k1[a], k2[a], k3[a], hh, dt)
                    if USE_GRID:  # u(xs): interp_point_ws's arithmetic (inlined)
                        finite = True
                        for a in range(n):
                            if off_lattice(xs[a], lo[a], dx[a], periodic[a]):
                                finite = False
                        if not finite:
                            for j in range(m):
                                u[j] = np.nan
                        else:
                            cell_corners(xs2, 0, n, lo, dx, shape, strides, periodic, frac,
                                         stp, w, off)
                            if not commit:
                                for j in range(m):
                                    u[j] = corner_sum(table, j, w, off, ncorner)
                            else:  # GridPolicy mode "commit": commit_many, written out
                                split = False
                                for j in range(m):
                                    acc = 0.0
                                    vmin = table[j, off[0]]
                                    vmax = vmin
                                    for b in range(ncorner):
                                        vb = table[j, off[b]]
                                        acc += w[b] * vb
                                        if vb < vmin:
                                            vmin = vb
                                        elif vb > vmax:
                                            vmax = vb
                                    u[j] = acc
                                    if vmax - vmin > gap[j]:
                                        split = True
                                if split:
                                    near = 0
                                    for b in range(1, ncorner):
                                        if w[b] > w[near]:
                                            near = b
                                    for j in range(m):
                                        u[j] = table[j, off[near]]
                    else:
                        nominal(xs, p, u)
                    if clip:
                        for j in range(m):
                            if u[j] < u_lo[j]:
                                u[j] = u_lo[j]
                            elif u[j] > u_hi[j]:
                                u[j] = u_hi[j]
                    if st == 0:
                        if ref_nominal:
                            nominal(x, p, u0)
                        else:
                            for a in range(m):
                                u0[a] = 0.0
                        q = quad_diff(u, u0, R)  # eq. (26): (u - u0)^T R (u - u0)
                        c += wt * q * dt
                        wt *= decay
                        rhs(xs, u, p, k1)
                    elif st == 1:
                        rhs(xs, u, p, k2)
                    elif st == 2:
                        rhs(xs, u, p, k3)
                    else:
                        rhs(xs, u, p, k4)
                finite = True
                for a in range(n):
                    v = rk4_update(x[a], k1[a], k2[a], k3[a], k4[a], h6)
                    if not math.isfinite(v):
                        finite = False
                    if periodic[a] and math.isfinite(v):
                        L = bhi[a] - blo[a]
                        y = (v - blo[a]) - L * math.floor((v - blo[a]) / L)
                        if y >= L:
                            y = 0.0
                        v = blo[a] + y
                    elif left < 0 and (v < blo[a] or v > bhi[a]):
                        left = 2 * a + (1 if v > bhi[a] else 0)
                        tl = (k + 1) * dt
                    xs[a] = v
                if not finite:
                    bad = True
                    if tu < 0.0:
                        tu = (k + 1) * dt
                    break
                for a in range(n):
                    x[a] = xs[a]
                d = distance(x, p)
                if d < dmin:
                    dmin = d
                if d < 0.0 and tu < 0.0:
                    tu = (k + 1) * dt
            clear[i] = dmin
            cost[i] = c
            flags[i, 0] = 1 if (tu >= 0.0 or bad) else 0
            flags[i, 2] = left + 1
            t_left[i] = tl
            flags[i, 3] = 1 if bad else 0
            t_unsafe[i] = tu
            for a in range(n):
                final[a, i] = x[a]

    return cached(kernel)  # on disk, keyed by what rhs, nominal, distance are


_MC_KERNELS: dict[tuple[int, bool], Any] = {}

#: Threads of :func:`verify`'s compiled engine, one chunk of runs per task: None takes
#: ``numba.get_num_threads()`` (``NUMBA_NUM_THREADS``), False one, True at least two.
#: Results are the same bit for bit whatever the count.
PARALLEL: bool | None = None


def _threads() -> int:
    return thread_count(PARALLEL)


#: Fewest runs per task of the threaded compiled engine (about four tasks per thread).
TASK_RUNS = 64


def _in_chunks(sim: Callable[[Array], RunSummary], x0: Array, chunk: int, threads: int,
               bar: Any) -> RunSummary:
    """``sim`` on the columns of ``x0`` in chunks of ``chunk`` runs, concatenated in order.

    With ``threads > 1`` (only for the compiled kernel, which releases the GIL) the runs
    are cut into about four tasks per thread (at most ``chunk``, at least
    :data:`TASK_RUNS` runs each) that the threads share out, after one run alone has
    compiled the kernel. Each run is independent of the others, so the result is the
    same bit for bit whatever the count. Ctrl-C or SIGTERM stops between tasks."""
    N = x0.shape[1]
    if threads > 1:
        chunk = max(TASK_RUNS, min(chunk, -(-N // (4 * threads))))
        sim(x0[:, :1])  # compiles the kernel once, before the threads start
    starts = list(range(0, N, chunk))
    out: dict[int, RunSummary] = {}

    def one(i: int) -> None:
        check_interrupt()  # Ctrl-C / SIGTERM: stop between chunks
        r = sim(x0[:, starts[i]: starts[i] + chunk])
        out[i] = r
        if bar is not None:
            bar.update(r.unsafe.size)

    run_tasks(one, len(starts), threads)
    return RunSummary.concatenate([out[i] for i in range(len(starts))])


def _mc_kernel(use_grid: bool, *args: Any) -> None:
    """Run the Monte Carlo kernel for the state dimension of ``args[4]`` (``x0``) and
    ``use_grid`` (each compiled once per process)."""
    key = (int(args[4].shape[0]), bool(use_grid))
    if key not in _MC_KERNELS:
        _MC_KERNELS[key] = _make_mc(*key)
    _MC_KERNELS[key](*args)


# ---------------------------------------------------------------------- vectorized engine


def wrap_periodic(x: Array, grid: Grid | None) -> Array:
    """States ``x`` (n, N) with the grid's periodic coordinates wrapped (as they are
    without a grid or periodic axes); shared with :mod:`densafe.robustness`."""
    if grid is None or not grid.any_periodic:
        return x
    return grid.wrap(x)


def outside_grid(x: Array, grid: Grid | None) -> NDArray[np.bool_]:
    """Which runs (columns of ``x``) are outside the grid's box or not finite (none
    without a grid)."""
    if grid is None:
        return np.zeros(x.shape[1], dtype=bool)
    fin = np.all(np.isfinite(x), axis=0)
    return np.asarray(fin & ~grid.contains(np.where(np.isfinite(x), x, 0.0)))


def exit_side(x: Array, grid: Grid | None) -> NDArray[np.int64]:
    """Where each run (column of ``x``) is outside the grid's box: ``2 k`` below
    ``lo[k]``, ``2 k + 1`` above ``hi[k]`` for the lowest such bounded axis ``k``, ``-1``
    inside it, not finite, or without a grid (the code of :attr:`RunSummary.left_side`)."""
    out = np.full(x.shape[1], -1, dtype=np.int64)
    if grid is None:
        return out
    per = np.asarray(grid.periodic, dtype=bool)
    for k in range(x.shape[0] - 1, -1, -1):  # the lowest axis is written last
        if per[k]:
            continue
        with np.errstate(invalid="ignore"):
            out[x[k] < grid.lo[k]] = 2 * k
            out[x[k] > grid.hi[k]] = 2 * k + 1
    return out


def _first_exit(side: NDArray[np.int64], t_left: Array, idx: NDArray[np.int64], xn: Array,
                grid: Grid | None, t: float) -> None:
    """Record, for the runs ``idx`` (states ``xn`` at time ``t``) that had not left the box,
    where they leave it now."""
    fresh = side[idx] < 0
    if grid is not None and fresh.any():
        run = idx[fresh]
        side[run] = exit_side(xn[:, fresh], grid)
        t_left[run[side[run] >= 0]] = t


class RunJudge:
    """Danger, distance and goal tests of a run, vectorized over runs."""

    def __init__(self, danger: Callable[[Array], Any] | None,
                 distance: Callable[[Array], Any] | None,
                 goal: Callable[[Array], Any] | None, goal_mode: str) -> None:
        if danger is None and distance is None:
            raise InvalidInput("`danger` or `distance` is needed to judge safety")
        if goal_mode not in ("final", "ever"):
            raise InvalidInput(f"`goal_mode` must be 'final' or 'ever', got {goal_mode!r}")
        self.danger, self.distance, self.goal, self.goal_mode = danger, distance, goal, goal_mode

    def judge(self, x: Array) -> tuple[Array, NDArray[np.bool_]]:
        """(signed distance or NaN, in X_d) of states (n, N)."""
        d = (np.full(x.shape[1], np.nan) if self.distance is None
             else np.asarray(self.distance(x), dtype=float).reshape(x.shape[1]))
        if self.danger is not None:
            bad = np.asarray(self.danger(x), dtype=bool).reshape(x.shape[1])
        else:
            bad = d < 0
        return d, bad

    def at_goal(self, x: Array) -> NDArray[np.bool_]:
        if self.goal is None:
            return np.zeros(x.shape[1], dtype=bool)
        return np.asarray(self.goal(x), dtype=bool).reshape(x.shape[1])


def _closed_loop(
    problem: SafeControlProblem, controller: Callable[[Array], Array], clip: bool
) -> tuple[Callable[[Array], Array], Callable[[Array], Array]]:
    """The controller (clipped to the input box when ``clip``) and the closed loop it makes,
    both state-first over a batch of runs."""
    m = problem.u_lo.size
    lo, hi = problem.u_lo[:, None], problem.u_hi[:, None]

    def pol(x: Array) -> Array:
        u = np.asarray(controller(x), dtype=float).reshape(m, x.shape[1])
        return np.clip(u, lo, hi) if clip else u

    def f(x: Array) -> Array:
        return np.asarray(problem.dynamics(x, pol(x)), dtype=float)

    return pol, f


def _vectorized(problem: SafeControlProblem, controller: Callable[[Array], Array], x0: Array,
                dt: float, n_steps: int, grid: Grid | None, judge: RunJudge,
                clip: bool) -> RunSummary:
    pol, f = _closed_loop(problem, controller, clip)

    N = x0.shape[1]
    x = wrap_periodic(np.array(x0, dtype=float), grid)
    d, bad = judge.judge(x)
    clear = d.copy()
    start = bad.copy()
    t_un = np.where(bad, 0.0, -1.0)
    left = outside_grid(x, grid)
    side = exit_side(x, grid)
    t_left = np.where(side >= 0, 0.0, -1.0)
    div = np.zeros(N, dtype=bool)
    goal = judge.at_goal(x) if judge.goal_mode == "ever" else np.zeros(N, dtype=bool)
    cost = np.zeros(N)
    decay = math.exp(-problem.kappa * dt)
    w = 1.0
    alive = np.ones(N, dtype=bool)
    for k in range(n_steps):
        idx = np.flatnonzero(alive)
        if idx.size == 0:
            break
        xa = x[:, idx]
        ua = pol(xa)
        cost[idx] += w * np.asarray(problem.cost(xa, ua), dtype=float).reshape(-1) * dt
        w *= decay
        with np.errstate(all="ignore"):
            xn = rk4_step(f, xa, dt)
        fin = np.all(np.isfinite(xn), axis=0)
        if not fin.all():
            dead = idx[~fin]
            div[dead] = True
            t_un[dead] = np.where(t_un[dead] < 0, (k + 1) * dt, t_un[dead])
            alive[dead] = False
            idx, xn = idx[fin], xn[:, fin]
        xn = wrap_periodic(xn, grid)
        x[:, idx] = xn
        d, bad = judge.judge(xn)
        clear[idx] = np.fmin(clear[idx], d)
        new = bad & (t_un[idx] < 0)
        t_un[idx[new]] = (k + 1) * dt
        left[idx] |= outside_grid(xn, grid)
        _first_exit(side, t_left, idx, xn, grid, (k + 1) * dt)
        if judge.goal_mode == "ever":
            goal[idx] |= judge.at_goal(xn)
    if judge.goal_mode == "final":
        goal = judge.at_goal(x) & ~div
    return RunSummary(clearance=clear, unsafe=(t_un >= 0) | div, start_unsafe=start,
                      left_grid=left, diverged=div, goal=goal, t_unsafe=t_un, cost=cost,
                      final=x, left_side=side, t_left=t_left)


# ---------------------------------------------------------------------- drivers
def step_count(dt: float, horizon: float) -> int:
    """RK4 steps of ``dt`` in ``horizon``, both checked (ValueError naming them)."""
    if not (isinstance(dt, int | float) and math.isfinite(dt) and dt > 0):
        raise InvalidInput(f"`dt` must be positive and finite, got {dt!r}")
    if not (isinstance(horizon, int | float) and math.isfinite(horizon) and horizon > 0):
        raise InvalidInput(f"`horizon` must be positive and finite, got {horizon!r}")
    steps = horizon / dt
    check_steps(steps, f"a run of `horizon` = {horizon:g} s at `dt` = {dt:g} s")
    n = int(round(steps))
    if n < 1:
        raise InvalidInput(f"`horizon` ({horizon}) must be at least one step `dt` ({dt})")
    return n


def verify_bytes(samples: int, n: int, m: int, chunk: int) -> int:
    """Estimated peak bytes of :func:`verify` with ``samples`` runs of ``n`` states and ``m``
    inputs: the initial states and per-run summaries of every run (twice: the parts and
    their concatenation), and the RK4 work arrays of one chunk."""
    per_run = 8 * n + 2 * (8 * n + 3 * 8 + 5)
    per_chunk_run = 8 * (12 * n + 6 * m + 8)
    return int(samples) * per_run + min(int(chunk), int(samples)) * per_chunk_run


def check_size(samples: int, n: int, m: int, *, dt: float, horizon: float,
               chunk: int = 2_000) -> int:
    """Refuse, before any work, a verification too long or too large for this machine.

    Parameters
    ----------
    samples, n, m : int
        Runs, states and inputs.
    dt, horizon, chunk :
        As :func:`verify`.

    Returns
    -------
    int
        The steps per run.

    Raises
    ------
    ValueError
        More than :data:`densafe.resources.MAX_STEPS` steps per run, or more than
        :data:`MAX_RUN_STEPS` steps of all runs together (naming ``dt``/``horizon``/
        ``samples``).
    MemoryError
        The estimate (:func:`verify_bytes`) above the available memory, in the message.
    """
    if not (isinstance(samples, int | np.integer) and samples >= 1):
        raise InvalidInput(f"`samples` must be a positive integer, got {samples!r}")
    if not (isinstance(chunk, int | np.integer) and chunk >= 1):
        raise InvalidInput(f"`chunk` must be a positive integer, got {chunk!r}")
    steps = step_count(dt, horizon)
    total = float(samples) * steps
    if total > MAX_RUN_STEPS:
        raise InvalidInput(
            f"verification of `samples` = {samples} runs of {steps} steps (`horizon` "
            f"{horizon:g} s / `dt` {dt:g} s) asks for {total:.3g} steps in all, more than the "
            f"limit {MAX_RUN_STEPS:.0e}: use fewer samples, a larger dt or a shorter horizon")
    check_memory(verify_bytes(samples, n, m, chunk),
                 f"verification of `samples` = {samples:,} runs of {n} states")
    return steps


def check_step(problem: SafeControlProblem, grid: Grid, dt: float, *,
               name: str = "verify.dt") -> float:
    """Refuse, before any simulation, an RK4 step that can jump over the danger set.

    The danger set is judged after every step, so a step that moves a run further than the
    grid resolves can carry it across a thin part of ``X_d`` unseen (at ``dt`` = 3 s a run
    that crosses the set is judged safe). Any input of the box moves a state at a node at
    most ``max |F_k(x, u)|`` per unit time on axis ``k`` (the maximum over the box's vertices,
    :func:`densafe.engine.max_node_speed`); the step must keep that below
    ``MAX_STEP_CELLS`` = 1/2 of the grid spacing on every axis (the rule of the synthesis'
    own trajectory check).

    Returns
    -------
    float
        The largest step that passes.

    Raises
    ------
    ValueError
        Naming ``name``, the axis, and the largest ``dt`` that works.
    """
    from densafe.engine import max_node_speed

    fmax = max_node_speed(problem, grid)
    if not np.all(np.isfinite(fmax)):
        k = int(np.argmax(~np.isfinite(fmax)))
        raise InvalidInput(f"`{name}`: the dynamics are not finite at some grid node (axis {k}),"
                         " so no step can be bounded: check problem(params).dynamics")
    moving = fmax > 0
    if not moving.any():
        return math.inf
    cells = MAX_STEP_CELLS * np.asarray(grid.spacing, dtype=float)
    best = float(np.min(cells[moving] / fmax[moving]))
    need = fmax * float(dt) / cells
    if np.any(need > 1.0 + 1e-12):
        k = int(np.argmax(need))
        raise InvalidInput(
            f"`{name}` = {dt:g} s is too coarse to resolve the danger set: on axis {k} the "
            f"dynamics move up to {fmax[k]:.4g} per s at the grid nodes (some input of the "
            f"box), {fmax[k] * dt:.4g} in one RK4 step, more than half the grid spacing "
            f"{grid.spacing[k]:.4g}; use `{name}` <= {0.999 * best:.3g}")
    return best


def _compiled_ok(problem: SafeControlProblem, controller: Any, compiled: CompiledSystem | None,
                 nominal: Any, n: int, grid: Grid | None = None) -> bool:
    if compiled is None:
        return False
    cost = problem.cost
    if not (isinstance(cost, QuadraticCost) and cost.state_cost is None):
        return False
    if not (controller is nominal or (isinstance(controller, GridPolicy)
                                      and controller.grid.ndim == n
                                      and controller.n_inputs == problem.u_lo.size)):
        return False
    box = grid if grid is not None else (controller.grid if isinstance(controller, GridPolicy)
                                         else None)
    return _reference_is_compiled(cost, compiled, n, box)


#: States of the box on which a cost's reference is compared with the compiled nominal.
REFERENCE_CHECK_STATES = 512


def _reference_is_compiled(cost: QuadraticCost, compiled: CompiledSystem, n: int,
                           box: Grid | None) -> bool:
    """Whether the compiled kernel computes ``cost``'s reference: none (zero), or one equal
    to the compiled nominal on :data:`REFERENCE_CHECK_STATES` states of ``box`` (uniform,
    fixed seed; the standard normal cube without a box) to 1e-12 relative.

    The kernel evaluates the cost against ``compiled.nominal``; a cost whose reference is
    something else (a zero reference, another controller) must not be reported as if it
    were eq. (26) with u0: it runs in the vectorized engine instead.
    """
    if cost.reference is None:
        return True
    rng = np.random.default_rng(20261219)
    if box is not None:
        lo, hi = np.asarray(box.lo, float), np.asarray(box.hi, float)
        xs = lo[:, None] + (hi - lo)[:, None] * rng.random((n, REFERENCE_CHECK_STATES))
    else:
        xs = rng.standard_normal((n, REFERENCE_CHECK_STATES))
    try:
        ref = np.asarray(cost.reference(xs), dtype=float).reshape(-1, xs.shape[1])
    except Exception:  # noqa: BLE001 - a reference that cannot take a batch: not comparable
        return False
    p = np.ascontiguousarray(compiled.p, dtype=float)
    mine = np.empty_like(ref)
    out = np.empty(ref.shape[0])
    for j in range(xs.shape[1]):
        compiled.nominal(np.ascontiguousarray(xs[:, j]), p, out)
        mine[:, j] = out
    return bool(np.all(np.abs(ref - mine) <= 1e-12 * np.maximum(1.0, np.abs(ref))))


def _run_compiled(problem: SafeControlProblem, controller: Any, compiled: CompiledSystem,
                  x0: Array, dt: float, n_steps: int, grid: Grid | None, clip: bool,
                  goal: RunJudge) -> RunSummary:
    n, N = x0.shape
    m = problem.u_lo.size
    box = grid if grid is not None else (controller.grid if isinstance(controller, GridPolicy)
                                         else None)
    if isinstance(controller, GridPolicy):
        g = controller.grid
        table = np.ascontiguousarray(controller.table.reshape(m, -1))
        lo, dx, shape, strides, periodic = g.kernel_constants()
        use_grid = True
        commit = controller.mode == "commit"
        gap = np.ascontiguousarray(controller.commit_gap(), dtype=float)
    else:
        table = np.zeros((m, 1))
        lo, dx = np.zeros(n), np.ones(n)
        shape = strides = np.ones(n, dtype=np.int64)
        periodic = np.zeros(n, dtype=np.bool_) if box is None else \
            np.asarray(box.periodic, dtype=np.bool_)
        use_grid = False
        commit = False
        gap = np.full(m, np.inf)
    if box is None:
        blo, bhi = np.full(n, -np.inf), np.full(n, np.inf)
        per = np.zeros(n, dtype=np.bool_)
    else:
        blo, bhi = np.asarray(box.lo, float), np.asarray(box.hi, float)
        per = np.asarray(box.periodic, dtype=np.bool_)
    if use_grid and not np.array_equal(per, periodic):
        raise InvalidInput("`grid` and the policy's grid disagree on which axes are periodic")
    cost = problem.cost
    assert isinstance(cost, QuadraticCost)
    clear, c = np.empty(N), np.empty(N)
    flags = np.zeros((N, 4), dtype=np.int8)
    t_un, t_left, final = np.empty(N), np.empty(N), np.empty((n, N))
    x = np.ascontiguousarray(wrap_periodic(np.asarray(x0, float), box))
    _mc_kernel(use_grid, compiled.rhs, compiled.nominal, compiled.distance,
               np.ascontiguousarray(compiled.p, dtype=float), x, float(dt), int(n_steps),
               table, lo, dx, shape, strides, per, commit, gap, blo, bhi, bool(clip),
               np.ascontiguousarray(problem.u_lo), np.ascontiguousarray(problem.u_hi),
               np.ascontiguousarray(cost.R), cost.reference is not None, float(problem.kappa),
               clear, c, flags, t_un, t_left, final)
    div = flags[:, 3] > 0
    side = exit_side(x, box)  # the runs starting outside the box
    t_left = np.where(side >= 0, 0.0, t_left)
    side = np.where(side >= 0, side, flags[:, 2].astype(np.int64) - 1)
    left = (flags[:, 2] > 0) | outside_grid(x, box)
    return RunSummary(clearance=clear, unsafe=flags[:, 0] > 0, start_unsafe=flags[:, 1] > 0,
                      left_grid=left, diverged=div, goal=goal.at_goal(final) & ~div,
                      t_unsafe=t_un, cost=c, final=final, left_side=side, t_left=t_left)


def simulate(
    problem: SafeControlProblem,
    controller: Callable[[Array], Array],
    x0: ArrayLike,
    *,
    dt: float,
    horizon: float,
    grid: Grid | None = None,
    danger: Callable[[Array], Any] | None = None,
    distance: Callable[[Array], Any] | None = None,
    goal: Callable[[Array], Any] | None = None,
    goal_mode: str = "final",
    compiled: CompiledSystem | None = None,
    nominal: Callable[[Array], Array] | None = None,
    clip_input: bool = True,
    engine: str = "auto",
) -> RunSummary:
    """Per-run summaries of the closed loop ``x' = F(x, u(x))`` from given initial states.

    Parameters
    ----------
    problem : SafeControlProblem
        Dynamics, cost (for the discounted cost), ``kappa`` and the input box.
    controller : callable
        ``u(x)``, state-first ``(n, N) -> (m, N)``.
    x0 : array_like, shape (n, N)
    dt, horizon : float
        RK4 step and horizon.
    grid : Grid, optional
        Its periodic axes wrap after each step; leaving its box on a bounded axis is
        counted (``left_grid``).
    danger, distance : callable, optional
        The exact danger test and signed distance (defaults: ``problem.danger`` and
        ``problem.distance``; ``problem.danger`` may carry a grid margin).
    goal : callable, optional
        Goal test of states; judged on the final state (``goal_mode="final"``) or at any
        step (``"ever"``).
    compiled, nominal :
        The system's :class:`CompiledSystem` and its nominal controller: with both, a
        :class:`GridPolicy` or ``nominal`` itself runs in the compiled engine.
    clip_input : bool
        Clip the applied input to ``[u_lo, u_hi]``.
    engine : {"auto", "compiled", "vectorized"}

    Returns
    -------
    RunSummary
    """
    if not isinstance(problem, SafeControlProblem):
        raise InvalidArgumentType("`problem` must be a SafeControlProblem")
    if not callable(controller):
        raise InvalidArgumentType("`controller` must be callable u(x)")
    if engine not in ENGINES:
        raise InvalidInput(f"`engine` must be one of {ENGINES}, got {engine!r}")
    xa = np.asarray(x0, dtype=float)
    n = problem.supply.ndim
    if xa.ndim != 2 or xa.shape[0] != n:
        raise InvalidInput(f"`x0` must have shape ({n}, N), got {xa.shape}")
    if grid is not None and grid.ndim != n:
        raise InvalidInput(f"`grid` has {grid.ndim} axes but the problem {n} states")
    n_steps = step_count(dt, horizon)
    dist = problem.distance if distance is None else distance
    dang = danger
    if dang is None and dist is None:
        dang = problem.danger
    judge = RunJudge(dang, dist, goal, goal_mode)
    fast = _compiled_ok(problem, controller, compiled, nominal, n, grid)
    if engine == "compiled" and not fast:
        raise InvalidInput("`engine`='compiled' needs `compiled`, a QuadraticCost without state "
                         "cost whose reference is none or the compiled nominal, and a "
                         "GridPolicy or the `nominal` controller")
    if fast and engine != "vectorized" and goal_mode == "final":
        assert compiled is not None
        return _run_compiled(problem, controller, compiled, xa, dt, n_steps, grid, clip_input,
                             judge)
    return _vectorized(problem, controller, xa, dt, n_steps, grid, judge, clip_input)


def trajectories(
    problem: SafeControlProblem,
    controller: Callable[[Array], Array],
    x0: ArrayLike,
    *,
    dt: float,
    horizon: float,
    grid: Grid | None = None,
    n_records: int = 400,
    clip_input: bool = True,
) -> tuple[Array, Array, Array]:
    """Recorded closed-loop runs for figures (RK4, periodic axes wrapped).

    Returns
    -------
    t : ndarray, shape (T,)
    x : ndarray, shape (T, n, N)
    u : ndarray, shape (T, m, N)
        The applied input at the recorded states. A run that becomes non-finite stops
        there (NaN afterwards).
    """
    t, runs = trajectories_many(problem, [controller], x0, dt=dt, horizon=horizon, grid=grid,
                                n_records=n_records, clip_input=clip_input)
    return t, runs[0][0], runs[0][1]


def trajectories_many(
    problem: SafeControlProblem,
    controllers: Sequence[Callable[[Array], Array]],
    x0: ArrayLike,
    *,
    dt: float,
    horizon: float,
    grid: Grid | None = None,
    n_records: int = 400,
    clip_input: bool = True,
) -> tuple[Array, list[tuple[Array, Array]]]:
    """:func:`trajectories` of several controllers from the same initial states, in one
    batch: each step advances the runs of every controller at once (one call of the
    dynamics for all), so the per-step overhead of the vectorized RK4 is paid once.

    Every operation of the step acts on each run (column) alone, so each controller's
    runs are those of its own :func:`trajectories` call bit for bit.

    Parameters
    ----------
    problem : SafeControlProblem
    controllers : sequence of callables
        ``u(x)``, state-first ``(n, K) -> (m, K)``; each gets only its own runs.
    x0 : array_like, shape (n, N) or (n,)
    dt, horizon, grid, n_records, clip_input :
        As :func:`trajectories`.

    Returns
    -------
    t : ndarray, shape (T,)
    runs : list of ``(x, u)``
        Per controller, in order: ``x`` (T, n, N) and ``u`` (T, m, N) as
        :func:`trajectories` returns them.
    """
    xa = np.array(x0, dtype=float)
    if xa.ndim == 1:
        xa = xa[:, None]
    ctrls = list(controllers)
    if not ctrls:
        raise InvalidInput("`controllers` must name at least one controller")
    for j, c in enumerate(ctrls):
        if not callable(c):
            raise InvalidArgumentType(f"`controllers[{j}]` must be callable")
    n_steps = step_count(dt, horizon)
    every = max(1, n_steps // max(1, int(n_records)))
    N, C = xa.shape[1], len(ctrls)
    m = problem.u_lo.size
    loops = [_closed_loop(problem, c, clip_input)[0] for c in ctrls]

    def pol_all(x: Array) -> Array:
        # the input of every run of the batch, each controller on its own columns
        if C == 1:
            return loops[0](x)
        u = np.empty((m, C * N))
        for j, pj in enumerate(loops):
            u[:, j * N:(j + 1) * N] = pj(x[:, j * N:(j + 1) * N])
        return u

    def pol_masked(x: Array, ok: NDArray[np.bool_]) -> Array:
        # the input at the runs ``ok`` of the whole batch ``x``, NaN at the others
        if ok.all():
            return pol_all(x)
        u = np.full((m, C * N), np.nan)
        for j, pj in enumerate(loops):
            idx = j * N + np.flatnonzero(ok[j * N:(j + 1) * N])
            if idx.size:
                u[:, idx] = pj(x[:, idx])
        return u

    def f(x: Array) -> Array:
        return np.asarray(problem.dynamics(x, pol_all(x)), dtype=float)

    x = wrap_periodic(np.tile(xa, (1, C)), grid)
    ts, xs, us = [0.0], [x.copy()], [pol_all(x)]
    for k in range(1, n_steps + 1):
        with np.errstate(all="ignore"):
            x = rk4_step(f, x, dt)
        x = np.where(np.isfinite(x), x, np.nan)
        x[:, ~np.all(np.isfinite(x), axis=0)] = np.nan
        x = wrap_periodic(x, grid)
        if k % every == 0:
            ts.append(k * dt)
            xs.append(x.copy())
            us.append(pol_masked(x, np.all(np.isfinite(x), axis=0)))
    X, U = np.stack(xs), np.stack(us)
    runs = [(X[:, :, j * N:(j + 1) * N].copy(), U[:, :, j * N:(j + 1) * N].copy())
            for j in range(C)]
    return np.asarray(ts), runs


def summarize_runs(name: str, r: RunSummary, has_distance: bool, has_goal: bool,
                   engine: str, wall: float) -> ControllerReport:
    """A controller's :class:`ControllerReport` from its runs' :class:`RunSummary`."""
    n = r.unsafe.size
    k = int(r.unsafe.sum())
    cl = r.clearance
    fin = cl[np.isfinite(cl)]
    return ControllerReport(
        name=name, n_runs=n, n_unsafe=k, frac_unsafe=k / n,
        unsafe_upper95=clopper_pearson(k, n)[1],
        n_start_unsafe=int(r.start_unsafe.sum()), n_diverged=int(r.diverged.sum()),
        n_left_grid=int(r.left_grid.sum()),
        clearance_median=float(np.median(fin)) if has_distance and fin.size else None,
        clearance_worst=float(fin.min()) if has_distance and fin.size else None,
        goal_fraction=float(r.goal.mean()) if has_goal else None,
        mean_cost=float(r.cost.mean()),
        cost_sem=float(r.cost.std(ddof=1) / math.sqrt(n)) if n > 1 else 0.0,
        engine=engine, wall_s=wall, left_grid_where=left_grid_where(r),
    )


def left_grid_where(r: RunSummary) -> list[dict[str, Any]]:
    """Where the runs of ``r`` first left the grid's box, per axis and side, most runs
    first (:attr:`ControllerReport.left_grid_where`)."""
    out = []
    for code in np.unique(r.left_side[r.left_side >= 0]):
        on = r.left_side == code
        first = on & r.unsafe & (r.t_unsafe >= 0) & (r.t_unsafe < r.t_left)
        out.append({"axis": int(code // 2), "side": "hi" if code % 2 else "lo",
                    "runs": int(on.sum()), "unsafe": int((on & r.unsafe).sum()),
                    "unsafe_first": int(first.sum())})
    out.sort(key=lambda e: (-int(e["runs"]), int(e["axis"]), str(e["side"])))
    return out


class VerifyOptions(Protocol):
    """What :func:`verify` reads of its ``settings``: the fields of
    :class:`densafe.scenario.VerifySettings` (the scenario's ``[verify]``)."""

    @property
    def samples(self) -> int: ...
    @property
    def seed(self) -> int: ...
    @property
    def dt(self) -> float: ...
    @property
    def horizon(self) -> float: ...
    @property
    def chunk(self) -> int: ...
    @property
    def clip_input(self) -> bool: ...


#: :func:`verify`'s defaults where neither a keyword nor ``settings`` gives the option.
VERIFY_DEFAULTS: dict[str, Any] = {"samples": 10_000, "seed": 0, "clip_input": True,
                                   "chunk": 2_000}


def _verify_options(settings: VerifyOptions | None, **given: Any) -> dict[str, Any]:
    """The options of :func:`verify`: each keyword given, else ``settings``' field, else
    :data:`VERIFY_DEFAULTS` (``dt`` and ``horizon`` have none: one of the two must say)."""
    if settings is not None and not all(hasattr(settings, k) for k in given):
        raise InvalidArgumentType("`settings` must be a densafe.scenario.VerifySettings (with "
                                  f"the fields {', '.join(given)}), got "
                                  f"{type(settings).__name__}")
    out = {}
    for key, v in given.items():
        if v is None and settings is not None:
            v = getattr(settings, key)
        if v is None:
            if key not in VERIFY_DEFAULTS:
                raise InvalidArgumentType(f"verify() needs `{key}` (or `settings`)")
            v = VERIFY_DEFAULTS[key]
        out[key] = v
    return out


def verify(
    problem: SafeControlProblem,
    controllers: Callable[[Array], Array] | Mapping[str, Callable[[Array], Array]],
    *,
    settings: VerifyOptions | None = None,
    samples: int | None = None,
    seed: int | None = None,
    dt: float | None = None,
    horizon: float | None = None,
    grid: Grid | None = None,
    nominal: Callable[[Array], Array] | None = None,
    danger: Callable[[Array], Any] | None = None,
    distance: Callable[[Array], Any] | None = None,
    goal: Callable[[Array], Any] | None = None,
    goal_mode: str = "final",
    compiled: CompiledSystem | None = None,
    clip_input: bool | None = None,
    chunk: int | None = None,
    engine: str = "auto",
    progress: bool = False,
) -> VerificationReport:
    """Monte Carlo check of controllers from ``samples`` initial states drawn from ``phi_+``.

    Parameters
    ----------
    problem : SafeControlProblem
    controllers : callable or mapping of str to callable
        ``u(x)``, state-first ``(n, N) -> (m, N)``, e.g. ``{"u*": result.controller()}``.
        A single callable is named ``"policy"``.
    settings : VerifySettings, optional
        The scenario's ``[verify]`` (:class:`densafe.scenario.VerifySettings`): its
        ``samples``, ``seed``, ``dt``, ``horizon``, ``chunk`` and ``clip_input``. A keyword
        given beside it replaces its field; without it, the keywords say (``dt`` and
        ``horizon`` then must be given).
    samples, seed : int
        Runs per controller (the same initial states for every controller) and the seed of
        their draw (default 10000 and 0).
    dt, horizon : float
        RK4 step and horizon.
    grid : Grid, optional
        Periodic axes wrap; exits from its box are counted.
    nominal : callable, optional
        The nominal controller ``u0``; reported as ``"u0"`` unless a controller has that
        name already.
    danger, distance, goal, goal_mode, compiled, clip_input, engine :
        As :func:`simulate`.
    chunk : int
        Runs simulated at once (memory, and the progress bar's unit; default 2000).
    progress : bool
        A tqdm bar over the runs.

    Returns
    -------
    VerificationReport

    Examples
    --------
    ``verify(problem, {"u*": policy}, dt=0.01, horizon=10.0, samples=1000, seed=0)`` and
    ``verify(problem, {"u*": policy}, settings=VerifySettings(dt=0.01, horizon=10.0,
    samples=1000, seed=0))`` run the same check. The defaults differ where the scenario's
    do: ``VerifySettings().seed`` is 12345, the keyword's default 0.
    """
    opts = _verify_options(settings, samples=samples, seed=seed, dt=dt, horizon=horizon,
                           clip_input=clip_input, chunk=chunk)
    samples, seed, dt, horizon = opts["samples"], opts["seed"], opts["dt"], opts["horizon"]
    clip_input, chunk = opts["clip_input"], opts["chunk"]
    check_size(samples, problem.supply.ndim, problem.u_lo.size, dt=dt, horizon=horizon,
               chunk=chunk)
    ctrls: dict[str, Callable[[Array], Array]]
    if isinstance(controllers, Mapping):
        ctrls = dict(controllers)
    elif callable(controllers):
        ctrls = {"policy": controllers}
    else:
        raise InvalidArgumentType(
            "`controllers` must be callable or a mapping of names to callables")
    for nm, c in ctrls.items():
        if not callable(c):
            raise InvalidArgumentType(f"`controllers[{nm!r}]` must be callable")
    if nominal is not None and "u0" not in ctrls:
        ctrls["u0"] = nominal
    x0 = problem.supply.sample(int(samples), np.random.default_rng(seed))
    dist = problem.distance if distance is None else distance
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(ctrls) * int(samples), desc="verify", unit="run",
                   dynamic_ncols=True)
    reports = {}
    summaries: dict[str, RunSummary] = {}
    try:
        for nm, c in ctrls.items():
            t0 = time.perf_counter()
            eng = ("compiled" if engine != "vectorized" and goal_mode == "final"
                   and _compiled_ok(problem, c, compiled, nominal, x0.shape[0], grid)
                   else "vectorized")
            if bar is not None:
                bar.set_postfix(controller=nm, engine=eng, refresh=False)
            sim = functools.partial(
                simulate, problem, c, dt=dt, horizon=horizon, grid=grid, danger=danger,
                distance=dist, goal=goal, goal_mode=goal_mode, compiled=compiled,
                nominal=nominal, clip_input=clip_input,
                engine="vectorized" if eng == "vectorized" else "compiled")
            res = _in_chunks(sim, x0, int(chunk), _threads() if eng == "compiled" else 1, bar)
            summaries[nm] = res
            reports[nm] = summarize_runs(nm, res, dist is not None, goal is not None, eng,
                                     time.perf_counter() - t0)
    finally:
        if bar is not None:
            bar.close()
    return VerificationReport(controllers=reports, samples=int(samples), seed=int(seed),
                              dt=float(dt), horizon=float(horizon), kappa=float(problem.kappa),
                              clip_input=bool(clip_input),
                              liveness=liveness(summaries) if goal is not None else None)
