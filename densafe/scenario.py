"""Scenario files: one TOML file (or a shipped name) for one run of any system.

Sections map one-to-one onto library settings:

``[system]``
    ``name = "dubins"`` (a shipped system) or ``file = "my_robot.py"`` (a user's module,
    relative to the TOML file), ``kappa`` (the discount; the system's own by default), and
    the system's keys in ``[system.params]`` (its ``Params`` dataclass, field for field).
``[grid]``
    ``lo``, ``hi``, ``shape``, ``periodic`` (one bool per axis, default all false):
    :class:`~densafe.grid.Grid`.
``[supply]``
    The paper's ``phi_+``, a truncated Gaussian: ``mean``, ``cov`` (a list for a diagonal,
    or a full matrix), ``lo``, ``hi`` (the box ``X0``), ``intensity`` (default 1).
``[synthesis]``
    :class:`densafe.synthesis.SynthesisSettings`, field for field.
``[density]``
    Keyword options of the density method that ``synthesis.density`` names (e.g.
    ``n_trajectories``, ``t_s``, ``bandwidth`` for KDE).
``[verify]``
    :class:`VerifySettings`: the Monte Carlo check.

``base = "NAME"`` starts from a shipped scenario and deep-merges this file over it, so a
file may hold only what it changes (a list, such as the obstacles, is replaced whole; a
different ``system.name``/``file`` replaces the base's whole ``[system]``). Unknown keys are
errors that name the key. :meth:`Scenario.to_dict` is the resolved scenario, every key with
its default filled in, under the TOML's names; ``densafe run`` writes it to
``scenario.json``, which :func:`load_scenario` reads back.

Examples
--------
>>> from densafe.scenario import load_scenario, list_scenarios
>>> "dubins" in list_scenarios()
True
>>> sc = load_scenario("dubins", overrides=["grid.shape=[21, 15, 12]"])
>>> sc.grid().shape
(21, 15, 12)
"""

from __future__ import annotations

import copy
import dataclasses
import inspect
import json
import math
import re
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from densafe.density.stationary import METHODS as DENSITY_FUNCTIONS
from densafe.errors import ScenarioError
from densafe.grid import Grid
from densafe.problem import SafeControlProblem
from densafe.resources import MAX_STEPS
from densafe.supply import TruncatedGaussian
from densafe.synthesis import SynthesisSettings
from densafe.systems import PROBE_STATES, System, load_system, params_to_dict

__all__ = ["Scenario", "ResolvedRun", "VerifySettings", "load_scenario", "list_scenarios",
           "scenario_path", "scenario_from_dict", "parse_override", "merge"]

#: Key ``densafe run`` writes into scenario.json beside the scenario: the sha256 of the
#: system module's source (``densafe verify`` compares it before importing anything).
SYSTEM_SHA256_KEY = "system_sha256"

SECTIONS = ("system", "grid", "supply", "synthesis", "density", "verify")
TOP_KEYS = ("base",) + SECTIONS
DENSITY_RESERVED = ("grid", "dynamics", "policy", "supply", "kappa", "rng", "progress", "x0",
                    "step", "divergence", "danger", "running_cost")


# ---------------------------------------------------------------------- value checks
def _fail(key: str, msg: str) -> ScenarioError:
    return ScenarioError(f"`{key}` {msg}")


def _num(key: str, v: Any, *, positive: bool = False) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise _fail(key, f"must be a finite number, got {v!r}")
    if positive and not v > 0:
        raise _fail(key, f"must be positive, got {v!r}")
    return float(v)


def _int(key: str, v: Any, minimum: int = 0) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or v < minimum:
        raise _fail(key, f"must be an integer >= {minimum}, got {v!r}")
    return int(v)


def _vec(key: str, v: Any, n: int | None = None) -> tuple[float, ...]:
    if not isinstance(v, list | tuple) or (n is not None and len(v) != n) or not v:
        want = f"{n} numbers" if n else "numbers"
        raise _fail(key, f"must be a list of {want}, got {v!r}")
    return tuple(_num(key, x) for x in v)


def _table(key: str, t: Any, allowed: Sequence[str]) -> dict[str, Any]:
    if not isinstance(t, Mapping):
        raise ScenarioError(f"`[{key}]` must be a table, got {t!r}")
    unknown = sorted(set(t) - set(allowed))
    if unknown:
        raise ScenarioError(f"unknown key `{key}.{unknown[0]}` in [{key}] "
                         f"(allowed: {', '.join(allowed)})")
    return dict(t)


