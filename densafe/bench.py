"""Benchmarks of the primal on the paper's Segway grid (148176 nodes).

Run with ``densafe bench hjb`` or ``python benchmarks/hjb.py``. Everything is timed side by
side in one process, and medians and ratios are reported: the machine is shared and noisy.
"""

from __future__ import annotations

import multiprocessing as mp
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.sparse.linalg as spla
from numpy.typing import NDArray

__all__ = ["BenchRow", "bench_hjb", "format_scaling", "format_table", "scaling_case"]


@dataclass
class BenchRow:
    """One line of a benchmark table."""

    name: str
    seconds: list[float]
    note: str = ""
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def median(self) -> float:
        return float(statistics.median(self.seconds)) if self.seconds else float("nan")


def _time(fn: Callable[[], Any], repeat: int) -> tuple[list[float], Any]:
    out = None
    ts = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        ts.append(time.perf_counter() - t0)
    return ts, out


def _spsolve_worker(data: tuple[Any, ...], q: Any) -> None:
    M, b = data
    t0 = time.perf_counter()
    x = spla.spsolve(M.tocsc(), b)
    q.put((time.perf_counter() - t0, float(np.linalg.norm(M @ x - b) / np.linalg.norm(b))))


def _spsolve_limited(M: Any, b: np.ndarray, limit: float) -> tuple[float | None, float | None]:
    """SciPy's sparse LU in a child process, killed after ``limit`` seconds."""
    ctx = mp.get_context("fork")
    q = ctx.Queue()
    p = ctx.Process(target=_spsolve_worker, args=((M, b), q))
    p.start()
    p.join(limit)
    if p.is_alive():
        p.kill()
        p.join()
        return None, None
    if q.empty():
        return None, None
    t, res = q.get()
    return float(t), float(res)


