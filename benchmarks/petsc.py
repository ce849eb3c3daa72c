"""PETSc backend strong scaling, 1 -> 2 ranks, on the Segway grid (49 x 14 x 18 x 12).

Run with the MPI environment that ``make test-mpi`` builds::

    PETSC_DIR=/usr/lib/petscdir/petsc3.18/x86_64-linux-gnu-real \\
        build/venv-mpi/bin/python benchmarks/petsc.py [--ranks 1 2] [--presets bjacobi-ilu ...]

The driver starts ``mpiexec -n K`` of this file in ``--worker`` mode for every preset and
rank count. A worker solves the Segway HJB (policy iteration from the LQR-reference
policy, no penalty: Algorithm 1's first primal) and the discrete adjoint of its policy,
and prints one JSON line: the slowest rank's seconds per phase (assembly, KSP,
improvement, adjoint), the KSP iterations, the matrix bytes per node (``MatGetInfo``)
and the peak resident memory per rank.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from typing import Any

import numpy as np

SHAPE = (49, 14, 18, 12)
LO = [-2.1, -0.6, -0.4, -1.5]
HI = [2.1, 2.0, 0.4, 1.5]


def worker(preset: str, shape: tuple[int, ...]) -> dict[str, Any]:
    from densafe.backends.petsc import (
        GridLayout,
        KSPSettings,
        PolicyIteration,
        density_adjoint_petsc,
    )
    from densafe.grid import Grid
    from densafe.hjb import HJBSettings
    from densafe.systems import segway

    prob = segway.problem(segway.Params())
    grid = Grid(LO, HI, shape)
    ksp = KSPSettings.preset(preset)
    t0 = time.perf_counter()
    lay = GridLayout(grid)
    pi = PolicyIteration(lay, dynamics=prob.dynamics, cost=prob.cost, kappa=prob.kappa,
                         u_lo=prob.u_lo, u_hi=prob.u_hi, settings=HJBSettings(), ksp=ksp)
    t_setup = time.perf_counter() - t0
    sol = pi.solve(np.zeros(lay.shape))
    from petsc4py import PETSc

    # AIJ storage: a value and a column index per stored entry, two row pointers per row
    isz = np.dtype(PETSc.IntType).itemsize
    nz = float(pi.last_matrix.getInfo(PETSc.Mat.InfoType.LOCAL)["nz_allocated"])
    mat_bytes = lay.sum(nz * (8 + isz) + 2 * (lay.size + 1) * isz)
    drift = np.asarray(prob.dynamics(lay.points(), sol.policy), dtype=float)
    phi = lay.local(prob.supply.on_grid(grid))
    t1 = time.perf_counter()
    rho, ainfo = density_adjoint_petsc(lay, drift, prob.kappa, phi, ksp=ksp,
                                       matrix=pi.last_matrix)
    t_adj = time.perf_counter() - t1
    pi.destroy()
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024.0
    tm = {k: lay.max(v) for k, v in sol.timings.items()}
    return {
        "preset": preset, "ranks": lay.nranks, "nodes": grid.size, "owned": lay.size,
        "converged": sol.converged, "evaluations": sol.iterations,
        "ksp_iterations": sol.linear_iterations, "ksp_total": int(sum(sol.linear_iterations)),
        "setup_s": lay.max(t_setup), "assembly_s": tm["assembly"], "ksp_s": tm["linear"],
        "improvement_s": tm["improvement"], "hjb_total_s": tm["total"],
        "adjoint_s": lay.max(t_adj), "adjoint_iterations": ainfo["iterations"],
        "adjoint_mass_ok": bool(ainfo["mass_check"].passed),
        "matrix_bytes_per_node": mat_bytes / grid.size,
        "max_rss_per_rank_MB": lay.max(rss) / 2**20,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--ranks", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--presets", nargs="+", default=["bjacobi-ilu", "asm-ilu", "hypre"])
    ap.add_argument("--shape", type=int, nargs="+", default=list(SHAPE))
    args = ap.parse_args(argv)
    shape = tuple(args.shape)
    if args.worker:
        out = worker(args.presets[0], shape)
        from mpi4py import MPI

        if MPI.COMM_WORLD.Get_rank() == 0:
            print("RESULT " + json.dumps(out), flush=True)
        return 0
    rows = []
    for preset in args.presets:
        for k in args.ranks:
            cmd = ["mpiexec", "--allow-run-as-root", "--oversubscribe", "-n", str(k),
                   sys.executable, __file__, "--worker", "--presets", preset, "--shape",
                   *map(str, shape)]
            t0 = time.perf_counter()
            run = subprocess.run(cmd, capture_output=True, text=True, env=os.environ.copy())
            wall = time.perf_counter() - t0
            lines = [ln for ln in run.stdout.splitlines() if ln.startswith("RESULT ")]
            if run.returncode != 0 or not lines:
                print(f"{preset} on {k} ranks failed:\n{run.stdout[-2000:]}{run.stderr[-2000:]}")
                continue
            row = json.loads(lines[-1][7:]) | {"wall_s": wall}
            rows.append(row)
            print(json.dumps(row), flush=True)
    print(f"\n{'preset':<13}{'ranks':>6}{'evals':>6}{'KSP its':>8}{'assembly':>10}{'KSP':>8}"
          f"{'improve':>9}{'HJB':>8}{'adjoint':>9}{'B/node':>8}{'RSS/rank':>10}")
    for r in rows:
        print(f"{r['preset']:<13}{r['ranks']:>6}{r['evaluations']:>6}{r['ksp_total']:>8}"
              f"{r['assembly_s']:>9.2f}s{r['ksp_s']:>7.2f}s{r['improvement_s']:>8.2f}s"
              f"{r['hjb_total_s']:>7.2f}s{r['adjoint_s']:>8.2f}s"
              f"{r['matrix_bytes_per_node']:>8.0f}{r['max_rss_per_rank_MB']:>8.0f}MB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