# ---------------------------------------------------------------------- settings
@dataclass(frozen=True)
class VerifySettings:
    """``[verify]``: the Monte Carlo check (:func:`densafe.verify.verify`).

    Attributes
    ----------
    samples : int
        Runs per controller, drawn from ``phi_+``.
    seed : int
        Seed of the draw.
    dt, horizon : float
        RK4 step and horizon (s).
    chunk : int
        Runs simulated at once.
    clip_input : bool
        Clip the applied input to the input box.
    require_goal : float or None
        When set, ``densafe run`` and ``densafe verify`` exit 1 unless ``u*`` reaches the
        system's goal in at least this share of the runs (needs a goal test).
    robustness : dict or None
        ``[verify.robustness]``: the perturbations and the CBF-QP baseline that
        ``densafe verify`` runs beside the nominal check (:mod:`densafe.robustness`).
    policy_mode : {"interp", "commit"}
        How the runtime policy ``u*`` is evaluated between grid nodes
        (:class:`densafe.GridPolicy`'s ``mode``): verification, robustness and
        :func:`densafe.load_policy` use it, and ``result.json`` records it.
    policy_jump : float
        ``"commit"``'s threshold ``jump`` in (0, 1].
    """

    samples: int = 10_000
    seed: int = 12345
    dt: float = 0.01
    horizon: float = 10.0
    chunk: int = 2_000
    clip_input: bool = True
    require_goal: float | None = None
    robustness: dict[str, Any] | None = None
    policy_mode: str = "interp"
    policy_jump: float = 0.5  # densafe.policy.DEFAULT_JUMP

    def __post_init__(self) -> None:
        from densafe.policy import check_mode
        from densafe.robustness import check_table

        # the errors name `verify.policy_mode` / `verify.policy_jump`
        object.__setattr__(self, "policy_jump",
                           check_mode(self.policy_mode, self.policy_jump, "verify.policy_"))

        object.__setattr__(self, "robustness", check_table(self.robustness))
        object.__setattr__(self, "samples", _int("verify.samples", self.samples, 1))
        object.__setattr__(self, "seed", _int("verify.seed", self.seed, 0))
        object.__setattr__(self, "dt", _num("verify.dt", self.dt, positive=True))
        object.__setattr__(self, "horizon", _num("verify.horizon", self.horizon, positive=True))
        object.__setattr__(self, "chunk", _int("verify.chunk", self.chunk, 1))
        if not isinstance(self.clip_input, bool):
            raise _fail("verify.clip_input", f"must be true or false, got {self.clip_input!r}")
        if self.require_goal is not None:
            g = _num("verify.require_goal", self.require_goal)
            if not 0.0 <= g <= 1.0:
                raise _fail("verify.require_goal", f"is a share of the runs: it must be in "
                            f"[0, 1], got {self.require_goal!r}")
            object.__setattr__(self, "require_goal", g)
        from densafe.verify import MAX_RUN_STEPS

        steps = self.horizon / self.dt
        if not steps <= MAX_STEPS:
            raise _fail("verify.dt", f"= {self.dt:g} s gives {steps:.3g} steps per run over "
                        f"`verify.horizon` = {self.horizon:g} s, more than the limit "
                        f"{MAX_STEPS:.0e}: use a larger step or a shorter horizon")
        if not self.samples * steps <= MAX_RUN_STEPS:
            raise _fail("verify.samples", f"= {self.samples} runs of {steps:.3g} steps "
                        f"(`verify.horizon` / `verify.dt`) is {self.samples * steps:.3g} steps"
                        f" in all, more than the limit {MAX_RUN_STEPS:.0e}")


def density_option_names(method: str) -> tuple[str, ...]:
    """The ``[density]`` keys the method takes (its keyword options, less those the
    synthesis sets itself)."""
    sig = inspect.signature(DENSITY_FUNCTIONS[method])
    return tuple(n for n, p in sig.parameters.items()
                 if p.kind in (p.KEYWORD_ONLY, p.POSITIONAL_OR_KEYWORD)
                 and n not in DENSITY_RESERVED)


