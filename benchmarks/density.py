"""Speed of the dual's two hot paths (issue 3 and 10 targets), with naive baselines.

    .venv/bin/python benchmarks/density.py [--repeats 3] [--big]

1. rollout: 10^4 Segway trajectories x 2500 RK4 steps (t_s = 4 ms) under a grid policy
   (21 x 21 x 21 x 16 table, multilinear). Target <= 5 s. Each engine of
   :func:`densafe.density.rollout` in the same process (generic: numpy per step; buffered:
   preallocated stages; compiled: the Segway's compiled right-hand side fused with the
   policy interpolation in one kernel), wall and CPU seconds, and a check that all three
   give the same states bit for bit. The compiled engine runs at one numba thread (its
   serial kernel) and at ``NUMBA_NUM_THREADS`` (its parallel kernel), the two interleaved
   repeat by repeat, and the two must agree bit for bit. Baseline: a Python loop over
   trajectories (same RK4, same policy), timed on a few and scaled.
2. KDE: 10^7 weighted samples onto the 148176-node Segway grid, h = 1.5 spacings.
   Target <= 2 s. At one thread (the serial scatter) and at ``NUMBA_NUM_THREADS``
   (axis-0 slabs on the threads), interleaved, bit for bit the same field. Baseline:
   loop-free numpy (per-axis weights, ``np.add.at`` over the support offsets), timed on
   10^6 samples and scaled.

``--big`` (issue 10, the dual at scale; minutes): KDE of 10^8 weighted samples onto a
10^7-node 4-D grid (fed in chunks of 10^7 samples), a compiled rollout of 10^5 Segway
trajectories x 2500 steps (only the final state recorded), and a streamed ``density_kde``
of 10^5 trajectories x 250 steps on the 148176-node grid, each with its time and the peak
RSS.
``--fused`` (issue 20, item 1): ``density_kde`` of 4000 Segway trajectories x 2500 steps
(10^7 samples) onto the 148176-node grid with the Segway's danger test and a running cost,
the KDE fused into the rollout kernel (``danger_distance=``) against the unfused path
(rollout with the numpy danger test, then ``kde_scatter``), alternating in one process;
densities equal to 1e-12, danger counts, times and starts exactly, or the run fails.
The machine is shared: medians of ``--repeats`` for the small cases, one run for the big.
"""

from __future__ import annotations

import argparse
import resource
import statistics
import time

import numba
import numpy as np

from densafe.density import closed_loop, density_kde, kde_on_grid, kde_scatter, rollout
from densafe.grid import Grid
from densafe.policy import GridPolicy

GRID = Grid([-2.5, -1.5, -0.4, -2.0], [2.5, 2.5, 0.4, 2.0], (21, 21, 21, 16))


def segway_F():  # type: ignore[no-untyped-def]
    try:
        from densafe.systems.segway import segway_rhs

        return segway_rhs, "densafe.systems.segway.segway_rhs"
    except ImportError:  # eq. (24) inline
        M, m, l, r, J, g = 7.912, 44.798, 0.16845, 0.195, 3.836, 9.81

        def F(x, u):  # type: ignore[no-untyped-def]
            u = u[0]
            a, b, c = M + m, m * l * np.cos(x[2]), m * l * l + J
            det = a * c - b * b
            h1, h2 = u / r, m * l * g * x[2] - u
            return np.stack([x[1], (c * h1 - b * h2) / det, x[3], (a * h2 - b * h1) / det])

        return F, "inline eq. (24)"


def policy() -> GridPolicy:
    X = GRID.points()
    K = np.array([2.0, 6.0, 60.0, 8.0])  # a stabilizing-looking state feedback, tabulated
    u = np.clip((K[:, None, None, None, None] * X).sum(axis=0), -20, 20)
    return GridPolicy(GRID, u[None])


def med(f, repeats):  # type: ignore[no-untyped-def]
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        f()
        ts.append(time.perf_counter() - t)
    return statistics.median(ts)


def med_cpu(f, repeats):  # type: ignore[no-untyped-def]
    """Median wall and median CPU seconds (the CPU time shows what a shared machine hides)."""
    ws, cs = [], []
    for _ in range(repeats):
        t, c = time.perf_counter(), time.process_time()
        f()
        ws.append(time.perf_counter() - t)
        cs.append(time.process_time() - c)
    return statistics.median(ws), statistics.median(cs)


def peak_rss_gb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20


def segway_compiled():  # type: ignore[no-untyped-def]
    from densafe.systems.segway import Params, compiled

    return compiled(Params())


def x0_segway(N, rng):  # type: ignore[no-untyped-def]
    return np.stack([rng.uniform(-2, 1.5, N), rng.normal(0, 0.1, N),
                     rng.normal(0, 0.01, N), rng.normal(0, 0.02, N)])


