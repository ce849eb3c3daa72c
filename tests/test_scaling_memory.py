"""Memory of policy iteration is O(n) with a small stated constant (issue 10).

tracemalloc sees every numpy allocation, so these are byte counts, not timings: the fused
improvement allocates its result and nothing that grows with the grid; solve_hjb's own
arrays (beyond the linear solver's) stay within the budget written in
:mod:`densafe.hjb.solver`.
"""

from __future__ import annotations

import gc
import tracemalloc

import numpy as np
import pytest

from densafe.grid import Grid
from densafe.hjb import solve_hjb
from densafe.hjb.improve import AffineQuadraticModel, CompactModel, GridWalk, improve_compact
from densafe.hjb.operator import forward_backward_differences
from densafe.hjb.solver import _Evaluator
from densafe.scenario import load_scenario

SHAPES = [(25, 8, 9, 6), (49, 14, 18, 12)]  # 10 800 and 148 176 nodes
SLACK = 64 * 1024  # bytes that do not grow with the grid (scratch, small tables)


@pytest.fixture(scope="module")
def segway():
    sc = load_scenario("segway")
    return sc, sc.problem()


def _grid(sc, shape):
    return Grid(sc.grid_lo, sc.grid_hi, shape, periodic=list(sc.periodic))


def _peak(fn):
    """(result, peak bytes above the start) of ``fn()`` under tracemalloc."""
    gc.collect()
    tracemalloc.start()
    try:
        start = tracemalloc.get_traced_memory()[0]
        out = fn()
        peak = tracemalloc.get_traced_memory()[1] - start
    finally:
        tracemalloc.stop()
    return out, peak


@pytest.mark.parametrize("shape", SHAPES)
def test_fused_improvement_allocates_only_its_result(segway, shape):
    sc, pr = segway
    grid = _grid(sc, shape)
    x = grid.points()
    model = AffineQuadraticModel.from_typed(x, pr.dynamics, pr.cost, pr.u_lo, pr.u_hi)
    compact = CompactModel.of(model)
    walk = GridWalk.of(grid)
    V = np.random.default_rng(1).standard_normal(grid.shape) * 10.0
    improve_compact(compact, V, walk, pr.u_lo, pr.u_hi)  # compile outside the count
    u, peak = _peak(lambda: improve_compact(compact, V, walk, pr.u_lo, pr.u_hi))
    assert peak <= u.nbytes + SLACK, (peak / grid.size, "B/node")
    # the same minimizer as the unfused step on explicit differences, bit for bit
    Dp, Dm = forward_backward_differences(grid, V)
    from densafe.hjb.improve import improve_model

    np.testing.assert_array_equal(u, improve_model(model, Dp, Dm, pr.u_lo, pr.u_hi))


@pytest.mark.parametrize("shape", SHAPES)
def test_segway_model_is_stored_along_the_axes_it_varies_on(segway, shape):
    sc, pr = segway
    grid = _grid(sc, shape)
    model = AffineQuadraticModel.from_typed(grid.points(), pr.dynamics, pr.cost, pr.u_lo,
                                            pr.u_hi)
    c = CompactModel.of(model)
    n0, n1, n2, n3 = shape
    assert c.R.data.shape == (1, 1)  # a typed R: one number
    assert c.G.data.shape == (4, n2)  # g(x) of eq. (24) depends on theta alone
    assert c.a.data.shape == (4, n1 * n2 * n3)  # f(x) does not depend on s
    assert c.g.data.shape == (1, grid.size)  # the reference u0(x) varies everywhere
    # lossless: the kept slices are the model's own values
    G_theta = model.G.reshape((4,) + shape)[:, 0, 0, :, 0]
    np.testing.assert_array_equal(c.G.data, G_theta)
    np.testing.assert_array_equal(c.g.data, model.g)
    N = grid.size
    assert c.nbytes <= 8 * N + 8 * 4 * n1 * n2 * n3 + 1024


# the written budget (densafe.hjb.solver and densafe.hjb.compact), Segway: n = 4, m = 1
N_AXES, M_INPUTS = 4, 1
PI_BUDGET = 24 + 16 * M_INPUTS  # pen, rhs, V, u, the compact model's full fields
SYSTEM_BUDGET = 8 * N_AXES + 32  # H, diag, dinv, two sweep vectors
KRYLOV_BUDGET = 7 * 8  # x, r, rhat, p, v, t and the transformed right-hand side
TRANSIENT = 16  # reflected copies of b and x0 while the solve starts


def test_solve_hjb_peak_memory_is_the_written_budget(segway):
    """The whole cold solve (nested iteration, set-up, every policy iteration) peaks at
    the linear solve, within the budget written down per array; on a grid big enough for
    several slabs of the callables it is O(n) with that constant."""
    sc, pr = segway
    kw = dict(dynamics=pr.dynamics, cost=pr.cost, kappa=pr.kappa, u_lo=pr.u_lo, u_hi=pr.u_hi)
    small = _grid(sc, (9, 5, 6, 5))
    solve_hjb(small, sigma=1e4, danger=pr.danger_mask(small), **kw)  # compile
    lin_budget = SYSTEM_BUDGET + KRYLOV_BUDGET + TRANSIENT
    total_budget = PI_BUDGET + lin_budget
    for shape in SHAPES:
        grid = _grid(sc, shape)
        danger = pr.danger_mask(grid)
        sol, peak = _peak(lambda g=grid, d=danger: solve_hjb(g, sigma=1e4, danger=d, **kw))
        assert sol.converged, sol.message
        # the linear solver alone on the final policy: its tables, Krylov vectors, result
        x = grid.points()
        drift = pr.dynamics(x, sol.policy)
        rhs = pr.cost(x, sol.policy) + 1e4 * danger
        del x
        ev = _Evaluator(grid, pr.kappa, _settings_linear())
        _, lin = _peak(lambda ev=ev, f=drift, b=rhs: ev.solve(f, b, None))
        assert lin <= lin_budget * grid.size + SLACK, (lin / grid.size, "B/node")
        if grid.size > 4 * (1 << 14):  # several slabs (densafe.hjb.solver._SLAB_NODES)
            assert peak <= total_budget * grid.size + 4 * SLACK, (peak / grid.size, "B/node")
        print(f"{shape}: solve_hjb peak {peak / grid.size:.0f} B/node, linear solver "
              f"{lin / grid.size:.0f} (budgets {total_budget}, {lin_budget})")


def _settings_linear():
    from densafe.hjb import HJBSettings

    return HJBSettings().linear
