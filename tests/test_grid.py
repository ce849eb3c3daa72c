"""Grid geometry and multilinear interpolation."""

from __future__ import annotations

import numpy as np
import pytest

from densafe import Grid


def test_axes_spacing_points():
    g = Grid([-1, 0, 2], [1, 2, 3], (3, 5, 2))
    np.testing.assert_allclose(g.spacing, [1.0, 0.5, 1.0])
    np.testing.assert_allclose(g.axes[1], [0, 0.5, 1, 1.5, 2])
    p = g.points()
    assert p.shape == (3, 3, 5, 2)
    np.testing.assert_allclose(p[:, 2, 1, 0], [1.0, 0.5, 2.0])
    assert g.size == 30 and g.strides == (10, 2, 1)
    assert g.cell_volume == pytest.approx(0.5)


def test_interpolation_reproduces_multilinear_functions():
    rng = np.random.default_rng(0)
    g = Grid([-1, -2, 0], [1, 2, 1], (7, 9, 4))
    p = g.points()
    f = lambda x: 1 + 2 * x[0] - x[1] + 0.5 * x[2] + x[0] * x[1] * x[2]  # noqa: E731
    q = rng.uniform(g.lo[:, None], g.hi[:, None], (3, 500))
    np.testing.assert_allclose(g.interpolate(f(p), q), f(q), atol=1e-12)
    # several fields at once, and an arbitrary batch shape
    vals = np.stack([f(p), 2 * f(p)])
    out = g.interpolate(vals, q.reshape(3, 20, 25))
    assert out.shape == (2, 20, 25)
    np.testing.assert_allclose(out[1], 2 * f(q).reshape(20, 25), atol=1e-12)


def test_interpolation_clamps_and_flags_nan():
    g = Grid([0.0], [1.0], (3,))
    v = np.array([1.0, 2.0, 5.0])
    out = g.interpolate(v, np.array([[-3.0, 0.25, 7.0, np.nan]]))
    np.testing.assert_allclose(out[:3], [1.0, 1.5, 5.0])
    assert np.isnan(out[3])


def test_interpolation_validates_shapes():
    g = Grid([0, 0], [1, 1], (3, 3))
    with pytest.raises(ValueError, match="values"):
        g.interpolate(np.zeros((4, 3)), np.zeros((2, 1)))
    with pytest.raises(ValueError, match="x"):
        g.interpolate(np.zeros((3, 3)), np.zeros((3, 1)))


def test_point_kernel_equals_the_batch_kernel_bit_for_bit():
    from densafe.grid import interp_many, interp_point, interp_point_ws, interp_workspace

    rng = np.random.default_rng(3)
    g = Grid([-1.0, 0.0, -np.pi], [1.0, 2.0, np.pi], (7, 5, 8), periodic=[False, False, True])
    vals = rng.normal(size=(2, g.size))
    pts = rng.uniform([-1.5, -0.5, -10.0], [1.5, 2.5, 10.0], (200, 3)).T.copy()
    pts[:, 0] = [np.nan, 0.0, 0.0]
    pts[:, 1] = [0.2, np.inf, 1.0]
    c = g.kernel_constants()
    inf = np.full(3, np.inf)
    batch = np.empty((2, pts.shape[1]))
    interp_many(vals, pts, *c, batch, -inf, inf, 0)
    one, two = np.empty_like(batch), np.empty_like(batch)
    ws = interp_workspace(3)
    for q in range(pts.shape[1]):
        x = np.ascontiguousarray(pts[:, q])
        interp_point_ws(vals, x, *c, one, q, *ws)
        interp_point(vals, x, *c, two, q)
    np.testing.assert_array_equal(one, batch)
    np.testing.assert_array_equal(two, batch)
    assert np.isnan(batch[:, :2]).all() and np.isfinite(batch[:, 2:]).all()


