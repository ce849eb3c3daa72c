"""Concrete systems: one file per robot, and the loader that reads any such file.

A **system file** (shipped here, or a user's own ``.py`` file) defines a frozen ``Params``
dataclass (the scenario's ``[system.params]``) and one subclass of
:class:`densafe.Robot` ``[Params]`` (:mod:`densafe.systems.base`: the contract, its parts
and their defaults). :func:`load_system` finds the subclass and refuses, before anything
of it runs, a file with several or an incomplete one (naming the file and the part).
:class:`System` hands its parts to the rest of densafe in the shape described below, so
nothing downstream knows which style a file has.

**Old style (deprecated).** A module of functions still loads, with an
:class:`OldSystemModuleWarning` naming the file. It exports:

``Params``
    A frozen dataclass whose fields, all with defaults, are the keys of the scenario's
    ``[system.params]`` table. It validates itself in ``__post_init__``.
``problem(params) -> SafeControlProblem``
    The safe control problem (14) with the system's default discount and supply; a
    scenario replaces ``kappa`` (``[system] kappa``) and ``supply`` (``[supply]``).
``u0(params) -> callable``
    The nominal controller, state-first ``(n, N) -> (m, N)``. The cost is eq. (26),
    ``||u - u0(x)||^2``, unless the module's ``problem`` says otherwise.
``danger(params) -> callable`` and/or ``distance(params) -> callable``
    The exact danger set ``X_d`` (no grid margin): a bool test, and ideally a signed
    distance (negative inside) so that verification reports clearance. With only
    ``distance``, ``X_d = {distance < 0}``.

and optionally:

``goal(params) -> callable`` with ``GOAL = "final"`` (default) or ``"ever"``
    A bool test of the goal, on the final state or at any time of a run.
``STATE_NAMES`` (tuple of str), ``PLOT_AXES`` (two state indices, default ``(0, 1)``)
    Labels and the plane of the trajectory and slice figures.
``figures(params, runs, out_dir) -> dict[str, Figure]``
    Extra figures from representative runs (see :func:`densafe.app.representative_runs`),
    keyed by file name; the application layer saves them.
``compiled(params) -> densafe.verify.CompiledSystem``
    Compiled right-hand side, ``u0`` and distance for fast Monte Carlo verification.
``check(params, supply, grid)``
    Cross-checks against the scenario (raise ValueError naming the key: a ValueError from
    ``check`` is a bad scenario; any other exception is a bug of the module).
``PERIODS`` (dict of state index to period)
    The periodic state axes and their periods, e.g. ``{2: 2 * math.pi}`` for a heading; a
    scenario may make only these axes periodic (``grid.periodic``), over exactly one period
    (``grid.hi - grid.lo``). Without ``PERIODS`` no axis may be periodic.
``grid_margin(params) -> float``
    How far, in the units of ``distance``, ``problem(params).danger`` (the grid's danger
    set) may reach beyond ``X_d`` (a grid safety margin); 0 without it. Before a run the two
    definitions of ``X_d`` are cross-checked on the grid nodes and on samples: every point
    of ``X_d`` must be in ``problem().danger``, and no point of it further than the margin
    from ``X_d`` (see :meth:`System.check_danger_sets`).

A :class:`Robot`'s parts are its methods (``Robot(params).problem()``, ``.u0``, ...;
``goal``, ``distance``, ``check``, ``figures`` and the rest only where the subclass defines
them, the constants from the class). Everything a module runs (its import, ``Params``, the
robot's construction and methods, or an old-style module's ``problem`` and the callables
it returns, ``u0``, ``danger``, ``distance``, ``goal``, ``check``, ``figures``) is called
through
:class:`System`, which tags any exception escaping that code (``SystemExit`` and a
``KeyboardInterrupt`` raised by the code included; see :mod:`densafe.signals`) as a
:class:`UserCodeError` naming the file, the function and the line. The compiled parts of
``compiled(params)`` run inside numba kernels and are not wrapped. The shipped systems are
densafe's own code and are called as they are (an error there is densafe's).
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib
import importlib.util
import math
import pkgutil
import sys
import warnings
import weakref
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import ModuleType, TracebackType
from typing import Any

import numpy as np

from densafe.errors import DensafeError, InvalidArgumentType, InvalidInput, ScenarioError
from densafe.signals import real_interrupt
from densafe.systems.base import Robot, is_frozen_dataclass

__all__ = ["SHIPPED_SYSTEMS", "OldSystemModuleWarning", "Robot", "System", "UserCodeError",
           "load_system", "params_to_dict", "file_sha256", "shipped_source"]

_NOT_SYSTEMS = ("base",)  # the Robot contract, not a robot
#: The systems shipped in this package, by name: its modules.
SHIPPED_SYSTEMS: tuple[str, ...] = tuple(sorted(
    m.name for m in pkgutil.iter_modules(__path__)
    if not m.name.startswith("_") and m.name not in _NOT_SYSTEMS))
REQUIRED = ("Params", "problem", "u0")
_SHIPPED_DIR = Path(__file__).resolve().parent
PROBE_STATES = 5  # states a new problem's callables are tried on (shapes, types)
#: Parts of a :class:`Robot` that are functions of a state (the loader hands them out as
#: callables); the others are methods called with their arguments.
_STATE_PARTS = ("u0", "danger", "distance", "goal", "barrier")
#: How error messages name a :class:`Robot`'s methods.
_METHOD_LABELS = {"problem": "problem()", "grid_margin": "grid_margin()",
                  "compiled": "compiled()", "check": "check(supply, grid)",
                  "figures": "figures(runs, out_dir)"}
_ROBOT_CACHE = 8  # robots kept per System (by the identity of their params)


class OldSystemModuleWarning(DeprecationWarning):
    """A system file is a module of functions (``Params``, ``problem(params)``,
    ``u0(params)``, ...) rather than one subclass of :class:`densafe.Robot`. Shown by
    default (unlike other DeprecationWarnings): the old style will be removed."""


warnings.filterwarnings("default", category=OldSystemModuleWarning)


# ---------------------------------------------------------------------- user code
class UserCodeError(DensafeError):
    """An exception escaped from a system module's own code: a bug of that file.

    Raised for anything (``SystemExit`` and a ``KeyboardInterrupt`` raised by the code
    included) that leaves the module's import, ``Params``, ``problem`` and the callables it
    returns, ``u0``, ``danger``, ``distance``, ``goal``, ``check`` or ``figures``. The
    original exception is ``__cause__`` (and :attr:`error`).

    Attributes
    ----------
    file : str
        The module's source file.
    function : str
        What was called, e.g. ``"problem(params).dynamics.drift"``.
    line : int or None
        The line of ``file`` where the exception was raised (innermost).
    error : BaseException
    """

    def __init__(self, file: str, function: str, error: BaseException) -> None:
        self.file, self.function, self.error = file, function, error
        self.line = _innermost_line(error.__traceback__, file)
        if isinstance(error, SystemExit):
            what = f"SystemExit({error.code!r})"
        else:
            text = str(error).strip().splitlines()
            what = type(error).__name__ + (f": {text[0]}" if text else "")
        where = f"{file}" + (f" line {self.line}" if self.line is not None else "")
        super().__init__(f"bug in {where}: {function} raised {what}")


def _innermost_line(tb: TracebackType | None, file: str) -> int | None:
    line = None
    while tb is not None:
        if tb.tb_frame.f_code.co_filename == file:
            line = tb.tb_lineno
        tb = tb.tb_next
    return line


def call_user(file: str, function: str, fn: Callable[..., Any], *args: Any,
              passthrough: tuple[type[BaseException], ...] = (), **kwargs: Any) -> Any:
    """``fn(*args, **kwargs)``, with any exception escaping it tagged as a
    :class:`UserCodeError` of ``file`` (``passthrough`` types, a :class:`UserCodeError`
    from nested user code, ``MemoryError`` and a real Ctrl-C/SIGTERM go through)."""
    if _shipped(file):  # densafe's own systems: their errors are densafe's, unchanged
        return fn(*args, **kwargs)
    try:
        return fn(*args, **kwargs)
    except (UserCodeError, MemoryError):
        raise
    except KeyboardInterrupt as err:
        if real_interrupt(err):
            raise
        raise UserCodeError(file, function, err) from err
    except BaseException as err:
        if passthrough and isinstance(err, passthrough):
            raise
        raise UserCodeError(file, function, err) from err


class _Guarded:
    """A system module's callable, called through :func:`call_user` (other attributes are
    the wrapped object's)."""

    __slots__ = ("_fn", "_file", "_function", "__weakref__")

    def __init__(self, fn: Callable[..., Any], file: str, function: str) -> None:
        self._fn, self._file, self._function = fn, file, function

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        return call_user(self._file, self._function, self._fn, *args, **kwargs)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._fn, name)

    def __repr__(self) -> str:
        return f"<{self._function} of {self._file}>"


