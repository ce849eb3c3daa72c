import numpy as np
import pytest
import scipy.sparse.linalg as spla
from scipy.linalg import expm, solve_continuous_lyapunov

from densafe.density import density_adjoint, density_kde, rollout, stationary_density
from densafe.density.rollout import closed_loop
from densafe.grid import Grid
from densafe.hjb import evaluate_policy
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
    rng = np.random.default_rng(3)
    g = Grid([-2, -2], [2, 2], (31, 31))
    table = rng.uniform(-2, 2, (1,) + g.shape)
    sup = Gaussian([0.2, 0.1], 0.2)
    out = evaluate_policy(g, DYN, COST, KAPPA, table)
    V = np.asarray(getattr(out, "value", out))  # an array, or a result object holding it
    X = g.points()
    np.testing.assert_allclose(V, _value(g, DYN(X, table), COST(X, table), KAPPA),
                               rtol=1e-6, atol=1e-8)
    r = density_adjoint(g, DYN, GridPolicy(g, table), sup, KAPPA)
    C = COST(X, table)
    assert np.sum(r.density * C) == pytest.approx(np.sum(sup.on_grid(g) * V), rel=1e-6)
    assert r.mass_check is not None and r.mass_check.passed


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


def _moments(g, rho):
    """Mass, first moment (2,) and second moment (2, 2) of a node density."""
    X = g.points().reshape(2, -1)
    w = rho.ravel() * g.cell_volume
    return w.sum(), X @ w, (X * w) @ X.T


def test_kde_agrees_with_adjoint_mass_and_shape():
    """KDE and adjoint against the closed-form moments of the occupation measure.

    For ``x' = A_cl x`` and supply ``N(mu, S0)`` of rate Phi, the discounted occupation
    measure has mass ``Phi / kappa``, first moment ``m1 = Phi (kappa I - A_cl)^-1 mu`` and
    second moment ``S`` with ``kappa S - A_cl S - S A_cl^T = Phi (S0 + mu mu^T)``. The
    upwind chain has the exact mean drift, so its m1 is exact (up to the grid edge), and its
    S carries the numerical diffusion ``|f| dx``: O(dx). The KDE adds the kernel variance
    ``h^2 / 5`` per axis to S; the rest is sampling error.
    """
    g = Grid([-3, -3], [3, 3], (61, 61))
    K = np.array([1.0, 1.5])
    pol = GridPolicy(g, -(K[:, None, None] * g.points()).sum(axis=0)[None])
    sup = Gaussian([0.8, -0.5], np.diag([0.15, 0.1]))
    Acl = np.array([[0.0, 1.0], [-1.0, -0.3]]) - np.array([[0.0], [1.0]]) @ K[None]
    m0 = sup.total / KAPPA
    m1 = sup.total * np.linalg.solve(KAPPA * np.eye(2) - Acl, sup.mean)
    S = solve_continuous_lyapunov(Acl - KAPPA / 2 * np.eye(2),
                                  -sup.total * (sup.cov + np.outer(sup.mean, sup.mean)))
    a = density_adjoint(g, DYN, pol, sup, KAPPA)
    a0, a1, a2 = _moments(g, a.density)
    assert a0 == pytest.approx(m0, rel=1e-7)  # the supply tail outside the box: 3e-9
    np.testing.assert_allclose(a1, m1, atol=1e-6 * m0)
    # numerical diffusion: kappa dS = D with D_kk = sum_I rho_I |f_k| dx_k dV (O(dx))
    X = g.points()
    f = Acl @ X.reshape(2, -1)
    D = np.diag([np.sum(a.density.ravel() * np.abs(f[k]) * g.spacing[k]) * g.cell_volume
                 for k in range(2)])
    S_chain = solve_continuous_lyapunov(Acl - KAPPA / 2 * np.eye(2),
                                        -sup.total * (sup.cov + np.outer(sup.mean, sup.mean))
                                        - D)
    np.testing.assert_allclose(a2, S_chain, rtol=2e-2, atol=2e-3 * np.abs(S).max())
    assert np.abs(a2 - S).max() > 5 * np.abs(a2 - S_chain).max()  # the O(dx) term is real

    # KDE, against the moments of its own initial states (common random numbers, so no
    # sampling error) over its horizon T; what is left is the kernel, the RK4 steps and the
    # time quadrature, all far below the tolerance stated here (1e-3 of the spread)
    N, t_s = 2000, 0.025
    x0 = sup.sample(N, np.random.default_rng(0))
    r = density_kde(g, DYN, pol, sup, KAPPA, x0=x0, t_s=t_s)
    assert r.total_mass == pytest.approx(sup.total / KAPPA, rel=0.01)
    assert r.mass_check is not None and r.mass_check.passed
    T = r.info["n_steps"] * t_s
    assert r.captured_fraction == pytest.approx(1 - np.exp(-KAPPA * T), abs=2e-3)
    G = Acl - KAPPA / 2 * np.eye(2)
    P = sup.total * (x0 @ x0.T) / N
    eGT = expm(G * T)
    m0_T = sup.total * (1 - np.exp(-KAPPA * T)) / KAPPA
    B = np.linalg.solve(KAPPA * np.eye(2) - Acl,
                        np.eye(2) - expm(-(KAPPA * np.eye(2) - Acl) * T))
    m1_T = sup.total * B @ x0.mean(axis=1)
    S_T = solve_continuous_lyapunov(G, eGT @ P @ eGT.T - P)
    k0, k1, k2 = _moments(g, r.density)
    h = r.info["bandwidth"]
    scale = np.abs(S_T).max() / m0_T
    assert k0 == pytest.approx(m0_T, rel=1e-3)
    np.testing.assert_allclose(k1 / k0, m1_T / m0_T, atol=1e-3 * np.sqrt(scale))
    np.testing.assert_allclose(k2 / k0 - np.diag(h**2 / 5), S_T / m0_T, atol=1e-3 * scale)
    # a black-box simulator gives the same estimate as the model
    fcl = closed_loop(DYN, pol)
    r2 = density_kde(g, None, None, sup, KAPPA, x0=x0, t_s=t_s,
                     step=lambda x, dt: rollout(fcl, x, t_s=dt, n_steps=1).final)
    np.testing.assert_allclose(r2.density, r.density, rtol=1e-9, atol=1e-12)
    with pytest.raises(TypeError):
        stationary_density(g, DYN, pol, sup, KAPPA, method="kde", bogus=1)
    with pytest.raises(ValueError, match="method"):
        stationary_density(g, DYN, pol, sup, KAPPA, method="nope")