def test_far_periodic_coordinates_never_read_outside_the_table():
    """On a periodic axis of 7 nodes, ``t - 7 floor(t / 7)`` leaves ``[0, 7)`` for large
    ``t`` (measured: -3.6e16 and +2.5e262): the kernels used to turn that into an index
    outside the table (a garbage input, or a segfault). Such coordinates, 2^52 cells or more
    from lo, now give NaN (and raise under outside="raise"); nearer ones stay in the table's
    range, in every kernel."""
    from densafe import GridPolicy
    from densafe.grid import WRAP_LIMIT, interp_many, interp_point_ws, interp_workspace

    rng = np.random.default_rng(11)
    g = Grid([0.0, 0.0], [7.0, 1.0], (7, 3), periodic=[True, False])
    table = rng.uniform(-1.0, 1.0, (2, 7, 3))
    t = rng.uniform(1, 2, 20000) * 2.0 ** rng.integers(0, 1000, 20000)
    t *= rng.choice([-1.0, 1.0], t.size)
    t[:4] = [3.378105820368009e19, 2.0**52 - 1, 2.0**52, -(2.0**52)]
    x = np.stack([t, rng.uniform(-1.0, 2.0, t.size)])
    far = ~(np.abs(t) < WRAP_LIMIT)  # spacing 1: t is the cell index
    assert 1000 < far.sum() < t.size - 1000
    u = GridPolicy(g, table)(x)
    np.testing.assert_array_equal(np.isnan(u), np.broadcast_to(far, u.shape))
    assert np.all(np.abs(u[:, ~far]) <= 1.0)
    one = np.empty_like(u)
    ws = interp_workspace(2)
    flat = table.reshape(2, -1)
    for q in range(t.size):
        interp_point_ws(flat, np.ascontiguousarray(x[:, q]), *g.kernel_constants(), one, q, *ws)
    np.testing.assert_array_equal(one, u)
    inf = np.full(2, np.inf)
    assert interp_many(flat, x[:, :1], *g.kernel_constants(), np.empty((2, 1)), -inf, inf,
                       2) == 0
    with pytest.raises(ValueError, match="too far out on the periodic axis 0"):
        GridPolicy(g, table, "raise")(x[:, 0])


def test_inlined_interpolation_pieces_equal_interp_many_bit_for_bit():
    # cell_corners + corner_sum (inlined into the compiled rollout and verification
    # kernels) against interp_many, on a grid with a periodic axis, states in and out of
    # the box and across the seam
    import numba

    from densafe.grid import cell_corners, corner_sum, interp_many, off_lattice

    @numba.njit
    def pieces(values, pts, lo, dx, shape, strides, per, out):  # one state at a time
        n = pts.shape[0]
        frac, step = np.empty(n), np.empty(n, np.int64)
        w, off = np.empty(1 << n), np.empty(1 << n, np.int64)
        for q in range(pts.shape[1]):
            bad = False
            for k in range(n):
                if off_lattice(pts[k, q], lo[k], dx[k], per[k]):
                    bad = True
            for c in range(values.shape[0]):
                out[c, q] = np.nan
            if not bad:
                cell_corners(pts, q, n, lo, dx, shape, strides, per, frac, step, w, off)
                for c in range(values.shape[0]):
                    out[c, q] = corner_sum(values, c, w, off, 1 << n)

    g = Grid([-1.0, 0.0, -np.pi], [2.0, 1.0, np.pi], (7, 5, 9), periodic=[False, False, True])
    rng = np.random.default_rng(8)
    values = rng.uniform(-3, 3, (2, g.size))
    pts = np.stack([rng.uniform(-1.5, 2.5, 4000), rng.uniform(-0.2, 1.2, 4000),
                    rng.uniform(-12.0, 12.0, 4000)])
    pts[:, :4] = [[np.nan, 0.0, 2.0, 2.0], [0.5, np.inf, 1.0, 0.0], [0.0, 0.0, np.pi, 1e300]]
    lo, dx, shape, strides, per = g.kernel_constants()
    ref, got = np.empty((2, pts.shape[1])), np.empty((2, pts.shape[1]))
    inf = np.full(3, np.inf)
    assert interp_many(values, pts, lo, dx, shape, strides, per, ref, -inf, inf, 0) == -1
    pieces(values, pts, lo, dx, shape, strides, per, got)
    np.testing.assert_array_equal(got, ref)
    assert np.isnan(ref[:, :2]).all() and np.isnan(ref[:, 3]).all()
    assert np.isfinite(ref[:, 4:]).all()