def big() -> None:
    """The dual at scale (issue 10): 10^5 trajectories, 10^8 samples onto 10^7 nodes.

    Run from the smallest to the largest footprint, so that each peak RSS (a maximum over
    the process so far) belongs to its own case.
    """
    rng = np.random.default_rng(1)
    print(f"threads {numba.get_num_threads()}; peak RSS at start {peak_rss_gb():.2f} GB")
    F, _ = segway_F()
    pol = policy()
    fc = closed_loop(F, pol, compiled=segway_compiled())
    N, M, t_s = 10**5, 2500, 0.004
    x0 = x0_segway(N, rng)
    rollout(fc, x0[:, :4], t_s=t_s, n_steps=2)  # compile
    t = time.perf_counter()
    c = time.process_time()
    r = rollout(fc, x0, t_s=t_s, n_steps=M, record_every=M)
    print(f"{'rollout 1e5 traj x 2500 RK4 steps, ' + r.engine + ', final state only':58s} "
          f"wall {time.perf_counter() - t:8.1f} s  cpu {time.process_time() - c:8.1f} s  "
          f"peak RSS {peak_rss_gb():.2f} GB")
    from densafe.systems.segway import paper_supply

    Gs = Grid([-2.1, -0.6, -0.4, -1.5], [2.1, 2.0, 0.4, 1.5], (49, 14, 18, 12))
    t = time.perf_counter()
    c = time.process_time()
    res = density_kde(Gs, F, pol, paper_supply(), 0.5, n_trajectories=N, t_s=t_s, rng=0,
                      n_steps=250, compiled=segway_compiled())
    label = f"density_kde 1e5 traj x {res.info['n_steps']} steps -> 148176 nodes, streamed"
    print(f"{label:58s} "
          f"wall {time.perf_counter() - t:8.1f} s  cpu {time.process_time() - c:8.1f} s  "
          f"peak RSS {peak_rss_gb():.2f} GB  (sample {res.timings['sample']:.1f} s, "
          f"kde {res.timings['kde']:.1f} s, {res.n_samples:.3g} samples, "
          f"mass check {'passed' if res.mass_check and res.mass_check.passed else 'FAILED'})")
    G = Grid([-2.5, -1.5, -0.4, -2.0], [2.5, 2.5, 0.4, 2.0], (97, 56, 43, 43))
    h = 1.5 * G.spacing
    rho = np.zeros(G.shape)
    S, chunk = 10**8, 10**7
    t = time.perf_counter()
    c = time.process_time()
    for _ in range(S // chunk):
        s = G.lo[:, None] + (G.hi - G.lo)[:, None] * rng.random((4, chunk))
        kde_scatter(G, s, np.full(chunk, 1.0 / S), h, out=rho)
    t_kde, c_kde = time.perf_counter() - t, time.process_time() - c
    print(f"{'KDE 1e8 uniform samples -> ' + str(G.size) + ' nodes (chunks of 1e7)':58s} "
          f"wall {t_kde:8.1f} s  cpu {c_kde:8.1f} s  peak RSS {peak_rss_gb():.2f} GB  "
          f"mass {rho.sum() * G.cell_volume:.6f}")


def fused(repeats: int) -> None:
    """The KDE fused into the compiled rollout against the unfused path (``--fused``)."""
    from densafe.systems.segway import Params, danger, paper_supply

    F, _ = segway_F()
    pol = policy()
    comp = segway_compiled()
    par = Params()
    Gs = Grid([-2.1, -0.6, -0.4, -1.5], [2.1, 2.0, 0.4, 1.5], (49, 14, 18, 12))
    N, M, t_s = 4000, 2500, 0.004

    def cost(x, u):  # type: ignore[no-untyped-def]
        return (x[0] - 1.0) ** 2 + 0.01 * u[0] ** 2

    kw = dict(n_trajectories=N, t_s=t_s, rng=0, n_steps=M, compiled=comp,
              bandwidth=1.5 * Gs.spacing, danger=danger(par), running_cost=cost)
    cases = {"unfused": {}, "fused": {"danger_distance": comp.distance}}
    for extra in cases.values():  # compile
        density_kde(Gs, F, pol, paper_supply(), 0.5, **(kw | {"n_trajectories": 64,
                                                            "n_steps": 10} | extra))
    res: dict[str, object] = {}
    ws: dict[str, list[float]] = {k: [] for k in cases}
    cs: dict[str, list[float]] = {k: [] for k in cases}
    for _ in range(repeats):
        for name, extra in cases.items():
            w, c = time.perf_counter(), time.process_time()
            res[name] = density_kde(Gs, F, pol, paper_supply(), 0.5, **(kw | extra))
            ws[name].append(time.perf_counter() - w)
            cs[name].append(time.process_time() - c)
    a, b = res["unfused"], res["fused"]
    scale = float(np.abs(a.density).max())  # type: ignore[attr-defined]
    dev = float(np.abs(b.density - a.density).max()) / scale  # type: ignore[attr-defined]
    same = (a.info["danger_trajectories"] == b.info["danger_trajectories"]  # type: ignore[attr-defined]
            and a.info["danger_starts"] == b.info["danger_starts"]  # type: ignore[attr-defined]
            and a.n_danger_trajectories == b.n_danger_trajectories)  # type: ignore[attr-defined]
    if not (dev <= 1e-12 and same):
        raise SystemExit(f"fused and unfused KDE disagree: density {dev:.3g}, danger {same}")
    print(f"threads {numba.get_num_threads()}; density_kde {N} Segway trajectories x {M} "
          f"steps ({N * (M + 1):.3g} samples) -> {Gs.size} nodes, danger test and running "
          f"cost; medians of {repeats}, alternating")
    for name in cases:
        print(f"  {name:8s} wall {statistics.median(ws[name]):7.2f} s  "
              f"cpu {statistics.median(cs[name]):7.2f} s  (all: "
              f"{', '.join(f'{t:.2f}' for t in ws[name])})")
    mw = {k: statistics.median(v) for k, v in ws.items()}
    mc = {k: statistics.median(v) for k, v in cs.items()}
    print(f"  unfused / fused: {mw['unfused'] / mw['fused']:.2f}x "
          f"wall, {mc['unfused'] / mc['fused']:.2f}x cpu; "
          f"density max rel. difference {dev:.2g}; danger trajectories "
          f"{b.n_danger_trajectories} (equal, same times and starts); peak RSS "  # type: ignore[attr-defined]
          f"{peak_rss_gb():.2f} GB")


def threads_side_by_side(fn, threads, repeats):  # type: ignore[no-untyped-def]
    """Median wall and CPU seconds of ``fn`` at each thread count of ``threads``, the counts
    interleaved repeat by repeat (a shared machine's load then hits all alike); returns
    ``{t: (wall, cpu)}`` and the last result at each count."""
    before = numba.get_num_threads()
    ws: dict[int, list[float]] = {t: [] for t in threads}
    cs: dict[int, list[float]] = {t: [] for t in threads}
    last = {}
    try:
        for _ in range(repeats):
            for t in threads:
                numba.set_num_threads(t)
                w, c = time.perf_counter(), time.process_time()
                last[t] = fn()
                ws[t].append(time.perf_counter() - w)
                cs[t].append(time.process_time() - c)
    finally:
        numba.set_num_threads(before)
    return {t: (statistics.median(ws[t]), statistics.median(cs[t])) for t in threads}, last


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--big", action="store_true", help="the issue-10 scale runs (minutes)")
    ap.add_argument("--fused", action="store_true",
                    help="density_kde with the KDE fused into the rollout, against unfused")
    args = ap.parse_args()
    if args.big:
        big()
        return
    if args.fused:
        fused(args.repeats)
        return
    T = numba.get_num_threads()  # NUMBA_NUM_THREADS; the default runs use all of them
    threads = [1, T] if T > 1 else [1]
    F, src = segway_F()
    pol = policy()
    f = closed_loop(F, pol, compiled=segway_compiled())
    rng = np.random.default_rng(0)
    N, M, t_s = 10_000, 2500, 0.004
    x0 = x0_segway(N, rng)
    roll: dict[str, tuple[float, float]] = {}
    finals = {}
    for eng in ("generic", "buffered"):
        rollout(f, x0[:, :10], t_s=t_s, n_steps=3, engine=eng)  # compile
        roll[eng] = med_cpu(lambda eng=eng: rollout(f, x0, t_s=t_s, n_steps=M,
                                                     record_every=10, engine=eng), 1)
        finals[eng] = rollout(f, x0[:, :200], t_s=t_s, n_steps=M, record_every=M,
                              engine=eng).final
    # the compiled engine: its serial kernel (one thread) and its parallel kernel (T threads)
    for t in threads:
        numba.set_num_threads(t)
        rollout(f, x0[:, :100], t_s=t_s, n_steps=3, engine="compiled")  # compile
        finals[f"compiled/{t}"] = rollout(f, x0[:, :200], t_s=t_s, n_steps=M, record_every=M,
                                          engine="compiled").final
    numba.set_num_threads(T)
    by_t, states = threads_side_by_side(
        lambda: rollout(f, x0, t_s=t_s, n_steps=M, record_every=10, engine="compiled").states,
        threads, args.repeats)
    for t in threads:
        roll[f"compiled/{t}"] = by_t[t]
    same = all(np.array_equal(finals[e], finals["generic"]) for e in finals)
    same_t = all(np.array_equal(states[t], states[1]) for t in threads)
    t_roll = roll[f"compiled/{T}"][0]

    def naive_one(x):  # type: ignore[no-untyped-def]
        for _ in range(M):
            k1 = f(x)
            k2 = f(x + 0.5 * t_s * k1)
            k3 = f(x + 0.5 * t_s * k2)
            k4 = f(x + t_s * k3)
            x = x + t_s / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        return x

    nb = 4
    t_naive_roll = med(lambda: [naive_one(x0[:, i:i + 1]) for i in range(nb)], 1) * N / nb

    S = 10**7
    s = GRID.lo[:, None] + (GRID.hi - GRID.lo)[:, None] * rng.random((4, S))
    w = np.full(S, 1.0 / S)
    h = 1.5 * GRID.spacing
    for t in threads:
        numba.set_num_threads(t)
        kde_on_grid(GRID, s[:, :100_000], w[:100_000], h)  # compile
    numba.set_num_threads(T)
    kde_t, rhos = threads_side_by_side(lambda: kde_on_grid(GRID, s, w, h), threads,
                                       args.repeats)
    same_kde = all(np.array_equal(rhos[t], rhos[1]) for t in threads)
    t_kde = kde_t[T][0]

    def naive_kde(s, w):  # type: ignore[no-untyped-def]
        out = np.zeros(GRID.size)
        base = [np.ceil((s[k] - h[k] - GRID.lo[k]) / GRID.spacing[k]).astype(int)
                for k in range(4)]
        for o in np.ndindex(3, 3, 3, 3):  # the 81 support offsets (loop-free over samples)
            wt = w.copy()
            flat = np.zeros(s.shape[1], dtype=np.int64)
            ok = np.ones(s.shape[1], bool)
            for k in range(4):
                i = base[k] + o[k]
                ok &= (i >= 0) & (i < GRID.shape[k])
                d = (GRID.lo[k] + i * GRID.spacing[k] - s[k]) / h[k]
                wt *= np.maximum(0.75 / h[k] * (1 - d * d), 0)
                flat += np.clip(i, 0, GRID.shape[k] - 1) * GRID.strides[k]
            np.add.at(out, flat[ok], wt[ok])
        return out

    Sb = 10**6
    t_naive_kde = med(lambda: naive_kde(s[:, :Sb], w[:Sb]), 1) * S / Sb
    print(f"threads: {T} (numba.get_num_threads()); Segway model: {src}; "
          f"repeats {args.repeats}")
    print(f"{'case':58s} {'median s':>9s} {'target':>7s} {'naive s':>9s} {'speed-up':>8s}")
    print(f"{f'rollout 1e4 traj x 2500 RK4 steps, grid policy (compiled, {T} thr)':58s} "
          f"{t_roll:9.2f} {5.0:7.1f} {t_naive_roll:9.1f} {t_naive_roll / t_roll:8.1f}")
    print(f"{f'KDE 1e7 samples -> 148176 nodes, h = 1.5 dx ({T} thr)':58s} {t_kde:9.2f} "
          f"{2.0:7.1f} {t_naive_kde:9.1f} {t_naive_kde / t_kde:8.1f}")
    print("rollout engines (1e4 x 2500; generic and buffered one run each; compiled/t: "
          "t threads):")
    for eng, (wall, cpu) in roll.items():
        print(f"  {eng:11s} wall {wall:7.2f} s  cpu {cpu:7.2f} s  "
              f"(generic / this: {roll['generic'][0] / wall:5.2f}x wall)")
    print(f"  engines agree bit for bit on 200 trajectories: {same}; the compiled engine at "
          f"{threads} threads on all 1e4: {same_t}")
    print("KDE by threads (1e7 samples; one thread is the serial kernel):")
    for t, (wall, cpu) in kde_t.items():
        print(f"  {t:3d} thr wall {wall:7.2f} s  cpu {cpu:7.2f} s  "
              f"(1 thread / this: {kde_t[1][0] / wall:5.2f}x wall)")
    print(f"  fields agree bit for bit: {same_kde}")
    wall_cpu = [c / w for w, c in [*by_t.values(), *kde_t.values()]]
    print(f"  (cpu / wall of the timed runs: {', '.join(f'{r:.2f}' for r in wall_cpu)}; "
          f"below the thread count where the machine's other jobs hold cores)")


if __name__ == "__main__":
    main()
