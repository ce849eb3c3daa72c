import numpy as np
import pytest
from scipy import integrate

from densafe.density import default_bandwidth, epanechnikov, kde_at, kde_on_grid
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


@pytest.mark.parametrize("ndim", [1, 2, 3, 4])
def test_kde_on_grid_matches_brute_force(ndim):
    rng = np.random.default_rng(ndim)
    shape = (9, 7, 6, 5)[:ndim]
    g = Grid(-np.ones(ndim), np.ones(ndim), shape)
    samples = rng.uniform(-1.3, 1.3, (ndim, 300))  # some outside the box
    w = rng.random(300)
    h = g.spacing * rng.uniform(1.0, 2.5, ndim)
    rho = kde_on_grid(g, samples, w, h)
    ref = _brute(g.points().reshape(ndim, -1), samples, w, h).reshape(shape)
    np.testing.assert_allclose(rho, ref, rtol=1e-12, atol=1e-12)
    q = rng.uniform(-1.5, 1.5, (ndim, 50))
    np.testing.assert_allclose(kde_at(q, samples, w, h), _brute(q, samples, w, h),
                               rtol=1e-12, atol=1e-12)


def test_exactly_zero_away_from_samples():
    g = Grid([0, 0], [1, 1], (21, 21))
    rho = kde_on_grid(g, np.array([[0.5], [0.5]]), np.array([1.0]), 0.12)
    X = g.points()
    far = np.any(np.abs(X - 0.5) > 0.12, axis=0)
    assert far.sum() == 21 * 21 - 25
    assert np.all(rho[far] == 0.0)
    assert np.all(rho[~far] > 0.0)


def test_kde_mass():
    rng = np.random.default_rng(0)
    g = Grid([-3, -3], [3, 3], (121, 121))
    s = rng.uniform(-1.5, 1.5, (2, 20000))
    w = np.full(20000, 2.5 / 20000)
    rho = kde_on_grid(g, s, w, 2.2 * g.spacing)
    # the node sum of a kernel is a Riemann sum: its mean over sample offsets is exact
    assert rho.sum() * g.cell_volume == pytest.approx(2.5, rel=2e-3)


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
