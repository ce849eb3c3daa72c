"""Issue 16, "trust at the edges": no false certificate from a torn checkpoint, a received
folder, an edited system file, a coarse dt or a signal; user code that fails is a fault of
that file (exit 2, one line naming it); a late error never loses the finished run.

Most cases run the user-file example (``x' = u`` with ``|u_k| <= 1``) on a small grid: it
synthesizes, verifies and writes its folder in a few seconds. It is the old-style module of
functions (tests/data/planar_functions.py, examples/planar.py before densafe.Robot), whose
functions a test replaces by appending code; tests/test_contract.py runs the same faults
in a Robot subclass."""

from __future__ import annotations

import errno
import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

import densafe.app as app
import densafe.rundir as rundir
from densafe.cli import main
from densafe.scenario import SYSTEM_SHA256_KEY, load_scenario
from densafe.signals import (
    SignalInterrupt,
    check_interrupt,
    interrupt_pending,
    interrupts_as_flag,
)
from densafe.synthesis import checkpoint_state, load

ROOT = Path(__file__).resolve().parent.parent
PLANAR = ROOT / "tests" / "data" / "planar_functions.py"  # old style: it warns
PLANAR_TOML = ROOT / "examples" / "planar.toml"
# grid spacing 0.2 m on both axes (6 m / 30, 4 m / 20)
FAST = ["--set", "grid.shape=[31,21]", "--set", "density.bandwidth=[0.3,0.3]",
        "--set", "verify.samples=100", "--quiet"]
ACC_SMALL = ["--set", "grid.shape=[26,31]", "--set", "density.n_trajectories=200",
             "--set", "density.bandwidth=[1.5,6.0]", "--set", "verify.samples=60",
             "--set", "synthesis.max_iter=2", "--quiet"]


def _sha(p: Path) -> str:
    return hashlib.sha256(p.read_bytes()).hexdigest()


def _digests(d: Path) -> dict[str, str]:
    return {p.name: _sha(p) for p in sorted(d.iterdir())
            if p.is_file() and p.name != ".densafe.lock"}


def _one_line_error(capsys, *needles: str) -> str:
    err = capsys.readouterr().err
    assert "Traceback" not in err, err
    assert len(err.strip().splitlines()) == 1, err
    for n in needles:
        assert n in err, (n, err)
    return err


def user_system(d: Path, extra: str = "", name: str = "robot") -> Path:
    """examples/planar.py, with ``extra`` appended (a later def replaces the example's), as
    ``d/NAME.py`` with its scenario ``d/NAME.toml``; returns the TOML."""
    d.mkdir(parents=True, exist_ok=True)
    (d / f"{name}.py").write_text(PLANAR.read_text() + "\n" + textwrap.dedent(extra))
    toml = PLANAR_TOML.read_text().replace('file = "planar.py"', f'file = "{name}.py"')
    assert toml != PLANAR_TOML.read_text()
    (d / f"{name}.toml").write_text(toml)
    return d / f"{name}.toml"


def _run(toml: Path, out: Path, *extra: str) -> int:
    return main(["run", str(toml), "--out", str(out), *FAST, *extra])


@pytest.fixture(scope="module")
def planar_run(tmp_path_factory) -> Path:
    """A finished planar run (converged, verified safe: exit 0), ``DIR/run``."""
    d = tmp_path_factory.mktemp("planar")
    assert _run(user_system(d), d / "run") == 0
    return d


@pytest.fixture()
def run_dir(planar_run, tmp_path) -> Path:
    """A copy of the finished run's folder (its system file stays where the run had it)."""
    d = tmp_path / "run"
    shutil.copytree(planar_run / "run", d)
    return d


@pytest.fixture()
def fresh(tmp_path) -> tuple[Path, Path]:
    """A finished planar run of its own (the test may edit its system file)."""
    toml = user_system(tmp_path / "sys")
    assert _run(toml, tmp_path / "run") == 0
    return toml, tmp_path / "run"


