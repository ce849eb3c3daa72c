"""The semi-Lagrangian adjoint density (issue 20, item 2): exact duality and mass, the
quadrature weights, the chain's interpolation, the Fig. 3 toy against its closed form with
the measured order of convergence, and the scenario option."""

import math

import numpy as np
import pytest
from scipy.integrate import quad
from scipy.linalg import solve_continuous_lyapunov
from test_toy import _closed_form

from densafe.density import density_adjoint
from densafe.density.semilagrangian import (
    DEFAULT_CFL,
    interpolation_matrix,
    path_weights,
    semi_lagrangian_chain,
    time_weights,
)
from densafe.grid import Grid
from densafe.policy import GridPolicy
from densafe.problem import ControlAffine, QuadraticCost
from densafe.supply import Gaussian, TruncatedGaussian
from densafe.toy import KAPPA_TOY, toy_closed_loop, toy_grid, toy_supply

DYN = ControlAffine.linear([[0.0, 1.0], [-1.0, -0.3]], [[0.0], [1.0]])
COST = QuadraticCost.lqr(np.diag([1.0, 0.5]), [[1.0]])
KAPPA = 0.5
SL = "semi-lagrangian"


@pytest.mark.parametrize(("kappa", "dt"), [(0.15, 0.3), (2.0, 1e-4), (0.5, 7.0)])
def test_time_weights_are_the_exact_integrals(kappa, dt):
    gamma, a, c = time_weights(kappa, dt)
    qa = quad(lambda t: math.exp(-kappa * t) * (1 - t / dt), 0, dt, epsabs=0, epsrel=1e-13)[0]
    qb = quad(lambda t: math.exp(-kappa * t) * t / dt, 0, dt, epsabs=0, epsrel=1e-13)[0]
    assert gamma == pytest.approx(math.exp(-kappa * dt), rel=1e-15)
    assert a == pytest.approx(qa, rel=1e-11)
    assert c - gamma * a == pytest.approx(qb, rel=1e-11)
    w = path_weights(kappa, dt, 7)
    assert w.min() > 0
    assert w.sum() == pytest.approx(-math.expm1(-kappa * dt) / kappa, rel=1e-13)
    # exact for a cost linear in time: int_0^dt e^{-kappa t} (2 + 3 t) dt
    t = np.linspace(0, dt, 8)
    exact = quad(lambda s: math.exp(-kappa * s) * (2 + 3 * s), 0, dt, epsabs=0,
                 epsrel=1e-13)[0]
    assert w @ (2 + 3 * t) == pytest.approx(exact, rel=1e-11)


def test_interpolation_matrix_rows_and_linear_exactness():
    g = Grid([-1, 0, 2], [1, 3, 4], (5, 7, 4), periodic=[False, False, True])
    rng = np.random.default_rng(0)
    y = np.stack([rng.uniform(-1.5, 1.5, 300), rng.uniform(-0.5, 3.5, 300),
                  rng.uniform(-3, 9, 300)])
    P = interpolation_matrix(g, y)
    assert P.shape == (300, g.size) and P.nnz == 300 * 8
    assert P.min() >= 0
    np.testing.assert_allclose(np.asarray(P.sum(axis=1)).ravel(), 1.0, rtol=1e-14)
    X = g.points()
    # a field linear on the bounded axes and of the period on the third: multilinear
    # interpolation reproduces the first exactly at the projected points, and agrees with
    # Grid.interpolate (clamped, wrapped) on any field
    lin = 2.0 * X[0] - 0.7 * X[1] + 1.0
    yc = np.stack([np.clip(y[0], -1, 1), np.clip(y[1], 0, 3), y[2]])
    np.testing.assert_allclose(P @ lin.ravel(), 2.0 * yc[0] - 0.7 * yc[1] + 1.0, atol=1e-12)
    field = rng.normal(size=g.shape)
    np.testing.assert_allclose(P @ field.ravel(), g.interpolate(field, y), atol=1e-12)


def _random_policy_case(seed, periodic=False):
    rng = np.random.default_rng(seed)
    g = Grid([-2, -2], [2, 2], (41, 37), periodic=[periodic, False])
    table = rng.uniform(-3, 3, (1,) + g.shape)
    sup = TruncatedGaussian([0.3, -0.2], np.diag([0.4, 0.3]), [-1.5, -1.5], [1.5, 1.0])
    return g, table, sup


@pytest.mark.parametrize(("seed", "periodic", "cfl"), [(0, False, DEFAULT_CFL),
                                                      (1, True, 3.0), (2, False, 0.7)])
