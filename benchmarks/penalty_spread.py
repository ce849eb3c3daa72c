"""Where the penalty reaches: the share of 'far' nodes at which u* is u0 (issue 15, item 4).

    .venv/bin/python benchmarks/penalty_spread.py SCENARIO RUN_DIR [SCENARIO RUN_DIR ...]

``RUN_DIR`` holds the ``result.npz`` of ``densafe run SCENARIO --out RUN_DIR`` (with the same
``--set`` overrides, if any, passed here as ``--set``). A node is *far* when the continuous
closed loop of u0 (clipped to the input box) started there stays, for the verification
horizon (RK4 at the verification step), in the grid's box and at least two KDE bandwidths
(per axis, on the grid: the danger-node mask dilated by ``ceil(2 h_k / dx_k)`` cells) from
the danger nodes. There the constrained and the unconstrained problems agree, so the exact
u* is u0. The table gives the far nodes and the share of them where ``|u* - clip(u0)|`` is
below 1% of the input range on every input, with the median and worst deviation; then how
many far nodes lie in the nominal region (:func:`densafe.engine.nominal_loops` with the
run's margin and ``nominal_region_saturated``: the Dirichlet data ``u* = clip(u0)`` that
``synthesis.nominal_region`` gives the primal, where the share is 100% by construction) and
the share among the far nodes outside it, which the scheme alone decides.
"""

from __future__ import annotations

import argparse
import math

import numpy as np
from scipy import ndimage

from densafe import load_policy, solve_hjb
from densafe.engine import nominal_loops
from densafe.scenario import load_scenario


def _bandwidth(sc, grid) -> np.ndarray:  # type: ignore[no-untyped-def]
    opts = sc.density_options()
    if opts.get("bandwidth") is not None:
        return np.broadcast_to(np.asarray(opts["bandwidth"], float), (grid.ndim,)).copy()
    cells = float(opts.get("bandwidth_cells") or 1.5)
    return cells * np.asarray(grid.spacing, float)


def far_nodes(sc, prob, grid) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # type: ignore[no-untyped-def]
    """``(far, danger, h)``: the far mask (flat), the danger nodes and the bandwidths."""
    pts = grid.points().reshape(grid.ndim, -1)  # (n, N)
    danger = np.asarray(prob.danger(pts), bool).reshape(grid.shape)
    h = _bandwidth(sc, grid)
    reach = [int(math.ceil(2 * h[k] / grid.spacing[k])) for k in range(grid.ndim)]
    near = ndimage.binary_dilation(danger, structure=np.ones([2 * r + 1 for r in reach], bool))
    lo, hi = np.asarray(prob.u_lo, float), np.asarray(prob.u_hi, float)
    u0 = prob.cost.reference  # the nominal controller u0 of eq. (26)

    def f(x: np.ndarray) -> np.ndarray:
        u = np.clip(np.asarray(u0(x), float).reshape(len(lo), -1), lo[:, None], hi[:, None])
        return np.asarray(prob.dynamics(x, u), float)

    dt = sc.verify.dt * 5  # far is decided with margin to spare: a coarser step suffices
    steps = int(round(sc.verify.horizon / dt))
    x = pts.copy()
    far = ~near.ravel()
    glo, ghi = np.asarray(grid.lo), np.asarray(grid.hi)
    per = np.asarray(grid.periodic, bool)
    for _ in range(steps):
        k1 = f(x)
        k2 = f(x + dt / 2 * k1)
        k3 = f(x + dt / 2 * k2)
        k4 = f(x + dt * k3)
        x = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        if per.any():
            span = (ghi - glo)[per]
            x[per] = glo[per, None] + np.mod(x[per] - glo[per, None], span[:, None])
        inside = np.all((x >= glo[:, None]) & (x <= ghi[:, None]), axis=0)
        idx = np.rint((np.clip(x, glo[:, None], ghi[:, None]) - glo[:, None])
                      / np.asarray(grid.spacing)[:, None]).astype(int)
        if per.any():
            idx[per] %= np.asarray(grid.shape)[per, None]
        far &= inside & ~near[tuple(idx)]
    return far, danger, h


def far_share(spec: str, run_dir: str, overrides: list[str]) -> dict[str, float]:
    """The far nodes of one run and the shares of them where u* (and the free optimum) = u0."""
    sc = load_scenario(spec, overrides)
    prob, grid = sc.problem(), sc.grid()
    if getattr(prob.cost, "reference", None) is None:
        raise SystemExit(f"{spec}: the cost has no reference u0 to compare with")
    pol = load_policy(f"{run_dir}/result.npz")
    pts = grid.points().reshape(grid.ndim, -1)  # (n, N)
    lo, hi = np.asarray(prob.u_lo, float), np.asarray(prob.u_hi, float)
    u0 = prob.cost.reference
    far, danger, h = far_nodes(sc, prob, grid)
    ref = np.clip(np.asarray(u0(pts), float).reshape(len(lo), -1), lo[:, None], hi[:, None])
    free = solve_hjb(grid, dynamics=prob.dynamics, cost=prob.cost, kappa=prob.kappa,
                     u_lo=prob.u_lo, u_hi=prob.u_hi)
    # the run's own region: the margin and kind Algorithm 1 used (KdeMethod.penalty_reach)
    loops = nominal_loops(prob, grid, danger, h + np.asarray(grid.spacing, float),
                          saturated=sc.synthesis.nominal_region_saturated)
    inside = np.zeros(grid.size, bool) if loops is None else loops[0].ravel()
    out: dict[str, float] = {"nodes": grid.size, "far": int(far.sum()),
                             "min_V0": float(free.value.min()),
                             "far_known": int((far & inside).sum())}
    for key, table in (("", pol.table), ("free_", free.policy)):
        t = np.asarray(table, float).reshape(len(lo), -1)
        dev = np.max(np.abs(t - ref) / (hi - lo)[:, None], axis=0)[far]
        out[key + "share"] = float(np.mean(dev < 0.01)) if dev.size else math.nan
        out[key + "median"] = float(np.median(dev)) if dev.size else math.nan
        out[key + "worst"] = float(dev.max()) if dev.size else math.nan
    t = np.asarray(pol.table, float).reshape(len(lo), -1)
    dev = np.max(np.abs(t - ref) / (hi - lo)[:, None], axis=0)[far & ~inside]
    out["outside_share"] = float(np.mean(dev < 0.01)) if dev.size else math.nan
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("pairs", nargs="+", help="SCENARIO RUN_DIR pairs")
    ap.add_argument("--set", action="append", default=[], dest="overrides")
    args = ap.parse_args()
    if len(args.pairs) % 2:
        ap.error("give SCENARIO RUN_DIR pairs")
    print("| scenario | nodes | far nodes | u* = u0 (within 1% of the range) | "
          "median deviation | worst | sigma = 0: u* = u0 | median | worst | min V at "
          "sigma = 0 | far nodes in the nominal region | u* = u0 at the far nodes outside it |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for spec, d in zip(args.pairs[::2], args.pairs[1::2], strict=True):
        r = far_share(spec, d, args.overrides)
        print(f"| {spec} | {r['nodes']} | {r['far']} | {100 * r['share']:.1f}% | "
              f"{100 * r['median']:.2f}% | {100 * r['worst']:.1f}% | "
              f"{100 * r['free_share']:.1f}% | {100 * r['free_median']:.2f}% | "
              f"{100 * r['free_worst']:.1f}% | {r['min_V0']:.3g} | {r['far_known']} | "
              f"{100 * r['outside_share']:.1f}% |", flush=True)


if __name__ == "__main__":
    main()