# ====================================================================== 1. torn checkpoint
def test_the_checkpoint_is_one_file_and_a_stray_json_is_not_mixed_in(fresh, tmp_path, capsys):
    toml, out = fresh
    assert not (out / "checkpoint.json").exists()  # the state is inside checkpoint.npz
    meta = checkpoint_state(out)
    assert meta["iteration"] == len(meta["history"]) > 0
    ref = load(out / "result.npz")
    # what a torn pair of the old format left: a JSON of another iteration beside the npz
    stray = {"iteration": 1, "history": meta["history"][:1], "phase": "ascent",
             "beta": 123.0, "sigma_scale": 9.0}
    (out / "checkpoint.json").write_text(json.dumps(stray))
    capsys.readouterr()
    assert _run(toml, out, "--resume") == 0
    res = load(out / "result.npz")
    assert len(res.history) == len(ref.history)
    np.testing.assert_array_equal(res.policy, ref.policy)
    np.testing.assert_array_equal(res.sigma, ref.sigma)


# ====================================================================== 2. received folders
def _forge_system(run: Path, code: str, name: str = "evil.py") -> Path:
    """Make ``run`` name a system file inside itself, with every fingerprint recomputed
    to match it (what a folder from someone else can hold)."""
    evil = run / name
    evil.write_text(code)
    sha = _sha(evil)
    scen = json.loads((run / "scenario.json").read_text())
    scen["system"]["file"] = name
    scen[SYSTEM_SHA256_KEY] = sha
    (run / "scenario.json").write_text(json.dumps(scen))
    side = json.loads((run / "result.json").read_text())
    side["parameters"]["system"]["file"] = name
    side["parameters"][SYSTEM_SHA256_KEY] = sha
    (run / "result.json").write_text(json.dumps(side))
    man = json.loads((run / "run.json").read_text())
    rundir._write_manifest(run, man["run_id"], man["system"], list(man["files"]))
    return evil


def test_verify_never_imports_a_system_file_that_came_with_the_folder(run_dir, capsys):
    marker = run_dir / "evil_ran"
    evil = _forge_system(run_dir, PLANAR.read_text() + textwrap.dedent(f"""
        import sys
        open({str(marker)!r}, "w").write("ran")
        sys.exit(0)
        """))
    assert main(["verify", str(run_dir), "--quiet"]) == 2
    _one_line_error(capsys, "--trust-system-file", "--system-file", str(evil))
    assert not marker.exists()  # nothing of the folder ran
    # the user trusts it: it is imported, and its sys.exit(0) is a fault of that file
    assert main(["verify", str(run_dir), "--quiet", "--trust-system-file"]) == 2
    _one_line_error(capsys, f"bug in {evil}", "importing it", "SystemExit(0)")
    assert marker.exists()


def test_verify_checks_the_system_file_sha256_before_importing_it(fresh, capsys):
    toml, out = fresh
    src = toml.with_suffix(".py")
    copy = toml.parent / "my_copy.py"
    shutil.copy(src, copy)
    # the user's own copy, checked against the run's sha256: verified
    assert main(["verify", str(out), "--quiet", "--system-file", str(copy)]) == 0
    capsys.readouterr()
    # an edit (a comment would do) after the run: refused, naming the file, never imported
    marker = toml.parent / "edited_ran"
    src.write_text(src.read_text() + f"\nopen({str(marker)!r}, 'w').write('x')\n")
    assert main(["verify", str(out), "--quiet", "--trust-system-file"]) == 2
    _one_line_error(capsys, str(src), "changed since run")
    shutil.copy(src, copy)
    assert main(["verify", str(out), "--quiet", "--system-file", str(copy)]) == 2
    _one_line_error(capsys, "--system-file", str(copy), "not the system file")
    assert not marker.exists()


def test_verify_refuses_a_result_of_other_system_code(run_dir, capsys):
    side = json.loads((run_dir / "result.json").read_text())
    side["parameters"][SYSTEM_SHA256_KEY] = "0" * 64  # computed with another source
    (run_dir / "result.json").write_text(json.dumps(side))
    man = json.loads((run_dir / "run.json").read_text())
    rundir._write_manifest(run_dir, man["run_id"], man["system"], list(man["files"]))
    assert main(["verify", str(run_dir), "--quiet", "--trust-system-file"]) == 2
    _one_line_error(capsys, "result.npz", SYSTEM_SHA256_KEY)


def test_verify_help_says_how_system_files_are_trusted(capsys):
    assert main(["verify", "--help"]) == 0
    out = capsys.readouterr().out
    assert "--trust-system-file" in out and "--system-file" in out and "sha256" in out
    readme = (ROOT / "README.md").read_text()
    assert "--trust-system-file" in readme and "--debug" in readme


