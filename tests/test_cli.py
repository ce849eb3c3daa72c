"""The command line end to end on a small Segway scenario: files, keys, resume, errors."""

from __future__ import annotations

import json
import tomllib
from importlib import resources
from pathlib import Path

import numpy as np
import pytest

from densafe.cli import main

SCENARIO_KEYS = {"M", "m", "l", "r", "J_e", "g", "L", "theta0", "obstacle_center",
                 "obstacle_radius", "theta_max", "s_des", "K", "eta", "u_lo", "u_hi", "X0_lo",
                 "X0_hi", "mu", "Sigma", "kappa", "model", "horizon"}


def _toml(doc: dict) -> str:
    def val(v):
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return json.dumps(v)
        if isinstance(v, list):
            return "[" + ", ".join(val(x) for x in v) + "]"
        return repr(v)

    out = []
    for sec, table in doc.items():
        out.append(f"[{sec}]")
        out += [f"{k} = {val(v)}" for k, v in table.items()]
        out.append("")
    return "\n".join(out)


def _small_config(tmp: Path, **over: dict) -> Path:
    text = resources.files("densafe").joinpath("scenarios", "segway.toml").read_text()
    doc = tomllib.loads(text)
    doc["grid"]["shape"] = [17, 6, 9, 6]
    doc["synthesis"].update(N=150, max_iter=2, horizon=4.0)
    doc["verify"].update(samples=100)
    for sec, table in over.items():
        doc[sec].update(table)
    p = tmp / "small.toml"
    p.write_text(_toml(doc))
    return p


def test_segway_writes_every_file_and_resumes(tmp_path, capsys):
    cfg = _small_config(tmp_path)
    out = tmp_path / "run"
    code = main(["segway", "--config", str(cfg), "--out", str(out), "--quiet"])
    assert code in (0, 1)  # 1: not converged in 2 iterations, said plainly
    printed = capsys.readouterr().out
    assert "verifying" in printed and "u*" in printed
    with np.load(out / "result.npz", allow_pickle=False) as z:
        shape = tuple(z[f"axis_{k}"].size for k in range(4))
        assert shape == (17, 6, 9, 6)
        for key in ("policy", "value", "density", "sigma"):
            assert z[key].shape == shape and np.all(np.isfinite(z[key]))
    scen = json.loads((out / "scenario.json").read_text())
    assert SCENARIO_KEYS <= set(scen) and scen["model"] in ("paper", "lagrangian")
    rep = json.loads((out / "report.json").read_text())
    for key in ("converged", "iterations", "final_excess", "timings", "verification"):
        assert key in rep
    assert rep["iterations"] == 2
    assert set(rep["verification"]["controllers"]) == {"u*", "u0"}
    assert (out / "report.md").read_text().startswith("# densafe segway")
    for fig in ("fig4_paths.png", "fig6_inputs.png", "slices.png", "convergence.png"):
        assert (out / fig).stat().st_size > 1000

    # resume to 3 iterations == an uninterrupted run of 3
    cfg3 = _small_config(tmp_path, synthesis={"max_iter": 3})
    main(["segway", "--config", str(cfg3), "--resume", str(out), "--quiet"])
    ref = tmp_path / "ref"
    main(["segway", "--config", str(cfg3), "--out", str(ref), "--quiet"])
    with np.load(out / "result.npz") as a, np.load(ref / "result.npz") as b:
        for key in ("policy", "sigma", "density"):
            np.testing.assert_array_equal(a[key], b[key])

    # verify on its own
    assert main(["verify", str(out), "--samples", "50", "--quiet"]) in (0, 1)
    ver = json.loads((out / "verify.json").read_text())
    assert ver["samples"] == 50 and ver["controllers"]["u0"]["frac_unsafe"] > 0.5


@pytest.mark.parametrize(
    "over, needle",
    [
        ({"synthesis": {"kappa": -0.5}}, "kappa"),
        ({"synthesis": {"bandwidth": -1.0}}, "bandwidth"),
        ({"synthesis": {"colour": 1}}, "colour"),
        ({"grid": {"lo": [-0.5, -0.6, -0.4, -1.5]}}, "grid"),
    ],
)
def test_segway_bad_config_is_a_clear_error(tmp_path, capsys, over, needle):
    cfg = _small_config(tmp_path, **over)
    assert main(["segway", "--config", str(cfg), "--out", str(tmp_path / "o"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "error" in err and needle in err
    assert not (tmp_path / "o" / "result.npz").exists()


def test_verify_without_a_run_is_a_clear_error(tmp_path, capsys):
    assert main(["verify", str(tmp_path)]) == 2
    assert "scenario.json" in capsys.readouterr().err


def test_toy_command(tmp_path, capsys):
    assert main(["toy", "--out", str(tmp_path), "--samples", "2000", "--grid", "61",
                 "--quiet"]) == 0
    with np.load(tmp_path / "toy.npz", allow_pickle=False) as z:
        assert {"axis_0", "axis_1", "rho_kde", "rho_ode", "rho_adjoint"} <= set(z.files)
        assert z["rho_kde"].shape == (61, 61)
    assert "relative L1" in capsys.readouterr().out
