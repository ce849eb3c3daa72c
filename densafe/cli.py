"""``densafe``: the command line. Thin: it parses, calls the library, prints, writes files."""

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
    from densafe.systems.toy import run_toy

    extra = {} if args.samples is None else {"samples": args.samples}
    res = run_toy(
        args.out, seed=args.seed, grid_n=args.grid, bandwidth=args.bandwidth,
        progress=not args.quiet, **extra,
    )
    print(res.summary())
    return 0


def _cmd_segway(args: argparse.Namespace) -> int:
    from densafe.app import run_segway

    return run_segway(
        config=args.config, out=args.out, density=args.density, seed=args.seed,
        resume=args.resume, progress=not args.quiet,
    )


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
    t.add_argument("--grid", type=_positive_int, default=161, help="nodes per axis")
    t.add_argument("--bandwidth", type=_positive_float, default=None)
    t.add_argument("--quiet", action="store_true", help="no progress bars")
    t.set_defaults(func=_cmd_toy)

    s = sub.add_parser("segway", help="Algorithm 1 on the Segway of Sec. V (the main job)")
    s.add_argument("--config", type=Path, default=None, help="scenario TOML (default: shipped)")
    s.add_argument("--out", type=Path, default=Path("out/segway"))
    s.add_argument("--density", choices=["kde", "adjoint"], default=None)
    s.add_argument("--seed", type=int, default=None)
    s.add_argument("--resume", type=Path, default=None, help="continue from a checkpoint dir")
    s.add_argument("--quiet", action="store_true")
    s.set_defaults(func=_cmd_segway)

    v = sub.add_parser("verify", help="Monte Carlo safety check of a synthesized controller")
    v.add_argument("dir", type=Path)
    v.add_argument("--samples", type=_positive_int, default=10_000)
    v.add_argument("--seed", type=int, default=1)
    v.add_argument("--quiet", action="store_true")
    v.set_defaults(func=_cmd_verify)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args))
    except (ValueError, FileNotFoundError) as err:
        print(f"densafe {args.command}: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"densafe {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
