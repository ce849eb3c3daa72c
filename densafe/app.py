"""The application layer: what ``densafe run`` and ``densafe verify`` do.

The library does the work; this module is the orchestration: it wires a scenario to the
synthesis, the Monte Carlo check, the run folder, the report and the figures, for any
system, and prints a short summary. The library never imports this module.

Its parts, one module per concern:

- :mod:`densafe.rundir`: the run folder (lock, manifest, staging and the move into place);
- :mod:`densafe.report`: the report, one table rendered for the console, report.md and
  report.html, and the JSON summary;
- :mod:`densafe.figures`: the figures and the representative runs they draw;
- :mod:`densafe.toy`: ``densafe toy`` (Fig. 3).

A run's folder holds one run's files, written together after the synthesis and the
verification: ``result.npz`` (``axis_k``, ``periodic``, ``policy`` of shape
``(m, *grid)``, ``value``, ``density``, ``sigma``, ``danger``) with its ``result.json``,
``scenario.json`` (the resolved scenario), ``verify.json``, ``report.json``/``report.md``
and the figures; the JSON files carry the run id (``scenario.json`` also the sha256 of the
system module's source, ``system_sha256``), and ``run.json``, written last, holds the run id
and the sha256 of every file of the set. ``checkpoint.npz`` is the latest synthesis'
checkpoint (for ``--resume``), not part of the set. ``.densafe.lock`` is the folder's lock:
one ``densafe run`` or ``verify`` at a time. ``report.json`` also records ``versions``
(:func:`densafe.versions`: densafe, Python, numpy, scipy, numba, the platform).

A run is resolved once (:meth:`densafe.scenario.Scenario.resolve`: the problem, the grid
and the compiled system), and the resolved parts are passed down to the checks, the
synthesis, the verification and the figures.
"""

from __future__ import annotations

import json
import re
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from densafe._version import versions
from densafe.errors import (
    EXIT_BAD_INPUT,
    EXIT_FAILED,
    EXIT_INTERRUPTED,
    EXIT_OK,
    InvalidInput,
)
from densafe.figures import representative_runs, write_figures
from densafe.io import (
    MANIFEST,
    atomic_write_json,
    atomic_write_text,
    read_manifest,
    remove_orphans,
    sha256_file,
)
from densafe.policy import GridPolicy
from densafe.report import console_lines, edge_lines, goal_ok, liveness_lines, report_md
from densafe.resources import check_memory, hjb_bytes
from densafe.rundir import (
    RUN_FILES,
    STAGING_PREFIX,
    FolderBusyError,
    _check_out,
    _commit,
    _drop_staging,
    _manifest_doc,
    _new_run_id,
    _old_files,
    _read_json,
    _stage,
    folder_lock,
    is_run_file,
    recover_staging,
)
from densafe.scenario import SYSTEM_SHA256_KEY, ResolvedRun, Scenario, load_scenario
from densafe.signals import SignalInterrupt, check_interrupt
from densafe.synthesis import CHECKPOINT, SynthesisResult, checkpoint_state, load, synthesize
from densafe.systems import file_sha256, shipped_source

__all__ = ["EXIT_OK", "EXIT_FAILED", "EXIT_BAD_INPUT", "EXIT_INTERRUPTED", "run", "run_verify",
           "verify_scenario", "runtime_policy", "representative_runs", "folder_lock",
           "read_manifest", "FolderBusyError", "Interrupted"]

#: States the two definitions of X_d are cross-checked on, besides the grid nodes: this many
#: from the supply and as many uniform in the grid's box.
DANGER_CHECK_SAMPLES = 2000


# ---------------------------------------------------------------------- synthesis
BACKENDS = ("serial", "petsc")


def _mpi_rank(backend: str) -> int:
    """This process's MPI rank under ``backend="petsc"`` (0 for the serial backend)."""
    if backend == "serial":
        return 0
    from densafe.backends.petsc import import_petsc

    _, mpi = import_petsc()
    return int(mpi.COMM_WORLD.Get_rank())


