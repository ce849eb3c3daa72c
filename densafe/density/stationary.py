"""The stationary density ``rho_s`` of a closed loop under a supply (eqs. 8, 10, 21-23).

Three interchangeable methods, one signature ``(grid, dynamics, policy, supply, kappa,
**options)``, one result (:class:`DensityResult`):

``"kde"``
    The paper's method: simulate trajectories from the supply, weight the samples by
    eq. (21), and scatter them with the Epanechnikov kernel (eqs. 22-23). Needs only a
    simulator (``step=``).
``"adjoint"``
    The exact dual of the discretized HJB: ``(kappa I - A_u)^T rho = phi_+`` with the upwind
    generator of the primal, so ``<phi_+, V> = <rho, C_u>`` to solver precision (Lemma 2).
``"characteristics"``
    The ODE approach (eqs. 7-9): backward integration from every node.

``dynamics`` with ``policy=None`` is read as the closed loop ``f(x)`` itself; otherwise
``f(x) = dynamics(x, policy(x))``.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import scipy.sparse.linalg as spla
from numpy.typing import ArrayLike, NDArray

from densafe.density.characteristics import characteristics
from densafe.density.kde import (
    bandwidth_from_moments,
    check_bandwidth,
    default_bandwidth,
    kde_scatter,
)
from densafe.density.result import DensityError, DensityResult, MassCheck
from densafe.density.rollout import (
    FusedKde,
    _check_callables,
    _Stepper,
    closed_loop,
    horizon_steps,
)
from densafe.density.semilagrangian import DEFAULT_CFL, semi_lagrangian_chain
from densafe.errors import InvalidArgumentType, InvalidInput, SolverFailure
from densafe.grid import Grid
from densafe.hjb.compact import UpwindSystem
from densafe.hjb.linsolve import LinearSolverSettings, StencilSystem, solve_linear
from densafe.hjb.operator import UpwindStencil, system_matrix
from densafe.integrators import rk4_step
from densafe.policy import GridPolicy
from densafe.problem import ControlAffine
from densafe.resources import check_memory, check_steps
from densafe.signals import check_interrupt
from densafe.supply import Supply, as_generator

__all__ = [
    "stationary_density",
    "density_kde",
    "density_adjoint",
    "density_characteristics",
    "kde_sample_weights",
    "check_sampling_interval",
    "METHODS",
]

Array = NDArray[np.float64]


def _check_common(supply: Supply, kappa: float, ndim: int) -> float:
    if not isinstance(supply, Supply):
        raise InvalidArgumentType(
            f"`supply` must be a densafe.supply.Supply, got {type(supply).__name__}")
    if supply.ndim != ndim:
        raise InvalidInput(f"`supply` has {supply.ndim} states, expected {ndim}")
    kappa = float(kappa)
    if not (np.isfinite(kappa) and kappa > 0):
        raise InvalidInput(f"`kappa` must be positive and finite, got {kappa}")
    return kappa


def _as_closed_loop(dynamics: Any, policy: Any, compiled: Any = None) -> Callable[[Array], Array]:
    if policy is None:
        if not callable(dynamics):
            raise InvalidArgumentType("`dynamics` must be callable: F(x, u) with a policy, or f(x)")
        if compiled is not None:
            raise InvalidArgumentType("`compiled` needs `dynamics` F(x, u) and a `policy`")
        return dynamics  # type: ignore[no-any-return]
    return closed_loop(dynamics, policy, compiled=compiled)


def cells_bandwidth(cells: ArrayLike, grid: Grid) -> Array:
    """``h = cells * grid.spacing`` (scalar or one per axis), each ``cells >= 1``."""
    c = np.asarray(cells, dtype=float) if not isinstance(cells, str) else np.array(np.nan)
    if c.ndim == 0:
        c = np.full(grid.ndim, float(c))
    if c.shape != (grid.ndim,) or not np.all(np.isfinite(c)) or np.any(c < 1.0):
        raise InvalidInput(f"`bandwidth_cells` must be a number >= 1 or {grid.ndim} of them "
                         f"(the kernel half-width in grid spacings), got {cells!r}")
    h: Array = c * grid.spacing
    return h


def kde_sample_weights(
    kappa: float, t_s: float, n_steps: int, total: float, N: int, *, start: int = 0,
    stop: int | None = None,
) -> Array:
    """Masses of the samples at ``j t_s``, ``j = 0..M`` (eq. 21), first one halved.

    ``m_j = exp(-kappa j t_s) t_s Phi_+ / N``; the sample at ``t = 0`` gets half weight
    (the trapezoid rule), which removes the rectangle rule's over-count of ``t_s Phi_+ / 2``.
    ``start``/``stop`` give the slice ``j = start..stop-1`` alone (the same values), so a
    streamed caller never holds all ``M + 1``.

    Returns
    -------
    ndarray, shape (stop - start,), by default (n_steps + 1,)
    """
    stop = n_steps + 1 if stop is None else int(stop)
    j = np.arange(int(start), stop, dtype=float)
    m = np.exp(-kappa * t_s * j) * (t_s * total / N)  # eq. (21): sample mass
    if start == 0 and m.size:
        m[0] *= 0.5
    return m


# ----------------------------------------------------------------------------- KDE
#: Trajectories in the first chunk of :func:`density_kde` (its checks run on it first).
PILOT_TRAJECTORIES = 1024
#: Offenders listed in ``info["danger_trajectories"]``.
MAX_REPORTED = 10
#: Stated tolerance of the KDE mass identity (it holds to rounding).
KDE_MASS_RTOL = 1e-9


def density_kde(
    grid: Grid,
    dynamics: Any,
    policy: Any,
    supply: Supply,
    kappa: float,
    *,
    n_trajectories: int = 10_000,
    t_s: float = 0.01,
    horizon_tol: float = 1e-3,
    n_steps: int | None = None,
    substeps: int = 1,
    method: str = "rk4",
    step: Callable[[Array, float], Array] | None = None,
    bandwidth: ArrayLike | None = None,
    bandwidth_cells: ArrayLike | None = None,
    rng: np.random.Generator | int | None = None,
    x0: ArrayLike | None = None,
    x0_weights: ArrayLike | None = None,
    danger: Callable[[Array], NDArray[np.bool_]] | None = None,
    max_chunk_bytes: float = 2e8,
    compiled: Any = None,
    engine: str = "auto",
    progress: bool = False,
    running_cost: Callable[[Array, Array], Array] | None = None,
    danger_distance: Any = None,
) -> DensityResult:
    """``rho_s`` by kernel density estimation of simulated trajectories (eqs. 21-23).

    **Streamed.** Each chunk of trajectories is simulated a block of
    :data:`KDE_BLOCK` steps at a time and every block is scattered onto the grid at once,
    so memory is ``O(chunk * n * KDE_BLOCK + grid)`` whatever the horizon: the
    ``(M + 1) x N`` samples are never held. The samples and their masses are those of the
    in-memory method (the sums differ only in the order of the additions, by rounding).

    Parameters
    ----------
    grid : Grid
        Periodic axes wrap the simulated states (:meth:`Grid.wrap`) and the kernel.
    dynamics, policy :
        ``F(x, u)`` and ``u(x)``, or the closed loop ``f(x)`` with ``policy=None``; both
        None when ``step`` is given.
    supply : Supply
        ``phi_+``; initial states are drawn from ``phi_+ / Phi_+``.
    kappa : float
    n_trajectories : int
        ``N``. A size whose initial states cannot fit in memory is refused at once
        (MemoryError with the estimate).
    t_s : float
        Sampling interval. Refused (ValueError naming ``t_s``) when a recorded step of some
        trajectory near the grid moves farther than the kernel half-width ``h_k`` on an axis
        ``k`` (``max|F| t_s > h``): its samples would skip nodes. Checked on every block,
        the first chunk (at most 1024 trajectories) before the bulk of the work.
    horizon_tol : float
        ``M`` is the smallest with ``exp(-kappa M t_s) < horizon_tol`` (unless ``n_steps``).
        ``M * substeps`` above :data:`densafe.resources.MAX_STEPS` is refused at once.
    substeps, method :
        Integrator steps per ``t_s`` and scheme (see :func:`rollout`).
    step : callable, optional
        Black-box simulator ``step(x, t_s)``; all that KDE needs.
    bandwidth : float or array_like, shape (n,), optional
        ``h``; :func:`default_bandwidth` of the first chunk's samples when None (that chunk
        is then held in memory if it fits in ``max_chunk_bytes``; otherwise it is
        simulated twice, once for the weighted moments the rule needs and once to scatter).
    bandwidth_cells : float or array_like, shape (n,), optional
        ``h`` in units of the grid spacing (``h = bandwidth_cells * grid.spacing``), so that
        the kernel follows the grid when it is refined; at least 1. Not with ``bandwidth``.
    rng : Generator, int or None
        Seed or generator (a fixed seed gives common random numbers across calls).
    x0 : array_like, shape (n, N), optional
        Initial states to use instead of sampling the supply.
    x0_weights : array_like, shape (N,), optional
        Relative weights of the initial states ``x0`` (nonnegative, normalized here to sum
        to 1), e.g. the weights of a quadrature of ``phi_+ / Phi_+``; equal when None.
        Trajectory ``i`` then carries ``N w_i`` times the mass of eq. (21).
    danger : callable, optional
        State-first danger test ``(n, K) -> bool (K,)``, evaluated at every simulated
        state (every integrator substep), not only at the samples or the nodes.
    max_chunk_bytes : float
        Bytes of the working set of one chunk of trajectories (a block of their states,
        its samples and weights).
    compiled : CompiledSystem or (rhs, p), optional
        ``dynamics`` as a compiled right-hand side (:func:`closed_loop`): with a grid
        policy the rollouts run in one compiled kernel.
    engine : {"auto", "compiled", "buffered", "generic"}
        The rollout engine (:func:`rollout`).
    progress : bool
        Show a tqdm bar over chunks.
    running_cost : callable, optional
        ``C(x, u)`` (state-first). With a ``policy``, ``info["cost"]`` is then
        ``sum_ij m_ij C(x_ij, u(x_ij))`` over the samples (eq. 21 masses): the Monte Carlo
        estimate of the closed loop's discounted cost ``Phi_+ E[int e^{-kappa t} C dt]``
        (the trapezoid rule in time), from the same trajectories as the density.
    danger_distance : njit function, optional
        ``danger`` as a compiled signed distance ``d(x (n,), p) -> float``, negative
        exactly where ``danger`` is true, taking the parameter vector ``p`` of
        ``compiled`` (a :class:`~densafe.verify.CompiledSystem`'s ``distance``). With the
        compiled engine and a bandwidth, the rollout kernel then does the KDE's work as
        each trajectory runs (:class:`densafe.density.rollout.FusedKde`): the danger test
        at every substep, the scatter of every sample, the sampling-interval check and the
        masses outside the box, so no sample is stored (with ``running_cost`` the states
        of one block are, for the cost). The density, outflow and cost then equal the
        unfused path's to rounding (the additions in another order), the danger counts and
        times exactly. Without it (or without ``danger``) the same fusion applies when
        ``danger`` is None.

    Returns
    -------
    DensityResult
        ``captured_fraction`` is ``kappa * sum(masses) / Phi_+``, about
        ``1 - exp(-kappa M t_s)``; ``total_mass`` is the part that lands on the grid.
        ``mass_check``: ``sum(rho) dV = sum(masses) - outflow`` to rounding (each sample's
        kernel is normalized on the lattice, see :mod:`densafe.density.kde`).
        ``n_danger_trajectories`` and ``info["danger_trajectories"]`` (the first few as
        ``(trajectory, time)``) with ``info["danger_starts"]`` (their initial states, one
        list per trajectory) when ``danger`` is given; ``info["engine"]``;
        ``info["outside"]``: per bounded axis, the sample mass found below ``lo`` and
        above ``hi`` and the farthest coordinate reached on each side (where the box is
        too small); ``info["cost"]`` with ``running_cost``.
    """
    kappa = _check_common(supply, kappa, grid.ndim)
    f = _kde_closed_loop(dynamics, policy, compiled, step, method, danger)
    if danger_distance is not None:
        if danger is None or compiled is None:
            raise InvalidArgumentType("`danger_distance` needs `danger` and `compiled`")
        if not hasattr(danger_distance, "py_func"):
            raise InvalidArgumentType(
                "`danger_distance` must be a @numba.njit function d(x (n,), p) -> float")
    M, substeps = _kde_steps(kappa, t_s, horizon_tol, n_steps, substeps, step is not None)
    n = grid.ndim
    check_memory(16.0 * grid.size, f"density_kde: the density on {grid.size} grid nodes")
    gen = as_generator(rng)
    t0 = time.perf_counter()
    X0, tw = _kde_starts(supply, n, gen, n_trajectories, x0, x0_weights)
    N = X0.shape[1]
    if bandwidth_cells is not None:
        if bandwidth is not None:
            raise InvalidArgumentType("give `bandwidth` or `bandwidth_cells`, not both")
        bandwidth = cells_bandwidth(bandwidth_cells, grid)
    h = None if bandwidth is None else check_bandwidth(bandwidth, n, grid)
    wrap = grid.wrap if grid.any_periodic else None
    B = max(1, min(M, KDE_BLOCK))
    chunk = max(1, min(N, int(max_chunk_bytes // (8 * n * (B + 1) * 4))))
    first = min(N, PILOT_TRAJECTORIES)  # the pilot: its block is small whatever the budget
    bounds = [(0, first)] + [(a, min(N, a + chunk)) for a in range(first, N, chunk)]
    it: Any = bounds
    if progress:
        from tqdm import tqdm

        it = tqdm(bounds, desc="kde", unit="chunk")
    if running_cost is not None and (policy is None or not callable(running_cost)):
        raise InvalidArgumentType("`running_cost` must be a callable C(x, u) and needs a `policy`")
    job = _KdeJob(grid, f, step, supply.total, kappa, t_s, M, substeps, method, wrap, danger,
                  engine, N, B, policy if running_cost is not None else None, running_cost,
                  danger_distance)
    rho = np.zeros(grid.shape)
    h, outflow, n_danger, offenders, mode = _kde_chunks(job, it, X0, tw, h, rho,
                                                        max_chunk_bytes)
    outflow += job.finish()
    expected = supply.total / kappa
    deposited = float(job.mass_sum(tw))  # = Phi_+ captured / kappa
    captured = float(kappa * deposited / supply.total)
    measured = float(rho.sum() * grid.cell_volume)
    check = MassCheck.compare(
        "kde", deposited - outflow, measured, outflow, KDE_MASS_RTOL, scale=deposited,
        detail=f"{100 * outflow / deposited:.3g}% of the sampled mass left the grid",
    )
    info: dict[str, Any] = {
        "bandwidth": h, "n_steps": M, "t_s": t_s, "n_trajectories": N, "chunk": chunk,
        "block": B, "outflow": outflow, "outflow_fraction": outflow / deposited,
        "engine": job.engine, "streaming": mode, "outside": job.outside_summary(),
        "fused": job.fused_chunks,
    }
    if running_cost is not None:
        info["cost"] = job.cost
    if danger is not None:
        info["danger_trajectories"] = offenders
        info["danger_starts"] = [X0[:, i].tolist() for i, _ in offenders]
    return DensityResult(
        density=rho,
        method="kde",
        total_mass=measured,
        expected_mass=expected,
        captured_fraction=captured,
        n_samples=N * (M + 1),
        timings={"sample": job.t_sim, "kde": job.t_kde, "total": time.perf_counter() - t0},
        info=info,
        mass_check=check,
        n_danger_trajectories=n_danger if danger is not None else None,
    )


def _kde_closed_loop(dynamics: Any, policy: Any, compiled: Any, step: Any, method: str,
                     danger: Any) -> Callable[[Array], Array] | None:
    """:func:`density_kde`'s closed loop ``f`` (None with a black-box ``step``), checked."""
    if step is None:
        f: Callable[[Array], Array] | None = _as_closed_loop(dynamics, policy, compiled)
    else:
        if dynamics is not None or policy is not None or compiled is not None:
            raise InvalidArgumentType("give either `step` or `dynamics`/`policy`, not both")
        f = None
    return _check_callables(f, step, method, None, danger)


def _kde_steps(kappa: float, t_s: float, horizon_tol: float, n_steps: int | None,
               substeps: int, black_box: bool) -> tuple[int, int]:
    """:func:`density_kde`'s horizon ``M`` (samples per trajectory after the first) and
    ``substeps``, checked (``t_s``, ``substeps``, ``n_steps`` and the step count)."""
    if not (np.isfinite(t_s) and t_s > 0):
        raise InvalidInput(f"`t_s` must be positive and finite, got {t_s}")
    if int(substeps) != substeps or substeps < 1:
        raise InvalidInput(f"`substeps` must be a positive integer, got {substeps!r}")
    substeps = int(substeps)
    if n_steps is not None and (int(n_steps) != n_steps or n_steps < 0):
        raise InvalidInput(f"`n_steps` must be a nonnegative integer, got {n_steps!r}")
    M = horizon_steps(kappa, t_s, horizon_tol) if n_steps is None else int(n_steps)
    check_steps(float(M) * (1 if black_box else substeps),
                f"density_kde: the horizon (`n_steps` = {M:.4g} of `t_s` = {t_s:g}, "
                f"x `substeps` = {substeps})")
    return M, substeps


def _kde_starts(supply: Supply, n: int, gen: np.random.Generator, n_trajectories: int,
                x0: ArrayLike | None, x0_weights: ArrayLike | None) -> tuple[Array, Array]:
    """:func:`density_kde`'s initial states ``(n, N)`` (``x0``, or drawn from the supply)
    and their relative weights ``(N,)``, normalized to sum to ``N``."""
    if x0 is None:
        if int(n_trajectories) != n_trajectories or n_trajectories < 1:
            raise InvalidInput(f"`n_trajectories` must be a positive integer, got {n_trajectories}")
        N = int(n_trajectories)
        check_memory(8.0 * N * (3 * n + 4),
                     f"density_kde: `n_trajectories` = {N:.4g} (their initial states, "
                     f"{n} x {N:.4g} floats, and per-trajectory records)")
        X0 = supply.sample(N, gen)
    else:
        X0 = np.asarray(x0, dtype=float)
        if X0.ndim != 2 or X0.shape[0] != n:
            raise InvalidInput(f"`x0` must have shape ({n}, N), got {X0.shape}")
        N = X0.shape[1]
    if x0_weights is None:
        tw = np.ones(N)
    else:
        if x0 is None:
            raise InvalidArgumentType("`x0_weights` needs `x0`")
        tw = np.asarray(x0_weights, dtype=float)
        if tw.shape != (N,) or not np.all(np.isfinite(tw)) or np.any(tw < 0) or not tw.sum() > 0:
            raise InvalidInput(
                f"`x0_weights` must be {N} finite nonnegative weights, not all zero"
            )
        tw = tw * (N / tw.sum())
    return X0, tw


def _kde_chunks(job: _KdeJob, chunks: Any, X0: Array, tw: Array, h: Array | None,
                rho: Array, max_chunk_bytes: float
                ) -> tuple[Array, float, int, list[tuple[int, float]], str]:
    """Simulate and scatter every chunk ``(a, b)`` of trajectories into ``rho``.

    With no bandwidth ``h`` yet, the first chunk (the pilot) gives it: held in memory if it
    fits in ``max_chunk_bytes``, else simulated twice. Returns ``h``, the mass that left the
    grid, the number of trajectories that entered the danger set, the first few of them
    ``(trajectory, time)`` and how the pilot was run.
    """
    n, M = X0.shape[0], job.M
    outflow = 0.0
    n_danger = 0
    offenders: list[tuple[int, float]] = []
    mode = "streamed"
    for a, b in chunks:
        check_interrupt()  # Ctrl-C / SIGTERM: stop here (densafe.signals)
        if h is None:
            if 8.0 * n * (b - a) * (M + 1) * 4 <= max_chunk_bytes:
                h, out, sim = job.held(X0[:, a:b], tw[a:b], a, rho)
                mode = "held pilot, then streamed"
            else:
                h = job.moments_bandwidth(X0[:, a:b], tw[a:b], a)
                out, sim = job.stream(X0[:, a:b], tw[a:b], a, h, rho)
                mode = "pilot simulated twice (moments, then scatter), then streamed"
        else:
            out, sim = job.stream(X0[:, a:b], tw[a:b], a, h, rho)
        outflow += out
        if sim.entered is not None and sim.first is not None:
            hit = np.flatnonzero(sim.entered)
            n_danger += int(hit.size)
            for i in hit[: max(0, MAX_REPORTED - len(offenders))]:
                offenders.append((int(i) + a, float(sim.first[i])))
    assert h is not None
    return h, outflow, n_danger, offenders, mode


#: Time steps scattered together by :func:`density_kde` (per chunk of trajectories).
KDE_BLOCK = 32


class _KdeJob:
    """The streamed simulate-and-scatter loop of :func:`density_kde`, one chunk at a time."""

    def __init__(self, grid: Grid, f: Callable[[Array], Array] | None, step: Any,
                 total: float, kappa: float, t_s: float, M: int, substeps: int, method: str,
                 wrap: Any, danger: Any, engine: str, N: int, B: int, policy: Any = None,
                 running_cost: Any = None, distance: Any = None) -> None:
        self.grid, self.f, self.step, self.total, self.kappa = grid, f, step, total, kappa
        self.t_s, self.M, self.substeps, self.method = t_s, M, substeps, method
        self.wrap, self.danger, self.engine, self.N, self.B = wrap, danger, engine, N, B
        self.policy, self.running_cost = policy, running_cost
        self.distance = distance
        self.fused: FusedKde | None = None
        self.fused_chunks = 0
        self.t_sim = self.t_kde = 0.0
        self.cost = 0.0
        n = grid.ndim
        # per axis: mass below lo / above hi, and the farthest coordinate on each side
        self._out_mass = np.zeros((n, 2))
        self._out_far = np.stack([np.full(n, np.inf), np.full(n, -np.inf)], axis=1)

    def extras(self, samples: Array, weights: Array) -> None:
        """The sample cost and the samples outside the box, of one scattered block."""
        self.outside(samples, weights)
        self.add_cost(samples, weights)

    def outside(self, samples: Array, weights: Array) -> None:
        """Add the masses of ``samples`` outside the box, per bounded axis and side."""
        g = self.grid
        for k in range(g.ndim):
            if g.periodic[k]:
                continue
            xk = samples[k]
            below, above = xk < g.lo[k], xk > g.hi[k]
            if below.any():
                self._out_mass[k, 0] += float(weights[below].sum())
                self._out_far[k, 0] = min(self._out_far[k, 0], float(xk[below].min()))
            if above.any():
                self._out_mass[k, 1] += float(weights[above].sum())
                self._out_far[k, 1] = max(self._out_far[k, 1], float(xk[above].max()))

    def add_cost(self, samples: Array, weights: Array, u: Array | None = None) -> None:
        """Add ``sum m C(x, u(x))`` of the samples (with a ``running_cost``); ``u`` the
        policy's inputs at them when known (``(m, S)``, as the policy returns them)."""
        if self.running_cost is not None:
            if u is None:
                u = np.asarray(self.policy(samples), dtype=float)
            c = np.asarray(self.running_cost(samples, u), dtype=float).reshape(-1)
            if c.shape != weights.shape or not np.all(np.isfinite(c)):
                raise InvalidInput("`running_cost` must return one finite value per sample")
            self.cost += float(c @ weights)

    def outside_summary(self) -> list[dict[str, Any]]:
        """Per axis with samples outside the box: side, sample mass, farthest coordinate."""
        out: list[dict[str, Any]] = []
        for k in range(self.grid.ndim):
            for side, name in ((0, "lo"), (1, "hi")):
                if self._out_mass[k, side] > 0:
                    out.append({"axis": k, "side": name,
                                "mass": float(self._out_mass[k, side]),
                                "farthest": float(self._out_far[k, side])})
        return out

    def stepper(self, x0: Array, a: int, danger: bool = True) -> _Stepper:
        sim = _Stepper(self.f, np.array(x0, dtype=float), t_s=self.t_s,
                       substeps=self.substeps, method=self.method, step=self.step,
                       wrap=self.wrap, danger=self.danger if danger else None,
                       index_offset=a, engine=self.engine)
        self.engine = sim.engine
        return sim

    def masses(self, start: int, stop: int) -> Array:
        return kde_sample_weights(self.kappa, self.t_s, self.M, self.total, self.N,
                                  start=start, stop=stop)

    def mass_sum(self, tw: Array) -> float:
        # sum over all samples of tw_i m_j = sum(tw) * sum_j m_j, block by block
        s = 0.0
        for j0 in range(0, self.M + 1, 1 << 16):
            s += float(self.masses(j0, min(self.M + 1, j0 + (1 << 16))).sum())
        return s * float(tw.sum())

    def blocks(self, sim: _Stepper) -> Any:
        """Yield ``(j0, states)``: states ``(k + 1, n, Nc)`` at steps ``j0 .. j0 + k``."""
        prev = sim.x.copy()
        if self.M == 0:
            yield 0, prev[None]
            return
        while sim.j < self.M:
            j0 = sim.j
            ts = time.perf_counter()
            blk = sim.advance(min(self.B, self.M - j0))
            self.t_sim += time.perf_counter() - ts
            states = np.concatenate([prev[None], blk])
            prev = blk[-1].copy()
            yield j0, states

    def can_fuse(self, sim: _Stepper) -> bool:
        """Whether the compiled kernel can do this chunk's KDE work (:class:`FusedKde`)."""
        return (sim.engine == "compiled" and self.M > 0
                and (self.danger is None or self.distance is not None))

    def finish(self) -> float:
        """Add the fused chunks' tables to the density and their outside masses to the
        record; return their outflow (0 when no chunk was fused)."""
        if self.fused is None:
            return 0.0
        outflow, mass, far = self.fused.reduce()
        self._out_mass += mass
        self._out_far[:, 0] = np.minimum(self._out_far[:, 0], far[:, 0])
        self._out_far[:, 1] = np.maximum(self._out_far[:, 1], far[:, 1])
        return outflow

    def stream_fused(self, sim: _Stepper, tw: Array, h: Array, rho: Array) -> None:
        """One chunk through the fused kernel: its samples go onto the groups' tables."""
        if self.fused is None or not np.array_equal(self.fused.h, h):
            if self.fused is not None:
                raise InvalidInput("density_kde: the bandwidth changed between chunks")
            self.fused = FusedKde(self.grid, h, self.masses(0, self.M + 1), rho,
                                  self.distance if self.danger is not None else None,
                                  record=self.running_cost is not None)
        fk = self.fused
        self.fused_chunks += 1
        while sim.j < self.M:
            check_interrupt()
            j0 = sim.j
            k = min(self.B, self.M - j0)
            ts = time.perf_counter()
            blk = sim.advance_kde(k, fk, tw)
            self.t_sim += time.perf_counter() - ts
            if blk is not None:  # samples j0 .. j0 + k - 1 with u* there, for the cost
                tk = time.perf_counter()
                xb, ub = blk
                weights = np.outer(tw, self.masses(j0, j0 + k)).ravel()
                self.add_cost(xb.reshape(self.grid.ndim, -1), weights,
                              ub.reshape(ub.shape[0], -1))
                self.t_kde += time.perf_counter() - tk
        if self.running_cost is not None:  # the last sample, j = M
            tk = time.perf_counter()
            self.add_cost(sim.x, tw * self.masses(self.M, self.M + 1)[0])
            self.t_kde += time.perf_counter() - tk

    def stream(self, x0: Array, tw: Array, a: int, h: Array, rho: Array) -> tuple[float, Any]:
        sim = self.stepper(x0, a)
        if self.can_fuse(sim):
            self.stream_fused(sim, tw, h, rho)
            return 0.0, sim
        outflow = 0.0
        for j0, states in self.blocks(sim):
            check_interrupt()
            tk = time.perf_counter()
            check_sampling_interval(self.grid, states, h, self.t_s, index_offset=a,
                                    step_offset=j0)
            sel = states if j0 == 0 else states[1:]  # step j0 was scattered with the last block
            js = j0 if j0 == 0 else j0 + 1
            samples = np.ascontiguousarray(sel.transpose(1, 2, 0)).reshape(self.grid.ndim, -1)
            weights = np.outer(tw, self.masses(js, js + sel.shape[0])).ravel()
            outflow += kde_scatter(self.grid, samples, weights, h, out=rho)
            self.extras(samples, weights)
            self.t_kde += time.perf_counter() - tk
        return outflow, sim

    def held(self, x0: Array, tw: Array, a: int, rho: Array) -> tuple[Array, float, Any]:
        """The pilot chunk, held whole: the in-memory method exactly (default bandwidth)."""
        sim = self.stepper(x0, a)
        n, Nc = x0.shape
        states = np.empty((self.M + 1, n, Nc))
        for j0, blk in self.blocks(sim):
            states[j0:j0 + blk.shape[0]] = blk
        tk = time.perf_counter()
        samples = np.ascontiguousarray(states.transpose(1, 2, 0).reshape(n, -1))
        weights = np.outer(tw, self.masses(0, self.M + 1)).ravel()
        h = default_bandwidth(self.grid, samples, weights)
        check_sampling_interval(self.grid, states, h, self.t_s, index_offset=a)
        outflow = kde_scatter(self.grid, samples, weights, h, out=rho)
        self.extras(samples, weights)
        self.t_kde += time.perf_counter() - tk
        return h, outflow, sim

    def moments_bandwidth(self, x0: Array, tw: Array, a: int) -> Array:
        """:func:`default_bandwidth` of the pilot's samples from streamed weighted moments."""
        sim = self.stepper(x0, a, danger=False)
        n = x0.shape[0]
        c = sim.x.mean(axis=1)  # a shift for the one-pass variance
        sw = sww = 0.0
        s1 = np.zeros(n)
        s2 = np.zeros(n)
        for j0, states in self.blocks(sim):
            sel = states if j0 == 0 else states[1:]
            js = j0 if j0 == 0 else j0 + 1
            w = np.outer(self.masses(js, js + sel.shape[0]), tw)  # (k, Nc)
            d = sel - c[None, :, None]
            sw += float(w.sum())
            sww += float((w * w).sum())
            s1 += np.einsum("jk,jik->i", w, d)
            s2 += np.einsum("jk,jik->i", w, d * d)
        if not sw > 0:
            return bandwidth_from_moments(self.grid, np.zeros(n), 0.0)
        mean = s1 / sw
        sd = np.sqrt(np.maximum(s2 / sw - mean * mean, 0.0))
        return bandwidth_from_moments(self.grid, sd, sw * sw / sww)


def check_sampling_interval(
    grid: Grid, states: Array, bandwidth: ArrayLike, t_s: float, *, index_offset: int = 0,
    step_offset: int = 0,
) -> float:
    """Refuse a KDE sampling interval too coarse for the bandwidth.

    A recorded step longer than the kernel half-width ``h_k`` on axis ``k`` (that is,
    ``max|F| t_s > h``) lets a trajectory jump over nodes: its mass lands in beads, and a
    danger set between two samples is missed. Only steps with an end within ``h`` of the
    grid box count (outside, the samples deposit nothing); periodic axes are measured the
    short way round.

    Parameters
    ----------
    grid : Grid
    states : ndarray, shape (R, n, N)
        Recorded states (``Rollout.states``), ``t_s`` apart.
    bandwidth : float or array_like, shape (n,)
    t_s : float
    index_offset : int
        Added to trajectory indices in the message.
    step_offset : int
        The step index of ``states[0]`` (a streamed block), for the times in the message.

    Returns
    -------
    float
        The largest ``step_k / h_k`` met (at most 1).

    Raises
    ------
    ValueError
        Naming ``t_s``, the trajectory, the axis, the measured step and ``h``.
    """
    h = check_bandwidth(bandwidth, grid.ndim, grid)
    X = np.asarray(states, dtype=float)
    if X.ndim != 3 or X.shape[1] != grid.ndim:
        raise InvalidInput(f"`states` must have shape (R, {grid.ndim}, N), got {X.shape}")
    if X.shape[0] < 2 or X.shape[2] == 0:
        return 0.0
    near = np.ones(X.shape[:1] + X.shape[2:], dtype=bool)
    for k in range(grid.ndim):
        if not grid.periodic[k]:
            near &= (X[:, k] >= grid.lo[k] - h[k]) & (X[:, k] <= grid.hi[k] + h[k])
    rel = near[1:] | near[:-1]
    worst = 0.0
    for k in range(grid.ndim):
        d = X[1:, k] - X[:-1, k]
        if grid.periodic[k]:
            L = float(grid.period[k])
            d = d - L * np.round(d / L)
        d = np.where(rel, np.abs(d), 0.0)
        j, i = np.unravel_index(int(np.argmax(d)), d.shape)
        m = float(d[j, i])
        if m > h[k] * (1.0 + 1e-12):
            raise InvalidInput(
                f"`t_s` = {t_s:g} is too coarse for the KDE bandwidth: trajectory "
                f"{int(i) + index_offset} moves {m:.4g} on axis {k} in one recorded step "
                f"(t = {(j + step_offset) * t_s:g} to {(j + step_offset + 1) * t_s:g}), more "
                f"than the kernel half-width h = {h[k]:.4g} (max|F| t_s > h), so its samples "
                f"skip nodes; use "
                f"t_s <= {t_s * h[k] / m:.3g} or a wider `bandwidth`"
            )
        worst = max(worst, m / h[k])
    return worst


# ------------------------------------------------------------------------- adjoint
#: Nodes per batch of the adjoint's drift (typed dynamics and a grid policy).
_DRIFT_SLAB = 1 << 14


def _drift_on_grid(grid: Grid, dynamics: Any, policy: Any) -> Array:
    shape = (grid.ndim,) + grid.shape
    if isinstance(dynamics, np.ndarray) and policy is None:
        drift = np.asarray(dynamics, dtype=float)
    elif isinstance(dynamics, ControlAffine) and isinstance(policy, GridPolicy):
        # both pointwise: the nodes and the temporaries a slab of axis 0 at a time
        drift = np.empty(shape)
        step = max(1, _DRIFT_SLAB // max(1, grid.size // grid.shape[0]))
        f = _as_closed_loop(dynamics, policy)
        for a in range(0, grid.shape[0], step):
            sl = slice(a, min(a + step, grid.shape[0]))
            X = grid.points(sl)
            drift[:, sl] = np.asarray(f(X.reshape(grid.ndim, -1)),
                                      dtype=float).reshape(X.shape)
    else:
        X = grid.points().reshape(grid.ndim, -1)
        drift = np.asarray(_as_closed_loop(dynamics, policy)(X), dtype=float).reshape(shape)
    if drift.shape != shape:
        raise InvalidInput(f"the drift must have shape {shape}, got {drift.shape}")
    return drift


def _transposed_system(grid: Grid, drift: Array, kappa: float, solver: str) -> Any:
    """``(kappa I - A_u)^T``: a CSC matrix for the direct solve, else the compact form.

    The iterative solve is the HJB step's own BiCGSTAB/ILU(0) on the transpose of the
    compact upwind system (:class:`densafe.hjb.compact.TransposedUpwindSystem`: ``M``'s
    tables read column-wise, ILU(0) the transpose of ``M``'s, in ``M``'s reflection),
    64 B/node in 4-D against 152 for a transposed slot table and its factors.
    """
    if solver == "direct" or (solver == "auto" and grid.size <= 20_000):
        return system_matrix(grid, drift, kappa).T.tocsc()
    return UpwindSystem(UpwindStencil(grid), drift, kappa).transposed()


def _solve_transposed(grid: Grid, system: Any, phi: Array,
                      rtol: float) -> tuple[Array, dict[str, Any]]:
    b = phi.ravel()
    if not isinstance(system, StencilSystem):
        rho = np.asarray(spla.spsolve(system, b))
        res = float(np.linalg.norm(system @ rho - b)) / max(float(np.linalg.norm(b)), 1e-300)
        return rho.reshape(grid.shape), {"solver": "direct", "residual": res}
    rho, info = solve_linear(system, b, settings=LinearSolverSettings(rtol=rtol, maxiter=5000))
    if not info.converged:
        raise SolverFailure(
            f"density_adjoint: the iterative solve stopped at residual {info.residual:.2e} "
            f"> rtol = {rtol:g} after {info.iterations} iterations"
        )
    return rho.reshape(grid.shape), {"solver": info.method, "residual": info.residual,
                                     "iterations": info.iterations}


#: ``density_adjoint(scheme=...)``.
ADJOINT_SCHEMES = ("upwind", "semi-lagrangian")
#: Floor of the adjoint's stated mass tolerance (its identity holds to solver precision).
ADJOINT_MASS_RTOL = 1e-8


def density_adjoint(
    grid: Grid,
    dynamics: Any,
    policy: Any,
    supply: Supply,
    kappa: float,
    *,
    solver: str = "auto",
    rtol: float = 1e-11,
    scheme: str = "upwind",
    cfl: float = DEFAULT_CFL,
    dt: float | None = None,
) -> DensityResult:
    """``rho`` from the discrete adjoint ``(kappa I - A_u)^T rho = phi_+`` (beyond the paper).

    ``A_u`` is the upwind generator of the HJB step (:func:`densafe.hjb.operator.system_matrix`),
    so for the value ``V`` of the same policy, ``(kappa I - A_u) V = C_u``,

    - duality: ``<phi_+, V> = phi^T (kappa I - A)^{-1} C_u = <rho, C_u>`` (Lemma 2, discrete);
    - mass: rows of ``A`` sum to zero, so ``kappa * sum(rho) = sum(phi)``.

    Both inner products carry the factor ``grid.cell_volume``; ``rho`` is a density.

    Parameters
    ----------
    grid : Grid
    dynamics, policy :
        As :func:`density_kde`; or ``dynamics`` an array ``(n, *grid.shape)`` holding the
        closed-loop drift at the nodes, with ``policy=None``.
    supply : Supply
    kappa : float
    solver : {"auto", "direct", "iterative"}
        SuperLU, or the HJB step's BiCGSTAB/ILU(0) on the transposed compact system; "auto" picks
        direct up to 20000 nodes.
    rtol : float
        Relative residual of the iterative solver (``scheme="upwind"``); relative error
        bound of the Neumann iteration (``scheme="semi-lagrangian"``).
    scheme : {"upwind", "semi-lagrangian"}
        ``"upwind"``: the exact transpose of the HJB step's upwind operator (above; first
        order, numerically diffusive: 40% L1 on the Fig. 3 toy at 161^2 nodes).
        ``"semi-lagrangian"``: the dual of the semi-Lagrangian chain of the same closed
        loop (:mod:`densafe.density.semilagrangian`): every node steps along its
        characteristic over ``dt`` (RK4), lands by multilinear weights ``P``, and its
        discounted occupation over the step is deposited along its path (``Q``):
        ``rho = Q^T (I - e^{-kappa dt} P^T)^{-1} phi_+``. Exact duality
        ``<phi_+, V_SL> = <rho, C>`` with the monotone primal
        ``(I - e^{-kappa dt} P) V_SL = Q C`` (:meth:`SemiLagrangianChain.value`), and
        exact mass ``kappa sum(rho) = sum(phi)``; 7% L1 on the toy at the default
        ``cfl`` (BENCHMARKS.md). It is the dual of ``V_SL``, not of the upwind HJB value
        that Algorithm 1 minimizes. ``solver="auto"`` is the Neumann iteration there.
    cfl : float
        ``scheme="semi-lagrangian"``: ``dt = cfl * min_k dx_k / max_i |f_k(x_i)|`` (the
        step in units of the largest step that moves no node over one cell).
    dt : float, optional
        ``scheme="semi-lagrangian"``: the step itself (s), instead of ``cfl``.

    Returns
    -------
    DensityResult
        ``info`` holds ``residual`` and ``mass_residual`` (``kappa sum(rho) / sum(phi) - 1``);
        with the semi-Lagrangian scheme also ``scheme``, ``dt``, ``substeps`` and
        ``iterations``. ``mass_check``: ``kappa sum(rho) = sum(phi)`` within
        ``max(1e-8, 4 sqrt(N) residual ||phi|| / sum(phi))`` (the residual bound; for the
        semi-Lagrangian scheme ``max(1e-8, 4 error_bound)``, the iteration's 1-norm bound).
    """
    kappa = _check_common(supply, kappa, grid.ndim)
    if solver not in ("auto", "direct", "iterative"):
        raise InvalidInput(f"`solver` must be 'auto', 'direct' or 'iterative', got {solver!r}")
    if scheme not in ADJOINT_SCHEMES:
        raise InvalidInput(f"`scheme` must be one of {', '.join(map(repr, ADJOINT_SCHEMES))}, "
                         f"got {scheme!r}")
    if not (rtol > 0 and math.isfinite(rtol)):
        raise InvalidInput(f"`rtol` must be positive and finite, got {rtol!r}")
    if scheme == "semi-lagrangian":
        return _density_semi_lagrangian(grid, dynamics, policy, supply, kappa, solver, rtol,
                                        cfl, dt)
    if dt is not None or cfl != DEFAULT_CFL:
        raise InvalidArgumentType("`cfl` and `dt` belong to `scheme='semi-lagrangian'`")
    t0 = time.perf_counter()
    phi = supply.on_grid(grid)
    drift = _drift_on_grid(grid, dynamics, policy)
    t1 = time.perf_counter()
    system = _transposed_system(grid, drift, kappa, solver)
    del drift  # the system holds what the solve needs: the drift is not kept through it
    rho, info = _solve_transposed(grid, system, phi, rtol)
    del system
    t2 = time.perf_counter()
    # kappa sum(rho) - sum(phi) = sum(M^T rho - phi), and |sum r| <= sqrt(N) ||r||: the
    # identity holds to the solver's residual (it fails only if rows of A_u do not sum to 0)
    bound = math.sqrt(grid.size) * info["residual"] * float(np.linalg.norm(phi)) / phi.sum()
    return _adjoint_result(grid, rho, phi, supply, kappa, info, bound, "", (t0, t1, t2))


def _adjoint_result(grid: Grid, rho: Array, phi: Array, supply: Supply, kappa: float,
                    info: dict[str, Any], bound: float, detail: str,
                    times: tuple[float, float, float]) -> DensityResult:
    """An adjoint density's result with its mass check ``kappa sum(rho) = sum(phi_+)``, to
    ``max(ADJOINT_MASS_RTOL, 4 bound)`` (``bound``: the solve's own error bound on it)."""
    info["mass_residual"] = float(kappa * rho.sum() / phi.sum() - 1.0)
    dv = grid.cell_volume
    info["phi_mass"] = float(phi.sum() * dv)
    measured = float(rho.sum() * dv)
    check = MassCheck.compare(
        "adjoint", info["phi_mass"] / kappa, measured, 0.0,
        max(ADJOINT_MASS_RTOL, 4.0 * bound),
        detail=f"{detail}{100 * info['phi_mass'] / supply.total:.4g}% of Phi_+ lies on the "
               "grid",
    )
    t0, t1, t2 = times
    return DensityResult(
        density=rho,
        method="adjoint",
        total_mass=measured,
        expected_mass=supply.total / kappa,
        captured_fraction=1.0,
        timings={"setup": t1 - t0, "solve": t2 - t1, "total": t2 - t0},
        info=info,
        mass_check=check,
    )


def _density_semi_lagrangian(grid: Grid, dynamics: Any, policy: Any, supply: Supply,
                             kappa: float, solver: str, rtol: float, cfl: float,
                             dt: float | None) -> DensityResult:
    """``density_adjoint(scheme="semi-lagrangian")``."""
    if isinstance(cfl, bool) or not isinstance(cfl, int | float) or not (
            math.isfinite(cfl) and cfl > 0):
        raise InvalidInput(f"`cfl` must be a positive number, got {cfl!r}")
    if dt is not None and (isinstance(dt, bool) or not isinstance(dt, int | float)
                           or not (math.isfinite(dt) and dt > 0)):
        raise InvalidInput(f"`dt` must be a positive number (s), got {dt!r}")
    t0 = time.perf_counter()
    phi = supply.on_grid(grid)
    drift = _drift_on_grid(grid, dynamics, policy)
    f: Callable[[Array], Array] | Array
    if isinstance(dynamics, np.ndarray) and policy is None:
        f = drift  # interpolated between the nodes
    else:
        f = _as_closed_loop(dynamics, policy)
    chain = semi_lagrangian_chain(grid, f, kappa, cfl=float(cfl), dt=dt, drift=drift)
    t1 = time.perf_counter()
    rho, sinfo = chain.density(phi, solver=solver, rtol=rtol)
    t2 = time.perf_counter()
    info: dict[str, Any] = dict(sinfo)
    info |= {"scheme": "semi-lagrangian", "dt": chain.dt, "substeps": chain.substeps,
             "cfl_step": chain.dt / float(cfl) if dt is None else None}
    # rows of P sum to 1 and Q's weights to (1 - gamma) / kappa: kappa sum(rho) = sum(phi)
    # exactly for the exact solve; the iteration's 1-norm error bound bounds the rest
    err = float(info.get("error_bound", info["residual"]))
    return _adjoint_result(grid, rho, phi, supply, kappa, info, err,
                           f"semi-Lagrangian, dt = {chain.dt:.4g}; ", (t0, t1, t2))


# ----------------------------------------------------------------- characteristics
#: Default quadrature tolerance of the characteristics mass check (relative to
#: ``Phi_+ (1 - exp(-kappa T)) / kappa``), on top of four Monte Carlo standard errors.
CHARACTERISTICS_MASS_RTOL = 0.02


def density_characteristics(
    grid: Grid | ArrayLike,
    dynamics: Any,
    policy: Any,
    supply: Supply,
    kappa: float,
    *,
    t_max: float | None = None,
    dt: float = 0.02,
    horizon_tol: float = 1e-3,
    divergence: Callable[[Array], Array] | None = None,
    chunk: int = 200_000,
    danger: Callable[[Array], NDArray[np.bool_]] | ArrayLike | None = None,
    n_check: int = 400,
    check_rtol: float = CHARACTERISTICS_MASS_RTOL,
    rng: np.random.Generator | int | None = 0,
) -> DensityResult:
    """``rho_s`` by characteristics (eqs. 7-9): backward RK4 from every query point.

    The method has no exact mass identity, and it is only as good as ``div f``: on a
    discontinuous closed loop (a bang-bang or switching grid policy) the finite-difference
    divergence is meaningless at the switching surfaces and ``kappa + div f > 0``
    (Proposition 1) fails there. So on a grid, every call checks the estimate against an
    independent one: a forward Monte Carlo of ``n_check`` trajectories from the supply,
    ``Phi_+ E[int_0^T exp(-kappa t) 1{x(t) in box} dt]`` (the box of the nodes' cells). It
    **refuses**, raising :class:`DensityError`, when the grid mass differs from it by more
    than ``check_rtol`` plus four standard errors, when the mass in total or in ``danger``
    exceeds ``Phi_+ (1 - exp(-kappa T)) / kappa``, or when the estimate is not finite.

    Parameters
    ----------
    grid : Grid or array_like, shape (n, *b)
        The nodes of a grid, or arbitrary query points (no mass check then). Periodic axes
        wrap the backward flow.
    dynamics, policy : as :func:`density_kde`
    supply : Supply
        Needs a density (:meth:`Supply.pdf`) and, for the check, samples.
    kappa : float
    t_max : float, optional
        Horizon; default ``log(1 / horizon_tol) / kappa`` (the mass beyond it is
        ``horizon_tol`` of the total, as for the KDE).
    dt : float
        RK4 step (of the backward flow and of the Monte Carlo check).
    divergence : callable, optional
        ``div f`` state-first ``(n, Q) -> (Q,)``; central finite differences of ``f`` when None.
    chunk : int
        Query points integrated together.
    danger : callable or ndarray of bool, shape ``grid.shape``, optional
        The danger set (a state-first test, or a node mask): its mass above the total is
        refused too.
    n_check : int
        Monte Carlo trajectories of the check (0 skips the Monte Carlo part, not the others).
    check_rtol : float
        Quadrature tolerance of the check, relative to ``Phi_+ (1 - exp(-kappa T)) / kappa``.
    rng : Generator, int or None
        Seed of the check's initial states (default 0: the same check on every call).

    Returns
    -------
    DensityResult
        ``info["min_rate"]``: the smallest ``kappa + div f`` met; Proposition 1 asks > 0.
        ``mass_check`` (on a grid): the comparison with the Monte Carlo estimate.

    Raises
    ------
    DensityError
        When the estimate is inconsistent (above); the message gives the numbers and why.
    """
    on_grid = isinstance(grid, Grid)
    pts = grid.points() if isinstance(grid, Grid) else np.asarray(grid, dtype=float)
    n = pts.shape[0]
    kappa = _check_common(supply, kappa, n)
    if not dt > 0:
        raise InvalidInput(f"`dt` must be positive, got {dt}")
    T = math.log(1.0 / horizon_tol) / kappa if t_max is None else float(t_max)
    if not T > 0:
        raise InvalidInput(f"`t_max` must be positive, got {t_max}")
    if int(n_check) != n_check or n_check < 0:
        raise InvalidInput(f"`n_check` must be a nonnegative integer, got {n_check!r}")
    if not (np.isfinite(check_rtol) and check_rtol > 0):
        raise InvalidInput(f"`check_rtol` must be positive and finite, got {check_rtol}")
    mask = None
    if danger is not None:
        if callable(danger):
            mask = np.asarray(danger(pts), dtype=bool)
        else:
            mask = np.asarray(danger, dtype=bool)
        if mask.shape != pts.shape[1:]:
            raise InvalidInput(f"`danger` must give shape {pts.shape[1:]}, got {mask.shape}")
    f = _as_closed_loop(dynamics, policy)
    wrap = grid.wrap if isinstance(grid, Grid) and grid.any_periodic else None
    flat = pts.reshape(n, -1)
    out = np.empty(flat.shape[1])
    t0 = time.perf_counter()
    info: dict[str, Any] = {}
    min_rate = np.inf
    for a in range(0, flat.shape[1], chunk):
        b = min(flat.shape[1], a + chunk)
        out[a:b], info = characteristics(
            flat[:, a:b], f, supply.pdf, kappa, t_max=T, dt=dt, divergence=divergence,
            wrap=wrap,
        )
        min_rate = min(min_rate, info["min_rate"])
    info["min_rate"] = min_rate
    rho = out.reshape(pts.shape[1:])
    captured = 1.0 - math.exp(-kappa * T)
    scale = supply.total * captured / kappa  # the most mass the estimate may carry
    why = _characteristics_reasons(min_rate)
    if not np.all(np.isfinite(rho)):
        raise DensityError(f"density_characteristics refused: the estimate is not finite; {why}")
    t1 = time.perf_counter()
    check = None
    if isinstance(grid, Grid):
        dv = grid.cell_volume
        measured = float(rho.sum() * dv)
        if mask is not None:
            info["danger_mass"] = float(rho[mask].sum() * dv)
        if n_check > 0:
            mc, se = _forward_box_mass(grid, f, supply, kappa, T, dt, int(n_check), rng, wrap)
            info["check_mass"], info["check_se"] = mc, se
            check = MassCheck.compare(
                "characteristics", mc, measured, max(scale - mc, 0.0),
                check_rtol + 4.0 * se / scale, scale=scale,
                detail=f"Monte Carlo of {int(n_check)} trajectories, standard error {se:.3g}",
            )
        else:
            check = MassCheck.compare("characteristics", scale, measured, 0.0, np.inf,
                                      detail="no Monte Carlo check (n_check = 0)")
        over = []
        if measured > scale * (1.0 + check_rtol):
            over.append(f"its total mass {measured:.4g} exceeds Phi_+/kappa = {scale:.4g}")
        if mask is not None and info["danger_mass"] > scale * (1.0 + check_rtol):
            over.append(f"its mass in the danger set {info['danger_mass']:.4g} exceeds "
                        f"Phi_+/kappa = {scale:.4g}")
        if over or not check.passed:
            lead = "; ".join(over + ([check.message] if not check.passed else []))
            raise DensityError(f"density_characteristics refused: {lead}; {why}", check)
    info["check_seconds"] = time.perf_counter() - t1
    total = float(rho.sum() * grid.cell_volume) if isinstance(grid, Grid) else float("nan")
    return DensityResult(
        density=rho,
        method="characteristics",
        total_mass=total,
        expected_mass=supply.total / kappa,
        captured_fraction=captured,
        timings={"total": time.perf_counter() - t0, "check": info["check_seconds"]},
        info=info | {"on_grid": on_grid},
        mass_check=check,
    )


def _characteristics_reasons(min_rate: float) -> str:
    parts = []
    if min_rate <= 0:
        parts.append(
            f"kappa + div f reached {min_rate:.4g} <= 0 along the backward flow, so "
            "Proposition 1's condition fails"
        )
    parts.append(
        "the closed loop may be discontinuous (a bang-bang or switching policy), where the "
        "finite-difference divergence is meaningless at the switching surfaces, or the grid "
        "may not resolve the density; use method 'kde' or 'adjoint'"
    )
    return "; ".join(parts)


def _forward_box_mass(
    grid: Grid, f: Callable[[Array], Array], supply: Supply, kappa: float, T: float,
    dt: float, n: int, rng: np.random.Generator | int | None,
    wrap: Callable[[Array], Array] | None,
) -> tuple[float, float]:
    """``Phi_+ E[int_0^T e^{-kappa t} 1{x(t) in box} dt]`` and its standard error.

    The box is that of the nodes' cells (half a spacing past the end nodes on bounded
    axes), whose volume the node sum ``sum(rho) dV`` integrates over; trapezoid rule in time.
    """
    x = supply.sample(n, as_generator(rng))
    steps = max(1, math.ceil(T / dt))
    h = T / steps
    per = np.asarray(grid.periodic, dtype=bool)
    blo = np.where(per, -np.inf, grid.lo - 0.5 * grid.spacing)[:, None]
    bhi = np.where(per, np.inf, grid.hi + 0.5 * grid.spacing)[:, None]
    Y = np.zeros(n)
    with np.errstate(invalid="ignore", over="ignore"):
        for j in range(steps + 1):
            if wrap is not None:
                x = wrap(x)
            inside = np.all((x >= blo) & (x <= bhi), axis=0)
            wj = h * math.exp(-kappa * j * h) * (0.5 if j in (0, steps) else 1.0)
            Y += wj * inside
            if j < steps:
                x = rk4_step(f, x, h)
    mean = float(supply.total * Y.mean())
    se = float(supply.total * Y.std(ddof=1) / math.sqrt(n)) if n > 1 else math.inf
    return mean, se


METHODS: dict[str, Callable[..., DensityResult]] = {
    "kde": density_kde,
    "adjoint": density_adjoint,
    "characteristics": density_characteristics,
}


def stationary_density(
    grid: Grid,
    dynamics: Any,
    policy: Any,
    supply: Supply,
    kappa: float,
    *,
    method: str = "kde",
    **options: Any,
) -> DensityResult:
    """The stationary density of ``x' = F(x, policy(x))`` under ``supply`` and ``kappa``.

    Parameters
    ----------
    grid : Grid
    dynamics, policy :
        ``F(x, u)`` and a state-first ``u(x)`` (e.g. :class:`~densafe.GridPolicy`); or the
        closed loop ``f(x)`` with ``policy=None``.
    supply : Supply
        ``phi_+`` (eq. 10).
    kappa : float
        Discount.
    method : {"kde", "adjoint", "characteristics"}
    **options
        Passed to :func:`density_kde`, :func:`density_adjoint` or
        :func:`density_characteristics`; an unknown keyword raises TypeError.

    Returns
    -------
    DensityResult
    """
    try:
        fn = METHODS[method]
    except KeyError:
        raise InvalidInput(f"`method` must be one of {sorted(METHODS)}, got {method!r}") from None
    return fn(grid, dynamics, policy, supply, kappa, **options)
