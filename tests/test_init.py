"""``densafe init NAME``: the written system and scenario run as they are, and bad names,
missing folders and existing files are refused before anything is written."""

from __future__ import annotations

import json

import pytest

from densafe.cli import main
from densafe.template import write_template


@pytest.mark.slow  # > 10 s: make test-slow (the suite stays under 10 minutes)
def test_init_writes_a_system_that_runs_safe_and_live(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(["init", "mybot"]) == 0
    assert "densafe run mybot.toml" in capsys.readouterr().out
    py, toml = tmp_path / "mybot.py", tmp_path / "mybot.toml"
    assert py.read_text().count("#") >= 10 and toml.read_text().count("#") >= 10  # commented
    assert 'file = "mybot.py"' in toml.read_text()
    code = main(["run", str(toml), "--out", str(tmp_path / "run"), "--quiet",
                 "--set", "density.n_trajectories=500", "--set", "verify.samples=300",
                 "--set", "verify.require_goal=0.95"])
    assert code == 0
    rep = json.loads((tmp_path / "run" / "report.json").read_text())
    assert rep["converged"] and rep["system"] == "mybot"
    assert main(["export", str(tmp_path / "run")]) == 0
    assert (tmp_path / "run" / "policy.h").is_file()


@pytest.mark.parametrize("name", ["my-bot", "1bot", "class", "", "ü"])
def test_init_refuses_a_name_that_is_not_an_identifier(tmp_path, capsys, name):
    assert main(["init", name, "--dir", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "`NAME`" in err and err.count("\n") == 1
    assert list(tmp_path.iterdir()) == []


def test_init_refuses_existing_files_and_missing_folders(tmp_path, capsys):
    (tmp_path / "bot.toml").write_text("mine")
    assert main(["init", "bot", "--dir", str(tmp_path)]) == 2
    assert "bot.toml exists" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bot.toml"]  # nothing written
    assert (tmp_path / "bot.toml").read_text() == "mine"
    assert main(["init", "bot", "--dir", str(tmp_path / "nosuch")]) == 2
    assert "`--dir`" in capsys.readouterr().err
    py, toml = write_template("bot", tmp_path, overwrite=True)
    assert toml.read_text().startswith("# bot: a scenario") and py.is_file()
