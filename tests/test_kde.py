import numpy as np
import pytest
from scipy import integrate

from densafe.density import default_bandwidth, epanechnikov, kde_at, kde_on_grid, kde_scatter
from densafe.grid import Grid


@pytest.mark.parametrize("h", [0.1, 1.0, 3.7])
def test_kernel_integrates_to_one_and_has_compact_support(h):
    val, _ = integrate.quad(lambda s: float(epanechnikov(s, h)), -h, h)
    assert val == pytest.approx(1.0, abs=1e-12)
    s = np.array([-h * 1.0001, h * 1.0001, 5 * h, h])
    assert np.all(epanechnikov(s, h) == 0.0)
    assert epanechnikov(0.0, h) == pytest.approx(0.75 / h)


def _brute(points, samples, weights, h):
    k = np.ones((points.shape[1], samples.shape[1]))
    for d in range(points.shape[0]):
        k *= epanechnikov(points[d][:, None] - samples[d][None, :], h[d])
    return k @ weights


def _lattice_norm(g, samples, h):
    """Brute force: prod_k 1 / (dx_k sum_{i in Z} K(lo_k + i dx_k - x_k)), over a long
    stretch of the unbounded lattice."""
    f = np.ones(samples.shape[1])
    for k in range(g.ndim):
        i = np.arange(-200, 200 + g.shape[k])
        nodes = g.lo[k] + i * g.spacing[k]
        f /= g.spacing[k] * epanechnikov(nodes[:, None] - samples[k][None], h[k]).sum(axis=0)
    return f


