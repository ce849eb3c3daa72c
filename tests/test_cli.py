"""The command line end to end on small scenarios: files, keys, exit codes, resume, errors."""

from __future__ import annotations

import json

import numpy as np
import pytest

import densafe
from densafe.cli import main

SMALL_ACC = ["--set", "grid.shape=[26,31]", "--set", "density.n_trajectories=200",
             "--set", "density.bandwidth=[1.5,6.0]", "--set", "verify.samples=200"]


def test_run_writes_every_file_verifies_and_resumes(tmp_path, capsys):
    out = tmp_path / "run"
    code = main(["run", "acc", "--out", str(out), "--quiet", *SMALL_ACC,
                 "--set", "synthesis.max_iter=2"])
    rep = json.loads((out / "report.json").read_text())
    # 2 iterations do not converge: exit 1, said plainly
    assert rep["converged"] is False and code == 1 == rep["exit_code"]
    assert "NOT converged" in capsys.readouterr().out
    with np.load(out / "result.npz", allow_pickle=False) as z:
        shape = tuple(z[f"axis_{k}"].size for k in range(2))
        assert shape == (26, 31) and list(z["periodic"]) == [False, False]
        assert z["policy"].shape == (1, *shape)
        for key in ("value", "density", "sigma"):
            assert z[key].shape == shape and np.all(np.isfinite(z[key]))
    scen = json.loads((out / "scenario.json").read_text())
    assert scen["grid"]["shape"] == [26, 31] and scen["system"]["params"]["v_lead"] == 13.89
    assert rep["iterations"] == 2 and set(rep["verification"]["controllers"]) == {"u*", "u0"}
    assert rep["versions"] == densafe.versions()  # densafe, python, numpy, ..., platform
    assert (out / "report.md").read_text().startswith("# densafe run acc")
    for fig in ("slices.png", "trajectories.png", "convergence.png"):
        assert (out / fig).stat().st_size > 1000

    # verify on its own: the exit code is the u* row's
    code = main(["verify", str(out), "--samples", "50", "--quiet"])
    ver = json.loads((out / "verify.json").read_text())
    assert ver["samples"] == 50 and ver["controllers"]["u0"]["frac_unsafe"] > 0.5
    assert code == (0 if ver["controllers"]["u*"]["n_unsafe"] == 0 else 1)


@pytest.mark.slow  # > 10 s: make test-slow (the suite stays under 10 minutes)
def test_resume_equals_an_uninterrupted_run(tmp_path):
    # the checkpoint's fingerprint is the problem and the settings that change the
    # iterates, so a larger max_iter resumes (it used to be refused: "problem differ")
    out, ref = tmp_path / "run", tmp_path / "ref"
    assert main(["run", "acc", "--out", str(out), "--quiet", *SMALL_ACC, "--set",
                 "synthesis.max_iter=2"]) == 1
    assert main(["run", "acc", "--out", str(out), "--quiet", *SMALL_ACC,
                 "--set", "synthesis.max_iter=4", "--resume"]) == 1
    assert main(["run", "acc", "--out", str(ref), "--quiet", *SMALL_ACC,
                 "--set", "synthesis.max_iter=4"]) == 1
    assert json.loads((out / "report.json").read_text())["iterations"] == 4
    with np.load(out / "result.npz") as a, np.load(ref / "result.npz") as b:
        for key in ("policy", "sigma", "density"):
            np.testing.assert_array_equal(a[key], b[key])


