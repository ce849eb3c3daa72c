"""Tests of the stencil linear solvers (densafe.hjb.linsolve) on random upwind M-matrices."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import scipy.sparse.linalg as spla

import densafe.hjb.stencil as stencil
from densafe.grid import Grid
from densafe.hjb.linsolve import (
    LinearSolverError,
    LinearSolverSettings,
    StencilSystem,
    solve_linear,
)
from densafe.hjb.operator import UpwindStencil

SHAPES = [(40,), (13, 11), (7, 9, 6), (5, 6, 4, 5)]
CONFIGS = [
    ("bicgstab", "ilu0", "auto"),
    ("bicgstab", "ilu0", "natural"),
    ("bicgstab", "jacobi", "auto"),
    ("direct", "ilu0", "auto"),
]


def random_system(shape: tuple[int, ...], seed: int, kappa: float = 0.5) -> StencilSystem:
    """``kappa I - A_u`` for a random drift: a rotation in the first two axes plus noise."""
    rng = np.random.default_rng(seed)
    n = len(shape)
    grid = Grid([-1.0] * n, [1.0] * n, shape)
    x = grid.points()
    f = rng.normal(size=(n,) + shape) * rng.uniform(0.1, 3.0)
    if n >= 2:
        w = rng.uniform(2.0, 20.0) * rng.choice([-1.0, 1.0])
        f[0] += w * x[1]
        f[1] -= w * x[0]
    st = UpwindStencil(grid)
    S = -st.slot_values(f)
    S[:, n] += kappa
    return StencilSystem(S, shape)


@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("method,pre,ordering", CONFIGS)
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_true_residual_and_spsolve(
    shape: tuple[int, ...], method: str, pre: str, ordering: str, seed: int
) -> None:
    sysm = random_system(shape, seed)
    b = np.random.default_rng(seed + 100).uniform(0.0, 2.0, sysm.size)
    st = LinearSolverSettings(method=method, preconditioner=pre, ordering=ordering, rtol=1e-10)
    x, info = solve_linear(sysm, b, settings=st)
    true = np.linalg.norm(b - sysm.to_csr() @ x) / np.linalg.norm(b)
    assert info.converged
    assert info.residual == pytest.approx(true, rel=1e-3, abs=1e-13)
    assert true <= 1e-10
    ref = spla.spsolve(sysm.to_csr().tocsc(), b)
    np.testing.assert_allclose(x, ref, rtol=1e-7, atol=1e-9 * np.abs(ref).max())


@pytest.mark.parametrize("shape", SHAPES)
def test_transpose_system(shape: tuple[int, ...]) -> None:
    sysm = random_system(shape, 7).transpose()
    b = np.random.default_rng(3).uniform(0.5, 1.0, sysm.size)
    x, info = solve_linear(sysm, b)
    assert info.converged and info.residual <= 1e-8
    assert np.linalg.norm(b - sysm.to_csr() @ x) / np.linalg.norm(b) <= 1e-8


@pytest.mark.parametrize("pre", ["ilu0", "jacobi"])
@pytest.mark.parametrize("shape", SHAPES)
def test_warm_start_from_solution(shape: tuple[int, ...], pre: str) -> None:
    sysm = random_system(shape, 4)
    b = np.random.default_rng(5).uniform(0.0, 1.0, sysm.size)
    st = LinearSolverSettings(preconditioner=pre)
    x, info = solve_linear(sysm, b, settings=st)
    assert info.converged
    x2, info2 = solve_linear(sysm, b, x0=x, settings=st)
    assert info2.iterations == 0 and info2.converged
    np.testing.assert_array_equal(x2, x)


@pytest.mark.parametrize("pre", ["ilu0", "jacobi"])
def test_warm_start_nearby_policy(pre: str) -> None:
    a, b_ = random_system((9, 8, 7), 8), random_system((9, 8, 7), 8, kappa=0.52)
    b = np.ones(a.size)
    st = LinearSolverSettings(preconditioner=pre)
    x, info = solve_linear(a, b, settings=st)
    xw, infow = solve_linear(b_, b, x0=x, settings=st)
    _, infoc = solve_linear(b_, b, settings=st)
    assert infow.converged and infow.iterations <= infoc.iterations


@pytest.mark.parametrize("method,pre,ordering", CONFIGS)
def test_zero_rhs(method: str, pre: str, ordering: str) -> None:
    sysm = random_system((6, 5, 4), 9)
    st = LinearSolverSettings(method=method, preconditioner=pre, ordering=ordering)
    x, info = solve_linear(sysm, np.zeros(sysm.size), settings=st)
    assert info.converged and info.residual == 0.0
    np.testing.assert_array_equal(x, 0.0)


@pytest.mark.parametrize("pre", ["ilu0", "jacobi"])
def test_reports_non_convergence(pre: str) -> None:
    sysm = random_system((12, 11, 10), 10, kappa=0.05)
    b = np.random.default_rng(1).uniform(0.0, 1.0, sysm.size)
    st = LinearSolverSettings(preconditioner=pre, maxiter=2, rtol=1e-12)
    x, info = solve_linear(sysm, b, settings=st)
    true = np.linalg.norm(b - sysm.to_csr() @ x) / np.linalg.norm(b)
    assert not info.converged
    assert info.iterations <= 2
    assert info.residual == pytest.approx(true, rel=1e-6)
    assert info.residual > 1e-12
    assert "NOT converged" in info.message and "maxiter = 2" in info.message


def _reflected(sysm: StencilSystem, flips: tuple[bool, ...]) -> tuple[StencilSystem, np.ndarray]:
    """The same matrix with its nodes in the reflected order: its natural order is the
    original's reflected order."""
    perm, cols = stencil._reflection_maps(sysm.shape, flips)
    return StencilSystem(sysm.S[perm][:, cols], sysm.shape), perm


