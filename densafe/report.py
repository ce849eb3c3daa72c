"""A run's report: on the console, in ``report.md``, ``report.html`` and ``--json``.

The verification table is one table (:data:`VERIFY_COLUMNS`, its cells from
:func:`verify_rows`; its numbers are verify.json's) rendered three ways: the console lines
(:func:`console_lines`), report.md's table (:func:`markdown_table`, in :func:`report_md`)
and report.html's (:func:`render_html`). The warnings about runs leaving the grid
(:func:`edge_lines`) and about liveness (:func:`liveness_lines`) and
the optimality table (:func:`optimality_lines`) are here too.

:func:`render_html` turns a run's ``report.json`` and ``scenario.json`` documents into one
self-contained HTML page: the scenario (system, parameters, grid, supply, settings), the
convergence (message, checks, the convergence figure), the verification table (every
controller: ``u*``, ``u0`` and any baseline; any further section, robustness say, as a
table of its numbers), the optimality report and every figure, embedded as data URIs (no
file beside it is needed). :func:`summary` is the short JSON summary ``densafe run/verify
--json`` prints on stdout.
"""

from __future__ import annotations

import base64
import html
import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

__all__ = ["render_html", "summary", "report_md", "console_lines", "markdown_table",
           "verify_rows", "edge_lines", "liveness_lines", "optimality_lines", "goal_ok",
           "VERIFY_COLUMNS"]

_MIME = {".png": "image/png", ".svg": "image/svg+xml", ".pdf": "application/pdf"}

_CSS = """
body { font-family: system-ui, sans-serif; max-width: 70em; margin: 2em auto; padding: 0 1em;
       color: #222; line-height: 1.4; }
table { border-collapse: collapse; margin: 0.5em 0 1em; }
th, td { border: 1px solid #bbb; padding: 0.25em 0.6em; text-align: left;
         font-variant-numeric: tabular-nums; }
th { background: #eee; }
.ok { color: #176117; font-weight: bold; } .bad { color: #a31515; font-weight: bold; }
figure { margin: 1em 0; } figure img, figure object { max-width: 100%; }
figcaption { font-size: 0.9em; color: #555; }
code { background: #f4f4f4; padding: 0 0.2em; }
"""


def _e(v: Any) -> str:
    return html.escape(str(v), quote=True)


def _num(v: Any) -> str:
    if isinstance(v, bool) or v is None:
        return _e(v)
    if isinstance(v, float):
        return "nan" if math.isnan(v) else f"{v:.4g}"
    return _e(v)


def _flag(ok: Any) -> str:
    return f'<span class="{"ok" if ok else "bad"}">{_e(ok)}</span>'


