"""Every shipped system end to end with Algorithm 1's defaults, beside the paper's fixed step.

    .venv/bin/python benchmarks/systems.py [--systems segway,dubins,acc] [--samples N]

For each shipped scenario, exactly as ``densafe run NAME`` runs it (default settings: the
scale-free step and the danger-mass-fraction tolerance): the synthesis (iterations, time,
HJB and density time), then the Monte Carlo verification of u* and u0 (``--samples`` runs
each, default the scenario's). Baseline, in the same process: the same synthesis with the
paper's fixed step ``alpha`` (``--alpha``, default 20, the README example's value of the
first version) and the paper's absolute stopping test ``eps`` (``--eps``, 1e-3), capped at
the scenario's ``max_iter``: what a user without tuning would have had. Times are seconds on
this shared machine (noisy: compare within one run).
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from typing import Any

from densafe.app import verify_scenario
from densafe.scenario import load_scenario
from densafe.synthesis import synthesize


def _synth(sc: Any, **over: Any) -> tuple[Any, float]:
    t0 = time.perf_counter()
    st = dataclasses.replace(sc.synthesis, **over) if over else sc.synthesis
    res = synthesize(sc.problem(), sc.grid(), st, density_options=sc.density_options(),
                     progress=False)
    return res, time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--systems", default="segway,dubins,acc")
    ap.add_argument("--samples", type=int, default=None)
    ap.add_argument("--alpha", type=float, default=20.0)
    ap.add_argument("--eps", type=float, default=1e-3)
    ap.add_argument("--no-baseline", action="store_true")
    args = ap.parse_args()
    rows = []
    for name in args.systems.split(","):
        sc = load_scenario(name)
        res, t_syn = _synth(sc)
        t0 = time.perf_counter()
        ver = verify_scenario(sc, res.controller(), samples=args.samples, progress=False)
        t_ver = time.perf_counter() - t0
        us, u0 = ver["controllers"]["u*"], ver["controllers"]["u0"]
        base = None
        if not args.no_baseline:
            b, t_b = _synth(sc, step="fixed", alpha=args.alpha, eps=args.eps)
            base = (b, t_b)
        rows.append((name, sc, res, t_syn, t_ver, us, u0, base))
        print(f"[{name}] {res.message} ({t_syn:.1f} s)", flush=True)
    print()
    print("| system | grid nodes | iterations | synthesis s | verify s | u* unsafe | "
          "u* clearance worst | u* goal | u0 unsafe | fixed-step baseline |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---|")
    for name, sc, res, t_syn, t_ver, us, u0, base in rows:
        if base is None:
            btxt = "-"
        else:
            b, t_b = base
            btxt = (f"{'converged' if b.converged else 'NOT converged'} in {b.iterations} its, "
                    f"{t_b:.0f} s")
        goal = "n/a" if us["goal_fraction"] is None else f"{100 * us['goal_fraction']:.0f}%"
        worst = "n/a" if us["clearance_worst"] is None else f"{us['clearance_worst']:+.3f}"
        print(f"| {name} | {sc.grid().size} | {res.iterations} "
              f"({'converged' if res.converged else 'NOT converged'}) | {t_syn:.1f} | "
              f"{t_ver:.1f} | {us['n_unsafe']}/{us['n_runs']} "
              f"(UB {us['unsafe_upper95']:.1e}) | {worst} | {goal} | "
              f"{u0['n_unsafe']}/{u0['n_runs']} | {btxt} |")


if __name__ == "__main__":
    main()