#: One guard per callable (and file, function), so that a callable the module returns
#: twice (a cached ``u0``) stays one object: the compiled verification engine recognizes
#: the nominal controller by identity.
_GUARDS: weakref.WeakValueDictionary[tuple[int, str, str], _Guarded] = (
    weakref.WeakValueDictionary())


def _shipped(file: str) -> bool:
    return Path(file).parent == _SHIPPED_DIR


def _guard(fn: Any, file: str, function: str) -> Any:
    if fn is None or isinstance(fn, _Guarded) or not callable(fn) or _shipped(file):
        return fn
    key = (id(fn), file, function)
    g = _GUARDS.get(key)
    if g is None or g._fn is not fn:
        g = _Guarded(fn, file, function)
        _GUARDS[key] = g
    return g


def _robot_class(module: ModuleType, source: str) -> type[Robot[Any]] | None:
    """The one :class:`Robot` subclass defined in ``module`` (None: none, an old-style
    module), checked: complete, and with a frozen dataclass for ``Params``.

    Raises
    ------
    ValueError
        Several subclasses, a missing part, or parameters that are not a frozen dataclass,
        naming the file and what is wrong (before anything of the robot runs).
    """
    name = getattr(module, "__name__", None)
    found = [v for v in vars(module).values() if isinstance(v, type) and issubclass(v, Robot)
             and v is not Robot and v.__module__ == name]
    leaves = [c for c in found if not any(d is not c and issubclass(d, c) for d in found)]
    if not leaves:
        return None
    if len(leaves) > 1:
        raise InvalidInput(f"system {source}: the file defines {len(leaves)} robots ("
                         f"{', '.join(sorted(c.__name__ for c in leaves))}); it must define "
                         "one subclass of densafe.Robot")
    cls = leaves[0]
    missing = cls.missing()
    if missing:
        raise InvalidInput(f"system {source}: {cls.__name__} lacks {', '.join(missing)} (see "
                         "densafe.Robot for the parts of a robot)")
    try:
        params = cls.params_type()
    except TypeError as err:
        raise InvalidInput(f"system {source}: {err}") from err
    if not is_frozen_dataclass(params):
        raise InvalidInput(f"system {source}: the parameters of {cls.__name__}, "
                         f"{params.__name__}, must be a frozen dataclass "
                         "(@dataclass(frozen=True))")
    return cls


