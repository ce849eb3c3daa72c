"""The compiled rollout and verification kernels against a baseline revision, in one process.

    python benchmarks/kernels.py [--base REV] [--runs 200] [--steps 5000] [--repeats 5]

The baseline is the kernel factories (``densafe.density.rollout._make_fused`` and
``densafe.verify._make_mc``) of git revision ``--base`` (default ``main``), read with
``git show`` and imported as private modules beside the current package; the current ones
are this tree's. Each is run, alternating, through the package's own drivers
(``rollout(engine="compiled")`` and ``verify.simulate(engine="compiled")``) on the Segway
(its compiled right-hand side and nominal controller) under a grid policy: the nominal
controller tabulated on the shipped scenario's grid (multilinear; modes ``"interp"`` and
``"commit"`` for the verification), and under the compiled nominal itself. After a
warm-up call that compiles each kernel, medians of ``--repeats`` over
``--runs`` trajectories of ``--steps`` RK4 steps; one numba thread. Then the grid's own
interpolation kernels of both revisions (``densafe.grid``): ``interp_many`` on a batch of
``10^6`` states and ``interp_point_ws`` called once per state from a compiled loop, on a
random table of the same grid. Every output must be bit-equal between the two, or the
benchmark fails. Times are CPU seconds of this process (``time.process_time``: on a shared
machine far steadier than wall time; the kernels run in this thread alone).
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import importlib.util
import pathlib
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from typing import Any

import numba
import numpy as np

import densafe.verify as V
from densafe.density.rollout import closed_loop, rollout
from densafe.policy import GridPolicy
from densafe.scenario import load_scenario

R = importlib.import_module("densafe.density.rollout")  # the package re-exports `rollout`
ROOT = pathlib.Path(__file__).resolve().parents[1]
FIELDS = ("unsafe", "start_unsafe", "left_grid", "diverged", "goal", "clearance", "t_unsafe",
          "cost", "final")


def _base_module(rev: str, path: str, name: str, tmp: pathlib.Path,
                 rename: dict[str, str] | None = None) -> Any:
    """Module ``path`` of git revision ``rev``, imported as ``name`` (its imports resolve to
    the current package, or as ``rename`` maps module names: only its kernels are used)."""
    src = subprocess.run(["git", "-C", str(ROOT), "show", f"{rev}:{path}"], check=True,
                         capture_output=True, text=True).stdout
    for old, new in (rename or {}).items():
        src = src.replace(old, new)
    f = tmp / f"{name}.py"
    f.write_text(src)
    spec = importlib.util.spec_from_file_location(name, f)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    spec.loader.exec_module(mod)
    return mod


_CACHES: dict[int, dict[Any, Any]] = {}


@contextlib.contextmanager
def _factory(module: Any, attr: str, cache: str, factory: Callable[..., Any]) -> Iterator[None]:
    """Run ``module``'s driver with ``factory`` making its kernels (a cache of its own,
    kept between calls: each kernel compiles once)."""
    old, old_cache = getattr(module, attr), getattr(module, cache)
    setattr(module, attr, factory)
    setattr(module, cache, _CACHES.setdefault(id(factory), {}))
    try:
        yield
    finally:
        setattr(module, attr, old)
        setattr(module, cache, old_cache)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--base", default="main")
    ap.add_argument("--runs", type=int, default=200)
    ap.add_argument("--steps", type=int, default=5000)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--only", choices=("all", "simulation", "interpolation", "sweeps"),
                    default="all")
    args = ap.parse_args()
    numba.set_num_threads(1)
    tmp = pathlib.Path(tempfile.mkdtemp(prefix="densafe-kernels-"))
    if args.only in ("all", "sweeps"):
        _sweep_cases(args.base, tmp, args.repeats)
        if args.only == "sweeps":
            return
    base_r = _base_module(args.base, "densafe/density/rollout.py", "_base_rollout", tmp)
    base_v = _base_module(args.base, "densafe/verify.py", "_base_verify", tmp)
    base_g = _base_module(args.base, "densafe/grid.py", "_base_grid", tmp)
    sc = load_scenario("segway")
    pr, grid = sc.problem(), sc.grid()
    comp = sc.system.compiled(sc.params)
    nominal = sc.nominal()
    table = np.asarray(nominal(grid.points()), dtype=float).reshape((-1,) + grid.shape)
    pol = GridPolicy(grid, table)
    x0 = pr.supply.sample(args.runs, np.random.default_rng(sc.verify.seed))
    dt = sc.verify.dt
    kw = dict(problem=pr, dt=dt, grid=grid, danger=sc.system.danger(sc.params),
              distance=sc.system.distance(sc.params), goal=sc.system.goal(sc.params),
              compiled=comp, nominal=nominal, clip_input=sc.verify.clip_input,
              engine="compiled")
    fc = closed_loop(pr.dynamics, pol, compiled=comp)
    cases: dict[str, tuple[Any, str, str, Callable[..., Any], Callable[[Any], Any]]] = {}
    for kind, mod, attr, cache, fac in (("baseline", R, "_make_fused", "_KERNELS",
                                         base_r._make_fused),
                                        ("current", R, "_make_fused", "_KERNELS",
                                         R._make_fused)):
        cases[f"rollout/{kind}"] = (mod, attr, cache, fac, lambda n, x=x0: rollout(
            fc, x[:, :n], t_s=dt, n_steps=args.steps, record_every=args.steps,
            engine="compiled").final)
    for ctrl_name, ctrl in (("u* interp", pol), ("u* commit", pol.with_mode("commit")),
                            ("u0", nominal)):
        for kind, fac in (("baseline", base_v._make_mc), ("current", V._make_mc)):
            cases[f"verify {ctrl_name}/{kind}"] = (
                V, "_make_mc", "_MC_KERNELS", fac,
                lambda n, c=ctrl, x=x0: V.simulate(controller=c, x0=x[:, :n],
                                                   horizon=args.steps * dt, **kw))
    print(f"compiled kernels, baseline = {args.base}, current = this tree: {args.runs} runs x "
          f"{args.steps} RK4 steps (Segway, dt {dt} s), medians of {args.repeats} (CPU s), "
          f"one process, one numba thread, numba {numba.__version__}")
    print(f"{'case':<20} {'baseline s':>10} {'current s':>10} {'us/step cur':>11} "
          f"{'ratio':>8} {'min rt':>7}  bit-equal")
    print(f"{'':<20} (ratio: current / baseline of the medians; min rt: of the minima)")
    groups = list(dict.fromkeys(k.split("/")[0] for k in cases))
    for g in groups if args.only != "interpolation" else ():
        res: dict[str, Any] = {}
        times: dict[str, list[float]] = {}
        for kind in ("baseline", "current"):  # warm-up: compiles
            mod, attr, cache, fac, fn = cases[f"{g}/{kind}"]
            with _factory(mod, attr, cache, fac):
                fn(2)
        for _ in range(args.repeats):
            for kind in ("baseline", "current"):
                mod, attr, cache, fac, fn = cases[f"{g}/{kind}"]
                with _factory(mod, attr, cache, fac):
                    t0 = time.process_time()
                    res[kind] = fn(args.runs)
                    times.setdefault(kind, []).append(time.process_time() - t0)
        a, b = res["baseline"], res["current"]
        if isinstance(a, np.ndarray):
            same = np.array_equal(a, b, equal_nan=True)
        else:
            same = all(np.array_equal(getattr(a, f), getattr(b, f), equal_nan=True)
                       for f in FIELDS)
        if not same:
            raise SystemExit(f"{g}: the baseline and current kernels disagree")
        mb, mc = (statistics.median(times[k]) for k in ("baseline", "current"))
        lb, lc = (min(times[k]) for k in ("baseline", "current"))
        print(f"{g:<20} {mb:>10.3f} {mc:>10.3f} {1e6 * mc / (args.runs * args.steps):>11.3f} "
              f"{mc / mb:>8.3f} {lc / lb:>7.3f}  yes")
    if args.only != "simulation":
        _interp_cases(base_g, grid, args.repeats)


def _sweep_cases(rev: str, tmp: pathlib.Path, repeats: int) -> None:
    """Eisenstat's two sweeps (one preconditioned product) of the base revision's kernels
    (``linsolve._eisenstat``, ``_eisenstat_seam`` and ``compact._c_eisenstat``) against the
    current one (``hjb._sweeps._eisenstat``, both storage forms), on a 60x40x30x20 upwind
    system without and with a periodic axis; CPU medians of ``repeats`` x 10 products."""
    from densafe.grid import Grid
    from densafe.hjb.compact import UpwindSystem
    from densafe.hjb.operator import UpwindStencil
    from densafe.hjb.stencil import StencilSystem

    bl = _base_module(rev, "densafe/hjb/linsolve.py", "_base_linsolve", tmp)
    bc = _base_module(rev, "densafe/hjb/compact.py", "_base_compact", tmp,
                      {"densafe.hjb.linsolve": "_base_linsolve"})
    shape = (60, 40, 30, 20)
    for label, per in (("no seam", (False,) * 4), ("seam", (False, False, True, False))):
        g = Grid([-1.0] * 4, [1.0] * 4, shape, periodic=list(per))
        x = g.points().reshape((4,) + shape)
        f = np.stack([np.sin(2 * x[1]) + 0.3 * x[0], -x[0] + 0.2 * x[2],
                      np.cos(x[3]) - x[1], x[2] * x[0] - 0.1])
        st = UpwindStencil(g)
        ss = StencilSystem.from_drift(st, f, 0.7)
        us = UpwindSystem(st, f, 0.7)
        ss.setup("ilu0")
        il = ss._ilu["auto"]
        cilu = us.split_ilu("auto")
        assert cilu is not None
        v = np.random.default_rng(1).standard_normal(g.size)
        t, y = np.empty_like(v), np.empty_like(v)

        def old_table(out: np.ndarray, il: Any = il, v: Any = v, t: Any = t,
                      y: Any = y) -> Any:
            if il.seam_rows.size:
                return bl._eisenstat_seam(il.Lh, il.Uh, il.strides, il.c, il.seam_rows,
                                          il.seam_cols, il.seam_vals, v, t, y, out)
            return bl._eisenstat(il.Lh, il.Uh, il.strides, il.c, v, t, y, out)

        def old_compact(out: np.ndarray, s: Any = us, v: Any = v, t: Any = t,
                        y: Any = y) -> Any:
            return bc._c_eisenstat(s.H, s.diag, s.dinv, s.strides, s._wr, s._wc, s._wv, v,
                                   t, y, out)

        tilu = ss.split_ilu("auto")
        assert tilu is not None
        cases = {"table": (old_table, lambda out, a=tilu, v=v: a.apply(v, out)),
                 "compact": (old_compact, lambda out, a=cilu, v=v: a.apply(v, out))}
        for form, (old, new) in cases.items():
            outs = [np.empty_like(v), np.empty_like(v)]
            old(outs[0])
            new(outs[1])
            if not np.array_equal(outs[0], outs[1]):
                raise SystemExit(f"Eisenstat {form} {label}: the kernels disagree")
            times: list[list[float]] = [[], []]
            for _ in range(repeats):
                for j, fn in enumerate((old, new)):
                    t0 = time.process_time()
                    for _ in range(10):
                        fn(outs[j])
                    times[j].append((time.process_time() - t0) / 10)
            mb, mc = (statistics.median(tt) for tt in times)
            lb, lc = (min(tt) for tt in times)
            name = f"eisenstat {form} {label}"
            print(f"{name:<26} {1e3 * mb:>8.2f} ms {1e3 * mc:>8.2f} ms  ratio {mc / mb:.3f} "
                  f"(minima {lc / lb:.3f}), bit-equal")


def _interp_cases(base_g: Any, grid: Any, repeats: int) -> None:
    """``interp_many`` (batch) and ``interp_point_ws`` (one state per call, from a compiled
    loop) of the base revision and the current tree, alternating, medians."""
    import densafe.grid as G

    rng = np.random.default_rng(2)
    values = np.ascontiguousarray(rng.uniform(-40, 40, (1, grid.size)))
    lo, dx, shape, strides, per = grid.kernel_constants()
    Q = 10**6
    span = grid.hi - grid.lo
    pts = np.ascontiguousarray(grid.lo[:, None] - 0.05 * span[:, None]
                               + 1.1 * span[:, None] * rng.random((grid.ndim, Q)))
    blo, bhi = np.full(grid.ndim, -np.inf), np.full(grid.ndim, np.inf)

    def loop_of(point: Any, workspace: Any) -> Any:
        @numba.njit
        def loop(values, pts, lo, dx, shape, strides, per, out):  # type: ignore[no-untyped-def]
            frac, step, w, off = workspace(pts.shape[0])
            x = np.empty(pts.shape[0])
            for q in range(pts.shape[1]):
                for k in range(pts.shape[0]):
                    x[k] = pts[k, q]
                point(values, x, lo, dx, shape, strides, per, out, q, frac, step, w, off)

        return loop

    runs = {
        "interp_many 1e6": {
            k: (lambda m=m: m.interp_many(values, pts, lo, dx, shape, strides, per,
                                          np.empty((1, Q)), blo, bhi, 0) and None)
            for k, m in (("baseline", base_g), ("current", G))},
    }
    loops = {k: loop_of(m.interp_point_ws, m.interp_workspace)
             for k, m in (("baseline", base_g), ("current", G))}
    outs: dict[str, Any] = {k: np.empty((1, Q)) for k in loops}
    runs["interp_point_ws 1e6"] = {
        k: (lambda lp=lp, k=k: lp(values, pts, lo, dx, shape, strides, per, outs[k]))
        for k, lp in loops.items()}
    for name, fns in runs.items():
        times: dict[str, list[float]] = {k: [] for k in fns}
        for fn in fns.values():
            fn()  # compile
        for _ in range(repeats):
            for k, fn in fns.items():
                t0 = time.process_time()
                fn()
                times[k].append(time.process_time() - t0)
        mb, mc = (statistics.median(times[k]) for k in ("baseline", "current"))
        lb, lc = (min(times[k]) for k in ("baseline", "current"))
        print(f"{name:<20} {mb:>10.3f} {mc:>10.3f} {1e6 * mc / Q:>11.3f} {mc / mb:>8.3f} "
              f"{lc / lb:>7.3f}  (us/state)")
    a, b = (np.empty((1, Q)) for _ in range(2))
    base_g.interp_many(values, pts, lo, dx, shape, strides, per, a, blo, bhi, 0)
    G.interp_many(values, pts, lo, dx, shape, strides, per, b, blo, bhi, 0)
    if not (np.array_equal(a, b) and np.array_equal(outs["baseline"], outs["current"])
            and np.array_equal(a, outs["current"])):
        raise SystemExit("interpolation: the baseline and current kernels disagree")
    print(f"{'':<20} interpolation bit-equal (batch, per state, and with each other)")


if __name__ == "__main__":
    main()
