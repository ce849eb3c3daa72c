"""Generic Monte Carlo verification: closed forms, engine agreement, periodic wrap, exits."""

import dataclasses
import json
import math

import numba
import numpy as np
import pytest

from densafe import ControlAffine, Grid, GridPolicy, QuadraticCost, SafeControlProblem
from densafe.supply import TruncatedGaussian
from densafe.systems import acc, dubins
from densafe.verify import clopper_pearson, exit_side, simulate, trajectories, verify


def test_clopper_pearson_known_values():
    lo, hi = clopper_pearson(0, 10_000)
    assert lo == 0.0 and hi == pytest.approx(1 - 0.05 ** (1 / 10_000), rel=1e-10)
    assert hi == pytest.approx(2.9955e-4, rel=1e-3)
    lo, hi = clopper_pearson(5, 100, two_sided=True)  # standard table values
    assert lo == pytest.approx(0.01643, abs=2e-5) and hi == pytest.approx(0.11284, abs=2e-5)
    assert clopper_pearson(10, 10)[1] == 1.0
    assert clopper_pearson(10, 10)[0] == pytest.approx(0.05 ** (1 / 10))
    with pytest.raises(ValueError, match="`k`"):
        clopper_pearson(11, 10)


def _line_problem(kappa=0.3):
    """x' = u on R, X_d = {x > 1}, distance 1 - x, cost u^2."""
    return SafeControlProblem(
        dynamics=ControlAffine.linear([[0.0]], [[1.0]]), cost=QuadraticCost(R=[[1.0]]),
        kappa=kappa, u_lo=[-1.0], u_hi=[1.0], danger=lambda x: x[0] > 1.0,
        supply=TruncatedGaussian([0.0], [0.01], [-0.1], [0.1]), distance=lambda x: 1.0 - x[0])


def test_closed_form_line():
    prob = _line_problem()
    x0 = np.array([[0.0, 0.5, -0.5]])
    dt, T = 1e-3, 3.0
    r = simulate(prob, lambda x: np.full((1, x.shape[1]), 0.5), x0, dt=dt, horizon=T,
                 grid=Grid([-2.0], [1.6], (10,)), goal=lambda x: x[0] >= 1.4)
    # x(t) = x0 + t/2 passes 1 at t = 2 (1 - x0): 2 s, 1 s, and 3 s = T (x(T) = 1, not > 1)
    np.testing.assert_allclose(r.t_unsafe, [2.0, 1.0, -1.0], atol=1.5 * dt)
    np.testing.assert_array_equal(r.unsafe, [True, True, False])
    np.testing.assert_allclose(r.final[0], x0[0] + T / 2, atol=1e-9)
    np.testing.assert_allclose(r.clearance, 1.0 - (x0[0] + T / 2), atol=1e-9)
    np.testing.assert_array_equal(r.left_grid, [False, True, False])  # 2.0 > 1.6
    np.testing.assert_array_equal(r.goal, [True, True, False])
    exact = 0.25 * (1 - math.exp(-prob.kappa * T)) / prob.kappa
    np.testing.assert_allclose(r.cost, exact, rtol=2 * prob.kappa * dt)  # left Riemann sum