def bench_hjb(
    *, repeat: int = 3, direct_limit: float = 60.0, rtol: float = 1e-8, progress: bool = True
) -> tuple[list[BenchRow], dict[str, Any]]:
    """Time the Segway policy evaluation and policy iteration against SciPy baselines.

    Rows (a)-(c) time one policy evaluation; (d) cold and warm policy iteration with the
    typed dynamics and cost; (e) the cold solve again with both wrapped as plain callables
    (probed affine-quadratic improvement), and its ratio to (d).

    Returns
    -------
    rows : list of BenchRow
    info : dict
        Grid, iteration counts, residuals.
    """
    from densafe.hjb import HJBSettings, LinearSolverSettings, solve_hjb
    from densafe.hjb.linsolve import solve_linear
    from densafe.hjb.operator import system_matrix
    from densafe.hjb.solver import _Evaluator
    from densafe.scenario import load_scenario

    sc = load_scenario("segway")
    grid = sc.grid()
    problem = sc.problem()
    dyn = problem.dynamics
    cost = problem.cost
    u0 = sc.nominal()
    u_lo, u_hi = problem.u_lo, problem.u_hi
    x = grid.points()
    pol = np.clip(np.asarray(u0(x), dtype=float).reshape((u_lo.size,) + grid.shape),
                  u_lo.reshape((-1,) + (1,) * grid.ndim), u_hi.reshape((-1,) + (1,) * grid.ndim))
    drift = dyn(x, pol)
    c = cost(x, pol).ravel()
    kappa = problem.kappa
    ev = _Evaluator(grid, kappa, LinearSolverSettings(rtol=rtol))
    M = system_matrix(grid, drift, kappa)
    d = M.diagonal()
    rows: list[BenchRow] = []
    info: dict[str, Any] = {"grid": repr(grid), "nodes": grid.size, "kappa": kappa}

    def say(msg: str) -> None:
        if progress:
            print(f"  .. {msg}", flush=True)

    # (a) one cold policy evaluation, this solver (stencil assembly + set-up + solve)
    def ours() -> tuple[np.ndarray, Any]:
        sysm = ev.system(drift)
        return solve_linear(sysm, c, settings=ev.linear)

    ours()  # compile the numba kernels outside the timing
    say("(a) densafe BiCGSTAB + ILU(0) (Eisenstat)")
    ts_a, (_, info_a) = _time(ours, repeat)
    rows.append(BenchRow("(a) densafe: BiCGSTAB + ILU(0), cold", ts_a,
                         f"{info_a.iterations} its, residual {info_a.residual:.1e}"))

    # (b) SciPy's plain BiCGSTAB with a Jacobi preconditioner, same matrix and tolerance
    say("(b) SciPy BiCGSTAB + Jacobi")
    J = spla.LinearOperator(M.shape, matvec=lambda r: r / d, dtype=float)
    ts_b, out_b = _time(lambda: spla.bicgstab(M, c, M=J, rtol=rtol, maxiter=20000), repeat)
    res_b = float(np.linalg.norm(M @ out_b[0] - c) / np.linalg.norm(c))
    rows.append(BenchRow("(b) SciPy bicgstab + Jacobi", ts_b, f"residual {res_b:.1e}"))

    # (c) SciPy's direct sparse LU, under a time limit
    say(f"(c) SciPy spsolve (limit {direct_limit:.0f} s)")
    t_c, res_c = _spsolve_limited(M, c, direct_limit)
    if t_c is None:
        rows.append(BenchRow("(c) SciPy spsolve (SuperLU)", [], f"> {direct_limit:.0f} s, stopped"))
    else:
        rows.append(BenchRow("(c) SciPy spsolve (SuperLU)", [t_c], f"residual {res_c:.1e}"))

    # (d) full policy iteration on the quadratic cost ||u - u0||^2, cold and warm-started
    settings = HJBSettings(linear=LinearSolverSettings(rtol=rtol))
    kw: dict[str, Any] = dict(kappa=kappa, u_lo=u_lo, u_hi=u_hi, settings=settings)
    say("(d) policy iteration, cold")
    ts_d, sol = _time(lambda: solve_hjb(grid, dynamics=dyn, cost=cost, **kw), max(1, repeat - 1))
    rows.append(BenchRow("(d) policy iteration, cold", ts_d,
                         f"{sol.iterations} evaluations, converged={sol.converged}, "
                         f"{sol.improvement}"))
    # warm: the next primal solve of Algorithm 1, after a multiplier step on X_d
    danger = problem.danger_mask(grid)
    sigma = np.where(danger, 1.0, 0.0)
    say("(d) policy iteration, warm-started after a sigma step")
    ts_w, sol_w = _time(
        lambda: solve_hjb(grid, dynamics=dyn, cost=cost, sigma=sigma, danger=danger,
                          initial_value=sol.value, initial_policy=sol.policy, **kw),
        max(1, repeat - 1),
    )
    rows.append(BenchRow("(d) policy iteration, warm (sigma step)", ts_w,
                         f"{sol_w.iterations} evaluations, converged={sol_w.converged}"))

    # (e) the same cold solve with the dynamics and cost as plain callables: the
    # improvement step probes them for the affine-quadratic form (issue 7)
    def F(x: NDArray[np.float64], u: NDArray[np.float64]) -> NDArray[np.float64]:
        return dyn(x, u)

    def C(x: NDArray[np.float64], u: NDArray[np.float64]) -> NDArray[np.float64]:
        return cost(x, u)

    say("(e) policy iteration, cold, plain callables F(x, u), C(x, u)")
    ts_e, sol_e = _time(lambda: solve_hjb(grid, dynamics=F, cost=C, **kw), max(1, repeat - 1))
    big = np.abs(sol.value) > 0.01 * np.abs(sol.value).max()
    dV = float(np.max(np.abs(sol_e.value - sol.value)[big] / np.abs(sol.value[big])))
    ratio_e = statistics.median(ts_e) / statistics.median(ts_d)
    rows.append(BenchRow("(e) policy iteration, cold, plain callables", ts_e,
                         f"{sol_e.iterations} evaluations, converged={sol_e.converged}, "
                         f"{sol_e.improvement}; {ratio_e:.2f}x (d), V within {dV:.1e} of (d)"))
    info.update(
        {
            "a_over_b": statistics.median(ts_b) / statistics.median(ts_a),
            "d_cold_over_b": statistics.median(ts_d) / statistics.median(ts_b),
            "pi_linear_iterations": sol.linear_iterations,
            "plain_over_typed": ratio_e,
            "plain_value_rel_diff": dV,
        }
    )
    return rows, info


def format_table(rows: list[BenchRow], baseline: str | None = None) -> str:
    """A plain-text table: median seconds, runs, ratio to ``baseline`` (a row name)."""
    base = next((r.median for r in rows if r.name == baseline), None)
    w = max(len(r.name) for r in rows)
    lines = [f"{'case':<{w}}  {'median s':>9}  {'runs':>4}  {'vs base':>8}  note"]
    for r in rows:
        med = f"{r.median:9.3f}" if r.seconds else f"{'-':>9}"
        ratio = f"{base / r.median:7.1f}x" if base and r.seconds else f"{'':>8}"
        lines.append(f"{r.name:<{w}}  {med}  {len(r.seconds):>4}  {ratio}  {r.note}")
    return "\n".join(lines)


# ----------------------------------------------------------------------- scaling (issue 10)
def _proc_status_kb(key: str) -> int:
    """A ``kB`` field of ``/proc/self/status`` (``VmRSS``, ``VmHWM``); 0 where unreadable."""
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith(key + ":"):
                    return int(line.split()[1])
    except OSError:
        pass
    return 0


def _reset_peak_rss() -> bool:
    """Reset ``VmHWM`` to the present RSS (Linux ``clear_refs``); False where refused."""
    try:
        with open("/proc/self/clear_refs", "w") as fh:
            fh.write("5")
        return True
    except OSError:
        return False


