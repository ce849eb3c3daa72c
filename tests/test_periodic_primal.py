"""Periodic axes in the primal: the upwind generator, its differences and the linear solvers.

Checked against a closed form (1-D discounted transport on a circle, first-order
convergence), a brute-force generator built node by node, SciPy's sparse LU, and the
discrete adjoint's mass identity ``kappa * sum(rho) = sum(phi)``.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import scipy.sparse.linalg as spla

import densafe.hjb.stencil as stencil
from densafe.grid import Grid
from densafe.hjb.linsolve import LinearSolverSettings, StencilSystem, solve_linear
from densafe.hjb.operator import (
    UpwindStencil,
    forward_backward_differences,
    system_matrix,
    upwind_generator,
)

L_PERIOD = 2.0
KAPPA = 0.5
ITERATIVE = [
    LinearSolverSettings(rtol=1e-12),
    LinearSolverSettings(rtol=1e-12, ordering="natural"),
    LinearSolverSettings(rtol=1e-12, preconditioner="jacobi"),
]


# ------------------------------------------------------------ 1-D transport, closed form
def transport_exact(x: np.ndarray, c: float) -> np.ndarray:
    """``V(x) = int_0^inf e^{-kappa t} C(x + c t) dt``, ``C = 1 + sin(w x)``, ``w = 2 pi / L``.

    ``= 1/kappa + (kappa sin(w x) + w c cos(w x)) / (kappa^2 + w^2 c^2)``.
    """
    w = 2 * np.pi / L_PERIOD
    return 1 / KAPPA + (KAPPA * np.sin(w * x) + w * c * np.cos(w * x)) / (KAPPA**2 + (w * c) ** 2)


def transport_solve(n: int, c: float, periodic: bool = True,
                    settings: LinearSolverSettings | None = None) -> tuple[Grid, np.ndarray]:
    grid = Grid([0.0], [L_PERIOD], (n,), periodic=[periodic])
    x = grid.axes[0]
    drift = np.full((1, n), c)
    C = 1 + np.sin(2 * np.pi * x / L_PERIOD)
    sysm = StencilSystem.from_drift(UpwindStencil(grid), drift, KAPPA)
    V, info = solve_linear(sysm, C, settings=settings or LinearSolverSettings(rtol=1e-12))
    assert info.converged, info.message
    return grid, V


@pytest.mark.parametrize("c", [1.3, -0.7])
def test_periodic_transport_first_order(c: float) -> None:
    ns = [40, 80, 160]
    errs, dxs = [], []
    for n in ns:
        grid, V = transport_solve(n, c)
        x = grid.axes[0]
        ex = transport_exact(x, c)
        err = float(np.abs(V - ex).max())
        errs.append(err)
        dxs.append(grid.spacing[0])
        # no jump at the seam: the step from the last node to node 0 is the exact one
        seam = V[0] - V[-1]
        assert abs(seam - (ex[0] - ex[-1])) <= 2 * err
    order = np.polyfit(np.log(dxs), np.log(errs), 1)[0]
    assert order >= 0.8, (order, errs)
    assert errs[-1] < 0.05 * np.abs(transport_exact(grid.axes[0], c)).max()


@pytest.mark.parametrize("c", [1.3, -0.7])
def test_periodic_transport_bounded_grid_differs(c: float) -> None:
    # control: the same problem on a bounded axis has an O(1) error near the outflow edge,
    # so the closed-form test above would catch a solver that ignored the seam
    n = 160
    grid, V = transport_solve(n, c, periodic=True)
    err_p = np.abs(V - transport_exact(grid.axes[0], c)).max()
    gb = Grid([0.0], [L_PERIOD * (n - 1) / n], (n,))  # same nodes, no seam
    drift = np.full((1, n), c)
    C = 1 + np.sin(2 * np.pi * gb.axes[0] / L_PERIOD)
    Vb = spla.spsolve(system_matrix(gb, drift, KAPPA).tocsc(), C)
    err_b = np.abs(Vb - transport_exact(gb.axes[0], c)).max()
    assert err_b > 10 * err_p


@pytest.mark.parametrize("settings", ITERATIVE + [LinearSolverSettings(method="direct")])
@pytest.mark.parametrize("c", [1.3, -0.7])
def test_periodic_transport_all_solvers_agree(c: float, settings: LinearSolverSettings) -> None:
    grid, V = transport_solve(64, c, settings=settings)
    ref = spla.spsolve(system_matrix(grid, np.full((1, 64), c), KAPPA).tocsc(),
                       1 + np.sin(2 * np.pi * grid.axes[0] / L_PERIOD))
    np.testing.assert_allclose(V, ref, rtol=1e-9)


# --------------------------------------------------------------- generator, brute force
def brute_generator(grid: Grid, drift: np.ndarray) -> np.ndarray:
    """The upwind generator node by node, with explicit wrap/drop of neighbours."""
    N, n = grid.size, grid.ndim
    A = np.zeros((N, N))
    for I in itertools.product(*[range(s) for s in grid.shape]):
        i = int(np.ravel_multi_index(I, grid.shape))
        for k in range(n):
            f = drift[(k,) + I]
            step = 1 if f > 0 else -1
            J = list(I)
            J[k] += step
            if grid.periodic[k]:
                J[k] %= grid.shape[k]
            elif not 0 <= J[k] < grid.shape[k]:
                continue
            j = int(np.ravel_multi_index(tuple(J), grid.shape))
            A[i, j] += abs(f) / grid.spacing[k]
            A[i, i] -= abs(f) / grid.spacing[k]
    return A


PERIODIC_CASES = [
    ((9, 7), (True, False)),
    ((9, 7), (False, True)),
    ((6, 5), (True, True)),
    ((5, 6, 4), (False, True, False)),
    ((4, 5, 3, 4), (True, False, True, True)),
]


def rotating_drift(grid: Grid, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    x = grid.points()
    f = rng.normal(size=(grid.ndim,) + grid.shape)
    if grid.ndim >= 2:
        f[0] += 6 * np.sin(np.pi * x[1])
        f[1] -= 6 * np.sin(np.pi * x[0])
    return f


@pytest.mark.parametrize("shape,periodic", PERIODIC_CASES)
def test_generator_matches_brute_force(shape, periodic) -> None:
    grid = Grid([-1.0] * len(shape), [1.0] * len(shape), shape, periodic=periodic)
    f = rotating_drift(grid, 1)
    A = upwind_generator(grid, f)
    Ab = brute_generator(grid, f)
    np.testing.assert_allclose(A.toarray(), Ab, atol=1e-12)
    np.testing.assert_allclose(A.sum(axis=1), 0.0, atol=1e-10)
    off = A.toarray() - np.diag(A.diagonal())
    assert off.min() >= 0.0
    assert A.has_sorted_indices or np.all(np.diff(A.indices[A.indptr[0]:A.indptr[1]]) > 0)
    # the one builder: CSR and stencil form of kappa I - A_u are the same matrix
    M = system_matrix(grid, f, KAPPA)
    sysm = StencilSystem.from_drift(UpwindStencil(grid), f, KAPPA)
    np.testing.assert_allclose(M.toarray(), KAPPA * np.eye(grid.size) - Ab, atol=1e-12)
    np.testing.assert_allclose(sysm.to_csr().toarray(), M.toarray(), atol=1e-12)
    v = np.random.default_rng(2).normal(size=grid.size)
    np.testing.assert_allclose(sysm.matvec(v), M @ v, atol=1e-11)
    np.testing.assert_allclose(sysm.residual(v, np.ones(grid.size)), 1 - M @ v, atol=1e-11)


@pytest.mark.parametrize("shape,periodic", PERIODIC_CASES)
def test_transpose_equals_csr_transpose(shape, periodic) -> None:
    grid = Grid([-1.0] * len(shape), [1.0] * len(shape), shape, periodic=periodic)
    f = rotating_drift(grid, 3)
    sysm = StencilSystem.from_drift(UpwindStencil(grid), f, KAPPA)
    M = system_matrix(grid, f, KAPPA)
    T = sysm.transpose()
    np.testing.assert_allclose(T.to_csr().toarray(), M.T.toarray(), atol=1e-12)
    np.testing.assert_allclose(T.transpose().to_csr().toarray(), M.toarray(), atol=1e-12)
    v = np.random.default_rng(4).normal(size=grid.size)
    np.testing.assert_allclose(T.matvec(v), M.T @ v, atol=1e-11)


def test_public_constructor_takes_the_full_table() -> None:
    grid = Grid([0, 0], [1, 1], (6, 5), periodic=[False, True])
    f = rotating_drift(grid, 5)
    st = UpwindStencil(grid)
    full = st.system_values(f, KAPPA)
    sysm = StencilSystem(full, grid.shape, grid.periodic)
    np.testing.assert_allclose(sysm.to_csr().toarray(), system_matrix(grid, f, KAPPA).toarray())
    np.testing.assert_array_equal(sysm.table(), full)
    assert sysm.seam_rows.size == 2 * 6  # two seam faces of 6 nodes on axis 1
    # a coefficient past a bounded edge is rejected, not silently wrapped into another line
    bad = full.copy()
    bad[0, 0] = -1.0  # backward slot of axis 0 at i_0 = 0
    with pytest.raises(ValueError, match="`S`"):
        StencilSystem(bad, grid.shape, grid.periodic)
    with pytest.raises(ValueError, match="`periodic`"):
        StencilSystem(full, grid.shape, (True,))


# ------------------------------------------------------------------------ differences
@pytest.mark.parametrize("shape,periodic", PERIODIC_CASES)
def test_forward_backward_differences_wrap(shape, periodic) -> None:
    grid = Grid([-1.0] * len(shape), [1.0] * len(shape), shape, periodic=periodic)
    V = np.random.default_rng(6).normal(size=grid.shape)
    Dp, Dm = forward_backward_differences(grid, V)
    for k in range(grid.ndim):
        dx = grid.spacing[k]
        fwd = (np.roll(V, -1, axis=k) - V) / dx
        bwd = (V - np.roll(V, 1, axis=k)) / dx
        if not grid.periodic[k]:  # zero where the neighbour is missing
            last = [slice(None)] * grid.ndim
            last[k] = -1
            first = [slice(None)] * grid.ndim
            first[k] = 0
            fwd[tuple(last)] = 0.0
            bwd[tuple(first)] = 0.0
        np.testing.assert_allclose(Dp[k], fwd, atol=1e-12)
        np.testing.assert_allclose(Dm[k], bwd, atol=1e-12)
    # and they are the generator's differences: A V = sum_k f+ D+ V - f- D- V
    f = rotating_drift(grid, 7)
    AV = (upwind_generator(grid, f) @ V.ravel()).reshape(grid.shape)
    ref = sum(np.maximum(f[k], 0) * Dp[k] - np.maximum(-f[k], 0) * Dm[k]
              for k in range(grid.ndim))
    np.testing.assert_allclose(AV, ref, atol=1e-10)


# ---------------------------------------------------------------------- linear solvers
@pytest.mark.parametrize("settings", ITERATIVE, ids=["ilu0-auto", "ilu0-natural", "jacobi"])
@pytest.mark.parametrize("shape,periodic", PERIODIC_CASES + [((30, 24), (False, True))])
def test_iterative_equals_direct(shape, periodic, settings) -> None:
    grid = Grid([-1.0] * len(shape), [1.0] * len(shape), shape, periodic=periodic)
    f = rotating_drift(grid, 8)
    sysm = StencilSystem.from_drift(UpwindStencil(grid), f, 0.2)
    M = system_matrix(grid, f, 0.2).tocsc()
    b = np.random.default_rng(9).uniform(0.0, 2.0, grid.size)
    for S_, M_ in ((sysm, M), (sysm.transpose(), M.T.tocsc())):
        x, info = solve_linear(S_, b, settings=settings)
        assert info.converged, info.message
        assert np.linalg.norm(b - M_ @ x) / np.linalg.norm(b) <= 1e-12 * 1.01
        ref = spla.spsolve(M_, b)
        np.testing.assert_allclose(x, ref, rtol=1e-9, atol=1e-11 * np.abs(ref).max())
        xd, infod = solve_linear(S_, b, settings=LinearSolverSettings(method="direct"))
        np.testing.assert_allclose(xd, ref, rtol=1e-10)


@pytest.mark.parametrize("shape,periodic", [((9, 8), (True, False)), ((9, 8), (False, True)),
                                            ((6, 5, 4), (True, False, True))])
def test_every_reflection_with_seams(shape, periodic, monkeypatch) -> None:
    # the seam list must be mapped into each reflected node order: force each reflection
    grid = Grid([-1.0] * len(shape), [1.0] * len(shape), shape, periodic=periodic)
    f = rotating_drift(grid, 10)
    M = system_matrix(grid, f, 0.3).tocsc()
    b = np.random.default_rng(11).uniform(0.5, 1.0, grid.size)
    ref = spla.spsolve(M, b)
    for flips in itertools.product((False, True), repeat=len(shape)):
        monkeypatch.setattr(stencil, "_choose_reflection", lambda S, o, n, fl=flips: fl)
        sysm = StencilSystem.from_drift(UpwindStencil(grid), f, 0.3)
        x, info = solve_linear(sysm, b, settings=LinearSolverSettings(rtol=1e-12))
        assert sysm._ilu["auto"].flips == flips
        assert info.converged and info.method == "bicgstab+ilu0"
        np.testing.assert_allclose(x, ref, rtol=1e-9)


def test_seam_preconditioner_is_exact_in_1d() -> None:
    # 1-D one-way transport: ILU(0) of the in-range part is exact, so the preconditioned
    # operator is the identity plus the rank-1 seam term and BiCGSTAB needs 1-2 iterations
    grid = Grid([0.0], [1.0], (200,), periodic=True)
    sysm = StencilSystem.from_drift(UpwindStencil(grid), np.full((1, 200), 2.0), 0.1)
    b = np.random.default_rng(15).uniform(0.0, 1.0, 200)
    _, info = solve_linear(sysm, b, settings=LinearSolverSettings(rtol=1e-12))
    _, infoj = solve_linear(sysm, b,
                            settings=LinearSolverSettings(rtol=1e-12, preconditioner="jacobi"))
    assert info.converged and info.iterations <= 2
    # Jacobi on this nearly circulant matrix (diagonal dominance kappa = 0.1 of 400) crawls
    assert infoj.iterations > 10 * info.iterations


# ------------------------------------------------------------------------ the adjoint
@pytest.mark.parametrize("shape,periodic", [((40, 36), (False, True)), ((30, 32), (True, True)),
                                            ((12, 10, 9), (True, False, True))])
def test_adjoint_conserves_mass_on_periodic_grid(shape, periodic) -> None:
    grid = Grid([-1.0] * len(shape), [1.0] * len(shape), shape, periodic=periodic)
    f = rotating_drift(grid, 12)
    f[-1] += 3.0  # a net flow across the seam of the last axis
    kappa = 0.3
    phi = np.random.default_rng(13).uniform(0.0, 1.0, grid.size)
    rho_d = spla.spsolve(system_matrix(grid, f, kappa).T.tocsc(), phi)
    T = StencilSystem.from_drift(UpwindStencil(grid), f, kappa).transpose()
    rho_i, info = solve_linear(T, phi, settings=LinearSolverSettings(rtol=1e-13))
    assert info.converged
    for rho in (rho_d, rho_i):
        assert kappa * rho.sum() == pytest.approx(phi.sum(), rel=1e-10)
        assert rho.min() >= -1e-12  # an M-matrix inverse is nonnegative
    # duality with the primal: phi . V = rho . c
    c = np.random.default_rng(14).uniform(0.0, 1.0, grid.size)
    V = spla.spsolve(system_matrix(grid, f, kappa).tocsc(), c)
    assert phi @ V == pytest.approx(rho_d @ c, rel=1e-10)