def test_left_side_names_the_first_exit_in_closed_form():
    """x' = u on the square [-1, 1]^2 at constant inputs: the first bound each run crosses is
    known in closed form (the time to each face is its distance over the speed)."""
    prob = SafeControlProblem(
        dynamics=ControlAffine.linear(np.zeros((2, 2)), np.eye(2)),
        cost=QuadraticCost(R=np.eye(2)), kappa=0.5, u_lo=[-5.0, -5.0], u_hi=[5.0, 5.0],
        danger=lambda x: x[0] > 10.0, supply=TruncatedGaussian([0, 0], [0.01, 0.01],
                                                               [-0.1, -0.1], [0.1, 0.1]))
    g = Grid([-1.0, -1.0], [1.0, 1.0], (5, 5))
    # (start, input, code): axis 1 below lo at 0.5 s before axis 0 above hi at 1 s; axis 0
    # above hi at 0.5 s (axis 1's hi at 5 s); never; axis 0 below lo at 0.1 s; starting
    # outside above axis 1's hi; both faces crossed in the same step (lowest axis named)
    cases = [((0.0, 0.0), (1.0, -2.0), 2, 0.5), ((0.5, 0.0), (1.0, 0.2), 1, 0.5),
             ((0.0, 0.0), (0.0, 0.0), -1, -1.0), ((-0.9, 0.0), (-1.0, 0.0), 0, 0.1),
             ((0.0, 1.5), (0.0, 0.0), 3, 0.0), ((0.5, 0.5), (1.0, 1.0), 1, 0.5)]
    for start, u, code, t in cases:
        r = simulate(prob, lambda x, u=u: np.tile(np.array(u)[:, None], (1, x.shape[1])),
                     np.array(start)[:, None], dt=0.01, horizon=2.0, grid=g)
        assert r.left_side.tolist() == [code], (start, u)
        assert r.left_grid.tolist() == [code >= 0]
        # the first step past the face: within one step after the crossing
        assert (r.t_left[0] == t) if t <= 0 else (t - 1e-9 < r.t_left[0] <= t + 0.01 + 1e-9)
    x = np.array([[0.0, 1.2, -1.5, np.nan, 3.0], [0.0, -1.1, 0.0, 0.0, 2.0]])
    assert exit_side(x, g).tolist() == [-1, 1, 0, -1, 1]
    assert exit_side(x, None).tolist() == [-1] * 5
    per = Grid([-1.0, -np.pi], [1.0, np.pi], (5, 8), periodic=[False, True])
    assert exit_side(np.array([[0.0], [4.0]]), per).tolist() == [-1]  # wraps, never leaves


def test_verify_reports_where_runs_left_the_grid():
    """verify.json's ``left_grid_where`` counts the runs per axis and side, with how many of
    them were unsafe, and the console warns with the bound to widen."""
    prob = _line_problem()
    g = Grid([-2.0], [0.5], (10,))
    rep = verify(prob, {"u*": lambda x: np.where(x[:1] > 0.0, 1.0, -1.0)},
                 samples=200, seed=5, dt=0.01, horizon=3.0, grid=g)
    c = rep["u*"]
    # x0 > 0 runs right: past hi = 0.5 at 0.5 s - x0, then X_d (x > 1); x0 <= 0 runs left
    # from x0 >= -0.1 to -2 at t <= 2.0 s < 3 s: every run leaves, on one side or the other
    right = c.left_grid_where[0] if c.left_grid_where[0]["side"] == "hi" else \
        c.left_grid_where[1]
    left = [e for e in c.left_grid_where if e is not right][0]
    assert c.n_left_grid == 200 and right["runs"] + left["runs"] == 200
    assert right == {"axis": 0, "side": "hi", "runs": right["runs"], "unsafe": right["runs"],
                     "unsafe_first": 0}  # past hi = 0.5 before X_d (x > 1)
    assert left == {"axis": 0, "side": "lo", "runs": left["runs"], "unsafe": 0,
                    "unsafe_first": 0}
    assert c.n_unsafe == right["runs"] and 50 < right["runs"] < 150
    ver = json.loads(json.dumps(rep.to_dict()))
    from densafe.report import edge_lines

    line, = edge_lines(ver)
    assert "200 of 200 runs of u* left the grid's box" in line
    assert f"axis 0 above hi: {right['runs']} ({right['runs']} unsafe)" in line
    assert "`grid.hi[0]`" in line and "`grid.lo[0]`" in line
    assert edge_lines({"controllers": {"u*": {**ver["controllers"]["u*"],
                                               "n_left_grid": 0}}}) == []
    # with hi = 1.5 beyond X_d's edge x = 1 the runs going right are in X_d first: the box
    # did not fail them, and the warning says so instead of asking to widen it
    rep = verify(prob, {"u*": lambda x: np.ones((1, x.shape[1]))}, samples=50, seed=5,
                 dt=0.01, horizon=3.0, grid=Grid([-2.0], [1.5], (10,)))
    assert rep["u*"].left_grid_where == [{"axis": 0, "side": "hi", "runs": 50, "unsafe": 50,
                                          "unsafe_first": 50}]
    line, = edge_lines(rep.to_dict())
    assert "50 of them in X_d before they left" in line and "widen" not in line


