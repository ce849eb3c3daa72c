"""Plain callables F(x, u), C(x, u): probing for the affine-quadratic form, refined search.

Checks against the Riccati value (order of convergence), against the typed path (the same
problem given as ControlAffine/QuadraticCost), and against brute-force minimization of the
upwind Hamiltonian on a fine input lattice.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg as sla

from densafe import ControlAffine, Grid, QuadraticCost
from densafe.hjb import HJBSettings, probe_affine_quadratic, solve_hjb
from densafe.hjb.improve import (
    AffineQuadraticModel,
    input_lattice,
    refine_inputs,
    search_inputs,
    upwind_hamiltonian,
)
from densafe.hjb.operator import forward_backward_differences

KAPPA = 0.1
A_DI = np.array([[0.0, 1.0], [0.0, 0.0]])
B_DI = np.array([[0.0], [1.0]])


def _di_dynamics(x, u):
    return np.stack([x[1], u[0]])


def _di_cost(x, u):
    return x[0] ** 2 + x[1] ** 2 + u[0] ** 2


def _riccati_value(grid):
    # discounted LQR: V = x'Px with P from the CARE of (A - kappa/2 I, B, Q, R)
    P = sla.solve_continuous_are(A_DI - 0.5 * KAPPA * np.eye(2), B_DI, np.eye(2), np.eye(1))
    x = grid.points()
    return np.einsum("i...,ij,j...->...", x, P, x)


# ------------------------------------------------------------------ the LQR, plain
@pytest.mark.parametrize("improvement", ["auto", "search"])
def test_plain_lqr_converges_with_the_grid(improvement):
    errs = []
    rel = np.nan
    for n in (51, 101, 201):
        grid = Grid([-2, -2], [2, 2], (n, n))
        sol = solve_hjb(grid, dynamics=_di_dynamics, cost=_di_cost, kappa=KAPPA, u_lo=[-10.0],
                        u_hi=[10.0], settings=HJBSettings(improvement=improvement))
        assert sol.converged, sol.message
        assert sol.improvement == ("probed-exact" if improvement == "auto" else "search")
        exact = _riccati_value(grid)
        inner = np.all(np.abs(grid.points()) <= 1.0, axis=0)
        err = np.abs(sol.value - exact)[inner]
        errs.append(float(err.max()))
        rel = float(err.max() / exact[inner].max())
    h = 4.0 / (np.array([51, 101, 201]) - 1)
    order = np.polyfit(np.log(h), np.log(errs), 1)[0]
    assert order >= 0.8, (order, errs)
    assert rel <= 0.03, rel  # max relative error at 201^2 on |x|_inf <= 1


def test_plain_lqr_equals_the_typed_path():
    grid = Grid([-2, -2], [2, 2], (61, 61))
    kw = dict(kappa=KAPPA, u_lo=[-10.0], u_hi=[10.0])
    typed = solve_hjb(grid, dynamics=ControlAffine.linear(A_DI, B_DI),
                      cost=QuadraticCost.lqr(np.eye(2), np.eye(1)), **kw)
    plain = solve_hjb(grid, dynamics=_di_dynamics, cost=_di_cost, **kw)
    assert typed.improvement == "typed-exact" and plain.improvement == "probed-exact"
    np.testing.assert_allclose(plain.value, typed.value, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(plain.policy, typed.policy, atol=1e-7)


# ------------------------------------------------------------------------ probing
def _random_affine_quadratic(rng, n, m, shape):
    a = rng.standard_normal((n,) + shape)
    G = rng.standard_normal((n, m) + shape)
    L = rng.standard_normal((m, m))
    R = L @ L.T + 0.5 * np.eye(m)
    ref = rng.standard_normal((m,) + shape)
    c = rng.uniform(0, 3, shape)
    dyn = ControlAffine(lambda x: a, lambda x: G)
    cost = QuadraticCost(R=R, state_cost=lambda x: c, reference=lambda x: ref)
    return dyn, cost


@pytest.mark.parametrize("m", [1, 2, 3])
def test_probe_recovers_the_typed_model(m):
    rng = np.random.default_rng(m)
    n, shape = 3, (5, 4, 3)
    grid = Grid([-1] * n, [1] * n, shape)
    x = grid.points()
    dyn, cost = _random_affine_quadratic(rng, n, m, shape)
    lo, hi = -rng.uniform(0.5, 2, m), rng.uniform(0.5, 3, m)
    probe = probe_affine_quadratic(x, lambda x_, u: dyn(x_, u), lambda x_, u: cost(x_, u), lo, hi)
    assert probe.model is not None, probe.message
    assert probe.evaluations == 1 + 2 * m + m * (m - 1) // 2 + 4
    typed = AffineQuadraticModel.from_typed(x, dyn, cost, lo, hi)
    for name in ("origin", "a", "G", "c0", "g", "R"):
        got, want = getattr(probe.model, name), getattr(typed, name)
        np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-9 * np.abs(want).max(),
                                   err_msg=name)


def _probe_1d(F, C, lo=-1.0, hi=1.0):
    grid = Grid([-1, -1], [1, 1], (6, 5))
    return probe_affine_quadratic(grid.points(), F, C, np.array([lo]), np.array([hi]))


@pytest.mark.parametrize(
    "F, C, reason",
    [
        # odd nonlinearities pass the symmetric second difference: the random inputs catch them
        (lambda x, u: np.stack([x[1], u[0] ** 3]), _di_cost, "not affine"),
        (lambda x, u: np.stack([x[1], np.sin(u[0])]), _di_cost, "not affine"),
        (lambda x, u: np.stack([x[1], np.clip(u[0], -0.5, 0.5)]), _di_cost, "not affine"),
        (lambda x, u: np.stack([x[1], u[0] * (1 + 1e-6 * u[0] ** 2)]), _di_cost, "not affine"),
        (_di_dynamics, lambda x, u: x[0] ** 2 + np.abs(u[0]) ** 3, "not quadratic"),
        (_di_dynamics, lambda x, u: x[0] ** 2 + np.abs(u[0]), "not quadratic"),
        (_di_dynamics, lambda x, u: x[0] ** 2 - u[0] ** 2, "concave"),
        (lambda x, u: np.stack([x[1], np.log(u[0])]), _di_cost, "non-finite"),
    ],
)
def test_probe_rejects(F, C, reason):
    with np.errstate(all="ignore"):
        probe = _probe_1d(F, C)
    assert probe.model is None
    assert reason in probe.message, probe.message


def test_probe_accepts_a_cost_linear_in_u_and_a_state_dependent_input_matrix():
    probe = _probe_1d(lambda x, u: np.stack([x[1], np.cos(x[0]) * u[0] - x[1] ** 3]),
                      lambda x, u: 1.0 + x[0] ** 2 * u[0], lo=-0.3, hi=2.0)
    assert probe.model is not None, probe.message
    np.testing.assert_array_equal(probe.model.R, 0.0)  # linear in u: exactly zero curvature


def test_probe_needs_positive_definite_R_for_several_inputs():
    grid = Grid([-1, -1], [1, 1], (4, 4))
    probe = probe_affine_quadratic(grid.points(), lambda x, u: u, lambda x, u: u[0] ** 2,
                                   np.array([-1.0, -1.0]), np.array([1.0, 1.0]))
    assert probe.model is None and "positive definite" in probe.message


def test_two_input_probed_path_matches_typed():
    grid = Grid([-2, -2], [2, 2], (41, 41))
    Rm = np.array([[1.0, 0.3], [0.3, 0.5]])
    A = np.array([[0.0, 1.0], [-1.0, -0.2]])
    Bm = np.array([[1.0, 0.0], [0.2, 1.0]])
    kw = dict(kappa=0.2, u_lo=[-1.0, -2.0], u_hi=[1.5, 2.0])
    typed = solve_hjb(grid, dynamics=ControlAffine.linear(A, Bm),
                      cost=QuadraticCost.lqr(np.eye(2), Rm), **kw)
    plain = solve_hjb(
        grid, dynamics=lambda x, u: np.einsum("ij,j...->i...", A, x)
        + np.einsum("ij,j...->i...", Bm, u),
        cost=lambda x, u: (x**2).sum(0) + np.einsum("i...,ij,j...->...", u, Rm, u), **kw,
    )
    assert typed.converged and plain.converged, (typed.message, plain.message)
    assert plain.improvement == "probed-exact"
    np.testing.assert_allclose(plain.value, typed.value, rtol=1e-8, atol=1e-8)


# ----------------------------------------------------- non-affine: refined search
def _sin_dynamics(x, u):
    return np.stack([x[1], np.sin(u[0])])


def _cubic_cost(x, u):
    return x[0] ** 2 + x[1] ** 2 + 0.5 * u[0] ** 2 + 0.5 * np.abs(u[0]) ** 3


U_BOX = (np.array([-1.4]), np.array([1.4]))


def _nonaffine_solution(n=41, **settings):
    grid = Grid([-2, -2], [2, 2], (n, n))
    values = []
    sol = solve_hjb(grid, dynamics=_sin_dynamics, cost=_cubic_cost, kappa=KAPPA,
                    u_lo=U_BOX[0], u_hi=U_BOX[1],
                    settings=HJBSettings(inexact=False, **settings),
                    callback=lambda it, V, u: values.append(V.copy()))
    return grid, sol, values


def test_nonaffine_problem_takes_the_search_path_and_stays_monotone():
    grid, sol, values = _nonaffine_solution()
    assert sol.improvement == "search"
    assert "not affine" in sol.improvement_detail
    assert sol.converged, sol.message
    assert len(values) >= 3
    for prev, new in zip(values, values[1:], strict=False):
        assert np.all(new <= prev + 1e-9 * (1 + np.abs(prev).max()))


def test_refined_search_matches_brute_force():
    grid, sol, _ = _nonaffine_solution()
    x = grid.points()
    Dp, Dm = forward_backward_differences(grid, sol.value)
    lo, hi = U_BOX
    span = hi - lo
    n_c = 21
    tol = 0.01 * float(np.min(grid.spacing / (grid.hi - grid.lo)))  # the documented default
    def H(v):
        return upwind_hamiltonian(_cubic_cost(x, v), _sin_dynamics(x, v), Dp, Dm)

    # the search path of solve_hjb (lattice, then golden-section refinement) on this H
    u_lat = search_inputs(H, grid.shape, input_lattice(lo, hi, n_c), None)
    u = refine_inputs(H, u_lat, lo, hi, span / (n_c - 1), tol * span, 1)

    fine = np.linspace(lo[0], hi[0], 28001)
    h_brute = np.min([H(np.full((1,) + grid.shape, v)) for v in fine], axis=0)
    # |dH/du| <= |C_u| + |cos u| max(|D+|, |D-|): H is Lipschitz with this constant, so a
    # point within tol*span/2 of a minimizer is within lip*tol*span/2 of its value
    lip = (lo[0] ** 2 * 1.5 + abs(lo[0])) + np.maximum(np.abs(Dp[1]), np.abs(Dm[1]))
    h_ref, h_lat = H(u), H(u_lat)
    assert np.all(h_ref <= h_lat)  # refinement never increases H
    assert np.all(h_ref <= h_brute + lip * tol * span[0] / 2 + 1e-12)
    assert np.all(h_ref >= h_brute - lip * (fine[1] - fine[0]) / 2 - 1e-12)
    # the lattice alone misses that bound: the refinement is what passes
    assert np.any(h_lat > h_brute + lip * tol * span[0] / 2 + 1e-12)


def test_refined_search_two_inputs_matches_brute_force():
    # separable in (u1, u2), so coordinate-wise refinement reaches the joint minimizer
    grid = Grid([-1, -1], [1, 1], (9, 8))
    x = grid.points()
    rng = np.random.default_rng(5)
    Dp, Dm = 2 * rng.standard_normal((2, 2) + grid.shape)

    def F(x_, u):
        return np.stack([np.sin(u[0]) + 0.1 * x_[1], u[1] + 0.3 * u[1] ** 3])

    def C(x_, u):
        return x_[0] ** 2 + np.abs(u[0]) ** 3 + 0.5 * u[0] ** 2 + np.cosh(u[1])

    lo, hi = np.array([-1.2, -1.0]), np.array([1.2, 0.8])
    span = hi - lo
    tol = 1e-4
    def H(v):
        return upwind_hamiltonian(C(x, v), F(x, v), Dp, Dm)

    u0 = search_inputs(H, grid.shape, input_lattice(lo, hi, 11), None)
    u = refine_inputs(H, u0, lo, hi, span / 10, tol * span, 2)

    a1, a2 = np.linspace(lo[0], hi[0], 1201), np.linspace(lo[1], hi[1], 901)
    h1 = np.min([H(np.stack([np.full(grid.shape, p), np.zeros(grid.shape)])) for p in a1], 0)
    h2 = np.min([H(np.stack([np.zeros(grid.shape), np.full(grid.shape, q)])) for q in a2], 0)
    h_brute = h1 + h2 - H(np.zeros((2,) + grid.shape))  # separable: H(p, q) splits
    # Lipschitz bounds of H in each input on the box
    lip1 = 3 * 1.2**2 + 1.2 + np.maximum(np.abs(Dp[0]), np.abs(Dm[0]))
    lip2 = np.sinh(1.0) + (1 + 0.9) * np.maximum(np.abs(Dp[1]), np.abs(Dm[1]))
    bound = (lip1 * span[0] + lip2 * span[1]) * tol / 2
    assert np.all(H(u) <= H(u0))
    assert np.all(H(u) <= h_brute + bound + 1e-12)
    res = (lip1 * (a1[1] - a1[0]) + lip2 * (a2[1] - a2[0])) / 2
    assert np.all(H(u) >= h_brute - res - 1e-12)


def test_exact_improvement_refuses_a_nonaffine_problem():
    grid = Grid([-1, -1], [1, 1], (7, 7))
    with pytest.raises(ValueError, match="improvement='exact'.*not affine"):
        solve_hjb(grid, dynamics=_sin_dynamics, cost=_cubic_cost, kappa=KAPPA, u_lo=U_BOX[0],
                  u_hi=U_BOX[1], settings=HJBSettings(improvement="exact"))


def test_exact_keyword_is_gone_and_improvement_exact_works():
    # HJBSettings(exact=...) was deprecated in favour of `improvement`; it is removed now
    with pytest.raises(TypeError, match="exact"):
        HJBSettings(exact=True)  # type: ignore[call-arg]
    st = HJBSettings(improvement="exact")
    grid = Grid([-2, -2], [2, 2], (21, 21))
    sol = solve_hjb(grid, dynamics=_di_dynamics, cost=_di_cost, kappa=KAPPA, u_lo=[-1.0],
                    u_hi=[1.0], settings=st)
    assert sol.improvement == "probed-exact"


@pytest.mark.parametrize(
    "kw, name",
    [
        (dict(improvement="newton"), "improvement"),
        (dict(refine_tol=0.0), "refine_tol"),
        (dict(refine_tol=2.0), "refine_tol"),
        (dict(probe_rtol=0.0), "probe_rtol"),
        (dict(probe_samples=0), "probe_samples"),
    ],
)
def test_bad_settings_name_the_argument(kw, name):
    with pytest.raises(ValueError, match=name):
        HJBSettings(**kw)


# -------------------------------------------------------------------- the Segway
def test_segway_plain_callables_match_the_typed_path():
    from densafe.scenario import load_scenario

    sc = load_scenario("segway")
    grid = sc.grid()  # the shipped scenario's grid
    prob = sc.problem()
    dyn, cost = prob.dynamics, prob.cost
    assert isinstance(dyn, ControlAffine) and isinstance(cost, QuadraticCost)
    kw = dict(kappa=prob.kappa, u_lo=prob.u_lo, u_hi=prob.u_hi)
    typed = solve_hjb(grid, dynamics=dyn, cost=cost, **kw)
    plain = solve_hjb(grid, dynamics=lambda x, u: dyn(x, u), cost=lambda x, u: cost(x, u), **kw)
    assert typed.improvement == "typed-exact" and plain.improvement == "probed-exact"
    assert typed.converged and plain.converged, (typed.message, plain.message)
    V1, V2 = typed.value, plain.value
    big = np.abs(V1) > 0.01 * np.abs(V1).max()
    assert np.max(np.abs(V2 - V1)[big] / np.abs(V1[big])) <= 0.005
