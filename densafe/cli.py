"""``densafe``: the command line. Thin: it parses, calls the app layer, prints.

Exit codes
----------
0
    Converged, and the verification found no unsafe ``u*`` run (``densafe verify``: no
    unsafe ``u*`` run; ``densafe export``: the files are written).
1
    Not converged, or the verification found an unsafe ``u*`` run.
2
    Bad input or an expected fault, said in one line on stderr that names the file or the
    argument (no traceback; ``--debug`` adds it): invalid scenario or option, an unusable
    ``--out``, a corrupt or foreign result or checkpoint, a folder whose files do not belong
    to one run, a folder locked by another run, a size that does not fit in memory or time,
    a full disk (naming the file; the earlier run in the folder stays intact), a system file
    ``verify`` was not told to import or whose sha256 is not the run's, and a bug in a
    system file: any exception raised by its code (``SystemExit``, ``sys.exit(0)`` and a
    ``KeyboardInterrupt`` raised by the code included), said as "bug in FILE line N:
    FUNCTION raised ...".
3
    A bug in densafe itself (not in the input): the traceback, and a request to report it.
    Expected faults are :class:`densafe.errors.DensafeError` (or an ``OSError`` or
    ``MemoryError``); anything else is densafe's bug.
130
    Interrupted (Ctrl-C or SIGTERM); the message says where the checkpoint is. The run stops
    at the next safe point (between iterations, chunks of rollouts or of the verification,
    policy-iteration steps): a single long compiled kernel is not cut short.
"""

from __future__ import annotations

import argparse
import sys
import traceback
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import NoReturn

from densafe._version import __version__
from densafe.errors import EXIT_BAD_INPUT, EXIT_BUG, EXIT_INTERRUPTED, DensafeError, InvalidInput
from densafe.signals import interrupts_as_flag

#: The commands that run numba kernels (a first run compiles them).
COMPILING_COMMANDS = frozenset({"run", "segway", "toy", "verify"})