def test_verify_counts_and_bound():
    prob = _line_problem()
    rep = verify(prob, {"slow": lambda x: np.full((1, x.shape[1]), 0.1),
                        "fast": lambda x: np.full((1, x.shape[1]), 1.0)},
                 samples=200, seed=3, dt=0.01, horizon=2.0)
    json.dumps(rep.to_dict())
    s, f = rep["slow"], rep["fast"]
    assert s.n_unsafe == 0 and s.unsafe_upper95 == pytest.approx(1 - 0.05 ** (1 / 200))
    assert f.n_unsafe == 200 and f.frac_unsafe == 1.0
    # slow ends at x0 + 0.2: clearance = 0.8 - x0, x0 from N(0, 0.01) on [-0.1, 0.1]
    assert 0.7 - 1e-9 <= s.clearance_worst <= s.clearance_median <= 0.9 + 1e-9
    assert s.goal_fraction is None
    with pytest.raises(ValueError, match="dt"):
        verify(prob, {}, samples=10, dt=-1.0, horizon=1.0)
    with pytest.raises(ValueError, match="samples"):
        verify(prob, {}, samples=0, dt=0.1, horizon=1.0)
    with pytest.raises(TypeError, match="controllers"):
        verify(prob, 3, samples=10, dt=0.1, horizon=1.0)


def test_periodic_heading_wraps_on_a_circle():
    """Constant turn rate w: a circle of radius s/w, closed form; the heading stays wrapped."""
    par = dubins.Params(speed=1.0, turn_rate_max=1.5)
    prob = dubins.problem(par)
    g = Grid([-5.0, -5.0, -np.pi], [5.0, 5.0, np.pi], (5, 5, 8), periodic=[False, False, True])
    w, T = 1.0, 10.0
    x0 = np.array([[0.0], [0.0], [0.0]])
    r = simulate(prob, lambda x: np.full((1, x.shape[1]), w), x0, dt=1e-3, horizon=T, grid=g,
                 distance=lambda x: np.full(x.shape[1:], 1.0))
    h = T * w
    np.testing.assert_allclose(r.final[:, 0], [np.sin(h), 1 - np.cos(h), dubins.wrap_angle(h)],
                               atol=1e-9)
    assert -np.pi <= r.final[2, 0] < np.pi and not r.left_grid[0]
    t, xs, _ = trajectories(prob, lambda x: np.full((1, x.shape[1]), w), x0, dt=1e-2,
                            horizon=T, grid=g)
    assert np.all((xs[:, 2] >= -np.pi) & (xs[:, 2] < np.pi))


def test_compiled_engine_matches_vectorized():
    par = acc.Params()
    prob = acc.problem(par)
    comp = acc.compiled(par)
    u0 = acc.u0(par)
    g = Grid([5.0, 0.0], [30.0, 120.0], (26, 31))
    rng = np.random.default_rng(0)
    pol = GridPolicy(g, 0.5 * rng.standard_normal((1,) + g.shape))  # exercises clipping
    x0 = prob.supply.sample(40, 1)
    kw = dict(dt=0.01, horizon=5.0, grid=g, compiled=comp, nominal=u0,
              goal=acc.goal(par))
    for c in (pol, u0):
        a = simulate(prob, c, x0, engine="compiled", **kw)
        b = simulate(prob, c, x0, engine="vectorized", **kw)
        for f in ("clearance", "cost", "final", "t_unsafe", "t_left"):
            np.testing.assert_allclose(getattr(a, f), getattr(b, f), rtol=1e-9, atol=1e-9)
        for f in ("unsafe", "start_unsafe", "left_grid", "diverged", "goal", "left_side"):
            np.testing.assert_array_equal(getattr(a, f), getattr(b, f))
    assert np.all(simulate(prob, u0, x0, **kw).cost == 0)  # u0 costs nothing (eq. 26)
    with pytest.raises(ValueError, match="compiled"):
        simulate(prob, lambda x: u0(x), x0, engine="compiled", **kw)


