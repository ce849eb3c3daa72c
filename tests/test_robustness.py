"""[verify.robustness]: validation, each perturbation against a brute-force recursion or an
exact value, the nominal entry against densafe.verify, and the margin's bisection against
a brute-force search."""

from __future__ import annotations

import textwrap

import numpy as np
import pytest

from densafe.problem import ControlAffine, QuadraticCost, SafeControlProblem
from densafe.robustness import (
    Perturbation,
    Setup,
    check_table,
    compare,
    make,
    margin,
    simulate_perturbed,
)
from densafe.scenario import load_scenario
from densafe.supply import TruncatedGaussian
from densafe.verify import RunJudge, simulate

# A 1-D plant x' = u + bias, nominal controller u0 = clip(-k (x - 0.5)), danger x > 0.5 + c.
LINE = '''
from dataclasses import dataclass
import numpy as np
from densafe.problem import ControlAffine, QuadraticCost, SafeControlProblem
from densafe.supply import TruncatedGaussian

STATE_KEYS = ("x",)


@dataclass(frozen=True)
class Params:
    k: float = 4.0
    bias: float = 0.0
    c: float = 0.05


def u0(p):
    def u(x):
        return np.clip(-p.k * (np.asarray(x)[:1] - 0.5), -5.0, 5.0)
    return u


def distance(p):
    return lambda x: 0.5 + p.c - np.asarray(x)[0]


def problem(p):
    def drift(x):
        return np.full_like(np.asarray(x, dtype=float), p.bias)

    def g(x):
        return np.ones((1, 1) + np.asarray(x).shape[1:])

    return SafeControlProblem(
        dynamics=ControlAffine(drift, g), cost=QuadraticCost(R=np.eye(1), reference=u0(p)),
        kappa=1.0, u_lo=[-5.0], u_hi=[5.0], danger=lambda x: distance(p)(x) < 0,
        supply=TruncatedGaussian(mean=[0.0], cov=[1e-12], lo=[-1e-7], hi=[1e-7]),
        distance=distance(p))
'''


@pytest.fixture
def line(tmp_path):
    (tmp_path / "line.py").write_text(LINE)
    (tmp_path / "line.toml").write_text(textwrap.dedent("""
        [system]
        file = "line.py"
        [system.params]
        k = 4.0
        [grid]
        lo = [-1.0]
        hi = [2.0]
        shape = [31]
        [supply]
        mean = [0.0]
        cov = [1e-12]
        lo = [-1e-7]
        hi = [1e-7]
        [verify]
        dt = 0.01
        horizon = 3.0
        samples = 20
        """))

    def load(*over):
        return load_scenario(tmp_path / "line.toml", list(over))

    return load


def _recursion(x0, k, dt, steps, *, delay=0, hold=1, bias=0.0):
    """x_{j+1} = x_j + dt (u_j + bias) with u_j = clip(-k (x_{s(j) - delay} - 0.5)), s(j)
    the last sample instant, inputs held over a step (RK4 of x' = const is exact)."""
    xs = [x0]
    held = []
    u_hist = []
    for j in range(steps):
        if j % hold == 0:
            cur = float(np.clip(-k * (xs[j] - 0.5), -5, 5))
        u_hist.append(cur)
        held.append(cur)
        u = u_hist[max(0, j - delay)]
        xs.append(xs[j] + dt * (u + bias))
    return np.array(xs)


def test_table_errors_name_the_key():
    with pytest.raises(ValueError, match="verify.robustness.delays"):
        check_table({"delays": [0.1]})
    with pytest.raises(ValueError, match="verify.robustness.delay"):
        check_table({"delay": [-0.1]})
    with pytest.raises(ValueError, match="verify.robustness.rate"):
        check_table({"rate": 0})
    with pytest.raises(ValueError, match="verify.robustness.params.m"):
        check_table({"params": {"m": 1.5}})
    with pytest.raises(ValueError, match="verify.robustness.samples"):
        check_table({"samples": 0})
    assert check_table({"delay": 0.02, "noise": [0.1, 0.2]}) == {
        "delay": [0.02], "noise": [[0.1, 0.2]]}


def test_scenario_errors_name_the_key(line):
    with pytest.raises(ValueError, match="verify.robustness.noise"):
        line("verify.robustness={noise=[0.1, 0.2]}")
    with pytest.raises(ValueError, match="verify.robustness.rate"):
        line("verify.robustness={rate=[200.0]}")  # above 1 / dt = 100 Hz
    with pytest.raises(ValueError, match="verify.robustness.disturbance.y"):
        line("verify.robustness={disturbance={y=0.1}}")
    with pytest.raises(ValueError, match="verify.robustness.params.kk"):
        line("verify.robustness={params={kk=0.1}}")
    sc = line("verify.robustness={delay=[0.05], disturbance={x=0.1}}")
    assert sc.verify.robustness == {"delay": [0.05], "disturbance": {"x": 0.1}}
    with pytest.raises(ValueError, match="--margin"):
        margin(sc, {"u0": sc.nominal()}, "kk")