class _Parser(argparse.ArgumentParser):
    """argparse with its errors as one line (naming the argument) and exit code 2."""

    def error(self, message: str) -> NoReturn:
        self.exit(EXIT_BAD_INPUT, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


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


EXIT_CODES_HELP = """exit codes:
  0    converged and verified safe (verify: no unsafe u* run; export, init: files written)
  1    not converged, or the verification found an unsafe u* run
  2    bad input or an expected fault, one line on stderr naming the file or argument
  3    a bug in densafe itself: its traceback, and a request to report it
  130  interrupted (Ctrl-C or SIGTERM); the message says where the checkpoint is

progress bars go to stderr, and only when it is a terminal: --progress forces them,
--quiet (or TQDM_DISABLE=1 in the environment) turns them off."""


def _add_progress_flags(parser: argparse.ArgumentParser) -> None:
    g = parser.add_mutually_exclusive_group()
    g.add_argument("--quiet", action="store_true",
                   help="no progress bars and no compile notice (TQDM_DISABLE=1 also "
                        "turns the bars off)")
    g.add_argument("--progress", action="store_true",
                   help="progress bars even when stderr is not a terminal (default: only "
                        "on a terminal)")


def _add_report_flags(parser: argparse.ArgumentParser) -> None:
    from densafe.plots import FIGURE_FORMATS

    parser.add_argument("--format", choices=FIGURE_FORMATS, default="png",
                        help="the figures' file format (default png; report.html embeds "
                             "them either way)")
    parser.add_argument("--json", action="store_true",
                        help="print the run's summary as one JSON document on stdout (the "
                             "usual lines go to stderr)")


def _progress(args: argparse.Namespace) -> bool:
    """Bars: --progress forces them, --quiet stops them, else only on a terminal's stderr."""
    if getattr(args, "progress", False):
        return True
    if getattr(args, "quiet", False):
        return False
    return sys.stderr.isatty()


def _kernels_compiled() -> bool:
    """Whether numba's cache holds any of densafe's grid and HJB kernels (``cache=True``):
    False on a first run, which compiles them. True when it cannot tell."""
    try:
        import importlib

        from numba.core.registry import CPUDispatcher

        for name in ("densafe.grid", "densafe.policy", "densafe.hjb.operator",
                     "densafe.hjb.compact", "densafe.hjb.improve", "densafe.hjb.linsolve"):
            for obj in vars(importlib.import_module(name)).values():
                cache = getattr(obj, "_cache", None) if isinstance(obj, CPUDispatcher) else None
                index = getattr(getattr(cache, "_cache_file", None), "_index_path", None)
                if index is not None and Path(index).is_file():
                    return True
        return False
    except Exception:  # a numba without these internals: no notice
        return True


def _compile_notice(args: argparse.Namespace) -> None:
    if not getattr(args, "quiet", False) and not _kernels_compiled():
        print(f"densafe {args.command}: compiling kernels (first run, about 20 s; numba "
              "caches them for the next runs)", file=sys.stderr, flush=True)


#: What ``densafe bench`` says: the benchmarks left the package for ``benchmarks/``.
BENCH_MOVED = ("densafe bench: the benchmarks are not part of the package any more; run "
               "`make bench` or `python benchmarks/hjb.py [--repeat N] [--direct-limit S]` "
               "from a source checkout")


def _cmd_bench(args: argparse.Namespace) -> int:
    print(BENCH_MOVED, file=sys.stderr)
    return EXIT_BAD_INPUT


def _cmd_toy(args: argparse.Namespace) -> int:
    from densafe.toy import run_toy

    res = run_toy(
        args.out, samples=args.samples, seed=args.seed, grid_n=args.grid,
        bandwidth=args.bandwidth, progress=_progress(args),
    )
    print(res.summary())
    return 0


def _shadow_note(spec: str) -> None:
    """Say which was read when a shipped scenario's name is also a file here."""
    from densafe.scenario import list_scenarios, scenario_path

    if spec in list_scenarios() and Path(spec).exists():
        print(f"note: `{spec}` is the shipped scenario ({scenario_path(spec)}); the file "
              f"./{spec} here is not read (give `./{spec}` to read it)")


def _json_summary(args: argparse.Namespace, out: Path, call: Callable[[], int]) -> int:
    """With ``--json``: the command's own lines go to stderr, and one JSON document, the
    run's summary (:func:`densafe.report.summary`), to stdout."""
    if not getattr(args, "json", False):
        return call()
    import contextlib
    import json

    from densafe.report import summary

    with contextlib.redirect_stdout(sys.stderr):
        code = call()
    rp = out / "report.json"
    report = json.loads(rp.read_text()) if rp.is_file() else {
        "verification": json.loads((out / "verify.json").read_text())}
    doc = summary(report, out) | {"exit_code": code}
    print(json.dumps(doc, indent=1, allow_nan=False))
    return code


def _cmd_run(args: argparse.Namespace) -> int:
    from densafe.app import run

    _shadow_note(str(args.scenario))
    out = args.out if args.out is not None else Path("out") / Path(str(args.scenario)).stem
    sets = list(args.set or ())
    if args.seed is not None:
        sets.append(f"synthesis.seed={args.seed}")
    return _json_summary(args, out, lambda: run(
        args.scenario, out, overrides=sets, resume=args.resume, progress=_progress(args),
        backend=args.backend, figure_format=args.format))


def _cmd_segway(args: argparse.Namespace) -> int:
    from densafe.app import run

    return run(args.config if args.config is not None else "segway", args.out,
               overrides=args.set or (), resume=args.resume, progress=_progress(args),
               figure_format=args.format)


def _cmd_list(args: argparse.Namespace) -> int:
    from densafe.scenario import list_scenarios, load_scenario

    for name in list_scenarios():
        sc = load_scenario(name)
        g = sc.grid()
        print(f"{name:10s} system {sc.name}, {g.ndim} states, grid {'x'.join(map(str, g.shape))}"
              f" ({g.size} nodes), density {sc.synthesis.density}")
    return 0


def _cmd_export(args: argparse.Namespace) -> int:
    from densafe.export import export_policy

    if args.precision is not None and args.format != "c":
        raise InvalidInput("--precision applies to --format c only (JSON holds the doubles)")
    res = export_policy(args.dir, args.out, fmt=args.format,
                        precision=args.precision or "double", outside=args.outside)
    print(res.summary())
    return 0


def _cmd_init(args: argparse.Namespace) -> int:
    from densafe.template import write_template

    py, toml = write_template(args.name, args.dir, overwrite=args.force)
    print(f"wrote {py} and {toml}: run it with `densafe run {toml}`")
    return 0


def _cmd_verify(args: argparse.Namespace) -> int:
    from densafe.app import run_verify

    return _json_summary(args, args.dir, lambda: run_verify(
        args.dir, samples=args.samples, seed=args.seed, progress=_progress(args),
        system_file=args.system_file, trust_system_file=args.trust_system_file,
        margin=args.margin, robust_samples=args.robust_samples))


def _debug_flag(p: argparse.ArgumentParser) -> None:
    p.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                   help="on an error, print the traceback after the one-line message")