# ---------------------------------------------------------------------- the scenario
@dataclass(frozen=True, eq=False)
class Scenario:
    """A validated scenario: a system with its parameters and the settings of one run.

    Build with :func:`load_scenario` or :func:`scenario_from_dict`.
    """

    system: System
    params: Any
    kappa: float
    grid_lo: tuple[float, ...]
    grid_hi: tuple[float, ...]
    grid_shape: tuple[int, ...]
    periodic: tuple[bool, ...]
    supply_table: dict[str, Any]
    synthesis: Any
    density: dict[str, Any]
    verify: VerifySettings
    source: str = field(default="<dict>", compare=False)

    @property
    def name(self) -> str:
        return self.system.name

    def grid(self) -> Grid:
        return Grid(self.grid_lo, self.grid_hi, self.grid_shape, periodic=list(self.periodic))

    def supply(self) -> TruncatedGaussian:
        s = self.supply_table
        return TruncatedGaussian(mean=s["mean"], cov=s["cov"], lo=s["lo"], hi=s["hi"],
                                 intensity=s["intensity"])

    def problem(self) -> SafeControlProblem:
        """The system's problem with this scenario's ``kappa``, supply and description."""
        base = self.system.problem(self.params)
        if not isinstance(base, SafeControlProblem):
            raise ScenarioError(f"system {self.system.source}: problem(params) must return a "
                             "SafeControlProblem")
        return dataclasses.replace(base, kappa=self.kappa, supply=self.supply(),
                                   parameters=self.problem_dict())

    def problem_dict(self) -> dict[str, Any]:
        """The problem's part of :meth:`to_dict` (``system``, ``grid``, ``supply``): the
        problem's description, which a checkpoint and a result are fingerprinted with
        (the synthesis settings are fingerprinted on their own, and ``verify`` changes
        neither), and the sha256 of the system module's source (``system_sha256``: an
        edited system file or shipped module is another problem)."""
        d = self.to_dict()
        return {k: d[k] for k in ("system", "grid", "supply")} | {
            SYSTEM_SHA256_KEY: self.system.source_sha256}

    def nominal(self) -> Any:
        """The nominal controller ``u0``."""
        return self.system.u0(self.params)

    def density_options(self) -> dict[str, Any]:
        return copy.deepcopy(self.density)

    def to_dict(self) -> dict[str, Any]:
        """The resolved scenario: every section and key, defaults filled in."""
        sysd: dict[str, Any] = {}
        if self.system.source.startswith("densafe.systems."):
            sysd["name"] = self.system.name
        else:
            sysd["file"] = self.system.source
        sysd["kappa"] = self.kappa
        sysd["params"] = params_to_dict(self.params)
        syn = {f.name: getattr(self.synthesis, f.name)
               for f in dataclasses.fields(self.synthesis)}
        return copy.deepcopy({
            "system": sysd,
            "grid": {"lo": list(self.grid_lo), "hi": list(self.grid_hi),
                     "shape": list(self.grid_shape), "periodic": list(self.periodic)},
            "supply": self.supply_table,
            "synthesis": syn,
            "density": self.density,
            "verify": dataclasses.asdict(self.verify),
        })

    def resolve(self) -> ResolvedRun:
        """The run's problem, grid and compiled system, built once (:class:`ResolvedRun`).

        ``densafe run`` and ``densafe verify`` resolve a scenario once and pass the parts
        down (the checks, the synthesis, the verification and the figures), instead of
        calling the system's factories again at each step.
        """
        return ResolvedRun(scenario=self, problem=self.problem(), grid=self.grid(),
                           compiled=self.system.compiled(self.params))


@dataclass(frozen=True, eq=False)
class ResolvedRun:
    """A scenario resolved once for a run (:meth:`Scenario.resolve`).

    Attributes
    ----------
    scenario : Scenario
        The scenario it was resolved from.
    problem : SafeControlProblem
        :meth:`Scenario.problem`: the system's problem with the scenario's ``kappa``,
        supply and description.
    grid : Grid
        :meth:`Scenario.grid`.
    compiled : CompiledSystem or None
        The system's compiled parts (the fused rollouts and the compiled verification),
        None when it has none.
    """

    scenario: Scenario
    problem: SafeControlProblem
    grid: Grid
    compiled: Any = None


