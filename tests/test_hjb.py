"""The primal: upwind operator, exact improvement, and policy iteration against analytic values."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg as sla
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from densafe import ControlAffine, Grid, QuadraticCost
from densafe.hjb import (
    HJBSettings,
    LinearSolverSettings,
    PolicyEvaluationError,
    evaluate_policy,
    forward_backward_differences,
    solve_hjb,
    system_matrix,
    upwind_generator,
)
from densafe.hjb.improve import improve_affine_quadratic, upwind_hamiltonian

KAPPA = 0.1
A_DI = np.array([[0.0, 1.0], [0.0, 0.0]])
B_DI = np.array([[0.0], [1.0]])


def _double_integrator(n: int):
    grid = Grid([-2, -2], [2, 2], (n, n))
    sol = solve_hjb(
        grid,
        dynamics=ControlAffine.linear(A_DI, B_DI),
        cost=QuadraticCost.lqr(np.eye(2), np.eye(1)),
        kappa=KAPPA,
        u_lo=[-10.0],
        u_hi=[10.0],
    )
    # discounted LQR: V = x'Px with P from the CARE of (A - kappa/2 I, B, Q, R)
    P = sla.solve_continuous_are(A_DI - 0.5 * KAPPA * np.eye(2), B_DI, np.eye(2), np.eye(1))
    x = grid.points()
    exact = np.einsum("i...,ij,j...->...", x, P, x)
    inner = np.all(np.abs(x) <= 1.0, axis=0)
    err = np.abs(sol.value - exact)[inner]
    return sol, float(err.max()), float(err.max() / exact[inner].max())


def test_discounted_lqr_convergence_order():
    errs = []
    for n in (51, 101, 201):
        sol, err, rel = _double_integrator(n)
        assert sol.converged, sol.message
        assert sol.improvement == "typed-exact"
        errs.append(err)
    h = 4.0 / (np.array([51, 101, 201]) - 1)
    order = np.polyfit(np.log(h), np.log(errs), 1)[0]
    assert order >= 0.8, (order, errs)
    assert rel <= 0.03, rel  # max relative error at 201^2, inner half of the domain


def test_lqr_policy_matches_riccati_gain():
    sol, _, _ = _double_integrator(101)
    P = sla.solve_continuous_are(A_DI - 0.5 * KAPPA * np.eye(2), B_DI, np.eye(2), np.eye(1))
    K = (B_DI.T @ P)[0]
    x = sol.grid.points()
    inner = np.all(np.abs(x) <= 0.75, axis=0)
    u_exact = -(K[0] * x[0] + K[1] * x[1])
    assert np.max(np.abs(sol.policy[0] - u_exact)[inner]) < 0.25 * np.max(np.abs(u_exact[inner]))


def _min_time_1d(n: int, kappa: float = 0.5):
    # x' = u, |u| <= 1, cost 1 outside the target [-0.25, 0.25]
    grid = Grid([-1.0], [1.0], (n,))
    sol = solve_hjb(
        grid,
        dynamics=lambda x, u: u,
        cost=lambda x, u: (np.abs(x[0]) > 0.25).astype(float),
        kappa=kappa,
        u_lo=[-1.0],
        u_hi=[1.0],
        # from u = const, each policy iteration moves the front by about one node
        settings=HJBSettings(n_candidates=3, max_iter=1000),
    )
    T = np.maximum(np.abs(grid.axes[0]) - 0.25, 0.0)
    exact = (1.0 - np.exp(-kappa * T)) / kappa
    return sol, exact


def test_minimum_time_closed_form():
    errs = []
    for n in (41, 81, 161, 321):
        sol, exact = _min_time_1d(n)
        assert sol.converged
        # plain callables, F affine and C constant in u: the exact piecewise-linear step
        assert sol.improvement == "probed-exact", sol.improvement_detail
        x = sol.grid.axes[0]
        # the optimal input points to the target
        out = np.abs(x) > 0.25 + 1e-9
        assert np.all(sol.policy[0][out] == -np.sign(x[out]))
        errs.append(np.max(np.abs(sol.value - exact)))
    h = 2.0 / (np.array([41, 81, 161, 321]) - 1)
    order = np.polyfit(np.log(h), np.log(errs), 1)[0]
    assert order >= 0.8, (order, errs)
    assert errs[-1] < 0.01


drift_arrays = arrays(
    np.float64, (2, 4, 5), elements=st.floats(-50, 50, allow_nan=False, allow_subnormal=False)
)


@settings(max_examples=40, deadline=None)
@given(drift=drift_arrays, kappa=st.floats(1e-3, 10.0))
def test_upwind_matrix_is_an_m_matrix(drift, kappa):
    grid = Grid([-1, 0], [1, 3], (4, 5))
    A = upwind_generator(grid, drift).toarray()
    off = A - np.diag(np.diag(A))
    assert np.all(off >= 0)
    np.testing.assert_allclose(A.sum(axis=1), 0.0, atol=1e-9 * (1 + np.abs(A).max()))
    M = system_matrix(grid, drift, kappa).toarray()
    diag = np.diag(M)
    np.testing.assert_allclose(diag - np.abs(M - np.diag(diag)).sum(axis=1), kappa, rtol=1e-9,
                               atol=1e-9 * (1 + np.abs(M).max()))
    Minv = np.linalg.inv(M)  # inverse-positive: a nonsingular M-matrix
    assert np.all(Minv >= -1e-9 * np.abs(Minv).max())


@settings(max_examples=30, deadline=None)
@given(drift=drift_arrays)
def test_generator_is_the_upwind_difference(drift):
    grid = Grid([-1, 0], [1, 3], (4, 5))
    V = np.random.default_rng(0).standard_normal(grid.shape)
    Dp, Dm = forward_backward_differences(grid, V)
    AV = (upwind_generator(grid, drift) @ V.ravel()).reshape(grid.shape)
    np.testing.assert_allclose(AV, upwind_hamiltonian(0.0, drift, Dp, Dm), atol=1e-9)


@pytest.mark.parametrize("seed", range(5))
def test_exact_minimization_against_brute_force(seed):
    rng = np.random.default_rng(seed)
    n, shape = 3, (6, 5, 4)
    grid = Grid([-1] * n, [1] * n, shape)
    x = grid.points()
    a = rng.standard_normal((n,) + shape)
    b = rng.standard_normal((n, 1) + shape)
    ref = rng.uniform(-3, 3, (1,) + shape)
    dyn = ControlAffine(lambda x_: a, lambda x_: b)
    cost = QuadraticCost(R=[[0.7]], state_cost=lambda x_: x_[0] ** 2, reference=lambda x_: ref)
    Dp = 3 * rng.standard_normal((n,) + shape)
    Dm = 3 * rng.standard_normal((n,) + shape)
    lo, hi = np.array([-2.0]), np.array([2.5])
    u = improve_affine_quadratic(x, dyn, cost, Dp, Dm, lo, hi)
    assert np.all((u >= lo[0]) & (u <= hi[0]))

    def H(uu):
        return upwind_hamiltonian(cost(x, uu), dyn(x, uu), Dp, Dm)

    h_star = H(u)
    grid_u = np.linspace(lo[0], hi[0], 4001)
    h_brute = np.min([H(np.full((1,) + shape, v)) for v in grid_u], axis=0)
    assert np.all(h_star <= h_brute + 1e-9)  # never worse than any sampled input
    # and the brute force comes within its resolution: |dH/du| <= lip, sample gap du
    lip = 2 * 0.7 * (np.abs(ref) + 2.5)[0] + np.sum(
        np.abs(b[:, 0]) * np.maximum(np.abs(Dp), np.abs(Dm)), axis=0
    )
    du = grid_u[1] - grid_u[0]
    assert np.all(h_star >= h_brute - 0.5 * du * lip - 1e-12)


def test_two_input_minimization():
    """m > 1: exact where H is one quadratic (Dp == Dm), never worse than the current policy."""
    rng = np.random.default_rng(7)
    n, shape = 2, (5, 4)
    grid = Grid([-1] * n, [1] * n, shape)
    x = grid.points()
    a = rng.standard_normal((n,) + shape)
    b = rng.standard_normal((n, 2) + shape)
    dyn = ControlAffine(lambda x_: a, lambda x_: b)
    cost = QuadraticCost(R=np.diag([1.0, 0.5]), reference=lambda x_: np.ones((2,) + shape))
    lo, hi = np.array([-1.0, -1.0]), np.array([1.0, 1.0])
    vals = np.linspace(-1, 1, 201)
    D = rng.standard_normal((n,) + shape)

    def H(uu, Dp, Dm):
        return upwind_hamiltonian(cost(x, uu), dyn(x, uu), Dp, Dm)

    u = improve_affine_quadratic(x, dyn, cost, D, D, lo, hi)
    brute = np.min(
        [H(np.stack([np.full(shape, p), np.full(shape, q)]), D, D) for p in vals for q in vals],
        axis=0,
    )
    assert np.all(H(u, D, D) <= brute + 1e-9)
    Dp, Dm = rng.standard_normal((2, n) + shape)
    current = rng.uniform(-1, 1, (2,) + shape)
    u = improve_affine_quadratic(x, dyn, cost, Dp, Dm, lo, hi, current)
    assert np.all(H(u, Dp, Dm) <= H(current, Dp, Dm) + 1e-12)
    assert np.all((u >= -1) & (u <= 1))


def test_policy_iteration_is_monotone():
    values = []
    grid = Grid([-2, -2], [2, 2], (41, 41))
    solve_hjb(
        grid,
        dynamics=ControlAffine.linear(A_DI, B_DI),
        cost=QuadraticCost.lqr(np.eye(2), np.eye(1)),
        kappa=KAPPA,
        u_lo=[-3.0],
        u_hi=[3.0],
        settings=HJBSettings(inexact=False),
        callback=lambda it, V, u: values.append(V.copy()),
    )
    assert len(values) >= 3
    for prev, new in zip(values, values[1:], strict=False):
        assert np.all(new <= prev + 1e-6 * (1 + np.abs(prev).max()))


def test_direct_and_iterative_solvers_agree():
    grid = Grid([-2, -2], [2, 2], (31, 31))
    pol = np.random.default_rng(1).uniform(-1, 1, (1,) + grid.shape)
    dyn = ControlAffine.linear(A_DI, B_DI)
    cost = QuadraticCost.lqr(np.eye(2), np.eye(1))
    V1 = evaluate_policy(grid, dyn, cost, KAPPA, pol, linear=LinearSolverSettings(method="direct"))
    V2 = evaluate_policy(grid, dyn, cost, KAPPA, pol, linear=LinearSolverSettings(rtol=1e-12))
    V3 = evaluate_policy(
        # 1e-11: at 1e-12 Jacobi-BiCGSTAB's recursive residual drifts below the true one
        # (true 4e-12 at 164 iterations), which evaluate_policy now refuses
        grid, dyn, cost, KAPPA, pol, linear=LinearSolverSettings(preconditioner="jacobi",
                                                                 rtol=1e-11)
    )
    np.testing.assert_allclose(V2, V1, rtol=1e-8, atol=1e-8)
    np.testing.assert_allclose(V3, V1, rtol=1e-8, atol=1e-8)
    M = system_matrix(grid, dyn(grid.points(), pol), KAPPA)
    c = cost(grid.points(), pol).ravel()
    np.testing.assert_allclose(M @ V1.ravel(), c, rtol=1e-9, atol=1e-9)


def test_penalty_raises_the_value_in_the_danger_set():
    grid = Grid([-2, -2], [2, 2], (41, 41))
    x = grid.points()
    danger = (x[0] - 1.0) ** 2 + x[1] ** 2 < 0.25
    kw = dict(dynamics=ControlAffine.linear(A_DI, B_DI), cost=QuadraticCost.lqr(np.eye(2), [[1]]),
              kappa=KAPPA, u_lo=[-3.0], u_hi=[3.0])
    base = solve_hjb(grid, **kw)
    pen = solve_hjb(grid, sigma=50.0, danger=danger, **kw)
    assert pen.converged
    assert np.all(pen.value >= base.value - 1e-6)
    assert np.min(pen.value[danger] - base.value[danger]) > 1.0


# ------------------------------------------------------------------ bad input
def _kw(**over):
    kw = dict(dynamics=ControlAffine.linear(A_DI, B_DI), cost=QuadraticCost.lqr(np.eye(2), [[1]]),
              kappa=KAPPA, u_lo=[-1.0], u_hi=[1.0])
    kw.update(over)
    return kw


GRID = Grid([-1, -1], [1, 1], (5, 5))


@pytest.mark.parametrize(
    "over, name",
    [
        (dict(kappa=0.0), "kappa"),
        (dict(kappa=-1.0), "kappa"),
        (dict(kappa=float("nan")), "kappa"),
        (dict(u_lo=[2.0], u_hi=[1.0]), "u_lo"),
        (dict(u_lo=[0.0, 0.0], u_hi=[1.0]), "u_lo"),
        (dict(dynamics=lambda x, u: x[:1]), "dynamics"),
        (dict(dynamics=lambda x, u: x * np.nan), "dynamics"),
        (dict(cost=lambda x, u: np.ones(3)), "cost"),
        (dict(cost=lambda x, u: np.full(x.shape[1:], np.inf)), "cost"),
        (dict(sigma=-1.0), "sigma"),
        (dict(sigma=np.ones((2, 2))), "sigma"),
        (dict(sigma=1.0, danger=np.ones((5, 4), bool)), "danger"),
        (dict(initial_policy=np.zeros((2, 5, 5))), "initial_policy"),
    ],
)
def test_bad_input_names_the_argument(over, name):
    with pytest.raises(ValueError, match=name):
        solve_hjb(GRID, **_kw(**over))


@pytest.mark.parametrize(
    "args, name",
    [
        (([0, 0], [1, 1], (3,)), "shape"),
        (([1, 0], [1, 1], (3, 3)), "lo"),
        (([0, 0], [1], (3, 3)), "hi"),
        (([0, 0], [1, 1], (1, 3)), "shape"),
        (([0] * 7, [1] * 7, (2,) * 7), "lo"),
    ],
)
def test_bad_grid(args, name):
    with pytest.raises(ValueError, match=name):
        Grid(*args)


def test_stencil_transpose_matches_csr_transpose():
    from densafe.hjb.linsolve import StencilSystem
    from densafe.hjb.operator import UpwindStencil

    grid = Grid([-1, 0, 0], [1, 3, 1], (4, 5, 3))
    drift = np.random.default_rng(3).standard_normal((3,) + grid.shape)
    st_ = UpwindStencil(grid)
    S = -st_.slot_values(drift)
    S[:, 3] += 0.3
    sysm = StencilSystem(S, grid.shape)
    M = system_matrix(grid, drift, 0.3).toarray()
    np.testing.assert_allclose(sysm.to_csr().toarray(), M, atol=1e-14)
    np.testing.assert_allclose(sysm.transpose().to_csr().toarray(), M.T, atol=1e-14)
    b = np.random.default_rng(4).standard_normal(grid.size)
    from densafe.hjb import solve_linear

    x, info = solve_linear(sysm.transpose(), b, settings=LinearSolverSettings(rtol=1e-12))
    assert info.converged
    np.testing.assert_allclose(M.T @ x, b, atol=1e-9)


# ------------------------------------------------------------ honest status
def _lqr_61(**settings):
    grid = Grid([-2, -2], [2, 2], (61, 61))
    return solve_hjb(grid, dynamics=ControlAffine.linear(A_DI, B_DI),
                     cost=QuadraticCost.lqr(np.eye(2), np.eye(1)), kappa=KAPPA, u_lo=[-10.0],
                     u_hi=[10.0], settings=HJBSettings(**settings))


@pytest.mark.parametrize("maxiter", [1, 3])
@pytest.mark.parametrize("max_iter", [3, 8, 50])
def test_converged_is_never_true_above_the_linear_tolerance(maxiter, max_iter):
    rtol = 1e-8
    sol = _lqr_61(max_iter=max_iter, linear=LinearSolverSettings(maxiter=maxiter, rtol=rtol))
    assert sol.linear_residual == sol.residual_history[-1]
    if sol.converged:
        assert sol.linear_converged and sol.linear_residual <= rtol, sol.message
    if sol.linear_residual > rtol:
        assert not sol.converged and not sol.linear_converged
        assert "above the linear tolerance" in sol.message, sol.message


def test_short_linear_solves_are_reported():
    # 61^2 LQR, 3 Krylov iterations a solve, 8 policy iterations: the last solve falls short
    sol = _lqr_61(max_iter=8, linear=LinearSolverSettings(maxiter=3))
    assert sol.linear_residual > 1e-8
    assert not sol.converged and not sol.linear_converged
    assert "above the linear tolerance" in sol.message and "linear.maxiter" in sol.message
    full = _lqr_61()
    assert full.converged and full.linear_converged and full.linear_residual <= 1e-8


def test_evaluate_policy_refuses_an_unconverged_solve():
    grid = Grid([-2, -2], [2, 2], (41, 41))
    pol = np.random.default_rng(2).uniform(-1, 1, (1,) + grid.shape)
    dyn = ControlAffine.linear(A_DI, B_DI)
    cost = QuadraticCost.lqr(np.eye(2), np.eye(1))
    V = evaluate_policy(grid, dyn, cost, KAPPA, pol, linear=LinearSolverSettings(method="direct"))
    with pytest.raises(PolicyEvaluationError, match="missed its tolerance") as exc:
        evaluate_policy(grid, dyn, cost, KAPPA, pol, linear=LinearSolverSettings(maxiter=1))
    err = exc.value
    assert err.info.residual > err.rtol == 1e-8 and err.info.iterations == 1
    # the iterate it refused to return is far from the value
    assert np.max(np.abs(err.value - V)) > 0.1 * np.max(np.abs(V))


def test_linear_solver_errors_propagate_with_context(monkeypatch):
    import densafe.hjb.solver as solver

    def broken(*args, **kwargs):
        raise RuntimeError("linear solver bicgstab+ilu0 diverged")

    monkeypatch.setattr(solver, "solve_linear", broken)
    with pytest.raises(RuntimeError, match="diverged") as exc:
        _lqr_61(max_iter=3)
    assert any("policy evaluation 1" in note for note in exc.value.__notes__)


def test_multilevel_cold_start_reaches_the_same_fixed_point():
    """Nested iteration changes the work, not the answer (policy iteration's fixed point)."""
    from densafe.hjb import HJBSettings

    grid = Grid([-2, -2], [2, 2], (121, 121))
    F = ControlAffine.linear([[0, 1], [0, 0]], [[0], [1]])
    C = QuadraticCost.lqr(np.eye(2), [[1.0]])
    kw = dict(dynamics=F, cost=C, kappa=0.1, u_lo=[-3.0], u_hi=[3.0])
    cold = solve_hjb(grid, settings=HJBSettings(multilevel=False), **kw)
    ml = solve_hjb(grid, settings=HJBSettings(multilevel_min_nodes=2000), **kw)
    assert cold.converged and ml.converged
    assert [lv["shape"] for lv in ml.levels] == [[31, 31], [61, 61]]
    assert not cold.levels and ml.timings["coarse"] > 0
    # both stop at policy_tol (1e-6 of the input range): values agree to that order
    np.testing.assert_allclose(ml.value, cold.value, rtol=0, atol=1e-6 * np.abs(cold.value).max())
    np.testing.assert_allclose(ml.policy, cold.policy, atol=1e-4 * 6)
