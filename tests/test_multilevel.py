"""Tests of the aggregation multigrid preconditioner and the fused stencil assembly."""

from __future__ import annotations

import tracemalloc

import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg as spla

import densafe.hjb.linsolve as linsolve
import densafe.hjb.multigrid as multigrid
from densafe.grid import Grid
from densafe.hjb.linsolve import LinearSolverSettings, StencilSystem, solve_linear
from densafe.hjb.operator import UpwindStencil

MG = LinearSolverSettings(preconditioner="mg", rtol=1e-10)

CASES = [
    ((40,), (False,)),
    ((13, 11), (False, False)),
    ((12, 9), (True, False)),
    ((7, 13), (False, True)),
    ((9, 8, 7), (False, True, False)),
    ((6, 7, 4, 8), (False, False, False, True)),
]


def rotating_system(
    shape: tuple[int, ...], periodic: tuple[bool, ...], seed: int, kappa: float = 0.5
) -> StencilSystem:
    """``kappa I - A_u`` for a rotation in the first two axes plus a random drift."""
    rng = np.random.default_rng(seed)
    n = len(shape)
    grid = Grid([-1.0] * n, [1.0] * n, shape, periodic=list(periodic))
    x = grid.points()
    f = rng.normal(size=(n,) + shape) * rng.uniform(0.1, 3.0)
    if n >= 2:
        w = rng.uniform(2.0, 20.0) * rng.choice([-1.0, 1.0])
        f[0] += w * x[1]
        f[1] -= w * x[0]
    return StencilSystem.from_drift(UpwindStencil(grid), f, kappa)


