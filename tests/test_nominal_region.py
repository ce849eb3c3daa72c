"""The nominal region: where u0 is exactly optimal, given to the primal as Dirichlet data
(issue 15, item 4).

The sets are checked against closed forms on a 1-D system whose nominal closed loop is
known (x' = u, u0 = -x, |u| <= 1: the loop runs monotonically to 0 and u0 saturates
exactly where |x| > 1), and the Dirichlet rows against the same problem built explicitly
with zero dynamics and cost on the region (plain callables, another improvement path).
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import trapezoid

from densafe import ControlAffine, Grid, QuadraticCost, SafeControlProblem, TruncatedGaussian
from densafe.engine import SerialEngine, nominal_loops, nominal_region
from densafe.errors import InvalidInput
from densafe.hjb import solve_hjb
from densafe.synthesis import synthesize

GRID = Grid([-2.0], [2.0], (81,))  # dx = 0.05
X = GRID.points()[0]


def _problem(danger, state_cost=None, kappa=1.0):
    return SafeControlProblem(
        dynamics=ControlAffine.linear([[0.0]], [[1.0]]),
        cost=QuadraticCost(R=[[1.0]], reference=lambda x: -x[:1], state_cost=state_cost),
        kappa=kappa, u_lo=[-1.0], u_hi=[1.0], danger=danger,
        supply=TruncatedGaussian([-0.5], [0.01], [-0.8], [-0.2]))


def _region(problem, margin):
    return nominal_region(problem, GRID, problem.danger_mask(GRID), [margin])


def test_region_is_where_u0_is_unsaturated_when_the_danger_is_out_of_reach():
    prob = _problem(lambda x: x[0] >= 1.6 - 1e-12)
    region = _region(prob, 0.2)
    # the loop of u0 = -x runs to 0 without passing 1.35 (the danger nodes dilated by
    # 0.2 m + half a cell): only the saturation |x| > 1 removes nodes
    np.testing.assert_array_equal(region, np.abs(X) <= 1.0 + 1e-9)


def test_region_excludes_the_starts_whose_loop_passes_near_the_danger():
    prob = _problem(lambda x: (x[0] >= 0.5 - 1e-12) & (x[0] <= 0.7 + 1e-12))
    region = _region(prob, 0.1)
    # danger nodes 0.5..0.7, dilated by ceil(0.1 / 0.05 + 0.5) = 3 cells: 0.35..0.85; every
    # start above 0.35 crosses it on its way to 0, every start below -1 saturates
    np.testing.assert_array_equal(region, (X >= -1.0 - 1e-9) & (X < 0.35 - 1e-9))


def test_a_state_cost_leaves_only_its_zero():
    prob = _problem(lambda x: x[0] >= 1.6 - 1e-12, state_cost=lambda x: x[0] ** 2)
    region = _region(prob, 0.2)
    np.testing.assert_array_equal(region, np.abs(X) < 1e-9)


def test_no_region_without_a_nominal_controller():
    prob = SafeControlProblem(
        dynamics=ControlAffine.linear([[0.0]], [[1.0]]), cost=QuadraticCost(R=[[1.0]]),
        kappa=1.0, u_lo=[-1.0], u_hi=[1.0], danger=lambda x: x[0] >= 1.6,
        supply=TruncatedGaussian([-0.5], [0.01], [-0.8], [-0.2]))
    assert _region(prob, 0.2) is None


def _oscillator():
    """A damped oscillator driven on its velocity, a box of danger, and a known region."""
    grid = Grid([-2.0, -1.0], [2.0, 1.0], (41, 21))
    x = grid.points()
    danger = (np.abs(x[0] - 1.0) < 0.3) & (np.abs(x[1]) < 0.3)
    dyn = ControlAffine(lambda z: np.stack([z[1], -z[0] - z[1]]),
                        lambda z: np.broadcast_to(np.array([[0.0], [1.0]]).reshape(
                            (2, 1) + (1,) * (z.ndim - 1)), (2, 1) + z.shape[1:]))
    cost = QuadraticCost(R=[[1.0]], reference=lambda z: -0.5 * z[1:2])
    known = (x[0] < -1.0) & (np.abs(x[1]) < 0.5)
    u0 = np.clip(-0.5 * x[1:2], -2.0, 2.0)
    return grid, x, danger, dyn, cost, known, u0


def test_dirichlet_rows_equal_the_problem_built_with_zero_dynamics_there():
    grid, x, danger, dyn, cost, known, u0 = _oscillator()
    sol = solve_hjb(grid, dynamics=dyn, cost=cost, kappa=0.5, u_lo=[-2.0], u_hi=[2.0],
                    sigma=50.0, danger=danger, known=known, known_policy=u0)
    assert sol.converged
    assert np.all(sol.value[known] == 0.0)
    np.testing.assert_array_equal(sol.policy[:, known], u0[:, known])
    off = ~known

    def plain_dyn(z, u):
        return np.where(off, dyn(z, u), 0.0)

    def plain_cost(z, u):
        return np.where(off, cost(z, u), 0.0)

    ref = solve_hjb(grid, dynamics=plain_dyn, cost=plain_cost, kappa=0.5, u_lo=[-2.0],
                    u_hi=[2.0], sigma=50.0, danger=danger & off)
    assert ref.converged and ref.improvement != sol.improvement
    np.testing.assert_allclose(sol.value, ref.value, rtol=1e-6, atol=1e-8)
    np.testing.assert_allclose(sol.policy[:, off], ref.policy[:, off], atol=1e-5)
    # and the region matters: without it V > 0 there (the scheme's diffusion)
    free = solve_hjb(grid, dynamics=dyn, cost=cost, kappa=0.5, u_lo=[-2.0], u_hi=[2.0],
                     sigma=50.0, danger=danger)
    assert free.value[known].max() > 1e-3


@pytest.mark.parametrize("kw, match", [
    (dict(known=np.ones((41, 21), bool)), "known_policy"),
    (dict(known_policy=np.zeros((1, 41, 21))), "needs `known`"),
    (dict(known=np.ones((41, 20), bool), known_policy=np.zeros((1, 41, 21))), "shape"),
    (dict(known=np.ones((41, 21), bool), known_policy=np.full((1, 41, 21), 5.0)), "box"),
    (dict(known=np.ones((41, 21), bool), known_policy=np.zeros((2, 41, 21))), "shape"),
])
def test_bad_known_arguments_are_refused(kw, match):
    grid = Grid([-2.0, -1.0], [2.0, 1.0], (41, 21))
    with pytest.raises(InvalidInput, match=match):
        solve_hjb(grid, dynamics=ControlAffine.linear(np.zeros((2, 2)), [[0.0], [1.0]]),
                  cost=QuadraticCost(R=[[1.0]]), kappa=0.5, u_lo=[-2.0], u_hi=[2.0], **kw)


GOAL = np.array([2.0, 0.0])


def _robot(gain=0.8):
    """A 2-D robot x' = u, u0 straight towards a goal behind a disc (``gain`` > 1: u0
    leaves the input box far from the goal)."""
    goal = GOAL

    def u0(z):
        return np.clip(goal.reshape((2,) + (1,) * (z.ndim - 1)) - z, -1.0, 1.0) * gain

    prob = SafeControlProblem(
        dynamics=ControlAffine(lambda z: np.zeros_like(z),
                               lambda z: np.broadcast_to(np.eye(2).reshape(
                                   (2, 2) + (1,) * (z.ndim - 1)), (2, 2) + z.shape[1:])),
        cost=QuadraticCost(R=np.eye(2), reference=u0), kappa=0.5,
        u_lo=[-1.0, -1.0], u_hi=[1.0, 1.0],
        danger=lambda z: (z[0] - 0.3) ** 2 + z[1] ** 2 < 0.3 ** 2,
        supply=TruncatedGaussian([-1.0, 0.0], [0.01, 0.01], [-1.2, -0.2], [-0.8, 0.2]))
    return prob, Grid([-2.0, -1.5], [3.0, 1.5], (51, 31)), u0


@pytest.mark.parametrize("gain", [0.8, 2.0])
def test_synthesis_pins_u0_on_the_region_and_stays_safe(gain):
    """gain 0.8: u0 never saturates, the region's value is 0; gain 2.0: u0 saturates far
    from the goal, and the region's value is the loop's own cost, positive there."""
    prob, grid, u0 = _robot(gain)
    goal = GOAL
    res = synthesize(prob, grid, progress=False, max_iter=40,
                     density_options=dict(n_trajectories=400, bandwidth_cells=1.5, t_s="auto"))
    assert res.converged
    n_known = res.nominal_region_nodes
    assert n_known > 0
    eng = SerialEngine(prob, grid)
    h = 1.5 * np.asarray(grid.spacing)  # the kernel's half-width, plus the stencil's cell
    region, value = nominal_loops(prob, grid, eng.danger, h + np.asarray(grid.spacing),
                                  saturated=True)
    assert int(region.sum()) == n_known
    np.testing.assert_array_equal(res.value[region], value[region])
    assert (value.max() > 0.01) == (gain > 1.0)
    if gain > 1.0:  # the zero-cost region alone is smaller
        assert nominal_region(prob, grid, eng.danger, h + np.asarray(grid.spacing)
                              ).sum() < n_known
    np.testing.assert_allclose(res.policy[:, region],
                               np.clip(u0(grid.points()), -1.0, 1.0)[:, region])
    off = synthesize(prob, grid, progress=False, max_iter=40, nominal_region=False,
                     density_options=dict(n_trajectories=400, bandwidth_cells=1.5,
                                          t_s="auto"))
    assert off.converged and off.nominal_region_nodes is None
    # own RK4 of u* from fresh starts: never in the disc, and at the goal in the end
    pol = res.controller()
    z = prob.supply.sample(300, np.random.default_rng(3))
    hit = prob.danger(z).copy()
    dt = 0.01
    for _ in range(1500):
        def f(s):
            return prob.dynamics(s, pol(s))
        k1 = f(z)
        k2 = f(z + 0.5 * dt * k1)
        k3 = f(z + 0.5 * dt * k2)
        k4 = f(z + dt * k3)
        z = z + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        hit |= prob.danger(z)
    assert not hit.any()
    assert np.all(np.linalg.norm(z - goal[:, None], axis=0) < 0.1)


@pytest.mark.parametrize("gain", [0.8, 2.0])
def test_the_adjoint_stays_the_exact_dual_of_the_primal_with_the_region(gain):
    """With a saturating u0 the region's rows charge ``kappa V_known``: the adjoint's
    dual cost must count them (``Engine.running_cost``) for the identity to hold."""
    prob, grid, _ = _robot(gain)
    res = synthesize(prob, grid, progress=False, max_iter=40, density="adjoint")
    assert res.converged and res.nominal_region_nodes > 0
    for h in res.history:
        assert h["mass_check"]
        assert h["primal_cost"] == pytest.approx(h["dual_cost"] + h["penalty_cost"], rel=1e-6)


def test_the_region_does_not_depend_on_the_chunking(monkeypatch):
    import densafe.engine as engine

    prob, grid, _ = _robot()
    danger = prob.danger_mask(grid)
    whole = nominal_region(prob, grid, danger, [0.3, 0.3])
    monkeypatch.setattr(engine, "_REGION_CHUNK", 97)
    np.testing.assert_array_equal(nominal_region(prob, grid, danger, [0.3, 0.3]), whole)
    assert 0 < whole.sum() < grid.size


@pytest.mark.parametrize("name", ["segway", "acc"])
def test_the_compiled_region_is_the_numpy_region_node_for_node(name):
    """With the system's compiled parts the region's test runs in one kernel per node; it
    must keep exactly the nodes the numpy path keeps (shipped scenarios, a coarser grid for
    the Segway), and a problem whose danger set is wider than ``distance < 0`` (a grid
    margin) must not take it."""
    from densafe.engine import _compiled_region_ok
    from densafe.scenario import load_scenario

    rr = load_scenario(name, ["grid.shape=[25, 8, 10, 8]"] if name == "segway" else []
                       ).resolve()
    prob, grid = rr.problem, rr.grid
    danger = prob.danger_mask(grid)
    margin = (1.0 if name == "segway" else 3.0) * np.asarray(grid.spacing)
    assert _compiled_region_ok(prob, rr.compiled, grid)
    fast = nominal_region(prob, grid, danger, margin, compiled=rr.compiled)
    slow = nominal_region(prob, grid, danger, margin)
    assert slow is not None and fast is not None
    np.testing.assert_array_equal(fast, slow)
    # and with the saturated loops: the same nodes, the same cost to the arithmetic's
    # rounding (the two evaluate the model and the quadrature's discount differently)
    fr, fv = nominal_loops(prob, grid, danger, margin, saturated=True, compiled=rr.compiled)
    sr, sv = nominal_loops(prob, grid, danger, margin, saturated=True)
    np.testing.assert_array_equal(fr, sr)
    np.testing.assert_allclose(fv, sv, rtol=1e-9, atol=1e-12)
    assert sr.sum() >= slow.sum() and (sv > 0).any() == (name == "segway")
    if name == "segway":
        assert 0 < slow.sum() < slow.size
        wide = load_scenario("segway", ["grid.shape=[25, 8, 10, 8]",
                                        "system.params.margin=0.04"]).resolve()
        assert not _compiled_region_ok(wide.problem, wide.compiled, wide.grid)


def test_the_step_moves_no_state_more_than_half_a_cell():
    """The per-state step: half a cell at the state's own speed, capped, and halved while a
    later RK4 stage is faster (here ``x' = 10 x^2`` speeds up along the step); a state
    whose step cannot be made short enough (a non-finite rate) is marked NaN."""
    from densafe.engine import _region_step

    def closed(x):
        return 10.0 * x ** 2

    dx = np.array([0.05])
    x = np.array([[1.0, 0.5, 0.01, 0.0, np.inf]])
    left = np.array([1.0, 1.0, 1.0, 1.0, 1.0])
    with np.errstate(invalid="ignore"):
        xn, h, _ = _region_step(closed, x, closed(x), left, 0.2, dx)
    step = np.abs(xn - x)[0]
    assert np.all(step[:4] <= 0.025) and np.isnan(xn[0, 4])
    # x = 1: half a cell at its speed (0.0025) moves it 0.0256 > 0.025: halved once
    assert h[0] == 0.5 * 0.5 / (10.0 / 0.05)
    # x = 0.5: 0.01 at its speed moves it 0.0263 (exactly 0.5 / 0.95 - 0.5): halved once
    assert h[1] == 0.5 * 0.5 / (10.0 * 0.25 / 0.05)
    # slow states take the cap; the step never exceeds the time left
    assert h[2] == 0.2 and h[3] == 0.2
    xn, h, _ = _region_step(closed, x[:, 2:4], closed(x[:, 2:4]), np.array([0.05, 0.0]), 0.2, dx)
    assert h[0] == 0.05 and h[1] == 0.0


def test_the_region_steps_are_fewer_than_the_global_step_and_keep_the_region():
    """On the 1-D loop x' = -x the per-state step lets the slow states near 0 take the cap,
    and the region is still exactly the closed form (u0 unsaturated, danger out of reach)."""
    calls = []

    def counting(x):
        calls.append(np.asarray(x).shape[-1])
        return x[0] >= 1.6 - 1e-12

    prob = _problem(counting)
    n0 = len(calls)  # the problem's own checks and the danger mask
    region = _region(prob, 0.2)
    calls = calls[n0:]
    np.testing.assert_array_equal(region, np.abs(X) <= 1.0 + 1e-9)
    # the global step was half a cell at the fastest node speed (|u| <= 1: 20 cells/s),
    # 0.025 s, 277 steps over T = ln(1000) (279 calls); the cap here is 1 / L = 1 s
    # (L = 1 cell/s per cell) where u0 is unsaturated, min(1, T / 50) = 0.138 s: 74 calls
    assert len(calls) < 277 / 3


def test_saturated_loops_carry_their_own_cost_in_closed_form():
    """x' = u, u0 = -x, |u| <= 1, kappa = 1: from |x0| = 1 + a the loop runs at u = -sign x
    for a time a, at the cost rate (a - t)^2, so V = int_0^a e^-t (a - t)^2 dt
    = a^2 - 2 a + 2 - 2 e^-a; 0 where u0 never saturates (|x0| <= 1)."""
    prob = _problem(lambda x: x[0] >= 1.6 - 1e-12)
    danger = prob.danger_mask(GRID)
    region, value = nominal_loops(prob, GRID, danger, [0.2], saturated=True)
    # only the danger's reach removes nodes now (0.2 m + half a cell, 5 cells: 1.35)
    np.testing.assert_array_equal(region, X < 1.35 - 1e-9)
    a = np.maximum(np.abs(X) - 1.0, 0.0)
    exact = a ** 2 - 2.0 * a + 2.0 - 2.0 * np.exp(-a)
    np.testing.assert_allclose(value[region], exact[region], rtol=1e-3, atol=1e-6)
    assert np.all(value[~region] == 0.0) and value[0] > 0.26  # a = 1: 1 - 2 / e
    # without `saturated` the value is 0 and the region the unsaturated nodes
    zr, zv = nominal_loops(prob, GRID, danger, [0.2])
    np.testing.assert_array_equal(zr, np.abs(X) <= 1.0 + 1e-9)
    assert not zv.any()
    # a state cost keeps the zero-cost test (u0 is not the free optimum there)
    sc = _problem(lambda x: x[0] >= 1.6 - 1e-12, state_cost=lambda x: x[0] ** 2)
    r2, v2 = nominal_loops(sc, GRID, sc.danger_mask(GRID), [0.2], saturated=True)
    np.testing.assert_array_equal(r2, np.abs(X) < 1e-9)
    assert not v2.any()


def test_the_loop_cost_matches_a_fine_quadrature_of_the_exact_loop():
    """x' = -x whatever the input; u0 = -2x, clipped to [-1, 1] beyond |x| = 0.5, so the
    loop x0 e^-t saturates until 2|x| = 1 at the cost rate (2|x| - 1)^2, discounted at
    kappa = 0.5; compared with a trapezoid rule on 2 x 10^5 points of the exact loop."""
    prob = SafeControlProblem(
        dynamics=ControlAffine.linear([[-1.0]], [[0.0]]),
        cost=QuadraticCost(R=[[1.0]], reference=lambda x: -2.0 * x[:1]),
        kappa=0.5, u_lo=[-1.0], u_hi=[1.0], danger=lambda x: x[0] >= 3.0,
        supply=TruncatedGaussian([-0.5], [0.01], [-0.8], [-0.2]))
    grid = Grid([-2.0], [2.0], (81,))
    region, value = nominal_loops(prob, grid, prob.danger_mask(grid), [0.1], saturated=True)
    x0 = grid.points()[0]
    assert region.all()
    # exact: x(t) = x0 e^-t, rate (2|x| - 1)^2 while 2|x| > 1, discounted at 0.5
    t = np.linspace(0.0, np.log(1000.0) / 0.5, 200001)
    xs = np.abs(x0)[:, None] * np.exp(-t)[None, :]
    rate = np.maximum(2.0 * xs - 1.0, 0.0) ** 2 * np.exp(-0.5 * t)[None, :]
    exact = trapezoid(rate, t, axis=1)
    np.testing.assert_allclose(value, exact, rtol=2e-3, atol=1e-7)


def test_dirichlet_values_equal_the_problem_built_with_their_cost_there():
    """``known_value``: the rows of the region read ``kappa V = kappa V_known``, the same
    as zero dynamics and a running cost ``kappa V_known`` there (plain callables)."""
    grid, x, danger, dyn, cost, known, u0 = _oscillator()
    vk = np.where(known, 0.3 + 0.1 * x[0] ** 2, 0.0)
    sol = solve_hjb(grid, dynamics=dyn, cost=cost, kappa=0.5, u_lo=[-2.0], u_hi=[2.0],
                    sigma=50.0, danger=danger, known=known, known_policy=u0, known_value=vk)
    assert sol.converged
    np.testing.assert_allclose(sol.value[known], vk[known], rtol=1e-9)
    off = ~known
    ref = solve_hjb(grid, dynamics=lambda z, u: np.where(off, dyn(z, u), 0.0),
                    cost=lambda z, u: np.where(off, cost(z, u), 0.5 * vk), kappa=0.5,
                    u_lo=[-2.0], u_hi=[2.0], sigma=50.0, danger=danger & off)
    assert ref.converged
    np.testing.assert_allclose(sol.value, ref.value, rtol=1e-6, atol=1e-8)
    np.testing.assert_allclose(sol.policy[:, off], ref.policy[:, off], atol=1e-5)
    for bad in (np.full(grid.shape, np.nan), -vk - 1.0, np.zeros((41, 20))):
        with pytest.raises(InvalidInput, match="known_value"):
            solve_hjb(grid, dynamics=dyn, cost=cost, kappa=0.5, u_lo=[-2.0], u_hi=[2.0],
                      known=known, known_policy=u0, known_value=bad)


def test_a_saturated_loop_joins_only_where_it_costs_no_more_than_the_free_optimum():
    """x1 periodic, x1' = u1, x2' = u2, u0 = (1 + 2 (1 - cos x1), -x2), |u| <= 1: the loop of
    clip(u0) circles x1 at full speed through costly states forever, while stopping near
    x1 = 0 costs about 1 per unit time, so the grid's own optimum without a penalty is below
    the loop's cost at most nodes. Those stay the scheme's; the region keeps the others,
    with their Dirichlet value the loop's cost."""
    grid = Grid([0.0, -2.0], [2 * np.pi, 2.0], (32, 21), periodic=[True, False])

    def u0(z):
        return np.stack([1.0 + 2.0 * (1.0 - np.cos(z[0])), -z[1]])

    prob = SafeControlProblem(
        dynamics=ControlAffine(lambda z: np.zeros_like(z),
                               lambda z: np.broadcast_to(np.eye(2).reshape(
                                   (2, 2) + (1,) * (z.ndim - 1)), (2, 2) + z.shape[1:])),
        cost=QuadraticCost(R=np.eye(2), reference=u0), kappa=1.0,
        u_lo=[-1.0, -1.0], u_hi=[1.0, 1.0], danger=lambda z: z[1] >= 1.6,
        supply=TruncatedGaussian([3.0, 0.5], [0.01, 0.01], [2.8, 0.3], [3.2, 0.7]))
    res = synthesize(prob, grid, progress=False, max_iter=5, density="adjoint")
    danger = prob.danger_mask(grid)
    loops, value = nominal_loops(prob, grid, danger, 3.0 * np.asarray(grid.spacing),
                                 saturated=True)
    free = solve_hjb(grid, dynamics=prob.dynamics, cost=prob.cost, kappa=1.0,
                     u_lo=prob.u_lo, u_hi=prob.u_hi, sigma=0.0, danger=danger).value
    keep = loops & ((value <= 0) | (value <= free))
    assert 0 < keep.sum() < loops.sum()  # the rule took some loops and left others
    assert res.nominal_region_nodes == int(keep.sum())
    np.testing.assert_array_equal(res.value[keep], value[keep])
