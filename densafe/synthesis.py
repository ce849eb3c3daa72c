"""Algorithm 1: primal-dual synthesis of a safe controller, with checkpoints.

Each iteration solves the penalized HJB equation (eq. 16) for the multiplier ``sigma``,
computes the stationary density of the closed loop under the new policy, and takes a
projected ascent step on ``sigma`` over the danger set (step 5 of Algorithm 1):

.. math::

    \\sigma \\leftarrow \\max\\{0, \\sigma + \\alpha_k (\\rho_s - \\rho^{max}) 1_{X_d}\\}.

**The step** (``SynthesisSettings.step``). ``"fixed"`` is the paper's constant ``alpha``;
its right value depends on the units of the density and of the cost (it ranged from 20 to
3e4 between examples). ``"auto"`` (default) needs no tuning: the step is normalized so that
the node with the largest excess gains ``beta_k * S``, where ``S`` is the range of the
running cost over the grid and the input box (a cost rate, the unit of ``sigma``) and
``beta_0 = alpha``; ``beta`` doubles after every iteration in which the mass in ``X_d`` did
not at least halve. So the multiplier reaches any needed scale in logarithmically many
iterations, and a small excess still gets a full step (the fixed step stalls there,
``alpha * rho`` being tiny).

**The stopping test** is scale-free: the *danger mass fraction*
``kappa * mass(rho on X_d) / Phi_+`` (the share of the discounted occupation spent in
``X_d``) at most ``tol``; the paper's absolute test ``max_{X_d} (rho - rho_max)^+ <= eps``
is an option. ``converged`` is True only when every check behind it passed: that test,
no simulated trajectory entering ``X_d`` (with KDE, the estimator's own trajectories,
tested with the problem's danger function at every simulated state, so also between grid
nodes; with the other methods, a separate Monte Carlo run of the final policy), the HJB
solve converged (policy and linear residual) and the density's mass identity held.

The penalty the primal sees is the adjoint of the density estimator applied to ``sigma``.
For the discrete adjoint density that is ``sigma 1_Xd`` on the nodes, as in eq. (16). For
KDE, the Lagrangian term is ``<sigma, K_h * rho> = <K_h * sigma, rho>``: a sample at ``x``
adds ``(K_h * sigma)(x)`` to the constraint, so the primal penalty is ``sigma`` smoothed
by the same kernel. With the unsmoothed ``sigma 1_Xd`` a trajectory grazing ``X_d`` within
the bandwidth puts KDE mass on ``X_d`` while its discrete value never sees the penalty,
and the ascent stalls.
"""

from __future__ import annotations

import dataclasses
import hashlib
import inspect
import json
import math
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from densafe.density import stationary_density
from densafe.density.kde import kde_on_grid
from densafe.density.rollout import closed_loop, horizon_steps, rollout
from densafe.density.stationary import METHODS as DENSITY_FUNCTIONS
from densafe.grid import Grid
from densafe.hjb import HJBSettings, solve_hjb
from densafe.io import atomic_savez, atomic_write_json, grid_from_axes, load_npz, read_result_file
from densafe.policy import GridPolicy
from densafe.problem import SafeControlProblem
from densafe.resources import check_memory, hjb_bytes
from densafe.signals import check_interrupt, sigterm_as_interrupt
from densafe.supply import as_generator

__all__ = [
    "SafeControlProblem",
    "SynthesisSettings",
    "SynthesisResult",
    "synthesize",
    "load",
    "read_result_file",
    "grid_from_axes",
]

