"""Robustness of the closed loop: delay, sample-and-hold, noise, model error, disturbance.

``[verify.robustness]`` of a scenario lists perturbations; ``densafe verify`` simulates
every controller (``u*``, ``u0`` and the CBF-QP baseline of :mod:`densafe.baselines`) under
the nominal model and under each perturbation, on the same initial states, and reports
one row per controller and perturbation (:func:`compare`). ``densafe verify DIR --margin
delay|noise|PARAM`` bisects the largest perturbation at which a controller stays at 0
unsafe runs (:func:`margin`).

The engine (:func:`simulate_perturbed`) is a vectorized numpy RK4 of the plant

.. math::

    \\dot x = F_{plant}(x, u_{applied}) + w, \\qquad
    u_{applied}(t) = \\mathrm{clip}(u(\\hat x(t_k - \\tau)) + \\nu_k),

- ``delay`` ``tau`` (s), rounded to whole steps ``dt``;
- ``rate`` (Hz): the controller samples every ``round(1 / (rate dt))`` steps and holds;
- ``noise``: Gaussian sensor noise ``x_hat = x + sigma xi`` with ``sigma`` per state
  (``noise``) or a fraction of the grid box's widths (``noise_fraction``), drawn anew at
  every sample;
- ``input_noise``: Gaussian ``nu`` (std per input), drawn anew every step, added before
  the input box's clip;
- ``params``: named ``[system.params]`` keys scaled by ``1 +- fraction`` in the plant only
  (the controllers, the danger set and the cost keep the nominal parameters); the runs are
  split evenly over the ``2^k`` sign combinations of the ``k`` keys;
- ``disturbance``: an additive ``w`` on named states, bounded ``|w_i| <= bound_i``,
  constant per run at a random vertex ``+-bound`` of that box.

Without delay, hold and sensor noise the controller is evaluated at every RK4 stage, as in
:func:`densafe.verify.simulate` (the nominal row equals it); with any of them it is sampled
at the start of each step and held over the step.

"Input jumps" count the steps at which the commanded input (clipped, before input noise)
moves by more than :data:`JUMP_FRACTION` of the input box's width on some input: the
chattering of a controller.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from densafe.baselines import (
    CBFQP,
    DEFAULT_GAINS,
    DEFAULT_TUNING,
    TUNING_SEED_OFFSET,
    barrier_of,
    cbf_available,
    describe_gains,
    finite_positive,
    gain_grid,
    relative_degree,
)
from densafe.errors import InvalidInput, ScenarioError
from densafe.grid import Grid
from densafe.integrators import rk4_step
from densafe.problem import ControlAffine, SafeControlProblem
from densafe.verify import (
    RunJudge,
    RunSummary,
    _first_exit,
    clopper_pearson,
    exit_side,
    outside_grid,
    step_count,
    summarize_runs,
    wrap_periodic,
)

__all__ = ["ROBUSTNESS_KEYS", "Perturbation", "check_table", "check_against", "entries",
           "simulate_perturbed", "summarize", "compare", "margin", "MARGIN_KINDS",
           "state_keys", "JUMP_FRACTION"]

Array = NDArray[np.float64]
ROBUSTNESS_KEYS = ("samples", "seed", "delay", "rate", "noise", "noise_fraction",
                   "input_noise", "params", "disturbance", "cbf", "cbf_gains", "cbf_tuning")
LIST_KEYS = ("delay", "rate", "noise_fraction", "input_noise")
#: A step at which the commanded input moves by more than this share of the box's width.
JUMP_FRACTION = 0.1
#: Runs per robustness entry when ``samples`` is not given (at most ``verify.samples``).
DEFAULT_SAMPLES = 1000
MARGIN_KINDS = ("delay", "noise")  # and any numeric [system.params] key


# ---------------------------------------------------------------------- the table
def _fail(key: str, msg: str) -> ValueError:
    return ScenarioError(f"`verify.robustness.{key}` {msg}")


def _number(key: str, v: Any, *, positive: bool = True, allow_zero: bool = False) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise _fail(key, f"must be a finite number, got {v!r}")
    if positive and not (v > 0 or (allow_zero and v == 0)):
        raise _fail(key, f"must be {'non-negative' if allow_zero else 'positive'}, got {v!r}")
    return float(v)


def _numbers(key: str, v: Any, *, allow_zero: bool = False) -> list[float]:
    vals = v if isinstance(v, list | tuple) else [v]
    if not vals:
        raise _fail(key, "must be a number or a non-empty list of numbers")
    return [_number(key, x, allow_zero=allow_zero) for x in vals]


def check_table(t: Any) -> dict[str, Any] | None:
    """Validate the structure of ``[verify.robustness]`` (before the system is known).

    Returns the table normalized: lists for the keys of :data:`LIST_KEYS`, ``noise`` a
    list of per-state lists, ``params``/``disturbance`` tables of floats.

    Raises
    ------
    ValueError
        Naming ``verify.robustness.KEY``.
    """
    if t is None:
        return None
    if not isinstance(t, Mapping):
        raise InvalidInput(f"`[verify.robustness]` must be a table, got {t!r}")
    unknown = sorted(set(t) - set(ROBUSTNESS_KEYS))
    if unknown:
        raise InvalidInput(f"unknown key `verify.robustness.{unknown[0]}` in "
                         f"[verify.robustness] (allowed: {', '.join(ROBUSTNESS_KEYS)})")
    out: dict[str, Any] = {}
    for k in ("samples", "cbf_tuning"):
        if t.get(k) is not None:
            v = t[k]
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise _fail(k, f"must be a positive integer, got {v!r}")
            out[k] = int(v)
    if t.get("seed") is not None:
        v = t["seed"]
        if isinstance(v, bool) or not isinstance(v, int) or v < 0:
            raise _fail("seed", f"must be a non-negative integer, got {v!r}")
        out["seed"] = int(v)
    for k in LIST_KEYS:
        if t.get(k) is not None:
            out[k] = _numbers(k, t[k], allow_zero=k != "rate")
    if t.get("noise") is not None:
        v = t["noise"]
        if not isinstance(v, list | tuple) or not v:
            raise _fail("noise", f"must be a list of std per state (or a list of such lists),"
                        f" got {v!r}")
        rows = v if all(isinstance(r, list | tuple) for r in v) else [v]
        out["noise"] = [[_number("noise", x, allow_zero=True) for x in r] for r in rows]
    for k in ("params", "disturbance"):
        if t.get(k) is not None:
            v = t[k]
            if not isinstance(v, Mapping) or not v:
                raise _fail(k, f"must be a non-empty table of name = number, got {v!r}")
            out[k] = {str(name): _number(f"{k}.{name}", x) for name, x in v.items()}
            if k == "params":
                for name, x in out[k].items():
                    if not x < 1:
                        raise _fail(f"params.{name}", f"is a fraction: the plant's parameter "
                                    f"is scaled by 1 +- it, so it must be below 1, got {x!r}")
    if t.get("cbf") is not None:
        if not isinstance(t["cbf"], bool):
            raise _fail("cbf", f"must be true or false, got {t['cbf']!r}")
        out["cbf"] = t["cbf"]
    if t.get("cbf_gains") is not None:
        out["cbf_gains"] = _numbers("cbf_gains", t["cbf_gains"])
    return out


def state_keys(system: Any, n: int) -> tuple[str, ...]:
    """Names of the states in ``disturbance``: the module's ``STATE_KEYS`` when it has
    ``n`` of them, else ``x0 .. x{n-1}`` (these are accepted always)."""
    keys = tuple(system.state_keys)
    return keys if len(keys) == n else tuple(f"x{k}" for k in range(n))


def _state_index(system: Any, n: int, name: str) -> int:
    keys = state_keys(system, n)
    if name in keys:
        return keys.index(name)
    if name.startswith("x") and name[1:].isdigit() and int(name[1:]) < n:
        return int(name[1:])
    raise _fail(f"disturbance.{name}", f"names no state (states: {', '.join(keys)}, or "
                f"x0 .. x{n - 1})")


def _numeric_param(params: Any, name: str, key: str) -> float:
    names = [f.name for f in dataclasses.fields(params) if f.init]
    if name not in names:
        raise _fail(key, f"names no `[system.params]` key (keys: {', '.join(names)})")
    v = getattr(params, name)
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise _fail(key, f"must name a numeric parameter; `system.params.{name}` is {v!r}")
    return float(v)


def check_against(rob: Mapping[str, Any] | None, *, system: Any, params: Any, n: int, m: int,
                  dt: float) -> None:
    """The checks that need the system: lengths per state/input, names, rate below
    ``1 / verify.dt``, and plant parameters the system accepts at ``1 +- fraction``."""
    if not rob:
        return
    for row in rob.get("noise", []):
        if len(row) != n:
            raise _fail("noise", f"must have one std per state ({n}), got {row!r}")
    for r in rob.get("rate", []):
        if r * dt > 1.0 + 1e-12:
            raise _fail("rate", f"= {r:g} Hz is above 1 / `verify.dt` = {1 / dt:g} Hz")
    for name in rob.get("disturbance", {}):
        _state_index(system, n, name)
    for name, frac in rob.get("params", {}).items():
        base = _numeric_param(params, name, f"params.{name}")
        for s in (-1.0, 1.0):
            try:
                system.params({**_params_table(params), name: base * (1 + s * frac)})
            except ValueError as err:
                raise _fail(f"params.{name}", f"= {frac:g} gives a plant the system refuses "
                            f"({err})") from err
    del m


def _params_table(params: Any) -> dict[str, Any]:
    return {f.name: getattr(params, f.name) for f in dataclasses.fields(params) if f.init}


# ---------------------------------------------------------------------- perturbations
@dataclass(frozen=True)
class Perturbation:
    """One robustness entry, ready for :func:`simulate_perturbed`.

    Attributes
    ----------
    name : str
        Its row label, e.g. ``"delay 0.02 s"``.
    kind : str
        ``nominal``, ``delay``, ``rate``, ``noise``, ``noise_fraction``, ``input_noise``,
        ``params`` or ``disturbance``.
    value : Any
        What the scenario gave (JSON-able).
    delay_steps, hold_steps : int
    noise_std : ndarray (n,) or None
    input_std : ndarray (m,) or None
    params : dict of str to float
        ``[system.params]`` key to ``+-`` fraction (plant only).
    disturbance : ndarray (n,) or None
        Bound per state.
    """

    name: str
    kind: str = "nominal"
    value: Any = None
    delay_steps: int = 0
    hold_steps: int = 1
    noise_std: Array | None = None
    input_std: Array | None = None
    params: dict[str, float] = field(default_factory=dict)
    disturbance: Array | None = None

    @property
    def per_stage(self) -> bool:
        return self.delay_steps == 0 and self.hold_steps == 1 and self.noise_std is None

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "kind": self.kind, "value": self.value,
                "delay_steps": self.delay_steps, "hold_steps": self.hold_steps}


def make(kind: str, value: Any, *, n: int, m: int, dt: float, grid: Grid,
         system: Any = None) -> Perturbation:
    """The perturbation of ``kind`` (a key of ``[verify.robustness]``) at ``value``."""
    if kind == "nominal":
        return Perturbation("nominal")
    if kind == "delay":
        d = int(round(float(value) / dt))
        return Perturbation(f"delay {value:g} s", kind, float(value), delay_steps=d)
    if kind == "rate":
        hold = max(1, int(round(1.0 / (float(value) * dt))))
        return Perturbation(f"rate {value:g} Hz", kind, float(value), hold_steps=hold)
    if kind == "noise":
        std = np.asarray(value, dtype=float).reshape(n)
        return Perturbation("noise std " + ", ".join(f"{s:g}" for s in std), kind,
                            [float(s) for s in std], noise_std=std)
    if kind == "noise_fraction":
        std = float(value) * (np.asarray(grid.hi, float) - np.asarray(grid.lo, float))
        return Perturbation(f"noise {value:g} of the grid box", kind, float(value),
                            noise_std=std)
    if kind == "input_noise":
        std = np.broadcast_to(np.asarray(value, dtype=float), (m,)).copy()
        return Perturbation(f"input noise std {float(std[0]):g}", kind, float(std[0]),
                            input_std=std)
    if kind == "params":
        fr = {str(k): float(v) for k, v in dict(value).items()}
        return Perturbation("params " + ", ".join(f"{k} +-{100 * v:g}%" for k, v in fr.items()),
                            kind, fr, params=fr)
    if kind == "disturbance":
        w = np.zeros(n)
        for name, b in dict(value).items():
            w[_state_index(system, n, name)] = float(b)
        return Perturbation("disturbance " + ", ".join(f"|w_{k}| <= {v:g}"
                                                       for k, v in dict(value).items()),
                            kind, {str(k): float(v) for k, v in dict(value).items()},
                            disturbance=w)
    raise InvalidInput(f"unknown perturbation kind {kind!r}")


def entries(rob: Mapping[str, Any], *, n: int, m: int, dt: float, grid: Grid,
            system: Any = None) -> list[Perturbation]:
    """The nominal entry and one per value of ``[verify.robustness]`` (table order)."""
    out = [Perturbation("nominal")]
    for kind in ("delay", "rate", "noise", "noise_fraction", "input_noise"):
        for v in rob.get(kind, []):
            out.append(make(kind, v, n=n, m=m, dt=dt, grid=grid, system=system))
    for kind in ("params", "disturbance"):
        if rob.get(kind):
            out.append(make(kind, rob[kind], n=n, m=m, dt=dt, grid=grid, system=system))
    return out


# ---------------------------------------------------------------------- the engine
@dataclass(frozen=True)
class PerturbedRuns:
    """Per-run results under a perturbation: :class:`~densafe.verify.RunSummary` and the
    input jumps of each run."""

    runs: RunSummary
    jumps: Array
    stopped_early: bool = False


def _plants(sc: Any, pert: Perturbation, N: int
            ) -> tuple[list[Callable[..., Any]], NDArray[np.int64]]:
    """The plant dynamics per sign combination of ``pert.params`` and each run's plant."""
    nominal = sc.problem().dynamics
    if not pert.params:
        return [nominal], np.zeros(N, dtype=np.int64)
    names = list(pert.params)
    base = _params_table(sc.params)
    plants = []
    for signs in itertools.product((-1.0, 1.0), repeat=len(names)):
        tab = dict(base)
        for s, k in zip(signs, names, strict=True):
            tab[k] = float(base[k]) * (1.0 + s * pert.params[k])
        plants.append(sc.system.problem(sc.system.params(tab)).dynamics)
    which = np.arange(N, dtype=np.int64) % len(plants)
    return plants, which


