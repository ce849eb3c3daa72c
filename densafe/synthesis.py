"""Algorithm 1: primal-dual synthesis of a safe controller, with checkpoints.

Each iteration solves the penalized HJB equation (eq. 16) for the multiplier ``sigma``,
computes the stationary density of the closed loop under the new policy, and takes a
projected ascent step on ``sigma`` over the danger set:

.. math::

    \\sigma \\leftarrow \\max\\{0, \\sigma + \\alpha (\\rho_s - \\rho^{max}) 1_{X_d}\\}

until ``max over X_d of (rho_s - rho_max) <= eps``.

The penalty the primal sees is the adjoint of the density estimator applied to ``sigma``.
For the discrete adjoint density that is ``sigma 1_Xd`` on the nodes, as in eq. (16). For
KDE, the Lagrangian term is ``<sigma, K_h * rho> = <K_h * sigma, rho>``: a sample at ``x``
adds ``(K_h * sigma)(x)`` to the constraint, so the primal penalty is ``sigma`` smoothed
by the same kernel. With the unsmoothed ``sigma 1_Xd`` a trajectory grazing ``X_d`` within
the bandwidth puts KDE mass on ``X_d`` while its discrete value never sees the penalty,
and the ascent stalls.
"""

from __future__ import annotations

import hashlib
import json
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from densafe.density import stationary_density
from densafe.density.kde import kde_on_grid
from densafe.grid import Grid
from densafe.hjb import HJBSettings, solve_hjb
from densafe.io import atomic_savez, atomic_write_json, grid_from_axes, load_npz, read_result_file
from densafe.policy import GridPolicy
from densafe.problem import SafeControlProblem

__all__ = ["SafeControlProblem", "SynthesisResult", "synthesize", "load", "read_result_file",
           "grid_from_axes"]

Array = NDArray[np.float64]
DENSITY_METHODS = ("kde", "adjoint", "characteristics")
CHECKPOINT = "checkpoint"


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
        The multiplier (zero off the danger set).
    danger : ndarray of bool, shape grid.shape
    history : list of dict
        Per iteration: ``excess``, ``primal_cost`` (``<phi_+, V>``), ``dual_cost``
        (``<rho, C_u>``), ``penalty_cost`` (``<rho, penalty>``; with the adjoint density
        ``primal_cost = dual_cost + penalty_cost`` to solver precision, Lemma 2),
        ``sigma_max``, ``danger_mass``, HJB iterations, seconds.
    converged : bool
        The density excess in ``X_d`` fell to ``eps`` or below.
    message : str
    timings : dict
    parameters : dict
        The problem's JSON description.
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

    @property
    def iterations(self) -> int:
        return len(self.history)

    def controller(self) -> GridPolicy:
        """The safe policy as a runtime object."""
        return GridPolicy(self.grid, self.policy)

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
            "format": "densafe.SynthesisResult/1",
            "converged": self.converged,
            "message": self.message,
            "iterations": self.iterations,
            "n_inputs": int(self.policy.shape[0]),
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
    meta = json.loads(side.read_text()) if side.exists() else {}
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
    )


# --------------------------------------------------------------------------- Algorithm 1
def _fingerprint(grid: Grid, problem: SafeControlProblem, settings: dict[str, Any]) -> str:
    blob = json.dumps(
        {"grid": repr(grid), "parameters": problem.parameters, "settings": settings},
        sort_keys=True, default=str,
    )
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def _write_checkpoint(
    ckdir: Path, k: int, sigma: Array, V: Array | None, u: Array | None,
    history: list[dict[str, Any]], fingerprint: str, seed: int, bandwidth: Any = None,
) -> None:
    arrays: dict[str, Any] = {"sigma": sigma, "iteration": np.int64(k)}
    if V is not None and u is not None:
        arrays.update(value=V, policy=u)
    if bandwidth is not None:
        arrays["bandwidth"] = np.asarray(bandwidth, dtype=float)
    atomic_savez(ckdir / f"{CHECKPOINT}.npz", **arrays)
    atomic_write_json(ckdir / f"{CHECKPOINT}.json",
                      {"iteration": k, "fingerprint": fingerprint, "seed": seed,
                       "history": history})


def _read_checkpoint(
    ckdir: Path, fingerprint: str
) -> tuple[int, Array, Array | None, Array | None, list[dict[str, Any]], Array | None]:
    npz = ckdir / f"{CHECKPOINT}.npz"
    side = ckdir / f"{CHECKPOINT}.json"
    if not npz.exists() or not side.exists():
        raise FileNotFoundError(f"no checkpoint in {ckdir} (expected {npz.name} and {side.name})")
    meta = json.loads(side.read_text())
    if meta.get("fingerprint") != fingerprint:
        raise ValueError(
            f"the checkpoint in {ckdir} belongs to another problem or settings "
            f"(fingerprint {meta.get('fingerprint')} != {fingerprint})"
        )
    z = load_npz(npz)
    return (int(meta["iteration"]), z["sigma"], z.get("value"), z.get("policy"),
            list(meta["history"]), z.get("bandwidth"))


