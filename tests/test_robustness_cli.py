"""`densafe verify DIR` with [verify.robustness] and --margin, end to end on a small ACC."""

from __future__ import annotations

import json

import pytest

from densafe.cli import main

SMALL_ACC = ["--set", "grid.shape=[26,31]", "--set", "density.n_trajectories=200",
             "--set", "density.bandwidth=[1.5,6.0]", "--set", "verify.samples=100",
             "--set", "synthesis.max_iter=2"]


@pytest.mark.slow  # > 10 s: make test-slow (the suite stays under 10 minutes)
def test_verify_reports_robustness_and_margins(tmp_path, capsys):
    out = tmp_path / "acc"
    code = main(["run", "acc", "--out", str(out), "--quiet", *SMALL_ACC, "--set",
                 "verify.robustness={samples=12, delay=[0.5], cbf_tuning=6, "
                 "cbf_gains=[0.3, 3.0]}"])
    ver = json.loads((out / "verify.json").read_text())
    assert "robustness" not in ver  # densafe run leaves the extra work to densafe verify
    capsys.readouterr()
    # a bad --margin is refused before any simulation, naming the argument
    assert main(["verify", str(out), "--quiet", "--margin", "speed"]) == 2
    assert "--margin" in capsys.readouterr().err
    again = main(["verify", str(out), "--quiet", "--margin", "delay"])
    assert again == code  # the nominal check decides the exit code, as before
    ver = json.loads((out / "verify.json").read_text())
    rob = ver["robustness"]
    assert set(rob) == {"cbf", "comparison", "margin"}
    cbf = rob["cbf"]
    assert cbf["available"] and cbf["degree"] == 1 and cbf["chosen"] == [0.3]
    assert cbf["tuning_samples"] == 6 and len(cbf["candidates"]) == 2
    ents = rob["comparison"]["entries"]
    assert [e["name"] for e in ents] == ["nominal", "delay 0.5 s"]
    assert set(ents[0]["controllers"]) == {"u*", "u0", "CBF-QP"}
    nom = ents[0]["controllers"]["CBF-QP"]
    assert nom["n_unsafe"] == 0 and nom["goal_fraction"] == 1.0  # safe, and at v_lead
    assert ents[0]["controllers"]["u0"]["n_unsafe"] == 12
    mg = rob["margin"]
    assert mg["kind"] == "delay" and mg["samples"] == 12
    assert mg["controllers"]["u0"]["nominal_unsafe"] == 12
    c = mg["controllers"]["CBF-QP"]
    assert c["nominal_unsafe"] == 0 and c["margin"] > 0
    if c["bounded"]:
        assert c["first_unsafe"] > c["margin"]
    md = (out / "report.md").read_text()
    assert "## Robustness" in md and "## Margin: delay" in md and "| nominal | CBF-QP |" in md
    printed = capsys.readouterr().out
    assert "## Margin: delay" in printed
    # the folder is still one run's set: verify accepts it again
    assert main(["verify", str(out), "--quiet", "--samples", "20"]) == code
