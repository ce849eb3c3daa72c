"""Algorithm 1: primal-dual synthesis of the least-cost safe controller, with checkpoints.

Each iteration solves the penalized HJB equation (eq. 16) for the multiplier ``sigma``,
computes the stationary density of the closed loop under the new policy, and checks it.
The search has two phases.

**Ascent** (step 5 of Algorithm 1), until the first iterate that passes every check:

.. math::

    \\sigma \\leftarrow \\max\\{0, \\sigma + \\alpha_k (\\rho_s - \\rho^{max}) 1_{X_d}\\}.

``SynthesisSettings.step = "fixed"`` is the paper's constant ``alpha``. ``"auto"``
(default) needs no tuning: the step is normalized so that the node with the largest excess
gains ``beta_k * S``, where ``S`` is the range of the running cost over the grid and the
input box (a cost rate, the unit of ``sigma``) and ``beta_0 = alpha``; ``beta`` doubles
after every iteration in which the mass in ``X_d`` did not at least halve.

**Refinement**, after the first safe iterate (``refine = True``): the ascent overshoots.
On the exact (occupation-measure) problem any multiplier above the optimal one gives the
same, optimal, policy (the penalty is exact), but on a grid the upwind chain diffuses, the
penalized problem always leaks a little into ``X_d``, and a larger ``sigma`` buys a wider
margin at a higher cost: the cost follows the multiplier, not the problem. So the search
goes on along the ray ``c * sigma_safe``, halving ``c`` while the iterate stays safe and
then bisecting (geometrically) between the largest unsafe and the smallest safe ``c`` until
their ratio is ``1 + refine_tol``. The cheapest iterate that passed every check is
returned (measured on the Segway of Sec. V: 0.25x the first safe multiplier halves the
simulated cost; BENCHMARKS.md).

**The checks** behind ``converged``: the *danger mass fraction*
``kappa * mass(rho on X_d) / Phi_+`` at most ``tol`` (and the paper's absolute test
``max_{X_d} (rho - rho_max)^+ <= eps`` when asked), no simulated trajectory entering ``X_d``
(with KDE its own trajectories, tested with the problem's danger function at every simulated
state; with the other methods a separate Monte Carlo run of the policy), the HJB solve
converged (policy and linear residual) and the density's mass identity held. ``converged``
is True only when the returned iterate passed every one of them.

**No silent stall.** The loop stops early, with ``converged = False`` and a message that
says why, when an iterate repeats an earlier one (trajectories enter ``X_d`` where the
density puts no mass on a danger node, e.g. outside the grid's box), and when ``sigma`` has
grown geometrically for ``patience`` iterations while the danger fraction did not fall (the
problem looks infeasible from the starts it names).

**The optimality report** (:attr:`SynthesisResult.optimality`) bounds the returned policy's
cost from below in the discretized model (see :func:`optimality_report`).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from densafe._validate import positive
from densafe.engine import (
    DENSITY_METHODS,
    DensityMethod,
    Dual,
    Engine,
    Primal,
    SerialEngine,
    check_sampling_before_start,
    density_method,
    input_candidates,
    nominal_loops,
    trajectory_check,
)
from densafe.errors import InvalidArgumentType, InvalidInput, ResultError
from densafe.grid import Grid
from densafe.hjb import HJBSettings
from densafe.hjb.semilagrangian import DEFAULT_SL_CFL
from densafe.io import atomic_savez, load_npz, read_result_file
from densafe.policy import DEFAULT_JUMP, GridPolicy, read_runtime_policy
from densafe.problem import SafeControlProblem
from densafe.resources import check_memory, hjb_bytes
from densafe.signals import check_interrupt, sigterm_as_interrupt

__all__ = [
    "SynthesisSettings",
    "SynthesisResult",
    "synthesize",
    "load",
    "cost_scale",
    "optimality_report",
    "check_sampling_before_start",
    "checkpoint_state",
]

Array = NDArray[np.float64]
STEPS = ("auto", "fixed")
#: ``synthesis.primal``: the penalized HJB solve (SynthesisSettings).
PRIMALS = ("upwind", "semi-lagrangian")
CHECKPOINT = "checkpoint"
CHECKPOINT_FORMAT = "densafe.checkpoint/2"
#: Infeasible: after ``patience`` doublings of the step the danger fraction fell by less
#: than this share of its value when they began (slow progress is not infeasibility: the
#: ACC of Ames et al. needs 12 doublings through a fraction falling by a few % each).
FLAT_FALL = 0.02
#: A converged message notes where samples left the grid's box above this share of the mass.
OUTSIDE_NOTE = 0.01


# ------------------------------------------------------------------------- settings
@dataclass(frozen=True)
class SynthesisSettings:
    """Settings of Algorithm 1 (the ``[synthesis]`` section of a scenario, field for field).

    Parameters
    ----------
    density : {"kde", "adjoint", "characteristics"}
        How ``rho_s`` is computed (:func:`densafe.density.stationary_density`).
    tol : float
        Converged needs the danger mass fraction ``kappa * mass(rho on X_d) / Phi_+`` at
        most ``tol`` (dimensionless; default 1e-3).
    eps : float or None
        Optional: also ask the paper's absolute test ``max_{X_d} (rho - rho_max)^+ <= eps``
        (a density, units 1/volume).
    rho_max : float
        Density tolerated in ``X_d`` (0: the constraint is absolute).
    step : {"auto", "fixed"}
        The ascent's multiplier step (module docstring): scale-free and self-growing, or
        the paper's constant ``alpha``.
    alpha : float
        ``"fixed"``: the step ``alpha``. ``"auto"``: the first step's factor ``beta_0``
        (1 = one cost range at the node of largest excess).
    max_iter : int
        Primal-dual iterations at most, ascent and refinement together.
    seed : int
        Seed of the KDE's initial states (common random numbers across iterations: the
        iteration is deterministic and its stopping test meaningful) and of the trajectory
        check.
    checkpoint_every : int
        Iterations between checkpoints (also written on Ctrl-C / SIGTERM and at the end).
    check_trajectories : int
        Runs of the trajectory check for the adjoint and characteristics methods (KDE checks
        its own trajectories).
    refine : bool
        After the first safe iterate, search the ray ``c * sigma`` for a cheaper safe one
        (module docstring) and return the cheapest safe iterate.
    refine_tol : float
        The refinement stops when the smallest safe and the largest unsafe scale are
        within the factor ``1 + refine_tol``.
    refine_max : int
        Refinement iterations at most.
    patience : int
        Iterations of geometric growth of ``sigma`` (the step doubled each time) through
        which the danger fraction fell by less than 2% before the loop stops as infeasible
        (``step = "auto"``).
    optimality_solves : int
        HJB solves of the Lagrangian lower bound (:func:`optimality_report`); 0 skips it.
    nominal_region : bool
        Give the primal the nodes where ``u0``'s own closed loop never meets the penalty
        as a Dirichlet region (``V`` = the loop's cost, ``u* = clip(u0)``;
        :func:`densafe.engine.nominal_loops`): the nodes from which that loop stays in the
        box and more than the kernel's half-width plus one cell (KDE; 3 cells otherwise),
        plus half a cell, from the danger nodes. Where the loop runs at zero cost this is
        the exact solution (``V = 0``). Without it the upwind scheme's diffusion bends
        ``u*`` away from ``u0`` there. Serial engine only (the PETSc backend runs without
        it).
    nominal_region_saturated : bool
        With ``nominal_region``: the region also takes the nodes whose ``u0`` loop
        saturates the input box somewhere (still in the box and as far from the danger
        nodes), with the loop's own discounted cost as their Dirichlet value
        (``V = int exp(-kappa t) |clip(u0) - u0|^2_R dt``, ``u* = clip(u0)``;
        :func:`densafe.engine.nominal_loops`). Costs without a state cost only.
    primal : {"upwind", "semi-lagrangian"}
        The penalized HJB solve: the upwind scheme (:func:`densafe.solve_hjb`, the
        default) or the semi-Lagrangian chain (:func:`densafe.hjb.semilagrangian.
        solve_hjb_sl` in :class:`densafe.sl_engine.SemiLagrangianEngine`: less diffusive,
        ``V = 0`` where u0's own loop runs clean, no nominal region needed). Chosen when
        :func:`synthesize` builds its engine (no ``engine`` given); the PETSc backend
        refuses ``"semi-lagrangian"``.
    primal_cfl : float
        ``"semi-lagrangian"``: the chain's step ``dt`` in CFL steps of the fastest input
        (``solve_hjb_sl``'s ``cfl``, > 0). Ignored by the upwind primal.
    """

    density: str = "kde"
    tol: float = 1e-3
    eps: float | None = None
    rho_max: float = 0.0
    step: str = "auto"
    alpha: float = 1.0
    max_iter: int = 100
    seed: int = 0
    checkpoint_every: int = 10
    check_trajectories: int = 1000
    refine: bool = True
    refine_tol: float = 0.1
    refine_max: int = 8
    patience: int = 8
    optimality_solves: int = 8
    nominal_region: bool = True
    nominal_region_saturated: bool = True
    primal: str = "upwind"
    primal_cfl: float = DEFAULT_SL_CFL

    def __post_init__(self) -> None:
        if self.density not in DENSITY_METHODS:
            raise InvalidInput(f"`density` must be one of {tuple(DENSITY_METHODS)}, "
                             f"got {self.density!r}")
        if self.primal not in PRIMALS:
            raise InvalidInput(f"`primal` must be one of {PRIMALS}, got {self.primal!r}")
        if (isinstance(self.primal_cfl, bool) or not isinstance(self.primal_cfl, int | float)
                or not math.isfinite(self.primal_cfl) or self.primal_cfl <= 0):
            raise InvalidInput(f"`primal_cfl` must be a positive finite number, got "
                               f"{self.primal_cfl!r}")
        if self.step not in STEPS:
            raise InvalidInput(f"`step` must be one of {STEPS}, got {self.step!r}")
        positive("tol", self.tol)
        if self.tol >= 1:
            raise InvalidInput(f"`tol` is a fraction of the total mass: it must be < 1, "
                             f"got {self.tol}")
        if self.eps is not None:
            positive("eps", self.eps)
        positive("alpha", self.alpha)
        positive("refine_tol", self.refine_tol)
        for name in ("refine", "nominal_region", "nominal_region_saturated"):
            if not isinstance(getattr(self, name), bool):
                raise InvalidInput(f"`{name}` must be true or false, got "
                                   f"{getattr(self, name)!r}")
        if not (isinstance(self.rho_max, int | float) and math.isfinite(self.rho_max)
                and self.rho_max >= 0):
            raise InvalidInput(f"`rho_max` must be non-negative and finite, got {self.rho_max!r}")
        for name in ("max_iter", "checkpoint_every", "check_trajectories", "refine_max",
                     "patience"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < 1:
                raise InvalidInput(f"`{name}` must be a positive integer, got {v!r}")
        if not isinstance(self.check_trajectories, bool) and self.check_trajectories > 10**7:
            raise InvalidInput(f"`check_trajectories` = {self.check_trajectories} is more runs "
                             "than a trajectory check needs (at most 10^7)")
        for name in ("seed", "optimality_solves"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < 0:
                raise InvalidInput(f"`{name}` must be a non-negative integer, got {v!r}")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def of(cls, settings: SynthesisSettings | None = None,
           **overrides: Any) -> SynthesisSettings:
        """``settings`` (default: the defaults) with ``overrides`` by field name, as
        :func:`synthesize` takes them; an unknown name raises TypeError naming it."""
        st = settings or cls()
        if not isinstance(st, SynthesisSettings):
            raise InvalidArgumentType(
                f"`settings` must be a SynthesisSettings, got {type(st).__name__}")
        names = {f.name for f in dataclasses.fields(SynthesisSettings)}
        for key in overrides:
            if key not in names:
                raise InvalidArgumentType(
                    f"synthesize() got an unexpected keyword argument {key!r}")
        return dataclasses.replace(st, **overrides) if overrides else st


# --------------------------------------------------------------------------- result
@dataclass
class SynthesisResult:
    """Result of :func:`synthesize`.

    Attributes
    ----------
    grid : Grid
    value : ndarray, shape grid.shape
    policy : ndarray, shape (m, *grid.shape)
        The safe input ``u*`` on the nodes.
    density : ndarray, shape grid.shape
        ``rho_s`` under ``u*``.
    sigma : ndarray, shape grid.shape
        The multiplier that produced ``policy`` (zero off the danger set): ``value``,
        ``policy`` and ``density`` are those of this ``sigma``.
    danger : ndarray of bool, shape grid.shape
    history : list of dict
        Per iteration: ``phase`` (``"ascent"`` or ``"refine"``), ``scale`` (the
        refinement's ``c``), ``safe`` (every check passed), ``cost`` (the estimate the
        cheapest safe iterate is chosen by: with KDE the Monte Carlo cost of the
        estimator's own trajectories, ``simulated_cost``; otherwise ``dual_cost``),
        ``danger_fraction``, ``excess``, ``danger_trajectories``, ``primal_cost``
        (``<phi_+, V>``), ``dual_cost`` (``<rho, C_u>``), ``penalty_cost``
        (``<rho, penalty>``; with the adjoint density ``primal_cost = dual_cost +
        penalty_cost`` to solver precision, Lemma 2), ``sigma_max``, ``danger_mass``,
        ``step``, ``hjb_converged``, ``mass_check``, HJB iterations, seconds.
    converged : bool
        True only when every entry of ``checks`` passed, for the returned iterate.
    message : str
    checks : dict
        Each check behind ``converged`` with its numbers and ``passed``, of the returned
        iterate.
    timings : dict
    parameters : dict
        The problem's JSON description.
    settings : dict
        The :class:`SynthesisSettings` used.
    returned_iteration : int
        The iteration (1-based, as in ``history``) whose policy is returned.
    optimality : dict
        :func:`optimality_report` of the returned policy (empty when skipped).
    stop : str
        Why the loop ended: ``"safe"`` (refinement done or off), ``"unconstrained"`` (the
        first iterate was safe), ``"max_iter"``, ``"repeat"`` or ``"infeasible"``.
    runtime_policy : dict
        How :meth:`controller` evaluates the table between nodes: ``{"mode": "interp" or
        "commit", "jump": float or None}`` (:class:`GridPolicy`); saved in ``result.json``
        under ``"runtime_policy"``. Algorithm 1's own trajectory check simulates the
        multilinear table; the runtime mode is what verification and :func:`load_policy`
        use.
    nominal_region_nodes : int or None
        The nodes the primal took as Dirichlet data ``u* = clip(u0)`` (``nominal_region``;
        None when off, or not applied: the PETSc backend runs without the region whatever
        the setting); ``result.json``'s ``"nominal_region_nodes"``.
    """

    grid: Grid
    value: Array
    policy: Array
    density: Array
    sigma: Array
    danger: NDArray[np.bool_]
    history: list[dict[str, Any]]
    converged: bool
    message: str
    timings: dict[str, float]
    parameters: dict[str, Any] = field(default_factory=dict)
    checks: dict[str, Any] = field(default_factory=dict)
    settings: dict[str, Any] = field(default_factory=dict)
    returned_iteration: int = 0
    optimality: dict[str, Any] = field(default_factory=dict)
    stop: str = ""
    runtime_policy: dict[str, Any] = field(
        default_factory=lambda: {"mode": "interp", "jump": None})
    nominal_region_nodes: int | None = None

    @property
    def iterations(self) -> int:
        return len(self.history)

    def controller(self, outside: str = "clamp", mode: str | None = None) -> GridPolicy:
        """The safe policy as a runtime object (:class:`GridPolicy`), in ``mode``
        (default: :attr:`runtime_policy`'s)."""
        rp = self.runtime_policy
        mode = str(rp.get("mode", "interp")) if mode is None else mode
        jump = rp.get("jump")
        return GridPolicy(self.grid, self.policy, outside, mode,
                          DEFAULT_JUMP if jump is None else float(jump))

    def save(self, path: str | Path) -> Path:
        """Write ``path`` (.npz, no pickle) and its JSON sidecar ``path.with_suffix('.json')``.

        The npz holds ``axis_0 .. axis_{n-1}`` (the node coordinates), ``periodic`` (one
        bool per axis), ``value``, ``policy`` of shape ``(m, *grid.shape)``, ``density``,
        ``sigma`` and ``danger``.
        """
        from densafe.io import atomic_write_json

        p = Path(path)
        if p.suffix != ".npz":
            p = p.with_suffix(".npz")
        axes = {f"axis_{k}": a for k, a in enumerate(self.grid.axes)}
        atomic_savez(p, value=self.value, policy=self.policy, density=self.density,
                     sigma=self.sigma, danger=self.danger,
                     periodic=np.asarray(self.grid.periodic, dtype=bool), **axes)
        atomic_write_json(p.with_suffix(".json"), self.metadata())
        return p

    def metadata(self) -> dict[str, Any]:
        """The JSON sidecar of :meth:`save` (``result.json``)."""
        return {
            "format": "densafe.SynthesisResult/3",
            "converged": self.converged,
            "message": self.message,
            "iterations": self.iterations,
            "returned_iteration": self.returned_iteration,
            "stop": self.stop,
            "n_inputs": int(self.policy.shape[0]),
            "checks": self.checks,
            "optimality": self.optimality,
            "settings": self.settings,
            "timings": self.timings,
            "history": self.history,
            "parameters": self.parameters,
            "runtime_policy": self.runtime_policy,
            "nominal_region_nodes": self.nominal_region_nodes,
        }


def load(path: str | Path) -> SynthesisResult:
    """Load a :class:`SynthesisResult` written by :meth:`SynthesisResult.save` (no pickle)."""
    p, z, grid, pol = read_result_file(path)
    side = p.with_suffix(".json")
    try:
        meta = json.loads(side.read_text(encoding="utf-8")) if side.exists() else {}
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise InvalidInput(f"{side}: not a valid JSON sidecar ({err})") from err
    if not isinstance(meta, dict):
        raise InvalidInput(f"{side}: not a densafe result sidecar (not a JSON object)")
    for key in ("value", "density", "sigma"):
        if key not in z:
            raise InvalidInput(f"{p} has no `{key}` array: not a densafe synthesis result")
        if z[key].shape != grid.shape:
            raise InvalidInput(f"{p}: `{key}` has shape {z[key].shape}, expected {grid.shape}")
        if z[key].dtype.kind not in "biuf" or not np.all(np.isfinite(z[key])):
            raise InvalidInput(f"{p}: `{key}` must be finite (it holds NaN, inf or non-numbers)")
    history = list(meta.get("history", []))
    return SynthesisResult(
        grid=grid,
        value=z["value"],
        policy=pol,
        density=z["density"],
        sigma=z["sigma"],
        danger=z["danger"].astype(bool) if "danger" in z else np.zeros(grid.shape, bool),
        history=history,
        converged=bool(meta.get("converged", False)),
        message=str(meta.get("message", "")),
        timings=dict(meta.get("timings", {})),
        parameters=dict(meta.get("parameters", {})),
        checks=dict(meta.get("checks", {})),
        settings=dict(meta.get("settings", {})),
        returned_iteration=int(meta.get("returned_iteration", len(history))),
        optimality=dict(meta.get("optimality", {})),
        stop=str(meta.get("stop", "")),
        runtime_policy=read_runtime_policy(meta.get("runtime_policy"), side),
        nominal_region_nodes=_optional_int(meta.get("nominal_region_nodes"), p),
    )


def _optional_int(v: Any, path: Any) -> int | None:
    if v is None:
        return None
    if isinstance(v, bool) or not isinstance(v, int) or v < 0:
        raise ResultError(f"{path}: `nominal_region_nodes` must be a non-negative integer or "
                          f"null, got {v!r}")
    return v



# ------------------------------------------------------------------------ loop state
@dataclass
class Iterate:
    """One iterate's arrays (local blocks) and verdict: what a result is made of."""

    k: int
    sigma: Array
    value: Array
    policy: Array
    density: Array
    checks: dict[str, Any]
    cost: float | None

    @property
    def safe(self) -> bool:
        return bool(self.checks) and all(c["passed"] for c in self.checks.values())


@dataclass
class LoopState:
    """Everything Algorithm 1 carries from one iteration to the next (checkpointed)."""

    sigma: Array
    k: int = 0
    value: Array | None = None
    policy: Array | None = None
    history: list[dict[str, Any]] = field(default_factory=list)
    beta: float = 1.0
    scale: float = 1.0
    prev_fraction: float | None = None
    phase: str = "ascent"  # "ascent" -> "refine" -> "done"
    stop: str = ""
    stop_detail: str = ""
    flat: int = 0  # ascent iterations of sigma growth without the fraction halving
    flat_ref: float | None = None  # the danger fraction when that run began
    base: Array | None = None  # the refinement's ray sigma_safe
    c_lo: float = 0.0
    c_hi: float = 1.0
    probes: int = 0
    best: Iterate | None = None
    last: Iterate | None = None
    seen: list[str] = field(default_factory=list)  # hashes of the multipliers tried
    last_outside: list[dict[str, Any]] = field(default_factory=list)  # not checkpointed

    def next_sigma(self) -> Array:
        if self.phase == "refine":
            assert self.base is not None
            return self.next_scale() * self.base
        return self.sigma

    def next_scale(self) -> float:
        return self.c_hi / 2 if self.c_lo == 0.0 else math.sqrt(self.c_lo * self.c_hi)


def _digest(a: Array) -> str:
    return hashlib.sha256(np.ascontiguousarray(a).tobytes()).hexdigest()[:16]


# ---------------------------------------------------------------------- checkpoints
def _fingerprint_parts(grid: Grid, problem: SafeControlProblem, settings: dict[str, Any],
                       density: dict[str, Any], estimator: dict[str, Any]) -> dict[str, str]:
    def h(obj: Any) -> str:
        blob = json.dumps(obj, sort_keys=True, default=str)
        return hashlib.sha256(blob.encode()).hexdigest()[:16]

    return {"grid": h(repr(grid)), "problem": h(dict(problem.parameters)),
            "settings": h(settings), "density": h(density), "estimator": h(estimator)}


def _iterate_arrays(prefix: str, it: Iterate | None) -> dict[str, Any]:
    if it is None:
        return {}
    return {f"{prefix}_sigma": it.sigma, f"{prefix}_value": it.value,
            f"{prefix}_policy": it.policy, f"{prefix}_density": it.density}


def _iterate_meta(it: Iterate | None) -> dict[str, Any] | None:
    return None if it is None else {"k": it.k, "checks": it.checks, "cost": it.cost}


def _write_checkpoint(ckdir: Path, state: LoopState, parts: dict[str, str],
                      described: dict[str, Any], bandwidth: Any,
                      parameters: Mapping[str, Any]) -> None:
    """One file, ``checkpoint.npz``: the arrays and the JSON state, renamed in one step.
    ``parameters`` (the problem's description, fingerprinted as ``problem``) is kept so
    that a refusal can say what changed."""
    meta = {
        "format": CHECKPOINT_FORMAT, "iteration": state.k, "fingerprint_parts": parts,
        "described": described, "parameters": dict(parameters), "beta": state.beta,
        "scale": state.scale,
        "prev_fraction": state.prev_fraction, "phase": state.phase, "stop": state.stop,
        "stop_detail": state.stop_detail, "flat": state.flat, "flat_ref": state.flat_ref,
        "c_lo": state.c_lo, "c_hi": state.c_hi, "probes": state.probes, "seen": state.seen,
        "best": _iterate_meta(state.best), "last": _iterate_meta(state.last),
        "best_is_last": state.best is not None and state.best is state.last,
        "history": state.history,
    }
    arrays: dict[str, Any] = {"sigma": state.sigma,
                              "meta": np.frombuffer(json.dumps(meta, default=_jsonable)
                                                    .encode(), dtype=np.uint8)}
    if state.value is not None and state.policy is not None:
        arrays.update(value=state.value, policy=state.policy)
    if state.base is not None:
        arrays["base"] = state.base
    if bandwidth is not None:
        arrays["bandwidth"] = np.asarray(bandwidth, dtype=float)
    arrays.update(_iterate_arrays("last", state.last))
    if not meta["best_is_last"]:
        arrays.update(_iterate_arrays("best", state.best))
    atomic_savez(ckdir / f"{CHECKPOINT}.npz", **arrays)


def _jsonable(o: Any) -> Any:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    return str(o)


def _read_checkpoint(ckdir: Path, grid: Grid, m: int) -> tuple[dict[str, Any],
                                                                 dict[str, Array]]:
    npz = ckdir / f"{CHECKPOINT}.npz"
    if not npz.exists():
        raise FileNotFoundError(f"no checkpoint in {ckdir} (expected {npz.name})")
    try:
        z = load_npz(npz)
    except Exception as err:  # a truncated or foreign file: say which one
        raise InvalidInput(f"{npz}: unreadable checkpoint ({type(err).__name__}: {err})") from err
    raw = z.get("meta")
    if raw is None or raw.dtype != np.uint8 or raw.ndim != 1:
        old = (ckdir / f"{CHECKPOINT}.json").exists()
        raise InvalidInput(f"{npz}: not a densafe checkpoint of this version (no state record)"
                         + ("; it was written by an earlier densafe: start again without "
                            "--resume" if old else ""))
    try:
        meta = json.loads(raw.tobytes().decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise InvalidInput(f"{npz}: its state record is not valid JSON ({err})") from err
    if not isinstance(meta, dict) or meta.get("format") != CHECKPOINT_FORMAT:
        raise InvalidInput(f"{npz}: not a densafe checkpoint (format "
                         f"{meta.get('format') if isinstance(meta, dict) else None!r})")
    shapes = {"sigma": grid.shape, "value": grid.shape, "policy": (m,) + grid.shape,
              "density": grid.shape, "base": grid.shape}
    for key, a in z.items():
        if key in ("meta", "bandwidth"):
            continue
        want = shapes.get(key.split("_", 1)[-1] if "_" in key else key)
        if want is not None and (a.shape != want or not np.all(np.isfinite(a))):
            raise InvalidInput(f"{npz}: `{key}` must be finite with shape {want}")
        if key.endswith("sigma") and np.any(a < 0):
            raise InvalidInput(f"{npz}: `{key}` must be non-negative")
    k, hist = meta.get("iteration"), meta.get("history")
    if not isinstance(k, int) or k < 0 or not isinstance(hist, list) or len(hist) != k:
        raise InvalidInput(f"{npz}: inconsistent iteration count / history")
    for key in ("beta", "scale"):
        v = meta.get(key)
        if not isinstance(v, int | float) or not (math.isfinite(v) and v > 0):
            raise InvalidInput(f"{npz}: `{key}` must be positive and finite, got {v!r}")
    if "sigma" not in z:
        raise InvalidInput(f"{npz}: no `sigma` array")
    return meta, z


def checkpoint_state(path: str | Path) -> dict[str, Any]:
    """The JSON state record of a checkpoint (a ``checkpoint.npz`` or its folder).

    Keys include ``iteration``, ``phase``, ``stop``, ``history`` and ``fingerprint_parts``;
    the arrays stay in the file. For inspection: :func:`synthesize` with ``resume=True``
    validates the whole checkpoint.
    """
    p = Path(path)
    p = p / f"{CHECKPOINT}.npz" if p.is_dir() else p
    z = load_npz(p)
    raw = z.get("meta")
    if raw is None or raw.dtype != np.uint8:
        raise InvalidInput(f"{p}: not a densafe checkpoint of this version (no state record)")
    meta: dict[str, Any] = json.loads(raw.tobytes().decode("utf-8"))
    return meta


def _state_from_checkpoint(meta: dict[str, Any], z: dict[str, Array]) -> LoopState:
    def iterate(prefix: str, rec: dict[str, Any] | None) -> Iterate | None:
        if rec is None:
            return None
        keys = [f"{prefix}_{n}" for n in ("sigma", "value", "policy", "density")]
        if not all(k in z for k in keys):
            raise InvalidInput(f"checkpoint: the `{prefix}` iterate's arrays are missing")
        sig, val, pol, den = (z[k] for k in keys)
        return Iterate(int(rec["k"]), sig, val, pol, den, dict(rec["checks"]),
                       None if rec.get("cost") is None else float(rec["cost"]))

    st = LoopState(sigma=z["sigma"], k=int(meta["iteration"]), value=z.get("value"),
                   policy=z.get("policy"), history=list(meta["history"]),
                   beta=float(meta["beta"]), scale=float(meta["scale"]),
                   prev_fraction=meta.get("prev_fraction"), phase=str(meta["phase"]),
                   stop=str(meta.get("stop", "")), stop_detail=str(meta.get("stop_detail", "")),
                   flat=int(meta.get("flat", 0)), flat_ref=meta.get("flat_ref"),
                   base=z.get("base"), c_lo=float(meta["c_lo"]), c_hi=float(meta["c_hi"]),
                   probes=int(meta["probes"]), seen=list(meta.get("seen", [])))
    st.last = iterate("last", meta.get("last"))
    st.best = st.last if meta.get("best_is_last") else iterate("best", meta.get("best"))
    if st.phase not in ("ascent", "refine", "done") or (st.phase == "refine"
                                                        and st.base is None):
        raise InvalidInput(f"checkpoint: inconsistent phase {st.phase!r}")
    return st


def _leaves(d: Any, prefix: str = "") -> dict[str, Any]:
    if not isinstance(d, Mapping):
        return {prefix: d}
    out: dict[str, Any] = {}
    for k, v in d.items():
        out |= _leaves(v, f"{prefix}{k}.") if isinstance(v, Mapping) else {f"{prefix}{k}": v}
    return out


def _refuse_mismatch(ckdir: Path, meta: dict[str, Any], parts: dict[str, str],
                     described: dict[str, Any], fixed: tuple[str, ...],
                     parameters: Mapping[str, Any] | None = None) -> None:
    old = meta.get("fingerprint_parts") or {}
    differ = [k for k in fixed if old.get(k) != parts[k]]
    if not differ:
        return
    detail = ""
    was = meta.get("described") or {}
    lines = []
    if "problem" in differ and isinstance(meta.get("parameters"), dict) and parameters:
        a = _leaves(json.loads(json.dumps(meta["parameters"], default=_jsonable)))
        b = _leaves(json.loads(json.dumps(dict(parameters), default=_jsonable)))
        lines += [f"{k}: {a.get(k)!r} -> {b.get(k)!r}" for k in sorted(set(a) | set(b))
                  if a.get(k) != b.get(k)]
    for part in ("settings", "density"):
        if part in differ and isinstance(was.get(part), dict):
            a, b = was[part], described[part]
            lines += [f"{k}: {a.get(k)!r} -> {b.get(k)!r}" for k in sorted(set(a) | set(b))
                      if a.get(k) != b.get(k)]
    if lines:
        detail = " (settings that differ: " + ", ".join(lines) + ")"
    raise InvalidInput(f"the checkpoint in {ckdir} belongs to another run: its "
                     f"{' and '.join(differ)} differ{detail}")


# ------------------------------------------------------------------------- helpers
def cost_scale(problem: SafeControlProblem, grid: Grid) -> float:
    """``S``: the range of the running cost over the grid nodes and the input box.

    Evaluated at every node for the box's corners and centre; the unit of ``sigma`` (a cost
    rate). Never zero (falls back to 1 for a cost that is constant there).
    """
    x = grid.points()
    lo, hi = problem.u_lo, problem.u_hi
    m = lo.size
    cmin, cmax = np.inf, -np.inf
    for c in input_candidates(lo, hi):
        u = np.broadcast_to(c.reshape((m,) + (1,) * grid.ndim), (m,) + grid.shape)
        v = np.asarray(problem.cost(x, np.ascontiguousarray(u)), dtype=float)
        if not np.all(np.isfinite(v)):
            raise InvalidInput("`cost` returned a non-finite value on the grid")
        cmin, cmax = min(cmin, float(v.min())), max(cmax, float(v.max()))
    S = cmax - cmin
    return S if S > 0 and math.isfinite(S) else 1.0


def _check_density_options(method: str, opts: Mapping[str, Any]) -> None:
    import inspect

    from densafe.density.stationary import METHODS

    params = inspect.signature(METHODS[method]).parameters
    allowed = {n for n, p in params.items() if p.kind == inspect.Parameter.KEYWORD_ONLY}
    for key in opts:
        if key not in allowed:
            raise InvalidInput(
                f"density option `{key}` is not an option of density {method!r}; "
                f"allowed: {sorted(allowed)}"
            )


def _ascent(st: SynthesisSettings, state: LoopState, viol: Array, fraction: float,
            engine: Engine) -> Array:
    """Step 5: the projected multiplier step (fixed, or scale-free with growth)."""
    sigma = state.sigma
    if st.step == "fixed":
        return np.maximum(0.0, sigma + st.alpha * viol)
    prev = state.prev_fraction
    if prev is not None and fraction > 0.5 * prev:
        state.beta *= 2.0  # the mass in X_d did not halve: grow the step
    state.prev_fraction = fraction
    peak = engine.max(float(np.max(viol, initial=-np.inf)))
    if peak <= 0.0:
        return sigma
    step = state.beta * state.scale / peak
    # viol and sigma vanish off X_d
    result: Array = np.maximum(0.0, sigma + step * viol)
    return result


def _checks(st: SynthesisSettings, method: DensityMethod, fraction: float, excess: float,
            n_bad: int | None, dual: Dual, traj: dict[str, Any] | None, sol: Primal
            ) -> dict[str, Any]:
    out: dict[str, Any] = {
        "danger_fraction": {"value": fraction, "tol": st.tol, "passed": fraction <= st.tol},
    }
    if st.eps is not None:
        out["excess"] = {"value": excess, "eps": st.eps, "passed": excess <= st.eps}
    if method.own_trajectories:
        out["trajectories"] = {"entered": n_bad, "of": dual.n_trajectories,
                               "source": f"{method.name} samples", "passed": n_bad == 0}
    elif traj is not None:
        out["trajectories"] = {k: v for k, v in traj.items() if k != "starts"} | {
            "source": "trajectory check", "passed": traj["entered"] == 0}
    else:
        out["trajectories"] = {"entered": None, "passed": False,
                               "source": "not run (the density test did not pass)"}
    out["hjb"] = {"converged": sol.converged, "linear_converged": sol.linear_converged,
                  "residual": sol.residual, "message": sol.message,
                  "passed": bool(sol.converged and sol.linear_converged)}
    out["mass_identity"] = dual.mass
    return out


# --------------------------------------------------------------------- optimality
def optimality_report(engine: Engine, method: DensityMethod, policy: Array,
                      sigma_hint: float, scale: float, solves: int,
                      unconstrained: float | None = None) -> dict[str, Any]:
    """How close the returned policy is to the least cost, in the discretized model.

    **What is bounded.** The model is the upwind Markov chain of the primal on this grid
    (the discrete dual of MATH.md): a policy's ``cost`` is ``<rho_u, C_u> = <phi_+, V_u>``
    with ``rho_u`` its exact discrete occupation (``(kappa I - A_u)^T rho = phi_+``) and
    ``V_u`` its value without penalty, and its *danger mass* is ``m_u = mass(rho_u on X_d)``.
    For every ``lambda >= 0`` weak duality gives, for every policy ``u`` with
    ``m_u <= m*`` (``m*`` the returned policy's own danger mass),

    .. math::

        cost(u) \\ge g(\\lambda) = \\langle\\phi_+, V_\\lambda\\rangle - \\lambda m^*,

    ``V_lambda`` the optimal value with the penalty ``lambda 1_Xd`` (policy iteration to
    its tolerances). ``lower_bound`` is the largest ``g`` found by a golden-section search
    over ``log lambda`` (``g`` is concave in ``lambda``; ``lambda = 0`` is the unconstrained
    optimum, a bound on every policy). So ``gap = (cost - lower_bound) / cost`` says how far
    the returned policy is from the cheapest policy of the model that is at least as safe in
    the model. **What is not bounded:** the continuous problem (the model's discretization
    error is not bounded) and the density method's own estimate (with KDE, the Monte Carlo
    cost of the simulated trajectories, ``simulated_cost``, is reported beside it but is
    not what the bound is about).
    """
    t0 = time.perf_counter()
    problem, vol = engine.problem, engine.grid.cell_volume
    rho = engine.adjoint(policy, {}).density
    c_u = engine.running_cost(policy)
    cost = engine.sum(float(np.sum(rho * c_u))) * vol
    m_star = engine.sum(float(np.sum(rho[engine.danger]))) * vol
    del rho, c_u  # not held through the solves below (16 B/node)
    # each probe starts from the previous probe's solution (the nearer of the golden
    # section's interior points instead saved nothing and moved g by 4e-6: BENCHMARKS.md)
    V0: Array | None = None
    u0: Array | None = policy
    probes: list[dict[str, float]] = []

    def g(lam: float) -> float:
        nonlocal V0, u0
        ts = time.perf_counter()
        sol = engine.solve(lam, engine.danger, V0, u0)  # lam 1_Xd: no field held
        V0, u0 = sol.value, sol.policy
        rec = {"evaluations": sol.iterations, "seconds": time.perf_counter() - ts}
        if not sol.converged:
            probes.append({"lambda": lam, "g": float("nan")} | rec)
            return -math.inf
        val = engine.sum(float(np.sum(engine.phi * sol.value))) * vol - lam * m_star
        probes.append({"lambda": lam, "g": val} | rec)
        return val

    best = -math.inf
    if unconstrained is not None:
        best = unconstrained
        probes.append({"lambda": 0.0, "g": unconstrained})
    elif solves > 0:
        best = g(0.0)
    left = max(solves - (0 if unconstrained is not None else 1), 0)
    if left > 0 and m_star >= 0:
        # golden section on log lambda over [S 2^-12, max(sigma, S) 2^6]
        a, b = math.log(scale) - 12 * math.log(2), math.log(max(sigma_hint, scale)) \
            + 6 * math.log(2)
        r = (math.sqrt(5) - 1) / 2
        c, d = b - r * (b - a), a + r * (b - a)
        gc, gd = g(math.exp(c)), g(math.exp(d))
        left -= 2
        while left > 0:
            if gc >= gd:
                b, d, gd = d, c, gc
                c = b - r * (b - a)
                gc = g(math.exp(c))
            else:
                a, c, gc = c, d, gd
                d = a + r * (b - a)
                gd = g(math.exp(d))
            left -= 1
        best = max(best, gc, gd)
    lower = best if math.isfinite(best) else None
    gap = None
    if lower is not None:
        if abs(cost - lower) <= 1e-12 * max(1.0, abs(cost)):
            gap = 0.0  # e.g. the unconstrained optimum, u* = u0 at zero cost
        elif cost > 0:
            gap = (cost - lower) / cost
    per = problem.supply.total  # report per start, as `densafe verify` does
    unc = unconstrained if unconstrained is not None else \
        (probes[0]["g"] if probes and probes[0]["lambda"] == 0.0 else None)
    return {
        "cost": cost / per,
        "lower_bound": None if lower is None else lower / per,
        "gap": gap,
        "unconstrained": None if unc is None else unc / per,
        "simulated_cost": None,
        "model_danger_fraction": problem.kappa * m_star / per,
        "units": "discounted cost per start (the total over phi_+ divided by Phi_+), "
                 "as densafe verify's mean cost",
        "model": "the upwind Markov chain of the primal on this grid (the discrete "
                 "adjoint's model)",
        "bounds": "cost: the returned policy's model cost; lower_bound: the least model "
                  "cost of any policy whose model danger mass is at most the returned "
                  "policy's (weak Lagrangian duality, lambda 1_Xd); not the continuous "
                  "problem",
        "probes": [q | {"g": q["g"] / per} for q in probes],
        "seconds": time.perf_counter() - t0,
    }


# --------------------------------------------------------------------------- Algorithm 1
@dataclass
class _Run:
    """The fixed context of one synthesis: problem, engine, method and settings."""

    problem: SafeControlProblem
    grid: Grid
    st: SynthesisSettings
    engine: Engine
    method: DensityMethod
    total_mass: float
    vol: float
    known_nodes: int | None = None  # the nominal region's nodes, once it is computed


def synthesize(
    problem: SafeControlProblem,
    grid: Grid,
    settings: SynthesisSettings | None = None,
    *,
    density_options: Mapping[str, Any] | None = None,
    hjb_settings: HJBSettings | None = None,
    checkpoint_dir: str | Path | None = None,
    resume: bool = False,
    progress: bool = True,
    callback: Callable[[int, dict[str, Any]], None] | None = None,
    engine: Engine | None = None,
    **overrides: Any,
) -> SynthesisResult:
    """Algorithm 1: the least-cost safe controller the primal-dual search finds.

    Parameters
    ----------
    problem : SafeControlProblem
    grid : Grid
    settings : SynthesisSettings, optional
        Defaults need no tuning (module docstring).
    density_options : mapping, optional
        Keyword options of the density method (e.g. ``n_trajectories``, ``t_s``,
        ``bandwidth`` for KDE); an unknown key raises ValueError naming it.
    hjb_settings : HJBSettings, optional
    checkpoint_dir : path, optional
        Where the checkpoint (one file, ``checkpoint.npz``) goes: every
        ``settings.checkpoint_every`` iterations, on Ctrl-C or SIGTERM, and at the end.
    resume : bool
        Continue from the checkpoint in ``checkpoint_dir``; the result equals that of an
        uninterrupted run. A finished search is not run again (its result is rebuilt).
        A changed ``seed``, ``t_s`` or ``n_trajectories`` restarts the search from the
        checkpoint's multiplier; any other change is refused.
    progress : bool
        A tqdm bar with the phase, the danger mass fraction, the trajectories in ``X_d``
        and the cost.
    callback : callable, optional
        ``callback(k, record)`` after each iteration.
    engine : Engine, optional
        Where the work runs (default :class:`~densafe.engine.SerialEngine`; the PETSc
        backend passes its own).
    **overrides
        Any :class:`SynthesisSettings` field by keyword (``density="adjoint"``,
        ``max_iter=50``, ...); an unknown keyword raises TypeError.

    Returns
    -------
    SynthesisResult
    """
    t_start = time.perf_counter()
    st = SynthesisSettings.of(settings, **overrides)
    if not isinstance(problem, SafeControlProblem):
        raise InvalidArgumentType(
            f"`problem` must be a SafeControlProblem, got {type(problem).__name__}")
    if not isinstance(grid, Grid):
        raise InvalidArgumentType(f"`grid` must be a densafe.Grid, got {type(grid).__name__}")
    if resume and checkpoint_dir is None:
        raise InvalidInput("`resume=True` needs `checkpoint_dir`")
    m = problem.u_lo.size
    opts = dict(density_options or {})
    _check_density_options(st.density, opts)
    if engine is None:
        check_memory(hjb_bytes(grid.size, grid.ndim, m) + (12 + 2 * m) * 8 * grid.size,
                     f"Algorithm 1 on a grid of {grid.size:,} nodes {grid.shape}")
        if st.primal == "semi-lagrangian":
            from densafe.sl_engine import SemiLagrangianEngine

            if hjb_settings is not None:
                raise InvalidInput("`hjb_settings` are the upwind primal's; "
                                   "`primal` = 'semi-lagrangian' takes none")
            engine = SemiLagrangianEngine(problem, grid, cfl=float(st.primal_cfl),
                                          compiled=opts.get("compiled"))
        else:
            engine = SerialEngine(problem, grid, hjb_settings)
    method = density_method(st.density, opts)
    _check_problem(engine)
    method.prepare(problem, grid, st.seed)  # KDE: t_s = "auto", bandwidth_cells, t_s check
    run = _Run(problem, grid, st, engine, method, problem.supply.total / problem.kappa,
               grid.cell_volume)
    ckdir = None if checkpoint_dir is None or not engine.checkpoints else Path(checkpoint_dir)

    described = _described(st, method)
    parts = _fingerprint_parts(grid, problem, described["settings"], described["density"],
                               described["estimator"])
    state = LoopState(sigma=np.zeros(engine.danger.shape), beta=float(st.alpha))
    if resume:
        assert ckdir is not None
        meta, z = _read_checkpoint(ckdir, grid, m)
        _refuse_mismatch(ckdir, meta, parts, described, ("grid", "problem", "settings",
                                                         "density"), problem.parameters)
        state = _state_from_checkpoint(meta, z)
        if method.name == "kde" and opts.get("bandwidth") is None and "bandwidth" in z:
            method.options["bandwidth"] = z["bandwidth"]  # the bandwidth the run fixed
        if (meta.get("fingerprint_parts") or {}).get("estimator") != parts["estimator"]:
            _restart_with_new_estimator(state, meta, described)
        elif state.phase != "done" and state.k >= st.max_iter and state.stop != "max_iter":
            raise InvalidInput(
                f"the checkpoint is at iteration {state.k}: raise `max_iter` to go on")
        if state.stop == "max_iter" and state.phase != "done" and state.k < st.max_iter:
            state.stop = ""  # a larger max_iter: the search goes on
        # a search that stopped (converged, or at max_iter) is rebuilt, not iterated again
    if not resume:
        state.scale = cost_scale(problem, grid) if st.step == "auto" else 1.0

    def checkpoint() -> None:
        if ckdir is not None:
            _write_checkpoint(ckdir, state, parts, described, method.options.get("bandwidth"),
                              problem.parameters)

    bar = _progress_bar(st, state) if progress and engine.is_root else None
    k0 = state.k
    try:
        with sigterm_as_interrupt():
            while state.phase != "done" and state.k < st.max_iter:
                _iteration(run, state, t_start)
                if callback is not None:
                    callback(state.k, state.history[-1])
                _update_bar(bar, state)
                if ckdir is not None and state.k % st.checkpoint_every == 0:
                    checkpoint()
                check_interrupt()  # a SIGTERM swallowed inside a compiler callback
    except KeyboardInterrupt:
        checkpoint()
        if bar is not None:
            bar.close()
        raise
    if bar is not None:
        bar.close()
    if state.phase != "done" and state.k >= st.max_iter:
        state.stop = state.stop or "max_iter"
    checkpoint()
    return _result(run, state, k0, t_start)


def _check_problem(engine: Engine) -> None:
    danger, phi = engine.danger, engine.phi
    if not engine.max(float(danger.any())):
        raise InvalidInput("the danger set has no grid node: nothing to synthesize against")
    if engine.max(float(not danger.all())) == 0:
        raise InvalidInput("the danger set covers every grid node: no safe state to reach")
    inside = engine.sum(float(phi[danger].sum()))
    if inside > 0 and inside / engine.sum(float(phi.sum())) > 0.5:
        raise InvalidInput(
            "more than half of the supply phi_+ starts inside the danger set: no controller "
            "can make that safe (move the supply or the danger set)"
        )


def _described(st: SynthesisSettings, method: DensityMethod) -> dict[str, Any]:
    """The run's description, split as the checkpoint's fingerprint is."""
    free: tuple[str, ...] = ("max_iter", "checkpoint_every", "seed", "optimality_solves")
    if st.primal == "upwind":  # a checkpoint written before the keys existed still matches
        free += ("primal", "primal_cfl")
    if not st.nominal_region_saturated:  # the region of a checkpoint from before the key
        free += ("nominal_region_saturated",)
    dens = {k: v for k, v in method.fingerprint_options().items()
            if k not in method.estimator_keys}
    est = {"seed": st.seed} | {k: method.options.get(k) for k in method.estimator_keys}
    return {"settings": {k: v for k, v in st.to_dict().items() if k not in free},
            "density": json.loads(json.dumps(dens, default=_jsonable)),
            "estimator": json.loads(json.dumps(est, default=_jsonable))}


def _restart_with_new_estimator(state: LoopState, meta: dict[str, Any],
                                described: dict[str, Any]) -> None:
    """A new seed, t_s or trajectory count: sigma stays a valid start, the verdicts do not."""
    if state.best is not None:
        state.sigma = state.best.sigma
    elif state.phase == "refine" and state.base is not None:
        state.sigma = state.base
    was = (meta.get("described") or {}).get("estimator") or {}
    now = described["estimator"]
    changed = ", ".join(f"{k}: {was.get(k)!r} -> {now.get(k)!r}" for k in sorted(now)
                        if was.get(k) != now.get(k))
    state.phase, state.stop, state.stop_detail = "ascent", "", ""
    state.best = state.last = None
    state.base, state.c_lo, state.c_hi, state.probes = None, 0.0, 1.0, 0
    state.prev_fraction, state.flat, state.flat_ref, state.seen = None, 0, None, []
    if state.history:
        state.history[-1] = state.history[-1] | {"restart": f"resumed with {changed}"}


def _iteration(run: _Run, state: LoopState, t_start: float) -> None:
    """One primal-dual iteration: solve, estimate, check, record, and take the next step."""
    eng, st, method = run.engine, run.st, run.method
    t0 = time.perf_counter()
    phase = state.phase
    scale = state.next_scale() if phase == "refine" else None
    sigma_used = state.next_sigma()
    state.seen.append(_digest(sigma_used))
    _nominal_region(run, state)
    pen, pen_set = method.penalty(eng, sigma_used)  # step 3: the primal
    sol = eng.solve(pen, pen_set, state.value, state.policy)
    t1 = time.perf_counter()
    dual = method.estimate(eng, sol.policy)  # step 4: the dual under u*
    method.after_first(dual)
    t2 = time.perf_counter()
    rho = dual.density
    viol = np.where(eng.danger, rho - st.rho_max, 0.0)
    excess = max(0.0, eng.max(float(np.max(viol, initial=-np.inf))))
    d_mass = eng.sum(float(np.sum(rho[eng.danger]))) * run.vol
    fraction = d_mass / run.total_mass
    c_u = eng.running_cost(sol.policy)
    density_ok = fraction <= st.tol and (st.eps is None or excess <= st.eps)
    n_bad = dual.n_danger if method.own_trajectories else None
    traj = None
    if density_ok and not method.own_trajectories:
        traj = _safety_check(run, sol.policy)
        n_bad = int(traj["entered"])
    pen_field = pen if pen_set is None else pen * pen_set
    record: dict[str, Any] = {
        "iteration": state.k + 1,
        "phase": phase,
        "scale": scale,
        "danger_fraction": fraction,
        "excess": excess,
        "danger_trajectories": n_bad,
        "primal_cost": eng.sum(float(np.sum(eng.phi * sol.value))) * run.vol,
        "dual_cost": eng.sum(float(np.sum(rho * c_u))) * run.vol,
        "penalty_cost": eng.sum(float(np.sum(rho * pen_field))) * run.vol,
        "simulated_cost": dual.simulated_cost,
        "danger_mass": d_mass,
        "sigma_max": eng.max(float(np.max(sigma_used, initial=0.0))),
        "step": state.beta * state.scale if phase == "ascent" else None,
        "hjb_iterations": sol.iterations,
        "hjb_converged": bool(sol.converged),
        "mass_check": bool(dual.mass["passed"]),
        "t_hjb": eng.max(t1 - t0),
        "t_density": eng.max(t2 - t1),
    }
    record["cost"] = record["simulated_cost"] if dual.simulated_cost is not None \
        else record["dual_cost"]
    checks = _checks(st, method, fraction, excess, n_bad, dual, traj, sol)
    it = Iterate(state.k + 1, sigma_used, sol.value, sol.policy, rho, checks, record["cost"])
    record["safe"] = it.safe
    starts = dual.info.get("danger_starts") if traj is None else traj.get("starts")
    outside = dual.info.get("outside") or []
    record["outside_fraction"] = sum(o["mass"] for o in outside) / run.total_mass
    state.k += 1
    state.value, state.policy = sol.value, sol.policy
    state.last = it
    if it.safe and (state.best is None or _cheaper(it, state.best)):
        state.last_outside = outside
    if it.safe and (state.best is None or _cheaper(it, state.best)):
        state.best = it
    if phase == "ascent":
        _after_ascent_iterate(run, state, it, viol, fraction, n_bad, starts, outside)
    else:
        _after_refine_probe(run, state, it)
    record["elapsed"] = time.perf_counter() - t_start
    state.history.append(record)


def _nominal_region(run: _Run, state: LoopState) -> None:
    """Give the serial engine its Dirichlet region once the penalty's reach is known
    (KDE: the bandwidth, fixed by the first estimate when not given).

    A node whose ``u0`` loop saturates (``nominal_region_saturated``) joins only where the
    loop's cost is at most the grid's own optimum without a penalty there, ``V_u0 <=
    V_free`` (the value of iteration 1 when it ran at ``sigma = 0``, else one solve): where
    the scheme finds something cheaper than following ``u0``, it decides the node itself."""
    eng = run.engine
    if run.known_nodes is not None or not run.st.nominal_region \
            or not isinstance(eng, SerialEngine):
        return
    reach = run.method.penalty_reach(run.grid)
    if reach is None:
        return
    loops = nominal_loops(run.problem, run.grid, eng.danger, reach,
                          saturated=run.st.nominal_region_saturated,
                          compiled=run.method.options.get("compiled"))
    if loops is not None and loops[0].any() and np.any(loops[1] > 0):
        region, value = loops
        first = state.history[0] if state.history else None
        if state.k == 1 and state.value is not None and first is not None \
                and first.get("sigma_max") == 0:
            free = state.value
        else:
            free = eng.solve(0.0, eng.danger, None, None).value
        # a zero-cost loop always (V = 0 is exact there, whatever the solve's rounding)
        loops = region & ((value <= 0) | (value <= free)), value  # set_known masks value
    run.known_nodes = 0 if loops is None else int(loops[0].sum())
    if loops is not None and loops[0].any():
        eng.set_known(*loops)


def _cheaper(a: Iterate, b: Iterate) -> bool:
    if a.cost is None or b.cost is None:
        return False
    return a.cost < b.cost


def _safety_check(run: _Run, policy: Array) -> dict[str, Any]:
    """The trajectory check of a policy (on the root; every process gets the verdict)."""
    table = run.engine.policy_table(policy)
    out = None
    if table is not None:
        out = trajectory_check(run.problem, run.grid, table, run.st.check_trajectories,
                               run.st.seed)
    result: dict[str, Any] = run.engine.broadcast(out)
    return result


def _after_ascent_iterate(run: _Run, state: LoopState, it: Iterate, viol: Array,
                          fraction: float, n_bad: int | None, starts: Any,
                          outside: list[dict[str, Any]]) -> None:
    st, eng = run.st, run.engine
    if it.safe:
        if eng.max(float(np.max(it.sigma, initial=0.0))) == 0:
            state.phase, state.stop = "done", "unconstrained"  # u* = the unconstrained optimum
        elif st.refine:
            state.phase, state.base, state.c_lo, state.c_hi = "refine", it.sigma, 0.0, 1.0
        else:
            state.phase, state.stop = "done", "safe"
        return
    beta_before = state.beta
    new = _ascent(st, state, viol, fraction, eng)
    if _digest(new) in state.seen or (st.step == "fixed" and np.array_equal(new, it.sigma)):
        state.phase, state.stop = "done", "repeat"
        state.stop_detail = _repeat_detail(run, fraction, n_bad, outside)
        return
    state.sigma = new
    # infeasibility watch: sigma grew (beta doubled) while the fraction did not halve
    if st.step == "auto" and state.beta > beta_before:
        if state.flat == 0:
            state.flat_ref = fraction
        state.flat += 1
        ref = state.flat_ref if state.flat_ref is not None else fraction
        if fraction > (1.0 - FLAT_FALL) * ref and state.flat >= st.patience:
            state.phase, state.stop = "done", "infeasible"
            state.stop_detail = _infeasible_detail(run, state, fraction, starts, outside)
    else:
        state.flat, state.flat_ref = 0, None


def _after_refine_probe(run: _Run, state: LoopState, it: Iterate) -> None:
    st = run.st
    c = state.next_scale()
    state.probes += 1
    if it.safe:
        state.c_hi = c
    else:
        state.c_lo = c
    tiny = state.c_lo == 0.0 and state.c_hi < 2.0 ** -12
    close = state.c_lo > 0.0 and state.c_hi / state.c_lo <= 1.0 + st.refine_tol
    if tiny or close or state.probes >= st.refine_max:
        state.phase, state.stop = "done", "safe"


def _box_hint(run: _Run, outside: list[dict[str, Any]]) -> str:
    """Where samples left the grid's box, and the box that would hold them."""
    if not outside:
        return ""
    g = run.grid
    parts = []
    for o in sorted(outside, key=lambda o: -o["mass"])[:4]:
        k, side = o["axis"], o["side"]
        share = o["mass"] / run.total_mass
        edge = g.lo[k] if side == "lo" else g.hi[k]
        parts.append(f"axis {k} {'below grid.lo' if side == 'lo' else 'above grid.hi'}"
                     f"[{k}] = {edge:g} ({share:.2%} of the sampled mass, as far as "
                     f"{o['farthest']:.4g}: widen to {'<=' if side == 'lo' else '>='} "
                     f"{o['farthest']:.3g})")
    return "; samples left the grid's box on " + "; ".join(parts)


def _repeat_detail(run: _Run, fraction: float, n_bad: int | None,
                   outside: list[dict[str, Any]]) -> str:
    why = (f"the iterates repeat: {n_bad} trajectories enter X_d while the density "
           f"puts {'no' if fraction == 0 else 'too little'} mass on X_d's grid nodes for "
           "the multiplier to act on (they enter X_d between nodes, where the grid is too "
           "coarse for a thin X_d, or outside the grid's box)")
    return why + _box_hint(run, outside)


def _infeasible_detail(run: _Run, state: LoopState, fraction: float, starts: Any,
                       outside: list[dict[str, Any]]) -> str:
    named = ""
    if starts:
        shown = "; ".join("[" + ", ".join(f"{v:.4g}" for v in s) + "]" for s in starts[:5])
        named = f"; trajectories from these starts still enter X_d: {shown}"
    return (f"the problem looks infeasible from these initial states: sigma grew "
            f"geometrically for {state.flat} iterations (step x{2 ** state.flat:g}) while "
            f"the danger mass fraction stayed at {fraction:.3g} (it was {state.flat_ref:.3g})"
            f"{named}" + _box_hint(run, outside))


def _progress_bar(st: SynthesisSettings, state: LoopState) -> Any:
    from tqdm.auto import tqdm

    # no total: the ascent's length is not known, and max_iter is a cap, not an estimate
    return tqdm(total=None, initial=state.k, desc="Algorithm 1", unit="it",
                dynamic_ncols=True)


def _update_bar(bar: Any, state: LoopState) -> None:
    if bar is None:
        return
    r = state.history[-1]
    bar.update(1)
    bar.set_postfix(phase=r["phase"] + ("" if r["scale"] is None else f" x{r['scale']:.3g}"),
                    frac=f"{r['danger_fraction']:.2g}", unsafe=r["danger_trajectories"],
                    cost=_fmt(r["cost"]), refresh=False)


def _fmt(v: float | None) -> str:
    return "n/a" if v is None else f"{v:.4g}"


def _result(run: _Run, state: LoopState, k0: int, t_start: float) -> SynthesisResult:
    eng, st = run.engine, run.st
    it = state.best if state.best is not None else state.last
    if it is None:
        raise InvalidInput("the checkpoint holds no iterate to return: resume with a larger "
                         "`max_iter`")
    converged = it.safe
    # the last checkpoint is written: of the loop's arrays only the returned iterate's are
    # needed now (the others, 5 grid fields when it is not the last, would be held
    # through the optimality report's adjoint and solves, the run's peak of memory)
    state.best = state.last = it
    state.value = state.policy = state.base = None
    state.sigma = it.sigma
    opt: dict[str, Any] = {}
    if converged and st.optimality_solves > 0:
        first = state.history[0] if state.history else {}
        unc = first.get("primal_cost") if first.get("sigma_max") == 0 and \
            first.get("hjb_converged") else None
        hint = max((h["sigma_max"] for h in state.history), default=0.0)
        opt = optimality_report(eng, run.method, it.policy, hint, state.scale,
                                st.optimality_solves, unc)
        sim = state.history[it.k - 1].get("simulated_cost") \
            if 0 < it.k <= len(state.history) else None
        opt["simulated_cost"] = None if sim is None else sim / run.problem.supply.total
    message = _message(run, state, it)
    new = state.history[k0:]
    m = run.problem.u_lo.size
    return SynthesisResult(
        grid=run.grid,
        value=eng.result_array(it.value),
        policy=eng.result_array(it.policy).reshape((m,) + run.grid.shape)
        if eng.is_root else eng.result_array(it.policy),
        density=eng.result_array(it.density),
        sigma=eng.result_array(it.sigma),
        danger=eng.result_array(eng.danger).astype(bool),
        history=state.history,
        converged=converged,
        message=message,
        timings={
            "total": time.perf_counter() - t_start,
            "hjb": float(sum(h["t_hjb"] for h in new)),
            "density": float(sum(h["t_density"] for h in new)),
            "optimality": float(opt.get("seconds", 0.0)),
        },
        parameters=dict(run.problem.parameters),
        checks=it.checks,
        settings=st.to_dict() | eng.describe(),
        returned_iteration=it.k,
        optimality=opt,
        stop=state.stop,
        nominal_region_nodes=run.known_nodes,
    )


def _message(run: _Run, state: LoopState, it: Iterate) -> str:
    st, checks, k = run.st, it.checks, state.k
    fr = checks["danger_fraction"]
    tr = checks["trajectories"]
    traj = ("trajectory check not run" if tr.get("entered") is None
            else f"{tr['entered']} of {tr.get('of', '?')} simulated trajectories enter X_d")
    core = f"danger mass fraction {fr['value']:.3g} (tol {st.tol:g}), {traj}"
    if it.safe:
        first = next((h for h in state.history if h.get("safe")), None)
        how = ""
        if state.stop == "unconstrained":
            how = "; the unconstrained optimum is safe"
        elif first is not None and first["iteration"] != it.k and it.cost is not None:
            scale = state.history[it.k - 1].get("scale")
            how = (f"; refined: iterate {it.k} ({'' if scale is None else f'{scale:.3g} x '}"
                   f"the first safe multiplier) costs {it.cost:.4g} against "
                   f"{_fmt(first['cost'])} at the first safe iterate {first['iteration']}")
        cut = "" if state.stop != "max_iter" else "; refinement cut short by max_iter"
        note = ""
        rec = state.history[it.k - 1] if 0 < it.k <= len(state.history) else {}
        if rec.get("outside_fraction", 0.0) > OUTSIDE_NOTE and state.last_outside:
            note = "; note: " + _box_hint(run, state.last_outside)[2:]
        return f"converged in {k} iterations: {core}{how}{cut}{note}"
    failed = [name for name, c in checks.items() if not c["passed"]]
    why = {"max_iter": "max_iter reached", "repeat": "stalled", "infeasible": "infeasible"
           }.get(state.stop, "stopped")
    detail = f"; {state.stop_detail}" if state.stop_detail else ""
    return (f"NOT converged ({why} after {k} iterations; failed: {', '.join(failed)}): "
            f"{core}{detail}")