def _add_bench(sub: argparse._SubParsersAction[_Parser]) -> None:
    """``densafe bench``: moved to ``benchmarks/`` (one line, exit 2)."""
    b = sub.add_parser("bench", help="moved: `make bench` or `python benchmarks/hjb.py` "
                       "(exits 2)", description=BENCH_MOVED)
    b.add_argument("rest", nargs=argparse.REMAINDER,
                   help="ignored (the old `hjb --repeat N --direct-limit S`)")
    for old in ("--repeat", "--direct-limit"):  # the old options: the same line, exit 2
        b.add_argument(old, default=None, help=argparse.SUPPRESS)
    _debug_flag(b)
    b.set_defaults(func=_cmd_bench)


def _add_toy(sub: argparse._SubParsersAction[_Parser]) -> None:
    """``densafe toy``: Fig. 3 (:func:`densafe.toy.run_toy`)."""
    t = sub.add_parser("toy", help="Fig. 3: KDE vs characteristics vs adjoint on the toy system")
    t.add_argument("--out", type=Path, default=Path("out/toy"),
                   help="folder for the figure and the numbers (default out/toy)")
    t.add_argument("--samples", type=_positive_int, default=None,
                   help="KDE trajectories (default: the library's)")
    t.add_argument("--seed", type=int, default=0, help="seed of the KDE rollouts (default 0)")
    t.add_argument("--grid", type=_positive_int, default=None, help="nodes per axis (161)")
    t.add_argument("--bandwidth", type=_positive_float, default=None,
                   help="KDE bandwidth in state units (default: the library's)")
    _add_progress_flags(t)
    _debug_flag(t)
    t.set_defaults(func=_cmd_toy)


def _add_run(sub: argparse._SubParsersAction[_Parser]) -> None:
    """``densafe run``: Algorithm 1, verification, files and figures (:func:`densafe.app.run`)."""
    r = sub.add_parser("run", help="Algorithm 1 on a scenario, then verification and figures")
    r.add_argument("scenario", help="a shipped scenario (see `densafe list`) or a TOML file")
    r.add_argument("--out", type=Path, default=None, help="run folder (default out/NAME)")
    r.add_argument("--set", action="append", metavar="SECTION.KEY=VALUE",
                   help="override one key, e.g. --set grid.shape=[21,15,12] (repeatable)")
    r.add_argument("--resume", action="store_true", help="continue from the checkpoint in --out")
    r.add_argument("--seed", type=_nonneg_int, default=None,
                   help="seed of the synthesis (sets synthesis.seed)")
    _add_progress_flags(r)
    _add_report_flags(r)
    r.add_argument("--backend", choices=["serial", "petsc"], default="serial",
                   help="petsc: Algorithm 1 on PETSc/MPI, under `mpiexec -n K` "
                        "(`make test-mpi` installs it)")
    _debug_flag(r)
    r.set_defaults(func=_cmd_run)


def _add_segway(sub: argparse._SubParsersAction[_Parser]) -> None:
    """``densafe segway``: ``densafe run segway`` with its own defaults."""
    from densafe.plots import FIGURE_FORMATS

    s = sub.add_parser("segway", help="the Segway of Sec. V: `densafe run segway`")
    s.add_argument("--config", type=Path, default=None, help="scenario TOML (default: shipped)")
    s.add_argument("--out", type=Path, default=Path("out/segway"),
                   help="run folder (default out/segway)")
    s.add_argument("--set", action="append", metavar="SECTION.KEY=VALUE",
                   help="override one key of the scenario (repeatable), as for `run`")
    s.add_argument("--resume", action="store_true",
                   help="continue from the checkpoint in --out")
    _add_progress_flags(s)
    s.add_argument("--format", choices=FIGURE_FORMATS, default="png",
                   help="the figures' file format (default png)")
    _debug_flag(s)
    s.set_defaults(func=_cmd_segway)


