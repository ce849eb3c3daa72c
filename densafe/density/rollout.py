"""Batch rollouts: many closed-loop trajectories simulated together (the KDE's simulator).

All ``N`` trajectories advance in one vectorized state array of shape ``(n, N)``; there is
no Python loop over trajectories, only over time steps.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["Rollout", "RolloutError", "rollout", "closed_loop", "horizon_steps"]

Array = NDArray[np.float64]
ClosedLoop = Callable[[Array], Array]
StepFunction = Callable[[Array, float], Array]
StateMap = Callable[[Array], Array]
DangerTest = Callable[[Array], NDArray[np.bool_]]


class RolloutError(ValueError):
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
    """

    times: Array
    states: Array
    t_s: float
    record_every: int = 1
    entered_danger: NDArray[np.bool_] | None = None
    first_danger_time: Array | None = None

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
        return self.states[-1]


def horizon_steps(kappa: float, t_s: float, tol: float = 1e-3) -> int:
    """Smallest ``M`` with ``exp(-kappa * M * t_s) < tol`` (the KDE horizon, Sec. IV)."""
    if not kappa > 0:
        raise ValueError(f"`kappa` must be positive, got {kappa}")
    if not t_s > 0:
        raise ValueError(f"`t_s` must be positive, got {t_s}")
    if not 0 < tol < 1:
        raise ValueError(f"`tol` must lie in (0, 1), got {tol}")
    M = math.floor(-math.log(tol) / (kappa * t_s)) + 1
    while math.exp(-kappa * M * t_s) >= tol:  # guard against rounding at the boundary
        M += 1
    return M


def closed_loop(
    dynamics: Callable[[Array, Array], Array], policy: Callable[[Array], Array]
) -> ClosedLoop:
    """The closed loop ``f(x) = F(x, policy(x))``, state-first ``(n, N) -> (n, N)``.

    ``policy`` is any callable state-first feedback (e.g. a :class:`~densafe.GridPolicy`)
    returning ``(m, *b)``; a policy returning shape ``b`` is read as a single input.
    """
    if not callable(dynamics):
        raise TypeError("`dynamics` must be callable F(x, u)")
    if not callable(policy):
        raise TypeError("`policy` must be callable u(x)")

    def f(x: Array) -> Array:
        u = np.asarray(policy(x), dtype=float)
        if u.ndim == x.ndim - 1:
            u = u[None]
        return np.asarray(dynamics(x, u), dtype=float)

    return f


def _rk4(f: ClosedLoop, x: Array, h: float) -> Array:
    k1 = f(x)
    k2 = f(x + (0.5 * h) * k1)
    k3 = f(x + (0.5 * h) * k2)
    k4 = f(x + h * k3)
    return x + (h / 6.0) * (k1 + 2.0 * (k2 + k3) + k4)


def _euler(f: ClosedLoop, x: Array, h: float) -> Array:
    return x + h * f(x)


_METHODS = {"rk4": _rk4, "euler": _euler}


