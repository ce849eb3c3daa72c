"""The adjoint density on the Fig. 3 toy: upwind vs semi-Lagrangian (issue 20, item 2).

    .venv/bin/python benchmarks/adjoint.py [--repeats 3] [--grids 81,161,321]

For each grid, the relative L1 error against the closed form
``rho(x) = int_0^inf e^{-(kappa + tr A) t} phi(e^{-A t} x) dt`` (Simpson in t, step
0.05 s, to 300 s; computed once on the finest grid, whose every second / fourth node are
the coarser grids' nodes when they are 2^k - 1 refinements of each other) and the wall
time of one :func:`densafe.density.density_adjoint` call (median of ``--repeats``, the
machine is shared), for ``scheme = "upwind"`` (its default solver), the semi-Lagrangian
scheme at its default ``cfl``, and at ``cfl = 64`` and ``dt = 2`` s. Also the duality
gap ``|<phi_+, V_SL> - <rho, C>| / <rho, C>`` for ``C = |x|^2`` and the mass error of
each semi-Lagrangian run, and the fitted order (slope of log L1 vs log h).
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
from scipy.linalg import expm

from densafe.density import density_adjoint
from densafe.density.semilagrangian import DEFAULT_CFL, semi_lagrangian_chain
from densafe.toy import A_TOY, KAPPA_TOY, toy_closed_loop, toy_grid, toy_supply


def closed_form(n: int) -> np.ndarray:
    g = toy_grid(n)
    x = g.points().reshape(2, -1)
    sup = toy_supply()
    h = 0.05
    ts = np.arange(0.0, 300.0 + h / 2, h)
    w = np.full(ts.size, h / 3)
    w[1:-1:2] *= 4
    w[2:-1:2] *= 2
    step = expm(-A_TOY * h)
    rate = KAPPA_TOY + np.trace(A_TOY)
    rho = np.zeros(x.shape[1])
    for t, wt in zip(ts, w, strict=True):
        rho += wt * np.exp(-rate * t) * sup.pdf(x)
        x = step @ x
    return rho.reshape(g.shape)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--grids", default="81,161,321")
    args = ap.parse_args()
    grids = sorted(int(v) for v in args.grids.split(","))
    fine = grids[-1]
    t0 = time.perf_counter()
    exact_fine = closed_form(fine)
    print(f"closed form on {fine}^2 nodes: {time.perf_counter() - t0:.1f} s")
    variants = [("upwind", {}), (f"semi-Lagrangian, cfl = {DEFAULT_CFL:g} (default)",
                                 {"scheme": "semi-lagrangian"}),
                ("semi-Lagrangian, cfl = 64", {"scheme": "semi-lagrangian", "cfl": 64.0}),
                ("semi-Lagrangian, dt = 2 s", {"scheme": "semi-lagrangian", "dt": 2.0})]
    errors: dict[str, list[float]] = {name: [] for name, _ in variants}
    print("| scheme | grid | L1 error | time (s) | dt | substeps | solver its | duality gap "
          "| mass error |")
    print("|---|---|---|---|---|---|---|---|---|")
    for n in grids:
        if (fine - 1) % (n - 1):
            raise SystemExit(f"grid {n} is not a subgrid of {fine}")
        s = (fine - 1) // (n - 1)
        exact = exact_fine[::s, ::s]
        g = toy_grid(n)
        sup = toy_supply()
        phi = sup.on_grid(g)
        C = (g.points() ** 2).sum(axis=0)
        for name, kw in variants:
            times = []
            for _ in range(args.repeats):
                t = time.perf_counter()
                r = density_adjoint(g, toy_closed_loop, None, sup, KAPPA_TOY, **kw)
                times.append(time.perf_counter() - t)
            l1 = float(np.abs(r.density - exact).sum() / exact.sum())
            errors[name].append(l1)
            gap = mass = "-"
            dt = sub = "-"
            if "scheme" in kw:
                ch = semi_lagrangian_chain(g, toy_closed_loop, KAPPA_TOY,
                                           cfl=kw.get("cfl", DEFAULT_CFL), dt=kw.get("dt"))
                V, _ = ch.value(C, solver="direct")
                rd = density_adjoint(g, toy_closed_loop, None, sup, KAPPA_TOY,
                                     solver="direct", **kw)
                dual = float(np.sum(rd.density * C))
                gap = f"{abs(float(np.sum(phi * V)) - dual) / dual:.1e}"
                mass = f"{r.info['mass_residual']:.1e}"
                dt, sub = f"{r.info['dt']:.3g}", str(r.info["substeps"])
            print(f"| {name} | {n}^2 | {100 * l1:.2f}% | {statistics.median(times):.3f} | {dt} "
                  f"| {sub} | {r.info.get('iterations', '-')} | {gap} | {mass} |", flush=True)
    h = np.array([8.0 / (n - 1) for n in grids])
    print()
    for name, e in errors.items():
        order = float(np.polyfit(np.log(h), np.log(e), 1)[0])
        print(f"{name}: fitted order {order:.2f}")


if __name__ == "__main__":
    main()