def _add_list(sub: argparse._SubParsersAction[_Parser]) -> None:
    """``densafe list``: the shipped scenarios."""
    ls = sub.add_parser("list", help="the shipped scenarios")
    _debug_flag(ls)
    ls.set_defaults(func=_cmd_list)


def _add_export(sub: argparse._SubParsersAction[_Parser]) -> None:
    """``densafe export``: the policy as C99 or JSON (:func:`densafe.export.export_policy`)."""
    from densafe.export import FORMATS, PRECISIONS
    from densafe.policy import OUTSIDE_MODES

    e = sub.add_parser(
        "export", help="write a saved policy as C99 source (NAME.h + NAME.c) or JSON",
        description="Write the policy table of a run (or a result.npz) as a C99 header and "
                    "source with int densafe_policy(const double x[n], double u[m]), or as "
                    "JSON, with GridPolicy's interpolation, clamping and wrap (docs/export.md).")
    e.add_argument("dir", type=Path, metavar="DIR",
                   help="a run folder of `densafe run`, or a result.npz")
    e.add_argument("--format", choices=FORMATS, default="c",
                   help="c: NAME.h + NAME.c (default); json: one document")
    e.add_argument("--out", type=Path, default=None, metavar="FILE",
                   help="c: NAME.c, NAME.h beside it (default DIR/policy.c); "
                        "json: the file (default DIR/policy.json)")
    e.add_argument("--precision", choices=PRECISIONS, default=None,
                   help="the C table's type (default double; the arithmetic is double)")
    e.add_argument("--outside", choices=OUTSIDE_MODES, default="clamp",
                   help="a state outside the grid's box: the nearest box value (default), "
                        "NaN, or (C) NaN with the return code DENSAFE_OUTSIDE")
    _debug_flag(e)
    e.set_defaults(func=_cmd_export)


def _add_init(sub: argparse._SubParsersAction[_Parser]) -> None:
    """``densafe init``: a system and scenario to start from (:mod:`densafe.template`)."""
    i = sub.add_parser("init", help="write NAME.py and NAME.toml: a commented system and "
                       "scenario to start from",
                       description="Write a commented system file NAME.py (a planar robot "
                       "round a disc) and the scenario NAME.toml that runs it "
                       "(docs/tutorial.md).")
    i.add_argument("name", metavar="NAME", help="the system's name (a Python identifier)")
    i.add_argument("--dir", type=Path, default=Path("."),
                   help="the folder to write into (default: the current one)")
    i.add_argument("--force", action="store_true", help="replace existing files")
    _debug_flag(i)
    i.set_defaults(func=_cmd_init)


