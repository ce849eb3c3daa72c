"""`densafe segway` with the shipped defaults, timed by stage, beside a baseline.

    .venv/bin/python benchmarks/segway.py [--baseline-iterations 5]

1. The full synthesis (Algorithm 1, KDE) of the shipped scenario, then the verification of
   u* and u0 on 10^4 runs each, exactly as `densafe segway` runs them.
2. Baseline, in the same process: the first iterations of the same synthesis with the
   primal's linear solves done by BiCGSTAB + Jacobi (a plain Krylov method, as the paper's
   "indirect method"), to compare the cost of one primal-dual iteration.

The paper reports 223 iterations and no total time. Medians per iteration and ratios.
"""

from __future__ import annotations

import argparse
import statistics
import time

from densafe.app import _density_options, segway_problem
from densafe.hjb import HJBSettings, LinearSolverSettings
from densafe.scenario import load_scenario
from densafe.synthesis import synthesize
from densafe.verify import verify


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--baseline-iterations", type=int, default=5)
    args = ap.parse_args()
    sc = load_scenario()
    grid = sc.grid()
    prob = segway_problem(sc)
    sy = sc.synthesis
    kw = dict(density="kde", alpha=sy.alpha, rho_max=sy.rho_max, eps=sy.eps,
              density_options=_density_options(sc, "kde"), seed=sy.seed, progress=False)
    # warm the numba caches outside the timings
    synthesize(prob, grid, max_iter=1, **kw)  # type: ignore[arg-type]

    t0 = time.perf_counter()
    res = synthesize(prob, grid, max_iter=sy.max_iter, **kw)  # type: ignore[arg-type]
    t_syn = time.perf_counter() - t0
    t1 = time.perf_counter()
    rep = verify(sc, {"u*": res.controller()}, samples=sc.verify.samples, seed=sc.verify.seed,
                 dt=sc.verify.dt)
    t_ver = time.perf_counter() - t1

    base = synthesize(
        prob, grid, max_iter=args.baseline_iterations,
        hjb_settings=HJBSettings(linear=LinearSolverSettings(preconditioner="jacobi")),
        **kw,  # type: ignore[arg-type]
    )
    n = min(args.baseline_iterations, res.iterations)

    def per_it(r, key):  # type: ignore[no-untyped-def]
        return statistics.median(h[key] for h in r.history[:n])

    print(f"densafe segway benchmark: grid {grid.shape} ({grid.size} nodes), "
          f"N = {sy.N} trajectories, t_s = {sy.t_s}")
    print(f"{'case':<44} {'value':>10}")
    print(f"{'synthesis: iterations':<44} {res.iterations:>10d}  converged={res.converged}")
    print(f"{'synthesis: total (s)':<44} {t_syn:>10.1f}")
    print(f"{'verification, u* and u0 x 10^4 runs (s)':<44} {t_ver:>10.1f}")
    print(f"{'synthesis + verification (s)':<44} {t_syn + t_ver:>10.1f}  target <= 180")
    hj, hb = per_it(res, "t_hjb"), per_it(base, "t_hjb")
    dj, db = per_it(res, "t_density"), per_it(base, "t_density")
    print(f"first {n} iterations, median seconds per iteration:")
    print(f"{'  primal (HJB), densafe ILU(0)':<44} {hj:>10.2f}")
    print(f"{'  primal (HJB), BiCGSTAB + Jacobi baseline':<44} {hb:>10.2f}  ratio {hb / hj:.1f}x")
    print(f"{'  dual (KDE), both':<44} {dj:>10.2f} / {db:.2f}")
    us, u0 = rep["u*"], rep["u0"]
    print(f"verify u*: unsafe {us.n_unsafe}/{us.n_runs} (95% UB {us.unsafe_upper95:.1e}), "
          f"reached {100 * us.frac_reached:.1f}%; u0: unsafe {u0.n_unsafe}/{u0.n_runs}")


if __name__ == "__main__":
    main()