def _synthesize(rr: ResolvedRun, out_dir: Path, resume: bool, progress: bool,
                backend: str = "serial") -> SynthesisResult:
    """The one place that calls Algorithm 1 (the scenario's [synthesis] is its settings).

    ``backend="petsc"`` runs :func:`densafe.backends.petsc.synthesize_petsc` on the ranks
    of ``mpiexec`` (no checkpoints there); rank 0 gets the gathered result.
    """
    sc = rr.scenario
    if backend == "petsc":
        from densafe.backends.petsc import synthesize_petsc

        result: SynthesisResult = synthesize_petsc(rr.problem, rr.grid, sc.synthesis,
                                density_options=sc.density_options(), root=0,
                                progress=progress and _mpi_rank(backend) == 0)
        return result
    opts = dict(sc.density_options())
    if sc.synthesis.density == "kde" and rr.compiled is not None:
        opts.setdefault("compiled", rr.compiled)  # the fused rollout engine (same states)
    engine = None
    if sc.synthesis.primal == "semi-lagrangian":
        from densafe.sl_engine import SemiLagrangianEngine

        # the compiled path kernel where the system has compiled parts
        engine = SemiLagrangianEngine(rr.problem, rr.grid, cfl=float(sc.synthesis.primal_cfl),
                                      compiled=rr.compiled)
    return synthesize(rr.problem, rr.grid, sc.synthesis, density_options=opts,
                      checkpoint_dir=out_dir, resume=resume, progress=progress, engine=engine)


# ---------------------------------------------------------------------- verification
def verify_scenario(sc: Scenario, policy: Any, *, samples: int | None = None,
                    seed: int | None = None, progress: bool = True,
                    resolved: ResolvedRun | None = None) -> dict[str, Any]:
    """Monte Carlo check of ``u*`` (``policy``) and ``u0`` under the scenario's [verify].

    A :class:`GridPolicy` ``policy`` runs in its own ``mode``, recorded as
    ``"runtime_policy"`` in the returned dict (verify.json). ``resolved`` is the run's
    :meth:`Scenario.resolve` (default: resolved here); ``samples`` and ``seed`` replace
    the scenario's ``verify.samples`` and ``verify.seed``."""
    from densafe.verify import verify

    rr = sc.resolve() if resolved is None else resolved
    rep = verify(
        rr.problem, {"u*": policy}, settings=sc.verify,
        samples=None if samples is None else int(samples),
        seed=None if seed is None else int(seed),
        grid=rr.grid, nominal=sc.nominal(), danger=sc.system.danger(sc.params),
        distance=sc.system.distance(sc.params), goal=sc.system.goal(sc.params),
        goal_mode=sc.system.goal_mode, compiled=rr.compiled, progress=progress,
    )
    out = rep.to_dict()
    if isinstance(policy, GridPolicy):
        out["runtime_policy"] = policy.describe()
    return out


def runtime_policy(sc: Scenario) -> dict[str, Any]:
    """The scenario's ``[verify] policy_mode`` / ``policy_jump`` as ``result.json`` records
    them (:attr:`densafe.SynthesisResult.runtime_policy`)."""
    v = sc.verify
    return {"mode": v.policy_mode, "jump": v.policy_jump if v.policy_mode == "commit" else None}


def _exit_code(converged: bool, ver: dict[str, Any], require_goal: float | None = None) -> int:
    safe = ver["controllers"]["u*"]["n_unsafe"] == 0
    return EXIT_OK if converged and safe and goal_ok(ver, require_goal) else EXIT_FAILED


# ---------------------------------------------------------------------- the checks
class Interrupted(KeyboardInterrupt):
    """Ctrl-C or SIGTERM during a run; the message says where the checkpoint is."""


def _check_sizes(rr: ResolvedRun, samples: int) -> None:
    """Fail fast on the verification's size (steps per run, run-steps, memory)."""
    from densafe.verify import check_size

    sc, g = rr.scenario, rr.grid
    m = len(rr.problem.u_lo)
    check_size(samples, g.ndim, m, dt=sc.verify.dt, horizon=sc.verify.horizon,
               chunk=sc.verify.chunk)
    # Algorithm 1's arrays (as synthesize() checks), before the model checks on the grid
    check_memory(hjb_bytes(g.size, g.ndim, m) + (12 + 2 * m) * 8 * g.size,
                 f"Algorithm 1 on a grid of {g.size:,} nodes {g.shape}")
    # Algorithm 1's trajectory check holds all its runs at once: states, RK4 stages, input
    n_check = int(sc.synthesis.check_trajectories)
    check_memory(8.0 * n_check * (6 * g.ndim + m + 2),
                 f"`synthesis.check_trajectories` = {n_check} runs of the trajectory check")