def test_the_drift_in_slabs_changes_no_bit(monkeypatch):
    """The adjoint evaluates typed dynamics a slab of nodes at a time (their temporaries
    on the whole grid were above the solve's memory): with slabs of a few nodes, the
    whole grid in one slab, the Dirichlet engine's drift and the grid policy's, rho is
    the same bit for bit, and it is the transpose of the primal's chain (mass, duality)."""
    from densafe import engine as eng_mod
    from densafe.density import stationary as st_mod
    from densafe.engine import SerialEngine
    from densafe.scenario import load_scenario

    rr = load_scenario("segway", ["grid.shape=[13, 6, 7, 6]"]).resolve()
    prob, grid = rr.problem, rr.grid
    assert isinstance(prob.dynamics, ControlAffine)
    rng = np.random.default_rng(3)
    lo, hi = prob.u_lo, prob.u_hi
    pol = rng.uniform(lo[0], hi[0], size=(1,) + grid.shape)
    eng = SerialEngine(prob, grid)
    out = {}
    for slab in (37, 10**9):
        monkeypatch.setattr(st_mod, "_DRIFT_SLAB", slab)
        monkeypatch.setattr(eng_mod, "_ADJOINT_SLAB", slab)
        eng.known = None
        plain = eng.adjoint(pol, {"solver": "iterative"}).density
        eng.known = np.zeros(grid.shape, bool)
        eng.known[:3] = True
        pinned = eng.adjoint(pol, {"solver": "iterative"}).density
        out[slab] = (plain, pinned)
    for a, b in zip(out[37], out[10**9], strict=True):
        np.testing.assert_array_equal(a, b)
    # the Dirichlet adjoint against a direct solve of the pinned chain's transpose
    f = np.asarray(prob.dynamics(grid.points().reshape(4, -1), pol.reshape(1, -1)))
    f[:, eng.known.ravel()] = 0.0
    direct = density_adjoint(grid, f.reshape((4,) + grid.shape), None, prob.supply,
                             prob.kappa, solver="direct").density
    assert np.max(np.abs(out[37][1] - direct)) <= 1e-9 * np.max(direct)
