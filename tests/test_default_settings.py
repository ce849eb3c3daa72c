"""Algorithm 1 with its default step and tolerance on systems it was not tuned for.

Each problem has its obstacle in the way (the unconstrained optimum enters it from most
starts). Algorithm 1 runs with ``SynthesisSettings()`` defaults only; its policy is then
simulated here independently (own RK4 loop, fresh initial states, a finer step than the
synthesis used) and no run may enter the danger set.
"""

from __future__ import annotations

import numpy as np
import pytest

from densafe import ControlAffine, Grid, QuadraticCost, SafeControlProblem, TruncatedGaussian
from densafe.hjb import solve_hjb
from densafe.policy import GridPolicy
from densafe.synthesis import SynthesisSettings, synthesize


def _simulate(problem, policy, grid, n=500, dt=0.01, T=None, seed=2024):
    """Own RK4 of the closed loop; returns the fraction of runs that entered X_d."""
    rng = np.random.default_rng(seed)
    x = problem.supply.sample(n, rng)
    T = T if T is not None else np.log(1e3) / problem.kappa
    hit = problem.danger(x)

    def f(z):
        return problem.dynamics(z, policy(z))

    for _ in range(int(np.ceil(T / dt))):
        k1 = f(x)
        k2 = f(x + 0.5 * dt * k1)
        k3 = f(x + 0.5 * dt * k2)
        k4 = f(x + dt * k3)
        x = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        if grid.any_periodic:
            x = grid.wrap(x)
        hit |= problem.danger(x)
    return float(hit.mean())


def _unconstrained(problem, grid):
    sol = solve_hjb(grid, dynamics=problem.dynamics, cost=problem.cost, kappa=problem.kappa,
                    u_lo=problem.u_lo, u_hi=problem.u_hi)
    return GridPolicy(grid, sol.policy)


def _check(problem, grid, density_options, **kw):
    res = synthesize(problem, grid, density_options=density_options, progress=False, **kw)
    assert res.converged, res.message
    assert all(c["passed"] for c in res.checks.values())
    assert res.checks["trajectories"]["entered"] == 0
    assert res.history[0]["danger_fraction"] > 10 * SynthesisSettings().tol
    unsafe0 = _simulate(problem, _unconstrained(problem, grid), grid)
    unsafe = _simulate(problem, res.controller(), grid)
    assert unsafe0 > 0.5, "the obstacle must be in the way of the unconstrained optimum"
    assert unsafe == 0.0
    return res


def speed_limit_problem() -> tuple[SafeControlProblem, Grid]:
    """The README example: double-integrator LQR to the origin under a speed limit."""
    F = ControlAffine.linear([[0, 1], [0, 0]], [[0], [1]])
    C = QuadraticCost.lqr(Q=np.eye(2), R=[[1.0]])
    problem = SafeControlProblem(
        dynamics=F, cost=C, kappa=0.5, u_lo=[-3.0], u_hi=[3.0],
        danger=lambda x: x[1] > 0.4,
        supply=TruncatedGaussian(mean=[-1.5, 0], cov=np.diag([0.01, 0.01]),
                                 lo=[-1.8, -0.2], hi=[-1.2, 0.2]),
    )
    return problem, Grid([-2, -1], [2, 1], (81, 81))


@pytest.mark.slow  # > 10 s: make test-slow (the suite stays under 10 minutes)
def test_readme_speed_limit_converges_with_defaults():
    problem, grid = speed_limit_problem()
    _check(problem, grid, {"n_trajectories": 1000, "t_s": 0.02})


@pytest.mark.slow  # > 10 s: make test-slow (the suite stays under 10 minutes)
def test_two_input_integrator_converges_with_defaults():
    # x' = u, |u_i| <= 1, toward (2, 0) through a disc at the origin
    F = ControlAffine.linear(np.zeros((2, 2)), np.eye(2))
    goal = np.array([2.0, 0.0])
    C = QuadraticCost(R=np.eye(2), state_cost=lambda x: (x[0] - goal[0]) ** 2 + x[1] ** 2)
    problem = SafeControlProblem(
        dynamics=F, cost=C, kappa=0.5, u_lo=[-1.0, -1.0], u_hi=[1.0, 1.0],
        danger=lambda x: x[0] ** 2 + x[1] ** 2 < 0.5**2,
        supply=TruncatedGaussian(mean=[-2.0, 0.0], cov=np.diag([0.01, 0.01]),
                                 lo=[-2.3, -0.3], hi=[-1.7, 0.3]),
    )
    _check(problem, Grid([-3, -2], [3, 2], (91, 61)), {"n_trajectories": 1000, "t_s": 0.05})


