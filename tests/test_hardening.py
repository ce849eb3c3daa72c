"""Issue 9: every fault of `densafe run` / `verify` gets one clear line and a documented
exit code; no folder mixes two runs; verify never certifies a result against another
scenario. The slow ones (SIGTERM, kill -9, two runs at once) are marked slow."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import densafe.app as app
import densafe.rundir as rundir
from densafe.cli import main
from densafe.synthesis import load

SMALL = ["--set", "grid.shape=[26,31]", "--set", "density.n_trajectories=200",
         "--set", "density.bandwidth=[1.5,6.0]", "--set", "verify.samples=60",
         "--set", "synthesis.max_iter=2"]


def _digests(d: Path) -> dict[str, str]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(d.iterdir()) if p.is_file() and p.name != ".densafe.lock"}


def _one_line_error(capsys, *needles: str) -> str:
    err = capsys.readouterr().err
    assert "Traceback" not in err
    assert len(err.strip().splitlines()) == 1, err
    for n in needles:
        assert n in err, (n, err)
    return err


@pytest.fixture(scope="module")
def finished(tmp_path_factory) -> Path:
    """A finished small acc run (2 iterations: not converged, exit 1)."""
    d = tmp_path_factory.mktemp("finished") / "run"
    assert main(["run", "acc", "--out", str(d), "--quiet", *SMALL]) == 1
    return d


@pytest.fixture()
def run_dir(finished, tmp_path) -> Path:
    d = tmp_path / "run"
    shutil.copytree(finished, d)
    return d


# ---------------------------------------------------------------------- one consistent set
def test_run_writes_one_set_with_a_manifest_and_umask_permissions(run_dir):
    man = app.read_manifest(run_dir)  # every file present, with the digest the run wrote
    assert {"result.npz", "result.json", "scenario.json", "verify.json", "report.json",
            "report.md", "slices.png"} <= set(man["files"])
    for name in ("scenario.json", "verify.json", "report.json"):
        assert json.loads((run_dir / name).read_text())["run_id"] == man["run_id"]
    mask = os.umask(0)
    os.umask(mask)
    for name in man["files"]:
        assert (run_dir / name).stat().st_mode & 0o777 == 0o666 & ~mask, name


def test_failed_run_leaves_the_finished_folder_untouched(run_dir, capsys):
    before = _digests(run_dir)
    # an argument error and a scenario error: one line naming it, exit 2, nothing written
    assert main(["run", "acc", "--out", str(run_dir), "--seed", "-1", *SMALL]) == 2
    _one_line_error(capsys, "--seed")
    assert main(["run", "acc", "--out", str(run_dir), "--quiet", *SMALL,
                 "--set", "synthesis.seed=-1"]) == 2
    _one_line_error(capsys, "synthesis.seed")
    assert main(["run", "acc", "--out", str(run_dir), "--quiet", *SMALL,
                 "--set", "system.params.v_lead=1e9"]) == 2
    capsys.readouterr()
    assert _digests(run_dir) == before
    # the folder still verifies (its own scenario): 1 or 0 by the u* row, never 2
    code = main(["verify", str(run_dir), "--samples", "20", "--quiet"])
    ver = json.loads((run_dir / "verify.json").read_text())
    assert code == (0 if ver["controllers"]["u*"]["n_unsafe"] == 0 else 1)
    assert ver["run_id"] == app.read_manifest(run_dir)["run_id"]


def test_verify_refuses_a_scenario_that_is_not_the_results(run_dir, capsys):
    doc = json.loads((run_dir / "scenario.json").read_text())
    doc["system"]["params"]["v_lead"] = 20.0  # another obstacle, same run id
    (run_dir / "scenario.json").write_text(json.dumps(doc))
    assert main(["verify", str(run_dir), "--quiet"]) == 2
    _one_line_error(capsys, "scenario.json", "changed since run")
    # even with the manifest rewritten to match, the result's fingerprint says no
    _rewrite_manifest(run_dir)
    assert main(["verify", str(run_dir), "--quiet"]) == 2
    _one_line_error(capsys, "not computed for the scenario.json", "system.params.v_lead")


def test_verify_refuses_a_folder_without_its_manifest(run_dir, capsys):
    (run_dir / "run.json").unlink()
    assert main(["verify", str(run_dir), "--quiet"]) == 2
    _one_line_error(capsys, "run.json")


def test_a_run_replaces_the_previous_set_whole(run_dir, capsys):
    (run_dir / "old_figure.png").write_bytes(b"x")
    man = json.loads((run_dir / "run.json").read_text())
    man["files"]["old_figure.png"] = hashlib.sha256(b"x").hexdigest()
    (run_dir / "run.json").write_text(json.dumps(man))
    (run_dir / ".result.npz.zz9x.tmp").write_bytes(b"orphan")  # a killed atomic write
    assert main(["run", "acc", "--out", str(run_dir), "--quiet", *SMALL,
                 "--set", "synthesis.max_iter=1"]) == 1
    new = app.read_manifest(run_dir)
    assert new["run_id"] != man["run_id"]
    assert not (run_dir / "old_figure.png").exists()
    assert not list(run_dir.glob(".*.tmp"))
    assert json.loads((run_dir / "report.json").read_text())["iterations"] == 1


# ---------------------------------------------------------------------- the lock
def test_a_locked_folder_is_refused_naming_the_lock_and_the_pid(run_dir, capsys):
    before = _digests(run_dir)
    with app.folder_lock(run_dir):
        assert main(["run", "acc", "--out", str(run_dir), "--quiet", *SMALL]) == 2
        _one_line_error(capsys, ".densafe.lock", f"pid {os.getpid()}")
        assert main(["verify", str(run_dir), "--quiet"]) == 2
        _one_line_error(capsys, "in use by another densafe run")
    assert _digests(run_dir) == before
    with app.folder_lock(run_dir):  # released: it can be taken again
        pass


# ---------------------------------------------------------------------- exit codes
def test_exit_1_when_the_runs_own_verification_finds_an_unsafe_run(finished, tmp_path,
                                                                   monkeypatch, capsys):
    res = load(finished / "result.npz")
    res.converged = True
    res.policy = np.zeros_like(res.policy)  # coasting: the follower closes in and crashes
    monkeypatch.setattr(app, "_synthesize", lambda *a, **k: res)
    out = tmp_path / "o"
    code = main(["run", "acc", "--out", str(out), "--quiet", *SMALL])
    rep = json.loads((out / "report.json").read_text())
    assert rep["converged"] is True and rep["verified_safe"] is False
    assert rep["verification"]["controllers"]["u*"]["n_unsafe"] > 0
    assert code == 1 == rep["exit_code"]


# ---------------------------------------------------------------------- --out faults
def test_out_is_a_file_under_a_file_or_unwritable(tmp_path, capsys):
    f = tmp_path / "file"
    f.write_text("x")
    assert main(["run", "acc", "--out", str(f), "--quiet", *SMALL]) == 2
    _one_line_error(capsys, "--out", "is a file")
    assert main(["run", "acc", "--out", str(f / "sub"), "--quiet", *SMALL]) == 2
    _one_line_error(capsys, "--out", "is a file")
    if os.geteuid() == 0:  # root writes through chmod: use a folder nobody can write
        ro = Path("/sys/densafe-test-out")
    else:
        ro = tmp_path / "ro"
        ro.mkdir()
        ro.chmod(0o555)
    assert main(["run", "acc", "--out", str(ro), "--quiet", *SMALL]) == 2
    _one_line_error(capsys, "--out", "cannot write")
    assert main(["verify", str(f)]) == 2
    _one_line_error(capsys, "not a run folder")


# ---------------------------------------------------------------------- corrupt files
def _rewrite_manifest(d: Path) -> None:
    man = json.loads((d / "run.json").read_text())
    rundir._write_manifest(d, man["run_id"], man["system"], list(man["files"]))


@pytest.mark.parametrize("damage", ["truncated", "empty", "no_value", "foreign"])
def test_corrupt_result_is_one_line_naming_the_file(run_dir, capsys, damage):
    p = run_dir / "result.npz"
    data = p.read_bytes()
    if damage == "truncated":
        p.write_bytes(data[: len(data) // 2])
    elif damage == "empty":
        p.write_bytes(b"")
    elif damage == "foreign":
        p.write_bytes(b"PK\x03\x04 not really a zip")
    else:
        with np.load(p) as z:
            arrays = {k: z[k] for k in z.files if k != "value"}
        np.savez(p, **arrays)
    assert main(["verify", str(run_dir), "--quiet"]) == 2  # the manifest notices
    _one_line_error(capsys, "result.npz")
    _rewrite_manifest(run_dir)  # and the reader, when the manifest is made to agree
    assert main(["verify", str(run_dir), "--quiet"]) == 2
    _one_line_error(capsys, "result.npz")


@pytest.mark.parametrize("damage", ["truncated", "empty", "nan_sigma", "negative_sigma"])
def test_corrupt_checkpoint_is_refused_on_resume(run_dir, capsys, damage):
    p = run_dir / "checkpoint.npz"
    data = p.read_bytes()
    if damage == "truncated":
        p.write_bytes(data[: len(data) // 3])
    elif damage == "empty":
        p.write_bytes(b"")
    else:
        with np.load(p) as z:
            arrays = {k: z[k] for k in z.files}
        arrays["sigma"] = arrays["sigma"].copy()
        arrays["sigma"].flat[0] = np.nan if damage == "nan_sigma" else -1.0
        np.savez(p, **arrays)
    before = _digests(run_dir)
    assert main(["run", "acc", "--out", str(run_dir), "--quiet", *SMALL, "--set",
                 "synthesis.max_iter=3", "--resume"]) == 2
    _one_line_error(capsys, "checkpoint.npz")
    assert _digests(run_dir) == before


def test_resume_with_other_settings_names_the_setting(run_dir, capsys):
    assert main(["run", "acc", "--out", str(run_dir), "--quiet", *SMALL, "--set",
                 "synthesis.max_iter=3", "--set", "synthesis.alpha=2.0", "--resume"]) == 2
    _one_line_error(capsys, "alpha: 1.0 -> 2.0")


# ---------------------------------------------------------------------- sizes
def test_sizes_are_refused_at_once(tmp_path, capsys):
    out = tmp_path / "o"
    cases = [
        (["--set", "verify.dt=1e-12"], ["verify.dt", "steps"]),
        (["--set", "verify.horizon=1e9"], ["verify.dt", "steps"]),
        (["--set", "verify.samples=1000000000"], ["verify.samples", "steps in all"]),
        (["--set", "verify.samples=4000000000", "--set", "verify.horizon=0.01"],
         ["verification", "memory"]),
        (["--set", "grid.shape=[20000,20000]"], ["Algorithm 1", "memory"]),
    ]
    for args, needles in cases:
        t0 = time.perf_counter()
        assert main(["run", "acc", "--out", str(out), "--quiet", *args]) == 2
        assert time.perf_counter() - t0 < 20, args
        _one_line_error(capsys, *needles)
    assert not out.exists() or not (out / "result.npz").exists()


def test_verify_samples_too_large_with_the_estimate(run_dir, capsys):
    assert main(["verify", str(run_dir), "--samples", "100000000000", "--quiet"]) == 2
    _one_line_error(capsys, "steps in all")


# ---------------------------------------------------------------------- unclear errors
def test_config_decode_errors_name_the_file(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text("[grid\nlo = 1")
    assert main(["run", str(bad), "--out", str(tmp_path / "o")]) == 2
    _one_line_error(capsys, str(bad), "TOML")
    latin = tmp_path / "latin.toml"
    latin.write_bytes('base = "acc"\n# caf\xe9\n'.encode("latin-1"))
    assert main(["run", str(latin), "--out", str(tmp_path / "o")]) == 2
    _one_line_error(capsys, str(latin), "UTF-8")
    js = tmp_path / "s.json"
    js.write_text("{not json")
    assert main(["run", str(js), "--out", str(tmp_path / "o")]) == 2
    _one_line_error(capsys, str(js), "JSON")


def test_verify_with_a_broken_scenario_json_names_it(run_dir, capsys):
    (run_dir / "scenario.json").write_text("{broken")
    _rewrite_manifest(run_dir)
    assert main(["verify", str(run_dir), "--quiet"]) == 2
    _one_line_error(capsys, "scenario.json", "JSON")


def test_mean_outside_x0_names_the_scenarios_keys(tmp_path, capsys):
    assert main(["run", "acc", "--out", str(tmp_path / "o"), "--set",
                 "supply.mean=[25.0, 70.0]"]) == 2
    err = _one_line_error(capsys, "supply.mean", "supply.lo")
    assert "`lo`" not in err and "`hi`" not in err


def test_seed_minus_one_names_seed_for_verify(run_dir, capsys):
    assert main(["verify", str(run_dir), "--seed", "-1"]) == 2
    _one_line_error(capsys, "--seed")


def test_danger_set_covering_the_supply_only_with_the_margin_is_refused_up_front(tmp_path,
                                                                                capsys):
    from densafe.scenario import load_scenario

    small = ["grid.shape=[25,8,10,7]"]
    exact = load_scenario("segway", small)
    g = exact.grid()
    phi = exact.problem().supply.on_grid(g)
    assert phi[exact.problem().danger_mask(g)].sum() / phi.sum() < 1e-3  # no margin: fine
    t0 = time.perf_counter()
    out = tmp_path / "o"
    assert main(["run", "segway", "--out", str(out), "--quiet", "--set", small[0],
                 "--set", "system.params.margin=0.3"]) == 2
    assert time.perf_counter() - t0 < 30
    _one_line_error(capsys, "danger set")
    assert not (out / "result.npz").exists() and not (out / "checkpoint.npz").exists()


def test_supply_partly_outside_the_grid_is_refused_with_the_fraction(tmp_path, capsys):
    assert main(["run", "acc", "--out", str(tmp_path / "o"), "--set",
                 "grid.lo=[5.0, 65.0]"]) == 2
    err = _one_line_error(capsys, "grid.lo", "X0", "% of the supply's mass")
    # X0's gap axis [60, 80] loses [60, 65]: N(70, 16) truncated to X0, exact
    from scipy.stats import norm

    lost = (norm.cdf(65, 70, 4) - norm.cdf(60, 70, 4)) / (norm.cdf(80, 70, 4)
                                                          - norm.cdf(60, 70, 4))
    assert f"{100 * lost:.3g}%" in err


# ---------------------------------------------------------------------- slow: processes
def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "densafe.cli", *args]


LONG = ["--set", "grid.shape=[26,31]", "--set", "density.n_trajectories=200",
        "--set", "density.bandwidth=[1.5,6.0]", "--set", "synthesis.max_iter=20",
        "--set", "synthesis.checkpoint_every=2", "--set", "verify.samples=60", "--quiet"]
# LONG with 100x the KDE trajectories: a run that is still going seconds after it took the
# folder's lock (LONG alone now ends about 4 s after it starts, too soon for a signal)
LONGER = [*LONG, "--set", "density.n_trajectories=20000"]


@pytest.mark.slow
def test_sigterm_checkpoints_and_exits_130(tmp_path):
    out = tmp_path / "o"
    p = subprocess.Popen(_cli("run", "acc", "--out", str(out), *LONGER),
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 240
    while not (out / "checkpoint.npz").exists() and time.time() < deadline:
        time.sleep(0.5)  # the first periodic checkpoint (every 2 iterations) is written
    assert p.poll() is None, p.communicate()
    time.sleep(1.0)
    p.send_signal(signal.SIGTERM)
    _, err = p.communicate(timeout=240)
    assert p.returncode == 130, err
    assert "Traceback" not in err and "checkpoint" in err and "--resume" in err
    assert not (out / "run.json").exists()  # nothing of an unfinished run looks finished
    code = subprocess.run(_cli("run", "acc", "--out", str(out), *LONGER, "--resume"),
                          capture_output=True, text=True, timeout=600).returncode
    assert code in (0, 1)
    app.read_manifest(out)


@pytest.mark.slow
def test_kill_9_leaves_no_lock_and_the_next_run_cleans_orphans(tmp_path):
    out = tmp_path / "o"
    p = subprocess.Popen(_cli("run", "acc", "--out", str(out), *LONGER),
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 240
    while not (out / ".densafe.lock").exists() and time.time() < deadline:
        time.sleep(0.2)
    time.sleep(3.0)
    assert p.poll() is None, "the run ended before the kill: make it longer"
    p.kill()
    p.wait()
    (out / ".checkpoint.npz.k9k9.tmp").write_bytes(b"half")  # what a kill mid-write leaves
    r = subprocess.run(_cli("run", "acc", "--out", str(out), *SMALL, "--quiet"),
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 1, r.stderr  # 2 iterations: not converged; the lock was free
    assert not list(out.glob(".*.tmp"))
    app.read_manifest(out)


@pytest.mark.slow
def test_two_runs_at_once_one_is_refused_and_the_folder_is_one_run(tmp_path):
    out = tmp_path / "o"
    a = subprocess.Popen(_cli("run", "acc", "--out", str(out), *LONGER),
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 240
    while not (out / ".densafe.lock").exists() and time.time() < deadline:
        time.sleep(0.2)
    time.sleep(2.0)
    assert a.poll() is None, "the first run ended before the second started: make it longer"
    b = subprocess.run(_cli("run", "acc", "--out", str(out), *SMALL, "--set",
                            "system.params.v_lead=15.0", "--quiet"),
                       capture_output=True, text=True, timeout=600)
    assert b.returncode == 2 and f"pid {a.pid}" in b.stderr and "Traceback" not in b.stderr
    _, err = a.communicate(timeout=900)
    assert a.returncode in (0, 1), err
    man = app.read_manifest(out)
    scen = json.loads((out / "scenario.json").read_text())
    assert scen["run_id"] == man["run_id"] and scen["system"]["params"]["v_lead"] == 13.89
    assert subprocess.run(_cli("verify", str(out), "--samples", "20", "--quiet"),
                          capture_output=True, timeout=600).returncode in (0, 1)
