import numpy as np
import pytest
from scipy import stats

from densafe.grid import Grid
from densafe.supply import Gaussian, Mixture, SampleSupply, TruncatedGaussian


def test_truncated_gaussian_total_diagonal_exact():
    mu = np.array([-1.85, 0, 0, 0])
    cov = np.diag([0.25, 0.01, 1e-4, 4e-4])
    lo = np.array([-1.9, -0.1, -0.01, -0.02])
    hi = np.array([1.8, 0.1, 0.01, 0.02])
    s = TruncatedGaussian(mu, cov, lo, hi, intensity=3.0)
    sd = np.sqrt(np.diag(cov))
    p = np.prod(stats.norm.cdf(hi, mu, sd) - stats.norm.cdf(lo, mu, sd))
    assert s.total == pytest.approx(3.0 * p, rel=1e-12)
    x = s.sample(20000, 0)
    assert x.shape == (4, 20000)
    assert np.all((x >= lo[:, None]) & (x <= hi[:, None]))


def test_truncated_gaussian_full_cov_and_sampling_moments():
    cov = np.array([[1.0, 0.6], [0.6, 2.0]])
    s = TruncatedGaussian([0, 0], cov, [-1, -1], [1.5, 2])
    mc = stats.multivariate_normal([0, 0], cov).rvs(400000, random_state=1)
    p_mc = np.mean(np.all((mc >= [-1, -1]) & (mc <= [1.5, 2]), axis=1))
    assert s.total == pytest.approx(p_mc, abs=4e-3)
    x = s.sample(100000, 2)
    inside = mc[np.all((mc >= [-1, -1]) & (mc <= [1.5, 2]), axis=1)]
    np.testing.assert_allclose(x.mean(axis=1), inside.mean(axis=0), atol=0.02)


def test_truncated_far_tail_uses_inverse_cdf():
    s = TruncatedGaussian([0.0], [[1.0]], [5.0], [6.0])
    assert s.total == pytest.approx(stats.norm.cdf(6) - stats.norm.cdf(5), rel=1e-10)
    x = s.sample(1000, 0)
    assert np.all((x >= 5) & (x <= 6))


def test_pdf_integrates_to_total_on_grid():
    g = Grid([-3, -3], [3, 3], (241, 241))
    s = TruncatedGaussian([0.5, 0], np.diag([0.3, 0.5]), [-1, -1], [1, 2], intensity=2.0)
    phi = s.on_grid(g)
    assert phi.sum() * g.cell_volume == pytest.approx(s.total, rel=2e-2)
    gauss = Gaussian([0, 0], 0.2)
    assert gauss.on_grid(g).sum() * g.cell_volume == pytest.approx(1.0, rel=1e-6)


def test_mixture_and_samples():
    a = Gaussian([0.0], [[0.1]], intensity=2.0)
    b = Gaussian([3.0], [[0.1]])
    m = Mixture([a, b], weights=[1.0, 0.5])
    assert m.total == pytest.approx(2.5)
    x = m.sample(50000, 0)
    assert np.mean(x[0] > 1.5) == pytest.approx(0.5 / 2.5, abs=0.01)
    np.testing.assert_allclose(m.pdf(np.array([[0.0, 3.0]])), [2 * a.pdf([[0.0]])[0] / 2,
                                                               0.5 * b.pdf([[3.0]])[0]])
    g = Grid([-1.0], [1.0], (21,))
    ss = SampleSupply(np.array([[0.03, 0.5, -0.77]]), total=3.0)
    assert ss.on_grid(g).sum() * g.cell_volume == pytest.approx(3.0)
    with pytest.raises(TypeError, match="supply"):
        ss.pdf(np.zeros((1, 2)))


def test_no_mass_inside_grid_raises():
    g = Grid([-1, -1], [1, 1], (11, 11))
    with pytest.raises(ValueError, match="supply"):
        TruncatedGaussian([5, 5], np.eye(2), [4, 4], [6, 6]).on_grid(g)
    with pytest.raises(ValueError, match="supply"):
        SampleSupply(np.array([[5.0], [5.0]])).on_grid(g)