def _judge(sc):
    return RunJudge(sc.system.danger(sc.params), sc.system.distance(sc.params), None, "final")


@pytest.mark.parametrize("delay,hold", [(0, 2), (7, 1), (5, 3)])
def test_delay_and_hold_match_the_recursion(line, delay, hold):
    sc = line()
    x0 = np.array([[0.0, 0.2]])
    pert = Perturbation("p", delay_steps=delay, hold_steps=hold)
    r = simulate_perturbed(sc.problem(), sc.nominal(), x0, pert, dt=0.01, horizon=1.0,
                           judge=_judge(sc))
    for i in range(2):
        ref = _recursion(x0[0, i], 4.0, 0.01, 100, delay=delay, hold=hold)
        assert r.runs.final[0, i] == pytest.approx(ref[-1], abs=1e-12)
        assert r.runs.clearance[i] == pytest.approx((0.55 - ref).min(), abs=1e-12)


def test_make_rounds_delay_and_rate_to_steps(line):
    sc = line()
    kw = dict(n=1, m=1, dt=0.01, grid=sc.grid())
    assert make("delay", 0.034, **kw).delay_steps == 3
    assert make("rate", 25.0, **kw).hold_steps == 4


def _still(n_states=2):
    """x' = 0 whatever the input: the state stays at x0."""
    return SafeControlProblem(
        dynamics=ControlAffine(lambda x: np.zeros_like(x),
                               lambda x: np.zeros((x.shape[0], 1) + x.shape[1:])),
        cost=QuadraticCost(R=np.eye(1)), kappa=1.0, u_lo=[-1e3], u_hi=[1e3],
        danger=lambda x: np.zeros(x.shape[1:], dtype=bool),
        supply=TruncatedGaussian(mean=[0.0] * n_states, cov=[1.0] * n_states,
                                 lo=[-1.0] * n_states, hi=[1.0] * n_states))


def test_sensor_noise_has_the_given_std_per_state():
    prob = _still()
    seen = []

    def ctrl(x):
        seen.append(x.copy())
        return np.zeros((1, x.shape[1]))

    x0 = np.zeros((2, 500))
    pert = Perturbation("n", noise_std=np.array([0.1, 0.01]))
    simulate_perturbed(prob, ctrl, x0, pert, dt=0.1, horizon=2.0,
                       judge=RunJudge(prob.danger, None, None, "final"), seed=3)
    e = np.concatenate(seen, axis=1)
    np.testing.assert_allclose(e.std(axis=1), [0.1, 0.01], rtol=0.03)
    assert abs(np.corrcoef(e)[0, 1]) < 0.03


def test_input_noise_and_disturbance_enter_the_plant_exactly():
    prob = SafeControlProblem(
        dynamics=ControlAffine.linear([[0.0]], [[1.0]]), cost=QuadraticCost(R=np.eye(1)),
        kappa=1.0, u_lo=[-1e3], u_hi=[1e3], danger=lambda x: np.zeros(x.shape[1:], bool),
        supply=TruncatedGaussian(mean=[0.0], cov=[1.0], lo=[-1.0], hi=[1.0]))
    judge = RunJudge(prob.danger, None, None, "final")
    zero = lambda x: np.zeros((1, x.shape[1]))  # noqa: E731
    x0 = np.zeros((1, 4000))
    r = simulate_perturbed(prob, zero, x0, Perturbation("i", input_std=np.array([2.0])),
                           dt=0.01, horizon=1.0, judge=judge, seed=1)
    # x(1) = dt * sum of 100 draws of N(0, 2^2): std 2 * 0.01 * 10
    assert r.runs.final.std() == pytest.approx(0.2, rel=0.05)
    assert abs(r.runs.final.mean()) < 0.2 * 4 / np.sqrt(4000)
    r = simulate_perturbed(prob, zero, x0[:, :50], Perturbation("w", disturbance=np.array(
        [0.3])), dt=0.01, horizon=2.0, judge=judge, seed=1)
    np.testing.assert_allclose(np.abs(r.runs.final), 0.6, rtol=1e-12)
    assert 0 < (r.runs.final > 0).sum() < 50  # both signs drawn


