"""The runtime policy at switching surfaces: GridPolicy mode "commit" (issue 18, part 3).

Brute force (nearest node by rounding), agreement with "interp" away from switches, the
compiled verification kernel against the vectorized engine, the recorded mode, and the
centred-disc Dubins scenario in an independent RK4 simulation of the Dubins ODE (not
densafe's simulator).
"""

import json
import math

import numpy as np
import pytest

from densafe import Grid, GridPolicy, load_policy
from densafe.grid import interp_many
from densafe.policy import DEFAULT_JUMP, POLICY_MODES
from densafe.scenario import load_scenario
from densafe.synthesis import synthesize
from densafe.verify import simulate


def _nearest_node(g: Grid, x: np.ndarray) -> np.ndarray:
    """Flat index of the nearest node of each state (n, N), brute force: every node."""
    nodes = np.stack(np.meshgrid(*g.axes, indexing="ij")).reshape(g.ndim, -1)
    d2 = np.zeros((x.shape[1], nodes.shape[1]))
    for k in range(g.ndim):
        dk = np.abs(x[k][:, None] - nodes[k][None])
        if g.periodic[k]:
            L = g.hi[k] - g.lo[k]
            dk = np.minimum(dk, L - dk)
        d2 += (dk / g.spacing[k]) ** 2  # in cells: the largest multilinear weight
    return np.argmin(d2, axis=1)


def _switch_table(g: Grid) -> np.ndarray:
    """+-1.5 across the line y = 0.3 x (a bang-bang switch), smooth in between nothing."""
    X, Y = np.meshgrid(*g.axes, indexing="ij")
    return np.where(Y > 0.3 * X, 1.5, -1.5)[None]


def test_commit_takes_the_nearest_node_across_a_switch_and_interpolates_elsewhere():
    g = Grid([-1.0, -1.0], [1.0, 1.0], (11, 9))
    table = _switch_table(g)
    interp, commit = GridPolicy(g, table), GridPolicy(g, table, mode="commit")
    rng = np.random.default_rng(3)
    x = rng.uniform(-1, 1, (2, 4000))
    ui, uc = interp(x)[0], commit(x)[0]
    # in every cell here the corners either agree (spread 0) or span +-1.5 (3 > 0.5 * 3)
    near = table.reshape(-1)[_nearest_node(g, x)]
    split = np.abs(np.abs(ui) - 1.5) > 1e-12  # cells that straddle the switch
    assert 0.1 < split.mean() < 0.6
    np.testing.assert_array_equal(uc[split], near[split])
    np.testing.assert_array_equal(uc[~split], ui[~split])
    np.testing.assert_allclose(np.abs(uc), 1.5, rtol=1e-14)  # never an average of the sides
    assert np.abs(ui[split]).min() < 0.2  # while interp averages them to ~0 somewhere
    # one state at a time: the same numbers
    for q in range(0, 4000, 397):
        assert commit(x[:, q])[0] == uc[q]


def test_commit_equals_interp_bit_for_bit_on_a_smooth_table():
    g = Grid([-1.0, -2.0, -math.pi], [1.0, 2.0, math.pi], (7, 9, 8),
             periodic=[False, False, True])
    X, Y, H = np.meshgrid(*g.axes, indexing="ij")
    table = np.stack([np.sin(X) + 0.1 * Y, np.cos(H) * 0.2 + X])  # Lipschitz: no jump
    a, b = GridPolicy(g, table), GridPolicy(g, table, mode="commit", jump=0.9)
    x = np.random.default_rng(5).uniform(g.lo[:, None] - 0.5, g.hi[:, None] + 0.5, (3, 3000))
    np.testing.assert_array_equal(a(x), b(x))
    lo, dx, shape, strides, per = g.kernel_constants()
    out = np.empty((2, x.shape[1]))
    interp_many(table.reshape(2, -1), x, lo, dx, shape, strides, per, out,
                np.full(3, -np.inf), np.full(3, np.inf), 0)
    np.testing.assert_array_equal(b(x), out)
    # a tiny jump makes every non-constant cell commit: then inputs are node values only
    c = GridPolicy(g, table, mode="commit", jump=1e-9)
    inside = np.all((x >= g.lo[:, None]) & (x <= g.hi[:, None]), axis=0)
    near = _nearest_node(g, x[:, inside])
    np.testing.assert_array_equal(c(x[:, inside]), table.reshape(2, -1)[:, near])


