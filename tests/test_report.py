"""Figures a paper can use, report.html and --json: what a person and a program read.

- report.html is valid HTML (html.parser: every element closed, in order), self-contained
  (every image a data URI, no link to a file or a host), carries the scenario, the
  convergence, the verification table and the optimality report with report.json's
  numbers, and `densafe verify` rewrites it with the new verification;
- --format pdf/svg writes the figures in that format, listed in run.json;
- --json prints exactly one JSON document on stdout, the usual lines go to stderr;
- the convergence plot has the tolerance line and no point made up for a zero, the
  trajectory plot the exact danger-set boundary and the goal, every colorbar a label.
"""

from __future__ import annotations

import json
from html.parser import HTMLParser

import numpy as np
import pytest

from densafe import plots
from densafe.cli import main
from densafe.report import render_html
from densafe.systems import dubins

SMALL = ["--set", "grid.shape=[26,31]", "--set", "density.n_trajectories=200",
         "--set", "verify.samples=100", "--set", "synthesis.max_iter=2", "--quiet"]
CONVERGES = ["--set", "grid.shape=[27,17,16]", "--set", "density.n_trajectories=300",
             "--set", "verify.samples=100", "--quiet"]  # dubins: converges in about 6 s
VOID = {"meta", "img", "br", "hr", "link", "input", "source", "embed", "col", "wbr"}


class _Checker(HTMLParser):
    """Checks that elements nest and close, and collects the images' sources and links."""

    def __init__(self) -> None:
        super().__init__(convert_charrefs=True)
        self.stack: list[str] = []
        self.errors: list[str] = []
        self.srcs: list[str] = []
        self.links: list[str] = []
        self.text: list[str] = []
        self.doctype = False

    def handle_decl(self, decl):
        self.doctype = self.doctype or decl.lower() == "doctype html"

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "img":
            self.srcs.append(a.get("src") or "")
        if tag == "object":
            self.srcs.append(a.get("data") or "")
        for key in ("href", "src"):
            if key in a and tag != "img":
                self.links.append(a[key] or "")
        if tag not in VOID:
            self.stack.append(tag)

    def handle_endtag(self, tag):
        if not self.stack or self.stack[-1] != tag:
            self.errors.append(f"</{tag}> closes {self.stack[-1:] or 'nothing'}")
        else:
            self.stack.pop()

    def handle_data(self, data):
        self.text.append(data)


def _check_html(text: str) -> _Checker:
    c = _Checker()
    c.feed(text)
    c.close()
    assert c.doctype and not c.errors and not c.stack, (c.errors, c.stack)
    return c


@pytest.fixture(scope="module")
def dubins_json(tmp_path_factory):
    """One converged dubins run with --json: its folder, exit code and stdout/stderr."""
    import contextlib
    import io

    out = tmp_path_factory.mktemp("report") / "dubins"
    so, se = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(so), contextlib.redirect_stderr(se):
        code = main(["run", "dubins", "--out", str(out), "--json", *CONVERGES])
    return out, code, so.getvalue(), se.getvalue()


@pytest.mark.slow  # > 10 s: make test-slow (the suite stays under 10 minutes)
def test_report_html_is_valid_self_contained_and_follows_verify(dubins_json, capsys):
    out, code, _, _ = dubins_json
    assert code == 0
    rep = json.loads((out / "report.json").read_text())
    c = _check_html((out / "report.html").read_text())
    assert len(c.srcs) == len(rep["figures"]) == 3
    assert all(s.startswith("data:image/png;base64,") for s in c.srcs)
    assert c.links == []  # nothing outside the file
    text = " ".join(c.text)
    for needle in ("Scenario", "Convergence", "Verification", "Optimality", rep["run_id"],
                   "turn_rate_max", "obstacles", "[27, 17, 16]", "danger_fraction",
                   "95% upper bound", "liveness",
                   f"{rep['verification']['controllers']['u0']['n_unsafe']}/100",
                   "lower_bound", f"{rep['optimality']['cost']:.4g}", "numpy"):
        assert needle in text, needle
    man = json.loads((out / "run.json").read_text())
    assert "report.html" in man["files"]
    capsys.readouterr()
    main(["verify", str(out), "--samples", "37", "--quiet"])
    c2 = _check_html((out / "report.html").read_text())
    assert "37 runs per controller" in " ".join(c2.text)
    assert main(["verify", str(out), "--samples", "5", "--quiet"]) in (0, 1)  # set intact


def test_render_html_escapes_and_embeds_other_formats(tmp_path):
    fig = plots.new_figure((2, 2))
    fig.subplots().plot([0, 1])
    plots.save_figure(fig, tmp_path / "a.svg")
    plots.save_figure(fig, tmp_path / "b.pdf")
    report = {"system": "<x&y>", "message": "a < b", "run_id": "r", "figures": ["a.svg", "b.pdf"],
              "verification": {"controllers": {"base": {"n_unsafe": 1, "n_runs": 2}},
                               "robustness": {"speed x1.1": {"n_unsafe": 0}}}}
    c = _check_html(render_html(report, {"system": {"name": "<x&y>"}}, tmp_path))
    assert c.srcs[0].startswith("data:image/svg+xml;base64,")
    assert c.srcs[1].startswith("data:application/pdf;base64,")
    text = " ".join(c.text)
    assert "<x&y>" in text and "a < b" in text and "robustness" in text and "speed x1.1" in text


