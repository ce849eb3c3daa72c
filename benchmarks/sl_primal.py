"""The semi-Lagrangian primal against the upwind one, in one process (issue 15 item 4).

    .venv/bin/python benchmarks/sl_primal.py [SCENARIO] [--sigma S | --run DIR] [--cfl C]

For the scenario's grid (default ``segway``), at ``sigma = 0`` and at one fixed ``sigma``
on the danger nodes (``--sigma``, or the ``sigma_max`` of the returned iteration in
``DIR/result.json`` of a shipped ``densafe run``), it solves the primal three ways:
the upwind :func:`densafe.solve_hjb`; the same with the nominal region as Dirichlet data
(:func:`densafe.engine.nominal_region`, what ``synthesis.nominal_region`` does); and
:func:`densafe.hjb.semilagrangian.solve_hjb_sl`. For each: ``min V``, the share of V = 0
nodes, the share of the *far* nodes (``benchmarks/penalty_spread.py``: u0's loop stays in
the box and two bandwidths from the danger nodes for the verification horizon; there the
exact u* is u0) where ``|u* - clip(u0)|`` is below 1% of the input range, the median and
worst deviation there, the policy iterations and the wall time.

The semi-Lagrangian primal runs with each engine of ``--engines`` (default ``compiled``;
``numpy,compiled`` gives the before/after in one process, with the largest differences of
``V`` and of the policy between the two); ``--only-sl`` skips the upwind rows.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from penalty_spread import far_nodes  # noqa: E402

from densafe import solve_hjb  # noqa: E402
from densafe.engine import nominal_region  # noqa: E402
from densafe.hjb.semilagrangian import DEFAULT_SL_CFL, solve_hjb_sl  # noqa: E402
from densafe.scenario import load_scenario  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("scenario", nargs="?", default="segway")
    ap.add_argument("--sigma", type=float, default=None)
    ap.add_argument("--run", default=None, help="a run dir whose sigma_max to use")
    ap.add_argument("--cfl", type=float, default=DEFAULT_SL_CFL)
    ap.add_argument("--set", action="append", default=[], dest="overrides")
    ap.add_argument("--engines", default="compiled",
                    help="comma-separated engines of the SL primal (numpy, compiled)")
    ap.add_argument("--only-sl", action="store_true")
    args = ap.parse_args()
    sigma = args.sigma
    if sigma is None and args.run:
        res = json.loads((Path(args.run) / "result.json").read_text())
        it = res["returned_iteration"]
        sigma = next(h["sigma_max"] for h in res["history"] if h["iteration"] == it)
    sc = load_scenario(args.scenario, args.overrides)
    rr = sc.resolve()
    prob, grid = rr.problem, rr.grid
    engines = [e.strip() for e in args.engines.split(",") if e.strip()]
    far, danger, h = far_nodes(sc, prob, grid)
    lo, hi = np.asarray(prob.u_lo, float), np.asarray(prob.u_hi, float)
    pts = grid.points().reshape(grid.ndim, -1)
    ref = np.clip(np.asarray(prob.cost.reference(pts), float).reshape(len(lo), -1),
                  lo[:, None], hi[:, None])
    region = nominal_region(prob, grid, danger, 2 * h)
    kw = dict(dynamics=prob.dynamics, cost=prob.cost, kappa=prob.kappa, u_lo=prob.u_lo,
              u_hi=prob.u_hi)
    print(f"{args.scenario}: {grid.size} nodes, {int(far.sum())} far, "
          f"{int(danger.sum())} danger, nominal region "
          f"{0 if region is None else int(region.sum())}, sigma = {sigma}", flush=True)
    print("| sigma | primal | min V | V = 0 nodes | far: u* = u0 | median dev. | worst | "
          "iterations | converged | time (s) |")
    print("|---:|---|---:|---:|---:|---:|---:|---:|---|---:|")
    for sig in [0.0] + ([sigma] if sigma else []):
        names = ([] if args.only_sl else ["upwind", "upwind + nominal region"]) + \
            [f"semi-Lagrangian {e}" for e in engines]
        first = None
        for name in names:
            pen = dict(sigma=sig, danger=danger) if sig else {}
            t0 = time.perf_counter()
            if name.startswith("semi-Lagrangian"):
                s = solve_hjb_sl(grid, **kw, **pen, cfl=args.cfl,  # type: ignore[arg-type]
                                 compiled=rr.compiled, engine=name.split()[-1])
                its, conv, extra = s.iterations, s.converged, f" (dt {s.dt:.3g})"
                if first is None:
                    first = s
                else:
                    extra += (f" (vs first: max dV {np.max(np.abs(s.value - first.value)):.2g}"
                              f", max du {np.max(np.abs(s.policy - first.policy)):.2g})")
            else:
                known = dict(known=region, known_policy=ref.reshape((len(lo),) + grid.shape)) \
                    if name != "upwind" and region is not None else {}
                s = solve_hjb(grid, **kw, **pen, **known)  # type: ignore[arg-type]
                its, conv, extra = s.iterations, s.converged, ""
            wall = time.perf_counter() - t0
            t = np.asarray(s.policy, float).reshape(len(lo), -1)
            dev = np.max(np.abs(t - ref) / (hi - lo)[:, None], axis=0)[far]
            V = np.asarray(s.value)
            print(f"| {sig:.4g} | {name}{extra} | {V.min():.3g} | {np.mean(V == 0):.1%} | "
                  f"{np.mean(dev < 0.01):.1%} | {np.median(dev):.2%} | {dev.max():.1%} | "
                  f"{its} | {conv} | {wall:.1f} |", flush=True)


if __name__ == "__main__":
    main()