def test_commit_across_the_periodic_seam_and_out_of_box_modes():
    g = Grid([0.0, -math.pi], [1.0, math.pi], (5, 8), periodic=[False, True])
    X, H = np.meshgrid(*g.axes, indexing="ij")
    table = np.where(np.cos(H) > 0, 2.0, -2.0)[None]
    pol = GridPolicy(g, table, mode="commit")
    x = np.stack([np.full(500, 0.4), np.linspace(-3 * math.pi, 3 * math.pi, 500)])
    # cells whose corners all agree interpolate them (to rounding)
    np.testing.assert_allclose(pol(x)[0], table.reshape(-1)[_nearest_node(g, g.wrap(x))],
                               rtol=0, atol=1e-14)
    with pytest.raises(ValueError, match="outside the grid on axis 0"):
        pol.with_outside("raise")(np.array([1.5, 0.0]))
    assert np.isnan(pol.with_outside("nan")(np.array([1.5, 0.0]))[0])
    assert pol.with_outside("nan").mode == "commit"
    assert np.isnan(pol(np.array([np.nan, 0.0]))[0])


def test_bad_mode_and_jump_are_refused_by_name():
    g = Grid([0.0], [1.0], (3,))
    with pytest.raises(ValueError, match="`mode` must be one of"):
        GridPolicy(g, np.zeros((1, 3)), mode="nearest")
    for j in (0.0, 1.5, True, "x", float("nan")):
        with pytest.raises(ValueError, match="`jump` must be a number in"):
            GridPolicy(g, np.zeros((1, 3)), mode="commit", jump=j)
    assert POLICY_MODES == ("interp", "commit")
    assert GridPolicy(g, np.zeros((1, 3))).describe() == {"mode": "interp", "jump": None}
    assert GridPolicy(g, np.zeros((1, 3)), mode="commit").describe() == {
        "mode": "commit", "jump": DEFAULT_JUMP}


def test_scenario_key_selects_the_mode_and_is_checked():
    sc = load_scenario("dubins_centred")
    assert sc.verify.policy_mode == "commit" and sc.verify.policy_jump == DEFAULT_JUMP
    assert load_scenario("dubins").verify.policy_mode == "interp"
    with pytest.raises(ValueError, match="`verify.policy_mode` must be one of"):
        load_scenario("dubins", overrides=["verify.policy_mode=\"nearest\""])
    with pytest.raises(ValueError, match="`verify.policy_jump` must be a number"):
        load_scenario("dubins", overrides=["verify.policy_jump=2.0"])


def test_compiled_kernel_commit_matches_vectorized():
    from tests.test_verify import _unicycle

    prob, u0, comp = _unicycle()
    g = Grid([-2.0, -2.0, -np.pi], [2.0, 2.0, np.pi], (9, 11, 8), periodic=[False, False, True])
    rng = np.random.default_rng(4)
    # bang-bang tables with switches, and a smooth part on input 1
    table = np.stack([np.sign(rng.standard_normal(g.shape)) * 2.0,
                      0.3 * rng.standard_normal(g.shape)])
    pol = GridPolicy(g, table, mode="commit")
    x0 = prob.supply.sample(60, 2)
    kw = dict(dt=0.01, horizon=4.0, grid=g, compiled=comp, nominal=u0)
    a = simulate(prob, pol, x0, engine="compiled", **kw)
    b = simulate(prob, pol, x0, engine="vectorized", **kw)
    for f in ("clearance", "cost", "final", "t_unsafe"):
        np.testing.assert_allclose(getattr(a, f), getattr(b, f), rtol=1e-9, atol=1e-9)
    for f in ("unsafe", "start_unsafe", "left_grid", "diverged"):
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f))
    c = simulate(prob, pol.with_mode("interp"), x0, engine="compiled", **kw)
    assert not np.allclose(a.final, c.final)  # the mode reached the kernel