@pytest.mark.parametrize("fmt, magic", [("svg", b"<?xml"), ("pdf", b"%PDF")])
def test_figure_format(tmp_path, fmt, magic, capsys):
    out = tmp_path / fmt
    assert main(["run", "acc", "--out", str(out), "--format", fmt, *SMALL]) in (0, 1)
    man = json.loads((out / "run.json").read_text())
    figs = [f for f in man["files"] if f.endswith(f".{fmt}")]
    assert len(figs) == 3 and not any(f.endswith(".png") for f in man["files"])
    for f in figs:
        assert (out / f).read_bytes().startswith(magic)


def test_bad_format_is_refused_before_any_work(tmp_path, capsys):
    assert main(["run", "acc", "--out", str(tmp_path / "x"), "--format", "jpg"]) == 2
    err = capsys.readouterr().err
    assert "--format" in err and "jpg" in err and err.count("\n") == 1
    assert not (tmp_path / "x").exists()
    with pytest.raises(ValueError, match="`--format`"):
        from densafe.app import run
        run("acc", tmp_path / "y", figure_format="tiff")
    assert not (tmp_path / "y").exists()


def test_json_summary_on_stdout_only(dubins_json, capsys):
    out, code, stdout, stderr = dubins_json
    doc = json.loads(stdout)  # the whole of stdout is one document
    rep = json.loads((out / "report.json").read_text())
    assert doc["exit_code"] == code == rep["exit_code"] and doc["run_id"] == rep["run_id"]
    assert doc["verification"]["u*"]["n_runs"] == 100
    assert doc["optimality"]["cost"] == rep["optimality"]["cost"]
    assert "report.html" in doc["files"] and "densafe run dubins" in stderr
    code = main(["verify", str(out), "--samples", "20", "--json", "--quiet"])
    doc = json.loads(capsys.readouterr().out)
    assert doc["exit_code"] == code and doc["verification"]["u0"]["n_runs"] == 20


def test_convergence_plot_has_the_tolerance_and_no_fake_points(tmp_path):
    hist = [{"iteration": i + 1, "danger_fraction": f, "excess": f, "sigma_max": s,
             "primal_cost": 1.0, "dual_cost": 1.0, "penalty_cost": 0.0}
            for i, (f, s) in enumerate([(0.3, 0.0), (0.01, 2.0), (0.0, 3.0)])]
    fig = plots.plot_history(hist, tmp_path / "c.png", tol=1e-3)
    ax = fig.axes[0]
    ys = np.concatenate([np.asarray(ln.get_ydata(), float) for ln in ax.get_lines()
                         if ln.get_transform() == ax.transData])
    fin = ys[np.isfinite(ys)]
    assert fin.min() >= 1e-3 - 1e-15  # no 1e-12 stand-in for the zero; the tol line
    assert any("tol = 0.001" in str(t.get_text()) for t in ax.get_legend().get_texts())
    assert any("bottom edge" in str(t.get_text()) for t in ax.get_legend().get_texts())
    assert ax.get_ylim()[0] > 1e-6
    assert fig.axes[2].get_ylim()[0] > 1e-3  # max sigma: the zero is not drawn at 1e-12


def test_trajectory_plot_draws_the_exact_disc_and_the_goal(tmp_path):
    p = dubins.Params()
    disc = p.obstacles[0]
    lo, hi = [-3.0, -2.0, -np.pi], [3.5, 2.0, np.pi]
    field = plots.plane_field(dubins.distance(p), lo, hi, (0, 1), [0.0, 0.0, 0.0])
    goal = plots.plane_field(dubins.goal(p), lo, hi, (0, 1), [0.0, 0.0, 0.0], mask=True)
    runs = {"u*": np.zeros((5, 3, 2))}
    names = ("$p_x$ (m)", "$p_y$ (m)", "h (rad)")
    fig = plots.plot_trajectories(runs, (0, 1), names, tmp_path / "t.png",
                                  danger_field=field, goal_field=goal)
    ax = fig.axes[0]
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert "goal" in labels and any("danger" in t for t in labels)
    star = [ln for ln in ax.get_lines() if ln.get_label() == "goal"][0]
    np.testing.assert_allclose([star.get_xdata()[0], star.get_ydata()[0]], p.goal, atol=0.02)
    # the boundary is the disc itself (within a cell of the fine grid), not the grid's octagon
    cs = [c for c in ax.collections if hasattr(c, "get_paths") and c.get_paths()]
    verts = np.concatenate([pa.vertices for c in cs for pa in c.get_paths()])
    r = np.hypot(verts[:, 0] - disc.center[0], verts[:, 1] - disc.center[1])
    near = np.abs(r - disc.radius) < 0.05
    assert near.sum() > 100
    assert ax.get_aspect() == 1.0  # both axes in m: a disc is round


def test_every_colorbar_has_a_label(tmp_path):
    axes = [np.linspace(0, 1, 5), np.linspace(0, 2, 6)]
    f = np.ones((5, 6))
    units = {"value $V$": "$V$: discounted cost"}
    fig = plots.plot_slices(axes, {"value $V$": f, "other": 2 * f}, f > 1, (0, 1),
                            ["a (m)", "b (m)"], tmp_path / "s.png", units=units)
    labels = [ax.get_ylabel() for ax in fig.axes[len(fig.axes) // 2:]]
    assert labels == ["$V$: discounted cost", "other"]