def dubins_problem(shape=(61, 41, 32)) -> tuple[SafeControlProblem, Grid]:
    speed, wmax, gain = 1.0, 1.5, 2.0
    goal = np.array([2.0, 0.0])
    # off the start-goal line: no dividing surface through the supply (see dubins.toml)
    centre, radius = np.array([0.0, -0.35]), 0.5

    def wrap(a):
        return (a + np.pi) % (2 * np.pi) - np.pi

    def u0(x):
        return np.clip(gain * wrap(np.arctan2(goal[1] - x[1], goal[0] - x[0]) - x[2]),
                       -wmax, wmax)[None]

    F = ControlAffine(
        lambda x: np.stack([speed * np.cos(x[2]), speed * np.sin(x[2]), np.zeros_like(x[0])]),
        lambda x: np.stack([np.zeros_like(x[0]), np.zeros_like(x[0]),
                            np.ones_like(x[0])])[:, None],
    )
    C = QuadraticCost(R=[[1.0]], reference=u0)
    problem = SafeControlProblem(
        dynamics=F, cost=C, kappa=0.5, u_lo=[-wmax], u_hi=[wmax],
        danger=lambda x: (x[0] - centre[0]) ** 2 + (x[1] - centre[1]) ** 2 < radius**2,
        supply=TruncatedGaussian(mean=[-2.0, 0.0, 0.0], cov=np.diag([0.01, 0.01, 0.01]),
                                 lo=[-2.3, -0.3, -0.3], hi=[-1.7, 0.3, 0.3]),
    )
    grid = Grid([-3.0, -2.5, -np.pi], [3.0, 2.5, np.pi], shape, periodic=[False, False, True])
    return problem, grid


@pytest.mark.slow
def test_dubins_periodic_heading_converges_with_defaults():
    problem, grid = dubins_problem()
    _check(problem, grid, {"n_trajectories": 1000, "t_s": 0.05})


def test_scale_free_step_is_unit_invariant():
    """Scaling the cost by 1000 and the supply by 100 changes nothing but the units."""
    problem, grid = speed_limit_problem()
    grid = Grid([-2, -1], [2, 1], (41, 41))
    opts = {"n_trajectories": 300, "t_s": 0.02}
    base = synthesize(problem, grid, density_options=opts, progress=False, max_iter=6)
    sup = problem.supply
    scaled = SafeControlProblem(
        dynamics=problem.dynamics, cost=QuadraticCost.lqr(Q=1000.0 * np.eye(2), R=[[1000.0]]),
        kappa=problem.kappa,
        u_lo=problem.u_lo, u_hi=problem.u_hi, danger=problem.danger,
        supply=TruncatedGaussian(mean=sup.mean, cov=sup.cov, lo=sup.lo, hi=sup.hi,
                                 intensity=100.0),
    )
    other = synthesize(scaled, grid, density_options=opts, progress=False, max_iter=6)
    assert other.iterations == base.iterations
    fa = [h["danger_fraction"] for h in base.history]
    fb = [h["danger_fraction"] for h in other.history]
    np.testing.assert_allclose(fb, fa, rtol=1e-6, atol=1e-12)
    np.testing.assert_allclose(other.sigma, 1000.0 * base.sigma, rtol=1e-6, atol=1e-9)


def test_dubins_value_and_policy_continuous_across_the_heading_seam():
    """With periodic heading, V and u* cross h = +-pi like any other pair of neighbours."""
    problem, grid = dubins_problem(shape=(41, 31, 32))
    # a penalty on the obstacle makes V depend on the heading (with sigma = 0, u* = u0, V = 0)
    sol = solve_hjb(grid, dynamics=problem.dynamics, cost=problem.cost, kappa=problem.kappa,
                    u_lo=problem.u_lo, u_hi=problem.u_hi, sigma=100.0,
                    danger=problem.danger_mask(grid))
    assert sol.converged and np.ptp(sol.value) > 1.0
    V, u = sol.value, sol.policy[0]
    # mean |V(h_{j+1}) - V(h_j)| over the plane, for every neighbouring pair of headings
    pair = np.abs(np.diff(V, axis=2)).mean(axis=(0, 1))
    seam_v = np.abs(V[..., 0] - V[..., -1]).mean()  # the pair across h = +-pi
    assert seam_v <= 1.01 * pair.max()
    half = 0.5 * float(problem.u_hi[0] - problem.u_lo[0])  # a jump of half the input range
    pair_u = (np.abs(np.diff(u, axis=2)) > half).mean(axis=(0, 1))
    seam_u = (np.abs(u[..., 0] - u[..., -1]) > half).mean()
    assert seam_u <= 1.01 * pair_u.max()
    # the same car on a bounded heading axis [-pi, pi] breaks at the seam
    bounded = Grid(grid.lo, grid.hi, (41, 31, 33))
    sb = solve_hjb(bounded, dynamics=problem.dynamics, cost=problem.cost, kappa=problem.kappa,
                   u_lo=problem.u_lo, u_hi=problem.u_hi, sigma=100.0,
                   danger=problem.danger_mask(bounded))
    jump = np.abs(sb.value[..., 0] - sb.value[..., -1]).mean()  # both ends are h = +-pi
    assert jump > 2 * pair.max()


@pytest.mark.slow
def test_segway_converges_with_defaults():
    """The shipped Segway scenario carries no hand-tuned alpha or eps any more."""
    from densafe.scenario import load_scenario

    sc = load_scenario("segway")
    st = sc.synthesis
    assert (st.step, st.tol, st.eps, st.alpha) == ("auto", 1e-3, None, 1.0)
    problem, grid = sc.problem(), sc.grid()
    res = synthesize(problem, grid, st, density_options=sc.density_options(), progress=False)
    assert res.converged, res.message
    assert res.history[0]["danger_fraction"] > 10 * st.tol
    nominal = sc.nominal()
    assert _simulate(problem, lambda x: nominal(x), grid, dt=1e-3, T=10.0) > 0.5
    assert _simulate(problem, res.controller(), grid, dt=1e-3, T=10.0) == 0.0
