"""TOML scenarios, loaded into frozen, validated dataclasses (one field per TOML key).

The shipped scenario is ``densafe/scenarios/segway.toml`` (Sec. V). Every section of the file
maps one-to-one onto a dataclass below; unknown or missing keys raise :class:`ValueError`
naming ``section.key``.

Examples
--------
>>> from densafe.scenario import load_scenario
>>> sc = load_scenario()
>>> sc.grid().size
148176
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from functools import cached_property
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from densafe.grid import Grid
from densafe.problem import ControlAffine, QuadraticCost, as_input_box
from densafe.systems.segway import (
    MODELS,
    LegacyController,
    Obstacle,
    SegwayParams,
    in_danger,
    pole_tip,
    segway_dynamics,
)

__all__ = [
    "ModelConfig",
    "LegacyConfig",
    "DangerConfig",
    "InputConfig",
    "SupplyConfig",
    "GridConfig",
    "SynthesisConfig",
    "VerifyConfig",
    "SegwayScenario",
    "load_scenario",
    "default_scenario_path",
    "tip_in_obstacle_probability",
]

Array = NDArray[np.float64]
N_STATES = 4
GRID_SIZE = 148176  # the paper's grid (Sec. IV); informative, not enforced
X0_OBSTACLE_TOL = 1e-4  # largest phi_+ probability of starting with the tip in the obstacle


def _fail(section: str, key: str, msg: str) -> ValueError:
    return ValueError(f"`{section}.{key}` {msg}")


def _num(
    section: str, key: str, val: Any, *, positive: bool = False, nonneg: bool = False
) -> float:
    if isinstance(val, bool) or not isinstance(val, int | float):
        raise _fail(section, key, f"must be a number, got {val!r}")
    x = float(val)
    if not math.isfinite(x):
        raise _fail(section, key, f"must be finite, got {val!r}")
    if positive and not x > 0:
        raise _fail(section, key, f"must be positive, got {val!r}")
    if nonneg and x < 0:
        raise _fail(section, key, f"must be non-negative, got {val!r}")
    return x


def _int(section: str, key: str, val: Any, *, minimum: int = 0) -> int:
    if isinstance(val, bool) or not isinstance(val, int):
        raise _fail(section, key, f"must be an integer, got {val!r}")
    if val < minimum:
        raise _fail(section, key, f"must be at least {minimum}, got {val!r}")
    return int(val)


def _vec(section: str, key: str, val: Any, n: int) -> tuple[float, ...]:
    try:
        a = np.asarray(val, dtype=float)
    except (TypeError, ValueError) as err:
        raise _fail(section, key, f"must be a list of {n} numbers, got {val!r}") from err
    if a.shape != (n,):
        raise _fail(section, key, f"must be a list of {n} numbers, got {val!r}")
    if not np.all(np.isfinite(a)):
        raise _fail(section, key, f"must be finite, got {val!r}")
    return tuple(float(v) for v in a)


class _Section:
    """Mixin: build from a TOML table, rejecting unknown and missing keys."""

    SECTION = ""

    @classmethod
    def from_dict(cls, table: Mapping[str, Any]) -> Any:
        if not isinstance(table, Mapping):
            raise ValueError(f"`[{cls.SECTION}]` must be a table, got {table!r}")
        names = [f.name for f in dataclasses.fields(cls) if f.init]  # type: ignore[arg-type]
        unknown = sorted(set(table) - set(names))
        if unknown:
            raise ValueError(
                f"unknown key `{cls.SECTION}.{unknown[0]}` in section [{cls.SECTION}] "
                f"(allowed: {', '.join(names)})"
            )
        missing = [k for k in names if k not in table]
        if missing:
            raise ValueError(f"missing value `{cls.SECTION}.{missing[0]}` in [{cls.SECTION}]")
        return cls(**dict(table))

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for f in dataclasses.fields(self):  # type: ignore[arg-type]
            v = getattr(self, f.name)
            out[f.name] = list(v) if isinstance(v, tuple) else v
        return out


@dataclass(frozen=True)
class ModelConfig(_Section):
    """``[model]``: which form of eq. (24), and the platform constants (see SegwayParams)."""

    SECTION = "model"
    model: str
    M: float
    m: float
    l: float
    r: float
    J_e: float
    g: float

    def __post_init__(self) -> None:
        if self.model not in MODELS:
            raise _fail("model", "model", f"must be one of {MODELS}, got {self.model!r}")
        for k in ("M", "m", "l", "r", "J_e", "g"):
            object.__setattr__(self, k, _num("model", k, getattr(self, k), positive=True))


@dataclass(frozen=True)
class LegacyConfig(_Section):
    """``[legacy]``: LQR weights (``Q`` diagonal, scalar ``R``), ``eta`` and ``s_des`` (eq. 25)."""

    SECTION = "legacy"
    Q: tuple[float, ...]
    R: float
    eta: float
    s_des: float

    def __post_init__(self) -> None:
        Q = _vec("legacy", "Q", self.Q, N_STATES)
        if any(q < 0 for q in Q) or not any(q > 0 for q in Q):
            raise _fail("legacy", "Q", f"must be non-negative and not all zero, got {self.Q!r}")
        object.__setattr__(self, "Q", Q)
        object.__setattr__(self, "R", _num("legacy", "R", self.R, positive=True))
        object.__setattr__(self, "eta", _num("legacy", "eta", self.eta, positive=True))
        object.__setattr__(self, "s_des", _num("legacy", "s_des", self.s_des))


@dataclass(frozen=True)
class DangerConfig(_Section):
    """``[danger]``: pole geometry and the danger set of eq. (27), and the grid margin."""

    SECTION = "danger"
    L: float
    theta0: float
    obstacle_center: tuple[float, ...]
    obstacle_radius: float
    theta_max: float
    margin: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "L", _num("danger", "L", self.L, positive=True))
        object.__setattr__(self, "theta0", _num("danger", "theta0", self.theta0))
        object.__setattr__(
            self, "obstacle_center", _vec("danger", "obstacle_center", self.obstacle_center, 2)
        )
        r = _num("danger", "obstacle_radius", self.obstacle_radius, positive=True)
        object.__setattr__(self, "obstacle_radius", r)
        tm = _num("danger", "theta_max", self.theta_max, positive=True)
        if tm >= math.pi / 2:
            raise _fail("danger", "theta_max", f"must be below pi/2, got {self.theta_max!r}")
        object.__setattr__(self, "theta_max", tm)
        object.__setattr__(self, "margin", _num("danger", "margin", self.margin, nonneg=True))


@dataclass(frozen=True)
class InputConfig(_Section):
    """``[input]``: the torque box ``U = [u_lo, u_hi]`` (N m)."""

    SECTION = "input"
    u_lo: float
    u_hi: float

    def __post_init__(self) -> None:
        lo = _num("input", "u_lo", self.u_lo)
        hi = _num("input", "u_hi", self.u_hi)
        if not lo < hi:
            raise _fail("input", "u_lo", f"must be below `input.u_hi`, got {lo} >= {hi}")
        object.__setattr__(self, "u_lo", lo)
        object.__setattr__(self, "u_hi", hi)


@dataclass(frozen=True)
class SupplyConfig(_Section):
    """``[supply]``: ``phi_+ = nu N(mu, diag(Sigma))`` truncated to ``X0 = [X0_lo, X0_hi]``."""

    SECTION = "supply"
    X0_lo: tuple[float, ...]
    X0_hi: tuple[float, ...]
    mu: tuple[float, ...]
    Sigma: tuple[float, ...]
    nu: float

    def __post_init__(self) -> None:
        for k in ("X0_lo", "X0_hi", "mu", "Sigma"):
            object.__setattr__(self, k, _vec("supply", k, getattr(self, k), N_STATES))
        if any(a >= b for a, b in zip(self.X0_lo, self.X0_hi, strict=True)):
            raise _fail("supply", "X0_lo", "must be below `supply.X0_hi` on every axis")
        if any(s <= 0 for s in self.Sigma):
            raise _fail("supply", "Sigma", f"(the diagonal) must be positive, got {self.Sigma}")
        object.__setattr__(self, "nu", _num("supply", "nu", self.nu, positive=True))


@dataclass(frozen=True)
class GridConfig(_Section):
    """``[grid]``: box and nodes per axis of the HJB grid."""

    SECTION = "grid"
    lo: tuple[float, ...]
    hi: tuple[float, ...]
    shape: tuple[int, ...]

    def __post_init__(self) -> None:
        object.__setattr__(self, "lo", _vec("grid", "lo", self.lo, N_STATES))
        object.__setattr__(self, "hi", _vec("grid", "hi", self.hi, N_STATES))
        if any(a >= b for a, b in zip(self.lo, self.hi, strict=True)):
            raise _fail("grid", "lo", "must be below `grid.hi` on every axis")
        shp = self.shape
        if not isinstance(shp, list | tuple) or len(shp) != N_STATES:
            raise _fail("grid", "shape", f"must be a list of {N_STATES} integers, got {shp!r}")
        object.__setattr__(
            self, "shape", tuple(_int("grid", "shape", s, minimum=2) for s in shp)
        )


@dataclass(frozen=True)
class SynthesisConfig(_Section):
    """``[synthesis]``: Algorithm 1 and KDE settings (eqs. 21-23); ``horizon`` in seconds."""

    SECTION = "synthesis"
    kappa: float
    alpha: float
    rho_max: float
    eps: float
    max_iter: int
    bandwidth: float
    t_s: float
    N: int
    horizon: float
    seed: int

    def __post_init__(self) -> None:
        s = "synthesis"
        object.__setattr__(self, "kappa", _num(s, "kappa", self.kappa, positive=True))
        object.__setattr__(self, "alpha", _num(s, "alpha", self.alpha, positive=True))
        object.__setattr__(self, "rho_max", _num(s, "rho_max", self.rho_max, nonneg=True))
        object.__setattr__(self, "eps", _num(s, "eps", self.eps, positive=True))
        object.__setattr__(self, "max_iter", _int(s, "max_iter", self.max_iter, minimum=1))
        object.__setattr__(self, "bandwidth", _num(s, "bandwidth", self.bandwidth, positive=True))
        object.__setattr__(self, "t_s", _num(s, "t_s", self.t_s, positive=True))
        object.__setattr__(self, "N", _int(s, "N", self.N, minimum=1))
        object.__setattr__(self, "horizon", _num(s, "horizon", self.horizon, positive=True))
        object.__setattr__(self, "seed", _int(s, "seed", self.seed))


@dataclass(frozen=True)
class VerifyConfig(_Section):
    """``[verify]``: Monte Carlo check settings (RK4 step ``dt`` at most 1 ms)."""

    SECTION = "verify"
    dt: float
    samples: int
    seed: int

    def __post_init__(self) -> None:
        dt = _num("verify", "dt", self.dt, positive=True)
        if dt > 1e-3:
            raise _fail("verify", "dt", f"must be at most 1e-3 s, got {dt}")
        object.__setattr__(self, "dt", dt)
        object.__setattr__(self, "samples", _int("verify", "samples", self.samples, minimum=1))
        object.__setattr__(self, "seed", _int("verify", "seed", self.seed))


_SECTIONS: dict[str, type[_Section]] = {
    "model": ModelConfig,
    "legacy": LegacyConfig,
    "danger": DangerConfig,
    "input": InputConfig,
    "supply": SupplyConfig,
    "grid": GridConfig,
    "synthesis": SynthesisConfig,
    "verify": VerifyConfig,
}

# theta values of X0 at which the obstacle check is made (ends included)
_N_THETA_CHECK = 201


@dataclass(frozen=True, eq=False)
class SegwayScenario:
    """The Segway problem of Sec. V: one field per TOML section.

    Cross-section checks in ``__post_init__``:

    - ``grid`` contains the box ``X0`` (``grid.lo <= X0_lo`` and ``X0_hi <= grid.hi``);
    - the obstacle does not cover ``X0``: the probability under the normalized ``phi_+``
      that an initial state's pole tip lies in the disc (:meth:`x0_obstacle_probability`)
      must not exceed ``X0_OBSTACLE_TOL = 1e-4``. (``X0``'s ``s`` range spans the whole path,
      so any obstacle over the path meets *some* state of ``X0``; what matters is the mass.)
      Likewise ``theta_max`` must exceed ``|theta|`` on ``X0``;
    - ``s_des`` lies inside the grid.
    """

    model: ModelConfig
    legacy: LegacyConfig
    danger: DangerConfig
    input: InputConfig
    supply_config: SupplyConfig
    grid_config: GridConfig
    synthesis: SynthesisConfig
    verify: VerifyConfig
    source: str = field(default="<dict>", compare=False)

    def __post_init__(self) -> None:
        g, s = self.grid_config, self.supply_config
        for k in range(N_STATES):
            if g.lo[k] > s.X0_lo[k] or g.hi[k] < s.X0_hi[k]:
                raise _fail(
                    "grid", "lo" if g.lo[k] > s.X0_lo[k] else "hi",
                    f"must contain X0 = [supply.X0_lo, supply.X0_hi]; axis {k}: grid "
                    f"[{g.lo[k]}, {g.hi[k]}] vs X0 [{s.X0_lo[k]}, {s.X0_hi[k]}]",
                )
        if not g.lo[0] <= self.legacy.s_des <= g.hi[0]:
            raise _fail(
                "legacy", "s_des", f"must lie in the grid's s range, got {self.legacy.s_des}"
            )
        th_abs = max(abs(s.X0_lo[2]), abs(s.X0_hi[2]))
        if self.danger.theta_max <= th_abs:
            raise _fail(
                "danger", "theta_max", f"must exceed |theta| on X0 ({th_abs}), got "
                f"{self.danger.theta_max}",
            )
        prob = self.x0_obstacle_probability()
        if prob > X0_OBSTACLE_TOL:
            raise _fail(
                "danger", "obstacle_center",
                f"(with `danger.obstacle_radius`) puts the obstacle over X0: the pole tip "
                f"starts inside it with probability {prob:.3g} under phi_+ "
                f"(more than {X0_OBSTACLE_TOL:g})",
            )

    # ------------------------------------------------------------------ loading
    @classmethod
    def from_dict(cls, data: Mapping[str, Any], source: str = "<dict>") -> SegwayScenario:
        """Build from a parsed TOML document (``{section: {key: value}}``)."""
        unknown = sorted(set(data) - set(_SECTIONS))
        if unknown:
            raise ValueError(
                f"unknown section `[{unknown[0]}]` (allowed: {', '.join(_SECTIONS)})"
            )
        missing = [k for k in _SECTIONS if k not in data]
        if missing:
            raise ValueError(f"missing section `[{missing[0]}]`")
        parts = {k: c.from_dict(data[k]) for k, c in _SECTIONS.items()}
        return cls(
            model=parts["model"], legacy=parts["legacy"], danger=parts["danger"],
            input=parts["input"], supply_config=parts["supply"], grid_config=parts["grid"],
            synthesis=parts["synthesis"], verify=parts["verify"], source=source,
        )

    def to_toml_dict(self) -> dict[str, dict[str, Any]]:
        """The TOML document as nested dicts (round-trips through :meth:`from_dict`)."""
        return {
            "model": self.model.to_dict(), "legacy": self.legacy.to_dict(),
            "danger": self.danger.to_dict(), "input": self.input.to_dict(),
            "supply": self.supply_config.to_dict(), "grid": self.grid_config.to_dict(),
            "synthesis": self.synthesis.to_dict(), "verify": self.verify.to_dict(),
        }

    def replace(self, **sections: Mapping[str, Any]) -> SegwayScenario:
        """A copy with some keys changed, e.g. ``sc.replace(danger={"margin": 0.0})``."""
        doc = self.to_toml_dict()
        for name, upd in sections.items():
            if name not in doc:
                raise ValueError(f"unknown section `[{name}]`")
            doc[name] = {**doc[name], **dict(upd)}
        return SegwayScenario.from_dict(doc, source=self.source)

    # ------------------------------------------------------------------ builders
    @cached_property
    def params(self) -> SegwayParams:
        """Physical constants, pole included."""
        m, d = self.model, self.danger
        return SegwayParams(M=m.M, m=m.m, l=m.l, r=m.r, J_e=m.J_e, g=m.g, L=d.L, theta0=d.theta0)

    @cached_property
    def obstacle(self) -> Obstacle:
        c = self.danger.obstacle_center
        return Obstacle(center=(c[0], c[1]), radius=self.danger.obstacle_radius)

    def grid(self) -> Grid:
        """The HJB grid of ``[grid]``."""
        g = self.grid_config
        return Grid(g.lo, g.hi, g.shape)

    def dynamics(self) -> ControlAffine:
        """Eq. (24) (``model.model`` selects the printed or the Lagrangian form)."""
        return segway_dynamics(self.params, self.model.model)

    @cached_property
    def _legacy(self) -> LegacyController:
        lg = self.legacy
        return LegacyController.from_lqr(
            np.diag(lg.Q), [[lg.R]], eta=lg.eta, s_des=lg.s_des, params=self.params,
            model=self.model.model,
        )

    def legacy_controller(self) -> LegacyController:
        """The legacy controller ``u0`` of eq. (25), gains from the CARE."""
        return self._legacy

    def cost(self) -> QuadraticCost:
        """Eq. (26): ``C(x, u) = ||u - u0(x)||^2``."""
        return QuadraticCost(R=np.eye(1), reference=self._legacy)

    def input_box(self) -> tuple[Array, Array]:
        """``(u_lo, u_hi)`` as arrays of shape (1,)."""
        return as_input_box([self.input.u_lo], [self.input.u_hi])

    def in_danger(self, x: ArrayLike, margin: float = 0.0) -> NDArray[np.bool_]:
        """Membership of ``X_d`` (eq. 27) for states ``x`` of shape ``(4, *b)``."""
        return in_danger(x, self.obstacle, self.danger.theta_max, margin=margin, params=self.params)

    def danger_mask(self, grid: Grid | None = None) -> NDArray[np.bool_]:
        """``X_d`` on the nodes of ``grid`` (default: :meth:`grid`), inflated by ``margin``.

        Returns
        -------
        ndarray of bool, shape ``grid.shape``
        """
        g = self.grid() if grid is None else grid
        if g.ndim != N_STATES:
            raise ValueError(f"`grid` must be 4-D, got {g.ndim}-D")
        return self.in_danger(g.points(), margin=self.danger.margin)

    def supply(self) -> Any:
        """``phi_+``: a :class:`densafe.supply.TruncatedGaussian` on ``X0``."""
        from densafe.supply import TruncatedGaussian

        s = self.supply_config
        return TruncatedGaussian(
            mean=s.mu, cov=np.diag(s.Sigma), lo=s.X0_lo, hi=s.X0_hi, intensity=s.nu
        )

    @property
    def horizon(self) -> float:
        """Horizon of the verification runs (s)."""
        return self.synthesis.horizon

    def x0_obstacle_probability(self) -> float:
        """Probability under the normalized ``phi_+`` that an initial tip is in the obstacle.

        See :func:`tip_in_obstacle_probability`.
        """
        return tip_in_obstacle_probability(self.supply_config, self.danger, self.params)

    # ------------------------------------------------------------------ export
    def to_json_dict(self) -> dict[str, Any]:
        """Flat JSON-able summary (``Sigma`` is the covariance diagonal, ``K`` eq. 25's gains)."""
        md, lg, d, s = self.model, self.legacy, self.danger, self.supply_config
        sy = self.synthesis
        return {
            "model": md.model, "M": md.M, "m": md.m, "l": md.l, "r": md.r, "J_e": md.J_e,
            "g": md.g, "L": d.L, "theta0": d.theta0, "obstacle_center": list(d.obstacle_center),
            "obstacle_radius": d.obstacle_radius, "theta_max": d.theta_max, "margin": d.margin,
            "s_des": lg.s_des, "K": self._legacy.K.tolist(), "Q": list(lg.Q), "R": lg.R,
            "eta": lg.eta, "u_lo": self.input.u_lo, "u_hi": self.input.u_hi,
            "X0_lo": list(s.X0_lo), "X0_hi": list(s.X0_hi), "mu": list(s.mu),
            "Sigma": list(s.Sigma), "nu": s.nu, "kappa": sy.kappa, "horizon": sy.horizon,
            "grid_lo": list(self.grid_config.lo), "grid_hi": list(self.grid_config.hi),
            "grid_shape": list(self.grid_config.shape), "source": self.source,
        }


def tip_in_obstacle_probability(
    supply: SupplyConfig, danger: DangerConfig, params: SegwayParams
) -> float:
    """Probability under the normalized ``phi_+`` that an initial pole tip is in the obstacle.

    The tip depends on ``(s, theta)`` only; at a fixed pitch the tips of all ``s`` lie on
    a horizontal line that cuts the disc in a chord, i.e. an interval of ``s``. The
    probability is the truncated-normal ``s`` mass of that interval, averaged over the
    truncated-normal ``theta`` of ``X0`` (trapezoid rule, 201 pitches, ends included).
    """
    from scipy import stats

    sc = supply
    sd = np.sqrt(np.asarray(sc.Sigma))

    def tn(k: int) -> Any:
        a = (sc.X0_lo[k] - sc.mu[k]) / sd[k]
        b = (sc.X0_hi[k] - sc.mu[k]) / sd[k]
        return stats.truncnorm(a, b, loc=sc.mu[k], scale=sd[k])

    th = np.linspace(sc.X0_lo[2], sc.X0_hi[2], _N_THETA_CHECK)
    w = tn(2).pdf(th)
    w = w / np.trapezoid(w, th)
    z0 = pole_tip(np.stack([np.zeros_like(th), np.zeros_like(th), th, np.zeros_like(th)]), params)
    cx, cy = danger.obstacle_center
    h2 = danger.obstacle_radius**2 - (z0[1] - cy) ** 2
    half = np.sqrt(np.maximum(h2, 0.0))
    s1 = np.clip(cx - half - z0[0], sc.X0_lo[0], sc.X0_hi[0])
    s2 = np.clip(cx + half - z0[0], sc.X0_lo[0], sc.X0_hi[0])
    ps = tn(0)
    mass = np.where(h2 > 0, ps.cdf(s2) - ps.cdf(s1), 0.0)
    return float(np.trapezoid(w * mass, th))


def default_scenario_path() -> Path:
    """Path of the shipped ``segway.toml``."""
    return Path(str(resources.files("densafe").joinpath("scenarios", "segway.toml")))


def load_scenario(path: str | Path | None = None) -> SegwayScenario:
    """Read and validate a Segway scenario TOML file.

    Parameters
    ----------
    path : str or Path, optional
        The file; the shipped ``densafe/scenarios/segway.toml`` when None.

    Returns
    -------
    SegwayScenario

    Raises
    ------
    ValueError
        On unknown or missing keys and invalid values, naming ``section.key``.
    """
    if path is None:
        text = resources.files("densafe").joinpath("scenarios", "segway.toml").read_text()
        src = "densafe/scenarios/segway.toml"
    else:
        p = Path(path)
        if not p.is_file():
            raise ValueError(f"`path`: no such file {str(p)!r}")
        text = p.read_text()
        src = str(p)
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ValueError(f"`path`: {src} is not valid TOML: {err}") from err
    return SegwayScenario.from_dict(doc, source=src)
