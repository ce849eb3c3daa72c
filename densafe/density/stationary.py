"""The stationary density ``rho_s`` of a closed loop under a supply (eqs. 8, 10, 21-23).

Three interchangeable methods, one signature ``(grid, dynamics, policy, supply, kappa,
**options)``, one result (:class:`DensityResult`):

``"kde"``
    The paper's method: simulate trajectories from the supply, weight the samples by
    eq. (21), and scatter them with the Epanechnikov kernel (eqs. 22-23). Needs only a
    simulator (``step=``).
``"adjoint"``
    The exact dual of the discretized HJB: ``(kappa I - A_u)^T rho = phi_+`` with the upwind
    generator of the primal, so ``<phi_+, V> = <rho, C_u>`` to solver precision (Lemma 2).
``"characteristics"``
    The ODE approach (eqs. 7-9): backward integration from every node.

``dynamics`` with ``policy=None`` is read as the closed loop ``f(x)`` itself; otherwise
``f(x) = dynamics(x, policy(x))``.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import scipy.sparse.linalg as spla
from numpy.typing import ArrayLike, NDArray

from densafe.density.characteristics import characteristics
from densafe.density.kde import check_bandwidth, default_bandwidth, kde_on_grid
from densafe.density.result import DensityResult
from densafe.density.rollout import RolloutError, closed_loop, horizon_steps, rollout
from densafe.grid import Grid
from densafe.hjb.linsolve import LinearSolverSettings, StencilSystem, solve_linear
from densafe.hjb.operator import UpwindStencil, system_matrix
from densafe.supply import Supply, as_generator

__all__ = [
    "stationary_density",
    "density_kde",
    "density_adjoint",
    "density_characteristics",
    "kde_sample_weights",
    "METHODS",
]

Array = NDArray[np.float64]


def _check_common(supply: Supply, kappa: float, ndim: int) -> float:
    if not isinstance(supply, Supply):
        raise TypeError(f"`supply` must be a densafe.supply.Supply, got {type(supply).__name__}")
    if supply.ndim != ndim:
        raise ValueError(f"`supply` has {supply.ndim} states, expected {ndim}")
    kappa = float(kappa)
    if not (np.isfinite(kappa) and kappa > 0):
        raise ValueError(f"`kappa` must be positive and finite, got {kappa}")
    return kappa


def _as_closed_loop(dynamics: Any, policy: Any) -> Callable[[Array], Array]:
    if policy is None:
        if not callable(dynamics):
            raise TypeError("`dynamics` must be callable: F(x, u) with a policy, or f(x)")
        return dynamics  # type: ignore[no-any-return]
    return closed_loop(dynamics, policy)


def kde_sample_weights(kappa: float, t_s: float, n_steps: int, total: float, N: int) -> Array:
    """Masses of the samples at ``j t_s``, ``j = 0..M`` (eq. 21), first one halved.

    ``m_j = exp(-kappa j t_s) t_s Phi_+ / N``; the sample at ``t = 0`` gets half weight
    (the trapezoid rule), which removes the rectangle rule's over-count of ``t_s Phi_+ / 2``.

    Returns
    -------
    ndarray, shape (n_steps + 1,)
    """
    j = np.arange(n_steps + 1, dtype=float)
    m = np.exp(-kappa * t_s * j) * (t_s * total / N)  # eq. (21): sample mass
    m[0] *= 0.5
    return m


# ----------------------------------------------------------------------------- KDE
def density_kde(
    grid: Grid,
    dynamics: Any,
    policy: Any,
    supply: Supply,
    kappa: float,
    *,
    n_trajectories: int = 10_000,
    t_s: float = 0.01,
    horizon_tol: float = 1e-3,
    n_steps: int | None = None,
    substeps: int = 1,
    method: str = "rk4",
    step: Callable[[Array, float], Array] | None = None,
    bandwidth: ArrayLike | None = None,
    rng: np.random.Generator | int | None = None,
    x0: ArrayLike | None = None,
    max_chunk_bytes: float = 2e8,
    progress: bool = False,
) -> DensityResult:
    """``rho_s`` by kernel density estimation of simulated trajectories (eqs. 21-23).

    Parameters
    ----------
    grid : Grid
    dynamics, policy :
        ``F(x, u)`` and ``u(x)``, or the closed loop ``f(x)`` with ``policy=None``; both
        None when ``step`` is given.
    supply : Supply
        ``phi_+``; initial states are drawn from ``phi_+ / Phi_+``.
    kappa : float
    n_trajectories : int
        ``N``.
    t_s : float
        Sampling interval.
    horizon_tol : float
        ``M`` is the smallest with ``exp(-kappa M t_s) < horizon_tol`` (unless ``n_steps``).
    substeps, method :
        Integrator steps per ``t_s`` and scheme (see :func:`rollout`).
    step : callable, optional
        Black-box simulator ``step(x, t_s)``; all that KDE needs.
    bandwidth : float or array_like, shape (n,), optional
        ``h``; :func:`default_bandwidth` of the first chunk's samples when None.
    rng : Generator, int or None
        Seed or generator (a fixed seed gives common random numbers across calls).
    x0 : array_like, shape (n, N), optional
        Initial states to use instead of sampling the supply.
    max_chunk_bytes : float
        Trajectories are simulated in chunks whose recorded states fit in this many bytes.
    progress : bool
        Show a tqdm bar over chunks.

    Returns
    -------
    DensityResult
        ``captured_fraction`` is ``kappa * sum(masses) / Phi_+``, about
        ``1 - exp(-kappa M t_s)``; ``total_mass`` is the part that lands on the grid.
    """
    kappa = _check_common(supply, kappa, grid.ndim)
    if step is None:
        f: Callable[[Array], Array] | None = _as_closed_loop(dynamics, policy)
    else:
        if dynamics is not None or policy is not None:
            raise TypeError("give either `step` or `dynamics`/`policy`, not both")
        f = None
    gen = as_generator(rng)
    t0 = time.perf_counter()
    if x0 is None:
        if int(n_trajectories) != n_trajectories or n_trajectories < 1:
            raise ValueError(f"`n_trajectories` must be a positive integer, got {n_trajectories}")
        N = int(n_trajectories)
        X0 = supply.sample(N, gen)
    else:
        X0 = np.asarray(x0, dtype=float)
        if X0.ndim != 2 or X0.shape[0] != grid.ndim:
            raise ValueError(f"`x0` must have shape ({grid.ndim}, N), got {X0.shape}")
        N = X0.shape[1]
    M = horizon_steps(kappa, t_s, horizon_tol) if n_steps is None else int(n_steps)
    masses = kde_sample_weights(kappa, t_s, M, supply.total, N)
    h = None if bandwidth is None else check_bandwidth(bandwidth, grid.ndim, grid)
    chunk = max(1, min(N, int(max_chunk_bytes // (8 * grid.ndim * (M + 1)))))
    starts = range(0, N, chunk)
    if progress:
        from tqdm import tqdm

        starts = tqdm(starts, desc="kde", unit="chunk")
    rho = np.zeros(grid.shape)
    t_sim = t_kde = 0.0
    for a in starts:
        b = min(N, a + chunk)
        ts = time.perf_counter()
        try:
            ro = rollout(
                f, X0[:, a:b], t_s=t_s, n_steps=M, substeps=substeps, method=method,
                step=step, index_offset=a,
            )
        except RolloutError:
            raise
        tk = time.perf_counter()
        # samples trajectory-major (neighbours in memory are neighbours in space)
        samples = np.ascontiguousarray(ro.states.transpose(1, 2, 0).reshape(grid.ndim, -1))
        weights = np.tile(masses, b - a)
        if h is None:
            h = default_bandwidth(grid, samples, weights)
        rho += kde_on_grid(grid, samples, weights, h)
        t_sim += tk - ts
        t_kde += time.perf_counter() - tk
    assert h is not None
    expected = supply.total / kappa
    captured = float(kappa * masses.sum() * N / supply.total)
    return DensityResult(
        density=rho,
        method="kde",
        total_mass=float(rho.sum() * grid.cell_volume),
        expected_mass=expected,
        captured_fraction=captured,
        n_samples=N * (M + 1),
        timings={"sample": t_sim, "kde": t_kde, "total": time.perf_counter() - t0},
        info={"bandwidth": h, "n_steps": M, "t_s": t_s, "n_trajectories": N, "chunk": chunk},
    )


# ------------------------------------------------------------------------- adjoint
def _drift_on_grid(grid: Grid, dynamics: Any, policy: Any) -> Array:
    shape = (grid.ndim,) + grid.shape
    if isinstance(dynamics, np.ndarray) and policy is None:
        drift = np.asarray(dynamics, dtype=float)
    else:
        X = grid.points().reshape(grid.ndim, -1)
        drift = np.asarray(_as_closed_loop(dynamics, policy)(X), dtype=float).reshape(shape)
    if drift.shape != shape:
        raise ValueError(f"the drift must have shape {shape}, got {drift.shape}")
    return drift


def _solve_transposed(grid: Grid, drift: Array, kappa: float, phi: Array, solver: str,
                      rtol: float) -> tuple[Array, dict[str, Any]]:
    b = phi.ravel()
    if solver == "direct" or (solver == "auto" and grid.size <= 20_000):
        Mt = system_matrix(grid, drift, kappa).T.tocsc()
        rho = np.asarray(spla.spsolve(Mt, b))
        res = float(np.linalg.norm(Mt @ rho - b)) / max(float(np.linalg.norm(b)), 1e-300)
        return rho.reshape(grid.shape), {"solver": "direct", "residual": res}
    # the HJB step's own solver on the transposed stencil (an M-matrix too)
    system = StencilSystem.from_drift(UpwindStencil(grid), drift, kappa).transpose()
    rho, info = solve_linear(system, b, settings=LinearSolverSettings(rtol=rtol, maxiter=5000))
    if not info.converged:
        raise RuntimeError(
            f"density_adjoint: the iterative solve stopped at residual {info.residual:.2e} "
            f"> rtol = {rtol:g} after {info.iterations} iterations"
        )
    return rho.reshape(grid.shape), {"solver": info.method, "residual": info.residual,
                                     "iterations": info.iterations}


def density_adjoint(
    grid: Grid,
    dynamics: Any,
    policy: Any,
    supply: Supply,
    kappa: float,
    *,
    solver: str = "auto",
    rtol: float = 1e-11,
) -> DensityResult:
    """``rho`` from the discrete adjoint ``(kappa I - A_u)^T rho = phi_+`` (beyond the paper).

    ``A_u`` is the upwind generator of the HJB step (:func:`densafe.hjb.operator.system_matrix`),
    so for the value ``V`` of the same policy, ``(kappa I - A_u) V = C_u``,

    - duality: ``<phi_+, V> = phi^T (kappa I - A)^{-1} C_u = <rho, C_u>`` (Lemma 2, discrete);
    - mass: rows of ``A`` sum to zero, so ``kappa * sum(rho) = sum(phi)``.

    Both inner products carry the factor ``grid.cell_volume``; ``rho`` is a density.

    Parameters
    ----------
    grid : Grid
    dynamics, policy :
        As :func:`density_kde`; or ``dynamics`` an array ``(n, *grid.shape)`` holding the
        closed-loop drift at the nodes, with ``policy=None``.
    supply : Supply
    kappa : float
    solver : {"auto", "direct", "iterative"}
        SuperLU, or the HJB step's BiCGSTAB/ILU(0) on the transposed stencil; "auto" picks
        direct up to 20000 nodes.
    rtol : float
        Relative residual of the iterative solver.

    Returns
    -------
    DensityResult
        ``info`` holds ``residual`` and ``mass_residual`` (``kappa sum(rho) / sum(phi) - 1``).
    """
    kappa = _check_common(supply, kappa, grid.ndim)
    if solver not in ("auto", "direct", "iterative"):
        raise ValueError(f"`solver` must be 'auto', 'direct' or 'iterative', got {solver!r}")
    t0 = time.perf_counter()
    phi = supply.on_grid(grid)
    drift = _drift_on_grid(grid, dynamics, policy)
    t1 = time.perf_counter()
    rho, info = _solve_transposed(grid, drift, kappa, phi, solver, rtol)
    t2 = time.perf_counter()
    info["mass_residual"] = float(kappa * rho.sum() / phi.sum() - 1.0)
    info["phi_mass"] = float(phi.sum() * grid.cell_volume)
    return DensityResult(
        density=rho,
        method="adjoint",
        total_mass=float(rho.sum() * grid.cell_volume),
        expected_mass=supply.total / kappa,
        captured_fraction=1.0,
        timings={"setup": t1 - t0, "solve": t2 - t1, "total": t2 - t0},
        info=info,
    )


# ----------------------------------------------------------------- characteristics
def density_characteristics(
    grid: Grid | ArrayLike,
    dynamics: Any,
    policy: Any,
    supply: Supply,
    kappa: float,
    *,
    t_max: float | None = None,
    dt: float = 0.02,
    horizon_tol: float = 1e-3,
    divergence: Callable[[Array], Array] | None = None,
    chunk: int = 200_000,
) -> DensityResult:
    """``rho_s`` by characteristics (eqs. 7-9): backward RK4 from every query point.

    Parameters
    ----------
    grid : Grid or array_like, shape (n, *b)
        The nodes of a grid, or arbitrary query points.
    dynamics, policy : as :func:`density_kde`
    supply : Supply
        Needs a density (:meth:`Supply.pdf`).
    kappa : float
    t_max : float, optional
        Horizon; default ``log(1 / horizon_tol) / kappa`` (the mass beyond it is
        ``horizon_tol`` of the total, as for the KDE).
    dt : float
        RK4 step.
    divergence : callable, optional
        ``div f`` state-first ``(n, Q) -> (Q,)``; central finite differences of ``f`` when None.
    chunk : int
        Query points integrated together.

    Returns
    -------
    DensityResult
        ``info["min_rate"]``: the smallest ``kappa + div f`` met; Proposition 1 asks > 0.
    """
    on_grid = isinstance(grid, Grid)
    pts = grid.points() if isinstance(grid, Grid) else np.asarray(grid, dtype=float)
    n = pts.shape[0]
    kappa = _check_common(supply, kappa, n)
    if not dt > 0:
        raise ValueError(f"`dt` must be positive, got {dt}")
    T = math.log(1.0 / horizon_tol) / kappa if t_max is None else float(t_max)
    if not T > 0:
        raise ValueError(f"`t_max` must be positive, got {t_max}")
    f = _as_closed_loop(dynamics, policy)
    flat = pts.reshape(n, -1)
    out = np.empty(flat.shape[1])
    t0 = time.perf_counter()
    info: dict[str, Any] = {}
    min_rate = np.inf
    for a in range(0, flat.shape[1], chunk):
        b = min(flat.shape[1], a + chunk)
        out[a:b], info = characteristics(
            flat[:, a:b], f, supply.pdf, kappa, t_max=T, dt=dt, divergence=divergence
        )
        min_rate = min(min_rate, info["min_rate"])
    info["min_rate"] = min_rate
    rho = out.reshape(pts.shape[1:])
    total = float(rho.sum() * grid.cell_volume) if isinstance(grid, Grid) else float("nan")
    return DensityResult(
        density=rho,
        method="characteristics",
        total_mass=total,
        expected_mass=supply.total / kappa,
        captured_fraction=1.0 - math.exp(-kappa * T),
        timings={"total": time.perf_counter() - t0},
        info=info | {"on_grid": on_grid},
    )


METHODS: dict[str, Callable[..., DensityResult]] = {
    "kde": density_kde,
    "adjoint": density_adjoint,
    "characteristics": density_characteristics,
}


def stationary_density(
    grid: Grid,
    dynamics: Any,
    policy: Any,
    supply: Supply,
    kappa: float,
    *,
    method: str = "kde",
    **options: Any,
) -> DensityResult:
    """The stationary density of ``x' = F(x, policy(x))`` under ``supply`` and ``kappa``.

    Parameters
    ----------
    grid : Grid
    dynamics, policy :
        ``F(x, u)`` and a state-first ``u(x)`` (e.g. :class:`~densafe.GridPolicy`); or the
        closed loop ``f(x)`` with ``policy=None``.
    supply : Supply
        ``phi_+`` (eq. 10).
    kappa : float
        Discount.
    method : {"kde", "adjoint", "characteristics"}
    **options
        Passed to :func:`density_kde`, :func:`density_adjoint` or
        :func:`density_characteristics`; an unknown keyword raises TypeError.

    Returns
    -------
    DensityResult
    """
    try:
        fn = METHODS[method]
    except KeyError:
        raise ValueError(f"`method` must be one of {sorted(METHODS)}, got {method!r}") from None
    return fn(grid, dynamics, policy, supply, kappa, **options)