def _system_section(t: Any, base_dir: Path | None, sha256: str | None = None
                    ) -> tuple[System, Any, float | None]:
    tab = _table("system", t, ("name", "file", "kappa", "params"))
    name, file = tab.get("name"), tab.get("file")
    if name is not None and not isinstance(name, str):
        raise _fail("system.name", f"must be a string, got {name!r}")
    if file is not None:
        if not isinstance(file, str):
            raise _fail("system.file", f"must be a path string, got {file!r}")
        p = Path(file).expanduser()
        if not p.is_absolute() and base_dir is not None:
            p = base_dir / p
        file = str(p)
    if name is None and file is None:
        raise ScenarioError("`[system]` needs `name` (a shipped system) or `file` (your module)")
    if name is not None and file is not None:
        raise ScenarioError("`[system]` takes `name` or `file`, not both")
    system = load_system(name=name, file=file, sha256=sha256)
    params_tab = tab.get("params", {})
    if not isinstance(params_tab, Mapping):
        raise ScenarioError(f"`[system.params]` must be a table, got {params_tab!r}")
    params = system.params(params_tab)
    kappa = None if tab.get("kappa") is None else _num("system.kappa", tab["kappa"],
                                                        positive=True)
    return system, params, kappa


def _grid_section(t: Any) -> tuple[tuple[float, ...], tuple[float, ...], tuple[int, ...],
                                   tuple[bool, ...]]:
    tab = _table("grid", t, ("lo", "hi", "shape", "periodic"))
    for key in ("lo", "hi", "shape"):
        if key not in tab:
            raise ScenarioError(f"missing value `grid.{key}` in [grid]")
    lo = _vec("grid.lo", tab["lo"])
    n = len(lo)
    hi = _vec("grid.hi", tab["hi"], n)
    shp = tab["shape"]
    if not isinstance(shp, list | tuple) or len(shp) != n:
        raise _fail("grid.shape", f"must be a list of {n} integers, got {shp!r}")
    shape = tuple(_int("grid.shape", s, 2) for s in shp)
    per = tab.get("periodic", [False] * n)
    if not isinstance(per, list | tuple) or len(per) != n or not all(
            isinstance(p, bool) for p in per):
        raise _fail("grid.periodic", f"must be a list of {n} booleans, got {per!r}")
    for k in range(n):
        if not lo[k] < hi[k]:
            raise _fail("grid.lo", f"must be below `grid.hi` on every axis; axis {k}: "
                        f"{lo[k]} >= {hi[k]}")
        if per[k] and shape[k] < 3:
            raise _fail("grid.shape", f"must be at least 3 on a periodic axis; axis {k}")
    size = float(np.prod(np.asarray(shape, dtype=float)))
    if size > 5e8:
        raise _fail("grid.shape", f"gives {size:.3g} nodes; at most 5e8 are accepted")
    return lo, hi, shape, tuple(per)


def _supply_section(t: Any, n: int) -> dict[str, Any]:
    tab = _table("supply", t, ("mean", "cov", "lo", "hi", "intensity"))
    for key in ("mean", "cov", "lo", "hi"):
        if key not in tab:
            raise ScenarioError(f"missing value `supply.{key}` in [supply]")
    mean = _vec("supply.mean", tab["mean"], n)
    lo = _vec("supply.lo", tab["lo"], n)
    hi = _vec("supply.hi", tab["hi"], n)
    cov_in = tab["cov"]
    if isinstance(cov_in, list | tuple) and cov_in and all(
            isinstance(r, list | tuple) for r in cov_in):
        if len(cov_in) != n:
            raise _fail("supply.cov", f"must be {n} numbers or an {n}x{n} matrix")
        cov: Any = [list(_vec("supply.cov", r, n)) for r in cov_in]
        C = np.asarray(cov)
        if not np.allclose(C, C.T) or np.any(np.linalg.eigvalsh(0.5 * (C + C.T)) <= 0):
            raise _fail("supply.cov", "must be symmetric positive definite")
    else:
        cov = list(_vec("supply.cov", cov_in, n))
        if any(c <= 0 for c in cov):
            raise _fail("supply.cov", f"(a diagonal) must be positive, got {cov}")
    intensity = _num("supply.intensity", tab.get("intensity", 1.0), positive=True)
    for k in range(n):
        if not lo[k] < hi[k]:
            raise _fail("supply.lo", f"must be below `supply.hi` on every axis; axis {k}")
        if not lo[k] <= mean[k] <= hi[k]:
            raise _fail("supply.mean", f"must lie in [supply.lo, supply.hi]; axis {k}: "
                        f"{mean[k]} not in [{lo[k]}, {hi[k]}]")
    out = {"mean": list(mean), "cov": cov, "lo": list(lo), "hi": list(hi),
           "intensity": intensity}
    try:
        TruncatedGaussian(mean=mean, cov=cov, lo=lo, hi=hi, intensity=intensity)
    except ValueError as err:
        raise ScenarioError(f"`[supply]`: {err}") from err
    return out


