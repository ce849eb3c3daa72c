"""The CBF-QP baseline: Lie derivatives against analytic ones, the QP against brute force,
the relative degree, the tuning's disjoint set, and ACC's safe and working filter."""

from __future__ import annotations

import numpy as np
import pytest

from densafe.baselines import CBFQP, gain_grid, lie_f, lie_g, qp_filter, relative_degree
from densafe.problem import ControlAffine
from densafe.robustness import tune_cbf
from densafe.scenario import load_scenario
from densafe.systems import acc, segway
from densafe.verify import verify


def _acc_states(rng, N=50):
    return np.stack([rng.uniform(5, 30, N), rng.uniform(0, 120, N)])


def test_acc_lie_derivatives_match_the_analytic_ones():
    p = acc.Params()
    prob = acc.problem(p)
    h = acc.distance(p)
    x = _acc_states(np.random.default_rng(0))
    scale = np.array([25.0, 120.0])
    v = x[0]
    lf = (p.v_lead - v) + p.headway * (p.f0 + p.f1 * v + p.f2 * v * v) / p.mass
    lg = np.full_like(v, -p.headway * p.g)
    got_f = lie_f(h, prob.dynamics.drift, x, scale)[0]
    got_g = lie_g(h, prob.dynamics.input_matrix, x, scale)[0, 0]
    np.testing.assert_allclose(got_f, lf, rtol=1e-7, atol=1e-8)
    np.testing.assert_allclose(got_g, lg, rtol=1e-7)
    assert relative_degree(h, prob.dynamics, x, scale) == 1


def _segway_tip_derivatives(x, par):
    """Analytic L_f h, L_f^2 h and L_g L_f h of the tip-to-disc distance (eq. 27)."""
    c = par.constants
    f = segway.segway_dynamics(c).drift(x)
    g = segway.segway_dynamics(c).input_matrix(x)[:, 0]
    s, v, th, thd = x
    cx, cy = par.obstacle_center
    zx = s + c.L * np.sin(th + c.theta0) + c.r * np.cos(th)
    zy = c.r + c.L * np.cos(th + c.theta0) - c.r * np.sin(th)
    rho = np.hypot(zx - cx, zy - cy)
    nx, ny = (zx - cx) / rho, (zy - cy) / rho
    jx = c.L * np.cos(th + c.theta0) - c.r * np.sin(th)  # dz/dtheta
    jy = -c.L * np.sin(th + c.theta0) - c.r * np.cos(th)
    djx = -c.L * np.sin(th + c.theta0) - c.r * np.cos(th)  # d^2 z / dtheta^2
    djy = -c.L * np.cos(th + c.theta0) + c.r * np.sin(th)
    wx, wy = v + jx * thd, jy * thd  # dz/dt
    lf = nx * wx + ny * wy
    # d/dt (n . w) = |w|^2 - (n . w)^2) / rho + n . dw/dt (drift part)
    dwx = f[1] + djx * thd * thd + jx * f[3]
    dwy = djy * thd * thd + jy * f[3]
    lf2 = (wx * wx + wy * wy - lf * lf) / rho + nx * dwx + ny * dwy
    lglf = nx * (g[1] + jx * g[3]) + ny * jy * g[3]
    return lf, lf2, lglf