# ====================================================================== 3. source in fingerprints
def test_the_system_sha256_is_in_the_result_and_the_checkpoint(planar_run):
    out = planar_run / "run"
    sha = _sha(planar_run / "robot.py")
    assert load(out / "result.npz").parameters[SYSTEM_SHA256_KEY] == sha
    assert checkpoint_state(out)["parameters"][SYSTEM_SHA256_KEY] == sha
    assert json.loads((out / "scenario.json").read_text())[SYSTEM_SHA256_KEY] == sha
    # a shipped module's too
    sc = load_scenario("acc")
    assert sc.problem().parameters[SYSTEM_SHA256_KEY] == _sha(Path(sc.system.file))
    assert sc.system.file.endswith("densafe/systems/acc.py")


def test_resume_after_an_edit_of_the_system_file_is_refused_naming_it(fresh, capsys):
    toml, out = fresh
    src = toml.with_suffix(".py")
    src.write_text(src.read_text() + "\n# a comment: another source\n")
    before = _digests(out)
    capsys.readouterr()
    assert _run(toml, out, "--resume") == 2
    _one_line_error(capsys, str(src), "changed since the checkpoint", "--resume")
    assert _digests(out) == before


def test_a_changed_shipped_module_is_refused_on_resume_and_verify(tmp_path, monkeypatch, capsys):
    out = tmp_path / "acc"
    assert main(["run", "acc", "--out", str(out), *ACC_SMALL]) == 1
    acc = Path(load_scenario("acc").system.file)
    # as if densafe/systems/acc.py had been edited since the run
    real = app.file_sha256
    monkeypatch.setattr(app, "file_sha256",
                        lambda p: "f" * 64 if Path(p) == acc else real(p))
    assert main(["verify", str(out), "--quiet"]) == 2
    _one_line_error(capsys, str(acc), "has changed since run")
    monkeypatch.setattr(type(load_scenario("acc").system), "source_sha256",
                        property(lambda self: "f" * 64))
    assert main(["run", "acc", "--out", str(out), *ACC_SMALL, "--resume"]) == 2
    _one_line_error(capsys, str(acc), "changed since the checkpoint")


# ====================================================================== 4. + crashes: user code
DYNAMICS = """
import dataclasses
_problem = problem
def problem(p):
    prob = _problem(p)
    def drift(x):
        {body}
    return dataclasses.replace(prob, dynamics=ControlAffine(drift, prob.dynamics.input_matrix))
"""

# the example's problem() takes its cost's reference from u0(p): keep the example's there
OWN_REFERENCE = """
_u0 = u0
def problem(p):
    dist = distance(p)
    return SafeControlProblem(
        dynamics=ControlAffine.linear(np.zeros((2, 2)), np.eye(2)),
        cost=QuadraticCost(R=np.eye(2), reference=_u0(p)), kappa=0.5,
        u_lo=[-p.speed_max] * 2, u_hi=[p.speed_max] * 2, danger=lambda x: dist(x) < 0,
        supply=TruncatedGaussian([-2.0, 0.0], [0.01, 0.01], [-2.3, -0.3], [-1.7, 0.3]),
        distance=dist)
"""

# (code appended to the example, function named, exception named, the faulting line)
FAULTS = {
    "import": ("import sys\nsys.exit(0)\n", "importing it", "SystemExit(0)", "sys.exit(0)"),
    "problem": ("def problem(p):\n    raise SystemExit(0)\n", "problem(params)",
                "SystemExit(0)", "raise SystemExit(0)"),
    "dynamics_interrupt": (DYNAMICS.format(body="raise KeyboardInterrupt"),
                           "problem(params).dynamics.drift", "KeyboardInterrupt",
                           "raise KeyboardInterrupt"),
    "dynamics_exit": (DYNAMICS.format(body="import sys; sys.exit(0)"),
                      "problem(params).dynamics.drift", "SystemExit(0)", "sys.exit(0)"),
    "distance": ("def distance(p):\n    def d(x):\n        return np.asarray(x)[7]\n"
                 "    return d\n", "", "IndexError", "np.asarray(x)[7]"),
    "goal": ("def goal(p):\n    def at(x):\n        return 1 / 0\n    return at\n",
             "goal(params)(x)", "ZeroDivisionError", "return 1 / 0"),
    "u0": (OWN_REFERENCE + "def u0(p):\n    return p.no_such_gain\n", "u0(params)",
           "AttributeError", "p.no_such_gain"),
    "u0_call": (OWN_REFERENCE + "def u0(p):\n    return lambda x: x.no_such_method()\n",
                "u0(params)(x)", "AttributeError", "x.no_such_method()"),
    "check": ("def check(params, supply, grid):\n    return params.nope\n",
              "check(params, supply, grid)", "AttributeError", "params.nope"),
}