def _natural_fill_score(sysm: StencilSystem) -> float:
    n = sysm.nd
    W = stencil._fill_weights(sysm.S, sysm.offsets, 1)
    return float(W[:n, n + 1 :].sum())


def segway_like(shape: tuple[int, ...]) -> StencilSystem:
    """A 4-D closed loop shaped like the Segway's (two coupled oscillators)."""
    grid = Grid([-1.0] * 4, [1.0] * 4, shape)
    x = grid.points()
    f = np.stack([2 * x[1], 3 * x[2] - x[1], 2 * x[3], -5 * x[2] - 2 * x[3] + x[0]])
    return StencilSystem.from_drift(UpwindStencil(grid), f, 0.2)


def test_auto_ordering_against_every_reflection() -> None:
    # brute force over all 16 reflections of a Segway-like 4-D flow: the reflection matters
    # here (measured 15 to 29 iterations) and "auto" must land at the best
    sysm = segway_like((14, 12, 11, 10))
    b = np.ones(sysm.size)
    its = {}
    for flips in itertools.product((False, True), repeat=4):
        rs, perm = _reflected(sysm, flips)
        _, info = solve_linear(rs, b[perm], settings=LinearSolverSettings(ordering="natural"))
        assert info.converged
        its[flips] = info.iterations
    _, auto = solve_linear(sysm, b, settings=LinearSolverSettings(ordering="auto"))
    assert auto.converged
    assert its[sysm._ilu["auto"].flips] == auto.iterations  # same factorization
    assert auto.iterations <= min(its.values()) + 1
    assert auto.iterations <= 0.7 * its[(False,) * 4]  # a real reduction over natural


def test_auto_ordering_makes_ilu_exact_for_one_way_flow() -> None:
    # drift (-, +): in natural order L and U both couple; reflecting axis 1 puts every
    # coupling in L, so ILU(0) is exact and one iteration suffices
    grid = Grid([-1.0, -1.0], [1.0, 1.0], (80, 80))
    x = grid.points()
    f = np.stack([-2 + 0.8 * np.sin(3 * x[1]), 3 + 0.8 * np.cos(2 * x[0])])
    sysm = StencilSystem.from_drift(UpwindStencil(grid), f, 0.2)
    b = np.ones(sysm.size)
    _, auto = solve_linear(sysm, b, settings=LinearSolverSettings(ordering="auto"))
    _, nat = solve_linear(sysm, b, settings=LinearSolverSettings(ordering="natural"))
    assert auto.converged and nat.converged
    assert auto.iterations <= 2 and nat.iterations >= 10


@pytest.mark.parametrize("shape,seed", [((16, 15, 14), 3), ((10, 9, 8, 7), 5), ((60, 60), 11)])
def test_auto_ordering_minimizes_the_fill_estimate(shape: tuple[int, ...], seed: int) -> None:
    # brute force: score the natural order of every reflected system (all 2^n, including
    # the full reversal, which is NOT equivalent); auto's choice must be the minimum
    sysm = random_system(shape, seed, kappa=0.2)
    sysm.setup("ilu0", "auto")
    chosen = sysm._ilu["auto"].flips
    scores = {fl: _natural_fill_score(_reflected(sysm, fl)[0])
              for fl in itertools.product((False, True), repeat=len(shape))}
    assert scores[chosen] <= min(scores.values()) * (1 + 1e-9)