def _check_resume_source(sc: Scenario, ck: Path) -> None:
    """``--resume`` continues a checkpoint only with the system source it was written with
    (the sha256 of the system module, a shipped module's too), naming the file if not."""
    try:
        meta = checkpoint_state(ck)
    except (OSError, ValueError, UnicodeDecodeError):
        return  # a damaged checkpoint: synthesize() names what is wrong with it
    params = meta.get("parameters") if isinstance(meta, dict) else None
    old = params.get(SYSTEM_SHA256_KEY) if isinstance(params, dict) else None
    now = sc.system.source_sha256
    if old == now:
        return
    if old is None:
        raise InvalidInput(f"{ck}: the checkpoint does not record the sha256 of the system's "
                         f"source {sc.system.file} (written by an earlier densafe): start again "
                         "without --resume")
    raise InvalidInput(f"{sc.system.file}: the system's source has changed since the checkpoint "
                     f"{ck} was written (sha256 {str(old)[:12]}... then, {now[:12]}... now): "
                     "--resume would continue the old search with another model; run without "
                     "--resume (or restore the file)")


def _check_model(sc: Scenario, problem: Any, grid: Any) -> None:
    """Before any long work: the two definitions of X_d agree (on the grid nodes, on samples
    of the supply and uniform in the grid's box) and ``verify.dt`` resolves the danger set
    (:func:`densafe.verify.check_step`)."""
    from densafe.verify import check_step

    rng = np.random.default_rng(0)
    lo, hi = np.asarray(grid.lo, float), np.asarray(grid.hi, float)
    box = lo[:, None] + (hi - lo)[:, None] * rng.random((grid.ndim, DANGER_CHECK_SAMPLES))
    states = np.concatenate([problem.supply.sample(DANGER_CHECK_SAMPLES, rng), box], axis=1)
    sc.system.check_danger_sets(sc.params, problem, grid, states)
    check_step(problem, grid, sc.verify.dt)


