"""The optimality report's HJB solves: where each starts (issue 20, item 1).

    python benchmarks/optimality.py RUN_DIR [--modes nearest,last]

Rebuilds the serial engine of a ``densafe run segway`` folder (its grid, the scenario's
problem; without the nominal region, so the adjoint is the plain upwind one) and runs
:func:`densafe.synthesis.optimality_report` on the run's returned policy, once per warm
start rule (``synthesis._WARM_START``), one after the other in this process:
``nearest`` (each probe starts from the solution at the nearer of the golden section's
two interior points) and ``last`` (from the previous probe's, the earlier rule).
Prints each probe's multiplier, policy evaluations and seconds, the totals, and the
relative differences of ``cost``, ``lower_bound`` and each probe's ``g`` between the rules.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from densafe import synthesis
from densafe.engine import SerialEngine
from densafe.io import read_result_file
from densafe.scenario import load_scenario


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run_dir")
    ap.add_argument("--modes", default="nearest,last")
    args = ap.parse_args(argv)
    folder = Path(args.run_dir)
    _, _, grid, policy = read_result_file(folder)
    meta = json.loads((folder / "result.json").read_text(encoding="utf-8"))
    hint = max((h["sigma_max"] for h in meta.get("history", [])), default=0.0)
    first = meta.get("history", [{}])[0]
    unc = first.get("primal_cost") if first.get("sigma_max") == 0 else None
    pr = load_scenario("segway").problem()
    scale = synthesis.cost_scale(pr, grid)  # the loop's S with step = "auto"
    engine = SerialEngine(pr, grid)
    out = {}
    for mode in args.modes.split(","):
        synthesis._WARM_START = mode
        rep = synthesis.optimality_report(engine, None, policy, hint, scale,  # type: ignore[arg-type]
                                          8, unc)
        out[mode] = rep
        ev = sum(int(p.get("evaluations", 0)) for p in rep["probes"])
        print(f"{mode}: {rep['seconds']:.1f} s, {ev} evaluations; cost {rep['cost']:.12g}, "
              f"lower_bound {rep['lower_bound']:.12g}")
        for p in rep["probes"]:
            print(f"   lambda {p['lambda']:12.6g}  g {p['g']:.12g}  evaluations "
                  f"{p.get('evaluations', '-')}  s {p.get('seconds', 0.0):.2f}")
    modes = list(out)
    if len(modes) == 2:
        x, y = out[modes[0]], out[modes[1]]
        for key in ("cost", "lower_bound"):
            print(f"{key}: relative difference {abs(x[key] - y[key]) / abs(y[key]):.1e}")
        dg = max(abs(p["g"] - q["g"]) / max(abs(q["g"]), 1e-300)
                 for p, q in zip(x["probes"], y["probes"], strict=True))
        same = [p["lambda"] for p in x["probes"]] == [q["lambda"] for q in y["probes"]]
        print(f"probes: same multipliers {same}, max relative g difference {dg:.1e}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
