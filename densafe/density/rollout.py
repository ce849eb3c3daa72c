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
    """

    times: Array
    states: Array
    t_s: float
    record_every: int = 1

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

    Returns
    -------
    Rollout
        ``times`` of shape ``(R,)`` and ``states`` of shape ``(R, n, N)``, float64,
        ``R = n_steps // record_every + 1``.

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
    if step is None:
        if closed_loop is None or not callable(closed_loop):
            raise TypeError("`closed_loop` must be a callable f(x) when `step` is not given")
        if method not in _METHODS:
            raise ValueError(f"`method` must be one of {sorted(_METHODS)}, got {method!r}")
        integ = _METHODS[method]
        h = t_s / substeps

        def advance(x: Array) -> Array:
            for _ in range(substeps):
                x = integ(closed_loop, x, h)
            return x
    else:
        if not callable(step):
            raise TypeError("`step` must be callable step(x, t_s)")

        def advance(x: Array) -> Array:
            return np.asarray(step(x, t_s), dtype=float)

    _check_finite(x, 0.0, index_offset)
    R = n_steps // record_every + 1
    states = np.empty((R,) + x.shape)
    states[0] = x
    r = 1
    for j in range(1, n_steps + 1):
        x = advance(x)
        if x.shape != states.shape[1:]:
            raise ValueError(
                f"the simulator returned shape {x.shape}, expected {states.shape[1:]}"
            )
        _check_finite(x, j * t_s, index_offset)
        if j % record_every == 0:
            states[r] = x
            r += 1
    times = t_s * record_every * np.arange(R, dtype=float)
    return Rollout(times=times, states=states, t_s=float(t_s), record_every=record_every)


def _check_finite(x: Array, t: float, offset: int) -> None:
    # one reduction per step; the slow search runs only on failure
    if not np.isfinite(x.sum()):
        bad = np.flatnonzero(~np.all(np.isfinite(x), axis=0))
        if bad.size:
            i = int(bad[0])
            raise RolloutError(i + offset, t, x[:, i].copy())
