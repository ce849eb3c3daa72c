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


def test_rollout_wraps_periodic_states():
    g = Grid([0.0, -1.0], [2 * np.pi, 1.0], (16, 5), periodic=[True, False])

    def f(x):
        return np.stack([np.full_like(x[0], 1.3), np.zeros_like(x[0])])

    x0 = np.array([[6.0, -0.5, 20.0], [0.1, 0.2, -0.3]])
    r = rollout(f, x0, t_s=0.1, n_steps=50, wrap=g.wrap)
    assert np.all((r.states[:, 0] >= 0) & (r.states[:, 0] < 2 * np.pi))
    exact = np.mod(x0[0][None] + 1.3 * r.times[:, None], 2 * np.pi)
    d = np.abs(r.states[:, 0] - exact)
    np.testing.assert_allclose(np.minimum(d, 2 * np.pi - d), 0.0, atol=1e-9)
    np.testing.assert_array_equal(r.states[:, 1], np.broadcast_to(x0[1], (51, 3)))
    with pytest.raises(ValueError, match="wrap"):
        rollout(f, x0, t_s=0.1, n_steps=2, wrap=lambda x: x[:1])


def test_danger_is_checked_at_every_substep_against_the_closed_form():
    """A rotation x' = W x (circles of radius r) and a thin slab 0.99 < x1 < 1.01.

    Radius 1.005 grazes into the slab for |angle| < acos(0.99 / 1.005) = 0.172 rad: 0.34 s,
    between two recorded samples 0.5 s apart; radius 0.985 passes by. Closed form: from
    angle phi0 the circle enters the slab at t* = (2 pi - phi0) - acos(0.99 / r)."""
    W = np.array([[0.0, -1.0], [1.0, 0.0]])
    r_in, r_out, phi0 = 1.005, 0.985, 1.0
    x0 = np.array([[r_in * np.cos(phi0), r_out * np.cos(phi0)],
                   [r_in * np.sin(phi0), r_out * np.sin(phi0)]])

    def slab(x):
        return (x[0] > 0.99) & (x[0] < 1.01)

    h = 0.01
    ro = rollout(lambda x: W @ x, x0, t_s=0.5, n_steps=16, substeps=50, danger=slab)
    assert ro.entered_danger.tolist() == [True, False] and ro.n_danger == 1
    t_star = (2 * np.pi - phi0) - np.arccos(0.99 / r_in)
    assert t_star <= ro.first_danger_time[0] <= t_star + h + 1e-9
    assert ro.first_danger_time[1] == np.inf
    assert not slab(ro.states.transpose(1, 0, 2).reshape(2, -1)).any()  # samples miss it
    assert rollout(lambda x: W @ x, x0, t_s=0.5, n_steps=3).entered_danger is None
    with pytest.raises(ValueError, match="danger"):
        rollout(lambda x: W @ x, x0, t_s=0.5, n_steps=3, danger=lambda x: np.zeros(3, bool))


def test_rk4_step_has_order_four_and_euler_one():
    # dx/dt = A x (a damped rotation): the global error at t = 1 against expm, fitted
    # slope of log(error) against log(h)
    from scipy.linalg import expm

    from densafe.integrators import euler_step, rk4_step

    A = np.array([[-0.1, 2.0], [-2.0, -0.1]])
    x0 = np.array([[1.0, 0.3], [0.0, -0.7]])
    exact = expm(A) @ x0
    for step, order in ((rk4_step, 4), (euler_step, 1)):
        errs, hs = [], []
        for n in (20, 40, 80, 160):
            x = x0.copy()
            for _ in range(n):
                x = step(lambda y: A @ y, x, 1.0 / n)
            errs.append(np.abs(x - exact).max())
            hs.append(1.0 / n)
        slope = np.polyfit(np.log(hs), np.log(errs), 1)[0]
        assert abs(slope - order) < 0.15, (step.__name__, slope)