def test_compiled_engine_cost_follows_the_cost_reference():
    """The compiled kernel must not report eq. (26) against u0 for a cost whose reference is
    something else (issue 17: ACC with a zero reference reported a mean cost of 0 under u0).

    Zero reference: the compiled engine runs and its cost is the vectorized one, and not 0.
    A reference that is another controller: the automatic engine falls back to the
    vectorized one (same cost), and an explicit ``engine="compiled"`` is refused.
    """
    par = acc.Params()
    base = acc.problem(par)
    comp, u0 = acc.compiled(par), acc.u0(par)
    g = Grid([5.0, 0.0], [30.0, 120.0], (26, 31))
    x0 = base.supply.sample(30, 2)
    kw = dict(dt=0.01, horizon=5.0, grid=g, compiled=comp, nominal=u0, goal=acc.goal(par))
    zero = dataclasses.replace(base, cost=dataclasses.replace(base.cost, reference=None))
    a = simulate(zero, u0, x0, engine="compiled", **kw)
    b = simulate(zero, u0, x0, engine="vectorized", **kw)
    np.testing.assert_allclose(a.cost, b.cost, rtol=1e-9, atol=1e-12)
    assert np.all(a.cost > 0)  # u0 itself costs |u0|^2 against a zero reference
    half = dataclasses.replace(base, cost=dataclasses.replace(
        base.cost, reference=lambda x: 0.5 * np.asarray(u0(x))))
    c = simulate(half, u0, x0, **kw)  # the automatic engine
    d = simulate(half, u0, x0, engine="vectorized", **kw)
    np.testing.assert_allclose(c.cost, d.cost, rtol=1e-12)
    assert np.all(c.cost > 0)
    with pytest.raises(ValueError, match="reference"):
        simulate(half, u0, x0, engine="compiled", **kw)
    rep = verify(half, {"u*": u0}, samples=20, dt=0.01, horizon=5.0, grid=g, compiled=comp,
                 nominal=u0)
    assert rep.controllers["u*"].engine == "vectorized"
    assert rep.controllers["u0"].mean_cost > 0


# A unicycle with two inputs (turn rate, lateral push) and a periodic heading, compiled in
# the test: the compiled kernel's periodic wrap, two inputs, a full R and the box exits.
@numba.njit
def _uni_rhs(x, u, p, out):  # type: ignore[no-untyped-def]
    out[0] = p[0] * math.cos(x[2])
    out[1] = p[0] * math.sin(x[2]) + u[1]
    out[2] = u[0]


@numba.njit
def _uni_u0(x, p, out):  # type: ignore[no-untyped-def]
    out[0] = -0.8 * x[1] + 0.3 * math.sin(x[2])
    out[1] = -0.2 * x[1]


@numba.njit
def _uni_distance(x, p):  # type: ignore[no-untyped-def]
    return math.hypot(x[0] - p[1], x[1]) - p[2]


def _unicycle():
    from densafe.verify import CompiledSystem

    p = np.array([1.0, 1.0, 0.4])

    def dyn(x, u):
        return np.stack([p[0] * np.cos(x[2]), p[0] * np.sin(x[2]) + u[1], u[0]])

    def u0(x):
        return np.stack([-0.8 * x[1] + 0.3 * np.sin(x[2]), -0.2 * x[1]])

    def dist(x):
        return np.hypot(x[0] - p[1], x[1]) - p[2]

    prob = SafeControlProblem(
        dynamics=dyn, cost=QuadraticCost(R=[[1.0, 0.3], [0.3, 2.0]], reference=u0), kappa=0.4,
        u_lo=[-1.5, -0.5], u_hi=[1.5, 0.5], danger=lambda x: dist(x) < 0,
        supply=TruncatedGaussian([-1.0, 0.0, 0.0], [0.3, 0.3, 3.0], [-2.0, -2.0, -np.pi],
                                 [2.0, 2.0, np.pi]), distance=dist)
    return prob, u0, CompiledSystem(_uni_rhs, _uni_u0, _uni_distance, p)


