"""The application layer's parts (issue 17): the run folder, the report's one table, a run
resolved once, and the names that moved keep answering where they are public."""

from __future__ import annotations

import re

import pytest

import densafe.app as app
import densafe.rundir as rundir
from densafe import report
from densafe.scenario import ResolvedRun, load_scenario
from densafe.systems import System

SMALL = ["grid.shape=[21,13,12]", "density.n_trajectories=200", "verify.samples=50",
         "synthesis.max_iter=2"]


def _ver():
    """A verification dict as verify.json holds it: a None clearance and goal included."""
    row = {"n_runs": 50, "n_unsafe": 3, "unsafe_upper95": 0.1534, "clearance_median": 0.25,
           "clearance_worst": -0.0123, "goal_fraction": 0.96, "mean_cost": 1.2345,
           "n_left_grid": 2}
    none = row | {"clearance_median": None, "clearance_worst": None, "goal_fraction": None,
                  "n_unsafe": 0}
    return {"samples": 50, "dt": 0.01, "horizon": 10.0, "seed": 1,
            "controllers": {"u*": row, "u0": none}}


def test_the_report_is_one_table_rendered_three_ways():
    ver = _ver()
    rows = report.verify_rows(ver)
    assert [name for name, _ in rows] == ["u*", "u0"]
    assert rows[0][1] == {"n_unsafe": "3/50", "unsafe_upper95": "1.53e-01",
                          "clearance_median": "+0.2500", "clearance_worst": "-0.0123",
                          "goal_fraction": "96.0%", "mean_cost": "1.23", "n_left_grid": "2"}
    assert rows[1][1]["clearance_worst"] == "n/a" and rows[1][1]["goal_fraction"] == "n/a%"
    con = report.console_lines(ver)
    assert con[0] == ("   u*: unsafe 3/50 (95% upper bound 1.53e-01), clearance median +0.2500 "
                      "worst -0.0123, goal 96.0%, mean cost 1.23, left grid 2")
    md = report.markdown_table(ver)
    assert md[2] == ("| controller | unsafe | 95% upper bound | clearance median | "
                     "clearance worst | goal | mean cost | left grid |")
    assert md[3] == "|---|---|---|---|---|---|---|---|"
    # every cell of every row is in its console line and in its markdown row
    for (name, cells), line, mdrow in zip(rows, con, md[4:], strict=True):
        assert mdrow == f"| {name} | " + " | ".join(cells.values()) + " |"
        assert all(c in line for c in cells.values())
    html = report.render_html({"verification": ver}, None, ".")
    heads = re.findall(r"<th>(.*?)</th>", html)
    assert heads == ["controller", *(h for _, h in report.VERIFY_COLUMNS)]


def test_the_moved_public_names_answer_from_app():
    assert app.folder_lock is rundir.folder_lock
    assert app.FolderBusyError is rundir.FolderBusyError
    assert app.recover_staging is rundir.recover_staging
    from densafe.figures import representative_runs

    assert app.representative_runs is representative_runs
    assert not hasattr(app, "run_toy")  # densafe.toy.run_toy
    from densafe.toy import ToyResult, run_toy  # noqa: F401


def test_a_run_builds_its_problem_once(tmp_path, monkeypatch):
    """`densafe run` and `densafe verify` resolve the scenario once (problem, grid,
    compiled system) and pass it down: the system's problem factory runs once per command
    (it ran four times per run before: sizes, model check, verification, figures)."""
    sc = load_scenario("dubins", SMALL)
    rr = sc.resolve()
    assert isinstance(rr, ResolvedRun) and rr.scenario is sc
    assert rr.grid.shape == sc.grid().shape
    assert (rr.compiled is None) == (sc.system.compiled(sc.params) is None)
    calls = []
    real = System.problem

    def counted(self, params):
        calls.append(params)
        return real(self, params)

    monkeypatch.setattr(System, "problem", counted)
    out = tmp_path / "run"
    assert app.run(sc, out, progress=False) == 1  # max_iter = 2: not converged
    assert len(calls) == 1
    calls.clear()
    load_scenario(out / "scenario.json")
    n_load = len(calls)
    calls.clear()
    assert app.run_verify(out, samples=30, progress=False) in (0, 1)
    assert len(calls) == n_load + 1


def test_the_run_folder_module_owns_the_names_of_the_set():
    assert rundir.is_run_file("report.md") and rundir.is_run_file("fig4_paths.png")
    for bad in ("run.json", "checkpoint.npz", "../x.png", ".hidden.png", "notes.txt", 3):
        assert not rundir.is_run_file(bad)
    assert rundir.LOCK_FILE == ".densafe.lock" and rundir.STAGING_PREFIX == ".staging-"


@pytest.mark.parametrize("name", ["rundir", "report", "figures", "toy"])
def test_app_layer_modules_have_docstrings(name):
    import importlib

    mod = importlib.import_module(f"densafe.{name}")
    assert mod.__doc__ and len(mod.__doc__.split()) > 20