def scaling_case(shape: tuple[int, ...], *, sigma: float = 1e4) -> dict[str, Any]:
    """One row of the scaling table: a cold ``solve_hjb`` of the Segway on ``shape``.

    Meant for a fresh process (``benchmarks/scaling.py`` runs each in a child). The
    compiled kernels are loaded by a solve on a tiny grid first; then the peak RSS is reset
    (or, where the kernel refuses, the process peak so far is kept as the floor) and the
    cold solve runs with the scenario's cost and ``sigma`` on its danger set. Afterwards one
    policy evaluation on the final drift is repeated under ``tracemalloc``: the linear
    solver's own allocations (stencil table, ILU(0), Krylov vectors).

    Returns
    -------
    dict
        ``grid, nodes, assembly_s, linear_s, improvement_s, total_s, pi_iterations,
        krylov_total, krylov_last, converged, peak_rss_bytes, base_rss_bytes, b_per_node,
        added_b_per_node, file_rss_bytes, private_b_per_node, linear_b_per_node,
        improvement``.
    """
    import gc
    import tracemalloc

    from densafe.grid import Grid
    from densafe.hjb import HJBSettings, solve_hjb
    from densafe.hjb.solver import _Evaluator
    from densafe.scenario import load_scenario

    sc = load_scenario("segway")
    problem = sc.problem()
    kw: dict[str, Any] = dict(dynamics=problem.dynamics, cost=problem.cost,
                              kappa=problem.kappa, u_lo=problem.u_lo, u_hi=problem.u_hi)
    settings = HJBSettings()

    def grid_of(sh: tuple[int, ...]) -> Grid:
        return Grid(sc.grid_lo, sc.grid_hi, sh, periodic=list(sc.periodic))

    tiny = grid_of((9, 5, 6, 5))  # load / compile every kernel outside the measurement
    solve_hjb(tiny, sigma=sigma, danger=problem.danger_mask(tiny), settings=settings, **kw)
    grid = grid_of(tuple(int(k) for k in shape))
    danger = problem.danger_mask(grid)
    gc.collect()
    base = _proc_status_kb("VmRSS") * 1024
    if not _reset_peak_rss():
        base = _proc_status_kb("VmHWM") * 1024
    sol = solve_hjb(grid, sigma=sigma, danger=danger, settings=settings, **kw)
    peak = _proc_status_kb("VmHWM") * 1024
    # file-backed resident pages (the shared libraries' code: numba's LLVM, SciPy, ...):
    # shared with other processes and dropped by the kernel under pressure, not allocated
    file_rss = _proc_status_kb("RssFile") * 1024
    N = grid.size
    # the linear solver alone, on the last policy: tracemalloc sees numpy's allocations
    x = grid.points()
    drift = np.asarray(problem.dynamics(x, sol.policy), dtype=float)
    rhs = np.asarray(problem.cost(x, sol.policy), dtype=float) + sigma * danger
    del x
    ev = _Evaluator(grid, problem.kappa, settings.linear)
    gc.collect()
    tracemalloc.start()
    ev.solve(drift, rhs, None)
    _, lin_peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    t = sol.timings
    return {
        "grid": "x".join(map(str, grid.shape)),
        "nodes": N,
        "assembly_s": t["assembly"],
        "linear_s": t["linear"],
        "improvement_s": t["improvement"],
        "total_s": t["total"],
        "pi_iterations": sol.iterations,
        "krylov_total": int(sum(sol.linear_iterations)),
        "krylov_last": int(sol.linear_iterations[-1]),
        "converged": bool(sol.converged),
        "peak_rss_bytes": peak,
        "base_rss_bytes": base,
        "b_per_node": peak / N,
        "added_b_per_node": (peak - base) / N,
        "file_rss_bytes": file_rss,
        "private_b_per_node": (peak - file_rss) / N,
        "linear_b_per_node": lin_peak / N,
        "improvement": sol.improvement,
    }


def format_scaling(rows: list[dict[str, Any]], *, header: bool = True) -> str:
    """The scaling table as text, one line per :func:`scaling_case` row."""
    lines = []
    if header:
        lines.append(
            f"{'grid':<14} {'nodes':>10} {'assembly':>9} {'linear':>8} {'improve':>8} "
            f"{'total':>8} {'PI':>3} {'Krylov':>7} {'last':>5} {'peak GB':>8} {'B/node':>7} "
            f"{'+B/node':>8} {'priv B/node':>11} {'lin B/node':>10}"
        )
    for r in rows:
        if "error" in r:
            lines.append(f"{r['grid']:<14} {r['error']}")
            continue
        lines.append(
            f"{r['grid']:<14} {r['nodes']:>10} {r['assembly_s']:>8.2f}s {r['linear_s']:>7.2f}s "
            f"{r['improvement_s']:>7.2f}s {r['total_s']:>7.2f}s {r['pi_iterations']:>3} "
            f"{r['krylov_total']:>7} {r['krylov_last']:>5} {r['peak_rss_bytes'] / 1e9:>8.2f} "
            f"{r['b_per_node']:>7.0f} {r['added_b_per_node']:>8.0f} "
            f"{r['private_b_per_node']:>11.0f} {r['linear_b_per_node']:>10.0f}"
            + ("" if r["converged"] else "  NOT converged")
        )
    return "\n".join(lines)
