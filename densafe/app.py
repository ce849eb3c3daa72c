"""The application layer: what ``densafe run``, ``densafe verify`` and ``densafe toy`` do.

The library does the work; this module wires a scenario to the synthesis, the Monte Carlo
check, the files and the figures, for any system, and prints a short summary. The library
never imports this module.

A run's folder holds ``result.npz`` (``axis_k``, ``periodic``, ``policy`` of shape
``(m, *grid)``, ``value``, ``density``, ``sigma``, ``danger``) with its ``result.json``,
``scenario.json`` (the resolved scenario), ``report.json``/``report.md``, ``verify.json``
and the figures.
"""

from __future__ import annotations

import json
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from densafe.io import atomic_savez, atomic_write_json, atomic_write_text
from densafe.policy import GridPolicy
from densafe.scenario import Scenario, load_scenario
from densafe.synthesis import SynthesisResult, load, synthesize

__all__ = ["EXIT_OK", "EXIT_FAILED", "EXIT_BAD_INPUT", "run", "run_verify", "verify_scenario",
           "representative_runs", "ToyResult", "run_toy"]

Array = NDArray[np.float64]
EXIT_OK, EXIT_FAILED, EXIT_BAD_INPUT = 0, 1, 2
N_SAMPLE_RUNS = 12  # trajectories per controller in the figure


# ---------------------------------------------------------------------- synthesis
def _synthesize(sc: Scenario, problem: Any, out_dir: Path, resume: bool,
                progress: bool) -> SynthesisResult:
    """The one place that calls Algorithm 1 (the scenario's [synthesis] is its settings)."""
    return synthesize(problem, sc.grid(), sc.synthesis, density_options=sc.density_options(),
                      checkpoint_dir=out_dir, resume=resume, progress=progress)


# ---------------------------------------------------------------------- verification
def verify_scenario(sc: Scenario, policy: Any, *, samples: int | None = None,
                    seed: int | None = None, progress: bool = True) -> dict[str, Any]:
    """Monte Carlo check of ``u*`` (``policy``) and ``u0`` under the scenario's [verify]."""
    from densafe.verify import verify

    v = sc.verify
    prob = sc.problem()
    rep = verify(
        prob, {"u*": policy}, samples=v.samples if samples is None else int(samples),
        seed=v.seed if seed is None else int(seed), dt=v.dt, horizon=v.horizon,
        grid=sc.grid(), nominal=sc.nominal(), danger=sc.system.danger(sc.params),
        distance=sc.system.distance(sc.params), goal=sc.system.goal(sc.params),
        goal_mode=sc.system.goal_mode, compiled=sc.system.compiled(sc.params),
        clip_input=v.clip_input, chunk=v.chunk, progress=progress,
    )
    return rep.to_dict()


def _fmt(v: Any, spec: str) -> str:
    return "n/a" if v is None else format(v, spec)


def _verify_lines(ver: dict[str, Any]) -> list[str]:
    out = []
    for name, r in ver["controllers"].items():
        out.append(
            f"  {name:>3}: unsafe {r['n_unsafe']}/{r['n_runs']} (95% upper bound "
            f"{r['unsafe_upper95']:.2e}), clearance median {_fmt(r['clearance_median'], '+.4f')}"
            f" worst {_fmt(r['clearance_worst'], '+.4f')}, goal "
            f"{_fmt(None if r['goal_fraction'] is None else 100 * r['goal_fraction'], '.1f')}%"
            f", mean cost {r['mean_cost']:.3g}, left grid {r['n_left_grid']}")
    return out