def test_load_policy_reads_the_recorded_mode(tmp_path):
    g = Grid([-1.0, -1.0], [1.0, 1.0], (11, 9))
    np.savez(tmp_path / "result.npz", policy=_switch_table(g), axis_0=g.axes[0],
             axis_1=g.axes[1], periodic=np.array([False, False]))
    assert load_policy(tmp_path).mode == "interp"  # no result.json: interp
    (tmp_path / "result.json").write_text(json.dumps(
        {"runtime_policy": {"mode": "commit", "jump": 0.7}}))
    p = load_policy(tmp_path)
    assert p.mode == "commit" and p.jump == 0.7
    assert load_policy(tmp_path, mode="interp").mode == "interp"
    (tmp_path / "result.json").write_text(json.dumps({"runtime_policy": {"mode": "x"}}))
    with pytest.raises(ValueError, match="result.json: `runtime_policy.mode` must be"):
        load_policy(tmp_path)


# ------------------------------------------------ the centred disc, independently simulated
def _rk4_dubins(pol, x0, *, dt=0.01, horizon=10.0, speed=1.0, w=1.5, center=(0.0, 0.0),
                radius=0.5):
    """Our own RK4 of px' = s cos h, py' = s sin h, h' = clip(u(x)): per-run smallest
    distance to the disc, judged after every step (heading wrapped into [-pi, pi))."""
    x = np.array(x0, dtype=float)

    def f(x):
        u = np.clip(pol(x)[0], -w, w)
        return np.stack([speed * np.cos(x[2]), speed * np.sin(x[2]), u])

    dmin = np.hypot(x[0] - center[0], x[1] - center[1]) - radius
    for _ in range(int(round(horizon / dt))):
        k1 = f(x)
        k2 = f(x + 0.5 * dt * k1)
        k3 = f(x + 0.5 * dt * k2)
        k4 = f(x + dt * k3)
        x = x + dt / 6.0 * (k1 + 2.0 * (k2 + k3) + k4)
        x[2] = np.mod(x[2] + np.pi, 2 * np.pi) - np.pi
        dmin = np.minimum(dmin, np.hypot(x[0] - center[0], x[1] - center[1]) - radius)
    return dmin, x


def _starts(n, seed):
    """Our own draw of phi_+ (N([-2, 0, 0], 0.01 I) truncated to the supply box, by
    rejection), not densafe's sampler, and not its seed."""
    rng = np.random.default_rng(seed)
    out = np.empty((3, 0))
    lo, hi = np.array([-2.3, -0.3, -0.3]), np.array([1.7 * -1, 0.3, 0.3])
    while out.shape[1] < n:
        x = rng.normal([-2.0, 0.0, 0.0], 0.1, (4 * n, 3)).T
        out = np.hstack([out, x[:, np.all((x >= lo[:, None]) & (x <= hi[:, None]), axis=0)]])
    return out[:, :n]


@pytest.fixture(scope="module")
def centred():
    sc = load_scenario("dubins_centred")
    assert sc.params.obstacles[0].center == (0.0, 0.0)
    res = synthesize(sc.problem(), sc.grid(), sc.synthesis,
                     density_options=sc.density_options(), progress=False)
    assert res.converged
    return sc, res


def _check_centred(sc, res, n):
    pol = res.controller(mode=sc.verify.policy_mode)
    assert pol.mode == "commit"
    dmin, xf = _rk4_dubins(pol, _starts(n, seed=20261221))
    assert int((dmin < 0).sum()) == 0, f"{int((dmin < 0).sum())}/{n} runs entered the disc"
    return dmin


@pytest.mark.slow  # > 10 s: make test-slow (the suite stays under 10 minutes)
def test_centred_disc_commit_safe_in_an_independent_simulation(centred):
    sc, res = centred
    dmin = _check_centred(sc, res, 2000)
    assert dmin.min() > 0.0


