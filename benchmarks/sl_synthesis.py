"""Algorithm 1 with the semi-Lagrangian primal against the default, verified the same way.

    .venv/bin/python benchmarks/sl_synthesis.py [SCENARIO] [--baseline RUN_DIR] [--samples N]

Runs :func:`densafe.synthesize` on the scenario with the scenario's own settings and
density options (what ``densafe run`` does) but with
:class:`densafe.sl_engine.SemiLagrangianEngine` as the engine, then verifies its policy
and, in the same process with the same seed and samples, the policy of ``RUN_DIR`` (a
``densafe run SCENARIO --out RUN_DIR`` with the default upwind primal) with
:func:`densafe.app.verify_scenario` (the scenario's [verify]): unsafe runs, worst
clearance, goal fraction and mean cost ``int e^{-kappa t} |u - u0|^2 dt``.
"""

from __future__ import annotations

import argparse
import time

from densafe import load_policy
from densafe.app import verify_scenario
from densafe.scenario import load_scenario
from densafe.sl_engine import SemiLagrangianEngine
from densafe.synthesis import synthesize


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("scenario", nargs="?", default="segway")
    ap.add_argument("--baseline", default=None)
    ap.add_argument("--samples", type=int, default=None)
    ap.add_argument("--cfl", type=float, default=None)
    ap.add_argument("--set", action="append", default=[], dest="overrides")
    args = ap.parse_args()
    sc = load_scenario(args.scenario, args.overrides)
    rr = sc.resolve()
    opts = dict(sc.density_options())
    if sc.synthesis.density == "kde" and rr.compiled is not None:
        opts.setdefault("compiled", rr.compiled)
    eng_opts = {} if args.cfl is None else {"cfl": args.cfl}
    if rr.compiled is not None:  # the compiled path kernel, as `densafe run` builds it
        eng_opts["compiled"] = rr.compiled
    t0 = time.perf_counter()
    res = synthesize(rr.problem, rr.grid, sc.synthesis, density_options=opts, progress=False,
                     engine=SemiLagrangianEngine(rr.problem, rr.grid, **eng_opts),
                     callback=lambda k, r: print(f"  iteration {k}: sigma_max "
                                                 f"{r.get('sigma_max'):.4g}, danger fraction "
                                                 f"{r.get('danger_fraction'):.3g}, "
                                                 f"trajectories in X_d "
                                                 f"{r.get('danger_trajectories')}, "
                                                 f"hjb its {r.get('hjb_iterations')}, "
                                                 f"t {time.perf_counter() - t0:.0f} s",
                                                 flush=True))
    wall = time.perf_counter() - t0
    print(f"semi-Lagrangian synthesis: converged {res.converged}, {res.iterations} "
          f"iterations, {wall:.0f} s: {res.message[:300]}", flush=True)
    rows = [("semi-Lagrangian primal", res.controller())]
    if args.baseline:
        rows.append((f"upwind primal ({args.baseline})",
                     load_policy(f"{args.baseline}/result.npz")))
    print("| primal | unsafe runs | worst clearance | goal fraction | mean cost | u0 cost |")
    print("|---|---:|---:|---:|---:|---:|")
    for name, pol in rows:
        v = verify_scenario(sc, pol, samples=args.samples, progress=False, resolved=rr)
        c, c0 = v["controllers"]["u*"], v["controllers"]["u0"]
        print(f"| {name} | {c['n_unsafe']}/{c['n_runs']} | {c['clearance_worst']:.4g} | "
              f"{c['goal_fraction']:.3f} | {c['mean_cost']:.2f} +- {c['cost_sem']:.2f} | "
              f"{c0['mean_cost']:.2f} |", flush=True)


if __name__ == "__main__":
    main()
