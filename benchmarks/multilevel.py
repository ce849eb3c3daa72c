"""Nested iteration against a plain cold start of policy iteration, in one process.

    .venv/bin/python benchmarks/multilevel.py [SHAPE ...]     (default 49x14x18x12 97x28x35x24)

The Segway (scenario bounds and cost, sigma = 1e4 on its danger set): a cold ``solve_hjb``
with ``HJBSettings(multilevel=False)`` and with the default (coarse grid first on grids of
>= 1e5 nodes), side by side; time, fine-grid evaluations, Krylov iterations, the coarse
levels, and the difference of the two values (the same fixed point).
"""

from __future__ import annotations

import sys
import time

import numpy as np

from densafe.grid import Grid
from densafe.hjb import HJBSettings, solve_hjb
from densafe.scenario import load_scenario


def main(shapes: list[str]) -> None:
    sc = load_scenario("segway")
    p = sc.problem()
    kw = dict(dynamics=p.dynamics, cost=p.cost, kappa=p.kappa, u_lo=p.u_lo, u_hi=p.u_hi)

    def grid(sh: tuple[int, ...]) -> Grid:
        return Grid(sc.grid_lo, sc.grid_hi, sh, periodic=list(sc.periodic))

    tiny = grid((9, 5, 6, 5))  # compile every kernel outside the timings
    solve_hjb(tiny, sigma=1e4, danger=p.danger_mask(tiny), **kw)  # type: ignore[arg-type]
    print(f"{'grid':<14} {'nodes':>9} {'start':<10} {'s':>7} {'PI':>3} {'Krylov':>6}  levels")
    for text in shapes:
        sh = tuple(int(a) for a in text.split("x"))
        g = grid(sh)
        d = p.danger_mask(g)
        sols = {}
        for ml in (False, True):
            t0 = time.perf_counter()
            s = solve_hjb(g, sigma=1e4, danger=d, settings=HJBSettings(multilevel=ml),
                          **kw)  # type: ignore[arg-type]
            dt = time.perf_counter() - t0
            sols[ml] = s
            lv = [(tuple(x["shape"]), x["iterations"]) for x in s.levels]
            print(f"{text:<14} {g.size:>9} {'nested' if ml else 'cold':<10} {dt:>7.2f} "
                  f"{s.iterations:>3} {sum(s.linear_iterations):>6}  {lv}", flush=True)
        a, b = sols[False].value, sols[True].value
        print(f"{'':<14} max |V_cold - V_nested| / max |V| = "
              f"{float(np.max(np.abs(a - b)) / np.max(np.abs(a))):.1e}")


if __name__ == "__main__":
    main(sys.argv[1:] or ["49x14x18x12", "97x28x35x24"])