@pytest.mark.slow
def test_centred_disc_commit_safe_in_20000_independent_runs_and_in_verify(centred):
    """0/20000 in our own simulation and in densafe verify, where the multilinear policy of
    the same table is not safe on the same starts (measured 3/20000: the known failure,
    so that this test is known to test something)."""
    from densafe.app import verify_scenario

    sc, res = centred
    _check_centred(sc, res, 20000)
    dmin, _ = _rk4_dubins(res.controller(mode="interp"), _starts(20000, seed=20261221))
    assert int((dmin < 0).sum()) > 0
    ver = verify_scenario(sc, res.controller(mode="commit"), samples=20000, progress=False)
    assert ver["runtime_policy"] == {"mode": "commit", "jump": DEFAULT_JUMP}
    assert ver["controllers"]["u*"]["n_unsafe"] == 0
    assert ver["controllers"]["u0"]["n_unsafe"] > 0  # the disc does block the way


def test_export_refuses_a_commit_result(tmp_path):
    from densafe.export import export_policy

    g = Grid([-1.0, -1.0], [1.0, 1.0], (11, 9))
    np.savez(tmp_path / "result.npz", policy=_switch_table(g), axis_0=g.axes[0],
             axis_1=g.axes[1], periodic=np.array([False, False]))
    (tmp_path / "result.json").write_text(json.dumps(
        {"runtime_policy": {"mode": "commit", "jump": 0.5}}))
    with pytest.raises(ValueError, match="mode 'commit'.*cannot express"):
        export_policy(tmp_path, fmt="json")
    assert not (tmp_path / "policy.json").exists()
    (tmp_path / "result.json").write_text(json.dumps(
        {"runtime_policy": {"mode": "interp", "jump": None}}))
    (out,) = export_policy(tmp_path, fmt="json").files
    assert out.is_file()


def test_run_and_verify_record_the_mode(tmp_path, capsys):
    """`densafe run` of a small centred-disc grid in mode commit: result.json, verify.json
    and load_policy carry it; `densafe verify` keeps it."""
    from densafe.cli import main

    out = tmp_path / "run"
    argv = ["run", "dubins_centred", "--out", str(out), "--quiet",
            "--set", "grid.shape=[21,15,12]", "--set", "verify.samples=50",
            "--set", "density.n_trajectories=200", "--set", "synthesis.max_iter=3"]
    main(argv)
    res = json.loads((out / "result.json").read_text())
    ver = json.loads((out / "verify.json").read_text())
    assert res["runtime_policy"] == {"mode": "commit", "jump": 0.5}
    assert ver["runtime_policy"] == {"mode": "commit", "jump": 0.5}
    assert load_policy(out).mode == "commit"
    main(["verify", str(out), "--samples", "20", "--quiet"])
    assert json.loads((out / "verify.json").read_text())["runtime_policy"]["mode"] == "commit"
    capsys.readouterr()


def test_rollout_runs_a_commit_policy_through_its_own_call_not_the_interp_kernel():
    """The fused rollout kernel writes out multilinear interpolation only: a "commit"
    policy with compiled dynamics takes the buffered engine, equal to the generic one."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).parent))
    from pendulum_case import GRID, TABLE, F, P, rhs, x0_of

    from densafe.density import closed_loop, rollout

    com = GridPolicy(GRID, TABLE, mode="commit", jump=1e-6)  # commits in most cells
    kw = dict(t_s=0.05, n_steps=40, substeps=2, wrap=GRID.wrap)
    x0 = x0_of(50)
    a = rollout(closed_loop(F, com, compiled=(rhs, P)), x0, **kw)
    assert a.engine == "buffered"
    b = rollout(closed_loop(F, com), x0, **kw, engine="generic")
    np.testing.assert_array_equal(a.states, b.states)
    c = rollout(closed_loop(F, com.with_mode("interp"), compiled=(rhs, P)), x0, **kw)
    assert c.engine == "compiled" and not np.array_equal(a.states, c.states)
    with pytest.raises(ValueError, match="in mode 'interp'"):
        rollout(closed_loop(F, com, compiled=(rhs, P)), x0, **kw, engine="compiled")
