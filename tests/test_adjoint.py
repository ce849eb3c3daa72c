import numpy as np
import pytest
import scipy.sparse.linalg as spla
from scipy.linalg import solve_continuous_lyapunov

from densafe.density import density_adjoint, density_kde, rollout, stationary_density
from densafe.density.rollout import closed_loop
from densafe.grid import Grid
from densafe.hjb.operator import system_matrix
from densafe.policy import GridPolicy
from densafe.problem import ControlAffine, QuadraticCost
from densafe.supply import Gaussian, TruncatedGaussian

DYN = ControlAffine.linear([[0.0, 1.0], [-1.0, -0.3]], [[0.0], [1.0]])
COST = QuadraticCost.lqr(np.diag([1.0, 0.5]), [[1.0]])
KAPPA = 0.5


def _value(grid, drift, cost_nodes, kappa):
    M = system_matrix(grid, drift, kappa)
    return np.asarray(spla.spsolve(M.tocsc(), cost_nodes.ravel())).reshape(grid.shape)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_duality_and_mass_on_random_policies(seed):
    rng = np.random.default_rng(seed)
    g = Grid([-2, -2], [2, 2], (41, 37))
    X = g.points()
    table = rng.uniform(-3, 3, (1,) + g.shape)  # a rough random policy
    drift = DYN(X, table)
    C = COST(X, table)
    sup = TruncatedGaussian([0.3, -0.2], np.diag([0.4, 0.3]), [-1.5, -1.5], [1.5, 1.0])
    r = density_adjoint(g, DYN, GridPolicy(g, table), sup, KAPPA)
    phi = sup.on_grid(g)
    V = _value(g, drift, C, KAPPA)
    dv = g.cell_volume
    primal = np.sum(phi * V) * dv  # <phi_+, V>
    dual = np.sum(r.density * C) * dv  # <rho, C_u>
    assert dual == pytest.approx(primal, rel=1e-10)
    assert r.density.min() >= -1e-12  # an M-matrix inverse is nonnegative
    assert KAPPA * r.density.sum() * dv == pytest.approx(phi.sum() * dv, rel=1e-11)
    assert r.info["residual"] < 1e-10


def test_iterative_solver_and_drift_array():
    rng = np.random.default_rng(5)
    g = Grid([-2, -2, -1], [2, 2, 1], (21, 19, 11))
    drift = rng.normal(size=(3,) + g.shape)
    sup = Gaussian([0, 0, 0], 0.3)
    a = density_adjoint(g, drift, None, sup, 0.7, solver="direct")
    b = density_adjoint(g, drift, None, sup, 0.7, solver="iterative")
    np.testing.assert_allclose(b.density, a.density, rtol=1e-7, atol=1e-9 * a.density.max())
    assert stationary_density(g, drift, None, sup, 0.7, method="adjoint").method == "adjoint"


def test_duality_with_hjb_evaluate_policy():
    hjb = pytest.importorskip("densafe.hjb")
    if not hasattr(hjb, "evaluate_policy"):
        pytest.skip("densafe.hjb.evaluate_policy not available")
    rng = np.random.default_rng(3)
    g = Grid([-2, -2], [2, 2], (31, 31))
    table = rng.uniform(-2, 2, (1,) + g.shape)
    sup = Gaussian([0.2, 0.1], 0.2)
    V = hjb.evaluate_policy(g, DYN, COST, KAPPA, table)
    r = density_adjoint(g, DYN, GridPolicy(g, table), sup, KAPPA)
    C = COST(g.points(), table)
    assert np.sum(r.density * C) == pytest.approx(np.sum(sup.on_grid(g) * V), rel=1e-6)


def test_monte_carlo_cost_matches_primal():
    """Mean discounted cost of simulated trajectories = <phi_+, V> / Phi_+ (sampling error)."""
    kappa = 2.0
    K = np.array([1.0, 1.5])
    sup = Gaussian([0.8, -0.5], np.diag([0.15, 0.1]))

    def primal_on(n):
        g = Grid([-3, -3], [3, 3], (n, n))
        X = g.points()
        table = -(K[:, None, None] * X).sum(axis=0)[None]  # linear u = -K x: exact on the grid
        V = _value(g, DYN(X, table), COST(X, table), kappa)
        phi = sup.on_grid(g)
        return np.sum(phi * V) / np.sum(phi), GridPolicy(g, table)  # <phi_+, V> / Phi_+

    primal, pol = primal_on(241)
    coarse, _ = primal_on(121)
    disc_err = abs(primal - coarse)  # first-order scheme: the error is about V_h - V_2h
    # analytic value: V = x^T P x, (A_cl - kappa/2 I)^T P + P (A_cl - kappa/2 I) = -(Q + K^T K)
    Acl = np.array([[0.0, 1.0], [-1.0, -0.3]]) - np.array([[0.0], [1.0]]) @ K[None]
    P = solve_continuous_lyapunov((Acl - kappa / 2 * np.eye(2)).T,
                                  -(np.diag([1.0, 0.5]) + np.outer(K, K)))
    analytic = np.trace(P @ (sup.cov + np.outer(sup.mean, sup.mean)))
    assert abs(primal - analytic) < 1.5 * disc_err + 1e-3 * analytic
    N = 3000
    x0 = sup.sample(N, 7)
    t_s = 0.01
    M = int(np.ceil(np.log(1e6) / kappa / t_s))
    ro = rollout(closed_loop(DYN, pol), x0, t_s=t_s, n_steps=M)
    S = ro.states.transpose(1, 0, 2)  # (2, M+1, N)
    c = COST(S, pol(S))  # (M+1, N)
    disc = np.exp(-kappa * ro.times)[:, None] * c
    J = t_s * (disc.sum(axis=0) - 0.5 * (disc[0] + disc[-1]))  # trapezoid in time
    se = J.std(ddof=1) / np.sqrt(N)
    assert se < 0.03 * J.mean()  # the test resolves a few-percent error
    assert abs(J.mean() - primal) < 3 * se + disc_err


def test_kde_agrees_with_adjoint_mass_and_shape():
    g = Grid([-3, -3], [3, 3], (61, 61))
    pol = GridPolicy(g, -(np.array([1.0, 1.5])[:, None, None] * g.points()).sum(axis=0)[None])
    sup = Gaussian([0.8, -0.5], np.diag([0.15, 0.1]))
    r = density_kde(g, DYN, pol, sup, KAPPA, n_trajectories=2000, t_s=0.05, rng=0)
    assert r.total_mass == pytest.approx(sup.total / KAPPA, rel=0.01)
    assert r.captured_fraction == pytest.approx(1 - np.exp(-KAPPA * r.info["n_steps"] * 0.05),
                                                abs=2e-3)
    # a black-box simulator gives the same estimate as the model
    f = closed_loop(DYN, pol)
    r2 = density_kde(g, None, None, sup, KAPPA, n_trajectories=2000, t_s=0.05, rng=0,
                     step=lambda x, dt: rollout(f, x, t_s=dt, n_steps=1).final)
    np.testing.assert_allclose(r2.density, r.density, rtol=1e-9, atol=1e-12)
    with pytest.raises(TypeError):
        stationary_density(g, DYN, pol, sup, KAPPA, method="kde", bogus=1)
    with pytest.raises(ValueError, match="method"):
        stationary_density(g, DYN, pol, sup, KAPPA, method="nope")