def rollout(
    closed_loop: ClosedLoop | None,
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
) -> Rollout:
    """Simulate ``N`` trajectories together and record them every ``record_every * t_s``.

    Parameters
    ----------
    closed_loop : callable or None
        Vectorized ``f(x)``, ``(n, N) -> (n, N)``; integrated with ``substeps`` fixed steps
        of ``method`` per sampling interval ``t_s``. None when ``step`` is given.
    x0 : array_like, shape (n, N)
        Initial states (one column per trajectory).
    t_s : float
        Sampling interval.
    n_steps : int
        Number of intervals ``M``; the horizon is ``M * t_s``.
    substeps : int
        Integrator steps per interval.
    method : {"rk4", "euler"}
        Fixed-step integrator.
    step : callable, optional
        A black-box simulator ``x_{k+1} = step(x_k, t_s)``, ``(n, N) -> (n, N)``, used instead
        of integrating ``closed_loop``: all KDE needs is a simulator.
    record_every : int
        Keep every k-th state (memory: ``(M / k + 1) * n * N`` floats).
    index_offset : int
        Added to trajectory indices in error messages (for callers that chunk).
    wrap : callable, optional
        State-first ``(n, N) -> (n, N)`` map applied to the initial states and after every
        integrator step (or ``step`` call), e.g. :meth:`densafe.Grid.wrap` for periodic axes.
    danger : callable, optional
        State-first danger test ``(n, N) -> bool (N,)``, evaluated at every simulated state:
        the initial one and after every integrator substep (after ``wrap``), so a
        trajectory that crosses a thin danger set between recorded samples is caught as
        long as one substep lands in it.

    Returns
    -------
    Rollout
        ``times`` of shape ``(R,)`` and ``states`` of shape ``(R, n, N)``, float64,
        ``R = n_steps // record_every + 1``; ``entered_danger`` and ``first_danger_time``
        when ``danger`` is given.

    Raises
    ------
    RolloutError
        As soon as a state is not finite, naming the trajectory and the time.
    """
    x = np.array(x0, dtype=float, copy=True)
    if x.ndim == 1:
        x = x[:, None]
    if x.ndim != 2:
        raise ValueError(f"`x0` must have shape (n, N), got {np.shape(x0)}")
    if not (np.isfinite(t_s) and t_s > 0):
        raise ValueError(f"`t_s` must be positive and finite, got {t_s}")
    if int(n_steps) != n_steps or n_steps < 0:
        raise ValueError(f"`n_steps` must be a nonnegative integer, got {n_steps!r}")
    if int(substeps) != substeps or substeps < 1:
        raise ValueError(f"`substeps` must be a positive integer, got {substeps!r}")
    if int(record_every) != record_every or record_every < 1:
        raise ValueError(f"`record_every` must be a positive integer, got {record_every!r}")
    n_steps, substeps, record_every = int(n_steps), int(substeps), int(record_every)
    if wrap is not None and not callable(wrap):
        raise TypeError("`wrap` must be a callable state map wrap(x)")
    if danger is not None and not callable(danger):
        raise TypeError("`danger` must be a callable test danger(x) -> bool (N,)")
    if step is None:
        if closed_loop is None or not callable(closed_loop):
            raise TypeError("`closed_loop` must be a callable f(x) when `step` is not given")
        if method not in _METHODS:
            raise ValueError(f"`method` must be one of {sorted(_METHODS)}, got {method!r}")
        integ = _METHODS[method]
        h = t_s / substeps
        f = closed_loop

        def one(x: Array) -> Array:
            return integ(f, x, h)
    else:
        if not callable(step):
            raise TypeError("`step` must be callable step(x, t_s)")
        substeps, h = 1, t_s
        sim = step

        def one(x: Array) -> Array:
            return np.asarray(sim(x, t_s), dtype=float)

    N = x.shape[1]
    entered: NDArray[np.bool_] | None = None
    first: Array | None = None
    if wrap is not None:
        x = _apply(wrap, x, "wrap")
    _check_finite(x, 0.0, index_offset)
    if danger is not None:
        entered = np.zeros(N, dtype=bool)
        first = np.full(N, np.inf)
        _danger_update(danger, x, 0.0, entered, first)
    R = n_steps // record_every + 1
    states = np.empty((R,) + x.shape)
    states[0] = x
    r = 1
    for j in range(1, n_steps + 1):
        for sub in range(1, substeps + 1):
            x = one(x)
            if x.shape != states.shape[1:]:
                raise ValueError(
                    f"the simulator returned shape {x.shape}, expected {states.shape[1:]}"
                )
            if wrap is not None:
                x = _apply(wrap, x, "wrap")
            if danger is not None:
                assert entered is not None and first is not None
                _danger_update(danger, x, (j - 1) * t_s + sub * h, entered, first)
        _check_finite(x, j * t_s, index_offset)
        if j % record_every == 0:
            states[r] = x
            r += 1
    times = t_s * record_every * np.arange(R, dtype=float)
    return Rollout(times=times, states=states, t_s=float(t_s), record_every=record_every,
                   entered_danger=entered, first_danger_time=first)


def _apply(fn: StateMap, x: Array, name: str) -> Array:
    y = np.asarray(fn(x), dtype=float)
    if y.shape != x.shape:
        raise ValueError(f"`{name}` returned shape {y.shape}, expected {x.shape}")
    return y


def _danger_update(
    danger: DangerTest, x: Array, t: float, entered: NDArray[np.bool_], first: Array
) -> None:
    d = np.asarray(danger(x))
    if d.shape != entered.shape:
        raise ValueError(f"`danger` must return shape {entered.shape}, got {d.shape}")
    d = d.astype(bool, copy=False)
    new = d & ~entered
    if new.any():
        first[new] = t
        entered |= new


def _check_finite(x: Array, t: float, offset: int) -> None:
    # one reduction per step; the slow search runs only on failure
    if not np.isfinite(x.sum()):
        bad = np.flatnonzero(~np.all(np.isfinite(x), axis=0))
        if bad.size:
            i = int(bad[0])
            raise RolloutError(i + offset, t, x[:, i].copy())