def _table(head: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    """A table of already-escaped cells."""
    h = "".join(f"<th>{_e(c)}</th>" for c in head)
    body = "".join("<tr>" + "".join(f"<td>{c}</td>" for c in r) + "</tr>" for r in rows)
    return f"<table><thead><tr>{h}</tr></thead><tbody>{body}</tbody></table>"


def _value(v: Any) -> str:
    """A JSON value as escaped text: numbers short, lists inline, tables nested."""
    if isinstance(v, Mapping):
        return _table(["key", "value"], [[_e(k), _value(x)] for k, x in v.items()])
    if isinstance(v, list | tuple):
        if all(not isinstance(x, Mapping | list | tuple) for x in v):
            return "[" + ", ".join(_num(x) for x in v) + "]"
        return "<br>".join(_value(x) for x in v)
    return _num(v)


def _figure(path: Path) -> str:
    mime = _MIME.get(path.suffix.lower())
    if mime is None or not path.is_file():
        return f"<p>{_e(path.name)}: not found</p>"
    data = base64.b64encode(path.read_bytes()).decode("ascii")
    uri = f"data:{mime};base64,{data}"
    if mime == "application/pdf":
        obj = (f'<object data="{uri}" type="application/pdf" width="100%" height="480">'
               f"{_e(path.name)} (PDF)</object>")
    else:
        obj = f'<img src="{uri}" alt="{_e(path.name)}">'
    return f"<figure>{obj}<figcaption>{_e(path.name)}</figcaption></figure>"


def render_html(report: Mapping[str, Any], scenario: Mapping[str, Any] | None,
                out_dir: str | Path) -> str:
    """The self-contained ``report.html`` of a run.

    Parameters
    ----------
    report : mapping
        The run's ``report.json`` document.
    scenario : mapping or None
        Its ``scenario.json`` document (the resolved scenario), or None.
    out_dir : path
        The run folder, where the figures named in ``report["figures"]`` are read.

    Returns
    -------
    str
        An HTML5 document; every figure is embedded as a data URI.
    """
    d = Path(out_dir)
    sysname = report.get("system", "?")
    parts = [f"<h1>densafe run {_e(sysname)}</h1>",
             f"<p>run <code>{_e(report.get('run_id'))}</code>, exit code "
             f"{_e(report.get('exit_code'))}: converged {_flag(report.get('converged'))}, "
             f"verified safe {_flag(report.get('verified_safe'))}</p>"]
    # the scenario
    if scenario:
        parts.append("<h2>Scenario</h2>")
        rows = []
        system = scenario.get("system") or {}
        rows.append([_e("system"), _e(system.get("name", sysname)) + (
            f", kappa = {_num(system.get('kappa'))}" if "kappa" in system else "")])
        for key in ("params",):
            if system.get(key):
                rows.append([_e("parameters"), _value(system[key])])
        for sec in ("grid", "supply", "synthesis", "density", "verify"):
            if scenario.get(sec):
                rows.append([_e(sec), _value(scenario[sec])])
        parts.append(_table(["section", "value"], rows))
        if report.get("source"):
            parts.append(f"<p>source: <code>{_e(report['source'])}</code></p>")
    # convergence
    parts.append("<h2>Convergence</h2>")
    parts.append(f"<p>{_e(report.get('message', ''))}</p>")
    t = report.get("timings") or {}
    if t:
        parts.append("<p>" + ", ".join(f"{_e(k)} {_num(v)} s" for k, v in t.items()) + "</p>")
    checks = report.get("checks") or {}
    if checks:
        rows = []
        for k, v in checks.items():
            v = v if isinstance(v, Mapping) else {"value": v}
            rest = {a: b for a, b in v.items() if a != "passed"}
            rows.append([_e(k), _flag(v.get("passed")), _value(rest)])
        parts.append(_table(["check", "passed", "numbers"], rows))
    # verification
    ver = report.get("verification") or {}
    if ver:
        parts.append("<h2>Verification</h2>")
        parts.append(f"<p>{_e(ver.get('samples'))} runs per controller from phi_+, RK4 dt = "
                     f"{_e(ver.get('dt'))} s, horizon {_e(ver.get('horizon'))} s, seed "
                     f"{_e(ver.get('seed'))}</p>")
        cols = [k for k, _ in VERIFY_COLUMNS]
        head = ["controller", *(h for _, h in VERIFY_COLUMNS)]
        rows = []
        for name, r in (ver.get("controllers") or {}).items():
            cells = [_e(name)]
            for c in cols:
                v = r.get(c)
                if c == "n_unsafe":
                    cells.append(f"{_e(v)}/{_e(r.get('n_runs'))}")
                elif c == "goal_fraction" and isinstance(v, int | float):
                    cells.append(f"{100 * v:.1f}%")
                else:
                    cells.append(_num(v))
            rows.append(cells)
        parts.append(_table(head, rows))
        for key, val in ver.items():  # liveness, robustness, baselines, ...
            if isinstance(val, Mapping) and key != "controllers":
                parts.append(f"<h3>{_e(key)}</h3>" + _value(val))
    # optimality
    opt = report.get("optimality") or {}
    if opt:
        parts.append("<h2>Optimality (per start, in the grid's model)</h2>")
        keys = ["cost", "lower_bound", "gap", "simulated_cost", "unconstrained",
                "model_danger_fraction"]
        parts.append(_table(keys, [[_num(opt.get(k)) for k in keys]]))
        for k in ("bounds", "model", "units"):
            if opt.get(k):
                parts.append(f"<p><b>{_e(k)}</b>: {_e(opt[k])}</p>")
    # figures
    figs = report.get("figures") or []
    if figs:
        parts.append("<h2>Figures</h2>")
        parts += [_figure(d / str(f)) for f in figs]
    vers = report.get("versions") or {}
    if vers:
        parts.append("<p>versions: " + ", ".join(f"{_e(k)} {_e(v)}" for k, v in vers.items())
                     + "</p>")
    body = "\n".join(parts)
    return ("<!DOCTYPE html>\n<html lang=\"en\">\n<head>\n<meta charset=\"utf-8\">\n"
            f"<title>densafe run {_e(sysname)}</title>\n<style>{_CSS}</style>\n</head>\n"
            f"<body>\n{body}\n</body>\n</html>\n")


# ---------------------------------------------------------------------- the verification table
#: The verification table's columns: (key, header). One table, rendered three ways: on the
#: console (:func:`console_lines`), in report.md (:func:`markdown_table`) and in report.html
#: (:func:`render_html`); its numbers are verify.json's (``ver["controllers"]``).
VERIFY_COLUMNS: tuple[tuple[str, str], ...] = (
    ("n_unsafe", "unsafe"), ("unsafe_upper95", "95% upper bound"),
    ("clearance_median", "clearance median"), ("clearance_worst", "clearance worst"),
    ("goal_fraction", "goal"), ("mean_cost", "mean cost"), ("n_left_grid", "left grid"))


def _fmt(v: Any, spec: str) -> str:
    return "n/a" if v is None else format(v, spec)


def verify_rows(ver: Mapping[str, Any]) -> list[tuple[str, dict[str, str]]]:
    """The verification table's rows as text: ``(controller, {key: cell})`` for the keys of
    :data:`VERIFY_COLUMNS`, one row per controller of ``ver["controllers"]``."""
    rows = []
    for name, r in ver["controllers"].items():
        goal = r["goal_fraction"]
        rows.append((str(name), {
            "n_unsafe": f"{r['n_unsafe']}/{r['n_runs']}",
            "unsafe_upper95": f"{r['unsafe_upper95']:.2e}",
            "clearance_median": _fmt(r["clearance_median"], "+.4f"),
            "clearance_worst": _fmt(r["clearance_worst"], "+.4f"),
            "goal_fraction": f"{_fmt(None if goal is None else 100 * goal, '.1f')}%",
            "mean_cost": f"{r['mean_cost']:.3g}",
            "n_left_grid": f"{r['n_left_grid']}",
        }))
    return rows


def console_lines(ver: Mapping[str, Any]) -> list[str]:
    """The verification table as the console lines ``densafe run`` and ``verify`` print."""
    return [f"  {name:>3}: unsafe {c['n_unsafe']} (95% upper bound {c['unsafe_upper95']}), "
            f"clearance median {c['clearance_median']} worst {c['clearance_worst']}, goal "
            f"{c['goal_fraction']}, mean cost {c['mean_cost']}, left grid {c['n_left_grid']}"
            for name, c in verify_rows(ver)]


def markdown_table(ver: Mapping[str, Any]) -> list[str]:
    """The verification table as report.md's section (its heading and its table)."""
    keys = [k for k, _ in VERIFY_COLUMNS]
    lines = [
        f"## Verification: {ver['samples']} runs from phi_+, RK4 dt = {ver['dt']} s, "
        f"horizon {ver['horizon']} s",
        "",
        "| controller | " + " | ".join(h for _, h in VERIFY_COLUMNS) + " |",
        "|---|" + "---|" * len(VERIFY_COLUMNS),
    ]
    lines += [f"| {name} | " + " | ".join(c[k] for k in keys) + " |"
              for name, c in verify_rows(ver)]
    return lines


def goal_ok(ver: Mapping[str, Any], require_goal: float | None) -> bool:
    """``[verify] require_goal``: u* must reach the goal in at least that share of runs."""
    if require_goal is None:
        return True
    g = ver["controllers"]["u*"].get("goal_fraction")
    return g is not None and g >= require_goal


def edge_lines(ver: Mapping[str, Any]) -> list[str]:
    """The console warnings about runs of u* that left the grid's box (empty when none
    did): where they first left it, per axis and side, and the bounds to widen (those that
    some run crossed before it was in ``X_d``). Outside the box the policy table is only
    extrapolated, so the verification's verdict there rests on an input the synthesis never
    computed."""
    c = (ver.get("controllers") or {}).get("u*")
    if not c or not c.get("n_left_grid"):
        return []
    where = c.get("left_grid_where") or []
    parts = []
    for e in where:
        note = f"{e['unsafe']} unsafe"
        if e.get("unsafe_first"):
            note += f", {e['unsafe_first']} of them in X_d before they left"
        parts.append(f"axis {e['axis']} {'below lo' if e['side'] == 'lo' else 'above hi'}: "
                     f"{e['runs']} ({note})")
    widen = [e for e in where if e["runs"] > e.get("unsafe_first", 0)]
    line = (f"warning: {c['n_left_grid']} of {c['n_runs']} runs of u* left the grid's box"
            + (f" ({'; '.join(parts)})" if parts else ""))
    if widen:
        line += (", where the policy table is only extrapolated: widen "
                 + ", ".join(f"`grid.{e['side']}[{e['axis']}]`" for e in widen))
    elif where:
        line += ", each after it entered X_d inside the box (the box is not what failed them)"
    return [line]


def liveness_lines(ver: Mapping[str, Any], require_goal: float | None) -> list[str]:
    """The console warnings about liveness (empty when u* is live)."""
    live = (ver.get("liveness") or {}).get("u*")
    out = []
    if live and live.get("stalls"):
        where = ""
        if live.get("goal_where_nominal_safe") is not None:
            where = (f"; on the {live['n_nominal_safe']} runs where u0 stays safe u* reaches "
                     f"it in {100 * live['goal_where_nominal_safe']:.1f}% and u0 in "
                     f"{100 * live['nominal_goal_where_nominal_safe']:.1f}%")
        out.append(f"warning: {live['verdict']}: u* reaches the goal in "
                   f"{100 * live['goal_fraction']:.1f}% of the runs{where} (see README, "
                   "'Safe but stalls')")
    if not goal_ok(ver, require_goal):
        g = ver["controllers"]["u*"].get("goal_fraction")
        out.append(f"require_goal: u* reaches the goal in "
                   f"{'n/a' if g is None else f'{100 * g:.1f}%'} of the runs, below "
                   f"`verify.require_goal` = {require_goal:g}: exit 1")
    return out


def optimality_lines(opt: Mapping[str, Any]) -> list[str]:
    """The optimality report (``report["optimality"]``) as a Markdown table."""
    if not opt:
        return []
    def f(v: Any, spec: str = ".4g") -> str:
        return "n/a" if v is None else format(v, spec)

    gap = opt.get("gap")
    gap_s = "n/a" if gap is None else f"{100 * gap:.1f}%"
    return [
        "## Optimality (per start, in the grid's model)",
        "",
        "| cost of u* (model) | lower bound | gap | simulated cost of u* | unconstrained |",
        "|---|---|---|---|---|",
        f"| {f(opt.get('cost'))} | {f(opt.get('lower_bound'))} | "
        f"{gap_s} | "
        f"{f(opt.get('simulated_cost'))} | {f(opt.get('unconstrained'))} |",
        "",
        f"Bounded: {opt.get('bounds', '')}. Model: {opt.get('model', '')}. The simulated "
        "cost is the density method's own Monte Carlo estimate of the continuous closed "
        "loop (no bound applies to it).",
    ]


def report_md(report: Mapping[str, Any]) -> str:
    """``report.md``: the run's report (``report.json``'s document) in Markdown."""
    t = report["timings"]
    lines = [
        f"# densafe run {report['system']}",
        "",
        f"- converged: **{report['converged']}** ({report['message']})",
        f"- verified safe: **{report['verified_safe']}**; exit code {report['exit_code']}",
        f"- iterations: {report['iterations']}",
        f"- synthesis {t['synthesis']:.1f} s (HJB {t['hjb']:.1f} s, density "
        f"{t['density']:.1f} s), verification {t['verification']:.1f} s, total "
        f"{t['total']:.1f} s",
    ]
    checks = report.get("checks") or {}
    if checks:
        lines += ["", "| check | passed |", "|---|---|"]
        lines += [f"| {k} | {v.get('passed')} |" for k, v in checks.items()]
    ver = report.get("verification")
    if ver:
        lines += [""] + markdown_table(ver)
        edge = edge_lines(ver)
        if edge:
            lines += [""] + [e.replace("warning: ", "**Warning:** ", 1) for e in edge]
        if ver.get("robustness"):
            from densafe.robustness import robustness_lines

            lines += [""] + robustness_lines(ver["robustness"])
        live = (ver.get("liveness") or {}).get("u*")
        if live:
            flag = "**safe but stalls**" if live.get("verdict") == "safe but stalls" \
                else live.get("verdict")
            lines += ["", f"Liveness of u*: {flag} (goal in "
                      f"{100 * live['goal_fraction']:.1f}% of the runs"
                      + ("" if live.get("goal_where_nominal_safe") is None else
                         f"; {100 * live['goal_where_nominal_safe']:.1f}% against u0's "
                         f"{100 * live['nominal_goal_where_nominal_safe']:.1f}% on the "
                         f"{live['n_nominal_safe']} runs where u0 stays safe") + ")"]
    opt = report.get("optimality") or {}
    if opt:
        lines += [""] + optimality_lines(opt)
    lines += ["", "Figures: " + ", ".join(report.get("figures", [])), ""]
    return "\n".join(lines)


def summary(report: Mapping[str, Any], out_dir: str | Path) -> dict[str, Any]:
    """The JSON summary of a run that ``densafe run/verify --json`` prints on stdout.

    Keys: ``run_id``, ``system``, ``out``, ``exit_code``, ``converged``, ``verified_safe``,
    ``message``, ``iterations``, ``verification`` (per controller: ``n_runs``,
    ``n_unsafe``, ``unsafe_upper95``, ``clearance_worst``, ``goal_fraction``,
    ``mean_cost``), ``optimality`` (``cost``, ``lower_bound``, ``gap``), ``timings``,
    ``files`` (the figures and reports).
    """
    ver = report.get("verification") or {}
    keep = ("n_runs", "n_unsafe", "unsafe_upper95", "clearance_worst", "goal_fraction",
            "mean_cost")
    opt = report.get("optimality") or {}
    out = {
        "run_id": report.get("run_id"),
        "system": report.get("system"),
        "out": str(out_dir),
        "exit_code": report.get("exit_code"),
        "converged": report.get("converged"),
        "verified_safe": report.get("verified_safe"),
        "message": report.get("message"),
        "iterations": report.get("iterations"),
        "verification": {name: {k: r.get(k) for k in keep}
                         for name, r in (ver.get("controllers") or {}).items()},
        "optimality": {k: opt.get(k) for k in ("cost", "lower_bound", "gap")} if opt else None,
        "timings": report.get("timings"),
        "files": ["report.json", "report.md", "report.html", *report.get("figures", [])],
    }
    result: dict[str, Any] = _finite(json.loads(json.dumps(out, default=str)))
    return result


def _finite(v: Any) -> Any:
    """NaN and inf as None: the summary is strict JSON."""
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, dict):
        return {k: _finite(x) for k, x in v.items()}
    if isinstance(v, list):
        return [_finite(x) for x in v]
    return v