class _Loop:
    """The perturbed closed loop of :func:`simulate_perturbed`: the controller's command,
    the plants (one per group of runs) with the disturbance, and the applied input."""

    def __init__(self, problem: SafeControlProblem, controller: Callable[[Array], Any],
                 plist: list[Callable[..., Any]], which: NDArray[np.int64],
                 w: Array | None, clip_input: bool) -> None:
        self.controller, self.plist, self.w, self.clip_input = controller, plist, w, clip_input
        self.m = problem.u_lo.size
        self.lo, self.hi = problem.u_lo[:, None], problem.u_hi[:, None]
        self.groups = [np.flatnonzero(which == g) for g in range(len(plist))]

    def command(self, xm: Array) -> Array:
        u = np.asarray(self.controller(xm), dtype=float).reshape(self.m, xm.shape[1])
        return np.clip(u, self.lo, self.hi) if self.clip_input else u

    def plant(self, xs: Array, u: Array) -> Array:
        if len(self.plist) == 1:
            out = np.asarray(self.plist[0](xs, u), dtype=float)
        else:
            out = np.empty_like(xs)
            for g, idx in enumerate(self.groups):
                if idx.size:
                    out[:, idx] = self.plist[g](xs[:, idx], u[:, idx])
        return out if self.w is None else out + self.w

    def applied(self, u: Array, nu: Array | None) -> Array:
        if nu is None:
            return u
        v = u + nu
        return np.clip(v, self.lo, self.hi) if self.clip_input else v

    def rk4(self, x: Array, u_app: Array, nu: Array | None, dt: float,
            per_stage: bool) -> Array:
        """One RK4 step; ``per_stage``: the controller is evaluated at every stage."""
        with np.errstate(all="ignore"):
            k1 = self.plant(x, u_app)
            if per_stage:
                def f(z: Array) -> Array:
                    return self.plant(z, self.applied(self.command(z), nu))
            else:
                def f(z: Array) -> Array:
                    return self.plant(z, u_app)
            xn: Array = rk4_step(f, x, dt, k1)
        return xn