@pytest.mark.slow  # > 10 s: make test-slow (the suite stays under 10 minutes)
def test_example_user_file_converges_and_verifies_safe(tmp_path):
    out = tmp_path / "planar"
    code = main(["run", "examples/planar.toml", "--out", str(out), "--quiet",
                 "--set", "grid.shape=[31,21]", "--set", "density.bandwidth=[0.3,0.3]",
                 "--set", "verify.samples=300"])
    assert code == 0
    ver = json.loads((out / "verify.json").read_text())["controllers"]
    assert ver["u*"]["n_unsafe"] == 0 and ver["u0"]["n_unsafe"] == 300
    assert ver["u*"]["clearance_worst"] > 0 > ver["u0"]["clearance_worst"]
    # a user's system file is imported by verify only when the user says so
    assert main(["verify", str(out), "--samples", "100", "--quiet"]) == 2
    assert main(["verify", str(out), "--samples", "100", "--quiet",
                 "--system-file", "examples/planar.py"]) == 0
    assert main(["verify", str(out), "--samples", "100", "--quiet",
                 "--trust-system-file"]) == 0


@pytest.mark.parametrize(
    "args, needle",
    [
        (["--set", "system.kappa=-0.5"], "system.kappa"),
        (["--set", "synthesis.colour=1"], "synthesis.colour"),
        (["--set", "density.bandwith=[1,1]"], "density.bandwith"),
        (["--set", "grid.lo=[19.0,0.0]"], "grid.lo"),
        (["--set", "nosuch.key=1"], "nosuch"),
    ],
)
def test_bad_input_is_one_clear_line_and_exit_2(tmp_path, capsys, args, needle):
    assert main(["run", "acc", "--out", str(tmp_path / "o"), "--quiet", *args]) == 2
    err = capsys.readouterr().err
    assert "error" in err and needle in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1
    assert not (tmp_path / "o" / "result.npz").exists()


def test_unknown_scenario_and_missing_run(tmp_path, capsys):
    assert main(["run", "nosuch", "--out", str(tmp_path)]) == 2
    assert "nosuch" in capsys.readouterr().err
    assert main(["verify", str(tmp_path)]) == 2
    assert "scenario.json" in capsys.readouterr().err
    f = tmp_path / "file"
    f.write_text("x")
    assert main(["run", "acc", "--out", str(f), "--quiet"]) == 2


def test_list(capsys):
    assert main(["list"]) == 0
    out = capsys.readouterr().out
    assert "acc" in out and "dubins" in out and "segway" in out


def test_toy_command(tmp_path, capsys):
    assert main(["toy", "--out", str(tmp_path), "--samples", "2000", "--grid", "61",
                 "--quiet"]) == 0
    with np.load(tmp_path / "toy.npz", allow_pickle=False) as z:
        assert {"axis_0", "axis_1", "rho_kde", "rho_ode", "rho_adjoint"} <= set(z.files)
        assert z["rho_kde"].shape == (61, 61)
    assert "relative L1" in capsys.readouterr().out


@pytest.mark.parametrize("exc", [KeyError("policy"), TypeError("unsupported operand"),
                                 ValueError("operands could not be broadcast")])
def test_a_bug_in_densafe_is_exit_3_with_its_traceback_not_bad_input(monkeypatch, capsys,
                                                                     tmp_path, exc):
    """Only densafe's own classes (DensafeError), OSError and MemoryError are expected
    faults; a plain exception from inside densafe is a bug: traceback, report, exit 3."""
    import densafe.app

    def broken(*args, **kwargs):
        raise exc

    monkeypatch.setattr(densafe.app, "run", broken)
    assert main(["run", "dubins", "--out", str(tmp_path / "o"), "--quiet"]) == 3
    err = capsys.readouterr().err
    assert "Traceback (most recent call last)" in err and "in broken" in err
    assert "internal error" in err and "This is a bug in densafe" in err
    assert "please report it" in err


def test_a_densafe_error_is_exit_2_in_one_line(monkeypatch, capsys, tmp_path):
    import densafe.app
    from densafe.errors import ResultError

    def refused(*args, **kwargs):
        raise ResultError("out/x/result.npz: not a densafe .npz file")

    monkeypatch.setattr(densafe.app, "run", refused)
    assert main(["run", "dubins", "--out", str(tmp_path / "o"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err == "densafe run: error: out/x/result.npz: not a densafe .npz file\n"
