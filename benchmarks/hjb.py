"""The primal on the paper's Segway grid (148176 nodes): ``python benchmarks/hjb.py``.

``make bench`` runs it (``densafe bench hjb`` ran it up to 0.1.0: the benchmarks are not
part of the library). Everything is timed side by side in one process, and medians and
ratios are reported: the machine is shared and noisy.

Options: ``--repeat N`` (runs per case, the median is reported; default 3) and
``--direct-limit S`` (seconds allowed to SciPy's ``spsolve`` before it is stopped; 60).
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import statistics
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.sparse.linalg as spla
from numpy.typing import NDArray

__all__ = ["BenchRow", "bench_hjb", "format_table", "main"]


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


def _positive(kind: type) -> Callable[[str], Any]:
    def parse(text: str) -> Any:
        try:
            v = kind(text)
        except ValueError as err:
            raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from err
        if not v > 0:
            raise argparse.ArgumentTypeError(f"expected a positive number, got {v}")
        return v

    return parse


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark and print its table (what ``densafe bench hjb`` printed)."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("what", nargs="?", choices=["hjb"], default="hjb",
                    help="hjb: one policy evaluation on the Segway grid, 4 solvers")
    ap.add_argument("--repeat", type=_positive(int), default=3, help="runs per case (median)")
    ap.add_argument("--direct-limit", type=_positive(float), default=60.0,
                    help="seconds allowed to SciPy's spsolve before it is stopped")
    args = ap.parse_args(argv)
    print("densafe bench hjb: the Segway grid of Sec. V, one process, medians of repeats")
    rows, info = bench_hjb(repeat=args.repeat, direct_limit=args.direct_limit)
    print(f"grid {info['grid']} ({info['nodes']} nodes), kappa = {info['kappa']}")
    print(format_table(rows, baseline="(b) SciPy bicgstab + Jacobi"))
    print(f"(a) is {info['a_over_b']:.2f}x faster than (b); "
          f"cold policy iteration (d) takes {info['d_cold_over_b']:.2f}x one (b) solve")
    print("paper (Sec. IV): direct 218 s, iterative 12.6 s (to 1e-5), same node count")
    return 0


if __name__ == "__main__":
    sys.exit(main())
