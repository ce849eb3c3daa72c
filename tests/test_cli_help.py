"""The command line's help, progress bars and compile notice: every argument has a help
text, every ``--help`` lists the exit codes, bars only on a terminal unless ``--progress``,
and the "compiling kernels" notice exactly when numba's cache is empty."""

from __future__ import annotations

import argparse
import os
import subprocess
import sys

import pytest

from densafe import cli
from densafe.cli import build_parser, main


def _subparsers(p: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    (sub,) = [a for a in p._actions if isinstance(a, argparse._SubParsersAction)]
    return dict(sub.choices)


def test_every_argument_has_a_help_text():
    p = build_parser()
    missing = []
    for name, parser in {"densafe": p, **_subparsers(p)}.items():
        for a in parser._actions:
            if isinstance(a, argparse._SubParsersAction | argparse._HelpAction):
                continue
            if not (a.help and a.help.strip()):
                missing.append(f"{name} {'/'.join(a.option_strings) or a.dest}")
    assert not missing, missing


@pytest.mark.parametrize("cmd", [[], ["run"], ["verify"], ["export"], ["toy"], ["segway"],
                                 ["bench"], ["list"], ["init"]])
def test_help_lists_the_exit_codes(cmd, capsys):
    assert main([*cmd, "--help"]) == 0
    out = capsys.readouterr().out
    for code in ("  0 ", "  1 ", "  2 ", "  130 "):
        assert code in out, (cmd, code)
    assert "TQDM_DISABLE" in out and "--progress" in out


@pytest.mark.parametrize("tty", [True, False])
def test_bars_only_on_a_terminal_unless_progress(tty, monkeypatch):
    monkeypatch.setattr(sys.stderr, "isatty", lambda: tty)
    p = build_parser()
    assert cli._progress(p.parse_args(["verify", "d"])) is tty
    assert cli._progress(p.parse_args(["verify", "d", "--progress"])) is True
    assert cli._progress(p.parse_args(["run", "dubins", "--quiet"])) is False
    assert cli._progress(p.parse_args(["toy", "--progress"])) is True


def test_quiet_and_progress_exclude_each_other(capsys):
    assert main(["run", "dubins", "--quiet", "--progress"]) == 2
    err = capsys.readouterr().err
    assert "--progress" in err and "--quiet" in err and err.count("\n") == 1


def test_compile_notice_on_a_first_run_only(monkeypatch, tmp_path, capsys):
    monkeypatch.setattr(cli, "_kernels_compiled", lambda: False)
    assert main(["verify", str(tmp_path / "nosuch")]) == 2  # the notice, then the error
    err = capsys.readouterr().err
    assert "compiling kernels (first run, about 20 s" in err
    assert main(["verify", str(tmp_path / "nosuch"), "--quiet"]) == 2
    assert "compiling" not in capsys.readouterr().err
    assert main(["list"]) == 0  # compiles nothing
    assert "compiling" not in capsys.readouterr().err
    monkeypatch.setattr(cli, "_kernels_compiled", lambda: True)
    assert main(["verify", str(tmp_path / "nosuch")]) == 2
    assert "compiling" not in capsys.readouterr().err


def test_kernels_compiled_reads_numbas_cache(tmp_path):
    """In a fresh NUMBA_CACHE_DIR nothing is compiled; after one kernel ran, it is."""
    code = ("from densafe.cli import _kernels_compiled as k; a = k()\n"
            "import numpy as np; from densafe import Grid, GridPolicy\n"
            "g = Grid([0.0, 0.0], [1.0, 1.0], (3, 3))\n"
            "GridPolicy(g, np.zeros((1, 3, 3)))(np.zeros((2, 4)))\n"
            "print(a, k())")
    env = os.environ | {"NUMBA_CACHE_DIR": str(tmp_path)}
    r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                       timeout=600)
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == ["False", "True"]


@pytest.mark.parametrize("argv", [["bench"], ["bench", "hjb"], ["bench", "hjb", "--repeat", "2"],
                                  ["bench", "--direct-limit", "5"]])
def test_bench_points_to_the_benchmarks_folder(argv, capsys):
    """`densafe bench` left the package: one line naming `make bench` and the script, exit 2."""
    assert main(argv) == 2
    cap = capsys.readouterr()
    assert cap.out == ""
    lines = cap.err.strip().splitlines()
    assert len(lines) == 1 and "make bench" in lines[0] and "benchmarks/hjb.py" in lines[0]