class _Sampled:
    """The command a sampled, held and delayed controller applies at step ``k``."""

    def __init__(self, loop: _Loop, pert: Perturbation, rng: np.random.Generator,
                 grid: Grid | None) -> None:
        self.loop, self.pert, self.rng, self.grid = loop, pert, rng, grid
        self.buf: list[Array] = []
        self.held: Array | None = None

    def command(self, k: int, x: Array) -> Array:
        pert = self.pert
        if pert.per_stage:
            return self.loop.command(x)
        if k % pert.hold_steps == 0 or self.held is None:
            xm = x
            if pert.noise_std is not None:
                noise = pert.noise_std[:, None] * self.rng.standard_normal(x.shape)
                xm = wrap_periodic(x + noise, self.grid)
            self.held = self.loop.command(xm)
        buf = self.buf
        buf.append(self.held)
        ucmd = buf[0] if len(buf) <= pert.delay_steps else buf[-1 - pert.delay_steps]
        if len(buf) > pert.delay_steps + 1:
            del buf[0]
        return ucmd


class _Record:
    """What :func:`simulate_perturbed` records of the runs, step by step."""

    def __init__(self, x: Array, judge: RunJudge, grid: Grid | None) -> None:
        N = x.shape[1]
        self.judge, self.grid = judge, grid
        d, bad = judge.judge(x)
        self.clear = d.copy()
        self.start = bad.copy()
        self.t_un = np.where(bad, 0.0, -1.0)
        self.left = outside_grid(x, grid)
        self.side = exit_side(x, grid)
        self.t_left = np.where(self.side >= 0, 0.0, -1.0)
        self.div = np.zeros(N, dtype=bool)
        self.goal = judge.at_goal(x) if judge.goal_mode == "ever" else np.zeros(N, dtype=bool)

    def step(self, k: int, dt: float, x: Array, xn: Array) -> Array:
        """Record step ``k`` from ``x`` to ``xn``; returns the state the runs go on from (a
        diverged run stays at its last finite state, wrapped on periodic axes)."""
        fin = np.all(np.isfinite(xn), axis=0)
        newdead = ~fin & ~self.div
        t_un = self.t_un
        if newdead.any():
            self.div |= newdead
            t_un[newdead] = np.where(t_un[newdead] < 0, (k + 1) * dt, t_un[newdead])
        xn = np.where(fin[None], xn, x)
        xn = wrap_periodic(xn, self.grid)
        live = ~self.div
        d, bad = self.judge.judge(xn)
        self.clear = np.where(live, np.fmin(self.clear, d), self.clear)
        new = live & bad & (t_un < 0)
        t_un[new] = (k + 1) * dt
        self.left |= live & outside_grid(xn, self.grid)
        if self.grid is not None:
            run = np.flatnonzero(live)
            _first_exit(self.side, self.t_left, run, xn[:, run], self.grid, (k + 1) * dt)
        if self.judge.goal_mode == "ever":
            self.goal |= live & self.judge.at_goal(xn)
        return xn

    def any_unsafe(self) -> bool:
        return bool(np.any((self.t_un >= 0) | self.div))

    def summary(self, x: Array, cost: Array) -> RunSummary:
        goal = self.judge.at_goal(x) & ~self.div if self.judge.goal_mode == "final" \
            else self.goal
        return RunSummary(clearance=self.clear, unsafe=(self.t_un >= 0) | self.div,
                          start_unsafe=self.start, left_grid=self.left, diverged=self.div,
                          goal=goal, t_unsafe=self.t_un, cost=cost, final=x,
                          left_side=self.side, t_left=self.t_left)


