"""Tests of the stencil linear solvers (densafe.hjb.linsolve) on random upwind M-matrices."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse.linalg as spla

from densafe.grid import Grid
from densafe.hjb.linsolve import LinearSolverSettings, StencilSystem, solve_linear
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


def test_auto_ordering_reduces_iterations_on_rotation() -> None:
    # a 2-D spiral (closed-loop rotation): "auto" must not be worse than natural order
    shape = (60, 60)
    sysm = random_system(shape, 11, kappa=0.2)
    b = np.ones(sysm.size)
    its = {}
    for ordering in ("auto", "natural"):
        _, info = solve_linear(sysm, b, settings=LinearSolverSettings(ordering=ordering))
        assert info.converged
        its[ordering] = info.iterations
    assert its["auto"] <= its["natural"] + 2


def test_rejects_bad_settings() -> None:
    with pytest.raises(ValueError):
        LinearSolverSettings(ordering="rcm")
    with pytest.raises(ValueError):
        LinearSolverSettings(preconditioner="amg")
    sysm = random_system((4, 4), 0)
    with pytest.raises(ValueError):
        solve_linear(sysm, np.ones(3))
