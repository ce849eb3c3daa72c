"""Issue 17, the typed system contract: densafe.Robot, its loader, the compiled record.

- a Robot subclass in a user's file runs end to end, without the old-style warning, and
  gives the same arrays, bit for bit, as the old-style module of functions it replaces;
- an old-style module still runs, with an OldSystemModuleWarning naming its file;
- an incomplete subclass is refused at load time, naming the file and the missing part;
- a fault in a Robot's method is a UserCodeError naming the file, the method and the line;
- the compiled parameter record packs into the flat vector the kernels read, in the
  order they read it, and unpacks back;
- mypy --strict (and no explicit Any) passes on the contract and on examples/planar.py.
"""

from __future__ import annotations

import importlib
import importlib.util
import math
import subprocess
import sys
import textwrap
import time
import warnings
from pathlib import Path
from typing import NamedTuple

import numpy as np
import pytest

import densafe
from densafe.cli import main
from densafe.systems import OldSystemModuleWarning, UserCodeError, load_system
from densafe.systems.base import pack, record_index, unpack

ROOT = Path(__file__).resolve().parent.parent
PLANAR = ROOT / "examples" / "planar.py"
PLANAR_TOML = ROOT / "examples" / "planar.toml"
OLD_PLANAR = ROOT / "tests" / "data" / "planar_functions.py"
FAST = ["--set", "grid.shape=[31,21]", "--set", "density.bandwidth=[0.3,0.3]",
        "--set", "verify.samples=100", "--quiet"]


def _system(d: Path, source: Path, extra: str = "", name: str = "robot") -> Path:
    """``source`` with ``extra`` appended as ``d/NAME.py``, with the planar scenario."""
    d.mkdir(parents=True, exist_ok=True)
    (d / f"{name}.py").write_text(source.read_text() + "\n" + textwrap.dedent(extra))
    toml = PLANAR_TOML.read_text().replace('file = "planar.py"', f'file = "{name}.py"')
    (d / f"{name}.toml").write_text(toml)
    return d / f"{name}.toml"


# ---------------------------------------------------------------------- end to end
@pytest.mark.slow  # > 10 s: make test-slow (the suite stays under 10 minutes)
def test_a_robot_runs_end_to_end_and_matches_the_old_style_module_bit_for_bit(tmp_path):
    new = _system(tmp_path / "new", PLANAR)
    old = _system(tmp_path / "old", OLD_PLANAR)
    with warnings.catch_warnings():
        warnings.simplefilter("error", OldSystemModuleWarning)
        assert main(["run", str(new), "--out", str(tmp_path / "a"), *FAST]) == 0
    with pytest.warns(OldSystemModuleWarning, match=str(old.with_suffix(".py"))):
        assert main(["run", str(old), "--out", str(tmp_path / "b"), *FAST]) == 0
    A = np.load(tmp_path / "a" / "result.npz", allow_pickle=False)
    B = np.load(tmp_path / "b" / "result.npz", allow_pickle=False)
    assert sorted(A.files) == sorted(B.files) and len(A.files) > 3
    for k in A.files:
        np.testing.assert_array_equal(A[k], B[k], err_msg=k, strict=True)


def test_the_loader_sees_the_robot_parts(tmp_path):
    sys_ = load_system(file=_system(tmp_path, PLANAR).with_suffix(".py"))
    assert sys_.robot is not None and sys_.robot.__name__ == "Planar"
    assert sys_.param_names[:2] == ("goal", "gain")
    p = sys_.params({"goal": [1.0, 1.0]})
    assert sys_.instance(p) is sys_.instance(p)  # one robot per params
    assert sys_.u0(p) is sys_.u0(p)  # one nominal controller: the compiled engine's test
    x = np.array([[0.0, 3.0, 0.9], [0.0, 0.0, 1.0]])
    np.testing.assert_allclose(sys_.distance(p)(x), np.hypot(x[0], x[1]) - 0.5)
    np.testing.assert_array_equal(sys_.danger(p)(x), [True, False, False])
    np.testing.assert_array_equal(sys_.goal(p)(x), [False, False, True])
    np.testing.assert_allclose(sys_.u0(p)(x), np.clip(2 * (np.array([[1.0], [1.0]]) - x), -1, 1))
    assert sys_.goal_mode == "ever" and sys_.periods == {} and sys_.grid_margin(p) == 0
    assert sys_.compiled(p) is None and sys_.state_names(2)[0] == "$p_x$ (m)"
    prob = sys_.problem(p)
    np.testing.assert_array_equal(prob.u_lo, [-1.0, -1.0])
    assert prob.kappa == 0.5 and prob.distance is not None
    sys_.probe(p, prob, x)  # shapes and types as the old style's


def test_an_old_style_module_still_loads_and_warns_naming_the_file(tmp_path):
    src = _system(tmp_path, OLD_PLANAR).with_suffix(".py")
    with pytest.warns(OldSystemModuleWarning, match=f"{src}: a system module of functions"):
        sys_ = load_system(file=src)
    assert sys_.robot is None
    assert issubclass(OldSystemModuleWarning, DeprecationWarning)