def test_duality_and_mass_to_rounding(seed, periodic, cfl):
    g, table, sup = _random_policy_case(seed, periodic)
    pol = GridPolicy(g, table)
    r = density_adjoint(g, DYN, pol, sup, KAPPA, scheme=SL, cfl=cfl, solver="direct")
    assert r.info["scheme"] == SL and r.info["substeps"] == math.ceil(cfl - 1e-9)
    phi = sup.on_grid(g)
    dv = g.cell_volume
    ch = semi_lagrangian_chain(g, lambda x: DYN(x, pol(x)), KAPPA, cfl=cfl)
    assert ch.dt == r.info["dt"]
    C = COST(g.points(), table)
    V, _ = ch.value(C, solver="direct")
    assert V.min() >= 0  # monotone: C >= 0
    primal = np.sum(phi * V) * dv  # <phi_+, V_SL>
    dual = np.sum(r.density * C) * dv  # <rho, C>
    assert dual == pytest.approx(primal, rel=1e-12)
    assert r.density.min() >= 0
    assert KAPPA * r.density.sum() * dv == pytest.approx(phi.sum() * dv, rel=1e-12)
    assert r.mass_check is not None and r.mass_check.passed
    # the Neumann iteration (the default solver): its stated bound, 1e-11 by default
    it = density_adjoint(g, DYN, pol, sup, KAPPA, scheme=SL, cfl=cfl)
    assert it.info["solver"] == "neumann" and it.info["error_bound"] <= 1e-11
    assert np.abs(it.density - r.density).sum() <= 1e-11 * np.abs(r.density).sum()
    Vi, info = ch.value(C)
    assert info["solver"] == "neumann"
    assert np.abs(Vi - V).max() <= 1e-11 * np.abs(V).max()
    # a constant cost is valued exactly: Q 1 = (1 - gamma) / kappa, so V = 1 / kappa
    V1, _ = ch.value(np.ones(g.shape), solver="direct")
    np.testing.assert_allclose(V1, 1.0 / KAPPA, rtol=1e-12)


def test_primal_against_the_analytic_value():
    """A linear policy u = -K x: V(x) = x^T P x (Lyapunov); <phi_+, V_SL> / Phi_+ converges
    to trace(P E[x0 x0^T]), and so, by the duality, does <rho, C> / Phi_+."""
    kappa = 2.0
    K = np.array([1.0, 1.5])
    sup = Gaussian([0.8, -0.5], np.diag([0.15, 0.1]))
    Acl = np.array([[0.0, 1.0], [-1.0, -0.3]]) - np.array([[0.0], [1.0]]) @ K[None]
    P = solve_continuous_lyapunov((Acl - kappa / 2 * np.eye(2)).T,
                                  -(np.diag([1.0, 0.5]) + np.outer(K, K)))
    analytic = np.trace(P @ (sup.cov + np.outer(sup.mean, sup.mean)))
    errors = []
    for n in (61, 121):
        g = Grid([-3, -3], [3, 3], (n, n))
        X = g.points()
        table = -(K[:, None, None] * X).sum(axis=0)[None]
        pol = GridPolicy(g, table)
        r = density_adjoint(g, DYN, pol, sup, kappa, scheme=SL)
        dual = np.sum(r.density * COST(X, table)) / np.sum(sup.on_grid(g))
        errors.append(abs(dual - analytic) / analytic)
    assert errors[1] < 0.01
    assert errors[1] < 0.6 * errors[0]


def test_drift_array_matches_the_callable_for_a_constant_field():
    g = Grid([-2, -1], [2, 1], (33, 17))
    drift = np.stack([np.full(g.shape, 0.4), np.full(g.shape, -0.1)])
    sup = Gaussian([-1.0, 0.2], 0.05)
    a = density_adjoint(g, drift, None, sup, 0.7, scheme=SL)
    b = density_adjoint(g, lambda x: np.stack([0.4 + 0 * x[0], -0.1 + 0 * x[0]]), None, sup,
                        0.7, scheme=SL)
    np.testing.assert_allclose(a.density, b.density, rtol=1e-12, atol=1e-15)
    assert a.mass_check is not None and a.mass_check.passed


def test_bad_options_name_the_argument():
    g, table, sup = _random_policy_case(0)
    pol = GridPolicy(g, table)
    with pytest.raises(ValueError, match="`scheme`"):
        density_adjoint(g, DYN, pol, sup, KAPPA, scheme="lax-wendroff")
    with pytest.raises(ValueError, match="`cfl`"):
        density_adjoint(g, DYN, pol, sup, KAPPA, scheme=SL, cfl=0)
    with pytest.raises(ValueError, match="`dt`"):
        density_adjoint(g, DYN, pol, sup, KAPPA, scheme=SL, dt=-1.0)
    with pytest.raises(TypeError, match="`cfl` and `dt`"):
        density_adjoint(g, DYN, pol, sup, KAPPA, dt=0.1)


