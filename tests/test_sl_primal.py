"""Policy iteration on the semi-Lagrangian chain (densafe.hjb.semilagrangian)."""

import math

import numpy as np
import pytest

from densafe.errors import InvalidInput
from densafe.grid import Grid
from densafe.hjb.semilagrangian import _Chain, interpolate_values, solve_hjb_sl
from densafe.problem import ControlAffine, QuadraticCost


def _lqr_1d(n):
    g = Grid(lo=[-2.0], hi=[2.0], shape=[n])
    s = solve_hjb_sl(g, dynamics=ControlAffine.linear([[0.0]], [[1.0]]),
                     cost=QuadraticCost.lqr([[1.0]], [[1.0]]), kappa=0.5, u_lo=[-10],
                     u_hi=[10], solver="direct")
    return g, s


def test_lqr_value_and_convergence_order():
    """x' = u, C = x^2 + u^2, kappa = 0.5: V = p x^2 with p^2 + kappa p - 1 = 0 (the
    discounted Riccati equation; the box |u| <= 10 never binds for |x| <= 2)."""
    p = (-0.5 + math.sqrt(0.25 + 4.0)) / 2.0
    errs, hs = [], []
    for n in (41, 81, 161):
        g, s = _lqr_1d(n)
        assert s.converged, s.message
        assert s.mode == "constant"
        x = g.points()[0]
        inner = np.abs(x) <= 1.0
        errs.append(float(np.max(np.abs(s.value - p * x**2)[inner])))
        hs.append(float(g.spacing[0]))
        # the runtime table approaches the LQR gain u = -p x
        assert np.max(np.abs(s.policy[0] + p * x)[inner]) < 20 * hs[-1]
    order = np.polyfit(np.log(hs), np.log(errs), 1)[0]
    assert 0.8 < order < 1.3, (errs, order)  # first order at a fixed cfl (module doc)
    assert errs[-1] < 0.015


def test_value_zero_exactly_where_u0_is_clean():
    """x' = u, u0 = -x, |u| <= 1.5 on [-2, 2], danger x >= 1.8: from |x| <= 1.5 u0's
    loop runs unsaturated towards 0 and never meets the danger nodes, so V = 0 and
    u* = u0 exactly there; where u0 saturates, V > 0."""
    g = Grid(lo=[-2.0], hi=[2.0], shape=[81])
    x = g.points()[0]
    cost = QuadraticCost(R=[[1.0]], reference=lambda z: -z)
    danger = x >= 1.8 - 1e-9
    s = solve_hjb_sl(g, dynamics=ControlAffine.linear([[0.0]], [[1.0]]), cost=cost,
                     kappa=1.0, u_lo=[-1.5], u_hi=[1.5], sigma=50.0, danger=danger,
                     solver="direct")
    assert s.converged and s.mode == "deviation"
    clean = np.abs(x) <= 1.5 + 1e-9
    assert np.all(s.value[clean] == 0.0)
    assert np.all(s.policy[0][clean] == -x[clean])
    assert np.all(s.value[~clean] > 0)
    assert np.all(s.value[danger] > s.value[~clean & ~danger].max())


def _double_integrator(n=31):
    g = Grid(lo=[-1.0, -1.0], hi=[1.0, 1.0], shape=[n, n])
    X = g.points()
    danger = X[0] >= 0.6
    cost = QuadraticCost(R=[[1.0]], reference=lambda z: -1.0 * z[0] - 1.5 * z[1])
    dyn = ControlAffine.linear([[0.0, 1.0], [0.0, 0.0]], [[0.0], [1.0]])
    return g, danger, cost, dyn