def _add_verify(sub: argparse._SubParsersAction[_Parser]) -> None:
    """``densafe verify``: the Monte Carlo check of a run (:func:`densafe.app.run_verify`)."""
    v = sub.add_parser(
        "verify",
        help="Monte Carlo safety check of a run folder (any system)",
        description="Monte Carlo safety check of a run folder. Before importing or simulating "
                    "anything it checks the folder's manifest (run.json), the result's "
                    "fingerprint against scenario.json, and the sha256 of the system's source "
                    "against the one the run recorded. A run of a user's system file is "
                    "verified only with --system-file (your copy) or --trust-system-file: "
                    "verify never imports Python that came with a folder on its own.")
    v.add_argument("dir", type=Path, metavar="DIR", help="a run folder of `densafe run`")
    v.add_argument("--system-file", type=Path, default=None, metavar="PATH",
                   help="your own copy of the run's system file, imported instead of the one "
                        "scenario.json names (its sha256 must be the run's)")
    v.add_argument("--trust-system-file", action="store_true",
                   help="import the system file scenario.json names (after checking its "
                        "sha256 against the run's)")
    v.add_argument("--samples", type=_positive_int, default=None,
                   help="runs per controller (default: the scenario's verify.samples)")
    v.add_argument("--seed", type=_nonneg_int, default=None,
                   help="seed of the initial states (default: the scenario's verify.seed)")
    _add_progress_flags(v)
    v.add_argument("--json", action="store_true",
                   help="print the run's summary as one JSON document on stdout (the "
                        "usual lines go to stderr)")
    _debug_flag(v)
    v.add_argument("--margin", default=None, metavar="delay|noise|PARAM",
                   help="bisect the largest input delay (s), sensor noise (fraction of the "
                        "grid box) or +-fraction of a [system.params] key at which u*, u0 "
                        "and the CBF-QP stay at 0 unsafe runs")
    v.add_argument("--robust-samples", type=_positive_int, default=None,
                   help="runs per robustness entry and margin step (default: "
                        "verify.robustness.samples, else the nominal runs up to 1000)")
    v.set_defaults(func=_cmd_verify)


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(
        prog="densafe", epilog=EXIT_CODES_HELP,
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Safe controllers from density functions (Chen, Singletary, Ames).",
    )
    p.add_argument("--debug", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--version", action="version", version=f"densafe {__version__}",
                   help="print the version and exit")
    sub = p.add_subparsers(dest="command", required=True)
    _add_bench(sub)
    _add_toy(sub)
    _add_run(sub)
    _add_segway(sub)
    _add_list(sub)
    _add_export(sub)
    _add_init(sub)
    _add_verify(sub)
    for cmd in sub.choices.values():  # the exit codes under every `--help`
        cmd.epilog, cmd.formatter_class = EXIT_CODES_HELP, argparse.RawDescriptionHelpFormatter
    return p


#: The expected faults: each is one line on stderr and exit code 2. Any other exception is
#: a bug in densafe (its traceback, a request to report it, exit code 3).
EXPECTED_FAULTS: tuple[type[BaseException], ...] = (DensafeError, OSError, MemoryError)


def _one_line(err: BaseException) -> str:
    msg = str(err) if not isinstance(err, KeyError) else f"missing key {err}"
    if isinstance(err, OSError):
        text = err.strerror or msg
        if err.filename is not None and str(err.filename) not in text:
            text = f"{err.filename}: {text}"
        msg = text
    msg = msg.strip() or type(err).__name__
    first = msg.splitlines()[0]
    if isinstance(err, MemoryError) and "memory" not in first.lower():
        first = f"out of memory: {first}"
    return first


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``densafe`` with ``argv``; returns the exit code (module docstring).

    Ctrl-C and SIGTERM only set a flag while a command runs (:mod:`densafe.signals`); the
    long loops stop at their next safe point with exit code 130.
    """
    from densafe.systems import UserCodeError

    try:
        args = build_parser().parse_args(argv)
    except SystemExit as exc:  # --help (0) or a bad argument (2, one line already printed)
        return exc.code if isinstance(exc.code, int) else EXIT_BAD_INPUT
    try:
        with interrupts_as_flag():
            if args.command in COMPILING_COMMANDS:
                _compile_notice(args)
            return int(args.func(args))
    except KeyboardInterrupt as err:
        detail = str(err) if str(err) and not str(err).startswith("signal") else "interrupted"
        print(f"densafe {args.command}: {detail}", file=sys.stderr)
        _traceback(args, err)
        return EXIT_INTERRUPTED
    except (UserCodeError, DensafeError, OSError, MemoryError) as err:
        print(f"densafe {args.command}: error: {_one_line(err)}", file=sys.stderr)
        _traceback(args, err)
        return EXIT_BAD_INPUT
    except Exception as err:  # a bug in densafe: never "bad input"
        traceback.print_exception(err, file=sys.stderr)
        print(f"densafe {args.command}: internal error: {type(err).__name__}: "
              f"{_one_line(err)}\nThis is a bug in densafe {__version__}; please report it "
              "with the traceback above and the command that gave it.", file=sys.stderr)
        return EXIT_BUG


def _traceback(args: argparse.Namespace, err: BaseException) -> None:
    if getattr(args, "debug", False):
        traceback.print_exception(err, file=sys.stderr)


if __name__ == "__main__":
    raise SystemExit(main())
