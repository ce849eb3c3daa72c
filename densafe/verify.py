"""Closed-loop Monte Carlo safety check of Segway controllers (Sec. V).

Initial states are drawn from ``phi_+``; each run is integrated with fixed-step RK4
(``dt <= 1 ms``) over the scenario's horizon, and the danger set of eq. (27) is judged on
the continuous state after *every* step (and at ``t = 0``), without the grid margin.

Two controllers have a compiled hot loop (numba, parallel over runs): a 4-D
:class:`~densafe.policy.GridPolicy` (multilinear, clamped, as ``Grid.interpolate``) and the
:class:`~densafe.systems.segway.LegacyController`. Any other callable ``u(x)`` (state-first,
``(4, N) -> (1, N)``) is simulated with :func:`densafe.density.rollout.rollout` in time
windows. Only per-run summaries are kept, so memory is ``O(samples)``.

The applied input is clipped to the scenario's box ``[u_lo, u_hi]`` (actuator limits)
unless ``clip_input=False``.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field
from typing import Any

import numba
import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import stats

from densafe.policy import GridPolicy
from densafe.scenario import SegwayScenario
from densafe.systems.segway import LegacyController, _rhs_point, obstacle_signed_distance

__all__ = ["ControllerReport", "VerificationReport", "verify", "clopper_pearson", "simulate"]

Array = NDArray[np.float64]
PERCENTILES = (0.1, 1.0, 5.0, 25.0, 50.0, 75.0, 95.0)
REACH_TOL = 0.1  # m, "ending within 0.1 m of s_des"

# per-run summary columns
_DMIN, _THMAX, _COST, _S, _V, _TH, _THD, _TUNSAFE, _OBS, _TILT, _BAD, _START = range(12)
_NCOL = 12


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
        raise ValueError(f"`n` must be a positive integer, got {n!r}")
    if not (isinstance(k, int | np.integer) and 0 <= k <= n):
        raise ValueError(f"`k` must be an integer in [0, n], got {k!r}")
    if not 0 < confidence < 1:
        raise ValueError(f"`confidence` must be in (0, 1), got {confidence!r}")
    a = (1 - confidence) / 2 if two_sided else 1 - confidence
    lo = 0.0 if k == 0 else float(stats.beta.ppf(a, k, n - k + 1))
    hi = 1.0 if k == n else float(stats.beta.ppf(1 - a, k + 1, n - k))
    return lo, hi


@dataclass(frozen=True)
class ControllerReport:
    """Monte Carlo statistics of one controller.

    Attributes
    ----------
    n_runs, n_unsafe : int
        Runs, and runs that entered ``X_d`` (tip in the obstacle or ``|theta| > theta_max``).
    frac_unsafe, unsafe_upper95 : float
        ``n_unsafe / n_runs`` and its one-sided 95% Clopper-Pearson upper bound.
    n_obstacle, n_tilt : int
        Runs whose tip entered the obstacle; runs that exceeded ``theta_max``.
    n_start_unsafe : int
        Runs already in ``X_d`` at ``t = 0`` (unsafe for every controller).
    n_diverged : int
        Runs whose state became non-finite (counted unsafe).
    mean_cost, cost_sem : float
        Mean discounted cost ``int e^{-kappa t} ||u - u0(x)||^2 dt`` (eq. 26) over the horizon,
        and its standard error.
    closest_approach : float
        Smallest signed tip-obstacle distance over all runs and times (m, negative inside).
    closest_percentiles : dict
        Percentiles (keys ``"p0.1"``, ...) of the per-run smallest signed distance.
    frac_reached : float
        Runs ending within 0.1 m of ``s_des``.
    max_abs_theta : float
        Largest ``|theta|`` over all runs.
    final_error_percentiles : dict
        Percentiles of ``|s(T) - s_des|``.
    """

    name: str
    n_runs: int
    n_unsafe: int
    frac_unsafe: float
    unsafe_upper95: float
    n_obstacle: int
    n_tilt: int
    n_start_unsafe: int
    n_diverged: int
    mean_cost: float
    cost_sem: float
    closest_approach: float
    closest_percentiles: dict[str, float]
    frac_reached: float
    max_abs_theta: float
    final_error_percentiles: dict[str, float]
    wall_s: float

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True)
class VerificationReport:
    """Result of :func:`verify`: one :class:`ControllerReport` per controller.

    Attributes
    ----------
    controllers : dict of str to ControllerReport
    samples, seed : int
    dt, horizon, kappa : float
    model : str
    clip_input : bool
    """

    controllers: dict[str, ControllerReport]
    samples: int
    seed: int
    dt: float
    horizon: float
    kappa: float
    model: str
    clip_input: bool
    scenario: dict[str, Any] = field(default_factory=dict)

    def __getitem__(self, name: str) -> ControllerReport:
        return self.controllers[name]

    def to_dict(self) -> dict[str, Any]:
        """JSON-able nested dict."""
        return {
            "samples": self.samples, "seed": self.seed, "dt": self.dt, "horizon": self.horizon,
            "kappa": self.kappa, "model": self.model, "clip_input": self.clip_input,
            "scenario": self.scenario,
            "controllers": {k: v.to_dict() for k, v in self.controllers.items()},
        }


# ---------------------------------------------------------------------- compiled loop
@numba.njit(cache=True, inline="always")
def _interp1(table, s, v, th, thd, lo, dx, shape, strides):  # type: ignore[no-untyped-def]
    # multilinear interpolation of a 4-D table at one point, clamped (as Grid.interpolate)
    x = (s, v, th, thd)
    base = 0
    f0 = 0.0
    f1 = 0.0
    f2 = 0.0
    f3 = 0.0
    for k in range(4):
        t = (x[k] - lo[k]) / dx[k]
        if t < 0.0:
            t = 0.0
        top = shape[k] - 1
        if t >= top:
            t = float(top)
        i = int(t)
        if i >= top:
            i = top - 1
        fr = t - i
        if k == 0:
            f0 = fr
        elif k == 1:
            f1 = fr
        elif k == 2:
            f2 = fr
        else:
            f3 = fr
        base += i * strides[k]
    # lerp along axis 3, then 2, 1, 0 (15 lerps)
    s0, s1, s2, s3 = strides[0], strides[1], strides[2], strides[3]
    acc0 = 0.0
    for a0 in range(2):
        acc1 = 0.0
        for a1 in range(2):
            acc2 = 0.0
            for a2 in range(2):
                o = base + a0 * s0 + a1 * s1 + a2 * s2
                val = table[o] + f3 * (table[o + s3] - table[o])
                acc2 = val if a2 == 0 else acc2 + f2 * (val - acc2)
            acc1 = acc2 if a1 == 0 else acc1 + f1 * (acc2 - acc1)
        acc0 = acc1 if a0 == 0 else acc0 + f0 * (acc1 - acc0)
    out = acc0
    return out


@numba.njit(cache=True, inline="always")
def _legacy(s, v, th, thd, K, eta, s_des):  # type: ignore[no-untyped-def]
    e = s - s_des  # eq. (25)
    if e > eta:
        e = eta
    elif e < -eta:
        e = -eta
    return K[0] * e + K[1] * v + K[2] * th + K[3] * thd


@numba.njit(cache=True, inline="always")
def _control(s, v, th, thd, use_grid, table, lo, dx, shape, strides, K, eta, s_des,  # type: ignore[no-untyped-def]
             clip, u_lo, u_hi):
    if use_grid:
        u = _interp1(table, s, v, th, thd, lo, dx, shape, strides)
    else:
        u = _legacy(s, v, th, thd, K, eta, s_des)
    if clip:
        if u < u_lo:
            u = u_lo
        elif u > u_hi:
            u = u_hi
    return u


@numba.njit(cache=True, inline="always")
def _tip_distance(s, th, L, th0, r, cx, cy, R):  # type: ignore[no-untyped-def]
    zx = s + L * np.sin(th + th0) + r * np.cos(th)  # eq. (27)
    zy = r + L * np.cos(th + th0) - r * np.sin(th)
    return math.hypot(zx - cx, zy - cy) - R


@numba.njit(cache=True, parallel=True)
def _verify_kernel(x0, dt, n_steps, pr, lag, use_grid, table, lo, dx, shape, strides,  # type: ignore[no-untyped-def]
                   K, eta, s_des, clip, u_lo, u_hi, geom, theta_max, kappa, out):
    M, m, l, r, J_e, g = pr[0], pr[1], pr[2], pr[3], pr[4], pr[5]
    L, th0, cx, cy, R = geom[0], geom[1], geom[2], geom[3], geom[4]
    h = dt
    decay = math.exp(-kappa * dt)
    for i in numba.prange(x0.shape[1]):
        s, v, th, thd = x0[0, i], x0[1, i], x0[2, i], x0[3, i]
        dmin = _tip_distance(s, th, L, th0, r, cx, cy, R)
        thmax = abs(th)
        obs = dmin < 0.0
        tilt = thmax > theta_max
        start = obs or tilt
        t_unsafe = 0.0 if start else -1.0
        bad = False
        cost = 0.0
        w = 1.0
        for k in range(n_steps):
            u1 = _control(s, v, th, thd, use_grid, table, lo, dx, shape, strides, K, eta,
                          s_des, clip, u_lo, u_hi)
            # running cost of eq. (26), left Riemann sum, e^{-kappa t} weight
            du = u1 - _legacy(s, v, th, thd, K, eta, s_des)
            cost += w * du * du * h
            w *= decay
            a0, a1, a2, a3 = _rhs_point(s, v, th, thd, u1, M, m, l, r, J_e, g, lag)
            hh = 0.5 * h
            s2, v2, t2, w2 = s + hh * a0, v + hh * a1, th + hh * a2, thd + hh * a3
            u2 = _control(s2, v2, t2, w2, use_grid, table, lo, dx, shape, strides, K, eta,
                          s_des, clip, u_lo, u_hi)
            b0, b1, b2, b3 = _rhs_point(s2, v2, t2, w2, u2, M, m, l, r, J_e, g, lag)
            s3, v3, t3, w3 = s + hh * b0, v + hh * b1, th + hh * b2, thd + hh * b3
            u3 = _control(s3, v3, t3, w3, use_grid, table, lo, dx, shape, strides, K, eta,
                          s_des, clip, u_lo, u_hi)
            c0, c1, c2, c3 = _rhs_point(s3, v3, t3, w3, u3, M, m, l, r, J_e, g, lag)
            s4, v4, t4, w4 = s + h * c0, v + h * c1, th + h * c2, thd + h * c3
            u4 = _control(s4, v4, t4, w4, use_grid, table, lo, dx, shape, strides, K, eta,
                          s_des, clip, u_lo, u_hi)
            d0, d1, d2, d3 = _rhs_point(s4, v4, t4, w4, u4, M, m, l, r, J_e, g, lag)
            s += h / 6.0 * (a0 + 2.0 * (b0 + c0) + d0)
            v += h / 6.0 * (a1 + 2.0 * (b1 + c1) + d1)
            th += h / 6.0 * (a2 + 2.0 * (b2 + c2) + d2)
            thd += h / 6.0 * (a3 + 2.0 * (b3 + c3) + d3)
            if not (math.isfinite(s) and math.isfinite(v) and math.isfinite(th)
                    and math.isfinite(thd)):
                bad = True
                if t_unsafe < 0.0:
                    t_unsafe = (k + 1) * h
                break
            d = _tip_distance(s, th, L, th0, r, cx, cy, R)
            if d < dmin:
                dmin = d
            a = abs(th)
            if a > thmax:
                thmax = a
            if d < 0.0:
                obs = True
            if a > theta_max:
                tilt = True
            if (d < 0.0 or a > theta_max) and t_unsafe < 0.0:
                t_unsafe = (k + 1) * h
        out[i, 0] = dmin
        out[i, 1] = thmax
        out[i, 2] = cost
        out[i, 3] = s
        out[i, 4] = v
        out[i, 5] = th
        out[i, 6] = thd
        out[i, 7] = t_unsafe
        out[i, 8] = 1.0 if obs else 0.0
        out[i, 9] = 1.0 if tilt else 0.0
        out[i, 10] = 1.0 if bad else 0.0
        out[i, 11] = 1.0 if start else 0.0


# ---------------------------------------------------------------------- drivers
def _check_dt_horizon(dt: float, horizon: float) -> int:
    if not (np.isfinite(dt) and 0 < dt <= 1e-3):
        raise ValueError(f"`dt` must be in (0, 1e-3] s, got {dt!r}")
    if not (np.isfinite(horizon) and horizon > 0):
        raise ValueError(f"`horizon` must be positive, got {horizon!r}")
    return int(round(horizon / dt))


def _compiled(
    scenario: SegwayScenario, controller: Any, x0: Array, dt: float, n_steps: int, clip: bool
) -> Array:
    leg = scenario.legacy_controller()
    lag = scenario.model.model == "lagrangian"
    d = scenario.danger
    geom = np.array([d.L, d.theta0, *d.obstacle_center, d.obstacle_radius])
    if isinstance(controller, GridPolicy):
        gr = controller.grid
        table = np.ascontiguousarray(controller.table[0].reshape(-1))
        lo, dx = np.asarray(gr.lo, float), np.asarray(gr.spacing, float)
        shape = np.asarray(gr.shape, dtype=np.int64)
        strides = np.asarray(gr.strides, dtype=np.int64)
        use_grid = True
    else:
        table = np.zeros(1)
        lo = dx = np.ones(4)
        shape = strides = np.ones(4, dtype=np.int64)
        use_grid = False
    K = controller.K if isinstance(controller, LegacyController) else leg.K
    eta = controller.eta if isinstance(controller, LegacyController) else leg.eta
    s_ref = controller.s_des if isinstance(controller, LegacyController) else leg.s_des
    if not use_grid and (
        not np.array_equal(K, leg.K) or eta != leg.eta or s_ref != leg.s_des
    ):
        raise ValueError("`policy`: a LegacyController must be the scenario's own u0")
    out = np.empty((x0.shape[1], _NCOL))
    _verify_kernel(
        np.ascontiguousarray(x0), dt, n_steps, scenario.params.as_array(), lag, use_grid,
        table, lo, dx, shape, strides, np.asarray(leg.K, float), leg.eta, leg.s_des, clip,
        scenario.input.u_lo, scenario.input.u_hi, geom, d.theta_max,
        scenario.synthesis.kappa, out,
    )
    return out


def _generic(
    scenario: SegwayScenario,
    controller: Callable[[Array], Array],
    x0: Array,
    dt: float,
    n_steps: int,
    clip: bool,
    window: int = 250,
) -> Array:
    from densafe.density.rollout import RolloutError, closed_loop, rollout

    u_lo, u_hi = scenario.input.u_lo, scenario.input.u_hi
    leg = scenario.legacy_controller()
    kappa = scenario.synthesis.kappa
    tmax = scenario.danger.theta_max

    def pol(x: Array) -> Array:
        u = np.asarray(controller(x), dtype=float).reshape((1,) + x.shape[1:])
        return np.clip(u, u_lo, u_hi) if clip else u

    f = closed_loop(scenario.dynamics(), pol)
    N = x0.shape[1]
    out = np.zeros((N, _NCOL))
    out[:, _DMIN] = obstacle_signed_distance(x0, scenario.obstacle, scenario.params)
    out[:, _THMAX] = np.abs(x0[2])
    out[:, _START] = (out[:, _DMIN] < 0) | (out[:, _THMAX] > tmax)
    out[:, _TUNSAFE] = np.where(out[:, _START] > 0, 0.0, -1.0)
    x = x0.copy()
    k = 0
    while k < n_steps:
        W = min(window, n_steps - k)
        try:
            ro = rollout(f, x, t_s=dt, n_steps=W)
        except RolloutError as err:  # pragma: no cover - the compiled path handles divergence
            raise ValueError(f"`policy`: the closed loop diverged: {err}") from err
        X = ro.states  # (W+1, 4, N); index j is time (k + j) dt
        Xs = np.moveaxis(X[:-1], 0, 1)  # (4, W, N) step starts
        du = pol(Xs)[0] - leg(Xs)[0]
        wts = np.exp(-kappa * dt * (k + np.arange(W)))[:, None]
        out[:, _COST] += (wts * du**2).sum(axis=0) * dt
        Xn = np.moveaxis(X[1:], 0, 1)  # (4, W, N) step ends
        d = obstacle_signed_distance(Xn, scenario.obstacle, scenario.params)
        a = np.abs(Xn[2])
        out[:, _DMIN] = np.minimum(out[:, _DMIN], d.min(axis=0))
        out[:, _THMAX] = np.maximum(out[:, _THMAX], a.max(axis=0))
        o, t = (d < 0).any(axis=0), (a > tmax).any(axis=0)
        out[:, _OBS] = np.maximum(out[:, _OBS], o)
        out[:, _TILT] = np.maximum(out[:, _TILT], t)
        hit = (d < 0) | (a > tmax)
        first = np.argmax(hit, axis=0)
        new = hit.any(axis=0) & (out[:, _TUNSAFE] < 0)
        out[new, _TUNSAFE] = (k + first[new] + 1) * dt
        x = X[-1]
        k += W
    out[:, _OBS] = np.maximum(out[:, _OBS], out[:, _DMIN] < 0)
    out[:, [_S, _V, _TH, _THD]] = x.T
    return out


def simulate(
    scenario: SegwayScenario,
    policy: Callable[[Array], Array],
    x0: ArrayLike,
    *,
    dt: float = 1e-3,
    horizon: float | None = None,
    clip_input: bool = True,
    engine: str = "auto",
) -> Array:
    """Per-run summaries of the closed loop from given initial states.

    Parameters
    ----------
    scenario : SegwayScenario
    policy : callable
        ``u(x)``, ``(4, N) -> (1, N)``.
    x0 : array_like, shape (4, N)
    dt, horizon : float
        RK4 step (at most 1 ms) and horizon (s; the scenario's by default).
    clip_input : bool
        Clip the input to ``[u_lo, u_hi]``.
    engine : {"auto", "compiled", "rollout"}
        ``"compiled"`` needs a GridPolicy or the scenario's LegacyController.

    Returns
    -------
    ndarray, shape (N, 12)
        Columns: min signed distance, max |theta|, discounted cost, final s, v, theta,
        theta_dot, first unsafe time (-1 if none), entered obstacle, exceeded theta_max,
        diverged, unsafe at t = 0.
    """
    xa = np.asarray(x0, dtype=float)
    if xa.ndim != 2 or xa.shape[0] != 4:
        raise ValueError(f"`x0` must have shape (4, N), got {xa.shape}")
    if not callable(policy):
        raise TypeError("`policy` must be callable u(x)")
    T = scenario.horizon if horizon is None else float(horizon)
    n_steps = _check_dt_horizon(dt, T)
    fast = isinstance(policy, LegacyController) or (
        isinstance(policy, GridPolicy) and policy.grid.ndim == 4 and policy.n_inputs == 1
    )
    if engine not in ("auto", "compiled", "rollout"):
        raise ValueError(f"`engine` must be 'auto', 'compiled' or 'rollout', got {engine!r}")
    if engine == "compiled" and not fast:
        raise ValueError("`engine`='compiled' needs a 4-D GridPolicy or the LegacyController")
    if engine == "compiled" or (engine == "auto" and fast):
        return _compiled(scenario, policy, xa, dt, n_steps, clip_input)
    return _generic(scenario, policy, xa, dt, n_steps, clip_input)


def _pct(a: Array) -> dict[str, float]:
    return {f"p{p:g}": float(v) for p, v in zip(PERCENTILES, np.percentile(a, PERCENTILES),
                                                  strict=True)}


def _summarize(name: str, res: Array, s_des: float, wall: float) -> ControllerReport:
    n = res.shape[0]
    unsafe = (res[:, _OBS] > 0) | (res[:, _TILT] > 0) | (res[:, _BAD] > 0)
    k = int(unsafe.sum())
    err = np.abs(res[:, _S] - s_des)
    err = np.where(np.isfinite(err), err, np.inf)
    cost = res[:, _COST]
    return ControllerReport(
        name=name, n_runs=n, n_unsafe=k, frac_unsafe=k / n,
        unsafe_upper95=clopper_pearson(k, n)[1],
        n_obstacle=int((res[:, _OBS] > 0).sum()), n_tilt=int((res[:, _TILT] > 0).sum()),
        n_start_unsafe=int((res[:, _START] > 0).sum()), n_diverged=int((res[:, _BAD] > 0).sum()),
        mean_cost=float(cost.mean()),
        cost_sem=float(cost.std(ddof=1) / math.sqrt(n)) if n > 1 else 0.0,
        closest_approach=float(res[:, _DMIN].min()), closest_percentiles=_pct(res[:, _DMIN]),
        frac_reached=float((err <= REACH_TOL).mean()),
        max_abs_theta=float(res[:, _THMAX].max()),
        final_error_percentiles=_pct(np.where(np.isfinite(err), err, 1e300)),
        wall_s=wall,
    )


def verify(
    scenario: SegwayScenario,
    policy: Callable[[Array], Array] | Mapping[str, Callable[[Array], Array]],
    *,
    samples: int = 10_000,
    seed: int = 0,
    dt: float = 1e-3,
    horizon: float | None = None,
    chunk: int = 2_500,
    include_legacy: bool = True,
    clip_input: bool = True,
) -> VerificationReport:
    """Monte Carlo check of controllers from ``samples`` initial states drawn from ``phi_+``.

    Parameters
    ----------
    scenario : SegwayScenario
    policy : callable or mapping of str to callable
        Controller(s) ``u(x)``, state-first ``(4, N) -> (1, N)``; typically a
        :class:`~densafe.policy.GridPolicy` of ``u*``. A single callable is named ``"policy"``.
    samples : int
        Runs per controller (the same initial states for every controller).
    seed : int
        Seed of the initial-state draw.
    dt : float
        RK4 step (s), at most 1e-3.
    horizon : float, optional
        Seconds; ``scenario.synthesis.horizon`` by default.
    chunk : int
        Runs simulated at once (memory and the rollout engine's window).
    include_legacy : bool
        Also report the legacy controller ``u0`` (as ``"u0"``).
    clip_input : bool
        Clip the applied input to ``[u_lo, u_hi]``.

    Returns
    -------
    VerificationReport
    """
    if not isinstance(scenario, SegwayScenario):
        raise TypeError("`scenario` must be a SegwayScenario")
    if not (isinstance(samples, int | np.integer) and samples >= 1):
        raise ValueError(f"`samples` must be a positive integer, got {samples!r}")
    if not (isinstance(chunk, int | np.integer) and chunk >= 1):
        raise ValueError(f"`chunk` must be a positive integer, got {chunk!r}")
    T = scenario.horizon if horizon is None else float(horizon)
    _check_dt_horizon(dt, T)
    ctrls: dict[str, Callable[[Array], Array]]
    if isinstance(policy, Mapping):
        ctrls = dict(policy)
    elif callable(policy):
        ctrls = {"policy": policy}
    else:
        raise TypeError("`policy` must be callable or a mapping of names to callables")
    for nm, c in ctrls.items():
        if not callable(c):
            raise TypeError(f"`policy[{nm!r}]` must be callable")
    if include_legacy and "u0" not in ctrls:
        ctrls["u0"] = scenario.legacy_controller()
    x0 = scenario.supply().sample(int(samples), np.random.default_rng(seed))
    reports = {}
    for nm, c in ctrls.items():
        t0 = time.perf_counter()
        parts = [
            simulate(scenario, c, x0[:, a : a + chunk], dt=dt, horizon=T, clip_input=clip_input)
            for a in range(0, x0.shape[1], chunk)
        ]
        res = np.concatenate(parts, axis=0)
        reports[nm] = _summarize(nm, res, scenario.legacy.s_des, time.perf_counter() - t0)
    return VerificationReport(
        controllers=reports, samples=int(samples), seed=int(seed), dt=float(dt), horizon=T,
        kappa=scenario.synthesis.kappa, model=scenario.model.model, clip_input=clip_input,
        scenario=scenario.to_json_dict(),
    )