def test_the_shipped_systems_are_robots_and_do_not_warn():
    with warnings.catch_warnings():
        warnings.simplefilter("error", OldSystemModuleWarning)
        for name in densafe.systems.SHIPPED_SYSTEMS:
            assert load_system(name=name).robot is not None, name


# ---------------------------------------------------------------------- refusals
INCOMPLETE = {
    "no u0": ("class Bad(Robot[Params]):\n"
              "    def input_box(self): return [-1.0], [1.0]\n"
              "    def drift(self, x): return x\n"
              "    def input_matrix(self, x): return x[:, None]\n"
              "    def distance(self, x): return x[0]\n"
              "    def supply(self): return None\n", "Bad lacks u0(x)"),
    "no danger set": ("class Bad(Robot[Params]):\n"
                      "    def input_box(self): return [-1.0], [1.0]\n"
                      "    def dynamics(self): return None\n"
                      "    def u0(self, x): return x\n"
                      "    def supply(self): return None\n",
                      "Bad lacks danger(x) or distance(x)"),
    "half the dynamics": ("class Bad(Robot[Params]):\n"
                          "    def input_box(self): return [-1.0], [1.0]\n"
                          "    def drift(self, x): return x\n"
                          "    def u0(self, x): return x\n"
                          "    def danger(self, x): return x[0] < 0\n"
                          "    def supply(self): return None\n", "Bad lacks input_matrix(x)"),
    "no Params": ("class Bad(Robot):\n"
                  "    def input_box(self): return [-1.0], [1.0]\n"
                  "    def dynamics(self): return None\n"
                  "    def u0(self, x): return x\n"
                  "    def danger(self, x): return x[0] < 0\n"
                  "    def supply(self): return None\n", "class Bad(Robot[Params])"),
    "Params not frozen": ("@dataclass\nclass Loose:\n    a: float = 1.0\n"
                          "class Bad(Robot[Loose]):\n"
                          "    def input_box(self): return [-1.0], [1.0]\n"
                          "    def dynamics(self): return None\n"
                          "    def u0(self, x): return x\n"
                          "    def danger(self, x): return x[0] < 0\n"
                          "    def supply(self): return None\n", "Loose, must be a frozen"),
    "two robots": ("class Other(Robot[Params]):\n    pass\n", "defines 2 robots (Other, Planar)"),
}


@pytest.mark.parametrize("case", sorted(INCOMPLETE))
def test_an_incomplete_robot_is_refused_at_load_naming_the_part(tmp_path, capsys, case):
    code, needle = INCOMPLETE[case]
    source = PLANAR if case == "two robots" else ROOT / "tests" / "data" / "empty_robot.py"
    toml = _system(tmp_path / "sys", source, code)
    with pytest.raises(ValueError, match="system .*robot.py") as err:
        load_system(file=toml.with_suffix(".py"))
    assert needle in str(err.value)
    t0 = time.perf_counter()
    assert main(["run", str(toml), "--out", str(tmp_path / "o"), *FAST]) == 2
    assert time.perf_counter() - t0 < 10  # before any work
    assert needle in capsys.readouterr().err
    assert not (tmp_path / "o" / "checkpoint.npz").exists()


# ---------------------------------------------------------------------- faults
# (a subclass of the example's Planar appended, the function named, exception, the line)
FAULTS = {
    "problem": ("class Bad(Planar):\n    def problem(self):\n        raise SystemExit(0)\n",
                "Bad.problem()", "SystemExit(0)", "raise SystemExit(0)"),
    "drift": ("class Bad(Planar):\n    def dynamics(self):\n"
              "        return ControlAffine(self.drift, super().dynamics().input_matrix)\n"
              "    def drift(self, x):\n        raise KeyboardInterrupt\n",
              "Bad.problem().dynamics.drift", "KeyboardInterrupt", "raise KeyboardInterrupt"),
    "goal": ("class Bad(Planar):\n    def goal(self, x):\n        return 1 / 0\n",
             "Bad.goal(x)", "ZeroDivisionError", "return 1 / 0"),
    "u0": ("class Bad(Planar):\n    def u0(self, x):\n        return x.no_such_method()\n",
           "Bad.problem().cost.reference", "AttributeError", "x.no_such_method()"),
    "check": ("class Bad(Planar):\n    def check(self, supply, grid):\n"
              "        return self.params.nope\n",
              "Bad.check(supply, grid)", "AttributeError", "self.params.nope"),
    "init": ("class Bad(Planar):\n    def __init__(self, params):\n"
             "        raise RuntimeError('no')\n", "Bad(params)", "RuntimeError", "raise Run"),
}