# ---------------------------------------------------------------------- run
def run(scenario: str | Path | Scenario, out: str | Path, *, overrides: Sequence[str] = (),
        resume: bool = False, progress: bool = True, figures: bool = True,
        verify_samples: int | None = None, backend: str = "serial",
        figure_format: str = "png") -> int:
    """``densafe run``: Algorithm 1 on a scenario, then verification, files and figures.

    Everything is validated before anything is written. The folder is locked for the
    run (:func:`folder_lock`), the leftovers of interrupted writes are removed, and the
    run's files are written only after synthesis and verification, as one set:
    ``scenario.json``, ``verify.json`` and ``report.json`` carry the run id, and
    ``run.json`` (written last) holds the run id and the sha256 of every file of the set.
    Files of an earlier run that this run does not write again are removed.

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
    verify_samples : int, optional
        Runs of the verification (default: the scenario's ``verify.samples``).
    backend : {"serial", "petsc"}
        ``"petsc"``: Algorithm 1 on PETSc/MPI (run under ``mpiexec -n K``); rank 0 locks
        the folder, verifies and writes the files, the other ranks return after the
        synthesis with the same code for convergence.
    figure_format : {"png", "pdf", "svg"}
        The figures' file format (``--format``).

    Returns
    -------
    int
        0 converged and verified safe; 1 not converged or some ``u*`` run unsafe.

    Raises
    ------
    ValueError, TypeError, OSError, MemoryError
        Bad input or an unusable folder (the CLI's exit code 2).
    FolderBusyError
        Another run holds the folder (exit code 2).
    Interrupted
        Ctrl-C or SIGTERM; the checkpoint is in ``out`` (exit code 130).
    """
    t0 = time.perf_counter()
    if backend not in BACKENDS:
        raise InvalidInput(f"`--backend` must be one of {BACKENDS}, got {backend!r}")
    from densafe.plots import FIGURE_FORMATS
    if figure_format not in FIGURE_FORMATS:
        raise InvalidInput(f"`--format` must be one of {FIGURE_FORMATS}, got {figure_format!r}")
    if backend == "petsc" and resume:
        raise InvalidInput("`--resume` is not supported with `--backend petsc` (no checkpoints)")
    sc = scenario if isinstance(scenario, Scenario) else load_scenario(scenario, overrides)
    if backend == "petsc" and sc.synthesis.primal != "upwind":
        raise InvalidInput(f"`synthesis.primal` = {sc.synthesis.primal!r} is not distributed by "
                           "`--backend petsc` (the upwind primal only): use the serial backend")
    out_dir = Path(out)
    rank = _mpi_rank(backend)
    if rank != 0:  # a worker rank: the synthesis only; rank 0 verifies and writes
        res = _synthesize(sc.resolve(), out_dir, False, False, backend)
        return 0 if res.converged else 1
    _check_out(out_dir)
    if resume and not (out_dir / f"{CHECKPOINT}.npz").exists():
        raise FileNotFoundError(f"--resume: no {CHECKPOINT}.npz in {out_dir}")
    if resume:
        _check_resume_source(sc, out_dir / f"{CHECKPOINT}.npz")
    n_ver = sc.verify.samples if verify_samples is None else int(verify_samples)
    if n_ver < 1:
        raise InvalidInput(f"`verify_samples` must be a positive integer, got {n_ver}")
    rr = sc.resolve()  # the problem, grid and compiled system, once for the whole run
    _check_sizes(rr, n_ver)
    _check_model(sc, rr.problem, rr.grid)
    out_dir.mkdir(parents=True, exist_ok=True)
    with folder_lock(out_dir):
        remove_orphans(out_dir)
        recover_staging(out_dir)
        return _run_locked(rr, out_dir, resume, progress, figures, n_ver, t0, backend,
                           figure_format=figure_format)


def _run_locked(rr: ResolvedRun, out_dir: Path, resume: bool, progress: bool, figures: bool,
                n_ver: int, t0: float, backend: str = "serial", *,
                figure_format: str = "png") -> int:
    sc, grid = rr.scenario, rr.grid
    print(f"densafe run {sc.name}: grid {grid.shape} ({grid.size} nodes"
          f"{', periodic ' + str(list(grid.periodic)) if grid.any_periodic else ''}), "
          f"density = {sc.synthesis.density}, step = {sc.synthesis.step}, out = {out_dir}"
          f"{', backend = ' + backend if backend != 'serial' else ''}")
    ck = out_dir / f"{CHECKPOINT}.npz"
    try:
        res = _synthesize(rr, out_dir, resume, progress, backend)
    except KeyboardInterrupt as err:
        where = (f"checkpoint in {ck}; continue with `densafe run ... --out {out_dir} "
                 "--resume`" if ck.exists() else "no checkpoint was written")
        raise Interrupted(f"interrupted during the synthesis: {where}") from err
    t_syn = time.perf_counter() - t0
    res.runtime_policy = runtime_policy(sc)  # result.json records [verify] policy_mode
    print(res.message)
    t1 = time.perf_counter()
    print(f"verifying u* and u0 on {n_ver} runs from phi_+ (RK4, dt = {sc.verify.dt} s, "
          f"{sc.verify.horizon} s) ...")
    try:
        ver = verify_scenario(sc, res.controller(), samples=n_ver, progress=progress,
                              resolved=rr)
    except KeyboardInterrupt as err:
        raise Interrupted(f"interrupted during the verification: nothing of this run was "
                          f"written but its final checkpoint {ck}; `densafe run ... --out "
                          f"{out_dir} --resume` restarts from it") from err
    t_ver = time.perf_counter() - t1
    run_id = _new_run_id()
    code = _exit_code(res.converged, ver, sc.verify.require_goal)
    staging = out_dir / f"{STAGING_PREFIX}{run_id}"
    try:
        staging.mkdir()
        figs = _write_set(rr, res, ver, staging, run_id, code, figures,
                          t0=t0, t_syn=t_syn, t_ver=t_ver,
                          figure_format=figure_format)
        check_interrupt()  # a Ctrl-C while the set was written: nothing of it is moved in
        files = [*RUN_FILES, *figs]
        old = _old_files(out_dir)
        _stage(out_dir, run_id, _manifest_doc(run_id, sc.name, {
            f: sha256_file(staging / f) for f in files}), {
            f: h for f, h in old.items() if f not in files})
    except SignalInterrupt as err:
        _drop_staging(staging)
        raise Interrupted(f"interrupted while the run's files were written: nothing of this "
                          f"run was moved in, the earlier run in {out_dir} is intact; "
                          f"`densafe run ... --out {out_dir} --resume` rebuilds this one from "
                          f"its final checkpoint {ck}") from err
    except OSError as err:
        _drop_staging(staging)
        what = err.filename or staging
        raise OSError(err.errno, f"cannot write {what}: {err.strerror or err}: nothing of this "
                      f"run was moved in (the earlier run in {out_dir} is intact); free some "
                      f"space and `densafe run ... --out {out_dir} --resume` rebuilds it from "
                      f"its final checkpoint {ck}") from err
    except BaseException:
        _drop_staging(staging)
        raise
    try:
        _commit(out_dir, staging)
    except OSError as err:
        raise OSError(err.errno, f"cannot move the new run's files into {out_dir}: "
                      f"{err.strerror or err} (they are complete in {staging}; the next "
                      "`densafe run` or `densafe verify` of the folder finishes the move)"
                      ) from err
    print("\n".join(console_lines(ver) + edge_lines(ver)
                    + liveness_lines(ver, sc.verify.require_goal)))
    print(f"wrote {out_dir} (run {run_id}): {', '.join(RUN_FILES)} and {len(figs)} figures "
          f"in {time.perf_counter() - t0:.0f} s; exit {code}")
    return code


