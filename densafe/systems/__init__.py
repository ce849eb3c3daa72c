"""Concrete systems: one module per robot, and the loader that reads any such module.

A **system module** (shipped here, or a user's own ``.py`` file) exports:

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
    Cross-checks against the scenario (raise ValueError naming the key).
"""

from __future__ import annotations

import dataclasses
import importlib
import importlib.util
import pkgutil
import sys
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np

__all__ = ["SHIPPED_SYSTEMS", "System", "load_system", "params_to_dict"]

_NOT_SYSTEMS = ("toy",)  # Fig. 3's density example: a closed loop, not a control problem
#: The systems shipped in this package, by name: its modules.
SHIPPED_SYSTEMS: tuple[str, ...] = tuple(sorted(
    m.name for m in pkgutil.iter_modules(__path__)
    if not m.name.startswith("_") and m.name not in _NOT_SYSTEMS))
REQUIRED = ("Params", "problem", "u0")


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
    """

    module: ModuleType
    name: str
    source: str

    def __post_init__(self) -> None:
        missing = [a for a in REQUIRED if not hasattr(self.module, a)]
        if not (hasattr(self.module, "danger") or hasattr(self.module, "distance")):
            missing.append("danger or distance")
        if missing:
            raise ValueError(
                f"system {self.source}: the module lacks {', '.join(missing)} "
                "(see densafe.systems for what a system module exports)"
            )
        if not dataclasses.is_dataclass(self.module.Params):
            raise ValueError(f"system {self.source}: `Params` must be a dataclass")

    # ------------------------------------------------------------------ params
    @property
    def param_names(self) -> tuple[str, ...]:
        return tuple(f.name for f in dataclasses.fields(self.module.Params) if f.init)

    def params(self, table: Mapping[str, Any] | None = None) -> Any:
        """``Params`` from a ``[system.params]`` table; unknown keys name the key."""
        tab = dict(table or {})
        names = self.param_names
        unknown = sorted(set(tab) - set(names))
        if unknown:
            raise ValueError(
                f"unknown key `system.params.{unknown[0]}` for system {self.name!r} "
                f"(allowed: {', '.join(names)})"
            )
        try:
            return self.module.Params(**tab)
        except (TypeError, ValueError) as err:
            raise ValueError(f"`[system.params]` of {self.name!r}: {err}") from err

    # ------------------------------------------------------------------ parts
    def problem(self, params: Any) -> Any:
        return self.module.problem(params)

    def u0(self, params: Any) -> Callable[[Any], Any]:
        return self.module.u0(params)  # type: ignore[no-any-return]

    def distance(self, params: Any) -> Callable[[Any], Any] | None:
        f = getattr(self.module, "distance", None)
        return None if f is None else f(params)

    def danger(self, params: Any) -> Callable[[Any], Any]:
        f = getattr(self.module, "danger", None)
        if f is not None:
            return f(params)  # type: ignore[no-any-return]
        dist = self.distance(params)
        assert dist is not None

        def inside(x: Any) -> Any:
            return np.asarray(dist(x)) < 0

        return inside

    def goal(self, params: Any) -> Callable[[Any], Any] | None:
        f = getattr(self.module, "goal", None)
        return None if f is None else f(params)

    @property
    def goal_mode(self) -> str:
        mode = str(getattr(self.module, "GOAL", "final"))
        if mode not in ("final", "ever"):
            raise ValueError(f"system {self.source}: `GOAL` must be 'final' or 'ever'")
        return mode

    def compiled(self, params: Any) -> Any:
        f = getattr(self.module, "compiled", None)
        return None if f is None else f(params)

    def state_names(self, n: int) -> tuple[str, ...]:
        names = tuple(getattr(self.module, "STATE_NAMES", ()))
        return names if len(names) == n else tuple(f"$x_{k}$" for k in range(n))

    def plot_axes(self, n: int) -> tuple[int, int]:
        ax = tuple(getattr(self.module, "PLOT_AXES", (0, 1 if n > 1 else 0)))
        if len(ax) != 2 or not all(isinstance(a, int) and 0 <= a < n for a in ax):
            raise ValueError(f"system {self.source}: `PLOT_AXES` must be two state indices")
        return int(ax[0]), int(ax[1])

    def check(self, params: Any, supply: Any, grid: Any) -> None:
        f = getattr(self.module, "check", None)
        if f is not None:
            f(params, supply, grid)

    def figures(self, params: Any, runs: Mapping[str, Any], out_dir: Path) -> dict[str, Any]:
        """The system's extra figures, ``{file name: matplotlib Figure}`` (saved by the app)."""
        f = getattr(self.module, "figures", None)
        return {} if f is None else dict(f(params, runs, out_dir))


def load_system(name: str | None = None, file: str | Path | None = None) -> System:
    """A shipped system by ``name``, or a user's module from ``file`` (exactly one).

    Raises
    ------
    ValueError
        Unknown name, missing file, a file that fails to import, or a module that lacks
        a required export.
    """
    if (name is None) == (file is None):
        raise ValueError("`[system]` needs exactly one of `name` and `file`")
    if name is not None:
        if name not in SHIPPED_SYSTEMS:
            raise ValueError(
                f"`system.name`: unknown system {name!r} (shipped: {', '.join(SHIPPED_SYSTEMS)};"
                " a system of your own goes in `system.file`)"
            )
        mod = importlib.import_module(f"densafe.systems.{name}")
        return System(mod, name, f"densafe.systems.{name}")
    p = Path(str(file)).expanduser().resolve()
    if not p.is_file():
        raise ValueError(f"`system.file`: no such file {str(p)!r}")
    mod_name = f"densafe_user_system_{p.stem}_{abs(hash(str(p))):x}"
    if mod_name in sys.modules:
        return System(sys.modules[mod_name], p.stem, str(p))
    spec = importlib.util.spec_from_file_location(mod_name, p)
    if spec is None or spec.loader is None:
        raise ValueError(f"`system.file`: cannot import {str(p)!r}")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[mod_name] = mod  # dataclasses look their module up here
    try:
        spec.loader.exec_module(mod)
    except Exception as err:
        del sys.modules[mod_name]
        raise ValueError(f"`system.file`: importing {str(p)!r} failed: "
                         f"{type(err).__name__}: {err}") from err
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
