"""The compact upwind system against the slot-table system, side by side in one process.

    python benchmarks/compact.py [--shape 97x28x35x24] [--repeats 4]

On the Segway scenario's bounds, the closed loop of the legacy controller ``u0`` (as in
``benchmarks/linear_scaling.py``) with ``kappa`` = the scenario's: build
``StencilSystem.from_drift`` (slot table) + its ILU(0), and ``UpwindSystem`` (compact), then
time, alternating, one Eisenstat sweep pair (the preconditioned operator) and a cold
``solve_linear`` to 1e-8. Prints medians, the ratio compact / slot table, the iterations
and the bytes of each system's tables (from the arrays).
"""

from __future__ import annotations

import argparse
import statistics
import time
from typing import Any

import numpy as np

from densafe.grid import Grid
from densafe.hjb.compact import UpwindSystem
from densafe.hjb.linsolve import StencilSystem, solve_linear
from densafe.hjb.operator import UpwindStencil
from densafe.scenario import load_scenario


def segway_u0_loop(shape: tuple[int, ...]) -> tuple[Any, Grid, np.ndarray, np.ndarray]:
    """``(problem, grid, drift, cost)``: the shipped Segway on a grid of ``shape`` under
    its nominal controller clipped to the input box (the drift ``(n, *shape)`` and the
    running cost ``shape`` at the nodes); shared with benchmarks/adjoint_compact.py."""
    sc = load_scenario("segway")
    pr = sc.problem()
    grid = Grid(sc.grid_lo, sc.grid_hi, shape, periodic=list(sc.periodic))
    x = grid.points()
    lo, hi = pr.u_lo, pr.u_hi
    sh = (-1,) + (1,) * grid.ndim
    pol = np.clip(np.asarray(sc.nominal()(x), dtype=float).reshape((lo.size,) + grid.shape),
                  lo.reshape(sh), hi.reshape(sh))
    drift = np.asarray(pr.dynamics(x, pol), dtype=float)
    cost = np.asarray(pr.cost(x, pol), dtype=float)
    return pr, grid, drift, cost


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--shape", default="97x28x35x24")
    ap.add_argument("--repeats", type=int, default=4)
    args = ap.parse_args(argv)
    shape = tuple(int(s) for s in args.shape.split("x"))
    pr, grid, drift, cost = segway_u0_loop(shape)
    b = (cost + 1e4 * pr.danger_mask(grid)).ravel()
    del cost
    st = UpwindStencil(grid)
    table = StencilSystem.from_drift(st, drift, pr.kappa)
    compact = UpwindSystem(st, drift, pr.kappa)
    systems = {"slot table": table, "compact": compact}
    ilus = {k: s.split_ilu("auto") for k, s in systems.items()}
    v = np.random.default_rng(0).standard_normal(grid.size)
    out = np.empty_like(v)
    for k in systems:  # compile / warm up
        assert ilus[k] is not None
        ilus[k].apply(v, out)  # type: ignore[union-attr]
        solve_linear(systems[k], b)
    sweep: dict[str, list[float]] = {k: [] for k in systems}
    solve: dict[str, list[float]] = {k: [] for k in systems}
    its: dict[str, int] = {}
    for _ in range(args.repeats):
        for k, s in systems.items():
            t0 = time.perf_counter()
            ilus[k].apply(v, out)  # type: ignore[union-attr]
            sweep[k].append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            _, info = solve_linear(s, b)
            solve[k].append(time.perf_counter() - t0)
            its[k] = info.iterations
    nbytes = {k: sum(s.nbytes().values()) / grid.size for k, s in systems.items()}
    print(f"{grid.size} nodes ({args.shape}), medians of {args.repeats}")
    print(f"{'system':>12} {'sweep s':>8} {'solve s':>8} {'its':>4} {'tables B/node':>14}")
    for k in systems:
        print(f"{k:>12} {statistics.median(sweep[k]):8.4f} {statistics.median(solve[k]):8.3f} "
              f"{its[k]:>4} {nbytes[k]:14.0f}")
    r_sw = statistics.median(sweep["compact"]) / statistics.median(sweep["slot table"])
    r_so = statistics.median(solve["compact"]) / statistics.median(solve["slot table"])
    print(f"compact / slot table: sweep {r_sw:.2f}x, solve {r_so:.2f}x")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
