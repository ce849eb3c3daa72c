"""The nominal region of the shipped Segway on finer grids: ``python
benchmarks/nominal_region.py [SHAPE ...]`` (default ``49x14x18x12 97x14x35x12``).

:func:`densafe.engine.nominal_region` (once per Algorithm 1 run, in the first iteration's
``t_hjb``) simulates ``u0``'s closed loop from every node with steps of at most half a
cell, so its work grows with nodes x steps. Each grid: wall and CPU seconds and the
region's node count of the numpy path and of the compiled kernel (the Segway's compiled
parts), one process (margin: three spacings), and whether the two regions are equal.
"""

from __future__ import annotations

import sys
import time

from densafe.engine import nominal_region
from densafe.grid import Grid
from densafe.scenario import load_scenario


def main() -> None:
    shapes = sys.argv[1:] or ["49x14x18x12", "97x14x35x12"]
    rr = load_scenario("segway").resolve()
    pr, g0, comp = rr.problem, rr.grid, rr.compiled
    for text in shapes:
        shape = tuple(int(v) for v in text.split("x"))
        g = Grid(g0.lo, g0.hi, shape, periodic=g0.periodic)
        d = pr.danger_mask(g)
        regions = []
        for label, kw in (("numpy", {}), ("compiled", {"compiled": comp})):
            t, c = time.perf_counter(), time.process_time()
            r = nominal_region(pr, g, d, 3.0 * g.spacing, **kw)
            regions.append(r)
            print(f"{text:>14s} {g.size:>10,d} nodes  {label:>8s}  wall "
                  f"{time.perf_counter() - t:7.1f} s  cpu {time.process_time() - c:7.1f} s  "
                  f"region {'-' if r is None else int(r.sum())} nodes", flush=True)
        a, b = regions
        same = a is not None and b is not None and bool((a == b).all())
        print(f"{text:>14s} regions equal node for node: {same}", flush=True)


if __name__ == "__main__":
    main()