def _synthesis_section(t: Any) -> Any:
    cls = SynthesisSettings
    names = [f.name for f in dataclasses.fields(cls) if f.init]
    tab = _table("synthesis", t, names)
    try:
        return cls(**tab)
    except (TypeError, ValueError) as err:
        msg = str(err)
        for name in names:  # the library names its field; the scenario's key is synthesis.X
            if msg.startswith(f"`{name}`"):
                msg = f"`synthesis.{name}`" + msg[len(name) + 2:]
                break
        raise ScenarioError(msg if "synthesis." in msg else f"`[synthesis]`: {msg}") from err


def _density_section(t: Any, method: str, n: int) -> dict[str, Any]:
    """``[density]``: the method's keys, each value of the type the method takes (checked
    here, before any work, naming ``density.KEY``)."""
    tab = _table("density", t, density_option_names(method))
    for key, v in tab.items():
        _density_value(f"density.{key}", key, v, method, n)
    if method == "adjoint" and tab.get("scheme", "upwind") == "upwind":
        for key in ("cfl", "dt"):
            if key in tab:
                raise _fail(f"density.{key}", "belongs to `density.scheme = "
                            "\"semi-lagrangian\"` (the upwind adjoint has no time step)")
    return tab


def _positive_vec(key: str, v: Any, n: int, what: str) -> None:
    if isinstance(v, list | tuple):
        if len(v) != n or not all(isinstance(x, int | float) and not isinstance(x, bool)
                                  and math.isfinite(x) and x > 0 for x in v):
            raise _fail(key, f"must be a positive number or a list of {n} positive numbers "
                        f"(one per axis, {what}), got {v!r}")
        return
    if isinstance(v, bool) or not isinstance(v, int | float) or not (math.isfinite(v)
                                                                     and v > 0):
        raise _fail(key, f"must be a positive number or a list of {n} positive numbers "
                    f"(one per axis, {what}), got {v!r}")


def _density_value(key: str, name: str, v: Any, method: str, n: int) -> None:
    from densafe.density.rollout import ENGINES

    if name == "bandwidth":
        _positive_vec(key, v, n, "the kernel half-width in state units")
    elif name == "bandwidth_cells":
        _positive_vec(key, v, n, "the kernel half-width in grid spacings")
    elif name == "t_s":
        if v != "auto":
            if isinstance(v, str):
                raise _fail(key, f"must be a positive number (s) or \"auto\", got {v!r}")
            _num(key, v, positive=True)
    elif name in ("n_trajectories", "n_steps", "substeps", "chunk", "n_check"):
        _int(key, v, 1)
    elif name == "horizon_tol":
        if not 0 < _num(key, v) < 1:
            raise _fail(key, f"must lie in (0, 1), got {v!r}")
    elif name in ("max_chunk_bytes", "rtol", "check_rtol", "dt", "t_max"):
        _num(key, v, positive=True)
    elif name == "engine":
        if v not in ENGINES:
            raise _fail(key, f"must be one of {', '.join(map(repr, ENGINES))}, got {v!r}")
    elif name == "solver":
        if v not in ("auto", "direct", "iterative"):
            raise _fail(key, f"must be 'auto', 'direct' or 'iterative', got {v!r}")
    elif name == "scheme":
        from densafe.density.stationary import ADJOINT_SCHEMES

        if v not in ADJOINT_SCHEMES:
            raise _fail(key, f"must be one of {', '.join(map(repr, ADJOINT_SCHEMES))}, "
                        f"got {v!r}")
    elif name == "cfl":
        _num(key, v, positive=True)
    elif name in ("method", "compiled", "x0_weights"):
        why = {"method": "the rollouts integrate with RK4",
               "compiled": "densafe takes it from the system's compiled(params)",
               "x0_weights": "it weighs initial states `x0`, which a scenario cannot give"}
        raise _fail(key, f"cannot be set in a scenario ({why[name]})")


def _verify_section(t: Any) -> VerifySettings:
    names = [f.name for f in dataclasses.fields(VerifySettings)]
    return VerifySettings(**_table("verify", t, names))


