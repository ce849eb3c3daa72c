"""Scaling of the primal: cold ``solve_hjb`` on Segway grids from 148k to ~10^7 nodes.

``python benchmarks/scaling.py`` prints one row per grid: nodes, seconds per phase
(assembly, linear, improvement, total), policy iterations, Krylov iterations (sum and
last solve), and peak memory in bytes per node. Each grid runs in a fresh child process,
so its peak RSS is its own:

- ``B/node`` is the child's peak RSS (``VmHWM``) over the solve, divided by the nodes;
- ``+B/node`` is that peak minus the RSS just before ``solve_hjb`` (interpreter,
  libraries, compiled kernels, the danger mask), divided by the nodes;
- ``priv B/node`` is that peak minus the file-backed resident pages (``RssFile`` after the
  solve: the shared libraries' code, numba's LLVM above all, shared with other processes
  and not allocated by the solve), divided by the nodes: the process's private memory;
- ``lin B/node`` is the tracemalloc peak of one policy evaluation alone (stencil
  assembly, ILU(0) set-up, Krylov vectors) on the final policy's drift: the linear
  solver's own tables.

Setup (issue 10): the Segway scenario's bounds and cost, sigma = 1e4 on its danger set,
default :class:`densafe.hjb.HJBSettings`.

Options: ``--sizes 49x14x18x12,97x28x35x24`` picks the grids; ``--big`` adds a grid of
about 10^7 nodes (``--big-shape`` to change it); ``--json FILE`` also writes the rows.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

DEFAULT_SIZES = ("49x14x18x12", "97x14x35x12", "97x28x35x24")
BIG_SIZE = "145x42x52x36"


def _shape(text: str) -> tuple[int, ...]:
    try:
        shape = tuple(int(s) for s in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"grid shape {text!r}: expected e.g. 49x14x18x12") from None
    if len(shape) != 4 or min(shape) < 3:
        raise argparse.ArgumentTypeError(f"grid shape {text!r}: 4 axes of >= 3 nodes")
    return shape


def _child(shape: tuple[int, ...]) -> int:
    from densafe.bench import scaling_case

    print(json.dumps(scaling_case(shape)), flush=True)
    return 0


def _run_child(shape: tuple[int, ...], timeout: float) -> dict[str, object]:
    text = "x".join(map(str, shape))
    proc = subprocess.run(
        [sys.executable, str(Path(__file__).resolve()), "--child", text],
        capture_output=True, text=True, timeout=timeout, check=False,
    )
    if proc.returncode != 0:
        tail = "\n".join(proc.stderr.strip().splitlines()[-5:])
        return {"grid": text, "error": f"child exited with {proc.returncode}: {tail}"}
    return dict(json.loads(proc.stdout.strip().splitlines()[-1]))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", type=lambda s: [_shape(t) for t in s.split(",")],
                    default=[_shape(s) for s in DEFAULT_SIZES],
                    help="comma-separated grid shapes (default: %(default)s)")
    ap.add_argument("--big", action="store_true", help=f"add the ~10^7-node grid {BIG_SIZE}")
    ap.add_argument("--big-shape", type=_shape, default=_shape(BIG_SIZE))
    ap.add_argument("--timeout", type=float, default=3600.0, help="seconds per grid")
    ap.add_argument("--json", type=Path, default=None, help="also write the rows here")
    ap.add_argument("--child", type=_shape, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child is not None:
        return _child(args.child)
    from densafe.bench import format_scaling

    sizes = list(args.sizes) + ([args.big_shape] if args.big else [])
    rows = []
    for shape in sizes:
        row = _run_child(shape, args.timeout)
        rows.append(row)
        print(format_scaling([row], header=len(rows) == 1), flush=True)
    if len(rows) > 1 and all("error" not in r for r in rows):
        t0 = float(rows[0]["total_s"])  # type: ignore[arg-type]
        n0 = int(rows[0]["nodes"])  # type: ignore[call-overload]
        for r in rows[1:]:
            print(f"{r['grid']}: {int(r['nodes']) / n0:.1f}x the nodes of {rows[0]['grid']}, "  # type: ignore[call-overload]
                  f"{float(r['total_s']) / t0:.1f}x its time")  # type: ignore[arg-type]
    if args.json is not None:
        args.json.write_text(json.dumps(rows, indent=1))
    return 0 if all("error" not in r for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