Array = NDArray[np.float64]
DENSITY_METHODS = ("kde", "adjoint", "characteristics")
STEPS = ("auto", "fixed")
CHECKPOINT = "checkpoint"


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
        The multiplier step (module docstring): scale-free and self-growing, or the
        paper's constant ``alpha``.
    alpha : float
        ``"fixed"``: the step ``alpha``. ``"auto"``: the first step's factor ``beta_0``
        (1 = one cost range at the node of largest excess).
    max_iter : int
        Primal-dual iterations at most.
    seed : int
        Seed of the KDE's initial states (common random numbers across iterations: the
        iteration is deterministic and its stopping test meaningful) and of the trajectory
        check.
    checkpoint_every : int
        Iterations between checkpoints (also written on Ctrl-C / SIGTERM and at the end).
    check_trajectories : int
        Runs of the trajectory check for the adjoint and characteristics methods (KDE checks
        its own trajectories).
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

    def __post_init__(self) -> None:
        if self.density not in DENSITY_METHODS:
            raise ValueError(f"`density` must be one of {DENSITY_METHODS}, got {self.density!r}")
        if self.step not in STEPS:
            raise ValueError(f"`step` must be one of {STEPS}, got {self.step!r}")
        _positive("tol", self.tol)
        if self.tol >= 1:
            raise ValueError(f"`tol` is a fraction of the total mass: it must be < 1, "
                             f"got {self.tol}")
        if self.eps is not None:
            _positive("eps", self.eps)
        _positive("alpha", self.alpha)
        if not (isinstance(self.rho_max, int | float) and math.isfinite(self.rho_max)
                and self.rho_max >= 0):
            raise ValueError(f"`rho_max` must be non-negative and finite, got {self.rho_max!r}")
        for name in ("max_iter", "checkpoint_every", "check_trajectories"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < 1:
                raise ValueError(f"`{name}` must be a positive integer, got {v!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int | np.integer) \
                or self.seed < 0:
            raise ValueError(f"`seed` must be a non-negative integer, got {self.seed!r}")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def _positive(name: str, v: Any) -> None:
    if isinstance(v, bool) or not isinstance(v, int | float | np.floating | np.integer) \
            or not (math.isfinite(float(v)) and v > 0):
        raise ValueError(f"`{name}` must be positive and finite, got {v!r}")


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
        ``policy`` and ``density`` are those of this ``sigma``, also after ``max_iter``.
    danger : ndarray of bool, shape grid.shape
    history : list of dict
        Per iteration: ``danger_fraction``, ``excess``, ``danger_trajectories``,
        ``primal_cost`` (``<phi_+, V>``), ``dual_cost`` (``<rho, C_u>``),
        ``penalty_cost`` (``<rho, penalty>``; with the adjoint density ``primal_cost =
        dual_cost + penalty_cost`` to solver precision, Lemma 2), ``sigma_max``,
        ``danger_mass``, ``step``, ``hjb_converged``, ``mass_check``, HJB iterations,
        seconds.
    converged : bool
        True only when every entry of ``checks`` passed.
    message : str
    checks : dict
        Each check behind ``converged`` with its numbers and ``passed``.
    timings : dict
    parameters : dict
        The problem's JSON description.
    settings : dict
        The :class:`SynthesisSettings` used.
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

    @property
    def iterations(self) -> int:
        return len(self.history)

    def controller(self, outside: str = "clamp") -> GridPolicy:
        """The safe policy as a runtime object (:class:`GridPolicy`)."""
        return GridPolicy(self.grid, self.policy, outside)

    def save(self, path: str | Path) -> Path:
        """Write ``path`` (.npz, no pickle) and its JSON sidecar ``path.with_suffix('.json')``.

        The npz holds ``axis_0 .. axis_{n-1}`` (the node coordinates), ``periodic`` (one
        bool per axis), ``value``, ``policy`` of shape ``(m, *grid.shape)``, ``density``,
        ``sigma`` and ``danger``.
        """
        p = Path(path)
        if p.suffix != ".npz":
            p = p.with_suffix(".npz")
        axes = {f"axis_{k}": a for k, a in enumerate(self.grid.axes)}
        atomic_savez(p, value=self.value, policy=self.policy, density=self.density,
                     sigma=self.sigma, danger=self.danger,
                     periodic=np.asarray(self.grid.periodic, dtype=bool), **axes)
        meta = {
            "format": "densafe.SynthesisResult/2",
            "converged": self.converged,
            "message": self.message,
            "iterations": self.iterations,
            "n_inputs": int(self.policy.shape[0]),
            "checks": self.checks,
            "settings": self.settings,
            "timings": self.timings,
            "history": self.history,
            "parameters": self.parameters,
        }
        atomic_write_json(p.with_suffix(".json"), meta)
        return p


def load(path: str | Path) -> SynthesisResult:
    """Load a :class:`SynthesisResult` written by :meth:`SynthesisResult.save` (no pickle)."""
    p, z, grid, pol = read_result_file(path)
    side = p.with_suffix(".json")
    try:
        meta = json.loads(side.read_text(encoding="utf-8")) if side.exists() else {}
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ValueError(f"{side}: not a valid JSON sidecar ({err})") from err
    for key in ("value", "density", "sigma"):
        if key not in z:
            raise ValueError(f"{p} has no `{key}` array: not a densafe synthesis result")
        if z[key].shape != grid.shape:
            raise ValueError(f"{p}: `{key}` has shape {z[key].shape}, expected {grid.shape}")
    return SynthesisResult(
        grid=grid,
        value=z["value"],
        policy=pol,
        density=z["density"],
        sigma=z["sigma"],
        danger=z["danger"].astype(bool) if "danger" in z else np.zeros(grid.shape, bool),
        history=list(meta.get("history", [])),
        converged=bool(meta.get("converged", False)),
        message=str(meta.get("message", "")),
        timings=dict(meta.get("timings", {})),
        parameters=dict(meta.get("parameters", {})),
        checks=dict(meta.get("checks", {})),
        settings=dict(meta.get("settings", {})),
    )


# ---------------------------------------------------------------------- checkpoints
def _fingerprint_parts(
    grid: Grid, problem: SafeControlProblem, settings: dict[str, Any]
) -> dict[str, str]:
    def h(obj: Any) -> str:
        blob = json.dumps(obj, sort_keys=True, default=str)
        return hashlib.sha256(blob.encode()).hexdigest()[:16]

    return {"grid": h(repr(grid)), "problem": h(dict(problem.parameters)),
            "settings": h(settings)}


def _fingerprint(parts: dict[str, str]) -> str:
    return hashlib.sha256(json.dumps(parts, sort_keys=True).encode()).hexdigest()[:16]


def _write_checkpoint(ckdir: Path, state: dict[str, Any], fingerprint: str,
                      parts: dict[str, str], settings: dict[str, Any]) -> None:
    arrays: dict[str, Any] = {"sigma": state["sigma"], "iteration": np.int64(state["k"])}
    if state["V"] is not None and state["u"] is not None:
        arrays.update(value=state["V"], policy=state["u"])
    if state["bandwidth"] is not None:
        arrays["bandwidth"] = np.asarray(state["bandwidth"], dtype=float)
    if state.get("pending") and state.get("rho") is not None:
        arrays["density"] = state["rho"]  # the last iteration's step 5 is still to be taken
    atomic_savez(ckdir / f"{CHECKPOINT}.npz", **arrays)
    atomic_write_json(ckdir / f"{CHECKPOINT}.json", {
        "iteration": state["k"], "fingerprint": fingerprint, "fingerprint_parts": parts,
        "settings": settings, "beta": state["beta"], "scale": state["scale"],
        "prev_fraction": state["prev_fraction"], "history": state["history"],
        "pending_ascent": bool(state.get("pending") and state.get("rho") is not None),
    })


def _read_checkpoint(ckdir: Path, fingerprint: str, parts: dict[str, str],
                     settings: dict[str, Any], grid: Grid, m: int) -> dict[str, Any]:
    npz = ckdir / f"{CHECKPOINT}.npz"
    side = ckdir / f"{CHECKPOINT}.json"
    if not npz.exists() or not side.exists():
        raise FileNotFoundError(f"no checkpoint in {ckdir} (expected {npz.name} and {side.name})")
    try:
        meta = json.loads(side.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ValueError(f"{side}: not a valid checkpoint sidecar ({err})") from err
    if not isinstance(meta, dict) or "fingerprint" not in meta:
        raise ValueError(f"{side}: not a densafe checkpoint (no fingerprint)")
    if meta.get("fingerprint") != fingerprint:
        old = meta.get("fingerprint_parts") or {}
        differ = [k for k in parts if old.get(k) != parts[k]]
        detail = ""
        if "settings" in differ and isinstance(meta.get("settings"), dict):
            keys = sorted(k for k in set(settings) | set(meta["settings"])
                          if settings.get(k) != meta["settings"].get(k))
            detail = " (settings that differ: " + ", ".join(
                f"{k}: {meta['settings'].get(k)!r} -> {settings.get(k)!r}" for k in keys) + ")"
        raise ValueError(
            f"the checkpoint in {ckdir} belongs to another run: its "
            f"{' and '.join(differ) or 'fingerprint'} differ{detail}"
        )
    try:
        z = load_npz(npz)
    except Exception as err:  # a truncated or foreign file: say which one
        raise ValueError(f"{npz}: unreadable checkpoint ({type(err).__name__}: {err})") from err
    sigma = z.get("sigma")
    if sigma is None or sigma.shape != grid.shape or not np.all(np.isfinite(sigma)) \
            or np.any(sigma < 0):
        raise ValueError(f"{npz}: `sigma` must be finite, non-negative, shape {grid.shape}")
    V, u = z.get("value"), z.get("policy")
    if V is not None and (V.shape != grid.shape or not np.all(np.isfinite(V))):
        raise ValueError(f"{npz}: `value` must be finite with shape {grid.shape}")
    if u is not None and (u.shape != (m,) + grid.shape or not np.all(np.isfinite(u))):
        raise ValueError(f"{npz}: `policy` must be finite with shape {(m,) + grid.shape}")
    k = meta.get("iteration")
    hist = meta.get("history")
    if not isinstance(k, int) or k < 0 or not isinstance(hist, list) or len(hist) != k:
        raise ValueError(f"{side}: inconsistent iteration count / history")
    for key in ("beta", "scale"):
        v = meta.get(key)
        if not isinstance(v, int | float) or not (math.isfinite(v) and v > 0):
            raise ValueError(f"{side}: `{key}` must be positive and finite, got {v!r}")
    rho = None
    if meta.get("pending_ascent"):
        rho = z.get("density")
        if rho is None or rho.shape != grid.shape or not np.all(np.isfinite(rho)):
            raise ValueError(f"{npz}: `density` must be finite with shape {grid.shape}")
        if not hist or "danger_fraction" not in hist[-1]:
            raise ValueError(f"{side}: a pending step needs the last history record")
    return {"k": k, "sigma": sigma, "V": V, "u": u, "history": hist,
            "bandwidth": z.get("bandwidth"), "beta": float(meta["beta"]),
            "scale": float(meta["scale"]), "prev_fraction": meta.get("prev_fraction"),
            "pending": rho is not None, "rho": rho}


# ------------------------------------------------------------------------- helpers
def cost_scale(problem: SafeControlProblem, grid: Grid) -> float:
    """``S``: the range of the running cost over the grid nodes and the input box.

    Evaluated at every node for the box's corners and centre; the unit of ``sigma`` (a cost
    rate). Never zero (falls back to 1 for a cost that is constant there).
    """
    x = grid.points()
    lo, hi = problem.u_lo, problem.u_hi
    m = lo.size
    cands = [0.5 * (lo + hi)]
    if m <= 4:
        for corner in np.array(np.meshgrid(*[(lo[j], hi[j]) for j in range(m)],
                                           indexing="ij")).reshape(m, -1).T:
            cands.append(corner)
    else:
        cands += [lo, hi]
    cmin, cmax = np.inf, -np.inf
    for c in cands:
        u = np.broadcast_to(c.reshape((m,) + (1,) * grid.ndim), (m,) + grid.shape)
        v = np.asarray(problem.cost(x, np.ascontiguousarray(u)), dtype=float)
        if not np.all(np.isfinite(v)):
            raise ValueError("`cost` returned a non-finite value on the grid")
        cmin, cmax = min(cmin, float(v.min())), max(cmax, float(v.max()))
    S = cmax - cmin
    return S if S > 0 and math.isfinite(S) else 1.0


def _check_density_options(method: str, opts: Mapping[str, Any]) -> None:
    fn = DENSITY_FUNCTIONS[method]
    params = inspect.signature(fn).parameters
    allowed = {n for n, p in params.items() if p.kind == inspect.Parameter.KEYWORD_ONLY}
    for key in opts:
        if key not in allowed:
            raise ValueError(
                f"density option `{key}` is not an option of density {method!r}; "
                f"allowed: {sorted(allowed)}"
            )


def _trajectory_check(problem: SafeControlProblem, grid: Grid, policy: Array, n: int,
                      seed: int) -> dict[str, Any]:
    """Simulate ``n`` runs of the grid policy from the supply; count those entering X_d.

    The step keeps every run within half a cell per step (``max |f_k| dt <= dx_k / 2``
    over the grid nodes), the horizon is that of the KDE (``exp(-kappa T) < 1e-3``).
    """
    pol = GridPolicy(grid, policy)
    x = grid.points()
    f = np.asarray(problem.dynamics(x, pol.table), dtype=float)
    rate = float(np.max(np.abs(f).reshape(grid.ndim, -1) / grid.spacing[:, None]))
    dt = 0.5 / rate if rate > 0 else 1.0
    T = math.log(1e3) / problem.kappa
    dt = min(dt, T / 50)
    steps = horizon_steps(problem.kappa, dt, 1e-3)
    x0 = problem.supply.sample(n, as_generator(seed + 7919))
    ro = rollout(closed_loop(problem.dynamics, pol), x0, t_s=dt, n_steps=steps,
                 record_every=steps, danger=problem.danger,
                 wrap=grid.wrap if grid.any_periodic else None)
    entered = np.asarray(ro.entered_danger, dtype=bool)
    return {"entered": int(entered.sum()), "of": int(n), "dt": dt, "horizon": steps * dt}


def _mass_check_summary(dens: Any) -> dict[str, Any]:
    mc = getattr(dens, "mass_check", None)
    if mc is None:
        return {"passed": False, "message": "the density method reported no mass check"}
    return {"passed": bool(mc.passed), "message": str(getattr(mc, "message", "")),
            "expected": float(mc.expected), "measured": float(mc.measured)}


# --------------------------------------------------------------------------- Algorithm 1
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
    **overrides: Any,
) -> SynthesisResult:
    """Algorithm 1: dual ascent on ``sigma`` until the density in ``X_d`` is below tolerance.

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
        Where checkpoints go: every ``settings.checkpoint_every`` iterations, on Ctrl-C or
        SIGTERM, and at the end.
    resume : bool
        Continue from the checkpoint in ``checkpoint_dir``; the result equals that of an
        uninterrupted run with the same seed.
    progress : bool
        A tqdm bar with the iteration, the danger mass fraction, the trajectories in
        ``X_d`` and the cost.
    callback : callable, optional
        ``callback(k, record)`` after each iteration.
    **overrides
        Any :class:`SynthesisSettings` field by keyword (``density="adjoint"``,
        ``max_iter=50``, ...); an unknown keyword raises TypeError.

    Returns
    -------
    SynthesisResult
    """
    t_start = time.perf_counter()
    st = _settings(settings, overrides)
    if not isinstance(problem, SafeControlProblem):
        raise TypeError(f"`problem` must be a SafeControlProblem, got {type(problem).__name__}")
    if not isinstance(grid, Grid):
        raise TypeError(f"`grid` must be a densafe.Grid, got {type(grid).__name__}")
    if resume and checkpoint_dir is None:
        raise ValueError("`resume=True` needs `checkpoint_dir`")
    check_memory(hjb_bytes(grid.size, grid.ndim, problem.u_lo.size) + 6 * 8 * grid.size,
                 f"Algorithm 1 on a grid of {grid.size:,} nodes {grid.shape}")
    opts = dict(density_options or {})
    _check_density_options(st.density, opts)
    kde = st.density == "kde"
    if kde:
        opts.setdefault("rng", st.seed)
        opts.setdefault("danger", problem.danger)
    danger = problem.danger_mask(grid)
    if not danger.any():
        raise ValueError("the danger set has no grid node: nothing to synthesize against")
    if danger.all():
        raise ValueError("the danger set covers every grid node: no safe state to reach")
    phi = problem.supply.on_grid(grid)  # raises when the supply has no mass on the grid
    if np.any(danger & (phi > 0)) and float(phi[danger].sum() / phi.sum()) > 0.5:
        raise ValueError(
            "more than half of the supply phi_+ starts inside the danger set: no controller "
            "can make that safe (move the supply or the danger set)"
        )
    vol = grid.cell_volume
    x = grid.points()
    m = problem.u_lo.size
    # what changes the iterates; max_iter and checkpoint_every may differ on resume
    settings_desc = {k: v for k, v in st.to_dict().items()
                     if k not in ("max_iter", "checkpoint_every")} | {
        "density_options": {k: v for k, v in opts.items() if k not in ("danger", "compiled")}}
    parts = _fingerprint_parts(grid, problem, settings_desc)
    fp = _fingerprint(parts)
    ckdir = None if checkpoint_dir is None else Path(checkpoint_dir)

    state: dict[str, Any] = {
        "k": 0, "sigma": np.zeros(grid.shape), "V": None, "u": None, "history": [],
        "bandwidth": opts.get("bandwidth"), "beta": float(st.alpha), "scale": None,
        "prev_fraction": None, "pending": False, "rho": None,
    }
    if resume:
        assert ckdir is not None
        state = _read_checkpoint(ckdir, fp, parts, settings_desc, grid, m)
        if kde and opts.get("bandwidth") is None and state["bandwidth"] is not None:
            opts["bandwidth"] = state["bandwidth"]  # the bandwidth the interrupted run fixed
        if state["k"] >= st.max_iter:
            raise ValueError(
                f"the checkpoint is at iteration {state['k']}: raise `max_iter` to go on")
    if state["scale"] is None:
        state["scale"] = cost_scale(problem, grid) if st.step == "auto" else 1.0
    if state["pending"]:
        # the run stopped (max_iter) after step 4: take its step 5 now, as an
        # uninterrupted run would have
        last = state["history"][-1]
        state["sigma"] = _ascent(st, state, np.where(danger, state["rho"] - st.rho_max, 0.0),
                                 float(last["danger_fraction"]))
        state["pending"], state["rho"] = False, None
    k0 = state["k"]

    def checkpoint() -> None:
        if ckdir is not None:
            state["bandwidth"] = opts.get("bandwidth")
            _write_checkpoint(ckdir, state, fp, parts, settings_desc)

    def penalty(sig: Array) -> tuple[Array, NDArray[np.bool_] | None]:
        """The primal penalty for the multiplier ``sig``: the estimator's adjoint."""
        if not kde or not np.any(sig > 0):
            return sig, danger
        h = opts.get("bandwidth")
        if h is None:
            return sig, danger
        on = sig.ravel() > 0
        smooth = kde_on_grid(grid, x.reshape(grid.ndim, -1)[:, on], sig.ravel()[on] * vol, h)
        return smooth, None

    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=st.max_iter, initial=k0, desc="Algorithm 1", unit="it",
                   dynamic_ncols=True)
    total_mass = problem.supply.total / problem.kappa
    history: list[dict[str, Any]] = state["history"]
    sol = dens = None
    sigma_used = state["sigma"]
    checks: dict[str, Any] = {}
    converged = False
    message = ""
    try:
        with sigterm_as_interrupt():
            while state["k"] < st.max_iter:
                t0 = time.perf_counter()
                sigma_used = state["sigma"]
                # step 3: the primal, warm-started from the previous V and policy
                pen, pen_set = penalty(sigma_used)
                sol = solve_hjb(grid, dynamics=problem.dynamics, cost=problem.cost,
                                kappa=problem.kappa, u_lo=problem.u_lo, u_hi=problem.u_hi,
                                sigma=pen, danger=pen_set, initial_value=state["V"],
                                initial_policy=state["u"], settings=hjb_settings)
                t1 = time.perf_counter()
                # step 4: the dual, the stationary density under u*
                dens = stationary_density(grid, problem.dynamics, GridPolicy(grid, sol.policy),
                                          problem.supply, problem.kappa, method=st.density,
                                          **opts)
                t2 = time.perf_counter()
                if kde and opts.get("bandwidth") is None:
                    # fix the bandwidth chosen on the first iteration for all later ones
                    opts["bandwidth"] = np.asarray(dens.info["bandwidth"], dtype=float)
                rho = dens.density
                viol = np.where(danger, rho - st.rho_max, 0.0)
                excess = float(max(0.0, viol.max()))
                d_mass = float(np.sum(rho[danger]) * vol)
                fraction = d_mass / total_mass
                c_u = np.asarray(problem.cost(x, sol.policy), dtype=float)
                n_bad = dens.n_danger_trajectories if kde else None
                density_ok = fraction <= st.tol and (st.eps is None or excess <= st.eps)
                mass = _mass_check_summary(dens)
                record: dict[str, Any] = {
                    "iteration": state["k"] + 1,
                    "danger_fraction": fraction,
                    "excess": excess,
                    "danger_trajectories": n_bad,
                    "primal_cost": float(np.sum(phi * sol.value) * vol),
                    "dual_cost": float(np.sum(rho * c_u) * vol),
                    "penalty_cost": float(np.sum(rho * pen) * vol)
                    if pen_set is None else float(np.sum(rho * pen * pen_set) * vol),
                    "danger_mass": d_mass,
                    "sigma_max": float(sigma_used.max()),
                    "step": state["beta"] * state["scale"],
                    "hjb_iterations": sol.iterations,
                    "hjb_converged": bool(sol.converged),
                    "mass_check": bool(mass["passed"]),
                    "t_hjb": t1 - t0,
                    "t_density": t2 - t1,
                }
                traj = None
                if density_ok and not kde:
                    traj = _trajectory_check(problem, grid, sol.policy, st.check_trajectories,
                                             st.seed)
                    n_bad = traj["entered"]
                    record["danger_trajectories"] = n_bad
                record["elapsed"] = time.perf_counter() - t_start
                history.append(record)
                state["k"] += 1
                state["V"], state["u"] = sol.value, sol.policy
                state["pending"], state["rho"] = True, rho
                if callback is not None:
                    callback(state["k"], record)
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix(frac=f"{fraction:.2g}", unsafe=n_bad,
                                    cost=f"{record['primal_cost']:.4g}", refresh=False)
                checks = _checks(st, fraction, excess, n_bad, kde, dens, traj, sol, mass)
                # step 7: the stopping test on the density just computed
                if density_ok and n_bad == 0:
                    state["pending"], state["rho"] = False, None  # done: no step 5
                    break
                if state["k"] >= st.max_iter:
                    break  # keep sigma consistent with the policy it produced
                # step 5: projected ascent on sigma over X_d
                state["sigma"] = _ascent(st, state, viol, fraction)
                state["pending"], state["rho"] = False, None
                if ckdir is not None and state["k"] % st.checkpoint_every == 0:
                    checkpoint()
                check_interrupt()  # a SIGTERM swallowed inside a compiler callback
    except KeyboardInterrupt:
        checkpoint()
        if bar is not None:
            bar.close()
        raise
    if bar is not None:
        bar.close()
    checkpoint()
    assert sol is not None and dens is not None
    converged = bool(checks) and all(c["passed"] for c in checks.values())
    message = _message(converged, checks, state["k"], st)
    total = time.perf_counter() - t_start
    new = history[k0:]
    return SynthesisResult(
        grid=grid,
        value=sol.value,
        policy=sol.policy.reshape((m,) + grid.shape),
        density=dens.density,
        sigma=sigma_used,
        danger=danger,
        history=history,
        converged=converged,
        message=message,
        timings={
            "total": total,
            "hjb": float(sum(h["t_hjb"] for h in new)),
            "density": float(sum(h["t_density"] for h in new)),
        },
        parameters=dict(problem.parameters),
        checks=checks,
        settings=st.to_dict(),
    )


def _settings(
    settings: SynthesisSettings | None, overrides: Mapping[str, Any]
) -> SynthesisSettings:
    st = settings or SynthesisSettings()
    if not isinstance(st, SynthesisSettings):
        raise TypeError(f"`settings` must be a SynthesisSettings, got {type(st).__name__}")
    names = {f.name for f in dataclasses.fields(SynthesisSettings)}
    for key in overrides:
        if key not in names:
            raise TypeError(f"synthesize() got an unexpected keyword argument {key!r}")
    return dataclasses.replace(st, **overrides) if overrides else st


def _ascent(st: SynthesisSettings, state: dict[str, Any], viol: Array, fraction: float,
            global_max: Callable[[float], float] | None = None) -> Array:
    """Step 5: the projected multiplier step (fixed, or scale-free with growth).

    ``viol`` may be one rank's block of the field; ``global_max`` then reduces the block's
    peak over all ranks (the PETSc backend), so every rank takes the same step.
    """
    sigma: Array = state["sigma"]
    if st.step == "fixed":
        return np.maximum(0.0, sigma + st.alpha * viol)
    prev = state["prev_fraction"]
    if prev is not None and fraction > 0.5 * prev:
        state["beta"] *= 2.0  # the mass in X_d did not halve: grow the step
    state["prev_fraction"] = fraction
    peak = float(np.max(viol, initial=-np.inf))
    if global_max is not None:
        peak = global_max(peak)
    if peak <= 0.0:
        return sigma
    step = state["beta"] * state["scale"] / peak
    # viol and sigma vanish off X_d
    result: Array = np.maximum(0.0, sigma + step * viol)
    return result


def _checks(st: SynthesisSettings, fraction: float, excess: float, n_bad: int | None,
            kde: bool, dens: Any, traj: dict[str, Any] | None, sol: Any,
            mass: dict[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {
        "danger_fraction": {"value": fraction, "tol": st.tol, "passed": fraction <= st.tol},
    }
    if st.eps is not None:
        out["excess"] = {"value": excess, "eps": st.eps, "passed": excess <= st.eps}
    if kde:
        n = int(dens.info.get("n_trajectories", 0))
        out["trajectories"] = {"entered": n_bad, "of": n, "source": "kde samples",
                               "passed": n_bad == 0}
    elif traj is not None:
        out["trajectories"] = traj | {"source": "trajectory check",
                                      "passed": traj["entered"] == 0}
    else:
        out["trajectories"] = {"entered": None, "passed": False,
                               "source": "not run (the density test did not pass)"}
    lin = sol.linear_converged
    out["hjb"] = {"converged": bool(sol.converged), "linear_converged": bool(lin),
                  "residual": float(sol.residual_history[-1]) if sol.residual_history else None,
                  "message": sol.message, "passed": bool(sol.converged and lin)}
    out["mass_identity"] = mass
    return out


def _message(converged: bool, checks: dict[str, Any], k: int, st: SynthesisSettings) -> str:
    fr = checks["danger_fraction"]
    tr = checks["trajectories"]
    traj = ("trajectory check not run" if tr.get("entered") is None
            else f"{tr['entered']} of {tr.get('of', '?')} simulated trajectories enter X_d")
    core = f"danger mass fraction {fr['value']:.3g} (tol {st.tol:g}), {traj}"
    if converged:
        return f"converged in {k} iterations: {core}"
    failed = [name for name, c in checks.items() if not c["passed"]]
    why = "max_iter reached" if k >= st.max_iter else "stopped"
    return f"NOT converged ({why} after {k} iterations; failed: {', '.join(failed)}): {core}"
