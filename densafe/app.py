"""The Segway application of Sec. V, end to end: what ``densafe segway`` and ``densafe verify``
run. The library does the work; this module wires scenario, synthesis, verification, files
and figures together and prints a short summary.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from densafe.io import atomic_write_json, atomic_write_text
from densafe.scenario import SegwayScenario, load_scenario
from densafe.synthesis import SafeControlProblem, SynthesisResult, load, synthesize

__all__ = ["segway_problem", "run_segway", "run_verify", "representative_runs"]


def segway_problem(sc: SegwayScenario) -> SafeControlProblem:
    """The safe control problem (14) of a Segway scenario (eqs. 24-27)."""
    lo, hi = sc.input_box()
    margin = sc.danger.margin
    return SafeControlProblem(
        dynamics=sc.dynamics(),
        cost=sc.cost(),
        kappa=sc.synthesis.kappa,
        u_lo=lo,
        u_hi=hi,
        danger=lambda x: sc.in_danger(x, margin=margin),
        supply=sc.supply(),
        # where the scenario was read from is not part of the problem
        parameters={k: v for k, v in sc.to_json_dict().items() if k != "source"},
    )


def _density_options(sc: SegwayScenario, density: str) -> dict[str, Any]:
    if density != "kde":
        return {}
    g = sc.grid()
    return {
        "n_trajectories": sc.synthesis.N,
        "t_s": sc.synthesis.t_s,
        "bandwidth": sc.synthesis.bandwidth * g.spacing,
    }


def representative_runs(sc: SegwayScenario, policy: Any, *, dt: float = 1e-3,
                        horizon: float | None = None) -> dict[str, np.ndarray]:
    """Closed loops of ``u0`` and ``u*`` from the supply's mean, for Figs. 4 and 6."""
    from densafe.density import rollout
    from densafe.density.rollout import closed_loop

    T = sc.horizon if horizon is None else horizon
    lo, hi = sc.input_box()
    u0 = sc.legacy_controller()
    x0 = np.asarray(sc.supply_config.mu, dtype=float)[:, None]
    n = int(round(T / dt))
    keep = 10

    def legacy(x: np.ndarray) -> np.ndarray:
        return np.clip(u0(x), lo[0], hi[0])

    r0 = rollout(closed_loop(sc.dynamics(), legacy), x0, t_s=dt, n_steps=n, record_every=keep)
    rs = rollout(closed_loop(sc.dynamics(), policy), x0, t_s=dt, n_steps=n, record_every=keep)
    xs = rs.states[:, :, 0]
    return {
        "t": rs.times,
        "x_u0": r0.states[:, :, 0],
        "x_us": xs,
        "u_star": np.asarray(policy(xs.T))[0],
        "u0_along": legacy(xs.T)[0],
    }


def _figures(sc: SegwayScenario, res: SynthesisResult, out: Path) -> list[str]:
    from densafe import plots

    runs = representative_runs(sc, res.controller())
    plots.plot_segway_paths(sc, runs["t"], runs["x_u0"], runs["x_us"], out / "fig4_paths.png")
    plots.plot_segway_inputs(runs["t"], runs["u_star"], runs["u0_along"], out / "fig6_inputs.png")
    plots.plot_slices(res, out / "slices.png")
    plots.plot_history(res.history, out / "convergence.png")
    return ["fig4_paths.png", "fig6_inputs.png", "slices.png", "convergence.png"]


def _verification(sc: SegwayScenario, res: SynthesisResult, samples: int,
                  seed: int) -> dict[str, Any]:
    from densafe.verify import verify

    rep = verify(sc, {"u*": res.controller()}, samples=samples, seed=seed, dt=sc.verify.dt)
    return rep.to_dict()


def _report_md(report: dict[str, Any]) -> str:
    lines = [
        "# densafe segway",
        "",
        f"- converged: **{report['converged']}** ({report['message']})",
        f"- iterations: {report['iterations']}; final density excess in X_d: "
        f"{report['final_excess']:.3g}",
        f"- synthesis time: {report['timings']['synthesis']:.1f} s "
        f"(HJB {report['timings']['hjb']:.1f} s, density {report['timings']['density']:.1f} s)",
    ]
    ver = report.get("verification")
    if ver:
        c = ver["controllers"]
        lines += [
            "",
            f"## Verification: {ver['samples']} runs from phi_+, RK4 dt = {ver['dt']} s, "
            f"{ver['horizon']} s",
            "",
            "| controller | unsafe | 95% upper bound | mean cost | closest approach (m) | "
            "reached s_des |",
            "|---|---|---|---|---|---|",
        ]
        for name, r in c.items():
            lines.append(
                f"| {name} | {r['n_unsafe']}/{r['n_runs']} | {r['unsafe_upper95']:.2e} | "
                f"{r['mean_cost']:.3g} | {r['closest_approach']:+.4f} | "
                f"{100 * r['frac_reached']:.1f}% |"
            )
    lines += ["", "Figures: " + ", ".join(report.get("figures", [])), ""]
    return "\n".join(lines)