def file_sha256(path: str | Path) -> str:
    """The sha256 of a file's bytes (hex)."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def shipped_source(name: str) -> Path:
    """The source file of the shipped system ``name``, found without importing it."""
    if name not in SHIPPED_SYSTEMS:
        raise InvalidInput(f"`system.name`: unknown system {name!r} (shipped: "
                         f"{', '.join(SHIPPED_SYSTEMS)})")
    spec = importlib.util.find_spec(f"densafe.systems.{name}")
    if spec is None or spec.origin is None:
        raise InvalidInput(f"`system.name`: cannot find the source of {name!r}")
    return Path(spec.origin)


@dataclass(frozen=True, eq=False)
class System:
    """A loaded system module and where it came from.

    Attributes
    ----------
    module : module
    name : str
        The shipped name, or the file's stem.
    source : str
        ``densafe.systems.<name>`` or the absolute path of the user's file.
    robot : type of Robot or None
        The file's :class:`Robot` subclass; None for an old-style module of functions
        (which warns, :class:`OldSystemModuleWarning`).
    """

    module: ModuleType
    name: str
    source: str
    #: The module's :class:`Robot` subclass (None: an old-style module of functions).
    robot: type[Robot[Any]] | None = field(default=None, init=False, repr=False)
    _robots: dict[int, tuple[Any, Robot[Any]]] = field(default_factory=dict, init=False,
                                                       repr=False)
    _methods: dict[int, tuple[Robot[Any], dict[str, Any]]] = field(
        default_factory=dict, init=False, repr=False)

    def __post_init__(self) -> None:
        robot = _robot_class(self.module, self.source)
        if robot is not None:
            object.__setattr__(self, "robot", robot)
            return
        if not _shipped(self.file):
            warnings.warn(
                f"{self.file}: a system module of functions (Params, problem(params), "
                "u0(params), ...) is deprecated; define one subclass of densafe.Robot "
                "instead (see docs/tutorial.md)", OldSystemModuleWarning, stacklevel=3)
        missing = [a for a in REQUIRED if not hasattr(self.module, a)]
        if not (hasattr(self.module, "danger") or hasattr(self.module, "distance")):
            missing.append("danger or distance")
        if missing:
            raise InvalidInput(
                f"system {self.source}: the module lacks {', '.join(missing)} "
                "(see densafe.systems for what a system module exports)"
            )
        if not dataclasses.is_dataclass(self.module.Params):
            raise InvalidInput(f"system {self.source}: `Params` must be a dataclass")

    # ------------------------------------------------------------------ its source
    @property
    def file(self) -> str:
        """The module's source file (a shipped module's too)."""
        return str(getattr(self.module, "__file__", None) or self.source)

    @property
    def source_sha256(self) -> str:
        """The sha256 of the module's source file: for a user's file, of the bytes that
        were imported; for a shipped module, of its file."""
        sha = getattr(self.module, "__densafe_sha256__", None)
        if not isinstance(sha, str):
            sha = file_sha256(self.file)
            setattr(self.module, "__densafe_sha256__", sha)  # noqa: B010 - a module attribute
        return sha

    # ------------------------------------------------------------------ its parts
    @property
    def params_type(self) -> type:
        """``Params``: the module's, or the type argument of its ``Robot[Params]``."""
        return self.robot.params_type() if self.robot is not None else self.module.Params

    def instance(self, params: Any) -> Robot[Any]:
        """The module's :class:`Robot` for ``params`` (one per ``params`` object)."""
        cls = self.robot
        if cls is None:
            raise InvalidArgumentType(f"system {self.source} is an old-style module, not a Robot")
        hit = self._robots.get(id(params))
        if hit is not None and hit[0] is params:
            return hit[1]
        bot: Robot[Any] = self._factory(f"{cls.__name__}(params)", cls, params)
        if len(self._robots) >= _ROBOT_CACHE:
            self._robots.clear()
            self._methods.clear()
        self._robots[id(params)] = (params, bot)  # params kept alive: its id stays its own
        return bot

    def _bound(self, params: Any, name: str) -> Any:
        """``instance(params).name``, one object per robot: ``u0`` twice is one controller
        (the compiled verification engine recognizes the nominal by identity)."""
        bot = self.instance(params)
        cache = self._methods.setdefault(id(bot), (bot, {}))[1]
        if name not in cache:
            cache[name] = getattr(bot, name)
        return cache[name]

    def _part(self, name: str) -> tuple[Callable[..., Any], str, str] | None:
        """The part ``name`` as ``(function of params [and the part's arguments], its name,
        the name of the callable it returns)``; None when the module does not give it.

        An old-style module's part is its function ``name(params, ...)``; a
        :class:`Robot`'s, its method on ``instance(params)`` (a state function's, the bound
        method itself).
        """
        cls = self.robot
        if cls is None:
            f = getattr(self.module, name, None)
            return None if f is None else (f, f"{name}(params)", f"{name}(params)(x)")
        if name in _STATE_PARTS:
            if not cls.defines(name):
                return None
            return ((lambda params: self._bound(params, name)),
                    f"{cls.__name__}(params)", f"{cls.__name__}.{name}(x)")
        return ((lambda params, *args: getattr(self.instance(params), name)(*args)),
                f"{cls.__name__}.{_METHOD_LABELS[name]}", "")

    def _const(self, name: str, default: Any) -> Any:
        """A constant of the module (old style) or of its Robot class."""
        if self.robot is not None:
            v = getattr(self.robot, name)
            return default if v is None else v
        return getattr(self.module, name, default)

    @property
    def has_own_danger(self) -> bool:
        """Whether the module defines ``danger`` (not only ``distance``)."""
        return self._part("danger") is not None

    @property
    def has_distance(self) -> bool:
        return self._part("distance") is not None

    @property
    def state_keys(self) -> tuple[str, ...]:
        """``STATE_KEYS``: names of the states in ``[verify.robustness]`` (may be empty)."""
        return tuple(self._const("STATE_KEYS", ()))

    @property
    def barrier_degree(self) -> Any:
        """``BARRIER_DEGREE`` (None when not given)."""
        return self._const("BARRIER_DEGREE", None)

    def barrier(self, params: Any) -> Callable[[Any], Any] | None:
        """The module's control barrier function ``h`` (None without one)."""
        part = self._part("barrier")
        if part is None:
            return None
        f, label, inner = part
        return _guard(self._factory(label, f, params), self.file, inner)  # type: ignore[no-any-return]

    def _call(self, function: str, fn: Callable[..., Any], *args: Any,
              passthrough: tuple[type[BaseException], ...] = ()) -> Any:
        return call_user(self.file, function, fn, *args, passthrough=passthrough)

    def _factory(self, function: str, fn: Callable[..., Any], *args: Any) -> Any:
        """A module function of ``params``: a ValueError is a bad ``[system.params]`` (said
        with the file), anything else a bug."""
        try:
            return self._call(function, fn, *args, passthrough=(ValueError,))
        except ValueError as err:
            raise InvalidInput(f"system {self.file}: {function}: {err}") from err

    # ------------------------------------------------------------------ params
    @property
    def param_names(self) -> tuple[str, ...]:
        return tuple(f.name for f in dataclasses.fields(self.params_type) if f.init)

    def params(self, table: Mapping[str, Any] | None = None) -> Any:
        """``Params`` from a ``[system.params]`` table; unknown keys name the key."""
        tab = dict(table or {})
        names = self.param_names
        unknown = sorted(set(tab) - set(names))
        if unknown:
            raise InvalidInput(
                f"unknown key `system.params.{unknown[0]}` for system {self.name!r} "
                f"(allowed: {', '.join(names)})"
            )
        try:
            return call_user(self.file, "Params(...)", self.params_type,
                             passthrough=(TypeError, ValueError), **tab)
        except (TypeError, ValueError) as err:
            raise InvalidInput(f"`[system.params]` of {self.name!r}: {err}") from err

    # ------------------------------------------------------------------ parts
    def problem(self, params: Any) -> Any:
        """``problem(params)``, its callables guarded (:class:`UserCodeError`)."""
        from densafe.problem import ControlAffine, QuadraticCost, SafeControlProblem

        part = self._part("problem")
        assert part is not None
        fn, where, _ = part
        prob = self._factory(where, fn, params)
        if not isinstance(prob, SafeControlProblem):
            raise InvalidInput(f"system {self.file}: {where} must return a "
                             f"SafeControlProblem, got {type(prob).__name__}")
        f = self.file
        dyn = prob.dynamics
        if type(dyn) is ControlAffine:
            dyn = ControlAffine(_guard(dyn.drift, f, f"{where}.dynamics.drift"),
                                _guard(dyn.input_matrix, f, f"{where}.dynamics.input_matrix"))
        else:
            dyn = _guard(dyn, f, f"{where}.dynamics")
        cost = prob.cost
        if type(cost) is QuadraticCost:
            cost = QuadraticCost(R=cost.R,
                                 state_cost=_guard(cost.state_cost, f, f"{where}.cost.state_cost"),
                                 reference=_guard(cost.reference, f, f"{where}.cost.reference"))
        else:
            cost = _guard(cost, f, f"{where}.cost")
        return dataclasses.replace(prob, dynamics=dyn, cost=cost,
                                   danger=_guard(prob.danger, f, f"{where}.danger"),
                                   distance=_guard(prob.distance, f, f"{where}.distance"))

    def u0(self, params: Any) -> Callable[[Any], Any]:
        part = self._part("u0")
        assert part is not None
        f, label, inner = part
        return _guard(self._factory(label, f, params), self.file, inner)  # type: ignore[no-any-return]

    def distance(self, params: Any) -> Callable[[Any], Any] | None:
        part = self._part("distance")
        if part is None:
            return None
        f, label, inner = part
        return _guard(self._factory(label, f, params), self.file, inner)  # type: ignore[no-any-return]

    def danger(self, params: Any) -> Callable[[Any], Any]:
        part = self._part("danger")
        if part is not None:
            f, label, inner = part
            return _guard(self._factory(label, f, params), self.file, inner)  # type: ignore[no-any-return]
        dist = self.distance(params)
        assert dist is not None

        def inside(x: Any) -> Any:
            return np.asarray(dist(x)) < 0

        return inside

    def goal(self, params: Any) -> Callable[[Any], Any] | None:
        part = self._part("goal")
        if part is None:
            return None
        f, label, inner = part
        return _guard(self._factory(label, f, params), self.file, inner)  # type: ignore[no-any-return]

    def grid_margin(self, params: Any) -> float:
        """``grid_margin(params)``: how far ``problem().danger`` may reach beyond X_d."""
        part = self._part("grid_margin")
        if part is None:
            return 0.0
        f, label, _ = part
        v = self._factory(label, f, params)
        if isinstance(v, bool) or not isinstance(v, int | float) or not (
                math.isfinite(v) and v >= 0):
            raise InvalidInput(f"system {self.file}: {label} must return a "
                             f"non-negative number, got {v!r}")
        return float(v)

    @property
    def goal_mode(self) -> str:
        mode = str(self._const("GOAL", "final"))
        if mode not in ("final", "ever"):
            raise InvalidInput(f"system {self.source}: `GOAL` must be 'final' or 'ever'")
        return mode

    @property
    def periods(self) -> dict[int, float]:
        """``PERIODS``: the periodic state axes and their periods (empty without it)."""
        per = self._const("PERIODS", None)
        if per is None:
            return {}
        bad = ValueError(f"system {self.file}: `PERIODS` must map state indices to positive "
                         f"periods, e.g. {{2: 2 * math.pi}}, got {per!r}")
        if not isinstance(per, Mapping):
            raise bad
        out = {}
        for k, v in per.items():
            if isinstance(k, bool) or not isinstance(k, int) or k < 0 or isinstance(
                    v, bool) or not isinstance(v, int | float) or not (
                    math.isfinite(v) and v > 0):
                raise bad
            out[int(k)] = float(v)
        return out

    def compiled(self, params: Any) -> Any:
        part = self._part("compiled")
        return None if part is None else self._factory(part[1], part[0], params)

    def state_names(self, n: int) -> tuple[str, ...]:
        names = tuple(self._const("STATE_NAMES", ()))
        return names if len(names) == n else tuple(f"$x_{k}$" for k in range(n))

    def plot_axes(self, n: int) -> tuple[int, int]:
        ax = tuple(self._const("PLOT_AXES", (0, 1 if n > 1 else 0)))
        if len(ax) != 2 or not all(isinstance(a, int) and 0 <= a < n for a in ax):
            raise InvalidInput(f"system {self.source}: `PLOT_AXES` must be two state indices")
        return int(ax[0]), int(ax[1])

    def check(self, params: Any, supply: Any, grid: Any) -> None:
        """The module's ``check``: its ValueError is a bad scenario (a
        :class:`~densafe.errors.ScenarioError` with the message unchanged), any other
        exception a :class:`UserCodeError`."""
        part = self._part("check")
        if part is not None:
            label = part[1] if self.robot is not None else "check(params, supply, grid)"
            try:
                self._call(label, part[0], params, supply, grid, passthrough=(ValueError,))
            except ScenarioError:
                raise
            except ValueError as err:
                raise ScenarioError(str(err)) from err

    def figures(self, params: Any, runs: Mapping[str, Any], out_dir: Path) -> dict[str, Any]:
        """The system's extra figures, ``{file name: matplotlib Figure}`` (saved by the app)."""
        part = self._part("figures")
        if part is None:
            return {}
        label = part[1] if self.robot is not None else "figures(params, runs, out_dir)"
        figs = self._call(label, part[0], params, runs, out_dir)
        if not isinstance(figs, Mapping):
            raise UserCodeError(self.file, label, TypeError(
                f"it must return a dict of file name to Figure, got {type(figs).__name__}"))
        return dict(figs)

    # ------------------------------------------------------------------ cross-checks
    def probe(self, params: Any, problem: Any, x: Any) -> None:
        """Call the problem's and the module's callables once on the states ``x`` (n, N)
        and refuse a wrong type or shape, naming the function and the expected shape.

        Raises
        ------
        ValueError
            Naming the file, the function, the expected and the returned shape.
        UserCodeError
            An exception inside one of them.
        """
        from densafe.problem import ControlAffine, QuadraticCost

        n, N = x.shape
        lo, hi = problem.u_lo, problem.u_hi
        m = lo.size
        u = np.repeat((0.5 * (lo + hi))[:, None], N, axis=1)
        box = f"n = {n} states, m = {m} inputs of the box [u_lo, u_hi]"
        chk = _Returns(self.file, box)
        where = "problem(params)"
        dyn, cost = problem.dynamics, problem.cost
        if isinstance(dyn, ControlAffine):
            chk(f"{where}.dynamics.drift(x)", dyn.drift(x), (n, N), lead=1)
            chk(f"{where}.dynamics.input_matrix(x)", dyn.input_matrix(x), (n, m, N), lead=2)
        chk(f"{where}.dynamics(x, u)", dyn(x, u), (n, N), lead=1)
        if isinstance(cost, QuadraticCost):
            if cost.n_inputs != m:
                raise InvalidInput(f"system {self.file}: {where}.cost.R is "
                                 f"{cost.n_inputs}x{cost.n_inputs}, expected {m}x{m} ({box})")
            if cost.state_cost is not None:
                chk(f"{where}.cost.state_cost(x)", cost.state_cost(x), (N,), lead=0)
            if cost.reference is not None:
                chk(f"{where}.cost.reference(x)", cost.reference(x), (m, N), flat=m == 1)
        chk(f"{where}.cost(x, u)", cost(x, u), (N,), lead=0)
        chk(f"{where}.danger(x)", problem.danger(x), (N,), kind="bool")
        if problem.distance is not None:
            chk(f"{where}.distance(x)", problem.distance(x), (N,), kind="distance")
        u0 = self._part("u0")
        assert u0 is not None
        chk(u0[2], self.u0(params)(x), (m, N), flat=m == 1)
        for name, kind in (("danger", "bool"), ("distance", "distance"), ("goal", "bool")):
            part = self._part(name)
            if part is not None:
                fn = getattr(self, name)(params)
                chk(part[2], fn(x), (N,), kind=kind)

    def check_danger_sets(self, params: Any, problem: Any, grid: Any, states: Any) -> None:
        """Cross-check the two definitions of ``X_d`` on the grid nodes and on ``states``.

        Synthesis avoids ``problem(params).danger`` (with any grid margin); verification
        judges runs by the exact ``X_d``: the module's ``danger``, else ``distance < 0``.
        With ``tol`` a rounding tolerance and ``d = distance(params)(x)``, the rule is:

        - the module's ``danger(x)`` equals ``d < 0`` wherever ``|d| > tol``;
        - ``problem().danger`` holds every point of ``X_d`` (where ``d < -tol`` if there is
          a distance, everywhere otherwise): synthesis must avoid all that is verified;
        - ``problem().danger`` holds no point with ``d >= grid_margin(params) + tol``: it may
          be larger than ``X_d`` by the module's grid margin only;
        - ``problem().distance``, when given, is negative exactly where ``d`` is
          (``|d| > tol``).

        Raises
        ------
        ValueError
            Naming the file, the two definitions and a state where they disagree.
        """
        exact = self.danger(params)
        dist = self.distance(params)
        own_danger = self.has_own_danger
        margin = self.grid_margin(params)
        chunks: list[np.ndarray] = [np.asarray(states, dtype=float)]
        rows = max(1, int(2**20 // max(1, grid.size // grid.shape[0])))
        for a in range(0, grid.shape[0], rows):
            chunks.append(grid.points(slice(a, a + rows)).reshape(grid.ndim, -1))
        f = self.file
        for x in chunks:
            P = np.asarray(problem.danger(x), dtype=bool).reshape(-1)
            E = np.asarray(exact(x), dtype=bool).reshape(-1)
            if dist is None:
                _disagree(f, x, E & ~P, "a state in X_d (danger(params)) is not in "
                          "problem(params).danger: synthesis would not avoid what "
                          "verification checks")
                continue
            d = np.asarray(dist(x), dtype=float).reshape(-1)
            if np.isnan(d).any():
                _disagree(f, x, np.isnan(d), "distance(params)(x) is NaN")
            fin = np.abs(d[np.isfinite(d)])
            tol = 1e-9 * max(1.0, float(fin.max()) if fin.size else 1.0, margin)
            clear = np.abs(d) > tol
            if own_danger:
                _disagree(f, x, clear & (E != (d < 0)), "danger(params) and distance(params) "
                          "disagree (danger(x) must equal distance(x) < 0)", d)
            _disagree(f, x, (d < -tol) & ~P, "a state in X_d (distance(params) < 0) is not "
                      "in problem(params).danger: synthesis would not avoid what verification "
                      "checks", d)
            _disagree(f, x, P & (d >= margin + tol), "problem(params).danger holds a state "
                      f"beyond the grid margin {margin:g} of X_d (distance(params) >= "
                      f"{margin:g}; a module declares its margin in grid_margin(params)): "
                      "verification would not check what synthesis avoids", d)
            if problem.distance is not None:
                pd = np.asarray(problem.distance(x), dtype=float).reshape(-1)
                _disagree(f, x, clear & (np.abs(pd) > tol) & ((pd < 0) != (d < 0)),
                          "problem(params).distance and distance(params) disagree on X_d", d)


def _disagree(file: str, x: np.ndarray, bad: np.ndarray, what: str,
              d: np.ndarray | None = None) -> None:
    if not bad.any():
        return
    i = int(np.flatnonzero(bad)[0])
    state = np.array2string(x[:, i], precision=4, separator=", ")
    dd = "" if d is None else f", distance {d[i]:.4g}"
    raise InvalidInput(f"system {file}: two definitions of the danger set X_d disagree: {what} "
                     f"(at x = {state}{dd}; {int(bad.sum())} of {bad.size} states checked)")


class _Returns:
    """Checks of what a module's callable returned (type, shape, values)."""

    def __init__(self, file: str, box: str) -> None:
        self.file, self.box = file, box

    def __call__(self, function: str, out: Any, shape: tuple[int, ...], *, lead: int | None = None,
                 kind: str = "number", flat: bool = False) -> None:
        want = "a bool array" if kind == "bool" else "numbers"
        try:
            a = np.asarray(out)
        except Exception:  # noqa: BLE001 - a ragged or exotic return: said below
            a = np.asarray(None)
        fail = (f"system {self.file}: {function} must return {want} of shape "
                f"{shape} ({self.box}; N = {shape[-1]} states)")
        if a.dtype.kind not in "biuf" or (kind == "bool" and a.dtype.kind not in "b"):
            got = type(out).__name__ if a.dtype.kind not in "biuf" else f"dtype {a.dtype}"
            raise InvalidInput(f"{fail}, got {got}" + (" (compare, e.g. d(x) < 0)" if kind ==
                                                     "bool" else ""))
        ok = a.shape == shape or (flat and a.shape == shape[1:])
        if not ok and lead is not None and a.ndim == len(shape):
            ok = a.shape[:lead] == shape[:lead] and all(
                s in (1, t) for s, t in zip(a.shape[lead:], shape[lead:], strict=True))
        if not ok:
            raise InvalidInput(f"{fail}, got shape {a.shape}")
        if kind == "number" and not np.all(np.isfinite(a)):
            raise InvalidInput(f"system {self.file}: {function} is not finite at states of the "
                             f"supply (NaN or inf)")
        if kind == "distance" and np.isnan(a).any():
            raise InvalidInput(f"system {self.file}: {function} is NaN at states of the supply")


def load_system(name: str | None = None, file: str | Path | None = None, *,
                sha256: str | None = None) -> System:
    """A shipped system by ``name``, or a user's module from ``file`` (exactly one).

    A user's file is read once, hashed (:attr:`System.source_sha256`) and those bytes are
    executed; a module is cached per path and content. With ``sha256``, a source whose
    sha256 differs is refused before anything of it runs (a shipped module: before it is
    imported).

    Raises
    ------
    ValueError
        Unknown name, missing file, or a module that lacks a required export.
    UserCodeError
        The file raised while it was imported (``SystemExit`` included).
    """
    if (name is None) == (file is None):
        raise InvalidInput("`[system]` needs exactly one of `name` and `file`")
    if name is not None:
        if name not in SHIPPED_SYSTEMS:
            raise InvalidInput(
                f"`system.name`: unknown system {name!r} (shipped: {', '.join(SHIPPED_SYSTEMS)};"
                " a system of your own goes in `system.file`)"
            )
        if sha256 is not None and file_sha256(shipped_source(name)) != sha256:
            raise InvalidInput(f"{shipped_source(name)}: the shipped system {name!r} is not the "
                             "source the run was computed with (its sha256 differs)")
        mod = importlib.import_module(f"densafe.systems.{name}")
        return System(mod, name, f"densafe.systems.{name}")
    p = Path(str(file)).expanduser().resolve()
    if not p.is_file():
        raise InvalidInput(f"`system.file`: no such file {str(p)!r}")
    try:
        data = p.read_bytes()
    except OSError as err:
        raise InvalidInput(f"`system.file`: cannot read {str(p)!r}: {err.strerror}") from err
    sha = hashlib.sha256(data).hexdigest()
    if sha256 is not None and sha != sha256:
        raise InvalidInput(f"{p}: the system file is not the one the run was computed with (its "
                         f"sha256 is {sha[:12]}..., the run's {sha256[:12]}...); nothing of it "
                         "was run")
    mod_name = f"densafe_user_system_{p.stem}_{abs(hash(str(p))):x}_{sha[:16]}"
    if mod_name in sys.modules:
        return System(sys.modules[mod_name], p.stem, str(p))
    spec = importlib.util.spec_from_file_location(mod_name, p)
    if spec is None:
        raise InvalidInput(f"`system.file`: cannot import {str(p)!r}")
    mod = importlib.util.module_from_spec(spec)
    mod.__densafe_sha256__ = sha  # type: ignore[attr-defined]
    sys.modules[mod_name] = mod  # dataclasses look their module up here
    try:
        code = call_user(str(p), "importing it", compile, data, str(p), "exec")
        call_user(str(p), "importing it", exec, code, mod.__dict__)
    except BaseException:
        del sys.modules[mod_name]
        raise
    return System(mod, p.stem, str(p))


def params_to_dict(params: Any) -> dict[str, Any]:
    """A ``Params`` instance as the JSON-able ``[system.params]`` table."""

    def plain(v: Any) -> Any:
        if dataclasses.is_dataclass(v) and not isinstance(v, type):
            return {f.name: plain(getattr(v, f.name)) for f in dataclasses.fields(v)}
        if isinstance(v, Mapping):
            return {str(k): plain(x) for k, x in v.items()}
        if isinstance(v, tuple | list):
            return [plain(x) for x in v]
        if isinstance(v, np.ndarray):
            return v.tolist()
        if isinstance(v, np.generic):
            return v.item()
        return v

    return {f.name: plain(getattr(params, f.name)) for f in dataclasses.fields(params) if f.init}