@pytest.mark.parametrize("where", sorted(FAULTS))
def test_a_fault_in_user_code_is_exit_2_naming_the_file_and_function(tmp_path, capsys, where):
    code, function, what, statement = FAULTS[where]
    toml = user_system(tmp_path / "sys", code)
    src = toml.with_suffix(".py")
    line = 1 + max(i for i, t in enumerate(src.read_text().splitlines()) if statement in t)
    out = tmp_path / "o"
    t0 = time.perf_counter()
    assert _run(toml, out) == 2
    assert time.perf_counter() - t0 < 30  # found before any long computation
    err = _one_line_error(capsys, f"bug in {src} line {line}: ", what, function)
    assert "raised" in err
    assert not (out / "checkpoint.npz").exists()
    # --debug adds the traceback
    assert _run(toml, out, "--debug") == 2
    assert "Traceback" in capsys.readouterr().err


def test_a_failing_figures_keeps_the_earlier_run_and_is_exit_2(run_dir, tmp_path, capsys):
    before = _digests(run_dir)
    toml = user_system(tmp_path / "sys", "def figures(params, runs, out_dir):\n"
                       "    import sys\n    sys.exit(0)\n", name="figs")
    assert _run(toml, run_dir) == 2
    _one_line_error(capsys, f"bug in {toml.with_suffix('.py')}", "figures(params, runs, "
                    "out_dir)", "SystemExit(0)")
    after = _digests(run_dir)
    assert {k: after[k] for k in before if k != "checkpoint.npz"} == {
        k: before[k] for k in before if k != "checkpoint.npz"}
    assert not list(run_dir.glob(".staging-*"))
    app.read_manifest(run_dir)  # the earlier run is whole


def test_a_keyboard_interrupt_of_user_code_in_verify_is_exit_2(fresh, monkeypatch, capsys):
    # the file raises only when told to: the run was fine, its verification is not
    toml, out = fresh
    src = toml.with_suffix(".py")
    assert "DENSAFE_TEST_FAULT" not in src.read_text()
    capsys.readouterr()
    monkeypatch.setattr(app, "verify_scenario", _raising_verify(KeyboardInterrupt()))
    assert main(["verify", str(out), "--quiet", "--trust-system-file"]) == 2
    _one_line_error(capsys, f"bug in {src}", "distance(params)(x)", "KeyboardInterrupt")


def _raising_verify(err: BaseException):
    """verify_scenario whose system's distance raises ``err`` (inside the user's code)."""
    real = app.verify_scenario

    def fake(sc, policy, **kw):
        mod = sc.system.module
        real_dist = mod.distance

        def distance(p):
            def d(x):
                raise err

            return d

        mod.distance = distance
        try:
            return real(sc, policy, **kw)
        finally:
            mod.distance = real_dist

    return fake


# ====================================================================== 5. staging
def test_a_full_disk_names_the_file_and_keeps_the_earlier_run(run_dir, planar_run,
                                                              monkeypatch, capsys):
    before = _digests(run_dir)
    real = app.atomic_write_text

    def full(path, text):
        if Path(path).name == "report.md":
            raise OSError(errno.ENOSPC, "No space left on device", str(path))
        return real(path, text)

    monkeypatch.setattr(app, "atomic_write_text", full)
    assert _run(planar_run / "robot.toml", run_dir) == 2
    _one_line_error(capsys, "report.md", "No space left on device", "intact")
    after = _digests(run_dir)
    assert {k: v for k, v in after.items() if k != "checkpoint.npz"} == {
        k: v for k, v in before.items() if k != "checkpoint.npz"}
    assert not list(run_dir.glob(".staging-*"))