def _write_set(rr: ResolvedRun, res: SynthesisResult, ver: dict[str, Any], staging: Path,
               run_id: str, code: int, figures: bool, *, t0: float, t_syn: float,
               t_ver: float, figure_format: str = "png") -> list[str]:
    """Write a run's set into ``staging``; returns the figures' file names."""
    sc = rr.scenario
    res.save(staging / "result.npz")
    sha = sc.system.source_sha256
    atomic_write_json(staging / "scenario.json",
                      {"run_id": run_id, SYSTEM_SHA256_KEY: sha} | sc.to_dict())
    figs = write_figures(rr, res, staging, figure_format) if figures else []
    atomic_write_json(staging / "verify.json", {"run_id": run_id} | ver)
    report = {
        "run_id": run_id,
        "system": sc.name,
        "source": sc.source,
        "system_file": sc.system.file,
        SYSTEM_SHA256_KEY: sha,
        "converged": res.converged,
        "verified_safe": ver["controllers"]["u*"]["n_unsafe"] == 0,
        "exit_code": code,
        "message": res.message,
        "iterations": res.iterations,
        "returned_iteration": res.returned_iteration,
        "checks": res.checks,
        "optimality": res.optimality,
        "final": res.history[res.returned_iteration - 1] if res.history else {},
        "timings": {"synthesis": t_syn, "hjb": res.timings.get("hjb", 0.0),
                    "density": res.timings.get("density", 0.0), "verification": t_ver,
                    "total": time.perf_counter() - t0},
        "verification": ver,
        "figures": figs,
        "versions": versions(),  # densafe, python, numpy, scipy, numba, platform
    }
    atomic_write_json(staging / "report.json", report)
    atomic_write_text(staging / "report.md", report_md(report))
    _write_html(staging, report)
    return figs


def _write_html(d: Path, report: dict[str, Any], into: Path | None = None) -> None:
    """``report.html``: the report with the scenario and the figures of the run folder ``d``
    embedded, written into ``into`` (default ``d``: a staging folder)."""
    from densafe.report import render_html

    scen = _read_json(d / "scenario.json") if (d / "scenario.json").is_file() else None
    atomic_write_text((d if into is None else into) / "report.html", render_html(
        report, scen if isinstance(scen, dict) else None, d))