def test_segway_lie_derivatives_match_the_analytic_ones():
    par = segway.Params()
    dyn = segway.segway_dynamics(par.constants)
    rng = np.random.default_rng(1)
    N = 40
    x = np.stack([rng.uniform(-0.5, 1.0, N), rng.uniform(-0.5, 1.5, N),
                  rng.uniform(-0.3, 0.3, N), rng.uniform(-1.0, 1.0, N)])
    scale = np.array([4.2, 2.6, 0.8, 3.0])

    def h(y):
        return segway.obstacle_signed_distance(y, par.obstacle, par.constants)

    lf, lf2, lglf = _segway_tip_derivatives(x, par)
    np.testing.assert_allclose(lie_f(h, dyn.drift, x, scale)[0], lf, rtol=1e-6, atol=1e-8)
    # the filter's constraint for h of degree 2: a = Lf^2 h + (g1 + g2) Lf h + g1 g2 h
    g1, g2 = 2.0, 5.0
    f = CBFQP(dyn, h, 2, lambda y: np.zeros((1, y.shape[1])), (g1, g2), [-40.0], [40.0], scale)
    a, b = f.constraint(x)
    np.testing.assert_allclose(a[0], lf2 + (g1 + g2) * lf + g1 * g2 * h(x), rtol=1e-5,
                               atol=1e-6)
    np.testing.assert_allclose(b[0, 0], lglf, rtol=1e-5, atol=1e-6)
    assert np.abs(lglf).max() > 1e-3  # the test is not about zeros
    assert relative_degree(h, dyn, x, scale) == 2
    # the pitch part of the distance, (theta_max - theta)(L + r): Lf^2 h = -(L + r) thdd
    lev = par.L + par.r

    def hp(y):
        return (par.theta_max - y[2]) * lev

    fp = CBFQP(dyn, hp, 2, lambda y: np.zeros((1, y.shape[1])), (g1, g2), [-40.0], [40.0],
               scale)
    a, b = fp.constraint(x)
    fx = dyn.drift(x)
    gx = dyn.input_matrix(x)[:, 0]
    np.testing.assert_allclose(a[0], -lev * fx[3] + (g1 + g2) * (-lev * x[3])
                               + g1 * g2 * hp(x), rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(b[0, 0], -lev * gx[3], rtol=1e-6)


def _brute(u0, a, b, lo, hi, R, n=401):
    m = u0.size
    axes = [np.linspace(lo[j], hi[j], n) for j in range(m)]
    U = np.stack(np.meshgrid(*axes, indexing="ij")).reshape(m, -1)
    g = a[:, None] + b @ U
    ok = np.all(g >= -1e-9, axis=0)
    d = U - u0[:, None]
    cost = np.einsum("in,ij,jn->n", d, R, d)
    if not ok.any():
        return None, None
    i = np.argmin(np.where(ok, cost, np.inf))
    return U[:, i], cost[i]


def test_qp_one_input_is_the_clipped_closed_form():
    rng = np.random.default_rng(2)
    N = 200
    u0 = rng.uniform(-3, 3, (1, N))
    a = rng.normal(size=(1, N))
    b = rng.normal(size=(1, 1, N))
    u = qp_filter(u0, a, b, [-1.0], [2.0])
    for i in range(N):
        bu, _ = _brute(u0[:, i], a[:, i], b[:, :, i], [-1.0], [2.0], np.eye(1), n=30001)
        if bu is None:  # infeasible in the box: the bound that violates least
            best = 2.0 if b[0, 0, i] > 0 else -1.0
            assert u[0, i] == pytest.approx(best)
        else:
            assert u[0, i] == pytest.approx(bu[0], abs=2e-4)


def test_qp_two_inputs_matches_brute_force():
    rng = np.random.default_rng(3)
    lo, hi = np.array([-1.0, -2.0]), np.array([1.0, 1.5])
    N = 60
    u0 = rng.uniform(-3, 3, (2, N))
    a = rng.normal(size=(2, N))
    b = rng.normal(size=(2, 2, N))
    L = rng.normal(size=(2, 2))
    R = L @ L.T + 0.5 * np.eye(2)
    u = qp_filter(u0, a, b, lo, hi, R)
    n_feasible = 0
    for i in range(N):
        bu, bc = _brute(u0[:, i], a[:, i], b[:, :, i], lo, hi, R)
        g = a[:, i] + b[:, :, i] @ u[:, i]
        assert np.all(u[:, i] >= lo - 1e-12) and np.all(u[:, i] <= hi + 1e-12)
        if bu is None:
            continue
        n_feasible += 1
        d = u[:, i] - u0[:, i]
        assert np.all(g >= -1e-7)
        assert d @ R @ d <= bc + 1e-9  # never worse than the best grid point
        assert d @ R @ d >= bc - 0.05 * (1 + bc)  # and the grid gets close to it
    assert n_feasible >= 20


def test_gain_grid_uses_symmetric_pairs_once():
    assert gain_grid(1, [1, 2]) == [(1.0,), (2.0,)]
    assert gain_grid(2, [2, 1]) == [(1.0, 1.0), (1.0, 2.0), (2.0, 2.0)]


@pytest.mark.slow  # > 10 s: make test-slow (the suite stays under 10 minutes)
def test_acc_cbf_qp_is_safe_and_reaches_v_lead():
    sc = load_scenario("acc")
    cbf, info = tune_cbf(sc, n_tuning=12)
    assert info["barrier"] == "distance" and info["degree"] == 1 and info["chosen_safe"]
    assert info["tuning_seed"] != sc.verify.seed
    assert len(info["candidates"]) == 5
    # checked by the other engine (densafe.verify's vectorized RK4), on its own states
    rep = verify(sc.problem(), {"CBF-QP": cbf}, samples=200, seed=sc.verify.seed,
                 dt=sc.verify.dt, horizon=sc.verify.horizon, grid=sc.grid(),
                 distance=acc.distance(sc.params), goal=acc.goal(sc.params),
                 nominal=sc.nominal())
    r = rep["CBF-QP"]
    assert r.n_unsafe == 0 and r.clearance_worst >= 0
    assert r.goal_fraction == 1.0  # within 0.5 m/s of v_lead at 40 s
    assert rep["u0"].n_unsafe == 200  # and the filter is needed


def test_tuning_refuses_states_of_the_verification():
    sc = load_scenario("acc")
    from densafe.baselines import TUNING_SEED_OFFSET

    xt = sc.problem().supply.sample(4, np.random.default_rng(sc.verify.seed
                                                             + TUNING_SEED_OFFSET))
    with pytest.raises(ValueError, match="overlap"):
        tune_cbf(sc, n_tuning=4, exclude=xt[:, :2])


def test_two_barriers_of_an_integrator_give_the_clipped_band():
    from types import SimpleNamespace

    from densafe.baselines import barrier_of

    lo_b, hi_b = -1.0, 2.0
    system = SimpleNamespace(  # what barrier_of reads of a densafe.systems.System
        barrier_degree=1, source="test",
        barrier=lambda p: (lambda x: np.stack([hi_b - x[0], x[0] - lo_b])))
    sc = SimpleNamespace(system=system, params=None)
    h, deg, src = barrier_of(sc)
    assert (deg, src) == (1, "barrier")
    dyn = ControlAffine.linear([[0.0]], [[1.0]])
    rng = np.random.default_rng(5)
    x = rng.uniform(-1.5, 2.5, (1, 300))
    u0 = rng.uniform(-10, 10, (1, 300))
    g = 1.7
    f = CBFQP(dyn, h, deg, lambda y: u0, (g,), [-20.0], [20.0], np.array([3.0]))
    want = np.minimum(np.maximum(u0[0], -g * (x[0] - lo_b)), g * (hi_b - x[0]))
    # the two half-lines always meet (lower <= upper as lo < hi), outside the band too:
    # there the filter pushes back towards it
    np.testing.assert_allclose(f(x)[0], want, rtol=1e-9, atol=1e-9)
    assert np.any(x[0] > hi_b) and np.all(f(x)[0, x[0] > hi_b] < 0)