def simulate_perturbed(
    problem: SafeControlProblem,
    controller: Callable[[Array], Any],
    x0: Array,
    pert: Perturbation,
    *,
    dt: float,
    horizon: float,
    judge: RunJudge,
    grid: Grid | None = None,
    plants: Sequence[Callable[..., Any]] | None = None,
    plant_of_run: NDArray[np.int64] | None = None,
    seed: int = 0,
    clip_input: bool = True,
    stop_at_unsafe: bool = False,
) -> PerturbedRuns:
    """Closed-loop RK4 runs from ``x0`` (n, N) under ``pert`` (see the module docstring).

    ``plants[plant_of_run[i]]`` is run ``i``'s plant (``problem.dynamics`` by default).
    With ``stop_at_unsafe`` the simulation ends at the first step at which some run is
    unsafe (for the bisection of :func:`margin`: only "any unsafe run" is needed).
    """
    n, N = x0.shape
    m = problem.u_lo.size
    n_steps = step_count(dt, horizon)
    width = np.maximum(problem.u_hi - problem.u_lo, 1e-300)[:, None]
    rng = np.random.default_rng(seed)
    plist = list(plants) if plants is not None else [problem.dynamics]
    which = (np.zeros(N, dtype=np.int64) if plant_of_run is None
             else np.asarray(plant_of_run, dtype=np.int64))
    w = None
    if pert.disturbance is not None:
        w = pert.disturbance[:, None] * rng.choice([-1.0, 1.0], size=(n, N))
    loop = _Loop(problem, controller, plist, which, w, clip_input)
    sampled = _Sampled(loop, pert, rng, grid)
    x = wrap_periodic(np.array(x0, dtype=float), grid)
    rec = _Record(x, judge, grid)
    cost = np.zeros(N)
    jumps = np.zeros(N)
    decay = math.exp(-problem.kappa * dt)
    wt = 1.0
    prev: Array | None = None
    stopped = False
    for k in range(n_steps):
        nu = None if pert.input_std is None else pert.input_std[:, None] * \
            rng.standard_normal((m, N))
        ucmd = sampled.command(k, x)
        if prev is not None:
            with np.errstate(invalid="ignore"):
                jumps += np.any(np.abs(ucmd - prev) > JUMP_FRACTION * width, axis=0)
        prev = ucmd
        u_app = loop.applied(ucmd, nu)
        cost += wt * np.asarray(problem.cost(x, u_app), dtype=float).reshape(N) * dt
        wt *= decay
        x = rec.step(k, dt, x, loop.rk4(x, u_app, nu, dt, pert.per_stage))
        if stop_at_unsafe and rec.any_unsafe():
            stopped = True
            break
    return PerturbedRuns(rec.summary(x, cost), jumps, stopped)