def synthesize(
    problem: SafeControlProblem,
    grid: Grid,
    *,
    density: str = "kde",
    alpha: float = 1.0,
    rho_max: float = 0.0,
    eps: float = 1e-3,
    max_iter: int = 300,
    density_options: Mapping[str, Any] | None = None,
    seed: int = 0,
    hjb_settings: HJBSettings | None = None,
    checkpoint_dir: str | Path | None = None,
    checkpoint_every: int = 10,
    resume: bool = False,
    progress: bool = True,
    callback: Callable[[int, dict[str, Any]], None] | None = None,
) -> SynthesisResult:
    """Algorithm 1: dual ascent on ``sigma`` until the density in ``X_d`` is below tolerance.

    Parameters
    ----------
    problem : SafeControlProblem
    grid : Grid
    density : {"kde", "adjoint", "characteristics"}
        How ``rho_s`` is computed (:func:`densafe.density.stationary_density`).
    alpha : float
        Step size of the multiplier update, ``> 0``.
    rho_max : float
        Density tolerated in ``X_d`` (0: the constraint is absolute).
    eps : float
        Stop when ``max_{X_d} (rho_s - rho_max)^+ <= eps``.
    max_iter : int
        Primal-dual iterations at most; reaching it sets ``converged=False``.
    density_options : mapping, optional
        Passed to the density method (e.g. ``n_trajectories``, ``t_s``, ``bandwidth``).
    seed : int
        KDE seed. Every iteration draws the same initial states (common random numbers), so
        the iteration is deterministic and its stopping test meaningful.
    hjb_settings : HJBSettings, optional
    checkpoint_dir : path, optional
        Where checkpoints go: every ``checkpoint_every`` iterations and on Ctrl-C.
    resume : bool
        Continue from the checkpoint in ``checkpoint_dir``; the result equals that of an
        uninterrupted run with the same seed.
    progress : bool
        A tqdm bar with the iteration, the density excess, the cost and the time.
    callback : callable, optional
        ``callback(k, record)`` after each iteration.

    Returns
    -------
    SynthesisResult
    """
    t_start = time.perf_counter()
    if density not in DENSITY_METHODS:
        raise ValueError(f"`density` must be one of {DENSITY_METHODS}, got {density!r}")
    for name, v in (("alpha", alpha), ("eps", eps)):
        if not (np.isfinite(v) and v > 0):
            raise ValueError(f"`{name}` must be positive, got {v}")
    if not (np.isfinite(rho_max) and rho_max >= 0):
        raise ValueError(f"`rho_max` must be non-negative, got {rho_max}")
    if int(max_iter) < 1:
        raise ValueError(f"`max_iter` must be at least 1, got {max_iter}")
    if int(checkpoint_every) < 1:
        raise ValueError(f"`checkpoint_every` must be at least 1, got {checkpoint_every}")
    if resume and checkpoint_dir is None:
        raise ValueError("`resume=True` needs `checkpoint_dir`")
    opts = dict(density_options or {})
    if density == "kde":
        opts.setdefault("rng", seed)
    danger = problem.danger_mask(grid)
    if not danger.any():
        raise ValueError("the danger set has no grid node: nothing to synthesize against")
    phi = problem.supply.on_grid(grid)  # raises when the supply has no mass on the grid
    vol = grid.cell_volume
    x = grid.points()
    m = problem.u_lo.size
    settings_desc = {"density": density, "alpha": alpha, "rho_max": rho_max, "eps": eps,
                     "seed": seed, "density_options": {k: v for k, v in opts.items()}}
    fp = _fingerprint(grid, problem, settings_desc)

    def checkpoint() -> None:
        assert ckdir is not None
        _write_checkpoint(ckdir, k, sigma, V, u, history, fp, seed, opts.get("bandwidth"))

    ckdir = None if checkpoint_dir is None else Path(checkpoint_dir)

    sigma = np.zeros(grid.shape)
    V: Array | None = None
    u: Array | None = None
    history: list[dict[str, Any]] = []
    k0 = 0
    if resume:
        assert ckdir is not None
        k0, sigma, V, u, history, h_saved = _read_checkpoint(ckdir, fp)
        if density == "kde" and opts.get("bandwidth") is None and h_saved is not None:
            opts["bandwidth"] = h_saved  # the bandwidth the interrupted run had fixed
        if k0 >= max_iter:
            raise ValueError(f"the checkpoint is at iteration {k0}: raise `max_iter` to go on")

    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=int(max_iter), initial=k0, desc="Algorithm 1", unit="it",
                   dynamic_ncols=True)
    converged = False
    message = ""
    last: dict[str, Any] = {}
    dens = None
    sol = None
    k = k0
    nodes = x.reshape(grid.ndim, -1)

    def penalty(sig: Array) -> tuple[Array, NDArray[np.bool_] | None]:
        """The primal penalty for the multiplier ``sig``: the estimator's adjoint."""
        if density != "kde" or not np.any(sig > 0):
            return sig, danger
        h = opts.get("bandwidth")
        if h is None:
            return sig, danger
        on = sig.ravel() > 0
        smooth = kde_on_grid(grid, nodes[:, on], sig.ravel()[on] * vol, h)
        return smooth, None

    try:
        while k < max_iter:
            t0 = time.perf_counter()
            # step 3: the primal, warm-started from the previous V and policy
            pen, pen_set = penalty(sigma)
            sol = solve_hjb(grid, dynamics=problem.dynamics, cost=problem.cost,
                            kappa=problem.kappa, u_lo=problem.u_lo, u_hi=problem.u_hi,
                            sigma=pen, danger=pen_set, initial_value=V, initial_policy=u,
                            settings=hjb_settings)
            t1 = time.perf_counter()
            # step 4: the dual, the stationary density under u*
            dens = stationary_density(grid, problem.dynamics, GridPolicy(grid, sol.policy),
                                      problem.supply, problem.kappa, method=density, **opts)
            t2 = time.perf_counter()
            if density == "kde" and opts.get("bandwidth") is None:
                # fix the bandwidth chosen on the first iteration for all later ones
                opts["bandwidth"] = np.asarray(dens.info["bandwidth"], dtype=float)
            rho = dens.density
            viol = np.where(danger, rho - rho_max, 0.0)
            excess = float(max(0.0, viol.max()))
            c_u = np.asarray(problem.cost(x, sol.policy), dtype=float)
            last = {
                "iteration": k + 1,
                "excess": excess,
                "primal_cost": float(np.sum(phi * sol.value) * vol),
                "dual_cost": float(np.sum(rho * c_u) * vol),
                "penalty_cost": float(np.sum(rho * pen) * vol)
                if pen_set is None else float(np.sum(rho * pen * pen_set) * vol),
                "danger_mass": float(np.sum(rho[danger]) * vol),
                "sigma_max": float(sigma.max()),
                "hjb_iterations": sol.iterations,
                "hjb_converged": sol.converged,
                "t_hjb": t1 - t0,
                "t_density": t2 - t1,
                "elapsed": time.perf_counter() - t_start,
            }
            history.append(last)
            V, u = sol.value, sol.policy
            k += 1
            if callback is not None:
                callback(k, last)
            if bar is not None:
                bar.update(1)
                bar.set_postfix(excess=f"{excess:.3g}", cost=f"{last['primal_cost']:.4g}",
                                refresh=False)
            # step 7: the stopping test on the density just computed
            if excess <= eps:
                converged = True
                message = (f"converged in {k} iterations: max density excess in X_d "
                           f"{excess:.3g} <= eps = {eps:g}")
                break
            # step 5: projected ascent on sigma over X_d
            sigma = np.maximum(0.0, sigma + alpha * viol) * danger
            if ckdir is not None and k % checkpoint_every == 0:
                checkpoint()
    except KeyboardInterrupt:
        if ckdir is not None:
            checkpoint()
        if bar is not None:
            bar.close()
        raise
    if bar is not None:
        bar.close()
    if not converged:
        message = (f"NOT converged: max_iter = {max_iter} reached with density excess "
                   f"{last.get('excess', float('nan')):.3g} > eps = {eps:g} in X_d")
    if ckdir is not None:
        checkpoint()
    assert sol is not None and dens is not None
    total = time.perf_counter() - t_start
    return SynthesisResult(
        grid=grid,
        value=sol.value,
        policy=sol.policy.reshape((m,) + grid.shape),
        density=dens.density,
        sigma=sigma,
        danger=danger,
        history=history,
        converged=converged,
        message=message,
        timings={
            "total": total,
            "hjb": float(sum(h["t_hjb"] for h in history[-(k - k0):])) if k > k0 else 0.0,
            "density": float(sum(h["t_density"] for h in history[-(k - k0):])) if k > k0 else 0.0,
        },
        parameters=dict(problem.parameters),
    )