@pytest.mark.parametrize("where", sorted(FAULTS))
def test_a_fault_in_a_robot_method_names_the_file_method_and_line(tmp_path, capsys, where):
    code, function, what, statement = FAULTS[where]
    toml = _system(tmp_path / "sys", PLANAR, code)
    src = toml.with_suffix(".py")
    line = 1 + max(i for i, t in enumerate(src.read_text().splitlines()) if statement in t)
    t0 = time.perf_counter()
    assert main(["run", str(toml), "--out", str(tmp_path / "o"), *FAST]) == 2
    assert time.perf_counter() - t0 < 30  # found before any long computation
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1, err
    for needle in (f"bug in {src} line {line}: ", function, what, "raised"):
        assert needle in err, (needle, err)


def test_a_robot_method_fault_is_a_user_code_error(tmp_path):
    toml = _system(tmp_path, PLANAR, FAULTS["goal"][0])
    sys_ = load_system(file=toml.with_suffix(".py"))
    with pytest.raises(UserCodeError, match="Bad.goal") as err:
        sys_.goal(sys_.params())(np.zeros((2, 3)))
    assert isinstance(err.value.error, ZeroDivisionError)


# ---------------------------------------------------------------------- the compiled record
class _Rec(NamedTuple):
    a: float
    b: float
    c: float


def test_a_record_round_trips_through_the_flat_vector():
    r = _Rec(a=1.5, b=-2.0, c=math.pi)
    p = pack(r)
    assert p.dtype == np.float64 and p.tolist() == [1.5, -2.0, math.pi]
    assert unpack(_Rec, p) == r and type(unpack(_Rec, p)) is _Rec
    assert record_index(_Rec) == _Rec(0, 1, 2)
    with pytest.raises(ValueError, match=r"`p` must have shape \(3,\) for _Rec"):
        unpack(_Rec, [1.0, 2.0])
    with pytest.raises(TypeError, match="NamedTuple"):
        record_index(dict)  # type: ignore[arg-type]


@pytest.mark.parametrize("name", ["acc", "segway"])
def test_the_compiled_record_is_what_the_kernels_read(name):
    """The record's vector, read by the kernels through its names, gives the Python parts:
    the nominal, the right-hand side and the distance on random states (an index off by
    one reads another constant)."""
    sys_ = load_system(name=name)
    par = sys_.params()
    comp = sys_.compiled(par)
    robot = sys_.instance(par)
    rec = unpack(_record_type(name), comp.p)
    np.testing.assert_array_equal(pack(rec), comp.p)
    prob = sys_.problem(par)
    sup = prob.supply
    x = sup.sample(64, np.random.default_rng(3))
    u0 = robot.u0(x)
    dx, d = prob.dynamics(x, u0), robot.distance(x)
    out_u, out_x = np.empty(1), np.empty(x.shape[0])
    for j in range(x.shape[1]):
        xj = np.ascontiguousarray(x[:, j])
        comp.nominal(xj, comp.p, out_u)
        assert out_u[0] == pytest.approx(u0[0, j], rel=1e-12, abs=1e-12)
        comp.rhs(xj, out_u, comp.p, out_x)
        np.testing.assert_allclose(out_x, dx[:, j], rtol=1e-10, atol=1e-12)
        assert comp.distance(xj, comp.p) == pytest.approx(d[j], rel=1e-12, abs=1e-12)


def _record_type(name: str) -> type:
    return importlib.import_module(f"densafe.systems.{name}").Consts


def test_the_record_keeps_the_old_vector_layout():
    """The flat vectors the ported systems hand the kernels are the ones of before the
    record (the old ``as_array`` and index list), value for value."""
    from densafe.systems import acc, segway

    a = acc.Params()
    np.testing.assert_array_equal(acc.compiled(a).p, [
        a.mass, a.f0, a.f1, a.f2, a.g, a.v_lead, a.v_des, a.c_a, a.c_d, a.headway,
        a.cruise_gain])
    s = segway.Params()
    K = segway.u0(s).K
    np.testing.assert_array_equal(segway.compiled(s).p, [
        s.M, s.m, s.l, s.r, s.J_e, s.g, 0.0, s.L, s.theta0, *s.obstacle_center,
        s.obstacle_radius, *K, s.eta, s.s_des, s.theta_max])


# ---------------------------------------------------------------------- typing
@pytest.mark.slow  # > 10 s: make test-slow (the suite stays under 10 minutes)
@pytest.mark.skipif(importlib.util.find_spec("mypy") is None, reason="mypy not installed")
def test_mypy_strict_passes_on_the_contract_and_a_user_file_with_no_explicit_any():
    files = ["densafe/systems/base.py", "examples/planar.py"]
    r = subprocess.run([sys.executable, "-m", "mypy", "--strict", "--disallow-any-explicit",
                        "--no-incremental", "--follow-imports=silent",
                        "--python-version", "3.11", *files],
                       cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "Any" not in (ROOT / "densafe" / "systems" / "base.py").read_text().split(
        "\nclass Robot", 1)[1].split("def is_frozen_dataclass")[0]