def test_rejects_bad_settings() -> None:
    with pytest.raises(ValueError):
        LinearSolverSettings(ordering="rcm")
    with pytest.raises(ValueError):
        LinearSolverSettings(preconditioner="amg")
    sysm = random_system((4, 4), 0)
    with pytest.raises(ValueError):
        solve_linear(sysm, np.ones(3))


def test_rejects_unknown_names_everywhere() -> None:
    sysm = random_system((4, 4), 0)
    with pytest.raises(ValueError, match="preconditioner"):
        sysm.setup("foo")
    with pytest.raises(ValueError, match="ordering"):
        sysm.setup("ilu0", "rcm")
    with pytest.raises(ValueError, match="ordering"):
        sysm.setup("jacobi", "rcm")
    with pytest.raises(ValueError, match="method"):
        LinearSolverSettings(method="gmres")
    with pytest.raises(ValueError, match="divtol"):
        LinearSolverSettings(divtol=1.0)
    with pytest.raises(ValueError, match="rtol"):
        solve_linear(sysm, np.ones(sysm.size), rtol=0.0)
    with pytest.raises(ValueError, match="`b`"):
        solve_linear(sysm, np.full(sysm.size, np.nan))
    with pytest.raises(TypeError, match="settings"):
        solve_linear(sysm, np.ones(sysm.size), settings="jacobi")  # type: ignore[arg-type]


def badly_scaled(seed: int = 0) -> StencilSystem:
    """An advection M-matrix with 20 diagonal entries replaced by +-1e-10: Jacobi scales
    those rows by 1e10 and the old solver's residual grew to 1e152 without raising."""
    rng = np.random.default_rng(seed)
    grid = Grid([-1.0, -1.0], [1.0, 1.0], (30, 30))
    x = grid.points()
    f = rng.normal(size=(2, 30, 30))
    f[0] += 10 * x[1]
    f[1] -= 10 * x[0]
    S = UpwindStencil(grid).system_values(f, 0.5)
    idx = rng.choice(S.shape[0], 20, replace=False)
    S[idx, 2] = 1e-10 * rng.choice([-1.0, 1.0], 20)
    return StencilSystem(S, grid.shape)


def test_diverging_solve_raises_and_names_the_solver() -> None:
    sysm = badly_scaled()
    b = np.ones(sysm.size)
    st = LinearSolverSettings(preconditioner="jacobi")
    with pytest.raises(LinearSolverError, match="bicgstab\\+jacobi") as exc:
        solve_linear(sysm, b, settings=st)
    err = exc.value
    assert isinstance(err, RuntimeError)
    assert err.method == "bicgstab+jacobi"
    assert 1 <= err.iteration < st.maxiter  # caught early, not after maxiter
    assert err.residual > st.divtol
    # the ILU(0) path on the same matrix: its pivots break down, it falls back to Jacobi,
    # and the error says so
    with pytest.raises(LinearSolverError, match="ilu0 breakdown"):
        solve_linear(sysm, b)
    # the same matrix is solved fine by the direct method: the fault is the Krylov solve's
    x, info = solve_linear(sysm, b, settings=LinearSolverSettings(method="direct"))
    assert info.converged


def test_overflow_raises() -> None:
    sysm = random_system((12, 11), 1)
    S = sysm.S.copy()
    S[5, sysm.nd] = 1e-200  # Jacobi scales by 1e200: the inner products overflow
    with pytest.raises(LinearSolverError, match="non-finite"):
        solve_linear(StencilSystem(S, sysm.shape), np.ones(sysm.size),
                     settings=LinearSolverSettings(preconditioner="jacobi"))


def test_ilu_breakdown_falls_back_to_jacobi_and_says_so() -> None:
    # a symmetric tridiagonal, diagonal 1, off-diagonals -0.6: not diagonally dominant,
    # ILU(0) = LU meets a negative pivot at row 5; the matrix is nonsingular
    n = 12
    S = np.zeros((n, 3))
    S[:, 1] = 1.0
    S[1:, 0] = -0.6
    S[:-1, 2] = -0.6
    sysm = StencilSystem(S, (n,))
    sysm.setup("ilu0", "natural")
    assert sysm._ilu["natural"].broke_down
    b = np.linspace(1.0, 2.0, n)
    x, info = solve_linear(sysm, b, settings=LinearSolverSettings(ordering="natural",
                                                                  rtol=1e-12))
    assert info.method == "bicgstab+jacobi (ilu0 breakdown)"
    assert info.converged
    np.testing.assert_allclose(sysm.to_csr() @ x, b, atol=1e-10)
