import numpy as np
import pytest
from scipy.linalg import expm

from densafe.density import RolloutError, closed_loop, horizon_steps, rollout
from densafe.grid import Grid
from densafe.policy import GridPolicy
from densafe.problem import ControlAffine

A = np.array([[-0.05, 0.6], [-0.6, -0.05]])


def f_lin(x):
    return A @ x


def test_rk4_and_euler_orders_against_exact_flow():
    x0 = np.array([[1.0, -2.0, 0.3], [0.5, 1.0, -1.0]])
    T = 5.0
    exact = expm(A * T) @ x0
    errs = {}
    for method in ("rk4", "euler"):
        e = []
        for M in (50, 100, 200):
            r = rollout(f_lin, x0, t_s=T / M, n_steps=M, method=method)
            e.append(np.abs(r.final - exact).max())
        errs[method] = e
    slope_rk4 = np.polyfit(np.log([50, 100, 200]), np.log(errs["rk4"]), 1)[0]
    slope_eu = np.polyfit(np.log([50, 100, 200]), np.log(errs["euler"]), 1)[0]
    assert slope_rk4 == pytest.approx(-4.0, abs=0.3)
    assert slope_eu == pytest.approx(-1.0, abs=0.15)


def test_shapes_record_every_substeps_and_step_function():
    x0 = np.random.default_rng(0).normal(size=(2, 7))
    r = rollout(f_lin, x0, t_s=0.1, n_steps=20, record_every=5, substeps=3)
    assert r.states.shape == (5, 2, 7) and r.states.dtype == np.float64
    np.testing.assert_allclose(r.times, [0, 0.5, 1.0, 1.5, 2.0])
    np.testing.assert_allclose(r.states[-1], expm(A * 2.0) @ x0, atol=1e-9)
    E = expm(A * 0.1)
    rb = rollout(None, x0, t_s=0.1, n_steps=20, step=lambda x, dt: E @ x)
    np.testing.assert_allclose(rb.states[::5], r.states, atol=1e-9)


def test_closed_loop_with_grid_policy():
    g = Grid([-2, -2], [2, 2], (11, 11))
    K = np.array([1.0, 2.0])
    table = -(K[:, None, None] * g.points()).sum(axis=0)[None]  # linear: exact interpolation
    pol = GridPolicy(g, table)
    dyn = ControlAffine.linear([[0, 1], [0, 0]], [[0], [1]])
    f = closed_loop(dyn, pol)
    x = np.array([[0.3, -1.2], [0.7, 0.1]])
    Acl = np.array([[0, 1], [-1.0, -2.0]])
    np.testing.assert_allclose(f(x), Acl @ x, atol=1e-12)


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
def test_non_finite_state_names_trajectory_and_time():
    def blowup(x):
        out = np.zeros_like(x)
        out[:, 2] = x[:, 2] ** 2  # finite-time blow-up of trajectory 2 only
        return out

    x0 = np.ones((1, 4))
    with pytest.raises(RolloutError, match="trajectory 2") as ei:
        rollout(blowup, x0, t_s=0.01, n_steps=1000)
    assert ei.value.trajectory == 2
    assert 0.95 < ei.value.time < 1.1  # x' = x^2 from 1 blows up at t = 1
    with pytest.raises(RolloutError, match="trajectory 13"):
        rollout(blowup, x0, t_s=0.01, n_steps=1000, index_offset=11)


def test_horizon_steps_and_validation():
    M = horizon_steps(0.15, 0.04, 1e-3)
    assert np.exp(-0.15 * M * 0.04) < 1e-3 <= np.exp(-0.15 * (M - 1) * 0.04)
    with pytest.raises(ValueError, match="kappa"):
        horizon_steps(0.0, 0.1)
    with pytest.raises(ValueError, match="t_s"):
        rollout(f_lin, np.zeros((2, 1)), t_s=-1, n_steps=3)
    with pytest.raises(ValueError, match="method"):
        rollout(f_lin, np.zeros((2, 1)), t_s=0.1, n_steps=3, method="rk45")
    with pytest.raises(RolloutError, match="trajectory 0"):
        rollout(f_lin, np.array([[np.nan], [0.0]]), t_s=0.1, n_steps=3)
