"""Batch rollouts: many closed-loop trajectories simulated together (the KDE's simulator).

All ``N`` trajectories advance in one state array of shape ``(n, N)``; there is no Python
loop over trajectories. Three engines (``engine=`` of :func:`rollout`):

``"compiled"``
    The closed loop ``F(x, u(x))`` of a :class:`ClosedLoop` whose policy is a
    :class:`~densafe.policy.GridPolicy` and whose dynamics come with a compiled right-hand
    side (``closed_loop(F, policy, compiled=system.compiled(params))``): RK4 (or Euler),
    the policy's multilinear interpolation, the periodic wrap and the finiteness test run
    in one numba kernel, trajectory by trajectory over a block of steps, so the few table
    cells a trajectory visits stay in cache. Trajectories are independent: with more than
    one numba thread (``NUMBA_NUM_THREADS``, ``numba.set_num_threads``) the kernel, which
    runs without the GIL, advances ranges of trajectories on that many Python threads
    (:func:`densafe.tasks.run_tasks`), with the same results bit for bit, whatever
    the thread count.
``"buffered"``
    A :class:`ClosedLoop` with a grid policy and plain numpy dynamics: the policy in one
    compiled pass per stage, ``F`` vectorized, the RK4 stages in preallocated buffers.
``"generic"``
    Any vectorized ``f(x)`` or black-box ``step``: numpy over the batch, one Python
    iteration per step.

``"auto"`` (default) takes the first that applies. All three test the danger set at every
substep and raise :class:`RolloutError` on the first non-finite state.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numba
import numpy as np
from numpy.typing import ArrayLike, NDArray

from densafe._jitcache import cached
from densafe.density.kde import deposit
from densafe.errors import InvalidArgumentType, InvalidInput, SolverFailure
from densafe.grid import Grid, cell_corners, corner_sum, off_lattice
from densafe.integrators import euler_step, rk4_stage, rk4_step, rk4_update
from densafe.policy import OUTSIDE_MODES, GridPolicy
from densafe.resources import check_memory, check_steps
from densafe.tasks import run_tasks, thread_count

__all__ = [
    "ClosedLoop", "ENGINES", "Rollout", "RolloutError", "rollout", "closed_loop",
    "horizon_steps",
]

Array = NDArray[np.float64]
ClosedLoopFn = Callable[[Array], Array]
StepFunction = Callable[[Array, float], Array]
StateMap = Callable[[Array], Array]
DangerTest = Callable[[Array], NDArray[np.bool_]]


class RolloutError(SolverFailure, ValueError):
    """A trajectory became non-finite.

    Attributes
    ----------
    trajectory : int
        Index of the first offending trajectory (offset by ``index_offset`` of
        :func:`rollout`).
    time : float
        Time of the first non-finite state.
    """

    def __init__(self, trajectory: int, time: float, state: Array) -> None:
        self.trajectory = int(trajectory)
        self.time = float(time)
        self.state = state
        super().__init__(
            f"rollout: trajectory {self.trajectory} became non-finite at t = {self.time:.6g} "
            f"(state {np.array2string(state, precision=4)})"
        )


@dataclass(frozen=True, eq=False)
class Rollout:
    """Recorded states of a batch of trajectories.

    Attributes
    ----------
    times : ndarray, shape (R,)
        Recording times ``j * record_every * t_s``.
    states : ndarray, shape (R, n, N)
        ``states[j, :, i]`` is trajectory ``i`` at ``times[j]``.
    t_s : float
        Sampling interval of the simulation (one step of :func:`rollout`).
    record_every : int
        Steps between recorded states.
    entered_danger : ndarray of bool, shape (N,), or None
        Whether trajectory ``i`` was in the danger set at some simulated state (every
        integrator substep, recorded or not, and the initial state); None when
        :func:`rollout` got no ``danger`` test.
    first_danger_time : ndarray, shape (N,), or None
        Time of the first simulated state in the danger set, ``inf`` where never.
    engine : str
        The engine that ran (``"compiled"``, ``"buffered"`` or ``"generic"``).
    """

    times: Array
    states: Array
    t_s: float
    record_every: int = 1
    entered_danger: NDArray[np.bool_] | None = None
    first_danger_time: Array | None = None
    engine: str = "generic"

    @property
    def n_danger(self) -> int | None:
        """Number of trajectories that entered the danger set (None without a test)."""
        return None if self.entered_danger is None else int(self.entered_danger.sum())

    @property
    def n_trajectories(self) -> int:
        return int(self.states.shape[2])

    @property
    def final(self) -> Array:
        """States at the last recorded time, shape ``(n, N)``."""
        result: Array = self.states[-1]
        return result


def horizon_steps(kappa: float, t_s: float, tol: float = 1e-3) -> int:
    """Smallest ``M`` with ``exp(-kappa * M * t_s) < tol`` (the KDE horizon, Sec. IV)."""
    if not kappa > 0:
        raise InvalidInput(f"`kappa` must be positive, got {kappa}")
    if not t_s > 0:
        raise InvalidInput(f"`t_s` must be positive, got {t_s}")
    if not 0 < tol < 1:
        raise InvalidInput(f"`tol` must lie in (0, 1), got {tol}")
    M = math.floor(-math.log(tol) / (kappa * t_s)) + 1
    while math.exp(-kappa * M * t_s) >= tol:  # guard against rounding at the boundary
        M += 1
    return M


#: The engines of :func:`rollout` (module docstring).
ENGINES = ("auto", "compiled", "buffered", "generic")
#: Bytes of the block of states an engine hands back per call (bounds memory, whatever
#: the horizon), and its most sampling intervals.
BLOCK_BYTES = 1 << 25
BLOCK_STEPS = 64


@dataclass(frozen=True, eq=False)
class ClosedLoop:
    """The closed loop ``f(x) = F(x, policy(x))``, state-first ``(n, N) -> (n, N)``.

    Made by :func:`closed_loop`. Callable like any ``f(x)``; :func:`rollout` reads its parts
    to run a fused engine when ``policy`` is a :class:`~densafe.policy.GridPolicy`.

    Attributes
    ----------
    dynamics : callable
        ``F(x, u)``.
    policy : callable
        ``u(x)``, state-first, returning ``(m, *b)`` (or ``b`` for a single input).
    compiled : (rhs, p) or None
        A compiled right-hand side ``rhs(x (n,), u (m,), p, out (n,))`` (``@numba.njit``)
        equal to ``F``, and its parameter array ``p``.
    """

    dynamics: Callable[[Array, Array], Array]
    policy: Callable[[Array], Array]
    compiled: tuple[Any, Array] | None = None

    def __call__(self, x: Array) -> Array:
        u = np.asarray(self.policy(x), dtype=float)
        if u.ndim == x.ndim - 1:
            u = u[None]
        return np.asarray(self.dynamics(x, u), dtype=float)


def _compiled_parts(compiled: Any) -> tuple[Any, Array]:
    if isinstance(compiled, tuple) and len(compiled) == 2:
        rhs, p = compiled
    elif hasattr(compiled, "rhs") and hasattr(compiled, "p"):
        rhs, p = compiled.rhs, compiled.p
    else:
        raise InvalidArgumentType(
            "`compiled` must be a (rhs, p) pair or an object with `rhs` and `p` "
            f"(densafe.verify.CompiledSystem), got {type(compiled).__name__}"
        )
    if not hasattr(rhs, "py_func"):
        raise InvalidArgumentType("`compiled` rhs must be a @numba.njit function rhs(x, u, p, out)")
    pa = np.ascontiguousarray(np.asarray(p, dtype=float))
    if pa.ndim != 1:
        raise InvalidInput(f"`compiled` p must be a 1-D parameter array, got shape {pa.shape}")
    return rhs, pa


def closed_loop(
    dynamics: Callable[[Array, Array], Array],
    policy: Callable[[Array], Array],
    *,
    compiled: Any = None,
) -> ClosedLoop:
    """The closed loop ``f(x) = F(x, policy(x))``, state-first ``(n, N) -> (n, N)``.

    Parameters
    ----------
    dynamics : callable
        ``F(x, u)``, state-first.
    policy : callable
        Any state-first feedback (e.g. a :class:`~densafe.GridPolicy`) returning
        ``(m, *b)``; a policy returning shape ``b`` is read as a single input.
    compiled : CompiledSystem or (rhs, p), optional
        The same ``F`` as a ``@numba.njit`` function ``rhs(x, u, p, out)`` (a system
        module's ``compiled(params)`` gives one, e.g. the Segway's). With a grid policy it
        lets :func:`rollout` run the whole step in one compiled kernel.

    Returns
    -------
    ClosedLoop
    """
    if not callable(dynamics):
        raise InvalidArgumentType("`dynamics` must be callable F(x, u)")
    if not callable(policy):
        raise InvalidArgumentType("`policy` must be callable u(x)")
    parts = None if compiled is None else _compiled_parts(compiled)
    return ClosedLoop(dynamics, policy, parts)


_METHODS = {"rk4": rk4_step, "euler": euler_step}


# ------------------------------------------------------------------ compiled engine
#: Fewest trajectories per task of the threaded compiled engine (the tasks of one kernel
#: call are handed to the threads one by one, about four per thread).
TASK_TRAJECTORIES = 32
#: Threads of the compiled engine: None takes ``numba.get_num_threads()``
#: (``NUMBA_NUM_THREADS``, ``numba.set_num_threads``; 1 runs the kernel in the calling
#: thread alone), False one, True at least two (to exercise the threaded path anywhere).
#: Results are the same bit for bit whatever the count.
PARALLEL: bool | None = None


def _threads(N: int) -> int:
    """Threads for a compiled-engine call on ``N`` trajectories (at most one per
    :data:`TASK_TRAJECTORIES`)."""
    return max(1, min(thread_count(PARALLEL), N // TASK_TRAJECTORIES))


def _make_fused(ndim: int, euler_method: bool, kde: bool = False) -> Any:
    """The fused kernel with the state dimension a compile-time constant
    and the number of stages compile-time constants (its small loops then unroll).

    ``kde=True`` compiles the same kernel with the KDE's work done as the trajectory runs
    (:class:`FusedKde`: the danger test by a compiled distance at every substep, the
    samples scattered onto the density grid, the sampling-interval check and the masses
    outside the box at every interval end); with ``kde=False`` those branches are pruned
    at compile time (``dist`` and ``kx`` are then omitted)."""
    NDIM = ndim
    NCORNER = 1 << ndim
    NSTAGE = 1 if euler_method else 4
    KDE = bool(kde)

    @numba.njit(error_model="numpy", nogil=True)
    def kernel(rhs, p, X, s0, nsub, substeps, h, table, lo, dx, shape, strides, per, blo,  # type: ignore[no-untyped-def]
               bhi, mode, wrap_on, wlo, wL, wper, every, out, bad, ostep, ostate, i0, i1,
               dist=None, kx=None):
        """Advance the columns ``i0 .. i1 - 1`` of ``X`` (n, N) by ``nsub`` substeps of
        RK4/Euler, in place, one trajectory after the other (without the GIL: threads may
        run it on disjoint column ranges at once).

        The policy is the grid table ``table`` (m, nodes), interpolated multilinearly with
        the arithmetic of :func:`densafe.grid.interp_many` (periodic axes wrap, bounded ones
        clamp; its inlined pieces :func:`~densafe.grid.cell_corners` and
        :func:`~densafe.grid.corner_sum`, so the engines agree bit for bit), with its
        out-of-box modes (0 clamp, 1 nan, 2 raise: the trajectory stops, ``ostep[i]`` is the
        substep and ``ostate[:, i]`` the offending stage state). A call per stage that is not
        inlined (4 scratch allocations and the argument reference counts) would cost about
        as much as the rest of the step.
        ``s0`` is the global substep count at entry (a multiple of ``every``). The state after
        global substep ``g`` is written to ``out[:, i, (g - s0) // every - 1]`` when
        ``g % every == 0``; at every sampling-interval end (``g % substeps == 0``) a non-finite
        state stops the trajectory and sets ``bad[i] = g``. Trajectory ``i`` reads and
        writes only its own slots, so ranges may run in any order, on any thread.

        With ``KDE`` (``kx``: see :meth:`_Stepper.advance_kde`), ``out`` (n, N, k) and
        ``uout`` (m, N, k) receive, when ``rec``, the state at the start of each of the
        call's ``k`` intervals and the policy's input there (the first stage's, the
        interpolation of :class:`~densafe.policy.GridPolicy` bit for bit); at every
        substep ``dist(x, p) < 0`` (when ``dang``) marks the trajectory as in danger
        (``entered``, ``first``: the time, as the numpy test computes it); at every
        interval end ``j`` the sample ``x`` of mass
        ``tw[i] m[j]`` is deposited on ``tout`` (:func:`densafe.density.kde.deposit`, its
        outflow added to ``gacc[0]``), its masses below/above the box to ``omass``/``ofar``,
        and a step ``|x - x_prev|`` longer than ``hlim`` on an axis with an end near the box
        is recorded in ``vj``/``vk``/``vm`` (its first per trajectory). ``s0 == 0`` also
        deposits the initial state (``j = 0``). Only the group's own table and
        accumulators are written: tasks on other tables may run at once.
        """
        n = NDIM
        m = table.shape[0]
        ncorner = NCORNER
        x = np.empty(n)
        xs = np.empty(n)
        xs2 = xs.reshape((n, 1))  # the stage state as a column (cell_corners)
        k1 = np.empty(n)
        k2 = np.empty(n)
        k3 = np.empty(n)
        k4 = np.empty(n)
        u = np.empty(m)
        frac = np.empty(n)
        stp = np.empty(n, np.int64)
        w = np.empty(ncorner)
        off = np.empty(ncorner, np.int64)
        hh = 0.5 * h
        h6 = h / 6.0
        nstage = NSTAGE
        if KDE:
            (dang, entered, first, t_s, klo, kdx, kshape, kstrides, kper, kh, masses, tw,
             tout, gacc, omass, ofar, khi, near_lo, near_hi, hlim, period, vj, vk, vm,
             rec, uout) = kx
            Lk = 1
            for a in range(n):
                La = int(2.0 * kh[a] / kdx[a]) + 3
                if La > Lk:
                    Lk = La
            wbuf = np.zeros((n, Lk))
            ibuf = np.zeros((n, Lk), np.int64)
            cnt = np.zeros(n, np.int64)
            idx = np.zeros(max(n - 2, 0) + 1, np.int64)
            pw = np.empty(max(n - 2, 0) + 1)
            poff = np.empty(max(n - 2, 0) + 1, np.int64)
            x2 = x.reshape((n, 1))  # the state as a column, the sample of deposit
            wone = np.empty(1)  # its mass
            noterm = np.empty(0)  # deposit returns the outflow
            prev = np.empty(n)
        for i in range(i0, i1):
            for a in range(n):
                x[a] = X[a, i]
            if KDE:
                for a in range(n):
                    prev[a] = x[a]
                if s0 == 0:  # the sample at t = 0 (its danger test is the caller's)
                    wj = tw[i] * masses[0]
                    wone[0] = wj
                    gacc[0] += deposit(x2, wone, 0, 1, klo, kdx, kshape, kstrides, kper, kh,
                                       True, tout, 0, kshape[0], noterm, wbuf, ibuf, cnt, idx,
                                       pw, poff)
                    for a in range(n):
                        if not kper[a]:
                            if x[a] < klo[a]:
                                omass[a, 0] += wj
                                ofar[a, 0] = min(ofar[a, 0], x[a])
                            if x[a] > khi[a]:
                                omass[a, 1] += wj
                                ofar[a, 1] = max(ofar[a, 1], x[a])
            stopped = False
            for s in range(1, nsub + 1):
                for st in range(nstage):
                    if st == 0:  # (Euler: this stage only)
                        for a in range(n):
                            xs[a] = x[a]
                    elif st == 1:  # a literal stage per branch: 1.05x faster than one loop
                        for a in range(n):
                            xs[a] = rk4_stage(1, x[a], k1[a], k2[a], k3[a], hh, h)
                    elif st == 2:
                        for a in range(n):
                            xs[a] = rk4_stage(2, x[a], k1[a], k2[a], k3[a], hh, h)
                    else:
                        for a in range(n):
                            xs[a] = rk4_stage(3, x[a], k1[a], k2[a], k3[a], hh, h)
                    # u(xs): GridPolicy's modes, then interp_many's arithmetic (inlined)
                    finite = True
                    outside = False
                    for a in range(n):
                        v = xs[a]
                        if off_lattice(v, lo[a], dx[a], per[a]):
                            finite = False
                            outside = True
                        elif v < blo[a] or v > bhi[a]:
                            outside = True
                    if outside and mode == 2:
                        ostep[i] = s0 + s
                        for a in range(n):
                            ostate[a, i] = xs[a]
                        stopped = True
                        break
                    if (outside and mode == 1) or not finite:
                        for c in range(m):
                            u[c] = np.nan
                    else:
                        cell_corners(xs2, 0, n, lo, dx, shape, strides, per, frac, stp, w, off)
                        for c in range(m):
                            u[c] = corner_sum(table, c, w, off, ncorner)
                    if KDE:
                        if rec and st == 0 and (s - 1) % substeps == 0:
                            # a sample at an interval's start: its state and u*(x)
                            r = (s - 1) // substeps
                            for a in range(n):
                                out[a, i, r] = xs[a]
                            for c in range(m):
                                uout[c, i, r] = u[c]
                    if st == 0:
                        rhs(xs, u, p, k1)
                    elif st == 1:
                        rhs(xs, u, p, k2)
                    elif st == 2:
                        rhs(xs, u, p, k3)
                    else:
                        rhs(xs, u, p, k4)
                if stopped:
                    break
                if NSTAGE == 1:
                    for a in range(n):
                        x[a] = x[a] + h * k1[a]
                else:
                    for a in range(n):
                        x[a] = rk4_update(x[a], k1[a], k2[a], k3[a], k4[a], h6)
                if wrap_on:
                    for a in range(n):
                        if wper[a]:
                            y = (x[a] - wlo[a]) % wL[a]
                            x[a] = wlo[a] + (0.0 if y >= wL[a] else y)
                g = s0 + s
                if KDE:
                    if dang and not entered[i] and dist(x, p) < 0.0:
                        entered[i] = True
                        first[i] = ((g - 1) // substeps) * t_s + ((g - 1) % substeps + 1) * h
                if g % substeps == 0:
                    ok = True
                    for a in range(n):
                        if not math.isfinite(x[a]):
                            ok = False
                    if not ok:
                        bad[i] = g
                        break
                    if KDE:
                        j = g // substeps
                        near1 = True
                        near0 = True
                        for a in range(n):
                            if not (near_lo[a] <= x[a] <= near_hi[a]):
                                near1 = False
                            if not (near_lo[a] <= prev[a] <= near_hi[a]):
                                near0 = False
                        if (near0 or near1) and vj[i] < 0:
                            for a in range(n):
                                d = x[a] - prev[a]
                                if kper[a]:
                                    d = d - period[a] * np.rint(d / period[a])
                                d = abs(d)
                                if d > hlim[a]:
                                    vj[i] = j - 1
                                    vk[i] = a
                                    vm[i] = d
                                    break
                        wj = tw[i] * masses[j]
                        wone[0] = wj
                        gacc[0] += deposit(x2, wone, 0, 1, klo, kdx, kshape, kstrides, kper, kh,
                                           True, tout, 0, kshape[0], noterm, wbuf, ibuf, cnt, idx,
                                           pw, poff)
                        for a in range(n):
                            prev[a] = x[a]
                            if not kper[a]:
                                if x[a] < klo[a]:
                                    omass[a, 0] += wj
                                    ofar[a, 0] = min(ofar[a, 0], x[a])
                                if x[a] > khi[a]:
                                    omass[a, 1] += wj
                                    ofar[a, 1] = max(ofar[a, 1], x[a])
                if not KDE and g % every == 0:
                    r = s // every - 1
                    for a in range(n):
                        out[a, i, r] = x[a]  # (n, N, K): a trajectory's run is contiguous
            if not stopped:
                for a in range(n):
                    X[a, i] = x[a]

    return cached(kernel)  # on disk, keyed by what the rhs is (densafe._jitcache)


_KERNELS: dict[tuple[int, bool], Any] = {}


def _fused(euler: bool, *args: Any) -> Array | None:
    """Run the fused kernel for the state dimension of ``args[2]`` (compiled once per n and
    integrator) on all the columns of ``X``, in tasks on :func:`_threads` threads.

    ``args`` are the kernel's up to ``bad``. Returns the stage state of the first
    trajectory, by index, that left the grid with ``mode`` 2 (the one a serial loop meets
    first), or None.
    """
    X = args[2]
    key = (int(X.shape[0]), bool(euler))
    if key not in _KERNELS:
        _KERNELS[key] = _make_fused(*key)
    kernel = _KERNELS[key]
    N = int(X.shape[1])
    ostep = np.full(N, -1, dtype=np.int64)
    ostate = np.empty((int(X.shape[0]), N))
    T = _threads(N)
    if T == 1:
        kernel(*args, ostep, ostate, 0, N)
    else:
        kernel(*args, ostep, ostate, 0, 0)  # compile here, not in a worker
        ntask = min(4 * T, N // TASK_TRAJECTORIES)
        cut = [N * j // ntask for j in range(ntask + 1)]
        run_tasks(lambda j: kernel(*args, ostep, ostate, cut[j], cut[j + 1]), ntask, T)
    hit = np.flatnonzero(ostep >= 0)
    return ostate[:, hit[0]].copy() if hit.size else None


#: Trajectory groups of the fused rollout-and-scatter kernel (:class:`FusedKde`): each
#: group deposits on its own copy of the density, and the copies are added in group order
#: at the end, so the result does not depend on the thread count (at most this many
#: threads share the work).
KDE_GROUPS = 4
_KDE_KERNELS: dict[tuple[int, bool], Any] = {}


@numba.njit(cache=True)
def _no_distance(x, p):  # type: ignore[no-untyped-def]
    return 1.0


class FusedKde:
    """The KDE's work done inside the compiled rollout kernel, as each trajectory runs.

    Made by :func:`densafe.density.density_kde` for the compiled engine; :meth:`_Stepper.
    advance_kde` runs the kernel with it. Every sampled state ``x_ij`` (interval ends,
    ``j = 0..M``) of mass ``tw_i m_j`` is scattered with the lattice-normalized
    Epanechnikov kernel (:func:`densafe.density.kde.deposit`, the arithmetic of
    :func:`~densafe.density.kde.kde_scatter`), its mass outside the box on a bounded axis
    is summed, and the recorded step is checked against the bandwidth (the test of
    :func:`~densafe.density.check_sampling_interval`); with ``dist`` the danger test
    ``dist(x, p) < 0`` runs at every substep. The samples are never stored (unless
    ``record``: a caller that needs them, e.g. for a running cost, gets each block's
    samples at the intervals' starts with ``u*`` there).

    Trajectories are cut into :data:`KDE_GROUPS` groups, each with its own density table
    (the first is the caller's field) and accumulators; :meth:`reduce` adds them in group
    order. The sums differ from :func:`kde_scatter`'s sample order only by rounding.

    Parameters
    ----------
    grid : Grid
        The density's grid.
    h : ndarray, shape (n,)
        Bandwidth (checked by the caller).
    masses : ndarray, shape (M + 1,)
        ``m_j`` of eq. (21).
    rho : ndarray, shape ``grid.shape``
        The caller's density field, C-contiguous float64 (group 0's table).
    dist : njit function or None
        ``dist(x, p) -> float``, negative exactly in the danger set of the stepper's
        ``danger`` (``danger(x) == dist(x, p) < 0``), with the compiled system's ``p``.
    record : bool
        Also hand back the states at the interval ends.
    """

    def __init__(self, grid: Grid, h: Array, masses: Array, rho: Array, dist: Any,
                 record: bool) -> None:
        n = grid.ndim
        G = KDE_GROUPS
        check_memory(8.0 * (G - 1) * grid.size,
                     f"density_kde: {G - 1} more density tables of {grid.size} nodes "
                     "(one per trajectory group of the fused kernel)")
        lo, dx, shape, strides, per = grid.kernel_constants()
        self.grid, self.h, self.masses, self.dist, self.record = grid, h, masses, dist, record
        self.kc = (lo, dx, shape, strides, per, np.ascontiguousarray(h, dtype=float))
        self.hi = np.asarray(grid.hi, dtype=float)
        self.near = (np.where(per, -np.inf, lo - h), np.where(per, np.inf, self.hi + h))
        self.hlim = np.asarray(h, dtype=float) * (1.0 + 1e-12)
        self.period = np.where(per, np.asarray(grid.period, dtype=float), 1.0)
        self.tables = [rho.reshape(-1)] + [np.zeros(grid.size) for _ in range(G - 1)]
        self.gacc = np.zeros((G, 1))
        self.omass = np.zeros((G, n, 2))
        self.ofar = np.stack([np.full((G, n), np.inf), np.full((G, n), -np.inf)], axis=2)

    def reduce(self) -> tuple[float, Array, Array]:
        """Add the groups' tables to the first (the caller's field), in group order, and
        return the outflow, the masses outside the box ``(n, 2)`` and the farthest
        coordinates ``(n, 2)`` (below ``lo``: min, above ``hi``: max)."""
        for t in self.tables[1:]:
            self.tables[0] += t
            t[:] = 0.0
        outflow = 0.0
        mass = np.zeros(self.omass.shape[1:])
        for g in range(self.gacc.shape[0]):
            outflow += float(self.gacc[g, 0])
            mass += self.omass[g]
        far = np.stack([self.ofar[:, :, 0].min(axis=0), self.ofar[:, :, 1].max(axis=0)], axis=1)
        self.gacc[:] = 0.0
        self.omass[:] = 0.0
        self.ofar[:, :, 0] = np.inf
        self.ofar[:, :, 1] = -np.inf
        return outflow, mass, far


def _fused_kde(euler: bool, args: tuple[Any, ...], dist: Any,
               kx: Callable[[int], tuple[Any, ...]]) -> Array | None:
    """:func:`_fused` for the KDE kernel: group ``g`` of :data:`KDE_GROUPS` (the columns
    ``N g // G .. N (g + 1) // G - 1``) runs with ``kx(g)``, the groups on up to
    :data:`KDE_GROUPS` threads; each group writes only its own table."""
    X = args[2]
    key = (int(X.shape[0]), bool(euler))
    if key not in _KDE_KERNELS:
        _KDE_KERNELS[key] = _make_fused(key[0], key[1], kde=True)
    kernel = _KDE_KERNELS[key]
    N = int(X.shape[1])
    ostep = np.full(N, -1, dtype=np.int64)
    ostate = np.empty((int(X.shape[0]), N))
    G = KDE_GROUPS
    cut = [N * g // G for g in range(G + 1)]
    T = max(1, min(thread_count(PARALLEL), G, N // TASK_TRAJECTORIES))
    if T > 1:
        kernel(*args, ostep, ostate, 0, 0, dist, kx(0))  # compile here, not in a worker
    run_tasks(lambda g: kernel(*args, ostep, ostate, cut[g], cut[g + 1], dist, kx(g)), G, T)
    hit = np.flatnonzero(ostep >= 0)
    return ostate[:, hit[0]].copy() if hit.size else None


def _grid_wrap(wrap: Any) -> Grid | None:
    """The grid whose :meth:`Grid.wrap` ``wrap`` is (a bound method), else None."""
    owner = getattr(wrap, "__self__", None)
    if isinstance(owner, Grid) and getattr(wrap, "__func__", None) is Grid.wrap:
        return owner
    return None


class _Stepper:
    """Advances a batch of trajectories block by block: the engine behind :func:`rollout`.

    :meth:`advance` returns the states at the next ``k`` sampling-interval ends, shape
    ``(k, n, N)``, in a buffer reused by the next call; danger and finiteness are handled
    here, so a consumer (the recorder of :func:`rollout`, the streamed KDE) sees only
    states.
    """

    def __init__(
        self, f: ClosedLoopFn | None, x0: Array, *, t_s: float, substeps: int, method: str,
        step: StepFunction | None, wrap: StateMap | None, danger: DangerTest | None,
        index_offset: int, engine: str,
    ) -> None:
        if step is not None:
            substeps = 1  # a black-box simulator takes whole intervals
        self.t_s, self.substeps, self.offset = t_s, substeps, index_offset
        self.wrap, self.danger = wrap, danger
        self._sub = 0
        if engine not in ENGINES:
            raise InvalidInput(f"`engine` must be one of {ENGINES}, got {engine!r}")
        self.h = t_s / substeps
        self.method = method
        x = x0
        if wrap is not None:
            x = _apply(wrap, x, "wrap")
        n, N = x.shape
        self.n, self.N = n, N
        _check_finite(x, 0.0, index_offset)
        self.entered: NDArray[np.bool_] | None = None
        self.first: Array | None = None
        if danger is not None:
            self.entered = np.zeros(N, dtype=bool)
            self.first = np.full(N, np.inf)
            _danger_update(danger, x, np.zeros(N), self.entered, self.first)
        self.x = np.ascontiguousarray(x)
        self.j = 0  # sampling intervals done
        pol = getattr(f, "policy", None) if isinstance(f, ClosedLoop) else None
        grid_pol = isinstance(pol, GridPolicy)
        wrap_ok = wrap is None or _grid_wrap(wrap) is not None
        # the compiled kernel writes out multilinear interpolation only: a GridPolicy in
        # another runtime mode ("commit") runs through its own call (buffered)
        can_compile = (step is None and grid_pol and wrap_ok and isinstance(f, ClosedLoop)
                       and f.compiled is not None and getattr(pol, "mode", "") == "interp")
        if engine == "auto":
            engine = "compiled" if can_compile else ("buffered" if step is None and grid_pol
                                                     else "generic")
        elif engine == "compiled" and not can_compile:
            raise InvalidInput(
                "`engine` = 'compiled' needs closed_loop(F, GridPolicy, compiled=...) with "
                "the policy in mode 'interp', no `step`, and `wrap` None or a Grid's wrap"
            )
        elif engine == "buffered" and not (step is None and grid_pol):
            raise InvalidInput("`engine` = 'buffered' needs closed_loop(F, GridPolicy)")
        self.engine = engine
        self.step = step
        self.f = f
        self.buf = np.empty((1, n, N))
        self.cbuf = np.empty((n, N, 0))
        self.ubuf = np.empty((0, N, 0))
        if engine == "compiled":
            assert isinstance(f, ClosedLoop) and f.compiled is not None
            assert isinstance(pol, GridPolicy)
            self._setup_compiled(f, pol)
        elif engine == "buffered":
            self.tmp = np.empty((n, N))
            self.acc = np.empty((n, N))

    # -------------------------------------------------------------- compiled
    def _setup_compiled(self, f: ClosedLoop, pol: GridPolicy) -> None:
        assert f.compiled is not None
        self.rhs, self.p = f.compiled
        g = pol.grid
        lo, dx, shape, strides, per = g.kernel_constants()
        self.kc = (np.ascontiguousarray(pol.table.reshape(pol.n_inputs, -1)), lo, dx, shape,
                   strides, per)
        self.pbounds = (np.where(per, -np.inf, g.lo), np.where(per, np.inf, g.hi))
        self.mode = OUTSIDE_MODES.index(pol.outside)
        self.policy = pol
        wg = None if self.wrap is None else _grid_wrap(self.wrap)
        if wg is None:
            self.wk = (False, np.zeros(self.n), np.ones(self.n), np.zeros(self.n, np.bool_))
        else:
            self.wk = (True, np.ascontiguousarray(wg.lo), np.where(wg.periodic, wg.hi - wg.lo,
                       1.0), np.asarray(wg.periodic, dtype=np.bool_))

    def _run_kernel(self, nsub: int, every: int, out: Array,
                    kde: tuple[Any, Callable[[int], tuple[Any, ...]]] | None = None) -> None:
        bad = np.full(self.N, -1, dtype=np.int64)
        table, lo, dx, shape, strides, per = self.kc
        wrap_on, wlo, wL, wper = self.wk
        s0 = self.j * self.substeps + self._sub
        args = (self.rhs, self.p, self.x, s0, nsub, self.substeps, self.h, table, lo, dx,
                shape, strides, per, self.pbounds[0], self.pbounds[1], self.mode, wrap_on,
                wlo, wL, wper, every, out, bad)
        try:
            if kde is None:
                bad_state = _fused(self.method == "euler", *args)
            else:
                bad_state = _fused_kde(self.method == "euler", args, kde[0], kde[1])
        except numba.core.errors.TypingError as err:
            raise InvalidArgumentType(
                "`compiled` rhs could not be called as rhs(x (n,), u (m,), p, out (n,)): "
                f"{str(err).splitlines()[0]}"
            ) from err
        if bad_state is not None:
            self.policy(bad_state)  # raises GridPolicy's own message (outside='raise')
            raise InvalidInput(f"GridPolicy: the state {bad_state} is outside the grid")
        if np.any(bad >= 0):
            g = int(bad[bad >= 0].min())
            i = int(np.flatnonzero(bad == g)[0])
            raise RolloutError(i + self.offset, (g // self.substeps) * self.t_s,
                               self.x[:, i].copy())

    def _advance_compiled(self, k: int, out: Array) -> None:
        assert self.danger is not None  # without one, advance() runs the kernel itself
        # every substep is kept for the danger test, in pieces of bounded memory
        per_sub = 8 * self.n * self.N
        total = k * self.substeps
        piece = max(1, min(total, BLOCK_BYTES // max(per_sub, 1)))
        done = 0
        self._sub = 0
        while done < total:
            ns = min(piece, total - done)
            g0 = self.j * self.substeps + done
            store = np.empty((self.n, self.N, ns))  # the kernel writes (n, N, .) runs
            scratch = store.transpose(2, 0, 1)
            self._run_kernel(ns, 1, store)
            self._danger_block(scratch, g0)
            for r in range(ns):
                g = g0 + r + 1
                if g % self.substeps == 0:
                    out[g // self.substeps - self.j - 1] = scratch[r]
            done += ns
            self._sub = done

    def _danger_block(self, states: Array, g0: int) -> None:
        assert self.danger is not None and self.entered is not None and self.first is not None
        ns = states.shape[0]
        flat = np.ascontiguousarray(states.transpose(1, 0, 2)).reshape(self.n, ns * self.N)
        d = np.asarray(self.danger(flat))
        if d.shape != (ns * self.N,):
            raise InvalidInput(f"`danger` must return shape {(ns * self.N,)}, got {d.shape}")
        d = d.astype(bool, copy=False).reshape(ns, self.N)
        hit = d.any(axis=0) & ~self.entered
        if hit.any():
            r = np.argmax(d[:, hit], axis=0)
            g = g0 + r  # 0-based global substep index; the time of substep g + 1
            times = (g // self.substeps) * self.t_s + (g % self.substeps + 1) * self.h
            self.first[hit] = times
            self.entered |= hit

    # -------------------------------------------------------------- numpy engines
    def _one_generic(self, x: Array) -> Array:
        if self.step is not None:
            return np.asarray(self.step(x, self.t_s), dtype=float)
        assert self.f is not None
        return _METHODS[self.method](self.f, x, self.h)

    def _one_buffered(self, x: Array) -> Array:
        assert isinstance(self.f, ClosedLoop)
        f, h, tmp, acc = self.f, self.h, self.tmp, self.acc
        k1 = f(x)
        if self.method == "euler":
            np.multiply(k1, h, out=acc)
            return acc + x
        np.multiply(k1, 0.5 * h, out=tmp)
        tmp += x
        k2 = f(tmp)
        np.multiply(k2, 0.5 * h, out=tmp)
        tmp += x
        k3 = f(tmp)
        np.add(k2, k3, out=acc)
        np.multiply(k3, h, out=tmp)
        tmp += x
        k4 = f(tmp)
        acc *= 2.0  # the same operations, in the same order, as rk4_step
        acc += k1
        acc += k4
        acc *= h / 6.0
        return acc + x

    def _advance_numpy(self, k: int, out: Array) -> None:
        one = self._one_buffered if self.engine == "buffered" else self._one_generic
        x = self.x
        for r in range(k):
            j = self.j + r + 1
            for sub in range(1, self.substeps + 1):
                x = one(x)
                if x.shape != (self.n, self.N):
                    raise InvalidInput(
                        f"the simulator returned shape {x.shape}, expected {(self.n, self.N)}"
                    )
                if self.wrap is not None:
                    x = _apply(self.wrap, x, "wrap")
                if self.danger is not None:
                    assert self.entered is not None and self.first is not None
                    _danger_update(self.danger, x, (j - 1) * self.t_s + sub * self.h,
                                   self.entered, self.first)
            self.x = x
            _check_finite(x, j * self.t_s, self.offset)
            out[r] = x

    def advance(self, k: int) -> Array:
        """States at the next ``k`` interval ends, shape ``(k, n, N)`` (a reused buffer)."""
        if self.engine == "compiled" and self.danger is None:
            # the kernel writes each trajectory's run contiguously, (n, N, k); the caller
            # gets the (k, n, N) view
            if self.cbuf.shape[2] != k:
                self.cbuf = np.empty((self.n, self.N, k))
            self._sub = 0
            self._run_kernel(k * self.substeps, self.substeps, self.cbuf)
            self.j += k
            return self.cbuf.transpose(2, 0, 1)
        if self.buf.shape[0] < k:
            self.buf = np.empty((k, self.n, self.N))
        out = self.buf[:k]
        if self.engine == "compiled":
            self._advance_compiled(k, out)
        else:
            self._advance_numpy(k, out)
        self.j += k
        return out

    def advance_kde(self, k: int, fk: FusedKde, tw: Array) -> tuple[Array, Array] | None:
        """Advance the compiled engine ``k`` sampling intervals with the KDE's work fused
        into the kernel (:class:`FusedKde`); when ``fk.record``, return the states at the
        intervals' starts (samples ``j .. j + k - 1``), ``(n, N, k)``, and the policy's
        input there, ``(m, N, k)`` (reused buffers), else None.

        ``tw`` (N,) are the trajectories' relative weights. The stepper's ``danger``
        must equal ``fk.dist(x, p) < 0`` (or be None). Raises ValueError naming ``t_s``
        when a recorded step near the grid is longer than the bandwidth (the message of
        :func:`~densafe.density.check_sampling_interval`).
        """
        if self.engine != "compiled":
            raise InvalidInput("advance_kde needs the compiled engine")
        n, N = self.n, self.N
        m = int(self.kc[0].shape[0])
        if fk.record:
            if self.cbuf.shape[2] != k or self.ubuf.shape != (m, N, k):
                self.cbuf = np.empty((n, N, k))
                self.ubuf = np.empty((m, N, k))
            out, uout = self.cbuf, self.ubuf
        else:
            out, uout = np.empty((n, N, 0)), np.empty((m, N, 0))
        vj = np.full(N, -1, dtype=np.int64)
        vk = np.zeros(N, dtype=np.int64)
        vm = np.zeros(N)
        dang = self.danger is not None and fk.dist is not None
        entered = self.entered if self.entered is not None else np.zeros(N, dtype=bool)
        first = self.first if self.first is not None else np.full(N, np.inf)
        dist = fk.dist if dang else _no_distance
        lo, dx, shape, strides, per, h = fk.kc
        twc = np.ascontiguousarray(tw, dtype=float)
        if twc.shape != (N,):
            raise InvalidInput(f"`tw` must have shape ({N},), got {twc.shape}")

        def kx(g: int) -> tuple[Any, ...]:
            return (dang, entered, first, self.t_s, lo, dx, shape, strides, per, h,
                    fk.masses, twc, fk.tables[g], fk.gacc[g], fk.omass[g], fk.ofar[g], fk.hi,
                    fk.near[0], fk.near[1], fk.hlim, fk.period, vj, vk, vm, bool(fk.record),
                    uout)

        self._sub = 0
        self._run_kernel(k * self.substeps, self.substeps, out, kde=(dist, kx))
        self.j += k
        hit = np.flatnonzero(vj >= 0)
        if hit.size:
            i = int(hit[np.argmin(vj[hit])])
            j, a, step = int(vj[i]), int(vk[i]), float(vm[i])
            raise InvalidInput(
                f"`t_s` = {self.t_s:g} is too coarse for the KDE bandwidth: trajectory "
                f"{i + self.offset} moves {step:.4g} on axis {a} in one recorded step "
                f"(t = {j * self.t_s:g} to {(j + 1) * self.t_s:g}), more "
                f"than the kernel half-width h = {fk.h[a]:.4g} (max|F| t_s > h), so its "
                f"samples skip nodes; use t_s <= {self.t_s * fk.h[a] / step:.3g} or a wider "
                "`bandwidth`"
            )
        return (out, uout) if fk.record else None

    def block(self, remaining: int) -> int:
        """Intervals per :meth:`advance` call: :data:`BLOCK_STEPS`, and
        :data:`BLOCK_BYTES` of states at most."""
        return int(max(1, min(remaining, BLOCK_STEPS, BLOCK_BYTES // max(8 * self.n * self.N, 1))))


def rollout(
    closed_loop: ClosedLoopFn | None,
    x0: ArrayLike,
    *,
    t_s: float,
    n_steps: int,
    substeps: int = 1,
    method: str = "rk4",
    step: StepFunction | None = None,
    record_every: int = 1,
    index_offset: int = 0,
    wrap: StateMap | None = None,
    danger: DangerTest | None = None,
    engine: str = "auto",
) -> Rollout:
    """Simulate ``N`` trajectories together and record them every ``record_every * t_s``.

    Parameters
    ----------
    closed_loop : callable or None
        Vectorized ``f(x)``, ``(n, N) -> (n, N)``; integrated with ``substeps`` fixed steps
        of ``method`` per sampling interval ``t_s``. None when ``step`` is given. A
        :class:`ClosedLoop` from :func:`closed_loop` with a grid policy runs a fused
        engine (module docstring).
    x0 : array_like, shape (n, N)
        Initial states (one column per trajectory).
    t_s : float
        Sampling interval.
    n_steps : int
        Number of intervals ``M``; the horizon is ``M * t_s``. ``M * substeps`` above
        :data:`densafe.resources.MAX_STEPS` is refused at once.
    substeps : int
        Integrator steps per interval.
    method : {"rk4", "euler"}
        Fixed-step integrator.
    step : callable, optional
        A black-box simulator ``x_{k+1} = step(x_k, t_s)``, ``(n, N) -> (n, N)``, used instead
        of integrating ``closed_loop``: all KDE needs is a simulator.
    record_every : int
        Keep every k-th state. Memory: ``(M // k + 1) * n * N`` floats for the record plus
        a block of at most :data:`BLOCK_BYTES`, whatever the horizon; a record that cannot
        fit is refused before the simulation (MemoryError naming the sizes).
    index_offset : int
        Added to trajectory indices in error messages (for callers that chunk).
    wrap : callable, optional
        State-first ``(n, N) -> (n, N)`` map applied to the initial states and after every
        integrator step (or ``step`` call), e.g. :meth:`densafe.Grid.wrap` for periodic axes.
    danger : callable, optional
        State-first danger test ``(n, K) -> bool (K,)``, evaluated at every simulated state:
        the initial one and after every integrator substep (after ``wrap``), so a
        trajectory that crosses a thin danger set between recorded samples is caught as
        long as one substep lands in it. (The compiled engine calls it on blocks of states.)
    engine : {"auto", "compiled", "buffered", "generic"}
        Which engine runs (module docstring); "auto" picks the fastest that applies.

    Returns
    -------
    Rollout
        ``times`` of shape ``(R,)`` and ``states`` of shape ``(R, n, N)``, float64,
        ``R = n_steps // record_every + 1``; ``entered_danger`` and ``first_danger_time``
        when ``danger`` is given; ``engine``.

    Raises
    ------
    RolloutError
        As soon as a state is not finite, naming the trajectory and the time.
    """
    x = np.array(x0, dtype=float, copy=True)
    if x.ndim == 1:
        x = x[:, None]
    if x.ndim != 2:
        raise InvalidInput(f"`x0` must have shape (n, N), got {np.shape(x0)}")
    n_steps, substeps, record_every = _check_sizes(t_s, n_steps, substeps, record_every)
    check_steps(float(n_steps) * substeps,
                f"rollout (`n_steps` = {n_steps} x `substeps` = {substeps})")
    R = n_steps // record_every + 1
    n, N = x.shape
    check_memory(8.0 * n * N * (R + 16) + BLOCK_BYTES,
                 f"rollout: recording {R} states (`n_steps` // `record_every` + 1) of "
                 f"{n} x {N} (n x N)")
    f = _check_callables(closed_loop, step, method, wrap, danger)
    sim = _Stepper(f, x, t_s=float(t_s), substeps=substeps, method=method, step=step,
                   wrap=wrap, danger=danger, index_offset=index_offset, engine=engine)
    states = np.empty((R, n, N))
    states[0] = sim.x
    r = 1
    while sim.j < n_steps:
        j0 = sim.j
        blk = sim.advance(sim.block(n_steps - j0))
        for jj in range(blk.shape[0]):
            if (j0 + jj + 1) % record_every == 0:
                states[r] = blk[jj]
                r += 1
    times = t_s * record_every * np.arange(R, dtype=float)
    return Rollout(times=times, states=states, t_s=float(t_s), record_every=record_every,
                   entered_danger=sim.entered, first_danger_time=sim.first, engine=sim.engine)


def _check_sizes(t_s: float, n_steps: int, substeps: int,
                 record_every: int) -> tuple[int, int, int]:
    if not (np.isfinite(t_s) and t_s > 0):
        raise InvalidInput(f"`t_s` must be positive and finite, got {t_s}")
    if int(n_steps) != n_steps or n_steps < 0:
        raise InvalidInput(f"`n_steps` must be a nonnegative integer, got {n_steps!r}")
    if int(substeps) != substeps or substeps < 1:
        raise InvalidInput(f"`substeps` must be a positive integer, got {substeps!r}")
    if int(record_every) != record_every or record_every < 1:
        raise InvalidInput(f"`record_every` must be a positive integer, got {record_every!r}")
    return int(n_steps), int(substeps), int(record_every)


def _check_callables(
    closed_loop: ClosedLoopFn | None, step: StepFunction | None, method: str,
    wrap: StateMap | None, danger: DangerTest | None,
) -> ClosedLoopFn | None:
    if wrap is not None and not callable(wrap):
        raise InvalidArgumentType("`wrap` must be a callable state map wrap(x)")
    if danger is not None and not callable(danger):
        raise InvalidArgumentType("`danger` must be a callable test danger(x) -> bool (N,)")
    if step is None:
        if closed_loop is None or not callable(closed_loop):
            raise InvalidArgumentType(
                "`closed_loop` must be a callable f(x) when `step` is not given")
        if method not in _METHODS:
            raise InvalidInput(f"`method` must be one of {sorted(_METHODS)}, got {method!r}")
        return closed_loop
    if not callable(step):
        raise InvalidArgumentType("`step` must be callable step(x, t_s)")
    return None


def _apply(fn: StateMap, x: Array, name: str) -> Array:
    y = np.asarray(fn(x), dtype=float)
    if y.shape != x.shape:
        raise InvalidInput(f"`{name}` returned shape {y.shape}, expected {x.shape}")
    return y


def _danger_update(
    danger: DangerTest, x: Array, t: float | Array, entered: NDArray[np.bool_], first: Array
) -> None:
    d = np.asarray(danger(x))
    if d.shape != entered.shape:
        raise InvalidInput(f"`danger` must return shape {entered.shape}, got {d.shape}")
    d = d.astype(bool, copy=False)
    new = d & ~entered
    if new.any():
        first[new] = t[new] if isinstance(t, np.ndarray) else t
        entered |= new


def _check_finite(x: Array, t: float, offset: int) -> None:
    # one reduction per step; the slow search runs only on failure
    if not np.isfinite(x.sum()):
        bad = np.flatnonzero(~np.all(np.isfinite(x), axis=0))
        if bad.size:
            i = int(bad[0])
            raise RolloutError(i + offset, t, x[:, i].copy())