def test_policy_iteration_is_monotone_and_greedy():
    """V never increases across the iterations (node by node), and the returned action
    is the minimizer of the Q-value, checked against a brute-force lattice."""
    g, danger, cost, dyn = _double_integrator()
    values = []
    s = solve_hjb_sl(g, dynamics=dyn, cost=cost, kappa=1.0, u_lo=[-1.0], u_hi=[1.0],
                     sigma=20.0, danger=danger, solver="direct",
                     callback=lambda i, V, u: values.append(V.copy()))
    assert s.converged, s.message
    assert s.iterations >= 3
    for a, b in zip(values, values[1:], strict=False):
        assert np.all(b <= a + 1e-10 * (1 + np.abs(a)))
    assert s.increase <= 1e-10 * max(s.value_max)
    assert values[-1].min() >= 0 and values[-1].max() < values[0].max()
    # brute force: Q(a) on 401 actions per node over the node's range
    lo, hi = np.array([-1.0]), np.array([1.0])
    pen = np.where(danger, 20.0, 0.0)
    ch = _Chain(g, dyn, cost, lo, hi, cost.ref, pen, 1.0, s.dt, s.substeps)
    X = g.points().reshape(2, -1)
    c0 = np.clip(cost.ref(X), -1.0, 1.0)
    V = s.value.ravel()
    q_star = ch.q(s.action.reshape(1, -1), V)
    brute = np.full(g.size, np.inf)
    for t in np.linspace(0.0, 1.0, 401):
        a = (lo[:, None] - c0) + t * (hi - lo)[:, None]
        brute = np.minimum(brute, ch.q(a, V))
    # the golden section stops at 1e-3 of the range: the Q-value is within a hair of the
    # lattice's best (a lattice of 401 is not exact either: allow the two to differ by
    # what a 1/400 step changes)
    assert np.all(q_star <= brute + 1e-3 * (1 + np.abs(brute)))
    np.testing.assert_allclose(q_star, V, rtol=1e-9, atol=1e-12)  # V is its own Q-value


def test_exact_dual_of_the_returned_policy():
    g, danger, cost, dyn = _double_integrator(25)
    s = solve_hjb_sl(g, dynamics=dyn, cost=cost, kappa=1.0, u_lo=[-1.0], u_hi=[1.0],
                     sigma=20.0, danger=danger, solver="direct")
    rng = np.random.default_rng(0)
    phi = rng.random(g.shape)
    rho, Y = s.density(phi, solver="direct")
    pen = np.where(danger, 20.0, 0.0).ravel()
    primal = float(np.sum(phi * s.value))
    dual = float(np.dot(Y.ravel(), s.running) + np.dot(rho.ravel(), pen))
    assert abs(primal - dual) <= 1e-10 * abs(primal)
    assert abs(1.0 * rho.sum() / phi.sum() - 1) < 1e-10  # kappa sum(rho) = sum(phi)
    assert rho.min() >= 0
    # the iterative dual agrees with the direct one
    rho_it, _ = s.density(phi, rtol=1e-12)
    np.testing.assert_allclose(rho_it, rho, rtol=1e-8, atol=1e-12)


def test_interpolate_values_matches_the_grid():
    g = Grid(lo=[-1.0, 0.0], hi=[1.0, 2 * math.pi], shape=[9, 12], periodic=[False, True])
    rng = np.random.default_rng(1)
    table = rng.random(g.shape)
    y = np.stack([rng.uniform(-1.5, 1.5, 50), rng.uniform(-7, 14, 50)])
    np.testing.assert_allclose(interpolate_values(g, table, y), g.interpolate(table, y),
                               rtol=1e-12, atol=1e-14)


def test_bad_input_names_the_argument():
    g, danger, cost, dyn = _double_integrator(9)
    kw = dict(dynamics=dyn, kappa=1.0, u_lo=[-1.0], u_hi=[1.0])
    with pytest.raises(InvalidInput, match="`mode`"):
        solve_hjb_sl(g, cost=QuadraticCost(R=[[1.0]]), mode="deviation", **kw)
    with pytest.raises(InvalidInput, match="`kappa`"):
        solve_hjb_sl(g, cost=cost, **{**kw, "kappa": -1.0})
    with pytest.raises(InvalidInput, match="`n_candidates`"):
        solve_hjb_sl(g, cost=cost, n_candidates=2, **kw)
    with pytest.raises(InvalidInput, match="`sigma`"):
        solve_hjb_sl(g, cost=cost, sigma=-1.0, **kw)


