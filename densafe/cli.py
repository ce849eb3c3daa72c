"""``densafe``: the command line. Thin: it parses, calls the app layer, prints.

Exit codes: 0 converged and verified safe; 1 not converged, or some ``u*`` run unsafe;
2 bad input (one line on stderr, no traceback); 130 interrupted.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path


def _positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from err
    if v <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {v}")
    return v


def _nonneg_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from err
    if v < 0:
        raise argparse.ArgumentTypeError(f"expected a non-negative integer, got {v}")
    return v


def _positive_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from err
    if not v > 0:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {v}")
    return v


def _cmd_bench(args: argparse.Namespace) -> int:
    from densafe.bench import bench_hjb, format_table

    if args.what != "hjb":
        raise SystemExit(f"densafe bench: unknown benchmark {args.what!r} (choose: hjb)")
    print("densafe bench hjb: the Segway grid of Sec. V, one process, medians of repeats")
    rows, info = bench_hjb(repeat=args.repeat, direct_limit=args.direct_limit)
    print(f"grid {info['grid']} ({info['nodes']} nodes), kappa = {info['kappa']}")
    print(format_table(rows, baseline="(b) SciPy bicgstab + Jacobi"))
    print(f"(a) is {info['a_over_b']:.2f}x faster than (b); "
          f"cold policy iteration (d) takes {info['d_cold_over_b']:.2f}x one (b) solve")
    print("paper (Sec. IV): direct 218 s, iterative 12.6 s (to 1e-5), same node count")
    return 0


def _cmd_toy(args: argparse.Namespace) -> int:
    from densafe.app import run_toy

    res = run_toy(
        args.out, samples=args.samples, seed=args.seed, grid_n=args.grid,
        bandwidth=args.bandwidth, progress=not args.quiet,
    )
    print(res.summary())
    return 0


def _cmd_run(args: argparse.Namespace) -> int:
    from densafe.app import run

    out = args.out if args.out is not None else Path("out") / Path(str(args.scenario)).stem
    return run(args.scenario, out, overrides=args.set or (), resume=args.resume,
               progress=not args.quiet)


def _cmd_segway(args: argparse.Namespace) -> int:
    from densafe.app import run

    return run(args.config if args.config is not None else "segway", args.out,
               overrides=args.set or (), resume=args.resume, progress=not args.quiet)


def _cmd_list(args: argparse.Namespace) -> int:
    from densafe.scenario import list_scenarios, load_scenario

    for name in list_scenarios():
        sc = load_scenario(name)
        g = sc.grid()
        print(f"{name:10s} system {sc.name}, {g.ndim} states, grid {'x'.join(map(str, g.shape))}"
              f" ({g.size} nodes), density {sc.synthesis.density}")
    return 0


def _cmd_verify(args: argparse.Namespace) -> int:
    from densafe.app import run_verify

    return run_verify(args.dir, samples=args.samples, seed=args.seed, progress=not args.quiet)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="densafe",
        description="Safe controllers from density functions (Chen, Singletary, Ames).",
    )
    sub = p.add_subparsers(dest="command", required=True)

    b = sub.add_parser("bench", help="benchmarks (hjb: the Segway policy evaluation)")
    b.add_argument("what", choices=["hjb"])
    b.add_argument("--repeat", type=_positive_int, default=3, help="runs per case (median)")
    b.add_argument("--direct-limit", type=_positive_float, default=60.0,
                   help="seconds allowed to SciPy's spsolve before it is stopped")
    b.set_defaults(func=_cmd_bench)

    t = sub.add_parser("toy", help="Fig. 3: KDE vs characteristics vs adjoint on the toy system")
    t.add_argument("--out", type=Path, default=Path("out/toy"))
    t.add_argument("--samples", type=_positive_int, default=None,
                   help="KDE trajectories (default: the library's)")
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--grid", type=_positive_int, default=None, help="nodes per axis (161)")
    t.add_argument("--bandwidth", type=_positive_float, default=None)
    t.add_argument("--quiet", action="store_true", help="no progress bars")
    t.set_defaults(func=_cmd_toy)

    r = sub.add_parser("run", help="Algorithm 1 on a scenario, then verification and figures")
    r.add_argument("scenario", help="a shipped scenario (see `densafe list`) or a TOML file")
    r.add_argument("--out", type=Path, default=None, help="run folder (default out/NAME)")
    r.add_argument("--set", action="append", metavar="SECTION.KEY=VALUE",
                   help="override one key, e.g. --set grid.shape=[21,15,12] (repeatable)")
    r.add_argument("--resume", action="store_true", help="continue from the checkpoint in --out")
    r.add_argument("--quiet", action="store_true", help="no progress bars")
    r.set_defaults(func=_cmd_run)

    s = sub.add_parser("segway", help="the Segway of Sec. V: `densafe run segway`")
    s.add_argument("--config", type=Path, default=None, help="scenario TOML (default: shipped)")
    s.add_argument("--out", type=Path, default=Path("out/segway"))
    s.add_argument("--set", action="append", metavar="SECTION.KEY=VALUE")
    s.add_argument("--resume", action="store_true")
    s.add_argument("--quiet", action="store_true")
    s.set_defaults(func=_cmd_segway)

    ls = sub.add_parser("list", help="the shipped scenarios")
    ls.set_defaults(func=_cmd_list)

    v = sub.add_parser("verify", help="Monte Carlo safety check of a run folder (any system)")
    v.add_argument("dir", type=Path)
    v.add_argument("--samples", type=_positive_int, default=None,
                   help="runs per controller (default: the scenario's verify.samples)")
    v.add_argument("--seed", type=_nonneg_int, default=None)
    v.add_argument("--quiet", action="store_true")
    v.set_defaults(func=_cmd_verify)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args))
    except (ValueError, TypeError, OSError, MemoryError) as err:
        msg = str(err) or type(err).__name__
        if isinstance(err, OSError) and err.filename is not None and str(err.filename) not in msg:
            msg = f"{err.filename}: {msg}"
        print(f"densafe {args.command}: error: {msg.splitlines()[0] if msg else msg}",
              file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"densafe {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