def _verify_table(ver: dict[str, Any]) -> list[str]:
    lines = [
        f"## Verification: {ver['samples']} runs from phi_+, RK4 dt = {ver['dt']} s, "
        f"horizon {ver['horizon']} s",
        "",
        "| controller | unsafe | 95% upper bound | clearance median | clearance worst | "
        "goal | mean cost | left grid |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, r in ver["controllers"].items():
        goal = r["goal_fraction"]
        lines.append(
            f"| {name} | {r['n_unsafe']}/{r['n_runs']} | {r['unsafe_upper95']:.2e} | "
            f"{_fmt(r['clearance_median'], '+.4f')} | {_fmt(r['clearance_worst'], '+.4f')} | "
            f"{_fmt(None if goal is None else 100 * goal, '.1f')}% | {r['mean_cost']:.3g} | "
            f"{r['n_left_grid']} |")
    return lines


def _report_md(report: dict[str, Any]) -> str:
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
        lines += [""] + _verify_table(ver)
    lines += ["", "Figures: " + ", ".join(report.get("figures", [])), ""]
    return "\n".join(lines)


def _exit_code(converged: bool, ver: dict[str, Any]) -> int:
    safe = ver["controllers"]["u*"]["n_unsafe"] == 0
    return EXIT_OK if converged and safe else EXIT_FAILED


# ---------------------------------------------------------------------- figures
def representative_runs(sc: Scenario, policy: Any, *, n_runs: int = N_SAMPLE_RUNS,
                        seed: int = 0) -> dict[str, Any]:
    """Recorded runs of ``u*`` and ``u0`` for the figures.

    Returns
    -------
    dict
        ``t`` (T,); ``x_us``, ``x_u0`` (T, n): from the supply's mean; ``u_star`` (T, m):
        ``u*`` along its run and ``u0_along`` (T, m): ``u0`` along the run of ``u*``;
        ``samples_us``, ``samples_u0`` (T, n, N): ``N`` runs from ``phi_+``.
    """
    from densafe.verify import trajectories

    prob = sc.problem()
    u0 = sc.nominal()
    v = sc.verify
    g = sc.grid()
    mean = np.asarray(sc.supply_table["mean"], dtype=float)[:, None]
    x0 = np.concatenate([mean, prob.supply.sample(n_runs, np.random.default_rng(seed))], axis=1)
    t, xs, us = trajectories(prob, policy, x0, dt=v.dt, horizon=v.horizon, grid=g,
                             clip_input=v.clip_input)
    _, x0s, _ = trajectories(prob, u0, x0, dt=v.dt, horizon=v.horizon, grid=g,
                             clip_input=v.clip_input)
    along = np.full_like(us[:, :, 0], np.nan)
    ok = np.all(np.isfinite(xs[:, :, 0]), axis=1)
    if ok.any():
        raw = np.asarray(u0(xs[ok, :, 0].T), dtype=float).reshape(us.shape[1], -1)
        along[ok] = np.clip(raw, prob.u_lo[:, None], prob.u_hi[:, None]).T
    return {"t": t, "x_us": xs[:, :, 0], "x_u0": x0s[:, :, 0], "u_star": us[:, :, 0],
            "u0_along": along, "samples_us": xs[:, :, 1:], "samples_u0": x0s[:, :, 1:]}


def _figures(sc: Scenario, res: SynthesisResult, out: Path) -> list[str]:
    from densafe import plots

    g = res.grid
    n = g.ndim
    plane = sc.system.plot_axes(n)
    names = sc.system.state_names(n)
    at = [int(i) for i in g.nearest_index(np.asarray(sc.supply_table["mean"], float))]
    fields = {"value $V$": res.value, r"density $\rho_s$": res.density,
              r"multiplier $\sigma$": res.sigma}
    for j in range(res.policy.shape[0]):
        fields[f"policy $u^*_{j}$" if res.policy.shape[0] > 1 else "policy $u^*$"] = \
            res.policy[j]
    plots.plot_slices(g.axes, fields, res.danger, plane, names, out / "slices.png", at=at,
                      maxed=[r"density $\rho_s$", r"multiplier $\sigma$"])
    runs = representative_runs(sc, res.controller())
    mask = plots._plane(res.danger.astype(float), plane, at, "max") > 0.5
    plots.plot_trajectories(
        {"safe $u^*$": runs["samples_us"], "nominal $u_0$": runs["samples_u0"]}, plane, names,
        out / "trajectories.png", danger=(g.axes[plane[0]], g.axes[plane[1]], mask),
        title=f"{sc.name}: runs from $\\phi_+$ (danger set shaded, projected)")
    plots.plot_history(res.history, out / "convergence.png")
    files = ["slices.png", "trajectories.png", "convergence.png"]
    extra: dict[str, Any] = sc.system.figures(sc.params, runs, out)
    for fname, fig in extra.items():
        plots.save_figure(fig, out / fname)
        files.append(fname)
    return files


# ---------------------------------------------------------------------- run
def run(scenario: str | Path | Scenario, out: str | Path, *, overrides: Sequence[str] = (),
        resume: bool = False, progress: bool = True, figures: bool = True,
        verify_samples: int | None = None) -> int:
    """``densafe run``: Algorithm 1 on a scenario, then verification, files and figures.

    Parameters
    ----------
    scenario : str, path or Scenario
        A shipped name, a TOML file or a loaded scenario.
    out : path
        The run's folder (created).
    overrides : sequence of str
        ``section.key=value`` (as ``--set``).
    resume : bool
        Continue from the checkpoint in ``out``.

    Returns
    -------
    int
        0 converged and verified safe; 1 not converged or some ``u*`` run unsafe.
        Bad input raises ValueError (the CLI's exit code 2).
    """
    t0 = time.perf_counter()
    sc = scenario if isinstance(scenario, Scenario) else load_scenario(scenario, overrides)
    out_dir = Path(out)
    if out_dir.exists() and not out_dir.is_dir():
        raise ValueError(f"`--out` {out_dir} is a file, not a folder")
    if resume and not (out_dir / "checkpoint.npz").exists():
        raise FileNotFoundError(f"--resume: no checkpoint.npz in {out_dir}")
    problem = sc.problem()
    grid = sc.grid()
    out_dir.mkdir(parents=True, exist_ok=True)
    print(f"densafe run {sc.name}: grid {grid.shape} ({grid.size} nodes"
          f"{', periodic ' + str(list(grid.periodic)) if grid.any_periodic else ''}), "
          f"density = {sc.synthesis.density}, step = {sc.synthesis.step}, out = {out_dir}")
    res = _synthesize(sc, problem, out_dir, resume, progress)
    t_syn = time.perf_counter() - t0
    # the scenario and the result are written together, after the synthesis
    atomic_write_json(out_dir / "scenario.json", sc.to_dict())
    res.save(out_dir / "result.npz")
    print(res.message)
    figs = _figures(sc, res, out_dir) if figures else []
    t1 = time.perf_counter()
    n_ver = sc.verify.samples if verify_samples is None else verify_samples
    print(f"verifying u* and u0 on {n_ver} runs from phi_+ (RK4, dt = {sc.verify.dt} s, "
          f"{sc.verify.horizon} s) ...")
    ver = verify_scenario(sc, res.controller(), samples=n_ver, progress=progress)
    t_ver = time.perf_counter() - t1
    atomic_write_json(out_dir / "verify.json", ver)
    code = _exit_code(res.converged, ver)
    report = {
        "system": sc.name,
        "source": sc.source,
        "converged": res.converged,
        "verified_safe": ver["controllers"]["u*"]["n_unsafe"] == 0,
        "exit_code": code,
        "message": res.message,
        "iterations": res.iterations,
        "checks": res.checks,
        "final": res.history[-1] if res.history else {},
        "timings": {"synthesis": t_syn, "hjb": res.timings.get("hjb", 0.0),
                    "density": res.timings.get("density", 0.0), "verification": t_ver,
                    "total": time.perf_counter() - t0},
        "verification": ver,
        "figures": figs,
    }
    atomic_write_json(out_dir / "report.json", report)
    atomic_write_text(out_dir / "report.md", _report_md(report))
    print("\n".join(_verify_lines(ver)))
    print(f"wrote {out_dir}: result.npz, scenario.json, report.json, report.md, verify.json "
          f"and {len(figs)} figures in {time.perf_counter() - t0:.0f} s; exit {code}")
    return code


def run_verify(directory: str | Path, *, samples: int | None = None, seed: int | None = None,
               progress: bool = True) -> int:
    """``densafe verify DIR``: the Monte Carlo check of a saved run, for any system.

    Returns 0 when no ``u*`` run was unsafe, 1 otherwise.
    """
    d = Path(directory)
    scen = d / "scenario.json"
    if not scen.exists():
        raise FileNotFoundError(f"{d}: no scenario.json (run `densafe run SCENARIO --out {d}` "
                                "first)")
    sc = load_scenario(scen)
    res = load(d / "result.npz")
    if res.parameters and json.loads(json.dumps(res.parameters)) != json.loads(
            json.dumps(sc.to_dict())):
        raise ValueError(f"{d}: result.npz was not computed for the scenario.json beside it")
    if res.grid.shape != sc.grid().shape:
        raise ValueError(f"{d}: result.npz's grid {res.grid.shape} is not scenario.json's "
                         f"{sc.grid().shape}")
    n = sc.verify.samples if samples is None else samples
    print(f"densafe verify {sc.name}: {n} runs from phi_+ under u* and u0 (RK4, dt = "
          f"{sc.verify.dt} s, {sc.verify.horizon} s)")
    ver = verify_scenario(sc, GridPolicy(res.grid, res.policy), samples=samples, seed=seed,
                          progress=progress)
    atomic_write_json(d / "verify.json", ver)
    rp = d / "report.json"
    if rp.exists():
        report = json.loads(rp.read_text())
        report["verification"] = ver
        report["verified_safe"] = ver["controllers"]["u*"]["n_unsafe"] == 0
        report["exit_code"] = _exit_code(bool(report.get("converged")), ver)
        atomic_write_json(rp, report)
        atomic_write_text(d / "report.md", _report_md(report))
    print("\n".join(_verify_lines(ver)))
    return EXIT_OK if ver["controllers"]["u*"]["n_unsafe"] == 0 else EXIT_FAILED


# ---------------------------------------------------------------------- the toy (Fig. 3)
@dataclass
class ToyResult:
    """Everything :func:`run_toy` computed.

    Attributes
    ----------
    grid : Grid
    results : dict of str to DensityResult
        Keyed ``"kde"``, ``"characteristics"``, ``"adjoint"``.
    differences : dict of (str, str) to (float, float)
        ``(a, b) -> (relative L1, relative max)`` of ``a`` against ``b``.
    expected_mass : float
        ``Phi_+ / kappa``.
    npz_path, png_path : Path
    seconds : float
    """

    grid: Any
    results: dict[str, Any]
    differences: dict[tuple[str, str], tuple[float, float]]
    expected_mass: float
    npz_path: Path
    png_path: Path | None
    seconds: float
    settings: dict[str, object] = field(default_factory=dict)

    @property
    def rho_kde(self) -> Array:
        return np.asarray(self.results["kde"].density)

    @property
    def rho_ode(self) -> Array:
        return np.asarray(self.results["characteristics"].density)

    @property
    def rho_adjoint(self) -> Array:
        return np.asarray(self.results["adjoint"].density)

    def summary(self) -> str:
        """A short human-readable report (what ``densafe toy`` prints)."""
        lines = [f"toy example (Fig. 3): grid {self.grid.shape}, Phi_+/kappa = "
                 f"{self.expected_mass:.6g}"]
        for name, r in self.results.items():
            lines.append(
                f"  {name:16s} mass {r.total_mass:.6g} ({100 * r.mass_error:+.3f}% vs "
                f"Phi_+/kappa)  {r.timings.get('total', float('nan')):.2f} s")
        for (a, b), (l1, mx) in self.differences.items():
            lines.append(f"  {a} vs {b}: relative L1 {100 * l1:.3f}%, relative max "
                         f"{100 * mx:.3f}%")
        png = f" and {self.png_path}" if self.png_path else ""
        lines.append(f"  wrote {self.npz_path}{png}")
        lines.append(f"  total {self.seconds:.1f} s")
        return "\n".join(lines)


def run_toy(out_dir: str | Path, *, samples: int | None = None, seed: int | None = 0,
            grid_n: int | None = None, bandwidth: float | None = None,
            t_s: float | None = None, plot: bool = True, progress: bool = True) -> ToyResult:
    """Fig. 3: ``rho_s`` of the toy system by KDE, characteristics and the adjoint.

    Writes ``toy.npz`` (``axis_0``, ``axis_1``, ``rho_kde``, ``rho_ode``, ``rho_adjoint``,
    indexed ``[i, j] = (axis_0[i], axis_1[j])``) and ``toy.png`` into ``out_dir``.
    """
    from densafe.density import density_adjoint, density_characteristics, density_kde
    from densafe.systems import toy

    samples = toy.DEFAULT_SAMPLES if samples is None else samples
    grid_n = toy.DEFAULT_GRID if grid_n is None else grid_n
    t_s = toy.DEFAULT_T_S if t_s is None else t_s
    if int(grid_n) != grid_n or grid_n < 3:
        raise ValueError(f"`grid_n` must be an integer >= 3, got {grid_n!r}")
    if int(samples) != samples or samples < 1:
        raise ValueError(f"`samples` must be a positive integer, got {samples!r}")
    t0 = time.perf_counter()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    grid = toy.toy_grid(int(grid_n))
    supply = toy.toy_supply()
    kappa = toy.KAPPA_TOY
    res: dict[str, Any] = {}
    res["kde"] = density_kde(grid, toy.toy_closed_loop, None, supply, kappa,
                             n_trajectories=int(samples), t_s=t_s, bandwidth=bandwidth,
                             rng=seed, progress=progress)
    res["characteristics"] = density_characteristics(
        grid, toy.toy_closed_loop, None, supply, kappa, dt=0.05,
        divergence=toy.toy_divergence)
    res["adjoint"] = density_adjoint(grid, toy.toy_closed_loop, None, supply, kappa)
    ode = res["characteristics"].density
    diffs = {
        ("kde", "characteristics"): toy.compare(res["kde"].density, ode),
        ("adjoint", "characteristics"): toy.compare(res["adjoint"].density, ode),
        ("kde", "adjoint"): toy.compare(res["kde"].density, res["adjoint"].density),
    }
    npz = out / "toy.npz"
    atomic_savez(npz, axis_0=grid.axes[0], axis_1=grid.axes[1], rho_kde=res["kde"].density,
                 rho_ode=ode, rho_adjoint=res["adjoint"].density)
    result = ToyResult(
        grid=grid, results=res, differences=diffs, expected_mass=supply.total / kappa,
        npz_path=npz, png_path=None, seconds=0.0,
        settings={"samples": samples, "seed": seed, "grid_n": grid_n,
                  "bandwidth": np.asarray(res["kde"].info["bandwidth"]).tolist(), "t_s": t_s})
    if plot:
        from densafe.plots import plot_toy

        result.png_path = out / "toy.png"
        plot_toy(grid.axes, ode, res["kde"].density, res["adjoint"].density, result.png_path)
    result.seconds = time.perf_counter() - t0
    return result