def scenario_from_dict(doc: Mapping[str, Any], source: str = "<dict>",
                       base_dir: Path | None = None, *,
                       system_sha256: str | None = None) -> Scenario:
    """Validate a resolved document (no ``base``) into a :class:`Scenario`.

    ``system_sha256``: the sha256 the system's source must have (checked on the bytes
    before a user's file is executed, :func:`densafe.systems.load_system`).

    Raises
    ------
    ValueError
        Naming the section and key of the first problem found.
    """
    if not isinstance(doc, Mapping):
        raise ScenarioError(f"{source}: a scenario must be a table of sections")
    unknown = sorted(set(doc) - set(SECTIONS))
    if unknown:
        raise ScenarioError(f"unknown section `[{unknown[0]}]` (allowed: {', '.join(TOP_KEYS)})")
    for sec in ("system", "grid", "supply"):
        if sec not in doc:
            raise ScenarioError(f"missing section `[{sec}]`")
    system, params, kappa = _system_section(doc["system"], base_dir, system_sha256)
    lo, hi, shape, periodic = _grid_section(doc["grid"])
    n = len(lo)
    _check_periods(system, lo, hi, periodic)
    supply = _supply_section(doc["supply"], n)
    synthesis = _synthesis_section(doc.get("synthesis", {}))
    density = _density_section(doc.get("density", {}), synthesis.density, n)
    verify = _verify_section(doc.get("verify", {}))
    for k in range(n):
        if not periodic[k] and (lo[k] > supply["lo"][k] or hi[k] < supply["hi"][k]):
            lost = TruncatedGaussian(mean=supply["mean"], cov=supply["cov"], lo=supply["lo"],
                                     hi=supply["hi"]).fraction_outside(
                Grid(lo, hi, shape, periodic=list(periodic)))
            raise _fail("grid.lo" if lo[k] > supply["lo"][k] else "grid.hi",
                        f"must contain X0 = [supply.lo, supply.hi]; axis {k}: grid "
                        f"[{lo[k]}, {hi[k]}] vs X0 [{supply['lo'][k]}, {supply['hi'][k]}]: "
                        f"{100 * lost:.3g}% of the supply's mass Phi_+ would be lost outside "
                        "the grid")
    base = system.problem(params)  # a SafeControlProblem (System checks)
    if base.supply.ndim != n:
        raise _fail("grid.lo", f"has {n} axes but system {system.name!r} has "
                    f"{base.supply.ndim} states")
    sc = Scenario(system=system, params=params, kappa=base.kappa if kappa is None else kappa,
                  grid_lo=lo, grid_hi=hi, grid_shape=shape, periodic=periodic,
                  supply_table=supply, synthesis=synthesis, density=density, verify=verify,
                  source=source)
    if verify.require_goal is not None and system.goal(params) is None:
        raise _fail("verify.require_goal", f"needs a goal test, and system {system.name!r} "
                    "has none (give the system a `goal`)")
    # the module's callables once, on a few states of the supply: types and shapes
    x = np.concatenate([np.asarray(supply["mean"], dtype=float)[:, None],
                        sc.supply().sample(PROBE_STATES - 1, np.random.default_rng(0))], axis=1)
    system.probe(params, sc.problem(), x)
    system.check(params, sc.supply(), sc.grid())
    from densafe.robustness import check_against

    check_against(verify.robustness, system=system, params=params, n=n,
                  m=len(base.u_lo), dt=verify.dt)
    return sc


def _check_periods(system: System, lo: Sequence[float], hi: Sequence[float],
                   periodic: Sequence[bool]) -> None:
    """A periodic grid axis must be one the system declares (``PERIODS``), over its period."""
    periods = system.periods
    n = len(lo)
    if any(k >= n for k in periods):
        raise ScenarioError(f"system {system.file}: `PERIODS` names axis "
                         f"{max(periods)}, but the grid has {n} axes")
    for k in range(n):
        if not periodic[k]:
            continue  # a bounded axis is allowed on any state (runs may leave the grid)
        if k not in periods:
            raise _fail("grid.periodic", f"makes axis {k} periodic, but system "
                        f"{system.name!r} declares no period for it (PERIODS = "
                        f"{periods or {}} in {system.file})")
        span = hi[k] - lo[k]
        if not math.isclose(span, periods[k], rel_tol=1e-9, abs_tol=1e-12):
            raise _fail("grid.hi", f"- `grid.lo` must be the period of axis {k}: system "
                        f"{system.name!r} is periodic there with period {periods[k]:.10g}, "
                        f"the grid spans [{lo[k]:.10g}, {hi[k]:.10g}) = {span:.10g}")