def test_compiled_engine_periodic_two_inputs_matches_vectorized():
    prob, u0, comp = _unicycle()
    g = Grid([-2.0, -2.0, -np.pi], [2.0, 2.0, np.pi], (9, 11, 8), periodic=[False, False, True])
    rng = np.random.default_rng(4)
    pol = GridPolicy(g, 2.0 * rng.standard_normal((2,) + g.shape))  # clips, both inputs
    x0 = prob.supply.sample(60, 2)
    kw = dict(dt=0.01, horizon=4.0, grid=g, compiled=comp, nominal=u0)
    for c in (pol, u0):
        a = simulate(prob, c, x0, engine="compiled", **kw)
        b = simulate(prob, c, x0, engine="vectorized", **kw)
        for f in ("clearance", "cost", "final", "t_unsafe", "t_left"):
            np.testing.assert_allclose(getattr(a, f), getattr(b, f), rtol=1e-9, atol=1e-9)
        for f in ("unsafe", "start_unsafe", "left_grid", "diverged", "left_side"):
            np.testing.assert_array_equal(getattr(a, f), getattr(b, f))
        np.testing.assert_array_equal(a.left_side >= 0, a.left_grid)
        assert set(np.unique(a.left_side)) <= {-1, 0, 1, 2, 3}  # never the periodic axis
        assert np.all((a.final[2] >= -np.pi) & (a.final[2] < np.pi))
        assert 0 < a.left_grid.sum() < a.left_grid.size  # some runs leave the box, not all
        assert 0 < a.unsafe.sum() < a.unsafe.size
    assert np.all(simulate(prob, u0, x0, clip_input=False, **kw).cost == 0)  # eq. (26)
    assert np.all(simulate(prob, pol, x0, **kw).cost > 0)


@numba.njit
def _blowup_rhs(x, u, p, out):  # type: ignore[no-untyped-def]
    out[0] = x[0] * x[0] + u[0]


@numba.njit
def _blowup_u0(x, p, out):  # type: ignore[no-untyped-def]
    out[0] = 0.0


@numba.njit
def _blowup_distance(x, p):  # type: ignore[no-untyped-def]
    return 1.0 - 0.0 * x[0]


def test_compiled_engine_catches_finite_escape_time():
    """x' = x^2 escapes at t = 1 / x0; a zero grid policy and u0 = 0 both give it."""
    from densafe.verify import CompiledSystem

    comp = CompiledSystem(_blowup_rhs, _blowup_u0, _blowup_distance, np.zeros(1))
    prob = SafeControlProblem(
        dynamics=ControlAffine(lambda x: x * x, lambda x: np.ones((1, 1) + x.shape[1:])),
        cost=QuadraticCost(R=[[1.0]], reference=lambda x: np.zeros_like(x)), kappa=0.1,
        u_lo=[-1.0], u_hi=[1.0], danger=lambda x: np.zeros(x.shape[1:], dtype=bool),
        supply=TruncatedGaussian([0.0], [1.0], [-1.0], [1.0]),
        distance=lambda x: 1.0 - 0.0 * x[0])
    g = Grid([-1.0], [1e6], (4,))
    x0 = np.array([[0.5, 1.0, 2.0, -0.5]])
    dt = 1e-3
    for c in (GridPolicy(g, np.zeros((1, 4))), prob.cost.reference):
        r = simulate(prob, c, x0, dt=dt, horizon=3.0, grid=g, compiled=comp,
                     nominal=prob.cost.reference, engine="compiled")
        np.testing.assert_array_equal(r.diverged, [True, True, True, False])
        np.testing.assert_array_equal(r.unsafe, [True, True, True, False])
        np.testing.assert_allclose(r.t_unsafe[:3], [2.0, 1.0, 0.5], atol=5 * dt)
        assert r.t_unsafe[3] == -1.0 and r.final[0, 3] == pytest.approx(-0.5 / 2.5)
        np.testing.assert_array_equal(r.left_grid, [True, True, True, False])
        assert np.all(np.isfinite(r.final[0, :3]) & (r.final[0, :3] > 1e6))  # last finite
        v = simulate(prob, c, x0, dt=dt, horizon=3.0, grid=g, compiled=comp,
                     nominal=prob.cost.reference, engine="vectorized")
        np.testing.assert_array_equal(v.diverged, r.diverged)
        np.testing.assert_allclose(v.t_unsafe, r.t_unsafe, atol=1.5 * dt)


