"""The figures of a run: the slices, the trajectories, the convergence and the system's own.

:func:`write_figures` draws them from a run's result; :func:`representative_runs` simulates
the few runs of ``u*`` and ``u0`` that the trajectory figure (and a system's own figures)
show. Part of the application layer (:mod:`densafe.app` calls it); the drawing itself is
:mod:`densafe.plots`, which takes arrays.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from densafe.rundir import FIGURE_SUFFIXES, RUN_FILES, is_run_file
from densafe.scenario import ResolvedRun, Scenario
from densafe.synthesis import SynthesisResult
from densafe.systems import UserCodeError

__all__ = ["representative_runs", "write_figures", "N_SAMPLE_RUNS"]

N_SAMPLE_RUNS = 12  # trajectories per controller in the figure


def representative_runs(sc: Scenario, policy: Any, *, n_runs: int = N_SAMPLE_RUNS,
                        seed: int = 0, resolved: ResolvedRun | None = None
                        ) -> dict[str, Any]:
    """Recorded runs of ``u*`` and ``u0`` for the figures.

    ``resolved`` is the run's :meth:`Scenario.resolve` (default: resolved here).

    Returns
    -------
    dict
        ``t`` (T,); ``x_us``, ``x_u0`` (T, n): from the supply's mean; ``u_star`` (T, m):
        ``u*`` along its run and ``u0_along`` (T, m): ``u0`` along the run of ``u*``;
        ``samples_us``, ``samples_u0`` (T, n, N): ``N`` runs from ``phi_+``.
    """
    from densafe.verify import trajectories_many

    rr = sc.resolve() if resolved is None else resolved
    prob, g = rr.problem, rr.grid
    u0 = sc.nominal()
    v = sc.verify
    mean = np.asarray(sc.supply_table["mean"], dtype=float)[:, None]
    x0 = np.concatenate([mean, prob.supply.sample(n_runs, np.random.default_rng(seed))], axis=1)
    # both controllers' runs in one batch (each the same bits as its own call)
    t, ((xs, us), (x0s, _)) = trajectories_many(prob, [policy, u0], x0, dt=v.dt,
                                                horizon=v.horizon, grid=g,
                                                clip_input=v.clip_input)
    along = np.full_like(us[:, :, 0], np.nan)
    ok = np.all(np.isfinite(xs[:, :, 0]), axis=1)
    if ok.any():
        raw = np.asarray(u0(xs[ok, :, 0].T), dtype=float).reshape(us.shape[1], -1)
        along[ok] = np.clip(raw, prob.u_lo[:, None], prob.u_hi[:, None]).T
    return {"t": t, "x_us": xs[:, :, 0], "x_u0": x0s[:, :, 0], "u_star": us[:, :, 0],
            "u0_along": along, "samples_us": xs[:, :, 1:], "samples_u0": x0s[:, :, 1:]}


def write_figures(rr: ResolvedRun, res: SynthesisResult, out: Path, fmt: str = "png"
                  ) -> list[str]:
    """Write a run's figures into ``out``: ``slices``, ``trajectories``, ``convergence``
    and the system's own (``figures(params, runs, out_dir)``), in the format ``fmt``.

    Returns
    -------
    list of str
        The figures' file names, in the order written.

    Raises
    ------
    UserCodeError
        The system's ``figures`` returned a name that is not a plain figure name of its
        own, or something that is not a matplotlib Figure.
    """
    from densafe import plots

    sc = rr.scenario
    g = res.grid
    n = g.ndim
    plane = sc.system.plot_axes(n)
    names = sc.system.state_names(n)
    mean = np.asarray(sc.supply_table["mean"], float)
    at = [int(i) for i in g.nearest_index(mean)]
    fields = {"value $V$": res.value, r"density $\rho_s$": res.density,
              r"multiplier $\sigma$": res.sigma}
    units = {"value $V$": "$V$: discounted cost (cost x s)",
             r"density $\rho_s$": r"$\rho_s$: discounted time per unit state volume",
             r"multiplier $\sigma$": r"$\sigma$: penalty added to $C$ (cost per s)"}
    for j in range(res.policy.shape[0]):
        key = f"policy $u^*_{j}$" if res.policy.shape[0] > 1 else "policy $u^*$"
        fields[key] = res.policy[j]
        units[key] = f"{key.split(' ', 1)[1]}: input (the system's units)"
    plots.plot_slices(g.axes, fields, res.danger, plane, names, out / f"slices.{fmt}", at=at,
                      maxed=[r"density $\rho_s$", r"multiplier $\sigma$"], units=units)
    runs = representative_runs(sc, res.controller(), resolved=rr)
    mask = plots._plane(res.danger.astype(float), plane, at, "max") > 0.5
    # the exact sets in the plane through the supply's mean (not the grid's nodes)
    dist = sc.system.distance(sc.params)
    goal = sc.system.goal(sc.params)
    exact = plots.plane_field(dist, g.lo, g.hi, plane, mean) if dist is not None else \
        plots.plane_field(sc.system.danger(sc.params), g.lo, g.hi, plane, mean, mask=True)
    goal_f = None if goal is None else plots.plane_field(goal, g.lo, g.hi, plane, mean,
                                                         mask=True)
    others = [k for k in range(n) if k not in plane]
    where = (" at " + ", ".join(f"{names[k]} = {mean[k]:.3g}" for k in others)) if others \
        else ""
    plots.plot_trajectories(
        {"safe $u^*$": runs["samples_us"], "nominal $u_0$": runs["samples_u0"]}, plane, names,
        out / f"trajectories.{fmt}", danger=(g.axes[plane[0]], g.axes[plane[1]], mask),
        title=f"{sc.name}: runs from $\\phi_+$ (danger set{where})",
        danger_field=exact, goal_field=goal_f)
    plots.plot_history(res.history, out / f"convergence.{fmt}", tol=sc.synthesis.tol,
                       eps=sc.synthesis.eps)
    files = [f"slices.{fmt}", f"trajectories.{fmt}", f"convergence.{fmt}"]
    extra: dict[str, Any] = sc.system.figures(sc.params, runs, out)
    for fname, fig in extra.items():
        if not (is_run_file(fname) and fname not in RUN_FILES and fname not in files):
            raise UserCodeError(sc.system.file, "figures(params, runs, out_dir)", ValueError(
                f"it returned the file name {fname!r}: a figure needs a plain file name of "
                f"its own ending in {', '.join(FIGURE_SUFFIXES)}"))
        if not callable(getattr(fig, "savefig", None)):
            raise UserCodeError(sc.system.file, "figures(params, runs, out_dir)", TypeError(
                f"it returned {type(fig).__name__} for {fname!r}, not a matplotlib Figure"))
        fname = str(Path(fname).with_suffix(f".{fmt}"))
        plots.save_figure(fig, out / fname)
        files.append(fname)
    return files