# ---------------------------------------------------------------------- files
def list_scenarios() -> list[str]:
    """Names of the shipped scenarios (``densafe/scenarios/*.toml``)."""
    root = resources.files("densafe").joinpath("scenarios")
    return sorted(p.name[:-5] for p in root.iterdir() if p.name.endswith(".toml"))


def scenario_path(name: str) -> Path:
    """Path of a shipped scenario."""
    if name not in list_scenarios():
        raise ScenarioError(f"unknown scenario {name!r} (shipped: {', '.join(list_scenarios())})")
    return Path(str(resources.files("densafe").joinpath("scenarios", f"{name}.toml")))


def _read(path: Path) -> dict[str, Any]:
    try:
        text = path.read_bytes().decode("utf-8")
    except UnicodeDecodeError as err:
        raise ScenarioError(f"{path}: not UTF-8 text ({err.reason} at byte {err.start})") from err
    except OSError as err:
        raise ScenarioError(f"{path}: cannot read: {err.strerror}") from err
    try:
        if path.suffix == ".json":
            doc = json.loads(text)
        else:
            doc = tomllib.loads(text)
    except (tomllib.TOMLDecodeError, json.JSONDecodeError) as err:
        raise ScenarioError(f"{path}: not valid {path.suffix[1:].upper() or 'TOML'}: {err}") \
            from err
    if not isinstance(doc, dict):
        raise ScenarioError(f"{path}: a scenario must be a table of sections")
    return doc


#: Keys of one table that say the same thing two ways: setting one drops the other from
#: the base (``[density] bandwidth`` in metres or ``bandwidth_cells`` in grid spacings).
EXCLUSIVE_KEYS = (("bandwidth", "bandwidth_cells"),)