def test_sizes_are_refused_before_any_work():
    import time

    from densafe.resources import MAX_STEPS
    from densafe.verify import MAX_RUN_STEPS, check_size, verify_bytes

    prob = _line_problem()
    t0 = time.perf_counter()
    with pytest.raises(ValueError, match="time steps"):
        verify(prob, lambda x: 0 * x, samples=10, dt=1e-12, horizon=10.0)
    with pytest.raises(ValueError, match="time steps"):
        simulate(prob, lambda x: 0 * x, np.zeros((1, 1)), dt=0.01, horizon=1e9)
    with pytest.raises(ValueError, match="steps in all"):
        check_size(10**9, 1, 1, dt=0.01, horizon=100.0)
    with pytest.raises(MemoryError, match="GB of memory"):
        verify(prob, lambda x: 0 * x, samples=10**10 // 2, dt=1.0, horizon=1.0)
    assert time.perf_counter() - t0 < 5.0
    # the limits are the documented ones, exactly at the boundary
    assert check_size(1, 1, 1, dt=1.0, horizon=float(MAX_STEPS)) == MAX_STEPS
    assert check_size(MAX_RUN_STEPS // 1000, 1, 1, dt=0.01, horizon=10.0) == 1000
    assert verify_bytes(10, 2, 1, 5) == 10 * (16 + 2 * (16 + 29)) + 5 * 8 * (24 + 6 + 8)


def test_the_compiled_engine_on_threads_is_bit_equal_to_one_thread(monkeypatch):
    """verify()'s compiled engine shares its chunks of runs out among threads (the kernel
    releases the GIL); every run is independent, so every run's result is the same bit for
    bit."""
    import densafe.verify as V

    par = acc.Params()
    prob = acc.problem(par)
    g = Grid([5.0, 0.0], [30.0, 120.0], (26, 31))
    pol = GridPolicy(g, 0.5 * np.random.default_rng(3).standard_normal((1,) + g.shape))
    kw = dict(samples=300, dt=0.01, horizon=4.0, grid=g, compiled=acc.compiled(par),
              nominal=acc.u0(par), goal=acc.goal(par), seed=5, chunk=40)  # 8 chunks
    runs: dict[bool, dict[str, object]] = {}
    threads: dict[bool, list[int]] = {}
    real_summarize, real_tasks = V.summarize_runs, V.run_tasks
    for mode in (False, True):
        monkeypatch.setattr(V, "PARALLEL", mode)
        got: dict[str, object] = {}
        used: list[int] = []

        def summarize(name, r, *a, got=got):
            got[name] = r
            return real_summarize(name, r, *a)

        def tasks(task, n, t, used=used):
            used.append(t)
            return real_tasks(task, n, t)

        monkeypatch.setattr(V, "summarize_runs", summarize)
        monkeypatch.setattr(V, "run_tasks", tasks)
        rep = verify(prob, {"u*": pol}, **kw)
        assert {c.engine for c in rep.controllers.values()} == {"compiled"}
        runs[mode], threads[mode] = got, used
    assert threads[False] == [1, 1] and min(threads[True]) >= 2
    for nm in ("u*", "u0"):
        a, b = runs[False][nm], runs[True][nm]
        assert a.unsafe.size == 300
        for f in dataclasses.fields(a):
            np.testing.assert_array_equal(getattr(a, f.name), getattr(b, f.name),
                                          err_msg=f"{nm}: {f.name}")


def test_verify_takes_the_scenarios_verify_settings():
    """`settings=VerifySettings(...)` is the keywords' check, field for field; a keyword
    beside it replaces its field; without it `dt` and `horizon` must be given."""
    from densafe.scenario import VerifySettings

    prob = _line_problem()
    ctrl = {"slow": lambda x: np.full((1, x.shape[1]), 0.1),
            "fast": lambda x: np.full((1, x.shape[1]), 0.6)}
    vs = VerifySettings(samples=150, seed=4, dt=0.02, horizon=2.0, chunk=40, clip_input=False)
    by_kw = verify(prob, ctrl, samples=150, seed=4, dt=0.02, horizon=2.0, chunk=40,
                   clip_input=False).to_dict()
    by_settings = verify(prob, ctrl, settings=vs).to_dict()
    for d in (by_kw, by_settings):
        for r in d["controllers"].values():
            r.pop("wall_s", None)
    assert by_settings == by_kw
    assert by_settings["samples"] == 150 and by_settings["clip_input"] is False
    # "fast" reaches x0 + 1.2 > 1 in 2 s (x0 in [-0.1, 0.1]), x0 + 0.3 < 1 in 0.5 s
    over = verify(prob, ctrl, settings=vs, samples=20, horizon=0.5).to_dict()
    assert over["samples"] == 20 and over["horizon"] == 0.5 and over["dt"] == 0.02
    assert over["controllers"]["fast"]["n_unsafe"] == 0
    assert by_settings["controllers"]["fast"]["n_unsafe"] == 150
    with pytest.raises(TypeError, match="`dt`"):
        verify(prob, ctrl, samples=10, horizon=1.0)
    with pytest.raises(TypeError, match="`horizon`"):
        verify(prob, ctrl, samples=10, dt=0.1)
    with pytest.raises(TypeError, match="`settings`"):
        verify(prob, ctrl, settings={"dt": 0.1})


def _reference_trajectories(prob, controller, x0, dt, horizon, grid=None, n_records=400):
    """The recorder of the first version, written out: one controller, its own batch."""
    from densafe.integrators import rk4_step

    lo, hi = prob.u_lo[:, None], prob.u_hi[:, None]

    def pol(x):
        return np.clip(np.asarray(controller(x), float).reshape(1, x.shape[1]), lo, hi)

    def f(x):
        return np.asarray(prob.dynamics(x, pol(x)), float)

    n_steps = int(round(horizon / dt))
    every = max(1, n_steps // n_records)
    x = np.array(x0, float) if grid is None else grid.wrap(np.array(x0, float))
    ts, xs, us = [0.0], [x.copy()], [pol(x)]
    for k in range(1, n_steps + 1):
        with np.errstate(all="ignore"):
            x = rk4_step(f, x, dt)
        x = np.where(np.isfinite(x), x, np.nan)
        x[:, ~np.all(np.isfinite(x), axis=0)] = np.nan
        if grid is not None:
            x = grid.wrap(x)
        if k % every == 0:
            ts.append(k * dt)
            xs.append(x.copy())
            ok = np.all(np.isfinite(x), axis=0)
            u = np.full((1, x.shape[1]), np.nan)
            if ok.any():
                u[:, ok] = pol(x[:, ok])
            us.append(u)
    return np.asarray(ts), np.stack(xs), np.stack(us)


def test_trajectories_many_equals_separate_runs_bit_for_bit():
    """One batch of several controllers (the figures' runs of u* and u0) gives each
    controller's runs exactly: a grid policy, a callable, and one whose runs blow up."""
    from densafe.verify import trajectories_many

    par = dubins.Params(speed=1.0, turn_rate_max=1.5)
    prob = dubins.problem(par)
    g = Grid([-5.0, -5.0, -np.pi], [5.0, 5.0, np.pi], (9, 9, 12), periodic=[False, False, True])
    rng = np.random.default_rng(3)
    gp = GridPolicy(g, 1.5 * np.tanh(rng.standard_normal((1,) + g.shape)))

    def smooth(x):
        return np.sin(x[0:1] + 2.0 * x[2:3])

    def blows_up(x):  # runs that reach x > 0.4 get a NaN input: they stop there
        return np.where(x[0:1] > 0.4, np.nan, 0.8)

    x0 = np.array([[0.0, 0.3, -1.0, 0.45], [0.0, 0.2, 1.0, -0.3], [0.1, -2.0, 3.0, 0.0]])
    kw = {"dt": 1e-2, "horizon": 3.0, "grid": g, "n_records": 50}
    t, runs = trajectories_many(prob, [gp, smooth, blows_up], x0, **kw)
    for c, (xs, us) in zip([gp, smooth, blows_up], runs, strict=True):
        tr, xr, ur = _reference_trajectories(prob, c, x0, **kw)
        assert np.array_equal(t, tr)
        assert np.array_equal(xs, xr, equal_nan=True) and np.array_equal(us, ur, equal_nan=True)
        t1, x1, u1 = trajectories(prob, c, x0, **kw)
        assert np.array_equal(x1, xr, equal_nan=True) and np.array_equal(u1, ur, equal_nan=True)
    last = runs[2][0][-1, 0]  # the NaN path: some runs of `blows_up` stopped, some did not
    assert np.isnan(last).any() and np.isfinite(last).any()
    with pytest.raises(ValueError, match="controllers"):
        trajectories_many(prob, [], x0, **kw)
    with pytest.raises(TypeError, match=r"controllers\[1\]"):
        trajectories_many(prob, [gp, 3.0], x0, **kw)