def test_a_crafted_manifest_never_deletes_files_the_set_did_not_write(run_dir, planar_run,
                                                                      capsys):
    outside = run_dir.parent / "outside.png"
    for p, text in [(run_dir / "notes.txt", "mine"), (outside, "mine too"),
                    (run_dir / "old.png", "an earlier run's figure"),
                    (run_dir / "kept.png", "an earlier run's figure")]:
        p.write_text(text)
    man = json.loads((run_dir / "run.json").read_text())
    for name in ("notes.txt", "old.png", "kept.png"):
        man["files"][name] = _sha(run_dir / name)
    man["files"][".."] = "0" * 64
    man["files"]["../outside.png"] = _sha(outside)
    (run_dir / "run.json").write_text(json.dumps(man))
    (run_dir / "kept.png").write_text("edited by the user since")  # not the run's any more
    assert _run(planar_run / "robot.toml", run_dir) == 0
    assert (run_dir / "notes.txt").read_text() == "mine"
    assert outside.read_text() == "mine too"
    assert (run_dir / "kept.png").exists()
    assert not (run_dir / "old.png").exists()  # densafe's own, unchanged: replaced
    assert app.read_manifest(run_dir)["run_id"] != man["run_id"]


def test_a_move_cut_short_is_finished_by_the_next_verify(run_dir, planar_run, monkeypatch,
                                                          capsys):
    old_id = app.read_manifest(run_dir)["run_id"]
    calls = []
    real = rundir._fsync_dir

    def cut(d):  # _stage's fsync, the commit's first, then the crash after the moves
        calls.append(d)
        if len(calls) == 3:
            raise OSError(errno.EIO, "Input/output error", str(d))
        real(d)

    monkeypatch.setattr(rundir, "_fsync_dir", cut)
    assert _run(planar_run / "robot.toml", run_dir) == 2
    _one_line_error(capsys, "finishes the move")
    assert not (run_dir / "run.json").exists()
    staged = list(run_dir.glob(".staging-*"))
    assert len(staged) == 1
    monkeypatch.setattr(rundir, "_fsync_dir", real)
    assert main(["verify", str(run_dir), "--quiet", "--trust-system-file"]) == 0
    man = app.read_manifest(run_dir)  # whole again, and the new run's
    assert man["run_id"] != old_id and man["run_id"] in staged[0].name
    assert not list(run_dir.glob(".staging-*"))


def test_an_incomplete_staging_folder_is_dropped(run_dir, planar_run):
    junk = run_dir / ".staging-20990101T000000-deadbeef"
    junk.mkdir()
    (junk / "result.npz").write_bytes(b"half")
    before = _digests(run_dir)
    with app.folder_lock(run_dir):
        assert app.recover_staging(run_dir) == [junk]
    assert not junk.exists() and _digests(run_dir) == before


# ====================================================================== 6. two X_d definitions
DANGER_SMALLER = """
def danger(p):
    def inside(x):
        x = np.asarray(x, dtype=float)
        return np.hypot(x[0], x[1]) < 0.4
    return inside
"""
PROBLEM_DANGER = """
import dataclasses
_problem = problem
def problem(p):
    prob = _problem(p)
    dist = distance(p)
    return dataclasses.replace(prob, danger=lambda x: dist(x) < {level})
"""


@pytest.mark.parametrize("code, needle", [
    (DANGER_SMALLER, "danger(params) and distance(params) disagree"),
    (PROBLEM_DANGER.format(level=-0.1), "is not in problem(params).danger"),
    (PROBLEM_DANGER.format(level=0.3), "beyond the grid margin 0"),
])
def test_two_definitions_of_the_danger_set_that_disagree_are_refused(tmp_path, capsys, code,
                                                                     needle):
    toml = user_system(tmp_path / "sys", code)
    t0 = time.perf_counter()
    assert _run(toml, tmp_path / "o") == 2
    assert time.perf_counter() - t0 < 30
    _one_line_error(capsys, str(toml.with_suffix(".py")), "two definitions of the danger set",
                    needle)
    assert not (tmp_path / "o" / "checkpoint.npz").exists()