@pytest.mark.parametrize("ndim", [1, 2, 3, 4])
def test_kde_on_grid_matches_brute_force(ndim):
    rng = np.random.default_rng(ndim)
    shape = (9, 7, 6, 5)[:ndim]
    g = Grid(-np.ones(ndim), np.ones(ndim), shape)
    samples = rng.uniform(-1.3, 1.3, (ndim, 300))  # some outside the box
    w = rng.random(300)
    h = g.spacing * rng.uniform(1.0, 2.5, ndim)
    nodes = g.points().reshape(ndim, -1)
    plain = kde_on_grid(g, samples, w, h, normalize=False)
    ref = _brute(nodes, samples, w, h).reshape(shape)
    np.testing.assert_allclose(plain, ref, rtol=1e-12, atol=1e-12)
    # the default: each sample's kernel normalized on the lattice, nothing else changed
    rho = kde_on_grid(g, samples, w, h)
    ref_n = _brute(nodes, samples, w * _lattice_norm(g, samples, h), h).reshape(shape)
    np.testing.assert_allclose(rho, ref_n, rtol=1e-12, atol=1e-12)
    q = rng.uniform(-1.5, 1.5, (ndim, 50))
    np.testing.assert_allclose(kde_at(q, samples, w, h), _brute(q, samples, w, h),
                               rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(kde_at(nodes, samples, w, h, grid=g).reshape(shape), rho,
                               rtol=1e-12, atol=1e-12)


def test_exactly_zero_away_from_samples():
    g = Grid([0, 0], [1, 1], (21, 21))
    rho = kde_on_grid(g, np.array([[0.5], [0.5]]), np.array([1.0]), 0.12)
    X = g.points()
    far = np.any(np.abs(X - 0.5) > 0.12, axis=0)
    assert far.sum() == 21 * 21 - 25
    assert np.all(rho[far] == 0.0)
    assert np.all(rho[~far] > 0.0)


def test_kde_mass_is_exact_with_the_outflow_counted():
    rng = np.random.default_rng(0)
    g = Grid([-3, -3], [3, 3], (121, 121))
    s = rng.uniform(-3.3, 3.3, (2, 20000))  # some kernels cut at the edge, some outside
    w = np.full(20000, 2.5 / 20000)
    h = 2.2 * g.spacing
    rho = np.zeros(g.shape)
    outflow = kde_scatter(g, s, w, h, out=rho)
    assert rho.sum() * g.cell_volume + outflow == pytest.approx(2.5, rel=1e-12)
    # the outflow is the kernel mass past the edge: brute force per sample and axis
    inside = np.ones(20000)
    for k in range(2):
        lat = g.lo[k] + np.arange(-50, 171) * g.spacing[k]
        Kk = epanechnikov(lat[:, None] - s[k][None], h[k])
        on = (lat >= g.lo[k] - 1e-12) & (lat <= g.hi[k] + 1e-12)
        inside *= Kk[on].sum(axis=0) / Kk.sum(axis=0)
    assert outflow == pytest.approx(np.sum(w * (1 - inside)), rel=1e-10)
    # without normalization the node sum of a kernel is only a Riemann sum
    plain = kde_on_grid(g, s, w, h, normalize=False)
    assert abs(plain.sum() * g.cell_volume + outflow - 2.5) > 1e-9


def test_periodic_kde_wraps_across_the_seam():
    g = Grid([0.0, -1.0], [2.0, 1.0], (20, 21), periodic=[True, False])
    gb = Grid([-4.0, -1.0], [6.0, 1.0], (101, 21))  # bounded, its nodes contain g's
    h = np.array([0.25, 0.2])
    rng = np.random.default_rng(3)
    s = np.stack([rng.uniform(-1, 3, 500), rng.uniform(-0.7, 0.7, 500)])  # some unwrapped
    w = rng.random(500)
    rho = np.zeros(g.shape)
    assert kde_scatter(g, s, w, h, out=rho) < 1e-12 * w.sum()  # nothing leaves the circle
    assert rho.sum() * g.cell_volume == pytest.approx(w.sum(), rel=1e-12)
    # far from the seam of both, it is the bounded result of the wrapped samples
    sw = g.wrap(s)
    rb = kde_on_grid(gb, sw, w, h)
    i0 = 40  # gb node x = 0 is g node 0
    np.testing.assert_allclose(rho[5:15], rb[i0 + 5:i0 + 15], rtol=1e-12, atol=1e-12)
    # and near the seam it is the bounded result of the samples and their images
    images = np.concatenate([sw, sw + [[2.0], [0.0]], sw - [[2.0], [0.0]]], axis=1)
    rb3 = kde_on_grid(gb, images, np.tile(w, 3), h)
    np.testing.assert_allclose(rho, rb3[i0:i0 + 20], rtol=1e-12, atol=1e-12)
    # a sample on the seam deposits symmetrically on both sides of it
    one = np.zeros(g.shape)
    kde_scatter(g, np.array([[2.0], [0.0]]), np.array([1.0]), h, out=one)
    np.testing.assert_allclose(one[1], one[-1], rtol=1e-14)
    np.testing.assert_allclose(one[2], one[-2], rtol=1e-14)
    assert one[0, 10] > one[1, 10] > 0 and np.all(one[4:-3] == 0)
    # kde_at with the grid wraps too and agrees with kde_on_grid at the nodes
    nodes = g.points().reshape(2, -1)
    np.testing.assert_allclose(kde_at(nodes, s, w, h, grid=g).reshape(g.shape), rho,
                               rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(kde_at(nodes + [[4.0], [0.0]], s, w, h, grid=g),
                               rho.ravel(), rtol=1e-12, atol=1e-12)  # two periods over
    with pytest.raises(ValueError, match="half the period"):
        kde_on_grid(g, s, w, [1.0, 0.2])


def test_bandwidth_validation():
    g = Grid([0, 0], [1, 1], (11, 11))
    s = np.zeros((2, 3))
    for bad in (0.0, -1.0, [0.2, 0.0], np.nan):
        with pytest.raises(ValueError, match="bandwidth"):
            kde_on_grid(g, s, None, bad)
    with pytest.raises(ValueError, match="axis 1"):
        kde_on_grid(g, s, None, [0.2, 0.05])
    with pytest.raises(ValueError, match="bandwidth"):
        epanechnikov(1.0, 0.0)
    with pytest.raises(ValueError, match="samples"):
        kde_on_grid(g, np.array([[0.0, np.nan], [0, 0]]), None, 0.2)


def test_default_bandwidth_rule():
    g = Grid([0, 0], [1, 1], (101, 51))
    rng = np.random.default_rng(0)
    many = rng.random((2, 10**5))
    np.testing.assert_allclose(default_bandwidth(g, many), 1.5 * g.spacing)
    few = rng.random((2, 10))
    h = default_bandwidth(g, few)
    assert np.all(h >= 1.5 * g.spacing) and np.all(h > 0.2)