def merge(base: Mapping[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    """Deep merge: tables merge key by key, anything else in ``over`` replaces ``base``
    (a key of :data:`EXCLUSIVE_KEYS` in ``over`` also removes its twin from ``base``)."""
    out = copy.deepcopy(dict(base))
    for a, b in EXCLUSIVE_KEYS:
        if a in over and b not in over:
            out.pop(b, None)
        elif b in over and a not in over:
            out.pop(a, None)
    for k, v in over.items():
        if isinstance(v, Mapping) and isinstance(out.get(k), Mapping):
            out[k] = merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


def _resolve(doc: Mapping[str, Any], seen: tuple[str, ...] = ()) -> dict[str, Any]:
    unknown = sorted(set(doc) - set(TOP_KEYS))
    if unknown:
        raise ScenarioError(f"unknown section `[{unknown[0]}]` (allowed: {', '.join(TOP_KEYS)})")
    if "base" not in doc:
        return dict(doc)
    name = doc["base"]
    if not isinstance(name, str):
        raise _fail("base", f"must be the name of a shipped scenario, got {name!r}")
    if name in seen:
        raise _fail("base", f"forms a cycle: {' -> '.join(seen + (name,))}")
    base = _resolve(_read(scenario_path(name)), seen + (name,))
    over = {k: v for k, v in doc.items() if k != "base"}
    s_over, s_base = over.get("system"), base.get("system")
    if isinstance(s_over, Mapping) and isinstance(s_base, Mapping):
        same = all(s_over.get(k, s_base.get(k)) == s_base.get(k) for k in ("name", "file"))
        if not same:  # another system: the base's parameters do not apply
            base["system"] = {}
    return merge(base, over)


def parse_override(text: str) -> tuple[list[str], Any]:
    """``"section.key=value"`` as (key path, value); the value is read as a TOML value
    (``3``, ``1e-3``, ``[1, 2]``, ``true``, ``"kde"``) or else taken as a bare string."""
    if "=" not in text:
        raise ScenarioError(f"`--set {text}`: expected section.key=value")
    key, val = text.split("=", 1)
    path = [p.strip() for p in key.strip().split(".")]
    if len(path) < 2 or not all(path):
        raise ScenarioError(f"`--set {text}`: the key must be section.key, got {key.strip()!r}")
    if path[0] not in SECTIONS:
        raise ScenarioError(f"`--set {text}`: unknown section `{path[0]}` "
                         f"(allowed: {', '.join(SECTIONS)})")
    try:
        value = tomllib.loads(f"v = {val.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = val.strip()
    return path, value


def _apply(doc: dict[str, Any], path: list[str], value: Any) -> None:
    t = doc
    for p in path[:-1]:
        nxt = t.setdefault(p, {})
        if not isinstance(nxt, dict):
            raise ScenarioError(f"`--set {'.'.join(path)}`: `{p}` is not a table")
        t = nxt
    for a, b in EXCLUSIVE_KEYS:  # --set density.bandwidth=... replaces bandwidth_cells
        if path[-1] in (a, b):
            t.pop(b if path[-1] == a else a, None)
    t[path[-1]] = value


def _leaf_paths(doc: Any, prefix: tuple[str, ...] = ()) -> set[tuple[str, ...]]:
    """Dotted key paths of a document's values (tables recursed, lists are values)."""
    if not isinstance(doc, Mapping):
        return {prefix} if prefix else set()
    out: set[tuple[str, ...]] = set()
    for k, v in doc.items():
        key = prefix + (str(k),)
        out |= _leaf_paths(v, key) if isinstance(v, Mapping) else {key}
    return out


def _from_base(message: str, merged: Mapping[str, Any], written: set[tuple[str, ...]],
               base: str) -> str:
    """``message`` with its first key that the user never wrote (it came from ``base =``)
    marked ``(from base 'NAME')``."""
    leaves = _leaf_paths(merged)
    for token in re.findall(r"`([^`]+)`", message):
        for cand in (token.strip("[]"), f"system.params.{token}"):
            path = tuple(cand.split("."))
            in_base = any(leaf[:len(path)] == path for leaf in leaves)
            by_user = any(w[:len(path)] == path or path[:len(w)] == w for w in written)
            if in_base and not by_user:
                return message.replace(f"`{token}`", f"`{token}` (from base {base!r})", 1)
    return message


def load_scenario(spec: str | Path, overrides: Sequence[str] = (), *,
                  system_file: str | Path | None = None,
                  system_sha256: str | None = None) -> Scenario:
    """Read a scenario: a shipped name (see :func:`list_scenarios`), a TOML file, or a
    resolved ``scenario.json``; then apply ``--set`` style ``overrides``.

    A shipped name is read as the shipped scenario even when a file of that name lies in
    the working folder; ``./NAME`` (any path with a separator, or a ``.toml``/``.json``
    name) reads the file. ``system_file`` replaces the scenario's ``system.file`` (``densafe
    verify --system-file``); ``system_sha256`` is the sha256 the system's source must have
    (a user's file is refused, unexecuted, when its bytes differ).

    Raises
    ------
    ValueError
        Unknown name or file, unreadable or invalid file (naming it), unknown keys and
        invalid values (naming ``section.key``; a key that came from ``base =`` and that the
        file never wrote says so: "`density.bandwidth` (from base 'NAME')").
    UserCodeError
        A bug in the system module (its import, ``problem()``, ``check()`` ...).
    """
    s = str(spec)
    if s in list_scenarios():  # a bare shipped name (no separator, no suffix) is the shipped
        path = scenario_path(s)
    else:
        path = Path(s).expanduser()
        if not path.is_file():
            raise ScenarioError(f"scenario {s!r}: neither a shipped name "
                             f"({', '.join(list_scenarios())}) nor a file")
    raw = _read(path)
    if path.suffix == ".json":
        raw.pop("run_id", None)  # the run id `densafe run` writes into scenario.json
        raw.pop(SYSTEM_SHA256_KEY, None)
    base = raw.get("base") if isinstance(raw.get("base"), str) else None
    written = _leaf_paths({k: v for k, v in raw.items() if k != "base"})
    doc = _resolve(raw)
    for o in overrides:
        key, value = parse_override(o)
        _apply(doc, key, value)
        written.add(tuple(key))
    if system_file is not None:
        sys_tab = doc.get("system")
        if not isinstance(sys_tab, dict) or "file" not in sys_tab:
            raise ScenarioError(f"{path}: the system is not a file (`system.file`), so there is "
                             "no system file to replace")
        sys_tab["file"] = str(Path(system_file).expanduser().resolve())
    try:
        return scenario_from_dict(doc, source=str(path), base_dir=path.resolve().parent,
                                  system_sha256=system_sha256)
    except ValueError as err:
        msg = str(err) if base is None else _from_base(str(err), doc, written, base)
        if msg == str(err):
            raise
        raise ScenarioError(msg) from err
