"""The discrete adjoint on the compact transposed system against the slot table.

    python benchmarks/adjoint_compact.py [--shape 97x14x35x12] [--repeats 2]

On the Segway scenario's bounds, the closed loop of the legacy controller ``u0`` (as in
``benchmarks/compact.py``) with the scenario's ``kappa`` and supply: solve
``(kappa I - A_u)^T rho = phi_+`` to the adjoint's default ``rtol = 1e-11`` with

- ``compact``: ``density_adjoint(..., solver="iterative")``, i.e.
  ``UpwindSystem(...).transposed()`` (the tables of ``M`` read column-wise);
- ``slot table``: the earlier path, ``StencilSystem.from_drift(...).transpose()`` and
  its own ILU(0) (its own reflection).

Prints, per path: the wall time (median of ``--repeats``, alternating), the Krylov
iterations, the traced (tracemalloc) peak above the start of one call in B/node, the
mass residual ``kappa sum(rho) / sum(phi) - 1``, and the duality gap
``|<phi_+, V> - <rho, C_u>| / <rho, C_u>`` with ``V`` the compact primal solve of
``(kappa I - A_u) V = C_u`` to 1e-12; then ``max |rho_c - rho_s| / max rho_s``.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
import tracemalloc
from pathlib import Path
from typing import Any

import numpy as np

from densafe.density import density_adjoint
from densafe.grid import Grid
from densafe.hjb.compact import UpwindSystem
from densafe.hjb.linsolve import LinearSolverSettings, StencilSystem, solve_linear
from densafe.hjb.operator import UpwindStencil

sys.path.insert(0, str(Path(__file__).resolve().parent))
from compact import segway_u0_loop  # noqa: E402  (benchmarks/compact.py)


def _slot_table(grid: Grid, drift: np.ndarray, phi: np.ndarray, kappa: float
                ) -> tuple[np.ndarray, Any]:
    system = StencilSystem.from_drift(UpwindStencil(grid), drift, kappa).transpose()
    return solve_linear(system, phi.ravel(), settings=LinearSolverSettings(rtol=1e-11,
                                                                           maxiter=5000))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--shape", default="97x14x35x12")
    ap.add_argument("--repeats", type=int, default=2)
    args = ap.parse_args(argv)
    shape = tuple(int(s) for s in args.shape.split("x"))
    pr, grid, drift, cost = segway_u0_loop(shape)
    c_u = cost.ravel()
    phi = pr.supply.on_grid(grid)
    kappa = pr.kappa

    def compact() -> tuple[np.ndarray, int]:
        d = density_adjoint(grid, drift, None, pr.supply, kappa, solver="iterative")
        return d.density.ravel(), int(d.info["iterations"])

    def table() -> tuple[np.ndarray, int]:
        rho, info = _slot_table(grid, drift, phi, kappa)
        return rho, info.iterations

    paths = {"compact": compact, "slot table": table}
    rhos: dict[str, np.ndarray] = {}
    its: dict[str, int] = {}
    peak: dict[str, float] = {}
    for k, fn in paths.items():  # compile, then the traced peak of one call
        fn()
        tracemalloc.start()
        base = tracemalloc.get_traced_memory()[0]
        rhos[k], its[k] = fn()
        peak[k] = (tracemalloc.get_traced_memory()[1] - base) / grid.size
        tracemalloc.stop()
    times: dict[str, list[float]] = {k: [] for k in paths}
    for _ in range(args.repeats):
        for k, fn in paths.items():
            t0 = time.perf_counter()
            fn()
            times[k].append(time.perf_counter() - t0)
    V, vinfo = solve_linear(UpwindSystem(UpwindStencil(grid), drift, kappa), c_u,
                            settings=LinearSolverSettings(rtol=1e-12, maxiter=5000))
    primal = float(np.dot(phi.ravel(), V))
    print(f"{grid.size} nodes ({args.shape}), u0's closed loop, medians of {args.repeats}; "
          f"primal V: {vinfo.iterations} its, residual {vinfo.residual:.1e}")
    print(f"{'path':>11} {'wall s':>7} {'its':>4} {'traced B/node':>14} {'mass res':>9} "
          f"{'duality gap':>12}")
    for k in paths:
        rho = rhos[k]
        mass = kappa * rho.sum() / phi.sum() - 1.0
        dual = float(np.dot(rho, c_u))
        print(f"{k:>11} {statistics.median(times[k]):7.2f} {its[k]:>4} {peak[k]:14.0f} "
              f"{mass:9.1e} {abs(primal - dual) / abs(dual):12.1e}")
    ref = rhos["slot table"]
    diff = float(np.max(np.abs(rhos["compact"] - ref)) / np.max(np.abs(ref)))
    l1 = float(np.sum(np.abs(rhos["compact"] - ref)) / np.sum(np.abs(ref)))
    print(f"compact vs slot table: max |d rho| / max rho = {diff:.1e}, L1 relative {l1:.1e}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