def run_verify(directory: str | Path, *, samples: int | None = None, seed: int | None = None,
               progress: bool = True, system_file: str | Path | None = None,
               trust_system_file: bool = False, margin: str | None = None,
               robust_samples: int | None = None) -> int:
    """``densafe verify DIR``: the Monte Carlo check of a saved run, for any system.

    Before anything is imported or simulated it checks that the folder holds one run's
    files: the manifest ``run.json`` lists them with their sha256 and run id, the result's
    fingerprint (the scenario it was computed for, in ``result.json``) equals the
    ``scenario.json`` beside it, and the system's source has the sha256 the run recorded
    (``system_sha256`` in scenario.json). A folder never makes verify run Python silently:
    a run of a user's system file is verified only with ``system_file`` (the user's own copy
    of the file, checked against the recorded sha256) or ``trust_system_file=True`` (import
    the file the folder names, after the same check).

    With ``[verify.robustness]`` in the scenario it also runs ``u*``, ``u0`` and the CBF-QP
    baseline under each perturbation, and with ``margin`` it bisects their margins
    (:mod:`densafe.robustness`); both go into ``verify.json`` under ``"robustness"`` and
    into report.md. Neither changes the exit code.

    Parameters
    ----------
    system_file : path, optional
        ``--system-file``: the system module to import instead of the one scenario.json
        names; its sha256 must be the run's.
    trust_system_file : bool
        ``--trust-system-file``: import the system file scenario.json names.
    margin : str, optional
        ``--margin``: ``"delay"``, ``"noise"`` or a numeric ``[system.params]`` key.
    robust_samples : int, optional
        ``--robust-samples``: runs per robustness entry and margin step (default the
        table's ``samples``, else the runs of this verification up to 1000).

    Returns
    -------
    int
        0 when no ``u*`` run was unsafe, 1 otherwise.

    Raises
    ------
    ValueError
        A folder whose files do not belong together, a system source that is not the run's,
        a system file not chosen by the user, or bad sizes (exit code 2).
    """
    d = Path(directory)
    if not d.is_dir():
        raise InvalidInput(f"{d}: not a run folder" + (" (a file)" if d.exists() else ""))
    scen = d / "scenario.json"
    if not scen.exists():
        raise FileNotFoundError(f"{d}: no scenario.json (run `densafe run SCENARIO --out {d}` "
                                "first)")
    with folder_lock(d):
        remove_orphans(d)
        recover_staging(d)
        return _verify_locked(d, scen, samples, seed, progress, system_file,
                              trust_system_file, margin, robust_samples)


def _json_same(a: Any) -> Any:
    return json.loads(json.dumps(a))


def _check_fingerprint(d: Path, doc: dict[str, Any], res: SynthesisResult) -> None:
    """The result's fingerprint against scenario.json's own text, before any import."""
    got = _json_same(res.parameters)
    want = {k: doc.get(k) for k in ("system", "grid", "supply")}
    got = {k: got.get(k) for k in want}
    if got == want:
        got = {"synthesis": _json_same(res.settings)}
        want = {"synthesis": doc.get("synthesis")}
    if got != want:
        raise InvalidInput(f"{d}: result.npz was not computed for the scenario.json beside it "
                         f"({_first_difference(got, want)})")
    rec = res.parameters.get(SYSTEM_SHA256_KEY)
    if rec != doc.get(SYSTEM_SHA256_KEY):
        raise InvalidInput(f"{d}: result.npz was not computed with the system source that "
                         f"scenario.json records (`{SYSTEM_SHA256_KEY}` "
                         f"{str(rec)[:12]}... in result.json, "
                         f"{str(doc.get(SYSTEM_SHA256_KEY))[:12]}... in scenario.json)")