def summarize(name: str, pr: PerturbedRuns, *, has_distance: bool, has_goal: bool,
              wall: float) -> dict[str, Any]:
    """A row: :class:`~densafe.verify.ControllerReport`'s keys and ``input_jumps_per_run``."""
    row = summarize_runs(name, pr.runs, has_distance, has_goal, "robustness", wall).to_dict()
    row["input_jumps_per_run"] = float(pr.jumps.mean())
    return row


# ---------------------------------------------------------------------- drivers
@dataclass(frozen=True)
class Setup:
    """What every simulation of a scenario shares."""

    sc: Any
    problem: SafeControlProblem
    grid: Grid
    judge: RunJudge
    has_distance: bool
    has_goal: bool
    dt: float
    horizon: float
    clip_input: bool

    @classmethod
    def of(cls, sc: Any) -> Setup:
        dist = sc.system.distance(sc.params)
        goal = sc.system.goal(sc.params)
        judge = RunJudge(sc.system.danger(sc.params), dist, goal, sc.system.goal_mode)
        return cls(sc, sc.problem(), sc.grid(), judge, dist is not None, goal is not None,
                   float(sc.verify.dt), float(sc.verify.horizon), bool(sc.verify.clip_input))

    def run(self, controller: Callable[[Array], Any], x0: Array, pert: Perturbation, *,
            seed: int, stop_at_unsafe: bool = False) -> PerturbedRuns:
        plants, which = _plants(self.sc, pert, x0.shape[1])
        return simulate_perturbed(self.problem, controller, x0, pert, dt=self.dt,
                                  horizon=self.horizon, judge=self.judge, grid=self.grid,
                                  plants=plants, plant_of_run=which, seed=seed,
                                  clip_input=self.clip_input, stop_at_unsafe=stop_at_unsafe)


def robustness_samples(sc: Any, samples: int | None = None,
                       cap: int | None = None) -> tuple[int, int]:
    """(runs per entry, seed) of the comparison: ``samples``, else the table's ``samples``,
    else ``min(cap or verify.samples, DEFAULT_SAMPLES)`` (``cap``: the runs of this
    verification, ``densafe verify --samples``)."""
    rob = sc.verify.robustness or {}
    n = samples if samples is not None else rob.get(
        "samples", min(int(sc.verify.samples if cap is None else cap), DEFAULT_SAMPLES))
    seed = rob.get("seed", int(sc.verify.seed))
    return int(n), int(seed)


def compare(sc: Any, controllers: Mapping[str, Callable[[Array], Any]], *,
            samples: int | None = None, seed: int | None = None,
            progress: bool = False) -> dict[str, Any]:
    """Every controller under the nominal model and every ``[verify.robustness]`` entry.

    Returns
    -------
    dict
        ``samples``, ``seed``, ``dt``, ``horizon``, ``jump_fraction`` and ``entries``: a
        list of ``{"name", "kind", "value", "delay_steps", "hold_steps", "controllers":
        {name: row}}`` with the rows of :func:`summarize`.
    """
    su = Setup.of(sc)
    n_runs, sd = robustness_samples(sc, samples)
    if seed is not None:
        sd = int(seed)
    x0 = su.problem.supply.sample(n_runs, np.random.default_rng(sd))
    n, m = x0.shape[0], su.problem.u_lo.size
    ents = entries(sc.verify.robustness or {}, n=n, m=m, dt=su.dt, grid=su.grid,
                   system=sc.system)
    out = []
    for e_i, pert in enumerate(ents):
        rows = {}
        for name, c in controllers.items():
            t0 = time.perf_counter()
            pr = su.run(c, x0, pert, seed=sd + 1000 * (e_i + 1))
            rows[name] = summarize(name, pr, has_distance=su.has_distance,
                                   has_goal=su.has_goal, wall=time.perf_counter() - t0)
            if progress:
                print(f"  robustness: {pert.name}: {name} unsafe {rows[name]['n_unsafe']}/"
                      f"{n_runs} ({rows[name]['wall_s']:.1f} s)", flush=True)
        out.append(pert.to_dict() | {"controllers": rows})
    return {"samples": n_runs, "seed": sd, "dt": su.dt, "horizon": su.horizon,
            "jump_fraction": JUMP_FRACTION, "entries": out}