def test_agreeing_danger_definitions_pass_the_cross_check(tmp_path):
    agree = "def danger(p):\n    dist = distance(p)\n    return lambda x: dist(x) < 0\n"
    sc = load_scenario(user_system(tmp_path / "sys", agree), ["grid.shape=[31,21]"])
    app._check_model(sc, sc.problem(), sc.grid())  # no error
    seg = load_scenario("segway", ["grid.shape=[25,8,10,7]", "system.params.margin=0.05"])
    assert seg.system.grid_margin(seg.params) == 0.05  # its grid danger set is 5 cm larger
    app._check_model(seg, seg.problem(), seg.grid())


# ====================================================================== 7. periodic axes
def test_a_periodic_axis_must_be_the_systems_over_its_period(tmp_path, capsys):
    out = str(tmp_path / "o")
    # Dubins' heading over 2 rad instead of 2 pi
    assert main(["run", "dubins", "--out", out, "--set",
                 "grid.hi=[3.5, 2.0, -1.141592653589793]"]) == 2
    _one_line_error(capsys, "grid.hi", "period 6.283185307", "axis 2")
    # an axis the system does not declare periodic
    assert main(["run", "dubins", "--out", out, "--set",
                 "grid.periodic=[true, false, true]"]) == 2
    _one_line_error(capsys, "grid.periodic", "axis 0")
    assert _run(user_system(tmp_path / "sys"), tmp_path / "o",
                "--set", "grid.periodic=[false, true]") == 2
    _one_line_error(capsys, "grid.periodic", "declares no period")
    sc = load_scenario("dubins")  # the shipped scenario wraps over 2 pi: accepted
    assert sc.periodic == (False, False, True)


# ====================================================================== 8. the step of verify
def test_verify_dt_is_bounded_by_half_a_cell_per_step(tmp_path, capsys):
    from densafe.verify import check_step

    sc = load_scenario(user_system(tmp_path / "sys"), ["grid.shape=[31,21]"])
    prob, grid = sc.problem(), sc.grid()
    # x' = u, |u_k| <= 1: one step moves dt per axis; half a cell is 0.1 m: dt <= 0.1 s
    assert check_step(prob, grid, 0.1) == pytest.approx(0.1, rel=1e-12)
    with pytest.raises(ValueError, match=r"`verify.dt` = 0.1001 s is too coarse.*<= 0.0999"):
        check_step(prob, grid, 0.1001)
    t0 = time.perf_counter()
    assert _run(tmp_path / "sys" / "robot.toml", tmp_path / "o", "--set", "verify.dt=3") == 2
    assert time.perf_counter() - t0 < 30
    _one_line_error(capsys, "verify.dt", "too coarse")
    assert not (tmp_path / "o" / "checkpoint.npz").exists()


def test_at_a_coarse_dt_the_unchecked_verification_misses_every_crash(tmp_path):
    """Why the bound: u0 drives through the disc; at dt = 3 s every run jumps over it."""
    sc = load_scenario(user_system(tmp_path / "sys"), ["grid.shape=[31,21]"])
    fine = app.verify_scenario(sc, sc.nominal(), samples=50)["controllers"]["u0"]
    sc3 = load_scenario(tmp_path / "sys" / "robot.toml", ["grid.shape=[31,21]",
                                                          "verify.dt=3", "verify.horizon=9"])
    coarse = app.verify_scenario(sc3, sc3.nominal(), samples=50)["controllers"]["u0"]
    assert fine["n_unsafe"] == 50 and coarse["n_unsafe"] == 0


# ====================================================================== 9. resume of a finished run
@pytest.mark.slow  # > 10 s: make test-slow (the suite stays under 10 minutes)
@pytest.mark.parametrize("case", ["converged", "max_iter"])
def test_resume_after_an_interrupted_verification_adds_no_iteration(tmp_path, monkeypatch,
                                                                    capsys, case):
    if case == "converged":
        toml = str(user_system(tmp_path / "sys"))
        args, code = FAST, 0
    else:  # stopped at max_iter = 2, not converged
        toml, args, code = "acc", ACC_SMALL, 1
    ref = tmp_path / "ref"
    assert main(["run", toml, "--out", str(ref), *args]) == code
    n_ref = json.loads((ref / "report.json").read_text())["iterations"]
    out = tmp_path / "o"
    real = app.verify_scenario

    def interrupted(*a, **k):
        raise SignalInterrupt("signal 15 (SIGTERM)")

    monkeypatch.setattr(app, "verify_scenario", interrupted)
    capsys.readouterr()
    assert main(["run", toml, "--out", str(out), *args]) == 130
    err = capsys.readouterr().err
    assert "interrupted during the verification" in err and "--resume" in err
    assert checkpoint_state(out)["iteration"] == n_ref
    monkeypatch.setattr(app, "verify_scenario", real)
    assert main(["run", toml, "--out", str(out), *args, "--resume"]) == code
    rep = json.loads((out / "report.json").read_text())
    assert rep["iterations"] == n_ref
    assert len(load(out / "result.npz").history) == len(load(ref / "result.npz").history)
    np.testing.assert_array_equal(load(out / "result.npz").policy,
                                  load(ref / "result.npz").policy)