def test_thin_truncated_gaussian_keeps_its_mass_on_a_coarse_grid():
    # X0 of Sec. V is thinner than a grid cell in theta and theta_dot
    from densafe import Grid
    from densafe.supply import TruncatedGaussian

    sup = TruncatedGaussian([-1.85, 0, 0, 0], np.diag([0.25, 0.01, 1e-4, 4e-4]),
                            [-1.9, -0.1, -0.01, -0.02], [1.8, 0.1, 0.01, 0.02])
    g = Grid([-2.1, -0.6, -0.4, -1.5], [2.1, 2.0, 0.4, 1.5], (49, 14, 18, 12))
    phi = sup.on_grid(g)
    assert np.all(phi >= 0)
    assert phi.sum() * g.cell_volume == pytest.approx(sup.total, rel=1e-6)
    # the mass sits on the nodes around X0 only
    x = g.points()
    far = np.abs(x[2]) > 2 * g.spacing[2]
    assert np.all(phi[far] == 0)


def test_on_grid_uses_the_periodic_node_set():
    # heading axis [0, 2 pi) with 16 nodes: the last node is 2 pi - dx, not 2 pi
    g = Grid([0.0, -1.0], [2 * np.pi, 1.0], (16, 21), periodic=[True, False])
    s = TruncatedGaussian([0.0, 0.0], np.diag([0.2, 0.05]), [-3, -1], [3, 1])
    phi = s.on_grid(g)
    assert phi.sum() * g.cell_volume == pytest.approx(s.total, rel=1e-6)  # nothing lost
    marg = phi.sum(axis=1)
    # centred on the seam: node 1 and node n-1 mirror each other, node 0 is the peak
    assert marg[1] == pytest.approx(marg[-1], rel=1e-5)
    assert marg[2] == pytest.approx(marg[-2], rel=1e-5)
    assert marg[0] == marg.max()
    # the pdf-at-nodes path of a full-covariance Gaussian sees the same nodes
    full = TruncatedGaussian([np.pi, 0.0], [[0.2, 0.01], [0.01, 0.05]], [0, -1], [7, 1])
    np.testing.assert_allclose(full.on_grid(g), full.pdf(g.points()))
    assert g.points()[0].max() == pytest.approx(2 * np.pi - g.spacing[0])
    # samples wrap, and the cell past the last node reaches node 0
    ss = SampleSupply(np.array([[2 * np.pi - 0.5 * g.spacing[0], 8.0], [0.0, 0.0]]), total=2.0)
    out = ss.on_grid(g)
    assert out.sum() * g.cell_volume == pytest.approx(2.0)
    assert out[0, 10] == pytest.approx(out[-1, 10]) and out[0, 10] > 0


def test_fraction_outside_the_grid_is_exact_and_warned():
    import warnings

    from scipy.stats import norm

    from densafe.supply import SupplyOutsideGridWarning

    g = Grid([-1.0, -1.0], [1.0, 1.0], (81, 81))
    sup = TruncatedGaussian([0.9, 0.0], [0.01, 0.04], [0.7, -0.5], [1.3, 0.5])
    # closed form: axis 0 keeps [0.7, 1.0] of [0.7, 1.3] under N(0.9, 0.1^2); axis 1 all
    kept = (norm.cdf(1.0, 0.9, 0.1) - norm.cdf(0.7, 0.9, 0.1)) / (
        norm.cdf(1.3, 0.9, 0.1) - norm.cdf(0.7, 0.9, 0.1))
    assert sup.fraction_outside(g) == pytest.approx(1 - kept, rel=1e-12)
    with pytest.warns(SupplyOutsideGridWarning, match=f"{100 * (1 - kept):.3g}%"):
        phi = sup.on_grid(g)
    # the nodal field holds exactly the mass that stayed inside
    assert phi.sum() * g.cell_volume == pytest.approx(kept * sup.total, rel=1e-6)
    # periodic axis 0: nothing is lost, no warning
    gp = Grid([-1.0, -1.0], [1.0, 1.0], (80, 81), periodic=[True, False])
    assert sup.fraction_outside(gp) == pytest.approx(0.0, abs=1e-12)
    with warnings.catch_warnings():
        warnings.simplefilter("error", SupplyOutsideGridWarning)
        sup.on_grid(gp)
    # a full covariance (Genz) agrees with the diagonal closed form when it is diagonal
    full = Gaussian([0.9, 0.0], [[0.01, 1e-12], [1e-12, 0.04]])
    assert full.fraction_outside(g) == pytest.approx(1 - norm.cdf(1.0, 0.9, 0.1), rel=1e-4)
    samples = SampleSupply(np.array([[0.0, 0.5, 1.5, -2.0], [0.0, 0.0, 0.0, 0.0]]))
    assert samples.fraction_outside(g) == 0.5
    mix = Mixture([sup, samples], weights=[1.0, 1.0])
    assert mix.fraction_outside(g) == pytest.approx(
        (sup.total * (1 - kept) + 0.5) / (sup.total + 1.0), rel=1e-12)