def aggregation_matrix(shape: tuple[int, ...], fac: np.ndarray) -> sp.csr_matrix:
    """Brute force ``P``: node ``I`` belongs to aggregate ``I // fac`` (C order)."""
    idx = np.indices(shape).reshape(len(shape), -1)
    cshape = tuple(-(-s // int(f)) for s, f in zip(shape, fac, strict=True))
    parent = np.ravel_multi_index(tuple(idx[k] // fac[k] for k in range(len(shape))), cshape)
    N = idx.shape[1]
    return sp.csr_matrix((np.ones(N), (np.arange(N), parent)), shape=(N, int(np.prod(cshape))))


@pytest.mark.parametrize("shape,periodic", CASES)
def test_coarse_operator_is_the_galerkin_product(shape, periodic) -> None:
    sysm = rotating_system(shape, periodic, 1)
    mg = linsolve.multigrid(sysm, LinearSolverSettings(preconditioner="mg", mg_coarsest=1))
    assert len(mg.levels) >= 2
    for lv in range(len(mg.levels) - 1):
        fine, coarse = mg.levels[lv], mg.levels[lv + 1]
        P = aggregation_matrix(fine.shape, mg.facs[lv])
        ref = (P.T @ fine.to_csr() @ P).toarray()
        np.testing.assert_allclose(coarse.to_csr().toarray(), ref, rtol=1e-13,
                                   atol=1e-13 * np.abs(ref).max())


@pytest.mark.parametrize("shape,periodic", CASES)
def test_coarse_operators_are_m_matrices_with_kappa_row_sums(shape, periodic) -> None:
    kappa = 0.5
    sysm = rotating_system(shape, periodic, 2, kappa)
    mg = linsolve.multigrid(sysm, LinearSolverSettings(preconditioner="mg", mg_coarsest=1))
    size = np.ones(sysm.size)
    for lv in range(1, len(mg.levels)):
        P = aggregation_matrix(mg.levels[lv - 1].shape, mg.facs[lv - 1])
        size = P.T @ size  # fine nodes per coarse node
        A = mg.levels[lv].to_csr().toarray()
        off = A - np.diag(np.diag(A))
        assert off.max() <= 0.0
        # each fine row sums to kappa, so a coarse row sums to kappa * its aggregate size
        np.testing.assert_allclose(A.sum(axis=1), kappa * size, rtol=1e-9)


@pytest.mark.parametrize("cycle", ["V", "W"])
@pytest.mark.parametrize("shape,periodic", CASES)
@pytest.mark.parametrize("seed", [0, 3])
def test_multigrid_solve_equals_direct(shape, periodic, cycle, seed) -> None:
    sysm = rotating_system(shape, periodic, seed)
    b = np.random.default_rng(seed + 10).uniform(0.0, 2.0, sysm.size)
    st = LinearSolverSettings(preconditioner="mg", rtol=1e-10, mg_cycle=cycle, mg_coarsest=20)
    x, info = solve_linear(sysm, b, settings=st)
    A = sysm.to_csr()
    true = np.linalg.norm(b - A @ x) / np.linalg.norm(b)
    assert info.converged and info.method == "bicgstab+mg"
    assert true <= 1e-10
    assert info.residual == pytest.approx(true, rel=1e-3, abs=1e-14)
    ref = spla.spsolve(A.tocsc(), b)
    np.testing.assert_allclose(x, ref, rtol=1e-7, atol=1e-9 * np.abs(ref).max())


@pytest.mark.parametrize("pre,post", [(1, 0), (0, 1), (2, 1)])
def test_smoothing_variants_solve(pre: int, post: int) -> None:
    sysm = rotating_system((17, 15), (False, True), 5)
    b = np.ones(sysm.size)
    st = LinearSolverSettings(preconditioner="mg", rtol=1e-10, mg_presmooth=pre,
                              mg_postsmooth=post, mg_coarsest=10)
    x, info = solve_linear(sysm, b, settings=st)
    assert info.converged
    ref = spla.spsolve(sysm.to_csr().tocsc(), b)
    np.testing.assert_allclose(x, ref, rtol=1e-7)


def test_multigrid_warm_start() -> None:
    sysm = rotating_system((20, 18, 9), (False, False, False), 6)
    b = np.random.default_rng(1).uniform(0.0, 1.0, sysm.size)
    x, info = solve_linear(sysm, b, settings=MG)
    x2, info2 = solve_linear(sysm, b, x0=x, settings=MG)
    assert info2.iterations == 0 and info2.converged
    near = rotating_system((20, 18, 9), (False, False, False), 6, kappa=0.52)
    _, cold = solve_linear(near, b, settings=MG)
    _, warm = solve_linear(near, b, x0=x, settings=MG)
    assert warm.converged and warm.iterations <= cold.iterations


def _advection_2d(n: int) -> tuple[StencilSystem, np.ndarray]:
    """A rotating, advection-dominated 2-D flow (|f| dx / kappa ~ 10 ... 100 cells)."""
    grid = Grid([-1.0, -1.0], [1.0, 1.0], (n, n))
    x = grid.points()
    f = np.stack([4.0 * x[1] + 1.0, -4.0 * x[0] - 0.5 * x[1]])
    sysm = StencilSystem.from_drift(UpwindStencil(grid), f, 0.5)
    return sysm, (1.0 + x[0] ** 2).ravel()


def test_multigrid_iterations_flat_under_refinement() -> None:
    """Three refinements (64x the nodes, 65^2 to 513^2): the W-cycle-preconditioned count
    grows by at most 2x, while ILU(0)-BiCGSTAB's grows by more than 5x on the same systems
    (measured: W-cycle 7, 9, 10, 13; ILU(0) 34, 67, 124, 249)."""
    st = LinearSolverSettings(preconditioner="mg", mg_cycle="W")
    its_mg, its_ilu = [], []
    for n in (65, 129, 257, 513):
        sysm, b = _advection_2d(n)
        _, info = solve_linear(sysm, b, settings=st)
        _, info_i = solve_linear(sysm, b)
        assert info.converged and info_i.converged
        its_mg.append(info.iterations)
        its_ilu.append(info_i.iterations)
    assert max(its_mg) <= 2 * its_mg[0], its_mg
    assert its_ilu[-1] > 5 * its_ilu[0], its_ilu


def test_rejects_bad_multigrid_settings() -> None:
    with pytest.raises(ValueError, match="mg_cycle"):
        LinearSolverSettings(mg_cycle="F")
    with pytest.raises(ValueError, match="mg_presmooth"):
        LinearSolverSettings(mg_presmooth=-1)
    with pytest.raises(TypeError, match="mg_postsmooth"):
        LinearSolverSettings(mg_postsmooth=1.5)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="mg_presmooth \\+ mg_postsmooth"):
        LinearSolverSettings(mg_presmooth=0, mg_postsmooth=0)
    with pytest.raises(ValueError, match="mg_coarsest"):
        LinearSolverSettings(mg_coarsest=0)


# ------------------------------------------------------------------- assembly
@pytest.mark.parametrize("shape,periodic", CASES)
def test_system_values_against_the_formula(shape, periodic) -> None:
    """Each row by hand: forward ``-max(f,0)/dx``, backward ``-max(-f,0)/dx``, diagonal
    ``kappa + sum``, absent slots 0."""
    n = len(shape)
    grid = Grid([0.0] * n, list(2.0 + np.arange(n)), shape, periodic=list(periodic))
    f = np.random.default_rng(4).normal(size=(n,) + shape)
    S = UpwindStencil(grid).system_values(f, 0.7)
    idx = np.indices(shape).reshape(n, -1)
    F = f.reshape(n, -1)
    K = 2 * n + 1
    ref = np.zeros_like(S)
    for k in range(n):
        fw = np.maximum(F[k], 0) / grid.spacing[k]
        bw = np.maximum(-F[k], 0) / grid.spacing[k]
        if not periodic[k]:
            fw = np.where(idx[k] < shape[k] - 1, fw, 0.0)
            bw = np.where(idx[k] > 0, bw, 0.0)
        ref[:, K - 1 - k] = -fw
        ref[:, k] = -bw
        ref[:, n] += fw + bw
    ref[:, n] += 0.7
    np.testing.assert_allclose(S, ref, rtol=1e-14, atol=0)


def test_system_values_allocates_no_table_sized_temporaries() -> None:
    grid = Grid([-1.0] * 3, [1.0] * 3, (40, 30, 20))
    f = np.random.default_rng(0).normal(size=(3,) + grid.shape)
    st = UpwindStencil(grid)
    out = np.empty((grid.size, 7))
    st.system_values(f, 0.5, out=out)  # compile
    tracemalloc.start()
    st.system_values(f, 0.5, out=out)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert peak < 8 * grid.size  # less than one float64 vector of the grid
    np.testing.assert_array_equal(out, st.system_values(f, 0.5))
    with pytest.raises(ValueError, match="`out`"):
        st.system_values(f, 0.5, out=np.empty((grid.size, 6)))


def test_multigrid_hierarchy_is_reused_and_counted() -> None:
    sysm = rotating_system((20, 18, 9), (False, False, False), 7)
    a = linsolve.multigrid(sysm, MG)
    assert linsolve.multigrid(sysm, MG) is a
    nb = sysm.nbytes()
    assert nb["multigrid"] == a.nbytes > 0
    assert multigrid._Multigrid is type(a)