def _planar():
    # x' = 1, y' = u: steer around a disc at the origin, cost u^2 + y^2 (test_synthesis)
    from densafe import SafeControlProblem
    from densafe.supply import TruncatedGaussian

    dyn = ControlAffine(
        lambda x: np.stack([np.ones_like(x[0]), np.zeros_like(x[0])]),
        lambda x: np.stack([np.zeros_like(x[0]), np.ones_like(x[0])])[:, None],
    )
    cost = QuadraticCost(R=[[1.0]], state_cost=lambda x: x[1] ** 2)
    supply = TruncatedGaussian([-1.6, 0.0], np.diag([0.01, 0.04]), [-1.9, -0.5], [-1.3, 0.5])
    return SafeControlProblem(dyn, cost, 0.5, [-2.0], [2.0],
                              lambda x: x[0] ** 2 + x[1] ** 2 < 0.4**2, supply,
                              {"name": "planar disc", "radius": 0.4})


def test_algorithm_1_with_the_semi_lagrangian_engine_is_safe_in_simulation():
    from densafe.density import rollout
    from densafe.density.rollout import closed_loop
    from densafe.sl_engine import SemiLagrangianEngine
    from densafe.synthesis import synthesize

    prob = _planar()
    grid = Grid([-2, -1.5], [2, 1.5], (81, 61))
    eng = SemiLagrangianEngine(prob, grid)
    res = synthesize(prob, grid, max_iter=30, density_options=dict(n_trajectories=1500,
                     t_s=0.05), progress=False, engine=eng)
    assert res.converged, res.message
    assert all(c["passed"] for c in res.checks.values()), res.checks
    assert res.history[0]["danger_trajectories"] > 0  # the free optimum hits the disc
    x0 = prob.supply.sample(2000, np.random.default_rng(123))
    traj = rollout(closed_loop(prob.dynamics, res.controller()), x0, t_s=0.01,
                   n_steps=400).states
    assert np.min(np.hypot(traj[:, 0], traj[:, 1])) > 0.4
    # the engine's adjoint is the exact dual of the chain of a policy it returned
    dens = eng.adjoint(res.policy, {})
    assert dens.mass_check is not None and dens.mass_check.passed
    with pytest.raises(InvalidInput, match="returned"):
        eng.adjoint(res.policy + 0.1, {})
    with pytest.raises(InvalidInput, match="unknown option"):
        SemiLagrangianEngine(prob, grid, cfll=2.0)


def test_periodic_transport_against_the_closed_form():
    """theta' = 1 on a circle, C = 1 + sin(theta) + u^2: u* = 0 and
    V = 1/kappa + (kappa sin + cos) / (kappa^2 + 1). dt = 4 cells lands on nodes (past the
    seam), so what is left is the hat-function quadrature of the path cost: second order
    (measured 2.9e-3, 7.2e-4, 1.8e-4)."""
    kappa = 0.5
    errs = []
    for n in (32, 64, 128):
        g = Grid([0.0], [2 * math.pi], [n], periodic=[True])
        s = solve_hjb_sl(g, dynamics=lambda x, u: np.ones_like(x) + 0.0 * u,
                         cost=QuadraticCost(R=[[1.0]], state_cost=lambda x: 1 + np.sin(x[0])),
                         kappa=kappa, u_lo=[-1.0], u_hi=[1.0], solver="direct")
        assert s.converged and s.mode == "constant"
        assert np.all(s.policy == 0.0)
        th = g.points()[0]
        exact = 1 / kappa + (kappa * np.sin(th) + np.cos(th)) / (kappa**2 + 1)
        errs.append(float(np.max(np.abs(s.value - exact))))
    order = np.log2(np.array(errs[:-1]) / np.array(errs[1:]))
    assert np.all(order > 1.8), (errs, order)
    assert errs[-1] < 3e-4, errs