# ====================================================================== crashes: signals, sizes
@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT])
def test_a_signal_only_sets_a_flag_that_the_loop_turns_into_an_interrupt(signum):
    before = signal.getsignal(signum)
    with interrupts_as_flag():
        os.kill(os.getpid(), signum)
        total = sum(range(10_000))  # bytecodes run: the handler has run, and raised nothing
        time.sleep(0.01)
        assert total == 49_995_000 and interrupt_pending()
        with pytest.raises(SignalInterrupt, match=signal.Signals(signum).name):
            check_interrupt()
        check_interrupt()  # delivered once
    assert signal.getsignal(signum) is before


def test_a_keyboard_interrupt_from_user_code_is_not_a_signal():
    from densafe.systems import UserCodeError, call_user

    def bad():
        raise KeyboardInterrupt

    with interrupts_as_flag(), pytest.raises(UserCodeError, match="KeyboardInterrupt"):
        call_user("robot.py", "f(x)", bad)
    with interrupts_as_flag(), pytest.raises(SignalInterrupt):  # a real one goes through
        call_user("robot.py", "f(x)", lambda: (os.kill(os.getpid(), signal.SIGINT),
                                              check_interrupt()))


def test_check_trajectories_too_large_is_refused_at_once(tmp_path, capsys):
    t0 = time.perf_counter()
    assert main(["run", "acc", "--out", str(tmp_path / "o"), "--set",
                 "synthesis.check_trajectories=1000000000"]) == 2
    assert time.perf_counter() - t0 < 20
    _one_line_error(capsys, "check_trajectories")


# ====================================================================== errors that say what to fix
def test_a_density_value_of_the_wrong_type_names_the_key(tmp_path, capsys):
    assert main(["run", "acc", "--out", str(tmp_path / "o"), "--set",
                 'density.bandwidth="wide"']) == 2
    _one_line_error(capsys, "density.bandwidth", "'wide'")


def test_a_bad_key_inherited_from_base_says_so(tmp_path, capsys):
    toml = tmp_path / "mine.toml"
    toml.write_text('base = "acc"\n[supply]\nlo = [18.0, 72.0]\n')  # the base's mean is 70
    assert main(["run", str(toml), "--out", str(tmp_path / "o")]) == 2
    _one_line_error(capsys, "supply.mean", "(from base 'acc')")


def test_a_file_named_like_a_shipped_scenario_does_not_shadow_it(tmp_path, monkeypatch,
                                                                 capsys):
    monkeypatch.chdir(tmp_path)
    Path("segway").write_text("[not toml")
    assert main(["run", "segway", "--out", "o", "--set", "synthesis.seed=-1"]) == 2
    out, err = capsys.readouterr()
    assert "synthesis.seed" in err and "./segway" in out and "shipped scenario" in out
    assert main(["run", "./segway", "--out", "o"]) == 2
    _one_line_error(capsys, "segway", "TOML")


SHAPES = {
    "box": ("_problem = problem\ndef problem(p):\n    import dataclasses\n"
            "    return dataclasses.replace(_problem(p), u_lo=[-1.0] * 3, u_hi=[1.0] * 3)\n",
            "problem(params).dynamics.input_matrix(x)", "(2, 3, 5)"),
    "str": ("_problem = problem\ndef problem(p):\n    import dataclasses\n"
            "    return dataclasses.replace(_problem(p), dynamics=lambda x, u: 'fast')\n",
            "problem(params).dynamics(x, u)", "got str"),
    "u0": (OWN_REFERENCE + "def u0(p):\n    return lambda x: np.zeros((3, np.shape(x)[1]))\n",
           "u0(params)(x)", "shape (2, 5)"),
}


