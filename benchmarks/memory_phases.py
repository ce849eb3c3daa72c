"""Where ``densafe run`` holds its peak memory: ``python benchmarks/memory_phases.py
[--tracemalloc] [--interval S] -- run segway --out DIR --set ...`` (the CLI's arguments
after ``--``, run in this process).

Each phase of the run (Algorithm 1's iterations and, inside them, the nominal region, the
HJB solve, the density estimate, the trajectory check and the checkpoint; the optimality
report; the result; the verification; the figures; the run folder's files) is wrapped so
that its entry and exit read ``/proc/self/status``. The kernel's high-water mark
(``VmHWM``) can only grow, so the phase (innermost) during which it grew holds that part
of the peak, exactly, whatever the sampling misses; a thread also samples ``VmRSS`` every
``--interval`` seconds (default 0.02) for each phase's maximum. ``--tracemalloc`` adds the
traced (Python and numpy) allocations: what is live at each phase's entry, the phase's own
peak above it, and the 15 largest allocation sites live at the first entry of
``--snapshot-at`` (default the optimality report). tracemalloc's own records inflate the
RSS columns then: read RSS from a run without it.

Printed: the phases in order with RSS at entry and exit, the maximum sampled RSS, the
growth of ``VmHWM`` during the phase, and (``--tracemalloc``) the traced peak; then the
phase that set the final ``VmHWM`` and the peak over the grid's node count.
"""

from __future__ import annotations

import argparse
import functools
import importlib
import threading
import time
import tracemalloc
from typing import Any


def _status() -> dict[str, int]:
    out = {}
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(("VmRSS", "VmHWM", "RssFile", "RssAnon")):
                k, v = line.split(":")
                out[k] = int(v.split()[0]) * 1024
    return out


class Recorder:
    """The phase stack, each phase's record, and the sampling thread."""

    def __init__(self, interval: float, traced: bool, snapshot_at: str = "") -> None:
        self.snapshot_at, self.snapshot = snapshot_at, None
        self.stack: list[str] = []
        self.rows: list[dict[str, Any]] = []
        self.open: list[dict[str, Any]] = []
        self.interval, self.traced = interval, traced
        self.counts: dict[str, int] = {}
        self.nodes = 0
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._sample, daemon=True)

    def _sample(self) -> None:
        while not self.stop.wait(self.interval):
            rss = _status()["VmRSS"]
            for r in list(self.open):
                r["max_rss"] = max(r["max_rss"], rss)

    def enter(self, name: str) -> dict[str, Any]:
        n = self.counts[name] = self.counts.get(name, 0) + 1
        label = f"{name}#{n}" if name in ("iteration", "hjb", "density", "checkpoint",
                                          "trajectory check") else name
        s = _status()
        row: dict[str, Any] = {"phase": "/".join(self.stack + [label]),
                               "depth": len(self.stack), "rss0": s["VmRSS"],
                               "hwm0": s["VmHWM"], "max_rss": s["VmRSS"],
                               "t0": time.perf_counter()}
        if self.traced:
            cur, _ = tracemalloc.get_traced_memory()
            row["traced0"] = cur
            if name == self.snapshot_at and self.snapshot is None:
                self.snapshot = (row["phase"], tracemalloc.take_snapshot())
            tracemalloc.reset_peak()
        self.stack.append(label)
        self.rows.append(row)
        self.open.append(row)
        return row

    def exit(self, row: dict[str, Any]) -> None:
        s = _status()
        row["rss1"], row["hwm1"] = s["VmRSS"], s["VmHWM"]
        row["max_rss"] = max(row["max_rss"], s["VmRSS"])
        row["t"] = time.perf_counter() - row["t0"]
        if self.traced:
            cur, peak = tracemalloc.get_traced_memory()
            peak = max(peak, row.get("child_peak", 0))  # reset_peak() ran in the children
            row["traced1"], row["traced_peak"] = cur, peak
        self.stack.pop()
        self.open.remove(row)
        if self.traced and self.open:
            parent = self.open[-1]
            parent["child_peak"] = max(parent.get("child_peak", 0), row["traced_peak"])

    def wrap(self, owner: Any, attr: str, name: str) -> None:
        fn = getattr(owner, attr)

        @functools.wraps(fn)
        def wrapped(*a: Any, **k: Any) -> Any:
            if name == "synthesis":
                self.nodes = int(a[0].grid.size)
            row = self.enter(name)
            try:
                return fn(*a, **k)
            finally:
                self.exit(row)

        setattr(owner, attr, wrapped)


