"""The compact upwind system (densafe.hjb.compact) against the slot-table system.

The compact tables must describe the same matrix, entry by entry, as
``StencilSystem.from_drift`` (bounded, periodic and mixed grids), choose the same node
reflection and the same ILU(0) pivots, and solve to the same answer as a dense solve
without ever building the slot table.
"""

from __future__ import annotations

import numpy as np
import pytest

from densafe.grid import Grid
from densafe.hjb.compact import TransposedUpwindSystem, UpwindSystem
from densafe.hjb.linsolve import LinearSolverSettings, StencilSystem, solve_linear
from densafe.hjb.operator import UpwindStencil, system_matrix

CASES = [
    ((7,), (False,)),
    ((9,), (True,)),
    ((6, 5), (False, False)),
    ((6, 7), (False, True)),
    ((5, 4, 6), (True, False, True)),
    ((4, 5, 3, 6), (False, False, False, True)),
    ((8, 6, 5, 4), (False, False, False, False)),
]


def _case(shape, periodic, seed):
    rng = np.random.default_rng(seed)
    n = len(shape)
    grid = Grid([-1.0] * n, [1.0 + 0.5 * k for k in range(n)], shape, periodic=list(periodic))
    f = rng.normal(size=(n,) + shape) * rng.uniform(0.1, 3.0, size=(n,) + (1,) * n)
    f[rng.random(f.shape) < 0.1] = 0.0  # some nodes with no coupling on an axis
    return grid, f


@pytest.mark.parametrize("shape, periodic", CASES)
def test_same_matrix_reflection_and_pivots_as_the_slot_table(shape, periodic):
    grid, f = _case(shape, periodic, 0)
    st = UpwindStencil(grid)
    ref = StencilSystem.from_drift(st, f, 0.3)
    ref.setup("ilu0", "auto")
    comp = UpwindSystem(st, f, 0.3)
    assert comp.flips == ref._ilu["auto"].flips
    np.testing.assert_array_equal(comp.dinv, ref._ilu["auto"].dinv)
    np.testing.assert_array_equal(comp.seam_rows, ref.seam_rows)
    np.testing.assert_array_equal(comp.seam_vals, ref.seam_vals)
    assert comp._S is None
    np.testing.assert_array_equal(comp.S, ref.S)  # the slot table, rebuilt on demand
    dense = system_matrix(grid, f, 0.3).toarray()
    x = np.random.default_rng(1).normal(size=grid.size)
    b = np.random.default_rng(2).normal(size=grid.size)
    fresh = UpwindSystem(st, f, 0.3)  # residual and product from the compact tables
    np.testing.assert_allclose(fresh.matvec(x), dense @ x, rtol=1e-13, atol=1e-12)
    np.testing.assert_allclose(fresh.residual(x, b), b - dense @ x, rtol=1e-13, atol=1e-12)
    assert fresh._S is None


@pytest.mark.parametrize("shape, periodic", CASES)
@pytest.mark.parametrize("ordering", ["auto", "natural"])
def test_solves_without_the_slot_table(shape, periodic, ordering):
    grid, f = _case(shape, periodic, 3)
    st = UpwindStencil(grid)
    settings = LinearSolverSettings(rtol=1e-12, ordering=ordering)
    b = np.random.default_rng(4).normal(size=grid.size)
    exact = np.linalg.solve(system_matrix(grid, f, 0.3).toarray(), b)
    x_ref, info_ref = solve_linear(StencilSystem.from_drift(st, f, 0.3), b, settings=settings)
    comp = UpwindSystem(st, f, 0.3, ordering=ordering)
    x, info = solve_linear(comp, b, settings=settings)
    assert info.converged and info.method == "bicgstab+ilu0"
    assert comp._S is None  # the solve never built the (N, 2n+1) table
    assert np.max(np.abs(x - exact)) <= 1e-9 * np.max(np.abs(exact))
    # the same factorization: the same Krylov iterations, give or take rounding
    assert abs(info.iterations - info_ref.iterations) <= 1, (info.iterations,
                                                              info_ref.iterations)
    # a warm start from a perturbed solution converges to the same answer
    x0 = exact + 1e-3 * np.random.default_rng(5).normal(size=grid.size)
    xw, infow = solve_linear(comp, b, x0=x0, settings=settings)
    assert infow.converged and np.max(np.abs(xw - exact)) <= 1e-9 * np.max(np.abs(exact))
    assert np.max(np.abs(x_ref - x)) <= 1e-9 * np.max(np.abs(exact))


