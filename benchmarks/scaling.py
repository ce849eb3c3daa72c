"""Scaling of the primal: cold ``solve_hjb`` on Segway grids from 148k to ~10^7 nodes.

``python benchmarks/scaling.py`` prints one row per grid: nodes, seconds per phase
(assembly, linear, improvement, total), policy iterations, Krylov iterations (sum and
last solve), and peak memory in bytes per node. Each grid runs in a fresh child process,
so its peak RSS is its own:

- ``B/node`` is the child's peak RSS (``VmHWM``) over the solve, divided by the nodes;
- ``+B/node`` is that peak minus the RSS just before ``solve_hjb`` (interpreter,
  libraries, compiled kernels, the danger mask), divided by the nodes;
- ``priv B/node`` is that peak minus the file-backed resident pages (``RssFile`` after the
  solve: the shared libraries' code, numba's LLVM above all, shared with other processes
  and not allocated by the solve), divided by the nodes: the process's private memory;
- ``lin B/node`` is the tracemalloc peak of one policy evaluation alone (stencil
  assembly, ILU(0) set-up, Krylov vectors) on the final policy's drift: the linear
  solver's own tables.

Setup (issue 10): the Segway scenario's bounds and cost, sigma = 1e4 on its danger set,
default :class:`densafe.hjb.HJBSettings`.

Options: ``--sizes 49x14x18x12,97x28x35x24`` picks the grids; ``--big`` adds a grid of
about 10^7 nodes (``--big-shape`` to change it); ``--json FILE`` also writes the rows.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np

DEFAULT_SIZES = ("49x14x18x12", "97x14x35x12", "97x28x35x24")
BIG_SIZE = "145x42x52x36"


def _shape(text: str) -> tuple[int, ...]:
    try:
        shape = tuple(int(s) for s in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"grid shape {text!r}: expected e.g. 49x14x18x12") from None
    if len(shape) != 4 or min(shape) < 3:
        raise argparse.ArgumentTypeError(f"grid shape {text!r}: 4 axes of >= 3 nodes")
    return shape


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


def _child(shape: tuple[int, ...]) -> int:
    print(json.dumps(scaling_case(shape)), flush=True)
    return 0


def _run_child(shape: tuple[int, ...], timeout: float) -> dict[str, object]:
    text = "x".join(map(str, shape))
    proc = subprocess.run(
        [sys.executable, str(Path(__file__).resolve()), "--child", text],
        capture_output=True, text=True, timeout=timeout, check=False,
    )
    if proc.returncode != 0:
        tail = "\n".join(proc.stderr.strip().splitlines()[-5:])
        return {"grid": text, "error": f"child exited with {proc.returncode}: {tail}"}
    return dict(json.loads(proc.stdout.strip().splitlines()[-1]))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", type=lambda s: [_shape(t) for t in s.split(",")],
                    default=[_shape(s) for s in DEFAULT_SIZES],
                    help="comma-separated grid shapes (default: %(default)s)")
    ap.add_argument("--big", action="store_true", help=f"add the ~10^7-node grid {BIG_SIZE}")
    ap.add_argument("--big-shape", type=_shape, default=_shape(BIG_SIZE))
    ap.add_argument("--timeout", type=float, default=3600.0, help="seconds per grid")
    ap.add_argument("--json", type=Path, default=None, help="also write the rows here")
    ap.add_argument("--child", type=_shape, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child is not None:
        return _child(args.child)
    sizes = list(args.sizes) + ([args.big_shape] if args.big else [])
    rows = []
    for shape in sizes:
        row = _run_child(shape, args.timeout)
        rows.append(row)
        print(format_scaling([row], header=len(rows) == 1), flush=True)
    if len(rows) > 1 and all("error" not in r for r in rows):
        t0 = float(rows[0]["total_s"])  # type: ignore[arg-type]
        n0 = int(rows[0]["nodes"])  # type: ignore[call-overload]
        for r in rows[1:]:
            print(f"{r['grid']}: {int(r['nodes']) / n0:.1f}x the nodes of {rows[0]['grid']}, "  # type: ignore[call-overload]
                  f"{float(r['total_s']) / t0:.1f}x its time")  # type: ignore[arg-type]
    if args.json is not None:
        args.json.write_text(json.dumps(rows, indent=1))
    return 0 if all("error" not in r for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