def test_nominal_entry_equals_densafe_verify():
    sc = load_scenario("acc", ["verify.horizon=10.0"])
    su = Setup.of(sc)
    x0 = su.problem.supply.sample(50, np.random.default_rng(0))
    mine = su.run(sc.nominal(), x0, Perturbation("nominal"), seed=0).runs
    ref = simulate(su.problem, sc.nominal(), x0, dt=sc.verify.dt, horizon=sc.verify.horizon,
                   grid=su.grid, distance=sc.system.distance(sc.params),
                   goal=sc.system.goal(sc.params), engine="vectorized")
    np.testing.assert_array_equal(mine.final, ref.final)
    np.testing.assert_array_equal(mine.clearance, ref.clearance)
    np.testing.assert_allclose(mine.cost, ref.cost, rtol=1e-13)
    np.testing.assert_array_equal(mine.unsafe, ref.unsafe)


def test_parameter_mismatch_runs_each_sign_on_its_own_plant():
    sc = load_scenario("acc", ["verify.horizon=5.0"])
    su = Setup.of(sc)
    x0 = su.problem.supply.sample(6, np.random.default_rng(1))
    pert = make("params", {"mass": 0.2}, n=2, m=1, dt=sc.verify.dt, grid=su.grid)
    mine = su.run(sc.nominal(), x0, pert, seed=0).runs
    for j, f in enumerate((0.8, 1.2)):  # run i has sign combination i % 2
        plant = sc.system.problem(sc.system.params({"mass": 1650.0 * f}))
        ref = simulate(plant, sc.nominal(), x0[:, j::2], dt=sc.verify.dt,
                       horizon=sc.verify.horizon, grid=su.grid,
                       distance=sc.system.distance(sc.params), engine="vectorized")
        np.testing.assert_array_equal(mine.final[:, j::2], ref.final)
    # the controller is the nominal one: u0 of the nominal mass, not of the plant's
    assert not np.allclose(mine.final[:, 0], mine.final[:, 1], atol=1e-3)


def test_delay_margin_equals_brute_force(line):
    sc = line("verify.robustness={samples=3}")
    got = margin(sc, {"u0": sc.nominal()}, "delay")
    r = got["controllers"]["u0"]
    # brute force: the largest delay (in steps) with max x <= 0.5 + c over the horizon,
    # every smaller delay safe too
    safe = [(_recursion(0.0, 4.0, 0.01, 300, delay=d) <= 0.55).all() for d in range(60)]
    first_bad = safe.index(False)
    assert all(safe[:first_bad]) and first_bad > 2
    assert r["margin"] == pytest.approx((first_bad - 1) * 0.01)
    assert r["first_unsafe"] == pytest.approx(first_bad * 0.01)
    assert r["bounded"] and r["nominal_unsafe"] == 0
    assert r["unsafe_upper95"] == pytest.approx(1 - 0.05 ** (1 / 3))


def test_parameter_margin_brackets_the_equilibrium_threshold(line):
    # x' = -k (x - 0.5) + bias settles at 0.5 + bias (1 + f) / k: unsafe once bias (1+f)/k
    # exceeds c = 0.05 (bias 0.16, k 4: at f = 0.25) -- and reaching it takes time, so the
    # margin lies a little above 0.25 and below the next larger value tried
    sc = line("system.params.bias=0.16", "verify.horizon=6.0",
              "verify.robustness={samples=2}")
    r = margin(sc, {"u0": sc.nominal()}, "bias", rel_tol=0.02)["controllers"]["u0"]
    assert 0.25 <= r["margin"] < r["first_unsafe"] <= 0.4
    x = _recursion(0.0, 4.0, 0.01, 600, bias=0.16 * (1 - r["first_unsafe"]))
    y = _recursion(0.0, 4.0, 0.01, 600, bias=0.16 * (1 + r["first_unsafe"]))
    z = _recursion(0.0, 4.0, 0.01, 600, bias=0.16 * (1 + r["margin"]))
    assert (x <= 0.55).all() and (z <= 0.55).all() and not (y <= 0.55).all()


def test_compare_reports_every_entry_and_controller(line):
    sc = line("verify.robustness={samples=4, delay=[0.05, 0.2], rate=[20.0], "
              "noise=[0.01], input_noise=[0.1], params={k=0.1}, disturbance={x=0.01}}")
    out = compare(sc, {"u0": sc.nominal()})
    names = [e["kind"] for e in out["entries"]]
    assert names == ["nominal", "delay", "delay", "rate", "noise", "input_noise", "params",
                     "disturbance"]
    rows = {e["name"]: e["controllers"]["u0"] for e in out["entries"]}
    assert rows["nominal"]["n_unsafe"] == 0
    assert rows["delay 0.2 s"]["n_unsafe"] == 4  # brute force: unsafe from 15 steps on
    for r in rows.values():
        assert {"n_unsafe", "unsafe_upper95", "clearance_worst", "clearance_median",
                "goal_fraction", "mean_cost", "input_jumps_per_run", "n_left_grid"} <= set(r)