@pytest.mark.parametrize("settings", [
    LinearSolverSettings(preconditioner="jacobi", rtol=1e-11),
    LinearSolverSettings(preconditioner="mg", rtol=1e-11),
    LinearSolverSettings(method="direct"),
])
def test_other_solvers_use_the_rebuilt_table(settings):
    grid, f = _case((12, 9, 7), (False, True, False), 6)
    comp = UpwindSystem(UpwindStencil(grid), f, 0.5)
    b = np.random.default_rng(7).normal(size=grid.size)
    exact = np.linalg.solve(system_matrix(grid, f, 0.5).toarray(), b)
    x, info = solve_linear(comp, b, settings=settings)
    assert info.converged
    assert np.max(np.abs(x - exact)) <= 1e-8 * np.max(np.abs(exact))


def test_compact_tables_are_the_written_budget():
    grid, f = _case((20, 18, 16, 14), (False, False, True, False), 8)
    comp = UpwindSystem(UpwindStencil(grid), f, 0.2)
    solve_linear(comp, np.ones(grid.size))
    nb = comp.nbytes()
    assert "S" not in nb
    seam = nb.pop("seam")
    n = grid.ndim
    assert sum(nb.values()) == (8 * n + 32) * grid.size  # H, diag, dinv, t, y
    assert seam <= 64 * 2 * (grid.size // grid.shape[2])  # boundary faces only


def test_refuses_a_bad_drift_or_ordering():
    grid, f = _case((5, 4), (False, False), 9)
    st = UpwindStencil(grid)
    with pytest.raises(ValueError, match="drift"):
        UpwindSystem(st, f[:, :3], 0.2)
    with pytest.raises(ValueError, match="ordering"):
        UpwindSystem(st, f, 0.2, ordering="random")
    bad = f.copy()
    bad[0, 1, 1] = np.nan
    with pytest.raises(ValueError, match="finite"):
        UpwindSystem(st, bad, 0.2)
    with pytest.raises(ValueError, match="kappa"):
        UpwindSystem(st, f, -1.0)


def _dubins(plain: bool):
    from densafe.problem import ControlAffine, QuadraticCost

    speed, wmax = 1.0, 1.5

    def wrap(a):
        return (a + np.pi) % (2 * np.pi) - np.pi

    def ref(x):
        return np.clip(2.0 * wrap(np.arctan2(-x[1], 2.0 - x[0]) - x[2]), -wmax, wmax)[None]

    def drift(x):
        return np.stack([speed * np.cos(x[2]), speed * np.sin(x[2]), np.zeros_like(x[0])])

    def gmat(x):
        z = np.zeros_like(x[0])
        return np.stack([z, z, np.ones_like(x[0])])[:, None]

    if plain:
        def F(x, u):
            return drift(x) + gmat(x)[:, 0] * u[0]

        def C(x, u):
            return (u[0] - ref(x)[0]) ** 2
    else:
        F = ControlAffine(drift, gmat)
        C = QuadraticCost(R=[[1.0]], reference=ref)
    grid = Grid([-3.0, -2.5, -np.pi], [3.0, 2.5, np.pi], (41, 33, 24),
                periodic=[False, False, True])
    danger = (grid.points()[0] ** 2 + (grid.points()[1] + 0.35) ** 2) < 0.25
    return grid, dict(dynamics=F, cost=C, kappa=0.5, u_lo=[-wmax], u_hi=[wmax],
                      sigma=50.0, danger=danger)


@pytest.mark.parametrize("plain", [False, True])
def test_solve_hjb_gives_the_slot_table_answer(plain, monkeypatch):
    """A user-style check on a system the compact path was not built on (a Dubins car with
    a periodic heading, typed callables evaluated in slabs, or plain ones): policy iteration
    on the compact system reaches the fixed point the slot-table system reaches."""
    from densafe.hjb import solve_hjb, solver

    grid, kw = _dubins(plain)
    monkeypatch.setattr(solver, "_SLAB_NODES", 2000)  # several slabs on this small grid
    new = solve_hjb(grid, **kw)
    monkeypatch.setattr(solver._Evaluator, "system",
                        lambda self, drift: StencilSystem.from_drift(self.stencil, drift,
                                                                     self.kappa))
    old = solve_hjb(grid, **kw)
    assert new.converged and old.converged
    assert new.improvement == ("probed-exact" if plain else "typed-exact")
    scale = np.max(np.abs(old.value))
    assert np.max(np.abs(new.value - old.value)) <= 1e-7 * scale
    assert new.iterations == old.iterations
    np.testing.assert_allclose(new.policy, old.policy, atol=1e-6 * 3.0)


def test_slabs_change_nothing(monkeypatch):
    """Typed callables evaluated slab by slab give the whole-grid answer bit for bit."""
    from densafe.hjb import solve_hjb, solver

    grid, kw = _dubins(False)
    monkeypatch.setattr(solver, "_SLAB_NODES", 1500)
    assert len(solver._slabs(grid, True)) > 5
    sliced = solve_hjb(grid, **kw)
    monkeypatch.setattr(solver, "_SLAB_NODES", 10**9)
    assert len(solver._slabs(grid, True)) == 1
    whole = solve_hjb(grid, **kw)
    np.testing.assert_array_equal(sliced.value, whole.value)
    np.testing.assert_array_equal(sliced.policy, whole.policy)


# ------------------------------------------------------------ the transposed system
@pytest.mark.parametrize("shape, periodic", CASES)
def test_transposed_is_the_transpose_and_its_ilu_the_transposed_tables(shape, periodic):
    """``UpwindSystem.transposed()``: the matrix ``M^T`` entry by entry (against the dense
    transpose and the slot table's ``transpose()``), and in the natural order the same
    ILU(0) sweeps as the transposed slot table's own factors (the pivots are symmetric)."""
    grid, f = _case(shape, periodic, 9)
    st = UpwindStencil(grid)
    T = UpwindSystem(st, f, 0.3, ordering="natural").transposed()
    dense = system_matrix(grid, f, 0.3).toarray().T
    rng = np.random.default_rng(10)
    x, b = rng.normal(size=grid.size), rng.normal(size=grid.size)
    scale = np.max(np.abs(dense)) * np.max(np.abs(x))
    assert np.max(np.abs(T.matvec(x) - dense @ x)) <= 1e-14 * scale
    assert np.max(np.abs(T.residual(x, b) - (b - dense @ x))) <= 1e-14 * scale
    assert T._S is None and T.base._S is None
    ref = StencilSystem.from_drift(st, f, 0.3).transpose()
    mine, theirs = T.split_ilu("natural"), ref.split_ilu("natural")
    np.testing.assert_allclose(T.dinv, ref._ilu["natural"].dinv, rtol=1e-14)  # summation order
    for name in ("lower", "upper", "upper_times", "apply"):
        a = getattr(mine, name)(x, np.empty_like(x))
        c = getattr(theirs, name)(x, np.empty_like(x))
        assert np.max(np.abs(a - c)) <= 1e-12 * max(np.max(np.abs(c)), 1.0), name
    assert mine.true_norm2(x) == pytest.approx(theirs.true_norm2(x), rel=1e-12)
    # the slot table and the diagonal, made on demand, are the transpose's
    np.testing.assert_array_equal(T.diagonal, ref.diagonal)
    np.testing.assert_array_equal(T.S, ref.S)
    assert T.base._S is None  # M's table is not kept for it


@pytest.mark.parametrize("shape, periodic", CASES)
@pytest.mark.parametrize("ordering", ["auto", "natural"])
def test_transposed_solves_without_a_slot_table(shape, periodic, ordering):
    grid, f = _case(shape, periodic, 11)
    st = UpwindStencil(grid)
    settings = LinearSolverSettings(rtol=1e-12, ordering=ordering)
    b = np.random.default_rng(12).normal(size=grid.size)
    exact = np.linalg.solve(system_matrix(grid, f, 0.3).toarray().T, b)
    T = UpwindSystem(st, f, 0.3, ordering=ordering).transposed()
    x, info = solve_linear(T, b, settings=settings)
    assert info.converged and info.method == "bicgstab+ilu0"
    assert T._S is None
    assert np.max(np.abs(x - exact)) <= 1e-9 * np.max(np.abs(exact))
    x0 = exact + 1e-3 * np.random.default_rng(13).normal(size=grid.size)
    xw, infow = solve_linear(T, b, x0=x0, settings=settings)
    assert infow.converged and np.max(np.abs(xw - exact)) <= 1e-9 * np.max(np.abs(exact))
    # another solver builds the transposed table and agrees
    xj, infoj = solve_linear(T, b, settings=LinearSolverSettings(preconditioner="jacobi",
                                                                 rtol=1e-12, maxiter=20000))
    assert infoj.converged and np.max(np.abs(xj - exact)) <= 1e-9 * np.max(np.abs(exact))


def test_transposed_holds_no_more_than_the_compact_tables():
    grid, f = _case((20, 18, 16, 14), (False, False, True, False), 8)
    T = UpwindSystem(UpwindStencil(grid), f, 0.2).transposed()
    solve_linear(T, np.ones(grid.size))
    nb = T.nbytes()
    assert "S" not in nb
    seam = nb.pop("seam")
    assert sum(nb.values()) == (8 * grid.ndim + 32) * grid.size  # shared H, diag, dinv; t, y
    assert seam <= 2 * 64 * 2 * (grid.size // grid.shape[2])
    with pytest.raises(ValueError, match="base"):
        TransposedUpwindSystem(StencilSystem.from_drift(UpwindStencil(grid), f, 0.2))