def _system_to_import(d: Path, scen: Path, doc: dict[str, Any], run_id: str,
                      system_file: str | Path | None, trust: bool) -> Path | None:
    """Check the run's system source against its recorded sha256, before importing it.

    Returns the ``--system-file`` to import instead of the recorded one (None: import what
    scenario.json names). Refuses a user's file the user did not choose (no
    ``--system-file``, no ``--trust-system-file``) and any source whose sha256 is not the
    run's, naming the file.
    """
    recorded = doc.get(SYSTEM_SHA256_KEY)
    if not (isinstance(recorded, str) and re.fullmatch(r"[0-9a-f]{64}", recorded)):
        raise InvalidInput(f"{scen}: no `{SYSTEM_SHA256_KEY}`: the run does not record which "
                         "system code it was computed with (written by an earlier densafe);"
                         " run it again")
    sysd = doc.get("system")
    if not isinstance(sysd, dict):
        raise InvalidInput(f"{scen}: `[system]` must be a table")
    if "file" not in sysd:
        name = sysd.get("name")
        if system_file is not None:
            raise InvalidInput(f"`--system-file`: run {run_id} is of the shipped system "
                             f"{name!r}, not of a system file")
        src = shipped_source(str(name))
        if file_sha256(src) != recorded:
            raise InvalidInput(f"{src}: the shipped system {name!r} has changed since run "
                             f"{run_id} (its sha256 is not the one in {scen}): the result was "
                             "computed with another model; run it again")
        return None
    f = sysd["file"]
    if not isinstance(f, str):
        raise InvalidInput(f"{scen}: `system.file` must be a path string, got {f!r}")
    named = Path(f).expanduser()
    if not named.is_absolute():
        named = scen.resolve().parent / named
    if system_file is not None:
        own = Path(system_file).expanduser().resolve()
        if not own.is_file():
            raise InvalidInput(f"`--system-file` {own}: no such file")
        if file_sha256(own) != recorded:
            raise InvalidInput(f"`--system-file` {own}: not the system file run {run_id} was "
                             f"computed with (its sha256 is not the one in {scen}; the run "
                             f"used {named})")
        return own
    if not trust:
        raise InvalidInput(f"{scen}: the run's system is the Python file {named}, and densafe "
                         "verify imports a system file only when you say so: give your own "
                         "copy with `--system-file PATH` (checked against the run's sha256) "
                         f"or pass `--trust-system-file` to import {named}")
    if not named.is_file():
        raise InvalidInput(f"{named}: the run's system file is missing (named in {scen}); give "
                         "it with `--system-file PATH`")
    if file_sha256(named) != recorded:
        raise InvalidInput(f"{named}: the system file has changed since run {run_id} (its "
                         f"sha256 is not the one in {scen}): verify would certify the old "
                         "result with another model; run it again")
    return None