PHASES = [
    ("densafe.app", "_synthesize", "synthesis"),
    ("densafe.synthesis", "_iteration", "iteration"),
    ("densafe.synthesis", "_nominal_region", "nominal region"),
    ("densafe.engine:SerialEngine", "solve", "hjb"),
    ("densafe.engine:SerialEngine", "_density", "density"),
    ("densafe.engine:SerialEngine", "adjoint", "adjoint"),
    ("densafe.synthesis", "_safety_check", "trajectory check"),
    ("densafe.synthesis", "_write_checkpoint", "checkpoint"),
    ("densafe.synthesis", "optimality_report", "optimality report"),
    ("densafe.synthesis", "_result", "result"),
    ("densafe.app", "verify_scenario", "verification"),
    ("densafe.app", "write_figures", "figures"),
    ("densafe.app", "_write_set", "files"),
]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--tracemalloc", action="store_true")
    ap.add_argument("--interval", type=float, default=0.02)
    ap.add_argument("--snapshot-at", default="optimality report",
                    help="with --tracemalloc: the phase at whose first entry the largest "
                         "live allocations are listed (default 'optimality report')")
    ap.add_argument("cli", nargs=argparse.REMAINDER)
    a = ap.parse_args()
    argv = a.cli[1:] if a.cli[:1] == ["--"] else a.cli
    rec = Recorder(a.interval, a.tracemalloc, a.snapshot_at)
    for mod, attr, name in PHASES:
        modname, _, cls = mod.partition(":")
        owner: Any = importlib.import_module(modname)
        if cls:
            owner = getattr(owner, cls)
        rec.wrap(owner, attr, name)
    from densafe.cli import main as cli_main

    start = _status()
    if a.tracemalloc:
        tracemalloc.start(1)
    rec.thread.start()
    t = time.perf_counter()
    code = cli_main(argv)
    wall = time.perf_counter() - t
    rec.stop.set()
    end = _status()
    mb = 1 / 2**20
    print(f"\nexit {code}, wall {wall:.1f} s; RSS at start {start['VmRSS'] * mb:.0f} MB "
          f"(file-backed {start['RssFile'] * mb:.0f}), final VmHWM {end['VmHWM'] * mb:.0f} MB")
    print(f"{'phase':58s} {'s':>7s} {'RSS in':>7s} {'RSS out':>7s} {'max':>7s} {'HWM +':>7s}"
          + (f" {'traced in':>9s} {'traced pk':>9s}" if a.tracemalloc else "") + "  (MB)")
    for r in rec.rows:
        grew = r["hwm1"] - r["hwm0"]
        line = (f"{'  ' * r['depth'] + r['phase'].rsplit('/', 1)[-1]:58s} {r['t']:7.1f} "
                f"{r['rss0'] * mb:7.0f} {r['rss1'] * mb:7.0f} {r['max_rss'] * mb:7.0f} "
                f"{grew * mb:7.0f}")
        if a.tracemalloc:
            line += f" {r['traced0'] * mb:9.0f} {(r['traced_peak'] - r['traced0']) * mb:9.0f}"
        print(line)
    owner_row = None
    for r in rec.rows:  # the innermost phase during which VmHWM reached its final value
        if r["hwm0"] < end["VmHWM"] <= r["hwm1"]:
            owner_row = r
    print(f"\nfinal VmHWM {end['VmHWM'] * mb:.0f} MB set in: "
          f"{owner_row['phase'] if owner_row else 'outside every phase'}")
    if rec.nodes:
        print(f"{rec.nodes:,d} nodes: peak {end['VmHWM'] / rec.nodes:.0f} B/node, "
              f"{(end['VmHWM'] - start['VmRSS']) / rec.nodes:.0f} B/node above the start")
    if rec.snapshot is not None:
        phase, snap = rec.snapshot
        print(f"\nlive traced allocations at the entry of {phase} (the 15 largest sites):")
        for st in snap.statistics("lineno")[:15]:
            print(f"  {st.size * mb:8.1f} MB  {st.count:6d}  {st.traceback}")


if __name__ == "__main__":
    main()