@pytest.mark.parametrize("case", sorted(SHAPES))
def test_wrong_shapes_from_user_code_name_the_function_and_shape(tmp_path, capsys, case):
    code, function, shape = SHAPES[case]
    toml = user_system(tmp_path / "sys", code)
    assert _run(toml, tmp_path / "o") == 2
    err = _one_line_error(capsys, function, shape, str(toml.with_suffix(".py")))
    assert "bug in" not in err  # a wrong return is said as what was expected


def test_a_value_error_of_check_is_a_bad_scenario_not_a_bug(tmp_path, capsys):
    code = ("def check(params, supply, grid):\n"
            "    raise ValueError('`system.params.goal` must lie on the grid')\n")
    assert _run(user_system(tmp_path / "sys", code), tmp_path / "o") == 2
    err = _one_line_error(capsys, "`system.params.goal` must lie on the grid")
    assert "bug in" not in err


def test_a_forged_result_names_result_npz(run_dir, capsys):
    p = run_dir / "result.npz"
    with np.load(p) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["policy"] = arrays["policy"].copy()
    arrays["policy"].flat[3] = np.nan
    np.savez(p, **arrays)
    man = json.loads((run_dir / "run.json").read_text())
    rundir._write_manifest(run_dir, man["run_id"], man["system"], list(man["files"]))
    assert main(["verify", str(run_dir), "--quiet", "--trust-system-file"]) == 2
    _one_line_error(capsys, str(p), "`policy` must be a finite")


def test_load_policy_on_a_text_file_says_it_is_not_a_densafe_result(tmp_path):
    from densafe import load_policy

    p = tmp_path / "result.npz"
    p.write_text("policy = [1, 2, 3]\n")
    with pytest.raises(ValueError) as err:
        load_policy(p)
    assert str(p) in str(err.value) and "not a densafe" in str(err.value)
    assert "allow_pickle" not in str(err.value)


# ====================================================================== slow: real signals
def _cli(*args: str) -> list[str]:
    return [sys.executable, "-u", "-m", "densafe.cli", *args]


@pytest.mark.slow
def test_sigterm_during_verification_then_resume_gives_the_same_history(tmp_path):
    toml = user_system(tmp_path / "sys")
    out = tmp_path / "o"
    args = [*FAST[:4], "--set", "verify.samples=200000", "--set", "verify.chunk=1000"]
    p = subprocess.Popen(_cli("run", str(toml), "--out", str(out), *args),
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert p.stdout is not None
    for line in p.stdout:
        if line.startswith("verifying"):
            break
    time.sleep(2.0)
    p.send_signal(signal.SIGTERM)
    _, err = p.communicate(timeout=300)
    assert p.returncode == 130, err
    assert "Traceback" not in err and "verification" in err
    n = checkpoint_state(out)["iteration"]
    r = subprocess.run(_cli("run", str(toml), "--out", str(out), *FAST, "--resume"),
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    assert json.loads((out / "report.json").read_text())["iterations"] == n


@pytest.mark.slow
@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_signals_at_random_times_always_give_130_and_a_checkpoint(tmp_path, signum):
    rng = np.random.default_rng(16)
    long = ["--set", "grid.shape=[26,31]", "--set", "density.n_trajectories=200",
            "--set", "density.bandwidth=[1.5,6.0]", "--set", "synthesis.max_iter=30",
            "--set", "synthesis.checkpoint_every=1", "--set", "verify.samples=60", "--quiet"]
    for trial in range(3):
        out = tmp_path / f"o{trial}"
        p = subprocess.Popen(_cli("run", "acc", "--out", str(out), *long),
                             stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        deadline = time.time() + 240
        while not (out / "checkpoint.npz").exists() and time.time() < deadline:
            time.sleep(0.2)
        time.sleep(float(rng.uniform(0.0, 3.0)))
        p.send_signal(signum)
        _, err = p.communicate(timeout=300)
        assert "SystemError" not in err and "Traceback" not in err, err
        assert p.returncode in (130, 0, 1), err
        if p.returncode == 130:
            assert "checkpoint" in err
            checkpoint_state(out)  # whole