# --------------------------------------------------------------------- the Fig. 3 toy
@pytest.fixture(scope="module")
def toy_exact():
    """The closed form on 161^2 nodes (tests/test_toy.py); 81^2 and 41^2 are its every
    second and fourth node."""
    return _closed_form(toy_grid(161))


def _toy_l1(n, exact161, **kw):
    g = toy_grid(n)
    ex = exact161[:: 160 // (n - 1), :: 160 // (n - 1)]
    r = density_adjoint(g, toy_closed_loop, None, toy_supply(), KAPPA_TOY, **kw)
    assert r.mass_check is not None and r.mass_check.passed
    return float(np.abs(r.density - ex).sum() / ex.sum())


def test_toy_at_the_shipped_grid(toy_exact):
    """Issue 20's target: <= 10% L1 at 161^2 (upwind: 40%). Measured: 7.4% at the default
    cfl = 16, 2.2% with dt = 2 s."""
    sl = _toy_l1(161, toy_exact, scheme=SL)
    up = _toy_l1(161, toy_exact)
    assert sl <= 0.10
    assert up > 0.3 and sl < up / 4
    assert _toy_l1(161, toy_exact, scheme=SL, dt=2.0) < 0.03


def _order(errors):
    h = np.array([8 / 40, 8 / 80, 8 / 160])
    return float(np.polyfit(np.log(h), np.log(errors), 1)[0])


def test_toy_order_of_convergence(toy_exact):
    """Fitted slopes of log L1 vs log h on 41^2, 81^2, 161^2 nodes.

    A step of linear interpolation adds at most ``dx^2 / 4`` of variance per axis, once per
    ``dt``: a numerical diffusion ``O(dx^2 / dt)``; the path deposit, the RK4 and the time
    quadrature add ``O(dx^2)``. So at a fixed ``cfl`` (``dt ~ dx``) the scheme is first
    order, and at a fixed ``dt`` second order. Measured (pre-asymptotic: the L1 error of a
    smeared peak grows less than linearly with the smearing on the coarse grids):
    0.71 at cfl = 16 (L1 0.199, 0.123, 0.074) and 1.34 at dt = 1 s (0.215, 0.093, 0.033);
    the upwind scheme: 0.5.
    """
    fixed_cfl = _order([_toy_l1(n, toy_exact, scheme=SL) for n in (41, 81, 161)])
    fixed_dt = _order([_toy_l1(n, toy_exact, scheme=SL, dt=1.0) for n in (41, 81, 161)])
    assert fixed_cfl == pytest.approx(0.71, abs=0.1)
    assert fixed_dt == pytest.approx(1.34, abs=0.15)
    assert fixed_dt > fixed_cfl + 0.4


# ------------------------------------------------------------------------ scenarios
def test_scenario_option():
    import tomllib
    from pathlib import Path

    import densafe
    from densafe.scenario import scenario_from_dict

    path = Path(densafe.__file__).parent / "scenarios" / "dubins.toml"
    doc = tomllib.loads(path.read_text())
    doc["synthesis"]["density"] = "adjoint"

    def load(density):
        return scenario_from_dict(doc | {"density": density}, base_dir=path.parent)

    sc = load({"scheme": SL, "cfl": 8})
    assert sc.density == {"scheme": SL, "cfl": 8}
    for density, needle in [({"scheme": "weno"}, "density.scheme"),
                            ({"scheme": SL, "cfl": 0}, "density.cfl"),
                            ({"cfl": 4}, "density.cfl"),
                            ({"scheme": "upwind", "dt": 0.1}, "density.dt")]:
        with pytest.raises(ValueError, match=needle.replace(".", r"\.")):
            load(density)


@pytest.mark.slow  # > 10 s: make test-slow (the suite stays under 10 minutes)
def test_algorithm_1_with_the_semi_lagrangian_adjoint():
    """The planar disc of tests/test_synthesis.py: converges, every check passed (the
    trajectory check simulates the returned policy). The primal is still the upwind HJB, so
    ``primal_cost = dual_cost + penalty_cost`` is not asserted (it holds for "upwind")."""
    from test_synthesis import GRID, _problem

    from densafe.synthesis import synthesize

    res = synthesize(_problem(), GRID, density="adjoint", density_options={"scheme": SL},
                     max_iter=30, progress=False)
    assert res.converged, res.message
    assert all(c["passed"] for c in res.checks.values()), res.checks
    assert res.history[0]["danger_fraction"] > 0.1
    assert res.history[-1]["mass_check"]