def _verify_locked(d: Path, scen: Path, samples: int | None, seed: int | None,
                   progress: bool, system_file: str | Path | None = None,
                   trust_system_file: bool = False, margin: str | None = None,
                   robust_samples: int | None = None) -> int:
    man = read_manifest(d)
    run_id = man["run_id"]
    for name in ("scenario.json", "result.npz", "result.json"):
        if name not in man["files"]:
            raise InvalidInput(f"{d / MANIFEST}: run {run_id} lists no {name}")
    doc = _read_json(scen)
    if not isinstance(doc, dict) or doc.get("run_id") != run_id:
        raise InvalidInput(f"{scen}: run id {doc.get('run_id') if isinstance(doc, dict) else None}"
                         f" is not {run_id} of {d / MANIFEST}")
    if samples is not None and int(samples) < 1:
        raise InvalidInput(f"`--samples` must be a positive integer, got {samples}")
    if seed is not None and (int(seed) != seed or seed < 0):
        raise InvalidInput(f"`--seed` must be a non-negative integer, got {seed!r}")
    res = load(d / "result.npz")
    if not res.parameters:
        raise InvalidInput(f"{d / 'result.json'}: no `parameters`: cannot tell which scenario "
                         "result.npz was computed for")
    # nothing of the folder is imported before its files, fingerprint and system source pass
    _check_fingerprint(d, doc, res)
    own = _system_to_import(d, scen, doc, run_id, system_file, trust_system_file)
    sc = load_scenario(scen, system_file=own, system_sha256=doc[SYSTEM_SHA256_KEY])
    if sc.system.source_sha256 != doc[SYSTEM_SHA256_KEY]:
        raise InvalidInput(f"{sc.system.file}: changed while it was being verified (its sha256 "
                         f"is not the one in {scen}); run verify again")
    # the fingerprint again, on the loaded scenario (defaults and types as the run had them)
    want = _json_same(sc.problem_dict())
    got = _json_same(res.parameters)
    if own is not None:  # the user's copy stands where the run's file was
        got["system"]["file"] = want["system"]["file"]
    got = {k: got.get(k) for k in want}
    if got == want:
        want = _json_same(sc.to_dict()["synthesis"])
        got = _json_same(res.settings)
        got, want = {"synthesis": got}, {"synthesis": want}
    if got != want:
        raise InvalidInput(f"{d}: result.npz was not computed for the scenario.json beside it "
                         f"({_first_difference(got, want)})")
    rr = sc.resolve()  # the problem, grid and compiled system, once for the whole verify
    if res.grid.shape != rr.grid.shape:
        raise InvalidInput(f"{d}: result.npz's grid {res.grid.shape} is not scenario.json's "
                         f"{rr.grid.shape}")
    n = sc.verify.samples if samples is None else int(samples)
    _check_sizes(rr, n)
    _check_model(sc, rr.problem, rr.grid)
    if margin is not None:
        from densafe.robustness import _margin_setup

        _margin_setup(sc, margin)  # a bad --margin fails before any simulation
    print(f"densafe verify {sc.name} (run {run_id}): {n} runs from phi_+ under u* and u0 "
          f"(RK4, dt = {sc.verify.dt} s, {sc.verify.horizon} s)")
    # the run's [verify] policy_mode (scenario.json), as result.json recorded it
    u_star = GridPolicy(res.grid, res.policy, mode=sc.verify.policy_mode,
                        jump=sc.verify.policy_jump)
    ver = verify_scenario(sc, u_star, samples=n, seed=seed, progress=progress, resolved=rr)
    rob_lines: list[str] = []
    if sc.verify.robustness is not None or margin is not None:
        from densafe.robustness import robustness_lines, robustness_section

        ver["robustness"] = robustness_section(sc, u_star,
                                               margin_kind=margin, samples=robust_samples,
                                               cap=n, progress=progress)
        rob_lines = robustness_lines(ver["robustness"])
    rp = d / "report.json"
    report = _read_json(rp) if "report.json" in man["files"] else None
    # the new verify.json and report are staged, then moved in with a new manifest
    stamp = _new_run_id()
    staging = d / f"{STAGING_PREFIX}{stamp}"
    files = [f for f in man["files"] if is_run_file(f)]
    if "verify.json" not in files:
        files.append("verify.json")
    try:
        staging.mkdir()
        atomic_write_json(staging / "verify.json", {"run_id": run_id} | ver)
        if isinstance(report, dict):
            report["verification"] = ver
            report["verified_safe"] = ver["controllers"]["u*"]["n_unsafe"] == 0
            report["exit_code"] = _exit_code(bool(report.get("converged")), ver,
                                             sc.verify.require_goal)
            atomic_write_json(staging / "report.json", report)
            atomic_write_text(staging / "report.md", report_md(report))
            if "report.html" in man["files"]:
                _write_html(d, report, into=staging)
        digests = {f: sha256_file(staging / f) if (staging / f).is_file() else man["files"][f]
                   for f in files}
        _stage(d, stamp, _manifest_doc(run_id, sc.name, digests), {})
    except OSError as err:
        _drop_staging(staging)
        raise OSError(err.errno, f"cannot write {err.filename or staging}: "
                      f"{err.strerror or err}: the run in {d} is unchanged") from err
    except BaseException:
        _drop_staging(staging)
        raise
    _commit(d, staging)
    print("\n".join(console_lines(ver) + edge_lines(ver)
                    + liveness_lines(ver, sc.verify.require_goal)
                    + ([""] + rob_lines if rob_lines else [])))
    safe = ver["controllers"]["u*"]["n_unsafe"] == 0
    return EXIT_OK if safe and goal_ok(ver, sc.verify.require_goal) else EXIT_FAILED


def _first_difference(a: Any, b: Any, path: str = "") -> str:
    """The first key where ``a`` (the result's) and ``b`` (scenario.json's) differ."""
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b)):
            key = f"{path}.{k}" if path else str(k)
            if k not in a or k not in b:
                return f"`{key}` is only in {'the scenario' if k in b else 'the result'}"
            if a[k] != b[k]:
                return _first_difference(a[k], b[k], key)
    return f"`{path}`: result {a!r}, scenario {b!r}"