def run_segway(*, config: str | Path | None = None, out: str | Path = "out/segway",
               density: str | None = None, seed: int | None = None,
               resume: str | Path | None = None, progress: bool = True,
               verify_samples: int | None = None) -> int:
    """``densafe segway``: Algorithm 1 on the Segway, then files, figures and verification."""
    t0 = time.perf_counter()
    out_dir = Path(resume if resume is not None else out)
    if resume is not None and config is None:
        # continue the very problem the interrupted run solved
        sc = _saved_scenario(out_dir)
    else:
        sc = load_scenario(config)
    dens = density or "kde"
    if dens not in ("kde", "adjoint"):
        raise ValueError(f"`--density` must be kde or adjoint, got {dens!r}")
    sd = sc.synthesis.seed if seed is None else int(seed)
    if resume is not None and not (out_dir / "checkpoint.npz").exists():
        raise FileNotFoundError(f"--resume {out_dir}: no checkpoint.npz there")
    grid = sc.grid()
    problem = segway_problem(sc)
    out_dir.mkdir(parents=True, exist_ok=True)
    scen = sc.to_json_dict() | {"config": sc.to_toml_dict()}
    atomic_write_json(out_dir / "scenario.json", scen)
    print(f"densafe segway: grid {grid.shape} ({grid.size} nodes), density = {dens}, "
          f"seed = {sd}, out = {out_dir}")
    res = synthesize(
        problem, grid, density=dens, alpha=sc.synthesis.alpha, rho_max=sc.synthesis.rho_max,
        eps=sc.synthesis.eps, max_iter=sc.synthesis.max_iter,
        density_options=_density_options(sc, dens), seed=sd, checkpoint_dir=out_dir,
        checkpoint_every=5, resume=resume is not None, progress=progress,
    )
    t_syn = time.perf_counter() - t0
    res.save(out_dir / "result.npz")
    print(res.message)
    figures = _figures(sc, res, out_dir)
    n_ver = sc.verify.samples if verify_samples is None else verify_samples
    print(f"verifying u* and u0 on {n_ver} runs from phi_+ (RK4, dt = {sc.verify.dt} s) ...")
    ver = _verification(sc, res, n_ver, sc.verify.seed)
    atomic_write_json(out_dir / "verify.json", ver)
    last = res.history[-1]
    report = {
        "converged": res.converged,
        "message": res.message,
        "iterations": res.iterations,
        "final_excess": last["excess"],
        "cost_u_star_grid": last["dual_cost"],
        "density": dens,
        "seed": sd,
        "timings": {"synthesis": t_syn, "hjb": res.timings["hjb"],
                    "density": res.timings["density"], "total": time.perf_counter() - t0},
        "verification": ver,
        "figures": figures,
    }
    atomic_write_json(out_dir / "report.json", report)
    atomic_write_text(out_dir / "report.md", _report_md(report))
    _print_verification(ver)
    print(f"wrote {out_dir}/result.npz, scenario.json, report.json, report.md and "
          f"{len(figures)} figures in {time.perf_counter() - t0:.0f} s")
    return 0 if res.converged else 1


def _print_verification(ver: dict[str, Any]) -> None:
    for name, r in ver["controllers"].items():
        print(f"  {name:>3}: unsafe {r['n_unsafe']}/{r['n_runs']} "
              f"(95% upper bound {r['unsafe_upper95']:.2e}), mean cost {r['mean_cost']:.3g}, "
              f"closest approach {r['closest_approach']:+.4f} m, "
              f"reached s_des {100 * r['frac_reached']:.1f}%")


def _saved_scenario(d: Path) -> SegwayScenario:
    scen_path = d / "scenario.json"
    if not scen_path.exists():
        raise FileNotFoundError(f"{d}: no scenario.json (run `densafe segway --out {d}` first)")
    return SegwayScenario.from_dict(json.loads(scen_path.read_text())["config"], str(scen_path))


def run_verify(directory: str | Path, *, samples: int = 10_000, seed: int = 1,
               progress: bool = True) -> int:
    """``densafe verify DIR``: Monte Carlo check of the saved ``u*`` against ``u0``."""
    d = Path(directory)
    sc = _saved_scenario(d)
    res = load(d / "result.npz")
    print(f"densafe verify: {samples} runs from phi_+ under u* and u0 (RK4, dt = {sc.verify.dt} "
          f"s, {sc.horizon} s)")
    ver = _verification(sc, res, samples, seed)
    atomic_write_json(d / "verify.json", ver)
    rp = d / "report.json"
    if rp.exists():
        report = json.loads(rp.read_text())
        report["verification"] = ver
        atomic_write_json(rp, report)
        atomic_write_text(d / "report.md", _report_md(report))
    _print_verification(ver)
    us = ver["controllers"]["u*"]
    return 0 if us["n_unsafe"] == 0 else 1