def _margin_setup(sc: Any, kind: str) -> tuple[str, float, float, bool, str]:
    """(perturbation kind, first value, largest value, integer steps, unit)."""
    if kind == "delay":
        return "delay", 0.01, 1.0, True, "s"
    if kind == "noise":
        return "noise_fraction", 1e-3, 0.2, False, "of the grid box"
    names = [f.name for f in dataclasses.fields(sc.params) if f.init]
    if kind not in names:
        raise InvalidInput(f"`--margin` must be delay, noise or a `[system.params]` key "
                         f"({', '.join(names)}), got {kind!r}")
    v = getattr(sc.params, kind)
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise InvalidInput(f"`--margin {kind}`: `system.params.{kind}` is not a number "
                         f"({v!r})")
    return "params", 0.05, 0.95, False, "fraction"


def margin(sc: Any, controllers: Mapping[str, Callable[[Array], Any]], kind: str, *,
           samples: int | None = None, seed: int | None = None, rel_tol: float = 0.05,
           progress: bool = False) -> dict[str, Any]:
    """Per controller, the largest perturbation at which all ``samples`` runs stay safe.

    ``kind`` is ``delay`` (s, in whole steps ``dt``), ``noise`` (sensor noise std as a
    fraction of the grid box's widths) or a numeric ``[system.params]`` key (the plant's
    parameter scaled by ``1 +- fraction``). From a first value the perturbation doubles
    until some run is unsafe (or it reaches its largest value), then bisection narrows the
    bracket to one step (delay) or ``rel_tol``. The same initial states and noise draws
    serve every value.

    Returns
    -------
    dict
        ``kind``, ``unit``, ``samples``, ``seed``, ``controllers``: ``{name: {"margin",
        "bounded" (False: safe up to the largest value tried), "first_unsafe",
        "n_unsafe_at_first_unsafe" (a lower bound: the runs stop at the first unsafe
        step), "unsafe_upper95" (Clopper-Pearson, 0 of ``samples``, at the margin),
        "nominal_unsafe", "evaluations"}}``.
    """
    pkind, first, largest, integer, unit = _margin_setup(sc, kind)
    su = Setup.of(sc)
    n_runs, sd = robustness_samples(sc, samples)
    if seed is not None:
        sd = int(seed)
    x0 = su.problem.supply.sample(n_runs, np.random.default_rng(sd))
    n, m = x0.shape[0], su.problem.u_lo.size

    def pert_at(v: float) -> Perturbation:
        val: Any = {kind: v} if pkind == "params" else v
        return make(pkind, val, n=n, m=m, dt=su.dt, grid=su.grid, system=sc.system)

    def to_value(t: float) -> float:
        return t * su.dt if integer else t

    result: dict[str, Any] = {}
    for name, c in controllers.items():
        t0 = time.perf_counter()
        evals: list[dict[str, Any]] = []

        def unsafe_at(t: float, c: Callable[[Array], Any] = c,
                      evals: list[dict[str, Any]] = evals, name: str = name) -> int:
            if t == 0:
                pert = Perturbation("nominal")
            else:
                pert = pert_at(to_value(t))
            pr = su.run(c, x0, pert, seed=sd + 7, stop_at_unsafe=t > 0)
            k = int(pr.runs.unsafe.sum())
            evals.append({"value": to_value(t), "n_unsafe": k,
                          "stopped_early": pr.stopped_early})
            if progress:
                print(f"  margin {kind}: {name} at {to_value(t):g}: "
                      f"{'unsafe' if k else 'safe'} ({k})", flush=True)
            return k

        k0 = unsafe_at(0)
        if k0:
            result[name] = {"margin": 0.0, "bounded": True, "first_unsafe": 0.0,
                            "n_unsafe_at_first_unsafe": k0, "unsafe_upper95": None,
                            "nominal_unsafe": k0, "evaluations": evals,
                            "wall_s": time.perf_counter() - t0}
            continue
        good = 0.0
        t = float(max(1, round(first / su.dt))) if integer else first
        top = float(round(largest / su.dt)) if integer else largest
        bad: float | None = None
        k_bad = 0
        while True:
            k = unsafe_at(t)
            if k:
                bad, k_bad = t, k
                break
            good = t
            if t >= top:
                break
            t = min(2 * t, top)
        if bad is not None:
            while True:
                if integer:
                    if bad - good <= 1:
                        break
                    mid = float((good + bad) // 2)
                else:
                    if bad - good <= rel_tol * max(good, first):
                        break
                    mid = 0.5 * (good + bad)
                k = unsafe_at(mid)
                if k:
                    bad, k_bad = mid, k
                else:
                    good = mid
        result[name] = {
            "margin": to_value(good), "bounded": bad is not None,
            "first_unsafe": None if bad is None else to_value(bad),
            "n_unsafe_at_first_unsafe": k_bad if bad is not None else None,
            "unsafe_upper95": clopper_pearson(0, n_runs)[1], "nominal_unsafe": 0,
            "evaluations": evals, "wall_s": time.perf_counter() - t0,
        }
    return {"kind": kind, "perturbation": pkind, "unit": unit, "samples": n_runs,
            "seed": sd, "dt": su.dt, "horizon": su.horizon, "controllers": result}


# ---------------------------------------------------------------------- densafe verify
def _fmt(v: Any, spec: str) -> str:
    return "n/a" if v is None else format(v, spec)


def tune_cbf(sc: Any, *, gains: Sequence[float] | None = None, n_tuning: int | None = None,
             seed: int | None = None, exclude: Array | None = None
             ) -> tuple[CBFQP, dict[str, Any]]:
    """The CBF-QP of a scenario, its class-K gains chosen on a tuning set of states.

    The tuning states are a draw of ``phi_+`` of their own (seed ``verify.seed +``
    :data:`TUNING_SEED_OFFSET`), none of them among ``exclude`` (the verification's states,
    checked). Every candidate of :func:`gain_grid` runs from every tuning state under the
    nominal model; the choice is the candidate with no unsafe run and the lowest mean
    cost (ties: the higher goal fraction); without a safe candidate, the fewest unsafe runs.

    Returns
    -------
    (CBFQP, dict)
        The filter with the chosen gains, and the report: ``barrier``, ``degree``,
        ``gain_grid``, ``chosen``, ``chosen_safe``, ``tuning_samples``, ``tuning_seed``,
        ``candidates`` (per candidate: gains, n_unsafe, mean_cost, goal_fraction).
    """
    why = cbf_available(sc)
    if why is not None:
        raise InvalidInput(f"no CBF-QP for system {sc.system.name!r}: {why}")
    su = Setup.of(sc)
    prob = su.problem
    assert isinstance(prob.dynamics, ControlAffine)
    rob = sc.verify.robustness or {}
    gl = finite_positive(gains if gains is not None else rob.get("cbf_gains", DEFAULT_GAINS),
                         "verify.robustness.cbf_gains")
    nt = int(n_tuning if n_tuning is not None else rob.get("cbf_tuning", DEFAULT_TUNING))
    sd = int(sc.verify.seed if seed is None else seed) + TUNING_SEED_OFFSET
    xt = prob.supply.sample(nt, np.random.default_rng(sd))
    if exclude is not None and exclude.size:
        same = (xt.T[:, None, :] == np.asarray(exclude).T[None, :, :]).all(axis=2)
        if same.any():
            raise InvalidInput("the CBF tuning states overlap the verification states; "
                             "choose another `verify.seed`")
    h, deg, source = barrier_of(sc)
    scale = np.asarray(su.grid.hi, float) - np.asarray(su.grid.lo, float)
    if deg is None:
        deg = relative_degree(h, prob.dynamics, xt, scale)
    cands = gain_grid(deg, gl)
    K = len(cands)
    G = np.repeat(np.asarray(cands, dtype=float).T, nt, axis=1)  # (deg, K * nt)
    X = np.tile(xt, (1, K))
    cost = prob.cost
    nominal = sc.nominal()
    filt = CBFQP(prob.dynamics, h, deg, nominal, G, prob.u_lo, prob.u_hi, scale,
                 getattr(cost, "R", None))
    pr = su.run(filt, X, Perturbation("nominal"), seed=sd)
    r = pr.runs
    rows: list[dict[str, Any]] = []
    for c in range(K):
        s = slice(c * nt, (c + 1) * nt)
        rows.append({"gains": list(cands[c]), "n_unsafe": int(r.unsafe[s].sum()),
                     "mean_cost": float(r.cost[s].mean()),
                     "goal_fraction": float(r.goal[s].mean()) if su.has_goal else None})

    def key(row: dict[str, Any]) -> tuple[float, float, float]:
        return (row["n_unsafe"], row["mean_cost"], -(row["goal_fraction"] or 0.0))

    best = min(rows, key=key)
    chosen: tuple[float, ...] = tuple(float(v) for v in list(best["gains"]))
    out = CBFQP(prob.dynamics, h, deg, nominal, chosen, prob.u_lo, prob.u_hi, scale,
                getattr(cost, "R", None))
    info = {"barrier": source, "degree": deg, "gain_grid": list(gl),
            "chosen": list(chosen), "chosen_text": describe_gains(chosen),
            "chosen_safe": best["n_unsafe"] == 0, "tuning_samples": nt, "tuning_seed": sd,
            "criterion": "no unsafe tuning run, then the lowest mean cost, then the highest "
                         "goal fraction", "candidates": rows}
    return out, info


def controllers_for(sc: Any, policy: Callable[[Array], Any], *, exclude: Array | None,
                    progress: bool = False) -> tuple[dict[str, Callable[[Array], Any]],
                                                     dict[str, Any]]:
    """``u*``, ``u0`` and (when the system allows one and ``cbf`` is not false) the tuned
    CBF-QP, with the CBF's report (or why there is none)."""
    ctrls: dict[str, Callable[[Array], Any]] = {"u*": policy, "u0": sc.nominal()}
    rob = sc.verify.robustness or {}
    why = "`verify.robustness.cbf` = false" if rob.get("cbf") is False else cbf_available(sc)
    if why is not None:
        return ctrls, {"available": False, "reason": why}
    t0 = time.perf_counter()
    cbf, info = tune_cbf(sc, exclude=exclude)
    ctrls["CBF-QP"] = cbf
    info = {"available": True} | info | {"wall_s": time.perf_counter() - t0}
    if progress:
        print(f"  CBF-QP: {cbf_line(info)}", flush=True)
    return ctrls, info


def cbf_line(info: Mapping[str, Any]) -> str:
    if not info.get("available"):
        return f"no CBF-QP baseline: {info.get('reason')}"
    grid = ", ".join(f"{g:g}" for g in info["gain_grid"])
    pairs = "" if info["degree"] == 1 else " (pairs gamma_1 <= gamma_2)"
    return (f"barrier `{info['barrier']}`, relative degree {info['degree']}, "
            f"{'exponential' if info['degree'] == 1 else 'high-order'} CBF; gains "
            f"{info['chosen_text']} chosen from {{{grid}}}{pairs} on {info['tuning_samples']} "
            f"tuning states of phi_+ (seed {info['tuning_seed']}, none among the verification "
            f"states): {info['criterion']}"
            + ("" if info["chosen_safe"] else "; **no candidate was safe on the tuning set**"))


def robustness_section(sc: Any, policy: Callable[[Array], Any], *, margin_kind: str | None,
                       samples: int | None = None, cap: int | None = None,
                       progress: bool = False) -> dict[str, Any]:
    """What ``densafe verify`` adds to ``verify.json`` under ``"robustness"``: the CBF-QP's
    tuning (``cbf``), the comparison table when the scenario has ``[verify.robustness]``
    (``comparison``, :func:`compare`; only its nominal entry without ``[verify.robustness]``)
    and the margin when asked (``margin``, :func:`margin`).
    """
    if margin_kind is not None:
        _margin_setup(sc, margin_kind)  # refuse a bad --margin before any simulation
    n_runs, sd = robustness_samples(sc, samples, cap)
    x0 = sc.problem().supply.sample(n_runs, np.random.default_rng(sd))
    ctrls, cbf = controllers_for(sc, policy, exclude=x0, progress=progress)
    out: dict[str, Any] = {"cbf": cbf, "comparison": None, "margin": None}
    # without [verify.robustness] (a --margin alone) the table has the nominal entry only
    out["comparison"] = compare(sc, ctrls, samples=n_runs, seed=sd, progress=progress)
    if margin_kind is not None:
        out["margin"] = margin(sc, ctrls, margin_kind, samples=n_runs, seed=sd,
                               progress=progress)
    return out


def robustness_lines(sec: Mapping[str, Any] | None) -> list[str]:
    """The report.md (and console) tables of :func:`robustness_section`."""
    if not sec:
        return []
    lines: list[str] = []
    comp = sec.get("comparison")
    if comp:
        lines += [f"## Robustness: {comp['samples']} runs per entry from phi_+ (seed "
                  f"{comp['seed']}), RK4 dt = {comp['dt']} s, horizon {comp['horizon']} s", "",
                  "| perturbation | controller | unsafe | 95% upper bound | clearance worst | "
                  "clearance median | goal | mean cost | input jumps/run | left grid |",
                  "|---|---|---|---|---|---|---|---|---|---|"]
        for e in comp["entries"]:
            for name, r in e["controllers"].items():
                g = r["goal_fraction"]
                lines.append(
                    f"| {e['name']} | {name} | {r['n_unsafe']}/{r['n_runs']} | "
                    f"{r['unsafe_upper95']:.2e} | {_fmt(r['clearance_worst'], '+.4f')} | "
                    f"{_fmt(r['clearance_median'], '+.4f')} | "
                    f"{_fmt(None if g is None else 100 * g, '.1f')}% | {r['mean_cost']:.3g} | "
                    f"{r['input_jumps_per_run']:.2f} | {r['n_left_grid']} |")
        lines.append("")
    mg = sec.get("margin")
    if mg:
        unit = "s" if mg["kind"] == "delay" else mg["unit"]
        lines += [f"## Margin: {mg['kind']} ({unit}), the largest value with 0 unsafe of "
                  f"{mg['samples']} runs (seed {mg['seed']})", "",
                  "| controller | margin | 95% upper bound there | first unsafe value | "
                  "unsafe runs there (at least) |", "|---|---|---|---|---|"]
        for name, r in mg["controllers"].items():
            if r["nominal_unsafe"]:
                lines.append(f"| {name} | none: unsafe unperturbed ({r['nominal_unsafe']}/"
                             f"{mg['samples']}) | n/a | 0 | {r['nominal_unsafe']} |")
                continue
            val = f"{r['margin']:g}" + ("" if r["bounded"] else " (safe at the largest "
                                        "value tried)")
            lines.append(f"| {name} | {val} | {r['unsafe_upper95']:.2e} | "
                         f"{_fmt(r['first_unsafe'], 'g')} | "
                         f"{_fmt(r['n_unsafe_at_first_unsafe'], 'd')} |")
        lines.append("")
    cbf = sec.get("cbf")
    if cbf and (comp or mg):
        lines += [f"CBF-QP: {cbf_line(cbf)}.", ""]
    return lines
