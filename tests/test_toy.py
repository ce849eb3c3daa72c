import numpy as np
import pytest
from scipy.linalg import expm

from densafe.toy import A_TOY, KAPPA_TOY, run_toy, toy_supply


def _closed_form(grid):
    x = grid.points().reshape(2, -1)
    sup = toy_supply()
    h = 0.05
    ts = np.arange(0.0, 300.0 + h / 2, h)
    w = np.full(ts.size, h / 3)
    w[1:-1:2] *= 4
    w[2:-1:2] *= 2
    step = expm(-A_TOY * h)
    rate = KAPPA_TOY + np.trace(A_TOY)
    rho = np.zeros(x.shape[1])
    for t, wt in zip(ts, w, strict=True):
        rho += wt * np.exp(-rate * t) * sup.pdf(x)
        x = step @ x
    return rho.reshape(grid.shape)


def test_toy_small(tmp_path):
    r = run_toy(tmp_path, samples=4000, seed=1, grid_n=81, progress=False)
    with np.load(tmp_path / "toy.npz") as z:
        assert set(z.files) == {"axis_0", "axis_1", "rho_kde", "rho_ode", "rho_adjoint",
                                "rho_adjoint_sl"}
        np.testing.assert_array_equal(z["rho_adjoint_sl"], r.rho_adjoint_sl)
        assert z["rho_kde"].shape == (81, 81)
        np.testing.assert_allclose(z["axis_0"], np.linspace(-4, 4, 81))
        np.testing.assert_array_equal(z["rho_ode"], r.rho_ode)
    assert (tmp_path / "toy.png").stat().st_size > 10_000
    expected = 1.0 / KAPPA_TOY
    for res in r.results.values():
        assert res.total_mass == pytest.approx(expected, rel=0.01)
    l1, _ = r.differences[("kde", "characteristics")]
    assert l1 < 0.08
    # against the closed form rho(x) = int_0^inf e^{-(kappa + tr A) t} phi(e^{-A t} x) dt
    # (Simpson in t, step 0.05 s, to 300 s where e^{-0.05 t} < 1e-6): the same field to
    # 0.5% in L1, and the same peak node; KDE's peak within two nodes of it
    exact = _closed_form(r.grid)
    assert np.abs(r.rho_ode - exact).sum() / exact.sum() < 5e-3
    # the semi-Lagrangian adjoint is closer to it than the upwind one (first-order
    # diffusion): at 81^2 about 12% against 52% (BENCHMARKS.md, adjoint density)
    l1_sl = np.abs(r.rho_adjoint_sl - exact).sum() / exact.sum()
    l1_up = np.abs(r.rho_adjoint - exact).sum() / exact.sum()
    assert l1_sl < 0.2 and l1_up > 0.4, (l1_sl, l1_up)
    peak = np.unravel_index(np.argmax(exact), exact.shape)
    assert np.unravel_index(np.argmax(r.rho_ode), exact.shape) == peak
    kde_peak = np.unravel_index(np.argmax(r.rho_kde), exact.shape)
    assert max(abs(int(a) - int(b)) for a, b in zip(kde_peak, peak, strict=True)) <= 2
    assert not list(tmp_path.glob("*.tmp"))


@pytest.mark.slow
def test_toy_defaults_meet_targets(tmp_path):
    r = run_toy(tmp_path, progress=False)
    assert r.differences[("kde", "characteristics")][0] <= 0.03
    for res in r.results.values():
        assert abs(res.mass_error) <= 0.01
    # its wall time is a benchmark's business (BENCHMARKS.md), not a test's: a shared
    # machine under load fails any fixed bound
