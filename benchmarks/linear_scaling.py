"""Scaling of ONE policy evaluation: the Segway closed loop of the legacy controller u0.

``python benchmarks/linear_scaling.py`` assembles ``kappa I - A_u`` (kappa = 0.5, the
scenario's) for the closed loop of the legacy LQR controller ``u0`` (clipped to the input
box) on the Segway scenario's bounds, with right-hand side ``C_u0 + sigma 1_Xd``
(sigma = 1e4 on the scenario's danger set), and solves it to ``rtol = 1e-8`` with each
method. One row per (grid, method), each in a fresh child process (clean peak RSS):

- ``asm s``: :meth:`UpwindStencil.system_values` + :class:`StencilSystem` (median of 3);
- ``setup s``, ``solve s``, ``its``: from :class:`LinearSolveInfo` (median of ``--repeat``
  cold solves, each on a freshly assembled system, so the set-up is not cached);
- ``tab B/n``: bytes per node of the solver's tables (stencil table, preconditioner,
  hierarchy), from the arrays themselves; ``peak B/n``: the child's peak RSS increase
  over the solve phase (``VmHWM`` after minus ``VmRSS`` before), per node, which includes
  the Krylov vectors and every temporary.

Methods: ``compact`` (the default of ``solve_hjb``: :class:`densafe.hjb.compact.UpwindSystem`,
``n + 2`` numbers a node, its ILU(0) set-up counted in ``asm s``), ``ilu0`` (the slot
table :class:`StencilSystem` with BiCGSTAB + ILU(0) by Eisenstat's trick), ``mg``
(BiCGSTAB right-preconditioned by an aggregation multigrid V-cycle with ILU(0)
smoothing), ``mgW`` (W-cycle), ``pyamg-sa`` (pyamg smoothed aggregation for a
non-symmetric matrix, as a BiCGSTAB preconditioner, set-up and solve both by pyamg).
``--methods ilu0,mg`` picks some; ``--sizes 49x14x18x12,...`` the grids; ``--big``
adds ``145x42x52x36`` (1.1e7 nodes); ``--json FILE`` writes the rows.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

DEFAULT_SIZES = ("49x14x18x12", "97x14x35x12", "97x28x35x24")
BIG_SIZE = "145x42x52x36"
METHODS = ("compact", "ilu0", "mg", "mgW", "pyamg-sa")
SIGMA = 1e4
RTOL = 1e-8


def _shape(text: str) -> tuple[int, ...]:
    try:
        shape = tuple(int(s) for s in text.lower().split("x"))
    except ValueError as err:
        raise argparse.ArgumentTypeError(
            f"grid shape {text!r}: expected e.g. 49x14x18x12") from err
    if len(shape) != 4 or min(shape) < 3:
        raise argparse.ArgumentTypeError(f"grid shape {text!r}: 4 axes of >= 3 nodes")
    return shape


def _kb(key: str) -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(key + ":"):
            return int(line.split()[1])
    return 0


def _reset_peak() -> bool:
    try:
        Path("/proc/self/clear_refs").write_text("5")
        return True
    except OSError:
        return False


def _case(shape: tuple[int, ...], method: str, repeat: int) -> dict[str, Any]:
    import gc

    import numpy as np

    from densafe.grid import Grid
    from densafe.hjb.compact import UpwindSystem
    from densafe.hjb.linsolve import LinearSolverSettings, StencilSystem, solve_linear
    from densafe.hjb.operator import UpwindStencil
    from densafe.scenario import load_scenario

    sc = load_scenario("segway")
    problem = sc.problem()
    u0 = sc.nominal()
    lo, hi = problem.u_lo, problem.u_hi

    def closed_loop(grid: Grid) -> tuple[Any, Any]:
        x = grid.points()
        sh = (-1,) + (1,) * grid.ndim
        pol = np.clip(np.asarray(u0(x), dtype=float).reshape((lo.size,) + grid.shape),
                      lo.reshape(sh), hi.reshape(sh))
        drift = np.asarray(problem.dynamics(x, pol), dtype=float)
        rhs = (np.asarray(problem.cost(x, pol), dtype=float)
               + SIGMA * problem.danger_mask(grid)).ravel()
        return drift, rhs

    if method == "pyamg-sa":
        settings = LinearSolverSettings(rtol=RTOL)
    else:
        pre = "ilu0" if method in ("ilu0", "compact") else "mg"
        settings = LinearSolverSettings(rtol=RTOL, preconditioner=pre,
                                        mg_cycle="W" if method == "mgW" else "V")

    def run(grid: Grid, drift: Any, rhs: Any) -> tuple[float, float, int, float, float, int]:
        stencil = UpwindStencil(grid)
        t0 = time.perf_counter()
        if method == "compact":
            sysm = UpwindSystem(stencil, drift, problem.kappa)
        else:
            sysm = StencilSystem.from_drift(stencil, drift, problem.kappa)
        t_asm = time.perf_counter() - t0
        if method == "pyamg-sa":
            import pyamg

            A = sysm.to_csr()
            t0 = time.perf_counter()
            ml = pyamg.smoothed_aggregation_solver(A, symmetry="nonsymmetric")
            t1 = time.perf_counter()
            res: list[float] = []
            x = ml.solve(rhs, tol=RTOL, accel="bicgstab", maxiter=500, residuals=res)
            t2 = time.perf_counter()
            r = float(np.linalg.norm(rhs - A @ x) / np.linalg.norm(rhs))
            nb = A.data.nbytes + A.indices.nbytes + A.indptr.nbytes + sum(
                lv.A.data.nbytes + lv.A.indices.nbytes for lv in ml.levels[1:])
            return t_asm, t1 - t0, len(res) - 1, t2 - t1, r, nb
        _, info = solve_linear(sysm, rhs, settings=settings)
        nb = sysm.nbytes()
        return (t_asm, info.setup_time, info.iterations, info.solve_time, info.residual,
                sum(nb.values()))

    tiny = Grid(sc.grid_lo, sc.grid_hi, (9, 5, 6, 5), periodic=list(sc.periodic))
    run(tiny, *closed_loop(tiny))  # load the compiled kernels outside the measurement
    grid = Grid(sc.grid_lo, sc.grid_hi, shape, periodic=list(sc.periodic))
    drift, rhs = closed_loop(grid)
    gc.collect()
    base = _kb("VmRSS") * 1024
    if not _reset_peak():
        base = _kb("VmHWM") * 1024
    rows = [run(grid, drift, rhs) for _ in range(repeat)]
    peak = _kb("VmHWM") * 1024
    N = grid.size
    med = [statistics.median(r[j] for r in rows) for j in range(4)]
    return {
        "grid": "x".join(map(str, shape)), "nodes": N, "method": method,
        "assembly_s": med[0], "setup_s": med[1], "iterations": int(med[2]), "solve_s": med[3],
        "linear_s": med[1] + med[3], "residual": max(r[4] for r in rows),
        "table_b_per_node": rows[-1][5] / N, "peak_b_per_node": (peak - base) / N,
    }


def _run_child(shape: tuple[int, ...], method: str, repeat: int,
               timeout: float) -> dict[str, Any]:
    text = "x".join(map(str, shape))
    proc = subprocess.run(
        [sys.executable, str(Path(__file__).resolve()), "--child", text, "--methods", method,
         "--repeat", str(repeat)],
        capture_output=True, text=True, timeout=timeout, check=False,
    )
    if proc.returncode != 0:
        tail = "\n".join(proc.stderr.strip().splitlines()[-5:])
        return {"grid": text, "method": method, "error": f"exit {proc.returncode}: {tail}"}
    return dict(json.loads(proc.stdout.strip().splitlines()[-1]))


def _format(row: dict[str, Any], header: bool) -> str:
    out = []
    if header:
        out.append(f"{'grid':>12} {'nodes':>9} {'method':>8} {'asm s':>6} {'setup s':>7} "
                   f"{'solve s':>7} {'its':>4} {'resid':>8} {'tab B/n':>7} {'peak B/n':>8}")
    if "error" in row:
        out.append(f"{row['grid']:>12} {'':>9} {row['method']:>8} ERROR {row['error']}")
    else:
        out.append(f"{row['grid']:>12} {row['nodes']:>9} {row['method']:>8} "
                   f"{row['assembly_s']:6.3f} {row['setup_s']:7.3f} {row['solve_s']:7.3f} "
                   f"{row['iterations']:>4} {row['residual']:8.1e} "
                   f"{row['table_b_per_node']:7.0f} {row['peak_b_per_node']:8.0f}")
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", type=lambda s: [_shape(t) for t in s.split(",")],
                    default=[_shape(s) for s in DEFAULT_SIZES])
    ap.add_argument("--big", action="store_true", help=f"add the grid {BIG_SIZE}")
    ap.add_argument("--methods", type=lambda s: s.split(","), default=list(METHODS))
    ap.add_argument("--repeat", type=int, default=3, help="cold solves per row (median)")
    ap.add_argument("--timeout", type=float, default=3600.0, help="seconds per row")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--child", type=_shape, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    bad = [m for m in args.methods if m not in METHODS]
    if bad:
        ap.error(f"unknown methods {bad}; choose from {METHODS}")
    if args.repeat < 1:
        ap.error("--repeat must be at least 1")
    if args.child is not None:
        print(json.dumps(_case(args.child, args.methods[0], args.repeat)), flush=True)
        return 0
    sizes = list(args.sizes) + ([_shape(BIG_SIZE)] if args.big else [])
    rows: list[dict[str, Any]] = []
    for shape in sizes:
        for m in args.methods:
            row = _run_child(shape, m, args.repeat, args.timeout)
            rows.append(row)
            print(_format(row, header=len(rows) == 1), flush=True)
    ok = [r for r in rows if "error" not in r]
    for m in args.methods:
        mine = [r for r in ok if r["method"] == m]
        if len(mine) > 1:
            a, z = mine[0], mine[-1]
            print(f"{m}: {z['nodes'] / a['nodes']:.1f}x the nodes -> linear "
                  f"{z['linear_s'] / a['linear_s']:.1f}x, assembly "
                  f"{z['assembly_s'] / a['assembly_s']:.1f}x, iterations "
                  f"{a['iterations']} -> {z['iterations']}")
    if args.json is not None:
        args.json.write_text(json.dumps(rows, indent=1))
    return 0 if len(ok) == len(rows) else 1


if __name__ == "__main__":
    sys.exit(main())
